"""Pretraining stages B and C of the VLM (DESIGN section 1), rollouts for their data, and policy evaluation.

* **Stage B, vision-language alignment** (BLIP-2's second stage): ViT + Q-Former + projection learn to caption
  the image s_v with the text observation s_l of the same state (`<bos> <caption>` -> `obs.text <eos>`), through
  the frozen LM. Data: images and texts of vmapped resets and random admissible steps.
* **Stage C, behaviour cloning**: pi_theta (`agents.policy`) learns the expert's action tokens given image, task
  and its history, by token cross-entropy, on expert demonstrations in the visual world. Only the projection trains
  (the paper's choice), or projection + Q-Former (`trainable="projection+qformer"`). The result is pi_ref.

Every stage is a jitted train step (state donated; the frozen parameters a separate, undonated argument, so the
frozen LM is never copied) and a host driver with a tqdm bar and an orbax `Checkpointer` (config beside each
step) under `workdir/stage_<b|c>-<cache_key>`: a second call with the same config, model, environment and input
parameters restores the finished stage instead of training; an interrupted one resumes from its last checkpoint.

    model, params = init_vlm(cfg, key)
    params = with_lm_params(params, stage_a_lm_params)          # the frozen LM is stage A's
    b = build_stage_b(env, model, params, space, stage_b_config(), workdir)
    c = build_stage_c(env, model, b.params, spec, stage_c_config(), workdir)     # c.params: pi_ref

Rollouts (`rollout`): one compiled scan per (env, model, spec, num_envs, num_steps) serves random play,
expert play and the VLM policy (a traced `mode`, a real branch under vmap), recording per step the observation,
the agent's history and the expert's action (its DAgger label), from resets compiled apart (so other starting
layouts, `init_env`, reuse the scan). `collect_captions`, `collect_demos` and `evaluate_policy` are views of it.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import os
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import struct

from emac_jax import optim
from emac_jax.agents import policy as pol
from emac_jax.agents.tokens import TokenSpace
from emac_jax.envs.noise import noisy_image
from emac_jax.envs.core import Observation
from emac_jax.losses import token_cross_entropy
from emac_jax.nn.vlm import PROJECTION, VLM, vlm_sequence_logprobs
from emac_jax.train.checkpoint import Checkpointer, cache_key, config_to_dict, params_fingerprint

__all__ = ["TrainState", "Trajectory", "StageResult", "with_lm_params", "expert_fn", "rollout", "compile_rollout",
           "collect_captions", "collect_demos", "evaluate_policy", "stage_b_config", "stage_c_config",
           "make_caption_step", "make_bc_step", "build_stage_b", "build_stage_c", "demo_logprob", "caption_loss",
           "params_fingerprint", "MODES", "TRAINABLE"]

MODES = {"random": 0, "expert": 1, "policy": 2}
TRAINABLE = {"projection": PROJECTION, "projection+qformer": r"^(projection|qformer)/",
             "vision": r"^(vit|qformer|projection)/"}


@struct.dataclass
class TrainState:
    """step int32[]; trainable: the trained subtree (None elsewhere, `optim.partition`); opt_state: AdamW's."""

    step: jax.Array
    trainable: Any
    opt_state: Any


@struct.dataclass
class Trajectory:
    """What `rollout` records, leading axes [B, T] (B environments, T steps).

    Attributes:
      obs: `Observation` before each step. history int32[B, T, H, K], history_len int32[B, T]: the agent's.
      expert_action int32[B, T]; expert_tokens int32[B, T, K]; expert_len int32[B, T]: the expert's label.
      action int32[B, T] the acting policy's id (-1: no command); action_tokens int32[B, T, K] what it said.
      live bool[B, T]: the episode had not ended before this step. won bool[B]: task achieved within T steps.
      steps int32[B]: steps taken until the end (or T).
    """

    obs: Observation
    history: jax.Array
    history_len: jax.Array
    expert_action: jax.Array
    expert_tokens: jax.Array
    expert_len: jax.Array
    action: jax.Array
    action_tokens: jax.Array
    live: jax.Array
    won: jax.Array
    steps: jax.Array

    def flat(self):
        """The per-step fields with [B, T] merged into one axis N = B * T (drops won/steps)."""
        n = self.live.shape[0] * self.live.shape[1]
        f = lambda x: x.reshape((n,) + x.shape[2:])  # noqa: E731
        return jax.tree.map(f, self.replace(won=jnp.zeros(self.live.shape), steps=jnp.zeros(self.live.shape)))


