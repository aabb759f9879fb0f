"""Collision-distance rows (`envs.distance`, issue #19 item 3) and the runner's rows hook with q.

Distances and Jacobians are checked against MuJoCo C (`mujoco.mj_geomDistance` on the same geoms) and central
differences; the rows against their velocity-damper form and in one `qpjax.qp_control` call; the closed loop
(kinematic plant, exact acceleration estimates) on episodes that drive the arm towards the wall and the side
table: the box-only QP penetrates the obstacles, the QP with the rows keeps every link outside them (up to the
first-order prediction error).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import qpjax
from envs import distance, fov, ibvs, runner, sampling
from qpjax.errors import QpjaxError

B, T = 16, 100
TOL = 0.005  # [m] penetration tolerated with the rows (first-order prediction error)
FAST = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


@pytest.fixture(scope="module")
def robot():
  return distance.load_pa10_obstacles()


@pytest.fixture(scope="module")
def geom_all(robot):
  """Every kind of pair: the floor plane, the table and wall boxes, and self pairs forearm (link5) vs link1,
  link2 and wrist (link6) vs link1."""
  m = robot.mj_model
  g = lambda body: int(np.flatnonzero(m.geom_bodyid == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body))[0])
  return distance.distance_geometry(m, obstacles=("floor", "table", "wall"),
                                    self_pairs=((g("link5"), g("link1")), (g("link5"), g("link2")),
                                                (g("link6"), g("link1"))))


@pytest.fixture(scope="module")
def dist_all(robot, geom_all):
  """`distances` of `geom_all`, vmapped over NQ configurations, compiled once (level 0) for the file."""
  fn = jax.jit(jax.vmap(lambda q: distance.distances(robot, geom_all, q)))
  return fn.lower(jnp.zeros((NQ, 7))).compile(compiler_options=FAST)


NQ = 24


def _one(dist_all, q):
  """The `Distances` at one configuration q (7,), through the batched program."""
  return jax.tree.map(lambda x: x[0], dist_all(jnp.tile(jnp.asarray(q)[None], (NQ, 1))))


def _configs(k, seed=0, std=0.6):
  return np.asarray(ibvs.HOME_Q) + np.random.default_rng(seed).normal(0, std, (k, 7))


def test_distances_match_mujoco_and_finite_differences(robot, geom_all, dist_all):
  """Capsule pairs: d equals mj_geomDistance to 1e-9 wherever the geoms are apart (MuJoCo's penetration depth
  of a capsule in a box is a contact estimate, not the signed distance); the flange's cylinder, taken as its
  enclosing capsule, gives a lower bound. D = dd/dq equals central differences to 1e-6."""
  m = robot.mj_model
  data = mujoco.MjData(m)
  f = dist_all
  qs = _configs(NQ)
  e = 1e-6
  out = f(jnp.asarray(qs))
  fd = [(f(jnp.asarray(qs + e * np.eye(7)[j])).d - f(jnp.asarray(qs - e * np.eye(7)[j])).d) / (2 * e)
        for j in range(7)]
  D_fd = np.stack([np.asarray(x) for x in fd], -1)
  pairs = geom_all.pair_geoms()
  cyl = np.array([m.geom_type[a] == mujoco.mjtGeom.mjGEOM_CYLINDER for a, _ in pairs])
  checked = negative = 0
  for i, q in enumerate(qs):
    data.qpos[:] = q
    mujoco.mj_forward(m, data)
    ref = np.array([mujoco.mj_geomDistance(m, data, a, b, 10.0, None) for a, b in pairs])
    d = np.asarray(out.d[i])
    apart = d > 1e-3
    np.testing.assert_allclose(d[apart & ~cyl], ref[apart & ~cyl], atol=1e-9)
    assert np.all(d[cyl] <= ref[cyl] + 1e-9)
    np.testing.assert_allclose(np.asarray(out.D[i])[apart], D_fd[i][apart], atol=1e-6)
    checked += int(np.sum(apart & ~cyl))
    negative += int(np.sum(d < 0))
  assert checked > 300 and negative > 0  # the draws cover many pairs, some in penetration
  # the normal is a unit vector; the closest point lies on the link's surface side: p - r n is where it touches
  np.testing.assert_allclose(np.linalg.norm(np.asarray(out.normal), axis=-1), 1.0, atol=1e-12)


def test_rows_are_the_velocity_damper(geom_all, dist_all):
  """G qd <= g row by row is -D qd_exec <= xi_h (d - d_s) / (d_i - d_s) for the pairs closer than d_i (hold,
  then ramp), and +inf for the others."""
  geom = geom_all
  dist = _one(dist_all, _configs(1, seed=3, std=0.4)[0])
  d, D = np.asarray(dist.d), np.asarray(dist.D)
  d_s, d_i, xi, h = 0.02, 0.5, 0.7, 0.01
  qd_prev = np.random.default_rng(1).uniform(-0.3, 0.3, 7)
  G, g = distance.distance_rows(dist, h, qd_prev, d_s=d_s, d_i=d_i, xi=xi)
  p = geom.n_pairs
  assert G.shape == (2 * p, 7) and g.shape == (2 * p,)
  near = d < d_i
  assert 0 < near.sum() < p  # some rows on, some off
  rate = xi * (d - d_s) / (d_i - d_s)
  for qd in np.random.default_rng(2).normal(0, 0.5, (10, 7)):
    val = np.asarray(G @ qd - g)
    np.testing.assert_allclose(val[:p][near], (-D @ qd - rate)[near], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(val[p:][near], (-D @ (qd + qd_prev) / 2 - rate)[near] * 2, rtol=1e-12, atol=1e-12)
  assert np.all(np.isinf(np.asarray(g)[:p][~near])) and np.all(np.isinf(np.asarray(g)[p:][~near]))
  Gh, gh = distance.distance_rows(dist, h, d_s=d_s, d_i=d_i, xi=xi, integration="hold")
  np.testing.assert_array_equal(np.asarray(Gh), np.asarray(G[:p]))
  # the gain is capped per period: at most the distance to d_s in one period
  _, g_big = distance.distance_rows(dist, h, d_s=d_s, d_i=d_i, xi=1e6, integration="hold")
  np.testing.assert_allclose(np.asarray(g_big)[near], ((d - d_s) / h)[near], rtol=1e-12)


def test_rows_hold_a_binding_constraint(robot, geom_all, dist_all):
  """One qp_control call: a task that moves a link at 1 m/s towards the wall; box only it does, with the rows
  its approach speed is the damper's (the row binds), inside the box."""
  q = jnp.asarray(ibvs.HOME_Q).at[0].set(0.2)  # S1 turned towards the wall (+y)
  full = _one(dist_all, q)
  wall = mujoco.mj_name2id(robot.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "wall")
  on_wall = np.array([b == wall for _, b in geom_all.pair_geoms()])
  k = int(np.flatnonzero(on_wall)[np.argmin(np.asarray(full.d)[on_wall])])
  dist = jax.tree.map(lambda x: x[k:k + 1], full)  # the closest link-wall pair alone
  k = 0
  assert 0.02 < float(dist.d[k]) < 0.3
  lim = qpjax.JointLimits(q_min=-3.0 * jnp.ones(7), q_max=3.0 * jnp.ones(7), v_max=2.0 * jnp.ones(7),
                          a_max=1e3 * jnp.ones(7))
  A, b = dist.D[k:k + 1], jnp.asarray([-1.0])  # d_dot = -1 m/s
  h = 0.01
  G, g = distance.distance_rows(dist, h, d_s=0.02, d_i=0.3, xi=0.5, integration="hold")
  solve = jax.jit(lambda G, g: (qpjax.qp_control(lim, q, jnp.zeros(7), A, b, h)[0],
                                qpjax.qp_control(lim, q, jnp.zeros(7), A, b, h, G=G, g=g)))
  qd0, (qd1, i1) = solve(G, g)
  allowed = 0.5 * (float(dist.d[k]) - 0.02) / 0.28
  assert float(A[0] @ qd0) < -0.99  # box only: the task as asked
  assert float(A[0] @ qd1) == pytest.approx(-allowed, abs=1e-7)  # the row binds
  assert np.all(np.asarray(G @ qd1 - g) <= 1e-9) and not bool(i1.relaxed)
  assert np.all(np.asarray(qd1) >= np.asarray(i1.lo) - 1e-12) and np.all(np.asarray(qd1) <= np.asarray(i1.hi) + 1e-12)


