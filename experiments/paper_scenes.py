"""Scene choices for the four experiments of the paper (SPEC section 8), with the reasons for each.

Everything here is a concrete number; `experiments/paper.py` only reads it. The numbers were chosen to
produce the phenomenon each experiment is about (SPEC 8: "choose concrete initial poses and targets that
produce each phenomenon"), using ONLY the scene geometry and the behaviour of the inverse-Jacobian
baseline as the selection criterion (never the outcome of the QP controller or of the avoidance
baselines). How each was found is written next to it; where the search did not give what the paper
describes, docs/paper_results.md says so.

Conventions: joint order S1 S2 S3 E1 E2 W1 W2 (joint 4 = E1, index 3); radians; control period h [s];
IBVS gain lam [1/s]; the cube scene of `envs.ibvs` (f = 800 px, 640 x 480, corners 4 and 7: two diagonal
corners of the top face); the RoboCatcher scene of `envs.robocatcher`.

Plant limits (the kinematic plant's TRUE limits, `plant_limits`):
  * "fast":      the PA10's real position limits (hard stops), velocity/acceleration limits 1e6 (not
                 binding) -- the paper's first experiment ignores dynamics (8.1);
  * "real":      the PA10's data-sheet position, velocity and acceleration limits (8.2, 8.3, 8.4);
  * "unlimited": real position limits, velocity/acceleration 1e6 (the paper's Fig. 12 run, 8.3).
The controllers always get the robot's data-sheet limits (`robot.limits`); only the QP uses v/a.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from qpjax.limits import JointLimits

HUGE = 1e6  # "no limit" for velocities [rad/s] and accelerations [rad/s^2]


@dataclasses.dataclass(frozen=True)
class IbvsCase:
  """One IBVS experiment: cube scene, start configuration, target, plant, horizon."""

  name: str
  title: str
  cube_center: tuple
  q0: tuple
  q_target: tuple | None  # target given as a configuration (features seen from it) ...
  swap_features: bool  # ... or as the start features with the two points swapped (8.3)
  plant: str  # key of `plant_limits`
  lam: float
  h: float
  T: int  # default steps (CPU-sized)
  why: str


# --------------------------------------------------------------------------- 8.1 / 8.2 joint limits
# Found by a small random search (kept out of the repository; 7 batches of 4-64 candidates, scored by the
# inverse Jacobian ONLY, run with unlimited true positions, 800 steps): start and target both random around
# HOME_Q with the cube 0.50 m in front of the base, the start's E1 in 0.75-0.90 of its range, the target's E1
# at most 0.97 of it (so the target view is reachable inside the limits), both views inside the image.
# This pair was the only candidate of ~250 whose inverse-Jacobian path reached E1's upper limit (1.000 of
# the range); no straight-above/oblique "zoom" task of the earlier grid batches got beyond 0.99.
# See docs/paper_results.md for why the least-norm law A^+ b avoids E1 so well.
CUBE_81 = (0.50, 0.0, 0.025)
Q0_81 = (0.235, 0.075, -0.462, 2.12, 0.524, 0.842, -0.372)
QT_81 = (-0.257, -0.321, -0.902, 2.319, 0.534, 1.274, 0.08)

JOINT_LIMITS = IbvsCase(
    name="joint_limits", title="8.1 joint limits (plant: real positions, no v/a limits)",
    cube_center=CUBE_81, q0=Q0_81, q_target=QT_81, swap_features=False, plant="fast", lam=1.0, h=0.01,
    T=800,
    why="straight-line feature motion whose least-norm joint motion bends the elbow E1 up to its limit; "
        "start E1 = 0.887, target configuration E1 = 0.970 of the range (both inside the limits).")

VELOCITY_LIMITS = dataclasses.replace(
    JOINT_LIMITS, name="velocity_limits", title="8.2 joint limits + real v/a limits in the plant",
    plant="real", why="the 8.1 task, with the PA10's real velocity and acceleration limits imposed by the plant.")

# --------------------------------------------------------------------------- 8.3 singularity
# The scene's home pose looks straight down at the default cube (0.65 m in front of the base) from 0.40 m;
# the two tracked corners are a diagonal of the top face. The target swaps their image positions (a 180 deg
# rotation about the optical axis, Chaumette 1998): the IBVS law answers with a pure camera retreat, i.e.
# the camera rises vertically until the arm is stretched (boundary singularity, wrist ~0.95 m from the
# shoulder). Not tuned: the camera is 1.6 mm off the cube's centre at HOME_Q, so the two points are not
# exactly symmetric about the image centre (which would make any rotation useless to a least-squares law).
HOME_Q = (0.0, 0.4, 0.0, 1.5, 0.0, 1.24159265, 0.0)  # = envs.ibvs.HOME_Q

SINGULARITY = IbvsCase(
    name="singularity", title="8.3 singularity (swap the two corners; plant: real limits)",
    cube_center=(0.65, 0.0, 0.025), q0=HOME_Q, q_target=None, swap_features=True, plant="real", lam=1.0,
    h=0.01, T=800, why="180 deg rotation about the optical axis -> camera retreat -> stretched arm.")

SINGULARITY_UNLIMITED = dataclasses.replace(
    SINGULARITY, name="singularity_unlimited",
    title="8.3 singularity, plant v/a limits removed (Fig. 12)", plant="unlimited", T=200,
    why="as 8.3 without the plant's velocity/acceleration limits: shows the commanded joint-1 velocity.")

IBVS_CASES = (JOINT_LIMITS, VELOCITY_LIMITS, SINGULARITY, SINGULARITY_UNLIMITED)


# --------------------------------------------------------------------------- 8.4 RoboCatcher
@dataclasses.dataclass(frozen=True)
class RoboCatcherCase:
  name: str
  title: str
  q0: tuple
  center: tuple
  radius: float
  omega: float
  phase: float
  height: float
  lam: float
  h: float
  T: int
  plant: str
  why: str


# The paper's geometry: circle of radius 0.45 m centred 0.83 m in front of the base, tool (flange) 0.30 m
# above the car (envs.robocatcher default), approach axis down. With the tool pointing down the wrist
# centre is 0.08 m above the flange, so the car is reachable while its distance from the base axis is below
# ~0.95 m: the half circle x > 0.83 m (angles -89..89 deg) is out of reach; the nearest point (0.38 m from
# the base) needs E1 ~ 133 deg of its 137 deg limit. The car starts at 100 deg (just inside the reachable
# half, moving counter-clockwise toward the base), at 0.5 rad/s (one lap = 12.6 s = 1257 steps of 10 ms);
# T covers 1.1 laps so that the car is back in reach at the end. The robot starts at HOME_Q (tool above
# (0.65, 0), 0.49 m high), not on the car, as in the paper's Fig. 15 (the loop at the start).
ROBOCATCHER = RoboCatcherCase(
    name="robocatcher", title="8.4 RoboCatcher (PBVS, plant: real limits)", q0=HOME_Q,
    center=(0.83, 0.0, 0.0), radius=0.45, omega=0.5, phase=float(np.radians(100.0)), height=0.3, lam=2.0,
    h=0.01, T=1400, plant="real",
    why="car circle partly out of reach (boundary singularity) and partly close to the base (elbow limit).")


def plant_limits(robot_limits: JointLimits, kind: str) -> JointLimits:
  """The kinematic plant's TRUE limits for `kind` in {'fast', 'real', 'unlimited'} (see module doc)."""
  if kind == "real":
    return robot_limits
  if kind in ("fast", "unlimited"):
    one = np.ones_like(np.asarray(robot_limits.v_max))
    return robot_limits.replace(v_max=HUGE * one, a_max=HUGE * one, a_min=-HUGE * one)
  raise ValueError(f"unknown plant kind {kind!r}")
