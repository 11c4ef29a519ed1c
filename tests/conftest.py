import os

# Before anything imports jax or mujoco: tests run on the CPU, and MuJoCo's reference renderer (the camera tests)
# renders off-screen through OSMesa (.ci/run installs libosmesa6). Setting it here, not in one test module, matters:
# mujoco picks its GL backend at first import, whichever test module imports it first.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
