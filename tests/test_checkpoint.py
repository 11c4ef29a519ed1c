"""Checkpointer: round trip, keep-last-k, atomic saves, config and tree mismatches named."""

import dataclasses
import gc

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax import lora, optim
from emac_jax.nn import DecoderLM, get_preset
from emac_jax.train.checkpoint import Checkpointer, CheckpointMismatchError, cache_key


def _state():
    cfg = get_preset("tiny").lm
    params = jax.jit(DecoderLM(cfg).init)(jax.random.key(0), jnp.ones((1, 4), jnp.int32))["params"]
    adapters = lora.lora_init(jax.random.key(1), params)
    tx = optim.adamw(1e-3, total_steps=10)
    return {"params": params, "adapters": adapters, "opt": tx.init(adapters), "step": jnp.int32(3),
            "key": jax.random.key_data(jax.random.key(5))}


def _same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    assert jax.tree.structure(a) == jax.tree.structure(b)


def test_round_trip_keep_last_and_config(tmp_path):
    state = _state()
    config = {"preset": "tiny", "lr": 1e-3}
    ck = Checkpointer(tmp_path / "ckpt", config=config, max_to_keep=2)
    assert ck.restore(state) is None
    for step in (1, 2, 3):
        ck.save(step, state)
    assert ck.all_steps() == [2, 3] and ck.latest_step() == 3
    assert (tmp_path / "ckpt" / "3" / "config").exists()
    _same(ck.restore(state), state)
    # a second process (a resumed run) sees the same
    ck.close()
    with Checkpointer(tmp_path / "ckpt", config=config) as again:
        _same(again.restore(jax.eval_shape(lambda: state)), state)


def test_incomplete_save_is_ignored(tmp_path):
    state = _state()
    with Checkpointer(tmp_path / "ckpt", config={"a": 1}) as ck:
        ck.save(1, state)
    # what a kill during a save leaves: orbax's temporary directory for step 2, never renamed
    (tmp_path / "ckpt" / "2.orbax-checkpoint-tmp-1234").mkdir()
    with Checkpointer(tmp_path / "ckpt", config={"a": 1}) as again:
        assert again.latest_step() == 1
        _same(again.restore(state), state)


@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")
def test_mismatches_are_named(tmp_path):
    state = _state()
    cfg = {"preset": "tiny", "lr": 1e-3}
    with Checkpointer(tmp_path / "c", config=cfg) as ck:
        ck.save(1, state)
    with pytest.raises(CheckpointMismatchError, match="lr: saved 0.001, now 0.01"):
        with Checkpointer(tmp_path / "c", config=dict(cfg, lr=1e-2)) as ck:
            ck.restore(state)
    wider = dict(state, params=jax.tree.map(lambda x: jnp.zeros((*x.shape[:-1], x.shape[-1] + 1)), state["params"]))
    fewer = dict(state, params={k: v for k, v in state["params"].items() if k != "lm_head"})
    more = dict(state, extra=jnp.zeros(2))
    for other, match in ((wider, r"does not fit the expected state: leaf 'params/.*' has shape \(\d+, \d+\) in the "
                                 r"checkpoint, \(\d+, \d+\) expected"),
                         (fewer, r"leaf 'params/lm_head/kernel' is in the checkpoint but not in the expected state"),
                         (more, r"leaf 'extra' is missing from the checkpoint")):
        with pytest.raises(CheckpointMismatchError, match=match):
            with Checkpointer(tmp_path / "c", config=cfg) as ck:
                ck.restore(other)
    gc.collect()  # an orbax restore abandoned part-way would warn here, from its dangling reads


def test_cache_key_is_stable_and_sensitive():
    a = get_preset("tiny")
    assert cache_key(a) == cache_key(get_preset("tiny"))
    assert cache_key(a) != cache_key(dataclasses.replace(a, lm=dataclasses.replace(a.lm, num_layers=3)))
    assert cache_key({"x": 1, "y": 2}) == cache_key({"y": 2, "x": 1})


def test_restore_keeps_placement_and_typed_keys_so_the_step_does_not_recompile(tmp_path):
    step = jax.jit(lambda s: {"w": s["w"] * 2.0, "key": jax.random.split(s["key"])[0]})
    state = step({"w": jnp.ones(3), "key": jax.random.key(0)})  # outputs of a one-device jit: uncommitted
    assert not state["w"].committed
    with Checkpointer(tmp_path / "c") as ck:
        ck.save(1, state)
    with Checkpointer(tmp_path / "c") as ck:
        restored = ck.restore(state)
    assert jax.dtypes.issubdtype(restored["key"].dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(jax.random.key_data(restored["key"]), jax.random.key_data(state["key"]))
    assert [x.committed for x in jax.tree.leaves(restored)] == [x.committed for x in jax.tree.leaves(state)]
    step(state)
    n = step._cache_size()
    step(restored)  # orbax returns committed arrays; jit would key a second compilation on that
    assert step._cache_size() == n
    committed = jax.device_put(state, jax.devices()[0])  # committed templates are left as orbax places them
    with Checkpointer(tmp_path / "c") as ck:
        assert all(x.committed for x in jax.tree.leaves(ck.restore(committed)))
