r"""Least squares under a box and linear inequality rows (issue #19 item 1; math in docs/rows.md).

Solves

.. math::
   \min_x f(x) = \tfrac12 \|W (A x - b)\|^2 + \tfrac12 \delta \|x\|^2
   \quad \text{s.t.} \quad lo \le x \le hi, \; G x \le g,

with :math:`\delta = \mathrm{damping}\,\|WA\|_F^2` (0 by default: the problem as posed), for
small dense problems (n <= 12 variables, m <= 16 task rows, p <= 16 inequality rows; larger
sizes work, at a cost that grows as (n + p)^3 per iteration).

**Elastic rule (infeasible rows; the box always wins).** The box is hard. The rows are
lexicographically second: the answer minimises f over the box points whose row violation
:math:`v(x) = \max(Gx - g, 0)` has the smallest Euclidean norm,

.. math::
   x^\star = \arg\min \{ f(x) : lo \le x \le hi,\; G x \le g + s^\star \}, \qquad
   s^\star = \arg\min_{lo \le x \le hi} \tfrac12 \|\max(Gx - g, 0)\|^2 ,

the violations measured in the units in which G and g are given (scale a row to weigh it).
The minimal violation vector :math:`s^\star \ge 0` is unique (strict convexity of
:math:`\|\cdot\|^2` on it), and :math:`s^\star = 0` exactly when the rows are feasible in the
box, so a feasible problem is solved as posed (no penalty weight, no approximation). Rows with
g = +inf are off (padding); a zero row with g >= 0 is always satisfied.

**Method.** Two primal active-set phases (Nocedal & Wright, Numerical Optimization, 16.5) with
the same step, one dense KKT solve per iteration:

1. *Phase 1*, variables (x, s): min 1/2 ||s||^2 s.t. G x - s <= g, lo <= x <= hi, started
   from the feasible point x = clip(x0, lo, hi), s = max(G x - g, 0), with the rows violated
   there (tight, s_k > 0) in the initial working set. Its answer x_1 defines
   the relaxed right-hand side g' = max(g, G x_1) = g + s* (x_1 is feasible for it).
2. *Phase 2*, variables x: min f(x) s.t. G x <= g', lo <= x <= hi, started from x_1.

Each iteration solves the equality-constrained problem of the working set (variables fixed at
a bound, rows held at equality) by a masked KKT system (pivoted LU of [K | r]; phase 1 with
the slacks eliminated in closed form, n + p unknowns, `_kkt_step1`; phase 2 with the working
rows gathered into min(p, n) slots, `_kkt_step2`), steps to it or to the first
blocking constraint (which joins the working set), and at the working set's minimiser drops
the most negative multiplier. The working set stays linearly independent (a row blocks only
if the step, which lies in the null space of the working set, moves towards it; a step below
rounding size blocks nothing), so at a degenerate point (more constraints tight than
variables, as with relaxed rows) only an independent subset is held. Two regularisations keep
every KKT system nonsingular and are refined away: a proximal term 1/2 eps ||y - y_k||^2
around the current iterate (column-scaled units, eps = 1e-12 in float64; rank-deficient A,
phase 1's zero curvature in x), and a proximal method of multipliers on the rows
(C_W dy - eps (nu - nu_k) = d_W - C_W y: quasi-definite; its fixed point holds the rows
exactly). A phase stops when two consecutive iterations have been optimal for the same
working set (no blocking constraint, no multiplier below -tol), i.e. after one proximal
refinement. The iteration count is capped (static `iters` per phase); `lax.while_loop` stops
as soon as the problem is converged (a vmapped batch runs in stages, `_staged`, so that it
pays about the mean iteration count rather than the slowest problem's).

Variables are column-scaled (z = D x, D = diag ||W a_j||, as in `qpjax.solver`) and the rows
are normalised to unit norm in z for the solve (the row scaling enters phase 1's objective
as a weight, so the elastic rule stays in the user's units).

**Differentiation** (custom_jvp): through the final active sets. The loops run without
derivatives and only decide the faces; the tangent is that of the closed forms on the final
faces: phase 1's KKT solution on its face gives s* (for relaxed rows), then phase 2's KKT
solution gives x with the relaxed right-hand side g + s*. Both closed forms carry a proximal
weight ~sqrt(machine eps) (1e-8) around the answer so that they stay nonsingular; along
directions the objective does not see (null(A) on the final face) the derivative is 0.
Valid away from active-set changes (where x is not differentiable); checked against central
differences in tests/test_rows.py. The lexicographic rule itself can be discontinuous in G:
for an exactly opposite conflicting pair (u <= a, -u <= -b with u = c^T x, a < b) the
minimal violation does not depend on the variables outside c^T x; tilt one row of the pair and
it depends on them by O(tilt), which sends them to their bounds (the violation comes first). Along perturbations that keep the pair opposite (rows +-J of one feature) it is
continuous.

**Non-finite input** (NaN/inf in A, b, weights, G; NaN or -inf in g; NaN bounds): the answer
is the box point nearest to x0 (or to 0), flagged in `LsqInfo.nonfinite`; rows are ignored
there. The output is always finite.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qpjax import solver as _box
from qpjax.errors import QpjaxError
from qpjax.numerics import match_varying, zero_tangent

DEFAULT_ITERS = 100  # per phase
EPS = {"float64": 1e-12, "float32": 1e-6}  # proximal weight (refined away)
DERIV_EPS = {"float64": 1e-8, "float32": 3e-4}  # proximal weight of the derivative's closed form
_TOL = {"float64": 1e3, "float32": 30.0}  # dual / blocking tolerances, in machine epsilons


class LsqInfo(NamedTuple):
  """Diagnostics of `solve_lsq` (p = number of rows; p = 0 when G is None).

  Attributes:
    objective: () f(x) = 1/2||W(Ax - b)||^2 + 1/2 damping ||WA||_F^2 ||x||^2.
    violation: (p,) max(G x - g, 0) per row (0 on feasible rows; on infeasible problems the
      minimal violation of the elastic rule).
    relaxed: (p,) bool, rows whose right-hand side the elastic rule raised (infeasible rows).
    active: (p,) bool, rows in the final working set (held at equality).
    multipliers: (p,) Lagrange multipliers of the rows (>= 0, in the units of G and g, of
      the relaxed problem).
    at_lower, at_upper: (n,) bool, variables fixed at a bound (lo == hi: at_lower).
    residual: () scaled KKT residual of the relaxed problem: stationarity on the free
      variables and negative multipliers, relative to the gradient scale (0 at the optimum).
    iterations: () int32, iterations of both phases.
    converged: () bool, both phases stopped on their optimality test (not on the cap).
    nonfinite: () bool, non-finite input: x is the fallback (box point nearest x0).
  """

  objective: jax.Array
  violation: jax.Array
  relaxed: jax.Array
  active: jax.Array
  multipliers: jax.Array
  at_lower: jax.Array
  at_upper: jax.Array
  residual: jax.Array
  iterations: jax.Array
  converged: jax.Array
  nonfinite: jax.Array


# ---------------------------------------------------------------------------
# The generic phase: min 1/2 y^T H y + c^T y  s.t.  C y <= d, lo <= y <= hi (H PSD; a
# proximal term keeps the KKT systems nonsingular). The gradient is supplied as a function
# (phase 2 computes it from the residual, which rounds better).


class _Phase(NamedTuple):
  H: jax.Array  # (N, N)
  gA: object  # None: gradient H y (phase 1); else (m, N): gradient gA^T (gA y - gb) + gdamp y
  gb: object  # (m,) or None
  gdamp: object  # (N,) or None
  C: jax.Array  # (P, N) rows, unit norm or zero
  d: jax.Array  # (P,) right-hand side, +inf = off
  lo: jax.Array  # (N,)
  hi: jax.Array  # (N,)
  eq: jax.Array  # (N,) bool, lo == hi
  mu: jax.Array  # () proximal weight
  dtol: jax.Array  # () multiplier tolerance
  btol: jax.Array  # () relative blocking tolerance
  ptol: jax.Array  # () a step shorter than this is no step (no blocking test on rounding noise)
  sw: object = None  # phase 1 only: (P,) slack weights (H's slack block is diag(sw)); see _kkt_step1


def _grad(ph: _Phase, y):
  """The phase's gradient at y (phase 2 from the residual, which rounds better)."""
  if ph.gA is None:
    return ph.H @ y
  return ph.gA.T @ (ph.gA @ y - ph.gb) + ph.gdamp * y


