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


# ------------------------------------------------------------------ a separate braking deceleration (decel)
def _random_box_states(seed, n):
  """Symmetric random joints, positions concentrated near a limit, random previous commands."""
  rng = np.random.default_rng(seed)
  q_min = rng.uniform(-3, 0, n)
  q_max = q_min + rng.uniform(0.05, 4, n)
  a_max = 10 ** rng.uniform(-1, 1.7, n)
  h = 10 ** rng.uniform(-3, -1, n)
  lim = qpjax.JointLimits(q_min=q_min, q_max=q_max, v_max=10 ** rng.uniform(-1, 1, n), a_max=a_max)
  dist = a_max * h * h * 10 ** rng.uniform(-1, 3, n)
  q = np.where(rng.uniform(size=n) < 0.5, q_max - dist, q_min + dist)
  q = np.clip(q, q_min - 0.01, q_max + 0.01)
  qd = rng.normal(size=n) * 10 ** rng.uniform(-1, 0.5, n)
  return lim, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(h), rng


def test_decel_none_and_decel_equal_to_a_max_are_the_default():
  lim, q, qd, h, _ = _random_box_states(20, 20_000)
  ref = qpjax.velocity_bounds(lim, q, qd, h)
  for decel in (None, lim.a_max, np.asarray(lim.a_max)):
    out = qpjax.velocity_bounds(lim, q, qd, h, decel=decel)
    for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(out)):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # asymmetric limits: the default brakes with |a_min| toward q_max and a_max toward q_min
  rng = np.random.default_rng(21)
  a_min = -np.asarray(lim.a_max) * 10 ** rng.uniform(-0.5, 0.5, q.shape[0])
  alim = lim.replace(a_min=jnp.asarray(a_min))
  lo, hi, info = qpjax.velocity_bounds(alim, q, qd, h)
  p_hi = qpjax.position_speed(alim.q_max - q, -alim.a_min, h)
  p_lo = -qpjax.position_speed(q - alim.q_min, alim.a_max, h)
  ok = ~np.asarray(info.conflict)
  np.testing.assert_array_equal(np.asarray(hi)[ok], np.minimum(np.minimum(p_hi, qd + h * alim.a_max),
                                                               alim.v_max)[ok])
  np.testing.assert_array_equal(np.asarray(lo)[ok], np.maximum(np.maximum(p_lo, qd + h * alim.a_min),
                                                               -alim.v_max)[ok])
  # a scalar decel broadcasts
  lim3 = qpjax.JointLimits(q_min=-np.ones(3), q_max=np.ones(3), v_max=1.0, a_max=10.0)
  a = qpjax.velocity_bounds(lim3, jnp.array([0.9, 0.0, -0.95]), jnp.array([0.5, 0.0, -0.5]), 0.01, decel=2.0)
  b = qpjax.velocity_bounds(lim3, jnp.array([0.9, 0.0, -0.95]), jnp.array([0.5, 0.0, -0.5]), 0.01,
                            decel=jnp.full(3, 2.0))
  np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))


def test_smaller_decel_tightens_the_position_bound():
  """P_A(d) is non-increasing as A decreases for d >= 3 A h^2 (A the larger deceleration); closer to the
  limit the twice-applied staircase is (d - A h^2) / (2h), decreasing in A, and a smaller decel may allow
  up to A h / 3 more. The single staircase S (variant "exact-hold") is monotone everywhere."""
  rng = np.random.default_rng(22)
  n = 200_000
  A = 10 ** rng.uniform(-1, 1.7, n)
  h = 10 ** rng.uniform(-3, -1, n)
  k = rng.uniform(0.01, 1.0, n)
  d = A * h * h * 10 ** rng.uniform(-2, 3, n)
  r = d / (A * h * h)
  p_big = np.asarray(qpjax.position_speed(jnp.asarray(d), jnp.asarray(A), jnp.asarray(h)))
  p_small = np.asarray(qpjax.position_speed(jnp.asarray(d), jnp.asarray(k * A), jnp.asarray(h)))
  far = r >= 3.0
  tol = 1e-12 * np.maximum(1.0, p_big)
  assert np.all(p_small[far] <= p_big[far] + tol[far])
  assert np.any(p_small[~far] > p_big[~far] + tol[~far])  # the band near the limit is real
  assert np.max((p_small - p_big) / (A * h)) <= 1.0 / 3.0 + 1e-9
  band = (r >= 1.0) & (r < 3.0)
  np.testing.assert_allclose(p_big[band], (d - A * h * h)[band] / (2 * h[band]), rtol=1e-9, atol=1e-15)
  s_big = np.asarray(qpjax.position_speed(jnp.asarray(d), jnp.asarray(A), jnp.asarray(h), "exact-hold"))
  s_small = np.asarray(qpjax.position_speed(jnp.asarray(d), jnp.asarray(k * A), jnp.asarray(h), "exact-hold"))
  assert np.all(s_small <= s_big * (1 + 1e-12) + 1e-15)


