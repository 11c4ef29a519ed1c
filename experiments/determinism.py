"""Same seed, same result: on which machines? The VLM's forward pass and a few AdamW steps of it, fingerprinted under
the CPU instruction sets XLA may compile for and under one or all cores.

    python experiments/determinism.py            # each variant in its own process; prints a table

XLA:CPU compiles for the host's CPU: the vector width (SSE4.2, AVX, AVX2, AVX-512) and FMA change the order and
rounding of float32 sums, so two machines of one kind with different CPUs can differ in the last bits. Each
variant runs `fingerprint` in a fresh process (`XLA_FLAGS=--xla_cpu_max_isa=...` caps the instruction set; `taskset`
pins it to one core) and the table gives the sha256 of its outputs, the largest difference of its logits from the
default's, and how many of its greedy answers (argmax over the vocabulary at every position) differ from the
default's. Prints figures; not a test.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys

VARIANTS = {  # name: (XLA_FLAGS, taskset cpu list or None)
    "default (this CPU's best ISA), all cores": ("", None),
    "default ISA, one core": ("", "0"),
    "AVX2 cap": ("--xla_cpu_max_isa=AVX2", None),
    "AVX cap": ("--xla_cpu_max_isa=AVX", None),
    "SSE4.2 cap": ("--xla_cpu_max_isa=SSE4_2", None),
}


def fingerprint(out_path: str) -> None:
    """The `small` VLM at 64 px (random init, key 0) on 64 fixed random images and token rows: its logits, then the
    projection after 5 AdamW steps of token CE; writes logits, greedy tokens and sha256s to `out_path` (npz)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from emac_jax import optim
    from emac_jax.losses import token_cross_entropy
    from emac_jax.nn import VLM, get_preset, init_vlm

    cfg = get_preset("small", vit={"image_size": 64})
    model = VLM(cfg)
    _, params = init_vlm(cfg, jax.random.key(0))
    k1, k2 = jax.random.split(jax.random.key(1))
    image = jax.random.randint(k1, (64, 64, 64, 3), 0, 256).astype(jnp.uint8)
    tokens = jax.random.randint(k2, (64, 24), 0, cfg.lm.vocab_size)
    mask = jnp.ones(tokens.shape, bool)
    logits = jax.jit(lambda p: model.apply({"params": p}, image, tokens, mask))(params)
    train, frozen = optim.partition(params, r"^projection/")
    tx = optax.adamw(1e-3)

    @jax.jit
    def step(train, opt):
        def loss_fn(t):
            out = model.apply({"params": optim.combine(t, frozen)}, image, tokens, mask)
            return token_cross_entropy(out, tokens, mask, shift=True)

        g = jax.grad(loss_fn)(train)
        u, opt = tx.update(g, opt, train)
        return optax.apply_updates(train, u), opt

    opt = tx.init(train)
    for _ in range(5):
        train, opt = step(train, opt)
    proj = np.concatenate([np.asarray(x).ravel() for x in jax.tree.leaves(train)])
    logits = np.asarray(logits)
    np.savez(out_path, logits=logits, greedy=logits.argmax(-1), projection=proj)


def _digest(x) -> str:
    return hashlib.sha256(x.tobytes()).hexdigest()[:12]


def main() -> None:
    import tempfile

    import numpy as np

    here = os.path.abspath(__file__)
    rows, base = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for name, (flags, cpus) in VARIANTS.items():
            out = os.path.join(tmp, f"{len(rows)}.npz")
            cmd = [sys.executable, here, "--one", out]
            if cpus is not None:
                if not shutil.which("taskset"):
                    continue
                cmd = ["taskset", "-c", cpus] + cmd
            env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags)
            subprocess.run(cmd, env=env, check=True, capture_output=True)
            with np.load(out) as f:
                r = {k: f[k] for k in f.files}
            base = base or r
            rows.append({"variant": name, "logits sha256": _digest(r["logits"]),
                         "projection sha256": _digest(r["projection"]),
                         "max |logits - default|": float(np.abs(r["logits"] - base["logits"]).max()),
                         "max |projection - default|": float(np.abs(r["projection"] - base["projection"]).max()),
                         "greedy tokens differing": int((r["greedy"] != base["greedy"]).sum()),
                         "of": int(r["greedy"].size)})
            print(json.dumps(rows[-1]), flush=True)
    print("\n| variant | logits sha256 | projection sha256 | max abs logit diff | max abs projection diff | "
          "greedy tokens differing |")
    print("|---|---|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['variant']} | {r['logits sha256']} | {r['projection sha256']} | {r['max |logits - default|']:.2e} "
              f"| {r['max |projection - default|']:.2e} | {r['greedy tokens differing']} of {r['of']} |")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--one":
        fingerprint(sys.argv[2])
    else:
        main()
