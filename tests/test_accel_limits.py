"""qpjax.accel_limits: the torque-feasible acceleration box is never looser than the torque limits allow.

M and c come from MuJoCo C (mj_forward, mj_fullM) for the PA10 at random states; the box is computed by
the pure-JAX module; every corner's required torque M a + c must lie within the actuator limits.
"""

import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import dynamics
from envs.robots import load_pa10
from qpjax import JointLimits, QpjaxError, velocity_bounds
from qpjax.accel_limits import box_torque_range, torque_accel_box, with_accel_limits

N_STATES = 25
CORNERS = np.array(list(itertools.product((0, 1), repeat=7)))  # (128, 7)


@pytest.fixture(scope="module")
def robot():
  return load_pa10()


def c_terms(m, q, qd, payload_model=None):
  """M and c = qfrc_bias - qfrc_passive with MuJoCo C; also qfrc for a check of the dynamics."""
  d = mujoco.MjData(m)
  d.qpos[:] = q
  d.qvel[:] = qd
  mujoco.mj_forward(m, d)
  M = np.zeros((m.nv, m.nv))
  mujoco.mj_fullM(m, d, M)
  return M, d.qfrc_bias - d.qfrc_passive, d


@pytest.fixture(scope="module")
def states(robot):
  rng = np.random.default_rng(0)
  lim = robot.limits
  out = []
  for _ in range(N_STATES):
    q = rng.uniform(np.asarray(lim.q_min), np.asarray(lim.q_max))
    qd = rng.uniform(-1.0, 1.0, 7) * np.asarray(lim.v_max)
    M, c, _ = c_terms(robot.mj_model, q, qd)
    out.append((q, qd, M, c))
  return out


box_jit = jax.jit(jax.vmap(torque_accel_box, in_axes=(0, 0, None)))


def test_corners_within_torque_limits(robot, states):
  tau = np.asarray(robot.torque_limits)
  Ms = np.stack([s[2] for s in states])
  cs = np.stack([s[3] for s in states])
  a_min, a_max, info = box_jit(jnp.asarray(Ms), jnp.asarray(cs), jnp.asarray(tau))
  a_min, a_max = np.asarray(a_min), np.asarray(a_max)
  assert np.all(info.feasible) and not np.any(info.floored)
  assert np.all(a_min < 0) and np.all(a_max > 0)
  JointLimits(q_min=robot.limits.q_min, q_max=robot.limits.q_max, v_max=robot.limits.v_max,
              a_max=a_max[0], a_min=a_min[0])  # a valid JointLimits pair
  for M, c, lo, hi in zip(Ms, cs, a_min, a_max):
    A = np.where(CORNERS, hi, lo)  # (128, 7) every corner
    tau_req = A @ M.T + c
    assert np.all(np.abs(tau_req) <= tau * (1 + 1e-9)), np.abs(tau_req).max(0) / tau
    # maximal: each radius is blocked by a tight row (some corner uses a torque limit in full)
    t_lo, t_hi = box_torque_range(M, c, lo, hi)
    assert np.max(np.abs(tau_req), 0).max() == pytest.approx(np.max(np.maximum(-t_lo, t_hi) / tau * tau),
                                                            rel=1e-9)
    assert np.any(np.isclose(np.maximum(-t_lo, t_hi), tau, rtol=1e-6))


