"""The low-level tabletop Brax env: MJCF, MJX physics against MuJoCo's CPU step, grasping, Brax wrappers."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training
from mujoco import mjx

from emac_jax.envs import tabletop
from emac_jax.envs.tabletop import physics, scene


@pytest.fixture(scope="module")
def env():
    return tabletop.make("tamp", num_objects=3, min_objects=3, max_objects=3, stack_prob=0.0)


@pytest.fixture(scope="module")
def fns(env):
    return jax.jit(env.reset), jax.jit(env.step), None


def _pairs(model):
    """Geom pairs that pass MuJoCo's contype/conaffinity filter (excluding the same body)."""
    out = set()
    for a in range(model.ngeom):
        for b in range(a + 1, model.ngeom):
            if model.geom_bodyid[a] == model.geom_bodyid[b]:
                continue
            if (model.geom_contype[a] & model.geom_conaffinity[b]) or (model.geom_contype[b] & model.geom_conaffinity[a]):
                out.add((model.geom(a).name, model.geom(b).name))
    return out


def test_mjcf_is_mjx_friendly():
    model, info = scene.build_scene(tabletop.domains.scene_spec("manipulation"))
    assert model.opt.iterations == 4 and model.opt.ls_iterations == 6
    assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    assert set(model.geom_type) <= {0, 2, 3, 5, 6}  # plane, sphere, capsule, cylinder, box
    pairs = _pairs(model)
    names = {n for p in pairs for n in p}
    assert ("table", "tip") not in pairs and ("tip", "table") not in pairs
    assert not any("bowl" in a and b == "table" or "bowl" in b and a == "table" for a, b in pairs)
    # Cylinders (looks only) never collide; their box proxies do.
    assert not any(n in names for n in ("obj_3", "obj_4"))
    assert ("table", "obj_3_col") in pairs and ("tip", "obj_0") in pairs
    # 5 objects: 10 object pairs + 5 with the table + 5 with the tip + receptacle pairs; nothing else.
    obj = [p for p in pairs if p[0].startswith("obj") and p[1].startswith("obj")]
    assert len(obj) == 10
    mjx.put_model(model)  # MJX accepts the scene
    with pytest.raises(ValueError, match="colour"):
        scene.build_mjcf(scene.SceneSpec(objects=(scene.ObjectSpec("mauve", "block", (0.02, 0.02, 0.02)),)))
    assert info.num_objects == 5


def test_mjx_step_matches_mujoco_cpu(env, fns):
    """Replays the env's control steps (mocap target, grasp state) in MuJoCo C and compares qpos."""
    reset, step, _ = fns
    state = reset(jax.random.PRNGKey(0))
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.pipeline_state.qpos)
    d.mocap_pos[:] = np.asarray(state.pipeline_state.mocap_pos)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    for t in range(12):
        a = rng.uniform(-1, 1, 4).astype(np.float32)
        a[3] = -1
        state = step(state, jnp.asarray(a))
        d.mocap_pos[:] = np.asarray(state.pipeline_state.mocap_pos)
        d.eq_active[:] = np.asarray(state.pipeline_state.eq_active)
        for _ in range(env.config.n_substeps):
            mujoco.mj_step(m, d)
    np.testing.assert_allclose(np.asarray(state.pipeline_state.qpos), d.qpos, atol=2e-3)
    # The tip moved by the clipped action scale.
    assert np.all(np.isfinite(np.asarray(state.obs)))


def test_grasp_lift_release(env, fns):
    """Continuous actions: go above a block, down, close, lift (it comes along), open (it falls back)."""
    reset, step, _ = fns
    state = reset(jax.random.PRNGKey(3))
    info = env.info
    data = state.pipeline_state
    i = int(np.argmax(np.asarray(physics.present(data, info))))
    p = np.asarray(physics.object_pos(data, info)[i])
    top = p[2] + info.obj_half[i, 2]
    above = np.array([p[0], p[1], top + scene.TIP_RADIUS + 0.05], np.float32)
    at = np.array([p[0], p[1], top + scene.TIP_RADIUS + 0.002], np.float32)
    lifted = above + np.array([0, 0, 0.08], np.float32)
    scale = env.config.action_scale

    def go(state, target, grip, n):
        for _ in range(n):
            tip = np.asarray(physics.tip_pos(state.pipeline_state, info))
            a = np.append(np.clip((target - tip) / scale, -1, 1), 1.0 if grip else -1.0)
            state = step(state, jnp.asarray(a, jnp.float32))
        return state

    state = go(state, above, False, 25)
    state = go(state, at, False, 6)
    state = go(state, at, True, 2)
    state = go(state, lifted, True, 12)
    data = state.pipeline_state
    assert int(physics.held_object(data, info)) == i
    assert float(state.obs[3]) == 1.0  # the observation says it holds something
    z_held = float(physics.object_pos(data, info)[i, 2])
    assert z_held > p[2] + 0.1  # lifted with the tip
    np.testing.assert_allclose(z_held, lifted[2] - info.tip_offset[i], atol=0.01)
    state = go(state, lifted, False, 40)
    data = state.pipeline_state
    assert int(physics.held_object(data, info)) == -1
    np.testing.assert_allclose(float(physics.object_pos(data, info)[i, 2]), p[2], atol=3e-3)  # fell back down
    # Closing the gripper in the air grasps nothing.
    state = go(state, lifted, True, 2)
    assert int(physics.held_object(state.pipeline_state, info)) == -1
    assert float(state.metrics["lift"]) >= 0.0


def test_brax_training_wrap_and_vmap(env, fns):
    reset, _, _ = fns
    w = brax_training.wrap(env, episode_length=3)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    s = jax.jit(w.reset)(keys)
    obs0 = np.asarray(s.obs)
    assert s.obs.shape == (2, env.observation_size)
    wstep = jax.jit(w.step)
    for t in range(3):
        s = wstep(s, jnp.ones((2, 4)) * 0.5)
    np.testing.assert_array_equal(np.asarray(s.done), [1.0, 1.0])  # episode length reached
    np.testing.assert_allclose(np.asarray(s.obs), obs0, atol=1e-6)  # auto-reset to the first observation
    s = wstep(s, jnp.zeros((2, 4)))
    np.testing.assert_array_equal(np.asarray(s.info["steps"]), [1, 1])  # a new episode
    # The vmapped reset equals resets one by one (same keys).
    for b in range(2):
        np.testing.assert_allclose(np.asarray(reset(keys[b]).obs), obs0[b], atol=1e-6)


def test_config_errors_name_the_key():
    with pytest.raises(KeyError, match="num_blocks"):
        tabletop.make("tamp", num_blocks=3)
    with pytest.raises(ValueError, match="kitchen"):
        tabletop.make("kitchen")
