"""Field-of-view rows (`envs.fov`, issue #19 item 2) and `qpjax.qp_control` with inequality rows.

The robust rows ("fovr": depth-error ends, the slow zone near the border, latency, blend, braking) are checked
row by row against every hypothesis they cover and in closed loop on episodes where the fov rows fail.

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


@pytest.fixture(scope="module")
def sampler(scene):
  """The episode sampler with the configuration traced: one compile for the closed-loop tests (B episodes)."""
  return jax.jit(lambda cfg, key, index: sampling.sample_episodes(scene, cfg, key, index))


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


def test_closed_loop_keeps_features_inside_the_margin(scene, sampler):
  """Box only: features go beyond the margin (towards targets near the border). With the rows: no feature
  gets further beyond max(margin, its start) than 3 px (the first-order prediction error) in any period."""
  cfg = sampling.make_config(margin_px=5.0, lam=8.0, target_std=0.3, accel_ratio_min=1.0, accel_ratio_max=1.0,
                             noise_max=0.0, latency_prob=0.0, focal_err=0.0, depth_err=0.0)
  eps, _ = sampler(cfg, jax.random.PRNGKey(0), jnp.arange(B))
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


# ------------------------------------------------------------------------------------------------ robust rows

KAPPAS = np.linspace(1 / 1.5, 1.5, 7)  # depth_scale = Z_est / Z of the depth option 0.5
RHOS = np.linspace(0.5, 1.0, 6)  # the blend of rho_min 0.5


def _near_border(scene, obs, gap=10.0):
  """The observed features with the first point's u moved `gap` px inside the margin (the rows only take s
  as data: a state whose feature is about to cross the margin)."""
  return obs.s.at[0].set(0.5 * scene.width - MARGIN - gap)


def _hypotheses(scene, obs, s, A, h, qd_prev, latency=True):
  """Every (A_true, s_now, alpha, beta) the robust options cover: true Jacobians kappa A_t + A_r, features now
  s or s + h A qd_prev, executed velocity qd_prev + rho (qd - qd_prev) held or ramped, displacement
  h A_true (alpha qd + beta qd_prev)."""
  A_t, A_r = fov._depth_split(scene, obs, s, A)
  for kappa in KAPPAS:
    Ak = kappa * A_t + A_r
    for s0 in ([s, s + h * Ak @ qd_prev] if latency else [s]):
      for rho in RHOS:
        for alpha, beta in ((rho, 1 - rho), (0.5 * rho, 1 - 0.5 * rho)):
          yield Ak, s0, alpha, beta


def test_merged_rows_are_the_separate_rows(scene):
  """merge=True: 2m rows with the tightest of the hold and ramp bounds on each A_k qd, the same feasible set
  as the 4m separate rows."""
  q, obs, A, b, qd_prev = _state(scene)
  h, r = 0.01, min(1.0, 5.0 * 0.01)
  G, g = fov.fov_rows(scene, obs.s, A, h, qd_prev, margin=MARGIN)
  Gm, gm = fov.fov_rows(scene, obs.s, A, h, qd_prev, margin=MARGIN, merge=True)
  m = scene.m
  assert Gm.shape == (2 * m, 7) and gm.shape == (2 * m,)
  c = np.tile([320 - MARGIN, 240 - MARGIN], m // 2)
  s, w = np.asarray(obs.s), np.asarray(A @ qd_prev)
  np.testing.assert_allclose(np.asarray(gm[:m]), np.minimum(r * (c - s), 2 * (r * (c - s) - 0.5 * h * w)), rtol=1e-12)
  np.testing.assert_allclose(np.asarray(gm[m:]), np.minimum(r * (c + s), 2 * (r * (c + s) + 0.5 * h * w)), rtol=1e-12)
  rng = np.random.default_rng(3)
  for d in rng.normal(0, 1, (20, 7)):
    for t in np.linspace(0, 40, 41):
      qd = t * d
      assert bool(np.all(G @ qd <= g)) == bool(np.all(Gm @ qd <= gm))


def test_robust_rows_hold_for_every_hypothesis(scene):
  """A command that satisfies the rows with rho_min, latency and depth keeps every coordinate within the damped
  bound for every true Jacobian (depth error in [1/1.5, 1.5]), both feature hypotheses and every blend in
  [0.5, 1], held or ramped; the command of the old rows violates some of them (the case discriminates)."""
  lim = qpjax.JointLimits(q_min=-3.0 * jnp.ones(7), q_max=3.0 * jnp.ones(7), v_max=2.0 * jnp.ones(7),
                          a_max=50.0 * jnp.ones(7))
  q, obs, A, _, qd_prev = _state(scene, 4)
  h, r = 0.01, 0.05
  s = _near_border(scene, obs)
  b = jnp.zeros(scene.m).at[0].set(3000.0)  # the task drives the feature out of the image
  c = np.tile([320 - MARGIN, 240 - MARGIN], scene.m // 2)
  worst = {}
  for name, opts in (("old", {}), ("robust", dict(rho_min=0.5, latency=True, depth=0.5, brake=0.5))):
    G, g = fov.fov_rows(scene, s, A, h, qd_prev, margin=MARGIN, obs=obs, **opts)
    qd, info = qpjax.qp_control(lim, q, qd_prev, A, b, h, G=G, g=g)
    assert not bool(info.relaxed)
    qd = np.asarray(qd)
    viol = []
    for Ak, s0, alpha, beta in _hypotheses(scene, obs, s, A, h, qd_prev):
      disp = h * np.asarray(Ak) @ (alpha * qd + beta * np.asarray(qd_prev))
      viol.append(max(np.max(disp - r * (c - s0)), np.max(-disp - r * (c + s0))))
    worst[name] = max(viol)
    if name == "robust":  # the braking bound of SPEC section 2 in image space
      a = np.minimum(np.asarray(scene.robot.limits.a_max), -np.asarray(scene.robot.limits.a_min))
      A_t, A_r = fov._depth_split(scene, obs, s, A)
      for Ak in (A_t / 1.5 + A_r, 1.5 * A_t + A_r):
        P = np.asarray(qpjax.bounds.position_speed(jnp.asarray(c - s), 0.5 * np.abs(np.asarray(Ak)) @ a, h))
        assert np.all(np.asarray(Ak) @ qd <= P + 1e-9)
  assert worst["robust"] <= 1e-9, worst
  assert worst["old"] > 0.1, worst  # as run: 0.56 px


def test_slow_zone_rows(scene):
  """slow / zone: 2n joint rows qd - qd_prev in h phi [a_min, a_max] of the robot's estimates, phi = 1 at a zone
  from the margin and beyond, slow at the margin, linear between (the nearest coordinate counts)."""
  q, obs, A, _, qd_prev = _state(scene)
  h, n, m = 0.01, 7, scene.m
  lim = scene.robot.limits
  for gap, phi in ((0.0, 0.4), (30.0, 0.4 + 0.6 * 30 / 150), (150.0, 1.0), (190.0, 1.0)):
    s = jnp.zeros(m).at[1].set(-(0.5 * scene.height - MARGIN - gap))  # v of the first point, the rest centred
    G, g = fov.fov_rows(scene, s, A, h, qd_prev, margin=MARGIN, slow=0.4, zone=150.0)
    assert G.shape == (2 * m + 2 * n, n)
    np.testing.assert_array_equal(np.asarray(G[2 * m:]), np.concatenate([np.eye(n), -np.eye(n)]))
    np.testing.assert_allclose(np.asarray(g[2 * m:2 * m + n]), np.asarray(qd_prev + h * phi * lim.a_max), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g[2 * m + n:]), np.asarray(-(qd_prev + h * phi * lim.a_min)), rtol=1e-12)
  G, g = fov.make_rows_model("fovr")(scene, obs, obs.s, A, h, qd_prev)
  assert G.shape == (4 * m + 2 * n, n) and bool(jnp.all(jnp.isfinite(g)))


def test_robust_errors(scene):
  q, obs, A, b, qd_prev = _state(scene)
  for kw, match in ((dict(rho_min=0.0), "rho_min"), (dict(rho_min=1.5), "rho_min"), (dict(latency=1), "latency"),
                    (dict(brake=-1.0), "brake"), (dict(slow=0.0), "slow"), (dict(slow=0.5), "zone"),
                    (dict(depth=-0.1), "depth"), (dict(depth=float("nan")), "depth"), (dict(merge="yes"), "merge"),
                    (dict(brake="hard"), "brake must be a number"), (dict(gamma=1.0), "unknown options")):
    with pytest.raises(QpjaxError, match=match):
      fov.fov_model(**kw)(scene, obs, obs.s, A, 0.01, qd_prev)
  with pytest.raises(QpjaxError, match="unknown options"):
    fov.fov_model(gamma=1.0)
  with pytest.raises(QpjaxError, match="slow"):
    fov.fov_model(slow=2.0)
  with pytest.raises(QpjaxError, match="observation"):
    fov.fov_rows(scene, obs.s, A, 0.01, qd_prev, depth=0.5)
  with pytest.raises(QpjaxError, match="qd_prev"):
    fov.fov_rows(scene, obs.s, A, 0.01, integration="hold", latency=True)
  with pytest.raises(QpjaxError, match="unknown rows model"):
    fov.make_rows_model("fovx")


def test_closed_loop_robust_rows_keep_features_inside(scene, sampler):
  """Over-estimated accelerations (true / estimated 0.5-0.6), depth errors up to 1.5x, latency in half the
  episodes, gains 10-12 1/s, T = 60: the fov rows let features out of the margin (as run: 3 of 32 episodes, up
  to 129 px beyond it), the fovr rows keep every feature inside it (as run: 24 px inside at the closest). One
  program: the two models' rows selected by a traced flag (fov's padded with g = +inf, rows switched off);
  the margin distance of the true features is the run's clearance model (its minimum over the steps)."""
  cfg = sampling.make_config(accel_ratio_min=0.5, accel_ratio_max=0.6, lam=10.0, lam_max=12.0, latency_prob=0.5,
                             depth_err=0.5)
  Tc, margin = 60, fov.DEFAULT_MARGIN
  eps, _ = sampler(cfg, jax.random.PRNGKey(0), jnp.arange(B))
  old, new = fov.make_rows_model("fov"), fov.make_rows_model("fovr")
  p = 4 * scene.m + 2 * scene.robot.n

  def switch(flag):
    def rows(sc, obs, s, A, h, qd_prev):
      Go, go = old(sc, obs, s, A, h, qd_prev)
      Gn, gn = new(sc, obs, s, A, h, qd_prev)
      Go = jnp.concatenate([Go, jnp.zeros((p - Go.shape[0], Go.shape[1]), Go.dtype)])
      go = jnp.concatenate([go, jnp.full(p - go.shape[0], jnp.inf, go.dtype)])
      return jnp.where(flag, Gn, Go), jnp.where(flag, gn, go)
    return rows

  c = jnp.asarray([0.5 * scene.width - margin, 0.5 * scene.height - margin])
  inside = lambda obs: (c - jnp.abs(obs.s.reshape(-1, 2))).ravel()  # px inside the margin (true features)
  run = jax.jit(jax.vmap(lambda e, f: runner.run_episode(scene, qpjax.qp_control, e, T=Tc, rows_model=switch(f),
                                                         clearance_model=inside)[0]))
  m = run(jax.tree.map(lambda x: jnp.concatenate([x, x]), eps), jnp.arange(2 * B) >= B)
  assert int(np.sum(np.asarray(m.nonfinite))) == 0
  beyond = -np.asarray(m.clearance)  # the furthest any feature got beyond the margin over the episode [px]
  assert int((beyond[:B] > 5.0).sum()) >= 2, beyond[:B]  # the old rows let features out
  assert float(beyond[B:].max()) <= 0.0, beyond[B:]