def test_smaller_decel_never_loosens_a_conflict_free_box():
  """Outside the 3 A h^2 band and without a conflict (which collapses the box onto the position bound),
  the box with decel <= a_max lies inside the default box; the speed toward a limit never grows."""
  lim, q, qd, h, rng = _random_box_states(23, 200_000)
  k = rng.uniform(0.05, 1.0, q.shape[0])
  lo0, hi0, _ = qpjax.velocity_bounds(lim, q, qd, h)
  lo1, hi1, info = qpjax.velocity_bounds(lim, q, qd, h, decel=lim.a_max * k)
  lo0, hi0, lo1, hi1 = map(np.asarray, (lo0, hi0, lo1, hi1))
  band = 3 * np.asarray(lim.a_max * h * h)
  far = (np.asarray(lim.q_max - q) >= band) & (np.asarray(q - lim.q_min) >= band)
  sel = far & ~np.asarray(info.conflict)
  assert sel.sum() > 50_000
  tol = 1e-12 * (1.0 + np.abs(hi0) + np.abs(lo0))  # rounding of the two staircases
  assert np.all(hi1[sel] <= hi0[sel] + tol[sel]) and np.all(lo1[sel] >= lo0[sel] - tol[sel])
  # the position bound itself (speed toward each limit) is tighter wherever it is outside the band
  up = np.asarray(lim.q_max - q) >= band
  dn = np.asarray(q - lim.q_min) >= band
  p_hi = lambda a: np.asarray(qpjax.position_speed(lim.q_max - q, a, h))
  p_lo = lambda a: np.asarray(qpjax.position_speed(q - lim.q_min, a, h))
  assert np.all(p_hi(lim.a_max * k)[up] <= p_hi(lim.a_max)[up] * (1 + 1e-12))
  assert np.all(p_lo(lim.a_max * k)[dn] <= p_lo(lim.a_max)[dn] * (1 + 1e-12))


def _joints_for_decel(seed, n=2000):
  rng = np.random.default_rng(seed)
  q_min = rng.uniform(-3, 0, n)
  q_max = q_min + rng.uniform(0.05, 1, n)  # short ranges and long periods: 500 steps reach the limits
  a_max = 10 ** rng.uniform(-1, 1.7, n)
  a_min = -a_max * 10 ** rng.uniform(-0.5, 0.5, n)
  lim = qpjax.JointLimits(q_min=q_min, q_max=q_max, v_max=10 ** rng.uniform(-1, 1, n), a_max=a_max,
                          a_min=a_min)
  h = jnp.asarray(10 ** rng.uniform(-2.5, -1, n))
  q0 = jnp.asarray(q_min + (q_max - q_min) * rng.uniform(0.01, 0.99, n))
  true_decel = np.minimum(a_max, -a_min)  # available toward both limits
  return lim, h, q0, true_decel, rng


def _simulate_true_accel(lim, h, q0, decel, policy, plant, steps=500, seed=0):
  """Worst-case commands at hi / lo on a kinematic plant that realises at most the true accelerations
  [a_min, a_max] of `lim` (it equals the plain hold / ramp plant whenever the box has no conflict).
  Returns (worst crossing, conflicts per joint, closest approach to q_max and to q_min as range fractions)."""

  def step(c, key):
    q, cmd, v, worst, nconf, lo_used, hi_used = c
    lo, hi, info = qpjax.velocity_bounds(lim, q, cmd, h, decel=decel)
    qd = {"top": hi, "bottom": lo, "bang": jnp.where(jax.random.uniform(key, q.shape) < 0.5, lo, hi)}[policy]
    v_new = jnp.clip(qd, v + h * lim.a_min, v + h * lim.a_max)
    q = q + h * (v_new if plant == "hold" else 0.5 * (v + v_new))
    frac = (q - lim.q_min) / (lim.q_max - lim.q_min)
    return (q, qd, v_new, jnp.maximum(worst, jnp.maximum(q - lim.q_max, lim.q_min - q)),
            nconf + info.conflict.astype(jnp.int32), jnp.minimum(lo_used, frac), jnp.maximum(hi_used, frac)), None

  n = q0.shape[0]
  z = jnp.zeros(n)
  init = (q0, z, z, jnp.full(n, -jnp.inf), jnp.zeros(n, jnp.int32), jnp.full(n, jnp.inf), jnp.full(n, -jnp.inf))
  keys = jax.random.split(jax.random.PRNGKey(seed), steps)
  out, _ = jax.jit(lambda c, k: jax.lax.scan(step, c, k))(init, keys)
  worst, nconf, lo_used, hi_used = (np.asarray(x) for x in out[3:])
  return worst, nconf, 1.0 - lo_used, hi_used


