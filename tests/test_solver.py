"""solve_box_lsq against an exact enumeration reference, and its guarantees."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpjax
from qpjax import _linalg as la
from qpjax import solver
from tests._problems import (FAMILIES, M_PAD, duality_gap, exact_optimum, make_families, make_problems,
                             objective, objective_error, scale_of)

PER_FAMILY = 500  # 8 families -> 4,000 problems
TOL = 1e-9  # relative objective error (tests._problems.objective_error)


@pytest.fixture(scope="module")
def problems():
  A, b, lo, hi, fam = make_families(np.random.default_rng(20070101), PER_FAMILY)
  x_ref, f_ref = exact_optimum(A, b, lo, hi)
  return A, b, lo, hi, fam, x_ref, f_ref


@pytest.fixture(scope="module")
def solve64():
  """One compiled batched solver with every option an argument (one compilation)."""
  return jax.jit(jax.vmap(lambda A, b, lo, hi, eps, al, au: qpjax.solve_box_lsq(
      A, b, lo, hi, eps=eps, active0=(al, au)), in_axes=(0, 0, 0, 0, None, 0, 0)))


def _cold(solve, A, b, lo, hi, eps=solver.DEFAULT_EPS):
  z = np.zeros(lo.shape, bool)
  x, info = solve(A, b, lo, hi, eps, z, z)
  return np.asarray(x), jax.tree.map(np.asarray, info)


@pytest.fixture(scope="module")
def solved(problems, solve64):
  A, b, lo, hi = problems[:4]
  return _cold(solve64, A, b, lo, hi)


def _per_family(ok, fam, families=FAMILIES):
  return {f: float(ok[fam == k].mean()) for k, f in enumerate(families)}


def test_reference_is_exact(problems):
  """The enumeration's optimum is certified by weak duality: f(x_ref) - f* <= gap."""
  A, b, lo, hi, fam, x_ref, f_ref = problems
  assert np.all((x_ref >= lo) & (x_ref <= hi))
  gap = duality_gap(A, b, lo, hi, x_ref)
  f0 = 0.5 * np.sum(b * b, -1)
  assert np.all(gap <= 1e-12 * (f_ref + f0) + 1e-300), gap.max()


def test_exact_on_every_family(problems, solved):
  """Default settings: every problem of every family (the six of SPEC section 4, plus
  columns spanning 8 decades) within 1e-9 of the exact optimum's objective."""
  A, b, lo, hi, fam, x_ref, f_ref = problems
  x, info = solved
  err = objective_error(A, b, x, f_ref)
  per_family = _per_family(err <= TOL, fam)
  print(f"\nfloat64, default eps and iters: within {TOL:g} of the optimum: {per_family}; "
        f"max error {err.max():.1e}; iterations mean {info.iterations.mean():.2f}, "
        f"max {info.iterations.max()}")
  assert all(v == 1.0 for v in per_family.values()), per_family
  assert np.all(info.converged)
  assert np.all(np.isfinite(x)) and np.all((x >= lo) & (x <= hi))
  # the reported objective is the objective of x
  np.testing.assert_allclose(info.objective, objective(A, b, x), rtol=1e-9,
                             atol=1e-15 * np.max(0.5 * np.sum(b * b, -1)))
  # the reported active set: x sits exactly on those bounds
  assert np.all(x[info.at_lower] == lo[info.at_lower])
  assert np.all(x[info.at_upper] == hi[info.at_upper])
  assert not np.any(info.at_lower & info.at_upper)


# Hard problems found on fresh samples, each a regression test of the default eps (1e-12) and of the ratio
# test's tolerance:
# * degenerate tiny-lever problems (m = 2 < n = 7, f* = 0: a whole face of minimisers, every multiplier 0 at
#   the optimum) on which the working set cycled until the cap when the ratio test blocked on multipliers
#   within rounding of 0 (objective up to 8e-10 f(0) where f* = 0; 6 found on 40,960 fresh lever problems,
#   seeds 11 and 12);
# * ill-conditioned problems of the benchmark (experiments/bench_solver.py, condition up to 1e8, seed 7) on
#   which the refinement crept to the cap at eps = 1e-10 (20 of 16,384).
CYCLED = {11: (854, 7376), 12: (3210, 10648, 12055, 32516)}
CREPT = (209, 639, 751, 786, 878, 967, 2237, 3463)


