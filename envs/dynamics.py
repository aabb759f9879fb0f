"""Joint-space dynamics terms of a `Robot` (`envs.multibody`, equal to MJX; jittable, vmappable): M(q), c(q, qd), servo lags.

    M(q) qdd + c(q, qd) = tau_actuator,     c = qfrc_bias - qfrc_passive

M includes the motors' armature; c holds gravity, Coriolis and centrifugal forces minus the passive
forces (joint damping). For the PA10 MJCF the gravity compensation is delivered by the actuators
(actuatorgravcomp), so it is part of tau_actuator, whose TOTAL is clipped to the torque limits: gravity
stays in c and consumes torque. These feed `qpjax.accel_limits.torque_accel_box`.

The velocity servos (force = k_u ctrl - k_v qd, joint damping b) give each joint, alone, the first-order
response M_jj qdd = k (u - qd) with k = k_v + b: the time constant tau_j = M_jj(q, payload) / k_j of the
lag-aware bound (`qpjax.velocity_bounds(..., lag=...)`, `docs/lag_bounds.md`). `servo_time_constants`
computes it from the model, `identify_lag` measures it from a simulated step response.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs import multibody
from envs.robots import Robot, with_payload


def mass_and_bias(robot: Robot, q: jax.Array, qd: jax.Array | None = None, model: mjx.Model | None = None):
  """(M (n, n), c (n,)) at (q, qd) (qd defaults to 0), c = qfrc_bias - qfrc_passive (`envs.multibody`).
  `model` overrides the robot's MJX model (e.g. `envs.robots.with_payload(robot, mass)`)."""
  m = robot.mjx_model if model is None else model
  q = jnp.asarray(q, m.body_mass.dtype)
  qd = jnp.zeros_like(q) if qd is None else jnp.asarray(qd, q.dtype)
  M, bias, gravcomp = multibody.mass_and_bias(m, q, qd)
  return M, bias - multibody.passive(m, qd, gravcomp)


def servo_gains(robot: Robot) -> np.ndarray:
  """(n,) net velocity gain k_j = k_v + b_j [N m s / rad] of each joint's velocity servo (host side).

  The actuators must be affine velocity servos in joint order, force = k_u ctrl - k_v qd
  (`gainprm[0]` = k_u, `biasprm[2]` = -k_v), fed forward for their joint's damping b (k_u = k_v + b), so
  that the net torque is k (ctrl - qd) and a constant command is tracked without error.

  Raises:
    QpjaxError: the robot has other actuators.
  """
  from qpjax.errors import QpjaxError
  m = robot.mj_model
  n = robot.n
  ok = (m.nu == n and np.all(m.actuator_trnid[:, 0] == np.arange(n)) and np.all(m.actuator_biastype == 1)
        and np.allclose(m.actuator_biasprm[:, :2], 0.0))
  if not ok:
    raise QpjaxError(f"robot {robot.name!r}: servo_gains needs one affine velocity servo per joint, in order")
  k = -m.actuator_biasprm[:, 2] + m.dof_damping
  if not (np.all(k > 0) and np.allclose(m.actuator_gainprm[:, 0], k, rtol=1e-9)):
    raise QpjaxError(f"robot {robot.name!r}: the servos must feed their damping forward (gain {m.actuator_gainprm[:, 0]}"
                     f" vs k_v + b = {k})")
  return np.asarray(k, dtype=float)


def mass_matrix(robot: Robot, q: jax.Array, model: mjx.Model | None = None) -> jax.Array:
  """M(q) (n, n), armature included; `model` overrides the robot's MJX model (e.g. a payload)."""
  m = robot.mjx_model if model is None else model
  return multibody.mass_matrix(m, jnp.asarray(q, m.body_mass.dtype))


def servo_lag_matrix(robot: Robot, q: jax.Array, payload=0.0, payload_offset: float = 0.0) -> jax.Array:
  r"""The lag matrix :math:`T = K^{-1} (M(q, \text{payload}) + \Delta t\, B)` (n, n) [s] of the velocity servos.

  For :math:`M \ddot q = K (u - \dot q) + f` the lead point :math:`p = q + T \dot q` obeys
  :math:`\dot p = u + K^{-1} f` (`docs/lag_bounds.md`, section 6). :math:`\Delta t\, B` (B = diag of the
  joint damping, :math:`\Delta t` = the MJCF's physics timestep) is the lag MuJoCo's Euler integrator adds by
  integrating the damping implicitly: the discrete servo is
  :math:`(M + \Delta t B)(\dot q_{k+1} - \dot q_k)/\Delta t = K (u - \dot q_k)`. The dynamic plant's substep
  h / n_substeps must not exceed that timestep, so this is an upper bound (conservative) for it.
  Jittable and differentiable in q and the payload mass.
  """
  k = servo_gains(robot)
  b = np.asarray(robot.mj_model.dof_damping, float) * robot.timestep
  M = mass_matrix(robot, q, with_payload(robot, payload, payload_offset))
  return (M + jnp.diag(jnp.asarray(b, M.dtype))) / jnp.asarray(k, M.dtype)[:, None]


