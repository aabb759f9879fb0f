r"""Box-constrained least squares as a mixed complementarity problem (SPEC sections 3-4).

Solves

.. math::
   x^\star = \arg\min_{lo \le x \le hi} \tfrac12 \|W (A x - b)\|^2 + \tfrac12 \varepsilon \|x\|^2,

whose optimality conditions are the MCP: find lo <= x <= hi with F(x) = H x + c,
H = A^T W^2 A + eps I, c = -A^T W^2 b, such that x_i = lo_i => F_i >= 0,
x_i = hi_i => F_i <= 0 and lo_i < x_i < hi_i => F_i = 0.

The method is a dual active-set Newton method on the MCP (Goldfarb & Idnani 1983,
specialised to a box): it starts from the unconstrained minimiser, keeps a working set
of variables fixed at a bound whose multipliers
:math:`\lambda_i = \pm F_i(x) \ge 0` stay non-negative (dual feasibility), and at each
iteration moves the most violated free variable to its bound along the exact Newton
path, dropping a working-set variable when its multiplier reaches zero first (the
safeguard: the dual objective increases strictly, so the iteration can neither cycle
nor stall and terminates finitely). Every iteration costs one Cholesky factorisation
of a small SPD matrix: (m x m) :math:`A_F A_F^T + \varepsilon I` when m < n (then
:math:`x_F = -A_F^T (A_F A_F^T + \varepsilon I)^{-1}(A_B x_B - b)`, exact for rank
deficient A), else (n x n) the masked H. The iteration count is fixed (a Python-unrolled
loop): a converged problem stays put, so a batch costs the same as one problem and
both forward- and reverse-mode differentiation work.

Differentiation is implicit, through the final active set (SPEC section 4): with free
set F and bound set B, x_B = the bound values and x_F = -H_FF^{-1}(c_F + H_FB x_B);
`solve_box_lsq` is a `jax.custom_jvp` whose tangent is the JVP of that closed form, so
`jax.jvp`, `jax.jacfwd` and `jax.grad` all work.

References:
  D. Goldfarb, A. Idnani, "A numerically stable dual method for solving strictly
  convex quadratic programs", Mathematical Programming 27, 1983.
  D. P. Bertsekas, "Projected Newton methods for optimization problems with simple
  constraints", SIAM J. Control Optim. 20(2), 1982.
  L.-P. Ellekilde et al., "Robust control for high-speed visual servoing
  applications", 2007 (the MCP formulation; solved there with PATH).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qpjax.errors import QpjaxError

DEFAULT_EPS = 1e-6
DEFAULT_ITERS = 28
PDAS_ITERS = 2


class SolveInfo(NamedTuple):
  """Diagnostics of `solve_box_lsq`.

  Attributes:
    residual: () natural residual ``max|x - clip(x - F(x)/sigma, lo, hi)|`` of the
      MCP scaled by sigma = ||W A||_F^2 + eps (so it is in the units of x); 0 at the
      exact solution.
    objective: () the objective value 1/2||W(Ax - b)||^2 + 1/2 eps ||x||^2.
    at_lower: (n,) bool, variables fixed at their lower bound.
    at_upper: (n,) bool, variables fixed at their upper bound (lo == hi: both False
      for neither; such variables are reported at_lower).
    exact: () bool, the task is realised: ||W(Ax - b)|| <= 1e-6 (f64: 1e-9) ||W b||.
    iterations: () int32, iterations that changed the state (<= iters; equal to
      iters when the problem may not have converged).
    nonfinite: () bool, the input held NaN/inf (A, b, weights; NaN in lo/hi); the
      output is then the fallback: the box point nearest to x0 (or to 0).
  """

  residual: jax.Array
  objective: jax.Array
  at_lower: jax.Array
  at_upper: jax.Array
  exact: jax.Array
  iterations: jax.Array
  nonfinite: jax.Array


# ---------------------------------------------------------------------------
# Small dense SPD solves, unrolled into elementwise operations.


def _chol_factor(G: jax.Array):
  """Unrolled Cholesky factorisation of a small SPD G (k x k), G = L L^T.

  Written as scalar operations so that, under vmap, every operation is elementwise
  over the batch (no per-problem LAPACK call). Pivots are floored at a tiny positive
  number, so a (numerically) singular G gives a finite answer. Returns the strictly
  lower part of L (nested lists) and the reciprocal diagonal.
  """
  k = G.shape[-1]
  tiny = jnp.finfo(G.dtype).tiny * 1e6
  g = [[G[..., i, j] for j in range(k)] for i in range(k)]
  L = [[None] * k for _ in range(k)]
  inv = [None] * k
  for j in range(k):
    s = g[j][j]
    for p in range(j):
      s = s - L[j][p] * L[j][p]
    inv[j] = jax.lax.rsqrt(jnp.maximum(s, tiny))
    for i in range(j + 1, k):
      t = g[i][j]
      for p in range(j):
        t = t - L[i][p] * L[j][p]
      L[i][j] = t * inv[j]
  return L, inv


def _chol_apply(factor, r: jax.Array) -> jax.Array:
  """Solve L L^T y = r with a factor from `_chol_factor`."""
  L, inv = factor
  k = len(inv)
  z = [None] * k
  for i in range(k):
    t = r[..., i]
    for p in range(i):
      t = t - L[i][p] * z[p]
    z[i] = t * inv[i]
  y = [None] * k
  for i in reversed(range(k)):
    t = z[i]
    for p in range(i + 1, k):
      t = t - L[p][i] * y[p]
    y[i] = t * inv[i]
  return jnp.stack(y, axis=-1)


def _chol_solve(G: jax.Array, r: jax.Array, refine: int = 0) -> jax.Array:
  """Solve the small SPD system G y = r (unrolled Cholesky), with `refine` steps of
  iterative refinement reusing the factor."""
  factor = _chol_factor(G)
  y = _chol_apply(factor, r)
  for _ in range(refine):
    y = y + _chol_apply(factor, r - G @ y)
  return y


class _Problem(NamedTuple):
  """A sanitised problem: weighted A, b and the absolute Tikhonov term."""

  A: jax.Array  # (m, n) W A
  b: jax.Array  # (m,) W b
  eps: jax.Array  # () absolute eps = eps_rel * max(||W A||_F^2, tiny)
  sigma: jax.Array  # () ||W A||_F^2 + eps, the scale of H


def _problem(A, b, weights, eps_rel) -> _Problem:
  if weights is not None:
    A = weights[:, None] * A
    b = weights * b
  fro2 = jnp.sum(A * A)
  floor = jnp.asarray(1e-30 if A.dtype == jnp.float64 else 1e-20, A.dtype)
  eps = eps_rel * jnp.maximum(fro2, floor)
  return _Problem(A, b, eps, fro2 + eps)


def _gradient(p: _Problem, x):
  """F(x) = A^T (A x - b) + eps x."""
  return p.A.T @ (p.A @ x - p.b) + p.eps * x


def _solve_fixed(p: _Problem, fixed, xb):
  """Minimise the objective with x_i = xb_i for fixed i, the rest free (unbounded).

  Returns x (n,). Uses the m x m form when m < n, else the masked n x n normal
  equations.
  """
  m, n = p.A.shape
  free = ~fixed
  xb0 = jnp.where(fixed, xb, 0.0)
  if m < n:
    Af = jnp.where(free[None, :], p.A, 0.0)
    r = p.A @ xb0 - p.b
    G = Af @ Af.T + p.eps * jnp.eye(m, dtype=p.A.dtype)
    # One refinement step: when fewer variables are free than there are rows, G has
    # eigenvalues ~eps and y is large along null(A_F^T); refinement makes the
    # gradient on the free variables backward accurate.
    y = _chol_solve(G, r, refine=1)
    return jnp.where(fixed, xb, -(p.A.T @ y))
  H = p.A.T @ p.A + p.eps * jnp.eye(n, dtype=p.A.dtype)
  c = -(p.A.T @ p.b)
  ff = free[:, None] & free[None, :]
  M = jnp.where(ff, H, 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0).astype(H.dtype))
  rhs = jnp.where(free, -c - H @ xb0, xb)
  return _chol_solve(M, rhs)


class _State(NamedTuple):
  x: jax.Array  # (n,) current iterate (optimal for the working set)
  F: jax.Array  # (n,) gradient at x
  wl: jax.Array  # (n,) bool, working set at lower
  wu: jax.Array  # (n,) bool, working set at upper
  tl: jax.Array  # (n,) bool one-hot: target being moved to its lower bound
  tu: jax.Array  # (n,) bool one-hot: target being moved to its upper bound
  used: jax.Array  # () int32, iterations that changed the state


def _onehot(mask_scores, valid):
  """One-hot (n,) bool of the argmax of scores among valid entries."""
  idx = jnp.argmax(jnp.where(valid, mask_scores, -jnp.inf))
  return (jnp.arange(valid.shape[0]) == idx) & valid


def _step(p: _Problem, lo, hi, eq, ptol, dtol, s: _State) -> _State:
  """One dual active-set iteration (see the module docstring)."""
  inw = s.wl | s.wu
  free = ~inw
  lam = jnp.where(s.wl, s.F, jnp.where(s.wu, -s.F, 0.0))
  droppable = inw & ~eq
  neg = droppable & (lam < -dtol)
  vlo = free & (s.x < lo - ptol)
  vhi = free & (s.x > hi + ptol)
  viol = jnp.where(vlo, lo - s.x, jnp.where(vhi, s.x - hi, 0.0))

  has_tgt = jnp.any(s.tl | s.tu)
  has_neg = jnp.any(neg)
  has_viol = jnp.any(vlo | vhi)
  mode_tgt = has_tgt | (~has_neg & has_viol)
  mode_drop = ~has_tgt & has_neg
  active = mode_tgt | mode_drop

  pick = _onehot(viol, vlo | vhi)
  tl = jnp.where(has_tgt, s.tl, pick & vlo)
  tu = jnp.where(has_tgt, s.tu, pick & vhi)
  drop = neg & mode_drop  # drop every negative multiplier at once (W shrinks: finite)
  tl = tl & mode_tgt
  tu = tu & mode_tgt

  fl = (s.wl & ~drop) | tl
  fu = (s.wu & ~drop) | tu
  x_new = _solve_fixed(p, fl | fu, jnp.where(fl, lo, hi))
  F_new = _gradient(p, x_new)

  # Ratio test on the multipliers of the working set along the Newton path.
  lam_new = jnp.where(s.wl, F_new, jnp.where(s.wu, -F_new, 0.0))
  lam_cur = jnp.maximum(lam, 0.0)
  blocks = droppable & (lam_new < 0.0) & mode_tgt
  den = jnp.where(blocks, lam_cur - lam_new, 1.0)
  ratio = jnp.where(blocks, lam_cur / den, jnp.inf)
  t = jnp.minimum(jnp.min(ratio), 1.0)
  partial = t < 1.0
  t = jnp.where(active, t, 0.0)
  blocker = _onehot(-ratio, blocks) & partial

  x = s.x + t * (x_new - s.x)
  F = s.F + t * (F_new - s.F)
  x = jnp.where(active & ~partial, x_new, x)
  F = jnp.where(active & ~partial, F_new, F)
  full = active & ~partial
  wl = jnp.where(full, fl, s.wl & ~blocker)
  wu = jnp.where(full, fu, s.wu & ~blocker)
  tl = jnp.where(full, False, tl)
  tu = jnp.where(full, False, tu)
  return _State(x, F, wl, wu, tl, tu, s.used + active.astype(jnp.int32))


def _pdas_step(p: _Problem, lo, hi, eq, s: _State) -> _State:
  """One primal-dual active-set (semismooth Newton) step on the natural residual:
  the new working set is {x - F/sigma < lo} at lower and {x - F/sigma > hi} at upper."""
  y = s.x - s.F / p.sigma
  wl = eq | (y < lo)
  wu = ~wl & (y > hi)
  changed = jnp.any(wl != s.wl) | jnp.any(wu != s.wu)
  x = _solve_fixed(p, wl | wu, jnp.where(wl, lo, hi))
  F = _gradient(p, x)
  x = jnp.where(changed, x, s.x)
  F = jnp.where(changed, F, s.F)
  return s._replace(x=x, F=F, wl=wl, wu=wu, used=s.used + changed.astype(jnp.int32))


def _sanitize(A, b, lo, hi, weights, x0):
  finite = jnp.all(jnp.isfinite(A)) & jnp.all(jnp.isfinite(b))
  if weights is not None:
    finite = finite & jnp.all(jnp.isfinite(weights))
  finite = finite & ~jnp.any(jnp.isnan(lo)) & ~jnp.any(jnp.isnan(hi))
  lo = jnp.where(jnp.isnan(lo), -jnp.inf, lo)
  hi = jnp.where(jnp.isnan(hi), jnp.inf, hi)
  hi = jnp.maximum(hi, lo)  # an inverted box is taken as the single point lo
  A = jnp.where(finite, A, 0.0)
  b = jnp.where(finite, b, 0.0)
  if weights is not None:
    weights = jnp.where(finite, weights, 1.0)
  x0 = jnp.zeros_like(lo) if x0 is None else jnp.where(jnp.isfinite(x0), x0, 0.0)
  return A, b, lo, hi, weights, x0, ~finite


def _finite_or_zero(x):
  return jnp.where(jnp.isfinite(x), x, 0.0)


def _box_scale(lo, hi, x):
  return jnp.maximum(jnp.max(jnp.abs(_finite_or_zero(jnp.stack([lo, hi, x])))),
                     jnp.asarray(1e-30, x.dtype))


def _core(A, b, lo, hi, weights, eps_rel, x0, active0, iters):
  """The iterative solve: returns x (in the box) and the final active masks."""
  A, b, lo, hi, weights, x0, bad = _sanitize(A, b, lo, hi, weights, x0)
  p = _problem(A, b, weights, eps_rel)
  dt = A.dtype
  meps = jnp.finfo(dt).eps
  eq = lo == hi
  if active0 is None:  # cold start: only the equality constraints are fixed
    wl0 = eq
    wu0 = jnp.zeros_like(eq)
  else:
    al, au = active0
    wl0 = eq | (al & jnp.isfinite(lo))
    wu0 = ~wl0 & au & jnp.isfinite(hi)
  x = _solve_fixed(p, wl0 | wu0, jnp.where(wl0, lo, hi))
  F = _gradient(p, x)
  scale = _box_scale(lo, hi, x)
  ptol = 16 * meps * scale
  dtol = 16 * meps * p.sigma * scale
  z = jnp.zeros_like(eq)
  s = _State(x, F, wl0, wu0, z, z, jnp.zeros((), jnp.int32))
  for k in range(iters):
    if k < PDAS_ITERS:
      s = _pdas_step(p, lo, hi, eq, s)
    else:
      s = _step(p, lo, hi, eq, ptol, dtol, s)
  x = jnp.clip(s.x, lo, hi)
  fallback = _finite_or_zero(jnp.clip(x0, lo, hi))
  x = jnp.where(bad, fallback, _finite_or_zero(x))
  at_lo = jnp.where(bad, x <= lo, s.wl)
  at_hi = jnp.where(bad, (x >= hi) & ~at_lo, s.wu)
  return x, at_lo, at_hi, s.used, bad


def _closed_form(A, b, lo, hi, weights, eps_rel, at_lo, at_hi):
  """x as a differentiable function of the data for a fixed active set."""
  p = _problem(A, b, weights, eps_rel)
  fixed = at_lo | at_hi
  xb = jnp.where(at_lo, lo, jnp.where(at_hi, hi, 0.0))
  return _solve_fixed(p, fixed, xb)


def _float0_like(x):
  return np.zeros(np.shape(x), dtype=jax.dtypes.float0)


@functools.partial(jax.custom_jvp, nondiff_argnums=(8,))
def _solve(A, b, lo, hi, weights, eps_rel, x0, active0, iters):
  return _core(A, b, lo, hi, weights, eps_rel, x0, active0, iters)


@_solve.defjvp
def _solve_jvp(iters, primals, tangents):
  A, b, lo, hi, weights, eps_rel, x0, active0 = primals
  dA, db, dlo, dhi, dw, deps, _, _ = tangents
  out = _core(A, b, lo, hi, weights, eps_rel, x0, active0, iters)
  x, at_lo, at_hi, used, bad = out
  f = lambda A_, b_, lo_, hi_, w_, e_: _closed_form(A_, b_, lo_, hi_, w_, e_, at_lo, at_hi)
  if weights is None:
    g = lambda A_, b_, lo_, hi_, e_: f(A_, b_, lo_, hi_, None, e_)
    _, dx = jax.jvp(g, (A, b, lo, hi, eps_rel), (dA, db, dlo, dhi, deps))
  else:
    _, dx = jax.jvp(f, (A, b, lo, hi, weights, eps_rel), (dA, db, dlo, dhi, dw, deps))
  dx = jnp.where(bad, 0.0, dx)
  return out, (dx, _float0_like(at_lo), _float0_like(at_hi), _float0_like(used), _float0_like(bad))


def solve_box_lsq(A, b, lo, hi, weights=None, eps=DEFAULT_EPS, iters: int = DEFAULT_ITERS,
                  x0=None, active0=None):
  r"""Solve min 1/2||W(Ax - b)||^2 + 1/2 eps||x||^2 subject to lo <= x <= hi.

  A fixed number of dual active-set Newton iterations on the MCP (module docstring).
  One problem per call; batch with `jax.vmap`.

  Args:
    A: (m, n) task matrix.
    b: (m,) desired task value.
    lo, hi: (n,) bounds; +-inf allowed (no bound); an inverted box is taken as lo.
    weights: optional (m,) diagonal task weights W (default identity).
    eps: Tikhonov weight relative to ||W A||_F^2 (default 1e-6), so that the solution is
      unique when A is rank deficient.
    iters: static number of iterations (default 28). Each iteration adds or drops one
      bound; problems with k active bounds need at least k.
    x0: optional (n,) point for the non-finite fallback (the box point nearest to it).
    active0: optional warm start, a pair of (n,) bool masks (at_lower, at_upper), e.g.
      the previous control step's `info.at_lower, info.at_upper`.

  Returns:
    (x, info): x (n,) inside [lo, hi] and finite; info a `SolveInfo`.

  Example:
    >>> import jax.numpy as jnp, qpjax
    >>> A = jnp.eye(2); b = jnp.array([2.0, -0.5])
    >>> x, info = qpjax.solve_box_lsq(A, b, -jnp.ones(2), jnp.ones(2))
    >>> [round(float(v), 4) for v in x], bool(info.at_upper[0])
    ([1.0, -0.5], True)
  """
  A = jnp.asarray(A)
  b = jnp.asarray(b)
  if A.ndim != 2:
    raise QpjaxError(f"solve_box_lsq: A must be (m, n), got shape {A.shape}")
  m, n = A.shape
  dt = jnp.result_type(A.dtype, b.dtype, jnp.float32)
  A = A.astype(dt)
  b = b.astype(dt)
  lo = jnp.broadcast_to(jnp.asarray(lo, dt), (n,))
  hi = jnp.broadcast_to(jnp.asarray(hi, dt), (n,))
  if b.shape != (m,):
    raise QpjaxError(f"solve_box_lsq: b must be ({m},) for A {A.shape}, got {b.shape}")
  if weights is not None:
    weights = jnp.asarray(weights, dt)
    if weights.shape != (m,):
      raise QpjaxError(f"solve_box_lsq: weights must be ({m},), got {weights.shape}")
  if not isinstance(eps, jax.core.Tracer) and (not np.isfinite(eps) or eps < 0):
    raise QpjaxError(f"solve_box_lsq: eps must be finite and >= 0, got {eps}")
  if not isinstance(iters, (int, np.integer)) or iters < 0:
    raise QpjaxError(f"solve_box_lsq: iters must be a non-negative int, got {iters!r}")
  eps = jnp.asarray(eps, dt)
  if x0 is not None:
    x0 = jnp.broadcast_to(jnp.asarray(x0, dt), (n,))
  if active0 is not None:
    active0 = (jnp.asarray(active0[0], bool), jnp.asarray(active0[1], bool))
  x, at_lo, at_hi, used, bad = _solve(A, b, lo, hi, weights, eps, x0, active0, int(iters))
  info = _info(jax.lax.stop_gradient(x), A, b, lo, hi, weights, eps, at_lo, at_hi, used, bad)
  return x, info


def _info(x, A, b, lo, hi, weights, eps_rel, at_lo, at_hi, used, bad) -> SolveInfo:
  A_, b_, lo_, hi_, w_, _, _ = _sanitize(A, b, lo, hi, weights, None)
  p = _problem(A_, b_, w_, eps_rel)
  res_vec = p.A @ x - p.b
  F = p.A.T @ res_vec + p.eps * x
  nat = x - jnp.clip(x - F / p.sigma, lo_, hi_)
  residual = jnp.max(jnp.abs(nat))
  objective = 0.5 * jnp.sum(res_vec * res_vec) + 0.5 * p.eps * jnp.sum(x * x)
  rtol = 1e-9 if x.dtype == jnp.float64 else 1e-5
  exact = jnp.linalg.norm(res_vec) <= rtol * jnp.maximum(jnp.linalg.norm(p.b), jnp.finfo(x.dtype).tiny)
  return SolveInfo(residual=jnp.where(bad, jnp.inf, residual),
                   objective=jnp.where(bad, jnp.inf, objective),
                   at_lower=at_lo, at_upper=at_hi, exact=exact & ~bad,
                   iterations=used, nonfinite=bad)


def natural_residual(A, b, lo, hi, x, weights=None, eps=DEFAULT_EPS):
  """The scaled natural residual of `SolveInfo.residual` for any point x."""
  A = jnp.asarray(A)
  p = _problem(A, jnp.asarray(b), weights, eps)
  F = _gradient(p, x)
  return jnp.max(jnp.abs(x - jnp.clip(x - F / p.sigma, lo, hi)))
