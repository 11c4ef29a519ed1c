"""The experiments' command line, configs and reports (no compilation: these fail or finish before any)."""

import math
import pathlib
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.experiments import report, rt1_manipulation, rt1_planning, rt1_tamp
from emac_jax.experiments.configs import rt1_manipulation as manip_configs
from emac_jax.experiments.configs import rt1_planning as planning_configs
from emac_jax.experiments.configs import rt1_tamp as configs
from emac_jax.train.emac import emac_config

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_configs_are_reachable_from_the_top_level_folder():
    assert (ROOT / "experiments" / "configs" / "rt1_tamp.py").resolve() == pathlib.Path(configs.__file__).resolve()


@pytest.mark.parametrize("preset", configs.PRESETS)
def test_presets_share_one_rollout_shape(preset):
    c = configs.get_config(preset)
    # stages B, C and the in-distribution evaluation compile one rollout only if these agree
    assert c.stage_b.num_envs == c.stage_c.num_envs == c.eval.num_envs
    assert c.stage_b.num_steps == c.stage_c.num_steps == c.env.max_skill_steps
    # and stage B's VQA pairs and the evaluation's questions one sampler (vqa_dataset chunks of min(256, scenes))
    assert min(256, c.stage_b.vqa_scenes) == min(256, c.eval.vqa_scenes)
    assert set(c.rows) == {"emac", "abla", "frozen_llm"}


def test_bad_values_fail_before_compiling(tmp_path):
    with pytest.raises(SystemExit, match=r"rt1_tamp: emac config: num_envs=0 must be a positive int"):
        rt1_tamp.cli(["rt1_tamp", "--config.emac.num_envs=0", f"--workdir={tmp_path}"])
    with pytest.raises(SystemExit, match=r"config.emac.num_envs"):
        rt1_tamp.cli(["rt1_tamp", "--config.emac.num_envs=eight", f"--workdir={tmp_path}"])
    with pytest.raises(SystemExit, match=r"unknown preset 'huge'"):
        rt1_tamp.cli(["rt1_tamp", "--config.preset=huge"])
    with pytest.raises(SystemExit, match=r"rt1_tamp: --config.emac.num_envz names no key of the "
                                           r"config; did you mean --config.emac.num_envs\?"):
        rt1_tamp.cli(["rt1_tamp", "--config.emac.num_envz=4", f"--workdir={tmp_path}"])
    assert not (tmp_path / "stages").exists()