def servo_time_constants(robot: Robot, q: jax.Array, payload=0.0, payload_offset: float = 0.0) -> jax.Array:
  r"""(n,) time constants :math:`\tau_j = T_{jj} = (M_{jj}(q, \text{payload}) + \Delta t\, b_j) / k_j` [s].

  The first-order model of joint j with the other joints held, :math:`M_{jj}\ddot q_j = k_j (u_j - \dot q_j)`
  (`servo_gains`), discretised as the dynamic plant does (see `servo_lag_matrix`). Jittable and
  differentiable in q and the payload mass.
  """
  return jnp.diagonal(servo_lag_matrix(robot, q, payload, payload_offset))


def identify_lag(robot: Robot, q: jax.Array, payload=0.0, *, step: float = 0.01, duration: float = 0.3,
                 dt: float | None = None, payload_offset: float = 0.0) -> jax.Array:
  r"""(n,) servo time constants identified from simulated step responses (jittable).

  For each joint j separately, from rest at q, the command of joint j steps to ``step`` [rad/s] (the others
  are commanded 0) and the MJX model (its servos, torque limits and payload) is simulated for ``duration``
  [s] at the physics timestep ``dt`` (default: the MJCF's). For a first-order response
  :math:`\dot q = u (1 - e^{-t/\tau})` the area between command and response is :math:`u \tau`, so

  .. math::  \hat\tau_j = \int_0^T (1 - \dot q_j(t) / u)\, dt

  (a left Riemann sum over the physics steps, exact for the discretised first-order servo once T >> tau;
  the coupling with the other servoed joints shows up as the difference to `servo_time_constants`, which
  models the discretisation at the MJCF's timestep). Keep ``step`` small enough that the servo does not
  saturate its torque.
  """
  m = with_payload(robot, payload, payload_offset)
  dt = robot.timestep if dt is None else float(dt)
  m = m.replace(opt=m.opt.replace(timestep=jnp.asarray(dt, m.opt.timestep.dtype)))
  n = robot.n
  steps = int(round(duration / dt))
  q = jnp.asarray(q, m.body_mass.dtype)

  def one(j):
    u = jnp.where(jnp.arange(n) == j, step, 0.0).astype(q.dtype)

    def body(c, _):
      qpos, qvel = c
      s = multibody.step(m, qpos, qvel, u)
      return (s.qpos, s.qvel), s.qvel[j]

    _, v = jax.lax.scan(body, (q, jnp.zeros_like(q)), None, length=steps)
    v = jnp.concatenate([jnp.zeros(1, v.dtype), v[:-1]])  # the velocity during each physics step
    return dt * jnp.sum(1.0 - v / step)

  return jax.vmap(one)(jnp.arange(n))


def servo_lag_model(robot: Robot, *, coupled: bool = True, drift: bool = True, scale: float = 1.0,
                    payload_offset: float = 0.0):
  r"""A runner `servo_model` (`envs.runner.run_episode`): the lag-aware bound's inputs at every step.

  Returns ``servo_model(plant_state, plant_params) -> dict(lag=..., qd_meas=..., drift=...)`` for the dynamic
  plant (`envs.plants.dynamic_plant`), evaluated at the plant's current configuration with the episode's
  payload:

  * ``lag``: with ``coupled`` the lag matrix :math:`T = K^{-1} M(q)` (`servo_lag_matrix`): for the
    coupled servos :math:`M \ddot q = K (u - \dot q) + f` the lead point :math:`p = q + T \dot q` obeys
    :math:`\dot p = u + K^{-1} f` exactly, with no coupling term (`docs/lag_bounds.md`); without, the
    per-joint time constants :math:`\tau_j = T_{jj}` (`servo_time_constants`), whose neglected
    off-diagonal terms act as a disturbance. ``scale`` multiplies it (>= 1 over-estimates the lag);
  * ``qd_meas`` = the measured joint velocity (the plant's velocity at the start of the period);
  * ``drift`` (with ``drift=True``) = the velocity disturbance the servos do not reject, observed from the
    measurements of the last physics step, :math:`\delta = \dot p - u = T \ddot q_m + \dot q_m - u` (for
    the coupled lag :math:`K^{-1} f`: Coriolis and uncompensated torques over the gains; a one-period-old
    estimate from the quantities a real arm measures; no model of f).
  """
  from qpjax.errors import QpjaxError
  if not (np.isfinite(scale) and scale >= 0):
    raise QpjaxError(f"servo_lag_model: scale must be >= 0, got {scale!r}")
  servo_gains(robot)  # checks the actuators at construction

  def servo_model(state, params):
    T = scale * servo_lag_matrix(robot, state.q, params.payload, payload_offset)
    tau = T if coupled else jnp.diagonal(T)
    out = dict(lag=tau, qd_meas=state.qd)
    if drift:
      d = getattr(state, "data", None)
      if d is None:
        raise QpjaxError("servo_lag_model(drift=True) needs the dynamic plant's state (envs.plants.dynamic_plant): "
                         "its disturbance observer reads the last physics step's acceleration and command")
      out["drift"] = (tau @ d.qacc if coupled else tau * d.qacc) + d.qvel - d.ctrl
    return out

  return servo_model