class _St(NamedTuple):
  y: jax.Array
  fl: jax.Array  # (N,) bool at lower
  fu: jax.Array  # (N,) bool at upper
  act: jax.Array  # (P,) bool rows at equality
  nu: jax.Array  # (P,) row multipliers of the last full step
  lam: jax.Array  # (N,) box multipliers (>= 0 when right), of the last full step
  it: jax.Array
  opt: jax.Array  # the last iteration was optimal for its working set
  conv: jax.Array


def _kkt_step(H, g0, mu, C, d, lo, hi, y, fl, fu, act, nu0, delta):
  """The working set's proximal minimiser as a correction of y:

  y + dy = argmin 1/2 y'^T H y' + c^T y' + 1/2 mu ||y' - y||^2 s.t. y'_i = bound_i (fixed),
  C_k y' = d_k (act), with g0 = H y + c, the rows' multipliers regularised as a proximal
  method of multipliers around nu0 (C_k dy - delta (nu_k - nu0_k) = d_k - C_k y): the system
  is quasi-definite, nonsingular even for linearly dependent rows (the relaxed rows of an
  infeasible problem), and its fixed point (nu = nu0) satisfies the rows exactly. Returns
  (dy, nu, r): the row multipliers nu (0 off the working set) and r = g0 + (H + mu) dy +
  C^T nu, the gradient of the Lagrangian without the box terms (its fixed entries are the box
  multipliers, +r at lower, -r at upper)."""
  N = H.shape[0]
  P = C.shape[0]
  fixed = fl | fu
  yb = jnp.where(fl, lo, jnp.where(fu, hi, y))
  Hm = H + mu * jnp.eye(N, dtype=H.dtype)
  eyeP = jnp.eye(P, dtype=H.dtype)
  K11 = jnp.where(fixed[:, None], jnp.eye(N, dtype=H.dtype), Hm)
  K12 = jnp.where(fixed[:, None], 0.0, C.T)
  K21 = jnp.where(act[:, None], C, 0.0)
  K22 = jnp.where(act[:, None], -delta * eyeP, eyeP)
  K = jnp.block([[K11, K12], [K21, K22]])
  dsafe = jnp.where(act, d, 0.0)
  r1 = jnp.where(fixed, yb - y, -g0)
  r2 = jnp.where(act, dsafe - C @ y - delta * nu0, 0.0)
  sol = jnp.linalg.solve(K, jnp.concatenate([r1, r2]))
  dy = jnp.where(fixed, yb - y, sol[:N])
  nu = jnp.where(act, sol[N:], 0.0)
  r = g0 + Hm @ dy + C.T @ nu
  return dy, nu, r


