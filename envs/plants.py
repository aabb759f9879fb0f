"""Plants: how commanded joint velocities become motion (SPEC section 7).

Three plants behind one interface, `Plant(init, step)`:

* `kinematic_plant(integration)` -- the paper's simulator. The command is clipped to the robot's TRUE
  acceleration limits (relative to the previously realised velocity) and then to its TRUE velocity limits
  (a `JointLimits` separate from the controller's estimate); positions integrate by holding
  (q += h qd) or by the linear ramp of SPEC section 2 (q += h (qd_prev + qd) / 2); a joint whose new
  position would pass a true position limit stops exactly there (its realised velocity is set to 0) and
  the event is counted.
* `lag_plant(tau)` -- the reference plant of the lag-aware bound (`docs/lag_bounds.md`): per joint a
  first-order velocity servo that saturates at the TRUE accelerations,
  qdd = clip((u - qd) / tau, a_min, a_max), integrated exactly over the period with the command u held;
  joints are not stopped; crossings (the extreme position inside the period) are recorded.
* `dynamic_plant(robot, n_substeps)` -- the MJCF's physics step (`envs.multibody.step`, equal to `mjx.step`
  for this class of models) with its velocity servos and torque limits,
  `n_substeps` physics steps per control period (physics timestep h / n_substeps), joints unlimited in the
  simulator, contacts off, an optional payload at the flange (`envs.robots.with_payload`, traced). Joints
  are not stopped; crossings of the true limits are recorded at every physics substep (the worst excursion
  inside the period), and so is torque saturation. Differentiable in forward and reverse mode.

All are pure functions of pytrees; batching by `jax.vmap`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs import multibody
from envs.robots import Robot, with_payload
from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits
from qpjax.numerics import match_varying, safe_div

INTEGRATIONS = ("hold", "ramp")


class PlantParams(NamedTuple):
  """Per-episode plant parameters (traced, vmappable).

  Attributes:
    limits: the robot's TRUE `JointLimits` (positions: hard stops / crossing reference; velocity and
      acceleration: the kinematic plant's clipping).
    payload: () payload mass at the flange [kg] (dynamic plant only).
  """

  limits: JointLimits
  payload: jax.Array


class PlantState(NamedTuple):
  """State of a plant.

  Attributes:
    q: (n,) joint positions [rad].
    qd: (n,) realised joint velocities at the end of the last period [rad/s].
    data: the dynamic plant's last physics step (`envs.multibody.StepData`), None for the other plants.
  """

  q: jax.Array
  qd: jax.Array
  data: Any = None


class PlantEvents(NamedTuple):
  """What happened during one control period.

  Attributes:
    hit: (n,) bool, the joint is at/over a true position limit after the step (kinematic: stopped there).
    crossing: (n,) >= 0, how far past the true limit [rad]: kinematic -- the distance the unconstrained
      integration would have gone past it; lag and dynamic -- the largest distance past it at any time
      (lag: exact) or physics substep (dynamic) inside the period.
    qd_exec: (n,) the velocity the plant executed [rad/s] (kinematic: the clipped command; lag and dynamic:
      the mean velocity over the period, (q_new - q) / h).
    saturated: (n,) bool, the actuator could not do what was asked during the period: kinematic -- the
      command was clipped by the true velocity / acceleration limits; lag -- the servo's acceleration was at
      a true limit; dynamic -- the joint's total actuator torque was at its limit in some physics substep.
  """

  hit: jax.Array
  crossing: jax.Array
  qd_exec: jax.Array
  saturated: jax.Array


@dataclasses.dataclass(frozen=True)
class Plant:
  """A plant: `init(q0, params) -> PlantState`, `step(state, qd_cmd, h, params) -> (PlantState, PlantEvents)`."""

  init: Callable[..., PlantState]
  step: Callable[..., tuple[PlantState, PlantEvents]]
  name: str


def kinematic_step(limits: JointLimits, q: jax.Array, qd_prev: jax.Array, qd_cmd: jax.Array, h,
                   *, integration: str = "ramp") -> tuple[jax.Array, jax.Array, PlantEvents]:
  """One period of the kinematic plant (SPEC section 7).

  Args:
    limits: TRUE joint limits.
    q: (n,) positions [rad]; qd_prev: (n,) realised velocity of the previous period [rad/s].
    qd_cmd: (n,) commanded velocity [rad/s].
    h: control period [s].
    integration: 'hold' (q += h qd) or 'ramp' (q += h (qd_prev + qd) / 2) (static).

  Returns:
    q_new (n,), qd_real (n,) (0 for joints stopped at a limit), events.
  """
  if integration not in INTEGRATIONS:
    raise QpjaxError(f"integration must be one of {INTEGRATIONS}, got {integration!r}")
  qd = jnp.clip(qd_cmd, qd_prev + h * limits.a_min, qd_prev + h * limits.a_max)
  qd = jnp.clip(qd, -limits.v_max, limits.v_max)
  qd = jnp.where(jnp.isfinite(qd), qd, 0.0)
  saturated = qd != qd_cmd
  dq = h * qd if integration == "hold" else 0.5 * h * (qd_prev + qd)
  q_free = q + dq
  over = jnp.maximum(q_free - limits.q_max, 0.0)
  under = jnp.maximum(limits.q_min - q_free, 0.0)
  hit = (over > 0) | (under > 0)
  q_new = jnp.clip(q_free, limits.q_min, limits.q_max)
  qd_real = jnp.where(hit, 0.0, qd)
  return q_new, qd_real, PlantEvents(hit=hit, crossing=over + under, qd_exec=qd, saturated=saturated)


def kinematic_plant(integration: str = "ramp") -> Plant:
  """The kinematic plant (paper's simulator) as a `Plant`; `integration` is 'hold' or 'ramp' (static)."""
  if integration not in INTEGRATIONS:
    raise QpjaxError(f"integration must be one of {INTEGRATIONS}, got {integration!r}")

  def init(q0, params: PlantParams, qd0=None) -> PlantState:
    del params
    q0 = jnp.asarray(q0)
    return PlantState(q=q0, qd=jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0))

  def step(state: PlantState, qd_cmd, h, params: PlantParams):
    q, qd, ev = kinematic_step(params.limits, state.q, state.qd, qd_cmd, h, integration=integration)
    return PlantState(q=q, qd=qd), ev

  return Plant(init=init, step=step, name=f"kinematic-{integration}")


