"""Resume from damaged checkpoints: a damaged latest step is skipped for the newest intact one (with a warning naming
it), found before anything is built; no intact step is a clear error; a true config mismatch is still named. A resume
over other base models than the run's (another `$EMAC_JAX_PRETRAINED`) is refused, naming both and the fix."""

import logging
import os
import pathlib
import re
import shutil

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from emac_jax.train import stages
from emac_jax.train.checkpoint import Checkpointer, CheckpointDamagedError, CheckpointMismatchError
from emac_jax.train.loop import run

CONFIG = {"preset": "tiny", "lr": 1e-3}


def _state(step: int) -> dict:
    """A small state whose `w` (4 KB) is stored apart from orbax's B+tree (values over 1 KB are), the rest inline."""
    return {"w": jnp.arange(1000, dtype=jnp.float32).reshape(10, 100) + step, "b": {"c": jnp.full(7, step)},
            "key": jax.random.key(step)}


def _write(directory, steps=(1, 2, 3), config=CONFIG) -> pathlib.Path:
    with Checkpointer(directory, config=config) as ck:
        for s in steps:
            ck.save(s, _state(s))
    return pathlib.Path(directory)


def _same(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _data_file(step_dir: pathlib.Path) -> pathlib.Path:
    """The file holding `w`'s chunk: the largest of the state's data files."""
    return max((step_dir / "state").rglob("ocdbt.process_*/d/*"), key=lambda p: p.stat().st_size)


def _garbage(path: pathlib.Path) -> None:
    path.write_bytes(np.random.default_rng(0).bytes(path.stat().st_size))


DAMAGE = {  # what a full disk, a bad copy or a stray `rm` leaves of a step
    "state data truncated": lambda d: os.truncate(_data_file(d), 100),
    "state data deleted": lambda d: shutil.rmtree(next((d / "state").glob("ocdbt.process_*"))),
    "state data overwritten with garbage": lambda d: _garbage(_data_file(d)),
    "state metadata deleted": lambda d: (d / "state" / "_METADATA").unlink(),
    "state metadata garbage": lambda d: (d / "state" / "_METADATA").write_bytes(b"\x00\xff\x13 not json"),
    "array metadata garbage": lambda d: _garbage(next((d / "state" / "array_metadatas").iterdir())),
    "database manifest truncated": lambda d: os.truncate(d / "state" / "manifest.ocdbt", 10),
    "B+tree node garbage": lambda d: [_garbage(p) for p in (d / "state" / "d").iterdir()],
    "config deleted": lambda d: shutil.rmtree(d / "config"),
    "config garbage": lambda d: (d / "config" / "metadata").write_bytes(b"\x00\xff"),
    "state deleted": lambda d: shutil.rmtree(d / "state"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_a_damaged_latest_step_is_skipped_for_the_previous_one(tmp_path, caplog, damage):
    directory = _write(tmp_path / "ckpt")
    DAMAGE[damage](directory / "3")
    with caplog.at_level(logging.WARNING, logger="emac_jax.train.checkpoint"):
        with Checkpointer(directory, config=CONFIG) as ck:
            assert ck.damage(3) is not None and ck.damage(2) is None
            _same(ck.restore(_state(0)), _state(2))
            assert ck.latest_step() == 2 and ck.all_steps() == [1, 2]
    [record] = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert f"checkpoint step 3 in {directory} is damaged" in record.getMessage()
    assert "resuming from step 2" in record.getMessage() and f"moved to {directory}/3.damaged" in record.getMessage()
    assert (directory / "3.damaged").is_dir() and not (directory / "3").exists()  # kept, out of orbax's way


def test_the_damage_is_named_by_its_file(tmp_path):
    directory = _write(tmp_path / "ckpt")
    data = _data_file(directory / "3")
    os.truncate(data, 100)
    (directory / "2" / "state" / "_METADATA").unlink()
    with Checkpointer(directory, config=CONFIG) as ck:
        assert re.fullmatch(rf"{re.escape(str(data))} \(holding 'w/0\.0'\) is truncated: 100 bytes, the value ends "
                            r"at byte \d{4}", ck.damage(3))
        assert ck.damage(2) == f"{directory}/2/state/_METADATA is missing"
        assert ck.damage(1) is None


def test_every_step_damaged_is_a_clear_error_naming_the_directory_and_the_fix(tmp_path):
    directory = _write(tmp_path / "ckpt")
    for step, damage in zip((1, 2, 3), ("state metadata deleted", "state data truncated", "config garbage")):
        DAMAGE[damage](directory / str(step))
    with Checkpointer(directory, config=CONFIG) as ck:
        for call in (ck.latest_step, lambda: ck.restore(_state(0))):
            with pytest.raises(CheckpointDamagedError, match=rf"every checkpoint in {directory} is damaged \(step 3: "
                               rf".*; step 2: .*; step 1: .*\)\. Delete {directory} to start this run again, or start "
                               r"it without --resume"):
                call()
    assert sorted(p.name for p in directory.iterdir()) == ["1", "2", "3"]  # nothing moved when nothing is intact


def test_a_true_config_mismatch_is_still_named(tmp_path):
    directory = _write(tmp_path / "ckpt")
    DAMAGE["state data truncated"](directory / "3")
    with Checkpointer(directory, config=dict(CONFIG, lr=1e-2)) as ck:
        with pytest.raises(CheckpointMismatchError, match=r"ckpt/2 was written with another config \(lr: saved "
                                                          r"0\.001, now 0\.01\)"):
            ck.restore(_state(0))


def test_array_data_that_fail_to_decode_name_the_step_to_move(tmp_path):
    """Overwritten past a chunk's zstd header, a step looks intact to the cheap check; its restore then says which
    step to move so that the next resume starts from the one before it (the host loop has already taken the step
    number from `latest_step`, so `restore` cannot fall back by itself)."""
    directory = _write(tmp_path / "ckpt")
    data = _data_file(directory / "3")
    raw = data.read_bytes()
    data.write_bytes(raw[:4] + b"\xff" * 16 + raw[20:])  # zstd's magic kept, its frame header broken
    with Checkpointer(directory, config=CONFIG) as ck:
        assert ck.latest_step() == 3
        with pytest.raises(CheckpointDamagedError, match=rf"{directory}/3 fits the expected state but its array data "
                           rf"do not read back .* Move or delete {directory}/3 \(the next resume starts from step 2\)"):
            ck.restore(_state(0))
    shutil.rmtree(directory / "3")
    with Checkpointer(directory, config=CONFIG) as ck:
        _same(ck.restore(_state(0)), _state(2))


def _step(state, key):
    w = state["w"] * 0.5 + jax.random.normal(key, state["w"].shape)
    return {"w": w, "n": state["n"] + 1}, {"loss": jnp.mean(w ** 2)}


def test_the_host_loop_resumes_from_the_intact_step_bit_identically(tmp_path, caplog):
    """`loop.run` takes its start from `latest_step` and saves the skipped step again."""
    key = jax.random.key(7)
    state0 = lambda: {"w": jnp.ones((40, 30)), "n": jnp.int32(0)}  # noqa: E731 - a fresh one per run: donated
    full, _ = run(_step, state0(), key=key, iterations=5, workdir=tmp_path / "full", progress=False,
                  tensorboard=False)
    run(_step, state0(), key=key, iterations=3, workdir=tmp_path / "cut", progress=False, tensorboard=False)
    DAMAGE["state data overwritten with garbage"](tmp_path / "cut" / "checkpoints" / "3")
    with caplog.at_level(logging.WARNING, logger="emac_jax.train.checkpoint"):
        resumed, rest = run(_step, state0(), key=key, iterations=5, workdir=tmp_path / "cut", resume=True,
                            progress=False, tensorboard=False)
    assert "checkpoint step 3" in caplog.text and "resuming from step 2" in caplog.text
    assert [h["iteration"] for h in rest] == [2, 3, 4]
    _same(resumed, full)
    with Checkpointer(tmp_path / "cut" / "checkpoints") as ck:
        assert ck.all_steps() == [3, 4, 5]


def test_resume_checks_the_emac_runs_before_any_stage_is_built(tmp_path, caplog, stop_at_build):
    """harness.start_run on --resume: a damaged latest EMAC+ step is skipped (warned, moved aside) before the
    pipeline is built; a run with no intact step is refused before it, naming the run and the fix."""
    from emac_jax.experiments import rt1_tamp
    from emac_jax.experiments.configs import rt1_tamp as configs

    built = stop_at_build
    config = configs.get_config("cpu")
    run_dir = _write(tmp_path / "emac" / "checkpoints")
    DAMAGE["state metadata deleted"](run_dir / "3")
    with caplog.at_level(logging.WARNING, logger="emac_jax.train.checkpoint"), pytest.raises(KeyboardInterrupt):
        rt1_tamp.main(config, tmp_path, True)
    assert len(built) == 1 and f"checkpoint step 3 in {run_dir} is damaged" in built[0]
    assert (run_dir / "3.damaged").is_dir()
    for step in (1, 2):
        DAMAGE["state data truncated"](run_dir / str(step))
    with pytest.raises(CheckpointDamagedError, match=rf"rt1_tamp: every checkpoint in {run_dir} is damaged .*"
                       r"--overwrite in place of --resume starts its EMAC\+ runs again, keeping the cached stages"):
        rt1_tamp.main(config, tmp_path, True)
    assert len(built) == 1  # refused before building


def test_resume_over_other_base_models_is_refused(tmp_path, monkeypatch, caplog):
    """harness.start_run records the shipped base models a run starts over (`base_models.json`: the folder and its
    card's sha256); a --resume that would load another card (here `$EMAC_JAX_PRETRAINED` changed: `base_models.ROOT`)
    is refused before anything is built, naming both and the fix. The same card from another folder resumes; a run
    made before the record is warned about and recorded; a scratch run records nothing."""
    import json

    from emac_jax.experiments import base_models, harness
    from emac_jax.experiments.configs import rt1_tamp as configs

    monkeypatch.setenv("EMAC_JAX_CACHE", "0")
    ours, other = tmp_path / "ours", tmp_path / "other"
    shutil.copytree(base_models.PACKAGE_ROOT / "tamp", ours / "tamp")
    shutil.copytree(base_models.PACKAGE_ROOT / "tamp", other / "tamp")
    card = json.loads((other / "tamp" / "card.json").read_text())
    (other / "tamp" / "card.json").write_text(json.dumps({**card, "commit": "0" * 40}, indent=1) + "\n")
    monkeypatch.setattr(base_models, "ROOT", ours)
    config = configs.get_config("cpu")
    assert config.base == "shipped"
    run, record = tmp_path / "run", tmp_path / "run" / "base_models.json"
    harness.start_run("rt1_tamp", config, run, False)
    recorded = json.loads(record.read_text())
    assert recorded == {"tamp": {"folder": str((ours / "tamp").resolve()),
                                 "card_sha256": base_models.sha256(ours / "tamp" / "card.json")}}
    harness.start_run("rt1_tamp", config, run, True)  # the same base models
    monkeypatch.setattr(base_models, "ROOT", other)
    with pytest.raises(ValueError, match=rf"other base models of tamp .*{re.escape(str(ours / 'tamp'))}.*"
                       rf"{re.escape(str(other / 'tamp'))}.*set EMAC_JAX_PRETRAINED={re.escape(str(ours))} .*"
                       r"start a new --workdir \(or --overwrite"):
        harness.start_run("rt1_tamp", config, run, True)
    assert json.loads(record.read_text()) == recorded  # (nothing written)
    monkeypatch.setattr(base_models, "ROOT", base_models.PACKAGE_ROOT)  # the same card, shipped: resumes
    harness.start_run("rt1_tamp", config, run, True)
    monkeypatch.setattr(base_models, "ROOT", other)
    with pytest.raises(ValueError, match="unset EMAC_JAX_PRETRAINED"):
        harness.start_run("rt1_tamp", config, run, True)
    # the package's own card changed since the run (a new shipped version): the fix is the run's checkout
    pkg = {"tamp": {"folder": str((base_models.PACKAGE_ROOT / "tamp").resolve()), "card_sha256": "0" * 64}}
    record.write_text(json.dumps(pkg))
    monkeypatch.setattr(base_models, "ROOT", base_models.PACKAGE_ROOT)
    with pytest.raises(ValueError, match="check out the commit whose emac_jax/pretrained/ the run used"):
        harness.start_run("rt1_tamp", config, run, True)
    monkeypatch.setattr(base_models, "ROOT", other)
    record.unlink()  # a run made before the record: warned, then recorded
    with caplog.at_level(logging.WARNING, logger="emac_jax.experiments"):
        harness.start_run("rt1_tamp", config, run, True)
    assert "records no base models" in caplog.text
    assert json.loads(record.read_text())["tamp"]["folder"] == str((other / "tamp").resolve())
    config.base = "scratch"
    harness.start_run("rt1_tamp", config, tmp_path / "scratch", False)
    assert not (tmp_path / "scratch" / "base_models.json").exists()


def test_a_cached_stage_with_no_intact_checkpoint_is_trained_again(tmp_path, caplog):
    params = {"a": jnp.ones((20, 20)), "b": jnp.zeros(3)}

    def init_fn(p, regex):
        return stages.TrainState(step=jnp.int32(0), trainable={"a": jnp.array(p["a"]), "b": None}, opt_state=()), \
            {"a": None, "b": p["b"]}

    def step_fn(state, frozen, data, key):
        a = state.trainable["a"] * 2.0 + data
        return state.replace(step=state.step + 1, trainable={"a": a, "b": None}), {"loss": jnp.mean(a)}

    cfg = ml_collections.ConfigDict(dict(seed=0, steps=3, ckpt_every=1, log_every=1, trainable="projection"))
    go = lambda: stages.run_stage("stage_x", cfg, {}, init_fn, step_fn, params, 1.0, tmp_path, False)  # noqa: E731
    out, _, loaded, directory = go()
    assert not loaded
    for step in (2, 3):  # the two it keeps
        DAMAGE["state metadata deleted"](directory / "checkpoints" / str(step))
    with caplog.at_level(logging.WARNING, logger="emac_jax.train.stages"):
        again, _, loaded, _ = go()
    assert not loaded and "stage_x: its cached checkpoints cannot be read" in caplog.text
    assert (directory / "checkpoints.damaged").is_dir()
    _same(again, out)
    assert go()[2]  # and cached again


def test_emac_finished_reads_the_runs_last_checkpoint(tmp_path):
    """`harness.emac_finished`, which keeps a `--resume` that only evaluates from compiling the EMAC+ step ahead:
    true only when the run's checkpoints reach the config's iterations."""
    from emac_jax.experiments import harness

    config = ml_collections.ConfigDict({"emac": {"iterations": 3}})
    assert not harness.emac_finished(config, None)
    assert not harness.emac_finished(config, tmp_path)  # no run yet
    _write(tmp_path / "emac" / "checkpoints", steps=(1, 2))
    assert not harness.emac_finished(config, tmp_path)
    _write(tmp_path / "emac" / "checkpoints", steps=(3,))
    assert harness.emac_finished(config, tmp_path)
    assert not harness.emac_finished(config, tmp_path, "emac_ce")
    config.emac.iterations = 5  # a resume that extends the run compiles its step
    assert not harness.emac_finished(config, tmp_path)
