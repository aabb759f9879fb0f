"""solve_box_lsq against an exact enumeration reference, and its guarantees."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpjax
from tests._problems import FAMILIES, exact_reference, make_problems, scale_of

PER_FAMILY = 1700  # 6 families -> 10,200 problems


@pytest.fixture(scope="module")
def problems():
  rng = np.random.default_rng(20070101)
  parts = [make_problems(rng, PER_FAMILY, fam) for fam in FAMILIES]
  A, b, lo, hi = [np.concatenate(p) for p in zip(*parts)]
  fam = np.repeat(np.arange(len(FAMILIES)), PER_FAMILY)
  return A, b, lo, hi, fam


@pytest.fixture(scope="module")
def solve64():
  return jax.jit(jax.vmap(lambda A, b, lo, hi: qpjax.solve_box_lsq(A, b, lo, hi)))


@pytest.fixture(scope="module")
def solved(problems, solve64):
  A, b, lo, hi, _ = problems
  x, info = solve64(A, b, lo, hi)
  return np.asarray(x), jax.tree.map(np.asarray, info)


def test_exact_on_ten_thousand_problems(problems, solved):
  A, b, lo, hi, fam = problems
  x, info = solved
  scale = scale_of(lo, hi, x)
  ok = info.residual < 1e-9 * scale
  rate = ok.mean()
  per_family = {f: float(ok[fam == k].mean()) for k, f in enumerate(FAMILIES)}
  print(f"\nfloat64 exact rate at iters={qpjax.solver.DEFAULT_ITERS}: {rate:.5f} {per_family}")
  assert len(x) >= 10_000
  assert rate >= 0.9999, per_family
  assert np.all(np.isfinite(x))
  assert np.all((x >= lo) & (x <= hi))


def test_agrees_with_enumeration(problems, solved):
  A, b, lo, hi, _ = problems
  x, info = solved
  sub = slice(0, None, 5)  # ~2000 problems across all families
  x_ref, res_ref = exact_reference(A[sub], b[sub], lo[sub], hi[sub])
  scale = scale_of(lo[sub], hi[sub], x_ref)
  assert np.all(res_ref < 1e-9 * scale)  # the reference itself is exact
  # The solution is unique (eps > 0); compare in the metric of the objective.
  err = np.abs(x[sub] - x_ref).max(-1) / scale
  assert np.quantile(err, 0.999) < 1e-6
  # KKT signs at the reported active set.
  al, au = info.at_lower[sub], info.at_upper[sub]
  assert np.all(np.abs(x[sub][al] - lo[sub][al]) <= 1e-12 * np.broadcast_to(scale[:, None], al.shape)[al])
  assert np.all(np.abs(x[sub][au] - hi[sub][au]) <= 1e-12 * np.broadcast_to(scale[:, None], au.shape)[au])


def test_float32_accuracy(problems):
  A, b, lo, hi, _ = problems
  sl = slice(0, None, 4)
  f = jax.jit(jax.vmap(lambda A, b, lo, hi: qpjax.solve_box_lsq(A, b, lo, hi)))
  x, info = f(*(jnp.asarray(v, jnp.float32) for v in (A[sl], b[sl], lo[sl], hi[sl])))
  x = np.asarray(x, np.float64)
  lo32, hi32 = np.float32(lo[sl]), np.float32(hi[sl])
  assert x.dtype == np.float64 and np.all(np.isfinite(x))
  assert np.all((x >= lo32) & (x <= hi32))
  # The residual of the float32 answer, evaluated in float64 on the float32-rounded data.
  d32 = [np.asarray(np.float32(v), np.float64) for v in (A[sl], b[sl], lo[sl], hi[sl])]
  res = np.asarray(jax.vmap(qpjax.natural_residual)(*d32, x))
  rel = res / scale_of(d32[2], d32[3], x)
  q50, q99 = np.quantile(rel, [0.5, 0.99])
  print(f"\nfloat32 scaled residual (f64 evaluation): median {q50:.2e}, 99% {q99:.2e}, "
        f"max {rel.max():.2e}, below 1e-4: {np.mean(rel < 1e-4):.4f}")
  assert q50 < 1e-5 and q99 < 1e-3


def test_warm_start_from_solution_active_set(problems, solved):
  A, b, lo, hi, _ = problems
  x, info = solved
  f = jax.jit(jax.vmap(lambda A, b, lo, hi, al, au: qpjax.solve_box_lsq(
      A, b, lo, hi, iters=2, active0=(al, au))))
  xw, iw = f(A[:500], b[:500], lo[:500], hi[:500], info.at_lower[:500], info.at_upper[:500])
  assert np.allclose(np.asarray(xw), x[:500], atol=1e-9 * scale_of(lo, hi, x)[:500, None].max())
  assert np.all(np.asarray(iw.iterations) <= 1)


def test_unconstrained_equals_least_squares():
  rng = np.random.default_rng(0)
  A = rng.standard_normal((4, 7)); b = rng.standard_normal(4)
  x, info = qpjax.solve_box_lsq(A, b, -1e6 * np.ones(7), 1e6 * np.ones(7), eps=0.0)
  assert np.allclose(np.asarray(x), np.linalg.pinv(A) @ b, atol=1e-9)
  assert bool(info.exact) and not info.at_lower.any() and not info.at_upper.any()
  x, info = qpjax.solve_box_lsq(A, b, -np.inf, np.inf)  # infinite bounds
  assert np.allclose(np.asarray(x), np.linalg.pinv(A) @ b, atol=1e-5)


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
    assert np.allclose(x, 0.0)
  if bad == "point_box":
    assert np.allclose(x, 0.25)


def _fd(f, x, dx, h=1e-6):
  return (f(x + h * dx) - f(x - h * dx)) / (2 * h)


def test_jvp_and_grad_match_finite_differences():
  rng = np.random.default_rng(3)
  A = rng.standard_normal((4, 7)); b = 3 * rng.standard_normal(4)
  lo = -0.4 * np.ones(7); hi = 0.5 * np.ones(7)
  x, info = qpjax.solve_box_lsq(A, b, lo, hi)
  assert info.at_lower.any() or info.at_upper.any()  # some bounds active
  w = rng.standard_normal(7)
  for name, arg in (("A", A), ("b", b), ("lo", lo), ("hi", hi)):
    def f(v, name=name):
      kw = dict(A=A, b=b, lo=lo, hi=hi); kw[name] = v
      return qpjax.solve_box_lsq(**kw)[0]
    d = rng.standard_normal(np.shape(arg))
    _, jv = jax.jvp(f, (jnp.asarray(arg),), (jnp.asarray(d),))
    assert np.allclose(np.asarray(jv), np.asarray(_fd(f, arg, d)), atol=1e-5), name
    g = jax.grad(lambda v: jnp.dot(w, f(v)))(jnp.asarray(arg))
    assert np.allclose(float(jnp.sum(g * d)), float(w @ _fd(f, arg, d)), atol=1e-5), name
  jac = jax.jacfwd(lambda v: qpjax.solve_box_lsq(A, v, lo, hi)[0])(jnp.asarray(b))
  assert jac.shape == (7, 4) and np.all(np.isfinite(np.asarray(jac)))


def test_invalid_arguments_raise():
  with pytest.raises(ValueError, match="A must be"):
    qpjax.solve_box_lsq(np.ones(3), np.ones(3), -1, 1)
  with pytest.raises(ValueError, match="b must be"):
    qpjax.solve_box_lsq(np.ones((2, 3)), np.ones(3), -1, 1)
  with pytest.raises(ValueError, match="eps"):
    qpjax.solve_box_lsq(np.ones((2, 3)), np.ones(2), -1, 1, eps=-1.0)
