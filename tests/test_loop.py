"""The host loop: resume is bit-identical (also after a save cut short), NaN stops without overwriting, no retrace."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from emac_jax.train.loop import NonFiniteError, read_metrics, run

TX = optax.adam(0.1)
TRACES = []


def make_state():
    w = jnp.ones((3,))
    return {"w": w, "opt": TX.init(w), "seen": jnp.zeros((4,), jnp.int32)}


def step(state, key):
    TRACES.append(1)
    x = jax.random.normal(key, (3,))
    loss, g = jax.value_and_grad(lambda w: jnp.sum((w - x) ** 2))(state["w"])
    upd, opt = TX.update(g, state["opt"])
    seen = state["seen"].at[jax.random.randint(key, (), 0, 4)].add(1)
    return {"w": optax.apply_updates(state["w"], upd), "opt": opt, "seen": seen}, {"loss": loss, "w0": state["w"][0]}


def nan_at(k):
    def f(state, key):
        state, m = step(state, key)
        return state, {**m, "loss": jnp.where(m["w0"] == m["w0"], m["loss"], 0.0) / (state["seen"].sum() != k)}
    return f


def assert_same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_resume_is_bit_identical(tmp_path):
    key = jax.random.key(3)
    full, hist = run(step, make_state(), key=key, iterations=4, workdir=tmp_path / "a", progress=False)
    _, first = run(step, make_state(), key=key, iterations=2, workdir=tmp_path / "b", progress=False)
    resumed, rest = run(step, make_state(), key=key, iterations=4, workdir=tmp_path / "b", resume=True,
                        progress=False)
    assert [r["iteration"] for r in rest] == [2, 3]
    assert_same(full, resumed)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "time_s"} for r in rows]
    assert strip(first + rest) == strip(hist)
    assert strip(read_metrics(tmp_path / "b")) == strip(hist)
    assert (tmp_path / "b" / "tb").is_dir()


def test_resume_after_a_save_cut_short(tmp_path):
    """A kill during the save of iteration 3 leaves orbax's temporary folder; resume starts from 2, as it must."""
    key = jax.random.key(5)
    full, _ = run(step, make_state(), key=key, iterations=4, progress=False)
    run(step, make_state(), key=key, iterations=2, workdir=tmp_path, progress=False)
    partial = tmp_path / "checkpoints" / "3.orbax-checkpoint-tmp-1765000000"
    (partial / "state").mkdir(parents=True)
    (partial / "state" / "half_written").write_bytes(b"\0" * 10)
    with (tmp_path / "metrics.jsonl").open("a") as f:  # the killed iteration had logged its metrics
        f.write(json.dumps({"iteration": 2, "loss": -1.0}) + "\n")
    resumed, rest = run(step, make_state(), key=key, iterations=4, workdir=tmp_path, resume=True, progress=False)
    assert rest[0]["iteration"] == 2
    assert_same(full, resumed)
    assert [r["iteration"] for r in read_metrics(tmp_path)] == [0, 1, 2, 3]


def test_nan_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    key = jax.random.key(0)
    with pytest.raises(NonFiniteError, match=r"iteration 2: non-finite loss.*last good checkpoint is iteration 2"):
        run(nan_at(3), make_state(), key=key, iterations=5, workdir=tmp_path, progress=False)
    steps = sorted(int(p.name) for p in (tmp_path / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [1, 2]
    assert [r["iteration"] for r in read_metrics(tmp_path)] == [0, 1]


def test_refuses_to_overwrite_and_compiles_once(tmp_path):
    TRACES.clear()
    fresh = lambda state, key: step(state, key)  # a new function: nothing cached from the other tests
    run(fresh, make_state(), key=jax.random.key(1), iterations=3, workdir=tmp_path, progress=False)
    assert len(TRACES) == 1
    with pytest.raises(FileExistsError, match="resume"):
        run(step, make_state(), key=jax.random.key(1), iterations=3, workdir=tmp_path, progress=False)
    with pytest.raises(ValueError, match="checkpoint_every"):
        run(step, make_state(), key=jax.random.key(1), iterations=3, checkpoint_every=0)
