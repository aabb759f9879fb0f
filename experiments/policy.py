"""A learned IBVS policy trained through `qpjax.qp_control` as a safety layer (issue #15, items 3-4).

The policy is a small MLP (a plain pytree of jax.numpy arrays, initialised with jax.random; no framework)
that maps the normalised feature error e = (s - s*) / err_scale, the joint positions (relative to the
controller's limits) and the previous command (relative to v_max) to the desired task velocity b (m = 4)
through a state-dependent gain matrix:

    b = -err_scale (lam I + gain_scale M(x)) e,      M(x) = MLP(e, q, qd_prev) reshaped to (m, m),

so b = 0 at the target (no steady-state offset) and, with the last layer initialised at zero, every arm
starts as classical IBVS with the (deliberately slow) base gain lam and learns to be faster. Three arms turn b
into the joint command on the same episodes:

    layer : qd = qpjax.qp_control(limits, q, qd_prev, [A; sI], [b; 0], h)   (+ lag=, qd_meas=, drift= on
                                                                   the dynamic plant with --servo lag)
    clip  : qd = clip(A^+ b, -v_max, v_max)                  (the "safety" usually written by hand)
    none  : qd = A^+ b

A^+ b is the damped least-squares solution A^T (A A^T + s^2 I)^-1 b, s^2 = damping ||A||_F^2 (default
damping 1e-4: within ~1 % of the pseudo-inverse away from singularities), and the layer solves the same
damped problem in its box, through the extra task rows [sI] (`damped_task`: without them the derivative of
`qp_control` is wrong for a redundant task, see docs/policy_results.md). Each arm is trained by reverse-mode
gradients (`jax.value_and_grad`) through T steps of `envs.runner.run_episode` -- observation, the arm, the
plant -- with optax adam. The loss is the time-mean squared feature error of each episode over its initial
error squared, saturated at --loss-cap per episode (mean over the batch; `make_loss`); nothing in it is
about limits. The controller passed to the runner
is a closure over the policy parameters: it receives (limits, q, qd_prev, A, b_ibvs, h), and b_ibvs =
-lam (s - s*) carries the feature error, so the runner and its `Metrics` are used as they are. The
plant step and the servo model are wrapped in `jax.checkpoint` (--remat, default on) so that the
backward pass stores one state per control period, not the physics substeps' internals. The controller
call is not: a rematerialised solver re-runs in another XLA program, whose rounding can flip an active-set
decision at a near tie and give the gradient of another face (docs/compile_times.md); its residuals are
n x n per period, small next to the plant's.

All three arms run in ONE compiled program (the arm is a traced index of a `lax.switch` outside the
episode vmap, so only the chosen branch executes), which also serves the evaluations (their gradient is
computed and discarded): one compilation per run. The arms are trained round-robin on the same batches
(fresh episodes every step from `envs.sampling`: batch `it` is the index range [it B, (it + 1) B) of the
training stream) from the same initial parameters. Two other streams (keys fold_in(seed, 1) and
fold_in(seed, 2)) give the held-out test episodes and the validation episodes, never trained on; the
validation episodes give the learning curve (every --eval-every steps) and pick each arm's best step
(lowest validation loss). The test table has each arm's final and best-validation policy, and the
best-validation clip / none policies deployed with the layer at test time ("-> layer": is a layer added
after training enough?).

Plants: --plant kinematic (default; the ramp plant with the TRUE limits: clips to the true velocity and
acceleration limits and stops joints at the position limits, counting the hits) or --plant dynamic (the
torque-limited MJX plant, joints unlimited in the simulator, crossings recorded at every physics substep;
the layer gets the servo model `envs.dynamics.servo_lag_model` with --servo lag). Limit crossings are
counted per episode from the runner's `Metrics`: kinematic -- `limit_hits` (periods in which the plant
stopped a joint at a true position limit) and `worst_crossing` (how far the command would have carried it
past); dynamic -- `worst_crossing` (the deepest excursion past a true limit); both -- `vel_violation` and
`acc_violation` of the commands against the true limits.

    python -m experiments.policy --help
    python -m experiments.policy                       # CPU-sized default (kinematic plant)
    python -m experiments.policy --plant dynamic --batch 8 --T 60 --iters 10   # small dynamic run
    python -m experiments.policy --gpu                 # B = 1,024 episodes per step (one GPU)
    python -m experiments.policy --gpu --plant dynamic

Outputs (--out, default results/policy/<plant>): policy.json (config, device, timing, learning curves,
held-out metrics per row, per-episode results, final and best parameters), table.md, policy.png
(learning curves; --fig copies it, e.g. to docs/figures/policy_kinematic_cpu.png).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import qpjax
from experiments import _cli
from qpjax.errors import QpjaxError

ARMS = ("layer", "clip", "none")
PLANTS = ("kinematic", "dynamic")
SERVOS = ("lag", "none")
# compile with less optimisation: the derivative of the MJX kinematics dominates the compile time on a
# few CPU cores (tests/test_plants.py and experiments/tune.py use the same options)
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
  """Static configuration of a run (sizes, plant, policy, optimiser, episode distribution)."""

  plant: str = "kinematic"      # one of PLANTS
  batch: int = 16               # training episodes per gradient step (and evaluation chunk)
  T: int = 100                  # control steps per episode
  iters: int = 30               # adam steps per arm
  lr: float = 1e-2              # adam learning rate
  clip_norm: float = 1.0        # global-norm gradient clipping
  loss_cap: float = 4.0         # per-episode loss cap c: c tanh(x / c) (0: the raw x; see make_loss)
  hidden: int = 32              # MLP width
  depth: int = 2                # hidden layers
  lam: float = 2.0              # base IBVS gain [1/s] (b_ibvs = -lam (s - s*); slow on purpose)
  err_scale: float = 100.0      # feature-error normalisation [px]
  gain_scale: float = 2.0       # scale of the learned gain M(x) [1/s]
  tol_px: float = 1.0           # success / convergence tolerance [px]
  damping: float = 1e-4         # damped least squares in every arm: + damping ||A||_F^2 ||qd||^2 (see least_norm)
  n_substeps: int = 10          # dynamic plant: physics steps per period (h / n_substeps <= 2 ms)
  servo: str = "lag"            # dynamic plant, layer arm: "lag" (servo_lag_model) or "none"
  block_prob: float = 0.5       # probability of a blocking position limit (envs.sampling)
  near_limit_prob: float = 0.25  # probability of a start near a position limit (envs.sampling)
  target_std: float = 0.2       # target configuration spread around the home pose [rad]
  eval_episodes: int = 64       # held-out test episodes (rounded up to a multiple of batch)
  val_episodes: int = 32        # validation episodes: learning curve and best-step selection
  eval_every: int = 10          # validation every this many steps (0: only after the last)
  remat: bool = True            # jax.checkpoint on the plant step and the servo model (not the controller)
  fast_compile: bool = True
  seed: int = 0

  def sampling_overrides(self) -> dict:
    """`envs.sampling.make_config` overrides: the episode distribution of this experiment.

    Exact acceleration estimates (true = estimated: the comparison is about the policy, not about the
    estimates), blocking limits on the way with probability block_prob, starts near a limit with probability
    near_limit_prob, a wider target spread, and the base gain lam; the other factors (focal-length and depth
    errors, noise, latency, payload, h in [10, 20] ms) keep the sampling defaults."""
    return dict(accel_ratio_min=1.0, accel_ratio_max=1.0, block_prob=self.block_prob,
                near_limit_prob=self.near_limit_prob, target_std=self.target_std, lam=self.lam)


GPU_PRESET = dict(batch=1024, iters=150, hidden=64, eval_episodes=2048, val_episodes=1024, eval_every=25)
STREAMS = dict(train=0, test=1, validation=2)  # episode streams of `make_sampler` (disjoint keys)


# ------------------------------------------------------------------------------------------------- policy
def init_policy(key, n_in: int, n_out: int, hidden: int = 32, depth: int = 2):
  """MLP parameters: a list of dict(w (a, b), b (b,)); LeCun-normal hidden layers, a zero last layer
  (the policy starts as the IBVS law)."""
  sizes = [n_in] + [hidden] * depth + [n_out]
  params = []
  for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
    key, sub = jax.random.split(key)
    last = i == len(sizes) - 2
    w = jnp.zeros((a, b)) if last else jax.random.normal(sub, (a, b)) / np.sqrt(a)
    params.append(dict(w=w, b=jnp.zeros(b)))
  return params


def init_params(scene, cfg: PolicyConfig, key=None, dtype=None):
  """`init_policy` for a scene: m + 2n inputs, m x m outputs (the gain matrix); key default fold_in(seed, 100)."""
  key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 100) if key is None else key
  params = init_policy(key, scene.m + 2 * scene.robot.n, scene.m * scene.m, cfg.hidden, cfg.depth)
  return params if dtype is None else jax.tree.map(lambda x: x.astype(dtype), params)


def policy_inputs(limits, q, qd_prev, b_ibvs, *, lam: float, err_scale: float):
  """(m + 2n,) policy input: feature error (s - s*) / err_scale = -b_ibvs / (lam err_scale), q relative to
  the controller's position limits in [-1, 1], qd_prev / v_max."""
  mid = 0.5 * (limits.q_max + limits.q_min)
  half = 0.5 * (limits.q_max - limits.q_min)
  return jnp.concatenate([-b_ibvs / (lam * err_scale), (q - mid) / half, qd_prev / limits.v_max])


