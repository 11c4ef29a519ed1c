"""A small training run under `train.loop.run` (AdamW on a two-layer regression, fresh data from the iteration's
key, a checkpoint after every iteration), for `tests/test_kill_resume.py` to kill with SIGKILL and resume.

    python tests/_killed_run.py WORKDIR ITERATIONS RESUME(0|1)

While an iteration runs, WORKDIR/in_step exists; while a checkpoint is written, WORKDIR/saving (the markers the test
waits for before it kills). A run that finishes writes its final state to WORKDIR/final.npz.
"""

import os
import pathlib
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from emac_jax.train import loop  # noqa: E402
from emac_jax.train.checkpoint import Checkpointer  # noqa: E402


def main(workdir: pathlib.Path, iterations: int, resume: bool) -> None:
    tx = optax.adamw(1e-2)
    params = {"w1": jax.random.normal(jax.random.key(0), (16, 64)) * 0.1, "w2": jnp.zeros((64, 4))}
    state = {"params": params, "opt": tx.init(params)}

    @jax.jit
    def update(state, key):
        x = jax.random.normal(key, (32, 16))

        def loss_fn(p):
            return jnp.mean((jnp.tanh(x @ p["w1"]) @ p["w2"] - jnp.sin(x[:, :4])) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(state["params"])
        updates, opt = tx.update(grads, state["opt"], state["params"])
        return {"params": optax.apply_updates(state["params"], updates), "opt": opt}, {"loss": loss}

    def step(state, key):
        (workdir / "in_step").touch()
        out = jax.block_until_ready(update(state, key))
        time.sleep(0.02)  # an iteration long enough to be killed in
        (workdir / "in_step").unlink()
        return out

    save = Checkpointer.save

    def marked_save(self, *args, **kwargs):
        (workdir / "saving").touch()
        try:
            return save(self, *args, **kwargs)
        finally:
            (workdir / "saving").unlink()

    Checkpointer.save = marked_save
    state, _ = loop.run(step, state, key=jax.random.key(1), iterations=iterations, workdir=workdir / "run",
                        config={"lr": 1e-2}, resume=resume, progress=False, tensorboard=False, jit=False)
    leaves = jax.tree_util.tree_flatten_with_path(state)[0]
    np.savez(workdir / "final.npz", **{jax.tree_util.keystr(p): np.asarray(v) for p, v in leaves})


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "1")