@pytest.mark.parametrize("plant", ["hold", "ramp"])
@pytest.mark.parametrize("policy", ["top", "bottom", "bang"])
def test_decel_below_the_true_deceleration_never_crosses(plant, policy):
  lim, h, q0, true_decel, rng = _joints_for_decel(24)
  decel = true_decel * rng.uniform(0.05, 1.0, true_decel.shape)
  decel[:100] = true_decel[:100]  # the edge decel = true deceleration
  worst, nconf, near_lo, near_hi = _simulate_true_accel(lim, h, q0, decel, policy, plant)
  rng_ = np.asarray(lim.q_max - lim.q_min)
  assert np.all(worst <= 1e-12 * rng_), f"crossing {worst.max()}"
  assert nconf.sum() == 0  # the staircase never asked for more deceleration than the box allows
  if policy == "top":
    assert np.median(near_hi) > 0.99
  if policy == "bottom":
    assert np.median(near_lo) > 0.99


def test_decel_above_the_true_deceleration_crosses():
  """The control case: a braking estimate 3x the deceleration the plant can realise does cross."""
  lim, h, q0, _, _ = _joints_for_decel(25)
  too_high = 3.0 * np.maximum(np.asarray(lim.a_max), -np.asarray(lim.a_min))
  worst, nconf, _, _ = _simulate_true_accel(lim, h, q0, too_high, "top", "ramp")
  rng_ = np.asarray(lim.q_max - lim.q_min)
  assert np.mean(worst > 1e-9 * rng_) > 0.3 and nconf.sum() > 0


@pytest.mark.parametrize("variant", ["paper", "exact-hold"])
def test_gradient_wrt_decel_matches_finite_differences(variant):
  """d(lo, hi)/d decel (forward and reverse mode) vs central differences. The acceleration box and v_max are
  made loose, so that the position bound (braking with decel) makes the box, away from the limit's last
  3 decel h^2 where P does not depend on decel or is 0."""
  rng = np.random.default_rng(26)
  n = 4000
  decel = jnp.asarray(10 ** rng.uniform(-1, 1.7, n))
  h = jnp.asarray(10 ** rng.uniform(-3, -1, n))
  q_min = rng.uniform(-3, 0, n)
  q_max = q_min + 4.0
  lim = qpjax.JointLimits(q_min=q_min, q_max=q_max, v_max=1e6, a_max=1e6)
  dist = np.asarray(decel * h * h) * 10 ** rng.uniform(0.5, 4, n)
  up = rng.uniform(size=n) < 0.5
  q = jnp.asarray(np.where(up, q_max - dist, q_min + dist))
  qd = jnp.zeros(n)

  def box(dec):
    lo, hi, _ = qpjax.velocity_bounds(lim, q, qd, h, variant=variant, decel=dec)
    return jnp.stack([lo, hi])

  f = jax.jit(box)
  # the box is elementwise: one JVP with a direction of ones gives every d(lo_i, hi_i)/d decel_i
  _, g = jax.jit(lambda d: jax.jvp(box, (d,), (jnp.ones_like(d),)))(decel)
  g = np.asarray(g)
  eps = 1e-6 * decel
  fp, f0, fm = (np.asarray(f(decel + s * eps)) for s in (1.0, 0.0, -1.0))
  right, left = (fp - f0) / eps, (f0 - fm) / eps
  fd = (fp - fm) / (2 * eps)
  _, _, info = qpjax.velocity_bounds(lim, q, qd, h, variant=variant, decel=decel)
  near = np.stack([~up, up])  # the side facing the near limit
  assert np.all((np.stack([np.asarray(info.lo_by), np.asarray(info.hi_by)]) == Limit.POSITION)[near])
  smooth = np.abs(right - left) <= 1e-4 * np.abs(fd)  # not at a kink of floor(j)
  sel = near & smooth
  # (P can be locally independent of decel, e.g. P = d / (3h) for 3 <= d / (decel h^2) < 4.5, "paper")
  assert sel.sum() > 0.9 * n and np.mean(np.abs(g[sel]) > 0) > 0.9
  noise = 1e-14 * (1.0 + np.abs(f0)) / np.asarray(eps)  # rounding of the differences
  assert np.all(np.abs(g - fd)[sel] <= (1e-5 * np.abs(fd) + noise)[sel])
  assert np.all(g[1][up] >= -1e-12) and np.all(g[0][~up] <= 1e-12)  # more braking: not slower toward the limit
  # reverse mode agrees with forward mode
  gr = jax.grad(lambda d: jnp.sum(box(d)[1]))(decel)
  np.testing.assert_allclose(np.asarray(gr), g[1], rtol=1e-12, atol=1e-15)