def lag_step(limits: JointLimits, q: jax.Array, qd: jax.Array, u: jax.Array, tau: jax.Array, h):
  r"""One period of the first-order saturating velocity servo, integrated exactly (the reference plant of
  `docs/lag_bounds.md`).

  .. math::
     \ddot q = \mathrm{clip}((u - \dot q)/\tau,\ a_{min},\ a_{max}),

  u held over the period. While the servo is saturated the velocity ramps at the limit; once
  :math:`|u - \dot q| \le \tau |a|` it approaches u exponentially, and stays unsaturated (the error only
  shrinks). tau = 0 is the rate-limited plant (the velocity ramps to u at the true acceleration).

  Args:
    limits: TRUE joint limits (a_min, a_max used; positions only for nothing here).
    q, qd: (n,) position [rad] and velocity [rad/s] at the start of the period.
    u: (n,) commanded velocity [rad/s]; tau: (n,) or () time constant [s] >= 0; h: period [s].

  Returns:
    (q_new, qd_new, q_top, q_bottom, saturated): the state at the end of the period, the largest and the
    smallest position inside it (where the velocity changes sign), and whether it was saturated.
  """
  tau = jnp.broadcast_to(jnp.asarray(tau, q.dtype), q.shape)
  e0 = u - qd
  acc = jnp.where(e0 > tau * limits.a_max, limits.a_max, jnp.where(e0 < tau * limits.a_min, limits.a_min, 0.0))
  sat = acc != 0
  acc_s = jnp.where(sat, acc, 1.0)
  t1 = jnp.minimum(jnp.where(sat, (e0 - tau * acc) / acc_s, 0.0), h)  # saturated phase
  qd1 = qd + acc * t1
  q1 = q + qd * t1 + 0.5 * acc * t1 * t1
  t2 = h - t1  # exponential phase
  tau_s = jnp.where(tau > 0, tau, 1.0)
  decay = jnp.where(tau > 0, jnp.exp(-t2 / tau_s), jnp.where(t2 > 0, 0.0, 1.0))  # tau = 0: at u once t2 > 0
  e1 = u - qd1
  qd_new = u - e1 * decay
  q_new = q1 + u * t2 - e1 * tau * (1.0 - decay)
  # extremes where the velocity crosses 0: in the ramp (t = -qd / acc), or in the exponential phase
  # (qd(t) = u - e1 exp(-t / tau) = 0 at t = tau log(e1 / u) when e1 / u > 1)
  tz = -qd / acc_s
  in1 = sat & (tz > 0) & (tz < t1)
  qz1 = q + qd * tz + 0.5 * acc * tz * tz
  r = safe_div(e1, u)
  tz2 = tau * jnp.log(jnp.where(r > 1, r, 2.0))
  in2 = (r > 1) & (tau > 0) & (tz2 < t2)
  qz2 = q1 + u * tz2 - e1 * tau * (1.0 - jnp.exp(-tz2 / tau_s))
  cand = jnp.stack([q, q_new, jnp.where(in1, qz1, q), jnp.where(in2, qz2, q)])
  return q_new, qd_new, jnp.max(cand, 0), jnp.min(cand, 0), sat


