"""envs.plants (SPEC section 7): kinematic clipping / hard stops; dynamic plant gradients (jvp and vjp).

The MJX programs (rollout, the loss's value_and_grad and jvp; the lag identification, the two servo models and one
plant step) are jitted once in module fixtures and warmed up together in threads (`programs`: the first call
of each compiles it, two at a time on the 2-core CPU since XLA's compile releases the GIL); the tests call
the same jitted functions with arguments of the same types, so they run without compiling again.
"""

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


def _rollout(robot):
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


SERVO_Q0 = jnp.array([0.1, 0.8, -0.2, 1.0, 0.3, 0.6, 0.0])
SERVO_U = jnp.array([0.2, -0.2, 0.3, 0.3, 1.0, -1.0, 1.0])


def _servo(robot):
  """The servo tests' jitted functions: identify_lag (0.3 s), the coupled and the diagonal servo_lag_model,
  one step of the dynamic plant at payload 3 kg; with that plant's initial state and parameters."""
  from envs import dynamics
  plant = plants.dynamic_plant(robot, n_substeps=NSUB)
  params = plants.PlantParams(limits=robot.limits, payload=jnp.array(3.0))
  st = plant.init(SERVO_Q0, params)
  return dict(ident=jax.jit(lambda q, p: dynamics.identify_lag(robot, q, p, duration=0.3)),
              coupled=jax.jit(dynamics.servo_lag_model(robot)),
              diag=jax.jit(dynamics.servo_lag_model(robot, coupled=False, drift=False)),
              step=jax.jit(lambda s, u: plant.step(s, u, H, params)), plant=plant, params=params, st=st)


@pytest.fixture(scope="module")
def programs(robot):
  """`_rollout` and `_servo`, with first calls of every jitted function at once, in threads (compiles them;
  the results are dropped), with arguments of the types the tests use."""
  import concurrent.futures
  rollout, servo = _rollout(robot), _servo(robot)
  run, loss, vg, jvp = rollout
  c, p = jnp.zeros((STEPS, 7)), jnp.array(0.0)
  calls = [(run, c, p), (vg, c, p), (jvp, c, p, c), (servo["ident"], jnp.asarray(SERVO_Q0), p),
           (servo["coupled"], servo["st"], servo["params"]), (servo["diag"], servo["st"], servo["params"]),
           (servo["step"], servo["st"], SERVO_U)]
  with concurrent.futures.ThreadPoolExecutor(2) as pool:
    for f in [pool.submit(f, *a) for f, *a in calls]:
      jax.block_until_ready(f.result())
  return rollout, servo


@pytest.fixture(scope="module")
def rollout(programs):
  """(run, loss, value_and_grad, jvp) of a 2-period dynamic-plant rollout, jitted; run, value_and_grad and
  jvp compiled (the finite differences take the loss from value_and_grad: loss itself is never compiled)."""
  return programs[0]


@pytest.fixture(scope="module")
def servo(programs):
  return programs[1]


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
  _, _, vg, jvp = rollout
  loss = lambda c, p: vg(c, p)[0]  # the loss, through the value of the gradient's program (one compile less)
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


# ---------------------------------------------------------------- the lag reference plant
def test_lag_step_matches_a_fine_integration():
  """`lag_step` (exact, piecewise closed form) vs a fine step-by-step integration of
  qdd = clip((u - qd)/tau, a_min, a_max) at h / 20000 (constant-acceleration steps while saturated, the exact
  exponential step while not), including the extreme positions inside the period, over saturated /
  unsaturated / tau = 0 / sign-changing cases."""
  rng = np.random.default_rng(7)
  n = 2000
  a_max = 10 ** rng.uniform(-0.5, 1.5, n)
  lim = JointLimits(q_min=np.full(n, -10.0), q_max=np.full(n, 10.0), v_max=100.0, a_max=a_max,
                    a_min=-a_max * 10 ** rng.uniform(-0.3, 0.3, n))
  h = 10 ** rng.uniform(-2.5, -1.5, n)
  tau = np.where(rng.uniform(size=n) < 0.1, 0.0, rng.uniform(0, 5, n) * h)
  qd = rng.normal(size=n) * a_max * h * 3
  u = rng.normal(size=n) * a_max * h * 3
  q = rng.normal(size=n)
  q1, qd1, top, bottom, sat = plants.lag_step(lim, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(u),
                                              jnp.asarray(tau), jnp.asarray(h))
  K = 20000
  dt = h / K
  x, v = q.copy(), qd.copy()
  hi, lo = x.copy(), x.copy()
  was_sat = np.zeros(n, bool)
  amin, amax = np.asarray(lim.a_min), np.asarray(lim.a_max)
  ts = np.where(tau > 0, tau, 1.0)
  for _ in range(K):
    e = u - v
    s_hi, s_lo = e > tau * amax, e < tau * amin
    acc = np.where(s_hi, amax, amin)
    # saturated (or tau = 0 and not yet at u): constant acceleration, not beyond u when tau = 0
    dv = acc * dt
    dv = np.where(tau > 0, dv, np.clip(e, amin * dt, amax * dt))
    x_s, v_s = x + dt * v + 0.5 * dt * dv, v + dv
    decay = np.exp(-dt / ts)  # unsaturated: exact exponential approach to u
    v_e = u - e * decay
    x_e = x + u * dt - e * tau * (1 - decay)
    sat_now = s_hi | s_lo
    was_sat |= sat_now
    x = np.where(sat_now | (tau == 0), x_s, x_e)
    v = np.where(sat_now | (tau == 0), v_s, v_e)
    hi, lo = np.maximum(hi, x), np.minimum(lo, x)
  scale = np.abs(qd) * h + np.abs(u) * h + a_max * h * h
  assert np.all(np.abs(np.asarray(q1) - x) <= 1e-3 * scale)
  assert np.all(np.abs(np.asarray(qd1) - v) <= 1e-3 * (np.abs(qd) + np.abs(u) + a_max * h))
  assert np.all(np.abs(np.asarray(top) - hi) <= 1e-3 * scale)
  assert np.all(np.abs(np.asarray(bottom) - lo) <= 1e-3 * scale)
  inside = (np.asarray(top) > np.maximum(q, np.asarray(q1)) + 1e-6 * scale)
  assert inside.sum() > 50  # periods whose extreme is inside the period are in the sample
  assert np.all(np.asarray(sat)[was_sat & (tau > 0)])
  assert was_sat.mean() > 0.2 and (~was_sat).mean() > 0.2