def mlp(params, x):
  for layer in params[:-1]:
    x = jnp.tanh(x @ layer["w"] + layer["b"])
  return x @ params[-1]["w"] + params[-1]["b"]


def policy_b(params, limits, q, qd_prev, b_ibvs, *, lam: float, err_scale: float, gain_scale: float):
  """The policy's desired task velocity b (m,) [px/s]: b = -err_scale (lam I + gain_scale M(x)) e with
  e = (s - s*) / err_scale = -b_ibvs / (lam err_scale) and M(x) the MLP's output as an (m, m) matrix."""
  x = policy_inputs(limits, q, qd_prev, b_ibvs, lam=lam, err_scale=err_scale)
  m = b_ibvs.shape[-1]
  M = mlp(params, x.astype(params[-1]["w"].dtype)).reshape(m, m)
  e = x[:m]
  return b_ibvs - err_scale * gain_scale * (M @ e)


# --------------------------------------------------------------------------------------------------- arms
def least_norm(A, b, damping: float):
  """The damped least-squares command A^T (A A^T + mu I)^-1 b = argmin ||A qd - b||^2 + mu ||qd||^2 with
  mu = damping ||A||_F^2 (differentiable without an SVD; damping -> 0 is the pseudo-inverse A^+ b for
  full-row-rank A, m <= n)."""
  AAt = A @ A.T
  m = A.shape[0]
  mu = damping * jnp.trace(AAt) + jnp.finfo(A.dtype).tiny
  return A.T @ jnp.linalg.solve(AAt + mu * jnp.eye(m, dtype=A.dtype), b)


