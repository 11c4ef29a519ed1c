"""The host loop around a compiled iteration: progress bar, metrics (JSONL, TensorBoard), checkpoints, resume.

    state, history = run(step, state, key=jax.random.key(0), iterations=10, workdir="runs/x", config=config)

`step(state, key) -> (state, metrics)` is one jitted iteration (EMAC+'s Algorithm 1, or any PureJaxRL-shaped
update); it is compiled once with the state donated. Iteration `i` (0-based) gets `jax.random.fold_in(key, i)`, so a
run resumed from its checkpoint after iteration `i` continues exactly as an uninterrupted one (bit-identical: the
checkpoint holds the whole state, buffers and optimizer moments included).

Side effects live here, never inside the step: metrics are fetched to the host once per iteration, appended to
`workdir/metrics.jsonl` (one JSON object per line, with `iteration`) and to TensorBoard event files under
`workdir/tb`, and the state is saved every `checkpoint_every` iterations and after the last one (orbax
`CheckpointManager`, the newest `keep` kept, the config beside each; a save cut short by a kill leaves no
complete checkpoint behind, so `--resume` picks up the last complete one). A non-finite metric stops the run with
`NonFiniteError` naming the iteration and the last good checkpoint, which is not overwritten.
"""

from __future__ import annotations

import json
import math
import pathlib
import time
from typing import Any, Callable

import jax
import numpy as np

from emac_jax.train.checkpoint import Checkpointer

__all__ = ["NonFiniteError", "run", "read_metrics"]


class NonFiniteError(FloatingPointError):
    """A metric became NaN or infinite; the run stopped before saving anything of that iteration."""


def _to_host(metrics: dict) -> dict[str, Any]:
    out = {}
    for k, v in jax.device_get(metrics).items():
        a = np.asarray(v)
        out[k] = a.item() if a.ndim == 0 else a.tolist()
    return out


def _finite(metrics: dict) -> list[str]:
    bad = []
    for k, v in metrics.items():
        a = np.asarray(v, dtype=np.float64) if np.asarray(v).dtype.kind in "fiub" else None
        if a is not None and not np.all(np.isfinite(a)):
            bad.append(k)
    return bad


def read_metrics(workdir) -> list[dict]:
    """The rows of `workdir/metrics.jsonl` (empty list when absent)."""
    path = pathlib.Path(workdir) / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class _Writer:
    """metrics.jsonl (truncated to `start` rows on resume) and TensorBoard scalars."""

    def __init__(self, workdir: pathlib.Path, start: int, tensorboard: bool):
        self.path = workdir / "metrics.jsonl"
        rows = [r for r in read_metrics(workdir) if r.get("iteration", -1) < start]
        self.path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        self.tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
                self.tb = SummaryWriter(str(workdir / "tb"), purge_step=start)
            except ImportError:  # pragma: no cover - tensorboardX comes with brax
                self.tb = None

    def write(self, iteration: int, metrics: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps({"iteration": iteration, **metrics}) + "\n")
        if self.tb is not None:
            for k, v in metrics.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.tb.add_scalar(k, v, iteration)
            self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def run(step: Callable, state: Any, *, key: jax.Array, iterations: int, workdir=None, config: Any = None,
        checkpoint_every: int = 1, keep: int = 3, resume: bool = False, progress: bool = True,
        desc: str = "EMAC+", summary: Callable[[int, dict], str] | None = None, tensorboard: bool = True,
        jit: bool = True, log_every: int = 1, postfix: Callable[[dict], dict] | None = None
        ) -> tuple[Any, list[dict]]:
    """Runs `iterations` iterations of `step(state, key) -> (state, metrics)`.

    Args:
      step: one iteration (pure). Compiled here with `jax.jit(step, donate_argnums=0)` unless `jit=False`
        (pass an already-jitted function and `jit=False` to share its compilation cache).
      state: the initial state (used as the shape template when resuming).
      key: the run's PRNG key; iteration i uses `fold_in(key, i)`.
      iterations: total iterations of the run (a resumed run continues up to this number).
      workdir: run directory for metrics and checkpoints (None: nothing written, no resume).
      config: saved beside every checkpoint; a resume with another config raises `CheckpointMismatchError`.
      checkpoint_every: save every k iterations (and after the last). keep: how many checkpoints to keep.
      resume: continue from the latest complete checkpoint in `workdir` (a fresh start when there is none).
      summary: `summary(iteration, metrics) -> str`, printed once per logged iteration (a one-line report).
      log_every: fetch, check, record and report the metrics every k iterations (and after the last one); the
        other iterations' metrics stay on the device, unread (a step of a few milliseconds need not wait for
        the host). postfix: `postfix(metrics) -> dict`, shown on the progress bar at each logged iteration.

    Returns:
      (final state, the metrics of the logged iterations run in this call, as host dicts).
    """
    if iterations < 0:
        raise ValueError(f"run: iterations={iterations} must be >= 0.")
    if checkpoint_every < 1:
        raise ValueError(f"run: checkpoint_every={checkpoint_every} must be >= 1.")
    if log_every < 1:
        raise ValueError(f"run: log_every={log_every} must be >= 1.")
    fn = jax.jit(step, donate_argnums=0) if jit else step
    start, ckpt, writer = 0, None, None
    if workdir is not None:
        workdir = pathlib.Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        ckpt = Checkpointer(workdir / "checkpoints", config=config, max_to_keep=keep)
        if resume and ckpt.latest_step() is not None:
            start = ckpt.latest_step()
            state = ckpt.restore(state)
        elif not resume and ckpt.latest_step() is not None:
            raise FileExistsError(f"{workdir} already holds checkpoints (latest: iteration {ckpt.latest_step()}). "
                                  "Pass resume=True (--resume) to continue it, or choose a new run directory.")
        writer = _Writer(workdir, start, tensorboard)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=iterations, initial=start, desc=desc, unit="it", dynamic_ncols=True)
    history = []
    try:
        for it in range(start, iterations):
            t0 = time.perf_counter()
            state, metrics = fn(state, jax.random.fold_in(key, it))
            if (it + 1) % log_every and it + 1 != iterations:
                if ckpt is not None and (it + 1) % checkpoint_every == 0:
                    ckpt.save(it + 1, state)
                if bar is not None:
                    bar.update(1)
                continue
            host = _to_host(metrics)
            host["time_s"] = round(time.perf_counter() - t0, 4)
            bad = _finite(host)
            if bad:
                last = ckpt.latest_step() if ckpt is not None else None
                where = (f"the last good checkpoint is iteration {last} in {ckpt.directory}" if last is not None
                         else "no checkpoint was written yet")
                raise NonFiniteError(f"iteration {it}: non-finite {', '.join(bad)} ({host}); stopped without "
                                     f"saving; {where}. Lower the learning rate or check the inputs, then --resume.")
            history.append({"iteration": it, **host})
            if writer is not None:
                writer.write(it, host)
            if ckpt is not None and ((it + 1) % checkpoint_every == 0 or it + 1 == iterations):
                ckpt.save(it + 1, state)
            if bar is not None:
                bar.update(1)
                if postfix is not None:
                    bar.set_postfix(postfix(host))
                if summary is not None:
                    bar.write(summary(it, host))
            elif summary is not None:
                print(summary(it, host), flush=True)
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        if ckpt is not None:
            ckpt.close()
    return state, history
