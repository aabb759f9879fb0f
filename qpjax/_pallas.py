r"""A batch-trailing program run as one Pallas kernel over blocks of problems (a GPU's batch solve).

`lane_map(f, args, lanes)` runs f, a function of batch-trailing arrays (`qpjax._linalg`'s layout: the
problems on the last axis), on a batch of B problems as one kernel launch: program i of the grid takes
problems [i L, (i + 1) L) (L = `lanes`), loads every element of their leading axes as an (L,) value (one
block load per dtype, split into its rows), evaluates f's jaxpr on them (`qpjax._lanes`: one value per matrix entry, in registers) and stores the
results. f's loops run inside the kernel, each block until its own problems are done, so a slow problem
costs its block of L problems, not the batch's every problem (as a loop over the whole batch does), and
no loop trip goes back to the host.

The same arithmetic as f traced on L problems, operation by operation (`qpjax._lanes`); the compiler
(Triton on a GPU) schedules it. ``interpret=True`` runs the kernel through Pallas' interpreter (any
backend: tests on the CPU).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from qpjax._lanes import Evaluator

_STORED = {np.dtype(bool): np.dtype(np.int32)}  # bool rows travel as int32


def _stored(dtype):
  return _STORED.get(np.dtype(dtype), np.dtype(dtype))


def _pow2(k: int) -> int:
  """The least power of two >= k."""
  return 1 << max(k - 1, 0).bit_length()


def _bitrev(i: int, bits: int) -> int:
  return int(format(i, f"0{bits}b")[::-1], 2) if bits else 0


def _packed(dtypes):
  """The rows' packing into blocks, one per stored dtype: [(stored dtype, [row indices])], in order; each block
  is padded to a power of two rows (`_pow2`)."""
  groups = {}
  for i, d in enumerate(dtypes):
    groups.setdefault(_stored(d), []).append(i)
  return list(groups.items())


def _unpack(x):
  """A (K, L) block, K a power of two, as its K rows of shape (L,) (`lax.split`: Triton splits by halves)."""
  k, lanes = x.shape
  parts = jnp.split(x, k, axis=0) if k > 1 else [x]
  return [v.reshape(lanes) for v in parts]


def _pack(vs):
  """K (L,) values, K a power of two, as one (L, K) block: a tree of two-way stacks along a new last axis (the
  form Triton joins tensors in), its entries in bit-reversed order so that column j is vs[j]."""
  bits = len(vs).bit_length() - 1
  order = [vs[_bitrev(j, bits)] for j in range(len(vs))]

  def tree(xs):
    if len(xs) == 1:
      return xs[0]
    h = len(xs) // 2
    return jnp.stack([tree(xs[:h]), tree(xs[h:])], axis=-1)

  t = tree(order)
  return t.reshape(t.shape[0], len(vs))


def lane_map(f, args, lanes: int, *, interpret: bool = False, num_warps: int = 4):
  """f(*args) for batch-trailing args (every leaf's last axis the B problems) as one Pallas kernel over
  blocks of `lanes` problems. f must be a function of batch-trailing arrays whose outputs all carry the
  batch axis last; its leading axes must differ from `lanes`. Returns f's output pytree (batch-trailing)."""
  leaves, tree = jax.tree.flatten(args)
  size = leaves[0].shape[-1]
  if any(x.shape[-1] != size for x in leaves) or any(lanes in x.shape[:-1] for x in leaves):
    raise ValueError(f"lane_map: every argument's last axis must be the batch ({size}), and no other axis "
                     f"of size lanes = {lanes}")
  nb = -(-size // lanes)
  padded = nb * lanes
  spec = [jax.ShapeDtypeStruct(x.shape[:-1] + (lanes,), x.dtype) for x in leaves]
  closed, out_shape = jax.make_jaxpr(lambda *l: f(*jax.tree.unflatten(tree, l)), return_shape=True)(*spec)
  out_leaves, out_tree = jax.tree.flatten(out_shape)
  if any(len(o.shape) == 0 or o.shape[-1] != lanes for o in out_leaves):
    raise ValueError("lane_map: every output must carry the batch axis last")
  in_avals = [v.aval for v in closed.jaxpr.invars]
  out_avals = [v.aval for v in closed.jaxpr.outvars]

  rows, row_dtypes = [], []
  for x in leaves:
    x = jnp.asarray(x)
    if padded != size:  # the last problem repeated: a valid problem, discarded
      x = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, padded - size)], mode="edge")
    x = x.astype(_stored(x.dtype)).reshape(-1, padded)
    rows += [x[i] for i in range(x.shape[0])]
    row_dtypes += [x.dtype] * x.shape[0]
  n_out = [int(np.prod(o.shape[:-1], dtype=int)) for o in out_leaves]
  out_dtypes = [o.dtype for o, c in zip(out_leaves, n_out) for _ in range(c)]
  # Few memory operations: the rows travel in one block per stored dtype, its rows padded to a power of two
  # (Triton splits and joins by halves), one load or store each. Triton's coalescing pass computes the whole
  # kernel's dependence slice once per load and store: with one of each per row (253 for the solver's float32
  # loop) that pass alone took 299 of its 302 s of compile (Triton 3.5 on the CPU, the same Triton IR).
  in_blocks, out_blocks = _packed(row_dtypes), _packed(out_dtypes)

  def kernel(*refs):
    ins, outs = refs[:len(in_blocks)], refs[len(in_blocks):]
    loaded = [None] * len(rows)
    for ref, (_, idx) in zip(ins, in_blocks):
      for i, v in zip(idx, _unpack(ref[...])):
        loaded[i] = v
    ev = Evaluator(lanes)
    flat, k = [], 0
    for a in in_avals:
      for _ in range(ev.count(a)):
        v = loaded[k]
        flat.append(v != 0 if np.dtype(a.dtype) == np.bool_ else v)
        k += 1
    res = ev.eval_closed(closed, ev.unflatten(in_avals, flat))
    vals = [v.astype(_stored(a.dtype)) for r, a in zip(res, out_avals) for v in ev.flatten(r, a)]
    for ref, (d, idx) in zip(outs, out_blocks):
      pad = [jnp.zeros((lanes,), d)] * (_pow2(len(idx)) - len(idx))
      ref[...] = _pack([vals[i] for i in idx] + pad)

  params = None
  if not interpret:
    from jax.experimental.pallas import triton as plgpu
    params = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
  operands = [jnp.stack([rows[i] for i in idx] + [jnp.zeros((padded,), d)] * (_pow2(len(idx)) - len(idx)))
              for d, idx in in_blocks]
  in_specs = [pl.BlockSpec((_pow2(len(idx)), lanes), lambda i: (0, i)) for _, idx in in_blocks]
  out_specs = [pl.BlockSpec((lanes, _pow2(len(idx))), lambda i: (i, 0)) for _, idx in out_blocks]
  out_sds = [jax.ShapeDtypeStruct((padded, _pow2(len(idx))), d) for d, idx in out_blocks]
  blocks = pl.pallas_call(kernel, out_shape=out_sds, grid=(nb,), in_specs=in_specs, out_specs=out_specs,
                          interpret=interpret, compiler_params=params)(*operands)
  flat_out = [None] * len(out_dtypes)
  for blk, (_, idx) in zip(blocks, out_blocks):
    for j, i in enumerate(idx):
      flat_out[i] = blk[:, j]
  res, k = [], 0
  for o, c in zip(out_leaves, n_out):
    v = jnp.stack(flat_out[k:k + c]).reshape(o.shape[:-1] + (padded,))[..., :size]
    res.append(v != 0 if np.dtype(o.dtype) == np.bool_ else v.astype(o.dtype))
    k += c
  return jax.tree.unflatten(out_tree, res)
