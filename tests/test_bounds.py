"""The velocity box of SPEC section 2: the stop guarantee, continuity, priorities, labels."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpjax
from qpjax import Limit

N_JOINTS = 20_000
STEPS = 3_000


def _random_joints(seed, n=N_JOINTS, asymmetric=True):
  rng = np.random.default_rng(seed)
  q_min = rng.uniform(-3, 0, n)
  q_max = q_min + rng.uniform(0.05, 4, n)
  v_max = 10 ** rng.uniform(-1, 1, n)
  a_max = 10 ** rng.uniform(-1, 1.7, n)
  a_min = -a_max * (10 ** rng.uniform(-0.5, 0.5, n) if asymmetric else 1.0)
  h = 10 ** rng.uniform(-3, -1, n)  # one period per joint: the box is elementwise
  q0 = q_min + (q_max - q_min) * rng.uniform(0.01, 0.99, n)
  lim = qpjax.JointLimits(q_min=q_min, q_max=q_max, v_max=v_max, a_max=a_max, a_min=a_min)
  return lim, jnp.asarray(h), jnp.asarray(q0)


def _simulate(lim, h, q0, *, policy, plant, variant, steps=STEPS, seed=0):
  """Worst-case command sequences; returns the worst crossing and the range used."""

  def step(carry, key):
    q, qd_prev, worst, lo_used, hi_used = carry
    lo, hi, _ = qpjax.velocity_bounds(lim, q, qd_prev, h, variant=variant)
    u = jax.random.uniform(key, q.shape)
    if policy == "top":
      qd = hi
    elif policy == "bottom":
      qd = lo
    elif policy == "bang":  # switch between the ends at random
      qd = jnp.where(u < 0.5, lo, hi)
    else:
      qd = lo + u * (hi - lo)
    if plant == "hold":
      q = q + h * qd
    else:
      q = q + h * 0.5 * (qd_prev + qd)
    cross = jnp.maximum(q - lim.q_max, lim.q_min - q)
    frac = (q - lim.q_min) / (lim.q_max - lim.q_min)
    return (q, qd, jnp.maximum(worst, cross), jnp.minimum(lo_used, frac),
            jnp.maximum(hi_used, frac)), None

  keys = jax.random.split(jax.random.PRNGKey(seed), steps)
  n = q0.shape[0]
  init = (q0, jnp.zeros(n), jnp.full(n, -jnp.inf), jnp.full(n, jnp.inf), jnp.full(n, -jnp.inf))
  (q, _, worst, lo_used, hi_used), _ = jax.jit(lambda c, k: jax.lax.scan(step, c, k))(init, keys)
  return np.asarray(worst), np.asarray(lo_used), np.asarray(hi_used)


@pytest.mark.parametrize("plant", ["hold", "ramp"])
@pytest.mark.parametrize("policy", ["top", "bottom", "bang", "random"])
def test_paper_bounds_never_cross_a_limit(plant, policy):
  lim, h, q0 = _random_joints(1)
  worst, lo_used, hi_used = _simulate(lim, h, q0, policy=policy, plant=plant, variant="paper")
  rng_ = np.asarray(lim.q_max - lim.q_min)
  assert np.all(worst <= 1e-12 * rng_), f"crossing {worst.max()}"
  if policy == "top":
    used = np.median(hi_used)
    print(f"\n{plant}: median closest approach {100 * used:.2f} % of the range")
    assert used > 0.95  # the bounds do not waste the range
  if policy == "bottom":
    assert np.median(1 - lo_used) > 0.95


def test_exact_hold_is_tight_for_hold_and_unsafe_for_ramp():
  lim, h, q0 = _random_joints(2, n=5000)
  worst_hold, _, used = _simulate(lim, h, q0, policy="top", plant="hold", variant="exact-hold")
  rng_ = np.asarray(lim.q_max - lim.q_min)
  assert np.all(worst_hold <= 1e-9 * rng_)
  assert np.median(used) > 0.995
  worst_ramp, _, _ = _simulate(lim, h, q0, policy="top", plant="ramp", variant="exact-hold")
  assert np.mean(worst_ramp > 1e-9 * rng_) > 0.1  # crossings happen


def test_staircase_matches_its_definition():
  # S(d) is the first step of the staircase v, v - Ah, ... whose travel h*sum(v_k) is d.
  rng = np.random.default_rng(3)
  for _ in range(200):
    A, h = 10 ** rng.uniform(-1, 1.5), 10 ** rng.uniform(-3, -1)
    d = 10 ** rng.uniform(-5, 1)
    v = float(qpjax.staircase_speed(jnp.asarray(d), A, h))
    steps = np.arange(0, int(v / (A * h)) + 2)
    speeds = np.maximum(v - A * h * steps, 0.0)
    travel = h * speeds.sum()
    last = speeds[speeds > 0][-1]
    assert travel == pytest.approx(d, rel=1e-9, abs=1e-15)
    assert 0 <= last <= A * h * (1 + 1e-9)
  assert float(qpjax.staircase_speed(jnp.asarray(0.0), 1.0, 0.01)) == 0.0
  assert float(qpjax.staircase_speed(jnp.asarray(-1.0), 1.0, 0.01)) == 0.0


def test_bounds_are_continuous_in_q_and_a_max():
  lim = qpjax.JointLimits(q_min=[-1.0], q_max=[1.0], v_max=[50.0], a_max=[7.0], a_min=[-3.0])
  h = 0.01
  qs = jnp.linspace(-1.2, 1.2, 200_001)[:, None]
  lo, hi, _ = jax.vmap(lambda q: qpjax.velocity_bounds(lim, q, jnp.zeros(1), h))(qs)
  dq = float(qs[1, 0] - qs[0, 0])
  # A jump would be at least ~A*h = 0.03; the slope near the limit is bounded by ~sqrt(A/d).
  assert float(jnp.max(jnp.abs(jnp.diff(hi[:, 0])))) < 1e-3
  assert float(jnp.max(jnp.abs(jnp.diff(lo[:, 0])))) < 1e-3
  assert dq < 2e-5
  a = jnp.linspace(0.5, 30.0, 100_001)
  f = lambda am: qpjax.velocity_bounds(lim.replace(a_max=am[None], a_min=-am[None]),
                                       jnp.array([0.9]), jnp.array([0.5]), h)[:2]
  lo_a, hi_a = jax.vmap(f)(a)
  assert float(jnp.max(jnp.abs(jnp.diff(hi_a[:, 0])))) < 1e-3
  assert float(jnp.max(jnp.abs(jnp.diff(lo_a[:, 0])))) < 1e-3
  # ... and so they have finite gradients almost everywhere.
  g = jax.grad(lambda am: f(am)[1][0])(jnp.asarray(7.0))
  assert np.isfinite(float(g)) and float(g) != 0.0


def test_labels_and_conflict_priority():
  h = 0.01
  lim = qpjax.JointLimits(q_min=-np.ones(5), q_max=np.ones(5), v_max=np.full(5, 1.0),
                          a_max=np.full(5, 10.0))
  q = jnp.array([0.0, 0.0, 0.0, 0.999, 1.2])
  qd_prev = jnp.array([0.0, 0.995, 3.0, 0.9, 0.0])
  lo, hi, info = qpjax.velocity_bounds(lim, q, qd_prev, h)
  lo, hi = np.asarray(lo), np.asarray(hi)
  assert np.all(lo <= hi) and np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
  # joint 0: at rest mid-range -> acceleration box on both sides
  assert (info.lo_by[0], info.hi_by[0]) == (Limit.ACCELERATION, Limit.ACCELERATION)
  assert hi[0] == pytest.approx(0.1) and lo[0] == pytest.approx(-0.1)
  # joint 1: near v_max -> velocity makes hi
  assert info.hi_by[1] == Limit.VELOCITY and hi[1] == pytest.approx(1.0)
  # joint 2: pushed to 3 v_max -> acceleration beats velocity: decelerate as fast as allowed
  assert bool(info.conflict[2]) and lo[2] == hi[2] == pytest.approx(2.9)
  assert info.hi_by[2] == Limit.ACCELERATION
  # joint 3: 1 mm from the limit at 0.9 rad/s -> position wins over acceleration
  assert bool(info.conflict[3]) and info.hi_by[3] == Limit.POSITION
  assert hi[3] <= float(qpjax.position_speed(jnp.asarray(0.001), 10.0, h)) + 1e-12
  # joint 4: beyond the upper limit -> may only move back
  assert hi[4] <= 0.0 and info.hi_by[4] == Limit.POSITION


def test_nonfinite_state_gives_finite_flagged_box():
  lim = qpjax.JointLimits(q_min=-np.ones(3), q_max=np.ones(3), v_max=1.0, a_max=10.0)
  lo, hi, info = qpjax.velocity_bounds(lim, jnp.array([0.0, jnp.nan, 0.2]),
                                       jnp.array([0.5, 0.5, jnp.inf]), 0.01)
  assert bool(info.nonfinite)
  assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)
  assert float(hi[1]) == pytest.approx(0.4)  # unknown position: decelerate toward 0


def test_invalid_period_and_shapes_raise():
  lim = qpjax.JointLimits(q_min=-np.ones(3), q_max=np.ones(3), v_max=1.0, a_max=10.0)
  with pytest.raises(ValueError, match="period"):
    qpjax.velocity_bounds(lim, jnp.zeros(3), jnp.zeros(3), -0.01)
  with pytest.raises(ValueError, match="must match"):
    qpjax.velocity_bounds(lim, jnp.zeros(4), jnp.zeros(3), 0.01)
  with pytest.raises(ValueError, match="variant"):
    qpjax.velocity_bounds(lim, jnp.zeros(3), jnp.zeros(3), 0.01, variant="nope")
