"""experiments.tune: the tuning objective's gradient (through bounds, solver and MJX plant) vs finite
differences, at tiny sizes (B = 2 episodes, T = 8 steps, 2 substeps), one compiled shape per function."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import ibvs
from experiments import tune

CFG = tune.TuneConfig(batch=2, T=8, h=0.004, n_substeps=2, lam=4.0, block_frac=0.5)


@pytest.fixture(scope="module")
def setup():
  scene = ibvs.make_ibvs_scene()
  eps = tune.make_episodes(scene, CFG.batch, 3, CFG)
  value_fn, grad_fn = tune.make_functions(scene, CFG, "forward")
  return scene, eps, value_fn, grad_fn


def test_episodes_deterministic(setup):
  scene, eps, _, _ = setup
  again = tune.make_episodes(scene, CFG.batch, 3, CFG)
  for a, b in zip(jax.tree_util.tree_leaves(eps), jax.tree_util.tree_leaves(again)):
    np.testing.assert_array_equal(a, b)
  assert eps.q0.shape == (CFG.batch, 7)
  assert np.all(eps.q0 > eps.true_limits.q_min) and np.all(eps.q0 < eps.true_limits.q_max)


def test_gradient_matches_finite_differences(setup):
  _, eps, value_fn, grad_fn = setup
  la = tune.sheet_log_a() + np.log(0.5)
  J, (parts, metrics), g = grad_fn(la, eps)
  J2, _ = value_fn(la, eps)
  np.testing.assert_allclose(J, J2, rtol=1e-10)
  assert np.all(np.isfinite(g)) and np.any(np.abs(g) > 0)
  assert parts.task.shape == (CFG.batch,) and np.all(parts.task > 0)
  rng = np.random.default_rng(0)
  for _ in range(2):
    d = jnp.asarray(rng.normal(size=7))
    eps_fd = 1e-5
    fd = (value_fn(la + eps_fd * d, eps)[0] - value_fn(la - eps_fd * d, eps)[0]) / (2 * eps_fd)
    np.testing.assert_allclose(jnp.dot(g, d), fd, rtol=2e-4, atol=1e-9)


def test_penalties_react_to_estimates(setup):
  """Much larger estimates: faster start (lower task term) but no smaller tracking penalty."""
  _, eps, value_fn, _ = setup
  la = tune.sheet_log_a()
  _, (p_lo, _) = value_fn(la + np.log(0.3), eps)
  _, (p_hi, _) = value_fn(la + np.log(3.0), eps)
  assert float(jnp.mean(p_hi.task)) < float(jnp.mean(p_lo.task))
  assert float(jnp.mean(p_hi.track)) >= float(jnp.mean(p_lo.track))


def test_cli_help(capsys):
  with pytest.raises(SystemExit) as e:
    tune.main(["--help"])
  assert e.value.code == 0
  assert "--steps" in capsys.readouterr().out
