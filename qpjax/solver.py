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
TOL_FACTOR = 16
_BARRIERS = True
_NO_BARRIER: set = set()  # barrier tags to disable (for experiments)
_CHUNK = 256  # problems per chunk of a vmapped batch on the CPU
_UNROLL = 1  # lax.scan unroll of the dual active-set iterations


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
    exact: () bool, the task is realised up to the Tikhonov term:
      ||W(Ax - b)|| <= 1e-4 ||W b|| (float32: 1e-3).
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


def _chol_factor_l(g):
  """Unrolled Cholesky factorisation G = L L^T of a small SPD G given as a nested list
  of scalars (g[i][j] for j <= i is read).

  Scalar operations only, so that under vmap every operation is elementwise over the
  batch (no per-problem LAPACK call). Pivots are floored at a tiny positive number,
  so a (numerically) singular G gives a finite answer. Returns the strictly lower
  part of L (nested lists) and the reciprocal diagonal.
  """
  k = len(g)
  tiny = jnp.finfo(jnp.result_type(g[0][0])).tiny * 1e6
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


def _chol_apply_l(factor, r):
  """Solve L L^T y = r (r a list of scalars) with a factor from `_chol_factor_l`."""
  L, inv = factor
  k = len(inv)
  z = [None] * k
  for i in range(k):
    t = r[i]
    for p in range(i):
      t = t - L[i][p] * z[p]
    z[i] = t * inv[i]
  y = [None] * k
  for i in reversed(range(k)):
    t = z[i]
    for p in range(i + 1, k):
      t = t - L[p][i] * y[p]
    y[i] = t * inv[i]
  return y


def _chol_factor(G: jax.Array):
  """`_chol_factor_l` of a (..., k, k) array."""
  k = G.shape[-1]
  return _chol_factor_l([[G[..., i, j] for j in range(k)] for i in range(k)])


def _chol_apply(factor, r: jax.Array) -> jax.Array:
  """Solve L L^T y = r with a factor from `_chol_factor`."""
  return jnp.stack(_chol_apply_l(factor, [r[..., i] for i in range(r.shape[-1])]), axis=-1)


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
  if _use_dual(m, n, p.A.dtype):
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


# ---------------------------------------------------------------------------
# The iterative core, scalarised.
#
# Under vmap, a per-problem formulation on (n,) vectors becomes gathers, tiny-axis
# reductions and argmaxes over [B, n] arrays, which XLA's CPU backend executes
# poorly (measured: ~7e4 problems/s at B = 16k, K = 24). The core is therefore
# written on scalars: a vector is a Python list of () arrays, a matrix a nested list,
# an argmax a chain of comparisons. vmap turns every one of those operations into a
# single contiguous elementwise operation over the batch, which XLA fuses into a few
# loops per iteration; the only layout work is unpacking the inputs once and
# stacking the outputs once. The iterations run in a `lax.scan` (fixed count).


def _barrier(tag, tree):
  """Materialise intermediate values: without it XLA's CPU fusion recomputes a long
  chain of scalar operations once per consumer (measured: 3x slower)."""
  return jax.lax.optimization_barrier(tree) if _BARRIERS and tag not in _NO_BARRIER else tree


def _lor(xs):
  return _barrier("lor", functools.reduce(jnp.logical_or, xs))


def _first_max(scores, valid):
  """One-hot (list of bool) of the first maximiser of scores among valid entries
  (all False when none is valid): `argmax(where(valid, scores, -inf))` masked."""
  best = jnp.full_like(scores[0], -jnp.inf)
  idx = jnp.full(jnp.shape(scores[0]), -1, jnp.int32)
  for i, (s, v) in enumerate(zip(scores, valid)):
    take = v & (s > best)
    best = jnp.where(take, s, best)
    idx = jnp.where(take, i, idx)
  idx = _barrier("idx", idx)
  return [idx == i for i in range(len(scores))]


class _LProblem(NamedTuple):
  """A sanitised problem, scalarised (lists of () arrays)."""

  A: list  # m lists of n: W A
  b: list  # m: W b
  eps: jax.Array  # absolute eps = eps_rel * max(||W A||_F^2, tiny)
  sigma: jax.Array  # ||W A||_F^2 + eps
  H: list | None  # n x n lower triangle of A^T A + eps I (only when m >= n)
  c: list | None  # n: -A^T b (only when m >= n)


def _use_dual(m: int, n: int, dtype) -> bool:
  """The m x m form when m < n in float64. float32 always uses the masked n x n normal
  equations: when fewer variables are free than there are rows, G = A_F A_F^T + eps I
  has eigenvalues ~eps (cond ~1e6), beyond float32, while the n x n Cholesky stays
  backward stable (measured: the m x m form left ~50 % of Gaussian problems above 1e-4)."""
  return m < n and jnp.dtype(dtype) == jnp.float64


