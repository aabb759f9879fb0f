"""MuJoCo/MJX environments for qpjax: robots, visual-servoing scenes, plants and the batched runner.

Only this package imports MuJoCo; `qpjax` itself is pure JAX (DESIGN.md).
"""

from envs import _mjx_import  # noqa: F401 -- first: imports mujoco.mjx without the absent-Warp messages
from envs.robots import Kinematics
from envs.robots import Robot
from envs.robots import kinematics
from envs.robots import load_pa10
from envs.robots import load_robot
from envs.robots import register_robot
from envs.robots import with_payload

__all__ = [
    "Kinematics",
    "Robot",
    "kinematics",
    "load_pa10",
    "load_robot",
    "register_robot",
    "with_payload",
]