def torque_limits_model(robot: Robot, *, scale: float = 1.0, cap: bool = False, payload_offset: float = 0.0,
                        refine: bool = True):
  r"""A runner `limits_model` (`envs.runner.run_episode`): configuration-dependent acceleration limits.

  At every control step the controller's acceleration pair is replaced by ``scale`` times the torque-feasible
  box of `qpjax.accel_limits.torque_accel_box` at the plant's current state (q, qd_real) with the episode's
  payload (the controller is assumed to know it, as the gravity compensation does):

  .. math::
     [a_{min}, a_{max}] = s \cdot \mathrm{box}\{a : |M(q) a + c(q, \dot q)| \le \tau_{max}\}

  (every corner of the unscaled box needs a torque within the limits; ``scale`` < 1 leaves torque for the
  servo's feedback and for the state change over the period). With ``cap`` the box is intersected with the
  constant estimate (it can then only tighten it). The position bound brakes with this box too (SPEC §2).

  Args:
    robot: the robot whose MJX model and `torque_limits` define the dynamics.
    scale: > 0, multiplies the box (static).
    cap: intersect with the episode's constant estimate (static).
    payload_offset: payload distance from the flange along the tool axis [m], as in the dynamic plant.
    refine: the Gauss-Seidel enlargement of the box (static; see `torque_accel_box`).

  Returns:
    ``limits_model(limits_est, plant_state, plant_params) -> JointLimits`` (jittable, vmappable).
  """
  from envs.robots import with_payload
  from qpjax.accel_limits import torque_accel_box, with_accel_limits
  from qpjax.errors import QpjaxError

  if not scale > 0:
    raise QpjaxError(f"torque_limits_model: scale must be > 0, got {scale!r}")
  tau = robot.torque_limits

  def limits_model(limits, state, params):
    model = with_payload(robot, params.payload, payload_offset)
    M, c = mass_and_bias(robot, state.q, state.qd, model=model)
    a_min, a_max, _ = torque_accel_box(M, c, tau.astype(M.dtype), refine=refine)
    return with_accel_limits(limits, scale * a_min.astype(limits.a_max.dtype),
                             scale * a_max.astype(limits.a_max.dtype), cap=cap)

  return limits_model


# Named models for sweeps (`experiments.sweep`: controller names like "qp@torque", "qp@lag",
# "qp@torque+lag"): limits models (configuration-dependent acceleration limits) ...
LIMITS_MODELS = {
    "torque": dict(scale=1.0, cap=False),
    "torque80": dict(scale=0.8, cap=False),
    "torque50": dict(scale=0.5, cap=False),
    "torque_cap": dict(scale=1.0, cap=True),
}
# ... and servo models (the lag-aware bound's lag and measured velocity; only for the QP controller).
SERVO_MODELS = {
    "lag": dict(coupled=True, drift=True),  # lag matrix K^-1 M + disturbance observer: the complete feedback
    "lagdiag": dict(coupled=False, drift=True),  # per-joint lags M_jj / k_j + disturbance observer (ablation)
    "lagonly": dict(coupled=False, drift=False),  # the per-joint lead point alone (ablation)
}


def make_limits_model(robot: Robot, name: str, payload_offset: float = 0.0):
  """The named limits model of `LIMITS_MODELS` for `robot`."""
  from qpjax.errors import QpjaxError
  if name not in LIMITS_MODELS:
    raise QpjaxError(f"unknown limits model {name!r}; known: {sorted(LIMITS_MODELS)}")
  return torque_limits_model(robot, payload_offset=payload_offset, **LIMITS_MODELS[name])


def make_models(robot: Robot, spec: str | None, payload_offset: float = 0.0):
  """(limits_model, servo_model) for a '+'-joined spec of `LIMITS_MODELS` / `SERVO_MODELS` names (at most
  one of each; None or '' gives (None, None)), e.g. "torque+lag".

  Raises:
    QpjaxError: an unknown name, or two models of one kind.
  """
  from qpjax.errors import QpjaxError
  limits_model = servo_model = None
  for name in [x for x in (spec or "").split("+") if x]:
    if name in LIMITS_MODELS and limits_model is None:
      limits_model = make_limits_model(robot, name, payload_offset)
    elif name in SERVO_MODELS and servo_model is None:
      servo_model = servo_lag_model(robot, payload_offset=payload_offset, **SERVO_MODELS[name])
    else:
      raise QpjaxError(f"model spec {spec!r}: {name!r} is unknown or a second model of its kind; known limits "
                       f"models {sorted(LIMITS_MODELS)}, servo models {sorted(SERVO_MODELS)}")
  return limits_model, servo_model
