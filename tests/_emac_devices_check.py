"""The sharded half of test_emac.py's devices test, run in a fresh process with 4 fake CPU devices (XLA_FLAGS is read
at JAX's start): `python tests/_emac_devices_check.py <members.npz>`.

4 members of the tiny EMAC+ run, each its own seed and its own settings (DPO beta, learning-rate scale, visual and
text noise, and each of the four combinations of the replan and expert fine-tuning switches: all values of the
state; `members`). The test computes their solo single-device runs with test_emac.py's compiled step (compiled once
for the module) and writes them with the members beside them (`save`); this process runs one iteration of
`jax.vmap(step)` sharded over the 4 devices (one member each), checks it against the solo runs, then a second sharded
iteration (outputs stay sharded, no retrace). (4 devices, not 8: the same SPMD program and checks; with 8 fake
devices on the 2-core CPU this test took 518 s of the suite's run, most of it the sharded iteration.
`experiments/benchmarks/scaling.py` runs 1, 2, 4 and 8.)
Prints `OK <max abs difference>` or raises.
"""

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

N_MEMBERS = 4


def members(jinit):
    """The 4 members' states (from the compiled `init`, with their settings and switches) and their step keys."""
    seeds = jax.random.split(jax.random.key(11), N_MEMBERS)
    keys = jax.random.split(jax.random.key(12), N_MEMBERS)
    settings = [dict(beta=(0.05, 0.1, 0.5, 1.0)[i], lr_scale=(0.5, 1.0, 2.0, 1.0)[i],
                     visual_noise=(0.0, 0.2, 0.0, 0.2)[i], text_noise=(0.0, 0.0, 0.1, 0.1)[i]) for i in range(N_MEMBERS)]
    switches = [dict(replan=bool(i % 2), expert_finetune=bool((i // 2) % 2)) for i in range(N_MEMBERS)]
    return [jinit(seeds[i]).with_hyper(**settings[i]).with_switches(**switches[i]) for i in range(N_MEMBERS)], keys


def _arrays(tree):
    """`tree`'s leaves as numpy arrays (PRNG keys as their key data)."""
    leaves = [jnp.asarray(x) for x in jax.tree.leaves(tree)]
    return [np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x) for x in leaves]


def _flat(prefix, tree):
    return {f"{prefix}/{i}": x for i, x in enumerate(_arrays(tree))}


def _unflat(data, prefix, like):
    leaves, treedef = jax.tree.flatten(like)
    got = []
    for i, want in enumerate(leaves):
        x = data[f"{prefix}/{i}"]
        got.append(jax.random.wrap_key_data(x) if jnp.issubdtype(want.dtype, jax.dtypes.prng_key) else x)
    return jax.tree.unflatten(treedef, got)


def save(path, states, keys, solo):
    """Writes the members (a list of states), their keys and their solo `(state, metrics)` outputs to `path`."""
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *states)
    data = {**_flat("states", stacked), **_flat("keys", keys)}
    for i, (s, m) in enumerate(solo):
        data.update(_flat(f"solo{i}/state", s))
        data.update({f"solo{i}/metric/{k}": np.asarray(v) for k, v in m.items()})
    np.savez(path, **data)


def main(path):
    from emac_jax.testing import DISCRETE_METRICS, tiny_emac
    from emac_jax.train import sharding
    from emac_jax.train.emac import make_emac

    assert len(jax.devices()) == N_MEMBERS, jax.devices()
    config, env, kw = tiny_emac("tiny")
    init, step = make_emac(config, env, **kw)
    many_like = jax.eval_shape(jax.vmap(init), jax.random.split(jax.random.key(0), N_MEMBERS))
    data = np.load(path)
    states = _unflat(data, "states", many_like)
    keys = jax.random.wrap_key_data(data["keys/0"])
    solo_out = []  # (the state's leaves, the metrics) of each member's solo run
    for i in range(N_MEMBERS):
        leaves = [data[k] for k in sorted((k for k in data.files if k.startswith(f"solo{i}/state/")),
                                          key=lambda k: int(k.rsplit("/", 1)[1]))]
        metrics = {k.split("/", 2)[2]: data[k] for k in data.files if k.startswith(f"solo{i}/metric/")}
        solo_out.append((leaves, metrics))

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
    assert len(leaf.sharding.device_set) == N_MEMBERS, leaf.sharding
    got = jax.device_get((out_states, out_metrics))
    print(f"sharded run {time.perf_counter() - t0:.1f}s", flush=True)

    row = lambda t, i: jax.tree.map(lambda x: x[i], t)  # noqa: E731
    worst = 0.0
    for i in range(N_MEMBERS):
        s_solo, m_solo = solo_out[i]
        s_many, m_many = row(got[0], i), row(got[1], i)
        for k in DISCRETE_METRICS:
            assert m_solo[k] == m_many[k], (i, k, m_solo[k], m_many[k])
        many_leaves = _arrays(s_many)
        assert len(s_solo) == len(many_leaves), (len(s_solo), len(many_leaves))
        for a, b in zip(s_solo, many_leaves):
            if a.dtype.kind in "biu" or a.dtype == bool:
                assert np.array_equal(a, b), (i, a.dtype, a.shape)
            else:
                np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
                worst = max(worst, float(np.max(np.abs(a - b))) if a.size else 0.0)
        assert set(m_solo) == set(m_many), (set(m_solo) ^ set(m_many))
        for k in m_solo:
            if k == "dpo/accuracies":  # share of pairs with margin > 0: pairs where the agent agreed with the
                continue               # expert have chosen == rejected, margin 0 up to rounding (either side)
            np.testing.assert_allclose(m_solo[k], m_many[k], rtol=1e-4, atol=1e-5, err_msg=f"member {i} {k}")

    keys2 = sharding.shard_leading(jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys), mesh)
    out2, m2 = many(out_states, keys2)
    assert len(traces) == 1, len(traces)
    assert np.all(np.asarray(jax.device_get(out2.iteration)) == 2)
    assert len(jax.tree.leaves(out2.buffer)[0].sharding.device_set) == N_MEMBERS
    print(f"OK {worst:.3e}")


if __name__ == "__main__":
    main(sys.argv[1])
