"""Bad inputs to the experiments are refused before anything is written or built, with the key, its value and what
is allowed (experiments.validate): the command line exits with that message, no traceback, no run directory."""

import pytest

from emac_jax.experiments import alfworld, rt1_tamp
from emac_jax.experiments.configs import alfworld as alf_configs
from emac_jax.experiments.configs import rt1_tamp as configs
from emac_jax.experiments.validate import check_experiment, check_workdir, memory_estimate

BAD = [
    ("--config.stage_a.steps=0", r"config.stage_a.steps=0: must be an int >= 1"),
    ("--config.stage_b.batch_size=0", r"config.stage_b.batch_size=0: must be an int >= 1"),
    ("--config.stage_a.num_envs=100000000", r"config.stage_a.num_envs=100000000: must be at most 65,536"),
    ("--config.seeds=1000000", r"config.seeds=1000000: must be at most 256"),
    ("--config.env.num_objects=0", r"config.env.num_objects=0: must be an int >= 1"),
    ("--config.env.image_size=-1", r"config.env.image_size=-1: must be an int >= 1"),
    ("--config.env.image_size=33", r"config.env.image_size=33: does not fit model.vision='tiny'"),
    ("--config.env.id_objects=(3,9)", r"config.env.id_objects=\(3, 9\): must be \(min, max\) objects"),
    ("--config.stage_b.learning_rate=inf", r"config.stage_b.learning_rate=inf: must be a finite number > 0"),
    ("--config.stage_a.epsilon=1.5", r"config.stage_a.epsilon=1.5: must be a rate in \[0, 1\]"),
    ("--config.emac.learning_rate=inf", r"emac config: learning_rate=inf must be a finite number > 0"),
    ("--config.rows=('bogus',)", r"config.rows=\('bogus',\): must name rows of emac, abla, frozen_llm, ce"),
    ("--config.model.vision=huge", r"config.model.vision='huge': must be one of tiny, small, paper"),
    ("--config.stage_c.trainable=everything", r"config.stage_c.trainable='everything': must be one of projection"),
    ("--config.emac.num_envs=100000000", r"the run needs about .* GiB .* more than this machine's"),
    ("--config.stage_b.init_from=/no/such/vlm", r"config.stage_b.init_from='/no/such/vlm': must be a folder that "
                                                r"hub.save_params wrote"),
]


@pytest.mark.parametrize("flag,message", BAD, ids=[b[0].split("=")[0][9:] for b in BAD])
def test_a_bad_value_is_refused_before_the_run_starts(tmp_path, monkeypatch, flag, message):
    monkeypatch.setattr(rt1_tamp, "main", lambda *a: pytest.fail("the run started"))
    workdir = tmp_path / "run"
    with pytest.raises(SystemExit, match="rt1_tamp: " + message):
        rt1_tamp.cli(["rt1_tamp", f"--workdir={workdir}", flag])
    assert not workdir.exists()  # nothing written


def test_every_preset_of_every_experiment_passes():
    from emac_jax.experiments.configs import rt1_manipulation, rt1_planning, sweep

    for module in (configs, alf_configs, rt1_planning, rt1_manipulation, sweep):
        for preset in ("cpu", "gpu", "paper"):
            check_experiment(module.get_config(preset))
    assert memory_estimate(configs.get_config("cpu")) < memory_estimate(configs.get_config("gpu"))


def test_alfworld_rows_and_sizes_are_checked_too(tmp_path, monkeypatch):
    monkeypatch.setattr(alfworld, "main", lambda *a: pytest.fail("the run started"))
    with pytest.raises(SystemExit, match=r"alfworld: config.stage_c.num_steps=0: must be an int >= 1"):
        alfworld.cli(["alfworld", f"--workdir={tmp_path / 'run'}", "--config.stage_c.num_steps=0"])


def test_a_workdir_that_is_a_file_or_under_one_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(rt1_tamp, "main", lambda *a: pytest.fail("the run started"))
    f = tmp_path / "notes.txt"
    f.write_text("x")
    with pytest.raises(SystemExit, match=r"rt1_tamp: --workdir .*notes.txt is a file, not a directory"):
        rt1_tamp.cli(["rt1_tamp", f"--workdir={f}"])
    with pytest.raises(SystemExit, match=r"notes.txt is a file, so no directory can be made under it"):
        rt1_tamp.cli(["rt1_tamp", f"--workdir={f / 'run'}"])
    check_workdir(tmp_path / "new" / "deeper")  # a new directory is fine


def test_resume_continues_with_the_runs_own_config(tmp_path, monkeypatch):
    """`--workdir W --resume` after a run started with overrides takes W/config.json; a flag given with --resume may
    repeat it, and one that differs is named with both values (no circle between --resume and a fresh start)."""
    import json

    calls = []
    monkeypatch.setattr(rt1_tamp, "main", lambda config, workdir, resume: calls.append((config.to_dict(), resume)))
    argv = ["rt1_tamp", f"--workdir={tmp_path}"]
    rt1_tamp.cli(argv + ["--config.seeds=3", "--config.env.id_objects=(3,4)"])
    (tmp_path / "config.json").write_text(json.dumps(calls[0][0]))  # what start_run writes
    rt1_tamp.cli(argv + ["--resume"])
    assert calls[1][0] == calls[0][0] and calls[1][1] is True
    rt1_tamp.cli(argv + ["--resume", "--config.seeds=3"])  # repeating the run's value is fine
    with pytest.raises(SystemExit, match=r"seeds: 2 on the command line, 3 in the run\. Drop those flags"):
        rt1_tamp.cli(argv + ["--resume", "--config.seeds=2"])
    assert len(calls) == 3


def test_broken_alfworld_data_is_named(tmp_path, monkeypatch):
    """An empty json_2.1.1/, an empty split, a truncated or a binary game file: a message naming the folder or the
    file, through the command line without a traceback."""
    from emac_jax.envs.alfworld import filtered_games, parse_game_file
    from emac_jax.envs.alfworld.pddl import GameFormatError

    root = tmp_path / "data"
    (root / "json_2.1.1").mkdir(parents=True)
    monkeypatch.setenv("ALFWORLD_DATA", str(root))
    monkeypatch.setattr(alfworld, "main", lambda *a: pytest.fail("the run started"))
    with pytest.raises(SystemExit, match=r"alfworld: .*valid_train' does not exist; the splits here are \[\]"):
        alfworld.cli(["alfworld", f"--workdir={tmp_path / 'run'}"])
    (root / "json_2.1.1" / "valid_train").mkdir()
    with pytest.raises(ValueError, match=r"valid_train' holds no games"):
        filtered_games(str(root), "valid_train")
    game = root / "json_2.1.1" / "valid_train" / "pick_and_place_simple-A-B-C-1" / "trial_1"
    game.mkdir(parents=True)
    (game / "game.tw-pddl").write_text('{"solvable": true, "pddl_domain": "(defin')
    with pytest.raises(GameFormatError, match=r"trial_1/game.tw-pddl: not valid JSON .* truncated or corrupt"):
        filtered_games(str(root), "valid_train")
    (game / "game.tw-pddl").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(GameFormatError, match=r"trial_1/game.tw-pddl: not a text file"):
        parse_game_file(str(game / "game.tw-pddl"))
    assert not (tmp_path / "run").exists()
