"""EMAC+'s Algorithm 1, one trial = one jitted function: `step(state, key) -> (state, metrics)`.

    init, step = make_emac(config, env, vlm=(vlm_model, pi_ref_params), expert=(lm_model, lm_params),
                           world=TextWorld.for_tabletop(env))
    state = init(jax.random.key(0))
    state, metrics = jax.jit(step, donate_argnums=0)(state, key)          # or train.loop.run(step, state, ...)

One call of `step` does the six steps of DESIGN section 1, with no host round trip:
  1. rollout of pi_theta (the VLM, `agents.policy.act`) in the visual world for `horizon` skills over `num_envs`
     vmapped environments (`lax.scan`); visual noise, if any, is applied to what the agent sees;
  2. the parallel text trajectory is the same states' text (the twin keeps one state; text and pixels are two views);
  3. feedback: for each failed episode the expert M_l (`agents.expert.retrospect`) finds the first failing step,
     replans with the environment's feedback in its prompt, executes the replan in the text world and keeps it only
     if it succeeds; verified replans go into memory P (3 per task, FIFO);
  4. aggregation (DAgger): at every live step the expert's action x*_a given the agent's own state and memory
     (`agents.expert.next_action`) and the agent's action x_a form a preference pair (chosen x*_a, rejected x_a)
     that goes into the device-resident buffer D;
  5. `epochs` epochs of minibatches of D: DPO (Eq. 2) on the projection only (`train.dpo`), or token CE on x*_a
     (`loss="ce"`, the paper's ablation); optionally anchored (the NLL of x*_a mixed in, stage C's demonstrations
     replayed in every minibatch) and bounded (a trust region on the projection's distance from pi_ref's):
     `make_policy_update`, usable on its own;
  6. LoRA fine-tune of M_l (Eq. 3, `agents.finetune`) on the verified replans.

Who labels x*_a is `teacher`: "lm" (M_l, the method), "oracle" (the world's privileged scripted expert, a perfect
teacher: the control that separates a learner that cannot learn from a teacher that cannot teach) or "random".
Ablation switches: `loss` in {"dpo", "ce"} (config, static); `expert_finetune` False = the "frozen LLM" row (no
step 6) and `replan` False = "w/o LLM re-planning" (no memory, no step 6) are *values* in the state (set from the
config by `init`, changed by `EmacState.with_switches`), so those rows share one compiled step and vmap together;
the "abla" row (no LM pretraining) is another `lm_params` value (`init(key, lm_params=...)`). DPO's beta, the
learning-rate scales and the `visual_noise` / `text_noise` rates (the robustness figure) are values too
(`EmacState.hyper`, set by `with_hyper`): a sweep over them and the seeds is one vmapped program.

Seeds in parallel: `init` and `step` are pure, so `jax.vmap(init)(keys)` and `jax.vmap(step)(states, keys)` run one
EMAC+ run per seed in one program (see `experiments/`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import struct

from emac_jax import optim
from emac_jax.agents import expert as ex
from emac_jax.agents import policy as pol
from emac_jax.agents.finetune import make_finetune_step
from emac_jax.agents.memory import Memory, gather
from emac_jax.agents.textworld import TextWorld
from emac_jax.agents.tokens import push_history
from emac_jax.envs import noise as noise_fns
from emac_jax.envs.core import select
from emac_jax.lora import LoraAdapters, lora_init
from emac_jax.losses import LOSS_TYPES, token_cross_entropy
from emac_jax.nn.decoder import DecoderLM
from emac_jax.nn.vlm import PROJECTION, VLM
from emac_jax.train import buffer as buf
from emac_jax.train.dpo import DPOState, PreferenceBatch, make_dpo_step
from emac_jax.train.stages import expert_fn

__all__ = ["EmacState", "Hyper", "HYPER_KEYS", "emac_config", "validate_config", "make_emac", "make_emac_host_loop",
           "demo_pairs", "make_policy_update", "HOST_LOOP_PARTS", "LOSSES", "TEACHERS", "PAIRS"]

LOSSES = ("dpo", "ce")
# who labels the chosen side of every pair: the LM expert M_l (the method), the world's privileged scripted expert
# (a perfect teacher: the control that tells a learner that cannot learn from a teacher that cannot teach), or a
# uniformly random admissible command (what the "abla" row's untrained expert amounts to, made explicit)
TEACHERS = ("lm", "oracle", "random")
# which steps' pairs go into D: every live step (DAgger), or only the steps of failed episodes (EMMA)
PAIRS = ("all", "failed")
# the DPO step's metrics that the iteration reports, by the name it reports them under (zeros under loss="ce")
_DPO_METRICS = {"rewards/accuracies": "dpo/accuracies", "rewards/margins": "dpo/margins",
                "rewards/chosen": "dpo/chosen", "rewards/rejected": "dpo/rejected",
                "logps/chosen": "dpo/logps_chosen", "logps/rejected": "dpo/logps_rejected",
                "loss/nll": "policy/nll", "loss/anchor": "policy/anchor_nll"}


def emac_config(**overrides) -> ml_collections.ConfigDict:
    """The EMAC+ step's configuration (locked: unknown keys raise). The paper's hyperparameter tables set the
    optimizer rows (AdamW, linear warm-up then linear decay to 0; DPO beta 0.1; LoRA rank 8 on q_proj/v_proj).

    Keys:
      num_envs: B environments per rollout. horizon: T skills per episode (None: the env's own limit).
      iterations: I, trials of the run (sets the learning-rate schedules' length).
      epochs: I_e passes over D per iteration; batch_size, num_batches: minibatches per epoch.
      buffer_capacity: |D| (oldest overwritten first).
      loss: "dpo" or "ce"; beta, dpo_loss_type, label_smoothing, nll_weight, average: DPO options (`train.dpo`;
        nll_weight: EMMA's mix of the chosen command's NLL into the loss).
      teacher: who labels the chosen side (`TEACHERS`): "lm" (M_l, the method), "oracle" (the world's privileged
        scripted expert: a perfect teacher), "random" (a random admissible command).
      pairs: which steps go into D (`PAIRS`): "all" live steps, or only those of "failed" episodes (EMMA).
      demo_batch, demo_weight: rows of the demonstrations given to `make_emac` (stage C's, pi_ref's own data)
        replayed in every minibatch, their NLL weighted by demo_weight (0 rows: off).
      trust_region: the largest relative movement ||theta - theta_ref|| / ||theta_ref|| of the projection from
        pi_ref's; an update that goes further is scaled back onto that sphere (0: no bound).
      track_ref: also decode pi_ref's action at every step of the rollout (metrics actions/pi_ref, actions/third).
      learning_rate, warmup_steps, weight_decay: the projection's AdamW.
      history_len: past actions in the agent's prompt.
      replan, expert_finetune: the ablation switches above. lora_rank, lora_alpha, lora_targets, lora_lr,
      lora_warmup_steps, lora_steps (fine-tune steps per iteration on the iteration's verified replans).
      greedy: the agent decodes greedily (else samples at `temperature`). expert_temperature: M_l's decoding.
      visual_noise: rate of each image noise (crop, enlarge, random patch) on what the agent sees;
      text_noise: rate of token replacement in the text the expert reads.
    """
    cfg = ml_collections.ConfigDict(dict(
        num_envs=8, horizon=ml_collections.FieldReference(None, field_type=int), iterations=4,
        epochs=2, batch_size=16, num_batches=4, buffer_capacity=1024,
        loss="dpo", beta=0.1, dpo_loss_type="sigmoid", label_smoothing=0.0, nll_weight=0.0, average=True,
        teacher="lm", pairs="all", demo_batch=0, demo_weight=1.0, trust_region=0.0, track_ref=False,
        learning_rate=1e-3, warmup_steps=2, weight_decay=0.0,
        history_len=2,
        replan=True, expert_finetune=True, lora_rank=8, lora_alpha=16.0, lora_targets="(q_proj|v_proj)",
        lora_lr=1e-3, lora_warmup_steps=1, lora_steps=4,
        greedy=True, temperature=1.0, expert_temperature=0.0,
        visual_noise=0.0, text_noise=0.0,
    ))
    cfg.update(overrides)
    cfg.lock()
    return cfg


def validate_config(cfg) -> None:
    """Raises a ValueError naming the key when a value has the wrong type or an impossible size (before any
    compilation)."""
    def need(key, ok, what):
        if not ok:
            raise ValueError(f"emac config: {key}={cfg[key]!r} {what}.")

    pos = lambda k: need(k, isinstance(cfg[k], int) and not isinstance(cfg[k], bool) and cfg[k] >= 1,  # noqa: E731
                         "must be a positive int")
    for k in ("num_envs", "iterations", "epochs", "batch_size", "num_batches", "buffer_capacity", "lora_rank",
              "lora_steps"):
        pos(k)
    need("teacher", cfg.teacher in TEACHERS, f"must be one of {TEACHERS}")
    need("pairs", cfg.pairs in PAIRS, f"must be one of {PAIRS}")
    need("demo_batch", isinstance(cfg.demo_batch, int) and not isinstance(cfg.demo_batch, bool)
         and cfg.demo_batch >= 0, "must be an int >= 0")
    for k in ("demo_weight", "trust_region"):
        need(k, isinstance(cfg[k], (int, float)) and not isinstance(cfg[k], bool) and math.isfinite(cfg[k])
             and cfg[k] >= 0, "must be a finite number >= 0")
    if cfg.horizon is not None:
        pos("horizon")
    need("history_len", isinstance(cfg.history_len, int) and cfg.history_len >= 0, "must be an int >= 0")
    need("loss", cfg.loss in LOSSES, f"must be one of {LOSSES}")
    for k in ("beta", "learning_rate", "lora_lr", "lora_alpha", "temperature"):
        need(k, isinstance(cfg[k], (int, float)) and not isinstance(cfg[k], bool) and cfg[k] > 0,
             "must be a positive number")
    for k in ("visual_noise", "text_noise"):
        need(k, isinstance(cfg[k], (int, float)) and 0.0 <= cfg[k] <= 1.0, "must be a rate in [0, 1]")
    need("dpo_loss_type", cfg.dpo_loss_type in LOSS_TYPES, f"must be one of {LOSS_TYPES}")
    need("label_smoothing", isinstance(cfg.label_smoothing, (int, float)) and 0.0 <= cfg.label_smoothing < 0.5,
         "must be in [0, 0.5)")
    need("nll_weight", isinstance(cfg.nll_weight, (int, float)) and not isinstance(cfg.nll_weight, bool)
         and cfg.nll_weight >= 0, "must be a number >= 0")
    for k in ("replan", "expert_finetune", "greedy", "average", "track_ref"):
        need(k, isinstance(cfg[k], bool), "must be True or False")
    total = cfg.iterations * cfg.epochs * cfg.num_batches
    need("warmup_steps", isinstance(cfg.warmup_steps, int) and 0 <= cfg.warmup_steps <= total,
         f"must be an int in [0, iterations * epochs * num_batches = {total}]")
    need("lora_warmup_steps", isinstance(cfg.lora_warmup_steps, int)
         and 0 <= cfg.lora_warmup_steps <= cfg.iterations * cfg.lora_steps,
         f"must be an int in [0, iterations * lora_steps = {cfg.iterations * cfg.lora_steps}]")


@struct.dataclass
class Hyper:
    """Hyperparameters the compiled step takes as values (float32[] each), so that a sweep over them is one program
    under `jax.vmap` (see `EmacState.with_hyper` and `emac_jax.experiments.sweep`).

    Attributes:
      beta: DPO's inverse temperature. lr_scale / lora_lr_scale: multipliers of the projection's and the LoRA
        adapters' learning-rate schedules (1: the config's). visual_noise / text_noise: the noise rates.
      nll_weight: the chosen command's NLL in the loss. demo_weight: the replayed demonstrations' NLL.
      trust_region: the projection's largest relative movement from pi_ref's (0: unbounded).
    """

    beta: jax.Array
    lr_scale: jax.Array
    lora_lr_scale: jax.Array
    visual_noise: jax.Array
    text_noise: jax.Array
    nll_weight: jax.Array
    demo_weight: jax.Array
    trust_region: jax.Array

    @classmethod
    def from_config(cls, config) -> "Hyper":
        """The values an `emac_config` sets (the learning-rate scales 1)."""
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(beta=f32(config.beta), lr_scale=f32(1.0), lora_lr_scale=f32(1.0),
                   visual_noise=f32(config.visual_noise), text_noise=f32(config.text_noise),
                   nll_weight=f32(config.nll_weight), demo_weight=f32(config.demo_weight),
                   trust_region=f32(config.trust_region))


HYPER_KEYS = tuple(f.name for f in dataclasses.fields(Hyper))


def _member_value(fn: str, key: str, value, current: jax.Array, dtype) -> jax.Array:
    """`value` as a value of the state field `current`: one value (broadcast over the members of a stacked state)
    or one per member; a ValueError naming `fn` and `key` when the shape fits neither."""
    v = jnp.asarray(value, dtype)
    if v.ndim == 0:
        v = jnp.broadcast_to(v, current.shape)
    if v.shape != current.shape:
        raise ValueError(f"{fn}: {key} has shape {v.shape}; this state's is {current.shape} (one value, or one per "
                         "member of a stacked state).")
    return v


@struct.dataclass
class EmacState:
    """The whole run's state (checkpointed as one pytree).

    Attributes:
      vlm: `DPOState` of pi_theta (projection trainable, pi_ref's projection beside it).
      lm_params: M_l's frozen base weights. adapters / lora_opt: its LoRA adapters and their AdamW state.
      memory: P. buffer: D (preference pairs). demos: the demonstrations replayed beside D (identical pairs: the
        expert's command on both sides; empty unless `make_emac` was given some). iteration: int32[] trials done.
      replan, expert_finetune: bool[], the ablation switches as values (so the paper's rows share one compiled
        step and can be vmapped together with seeds; `init` sets them from the config, `with_switches` changes them).
      hyper: `Hyper`, the hyperparameters that are values (`init` sets them from the config, `with_hyper` changes
        them).
    """

    vlm: DPOState
    lm_params: Any
    adapters: LoraAdapters
    lora_opt: Any
    memory: Memory
    buffer: buf.Buffer
    demos: buf.Buffer
    iteration: jax.Array
    replan: jax.Array
    expert_finetune: jax.Array
    hyper: Hyper

    def with_hyper(self, **values) -> "EmacState":
        """The state with other value hyperparameters, e.g. `with_hyper(beta=0.5, visual_noise=0.2)` (keys:
        `HYPER_KEYS`). On a stacked state (`jax.vmap(init)(keys)`) a value may be one per member:
        `with_hyper(beta=jnp.array([0.05, 0.1, 0.5]))`."""
        bad = sorted(set(values) - set(HYPER_KEYS))
        if bad:
            raise ValueError(f"with_hyper: unknown key(s) {bad}; the value hyperparameters are {HYPER_KEYS}.")
        out = {}
        for k, v in values.items():
            v = _member_value("with_hyper", k, v, getattr(self.hyper, k), jnp.float32)
            if not isinstance(v, jax.core.Tracer):
                if k in ("visual_noise", "text_noise") and not bool(jnp.all((v >= 0.0) & (v <= 1.0))):
                    raise ValueError(f"with_hyper: {k}={values[k]} must be a rate in [0, 1].")
                if k in ("beta", "lr_scale", "lora_lr_scale") and not bool(jnp.all(v > 0.0)):
                    raise ValueError(f"with_hyper: {k}={values[k]} must be > 0.")
                if k in ("nll_weight", "demo_weight", "trust_region") and not bool(jnp.all(jnp.isfinite(v) & (v >= 0))):
                    raise ValueError(f"with_hyper: {k}={values[k]} must be a finite number >= 0.")
            out[k] = v
        return self.replace(hyper=self.hyper.replace(**out))

    def with_switches(self, *, replan: bool | None = None, expert_finetune: bool | None = None) -> "EmacState":
        """The state with other ablation switches (e.g. the "frozen LLM" row: `expert_finetune=False`); on a stacked
        state, one value or one per member."""
        out = self
        if replan is not None:
            out = out.replace(replan=_member_value("with_switches", "replan", replan, out.replan, bool))
        if expert_finetune is not None:
            out = out.replace(expert_finetune=_member_value("with_switches", "expert_finetune", expert_finetune,
                                                            out.expert_finetune, bool))
        return out


@dataclasses.dataclass(frozen=True)
class _Env:
    """What the step needs to know about an environment of either family."""

    env: Any
    alfworld: bool

    def task_id(self, state) -> jax.Array:
        if self.alfworld:
            return jnp.maximum(state.info["game"], 0).astype(jnp.int32)
        return state.info["task"].astype(jnp.int32)

    def num_tasks(self) -> int:
        return len(self.env.games) if self.alfworld else int(self.env.tasks.rows.shape[0])

    def won(self, state) -> jax.Array:
        return state.pipeline_state.game.won if self.alfworld else state.info["task_success"]

    def horizon(self) -> int:
        return 30 if self.alfworld else int(self.env.config.max_skill_steps)


def make_policy_update(config, vlm_model: VLM, *, trainable: str = PROJECTION):
    """`(init(params) -> DPOState, update(vstate, batch, valid, hyper) -> (vstate, metrics))`: step 5's update of
    pi_theta's projection on one minibatch, as the EMAC+ step runs it (usable on its own: a fixed batch of pairs).

    `batch = (pairs PreferenceBatch [B], demos PreferenceBatch [N] or None)`, `valid = (bool[B], bool[N] or None)`:
    DPO (`config.loss="dpo"`, with `hyper.nll_weight` x the chosen command's NLL) or token CE on the chosen
    command (`"ce"`, the paper's ablation), plus `hyper.demo_weight` x the demonstrations' NLL; then the trust region
    (`hyper.trust_region`). The optimizer is AdamW over `iterations * epochs * num_batches` updates (linear warm-up
    of `warmup_steps`, linear decay to 0), its rate scaled by `hyper.lr_scale`. `trainable`: the regex of the
    parameters that train (the method's: the projection; a wider one is a diagnostic, e.g. whether the frozen
    vision features can express a teacher's labels at all)."""
    validate_config(config)
    cfg = config
    n_updates = cfg.iterations * cfg.epochs * cfg.num_batches
    vlm_tx = optim.adamw(cfg.learning_rate, n_updates, cfg.warmup_steps, weight_decay=cfg.weight_decay)
    dpo_init, dpo_step = make_dpo_step(vlm_model, optimizer=vlm_tx, beta=cfg.beta, loss_type=cfg.dpo_loss_type,
                                       label_smoothing=cfg.label_smoothing, nll_weight=cfg.nll_weight,
                                       average=cfg.average, trainable=trainable)

    def ce_update(vstate: DPOState, batch: PreferenceBatch, valid, update_scale, anchor, anchor_valid, anchor_w):
        def ce(train, b_, ok):
            params = optim.combine(train, vstate.frozen)
            logits = vlm_model.apply({"params": params}, b_.image, b_.chosen_tokens, b_.chosen_attention)
            mask = b_.chosen_response & b_.chosen_attention & ok[:, None]
            return token_cross_entropy(logits, b_.chosen_tokens, mask, shift=True)

        def loss_fn(train):
            main = ce(train, batch, valid)
            if anchor is None:
                return main, jnp.zeros((), jnp.float32)
            a_loss = ce(train, anchor, anchor_valid)
            return main + anchor_w * a_loss, a_loss

        (loss, a_loss), grads = jax.value_and_grad(loss_fn, has_aux=True)(vstate.trainable)
        updates, opt = vlm_tx.update(grads, vstate.opt_state, vstate.trainable)
        updates = jax.tree.map(lambda u: u * update_scale, updates)
        train = optax.apply_updates(vstate.trainable, updates)
        anyv = jnp.any(valid)
        new = vstate.replace(step=vstate.step + anyv.astype(jnp.int32), trainable=select(anyv, train, vstate.trainable),
                             opt_state=select(anyv, opt, vstate.opt_state))
        zero = jnp.zeros((), jnp.float32)
        return new, {"loss": loss, **{k: zero for k in _DPO_METRICS}, "loss/anchor": a_loss,
                     "pairs/valid": jnp.sum(valid).astype(jnp.float32)}

    def bound(vs: DPOState, radius) -> tuple[DPOState, jax.Array]:
        """The trust region: the projection scaled back onto ||theta - theta_ref|| = radius ||theta_ref|| when an
        update took it further (radius 0: unbounded); returns the state and its relative movement."""
        delta = jax.tree.map(jnp.subtract, vs.trainable, vs.ref_trainable)
        move = optax.tree.norm(delta) / jnp.maximum(optax.tree.norm(vs.ref_trainable), 1e-12)
        scale = jnp.where((radius > 0) & (move > radius), radius / jnp.maximum(move, 1e-12), 1.0)
        train = jax.tree.map(lambda t, r, d: jnp.where(scale < 1.0, r + scale * d, t), vs.trainable, vs.ref_trainable,
                             delta)
        return vs.replace(trainable=train), move * scale

    def minibatch_update(vs: DPOState, batch, valid, hp: Hyper):
        (pairs, anchor), (ok, anchor_ok) = batch, valid
        if cfg.loss == "dpo":
            vs, m = dpo_step(vs, pairs, ok, beta=hp.beta, update_scale=hp.lr_scale, nll_weight=hp.nll_weight,
                             anchor=anchor, anchor_valid=anchor_ok, anchor_weight=hp.demo_weight)
        else:
            vs, m = ce_update(vs, pairs, ok, hp.lr_scale, anchor, anchor_ok, hp.demo_weight)
        vs, move = bound(vs, hp.trust_region)
        zero = jnp.zeros((), jnp.float32)
        return vs, {"loss": m["loss"], **{kk: m.get(kk, zero) for kk in _DPO_METRICS}, "pairs/valid": m["pairs/valid"],
                    "movement": move}

    return dpo_init, minibatch_update


def demo_pairs(spec: pol.PolicySpec, demos) -> tuple[PreferenceBatch, jax.Array]:
    """`(PreferenceBatch [N], valid bool[N])` of a flat demonstration `stages.Trajectory` (`collect_demos(...)`,
    stage C's data): each step's prompt with the expert's command on both sides (an identical pair, which DPO
    masks out of the preference term: only its NLL counts), valid where the step was live."""
    pairs = jax.vmap(lambda o, h, hl, t, n: pol.preference_example(spec, o, h, hl, t, n, t, n))(
        demos.obs, demos.history, demos.history_len, demos.expert_tokens, demos.expert_len)
    return pairs, demos.live.astype(bool)


def _build(config, env, *, vlm, expert, world, expert_spec, demos=None):
    """`(init, step, pieces)`: see `make_emac`."""
    validate_config(config)
    cfg = config
    vlm_model, ref_params = vlm
    lm_model, lm_params0 = expert
    espec = expert_spec or ex.ExpertSpec(world.space)
    espec.check(lm_model)
    if vlm_model.config.lm.vocab_size != world.space.vocab_size:
        raise ValueError(f"make_emac: the VLM's LM has vocab_size={vlm_model.config.lm.vocab_size}, the TextWorld's "
                         f"TokenSpace {world.space.vocab_size}: build both models over world.space.")
    e = _Env(env, alfworld=pol._is_alfworld(env))
    spec = pol.PolicySpec.for_env(env, world.space, history_len=cfg.history_len)
    horizon = cfg.horizon or e.horizon()
    b, k = cfg.num_envs, spec.action_len
    dpo_init, minibatch_update = make_policy_update(cfg, vlm_model)
    lora_tx = optim.adamw(cfg.lora_lr, cfg.iterations * cfg.lora_steps, cfg.lora_warmup_steps, weight_decay=0.0)
    oracle = expert_fn(env)
    ft_step = make_finetune_step(lm_model, lora_tx)
    commands_fn = (lambda s: pol.command_table(env, s))  # noqa: E731
    vocab = world.space.env_vocab
    example = _example_shapes(spec, env)

    def check_demos(d):
        pairs, valid = d
        if jax.tree.structure(pairs) != jax.tree.structure(example) or any(
                jnp.shape(x)[1:] != jnp.shape(e) for x, e in zip(jax.tree.leaves(pairs), jax.tree.leaves(example))
        ) or jnp.shape(valid) != jnp.shape(pairs.chosen_tokens)[:1]:
            raise ValueError("make_emac: `demos` do not have this env's pair shapes (image "
                             f"{tuple(example.image.shape)}, tokens {tuple(example.chosen_tokens.shape)}, valid [N]); "
                             "build them with emac.demo_pairs from demonstrations of the same env and PolicySpec.")
        return d

    demos = None if demos is None else check_demos(demos)

    def init(key, lm_params=None, vlm_params=None, demo_data=None) -> EmacState:
        """The start of a run: pi_theta = pi_ref = `vlm_params` (default: the given pi_ref), M_l = `lm_params`
        (default: the given expert's) with fresh LoRA adapters (B = 0: M_l starts exactly as given); the replayed
        demonstrations `demo_data` (default: `make_emac`'s `demos`)."""
        lm_p = lm_params0 if lm_params is None else lm_params
        adapters = lora_init(key, lm_p, rank=cfg.lora_rank, alpha=cfg.lora_alpha, targets=cfg.lora_targets)
        d = demos if demo_data is None else check_demos(demo_data)
        if cfg.demo_batch and d is None:
            raise ValueError(f"make_emac: demo_batch={cfg.demo_batch} replays demonstrations, but none were given; "
                             "pass demos=emac.demo_pairs(spec, stage_c_demos) to make_emac (or demo_data= to init), "
                             "or set demo_batch=0.")
        demo_buf = buf.Buffer.create(example, int(jnp.shape(d[1])[0]) if d is not None else 1)
        if d is not None:
            demo_buf = buf.add(demo_buf, *d)
        return EmacState(vlm=dpo_init(ref_params if vlm_params is None else vlm_params), lm_params=lm_p,
                         adapters=adapters,
                         lora_opt=lora_tx.init(adapters), memory=espec.memory(e.num_tasks()),
                         buffer=buf.Buffer.create(example, cfg.buffer_capacity), demos=demo_buf,
                         iteration=jnp.zeros((), jnp.int32),
                         replan=jnp.asarray(cfg.replan, bool), expert_finetune=jnp.asarray(cfg.expert_finetune, bool),
                         hyper=Hyper.from_config(cfg))

    # ------------------------------------------------------------------------------ 1, 2, 4: rollout + labels
    def start(state: EmacState, key):
        """The B environments at their start, their task ids and the memory entries of those tasks (fixed for the
        rollout)."""
        s0 = jax.vmap(env.reset)(jax.random.split(key, b))
        tasks = jax.vmap(e.task_id)(s0)
        return s0, tasks, gather(state.memory, tasks)

    def teacher(state: EmacState, s, ct, cl, mem, ehist, k_exp, k_txt):
        """(x_a* id int32[], its tokens int32[K]): the chosen side of the step's pair, by `cfg.teacher`."""
        if cfg.teacher == "lm":
            text_obs = s.obs.replace(text=noise_fns.replace_tokens(k_txt, s.obs.text, s.obs.text_len,
                                                                   state.hyper.text_noise, vocab))
            return ex.next_action(lm_model, state.lm_params, state.adapters, espec, world, text_obs, mem, k_exp,
                                  commands=(ct, cl), temperature=cfg.expert_temperature, history=ehist)
        if cfg.teacher == "oracle":
            a_star = oracle(s).astype(jnp.int32)
        else:
            ok = s.obs.admissible & (cl > 0)
            a_star = jax.random.categorical(k_exp, jnp.where(ok, 0.0, -jnp.inf)).astype(jnp.int32)
        star = jnp.where(jnp.arange(k) < cl[a_star], ct[a_star], 0).astype(jnp.int32)
        return a_star, star

    def one(state: EmacState, s, hist, hlen, won, ehist, mem, key):
        """One skill of one environment: the agent acts, the expert labels, the env steps (a live-masked update).
        hist/hlen: the agent's own past actions (its prompt's); ehist: the executed commands (the expert's)."""
        k_noise, k_act, k_exp, k_txt = jax.random.split(key, 4)
        ct, cl = commands_fn(s)
        hp = state.hyper
        seen = s.obs
        # the rates are values (so they sweep in one program); rate 0 leaves a channel exact
        seen = noise_fns.noisy_observation(k_noise, seen, vocab_size=vocab, crop_rate=hp.visual_noise,
                                           enlarge_rate=hp.visual_noise, patch_rate=hp.visual_noise)
        a, said = pol.act(vlm_model, state.vlm.params, spec, seen, hist, hlen, ct, cl, k_act, greedy=cfg.greedy,
                          temperature=cfg.temperature)
        a_star, star = teacher(state, s, ct, cl, mem, ehist, k_exp, k_txt)
        if cfg.track_ref:  # pi_ref's own greedy action on the same observation and history
            a_ref, _ = pol.act(vlm_model, optim.combine(state.vlm.ref_trainable, state.vlm.frozen), spec, seen, hist,
                               hlen, ct, cl, k_act, greedy=cfg.greedy, temperature=cfg.temperature)
        else:
            a_ref = jnp.int32(-2)  # matches no command: the actions/pi_ref and actions/third metrics are not reported
        live = (s.done == 0) & ~won
        env_a = pol.env_action(a, s.obs.admissible)
        nxt = env.step(s, env_a)
        ok = nxt.info[world.ok_key].astype(bool) & (a >= 0)
        pair = pol.preference_example(spec, seen, hist, hlen, star, pol.tokens_length(star), said,
                                      pol.tokens_length(said))
        new_hist, new_hlen = push_history(hist, hlen, said)
        new_ehist = push_history(*ehist, ct[env_a])  # the expert reads the commands executed (ExpertSpec.history_len)
        keep = lambda n, o: select(live, n, o)  # noqa: E731
        won = won | (live & e.won(nxt).astype(bool))
        rec = dict(pair=pair, live=live, action=env_a, ok=ok,
                   invalid=live & (a < 0), agree=live & (a == a_star), ref_agree=live & (a == a_ref),
                   third=live & (a != a_star) & (a != a_ref), state=keep(nxt, s))
        return keep(nxt, s), keep(new_hist, hist), keep(new_hlen, hlen), won, keep(new_ehist, ehist), rec

    def first_carry(s0):
        ehist = (jnp.zeros((b, espec.history_len, k), jnp.int32), jnp.zeros((b,), jnp.int32))
        return (s0, jnp.zeros((b, spec.history_len, k), jnp.int32), jnp.zeros((b,), jnp.int32),
                jnp.zeros((b,), bool), ehist)

    def finish_rollout(s0, rec):
        """rec's leaves [B, T, ...] -> (states [B, T+1, ...], rec without the states)."""
        rec = dict(rec)
        states = jax.tree.map(lambda a, c: jnp.concatenate([a[:, None], c], axis=1), s0, rec.pop("state"))
        return states, rec

    def rollout(state: EmacState, key):
        k_reset, k_run = jax.random.split(key)
        s0, tasks, entries = start(state, k_reset)
        one_b = jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0, 0, 0))

        def body(carry, key):
            *carry, rec = one_b(state, *carry, entries, jax.random.split(key, b))
            return tuple(carry), rec

        (_, _, _, won, _), rec = jax.lax.scan(body, first_carry(s0), jax.random.split(k_run, horizon))
        rec = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), rec)  # [B, T, ...]
        states, rec = finish_rollout(s0, rec)
        return s0, tasks, entries, states, won, rec

    def rollout_metrics(won, rec):
        live = rec["live"]
        n_live = jnp.maximum(jnp.sum(live), 1)
        return {"success": jnp.mean(won.astype(jnp.float32)),
                "steps": jnp.mean(jnp.sum(live, axis=1).astype(jnp.float32)),
                "invalid": jnp.sum(rec["invalid"]) / n_live,
                "expert_agreement": jnp.sum(rec["agree"]) / n_live,
                # where pi_theta's command went: the teacher's, pi_ref's, or a third one (neither)
                "actions/teacher": jnp.sum(rec["agree"]) / n_live,
                **({"actions/pi_ref": jnp.sum(rec["ref_agree"]) / n_live,
                    "actions/third": jnp.sum(rec["third"]) / n_live} if cfg.track_ref else {})}

    # ------------------------------------------------------------------------------ 3: feedback, verified replans
    def trajectory(states, won, rec):
        return ex.Trajectory(states=states, actions=rec["action"], ok=rec["ok"], live=rec["live"], success=won,
                             matched=jnp.ones_like(rec["ok"]))

    def retrospect_one(state: EmacState, traj, entry, key):
        return ex.retrospect(lm_model, state.lm_params, state.adapters, espec, world, env.step, traj, entry, key,
                             commands_fn=commands_fn)

    def remember(state: EmacState, tasks, retro):
        retro = retro.replace(verified=retro.verified & state.replan, failed=retro.failed & state.replan)
        return retro, ex.push_retrospection(state.memory, tasks, retro)

    def feedback(state: EmacState, tasks, entries, states, won, rec, key):
        retro = jax.vmap(retrospect_one, in_axes=(None, 0, 0, 0))(state, trajectory(states, won, rec), entries,
                                                                   jax.random.split(key, b))
        return remember(state, tasks, retro)

    # ------------------------------------------------------------------------------ 5: DPO / CE epochs on D
    def minibatches(buffer, demos, key):
        """One epoch's minibatches of D, `((pairs, demo rows), (valid, demo valid))`, leaves [num_batches, ...]:
        D's without replacement; `demo_batch` demonstration rows per minibatch drawn with replacement (none when
        demo_batch is 0)."""
        pairs, mask = buf.minibatches(buffer, key, batch_size=cfg.batch_size, num_batches=cfg.num_batches)
        if not cfg.demo_batch:
            return (pairs, None), (mask, None)
        idx = jax.random.randint(jax.random.fold_in(key, 1), (cfg.num_batches, cfg.demo_batch), 0,
                                 jnp.maximum(demos.size, 1))
        rows = jax.tree.map(lambda x: x[idx], demos.data)
        return (pairs, rows), (mask, jnp.broadcast_to(demos.size > 0, idx.shape))

    def policy_metrics(ms):
        w = ms["pairs/valid"]
        mean = lambda x: jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)  # noqa: E731
        # dpo/chosen, dpo/rejected: beta x log(pi_theta / pi_ref) of the expert's and the agent's commands (TRL's
        # rewards/chosen and rewards/rejected); both falling while dpo/margins stays near 0 means the projection
        # lowers the likelihood of every command, the expert's too. policy/movement: the projection's relative
        # distance from pi_ref's after the iteration's last update
        return {"policy/loss": mean(ms["loss"]), **{name: mean(ms[k]) for k, name in _DPO_METRICS.items()},
                "policy/movement": ms["movement"].reshape(-1)[-1]}

    def update_policy(vstate: DPOState, buffer, demos, key, hp: Hyper):
        def epoch(vs, k):
            batches, mask = minibatches(buffer, demos, k)
            return jax.lax.scan(lambda v, xs: minibatch_update(v, *xs, hp), vs, (batches, mask))

        vstate, ms = jax.lax.scan(epoch, vstate, jax.random.split(key, cfg.epochs))
        return vstate, policy_metrics(ms)

    # ------------------------------------------------------------------------------ 6: LoRA on verified replans
    def expert_batch(state: EmacState, retro):
        batch = ex.retro_batch(retro)
        return batch.replace(weight=batch.weight * state.expert_finetune.astype(jnp.float32))

    def lora_update(state: EmacState, adapters, opt, batch):
        adapters2, opt2, m = ft_step(adapters, opt, batch, state.lm_params,
                                     update_scale=state.hyper.lora_lr_scale)
        anyv = jnp.sum(batch.weight) > 0
        return select(anyv, adapters2, adapters), select(anyv, opt2, opt), m["lora/loss"]

    def update_expert(state: EmacState, retro):
        batch = expert_batch(state, retro)

        def body(carry, _):
            adapters, opt, loss = lora_update(state, *carry, batch)
            return (adapters, opt), loss

        (adapters, opt), losses = jax.lax.scan(body, (state.adapters, state.lora_opt), None, length=cfg.lora_steps)
        return adapters, opt, losses

    def aggregate(buffer, won, rec):
        pairs = jax.tree.map(lambda x: x.reshape((b * horizon,) + x.shape[2:]), rec["pair"])
        keep = rec["live"] & (~won[:, None] if cfg.pairs == "failed" else True)
        return buf.add(buffer, pairs, keep.reshape(-1))

    def finish(state: EmacState, metrics, retro, memory, adapters, lora_opt, last_lora_loss, buffer, vstate, pm):
        metrics = dict(metrics)
        metrics["replans/failed"] = jnp.sum(retro.failed).astype(jnp.float32)
        metrics["replans/verified"] = jnp.sum(retro.verified).astype(jnp.float32)
        metrics["expert/plan_nll"] = last_lora_loss
        metrics.update(pm)
        metrics["buffer/size"] = buffer.size.astype(jnp.float32)
        new = state.replace(vlm=vstate, adapters=adapters, lora_opt=lora_opt, memory=memory, buffer=buffer,
                            iteration=state.iteration + 1)
        return new, metrics

    def step(state: EmacState, key) -> tuple[EmacState, dict]:
        k_roll, k_fb, k_pol = jax.random.split(key, 3)
        s0, tasks, entries, states, won, rec = rollout(state, k_roll)
        metrics = rollout_metrics(won, rec)
        retro, memory = feedback(state, tasks, entries, states, won, rec, k_fb)
        adapters, lora_opt, losses = update_expert(state, retro)
        buffer = aggregate(state.buffer, won, rec)
        vstate, pm = update_policy(state.vlm, buffer, state.demos, k_pol, state.hyper)
        return finish(state, metrics, retro, memory, adapters, lora_opt, losses[-1], buffer, vstate, pm)

    pieces = _Pieces(start=start, one=one, first_carry=first_carry, finish_rollout=finish_rollout,
                     rollout_metrics=rollout_metrics, trajectory=trajectory, retrospect_one=retrospect_one,
                     remember=remember, expert_batch=expert_batch, lora_update=lora_update, aggregate=aggregate,
                     minibatches=minibatches, minibatch_update=minibatch_update, policy_metrics=policy_metrics,
                     finish=finish, num_envs=b, horizon=horizon, epochs=cfg.epochs, num_batches=cfg.num_batches,
                     lora_steps=cfg.lora_steps)
    return init, step, pieces


@dataclasses.dataclass(frozen=True)
class _Pieces:
    """The step's parts as pure functions (what `make_emac_host_loop` jits one by one)."""

    start: Any
    one: Any
    first_carry: Any
    finish_rollout: Any
    rollout_metrics: Any
    trajectory: Any
    retrospect_one: Any
    remember: Any
    expert_batch: Any
    lora_update: Any
    aggregate: Any
    minibatches: Any
    minibatch_update: Any
    policy_metrics: Any
    finish: Any
    num_envs: int
    horizon: int
    epochs: int
    num_batches: int
    lora_steps: int


def make_emac(config, env, *, vlm: tuple[VLM, Any], expert: tuple[DecoderLM, Any], world: TextWorld,
              expert_spec: ex.ExpertSpec | None = None, demos: tuple[PreferenceBatch, jax.Array] | None = None):
    """`(init(key) -> EmacState, step(state, key) -> (state, metrics))` for `env` (a tabletop `SkillEnv` or the
    ALFWorld twin `AlfworldEnv`).

    Args:
      config: `emac_config()` (validated here, before anything compiles).
      vlm: (the `VLM` module, pi_ref's full params: stage C's result; its LM is frozen).
      expert: (the `DecoderLM` of M_l, its pretrained params: stage A's result, or random ones for "abla").
      world: the domain's `TextWorld` (its TokenSpace must be the VLM's and the expert's).
      expert_spec: M_l's prompt shapes (default `ExpertSpec(world.space)`).
      demos: `demo_pairs(spec, stage_c_demos)`, the demonstrations replayed beside D when `config.demo_batch` > 0.
    """
    init, step, _ = _build(config, env, vlm=vlm, expert=expert, world=world, expert_spec=expert_spec, demos=demos)
    return init, step


# The host loop's calls by the part of the iteration they belong to (the keys of `host_step(..., timings=d)`).
HOST_LOOP_PARTS = {
    "rollout": ("start", "first_carry", "one", "finish_rollout", "rollout_metrics", "trajectory"),
    "retrospection": ("retrospect_one", "remember", "expert_batch"),
    "lora": ("lora_update",),
    "dpo": ("aggregate", "minibatches", "minibatch_update", "policy_metrics"),
    "finish": ("finish",),
}


def make_emac_host_loop(config, env, *, vlm: tuple[VLM, Any], expert: tuple[DecoderLM, Any], world: TextWorld,
                        expert_spec: ex.ExpertSpec | None = None,
                        demos: tuple[PreferenceBatch, jax.Array] | None = None):
    """The same iteration as `make_emac`'s step, driven from the host: `(init, host_step)`.

    `host_step(state, key) -> (state, metrics)` runs the very functions the fused step is made of, each jitted on
    its own, the way agent loops that talk to their environments one at a time run (EMMA's public code drives its
    environments from an HTTP server): every environment's every skill is one call (act, label, step), every
    episode's retrospection is one call, every minibatch and every LoRA step is one call, and the results travel
    through the host between calls. It uses the same random keys as the fused step, so both give the same run (up
    to floating-point reassociation between batched and per-environment kernels). It exists as the baseline of
    `experiments/benchmarks/emac_step.py`; train with `make_emac`.

    `host_step(state, key, timings=d)` also adds every call's wall seconds (waiting for its result) to the dict `d`
    under its part of the iteration, `HOST_LOOP_PARTS`' keys (rollout, retrospection, lora, dpo, finish): where the
    host loop's time goes. Waiting on each call loses a little overlap, so time the whole loop without it.
    """
    init, _, p = _build(config, env, vlm=vlm, expert=expert, world=world, expert_spec=expert_spec, demos=demos)
    b, horizon = p.num_envs, p.horizon
    jitted = {name: jax.jit(getattr(p, name)) for names in HOST_LOOP_PARTS.values() for name in names}
    part_of = {name: part for part, names in HOST_LOOP_PARTS.items() for name in names}

    def timed(name, timings):
        def call(*args):
            t = time.perf_counter()
            out = jax.block_until_ready(jitted[name](*args))
            timings[part_of[name]] = timings.get(part_of[name], 0.0) + time.perf_counter() - t
            return out
        return call

    row = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    stack = lambda trees: jax.tree.map(lambda *xs: jnp.stack(xs), *trees)  # noqa: E731

    def host_step(state: EmacState, key, timings: dict | None = None):
        j = jitted if timings is None else {name: timed(name, timings) for name in jitted}
        k_roll, k_fb, k_pol = jax.random.split(key, 3)
        k_reset, k_run = jax.random.split(k_roll)
        s0, tasks, entries = j["start"](state, k_reset)
        carry0 = j["first_carry"](s0)
        carries = [row(carry0, i) for i in range(b)]
        mems = [row(entries, i) for i in range(b)]
        recs = [[] for _ in range(b)]
        for kt in jax.random.split(k_run, horizon):
            keys = jax.random.split(kt, b)
            for i in range(b):
                *c, rec = j["one"](state, *carries[i], mems[i], keys[i])
                carries[i] = tuple(c)
                recs[i].append(rec)
        rec = stack([stack(r) for r in recs])  # [B, T, ...]
        won = jnp.stack([c[3] for c in carries])
        states, rec = j["finish_rollout"](s0, rec)
        metrics = j["rollout_metrics"](won, rec)
        traj = j["trajectory"](states, won, rec)
        keys = jax.random.split(k_fb, b)
        retro = stack([j["retrospect_one"](state, row(traj, i), mems[i], keys[i]) for i in range(b)])
        retro, memory = j["remember"](state, tasks, retro)
        batch = j["expert_batch"](state, retro)
        adapters, lora_opt = state.adapters, state.lora_opt
        for _ in range(p.lora_steps):
            adapters, lora_opt, lora_loss = j["lora_update"](state, adapters, lora_opt, batch)
        buffer = j["aggregate"](state.buffer, won, rec)
        vstate, ms = state.vlm, []
        for ke in jax.random.split(k_pol, p.epochs):
            batches, mask = j["minibatches"](buffer, state.demos, ke)
            for n in range(p.num_batches):
                vstate, m = j["minibatch_update"](vstate, row(batches, n), row(mask, n), state.hyper)
                ms.append(m)
        pm = j["policy_metrics"](stack(ms))
        return j["finish"](state, metrics, retro, memory, adapters, lora_opt, lora_loss, buffer, vstate, pm)

    return init, host_step


def _example_shapes(spec: pol.PolicySpec, env) -> PreferenceBatch:
    """One preference pair of zeros (the buffer's item template)."""
    obs = jax.eval_shape(env.reset, jax.random.key(0)).obs
    t = spec.seq_len
    z = lambda shape, dt: jnp.zeros(shape, dt)  # noqa: E731
    return PreferenceBatch(image=z(obs.image.shape, obs.image.dtype), chosen_tokens=z((t,), jnp.int32),
                           chosen_attention=z((t,), bool), chosen_response=z((t,), bool),
                           rejected_tokens=z((t,), jnp.int32), rejected_attention=z((t,), bool),
                           rejected_response=z((t,), bool))