def test_box_is_maximal_and_tighter_than_decoupled(robot, states):
  tau = jnp.asarray(robot.torque_limits)
  for q, qd, M, c in states[:5]:
    lo, hi, info = torque_accel_box(jnp.asarray(M), jnp.asarray(c), tau)
    K = np.block([[np.maximum(M, 0), np.maximum(-M, 0)], [np.maximum(-M, 0), np.maximum(M, 0)]])
    s = np.concatenate([tau - c, c + tau])
    x = np.concatenate([hi, -lo])
    slack = s - K @ x
    assert np.all(slack >= -1e-9 * np.abs(s).max())
    # no radius can grow alone: each variable enters a row that has (almost) no slack left
    for k in range(14):
      rows = K[:, k] > 0
      assert np.min(slack[rows] / s[rows]) <= 1e-8
    # inner box never exceeds what the joint could do alone
    assert np.all(np.asarray(hi) <= np.asarray(info.decoupled_max) + 1e-12)
    assert np.all(np.asarray(lo) >= np.asarray(info.decoupled_min) - 1e-12)
    # without refinement (uniform scaling) the box is smaller or equal and still feasible
    lo0, hi0, _ = torque_accel_box(jnp.asarray(M), jnp.asarray(c), tau, refine=False)
    assert np.all(np.asarray(hi0) <= np.asarray(hi) + 1e-12) and np.all(np.asarray(lo0) >= np.asarray(lo) - 1e-12)


def test_mjx_terms_match_c_and_dynamics(robot, states):
  """envs.dynamics (MJX) gives the same M and c as MuJoCo C, and M qacc + c = qfrc_actuator."""
  fn = jax.jit(jax.vmap(lambda q, qd: dynamics.mass_and_bias(robot, q, qd)))
  qs = jnp.asarray(np.stack([s[0] for s in states[:4]]))
  qds = jnp.asarray(np.stack([s[1] for s in states[:4]]))
  Ms, cs = fn(qs, qds)
  for i, (q, qd, M, c) in enumerate(states[:4]):
    np.testing.assert_allclose(Ms[i], M, atol=1e-10)
    np.testing.assert_allclose(cs[i], c, atol=1e-9)
  d = mujoco.MjData(robot.mj_model)
  d.qpos[:], d.qvel[:] = states[0][0], states[0][1]
  d.ctrl[:] = 0.7
  mujoco.mj_forward(robot.mj_model, d)
  np.testing.assert_allclose(states[0][2] @ d.qacc + states[0][3], d.qfrc_actuator, atol=1e-8)


def test_simulated_corner_acceleration(robot, states):
  """Applying the torque of a box corner in MuJoCo C (qfrc_applied, no actuation) gives that acceleration."""
  m = robot.mj_model
  q, qd, M, c = states[1]
  lo, hi, _ = torque_accel_box(jnp.asarray(M), jnp.asarray(c), jnp.asarray(robot.torque_limits))
  a = np.where(CORNERS[77], hi, lo)
  tau = M @ a + c
  assert np.all(np.abs(tau) <= np.asarray(robot.torque_limits) * (1 + 1e-9))
  d = mujoco.MjData(m)
  d.qpos[:], d.qvel[:] = q, qd
  mujoco.mj_forward(m, d)
  d.qfrc_applied[:] = tau - d.qfrc_actuator  # total generalized actuation = tau
  mujoco.mj_forward(m, d)
  np.testing.assert_allclose(d.qacc, a, rtol=1e-8, atol=1e-8)


def test_payload_shrinks_box(robot):
  q = jnp.asarray([0.0, 1.2, 0.0, 0.3, 0.0, 0.5, 0.0])  # arm stretched forward: gravity loads S2
  from envs.robots import with_payload
  M0, c0 = dynamics.mass_and_bias(robot, q)
  M1, c1 = dynamics.mass_and_bias(robot, q, model=with_payload(robot, 10.0))
  tau = robot.torque_limits
  lo0, hi0, _ = torque_accel_box(M0, c0, tau)
  lo1, hi1, _ = torque_accel_box(M1, c1, tau)
  assert hi1[1] < hi0[1] and lo1[1] > lo0[1]


