"""The rows section of experiments/bench_solver.py (issue #19 item 1): its problems are feasible by
construction, qpjax.solve_lsq solves them (certified duality gap) and agrees with daqp at tight
tolerance, the qpax peer runs on the same problems, and the section's flags are checked."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpjax
from experiments import bench_solver as bs
from qpjax.errors import QpjaxError
from tests.test_rows import certified_gap

COUNT, M, P = 24, 4, 16


@pytest.fixture(scope="module")
def problems():
  return bs.make_row_problems(np.random.default_rng(3), COUNT, M, P)


def test_row_problems_feasible(problems):
  """x_f lies in the box and satisfies every row (slack >= 0, some rows tight at x_f)."""
  lo, hi, G, g, xf = (problems[k] for k in ("lo", "hi", "G", "g", "x_f"))
  assert problems["A"].shape == (COUNT, M, 7) and G.shape == (COUNT, P, 7) and g.shape == (COUNT, P)
  assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
  assert np.all(xf >= lo) and np.all(xf <= hi)
  slack = g - np.einsum("bij,bj->bi", G, xf)
  assert np.all(slack >= -1e-12 * np.abs(g).max())
  assert np.mean(np.abs(slack) <= 1e-12 * np.abs(g).max()) > 0.1


def test_qpjax_kkt_and_daqp_agree(problems):
  """qpjax: converged, no row relaxed, feasible, certified gap <= 1e-9 (f + 1e-3 f(0)); the daqp
  reference (primal_tol 1e-12) is optimal and agrees in x and objective; rows are active."""
  pytest.importorskip("daqp")
  d = bs.ROWS_DAMPING
  f = jax.jit(jax.vmap(lambda A, b, lo, hi, G, g: qpjax.solve_lsq(A, b, lo, hi, G=G, g=g, damping=d)))
  x, info = f(*[jnp.asarray(problems[k]) for k in bs.ROWS_KEYS])
  x = np.asarray(x)
  assert bool(jnp.all(info.converged)) and not bool(jnp.any(info.relaxed))
  for i in range(COUNT):
    A, b, lo, hi, G, g = (problems[k][i] for k in bs.ROWS_KEYS)
    nu = np.maximum(np.asarray(info.multipliers[i]), 0.0)
    r = A @ x[i] - b
    fx = 0.5 * r @ r + 0.5 * d * np.sum(A * A) * x[i] @ x[i]
    gap = certified_gap(A, b, lo, hi, G, g + np.maximum(G @ x[i] - g, 0), x[i], nu, damping=d)
    assert gap <= 1e-9 * (fx + 1e-3 * 0.5 * b @ b), (i, gap, fx)
  x_ref, flags = bs.row_reference(problems)
  assert np.all(flags == 1)
  e = bs.row_errors(problems, x, x_ref)
  assert e["x"].max() <= 1e-6 and e["objective"].max() <= 1e-8 and e["violation"].max() <= 1e-12, \
      {k: v.max() for k, v in e.items()}
  s = bs._summary(e)
  assert s["ok"] == 1.0 and s["problems"] == COUNT
  assert np.mean(np.asarray(info.active).any(1)) >= 0.5  # the rows matter


def test_qpax_peer_same_problems(problems):
  """qpax on the same problems (box and rows stacked): finite, in the box, feasible to 1e-4, its
  median objective near the reference's."""
  pytest.importorskip("daqp")
  pytest.importorskip("qpax")
  kind, fp = bs._row_peer_solvers()["qpax (IPM, vmap)"]
  x = np.asarray(fp(*[jnp.asarray(problems[k]) for k in bs.ROWS_KEYS]))
  assert x.shape == (COUNT, 7) and np.all(np.isfinite(x))
  e = bs.row_errors(problems, x, bs.row_reference(problems)[0])
  assert e["violation"].max() <= 1e-4 and np.median(e["objective"]) <= 1e-2, {k: v.max() for k, v in e.items()}


def test_rows_flags():
  """--rows: default (4, 16), '' skips, > 16 or < 1 a QpjaxError naming the flag."""
  assert bs.parse_args([]).rows == (4, 16)
  assert bs.parse_args(["--rows", ""]).rows == ()
  assert bs.parse_args(["--rows", "8", "--rows-sizes", "64,256"]).rows_sizes == (64, 256)
  with pytest.raises(QpjaxError, match="--rows must be <= 16"):
    bs.parse_args(["--rows", "4,17"])
  with pytest.raises(QpjaxError, match="--rows must be >= 1"):
    bs.parse_args(["--rows", "0"])
  with pytest.raises(QpjaxError, match="--rows-acc must be >= 1"):
    bs.parse_args(["--rows-acc", "0"])