def test_hard_problems_converge_at_the_default_eps_and_eps_zero(problems, solve64):
  """The hard problems, topped up with family problems to the warm-start test's batch size (one
  compilation for both)."""
  from experiments.bench_solver import make_problems as bench_problems
  parts = []
  for seed, idx in CYCLED.items():
    P = make_problems(np.random.default_rng(seed), max(idx) + 1, "lever")
    parts.append([v[list(idx)] for v in P])
  P = bench_problems(np.random.default_rng(7), max(CREPT) + 1, 4, p_inf=0.0)
  pad = np.zeros((len(CREPT), M_PAD - 4, P["A"].shape[2]))
  parts.append([np.concatenate([P["A"][list(CREPT)], pad], 1),
                np.concatenate([P["b"][list(CREPT)], pad[:, :, 0]], 1), P["lo"][list(CREPT)],
                P["hi"][list(CREPT)]])
  A, b, lo, hi = (np.concatenate(p) for p in zip(*parts))
  _, f_ref = exact_optimum(A, b, lo, hi)
  k = len(A)
  lever = np.arange(k) < sum(len(v) for v in CYCLED.values())
  f0 = 0.5 * np.sum(b * b, -1)
  fill = len(problems[0]) // 2 - k
  A, b, lo, hi = (np.concatenate([v, w[:fill]]) for v, w in zip((A, b, lo, hi), problems[:4]))
  for eps in (solver.DEFAULT_EPS, 0.0):
    x, info = _cold(solve64, A, b, lo, hi, eps)
    x, info = x[:k], jax.tree.map(lambda v: v[:k], info)
    assert np.all(info.converged), (eps, info.iterations)
    assert np.all(info.iterations <= 30), (eps, info.iterations)
    err = objective_error(A[:k], b[:k], x, f_ref)
    assert np.all(err[lever] <= TOL), (eps, err)
    # the ill-conditioned ones: within 1e-9 f(0) (their f* ~ 0 makes the relative criterion unreachable)
    assert np.all((objective(A[:k], b[:k], x) - f_ref)[~lever] <= 1e-9 * f0[~lever]), eps


@pytest.mark.parametrize("eps", [0.0, 1e-10, 1e-8])
def test_eps_does_not_move_the_objective(problems, solve64, eps):
  """eps is the proximal weight, refined away: eps = 0 (the dtype's floor) and any eps up
  to EPS_MAX give the same optimum on every family, rank deficient ones included."""
  A, b, lo, hi, fam, x_ref, f_ref = problems
  sl = slice(0, None, 2)  # (the warm-start test runs the same batch size: one compilation)
  x, info = _cold(solve64, A[sl], b[sl], lo[sl], hi[sl], eps)
  err = objective_error(A[sl], b[sl], x, f_ref[sl])
  per_family = _per_family(err <= TOL, fam[sl])
  assert all(v == 1.0 for v in per_family.values()), (eps, per_family, err.max())


def test_column_units_do_not_change_the_answer():
  """colscale = a gaussian problem in other units (column j times s_j, its box over s_j):
  the same optimum, and the same point (unique here: full column rank when m >= n)."""
  rng = np.random.default_rng(5)
  n, B = 7, 200
  A = rng.standard_normal((B, 7, n)); b = rng.standard_normal((B, 7)) * 3
  lo = -rng.uniform(0.1, 1, (B, n)); hi = rng.uniform(0.1, 1, (B, n))
  s = 10.0 ** rng.uniform(-4, 4, (B, 1, n))
  f = jax.jit(jax.vmap(lambda A, b, lo, hi: qpjax.solve_box_lsq(A, b, lo, hi)))
  x1, i1 = f(A, b, lo, hi)
  x2, i2 = f(A * s, b, lo / s[:, 0], hi / s[:, 0])
  np.testing.assert_allclose(np.asarray(x2) * s[:, 0], x1, rtol=1e-7, atol=1e-9)
  np.testing.assert_array_equal(i1.at_lower, i2.at_lower)
  np.testing.assert_allclose(i1.objective, i2.objective, rtol=1e-9)


def test_damping_is_the_old_damped_problem(problems):
  """damping > 0 solves the damped problem exactly (unique: compare x as well)."""
  A, b, lo, hi, fam = problems[:5]
  sl = slice(0, None, 6)
  A, b, lo, hi = A[sl], b[sl], lo[sl], hi[sl]
  x_ref, f_ref = exact_optimum(A, b, lo, hi, damping=1e-6)
  f = jax.jit(jax.vmap(lambda A, b, lo, hi: qpjax.solve_box_lsq(A, b, lo, hi, damping=1e-6)))
  x, info = f(A, b, lo, hi)
  x = np.asarray(x)
  assert np.all(objective_error(A, b, x, f_ref, damping=1e-6) <= TOL)
  nonzero = np.sum(A * A, axis=(1, 2)) > 0  # A = 0: no damping either, any point is optimal
  err = np.abs(x - x_ref).max(-1) / scale_of(lo, hi, x_ref)
  assert np.all(err[nonzero] < 1e-6), err[nonzero].max()


