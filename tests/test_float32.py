"""float32 as a first-class mode (JAX's default): limits, bounds, solver and controller with x64 off.

`tests/conftest.py` enables float64 for the suite; every test here runs inside
``jax.enable_x64(False)`` (the autouse fixture checks that arrays really are float32),
so these are the numbers a user gets with JAX's defaults. References are computed in
float64 NumPy on the float32-rounded data.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpjax
from tests._problems import exact_optimum, make_problems, objective, scale_of

EPS32 = float(np.finfo(np.float32).eps)  # 1.19e-7


@pytest.fixture(autouse=True)
def float32_mode():
  with jax.enable_x64(False):
    assert jnp.zeros(()).dtype == jnp.float32 and jnp.asarray(1.0).dtype == jnp.float32
    assert jnp.asarray(np.zeros(2)).dtype == jnp.float32  # float64 host data is taken as float32
    yield


def _f32_leaves(tree):
  leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
  return leaves and all(x.dtype == jnp.float32 for x in leaves)


# ------------------------------------------------------------------------------ limits


def test_joint_limits_float32():
  lim = qpjax.JointLimits(q_min=np.array([-1.0, -2.0]), q_max=[1.0, 2.0], v_max=1.0, a_max=5)
  assert _f32_leaves(lim) and lim.v_max.shape == (2,)
  np.testing.assert_array_equal(np.asarray(lim.a_min), [-5.0, -5.0])
  f32 = jnp.float32
  kw = dict(q_min=-jnp.ones(3), q_max=jnp.ones(3), v_max=jnp.full(3, 2.0, f32), a_max=jnp.full(3, 9.0, f32))
  lim = qpjax.JointLimits(**kw)
  assert all(getattr(lim, f) is x for f, x in kw.items())  # kept as they are
  weak = qpjax.JointLimits(**{**kw, "v_max": jnp.full(3, 2.0)})  # a weakly typed float32 array
  assert _f32_leaves(weak) and not jax.typeof(weak.v_max).weak_type
  traced = jax.jit(lambda *x: qpjax.JointLimits(q_min=x[0], q_max=x[1], v_max=x[2], a_max=x[3]))(
      *kw.values())
  assert _f32_leaves(traced)
  np.testing.assert_array_equal(np.asarray(traced.a_min), -9.0)
  with pytest.raises(qpjax.QpjaxError, match="joint 2: v_max"):
    qpjax.JointLimits(**{**kw, "v_max": jnp.array([1.0, 1.0, 0.0])})


# ------------------------------------------------------------------------------ bounds

N_JOINTS = 5_000
STEPS = 1_000
POLICIES = ("top", "bottom", "bang")
PLANTS = ("hold", "ramp")


def _stop_run():
  """All six plant x policy cases in one scan (lanes = case x joint), float32 throughout."""
  rng = np.random.default_rng(1)
  n = N_JOINTS
  q_min = rng.uniform(-3, 0, n)
  q_max = q_min + rng.uniform(0.05, 4, n)
  v_max = 10 ** rng.uniform(-1, 1, n)
  a_max = 10 ** rng.uniform(-1, 1.7, n)
  a_min = -a_max * 10 ** rng.uniform(-0.5, 0.5, n)
  h = 10 ** rng.uniform(-3, -1, n)
  q0 = q_min + (q_max - q_min) * rng.uniform(0.01, 0.99, n)
  cases = [(pl, po) for pl in PLANTS for po in POLICIES]
  k = len(cases)
  tile = lambda x: jnp.asarray(np.tile(x, k))
  lim = qpjax.JointLimits(q_min=tile(q_min), q_max=tile(q_max), v_max=tile(v_max), a_max=tile(a_max),
                          a_min=tile(a_min))
  h, q0 = tile(h), tile(q0)
  assert _f32_leaves((lim, h, q0))
  ramp = jnp.asarray(np.repeat([pl == "ramp" for pl, _ in cases], n))
  policy = jnp.asarray(np.repeat([POLICIES.index(po) for _, po in cases], n))

  def step(carry, key):
    q, qd_prev, worst, closest = carry
    lo, hi, _ = qpjax.velocity_bounds(lim, q, qd_prev, h)
    bang = jnp.where(jax.random.uniform(key, q.shape) < 0.5, lo, hi)
    qd = jnp.where(policy == 0, hi, jnp.where(policy == 1, lo, bang))
    q = jnp.where(ramp, q + h * (0.5 * (qd_prev + qd)), q + h * qd)
    worst = jnp.maximum(worst, jnp.maximum(q - lim.q_max, lim.q_min - q))
    frac = jnp.where(policy == 1, (lim.q_max - q), (q - lim.q_min)) / (lim.q_max - lim.q_min)
    return (q, qd, worst, jnp.maximum(closest, frac)), None

  keys = jax.random.split(jax.random.PRNGKey(0), STEPS)
  init = (q0, jnp.zeros_like(q0), jnp.full_like(q0, -jnp.inf), jnp.full_like(q0, -jnp.inf))
  (q, _, worst, closest), _ = jax.jit(lambda c, ks: jax.lax.scan(step, c, ks))(init, keys)
  assert _f32_leaves((q, worst))
  scale = np.maximum(np.abs(np.asarray(lim.q_min)), np.abs(np.asarray(lim.q_max)))
  return cases, np.asarray(worst).reshape(k, n), np.asarray(closest).reshape(k, n), scale.reshape(k, n)


def test_velocity_bounds_float32_stop_guarantee():
  # Tolerance: the float32 position q = fl(q + h qd) and the bound's own arithmetic
  # (d = q_max - q, the staircase speed, h * hi) each round with a relative error of
  # eps32 ~ 1.2e-7 on quantities of the size of |q| <= max(|q_min|, |q_max|) (Sterbenz: the
  # crossing q - q_max itself is exact). Allow 4 such roundings, i.e. 4 ulps-ish of the limit:
  # a crossing beyond that would be a real failure of the bound (one missed staircase step of a
  # fast joint moves ~h v_max, orders of magnitude more).
  cases, worst, closest, scale = _stop_run()
  tol = 4 * EPS32 * scale
  for (plant, policy), w, c, s, t in zip(cases, worst, closest, scale, tol):
    ulps = w / (EPS32 * s)
    print(f"\nfloat32 {plant}/{policy}: worst crossing {w.max():.2e} ({ulps.max():.2f} eps x |limit|), "
          f"{np.mean(w > 0):.4f} of joints > 0, median closest approach {100 * np.median(c):.2f} %")
    assert np.all(w <= t), f"{plant}/{policy}: crossing {w.max():.3e} > tolerance"
    if policy != "bang":
      assert np.median(c) > 0.95  # the float32 bound does not waste the range either


def test_velocity_bounds_float32_outputs():
  lim = qpjax.JointLimits(q_min=-jnp.ones(4), q_max=jnp.ones(4), v_max=1.0, a_max=10.0)
  q = jnp.array([0.0, 0.999, -1.2, jnp.nan]); qd_prev = jnp.array([0.0, 0.9, 0.0, 0.5])
  lo, hi, info = jax.jit(lambda q, qp: qpjax.velocity_bounds(lim, q, qp, 0.01))(q, qd_prev)
  assert lo.dtype == hi.dtype == jnp.float32
  assert np.all(np.isfinite(np.asarray(lo))) and np.all(np.asarray(lo) <= np.asarray(hi))
  assert np.asarray(hi)[1] < 0.9 and np.asarray(lo)[2] == 0.0  # braking near q_max; beyond q_min: 0


# ------------------------------------------------------------------------------ solver

FAMILIES = ("gaussian", "rank", "illcond", "wide", "narrow", "equality")  # the README's six
PER_FAMILY = 250


@pytest.fixture(scope="module")
def problems32():
  """Problems rounded to float32, as float64 arrays (so references see exactly the solver's data)."""
  rng = np.random.default_rng(32)
  parts = [make_problems(rng, PER_FAMILY, fam) for fam in FAMILIES]
  data = [np.concatenate(p).astype(np.float32).astype(np.float64) for p in zip(*parts)]
  fam = np.repeat(np.arange(len(FAMILIES)), PER_FAMILY)
  return (*data, fam)


def _natural_residual64(A, b, lo, hi, x):
  """The scaled natural residual of the problem as posed, max |x - clip(x - F/sigma)|, in float64
  (F = A^T (A x - b), sigma = ||A||_F^2)."""
  F = np.einsum("bki,bk->bi", A, np.einsum("bki,bi->bk", A, x) - b)
  sigma = np.maximum((A * A).sum((1, 2)), 1e-300)
  return np.abs(x - np.clip(x - F / sigma[:, None], lo, hi)).max(-1)


def test_solve_box_lsq_float32_accuracy(problems32):
  """x64 off (JAX's default): float32 in, float32 out, inside the box, the objective as optimal as
  float32 resolves. (`tests/test_solver.py::test_float32_accuracy` checks float32 data with x64 on,
  on more families.) The reference is the exact optimum of the problem as posed (enumeration of the
  3^7 faces, `tests._problems.exact_optimum`); the minimiser of a rank-deficient problem is not
  unique, so the objective is compared, not x. Measured (2026-12-17): objective gap / f(0) max
  7.9e-6 (illcond, singular values down to 1e-8 of the largest), <= 1.4e-7 on the other families;
  scaled natural residual median 2.7e-9, max 1.2e-6."""
  A, b, lo, hi, fam = problems32
  f = jax.jit(jax.vmap(lambda A, b, lo, hi: qpjax.solve_box_lsq(A, b, lo, hi)))
  x32, info = f(*(jnp.asarray(v, jnp.float32) for v in (A, b, lo, hi)))
  assert x32.dtype == jnp.float32 and info.residual.dtype == jnp.float32
  x = np.asarray(x32, np.float64)
  assert np.all(np.isfinite(x)) and np.all((x >= lo) & (x <= hi))  # inside the float32 box
  _, f_ref = exact_optimum(A, b, lo, hi)
  gap = (objective(A, b, x) - f_ref) / np.maximum(0.5 * (b * b).sum(-1), 1e-300)  # / f(0)
  rel = _natural_residual64(A, b, lo, hi, x) / scale_of(lo, hi, x)
  print(f"\nfloat32 solver, {len(x)} problems, float64 evaluation: scaled residual median "
        f"{np.median(rel):.1e}, max {rel.max():.1e}; objective gap / f(0) max {gap.max():.1e}")
  per_family = {name: float(gap[fam == k].max()) for k, name in enumerate(FAMILIES)}
  print("  gap max per family: " + ", ".join(f"{k} {v:.1e}" for k, v in per_family.items()))
  assert np.all(gap < 1e-4), per_family
  for k in ("gaussian", "rank", "wide", "narrow", "equality"):
    assert per_family[k] < 1e-5, (k, per_family[k])
  assert np.all(rel < 1e-5), f"max scaled residual {rel.max():.2e}"
  assert np.median(rel) < 1e-8


# -------------------------------------------------------------------------- controller

H = 0.01
B = 256  # one batch shape for every call of the compiled controller (one compilation)


def _limits():
  return qpjax.JointLimits(q_min=-2 * np.ones(7), q_max=2 * np.ones(7), v_max=np.full(7, 1.5),
                           a_max=np.array([5, 5, 10, 10, 30, 30, 30.0]))


@pytest.fixture(scope="module")
def ctrl32():
  """jit(vmap(qp_control)) over limits, q, qd_prev and b, for one A (4, 7); float32 inputs."""
  A = jnp.asarray(np.random.default_rng(0).standard_normal((4, 7)), jnp.float32)
  return A, jax.jit(jax.vmap(lambda lim, q, qp, b: qpjax.qp_control(lim, q, qp, A, b, H)))


def _batch(lim, n):
  return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), lim)


