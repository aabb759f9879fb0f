"""The robot catalog: every robot the envs can load, in one explicit table (`ROBOTS`), and its cube scene.

Layering (each module imports only those to its left; nothing is registered by an import):

    robots (Robot, kinematics, load_pa10)  <-  arms (URDF arms), ibvs (cube scene, HOME_Q, cube placement)
        <-  catalog (this module: which robots exist, their home pose, their MJCF spec, their scene)
        <-  render, experiments

* `load_robot(name)`: the `Robot` of a catalog name ("pa10", "panda", "ur5", "kinova");
* `home_q(robot)`: its home pose (the PA10's is `envs.ibvs.HOME_Q`, the arms' `envs.arms.ARM_HOME`);
* `make_scene(robot)`: its IBVS cube scene -- the PA10 with the default cube `envs.ibvs.CUBE_CENTER` (which
  `HOME_Q` looks at), every other robot with the cube placed under its camera at its home pose
  (`envs.ibvs.place_cube_scene`);
* `robot_mjspec(name)`: the editable MJCF spec (for `envs.render`).

`register_robot(name, loader, ...)` adds a row at run time (for robots defined outside this package).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import mujoco
import numpy as np

from envs import arms, ibvs
from envs.robots import Robot, load_pa10, pa10_mjspec
from qpjax.errors import QpjaxError


@dataclasses.dataclass(frozen=True)
class RobotEntry:
  """One row of the catalog.

  Attributes:
    load: () -> `Robot` (reads the MJCF/URDF; host side, ~0.1-1 s).
    home: (n,) home configuration [rad], the camera looking down at the floor; None if the robot has none.
    mjspec: () -> editable `mujoco.MjSpec` of the same model (rendering); None if not available.
    cube_center: (3,) [m] a fixed cube for `make_scene`; None: the cube is placed under the camera at `home`.
  """

  load: Callable[[], Robot]
  home: tuple | None = None
  mjspec: Callable[[], mujoco.MjSpec] | None = None
  cube_center: tuple | None = None


def _arm_mjspec(name: str) -> mujoco.MjSpec:
  return arms.arm_spec(name)[0]


ROBOTS: dict[str, RobotEntry] = {
    "pa10": RobotEntry(load=load_pa10, home=ibvs.HOME_Q, mjspec=pa10_mjspec, cube_center=ibvs.CUBE_CENTER),
    "panda": RobotEntry(load=arms.load_panda, home=arms.ARM_HOME["panda"],
                        mjspec=functools.partial(_arm_mjspec, "panda")),
    "ur5": RobotEntry(load=arms.load_ur5, home=arms.ARM_HOME["ur5"], mjspec=functools.partial(_arm_mjspec, "ur5")),
    "kinova": RobotEntry(load=arms.load_kinova, home=arms.ARM_HOME["kinova"],
                         mjspec=functools.partial(_arm_mjspec, "kinova")),
}


def entry(name: str) -> RobotEntry:
  """The catalog row of `name`.

  Raises:
    QpjaxError: unknown name (the message lists the known ones).
  """
  if name not in ROBOTS:
    raise QpjaxError(f"unknown robot {name!r}; known robots: {sorted(ROBOTS)}")
  return ROBOTS[name]


def register_robot(name: str, loader: Callable[[], Robot], *, home=None, mjspec=None, cube_center=None) -> None:
  """Add (or replace) a row of `ROBOTS` (the arguments are the `RobotEntry` fields)."""
  ROBOTS[name] = RobotEntry(load=loader, home=None if home is None else tuple(float(x) for x in home),
                            mjspec=mjspec, cube_center=cube_center)


def load_robot(name: str) -> Robot:
  """Load a robot of the catalog by name ('pa10', 'panda', 'ur5', 'kinova', or one added by `register_robot`).

  Raises:
    QpjaxError: unknown name (the message lists the known ones).
  """
  return entry(name).load()


def _robot(robot: Robot | str) -> Robot:
  return load_robot(robot) if isinstance(robot, str) else robot


def home_q(robot: Robot | str) -> np.ndarray:
  """The (n,) home configuration [rad] of a robot (a `Robot` or a catalog name), as a float array.

  Raises:
    QpjaxError: the robot is not in the catalog or has no home pose.
  """
  name = robot if isinstance(robot, str) else robot.name
  home = ROBOTS[name].home if name in ROBOTS else None
  if home is None:
    known = sorted(k for k, v in ROBOTS.items() if v.home is not None)
    raise QpjaxError(f"no home pose for robot {name!r}; known: {known}")
  return np.array(home, float)


def robot_mjspec(name: str) -> mujoco.MjSpec:
  """The editable MJCF spec of a catalog robot (a fresh one each call).

  Raises:
    QpjaxError: unknown robot, or one registered without a spec.
  """
  e = entry(name)
  if e.mjspec is None:
    raise QpjaxError(f"robot {name!r} was registered without an MJCF spec")
  return e.mjspec()


def make_scene(robot: Robot | str, q_home=None, *, cube_size: float = 0.05, **kw) -> ibvs.IbvsScene:
  """The IBVS cube scene of a robot (a `Robot` or a catalog name).

  Without `q_home`, a robot with a fixed `cube_center` in its row (the PA10) gets that cube; any other robot
  gets the cube on the floor under its camera at its home pose. With `q_home`, the cube goes under the camera
  at `q_home` (any robot with an eye camera, in the catalog or not).

  Args:
    robot: a `Robot` or a catalog name.
    q_home: (n,) configuration to place the cube for (see above).
    cube_size: cube edge [m].
    **kw: passed to `envs.ibvs.make_ibvs_scene` (f, width, height, lam, corners, interface).

  Raises:
    QpjaxError: unknown robot or no home pose; the camera does not look down at the floor; bad scene fields.
  """
  robot = _robot(robot)
  fixed = ROBOTS[robot.name].cube_center if robot.name in ROBOTS else None
  if q_home is None and fixed is not None:
    return ibvs.make_ibvs_scene(robot, cube_center=fixed, cube_size=cube_size, **kw)
  return make_arm_scene(robot, q_home, cube_size=cube_size, **kw)


def make_arm_scene(robot: Robot | str, q_home=None, *, cube_size: float = 0.05, **kw) -> ibvs.IbvsScene:
  """The cube under the camera at `q_home` (default `home_q(robot)`) for every robot, the PA10 included
  (1.6 mm from `make_scene`'s fixed PA10 cube). The former `envs.arms.make_arm_scene`, kept for its callers;
  new code uses `make_scene`."""
  robot = _robot(robot)
  q = home_q(robot) if q_home is None else np.asarray(q_home, float)
  return ibvs.place_cube_scene(robot, q, cube_size=cube_size, **kw)