def test_invalid_decel_raises_and_traced_decel_is_unchecked():
  lim = qpjax.JointLimits(q_min=-np.ones(3), q_max=np.ones(3), v_max=1.0, a_max=10.0)
  z = jnp.zeros(3)
  for bad in (0.0, -1.0, [1.0, np.nan, 1.0], [1.0, 2.0, np.inf], [1.0, -2.0, 3.0]):
    with pytest.raises(qpjax.QpjaxError, match="decel"):
      qpjax.velocity_bounds(lim, z, z, 0.01, decel=bad)
  with pytest.raises(qpjax.QpjaxError, match="decel"):
    qpjax.velocity_bounds(lim, z, z, 0.01, decel=jnp.ones(4))
  with pytest.raises(qpjax.QpjaxError, match="decel"):
    qpjax.qp_control(lim, z, z, jnp.ones((1, 3)), jnp.zeros(1), 0.01, decel=-1.0)
  # traced values are not checked (no exceptions inside jit); a valid one works under jit and vmap
  f = jax.jit(lambda d: qpjax.velocity_bounds(lim, jnp.full(3, 0.99), z, 0.01, decel=d)[1])
  assert np.all(np.isfinite(np.asarray(f(jnp.full(3, 2.0)))))
  hs = jax.vmap(f)(jnp.array([[1.0, 2.0, 4.0], [8.0, 16.0, 32.0]]))
  assert hs.shape == (2, 3) and np.all(np.isfinite(np.asarray(hs)))


# ------------------------------------------------------------------ lag-aware state feedback (lag, qd_meas)
def _lag_joints(seed, n, tau_max=5.0):
  """Random joints as `_random_joints`, plus a true servo time constant tau ~ U(0, tau_max h)."""
  lim, h, q0 = _random_joints(seed, n=n)
  tau = jnp.asarray(np.random.default_rng(seed + 1000).uniform(0.0, tau_max, n)) * h
  return lim, h, q0, tau


def _simulate_lag(lim, true_lim, h, q0, tau_true, lag, policy, *, decel=None, steps=STEPS, seed=0,
                  disturbance=None, drift=None):
  """Worst-case commands at the box of `lim` (lag-aware when `lag` is not None, measured velocity = the
  plant's) on the first-order saturating servo `envs.plants.lag_step` with the accelerations of `true_lim`
  and an optional constant velocity disturbance (the servo then tracks u + disturbance).
  Returns (worst crossing inside any period, closest approach to q_max, to q_min as range fractions)."""
  from envs.plants import lag_step
  dist = 0.0 if disturbance is None else disturbance

  def step(c, key):
    q, v, cmd, worst, lo_used, hi_used = c
    kw = {} if lag is None else dict(lag=lag, qd_meas=v, drift=drift)
    lo, hi, _ = qpjax.velocity_bounds(lim, q, cmd, h, decel=decel, **kw)
    u = jax.random.uniform(key, q.shape)
    qd = {"top": hi, "bottom": lo, "bang": jnp.where(u < 0.5, lo, hi), "random": lo + u * (hi - lo)}[policy]
    q, v, top, bottom, _ = lag_step(true_lim, q, v, qd + dist, tau_true, h)
    cross = jnp.maximum(top - lim.q_max, lim.q_min - bottom)
    span = lim.q_max - lim.q_min
    return (q, v, qd, jnp.maximum(worst, cross), jnp.minimum(lo_used, (bottom - lim.q_min) / span),
            jnp.maximum(hi_used, (top - lim.q_min) / span)), None

  n = q0.shape[0]
  z = jnp.zeros(n)
  init = (q0, z, z, jnp.full(n, -jnp.inf), jnp.full(n, jnp.inf), jnp.full(n, -jnp.inf))
  keys = jax.random.split(jax.random.PRNGKey(seed), steps)
  out, _ = jax.jit(lambda c, k: jax.lax.scan(step, c, k))(init, keys)
  worst, lo_used, hi_used = (np.asarray(x) for x in out[3:])
  return worst, 1.0 - lo_used, hi_used


