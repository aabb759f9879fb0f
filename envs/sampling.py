"""Randomised PA10 IBVS episodes for Monte Carlo sweeps (SPEC section 9), deterministic in a PRNG key.

`sample_episodes(scene, cfg, key, index)` draws one episode per global episode index (B,) under jit + vmap.
Episode i depends only on (key, i) (`jax.random.fold_in(key, i)`), never on the batch it is drawn in,
so chunked, resumed or sharded sweeps see exactly the same episodes.

Per episode (the ranges are the leaves of `SamplingConfig`):

* start configuration q0 = clip(q_home + start_std * N(0, I)) and target configuration
  q_target = clip(q_home + target_std * N(0, I)) (clipped `q_margin` inside the position limits).
  Feasibility (both tracked points at depth > z_min and at least margin_px inside the image) is
  checked for `n_candidates` draws at once (vmap, no Python loop); the first feasible draw is taken.
  The last candidate is q_home itself (checked feasible by `check_config`), so a feasible episode
  always exists; `Factors.start_fallback` / `target_fallback` mark episodes that needed it.
  The target features are s* = s(q_target) (true focal length).
* focal_scale = f_est / f ~ U(1 - focal_err, 1 + focal_err);
* depth_scale = Z_est / Z, log-uniform in [1 / (1 + depth_err), 1 + depth_err];
* noise_std ~ U(0, noise_max) [px]; latency ~ Bernoulli(latency_prob) (one step late);
* accel_ratio = true a_max / estimated a_max, log-uniform in [accel_ratio_min, accel_ratio_max]
  (one ratio per episode, all joints; a_min scaled alike). The controller gets the robot's data-sheet
  estimates (`robot.limits`); the plant gets the scaled TRUE limits. Ratio 1 = exact estimates;
* payload ~ U(0, payload_max) [kg] (used by the dynamic plant);
* control period h ~ U(h_min, h_max) [s]; IBVS gain lam, or ~ U(lam, lam_max) when lam_max > lam (fast tasks
  whose accelerations bind);
* blocking position limit ~ Bernoulli(block_prob): of joints 1-4 the one that moves most from q0 to q_target
  gets its position limit (true and estimated alike) on the target side at the fraction U(block_min,
  block_max) of the way, so the controller has to brake at a limit and the target is out of reach for
  that joint (the best executable motion is what is measured). block_prob = 0 (the default) keeps the data
  sheet's limits.
* target near the boundary singularity ~ Bernoulli(stretch_prob): the target candidates are drawn around the
  stretched pose q_stretch (default `STRETCH_Q`: elbow E1 at 0.1 rad, the camera 0.84 m above the cube) instead
  of q_home, so the arm has to reach out to its workspace boundary;
* start near a limit ~ Bernoulli(near_limit_prob): one of joints 1-4, at random, gets a position limit (true and
  estimated alike) U(near_min, near_max) [rad] from its start, on a random side (toward the target it is a
  blocking limit right away; away from it the joint must not be pushed past it by the others' motion).

`SamplingConfig` is a pytree (all numeric fields traced; `n_candidates` static), so a sweep can vmap or
differentiate over it; `make_config(**overrides)` validates concrete values and raises `QpjaxError`
naming the field.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import ibvs
from envs.runner import Episode
from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SamplingConfig:
  """Ranges of the randomised factors (see the module docstring). Build with `make_config`.

  Attributes:
    q_home: (n,) home pose looking at the cube [rad].
    start_std, target_std: () std of the start / target perturbation around q_home [rad].
    q_margin: () distance kept from the position limits when clipping [rad].
    margin_px: () the tracked points must be this far inside the image [px]; z_min: () min depth [m].
    focal_err: () max relative focal-length error; depth_err: () depth_scale in [1/(1+e), 1+e].
    noise_max: () max feature-noise std [px]; latency_prob: () probability of one-step latency.
    accel_ratio_min, accel_ratio_max: () range of true / estimated acceleration limits (log-uniform).
    payload_max: () [kg]; h_min, h_max: () control period range [s]; lam: () IBVS gain [1/s].
    block_prob: () probability of a blocking position limit; block_min, block_max: () its position as a
      fraction of the blocked joint's way from q0 to q_target.
    near_limit_prob: () probability of a start near a limit; near_min, near_max: () its distance [rad].
    q_stretch: (n,) a stretched pose that sees the cube; stretch_prob: () probability of a target around it.
    lam_max: () IBVS gains ~ U(lam, lam_max) when lam_max > lam (else lam for every episode).
    n_candidates: draws per configuration for the feasibility filter (static).
  """

  q_home: jax.Array
  start_std: jax.Array
  target_std: jax.Array
  q_margin: jax.Array
  margin_px: jax.Array
  z_min: jax.Array
  focal_err: jax.Array
  depth_err: jax.Array
  noise_max: jax.Array
  latency_prob: jax.Array
  accel_ratio_min: jax.Array
  accel_ratio_max: jax.Array
  payload_max: jax.Array
  h_min: jax.Array
  h_max: jax.Array
  lam: jax.Array
  block_prob: jax.Array
  block_min: jax.Array
  block_max: jax.Array
  q_stretch: jax.Array
  stretch_prob: jax.Array
  near_limit_prob: jax.Array
  near_min: jax.Array
  near_max: jax.Array
  lam_max: jax.Array
  n_candidates: int = dataclasses.field(default=16, metadata=dict(static=True))


DEFAULTS = dict(start_std=0.1, target_std=0.1, q_margin=0.05, margin_px=40.0, z_min=0.15,
                focal_err=0.1, depth_err=0.5, noise_max=1.0, latency_prob=0.5,
                accel_ratio_min=0.5, accel_ratio_max=2.0, payload_max=5.0, h_min=0.01, h_max=0.02, lam=4.0,
                block_prob=0.0, block_min=0.3, block_max=0.7, stretch_prob=0.0, near_limit_prob=0.0, near_min=0.005,
                near_max=0.1, lam_max=0.0, n_candidates=16)
# The PA10 reaching out over the default cube: elbow E1 = 0.1 rad (0 is the boundary singularity), S2 such that
# the wrist is above the cube (0.45 sin S2 + 0.5 sin(S2 + E1) = 0.65 m), W1 = pi - S2 - E1 (camera looking
# straight down, 0.84 m above the cube).
STRETCH_Q = (0.0, 0.70210, 0.0, 0.1, 0.0, 2.33949, 0.0)
# The default sweep's mixture (`experiments.sweep`): a quarter of the episodes each with a blocking limit, a
# start near a limit and a target near the boundary singularity, IBVS gains up to 3x (accelerations bind).
MIXTURE = dict(block_prob=0.25, near_limit_prob=0.25, stretch_prob=0.25, lam_max=12.0)
BLOCK_JOINTS = 4  # a blocking limit goes on one of the first 4 (big) joints

FIELDS = tuple(f.name for f in dataclasses.fields(SamplingConfig))


def make_config(q_home=ibvs.HOME_Q, q_stretch=STRETCH_Q, **overrides) -> SamplingConfig:
  """A validated `SamplingConfig` (host side): `DEFAULTS` updated by `overrides`.

  Raises:
    QpjaxError: unknown field, negative spread, empty or inverted ranges, non-positive h / lam / ratios,
      probabilities outside [0, 1], fewer than 2 candidates.
  """
  unknown = set(overrides) - set(DEFAULTS)
  if unknown:
    raise QpjaxError(f"SamplingConfig: unknown field(s) {sorted(unknown)}; known: {sorted(DEFAULTS)}")
  v = {**DEFAULTS, **overrides}
  for name, val in v.items():
    if not np.isfinite(float(val)):
      raise QpjaxError(f"SamplingConfig: {name} must be finite, got {val!r}")
  for name in ("start_std", "target_std", "q_margin", "margin_px", "focal_err", "depth_err", "noise_max",
               "payload_max"):
    if v[name] < 0:
      raise QpjaxError(f"SamplingConfig: {name} must be >= 0, got {v[name]!r}")
  if not v["focal_err"] < 1:
    raise QpjaxError(f"SamplingConfig: focal_err must be < 1, got {v['focal_err']!r}")
  for name in ("latency_prob", "block_prob", "near_limit_prob", "stretch_prob"):
    if not 0 <= v[name] <= 1:
      raise QpjaxError(f"SamplingConfig: {name} must be in [0, 1], got {v[name]!r}")
  if not 0 < v["block_min"] <= v["block_max"] < 1:
    raise QpjaxError(f"SamplingConfig: need 0 < block_min <= block_max < 1, got {v['block_min']!r}, "
                     f"{v['block_max']!r}")
  if not 0 < v["near_min"] <= v["near_max"]:
    raise QpjaxError(f"SamplingConfig: need 0 < near_min <= near_max, got {v['near_min']!r}, {v['near_max']!r}")
  if v["lam_max"] < 0:
    raise QpjaxError(f"SamplingConfig: lam_max must be >= 0 (0: a fixed lam), got {v['lam_max']!r}")
  for lo, hi in (("accel_ratio_min", "accel_ratio_max"), ("h_min", "h_max")):
    if not 0 < v[lo] <= v[hi]:
      raise QpjaxError(f"SamplingConfig: need 0 < {lo} <= {hi}, got {v[lo]!r}, {v[hi]!r}")
  if not v["lam"] > 0 or not v["z_min"] > 0:
    raise QpjaxError(f"SamplingConfig: lam and z_min must be > 0, got {v['lam']!r}, {v['z_min']!r}")
  if int(v["n_candidates"]) < 2:
    raise QpjaxError(f"SamplingConfig: n_candidates must be >= 2, got {v['n_candidates']!r}")
  q_home = np.asarray(q_home, float)
  q_stretch = np.asarray(q_stretch, float)
  if q_stretch.shape != q_home.shape:
    raise QpjaxError(f"SamplingConfig: q_stretch {q_stretch.shape} must have the shape of q_home {q_home.shape}")
  f = lambda x: jnp.asarray(float(x))
  kw = {k: f(val) for k, val in v.items() if k != "n_candidates"}
  return SamplingConfig(q_home=jnp.asarray(q_home), q_stretch=jnp.asarray(q_stretch),
                        n_candidates=int(v["n_candidates"]), **kw)


def config_to_dict(cfg: SamplingConfig) -> dict:
  """JSON-able dict of a config (for run stamps)."""
  out = {}
  for name in FIELDS:
    val = getattr(cfg, name)
    out[name] = np.asarray(val).tolist() if not isinstance(val, int) else val
  return out


class Factors(NamedTuple):
  """The randomised factors of each episode (leading (B,) axis in a batch), for reporting.

  focal_scale, depth_scale, noise_std [px], latency (0/1), accel_ratio, payload [kg], h [s]: as in `Episode`;
  start_err: () initial feature error max_i |s_i(q0) - s*_i| [px];
  block: () int32, the joint (0-based) with a blocking position limit, -1 if none;
  near_limit: () int32, the joint (0-based) that starts near a limit, -1 if none; lam: () the IBVS gain [1/s];
  stretch: () bool, the target was drawn around the stretched pose;
  q_target: (n,) the target configuration (s* = s(q_target));
  start_fallback, target_fallback: () bool, no random draw was feasible and q_home was used.
  """

  focal_scale: jax.Array
  depth_scale: jax.Array
  noise_std: jax.Array
  latency: jax.Array
  accel_ratio: jax.Array
  payload: jax.Array
  h: jax.Array
  start_err: jax.Array
  block: jax.Array
  near_limit: jax.Array
  lam: jax.Array
  stretch: jax.Array
  q_target: jax.Array
  start_fallback: jax.Array
  target_fallback: jax.Array


def _feasible(scene: ibvs.IbvsScene, cfg: SamplingConfig, q):
  """(features (m,), feasible ()) of a configuration: points in front (Z > z_min), margin inside the image."""
  obs = ibvs.observe(scene, q)
  uv = obs.s.reshape(-1, 2)
  mg = cfg.margin_px
  inside = (jnp.abs(uv[:, 0]) <= scene.width / 2 - mg) & (jnp.abs(uv[:, 1]) <= scene.height / 2 - mg)
  ok = jnp.all(inside & (obs.Z > cfg.z_min)) & jnp.all(jnp.isfinite(obs.s)) & jnp.all(jnp.isfinite(obs.Z))
  return obs.s, ok


def _log_uniform(key, lo, hi):
  return jnp.exp(jax.random.uniform(key, (), minval=jnp.log(lo), maxval=jnp.log(hi)))


def sample_one(scene: ibvs.IbvsScene, cfg: SamplingConfig, key: jax.Array, index) -> tuple[Episode, Factors]:
  """Episode number `index` of the stream defined by `key` (jittable; vmap over `index`)."""
  lim: JointLimits = scene.robot.limits
  n, K = scene.robot.n, cfg.n_candidates
  k = jax.random.fold_in(key, index)
  ks = jax.random.split(k, 13)
  lo, hi = lim.q_min + cfg.q_margin, lim.q_max - cfg.q_margin
  home = jnp.clip(cfg.q_home, lo, hi)

  stretch = jax.random.bernoulli(jax.random.fold_in(k, 2), cfg.stretch_prob)
  centre = jnp.where(stretch, jnp.clip(cfg.q_stretch, lo, hi), home)

  def candidates(kk, std, c):
    d = std * jax.random.normal(kk, (K, n))
    c = jnp.broadcast_to(c, (K, n)).at[K - 1].set(home)  # the last candidate is q_home (feasible, check_config)
    d = d.at[K - 1].set(0.0)
    return jnp.clip(c + d, lo, hi)

  cands = jnp.concatenate([candidates(ks[0], cfg.start_std, home), candidates(ks[1], cfg.target_std, centre)])
  feats, ok = jax.vmap(lambda q: _feasible(scene, cfg, q))(cands)  # (2K, m), (2K,)
  i0 = jnp.argmax(ok[:K])  # first feasible start (index K-1 = home if none)
  i1 = jnp.argmax(ok[K:])
  q0, s0 = cands[i0], feats[i0]
  s_star = feats[K + i1]
  q_target = cands[K + i1]

  focal_scale = jax.random.uniform(ks[2], (), minval=1.0 - cfg.focal_err, maxval=1.0 + cfg.focal_err)
  depth_scale = _log_uniform(ks[3], 1.0 / (1.0 + cfg.depth_err), 1.0 + cfg.depth_err)
  noise_std = cfg.noise_max * jax.random.uniform(ks[4], ())
  latency = jax.random.bernoulli(ks[5], cfg.latency_prob).astype(q0.dtype)
  ratio = _log_uniform(ks[6], cfg.accel_ratio_min, cfg.accel_ratio_max)
  payload = cfg.payload_max * jax.random.uniform(ks[7], ())
  h = jax.random.uniform(ks[8], (), minval=cfg.h_min, maxval=cfg.h_max)

  dt = q0.dtype
  # blocking limit: the big joint that moves most, on its way to the target
  way = q_target - q0
  jb = jnp.argmax(jnp.abs(way[:BLOCK_JOINTS]))
  frac = jax.random.uniform(ks[10], (), minval=cfg.block_min, maxval=cfg.block_max)
  blocked = jax.random.bernoulli(ks[11], cfg.block_prob) & (jnp.abs(way[jb]) > 1e-6)
  at = jnp.arange(n) == jb
  mid = q0 + frac * way
  q_min = jnp.where(blocked & at & (way < 0), mid, lim.q_min.astype(dt))
  q_max = jnp.where(blocked & at & (way > 0), mid, lim.q_max.astype(dt))
  # a start near a limit (its own keys: the draws above do not change)
  kn = jax.random.split(jax.random.fold_in(k, 1), 5)
  jn = jax.random.randint(kn[0], (), 0, BLOCK_JOINTS)
  up = jax.random.bernoulli(kn[1], 0.5)
  gap = jax.random.uniform(kn[2], (), minval=cfg.near_min, maxval=cfg.near_max).astype(dt)
  near = jax.random.bernoulli(kn[3], cfg.near_limit_prob)
  atn = near & (jnp.arange(n) == jn)
  q_max = jnp.where(atn & up, jnp.minimum(q_max, q0 + gap), q_max)
  q_min = jnp.where(atn & ~up, jnp.maximum(q_min, q0 - gap), q_min)
  lam_lo = cfg.lam.astype(dt)
  lam = jnp.where(cfg.lam_max > cfg.lam,
                  jax.random.uniform(kn[4], (), minval=lam_lo, maxval=jnp.maximum(cfg.lam_max, cfg.lam).astype(dt)),
                  lam_lo)
  est = JointLimits(q_min=q_min, q_max=q_max, v_max=lim.v_max.astype(dt),
                    a_max=lim.a_max.astype(dt), a_min=lim.a_min.astype(dt))
  true = JointLimits(q_min=est.q_min, q_max=est.q_max, v_max=est.v_max, a_max=est.a_max * ratio,
                     a_min=est.a_min * ratio)
  ep = Episode(q0=q0, s_star=s_star, limits=est, true_limits=true, focal_scale=focal_scale,
               depth_scale=depth_scale, noise_std=noise_std, latency=latency, payload=payload, h=h,
               lam=lam, key=ks[9])
  d = (s0 - s_star).reshape(-1, 2)
  start_err = jnp.max(jnp.sqrt(jnp.sum(d * d, -1)))
  fac = Factors(focal_scale=focal_scale, depth_scale=depth_scale, noise_std=noise_std, latency=latency,
                accel_ratio=ratio, payload=payload, h=h, start_err=start_err,
                block=jnp.where(blocked, jb, -1).astype(jnp.int32),
                near_limit=jnp.where(near, jn, -1).astype(jnp.int32), lam=lam, stretch=stretch, q_target=q_target,
                start_fallback=~jnp.any(ok[:K - 1]), target_fallback=~jnp.any(ok[K:2 * K - 1]))
  return ep, fac


def sample_episodes(scene: ibvs.IbvsScene, cfg: SamplingConfig, key: jax.Array, index) -> tuple[Episode, Factors]:
  """Batched episodes for the global indices `index` (B,) (jittable; episode i depends on (key, i) only)."""
  return jax.vmap(lambda i: sample_one(scene, cfg, key, i))(jnp.asarray(index))


def make_sampler(scene: ibvs.IbvsScene, cfg: SamplingConfig):
  """A jitted `(key, index (B,)) -> (Episode batch, Factors)` (compile once per batch size)."""
  return jax.jit(lambda key, index: sample_episodes(scene, cfg, key, index))


def check_config(scene: ibvs.IbvsScene, cfg: SamplingConfig) -> None:
  """Check on the host that q_home (clipped to the margin) is feasible, so every episode is.

  Raises:
    QpjaxError: q_home of the wrong shape, or its view of the cube violates the depth / margin conditions.
  """
  n = scene.robot.n
  if np.shape(cfg.q_home) != (n,):
    raise QpjaxError(f"SamplingConfig: q_home must have shape ({n},), got {np.shape(cfg.q_home)}")
  lim = scene.robot.limits
  home = jnp.clip(cfg.q_home, lim.q_min + cfg.q_margin, lim.q_max - cfg.q_margin)
  s, ok = jax.jit(lambda q: _feasible(scene, cfg, q))(home)
  if float(cfg.stretch_prob) > 0:
    st = jnp.clip(cfg.q_stretch, lim.q_min + cfg.q_margin, lim.q_max - cfg.q_margin)
    s2, ok2 = jax.jit(lambda q: _feasible(scene, cfg, q))(st)
    if not bool(ok2):
      raise QpjaxError(f"SamplingConfig: q_stretch does not see the tracked points margin_px = "
                       f"{float(cfg.margin_px)} inside the image (features {np.asarray(s2)})")
  if not bool(ok):
    raise QpjaxError(f"SamplingConfig: q_home does not see the tracked points margin_px = "
                     f"{float(cfg.margin_px)} inside the image in front of the camera (features {np.asarray(s)})")
