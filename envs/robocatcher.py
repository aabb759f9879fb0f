"""The RoboCatcher PBVS scene (SPEC section 8.4): keep the tool above a car driving a circle.

The car drives a circle of radius 0.45 m centred 0.83 m in front of the robot base, in the floor plane
(z = 0), at angular speed `omega` [rad/s]. A stationary camera measures its position (modelled here as
the exact position). The tool (the PA10 flange) must stay `height` above the car with its approach axis
(flange z) pointing straight down; roll about that axis is free, so the task has 5 rows
(`qpjax.servo.pbvs_task`) and leaves 2 of the 7 joints redundant. Parts of the circle are out of reach
(boundary singularity) and parts are so close to the base that the elbow needs joint-limit avoidance.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs.robots import Robot, kinematics, load_pa10
from qpjax import servo
from qpjax.errors import QpjaxError


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RoboCatcherScene:
  """Attributes: robot; center (3,) [m]; radius, omega [rad/s], phase [rad], height [m], lam [1/s] ()."""

  robot: Robot
  center: jax.Array
  radius: jax.Array
  omega: jax.Array
  phase: jax.Array
  height: jax.Array
  lam: jax.Array


def make_robocatcher_scene(robot: Robot | None = None, *, center=(0.83, 0.0, 0.0), radius=0.45, omega=0.5,
                           phase=0.0, height=0.3, lam=2.0) -> RoboCatcherScene:
  """Build the scene; raises `QpjaxError` for a non-positive radius, height or gain."""
  for name, val in (("radius", radius), ("height", height), ("lam", lam)):
    if not np.isfinite(val) or val <= 0:
      raise QpjaxError(f"make_robocatcher_scene: {name} must be positive, got {val!r}")
  f = lambda x: jnp.asarray(x, dtype=float)
  return RoboCatcherScene(robot=load_pa10() if robot is None else robot, center=f(center), radius=f(radius),
                          omega=f(omega), phase=f(phase), height=f(height), lam=f(lam))


def car_state(scene: RoboCatcherScene, t) -> tuple[jax.Array, jax.Array]:
  """Car position (3,) [m] and velocity (3,) [m/s] at time t [s] (jittable)."""
  a = scene.phase + scene.omega * t
  p = scene.center + scene.radius * jnp.stack([jnp.cos(a), jnp.sin(a), jnp.zeros_like(a)])
  v = scene.radius * scene.omega * jnp.stack([-jnp.sin(a), jnp.cos(a), jnp.zeros_like(a)])
  return p, v


def task(scene: RoboCatcherScene, q: jax.Array, t) -> tuple[jax.Array, jax.Array]:
  """PBVS task (A (5, n), b (5,)) at configuration q and time t: tool `height` above the car, axis down,
  with the car's velocity fed forward (jittable; SPEC sections 5 and 8.4)."""
  k = kinematics(scene.robot, q)
  p_car, v_car = car_state(scene, t)
  target = p_car + jnp.array([0.0, 0.0, 1.0]) * scene.height
  return servo.pbvs_task(k.pos, k.rot, k.jac, target, scene.lam, v_target=v_car)


def tracking_error(scene: RoboCatcherScene, q: jax.Array, t) -> jax.Array:
  """() horizontal tool-car distance [m] (the paper's Fig. 16 quantity)."""
  k = kinematics(scene.robot, q)
  p_car, _ = car_state(scene, t)
  return jnp.linalg.norm(k.pos[:2] - p_car[:2])