@dataclasses.dataclass
class StageResult:
    """params: the full VLM tree after the stage; metrics: host floats; loaded: restored from the cache;
    directory: where the stage's checkpoints live."""

    params: Any
    metrics: dict
    loaded: bool
    directory: pathlib.Path


# ------------------------------------------------------------------------------------------------ helpers
def with_lm_params(vlm_params, lm_params):
    """The VLM tree with its `lm` subtree replaced by `lm_params` (e.g. stage A's DecoderLM params).

    Raises a ValueError naming the first leaf whose path or shape differs (another preset or vocabulary)."""
    if "lm" not in vlm_params:
        raise ValueError(f"with_lm_params: `vlm_params` has no 'lm' subtree (keys {sorted(vlm_params)}); pass the "
                         "params of an `nn.VLM`.")
    old = dict(zip(optim.param_paths(vlm_params["lm"]), jax.tree.leaves(vlm_params["lm"])))
    new = dict(zip(optim.param_paths(lm_params), jax.tree.leaves(lm_params)))
    for path in sorted(set(old) | set(new)):
        if path not in new or path not in old:
            raise ValueError(f"with_lm_params: LM leaf {path!r} is {'missing from' if path not in new else 'extra in'}"
                             " `lm_params`; the LM must have the VLM's DecoderConfig (same preset).")
        if np.shape(old[path]) != np.shape(new[path]):
            raise ValueError(f"with_lm_params: LM leaf {path!r} has shape {np.shape(new[path])}, the VLM expects "
                             f"{np.shape(old[path])}; use a VLMConfig whose lm matches the given LM (vocab_size = "
                             "the TokenSpace's).")
    return {**vlm_params, "lm": lm_params}


def _env_fingerprint(env) -> Any:
    if pol._is_alfworld(env):
        # canonical paths: the same games under another spelling of $ALFWORLD_DATA (relative, a symlink) hit the cache
        from emac_jax.envs.alfworld.commands import LAYOUT_VERSION
        return {"alfworld": [os.path.realpath(str(i.path)) for i in env.games.infos], "limits": repr(env.limits),
                "render": env.render, "command_layout": LAYOUT_VERSION}
    return {"tabletop": config_to_dict(env.config)}


def _won(env, state) -> jax.Array:
    if pol._is_alfworld(env):
        return state.pipeline_state.game.won
    return state.info["task_success"]


def expert_fn(env):
    """`state -> int32[]`: the privileged scripted expert of `env` (tabletop `experts.expert_action`; ALFWorld
    `expert.privileged_policy`). Both read the full state and replan every step."""
    if pol._is_alfworld(env):
        from emac_jax.envs.alfworld.expert import privileged_policy

        return lambda s: privileged_policy(s.pipeline_state.scene, s.pipeline_state.game, env.layout)
    from emac_jax.envs.tabletop.experts import expert_action

    return lambda s: expert_action(env, s)


