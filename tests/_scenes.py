"""Hand-made tabletop physics states for the label and plan tests (no compile: MuJoCo places, MJX holds)."""

import mujoco
from mujoco import mjx

from emac_jax.envs.tabletop import domains, scene

UP = (1.0, 0.0, 0.0, 0.0)  # an upright object's quaternion


def scene_state(domain, setup, bowl=(0.0, -0.15, 0.0), drawer=0.0):
    """`(mj_model, SceneInfo, mjx.Data)` of `domain`'s scene with object i at `setup[i] = (pos, quat)` (the others
    where the model puts them), the bowl at `bowl` and the drawer open by `drawer` m where the scene has them."""
    model, info = scene.build_scene(domains.scene_spec(domain))
    d = mujoco.MjData(model)
    for i, (p, q) in setup.items():
        a = info.obj_qadr[i]
        d.qpos[a : a + 3] = p
        d.qpos[a + 3 : a + 7] = q
    if len(info.bowl_mocap):
        d.mocap_pos[info.bowl_mocap[0]] = bowl
    if info.drawer_qadr >= 0:
        d.qpos[info.drawer_qadr] = drawer
    mujoco.mj_forward(model, d)
    return model, info, mjx.put_data(model, d)
