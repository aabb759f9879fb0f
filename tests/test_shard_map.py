"""The solvers inside `jax.shard_map` (a user's data-parallel program), with shard_map's default type check
of the varying mesh axes (check_vma): the solvers' while loops start from constants (an iteration count,
empty masks) that the sharded data then update (`qpjax.numerics.match_varying`), and their derivative rules
return float0 tangents for the integer and boolean outputs (`qpjax.numerics.zero_tangent`)."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

import qpjax
from qpjax import rows, solver


def _problems(B, n=7, m=4, p=3):
  rng = np.random.default_rng(0)
  return (rng.standard_normal((B, m, n)), 3 * rng.standard_normal((B, m)), -0.5 * np.ones((B, n)),
          0.5 * np.ones((B, n)), rng.standard_normal((B, p, n)), 0.2 * np.ones((B, p)))


def _solve(A, b, lo, hi, G, g):
  x_box, i_box = qpjax.solve_box_lsq(A, b, lo, hi)
  x_rows, i_rows = qpjax.solve_lsq(A, b, lo, hi, G, g)  # what qp_control(..., G=G, g=g) calls
  return x_box, i_box.iterations, x_rows, i_rows.iterations


def _loss(A, b, lo, hi, G, g):
  """Squared norm of both solvers' answers: its gradient goes through their custom_jvp rules, whose tangents
  (float0 ones for the integer and boolean outputs too) must have the primals' type."""
  box = jax.vmap(lambda *a: qpjax.solve_box_lsq(*a)[0])(A, b, lo, hi)
  rows = jax.vmap(lambda *a: qpjax.solve_lsq(*a)[0])(A, b, lo, hi, G, g)
  return jnp.sum(box ** 2) + jnp.sum(rows ** 2)


def _sharded(data, fn=None):
  """jit(shard_map(fn)) (default vmap(_solve)) over a one-device mesh (the type check does not depend on the
  device count) and the data placed on it."""
  mesh = Mesh(np.asarray(jax.devices()[:1]), ("batch",))
  fn = jax.jit(jax.shard_map(fn or jax.vmap(_solve), mesh=mesh, in_specs=P("batch"), out_specs=P("batch")))
  return fn, [jax.device_put(jnp.asarray(v), NamedSharding(mesh, P("batch"))) for v in data]


def test_solvers_under_shard_map():
  """The box solver and the rows solver vmapped inside shard_map give bitwise the plain vmap's results."""
  data = _problems(16)
  fn, sharded = _sharded(data)
  out = fn(*sharded)
  ref = jax.jit(jax.vmap(_solve))(*data)
  for o, r in zip(out, ref):
    np.testing.assert_array_equal(np.asarray(o), np.asarray(r))


def test_gradient_under_shard_map():
  """The gradient of both solvers' answers with respect to b inside shard_map (each shard: the loss of its own
  problems) against central differences of the same compiled program's values."""
  data = _problems(8)

  def value_and_grad(A, b, *rest):
    value, grad = jax.value_and_grad(lambda b: _loss(A, b, *rest))(b)
    return value[None], grad  # one loss per shard

  fn, sharded = _sharded(data, value_and_grad)
  _, grad = fn(*sharded)
  d = np.random.default_rng(1).standard_normal(data[1].shape)
  h = 1e-6
  b_at = lambda s: jax.device_put(data[1] + s * h * d, sharded[1].sharding)  # the same program
  loss_at = lambda s: float(jnp.sum(fn(sharded[0], b_at(s), *sharded[2:])[0]))
  fd = (loss_at(1.0) - loss_at(-1.0)) / (2 * h)
  np.testing.assert_allclose(float(jnp.sum(grad * d)), fd, rtol=1e-6, atol=1e-8)


def test_staged_batches_trace_under_shard_map(monkeypatch):
  """The staged batch paths (large batches: gather rounds on the unconverged problems, while loops too),
  forced with tiny stages, pass shard_map's type check (lowered, not compiled: the check is at trace time;
  their results are tested in test_solver.py and test_rows.py)."""
  monkeypatch.setattr(solver, "STAGES", ((1, 1), (2, 2), (None, 4)))
  monkeypatch.setattr(solver, "_MIN_STAGED", 1)
  monkeypatch.setattr(rows, "_MIN_STAGED", 1)
  monkeypatch.setattr(rows, "SHARE", 4)
  fn, sharded = _sharded(_problems(24))  # not the other test's shape: its traces are cached
  text = fn.lower(*sharded).as_text()
  assert text.count("stablehlo.while") >= 10  # unstaged: 5 (measured), with these stages 15
