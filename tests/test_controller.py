"""qp_control: composition, gradients (jvp/grad vs finite differences), bad input, batching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpjax

H = 0.01


def _setup(seed=0):
  rng = np.random.default_rng(seed)
  lim = qpjax.JointLimits(q_min=-np.ones(7) * 2, q_max=np.ones(7) * 2, v_max=np.full(7, 1.5),
                          a_max=np.array([5, 5, 10, 10, 30, 30, 30.0]))
  A = rng.standard_normal((4, 7))
  return lim, A, rng


def test_free_motion_is_least_squares():
  lim, A, rng = _setup()
  q = jnp.zeros(7); qd_prev = jnp.zeros(7)
  b = 0.01 * rng.standard_normal(4)
  qd, info = qpjax.qp_control(lim, q, qd_prev, A, b, H)
  ref = np.linalg.pinv(A) @ b
  assert np.allclose(np.asarray(qd), ref, atol=1e-7)
  assert bool(info.exact) and not bool(info.fallback)


def test_command_always_inside_box_and_limits():
  lim, A, rng = _setup(1)
  f = jax.jit(jax.vmap(lambda q, qp, b: qpjax.qp_control(lim, q, qp, A, b, H)))
  q = rng.uniform(-2.2, 2.2, (512, 7)); qp = rng.uniform(-2, 2, (512, 7)); b = 10 * rng.standard_normal((512, 4))
  qd, info = f(q, qp, b)
  qd = np.asarray(qd)
  assert np.all(np.isfinite(qd))
  assert np.all(qd >= np.asarray(info.lo)) and np.all(qd <= np.asarray(info.hi))
  # vmap equals a loop
  for i in range(3):
    qi, _ = qpjax.qp_control(lim, q[i], qp[i], A, b[i], H)
    assert np.allclose(np.asarray(qi), qd[i], atol=1e-10)


def test_gradients_match_finite_differences():
  """jvp and grad of the command with respect to b, A, a_max, q and qd_prev against central
  differences, with two joints at active constraints; jacfwd in a_max is finite. One program
  each for the differences, the jvps (a batch of tangents, one input at a time) and the grad
  (every input at once)."""
  lim, A, rng = _setup(2)
  q = jnp.array([0.3, -0.2, 1.9969, 0.1, -1.9967, 0.0, 0.5])  # two joints near limits
  qd_prev = jnp.array([0.0, 0.2, 0.1, -0.1, -0.1, 0.0, 0.3])
  b = jnp.asarray(2.0 * rng.standard_normal(4))
  qd, info = qpjax.qp_control(lim, q, qd_prev, A, b, H)
  assert int(np.sum(np.asarray(info.at_lower | info.at_upper))) >= 2  # constraints active
  w = jnp.asarray(rng.standard_normal(7))
  names = ("b", "A", "a_max", "q", "qd_prev")
  x0 = (b, jnp.asarray(A), lim.a_max, q, qd_prev)

  def f(b, A, a_max, q, qd_prev):
    return qpjax.qp_control(lim.replace(a_max=a_max), q, qd_prev, A, b, H)[0]

  ds = [jnp.asarray(rng.standard_normal(np.shape(x))) for x in x0]
  # tangent i: d_i in input i, zero elsewhere; then the 7 unit tangents of a_max (jacfwd)
  tangents = [tuple(ds[j] if j == i else jnp.zeros_like(x) for j, x in enumerate(x0)) for i in range(5)]
  tangents += [tuple(jnp.eye(7)[k] if j == 2 else jnp.zeros_like(x) for j, x in enumerate(x0)) for k in range(7)]
  stack = lambda ts: tuple(jnp.stack(c) for c in zip(*ts))
  h = 1e-4  # the solve is accurate to ~1e-11: keep h well above that
  points = stack([tuple(x + s * h * t for x, t in zip(x0, tg)) for tg in tangents[:5] for s in (1, -1)])
  vals = np.asarray(jax.jit(jax.vmap(f))(*points)).reshape(5, 2, 7)
  fd = (vals[:, 0] - vals[:, 1]) / (2 * h)
  jv = np.asarray(jax.jit(jax.vmap(lambda t: jax.jvp(f, x0, t)[1]))(stack(tangents)))
  g = jax.jit(jax.grad(lambda *x: jnp.dot(w, f(*x)), argnums=tuple(range(5))))(*x0)
  for i, name in enumerate(names):
    assert np.allclose(jv[i], fd[i], atol=1e-6, rtol=1e-5), name
    assert float(jnp.sum(g[i] * ds[i])) == pytest.approx(float(np.dot(np.asarray(w), fd[i])), abs=1e-6,
                                                         rel=1e-5), name
  assert np.all(np.abs(fd).max(axis=1) > 1e-8)  # every input actually influences the command
  jac = jv[5:].T  # d qd / d a_max, (7, 7)
  assert jac.shape == (7, 7) and np.all(np.isfinite(jac)) and np.abs(jac).max() > 0


@pytest.mark.parametrize("where", ["A", "b", "q", "qd_prev"])
@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_nonfinite_input_gives_finite_in_box_flagged_output(where, value):
  lim, A, rng = _setup(3)
  args = dict(q=np.zeros(7), qd_prev=np.full(7, 0.2), A=A.copy(), b=rng.standard_normal(4))
  arr = args[where]
  arr.flat[1] = value
  qd, info = jax.jit(lambda q, qp, A, b: qpjax.qp_control(lim, q, qp, A, b, H))(
      args["q"], args["qd_prev"], args["A"], args["b"])
  qd = np.asarray(qd)
  assert np.all(np.isfinite(qd)) and bool(info.fallback)
  assert np.all(qd >= np.asarray(info.lo)) and np.all(qd <= np.asarray(info.hi))


def test_float32_and_no_recompile():
  lim, A, rng = _setup(4)
  lim32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), lim)
  traces = []

  @jax.jit
  def f(q, b):
    traces.append(1)
    return qpjax.qp_control(lim32, q, jnp.zeros(7, jnp.float32), jnp.asarray(A, jnp.float32), b, H)

  qd, info = f(jnp.zeros(7, jnp.float32), jnp.asarray(0.01 * rng.standard_normal(4), jnp.float32))
  assert qd.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(qd)))
  f(jnp.ones(7, jnp.float32) * 0.1, jnp.zeros(4, jnp.float32))
  assert len(traces) == 1


def test_bad_shapes_raise():
  lim, A, _ = _setup()
  with pytest.raises(ValueError, match="A must be"):
    qpjax.qp_control(lim, jnp.zeros(7), jnp.zeros(7), np.ones((4, 6)), np.ones(4), H)
  with pytest.raises(ValueError, match="period"):
    qpjax.qp_control(lim, jnp.zeros(7), jnp.zeros(7), A, np.ones(4), 0.0)


def test_damping_is_damped_least_squares_and_its_gradient_is_right():
  """qp_control(damping=d) = qp_control on the task rows [A; s I], [b; 0] with s^2 = d ||A||_F^2
  (damped least squares in the box), and on redundant tasks (4 x 7) with 0-3 joints at a bound,
  where the undamped minimiser is not unique, its derivative d/dt w . qd(A + t dA, b + t db)
  matches central differences."""
  n, m, d = 7, 4, 1e-4
  lim = qpjax.JointLimits(q_min=-2.9 * jnp.ones(n), q_max=2.9 * jnp.ones(n), v_max=jnp.ones(n),
                          a_max=1000.0 * jnp.ones(n))
  z = jnp.zeros(n)

  def damped(A, b):
    return qpjax.qp_control(lim, z, z, A, b, H, damping=d)

  def rows(A, b):
    s = jnp.sqrt(d * jnp.sum(A * A))
    return qpjax.qp_control(lim, z, z, jnp.concatenate([A, s * jnp.eye(n)]),
                            jnp.concatenate([b, jnp.zeros(n)]), H)

  def check(A, dA, b, db, w, e=1e-5):
    f = lambda t: jnp.sum(w * damped(A + t * dA, b + t * db)[0])
    qd, info = damped(A, b)
    fd = (f(e) - f(-e)) / (2 * e)
    return qd, rows(A, b)[0], jax.grad(f)(0.0), fd, jnp.sum(info.at_lower) + jnp.sum(info.at_upper)

  rng = np.random.default_rng(3)
  N = 256
  args = [rng.standard_normal((N, m, n)), rng.standard_normal((N, m, n)),
          rng.standard_normal((N, m)) * rng.uniform(0.3, 2.0, (N, 1)), rng.standard_normal((N, m)),
          rng.standard_normal((N, n))]
  qd, qd_rows, g, fd, nb = jax.jit(jax.vmap(check))(*[jnp.asarray(x) for x in args])
  np.testing.assert_allclose(qd, qd_rows, rtol=1e-7, atol=1e-9)
  assert np.sum((nb >= 1) & (nb <= 3)) >= 5  # the cases the undamped derivative gets wrong are covered
  # 1e-4: the solver's derivative carries a weight ~sqrt(eps64) on the centre (against rounding
  # amplification, a7cf7b4), measured up to 3.4e-5 relative with a joint at a bound; the
  # undamped derivative is off by 5-50 % on these problems (docs/policy_results.md)
  np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-7)
  with pytest.raises(qpjax.QpjaxError):
    qpjax.qp_control(lim, z, z, args[0][0], args[2][0], H, damping=-1.0)
