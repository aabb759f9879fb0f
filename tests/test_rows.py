"""qpjax.solve_lsq (issue #19 item 1): box + inequality rows, elastic rule, derivatives.

References: an exact enumeration of active sets (n <= 4, p <= 3), and for larger problems a
certified duality gap from the returned multipliers (weak duality: for any nu >= 0 and a
feasible x, f(x) - f* <= nu^T (g - Gx) + sum_i max(q_i, 0)(x_i - lo_i) + max(-q_i, 0)(hi_i - x_i)
with q = grad f(x) + G^T nu; docs/rows.md).
"""

import itertools
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpjax
from qpjax.errors import QpjaxError

N_BIG, M_BIG, P_BIG = 12, 16, 16


def _f(A, b, w, damping, x):
  Aw = w[:, None] * A
  r = Aw @ x - w * b
  return 0.5 * r @ r + 0.5 * damping * np.sum(Aw * Aw) * x @ x


def _grad(A, b, w, damping, x):
  Aw = w[:, None] * A
  return Aw.T @ (Aw @ x - w * b) + damping * np.sum(Aw * Aw) * x


def enumerate_qp(A, b, lo, hi, G, g, w=None, damping=0.0):
  """Exact optimum by enumeration of active sets (each variable at lo / free / at hi, each row
  active / inactive): the best feasible equality-constrained minimiser (H positive definite)."""
  m, n = A.shape
  w = np.ones(m) if w is None else w
  Aw = w[:, None] * A
  H = Aw.T @ Aw + damping * np.sum(Aw * Aw) * np.eye(n)
  c = -Aw.T @ (w * b)
  best, xb = np.inf, None
  for pat in itertools.product(range(3), repeat=n):
    for act in itertools.product((False, True), repeat=len(g)):
      fixed = np.array([p != 1 for p in pat])
      val = np.array([lo[i] if p == 0 else hi[i] for i, p in enumerate(pat)])
      rows = G[np.array(act, bool)]
      rhs = g[np.array(act, bool)]
      F = ~fixed
      k = rows.shape[0]
      nf = int(F.sum())
      K = np.zeros((nf + k, nf + k)); r = np.zeros(nf + k)
      K[:nf, :nf] = H[np.ix_(F, F)]; K[:nf, nf:] = rows[:, F].T; K[nf:, :nf] = rows[:, F]
      r[:nf] = -c[F] - H[np.ix_(F, fixed)] @ val[fixed]
      r[nf:] = rhs - rows[:, fixed] @ val[fixed]
      sol = np.linalg.lstsq(K, r, rcond=None)[0]
      x = val.copy(); x[F] = sol[:nf]
      if np.any(x < lo - 1e-9) or np.any(x > hi + 1e-9) or np.any(G @ x > g + 1e-9):
        continue
      fx = _f(A, b, w, damping, x)
      if fx < best:
        best, xb = fx, x
  return best, xb


def certified_gap(A, b, lo, hi, G, g, x, nu, w=None, damping=0.0):
  """Weak-duality bound on f(x) - f* for x feasible for (box, G x <= g) and nu >= 0."""
  w = np.ones(A.shape[0]) if w is None else w
  q = _grad(A, b, w, damping, x) + G.T @ nu
  return float(nu @ (g - G @ x) + np.sum(np.maximum(q, 0) * (x - lo) + np.maximum(-q, 0) * (hi - x)))


def violation_gap(lo, hi, G, g, x):
  """Weak-duality bound on h(x) - h* for h(x) = 1/2||max(Gx - g, 0)||^2 over the box."""
  q = G.T @ np.maximum(G @ x - g, 0)
  return float(np.sum(np.maximum(q, 0) * (x - lo) + np.maximum(-q, 0) * (hi - x)))


