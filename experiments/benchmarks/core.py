"""Benchmark of the functional core: the VLM's projection-only DPO train step (Eq. 2).

Prints, per preset: compile time, step time, preference pairs/s and sequences/s (2 per pair), and (on a GPU)
model FLOPs utilisation against the measured H100 bf16 dense ceiling (814 TFLOP/s).

    python experiments/benchmarks/core.py                 # tiny and small on this machine (CPU)
    python experiments/benchmarks/core.py --paper         # the paper preset (ViT-L/14, Q-Former, 7B LM) on a GPU

FLOPs are counted by formula (`emac_jax.nn.presets`), not by XLA's cost analysis (which counts the body of the
scan over layers once): per step, one ViT + Q-Former + projection forward per image, and on the 2B chosen and
rejected sequences of S = 32 visual + T text tokens three LM forward-equivalents: the policy's forward, its
backward (input gradients only: the LM's weights are frozen, so no weight gradients), and the reference's forward.
Rematerialisation's recomputation is not counted (model FLOPs, as in PaLM's MFU).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from emac_jax import optim
from emac_jax.nn import get_preset, init_vlm, lm_flops_per_token, vision_flops_per_image
from emac_jax.train.dpo import PreferenceBatch, make_dpo_step

H100_BF16_PEAK = 814e12  # measured dense bf16 ceiling of one H100 (the device tool's HOPPER.md)


def make_batch(key, config, batch: int, text_len: int) -> PreferenceBatch:
    size = config.vit.image_size
    k1, k2, k3 = jax.random.split(key, 3)
    image = jax.random.randint(k1, (batch, size, size, 3), 0, 256).astype(jnp.uint8)
    vocab = config.lm.vocab_size
    chosen = jax.random.randint(k2, (batch, text_len), 1, vocab)
    rejected = chosen.at[:, text_len // 2:].set(jax.random.randint(k3, (batch, text_len - text_len // 2), 1, vocab))
    att = jnp.ones((batch, text_len), bool)
    resp = jnp.broadcast_to(jnp.arange(text_len) >= text_len // 2, (batch, text_len))
    return PreferenceBatch(image, chosen, att, resp, rejected, att, resp)


def step_flops(config, batch: int, text_len: int) -> float:
    seq = config.qformer.num_queries + text_len
    lm = 3.0 * (2 * batch) * seq * lm_flops_per_token(config.lm, context=seq)
    return batch * vision_flops_per_image(config) + lm


def bench(preset: str, batch: int, text_len: int, steps: int, overrides: dict | None = None,
          microbatches: int = 1) -> dict:
    config = get_preset(preset, **(overrides or {}))
    model, params = init_vlm(config, jax.random.key(0))
    init, step = make_dpo_step(model, optimizer=optim.adamw(5e-6, total_steps=max(steps, 10), warmup_steps=1),
                               microbatches=microbatches)
    state = init(params)
    del params
    batch_data = make_batch(jax.random.key(1), config, batch, text_len)
    t0 = time.perf_counter()
    compiled = jax.jit(step, donate_argnums=0).lower(state, batch_data).compile()
    compile_s = time.perf_counter() - t0
    state, metrics = compiled(state, batch_data)  # warm-up
    jax.block_until_ready(metrics)
    t0 = time.perf_counter()
    for _ in range(steps):
        state, metrics = compiled(state, batch_data)
    jax.block_until_ready((state, metrics))
    dt = (time.perf_counter() - t0) / steps
    flops = step_flops(config, batch, text_len)
    out = {
        "preset": preset,
        "device": jax.devices()[0].device_kind,
        "batch_pairs": batch,
        "microbatches": microbatches,
        "text_len": text_len,
        "compile_s": round(compile_s, 2),
        "step_ms": round(dt * 1e3, 2),
        "pairs_per_s": round(batch / dt, 2),
        "sequences_per_s": round(2 * batch / dt, 2),
        "model_tflops_per_step": round(flops / 1e12, 4),
        "achieved_tflops": round(flops / dt / 1e12, 3),
        "loss": float(metrics["loss"]),
    }
    try:
        stats = jax.devices()[0].memory_stats() or {}
        if "peak_bytes_in_use" in stats:
            out["peak_mem_gib"] = round(stats["peak_bytes_in_use"] / 2**30, 2)
    except Exception:  # noqa: BLE001 - not every backend reports memory
        pass
    if jax.default_backend() == "gpu":
        out["mfu_vs_814T"] = round(flops / dt / H100_BF16_PEAK, 4)
    return out


def print_table(rows: list[dict], keys: list[str]) -> None:
    """A markdown table of `keys` over `rows` (blank where a row lacks a key)."""
    print("| " + " | ".join(keys) + " |")
    print("|" + "|".join("---" for _ in keys) + "|")
    for r in rows:
        print("| " + " | ".join(str(r.get(k, "")) for k in keys) + " |")


def attention_parity() -> dict:
    """cuDNN fused attention vs the XLA path: the same LM logits on right-padded rows (bf16, small LM)."""
    from emac_jax.nn import DecoderLM

    base = dataclasses.replace(get_preset("small").lm, dtype="bfloat16", head_dim=64, num_heads=4, num_kv_heads=2)
    tokens = jax.random.randint(jax.random.key(0), (4, 128), 1, base.vocab_size)
    mask = jnp.arange(128)[None] < jnp.array([[128], [100], [64], [7]])
    params = DecoderLM(base).init(jax.random.key(1), tokens)["params"]
    out = {}
    for impl in ("xla", "cudnn"):
        model = DecoderLM(dataclasses.replace(base, attention_impl=impl))
        out[impl] = np.asarray(jax.jit(lambda p, t, m: model.apply({"params": p}, t, m)[0])(params, tokens, mask))
    valid = np.asarray(mask)[..., None]
    diff = np.abs(np.where(valid, out["xla"] - out["cudnn"], 0)).max()
    scale = np.abs(np.where(valid, out["xla"], 0)).max()
    return {"check": "cudnn_vs_xla_logits", "max_abs_diff": float(diff), "max_abs_logit": float(scale)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paper", action="store_true", help="benchmark the paper preset (needs a GPU)")
    ap.add_argument("--batch", type=int, default=None, help="preference pairs per step")
    ap.add_argument("--text-len", type=int, default=None, help="text tokens per sequence (prompt + response)")
    ap.add_argument("--steps", type=int, default=None, help="timed steps")
    ap.add_argument("--attention", default=None, choices=["xla", "cudnn"], help="LM attention implementation")
    ap.add_argument("--remat", default=None, choices=["none", "full", "dots", "dots_no_batch"])
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args()

    if args.paper:
        if jax.default_backend() != "gpu":
            raise SystemExit("--paper needs a GPU (jax.default_backend() is %r)." % jax.default_backend())
        if args.attention == "cudnn":
            print(json.dumps(attention_parity()))
        lm = {k: v for k, v in (("attention_impl", args.attention), ("remat", args.remat)) if v}
        runs = [("paper", args.batch or 8, args.text_len or 256, args.steps or 5, {"lm": lm} if lm else None)]
    else:
        runs = [("tiny", args.batch or 16, args.text_len or 16, args.steps or 50, None),
                ("small", args.batch or 8, args.text_len or 64, args.steps or 10, None)]
    rows = [bench(*r) for r in runs]
    for r in rows:
        print(json.dumps(r))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    keys = ["preset", "device", "batch_pairs", "text_len", "compile_s", "step_ms", "sequences_per_s",
            "achieved_tflops"] + (["mfu_vs_814T", "peak_mem_gib"] if args.paper else [])
    print_table(rows, keys)


if __name__ == "__main__":
    main()
