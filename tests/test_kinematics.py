"""Tests of qpjax.kinematics against finite differences on a toy 7-joint chain."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpjax import kinematics as kin

# 7 revolute joints, alternating z / y axes, with link offsets (a rough 7-DOF arm).
AXES = np.array([[0, 0, 1], [0, 1, 0]] * 3 + [[0, 0, 1]], dtype=float)
OFFSETS = np.array([[0.0, 0.0, 0.3], [0.05, 0.0, 0.25], [0.0, 0.04, 0.25], [0.03, 0.0, 0.2],
                    [0.0, 0.0, 0.15], [0.02, 0.03, 0.1], [0.0, 0.0, 0.08]])
TOOL = np.array([0.01, 0.02, 0.05])


@jax.jit
def chain_J(q):
  return kin.serial_chain(q, AXES, OFFSETS, TOOL)[2]


@jax.jit
def chain_p(q):
  return kin.serial_chain(q, AXES, OFFSETS, TOOL)[0]


@pytest.fixture(scope="module")
def qs():
  rng = np.random.default_rng(0)
  return rng.uniform(-1.5, 1.5, size=(5, 7))


def _fd(f, q, eps=1e-6):
  cols = []
  for k in range(q.shape[0]):
    e = np.zeros_like(q)
    e[k] = eps
    cols.append((np.asarray(f(q + e)) - np.asarray(f(q - e))) / (2 * eps))
  return np.stack(cols)  # (k, ...)


def test_serial_chain_jacobian_matches_position_derivative(qs):
  for q in qs:
    J = np.asarray(chain_J(jnp.asarray(q)))
    dp = _fd(lambda x: chain_p(jnp.asarray(x)), q)  # (n, 3)
    np.testing.assert_allclose(J[:3], dp.T, atol=1e-8)
    assert np.allclose(np.linalg.norm(J[3:], axis=0), 1.0)


def test_jacobian_derivative_matches_finite_differences(qs):
  f = jax.jit(kin.jacobian_derivative)
  for q in qs:
    dJ = np.asarray(f(chain_J(jnp.asarray(q))))
    fd = _fd(lambda x: chain_J(jnp.asarray(x)), q)  # (k, 6, n)
    assert dJ.shape == (7, 6, 7)
    np.testing.assert_allclose(dJ, fd, atol=1e-7)


def test_manipulability_matches_det():
  rng = np.random.default_rng(1)
  J = rng.normal(size=(6, 7))
  assert np.isclose(float(kin.manipulability(jnp.asarray(J))), np.sqrt(np.linalg.det(J @ J.T)))
  assert float(kin.manipulability(jnp.asarray(J[:, :5]))) == 0.0  # more rows than columns
  assert float(kin.manipulability(jnp.zeros((6, 7)))) == 0.0


def test_manipulability_gradient_matches_fd_and_trace_formula(qs):
  g = jax.jit(kin.manipulability_gradient)
  w_of_q = lambda x: kin.manipulability(chain_J(jnp.asarray(x)))
  for q in qs:
    J = chain_J(jnp.asarray(q))
    grad = np.asarray(g(J))
    np.testing.assert_allclose(grad, _fd(w_of_q, q), atol=1e-7)
    Jn = np.asarray(J)
    dJ = np.asarray(kin.jacobian_derivative(J))
    w = np.sqrt(np.linalg.det(Jn @ Jn.T))
    M = np.linalg.inv(Jn @ Jn.T)
    trace = np.array([w * np.trace(M @ dJ[k] @ Jn.T) for k in range(7)])
    np.testing.assert_allclose(grad, trace, atol=1e-9)


def test_singular_and_degenerate_inputs_are_finite():
  q = jnp.zeros(7)  # stretched-out chain: nearly singular
  J = chain_J(q)
  J_sing = J.at[:, 1].set(J[:, 3])  # two equal columns: rank deficient
  for JJ in (J, J_sing, jnp.zeros((6, 7)), jnp.zeros((6, 7)).at[0, 0].set(1.0)):
    assert np.all(np.isfinite(np.asarray(kin.manipulability_gradient(JJ))))
    assert np.all(np.isfinite(np.asarray(kin.jacobian_derivative(JJ))))
  np.testing.assert_array_equal(np.asarray(kin.manipulability_gradient(jnp.zeros((6, 7)))), 0.0)


def test_vmap_jit_float32(qs):
  Js = jax.vmap(chain_J)(jnp.asarray(qs, jnp.float32))
  assert Js.dtype == jnp.float32
  g = jax.jit(jax.vmap(kin.manipulability_gradient))(Js)
  w = jax.jit(jax.vmap(kin.manipulability))(Js)
  dJ = jax.jit(jax.vmap(kin.jacobian_derivative))(Js)
  assert g.dtype == w.dtype == dJ.dtype == jnp.float32
  assert g.shape == (5, 7) and w.shape == (5,) and dJ.shape == (5, 7, 6, 7)
  g64 = jax.jit(jax.vmap(kin.manipulability_gradient))(jnp.asarray(Js, jnp.float64))
  np.testing.assert_allclose(np.asarray(g), np.asarray(g64), rtol=1e-3, atol=1e-5)