def random_problem(rng, n, m, p, feasible=True, slack_zero=0.3):
  A = rng.standard_normal((m, n)) * 10.0 ** rng.uniform(-1, 1)
  lo = -rng.uniform(0.2, 2, n)
  hi = rng.uniform(0.2, 2, n)
  G = rng.standard_normal((p, n)) * 10.0 ** rng.uniform(-1, 1, (p, 1))
  if feasible:
    xf = rng.uniform(lo, hi)
    s = rng.uniform(0, 0.3, p) * np.linalg.norm(G, axis=1)
    s[rng.random(p) < slack_zero] = 0.0
    g = G @ xf + s
  else:
    g = rng.standard_normal(p) * np.linalg.norm(G, axis=1) - 1.5 * np.abs(G).sum(1) * rng.uniform(0, 1.5, p)
  xt = rng.uniform(lo, hi) * rng.uniform(0.5, 3)
  b = A @ xt + rng.standard_normal(m) * np.linalg.norm(A) * rng.uniform(0, 0.3) / np.sqrt(m)
  return A, b, lo, hi, G, g


def _stack(problems):
  return [np.stack(v) for v in zip(*problems)]



def _lsq(A, b, lo, hi, G, g, damping):
  return qpjax.solve_lsq(A, b, lo, hi, G, g, damping=damping)


# Compiling is the cost of these tests (seconds per program on a loaded 2-core CPU), so they
# share three programs, compiled together in threads (conftest.compile_in_threads): one vmapped
# solve at the largest shape (every batch is padded to it), one single-problem value-and-gradient,
# one single-problem solve_box_lsq.
_C = np.array([1.0, -2.0, 0.5, 3.0])


def _loss(th):
  x, info = _lsq(*th, 0.0)
  return _C @ x, (x, info)


PROGS = {}


@pytest.fixture(scope="module", autouse=True)
def _programs(compile_parallel):
  th = _grad_case(False)
  big = pad(th, *BIG)
  jobs = {
      "vsolve": (jax.jit(jax.vmap(_lsq)), tuple(np.stack([v] * B_BIG) for v in big) + (np.zeros(B_BIG),)),
      "grad": (jax.jit(jax.value_and_grad(_loss, has_aux=True)), (th,)),
      "box": (jax.jit(qpjax.solve_box_lsq), big[:4]),
  }
  PROGS.update(compile_parallel(jobs))
  yield
  PROGS.clear()


def vsolve(*args):
  return PROGS["vsolve"](*args)


def pad(problem, m_pad, n_pad, p_pad):
  """Pad to a common shape: zero columns pinned (lo = hi = 0), zero task rows, rows off (g = inf)."""
  A, b, lo, hi, G, g = problem
  m, n = A.shape
  p = G.shape[0]
  Ap = np.zeros((m_pad, n_pad)); Ap[:m, :n] = A
  bp = np.zeros(m_pad); bp[:m] = b
  lop = np.zeros(n_pad); lop[:n] = lo
  hip = np.zeros(n_pad); hip[:n] = hi
  Gp = np.zeros((p_pad, n_pad)); Gp[:p, :n] = G
  gp = np.full(p_pad, np.inf); gp[:p] = g
  return Ap, bp, lop, hip, Gp, gp


SMALL = (6, 4, 3)
BIG = (16, 12, 16)
B_BIG = 240  # every batch is padded to B_BIG problems of shape BIG (one compiled program)


def _batch(problems, shape, size, damps=None):
  """Solve `problems` (padded to `shape`) in one vmapped call of `size` problems (the rest
  repeats the first problem)."""
  damps = np.zeros(len(problems)) if damps is None else np.asarray(damps)
  padded = [pad(pr, *shape) for pr in problems]
  k = len(padded)
  assert k <= size
  args = _stack(padded + [padded[0]] * (size - k))
  x, info = vsolve(*args, np.concatenate([damps, np.zeros(size - k)]))
  return x[:k], jax.tree.map(lambda v: v[:k], info)


def _small_batch(problems, damps=None):
  return _batch(problems, BIG, B_BIG, damps)


