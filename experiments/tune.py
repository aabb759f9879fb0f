"""Gradient-based tuning of the QP controller's estimates under a safety constraint (SPEC section 9).

What is tuned (a flat parameter vector ``theta``, layout `Layout`), per joint j:

* ``a_max``: the acceleration box of the bounds (a_min = -a_max), as log a_max;
* ``decel``: the braking deceleration of the position bound (``qp_control(..., decel=)``), as log decel;
* ``lag``: a scale s_j of the lag-aware bound's lag estimate (``docs/lag_bounds.md``): the controller gets the
  lag matrix diag(s) K^-1 M(q, payload) and the disturbance estimate diag(s) K^-1 M qdd_m + qd_m - u of
  `envs.dynamics.servo_lag_model`, both with the scaled lag (s = 1: the model's lag), as log s;
* with ``--model affine`` the a_max and decel estimates are configuration dependent,
  log a_max(q, payload) = log a_max + W_a phi(q, payload) (and the same for decel), with the features
  phi = (payload / 10 kg, q - q_home) (`features`); W = 0 is the constant estimate.

Everything enters the runner through its hooks (`envs.runner.run_episode`): a ``limits_model`` sets the
acceleration box at every period, a ``servo_model`` passes ``decel``, ``lag``, ``qd_meas`` and ``drift`` to
`qpjax.qp_control`. The plant is the torque-limited dynamic plant (`lean_dynamic_plant`: the period of
`envs.plants.dynamic_plant` with a smooth crossing for training and `jax.checkpoint` per period, so that
reverse mode stores little per period).

Objective and constraints (per batch of episodes; `batch_terms`):

    f(theta)       = mean_e  h sum_t (e_t / e_0)^2  / f_ref     (time integral of the normalised squared
                                                                 feature error: speed of convergence)
    c_mean(theta)  = (mean_e w_e - w_mean_ref) / 1 mrad  <= 0   (mean over episodes of the worst crossing)
    c_worst(theta) = (top-k mean_e w_e - w_top_ref) / 1 mrad <= 0   (the k deepest crossings, k = alpha B)

where w_e is episode e's worst crossing of the true position limits over joints, periods and physics
substeps, smoothed for training as s softplus(x / s) (``--soft`` s; 0 = the crossing itself), and the
references are the conservative guess's values on a calibration batch: the tuned estimates must not cross
more, on average or at the worst, than the conservative guess. The constrained problem is solved with an
augmented Lagrangian (`al_penalty`, `al_dual_update`): adam on f + sum_i psi(c_i; mu_i, rho), dual ascent
mu_i <- max(0, mu_i + eta c_i) after every step, a fresh batch of episodes (`envs.sampling`) at every step.

Gradients: reverse mode (``jax.value_and_grad``, the default), with ``jax.checkpoint`` around the plant
period, the controller and the models, so that memory grows with T (the carry of each period), not with
T x substeps x intermediates; or forward mode (``--mode forward``: ``jax.jacfwd`` over the tuned entries,
one tangent per parameter). Reverse mode needs no while_loop in the differentiated path: MJX's constraint
solver is one, skipped because the PA10 model has no constraint rows (unlimited joints, no contacts);
qpjax's solver loop runs under stop_gradient (implicit differentiation through its final face).

Baselines with the same episode budget: the data sheet and the conservative guess (paper bound and
lag-aware bound), the torque-feasible box (``qp@torque+lag``), random search and a grid on one scalar scale
of the sheet. Held-out evaluation on episodes of another PRNG stream. Each start is its own row: the
gradient's contribution is the tuned row minus its start row.

    python -m experiments.tune --help
    python -m experiments.tune                        # CPU-sized default (~3 min on 2 cores)
    python -m experiments.tune --preset gpu           # one GPU: 4,096 episodes per step, 32,768 held out
    python -m experiments.tune --bench                # compile time, peak memory, step time; then exit
    python -m experiments.tune --phase train ...      # training and searches only -> train.json; then
    python -m experiments.tune --phase heldout ...    # the held-out rows of it (two jobs of <= 10 minutes)

Outputs go to ``--out`` (default ``results/tune_run``, not tracked); ``--docs NAME`` writes the JSON and
table to results/tune/NAME/ and the figure to docs/figures/tune_NAME.png (tracked: update on purpose).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import robots
from experiments import _cli
from qpjax.errors import QpjaxError

N_JOINTS = len(robots.PA10_A_MAX)
SHEET = np.asarray(robots.PA10_A_MAX, float)  # data-sheet acceleration estimates [rad/s^2]
CONSERVATIVE = 0.5  # the conservative guess: 0.5 x the data sheet (a_max and decel), model lag (scale 1)
PAYLOAD_REF = 10.0  # payload feature scale [kg]
X_REF = 1e-3  # crossing unit of the constraints [rad]
HEADS = ("a_max", "decel", "lag")
MODELS = ("const", "affine")
BOUNDS = ("lag", "paper")
BOXES = ("est", "torque")
# log-space boxes of the tuned quantities, as multiples of the data sheet (lag: of the model's lag)
RANGE = dict(a_max=(0.1, 10.0), decel=(0.05, 10.0), lag=(0.25, 4.0))
W_MAX = 3.0  # |W| bound of the affine model (log-multiplier per unit feature)
# the derivatives of mjx.step take very long to compile on few cores; the optimisation level barely
# matters for the run time at these sizes (tests/test_plants.py uses the same options)
FAST_COMPILE = dict(compiler_options={"xla_backend_optimization_level": 0,
                                      "xla_llvm_disable_expensive_passes": True})


# -------------------------------------------------------------------------------------------- parameters
@dataclasses.dataclass(frozen=True)
class Layout:
  """Where each estimate lives in the flat parameter vector (size `size`): log a_max (n), log decel (n),
  log lag scale (n), then W_a (n, F) and W_d (n, F) of the affine model (always present; 0 = constant)."""

  n: int = N_JOINTS
  F: int = 1 + N_JOINTS

  @property
  def size(self) -> int:
    return 3 * self.n + 2 * self.n * self.F

  def slices(self) -> dict:
    n, nF = self.n, self.n * self.F
    return dict(a_max=slice(0, n), decel=slice(n, 2 * n), lag=slice(2 * n, 3 * n),
                W_a=slice(3 * n, 3 * n + nF), W_d=slice(3 * n + nF, 3 * n + 2 * nF))

  def free(self, heads, model: str) -> np.ndarray:
    """Indices of the tuned entries: the constant part of each head in `heads`, and for the affine model the
    W of the a_max / decel heads tuned."""
    if model not in MODELS:
      raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    bad = set(heads) - set(HEADS)
    if bad or not heads:
      raise ValueError(f"heads must be a non-empty subset of {HEADS}, got {heads!r}")
    sl = self.slices()
    idx = [np.arange(sl[h].start, sl[h].stop) for h in HEADS if h in heads]
    if model == "affine":
      idx += [np.arange(sl[w].start, sl[w].stop) for h, w in (("a_max", "W_a"), ("decel", "W_d")) if h in heads]
    return np.concatenate(idx)


LAYOUT = Layout()


def theta_from(a: float = CONSERVATIVE, d: float | None = None, lag: float = 1.0, layout: Layout = LAYOUT):
  """Constant estimates as a parameter vector: a_max = a x sheet, decel = d x sheet (default d = a),
  lag scale `lag`, W = 0."""
  d = a if d is None else d
  th = np.zeros(layout.size)
  sl = layout.slices()
  th[sl["a_max"]] = np.log(a * SHEET)
  th[sl["decel"]] = np.log(d * SHEET)
  th[sl["lag"]] = np.log(lag)
  return jnp.asarray(th)


def parse_start(spec: str) -> tuple[float, float, float]:
  """'A[:D[:L]]' -> (A, D, L): a_max = A x sheet, decel = D x sheet (default A), lag scale L (default 1)."""
  try:
    vals = [float(x) for x in spec.split(":")]
  except ValueError:
    raise ValueError(f"expected A[:D[:L]] (positive numbers), got {spec!r}") from None
  if not 1 <= len(vals) <= 3 or min(vals) <= 0:
    raise ValueError(f"expected A[:D[:L]] (positive numbers), got {spec!r}")
  a = vals[0]
  d = vals[1] if len(vals) > 1 else a
  lag = vals[2] if len(vals) > 2 else 1.0
  return a, d, lag


def bounds_lo_hi(layout: Layout = LAYOUT):
  """(lo, hi) boxes of the parameter vector (projection after every step)."""
  lo, hi = np.zeros(layout.size), np.zeros(layout.size)
  sl = layout.slices()
  for h, ref in (("a_max", SHEET), ("decel", SHEET), ("lag", np.ones(layout.n))):
    lo[sl[h]] = np.log(RANGE[h][0] * ref)
    hi[sl[h]] = np.log(RANGE[h][1] * ref)
  for w in ("W_a", "W_d"):
    lo[sl[w]], hi[sl[w]] = -W_MAX, W_MAX
  return jnp.asarray(lo), jnp.asarray(hi)


def features(q, payload):
  """phi(q, payload) (F,) = (payload / 10 kg, q - q_home) of the affine model."""
  from envs import ibvs
  q = jnp.asarray(q)
  return jnp.concatenate([jnp.reshape(payload / PAYLOAD_REF, (1,)).astype(q.dtype),
                          q - jnp.asarray(ibvs.HOME_Q, q.dtype)])


def estimates_at(theta, q, payload, layout: Layout = LAYOUT):
  """(a_max (n,), decel (n,), lag scale (n,)) at a state: exp of the constant part plus W phi, clipped to
  the boxes of `RANGE` (so the affine model cannot leave them either)."""
  sl = layout.slices()
  lo, hi = bounds_lo_hi(layout)
  phi = features(q, payload).astype(theta.dtype)
  n, F = layout.n, layout.F
  la = theta[sl["a_max"]] + theta[sl["W_a"]].reshape(n, F) @ phi
  ld = theta[sl["decel"]] + theta[sl["W_d"]].reshape(n, F) @ phi
  ll = theta[sl["lag"]]
  clip = lambda x, h: jnp.exp(jnp.clip(x, lo[sl[h]].astype(x.dtype), hi[sl[h]].astype(x.dtype)))
  return clip(la, "a_max"), clip(ld, "decel"), clip(ll, "lag")


def named(theta, layout: Layout = LAYOUT) -> dict:
  """Plain lists of a parameter vector: a_max, decel [rad/s^2], lag scale; |W| max of the affine part."""
  th = np.asarray(theta, float)
  sl = layout.slices()
  return dict(a_max=np.exp(th[sl["a_max"]]).tolist(), decel=np.exp(th[sl["decel"]]).tolist(),
              lag_scale=np.exp(th[sl["lag"]]).tolist(),
              W_a_absmax=float(np.abs(th[sl["W_a"]]).max()), W_d_absmax=float(np.abs(th[sl["W_d"]]).max()))


# ------------------------------------------------------------------------------------------------- plant
def lean_dynamic_plant(robot, n_substeps: int, soft=0.0, remat: bool = False):
  """The dynamic plant of `envs.plants.dynamic_plant` (the same period, `envs.plants.dynamic_period`, and
  payload, `envs.robots.with_payload`) with a smooth crossing for training and optional rematerialisation.

  ``soft`` (traced) [rad] > 0 reports the crossing as s softplus(x / s) of the signed excursion x past the
  true limit (a smooth crossing with gradients just before the limit); 0 the crossing max(x, 0) itself.
  ``remat`` wraps the period in `jax.checkpoint` (reverse mode then stores only the `StepData` of each
  period and episode, five (n,) vectors).
  """
  from envs import plants
  from envs.robots import with_payload

  n_substeps = int(n_substeps)
  if n_substeps < 1:
    raise ValueError(f"n_substeps must be >= 1, got {n_substeps!r}")
  base = plants.dynamic_plant(robot, n_substeps)
  tau_max = robot.torque_limits

  def period(data, qd_cmd, h, params, soft):
    m = with_payload(robot, params.payload)
    data, top, bottom, sat = plants.dynamic_period(m, data, qd_cmd, h, n_substeps=n_substeps,
                                                   torque_limits=tau_max)
    lim = params.limits
    x = jnp.maximum(top - lim.q_max, lim.q_min - bottom)
    hard = jnp.maximum(x, 0.0)
    s = jnp.where(soft > 0, soft, 1.0).astype(x.dtype)
    crossing = jnp.where(soft > 0, s * jax.nn.softplus(x / s), hard)
    return data, crossing, hard > 0, sat

  period_fn = jax.checkpoint(period) if remat else period

  def step(state, qd_cmd, h, params):
    data, crossing, hit, sat = period_fn(state.data, qd_cmd, h, params, soft)
    ev = plants.PlantEvents(hit=hit, crossing=crossing, qd_exec=(data.qpos - state.q) / h, saturated=sat)
    return plants.PlantState(q=data.qpos, qd=data.qvel, data=data), ev

  return plants.Plant(init=base.init, step=step, name=f"dynamic-lean-{n_substeps}")


# -------------------------------------------------------------------------------------------- objective
@dataclasses.dataclass(frozen=True)
class TuneConfig:
  """Static configuration of the episodes' objective (sizes, plant, controller structure)."""

  T: int = 100              # control steps per episode
  n_substeps: int = 5       # physics steps per period (h / n_substeps <= the MJCF timestep, 2 ms)
  tol_px: float = 1.0       # convergence tolerance [px]
  bound: str = "lag"        # "lag": the lag-aware bound (servo model); "paper": the paper's bound
  box: str = "est"          # "est": the tuned a_max box; "torque": the torque-feasible box (qp@torque)
  alpha: float = 1 / 128    # fraction of the batch in the top-k mean of c_worst
  remat: bool = True        # jax.checkpoint around the plant period and the models (not the controller)
  fast_compile: bool = True

  def __post_init__(self):
    if self.bound not in BOUNDS or self.box not in BOXES:
      raise ValueError(f"bound must be one of {BOUNDS} and box one of {BOXES}, got {self.bound!r}, {self.box!r}")
    if self.T < 1 or self.n_substeps < 1 or not 0 < self.alpha <= 1:
      raise ValueError(f"need T >= 1, n_substeps >= 1, 0 < alpha <= 1, got {self.T}, {self.n_substeps}, "
                       f"{self.alpha}")


