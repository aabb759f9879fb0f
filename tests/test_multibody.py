"""envs.multibody against MuJoCo C (mj_forward, mj_fullM, mj_step; the reference MJX itself is tested
against): frames, M, bias, gravity compensation and the physics step for the catalog robots, the step's
derivatives against central differences; unsupported models are refused by name."""

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import catalog, multibody, plants
from envs.robots import with_payload
from qpjax.errors import QpjaxError

ROBOTS = ("pa10", "panda", "ur5", "kinova")


def _configs(n, k=16, seed=0):
  rng = np.random.default_rng(seed)
  return rng.uniform(-3.0, 3.0, (k, n)), rng.uniform(-3.0, 3.0, (k, n)), rng.uniform(-4.0, 4.0, (k, n))


def _c_model(robot, payload=0.0, timestep=None):
  """A host MjModel copy with `with_payload`'s inertia (and a timestep): the MuJoCo C reference."""
  mj = copy.deepcopy(robot.mj_model)
  pm = with_payload(robot, payload)
  for f in ("body_mass", "body_ipos", "body_inertia"):
    getattr(mj, f)[:] = np.asarray(getattr(pm, f))
  if timestep is not None:
    mj.opt.timestep = timestep
  return mj


@pytest.mark.parametrize("name", ROBOTS)
def test_frames_mass_and_bias_equal_mujoco(name):
  robot = catalog.load_robot(name)
  qs, qds, _ = _configs(robot.n)
  got = jax.jit(jax.vmap(lambda q, qd: (multibody.frames(robot.mjx_model, q),
                                         multibody.mass_matrix(robot.mjx_model, q),
                                         *multibody.bias(robot.mjx_model, q, qd))))(qs, qds)
  mj = robot.mj_model
  d = mujoco.MjData(mj)
  for i in range(len(qs)):
    d.qpos[:], d.qvel[:] = qs[i], qds[i]
    mujoco.mj_forward(mj, d)
    M = np.zeros((mj.nv, mj.nv))
    mujoco.mj_fullM(mj, d, M)
    want = (d.xpos, d.xmat.reshape(-1, 3, 3), d.xaxis, d.xanchor, M, d.qfrc_bias, d.qfrc_gravcomp)
    for w, g in zip(want, jax.tree_util.tree_leaves(got)):
      np.testing.assert_allclose(np.asarray(g[i]), w, rtol=0, atol=1e-11 * max(1.0, np.abs(w).max()))


def test_step_equals_mujoco_with_payload_and_saturation():
  """50 physics steps from random states with large commands (the servos saturate their torques) and a
  payload: positions, velocities, the actuator torques and qacc equal MuJoCo's mj_step."""
  robot = catalog.load_robot("pa10")
  qs, qds, us = _configs(robot.n, k=6, seed=1)
  payload = np.linspace(0.0, 10.0, 6)

  def roll(q, qd, u, p):
    m = with_payload(robot, p)

    def body(c, _):
      s = multibody.step(m, c[0], c[1], u)
      return (s.qpos, s.qvel), (s.qpos, s.qvel, s.qfrc_actuator, s.qacc)

    return jax.lax.scan(body, (q, qd), None, length=50)[1]

  got = jax.jit(jax.vmap(roll))(qs, qds, 20 * us, payload)
  sat = []
  for i in range(len(qs)):
    mj = _c_model(robot, payload[i])
    d = mujoco.MjData(mj)
    d.qpos[:], d.qvel[:], d.ctrl[:] = qs[i], qds[i], 20 * us[i]
    for t in range(50):
      mujoco.mj_step(mj, d)
      for w, g in zip((d.qpos, d.qvel, d.qfrc_actuator, d.qacc), got):
        np.testing.assert_allclose(np.asarray(g[i, t]), w, rtol=0, atol=1e-10 * max(1.0, np.abs(w).max()))
      sat.append(np.abs(d.qfrc_actuator) >= np.asarray(robot.torque_limits) * (1 - 1e-9))
  sat = np.asarray(sat)
  assert sat.mean() > 0.2 and (~sat).mean() > 0.2, "the test must exercise both saturated and free joints"


