"""Paper-scale training steps on one GPU: the VLM's DPO step and the expert's LoRA fine-tune, with MFU.

    python experiments/benchmarks/paper_scale.py                     # one H100/H200: the paper's dimensions
    python experiments/benchmarks/paper_scale.py --remat full,dots   # compare rematerialisation policies
    python experiments/benchmarks/paper_scale.py --attention cudnn   # cuDNN's fused attention in the LM
    python experiments/benchmarks/paper_scale.py --preset tiny       # a CPU smoke run of the same code

Rows:
  dpo   the projection-only DPO step (Eq. 2) of the paper preset (ViT-L/14 at 224 px, Q-Former base, a 7B-dim
        Llama LM, 32 visual tokens, bf16 compute) at the paper's batch of 128 pairs, accumulated over
        `--microbatches` slices (`make_dpo_step(microbatches=...)`), text of `--text-len` tokens;
  lora  the expert's LoRA fine-tune (Eq. 3; rank 8 on q_proj/v_proj, base weights frozen) of the same 7B-dim LM on
        `--lora-batch` rows of `--lora-len` tokens.
Weights are random (nothing can be downloaded; load real ones with `emac_jax.hub` for real runs). FLOPs are model
FLOPs by formula (`emac_jax.nn.presets`), not XLA's cost analysis: DPO as in `core.py` (vision forward once per
image, three LM forward-equivalents on the 2B sequences); LoRA two forward-equivalents per token (forward and input
gradients; the frozen base has no weight gradients). MFU is against the measured H100 dense bf16 ceiling, 814
TFLOP/s. Prints one JSON line per row, then a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from core import H100_BF16_PEAK, bench, print_table  # noqa: E402

from emac_jax import lora, optim  # noqa: E402
from emac_jax.agents.finetune import PlanBatch, make_finetune_step  # noqa: E402
from emac_jax.nn import DecoderLM, get_preset, lm_flops_per_token  # noqa: E402


def _memory() -> dict:
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # noqa: BLE001 - not every backend reports memory
        stats = {}
    return {"peak_mem_gib": round(stats["peak_bytes_in_use"] / 2**30, 2)} if "peak_bytes_in_use" in stats else {}


def bench_lora(preset: str, batch: int, seq: int, steps: int, remat: str, attention: str = "xla") -> dict:
    cfg = dataclasses.replace(get_preset(preset).lm, remat=remat, attention_impl=attention,
                              max_len=max(seq, get_preset(preset).lm.max_len))
    model = DecoderLM(cfg)
    tokens = jax.random.randint(jax.random.key(0), (batch, seq), 1, cfg.vocab_size)
    params = jax.jit(lambda t: model.init(jax.random.key(1), t[:1, :8])["params"])(tokens)
    adapters = lora.lora_init(jax.random.key(2), params, rank=8, targets=r"(q_proj|v_proj)")
    tx = optim.adamw(2e-4, total_steps=max(steps, 10), warmup_steps=1, weight_decay=0.0)
    step = make_finetune_step(model, tx)
    att = jnp.ones((batch, seq), bool)
    plan = jnp.broadcast_to(jnp.arange(seq) >= seq // 2, (batch, seq))
    data = PlanBatch(tokens=tokens, attention=att, plan_mask=plan, weight=jnp.ones((batch,), jnp.float32))
    opt = tx.init(adapters)
    t0 = time.perf_counter()
    compiled = jax.jit(step, donate_argnums=(0, 1)).lower(adapters, opt, data, params).compile()
    compile_s = time.perf_counter() - t0
    adapters, opt, m = compiled(adapters, opt, data, params)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(steps):
        adapters, opt, m = compiled(adapters, opt, data, params)
    jax.block_until_ready((adapters, m))
    dt = (time.perf_counter() - t0) / steps
    flops = 2.0 * batch * seq * lm_flops_per_token(cfg, context=seq)
    out = {"row": "lora", "preset": preset, "device": jax.devices()[0].device_kind, "batch": batch, "seq": seq,
           "remat": remat, "attention": attention, "compile_s": round(compile_s, 2), "step_ms": round(dt * 1e3, 2),
           "tokens_per_s": round(batch * seq / dt, 1), "achieved_tflops": round(flops / dt / 1e12, 3),
           "loss": float(m["lora/loss"]), **_memory()}
    if jax.default_backend() == "gpu":
        out["mfu_vs_814T"] = round(flops / dt / H100_BF16_PEAK, 4)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="paper", choices=["tiny", "small", "paper"])
    ap.add_argument("--batch", type=int, default=128, help="DPO preference pairs per step (the paper's 128)")
    ap.add_argument("--microbatches", type=int, default=16, help="slices the DPO batch is accumulated over")
    ap.add_argument("--text-len", type=int, default=256, help="DPO text tokens per sequence (at most 1,024)")
    ap.add_argument("--lora-batch", type=int, default=8)
    ap.add_argument("--lora-len", type=int, default=1024)
    ap.add_argument("--remat", default="full", help="comma-separated LM remat policies: none, full, dots, ...")
    ap.add_argument("--attention", default="xla", choices=["xla", "cudnn"],
                    help="LM attention: XLA's einsum path or cuDNN's fused (flash) kernel")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--rows", default="dpo,lora")
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    if args.preset == "paper" and jax.default_backend() != "gpu":
        raise SystemExit("paper_scale: the paper preset needs a GPU; pass --preset tiny for a CPU smoke run.")
    rows = []
    for remat in args.remat.split(","):
        if "dpo" in args.rows:
            lm = {"remat": remat, "attention_impl": args.attention}
            r = bench(args.preset, args.batch, args.text_len, args.steps, {"lm": lm}, microbatches=args.microbatches)
            r = {"row": "dpo", "remat": remat, "attention": args.attention, "text_len": args.text_len, **r}
            rows.append(r)
            print(json.dumps(r), flush=True)
        if "lora" in args.rows:
            r = bench_lora(args.preset, args.lora_batch, args.lora_len, args.steps, remat, args.attention)
            rows.append(r)
            print(json.dumps(r), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    keys = ["row", "preset", "device", "remat", "attention", "step_ms", "sequences_per_s", "tokens_per_s", "achieved_tflops",
            "mfu_vs_814T", "peak_mem_gib", "compile_s"]
    print_table(rows, keys)


if __name__ == "__main__":
    main()