def _pad(xs, n=B):
  return jax.tree.map(lambda x: jnp.concatenate([x, jnp.broadcast_to(x[:1], (n - len(x), *x.shape[1:]))]), xs)


def test_qp_control_float32_jit_vmap(ctrl32):
  A, f = ctrl32
  rng = np.random.default_rng(1)
  lim = _limits()
  s = jnp.asarray(rng.uniform(0.5, 2.0, (B, 1)), jnp.float32)  # batched acceleration estimates
  lims = _batch(lim, B).replace(a_max=s * lim.a_max, a_min=s * lim.a_min)
  q = rng.uniform(-2.2, 2.2, (B, 7)); qp = rng.uniform(-1.5, 1.5, (B, 7)); b = 10 * rng.standard_normal((B, 4))
  qd, info = f(lims, q, qp, b)
  assert qd.dtype == jnp.float32 and _f32_leaves(info) and _f32_leaves(lims)
  qd, lo, hi = np.asarray(qd), np.asarray(info.lo), np.asarray(info.hi)
  assert np.all(np.isfinite(qd)) and np.all((qd >= lo) & (qd <= hi))
  assert np.all(np.abs(qd) <= 1.5) and not np.any(np.asarray(info.fallback))  # |qd_prev| <= v_max
  assert np.mean(np.asarray(info.residual) < 1e-5) > 0.99
  lo_ref, hi_ref, _ = qpjax.velocity_bounds(jax.tree.map(lambda x: x[7], lims), q[7], qp[7], H)
  np.testing.assert_array_equal(lo[7], np.asarray(lo_ref))  # vmapped box = the box of one problem
  np.testing.assert_array_equal(hi[7], np.asarray(hi_ref))