def test_float32_accuracy(problems):
  """float32 on float32-rounded data: the objective as optimal as float32 resolves (the
  normal equations resolve singular values down to ~sqrt(EPS_FLOOR) = 3e-3 of the column
  scale; measured: gap below 1e-4 f(0) on every family, ~1e-6 on well-conditioned ones)."""
  A, b, lo, hi, fam = problems[:5]
  sl = slice(0, None, 4)
  d32 = [np.asarray(np.float32(v[sl]), np.float64) for v in (A, b, lo, hi)]
  _, f_ref = exact_optimum(*d32)
  f = jax.jit(jax.vmap(lambda A, b, lo, hi: qpjax.solve_box_lsq(A, b, lo, hi)))
  x32, info = f(*(jnp.asarray(v, jnp.float32) for v in d32))
  assert x32.dtype == jnp.float32
  x = np.asarray(x32, np.float64)
  assert np.all(np.isfinite(x)) and np.all((x >= d32[2]) & (x <= d32[3]))
  gap = (objective(d32[0], d32[1], x) - f_ref) / np.maximum(0.5 * np.sum(d32[1] ** 2, -1), 1e-300)
  per_family = {k: float(gap[fam[sl] == i].max()) for i, k in enumerate(FAMILIES)}
  print("\nfloat32 objective gap / f(0), max per family: "
        + ", ".join(f"{k} {v:.1e}" for k, v in per_family.items()))
  assert np.all(gap < 1e-4), per_family
  for k in ("gaussian", "wide", "narrow", "equality", "lever"):
    assert per_family[k] < 1e-5, (k, per_family[k])
  assert np.all(np.asarray(info.converged))


def test_warm_start_from_the_solution(problems, solved, solve64):
  """A warm start from the answer's own active set converges at once (at most one
  proximal refinement, on more than 98 % of the problems) to an optimum as good: the warm start
  changes the iterations. The few ill-conditioned faces need more refinements (each gains a
  factor eps / (s^2 + eps) along a singular value s): at most 4 at the default eps (5 at 1e-10)."""
  n = len(problems[0]) // 2
  A, b, lo, hi = (v[:n] for v in problems[:4])
  x, info = solved
  xw, iw = solve64(A, b, lo, hi, solver.DEFAULT_EPS, info.at_lower[:n], info.at_upper[:n])
  xw = np.asarray(xw)
  f_cold = objective(A, b, x[:n]); f_warm = objective(A, b, xw)
  assert np.all(f_warm <= f_cold + 1e-12 * (f_cold + 0.5 * np.sum(b * b, -1)))
  it = np.asarray(iw.iterations)
  print(f"\nwarm start from the answer's active set: iterations mean {it.mean():.2f}, "
        f"max {it.max()} (cold: mean {info.iterations[:n].mean():.2f})")
  assert np.mean(it <= 1) > 0.98 and it.max() <= 4
  assert np.all(np.asarray(iw.converged))


def test_rounding_level_change_of_b_barely_moves_the_answer(problems, solve64):
  """A relative 1e-13 change of b moves the answer by rounding only, also where the minimiser
  is not unique (more free variables than rows, bounds active): the answer's component along
  null(A_F) is the centre's, not the last face solve's rounding amplified by 1 / eps (before
  the output's projection: 2.2e-5 on these problems; docs/bench_solver.md). 2,000 random
  4 x 7 problems, box +-0.3 (padded to the family problems' shape: the warm-start test's program)."""
  rng = np.random.default_rng(13)
  n = len(problems[0]) // 2
  A = np.zeros((n, M_PAD, 7)); b = np.zeros((n, M_PAD))
  A[:, :4] = rng.standard_normal((n, 4, 7)); b[:, :4] = rng.standard_normal((n, 4))
  lo, hi = -0.3 * np.ones((n, 7)), 0.3 * np.ones((n, 7))
  x0, i0 = _cold(solve64, A, b, lo, hi)
  x1, i1 = _cold(solve64, A, b * (1 + 1e-13), lo, hi)
  fixed = i0.at_lower | i0.at_upper
  same = np.all(fixed == (i1.at_lower | i1.at_upper), -1)
  null = same & (fixed.sum(-1) > 0) & (7 - fixed.sum(-1) > 4)  # bounds active, a face of minimisers
  assert same.mean() > 0.99 and null.sum() >= 50, (same.mean(), null.sum())
  d = np.abs(x1 - x0).max(-1)
  print(f"\n|x(b (1 + 1e-13)) - x(b)|: max {d[same].max():.1e}; {null.sum()} problems with a face of "
        f"minimisers: max {d[null].max():.1e}")
  assert d[same].max() <= 1e-7, d[same].max()
  assert np.all(np.abs(i1.objective - i0.objective) <= 1e-12 * (i0.objective + 0.5 * np.sum(b * b, -1)))


