"""Pretraining stages B and C of the VLM: vision-language alignment and behaviour cloning (pi_ref).

* **Stage B, vision-language alignment** (BLIP-2's second stage): ViT + Q-Former + projection learn to caption
  the image s_v with the text observation s_l of the same state (`<bos> <caption>` -> `obs.text <eos>`), through
  the frozen LM. Data: images and texts of vmapped resets and random admissible steps.
* **Stage C, behaviour cloning**: pi_theta (`agents.policy`) learns the expert's action tokens given image, task
  and its history, by token cross-entropy, on expert demonstrations in the visual world. Only the projection trains
  (the paper's choice), or projection + Q-Former (`trainable="projection+qformer"`). The result is pi_ref.

Every stage is a jitted train step (state donated; the frozen parameters a separate, undonated argument, so the
frozen LM is never copied) driven by the host loop `train.loop.run` (`run_stage`: progress bar, checkpoints with
the config beside them, metrics.jsonl) under `workdir/stage_<b|c>-<cache_key>`: a second call with the same config,
model, environment and input parameters restores the finished stage instead of training; an interrupted one
resumes from its last checkpoint.

    model, params = init_vlm(cfg, key)
    params = with_lm_params(params, stage_a_lm_params)          # the frozen LM is stage A's
    b = build_stage_b(env, model, params, space, stage_b_config(), workdir)
    c = build_stage_c(env, model, b.params, spec, stage_c_config(), workdir)     # c.params: pi_ref

Their data comes from `train.rollout` (random, expert and policy play in vmapped environments).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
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
from emac_jax.batches import concat_padded
from emac_jax.losses import token_cross_entropy
from emac_jax.nn.vlm import PARTS, VLM, vlm_sequence_logprobs
from emac_jax.train.rollout import Trajectory, collect_captions, collect_demos, evaluate_policy
from emac_jax.train.checkpoint import (CheckpointDamagedError, cache_key, config_to_dict, move_aside,
                                       params_fingerprint)
from emac_jax.train.loop import run

__all__ = ["TrainState", "StageResult", "with_lm_params", "stage_b_config", "stage_c_config", "make_step",
           "make_caption_step", "make_align_step", "align_loss", "nearest_tokens", "make_bc_step", "run_stage",
           "build_stage_b", "build_stage_c", "demo_logprob", "caption_loss", "params_fingerprint", "TRAINABLE",
           "init_state", "apply_updates"]

log = logging.getLogger(__name__)

TRAINABLE = PARTS  # (the name the stages' configs use)


@struct.dataclass
class TrainState:
    """step int32[]; trainable: the trained subtree (None elsewhere, `optim.partition`); opt_state: AdamW's."""

    step: jax.Array
    trainable: Any
    opt_state: Any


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


# ----------------------------------------------------------------------------------------------- rollouts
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
def init_state(tx):
    """A stage's `init(params, trainable) -> (TrainState, frozen)`."""

    def init(params, trainable: str):
        train, frozen = optim.partition(params, trainable)
        train = jax.tree.map(jnp.copy, train)  # the step donates its state: never alias the caller's params
        return TrainState(step=jnp.zeros((), jnp.int32), trainable=train, opt_state=tx.init(train)), frozen

    return init


def apply_updates(tx, state: TrainState, grads) -> TrainState:
    """The state after one optimizer step on `grads`."""
    updates, opt_state = tx.update(grads, state.opt_state, state.trainable)
    return state.replace(step=state.step + 1, trainable=optax.apply_updates(state.trainable, updates),
                         opt_state=opt_state)


def make_step(model: VLM, tx, example_fn, anchor=None):
    """`init(params, trainable) -> (TrainState, frozen)` and `step(state, frozen, data, key) -> (state, metrics)`:
    token CE on the response tokens of `example_fn(data, key) -> SequenceExample` batch (with `weight` bool[B]),
    plus `anchor(params, key) -> float32[]` when given (e.g. a weighted `align_loss` on fresh scenes)."""

    init = init_state(tx)

    def step(state: TrainState, frozen, data, key):
        batch, weight = example_fn(data, jax.random.fold_in(key, state.step))
        mask = batch.response & batch.attention & weight[:, None]

        def loss_fn(train):
            params = optim.combine(train, frozen)
            logits = model.apply({"params": params}, batch.image, batch.tokens, batch.attention)
            ce = token_cross_entropy(logits, batch.tokens, mask, shift=True)
            k_anchor = jax.random.fold_in(jax.random.fold_in(key, state.step), 1)
            extra = jnp.float32(0) if anchor is None else anchor(params, k_anchor)
            return ce + extra, extra

        (loss, extra), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.trainable)
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "tokens": jnp.sum(mask)}
        if anchor is not None:
            metrics["anchor"] = extra
        return apply_updates(tx, state, grads), metrics

    return init, step


def nearest_tokens(vectors, table):
    """int32[...]: the id of the row of `table` float[V, D] nearest (Euclidean) each of `vectors` float[..., D] (e.g.
    the scene code the visual tokens are nearest)."""
    dist = jnp.sum(vectors ** 2, -1)[..., None] - 2 * vectors @ table.T + jnp.sum(table ** 2, -1)
    return jnp.argmin(dist, -1).astype(jnp.int32)