class Dual(NamedTuple):
  """Augmented-Lagrangian state and references (all traced arrays: changing them does not recompile).

  mu (2,) multipliers of (c_mean, c_worst); rho () penalty; ref (2,) the conservative guess's (mean, top-k)
  worst crossing [rad]; f_ref () the objective's scale; soft () the training crossing's softplus scale [rad]
  (0: the crossing itself)."""

  mu: jax.Array
  rho: jax.Array
  ref: jax.Array
  f_ref: jax.Array
  soft: jax.Array


def make_dual(mu=(0.0, 0.0), rho=10.0, ref=(0.0, 0.0), f_ref=1.0, soft=0.0, dtype=None) -> Dual:
  dt = jnp.result_type(float) if dtype is None else dtype
  a = lambda x: jnp.asarray(x, dt)
  return Dual(mu=a(mu), rho=a(rho), ref=a(ref), f_ref=a(f_ref), soft=a(soft))


class Terms(NamedTuple):
  """Per-episode terms (B,): task (time integral of (e_t / e_0)^2 over steps 0..T [s]) and worst (the
  episode's worst crossing, smoothed as in `Dual.soft` [rad])."""

  task: jax.Array
  worst: jax.Array


class Aux(NamedTuple):
  """What the objective returns besides its value: L (), f (), c (2,), Terms (B,), the runner's Metrics (B,)."""

  L: jax.Array
  f: jax.Array
  c: jax.Array
  terms: Terms
  metrics: Any


def al_penalty(c, mu, rho):
  r"""Augmented-Lagrangian term of inequality constraints c <= 0 (summed):

  .. math:: \psi(c; \mu, \rho) = \mu c + \tfrac{\rho}{2} c^2 \ \text{if}\ \mu + \rho c > 0,
            \ \text{else}\ -\mu^2 / (2 \rho)

  (Rockafellar's form: continuously differentiable, gradient max(0, mu + rho c))."""
  act = mu + rho * c > 0
  return jnp.sum(jnp.where(act, mu * c + 0.5 * rho * c * c, -0.5 * mu * mu / rho))


