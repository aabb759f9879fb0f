r"""Configuration-dependent acceleration limits from the robot's dynamics (SPEC section 2, beyond).

The paper uses constant, worst-case acceleration estimates ``a_max``. With the rigid-body model

.. math::
   M(q)\,\ddot q + c(q, \dot q) = \tau, \qquad \tau_{lo} \le \tau \le \tau_{hi},

(M the joint-space inertia including the motors' armature, c the bias forces -- gravity, Coriolis and
centrifugal -- minus passive forces such as viscous damping, tau the total actuator torque) the
accelerations the robot can produce at the current state form the parallelepiped
:math:`\{M^{-1}(\tau - c)\}`, which is not a box. The velocity bounds (`qpjax.velocity_bounds`) need a
box per joint that holds *whatever the other joints do*, so this module returns an inner box:

**Guarantee.** Every acceleration ``a`` with ``a_min <= a <= a_max`` (componentwise, all joints at
once, in particular all 2^n corners) is produced by a torque within the limits:
``tau_lo <= M a + c <= tau_hi``.

**Derivation.** Write the box as :math:`-r^{lo} \le a \le r^{hi}` with :math:`r^{lo}, r^{hi} \ge 0`
(it contains a = 0, so the box is a valid `JointLimits` acceleration pair a_min < 0 < a_max). Row i of
:math:`M a + c` is linear in a, so its extremes over the box are at corners:

.. math::
   \max_a (M a)_i = \sum_j M^+_{ij} r^{hi}_j + M^-_{ij} r^{lo}_j, \qquad
   \min_a (M a)_i = -\sum_j M^+_{ij} r^{lo}_j + M^-_{ij} r^{hi}_j,

with :math:`M^+ = \max(M, 0)`, :math:`M^- = \max(-M, 0)`. The guarantee is therefore exactly the
linear system :math:`K x \le s` in :math:`x = (r^{hi}, r^{lo}) \ge 0`,

.. math::
   K = \begin{pmatrix} M^+ & M^- \\ M^- & M^+ \end{pmatrix} \ge 0, \qquad
   s = \begin{pmatrix} \tau_{hi} - c \\ c - \tau_{lo} \end{pmatrix},

and it has a solution with x >= 0 iff s >= 0 (the robot can hold a = 0, i.e. |c| within the torque
limits). Among the feasible boxes one is chosen in two stages, both keeping :math:`K x \le s`:

1. *uniform scaling* of the decoupled accelerations :math:`w_k = s_k / K_{kk}` (what joint k could do
   if it were alone, :math:`K_{kk} = M_{jj}`): :math:`x = t w`, :math:`t = \min_i s_i / (K w)_i \in [0, 1]`
   (since :math:`(K w)_i \ge K_{ii} w_i = s_i`);
2. one *Gauss-Seidel sweep* that enlarges each radius in turn as far as the rows allow with the others
   fixed: :math:`x_k \mathrel{+}= \min_{i: K_{ik} > 0} (s_i - (K x)_i) / K_{ik}`. The slack stays >= 0
   after every update, and after the sweep no single radius can grow (a Pareto-maximal inner box).

Finally the radii are shrunk by the relative ``margin`` (rounding) and floored at ``floor`` so that
a_max > 0 > a_min as `JointLimits` requires; joints where the floor was needed (infeasible states,
s_i < 0 for some row, or a row with no slack) are reported in `AccelBoxInfo.floored` and lose the
guarantee. All of this is pure JAX on arrays (no MuJoCo): jit, vmap and differentiate freely (the
min/max make it piecewise smooth). Compute M and c with the simulator (e.g. `envs.dynamics`).

The box holds at the state where M and c were evaluated; over one control period the state moves, so
use it with a margin (or the minimum over the period) when it is the only safeguard.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits


class AccelBoxInfo(NamedTuple):
  """Diagnostics of `torque_accel_box`.

  Attributes:
    feasible: () bool, zero acceleration is achievable (every slack s_i >= 0), so the guarantee holds
      for every joint not `floored`.
    floored: (n,) bool, the joint's a_max or a_min was raised to +-floor (no guarantee for that joint).
    scale: () the uniform scale t of stage 1 (1 = decoupled limits already feasible, i.e. M diagonal).
    decoupled_max, decoupled_min: (n,) the single-joint accelerations (tau_hi - c)_j / M_jj and
      -(c - tau_lo)_j / M_jj (what the joint could do with all others at rest: an outer estimate).
  """

  feasible: jax.Array
  floored: jax.Array
  scale: jax.Array
  decoupled_max: jax.Array
  decoupled_min: jax.Array


def _safe_ratio(num, den):
  """num / den where den > 0, +inf elsewhere."""
  ok = den > 0
  return jnp.where(ok, num / jnp.where(ok, den, 1.0), jnp.inf)


def torque_accel_box(M: jax.Array, c: jax.Array, tau_max: jax.Array, tau_min: jax.Array | None = None, *,
                     margin: float = 1e-9, floor: float = 1e-6, refine: bool = True):
  r"""Per-joint acceleration box achievable within the torque limits at one state (see module doc).

  Args:
    M: (n, n) joint-space inertia (symmetric positive definite, armature included).
    c: (n,) bias minus passive forces at the current (q, qd): :math:`M \ddot q = \tau - c`
      (with MuJoCo: ``qfrc_bias - qfrc_passive``).
    tau_max: (n,) upper torque limits (> 0 for a feasible box).
    tau_min: (n,) lower torque limits; default ``-tau_max``.
    margin: relative shrink of the radii against rounding (static).
    floor: the smallest |a| returned, so that a_max > 0 > a_min (static).
    refine: run the Gauss-Seidel enlargement (stage 2; static). Without it the box is the uniformly
      scaled decoupled box.

  Returns:
    (a_min, a_max, info): a_min (n,) < 0 < a_max (n,) [rad/s^2]; every a in the box satisfies
    tau_min <= M a + c <= tau_max (for joints not ``info.floored``, at a feasible state); info an
    `AccelBoxInfo`. Batch with `jax.vmap`.

  Example:
    >>> import jax.numpy as jnp
    >>> M = jnp.array([[2.0, 0.5], [0.5, 1.0]]); c = jnp.array([1.0, 0.0])
    >>> a_min, a_max, info = torque_accel_box(M, c, jnp.array([10.0, 5.0]))
    >>> bool(info.feasible), bool(jnp.all(a_min < 0) & jnp.all(a_max > 0))
    (True, True)
  """
  M = jnp.asarray(M)
  c = jnp.asarray(c)
  if M.ndim != 2 or M.shape[0] != M.shape[1] or c.shape != M.shape[:1]:
    raise QpjaxError(f"torque_accel_box: M must be (n, n) and c (n,), got {M.shape} and {c.shape}")
  n = M.shape[0]
  tau_max = jnp.broadcast_to(jnp.asarray(tau_max, M.dtype), (n,))
  tau_min = -tau_max if tau_min is None else jnp.broadcast_to(jnp.asarray(tau_min, M.dtype), (n,))
  Mp, Mm = jnp.maximum(M, 0.0), jnp.maximum(-M, 0.0)
  K = jnp.block([[Mp, Mm], [Mm, Mp]])  # (2n, 2n) >= 0
  s = jnp.concatenate([tau_max - c, c - tau_min])  # (2n,)
  feasible = jnp.all(s >= 0)
  s_pos = jnp.maximum(s, 0.0)
  diag = jnp.diagonal(K)
  w = jnp.where(diag > 0, s_pos / jnp.where(diag > 0, diag, 1.0), 0.0)
  # stage 1: uniform scaling of the decoupled radii
  t = jnp.min(_safe_ratio(s_pos, K @ w))
  t = jnp.clip(jnp.where(jnp.isfinite(t), t, 0.0), 0.0, 1.0)
  x = t * w
  # stage 2: Gauss-Seidel sweep (keeps K x <= s_pos: each step uses only remaining slack)
  if refine:
    for k in range(2 * n):
      slack = jnp.maximum(s_pos - K @ x, 0.0)
      grow = jnp.min(_safe_ratio(slack, K[:, k]))
      x = x.at[k].add(jnp.where(jnp.isfinite(grow), grow, 0.0))
  x = x * (1.0 - margin)
  r_hi, r_lo = x[:n], x[n:]
  # infeasible state: no guarantee anywhere (slack clipped at 0 above); report it
  floored = (r_hi < floor) | (r_lo < floor) | ~feasible
  a_max = jnp.maximum(r_hi, floor)
  a_min = -jnp.maximum(r_lo, floor)
  info = AccelBoxInfo(feasible=feasible, floored=floored, scale=t, decoupled_max=w[:n], decoupled_min=-w[n:])
  return a_min, a_max, info


def box_torque_range(M: jax.Array, c: jax.Array, a_min: jax.Array, a_max: jax.Array):
  """The exact range of the required torque M a + c over the box a_min <= a <= a_max.

  Returns (tau_lo, tau_hi), each (n,): the extremes of row i over all corners (useful to check a box or
  to tell how much torque an acceleration estimate needs at a state).
  """
  Mp, Mm = jnp.maximum(M, 0.0), jnp.maximum(-M, 0.0)
  hi = c + Mp @ a_max - Mm @ a_min
  lo = c + Mp @ a_min - Mm @ a_max
  return lo, hi


def with_accel_limits(limits: JointLimits, a_min: jax.Array, a_max: jax.Array, *,
                      cap: bool = False) -> JointLimits:
  """`limits` with its acceleration pair replaced by (a_min, a_max) (jittable).

  With ``cap=True`` the new box is intersected with the old one (the configuration-dependent box can
  then only tighten a constant estimate, e.g. one that also accounts for the servo's bandwidth).
  """
  if cap:
    a_max = jnp.minimum(a_max, limits.a_max)
    a_min = jnp.maximum(a_min, limits.a_min)
  return limits.replace(a_min=a_min, a_max=a_max)
