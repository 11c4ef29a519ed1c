"""Compiling ahead (`experiments._ahead`): a background job's compilation is what the main thread's call loads."""

import jax
import jax.numpy as jnp
import pytest
from jax._src import compilation_cache as cc

from emac_jax.experiments.ahead import CompileAhead


@pytest.fixture
def persistent_cache(tmp_path):
    old = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs,
           jax.config.jax_persistent_cache_min_entry_size_bytes)
    cc.reset_cache()
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    yield tmp_path / "xla"
    jax.config.update("jax_compilation_cache_dir", old[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", old[2])
    cc.reset_cache()


def _finished(ahead, name):
    """Polls until the worker has run job `name` (so that `wait` finds it done, not queued)."""
    import time

    t0 = time.perf_counter()
    while not ahead._jobs[name].done():
        assert time.perf_counter() - t0 < 60, f"job {name!r} did not finish"
        time.sleep(0.01)


def _compiles():
    """The names of the backend compilations from now on (JAX's monitoring events)."""
    events = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, secs, **kw: events.append(name) if name.endswith("backend_compile_duration") else None)
    return events


def test_background_compile_is_loaded_by_the_later_call(persistent_cache):
    def f(x, y):
        return jnp.tanh(x @ y).sum(0) * 3.0

    x = jnp.ones((16, 8))
    ahead = CompileAhead.start()
    assert ahead.enabled
    ahead.submit("f", lambda: jax.jit(f).lower(jax.ShapeDtypeStruct((16, 8), jnp.float32),
                                               jax.ShapeDtypeStruct((8, 8), jnp.float32)).compile())
    assert "f" in ahead
    _finished(ahead, "f")
    assert ahead.wait("f") and "f" in ahead.seconds and "f" not in ahead
    assert any(persistent_cache.iterdir())  # the job wrote the program to the cache
    y = jnp.eye(8)
    events = _compiles()
    out = jax.jit(f)(x, y)  # a new jit object, real arrays: the job's compilation serves it
    assert events == []
    jax.jit(lambda a: f(a, a[:8]))(x)  # (the listener does see compilations)
    assert events
    assert jnp.allclose(out, jnp.tanh(x).sum(0) * 3.0)
    ahead.close()


def test_failed_job_warns_and_the_caller_goes_on(persistent_cache, capsys):
    ahead = CompileAhead.start()

    def bad():
        raise RuntimeError("no such program")

    ahead.submit("bad", bad)
    _finished(ahead, "bad")
    assert ahead.wait("bad") is False
    assert "job 'bad' failed (RuntimeError: no such program)" in capsys.readouterr().err
    assert isinstance(ahead.errors["bad"], RuntimeError)
    assert ahead.wait("never submitted") is False
    with pytest.raises(ValueError, match="already submitted"):
        ahead.submit("x", lambda: None)
        ahead.submit("x", lambda: None)
    ahead.close()


def test_queued_job_is_cancelled_by_wait_and_close(persistent_cache):
    import threading

    gate, ran = threading.Event(), []
    ahead = CompileAhead.start()
    ahead.submit("slow", gate.wait)
    while not ahead._jobs["slow"].running():
        pass
    ahead.submit("second", lambda: ran.append("second"))
    ahead.submit("third", lambda: ran.append("third"))
    assert ahead.wait("second") is False  # not started (the worker is busy): left to the caller
    gate.set()
    ahead.close()  # "third" may have run or been dropped, "second" never ran
    assert "second" not in ran


def test_off_without_the_persistent_cache():
    old = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        ahead = CompileAhead.start()
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
    assert not ahead.enabled
    ahead.submit("f", lambda: 1 / 0)  # never runs
    assert ahead.wait("f") is False and not ahead.errors
    ahead.close()
    assert not CompileAhead.start(enabled=False).enabled


def test_take_hands_over_a_result_only_for_the_key_it_was_compiled_for(persistent_cache):
    ahead = CompileAhead.start()
    ahead.submit("a", lambda: "compiled a", key=("config", 1))
    ahead.submit("b", lambda: "compiled b", key=("config", 1))
    _finished(ahead, "a")
    _finished(ahead, "b")
    assert ahead.take("a", ("config", 1)) == "compiled a"
    assert ahead.take("a", ("config", 1)) is None  # handed over once
    assert ahead.take("b", ("config", 2)) is None and "b" not in ahead.results  # another config's program
    assert ahead.take("never submitted") is None
    ahead.close()
