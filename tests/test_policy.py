"""experiments.policy: the learned policy's loss gradient through qpjax.qp_control and the kinematic plant vs
central finite differences; the layer arm keeps the true limits where the no-layer arm does not; the arms
agree when no limit can act; the CLI's presets; the README section's example is self-contained.

One compiled program serves every test (the arm is a traced index; B = 2 episodes, T = 12 steps, a 1 x 8
MLP, float64 from conftest). The README block itself is run by tests/test_api.py
(`test_readme_examples_run` runs every README Python block); here it is only checked statically."""

import ast
import builtins
import dataclasses
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import policy

ROOT = pathlib.Path(__file__).resolve().parents[1]
CFG = policy.PolicyConfig(batch=2, T=12, hidden=8, depth=1, lam=4.0, block_prob=1.0)
LAYER, CLIP, NONE = (policy.ARMS.index(a) for a in ("layer", "clip", "none"))


@pytest.fixture(scope="module")
def setup():
  scene = policy.make_scene()
  sample = policy.make_sampler(scene, CFG)
  ep, fac = sample(0, 0)
  step_fn = policy.make_step_fn(scene, CFG)
  p0 = policy.init_params(scene, CFG)
  return scene, ep, fac, step_fn, p0, sample


def _aggressive(p0, scale=1.0, seed=1):
  """The initial parameters with a random last layer: a learned gain M(x) far from 0 (not the IBVS law)."""
  last = p0[-1]
  w = scale * jax.random.normal(jax.random.PRNGKey(seed), last["w"].shape) / np.sqrt(last["w"].shape[0])
  return p0[:-1] + [dict(w=w, b=scale * 0.3 * jnp.ones_like(last["b"]))]


def _with_limits(ep, delta):
  """The same episodes with every joint's (true and estimated) position limits at q0 -/+ delta."""
  lims = [dataclasses.replace(x, q_min=ep.q0 - delta, q_max=ep.q0 + delta) for x in (ep.limits, ep.true_limits)]
  return dataclasses.replace(ep, limits=lims[0], true_limits=lims[1])


def _tree_dot(a, b):
  return sum(jnp.sum(x * y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_initial_policy_is_the_ibvs_law(setup):
  scene, ep, _, _, p0, _ = setup
  lim = scene.robot.limits
  b = jnp.array([3.0, -2.0, 1.0, 0.5])
  q = jnp.asarray(ep.q0[0])
  out = policy.policy_b(p0, lim, q, jnp.zeros(7), b, lam=CFG.lam, err_scale=CFG.err_scale,
                        gain_scale=CFG.gain_scale)
  np.testing.assert_array_equal(out, b)  # zero last layer
  x = policy.policy_inputs(lim, q, jnp.zeros(7), b, lam=CFG.lam, err_scale=CFG.err_scale)
  assert x.shape == (scene.m + 2 * scene.robot.n,) and np.all(np.abs(x[scene.m:]) <= 1.0)
  A = jax.random.normal(jax.random.PRNGKey(2), (4, 7))
  np.testing.assert_allclose(policy.least_norm(A, b, 1e-12), jnp.linalg.pinv(A) @ b, rtol=1e-6)
  Ad, bd = policy.damped_task(A, b, 1e-4)  # least squares on the damping rows = least_norm
  np.testing.assert_allclose(jnp.linalg.lstsq(Ad, bd)[0], policy.least_norm(A, b, 1e-4), rtol=1e-9)


def test_gradient_through_the_layer_matches_finite_differences(setup):
  """d loss / d params through T steps of observation, policy, qp_control (position bounds active: limits
  0.05 rad from the start) and the ramp plant, vs a central difference along a random direction."""
  _, ep, fac, step_fn, p0, _ = setup
  params = _aggressive(p0, 0.3)
  ep = _with_limits(ep, 0.05)
  (L, m), g = step_fn(params, ep, fac.start_err, LAYER)
  leaves = jax.tree.leaves(g)
  assert np.isfinite(float(L)) and all(np.all(np.isfinite(x)) for x in leaves)
  assert all(float(jnp.max(jnp.abs(x))) > 0 for x in leaves)  # every layer gets a gradient
  assert int(np.sum(np.asarray(m.limit_hits))) == 0
  rng = np.random.default_rng(0)
  v = jax.tree.map(lambda x: jnp.asarray(rng.standard_normal(x.shape)), params)
  h = 1e-6
  lp = step_fn(jax.tree.map(lambda x, d: x + h * d, params, v), ep, fac.start_err, LAYER)[0][0]
  lm = step_fn(jax.tree.map(lambda x, d: x - h * d, params, v), ep, fac.start_err, LAYER)[0][0]
  fd = (float(lp) - float(lm)) / (2 * h)
  an = float(_tree_dot(g, v))
  assert abs(an) > 1e-6
  np.testing.assert_allclose(an, fd, rtol=1e-4)


def test_layer_keeps_the_limits_where_no_layer_crosses(setup):
  """Same episodes (limits 0.03 rad from the start on every joint, true = estimated), same aggressive policy:
  the no-layer arm drives joints into the hard stops and past v_max, the clip arm respects v_max only, the
  layer respects position, velocity and acceleration limits."""
  _, ep, fac, step_fn, p0, _ = setup
  params = _aggressive(p0, 1.0)
  ep = _with_limits(ep, 0.03)
  met = {arm: step_fn(params, ep, fac.start_err, arm)[0][1] for arm in (LAYER, CLIP, NONE)}
  hits = {arm: np.asarray(m.limit_hits).sum(-1) for arm, m in met.items()}
  worst = {arm: np.asarray(m.worst_crossing).max(-1) for arm, m in met.items()}
  vviol = {arm: np.asarray(m.vel_violation).max(-1) for arm, m in met.items()}
  assert np.all(hits[NONE] > 0) and np.all(worst[NONE] > 1e-4), (hits, worst)
  assert np.all(hits[LAYER] == 0) and np.all(worst[LAYER] == 0), (hits, worst)
  assert np.all(vviol[LAYER] <= 1e-9) and np.all(np.asarray(met[LAYER].acc_violation) <= 1e-9)
  assert np.all(vviol[CLIP] <= 1e-9) and np.any(vviol[NONE] > 1e-3), vviol
  for m in met.values():
    assert int(np.sum(np.asarray(m.nonfinite))) == 0


def test_arms_agree_when_no_limit_can_act(setup):
  """With limits far away (and no blocking), the layer's QP is the least-squares solution: the three arms
  follow the same trajectory."""
  _, ep, fac, step_fn, p0, _ = setup
  params = _aggressive(p0, 0.3)
  wide = [dataclasses.replace(x, q_min=ep.q0 - 50.0, q_max=ep.q0 + 50.0, v_max=1e3 * jnp.ones_like(x.v_max),
                              a_max=1e4 * jnp.ones_like(x.a_max), a_min=-1e4 * jnp.ones_like(x.a_max))
          for x in (ep.limits, ep.true_limits)]
  ep = dataclasses.replace(ep, limits=wide[0], true_limits=wide[1])
  out = {arm: step_fn(params, ep, fac.start_err, arm) for arm in (LAYER, CLIP, NONE)}
  (l0, m0), g0 = out[LAYER]
  for arm in (CLIP, NONE):
    (l1, m1), g1 = out[arm]
    np.testing.assert_allclose(l1, l0, rtol=1e-7)
    np.testing.assert_allclose(m1.final_err, m0.final_err, rtol=1e-6, atol=1e-8)
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1)):
      np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-9)


