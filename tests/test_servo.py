"""qpjax.servo (SPEC section 5): projection, interaction matrix, twist transform, IBVS/PBVS tasks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from qpjax import servo

F = 800.0


def _cam_state(p_world, c, R, f=F):
  uv, Z = servo.project(servo.world_to_camera(p_world, c, R), f)
  return uv.reshape(-1), Z


def test_project_pinhole():
  uv, Z = servo.project(jnp.array([[0.1, -0.05, 2.0]]), F)
  np.testing.assert_allclose(uv, [[40.0, -20.0]])
  np.testing.assert_allclose(Z, [2.0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_interaction_matrix_vs_fd(seed):
  rng = np.random.default_rng(seed)
  R = Rotation.random(random_state=seed).as_matrix()
  c = rng.normal(size=3)
  pc = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.5, 2.0)])
  P = c + R @ pc  # a static world point in front of the camera
  uv, Z = servo.project(pc[None], F)
  L = servo.interaction_matrix(uv[0, 0], uv[0, 1], Z[0], F)
  twist = rng.normal(size=6)  # camera frame (v, w)
  eps = 1e-6

  def s_at(t):
    Rt = R @ Rotation.from_rotvec(twist[3:] * t).as_matrix()
    ct = c + R @ twist[:3] * t
    return np.asarray(_cam_state(P[None], ct, Rt)[0])

  fd = (s_at(eps) - s_at(-eps)) / (2 * eps)
  np.testing.assert_allclose(L @ twist, fd, rtol=1e-5, atol=1e-4)


def test_visp_normalised_form():
  u, v, Z = 123.0, -45.0, 0.7
  x, y = u / F, v / F
  visp = np.array([[-1 / Z, 0, x / Z, x * y, -(1 + x * x), y], [0, -1 / Z, y / Z, 1 + y * y, -x * y, -x]])
  np.testing.assert_allclose(servo.interaction_matrix(u, v, Z, F), F * visp, rtol=1e-12)


def test_stacked_and_jit():
  uv = jnp.array([[10.0, 20.0], [-30.0, 5.0]])
  Z = jnp.array([1.0, 2.0])
  Ls = jax.jit(servo.stacked_interaction)(uv, Z, F)
  assert Ls.shape == (4, 6)
  np.testing.assert_allclose(Ls[2:], servo.interaction_matrix(-30.0, 5.0, 2.0, F))


def test_twist_transform():
  rng = np.random.default_rng(5)
  R = Rotation.random(random_state=5).as_matrix()
  r = rng.normal(size=3)
  v, w = rng.normal(size=3), rng.normal(size=3)
  out = servo.twist_transform(jnp.asarray(R), jnp.asarray(r)) @ np.concatenate([v, w])
  np.testing.assert_allclose(out[:3], R.T @ (v + np.cross(w, r)), atol=1e-12)
  np.testing.assert_allclose(out[3:], R.T @ w, atol=1e-12)


def test_pbvs_task_shapes_and_sign():
  J = jnp.eye(6)[:, :6]
  rot = jnp.asarray(Rotation.from_rotvec([0.1, 0.0, 0.0]).as_matrix() @ np.diag([1, -1, -1]))
  A, b = servo.pbvs_task(jnp.zeros(3), rot, J, jnp.array([0.1, 0.0, 0.0]), lam=2.0)
  assert A.shape == (5, 6) and b.shape == (5,)
  np.testing.assert_allclose(b[:3], [0.2, 0, 0])
  # tool tilted by +0.1 rad about x: the correction turns it back (negative omega_x)
  assert b[3] < 0 and abs(b[4]) < 1e-12


def test_in_image():
  uv = jnp.array([[0.0, 0.0], [330.0, 0.0], [0.0, -239.0]])
  np.testing.assert_array_equal(servo.in_image(uv, jnp.array([1.0, 1.0, -1.0]), 640, 480), [True, False, False])


def test_ibvs_task_vs_fd_on_pa10():
  """A qd equals the finite-difference feature velocity of the PA10's eye camera (true depth and f)."""
  import envs
  robot = envs.load_pa10()
  pts = jnp.array([[0.5, 0.02, 0.4], [0.55, -0.03, 0.4]])
  q0 = jnp.array([0.0, 0.6, 0.0, 1.2, 0.0, 1.3, 0.0])

  @jax.jit
  def feats(q):
    k = envs.kinematics(robot, q)
    uv, Z = servo.project(servo.world_to_camera(pts, k.cam_pos, k.cam_rot), F)
    return uv.reshape(-1), Z, k

  s, Z, k = feats(q0)
  assert np.all(Z > 0)
  A, b = servo.ibvs_task(s, s, Z, F, k.jac, k.cam_rot, k.cam_pos, k.pos, lam=1.0)
  assert A.shape == (4, 7)
  np.testing.assert_allclose(b, 0.0)
  qd = jnp.asarray(np.random.default_rng(0).normal(size=7))
  eps = 1e-6
  fd = (feats(q0 + eps * qd)[0] - feats(q0 - eps * qd)[0]) / (2 * eps)
  np.testing.assert_allclose(A @ qd, fd, rtol=1e-5, atol=1e-3)


