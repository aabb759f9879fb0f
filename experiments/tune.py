"""Gradient-based tuning of the QP controller's acceleration estimates a_max (SPEC section 9).

The 7 per-joint estimates a_max (symmetric, a_min = -a_max) are parameterised by their logarithms and tuned
with optax (adam) on an objective computed by differentiating through a batch of IBVS episodes on the
torque-limited MJX dynamic plant (bounds, solver and plant). With ``--params a_max+decel`` the position
bound gets its own braking deceleration (``qp_control(..., decel=...)``, see `qpjax.velocity_bounds`) and
the parameter vector is 14 log-values: the 7 acceleration-box estimates a_max, then the 7 braking
decelerations (one a_max per joint plays both roles otherwise; docs/tune_results.md).

    J(log a) = mean over episodes of
        task   : h sum_t (e_t / e_0)^2            time-integral of the normalised squared feature error [s]
      + w_cross: h sum_t sum_j (x_tj / x_ref)^2   smooth (relu^2) penalty on crossings x of the true limits
      + w_track: h sum_t mean_j ((v_tj - r_tj) / v_max_j)^2
                                                  commands the robot could not follow: achieved mean
                                                  velocity v = (q_{t+1} - q_t) / h vs the ramp the bounds
                                                  assume, r = (qd_{t-1} + qd_t) / 2

Gradients by forward mode (`jax.jacfwd` over the 7 or 14 log-parameters, default) or reverse mode
(`jax.value_and_grad`). Measured on 2 shared CPU cores, B = 4, T = 50, 5 substeps: forward (fast-compile
options) compiles in ~160 s and runs in 2.6 s; reverse compiles in ~700 s with full optimisation (run 1.0 s)
and ~320 s with the fast-compile options (run 1.5 s), so forward mode is the default. Then a held-out check on fresh episodes: tuned vs the conservative guess
(data sheet x 0.5), the data sheet itself, and random search with the same number of episode evaluations.

Episodes (a small deterministic generator, `make_episodes`): start near the home pose, target = the
features at a random nearby configuration, random payload; in a fraction of the episodes one of the big
joints gets a (true and estimated) position limit half-way along its straight path to the target
configuration, so the controller must brake at a limit (the situation where over-estimated accelerations
cause crossings).

    python -m experiments.tune --help
    python -m experiments.tune                      # CPU-sized defaults (~10-20 min on 2 cores)
    python -m experiments.tune --steps 3 --batch 2 --T 40 --test-batches 1   # smoke run
    python -m experiments.tune --params a_max+decel   # 14 parameters: acceleration box and braking decel
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

PA10_A_MAX_SHEET = (5.0, 5.0, 10.0, 10.0, 30.0, 30.0, 30.0)
CONSERVATIVE_SCALE = 0.5
# "a_max": 7 log a_max (the position bound brakes with a_max, SPEC section 2);
# "a_max+decel": 7 log a_max (acceleration box) then 7 log decel (braking deceleration of the position bound)
PARAMS = ("a_max", "a_max+decel")
# the derivatives of mjx.step take very long to compile on few cores; the optimisation level barely
# matters for the run time at these sizes (tests/test_plants.py uses the same options)
FAST_COMPILE = dict(compiler_options={"xla_backend_optimization_level": 0,
                                      "xla_llvm_disable_expensive_passes": True})


@dataclasses.dataclass(frozen=True)
class TuneConfig:
  """Static configuration of the objective (sizes, weights, plant)."""

  batch: int = 8            # training episodes per objective evaluation
  T: int = 150              # control steps per episode
  h: float = 0.01           # control period [s]
  n_substeps: int = 5       # physics steps per period (h / n_substeps <= 0.002 s)
  lam: float = 6.0          # IBVS gain [1/s]
  tol_px: float = 1.0       # success / convergence tolerance [px]
  w_cross: float = 10.0     # weight of the crossing penalty
  cross_ref: float = 0.01   # crossing scale [rad]
  w_track: float = 10.0     # weight of the tracking penalty
  block_frac: float = 0.5   # fraction of episodes with a blocking position limit
  max_payload: float = 10.0  # payload drawn uniformly in [0, max_payload] [kg]
  fast_compile: bool = True
  params: str = "a_max"     # parameterisation, one of PARAMS


class Parts(NamedTuple):
  """Objective terms (per episode; mean over the batch in the objective)."""

  total: jax.Array
  task: jax.Array
  cross: jax.Array
  track: jax.Array


# ----------------------------------------------------------------------------------------------- episodes
def make_episodes(scene, n: int, seed: int, cfg: TuneConfig):
  """n deterministic random IBVS episodes (batched `envs.runner.Episode`), see the module doc."""
  from envs import ibvs, runner
  from qpjax.limits import JointLimits

  rng = np.random.default_rng(seed)
  robot = scene.robot
  lim = robot.limits
  home = np.asarray(ibvs.HOME_Q)
  eps = []
  while len(eps) < n:
    q0 = home + rng.uniform(-0.15, 0.15, 7)
    q_t = q0 + rng.uniform(-0.35, 0.35, 7) * np.array([1.0, 0.6, 1.0, 0.8, 1.0, 0.8, 1.0])
    q_min, q_max = np.array(lim.q_min), np.array(lim.q_max)
    if rng.uniform() < cfg.block_frac:
      j = int(rng.integers(0, 4))
      mid = q0[j] + 0.5 * (q_t[j] - q0[j])
      if q_t[j] > q0[j]:
        q_max[j] = mid
      else:
        q_min[j] = mid
    limits = JointLimits(q_min=q_min, q_max=q_max, v_max=np.asarray(lim.v_max), a_max=np.asarray(lim.a_max))
    try:
      ep = runner.make_episode(scene, q0, q_target=q_t, limits=limits, true_limits=limits, h=cfg.h,
                               lam=cfg.lam, payload=float(rng.uniform(0.0, cfg.max_payload)),
                               seed=int(rng.integers(0, 2 ** 31)))
    except Exception:  # noqa: BLE001 -- target behind the camera: draw again
      continue
    s0 = np.asarray(ibvs._observe_jit(scene, jnp.asarray(q0)).s)  # jitted: the eager MJX call takes seconds
    s_star = np.asarray(ep.s_star)
    if np.any(s_star < 0) or np.any(s_star[0::2] > scene.width) or np.any(s_star[1::2] > scene.height) \
        or np.max(np.abs(s0 - s_star)) < 10.0:
      continue  # target out of the image or too easy
    eps.append(ep)
  return runner.stack_episodes(eps)


def episode_chunks(ep, size: int):
  """Split a batched Episode into chunks of `size` (so one compiled batch shape serves all)."""
  from envs import runner
  B = ep.q0.shape[0]
  assert B % size == 0, (B, size)
  return [jax.tree_util.tree_map(lambda x: x[i:i + size], ep) for i in range(0, B, size)]


# ---------------------------------------------------------------------------------------------- objective
def sheet_log_a():
  return jnp.log(jnp.asarray(PA10_A_MAX_SHEET))


def _check_params(params: str):
  if params not in PARAMS:
    raise ValueError(f"params must be one of {PARAMS}, got {params!r}")


def n_params(params: str) -> int:
  _check_params(params)
  return len(PA10_A_MAX_SHEET) * (1 if params == "a_max" else 2)


def per_param(log_a7, params: str):
  """A per-joint log-vector (7,) as a parameter vector: itself, or (a_max half, decel half) both = it."""
  _check_params(params)
  log_a7 = jnp.asarray(log_a7)
  return log_a7 if params == "a_max" else jnp.concatenate([log_a7, log_a7])


def split_params(theta, params: str):
  """Parameter vector (log-values) -> (a_max (7,), decel (7,) or None)."""
  _check_params(params)
  x = jnp.exp(theta)
  if params == "a_max":
    return x, None
  n = len(PA10_A_MAX_SHEET)
  return x[:n], x[n:]


def _named(theta, params: str) -> dict:
  """a_max / decel lists of a parameter vector (decel None in the "a_max" parameterisation)."""
  a_max, decel = split_params(theta, params)
  return dict(a_max=np.asarray(a_max).tolist(), decel=None if decel is None else np.asarray(decel).tolist())


def set_a_max(ep, a_max):
  """Episode batch with the controller's a_max (7,) (a_min = -a_max) for every episode."""
  B = ep.q0.shape[0]
  a = jnp.broadcast_to(a_max, (B, a_max.shape[-1]))
  return dataclasses.replace(ep, limits=ep.limits.replace(a_max=a, a_min=-a))