def test_damped_layer_gradient_on_redundant_tasks():
  """The layer's damping rows (`damped_task`) make the derivative of qp_control right on redundant tasks
  (m = 4 < n = 7) with 0-3 joints at a bound, where the minimiser of the undamped problem is not unique:
  d/dt of w . qd(A + t dA, b + t db) vs central differences on 64 random problems.

  Not to rounding: the solver's derivative uses a proximal weight ~sqrt(eps_mach) (qpjax/solver.py,
  `_final`), which biases it by ~weight / s^2 on the free face. Measured 2026-12-17 (400 problems, seed 0):
  error <= 5e-7 relative with no joint at a bound, up to 2e-5 absolute (values O(0.1-10)) with a joint at a
  bound, where central differences with steps 1e-4 ... 1e-6 agree among themselves to ~1e-7, so the
  difference is the derivative's. Undamped: median 5-17 % off (docs/policy_results.md)."""
  import qpjax
  n, m, h = 7, 4, 0.01
  lim = qpjax.JointLimits(q_min=-2.9 * jnp.ones(n), q_max=2.9 * jnp.ones(n), v_max=jnp.ones(n),
                          a_max=1000.0 * jnp.ones(n))

  def f(t, A, dA, b, db, w):
    Ad, bd = policy.damped_task(A + t * dA, b + t * db, CFG.damping)
    qd, info = qpjax.qp_control(lim, jnp.zeros(n), jnp.zeros(n), Ad, bd, h)
    return jnp.sum(w * qd), jnp.sum(info.at_lower) + jnp.sum(info.at_upper)

  def check(A, dA, b, db, w, e=1e-5):
    g = jax.grad(lambda t: f(t, A, dA, b, db, w)[0])(0.0)
    fd = (f(e, A, dA, b, db, w)[0] - f(-e, A, dA, b, db, w)[0]) / (2 * e)
    return g, fd, f(0.0, A, dA, b, db, w)[1]

  rng = np.random.default_rng(1)
  N = 64
  args = [rng.standard_normal((N, m, n)), rng.standard_normal((N, m, n)),
          rng.standard_normal((N, m)) * rng.uniform(0.3, 2.0, (N, 1)), rng.standard_normal((N, m)),
          rng.standard_normal((N, n))]
  g, fd, nb = jax.jit(jax.vmap(check))(*[jnp.asarray(x) for x in args])
  assert np.sum((nb >= 1) & (nb <= 2)) >= 5  # the cases the undamped derivative gets wrong are covered
  np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-4)
  free = np.asarray(nb) == 0
  np.testing.assert_allclose(g[free], fd[free], rtol=1e-6, atol=1e-8)  # no bound: to FD accuracy