def _lproblem(A, b, w, eps_rel) -> _LProblem:
  m, n = A.shape
  Al = [[w[i] * A[i, k] for k in range(n)] for i in range(m)]
  bl = [w[i] * b[i] for i in range(m)]
  fro2 = functools.reduce(jnp.add, [a * a for row in Al for a in row])
  floor = jnp.asarray(1e-30 if A.dtype == jnp.float64 else 1e-20, A.dtype)
  eps = eps_rel * jnp.maximum(fro2, floor)
  H = c = None
  if not _use_dual(m, n, A.dtype):
    H = [[functools.reduce(jnp.add, [Al[r][i] * Al[r][j] for r in range(m)]) + (eps if i == j else 0.0)
          for j in range(i + 1)] for i in range(n)]
    c = [-functools.reduce(jnp.add, [Al[r][k] * bl[r] for r in range(m)]) for k in range(n)]
  return _LProblem(Al, bl, eps, fro2 + eps, H, c)


def _dot(u, v):
  return functools.reduce(jnp.add, [a * b for a, b in zip(u, v)])


def _lgradient(p: _LProblem, x):
  """F(x) = A^T (A x - b) + eps x, scalarised."""
  m, n = len(p.A), len(x)
  r = _barrier("gr", [_dot(p.A[i], x) - p.b[i] for i in range(m)])
  return [_dot([p.A[i][k] for i in range(m)], r) + p.eps * x[k] for k in range(n)]


def _lsolve_fixed(p: _LProblem, fixed, xb):
  """`_solve_fixed`, scalarised: minimise with x_i = xb_i for fixed i, rest free."""
  m, n = len(p.A), len(fixed)
  xb0 = [jnp.where(fixed[k], xb[k], 0.0) for k in range(n)]
  if p.H is None:
    Af = [[jnp.where(fixed[k], 0.0, p.A[i][k]) for k in range(n)] for i in range(m)]
    r = _barrier("r", [_dot(p.A[i], xb0) - p.b[i] for i in range(m)])
    g = _barrier("g", [[_dot(Af[i], Af[j]) + (p.eps if i == j else 0.0) for j in range(i + 1)]
                  for i in range(m)])
    factor = _barrier("fac", _chol_factor_l(g))
    # No barrier on this first y: measured, a barrier here AND on the refined y below
    # made 70 of 300 rank-deficient m = 2 problems miss 1e-9 (XLA CPU rounding of the
    # split fusions); the refined y alone is fine (0 of 10,000).
    y = _chol_apply_l(factor, r)
    # One refinement step (see `_solve_fixed`).
    Gy = [_dot([g[max(i, j)][min(i, j)] for j in range(m)], y) for i in range(m)]
    d = _chol_apply_l(factor, [r[i] - Gy[i] for i in range(m)])
    y = _barrier("y2", [y[i] + d[i] for i in range(m)])
    return [jnp.where(fixed[k], xb[k], -_dot([p.A[i][k] for i in range(m)], y)) for k in range(n)]
  H = p.H
  h = lambda i, j: H[max(i, j)][min(i, j)]
  one = jnp.ones_like(p.eps)
  M = [[jnp.where(fixed[i], one, h(i, i)) if i == j else
        jnp.where(fixed[i] | fixed[j], 0.0, h(i, j)) for j in range(i + 1)] for i in range(n)]
  rhs = [jnp.where(fixed[i], xb[i], -p.c[i] - _dot([h(i, j) for j in range(n)], xb0))
         for i in range(n)]
  return _chol_apply_l(_chol_factor_l(M), rhs)


class _State(NamedTuple):
  x: list  # (n) current iterate (optimal for the working set)
  F: list  # (n) gradient at x
  wl: list  # (n) bool, working set at lower
  wu: list  # (n) bool, working set at upper
  tl: list  # (n) bool one-hot: target being moved to its lower bound
  tu: list  # (n) bool one-hot: target being moved to its upper bound
  used: jax.Array  # () int32, iterations that changed the state


