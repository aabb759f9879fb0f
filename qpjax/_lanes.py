r"""A batch-trailing program evaluated element by element of its leading axes (for `qpjax._pallas`).

The solver's batch program (`qpjax._linalg`'s layout) holds a vector as a (k, B) array and a matrix as
(k, k, B): the leading axes index a tiny static matrix, the trailing axis the problems. A GPU kernel
language over blocks of problems (Pallas on Triton) has tensors of power-of-two shapes and no slicing of a
tensor held in registers, so the program cannot run there as it is written. Here its jaxpr, traced with
B = L (the kernel's lanes), is evaluated with every element of the leading axes a value of its own: a
(k, k, L) array becomes k * k values of shape (L,), one per register of a thread that holds L / threads
problems. Slicing, stacking, broadcasting and transposing the leading axes then cost nothing (they move
Python references), every arithmetic operation is one on (L,) values, and the matrix of every problem stays
in registers for the whole solve: no pass over memory between operations.

A value (`_Lanes`) is an object array `e` over the leading axes whose entries are numpy constants (0-d, or
(L,)) or traced arrays ((), or (L,)); ``lane`` says whether the jaxpr's value has the trailing lane axis
(its last dimension is L) or is the same for every lane (then `e` covers its whole shape). A value
computed from constants only is a numpy array, and an elementwise operation on constant entries is
evaluated at trace time (the masks of `_linalg` are constants: a masked matrix keeps its structural zeros
and ones as constants). Loops (`while`, `scan` with a long trip count) run as loops on the flattened
entries. Unsupported primitives raise NotImplementedError at trace time.

The answer is the program's, operation by operation: the same primitives on the same operands (`is_finite`
is written as |x| <= max, true for the same values).
"""

from __future__ import annotations

import numpy as np

import jax
import jax.numpy as jnp
from jax import lax
from jax.extend import core as jcore

_ELEMENTWISE = frozenset((
    "abs", "add", "and", "ceil", "convert_element_type", "copy", "copy_p", "cos", "div", "eq", "exp",
    "exp2", "floor", "ge", "gt", "integer_pow", "is_finite", "le", "log", "log1p", "logistic", "lt", "max",
    "min", "mul", "ne", "neg", "not", "or", "pow", "rem", "round", "rsqrt", "select_n", "sign", "sin",
    "sqrt", "square", "sub", "tanh", "xor", "clamp", "nextafter", "expm1",
))
_REDUCE = {"reduce_or": jnp.logical_or, "reduce_and": jnp.logical_and, "reduce_max": jnp.maximum,
           "reduce_min": jnp.minimum, "reduce_sum": jnp.add}
_SCAN_UNROLL = 8  # a scan of at most this many trips is unrolled


class _Lanes:
  __slots__ = ("e", "lane", "dtype")

  def __init__(self, e, lane, dtype):
    self.e, self.lane, self.dtype = e, lane, np.dtype(dtype)


def _is_np(x):
  return isinstance(x, (np.ndarray, np.generic))


def _obj(shape):
  return np.empty(shape, object)


def _from_const(a, lanes):
  """A numpy constant as `_Lanes` (its lane axis, when it has one, kept only where it varies)."""
  a = np.asarray(a)
  lane = a.ndim > 0 and a.shape[-1] == lanes
  lead = a.shape[:-1] if lane else a.shape
  e = _obj(lead)
  for idx in np.ndindex(*lead):
    v = a[idx]
    if lane and _uniform(v):
      v = v[0]
    e[idx] = np.asarray(v, a.dtype)
  return _Lanes(e, lane, a.dtype)


def _uniform(v):
  same = v == v[0]
  if v.dtype.kind == "f":
    same = same | (np.isnan(v) & np.isnan(v[0]))
  return bool(np.all(same))


def _as_lanes(v, lanes):
  return v if isinstance(v, _Lanes) else _from_const(v, lanes)