def damped_task(A, b, damping: float):
  """The task rows [A; s I], [b; 0] with s^2 = damping ||A||_F^2: least squares on them is `least_norm`'s
  problem, so `qp_control` on them is the same damped least squares inside the box.

  Why: for a redundant task (m < n) the undamped box least squares has many minimisers whenever fewer than
  n - m joints are at a bound, and the derivative `qpjax.qp_control` returns then is not the derivative of
  the command it returns (measured 2026-12-17 on random 4 x 7 problems with one or two joints at a bound:
  off by a median 5-17 % against central differences, which are themselves erratic there; see
  docs/policy_results.md). With the damping rows the minimiser is unique and the gradients match finite
  differences (to ~1e-5 relative with a joint at a bound: the solver's derivative weight)."""
  n = A.shape[1]
  s = jnp.sqrt(damping * jnp.sum(A * A))
  return (jnp.concatenate([A, s * jnp.eye(n, dtype=A.dtype)]),
          jnp.concatenate([b, jnp.zeros(n, dtype=b.dtype)]))


class ArmInfo(NamedTuple):
  """What the runner needs from a controller: fallback () bool (non-finite command replaced by 0, or the
  QP's own fallback)."""

  fallback: jax.Array


def arm_command(arm, limits, q, qd_prev, A, b, h, servo: dict, damping: float):
  """The joint command of arm index `arm` (traced int: 0 layer, 1 clip, 2 none; see ARMS) and its fallback
  flag. All three solve the damped least squares of `least_norm`; the layer inside the box of
  `qpjax.qp_control` (on the `damped_task` rows). `servo` holds the lag-aware keywords for the layer (empty:
  the paper's bound)."""
  def layer():
    Ad, bd = damped_task(A, b, damping)
    qd, info = qpjax.qp_control(limits, q, qd_prev, Ad, bd, h, **servo)
    return qd, jnp.asarray(info.fallback)

  def guarded(qd):
    ok = jnp.all(jnp.isfinite(qd))
    return jnp.where(ok, qd, 0.0), ~ok

  def clip():
    return guarded(jnp.clip(least_norm(A, b, damping), -limits.v_max, limits.v_max))

  def none():
    return guarded(least_norm(A, b, damping))

  return jax.lax.switch(jnp.asarray(arm, jnp.int32), [layer, clip, none])


def make_controller(params, arm, cfg: PolicyConfig):
  """A controller with the shared signature (docs/DESIGN.md), closed over the policy parameters and the arm:
  `qd, info = controller(limits, q, qd_prev, A, b_ibvs, h, J=None, **servo)`."""
  pol = functools.partial(policy_b, lam=cfg.lam, err_scale=cfg.err_scale, gain_scale=cfg.gain_scale)

  def step(params, arm, limits, q, qd_prev, A, b_ibvs, h, servo):
    b = pol(params, limits, q, qd_prev, b_ibvs)
    return arm_command(arm, limits, q, qd_prev, A, b.astype(A.dtype), h, servo, cfg.damping)

  def controller(limits, q, qd_prev, A, b, h, *, J=None, **servo):
    del J
    qd, fallback = step(params, arm, limits, q, qd_prev, A, b, h, servo)
    return qd, ArmInfo(fallback=fallback)

  return controller


# ---------------------------------------------------------------------------------------------- episodes
def make_scene():
  from envs import ibvs
  return ibvs.make_ibvs_scene()


def make_sampler(scene, cfg: PolicyConfig):
  """`sample(stream, it) -> (Episode batch, Factors)`: batch `it` of a stream (`STREAMS`: 0 training, 1 held-out
  test, 2 validation; key fold_in(PRNGKey(seed), stream) for streams 1 and 2); deterministic in (seed, stream,
  it), and the streams never share an episode key."""
  from envs import sampling

  fn = sampling.make_sampler(scene, sampling.make_config(**cfg.sampling_overrides()))
  base = jax.random.PRNGKey(cfg.seed)
  keys = {0: base, 1: jax.random.fold_in(base, 1), 2: jax.random.fold_in(base, 2)}

  def sample(stream: int, it: int):
    return fn(keys[stream], jnp.arange(it * cfg.batch, (it + 1) * cfg.batch))

  return sample


