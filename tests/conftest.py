import os
import shutil
import tempfile

import pytest

# Before anything imports jax or mujoco: tests run on the CPU, and MuJoCo's reference renderer (the camera tests)
# renders off-screen through OSMesa (.ci/run installs libosmesa6). Setting it here, not in one test module, matters:
# mujoco picks its GL backend at first import, whichever test module imports it first.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
# The suite's experiments build their tiny models from nothing (stages A-C): no shipped base models are found
# (`base_models.ROOT`, an empty folder, for this process and the commands it starts). The tests of the shipped
# files read them from `base_models.PACKAGE_ROOT`.
os.environ["EMAC_JAX_PRETRAINED"] = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_no_pretrained")

# One persistent compilation cache for the whole run, shared by both xdist workers and the processes the tests start
# (JAX reads JAX_COMPILATION_CACHE_DIR at start; the workers inherit it from the controller, which made the folder):
# a program that several test files compile alike (the tiny EMAC+ step, the tiny pipelines' stages) compiles once.
# It starts empty every run and goes at its end, so a run's time is a fresh machine's. `EMAC_TEST_XLA_CACHE=0` turns
# it off; a folder already in JAX_COMPILATION_CACHE_DIR wins (and stays).
TEST_CACHE = None
if os.environ.get("EMAC_TEST_XLA_CACHE", "1") != "0" and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    TEST_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="emac_jax_test_xla_")

# The suite is compile-bound (XLA's backend compile was 46% of the summed test time, tracing and lowering 20% more):
# it compiles with LLVM's optimisations off. On this 2-core CPU the whole suite took 1,830 s this way against 2,450 s
# at XLA's default; run-heavy tests run up to ~1.7x slower, and results may differ in the last bits. Tests check
# semantics; benchmarks and experiments keep XLA's defaults. `EMAC_TEST_XLA_OPT=<level>` picks another level
# (XLA's default is 2); a level already in XLA_FLAGS wins.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    _level = os.environ.get("EMAC_TEST_XLA_OPT", "0")
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level={_level}".strip()

# The suite runs as `pytest -n 2 --dist loadfile`: each file goes whole to one of two workers, in the order below.
# Longest first (longest-processing-time scheduling), so that no long file starts last and leaves the other worker
# idle; the rest follow in alphabetical order. The order is that of the files' summed test times in a full run on
# this 2-core machine (2026-12-23, optimisation level 0: 37-235 s each); update it when a file's cost changes a lot.
LONGEST_FIRST = (
    "test_emac.py",  # with a fresh 4-fake-device process for the sharded EMAC+ step
    "test_stages.py",
    "test_tabletop_warp.py",  # Warp's kernels compile on first use (~1 min with a cold cache)
    "test_corpus.py",
    "test_alfworld_conformance.py",  # the real engine (textworld's PddlEnv)
    "test_tabletop_ppo.py",  # Brax's PPO trainer
    "test_tabletop_skills.py",
    "test_expert.py",
    "test_vqa.py",
    "test_stage_b_vqa.py",
    "test_alfworld_experiment.py",  # one compiled corpus program on real games
    "test_update.py",
    "test_readme.py",
    "test_pretrain_lm.py",
    "test_alfworld_twin.py",
    "test_kill_resume.py",
    "test_tabletop_env.py",
    "test_emac_alfworld.py",
    "test_vlm.py",
    "test_alfworld_expert.py",
    "test_alfworld_replay.py",
    "test_decoder.py",
    "test_policy.py",
    "test_alfworld_pixels.py",
)


def pytest_unconfigure(config):
    # the run's compilation cache goes with the run (by the controller, or a run without xdist; not by a worker)
    if TEST_CACHE and not hasattr(config, "workerinput"):
        shutil.rmtree(TEST_CACHE, ignore_errors=True)


def pytest_configure(config):
    # xdist's loadfile would reorder files by their number of tests (its default); keep the order chosen below
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's tests keep their order


@pytest.fixture
def stop_at_build(monkeypatch, caplog):
    """Stops an experiment's `main` where it would build the pipeline (`harness.build_pipeline` raises
    KeyboardInterrupt, standing in for the minutes of building the stages), with the persistent compilation cache
    off; returns the list of what `caplog` held at each stop."""
    from emac_jax.experiments import harness

    seen = []

    def build_pipeline(config, workdir):
        seen.append(caplog.text)
        raise KeyboardInterrupt

    monkeypatch.setattr(harness, "build_pipeline", build_pipeline)
    monkeypatch.setenv("EMAC_JAX_CACHE", "0")
    return seen