def _settle(v: _Lanes, lanes):
  """Back to a numpy array when every entry is a constant."""
  if not all(_is_np(x) for x in v.e.flat):
    return v
  shape = v.e.shape + ((lanes,) if v.lane else ())
  out = np.empty(shape, v.dtype)
  for idx in np.ndindex(*v.e.shape):
    out[idx] = v.e[idx]
  return out


def _dyn(x, dtype, shape):
  """An entry as a traced-compatible array of `shape` (() or (L,)) and dtype."""
  if _is_np(x):
    if np.ndim(x) == 0:  # a splat of a literal (a kernel captures no array constants)
      return jnp.full(shape, np.asarray(x, dtype).item(), dtype)
    return jnp.asarray(np.broadcast_to(np.asarray(x, dtype), shape))
  if np.shape(x) == shape:
    return x
  return lax.broadcast_in_dim(x, shape, ())


def _apply(prim, params, ents, dtypes, lanes):
  """One elementwise primitive on one entry of each operand."""
  name = prim.name
  if all(_is_np(x) for x in ents):
    with jax.ensure_compile_time_eval():
      arrs = np.broadcast_arrays(*[np.asarray(x, d) for x, d in zip(ents, dtypes)])
      return np.asarray(prim.bind(*[jnp.asarray(a) for a in arrs], **params))
  if name == "select_n" and _is_np(ents[0]) and np.ndim(ents[0]) == 0:
    return ents[1 + int(ents[0])]
  if name in ("and", "or") and dtypes[0] == np.bool_:
    for i, x in enumerate(ents):
      if _is_np(x) and np.ndim(x) == 0:
        absorbing = bool(x) == (name == "or")
        return np.asarray(bool(x)) if absorbing else ents[1 - i]
  shape = (lanes,) if any(np.shape(x) == (lanes,) for x in ents) else ()
  args = [_dyn(x, d, shape) for x, d in zip(ents, dtypes)]
  if name == "is_finite":  # as |x| <= max: true for the same values, and lowered by any kernel language
    return lax.le(lax.abs(args[0]), jnp.asarray(np.finfo(dtypes[0]).max, dtypes[0]))
  return prim.bind(*args, **params)


def _bcast(e, dims, out_shape):
  """numpy broadcast_in_dim of an object array."""
  shape = [1] * len(out_shape)
  for i, d in enumerate(dims):
    shape[d] = e.shape[i]
  return np.broadcast_to(e.reshape(shape), tuple(out_shape))