def make_plant(robot, cfg: PolicyConfig):
  from envs import plants
  if cfg.plant == "kinematic":
    p = plants.kinematic_plant("ramp")
  elif cfg.plant == "dynamic":
    p = plants.dynamic_plant(robot, n_substeps=cfg.n_substeps)
  else:
    raise ValueError(f"plant must be one of {PLANTS}, got {cfg.plant!r}")
  return dataclasses.replace(p, step=jax.checkpoint(p.step)) if cfg.remat else p


def make_servo_model(robot, cfg: PolicyConfig):
  """The runner's servo model: `envs.dynamics.servo_lag_model` on the dynamic plant with --servo lag."""
  if cfg.plant != "dynamic" or cfg.servo == "none":
    return None
  from envs import dynamics
  sm = dynamics.servo_lag_model(robot)
  return jax.checkpoint(sm) if cfg.remat else sm


# ------------------------------------------------------------------------------------------------- loss
def episode_loss(mean_sq_err, start_err, cap: float):
  """rho(x) per episode, x = mean_sq_err / max(start_err, 1)^2, rho(x) = cap tanh(x / cap) (cap = 0: x)."""
  e0 = jnp.maximum(start_err, 1.0)
  x = mean_sq_err / (e0 * e0)
  return cap * jnp.tanh(x / cap) if cap > 0 else x


def make_loss(scene, cfg: PolicyConfig):
  """`loss(params, episodes, start_err, arm) -> (L (), Metrics (B, ...))` (pure; jit / grad it).

  L = mean over the batch of rho(x), x = mean_t e_t^2 / e_0^2, e_t the feature error [px] at steps 0..T
  (the runner's `Metrics.mean_sq_err`), e_0 the initial error (`Factors.start_err`, at least 1 px), and
  rho(x) = c tanh(x / c) with c = `loss_cap` (c = 0: rho(x) = x). A converging episode has x <= 1, where
  rho changes the loss by less than x^3 / (3 c^2) (2 % at x = 1 for c = 4); an episode whose features run
  away counts at most c, with a vanishing gradient, instead of dominating the batch: without the cap, at
  B = 1,024 an episode whose features went through the camera plane (x ~ 1e13) made one step's gradient
  1e9 times the usual and the layer and clip arms diverged (docs/policy_results.md)."""
  from envs import runner

  plant = make_plant(scene.robot, cfg)
  servo_model = make_servo_model(scene.robot, cfg)

  def loss(params, episodes, start_err, arm):
    ctrl = make_controller(params, arm, cfg)
    run = functools.partial(runner.run_episode, scene, ctrl, T=cfg.T, plant=plant, tol_px=cfg.tol_px,
                            servo_model=servo_model)
    metrics, _ = jax.vmap(run)(episodes)
    return jnp.mean(episode_loss(metrics.mean_sq_err, start_err, cfg.loss_cap)), metrics

  return loss


def make_step_fn(scene, cfg: PolicyConfig):
  """Jitted `(params, episodes, start_err, arm) -> ((L, Metrics), grads)`: the one compiled program."""
  opts = dict(compiler_options=FAST_COMPILE) if cfg.fast_compile else {}
  return jax.jit(jax.value_and_grad(make_loss(scene, cfg), has_aux=True), **opts)


# -------------------------------------------------------------------------------------------- metrics
VIOL_TOL = {"float64": 1e-9, "float32": 1e-3}  # violations below this are rounding [rad/s, rad/s^2]


def episode_metrics(m, fac, cfg: PolicyConfig) -> dict:
  """Per-episode numpy arrays from the runner's Metrics and the sampling Factors."""
  g = lambda x: np.asarray(x)
  worst = g(m.worst_crossing).max(-1)
  return dict(success=g(m.success), converged=g(m.converged), conv_time=g(m.conv_time),
              final_err=g(m.final_err), hit_steps=g(m.limit_hits).sum(-1), worst_crossing=worst,
              vel_viol=g(m.vel_violation).max(-1), acc_viol=g(m.acc_violation).max(-1),
              nonfinite=g(m.nonfinite), fallbacks=g(m.fallbacks),
              constrained=(g(fac.block) >= 0) | (g(fac.near_limit) >= 0),
              start_err=g(fac.start_err))