# ----------------------------------------------------------------------------------------------- rollouts
def rollout(env, model: VLM, spec: pol.PolicySpec, params, key, mode, *, num_envs: int, num_steps: int,
            greedy: bool = True, fallback: str = "invalid", init_env=None, init_state=None,
            visual_noise=None, families=None) -> Trajectory:
    """`num_envs` episodes (vmapped resets) of `num_steps` steps (`lax.scan`) under a policy chosen by `mode`.

    Args:
      mode: int32[] (traced, so one compilation serves all): 0 uniform over admissible commands, 1 the expert,
        2 pi_theta (`policy.act` with `params`, `greedy` or sampled).
      params: the VLM's params (used by mode 2; any tree of the right structure otherwise).
      init_env: the environment whose `reset` starts the episodes (default `env`), e.g. the same scene with
        out-of-distribution object counts. It must have `env`'s dynamics (tabletop: `SkillEnv.same_dynamics`);
        the episodes then run in `env`'s compiled rollout, so evaluating on other layouts compiles only a reset.
      init_state: a batch of start `State`s (leading axis num_envs) instead of resets, e.g. every ALFWorld game of
        a set once: `jax.vmap(env.reset_to)(games.scenes)` (the twin's step reads the game from the state).
      families: None, or int32[num_envs]: the task family of each reset (`env.reset(rng, family)`, the tabletop's
        `SkillEnv`; -1: any), in the scenes the same key draws without it, e.g. an evaluation with as many episodes
        of each family. The reset compiles once more; the scan is shared.
      visual_noise: None, or a rate in [0, 1] (float or traced float32[]): pi_theta sees images under the paper's
        noise (`envs.alfworld.noise.noisy_image`: crop, enlarge, random patch, each w.p. the rate); the recorded
        `obs` stay clean. One compiled program serves every rate; None compiles none of it.

    Episodes freeze once done (their later steps are not `live`). Returns a `Trajectory`. Two compiled programs
    (the vmapped reset, then the scan) per (env, model, spec, num_envs, num_steps).
    """
    if init_env is not None and init_env is not env:
        same = getattr(env, "same_dynamics", None)
        if same is None or not same(init_env):
            raise ValueError(f"rollout: init_env {init_env!r} does not have the dynamics of env {env!r} (only the "
                             "layout of the starting scenes may differ); roll out in init_env itself instead.")
    k_reset, k_run = jax.random.split(key)
    if init_state is not None:
        n = int(jax.tree.leaves(init_state.obs)[0].shape[0])
        if n != num_envs:
            raise ValueError(f"rollout: init_state holds {n} environments but num_envs={num_envs}.")
        if families is not None:
            raise ValueError("rollout: families sets the tasks of resets; with init_state nothing is reset.")
        state = init_state
    else:
        start = env if init_env is None else init_env
        if families is not None:
            families = jnp.asarray(families, jnp.int32)
            if families.shape != (num_envs,):
                raise ValueError(f"rollout: families must be int32[num_envs={num_envs}] (got shape {families.shape}).")
            if "family" not in inspect.signature(start.reset).parameters:
                raise ValueError(f"rollout: families needs an environment whose reset takes a family; "
                                 f"{type(start).__name__}.reset does not.")
        state = _reset_batch(start, k_reset, families, num_envs=num_envs)
    rate = None if visual_noise is None else jnp.asarray(visual_noise, jnp.float32)
    if rate is not None and (rate.shape != () or isinstance(visual_noise, (int, float))
                             and not 0.0 <= visual_noise <= 1.0):
        raise ValueError(f"rollout: visual_noise must be a rate in [0, 1] (got {visual_noise!r}).")
    return _rollout_from(env, model, spec, params, state, k_run, mode, rate, num_steps=num_steps, greedy=greedy,
                         fallback=fallback)


def compile_rollout(env, model: VLM, spec: pol.PolicySpec, params, *, num_envs: int, num_steps: int,
                    greedy: bool = True, fallback: str = "invalid", init_env=None) -> None:
    """Compiles `rollout`'s two programs for these arguments without running them; `params` may be abstract
    (`jax.ShapeDtypeStruct`s, e.g. from `jax.eval_shape`). With JAX's persistent compilation cache on, a later
    `rollout` with the same arguments then loads them instead of compiling (what `experiments._ahead` does in a
    background thread)."""
    start = env if init_env is None else init_env
    key = jax.random.key(0)
    state = jax.eval_shape(lambda k: _reset_batch(start, k, num_envs=num_envs), key)
    compile_reset(start, num_envs=num_envs)
    _rollout_from.lower(env, model, spec, params, state, key, jnp.int32(0), None, num_steps=num_steps,
                        greedy=greedy, fallback=fallback).compile()


def compile_reset(env, *, num_envs: int, families: bool = False) -> None:
    """Compiles the vmapped reset `rollout` starts from (e.g. of `init_env`; with `families`, the one that sets each
    episode's task family) without running it (through the persistent compilation cache, a later `rollout` then
    loads it)."""
    fams = jax.ShapeDtypeStruct((num_envs,), jnp.int32) if families else None
    _reset_batch.lower(env, jax.random.key(0), fams, num_envs=num_envs).compile()


@functools.partial(jax.jit, static_argnames=("env", "num_envs"))
def _reset_batch(env, key, families=None, *, num_envs: int):
    keys = jax.random.split(key, num_envs)
    if families is None:
        return jax.vmap(env.reset)(keys)
    return jax.vmap(env.reset)(keys, families)