def test_qp_control_float32_gradients(ctrl32):
  A, f = ctrl32
  rng = np.random.default_rng(2)
  lim = _limits()
  P = 3
  q = np.array([0.3, -0.2, 1.9969, 0.1, -1.9967, 0.0, 0.5])  # two joints near limits
  q = np.stack([q, q[::-1], np.roll(q, 2)])
  qd_prev = np.array([0.0, 0.2, 0.1, -0.1, -0.1, 0.0, 0.3])
  qd_prev = np.stack([qd_prev, -qd_prev, np.roll(qd_prev, 3)])
  b = 2.0 * rng.standard_normal((P, 4))
  w = rng.standard_normal(7)

  def grads(lim, q, qd_prev, b):
    loss = lambda lim, b: jnp.dot(w, qpjax.qp_control(lim, q, qd_prev, A, b, H)[0])
    gb = jax.grad(lambda v: loss(lim, v))(b)
    ga = jax.grad(lambda v: loss(lim.replace(a_max=v), b))(lim.a_max)
    return gb, ga

  gb, ga = jax.jit(jax.vmap(grads))(_batch(lim, P), q, qd_prev, b)
  assert gb.dtype == ga.dtype == jnp.float32 and gb.shape == (P, 4) and ga.shape == (P, 7)
  gb, ga = np.asarray(gb), np.asarray(ga)
  assert np.all(np.isfinite(gb)) and np.all(np.isfinite(ga))
  assert np.any(ga != 0)  # the acceleration limits are active somewhere
  # Central finite differences in float32 with the compiled controller (one batch): qd is
  # piecewise linear in b and smooth in a_max within an active set; the steps stay inside it.
  db, da = 1e-2, 1e-2
  rows = []  # (problem, b, a_max)
  for p in range(P):
    for k in range(4):
      for sgn in (1, -1):
        rows.append((p, b[p] + sgn * db * np.eye(4)[k], lim.a_max))
    for j in range(7):
      for sgn in (1, -1):
        rows.append((p, b[p], lim.a_max + sgn * da * jnp.eye(7)[j]))
  idx = np.array([r[0] for r in rows])
  lims = _batch(lim, len(rows)).replace(a_max=jnp.stack([r[2] for r in rows]))
  qd, _ = f(*_pad((lims, jnp.asarray(q[idx]), jnp.asarray(qd_prev[idx]), jnp.asarray(np.stack([r[1] for r in rows])))))
  L = np.asarray(qd, np.float64)[:len(rows)] @ w
  fd = (L[0::2] - L[1::2]).reshape(P, 11) / np.r_[np.full(4, 2 * db), np.full(7, 2 * da)]
  np.testing.assert_allclose(gb, fd[:, :4], rtol=1e-2, atol=1e-3 * np.abs(fd[:, :4]).max())
  np.testing.assert_allclose(ga, fd[:, 4:], rtol=1e-2, atol=1e-3 * np.abs(fd[:, 4:]).max())
