"""Compiling ahead: the programs a run needs later are compiled in a background thread while earlier stages run.

    ahead = CompileAhead.start()                 # a worker thread, or a no-op when the persistent cache is off
    ahead.submit("rollout", lambda: jitted.lower(*abstract_args).compile())
    ...                                          # stage A trains on the main thread meanwhile
    ahead.wait("rollout")                        # before the first call: it then loads from the cache
    jitted(*real_args)

XLA compiles a program on one core; on a 2-core machine the other core is idle while the main thread compiles, and
the MJX programs (a rollout, the EMAC+ step) take 1-3 minutes each. A job here lowers a program from abstract
arguments (`jax.ShapeDtypeStruct`s) and compiles it, which writes it to JAX's persistent compilation cache
(`pipeline.compilation_cache()`); the main thread's later call of the same program, traced from real arrays,
finds it there instead of compiling (it still traces the program: for the EMAC+ step, ~50 s of Python here, so
that job's `jax.stages.Compiled` is kept in `results` and called directly). So the cache must be on (it is by
default; `EMAC_JAX_CACHE=0` turns both off), and a job is only an optimisation: when it fails, or compiles a program
that differs from the one called later, the main thread compiles as it would have. A job the worker has not started
when `wait` asks for it is cancelled and left to the main thread.

On this project's 2-core CPU the gain is bounded: the worker's core is taken from steps that use both (stage A's
LM trained 1.7x slower beside it), so the main job gained about 1-2 of its ~20 minutes (experiments/results).
"""

from __future__ import annotations

import concurrent.futures
import queue
import sys
import threading
import time
from typing import Callable

import jax

__all__ = ["CompileAhead", "cache_enabled"]


def cache_enabled() -> bool:
    """Whether JAX's persistent compilation cache is on (what a job's compilation is kept in)."""
    return bool(jax.config.jax_compilation_cache_dir)


class CompileAhead:
    """Named compile jobs run one at a time, in submission order, on a daemon worker thread (so a run that stops
    early does not wait for the jobs still queued)."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.results: dict[str, object] = {}  # what each finished job returned (e.g. a `jax.stages.Compiled`)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = None
        if enabled:  # a daemon thread: a run that stops early does not wait for the jobs still queued
            self._thread = threading.Thread(target=self._work, name="compile-ahead", daemon=True)
            self._thread.start()
        self._jobs: dict[str, concurrent.futures.Future] = {}
        self.seconds: dict[str, float] = {}  # compile time of each finished job
        self.errors: dict[str, BaseException] = {}
        self.keys: dict[str, object] = {}  # what each job was submitted for (`submit(key=...)`)

    @classmethod
    def start(cls, enabled: bool = True) -> "CompileAhead":
        """A worker when `enabled` and the persistent cache is on; otherwise one whose jobs are never run."""
        return cls(enabled and cache_enabled())

    def submit(self, name: str, job: Callable[[], object], *, key: object = None) -> None:
        """Queues `job()` (it should lower and compile, e.g. `jitted.lower(*shapes).compile()`) under `name`; what
        it returns is kept in `results[name]`. `key`: what the program was compiled for (see `take`)."""
        if not self.enabled:
            return
        if name in self._jobs:
            raise ValueError(f"CompileAhead.submit: a job named {name!r} was already submitted.")
        self.keys[name] = key

        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._jobs[name] = fut
        self._queue.put((name, job, fut))

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            name, job, fut = item
            if not fut.set_running_or_notify_cancel():
                continue  # cancelled by `wait` or `close`
            t0 = time.perf_counter()
            try:
                out = job()
            except BaseException as e:  # noqa: BLE001 (reported by `wait`)
                fut.set_exception(e)
            else:
                self.seconds[name] = round(time.perf_counter() - t0, 1)
                self.results[name] = out
                fut.set_result(None)

    def __contains__(self, name: str) -> bool:
        """Whether a job `name` is queued, running or done and not yet waited for."""
        return name in self._jobs

    def wait(self, name: str) -> bool:
        """Blocks until job `name` is done; True when it compiled. A job not started yet is cancelled (the caller
        compiles its program itself); a failed job prints a warning and returns False; an unknown name returns
        False at once."""
        fut = self._jobs.pop(name, None)
        if fut is None or fut.cancel():
            return False
        try:
            fut.result()
        except Exception as e:  # noqa: BLE001 (a job is only an optimisation: the caller compiles instead)
            self.errors[name] = e
            print(f"compile-ahead: job {name!r} failed ({type(e).__name__}: {e}); compiling it in place.",
                  file=sys.stderr, flush=True)
            return False
        return True

    def take(self, name: str, key: object = None):
        """What job `name` returned (e.g. its `Compiled`), once it is done, if it compiled and was submitted with this
        `key`; else None (the caller compiles its program itself). The result is handed over once."""
        if not self.wait(name):
            return None
        out = self.results.pop(name, None)
        return out if self.keys.pop(name, None) == key else None

    def close(self) -> None:
        """Cancels the jobs not started and waits for the running one."""
        if self._thread is not None:
            for fut in self._jobs.values():
                fut.cancel()
            self._queue.put(None)
            self._thread.join()
            self._thread = None
            self._jobs.clear()