def test_episode_loss_cap():
  """The capped episode loss: the raw normalised error where episodes converge (x <= 1, within x^3 / 3c^2),
  at most c with a vanishing, finite gradient where the features ran away (x ~ 1e13, as seen at B = 1,024)."""
  e0 = jnp.array([10.0, 10.0, 10.0, 0.5])
  mse = jnp.array([1.0, 50.0, 100.0, 0.25])  # x = 0.01, 0.5, 1, 0.25 (e0 floored at 1 px)
  x = np.array([0.01, 0.5, 1.0, 0.25])
  np.testing.assert_allclose(policy.episode_loss(mse, e0, 0.0), x, rtol=1e-6)
  rho = np.asarray(policy.episode_loss(mse, e0, 4.0))
  assert np.all(rho <= x) and np.all(x - rho <= x ** 3 / (3 * 16.0) + 1e-7)
  big = jnp.array([1e13 * 100.0])
  assert float(policy.episode_loss(big, jnp.array([10.0]), 4.0)[0]) <= 4.0
  g = jax.grad(lambda m: policy.episode_loss(m, jnp.array([10.0]), 4.0).sum())(big)
  assert np.isfinite(g).all() and abs(float(g[0])) < 1e-30
  g1 = jax.grad(lambda m: policy.episode_loss(m, e0, 4.0).sum())(mse)
  assert np.all(np.asarray(g1) > 0)  # still a descent signal on every converging episode


def test_sampler_is_deterministic_and_streams_differ(setup):
  _, ep, fac, _, _, sample = setup
  ep2, _ = sample(0, 0)
  np.testing.assert_array_equal(ep2.q0, ep.q0)
  ep_test, _ = sample(1, 0)
  assert not np.allclose(ep_test.q0, ep.q0)
  assert np.all(np.asarray(fac.block) >= 0)  # block_prob = 1: a blocking limit in every episode


def test_cli_presets_and_errors():
  _, cfg, arms = policy.parse_args([])
  assert cfg == policy.PolicyConfig() and arms == policy.ARMS
  _, cfg, _ = policy.parse_args(["--gpu", "--iters", "7"])
  assert cfg.batch >= 1024 and cfg.iters == 7
  _, cfg, arms = policy.parse_args(["--plant", "dynamic", "--arms", "layer,none"])
  assert cfg.plant == "dynamic" and arms == ("layer", "none")
  for bad in (["--arms", "layer,qp"], ["--batch", "0"], ["--plant", "real"], ["--loss-cap", "-1"]):
    with pytest.raises(SystemExit):
      policy.parse_args(bad)


def _readme_section_code():
  text = (ROOT / "README.md").read_text()
  start = text.index("## Use qpjax as a safety layer in your own environment")
  nxt = text.find("\n## ", start + 3)
  section = text[start:nxt if nxt > 0 else None]
  blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
  assert len(blocks) == 1
  return blocks[0]


def test_readme_safety_layer_section_is_self_contained():
  """The section's block uses only names it defines or imports (so it runs when pasted alone), avoids the
  names tests/test_api.py checks after running all README blocks in one namespace, and uses the layer under
  jit, vmap and grad."""
  code = _readme_section_code()
  tree = ast.parse(code)
  defined, loaded = set(dir(builtins)), set()
  for node in ast.walk(tree):
    if isinstance(node, (ast.Import, ast.ImportFrom)):
      defined |= {(a.asname or a.name).split(".")[0] for a in node.names}
    elif isinstance(node, (ast.FunctionDef, ast.Lambda)):
      if isinstance(node, ast.FunctionDef):
        defined.add(node.name)
      args = node.args
      defined |= {a.arg for a in args.args + args.kwonlyargs + args.posonlyargs}
    elif isinstance(node, ast.Name):
      (defined if isinstance(node.ctx, ast.Store) else loaded).add(node.id)
  assert loaded <= defined, f"README safety-layer block uses undefined names {sorted(loaded - defined)}"
  top = {t.id for n in tree.body if isinstance(n, ast.Assign) for t in ast.walk(n) if isinstance(t, ast.Name)
         and isinstance(t.ctx, ast.Store)}
  checked = set(re.findall(r'ns\["(\w+)"\]', (ROOT / "tests" / "test_api.py").read_text()))
  assert checked and not top & checked, top & checked
  for name in ("qpjax.qp_control(", "jax.jit(", "jax.vmap(", "jax.value_and_grad(", "lag=", "qd_meas=", "optax."):
    assert name in code, name
