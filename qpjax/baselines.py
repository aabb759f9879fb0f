r"""The four baseline controllers the paper compares against (SPEC section 6).

Every controller has the project signature (docs/DESIGN.md)::

    qd, info = controller(limits, q, qd_prev, A, b, h, *, J=None, **options)

and returns a `BaselineInfo`. None of them knows velocity or acceleration limits: they
use only ``limits.q_min`` / ``limits.q_max``; ``h`` is accepted for the shared
signature and not used (checked positive when concrete). Options are keyword-only,
with the defaults documented below; bind them with `functools.partial`.

1. `inverse_jacobian` — :math:`\dot q = A^+ b`.
2. `weighted_least_norm` — Chan & Dubey 1995, :math:`\dot q = W^{-1}A^T(AW^{-1}A^T)^{-1}b`
   with the weights of `wln_weights`.
3. `gradient_projection` — Marchand, Chaumette & Rizzo 1996,
   :math:`\dot q = A^+ b - \kappa (I - A^+A)\nabla V` with a joint-limit cost and an
   inverse-manipulability singularity cost (`gradient_projection_cost_gradient`).
4. `iterative_gpm` — Chaumette & Marchand 2001, the iterative joint-stopping scheme.

Pseudo-inverse. All four use `pinv`, an SVD pseudo-inverse with a relative cutoff
(singular values below ``rcond * σ_max`` are dropped; default
``rcond = 10 max(m, n) eps``, numpy/JAX's default) and optional damping
:math:`\sigma/(\sigma^2+\lambda^2)` (default λ = 0). For full-row-rank A and λ = 0 it is
exactly the least-norm solution :math:`A^T(AA^T)^{-1}`. Near a singularity the
baselines stay faithful: small singular values above the cutoff are inverted, so the
commanded velocities grow large (the paper's point); only exactly rank-deficient
directions are dropped.

Guards (all documented in `BaselineInfo.fallback`):

* non-finite input (any NaN/inf in q, qd_prev, A, b, J or the position limits): the
  inputs are replaced by zeros for the computation, the output is ``qd = 0`` and
  ``fallback = True``;
* non-finite output (overflow at an extreme singularity): replaced by ``qd = 0``,
  ``fallback = True``.

The output is therefore always finite. Everything is pure JAX: jit- and vmap-able,
float32 and float64 (the result dtype is the promotion of the inputs' dtypes).

References:
  T. F. Chan, R. V. Dubey, "A weighted least-norm solution based scheme for avoiding
  joint limits for redundant joint manipulators", IEEE Trans. Robotics and Automation
  11(2), 1995.
  E. Marchand, F. Chaumette, A. Rizzo, "Using the task function approach to avoid
  robot joint limits and kinematic singularities in visual servoing", IROS 1996.
  F. Chaumette, E. Marchand, "A redundancy-based iterative approach for avoiding joint
  limits: application to visual servoing", IEEE Trans. Robotics and Automation 17(5),
  2001.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qpjax import kinematics
from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits
from qpjax.numerics import all_finite, check_period


class BaselineInfo(NamedTuple):
  """Diagnostics of a baseline controller.

  Attributes:
    fallback: () bool, True when a guard replaced the method's answer by ``qd = 0``
      (non-finite input or non-finite result).
    residual: () task residual ``‖A qd − b‖`` of the returned qd (with the sanitised
      inputs).
    rank: () int32, numerical rank of the (weighted) task matrix that was inverted.
    active: (n,) bool, joints where the avoidance mechanism acted: WLN, weight > 1;
      GPM, joint past its activation threshold; iterative GPM, joint stopped;
      inverse Jacobian, all False.
  """

  fallback: jax.Array
  residual: jax.Array
  rank: jax.Array
  active: jax.Array


# ----------------------------------------------------------------------------- helpers


def pinv(A: jax.Array, *, rcond=None, damping=0.0, scale=None) -> tuple[jax.Array, jax.Array]:
  r"""Guarded SVD pseudo-inverse of an (m, n) matrix.

  Singular values :math:`\sigma_i \le` ``rcond * scale`` are dropped; the others are
  inverted as :math:`\sigma_i / (\sigma_i^2 + \lambda^2)` with λ = ``damping``.

  Args:
    A: (m, n) matrix (finite).
    rcond: relative cutoff; None means ``10 * max(m, n) * eps(dtype)``.
    damping: λ >= 0 (0: the Moore-Penrose pseudo-inverse).
    scale: what the cutoff is relative to; None means A's largest singular value.
      (A matrix whose natural scale is known, e.g. rows of a projector, passes 1 so
      that round-off noise is not inverted.)

  Returns:
    (A⁺ (n, m), rank () int32).
  """
  A = jnp.asarray(A)
  m, n = A.shape
  if rcond is None:
    rcond = 10.0 * max(m, n) * jnp.finfo(A.dtype).eps
  U, s, Vt = jnp.linalg.svd(A, full_matrices=False)
  keep = s > rcond * (jnp.max(s) if scale is None else scale)
  s_safe = jnp.where(keep, s, 1.0)
  sinv = jnp.where(keep, s_safe / (s_safe**2 + jnp.asarray(damping, A.dtype)**2), 0.0)
  return (Vt.T * sinv) @ U.T, jnp.sum(keep).astype(jnp.int32)


class _Prepared(NamedTuple):
  ok: jax.Array
  q: jax.Array
  qd_prev: jax.Array
  A: jax.Array
  b: jax.Array
  J: jax.Array | None
  q_min: jax.Array
  q_max: jax.Array


def _prepare(limits: JointLimits, q, qd_prev, A, b, h, J) -> _Prepared:
  check_period(h)
  arrays = [q, qd_prev, A, b, limits.q_min, limits.q_max] + ([] if J is None else [J])
  arrays = [jnp.asarray(x) for x in arrays]
  dtype = jnp.result_type(*arrays)
  if not jnp.issubdtype(dtype, jnp.floating):
    dtype = jnp.float32
  arrays = [x.astype(dtype) for x in arrays]
  q, qd_prev, A, b, q_min, q_max = arrays[:6]
  J = None if J is None else arrays[6]
  n = q.shape[-1]
  if A.ndim != 2 or A.shape[1] != n or b.shape != (A.shape[0],) or qd_prev.shape != (n,):
    raise QpjaxError(f"shape mismatch: q {q.shape}, qd_prev {qd_prev.shape}, A {A.shape}, b {b.shape}")
  ok = all_finite(*arrays)
  clean = lambda x: jnp.where(ok, x, jnp.zeros_like(x))
  # q_min/q_max must stay ordered: sanitise them to [-1, 1].
  q_min = jnp.where(ok, q_min, -jnp.ones_like(q_min))
  q_max = jnp.where(ok, q_max, jnp.ones_like(q_max))
  return _Prepared(ok, clean(q), clean(qd_prev), clean(A), clean(b),
                   None if J is None else clean(J), q_min, q_max)


def _finish(p: _Prepared, qd, rank, active) -> tuple[jax.Array, BaselineInfo]:
  good = p.ok & jnp.all(jnp.isfinite(qd))
  qd = jnp.where(good, qd, jnp.zeros_like(qd))
  residual = jnp.linalg.norm(p.A @ qd - p.b)
  return qd, BaselineInfo(fallback=~good, residual=residual, rank=rank,
                          active=jnp.where(good, active, False))


# ------------------------------------------------------------------ 1. inverse Jacobian


def inverse_jacobian(limits: JointLimits, q, qd_prev, A, b, h, *, J=None, rcond=None,
                     damping=0.0) -> tuple[jax.Array, BaselineInfo]:
  r"""Inverse Jacobian (resolved-rate) control, :math:`\dot q = A^+ b` (SPEC §6.1).

  Knows no limit at all (``limits``, ``q``, ``qd_prev``, ``J`` are unused except for
  the non-finite guard).

  Options:
    rcond: relative singular-value cutoff of `pinv` (default None: 10 max(m, n) eps).
    damping: pseudo-inverse damping λ (default 0: exact least-norm solution).
  """
  p = _prepare(limits, q, qd_prev, A, b, h, J)
  Ap, rank = pinv(p.A, rcond=rcond, damping=damping)
  return _finish(p, Ap @ p.b, rank, jnp.zeros(p.q.shape, bool))


# --------------------------------------------------------------- 2. weighted least norm


def _positions(q_min, q_max, q):
  """(q_min, q_max, q) as arrays of q's dtype."""
  q = jnp.asarray(q)
  return jnp.asarray(q_min, q.dtype), jnp.asarray(q_max, q.dtype), q