def test_infeasible_state_is_flagged_and_jittable():
  M = jnp.eye(2)
  c = jnp.array([5.0, 0.0])  # joint 0 cannot even hold zero acceleration with |tau| <= 1
  lo, hi, info = jax.jit(torque_accel_box)(M, c, jnp.ones(2))
  assert not bool(info.feasible) and bool(info.floored[0])
  assert np.all(np.asarray(lo) < 0) and np.all(np.asarray(hi) > 0) and np.all(np.isfinite(lo))
  # diagonal M: the decoupled box is exact (scale 1)
  lo, hi, info = torque_accel_box(jnp.diag(jnp.array([2.0, 4.0])), jnp.array([1.0, 0.0]), jnp.array([3.0, 8.0]))
  np.testing.assert_allclose(hi, [1.0, 2.0], rtol=1e-8)
  np.testing.assert_allclose(lo, [-2.0, -2.0], rtol=1e-8)
  assert float(info.scale) == pytest.approx(1.0)
  with pytest.raises(QpjaxError, match="torque_accel_box"):
    torque_accel_box(jnp.ones(3), jnp.ones(3), 1.0)


def test_gradient_and_use_in_bounds(robot, states):
  q, qd, M, c = states[2]
  tau = jnp.asarray(robot.torque_limits)
  g = jax.grad(lambda t: jnp.sum(torque_accel_box(jnp.asarray(M), jnp.asarray(c), t)[1]))(tau)
  assert np.all(np.isfinite(g)) and np.any(np.asarray(g) != 0)
  lo, hi, _ = torque_accel_box(jnp.asarray(M), jnp.asarray(c), tau)
  lim = with_accel_limits(robot.limits, lo, hi, cap=True)
  assert np.all(np.asarray(lim.a_max) <= np.asarray(robot.limits.a_max))
  vlo, vhi, _ = jax.jit(velocity_bounds)(lim, jnp.asarray(q * 0.5), jnp.zeros(7), 0.01)
  assert np.all(np.asarray(vhi) <= 0.01 * np.asarray(lim.a_max) + 1e-12)
  assert np.all(np.asarray(vlo) >= 0.01 * np.asarray(lim.a_min) - 1e-12)


def test_torque_limits_model(robot, states):
  """The runner's limits model: the box at the plant state with the payload (MuJoCo C terms), every corner
  within the torque limits; scale multiplies it; cap never loosens the constant estimate."""
  from envs.plants import PlantParams, PlantState
  from envs.robots import with_payload

  payload = 3.0
  tau = np.asarray(robot.torque_limits)
  fns = {k: jax.jit(dynamics.torque_limits_model(robot, **kw)) for k, kw in
         dict(full=dict(), half=dict(scale=0.5), cap=dict(cap=True)).items()}
  lim = robot.limits
  for q, qd, _, _ in states[:5]:
    st = PlantState(q=jnp.asarray(q), qd=jnp.asarray(qd))
    pp = PlantParams(limits=lim, payload=jnp.asarray(payload))
    out = {k: f(lim, st, pp) for k, f in fns.items()}
    M, c = dynamics.mass_and_bias(robot, jnp.asarray(q), jnp.asarray(qd), model=with_payload(robot, payload))
    lo, hi = box_torque_range(M, c, out["full"].a_min, out["full"].a_max)
    ok = ~np.asarray(torque_accel_box(M, c, jnp.asarray(tau))[2].floored)
    assert np.all((np.asarray(hi) <= tau * (1 + 1e-9) + 1e-9)[ok]) and np.all((np.asarray(lo) >= -tau * (1 + 1e-9) - 1e-9)[ok])
    np.testing.assert_allclose(out["half"].a_max, 0.5 * np.asarray(out["full"].a_max), rtol=1e-12)
    np.testing.assert_allclose(out["half"].a_min, 0.5 * np.asarray(out["full"].a_min), rtol=1e-12)
    assert np.all(np.asarray(out["cap"].a_max) <= np.asarray(lim.a_max)) and np.all(
        np.asarray(out["cap"].a_min) >= np.asarray(lim.a_min))
    np.testing.assert_allclose(out["cap"].a_max, np.minimum(out["full"].a_max, lim.a_max))
    np.testing.assert_array_equal(out["full"].q_max, lim.q_max)  # positions / velocities untouched
  with pytest.raises(QpjaxError, match="scale"):
    dynamics.torque_limits_model(robot, scale=0.0)
  with pytest.raises(QpjaxError, match="limits model"):
    dynamics.make_limits_model(robot, "bogus")