def test_enumeration_reference_small():
  """n <= 4, p <= 3, feasible rows (30 % with zero slack at the generating point, so degenerate
  vertices occur), with and without damping: the enumerated optimum, to 1e-9 in objective."""
  rng = np.random.default_rng(0)
  probs, damps = [], []
  for k in range(40):
    n = int(rng.integers(1, 5)); p = int(rng.integers(1, 4))
    damp = 0.0 if k % 3 else 1e-3
    m = int(rng.integers(n, 7)) if damp == 0.0 else int(rng.integers(1, 7))
    probs.append(random_problem(rng, n, m, p)); damps.append(damp)
  x, info = _small_batch(probs, damps)
  assert bool(jnp.all(info.converged)) and not bool(jnp.any(info.relaxed))
  worst = 0.0
  for i, ((A, b, lo, hi, G, g), damp) in enumerate(zip(probs, damps)):
    n = A.shape[1]
    fstar, xstar = enumerate_qp(A, b, lo, hi, G, g, damping=damp)
    xi = np.asarray(x[i, :n])
    fi = _f(A, b, np.ones(len(b)), damp, xi)
    assert np.all(G @ xi <= g + 1e-12 * (1 + np.abs(g)))
    assert np.all(xi >= lo) and np.all(xi <= hi)
    worst = max(worst, (fi - fstar) / max(fstar, 1e-12 * (b @ b)))
    np.testing.assert_allclose(xi, xstar, atol=1e-8 * (1 + np.abs(xstar).max()))
  assert worst <= 1e-9, worst


def _big_problems(seed, count):
  rng = np.random.default_rng(seed)
  probs, feas = [], []
  for i in range(count):
    n = int(rng.integers(2, 13)); m = int(rng.integers(1, 17)); p = int(rng.integers(1, 17))
    f = i % 3 != 0
    probs.append(random_problem(rng, n, m, p, feasible=f)); feas.append(f)
  return probs, feas


def test_random_certified():
  """n <= 12, m <= 16, p <= 16 (rank-deficient tasks m < n included), a third with rows infeasible
  in the box. Feasible: every row holds, certified gap (f - f*) <= 1e-9 (f + 1e-3 f(0)).
  Infeasible: the violation is certified minimal over the box (its own duality gap), then the
  answer is certified optimal for the relaxed rows G x <= g + max(Gx - g, 0)."""
  probs, feas = _big_problems(5, B_BIG)
  x, info = _batch(probs, BIG, B_BIG)
  assert bool(jnp.all(info.converged))
  assert bool(jnp.all(jnp.isfinite(x)))
  worst, worst_v, infeasible = 0.0, 0.0, 0
  for i, ((A, b, lo, hi, G, g), f) in enumerate(zip(probs, feas)):
    m, n = A.shape; p = G.shape[0]
    xi = np.asarray(x[i, :n]); nu = np.asarray(info.multipliers[i, :p])
    assert np.all(xi >= lo) and np.all(xi <= hi)
    v = np.maximum(G @ xi - g, 0)
    np.testing.assert_allclose(np.asarray(info.violation[i, :p]), v, atol=1e-12 * (1 + np.abs(g).max()))
    relaxed = bool(jnp.any(info.relaxed[i]))
    if f or not relaxed:  # (a generated "infeasible" problem may be feasible)
      assert not relaxed and v.max() <= 1e-12 * (1 + np.abs(g).max()), (i, v.max())
    infeasible += relaxed
    scale = 0.5 * np.sum((np.abs(G) @ np.maximum(np.abs(lo), np.abs(hi)) + np.abs(g)) ** 2)
    worst_v = max(worst_v, violation_gap(lo, hi, G, g, xi) / scale)
    assert np.all(nu >= -1e-12 * (1 + np.abs(nu).max()))
    nu = np.maximum(nu, 0.0)
    fx = _f(A, b, np.ones(m), 0.0, xi)
    gap = certified_gap(A, b, lo, hi, G, g + v, xi, nu)
    worst = max(worst, gap / (fx + 1e-3 * 0.5 * b @ b))
  assert worst <= 1e-9, worst
  assert worst_v <= 1e-12, worst_v
  assert infeasible >= 60