@functools.partial(jax.jit, static_argnames=("env", "model", "spec", "num_steps", "greedy", "fallback"))
def _rollout_from(env, model: VLM, spec: pol.PolicySpec, params, state, k_run, mode, noise_rate, *,
                  num_steps: int, greedy: bool, fallback: str) -> Trajectory:
    expert = expert_fn(env)
    num_envs = jax.tree.leaves(state)[0].shape[0]
    h, k = spec.history_len, spec.action_len
    table_fn = lambda s: pol.command_table(env, s)  # noqa: E731

    def agent(s, hist, hlen, key, tokens, lens, a_exp):
        k_pol, k_rand = jax.random.split(key)

        def random_(_):
            ok = s.obs.admissible & (lens > 0)
            a = jax.random.categorical(k_rand, jnp.where(ok, 0.0, -jnp.inf)).astype(jnp.int32)
            return a, tokens[a]

        def expert_(_):
            return a_exp, tokens[a_exp]

        def policy_(_):
            seen = s.obs
            if noise_rate is not None:  # a stream of its own: the policy's and the random agent's keys unchanged
                seen = seen.replace(image=noisy_image(jax.random.fold_in(key, 7), seen.image, noise_rate))
            return pol.act(model, params, spec, seen, hist, hlen, tokens, lens, k_pol, greedy=greedy,
                           fallback=fallback)

        return jax.lax.switch(jnp.clip(mode, 0, 2), [random_, expert_, policy_], None)

    def one_step(s, hist, hlen, won, nsteps, key):
        tokens, lens = table_fn(s)
        a_exp = expert(s)
        a, said = agent(s, hist, hlen, key, tokens, lens, a_exp)
        live = s.done == 0
        nxt = env.step(s, pol.env_action(a, s.obs.admissible))
        new_hist, new_hlen = pol.push_history(hist, hlen, said)
        keep = lambda n, o: jnp.where(live, n, o)  # noqa: E731
        out = dict(obs=s.obs, history=hist, history_len=hlen, expert_action=a_exp, expert_tokens=tokens[a_exp],
                   expert_len=lens[a_exp], action=a, action_tokens=said, live=live)
        s = jax.tree.map(keep, nxt, s)
        won = won | (live & _won(env, nxt))
        return s, keep(new_hist, hist), keep(new_hlen, hlen), won, nsteps + live, out

    def body(carry, key):
        s, hist, hlen, won, nsteps = carry
        s, hist, hlen, won, nsteps, out = jax.vmap(one_step)(s, hist, hlen, won, nsteps,
                                                             jax.random.split(key, num_envs))
        return (s, hist, hlen, won, nsteps), out

    init = (state, jnp.zeros((num_envs, h, k), jnp.int32), jnp.zeros((num_envs,), jnp.int32),
            jnp.zeros((num_envs,), bool), jnp.zeros((num_envs,), jnp.int32))
    (_, _, _, won, nsteps), out = jax.lax.scan(body, init, jax.random.split(k_run, num_steps))
    out = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out)
    return Trajectory(**out, won=won, steps=nsteps)


def collect_captions(env, model, spec, params, key, *, num_envs: int, num_steps: int):
    """Stage B's data: (image uint8[N, S, S, 3], text int32[N, L], text_len int32[N]) of resets and random
    admissible steps, N = num_envs * num_steps (frozen episodes' repeated frames included)."""
    traj = rollout(env, model, spec, params, key, jnp.int32(MODES["random"]), num_envs=num_envs,
                   num_steps=num_steps, greedy=True, fallback="invalid").flat()
    return traj.obs.image, traj.obs.text, traj.obs.text_len


def collect_demos(env, model, spec, params, key, *, num_envs: int, num_steps: int, mode: str = "expert"):
    """Stage C's data: a flat `Trajectory` (N = num_envs * num_steps; `live` marks real steps) whose
    `expert_tokens` label each step. `mode="expert"`: the expert acts (behaviour cloning); `"policy"`: pi_theta
    acts and the expert labels (DAgger)."""
    return rollout(env, model, spec, params, key, jnp.int32(MODES[mode]), num_envs=num_envs,
                   num_steps=num_steps, greedy=True, fallback="invalid").flat()