def test_consistent_ill_conditioned_tasks_reach_the_rounding_level(problems, solve64):
  """b = A x* with x* inside the box (f* = 0), A ill-conditioned (condition up to 1e8): the answer's
  residual is driven to the rounding level of A x. The proximal refinement alone does not reach it
  where the singular values are below sqrt(eps) (61 % of these within 1e-9, largest f / f(0)
  2.1e-11); the face point's row-space correction took it to 96.95 % (1.6e-12), missing where the
  iteration's face holds a bound that x* does not need; the output's least-squares active set
  (`solver._polish`) frees it: 100 %, largest f / f(0) ~1e-30 (docs/bench_solver.md). 2,000
  problems: the warm-start test's program."""
  n = len(problems[0]) // 2
  A, b, lo, hi = make_problems(np.random.default_rng(14), n, "consistent")
  x, info = _cold(solve64, A, b, lo, hi)
  rel = objective(A, b, x) / (0.5 * np.sum(b * b, -1))  # f / f(0), with f* = 0
  ok = rel <= 1e-21  # objective_error <= 1e-9 where f* = 0
  print(f"\nconsistent, condition up to 1e8: {ok.mean():.2%} within 1e-9 (f <= 1e-21 f(0)); "
        f"largest f / f(0) {rel.max():.1e}")
  assert ok.all(), ok.mean()
  assert rel.max() <= 1e-25, rel.max()
  assert np.all(info.converged) and np.all((x >= lo) & (x <= hi))


def test_nearly_consistent_ill_conditioned_problems_are_exact(solve64):
  """The benchmark's ill-conditioned family (experiments/bench_solver.py: singular values down to
  1e-8 of the largest, b = A x_s with x_s a few box widths out, half of them with noise), m = 2..6
  padded to 6 rows: every problem within 1e-9 of the exact optimum's objective. Their optima are
  nearly consistent (f* down to 1e-17 f(0)), so the multipliers that decide the face are of the order
  of sigma_min ||r||, below the rounding of the normal equations' gradient: the dual iteration alone
  left 1.8 % of them outside 1e-9 (objective 1e-18 .. 1e-13 f(0) too high), which the output's
  least-squares active set on a residual in twice the precision (`solver._polish`) decides again.
  2,000 problems: the warm-start test's program."""
  from experiments.bench_solver import make_problems as bench_problems
  rng = np.random.default_rng(0)
  parts = []
  for m in range(2, 7):
    P = bench_problems(rng, 400, m, family="illcond", p_inf=0.0)
    A = np.concatenate([P["A"], np.zeros((400, M_PAD - m, 7))], 1)
    b = np.concatenate([P["b"], np.zeros((400, M_PAD - m))], 1)
    parts.append((A, b, P["lo"], P["hi"]))
  A, b, lo, hi = [np.concatenate(p) for p in zip(*parts)]
  _, f_ref = exact_optimum(A, b, lo, hi)
  x, info = _cold(solve64, A, b, lo, hi)
  err = objective_error(A, b, x, f_ref)
  print(f"\nbenchmark ill-conditioned family: {np.mean(err <= TOL):.2%} within 1e-9, largest error {err.max():.1e}")
  assert np.all(err <= TOL), (np.mean(err <= TOL), err.max())
  assert np.all((x >= lo) & (x <= hi))


def test_residual_in_twice_the_precision():
  """`_linalg.residual2` (Dot2) against exact rational arithmetic: A x - b rounded once, where the plain
  float64 sum of a nearly consistent system is off by up to its own size."""
  from fractions import Fraction
  rng = np.random.default_rng(3)
  A = rng.standard_normal((4, 7, 40)) * 10.0 ** rng.uniform(-3, 3, (1, 7, 40))
  x = rng.standard_normal((7, 40))
  b = np.einsum("ijb,jb->ib", A, x) * (1 + 1e-13 * rng.standard_normal((4, 40)))
  r2 = np.asarray(jax.jit(la.residual2)(A, x, b))
  r1 = np.einsum("ijb,jb->ib", A, x) - b
  exact = np.array([[float(sum(Fraction(A[i, j, k]) * Fraction(x[j, k]) for j in range(7)) - Fraction(b[i, k]))
                     for k in range(40)] for i in range(4)])
  assert np.max(np.abs(r2 - exact) / np.abs(exact)) <= 2.3e-16
  assert np.max(np.abs(r1 - exact) / np.abs(exact)) > 1e-3  # what it is for