def _step(p: _LProblem, lo, hi, eq, ptol, dtol, s: _State) -> _State:
  """One dual active-set iteration (see the module docstring)."""
  n = len(s.x)
  R = range(n)
  w = jnp.where
  inw = [s.wl[i] | s.wu[i] for i in R]
  lam = [w(s.wl[i], s.F[i], w(s.wu[i], -s.F[i], 0.0)) for i in R]
  droppable = [inw[i] & ~eq[i] for i in R]
  neg = [droppable[i] & (lam[i] < -dtol) for i in R]
  vlo = [~inw[i] & (s.x[i] < lo[i] - ptol) for i in R]
  vhi = [~inw[i] & (s.x[i] > hi[i] + ptol) for i in R]
  vv = [vlo[i] | vhi[i] for i in R]
  viol = [w(vlo[i], lo[i] - s.x[i], w(vhi[i], s.x[i] - hi[i], 0.0)) for i in R]

  has_tgt = _lor([s.tl[i] | s.tu[i] for i in R])
  has_neg = _lor(neg)
  has_viol = _lor(vv)
  mode_tgt = has_tgt | (~has_neg & has_viol)
  mode_drop = ~has_tgt & has_neg
  active = mode_tgt | mode_drop

  pick = _first_max(viol, vv)
  lam, droppable, pick, vlo, vhi, neg, mode_tgt, mode_drop, has_tgt, active = _barrier("lam", 
      (lam, droppable, pick, vlo, vhi, neg, mode_tgt, mode_drop, has_tgt, active))
  tl = [w(has_tgt, s.tl[i], pick[i] & vlo[i]) & mode_tgt for i in R]
  tu = [w(has_tgt, s.tu[i], pick[i] & vhi[i]) & mode_tgt for i in R]
  keep = [~(neg[i] & mode_drop) for i in R]  # drop every negative multiplier at once
  fl = [(s.wl[i] & keep[i]) | tl[i] for i in R]
  fu = [(s.wu[i] & keep[i]) | tu[i] for i in R]
  tl, tu, fl, fu = _barrier("tl", (tl, tu, fl, fu))
  x_new = _lsolve_fixed(p, [fl[i] | fu[i] for i in R], [w(fl[i], lo[i], hi[i]) for i in R])
  x_new = _barrier("xn", x_new)
  F_new = _barrier("Fn", _lgradient(p, x_new))

  # Ratio test on the multipliers of the working set along the Newton path.
  blocks, ratio = [], []
  for i in R:
    lam_new = w(s.wl[i], F_new[i], w(s.wu[i], -F_new[i], 0.0))
    lam_cur = jnp.maximum(lam[i], 0.0)
    bl = droppable[i] & (lam_new < 0.0) & mode_tgt
    blocks.append(bl)
    ratio.append(w(bl, lam_cur / w(bl, lam_cur - lam_new, 1.0), jnp.inf))
  t = jnp.minimum(functools.reduce(jnp.minimum, ratio), 1.0)
  partial = t < 1.0
  t = w(active, t, 0.0)
  full = active & ~partial
  blocker = _first_max([-r for r in ratio], blocks)
  t, partial, full, blocker = _barrier("t", (t, partial, full, blocker))
  x = [w(full, x_new[i], s.x[i] + t * (x_new[i] - s.x[i])) for i in R]
  F = [w(full, F_new[i], s.F[i] + t * (F_new[i] - s.F[i])) for i in R]
  nb = [~(blocker[i] & partial) for i in R]
  wl = [w(full, fl[i], s.wl[i] & nb[i]) for i in R]
  wu = [w(full, fu[i], s.wu[i] & nb[i]) for i in R]
  tl = [tl[i] & ~full for i in R]
  tu = [tu[i] & ~full for i in R]
  return _State(x, F, wl, wu, tl, tu, s.used + active.astype(jnp.int32))


def _pdas_step(p: _LProblem, lo, hi, eq, s: _State) -> _State:
  """One primal-dual active-set (semismooth Newton) step on the natural residual:
  the new working set is {x - F/sigma < lo} at lower and {x - F/sigma > hi} at upper."""
  n = len(s.x)
  R = range(n)
  y = [s.x[i] - s.F[i] / p.sigma for i in R]
  wl = [eq[i] | (y[i] < lo[i]) for i in R]
  wu = [~wl[i] & (y[i] > hi[i]) for i in R]
  changed = _lor([(wl[i] != s.wl[i]) | (wu[i] != s.wu[i]) for i in R])
  wl, wu, changed = _barrier("pd", (wl, wu, changed))
  xn = _lsolve_fixed(p, [wl[i] | wu[i] for i in R], [jnp.where(wl[i], lo[i], hi[i]) for i in R])
  Fn = _lgradient(p, xn)
  x = [jnp.where(changed, xn[i], s.x[i]) for i in R]
  F = [jnp.where(changed, Fn[i], s.F[i]) for i in R]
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