def _stack3(x):
  return jnp.concatenate([x, x, x])


@pytest.mark.parametrize("policy", ["top", "bottom", "bang", "random"])
def test_lag_bound_never_crosses_on_the_lag_plant(policy):
  """20,000 joints x 3,000 steps, tau_true ~ U(0, 5h), random h, v_max, asymmetric a_min / a_max, each joint
  three times: with lag = tau_true, with an over-estimate lag = tau_true * U(1, 3) + U(0, 5) h, and with
  lag = 0, which is the paper's (lag=None) bound until a joint crosses (test_lag_zero_is_the_paper_bound_...)
  and which the same plant makes cross (so the test discriminates)."""
  lim1, h1, q01, tau1 = _lag_joints(31, N_JOINTS)
  n = N_JOINTS
  rng = np.random.default_rng(32)
  over = tau1 * jnp.asarray(rng.uniform(1, 3, n)) + jnp.asarray(rng.uniform(0, 5, n)) * h1
  lim = jax.tree.map(_stack3, lim1)
  h, q0, tau = _stack3(h1), _stack3(q01), _stack3(tau1)
  lag = jnp.concatenate([tau1, over, jnp.zeros(n)])
  worst, near_lo, near_hi = _simulate_lag(lim, lim, h, q0, tau, lag, policy)
  rng_ = np.asarray(_stack3(lim1.q_max - lim1.q_min))
  crossed = worst > 1e-12 * rng_
  exact, overest, paper = crossed[:n], crossed[n:2 * n], crossed[2 * n:]
  assert exact.sum() == 0, f"lag = tau_true: {exact.sum()} crossings, worst {worst[:n].max()}"
  assert overest.sum() == 0, f"lag > tau_true: {overest.sum()} crossings, worst {worst[n:2 * n].max()}"
  assert paper.mean() > 0.2, f"the lag-free bound should cross on the lag plant, {paper.mean()}"
  if policy == "top":  # the exact lag does not waste the range
    assert np.median(near_hi[:n]) > 0.95
  if policy == "bottom":
    assert np.median(near_lo[:n]) > 0.95


def test_lag_zero_is_the_paper_bound_inside_the_limits():
  """lag = 0 (state feedback on, lead point = q): the paper's box wherever the joint is inside its limits;
  lag=None, qd_meas=None is the default call."""
  lim, q, qd, h, rng = _random_box_states(33, 50_000)
  ref = qpjax.velocity_bounds(lim, q, qd, h)
  out = qpjax.velocity_bounds(lim, q, qd, h, lag=0.0, qd_meas=jnp.asarray(rng.normal(size=q.shape[0])))
  same = qpjax.velocity_bounds(lim, q, qd, h, lag=None, qd_meas=None)
  for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(same)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  inside = np.asarray((q <= lim.q_max) & (q >= lim.q_min))
  assert inside.mean() > 0.8
  for a, b in zip(ref[:2], out[:2]):
    np.testing.assert_array_equal(np.asarray(a)[inside], np.asarray(b)[inside])


def test_lag_bound_with_true_accelerations_unlike_the_estimates():
  """The guarantee needs the braking deceleration (decel) to be available, not the acceleration box to be
  exact: true accelerations 0.5-3x the estimates, decel <= the true deceleration -> no crossing; a braking
  estimate above the true deceleration -> crossings."""
  n = 20_000
  lim, h, q0, tau = _lag_joints(34, n)
  rng = np.random.default_rng(35)
  k = jnp.asarray(rng.uniform(0.5, 3.0, n))
  true = lim.replace(a_max=lim.a_max * k, a_min=lim.a_min * k)
  avail = jnp.minimum(true.a_max, -true.a_min)
  rng_ = np.asarray(lim.q_max - lim.q_min)
  for policy in ("top", "bang"):
    decel = avail * jnp.asarray(rng.uniform(0.3, 1.0, n))
    worst, _, _ = _simulate_lag(lim, true, h, q0, tau, tau, policy, decel=decel, steps=2000)
    assert np.all(worst <= 1e-12 * rng_), f"{policy}: crossing {worst.max()}"
  worst, _, _ = _simulate_lag(lim, true, h, q0, tau, tau, "top", decel=3.0 * avail, steps=2000)
  assert np.mean(worst > 1e-9 * rng_) > 0.3