def make_objective(scene, cfg: TuneConfig):
  """`objective(theta, episodes) -> (J (), (Parts per episode, Metrics per episode))` (pure).

  theta: (7,) log a_max (``cfg.params == "a_max"``), or (14,) log a_max then log decel
  (``"a_max+decel"``; the braking deceleration is bound into the controller, so it may be traced)."""
  from envs import plants, runner
  from qpjax.controller import qp_control

  _check_params(cfg.params)
  plant = plants.dynamic_plant(scene.robot, n_substeps=cfg.n_substeps)

  def runner_for(controller):
    return functools.partial(runner.run_episode, scene, controller, T=cfg.T, plant=plant, tol_px=cfg.tol_px,
                             stride=1)

  run_default = runner_for(qp_control)

  def per_episode(ep, metrics, tr):
    h = ep.h
    e0 = jnp.maximum(tr.err[0], 1e-6)
    task = h * jnp.sum((tr.err / e0) ** 2)
    lim = ep.true_limits
    x = jnp.maximum(tr.q - lim.q_max, 0.0) + jnp.maximum(lim.q_min - tr.q, 0.0)
    cross = h * jnp.sum((x / cfg.cross_ref) ** 2)
    v = (tr.q[1:] - tr.q[:-1]) / h
    qd_prev = jnp.concatenate([jnp.zeros_like(tr.qd[:1]), tr.qd[:-1]], axis=0)
    ramp = 0.5 * (qd_prev + tr.qd)[:-1]
    track = h * jnp.sum(jnp.mean(((v - ramp) / lim.v_max) ** 2, axis=-1))
    total = task + cfg.w_cross * cross + cfg.w_track * track
    return Parts(total=total, task=task, cross=cross, track=track)

  def objective(theta, episodes):
    a_max, decel = split_params(theta, cfg.params)
    ep = set_a_max(episodes, a_max)
    # the same decel for every episode: closed over (a traced value under jit / jacfwd), not vmapped
    run = run_default if decel is None else runner_for(functools.partial(qp_control, decel=decel))
    metrics, tr = jax.vmap(run)(ep)
    parts = jax.vmap(per_episode)(ep, metrics, tr)
    return jnp.mean(parts.total), (parts, metrics)

  return objective