def evaluate_policy(env, model, spec, params, key, *, num_envs: int, num_steps: int, greedy: bool = True,
                    fallback: str = "invalid") -> dict[str, float]:
    """pi_theta's success in `env`: `success` (fraction of episodes won within `num_steps`), `invalid` (fraction
    of live steps whose text was no command), `expert_agreement` (fraction of live steps where it chose the
    expert's id), `steps` (mean steps used)."""
    t = rollout(env, model, spec, params, key, jnp.int32(MODES["policy"]), num_envs=num_envs, num_steps=num_steps,
                greedy=greedy, fallback=fallback)
    live = np.asarray(t.live)
    n = max(live.sum(), 1)
    return {"success": float(np.mean(np.asarray(t.won))),
            "invalid": float((live & (np.asarray(t.action) < 0)).sum() / n),
            "expert_agreement": float((live & (np.asarray(t.action) == np.asarray(t.expert_action))).sum() / n),
            "steps": float(np.mean(np.asarray(t.steps)))}


# ------------------------------------------------------------------------------------------------ configs
def _base_config(**kw) -> ml_collections.ConfigDict:
    base = dict(steps=200, batch_size=16, learning_rate=1e-3, warmup_steps=20, weight_decay=0.05, clip_norm=1.0,
                num_envs=8, num_steps=8, seed=0, ckpt_every=100, log_every=10)
    return ml_collections.ConfigDict({**base, **kw})


def stage_b_config(**overrides) -> ml_collections.ConfigDict:
    """Stage B: `caption_len` (caption tokens kept), `trainable` (a key of `TRAINABLE` or a regex), the optimizer
    (AdamW, linear warm-up then decay to 0), data (`num_envs` x `num_steps` random-play frames), `seed`."""
    cfg = _base_config(caption_len=48, trainable="vision")
    cfg.update(overrides)
    cfg.lock()
    return cfg


def stage_c_config(**overrides) -> ml_collections.ConfigDict:
    """Stage C: `trainable` ("projection", the paper's; or "projection+qformer"), demos from `num_envs` expert
    episodes of `num_steps` steps, the optimizer, `seed`."""
    cfg = _base_config(trainable="projection", num_steps=6)
    cfg.update(overrides)
    cfg.lock()
    return cfg


def _check_config(name: str, cfg) -> None:
    for key in ("steps", "batch_size", "num_envs", "num_steps", "ckpt_every", "log_every"):
        v = cfg[key]
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}.{key}={v!r} must be a positive int.")
    if not 0 <= cfg.warmup_steps <= cfg.steps:
        raise ValueError(f"{name}.warmup_steps={cfg.warmup_steps} must lie in [0, steps={cfg.steps}].")
    if not cfg.learning_rate > 0:
        raise ValueError(f"{name}.learning_rate={cfg.learning_rate!r} must be > 0.")


def _optimizer(cfg) -> optax.GradientTransformation:
    return optim.adamw(cfg.learning_rate, cfg.steps, cfg.warmup_steps, weight_decay=cfg.weight_decay,
                       clip_norm=cfg.clip_norm)


# -------------------------------------------------------------------------------------------- train steps
def _make_step(model: VLM, tx, example_fn):
    """`init(params, trainable) -> (TrainState, frozen)` and `step(state, frozen, data, key) -> (state, metrics)`:
    token CE on the response tokens of `example_fn(data, key) -> SequenceExample` batch (with `weight` bool[B])."""

    def init(params, trainable: str):
        train, frozen = optim.partition(params, trainable)
        train = jax.tree.map(jnp.copy, train)  # the step donates its state: never alias the caller's params
        return TrainState(step=jnp.zeros((), jnp.int32), trainable=train, opt_state=tx.init(train)), frozen

    def step(state: TrainState, frozen, data, key):
        batch, weight = example_fn(data, jax.random.fold_in(key, state.step))
        mask = batch.response & batch.attention & weight[:, None]

        def loss_fn(train):
            params = optim.combine(train, frozen)
            logits = model.apply({"params": params}, batch.image, batch.tokens, batch.attention)
            return token_cross_entropy(logits, batch.tokens, mask, shift=True)

        loss, grads = jax.value_and_grad(loss_fn)(state.trainable)
        updates, opt_state = tx.update(grads, state.opt_state, state.trainable)
        train = optax.apply_updates(state.trainable, updates)
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "tokens": jnp.sum(mask)}
        return state.replace(step=state.step + 1, trainable=train, opt_state=opt_state), metrics

    return init, step


