"""The solvers inside `jax.shard_map` (a user's data-parallel program), with shard_map's default type check
of the varying mesh axes (check_vma): the solvers' while loops start from constants (an iteration count,
empty masks) that the sharded data then update (`qpjax.numerics.loop_carry`)."""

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


def _sharded(data):
  """jit(shard_map(vmap(_solve))) over a one-device mesh (the type check does not depend on the device
  count) and the data placed on it."""
  mesh = Mesh(np.asarray(jax.devices()[:1]), ("batch",))
  fn = jax.jit(jax.shard_map(jax.vmap(_solve), mesh=mesh, in_specs=P("batch"), out_specs=P("batch")))
  return fn, [jax.device_put(jnp.asarray(v), NamedSharding(mesh, P("batch"))) for v in data]


def test_solvers_under_shard_map():
  """The box solver and the rows solver vmapped inside shard_map give bitwise the plain vmap's results."""
  data = _problems(16)
  fn, sharded = _sharded(data)
  out = fn(*sharded)
  ref = jax.jit(jax.vmap(_solve))(*data)
  for o, r in zip(out, ref):
    np.testing.assert_array_equal(np.asarray(o), np.asarray(r))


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
