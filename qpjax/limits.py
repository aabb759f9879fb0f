"""Per-joint limits: positions, velocities and accelerations (SPEC section 2).

`JointLimits` is a frozen dataclass pytree. Every field is a traced leaf, so the
limits can be vmapped (Monte Carlo over acceleration estimates) and differentiated
(tuning `a_max`). Values are validated when the object is built from concrete
values; inside `jit`/`vmap` (tracers) no validation happens.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from qpjax.errors import QpjaxError

_FIELDS = ("q_min", "q_max", "v_max", "a_max", "a_min")


def _is_concrete(x) -> bool:
  if isinstance(x, jax.core.Tracer):
    return False
  return isinstance(x, (np.ndarray, jax.Array, list, tuple, float, int, np.generic))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class JointLimits:
  r"""Joint limits of an n-joint robot, all shaped (n,).

  Attributes:
    q_min, q_max: position limits [rad] (or [m] for prismatic joints), q_min < q_max.
    v_max: velocity limit [rad/s] > 0; the velocity box is [-v_max, v_max].
    a_max: acceleration limit [rad/s^2] > 0 (the largest velocity increase per second).
    a_min: deceleration limit [rad/s^2] < 0 (the largest velocity decrease per second);
      defaults to -a_max (symmetric limits).

  Scalars broadcast to the length of the vector fields; leading batch axes (..., n)
  are allowed (stacked limits for vmapped episodes). Invalid values raise
  `QpjaxError` (a `ValueError`) naming the field and the joint.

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
  a_min: jax.Array | None = None

  def __post_init__(self):
    vals = {f: getattr(self, f) for f in _FIELDS}
    if vals["a_min"] is None and _is_concrete(vals["a_max"]):
      vals["a_min"] = -np.asarray(vals["a_max"], dtype=np.result_type(np.asarray(vals["a_max"]), np.float32))
      object.__setattr__(self, "a_min", vals["a_min"])
    if not all(_is_concrete(v) for v in vals.values()):
      return  # tracers or pytree placeholders: built by JAX, not by a user
    arrs = {f: np.asarray(v) for f, v in vals.items()}
    vec = [f for f, a in arrs.items() if a.ndim >= 1]
    n = arrs[vec[0]].shape[-1] if vec else 1
    for f in vec:
      if arrs[f].shape[-1] != n:
        raise QpjaxError(
            f"JointLimits: shape mismatch, {vec[0]} has {n} joints but {f} has {arrs[f].shape[-1]}")
    try:
      shape = np.broadcast_shapes(*[a.shape for a in arrs.values()], (n,))
    except ValueError as e:
      raise QpjaxError(f"JointLimits: fields do not broadcast to a common (..., n) shape: {e}") from None
    dtype = np.result_type(*[a.dtype for a in arrs.values()], np.float32)
    if not np.issubdtype(dtype, np.floating):
      dtype = np.float32
    arrs = {f: np.broadcast_to(a, shape).astype(dtype) for f, a in arrs.items()}

    def check(field, bad, what):
      idx = np.argwhere(bad)
      if idx.size:
        at = tuple(int(i) for i in idx[0])
        raise QpjaxError(f"JointLimits: joint {at[-1]}: {field} = {arrs[field][at]!r} {what}")

    for f in _FIELDS:
      check(f, ~np.isfinite(arrs[f]), "is not finite")
    check("q_min", arrs["q_min"] >= arrs["q_max"], "must be < q_max")
    check("v_max", arrs["v_max"] <= 0, "must be > 0")
    check("a_max", arrs["a_max"] <= 0, "must be > 0")
    check("a_min", arrs["a_min"] >= 0, "must be < 0")
    for f in _FIELDS:
      object.__setattr__(self, f, jax.numpy.asarray(arrs[f]))

  @property
  def n(self) -> int:
    return self.q_min.shape[-1]

  def replace(self, **changes) -> "JointLimits":
    return dataclasses.replace(self, **changes)
