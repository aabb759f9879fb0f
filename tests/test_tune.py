"""experiments.tune: the tuning objective's gradient (through bounds, solver and MJX plant) vs finite
differences, at tiny sizes (B = 2 episodes, T = 8 steps, 2 substeps), one compiled shape per function.

The compiled functions are those of the 14-parameter objective (`--params a_max+decel`: 7 log a_max of the
acceleration box, then 7 log braking decelerations of the position bound); with both halves equal it is the
7-parameter objective (decel = a_max is the default braking, bit for bit: tests/test_bounds.py), so one
compile (~70 s on 2 cores) serves both."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import ibvs
from experiments import tune

CFG = tune.TuneConfig(batch=2, T=8, h=0.004, n_substeps=2, lam=4.0, block_frac=0.5, params="a_max+decel")
N = len(tune.PA10_A_MAX_SHEET)


@pytest.fixture(scope="module")
def setup():
  scene = ibvs.make_ibvs_scene()
  eps = tune.make_episodes(scene, CFG.batch, 3, CFG)
  value_fn, grad_fn = tune.make_functions(scene, CFG, "forward")
  return scene, eps, value_fn, grad_fn


def _near_limits(eps, delta):
  """The same episodes with every joint's (true and estimated) position limits at q0 -/+ delta, so that the
  position bound -- and with it the braking decel -- is active within the 8 steps (same shapes: no
  recompile)."""
  q0 = eps.q0
  lims = [dataclasses.replace(l, q_min=q0 - delta, q_max=q0 + delta) for l in (eps.limits, eps.true_limits)]
  return dataclasses.replace(eps, limits=lims[0], true_limits=lims[1])


def test_episodes_deterministic(setup):
  scene, eps, _, _ = setup
  again = tune.make_episodes(scene, CFG.batch, 3, CFG)
  for a, b in zip(jax.tree_util.tree_leaves(eps), jax.tree_util.tree_leaves(again)):
    np.testing.assert_array_equal(a, b)
  assert eps.q0.shape == (CFG.batch, 7)
  assert np.all(eps.q0 > eps.true_limits.q_min) and np.all(eps.q0 < eps.true_limits.q_max)


def test_parameterisations():
  la = tune.sheet_log_a()
  assert tune.n_params("a_max") == 7 and tune.n_params("a_max+decel") == 14
  th = tune.per_param(la, "a_max+decel")
  a, d = tune.split_params(th, "a_max+decel")
  np.testing.assert_allclose(a, np.asarray(tune.PA10_A_MAX_SHEET))
  np.testing.assert_allclose(d, np.asarray(tune.PA10_A_MAX_SHEET))
  a7, d7 = tune.split_params(la, "a_max")
  assert d7 is None and a7.shape == (7,)
  with pytest.raises(ValueError, match="params"):
    tune.n_params("decel")


def _fd_check(value_fn, g, th, eps, d, rtol=2e-4):
  h = 1e-5
  fd = (value_fn(th + h * d, eps)[0] - value_fn(th - h * d, eps)[0]) / (2 * h)
  np.testing.assert_allclose(jnp.dot(g, d), fd, rtol=rtol, atol=1e-9)


def test_gradient_matches_finite_differences(setup):
  _, eps, value_fn, grad_fn = setup
  rng = np.random.default_rng(0)
  # 1) conservative guess, both halves equal (= the 7-parameter objective); far from any limit in 8 steps,
  #    so the braking decel does not act and its half of the gradient is exactly 0
  th = tune.per_param(tune.sheet_log_a() + np.log(0.5), CFG.params)
  J, (parts, metrics), g = grad_fn(th, eps)
  J2, _ = value_fn(th, eps)
  np.testing.assert_allclose(J, J2, rtol=1e-10)
  assert g.shape == (14,) and np.all(np.isfinite(g)) and np.any(np.abs(g[:N]) > 0)
  assert np.all(g[N:] == 0.0)
  assert parts.task.shape == (CFG.batch,) and np.all(parts.task > 0)
  for _ in range(2):
    _fd_check(value_fn, g, th, eps, jnp.asarray(rng.normal(size=14)))
  # 2) limits 1 mrad away and a lower braking decel: both halves act; check each half and a mixed direction
  near = _near_limits(eps, 1e-3)
  th = jnp.concatenate([th[:N], th[N:] + np.log(0.4)])
  J, (parts, _), g = grad_fn(th, near)
  np.testing.assert_allclose(J, value_fn(th, near)[0], rtol=1e-10)
  assert np.all(np.isfinite(g))
  assert np.sum(np.abs(g[:N]) > 0) >= 3 and np.sum(np.abs(g[N:]) > 0) >= 3, g
  for half in (slice(0, N), slice(N, 2 * N), slice(0, 2 * N)):
    d = np.zeros(14)
    d[half] = rng.normal(size=d[half].shape)
    _fd_check(value_fn, g, th, near, jnp.asarray(d))


def test_penalties_react_to_estimates(setup):
  """Much larger estimates: faster start (lower task term) but no smaller tracking penalty."""
  _, eps, value_fn, _ = setup
  la = tune.sheet_log_a()
  _, (p_lo, _) = value_fn(tune.per_param(la + np.log(0.3), CFG.params), eps)
  _, (p_hi, _) = value_fn(tune.per_param(la + np.log(3.0), CFG.params), eps)
  assert float(jnp.mean(p_hi.task)) < float(jnp.mean(p_lo.task))
  assert float(jnp.mean(p_hi.track)) >= float(jnp.mean(p_lo.track))


def test_cli_help(capsys):
  with pytest.raises(SystemExit) as e:
    tune.main(["--help"])
  assert e.value.code == 0
  out = capsys.readouterr().out
  assert "--steps" in out and "--params" in out and "a_max+decel" in out
