"""qpjax: velocity control under joint position, velocity and acceleration limits, in JAX."""

from qpjax.bounds import BoundInfo
from qpjax.bounds import Limit
from qpjax.bounds import position_speed
from qpjax.bounds import staircase_speed
from qpjax.bounds import velocity_bounds
from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits

__all__ = [
    "BoundInfo",
    "JointLimits",
    "Limit",
    "QpjaxError",
    "position_speed",
    "staircase_speed",
    "velocity_bounds",
]