def test_pbvs_robocatcher_on_pa10():
  """PBVS rows: A qd matches FD of (position, tool-axis x/y rates); a few pinv steps reduce the error."""
  from envs import robocatcher
  sc = robocatcher.make_robocatcher_scene(omega=0.0, phase=2.0)  # a reachable point of the circle
  q0 = jnp.array([0.0, 0.5, 0.0, 1.4, 0.0, 1.0, 0.0])

  @jax.jit
  def step(q):
    A, b = robocatcher.task(sc, q, 0.0)
    return q + 0.05 * jnp.linalg.pinv(A) @ b, A, b

  import envs
  _, A, b = step(q0)
  assert A.shape == (5, 7)
  qd = jnp.asarray(np.random.default_rng(1).normal(size=7))
  eps = 1e-6
  kp, km = envs.kinematics(sc.robot, q0 + eps * qd), envs.kinematics(sc.robot, q0 - eps * qd)
  np.testing.assert_allclose(A[:3] @ qd, (kp.pos - km.pos) / (2 * eps), atol=1e-6)
  # angular rows = world x/y angular velocity; check via the tool-axis rate a_dot = w x a
  k0 = envs.kinematics(sc.robot, q0)
  w = k0.jac[3:] @ qd
  np.testing.assert_allclose(A[3:] @ qd, w[:2], atol=1e-12)
  np.testing.assert_allclose(jnp.cross(w, k0.rot[:, 2]), (kp.rot[:, 2] - km.rot[:, 2]) / (2 * eps), atol=1e-6)
  err0 = float(robocatcher.tracking_error(sc, q0, 0.0))
  q = q0
  for _ in range(20):
    q = step(q)[0]
  assert float(robocatcher.tracking_error(sc, q, 0.0)) < 0.5 * err0
  assert float(envs.kinematics(sc.robot, q).rot[2, 2]) < -0.99  # approach axis down


def test_ibvs_screw_task():
  """Screw interface (SPEC section 5 (b)): the least-norm camera screw realises -lam e in the image; its joint
  solution is also an exact solution of the composite image task; envs.ibvs.task dispatches on the scene."""
  from envs import ibvs
  from envs.robots import Kinematics
  rng = np.random.default_rng(3)
  R = jnp.asarray(Rotation.random(random_state=3).as_matrix())
  cam_pos, ee_pos = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=3))
  J = jnp.asarray(rng.normal(size=(6, 7)))
  s = jnp.array([40.0, -25.0, -60.0, 80.0])
  s_star = jnp.array([10.0, 5.0, -30.0, 20.0])
  Z = jnp.array([0.5, 0.6])
  A, b = servo.ibvs_screw_task(s, s_star, Z, F, J, R, cam_pos, ee_pos, lam=2.0)
  assert A.shape == (6, 7) and b.shape == (6,)
  L = servo.stacked_interaction(s.reshape(-1, 2), Z, F)
  np.testing.assert_allclose(L @ b, -2.0 * (s - s_star), rtol=1e-10, atol=1e-8)
  np.testing.assert_allclose(A, servo.twist_transform(R, cam_pos - ee_pos) @ J, atol=1e-12)
  np.testing.assert_allclose(b, servo.camera_screw(s, s_star, Z, F, 2.0), atol=1e-12)
  qd = jnp.linalg.pinv(A) @ b
  Ai, bi = servo.ibvs_task(s, s_star, Z, F, J, R, cam_pos, ee_pos, lam=2.0)
  np.testing.assert_allclose(Ai @ qd, bi, rtol=1e-9, atol=1e-7)
  # least norm among all screws with that image velocity: orthogonal to the null space of L
  N = np.linalg.svd(np.asarray(L))[2][4:]
  np.testing.assert_allclose(N @ np.asarray(b), 0.0, atol=1e-9)
  obs = ibvs.Observation(s=s, Z=Z, kin=Kinematics(pos=ee_pos, rot=R, jac=J, cam_pos=cam_pos, cam_rot=R))
  for interface, (A_want, b_want) in (("image", (Ai, bi)), ("screw", (A, b))):
    sc = ibvs.make_ibvs_scene(f=F, lam=2.0, interface=interface)
    A_got, b_got = ibvs.task(sc, obs, s_star)
    np.testing.assert_allclose(A_got, A_want, atol=1e-12)
    np.testing.assert_allclose(b_got, b_want, atol=1e-12)
  assert ibvs.make_ibvs_scene().interface == "image"
  with pytest.raises(ValueError, match="interface"):
    ibvs.make_ibvs_scene(interface="joint")