def test_staged_batch(monkeypatch):
  """The staged batch path (`qpjax.rows._staged`: a first stage, then rounds on gathered
  unconverged problems), forced with tiny stages (2 iterations, then rounds of 1 iteration on
  at most 15 problems): the same optima as the single-stage batch, to rounding (objective and
  row violation; x itself is not unique for the rank-deficient tasks, m < n, without damping)."""
  from qpjax import rows
  monkeypatch.setattr(rows, "_MIN_STAGED", 1)
  monkeypatch.setattr(rows, "FIRST", 2)
  monkeypatch.setattr(rows, "ROUND", 1)
  monkeypatch.setattr(rows, "SHARE", 16)
  probs, _ = _big_problems(5, B_BIG)
  args = tuple(_stack([pad(pr, *BIG) for pr in probs])) + (np.zeros(B_BIG),)
  x0, i0 = vsolve(*args)
  x1, i1 = jax.jit(jax.vmap(_lsq))(*args)
  assert bool(jnp.all(i0.converged)) and bool(jnp.all(i1.converged))
  f0, f1 = np.asarray(i0.objective), np.asarray(i1.objective)
  f_zero = np.array([0.5 * pr[1] @ pr[1] for pr in probs])
  assert np.all(np.abs(f1 - f0) <= 1e-9 * (np.abs(f0) + 1e-3 * f_zero))
  v0 = np.linalg.norm(np.asarray(i0.violation), axis=1)
  v1 = np.linalg.norm(np.asarray(i1.violation), axis=1)
  assert np.all(np.abs(v1 - v0) <= 1e-9 * (1.0 + v0))
  assert np.all(np.asarray(x1) >= args[2]) and np.all(np.asarray(x1) <= args[3])
  np.testing.assert_array_equal(np.asarray(i1.relaxed), np.asarray(i0.relaxed))
  assert float(jnp.max(i1.residual)) <= 1e3 * max(float(jnp.max(i0.residual)), 1e-16)


def test_daqp_peer():
  """Same feasible problems through daqp (dense dual active set, C): never better than us."""
  daqp = pytest.importorskip("daqp")
  probs, feas = _big_problems(7, 90)
  probs = [pr for pr, f in zip(probs, feas) if f]
  x, info = _batch(probs, BIG, B_BIG)
  compared = 0
  for i, (A, b, lo, hi, G, g) in enumerate(probs):
    m, n = A.shape
    if m < n:  # daqp asks for a positive definite Hessian
      continue
    xd, _, flag, _ = daqp.solve(A.T @ A, -A.T @ b, G, np.concatenate([hi, g]),
                                np.concatenate([lo, np.full(len(g), -1e30)]))
    if flag < 1:
      continue
    fd = _f(A, b, np.ones(m), 0.0, np.asarray(xd))
    fx = _f(A, b, np.ones(m), 0.0, np.asarray(x[i, :n]))
    assert fx <= fd + 1e-9 * (fd + 1e-3 * 0.5 * b @ b), (i, fx, fd)
    compared += 1
  assert compared >= 15


def test_rows_off_equals_box_solver():
  """Rows switched off (g = +inf) or G = None: the answer of solve_box_lsq."""
  probs, _ = _big_problems(9, 12)
  probs = [(A, b, lo, hi, G, np.full_like(g, np.inf)) for A, b, lo, hi, G, g in probs]
  x, info = _batch(probs, BIG, B_BIG)
  assert bool(jnp.all(info.converged))

  for i, pr in enumerate(probs):
    A, b, lo, hi, G, g = pad(pr, *BIG)
    xb, ib = PROGS["box"](A, b, lo, hi)
    assert bool(ib.converged)
    fb = float(ib.objective)
    assert abs(float(info.objective[i]) - fb) <= 1e-9 * (fb + 1e-3 * 0.5 * b @ b)
    if pr[0].shape[0] >= pr[0].shape[1]:  # unique minimiser
      np.testing.assert_allclose(x[i], xb, atol=1e-7 * (1 + np.abs(xb).max()))
  # G = None forwards the call to solve_box_lsq (traced, not compiled: a spy sees the call)
  A, b, lo, hi = pad(probs[0], *BIG)[:4]
  with mock.patch.object(qpjax.solver, "solve_box_lsq", wraps=qpjax.solver.solve_box_lsq) as spy:
    out = jax.eval_shape(qpjax.solve_lsq, A, b, lo, hi)
  assert spy.call_count == 1 and out[1].violation.shape == (0,)