def lag_plant(tau) -> Plant:
  """The first-order saturating servo (`lag_step`) as a `Plant`; `tau` [s] () or (n,), >= 0 (closed over).

  Its true accelerations are the episode's TRUE limits (`PlantParams.limits`); joints are not stopped.
  """
  tau_np = np.asarray(tau, dtype=float)
  if not np.all(np.isfinite(tau_np)) or np.any(tau_np < 0):
    raise QpjaxError(f"lag_plant: tau must be finite and >= 0 [s], got {tau!r}")

  def init(q0, params: PlantParams, qd0=None) -> PlantState:
    del params
    q0 = jnp.asarray(q0)
    return PlantState(q=q0, qd=jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0))

  def step(state: PlantState, qd_cmd, h, params: PlantParams):
    lim = params.limits
    q, qd, top, bottom, sat = lag_step(lim, state.q, state.qd, qd_cmd, jnp.asarray(tau_np, state.q.dtype), h)
    crossing = jnp.maximum(jnp.maximum(top - lim.q_max, lim.q_min - bottom), 0.0)
    ev = PlantEvents(hit=crossing > 0, crossing=crossing, qd_exec=(q - state.q) / h, saturated=sat)
    return PlantState(q=q, qd=qd), ev

  return Plant(init=init, step=step, name="lag")


SATURATION_RTOL = 1e-9  # a joint is torque-saturated at |torque| >= (1 - this) x its limit (rounding)


def torque_saturated(qfrc_actuator: jax.Array, torque_limits: jax.Array) -> jax.Array:
  """(n,) bool: the actuator torque reached its limit, |qfrc_actuator| >= (1 - SATURATION_RTOL) torque_limits."""
  return jnp.abs(qfrc_actuator) >= torque_limits * (1.0 - SATURATION_RTOL)


def substeps_for(robot: Robot, h) -> int:
  """The fewest physics steps per control period h [s] with each at most the robot's MJCF timestep:
  max(1, ceil(h / timestep)), the ratio rounded down by 1e-9 first so that h = 0.01 s at 0.002 s gives 5, not 6."""
  return max(1, math.ceil(float(h) / robot.timestep - 1e-9))