def test_lead_point_beyond_a_limit_is_commanded_back():
  lim = qpjax.JointLimits(q_min=-np.ones(3), q_max=np.ones(3), v_max=2.0, a_max=10.0)
  h = 0.01
  q = jnp.array([0.99, -0.99, 0.0])
  v = jnp.array([0.8, -0.8, 0.0])  # lead points 0.99 + 0.05 * 0.8 = 1.03 and -1.03: 30 mm beyond
  lo, hi, info = qpjax.velocity_bounds(lim, q, v, h, lag=0.05, qd_meas=v)
  lo, hi = np.asarray(lo), np.asarray(hi)
  assert np.all(lo <= hi)
  # back to the limit in one period would be -3 rad/s: -v_max, beyond the acceleration box (position wins)
  assert hi[0] == pytest.approx(-2.0) and lo[0] == pytest.approx(-2.0)
  assert hi[1] == pytest.approx(2.0) and lo[1] == pytest.approx(2.0)
  assert info.hi_by[0] == Limit.POSITION and info.lo_by[1] == Limit.POSITION
  assert bool(info.conflict[0]) and bool(info.conflict[1])
  assert (float(lo[2]), float(hi[2])) == pytest.approx((-0.1, 0.1))  # joint 2: the acceleration box
  # the paper's bound sees q inside the limit and lets the joint move on
  _, hi0, _ = qpjax.velocity_bounds(lim, q, v, h)
  assert float(hi0[0]) > 0.0
  # a joint at rest 1 mm beyond its limit, loose acceleration box: back in one period (-0.1 rad/s)
  lo, hi, _ = qpjax.velocity_bounds(lim.replace(a_max=jnp.full(3, 1e3), a_min=jnp.full(3, -1e3)),
                                    jnp.array([1.001, 0.0, 0.0]), jnp.zeros(3), h, lag=0.05, qd_meas=jnp.zeros(3))
  assert float(hi[0]) == pytest.approx(-0.1) and float(lo[0]) <= -0.1


def test_lag_gradients_match_finite_differences():
  """d hi / d(lag, qd_meas, a_min) and d lo / d(lag, qd_meas, a_max) (jvp and grad) vs central differences,
  where the position bound makes the box."""
  rng = np.random.default_rng(36)
  n = 4000
  A = 10 ** rng.uniform(-1, 1.7, n)
  h = jnp.asarray(10 ** rng.uniform(-3, -1, n))
  q_min = rng.uniform(-3, 0, n)
  q_max = q_min + 4.0
  tau = jnp.asarray(rng.uniform(0.2, 5.0, n)) * h
  up = rng.uniform(size=n) < 0.5
  v = jnp.asarray(np.where(up, 1.0, -1.0) * 10 ** rng.uniform(-1, 0.5, n))
  dist = np.asarray(A * h * h) * 10 ** rng.uniform(0.5, 4, n) + np.asarray(tau * jnp.abs(v))
  q = jnp.asarray(np.where(up, q_max - dist, q_min + dist))
  lim = qpjax.JointLimits(q_min=q_min, q_max=q_max, v_max=1e6, a_max=1e6)  # loose box: position decides
  decel = jnp.asarray(A)

  def box(tau, v, dec):
    lo, hi, _ = qpjax.velocity_bounds(lim, q, v, h, lag=tau, qd_meas=v, decel=dec)
    return jnp.where(jnp.asarray(up), hi, lo)  # the side facing the near limit

  f = jax.jit(box)
  f0 = np.asarray(f(tau, v, decel))
  _, _, info = qpjax.velocity_bounds(lim, q, v, h, lag=tau, qd_meas=v, decel=decel)
  assert np.all(np.where(up, np.asarray(info.hi_by), np.asarray(info.lo_by)) == Limit.POSITION)
  args = [tau, v, decel]
  for i, rel in enumerate((1e-6, 1e-7, 1e-6)):
    ones = [jnp.zeros_like(a) for a in args]
    ones[i] = jnp.ones_like(args[i])
    _, g = jax.jvp(f, tuple(args), tuple(ones))
    g = np.asarray(g)
    eps = rel * np.maximum(np.abs(np.asarray(args[i])), 1e-3)
    pm = [list(args), list(args)]
    pm[0][i] = args[i] + eps
    pm[1][i] = args[i] - eps
    fp, fm = np.asarray(f(*pm[0])), np.asarray(f(*pm[1]))
    right, left = (fp - f0) / eps, (f0 - fm) / eps
    fd = (fp - fm) / (2 * eps)
    smooth = np.abs(right - left) <= 1e-4 * np.abs(fd) + 1e-9
    assert smooth.mean() > 0.9
    noise = 1e-13 * (1.0 + np.abs(f0)) / eps
    assert np.all(np.abs(g - fd)[smooth] <= (1e-5 * np.abs(fd) + noise)[smooth]), i
    if i == 0:  # a longer lag never allows more speed toward the near limit
      assert np.all(np.where(up, g, -g)[smooth] <= 1e-12) and np.mean(np.abs(g[smooth]) > 0) > 0.9
    # reverse mode agrees with forward mode
    gr = jax.grad(lambda x: jnp.sum(f(*[x if j == i else a for j, a in enumerate(args)])))(args[i])
    np.testing.assert_allclose(np.asarray(gr), g, rtol=1e-12, atol=1e-15)