def _lu_solve(K, r):
  """K^-1 r by a partially pivoted LU of [K | r] (the pivots are K's: getrf on the N x (N + 1)
  matrix picks them in K's columns and carries r along, L^-1 P r), then one back substitution:
  `jnp.linalg.solve`'s factorisation without its permutation and forward substitution."""
  N = K.shape[0]
  lu = jax.lax.linalg.lu(jnp.concatenate([K, r[:, None]], axis=1))[0]
  return jax.lax.linalg.triangular_solve(lu[:, :N], lu[:, N:], left_side=True, lower=False)[:, 0]


def _kkt_step1(ph: _Phase, y, fl, fu, act, nu0):
  """`_kkt_step` for phase 1 (y = (z, s), H = diag(0, sw), rows C = [Cz, -I / rn2], slacks
  never fixed) with the slacks eliminated: the same solution from an (n + P) system instead
  of (n + 2P).

  Row k's slack enters only its own equations, (sw_k + mu) ds_k - nu_k / rn2_k = -sw_k s_k and
  row k's (C_k dy - mu nu_k = ...), so ds_k = (nu_k / rn2_k - sw_k s_k) / (sw_k + mu) exactly,
  and the rows' equations become Cz_k dz - (1 / (rn2_k^2 (sw_k + mu)) + mu) nu_k = rhs_k -
  sw_k s_k / (rn2_k (sw_k + mu)). What is left is quasi-definite in (dz, nu), z's block mu I
  (phase 1 has no curvature in z), and is solved by the same pivoted LU."""
  w = jnp.where
  P = ph.sw.shape[0]
  n = y.shape[0] - P
  mu = ph.mu
  dt = y.dtype
  z, sl = y[:n], y[n:]
  Cz = ph.C[:, :n]
  ic = -ph.C[:, n:].diagonal()  # 1 / rn2 (the slack column of row k, negated)
  a = ph.sw + mu
  flz, fuz = fl[:n], fu[:n]
  fixed = flz | fuz
  zb = w(flz, ph.lo[:n], w(fuz, ph.hi[:n], z))
  eyen = jnp.eye(n, dtype=dt)
  eyeP = jnp.eye(P, dtype=dt)
  K11 = w(fixed[:, None], eyen, mu * eyen)
  K12 = w(fixed[:, None], 0.0, Cz.T)
  K21 = w(act[:, None], Cz, 0.0)
  K22 = w(act[:, None], -(ic * ic / a + mu) * eyeP, eyeP)
  K = jnp.block([[K11, K12], [K21, K22]])
  cy = Cz @ z - ic * sl
  r1 = w(fixed, zb - z, 0.0)
  r2 = w(act, w(act, ph.d, 0.0) - cy - mu * nu0 - ic * ph.sw * sl / a, 0.0)
  sol = _lu_solve(K, jnp.concatenate([r1, r2]))
  dz = w(fixed, zb - z, sol[:n])
  nu = w(act, sol[n:], 0.0)
  ds = (ic * nu - ph.sw * sl) / a
  rz = mu * dz + Cz.T @ nu
  rs = ph.sw * sl + a * ds - ic * nu
  return jnp.concatenate([dz, ds]), nu, jnp.concatenate([rz, rs])


def _kkt_step2(ph: _Phase, y, fl, fu, act, nu0):
  """`_kkt_step` for phase 2 with the working rows gathered into S = min(P, N) slots: an
  (N + S) system instead of (N + P). The working set is linearly independent (fixed
  variables and rows together, `_phase_step`), so it holds at most N - #fixed <= N rows;
  `_phase_step` lets no row join a full set of S slots."""
  w = jnp.where
  N = y.shape[0]
  P = ph.C.shape[0]
  S = min(P, N)
  dt = y.dtype
  fixed = fl | fu
  yb = w(fl, ph.lo, w(fu, ph.hi, y))
  idx = jnp.nonzero(act, size=S, fill_value=P)[0]  # the working rows in index order, then P
  used = idx < P
  Cw = w(used[:, None], jnp.take(ph.C, idx, axis=0, mode="clip"), 0.0)
  dw = w(used, jnp.take(ph.d, idx, mode="clip"), 0.0)
  nw0 = w(used, jnp.take(nu0, idx, mode="clip"), 0.0)
  mu = ph.mu
  eyeN = jnp.eye(N, dtype=dt)
  eyeS = jnp.eye(S, dtype=dt)
  K11 = w(fixed[:, None], eyeN, ph.H + mu * eyeN)
  K12 = w(fixed[:, None], 0.0, Cw.T)
  K22 = w(used[:, None], -mu * eyeS, eyeS)
  K = jnp.block([[K11, K12], [Cw, K22]])
  g0 = _grad(ph, y)
  r1 = w(fixed, yb - y, -g0)
  r2 = w(used, dw - Cw @ y - mu * nw0, 0.0)
  sol = _lu_solve(K, jnp.concatenate([r1, r2]))
  dy = w(fixed, yb - y, sol[:N])
  nu = jnp.zeros((P,), dt).at[idx].set(w(used, sol[N:], 0.0), mode="drop")
  r = g0 + ph.H @ dy + mu * dy + ph.C.T @ nu
  return dy, nu, r