def dynamic_period(model: mjx.Model, data: multibody.StepData, qd_cmd: jax.Array, h, *, n_substeps: int,
                   torque_limits: jax.Array | None = None):
  """Advance the model by one control period h [s] in `n_substeps` (static) equal physics steps.

  The velocity servos receive ctrl = qd_cmd [rad/s] (held over the period). Differentiable (scan of
  `envs.multibody.step`; no constraints: joints unlimited, contacts off).

  Returns:
    (data, q_top (n,), q_bottom (n,), saturated (n,)): the `StepData` of the period's last physics step,
    the largest and smallest joint positions over its physics substeps (and its start), and whether the
    total actuator torque |qfrc_actuator| reached `torque_limits` in some substep (all False without limits).
  """
  model = model.replace(opt=model.opt.replace(timestep=jnp.asarray(h, model.opt.timestep.dtype) / n_substeps))
  u = jnp.asarray(qd_cmd, data.qpos.dtype)
  tl = None if torque_limits is None else jnp.asarray(torque_limits, data.qpos.dtype)

  def body(c, _):
    d, top, bottom, sat = c
    d = multibody.step(model, d.qpos, d.qvel, u)
    if tl is not None:  # the force the step applied, computed at the substep's start
      sat = sat | torque_saturated(d.qfrc_actuator, tl)
    return (d, jnp.maximum(top, d.qpos), jnp.minimum(bottom, d.qpos), sat), None

  c0 = (data._replace(ctrl=u), data.qpos, data.qpos, jnp.zeros(data.qpos.shape, bool))
  c0 = match_varying(c0, data, u, model.opt.timestep)  # the cleared flag typed as the data (under jax.shard_map)
  (data, top, bottom, sat), _ = jax.lax.scan(body, c0, None, length=n_substeps)
  return data, top, bottom, sat


def initial_data(q0: jax.Array, qd0: jax.Array | None = None) -> multibody.StepData:
  """The dynamic plant's data at rest-or-moving start (q0, qd0): no control, acceleration or torque yet."""
  qd0 = jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0, q0.dtype)
  z = jnp.zeros_like(q0)
  return multibody.StepData(qpos=q0, qvel=qd0, ctrl=z, qacc=z, qfrc_actuator=z)


def dynamic_step(model: mjx.Model, data: multibody.StepData, qd_cmd: jax.Array, h, *,
                 n_substeps: int) -> multibody.StepData:
  """`dynamic_period` without the extremes: the `StepData` after one control period."""
  return dynamic_period(model, data, qd_cmd, h, n_substeps=n_substeps)[0]


def dynamic_plant(robot: Robot, n_substeps: int = 5, payload_offset: float = 0.0) -> Plant:
  """The dynamic plant (SPEC section 7) as a `Plant`: the MJCF's physics (`envs.multibody.step`, checked
  against `mjx.step`), `n_substeps` steps per control period.

  Args:
    robot: the robot (its MJCF must have one velocity-servo actuator per joint, in joint order).
    n_substeps: physics steps per control period (static); with h = 0.01 s and 5 substeps the physics
      timestep is the MJCF's 0.002 s. Keep h / n_substeps <= 0.002 s for the PA10 servos' stability.
    payload_offset: payload distance from the flange along the tool axis [m] (static).
  """
  if int(n_substeps) < 1:
    raise QpjaxError(f"n_substeps must be >= 1, got {n_substeps!r}")
  if robot.mj_model.nu != robot.n:
    raise QpjaxError(f"robot {robot.name!r}: dynamic plant needs one actuator per joint, got nu = "
                     f"{robot.mj_model.nu}")
  try:
    multibody.check_model(robot.mj_model, dynamics=True)
  except QpjaxError as e:
    raise QpjaxError(f"robot {robot.name!r}: dynamic plant: {e}") from None
  n_substeps = int(n_substeps)

  def init(q0, params: PlantParams, qd0=None) -> PlantState:
    del params
    m = robot.mjx_model
    q0 = jnp.asarray(q0, m.body_mass.dtype)
    qd0 = jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0, q0.dtype)
    return PlantState(q=q0, qd=qd0, data=initial_data(q0, qd0))

  def step(state: PlantState, qd_cmd, h, params: PlantParams):
    m = with_payload(robot, params.payload, payload_offset)
    d, top, bottom, sat = dynamic_period(m, state.data, qd_cmd, h, n_substeps=n_substeps,
                                         torque_limits=robot.torque_limits)
    q, qd = d.qpos, d.qvel
    lim = params.limits
    crossing = jnp.maximum(jnp.maximum(top - lim.q_max, lim.q_min - bottom), 0.0)
    ev = PlantEvents(hit=crossing > 0, crossing=crossing, qd_exec=(q - state.q) / h, saturated=sat)
    return PlantState(q=q, qd=qd, data=d), ev

  return Plant(init=init, step=step, name=f"dynamic-{n_substeps}")