def test_invalid_lag_and_nonfinite_measured_velocity():
  lim = qpjax.JointLimits(q_min=-np.ones(3), q_max=np.ones(3), v_max=1.0, a_max=10.0)
  z = jnp.zeros(3)
  for bad in (-0.01, [0.01, np.nan, 0.0], [0.0, np.inf, 0.0], [0.01, -1.0, 0.0]):
    with pytest.raises(qpjax.QpjaxError, match="lag"):
      qpjax.velocity_bounds(lim, z, z, 0.01, lag=bad)
  with pytest.raises(qpjax.QpjaxError, match="lag"):
    qpjax.qp_control(lim, z, z, jnp.ones((1, 3)), jnp.zeros(1), 0.01, lag=jnp.ones(4))
  with pytest.raises(qpjax.QpjaxError, match="qd_meas"):
    qpjax.velocity_bounds(lim, z, z, 0.01, lag=0.01, qd_meas=jnp.zeros(4))
  # a non-finite measured velocity: that joint decelerates toward 0, flagged; the others are unaffected
  qd_prev = jnp.array([0.5, 0.5, 0.5])
  lo, hi, info = qpjax.velocity_bounds(lim, z, qd_prev, 0.01, lag=0.02, qd_meas=jnp.array([0.5, jnp.nan, 0.5]))
  assert bool(info.nonfinite) and float(lo[1]) == float(hi[1]) == pytest.approx(0.4)
  assert float(hi[0]) == pytest.approx(0.6)
  _, _, info = qpjax.velocity_bounds(lim, z, qd_prev, 0.01, lag=0.02, qd_meas=qd_prev)
  assert not bool(info.nonfinite)
  # traced lag under jit / vmap
  f = jax.jit(lambda t: qpjax.velocity_bounds(lim, jnp.full(3, 0.9), qd_prev, 0.01, lag=t, qd_meas=qd_prev)[1])
  hs = jax.vmap(f)(jnp.array([0.0, 0.02, 0.05]))
  assert hs.shape == (3, 3) and np.all(np.diff(np.asarray(hs)[:, 0]) <= 0)