def _core(A, b, lo, hi, weights, eps_rel, x0, active0, iters):
  """The iterative solve: returns x (in the box), the final active masks, the
  iteration count and the non-finite flag. Optional arguments are made explicit
  (identity weights, x0 = 0, an empty warm start: the same arithmetic) and the work
  is done by `_core_vmappable`, whose vmap rule runs the batch in cache-sized chunks."""
  m, n = A.shape
  dt = A.dtype
  weights = jnp.ones((m,), dt) if weights is None else weights
  x0 = jnp.zeros((n,), dt) if x0 is None else x0
  if active0 is None:
    active0 = (jnp.zeros((n,), bool), jnp.zeros((n,), bool))
  return _core_vmappable(int(iters))(A, b, lo, hi, weights, eps_rel, x0, active0[0], active0[1])


@functools.lru_cache(maxsize=None)
def _core_vmappable(iters: int):
  """`_core_impl` with a vmap rule: on the CPU a large batch is split into chunks of
  `_CHUNK` problems run one after the other (`lax.map`), so that an iteration's
  intermediates (a few hundred (chunk,) arrays) stay in cache; elsewhere it is the
  plain vmap. Measured on the CPU, f64, K = 28: 1.7e5 problems/s at B = 256 against
  8.7e4 at B = 16384 unchunked."""
  impl = functools.partial(_core_impl, iters=iters)
  f = jax.custom_batching.custom_vmap(impl)

  @f.def_vmap
  def _rule(axis_size, in_batched, *args):
    args = [a if bt else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
            for a, bt in zip(args, in_batched)]
    flat = lambda *a: jax.vmap(impl)(*a)
    nc = -(-axis_size // _CHUNK)
    if nc <= 1:
      out = flat(*args)
    else:
      def chunked(*a):
        pad = nc * _CHUNK - axis_size
        a = [jnp.pad(v, [(0, pad)] + [(0, 0)] * (v.ndim - 1)).reshape((nc, _CHUNK) + v.shape[1:])
             for v in a]
        o = jax.lax.map(lambda c: flat(*c), a)
        return jax.tree.map(lambda v: v.reshape((nc * _CHUNK,) + v.shape[2:])[:axis_size], o)
      out = jax.lax.platform_dependent(*args, cpu=chunked, default=flat)
    return out, jax.tree.map(lambda _: True, out)

  return f


def _core_impl(A, b, lo, hi, weights, eps_rel, x0, al, au, iters):
  """`_core` for one problem with every argument given (scalarised, see above)."""
  A, b, lo, hi, w, x0, bad = _sanitize(A, b, lo, hi, weights, x0)
  m, n = A.shape
  dt = A.dtype
  p = _lproblem(A, b, w, eps_rel)
  meps = jnp.finfo(dt).eps
  eq = lo == hi
  wl0 = eq | (al & jnp.isfinite(lo))  # cold start (al = au = False): only lo == hi
  wu0 = ~wl0 & au & jnp.isfinite(hi)
  R = range(n)
  lol, hil, eql = list(lo), list(hi), list(eq)
  wl0, wu0 = list(wl0), list(wu0)
  x = _lsolve_fixed(p, [wl0[i] | wu0[i] for i in R], [jnp.where(wl0[i], lol[i], hil[i]) for i in R])
  F = _lgradient(p, x)
  scale = jnp.maximum(functools.reduce(jnp.maximum, [
      jnp.abs(_finite_or_zero(v)) for v in lol + hil + x]), jnp.asarray(1e-30, dt))
  # Tolerances at the rounding level of x and of F = A^T(Ax - b) + eps x: the error of F
  # grows with ||A|| (||A|| ||x|| + ||b||), not only with sigma ||x||.
  bnorm = jnp.sqrt(functools.reduce(jnp.add, [v * v for v in p.b]))
  ptol = TOL_FACTOR * meps * scale
  dtol = TOL_FACTOR * meps * jnp.sqrt(p.sigma) * (jnp.sqrt(p.sigma) * scale + bnorm)
  z = [jnp.zeros((), bool)] * n
  s = _State(x, F, wl0, wu0, z, z, jnp.zeros((), jnp.int32))
  for _ in range(min(iters, PDAS_ITERS)):
    s = _pdas_step(p, lol, hil, eql, s)
  if iters > PDAS_ITERS:
    s, _ = jax.lax.scan(lambda c, _: (_step(p, lol, hil, eql, ptol, dtol, c), None), s,
                        length=iters - PDAS_ITERS, unroll=_UNROLL)
  x = jnp.clip(jnp.stack(s.x), lo, hi)
  fallback = _finite_or_zero(jnp.clip(x0, lo, hi))
  x = jnp.where(bad, fallback, _finite_or_zero(x))
  at_lo = jnp.where(bad, x <= lo, jnp.stack(s.wl))
  at_hi = jnp.where(bad, (x >= hi) & ~at_lo, jnp.stack(s.wu))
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
  rtol = 1e-4 if x.dtype == jnp.float64 else 1e-3  # realised up to the Tikhonov term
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
