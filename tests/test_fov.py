"""Field-of-view rows (`envs.fov`, issue #19 item 2) and `qpjax.qp_control` with inequality rows.

The closed-loop check runs the kinematic plant with exact estimates (no noise, latency, depth, focal or
acceleration-estimate errors, so the only model error is the rows' first-order prediction) on targets
sampled up to 5 px from the image border, with a 40 px field-of-view margin: the box-only QP drives the
features beyond the margin towards the targets, the QP with the rows keeps them inside it (or no further out
than where they started) up to the first-order prediction error.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpjax
from envs import fov, ibvs, runner, sampling
from qpjax.errors import QpjaxError

MARGIN = 40.0
B, T = 32, 100


@pytest.fixture(scope="module")
def scene():
  return ibvs.make_ibvs_scene()


def _state(scene, seed=0):
  """A configuration near home, its observation, the IBVS task and a previous command."""
  rng = np.random.default_rng(seed)
  q = jnp.asarray(ibvs.HOME_Q) + jnp.asarray(rng.uniform(-0.05, 0.05, 7))
  obs = ibvs.observe(scene, q)
  A, b = ibvs.task(scene, obs, obs.s + jnp.asarray(rng.normal(0, 30, obs.s.shape)), lam=4.0)
  return q, obs, A, b, jnp.asarray(rng.uniform(-0.2, 0.2, 7))


def test_rows_are_the_predicted_features(scene):
  """G qd <= g row by row equals the damped first-order prediction of the module docstring, for hold and
  ramp execution."""
  q, obs, A, b, qd_prev = _state(scene)
  h, gain = 0.01, 5.0
  G, g = fov.fov_rows(scene, obs.s, A, h, qd_prev, margin=MARGIN, gain=gain)
  assert G.shape == (4 * scene.m, 7) and g.shape == (4 * scene.m,)
  c = np.tile([320 - MARGIN, 240 - MARGIN], scene.m // 2)
  r = min(1.0, gain * h)
  s = np.asarray(obs.s)
  for qd in np.random.default_rng(1).normal(0, 0.5, (20, 7)):
    hold = s + h * np.asarray(A) @ qd
    ramp = s + 0.5 * h * np.asarray(A) @ (qd + np.asarray(qd_prev))
    want = np.concatenate([hold - s - r * (c - s), -(hold - s) - r * (c + s),
                           ramp - s - r * (c - s), -(ramp - s) - r * (c + s)])
    np.testing.assert_allclose(np.asarray(G @ qd - g), want, rtol=1e-12, atol=1e-9)
  Gh, gh = fov.fov_rows(scene, obs.s, A, h, margin=MARGIN, integration="hold")
  np.testing.assert_array_equal(np.asarray(Gh), np.asarray(G[:2 * scene.m]))
  np.testing.assert_array_equal(np.asarray(gh), np.asarray(g[:2 * scene.m]))


def test_qp_control_with_rows(scene):
  """Inactive rows: the box-only answer (damped, so the minimiser is unique); rows that bind hold; rows
  that cannot hold in the box are relaxed and flagged."""
  lim = qpjax.JointLimits(q_min=-3.0 * jnp.ones(7), q_max=3.0 * jnp.ones(7), v_max=jnp.ones(7),
                          a_max=20.0 * jnp.ones(7))
  q, obs, A, b, qd_prev = _state(scene, 2)
  h, d = 0.01, 1e-4
  qd0, i0 = qpjax.qp_control(lim, q, qd_prev, A, b, h, damping=d)
  far = 1e9 * jnp.ones(8)
  qd1, i1 = qpjax.qp_control(lim, q, qd_prev, A, b, h, damping=d, G=jnp.concatenate([A, -A]), g=far)
  np.testing.assert_allclose(np.asarray(qd1), np.asarray(qd0), atol=1e-9)
  assert not bool(i1.relaxed) and not bool(i0.relaxed)
  # a row that binds: the first feature coordinate may not move at all
  G, g = A[:1], jnp.zeros(1)
  qd2, i2 = qpjax.qp_control(lim, q, qd_prev, A, b, h, damping=d, G=G, g=g)
  assert float((G @ qd2)[0]) <= 1e-9 < float((G @ qd0)[0]) or float((G @ qd0)[0]) <= 0
  assert np.all(np.asarray(qd2) >= np.asarray(i2.lo) - 1e-12) and np.all(np.asarray(qd2) <= np.asarray(i2.hi) + 1e-12)
  # infeasible in the box: ask the first coordinate to move by more than the box allows
  lim_v = float(jnp.sum(jnp.abs(A[0]) * jnp.maximum(jnp.abs(i2.lo), jnp.abs(i2.hi))))
  qd3, i3 = qpjax.qp_control(lim, q, qd_prev, A, b, h, damping=d, G=-A[:1], g=-jnp.asarray([2 * lim_v]))
  assert bool(i3.relaxed) and bool(jnp.all(jnp.isfinite(qd3)))
  assert np.all(np.asarray(qd3) >= np.asarray(i3.lo) - 1e-12) and np.all(np.asarray(qd3) <= np.asarray(i3.hi) + 1e-12)


def test_errors(scene):
  lim = qpjax.JointLimits(q_min=-3.0 * jnp.ones(7), q_max=3.0 * jnp.ones(7), v_max=1.0, a_max=20.0)
  q, obs, A, b, qd_prev = _state(scene)
  with pytest.raises(QpjaxError, match="both G and g"):
    qpjax.qp_control(lim, q, qd_prev, A, b, 0.01, G=A)
  with pytest.raises(QpjaxError, match="active0"):
    z = jnp.zeros(7, bool)
    qpjax.qp_control(lim, q, qd_prev, A, b, 0.01, G=A, g=jnp.ones(4), active0=(z, z))
  with pytest.raises(QpjaxError, match="margin"):
    fov.fov_model(margin=-1.0)
  with pytest.raises(QpjaxError, match="margin"):
    fov.fov_rows(scene, obs.s, A, 0.01, qd_prev, margin=300.0)
  with pytest.raises(QpjaxError, match="gain"):
    fov.fov_model(gain=0.0)
  with pytest.raises(QpjaxError, match="integration"):
    fov.fov_model(integration="euler")
  with pytest.raises(QpjaxError, match="qd_prev"):
    fov.fov_rows(scene, obs.s, A, 0.01)
  with pytest.raises(QpjaxError, match="interface"):
    fov.fov_rows(ibvs.make_ibvs_scene(interface="screw"), obs.s, A, 0.01, qd_prev)


def test_closed_loop_keeps_features_inside_the_margin(scene):
  """Box only: features go beyond the margin (towards targets near the border). With the rows: no feature
  gets further beyond max(margin, its start) than 3 px (the first-order prediction error) in any period."""
  cfg = sampling.make_config(margin_px=5.0, lam=8.0, target_std=0.3, accel_ratio_min=1.0, accel_ratio_max=1.0,
                             noise_max=0.0, latency_prob=0.0, focal_err=0.0, depth_err=0.0)
  eps, _ = sampling.make_sampler(scene, cfg)(jax.random.PRNGKey(0), jnp.arange(B))
  ctl = qpjax.qp_control  # the defaults: damping 0 (box only), the rows floor ROWS_DAMPING (with rows)
  c = np.array([0.5 * scene.width - MARGIN, 0.5 * scene.height - MARGIN])
  beyond = {}
  for name, rows in (("box", None), ("fov", fov.fov_model(MARGIN))):
    run = jax.jit(jax.vmap(lambda e, rows=rows: runner.run_episode(scene, ctl, e, T=T, stride=1, rows_model=rows)))
    m, tr = run(eps)
    assert int(np.sum(np.asarray(m.nonfinite))) == 0
    s = np.abs(np.asarray(tr.s)).reshape(B, T, -1, 2)
    beyond[name] = (s - np.maximum(c, s[:, :1])).max(axis=(1, 2, 3))
  assert int((beyond["box"] > 3.0).sum()) >= 4, beyond["box"]  # the check discriminates
  assert float(beyond["fov"].max()) <= 3.0, beyond["fov"]
