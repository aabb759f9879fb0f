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
