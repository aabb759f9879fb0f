"""Robots: the one host boundary between MJCF files and jitted code (DESIGN.md, SPEC section 7).

A loader (`load_pa10()`, `envs.arms.load_panda()`, ...; by name `envs.catalog.load_robot(name)`) reads an
MJCF once (host side, NumPy/MuJoCo C) into a frozen `Robot` pytree:
the MJX model (traced leaves), the joint limits as a `qpjax.JointLimits`, the torque limits and the
static indices of the flange site and the eye camera. Everything downstream is pure JAX on arrays.

`kinematics(robot, q)` (jittable, differentiable) gives the flange pose, the 6 x n geometric Jacobian
(world frame; rows: linear velocity of the flange point, then angular velocity) and the camera pose in
the computer-vision convention used by `qpjax.servo` (x right, y down, z = optical axis).

PA10-7C (geometry A, docs/pa10.md sections 3-5 and 9):
  * positions: the MJCF `range` attributes (not enforced by the simulator; limited="false"):
    S1 +-177, S2 +-91, S3 +-174, E1 +-137, E2 +-255, W1 +-165, W2 +-255 deg;
  * velocities [rad/s]: 1, 1, 2, 2, 2 pi, 2 pi, 2 pi (section 4);
  * accelerations [rad/s^2]: 5, 5, 10, 10, 30, 30, 30 -- *estimates* of section 5 (velocity limit / ~0.2 s,
    below what the torque estimates allow with a 10 kg payload at full reach), symmetric;
  * torques [N m]: 265, 265, 100, 100, 18, 18, 18 -- *estimates* (section 5, motor-side values x 50).

This module imports no other `envs` module but `envs.multibody` (the kinematics). `load_robot` and `register_robot` (the catalog's) are kept here
as lazy aliases of `envs.catalog.load_robot` / `envs.catalog.register_robot` for older callers.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import multibody
from envs.multibody import Frames, ancestral_mask, point_jacobian
from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits

ASSETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")
PA10_XML = os.path.join(ASSETS, "pa10.xml")

PA10_V_MAX = (1.0, 1.0, 2.0, 2.0, 2 * np.pi, 2 * np.pi, 2 * np.pi)  # [rad/s], pa10.md section 4
PA10_A_MAX = (5.0, 5.0, 10.0, 10.0, 30.0, 30.0, 30.0)  # [rad/s^2], estimates, pa10.md section 5
PA10_TORQUE = (265.0, 265.0, 100.0, 100.0, 18.0, 18.0, 18.0)  # [N m], estimates, pa10.md section 5

# OpenCV camera frame = MuJoCo camera frame with y and z flipped (MuJoCo cameras look along -z, y up).
_CV_FROM_MJ = np.diag([1.0, -1.0, -1.0])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Robot:
  """A loaded robot.

  Attributes:
    mjx_model: the MJX model (a pytree; `body_mass`, `body_inertia`, `body_ipos`, `opt.timestep` ... are
      traced and may be replaced per episode, e.g. a payload).
    limits: joint limits (n,) from the MJCF ranges and the data sheet [rad, rad/s, rad/s^2].
    torque_limits: (n,) symmetric actuator torque limits [N m].
    mj_model: the host `mujoco.MjModel` (static).
    name: registry name (static).
    flange_site: site id of the flange (static).
    flange_body: body id the flange site is attached to (static).
    camera: camera id of the eye-in-hand camera (static), -1 if none.
    cam_body: body id carrying the camera (static).
    cam_pos_local: (3,) camera position in its body frame [m] (static tuple).
    cam_rot_local: (3, 3) rotation body <- computer-vision camera frame (static, nested tuple).
    site_pos_local: (3,) flange site position in its body frame [m] (static tuple).
    site_rot_local: (3, 3) rotation body <- site frame (static, nested tuple).
  """

  mjx_model: mjx.Model
  limits: JointLimits
  torque_limits: jax.Array
  mj_model: mujoco.MjModel = dataclasses.field(metadata=dict(static=True))
  name: str = dataclasses.field(metadata=dict(static=True))
  flange_site: int = dataclasses.field(metadata=dict(static=True))
  flange_body: int = dataclasses.field(metadata=dict(static=True))
  camera: int = dataclasses.field(metadata=dict(static=True))
  cam_body: int = dataclasses.field(metadata=dict(static=True))
  cam_pos_local: tuple = dataclasses.field(metadata=dict(static=True))
  cam_rot_local: tuple = dataclasses.field(metadata=dict(static=True))
  site_pos_local: tuple = dataclasses.field(metadata=dict(static=True))
  site_rot_local: tuple = dataclasses.field(metadata=dict(static=True))

  @property
  def n(self) -> int:
    """Number of joints (= nq = nv for these hinge-only arms)."""
    return int(self.mj_model.nv)

  @property
  def timestep(self) -> float:
    """Physics timestep of the MJCF [s] (the dynamic plant's substep)."""
    return float(self.mj_model.opt.timestep)


class Kinematics(NamedTuple):
  """Output of `kinematics` (world frame, units m and rad).

  Attributes:
    pos: (3,) flange position [m].
    rot: (3, 3) flange rotation (world <- flange), columns = flange axes; column 2 is the tool axis.
    jac: (6, n) geometric Jacobian of the flange point: rows 0-2 linear velocity [m/s per rad/s],
      rows 3-5 angular velocity, both in the world frame.
    cam_pos: (3,) camera centre [m].
    cam_rot: (3, 3) world <- camera, computer-vision convention (x right, y down, z optical axis).
    frames: the `Frames` they were computed from (for other body points: `point_jacobian`), or None
      (a hand-made `Kinematics`).
  """

  pos: jax.Array
  rot: jax.Array
  jac: jax.Array
  cam_pos: jax.Array
  cam_rot: jax.Array
  frames: Frames | None = None


def _tuple2(a) -> tuple:
  return tuple(tuple(float(x) for x in row) for row in np.asarray(a))


def robot_from_model(
    mj_model: mujoco.MjModel,
    *,
    name: str,
    v_max,
    a_max,
    flange_site: str = "flange",
    camera: str | None = "eye",
    a_min=None,
) -> Robot:
  """Build a `Robot` from a host MjModel of a hinge-only serial arm.

  Args:
    mj_model: the model; every joint a hinge, joint i drives dof i; joint ranges hold the position limits
      (the joints may be unlimited in the simulator).
    name: registry name.
    v_max, a_max, a_min: (n,) velocity [rad/s] and acceleration [rad/s^2] limits (a_min defaults to -a_max).
    flange_site: name of the tool site.
    camera: name of the eye-in-hand camera, or None.

  Raises:
    QpjaxError: unknown site/camera, joints other than one hinge per body, or limits of the wrong shape.
  """
  m = mj_model
  try:
    multibody.check_model(m)
  except QpjaxError as e:
    raise QpjaxError(f"robot {name!r}: {e}") from None
  sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, flange_site)
  if sid < 0:
    raise QpjaxError(f"robot {name!r}: no site named {flange_site!r}")
  cid, cbody = -1, 0
  cam_pos, cam_rot = (0.0, 0.0, 0.0), _tuple2(np.eye(3))
  if camera is not None:
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cid < 0:
      raise QpjaxError(f"robot {name!r}: no camera named {camera!r}")
    cbody = int(m.cam_bodyid[cid])
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, m.cam_quat[cid])
    cam_pos = tuple(float(x) for x in m.cam_pos[cid])
    cam_rot = _tuple2(mat.reshape(3, 3) @ _CV_FROM_MJ)
  smat = np.zeros(9)
  mujoco.mju_quat2Mat(smat, m.site_quat[sid])
  n = m.nv
  for fname, val in (("v_max", v_max), ("a_max", a_max)):
    if np.shape(val) != (n,):
      raise QpjaxError(f"robot {name!r}: {fname} must have shape ({n},), got {np.shape(val)}")
  limits = JointLimits(q_min=np.array(m.jnt_range[:, 0]), q_max=np.array(m.jnt_range[:, 1]),
                       v_max=np.asarray(v_max, float), a_max=np.asarray(a_max, float),
                       a_min=None if a_min is None else np.asarray(a_min, float))
  # torque limits: per joint actuatorfrcrange if limited, else the actuator forcerange, else inf.
  tau = np.full(n, np.inf)
  for i in range(n):
    if m.jnt_actfrclimited[i]:
      tau[i] = m.jnt_actfrcrange[i, 1]
  for a in range(m.nu):
    j = m.actuator_trnid[a, 0]
    if m.actuator_forcelimited[a] and not np.isfinite(tau[j]):
      tau[j] = m.actuator_forcerange[a, 1]
  return Robot(
      mjx_model=mjx.put_model(m), limits=limits, torque_limits=jnp.asarray(tau), mj_model=m, name=name,
      flange_site=int(sid), flange_body=int(m.site_bodyid[sid]), camera=int(cid), cam_body=cbody,
      cam_pos_local=cam_pos, cam_rot_local=cam_rot,
      site_pos_local=tuple(float(x) for x in m.site_pos[sid]), site_rot_local=_tuple2(smat.reshape(3, 3)))


