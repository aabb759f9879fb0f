"""qpjax._lanes (a batch-trailing program evaluated entry by entry) and qpjax._pallas.lane_map (that program as
one Pallas kernel over blocks of problems), on the CPU through Pallas' interpreter."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpjax import _lanes, _pallas, solver
from qpjax import _linalg as la
from tests._problems import exact_optimum, make_problems, objective_error

LANES = 8


def _program(G, r, lo):
  """A batch-trailing program with what the solver's has: unrolled factorisation and solve, masks, a one-hot
  argmax, reductions over the leading axes and over the batch, a while loop whose trip count is the batch's
  slowest problem's, and a short fori_loop (a scan)."""
  k = G.shape[0]
  y = la.chol_solve(la.chol_factor(G + 1e-3 * (la.rows(k, G) == jnp.arange(k)[None, :, None])), r)
  hot = la.first_max(jnp.abs(y), y > lo)
  n_it = jnp.ceil(jnp.abs(y[0])).astype(jnp.int32) % 5  # 0..4 iterations, per problem

  def body(c):
    i, z = c
    z = jnp.where((i < n_it)[None], 0.5 * z + la.matvec(G, z) * 1e-2, z)
    return i + 1, z

  _, z = jax.lax.while_loop(lambda c: jnp.any(c[0] < n_it), body, (jnp.zeros((), jnp.int32), y))
  z = jax.lax.fori_loop(0, 2, lambda i, z: z + i * jnp.sqrt(jnp.abs(z)), z)
  return dict(y=y, hot=hot, z=z, top=la.vmax(jnp.where(hot, z, -jnp.inf)), n=n_it,
              fin=la.vall(jnp.isfinite(z)) & ~la.vany(jnp.isnan(y)))


def _data(size, k=5, seed=0):
  rng = np.random.default_rng(seed)
  M = rng.standard_normal((size, k, k))
  G = np.einsum("bij,bkj->bik", M, M) + np.eye(k)
  r = rng.standard_normal((size, k)) * 3
  lo = rng.standard_normal((size, k))
  r[3, 1] = np.inf  # a non-finite entry in one problem
  return tuple(np.moveaxis(v, 0, -1) for v in (G, r, lo))


def _assert_same(got, ref, rtol=1e-12):
  for key in ref:
    g, e = np.asarray(got[key]), np.asarray(ref[key])
    assert g.shape == e.shape and g.dtype == e.dtype, key
    if e.dtype.kind == "f":
      np.testing.assert_allclose(g, e, rtol=rtol, atol=1e-300, equal_nan=True, err_msg=key)
    else:
      np.testing.assert_array_equal(g, e, err_msg=key)


def test_evaluator_gives_the_program_s_values():
  """The program evaluated entry by entry on (L,) values equals the program itself (its values at rounding:
  the same operations, compiled by XLA in another order of fusion)."""
  G, r, lo = _data(LANES)
  ref = jax.jit(_program)(G, r, lo)
  closed = jax.make_jaxpr(_program)(G, r, lo)
  in_avals = [v.aval for v in closed.jaxpr.invars]
  out_avals = [v.aval for v in closed.jaxpr.outvars]

  def run(*args):
    ev = _lanes.Evaluator(LANES)
    flat = [x for a, av in zip(args, in_avals) for x in jnp.reshape(a, (-1, LANES))]
    outs = ev.eval_closed(closed, ev.unflatten(in_avals, flat))
    return [jnp.stack(ev.flatten(o, av)).reshape(av.shape) for o, av in zip(outs, out_avals)]

  got = jax.tree.unflatten(jax.tree.structure(ref), jax.jit(run)(G, r, lo))
  _assert_same(got, ref)


def test_lane_map_runs_blocks_of_the_batch():
  """lane_map over a batch that is not a multiple of the lanes (padded, the padding discarded): each block's
  while loop runs to its own slowest problem, and the answers are the program's on the whole batch."""
  G, r, lo = _data(3 * LANES + 5, seed=1)
  ref = jax.jit(_program)(G, r, lo)
  got = jax.jit(lambda *a: _pallas.lane_map(_program, a, LANES, interpret=True))(G, r, lo)
  _assert_same(got, ref)