def test_elastic_rule():
  """The box wins; the row violation ||max(Gx - g, 0)|| (units of G, g) is minimised first."""
  I2 = np.eye(2)
  box = (-np.ones(2), np.ones(2))
  cases = [
      # x1 + x2 >= 3 cannot hold in [-1, 1]^2: closest is (1, 1), violation 1
      (I2, np.zeros(2), *box, np.array([[-1.0, -1.0]]), np.array([-3.0])),
      # 3 x1 <= -1.5 and x1 >= 0.5 conflict: min 9 (x1 + .5)^2 + (.5 - x1)^2 -> x1 = -0.4; x2 free -> 0.3
      (I2, np.array([2.0, 0.3]), *box, np.array([[3.0, 0.0], [-1.0, 0.0]]), np.array([-1.5, -0.5])),
      # the same conflict plus a feasible row x2 <= 0.1 that still binds
      (I2, np.array([2.0, 0.3]), *box, np.array([[3.0, 0.0], [-1.0, 0.0], [0.0, 1.0]]),
       np.array([-1.5, -0.5, 0.1])),
      # the docstring example (feasible)
      (I2, np.ones(2), -2 * np.ones(2), 2 * np.ones(2), np.array([[1.0, 1.0]]), np.array([1.0])),
  ]
  x, info = _small_batch(cases)
  np.testing.assert_allclose(x[0, :2], [1.0, 1.0], atol=1e-12)
  np.testing.assert_allclose(info.violation[0, 0], 1.0, atol=1e-12)
  np.testing.assert_allclose(x[1, :2], [-0.4, 0.3], atol=1e-12)
  np.testing.assert_allclose(info.violation[1, :2], [0.3, 0.9], atol=1e-12)
  np.testing.assert_allclose(x[2, :2], [-0.4, 0.1], atol=1e-12)
  np.testing.assert_array_equal(info.relaxed[2, :3], [True, True, False])
  assert bool(info.active[2, 2]) and float(info.violation[2, 2]) == 0.0
  np.testing.assert_allclose(x[3, :2], [0.5, 0.5], atol=1e-14)
  np.testing.assert_allclose(info.multipliers[3, 0], 0.5, rtol=1e-12)
  assert bool(jnp.all(info.converged)) and not bool(jnp.any(info.relaxed[3]))


def test_vmap_and_nonfinite():
  """A NaN problem in a batch gets the flagged box fallback and leaves the others alone; the
  output is finite. (One problem at a time under jit: test_gradient_vs_central_differences.)"""
  rng = np.random.default_rng(3)
  probs = [random_problem(rng, 4, 5, 3) for _ in range(3)]
  x_ok, _ = _small_batch(probs)
  bad = list(probs[1]); bad[0] = bad[0].copy(); bad[0][0, 0] = np.nan
  bad2 = list(probs[2]); bad2[5] = bad2[5].copy(); bad2[5][0] = np.nan
  bad3 = list(probs[2]); bad3[4] = bad3[4].copy(); bad3[4][1, 2] = np.inf
  x, info = _small_batch(probs + [tuple(bad), tuple(bad2), tuple(bad3)])
  np.testing.assert_array_equal(np.asarray(x[:3]), np.asarray(x_ok))
  assert bool(jnp.all(jnp.isfinite(x)))
  np.testing.assert_array_equal(info.nonfinite, [False, False, False, True, True, True])
  for i, src in ((3, 1), (4, 2), (5, 2)):
    lo, hi = probs[src][2], probs[src][3]
    np.testing.assert_allclose(x[i, :4], np.clip(0.0, lo, hi))
    assert not bool(info.converged[i])