def _phase_step(ph: _Phase, s: _St) -> _St:
  w = jnp.where
  N = s.y.shape[0]
  P = ph.C.shape[0]
  fixed = s.fl | s.fu
  if ph.sw is not None:
    dy, nu, r = _kkt_step1(ph, s.y, s.fl, s.fu, s.act, s.nu)
  else:
    dy, nu, r = _kkt_step2(ph, s.y, s.fl, s.fu, s.act, s.nu)
  # ratio test over the rows off the working set and the free variables' bounds
  size = jnp.max(jnp.abs(dy))
  moves = size > ph.ptol
  Cd = ph.C @ dy
  slack = jnp.maximum(ph.d - ph.C @ s.y, 0.0)
  brow = moves & ~s.act & (Cd > ph.btol * size) & jnp.isfinite(ph.d)
  if ph.sw is None:  # phase 2: the working rows have min(P, N) slots (_kkt_step2)
    brow = brow & (jnp.sum(s.act) < min(P, N))
  arow = w(brow, slack / w(brow, Cd, 1.0), jnp.inf)
  free = ~fixed
  blo = moves & free & (dy < -ph.btol * size) & jnp.isfinite(ph.lo)
  bhi = moves & free & (dy > ph.btol * size) & jnp.isfinite(ph.hi)
  alo = w(blo, jnp.maximum(s.y - ph.lo, 0.0) / w(blo, -dy, 1.0), jnp.inf)
  ahi = w(bhi, jnp.maximum(ph.hi - s.y, 0.0) / w(bhi, dy, 1.0), jnp.inf)
  alphas = jnp.concatenate([arow, alo, ahi])
  k = jnp.argmin(alphas)
  alpha = alphas[k]
  full = ~(alpha < 1.0)
  t = jnp.minimum(alpha, 1.0)
  y = s.y + t * dy
  # blocking constraint joins the working set (partial step)
  onehot = jnp.arange(P + 2 * N) == k
  add = onehot & ~full
  act = s.act | add[:P]
  fl = s.fl | add[P:P + N]
  fu = s.fu | add[P + N:]
  y = w(fl, ph.lo, w(fu, ph.hi, y))
  # full step: the working set's minimiser; drop the most negative multiplier
  lam = w(s.fl, r, w(s.fu, -r, 0.0))
  droppable_box = fixed & ~ph.eq
  score = jnp.concatenate([w(s.act, -nu, -jnp.inf), w(droppable_box, -lam, -jnp.inf)])
  j = jnp.argmax(score)
  neg = full & (score[j] > ph.dtol)
  drop = (jnp.arange(P + N) == j) & neg
  act = act & ~drop[:P]
  fl = fl & ~drop[P:]
  fu = fu & ~drop[P:]
  opt = full & ~neg
  nu_o = w(full, nu, s.nu)
  lam_o = w(full, lam, s.lam)
  return _St(y, fl, fu, act, nu_o, lam_o, s.it + 1, opt, opt & s.opt)


def _loop(ph: _Phase, s: _St, lim) -> _St:
  """Iterate one problem until it is converged or has run `lim` iterations (in all)."""
  return jax.lax.while_loop(lambda s: ~s.conv & (s.it < lim), lambda s: _phase_step(ph, s),
                            match_varying(s, ph, lim))


# A vmapped batch (of at least _MIN_STAGED problems) runs each phase in two stages, as
# `qpjax.solver.STAGES` does for the box solver: every problem up to FIRST iterations, then,
# while any problem is left, up to a further ROUND iterations on a batch of 1/SHARE of the size
# gathered from the problems not yet converged. Each problem takes the same steps as alone (the
# loop only pauses it); the batch pays about the mean iteration count instead of the slowest
# problem's (p = 16: mean 10 and 13 iterations per phase, the slowest 35), for one more
# compiled loop per phase.
FIRST, ROUND, SHARE = 8, 8, 8
_MIN_STAGED = 256  # smaller batches run in one stage