def test_rows_hook_and_stacks(robot, dist_all):
  """Rows models take (scene, obs, s_used, A, h, qd_prev); the distance model reads the observation's frames and
  equals `distance_rows` of `distances` at q; `stack_rows` concatenates the rows of the models in order (fov +
  distance rows: shapes by abstract evaluation)."""
  scene = ibvs.make_ibvs_scene(robot)
  geom = distance.distance_geometry(robot.mj_model)
  dm, fm = distance.distance_model(geom), fov.fov_model()
  q, qd = jnp.asarray(ibvs.HOME_Q), jnp.linspace(-0.3, 0.3, 7)
  obs = ibvs.observe(scene, q)
  G, g = dm(scene, obs, obs.s, None, 0.01, qd)
  G0, g0 = distance.distance_rows(distance.distances(robot, geom, q), 0.01, qd)
  np.testing.assert_array_equal(np.asarray(G), np.asarray(G0))
  np.testing.assert_array_equal(np.asarray(g), np.asarray(g0))
  seen = []

  def first(scene, obs, s, A, h, qd_prev):
    seen.append("first")
    return A, s

  def second(scene, obs, s, A, h, qd_prev):
    seen.append("second")
    return A + obs[None], s + h
  s, A, o = jnp.arange(2.0), jnp.ones((2, 3)), jnp.asarray([1.0, 2.0, 3.0])
  G, g = runner.stack_rows(first, second)(scene, o, s, A, 0.5, None)
  np.testing.assert_array_equal(np.asarray(G), np.concatenate([A, A + o[None]]))
  np.testing.assert_array_equal(np.asarray(g), np.concatenate([s, s + 0.5]))
  assert seen == ["first", "second"]
  rows = jax.eval_shape(lambda q: runner.stack_rows(fm, dm)(scene, ibvs.observe(scene, q), ibvs.observe(scene, q).s,
                                                            jnp.zeros((scene.m, 7)), 0.01, q), jnp.zeros(7))
  assert rows[0].shape == (4 * scene.m + 2 * geom.n_pairs, 7) and rows[1].shape == (4 * scene.m + 2 * geom.n_pairs,)
  bare = obs._replace(kin=obs.kin._replace(frames=None))
  with pytest.raises(QpjaxError, match="frames"):
    dm(scene, bare, obs.s, None, 0.01, qd)


