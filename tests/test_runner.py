"""envs.runner (SPEC section 9): batched episodes under jit + vmap + scan with a stand-in controller.

One batch shape (B = 4, T = 50) and module-scoped fixtures, so each runner compiles once; the module's three
programs (batched, single-episode, and the limits-model switch) are compiled together in threads by the
`programs` fixture (tests/conftest.py: compile_in_threads), so that two compile at a time on the 2-core CPU.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import ibvs, runner
from qpjax import JointLimits, QpjaxError

B, T, H = 4, 50, 0.02


class Info(NamedTuple):
  fallback: jax.Array


def pinv_controller(limits, q, qd_prev, A, b, h, *, J=None):
  """Stand-in: the inverse-Jacobian baseline qd = A^+ b (no limits)."""
  del limits, q, qd_prev, h, J
  qd = jnp.linalg.pinv(A) @ b
  return jnp.where(jnp.isfinite(qd), qd, 0.0), Info(fallback=jnp.array(False))


@pytest.fixture(scope="module")
def scene():
  return ibvs.make_ibvs_scene()


@pytest.fixture(scope="module")
def episodes(scene):
  home = np.array(ibvs.HOME_Q)
  target = home + np.array([0.05, -0.03, 0.02, 0.04, -0.05, 0.03, 0.1])
  eps = [
      runner.make_episode(scene, home, q_target=target, h=H, lam=5.0, seed=0),  # easy, exact models
      runner.make_episode(scene, home, q_target=target, h=H, lam=5.0, noise_std=0.5, latency=True,
                          focal_scale=1.1, depth_scale=0.8, seed=1),
      runner.make_episode(scene, home + 0.05, q_target=target, h=H, lam=5.0, payload=5.0, seed=2,
                          true_limits=scene.robot.limits.replace(a_max=scene.robot.limits.a_max * 0.5,
                                                                 a_min=scene.robot.limits.a_min * 0.5)),
      runner.make_episode(scene, home, q_target=home + np.array([0.6, 0, 0, 0, 0, 0, 1.5]), h=H, lam=5.0,
                          seed=3),  # a large, fast move: violations of the true limits
  ]
  return runner.stack_episodes(eps)


def rate_controller(limits, q, qd_prev, A, b, h, *, J=None):
  """Stand-in that reveals the limits it was given: qd = 1e-3 * a_max (a constant, tiny command)."""
  del q, qd_prev, A, b, h, J
  return 1e-3 * limits.a_max, Info(fallback=jnp.array(False))


T2 = 5  # the limits-model hook's horizon


@pytest.fixture(scope="module")
def programs(scene, episodes, compile_parallel):
  """Every program of the module, compiled once and in parallel: the batched runner (make_runner), the
  jitted single episode (run_episode), and one episode of `rate_controller` without and with a limits_model
  (which records the state type it is traced with in ``seen``), the two branches of a `runner.Switch`."""
  seen = []

  def model(limits, state, params):
    seen.append(type(state).__name__)
    return limits.replace(a_max=2.0 * limits.a_max)

  ep0 = runner.episode_at(episodes, 0)
  specs = (runner.ControlSpec(rate_controller), runner.ControlSpec(rate_controller, limits_model=model))
  jobs = dict(
      batched=(runner.make_runner(scene, pinv_controller, T=T, tol_px=1.0, stride=10), (episodes,)),
      single=(jax.jit(lambda ep: runner.run_episode(scene, pinv_controller, ep, T=T, tol_px=1.0, stride=10)),
              (ep0,)),
      # the rate controller without and with the limits model, as the two branches of one `runner.Switch`
      rate=(jax.jit(lambda i, ep: runner.run_episode(scene, runner.Switch(specs, i), ep, T=T2, stride=1)),
            (jnp.int32(0), ep0)))
  return compile_parallel(jobs), seen


@pytest.fixture(scope="module")
def batched(programs, episodes):
  return programs[0]["batched"](episodes)


def test_shapes_and_finite(batched, scene):
  m, tr = batched
  n, k = scene.robot.n, 2
  shapes = dict(success=(B,), conv_step=(B,), conv_time=(B,), final_err=(B,), limit_hits=(B, n),
                worst_crossing=(B, n), vel_violation=(B, n), acc_violation=(B, n), line_dev_max=(B, k),
                line_dev_mean=(B, k), out_of_image=(B,), nonfinite=(B,), fallbacks=(B,))
  for name, shp in shapes.items():
    assert getattr(m, name).shape == shp, name
  for name, x in m._asdict().items():  # every metric finite; the clearance is +inf without a clearance model
    assert np.all(np.asarray(x, float) == np.inf) if name == "clearance" else np.all(np.isfinite(np.asarray(x, float))), name
  assert tr.q.shape == (B, T // 10, n) and tr.s.shape == (B, T // 10, 4) and tr.err.shape == (B, T // 10)
  assert np.all(m.nonfinite == 0) and np.all(m.fallbacks == 0)


def test_pinv_converges_on_easy_target(batched):
  m, tr = batched
  assert bool(m.success[0]) and bool(m.converged[0])
  assert 0 < int(m.conv_step[0]) <= T
  np.testing.assert_allclose(m.conv_time[0], m.conv_step[0] * H)
  assert float(m.final_err[0]) < 1.0
  assert np.all(np.diff(np.asarray(tr.err[0])) < 0)  # exponential decrease
  # exact models, small motion: nearly straight image lines, no violations, no hits
  assert np.all(m.line_dev_max[0] < 2.0)
  assert np.all(m.limit_hits[0] == 0)
  assert int(m.out_of_image[0]) == 0


def test_violations_reported(batched):
  m, _ = batched
  # the large fast move commands more than the true limits allow
  assert float(np.max(m.vel_violation[3])) > 0 or float(np.max(m.acc_violation[3])) > 0
  assert np.all(m.vel_violation >= 0) and np.all(m.acc_violation >= 0)


def test_vmap_equals_single(programs, episodes, batched):
  single = programs[0]["single"]  # jax.jit of runner.run_episode on one episode
  for i in (1, 2):
    m1, tr1 = single(runner.episode_at(episodes, i))
    mb, trb = batched
    for a, b in zip(jax.tree_util.tree_leaves(m1), jax.tree_util.tree_leaves(mb)):
      np.testing.assert_allclose(np.asarray(a, float), np.asarray(b[i], float), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(tr1.q, trb.q[i], rtol=1e-9, atol=1e-12)


def test_validation(scene):
  home = np.array(ibvs.HOME_Q)
  with pytest.raises(QpjaxError, match="behind"):
    runner.make_episode(scene, np.zeros(7), s_star=np.zeros(4))  # upright arm: cube behind the camera
  with pytest.raises(QpjaxError, match="period"):
    runner.make_episode(scene, home, s_star=np.zeros(4), h=-0.01)
  bad = JointLimits(q_min=-np.ones(6), q_max=np.ones(6), v_max=1.0, a_max=1.0)
  with pytest.raises(QpjaxError, match="shape"):
    runner.make_episode(scene, home, s_star=np.zeros(4), limits=bad)
  with pytest.raises(QpjaxError, match="exactly one"):
    runner.make_episode(scene, home)
  with pytest.raises(QpjaxError, match="stride"):
    runner.run_episode(scene, pinv_controller, runner.episode_at(runner.stack_episodes(
        [runner.make_episode(scene, home, s_star=np.zeros(4))]), 0), T=7, stride=3)
  with pytest.raises(QpjaxError, match="ControlSpec"):
    runner.Switch((pinv_controller,), 0)
  with pytest.raises(QpjaxError, match="ControlSpec"):
    runner.Switch((), 0)
  ep = runner.make_episode(scene, home, s_star=ibvs.observe(scene, home).s)
  with pytest.raises(QpjaxError, match="models in its ControlSpecs"):
    runner.run_episode(scene, runner.Switch((runner.ControlSpec(pinv_controller),), 0), ep, T=2,
                       limits_model=lambda lim, state, params: lim)


def test_limits_model_hook(programs, episodes):
  """With a limits_model the controller gets its limits at every step (here 2 x a_max), and the runner
  reports the velocity tracking error (kinematic plant: the command is followed exactly); both as branches of
  one `runner.Switch`, whose models are evaluated inside their branch. The runners and
  the model are the `programs` fixture's."""
  progs, seen = programs
  ep = runner.episode_at(episodes, 0)
  m0, tr0 = progs["rate"](jnp.int32(0), ep)
  m1, tr1 = progs["rate"](jnp.int32(1), ep)
  assert seen == ["PlantState"]  # traced once, with the plant state
  a = np.asarray(ep.limits.a_max)
  np.testing.assert_allclose(np.asarray(tr0.qd), np.broadcast_to(1e-3 * a, (T2, 7)))
  np.testing.assert_allclose(np.asarray(tr1.qd), np.broadcast_to(2e-3 * a, (T2, 7)))
  np.testing.assert_allclose(np.asarray(m1.track_error), 0.0, atol=1e-12)