def _wln_gradient(q_min, q_max, q) -> jax.Array:
  """`wln_gradient` on plain (n,) position-limit arrays."""
  q_min, q_max, q = _positions(q_min, q_max, q)
  rng = q_max - q_min
  return rng**2 * (2 * q - q_max - q_min) / (4 * (q_max - q)**2 * (q - q_min)**2)


def _wln_weights(q_min, q_max, q, qd_prev) -> jax.Array:
  """`wln_weights` on plain (n,) position-limit arrays."""
  dH = _wln_gradient(q_min, q_max, q)
  toward = jnp.sign(jnp.asarray(qd_prev, dH.dtype)) == jnp.sign(dH)
  return jnp.where(toward, 1.0 + jnp.abs(dH), jnp.ones_like(dH))


def wln_gradient(limits: JointLimits, q) -> jax.Array:
  r"""∂H/∂q of Chan & Dubey's joint-limit index (SPEC §6.2), shape (n,).

  :math:`H(q) = \sum_i \frac{(q_{max}-q_{min})^2}{4 (q_{max}-q)(q-q_{min})}`,
  :math:`\partial H/\partial q_i = \frac{(q_{max}-q_{min})^2 (2q_i - q_{max} - q_{min})}
  {4 (q_{max}-q_i)^2 (q_i-q_{min})^2}`. Zero at mid-range, ±inf exactly at a limit.
  Uses ``limits.q_min`` and ``limits.q_max`` only.
  """
  return _wln_gradient(limits.q_min, limits.q_max, q)


