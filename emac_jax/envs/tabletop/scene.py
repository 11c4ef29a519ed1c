"""MJCF scene generation for the tabletop domains (TAMP, pushing, manipulation).

A scene is built in code from a `SceneSpec` and compiled once with `mujoco.MjModel.from_xml_string`. It is
written for MJX: only primitive geoms (plane, box, sphere, capsule, cylinder for looks), contact filtering by
`contype`/`conaffinity` bits so that only object-object, object-table, object-gripper and
object-receptacle pairs are ever tested, few solver iterations, Euler integration with `eulerdamp` off, and
(tamp, push) MJX's `max_geom_pairs` broad phase so that each step collides only the nearest object pairs.

Frame: the table top is the plane z = 0, x points to the right of the camera, y away from it; the table
spans `[-TABLE_X, TABLE_X] x [-TABLE_Y, TABLE_Y]`.

Bodies:
  * `gripper`: a mocap body (kinematic end effector). Its collision geom is a small sphere at the tip
    (`tip`); a box "hand" above it is visual only. Grasping is a weld equality `grasp_<i>` from the gripper to
    object i, switched on by `data.eq_active` (see `physics.py`); its relpose hangs the object under the tip.
  * `obj_<i>`: free bodies. Blocks are boxes; "cans" are elongated objects whose collision proxy is a box
    (group 3, hidden) and whose look is a cylinder (no contacts), so they stand upright or topple over.
    Objects that are not in the current episode are parked off the table (`PARK_X`).
  * `bowl_<k>`: mocap bodies made of five boxes (floor and walls), so their position varies per episode.
  * `drawer`: a cabinet (static boxes) and a drawer box on a slide joint along -y, with a handle.

Contact bits (contype / conaffinity): objects 1 / 15, table 2 / 1, gripper 4 / 1, receptacles 8 / 1; a
contact is tested when `contype_a & conaffinity_b or contype_b & conaffinity_a`, so the gripper never touches
the table or receptacles and receptacles never touch the table.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import mujoco
import numpy as np

__all__ = [
    "COLOURS",
    "ObjectSpec",
    "SceneSpec",
    "SceneInfo",
    "build_mjcf",
    "build_scene",
    "TABLE_X",
    "TABLE_Y",
    "PARK_X",
    "TIP_RADIUS",
]

TABLE_X = 0.35
TABLE_Y = 0.25
PARK_X = 3.0
TIP_RADIUS = 0.012
GRASP_GAP = 0.001

COLOURS = {
    "red": (0.85, 0.15, 0.12),
    "green": (0.15, 0.7, 0.2),
    "blue": (0.15, 0.3, 0.85),
    "yellow": (0.92, 0.82, 0.12),
    "purple": (0.55, 0.2, 0.7),
    "orange": (0.95, 0.5, 0.1),
    "cyan": (0.1, 0.75, 0.8),
    "white": (0.92, 0.92, 0.92),
}

# Object kinds: "block" (box), "bar" (elongated box lying flat), "can" (tall object, cylinder look).
KINDS = ("block", "bar", "can", "cube")


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One movable object.

    Attributes:
      colour: key of `COLOURS`.
      kind: one of `KINDS`; sets the shape word in the text world.
      half: half extents (x, y, z) of the collision box, metres.
    """

    colour: str
    kind: str
    half: tuple[float, float, float]

    @property
    def name(self) -> str:
        return f"{self.colour} {self.kind}"


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """What goes into a scene: fixed at build time (it fixes the shapes of every array)."""

    objects: tuple[ObjectSpec, ...]
    num_bowls: int = 0
    drawer: bool = False
    camera_distance: float = 0.9
    camera_elevation_deg: float = 60.0
    fovy_deg: float = 45.0
    timestep: float = 0.005
    iterations: int = 4
    ls_iterations: int = 6
    # MJX's broad phase: of each group of same-type geom pairs larger than this, only the this-many nearest
    # (bounding-sphere distance) are collided each step; None tests every pair. Box-box collision dominates a
    # step (28 pairs among 8 blocks), while a scene has few touching pairs at once (stacks of at most 3).
    max_geom_pairs: int | None = None


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """Indices into the compiled model, for the jitted code (all Python ints / numpy arrays, static).

    Attributes:
      obj_body: int[N], body id of each object.
      obj_qadr: int[N], qpos address of each object's free joint (7 numbers: pos, quat).
      obj_dadr: int[N], qvel address of each object's free joint (6 numbers).
      obj_half: float32[N, 3], collision half extents.
      obj_eq: int[N], equality id of each object's grasp weld.
      gripper_mocap: mocap index of the gripper.
      bowl_mocap: int[K], mocap index of each bowl.
      bowl_half: float32[2], inner half extents (x, y) of a bowl.
      drawer_qadr: qpos address of the drawer's slide joint, or -1.
      drawer_eq: equality id of the drawer-handle weld, or -1.
      drawer_pos: float32[3], closed position of the drawer box centre (world).
      camera: camera id of the main camera.
      tip_offset: float32[N], distance from the gripper origin down to the object centre when held.
    """

    spec: SceneSpec
    obj_body: np.ndarray
    obj_qadr: np.ndarray
    obj_dadr: np.ndarray
    obj_half: np.ndarray
    obj_eq: np.ndarray
    gripper_mocap: int
    bowl_mocap: np.ndarray
    bowl_half: np.ndarray
    drawer_qadr: int
    drawer_eq: int
    drawer_pos: np.ndarray
    camera: int
    tip_offset: np.ndarray

    @property
    def num_objects(self) -> int:
        return len(self.spec.objects)