def al_dual_update(mu, c, eta):
  """Multiplier step mu <- max(0, mu + eta c) (dual ascent on the augmented Lagrangian; eta = rho is the
  classical step after an exact inner minimisation, a smaller eta damps the primal-dual oscillation of
  one adam step per multiplier step)."""
  return jnp.maximum(0.0, mu + eta * c)


def topk_mean(w, alpha: float):
  """Mean of the ceil(alpha B) largest entries of w (B,) (the batch's worst episodes; differentiable)."""
  k = max(1, int(np.ceil(alpha * w.shape[0])))
  return jnp.mean(jax.lax.top_k(w, k)[0])


def batch_terms(terms: Terms, dual: Dual, cfg: TuneConfig):
  """(L, f, c (2,)) of a batch: f the normalised task term, c = (c_mean, c_worst) in mrad
  relative to the references, L = f + psi(c)."""
  f = jnp.mean(terms.task) / dual.f_ref
  c = jnp.stack([jnp.mean(terms.worst) - dual.ref[0], topk_mean(terms.worst, cfg.alpha) - dual.ref[1]]) / X_REF
  return f + al_penalty(c, dual.mu, dual.rho), f, c


def controller_models(robot, cfg: TuneConfig, layout: Layout = LAYOUT):
  """The runner hooks as functions of the parameters: ``limits_fn(theta, limits, state, params)`` (the
  acceleration box: the tuned estimate, or with ``cfg.box == "torque"`` the torque-feasible box of
  `envs.dynamics.torque_limits_model`) and ``servo_fn(theta, state, params)`` (the controller keywords:
  ``decel``, and for ``cfg.bound == "lag"`` the scaled lag matrix, the measured velocity and the disturbance
  estimate, as `envs.dynamics.servo_lag_model` computes them for scale 1)."""
  from envs import dynamics

  torque_model = dynamics.torque_limits_model(robot) if cfg.box == "torque" else None

  def limits_fn(theta, lim, state, params):
    if torque_model is not None:
      return torque_model(lim, state, params)
    a, _, _ = estimates_at(theta, state.q, params.payload, layout)
    a = a.astype(lim.a_max.dtype)
    return lim.replace(a_max=a, a_min=-a)

  def servo_fn(theta, state, params):
    _, d, s = estimates_at(theta, state.q, params.payload, layout)
    out = {} if torque_model is not None else dict(decel=d)  # the torque box brakes with itself
    if cfg.bound == "lag":
      Tm = s[:, None] * dynamics.servo_lag_matrix(robot, state.q, params.payload)
      dd = state.data
      out.update(lag=Tm, qd_meas=state.qd, drift=Tm @ dd.qacc + dd.qvel - dd.ctrl)
    return out

  return limits_fn, servo_fn


def make_episode_fn(scene, cfg: TuneConfig, layout: Layout = LAYOUT):
  """`run(theta, ep, soft) -> (Metrics, None)` of one episode (pure, jittable, vmappable over ep; no trace:
  a per-step trace would nest the runner's scan once more, which costs tracing time)."""
  from envs import runner
  from qpjax.controller import qp_control

  robot = scene.robot
  ck = jax.checkpoint if cfg.remat else (lambda f: f)
  limits_fn, servo_fn = controller_models(robot, cfg, layout)
  # the controller is never rematerialised: its gradient is that of the solver's final face, and a
  # recomputation in the backward pass (another XLA program, other rounding) can flip a decision at a near
  # tie and differentiate a different face (measured: 0.3 % between reverse and forward mode on the
  # near-limit episodes of tests/test_tune.py). Its residuals are small (n x n per period).
  ctrl_ck = lambda lim, q, qd_prev, A, b, h, kw: qp_control(lim, q, qd_prev, A, b, h, **kw)
  limits_ck = ck(limits_fn)
  servo_ck = ck(servo_fn)

  def controller(lim, q, qd_prev, A, b, h, J=None, **kw):
    del J
    return ctrl_ck(lim, q, qd_prev, A, b, h, kw)

  def run(theta, ep, soft):
    plant = lean_dynamic_plant(robot, cfg.n_substeps, soft=soft, remat=cfg.remat)
    return runner.run_episode(scene, controller, ep, T=cfg.T, plant=plant, tol_px=cfg.tol_px, stride=0,
                              limits_model=lambda lim, st, pp: limits_ck(theta, lim, st, pp),
                              servo_model=lambda st, pp: servo_ck(theta, st, pp))

  return run


def episode_terms(scene, ep, metrics) -> Terms:
  """`Terms` of one episode from its metrics: task = mean_sq_err / e_0^2, the mean over steps 0..T of
  (e_t / e_0)^2 with e_0 the initial feature error [px] (the objective multiplies it by h (T + 1))."""
  from envs import ibvs
  d = (ibvs.observe(scene, ep.q0).s - ep.s_star).reshape(-1, 2)
  e0 = jnp.maximum(jnp.max(jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-30)), 1e-6)
  return Terms(task=metrics.mean_sq_err / (e0 * e0), worst=jnp.max(metrics.worst_crossing))


def make_objective(scene, cfg: TuneConfig, layout: Layout = LAYOUT):
  """`objective(theta, episodes, dual) -> (L, Aux)` on a batch (pure): the augmented Lagrangian of
  `batch_terms` with the crossing smoothed by ``dual.soft``."""
  run = make_episode_fn(scene, cfg, layout)

  def objective(theta, episodes, dual: Dual):
    metrics, _ = jax.vmap(lambda ep: run(theta, ep, dual.soft))(episodes)
    terms = jax.vmap(lambda ep, m: episode_terms(scene, ep, m))(episodes, metrics)
    terms = terms._replace(task=terms.task * episodes.h * (cfg.T + 1))
    L, f, c = batch_terms(terms, dual, cfg)
    return L, Aux(L=L, f=f, c=c, terms=terms, metrics=metrics)

  return objective


class Compiled:
  """A jitted function compiled ahead of time on first use per argument shapes, with the compile time, the
  XLA memory analysis and the first-run time recorded in `stats` (a list of dicts)."""

  def __init__(self, fn, name: str, **jit_kw):
    self.jitted = jax.jit(fn, **jit_kw)
    self.name = name
    self.cache: dict = {}
    self.stats: list = []
    self._unrun: dict = {}  # key -> its stats entry: compiled, not run yet

  @staticmethod
  def _key(args):
    return jax.tree_util.tree_structure(args), tuple(str(jax.typeof(x)) for x in jax.tree_util.tree_leaves(args))

  def compile(self, *args) -> None:
    """Lower and compile for these argument shapes now, without running (so that a wall-time budget split
    after it is not eaten by the compile); the first call's run time is recorded when it comes."""
    key = self._key(args)
    if key not in self.cache:
      t0 = time.perf_counter()
      lowered = self.jitted.lower(*args)
      t1 = time.perf_counter()
      self.cache[key] = lowered.compile()
      self.stats.append(dict(name=self.name, lower_s=t1 - t0, compile_s=time.perf_counter() - t1,
                             first_run_s=None, **memory_stats(self.cache[key])))
      self._unrun[key] = self.stats[-1]

  def __call__(self, *args):
    key = self._key(args)
    self.compile(*args)
    st = self._unrun.pop(key, None)
    if st is None:
      return self.cache[key](*args)
    t0 = time.perf_counter()
    out = jax.block_until_ready(self.cache[key](*args))
    st["first_run_s"] = time.perf_counter() - t0
    return out


def memory_stats(exe) -> dict:
  """XLA's memory analysis of a compiled executable [bytes] (peak estimate = arguments + outputs + temporaries
  - aliased), and the device's peak bytes in use so far where the backend reports it."""
  out = {}
  try:
    m = exe.memory_analysis()
    for f in ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "alias_size_in_bytes",
              "generated_code_size_in_bytes"):
      out[f] = int(getattr(m, f, 0) or 0)
    out["peak_estimate_bytes"] = (out["argument_size_in_bytes"] + out["output_size_in_bytes"]
                                  + out["temp_size_in_bytes"] - out["alias_size_in_bytes"])
  except Exception as e:  # noqa: BLE001 -- not every backend reports it
    out["memory_analysis_error"] = repr(e)
  out.update(device_memory())
  return out


def device_memory() -> dict:
  try:
    st = jax.devices()[0].memory_stats() or {}
  except Exception:  # noqa: BLE001
    st = {}
  return {k: int(st[k]) for k in ("peak_bytes_in_use", "bytes_in_use", "bytes_limit") if k in st}


