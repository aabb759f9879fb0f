r"""Box-constrained least squares as a mixed complementarity problem (SPEC sections 3-4).

Solves the problem as posed,

.. math::
   x^\star = \arg\min_{lo \le x \le hi} f(x), \qquad
   f(x) = \tfrac12 \|W (A x - b)\|^2 + \tfrac12 \delta \|x\|^2,

with no damping (:math:`\delta = 0`) unless one is asked for (``damping``, relative to
:math:`\|WA\|_F^2`). Its optimality conditions are the MCP: lo <= x <= hi with
F(x) = H x + c, H = A^T W^2 A + delta I, c = -A^T W^2 b, x_i = lo_i => F_i >= 0,
x_i = hi_i => F_i <= 0, lo_i < x_i < hi_i => F_i = 0.

**Units.** The solver works in column-scaled variables :math:`z = D x`,
:math:`D = \mathrm{diag}(\|W a_j\|)` (Jacobi scaling): :math:`\hat A = W A D^{-1}` has unit
columns and the box becomes [D lo, D hi]. Every tolerance and every regularisation below
lives in these units, so the answer does not depend on the units of the variables
(rescaling column j of A by s and its box by 1/s gives the same problem and the same
answer).

**Regularisation is a numerical device.** Each face solve minimises the proximal model

.. math::
   f(z) + \tfrac12 \varepsilon \|z - \bar z\|^2
   = f(x) + \tfrac12 \varepsilon \textstyle\sum_j \|W a_j\|^2 (x_j - \bar x_j)^2,

strictly convex for any A (rank deficient, zero columns), and the answer is refined by a
proximal-point step from the iterate (Rockafellar 1976): the final point minimises f on
the final face up to :math:`(\varepsilon/(s^2 + \varepsilon))^2` per singular value s of
:math:`\hat A_F`, so eps does not move the objective (measured at the default eps = 1e-12 on
253,952 fresh problems of the test families: within 1e-9 of the exact optimum's objective,
relative (worst 5.6e-10), but for two ill-conditioned problems at 2e-8 and 6e-7;
docs/bench_solver.md).
eps = 0 means the smallest value the solver honours (`EPS_FLOOR`; smaller values are raised
to it): a Cholesky pivot of :math:`\hat H_{FF} + \varepsilon I` must stay above rounding. A
larger eps makes the refinement creep along ill-conditioned directions (rate s^2 / eps: at
1e-10, 42 of 32,768 benchmark problems ran to the iteration cap). eps > `EPS_MAX` raises (use
``damping`` to damp on purpose).

**Which minimiser.** When A is rank deficient the minimiser is not unique. The proximal
centre of the iteration is :math:`\bar z = z_c`, the Euclidean least-norm least-squares
point (a Tikhonov solution with the tiny weight eps relative to the mean squared column
norm, box ignored); the answer is the minimiser nearest to it in the scaled metric, so it
is the pseudo-inverse solution :math:`A^+ b` when no bound is active (free motion of a
redundant robot), as with the classical damped least squares. The output sets the answer's
component along :math:`\mathrm{null}(\hat A_F)` to the final centre's by an orthogonal
projection, and its row-space component to the solution of the face's equations where they are
consistent, by a triangular solve on an orthonormal basis of :math:`\hat A_F`'s rows
(`_face_point`): exact arithmetic would not need either, but there the face solve's rounding is
amplified by 1 / eps along the null space and the proximal refinement stalls along singular
values below sqrt(eps).

**Method.** A dual active-set Newton method on the MCP (Goldfarb & Idnani 1983,
specialised to a box), preceded by `PDAS_ITERS` primal-dual active-set steps (semismooth
Newton on the natural residual; Hintermueller, Ito & Kunisch 2002). It keeps a working set
of variables fixed at a bound whose multipliers :math:`\lambda_i = \pm F_i(z) \ge 0` stay
non-negative (dual feasibility), and at each iteration moves the most violated free
variable to its bound along the exact Newton path, dropping a working-set variable when
its multiplier reaches zero first (in exact arithmetic the dual objective increases
strictly on every step of positive length, so the iteration cannot cycle; in rounding,
zero-length steps can, below). In float64 the ratio test ignores multipliers
that stay within the dual tolerance of zero, as the optimality test does (a Harris-type
ratio test, `_harris`): on degenerate problems (a face of minimisers with f* = 0, every
multiplier 0 at the optimum, below the rounding level of F) blocking on their signs made the
working set cycle to the iteration cap (7 of 40,960 tiny-lever problems; none with the
tolerance). Every iteration costs one Cholesky factorisation of the masked n x n matrix
:math:`\hat H_{FF} + \varepsilon I` (unit diagonal: Jacobi scaling keeps the pivots O(1)),
unrolled in `qpjax._linalg`.

At most `iters` iterations run. A converged problem (no violated bound, no negative
multiplier) is a fixed point of the iteration, and the loop stops as soon as every
problem of the batch (on the CPU: of each chunk of `_CHUNK` problems) is converged, so
the result is that of exactly `iters` iterations at the cost of the ones needed. A problem
not converged at the cap gets the better, by the objective, of its last iterate and the
fallback point clip(x0, lo, hi) (`_output`): an uncertified answer is never worse than that.

**Differentiation** is implicit, through the final active set (SPEC section 4): the
iteration runs under `stop_gradient` and only decides the face; the output is the final
proximal face solve, :math:`x_F = -(H_{FF} + \varepsilon D_F^2)^{-1}(c_F + H_{FB} x_B -
\varepsilon D_F^2 \bar x_F)`, x_B = the bound values, written in differentiable JAX, so
`jax.jvp`, `jax.jacfwd` and `jax.grad` differentiate the closed form itself (one form, the
one that runs); its SPD solves carry the derivative of a linear solve, with the same factor
(`qpjax._linalg.spd_solve`), not that of the factorisation's operations.

References:
  D. Goldfarb, A. Idnani, "A numerically stable dual method for solving strictly
  convex quadratic programs", Mathematical Programming 27, 1983.
  M. Hintermueller, K. Ito, K. Kunisch, "The primal-dual active set strategy as a
  semismooth Newton method", SIAM J. Optim. 13(3), 2002.
  R. T. Rockafellar, "Monotone operators and the proximal point algorithm", SIAM J.
  Control Optim. 14(5), 1976.
  A. van der Sluis, "Condition numbers and equilibration of matrices", Numer. Math. 14, 1969.
  L.-P. Ellekilde et al., "Robust control for high-speed visual servoing
  applications", 2007 (the MCP formulation; solved there with PATH).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qpjax import _linalg as la
from qpjax.errors import QpjaxError
from qpjax.numerics import fits_exactly, match_varying, one_trip, zero_tangent

EPS_FLOOR = {"float64": 1e-12, "float32": 1e-5}
DEFAULT_EPS = EPS_FLOOR["float64"]
EPS_MAX = {"float64": 1e-8, "float32": 1e-4}
CENTRE_WEIGHT = {"float64": 1e-8, "float32": 3e-4}  # ~ sqrt(machine eps)
DEFAULT_ITERS = 150
PDAS_ITERS = 2
TOL_FACTOR = 16
TOL_GAP = {"float64": 1e-11, "float32": 1e-6}
FACE_ROUNDS = 2  # `_face_point`: row-space corrections (measured: 1 round 99.40 %, 2 and 3 rounds 99.67 %)
NULL_RTOL = {"float64": 1e-10, "float32": 1e-5}  # `_face_point`: a row of A_F kept as independent
POLISH_ROUNDS = 16  # `_polish_rounds`: least-squares active-set rounds after the face point (float64)
POLISH_GATHER = 8  # a GPU's batch: the polished problems are gathered 1 / POLISH_GATHER of the batch at a time
_CHUNK = 256  # problems per chunk of a vmapped batch on the CPU


class SolveInfo(NamedTuple):
  """Diagnostics of `solve_box_lsq`.

  Attributes:
    residual: () scaled natural residual ``max_j |x_j - clip(x_j - F_j(x) / ||W a_j||^2,
      lo_j, hi_j)|`` of the MCP (per variable in its own units; 0 at the exact solution).
    objective: () the objective 1/2||W(Ax - b)||^2 + 1/2 damping ||WA||_F^2 ||x||^2.
    at_lower: (n,) bool, variables fixed at their lower bound.
    at_upper: (n,) bool, variables fixed at their upper bound (lo == hi: reported
      at_lower).
    exact: () bool, the task is realised: ||W(Ax - b)|| <= 1e-4 ||W b|| (float32: 1e-3).
    iterations: () int32, iterations run before convergence (<= iters).
    nonfinite: () bool, the input held NaN/inf (A, b, weights; NaN in lo/hi); the
      output is then the fallback: the box point nearest to x0 (or to 0).
    converged: () bool, the iteration stopped on its optimality test (no violated
      bound, no negative multiplier) rather than on the iteration cap. When it did not,
      the answer is the better (by the objective) of the last iterate and the fallback
      point, the box point nearest to x0 (or to 0): an uncertified answer is never worse
      than that point (float32's rare problems beyond its precision; a small `iters`).
  """

  residual: jax.Array
  objective: jax.Array
  at_lower: jax.Array
  at_upper: jax.Array
  exact: jax.Array
  iterations: jax.Array
  nonfinite: jax.Array
  converged: jax.Array


# ---------------------------------------------------------------------------
# The problem in scaled variables. Batch-trailing layout (see `qpjax._linalg`): a vector is
# (n, *bs), a matrix (n, n, *bs), a per-problem scalar bs; bs = () for one problem.


class _Problem(NamedTuple):
  """One problem (or a batch) in column-scaled variables z = D x."""

  A: jax.Array  # (m, n): W A D^{-1} (unit columns)
  b: jax.Array  # (m,): W b
  d: jax.Array  # (n,): D, column norms ||W a_j|| (1 for a zero column)
  H: jax.Array  # (n, n): A^T A + damping D^{-2}
  c: jax.Array  # (n,): -A^T b
  eps: jax.Array  # (): proximal weight
  delta: jax.Array  # (): absolute damping, damping ||W A||_F^2
  damp: jax.Array  # (n,): the damping in scaled variables, delta / D^2
  gamma: jax.Array  # (n,): the centre's Euclidean Tikhonov weights, CENTRE_WEIGHT mean(D^2) / D^2
  lo: jax.Array  # (n,): D lo
  hi: jax.Array  # (n,): D hi
  eq: jax.Array  # (n,): lo == hi


def _problem(A, b, lo, hi, w, eps, damping, barriers=True) -> _Problem:
  """Scale a sanitised problem (batch-trailing arrays) into a `_Problem`."""
  m, n = A.shape[:2]
  dt = A.dtype
  bar = lambda tree: la.barrier(tree, barriers and la.materialise(lo.ndim > 1))
  Aw = A * w[:, None]
  bw = b * w
  nrm2 = la.vsum(Aw * Aw)
  d = jnp.where(nrm2 > 0, jnp.sqrt(nrm2), 1.0)
  inv = 1.0 / d
  Ah, bw, d, inv, nrm2 = bar((Aw * inv[None], bw, d, inv, nrm2))  # computed once, not per use
  fro2 = la.vsum(nrm2)
  mean2 = jnp.maximum(fro2 / n, jnp.finfo(dt).tiny)
  big = jnp.asarray(1.0 / jnp.finfo(dt).eps, dt)
  gamma = jnp.minimum(CENTRE_WEIGHT[jnp.dtype(dt).name] * la.bcast(mean2, inv) * inv * inv, big)
  damp = jnp.minimum(la.bcast(damping * fro2, inv) * inv * inv, big)
  eye = la.rows(n, Ah[0, :, None]) == jnp.arange(n).reshape((1, n) + (1,) * (Ah.ndim - 2))
  H = la.vsum(Ah[:, :, None] * Ah[:, None, :]) + jnp.where(eye, damp[:, None], 0.0)
  c = -la.rmatvec(Ah, bw)
  H, c = bar((H, c))
  return _Problem(Ah, bw, d, H, c, eps, damping * fro2, damp, gamma, d * lo, d * hi, lo == hi)


def _residual_z(p: _Problem, z):
  """r = A z - b (m, *bs)."""
  return la.matvec(p.A, z) - p.b


def _grad(p: _Problem, z, r):
  """g = A^T r + damp z, the gradient of f at z given its residual r = A z - b. Computed
  from the residual, its rounding error is eps ||A|| ||r|| (not eps ||A|| ||b||), which
  keeps the components that a tiny eps amplifies small as the iteration converges."""
  return la.rmatvec(p.A, r) + p.damp * z


def _face_solve(p: _Problem, mu, zbar, fixed, zb, zref, gref, barriers=True):
  r"""The proximal face solve, the one linear-algebra step of the method:

  .. math::
     z = \arg\min_{z_B = zb_B} f(z) + \tfrac12 \textstyle\sum_i \mu_i (z_i - \bar z_i)^2,

  computed as a correction of a reference point zref with gradient gref = g(zref):
  :math:`z = z_{ref} + \Delta`, :math:`(H + \mathrm{diag}\,\mu)_{FF} \Delta_F =
  -g_F - \mu_F (z_{ref} - \bar z)_F - H_{FB} \Delta_B`, :math:`\Delta_B = zb_B - z_{ref,B}`
  (the same point in exact arithmetic; a smaller right-hand side in floating point).
  """
  dz = la.masked_spd_solve(p.H, mu, fixed, -gref - mu * (zref - zbar), zb - zref, barriers)
  return jnp.where(fixed, zb, zref + dz)


# ---------------------------------------------------------------------------
# The iteration.


class _State(NamedTuple):
  z: jax.Array  # (n) current iterate (optimal for the working set and the centre)
  F: jax.Array  # (n) gradient of the proximal model at z
  r: jax.Array  # (m) residual A z - b
  zbar: jax.Array  # (n) proximal centre
  wl: jax.Array  # (n) bool, working set at lower
  wu: jax.Array  # (n) bool, working set at upper
  tl: jax.Array  # (n) bool one-hot: target being moved to its lower bound
  tu: jax.Array  # (n) bool one-hot: target being moved to its upper bound
  it: jax.Array  # () int32, iterations run
  opt: jax.Array  # () bool, z solves the proximal model: no target, no negative multiplier,
  #                 no violated bound
  conv: jax.Array  # () bool, converged: z solves the problem itself (see `_tests`); float32
  #                  also: the last step, a proximal refinement, left f nearly unchanged


class _Tol(NamedTuple):
  ptol: jax.Array  # () primal tolerance (units of z)
  dtol: jax.Array  # (n) dual tolerance (units of F)
  gap: jax.Array  # () relative duality-gap tolerance


def _kkt(p: _Problem, tol: _Tol, z, F, wl, wu):
  """Multipliers and the violated conditions of the working set's point."""
  w = jnp.where
  ptol, dtol = la.bcast(tol.ptol, z), tol.dtol
  inw = wl | wu
  lam = w(wl, F, w(wu, -F, 0.0))
  droppable = inw & ~p.eq
  neg = droppable & (lam < -dtol)
  vlo = ~inw & (z < p.lo - ptol)
  vhi = ~inw & (z > p.hi + ptol)
  return lam, droppable, neg, vlo, vhi


def _tests(p: _Problem, tol: _Tol, z, F, r, zbar, wl, wu, tl, tu):
  r"""(opt, certified, f) of a state (see `_State`).

  conv certifies the answer by weak duality: with g = F - eps (z - zbar) the gradient of
  f itself, every z in the box satisfies

  .. math::
     f(z) - f^\star \le \mathrm{gap}(z) = \textstyle\sum_j g_j z_j - \min(g_j\, lo_j, g_j\, hi_j)

  (the Lagrangian dual at the residual Az - b; a term with |g_j| <= dtol counts as 0, an
  infinite bound makes any other term infinite), and conv requires gap <= `TOL_GAP` f(z),
  or f(z) <= `TOL_GAP`^2 f(0) (as f* >= 0: a task realised to rounding). A test on the
  objective, not on the gradient: along a direction of curvature s^2 << eps the proximal
  steps creep (rate s^2 / eps) while the objective has nothing left to gain. The gradient
  is known to dtol only, so in float32 `_step` also asks the last proximal step to have left f
  nearly unchanged (a step that still halves f is followed by another; `_needs_settling`).
  """
  w = jnp.where
  _, _, neg, vlo, vhi = _kkt(p, tol, z, F, wl, wu)
  opt = ~la.vany(neg | vlo | vhi | tl | tu)
  g = F - la.bcast(p.eps, z) * (z - zbar)
  term = w(jnp.abs(g) <= tol.dtol, 0.0,
           jnp.maximum(w(g > 0, g * (z - p.lo), g * (z - p.hi)), 0.0))
  f = 0.5 * (la.dot(r, r) + la.dot(p.damp * z, z))
  done = (la.vsum(term) <= tol.gap * f) | (f <= tol.gap * tol.gap * 0.5 * la.dot(p.b, p.b))
  return opt, opt & done, f


def _needs_settling(dtype) -> bool:
  """float32 asks more of convergence than the certificate: its gradient is known to dtol only,
  so a certificate can come while a proximal step still halves f (measured: objective gap up to
  1.3e-4 f(0) on ill-conditioned problems without it, 8e-6 with it). float64 stops on the
  certificate alone (a warm start at the solution takes 0-1 iterations)."""
  return jnp.dtype(dtype).itemsize < 8


def _harris(dtype) -> bool:
  """float64's ratio test ignores multipliers within dtol of zero (module docstring: the degenerate
  problems that cycled had eps-sized multipliers, 1e-7 of dtol). float32 blocks on the sign: its eps
  floor (1e-5) keeps such multipliers above rounding, and its dtol is large enough that ignoring
  multipliers down to -dtol costs objective (measured: gap up to 7.6e-5 f(0) on a rank-deficient
  problem, against 1.4e-7 with the sign test)."""
  return jnp.dtype(dtype).itemsize >= 8


def _polishes(dtype) -> bool:
  """float64 decides the final face again on the least-squares problem (`_polish`); float32's
  tolerance (1e-4 of f(0)) is far above the gradients that the normal equations lose."""
  return jnp.dtype(dtype).itemsize >= 8


def _step(p: _Problem, tol: _Tol, s: _State, run) -> _State:
  """One iteration, one face solve: a proximal refinement (centre <- z, same working set)
  when z solves the proximal model but not the problem; else a primal-dual active-set step
  while s.it < PDAS_ITERS, then dual active-set steps (see the module docstring). A
  problem with run = False keeps its state exactly (a batch runs until its last problem
  is done)."""
  w = jnp.where
  e = lambda v: la.bcast(v, s.z)  # a per-problem scalar against a vector
  # Materialisation points for a batch and for one problem in one kernel (`la.materialise`); one problem
  # elsewhere is better served by XLA's own fusion (its duplicated work is a few (n,) vector operations;
  # fewer kernels).
  bar = lambda tree: la.barrier(tree, la.materialise(s.z.ndim > 1))
  lam, droppable, neg, vlo, vhi = _kkt(p, tol, s.z, s.F, s.wl, s.wu)
  vv = vlo | vhi
  viol = w(vlo, p.lo - s.z, w(vhi, s.z - p.hi, 0.0))
  has_tgt = la.vany(s.tl | s.tu)
  has_neg = la.vany(neg)
  refine = run & s.opt
  pdas = run & ~s.opt & (s.it < PDAS_ITERS)
  dual = run & ~s.opt & ~pdas
  mode_tgt = dual & (has_tgt | ~has_neg)
  mode_drop = dual & ~has_tgt & has_neg
  pick = la.first_max(viol, vv)
  # primal-dual active set: y = z - F / H_ii (H_ii = 1 for a nonzero column)
  y = s.z - s.F / (la.diag(p.H) + e(p.eps))
  pl = p.eq | (y < p.lo)
  pu = ~pl & (y > p.hi)
  tl = w(e(has_tgt), s.tl, pick & vlo) & e(mode_tgt)
  tu = w(e(has_tgt), s.tu, pick & vhi) & e(mode_tgt)
  worst = la.first_max(-lam, neg)  # dual steps drop the most negative multiplier
  keep = ~(worst & e(mode_drop))
  fl = w(e(pdas), pl, (s.wl & keep) | tl)
  fu = w(e(pdas), pu, (s.wu & keep) | tu)
  zbar = w(e(refine), s.z, s.zbar)
  lam, droppable, tl, tu, fl, fu, mode_tgt, zbar = bar(
      (lam, droppable, tl, tu, fl, fu, mode_tgt, zbar))
  g = s.F - e(p.eps) * (s.z - s.zbar)  # the gradient of f at z
  z_new = bar(_face_solve(p, jnp.broadcast_to(e(p.eps), s.z.shape), zbar, fl | fu,
                                 w(fl, p.lo, p.hi), s.z, g))
  r_new = _residual_z(p, z_new)
  F_new = bar(_grad(p, z_new, r_new) + e(p.eps) * (z_new - zbar))

  # Ratio test on the multipliers of the working set along the Newton path (dual steps).
  lam_new = w(s.wl, F_new, w(s.wu, -F_new, 0.0))
  lam_cur = jnp.maximum(lam, 0.0)
  blocks = droppable & (lam_new < (-tol.dtol if _harris(s.z.dtype) else 0.0)) & e(mode_tgt)
  ratio = w(blocks, lam_cur / w(blocks, lam_cur - lam_new, 1.0), jnp.inf)
  t = jnp.where(run, jnp.minimum(la.vmin(ratio), 1.0), 0.0)
  partial = mode_tgt & (t < 1.0)
  full = run & ~partial
  blocker = la.first_max(-ratio, blocks)
  t, partial, full, blocker = bar((t, partial, full, blocker))
  z = w(e(full), z_new, s.z + e(t) * (z_new - s.z))
  F = w(e(full), F_new, s.F + e(t) * (F_new - s.F))
  r = w(la.bcast(full, s.r), r_new, s.r + la.bcast(t, s.r) * (r_new - s.r))
  nb = ~(blocker & e(partial))
  wl = w(e(full), fl, s.wl & nb)
  wu = w(e(full), fu, s.wu & nb)
  tl = w(e(run), tl & ~e(full), s.tl)
  tu = w(e(run), tu & ~e(full), s.tu)
  z, F, r, wl, wu, tl, tu = bar((z, F, r, wl, wu, tl, tu))
  opt, certified, f = _tests(p, tol, z, F, r, zbar, wl, wu, tl, tu)
  if _needs_settling(z.dtype):  # converged: certified after a refinement that no longer makes progress
    f_old = 0.5 * (la.dot(s.r, s.r) + la.dot(p.damp * s.z, s.z))
    certified = certified & refine & (f >= 0.5 * f_old)
  conv = w(run, certified, s.conv)
  return _State(z, F, r, zbar, wl, wu, tl, tu, s.it + run.astype(jnp.int32), opt, conv)


def _init(A, b, lo, hi, w, eps, damping, al, au, warm: bool = True):
  """The scaled problem, its tolerances and the initial state (batch-trailing layout):
  the proximal centre and the first iterate (static `warm`: al, au may be non-empty)."""
  n = A.shape[1]
  dt = A.dtype
  p = _problem(A, b, lo, hi, w, eps, damping)
  e = lambda v: la.bcast(v, p.lo)
  # The proximal centre: Euclidean least-norm least squares (box ignored, lo == hi fixed).
  zero = jnp.zeros_like(p.lo)
  bar = lambda tree: la.barrier(tree, la.materialise(p.lo.ndim > 1))
  zc = bar(_face_solve(p, p.gamma, zero, p.eq, p.lo, zero, p.c))
  wl0 = p.eq | (al & jnp.isfinite(lo))
  wu0 = ~wl0 & au & jnp.isfinite(hi)
  # Cold start: the centre itself is the first iterate (the unconstrained minimiser up to
  # the tiny Tikhonov term); a warm start solves on the given working set.
  z0 = zc
  if warm:
    gc = _grad(p, zc, _residual_z(p, zc))
    z0 = _face_solve(p, jnp.broadcast_to(e(p.eps), p.lo.shape), zc, wl0 | wu0,
                     jnp.where(wl0, p.lo, p.hi), zc, gc)
    z0 = bar(jnp.where(e(la.vany((wl0 | wu0) & ~p.eq)), z0, zc))
  # The centre inside the box: bounded distance to the answer, so a bounded proximal bias
  # even when the least-squares point is far out (ill conditioning, float32).
  zc = jnp.clip(zc, p.lo, p.hi)
  r0 = _residual_z(p, z0)
  F0 = _grad(p, z0, r0) + e(p.eps) * (z0 - zc)
  meps = jnp.finfo(dt).eps
  fin = lambda v: jnp.where(jnp.isfinite(v), jnp.abs(v), 0.0)
  scale = jnp.maximum(jnp.maximum(la.vmax(fin(p.lo)), la.vmax(fin(p.hi))),
                      jnp.asarray(1e-30, dt))
  # |z| is bounded by the box except along a variable with an infinite bound
  unb = ~(jnp.isfinite(p.lo) & jnp.isfinite(p.hi))
  zscale = jnp.maximum(scale, la.vmax(jnp.where(unb, fin(z0), 0.0)))
  # Tolerances at the rounding level of z and of F = A^T (A z - b) + damp z + eps (z - zbar),
  # whose error grows with ||A|| (||A|| ||z|| + ||b||) (||A||_F^2 <= n with unit columns),
  # plus damp_j |z_j| per component (the damping may dwarf the unit curvature there).
  sig = jnp.sqrt(la.vsum(la.diag(p.H) - p.damp) + n * p.eps)
  bnorm = jnp.sqrt(la.dot(p.b, p.b))
  zbox = jnp.maximum(jnp.maximum(fin(p.lo), fin(p.hi)), jnp.where(unb, fin(z0), 0.0))
  dtol = TOL_FACTOR * meps * (e(sig * (sig * zscale + bnorm)) + p.damp * zbox)
  tol = _Tol(TOL_FACTOR * meps * scale, dtol, jnp.full(scale.shape, TOL_GAP[jnp.dtype(dt).name], dt))
  fz = jnp.zeros_like(wl0)
  opt, conv, _ = _tests(p, tol, z0, F0, r0, zc, wl0, wu0, fz, fz)
  if _needs_settling(z0.dtype):
    conv = jnp.zeros_like(conv)
  s = _State(z0, F0, r0, zc, wl0, wu0, fz, fz, jnp.zeros(opt.shape, jnp.int32), opt, conv)
  return p, tol, s


def _run(p: _Problem, tol: _Tol, s: _State, iters: int, trip: int = 1) -> _State:
  """Iterate until every problem is converged or has run `iters` iterations, `trip` iterations
  per trip of the loop (each one masked by its own test: the same answer for any `trip`; a GPU
  pays a launch and a copy of the loop's predicate per trip, `GPU_TRIP`)."""
  todo = lambda s: ~s.conv & (s.it < iters)

  def body(s):
    for _ in range(trip):
      s = _step(p, tol, s, todo(s))
    return s

  return jax.lax.while_loop(lambda s: jnp.any(todo(s)), body, match_varying(s, p, tol))


def _iterate_impl(A, b, lo, hi, w, eps, damping, al, au, x0, iters, warm):
  """The solve in batch-trailing layout (`_Out`). Not differentiated: it decides the face
  and the centre (see `_final`)."""
  A, b, lo, hi, w, x0, bad = _sanitize(A, b, lo, hi, w, x0)
  p, tol, s = _init(A, b, lo, hi, w, eps, damping, al, au, warm)
  return _output(p, lo, hi, _run(p, tol, s, iters), x0, bad)


class _Out(NamedTuple):
  x: jax.Array  # (n) the answer, in the box
  at_lo: jax.Array  # (n) bool
  at_hi: jax.Array  # (n) bool
  it: jax.Array  # () int32
  conv: jax.Array  # () bool
  residual: jax.Array  # () scaled natural residual at x (see `SolveInfo`)
  objective: jax.Array  # () f(x)
  exact: jax.Array  # () bool, ||W(Ax - b)|| <= rtol ||W b||
  zbar: jax.Array  # (n) centre of the last face solve (for the derivative)
  bad: jax.Array  # () bool, non-finite input: x is the fallback, the box point nearest x0
  back: jax.Array  # () bool, not converged and the fallback point better than the last iterate: x is it


def _face_point(p: _Problem, s: _State):
  r"""The answer on the final face, in scaled variables: the final iterate with its component
  along :math:`\mathrm{null}(\hat A_F)` set to the centre's, and its row-space component
  solving the face's equations :math:`\hat A_F z_F = b - \hat A_B z_B` where they are consistent
  (F the free variables; no damping).

  Both are what the iteration converges to in exact arithmetic; in floating point:

  * **Null space.** Along null(A_F) only the proximal term has curvature, and the face solve
    amplifies the rounding of the gradient there by 1 / eps (measured: the answer moved by up
    to 6.8e-5 for a relative 1e-13 change of b on random 4 x 7 problems; docs/bench_solver.md).
    That component is set to the centre's by an orthogonal projection
    (`qpjax._linalg.row_basis`), which leaves A z, and so the objective, unchanged.
  * **Row space.** The proximal refinement converges along a singular direction s of
    :math:`\hat A_F` at the rate :math:`\varepsilon / (s^2 + \varepsilon)`, so not at all where
    :math:`s^2 \ll \varepsilon` (condition 1e8: s^2 = 1e-16 against eps = 1e-12), and the normal
    equations' solve loses :math:`\mathrm{cond}^2` digits there. A consistent system (b = A x*
    with x* in the box, f* = 0) then ended with a residual up to 2.4e-6 ||b||. The correction
    :math:`\Delta = Q^T y`, :math:`(\hat A_F Q^T) y = -r` on the rows kept
    (`qpjax._linalg.row_solve`, a triangular solve on the Gram-Schmidt basis), is backward
    stable. The step along it is cut at the box; then, for `FACE_ROUNDS` - 1 more rounds, the
    variable that cut it is fixed at its bound and the correction is solved again on the
    smaller face.

  A row of A_F dropped as dependent (at `NULL_RTOL` of the largest) lets the projection move
  A z by that row's remainder, and an inconsistent face (more rows than free variables, the
  least-squares residual not 0) gets no least-squares point from the triangular solve. So the
  projected point is kept only where its residual is not larger than the iterate's (to
  rounding), and a corrected point only where its residual is smaller than the best so far:
  the objective never increases (measured on this benchmark's mixed set: 97.67 % -> 99.67 %
  of the problems within 1e-9 of the exact optimum's objective; docs/bench_solver.md)."""
  w = jnp.where
  batch = la.materialise(s.z.ndim > 1)
  bar = lambda tree: la.barrier(tree, batch)
  rtol = NULL_RTOL[jnp.dtype(p.A.dtype).name]
  nrm = lambda r: jnp.sqrt(la.dot(r, r))
  # the rounding of A z - b: eps (||A||_F ||z|| + ||b||) (unit columns: ||A||_F^2 <= n)
  fro = jnp.sqrt(la.vsum(la.diag(p.H) - p.damp))
  rnd = lambda z: TOL_FACTOR * jnp.finfo(p.A.dtype).eps * (fro * nrm(z) + nrm(p.b))
  posed = p.delta == 0

  def round_(k, c):
    """Round k on the face `fr` from the point zc (residual rc); z is the best point so far (its
    residual norm rn)."""
    z, rn, zc, rc, fr = c
    Q = bar(la.row_basis(p.A, fr, rtol))
    zp = bar(jnp.clip(zc - w(fr, la.null_part(Q, w(fr, zc - s.zbar, 0.0)), 0.0), p.lo, p.hi))
    rp = _residual_z(p, zp)
    proj = (k == 0) & posed & (nrm(rp) <= rn + rnd(zp))  # round 0: the null-space projection
    zc, rc = w(la.bcast(proj, zp), zp, zc), w(la.bcast(proj, rc), rp, rc)
    z, rn = w(la.bcast(proj, zp), zp, z), w(proj, nrm(rp), rn)
    dz = bar(w(fr, la.row_solve(p.A, Q, -rc), 0.0))
    # the longest step t <= 1 along dz that stays in the box, and the variable that cuts it
    room = w(dz > 0, p.hi - zc, w(dz < 0, p.lo - zc, jnp.inf))
    ratio = w(dz != 0, room / w(dz != 0, dz, 1.0), jnp.inf)
    t = jnp.clip(la.vmin(ratio), 0.0, 1.0)
    cut = la.first_max(-ratio, fr & (dz != 0)) & la.bcast(t < 1, dz)
    zc = bar(jnp.clip(zc + la.bcast(t, dz) * dz, p.lo, p.hi))
    rc = _residual_z(p, zc)
    better = posed & (nrm(rc) < rn)
    z, rn = w(la.bcast(better, zc), zc, z), w(better, nrm(rc), rn)
    return bar((z, rn, zc, rc, fr & ~cut))

  c = (s.z, nrm(s.r), s.z, s.r, ~(s.wl | s.wu))
  return jax.lax.fori_loop(0, FACE_ROUNDS, round_, match_varying(c, p, s))[0]  # one copy of the round


class _Polish(NamedTuple):
  z: jax.Array  # (n) current point
  r: jax.Array  # (m) its residual A z - b
  wl: jax.Array  # (n) bool, held at lower
  wu: jax.Array  # (n) bool, held at upper
  best: tuple  # (z, residual norm, wl, wu) of the best point so far
  start: tuple  # (z, residual norm, wl, wu) of the face point
  done: jax.Array  # () bool
  k: jax.Array  # () int32, rounds run


def _polish_rounds(p: _Problem, c, rounds):
  r"""The final face decided again on the least-squares problem itself (float64): a primal
  active-set method on :math:`\min \|\hat A z - b\|` (bounded-variable least squares, Stark & Parker
  1995) from the face point, each step a Gram-Schmidt least-squares correction on the free columns
  (`qpjax._linalg.lsq_solve`) from a residual computed in twice the working precision
  (`qpjax._linalg.residual2`), each multiplier from that residual.

  The dual iteration decides the face on the normal equations, whose gradient
  :math:`\hat A^T(\hat A z - b)` is known to :math:`\varepsilon_{mach}(\|A\| \|z\| + \|b\|)` only. On an
  ill-conditioned problem whose optimum is nearly consistent (f* ~ 1e-16 f(0), singular values 1e-8
  of the largest) the multipliers and the free gradient are below that (they are of the order of
  :math:`\sigma_{min} \|r\|`), so the iteration can certify a face whose objective is 1e-18 .. 1e-13
  f(0) above the optimum: outside 1e-9 of f* (measured on 1.8 % of this benchmark's ill-conditioned
  family). With the residual known to its own relative precision they are known to
  :math:`\varepsilon \|A\| \|r\|`. A round: the least-squares correction on the free variables, cut
  at the box (the variable that cuts it is fixed at its bound); after a full step that no longer
  halves the residual (iterative refinement on the face has converged), the held bound with the most
  negative multiplier is freed; done when none is. At most `POLISH_ROUNDS` rounds. The best point is
  taken only where it lowers the residual's norm by more than a relative 1e-10 (f by 2e-10), so
  elsewhere the answer is the face point bit for bit; with deliberate damping it is never taken
  (`_polish_result`).

  Runs the state c (a `_Polish`, from `_polish_start`) until every problem is done or has run `rounds`
  rounds. A batch runs it on the problems whose face point is not certified, gathered (`_output_all`)."""
  w = jnp.where
  z = c.z
  batch = la.materialise(z.ndim > 1)
  bar = lambda tree: la.barrier(tree, batch)
  e = lambda v: la.bcast(v, z)
  meps = jnp.finfo(p.A.dtype).eps
  rtol = TOL_FACTOR * float(meps)  # a column is dropped at the rounding level only: a nearly dependent one
  #                                   gives a long step, cut at the box (a vertex), as in exact arithmetic
  nrm = lambda r: jnp.sqrt(la.dot(r, r))
  fro = jnp.sqrt(la.vsum(la.diag(p.H) - p.damp))
  At = jnp.swapaxes(p.A, 0, 1)  # (n, m, *bs): the columns
  Asp = bar(la.split(p.A))
  res = lambda z: la.residual2(p.A, z, p.b, Asp)
  allrows = jnp.ones(p.b.shape, bool)

  def round_(c: _Polish) -> _Polish:
    run = ~c.done
    fr = ~(c.wl | c.wu)
    U = bar(la.row_basis(w(fr[:, None], At, 0.0), allrows, rtol))
    dz = bar(w(fr, la.lsq_solve(At, U, -c.r), 0.0))
    room = w(dz > 0, p.hi - c.z, w(dz < 0, p.lo - c.z, jnp.inf))
    ratio = w(dz != 0, room / w(dz != 0, dz, 1.0), jnp.inf)
    t = jnp.clip(la.vmin(ratio), 0.0, 1.0)
    full = t >= 1
    cut = la.first_max(-ratio, fr & (dz != 0)) & e(~full)
    z1 = jnp.clip(c.z + e(t) * dz, p.lo, p.hi)
    z1 = w(cut & (dz > 0), p.hi, w(cut & (dz < 0), p.lo, z1))
    r1 = bar(res(z1))
    rn1 = nrm(r1)
    settled = full & (rn1 >= 0.5 * nrm(c.r))  # refinement on this face has converged
    # the multipliers from the residual's part orthogonal to the free columns: independent of the
    # rounding of z_F, which moves A z by eps |A| |z| along them (above sigma_min ||r|| there)
    g = la.rmatvec(p.A, la.null_part(U, r1))
    lam = w(c.wl, g, w(c.wu, -g, 0.0))
    neg = (c.wl | c.wu) & ~p.eq & (lam < -e(TOL_FACTOR * meps * fro * rn1)) & e(settled)
    free = la.first_max(-lam, neg)
    wl1 = (c.wl & ~free) | (cut & (dz < 0))
    wu1 = (c.wu & ~free) | (cut & (dz > 0))
    done = settled & ~la.vany(neg)
    z1, r1, wl1, wu1, done = bar((z1, r1, wl1, wu1, done))
    bz, brn, bwl, bwu = c.best
    better = run & (rn1 < brn)
    best = (w(e(better), z1, bz), w(better, rn1, brn), w(e(better), wl1, bwl), w(e(better), wu1, bwu))
    keep = lambda new, old: w(la.bcast(run, new), new, old)
    return _Polish(keep(z1, c.z), keep(r1, c.r), keep(wl1, c.wl), keep(wu1, c.wu), bar(best), c.start,
                   c.done | done, c.k + run.astype(jnp.int32))

  todo = lambda c: ~c.done & (c.k < rounds)
  return jax.lax.while_loop(lambda c: jnp.any(todo(c)), lambda c: round_(c._replace(done=~todo(c))),
                            match_varying(c, p))


def _polish_start(p: _Problem, z, wl, wu) -> _Polish:
  """The state of `_polish_rounds` at the face point z on the face (wl, wu), done where the point is
  certified as it is: by weak duality (`_tests`) from the accurate residual, gap <= 1e-10 f, or a task
  realised to rounding, f <= `TOL_GAP`^2 f(0) (measured: ~90 % of the benchmark's problems), or with
  deliberate damping."""
  w = jnp.where
  r = la.barrier(la.residual2(p.A, z, p.b), la.materialise(z.ndim > 1))
  rn = jnp.sqrt(la.dot(r, r))
  g = la.rmatvec(p.A, r)
  term = jnp.maximum(w(g == 0, 0.0, g * (z - p.lo)), w(g == 0, 0.0, g * (z - p.hi)))  # g_j z_j - min(g_j lo_j, g_j hi_j)
  f = 0.5 * rn * rn
  certified = (la.vsum(term) <= 1e-10 * f) | (f <= TOL_GAP["float64"] ** 2 * 0.5 * la.dot(p.b, p.b))
  return _Polish(z, r, wl, wu, (z, rn, wl, wu), (z, rn, wl, wu), (p.delta != 0) | certified,
                 jnp.zeros(rn.shape, jnp.int32))


def _polish_result(c: _Polish):
  """(z, wl, wu): the best point of `_polish` where it lowers the face point's residual norm by more than a
  relative 1e-10, else the face point."""
  (bz, brn, bwl, bwu), (z, rn, wl, wu) = c.best, c.start
  w, e = jnp.where, lambda v: la.bcast(v, z)
  take = brn < (1.0 - 1e-10) * rn
  return w(e(take), bz, z), w(e(take), bwl, wl), w(e(take), bwu, wu)


def _polish(p: _Problem, z, wl, wu):
  """`_polish_rounds` from the face point to the end, in one loop (one problem, or a batch at once)."""
  return _polish_result(_polish_rounds(p, _polish_start(p, z, wl, wu), POLISH_ROUNDS))


def _output(p: _Problem, lo, hi, s: _State, x0, bad, face=None) -> _Out:
  """The answer x = z / D (bound values exact) and its diagnostics, from the final state and the final
  point and face (zf, wl, wu) `face` (None: computed here, `_face_point` and `_polish`); for a non-finite
  input the fallback, the box point nearest to x0, and for a problem not converged the better of the two
  (`SolveInfo.converged`)."""
  w = jnp.where
  if face is None:
    face = _face_point(p, s), s.wl, s.wu
    if _polishes(p.A.dtype):
      face = _polish(p, *face)
  zf, wl, wu = face
  x = w(wl, lo, w(wu, hi, jnp.clip(zf / p.d, lo, hi)))
  xf = jnp.clip(x0, lo, hi)
  f = lambda x: (lambda r: la.dot(r, r) + p.delta * la.dot(x, x))(_residual_z(p, p.d * x))
  back = ~bad & ~s.conv & (f(xf) < f(x))
  fb = bad | back
  x = _finite_or_zero(w(la.bcast(fb, x), xf, x))
  z = p.d * x
  r = _residual_z(p, z)
  g = _grad(p, z, r)  # the gradient of f in scaled variables
  # per variable in its own units: |x - clip(x - F / ||W a_j||^2)| = |z - clip(z - g)| / D
  residual = la.vmax(jnp.abs(z - jnp.clip(z - g, p.lo, p.hi)) / p.d)
  rr = la.dot(r, r)
  objective = 0.5 * rr + 0.5 * p.delta * la.dot(x, x)
  exact = fits_exactly(rr, la.dot(p.b, p.b))
  at_lo = w(la.bcast(fb, x), x <= lo, wl)
  at_hi = w(la.bcast(fb, x), (x >= hi) & ~at_lo, wu)
  return _Out(x, at_lo, at_hi, s.it, s.conv & ~bad, w(bad, jnp.inf, residual),
              w(bad, jnp.inf, objective), exact & ~bad, s.zbar, bad, back)


def _to_trailing(v):
  """(B, ...) -> (..., B)."""
  return jnp.moveaxis(v, 0, -1)


def _to_leading(v):
  return jnp.moveaxis(v, -1, 0)


# Batches run in stages: every problem for STAGES[0] iterations, then, stage by stage, the
# problems not yet converged, gathered STAGES[k][1] times fewer at a time, up to STAGES[k][0]
# iterations (in rounds: a stage whose problems do not fit in one gathered batch takes the
# next ones until none is left). The cost follows the mean iteration count instead of the
# slowest problem's. On a GPU each stage is one copy of the iteration in the program; on the
# CPU, which runs `_CHUNK` problems at a time anyway, the stages after the first are one loop
# of rounds of `_CHUNK` problems (`_straggler_rounds`): one copy for all of them.
STAGES = ((4, 1), (8, 2), (16, 8), (48, 32), (None, 256))
_MIN_STAGED = 2048  # smaller batches run in one stage
# Iterations per trip of the iteration loop on a GPU (`_run`), where each trip costs a graph launch and a
# copy of the loop's predicate to the host: measured on one H100 at B = 1M float32, the straggler stages
# (a few thousand problems, up to 150 iterations) are bound by that latency (docs/bench_solver_gpu.md).
GPU_TRIP = 2


def _chunked(f, args, chunk):
  """f on batch-leading args, in the batch-trailing layout, `chunk` problems at a time
  (`lax.map`, one after the other: an iteration's intermediates stay in cache, and each
  chunk stops when its own problems are converged), or all at once (chunk = None)."""
  size = jax.tree.leaves(args)[0].shape[0]
  run = lambda a: jax.tree.map(_to_leading, f(*jax.tree.map(_to_trailing, a)))
  nc = 1 if chunk is None else -(-size // chunk)
  if nc <= 1:
    return run(args)
  pad = nc * chunk - size
  a = jax.tree.map(lambda v: jnp.pad(v, [(0, pad)] + [(0, 0)] * (v.ndim - 1), mode="edge")
                   .reshape((nc, chunk) + v.shape[1:]), args)
  o = jax.lax.map(run, a)
  return jax.tree.map(lambda v: v.reshape((nc * chunk,) + v.shape[2:])[:size], o)


def _staged(args, iters: int, chunk, warm: bool, trip: int = 1):
  """The batched solve (batch-leading args) in `STAGES`, `trip` iterations per loop trip (`_run`)."""
  size = args[0].shape[0]
  stages = STAGES if size >= _MIN_STAGED else ((None, 1),)
  first = min(iters, stages[0][0] or iters)

  def stage1(A, b, lo, hi, w, eps, damping, al, au, x0):
    A, b, lo, hi, w, x0, bad = _sanitize(A, b, lo, hi, w, x0)
    p, tol, s0 = _init(A, b, lo, hi, w, eps, damping, al, au, warm)
    return (A, b, lo, hi, w, eps, damping, x0, bad), tol, _run(p, tol, s0, first, trip)

  clean, tol, s = _chunked(stage1, tuple(args), chunk)
  if chunk is not None and len(stages) > 1:
    return _output_all(clean, _straggler_rounds(clean, tol, s, stages, iters, chunk), chunk)
  for cap_it, frac in stages[1:]:
    k = min(iters, cap_it or iters)
    cap = -(-size // frac)
    todo = lambda s, k=k: ~s.conv & (s.it < k)

    # each round takes `cap` problems out of `todo`: a stage ends after at most ceil(count / cap) rounds
    round_ = lambda s, k=k, cap=cap, todo=todo: _round(clean, tol, s, todo(s), cap, k, chunk, trip)
    s = jax.lax.while_loop(lambda s, todo=todo: jnp.any(todo(s)), round_, match_varying(s, clean, tol))
  return _output_all(clean, s, chunk)


def _round(clean, tol, s, todo, cap: int, k, chunk, trip: int = 1):
  """The first `cap` problems of the mask `todo` (batch-leading clean args, tolerances and state of
  `_staged`) gathered, run to k iterations or converged, and put back."""
  idx = jnp.nonzero(todo, size=cap, fill_value=todo.shape[0])[0]
  take = lambda v: jnp.take(v, idx, axis=0, mode="clip")
  sub = jax.tree.map(take, (clean, tol, s))
  s_sub = _chunked(lambda a, t, s0: _run(_problem(*a[:7]), t, s0, k, trip), sub, chunk)
  return jax.tree.map(lambda v, u: v.at[idx].set(u, mode="drop"), s, s_sub)


def _output_all(clean, s, chunk):
  """`_output` of the batch (batch-leading clean args and state of `_staged`). In float64, every problem's
  output is first that of its face point, and the problems whose face point is not certified by
  `_polish_start` are then gathered, `chunk` at a time (CPU) or 1 / `POLISH_GATHER` of the batch (a GPU), and
  their output computed again after `_polish`: a few percent of the problems, some of them a dozen rounds."""
  face = lambda p, s0: (_face_point(p, s0), s0.wl, s0.wu)

  def out(a, s0, f):
    """The output of one chunk with the final face f(p, s0), the scaled problem p built once: (out, p, face)."""
    p = _problem(*a[:7])
    fp = f(p, s0)
    return _output(p, a[2], a[3], s0, a[7], a[8], fp), p, fp

  if not _polishes(clean[0].dtype):
    return _chunked(lambda a, s0: out(a, s0, face)[0], (clean, s), chunk)

  def first(a, s0):
    o, p, fp = out(a, s0, face)
    return o, _polish_start(p, *fp).done

  o, done = _chunked(first, (clean, s), chunk)
  size = clean[0].shape[0]
  cap = chunk or -(-size // POLISH_GATHER)

  def gathered(c):
    o, done = c
    idx = jnp.nonzero(~done, size=cap, fill_value=size)[0]
    take = lambda v: jnp.take(v, idx, axis=0, mode="clip")
    sub = _chunked(lambda a, s0: out(a, s0, lambda p, s0: _polish(p, *face(p, s0)))[0],
                   jax.tree.map(take, (clean, s)), chunk)
    put = lambda v, u: v.at[idx].set(u, mode="drop")
    return jax.tree.map(put, o, sub), put(done, True)

  return jax.lax.while_loop(lambda c: ~jnp.all(c[1]), gathered, match_varying((o, done), clean, s))[0]


def _straggler_rounds(clean, tol, s, stages, iters: int, chunk: int):
  """The stages after the first on the CPU: one loop of rounds, each the next `chunk` problems not
  converged and below the stage's iteration cap, run to it (the cap a traced value), so that the
  program holds one copy of the iteration for all of them (one per stage with `STAGES`' gathered
  sizes: the CPU runs a chunk at a time either way, so each stage's problems are the same rounds of
  `chunk`). A stage ends when none of its problems is left; the answer is that of the per-stage
  loops problem by problem (a problem's iterations do not depend on the others in its round).
  Returns the state."""
  caps = jnp.asarray([min(iters, c or iters) for c, _ in stages[1:]], jnp.int32)

  def body(c):
    st, s = c
    k = caps[st]
    todo = ~s.conv & (s.it < k)
    s = _round(clean, tol, s, todo, chunk, k, chunk)
    # the stage ends with the round that takes its last problems (an empty round if it had none)
    left = jnp.sum(todo) > chunk
    return st + (~left).astype(jnp.int32), s

  _, s = jax.lax.while_loop(lambda c: c[0] < len(caps), body,
                            match_varying((jnp.zeros((), jnp.int32), s), clean, tol))
  return s


@functools.lru_cache(maxsize=None)
def _iterate(iters: int, warm: bool):
  """`_iterate_impl` for one problem, with a vmap rule that runs a batch in the
  batch-trailing layout, in `STAGES`; on the CPU in chunks of `_CHUNK` problems.

  One problem's solve runs inside a while loop of one trip (`qpjax.numerics.one_trip`): with XLA's
  small-loop setting (`qpjax.xla_cpu.small_loop_kernels`) the solve is one kernel instead of ~200 (measured with
  jax's profiler: a jitted 4 x 7 solve 216 -> 16 kernels per call, 0.83-0.84x the time from numpy inputs on the
  2-core CPU, the two programs in one process; docs/bench_solver.md, "The one-trip loop mended")."""
  impl = one_trip(functools.partial(_iterate_impl, iters=iters, warm=warm))
  f = jax.custom_batching.custom_vmap(impl)

  @f.def_vmap
  def _rule(axis_size, in_batched, *args):
    args = [a if bt else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
            for a, bt in zip(args, in_batched)]
    cpu = lambda *a: _cpu_staged(a, iters, warm)
    branches = dict(cpu=cpu, default=cpu)  # one branch when every one is `cpu`
    if _traces_gpu_program():
      branches["default"] = lambda *a: _gpu_staged(a, iters, warm)
      if GPU_PROGRAM == "pallas":
        branches["cuda"] = lambda *a: _gpu_lanes(a, iters, warm)
    out = jax.lax.platform_dependent(*args, **branches)
    return out, jax.tree.map(lambda _: True, out)

  return f


def _traces_gpu_program() -> bool:
  """Whether a batch's program carries the GPU's trace beside the CPU's (`jax.lax.platform_dependent`
  traces every branch and lowers the one of the platform): not in a process whose default backend is
  the CPU, where it would only add tracing time to every batched program (measured: +8 % on
  tests/test_float32.py). Such a process therefore lowers the CPU's program for any platform
  (`jax.export` for a GPU from a machine without one: the CPU's schedule, correct and slower)."""
  return jax.default_backend() != "cpu"


def _cpu_staged(args, iters: int, warm: bool):
  """The batch on the CPU: `_staged` in chunks of `_CHUNK` problems."""
  return _staged(args, iters, _CHUNK, warm)


def _gpu_staged(args, iters: int, warm: bool):
  """The batch on a GPU (any platform but the CPU): `_staged` over the whole batch, `GPU_TRIP` iterations per
  loop trip, traced inside `qpjax._linalg.fused` (no materialisation barriers, `row_basis` unrolled): on a GPU
  a recomputed chain of elementwise operations costs less than a pass over memory. Measured on one H100 at
  B = 1M against the barriers, one iteration per trip and the looped row basis: float32 1.22x (26.1 against
  32.0 ms), float64 1.24x; the same answers to rounding (docs/bench_solver_gpu.md)."""
  with la.fused():
    return _staged(args, iters, None, warm, GPU_TRIP)


# A batch on an NVIDIA GPU: "xla" (`_gpu_staged`, the default) or "pallas" (`_gpu_lanes`), read when the batch
# is traced: set before the first batched solve (jax reuses a traced program: `jax.clear_caches()` after a change);
# the kernel's lanes (problems per program of its grid) and warps per program.
GPU_PROGRAM = "xla"
GPU_LANES = 64
GPU_WARPS = 2


def _gpu_lanes(args, iters: int, warm: bool, interpret: bool = False):
  """The batch on a GPU with its iteration as one Pallas kernel (`qpjax._pallas.lane_map`): the scaled problems,
  tolerances and first iterates are computed over the whole batch (`_init`, as in `_gpu_staged`), then each
  block of `GPU_LANES` problems runs `_run` with its matrices in registers, until its own problems are done,
  and the output (`_output_all`: the face point, float64's polish) is computed over the batch again
  (``interpret``: Pallas' interpreter, for tests on the CPU).

  Only the loop is a kernel (2,328 operations on (L,) values in float32 against 7,721 for the whole solve): the
  whole solve as one kernel had not compiled after 260 s on an H100 (float32); the loop alone compiles in
  107 s (float32) and 119 s (float64) on an H200, against XLA's 20 and 26 s (docs/bench_solver_gpu.md)."""
  from qpjax import _pallas  # Pallas is imported where a GPU's program is traced

  def stage1(A, b, lo, hi, w, eps, damping, al, au, x0):
    A, b, lo, hi, w, x0, bad = _sanitize(A, b, lo, hi, w, x0)
    p, tol, s0 = _init(A, b, lo, hi, w, eps, damping, al, au, warm)
    run = lambda p, tol, s: _run(p, tol, s, iters)
    s = _pallas.lane_map(run, (p, tol, s0), GPU_LANES, num_warps=GPU_WARPS, interpret=interpret)
    return (A, b, lo, hi, w, eps, damping, x0, bad), s

  with la.fused():
    clean, s = _chunked(stage1, tuple(args), None)
    return _output_all(clean, s, None)


def _final(A, b, lo, hi, w, eps, damping, zbar, at_lo, at_hi, x_loop):
  """The output: the iteration's last face solve (final face, final centre `zbar`) again,
  in differentiable form: the closed form that implicit differentiation differentiates.

  The centre's value is the iteration's; its derivative is that of the proximal centre
  z_c (the least-norm point), which is what the answer follows along null(A_F) when the
  minimiser is not unique (free motion of a redundant robot: dx/db = A^+). Returns x (n,)
  in the box."""
  sg = jax.lax.stop_gradient
  p = _problem(A, b, lo, hi, w, eps, damping, barriers=False)
  zero = jnp.zeros_like(p.lo)
  zc = jnp.clip(_face_solve(p, p.gamma, zero, p.eq, p.lo, zero, p.c, barriers=False), p.lo, p.hi)
  zbar = zbar + (zc - sg(zc))
  zref = p.d * sg(x_loop)
  # The derivative's proximal weight: ~sqrt(machine eps) (CENTRE_WEIGHT), not eps. The
  # derivative is (H + mu)_FF^{-1} (...): along null(A_F) it is the centre's, and a tiny mu
  # would amplify the rounding of the rest there by 1 / mu (measured 1e-4 at mu = 1e-12).
  mu = jnp.maximum(p.eps, CENTRE_WEIGHT[jnp.dtype(p.A.dtype).name])
  z = _face_solve(p, jnp.broadcast_to(mu, p.lo.shape), zbar, at_lo | at_hi,
                  jnp.where(at_lo, p.lo, p.hi), zref, _grad(p, zref, _residual_z(p, zref)),
                  barriers=False)
  x = z / p.d
  return jnp.where(at_lo, lo, jnp.where(at_hi, hi, jnp.clip(x, lo, hi)))


def _sanitize(A, b, lo, hi, w, x0):
  """Non-finite input replaced (batch-trailing layout; bs = () for one problem): returns
  the arrays to solve with and the flag `bad` (bs) of a non-finite A, b, w or a NaN bound.
  An infinite bound is a missing bound; an inverted box is taken as the single point lo."""
  finite = la.vall(la.vall(jnp.isfinite(A))) & la.vall(jnp.isfinite(b)) & la.vall(jnp.isfinite(w))
  finite = finite & ~la.vany(jnp.isnan(lo)) & ~la.vany(jnp.isnan(hi))
  finite = la.barrier(finite, la.materialise(A.ndim > 2))  # once per problem (fused, each use would recompute it)
  lo = jnp.where(jnp.isnan(lo), -jnp.inf, lo)
  hi = jnp.where(jnp.isnan(hi), jnp.inf, hi)
  hi = jnp.maximum(hi, lo)
  A = jnp.where(la.bcast(finite, A), A, 0.0)
  b = jnp.where(la.bcast(finite, b), b, 0.0)
  w = jnp.where(la.bcast(finite, w), w, 1.0)
  x0 = jnp.where(jnp.isfinite(x0), x0, 0.0)
  return A, b, lo, hi, w, x0, ~finite


def _finite_or_zero(x):
  return jnp.where(jnp.isfinite(x), x, 0.0)


def solve_box_lsq(A, b, lo, hi, weights=None, eps=DEFAULT_EPS, iters: int = DEFAULT_ITERS,
                  x0=None, active0=None, *, damping=0.0):
  r"""Solve min 1/2||W(Ax - b)||^2 (+ 1/2 damping ||WA||_F^2 ||x||^2) subject to lo <= x <= hi.

  Dual active-set Newton iterations on the MCP in column-scaled variables, then one
  proximal refinement (module docstring). One problem per call; batch with `jax.vmap`.

  Args:
    A: (m, n) task matrix.
    b: (m,) desired task value.
    lo, hi: (n,) bounds; +-inf allowed (no bound); an inverted box is taken as lo.
    weights: optional (m,) diagonal task weights W (default identity).
    eps: the proximal weight, relative to each column's ||W a_j||^2 (default 1e-12): a
      numerical device that does not move the answer (it is refined away). 0 means the
      floor `EPS_FLOOR` (float64 1e-12, float32 1e-5; smaller values are raised to it);
      values above `EPS_MAX` (float64 1e-8, float32 1e-4: a larger weight
      makes the refinement creep along ill-conditioned directions) raise `QpjaxError`.
    iters: static cap on the iterations (default 150); the loop stops earlier when every
      problem is converged. A cold start needs about one iteration per active bound, and
      one more for the proximal refinement; a warm start from the right set needs one.
    x0: optional (n,) point of the fallback (the box point nearest to it): the answer to a
      non-finite input, and the bound on the objective of an answer not converged.
    active0: optional warm start, a pair of (n,) bool masks (at_lower, at_upper), e.g.
      the previous control step's `info.at_lower, info.at_upper`; it changes the number of
      iterations, not the objective (nor the point, where the minimiser is unique).
    damping: deliberate Tikhonov damping relative to ||W A||_F^2 (default 0: the problem
      as posed), e.g. 1e-6 for damped least squares (SPEC section 1's epsilon).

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
  floor, top = EPS_FLOOR[jnp.dtype(dt).name], EPS_MAX[jnp.dtype(dt).name]
  if not isinstance(eps, jax.core.Tracer):
    if not np.isfinite(eps) or eps < 0:
      raise QpjaxError(f"solve_box_lsq: eps must be finite and >= 0, got {eps}")
    if eps > top:
      raise QpjaxError(f"solve_box_lsq: eps = {eps} is above {top} ({jnp.dtype(dt).name}): eps "
                       "is the solver's proximal weight, refined away, and a larger one needs "
                       "more iterations than it is worth; for deliberate damping pass damping=")
  if not isinstance(damping, jax.core.Tracer) and (not np.isfinite(damping) or damping < 0):
    raise QpjaxError(f"solve_box_lsq: damping must be finite and >= 0, got {damping}")
  if not isinstance(iters, (int, np.integer)) or iters < 0:
    raise QpjaxError(f"solve_box_lsq: iters must be a non-negative int, got {iters!r}")
  eps = jnp.clip(jnp.asarray(eps, dt), floor, top)
  damping = jnp.asarray(damping, dt)
  w = jnp.ones((m,), dt) if weights is None else weights
  x0 = jnp.zeros((n,), dt) if x0 is None else jnp.broadcast_to(jnp.asarray(x0, dt), (n,))
  if active0 is None:
    al = au = jnp.zeros((n,), bool)
  else:
    al = jnp.broadcast_to(jnp.asarray(active0[0], bool), (n,))
    au = jnp.broadcast_to(jnp.asarray(active0[1], bool), (n,))
  o = _solve_jit(A, b, lo, hi, w, eps, damping, al, au, x0, int(iters), active0 is not None)
  info = SolveInfo(residual=o.residual, objective=o.objective, at_lower=o.at_lo,
                   at_upper=o.at_hi, exact=o.exact, iterations=o.it, nonfinite=o.bad,
                   converged=o.conv)
  return o.x, info


@functools.partial(jax.custom_jvp, nondiff_argnums=(10, 11))
def _solve(A, b, lo, hi, w, eps, damping, al, au, x0, iters, warm):
  """The iteration's `_Out`; its derivative is that of `_final`, the closed form on the
  final face (implicit differentiation, SPEC section 4)."""
  return _iterate(iters, warm)(A, b, lo, hi, w, eps, damping, al, au, x0)


# One program per shape: an eager call compiles the whole solve once (not each of its operations;
# measured 5.3 s per first call and 75 ms per later call op by op); inside a caller's jit it is inlined.
_solve_jit = jax.jit(_solve, static_argnums=(10, 11))


@_solve.defjvp
def _solve_jvp(iters, warm, primals, tangents):
  o = _iterate(iters, warm)(*primals)

  def final(A, b, lo, hi, w, eps, damping):
    A, b, lo, hi, w, _, _ = _sanitize(A, b, lo, hi, w, lo)
    return _final(A, b, lo, hi, w, eps, damping, o.zbar, o.at_lo, o.at_hi, o.x)

  _, dx = jax.jvp(final, primals[:7], tangents[:7])
  # the fallback point clip(x0, lo, hi) of a problem not converged (`_output`), differentiated as that
  fallback = lambda lo, hi, x0: jnp.clip(_finite_or_zero(x0), lo, jnp.maximum(hi, lo))
  _, dxf = jax.jvp(fallback, (primals[2], primals[3], primals[9]), (tangents[2], tangents[3], tangents[9]))
  dx = jnp.where(o.bad, 0.0, jnp.where(o.back, dxf, dx))
  zero = jnp.zeros_like
  f0 = zero_tangent
  return o, _Out(dx, f0(o.at_lo), f0(o.at_hi), f0(o.it), f0(o.conv), zero(o.residual),
                 zero(o.objective), f0(o.exact), zero(o.zbar), f0(o.bad), f0(o.back))


def _posed(A, b, w, damping):
  """Weighted A, b and the absolute damping of the posed problem (arrays)."""
  Aw = w[:, None] * A
  return Aw, w * b, damping * jnp.sum(Aw * Aw)


def _residual(Aw, bw, delta, lo, hi, x):
  """The scaled natural residual of the posed problem at x (`SolveInfo.residual`)."""
  r = Aw @ x - bw
  F = Aw.T @ r + delta * x
  d2 = jnp.sum(Aw * Aw, axis=0)
  d2 = jnp.where(d2 > 0, d2, 1.0)
  return jnp.max(jnp.abs(x - jnp.clip(x - F / d2, lo, hi)))


def natural_residual(A, b, lo, hi, x, weights=None, damping=0.0):
  """The scaled natural residual of `SolveInfo.residual` for any point x (of the problem
  with the given damping, relative to ||W A||_F^2)."""
  A = jnp.asarray(A)
  b = jnp.asarray(b)
  w = jnp.ones(A.shape[:1], A.dtype) if weights is None else jnp.asarray(weights)
  return _residual(*_posed(A, b, w, damping), lo, hi, x)