def test_gram_schmidt_least_squares_matches_lstsq():
  """`_linalg.lsq_solve` on `row_basis` of the free columns: the least-squares solution of lstsq where
  the free columns are independent (condition up to 1e3), and lstsq's residual on every face (also
  underdetermined ones); a column dependent on earlier free ones to rounding gets 0 (a basic
  solution)."""
  rng = np.random.default_rng(4)
  B, m, n = 64, 5, 7
  A = rng.standard_normal((B, m, n))
  U, _, Vt = np.linalg.svd(A, full_matrices=False)
  A = np.einsum("bik,bk,bkj->bij", U, np.logspace(0, -3, m)[None].repeat(B, 0), Vt)
  A[:, :, 6] = A[:, :, 0] - 2 * A[:, :, 1]  # dependent on columns 0 and 1
  c = rng.standard_normal((B, m))
  free = rng.random((B, n)) < 0.6
  At = np.moveaxis(A, 0, -1).swapaxes(0, 1)  # (n, m, B): the columns
  f = jax.jit(lambda At, free, c: la.lsq_solve(At, la.row_basis(jnp.where(free[:, None], At, 0.0),
                                                                  jnp.ones(c.shape, bool), 1e-14), c))
  v = np.moveaxis(np.asarray(f(At, free.T, c.T)), -1, 0)
  for k in range(B):
    F = np.nonzero(free[k])[0]
    assert np.all(v[k][~free[k]] == 0)
    ref = np.linalg.lstsq(A[k][:, F], c[k], rcond=None)[0]
    r, rr = A[k] @ v[k] - c[k], A[k][:, F] @ ref - c[k]
    assert np.linalg.norm(r) <= np.linalg.norm(rr) + 1e-12 * np.linalg.norm(c[k])
    if np.linalg.matrix_rank(A[k][:, F]) == len(F):  # independent free columns: the unique solution
      assert np.allclose(v[k][F], ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    elif len(F) <= m and free[k][0] and free[k][1]:  # dependent only through column 6: dropped
      assert v[k][6] == 0


def test_free_motion_is_the_pseudo_inverse():
  """No bound active: the least-norm least-squares point A^+ b (the proximal centre is the
  Euclidean least-norm solution), for eps = 0 and the default, to the centre's Tikhonov bias
  (weight `CENTRE_WEIGHT`, 1e-8): also when the task is not reachable and A is rank deficient,
  where the output's projection keeps the component along null(A) at the centre's (without
  it the face solve moved it by rounding, eps_mach ||r|| / eps: 1.1e-4 relative here)."""
  rng = np.random.default_rng(0)
  cases = ((rng.standard_normal((4, 7)), 1e-7),  # redundant, reachable
           (rng.standard_normal((7, 7)) * np.logspace(0, -3, 7), 1e-9),  # unique
           (rng.standard_normal((5, 2)) @ rng.standard_normal((2, 7)), 1e-7))  # singular
  # every case padded with zero rows to 7 x 7 (the same problem: zero rows add nothing to ||A x - b||),
  # so one program serves them all
  pad = lambda A, b: (np.pad(A, ((0, 7 - len(A)), (0, 0))), np.pad(b, (0, 7 - len(b))))
  solve = jax.jit(lambda A, b, lo, hi, eps: qpjax.solve_box_lsq(A, b, lo, hi, eps=eps))
  for A, rtol in cases:
    b = rng.standard_normal(A.shape[0])
    ref = np.linalg.pinv(A, rcond=1e-10) @ b
    for eps in (0.0, solver.DEFAULT_EPS):
      x, info = solve(*pad(A, b), -1e3 * np.ones(7), 1e3 * np.ones(7), eps)
      np.testing.assert_allclose(np.asarray(x), ref, atol=rtol * np.abs(ref).max())
      f_ref = 0.5 * np.sum((A @ ref - b) ** 2)
      assert float(info.objective) <= f_ref + 1e-12 * (f_ref + 0.5 * b @ b)
      assert not info.at_lower.any() and not info.at_upper.any()
  A, b = cases[0][0], rng.standard_normal(4)
  x, info = solve(*pad(A, b), -np.inf * np.ones(7), np.inf * np.ones(7), 0.0)  # infinite bounds
  np.testing.assert_allclose(np.asarray(x), np.linalg.pinv(A) @ b, atol=1e-8)
  assert bool(info.exact) and bool(info.converged)


def test_one_problem_and_batched_paths_agree(problems, solve64):
  """One problem (trailing axes of size 1) and a batch (chunked on the CPU) run the
  same iteration to the same optimum; the same point where the optimum is unique (free
  columns of full rank). The batch is topped up with family problems to the warm-start test's
  batch size (one compilation for both)."""
  A, b, lo, hi, fam, x_ref, f_ref = (v[::20] for v in problems)
  f1 = jax.jit(lambda *a: qpjax.solve_box_lsq(*a))
  k, fill = len(A), len(problems[0]) // 2 - len(A)
  xb, ib = _cold(solve64, *(np.concatenate([v, w[:fill]]) for v, w in zip((A, b, lo, hi), problems[:4])))
  xb, ib = xb[:k], jax.tree.map(lambda v: v[:k], ib)
  x1 = np.stack([np.asarray(f1(A[i], b[i], lo[i], hi[i])[0]) for i in range(len(A))])
  assert np.all(objective_error(A, b, x1, f_ref) <= TOL)
  assert np.all(objective_error(A, b, xb, f_ref) <= TOL)
  free = ~(np.asarray(ib.at_lower) | np.asarray(ib.at_upper))
  unique = np.array([np.linalg.matrix_rank(A[i][:, free[i]], tol=1e-10 * np.abs(A[i]).max())
                     == free[i].sum() for i in range(len(A))])
  assert unique.sum() > len(A) // 3
  err = np.abs(x1 - xb).max(-1) / scale_of(lo, hi, xb)
  assert np.all(err[unique] < 1e-6), err[unique].max()


def test_cpu_and_gpu_stage_schedules_agree(monkeypatch):
  """After the first stage, the CPU runs the stragglers as one loop of `_CHUNK`-sized rounds
  (`solver._straggler_rounds`) and other platforms as one loop per stage over gathered batches: the
  same iterations per problem and the same answers (the second schedule forced on the CPU by a chunk
  of None). Tiny stages and chunks, so that the stragglers take several rounds; several stages in the
  rounds' loop are run by the family tests' staged batches (the real `STAGES`)."""
  monkeypatch.setattr(solver, "STAGES", ((1, 1), (None, 4)))
  monkeypatch.setattr(solver, "_MIN_STAGED", 1)
  monkeypatch.setattr(solver, "_CHUNK", 16)
  A, b, lo, hi, _ = make_families(np.random.default_rng(7), 40)
  solve = lambda n: jax.jit(jax.vmap(qpjax.solve_box_lsq))(A[:n], b[:n], lo[:n], hi[:n])
  # sizes no other test traces (the solver's traces are cached by shape, not by these settings)
  x1, i1 = solve(317)
  monkeypatch.setattr(solver, "_CHUNK", None)
  x2, i2 = solve(318)
  it1, it2 = np.asarray(i1.iterations), np.asarray(i2.iterations)[:317]
  assert it1.max() > 4 and np.mean(it1 > 2) > 0.1  # stragglers reach the later stages
  np.testing.assert_array_equal(it1, it2)
  np.testing.assert_array_equal(np.asarray(i1.converged), np.asarray(i2.converged)[:317])
  np.testing.assert_allclose(np.asarray(x1), np.asarray(x2)[:317], rtol=1e-12,
                             atol=1e-14 * scale_of(lo[:317], hi[:317], np.asarray(x1)).max())


def test_masked_face_solve_one_and_batched():
  """The masked SPD solve (`_linalg.masked_spd_solve`, one unrolled Cholesky) for one problem and
  for a batch (batch-trailing layout) is backward stable and keeps the fixed entries, on nearly
  singular systems too (rank 2, mu = 1e-12)."""
  rng = np.random.default_rng(3)
  for rank in (7, 2):
    G = rng.standard_normal((64, rank, 7)); G /= np.linalg.norm(G, axis=1, keepdims=True)
    H = np.einsum("bki,bkj->bij", G, G)
    fixed = rng.random((64, 7)) < 0.3
    rhs = np.einsum("bki,bk->bi", G, rng.standard_normal((64, rank))); xb = rng.standard_normal((64, 7))
    mu = np.full((64, 7), 1e-12)
    one = jax.jit(la.masked_spd_solve)
    many = jax.jit(lambda *a: jnp.moveaxis(la.masked_spd_solve(
        *[jnp.moveaxis(v, 0, -1) for v in a]), -1, 0))
    xs = np.stack([np.asarray(one(H[i], mu[i], fixed[i], rhs[i], xb[i])) for i in range(64)])
    xm = np.asarray(many(H, mu, fixed, rhs, xb))
    M = np.where(~fixed[:, :, None] & ~fixed[:, None, :], H + 1e-12 * np.eye(7), np.eye(7))
    r = np.where(fixed, xb, rhs - np.einsum("bij,bj->bi", H, np.where(fixed, xb, 0)))
    for x in (xs, xm):  # backward stable: small residual of the masked system
      assert np.abs(np.einsum("bij,bj->bi", M, x) - r).max() < 1e-13 * (1 + np.abs(x).max())
    assert np.all(xs[fixed] == xb[fixed]) and np.all(xm[fixed] == xb[fixed])


@pytest.mark.parametrize("bad", ["nan_A", "inf_b", "nan_lo", "zero_A", "point_box", "inverted"])
def test_bad_input_is_finite_in_box_and_flagged(bad):
  rng = np.random.default_rng(1)
  A = rng.standard_normal((4, 7)); b = rng.standard_normal(4)
  lo = -np.ones(7); hi = np.ones(7); x0 = np.full(7, 0.3)
  if bad == "nan_A": A[1, 2] = np.nan
  if bad == "inf_b": b[0] = np.inf
  if bad == "nan_lo": lo[3] = np.nan
  if bad == "zero_A": A[:] = 0.0
  if bad == "point_box": lo[:] = hi[:] = 0.25
  if bad == "inverted": lo[2], hi[2] = 0.5, -0.5
  x, info = jax.jit(qpjax.solve_box_lsq)(A, b, lo, hi, x0=x0)
  x = np.asarray(x)
  assert np.all(np.isfinite(x))
  flagged = bad in ("nan_A", "inf_b", "nan_lo")
  assert bool(info.nonfinite) == flagged
  lo_ok = np.where(np.isnan(lo), -np.inf, lo); hi_ok = np.maximum(np.where(np.isnan(hi), np.inf, hi), lo_ok)
  assert np.all((x >= lo_ok) & (x <= hi_ok))
  if flagged and bad != "nan_lo":
    assert np.allclose(x, np.clip(x0, lo, hi))  # fallback: the box point nearest x0
  if bad == "zero_A":
    assert np.allclose(x, 0.0)  # any point is optimal; the least-norm one
  if bad == "point_box":
    assert np.allclose(x, 0.25)



def test_jvp_and_grad_match_finite_differences():
  """Implicit differentiation through the final face (custom_jvp of the closed form):
  jvp, grad (reverse mode: the transposed jvp) and jacfwd against central differences,
  away from active-set changes; vmap of grad equals grad."""
  rng = np.random.default_rng(3)
  A = rng.standard_normal((4, 7)); b = 3 * rng.standard_normal(4)
  lo = -0.4 * np.ones(7); hi = 0.5 * np.ones(7)
  x_of = jax.jit(lambda A, b, lo, hi: qpjax.solve_box_lsq(A, b, lo, hi)[0])
  x = np.asarray(x_of(A, b, lo, hi))
  assert np.any((x == lo) | (x == hi))  # some bounds active (the solver returns them exactly)
  primal = (A, b, lo, hi)
  d = tuple(rng.standard_normal(np.shape(v)) for v in primal)
  h = 1e-6
  fd = (np.asarray(x_of(*[v + h * t for v, t in zip(primal, d)]))
        - np.asarray(x_of(*[v - h * t for v, t in zip(primal, d)]))) / (2 * h)
  _, jv = jax.jit(lambda p, t: jax.jvp(x_of, p, t))(primal, d)
  np.testing.assert_allclose(np.asarray(jv), fd, atol=1e-5)
  w = rng.standard_normal(7)
  g = jax.jit(jax.grad(lambda *p: jnp.dot(w, x_of(*p)), argnums=(0, 1, 2, 3)))(*primal)
  assert abs(sum(float(jnp.sum(gi * di)) for gi, di in zip(g, d)) - float(w @ fd)) < 1e-5
  jac_fwd = jax.jit(jax.jacfwd(x_of, argnums=1))  # d x / d b; the box is an argument: one program for both boxes
  jac = jac_fwd(A, b, lo, hi)
  assert jac.shape == (7, 4) and np.all(np.isfinite(np.asarray(jac)))
  gb = jax.vmap(jax.grad(lambda v: jnp.dot(w, x_of(A, v, lo, hi))))(jnp.stack([b, 0.5 * b]))
  np.testing.assert_allclose(np.asarray(gb[0]), np.asarray(g[1]), rtol=1e-9, atol=1e-12)
  # a redundant task in free motion: x = A^+ b, whose derivative is A^+ (the minimiser is
  # not unique; the answer follows the least-norm centre along null(A))
  big = 1e3 * np.ones(7)
  jb = jac_fwd(A, 0.01 * b, -big, big)
  np.testing.assert_allclose(np.asarray(jb), np.linalg.pinv(A), atol=1e-6)
  ja = jax.jit(jax.jacrev(x_of, argnums=1))(A, 0.01 * b, -big, big)
  np.testing.assert_allclose(np.asarray(ja), np.linalg.pinv(A), atol=1e-6)


def test_invalid_arguments_raise():
  with pytest.raises(ValueError, match="A must be"):
    qpjax.solve_box_lsq(np.ones(3), np.ones(3), -1, 1)
  with pytest.raises(ValueError, match="b must be"):
    qpjax.solve_box_lsq(np.ones((2, 3)), np.ones(3), -1, 1)
  with pytest.raises(ValueError, match="eps"):
    qpjax.solve_box_lsq(np.ones((2, 3)), np.ones(2), -1, 1, eps=-1.0)
  with pytest.raises(qpjax.QpjaxError, match="damping="):  # eps is not a damping
    qpjax.solve_box_lsq(np.ones((2, 3)), np.ones(2), -1, 1, eps=1e-6)
  with pytest.raises(qpjax.QpjaxError, match="damping"):
    qpjax.solve_box_lsq(np.ones((2, 3)), np.ones(2), -1, 1, damping=-1.0)


def test_gpu_program_traced_on_the_cpu(monkeypatch):
  """The GPU's batch program (`solver._gpu_staged`: `GPU_TRIP` iterations per loop trip, no materialisation
  barriers, `row_basis` unrolled), traced and run on the CPU in place of the CPU's: the iteration cap holds
  inside a trip (each iteration masked by its own test), and every problem below it is converged, in the box
  and within TOL of the exact optimum, as with the CPU's program. One stage (a batch below `_MIN_STAGED`): the
  stages' gathered rounds are test_cpu_and_gpu_stage_schedules_agree's."""
  assert solver.GPU_TRIP == 2  # the cap of 7 below is inside a trip
  A, b, lo, hi, _ = make_families(np.random.default_rng(11), 40)
  _, f_ref = exact_optimum(A, b, lo, hi)
  # sizes no other test traces (the solver's traces are cached by shape, not by these settings)
  lower = lambda n: jax.jit(jax.vmap(lambda *a: qpjax.solve_box_lsq(*a, iters=7))).lower(
      A[:n], b[:n], lo[:n], hi[:n])
  cpu = jax.default_backend() == "cpu"  # on a GPU both programs are the GPU's
  assert lower(319).as_text().count("optimization_barrier") > (10 if cpu else -1)  # the CPU's program
  monkeypatch.setattr(solver, "_cpu_staged", solver._gpu_staged)
  low = lower(320)
  assert low.as_text().count("optimization_barrier") == 0  # the GPU's
  # the CPU compiles the GPU's large fused kernels slowly; unoptimised, the program is the same
  x, info = low.compile({"xla_backend_optimization_level": 0})(A, b, lo, hi)
  x, it, conv = np.asarray(x), np.asarray(info.iterations), np.asarray(info.converged)
  assert it.max() == 7 and np.sum(it == 7) > 0 and np.mean(conv) > 0.8
  assert np.all(conv | (it == 7)) and np.all((x >= lo) & (x <= hi))
  assert np.max(objective_error(A, b, x, f_ref)[conv]) <= TOL


def test_unconverged_answer_is_never_worse_than_the_fallback_point():
  """An answer the iteration did not certify (here: a cap of one iteration) is never worse, by the objective,
  than the fallback point clip(x0, lo, hi) (`SolveInfo.converged`); where the point is better it is the answer,
  with its bounds reported and its derivative (that of the clip)."""
  rng = np.random.default_rng(5)
  A, b, lo, hi, _ = make_families(rng, 16)
  x0 = rng.uniform(-1, 1, lo.shape) * (hi - lo) + 0.5 * (lo + hi)  # some inside the box, some outside
  t = [rng.standard_normal(lo.shape) for _ in range(3)]

  def one(A, b, lo, hi, x0, *t):
    return jax.jvp(lambda lo, hi, x0: qpjax.solve_box_lsq(A, b, lo, hi, x0=x0, iters=1), (lo, hi, x0), tuple(t))

  (x, info), (dx, _) = jax.jit(jax.vmap(one))(A, b, lo, hi, x0, *t)
  x, dx, conv = np.asarray(x), np.asarray(dx), np.asarray(info.converged)
  xf = np.clip(x0, lo, hi)
  f, ff = objective(A, b, x), objective(A, b, xf)
  assert np.all((x >= lo) & (x <= hi))
  assert np.all(conv | (f <= ff * (1 + 1e-12) + 1e-300))
  back = ~conv & np.all(x == xf, axis=1)
  assert 0 < back.sum() < (~conv).sum()  # the rule acts, and not on every unconverged problem
  np.testing.assert_array_equal(np.asarray(info.at_lower)[back], (x <= lo)[back])
  np.testing.assert_array_equal(np.asarray(info.at_upper)[back], ((x >= hi) & (x > lo))[back])
  d_clip = np.where(x0 < lo, t[0], np.where(x0 > hi, t[1], t[2]))
  kink = (lo == hi) | (x0 == lo) | (x0 == hi)  # the clip's derivative is one-sided there
  sel = back[:, None] & ~kink
  np.testing.assert_allclose(dx[sel], d_clip[sel], rtol=0, atol=1e-12)
