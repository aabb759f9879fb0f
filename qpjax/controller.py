r"""The QP controller: the velocity box of `bounds` solved with `solver` (SPEC section 1).

.. math::
   \dot q = \arg\min_{lo \le \dot q \le hi} \tfrac12 \|W (A \dot q - b)\|^2
            + \tfrac12 \varepsilon \|\dot q\|^2,

with [lo, hi] the merged position/velocity/acceleration box of
`qpjax.velocity_bounds`. Away from limits and singularities the result is the
least-squares solution of A qd = b; near them it is the best executable motion.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qpjax.bounds import velocity_bounds
from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits
from qpjax.numerics import fits_exactly
from qpjax.rows import solve_lsq
from qpjax.solver import DEFAULT_EPS, DEFAULT_ITERS, solve_box_lsq


ROWS_DAMPING = 1e-8  # the least damping of `qp_control` with rows G, g (see its docstring)


class ControlInfo(NamedTuple):
  """Diagnostics of `qp_control` (all per problem; add a batch axis under vmap).

  Attributes:
    lo, hi: (n,) the velocity box.
    lo_by, hi_by: (n,) int32 `qpjax.Limit` that made each bound.
    at_lower, at_upper: (n,) bool, the command sits at that bound.
    residual: () scaled natural residual of the MCP (see `SolveInfo`).
    objective: () objective value.
    exact: () bool, the task was realised exactly (A qd = b).
    iterations: () int32 solver iterations used.
    fallback: () bool, a non-finite input (q, qd_prev, A, b) was replaced: the
      command is the box point nearest to qd_prev (decelerating joints whose
      position is unknown).
    relaxed: () bool, with rows (G, g): some rows could not hold inside the box and
      were relaxed by `qpjax.solve_lsq`'s elastic rule (False without rows).
  """

  lo: jax.Array
  hi: jax.Array
  lo_by: jax.Array
  hi_by: jax.Array
  at_lower: jax.Array
  at_upper: jax.Array
  residual: jax.Array
  objective: jax.Array
  exact: jax.Array
  iterations: jax.Array
  fallback: jax.Array
  relaxed: jax.Array


def qp_control(limits: JointLimits, q, qd_prev, A, b, h, *, J=None, weights=None,
               eps: float = DEFAULT_EPS, iters: int = DEFAULT_ITERS, variant: str = "paper",
               active0=None, decel=None, lag=None, qd_meas=None, drift=None, damping: float = 0.0,
               G=None, g=None):
  """One control step of the QP controller (Ellekilde et al. 2007).

  Args:
    limits: `JointLimits` (n,), the controller's (estimated) limits.
    q: (n,) joint positions [rad].
    qd_prev: (n,) velocity commanded at the previous step [rad/s].
    A: (m, n) task matrix (robot Jacobian, or image Jacobian L V J).
    b: (m,) desired task velocity.
    h: control period [s] > 0.
    J: ignored (the shared controller signature; baselines use it).
    weights: optional (m,) task weights W.
    eps: the solver's proximal weight (a numerical device that does not move the answer;
      see `qpjax.solve_box_lsq`).
    iters: static solver iterations.
    variant: position-bound variant, "paper" or "exact-hold".
    active0: optional warm start (at_lower, at_upper) from the previous step's info.
    decel: optional braking deceleration [rad/s^2] > 0 of the position bound (scalar or
      (n,), both sides), separate from the acceleration box; None: |a_min| / a_max as
      in SPEC section 2 (see `qpjax.velocity_bounds`).
    lag: optional servo time constant [s] >= 0 (scalar or (n,)), or a lag matrix (n, n)
      for coupled servos: the position bound is taken at the lead point
      q + lag * qd_meas (or q + lag @ qd_meas; see `qpjax.velocity_bounds`); pass it,
      with ``qd_meas``, on any robot whose velocity servo does not realise the command
      within the period.
    qd_meas: optional (n,) measured joint velocity at the start of the period [rad/s]
      (default ``qd_prev``); giving it, ``lag`` or ``drift`` switches on the state-feedback
      bound.
    drift: optional (n,) or () velocity disturbance [rad/s] the servo does not reject (its
      steady-state velocity error); the position bound limits the effective command
      u + drift (see `qpjax.velocity_bounds`).
    damping: deliberate Tikhonov damping relative to ||W A||_F^2 (default 0: the problem as
      posed), i.e. damped least squares min ||W(A qd - b)||^2 + damping ||W A||_F^2 ||qd||^2
      in the box. The minimiser is then unique, and so is its derivative: pass it (e.g.
      1e-4) when differentiating through a redundant task (m < n), where the undamped
      minimiser is not unique once joints sit at a bound.
    G, g: optional linear inequality rows G qd <= g, (p, n) and (p,), besides the box (e.g.
      the field-of-view rows of `envs.fov`); solved with `qpjax.solve_lsq` (its elastic
      rule: the box always holds, rows that cannot are relaxed minimally; ``eps`` and
      ``active0`` do not apply; ``iters`` caps each of its two phases). With rows the
      damping is at least `ROWS_DAMPING` (1e-8): `solve_lsq` returns some minimiser when
      several exist (redundant task, m < n), not the least-norm one the box solver
      returns, and a command that keeps the previous step's null-space motion drifts the
      joints into their limits (measured in the default sweep: success 0.94 -> 0.10);
      1e-8 selects the (nearly) least-norm minimiser and moves the objective by ~1e-8.

  Returns:
    (qd, info): qd (n,) inside the box and finite; info a `ControlInfo`.

  Example:
    >>> import jax, jax.numpy as jnp, qpjax
    >>> lim = qpjax.JointLimits(q_min=-jnp.ones(3), q_max=jnp.ones(3), v_max=1.0, a_max=10.0)
    >>> A = jnp.array([[1.0, 1.0, 0.0]]); b = jnp.array([0.05])
    >>> qd, info = qpjax.qp_control(lim, jnp.zeros(3), jnp.zeros(3), A, b, 0.01)
    >>> round(float(A[0] @ qd), 6), bool(info.exact)
    (0.05, True)
  """
  del J
  A = jnp.asarray(A)
  if A.ndim != 2 or A.shape[1] != limits.q_min.shape[-1]:
    raise QpjaxError(f"qp_control: A must be (m, {limits.q_min.shape[-1]}), got {A.shape}")
  lo, hi, binfo = velocity_bounds(limits, q, qd_prev, h, variant=variant, decel=decel, lag=lag,
                                     qd_meas=qd_meas, drift=drift)
  qd_prev = jnp.asarray(qd_prev)
  x0 = jnp.where(jnp.isfinite(qd_prev), qd_prev, 0.0)
  if (G is None) != (g is None):
    raise QpjaxError("qp_control: pass both G and g (linear inequality rows) or neither")
  if G is None:
    qd, sinfo = solve_box_lsq(A, b, lo, hi, weights=weights, eps=eps, iters=iters, x0=x0,
                              active0=active0, damping=damping)
    exact, relaxed = sinfo.exact, jnp.zeros((), bool)
  else:
    if active0 is not None:
      raise QpjaxError("qp_control: active0 (a warm start of the box solver) does not apply with rows G, g")
    if not isinstance(damping, jax.core.Tracer) and (not np.isfinite(damping) or damping < 0):
      raise QpjaxError(f"qp_control: damping must be finite and >= 0, got {damping}")
    qd, sinfo = solve_lsq(A, b, lo, hi, G, g, weights=weights, damping=jnp.maximum(damping, ROWS_DAMPING),
                          x0=x0, iters=iters)
    exact, relaxed = _realised(A, b, weights, qd, sinfo.nonfinite), jnp.any(sinfo.relaxed)
  info = ControlInfo(lo=lo, hi=hi, lo_by=binfo.lo_by, hi_by=binfo.hi_by,
                     at_lower=sinfo.at_lower, at_upper=sinfo.at_upper,
                     residual=sinfo.residual, objective=sinfo.objective, exact=exact,
                     iterations=sinfo.iterations, fallback=sinfo.nonfinite | binfo.nonfinite,
                     relaxed=relaxed)
  return qd, info


def _realised(A, b, weights, x, bad):
  """||W(Ax - b)|| <= rtol ||W b|| (`numerics.fits_exactly`, the test of `SolveInfo.exact`)."""
  w = jnp.ones(A.shape[0], x.dtype) if weights is None else jnp.asarray(weights, x.dtype)
  r = w * (A.astype(x.dtype) @ x - jnp.asarray(b, x.dtype))
  wb = w * jnp.asarray(b, x.dtype)
  return fits_exactly(r @ r, wb @ wb) & ~bad