def test_errors(robot, dist_all):
  m = robot.mj_model
  geom = distance.distance_geometry(m)
  dist = _one(dist_all, ibvs.HOME_Q)
  for kw, match in ((dict(d_s=-0.01), "d_s"), (dict(d_s=0.1, d_i=0.1), "d_i"), (dict(d_i=0.01), "d_i"),
                    (dict(xi=0.0), "xi"), (dict(xi=np.inf), "xi"), (dict(integration="euler"), "integration")):
    with pytest.raises(QpjaxError, match=match):
      distance.distance_model(geom, **kw)
    with pytest.raises(QpjaxError, match=match):
      distance.distance_rows(dist, 0.01, jnp.zeros(7), **kw)
  with pytest.raises(QpjaxError, match="qd_prev"):
    distance.distance_rows(dist, 0.01)
  with pytest.raises(QpjaxError, match="no geom"):
    distance.distance_geometry(m, obstacles=("nope",))
  with pytest.raises(QpjaxError, match="world geom"):
    distance.distance_geometry(m, obstacles=(int(geom.link_geom[0]),))
  with pytest.raises(QpjaxError, match="capsule, sphere or cylinder"):
    distance.distance_geometry(m, links=("wall",))
  with pytest.raises(QpjaxError, match="no pairs"):
    distance.distance_model(distance.distance_geometry(m, obstacles=()))
  with pytest.raises(QpjaxError, match="half sizes"):
    distance.obstacle_spec(wall=((0, 0, 0), (1, 0, 1)))
  with pytest.raises(QpjaxError, match="rows models"):
    runner.stack_rows()