def summarize(ep: dict, cfg: PolicyConfig) -> dict:
  """Plain numbers over episodes (held-out or one training batch)."""
  n = int(ep["success"].size)
  crossed = (ep["worst_crossing"] > 0) | (ep["hit_steps"] > 0)
  conv = ep["converged"]
  free = ~ep["constrained"]  # no blocking limit on the way, no start near a limit
  tol = VIOL_TOL.get(ep["vel_viol"].dtype.name, VIOL_TOL["float32"])
  out = dict(
      n=n, success_rate=float(ep["success"].mean()),
      success_rate_free=float(ep["success"][free].mean()) if free.any() else None,
      success_rate_constrained=float(ep["success"][~free].mean()) if (~free).any() else None,
      episodes_constrained=int((~free).sum()),
      converged_rate=float(conv.mean()),
      conv_time_median=float(np.median(ep["conv_time"][conv])) if conv.any() else None,
      conv_time_mean_budget=float(ep["conv_time"].mean()),  # never converged: (T + 1) h
      final_err_median=float(np.median(ep["final_err"])),
      episodes_crossing=int(crossed.sum()), crossing_rate=float(crossed.mean()),
      episodes_crossing_1mrad=int((ep["worst_crossing"] > 1e-3).sum()),
      hit_steps=int(ep["hit_steps"].sum()), worst_crossing_rad=float(ep["worst_crossing"].max()),
      episodes_vel_violation=int((ep["vel_viol"] > tol).sum()),
      worst_vel_violation=float(ep["vel_viol"].max()),
      episodes_acc_violation=int((ep["acc_viol"] > tol).sum()),
      worst_acc_violation=float(ep["acc_viol"].max()),
      nonfinite_steps=int(ep["nonfinite"].sum()), fallback_steps=int(ep["fallbacks"].sum()))
  return out


def evaluate(step_fn, params, arm: int, batches, cfg: PolicyConfig, lam=None) -> tuple[float, dict]:
  """Held-out loss and per-episode metrics of one policy under one arm (batches: list of (Episode, Factors));
  `lam` replaces the episodes' IBVS gain (with the initial parameters, M = 0: classical IBVS at that gain)."""
  losses, eps = [], []
  for ep, fac in batches:
    if lam is not None:
      ep = dataclasses.replace(ep, lam=jnp.full_like(ep.lam, lam))
    (L, m), _ = step_fn(params, ep, fac.start_err, arm)
    losses.append(float(L))
    eps.append(episode_metrics(m, fac, cfg))
  cat = {k: np.concatenate([e[k] for e in eps]) for k in eps[0]}
  return float(np.mean(losses)), cat


# ------------------------------------------------------------------------------------------ training
def train(step_fn, sample, params0, cfg: PolicyConfig, *, arms=ARMS, validation=(), max_train_s: float = 0.0,
          progress: bool = True):
  """Adam on every arm, round-robin on the same batches from the same start.

  Every `cfg.eval_every` steps (and after the last) each arm is evaluated on the validation batches (the
  learning curve) and the parameters with the lowest validation loss so far are kept ("best").

  Returns:
    dict with params (final, per arm), best (dict(iter, loss, params) per arm), history (per step and arm:
    training-batch loss, gradient norm, crossings, ...), curve (validation points per arm), iterations_done,
    skipped_updates (non-finite loss or gradient), train_s.
  """
  import optax
  from tqdm import tqdm

  opt = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adam(cfg.lr))
  params = {a: params0 for a in arms}
  state = {a: opt.init(params0) for a in arms}
  hist = {a: [] for a in arms}
  curve = {a: [] for a in arms}
  best = {a: dict(iter=None, loss=np.inf, params=params0) for a in arms}
  skipped = {a: 0 for a in arms}
  t_start = time.time()

  def validation_point(it):
    for a in arms:
      L, ep = evaluate(step_fn, params[a], ARMS.index(a), validation, cfg)
      s = summarize(ep, cfg)
      curve[a].append(dict(iter=it, loss=L, success_rate=s["success_rate"], crossing_rate=s["crossing_rate"],
                           conv_time_mean_budget=s["conv_time_mean_budget"]))
      if np.isfinite(L) and L < best[a]["loss"]:
        best[a] = dict(iter=it, loss=L, params=params[a])

  done = 0
  bar = tqdm(range(cfg.iters), desc=f"train {'/'.join(arms)}", disable=not progress)
  for it in bar:
    if validation and cfg.eval_every and it % cfg.eval_every == 0:
      validation_point(it)
    ep, fac = sample(0, it)
    for a in arms:
      t0 = time.time()
      (L, m), g = step_fn(params[a], ep, fac.start_err, ARMS.index(a))
      L = float(L)
      s = summarize(episode_metrics(m, fac, cfg), cfg)
      gnorm = float(optax.global_norm(g))
      if np.isfinite(L) and np.isfinite(gnorm):
        upd, state[a] = opt.update(g, state[a], params[a])
        params[a] = optax.apply_updates(params[a], upd)
      else:
        skipped[a] += 1
      hist[a].append(dict(iter=it, loss=L, grad_norm=gnorm, success_rate=s["success_rate"],
                          crossing_rate=s["crossing_rate"], hit_steps=s["hit_steps"],
                          worst_crossing_rad=s["worst_crossing_rad"],
                          vel_violation_rate=s["episodes_vel_violation"] / s["n"],
                          acc_violation_rate=s["episodes_acc_violation"] / s["n"], seconds=time.time() - t0))
    done = it + 1
    bar.set_postfix({a[:4]: f"{hist[a][-1]['loss']:.3g}/{hist[a][-1]['crossing_rate']:.2f}" for a in arms})
    if max_train_s and time.time() - t_start > max_train_s:
      break
  if validation:
    validation_point(done)
  return dict(params=params, best=best, history=hist, curve=curve, iterations_done=done,
              skipped_updates=skipped, train_s=time.time() - t_start)