def _f(v: Sequence[float]) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _camera_xyaxes(distance: float, elevation_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera in front of the table (at -y), looking at the origin; returns (pos, xyaxes)."""
    el = np.deg2rad(elevation_deg)
    pos = np.array([0.0, -distance * np.cos(el), distance * np.sin(el)])
    z = pos / np.linalg.norm(pos)  # camera z points backwards (MuJoCo looks along -z)
    x = np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    return pos, np.concatenate([x, y])


def build_mjcf(spec: SceneSpec) -> str:
    """Returns the MJCF text of the scene described by `spec`."""
    for o in spec.objects:
        if o.colour not in COLOURS:
            raise ValueError(f"object colour {o.colour!r} is unknown; use one of {sorted(COLOURS)}")
        if o.kind not in KINDS:
            raise ValueError(f"object kind {o.kind!r} is unknown; use one of {KINDS}")
    if spec.max_geom_pairs is not None and (not isinstance(spec.max_geom_pairs, int) or spec.max_geom_pairs < 1):
        raise ValueError(f"SceneSpec.max_geom_pairs={spec.max_geom_pairs!r} must be a positive int or None (test "
                         "every pair).")
    cam_pos, cam_xy = _camera_xyaxes(spec.camera_distance, spec.camera_elevation_deg)
    obj = "contype='1' conaffinity='15'"
    lines = [
        "<mujoco model='tabletop'>",
        f"  <option timestep='{spec.timestep}' iterations='{spec.iterations}' "
        f"ls_iterations='{spec.ls_iterations}' integrator='Euler' cone='pyramidal'>",
        "    <flag eulerdamp='disable'/>",
        "  </option>",
        "  <visual><global offwidth='256' offheight='256'/><map znear='0.01' zfar='10'/></visual>",
        *([f"  <custom><numeric name='max_geom_pairs' data='{int(spec.max_geom_pairs)}'/></custom>"]
          if spec.max_geom_pairs is not None else []),
        "  <default><geom solref='0.01 1' friction='0.8 0.01 0.001' condim='3'/></default>",
        "  <worldbody>",
        "    <light pos='0 -0.3 1.5' dir='0 0.2 -1' directional='true' diffuse='0.7 0.7 0.7'/>",
        f"    <camera name='main' pos='{_f(cam_pos)}' xyaxes='{_f(cam_xy)}' fovy='{spec.fovy_deg}'/>",
        f"    <geom name='table' type='plane' size='{TABLE_X} {TABLE_Y} 0.01' rgba='0.55 0.42 0.3 1' "
        "contype='2' conaffinity='1'/>",
        "    <body name='gripper' mocap='true' pos='0 0 0.25'>",
        f"      <geom name='tip' type='sphere' size='{TIP_RADIUS}' rgba='0.3 0.3 0.3 1' "
        "contype='4' conaffinity='1'/>",
        "      <geom name='hand' type='box' pos='0 0 0.04' size='0.03 0.012 0.025' rgba='0.2 0.2 0.2 1' "
        "contype='0' conaffinity='0'/>",
        "    </body>",
    ]
    for i, o in enumerate(spec.objects):
        rgb = COLOURS[o.colour]
        hx, hy, hz = o.half
        park = (PARK_X + 0.2 * i, 0.0, hz)
        lines.append(f"    <body name='obj_{i}' pos='{_f(park)}'>")
        lines.append(f"      <freejoint name='obj_{i}_free'/>")
        if o.kind == "can":
            lines.append(
                f"      <geom name='obj_{i}_col' type='box' size='{_f(o.half)}' group='3' rgba='{_f(rgb)} 1' "
                f"mass='0.1' {obj}/>"
            )
            lines.append(
                f"      <geom name='obj_{i}' type='cylinder' size='{min(hx, hy):.6g} {hz:.6g}' "
                f"rgba='{_f(rgb)} 1' contype='0' conaffinity='0' mass='0'/>"
            )
        else:
            lines.append(
                f"      <geom name='obj_{i}' type='box' size='{_f(o.half)}' rgba='{_f(rgb)} 1' mass='0.1' {obj}/>"
            )
        lines.append("    </body>")
    bowl_in, bowl_h, wall = (0.06, 0.06), 0.02, 0.006
    for k in range(spec.num_bowls):
        lines.append(f"    <body name='bowl_{k}' mocap='true' pos='{PARK_X} {1.0 + 0.3 * k} 0'>")
        rec = "contype='8' conaffinity='1' rgba='0.95 0.95 0.95 1'"
        lines.append(f"      <geom name='bowl_{k}_floor' type='box' pos='0 0 0.003' "
                     f"size='{bowl_in[0] + wall} {bowl_in[1] + wall} 0.003' {rec}/>")
        for s in (-1, 1):
            lines.append(f"      <geom name='bowl_{k}_wx{s:+d}' type='box' pos='{s * (bowl_in[0] + wall / 2)} 0 "
                         f"{bowl_h / 2}' size='{wall / 2} {bowl_in[1] + wall} {bowl_h / 2}' {rec}/>")
            lines.append(f"      <geom name='bowl_{k}_wy{s:+d}' type='box' pos='0 {s * (bowl_in[1] + wall / 2)} "
                         f"{bowl_h / 2}' size='{bowl_in[0]} {wall / 2} {bowl_h / 2}' {rec}/>")
        lines.append("    </body>")
    drawer_pos = np.array([0.22, 0.17, 0.05])
    if spec.drawer:
        rec = "contype='8' conaffinity='1' rgba='0.45 0.3 0.2 1'"
        cx, cy, cz = drawer_pos
        # Cabinet: top, back and two sides around the drawer opening (static, world body).
        lines += [
            f"    <geom name='cab_top' type='box' pos='{cx} {cy} {2 * cz + 0.005}' size='0.09 0.08 0.005' {rec}/>",
            f"    <geom name='cab_back' type='box' pos='{cx} {cy + 0.085} {cz}' size='0.09 0.005 {cz}' {rec}/>",
            f"    <geom name='cab_l' type='box' pos='{cx - 0.085} {cy} {cz}' size='0.005 0.08 {cz}' {rec}/>",
            f"    <geom name='cab_r' type='box' pos='{cx + 0.085} {cy} {cz}' size='0.005 0.08 {cz}' {rec}/>",
            f"    <body name='drawer' pos='{_f(drawer_pos)}'>",
            "      <joint name='drawer_slide' type='slide' axis='0 -1 0' range='0 0.14' damping='2' "
            "limited='true' armature='0.01'/>",
            "      <geom name='drawer_floor' type='box' pos='0 0 -0.04' size='0.078 0.078 0.005' "
            "rgba='0.6 0.45 0.3 1' contype='8' conaffinity='1' mass='0.3'/>",
            "      <geom name='drawer_front' type='box' pos='0 -0.078 0' size='0.08 0.004 0.045' "
            "rgba='0.6 0.45 0.3 1' contype='8' conaffinity='1' mass='0.1'/>",
            "      <geom name='drawer_handle' type='box' pos='0 -0.092 0.015' size='0.03 0.01 0.008' "
            "rgba='0.8 0.8 0.8 1' contype='0' conaffinity='0' mass='0.01'/>",
            "    </body>",
        ]
    lines.append("  </worldbody>")
    lines.append("  <equality>")
    for i, o in enumerate(spec.objects):
        off = TIP_RADIUS + o.half[2] + GRASP_GAP
        lines.append(
            f"    <weld name='grasp_{i}' body1='gripper' body2='obj_{i}' relpose='0 0 {-off:.6g} 1 0 0 0' "
            "active='false' solref='0.01 1'/>"
        )
    if spec.drawer:
        lines.append(
            "    <weld name='grasp_drawer' body1='gripper' body2='drawer' relpose='0 0.092 -0.015 1 0 0 0' "
            "active='false' solref='0.01 1'/>"
        )
    lines.append("  </equality>")
    lines.append("</mujoco>")
    return "\n".join(lines)


def build_scene(spec: SceneSpec) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compiles `spec` into an `MjModel` and the static index table `SceneInfo`."""
    model = mujoco.MjModel.from_xml_string(build_mjcf(spec))
    n = len(spec.objects)
    body = np.array([model.body(f"obj_{i}").id for i in range(n)], np.int32)
    jnt = [model.joint(f"obj_{i}_free").id for i in range(n)]
    qadr = np.array([model.jnt_qposadr[j] for j in jnt], np.int32)
    dadr = np.array([model.jnt_dofadr[j] for j in jnt], np.int32)
    eq = np.array([model.equality(f"grasp_{i}").id for i in range(n)], np.int32)
    half = np.array([o.half for o in spec.objects], np.float32).reshape(n, 3)
    bowls = np.array([model.body_mocapid[model.body(f"bowl_{k}").id] for k in range(spec.num_bowls)], np.int32)
    drawer_q = model.jnt_qposadr[model.joint("drawer_slide").id] if spec.drawer else -1
    drawer_eq = model.equality("grasp_drawer").id if spec.drawer else -1
    info = SceneInfo(
        spec=spec,
        obj_body=body,
        obj_qadr=qadr,
        obj_dadr=dadr,
        obj_half=half,
        obj_eq=eq,
        gripper_mocap=int(model.body_mocapid[model.body("gripper").id]),
        bowl_mocap=bowls,
        bowl_half=np.array([0.06, 0.06], np.float32),
        drawer_qadr=int(drawer_q),
        drawer_eq=int(drawer_eq),
        drawer_pos=np.array([0.22, 0.17, 0.05], np.float32),
        camera=int(model.camera("main").id),
        tip_offset=(TIP_RADIUS + half[:, 2] + GRASP_GAP).astype(np.float32),
    )
    return model, info
