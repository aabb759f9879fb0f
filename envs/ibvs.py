"""The IBVS cube scene (SPEC sections 5 and 8.1-8.3): the PA10's eye camera servoing two cube corners.

A small cube (default 5 cm, resting on the floor 0.65 m in front of the base) is watched by the
eye-in-hand camera; the features are the pixel coordinates s = (u1, v1, u2, v2) of two diagonal corners
of its top face (pinhole, f = 800 px, 640 x 480, principal point at the centre). The task for the
controllers is, with the scene's `interface` (SPEC section 5):

* "image" (default): the composite image Jacobian A = L_s V J (4 x 7), b = -lambda (s - s*)
  (`qpjax.servo.ibvs_task`);
* "screw": the velocity-screw interface of the paper's introduction: the servoing loop computes the camera
  screw v* = -lambda L_s^+ (s - s*) and the controller gets A = V J (6 x 7, camera frame), b = v*
  (`qpjax.servo.ibvs_screw_task`).

Placement: `HOME_Q` is the PA10's home pose (the one definition), looking straight down at the default cube
`CUBE_CENTER`; for other robots `place_cube_scene(robot, q)` puts the cube on the floor under the camera at a
given pose (`cube_under_camera`). Which robot has which home pose is `envs.catalog`'s table.

Everything taking `q` is jittable; `make_ibvs_scene`, `target_features` and `validate` check concrete
inputs and raise `qpjax.QpjaxError` naming the field.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.robots import Kinematics, Robot, kinematics, load_pa10
from qpjax import servo
from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits

# The PA10's home pose, looking straight down at the default cube from about 0.4 m (camera at x ~ 0.65 m;
# 1.6 mm off the cube's centre). Defined here only: envs.catalog, envs.sampling and experiments/ refer to it.
HOME_Q = (0.0, 0.4, 0.0, 1.5, 0.0, 1.24159265, 0.0)
CUBE_CENTER = (0.65, 0.0, 0.025)  # [m] the default cube (5 cm, resting on the floor in front of the PA10)
INTERFACES = ("image", "screw")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class IbvsScene:
  """The cube scene.

  Attributes:
    robot: the `Robot` carrying the eye camera.
    corners: (k, 3) world positions of the tracked points [m] (k = 2 by default).
    cube_center: (3,) [m]; cube_size: () edge [m].
    f: () true focal length [px].
    lam: () default IBVS gain lambda [1/s].
    width, height: image size [px] (static).
    interface: "image" (composite image Jacobian) or "screw" (camera velocity screw) (static; see the
      module docstring).
  """

  robot: Robot
  corners: jax.Array
  cube_center: jax.Array
  cube_size: jax.Array
  f: jax.Array
  lam: jax.Array
  width: int = dataclasses.field(default=640, metadata=dict(static=True))
  height: int = dataclasses.field(default=480, metadata=dict(static=True))
  interface: str = dataclasses.field(default="image", metadata=dict(static=True))

  @property
  def m(self) -> int:
    """Number of feature coordinates (2 k)."""
    return 2 * self.corners.shape[0]


class Observation(NamedTuple):
  """What the camera sees at q: s (2k,) [px], Z (k,) true depths [m], kin the robot's `Kinematics`."""

  s: jax.Array
  Z: jax.Array
  kin: Kinematics


def cube_corners(center, size) -> np.ndarray:
  """(8, 3) corners of an axis-aligned cube; index = 4 * (z top) + 2 * (y +) + (x +)."""
  c, h = np.asarray(center, float), 0.5 * float(size)
  return np.array([c + h * np.array([2 * (i & 1) - 1, 2 * ((i >> 1) & 1) - 1, 2 * ((i >> 2) & 1) - 1])
                   for i in range(8)])


def make_ibvs_scene(robot: Robot | None = None, *, cube_center=CUBE_CENTER, cube_size=0.05,
                    corners=(4, 7), f=800.0, width=640, height=480, lam=1.0,
                    interface: str = "image") -> IbvsScene:
  """Build the scene (host side).

  Args:
    robot: defaults to `load_pa10()`.
    cube_center: (3,) [m]; cube_size: edge [m] > 0.
    corners: indices into `cube_corners` of the tracked points (default: two diagonal top corners).
    f: focal length [px] > 0; width, height: image size [px]; lam: IBVS gain [1/s] > 0.
    interface: one of `INTERFACES`: "image" (A = L_s V J) or "screw" (A = V J, b = -lam L_s^+ e).

  Raises:
    QpjaxError: non-positive size, focal length, gain or image size; bad corner indices; unknown interface.
  """
  if interface not in INTERFACES:
    raise QpjaxError(f"make_ibvs_scene: interface must be one of {INTERFACES}, got {interface!r}")
  robot = load_pa10() if robot is None else robot
  for name, val in (("cube_size", cube_size), ("f", f), ("lam", lam), ("width", width), ("height", height)):
    if not np.isfinite(val) or val <= 0:
      raise QpjaxError(f"make_ibvs_scene: {name} must be positive and finite, got {val!r}")
  if np.shape(cube_center) != (3,):
    raise QpjaxError(f"make_ibvs_scene: cube_center must have shape (3,), got {np.shape(cube_center)}")
  idx = np.asarray(corners)
  if idx.ndim != 1 or idx.size < 1 or np.any((idx < 0) | (idx > 7)):
    raise QpjaxError(f"make_ibvs_scene: corners must be indices in 0..7, got {corners!r}")
  pts = cube_corners(cube_center, cube_size)[idx]
  return IbvsScene(robot=robot, corners=jnp.asarray(pts), cube_center=jnp.asarray(cube_center, float),
                   cube_size=jnp.asarray(float(cube_size)), f=jnp.asarray(float(f)), lam=jnp.asarray(float(lam)),
                   width=int(width), height=int(height), interface=str(interface))