def make_functions(scene, cfg: TuneConfig, mode: str = "forward"):
  """Jitted (value_fn, grad_fn): value_fn(theta, ep) -> (J, (Parts, Metrics));
  grad_fn(theta, ep) -> (J, (Parts, Metrics), dJ/dtheta); theta as in `make_objective`."""
  obj = make_objective(scene, cfg)
  opts = FAST_COMPILE if cfg.fast_compile else {}
  value_fn = jax.jit(obj, **opts)
  if mode == "reverse":
    vg = jax.value_and_grad(obj, has_aux=True)

    def grad_fn(log_a, ep):
      (J, aux), g = vg(log_a, ep)
      return J, aux, g
  elif mode == "forward":
    jf = jax.jacfwd(lambda la, ep: (lambda J, aux: (J, (J, aux)))(*obj(la, ep)), has_aux=True)

    def grad_fn(log_a, ep):
      g, (J, aux) = jf(log_a, ep)
      return J, aux, g
  else:
    raise ValueError(f"mode must be 'reverse' or 'forward', got {mode!r}")
  return value_fn, jax.jit(grad_fn, **opts)


# ------------------------------------------------------------------------------------------ optimisation
def tune(grad_fn, episodes, log_a0, *, steps: int, lr: float, lo, hi, progress=True, params: str = "a_max"):
  """Adam on the log-parameters (projected onto [lo, hi]); returns (best log-parameters, history list)."""
  import optax
  from tqdm import tqdm

  opt = optax.adam(lr)
  la = jnp.asarray(log_a0)
  state = opt.init(la)
  hist = []
  best = (np.inf, la)
  for k in tqdm(range(steps), desc="adam", disable=not progress):
    t0 = time.time()
    J, (parts, _), g = grad_fn(la, episodes)
    J = float(J)
    hist.append(dict(step=k, J=J, task=float(jnp.mean(parts.task)), cross=float(jnp.mean(parts.cross)),
                     track=float(jnp.mean(parts.track)), **_named(la, params),
                     grad=np.asarray(g).tolist(), seconds=time.time() - t0))
    if J < best[0]:
      best = (J, la)
    upd, state = opt.update(g, state, la)
    la = jnp.clip(optax.apply_updates(la, upd), lo, hi)
  return best[1], hist