class Functions(NamedTuple):
  """The compiled functions of one controller structure: value(theta, eps, dual) -> (L, Aux);
  grad(theta, eps, dual) -> (L, Aux, dL/dtheta (layout.size,), zero outside the free entries)."""

  value: Compiled
  grad: Compiled | None


def make_functions(scene, cfg: TuneConfig, mode: str | None = "reverse", free=None,
                   layout: Layout = LAYOUT) -> Functions:
  """`Functions` of a structure; ``mode`` "reverse" (jax.value_and_grad), "forward" (jax.jacfwd over the
  ``free`` entries only, default all) or None (no gradient)."""
  obj = make_objective(scene, cfg, layout)
  opts = FAST_COMPILE if cfg.fast_compile else {}
  tag = f"{cfg.bound}/{cfg.box}"
  value = Compiled(obj, f"value[{tag}]", **opts)
  if mode is None:
    return Functions(value, None)
  free = np.arange(layout.size) if free is None else np.asarray(free)
  idx = jnp.asarray(free)

  def sub_obj(x, theta, eps, dual):
    return obj(theta.at[idx].set(x), eps, dual)

  if mode == "reverse":
    vg = jax.value_and_grad(sub_obj, has_aux=True)

    def grad_fn(theta, eps, dual):
      (L, aux), g = vg(theta[idx], theta, eps, dual)
      return L, aux, jnp.zeros_like(theta).at[idx].set(g)
  elif mode == "forward":
    jf = jax.jacfwd(lambda x, th, e, d: (lambda L, aux: (L, (L, aux)))(*sub_obj(x, th, e, d)), has_aux=True)

    def grad_fn(theta, eps, dual):
      g, (L, aux) = jf(theta[idx], theta, eps, dual)
      return L, aux, jnp.zeros_like(theta).at[idx].set(g)
  else:
    raise ValueError(f"mode must be 'reverse', 'forward' or None, got {mode!r}")
  return Functions(value, Compiled(grad_fn, f"grad-{mode}[{tag}]", **opts))


class ValueFromGrad:
  """value(theta, eps, dual) -> (L, Aux) computed by a gradient function (one compile less: on the CPU the
  compile of a second MJX program costs more than evaluating through the gradient)."""

  def __init__(self, grad: Compiled):
    self.grad = grad
    self.stats: list = []

  def __call__(self, theta, eps, dual):
    L, aux, _ = self.grad(theta, eps, dual)
    return L, aux


_FUNCTIONS: dict = {}
_SAMPLERS: dict = {}


@functools.lru_cache(maxsize=None)
def default_scene():
  """The PA10 cube scene (`envs.ibvs.make_ibvs_scene()`), built once per process."""
  from envs import ibvs
  return ibvs.make_ibvs_scene()


def get_functions(cfg: TuneConfig, mode: str | None, free=None, *, value_from_grad: bool = False,
                  scene=None) -> Functions:
  """`make_functions` cached per process (same configuration -> the same compiled functions), for the
  default scene unless ``scene`` is given; ``value_from_grad`` makes value a `ValueFromGrad`."""
  scene = default_scene() if scene is None else scene
  fr = None if free is None else tuple(int(i) for i in np.asarray(free))
  key = (id(scene), cfg, mode, fr, value_from_grad and mode is not None, jax.config.jax_enable_x64)
  if key not in _FUNCTIONS:
    fns = make_functions(scene, cfg, mode, free=free)
    if value_from_grad and fns.grad is not None:
      fns = Functions(ValueFromGrad(fns.grad), fns.grad)
    _FUNCTIONS[key] = fns
  return _FUNCTIONS[key]


def get_sampler(samp: dict, scene=None) -> Compiled:
  """`(key, index (B,)) -> Episode batch` of `envs.sampling` for the overrides ``samp``, cached per process."""
  from envs import sampling
  scene = default_scene() if scene is None else scene
  key = (id(scene), json.dumps(samp, sort_keys=True), jax.config.jax_enable_x64)  # q_home may be a list
  if key not in _SAMPLERS:
    scfg = sampling.make_config(**samp)
    sampling.check_config(scene, scfg)
    _SAMPLERS[key] = Compiled(lambda k, idx: sampling.sample_episodes(scene, scfg, k, idx)[0], "sampler")
  return _SAMPLERS[key]


# ------------------------------------------------------------------------------------------ optimisation
def train_al(grad_fn, batch_fn, theta0, *, steps: int, lr: float, lo, hi, dual: Dual, dual_lr: float = 1.0,
             progress: bool = True, desc: str = "adam", deadline: float | None = None, log=None):
  """Adam on the augmented Lagrangian with dual ascent (the constrained method of this module).

  At step k: episodes = batch_fn(k) (a fresh batch); (L, aux, g) = grad_fn(theta, episodes, dual);
  theta <- clip(adam step, lo, hi); mu <- max(0, mu + dual_lr c) with c = aux.c at the pre-step theta.
  ``deadline`` (time.time() value) stops early. Returns (theta, history list of dicts, final dual)."""
  import optax
  from tqdm import tqdm

  opt = optax.adam(lr)
  th = jnp.asarray(theta0)
  state = opt.init(th)
  hist = []
  bar = tqdm(range(steps), desc=desc, disable=not progress, leave=False)
  for k in bar:
    if deadline is not None and time.time() > deadline:
      break
    t0 = time.perf_counter()
    eps = batch_fn(k)
    jax.block_until_ready(eps)
    t1 = time.perf_counter()
    L, aux, g = grad_fn(th, eps, dual)
    g = jax.block_until_ready(g)
    t2 = time.perf_counter()
    c = np.asarray(aux.c)
    rec = dict(step=k, L=float(L), f=float(aux.f), c_mean=float(c[0]), c_worst=float(c[1]),
               mu=np.asarray(dual.mu).tolist(), grad_norm=float(jnp.linalg.norm(g)), theta=np.asarray(th).tolist(),
               sample_s=t1 - t0, grad_s=t2 - t1, **named(th))
    if log is not None:
      rec.update(log(aux))
    hist.append(rec)
    bar.set_postfix(f=f"{rec['f']:.3f}", c=f"{max(c):+.2f}", mu=f"{max(rec['mu']):.1f}")
    upd, state = opt.update(g, state, th)
    th = jnp.clip(optax.apply_updates(th, upd), lo, hi)
    dual = dual._replace(mu=al_dual_update(dual.mu, jnp.asarray(c, dual.mu.dtype), dual_lr))
  return th, hist, dual


def select_feasible(records) -> int:
  """Index of the best record by the constrained rule used for every baseline search: the lowest f among
  the records with c_mean <= 0 and c_worst <= 0; if none is feasible, the smallest constraint violation."""
  feas = [i for i, r in enumerate(records) if max(r["c_mean"], r["c_worst"]) <= 0]
  if feas:
    return min(feas, key=lambda i: records[i]["f"])
  return min(range(len(records)), key=lambda i: max(records[i]["c_mean"], records[i]["c_worst"]))


def search(value_fn, batch_fn, candidates, dual: Dual, *, progress=True, desc="search", deadline=None):
  """Evaluate candidates[k] (parameter vectors) on batch_fn(k) (the adam steps' batches); records and the
  index of the best (`select_feasible`)."""
  from tqdm import tqdm
  recs = []
  for k, th in enumerate(tqdm(candidates, desc=desc, disable=not progress, leave=False)):
    if deadline is not None and time.time() > deadline and recs:
      break
    _, aux = value_fn(th, batch_fn(k), dual)
    c = np.asarray(aux.c)
    recs.append(dict(k=k, f=float(aux.f), c_mean=float(c[0]), c_worst=float(c[1]),
                     theta=np.asarray(th).tolist(), **named(th)))
  return recs, select_feasible(recs)


def random_candidates(n: int, seed: int, base, heads, layout: Layout = LAYOUT):
  """n random parameter vectors: each tuned head log-uniform per joint (a_max in [0.25, 4] x sheet, decel in
  [0.125, 2] x sheet, lag scale in [0.5, 2]); the other entries as in `base`."""
  rng = np.random.default_rng(seed)
  sl = layout.slices()
  box = dict(a_max=(0.25 * SHEET, 4.0 * SHEET), decel=(0.125 * SHEET, 2.0 * SHEET),
             lag=(0.5 * np.ones(layout.n), 2.0 * np.ones(layout.n)))
  out = []
  for _ in range(n):
    th = np.array(base, float)
    for h in heads:
      lo, hi = box[h]
      th[sl[h]] = rng.uniform(np.log(lo), np.log(hi))
    out.append(jnp.asarray(th))
  return out