@pytest.fixture(scope="module")
def closed_loop(robot):
  """The same B episodes without and with the distance rows, from one program (compiled once at XLA optimisation
  level 0: compile time dominates here): the rows model's box centres are an argument, and "box" runs it with
  the obstacles moved 100 m away (every row off, g = +inf: the box-only QP up to `ROWS_DAMPING`, see
  test_fov's inactive-rows check). The distances are then evaluated against the true obstacles."""
  scene = ibvs.make_ibvs_scene(robot)
  geom = distance.distance_geometry(robot.mj_model)
  cfg = sampling.make_config(**CLOSED_LOOP_SAMPLING)
  key, idx = jax.random.PRNGKey(0), jnp.arange(B)
  sample = jax.jit(lambda k, i: sampling.sample_episodes(scene, cfg, k, i)[0])
  eps = sample.lower(key, idx).compile(compiler_options=FAST)(key, idx)

  def batch(eps, box_c):
    rows = distance.distance_model(geom._replace(box_c=box_c))
    clear = distance.clearance_model(geom)  # the true obstacles: Metrics.clearance
    return jax.vmap(lambda e: runner.run_episode(scene, qpjax.qp_control, e, T=T, stride=1, rows_model=rows,
                                                 clearance_model=clear))(eps)
  exe = jax.jit(batch).lower(eps, geom.box_c).compile(compiler_options=FAST)
  runs = {name: exe(eps, jnp.asarray(box_c))
          for name, box_c in (("box", geom.box_c + np.array([100.0, 0.0, 0.0])), ("dist", geom.box_c))}
  dist = jax.jit(jax.vmap(jax.vmap(lambda q: distance.distances(robot, geom, q).d)))
  dist = dist.lower(runs["box"][1].q).compile(compiler_options=FAST)
  out = {name: (m, np.asarray(dist(tr.q)).min(-1)) for name, (m, tr) in runs.items()}  # (B, T): the closest pair
  return out


# Fast tasks (lam = 10 / s) to targets around the stretched pose (the arm reaches out over the side table and
# towards the wall), exact acceleration estimates (the plant executes the command), no noise, latency or model
# errors: the only model error of the rows is the first-order prediction. Probe (64 episodes, box only): 24
# penetrate by more than 5 mm, 4 of the first 16.
CLOSED_LOOP_SAMPLING = dict(stretch_prob=1.0, lam=10.0, accel_ratio_min=1.0, accel_ratio_max=1.0, noise_max=0.0,
                            latency_prob=0.0, focal_err=0.0, depth_err=0.0)


def test_closed_loop_keeps_links_off_the_obstacles(closed_loop):
  """Box only: several episodes that start clear of the obstacles (by 2 d_s) penetrate them; with the rows no link gets
  further into an obstacle than TOL in any period."""
  d_box, d_rows = closed_loop["box"][1], closed_loop["dist"][1]
  clear = d_box[:, 0] > 2 * distance.DEFAULT_D_S  # starts at least 4 cm clear
  assert clear.sum() >= B - 4
  print("closest approach [m], rows off:", np.round(d_box.min(1), 3), "on:", np.round(d_rows.min(1), 3))
  assert int((clear & (d_box.min(1) < -TOL)).sum()) >= 3, d_box.min(1)  # the check discriminates
  assert float(d_rows[clear].min()) >= -TOL, d_rows.min(1)
  for m, d in closed_loop.values():
    assert int(np.sum(np.asarray(m.nonfinite))) == 0
    # Metrics.clearance: the minimum over steps 0..T, so at most the traces' (0..T-1) and equal to it unless the
    # final state is the closest (exactly: the same distances from the same frames)
    c = np.asarray(m.clearance)
    assert np.all(c <= d.min(1) + 1e-12), (c, d.min(1))
    assert np.mean(np.abs(c - d.min(1)) <= 1e-12) >= 0.75, (c, d.min(1))
