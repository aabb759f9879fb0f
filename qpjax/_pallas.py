r"""A batch-trailing program run as one Pallas kernel over blocks of problems (a GPU's batch solve).

`lane_map(f, args, lanes)` runs f, a function of batch-trailing arrays (`qpjax._linalg`'s layout: the
problems on the last axis), on a batch of B problems as one kernel launch: program i of the grid takes
problems [i L, (i + 1) L) (L = `lanes`), loads every element of their leading axes as an (L,) value,
evaluates f's jaxpr on them (`qpjax._lanes`: one value per matrix entry, in registers) and stores the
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

  rows = []
  for x in leaves:
    x = jnp.asarray(x)
    if padded != size:  # the last problem repeated: a valid problem, discarded
      x = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, padded - size)], mode="edge")
    x = x.astype(_stored(x.dtype)).reshape(-1, padded)
    rows += [x[i] for i in range(x.shape[0])]
  n_out = [int(np.prod(o.shape[:-1], dtype=int)) for o in out_leaves]

  def kernel(*refs):
    ins, outs = refs[:len(rows)], refs[len(rows):]
    ev = Evaluator(lanes)
    flat, k = [], 0
    for a in in_avals:
      for _ in range(ev.count(a)):
        v = ins[k][...]
        flat.append(v != 0 if np.dtype(a.dtype) == np.bool_ else v)
        k += 1
    res = ev.eval_closed(closed, ev.unflatten(in_avals, flat))
    k = 0
    for r, a in zip(res, out_avals):
      for v in ev.flatten(r, a):
        outs[k][...] = v.astype(_stored(a.dtype))
        k += 1

  block = pl.BlockSpec((lanes,), lambda i: (i,))
  out_sds = [jax.ShapeDtypeStruct((padded,), _stored(o.dtype)) for o, c in zip(out_leaves, n_out)
             for _ in range(c)]
  params = None
  if not interpret:
    from jax.experimental.pallas import triton as plgpu
    params = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
  flat_out = pl.pallas_call(kernel, out_shape=out_sds, grid=(nb,), in_specs=[block] * len(rows),
                            out_specs=[block] * len(out_sds), interpret=interpret,
                            compiler_params=params)(*rows)
  res, k = [], 0
  for o, c in zip(out_leaves, n_out):
    v = jnp.stack(flat_out[k:k + c]).reshape(o.shape[:-1] + (padded,))[..., :size]
    res.append(v != 0 if np.dtype(o.dtype) == np.bool_ else v.astype(o.dtype))
    k += c
  return jax.tree.unflatten(out_tree, res)