def grid_candidates(n: int, lo: float = 0.25, hi: float = 4.0):
  """n log-spaced scalar scales c in [lo, hi]: a_max = decel = c x sheet, lag scale 1; (scales, vectors)."""
  cs = np.geomspace(lo, hi, n) if n > 1 else np.array([1.0])
  return cs.tolist(), [theta_from(float(c)) for c in cs]


# ------------------------------------------------------------------------------------------- evaluation
def evaluate(value_fn, chunks, theta, dual: Dual, alpha: float) -> dict:
  """Held-out summary of one parameter vector over episode chunks (crossings unsmoothed: dual.soft = 0)."""
  dual = dual._replace(soft=jnp.zeros_like(dual.soft))
  ms, ts = [], []
  for eps in chunks:
    _, aux = value_fn(theta, eps, dual)
    ms.append(jax.tree_util.tree_map(np.asarray, aux.metrics))
    ts.append(jax.tree_util.tree_map(np.asarray, aux.terms))
  cat = lambda xs, f: np.concatenate([getattr(x, f) for x in xs])
  ct = cat(ms, "conv_time")
  worst = cat(ms, "worst_crossing").max(axis=-1)
  k = max(1, int(np.ceil(alpha * worst.size)))
  return dict(
      n=int(ct.size), conv_time_mean=float(ct.mean()), conv_time_median=float(np.median(ct)),
      success_rate=float(cat(ms, "success").mean()), converged_rate=float(cat(ms, "converged").mean()),
      episodes_with_crossing=int((worst > 0).sum()), worst_crossing_rad=float(worst.max()),
      mean_worst_crossing_rad=float(worst.mean()), topk_worst_crossing_rad=float(np.sort(worst)[-k:].mean()),
      crossing_sum_rad=float(cat(ms, "crossing_sum").sum()), task=float(cat(ts, "task").mean()),
      saturation_periods=float(cat(ms, "saturation").sum(axis=-1).mean()),
      nonfinite=int((cat(ms, "nonfinite") > 0).sum()),
      _conv_time=ct, _worst=worst)


def paired(a: dict, b: dict) -> tuple[float, float]:
  """Mean convergence-time change of row a vs row b on the same episodes [%] and its 95 % half-width."""
  d = a["_conv_time"] - b["_conv_time"]
  base = b["conv_time_mean"]
  return 100 * d.mean() / base, 100 * 1.96 * d.std(ddof=1) / np.sqrt(d.size) / base if d.size > 1 else 0.0


def table(rows: dict, ref: str) -> str:
  """Markdown table of held-out rows; 'vs ref' is the paired mean change of the convergence time."""
  fmt = lambda v: ", ".join(f"{x:.3g}" for x in v)
  out = [f"| row | a_max [rad/s^2] | decel [rad/s^2] | lag scale | mean conv. time [s] | vs {ref} [95 % CI] | "
         "success | episodes w/ crossing | worst crossing [mrad] | mean worst [mrad] |",
         "|---|---|---|---|---|---|---|---|---|---|"]
  for name, r in rows.items():
    d, hw = paired(r, rows[ref])
    p = r.get("params") or {}
    a = fmt(p["a_max"]) if p.get("a_max") else "-"
    dc = fmt(p["decel"]) if p.get("decel") else "-"
    ls = fmt(p["lag_scale"]) if p.get("lag_scale") else "-"
    if p.get("affine"):
      a += f" (+ W, max abs {p['W_a_absmax']:.2g})"
      dc += f" (+ W, max abs {p['W_d_absmax']:.2g})"
    out.append(f"| {name} | {a} | {dc} | {ls} | {r['conv_time_mean']:.3f} | {d:+.1f} % [±{hw:.1f}] | "
               f"{100 * r['success_rate']:.1f} % | {r['episodes_with_crossing']}/{r['n']} | "
               f"{1e3 * r['worst_crossing_rad']:.2f} | {1e3 * r['mean_worst_crossing_rad']:.3f} |")
  return "\n".join(out)


def _plot(path, runs: dict, rows: dict, ref: str, title: str):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
  for name, run in runs.items():
    h = run["history"]
    if not h:  # a run the --budget-s left no step (its rows still are in the held-out panel)
      continue
    ks = [r["step"] for r in h]
    line, = ax[0].plot(ks, [r["f"] for r in h], "-", label=f"{name}: f")
    ax[0].plot(ks, [max(r["c_mean"], r["c_worst"]) for r in h], ":", color=line.get_color(),
               label=f"{name}: max c (dotted)")
    A = np.array([r["a_max"] for r in h]) / SHEET
    D = np.array([r["decel"] for r in h]) / SHEET
    S = np.array([r["lag_scale"] for r in h])
    for arr, ls in ((A, "-"), (D, "--"), (S, ":")):
      ax[1].plot(ks, np.exp(np.log(arr).mean(axis=1)), ls, color=line.get_color())
  ax[0].axhline(0.0, color="k", lw=0.5)
  ax[0].set_xlabel("adam step (one fresh batch each)")
  ax[0].set_ylabel("f (normalised task) / constraint c [mrad]")
  ax[0].legend(fontsize=7)
  ax[0].grid(alpha=0.3)
  ax[1].set_yscale("log")
  ax[1].set_xlabel("adam step")
  ax[1].set_ylabel("geometric mean over joints: a_max/sheet (-), decel/sheet (--), lag scale (:)")
  ax[1].grid(alpha=0.3)
  for name, r in rows.items():
    ax[2].scatter(r["conv_time_mean"], r["episodes_with_crossing"] / r["n"] * 100, s=18)
    ax[2].annotate(name, (r["conv_time_mean"], r["episodes_with_crossing"] / r["n"] * 100), fontsize=6)
  ax[2].axvline(rows[ref]["conv_time_mean"], color="k", lw=0.5)
  ax[2].set_xlabel("held-out mean convergence time [s]")
  ax[2].set_ylabel("held-out episodes with a crossing [%]")
  ax[2].grid(alpha=0.3)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


# ------------------------------------------------------------------------------------------------- CLI
# Episodes (`envs.sampling` overrides): half of them with a blocking position limit, true accelerations =
# the data sheet (the dynamic plant's real limits are its torques), payload U(0, 10) kg, IBVS gain 12 1/s
# (the regime where the acceleration estimates limit the speed, docs/tune_results.md).
SAMPLING = dict(block_prob=0.5, accel_ratio_min=1.0, accel_ratio_max=1.0, payload_max=10.0, lam=12.0)
PRESETS = {
    # 2 CPU cores: h = 10 ms with 5 substeps (2 ms physics)
    "cpu": dict(batch=8, T=80, substeps=5, steps=6, test=32, starts=["1:0.5:1"], rows="",
                sampling=dict(h_min=0.01, h_max=0.01)),
    # one H100 / H200: the issue's sizes, h U(10, 20) ms with 10 substeps (<= 2 ms physics)
    "gpu": dict(batch=4096, T=200, substeps=10, steps=25, test=32768, starts=["0.5:0.5:1", "1:0.5:1"],
                rows="paper,torque", sampling=dict(h_min=0.01, h_max=0.02)),
}


PROG = "python -m experiments.tune"
_S = _cli.setting