def test_lane_map_refuses_a_leading_axis_of_the_lanes_size():
  G, r, lo = _data(2 * LANES, k=LANES)
  with pytest.raises(ValueError, match="lanes"):
    _pallas.lane_map(_program, (G, r, lo), LANES, interpret=True)


def test_evaluator_names_an_unsupported_primitive():
  f = lambda x: jnp.cumsum(x, axis=-1)
  closed = jax.make_jaxpr(f)(jnp.zeros((2, LANES)))
  ev = _lanes.Evaluator(LANES)
  x = ev.unflatten([closed.jaxpr.invars[0].aval], list(jnp.zeros((2, LANES))))
  with pytest.raises(NotImplementedError, match="cumsum"):
    ev.eval_closed(closed, x)


@pytest.mark.parametrize("dtype", ["float64"])
def test_the_gpu_kernel_s_solve_on_the_cpu(dtype):
  """The GPU's kernel program (`solver._gpu_lanes`: the iteration of every block of problems in one Pallas
  kernel) run by Pallas' interpreter on the CPU: the same iterations and final faces as the GPU's XLA program
  (`solver._gpu_staged`), and every problem
  within 1e-9 of the exact optimum's objective."""
  rng = np.random.default_rng(7)
  parts = [make_problems(rng, 7, fam, n=3, m_pad=3) for fam in ("gaussian", "rank", "illcond", "equality")]
  A, b, lo, hi = [np.concatenate(p) for p in zip(*parts)]
  _, f_ref = exact_optimum(A, b, lo, hi)
  z = np.zeros(lo.shape, bool)
  size = A.shape[0]
  args = (A, b, lo, hi, np.ones(b.shape), np.full(size, solver.DEFAULT_EPS), np.zeros(size), z, z,
          np.zeros(lo.shape))
  args = tuple(jnp.asarray(a, dtype) if a.dtype.kind == "f" else jnp.asarray(a) for a in args)

  ref = jax.jit(lambda *a: solver._gpu_staged(a, solver.DEFAULT_ITERS, False))(*args)
  got = jax.jit(lambda *a: solver._gpu_lanes(a, solver.DEFAULT_ITERS, False, interpret=True))(*args)
  np.testing.assert_array_equal(got.it, ref.it)
  np.testing.assert_array_equal(got.at_lo, ref.at_lo)
  np.testing.assert_array_equal(got.at_hi, ref.at_hi)
  assert np.all(np.asarray(got.conv))
  err = objective_error(A, b, np.asarray(got.x), f_ref)
  assert np.all(err <= 1e-9), err.max()


@pytest.mark.filterwarnings("ignore:The Pallas Triton backend is deprecated:DeprecationWarning")
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_the_gpu_kernel_lowers_to_triton_with_few_memory_operations(dtype, monkeypatch):
  """The GPU's kernel program lowered for CUDA from the CPU (an H100 assumed): every primitive of the solver's loop
  has a Triton lowering, and the kernel moves its rows in a few block loads and stores (Triton's coalescing pass
  costs a pass over the whole kernel per memory operation: one per row compiled for minutes)."""
  from jax._src.pallas.triton import gpu_info, lowering
  monkeypatch.setattr(gpu_info, "get_gpu_info", lambda: gpu_info.get_gpu_info_from_version(gpu_info.GpuVersion.H100))
  modules = []
  lower = lowering.lower_jaxpr_to_triton_module

  def capture(*a, **k):
    r = lower(*a, **k)
    modules.append(r.module.operation.get_asm())
    return r

  monkeypatch.setattr(lowering, "lower_jaxpr_to_triton_module", capture)
  B, m, n = 1000, 4, 7
  S = jax.ShapeDtypeStruct
  args = (S((B, m, n), dtype), S((B, m), dtype), S((B, n), dtype), S((B, n), dtype), S((B, m), dtype),
          S((B,), dtype), S((B,), dtype), S((B, n), bool), S((B, n), bool), S((B, n), dtype))
  jax.jit(lambda *a: solver._gpu_lanes(a, solver.DEFAULT_ITERS, False)).trace(*args).lower(
      lowering_platforms=("cuda",))
  [text] = modules
  assert "scf.while" in text
  memory_ops = text.count("tt.load") + text.count("tt.store")
  assert 2 <= memory_ops <= 8, memory_ops
