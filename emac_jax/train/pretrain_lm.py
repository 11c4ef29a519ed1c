"""Stage A: the expert's prior. The DecoderLM trained as a causal LM on a text-world `Corpus` (token CE on the
plan tokens), a jitted step on donated state driven by the host loop `train.loop.run` (progress bar, checkpoints
with the config beside them, resume, metrics.jsonl), and a build-once cache keyed by the config and the corpus.

    cfg = PretrainConfig(lm=expert_lm_config(world.space, "expert"), steps=400)
    params = pretrain_lm(cfg, corpus, workdir="runs")      # trains, or loads when runs/lm-<key> is complete

`expert_lm_config(space, size)`: `size="small"` is the `small` preset's LM (3.4M parameters at its vocabulary);
`"expert"` a narrower LM for this CPU (dim 128, 4 layers, about 0.8M parameters), `"tiny"` the tests' one.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import pathlib
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from emac_jax import optim
from emac_jax.agents.corpus import Corpus
from emac_jax.agents.finetune import PlanBatch
from emac_jax.agents.tokens import TokenSpace
from emac_jax.losses import token_cross_entropy
from emac_jax.nn.config import DecoderConfig
from emac_jax.nn.decoder import DecoderLM
from emac_jax.nn.presets import get_preset
from emac_jax.train.checkpoint import cache_key, config_to_dict, params_fingerprint
from emac_jax.train.loop import run

__all__ = ["PretrainConfig", "LMState", "expert_lm_config", "make_lm_step", "pretrain_lm", "corpus_digest",
           "run_dir", "bucketed_batches"]


def expert_lm_config(space: TokenSpace, size: str = "expert", **overrides) -> DecoderConfig:
    """The expert's DecoderConfig at the TokenSpace's vocabulary: "tiny", "expert" (this CPU) or "small"."""
    if size in ("tiny", "small"):
        cfg = dataclasses.replace(get_preset(size).lm, vocab_size=space.vocab_size)
        if size == "tiny":
            cfg = dataclasses.replace(cfg, max_len=512)
    elif size == "expert":
        cfg = DecoderConfig(vocab_size=space.vocab_size, dim=128, num_layers=4, num_heads=4, num_kv_heads=2,
                            mlp_dim=352, max_len=512)
    else:
        raise ValueError(f"expert_lm_config: unknown size {size!r}; valid: tiny, expert, small.")
    return dataclasses.replace(cfg, **overrides)


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Stage A's hyperparameters (AdamW with linear warm-up and linear decay to 0)."""

    lm: DecoderConfig
    steps: int = 400
    batch_size: int = 16
    learning_rate: float = 2e-3
    warmup_steps: int = 20
    weight_decay: float = 0.01
    clip_norm: float = 1.0
    seed: int = 0
    checkpoint_every: int = 100
    # 0: every batch is `batch_size` random rows at the corpus's full width. > 0: length bucketing (as seq2seq
    # trainers do): each epoch's shuffled rows are sorted by length within windows of 32 batches, cut into batches
    # (in shuffled order), and each batch is cut to its longest row rounded up to a multiple of `length_bucket`
    # tokens. The loss of a batch is unchanged (the cut columns are padding); far less compute goes to padding when
    # row lengths vary (ALFWorld's prompts: 80 to 350 tokens), at one compiled step per width.
    length_bucket: int = 0

    def __post_init__(self):
        for k in ("steps", "batch_size", "checkpoint_every"):
            if getattr(self, k) <= 0:
                raise ValueError(f"PretrainConfig.{k} must be > 0 (got {getattr(self, k)}).")
        if self.length_bucket < 0:
            raise ValueError(f"PretrainConfig.length_bucket must be >= 0 (0: no bucketing; got {self.length_bucket}).")


@struct.dataclass
class LMState:
    params: dict
    opt_state: optax.OptState
    step: jax.Array


def make_optimizer(config: PretrainConfig) -> optax.GradientTransformation:
    return optim.adamw(config.learning_rate, config.steps, min(config.warmup_steps, config.steps),
                       weight_decay=config.weight_decay, clip_norm=config.clip_norm)


