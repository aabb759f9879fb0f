"""More arms: the Franka Panda, the UR5 and the Kinova Jaco2 (6 dof) from example-robot-data's URDFs.

`load_panda()`, `load_ur5()`, `load_kinova()` (listed in `envs.catalog.ROBOTS` as "panda", "ur5", "kinova";
importing this module registers nothing) return an `envs.robots.Robot` like `load_pa10()`:

* the URDF (files only: ``<site-packages>/cmeel.prefix/share/example-robot-data/robots/...``, or the folder
  in ``$EXAMPLE_ROBOT_DATA_DIR``) is read as text and stripped before MuJoCo sees it: every ``<visual>``,
  ``<collision>``, ``<gazebo>`` and ``<transmission>`` element is removed (no meshes are loaded), and the
  non-arm joints (prismatic fingers; the Jaco's fixed finger links) with their child subtrees are dropped;
* `mujoco.MjSpec` then edits the model: the arm joints are hinges with ``limited = false`` (no constraint
  rows) but keep their ``range`` = the URDF ``lower``/``upper``, which `robot_from_model` reads into
  `qpjax.JointLimits`; contacts disabled; Euler integrator, timestep 0.002 s; thin capsules (massless,
  no contacts) between the link frames for rendering; a ``flange`` site (z = tool axis) and an eye-in-hand
  camera ``eye`` 4 cm beyond it on the tool axis, looking along +z of the site (CV frame = site frame, as on
  the PA10), fovy = 2 atan(240 / 800) (f = 800 px on 640 x 480);
* velocity servos like the PA10's (SPEC section 7): one general actuator per joint,
  force = (kv + b) ctrl - kv qvel clipped to the URDF ``effort``; gravity compensation through the
  actuators (gravcomp = 1, actuatorgravcomp), total joint torque clipped to +-effort.
  Armature 0.1 kg m^2 on every joint (an *estimate* of reflected rotor inertia; the URDFs give none; the
  same value MuJoCo Menagerie uses for the Panda and the UR5e) and kv = 40 N m s/rad, so
  h kv / armature = 0.8 < 1 at h = 0.002 s (stable explicit servo whatever the configuration).

Limits (`Robot.limits`):
  * positions: URDF ``lower``/``upper`` [rad];
  * velocities: URDF ``velocity`` attribute [rad/s] (Panda 2.175 x 4, 2.61 x 3; UR5 3.15 x 3, 3.2 x 3;
    Jaco2 0.628 x 3, 0.838 x 3);
  * accelerations [rad/s^2], symmetric:
      Panda -- 15, 7.5, 10, 12.5, 15, 20, 20: Franka's published joint acceleration limits (FCI
      documentation, "Robot and interface specifications");
      UR5 and Jaco2 -- *estimates*: v_max / 0.2 s (the rule used for the PA10), i.e. 15.75 / 16 and
      3.14 / 4.19; neither manufacturer publishes per-joint acceleration limits.

Scenes: `ARM_HOME[name]` is a configuration with the camera looking straight down from about 0.35-0.5 m;
`envs.catalog.make_scene(robot)` places the IBVS cube of `envs.ibvs` on the floor where the camera's optical
axis at that home pose meets the cube's top face (`envs.ibvs.place_cube_scene`), so the same scene and
runner work for every arm. This module knows nothing of scenes: `home_q`, `cube_under_camera` and
`make_arm_scene` are kept here only as lazy aliases of `envs.catalog.home_q`, `envs.ibvs.cube_under_camera`
and `envs.catalog.make_arm_scene`.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import sysconfig
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from envs.robots import Robot, robot_from_model
from qpjax.errors import QpjaxError

FOVY_DEG = float(np.degrees(2 * np.arctan(240.0 / 800.0)))  # f = 800 px at 480 px image height
ARMATURE = 0.1  # [kg m^2] estimate, see the module docstring
KV = 40.0  # [N m s/rad] servo gain, h kv / armature = 0.8 at h = 0.002 s
TIMESTEP = 0.002  # [s]
CAMERA_OFFSET = 0.04  # [m] camera centre beyond the flange on the tool axis


@dataclasses.dataclass(frozen=True)
class ArmSpec:
  """How to build one arm from its URDF.

  Attributes:
    name: registry name.
    urdf: path relative to the example-robot-data `robots` folder.
    flange_body: URDF link carrying the flange site.
    flange_pos: site position in that link's frame [m].
    flange_quat: site orientation (w, x, y, z) in that link's frame; the site's z axis is the tool axis.
    a_max: (n,) acceleration limits [rad/s^2] (see the module docstring for their source).
    home: (n,) home configuration [rad] (camera looking down at the floor).
    drop_links: extra links (with their subtrees) to remove besides those behind non-revolute joints.
  """

  name: str
  urdf: str
  flange_body: str
  flange_pos: tuple
  flange_quat: tuple
  a_max: tuple
  home: tuple
  drop_links: tuple = ()


_S2 = float(np.sqrt(0.5))

ARMS: dict[str, ArmSpec] = {
    # Panda: flange = panda_link8 (0.107 m beyond joint 7 along its axis), z out of the flange.
    "panda": ArmSpec(
        name="panda", urdf="panda_description/urdf/panda.urdf", flange_body="panda_link8",
        flange_pos=(0.0, 0.0, 0.0), flange_quat=(1.0, 0.0, 0.0, 0.0),
        a_max=(15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0),
        home=(0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785398)),
    # UR5: the URDF's ee_link has x along the tool axis (ROS-Industrial); the site is rotated +90 deg about
    # y so that its z = ee_link x (the tool0 convention).
    "ur5": ArmSpec(
        name="ur5", urdf="ur_description/urdf/ur5_robot.urdf", flange_body="ee_link",
        flange_pos=(0.0, 0.0, 0.0), flange_quat=(_S2, 0.0, _S2, 0.0),
        a_max=(15.75, 15.75, 15.75, 16.0, 16.0, 16.0),
        home=(0.0, -1.9, 1.9, -1.570796, -1.570796, 0.0)),
    # Kinova Jaco2 j2s6s200: the end-effector frame has z along the tool axis; fingers dropped.
    "kinova": ArmSpec(
        name="kinova", urdf="kinova_description/robots/kinova.urdf", flange_body="j2s6s200_end_effector",
        flange_pos=(0.0, 0.0, 0.0), flange_quat=(1.0, 0.0, 0.0, 0.0),
        a_max=(3.14159, 3.14159, 3.14159, 4.18879, 4.18879, 4.18879),
        home=(0.549, 3.834, 1.681, 1.895, 1.12, 2.228),
        drop_links=("j2s6s200_link_finger_1", "j2s6s200_link_finger_2")),
}

ARM_HOME = {k: v.home for k, v in ARMS.items()}


def robots_dir() -> str:
  """The example-robot-data `robots` folder ($EXAMPLE_ROBOT_DATA_DIR, else the cmeel prefix of this venv).

  Raises:
    QpjaxError: the folder does not exist.
  """
  cands = [os.environ.get("EXAMPLE_ROBOT_DATA_DIR", "")]
  for key in ("purelib", "platlib"):
    cands.append(os.path.join(sysconfig.get_paths()[key], "cmeel.prefix", "share", "example-robot-data",
                              "robots"))
  for c in cands:
    if c and os.path.isdir(c):
      return c
  raise QpjaxError(f"example-robot-data not found (tried {[c for c in cands if c]}); "
                   "install example-robot-data or set EXAMPLE_ROBOT_DATA_DIR")


def strip_urdf(text: str, drop_links=()) -> tuple[str, dict[str, dict[str, float]]]:
  """Remove meshes and non-arm parts from a URDF (text in, text out).

  Removes every <visual>, <collision>, <gazebo>, <transmission> element; drops each joint that is not
  revolute/continuous/fixed (fingers, prismatic) together with its child link subtree, and the subtrees
  rooted at `drop_links`; adds ``<mujoco><compiler fusestatic="false" balanceinertia="true"/></mujoco>``.

  Returns:
    (urdf_text, joints): joints maps each remaining revolute/continuous joint name to a dict with
    lower, upper, velocity, effort (floats; continuous joints without limits get +-inf positions).
  """
  root = ET.fromstring(text)
  for tag in ("gazebo", "transmission", "mujoco"):
    for el in root.findall(tag):
      root.remove(el)
  for link in root.findall("link"):
    for tag in ("visual", "collision"):
      for el in link.findall(tag):
        link.remove(el)
  joints = root.findall("joint")
  children: dict[str, list] = {}
  for j in joints:
    children.setdefault(j.find("parent").get("link"), []).append(j)
  drop = set(drop_links)
  for j in joints:
    if j.get("type") not in ("revolute", "continuous", "fixed"):
      drop.add(j.find("child").get("link"))
  # the closure of dropped subtrees
  stack, dropped = list(drop), set()
  while stack:
    ln = stack.pop()
    if ln in dropped:
      continue
    dropped.add(ln)
    stack.extend(j.find("child").get("link") for j in children.get(ln, []))
  for j in joints:
    if j.find("child").get("link") in dropped:
      root.remove(j)
  for link in root.findall("link"):
    if link.get("name") in dropped:
      root.remove(link)
  info: dict[str, dict[str, float]] = {}
  for j in root.findall("joint"):
    if j.get("type") in ("revolute", "continuous"):
      lim = j.find("limit")
      g = (lambda k, d: float(lim.get(k, d))) if lim is not None else (lambda k, d: float(d))
      info[j.get("name")] = dict(lower=g("lower", "-inf"), upper=g("upper", "inf"),
                                 velocity=g("velocity", "nan"), effort=g("effort", "inf"))
  ext = ET.SubElement(root, "mujoco")
  ET.SubElement(ext, "compiler", dict(fusestatic="false", balanceinertia="true", discardvisual="false",
                                      strippath="false"))
  return ET.tostring(root, encoding="unicode"), info


def arm_spec(name: str) -> tuple[mujoco.MjSpec, dict[str, dict[str, float]]]:
  """The edited `mujoco.MjSpec` of an arm (see the module docstring) and its URDF joint data.

  Raises:
    QpjaxError: unknown arm name.
  """
  if name not in ARMS:
    raise QpjaxError(f"unknown arm {name!r}; known arms: {sorted(ARMS)}")
  a = ARMS[name]
  with open(os.path.join(robots_dir(), a.urdf)) as fh:
    text, info = strip_urdf(fh.read(), a.drop_links)
  spec = mujoco.MjSpec.from_string(text)
  spec.modelname = name
  spec.option.timestep = TIMESTEP
  spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
  spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
  spec.option.gravity = [0.0, 0.0, -9.81]
  spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
  spec.visual.global_.offwidth = 1280
  spec.visual.global_.offheight = 960
  joints = [j for j in spec.joints]
  names = [j.name for j in joints]
  if sorted(names) != sorted(info):
    raise QpjaxError(f"arm {name!r}: URDF joints {sorted(info)} != MuJoCo joints {sorted(names)}")
  for j in joints:
    d = info[j.name]
    lo, hi = d["lower"], d["upper"]
    if not (np.isfinite(lo) and np.isfinite(hi)):
      lo, hi = -2 * np.pi, 2 * np.pi  # continuous joint without a <limit>: one turn each way
      d["lower"], d["upper"] = lo, hi
    j.type = mujoco.mjtJoint.mjJNT_HINGE
    j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    j.range = [lo, hi]
    j.armature = ARMATURE
    j.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
    j.actfrcrange = [-d["effort"], d["effort"]]
    j.actgravcomp = True
    act = spec.add_actuator()
    act.name = f"v_{j.name}"
    act.target = j.name
    act.trntype = mujoco.mjtTrn.mjTRN_JOINT
    act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
    gp = np.zeros(10)
    gp[0] = KV + float(np.ravel(j.damping)[0])
    act.gainprm = gp
    bp = np.zeros(10)
    bp[2] = -KV
    act.biasprm = bp
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-d["effort"], d["effort"]]
  for b in spec.bodies:
    if b.name == "world":
      continue
    b.gravcomp = 1.0
    # a thin capsule from the parent frame to this frame (rendering only)
    p = np.asarray(b.pos, float)
    par = b.parent
    if par is not None and par.name != "world" and np.linalg.norm(p) > 1e-3:
      g = par.add_geom()
      g.type = mujoco.mjtGeom.mjGEOM_CAPSULE
      g.fromto = np.concatenate([np.zeros(3), p])
      g.size = [0.03, 0, 0]
      g.contype = 0
      g.conaffinity = 0
      g.mass = 0.0
      g.rgba = [0.85, 0.85, 0.85, 1.0]
  fb = spec.body(a.flange_body)
  if fb is None:
    raise QpjaxError(f"arm {name!r}: no link {a.flange_body!r}")
  site = fb.add_site()
  site.name = "flange"
  site.pos = list(a.flange_pos)
  site.quat = list(a.flange_quat)
  site.size = [0.01, 0, 0]
  # camera: CAMERA_OFFSET along the site z; MuJoCo cameras look along -z with +y up, so the camera frame
  # is the site frame rotated by pi about its x axis (xyaxes = (1 0 0, 0 -1 0) in the site frame).
  r_site = np.zeros(9)
  mujoco.mju_quat2Mat(r_site, np.asarray(a.flange_quat, float))
  r_site = r_site.reshape(3, 3)
  cam = fb.add_camera()
  cam.name = "eye"
  cam.pos = (np.asarray(a.flange_pos) + r_site @ np.array([0.0, 0.0, CAMERA_OFFSET])).tolist()
  q_cam = np.zeros(4)
  mujoco.mju_mulQuat(q_cam, np.asarray(a.flange_quat, float), np.array([0.0, 1.0, 0.0, 0.0]))
  cam.quat = q_cam.tolist()
  cam.fovy = FOVY_DEG
  light = spec.worldbody.add_light()
  light.pos = [0.0, 0.0, 3.0]
  light.dir = [0.0, 0.0, -1.0]
  return spec, info


def load_arm(name: str) -> Robot:
  """Load one of `ARMS` as an `envs.robots.Robot` (limits as in the module docstring)."""
  spec, info = arm_spec(name)
  m = spec.compile()
  jn = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(m.njnt)]
  v_max = [info[j]["velocity"] for j in jn]
  if not np.all(np.isfinite(v_max)):
    raise QpjaxError(f"arm {name!r}: URDF lacks velocity limits for some joints: {dict(zip(jn, v_max))}")
  return robot_from_model(m, name=name, v_max=v_max, a_max=ARMS[name].a_max)


def load_panda() -> Robot:
  """Franka Emika Panda (7 dof), fingers removed."""
  return load_arm("panda")


def load_ur5() -> Robot:
  """Universal Robots UR5 (6 dof)."""
  return load_arm("ur5")


def load_kinova() -> Robot:
  """Kinova Jaco2 j2s6s200 (6 dof, spherical-free wrist), fingers removed."""
  return load_arm("kinova")


# Names that lived here when this module also placed the scene; resolved on first use (module __getattr__),
# so importing envs.arms imports neither the scene nor the catalog.
_MOVED = {"home_q": "envs.catalog", "make_arm_scene": "envs.catalog", "cube_under_camera": "envs.ibvs"}


def __getattr__(name: str):
  if name in _MOVED:
    return getattr(importlib.import_module(_MOVED[name]), name)
  raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