def align_loss(model: VLM, params, image, code, valid=None):
    """The visual tokens' distance to the LM's embeddings of the scene code (`envs.tabletop.text.scene_code`):
    `(loss, accuracy)`, the loss the squared distance of each of the Q visual tokens of `image` [B, S, S, 3] to the
    frozen LM's input embedding of its code token `code` int32[B, Q], over the embeddings' mean squared norm (1 at
    the origin); accuracy: the fraction of visual tokens whose nearest embedding is their code token's. `valid`
    bool[B] (default all) weighs the images."""
    vis = model.apply({"params": params}, image, method=lambda m, i: m.project(m.image_features(i)))
    table = params["lm"]["embed_tokens"]["embedding"].astype(jnp.float32)
    if code.shape != vis.shape[:2]:
        raise ValueError(f"align_loss: `code` has shape {code.shape}, the VLM gives {vis.shape[:2]} visual tokens "
                         "per image; the VLM's qformer.num_queries must be the scene code's width.")
    vis = vis.astype(jnp.float32)
    scale = jnp.mean(jnp.sum(table ** 2, -1))
    err = jnp.sum((vis - table[code]) ** 2, -1) / scale
    hit = (nearest_tokens(vis, table) == code).astype(jnp.float32)
    w = jnp.ones(code.shape[:1]) if valid is None else valid.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(w) * code.shape[1], 1.0)
    return jnp.sum(err * w[:, None]) / n, jnp.sum(hit * w[:, None]) / n


def make_align_step(model: VLM, tx, draw):
    """`(init, step)` as `make_step`'s, the loss `align_loss` on `draw(data, key) -> (image, code, valid)`: stage B's
    scene-code alignment (each visual token learns its code token's embedding, the LM frozen)."""

    init = init_state(tx)

    def step(state: TrainState, frozen, data, key):
        image, code, valid = draw(data, jax.random.fold_in(key, state.step))

        def loss_fn(train):
            return align_loss(model, optim.combine(train, frozen), image, code, valid)

        (loss, acc), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.trainable)
        return apply_updates(tx, state, grads), {"loss": loss, "accuracy": acc, "grad_norm": optax.tree.norm(grads)}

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

    return make_step(model, tx, example_fn)


def concat_examples(a: pol.SequenceExample, b: pol.SequenceExample) -> pol.SequenceExample:
    """Two batches of sequences as one ([Ba + Bb]), the shorter right-padded to the longer's length (the images must
    have one size)."""
    return concat_padded(a, b)


def make_bc_step(model: VLM, spec: pol.PolicySpec, tx, *, batch_size: int, extra=None, anchor=None):
    """Stage C's `(init, step)`; `data` = a flat `Trajectory` of demos, minibatches drawn among its live steps.
    `extra(key) -> (SequenceExample [E], valid bool[E])`: more sequences in every minibatch (e.g. VQA answers on fresh
    scenes, so that cloning on the projection keeps what stage B taught it: `pipeline.build_vision`). `anchor`: as
    `make_step`'s (e.g. the scene-code alignment, so that cloning keeps the visual tokens on the code)."""

    def example_fn(data: Trajectory, key):
        k_demo, k_extra = jax.random.split(key)
        p = data.live.astype(jnp.float32)
        idx = jax.random.choice(k_demo, p.shape[0], (batch_size,), p=p / jnp.maximum(p.sum(), 1.0))
        d = jax.tree.map(lambda x: x[idx], data)
        ex = jax.vmap(lambda o, h, hl, t, n: pol.bc_example(spec, o, h, hl, t, n))(
            d.obs, d.history, d.history_len, d.expert_tokens, d.expert_len)
        if extra is None:
            return ex, d.live
        more, ok = extra(k_extra)
        return concat_examples(ex, more), jnp.concatenate([d.live.astype(bool), ok.astype(bool)])

    return make_step(model, tx, example_fn, anchor)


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


def _stage_key(name, cfg, key_parts) -> dict:
    """What a stage's cache is keyed on (and its checkpoints' config): its name, its config and `key_parts`."""
    return {"stage": name, "config": config_to_dict(cfg), **key_parts}


def stage_dir(name, cfg, key_parts, workdir) -> pathlib.Path:
    """The folder `run_stage(name, cfg, key_parts, ..., workdir)` trains in (and keeps what else the stage caches)."""
    return pathlib.Path(workdir) / f"{name}-{cache_key(_stage_key(name, cfg, key_parts))}"


