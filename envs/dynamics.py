"""Joint-space dynamics terms of a `Robot` with MJX (jittable, vmappable): M(q) and c(q, qd).

    M(q) qdd + c(q, qd) = tau_actuator,     c = qfrc_bias - qfrc_passive

M includes the motors' armature; c holds gravity, Coriolis and centrifugal forces minus the passive
forces (joint damping). For the PA10 MJCF the gravity compensation is delivered by the actuators
(actuatorgravcomp), so it is part of tau_actuator, whose TOTAL is clipped to the torque limits: gravity
stays in c and consumes torque. These feed `qpjax.accel_limits.torque_accel_box`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs.robots import Robot


def mass_and_bias(robot: Robot, q: jax.Array, qd: jax.Array | None = None, model: mjx.Model | None = None):
  """(M (n, n), c (n,)) at (q, qd) (qd defaults to 0). `model` overrides the robot's MJX model
  (e.g. `envs.robots.with_payload(robot, mass)`)."""
  m = robot.mjx_model if model is None else model
  q = jnp.asarray(q, m.body_mass.dtype)
  qd = jnp.zeros_like(q) if qd is None else jnp.asarray(qd, q.dtype)
  d = mjx.make_data(m).replace(qpos=q, qvel=qd)
  d = mjx.kinematics(m, d)
  d = mjx.com_pos(m, d)
  d = mjx.crb(m, d)
  d = mjx.com_vel(m, d)
  d = mjx.passive(m, d)
  d = mjx.rne(m, d)
  M = mjx.full_m(m, d)
  return M, d.qfrc_bias - d.qfrc_passive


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


# Named limits models for sweeps (`experiments.sweep`: controller names like "qp@torque").
LIMITS_MODELS = {
    "torque": dict(scale=1.0, cap=False),
    "torque80": dict(scale=0.8, cap=False),
    "torque50": dict(scale=0.5, cap=False),
    "torque_cap": dict(scale=1.0, cap=True),
}


def make_limits_model(robot: Robot, name: str, payload_offset: float = 0.0):
  """The named limits model of `LIMITS_MODELS` for `robot`."""
  from qpjax.errors import QpjaxError
  if name not in LIMITS_MODELS:
    raise QpjaxError(f"unknown limits model {name!r}; known: {sorted(LIMITS_MODELS)}")
  return torque_limits_model(robot, payload_offset=payload_offset, **LIMITS_MODELS[name])
