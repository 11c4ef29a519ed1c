"""Hugging Face InstructBLIP / BLIP-2 checkpoints <-> `ViT`, `QFormer` and the VLM's `projection` (and `DecoderLM`).

Mapping (HF name -> ours):
* `vision_model.embeddings.{class_embedding, position_embedding, patch_embedding}` -> `vit/{cls_token, pos_embed,
  patch_embed}` (the Conv2d weight `[D, 3, p, p]` becomes the HWIO kernel `[p, p, 3, D]`).
* `vision_model.encoder.layers.{i}`: `layer_norm1/2` -> `blocks/norm1/2`, the fused `self_attn.qkv` Linear is split
  into `attn/{query,key,value}` (biases: `qkv.bias` when stored fused, else `q_bias`, 0, `v_bias`),
  `self_attn.projection` -> `attn/out`, `mlp.fc1/fc2` -> `mlp/fc1/fc2`; all stacked on the scanned layer axis.
* `vision_model.post_layernorm` -> `vit/post_layernorm`.
* `query_tokens` -> `qformer/query_tokens`; `qformer.embeddings.layernorm` (InstructBLIP) or `qformer.layernorm`
  (BLIP-2) -> `qformer/embed_norm`.
* `qformer.encoder.layer.{i}`: `attention.attention.{query,key,value}` + `attention.output.{dense,LayerNorm}` ->
  `layer_i/{self_attn/{query,key,value,out}, self_attn_norm}`; `crossattention.*` likewise -> `cross_attn`,
  `cross_attn_norm`; the query branch `intermediate_query.dense`, `output_query.{dense,LayerNorm}` -> `mlp/fc1`,
  `mlp/fc2`, `mlp_norm`. The text branch (`embeddings.word_embeddings`, `intermediate`, `output`) is not used:
  EMAC+ feeds the Q-Former no instruction.
* `language_projection` -> `projection`; `language_model.*` (a LlamaForCausalLM) -> `lm` (see `emac_jax.hub.llama`).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from emac_jax.hub._convert import check_shape, dtype_name, finish, get_path, np_dtype, stored_dtype
from emac_jax.hub._io import CheckpointError, SafetensorsDir, write_safetensors_dir
from emac_jax.hub.llama import llama_config_from_hf, llama_config_to_hf, llama_params_from_hf, llama_params_to_hf
from emac_jax.nn.config import DecoderConfig, QFormerConfig, ViTConfig, VLMConfig

__all__ = ["load_instructblip", "load_vlm", "save_instructblip", "blip_configs_from_hf", "blip_params_from_hf",
           "BLIP_ARCHITECTURES"]

BLIP_ARCHITECTURES = {
    "InstructBlipForConditionalGeneration": "instructblip",
    "Blip2ForConditionalGeneration": "blip-2",
    "Blip2Model": "blip-2",
}
_VISION_DEFAULTS = dict(hidden_size=1408, intermediate_size=6144, num_hidden_layers=39, num_attention_heads=16,
                        image_size=224, patch_size=14, hidden_act="gelu", layer_norm_eps=1e-6, qkv_bias=True)
_QFORMER_DEFAULTS = dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                         hidden_act="gelu", layer_norm_eps=1e-12, cross_attention_frequency=2,
                         encoder_hidden_size=1408, position_embedding_type="absolute")


def _flavor(hf: dict, where: str) -> str:
    archs = hf.get("architectures") or []
    for a in archs:
        if a in BLIP_ARCHITECTURES:
            return BLIP_ARCHITECTURES[a]
    if not archs and hf.get("model_type") in ("instructblip", "blip-2"):
        return hf["model_type"]
    raise CheckpointError(f"{where}: architectures={archs} (model_type {hf.get('model_type')!r}) is not supported by "
                          f"load_instructblip; supported: {', '.join(BLIP_ARCHITECTURES)}. For a Llama/Vicuna LM "
                          "use emac_jax.hub.load_llama.")


def _sub(hf: dict, key: str, defaults: dict, where: str) -> dict:
    sub = hf.get(key)
    if not isinstance(sub, dict):
        raise CheckpointError(f"{where} has no {key!r} dict; it is needed to build the model.")
    return {**defaults, **{k: v for k, v in sub.items() if v is not None}}


def blip_configs_from_hf(hf: dict[str, Any], *, where: str = "config.json", dtype: str | None = None,
                         param_dtype: str | None = None) -> tuple[ViTConfig, QFormerConfig, int]:
    """`(ViTConfig, QFormerConfig, projection output width)` from an InstructBLIP / BLIP-2 config dict."""
    _flavor(hf, where)
    v = _sub(hf, "vision_config", _VISION_DEFAULTS, where)
    q = _sub(hf, "qformer_config", _QFORMER_DEFAULTS, where)
    for part, sub in (("vision_config", v), ("qformer_config", q)):
        if sub["hidden_act"] != "gelu":
            raise CheckpointError(f"{where}: {part}.hidden_act={sub['hidden_act']!r}; ViT and Q-Former MLPs use exact "
                                  "'gelu'.")
    if q["position_embedding_type"] != "absolute":
        raise CheckpointError(f"{where}: qformer_config.position_embedding_type={q['position_embedding_type']!r}; "
                              "only 'absolute' is supported.")
    param_dtype = param_dtype or stored_dtype(hf)
    dtype = dtype or param_dtype
    try:
        vit = ViTConfig(image_size=int(v["image_size"]), patch_size=int(v["patch_size"]), width=int(v["hidden_size"]),
                        depth=int(v["num_hidden_layers"]), num_heads=int(v["num_attention_heads"]),
                        mlp_dim=int(v["intermediate_size"]), layer_norm_eps=float(v["layer_norm_eps"]),
                        dtype=dtype, param_dtype=param_dtype)
        qformer = QFormerConfig(num_queries=int(hf.get("num_query_tokens") or 32), width=int(q["hidden_size"]),
                                depth=int(q["num_hidden_layers"]), num_heads=int(q["num_attention_heads"]),
                                mlp_dim=int(q["intermediate_size"]),
                                cross_attention_freq=int(q["cross_attention_frequency"]),
                                encoder_width=int(q["encoder_hidden_size"]), layer_norm_eps=float(q["layer_norm_eps"]),
                                dtype=dtype, param_dtype=param_dtype)
    except ValueError as e:
        raise CheckpointError(f"{where}: {e}") from e
    if qformer.encoder_width != vit.width:
        raise CheckpointError(f"{where}: qformer_config.encoder_hidden_size={qformer.encoder_width} != "
                              f"vision_config.hidden_size={vit.width}.")
    text = hf.get("text_config") or {}
    lm_dim = int(text.get("hidden_size") or text.get("d_model") or 0)
    return vit, qformer, lm_dim


def _linear(ckpt, name, out_dim, in_dim, what, bias=True):
    w = ckpt.get(f"{name}.weight", (out_dim, in_dim), what).T
    b = ckpt.get(f"{name}.bias", (out_dim,), what) if bias else None
    return w, b


def _dense(ckpt, name, out_dim, in_dim, what):
    w, b = _linear(ckpt, name, out_dim, in_dim, what)
    return {"kernel": w, "bias": b}


def _ln(ckpt, name, dim, what):
    return {"scale": ckpt.get(f"{name}.weight", (dim,), what), "bias": ckpt.get(f"{name}.bias", (dim,), what)}


def _stack(trees: list[dict]) -> dict:
    import jax

    return jax.tree.map(lambda *xs: np.stack(xs), *trees)


def _vit_from_hf(ckpt: SafetensorsDir, cfg: ViTConfig, p: str = "vision_model.") -> dict:
    d, m, patch = cfg.width, cfg.mlp_dim, cfg.patch_size
    what = "the ViT embeddings"
    out = {
        "cls_token": ckpt.get(f"{p}embeddings.class_embedding", (1, 1, d), what),
        "pos_embed": ckpt.get(f"{p}embeddings.position_embedding", (1, cfg.num_patches + 1, d), what),
        "patch_embed": {
            "kernel": ckpt.get(f"{p}embeddings.patch_embedding.weight", (d, 3, patch, patch),
                               what).transpose(2, 3, 1, 0),
            "bias": ckpt.get(f"{p}embeddings.patch_embedding.bias", (d,), what),
        },
        "post_layernorm": _ln(ckpt, f"{p}post_layernorm", d, "the ViT's post_layernorm"),
    }
    blocks = []
    for i in range(cfg.depth):
        base, what = f"{p}encoder.layers.{i}.", f"ViT layer {i} of {cfg.depth}"
        qkv = ckpt.get(f"{base}self_attn.qkv.weight", (3 * d, d), what)
        if f"{base}self_attn.qkv.bias" in ckpt:  # transformers >= 5 stores the fused bias
            qb, kb, vb = np.split(ckpt.get(f"{base}self_attn.qkv.bias", (3 * d,), what), 3)
        elif f"{base}self_attn.q_bias" in ckpt:  # the published checkpoints: q and v biases, no k bias
            qb = ckpt.get(f"{base}self_attn.q_bias", (d,), what)
            vb = ckpt.get(f"{base}self_attn.v_bias", (d,), what)
            kb = np.zeros_like(qb)
        else:  # qkv_bias=false
            qb = kb = vb = np.zeros((d,), qkv.dtype)
        qw, kw, vw = np.split(qkv, 3)
        blocks.append({
            "norm1": _ln(ckpt, f"{base}layer_norm1", d, what),
            "norm2": _ln(ckpt, f"{base}layer_norm2", d, what),
            "attn": {"query": {"kernel": qw.T, "bias": qb}, "key": {"kernel": kw.T, "bias": kb},
                     "value": {"kernel": vw.T, "bias": vb},
                     "out": _dense(ckpt, f"{base}self_attn.projection", d, d, what)},
            "mlp": {"fc1": _dense(ckpt, f"{base}mlp.fc1", m, d, what),
                    "fc2": _dense(ckpt, f"{base}mlp.fc2", d, m, what)},
        })
    extra = f"{p}encoder.layers.{cfg.depth}.layer_norm1.weight"
    if extra in ckpt:
        raise CheckpointError(f"the checkpoint has tensor {extra!r} but vision_config.num_hidden_layers={cfg.depth}.")
    out["blocks"] = _stack(blocks)
    return out


def _attn_from_hf(ckpt, base, d, ctx_dim, what):
    a = {n: _dense(ckpt, f"{base}.attention.{n}", d, d if n == "query" else ctx_dim, what)
         for n in ("query", "key", "value")}
    a["out"] = _dense(ckpt, f"{base}.output.dense", d, d, what)
    return a, _ln(ckpt, f"{base}.output.LayerNorm", d, what)


def _embed_norm_key(ckpt: SafetensorsDir, flavor: str) -> str:
    for key in ("qformer.embeddings.layernorm", "qformer.layernorm"):
        if f"{key}.weight" in ckpt:
            return key
    return "qformer.embeddings.layernorm" if flavor == "instructblip" else "qformer.layernorm"


def _qformer_from_hf(ckpt: SafetensorsDir, cfg: QFormerConfig, flavor: str) -> dict:
    d, m = cfg.width, cfg.mlp_dim
    out = {
        "query_tokens": ckpt.get("query_tokens", (1, cfg.num_queries, d), "the Q-Former's learned queries"),
        "embed_norm": _ln(ckpt, _embed_norm_key(ckpt, flavor), d, "the Q-Former's embedding LayerNorm"),
    }
    for i in range(cfg.depth):
        base, what = f"qformer.encoder.layer.{i}", f"Q-Former layer {i} of {cfg.depth}"
        layer = {}
        layer["self_attn"], layer["self_attn_norm"] = _attn_from_hf(ckpt, f"{base}.attention", d, d, what)
        if i % cfg.cross_attention_freq == 0:
            layer["cross_attn"], layer["cross_attn_norm"] = _attn_from_hf(ckpt, f"{base}.crossattention", d,
                                                                          cfg.encoder_width, what)
        elif f"{base}.crossattention.attention.query.weight" in ckpt:
            raise CheckpointError(f"tensor '{base}.crossattention.attention.query.weight' exists but "
                                  f"cross_attention_frequency={cfg.cross_attention_freq} puts no cross-attention in "
                                  f"layer {i}; the weights and config.json disagree.")
        layer["mlp"] = {"fc1": _dense(ckpt, f"{base}.intermediate_query.dense", m, d, what),
                        "fc2": _dense(ckpt, f"{base}.output_query.dense", d, m, what)}
        layer["mlp_norm"] = _ln(ckpt, f"{base}.output_query.LayerNorm", d, what)
        out[f"layer_{i}"] = layer
    return out


def blip_params_from_hf(ckpt: SafetensorsDir, vit: ViTConfig, qformer: QFormerConfig, lm_dim: int) -> dict:
    """`{"vit", "qformer", "projection"}` params (numpy, stored dtype)."""
    flavor = _flavor(ckpt.config, str(ckpt.path / "config.json"))
    out = {"vit": _vit_from_hf(ckpt, vit), "qformer": _qformer_from_hf(ckpt, qformer, flavor)}
    if not lm_dim:
        lm_dim = ckpt.shape("language_projection.weight")[0]
    out["projection"] = _dense(ckpt, "language_projection", lm_dim, qformer.width, "the language projection")
    return out


# Tensors of HF's model that EMAC+'s query-only Q-Former never uses (the instruction/text branch) and buffers.
_UNUSED = ("qformer.embeddings.word_embeddings.", "qformer.embeddings.position_embeddings.",
           "qformer.embeddings.position_ids", ".intermediate.dense.", ".output.dense.", ".output.LayerNorm.")


def _check_unused(ckpt: SafetensorsDir, strict: bool, lm_loaded: bool) -> None:
    left = [k for k in ckpt.unused()
            if not (k.startswith("qformer.") and any(s in k for s in _UNUSED))
            and not (k.startswith("language_model.") and not lm_loaded)
            and not k.endswith("rotary_emb.inv_freq")]
    if strict and left:
        raise CheckpointError(f"{ckpt.path}: {len(left)} tensor(s) match no parameter, e.g. {left[:3]} (pass "
                              "strict=False to ignore them).")


def load_instructblip(path: str | os.PathLike, *, dtype: str | None = None, param_dtype: str | None = None,
                      device_put: bool = True, strict: bool = True) -> tuple[ViTConfig, QFormerConfig, dict]:
    """Load the vision model, Q-Former and language projection of an InstructBLIP / BLIP-2 safetensors directory.

    Returns `(ViTConfig, QFormerConfig, params)` with `params = {"vit", "qformer", "projection"}` (the VLM's
    names); the language model's tensors are left alone (see `load_vlm` for a Llama/Vicuna one). The ViT takes
    images in pixel space and applies CLIP's normalisation itself (InstructBLIP's image processor uses the same
    mean/std), so feed it resized `[B, S, S, 3]` images, not the processor's `pixel_values`.
    Raises `CheckpointError` naming the key, file or tensor.
    """
    ckpt = SafetensorsDir(path)
    vit, qformer, lm_dim = blip_configs_from_hf(ckpt.config, where=str(ckpt.path / "config.json"), dtype=dtype,
                                                param_dtype=param_dtype)
    params = blip_params_from_hf(ckpt, vit, qformer, lm_dim)
    _check_unused(ckpt, strict, lm_loaded=False)
    return vit, qformer, finish(params, vit.param_dtype, device_put)


def load_vlm(path: str | os.PathLike, *, dtype: str | None = None, param_dtype: str | None = None,
             max_len: int | None = None, device_put: bool = True, strict: bool = True, **lm_overrides
             ) -> tuple[VLMConfig, dict]:
    """A whole InstructBLIP(-Vicuna) / BLIP-2 checkpoint whose language model is a Llama: `(VLMConfig, params)` for
    `emac_jax.nn.VLM` (`{"vit", "qformer", "projection", "lm"}`; the projection is kept in float32, as `VLM` does)."""
    ckpt = SafetensorsDir(path)
    where = str(ckpt.path / "config.json")
    vit, qformer, lm_dim = blip_configs_from_hf(ckpt.config, where=where, dtype=dtype, param_dtype=param_dtype)
    text = ckpt.config.get("text_config") or {}
    if text.get("model_type", "llama") != "llama":
        raise CheckpointError(f"{where}: text_config.model_type={text.get('model_type')!r}; load_vlm needs a Llama "
                              "language model (DecoderLM). Use load_instructblip for the vision side only.")
    lm = llama_config_from_hf({"torch_dtype": vit.param_dtype, **text}, where=f"{where} (text_config)",
                              max_len=max_len, dtype=dtype or vit.dtype, param_dtype=vit.param_dtype,
                              check_architecture=False, **lm_overrides)
    params = blip_params_from_hf(ckpt, vit, qformer, lm.dim)
    params["lm"] = llama_params_from_hf(ckpt, lm, prefix="language_model.")
    _check_unused(ckpt, strict, lm_loaded=True)
    try:
        cfg = VLMConfig(vit=vit, qformer=qformer, lm=lm)
    except ValueError as e:
        raise CheckpointError(f"{where}: {e}") from e
    projection = finish(params.pop("projection"), "float32", device_put)
    out = finish(params, vit.param_dtype, device_put)
    out["projection"] = projection
    return cfg, out


# -- export -----------------------------------------------------------------------------------------------------------
def _vit_to_hf(cfg: ViTConfig, p: dict, qkv_bias: str, conv) -> dict[str, np.ndarray]:
    what = "save_instructblip (vit)"
    d, patch, m, n = cfg.width, cfg.patch_size, cfg.mlp_dim, cfg.depth
    g = lambda *path: get_path(p, path, what)  # noqa: E731

    def chk(path, shape):
        return check_shape(g(*path), shape, ("vit",) + path, what)

    out = {
        "vision_model.embeddings.class_embedding": chk(("cls_token",), (1, 1, d)),
        "vision_model.embeddings.position_embedding": chk(("pos_embed",), (1, cfg.num_patches + 1, d)),
        "vision_model.embeddings.patch_embedding.weight": chk(("patch_embed", "kernel"),
                                                              (patch, patch, 3, d)).transpose(3, 2, 0, 1),
        "vision_model.embeddings.patch_embedding.bias": chk(("patch_embed", "bias"), (d,)),
        "vision_model.post_layernorm.weight": chk(("post_layernorm", "scale"), (d,)),
        "vision_model.post_layernorm.bias": chk(("post_layernorm", "bias"), (d,)),
    }
    blk = lambda *path: g("blocks", *path)  # noqa: E731
    shapes = {("attn", k, "kernel"): (n, d, d) for k in ("query", "key", "value", "out")}
    shapes.update({("mlp", "fc1", "kernel"): (n, d, m), ("mlp", "fc2", "kernel"): (n, m, d)})
    for path, shape in shapes.items():
        check_shape(blk(*path), shape, ("vit", "blocks") + path, what)
    for i in range(n):
        base = f"vision_model.encoder.layers.{i}."
        for ours, hf in (("norm1", "layer_norm1"), ("norm2", "layer_norm2")):
            out[f"{base}{hf}.weight"] = blk(ours, "scale")[i]
            out[f"{base}{hf}.bias"] = blk(ours, "bias")[i]
        out[f"{base}self_attn.qkv.weight"] = np.concatenate(
            [blk("attn", k, "kernel")[i].T for k in ("query", "key", "value")])
        qb, kb, vb = (blk("attn", k, "bias")[i] for k in ("query", "key", "value"))
        if qkv_bias == "split":
            if np.any(np.asarray(kb, np.float32) != 0):
                raise CheckpointError(f"{what}: vit/blocks/attn/key/bias of layer {i} is not zero, which the "
                                      "q_bias/v_bias layout cannot hold; pass qkv_bias='fused'.")
            out[f"{base}self_attn.q_bias"], out[f"{base}self_attn.v_bias"] = qb, vb
        else:
            out[f"{base}self_attn.qkv.bias"] = np.concatenate([qb, kb, vb])
        out[f"{base}self_attn.projection.weight"] = blk("attn", "out", "kernel")[i].T
        out[f"{base}self_attn.projection.bias"] = blk("attn", "out", "bias")[i]
        for fc in ("fc1", "fc2"):
            out[f"{base}mlp.{fc}.weight"] = blk("mlp", fc, "kernel")[i].T
            out[f"{base}mlp.{fc}.bias"] = blk("mlp", fc, "bias")[i]
    return {k: conv(v) for k, v in out.items()}


def _qformer_to_hf(cfg: QFormerConfig, p: dict, flavor: str, conv) -> dict[str, np.ndarray]:
    what = "save_instructblip (qformer)"
    g = lambda *path: get_path(p, path, what)  # noqa: E731
    d = cfg.width
    out = {"query_tokens": check_shape(g("query_tokens"), (1, cfg.num_queries, d), ("qformer", "query_tokens"), what)}
    norm = "qformer.embeddings.layernorm" if flavor == "instructblip" else "qformer.layernorm"
    out[f"{norm}.weight"], out[f"{norm}.bias"] = g("embed_norm", "scale"), g("embed_norm", "bias")

    def dense(name, path, shape):
        out[f"{name}.weight"] = check_shape(g(*path, "kernel"), shape, ("qformer",) + path + ("kernel",), what).T
        out[f"{name}.bias"] = g(*path, "bias")

    def ln(name, path):
        out[f"{name}.weight"], out[f"{name}.bias"] = g(*path, "scale"), g(*path, "bias")

    for i in range(cfg.depth):
        base, lay = f"qformer.encoder.layer.{i}", f"layer_{i}"
        parts = [("attention", "self_attn", d)]
        if i % cfg.cross_attention_freq == 0:
            parts.append(("crossattention", "cross_attn", cfg.encoder_width))
        for hf, ours, ctx in parts:
            for n in ("query", "key", "value"):
                dense(f"{base}.{hf}.attention.{n}", (lay, ours, n), (d if n == "query" else ctx, d))
            dense(f"{base}.{hf}.output.dense", (lay, ours, "out"), (d, d))
            ln(f"{base}.{hf}.output.LayerNorm", (lay, f"{ours}_norm"))
        dense(f"{base}.intermediate_query.dense", (lay, "mlp", "fc1"), (d, cfg.mlp_dim))
        dense(f"{base}.output_query.dense", (lay, "mlp", "fc2"), (cfg.mlp_dim, d))
        ln(f"{base}.output_query.LayerNorm", (lay, "mlp_norm"))
    return {k: conv(v) for k, v in out.items()}


def save_instructblip(path: str | os.PathLike, vit: ViTConfig, qformer: QFormerConfig, params: dict, *,
                      lm: DecoderConfig | None = None, flavor: str = "instructblip", qkv_bias: str = "fused",
                      dtype: str | None = None, max_shard_size: int | str = "5GB",
                      text_config: dict | None = None, **config_extra) -> None:
    """Write `{"vit", "qformer", "projection"[, "lm"]}` params as an InstructBLIP (or, `flavor="blip-2"`, BLIP-2)
    safetensors directory that transformers and `load_instructblip` / `load_vlm` read.

    `qkv_bias`: "fused" writes transformers 5's `qkv.bias` (what transformers 5 reads); "split" writes the
    `q_bias`/`v_bias` pair of the original checkpoints and transformers 4 (the key bias must then be zero).
    With `lm` (and `params["lm"]`), the Llama language model is written too; without it, config.json gets
    `text_config` (default: a Llama config as wide as the projection) and HF would initialise that language model
    randomly. The Q-Former's unused text branch is not written.
    `config_extra`: more top-level config.json keys, e.g. `image_token_index` (transformers 5 places the visual
    tokens at that placeholder id in `input_ids`).
    """
    if flavor not in ("instructblip", "blip-2"):
        raise CheckpointError(f"save_instructblip: flavor={flavor!r}; valid: 'instructblip', 'blip-2'.")
    if qkv_bias not in ("split", "fused"):
        raise CheckpointError(f"save_instructblip: qkv_bias={qkv_bias!r}; valid: 'split', 'fused'.")
    for part in ("vit", "qformer", "projection") + (("lm",) if lm is not None else ()):
        if part not in params:
            raise CheckpointError(f"save_instructblip: params has no {part!r} (keys: {sorted(params)}).")
    conv = (lambda x: np.asarray(x)) if dtype is None else (lambda x: np.asarray(x).astype(np_dtype(dtype)))
    tensors = _vit_to_hf(vit, params["vit"], qkv_bias, conv)
    tensors.update(_qformer_to_hf(qformer, params["qformer"], flavor, conv))
    kernel = get_path(params, ("projection", "kernel"), "save_instructblip")
    lm_dim = lm.dim if lm is not None else kernel.shape[1]
    check_shape(kernel, (qformer.width, lm_dim), ("projection", "kernel"), "save_instructblip")
    tensors["language_projection.weight"] = conv(kernel.T)
    tensors["language_projection.bias"] = conv(get_path(params, ("projection", "bias"), "save_instructblip"))
    stored = dtype or dtype_name(tensors["query_tokens"])
    if lm is not None:
        tensors.update(llama_params_to_hf(lm, params["lm"], prefix="language_model.", dtype=dtype or stored))
        text_config = llama_config_to_hf(lm, dtype=stored)
    elif text_config is None:
        text_config = llama_config_to_hf(DecoderConfig(vocab_size=32000, dim=lm_dim, num_layers=1,
                                                       num_heads=1, num_kv_heads=1, mlp_dim=4 * lm_dim),
                                         dtype=stored)
    text_config = {k: v for k, v in text_config.items() if k != "architectures"}
    arch = "InstructBlipForConditionalGeneration" if flavor == "instructblip" else "Blip2ForConditionalGeneration"
    sub = "instructblip" if flavor == "instructblip" else "blip_2"
    config = {
        "architectures": [arch],
        "model_type": flavor,
        "num_query_tokens": qformer.num_queries,
        "use_decoder_only_language_model": True,
        "torch_dtype": stored,
        "vision_config": {
            "model_type": f"{sub}_vision_model", "hidden_size": vit.width, "intermediate_size": vit.mlp_dim,
            "num_hidden_layers": vit.depth, "num_attention_heads": vit.num_heads, "image_size": vit.image_size,
            "patch_size": vit.patch_size, "hidden_act": "gelu", "layer_norm_eps": vit.layer_norm_eps,
            "qkv_bias": True,
        },
        "qformer_config": {
            "model_type": f"{sub}_qformer", "hidden_size": qformer.width, "intermediate_size": qformer.mlp_dim,
            "num_hidden_layers": qformer.depth, "num_attention_heads": qformer.num_heads, "hidden_act": "gelu",
            "layer_norm_eps": qformer.layer_norm_eps, "cross_attention_frequency": qformer.cross_attention_freq,
            "encoder_hidden_size": qformer.encoder_width, "position_embedding_type": "absolute",
        },
        "text_config": text_config,
        **config_extra,
    }
    write_safetensors_dir(path, {k: np.ascontiguousarray(v) for k, v in tensors.items()}, config,
                          max_shard_size=max_shard_size)