@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_help_prints_the_usage_the_flags_and_every_config_key(flag, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        rt1_tamp.cli(["rt1_tamp", "--config.preset=gpu", flag, f"--workdir={tmp_path}"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("The paper's Table 2 (RT-1 TAMP)") and "--resume" in out and "--workdir=<dir>" in out
    # every leaf key of the chosen preset's config, with its value there
    c = configs.get_config("gpu")
    assert "Config keys (preset gpu):" in out
    for key, value in [("emac.learning_rate", c.emac.learning_rate), ("stage_a.steps", c.stage_a.steps),
                       ("model.vision", c.model.vision), ("rows", c.rows)]:
        assert any(ln.split() and ln.split()[0] == key and ln.strip().endswith(repr(value))
                   for ln in out.splitlines()), key
    assert not (tmp_path / "stages").exists()


def test_a_second_run_into_a_run_directory_needs_resume_or_overwrite(tmp_path, monkeypatch):
    from emac_jax.experiments import cli

    for d in ("emac/checkpoints/3", "stages/lm-0/checkpoints/100", "stages/stage_b-0/60"):
        (tmp_path / d).mkdir(parents=True)
    (tmp_path / "emac" / "metrics.jsonl").write_text("{}\n")
    calls = []
    monkeypatch.setattr(rt1_tamp, "main", lambda config, workdir, resume: calls.append((workdir, resume)))
    argv = ["rt1_tamp", f"--workdir={tmp_path}"]
    with pytest.raises(SystemExit, match=r"already holds EMAC\+ runs \(emac/\)\. Pass --resume .* --overwrite"):
        rt1_tamp.cli(argv)
    with pytest.raises(SystemExit, match="pass one"):
        rt1_tamp.cli(argv + ["--resume", "--overwrite"])
    assert calls == [] and (tmp_path / "emac" / "checkpoints" / "3").is_dir()
    rt1_tamp.cli(argv + ["--resume"])  # continues: nothing deleted
    assert calls == [(tmp_path, True)] and (tmp_path / "emac" / "metrics.jsonl").exists()
    with pytest.raises(SystemExit, match=r"config.seeds=0: must be an int >= 1"):  # a bad value costs no run
        rt1_tamp.cli(argv + ["--overwrite", "--config.seeds=0"])
    assert (tmp_path / "emac" / "checkpoints" / "3").is_dir() and len(calls) == 1
    rt1_tamp.cli(argv + ["--overwrite"])  # the EMAC+ run goes, the cached stages stay
    assert calls[-1] == (tmp_path, False) and not (tmp_path / "emac").exists()
    assert (tmp_path / "stages" / "lm-0" / "checkpoints" / "100").is_dir()
    assert cli.held_runs(tmp_path) == []
    rt1_tamp.cli(argv)  # and now a plain second run starts
    assert len(calls) == 3
    # a run killed during its first save left only orbax's temporary folder: no finished run, nothing to refuse
    (tmp_path / "emac" / "checkpoints" / "2.orbax-checkpoint-tmp-17").mkdir(parents=True)
    assert cli.held_runs(tmp_path) == []
    rt1_tamp.cli(argv)
    assert len(calls) == 4
    # a command that only reads a run's stages (runs=False) has no --overwrite and is not stopped by the runs
    (tmp_path / "emac" / "checkpoints" / "1").mkdir(parents=True)
    cli.run_cli("reader", configs.get_config, lambda config, workdir, resume: calls.append("reader"), argv,
                 workdir="runs/x", runs=False)
    assert calls[-1] == "reader"
    with pytest.raises(SystemExit, match="overwrite"):
        cli.run_cli("reader", configs.get_config, lambda *a: None, argv + ["--overwrite"], workdir="x", runs=False)


def test_expert_rows_plan_and_vlm_steps_train_second_lms_on_the_same_corpus(tmp_path, monkeypatch):
    import types

    from emac_jax.agents.corpus import AGENT_KIND, Corpus
    from emac_jax.experiments import harness, pipeline

    kind = np.array([0, AGENT_KIND, 1, AGENT_KIND, 2, 0])
    toks = np.arange(6 * 4, dtype=np.int32).reshape(6, 4) + 1
    made, trained = [], []

    def corpus_fn(key):
        made.append(key)
        return Corpus(tokens=toks, attention=toks > 0, loss_mask=toks > 0, kind=kind)

    steps = []

    def pretrain_lm(pcfg, corpus, *, workdir, desc):
        steps.append(pcfg)
        trained.append((np.asarray(corpus.kind).tolist(), np.asarray(corpus.tokens)[:, 0].tolist(), desc))
        return f"lm{len(trained)}"

    monkeypatch.setattr(pipeline, "pretrain_lm", pretrain_lm)
    envs = types.SimpleNamespace(espec=types.SimpleNamespace(prompt_shapes=lambda: {"prompt": 8}), spec=None)
    models = types.SimpleNamespace(lm=types.SimpleNamespace(config=None))
    c = configs.get_config("cpu")
    c.stage_a.agent_rows = False  # (the corpus here is corpus_fn's; its agent rows stand in for the real ones)
    assert pipeline.build_lms(c, envs, models, tmp_path, corpus_fn=corpus_fn)[:2] == ("lm1", "lm1")  # "all": one LM
    c.stage_a.expert_rows = "plan"
    expert, vlm_lm, m = pipeline.build_lms(c, envs, models, tmp_path, corpus_fn=corpus_fn)
    assert (expert, vlm_lm) == ("lm3", "lm2") and m["expert_corpus_rows"] == 4 and m["corpus_rows"] == 6
    # one corpus (built once: expert_rows is not part of its cache key), every row for the VLM's LM, the plan rows
    # in order for the expert's
    assert len(made) == 1
    assert trained[1][:2] == ([0, 3, 1, 3, 2, 0], [1, 5, 9, 13, 17, 21])
    assert trained[2][:2] == ([0, 1, 2, 0], [1, 9, 17, 21]) and "plan rows" in trained[2][2]
    # vlm_steps: the VLM's LM a second, shorter run on every row of the same corpus (its own steps and warm-up)
    c.stage_a.vlm_steps = 30
    expert, vlm_lm, m = pipeline.build_lms(c, envs, models, tmp_path, corpus_fn=corpus_fn)
    assert (expert, vlm_lm) == ("lm6", "lm5") and m["vlm_lm_steps"] == 30 and len(made) == 1
    assert trained[4][:2] == trained[1][:2] and trained[4][2] == "stage A (the VLM's LM)"
    assert [p.steps for p in steps[-3:]] == [c.stage_a.steps, 30, c.stage_a.steps]
    assert steps[-2].warmup_steps == min(c.stage_a.warmup_steps, 3)
    c.stage_a.expert_rows = "all"
    assert pipeline.build_lms(c, envs, models, tmp_path, corpus_fn=corpus_fn)[:2] == ("lm7", "lm8")
    c.stage_a.expert_rows = "agent"
    with pytest.raises(ValueError, match=r"config.stage_a.expert_rows='agent'; valid: 'all', 'plan'"):
        harness.check_config(c)


def test_config_expert_sets_the_experts_retrospection(tmp_path):
    from emac_jax.agents import expert as ex
    from emac_jax.agents.tokens import TokenSpace
    from emac_jax.experiments import pipeline

    space = TokenSpace(env_vocab=40, max_steps=8)
    c = configs.get_config("cpu")
    assert pipeline.expert_spec(c, space) == ex.ExpertSpec(space)  # the default: the paper's open-loop, one-try replans
    c.expert.replan_closed, c.expert.replan_samples = True, 4
    e = pipeline.expert_spec(c, space)
    assert e.replan_closed and e.replan_samples == 4 and e.prompt_shapes() == ex.ExpertSpec(space).prompt_shapes()
    c.expert.replan_tries = 2
    with pytest.raises(ValueError, match=r"config.expert has unknown key\(s\) \['replan_tries'\]"):
        pipeline.expert_spec(c, space)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['replan_tries'\]"):
        rt1_tamp.main(c, tmp_path, False)
    assert not (tmp_path / "stages").exists()


def test_a_members_key_depends_on_its_row_and_seed_only(monkeypatch):
    """Seed 0 of a 3-seed run is the 1-seed run, and a sweep's settings share each seed's keys: the members program
    hands each member the split of the iteration key that its row and seed name, whatever else runs beside it."""
    import jax
    import jax.numpy as jnp
    import ml_collections

    from emac_jax.experiments import members as ms

    class FakeState(dict):  # what the program needs of an EmacState: switches, hyper, a pytree
        def with_switches(self, **kw):
            return self

        def with_hyper(self, **kw):
            return self

    jax.tree_util.register_pytree_node(FakeState, lambda s: ((s["x"],), None), lambda _, c: FakeState(x=c[0]))
    monkeypatch.setattr(ms, "emac_cfg", lambda c, loss=None: emac_config())
    monkeypatch.setattr(ms, "make_emac", lambda *a, **k: (
        lambda key, lm, vlm_params, demo_data=None: FakeState(x=jnp.zeros(2, jnp.uint32)),
        lambda state, key: (FakeState(x=jax.random.key_data(key)), {})))
    lm = type("L", (), {"init": staticmethod(lambda k, x: {"params": {}})})()
    models = type("M", (), {"vlm": None, "lm": lm})()
    envs = type("E", (), {"train": None, "world": None, "espec": None})()

    def keys(rows, seeds, key=jax.random.key(7)):
        cfg = ml_collections.ConfigDict(dict(rows=rows, seeds=seeds, seed=0))
        members = ms.row_members(cfg)
        step, make_state = ms.members_program(cfg, envs, models, None, None, members)
        out = np.asarray(step(make_state(), key)[0]["x"])
        return {(m["row"], m["seed"]): tuple(out[i]) for i, m in enumerate(members)}

    one, three = keys(("emac", "abla", "frozen_llm"), 1), keys(("emac", "abla", "frozen_llm"), 3)
    assert len(set(three.values())) == 9  # every member its own key
    assert all(three[k] == v for k, v in one.items())  # seed 0 of three seeds: the 1-seed run's keys
    assert keys(("frozen_llm",), 2) == {k: v for k, v in three.items() if k[0] == "frozen_llm" and k[1] < 2}
    sweep = [dict(label=f"lr={lr}", row="emac", seed=s, hyper={}) for lr in (1, 2) for s in range(2)]
    cfg = ml_collections.ConfigDict(dict(rows=("emac",), seeds=2, seed=0))
    step, make_state = ms.members_program(cfg, envs, models, None, None, sweep)
    out = np.asarray(step(make_state(), jax.random.key(7))[0]["x"])
    np.testing.assert_array_equal(out[:2], out[2:])  # the settings share the seeds' keys
    assert tuple(out[1]) == three[("emac", 1)]


def test_evaluation_gives_every_task_family_as_many_episodes():
    from emac_jax.experiments import evaluation

    c = configs.get_config("cpu")  # tamp: p1, p2 in turn, continued across the rounds
    per = [np.asarray(evaluation.eval_families(c, r)) for r in range(c.eval.rounds)]
    assert all(f.shape == (c.eval.num_envs,) for f in per)
    counts = np.bincount(np.concatenate(per), minlength=2)
    assert counts.sum() == c.eval.num_envs * c.eval.rounds and counts.max() - counts.min() <= 1
    p = planning_configs.get_config("cpu")  # push: tasks 1-3, 30 episodes: 10 each
    np.testing.assert_array_equal(np.bincount(np.asarray(evaluation.eval_families(p, 0)), minlength=3), [10, 10, 10])
    p.eval.num_envs = 8
    np.testing.assert_array_equal(np.asarray(evaluation.eval_families(p, 1)), [2, 0, 1, 2, 0, 1, 2, 0])
    assert evaluation.eval_families(manip_configs.get_config("cpu"), 0) is None  # one family: resets draw as elsewhere


def test_every_row_a_config_can_name_has_a_table_label():
    """`--config.rows` takes any row of `members.ROWS` ("ce" among them): each experiment's labels name them all and
    the BC start, so no run fails at its table after its training and evaluation."""
    from emac_jax.experiments import alfworld, members

    for mod in (rt1_tamp, rt1_planning, rt1_manipulation, alfworld):
        names = mod.ROW_NAMES
        assert set(members.ROWS) | {"pi_ref"} <= set(names), (mod.__name__, set(members.ROWS) - set(names))
        assert len(set(names.values())) == len(names), mod.__name__  # one label, one row


@pytest.mark.parametrize("preset", manip_configs.PRESETS)
def test_rt1_manipulation_config_is_the_manipulation_scene(preset):
    c = manip_configs.get_config(preset)
    assert c.env.domain == "manipulation" and c.env.ood_objects is None and tuple(c.env.id_objects) == (5, 5)
    assert c.stage_a.num_steps == c.stage_b.num_steps == c.stage_c.num_steps == c.env.max_skill_steps
    assert c.stage_b.num_envs == c.stage_c.num_envs == c.eval.num_envs
    assert min(256, c.stage_b.vqa_scenes) == min(256, c.eval.vqa_scenes)
    assert set(c.rows) <= {"emac", "abla", "frozen_llm"} and "emac" in c.rows


@pytest.mark.parametrize("preset", planning_configs.PRESETS)
def test_rt1_planning_config_is_the_few_shot_pushing_scene(preset):
    from emac_jax.experiments import pipeline

    c = planning_configs.get_config(preset)
    assert c.env.domain == "push" and c.env.ood_objects is None and c.env.stack_prob == 0.0
    assert tuple(c.env.id_objects) == (c.env.num_objects,) * 2  # every block placed: the tasks pair the colours
    assert c.env.num_objects % 2 == 0
    assert c.stage_a.num_steps == c.stage_b.num_steps == c.stage_c.num_steps == c.env.max_skill_steps
    assert c.stage_b.num_envs == c.stage_c.num_envs == c.eval.num_envs == 30  # ~10 demonstrations per task
    assert set(c.rows) <= {"emac", "abla", "frozen_llm"} and "emac" in c.rows
    assert pipeline.vqa_families(c) == () and pipeline.FAMILY_NAMES["push"] == rt1_planning.COLUMNS


@pytest.mark.parametrize("module,domain", [(rt1_planning, "pushing"), (rt1_manipulation, "manipulation")])
def test_one_table_experiments_bad_input_fails_before_compiling(tmp_path, module, domain):
    name = module.__name__.rsplit(".", 1)[1]
    with pytest.raises(SystemExit, match=rf"{name}: emac config: num_envs=0 must be a positive int"):
        module.cli([name, "--config.emac.num_envs=0", f"--workdir={tmp_path}"])
    with pytest.raises(SystemExit, match=rf"{name}: unknown preset 'huge'"):
        module.cli([name, "--config.preset=huge"])
    with pytest.raises(ValueError, match=rf"config.env.domain='tamp'; this experiment is the {domain}"):
        module.main(configs.get_config("cpu"), tmp_path, False)
    assert not (tmp_path / "stages").exists()


def test_mean_ci_hand_worked():
    m, ci = report.mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and math.isclose(ci, 4.303 / math.sqrt(3), rel_tol=1e-9)
    assert report.mean_ci([5.0]) == (5.0, 0.0)
    assert report.mean_ci([float("nan"), 4.0]) == (4.0, 0.0)


def test_markdown_table_and_gif(tmp_path):
    ours = report.table_rows({"EMAC+": [{"a": 50.0, "b": 10.0}, {"a": 70.0, "b": 10.0}]}, ["a", "b"])
    md = report.markdown_table(ours, ["a", "b"], ["a (%)", "b (%)"], paper={"EMAC+": (90.5, None)})
    lines = md.splitlines()
    assert lines[0] == "| agent | a (%) | b (%) |"
    assert lines[2] == f"| EMAC+ (ours) | 60.0 ± {12.706 * math.sqrt(200) / math.sqrt(2):.1f} | 10.0 |"
    assert lines[3] == "| EMAC+ (paper) | 90.5 | - |"
    frames = np.zeros((3, 4, 4, 3), np.uint8)
    frames[1] = 255
    report.write_gif(tmp_path / "x.gif", frames, scale=2)
    from PIL import Image

    with Image.open(tmp_path / "x.gif") as im:
        assert im.n_frames == 3 and im.size == (8, 8)
    with pytest.raises(ValueError, match="expected uint8"):
        report.write_gif(tmp_path / "y.gif", np.zeros((0, 4, 4, 3), np.uint8))


def test_write_outputs_table_curves_and_cut_gifs(tmp_path, capsys):
    from emac_jax.experiments import harness

    keys = ("success", "expert_agreement", "dpo/accuracies", "replans/verified")
    history = [{"iteration": i, **{k: np.array([0.1 * i, 0.2]) for k in keys}} for i in range(3)]
    frames = (np.arange(5, dtype=np.uint8) * 40)[:, None, None, None] * np.ones((5, 4, 4, 3), np.uint8)
    live = np.array([True, True, False, False, False])  # two live steps: the GIF keeps them and the last frame
    harness.write_outputs(tmp_path, "| a |", {"x": 1}, history, [("emac", 0), ("emac", 1)], title="t",
                          gifs={"p1": (frames, live)})
    from PIL import Image

    with Image.open(tmp_path / "p1.gif") as im:
        assert im.n_frames == 3
    assert (tmp_path / "table.md").read_text().startswith("| a |") and (tmp_path / "curves.png").stat().st_size
    assert "table.md, table.json, curves.png, p1.gif" in capsys.readouterr().out


# ---- sweep (no compilation: grid parsing, grouping, tables and the plot) -------------------------------------
from emac_jax.experiments import sweep  # noqa: E402
from emac_jax.experiments.configs import sweep as sweep_configs  # noqa: E402


def test_sweep_grid_groups_value_keys_into_one_program():
    c = sweep_configs.get_config("cpu")
    grid = sweep.parse_grid("emac.beta=0.05,0.5; emac.learning_rate=2e-3; row=emac,frozen_llm; emac.epochs=1,2", c)
    assert grid == {"emac.beta": [0.05, 0.5], "emac.learning_rate": [0.002], "row": ["emac", "frozen_llm"],
                    "emac.epochs": [1, 2]}
    groups = sweep.plan(grid, c, seeds=3)
    assert [g["static"] for g in groups] == [{"emac.epochs": 1}, {"emac.epochs": 2}]  # static: one program each
    members = groups[0]["members"]
    assert len(members) == 2 * 1 * 2 * 3  # beta x lr x row x seeds, all in one vmapped program
    m = members[0]
    assert m["hyper"] == {"beta": 0.05, "lr_scale": 0.002 / c.emac.learning_rate} and m["row"] == "emac"
    assert m["label"] == "epochs=1, beta=0.05, learning_rate=0.002, row=emac"
    assert {mm["seed"] for mm in members} == {0, 1, 2}
    before = c.emac.epochs
    assert sweep.group_config(c, groups[1]["static"]).emac.epochs == 2 and c.emac.epochs == before  # a copy


def test_sweep_grid_errors_name_the_part():
    c = sweep_configs.get_config("cpu")
    with pytest.raises(ValueError, match="grid is empty"):
        sweep.parse_grid(" ; ", c)
    with pytest.raises(ValueError, match=r"'emac.bta' is not a key of the config"):
        sweep.parse_grid("emac.bta=0.1", c)
    with pytest.raises(ValueError, match=r"row 'best' is unknown"):
        sweep.parse_grid("row=emac,best", c)
    with pytest.raises(ValueError, match=r"a value of 'emac.epochs' does not parse as int"):
        sweep.parse_grid("emac.epochs=1,two", c)
    with pytest.raises(ValueError, match=r"visual_noise values must be rates"):
        sweep.parse_grid("emac.visual_noise=0,1.5", c)
    with pytest.raises(ValueError, match=r"has no '='"):
        sweep.parse_grid("emac.beta", c)


def test_sweep_bad_grid_fails_before_anything_runs(tmp_path):
    with pytest.raises(SystemExit, match="sweep: sweep grid: .* is not a key"):
        sweep.cli(["sweep", "--config.grid=model.size=1,2", f"--workdir={tmp_path}"])
    with pytest.raises(SystemExit, match=r"sweep: emac config: num_envs=0 must be a positive int"):
        sweep.cli(["sweep", "--config.grid=emac.num_envs=4,0", f"--workdir={tmp_path}"])
    assert not any(tmp_path.iterdir())


def test_sweep_summary_table_and_plot(tmp_path):
    c = sweep_configs.get_config("cpu")
    groups = sweep.plan(sweep.parse_grid("emac.beta=0.1,0.5", c), c, seeds=2)
    evals = [[{"id/p1": 10.0 * (i + 1), "ood/p1": 5.0} for i in range(4)]]  # members: beta 0.1 x2, beta 0.5 x2
    table, settings = sweep.summarize(groups, evals)
    assert list(table) == ["beta=0.1", "beta=0.5"] and settings["beta=0.5"] == {"emac.beta": 0.5}
    assert table["beta=0.1"]["id/p1"] == report.mean_ci([10.0, 20.0])
    assert table["beta=0.5"]["id/p1"][0] == 35.0
    md = sweep.markdown(table, 2, 1.5, 1, 4)
    assert "| setting | q1 (%)" in md and "| beta=0.5 (ours) | - | - | - | - | 35.0 ± " in md
    sweep.plot(tmp_path / "s.png", table, "id/p1")
    assert (tmp_path / "s.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="plot_metric 'id/p9' is not a column"):
        sweep.plot(tmp_path / "t.png", table, "id/p9")


def test_sweep_main_glue_with_a_stubbed_pipeline(tmp_path, monkeypatch):
    """sweep.main end to end with the compiled pipeline replaced by recorders: groups, members, files."""
    from emac_jax.experiments import evaluation, pipeline
    from emac_jax.experiments import members as ms

    calls = []
    monkeypatch.setattr(pipeline, "make_envs", lambda c: ("envs", c.emac.epochs))
    monkeypatch.setattr(pipeline, "build_models", lambda c, e: "models")
    monkeypatch.setattr(pipeline, "build_stage_a", lambda c, e, m, w: ("lm", {}))
    monkeypatch.setattr(pipeline, "build_vision", lambda c, e, m, lm, w: ("pi_ref", {}))

    def run_members(c, envs, models, lm, pi_ref, workdir, members, *, resume, subdir):
        calls.append((c.emac.epochs, [m["label"] for m in members], subdir))
        return list(range(len(members))), []

    monkeypatch.setattr(ms, "run_members", run_members)
    monkeypatch.setattr(ms, "params_of", lambda state, j: state[j])
    monkeypatch.setattr(evaluation, "evaluate", lambda c, e, m, ps: [{"id/p1": float(p), "ood/p1": 1.0} for p in ps])
    monkeypatch.setenv("EMAC_JAX_CACHE", "0")
    sweep.cli(["sweep", "--config.grid=emac.beta=0.1,0.5;emac.epochs=1,2", "--config.seeds=2",
               f"--workdir={tmp_path}"])
    assert [(e, s) for e, _, s in calls] == [(1, "group-0"), (2, "group-1")]
    assert calls[0][1] == ["epochs=1, beta=0.1"] * 2 + ["epochs=1, beta=0.5"] * 2
    data = __import__("json").loads((tmp_path / "sweep.json").read_text())
    assert data["table"]["epochs=2, beta=0.5"]["id/p1"][0] == 2.5  # members 2, 3 of its group: mean of 2 and 3
    assert (tmp_path / "sweep.png").exists() and "| setting |" in (tmp_path / "sweep.md").read_text()
    # --resume into a sweep's directory with other values: the run's own config is kept and the clash named
    with pytest.raises(SystemExit, match=r"seeds: 3 on the command line, 2 in the run"):
        sweep.cli(["sweep", "--config.grid=emac.beta=0.1,0.5;emac.epochs=1,2", "--config.seeds=3",
                   f"--workdir={tmp_path}", "--resume"])
    assert len(calls) == 2  # refused before anything ran


def test_rt1_planning_main_glue_with_a_stubbed_pipeline(tmp_path, monkeypatch):
    """rt1_planning.main (harness.run_one_table) end to end with the compiled pipeline replaced by stand-ins: rows and
    pi_ref in the table, the paper's rows beside them, the files written."""
    from emac_jax.experiments import harness

    # run_one_table's own names (harness imports them): what it calls
    monkeypatch.setattr(harness, "build_pipeline", lambda c, w: ("envs", "models", "lm", "pi_ref"))
    monkeypatch.setattr(harness, "run_rows", lambda c, e, m, lm, pi, w, resume: (
        [10.0, 20.0], [], [("emac", 0), ("frozen_llm", 0)]))
    monkeypatch.setattr(harness, "params_of", lambda state, j: state[j])
    monkeypatch.setattr(harness, "close_ahead", lambda models: None)
    frames = {f: (np.zeros((3, 8, 8, 3), np.uint8), np.array([True, True, False]), False) for f in range(3)}
    monkeypatch.setattr(harness, "evaluate", lambda c, e, m, ps, keep_frames: (
        [{"id/task1": 0.0 if p == "pi_ref" else p, "id/task2": 5.0, "id/task3": 50.0} for p in ps], frames))
    monkeypatch.setenv("EMAC_JAX_CACHE", "0")
    data = rt1_planning.main(planning_configs.get_config("cpu"), tmp_path, False)
    assert data["id"]["EMAC+"]["task1"][0] == 10.0 and data["id"]["EMAC+ (frozen LLM)"]["task1"][0] == 20.0
    assert data["id"][rt1_planning.ROW_NAMES["pi_ref"]]["task1"][0] == 0.0
    table = (tmp_path / "table.md").read_text()
    assert "| EMAC+ (paper) | 60.0 | 42.5 | 30.2 |" in table and "30 demonstrations for stage C" in table
    for name in ("table.json", "curves.png", "task1.gif", "task2.gif", "task3.gif", "config.json"):
        assert (tmp_path / name).exists(), name


def test_tamp_teacher_rejects_a_bad_override_before_compiling(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("tamp_teacher", ROOT / "experiments" / "tamp_teacher.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with pytest.raises(SystemExit, match=r"tamp_teacher: --config.stage_a.stepz names no key of "
                                           r"the config; did you mean --config.stage_a.steps"):
        mod.cli(["tamp_teacher", f"--workdir={tmp_path}", "--config.stage_a.stepz=600"])
    with pytest.raises(SystemExit, match=r"tamp_teacher: Unknown command line flag 'stage_a.steps'"):
        mod.cli(["tamp_teacher", f"--workdir={tmp_path}", "--stage_a.steps=600"])
    with pytest.raises(SystemExit, match=r"--episodes"):
        mod.cli(["tamp_teacher", f"--workdir={tmp_path}", "--episodes=many"])
    assert not (tmp_path / "stages").exists()


def test_dpo_options_reach_the_emac_step_and_bad_ones_fail_first(tmp_path):
    """`--config.emac.nll_weight` / `dpo_loss_type` / `label_smoothing` are keys of every experiment's config, passed
    to the EMAC+ step's config; a bad value is refused before anything is built, naming the key."""
    from emac_jax.experiments import members as ms
    from emac_jax.experiments.configs import alfworld as alfworld_configs

    # (the main job's bounded update mixes in the chosen command's NLL; the other worlds keep the paper's plain DPO)
    for get, nll in ((configs.get_config, 1.0), (alfworld_configs.get_config, 0.0), (planning_configs.get_config, 0.0)):
        c = get("cpu")
        assert ms.emac_cfg(c).nll_weight == nll and ms.emac_cfg(c).dpo_loss_type == "sigmoid"
        c.emac.nll_weight, c.emac.dpo_loss_type, c.emac.label_smoothing = 0.5, "ipo", 0.1
        e = ms.emac_cfg(c)
        assert (e.nll_weight, e.dpo_loss_type, e.label_smoothing) == (0.5, "ipo", 0.1)
    with pytest.raises(SystemExit, match=r"rt1_tamp: emac config: dpo_loss_type='kto' must be one of"):
        rt1_tamp.cli(["rt1_tamp", "--config.emac.dpo_loss_type=kto", f"--workdir={tmp_path}"])
    with pytest.raises(SystemExit, match=r"rt1_tamp: emac config: nll_weight=-1.0 must be a finite number >= 0"):
        rt1_tamp.cli(["rt1_tamp", "--config.emac.nll_weight=-1.0", f"--workdir={tmp_path}"])


def test_a_resumed_run_reports_every_iteration(tmp_path, monkeypatch):
    """run_members with --resume returns the whole run's metrics, not only the iterations after the restart: the
    curves of a resumed run that had finished EMAC+ would come out empty."""
    from emac_jax.experiments import members as ms
    from emac_jax.experiments.ahead import CompileAhead

    kill_at = [2]  # the first call is killed in its third iteration, after the checkpoint of the second

    def members_program(c, envs, models, lm, pi_ref, members, *, loss=None):
        def step(state, key):  # stand-in for the EMAC+ iteration: the metrics the one-line summary reads
            if state[0] == kill_at[0]:
                raise KeyboardInterrupt
            state = state + 1
            return state, {"success": state / 10, "dpo/accuracies": state / 20, "replans/verified": state}
        return step, lambda: np.zeros(len(members))

    monkeypatch.setattr(ms, "members_program", members_program)
    models = types.SimpleNamespace(ahead=CompileAhead(enabled=False))  # nothing compiled ahead
    members = [dict(label="emac", row="emac", seed=s, hyper={}) for s in range(2)]
    cfg = configs.get_config("cpu")
    cfg.emac.iterations = 3  # (not the default's: this run's)
    with pytest.raises(KeyboardInterrupt):
        ms.run_members(cfg, None, models, None, None, tmp_path, members)
    kill_at[0] = -1
    state, cont = ms.run_members(cfg, None, models, None, None, tmp_path, members, resume=True)  # runs iteration 2
    _, again = ms.run_members(cfg, None, models, None, None, tmp_path, members, resume=True)  # nothing left to run
    np.testing.assert_array_equal(state, [3, 3])
    assert [h["iteration"] for h in cont] == [h["iteration"] for h in again] == [0, 1, 2]
    assert [h["success"] for h in cont] == [h["success"] for h in again] == [[0.1, 0.1], [0.2, 0.2], [0.3, 0.3]]
    assert again == cont


def test_each_loss_group_of_emac_has_its_folder():
    """`members.loss_subdir`, the folder run_rows writes each loss's EMAC+ program to (and the compile-ahead's
    check of a finished run reads): "emac" when the rows share one loss, "emac_ce" for the CE rows beside DPO's."""
    from emac_jax.experiments import members as ms

    cfg = configs.get_config("cpu")
    assert ms.loss_subdir(cfg, "dpo") == "emac"
    cfg.rows = ("ce",)
    assert ms.loss_subdir(cfg, "ce") == "emac"
    cfg.rows = ("emac", "ce")
    assert (ms.loss_subdir(cfg, "dpo"), ms.loss_subdir(cfg, "ce")) == ("emac", "emac_ce")


def test_the_experiments_run_full_float32_matmuls_on_an_accelerator(monkeypatch):
    """pipeline.matmul_precision: "highest" on a GPU/TPU unless JAX_DEFAULT_MATMUL_PRECISION says otherwise; the
    CPU keeps JAX's default (its float32 matmuls are full precision)."""
    import jax

    from emac_jax.experiments import pipeline

    monkeypatch.delenv("JAX_DEFAULT_MATMUL_PRECISION", raising=False)
    old = jax.config.jax_default_matmul_precision
    assert pipeline.matmul_precision() == "default" and jax.config.jax_default_matmul_precision == old
    monkeypatch.setattr(pipeline.jax, "default_backend", lambda: "gpu")
    try:
        assert pipeline.matmul_precision() == "highest"
        assert jax.config.jax_default_matmul_precision == "highest"
    finally:
        jax.config.update("jax_default_matmul_precision", old)
    monkeypatch.setenv("JAX_DEFAULT_MATMUL_PRECISION", "tensorfloat32")
    assert pipeline.matmul_precision() == "tensorfloat32"


def test_the_run_reports_through_logging_before_anything_is_built(tmp_path, caplog, stop_at_build):
    """The status lines are `logging` records of "emac_jax.experiments" at INFO: the run's first line (preset,
    devices, matmul precision, run directory) is out before the pipeline is built."""
    import logging

    seen = stop_at_build
    with caplog.at_level(logging.INFO, logger="emac_jax.experiments"), pytest.raises(KeyboardInterrupt):
        rt1_tamp.main(configs.get_config("cpu"), tmp_path, False)
    assert "rt1_tamp: preset cpu, devices" in seen[0] and f"run directory {tmp_path}" in seen[0]
    assert any(r.levelname == "INFO" and r.name == "emac_jax.experiments" for r in caplog.records)


def test_the_vlm_between_stages_b_and_c_is_scored_on_the_evaluations_questions(monkeypatch):
    """build_vision hands `after_b` the VLM stage B trained (not stage C's), and evaluation.vqa_accuracy scores one
    VLM on the questions `evaluate` asks (the same key, sizes and splits), in percent per split and family."""
    from emac_jax.agents import vqa
    from emac_jax.experiments import evaluation, pipeline
    from emac_jax.train import stages

    c = configs.get_config("cpu")
    c.base = "scratch"
    monkeypatch.setattr(pipeline, "init_vlm", lambda cfg, key: (None, {"vlm": 0}))
    monkeypatch.setattr(stages, "with_lm_params", lambda p, lm: {**p, "lm": lm})
    monkeypatch.setattr(stages, "build_stage_b", lambda *a, **k: types.SimpleNamespace(params="B0", metrics={}))
    monkeypatch.setattr(pipeline, "vqa_tuning", lambda cfg, e, m, p, w: (p + "+vqa", {"loss": 0.1}))
    monkeypatch.setattr(stages, "build_stage_c", lambda e, v, p, *a, **k: types.SimpleNamespace(
        params=p + "+bc", metrics={}))
    monkeypatch.setattr(pipeline, "fresh_vqa", lambda e, n, per: (None, (None, n, per)))
    ahead = types.SimpleNamespace(wait=lambda job: None)
    envs = types.SimpleNamespace(train="train", ood="ood", spec=None, world=types.SimpleNamespace(space=None))
    models = types.SimpleNamespace(ahead=ahead, vlm_config=None, vlm=None)
    seen = []
    pi_ref, _ = pipeline.build_vision(c, envs, models, "lm", "/nowhere", after_b=seen.append)
    assert seen == ["B0+vqa"] and pi_ref == "B0+vqa+bc"

    asked = []

    def dataset(senv, key, scenes, per_scene):
        asked.append((senv, int(jax.random.key_data(key)[-1]), scenes, per_scene))
        return jnp.float32(senv == "ood")

    monkeypatch.setattr(vqa, "vqa_dataset", dataset)
    monkeypatch.setattr(vqa, "batch_accuracy", lambda vlm, p, space, b, fams: {f: 0.25 + 0.25 * b + p for f in fams})
    acc = evaluation.vqa_accuracy(c, envs, models, jnp.float32(0))
    ev = c.eval
    key = int(jax.random.key_data(jax.random.key(c.seed + 31))[-1])
    assert asked == [("train", key, ev.vqa_scenes, ev.vqa_per_scene), ("ood", key, ev.vqa_scenes, ev.vqa_per_scene)]
    assert acc == {**{f"id/q{i}": 25.0 for i in range(1, 5)}, **{f"ood/q{i}": 50.0 for i in range(1, 5)}}