@dataclasses.dataclass(frozen=True)
class TuneCLIConfig:
  """The settings of `python -m experiments.tune` (--help). The sizes left at None come from --preset
  (`PRESETS`); ``sampling`` is `SAMPLING` with the preset's, the config file's and (after `parse_args`) the
  --set overrides merged in."""

  preset: str = _S("cpu", "sizes (a --config file and the flags below override them)", choices=sorted(PRESETS))
  batch: int | None = _S(None, "training episodes per step (fresh every step)")
  T: int | None = _S(None, "control steps per episode")
  substeps: int | None = _S(None, "physics steps per control period")
  steps: int | None = _S(None, "adam steps per start")
  test: int | None = _S(None, "held-out episodes (a multiple of --batch; another PRNG stream)")
  starts: tuple[str, ...] | None = _S(None, "adam starts: a_max = A x sheet, decel = D x sheet, lag scale L",
                                      metavar="A:D:L")
  model: tuple[str, ...] = _S(("const",), "const: per-joint constants; affine: a_max and decel affine in "
                              "(payload, q) (each start is run for each model)", choices=MODELS)
  heads: str = _S(",".join(HEADS), "tuned estimates, comma separated, of " + ",".join(HEADS), sep=",",
                  choices=HEADS)
  mode: str = _S("auto", "gradient mode (auto: reverse; forward = jax.jacfwd over the tuned entries)",
                 choices=("auto", "reverse", "forward"))
  value_fn: str = _S("auto", "evaluations (searches, held-out) through the gradient function (one compile less) "
                     "or a value function of their own (auto: grad on the CPU, own on GPU)",
                     choices=("auto", "grad", "own"))
  lr: float = _S(0.05, "adam learning rate (log-parameters)")
  rho: float = _S(10.0, "augmented-Lagrangian penalty rho")
  dual_lr: float = _S(1.0, "multiplier step: mu <- max(0, mu + dual_lr c)")
  soft: float = _S(2e-4, "softplus scale of the training crossing [rad] (0: off)")
  alpha: float = _S(1 / 128, "top fraction of the batch in c_worst")
  search: int | None = _S(None, "random-search candidates and grid points, each on one batch of the adam runs' "
                          "stream (default: the adam steps done over all runs, i.e. the same episode budget)")
  rows: str | None = _S(None, "extra held-out baselines, comma separated: paper (conservative and data sheet with "
                        "the paper's bound), torque (qp@torque+lag), torque-paper (qp@torque); '' for none "
                        "(preset: cpu '', gpu paper,torque); each is one more compile", sep=",",
                        choices=("paper", "torque", "torque-paper"))
  set: tuple[str, ...] = _S((), "envs.sampling overrides", nargs="*", metavar="FIELD=VALUE", config=False)
  sampling: dict = _S(default_factory=lambda: dict(SAMPLING), check=_cli.check_sampling,
                      help="envs.sampling overrides (config files and presets; --set overrides them)")
  seed: int = _S(0, "PRNG seed of the episodes, the initial search candidates and the grid order")
  float32: bool = _S(False, "single precision (default float64)")
  fast_compile: str = _S("auto", "XLA fast-compile options (auto: on for the CPU, off on GPU)",
                         choices=("auto", "on", "off"))
  remat: bool = _S(True, "jax.checkpoint around the plant period and the models (--no-remat: none, reverse "
                   "mode stores every period)")
  budget_s: float | None = _S(None, "wall-time budget [s] from the start (compile included) for training and "
                              "searches; the held-out evaluation runs after it")
  phase: str = _S("all", "all; train (calibration, adam runs, searches -> train.json in the output folder, then "
                  "exit); heldout (the held-out rows of the train.json there; same training arguments)",
                  choices=("all", "train", "heldout"))
  bench: bool = _S(False, "only measure: compile time, memory, gradient step time (and --check-grad); bench.json")
  bench_steps: int = _S(3, "with --bench: timed gradient steps")
  bench_forward: bool = _S(False, "with --bench: also compile and time forward mode")
  check_grad: bool = _S(False, "with --bench: reverse mode vs forward mode (jvp) vs central differences on the "
                        "batch")
  cache_dir: str = _S("results/.jax_cache", "JAX persistent compilation cache folder ('' for none): a second run "
                      "skips the XLA compiles")
  out: str = _S("results/tune_run", "output folder (JSON, table, npz, figure)")
  docs: str | None = _S(None, "write to results/tune/NAME/ and docs/figures/tune_NAME.png (tracked files) instead",
                        metavar="NAME")
  quiet: bool = _S(False, "no progress output")


CLI = _cli.Program(TuneCLIConfig, PROG, __doc__.split("\n\n")[0], preset_field="preset", presets=PRESETS)


def build_parser():
  """The argparse parser generated from the settings dataclass (`_cli.Program`)."""
  return CLI.parser()


def parse_args(argv=None):
  """(settings, heads, mode, fast_compile, value_from_grad): the `TuneCLIConfig` resolved (defaults < --preset
  < --config < flags; --set folded into ``sampling``) and the choices that depend on the backend.

  Raises:
    SystemExit(2): a malformed flag. QpjaxError: a bad --config file, --set item or value, naming it.
  """
  r = CLI.parse(argv)
  a = r.settings
  a = dataclasses.replace(a, set=(), sampling={**a.sampling, **_cli.parse_assignments(a.set, _cli.sampling_types())})
  r.at_least(batch=1, T=1, substeps=1, steps=0, test=1, search=0, bench_steps=1)
  if a.test % a.batch:
    raise QpjaxError(f"{r.where('test')} ({a.test}) must be a positive multiple of --batch ({a.batch})")
  if not 0 < a.alpha <= 1:
    raise QpjaxError(f"{r.where('alpha')} must be in (0, 1], got {a.alpha}")
  heads = tuple(x for x in a.heads.split(",") if x)
  if not heads:
    raise QpjaxError(f"{r.where('heads')}: no estimate given; choose among {list(HEADS)}")
  for s in a.starts:
    try:
      parse_start(s)
    except ValueError as e:
      raise QpjaxError(f"{r.where('starts')}: {e}") from None
  gpu = jax.default_backend() != "cpu"
  mode = "reverse" if a.mode == "auto" else a.mode
  fast = (not gpu) if a.fast_compile == "auto" else a.fast_compile == "on"
  vfg = (not gpu) if a.value_fn == "auto" else a.value_fn == "grad"
  return a, heads, mode, fast, vfg


def _train(a, cfg, heads, models, fns, value_fn, batch_fn, sampler, k_calib, dual, cons, lo, hi, t_start, say):
  """Calibration, the adam runs and the searches: (ref, dual, runs, searches)."""
  B = a.batch
  t0 = time.time()
  calib = sampler(k_calib, jnp.arange(B))
  _, aux = value_fn(cons, calib, dual)
  w = np.asarray(aux.terms.worst)
  ref = (float(w.mean()), float(topk_mean(jnp.asarray(w), cfg.alpha)))
  dual = dual._replace(ref=jnp.asarray(ref, dual.ref.dtype),
                       f_ref=jnp.asarray(float(np.mean(aux.terms.task)), dual.f_ref.dtype))
  say(f"calibration ({time.time() - t0:.0f} s incl. compile): refs mean/top-k worst {ref[0]:.2e}/{ref[1]:.2e} "
      f"rad, f_ref {float(dual.f_ref):.4f} s")
  # --budget-s: training and searches end by t_start + budget (compile included); the adam runs share 3/4
  # of what is left when training starts, equally; the searches the rest (their candidate count is the
  # number of adam steps done, so they keep the same episode budget unless their own time runs out)
  deadline = None if a.budget_s is None else t_start + a.budget_s
  if deadline is not None and a.starts:  # compile the gradient programs first: the split below is of run time
    ep0 = batch_fn(0)
    for m in models:
      fns[m].grad.compile(jnp.asarray(theta_from(*parse_start(a.starts[0]))), ep0, dual)
    say(f"gradient programs compiled ({time.time() - t0:.0f} s since calibration started)")
  train_end = None if deadline is None else time.time() + 0.75 * max(deadline - time.time(), 0.0)
  runs = {}
  plan = [(m, s) for m in models for s in a.starts]
  for i, (m, s) in enumerate(plan):
    A, D, Ls = parse_start(s)
    name = f"{m} {s}"
    th0 = theta_from(A, D, Ls)
    t0 = time.time()
    run_end = None if train_end is None else t0 + max(train_end - t0, 0.0) / (len(plan) - i)
    th, hist, dual_end = train_al(fns[m].grad, batch_fn, th0, steps=a.steps, lr=a.lr, lo=lo, hi=hi, dual=dual,
                                  dual_lr=a.dual_lr, progress=not a.quiet, desc=f"adam {name}",
                                  deadline=run_end)
    runs[name] = dict(model=m, start=s, theta0=th0, theta=th, history=hist, seconds=time.time() - t0,
                      mu_final=np.asarray(dual_end.mu).tolist())
    if hist:
      say(f"adam {name}: {len(hist)} steps, {time.time() - t0:.0f} s, f {hist[0]['f']:.3f} -> "
          f"{hist[-1]['f']:.3f}, max c {max(hist[-1]['c_mean'], hist[-1]['c_worst']):+.2f}, "
          f"mu {runs[name]['mu_final']}")
  done_steps = sum(len(r["history"]) for r in runs.values())
  n_search = a.search if a.search is not None else done_steps
  searches = {}
  if n_search > 0:
    half = lambda: None if deadline is None else time.time() + 0.5 * max(deadline - time.time(), 0.0)
    t0 = time.time()
    rs = random_candidates(n_search, a.seed + 7, cons, list(heads))
    recs, best = search(value_fn, batch_fn, rs, dual, progress=not a.quiet, desc="random search",
                        deadline=half())
    searches["random search"] = dict(records=recs, best=best, seconds=time.time() - t0)
    t0 = time.time()
    scales, gc = grid_candidates(n_search)
    order = np.random.default_rng(a.seed + 11).permutation(len(gc))  # a cut-short grid still spans the range
    recs, best = search(value_fn, batch_fn, [gc[i] for i in order], dual, progress=not a.quiet, desc="grid",
                        deadline=deadline)
    for r, i in zip(recs, order):
      r["scale"] = scales[i]
    searches["grid"] = dict(records=recs, best=best, seconds=time.time() - t0)

  return ref, dual, runs, searches