def make_caption_step(model: VLM, space: TokenSpace, tx, *, batch_size: int, caption_len: int):
    """Stage B's `(init, step)`; `data` = (image uint8[N, S, S, 3], text int32[N, L], text_len int32[N]), a
    minibatch of `batch_size` drawn uniformly each step."""

    def example_fn(data, key):
        image, text, text_len = data
        idx = jax.random.randint(key, (batch_size,), 0, image.shape[0])
        ex = jax.vmap(lambda i, t, n: pol.caption_example(space, i, t, n, caption_len))(
            image[idx], text[idx], text_len[idx])
        return ex, jnp.ones((batch_size,), bool)

    return _make_step(model, tx, example_fn)


def make_bc_step(model: VLM, spec: pol.PolicySpec, tx, *, batch_size: int):
    """Stage C's `(init, step)`; `data` = a flat `Trajectory` of demos, minibatches drawn among its live steps."""

    def example_fn(data: Trajectory, key):
        p = data.live.astype(jnp.float32)
        idx = jax.random.choice(key, p.shape[0], (batch_size,), p=p / jnp.maximum(p.sum(), 1.0))
        d = jax.tree.map(lambda x: x[idx], data)
        ex = jax.vmap(lambda o, h, hl, t, n: pol.bc_example(spec, o, h, hl, t, n))(
            d.obs, d.history, d.history_len, d.expert_tokens, d.expert_len)
        return ex, d.live

    return _make_step(model, tx, example_fn)


@functools.partial(jax.jit, static_argnames=("model", "spec"))
def demo_logprob(model: VLM, spec: pol.PolicySpec, params, demos: Trajectory) -> jax.Array:
    """float32[]: mean per-token log-likelihood of the expert's actions (+ <eos>) over the live demo steps."""
    ex = jax.vmap(lambda o, h, hl, t, n: pol.bc_example(spec, o, h, hl, t, n))(
        demos.obs, demos.history, demos.history_len, demos.expert_tokens, demos.expert_len)
    lp = vlm_sequence_logprobs(model, params, ex.image, ex.tokens, ex.attention, ex.response, average=True)
    w = demos.live.astype(jnp.float32)
    return jnp.sum(lp * w) / jnp.maximum(jnp.sum(w), 1.0)


@functools.partial(jax.jit, static_argnames=("model", "space", "caption_len"))
def caption_loss(model: VLM, space: TokenSpace, params, data, caption_len: int) -> jax.Array:
    """float32[]: token CE of the captions `data = (image, text, text_len)` (stage B's loss, on all of them)."""
    image, text, text_len = data
    ex = jax.vmap(lambda i, t, n: pol.caption_example(space, i, t, n, caption_len))(image, text, text_len)
    logits = model.apply({"params": params}, ex.image, ex.tokens, ex.attention)
    return token_cross_entropy(logits, ex.tokens, ex.response & ex.attention, shift=True)


# -------------------------------------------------------------------------------------------- host drivers
def _regex(trainable: str) -> str:
    return TRAINABLE.get(trainable, trainable)


_METRICS_FILE = "train_metrics.json"


def _run(name, cfg, key_parts, init_fn, step_fn, params, data, workdir, progress: bool):
    """Trains (or restores) one stage under `workdir/<name>-<cache_key>`; returns (params, metrics, loaded, dir).

    `metrics`: the last logged step's training metrics, written to `<dir>/train_metrics.json` when training ends
    and read back from it when the stage is loaded (a cached stage reports what its training reported)."""
    from tqdm.auto import tqdm

    full = {"stage": name, "config": config_to_dict(cfg), **key_parts}
    directory = pathlib.Path(workdir) / f"{name}-{cache_key(full)}"
    state, frozen = init_fn(params, _regex(cfg.trainable))
    ckpt = Checkpointer(directory, config=full, max_to_keep=2)
    try:
        start = ckpt.latest_step() or 0
        if start:
            state = ckpt.restore(state)
        loaded = start >= cfg.steps
        metrics = {}
        if not loaded:
            jstep = jax.jit(step_fn, donate_argnums=0)
            key = jax.random.key(cfg.seed + 1)
            bar = tqdm(range(start, cfg.steps), desc=name, disable=not progress, initial=start, total=cfg.steps)
            for i in bar:
                state, m = jstep(state, frozen, data, key)
                if (i + 1) % cfg.log_every == 0 or i + 1 == cfg.steps:
                    metrics = {k: float(v) for k, v in m.items()}
                    bar.set_postfix(loss=f"{metrics['loss']:.4f}")
                if (i + 1) % cfg.ckpt_every == 0 or i + 1 == cfg.steps:
                    ckpt.save(i + 1, state)
            (directory / _METRICS_FILE).write_text(json.dumps(metrics, sort_keys=True))
        elif (directory / _METRICS_FILE).exists():
            metrics = json.loads((directory / _METRICS_FILE).read_text())
    finally:
        ckpt.close()
    return optim.combine(state.trainable, frozen), metrics, loaded, directory


