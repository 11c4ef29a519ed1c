"""Run by test_emac_devices.py in a fresh process with 4 fake CPU devices (XLA_FLAGS is read at JAX's start).

4 members of the tiny EMAC+ run, each its own seed and its own settings (DPO beta, learning-rate scale, visual and
text noise, and each of the four combinations of the replan and expert fine-tuning switches: all values of the
state): one iteration of `jax.vmap(step)` sharded over the 4 devices (one member each) against 4 solo single-device
runs of the same step; then a second sharded iteration (outputs stay sharded, no retrace). (4 devices, not 8: the
same SPMD program and checks; with 8 fake devices on the 2-core CPU this test took 518 s of the suite's run, most
of it the sharded iteration. `experiments/benchmarks/scaling.py` runs 1, 2, 4 and 8.)
Prints `OK <max abs difference>` or raises.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

from emac_jax.testing import DISCRETE_METRICS, tiny_emac
from emac_jax.train import sharding
from emac_jax.train.emac import make_emac

N_SEEDS = 4


def main():
    assert len(jax.devices()) == N_SEEDS, jax.devices()
    config, env, kw = tiny_emac("tiny")
    init, step = make_emac(config, env, **kw)
    seeds = jax.random.split(jax.random.key(11), N_SEEDS)
    keys = jax.random.split(jax.random.key(12), N_SEEDS)
    states = jax.jit(jax.vmap(init))(seeds)
    settings = [dict(beta=(0.05, 0.1, 0.5, 1.0)[i], lr_scale=(0.5, 1.0, 2.0, 1.0)[i],
                     visual_noise=(0.0, 0.2, 0.0, 0.2)[i], text_noise=(0.0, 0.0, 0.1, 0.1)[i]) for i in range(N_SEEDS)]
    switches = [dict(replan=bool(i % 2), expert_finetune=bool((i // 2) % 2)) for i in range(N_SEEDS)]
    row = lambda t, i: jax.tree.map(lambda x: x[i], t)  # noqa: E731
    members = [row(states, i).with_hyper(**settings[i]).with_switches(**switches[i]) for i in range(N_SEEDS)]
    states = jax.tree.map(lambda *x: jnp.stack(x), *members)

    t0 = time.perf_counter()
    solo = jax.jit(step)
    solo_out = [jax.device_get(solo(row(states, i), keys[i])) for i in range(N_SEEDS)]
    print(f"solo runs {time.perf_counter() - t0:.1f}s", flush=True)

    traces = []

    def counted(s, k):
        traces.append(1)
        return jax.vmap(step)(s, k)

    mesh = sharding.data_mesh()
    many = sharding.jit_sharded(counted, mesh, leading_axes=2)
    t0 = time.perf_counter()
    sharded_states = sharding.shard_leading(states, mesh)
    sharded_keys = sharding.shard_leading(keys, mesh)
    out_states, out_metrics = many(sharded_states, sharded_keys)
    leaf = jax.tree.leaves(out_states.vlm.trainable)[0]
    assert len(leaf.sharding.device_set) == N_SEEDS, leaf.sharding
    got = jax.device_get((out_states, out_metrics))
    print(f"sharded run {time.perf_counter() - t0:.1f}s", flush=True)

    worst = 0.0
    for i in range(N_SEEDS):
        s_solo, m_solo = solo_out[i]
        s_many, m_many = row(got[0], i), row(got[1], i)
        for k in DISCRETE_METRICS:
            assert m_solo[k] == m_many[k], (i, k, m_solo[k], m_many[k])
        for a, b in zip(jax.tree.leaves(s_solo), jax.tree.leaves(s_many)):
            a, b = np.asarray(a), np.asarray(b)
            if a.dtype.kind in "biu" or a.dtype == bool:
                assert np.array_equal(a, b), (i, a.dtype, a.shape)
            else:
                np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
                worst = max(worst, float(np.max(np.abs(a - b))) if a.size else 0.0)
        for k in m_solo:
            if k == "dpo/accuracies":  # share of pairs with margin > 0: pairs where the agent agreed with the
                continue               # expert have chosen == rejected, margin 0 up to rounding (either side)
            np.testing.assert_allclose(m_solo[k], m_many[k], rtol=1e-4, atol=1e-5, err_msg=f"seed {i} {k}")

    keys2 = sharding.shard_leading(jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys), mesh)
    out2, m2 = many(out_states, keys2)
    assert len(traces) == 1, len(traces)
    assert np.all(np.asarray(jax.device_get(out2.iteration)) == 2)
    assert len(jax.tree.leaves(out2.buffer)[0].sharding.device_set) == N_SEEDS
    print(f"OK {worst:.3e}")


if __name__ == "__main__":
    main()
