"""The low-level tabletop environment: a `brax.envs.Env` with continuous end-effector actions.

    action: float32[4] in [-1, 1]: tip displacement (x, y, z) in units of `action_scale` metres per control
            step, and the gripper (> 0 closes it).
    obs:    float32[obs_size] (see `TabletopEnv.observation`).

Each episode has a target object and a goal position on the table; the reward mixes reaching the target,
lifting it and pushing it to the goal with the config's weights. `pipeline_state` is the `mjx.Data`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
from brax.envs.base import Env, State
from mujoco import mjx

from emac_jax.envs.tabletop import physics
from emac_jax.envs.tabletop.domains import default_config, scene_spec
from emac_jax.envs.tabletop.layout import sample_layout
from emac_jax.envs.tabletop.scene import TABLE_X, TABLE_Y, build_scene

__all__ = ["TabletopEnv", "GRIPPER_START", "WARP_CONTACTS_PER_SCENE", "warp_data"]

GRIPPER_START = (0.0, -0.1, 0.15)
IMPLS = ("jax", "warp")
WARP_CONTACTS_PER_SCENE = 96  # contact slots per scene for the njmax default (64 reset TAMP scenes: 28 on average)


def _check_impl(config: ml_collections.ConfigDict) -> None:
    if config.impl not in IMPLS:
        raise ValueError(f"config.impl={config.impl!r}; use one of {IMPLS}")
    if config.impl != "warp":
        for key in ("naconmax", "njmax"):
            if config[key] is not None:
                raise ValueError(f'config.{key}={config[key]!r} sizes MuJoCo Warp\'s buffers and applies only with '
                                 f'config.impl="warp" (impl={config.impl!r}); leave it unset')
        return
    from mujoco.mjx import warp as mjx_warp

    if not mjx_warp.WARP_INSTALLED:
        raise ImportError('config.impl="warp" runs MJX on MuJoCo Warp, which needs NVIDIA\'s warp-lang package: '
                          'pip install "emac_jax[warp]" (or use impl="jax")')
    if config.naconmax is None or config.naconmax < 1:
        raise ValueError(f'config.impl="warp" needs config.naconmax, the contact capacity of the whole vmapped '
                         f"batch (Warp shares one contact buffer among the scenes); got {config.naconmax!r}. Set "
                         f"it to {WARP_CONTACTS_PER_SCENE} x the number of scenes you vmap over.")


def _quiet_iteration_limits(mjx_model: mjx.Model) -> mjx.Model:
    """Warp prints a warning whenever the solver stops at its iteration limit. These scenes run a fixed, small
    number of iterations on purpose (as MJX's JAX step does, silently), so those two warnings are turned off;
    Warp still warns of every buffer overflow (contacts beyond `naconmax`, rows beyond `njmax`)."""
    import mujoco.mjx.third_party.mujoco_warp as mjw

    limits = mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS
    opt = mjx_model.opt
    warn = int(opt._impl.warn_overflow) & ~int(limits)
    return mjx_model.replace(opt=opt.replace(_impl=opt._impl.replace(warn_overflow=warn)))


def warp_data(mj_model, naconmax: int, njmax: int | None = None) -> mjx.Data:
    """A blank `mjx.Data` of `mj_model` for MJX's Warp implementation: a contact buffer of `naconmax` contacts that
    the whole vmapped batch shares, and `njmax` constraint rows per scene (None: 4 per contact slot of a scene, for
    `WARP_CONTACTS_PER_SCENE` slots, plus 6 per weld)."""
    njmax = njmax or 4 * WARP_CONTACTS_PER_SCENE + 6 * mj_model.neq
    return mjx.make_data(mj_model, impl="warp", naconmax=naconmax, njmax=njmax)


class TabletopEnv(Env):
    """MJX tabletop environment of one domain (`tamp`, `push` or `manipulation`).

    Attributes:
      config: the locked `ConfigDict` (see `domains.default_config`).
      mj_model: the compiled `mujoco.MjModel`; mjx_model: its `mjx.Model`; info: the `SceneInfo`.
    """

    def __init__(self, config: ml_collections.ConfigDict):
        self.config = config
        self.mj_model, self.info = build_scene(scene_spec(config.domain, config.num_objects))
        _check_impl(config)
        self.mjx_model = mjx.put_model(self.mj_model, impl=config.impl)
        if config.impl == "warp":
            self.mjx_model = _quiet_iteration_limits(self.mjx_model)
        self._qpos0 = jnp.asarray(self.mj_model.qpos0, jnp.float32)

    # ----------------------------------------------------------------------------------------- physics state
    def make_data(self) -> mjx.Data:
        """A blank `mjx.Data` of this scene (the model's `qpos0`, no forward pass) for the configured `impl`: under
        Warp, sized by `config.naconmax` and `config.njmax` (see `warp_data`)."""
        if self.config.impl != "warp":
            return mjx.make_data(self.mjx_model)
        return warp_data(self.mj_model, self.config.naconmax, self.config.njmax)

    def init_data(self, rng: jax.Array) -> tuple[mjx.Data, jax.Array]:
        """A fresh `mjx.Data` with a random layout; returns (data, active bool[N])."""
        qpos, bowl_pos, active = sample_layout(rng, self._qpos0, self.info, self.config)
        data = self.make_data()
        mocap = data.mocap_pos.at[self.info.gripper_mocap].set(jnp.asarray(GRIPPER_START))
        if len(self.info.bowl_mocap):
            mocap = mocap.at[self.info.bowl_mocap].set(bowl_pos)
        data = data.replace(qpos=qpos, mocap_pos=mocap)
        data = mjx.forward(self.mjx_model, data)
        return data, active

    def physics_step(self, data: mjx.Data, target: jax.Array, grip: jax.Array) -> mjx.Data:
        """One control step (`n_substeps` physics steps) towards tip `target` float32[3] with `grip` bool[]."""
        return physics.control_step(self.mjx_model, data, target, grip, self.info, self.config.n_substeps)

    # ---------------------------------------------------------------------------------------------- Brax API
    def reset(self, rng: jax.Array) -> State:
        k_layout, k_target, k_goal, k_next = jax.random.split(rng, 4)
        data, active = self.init_data(k_layout)
        target = jax.random.categorical(k_target, jnp.where(active, 0.0, -jnp.inf)).astype(jnp.int32)
        goal = jax.random.uniform(
            k_goal, (2,), minval=jnp.array([-TABLE_X + 0.08, -TABLE_Y + 0.08]),
            maxval=jnp.array([TABLE_X - 0.08, TABLE_Y - 0.08]),
        )
        start_z = physics.object_pos(data, self.info)[target, 2]
        info = {"rng": k_next, "target": target, "goal": goal, "start_z": start_z}
        reward, metrics = self._reward(data, info)
        return State(
            pipeline_state=data,
            obs=self.observation(data, info),
            reward=jnp.float32(0.0),
            done=jnp.float32(0.0),
            metrics=metrics,
            info=info,
        )

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(action, -1.0, 1.0)
        data = state.pipeline_state
        tip = physics.tip_pos(data, self.info)
        data = self.physics_step(data, tip + action[:3] * self.config.action_scale, action[3] > 0)
        reward, metrics = self._reward(data, state.info)
        bad = ~jnp.all(jnp.isfinite(data.qpos))
        return state.replace(
            pipeline_state=data,
            obs=self.observation(data, state.info),
            reward=jnp.where(bad, 0.0, reward),
            done=bad.astype(jnp.float32),
            metrics={**state.metrics, **metrics},  # keep keys wrappers added (e.g. PPO's "reward")
        )

    def observation(self, data: mjx.Data, info: dict) -> jax.Array:
        """float32[9 + 4 N], the low-level observation.

        Layout: tip xyz (3), holding anything (1), target xyz minus tip (3), goal xy minus target xy (2),
        for each object its xyz (3 N) and whether it is held (N); parked objects read as zeros.
        """
        pos = physics.object_pos(data, self.info)
        pres = physics.present(data, self.info)
        held = physics.held_object(data, self.info)
        tip = physics.tip_pos(data, self.info)
        t = pos[info["target"]]
        n = self.info.num_objects
        return jnp.concatenate([
            tip,
            (held >= 0).astype(jnp.float32)[None],
            t - tip,
            info["goal"] - t[:2],
            jnp.where(pres[:, None], pos, 0.0).reshape(-1),
            (jnp.arange(n) == held).astype(jnp.float32),
        ])

    def _reward(self, data: mjx.Data, info: dict) -> tuple[jax.Array, dict]:
        w = self.config.reward
        pos = physics.object_pos(data, self.info)
        ext = physics.object_extent(data, self.info)
        t = info["target"]
        top = pos[t] + jnp.array([0.0, 0.0, 1.0]) * ext[t, 2]
        reach = jnp.linalg.norm(physics.tip_pos(data, self.info) - top - jnp.array([0, 0, physics.TIP_RADIUS]))
        push = jnp.linalg.norm(pos[t, :2] - info["goal"])
        lift = jnp.clip(pos[t, 2] - info["start_z"], 0.0, 0.1)
        success = (push < self.config.goal_tol).astype(jnp.float32)
        reward = -w.reach * reach - w.push * push + w.lift * lift + w.success * success
        metrics = {"reach_dist": reach, "goal_dist": push, "lift": lift, "success": success}
        return reward, metrics

    @property
    def observation_size(self) -> int:
        return 9 + 4 * self.info.num_objects

    @property
    def action_size(self) -> int:
        return 4

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.mj_model.opt.timestep * self.config.n_substeps


def make_env(name: str, **overrides) -> TabletopEnv:
    """`TabletopEnv` for domain `name` with `default_config(name)` updated by `overrides`."""
    cfg = default_config(name)
    cfg.unlock()
    for k, v in overrides.items():
        if k not in cfg:
            raise KeyError(f"unknown tabletop config key {k!r} for {name!r}; known keys: {sorted(cfg.keys())}")
        if isinstance(v, dict):
            cfg[k].update(v)
        else:
            cfg[k] = v
    cfg.lock()
    return TabletopEnv(cfg)