def cube_under_camera(robot: Robot, q, cube_size: float = 0.05) -> np.ndarray:
  """Cube centre (3,) [m] on the floor (z = 0) whose top-face centre lies on the optical axis at q (host side).

  Raises:
    QpjaxError: the camera does not look down at the cube's top face from above.
  """
  m = robot.mj_model
  d = mujoco.MjData(m)
  d.qpos[:] = np.asarray(q, float)
  mujoco.mj_kinematics(m, d)
  mujoco.mj_camlight(m, d)
  c = np.array(d.cam_xpos[robot.camera])
  axis = -d.cam_xmat[robot.camera].reshape(3, 3)[:, 2]  # MuJoCo cameras look along their -z
  if axis[2] > -0.2 or c[2] <= cube_size + 0.05:
    raise QpjaxError(f"robot {robot.name!r}: the camera at q does not look down at the floor "
                     f"(camera z = {c[2]:.3f} m, optical axis {axis.round(3).tolist()})")
  t = (cube_size - c[2]) / axis[2]
  top = c + t * axis
  return np.array([top[0], top[1], 0.5 * cube_size])


def place_cube_scene(robot: Robot, q, *, cube_size: float = 0.05, **kw) -> IbvsScene:
  """The cube scene for any robot, the cube placed under the camera at the (n,) configuration q (host side).

  Args:
    robot: a `Robot` with an eye camera.
    q: (n,) configuration [rad] whose camera looks down at the floor (e.g. `envs.catalog.home_q(robot)`).
    cube_size: cube edge [m].
    **kw: passed to `make_ibvs_scene` (f, width, height, lam, corners, interface).

  Raises:
    QpjaxError: the camera at q does not look down at the floor (`cube_under_camera`), bad scene fields.
  """
  center = cube_under_camera(robot, q, cube_size)
  return make_ibvs_scene(robot, cube_center=tuple(center.tolist()), cube_size=cube_size, **kw)


def observe(scene: IbvsScene, q: jax.Array, f=None) -> Observation:
  """Features and true depths at q (jittable). `f` overrides the scene's focal length [px]."""
  kin = kinematics(scene.robot, q)
  pc = servo.world_to_camera(scene.corners, kin.cam_pos, kin.cam_rot)
  uv, Z = servo.project(pc, scene.f if f is None else f)
  return Observation(s=uv.reshape(-1), Z=Z, kin=kin)


def task(scene: IbvsScene, obs: Observation, s_star: jax.Array, *, s=None, Z_est=None, f_est=None,
         lam=None) -> tuple[jax.Array, jax.Array]:
  """IBVS task (A, b) for an observation (jittable; SPEC section 5): A (m, n), b (m,) with the scene's
  "image" interface, A (6, n), b (6,) (camera screw) with "screw".

  Args:
    scene: the scene.
    obs: `observe(scene, q)` (gives the robot Jacobian and the camera pose).
    s_star: (m,) target features [px].
    s: measured features [px] (default obs.s; pass noisy or delayed ones here).
    Z_est: (k,) depth estimates [m] (default: the true depths obs.Z).
    f_est: focal-length estimate [px] (default: the true f).
    lam: gain [1/s] (default scene.lam).
  """
  k = obs.kin
  fn = servo.ibvs_screw_task if scene.interface == "screw" else servo.ibvs_task
  return fn(obs.s if s is None else s, s_star, obs.Z if Z_est is None else Z_est,
                         scene.f if f_est is None else f_est, k.jac, k.cam_rot, k.cam_pos, k.pos,
                         scene.lam if lam is None else lam)


def ibvs_task_at(scene: IbvsScene, q: jax.Array, s_star: jax.Array, **kw):
  """Convenience: `task(scene, observe(scene, q), s_star, **kw)` (jittable)."""
  return task(scene, observe(scene, q), s_star, **kw)


_observe_jit = jax.jit(observe)


def validate(scene: IbvsScene, q, *, h=None, limits: JointLimits | None = None, name: str = "q") -> None:
  """Check a concrete configuration (and optionally a period and limits) before an episode.

  Raises:
    QpjaxError: q of the wrong shape or non-finite; a tracked point at or behind the camera (Z <= 0);
      h not positive; limits of another joint count than the robot.
  """
  n = scene.robot.n
  qa = np.asarray(q, float)
  if qa.shape != (n,):
    raise QpjaxError(f"{name} must have shape ({n},), got {qa.shape}")
  if not np.all(np.isfinite(qa)):
    raise QpjaxError(f"{name} must be finite, got {qa.tolist()}")
  Z = np.asarray(_observe_jit(scene, jnp.asarray(qa)).Z)
  if np.any(Z <= 0):
    raise QpjaxError(f"{name}: the camera is behind the target (depths Z = {Z.tolist()} m must be > 0)")
  if h is not None:
    ha = np.asarray(h, float)
    if not np.all(np.isfinite(ha)) or np.any(ha <= 0):
      raise QpjaxError(f"control period h must be positive and finite, got {h!r}")
  if limits is not None:
    for fname in ("q_min", "q_max", "v_max", "a_max", "a_min"):
      shp = np.shape(getattr(limits, fname))
      if shp != (n,):
        raise QpjaxError(f"limits.{fname} must have shape ({n},) for robot {scene.robot.name!r}, got {shp}")


def target_features(scene: IbvsScene, q_target) -> jax.Array:
  """Target features s* (m,) [px] seen from a target configuration (validated: Z > 0)."""
  validate(scene, q_target, name="q_target")
  return _observe_jit(scene, jnp.asarray(q_target, float)).s