def random_search(value_fn, episodes, n: int, seed: int, lo, hi, progress=True, params: str = "a_max"):
  """n log-uniform candidates in [lo, hi] evaluated on the training episodes; the best and the history."""
  from tqdm import tqdm

  rng = np.random.default_rng(seed)
  hist, best = [], (np.inf, None)
  for k in tqdm(range(n), desc="random", disable=not progress):
    la = jnp.asarray(rng.uniform(np.asarray(lo), np.asarray(hi)))
    J = float(value_fn(la, episodes)[0])
    hist.append(dict(step=k, J=J, **_named(la, params)))
    if J < best[0]:
      best = (J, la)
  return best[1], hist


def evaluate(value_fn, chunks, log_a, T: int, h: float, params: str = "a_max"):
  """Held-out metrics of one parameter vector over episode chunks (dict of plain numbers)."""
  parts, mets = [], []
  for ep in chunks:
    _, (p, m) = value_fn(log_a, ep)
    parts.append(jax.tree_util.tree_map(np.asarray, p))
    mets.append(jax.tree_util.tree_map(np.asarray, m))
  cat = lambda xs, f: np.concatenate([getattr(x, f) for x in xs])
  success = cat(mets, "success")
  conv = cat(mets, "converged")
  ct = cat(mets, "conv_time")
  worst = cat(mets, "worst_crossing").max(axis=-1)
  hits = cat(mets, "limit_hits").sum(axis=-1)
  out = dict(
      **_named(log_a, params), n=int(success.size),
      success_rate=float(success.mean()), converged_rate=float(conv.mean()),
      # convergence time with the budget (T + 1) h for episodes that never converge
      conv_time_mean=float(ct.mean()), conv_time_median=float(np.median(ct)),
      episodes_with_crossing=int((worst > 0).sum()), crossing_steps=int(hits.sum()),
      worst_crossing_rad=float(worst.max()), crossing_sum_rad=float(cat(mets, "crossing_sum").sum()),
      J=float(cat(parts, "total").mean()), task=float(cat(parts, "task").mean()),
      cross=float(cat(parts, "cross").mean()), track=float(cat(parts, "track").mean()),
      conv_time_per_episode=ct.tolist(), worst_crossing_per_episode=worst.tolist())
  return out