class Evaluator:
  """Evaluates jaxprs of a batch-trailing program with `lanes` problems per value."""

  def __init__(self, lanes: int):
    self.lanes = lanes

  # -- values ---------------------------------------------------------------------------------------
  def read(self, env, v):
    if isinstance(v, jcore.Literal):
      return np.asarray(v.val, v.aval.dtype)
    return env[v]

  def flatten(self, v, aval):
    """The entries of a value as a flat list of traced-compatible arrays (lane: (L,), else ())."""
    v = _as_lanes(v, self.lanes)
    shape = (self.lanes,) if v.lane else ()
    return [_dyn(x, aval.dtype, shape) for x in v.e.flat]

  def layout(self, aval):
    """(lane, lead): whether a jaxpr value of this type has the lane axis, and the shape of its entries' array."""
    lane = len(aval.shape) > 0 and aval.shape[-1] == self.lanes
    return lane, tuple(aval.shape[:-1] if lane else aval.shape)

  def unflatten(self, avals, flat):
    out, k = [], 0
    for a in avals:
      lane, lead = self.layout(a)
      e = _obj(lead)
      for i, idx in enumerate(np.ndindex(*lead)):
        e[idx] = flat[k + i]
      k += self.count(a)
      out.append(_Lanes(e, lane, a.dtype))
    return out

  def count(self, aval):
    return int(np.prod(self.layout(aval)[1], dtype=int))

  # -- jaxprs ---------------------------------------------------------------------------------------
  def eval_closed(self, closed, args):
    return self.eval_jaxpr(closed.jaxpr, _consts(closed), args)

  def eval_jaxpr(self, jaxpr, consts, args):
    env = {}
    for v, x in zip(jaxpr.constvars, consts):
      env[v] = x
    for v, x in zip(jaxpr.invars, args):
      env[v] = x
    for eqn in jaxpr.eqns:
      ins = [self.read(env, v) for v in eqn.invars]
      outs = self.eval_eqn(eqn, ins)
      if not eqn.primitive.multiple_results:
        outs = [outs]
      for v, x in zip(eqn.outvars, outs):
        env[v] = x
    return [self.read(env, v) for v in jaxpr.outvars]

  def eval_eqn(self, eqn, ins):
    prim, params, name = eqn.primitive, eqn.params, eqn.primitive.name
    L = self.lanes
    if name in ("jit", "pjit", "closed_call", "core_call"):
      return self.eval_closed(params["jaxpr"], ins)
    if name in ("custom_jvp_call", "custom_vjp_call"):
      return self.eval_closed(params["call_jaxpr"] if "call_jaxpr" in params else params["fun_jaxpr"], ins)
    if name == "optimization_barrier":
      return list(ins)
    if name == "while":
      return self._while(eqn, ins)
    if name == "scan":
      return self._scan(eqn, ins)
    if all(_is_np(x) for x in ins):  # constants only: evaluated now
      with jax.ensure_compile_time_eval():
        out = prim.bind(*[jnp.asarray(x) for x in ins], **params)
      return [np.asarray(o) for o in out] if prim.multiple_results else np.asarray(out)
    out_aval = eqn.outvars[0].aval
    if name in _ELEMENTWISE:  # same rank; axes of size 1 broadcast (as lax allows)
      out_lane = len(out_aval.shape) > 0 and out_aval.shape[-1] == L
      vs = [_as_lanes(x, L) for x in ins]
      dtypes = [v.dtype for v in vs]
      es = [v.e[..., 0] if out_lane and not v.lane and v.e.ndim else v.e for v in vs]
      es = np.broadcast_arrays(*es) if len(es) > 1 else es
      lead = es[0].shape
      e = _obj(lead)
      for idx in np.ndindex(*lead):
        e[idx] = _apply(prim, params, [x[idx] for x in es], dtypes, L)
      return _settle(_Lanes(e, out_lane, out_aval.dtype), L)
    if name in _REDUCE:
      return self._reduce(name, _as_lanes(ins[0], L), params["axes"], out_aval)
    v = _as_lanes(ins[0], L)
    nd = v.e.ndim + (1 if v.lane else 0)
    out_lane = len(out_aval.shape) > 0 and out_aval.shape[-1] == L
    if name == "slice":
      st, lim, strd = params["start_indices"], params["limit_indices"], params["strides"] or (1,) * nd
      if v.lane:
        if (st[-1], lim[-1], strd[-1]) != (0, L, 1):
          raise NotImplementedError("slice of the lane axis")
        st, lim, strd = st[:-1], lim[:-1], strd[:-1]
      e = v.e[tuple(slice(a, b, c) for a, b, c in zip(st, lim, strd))]
    elif name == "squeeze":
      dims = tuple(params["dimensions"])
      if v.lane and nd - 1 in dims:
        raise NotImplementedError("squeeze of the lane axis")
      e = np.squeeze(v.e, axis=dims) if dims else v.e
    elif name == "reshape":
      if params.get("dimensions") is not None:
        raise NotImplementedError("reshape with dimensions")
      sizes = tuple(params["new_sizes"])
      if v.lane:
        if not out_lane:
          raise NotImplementedError("reshape of the lane axis")
        sizes = sizes[:-1]
      e = v.e.reshape(sizes)
    elif name == "transpose":
      perm = tuple(params["permutation"])
      if v.lane:
        if perm[-1] != nd - 1:
          raise NotImplementedError("transpose of the lane axis")
        perm = perm[:-1]
      e = v.e.transpose(perm)
    elif name == "broadcast_in_dim":
      shape, dims = tuple(params["shape"]), tuple(params["broadcast_dimensions"])
      e = v.e
      if v.lane:
        if dims[-1] != len(shape) - 1:
          raise NotImplementedError("lane axis broadcast to a leading axis")
        e = _bcast(e, dims[:-1], shape[:-1])
      elif out_lane:  # operand axes of size 1 mapped to the lanes are dropped
        keep = [i for i, d in enumerate(dims) if d != len(shape) - 1]
        drop = tuple(i for i, d in enumerate(dims) if d == len(shape) - 1)
        e = _bcast(np.squeeze(e, axis=drop) if drop else e, [dims[i] for i in keep], shape[:-1])
      else:
        e = _bcast(e, dims, shape)
      return _settle(_Lanes(e, out_lane, out_aval.dtype), L)
    elif name in ("stack", "concatenate"):
      vs = [_as_lanes(x, L) for x in ins]
      axis = params["axis"] if name == "stack" else params["dimension"]
      if vs[0].lane and axis >= nd - (0 if name == "stack" else 1):
        raise NotImplementedError(f"{name} along the lane axis")
      fn = np.stack if name == "stack" else np.concatenate
      e = fn([x.e for x in vs], axis=axis)
      return _settle(_Lanes(e, vs[0].lane, out_aval.dtype), L)
    else:
      raise NotImplementedError(f"qpjax._lanes: primitive {name!r}")
    return _settle(_Lanes(e, v.lane, out_aval.dtype), L)

  def _reduce(self, name, v, axes, out_aval):
    op = _REDUCE[name]
    nd = v.e.ndim + (1 if v.lane else 0)
    lead_axes = tuple(a for a in axes if not (v.lane and a == nd - 1))
    e = v.e
    if lead_axes:  # a pairwise fold over the entries
      e = np.moveaxis(e, lead_axes, tuple(range(-len(lead_axes), 0)))
      keep = e.shape[:e.ndim - len(lead_axes)]
      flat = e.reshape(keep + (-1,))
      out = _obj(keep)
      for idx in np.ndindex(*keep):
        xs = list(flat[idx])
        while len(xs) > 1:
          xs = [_fold2(op, xs[i], xs[i + 1], self.lanes) if i + 1 < len(xs) else xs[i]
                for i in range(0, len(xs), 2)]
        out[idx] = xs[0]
      e = out
    lane = v.lane
    if v.lane and nd - 1 in axes:
      out = _obj(e.shape)
      for idx in np.ndindex(*e.shape):
        out[idx] = _lane_reduce(name, e[idx], self.lanes)
      e, lane = out, False
    return _settle(_Lanes(e, lane, out_aval.dtype), self.lanes)

  def _while(self, eqn, ins):
    p = eqn.params
    cn, bn = p["cond_nconsts"], p["body_nconsts"]
    cconsts, bconsts, init = ins[:cn], ins[cn:cn + bn], ins[cn + bn:]
    avals = [v.aval for v in eqn.outvars]
    flat0 = [x for v, a in zip(init, avals) for x in self.flatten(v, a)]

    def cond(flat):
      out = self.eval_jaxpr(p["cond_jaxpr"].jaxpr, _consts(p["cond_jaxpr"]),
                            list(cconsts) + self.unflatten(avals, flat))[0]
      return _scalar(out)

    def body(flat):
      outs = self.eval_jaxpr(p["body_jaxpr"].jaxpr, _consts(p["body_jaxpr"]),
                             list(bconsts) + self.unflatten(avals, flat))
      return [x for v, a in zip(outs, avals) for x in self.flatten(v, a)]

    flat = lax.while_loop(cond, body, flat0)
    return self.unflatten(avals, flat)

  def _scan(self, eqn, ins):
    p = eqn.params
    if "num_consts" in p:
      nc, ncar = p["num_consts"], p["num_carry"]
    else:  # jax >= 0.10: the flat counts of (consts, carry, xs)
      consts_ft, carry_ft, _ = p["ft_in"].unpack()
      nc, ncar = len(consts_ft), len(carry_ft)
    length = p["length"]
    consts, carry, xs = ins[:nc], list(ins[nc:nc + ncar]), ins[nc + ncar:]
    body = p["jaxpr"]
    if length <= _SCAN_UNROLL:
      ys_all = []
      for t in (reversed(range(length)) if p["reverse"] else range(length)):
        x_t = [self._index0(x, t) for x in xs]
        outs = self.eval_jaxpr(body.jaxpr, _consts(body), list(consts) + carry + x_t)
        carry, ys = outs[:ncar], outs[ncar:]
        ys_all.append(ys)
      if p["reverse"]:
        ys_all = ys_all[::-1]
      stacked = [self._stack0([ys[k] for ys in ys_all]) for k in range(len(eqn.outvars) - ncar)]
      return carry + stacked
    if xs or len(eqn.outvars) > ncar:
      raise NotImplementedError("a long scan with xs or ys")
    avals = [v.aval for v in eqn.outvars[:ncar]]
    flat0 = [x for v, a in zip(carry, avals) for x in self.flatten(v, a)]

    def step(_, flat):
      outs = self.eval_jaxpr(body.jaxpr, _consts(body), list(consts) + self.unflatten(avals, flat))
      return [x for v, a in zip(outs, avals) for x in self.flatten(v, a)]

    return self.unflatten(avals, lax.fori_loop(0, length, step, flat0))

  def _index0(self, x, t):
    if _is_np(x):
      return np.asarray(x)[t]
    return _settle(_Lanes(x.e[t], x.lane, x.dtype), self.lanes)

  def _stack0(self, vs):
    if all(_is_np(v) for v in vs):
      return np.stack([np.asarray(v) for v in vs])
    vs = [_as_lanes(v, self.lanes) for v in vs]
    return _Lanes(np.stack([v.e for v in vs]), vs[0].lane, vs[0].dtype)