_TRAIN_KEYS = ("preset", "batch", "T", "substeps", "steps", "starts", "model", "heads", "mode", "lr", "rho",
               "dual_lr", "soft", "alpha", "search", "seed", "float32", "budget_s")


def _save_training(path, a, samp, heads, models, ref, dual, runs, searches, timing):
  """train.json: what `--phase heldout` needs (and the record of the training phase)."""
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  js = dict(args={k: getattr(a, k) for k in _TRAIN_KEYS}, sampling=samp, heads=list(heads), models=models,
            calibration=dict(ref_rad=list(ref), f_ref=float(dual.f_ref)), timing=timing,
            runs={k: dict(r, theta0=np.asarray(r["theta0"]).tolist(), theta=np.asarray(r["theta"]).tolist())
                  for k, r in runs.items()}, searches=searches)
  with open(path, "w") as f:
    json.dump(js, f, indent=1)


def _load_training(path, a, samp, heads, models, dual):
  """Reads train.json of an earlier `--phase train` with the same training arguments (else QpjaxError)."""
  if not os.path.exists(path):
    raise QpjaxError(f"--phase heldout: no {path} (run --phase train with the same --out/--docs first)")
  with open(path) as f:
    js = json.load(f)
  now = dict(args={k: getattr(a, k) for k in _TRAIN_KEYS}, sampling=samp, heads=list(heads), models=models)
  now = json.loads(json.dumps(now))  # tuples -> lists, as stored
  diff = [k for k in now["args"] if js["args"].get(k) != now["args"][k]]
  diff += [k for k in ("sampling", "heads", "models") if js[k] != now[k]]
  if diff:
    raise QpjaxError(f"--phase heldout: {path} was trained with other {diff}: "
                     + ", ".join(f"{k}={js['args'].get(k, js.get(k))!r}" for k in diff))
  ref = tuple(js["calibration"]["ref_rad"])
  dual = dual._replace(ref=jnp.asarray(ref, dual.ref.dtype),
                       f_ref=jnp.asarray(js["calibration"]["f_ref"], dual.f_ref.dtype))
  dt = jnp.float32 if a.float32 else jnp.float64
  runs = {k: dict(r, theta0=jnp.asarray(r["theta0"], dt), theta=jnp.asarray(r["theta"], dt))
          for k, r in js["runs"].items()}
  return ref, dual, runs, js["searches"], js["timing"]


def get_jvp(cfg: TuneConfig, scene=None) -> Compiled:
  """Forward mode along one direction, `(theta, v, eps, dual) -> (L, dL/dtheta . v)`, cached per process."""
  scene = default_scene() if scene is None else scene
  key = (id(scene), cfg, "jvp", jax.config.jax_enable_x64)
  if key not in _FUNCTIONS:
    obj = make_objective(scene, cfg)
    opts = FAST_COMPILE if cfg.fast_compile else {}
    _FUNCTIONS[key] = Compiled(lambda th, v, e, d: jax.jvp(lambda t: obj(t, e, d)[0], (th,), (v,)),
                               f"jvp[{cfg.bound}/{cfg.box}]", **opts)
  return _FUNCTIONS[key]


def check_gradients(grad_fn, jvp_fn, eps, theta, dual, free, n_dirs: int = 3, h: float | None = None,
                    seed: int = 0) -> list:
  """Reverse mode (g . v) vs forward mode (jvp) vs central differences of the value (through ``grad_fn``, no
  further compile) along ``n_dirs`` random directions v in the ``free`` entries: list of dicts."""
  _, _, g = grad_fn(theta, eps, dual)
  h = (1e-5 if theta.dtype == jnp.float64 else 3e-3) if h is None else h
  rng = np.random.default_rng(seed)
  out = []
  for _ in range(n_dirs):
    v = np.zeros(theta.shape)
    v[np.asarray(free)] = rng.normal(size=len(free))
    v = jnp.asarray(v, theta.dtype)
    _, tan = jvp_fn(theta, v, eps, dual)
    fd = (grad_fn(theta + h * v, eps, dual)[0] - grad_fn(theta - h * v, eps, dual)[0]) / (2 * h)
    out.append(dict(reverse=float(jnp.dot(g, v)), forward=float(tan), central=float(fd)))
  return out


