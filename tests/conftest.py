import os

# Before anything imports jax or mujoco: tests run on the CPU, and MuJoCo's reference renderer (the camera tests)
# renders off-screen through OSMesa (.ci/run installs libosmesa6). Setting it here, not in one test module, matters:
# mujoco picks its GL backend at first import, whichever test module imports it first.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

# The suite runs as `pytest -n 2 --dist loadfile`: each file goes whole to one of two workers, in the order below.
# Longest first (longest-processing-time scheduling), so that no long file starts last and leaves the other worker
# idle; the rest follow in alphabetical order. The order is that of the files' summed `--durations` in a full run
# on this 2-core machine (2026-12-16; each took 150-500 s); update it when a file's cost changes a lot.
LONGEST_FIRST = (
    "test_emac_devices.py",  # a fresh 8-fake-device process: the solo and the sharded EMAC+ step
    "test_vqa.py",
    "test_vlm.py",
    "test_emac.py",
    "test_stages.py",
    "test_expert.py",
    "test_readme.py",
    "test_decoder.py",
    "test_lora.py",
    "test_tabletop_env.py",
    "test_tabletop_skills.py",
    "test_alfworld_twin.py",
    "test_corpus.py",
    "test_policy.py",
    "test_tabletop_ppo.py",  # Brax's PPO trainer
    "test_alfworld_conformance.py",  # the real engine (textworld's PddlEnv)
    "test_emac_alfworld.py",
    "test_hub_parity.py",
)


def pytest_configure(config):
    # xdist's loadfile would reorder files by their number of tests (its default); keep the order chosen below
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's tests keep their order
