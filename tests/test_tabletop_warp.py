"""The tabletop environments under MJX's MuJoCo Warp implementation (`impl="warp"`), on Warp's CPU backend:
config errors, `envs.core.select` over Warp's batch-shared buffers, and Warp's physics and skills against the
JAX step's. Needs NVIDIA's `warp-lang` (the `warp` extra, which CI installs)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.envs import tabletop
from emac_jax.envs.core import select
from emac_jax.envs.tabletop import experts, physics
from emac_jax.envs.tabletop.env import WARP_CONTACTS_PER_SCENE

B = 4
SMALL = dict(num_objects=3, min_objects=3, max_objects=3, stack_prob=0.0)
NACONMAX = WARP_CONTACTS_PER_SCENE * B


def _impl(impl: str) -> dict:
    return dict(impl="warp", naconmax=NACONMAX) if impl == "warp" else {}


@pytest.fixture(scope="module")
def warp():
    wp = pytest.importorskip("warp", reason='needs warp-lang: pip install -e ".[warp]"')
    wp.config.quiet = True  # no line per loaded kernel
    return wp


def test_impl_errors_name_the_key(warp):
    with pytest.raises(ValueError, match="config.impl='cuda'"):
        tabletop.make("tamp", impl="cuda")
    with pytest.raises(ValueError, match="needs config.naconmax"):
        tabletop.make("tamp", impl="warp")
    with pytest.raises(ValueError, match="naconmax"):
        tabletop.make("tamp", impl="jax", naconmax=64)


def test_select_merges_per_scene_and_keeps_warp_buffers_whole(warp):
    keys = jax.random.split(jax.random.PRNGKey(3), B)
    pred = jnp.array([True, False, True, False])
    for impl in ("jax", "warp"):
        env = tabletop.make("tamp", **_impl(impl), **SMALL)
        blank = lambda k, env=env: env.make_data().replace(qpos=jax.random.normal(k, (env.mj_model.nq,)))  # noqa
        d0, d1 = jax.vmap(blank)(keys), jax.vmap(blank)(keys[::-1])
        out = jax.jit(jax.vmap(select))(pred, (d1, d1.qpos), (d0, d0.qpos))
        want = np.where(np.asarray(pred)[:, None], np.asarray(d1.qpos), np.asarray(d0.qpos))
        np.testing.assert_array_equal(np.asarray(out[0].qpos), want)
        np.testing.assert_array_equal(np.asarray(out[1]), want)
        if impl == "warp":  # one contact buffer for the whole batch: not given a batch axis by the select
            shared = [(jax.tree_util.keystr(p), x.shape) for p, x in jax.tree_util.tree_leaves_with_path(out[0])
                      if "contact__pos" in jax.tree_util.keystr(p)]
            assert shared and all(s[0] == NACONMAX and len(s) == 2 for _, s in shared), shared


def test_warp_physics_and_expert_match_the_jax_step(warp):
    """The same scenes and the same expert under both implementations: object positions after a short push agree
    to within a millimetre, and the expert's episodes end alike (success, skills used, skills that succeeded)."""
    keys = jax.random.split(jax.random.PRNGKey(1), B)
    action = jnp.array([0.6, 0.3, -0.8, 0.0])
    got = {}
    for impl in ("jax", "warp"):
        env = tabletop.make("tamp", **_impl(impl), **SMALL)

        def push(k, env=env):
            s = env.reset(k)
            s = jax.lax.fori_loop(0, 8, lambda _, s: env.step(s, action), s)
            return physics.object_pos(s.pipeline_state, env.info)

        senv = tabletop.make_skill_env("tamp", render=False, **_impl(impl))
        # 5 of the 12 skill steps: these scenes' expert episodes take 1-4 (a done episode still steps, frozen)
        got[impl] = (jax.jit(jax.vmap(push))(keys),
                     jax.jit(jax.vmap(lambda k, senv=senv: experts.rollout(senv, k, num_steps=5)))(keys))
    (pos_j, ep_j), (pos_w, ep_w) = got["jax"], got["warp"]
    assert np.all(np.isfinite(np.asarray(pos_w)))
    np.testing.assert_allclose(np.asarray(pos_w), np.asarray(pos_j), atol=1e-3)
    for a, b in zip(ep_w, ep_j):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.asarray(ep_w[0])), ep_w  # the expert wins every episode under Warp too


def test_brax_training_wrappers_reset_warp_episodes(warp):
    """Brax's `training.wrap` (vmap, episode limit, auto-reset) over the Warp env: episodes end at the limit and
    restart from their first state, which Brax's auto-reset selects leaf by leaf (it leaves Warp's shared buffer)."""
    from brax.envs.wrappers import training as brax_training

    env = tabletop.make("tamp", **_impl("warp"), **SMALL)
    wrapped = brax_training.wrap(env, episode_length=2, action_repeat=1)
    s0 = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), B))
    step = jax.jit(wrapped.step)
    s1 = step(s0, jnp.full((B, 4), 0.5))
    s2 = step(s1, jnp.full((B, 4), 0.5))
    assert not np.any(np.asarray(s1.done)) and np.all(np.asarray(s2.done))
    assert not np.allclose(np.asarray(s1.pipeline_state.qpos), np.asarray(s0.pipeline_state.qpos))
    np.testing.assert_array_equal(np.asarray(s2.pipeline_state.qpos), np.asarray(s0.pipeline_state.qpos))
