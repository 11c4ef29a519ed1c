"""kill -9 at random points of a run (during an iteration and during a checkpoint save), then `--resume`: the
resumed run ends bit-identical to an uninterrupted one, 5 times of 5 (`train.loop.run`, the host loop of every stage
and of the EMAC+ runs; the run itself is `tests/_killed_run.py`)."""

import json
import os
import pathlib
import random
import signal
import subprocess
import sys
import time

import numpy as np

CHILD = pathlib.Path(__file__).with_name("_killed_run.py")
ITERATIONS = 30


def _start(workdir: pathlib.Path, resume: bool) -> subprocess.Popen:
    workdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.Popen([sys.executable, str(CHILD), str(workdir), str(ITERATIONS), "1" if resume else "0"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(proc: subprocess.Popen) -> None:
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out


def _logged(workdir: pathlib.Path) -> list[int]:
    path = workdir / "run" / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line)["iteration"] for line in path.read_text().splitlines() if line.strip()]


def _kill_when(proc: subprocess.Popen, workdir: pathlib.Path, after: int, marker: str) -> int:
    """SIGKILL once `after` iterations are logged and `marker` (in_step or saving) exists; returns the iterations
    logged by then."""
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if len(_logged(workdir)) >= after and (workdir / marker).exists():
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return len(_logged(workdir))
        time.sleep(0.001)
    raise AssertionError(f"the run ended (rc {proc.returncode}) before it could be killed in {marker}")


def _final(workdir: pathlib.Path) -> dict:
    with np.load(workdir / "final.npz") as f:
        return {k: f[k] for k in f.files}


def test_kill_9_during_iterations_and_saves_then_resume_is_bit_identical(tmp_path):
    base = tmp_path / "uninterrupted"
    _finish(_start(base, resume=False))
    want = _final(base)
    rng = random.Random(0)
    for trial, marker in enumerate(("in_step", "saving", "in_step", "saving", "in_step")):
        work = tmp_path / f"killed{trial}"
        at = _kill_when(_start(work, resume=False), work, rng.randint(2, ITERATIONS - 5), marker)
        assert at < ITERATIONS and not (work / "final.npz").exists(), f"trial {trial}: not killed mid-run"
        for m in ("in_step", "saving"):
            (work / m).unlink(missing_ok=True)
        _finish(_start(work, resume=True))
        got = _final(work)
        assert got.keys() == want.keys()
        for k in want:
            assert np.array_equal(got[k], want[k]), f"trial {trial} (killed in {marker} after {at}): {k} differs"
        assert _logged(work) == list(range(ITERATIONS)), f"trial {trial}: metrics.jsonl {_logged(work)}"