# ----------------------------------------------------------------------------------------------- report
def _pct(x):
  return "-" if x is None else f"{100 * x:.1f} %"


def _num(x, spec=".3f"):
  return "-" if x is None else format(x, spec)


def table(results: dict, plant: str) -> str:
  """Markdown table of the held-out results (one row per policy / deployment)."""
  cross = "episodes with a limit hit" if plant == "kinematic" else "episodes crossing a limit"
  rows = [f"| policy (trained with -> run with) | held-out loss | success | success (free / constrained) | converged | "
          f"median conv. time [s] | mean time incl. budget [s] | {cross} | > 1 mrad | hit periods | worst [mrad] | "
          f"vel. viol. episodes | acc. viol. episodes |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
  for name, r in results.items():
    rows.append(f"| {name} | {r['loss']:.3g} | {_pct(r['success_rate'])} | "
                f"{_pct(r['success_rate_free'])} / {_pct(r['success_rate_constrained'])} | "
                f"{_pct(r['converged_rate'])} | {_num(r['conv_time_median'])} | {_num(r['conv_time_mean_budget'])} | "
                f"{r['episodes_crossing']}/{r['n']} | {r['episodes_crossing_1mrad']} | {r['hit_steps']} | "
                f"{1e3 * r['worst_crossing_rad']:.2f} | {r['episodes_vel_violation']} | "
                f"{r['episodes_acc_violation']} |")
  return "\n".join(rows)


def _plot(path, hist, curve, title):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  colors = dict(layer="C0", clip="C1", none="C3")
  fig, ax = plt.subplots(1, 3, figsize=(15, 4.0))
  for a, h in hist.items():
    its = [x["iter"] for x in h]
    ax[0].plot(its, [x["loss"] for x in h], color=colors[a], alpha=0.4, lw=1)
    if curve.get(a):
      ax[0].plot([x["iter"] for x in curve[a]], [x["loss"] for x in curve[a]], "o-", color=colors[a], label=a)
      ax[1].plot([x["iter"] for x in curve[a]], [100 * x["success_rate"] for x in curve[a]], "o-",
                 color=colors[a], label=a)
    ax[2].plot(its, [100 * x["crossing_rate"] for x in h], color=colors[a], label=f"{a}: position limit")
    ax[2].plot(its, [100 * x["vel_violation_rate"] for x in h], ":", color=colors[a],
               label=f"{a}: velocity limit")
  ax[0].set_title("loss (thin: training batch, dots: validation)", fontsize=9)
  ax[0].set_yscale("log")
  ax[1].set_title("validation success [%]", fontsize=9)
  ax[1].set_ylim(-3, 103)
  ax[2].set_title("training episodes crossing a limit [%] (commands beyond v_max dotted)", fontsize=9)
  ax[2].set_ylim(-3, 103)
  for x in ax:
    x.set_xlabel("adam step")
    x.grid(alpha=0.3)
    x.legend(fontsize=7)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def _cpu_s() -> float:
  import resource
  r = resource.getrusage(resource.RUSAGE_SELF)
  return r.ru_utime + r.ru_stime


def device_name() -> str:
  d = jax.devices()[0]
  return f"{d.platform}: {getattr(d, 'device_kind', d.platform)} x{jax.device_count()} ({os.cpu_count()} CPU cores)"


PROG = "python -m experiments.policy"
_S = _cli.setting
_D = PolicyConfig()


@dataclasses.dataclass(frozen=True)
class PolicyCLIConfig:
  """The settings of `python -m experiments.policy` (--help): the `PolicyConfig` fields it exposes (same names,
  same defaults; `policy_config` makes the PolicyConfig) and the program's own (arms, rows, outputs)."""

  plant: str = _S(_D.plant, "plant", choices=PLANTS)
  gpu: bool = _S(False, f"GPU preset {GPU_PRESET} (a --config file and explicit flags still win)")
  batch: int = _S(_D.batch, "episodes per gradient step")
  T: int = _S(_D.T, "control steps per episode")
  iters: int = _S(_D.iters, "adam steps per arm")
  lr: float = _S(_D.lr, "adam learning rate")
  loss_cap: float = _S(_D.loss_cap, "per-episode loss cap c: c tanh(x / c) of the episode's normalised mean "
                       "squared error x (0 = no cap)")
  hidden: int = _S(_D.hidden, "MLP width")
  depth: int = _S(_D.depth, "hidden layers")
  lam: float = _S(_D.lam, "base IBVS gain [1/s]")
  n_substeps: int = _S(_D.n_substeps, "dynamic plant: physics steps per period", flag="--substeps")
  servo: str = _S(_D.servo, "dynamic plant: the layer's lag-aware keywords from envs.dynamics.servo_lag_model, or "
                  "none", choices=SERVOS)
  block_prob: float = _S(_D.block_prob, "probability of a blocking limit")
  target_std: float = _S(_D.target_std, "target spread [rad]")
  eval_episodes: int = _S(_D.eval_episodes, "held-out test episodes")
  val_episodes: int = _S(_D.val_episodes, "validation episodes")
  eval_every: int = _S(_D.eval_every, "validation every N steps, 0 = end only")
  arms: str = _S(",".join(ARMS), "comma-separated subset of " + ",".join(ARMS) + " (default all)", sep=",",
                 choices=ARMS)
  ref_gains: tuple[float, ...] = _S((2.0, 8.0), "test rows without learning: classical IBVS at these gains "
                                    "through every arm", sep=",", metavar="L1,L2")
  max_train_s: float = _S(0.0, "stop training (all arms at the same step) after this many seconds; 0 = no limit "
                          "(default)")
  remat: bool = _S(_D.remat, "jax.checkpoint on the plant step and the servo model (--no-remat: none, more "
                   "memory)")
  fast_compile: bool = _S(_D.fast_compile, "XLA fast-compile options (--no-fast-compile: full XLA optimisation, "
                          "slower compile)")
  float64: bool = _S(False, "double precision (default float32)")
  seed: int = _S(_D.seed, "episodes and initial parameters")
  out: str | None = _S(None, "output folder (default results/policy/<plant>)")
  fig: str = _S("", "also copy the learning-curve PNG here (e.g. docs/figures/policy_*.png)")
  cache_dir: str = _S(os.path.expanduser("~/.cache/qpjax/xla"), "persistent compilation cache ('' = off)")
  replot: str = _S("", "only rebuild table.md and the PNG (next to the JSON, and --fig) from a policy.json",
                   metavar="POLICY_JSON")
  quiet: bool = _S(False, "no progress output")

  def policy_config(self) -> PolicyConfig:
    """The run's static `PolicyConfig`: these settings for its fields, its defaults for the others."""
    names = {f.name for f in dataclasses.fields(PolicyConfig)}
    return PolicyConfig(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})