@pytest.mark.parametrize("policy", ["top", "bang"])
def test_drift_keeps_a_disturbed_servo_inside(policy):
  """A constant velocity disturbance delta the servo does not reject (it tracks u + delta), |delta| up to
  0.3 v_max: with drift = delta no crossing, also with the lag over-estimated; ignoring it (drift=None)
  crosses."""
  n = 10_000
  lim1, h1, q01, tau1 = _lag_joints(37, n)
  rng = np.random.default_rng(38)
  delta1 = jnp.asarray(rng.uniform(-0.3, 0.3, n)) * lim1.v_max
  lim = jax.tree.map(_stack3, lim1)
  h, q0, tau, delta = _stack3(h1), _stack3(q01), _stack3(tau1), _stack3(delta1)
  drift = jnp.concatenate([delta1, delta1, jnp.zeros(n)])
  lag = jnp.concatenate([tau1, tau1 * jnp.asarray(rng.uniform(1, 3, n)), tau1])
  worst, near_lo, near_hi = _simulate_lag(lim, lim, h, q0, tau, lag, policy, steps=2000, disturbance=delta,
                                          drift=drift)
  crossed = worst > 1e-12 * np.asarray(_stack3(lim1.q_max - lim1.q_min))
  assert crossed[:n].sum() == 0, f"drift = delta: {crossed[:n].sum()} crossings"
  assert crossed[n:2 * n].sum() == 0, f"lag > tau: {crossed[n:2 * n].sum()} crossings"
  assert crossed[2 * n:].mean() > 0.2, f"ignoring the disturbance should cross: {crossed[2 * n:].mean()}"
  if policy == "top":
    assert np.median(near_hi[:n]) > 0.95


def test_lag_matrix_lead_point_is_a_holding_plant():
  """For coupled linear velocity servos M qdd = K (u - qd) + f (M SPD, K diagonal, u held over a period),
  the lead point p = q + K^-1 M qd of the lag-matrix bound moves by exactly h (u + K^-1 f) per period; and
  what `velocity_bounds` does with a lag matrix."""
  rng = np.random.default_rng(39)
  B, n = 200, 4
  G = rng.normal(size=(B, n, n))
  M = G @ np.swapaxes(G, 1, 2) + np.eye(n)
  k = np.diagonal(M, axis1=1, axis2=2) / rng.uniform(0.005, 0.05, (B, n))
  f = rng.normal(size=(B, n))
  h = rng.uniform(0.005, 0.02, B)
  T = M / k[:, :, None]
  q, v, u = rng.normal(size=(B, n)), rng.normal(size=(B, n)), rng.normal(size=(B, n))
  Minv = np.linalg.inv(M)
  A = np.zeros((B, 2 * n, 2 * n))
  A[:, :n, n:] = np.eye(n)
  A[:, n:, n:] = -Minv * k[:, None, :]
  forcing = np.einsum("bij,bj->bi", Minv, k * u + f)
  big = np.zeros((B, 2 * n + 1, 2 * n + 1))
  big[:, :2 * n, :2 * n] = A
  big[:, n:2 * n, 2 * n] = forcing
  E = np.asarray(jax.vmap(jax.scipy.linalg.expm)(jnp.asarray(big * h[:, None, None])))
  x1 = np.einsum("bij,bj->bi", E[:, :2 * n, :2 * n], np.concatenate([q, v], 1)) + E[:, :2 * n, 2 * n]
  p0 = q + np.einsum("bij,bj->bi", T, v)
  p1 = x1[:, :n] + np.einsum("bij,bj->bi", T, x1[:, n:])
  np.testing.assert_allclose(p1, p0 + h[:, None] * (u + f / k), rtol=1e-9, atol=1e-11)
  # the bound with a lag matrix: the paper's position bound at the more conservative of the coupled lead
  # point p and the joint's own lead point q_j + T_jj qd_j, toward the side it moves to
  lim = qpjax.JointLimits(q_min=np.full(n, -50.0), q_max=np.full(n, 50.0), v_max=1e6, a_max=1e6)
  for b in range(5):
    lo, hi, _ = qpjax.velocity_bounds(lim, jnp.asarray(q[b]), jnp.zeros(n), h[b], lag=jnp.asarray(T[b]),
                                      qd_meas=jnp.asarray(v[b]))
    coupled, own = T[b] @ v[b], np.diag(T[b]) * v[b]
    up, dn = np.maximum(coupled, own), np.minimum(coupled, own)
    ref_hi = qpjax.position_speed(jnp.asarray(50.0 - q[b] - np.maximum(up, 0)), 1e6, h[b])
    ref_lo = -qpjax.position_speed(jnp.asarray(q[b] + 50.0 - np.maximum(-dn, 0)), 1e6, h[b])
    np.testing.assert_allclose(np.asarray(hi), np.minimum(np.asarray(ref_hi), 1e6), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(lo), np.maximum(np.asarray(ref_lo), -1e6), rtol=1e-12)
  with pytest.raises(qpjax.QpjaxError, match="lag matrix"):
    qpjax.velocity_bounds(lim, jnp.zeros(n), jnp.zeros(n), 0.01, lag=-np.eye(n), qd_meas=jnp.zeros(n))