def _main(argv=None):
  a, heads, mode, fast, vfg = parse_args(argv)
  samp = a.sampling
  jax.config.update("jax_enable_x64", not a.float32)
  if a.cache_dir:
    os.makedirs(a.cache_dir, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", a.cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

  t_start = time.time()
  say = (lambda *x: None) if a.quiet else (lambda *x: print(*x, flush=True))
  scene = default_scene()
  B = a.batch
  sampler = get_sampler(samp, scene)
  root = jax.random.PRNGKey(a.seed)
  k_train, k_calib, k_test = (jax.random.fold_in(root, i) for i in range(3))  # disjoint streams
  batch_fn = lambda k: sampler(k_train, k * B + jnp.arange(B))
  cfg = TuneConfig(T=a.T, n_substeps=a.substeps, alpha=a.alpha, remat=a.remat, fast_compile=fast)
  models = list(dict.fromkeys(a.model))
  frees = {m: LAYOUT.free(heads, m) for m in models}
  fns = {m: get_functions(cfg, mode, frees[m], value_from_grad=vfg, scene=scene) for m in models}
  value_fn = fns[models[0]].value  # one value function for every model (W = 0 is the constant model)
  dual = make_dual(rho=a.rho, soft=a.soft)
  cons = theta_from(CONSERVATIVE)
  lo, hi = bounds_lo_hi()
  info = dict(backend=jax.default_backend(), device=str(jax.devices()[0].device_kind), cpu_count=os.cpu_count(),
              dtype="float32" if a.float32 else "float64", mode=mode, fast_compile=fast, remat=cfg.remat,
              value_from_grad=vfg, jax=jax.__version__)
  say(f"tune: {info}; B={B}, T={cfg.T}, substeps={cfg.n_substeps}, heads={heads}, models={models}")

  if a.bench:
    return _bench(a, scene, cfg, fns[models[0]], batch_fn, cons, dual, frees[models[0]], info, t_start, say,
                  sampler)

  out_dir, fig = a.out, os.path.join(a.out, "tune_curve.png")
  if a.docs:
    out_dir, fig = os.path.join("results", "tune", a.docs), os.path.join("docs", "figures", f"tune_{a.docs}.png")
  train_file = os.path.join(out_dir, "train.json")
  if a.phase == "heldout":
    ref, dual, runs, searches, train_timing = _load_training(train_file, a, samp, heads, models, dual)
    say(f"training from {train_file}: {len(runs)} adam runs, searches {sorted(searches)}")
  else:
    ref, dual, runs, searches = _train(a, cfg, heads, models, fns, value_fn, batch_fn, sampler, k_calib, dual,
                                       cons, lo, hi, t_start, say)
    train_timing = dict(total_s=time.time() - t_start, **info)
    _save_training(train_file, a, samp, heads, models, ref, dual, runs, searches, train_timing)
    say(f"wrote {train_file}")
    if a.phase == "train":
      return dict(runs=runs, searches=searches)
  done_steps = sum(len(r["history"]) for r in runs.values())

  # held-out rows
  t0 = time.time()
  test = [sampler(k_test, i + jnp.arange(B)) for i in range(0, a.test, B)]
  row_specs = [("conservative (lag-aware)", "lag/est", cons), ("data sheet (lag-aware)", "lag/est", theta_from(1.0))]
  extra = [x for x in a.rows.split(",") if x]
  other = {}
  if "paper" in extra:
    other["paper/est"] = get_functions(dataclasses.replace(cfg, bound="paper"), None, scene=scene).value
    row_specs += [("conservative (paper bound)", "paper/est", cons), ("data sheet (paper bound)", "paper/est",
                                                                      theta_from(1.0))]
  if "torque" in extra:
    other["lag/torque"] = get_functions(dataclasses.replace(cfg, box="torque"), None, scene=scene).value
    row_specs.append(("torque box, lag-aware (qp@torque+lag)", "lag/torque", cons))
  if "torque-paper" in extra:
    other["paper/torque"] = get_functions(dataclasses.replace(cfg, box="torque", bound="paper"), None,
                                          scene=scene).value
    row_specs.append(("torque box, paper bound (qp@torque)", "paper/torque", cons))

  for sname, srch in searches.items():
    r = srch["records"][srch["best"]]
    label = f"grid best (c = {r['scale']:.3g})" if sname == "grid" else "random search best"
    row_specs.append((label, "lag/est", jnp.asarray(r["theta"])))
  for name, r in runs.items():
    row_specs += [(f"start {name}", "lag/est", r["theta0"]), (f"tuned {name}", "lag/est", r["theta"])]
  vfs = {"lag/est": value_fn, **other}
  rows = {}
  from tqdm import tqdm
  for label, spec, th in tqdm(row_specs, desc="held-out", disable=a.quiet, leave=False):
    rows[label] = evaluate(vfs[spec], test, th, dual, cfg.alpha)
    rows[label]["params"] = None if spec.endswith("/torque") else dict(named(th), affine=bool(
        np.abs(np.asarray(th)[3 * N_JOINTS:]).max() > 0))
    rows[label]["spec"] = spec
  t_eval = time.time() - t0
  ref_row = "conservative (lag-aware)"
  tab = table(rows, ref_row)
  credit = []
  for name in runs:
    tuned, start = rows[f"tuned {name}"], rows[f"start {name}"]
    d, hw = paired(tuned, start)
    credit.append(dict(run=name, tuned_vs_start_pct=d, ci95_pct=hw,
                       crossing_episodes_start=start["episodes_with_crossing"],
                       crossing_episodes_tuned=tuned["episodes_with_crossing"]))

  compiled = [st for f in [*(x for fn in fns.values() for x in fn), *other.values(), sampler] if f is not None
              for st in f.stats]
  grad_steps = [r["grad_s"] for run in runs.values() for r in run["history"][1:]]
  timing = dict(total_s=time.time() - t_start, eval_s=t_eval, compiled=compiled,
                grad_step_s_median=float(np.median(grad_steps)) if grad_steps else None,
                train_s={k: r["seconds"] for k, r in runs.items()},
                search_s={k: s["seconds"] for k, s in searches.items()}, phase=a.phase,
                training_phase=train_timing, **info)
  os.makedirs(out_dir, exist_ok=True)
  os.makedirs(os.path.dirname(fig), exist_ok=True)
  clean = lambda r: {k: v for k, v in r.items() if not k.startswith("_")}
  js = dict(args=_cli.to_json(a), sampling=samp, config=dataclasses.asdict(cfg), heads=heads, models=models,
            calibration=dict(ref_rad=ref, f_ref=float(dual.f_ref)), timing=timing,
            runs={k: dict(model=r["model"], start=r["start"], theta0=np.asarray(r["theta0"]).tolist(),
                          theta=np.asarray(r["theta"]).tolist(), history=r["history"], mu_final=r["mu_final"])
                  for k, r in runs.items()},
            searches=searches, heldout={k: clean(r) for k, r in rows.items()}, reference=ref_row, credit=credit,
            budget=dict(adam_steps={k: len(r["history"]) for k, r in runs.items()}, adam_episodes=done_steps * B,
                        search_candidates={k: len(v["records"]) for k, v in searches.items()}, batch=B,
                        heldout_episodes=a.test))
  with open(os.path.join(out_dir, "tune.json"), "w") as f:
    json.dump(js, f, indent=1)
  with open(os.path.join(out_dir, "table.md"), "w") as f:
    f.write(tab + "\n")
  np.savez_compressed(os.path.join(out_dir, "heldout_episodes.npz"),
                      **{f"{k}__conv_time": r["_conv_time"] for k, r in rows.items()},
                      **{f"{k}__worst": r["_worst"] for k, r in rows.items()})
  _plot(fig, runs, rows, ref_row, f"tuning ({mode} mode, {info['device']}): B={B} per step, T={cfg.T}, "
        f"{cfg.n_substeps} substeps, held-out {a.test}")
  say(tab)
  for c in credit:
    say(f"gradient's contribution ({c['run']}): tuned vs its start {c['tuned_vs_start_pct']:+.1f} % "
        f"[±{c['ci95_pct']:.1f}], crossing episodes {c['crossing_episodes_start']} -> {c['crossing_episodes_tuned']}")
  say(json.dumps({k: v for k, v in timing.items() if k != "compiled"}))
  say(f"wrote {out_dir}/tune.json, table.md, heldout_episodes.npz and {fig}")
  return js


def _bench(a, scene, cfg, fn: Functions, batch_fn, theta, dual, free, info, t_start, say, sampler):
  """--bench: compile the gradient (and the value), time gradient steps on fresh batches, optionally check
  the gradients; writes bench.json to --out."""
  out = dict(info=info, args=_cli.to_json(a), batch=a.batch, T=cfg.T, substeps=cfg.n_substeps)
  eps = batch_fn(0)
  jax.block_until_ready(eps)
  fns = [sampler, fn.grad, fn.value]
  L, aux, g = fn.grad(theta, eps, dual)
  say(f"grad compiled: {fn.grad.stats[-1]}")
  times = []
  for k in range(1, a.bench_steps + 1):
    t0 = time.perf_counter()
    e = jax.block_until_ready(batch_fn(k))
    t1 = time.perf_counter()
    jax.block_until_ready(fn.grad(theta, e, dual))
    t2 = time.perf_counter()
    times.append(dict(sample_s=t1 - t0, grad_s=t2 - t1))
    say(f"step {k}: sample {t1 - t0:.3f} s, gradient {t2 - t1:.3f} s")
  out["grad_steps"] = times
  jax.block_until_ready(fn.value(theta, eps, dual))
  t0 = time.perf_counter()
  jax.block_until_ready(fn.value(theta, batch_fn(1), dual))
  out["value_s"] = time.perf_counter() - t0
  if a.bench_forward:
    fwd = get_functions(cfg, "forward", free, scene=scene).grad
    fwd(theta, eps, dual)
    t0 = time.perf_counter()
    jax.block_until_ready(fwd(theta, batch_fn(1), dual))
    out["forward_grad_s"] = time.perf_counter() - t0
    fns.append(fwd)
  if a.check_grad:
    jvp = get_jvp(cfg, scene)
    out["gradient_check"] = check_gradients(fn.grad, jvp, eps, theta, dual, free)
    fns.append(jvp)
    say(f"gradient check on the batch: {out['gradient_check']}")
  out["compiled"] = [st for f in fns for st in f.stats]
  out["device_memory"] = device_memory()
  out["total_s"] = time.time() - t_start
  os.makedirs(a.out, exist_ok=True)
  with open(os.path.join(a.out, "bench.json"), "w") as f:
    json.dump(out, f, indent=1)
  say(json.dumps({k: v for k, v in out.items() if k not in ("args",)}, indent=1))
  return out


def main(argv=None):
  """The command line: the run's dict as written to tune.json (bench.json with --bench; the training with --phase
  train); bad input ends in one line `python -m experiments.tune: error: ...` and SystemExit(2)."""
  return _cli.guarded(_main, PROG, argv, raise_exit=True)


if __name__ == "__main__":
  main()
