"""The skill-level tabletop environment (the level EMAC+ acts at), an `emac_jax.envs.protocol.Env`.

    reset(rng) -> State;  step(state, action int32[]) -> State

An action is an action-dictionary id. `step` runs the skill's controller for `SKILL_STEPS + settle` control
steps (each `n_substeps` physics steps) in a `lax.scan`, judges the skill's success from physics, and returns
an `Observation` with the camera image, the feedback plus `describe(state)` tokens and the task tokens. A
skill with impossible arguments moves nothing and answers `nothing happens .`; NaN physics ends the episode
with the previous state kept. Reward: `reward.task_success` when the task is achieved (then done), plus
`reward.skill_failure` for each failed or impossible skill.

`state.info`: rng, task (int32[]), task_args int32[4], pos0 float32[N, 3], cont0 bool[N, 2], steps int32[],
skill_success bool[], skill_possible bool[], task_success bool[].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from brax.envs.base import State

from emac_jax.envs.core import Observation, select
from emac_jax.envs.protocol import Env
from emac_jax.envs.tabletop import camera, physics, skills, tasks, text
from emac_jax.envs.tabletop.env import TabletopEnv

__all__ = ["SkillEnv"]

FEEDBACK_LEN = 16


# Config keys that only change how `reset` lays out a scene (see `SkillEnv.same_dynamics`).
LAYOUT_KEYS = ("min_objects", "max_objects", "stack_prob", "max_stack", "upright_prob", "in_bowl_prob",
               "drawer_open_prob")


class SkillEnv(Env):
    """Skill-level environment over a `TabletopEnv`.

    Attributes:
      env: the physics environment; dictionary: the `ActionDictionary`; tasks: the `TaskTable`;
      num_actions: A; camera: the `camera.Camera` (None when `config.render` is False).
    """

    def __init__(self, env: TabletopEnv, reward: ml_collections.ConfigDict | None = None):
        self.env = env
        self.config = env.config
        self.info = env.info
        self.domain = env.config.domain
        self.dictionary = skills.make_dictionary(self.info, self.domain)
        self.tasks = tasks.make_tasks(self.info, self.domain, self.dictionary)
        self.table = jnp.asarray(self.dictionary.table)
        self.reward_cfg = reward or ml_collections.ConfigDict(dict(task_success=1.0, skill_failure=0.0))
        size = self.config.image_size
        self.camera = camera.make_camera(env.mj_model, "main", size) if self.config.render else None
        fb = [text.encode(t + " : done .") for t in self.dictionary.texts]
        self._fb_len = np.array([len(f) for f in fb], np.int32)
        width = max(self._fb_len.max(), FEEDBACK_LEN)
        self._fb = np.stack([np.pad(f, (0, width - len(f))) for f in fb])
        self._fb_width = int(width)
        cmds = [text.encode(t) for t in self.dictionary.texts]  # the command table: the dictionary's texts
        self._cmd_len = np.array([len(t) for t in cmds], np.int32)
        self._cmd = np.stack([np.pad(t, (0, self._cmd_len.max() - len(t))) for t in cmds]).astype(np.int32)

    @property
    def num_actions(self) -> int:
        return self.dictionary.size

    @property
    def num_tasks(self) -> int:
        """The rows of the task table (`task_id` is the row)."""
        return int(self.tasks.rows.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.config.max_skill_steps)

    @property
    def command_width(self) -> int:
        return int(self._cmd.shape[1])

    def task_id(self, state: State) -> jax.Array:
        return state.info["task"].astype(jnp.int32)

    def won(self, state: State) -> jax.Array:
        return state.info["task_success"]

    def expert_action(self, state: State) -> jax.Array:
        """The scripted expert of the domain (`experts.expert_action`: it reads the physics state)."""
        from emac_jax.envs.tabletop.experts import expert_action

        return expert_action(self, state)

    def command_table(self, state: State | None = None) -> tuple[jax.Array, jax.Array]:
        """The action dictionary's texts, `text.encode`d (constant; `state` unused)."""
        return jnp.asarray(self._cmd), jnp.asarray(self._cmd_len)

    def command_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """`command_table` as host arrays (int32[A, K], int32[A])."""
        return self._cmd.copy(), self._cmd_len.copy()

    def fingerprint(self) -> dict:
        """The env's config (every key: the domain, scene layout, skills, rendering)."""
        return {"tabletop": self.config.to_dict()}

    def same_dynamics(self, other) -> bool:
        """Whether `other` steps exactly as this environment does: the same domain, scene, camera, skills and
        reward, so that only how `reset` lays out the scene may differ (`LAYOUT_KEYS` of the config, e.g. how many
        objects an episode places). A rollout compiled for this environment can then run `other`'s resets."""
        if not isinstance(other, SkillEnv):
            return False
        strip = lambda c: {k: v for k, v in c.to_dict().items() if k not in LAYOUT_KEYS}  # noqa: E731
        return strip(self.config) == strip(other.config) and self.reward_cfg.to_dict() == other.reward_cfg.to_dict()

    # ------------------------------------------------------------------------------------------ observation
    def _image(self, data) -> jax.Array:
        if self.camera is None:
            return jnp.zeros((self.config.image_size, self.config.image_size, 3), jnp.uint8)
        rgb, _, _ = camera.render_data(self.camera, data)
        return rgb

    def _feedback(self, action, possible, success, first):
        """Tokens of the feedback line: "<skill> : done ." / "<skill> : failed ." / "nothing happens ."."""
        fb = jnp.asarray(self._fb)[action]
        n = jnp.asarray(self._fb_len)[action]
        fb = jnp.where(jnp.arange(self._fb_width) == n - 2, jnp.where(success, text.tok("done"), text.tok("failed")), fb)
        nothing = jnp.zeros(self._fb_width, jnp.int32).at[:3].set(
            jnp.array([text.tok("nothing"), text.tok("happens"), text.tok(".")]))
        fb = jnp.where(possible, fb, nothing)
        n = jnp.where(possible, n, 3)
        n = jnp.where(first, 0, n)
        return fb, jnp.arange(self._fb_width) < n

    def _observe(self, data, task, fb, fb_mask) -> Observation:
        desc, dlen = text.describe(data, self.info, text.TEXT_LEN)
        toks = jnp.concatenate([fb, desc])
        mask = jnp.concatenate([fb_mask, jnp.arange(text.TEXT_LEN) < dlen])
        t, tl = text.compact(toks, mask, text.TEXT_LEN)
        cont = skills.containment(data, self.info)
        adm = jax.vmap(lambda e: skills.possible(data, self.info, e, cont))(self.table)
        return Observation(
            image=self._image(data),
            text=t,
            text_len=tl,
            task=jnp.asarray(self.tasks.tokens)[task],
            task_len=jnp.asarray(self.tasks.lengths)[task],
            admissible=adm,
        )

    # ------------------------------------------------------------------------------------------------ API
    def reset(self, rng: jax.Array, family: jax.Array | int | None = None) -> State:
        """A fresh scene and a task valid in it; `family` (None or -1: any) fixes the task's family
        (`tasks.sample_task`) in the same scene the key draws without it."""
        k_data, k_task, k_next = jax.random.split(rng, 3)
        data, _ = self.env.init_data(k_data)
        task = tasks.sample_task(k_task, data, self.info, self.tasks, self.domain, self.table, family)
        row = jnp.asarray(self.tasks.rows)[task]
        info = {
            "rng": k_next,
            "task": task,
            "task_args": tasks.task_args(data, self.info, row),
            "pos0": physics.object_pos(data, self.info),
            "cont0": skills.containment(data, self.info),
            "steps": jnp.int32(0),
            "skill_success": jnp.bool_(False),
            "skill_possible": jnp.bool_(True),
            "task_success": jnp.bool_(False),
        }
        fb, m = self._feedback(jnp.int32(0), True, True, True)
        return State(
            pipeline_state=data,
            obs=self._observe(data, task, fb, m),
            reward=jnp.float32(0.0),
            done=jnp.float32(0.0),
            metrics={"task_success": jnp.float32(0.0), "skill_success": jnp.float32(0.0)},
            info=info,
        )

    def run_skill(self, data, entry: jax.Array, rng: jax.Array, possible: jax.Array):
        """Runs one skill's controller in a `lax.scan`; returns the final `mjx.Data`."""
        sk = self.config.skill
        way, grip, dur = skills.waypoints(data, self.info, entry, sk.hover, rng, sk.noise)
        tip0 = physics.tip_pos(data, self.info)
        held0 = (physics.held_object(data, self.info) >= 0) | physics.drawer_held(data, self.info)
        ends = jnp.cumsum(dur)
        starts = ends - dur
        prev = jnp.concatenate([tip0[None], way[:-1]], 0)

        def body(d, t):
            s = jnp.clip(jnp.searchsorted(ends, t, side="right"), 0, skills.NSEG - 1)
            alpha = jnp.clip((t - starts[s] + 1) / jnp.maximum(dur[s], 1), 0.0, 1.0)
            target = prev[s] + alpha * (way[s] - prev[s])
            g = grip[s]
            target = jnp.where(possible, target, tip0)
            g = jnp.where(possible, g, held0)
            return self.env.physics_step(d, target, g), None

        steps = jnp.arange(skills.SKILL_STEPS + sk.settle)
        data, _ = jax.lax.scan(body, data, steps)
        return data

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(jnp.asarray(action, jnp.int32), 0, self.num_actions - 1)
        data0 = state.pipeline_state
        entry = self.table[action]
        rng, k_skill = jax.random.split(state.info["rng"])
        cont = skills.containment(data0, self.info)
        pos_before = physics.object_pos(data0, self.info)
        ok = skills.possible(data0, self.info, entry, cont)
        data = self.run_skill(data0, entry, k_skill, ok)
        bad = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
        data = select(~bad, data, data0)  # (Warp's shared contact buffers: the stepped ones)
        success = ok & ~bad & skills.succeeded(pos_before, cont, data, self.info, entry)
        row = jnp.asarray(self.tasks.rows)[state.info["task"]]
        done_task = tasks.task_success(data, state.info["pos0"], state.info["cont0"], self.info, self.domain, row,
                                       state.info["task_args"], self.table)
        steps = state.info["steps"] + 1
        done = done_task | bad | (steps >= self.config.max_skill_steps)
        w = self.reward_cfg
        reward = w.task_success * done_task + w.skill_failure * (~success)
        fb, m = self._feedback(action, ok, success, False)
        info = dict(state.info, rng=rng, steps=steps, skill_success=success, skill_possible=ok,
                    task_success=done_task)
        return state.replace(
            pipeline_state=data,
            obs=self._observe(data, state.info["task"], fb, m),
            reward=reward.astype(jnp.float32),
            done=done.astype(jnp.float32),
            metrics={**state.metrics, "task_success": done_task.astype(jnp.float32),
                     "skill_success": success.astype(jnp.float32)},
            info=info,
        )
