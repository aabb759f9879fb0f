r"""Acceleration-aware joint velocity bounds (SPEC section 2; paper section 2).

Three limits are merged into one box ``lo <= qd <= hi`` on the next commanded velocity:

* velocity: :math:`-v_{max} \le \dot q \le v_{max}`;
* acceleration: :math:`\dot q_{prev} + h a_{min} \le \dot q \le \dot q_{prev} + h a_{max}`;
* position, coupled to the deceleration :math:`A` available toward the limit, through
  the staircase speed

  .. math::
     j(d) = \lfloor (\sqrt{1 + 8 d / (A h^2)} - 1) / 2 \rfloor, \qquad
     S(d) = \frac{d}{h (j + 1)} + \frac{A h j}{2},

  the fastest speed from which a joint holding each velocity for one period and
  slowing by at most :math:`A h` per period stops within ``d``. The paper applies it
  twice, because the coming period's velocity moves the joint before the staircase
  starts: :math:`P(d) = S(d - h S(d))` (0 when either distance is <= 0).

The braking deceleration of the position bound is, by default, the acceleration
estimate itself (|a_min| toward the upper limit, a_max toward the lower); the option
``decel`` of `velocity_bounds` gives it a separate estimate.

For a servo that lags the command (time constant tau, measured velocity qd_meas), the
options ``lag`` and ``qd_meas`` of `velocity_bounds` take the position bound at the lead
point q + tau qd_meas, where the joint is heading (``docs/lag_bounds.md``).

Conflicts (lo > hi, after an external push or a bad estimate) are resolved by
priority: position, then acceleration, then velocity. The returned box always has
lo <= hi, is finite, and never lets a joint cross a position limit.

References:
  L.-P. Ellekilde, P. Favrholdt, M. Paulin, H. G. Petersen, "Robust control for
  high-speed visual servoing applications", Int. J. Adv. Robotic Systems 4(3), 2007.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits
from qpjax.numerics import check_period, safe_sqrt


class Limit(enum.IntEnum):
  """Which limit made a bound (values of `BoundInfo.lo_by` / `hi_by`)."""

  POSITION = 0
  VELOCITY = 1
  ACCELERATION = 2


VARIANTS = ("paper", "exact-hold")


class BoundInfo(NamedTuple):
  """Diagnostics of `velocity_bounds`.

  Attributes:
    lo_by: (n,) int32, the `Limit` that made each lower bound.
    hi_by: (n,) int32, the `Limit` that made each upper bound.
    conflict: (n,) bool, the three intervals did not intersect; the box was collapsed
      by priority (position > acceleration > velocity).
    nonfinite: () bool, q or qd_prev held NaN/inf; affected joints got the
      fallback box (decelerate toward 0 as fast as allowed).
  """

  lo_by: jax.Array
  hi_by: jax.Array
  conflict: jax.Array
  nonfinite: jax.Array


def staircase_speed(d: jax.Array, decel: jax.Array, h) -> jax.Array:
  r"""S(d): the largest speed from which a joint can stop within distance d.

  :math:`S(d) = d / (h (j+1)) + A h j / 2` with
  :math:`j = \lfloor(\sqrt{1 + 8d/(A h^2)} - 1)/2\rfloor`. Continuous and increasing,
  S(0) = 0 and S(d) ~ sqrt(2 A d) for large d; 0 for d <= 0.

  Args:
    d: distance to the limit [rad], any shape.
    decel: deceleration A > 0 available toward the limit [rad/s^2], broadcastable.
    h: control period [s].
  """
  d = jnp.asarray(d)
  pos = d > 0
  dd = jnp.where(pos, d, 0.0)
  ah2 = decel * h * h
  j = jnp.floor((safe_sqrt(1.0 + 8.0 * dd / ah2) - 1.0) * 0.5)
  j = jax.lax.stop_gradient(jnp.maximum(j, 0.0))
  s = dd / (h * (j + 1.0)) + decel * h * j * 0.5
  return jnp.where(pos, s, 0.0)


def position_speed(d: jax.Array, decel: jax.Array, h, variant: str = "paper") -> jax.Array:
  """The position bound on the speed toward a limit at distance d (SPEC section 2).

  ``variant="paper"``: P(d) = S(d - h S(d)) (the staircase applied twice; safe for a
  plant that holds or linearly ramps the commanded velocity).
  ``variant="exact-hold"``: S(d) (exactly tight for a plant that holds the velocity
  for one period; not safe for a ramping plant).
  """
  s = staircase_speed(d, decel, h)
  if variant == "exact-hold":
    return s
  if variant != "paper":
    raise QpjaxError(f"unknown variant {variant!r}; expected one of {VARIANTS}")
  return staircase_speed(d - h * s, decel, h)


def _meet(lo, hi, lo_by, hi_by, c_lo, c_hi, c_lab):
  """Intersect [lo, hi] (higher priority) with [c_lo, c_hi]; if empty, keep the
  point of [lo, hi] nearest to the other interval."""
  above = c_lo > hi  # the other interval lies entirely above
  below = c_hi < lo
  new_lo = jnp.maximum(lo, c_lo)
  new_hi = jnp.minimum(hi, c_hi)
  new_lo_by = jnp.where(c_lo > lo, c_lab, lo_by)
  new_hi_by = jnp.where(c_hi < hi, c_lab, hi_by)
  out_lo = jnp.where(above, hi, jnp.where(below, lo, new_lo))
  out_hi = jnp.where(above, hi, jnp.where(below, lo, new_hi))
  out_lo_by = jnp.where(above, hi_by, jnp.where(below, lo_by, new_lo_by))
  out_hi_by = jnp.where(above, hi_by, jnp.where(below, lo_by, new_hi_by))
  return out_lo, out_hi, out_lo_by, out_hi_by, above | below


def _check_per_joint(name: str, x, shape, *, minimum: float | None, strict: bool = False) -> None:
  """A per-joint option: shape check always; finiteness and ``x > minimum`` (``strict``) or
  ``x >= minimum`` only for concrete values (tracers are not checked: no exceptions inside jit)."""
  try:
    ok = np.broadcast_shapes(np.shape(x), tuple(shape)) == tuple(shape)
  except ValueError:
    ok = False
  if not ok:
    raise QpjaxError(f"velocity_bounds: {name} {np.shape(x)} must broadcast to the joints {tuple(shape)}")
  if isinstance(x, jax.core.Tracer) or minimum is None:
    return
  try:
    arr = np.asarray(x, dtype=np.float64)
  except (TypeError, ValueError):
    raise QpjaxError(f"velocity_bounds: {name} must be numeric, got {x!r}") from None
  bad = ~(np.isfinite(arr) & ((arr > minimum) if strict else (arr >= minimum)))
  if np.any(bad):
    where = f" (joint {np.argwhere(bad)[0].tolist()})" if arr.ndim else ""
    what = "positive" if strict and minimum == 0 else f">= {minimum}"
    raise QpjaxError(f"velocity_bounds: {name} must be {what} and finite{where}, got {x!r}")


def _leads(lag, v, shape, dtype):
  """(lead toward q_max, lead toward q_min) of the lag-aware bound, before the one-sided clipping.

  A per-joint lag tau (scalar or (n,)): both tau * v. A lag matrix T (n, n) (coupled servos, T = K^-1 M):
  per side the more conservative of the coupled lead (T v)_j and the joint's own lead T_jj v_j, so that the
  bound holds both for the coupled model and for a joint whose neighbours do not move as modelled.
  Shapes checked, concrete values validated."""
  n = shape[-1] if shape else 1
  if np.ndim(lag) == 2 and np.shape(lag) == (n, n) and len(shape) == 1:
    if not isinstance(lag, jax.core.Tracer):
      arr = np.asarray(lag, dtype=np.float64)
      if not np.all(np.isfinite(arr)) or np.any(np.diagonal(arr) < 0):
        raise QpjaxError(f"velocity_bounds: a lag matrix must be finite with a diagonal >= 0, got {lag!r}")
    T = jnp.asarray(lag, dtype)
    coupled, own = T @ v, jnp.diagonal(T) * v
    return jnp.maximum(coupled, own), jnp.minimum(coupled, own)
  _check_per_joint("lag", lag, shape, minimum=0.0)
  lead = jnp.asarray(lag, dtype) * v
  return lead, lead


def velocity_bounds(limits: JointLimits, q: jax.Array, qd_prev: jax.Array, h,
                    variant: str = "paper", decel=None, lag=None, qd_meas=None, drift=None):
  r"""The box [lo, hi] on the next commanded joint velocity (SPEC section 2).

  .. math::
     hi = \min(v_{max},\ \dot q_{prev} + h a_{max},\ P_{A_+}(q_{max} - q)), \quad
     lo = \max(-v_{max},\ \dot q_{prev} + h a_{min},\ -P_{A_-}(q - q_{min})),

  where :math:`P_A` is the position speed (`position_speed`) for the braking
  deceleration :math:`A`. By default (``decel=None``) :math:`A_+ = |a_{min}|` and
  :math:`A_- = a_{max}`, the acceleration estimates themselves (SPEC section 2). A joint
  at or beyond a limit gets 0 on that side.

  **Separate braking estimate** (``decel``, beyond the paper): :math:`A_+ = A_- =`
  ``decel``, independent of the acceleration box. The box then has two estimates per
  joint, with two roles: ``a_min``/``a_max`` bound the change of the command per period
  (how fast the joint may speed up or slow down), ``decel`` is the deceleration the
  position bound *plans* to brake with. Far from the limit
  :math:`P_A(d) \approx \sqrt{2 A d}`, so a ``decel`` below the acceleration estimate
  lowers the speed allowed at a given distance, i.e. braking starts earlier (a margin
  for a plant that lags the command, as the torque-limited servos of the dynamic plant
  do). :math:`S_A(d)` is increasing in :math:`A`, but the twice-applied :math:`P_A` is
  not everywhere: for :math:`A h^2 \le d < 3 A h^2` it is
  :math:`(d - A h^2) / (2h)`, decreasing in :math:`A`, so within :math:`3 A h^2` of
  the limit a smaller ``decel`` can allow up to :math:`A h / 3` more speed (measured:
  `tests/test_bounds.py`); for :math:`d \ge 3 A h^2` a smaller ``decel`` never gives a
  larger bound.

  Safety: the stop guarantee (never crossing a limit with a plant that holds or ramps
  the commands) only needs the staircase to be executable: the command must be allowed
  to drop by ``decel * h`` per period toward the limit, and the plant must realise that.
  Both hold whenever ``decel`` does not exceed the deceleration actually available
  (:math:`|a_{min}|` toward the upper limit and :math:`a_{max}` toward the lower one,
  when those are the true values): then, from rest, the position bound never conflicts
  with the acceleration box. A ``decel`` above it plans a braking the joint cannot
  do; the position side then wins the conflict and asks for more deceleration than
  the plant has. Both checked in `tests/test_bounds.py` (kinematic hold/ramp plant
  realising at most the true accelerations, worst-case commands).

  **Lag-aware state feedback** (``lag``, ``qd_meas``, ``drift``; beyond the paper;
  derivation and conditions in ``docs/lag_bounds.md``). A velocity servo does not realise
  the command within the period. Modelled per joint as the first-order servo
  :math:`\ddot q = \mathrm{clip}((u + \delta - \dot q)/\tau,\ a_{min}, a_{max})` with time
  constant :math:`\tau` = ``lag`` and a velocity disturbance :math:`\delta` = ``drift``
  that the servo does not reject (coupling and friction torques over its gain: in steady
  state the joint moves at :math:`u + \delta`), the *lead point*
  :math:`p = q + \tau \dot q` obeys :math:`\dot p = u + \delta` exactly while the servo
  is not saturated, and :math:`q` never passes a bound that :math:`p` respects. The
  position bounds are therefore taken at the lead point (one-sided, so that
  over-estimating :math:`\tau` stays conservative) and for the effective command
  :math:`u + \delta`:

  .. math::
     d_+ = q_{max} - q - \tau \max(\dot q_m, 0), \quad
     d_- = q - q_{min} - \tau \max(-\dot q_m, 0), \\
     hi_{pos} = P(d_+) - \delta, \quad lo_{pos} = -P(d_-) - \delta,

  with :math:`\dot q_m` = ``qd_meas``, the measured velocity at the start of the
  period. A joint whose lead point is beyond a limit (:math:`d < 0`: a push, a model
  error) is commanded back to it in one period instead of only being held at 0:
  :math:`P(d) = d / h` there (continuous with :math:`P(0) = 0`); both position bounds
  are kept within :math:`[-v_{max}, v_{max}]` and win conflicts as the position bound
  always does. No crossing of that reference plant when ``lag`` >= the true
  :math:`\tau`, ``drift`` is the true :math:`\delta`, the
  braking deceleration (``decel`` or the acceleration estimate) <= the true one, q and
  :math:`\dot q` measured at the start of every period and the command held over it
  (checked in `tests/test_bounds.py` on 20,000 joints x 3,000 steps). ``lag=None,
  qd_meas=None, drift=None`` (the default) is the paper's bound, bit for bit.

  Args:
    limits: `JointLimits` (n,).
    q: joint positions (n,) [rad].
    qd_prev: the velocity commanded at the previous step (n,) [rad/s].
    h: control period [s] > 0.
    variant: "paper" or "exact-hold" (see `position_speed`).
    decel: optional braking deceleration [rad/s^2] > 0 of the position bound, used on
      both sides; a scalar or an array broadcastable to (n,) (traced values allowed,
      e.g. for tuning; concrete non-positive or non-finite values raise `QpjaxError`).
      None (default): :math:`|a_{min}|` for the upper side and :math:`a_{max}` for the
      lower side.
    lag: optional servo time constant :math:`\tau` [s] >= 0, scalar or (n,), or a lag
      matrix :math:`T` (n, n) for coupled servos (e.g. :math:`T = K^{-1} M(q)` for
      :math:`M \ddot q = K (u - \dot q) + f`, for which :math:`p = q + T \dot q` obeys
      :math:`\dot p = u + K^{-1} f` exactly; per side the bound uses the more conservative
      of the coupled lead :math:`(T \dot q_m)_j` and the joint's own lead
      :math:`T_{jj} \dot q_{m,j}`). Traced values allowed; concrete negative or
      non-finite values (a negative diagonal for a matrix) raise `QpjaxError`. Giving any
      of ``lag``, ``qd_meas``, ``drift`` switches on the state-feedback bound; a missing
      ``lag`` or ``drift`` is 0.
    qd_meas: optional (n,) measured joint velocity at the start of the period [rad/s];
      default ``qd_prev``. A non-finite entry makes that joint's box the fallback
      (decelerate toward 0), like a non-finite ``q``.
    drift: optional velocity disturbance :math:`\delta` [rad/s], scalar or (n,): the
      velocity error the servo does not reject (an estimate, e.g.
      :math:`\tau \ddot q_m + \dot q_m - u_{prev}` from the measured acceleration, or
      a bound on it); non-finite entries count as 0.

  Returns:
    (lo, hi, info): lo <= hi, both (n,) and finite; info a `BoundInfo`.

  Example:
    >>> import jax.numpy as jnp, qpjax
    >>> lim = qpjax.JointLimits(q_min=[-1.], q_max=[1.], v_max=[2.], a_max=[10.])
    >>> lo, hi, info = qpjax.velocity_bounds(lim, jnp.array([0.999]), jnp.zeros(1), 0.01)
    >>> bool(hi[0] < 0.3), int(info.hi_by[0]) == qpjax.Limit.POSITION
    (True, True)
    >>> # a servo lagging by 30 ms and moving at 0.5 rad/s: the lead point is 15 mm further on
    >>> q, qd = jnp.array([0.97]), jnp.array([0.5])
    >>> _, hi_lag, _ = qpjax.velocity_bounds(lim, q, qd, 0.01, lag=0.03, qd_meas=qd)
    >>> _, hi_0, _ = qpjax.velocity_bounds(lim, q, qd, 0.01)
    >>> round(float(hi_lag[0]), 3), round(float(hi_0[0]), 3)
    (0.4, 0.6)
  """
  check_period(h)
  if variant not in VARIANTS:
    raise QpjaxError(f"unknown variant {variant!r}; expected one of {VARIANTS}")
  q = jnp.asarray(q)
  qd_prev = jnp.asarray(qd_prev)
  if q.shape != limits.q_min.shape or qd_prev.shape != limits.q_min.shape:
    raise QpjaxError(
        f"velocity_bounds: q {q.shape} and qd_prev {qd_prev.shape} must match the limits {limits.q_min.shape}")
  feedback = lag is not None or qd_meas is not None or drift is not None  # static: state feedback
  q_ok = jnp.isfinite(q)
  qd_ok = jnp.isfinite(qd_prev)
  qd_prev = jnp.where(qd_ok, qd_prev, 0.0)
  q_safe = jnp.where(q_ok, q, 0.5 * (limits.q_min + limits.q_max))
  d_hi, d_lo = limits.q_max - q_safe, q_safe - limits.q_min
  if feedback:
    v = qd_prev if qd_meas is None else jnp.asarray(qd_meas)
    if v.shape != q.shape:
      raise QpjaxError(f"velocity_bounds: qd_meas {v.shape} must match the limits {limits.q_min.shape}")
    v_ok = jnp.isfinite(v)
    q_ok = q_ok & v_ok  # an unknown velocity is an unknown lead point: the fallback box
    v = jnp.where(v_ok, v, 0.0)
    if lag is not None:
      lead_hi, lead_lo = _leads(lag, v, q.shape, jnp.result_type(limits.q_max))
      d_hi = d_hi - jnp.maximum(lead_hi, 0.0)
      d_lo = d_lo - jnp.maximum(-lead_lo, 0.0)

  if decel is None:
    dec_hi, dec_lo = -limits.a_min, limits.a_max
  else:
    _check_per_joint("decel", decel, q.shape, minimum=0.0, strict=True)
    dec_hi = dec_lo = jnp.broadcast_to(jnp.asarray(decel, dtype=jnp.result_type(limits.a_max)), q.shape)
  p_hi = position_speed(d_hi, dec_hi, h, variant)
  p_lo = -position_speed(d_lo, dec_lo, h, variant)
  if feedback:
    # Lead point beyond a limit: back to it in one period; the effective command is u + drift; at most the
    # velocity limit. (When the lead is longer than the range and both sides are beyond, the upper side wins.)
    if drift is None:
      dr = jnp.zeros(q.shape, q.dtype)
    else:
      _check_per_joint("drift", drift, q.shape, minimum=None)
      dr = jnp.broadcast_to(jnp.asarray(drift, q.dtype), q.shape)
      dr = jnp.where(jnp.isfinite(dr), dr, 0.0)
    p_hi = jnp.maximum(jnp.where(d_hi < 0, d_hi / h, p_hi) - dr, -limits.v_max)
    p_lo = jnp.minimum(jnp.where(d_lo < 0, -d_lo / h, p_lo) - dr, limits.v_max)
    p_lo = jnp.minimum(p_lo, p_hi)
  a_lo = qd_prev + h * limits.a_min
  a_hi = qd_prev + h * limits.a_max

  lab = lambda k: jnp.full(q.shape, int(k), jnp.int32)
  lo, hi = p_lo, p_hi
  lo_by, hi_by = lab(Limit.POSITION), lab(Limit.POSITION)
  lo, hi, lo_by, hi_by, c1 = _meet(lo, hi, lo_by, hi_by, a_lo, a_hi, lab(Limit.ACCELERATION))
  lo, hi, lo_by, hi_by, c2 = _meet(lo, hi, lo_by, hi_by, -limits.v_max, limits.v_max,
                                   lab(Limit.VELOCITY))

  # Unknown position: decelerate toward 0 as fast as the acceleration limit allows.
  stop = jnp.clip(0.0, a_lo, a_hi)
  lo = jnp.where(q_ok, lo, stop)
  hi = jnp.where(q_ok, hi, stop)
  lo_by = jnp.where(q_ok, lo_by, int(Limit.ACCELERATION))
  hi_by = jnp.where(q_ok, hi_by, int(Limit.ACCELERATION))
  info = BoundInfo(lo_by=lo_by, hi_by=hi_by, conflict=(c1 | c2) & q_ok,
                   nonfinite=~(jnp.all(q_ok) & jnp.all(qd_ok)))
  return lo, hi, info
