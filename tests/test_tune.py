"""experiments.tune: reverse-mode gradients through bounds, solver and the MJX dynamic plant vs forward mode vs
central differences; the lean plant and the servo model vs envs; the augmented Lagrangian on a toy; the CLI.

Tiny sizes (B = 2 episodes, T = 8 periods of 4 ms, 2 physics substeps). The compiled functions are shared:
the gradient function of the fixture is the one `main` uses for the same configuration (`tune.get_functions`
caches per process), so the CLI test only runs; the forward-mode check compiles one jvp."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import ibvs
from experiments import tune

SAMP = {**tune.SAMPLING, "h_min": 0.004, "h_max": 0.004}
CFG = tune.TuneConfig(T=8, n_substeps=2)
B = 2
N = tune.N_JOINTS
FREE = tune.LAYOUT.free(tune.HEADS, "const")
SL = tune.LAYOUT.slices()
CLI = ["--batch", str(B), "--T", "8", "--substeps", "2", "--steps", "2", "--test", "4",
       "--set", "h_min=0.004", "h_max=0.004", "--cache-dir", "", "--quiet"]


@pytest.fixture(scope="module")
def fns():
  return tune.get_functions(CFG, "reverse", FREE, value_from_grad=True)


@pytest.fixture(scope="module")
def episodes():
  return tune.get_sampler(SAMP)(jax.random.PRNGKey(3), jnp.arange(B))


def _near_limits(eps, delta):
  """The same episodes with every joint's true and estimated position limits at q0 -/+ delta, so that the
  position bound (braking decel, lag) acts within the 8 periods (same shapes: no recompile)."""
  q0 = eps.q0
  lims = [dataclasses.replace(l, q_min=q0 - delta, q_max=q0 + delta) for l in (eps.limits, eps.true_limits)]
  return dataclasses.replace(eps, limits=lims[0], true_limits=lims[1])


def test_layout_starts_and_estimates():
  L = tune.LAYOUT
  assert L.size == 3 * N + 2 * N * L.F and L.F == N + 1
  assert len(tune.LAYOUT.free(("a_max",), "const")) == N
  assert len(tune.LAYOUT.free(tune.HEADS, "affine")) == 3 * N + 2 * N * L.F
  with pytest.raises(ValueError, match="heads"):
    tune.LAYOUT.free(("accel",), "const")
  assert tune.parse_start("1:0.5") == (1.0, 0.5, 1.0) and tune.parse_start("2") == (2.0, 2.0, 1.0)
  with pytest.raises(ValueError):
    tune.parse_start("1:-1")
  th = tune.theta_from(1.0, 0.5, 2.0)
  q, pl = jnp.asarray(np.random.default_rng(0).normal(size=N)), 7.0
  a, d, s = tune.estimates_at(th, q, pl)
  np.testing.assert_allclose(a, tune.SHEET)
  np.testing.assert_allclose(d, 0.5 * tune.SHEET)
  np.testing.assert_allclose(s, 2.0)
  # the affine part: W_a on the payload feature scales a_max by exp(W payload / 10 kg), clipped to the range
  th2 = th.at[SL["W_a"].start].set(0.5)  # joint 1, feature 0 (payload)
  a2, d2, _ = tune.estimates_at(th2, q, pl)
  np.testing.assert_allclose(a2[0], tune.SHEET[0] * np.exp(0.5 * pl / tune.PAYLOAD_REF))
  np.testing.assert_allclose(a2[1:], tune.SHEET[1:])
  np.testing.assert_allclose(d2, d)
  a3, _, _ = tune.estimates_at(th.at[SL["a_max"]].set(100.0), q, pl)
  np.testing.assert_allclose(a3, tune.RANGE["a_max"][1] * tune.SHEET)


def test_al_penalty_gradient_and_dual():
  mu, rho = jnp.array([0.0, 2.0]), 10.0
  for c in (jnp.array([0.3, -0.5]), jnp.array([-0.01, 0.1]), jnp.array([0.0, -0.1])):
    g = jax.grad(tune.al_penalty)(c, mu, rho)
    np.testing.assert_allclose(g, np.maximum(0.0, mu + rho * c))
  np.testing.assert_allclose(tune.al_dual_update(mu, jnp.array([0.1, -1.0]), rho), [1.0, 0.0])
  np.testing.assert_allclose(tune.al_dual_update(mu, jnp.array([0.1, -1.0]), 1.0), [0.1, 1.0])
  w = jnp.arange(256.0)
  assert float(tune.topk_mean(w, 1 / 128)) == pytest.approx(254.5)


def test_augmented_lagrangian_respects_constraint_on_toy():
  """Noisy toy with the structure of the tuning problem: f wants every log-estimate up, the constraints cap
  their mean and their max. The AL iteration ends feasible with the mean constraint active; without the
  constraint the same adam run goes to the upper box."""
  base = tune.theta_from(0.5)
  sl = SL["a_max"]

  @jax.jit
  def grad_fn(theta, noise, dual):
    def L(th):
      x = th[sl] - base[sl]
      f = -jnp.mean(x)
      c = jnp.stack([jnp.mean(x) - 0.5, jnp.max(x) - 0.8]) + noise
      return f + tune.al_penalty(c, dual.mu, dual.rho), (f, c)
    (l, (f, c)), g = jax.value_and_grad(L, has_aux=True)(theta)
    return l, tune.Aux(L=l, f=f, c=c, terms=None, metrics=None), g

  rng = np.random.default_rng(0)
  noise = [jnp.asarray(0.01 * rng.normal(size=2)) for _ in range(400)]
  lo, hi = tune.bounds_lo_hi()
  free = np.zeros(base.shape, bool)
  free[sl] = True
  hi = jnp.where(free, hi, base)  # only the a_max entries move
  lo = jnp.where(free, lo, base)
  th, hist, dual = tune.train_al(grad_fn, lambda k: noise[k], base, steps=400, lr=0.02, lo=lo, hi=hi,
                                 dual=tune.make_dual(rho=10.0), dual_lr=0.1, progress=False)
  x = np.asarray(th[sl] - base[sl])
  tail = np.array([np.mean(np.log(np.asarray(r["a_max"]) / (tune.CONSERVATIVE * tune.SHEET))) for r in hist[-100:]])
  assert x.mean() == pytest.approx(0.5, abs=0.03) and x.max() <= 0.8 + 0.03, x
  assert np.all(np.abs(tail - 0.5) < 0.05), (tail.min(), tail.max())  # settled, not oscillating
  assert 0.5 < float(dual.mu[0]) < 2.0  # the mean constraint is active: its multiplier ~ the gradient of f (1)
  assert len(hist) == 400 and {"f", "c_mean", "c_worst", "mu", "a_max"} <= set(hist[0])
  th_u, _, _ = tune.train_al(grad_fn, lambda k: noise[k], base, steps=400, lr=0.02, lo=lo, hi=hi,
                             dual=tune.make_dual(rho=1e-12), dual_lr=0.0, progress=False)
  assert np.asarray(th_u[sl] - base[sl]).mean() > 1.5


def test_lean_plant_matches_dynamic_plant():
  """Same physics as envs.plants.dynamic_plant over several periods (positions, velocities, crossings at the
  substeps, torque saturation), and the soft crossing is a smooth upper bound of the crossing."""
  from envs import plants
  scene = tune.default_scene()
  robot = scene.robot
  rng = np.random.default_rng(1)
  q0 = jnp.asarray(np.asarray(ibvs.HOME_Q) + 0.05 * rng.normal(size=N))
  lim = robot.limits.replace(q_min=q0 - 0.01, q_max=q0 + 0.01)
  params = plants.PlantParams(limits=lim, payload=jnp.asarray(8.0))
  cmds = jnp.asarray(rng.uniform(-1.0, 1.0, (6, N)) * np.asarray(robot.limits.v_max))
  h = 0.004

  def roll(plant):
    def body(st, u):
      st, ev = plant.step(st, u, h, params)
      return st, (st.q, st.qd, ev.crossing, ev.saturated)
    return jax.lax.scan(body, plant.init(q0, params), cmds)[1]

  ref = jax.jit(lambda: roll(plants.dynamic_plant(robot, n_substeps=2)))()
  lean = jax.jit(lambda s: roll(tune.lean_dynamic_plant(robot, 2, soft=s, remat=True)))
  got = lean(jnp.asarray(0.0))
  for r, g in zip(ref, got):
    np.testing.assert_allclose(np.asarray(g), np.asarray(r), rtol=1e-9, atol=1e-12)
  assert np.any(np.asarray(ref[2]) > 0) and np.any(np.asarray(ref[3]))  # crossings and saturation happened
  # the precondition of envs.multibody.step (the dynamic plant's physics): no constraint rows, which
  # MuJoCo would add for limited joints or contacts
  import mujoco
  d = mujoco.MjData(robot.mj_model)
  d.qpos[:] = np.asarray(q0)
  mujoco.mj_forward(robot.mj_model, d)
  assert d.nefc == 0 and not robot.mj_model.jnt_limited.any()
  soft = np.asarray(lean(jnp.asarray(1e-4))[2])
  assert np.all(soft >= np.asarray(ref[2]) - 1e-15) and np.all(soft <= np.asarray(ref[2]) + 1e-4 * np.log(2) + 1e-15)


def test_servo_model_matches_envs():
  """At lag scale 1 the tuned servo keywords are `envs.dynamics.servo_lag_model`'s (lag matrix, measured
  velocity, disturbance estimate), the lag scales its rows, and decel / a_max come from the parameters."""
  from envs import dynamics, multibody, plants
  scene = tune.default_scene()
  robot = scene.robot
  rng = np.random.default_rng(2)
  q = jnp.asarray(np.asarray(ibvs.HOME_Q) + 0.1 * rng.normal(size=N))
  v, qacc, u = (jnp.asarray(rng.normal(size=N)) for _ in range(3))
  state = plants.PlantState(q=q, qd=v, data=multibody.StepData(q, v, u, qacc, jnp.zeros_like(q)))
  params = plants.PlantParams(limits=robot.limits, payload=jnp.asarray(4.0))
  limits_fn, servo_fn = tune.controller_models(robot, CFG)
  th = tune.theta_from(1.0, 0.5, 1.0)
  out = jax.jit(servo_fn)(th, state, params)
  ref = jax.jit(dynamics.servo_lag_model(robot))(state, params)
  for k in ("lag", "qd_meas", "drift"):
    np.testing.assert_allclose(out[k], ref[k], rtol=1e-12, atol=1e-15)
  np.testing.assert_allclose(out["decel"], 0.5 * tune.SHEET)
  s = np.linspace(0.5, 2.0, N)
  out2 = jax.jit(servo_fn)(th.at[SL["lag"]].set(jnp.log(s)), state, params)
  np.testing.assert_allclose(out2["lag"], s[:, None] * np.asarray(ref["lag"]), rtol=1e-12)
  lim = jax.jit(limits_fn)(th, robot.limits, state, params)
  np.testing.assert_allclose(lim.a_max, tune.SHEET)
  np.testing.assert_allclose(lim.a_min, -tune.SHEET)


def test_reverse_matches_forward_and_central_differences(fns, episodes):
  """Reverse mode through the runner (remat), bounds, solver and the MJX plant agrees with forward mode
  (jvp) and with central differences, along random directions and per head, with every head acting."""
  jvp = tune.get_jvp(CFG)
  near = _near_limits(episodes, 1e-3)
  th = tune.theta_from(1.0, 0.4, 0.8)
  dual = tune.make_dual(rho=10.0, mu=(0.5, 0.5), ref=(1e-4, 1e-4), soft=2e-4)
  L, aux, g = fns.grad(th, near, dual)
  assert np.all(np.isfinite(np.asarray(g)))
  assert np.all(np.asarray(g)[np.setdiff1d(np.arange(th.size), FREE)] == 0)
  for h in tune.HEADS:
    assert np.sum(np.abs(np.asarray(g)[SL[h]]) > 0) >= 3, (h, g)
  assert float(jnp.max(aux.terms.worst)) > 0
  rng = np.random.default_rng(0)
  checks = tune.check_gradients(fns.grad, jvp, near, th, dual, FREE, n_dirs=2)
  for h in tune.HEADS:  # one direction per head
    idx = np.arange(SL[h].start, SL[h].stop)
    checks += tune.check_gradients(fns.grad, jvp, near, th, dual, idx, n_dirs=1, seed=int(rng.integers(1 << 30)))
  for c in checks:
    np.testing.assert_allclose(c["reverse"], c["forward"], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(c["reverse"], c["central"], rtol=2e-4, atol=1e-9)


def test_constraint_reacts_to_unsafe_estimates(fns, episodes):
  """With the controller's position limits 10 mrad from q0 but the true ones 1 mrad (an estimate error, so
  that 8 periods are enough to cross), a 4x larger acceleration box is faster and crosses deeper than the
  conservative guess: with the conservative guess's references its constraints are violated (c > 0), the
  conservative guess itself is on the boundary (c = 0)."""
  q0 = episodes.q0
  near = dataclasses.replace(episodes, limits=episodes.limits.replace(q_min=q0 - 1e-2, q_max=q0 + 1e-2),
                             true_limits=episodes.true_limits.replace(q_min=q0 - 1e-3, q_max=q0 + 1e-3))
  d0 = tune.make_dual(soft=2e-4)
  _, aux = fns.value(tune.theta_from(tune.CONSERVATIVE), near, d0)
  w = aux.terms.worst
  assert np.all(np.asarray(aux.metrics.worst_crossing).max(axis=-1) > 1e-3)  # both episodes cross
  dual = d0._replace(ref=jnp.stack([jnp.mean(w), tune.topk_mean(w, CFG.alpha)]))
  _, aux_c = fns.value(tune.theta_from(tune.CONSERVATIVE), near, dual)
  np.testing.assert_allclose(aux_c.c, 0.0, atol=1e-12)
  _, aux_u = fns.value(tune.theta_from(4.0, 0.5, 1.0), near, dual)
  assert np.all(np.asarray(aux_u.c) > 0.5), aux_u.c  # > 0.5 mrad deeper
  assert float(aux_u.f) < float(aux_c.f)  # ... and faster: the trade-off the constraint arbitrates


def test_compiled_ahead_of_time_then_run():
  """`Compiled.compile` builds the executable without running it (the budget split of `--budget-s` comes
  after it); the first call then records its run time, and the same shapes never compile again."""
  c = tune.Compiled(lambda x: 2.0 * x, "double")
  x = jnp.arange(3.0)
  c.compile(x)
  assert len(c.stats) == 1 and c.stats[0]["first_run_s"] is None and c.stats[0]["compile_s"] >= 0
  np.testing.assert_array_equal(c(x), 2.0 * np.arange(3.0))
  assert c.stats[0]["first_run_s"] >= 0
  c(x + 1.0)
  c.compile(x)
  assert len(c.stats) == 1
  c(jnp.arange(4.0))
  assert len(c.stats) == 2 and c.stats[1]["first_run_s"] >= 0


def test_cli_help(capsys):
  with pytest.raises(SystemExit) as e:
    tune.main(["--help"])
  assert e.value.code == 0
  out = capsys.readouterr().out
  for flag in ("--preset", "--batch", "--test", "--starts", "--model", "--mode", "--bench", "--docs"):
    assert flag in out


def test_cli_runs(fns, tmp_path):
  """The CLI end to end at the fixture's sizes (its compiled functions): JSON, table, episodes and figure;
  every start and its tuned point are rows; the baselines have the adam runs' episode budget."""
  out = tune.main(CLI + ["--out", str(tmp_path), "--budget-s", "1e6"])  # the budgeted path, never binding
  for f in ("tune.json", "table.md", "heldout_episodes.npz", "tune_curve.png"):
    assert os.path.getsize(tmp_path / f) > 0, f
  js = json.loads((tmp_path / "tune.json").read_text())
  rows = js["heldout"]
  for r in ("conservative (lag-aware)", "data sheet (lag-aware)", "random search best", "start const 1:0.5:1",
            "tuned const 1:0.5:1"):
    assert r in rows, (r, list(rows))
  assert any(r.startswith("grid best") for r in rows)
  assert all(r["n"] == 4 for r in rows.values())
  assert len(js["searches"]["random search"]["records"]) == 2 == len(js["runs"]["const 1:0.5:1"]["history"])
  assert js["credit"][0]["run"] == "const 1:0.5:1"
  assert out["timing"]["mode"] == "reverse" and out["timing"]["value_from_grad"]