def wln_weights(limits: JointLimits, q, qd_prev) -> jax.Array:
  r"""Chan & Dubey's diagonal weights w_i (SPEC §6.2), shape (n,).

  :math:`w_i = 1 + |\partial H/\partial q_i|` while joint i moves toward a limit
  (|∂H/∂q_i| increasing), judged by the previous command:
  ``sign(qd_prev_i) == sign(∂H/∂q_i)``; else :math:`w_i = 1`. (Chan & Dubey test
  :math:`\Delta|\partial H/\partial q_i| \ge 0` between two samples; with the
  kinematic update ``q += h qd_prev`` this is the same sign test to first order.)
  Exactly at a limit and moving on, w_i = +inf (the joint is frozen).
  """
  return _wln_weights(limits.q_min, limits.q_max, q, qd_prev)


def weighted_least_norm(limits: JointLimits, q, qd_prev, A, b, h, *, J=None, rcond=None,
                        damping=0.0) -> tuple[jax.Array, BaselineInfo]:
  r"""Weighted least-norm joint-limit avoidance (Chan & Dubey 1995; SPEC §6.2).

  :math:`\dot q = W^{-1}A^T(A W^{-1}A^T)^{-1} b` with W = diag(`wln_weights`),
  computed in the guarded, equivalent form :math:`\dot q = D (A D)^+ b`,
  :math:`D = W^{-1/2}` (equal to the formula whenever :math:`A W^{-1} A^T` is
  invertible; the least-norm weighted least-squares solution otherwise). A joint with
  infinite weight (exactly at a limit, moving on) gets D_i = 0 and does not move.
  No tuning gain (the method's selling point).

  Options:
    rcond, damping: of `pinv` (defaults None and 0, see `inverse_jacobian`).
  """
  p = _prepare(limits, q, qd_prev, A, b, h, J)
  w = _wln_weights(p.q_min, p.q_max, p.q, p.qd_prev)
  d = 1.0 / jnp.sqrt(w)  # 0 where w = inf
  ADp, rank = pinv(p.A * d[None, :], rcond=rcond, damping=damping)
  return _finish(p, d * (ADp @ p.b), rank, w > 1)


# ---------------------------------------------------------------- 3. gradient projection