def run_stage(name, cfg, key_parts, init_fn, step_fn, params, data, workdir, progress: bool):
    """Trains (or restores) one stage under `workdir/<name>-<cache_key>` with the host loop `train.loop.run`
    (checkpoints in `<dir>/checkpoints`, the logged steps' metrics in `<dir>/metrics.jsonl`); returns
    `(params, metrics, loaded, dir)`.

    Every step gets the same key (`cfg.seed + 1`; the step draws its minibatch by its own step count). `metrics`:
    the last logged step's training metrics, written to `<dir>/train_metrics.json` when training ends and read
    back from it when the stage is loaded (a cached stage reports what its training reported). A damaged latest
    checkpoint is skipped for the one before it (`Checkpointer.latest_step`); a stage with no intact checkpoint left
    is trained again, its damaged `checkpoints` moved aside to `checkpoints.damaged`, with a warning."""
    full = _stage_key(name, cfg, key_parts)
    directory = stage_dir(name, cfg, key_parts, workdir)
    state, frozen = init_fn(params, _regex(cfg.trainable))
    jstep = jax.jit(step_fn, donate_argnums=0)
    key = jax.random.key(cfg.seed + 1)
    train = functools.partial(
        run, lambda st, _: jstep(st, frozen, data, key), key=key, iterations=cfg.steps, workdir=directory,
        config=full, checkpoint_every=cfg.ckpt_every, keep=2, resume=True, progress=progress, desc=name,
        tensorboard=False, jit=False, log_every=cfg.log_every, postfix=lambda m: {"loss": f"{m['loss']:.4f}"})
    try:
        state, history = train(state)
    except CheckpointDamagedError as e:  # no intact step to resume from: the stage is a cache, so build it again
        aside = move_aside(directory / "checkpoints")  # raised before any step ran: `state` was not donated
        log.warning("%s: its cached checkpoints cannot be read (%s); training the stage again (the damaged files "
                    "were moved to %s)", name, e, aside)
        state, history = train(state)
    loaded = not history
    if not loaded:
        metrics = {k: v for k, v in history[-1].items() if k not in ("iteration", "time_s")}
        (directory / _METRICS_FILE).write_text(json.dumps(metrics, sort_keys=True))
    elif (directory / _METRICS_FILE).exists():
        metrics = json.loads((directory / _METRICS_FILE).read_text())
    else:
        metrics = {}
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
    parts = {"model": config_to_dict(model.config), "space": config_to_dict(space),
             "env": config_to_dict(env.fingerprint()), "params": params_fingerprint(params)}
    eval_loss = lambda p: caption_loss(model, space, p, data, cfg.caption_len)  # noqa: E731
    start = float(eval_loss(params))
    out, metrics, loaded, directory = run_stage("stage_b", cfg, parts, init, step, params, data, workdir, progress)
    metrics = {**metrics, "caption_loss_start": start, "caption_loss": float(eval_loss(out))}
    return StageResult(params=out, metrics=metrics, loaded=loaded, directory=directory)


def build_stage_c(env, model: VLM, params, spec: pol.PolicySpec, config=None, workdir="runs/stages", *,
                  progress: bool = True, evaluate: bool = False, demos: Trajectory | None = None,
                  extra=None, extra_id=None, anchor=None, anchor_id=None) -> StageResult:
    """Stage C (behaviour cloning on expert demonstrations) from `params` (stage B's); the result is pi_ref.

    `metrics`: `demo_logprob_start` / `demo_logprob` (mean per-token log-likelihood of the expert's actions on the
    demos), with `evaluate=True` also `success_start` / `success` (`evaluate_policy`, greedy, `num_envs` fresh
    episodes of `num_steps`), and the last step's training metrics. `demos`: a flat `Trajectory` from
    `collect_demos` to use instead of collecting them (as for stage B's `data`). `extra`: `make_bc_step`'s, with
    `extra_id` (any JSON value) naming it in the stage's cache key; `anchor` likewise, with `anchor_id`."""
    cfg = config or stage_c_config()
    _check_config("stage_c_config", cfg)
    if demos is None:
        demos = collect_demos(env, model, spec, params, jax.random.key(cfg.seed), num_envs=cfg.num_envs,
                              num_steps=cfg.num_steps)
    tx = _optimizer(cfg)
    if (extra is None) != (extra_id is None) or (anchor is None) != (anchor_id is None):
        raise ValueError("build_stage_c: pass `extra` and `extra_id` (its name in the cache key) together, and "
                         "`anchor` with `anchor_id`.")
    init, step = make_bc_step(model, spec, tx, batch_size=cfg.batch_size, extra=extra, anchor=anchor)
    parts = {"model": config_to_dict(model.config), "spec": config_to_dict(spec),
             "env": config_to_dict(env.fingerprint()), "params": params_fingerprint(params)}
    if extra is not None:
        parts["extra"] = extra_id
    if anchor is not None:
        parts["anchor"] = anchor_id
    lp = lambda p: demo_logprob(model, spec, p, demos)  # noqa: E731
    metrics0 = {"demo_logprob_start": float(lp(params))}
    ev = functools.partial(evaluate_policy, env, model, spec, key=jax.random.key(cfg.seed + 7),
                           num_envs=cfg.num_envs, num_steps=cfg.num_steps)
    if evaluate:
        metrics0["success_start"] = ev(params)["success"]
    out, metrics, loaded, directory = run_stage("stage_c", cfg, parts, init, step, params, demos, workdir, progress)
    metrics = {**metrics, **metrics0, "demo_logprob": float(lp(out))}
    if evaluate:
        metrics["success"] = ev(out)["success"]
    return StageResult(params=out, metrics=metrics, loaded=loaded, directory=directory)