def load_pa10() -> Robot:
  """The Mitsubishi PA10-7C, geometry A (envs/assets/pa10.xml; limits documented in this module)."""
  m = mujoco.MjModel.from_xml_path(PA10_XML)
  return robot_from_model(m, name="pa10", v_max=PA10_V_MAX, a_max=PA10_A_MAX)


def pa10_mjspec() -> mujoco.MjSpec:
  """The editable MJCF spec of the PA10 (for rendering models that add a cube, markers, a floor)."""
  return mujoco.MjSpec.from_file(PA10_XML)


def __getattr__(name: str):
  # load_robot / register_robot moved to envs.catalog (the explicit table of robots); resolved on first use.
  if name in ("load_robot", "register_robot"):
    return getattr(importlib.import_module("envs.catalog"), name)
  raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def frames(robot: Robot, q: jax.Array) -> Frames:
  """Every body's and joint's world frame at joint positions q (n,) (`envs.multibody.frames`, equal to
  `mjx.kinematics`; jittable)."""
  return multibody.frames(robot.mjx_model, q)


def kinematics(robot: Robot, q: jax.Array) -> Kinematics:
  """Flange pose, geometric Jacobian and camera pose at joint positions q (jittable, differentiable).

  Args:
    robot: a `Robot`.
    q: (n,) joint positions [rad].

  Returns:
    `Kinematics` (world frame), with the `Frames` it was built from. The Jacobian is built from the joint
    anchors and axes: J[:3, i] = axis_i x (p - anchor_i) (`point_jacobian`), J[3:, i] = axis_i (all joints are
    hinges of one serial chain ancestral to the flange; joints not ancestral to the flange body get zero
    columns).
  """
  fr = frames(robot, q)
  b = robot.flange_body
  xpos, xmat = fr.xpos[b], fr.xmat[b]
  pos = xpos + xmat @ jnp.asarray(robot.site_pos_local)
  rot = xmat @ jnp.asarray(robot.site_rot_local)
  ancestral = jnp.asarray(ancestral_mask(robot.mj_model, b))
  jac = jnp.concatenate([point_jacobian(fr, ancestral, pos), fr.xaxis.T * ancestral[None, :]], axis=0)
  cb = robot.cam_body
  cam_pos = fr.xpos[cb] + fr.xmat[cb] @ jnp.asarray(robot.cam_pos_local)
  cam_rot = fr.xmat[cb] @ jnp.asarray(robot.cam_rot_local)
  return Kinematics(pos=pos, rot=rot, jac=jac, cam_pos=cam_pos, cam_rot=cam_rot, frames=fr)