def joint_limit_cost_gradient(limits: JointLimits, q, *, rho=0.1) -> jax.Array:
  r"""∇V of the activated joint-limit cost :math:`V = \tfrac12 \sum_i \delta_i^2/\Delta q_i`.

  :math:`\Delta q_i = q_{max,i} - q_{min,i}`; thresholds
  :math:`q_{min} + \rho\Delta q` and :math:`q_{max} - \rho\Delta q`; δ_i is the signed
  distance past the threshold (0 in between). Returns :math:`\delta_i/\Delta q_i`, shape (n,).
  Uses ``limits.q_min`` and ``limits.q_max`` only.
  """
  return _joint_limit_cost_gradient(limits.q_min, limits.q_max, q, rho=rho)


def _joint_limit_cost_gradient(q_min, q_max, q, *, rho=0.1) -> jax.Array:
  """`joint_limit_cost_gradient` on plain (n,) position-limit arrays."""
  q_min, q_max, q = _positions(q_min, q_max, q)
  rng = q_max - q_min
  lo = q_min + rho * rng
  hi = q_max - rho * rng
  delta = jnp.where(q > hi, q - hi, jnp.where(q < lo, q - lo, jnp.zeros_like(q)))
  return delta / rng


def singularity_cost_gradient(J, *, gain=1e-3, threshold=1e-2) -> jax.Array:
  r"""∇V_s of the inverse-manipulability cost (the singularity cost of our GPM).

  Marchand et al. 1996 use a measure "based on the inverse of the determinant of the
  robot Jacobian"; their exact cost is not available (SPEC §6.3), so we use

  .. math::
     V_s = \kappa_s \max(0,\ 1/w - 1/w_s), \qquad w = \sqrt{\det(J J^T)},

  activated below the threshold :math:`w_s` and continuous there; its gradient is
  :math:`\nabla V_s = -\kappa_s \nabla w / w^2` for :math:`w < w_s`, 0 above, with
  ∇w from `qpjax.kinematics.manipulability_gradient`. w is floored at
  ``eps(dtype) * w_s`` in the division (huge but finite at an exact singularity).

  Args:
    J: (6, n) geometric Jacobian of a revolute chain.
    gain: κ_s (default 1e-3; robot-dependent, hand-tuned; 0 disables).
    threshold: w_s (default 1e-2, in the units of w: m³ for a 6-row Jacobian with
      lengths in metres; robot-dependent).
  """
  J = jnp.asarray(J)
  w = kinematics.manipulability(J)
  dw = kinematics.manipulability_gradient(J)
  w_floor = jnp.maximum(w, jnp.finfo(J.dtype).eps * threshold)
  g = -gain * dw / w_floor**2
  return jnp.where(w < threshold, g, jnp.zeros_like(g))


def gradient_projection(limits: JointLimits, q, qd_prev, A, b, h, *, J=None, kappa=1.0,
                        rho=0.1, singularity_gain=1e-3, singularity_threshold=1e-2,
                        rcond=None, damping=0.0) -> tuple[jax.Array, BaselineInfo]:
  r"""Gradient projection with singularity avoidance (Marchand, Chaumette & Rizzo 1996; SPEC §6.3).

  .. math::
     \dot q = A^+ b - \kappa (I - A^+ A)\,\nabla V, \qquad V = V_{jl} + V_s,

  with :math:`V_{jl}` the activated joint-limit cost of `joint_limit_cost_gradient`
  (threshold ρ of the range from each limit) and :math:`V_s` the inverse-manipulability
  singularity cost of `singularity_cost_gradient`, evaluated on the robot Jacobian J
  (on A when J is None and A has 6 rows; the singularity term is dropped when J is
  None and A does not have 6 rows, since ∂J/∂q needs a geometric Jacobian). The
  secondary motion lies in the null space of A, so when A has full row rank
  ``A qd = b`` exactly.

  Options:
    kappa: κ, the secondary-task gain (default 1.0; hand-tuned, and its sensitivity is
      the paper's argument against GPM).
    rho: activation threshold as a fraction of the range (default 0.1, SPEC §6.3).
    singularity_gain: κ_s (default 1e-3; 0 disables the singularity cost).
    singularity_threshold: w_s (default 1e-2).
    rcond, damping: of `pinv` (defaults None and 0).
  """
  p = _prepare(limits, q, qd_prev, A, b, h, J)
  Ap, rank = pinv(p.A, rcond=rcond, damping=damping)
  n = p.q.shape[0]
  g_jl = _joint_limit_cost_gradient(p.q_min, p.q_max, p.q, rho=rho)
  grad = g_jl
  Jr = p.J if p.J is not None else (p.A if p.A.shape[0] == 6 else None)
  if Jr is not None:
    grad = grad + singularity_cost_gradient(Jr, gain=singularity_gain, threshold=singularity_threshold)
  P = jnp.eye(n, dtype=p.A.dtype) - Ap @ p.A
  qd = Ap @ p.b - kappa * (P @ grad)
  return _finish(p, qd, rank, g_jl != 0)


