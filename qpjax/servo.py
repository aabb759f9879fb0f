r"""Visual-servoing task maths: pinhole projection, interaction matrix, IBVS and PBVS tasks (SPEC section 5).

Pure JAX (no MuJoCo). Frames and conventions:

* Camera frame (computer-vision convention): x right, y down, z = optical axis. A point with
  camera-frame coordinates (X, Y, Z), Z > 0, projects to pixel coordinates measured from the principal
  point (the image centre): :math:`u = f X / Z,\ v = f Y / Z` (f in pixels, fx = fy).
* Camera twist (v, w): linear velocity of the camera centre and angular velocity, both expressed in the
  camera frame, [m/s] and [rad/s].
* Robot: geometric Jacobian J (6, n) of the flange point, rows linear then angular, world (base) frame.

The IBVS task (paper eq. 37/38) is :math:`A = L_s V J` (m x n) and :math:`b = -\lambda (s - s^*)`
(`ibvs_task`, the composite image Jacobian); through the velocity-screw interface it is
:math:`A = V J` (6 x n) and :math:`b = -\lambda L_s^+ (s - s^*)` (`ibvs_screw_task`).

References:
  L.-P. Ellekilde, P. Favrholdt, M. Paulin, H. G. Petersen, "Robust control for high-speed visual
  servoing applications", Int. J. Adv. Robotic Systems 4(3), 2007.
  F. Chaumette, S. Hutchinson, "Visual servo control, part I", IEEE RAM 13(4), 2006 (ViSP's form of L).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qpjax.numerics import safe_div


def world_to_camera(p_world: jax.Array, cam_pos: jax.Array, cam_rot: jax.Array) -> jax.Array:
  """Camera-frame coordinates of world points.

  Args:
    p_world: (..., 3) points [m], world frame.
    cam_pos: (3,) camera centre [m], world frame.
    cam_rot: (3, 3) rotation world <- camera (columns = camera axes in the world).

  Returns:
    (..., 3) camera-frame coordinates R^T (p - c) [m].
  """
  return (jnp.asarray(p_world) - cam_pos) @ cam_rot


def project(p_cam: jax.Array, f) -> tuple[jax.Array, jax.Array]:
  """Pinhole projection (SPEC section 5): u = f X/Z, v = f Y/Z.

  Args:
    p_cam: (..., 3) camera-frame points [m].
    f: focal length [px] (scalar or broadcastable).

  Returns:
    uv: (..., 2) pixel coordinates from the principal point [px]; 0 where Z == 0 (no division by zero;
      callers check Z > 0).
    Z: (...,) depths [m].
  """
  p_cam = jnp.asarray(p_cam)
  Z = p_cam[..., 2]
  uv = jnp.stack([safe_div(f * p_cam[..., 0], Z), safe_div(f * p_cam[..., 1], Z)], axis=-1)
  return uv, Z


def interaction_matrix(u, v, Z, f) -> jax.Array:
  r"""Point-feature interaction matrix in pixels (SPEC section 5, the paper's eq. 38).

  .. math::
     L = \begin{bmatrix} -f/Z & 0 & u/Z & uv/f & -(f^2+u^2)/f & v \\
                          0 & -f/Z & v/Z & (f^2+v^2)/f & -uv/f & -u \end{bmatrix}

  so that :math:`(\dot u, \dot v) = L (v_c, \omega_c)` for a static point and a camera moving with the
  twist (v_c, w_c) expressed in the camera frame. Equal to f times ViSP's normalised-coordinate matrix at
  x = u/f, y = v/f.

  Args:
    u, v: pixel coordinates from the principal point [px] (scalars).
    Z: depth (estimate) [m], > 0.
    f: focal length (estimate) [px].

  Returns:
    (2, 6) matrix [px/s per m/s and per rad/s].
  """
  iz = safe_div(1.0, Z)
  row_u = jnp.stack([-f * iz, jnp.zeros_like(u * iz), u * iz, u * v / f, -(f * f + u * u) / f, v])
  row_v = jnp.stack([jnp.zeros_like(u * iz), -f * iz, v * iz, (f * f + v * v) / f, -u * v / f, -u])
  return jnp.stack([row_u, row_v])


def stacked_interaction(uv: jax.Array, Z: jax.Array, f) -> jax.Array:
  """Interaction matrix of k point features, stacked (u1, v1, u2, v2, ...).

  Args:
    uv: (k, 2) pixel coordinates [px].
    Z: (k,) depths [m].
    f: focal length [px].

  Returns:
    (2k, 6) matrix.
  """
  Ls = jax.vmap(interaction_matrix, in_axes=(0, 0, 0, None))(uv[:, 0], uv[:, 1], Z, f)
  return Ls.reshape(-1, 6)


def skew(r: jax.Array) -> jax.Array:
  """(3, 3) matrix [r]_x with [r]_x a = r x a."""
  z = jnp.zeros_like(r[0])
  return jnp.array([[z, -r[2], r[1]], [r[2], z, -r[0]], [-r[1], r[0], z]])


def twist_transform(cam_rot: jax.Array, r: jax.Array) -> jax.Array:
  r"""Twist transform V (6, 6) from the flange twist (world frame) to the camera twist (camera frame).

  With the flange point moving at v_e and the body rotating at w (world frame), the camera centre at
  offset r = c - p_e moves at v_e + w x r. In the camera frame:

  .. math:: V = \begin{bmatrix} R^T & -R^T [r]_\times \\ 0 & R^T \end{bmatrix}

  Args:
    cam_rot: (3, 3) world <- camera rotation.
    r: (3,) camera centre minus flange point [m], world frame.
  """
  rt = cam_rot.T
  top = jnp.concatenate([rt, -rt @ skew(r)], axis=1)
  bot = jnp.concatenate([jnp.zeros_like(rt), rt], axis=1)
  return jnp.concatenate([top, bot], axis=0)


def ibvs_task(s: jax.Array, s_star: jax.Array, Z: jax.Array, f, J: jax.Array, cam_rot: jax.Array,
              cam_pos: jax.Array, ee_pos: jax.Array, lam=1.0) -> tuple[jax.Array, jax.Array]:
  r"""IBVS task of k point features (SPEC section 5, paper eq. 37).

  :math:`A = L_s(s, \hat Z, \hat f)\, V\, J`, :math:`b = -\lambda (s - s^*)`.

  Args:
    s: (2k,) measured features (u1, v1, ...) [px].
    s_star: (2k,) target features [px].
    Z: (k,) depth estimates [m].
    f: focal-length estimate [px] used in L.
    J: (6, n) flange Jacobian (world frame).
    cam_rot: (3, 3) world <- camera; cam_pos (3,), ee_pos (3,) [m], world frame.
    lam: gain lambda [1/s].

  Returns:
    A: (2k, n) image Jacobian [px/rad]; b: (2k,) desired feature velocity [px/s].
  """
  L = stacked_interaction(s.reshape(-1, 2), Z, f)
  V = twist_transform(cam_rot, cam_pos - ee_pos)
  A = L @ V @ J
  b = -lam * (s - s_star)
  return A, b


def camera_screw(s: jax.Array, s_star: jax.Array, Z: jax.Array, f, lam=1.0) -> jax.Array:
  r"""Desired camera screw of IBVS, :math:`v^* = -\lambda L_s^+ (s - s^*)` (SPEC section 5, interface (b)).

  The least-norm camera twist (6,) (camera frame, linear [m/s] then angular [rad/s]; the norm mixes the
  two units, as the classical two-stage law does) whose image velocity is closest to
  :math:`-\lambda (s - s^*)`; with k >= 3 points in general position L_s has full column rank and v* is
  the least-squares twist.

  Args:
    s: (2k,) measured features [px]; s_star: (2k,) target features [px].
    Z: (k,) depth estimates [m]; f: focal-length estimate [px]; lam: gain [1/s].
  """
  L = stacked_interaction(s.reshape(-1, 2), Z, f)
  return -lam * (jnp.linalg.pinv(L) @ (s - s_star))


def ibvs_screw_task(s: jax.Array, s_star: jax.Array, Z: jax.Array, f, J: jax.Array, cam_rot: jax.Array,
                    cam_pos: jax.Array, ee_pos: jax.Array, lam=1.0) -> tuple[jax.Array, jax.Array]:
  r"""IBVS through the velocity-screw interface (SPEC section 5 (b); the paper's section 1 and 2).

  The servoing loop computes the desired camera screw :math:`v^* = -\lambda L_s^+ e` (`camera_screw`)
  and hands it to the robot controller, whose task is then the 6 x n camera Jacobian:
  :math:`A = V J`, :math:`b = v^*` (camera frame, `twist_transform`). Compared with the composite
  image Jacobian of `ibvs_task` (A = L_s V J, 2k x n), the least-norm screw fixes all six camera
  velocities, so a 7-joint arm keeps a single redundant degree of freedom (its self-motion) for the
  avoidance mechanisms instead of 7 - 2k.

  Args: as `ibvs_task`.

  Returns:
    A: (6, n) camera Jacobian [m/s, rad/s per rad/s]; b: (6,) desired camera twist.
  """
  V = twist_transform(cam_rot, cam_pos - ee_pos)
  return V @ J, camera_screw(s, s_star, Z, f, lam)


def pbvs_task(pos: jax.Array, rot: jax.Array, J: jax.Array, p_target: jax.Array, lam=1.0,
              v_target: jax.Array | None = None, approach=(0.0, 0.0, -1.0)) -> tuple[jax.Array, jax.Array]:
  r"""PBVS task of the RoboCatcher (SPEC sections 5 and 8.4): 5 rows, roll about the approach axis free.

  Rows 0-2 (translation): :math:`A = J_{v}`, :math:`b = v^* + \lambda (p^* - p)`.
  Rows 3-4 (orientation): the tool axis a = R e_z must point along a* (default -z world, straight down).
  :math:`\dot a = \omega \times a`, so :math:`\omega^* = \lambda\, a \times a^*` turns a toward a*; with a*
  vertical, a x a* has no z component and the free roll is the rotation about world z. The rows are the
  world x and y angular velocities: :math:`A = J_{\omega, xy}`, :math:`b = \lambda (a \times a^*)_{xy}`.

  Args:
    pos: (3,) tool position [m]; rot: (3, 3) world <- tool; J: (6, n) tool Jacobian (world frame).
    p_target: (3,) desired tool position [m] (e.g. a point above the car).
    lam: gain [1/s].
    v_target: optional (3,) feed-forward target velocity [m/s].
    approach: desired tool axis a* (world); must be +-z for the roll to be exactly free (default -z).

  Returns:
    A: (5, n); b: (5,).
  """
  a = rot[:, 2]
  a_star = jnp.asarray(approach, dtype=rot.dtype)
  bv = lam * (p_target - pos)
  if v_target is not None:
    bv = bv + v_target
  bw = lam * jnp.cross(a, a_star)[:2]
  A = jnp.concatenate([J[:3], J[3:5]], axis=0)
  return A, jnp.concatenate([bv, bw])


def in_image(uv: jax.Array, Z: jax.Array, width: float, height: float) -> jax.Array:
  """(k,) bool: the point is in front of the camera and inside the width x height image [px]."""
  return (Z > 0) & (jnp.abs(uv[..., 0]) <= width / 2) & (jnp.abs(uv[..., 1]) <= height / 2)
