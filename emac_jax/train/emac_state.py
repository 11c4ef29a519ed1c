"""EMAC+'s configuration and state: `emac_config` (every key, validated by `validate_config`), the value
hyperparameters `Hyper` and the run's `EmacState` (one pytree, checkpointed whole; see `train.emac`)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
from flax import struct

from emac_jax.agents.memory import Memory
from emac_jax.lora import LoraAdapters
from emac_jax.losses import LOSS_TYPES
from emac_jax.nn.vlm import TRAINABLE_PARTS
from emac_jax.train import buffer as buf
from emac_jax.train.dpo import DPOState

__all__ = ["EmacState", "Hyper", "HYPER_KEYS", "emac_config", "validate_config", "teachers_of", "LOSSES", "TEACHERS",
           "PAIRS"]

LOSSES = ("dpo", "ce")
# who labels the chosen side of every pair: the LM expert M_l (the method), the world's privileged scripted expert
# (a perfect teacher: the control that tells a learner that cannot learn from a teacher that cannot teach), or a
# uniformly random admissible command (what the "abla" row's untrained expert amounts to, made explicit)
TEACHERS = ("lm", "oracle", "random")
# which steps' pairs go into D: every live step (DAgger), only the steps of failed episodes (EMMA), or those with
# the steps of won episodes kept on the agent's own command (self-imitation: their NLL anchors what worked)
PAIRS = ("all", "failed", "own_won")
# the DPO step's metrics that the iteration reports, by the name it reports them under (zeros under loss="ce")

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
        scripted expert: a perfect teacher), "random" (a random admissible command); the state's value
        (`EmacState.with_switches(teacher=...)`), this one at `init`.
      teachers: the other teachers the compiled step can switch to by that value (so an oracle control and the
        method are members of one program); only the teachers named here or in `teacher` are computed (the LM
        expert's labelling costs a decoding of M_l at every step).
      pairs: which steps go into D (`PAIRS`): "all" live steps, only those of "failed" episodes (EMMA), or
        "own_won": the failed episodes' pairs, and every step of a won episode as an identical pair of the agent's
        own command (DPO masks it; with nll_weight > 0 its NLL keeps the command that won, where "all" would push
        the agent from it toward the teacher's choice among equals).
      demo_batch, demo_weight: rows of the demonstrations given to `make_emac` (stage C's, pi_ref's own data)
        replayed in every minibatch, their NLL weighted by demo_weight (0 rows: off).
      trust_region: the largest relative movement ||theta - theta_ref|| / ||theta_ref|| of the projection from
        pi_ref's; an update that goes further is scaled back onto that sphere (0: no bound).
      track_ref: also decode pi_ref's action at every step of the rollout (metrics actions/pi_ref, actions/third).
      learning_rate, warmup_steps, weight_decay: the projection's AdamW.
      trainable: what pi_theta trains (`nn.vlm.TRAINABLE_PARTS`): "projection" (the paper: only the linear
        projection), or a larger learner, "qformer_top" (the projection and the Q-Former's last layer),
        "projection+qformer", or "projection+lm" (the projection and the VLM's LM layers); the trust region then
        bounds all of it.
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
        teacher="lm", teachers=(), pairs="all", demo_batch=0, demo_weight=1.0, trust_region=0.0, track_ref=False,
        learning_rate=1e-3, warmup_steps=2, weight_decay=0.0, trainable="projection",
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
    need("teachers", isinstance(cfg.teachers, (tuple, list)) and all(t in TEACHERS for t in cfg.teachers),
         f"must be a tuple of names of {TEACHERS}")
    need("trainable", cfg.trainable in TRAINABLE_PARTS, f"must be one of {TRAINABLE_PARTS}")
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
        need(k, isinstance(cfg[k], (int, float)) and not isinstance(cfg[k], bool) and math.isfinite(cfg[k])
             and cfg[k] > 0, "must be a finite number > 0")
    for k in ("visual_noise", "text_noise"):
        need(k, isinstance(cfg[k], (int, float)) and 0.0 <= cfg[k] <= 1.0, "must be a rate in [0, 1]")
    need("dpo_loss_type", cfg.dpo_loss_type in LOSS_TYPES, f"must be one of {LOSS_TYPES}")
    need("label_smoothing", isinstance(cfg.label_smoothing, (int, float)) and 0.0 <= cfg.label_smoothing < 0.5,
         "must be in [0, 0.5)")
    need("nll_weight", isinstance(cfg.nll_weight, (int, float)) and not isinstance(cfg.nll_weight, bool)
         and math.isfinite(cfg.nll_weight) and cfg.nll_weight >= 0, "must be a finite number >= 0")
    for k in ("replan", "expert_finetune", "greedy", "average", "track_ref"):
        need(k, isinstance(cfg[k], bool), "must be True or False")
    total = cfg.iterations * cfg.epochs * cfg.num_batches
    need("warmup_steps", isinstance(cfg.warmup_steps, int) and 0 <= cfg.warmup_steps <= total,
         f"must be an int in [0, iterations * epochs * num_batches = {total}]")
    need("lora_warmup_steps", isinstance(cfg.lora_warmup_steps, int)
         and 0 <= cfg.lora_warmup_steps <= cfg.iterations * cfg.lora_steps,
         f"must be an int in [0, iterations * lora_steps = {cfg.iterations * cfg.lora_steps}]")


def teachers_of(cfg) -> tuple[str, ...]:
    """The teachers a step of `cfg` computes: `cfg.teacher` first, then `cfg.teachers` (no name twice)."""
    return tuple(dict.fromkeys((cfg.teacher, *cfg.get("teachers", ()))))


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


def member_value(fn: str, key: str, value, current: jax.Array, dtype) -> jax.Array:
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
      teacher: int32[], who labels the chosen side (an index of `TEACHERS`; a switch like those). teachers: the
        names the step computes (`teachers_of`, static): the values `with_switches(teacher=)` may take.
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
    teacher: jax.Array
    teachers: tuple = struct.field(pytree_node=False, default=("lm",))

    def with_hyper(self, **values) -> "EmacState":
        """The state with other value hyperparameters, e.g. `with_hyper(beta=0.5, visual_noise=0.2)` (keys:
        `HYPER_KEYS`). On a stacked state (`jax.vmap(init)(keys)`) a value may be one per member:
        `with_hyper(beta=jnp.array([0.05, 0.1, 0.5]))`."""
        bad = sorted(set(values) - set(HYPER_KEYS))
        if bad:
            raise ValueError(f"with_hyper: unknown key(s) {bad}; the value hyperparameters are {HYPER_KEYS}.")
        out = {}
        for k, v in values.items():
            v = member_value("with_hyper", k, v, getattr(self.hyper, k), jnp.float32)
            if not isinstance(v, jax.core.Tracer):
                if k in ("visual_noise", "text_noise") and not bool(jnp.all((v >= 0.0) & (v <= 1.0))):
                    raise ValueError(f"with_hyper: {k}={values[k]} must be a rate in [0, 1].")
                if k in ("beta", "lr_scale", "lora_lr_scale") and not bool(jnp.all(v > 0.0)):
                    raise ValueError(f"with_hyper: {k}={values[k]} must be > 0.")
                if k in ("nll_weight", "demo_weight", "trust_region") and not bool(jnp.all(jnp.isfinite(v) & (v >= 0))):
                    raise ValueError(f"with_hyper: {k}={values[k]} must be a finite number >= 0.")
            out[k] = v
        return self.replace(hyper=self.hyper.replace(**out))

    def with_switches(self, *, replan: bool | None = None, expert_finetune: bool | None = None,
                      teacher: str | Any = None) -> "EmacState":
        """The state with other ablation switches (e.g. the "frozen LLM" row: `expert_finetune=False`; the oracle
        control: `teacher="oracle"`, one of the `teachers` its step computes); on a stacked state, one value or one
        per member (a teacher per member: a sequence of names)."""
        out = self
        if teacher is not None:
            names = [teacher] if isinstance(teacher, str) else list(teacher)
            bad = [t for t in names if t not in self.teachers]
            if bad:
                raise ValueError(f"with_switches: teacher {bad[0]!r} is not one this state's step computes "
                                 f"({self.teachers}); build the step with emac_config(teachers=({bad[0]!r},)).")
            ids = [TEACHERS.index(t) for t in names]
            out = out.replace(teacher=member_value("with_switches", "teacher", ids[0] if isinstance(teacher, str)
                                                   else ids, out.teacher, jnp.int32))
        if replan is not None:
            out = out.replace(replan=member_value("with_switches", "replan", replan, out.replan, bool))
        if expert_finetune is not None:
            out = out.replace(expert_finetune=member_value("with_switches", "expert_finetune", expert_finetune,
                                                            out.expert_finetune, bool))
        return out


