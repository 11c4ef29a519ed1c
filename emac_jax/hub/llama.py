"""Hugging Face `LlamaForCausalLM` checkpoints (Llama 2/3, Vicuna, TinyLlama) <-> `DecoderLM` parameters.

HF stores one tensor per layer (`model.layers.{i}.self_attn.q_proj.weight`, a torch Linear weight `[out, in]`);
`DecoderLM` scans its layers, so each of its kernels is the layers' transposed weights stacked on axis 0.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from emac_jax.hub._convert import check_shape, dtype_name, finish, get_path, need, np_dtype, set_path, stored_dtype
from emac_jax.hub._io import CheckpointError, SafetensorsDir, write_safetensors_dir
from emac_jax.nn.config import DecoderConfig

__all__ = ["load_llama", "save_llama", "llama_config_from_hf", "llama_config_to_hf", "llama_params_from_hf",
           "llama_params_to_hf", "LLAMA_ARCHITECTURES"]

LLAMA_ARCHITECTURES = ("LlamaForCausalLM",)

# (HF name under `model.layers.{i}.`, our path under `layers/`, is a Linear weight)
_LAYER = (
    ("input_layernorm.weight", ("input_layernorm", "weight"), False),
    ("self_attn.q_proj.weight", ("self_attn", "q_proj", "kernel"), True),
    ("self_attn.k_proj.weight", ("self_attn", "k_proj", "kernel"), True),
    ("self_attn.v_proj.weight", ("self_attn", "v_proj", "kernel"), True),
    ("self_attn.o_proj.weight", ("self_attn", "o_proj", "kernel"), True),
    ("post_attention_layernorm.weight", ("post_attention_layernorm", "weight"), False),
    ("mlp.gate_proj.weight", ("mlp", "gate_proj", "kernel"), True),
    ("mlp.up_proj.weight", ("mlp", "up_proj", "kernel"), True),
    ("mlp.down_proj.weight", ("mlp", "down_proj", "kernel"), True),
)


def _rope(hf: dict, where: str) -> dict[str, Any]:
    """DecoderConfig's rope fields from `rope_theta` + `rope_scaling` (transformers 4) or `rope_parameters` (5)."""
    scaling = hf.get("rope_scaling") or hf.get("rope_parameters") or {}
    if not isinstance(scaling, dict):
        raise CheckpointError(f"{where}: rope_scaling={scaling!r} is not a dict.")
    theta = hf.get("rope_theta")
    out: dict[str, Any] = {"rope_theta": float(theta if theta is not None else scaling.get("rope_theta", 10000.0))}
    kind = scaling.get("rope_type", scaling.get("type")) or "default"
    if kind == "default":
        return out
    if kind not in ("linear", "llama3"):
        raise CheckpointError(f"{where}: rope_scaling type {kind!r} is not supported; DecoderLM implements "
                              "'default' (Llama 2, Llama 3.0, Vicuna, TinyLlama), 'linear' and 'llama3' (Llama 3.1+).")
    keys = ("factor",) + (("low_freq_factor", "high_freq_factor", "original_max_position_embeddings")
                          if kind == "llama3" else ())
    for key in keys:
        if scaling.get(key) is None:
            raise CheckpointError(f"{where}: rope_scaling of type {kind!r} has no {key!r}.")
    out.update(rope_scaling=kind, rope_factor=float(scaling["factor"]))
    if kind == "llama3":
        out.update(rope_low_freq_factor=float(scaling["low_freq_factor"]),
                   rope_high_freq_factor=float(scaling["high_freq_factor"]),
                   rope_original_max_len=int(scaling["original_max_position_embeddings"]))
    return out


