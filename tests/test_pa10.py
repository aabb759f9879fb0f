"""PA10 model and kinematics (envs/robots.py): FK vs the DH table of pa10.md section 2.2, Jacobian vs FD."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import robots
from qpjax import QpjaxError

DH = [  # (d [m], alpha [rad]) of pa10.md section 2.2, a_i = 0, theta_i = q_i
    (0.315, -np.pi / 2), (0.0, np.pi / 2), (0.450, -np.pi / 2), (0.0, np.pi / 2),
    (0.500, -np.pi / 2), (0.0, np.pi / 2), (0.080, 0.0)]


def dh_fk(q):
  t = np.eye(4)
  for qi, (d, al) in zip(q, DH):
    c, s, ca, sa = np.cos(qi), np.sin(qi), np.cos(al), np.sin(al)
    t = t @ np.array([[c, -s * ca, s * sa, 0], [s, c * ca, -c * sa, 0], [0, sa, ca, d], [0, 0, 0, 1]])
  return t


@pytest.fixture(scope="module")
def robot():
  return envs.load_pa10()


@pytest.fixture(scope="module")
def kin(robot):
  return jax.jit(lambda q: envs.kinematics(robot, q))


def random_q(robot, rng, k):
  lo, hi = np.asarray(robot.limits.q_min), np.asarray(robot.limits.q_max)
  return rng.uniform(lo, hi, size=(k, robot.n))


def test_limits_and_model(robot):
  lim = robot.limits
  np.testing.assert_allclose(np.rad2deg(lim.q_max), [177, 91, 174, 137, 255, 165, 255], atol=1e-6)
  np.testing.assert_allclose(lim.q_min, -lim.q_max)
  np.testing.assert_allclose(lim.v_max, robots.PA10_V_MAX)
  np.testing.assert_allclose(lim.a_max, robots.PA10_A_MAX)
  np.testing.assert_allclose(robot.torque_limits, robots.PA10_TORQUE)
  m = robot.mj_model
  assert not m.jnt_limited.any()
  assert m.opt.timestep == 0.002
  assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
  np.testing.assert_allclose(m.actuator_forcerange[:, 1], robots.PA10_TORQUE)
  np.testing.assert_allclose(m.body_mass[2:].sum(), 31.17, atol=0.01)  # links 1-7 (body 1 = base)
  assert robot.n == 7


def test_registry(robot):
  with pytest.raises(QpjaxError, match="pa10"):
    envs.load_robot("nope")


def test_zero_pose(kin):
  k = kin(jnp.zeros(7))
  np.testing.assert_allclose(k.pos, [0, 0, 1.345], atol=1e-12)
  np.testing.assert_allclose(k.rot, np.eye(3), atol=1e-12)
  # camera looks along the tool axis (+z), image x along flange x
  np.testing.assert_allclose(k.cam_rot, np.eye(3), atol=1e-12)
  np.testing.assert_allclose(k.cam_pos, [0, 0, 1.385], atol=1e-12)


def test_fk_vs_dh(robot, kin):
  rng = np.random.default_rng(0)
  for q in random_q(robot, rng, 20):
    t = dh_fk(q)
    k = kin(jnp.asarray(q))
    np.testing.assert_allclose(k.pos, t[:3, 3], atol=1e-6)
    np.testing.assert_allclose(k.rot, t[:3, :3], atol=1e-6)


def test_fk_vs_mujoco_c(robot, kin):
  m = robot.mj_model
  d = mujoco.MjData(m)
  for q in random_q(robot, np.random.default_rng(1), 5):
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    k = kin(jnp.asarray(q))
    np.testing.assert_allclose(k.pos, d.site_xpos[robot.flange_site], atol=1e-10)
    np.testing.assert_allclose(k.cam_pos, d.cam_xpos[robot.camera], atol=1e-10)
    np.testing.assert_allclose(k.cam_rot, d.cam_xmat[robot.camera].reshape(3, 3) @ np.diag([1, -1, -1]),
                               atol=1e-10)
    jp, jr = np.zeros((3, 7)), np.zeros((3, 7))
    mujoco.mj_jacSite(m, d, jp, jr, robot.flange_site)
    np.testing.assert_allclose(k.jac, np.vstack([jp, jr]), atol=1e-10)


def _rotvec_of(r):
  """Axis-angle vector of a small rotation matrix (first order)."""
  return 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])


def test_jacobian_vs_fd(robot, kin):
  eps = 1e-6
  for q in random_q(robot, np.random.default_rng(2), 5):
    k = kin(jnp.asarray(q))
    for i in range(7):
      dq = np.zeros(7)
      dq[i] = eps
      kp, km = kin(jnp.asarray(q + dq)), kin(jnp.asarray(q - dq))
      np.testing.assert_allclose(k.jac[:3, i], (kp.pos - km.pos) / (2 * eps), atol=1e-7)
      w = _rotvec_of(np.asarray(kp.rot) @ np.asarray(km.rot).T) / (2 * eps)
      np.testing.assert_allclose(k.jac[3:, i], w, atol=1e-7)


def test_kinematics_differentiable(robot):
  f = jax.jit(jax.jacfwd(lambda q: envs.kinematics(robot, q).pos))
  q = jnp.asarray(random_q(robot, np.random.default_rng(3), 1)[0])
  np.testing.assert_allclose(f(q), envs.kinematics(robot, q).jac[:3], atol=1e-10)


def test_payload_inertia(robot):
  m = envs.with_payload(robot, 10.0, 0.0)
  b = robot.flange_body
  assert np.isclose(m.body_mass[b], 10.24)
  com = np.asarray(m.body_ipos[b])
  np.testing.assert_allclose(com, [0, 0, 0.24 * -0.0305 / 10.24], atol=1e-12)
  m0 = envs.with_payload(robot, 0.0)
  np.testing.assert_allclose(m0.body_inertia[b], robot.mjx_model.body_inertia[b], atol=1e-15)