def make_lm_step(model: DecoderLM, optimizer: optax.GradientTransformation) -> Callable:
    """`step(state: LMState, batch: PlanBatch) -> (state, metrics)`: one AdamW step of token CE on the plan tokens
    (`batch.plan_mask & batch.attention`, next-token targets). Jit it with `donate_argnums=0`."""

    def loss_fn(params, batch: PlanBatch):
        logits, _ = model.apply({"params": params}, batch.tokens, batch.attention)
        mask = batch.plan_mask & batch.attention & (batch.weight[:, None] > 0)
        loss = token_cross_entropy(logits, batch.tokens, mask, shift=True)
        pred = jnp.argmax(logits[:, :-1], -1) == batch.tokens[:, 1:]
        m = mask[:, 1:]
        acc = jnp.sum(pred & m) / jnp.maximum(jnp.sum(m), 1)
        return loss, acc

    def step(state: LMState, batch: PlanBatch):
        (loss, acc), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"lm/loss": loss, "lm/token_accuracy": acc, "lm/grad_norm": optax.tree.norm(grads)}
        return LMState(params=params, opt_state=opt_state, step=state.step + 1), metrics

    return step


@functools.partial(jax.jit, static_argnames="config", donate_argnums=0)
def lm_step(state: LMState, batch: PlanBatch, *, config: PretrainConfig):
    """`make_lm_step` of `config`'s LM and optimizer, jitted with the state donated: one compiled program per
    config (equal configs, e.g. a second stage-A LM of the same shape, share it through jit's own cache)."""
    return make_lm_step(DecoderLM(config.lm), make_optimizer(config))(state, batch)


