"""envs.plants (SPEC section 7): kinematic clipping / hard stops; dynamic plant gradients (jvp and vjp)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import plants
from qpjax import JointLimits, QpjaxError

LIM = JointLimits(q_min=[-1.0, -1.0], q_max=[1.0, 1.0], v_max=[1.0, 2.0], a_max=[10.0, 100.0])


def test_kinematic_velocity_and_acceleration_clipping():
  q = jnp.zeros(2)
  # acceleration: from rest, h = 0.01 -> at most 0.1 and 1.0 rad/s
  qn, qd, ev = plants.kinematic_step(LIM, q, jnp.zeros(2), jnp.array([5.0, -5.0]), 0.01, integration="hold")
  np.testing.assert_allclose(qd, [0.1, -1.0])
  np.testing.assert_allclose(qn, [0.001, -0.01])
  # velocity: already moving fast, the true velocity limit clips
  qn, qd, ev = plants.kinematic_step(LIM, q, jnp.array([0.95, 1.95]), jnp.array([5.0, 5.0]), 0.01,
                                     integration="ramp")
  np.testing.assert_allclose(qd, [1.0, 2.0])
  np.testing.assert_allclose(qn, 0.005 * np.array([1.95, 3.95]))
  np.testing.assert_allclose(ev.qd_exec, [1.0, 2.0])
  assert not ev.hit.any()


def test_kinematic_hard_stop_and_count():
  plant = plants.kinematic_plant("hold")
  params = plants.PlantParams(limits=LIM, payload=jnp.array(0.0))
  st = plant.init(jnp.array([0.995, 0.0]), params, qd0=jnp.array([1.0, 0.0]))
  st, ev = plant.step(st, jnp.array([1.0, 0.0]), 0.01, params)
  np.testing.assert_allclose(st.q, [1.0, 0.0])
  np.testing.assert_allclose(st.qd, [0.0, 0.0])
  np.testing.assert_array_equal(ev.hit, [True, False])
  np.testing.assert_allclose(ev.crossing, [0.005, 0.0], atol=1e-12)
  # it stays there while commanded outwards; hits keep being counted
  st, ev = plant.step(st, jnp.array([1.0, 0.0]), 0.01, params)
  np.testing.assert_allclose(st.q[0], 1.0)
  assert ev.hit[0]
  with pytest.raises(QpjaxError, match="integration"):
    plants.kinematic_plant("euler")


def test_kinematic_vmap_and_grad():
  f = lambda cmd: plants.kinematic_step(LIM, jnp.zeros(2), jnp.zeros(2), cmd, 0.01)[0].sum()
  g = jax.grad(f)(jnp.array([0.05, 0.5]))
  np.testing.assert_allclose(g, [0.005, 0.005])
  out = jax.vmap(lambda c: plants.kinematic_step(LIM, jnp.zeros(2), jnp.zeros(2), c, 0.01)[1])(
      jnp.array([[0.05, 0.5], [1.0, -3.0]]))
  np.testing.assert_allclose(out, [[0.05, 0.5], [0.1, -1.0]])


# ---------------------------------------------------------------- dynamic plant
H = 0.004
NSUB = 2
# the derivatives of mjx.step take long to compile on 2 cores; optimisation barely matters at this size
FAST = dict(compiler_options={"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True})
STEPS = 2


@pytest.fixture(scope="module")
def robot():
  return envs.load_pa10()


@pytest.fixture(scope="module")
def rollout(robot):
  plant = plants.dynamic_plant(robot, n_substeps=NSUB)
  q0 = jnp.array([0.1, 0.8, -0.2, 1.0, 0.3, 0.6, 0.0])

  def run(cmds, payload):
    params = plants.PlantParams(limits=robot.limits, payload=payload)
    st = plant.init(q0, params)

    def body(st, c):
      st, ev = plant.step(st, c, H, params)
      return st, ev.crossing

    st, _ = jax.lax.scan(body, st, cmds)
    return st

  def loss(cmds, payload):
    st = run(cmds, payload)
    w = jnp.arange(1.0, 8.0)
    return jnp.sum(w * jnp.sin(st.q)) + 0.1 * jnp.sum(w * st.qd)

  jvp = jax.jit(lambda c, p, t: jax.jvp(lambda x: loss(x, p), (c,), (t,)), **FAST)
  return jax.jit(run), jax.jit(loss), jax.jit(jax.value_and_grad(loss, argnums=(0, 1)), **FAST), jvp


def test_dynamic_plant_tracks_velocity(robot, rollout):
  run = rollout[0]
  cmds = jnp.tile(jnp.array([0.2, -0.2, 0.3, 0.3, 1.0, -1.0, 1.0]), (STEPS, 1))
  st = run(cmds, jnp.array(0.0))
  assert np.all(np.isfinite(st.q))
  # after 8 ms every joint moves the commanded way; the light wrist joints are already close
  # (the shoulder's time constant grows with the arm's inertia about it)
  assert np.all(np.sign(st.qd) == np.sign(cmds[0]))
  np.testing.assert_allclose(st.qd[3:], cmds[0, 3:], rtol=0.1)
  assert np.all(np.abs(st.qd) <= np.abs(cmds[0]) * 1.05)


def test_dynamic_plant_gradients_vs_fd(rollout):
  _, loss, vg, jvp = rollout
  rng = np.random.default_rng(0)
  cmds = jnp.asarray(rng.uniform(-0.5, 0.5, size=(STEPS, 7)))
  payload = jnp.array(2.0)
  val, (g_cmd, g_pay) = vg(cmds, payload)
  assert np.all(np.isfinite(g_cmd)) and np.isfinite(g_pay)
  eps = 1e-6
  d = jnp.asarray(rng.normal(size=(STEPS, 7)))
  fd = (loss(cmds + eps * d, payload) - loss(cmds - eps * d, payload)) / (2 * eps)
  np.testing.assert_allclose(jnp.sum(g_cmd * d), fd, rtol=1e-5, atol=1e-8)
  fd_p = (loss(cmds, payload + eps) - loss(cmds, payload - eps)) / (2 * eps)
  np.testing.assert_allclose(g_pay, fd_p, rtol=1e-4, atol=1e-8)
  # forward mode
  _, tangent = jvp(cmds, payload, d)
  assert np.isfinite(tangent)
  np.testing.assert_allclose(tangent, fd, rtol=1e-5, atol=1e-8)


def test_dynamic_plant_bad_substeps(robot):
  with pytest.raises(QpjaxError, match="n_substeps"):
    plants.dynamic_plant(robot, n_substeps=0)
