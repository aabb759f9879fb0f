"""Tests of the four baseline controllers (qpjax.baselines, SPEC section 6)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qpjax import JointLimits
from qpjax import baselines as bl
from qpjax import kinematics as kin

H = 0.01
N = 7
CONTROLLERS = {
    "inverse_jacobian": bl.inverse_jacobian,
    "weighted_least_norm": bl.weighted_least_norm,
    "gradient_projection": bl.gradient_projection,
    "iterative_gpm": bl.iterative_gpm,
}

# Toy 7-joint chain (alternating z / y axes, link offsets), as in test_kinematics.
AXES = np.array([[0, 0, 1], [0, 1, 0]] * 3 + [[0, 0, 1]], dtype=float)
OFFSETS = np.array([[0.0, 0.0, 0.3], [0.05, 0.0, 0.25], [0.0, 0.04, 0.25], [0.03, 0.0, 0.2],
                    [0.0, 0.0, 0.15], [0.02, 0.03, 0.1], [0.0, 0.0, 0.08]])


def fk(q):
  p, _, J = kin.serial_chain(q, AXES, OFFSETS)
  return p, J


@pytest.fixture(scope="module")
def jitted():
  return {k: jax.jit(f) for k, f in CONTROLLERS.items()}


def wide_limits(dtype=np.float64):
  return JointLimits(q_min=np.full(N, -2.0, dtype), q_max=np.full(N, 2.0, dtype),
                     v_max=np.ones(N, dtype), a_max=np.full(N, 5.0, dtype))


def random_problem(seed, m=3, n=N):
  rng = np.random.default_rng(seed)
  return rng.normal(size=(m, n)), rng.normal(size=m), rng.uniform(-1.0, 1.0, n), rng.normal(size=n)


# ---------------------------------------------------------------------------- inverse Jacobian


@pytest.mark.parametrize("m", [3, 6, 7])
def test_inverse_jacobian_is_least_norm_solution(jitted, m):
  A, b, q, qdp = random_problem(m, m=m)
  qd, info = jitted["inverse_jacobian"](wide_limits(), q, qdp, A, b, H)
  ref = np.linalg.lstsq(A, b, rcond=None)[0]
  np.testing.assert_allclose(np.asarray(qd), ref, atol=1e-10)
  np.testing.assert_allclose(np.asarray(qd), A.T @ np.linalg.solve(A @ A.T, b), atol=1e-10)
  assert not bool(info.fallback) and int(info.rank) == m and float(info.residual) < 1e-10


def test_pinv_damping_and_rank():
  A = np.array([[1.0, 0.0, 0.0], [0.0, 1e-3, 0.0]])
  Ap, rank = bl.pinv(jnp.asarray(A))
  np.testing.assert_allclose(np.asarray(Ap), np.linalg.pinv(A), rtol=1e-12)
  assert int(rank) == 2
  Ap, _ = bl.pinv(jnp.asarray(A), damping=1e-2)
  assert float(Ap[1, 1]) == pytest.approx(1e-3 / (1e-6 + 1e-4))
  Ap, rank = bl.pinv(jnp.asarray(A), rcond=1e-2)
  assert int(rank) == 1 and float(Ap[1, 1]) == 0.0


# ---------------------------------------------------------------------------- WLN


def test_wln_weights_match_formula():
  lim = JointLimits(q_min=[-1.0, -2.0, 0.0, -1.0, -1.0], q_max=[1.0, 1.0, 3.0, 1.0, 1.0],
                    v_max=1.0, a_max=1.0)
  q = np.array([0.7, -1.5, 2.9, 0.0, -0.95])
  qdp = np.array([0.3, -0.2, -0.1, 0.5, 0.2])  # toward, toward, away, (mid), away
  lo, hi = np.asarray(lim.q_min), np.asarray(lim.q_max)
  dH = (hi - lo) ** 2 * (2 * q - hi - lo) / (4 * (hi - q) ** 2 * (q - lo) ** 2)
  np.testing.assert_allclose(np.asarray(bl.wln_gradient(lim, q)), dH, rtol=1e-12)
  # Finite-difference check of dH against H itself.
  Hf = lambda x: np.sum((hi - lo) ** 2 / (4 * (hi - x) * (x - lo)))
  eps = 1e-7
  fd = [(Hf(q + eps * e) - Hf(q - eps * e)) / (2 * eps) for e in np.eye(5)]
  np.testing.assert_allclose(dH, fd, rtol=1e-5, atol=1e-6)
  expected = np.where(np.sign(qdp) == np.sign(dH), 1 + np.abs(dH), 1.0)
  w = np.asarray(bl.wln_weights(lim, q, qdp))
  np.testing.assert_allclose(w, expected, rtol=1e-12)
  assert w[0] > 1 and w[1] > 1 and w[2] == 1 and w[3] == 1 and w[4] == 1


def test_wln_equals_weighted_formula(jitted):
  A, b, _, _ = random_problem(11)
  lim = wide_limits()
  q = np.array([1.7, -1.8, 0.3, 1.9, -0.2, 0.0, 1.2])
  qdp = np.array([1.0, -1.0, 1.0, 1.0, -1.0, 1.0, -1.0])
  qd, info = jitted["weighted_least_norm"](lim, q, qdp, A, b, H)
  Winv = np.diag(1.0 / np.asarray(bl.wln_weights(lim, q, qdp)))
  ref = Winv @ A.T @ np.linalg.solve(A @ Winv @ A.T, b)
  np.testing.assert_allclose(np.asarray(qd), ref, atol=1e-10)
  np.testing.assert_allclose(A @ np.asarray(qd), b, atol=1e-10)
  assert bool(info.active[0]) and bool(info.active[3]) and not bool(info.active[6])


# Toy redundant task: the 7-joint chain's tool position (m = 3) servoed to a target.
# Joint 0's limits are set so that the inverse Jacobian takes it through its critical area.
Q0 = np.array([-0.2175, 0.0335, -0.1387, 0.1736, 0.4757, 0.9125, -0.4316])
DP = np.array([-0.0239, 0.0958, -0.02])
SIM_LIMITS = JointLimits(q_min=np.r_[-1.218, np.full(6, -3.0)], q_max=np.r_[-0.053, np.full(6, 3.0)],
                         v_max=1.0, a_max=5.0)


@functools.partial(jax.jit, static_argnums=0)
def simulate(ctrl, lim, steps=300):
  q0 = jnp.asarray(Q0)
  target = fk(q0)[0] + jnp.asarray(DP)

  def step(carry, _):
    q, qdp = carry
    p, J = fk(q)
    qd, info = ctrl(lim, q, qdp, J[:3], 2.0 * (target - p), H, J=J)
    return (q + H * qd, qd), (q, jnp.linalg.norm(target - p), info.fallback)

  _, out = jax.lax.scan(step, (q0, jnp.zeros(N)), None, length=steps)
  return out


def test_wln_approaches_limit_more_slowly_than_inverse_jacobian():
  res = {}
  for name in ("inverse_jacobian", "weighted_least_norm", "iterative_gpm"):
    qs, err, fb = simulate(CONTROLLERS[name], SIM_LIMITS)
    qt = np.abs(np.asarray(bl.normalized_joints(SIM_LIMITS, qs)))[:, 0]
    res[name] = qt
    assert float(err[-1]) < 1e-3 and not np.any(np.asarray(fb)), name  # the task is done
  ij, wln = res["inverse_jacobian"], res["weighted_least_norm"]
  assert ij.max() > 0.95 and wln.max() < 0.8  # IJ gets much closer to the limit
  first_ij = int(np.argmax(ij > 0.8))
  assert first_ij < 50 and np.all(wln[: first_ij + 1] < ij[: first_ij + 1] + 1e-12)
  # Iterative GPM stops joint 0 at the border of its critical area.
  assert res["iterative_gpm"].max() < 0.81


# ---------------------------------------------------------------------------- GPM


def test_gpm_secondary_motion_in_null_space(jitted):
  A, b, _, qdp = random_problem(5)
  lim = wide_limits()
  q = np.array([1.9, -1.85, 0.0, 0.5, 1.7, -0.1, 0.2])  # joints 0, 1, 4 past the threshold
  J = np.random.default_rng(6).normal(size=(6, N)) * 0.1  # a poorly conditioned "robot"
  for kwargs in ({}, {"J": J}, {"J": J, "kappa": 5.0, "singularity_gain": 1.0}):
    qd, info = jitted["gradient_projection"](lim, q, qdp, A, b, H, **kwargs)
    qd_ij, _ = jitted["inverse_jacobian"](lim, q, qdp, A, b, H)
    sec = np.asarray(qd) - np.asarray(qd_ij)
    assert np.linalg.norm(sec) > 1e-3
    np.testing.assert_allclose(A @ sec, 0.0, atol=1e-10)
    np.testing.assert_allclose(A @ np.asarray(qd), b, atol=1e-10)
    assert not bool(info.fallback)
  np.testing.assert_array_equal(np.asarray(info.active), [1, 1, 0, 0, 1, 0, 0])
  # Joint-limit term alone: the secondary motion decreases V (descent in the null space).
  qd, _ = jitted["gradient_projection"](lim, q, qdp, A, b, H, singularity_gain=0.0)
  g = np.asarray(bl.joint_limit_cost_gradient(lim, q))
  assert float(g @ (np.asarray(qd) - np.asarray(qd_ij))) < 0
  # kappa = 0 is the inverse Jacobian.
  qd0, _ = jitted["gradient_projection"](lim, q, qdp, A, b, H, kappa=0.0)
  np.testing.assert_allclose(np.asarray(qd0), np.asarray(qd_ij), atol=1e-12)


def test_joint_limit_cost_gradient_matches_cost():
  lim = wide_limits()
  q = np.array([1.9, -1.85, 0.0, 0.5, 1.7, -0.1, 1.6])
  lo, hi = -2 + 0.4, 2 - 0.4
  V = lambda x: 0.5 * np.sum((np.maximum(x - hi, 0) + np.minimum(x - lo, 0)) ** 2 / 4.0)
  eps = 1e-7
  fd = [(V(q + eps * e) - V(q - eps * e)) / (2 * eps) for e in np.eye(N)]
  np.testing.assert_allclose(np.asarray(bl.joint_limit_cost_gradient(lim, q)), fd, atol=1e-6)


def test_singularity_cost_descent_increases_manipulability():
  q = jnp.array([0.0, 0.05, 0.0, 0.05, 0.0, 0.05, 0.0])  # nearly stretched: w small
  _, J = fk(q)
  w = float(kin.manipulability(J))
  g = bl.singularity_cost_gradient(J, gain=1.0, threshold=10 * w)
  assert np.linalg.norm(np.asarray(g)) > 0
  step = -1e-4 * np.asarray(g) / np.linalg.norm(np.asarray(g))
  assert float(kin.manipulability(fk(q + step)[1])) > w
  assert np.all(np.asarray(bl.singularity_cost_gradient(J, threshold=0.5 * w)) == 0)  # inactive


# ---------------------------------------------------------------------------- iterative GPM


def test_iterative_gpm_stops_critical_joint_and_keeps_task(jitted):
  A, b, _, qdp = random_problem(7)
  lim = wide_limits()
  qd_ij = np.linalg.pinv(A) @ b
  q = np.zeros(N)
  # Put the two fastest joints in their critical area, on the side they move toward.
  idx = np.argsort(-np.abs(qd_ij))[:2]
  q[idx] = 1.8 * np.sign(qd_ij[idx])  # q̃ = 0.9
  qd, info = jitted["iterative_gpm"](lim, q, qdp, A, b, H)
  qd = np.asarray(qd)
  np.testing.assert_allclose(qd[idx], 0.0, atol=1e-10)
  np.testing.assert_allclose(A @ qd, b, atol=1e-10)
  assert set(np.flatnonzero(np.asarray(info.active))) >= set(idx.tolist())
  qt = np.asarray(bl.normalized_joints(lim, q))
  assert not np.any((np.abs(qt) > 0.8) & (qd * qt > 1e-9))  # no critical joint moves toward its limit
  # Moving away from the limit: nothing to do, the answer is the inverse Jacobian.
  q_away = np.zeros(N)
  q_away[idx] = -1.8 * np.sign(qd_ij[idx])
  qd, info = jitted["iterative_gpm"](lim, q_away, qdp, A, b, H)
  np.testing.assert_allclose(np.asarray(qd), qd_ij, atol=1e-10)
  assert not np.any(np.asarray(info.active))


def test_iterative_gpm_without_redundancy_keeps_task(jitted):
  A, b, _, qdp = random_problem(8, m=N)  # square: empty null space
  lim = wide_limits()
  qd_ij = np.linalg.solve(A, b)
  q = np.zeros(N)
  j = int(np.argmax(np.abs(qd_ij)))
  q[j] = 1.8 * np.sign(qd_ij[j])
  qd, info = jitted["iterative_gpm"](lim, q, qdp, A, b, H)
  np.testing.assert_allclose(np.asarray(qd), qd_ij, atol=1e-9)  # cannot stop it without breaking the task
  assert not bool(info.fallback)


# ---------------------------------------------------------------------------- robustness


def degenerate_cases():
  _, J_stretched = fk(jnp.zeros(N))  # joints 0, 2, 4, 6 coaxial-ish: singular
  J_stretched = np.asarray(J_stretched)
  A_rank = np.random.default_rng(9).normal(size=(3, N))
  A_rank[2] = 2 * A_rank[1]  # rank deficient
  tiny = np.random.default_rng(10).normal(size=(6, N))
  tiny[:, 3:] = 0.0
  tiny[5] = 1e-9 * tiny[4] + 1e-12  # near-singular: huge but finite velocities
  b6 = np.ones(6)
  return {
      "singular_J": (J_stretched, b6, None, False),
      "rank_deficient": (A_rank, np.ones(3), J_stretched, False),
      "near_singular": (tiny, b6, None, False),
      "zero": (np.zeros((6, N)), b6, None, False),
      "nan_A": (np.full((6, N), np.nan), b6, None, True),
      "inf_b": (J_stretched, np.array([np.inf, 0, 0, 0, 0, 0]), None, True),
      "nan_J": (J_stretched[:3], np.ones(3), np.full((6, N), np.nan), True),
  }


@pytest.mark.parametrize("case", list(degenerate_cases()))
@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_outputs_finite_at_degenerate_inputs(jitted, name, case):
  A, b, J, expect_fallback = degenerate_cases()[case]
  lim = wide_limits()
  q = np.array([1.9, -1.85, 0.0, 0.5, 1.7, -0.1, 0.2])
  qd, info = jitted[name](lim, q, np.ones(N), A, b, H, J=J)
  qd = np.asarray(qd)
  assert np.all(np.isfinite(qd)) and np.isfinite(float(info.residual))
  if expect_fallback:
    assert bool(info.fallback)
    np.testing.assert_array_equal(qd, 0.0)
  elif case == "zero":  # no task: only GPM's joint-limit descent moves (A = 0, null space = all)
    assert not bool(info.fallback)
    expected = -np.asarray(bl.joint_limit_cost_gradient(lim, q)) if name == "gradient_projection" else 0.0
    np.testing.assert_allclose(qd, expected, atol=1e-15)
  elif case == "near_singular":
    assert not bool(info.fallback) and np.abs(qd).max() > 1e3  # faithful: large velocities


def test_nan_state_sets_fallback(jitted):
  A, b, q, qdp = random_problem(12)
  for bad in ("q", "qd_prev"):
    args = dict(q=q.copy(), qd_prev=qdp.copy())
    args[bad][2] = np.nan
    for name, f in jitted.items():
      qd, info = f(wide_limits(), args["q"], args["qd_prev"], A, b, H)
      assert bool(info.fallback) and np.all(np.asarray(qd) == 0), (name, bad)


# ---------------------------------------------------------------------------- batching, dtypes


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_vmap_jit_float32(jitted, name):
  rng = np.random.default_rng(13)
  B = 4
  lim32 = wide_limits(np.float32)
  A = rng.normal(size=(B, 6, N))
  b = rng.normal(size=(B, 6))
  q = rng.uniform(-1.95, 1.95, size=(B, N))
  qdp = rng.normal(size=(B, N))
  f = jax.jit(jax.vmap(CONTROLLERS[name], in_axes=(None, 0, 0, 0, 0, None)))
  f32 = lambda x: x.astype(np.float32)
  qd, info = f(lim32, f32(q), f32(qdp), f32(A), f32(b), H)
  assert qd.dtype == jnp.float32 and qd.shape == (B, N)
  assert info.fallback.shape == (B,) and info.active.shape == (B, N)
  assert info.residual.dtype == jnp.float32 and not np.any(np.asarray(info.fallback))
  for i in range(B):  # batched float32 == single float64 (shares the compiled function), task met
    qd_i, info_i = jitted[name](wide_limits(), q[i], qdp[i], A[i], b[i], H)
    assert qd_i.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(qd[i]), np.asarray(qd_i), rtol=2e-3, atol=2e-3)
    np.testing.assert_array_equal(np.asarray(info.active[i]), np.asarray(info_i.active))
    np.testing.assert_allclose(A[i] @ np.asarray(qd[i], np.float64), b[i], atol=1e-3)
    np.testing.assert_allclose(A[i] @ np.asarray(qd_i), b[i], atol=1e-9)