def bucketed_batches(lengths, batch_size: int, bucket: int, seed, max_width: int | None = None
                     ) -> list[tuple[np.ndarray, int]]:
    """One epoch of length-bucketed batches over rows of `lengths` (int[N], tokens per row): [(row ids int[B],
    width)], max(N // B, 1) batches, each width its longest row rounded up to a multiple of `bucket` (at most
    `max_width`, the corpus's width, when given). The rows are
    shuffled by `seed`, sorted by length within windows of 32 batches, cut into batches whose order is shuffled
    again; an epoch leaves out N mod B rows (others each epoch). Deterministic in `seed`."""
    lengths = np.asarray(lengths)
    n = len(lengths)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    if n < batch_size:  # one batch, rows repeated (as the unbucketed schedule wraps around)
        perm = np.resize(perm, batch_size)
    win = 32 * batch_size
    windows = np.split(perm, range(win, len(perm), win))
    order = np.concatenate([w[np.argsort(lengths[w], kind="stable")] for w in windows])
    nb = max(len(order) // batch_size, 1)
    batches = [order[k * batch_size:(k + 1) * batch_size] for k in rng.permutation(nb)]
    cap = np.iinfo(np.int64).max if max_width is None else max_width
    return [(b, int(min(-(-int(lengths[b].max()) // bucket) * bucket, cap))) for b in batches]


def corpus_digest(corpus: Corpus) -> str:
    """A short hash of a corpus's arrays (part of the cache key: another corpus trains another LM)."""
    h = hashlib.sha256()
    for x in (corpus.tokens, corpus.attention, corpus.loss_mask):
        x = np.ascontiguousarray(np.asarray(x))
        h.update(str(x.shape).encode())
        h.update(x.tobytes())
    return h.hexdigest()[:16]


def _full_config(config: PretrainConfig, corpus: Corpus, init_params=None) -> dict:
    out = {"pretrain": config_to_dict(config), "corpus": corpus_digest(corpus)}
    return out if init_params is None else {**out, "init": params_fingerprint(init_params)}


def run_dir(config: PretrainConfig, corpus: Corpus, workdir, init_params=None) -> pathlib.Path:
    """The cache directory of this (config, corpus, starting weights): `workdir/lm-<cache_key>`."""
    return pathlib.Path(workdir) / f"lm-{cache_key(_full_config(config, corpus, init_params))}"


def _init_state(model, config: PretrainConfig, optimizer, width: int) -> LMState:
    params = jax.jit(model.init)(jax.random.key(config.seed), jnp.ones((1, min(width, 8)), jnp.int32))["params"]
    return LMState(params=params, opt_state=optimizer.init(params), step=jnp.int32(0))


def pretrain_lm(config: PretrainConfig, corpus: Corpus, *, workdir, progress: bool = True,
                log_every: int = 25, init_params=None, desc: str = "stage A (LM)") -> dict:
    """Trains (or resumes, or loads) stage A and returns the LM's params.

    The run lives in `run_dir(config, corpus, workdir, init_params)`: a complete run (`config.steps` saved) is
    loaded without training; a partial one resumes from its last checkpoint. `init_params`: start from these
    weights (a fresh optimizer; e.g. a stage A continued on part of its corpus) instead of `config.seed`'s
    initialisation; they are part of the cache key. Raises `CheckpointMismatchError` (from the Checkpointer) when
    the directory holds a checkpoint of another config or model.
    """
    if corpus.tokens.shape[1] > config.lm.max_len:
        raise ValueError(f"pretrain_lm: corpus rows have {corpus.tokens.shape[1]} tokens but the LM's max_len is "
                         f"{config.lm.max_len}; raise DecoderConfig.max_len or shorten the prompts.")
    vmax = int(np.max(np.asarray(corpus.tokens)))
    if vmax >= config.lm.vocab_size:
        raise ValueError(f"pretrain_lm: the corpus holds token id {vmax}, outside the LM's vocab_size="
                         f"{config.lm.vocab_size}; build the DecoderConfig with the corpus's TokenSpace.vocab_size.")
    model = DecoderLM(config.lm)
    optimizer = make_optimizer(config)
    directory = run_dir(config, corpus, workdir, init_params)
    abstract = jax.eval_shape(lambda: _init_state(model, config, optimizer, corpus.tokens.shape[1]))
    if init_params is not None and jax.tree.structure(init_params) != jax.tree.structure(abstract.params):
        raise ValueError("pretrain_lm: init_params is not a parameter tree of config.lm's DecoderLM; pass the params "
                         "of an LM built with the same DecoderConfig.")
    if init_params is None:
        state = _init_state(model, config, optimizer, corpus.tokens.shape[1])
    else:
        # a copy: the step donates its state, and the caller's weights must outlive it
        params = jax.tree.map(lambda x, a: jnp.array(x, a.dtype, copy=True), init_params, abstract.params)
        state = LMState(params=params, opt_state=optimizer.init(params), step=jnp.int32(0))
    batches = _Batches(config, corpus)

    def step(st: LMState, _key):
        return lm_step(st, batches(st), config=config)

    state, _ = run(step, state, key=jax.random.key(config.seed), iterations=config.steps, workdir=directory,
                   config=_full_config(config, corpus, init_params), checkpoint_every=config.checkpoint_every,
                   keep=2, resume=True, progress=progress, desc=desc, tensorboard=False, jit=False,
                   log_every=log_every, postfix=lambda m: {k.split("/")[-1]: f"{v:.3f}" for k, v in m.items()
                                                           if k != "time_s"})
    return state.params


class _Batches:
    """The host side of stage A's steps: batch i of the corpus (epochs of a seeded permutation, or of length
    buckets with `config.length_bucket`), i counted from the state's own step (read once, then in step)."""

    def __init__(self, config: PretrainConfig, corpus: Corpus):
        self.config, self.corpus = config, corpus
        self.data = jax.tree.map(jnp.asarray, corpus)
        self.per_epoch = max(len(corpus) // config.batch_size, 1)
        self.lengths = np.asarray(corpus.attention).sum(1) if config.length_bucket else None
        self.schedule = (-1, None)  # (epoch, its batches) under length bucketing
        self.i = None

    def __call__(self, state: LMState) -> PlanBatch:
        if self.i is None:
            self.i = int(state.step)
        i, self.i = self.i, self.i + 1
        cfg, n, bs = self.config, len(self.corpus), self.config.batch_size
        epoch, j = divmod(i, self.per_epoch)
        if self.lengths is not None:
            if self.schedule[0] != epoch:
                self.schedule = (epoch, bucketed_batches(self.lengths, bs, cfg.length_bucket, (cfg.seed, epoch),
                                                         max_width=self.corpus.tokens.shape[1]))
            idx, width = self.schedule[1][j]
            return jax.tree.map(lambda x: x[:, :width] if x.ndim == 2 else x, self.data.batch(idx))
        perm = np.random.default_rng((cfg.seed, epoch)).permutation(n)
        idx = perm[(j * bs) % n: (j * bs) % n + bs]
        if len(idx) < bs:
            idx = np.concatenate([idx, perm[: bs - len(idx)]])
        return self.data.batch(idx)
