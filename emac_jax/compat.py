"""Compatibility with the libraries `pip install` resolves beside jax: installed when `emac_jax.envs.tabletop` is
imported (where Brax users import our envs), a no-op where the library already works.

* `jax.device_put_replicated`: removed in jax 0.10, still called by Brax 0.14.2's PPO, SAC and APG trainers
  (`brax.training.agents.*.train`, `brax.training.pmap`). `install()` puts back the drop-in replacement that jax's
  pmap migration guide gives: the value stacked once per device along a new leading axis, that axis sharded over the
  devices. With it, `brax.training.agents.ppo.train.train(environment=tabletop.make("tamp"), ...)` runs unmodified.
* The CPU lowering of a batched Cholesky factorisation (`lax.linalg.cholesky`, which MJX's Newton solver calls on
  every physics step, batched by `vmap` over the scenes): jaxlib hands the whole batch to one LAPACK potrf call that
  splits it over a thread pool; `install()` lowers it as a `lax.map` of one potrf per matrix instead. The factors
  are LAPACK's either way (the same bits); on this project's 2-core CPU, both timed in one process in interleaved
  rounds, the CPU default's evaluation of pi_ref (128 TAMP episodes on 8 slots) took 50.9 s against 58.3 s, every
  episode ending alike, and a skill step of 8-48 scenes was within the rounds' spread
  (`experiments/benchmarks/cholesky.py`). Set `EMAC_JAX_BATCHED_CHOLESKY=1` before importing
  to keep jaxlib's lowering. Other platforms (GPU, TPU) are untouched.
"""

from __future__ import annotations

import os
import warnings

import jax
import numpy as np

__all__ = ["device_put_replicated", "per_matrix_cholesky", "install"]

BATCHED_CHOLESKY_ENV = "EMAC_JAX_BATCHED_CHOLESKY"


def device_put_replicated(x, devices):
    """`x` (a pytree) copied to each of `devices`: every leaf gets a leading axis of `len(devices)`, entry i on
    device i (what `jax.device_put_replicated` returned before jax 0.10)."""
    devices = list(devices)
    if not devices:
        raise ValueError("device_put_replicated: `devices` is empty; pass e.g. jax.local_devices().")
    mesh = jax.sharding.Mesh(np.asarray(devices), ("replica",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("replica"))
    return jax.tree.map(lambda a: jax.device_put(np.stack([np.asarray(a)] * len(devices)), sharding), x)


def per_matrix_cholesky() -> bool:
    """Registers the CPU lowering of `cholesky_p` that factors a batch one matrix at a time (a `lax.map` of jaxlib's
    own single-matrix LAPACK lowering); an unbatched factorisation keeps jaxlib's. Returns False (nothing changed)
    where this jax lacks the private hooks it needs (`jax._src.lax.linalg._cholesky_cpu_lowering`)."""
    try:
        from jax._src.interpreters import mlir
        from jax._src.lax import linalg
        single = linalg._cholesky_cpu_lowering
        cholesky_p = linalg.cholesky_p
    except (ImportError, AttributeError):
        return False
    from jax import lax

    def rule(ctx, operand):
        if len(ctx.avals_in[0].shape) == 2:
            return single(ctx, operand)

        def one_by_one(x):
            flat = x.reshape((-1,) + x.shape[-2:])
            return lax.map(cholesky_p.bind, flat).reshape(x.shape)

        return mlir.lower_fun(one_by_one, multiple_results=False)(ctx, operand)

    mlir.register_lowering(cholesky_p, rule, platform="cpu")
    return True


def _missing(name: str) -> bool:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            getattr(jax, name)
        return False
    except AttributeError:
        return True


def install() -> list[str]:
    """Adds what the running jax lacks and the per-matrix Cholesky lowering unless `$EMAC_JAX_BATCHED_CHOLESKY` is
    set (see the module's list); returns the names added (empty when none)."""
    added = []
    if _missing("device_put_replicated"):
        jax.device_put_replicated = device_put_replicated
        added.append("jax.device_put_replicated")
    if os.environ.get(BATCHED_CHOLESKY_ENV, "") in ("", "0") and per_matrix_cholesky():
        added.append("cholesky_p's CPU lowering (one LAPACK call per matrix)")
    return added