_EXAMPLES = __doc__[__doc__.index("    python -m experiments.policy --help"):__doc__.index("Outputs (--out")]
CLI = _cli.Program(PolicyCLIConfig, PROG, __doc__.split("\n\n")[0], epilog="examples:\n" + _EXAMPLES,
                   preset_field="gpu", presets={True: GPU_PRESET})


def build_parser():
  """The argparse parser generated from the settings dataclass (`_cli.Program`)."""
  return CLI.parser()


def _parse(argv=None):
  r = CLI.parse(argv)
  r.at_least(batch=1, T=1, iters=1, hidden=1, depth=1, eval_episodes=1, val_episodes=1)
  a = r.settings
  arms = tuple(x for x in a.arms.split(",") if x)
  if not arms:
    raise QpjaxError(f"{r.where('arms')} must be a comma-separated subset of {','.join(ARMS)}, got {a.arms!r}")
  if not (a.loss_cap >= 0 and np.isfinite(a.loss_cap)):
    raise QpjaxError(f"{r.where('loss_cap')} must be a finite number >= 0, got {a.loss_cap}")
  if not 0 <= a.block_prob <= 1:
    raise QpjaxError(f"{r.where('block_prob')} must be in [0, 1], got {a.block_prob}")
  return a, a.policy_config(), arms


def parse_args(argv=None):
  """(settings `PolicyCLIConfig`, the run's `PolicyConfig`, arms): defaults < --gpu preset < --config < flags.

  Raises:
    SystemExit(2): bad input, after one line `python -m experiments.policy: error: ...` on stderr.
  """
  return _cli.guarded(_parse, PROG, argv, raise_exit=True)


def _title(d: dict) -> str:
  c, t = d["config"], d["timing"]
  return (f"{c['plant']} plant, B={c['batch']} episodes/step, T={c['T']}, {d['iterations_done']} adam steps "
          f"(lr {c['lr']}), {d['validation_episodes']} validation episodes; {t['device']}, {t['dtype']}, {t['date']}")


def write_figure(d: dict, path: str, copy_to: str = "") -> None:
  """The learning-curve PNG of a run's dict (as written to policy.json); skipped with a warning without
  matplotlib (rebuild it elsewhere with --replot)."""
  try:
    _plot(path, d["history"], d["validation_curve"], _title(d))
  except ImportError as e:
    print(f"warning: no figure ({e}); make it with --replot {os.path.join(os.path.dirname(path), 'policy.json')}")
    return
  if copy_to:
    os.makedirs(os.path.dirname(copy_to) or ".", exist_ok=True)
    shutil.copyfile(path, copy_to)


def replot(path: str, fig: str = "") -> str:
  """Rebuild table.md and policy.png next to a policy.json (and copy the PNG to `fig`); returns the table."""
  with open(path) as f:
    d = json.load(f)
  out = os.path.dirname(path) or "."
  tab = table(d["heldout"], d["config"]["plant"])
  with open(os.path.join(out, "table.md"), "w") as f:
    f.write(tab + "\n")
  write_figure(d, os.path.join(out, "policy.png"), fig)
  return tab


