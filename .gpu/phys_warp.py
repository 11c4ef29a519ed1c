"""Env vs raw mjx.step physics rate at a batch (argv[1]), for each impl in $IMPLS (default warp,jax)."""
import os, sys, time, traceback
sys.path.insert(0, os.path.join(os.getcwd(), "experiments", "benchmarks"))
import jax
import tabletop as tb

batch = int(sys.argv[1]) if len(sys.argv) > 1 else 8192
iters = int(os.environ.get("ITERS", "20"))
print("devices:", jax.devices(), flush=True)
rows = []
for impl in os.environ.get("IMPLS", "warp,jax").split(","):
    for b in [batch] + [int(x) for x in os.environ.get("EXTRA", "").split(",") if x]:
        t = time.perf_counter()
        try:
            tb.physics_rate("tamp", b, iters, impl=impl)
            rows.append((impl, b, "ok", time.perf_counter() - t))
        except Exception as e:  # keep going: the JAX row still runs if Warp fails
            traceback.print_exc()
            rows.append((impl, b, f"failed: {type(e).__name__}: {str(e)[:200]}", time.perf_counter() - t))
for r in rows:
    print("ROW", *r, flush=True)
