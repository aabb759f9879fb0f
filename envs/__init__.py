"""MuJoCo/MJX environments for qpjax: robots, visual-servoing scenes, plants and the batched runner.

Layout: `robots` (Robot, PA10) <- `arms` (URDF arms), `ibvs` (cube scene) <- `catalog` (the table of robots,
`load_robot`, `home_q`, `make_scene`) <- `render`; plants, runner, sampling on top of `ibvs` (docs/DESIGN.md).
Only this package imports MuJoCo; `qpjax` itself is pure JAX (DESIGN.md).
"""

from envs import _mjx_import  # noqa: F401 -- first: imports mujoco.mjx without the absent-Warp messages
from envs.catalog import ROBOTS
from envs.catalog import home_q
from envs.catalog import load_robot
from envs.catalog import make_scene
from envs.catalog import register_robot
from envs.robots import Kinematics
from envs.robots import Robot
from envs.robots import kinematics
from envs.robots import load_pa10
from envs.robots import with_payload

__all__ = [
    "ROBOTS",
    "Kinematics",
    "Robot",
    "home_q",
    "kinematics",
    "load_pa10",
    "load_robot",
    "make_scene",
    "register_robot",
    "with_payload",
]
