r"""Pure maths on a geometric Jacobian: its derivative, manipulability and its gradient.

Everything here works from the (6, n) geometric Jacobian ``J`` of a serial chain of
revolute joints alone (world frame; rows: linear velocity of the tool point, then
angular velocity), with no robot model. Column i of J is ``[z_i x (p_e - p_i); z_i]``
with z_i the world axis of joint i, p_i a point on it and p_e the tool point.

* `jacobian_derivative` — :math:`\partial J / \partial q_k`, (n, 6, n), from J alone
  (e.g. Bruyninckx & De Schutter's closed form for revolute chains): for column i
  with :math:`z_i = J_{3:, i}`, :math:`J_{v,i} = J_{:3, i}`

  .. math::
     k \le i:\ \partial J_{v,i}/\partial q_k = z_k \times J_{v,i},\quad
     \partial z_i/\partial q_k = z_k \times z_i; \qquad
     k > i:\ \partial J_{v,i}/\partial q_k = z_i \times J_{v,k},\quad
     \partial z_i/\partial q_k = 0.

* `manipulability` — Yoshikawa's :math:`w = \sqrt{\det(J J^T)}` (0 when J has more
  rows than columns, since then J Jᵀ is singular).
* `manipulability_gradient` — :math:`\partial w/\partial q_k = w\,
  \mathrm{tr}((J J^T)^{-1} \partial_k J\, J^T)`, computed in the division-free form
  :math:`\sum_i (\prod_{j \ne i} \sigma_j)\, u_i^T \partial_k J\, v_i` from the SVD
  :math:`J = U \Sigma V^T` (the two are equal when J has full row rank). It is finite
  at singularities: where one singular value vanishes it returns the one-sided
  derivative of :math:`w = \prod \sigma` along the SVD's sign choice, and 0 where two or
  more vanish (w is then flat to first order).
* `serial_chain` — forward kinematics and geometric Jacobian of a toy revolute chain
  (axes and link offsets given), a reference model for tests and examples.

All functions are pure JAX, jit/vmap-able, float32 and float64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qpjax.errors import QpjaxError


def _split(J: jax.Array) -> tuple[jax.Array, jax.Array]:
  if J.ndim != 2 or J.shape[0] != 6:
    raise QpjaxError(f"J must be a (6, n) geometric Jacobian, got shape {J.shape}")
  return J[:3].T, J[3:].T  # (n, 3) linear columns, (n, 3) joint axes


def jacobian_derivative(J: jax.Array) -> jax.Array:
  r"""∂J/∂q of a revolute serial chain, from its (6, n) geometric Jacobian alone.

  Args:
    J: (6, n) geometric Jacobian (world frame; linear rows of the tool point, then
      angular rows). Every joint is assumed revolute.

  Returns:
    dJ: (n, 6, n) with ``dJ[k] = ∂J/∂q_k``.
  """
  J = jnp.asarray(J)
  jv, z = _split(J)
  n = J.shape[1]
  # [k, i] entries.
  zk_x_jvi = jnp.cross(z[:, None, :], jv[None, :, :])  # z_k × Jv_i
  zk_x_zi = jnp.cross(z[:, None, :], z[None, :, :])  # z_k × z_i
  zi_x_jvk = jnp.cross(z[None, :, :], jv[:, None, :])  # z_i × Jv_k
  k_le_i = (jnp.arange(n)[:, None] <= jnp.arange(n)[None, :])[..., None]
  d_lin = jnp.where(k_le_i, zk_x_jvi, zi_x_jvk)  # (k, i, 3)
  d_ang = jnp.where(k_le_i, zk_x_zi, jnp.zeros_like(zk_x_zi))
  return jnp.concatenate([d_lin, d_ang], axis=-1).transpose(0, 2, 1)  # (k, 6, i)


def manipulability(J: jax.Array) -> jax.Array:
  r"""Yoshikawa's manipulability :math:`w = \sqrt{\det(J J^T)}` = product of J's singular values.

  Works for any (m, n) matrix; returns 0 when m > n (J Jᵀ is then singular). Computed
  from the singular values, so never negative or NaN for finite J.
  """
  J = jnp.asarray(J)
  m, n = J.shape
  if m > n:
    return jnp.zeros((), J.dtype)
  s = jnp.linalg.svd(J, compute_uv=False)
  return jnp.prod(s)


def _exclusive_products(s: jax.Array) -> jax.Array:
  """c_i = prod_{j != i} s_j, without division."""
  one = jnp.ones((1,), s.dtype)
  left = jnp.cumprod(jnp.concatenate([one, s[:-1]]))
  right = jnp.cumprod(jnp.concatenate([one, s[::-1][:-1]]))[::-1]
  return left * right


def manipulability_gradient(J: jax.Array, dJ: jax.Array | None = None) -> jax.Array:
  r"""∂w/∂q for :math:`w = \sqrt{\det(J J^T)}`, shape (n,).

  Equals :math:`w\,\mathrm{tr}((J J^T)^{-1} \partial_k J\, J^T)` when J has full row
  rank; computed as :math:`\sum_i (\prod_{j\ne i}\sigma_j)\, u_i^T \partial_k J\, v_i`,
  which needs no inverse and stays finite at singularities (see the module docstring).

  Args:
    J: (6, n) geometric Jacobian of a revolute chain (or any (m, n) with m <= n when
      dJ is given).
    dJ: optional (n, m, n) ∂J/∂q_k; defaults to `jacobian_derivative(J)`.

  Returns:
    (n,) gradient; zeros when m > n.
  """
  J = jnp.asarray(J)
  if dJ is None:
    dJ = jacobian_derivative(J)
  m, n = J.shape
  if m > n:
    return jnp.zeros((dJ.shape[0],), J.dtype)
  U, s, Vt = jnp.linalg.svd(J, full_matrices=False)  # (m, m), (m,), (m, n)
  dsigma = jnp.einsum("ai,kab,ib->ki", U, dJ, Vt)  # (n_k, m): dσ_i/dq_k
  return dsigma @ _exclusive_products(s)


def _rotation(axis: jax.Array, angle: jax.Array) -> jax.Array:
  """Rodrigues rotation matrix about a unit axis."""
  a = axis / jnp.linalg.norm(axis)
  K = jnp.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]], dtype=angle.dtype)
  eye = jnp.eye(3, dtype=angle.dtype)
  return eye + jnp.sin(angle) * K + (1.0 - jnp.cos(angle)) * (K @ K)


def serial_chain(q: jax.Array, axes: jax.Array, offsets: jax.Array,
                 tool: jax.Array | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
  r"""Forward kinematics and geometric Jacobian of a toy revolute chain.

  Frame 0 is the world. Joint i rotates by q_i about ``axes[i]`` (expressed in frame
  i), then frame i+1 is reached by translating ``offsets[i]`` (in the rotated frame).
  The tool point is ``tool`` (default 0) in the last frame.

  Args:
    q: (n,) joint angles.
    axes: (n, 3) joint axes in their local frames.
    offsets: (n, 3) link offsets.
    tool: optional (3,) tool point in the last frame.

  Returns:
    p: (3,) tool point in the world, R: (3, 3) tool orientation,
    J: (6, n) geometric Jacobian (linear rows of the tool point, then angular rows).
  """
  q = jnp.asarray(q)
  dt = q.dtype
  axes = jnp.asarray(axes, dt)
  offsets = jnp.asarray(offsets, dt)
  R = jnp.eye(3, dtype=dt)
  p = jnp.zeros(3, dt)
  zs, ps = [], []
  for i in range(q.shape[0]):
    zs.append(R @ (axes[i] / jnp.linalg.norm(axes[i])))
    ps.append(p)
    R = R @ _rotation(axes[i], q[i])
    p = p + R @ offsets[i]
  if tool is not None:
    p = p + R @ jnp.asarray(tool, dt)
  z = jnp.stack(zs)
  pj = jnp.stack(ps)
  jv = jnp.cross(z, p[None, :] - pj)
  return p, R, jnp.concatenate([jv.T, z.T], axis=0)