def _staged(ph: _Phase, s: _St, iters: int) -> _St:
  """`_loop` to `iters` on a batch (batch-leading ph and s), in the two stages above."""
  size = s.it.shape[0]
  run = jax.vmap(_loop)
  full = lambda k: jnp.full((size,), k, jnp.int32)
  if size < _MIN_STAGED:
    return run(ph, s, full(iters))
  s = run(ph, s, full(min(iters, FIRST)))
  cap = -(-size // SHARE)
  todo = lambda s: ~s.conv & (s.it < iters)

  def body(s):
    idx = jnp.nonzero(todo(s), size=cap, fill_value=size)[0]
    take = lambda v: jnp.take(v, idx, axis=0, mode="clip")
    sub = jax.tree.map(take, s)
    sub = run(jax.tree.map(take, ph), sub, jnp.minimum(sub.it + ROUND, iters))
    return jax.tree.map(lambda v, u: v.at[idx].set(u, mode="drop"), s, sub)

  return jax.lax.while_loop(lambda s: jnp.any(todo(s)), body, match_varying(s, ph))


@functools.lru_cache(maxsize=None)
def _runner(iters: int):
  """`_loop` for one problem, with a vmap rule that runs a batch in stages (`_staged`)."""
  f = jax.custom_batching.custom_vmap(lambda ph, s: _loop(ph, s, iters))

  @f.def_vmap
  def _rule(axis_size, in_batched, ph, s):
    bcast = lambda a, bt: a if bt else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
    ph, s = jax.tree.map(bcast, (ph, s), tuple(in_batched))
    out = _staged(ph, s, iters)
    return out, jax.tree.map(lambda _: True, out)

  return f


def _phase_run(ph: _Phase, y0, fl0, fu0, iters: int, act0=None) -> _St:
  N = y0.shape[0]
  P = ph.C.shape[0]
  act0 = jnp.zeros((P,), bool) if act0 is None else act0
  s = _St(y0, fl0, fu0, act0, jnp.zeros((P,), y0.dtype),
          jnp.zeros((N,), y0.dtype), jnp.zeros((), jnp.int32), jnp.zeros((), bool),
          jnp.zeros((), bool))
  return _runner(iters)(ph, s)


# ---------------------------------------------------------------------------
# The two phases on the scaled problem.


class _Task(NamedTuple):
  """The task in column-scaled variables z = D x (the fields of `qpjax.solver._Problem` that
  are used here, computed with dense jnp operations: `qpjax._linalg`'s unrolled
  batch-trailing primitives serve the box solver's own batching rule; under a plain vmap their
  per-element slices tripled this module's compile time)."""

  A: jax.Array  # (m, n) W A D^-1 (unit columns)
  b: jax.Array  # (m,) W b
  d: jax.Array  # (n,) D = ||W a_j|| (1 for a zero column)
  H: jax.Array  # (n, n) A^T A + diag(damp)
  damp: jax.Array  # (n,) damping in scaled variables, delta / D^2
  delta: jax.Array  # () absolute damping, damping ||W A||_F^2
  lo: jax.Array  # (n,) D lo
  hi: jax.Array  # (n,) D hi
  eq: jax.Array  # (n,) lo == hi


def _task(A, b, lo, hi, w, damping) -> _Task:
  Aw = A * w[:, None]
  nrm2 = jnp.sum(Aw * Aw, axis=0)
  d = jnp.where(nrm2 > 0, jnp.sqrt(nrm2), 1.0)
  Ah = Aw / d[None, :]
  delta = damping * jnp.sum(nrm2)
  big = jnp.asarray(1.0 / jnp.finfo(A.dtype).eps, A.dtype)
  damp = jnp.minimum(delta / (d * d), big)
  H = Ah.T @ Ah + jnp.diag(damp)
  return _Task(Ah, b * w, d, H, damp, delta, d * lo, d * hi, lo == hi)


def _task_grad(p: _Task, z, r):
  """A^T r + damp z, the gradient of f in scaled variables from its residual r = A z - b."""
  return p.A.T @ r + p.damp * z


class _Scaled(NamedTuple):
  p: _Task  # column-scaled task, box, damping
  Gh: jax.Array  # (P, n) rows in z units, unit norm (zero rows stay zero)
  gh: jax.Array  # (P,) right-hand side / row norm
  rn: jax.Array  # (P,) row norms ||G_k D^-1|| (1 for a zero row)


def _scale(A, b, lo, hi, w, G, g, damping):
  p = _task(A, b, lo, hi, w, damping)
  Gz = G / p.d[None, :]
  nrm = jnp.sqrt(jnp.sum(Gz * Gz, axis=1))
  rn = jnp.where(nrm > 0, nrm, 1.0)
  return _Scaled(p, Gz / rn[:, None], g / rn, rn)


def _tols(dt):
  name = jnp.dtype(dt).name
  meps = jnp.finfo(dt).eps
  return _TOL[name] * meps


def _phase1(sc: _Scaled, mu, z0):
  """Phase 1 data: y = (z, s_hat), rows G_hat z - s_hat <= g_hat, objective 1/2 sum rn^2
  s_hat^2 (= 1/2 ||s||^2 in the user's units)."""
  p = sc.p
  n = p.lo.shape[0]
  P = sc.gh.shape[0]
  dt = p.lo.dtype
  wts = sc.rn * sc.rn
  H = jnp.zeros((n + P, n + P), dt).at[n:, n:].set(jnp.diag(wts))
  C = jnp.concatenate([sc.Gh, -jnp.eye(P, dtype=dt)], axis=1)
  rn2 = jnp.sqrt(jnp.sum(C * C, axis=1))
  C = C / rn2[:, None]
  d = sc.gh / rn2
  inf = jnp.full((P,), jnp.inf, dt)
  lo = jnp.concatenate([p.lo, -inf])
  hi = jnp.concatenate([p.hi, inf])
  eq = jnp.concatenate([p.eq, jnp.zeros((P,), bool)])
  s0 = jnp.where(jnp.isfinite(sc.gh), jnp.maximum(sc.Gh @ z0 - sc.gh, 0.0), 0.0)
  y0 = jnp.concatenate([z0, s0])
  tol = _tols(dt)
  gscale = jnp.maximum(jnp.max(wts * s0), jnp.finfo(dt).tiny)
  fin = lambda v: jnp.where(jnp.isfinite(v), jnp.abs(v), 0.0)
  ys = jnp.maximum(jnp.max(jnp.abs(y0)), jnp.max(jnp.maximum(fin(lo), fin(hi))))
  return _Phase(H, None, None, None, C, d, lo, hi, eq, mu, tol * gscale, tol, tol * ys, wts), y0


def _phase2(sc: _Scaled, mu, gprime, zref):
  p = sc.p
  n = p.lo.shape[0]
  dt = p.lo.dtype
  tol = _tols(dt)
  fin = lambda v: jnp.where(jnp.isfinite(v), jnp.abs(v), 0.0)
  zs = jnp.maximum(jnp.max(jnp.maximum(fin(p.lo), fin(p.hi))), jnp.max(jnp.abs(zref)))
  bn = jnp.sqrt(jnp.sum(p.b * p.b))
  sig = jnp.sqrt(jnp.maximum(jnp.trace(p.H), 1.0))
  gscale = jnp.maximum(sig * (sig * zs + bn), jnp.finfo(dt).tiny)
  return _Phase(p.H, p.A, p.b, p.damp, sc.Gh, gprime, p.lo, p.hi, p.eq, mu,
                tol * gscale * n, tol, tol * zs), gscale


class _Out(NamedTuple):
  x: jax.Array
  at_lo: jax.Array
  at_hi: jax.Array
  act: jax.Array
  nu: jax.Array
  relaxed: jax.Array
  viol: jax.Array
  objective: jax.Array
  residual: jax.Array
  it: jax.Array
  conv: jax.Array
  bad: jax.Array
  # final faces and points (for the derivative)
  y1: jax.Array
  fl1: jax.Array
  fu1: jax.Array
  act1: jax.Array
  nu1: jax.Array
  z2: jax.Array


def _sanitize(A, b, lo, hi, w, x0):
  """`qpjax.solver._sanitize` for one problem (dense reductions): non-finite A, b, w or a NaN
  bound set the flag `bad` (their values replaced); an inverted box is taken as lo."""
  finite = jnp.all(jnp.isfinite(A)) & jnp.all(jnp.isfinite(b)) & jnp.all(jnp.isfinite(w))
  finite = finite & ~jnp.any(jnp.isnan(lo)) & ~jnp.any(jnp.isnan(hi))
  lo = jnp.where(jnp.isnan(lo), -jnp.inf, lo)
  hi = jnp.maximum(jnp.where(jnp.isnan(hi), jnp.inf, hi), lo)
  A = jnp.where(finite, A, 0.0)
  b = jnp.where(finite, b, 0.0)
  w = jnp.where(finite, w, 1.0)
  x0 = jnp.where(jnp.isfinite(x0), x0, 0.0)
  return A, b, lo, hi, w, x0, ~finite


def _finite_or_zero(x):
  return jnp.where(jnp.isfinite(x), x, 0.0)


def _sanitize_rows(G, g):
  ok = jnp.all(jnp.isfinite(G)) & ~jnp.any(jnp.isnan(g) | (g == -jnp.inf))
  G = jnp.where(ok, G, 0.0)
  g = jnp.where(ok, g, jnp.inf)
  g = jnp.where(jnp.isnan(g) | (g == -jnp.inf), jnp.inf, g)
  return G, g, ~ok


def _solve_impl(A, b, lo, hi, w, G, g, damping, x0, iters1, iters2):
  dt = A.dtype
  A, b, lo, hi, w, x0, bad = _sanitize(A, b, lo, hi, w, x0)
  G, g, badg = _sanitize_rows(G, g)
  bad = bad | badg
  eps = jnp.asarray(EPS[jnp.dtype(dt).name], dt)
  sc = _scale(A, b, lo, hi, w, G, g, damping)
  p = sc.p
  n = p.lo.shape[0]
  P = sc.gh.shape[0]
  z0 = jnp.clip(p.d * jnp.clip(x0, lo, hi), p.lo, p.hi)
  ph1, y0 = _phase1(sc, eps, z0)
  s1 = _phase_run(ph1, y0, jnp.concatenate([p.eq, jnp.zeros((P,), bool)]),
                  jnp.zeros((n + P,), bool), iters1, act0=y0[n:] > 0)
  z1 = s1.y[:n]
  Gz1 = sc.Gh @ z1
  gprime = jnp.maximum(sc.gh, Gz1)
  stol = 1e3 * jnp.finfo(dt).eps * (jnp.abs(sc.gh) + jnp.max(jnp.abs(z1)))
  relaxed = jnp.isfinite(sc.gh) & (Gz1 - sc.gh > stol)
  ph2, gscale = _phase2(sc, eps, gprime, z1)
  s2 = _phase_run(ph2, z1, p.eq, jnp.zeros((n,), bool), iters2)
  w_ = jnp.where
  x = w_(s2.fl, lo, w_(s2.fu, hi, jnp.clip(s2.y / p.d, lo, hi)))
  x = _finite_or_zero(w_(bad, jnp.clip(x0, lo, hi), x))
  z = p.d * x
  r = p.A @ z - p.b
  objective = 0.5 * jnp.sum(r * r) + 0.5 * p.delta * jnp.sum(x * x)
  viol = jnp.where(jnp.isfinite(g), jnp.maximum(G @ x - g, 0.0), 0.0)
  # KKT residual of the relaxed problem at the final point, with the last multipliers
  gr = _task_grad(p, z, r) + sc.Gh.T @ s2.nu
  fixed = s2.fl | s2.fu
  stat = jnp.max(jnp.where(fixed, 0.0, jnp.abs(gr)))
  dual = jnp.maximum(jnp.max(jnp.maximum(-s2.nu, 0.0), initial=0.0),
                     jnp.max(jnp.where(fixed & ~p.eq, jnp.maximum(-s2.lam, 0.0), 0.0)))
  residual = jnp.maximum(stat, dual) / gscale
  conv = s1.conv & s2.conv & ~bad
  # multipliers in the user's units: G_hat z <= g_hat is (G x <= g) / rn
  nu = s2.nu / sc.rn
  return _Out(x, w_(bad, x <= lo, s2.fl), w_(bad, (x >= hi) & ~(x <= lo), s2.fu),
              s2.act & ~bad, w_(bad, 0.0, nu), relaxed & ~bad, viol,
              w_(bad, jnp.inf, objective), w_(bad, jnp.inf, residual), s1.it + s2.it, conv,
              bad, s1.y, s1.fl, s1.fu, s1.act, s1.nu, s2.y)


def _final(A, b, lo, hi, w, G, g, damping, o: _Out):
  """The closed forms on the final faces (differentiable; see the module docstring)."""
  sg = jax.lax.stop_gradient
  dt = A.dtype
  A, b, lo, hi, w, _, _ = _sanitize(A, b, lo, hi, w, lo)
  G, g, _ = _sanitize_rows(G, g)
  mu = jnp.asarray(DERIV_EPS[jnp.dtype(dt).name], dt)
  sc = _scale(A, b, lo, hi, w, G, g, damping)
  p = sc.p
  n = p.lo.shape[0]
  ph1, _ = _phase1(sc, mu, p.lo)
  y1 = sg(o.y1)
  dy, _, _ = _kkt_step(ph1.H, _grad(ph1, y1), mu, ph1.C, ph1.d, ph1.lo, ph1.hi, y1, o.fl1, o.fu1,
                       o.act1, sg(o.nu1), mu)
  s_hat = (y1 + dy)[n:]
  gprime = jnp.where(o.relaxed, sc.gh + s_hat, sc.gh)
  ph2, _ = _phase2(sc, mu, gprime, sg(o.z2))
  z2 = sg(o.z2)
  dz, _, _ = _kkt_step(ph2.H, _grad(ph2, z2), mu, ph2.C, ph2.d, ph2.lo, ph2.hi, z2, o.at_lo,
                       o.at_hi, o.act, sg(o.nu) * sc.rn, mu)
  x = (z2 + dz) / p.d
  return jnp.where(o.at_lo, lo, jnp.where(o.at_hi, hi, x))


@functools.partial(jax.custom_jvp, nondiff_argnums=(9, 10))
def _solve(A, b, lo, hi, w, G, g, damping, x0, iters1, iters2):
  return _solve_impl(A, b, lo, hi, w, G, g, damping, x0, iters1, iters2)


@_solve.defjvp
def _solve_jvp(iters1, iters2, primals, tangents):
  o = _solve_impl(*primals, iters1, iters2)
  _, dx = jax.jvp(lambda *a: _final(*a, o), primals[:8], tangents[:8])
  dx = jnp.where(o.bad, 0.0, dx)
  z = jnp.zeros_like
  f0 = zero_tangent
  tan = _Out(dx, f0(o.at_lo), f0(o.at_hi), f0(o.act), z(o.nu), f0(o.relaxed), z(o.viol),
             z(o.objective), z(o.residual), f0(o.it), f0(o.conv), f0(o.bad), z(o.y1), f0(o.fl1),
             f0(o.fu1), f0(o.act1), z(o.nu1), z(o.z2))
  return o, tan


_solve_jit = jax.jit(_solve, static_argnums=(9, 10))  # one program per shape (see `qpjax.solver`)


def solve_lsq(A, b, lo, hi, G=None, g=None, weights=None, *, damping=0.0, x0=None,
              iters: int | None = None):
  r"""Solve min 1/2||W(Ax - b)||^2 (+ 1/2 damping ||WA||_F^2 ||x||^2) s.t. lo <= x <= hi, G x <= g.

  Infeasible rows follow the elastic rule of the module docstring: the box always holds, the
  row violation ||max(Gx - g, 0)|| (units of G, g) is minimised first, then the objective.
  One problem per call; batch with `jax.vmap`; differentiable (jvp, grad) through the final
  active sets. G = None forwards to `qpjax.solve_box_lsq` (its answer; info fields of the
  rows are then empty).

  Args:
    A: (m, n) task matrix. b: (m,) desired task value.
    lo, hi: (n,) bounds (+-inf allowed; an inverted box is taken as lo).
    G: optional (p, n) inequality rows. g: (p,) right-hand side; g_k = +inf switches row k
      off (for padding to a common p under vmap).
    weights: optional (m,) diagonal task weights W.
    damping: deliberate Tikhonov damping relative to ||W A||_F^2 (default 0).
    x0: optional (n,) start point of phase 1 (clipped to the box) and the non-finite fallback.
    iters: static cap on the iterations of each phase (default 100; G = None: the
      `solve_box_lsq` cap, default 150). A cold start needs about one iteration per
      constraint that becomes active or is dropped, plus two (the proximal refinement).

  Returns:
    (x, info): x (n,) finite, inside [lo, hi]; info an `LsqInfo`.

  Example:
    >>> import jax.numpy as jnp, qpjax
    >>> x, info = qpjax.solve_lsq(jnp.eye(2), jnp.array([1.0, 1.0]), -2 * jnp.ones(2),
    ...                           2 * jnp.ones(2), G=jnp.array([[1.0, 1.0]]), g=jnp.array([1.0]))
    >>> [round(float(v), 6) for v in x], bool(info.active[0])
    ([0.5, 0.5], True)
  """
  A = jnp.asarray(A)
  b = jnp.asarray(b)
  if A.ndim != 2:
    raise QpjaxError(f"solve_lsq: A must be (m, n), got shape {A.shape}")
  m, n = A.shape
  if b.shape != (m,):
    raise QpjaxError(f"solve_lsq: b must be ({m},) for A {A.shape}, got {b.shape}")
  if iters is not None and (not isinstance(iters, (int, np.integer)) or isinstance(iters, bool)
                            or iters < 0):
    raise QpjaxError(f"solve_lsq: iters must be a non-negative int, got {iters!r}")
  if not isinstance(damping, jax.core.Tracer) and (not np.isfinite(damping) or damping < 0):
    raise QpjaxError(f"solve_lsq: damping must be finite and >= 0, got {damping}")
  if (G is None) != (g is None):
    raise QpjaxError("solve_lsq: G and g go together (both or neither)")
  dt = jnp.result_type(A.dtype, b.dtype, jnp.float32)
  if G is not None:
    G = jnp.asarray(G)
    g = jnp.asarray(g)
    if G.ndim != 2 or G.shape[1] != n:
      raise QpjaxError(f"solve_lsq: G must be (p, {n}), got shape {G.shape}")
    if g.shape != (G.shape[0],):
      raise QpjaxError(f"solve_lsq: g must be ({G.shape[0]},) for G {G.shape}, got {g.shape}")
    dt = jnp.result_type(dt, G.dtype, g.dtype)
  A = A.astype(dt)
  b = b.astype(dt)
  lo = jnp.broadcast_to(jnp.asarray(lo, dt), (n,))
  hi = jnp.broadcast_to(jnp.asarray(hi, dt), (n,))
  if weights is not None:
    weights = jnp.asarray(weights, dt)
    if weights.shape != (m,):
      raise QpjaxError(f"solve_lsq: weights must be ({m},), got {weights.shape}")
  w = jnp.ones((m,), dt) if weights is None else weights
  x0 = jnp.zeros((n,), dt) if x0 is None else jnp.broadcast_to(jnp.asarray(x0, dt), (n,))
  damping = jnp.asarray(damping, dt)
  if G is None or G.shape[0] == 0:
    x, bi = _box.solve_box_lsq(A, b, lo, hi, weights=weights, x0=x0, damping=damping,
                               **({} if iters is None else {"iters": int(iters)}))
    e = jnp.zeros((0,), dt)
    eb = jnp.zeros((0,), bool)
    return x, LsqInfo(bi.objective, e, eb, eb, e, bi.at_lower, bi.at_upper, bi.residual,
                      bi.iterations, bi.converged, bi.nonfinite)
  G = G.astype(dt)
  g = g.astype(dt)
  iters = DEFAULT_ITERS if iters is None else int(iters)
  o = _solve_jit(A, b, lo, hi, w, G, g, damping, x0, iters, iters)
  info = LsqInfo(o.objective, o.viol, o.relaxed, o.act, o.nu, o.at_lo, o.at_hi, o.residual,
                 o.it, o.conv, o.bad)
  return o.x, info