def llama_config_from_hf(hf: dict[str, Any], *, where: str = "config.json", max_len: int | None = None,
                         dtype: str | None = None, param_dtype: str | None = None, check_architecture: bool = True,
                         **overrides) -> DecoderConfig:
    """A `DecoderConfig` from a LlamaConfig dict. Raises `CheckpointError` naming a key it cannot honour."""
    if check_architecture:
        archs = hf.get("architectures") or []
        model_type = hf.get("model_type")
        if not (set(archs) & set(LLAMA_ARCHITECTURES) or (not archs and model_type == "llama")):
            raise CheckpointError(
                f"{where}: architectures={archs} (model_type {model_type!r}) is not supported by load_llama; "
                f"supported: {', '.join(LLAMA_ARCHITECTURES)} (Llama 2/3, Vicuna, TinyLlama). For InstructBLIP or "
                "BLIP-2 use emac_jax.hub.load_instructblip.")
    act = hf.get("hidden_act", "silu")
    if act != "silu":
        raise CheckpointError(f"{where}: hidden_act={act!r}; DecoderLM's MLP is SwiGLU with 'silu'.")
    for key in ("attention_bias", "mlp_bias"):
        if hf.get(key):
            raise CheckpointError(f"{where}: {key}=true; DecoderLM's projections have no biases.")
    dim = int(need(hf, "hidden_size", where))
    heads = int(need(hf, "num_attention_heads", where))
    head_dim = int(hf.get("head_dim") or dim // heads)
    param_dtype = param_dtype or stored_dtype(hf)
    fields = dict(
        vocab_size=int(need(hf, "vocab_size", where)),
        dim=dim,
        num_layers=int(need(hf, "num_hidden_layers", where)),
        num_heads=heads,
        num_kv_heads=int(hf.get("num_key_value_heads") or heads),
        head_dim=0 if head_dim * heads == dim else head_dim,
        mlp_dim=int(need(hf, "intermediate_size", where)),
        max_len=int(max_len or hf.get("max_position_embeddings") or 2048),
        **_rope(hf, where),
        norm_eps=float(hf.get("rms_norm_eps", 1e-6)),
        tie_embeddings=bool(hf.get("tie_word_embeddings", False)),
        dtype=dtype or param_dtype,
        param_dtype=param_dtype,
    )
    fields.update(overrides)
    try:
        return DecoderConfig(**fields)
    except ValueError as e:
        raise CheckpointError(f"{where}: {e}") from e


def llama_config_to_hf(cfg: DecoderConfig, *, dtype: str | None = None, **extra) -> dict[str, Any]:
    """A LlamaForCausalLM config.json dict (readable by transformers 4.x and 5.x) for a `DecoderConfig`."""
    out = {
        "architectures": list(LLAMA_ARCHITECTURES),
        "model_type": "llama",
        "vocab_size": cfg.vocab_size,
        "hidden_size": cfg.dim,
        "intermediate_size": cfg.mlp_dim,
        "num_hidden_layers": cfg.num_layers,
        "num_attention_heads": cfg.num_heads,
        "num_key_value_heads": cfg.num_kv_heads,
        "head_dim": cfg.resolved_head_dim,
        "max_position_embeddings": cfg.max_len,
        "rms_norm_eps": cfg.norm_eps,
        "rope_theta": cfg.rope_theta,
        "rope_scaling": _rope_scaling_to_hf(cfg),
        "tie_word_embeddings": cfg.tie_embeddings,
        "hidden_act": "silu",
        "attention_bias": False,
        "mlp_bias": False,
        "torch_dtype": dtype or cfg.param_dtype,
    }
    out.update(extra)
    return out


def _rope_scaling_to_hf(cfg: DecoderConfig) -> dict | None:
    if cfg.rope_scaling == "none":
        return None
    out = {"rope_type": cfg.rope_scaling, "factor": cfg.rope_factor}
    if cfg.rope_scaling == "llama3":
        out.update(low_freq_factor=cfg.rope_low_freq_factor, high_freq_factor=cfg.rope_high_freq_factor,
                   original_max_position_embeddings=cfg.rope_original_max_len)
    return out


def _shapes(cfg: DecoderConfig) -> dict[str, tuple[int, ...]]:
    hd = cfg.resolved_head_dim
    return {
        "input_layernorm.weight": (cfg.dim,),
        "post_attention_layernorm.weight": (cfg.dim,),
        "self_attn.q_proj.weight": (cfg.num_heads * hd, cfg.dim),
        "self_attn.k_proj.weight": (cfg.num_kv_heads * hd, cfg.dim),
        "self_attn.v_proj.weight": (cfg.num_kv_heads * hd, cfg.dim),
        "self_attn.o_proj.weight": (cfg.dim, cfg.num_heads * hd),
        "mlp.gate_proj.weight": (cfg.mlp_dim, cfg.dim),
        "mlp.up_proj.weight": (cfg.mlp_dim, cfg.dim),
        "mlp.down_proj.weight": (cfg.dim, cfg.mlp_dim),
    }


def llama_params_from_hf(ckpt: SafetensorsDir, cfg: DecoderConfig, prefix: str = "") -> dict:
    """`DecoderLM` params (numpy, stored dtype) from the tensors under `prefix` (e.g. 'language_model.')."""
    shapes = _shapes(cfg)
    out: dict = {}
    emb = ckpt.get(f"{prefix}model.embed_tokens.weight", (cfg.vocab_size, cfg.dim), "the token embedding")
    set_path(out, ("embed_tokens", "embedding"), emb)
    for suffix, path, linear in _LAYER:
        per_layer = []
        for i in range(cfg.num_layers):
            w = ckpt.get(f"{prefix}model.layers.{i}.{suffix}", shapes[suffix], f"layer {i} of {cfg.num_layers}")
            per_layer.append(w.T if linear else w)
        set_path(out, ("layers",) + path, np.stack(per_layer))
    extra = f"{prefix}model.layers.{cfg.num_layers}.{_LAYER[0][0]}"
    if extra in ckpt:
        raise CheckpointError(f"the checkpoint has tensor {extra!r} but config.json says num_hidden_layers="
                              f"{cfg.num_layers}; the weights and config.json disagree.")
    set_path(out, ("norm", "weight"), ckpt.get(f"{prefix}model.norm.weight", (cfg.dim,), "the final norm"))
    head = f"{prefix}lm_head.weight"
    if not cfg.tie_embeddings:
        w = ckpt.get(head, (cfg.vocab_size, cfg.dim),
                     "the output head (config.json has tie_word_embeddings=false; if the model ties them, set it true)")
        set_path(out, ("lm_head", "kernel"), w.T)
    elif head in ckpt:
        ckpt.used.add(head)  # a tied checkpoint may still store its copy of the embedding
    return out


def llama_params_to_hf(cfg: DecoderConfig, params: dict, prefix: str = "", dtype: str | None = None
                       ) -> dict[str, np.ndarray]:
    """HF tensor dict (torch Linear layout) from `DecoderLM` params. `dtype`: cast to it (default: keep)."""
    what = "save_llama"
    conv = (lambda x: x) if dtype is None else (lambda x: x.astype(np_dtype(dtype)))
    shapes = _shapes(cfg)
    out: dict[str, np.ndarray] = {}
    emb = check_shape(get_path(params, ("embed_tokens", "embedding"), what), (cfg.vocab_size, cfg.dim),
                      ("embed_tokens", "embedding"), what)
    out[f"{prefix}model.embed_tokens.weight"] = conv(emb)
    for suffix, path, linear in _LAYER:
        full = ("layers",) + path
        stacked = get_path(params, full, what)
        hf_shape = shapes[suffix]
        ours = (cfg.num_layers,) + (hf_shape[::-1] if linear else hf_shape)
        check_shape(stacked, ours, full, what)
        for i in range(cfg.num_layers):
            out[f"{prefix}model.layers.{i}.{suffix}"] = conv(stacked[i].T if linear else stacked[i])
    out[f"{prefix}model.norm.weight"] = conv(check_shape(get_path(params, ("norm", "weight"), what), (cfg.dim,),
                                                         ("norm", "weight"), what))
    if not cfg.tie_embeddings:
        head = check_shape(get_path(params, ("lm_head", "kernel"), what), (cfg.dim, cfg.vocab_size),
                           ("lm_head", "kernel"), what)
        out[f"{prefix}lm_head.weight"] = conv(head.T)
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


def load_llama(path: str | os.PathLike, *, dtype: str | None = None, param_dtype: str | None = None,
               max_len: int | None = None, device_put: bool = True, strict: bool = True, **overrides
               ) -> tuple[DecoderConfig, dict]:
    """Load a LlamaForCausalLM safetensors directory: `(DecoderConfig, params)` for `DecoderLM`.

    Args:
      path: the directory with config.json and model.safetensors (or shards + model.safetensors.index.json).
      dtype / param_dtype: compute / storage dtype ("float32", "bfloat16", "float16"); default: the checkpoint's.
      max_len: override `max_position_embeddings` (DecoderConfig.max_len bounds positions and cache sizes).
      device_put: move the params to JAX's default device (else numpy arrays on the host).
      strict: raise when the checkpoint holds tensors that no parameter takes (besides known buffers).
      **overrides: other DecoderConfig fields (e.g. remat="full", attention_impl="cudnn").

    Raises:
      CheckpointError naming the key, file or tensor: unknown architecture, missing shard or tensor, wrong shape.
    """
    ckpt = SafetensorsDir(path)
    cfg = llama_config_from_hf(ckpt.config, where=str(ckpt.path / "config.json"), max_len=max_len, dtype=dtype,
                               param_dtype=param_dtype, **overrides)
    params = llama_params_from_hf(ckpt, cfg)
    _check_unused(ckpt, strict)
    return cfg, finish(params, cfg.param_dtype, device_put)


def _check_unused(ckpt: SafetensorsDir, strict: bool) -> None:
    left = [k for k in ckpt.unused() if not k.endswith("rotary_emb.inv_freq")]
    if strict and left:
        raise CheckpointError(f"{ckpt.path}: {len(left)} tensor(s) match no parameter, e.g. {left[:3]}; the "
                              "checkpoint is not a plain LlamaForCausalLM (pass strict=False to ignore them).")


def save_llama(path: str | os.PathLike, cfg: DecoderConfig, params: dict, *, dtype: str | None = None,
               max_shard_size: int | str = "5GB", **config_extra) -> None:
    """Write `DecoderLM` params as a LlamaForCausalLM safetensors directory that transformers and `load_llama` read.

    `dtype`: cast the weights (default: keep theirs). Shards + index when larger than `max_shard_size`.
    `config_extra`: extra config.json keys (e.g. bos_token_id=1, eos_token_id=2).
    """
    tensors = llama_params_to_hf(cfg, params, dtype=dtype)
    stored = dtype or dtype_name(next(iter(tensors.values())))
    write_safetensors_dir(path, tensors, llama_config_to_hf(cfg, dtype=stored, **config_extra),
                          max_shard_size=max_shard_size)
