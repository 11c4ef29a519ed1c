"""The JAX ray-cast camera against MuJoCo's own OpenGL renderer (osmesa) and against hand-worked geometry."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from emac_jax.envs.tabletop import camera, domains, layout, scene  # noqa: E402

PRIMS = """
<mujoco>
  <visual><map znear='0.01' zfar='10'/></visual>
  <worldbody>
    <light pos='0 0 2' dir='0 0 -1' directional='true'/>
    <camera name='main' pos='0 -0.8 0.7' xyaxes='1 0 0 0 0.66 0.75' fovy='50'/>
    <geom name='floor' type='plane' size='0.5 0.4 0.01' rgba='0.5 0.4 0.3 1'/>
    <body name='a' pos='0 0 0.1'><freejoint/><geom type='sphere' size='0.05' rgba='1 0 0 1'/></body>
    <body name='b' pos='0.15 0 0.1'><freejoint/><geom type='capsule' size='0.03 0.06' rgba='0 1 0 1'/></body>
    <body name='c' pos='-0.15 0 0.1'><freejoint/><geom type='cylinder' size='0.04 0.05' rgba='0 0 1 1'/></body>
    <body name='d' pos='0 0.15 0.1'><freejoint/><geom type='box' size='0.05 0.03 0.04' rgba='1 1 0 1'/></body>
    <body name='e' pos='0 -0.15 0.1'><freejoint/><geom type='box' size='0.02 0.06 0.02' rgba='0 1 1 1'/></body>
  </worldbody>