def with_payload(robot: Robot, mass: jax.Array, offset: jax.Array | float = 0.0) -> mjx.Model:
  """MJX model with a point payload rigidly attached at the flange (traced; vmappable per episode).

  The payload (mass [kg] >= 0, at `offset` [m] along the flange z axis) is merged into the flange body:
  new mass m7 + mp, centre of mass the weighted mean, diagonal inertia about the new COM by the
  parallel-axis theorem (both COMs lie on the body's z axis, so the inertia stays diagonal in the body
  frame, as body_iquat = identity for link7 of the PA10 MJCF). Gravity compensation (gravcomp = 1)
  then includes the payload: the controller is assumed to know it; the torque limits still bind.

  Args:
    robot: a `Robot` whose flange body has its inertial frame aligned with the body frame.
    mass: () payload mass [kg].
    offset: () distance of the payload from the flange origin along the flange z axis [m].

  Returns:
    a new `mjx.Model` (body_mass, body_ipos, body_inertia replaced).
  """
  m = robot.mjx_model
  b = robot.flange_body
  mass = jnp.asarray(mass, m.body_mass.dtype)
  m7 = m.body_mass[b]
  c7 = m.body_ipos[b]
  cp = jnp.asarray(robot.site_pos_local) + jnp.array([0.0, 0.0, 1.0]) * offset
  mt = m7 + mass
  com = (m7 * c7 + mass * cp) / mt

  def parallel(mm, r):
    r2 = jnp.dot(r, r)
    return mm * (r2 - r * r)  # diagonal of m (|r|^2 I - r r^T)

  inertia = m.body_inertia[b] + parallel(m7, c7 - com) + parallel(mass, cp - com)
  return m.replace(body_mass=m.body_mass.at[b].set(mt), body_ipos=m.body_ipos.at[b].set(com),
                   body_inertia=m.body_inertia.at[b].set(inertia))