def _table(results: dict, ref: str = "conservative") -> str:
  rows = ["| estimate | a_max [rad/s^2] | braking decel [rad/s^2] | mean conv. time [s] | median [s] | "
          "vs conservative | success | episodes w/ crossing | worst crossing [mrad] | J (task/cross/track) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
  base = results[ref]["conv_time_mean"]
  fmt = lambda v: ", ".join(f"{x:.3g}" for x in v)
  for name, r in results.items():
    a = fmt(r["a_max"])
    dcl = "= a_max" if r.get("decel") is None else fmt(r["decel"])
    rows.append(f"| {name} | {a} | {dcl} | {r['conv_time_mean']:.3f} | {r['conv_time_median']:.3f} | "
                f"{100 * (r['conv_time_mean'] / base - 1):+.1f} % | {100 * r['success_rate']:.0f} % | "
                f"{r['episodes_with_crossing']}/{r['n']} | {1e3 * r['worst_crossing_rad']:.2f} | "
                f"{r['J']:.4f} ({r['task']:.4f}/{r['cross']:.4f}/{r['track']:.4f}) |")
  return "\n".join(rows)


def _plot(path, hist, rs_hist, title):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
  ks = [h["step"] for h in hist]
  ax[0].plot(ks, [h["J"] for h in hist], "o-", label="adam: J (training batch)")
  ax[0].plot(ks, [h["task"] for h in hist], "--", label="adam: task term")
  best = np.minimum.accumulate([h["J"] for h in rs_hist]) if rs_hist else []
  if len(best):
    ax[0].plot(range(len(best)), best, "s-", label="random search: best J so far")
  ax[0].set_xlabel("objective evaluations (x batch episodes)")
  ax[0].set_ylabel("objective")
  ax[0].legend(fontsize=8)
  ax[0].grid(alpha=0.3)
  A = np.array([h["a_max"] for h in hist]) / np.asarray(PA10_A_MAX_SHEET)
  has_decel = bool(hist) and hist[0].get("decel") is not None
  D = np.array([h["decel"] for h in hist]) / np.asarray(PA10_A_MAX_SHEET) if has_decel else None
  for j in range(A.shape[1]):
    line, = ax[1].plot(ks, A[:, j], label=f"joint {j + 1}" + (" a_max" if has_decel and j == 0 else ""))
    if has_decel:
      ax[1].plot(ks, D[:, j], "--", color=line.get_color(), label="decel (dashed)" if j == 0 else None)
  ax[1].set_yscale("log")
  ax[1].set_xlabel("adam step")
  ax[1].set_ylabel("a_max, decel / data sheet" if has_decel else "a_max / data sheet")
  ax[1].legend(fontsize=7, ncol=2)
  ax[1].grid(alpha=0.3)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  d = TuneConfig()
  p.add_argument("--batch", type=int, default=d.batch, help="training episodes per objective evaluation")
  p.add_argument("--T", type=int, default=d.T, help="control steps per episode")
  p.add_argument("--h", type=float, default=d.h, help="control period [s]")
  p.add_argument("--substeps", type=int, default=d.n_substeps, help="physics steps per control period")
  p.add_argument("--lam", type=float, default=d.lam, help="IBVS gain [1/s]")
  p.add_argument("--steps", type=int, default=15, help="adam steps (= random-search candidates)")
  p.add_argument("--lr", type=float, default=0.15, help="adam learning rate on log a_max")
  p.add_argument("--mode", choices=("reverse", "forward"), default="forward",
                 help="gradient mode (forward: jacfwd over the log-parameters; compiles ~4x faster here)")
  p.add_argument("--params", choices=PARAMS, default=d.params,
                 help="a_max: 7 log a_max (the position bound brakes with a_max); a_max+decel: 14, the "
                      "acceleration box a_max (a_min = -a_max) then the braking decel of the position bound")
  p.add_argument("--w-cross", type=float, default=d.w_cross)
  p.add_argument("--w-track", type=float, default=d.w_track)
  p.add_argument("--test-batches", type=int, default=2, help="held-out episodes = test_batches x batch")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--no-fast-compile", action="store_true", help="full XLA optimisation (slow compile)")
  p.add_argument("--start", default=None, metavar="A[:D]",
                 help="adam start as multiples of the data sheet: A for a_max, D for decel (default: the "
                      f"conservative guess {CONSERVATIVE_SCALE})")
  p.add_argument("--probe", nargs="*", default=[], metavar="A[:D]",
                 help="extra held-out rows: a_max = A x sheet (and decel = D x sheet), e.g. 1:0.25")
  p.add_argument("--out", default="results/tune", help="JSON / table output folder")
  p.add_argument("--fig", default="docs/figures/tune_curve.png", help="optimisation-curve PNG")
  p.add_argument("--float32", action="store_true", help="single precision (x64 off; default float64)")
  p.add_argument("--quiet", action="store_true")
  a = p.parse_args(argv)

  jax.config.update("jax_enable_x64", not a.float32)
  from envs import ibvs

  cfg = TuneConfig(batch=a.batch, T=a.T, h=a.h, n_substeps=a.substeps, lam=a.lam, w_cross=a.w_cross,
                   w_track=a.w_track, fast_compile=not a.no_fast_compile, params=a.params)
  P = cfg.params
  scene = ibvs.make_ibvs_scene()
  t_start = time.time()
  train = make_episodes(scene, cfg.batch, a.seed, cfg)
  test = episode_chunks(make_episodes(scene, cfg.batch * a.test_batches, a.seed + 1000, cfg), cfg.batch)
  value_fn, grad_fn = make_functions(scene, cfg, a.mode)

  sheet = per_param(sheet_log_a(), P)  # (7,) or (14,): both halves start from the same per-joint values
  cons = sheet + np.log(CONSERVATIVE_SCALE)
  lo, hi = sheet + np.log(0.1), sheet + np.log(10.0)

  def multiples(spec: str):
    """'A' or 'A:D' (multiples of the data sheet) -> parameter vector."""
    try:
      vals = [float(x) for x in spec.split(":")]
    except ValueError:
      p.error(f"expected A or A:D (numbers), got {spec!r}")
    if not 1 <= len(vals) <= (1 if P == "a_max" else 2) or min(vals) <= 0:
      p.error(f"expected positive A{'' if P == 'a_max' else ' or A:D'} for --params {P}, got {spec!r}")
    A = vals[0]
    D = vals[1] if len(vals) > 1 else A
    s7 = sheet_log_a()
    return s7 + np.log(A) if P == "a_max" else jnp.concatenate([s7 + np.log(A), s7 + np.log(D)])

  start = cons if a.start is None else multiples(a.start)
  probes = [(f"probe {x} x sheet", multiples(x)) for x in a.probe]
  t0 = time.time()
  jax.block_until_ready(grad_fn(cons, train))
  t_compile_grad = time.time() - t0
  t0 = time.time()
  jax.block_until_ready(value_fn(cons, train))
  t_compile_value = time.time() - t0
  if not a.quiet:
    print(f"compile+first run: grad {t_compile_grad:.0f} s, value {t_compile_value:.0f} s", flush=True)

  t0 = time.time()
  la_tuned, hist = tune(grad_fn, train, start, steps=a.steps, lr=a.lr, lo=lo, hi=hi, progress=not a.quiet,
                        params=P)
  t_tune = time.time() - t0
  t0 = time.time()
  # the random search gets the same episode evaluations: steps x batch, candidates log-uniform
  # in [0.25, 4] x data sheet (in all 7 or 14 dimensions)
  la_rs, rs_hist = random_search(value_fn, train, a.steps, a.seed + 7, sheet + np.log(0.25),
                                 sheet + np.log(4.0), progress=not a.quiet, params=P)
  t_rs = time.time() - t0

  t0 = time.time()
  candidates = [("conservative", cons), ("data sheet", sheet), ("random search", la_rs), ("tuned (adam)", la_tuned)]
  if P == "a_max+decel":  # which half did it: each tuned half alone, the other at the conservative guess
    n = len(PA10_A_MAX_SHEET)
    candidates += [("tuned a_max, conservative decel", jnp.concatenate([la_tuned[:n], cons[n:]])),
                   ("conservative a_max, tuned decel", jnp.concatenate([cons[:n], la_tuned[n:]]))]
  if a.start is not None:
    candidates.append((f"adam start ({a.start} x sheet)", start))
  candidates += probes
  results = {name: evaluate(value_fn, test, la, cfg.T, cfg.h, params=P) for name, la in candidates}
  t_eval = time.time() - t0
  table = _table(results)
  timing = dict(compile_grad_s=t_compile_grad, compile_value_s=t_compile_value, tune_s=t_tune,
                random_search_s=t_rs, eval_s=t_eval, total_s=time.time() - t_start,
                grad_step_s=float(np.median([h["seconds"] for h in hist[1:]])) if len(hist) > 1 else None,
                cpu_count=os.cpu_count(), backend=jax.default_backend(),
                dtype="float32" if a.float32 else "float64")
  out = dict(config=dataclasses.asdict(cfg), args=vars(a), timing=timing, history=hist,
             random_search=rs_hist, heldout=results, episodes_train=cfg.batch,
             episodes_test=cfg.batch * a.test_batches, episode_evaluations_each=a.steps * cfg.batch)
  os.makedirs(a.out, exist_ok=True)
  with open(os.path.join(a.out, "tune.json"), "w") as f:
    json.dump(out, f, indent=1)
  with open(os.path.join(a.out, "table.md"), "w") as f:
    f.write(table + "\n")
  if a.fig:
    os.makedirs(os.path.dirname(a.fig) or ".", exist_ok=True)
    what = "a_max" if P == "a_max" else "a_max and braking decel"
    _plot(a.fig, hist, rs_hist, f"tuning {what} ({a.mode} mode): B={cfg.batch}, T={cfg.T}, h={cfg.h}")
  print(table)
  print(json.dumps(timing))
  return out


if __name__ == "__main__":
  main()