def test_step_derivatives_match_central_differences():
  """Forward-mode derivatives of one period (5 physics steps) in (q, qd, ctrl, payload) against central
  differences, with no joint at its torque limit (where the step is smooth)."""
  robot = catalog.load_robot("pa10")
  qs, qds, us = _configs(robot.n, k=1, seed=2)
  x0 = (jnp.asarray(qs[0]), 0.1 * jnp.asarray(qds[0]), 0.1 * jnp.asarray(us[0]), jnp.asarray(3.0))
  rng = np.random.default_rng(5)
  tangent = jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=np.shape(x))), x0)

  def period(q, qd, u, p):
    m = with_payload(robot, p)
    out = jax.lax.scan(lambda c, _: (multibody.step(m, *c, u)[:2], multibody.step(m, *c, u).qfrc_actuator),
                       (q, qd), None, length=5)
    return out[0], out[1]

  f = jax.jit(period)
  (_, taus), _ = f(*x0), None
  assert np.all(np.abs(np.asarray(taus)) < np.asarray(robot.torque_limits) * 0.99)
  _, (dq, dqd) = jax.jit(lambda x, t: jax.jvp(lambda *a: period(*a)[0], x, t))(x0, tangent)
  eps = 1e-6
  plus = f(*jax.tree_util.tree_map(lambda x, t: x + eps * t, x0, tangent))[0]
  minus = f(*jax.tree_util.tree_map(lambda x, t: x - eps * t, x0, tangent))[0]
  for g, a, b in zip((dq, dqd), plus, minus):
    np.testing.assert_allclose(np.asarray(g), (np.asarray(a) - np.asarray(b)) / (2 * eps), rtol=1e-6, atol=1e-7)


def test_dynamic_plant_period_equals_mujoco():
  """`plants.dynamic_period` (the plant's period) against mj_step, extremes and saturation included."""
  robot = catalog.load_robot("pa10")
  qs, qds, us = _configs(robot.n, k=1, seed=3)
  h, nsub = 0.02, 10
  u = 10 * us[0]
  data = plants.initial_data(jnp.asarray(qs[0]), jnp.asarray(qds[0]))
  got, top, bottom, sat = jax.jit(lambda d, u: plants.dynamic_period(
      with_payload(robot, 5.0), d, u, h, n_substeps=nsub, torque_limits=robot.torque_limits))(data, jnp.asarray(u))
  mj = _c_model(robot, 5.0, timestep=h / nsub)
  d = mujoco.MjData(mj)
  d.qpos[:], d.qvel[:], d.ctrl[:] = qs[0], qds[0], u
  qp, s = [d.qpos.copy()], np.zeros(robot.n, bool)
  for _ in range(nsub):
    mujoco.mj_step(mj, d)
    qp.append(d.qpos.copy())
    s |= np.asarray(plants.torque_saturated(d.qfrc_actuator, np.asarray(robot.torque_limits)))
  qp = np.asarray(qp)
  np.testing.assert_allclose(got.qpos, d.qpos, atol=1e-11)
  np.testing.assert_allclose(got.qvel, d.qvel, atol=1e-10)
  np.testing.assert_allclose(got.qfrc_actuator, d.qfrc_actuator, atol=1e-9)
  np.testing.assert_allclose(top, qp.max(0), atol=1e-11)
  np.testing.assert_allclose(bottom, qp.min(0), atol=1e-11)
  np.testing.assert_array_equal(sat, s)
  assert s.any()


_BALL = """<mujoco><worldbody><body><joint type="ball"/><geom size="0.1" mass="1"/></body></worldbody></mujoco>"""
_LIMITED = """<mujoco><option integrator="RK4"/><worldbody><body><joint type="hinge" limited="true" range="-1 1"/>
<geom size="0.1" mass="1" contype="0" conaffinity="0"/></body></worldbody></mujoco>"""


def test_unsupported_models_are_refused_by_name():
  with pytest.raises(QpjaxError, match="joint types"):
    multibody.check_model(mujoco.MjModel.from_xml_string(_BALL))
  m = mujoco.MjModel.from_xml_string(_LIMITED)
  multibody.check_model(m)  # kinematics: fine
  with pytest.raises(QpjaxError, match="integrator.*enforced joint limits"):
    multibody.check_model(m, dynamics=True)
