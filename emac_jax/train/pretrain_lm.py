"""Stage A: the expert's prior. The DecoderLM trained as a causal LM on a text-world `Corpus` (token CE on the
plan tokens), with a jitted step on donated state, a tqdm bar, orbax checkpoints with the config beside them, resume,
and a build-once cache keyed by the config and the corpus.

    cfg = PretrainConfig(lm=expert_lm_config(world.space, "expert"), steps=400)
    params = pretrain_lm(cfg, corpus, workdir="runs")      # trains, or loads when runs/lm-<key> is complete

`expert_lm_config(space, size)`: `size="small"` is the `small` preset's LM (3.4M parameters at its vocabulary);
`"expert"` a narrower LM for this CPU (dim 128, 4 layers, about 0.8M parameters), `"tiny"` the tests' one.
"""

from __future__ import annotations

import dataclasses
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
from emac_jax.train.checkpoint import Checkpointer, cache_key, config_to_dict, params_fingerprint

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
    ckpt = Checkpointer(directory / "checkpoints", config=_full_config(config, corpus, init_params), max_to_keep=2)
    abstract = jax.eval_shape(lambda: _init_state(model, config, optimizer, corpus.tokens.shape[1]))
    if init_params is not None and jax.tree.structure(init_params) != jax.tree.structure(abstract.params):
        raise ValueError("pretrain_lm: init_params is not a parameter tree of config.lm's DecoderLM; pass the params "
                         "of an LM built with the same DecoderConfig.")
    state = ckpt.restore(abstract)
    if state is not None and int(state.step) >= config.steps:
        ckpt.close()
        return state.params
    if state is None and init_params is None:
        state = _init_state(model, config, optimizer, corpus.tokens.shape[1])
    elif state is None:
        # a copy: the step donates its state, and the caller's weights must outlive it
        params = jax.tree.map(lambda x, a: jnp.array(x, a.dtype, copy=True), init_params, abstract.params)
        state = LMState(params=params, opt_state=optimizer.init(params), step=jnp.int32(0))
    step_fn = _STEPS.get((config.lm, config))
    if step_fn is None:
        step_fn = _STEPS[(config.lm, config)] = jax.jit(make_lm_step(model, optimizer), donate_argnums=0)
    n = len(corpus)
    data = jax.tree.map(jnp.asarray, corpus)
    bs = config.batch_size
    per_epoch = max(n // bs, 1)
    start = int(state.step)
    lengths = np.asarray(corpus.attention).sum(1) if config.length_bucket else None
    schedule = (-1, None)  # (epoch, its batches) under length bucketing
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=config.steps, initial=start, desc=desc, dynamic_ncols=True)
    metrics = {}
    for i in range(start, config.steps):
        epoch, j = divmod(i, per_epoch)
        if lengths is not None:
            if schedule[0] != epoch:
                schedule = (epoch, bucketed_batches(lengths, bs, config.length_bucket, (config.seed, epoch),
                                                    max_width=corpus.tokens.shape[1]))
            idx, width = schedule[1][j]
            batch = jax.tree.map(lambda x: x[:, :width] if x.ndim == 2 else x, data.batch(idx))
        else:
            perm = np.random.default_rng((config.seed, epoch)).permutation(n)
            idx = perm[(j * bs) % n: (j * bs) % n + bs]
            if len(idx) < bs:
                idx = np.concatenate([idx, perm[: bs - len(idx)]])
            batch = data.batch(idx)
        state, metrics = step_fn(state, batch)
        if bar is not None:
            bar.update(1)
            if (i + 1) % log_every == 0 or i + 1 == config.steps:
                bar.set_postfix({k.split("/")[-1]: f"{float(v):.3f}" for k, v in metrics.items()})
        if (i + 1) % config.checkpoint_every == 0 or i + 1 == config.steps:
            ckpt.save(i + 1, state)
    if bar is not None:
        bar.close()
    ckpt.close()
    return state.params


_STEPS: dict = {}