def test_lag_plant_records_crossings_inside_the_period():
  lim = JointLimits(q_min=[-1.0], q_max=[1.0], v_max=10.0, a_max=5.0)
  plant = plants.lag_plant(0.02)
  params = plants.PlantParams(limits=lim, payload=jnp.array(0.0))
  st = plant.init(jnp.array([0.99]), params, qd0=jnp.array([1.0]))
  st, ev = plant.step(st, jnp.array([-1.0]), 0.4, params)  # turns around inside the period, past 1.0
  assert float(st.q[0]) < 1.0 and float(ev.crossing[0]) > 0 and bool(ev.hit[0]) and bool(ev.saturated[0])
  with pytest.raises(QpjaxError, match="tau"):
    plants.lag_plant(-0.01)


# ---------------------------------------------------------------- servo lags of the dynamic plant
def test_servo_time_constants_match_the_identified_step_response(robot, servo):
  from envs import dynamics, ibvs
  np.testing.assert_allclose(dynamics.servo_gains(robot), [310, 310, 85, 85, 4.5, 4.5, 4.5])
  q = jnp.asarray(ibvs.HOME_Q)
  ident = servo["ident"]
  for payload in (0.0, 5.0):
    tau = np.asarray(dynamics.servo_time_constants(robot, q, payload))
    tau_id = np.asarray(ident(q, jnp.asarray(payload)))
    assert np.all(tau > 0.001) and np.all(tau < 0.06)
    np.testing.assert_allclose(tau_id, tau, rtol=0.03, atol=2e-4)
  # a payload slows the arm joints down
  assert np.all(np.asarray(dynamics.servo_time_constants(robot, q, 5.0))[:4] >
                np.asarray(dynamics.servo_time_constants(robot, q, 0.0))[:4])


def test_servo_lag_model_gives_lag_matrix_measured_velocity_and_drift(robot, servo):
  from envs import dynamics
  params, st, q0 = servo["params"], servo["st"], SERVO_Q0
  coupled, diag = servo["coupled"], servo["diag"]
  out = coupled(st, params)
  M = np.asarray(dynamics.mass_matrix(robot, q0, envs.robots.with_payload(robot, 3.0)))
  k = dynamics.servo_gains(robot)
  T = (M + np.diag(robot.mj_model.dof_damping * robot.timestep)) / k[:, None]  # implicit damping: + dt b
  np.testing.assert_allclose(np.asarray(out["lag"]), T, rtol=1e-12, atol=1e-15)
  np.testing.assert_allclose(np.asarray(out["drift"]), 0.0, atol=1e-12)  # at rest, no command yet
  d = diag(st, params)
  assert set(d) == {"lag", "qd_meas"}
  np.testing.assert_allclose(np.asarray(d["lag"]), np.diag(T), rtol=1e-12)
  st, _ = servo["step"](st, SERVO_U)
  out = coupled(st, params)
  np.testing.assert_allclose(np.asarray(out["qd_meas"]), np.asarray(st.qd))
  T = np.asarray(out["lag"])
  ref = T @ np.asarray(st.data.qacc) + np.asarray(st.data.qvel) - np.asarray(st.data.ctrl)
  np.testing.assert_allclose(np.asarray(out["drift"]), ref, rtol=1e-10, atol=1e-12)
  with pytest.raises(QpjaxError, match="scale"):
    dynamics.servo_lag_model(robot, scale=-1.0)


def test_model_specs():
  from envs import dynamics
  r = envs.load_pa10()
  lm, sm = dynamics.make_models(r, "torque+lag")
  assert lm is not None and sm is not None
  assert dynamics.make_models(r, None) == (None, None)
  for bad in ("lag+lag", "torque+torque50", "nope"):
    with pytest.raises(QpjaxError, match="model spec"):
      dynamics.make_models(r, bad)
