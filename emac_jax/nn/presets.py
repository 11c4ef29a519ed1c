"""Size presets of the VLM (`tiny`, `small`, `paper`), parameter counts and FLOPs.

* `tiny`: tests; builds and steps in seconds on a CPU.
* `small`: CPU experiments (minutes).
* `paper`: the paper's architecture table: ViT-L/14 at 224, a 12-layer BERT-base-sized Q-Former with 32 queries,
  a 7B Llama/Vicuna-sized LM (4096 wide, 32 layers, 32 heads, SwiGLU 11008, vocabulary 32000). The frozen parts
  are stored and computed in bfloat16 (the trained projection keeps float32 master weights); the LM's layers are
  rematerialised, so backpropagating into the projection through 32 layers fits one GPU.

`python -m emac_jax.nn` prints the table of parameters and FLOPs (built with `jax.eval_shape`, so even
`paper` allocates nothing).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from emac_jax.nn.config import DecoderConfig, QFormerConfig, ViTConfig, VLMConfig

__all__ = ["PRESETS", "get_preset", "param_counts", "lm_flops_per_token", "vision_flops_per_image", "report"]


def _tiny() -> VLMConfig:
    return VLMConfig(
        vit=ViTConfig(image_size=16, patch_size=8, width=32, depth=2, num_heads=2, mlp_dim=64),
        qformer=QFormerConfig(num_queries=4, width=32, depth=2, num_heads=2, mlp_dim=64, cross_attention_freq=2,
                              encoder_width=32),
        lm=DecoderConfig(vocab_size=128, dim=32, num_layers=2, num_heads=4, num_kv_heads=2, mlp_dim=64,
                         max_len=128),
    )


def _small() -> VLMConfig:
    return VLMConfig(
        vit=ViTConfig(image_size=64, patch_size=8, width=128, depth=4, num_heads=4, mlp_dim=256),
        qformer=QFormerConfig(num_queries=16, width=128, depth=4, num_heads=4, mlp_dim=256, cross_attention_freq=2,
                              encoder_width=128),
        lm=DecoderConfig(vocab_size=1024, dim=256, num_layers=4, num_heads=8, num_kv_heads=4, mlp_dim=688,
                         max_len=512),
    )


def _paper() -> VLMConfig:
    return VLMConfig(
        vit=ViTConfig(image_size=224, patch_size=14, width=1024, depth=24, num_heads=16, mlp_dim=4096,
                      dtype="bfloat16", param_dtype="bfloat16"),
        qformer=QFormerConfig(num_queries=32, width=768, depth=12, num_heads=12, mlp_dim=3072,
                              cross_attention_freq=2, encoder_width=1024, dtype="bfloat16", param_dtype="bfloat16"),
        lm=DecoderConfig(vocab_size=32000, dim=4096, num_layers=32, num_heads=32, num_kv_heads=32, mlp_dim=11008,
                         max_len=2048, norm_eps=1e-6, dtype="bfloat16", param_dtype="bfloat16", remat="full"),
    )


PRESETS = {"tiny": _tiny, "small": _small, "paper": _paper}


def get_preset(name: str, *, vit: dict | None = None, qformer: dict | None = None, lm: dict | None = None
               ) -> VLMConfig:
    """A preset's `VLMConfig`, with optional field overrides per part, e.g. `get_preset("tiny", lm={"vocab_size": 300})`.

    Raises a ValueError naming the preset or field that does not exist.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}.")
    cfg = PRESETS[name]()
    parts = {}
    for part, overrides in (("vit", vit), ("qformer", qformer), ("lm", lm)):
        if overrides:
            sub = getattr(cfg, part)
            fields = {f.name for f in dataclasses.fields(sub)}
            bad = sorted(set(overrides) - fields)
            if bad:
                raise ValueError(f"get_preset: {part} has no field(s) {bad}; valid: {sorted(fields)}.")
            parts[part] = dataclasses.replace(sub, **overrides)
    if "vit" in parts and "qformer" not in parts:
        parts["qformer"] = dataclasses.replace(cfg.qformer, encoder_width=parts["vit"].width)
    return dataclasses.replace(cfg, **parts)