def build_stage_b(env, model: VLM, params, spec: pol.PolicySpec, config=None, workdir="runs/stages", *,
                  progress: bool = True, data=None) -> StageResult:
    """Stage B (vision-language alignment) on `env`, starting from `params` (whose `lm` is the frozen stage-A LM;
    see `with_lm_params`). Cached by config, model config, environment and a fingerprint of `params`. `spec` is
    the policy's (its `space` is the LM's; passing stage C's spec lets both stages share one compiled rollout).

    `metrics`: `caption_loss_start` / `caption_loss` (token CE on the training captions before / after) and the
    last step's training metrics. `data`: captions from `collect_captions` to use instead of collecting them
    (they must be what `cfg.seed`, `num_envs` and `num_steps` give: the cache key does not see them)."""
    cfg = config or stage_b_config()
    _check_config("stage_b_config", cfg)
    space = spec.space
    if data is None:
        data = collect_captions(env, model, spec, params, jax.random.key(cfg.seed), num_envs=cfg.num_envs,
                                num_steps=cfg.num_steps)
    tx = _optimizer(cfg)
    init, step = make_caption_step(model, space, tx, batch_size=cfg.batch_size, caption_len=cfg.caption_len)
    parts = {"model": config_to_dict(model.config), "space": config_to_dict(space), "env": _env_fingerprint(env),
             "params": params_fingerprint(params)}
    eval_loss = lambda p: caption_loss(model, space, p, data, cfg.caption_len)  # noqa: E731
    start = float(eval_loss(params))
    out, metrics, loaded, directory = _run("stage_b", cfg, parts, init, step, params, data, workdir, progress)
    metrics = {**metrics, "caption_loss_start": start, "caption_loss": float(eval_loss(out))}
    return StageResult(params=out, metrics=metrics, loaded=loaded, directory=directory)


def build_stage_c(env, model: VLM, params, spec: pol.PolicySpec, config=None, workdir="runs/stages", *,
                  progress: bool = True, evaluate: bool = False, demos: Trajectory | None = None) -> StageResult:
    """Stage C (behaviour cloning on expert demonstrations) from `params` (stage B's); the result is pi_ref.

    `metrics`: `demo_logprob_start` / `demo_logprob` (mean per-token log-likelihood of the expert's actions on the
    demos), with `evaluate=True` also `success_start` / `success` (`evaluate_policy`, greedy, `num_envs` fresh
    episodes of `num_steps`), and the last step's training metrics. `demos`: a flat `Trajectory` from
    `collect_demos` to use instead of collecting them (as for stage B's `data`)."""
    cfg = config or stage_c_config()
    _check_config("stage_c_config", cfg)
    if demos is None:
        demos = collect_demos(env, model, spec, params, jax.random.key(cfg.seed), num_envs=cfg.num_envs,
                              num_steps=cfg.num_steps)
    tx = _optimizer(cfg)
    init, step = make_bc_step(model, spec, tx, batch_size=cfg.batch_size)
    parts = {"model": config_to_dict(model.config), "spec": config_to_dict(spec), "env": _env_fingerprint(env),
             "params": params_fingerprint(params)}
    lp = lambda p: demo_logprob(model, spec, p, demos)  # noqa: E731
    metrics0 = {"demo_logprob_start": float(lp(params))}
    ev = functools.partial(evaluate_policy, env, model, spec, key=jax.random.key(cfg.seed + 7),
                           num_envs=cfg.num_envs, num_steps=cfg.num_steps)
    if evaluate:
        metrics0["success_start"] = ev(params)["success"]
    out, metrics, loaded, directory = _run("stage_c", cfg, parts, init, step, params, demos, workdir, progress)
    metrics = {**metrics, **metrics0, "demo_logprob": float(lp(out))}
    if evaluate:
        metrics["success"] = ev(out)["success"]
    return StageResult(params=out, metrics=metrics, loaded=loaded, directory=directory)
