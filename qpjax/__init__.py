"""qpjax: velocity control under joint position, velocity and acceleration limits, in JAX.

The core (this package) is pure JAX: no MuJoCo import. Environments live in `envs`.
"""

from qpjax import kinematics
from qpjax import servo
from qpjax import xla_cpu
from qpjax.baselines import BaselineInfo
from qpjax.baselines import gradient_projection
from qpjax.baselines import inverse_jacobian
from qpjax.baselines import iterative_gpm
from qpjax.baselines import weighted_least_norm
from qpjax.bounds import BoundInfo
from qpjax.bounds import Limit
from qpjax.bounds import position_speed
from qpjax.bounds import staircase_speed
from qpjax.bounds import velocity_bounds
from qpjax.controller import ControlInfo
from qpjax.controller import qp_control
from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits
from qpjax.realtime import CompiledControl
from qpjax.realtime import compile_control
from qpjax.rows import solve_lsq
from qpjax.solver import SolveInfo
from qpjax.solver import natural_residual
from qpjax.solver import solve_box_lsq

CONTROLLERS = {
    "qp": qp_control,
    "inverse_jacobian": inverse_jacobian,
    "wln": weighted_least_norm,
    "gpm": gradient_projection,
    "iterative_gpm": iterative_gpm,
}

__all__ = [
    "BaselineInfo",
    "BoundInfo",
    "CONTROLLERS",
    "CompiledControl",
    "ControlInfo",
    "JointLimits",
    "Limit",
    "QpjaxError",
    "SolveInfo",
    "compile_control",
    "gradient_projection",
    "inverse_jacobian",
    "iterative_gpm",
    "kinematics",
    "natural_residual",
    "position_speed",
    "qp_control",
    "servo",
    "solve_box_lsq",
    "solve_lsq",
    "staircase_speed",
    "velocity_bounds",
    "weighted_least_norm",
    "xla_cpu",
]