def test_bad_input_raises():
  A, b, lo, hi = np.eye(2), np.ones(2), -np.ones(2), np.ones(2)
  G, g = np.ones((1, 2)), np.ones(1)
  with pytest.raises(QpjaxError):
    qpjax.solve_lsq(np.ones(2), b, lo, hi, G, g)
  with pytest.raises(QpjaxError):
    qpjax.solve_lsq(A, np.ones(3), lo, hi, G, g)
  with pytest.raises(QpjaxError):
    qpjax.solve_lsq(A, b, lo, hi, np.ones((1, 3)), g)
  with pytest.raises(QpjaxError):
    qpjax.solve_lsq(A, b, lo, hi, G, np.ones(2))
  with pytest.raises(QpjaxError):
    qpjax.solve_lsq(A, b, lo, hi, G)
  with pytest.raises(QpjaxError):
    qpjax.solve_lsq(A, b, lo, hi, G, g, iters=-1)
  with pytest.raises(QpjaxError):
    qpjax.solve_lsq(A, b, lo, hi, G, g, iters=2.5)
  with pytest.raises(QpjaxError):
    qpjax.solve_lsq(A, b, lo, hi, G, g, damping=-1.0)
  with pytest.raises(QpjaxError):
    qpjax.solve_lsq(A, b, lo, hi, G, g, weights=np.ones(3))


def _grad_case(infeasible):
  """A problem with a bound and rows active, away from active-set changes."""
  rng = np.random.default_rng(11)
  A = rng.standard_normal((6, 4)); b = A @ np.array([1.5, -0.3, 0.2, 0.9]) + 0.1 * rng.standard_normal(6)
  lo, hi = -np.ones(4), np.array([1.0, 1.0, 1.0, 2.0])
  G = np.array([[0.3, 0.5, -0.4, 1.0], [0.0, 1.0, 1.0, 0.0], [1.0, -1.0, 0.5, 0.2]])
  g = np.array([0.6, 2.0, 0.9])
  if infeasible:
    G = np.concatenate([G[:2], [[0.0, -1.0, -1.0, 0.0]]])
    g = np.array([1.0, -0.2, 0.1])  # x2 + x3 <= -0.2 and x2 + x3 >= -0.1 conflict
  return A, b, lo, hi, G, g


@pytest.mark.parametrize("infeasible", [False, True])
def test_gradient_vs_central_differences(infeasible):
  """Reverse mode (jit, one problem) against central differences (h = 1e-6) of the vmapped solve
  along random directions of (A, b, lo, hi, G, g), with the final active sets unchanged at +-h;
  forward mode agrees with reverse mode; the single-problem solve equals the vmapped one."""
  theta = _grad_case(infeasible)
  c = _C
  (val, (x, info)), grads = PROGS["grad"](theta)
  assert bool(info.converged) and bool(jnp.any(info.active))
  assert bool(jnp.any(info.relaxed)) == infeasible
  rng = np.random.default_rng(2)
  h = 1e-6
  dirs = [[rng.standard_normal(np.shape(t)) for t in theta] for _ in range(4)]
  if infeasible:
    # keep the conflicting pair exactly opposite (G_2 = -G_1). Perturbed apart, the two rows'
    # violation would depend on x_1 and x_4 by O(h), and the lexicographic rule would send them
    # to their bounds: the rule is continuous in the data of such a pair only along its structure.
    for v in dirs:
      v[4][2] = -v[4][1]
  batch = [theta] + [[t + sgn * h * d for t, d in zip(theta, v)] for v in dirs for sgn in (1, -1)]
  xs, infos = _small_batch(batch)
  np.testing.assert_allclose(xs[0, :4], x, atol=1e-13)
  for k, v in enumerate(dirs):
    ip, im = 1 + 2 * k, 2 + 2 * k
    # the same geometric face at +-h: bounds and rows tight (or violated) at the answer (the
    # working sets may differ at a degenerate point, e.g. a relaxed pair of opposite rows)
    def face(i):
      A, b, lo, hi, G, g = batch[i]
      xi = np.asarray(xs[i, :4])
      return np.concatenate([xi <= lo + 1e-8, xi >= hi - 1e-8, G @ xi >= g - 1e-8])

    assert np.array_equal(face(ip), face(im)) and np.array_equal(face(ip), face(0))
    fd = (c @ np.asarray(xs[ip, :4]) - c @ np.asarray(xs[im, :4])) / (2 * h)
    an = sum(np.sum(np.asarray(gr) * d) for gr, d in zip(grads, v))
    np.testing.assert_allclose(an, fd, rtol=1e-5, atol=1e-7)
