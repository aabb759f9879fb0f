"""Per-joint limits: positions, velocities and accelerations (SPEC section 2).

`JointLimits` is a frozen dataclass pytree. Every field is a traced leaf, so the
limits can be vmapped (Monte Carlo over acceleration estimates) and differentiated
(tuning `a_max`).

Two ways an instance comes to exist, with different rules:

* **The constructor** ``JointLimits(q_min=..., q_max=..., v_max=..., a_max=..., a_min=None)``
  (and `JointLimits.replace`, which calls it) normalises and validates. It behaves the
  same eagerly and under ``jit``/``vmap``/``grad``: the shapes, the dtype and the default
  ``a_min = -a_max`` are computed the same way for concrete and traced values (with
  ``jnp`` for JAX arrays, with NumPy for host values). Every check whose fields are all
  concrete (not tracers) runs, so a bad concrete value raises `QpjaxError` even when
  another field is traced; checks that involve a tracer are skipped (no exceptions
  inside ``jit``). Concrete JAX arrays stay on their device: they are checked with
  ``jnp`` reductions and one boolean comes back to the host (the offending value is
  only fetched to write the error message).
* **Pytree unflattening** (``jax.tree.map``, outputs of ``vmap``/``scan``/``jit``,
  ``jax.tree_util.tree_unflatten``) does *not* call the constructor: the leaves are
  stored as they are, without conversion or validation, so placeholders (``object()``,
  ``None``) are fine, ``jax.tree.map(lambda *x: jnp.stack(x), *limits_list)`` gives a
  batched `JointLimits` and ``jax.tree.map(lambda x: x[i], batched)`` one of them.
  (This is why the class is registered with `jax.tree_util.register_pytree_with_keys`
  rather than `register_dataclass`, whose unflattening calls the constructor.)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from qpjax.errors import QpjaxError

_FIELDS = ("q_min", "q_max", "v_max", "a_max", "a_min")
_SCALARS = (bool, int, float)  # Python scalars: weakly typed, as in jnp


def _input(field: str, x):
  """A JAX array (concrete or traced) or a Python scalar as given; anything else as NumPy."""
  if isinstance(x, _SCALARS):
    return x
  if not isinstance(x, jax.Array):
    try:
      x = np.asarray(x)
    except (TypeError, ValueError) as e:
      raise QpjaxError(f"JointLimits: {field} is not a real array: {e}") from None
  if not any(jnp.issubdtype(x.dtype, k) for k in (jnp.floating, jnp.integer, jnp.bool_)):
    raise QpjaxError(f"JointLimits: {field} must be real numbers, got dtype {x.dtype}")
  return x


def _layout(vals: dict) -> tuple[tuple[int, ...], np.dtype]:
  """The common (..., n) shape and the floating dtype of the fields (static information only)."""
  shapes = {f: np.shape(v) for f, v in vals.items()}
  vec = [f for f in _FIELDS if f in vals and len(shapes[f]) >= 1]
  n = shapes[vec[0]][-1] if vec else 1
  for f in vec:
    if shapes[f][-1] != n:
      raise QpjaxError(
          f"JointLimits: shape mismatch, {vec[0]} has {n} joints but {f} has {shapes[f][-1]}")
  try:
    shape = np.broadcast_shapes(*shapes.values(), (n,))
  except ValueError as e:
    raise QpjaxError(f"JointLimits: fields do not broadcast to a common (..., n) shape: {e}") from None
  # jnp promotion (Python scalars are weak), at least float32; the weak 0.0 makes integer
  # input the default float (float64 with x64, else float32).
  dtype = jnp.promote_types(jnp.result_type(*vals.values(), 0.0), jnp.float32)
  return shape, np.dtype(dtype)


def _convert(x, shape, dtype):
  """x broadcast to `shape` with `dtype`: NumPy for host input, jnp for JAX arrays (no copy if already so)."""
  if not isinstance(x, jax.Array):
    return np.broadcast_to(np.asarray(x, dtype), shape)
  if x.shape == tuple(shape) and x.dtype == dtype and not jax.typeof(x).weak_type:
    return x
  return jnp.broadcast_to(x.astype(dtype), shape)


def _checks(v: dict, xp):
  """(field, bad mask, message) for every check whose fields are all in `v` (order = priority)."""
  out = [(f, ~xp.isfinite(v[f]), "is not finite") for f in _FIELDS if f in v]
  if "q_min" in v and "q_max" in v:
    out.append(("q_min", v["q_min"] >= v["q_max"], "must be < q_max"))
  for f, bad, what in (("v_max", lambda a: a <= 0, "must be > 0"),
                       ("a_max", lambda a: a <= 0, "must be > 0"),
                       ("a_min", lambda a: a >= 0, "must be < 0")):
    if f in v:
      out.append((f, bad(v[f]), what))
  return out


@jax.jit
def _any_bad(v: dict) -> jax.Array:
  """() bool: some check fails (device-side; one boolean goes back to the host)."""
  bad = [jnp.any(m) for _, m, _ in _checks(v, jnp)]
  return jnp.any(jnp.stack(bad))


def _validate(arrs: dict) -> None:
  """Run every check whose fields are concrete; raise `QpjaxError` naming the first failure."""
  conc = {f: a for f, a in arrs.items() if not isinstance(a, jax.core.Tracer)}
  if not conc:
    return
  if any(isinstance(a, jax.Array) for a in conc.values()):
    if not bool(_any_bad(conc)):
      return
    conc = {f: np.asarray(a) for f, a in conc.items()}  # error path only
  for field, bad, what in _checks(conc, np):
    if bad.any():
      at = tuple(int(i) for i in np.argwhere(bad)[0])
      raise QpjaxError(f"JointLimits: joint {at[-1]}: {field} = {conc[field][at]!r} {what}")


def _unflatten(_, leaves) -> "JointLimits":
  out = object.__new__(JointLimits)
  for f, x in zip(_FIELDS, leaves):
    object.__setattr__(out, f, x)
  return out


@dataclasses.dataclass(frozen=True, init=False)
class JointLimits:
  r"""Joint limits of an n-joint robot, all shaped (n,).

  Attributes:
    q_min, q_max: position limits [rad] (or [m] for prismatic joints), q_min < q_max.
    v_max: velocity limit [rad/s] > 0; the velocity box is [-v_max, v_max].
    a_max: acceleration limit [rad/s^2] > 0 (the largest velocity increase per second).
    a_min: deceleration limit [rad/s^2] < 0 (the largest velocity decrease per second);
      defaults to -a_max (symmetric limits).

  Scalars broadcast to the length of the vector fields; leading batch axes (..., n)
  are allowed (stacked limits for vmapped episodes). All fields get one floating dtype,
  the ``jnp`` promotion of the inputs (Python scalars are weak: float32 arrays with
  ``v_max=1.0`` stay float32), at least float32; integer input gives the default float.
  Invalid concrete values raise `QpjaxError` (a `ValueError`) naming the field and the
  joint (see the module docstring for traced values and for pytree unflattening, which
  skips the constructor).

  Example:
    >>> import qpjax
    >>> lim = qpjax.JointLimits(q_min=[-1., -2.], q_max=[1., 2.], v_max=1.0, a_max=5.0)
    >>> lim.a_min.tolist()
    [-5.0, -5.0]
  """

  q_min: jax.Array
  q_max: jax.Array
  v_max: jax.Array
  a_max: jax.Array
  a_min: jax.Array

  def __init__(self, q_min, q_max, v_max, a_max, a_min=None):
    given = dict(q_min=q_min, q_max=q_max, v_max=v_max, a_max=a_max)
    if a_min is not None:
      given["a_min"] = a_min
    vals = {f: _input(f, x) for f, x in given.items()}
    shape, dtype = _layout(vals)
    # Concrete JAX values stay concrete (and checkable) even inside an outer jit trace;
    # operations on tracers are staged as usual.
    with jax.ensure_compile_time_eval():
      arrs = {f: _convert(x, shape, dtype) for f, x in vals.items()}
      if "a_min" not in arrs:
        arrs["a_min"] = -arrs["a_max"]
      if any(isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer) for x in arrs.values()):
        arrs = {f: jnp.asarray(x) for f, x in arrs.items()}  # checked on the device, moved once
      _validate(arrs)
      for f in _FIELDS:
        object.__setattr__(self, f, jnp.asarray(arrs[f]))

  @property
  def n(self) -> int:
    """The number of joints (the last axis)."""
    return self.q_min.shape[-1]

  def replace(self, **changes) -> "JointLimits":
    """A copy with some fields changed, through the constructor (normalised; concrete values validated)."""
    return dataclasses.replace(self, **changes)


jax.tree_util.register_pytree_with_keys(
    JointLimits,
    lambda x: (tuple((jax.tree_util.GetAttrKey(f), getattr(x, f)) for f in _FIELDS), None),
    _unflatten,
    flatten_func=lambda x: (tuple(getattr(x, f) for f in _FIELDS), None),
)