# ------------------------------------------------------------------- 4. iterative GPM


def normalized_joints(limits: JointLimits, q) -> jax.Array:
  r""":math:`\tilde q = 2 (q - q_{mid}) / (q_{max} - q_{min})`, shape of q, in [-1, 1] inside the limits.

  Uses ``limits.q_min`` and ``limits.q_max`` only.
  """
  return _normalized_joints(limits.q_min, limits.q_max, q)


def _normalized_joints(q_min, q_max, q) -> jax.Array:
  """`normalized_joints` on plain (n,) position-limit arrays."""
  q_min, q_max, q = _positions(q_min, q_max, q)
  return 2 * (q - 0.5 * (q_min + q_max)) / (q_max - q_min)


def iterative_gpm(limits: JointLimits, q, qd_prev, A, b, h, *, J=None, critical=0.8,
                  passes=4, rcond=None, damping=0.0, null_rcond=None) -> tuple[jax.Array, BaselineInfo]:
  r"""Iterative joint-limit avoidance (Chaumette & Marchand 2001; SPEC §6.4).

  This is the **2001 iterative variant** (not ViSP's 2010
  ``vpServo::secondaryTaskJointLimitAvoidance``, Marey & Chaumette). Start from
  :math:`\dot q = A^+ b`. A joint is *stopped* when it is inside the critical area,
  :math:`|\tilde q_i| > 0.8` (`normalized_joints`; the outer 10 % of the range at each
  end), and the current candidate moves it toward that limit
  (:math:`\dot q_i \tilde q_i > 0`). Each pass adds the null-space motion that zeroes
  the velocities of all stopped joints,

  .. math::
     \dot q \leftarrow \dot q + P z,\quad z = -(S P)^+ S \dot q,\quad P = I - A^+A,

  with S the diagonal selector of stopped joints (the least-norm least-squares
  null-space combination; exact when the null space is large enough). The set of
  stopped joints only grows; since a correction can push other joints toward their
  limits, this is repeated ``passes`` times (static; fixed shapes, masks, no
  data-dependent control flow). The task is untouched (``A qd = b`` for full-row-rank
  A); when redundancy does not suffice, stopped joints keep the least-squares residual
  velocity. The control law is discontinuous (as the paper notes) and does not know
  velocity/acceleration limits; joints outside the critical area get no avoidance.

  Options:
    critical: critical-area threshold on |q̃| (default 0.8: the paper's 20 % range
      reduction, 10 % at each end).
    passes: number of stopping passes, a static Python int (default 4).
    rcond, damping: of `pinv` for A⁺ (defaults None and 0).
    null_rcond: absolute cutoff on the singular values of S P (P is a projector, of
      norm 1) in the stopping step (default None: sqrt(eps(dtype)), i.e. 1.5e-8 in
      float64, 3.5e-4 in float32), so that the round-off in P when A has no null space
      is not amplified into motion.
  """
  passes = int(passes)
  p = _prepare(limits, q, qd_prev, A, b, h, J)
  qt = _normalized_joints(p.q_min, p.q_max, p.q)
  inside = jnp.abs(qt) > critical
  n = p.q.shape[0]
  Ap, rank = pinv(p.A, rcond=rcond, damping=damping)
  P = jnp.eye(n, dtype=p.A.dtype) - Ap @ p.A
  if null_rcond is None:
    null_rcond = float(np.sqrt(np.finfo(p.A.dtype).eps))
  qd = Ap @ p.b
  stopped = jnp.zeros((n,), bool)
  for _ in range(passes):
    stopped = stopped | (inside & (qd * qt > 0))
    s = stopped.astype(qd.dtype)
    SPp, _ = pinv(s[:, None] * P, rcond=null_rcond, scale=1.0)
    qd = qd - P @ (SPp @ (s * qd))
  return _finish(p, qd, rank, stopped)
