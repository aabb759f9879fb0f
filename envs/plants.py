"""Plants: how commanded joint velocities become motion (SPEC section 7).

Two plants behind one interface, `Plant(init, step)`:

* `kinematic_plant(integration)` -- the paper's simulator. The command is clipped to the robot's TRUE
  acceleration limits (relative to the previously realised velocity) and then to its TRUE velocity limits
  (a `JointLimits` separate from the controller's estimate); positions integrate by holding
  (q += h qd) or by the linear ramp of SPEC section 2 (q += h (qd_prev + qd) / 2); a joint whose new
  position would pass a true position limit stops exactly there (its realised velocity is set to 0) and
  the event is counted.
* `dynamic_plant(robot, n_substeps)` -- `mjx.step` of the MJCF with its velocity servos and torque limits,
  `n_substeps` physics steps per control period (physics timestep h / n_substeps), joints unlimited in the
  simulator, contacts off, an optional payload at the flange (`envs.robots.with_payload`, traced). Joints
  are not stopped; crossings of the true limits are recorded. Differentiable in forward and reverse mode.

Both are pure functions of pytrees; batching by `jax.vmap`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs.robots import Robot, with_payload
from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits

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
    data: the `mjx.Data` of the dynamic plant, None for the kinematic plant.
  """

  q: jax.Array
  qd: jax.Array
  data: Any = None


class PlantEvents(NamedTuple):
  """What happened during one control period.

  Attributes:
    hit: (n,) bool, the joint is at/over a true position limit after the step (kinematic: stopped there).
    crossing: (n,) >= 0, how far past the true limit [rad]: kinematic -- the distance the unconstrained
      integration would have gone past it; dynamic -- the actual distance past it.
    qd_exec: (n,) the velocity the plant executed [rad/s] (kinematic: the clipped command; dynamic: the
      mean velocity over the period, (q_new - q) / h).
  """

  hit: jax.Array
  crossing: jax.Array
  qd_exec: jax.Array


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
  dq = h * qd if integration == "hold" else 0.5 * h * (qd_prev + qd)
  q_free = q + dq
  over = jnp.maximum(q_free - limits.q_max, 0.0)
  under = jnp.maximum(limits.q_min - q_free, 0.0)
  hit = (over > 0) | (under > 0)
  q_new = jnp.clip(q_free, limits.q_min, limits.q_max)
  qd_real = jnp.where(hit, 0.0, qd)
  return q_new, qd_real, PlantEvents(hit=hit, crossing=over + under, qd_exec=qd)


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


def dynamic_step(model: mjx.Model, data: mjx.Data, qd_cmd: jax.Array, h, *, n_substeps: int) -> mjx.Data:
  """Advance the MJX model by one control period h [s] in `n_substeps` (static) equal physics steps.

  The velocity servos receive ctrl = qd_cmd [rad/s] (held over the period). Differentiable (scan of
  mjx.step; no constraints: joints unlimited, contacts off).
  """
  model = model.replace(opt=model.opt.replace(timestep=jnp.asarray(h, model.opt.timestep.dtype) / n_substeps))
  data = data.replace(ctrl=jnp.asarray(qd_cmd, data.ctrl.dtype))

  def body(d, _):
    return mjx.step(model, d), None

  data, _ = jax.lax.scan(body, data, None, length=n_substeps)
  return data


def dynamic_plant(robot: Robot, n_substeps: int = 5, payload_offset: float = 0.0) -> Plant:
  """The MJX dynamic plant (SPEC section 7) as a `Plant`.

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
  n_substeps = int(n_substeps)

  def init(q0, params: PlantParams, qd0=None) -> PlantState:
    del params
    m = robot.mjx_model
    q0 = jnp.asarray(q0, m.body_mass.dtype)
    qd0 = jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0, q0.dtype)
    d = mjx.make_data(m).replace(qpos=q0, qvel=qd0)
    return PlantState(q=q0, qd=qd0, data=d)

  def step(state: PlantState, qd_cmd, h, params: PlantParams):
    m = with_payload(robot, params.payload, payload_offset)
    d = dynamic_step(m, state.data, qd_cmd, h, n_substeps=n_substeps)
    q, qd = d.qpos, d.qvel
    lim = params.limits
    over = jnp.maximum(q - lim.q_max, 0.0)
    under = jnp.maximum(lim.q_min - q, 0.0)
    ev = PlantEvents(hit=(over > 0) | (under > 0), crossing=over + under, qd_exec=(q - state.q) / h)
    return PlantState(q=q, qd=qd, data=d), ev

  return Plant(init=init, step=step, name=f"dynamic-{n_substeps}")