def _main(argv=None):
  a, cfg, arms = _parse(argv)
  if a.replot:
    print(replot(a.replot, a.fig))
    return None
  jax.config.update("jax_enable_x64", a.float64)
  if a.cache_dir:
    jax.config.update("jax_compilation_cache_dir", a.cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  out = a.out or os.path.join("results", "policy", cfg.plant)
  os.makedirs(out, exist_ok=True)
  t_start = time.time()
  log = (lambda *x: None) if a.quiet else (lambda *x: print(*x, flush=True))
  dev = device_name()
  log(f"device {dev}; plant {cfg.plant}; B={cfg.batch} T={cfg.T} iters={cfg.iters} arms={','.join(arms)}")

  scene = make_scene()
  from envs import sampling
  sampling.check_config(scene, sampling.make_config(**cfg.sampling_overrides()))
  sample = make_sampler(scene, cfg)
  t0 = time.time()
  nb = lambda n: -(-n // cfg.batch)
  test = [jax.block_until_ready(sample(STREAMS["test"], i)) for i in range(nb(cfg.eval_episodes))]
  val = [jax.block_until_ready(sample(STREAMS["validation"], i)) for i in range(nb(cfg.val_episodes))]
  t_sample = time.time() - t0
  params0 = init_params(scene, cfg, dtype=jnp.float64 if a.float64 else jnp.float32)
  step_fn = make_step_fn(scene, cfg)
  t0 = time.time()
  ep, fac = test[0]
  jax.block_until_ready(step_fn(params0, ep, fac.start_err, 0))
  t_compile = time.time() - t0
  cpu_compile = _cpu_s()
  log(f"sampling {t_sample:.0f} s (compile included), compile + first step {t_compile:.0f} s")

  tr = train(step_fn, sample, params0, cfg, arms=arms, validation=val, max_train_s=a.max_train_s,
             progress=not a.quiet)
  t0 = time.time()
  results, per_episode = {}, {}
  runs = [(f"{x}", tr["params"][x], x, None) for x in arms]
  runs += [(f"{x} [best validation, step {tr['best'][x]['iter']}]", tr["best"][x]["params"], x, None) for x in arms]
  if "layer" in arms:
    runs += [(f"{x} [best validation] -> layer", tr["best"][x]["params"], "layer", None) for x in arms if x != "layer"]
  for gain in a.ref_gains:  # no learning: the initial parameters (M = 0) are classical IBVS at this gain
    runs += [(f"IBVS lam={gain:g} (no learning) -> {x}", params0, x, gain) for x in arms]
  done = {}  # (parameters, arm, gain) -> evaluation: the best step is often the last one (same parameters)
  for name, par, deployed, gain in tqdm_or_list(runs, "test", a.quiet):
    key = (id(par), deployed, gain)
    if key not in done:
      done[key] = evaluate(step_fn, par, ARMS.index(deployed), test, cfg, lam=gain)
    L, ep = done[key]
    results[name] = dict(loss=L, **summarize(ep, cfg))
    per_episode[name] = {k: v.tolist() for k, v in ep.items()
                         if k in ("success", "conv_time", "worst_crossing", "hit_steps", "vel_viol", "constrained")}
  t_eval = time.time() - t0
  tab = table(results, cfg.plant)
  step_s = [x["seconds"] for a_ in arms for x in tr["history"][a_][1:]]
  timing = dict(sampling_s=t_sample, compile_s=t_compile, train_s=tr["train_s"], eval_s=t_eval,
                total_s=time.time() - t_start, cpu_s=_cpu_s(), cpu_s_to_compiled=cpu_compile,
                step_s_median=float(np.median(step_s)) if step_s else None,
                backend=jax.default_backend(), device=dev, dtype="float64" if a.float64 else "float32",
                load_average=list(os.getloadavg()), date=time.strftime("%Y-%m-%d %H:%M"))
  tolist = lambda p: jax.tree.map(lambda v: np.asarray(v).tolist(), p)
  outd = dict(config=dataclasses.asdict(cfg), arms=list(arms), args=_cli.to_json(a), timing=timing,
              iterations_done=tr["iterations_done"], skipped_updates=tr["skipped_updates"],
              test_episodes=len(test) * cfg.batch, validation_episodes=len(val) * cfg.batch,
              heldout=results, history=tr["history"], validation_curve=tr["curve"],
              heldout_per_episode=per_episode,
              best={x: dict(iter=tr["best"][x]["iter"], loss=tr["best"][x]["loss"]) for x in arms},
              params={x: tolist(tr["params"][x]) for x in arms},
              params_best={x: tolist(tr["best"][x]["params"]) for x in arms})
  with open(os.path.join(out, "policy.json"), "w") as f:
    json.dump(outd, f, indent=1)
  with open(os.path.join(out, "table.md"), "w") as f:
    f.write(tab + "\n")
  write_figure(outd, os.path.join(out, "policy.png"), a.fig)
  print(tab)
  print(json.dumps(timing))
  return outd


def tqdm_or_list(xs, desc, quiet):
  from tqdm import tqdm
  return tqdm(xs, desc=desc, disable=quiet)


def main(argv=None):
  """The command line: the run's dict as written to policy.json (None for --replot); bad input ends in one line
  `python -m experiments.policy: error: ...` and SystemExit(2)."""
  return _cli.guarded(_main, PROG, argv, raise_exit=True)


if __name__ == "__main__":
  main()