def _abstract_params(config: VLMConfig):
    from emac_jax.nn.vlm import VLM

    size = config.vit.image_size
    model = VLM(config)
    image = jax.ShapeDtypeStruct((1, size, size, 3), jnp.float32)
    tokens = jax.ShapeDtypeStruct((1, 4), jnp.int32)
    return jax.eval_shape(lambda i, t: model.init(jax.random.key(0), i, t), image, tokens)["params"]


def param_counts(config: VLMConfig) -> dict[str, int]:
    """Parameters per part (`vit`, `qformer`, `projection`, `lm`, `total`), from `jax.eval_shape` (no allocation)."""
    params = _abstract_params(config)
    counts = {k: sum(math.prod(x.shape) for x in jax.tree.leaves(v)) for k, v in params.items()}
    counts["total"] = sum(counts.values())
    return counts


def _lm_matmul_params(cfg: DecoderConfig) -> int:
    hd = cfg.resolved_head_dim
    attn = cfg.dim * hd * (2 * cfg.num_heads + 2 * cfg.num_kv_heads)
    mlp = 3 * cfg.dim * cfg.mlp_dim
    return cfg.num_layers * (attn + mlp) + cfg.dim * cfg.vocab_size  # + lm_head (embedding lookups are free)


def lm_flops_per_token(cfg: DecoderConfig, context: int) -> float:
    """Forward FLOPs per token of the LM at a given attention context: `2 N_matmul + 4 L ctx H Dh`.

    Training with all weights: 3x this. Training only inputs (projection-only: no weight gradients in the LM):
    about 2x (forward + input gradients).
    """
    return 2.0 * _lm_matmul_params(cfg) + 4.0 * cfg.num_layers * context * cfg.num_heads * cfg.resolved_head_dim


def vision_flops_per_image(config: VLMConfig) -> float:
    """Forward FLOPs of ViT + Q-Former + projection for one image (dense matmuls and attention)."""
    v, q = config.vit, config.qformer
    n = v.num_patches + 1
    patch = 2.0 * v.num_patches * (v.patch_size**2 * 3) * v.width
    vit = v.depth * (2.0 * n * (4 * v.width**2 + 2 * v.width * v.mlp_dim) + 4.0 * n * n * v.width)
    nq = q.num_queries
    self_attn = 2.0 * nq * 4 * q.width**2 + 4.0 * nq * nq * q.width
    cross_layers = len(range(0, q.depth, q.cross_attention_freq))
    cross = 2.0 * (2 * nq * q.width**2 + 2 * n * q.encoder_width * q.width) + 4.0 * nq * n * q.width
    mlp = 2.0 * nq * 2 * q.width * q.mlp_dim
    qformer = q.depth * (self_attn + mlp) + cross_layers * cross
    projection = 2.0 * nq * q.width * config.lm.dim
    return patch + vit + qformer + projection


def report(name: str) -> dict[str, float]:
    cfg = get_preset(name)
    counts = param_counts(cfg)
    ctx = cfg.qformer.num_queries + min(1024, cfg.lm.max_len - cfg.qformer.num_queries)
    return {
        **{f"params/{k}": v for k, v in counts.items()},
        "lm_fwd_flops_per_token": lm_flops_per_token(cfg.lm, ctx),
        "vision_fwd_flops_per_image": vision_flops_per_image(cfg),
        "context": ctx,
    }


def _fmt(x: float) -> str:
    for unit, scale in (("T", 1e12), ("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(x) >= scale:
            return f"{x / scale:.2f}{unit}"
    return f"{x:.0f}"


def main() -> None:
    rows = {name: report(name) for name in PRESETS}
    keys = list(next(iter(rows.values())))
    print(f"| {'':28s} | " + " | ".join(f"{n:>10s}" for n in rows) + " |")
    print("|" + "-" * 30 + "|" + "|".join("-" * 12 for _ in rows) + "|")
    for k in keys:
        print(f"| {k:28s} | " + " | ".join(f"{_fmt(rows[n][k]):>10s}" for n in rows) + " |")