def _consts(closed):
  """A closed jaxpr's constants, as numpy arrays (constants of the evaluation)."""
  return [np.asarray(c) for c in closed.consts]


def _fold2(op, a, b, lanes):
  if _is_np(a) and _is_np(b):
    return np.asarray(op(a, b))
  shape = (lanes,) if (np.shape(a) == (lanes,) or np.shape(b) == (lanes,)) else ()
  dt = a.dtype if hasattr(a, "dtype") else b.dtype
  return op(_dyn(a, dt, shape), _dyn(b, dt, shape))


def _lane_reduce(name, x, lanes):
  """One entry reduced over its lanes."""
  if np.ndim(x) == 0 and name != "reduce_sum":
    return x
  if _is_np(x):
    x = np.broadcast_to(x, (lanes,))
    return np.asarray({"reduce_or": np.any, "reduce_and": np.all, "reduce_max": np.max,
                       "reduce_min": np.min, "reduce_sum": np.sum}[name](x))
  if np.ndim(x) == 0:
    return x * lanes
  if x.dtype == jnp.bool_:  # as an integer max / min (a boolean reduction is not in every kernel language)
    i = x.astype(jnp.int32)
    return (jnp.max(i) if name == "reduce_or" else jnp.min(i)) > 0
  return {"reduce_max": jnp.max, "reduce_min": jnp.min, "reduce_sum": jnp.sum}[name](x)


def _scalar(v):
  if isinstance(v, _Lanes):
    if v.lane or v.e.shape != ():
      raise NotImplementedError("a loop condition that is not a scalar")
    v = v.e[()]
  if _is_np(v):
    return jnp.asarray(bool(v))
  return v