</mujoco>
"""


def _renderer(model, h, w):
    try:
        return mujoco.Renderer(model, h, w)
    except Exception as e:  # no GL context (libosmesa6 missing)
        pytest.skip(f"MuJoCo renderer unavailable ({e}); apt-get install -y libosmesa6 and MUJOCO_GL=osmesa")


def _mujoco_frames(model, data, r):
    r.update_scene(data, camera="main")
    r.enable_depth_rendering()
    r.update_scene(data, camera="main")
    depth = r.render().copy()
    r.disable_depth_rendering()
    r.enable_segmentation_rendering()
    r.update_scene(data, camera="main")
    seg = r.render()[..., 0].copy()
    r.disable_segmentation_rendering()
    return depth, seg


def _ious(a, b):
    out = {}
    for g in np.union1d(np.unique(a), np.unique(b)):
        if g < 0:
            continue
        inter = np.sum((a == g) & (b == g))
        union = np.sum((a == g) | (b == g))
        out[int(g)] = inter / union
    return out


def _jax_frame(cam, d):
    f = jax.jit(lambda p, m, cp, cm: camera.render(cam, p, m, cp, cm))
    return f(d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3), d.cam_xpos, d.cam_xmat.reshape(-1, 3, 3))


def _random_pose(model, data, rng):
    for j in range(model.njnt):
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            q = model.jnt_qposadr[j]
            data.qpos[q : q + 3] += rng.uniform([-0.05, -0.05, -0.03], [0.05, 0.05, 0.05])
            quat = rng.normal(size=4)
            data.qpos[q + 3 : q + 7] = quat / np.linalg.norm(quat)


@pytest.mark.parametrize("size", [64, 160])
def test_primitives_match_mujoco_renderer(size):
    model = mujoco.MjModel.from_xml_string(PRIMS)
    r = _renderer(model, size, size)
    cam = camera.make_camera(model, "main", size)
    rng = np.random.default_rng(0)
    all_iou, depth_err = [], []
    for _ in range(4):
        data = mujoco.MjData(model)
        _random_pose(model, data, rng)
        mujoco.mj_forward(model, data)
        ref_depth, ref_seg = _mujoco_frames(model, data, r)
        rgb, depth, seg = _jax_frame(cam, data)
        seg, depth = np.asarray(seg), np.asarray(depth)
        ious = _ious(seg, ref_seg)
        assert len(ious) == model.ngeom  # every geom is seen by both
        all_iou += list(ious.values())
        fg = (seg >= 0) & (seg == ref_seg)
        depth_err.append(np.median(np.abs(depth[fg] - ref_depth[fg])))
        assert rgb.shape == (size, size, 3) and rgb.dtype == jnp.uint8
        # Colours: each geom's pixels carry its hue (shaded rgba).
        for g in range(1, model.ngeom):
            px = np.asarray(rgb)[seg == g].astype(float)
            if len(px):
                want = model.geom_rgba[g, :3]
                got = px.mean(0) / max(px.mean(0).max(), 1)
                assert np.allclose(got, want, atol=0.05), (g, got, want)
    r.close()
    assert np.mean(all_iou) >= 0.95 and np.min(all_iou) >= 0.8, all_iou
    assert np.max(depth_err) < 2e-3, depth_err


def test_tabletop_scenes_segmentation_iou():
    """Random layouts of the manipulation scene (boxes, cylinders, the plane, the drawer and bowl)."""
    spec = domains.scene_spec("manipulation")
    model, info = scene.build_scene(spec)
    cfg = domains.default_config("manipulation")
    size = 96
    r = _renderer(model, size, size)
    cam = camera.make_camera(model, "main", size)
    sample = jax.jit(lambda k: layout.sample_layout(k, jnp.asarray(model.qpos0), info, cfg))
    inter = union = 0
    per_geom = []
    for seed in range(5):
        qpos, bowl, _ = sample(jax.random.PRNGKey(seed))
        data = mujoco.MjData(model)
        data.qpos[:] = np.asarray(qpos)
        data.mocap_pos[info.bowl_mocap] = np.asarray(bowl)
        data.mocap_pos[info.gripper_mocap] = [0.05 * seed, -0.1, 0.15]
        mujoco.mj_forward(model, data)
        _, ref_seg = _mujoco_frames(model, data, r)
        _, _, seg = _jax_frame(cam, data)
        seg = np.asarray(seg)
        ious = _ious(seg, ref_seg)
        per_geom += [v for g, v in ious.items() if np.sum(ref_seg == g) >= 20]
        inter += np.sum(seg == ref_seg)
        union += seg.size
    r.close()
    assert np.mean(per_geom) >= 0.95, per_geom
    assert inter / union >= 0.98


def test_depth_and_segmentation_hand_worked():
    """A camera 1 m above a 0.1 m box on a plane looking down: depth 0.9 at the centre, 1.0 beside it."""
    xml = """<mujoco><worldbody>
      <camera name='main' pos='0 0 1' xyaxes='1 0 0 0 1 0' fovy='60'/>
      <geom type='plane' size='2 2 0.1'/>
      <geom type='box' pos='0 0 0.05' size='0.1 0.1 0.05' rgba='1 0 0 1'/>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = camera.make_camera(model, "main", 64)
    _, depth, seg = _jax_frame(cam, data)
    depth, seg = np.asarray(depth), np.asarray(seg)
    np.testing.assert_allclose(depth[32, 32], 0.9, atol=1e-5)
    np.testing.assert_allclose(depth[32, 2], 1.0, atol=1e-5)
    assert seg[32, 32] == 1 and seg[32, 2] == 0
    # The box spans |x| <= 0.1 at depth 0.9: tan(30 deg) * 0.9 = 0.5196 half-width -> 0.1925 of it.
    cols = np.where(seg[32] == 1)[0]
    assert abs(len(cols) - 64 * 0.1 / 0.5196) <= 1.5


def test_vmap_matches_loop():
    model = mujoco.MjModel.from_xml_string(PRIMS)
    cam = camera.make_camera(model, "main", 64, 80)
    rng = np.random.default_rng(1)
    frames = []
    for _ in range(3):
        d = mujoco.MjData(model)
        _random_pose(model, d, rng)
        mujoco.mj_forward(model, d)
        frames.append((d.geom_xpos.copy(), d.geom_xmat.reshape(-1, 3, 3).copy(), d.cam_xpos.copy(),
                       d.cam_xmat.reshape(-1, 3, 3).copy()))
    batch = [np.stack(x) for x in zip(*frames)]
    f = jax.jit(lambda *a: camera.render(cam, *a))
    rgb_b, depth_b, seg_b = jax.jit(jax.vmap(lambda *a: camera.render(cam, *a)))(*batch)
    assert rgb_b.shape == (3, 64, 80, 3)
    for i, fr in enumerate(frames):
        rgb, depth, seg = f(*fr)
        np.testing.assert_array_equal(np.asarray(seg), np.asarray(seg_b[i]))
        np.testing.assert_allclose(np.asarray(depth), np.asarray(depth_b[i]), rtol=1e-5)
        assert np.abs(np.asarray(rgb, int) - np.asarray(rgb_b[i], int)).max() <= 1
