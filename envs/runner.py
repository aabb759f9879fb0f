"""Batched IBVS episode runner: B episodes x T control steps under jit + vmap + lax.scan (SPEC section 9).

Any controller with the shared signature (DESIGN.md)

    qd, info = controller(limits, q, qd_prev, A, b, h, J=J)      # info.fallback: () bool

runs the cube scene (`envs.ibvs`) on a plant (`envs.plants`). One control step, inside the scan body:

1. the camera sees the true features s(q) (true focal length f) and depths Z;
2. measurement: s_meas = s + noise_std * N(0, 1) (one PRNG key per episode, split every step);
   with `latency` on, the controller gets the previous step's measurement (the first step: the current);
3. the task uses the controller's models: f_est = f * focal_scale, Z_est = Z * depth_scale;
   A = L_s(s_meas, Z_est, f_est) V J, b = -lam (s_meas - s*)   (SPEC section 5);
4. qd = controller(limits_est, q, qd_prev_cmd, A, b, h, J=J, **servo), where limits_est is the episode's
   estimate `ep.limits`, or, with a `limits_model`, `limits_model(ep.limits, plant_state, plant_params)`
   evaluated at the current state (e.g. configuration-dependent acceleration limits,
   `envs.dynamics.torque_limits_model`), and `servo` is empty or, with a `servo_model`, the keywords
   `servo_model(plant_state, plant_params)` returns (e.g. the lag-aware bound's ``lag`` and ``qd_meas``,
   `envs.dynamics.servo_lag_model`; only controllers that take them, i.e. `qpjax.qp_control`);
5. the plant executes qd for h seconds against the TRUE limits.

Every per-episode quantity is a traced leaf of `Episode` (vmappable, differentiable where it makes
sense, e.g. `limits.a_max` for tuning). Static: T, the tolerance, the trace stride, the plant and the
controller.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import ibvs
from envs.plants import Plant, PlantParams, kinematic_plant
from qpjax import servo
from qpjax.errors import QpjaxError
from qpjax.limits import JointLimits
from qpjax.numerics import all_finite, match_varying, safe_div


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Episode:
  """One episode's configuration (all traced; stack with `stack_episodes` for a batch).

  Attributes:
    q0: (n,) start configuration [rad].
    s_star: (m,) target features [px].
    limits: the controller's `JointLimits` (its estimates; a_max is what tuning adjusts).
    true_limits: the robot's TRUE `JointLimits` (plant clipping, hard stops, violation reference).
    focal_scale: () f_est / f (camera intrinsics error; 1 = exact).
    depth_scale: () Z_est / Z (depth-estimate error factor; 1 = true depth).
    noise_std: () feature noise standard deviation [px].
    latency: () float, 1.0 = the controller sees features one step late, 0.0 = no latency.
    payload: () payload at the flange [kg] (dynamic plant).
    h: () control period [s].
    lam: () IBVS gain [1/s].
    key: (2,) uint32 PRNG key.
  """

  q0: jax.Array
  s_star: jax.Array
  limits: JointLimits
  true_limits: JointLimits
  focal_scale: jax.Array
  depth_scale: jax.Array
  noise_std: jax.Array
  latency: jax.Array
  payload: jax.Array
  h: jax.Array
  lam: jax.Array
  key: jax.Array


class Metrics(NamedTuple):
  """Per-episode metrics (SPEC section 9); batched runs add a leading (B,) axis.

  Attributes:
    success: () bool, final feature error < tol_px.
    converged: () bool, the error went below tol_px at some step 0..T.
    conv_step: () int32, first step t in 0..T with error < tol_px; T + 1 if never.
    conv_time: () conv_step * h [s] (finite; (T + 1) h if never).
    final_err: () final feature error [px] (max over points of the pixel distance to the target).
    mean_sq_err: () mean over steps 0..T of the squared error [px^2] (a smooth objective for tuning).
    limit_hits: (n,) int32, steps at which the plant reported the joint at/over a TRUE position limit.
    worst_crossing: (n,) largest crossing of the true position limits [rad] (see `PlantEvents.crossing`).
    crossing_sum: () sum of crossings over steps and joints [rad] (smooth penalty for tuning).
    vel_violation: (n,) max over steps of |qd_cmd| - v_max_true, >= 0 [rad/s].
    acc_violation: (n,) max over steps of the commanded acceleration (qd_cmd - qd_cmd_prev) / h beyond the
      true [a_min, a_max], >= 0 [rad/s^2] (the first step counts from qd_prev = 0).
    line_dev_max: (k,) max over steps of each point's image distance from the straight segment
      start -> target [px]; line_dev_mean: (k,) its mean over steps 0..T.
    out_of_image: () int32, steps (0..T) with a point outside the image or behind the camera.
    nonfinite: () int32, steps with a non-finite command, feature or position.
    fallbacks: () int32, steps at which the controller reported `info.fallback`.
    track_error: (n,) max over steps of |qd_real - qd_cmd| [rad/s]: the realised velocity at the end of the
      period vs the command (kinematic plant: the clipping by the true limits and stops; dynamic plant:
      the servo's lag and torque saturation).
    saturation: (n,) int32, periods in which the plant reported the joint's actuator saturated
      (`PlantEvents.saturated`: dynamic plant -- the total torque at its limit in some physics substep).
    clearance: () the smallest signed distance [m] of the run's ``clearance_model`` over steps 0..T (the
      observation at every period's start and the final one) and its pairs; < 0 = penetration; +inf without
      a model.
  """

  success: jax.Array
  converged: jax.Array
  conv_step: jax.Array
  conv_time: jax.Array
  final_err: jax.Array
  mean_sq_err: jax.Array
  limit_hits: jax.Array
  worst_crossing: jax.Array
  crossing_sum: jax.Array
  vel_violation: jax.Array
  acc_violation: jax.Array
  line_dev_max: jax.Array
  line_dev_mean: jax.Array
  out_of_image: jax.Array
  nonfinite: jax.Array
  fallbacks: jax.Array
  track_error: jax.Array
  saturation: jax.Array
  clearance: jax.Array


class Trace(NamedTuple):
  """Per-step traces subsampled by `stride`: (T // stride, ...) each, recorded at steps 0, stride, ...

  q (n,) positions before the step, qd (n,) command, s (m,) true features, err () [px].
  """

  q: jax.Array
  qd: jax.Array
  s: jax.Array
  err: jax.Array


def make_episode(scene: ibvs.IbvsScene, q0, *, s_star=None, q_target=None, limits: JointLimits | None = None,
                 true_limits: JointLimits | None = None, focal_scale=1.0, depth_scale=1.0, noise_std=0.0,
                 latency=False, payload=0.0, h=0.01, lam=None, seed: int = 0) -> Episode:
  """Build and validate one `Episode` (host side).

  Give the target either as features `s_star` (m,) [px] or as a configuration `q_target` (n,).
  Controller and true limits default to the robot's data-sheet limits.

  Raises:
    QpjaxError: camera behind the target at q0 / q_target (Z <= 0), non-positive h, limits whose shapes
      do not match the robot, scale factors <= 0, negative noise or payload, no target or two targets.
  """
  robot = scene.robot
  limits = robot.limits if limits is None else limits
  true_limits = robot.limits if true_limits is None else true_limits
  ibvs.validate(scene, q0, h=h, limits=limits, name="q0")
  ibvs.validate(scene, q0, limits=true_limits, name="q0")
  if (s_star is None) == (q_target is None):
    raise QpjaxError("make_episode: give exactly one of s_star and q_target")
  if s_star is None:
    s_star = ibvs.target_features(scene, q_target)
  s_star = np.asarray(s_star, float)
  if s_star.shape != (scene.m,):
    raise QpjaxError(f"make_episode: s_star must have shape ({scene.m},), got {s_star.shape}")
  for name, val in (("focal_scale", focal_scale), ("depth_scale", depth_scale)):
    if not np.isfinite(val) or val <= 0:
      raise QpjaxError(f"make_episode: {name} must be positive, got {val!r}")
  for name, val in (("noise_std", noise_std), ("payload", payload)):
    if not np.isfinite(val) or val < 0:
      raise QpjaxError(f"make_episode: {name} must be >= 0, got {val!r}")
  lam = scene.lam if lam is None else lam
  f = lambda x: jnp.asarray(x, dtype=float)
  return Episode(q0=f(q0), s_star=f(s_star), limits=limits, true_limits=true_limits,
                 focal_scale=f(focal_scale), depth_scale=f(depth_scale), noise_std=f(noise_std),
                 latency=f(1.0 if latency else 0.0), payload=f(payload), h=f(h), lam=f(lam),
                 key=jax.random.PRNGKey(seed))


def stack_episodes(episodes) -> Episode:
  """Stack a list of `Episode`s into one batched `Episode` (leading axis B)."""
  eps = list(episodes)
  if not eps:
    raise QpjaxError("stack_episodes: empty list")
  return jax.tree.map(lambda *x: jnp.stack(x), *eps)


def episode_at(batch: Episode, i: int) -> Episode:
  """Episode i of a batched `Episode` (for running it alone)."""
  return jax.tree.map(lambda x: x[i], batch)


def _feature_error(s, s_star):
  d = (s - s_star).reshape(-1, 2)
  return jnp.max(jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-30))


def _segment_distance(p, a, b):
  """(k,) distance of points p (k, 2) from the segments a -> b (k, 2)."""
  ab = b - a
  t = jnp.clip(safe_div(jnp.sum((p - a) * ab, -1), jnp.sum(ab * ab, -1)), 0.0, 1.0)
  r = p - a - t[:, None] * ab
  return jnp.sqrt(jnp.sum(r * r, -1) + 1e-30)


LimitsModel = Callable[[JointLimits, Any, PlantParams], JointLimits]
ServoModel = Callable[[Any, PlantParams], dict]
RowsModel = Callable[..., tuple]  # (scene, obs, s_used, A, h, qd_prev) -> (G, g); see `run_episode`
ClearanceModel = Callable[[Any], jax.Array]  # obs -> signed distances (p,) [m]; see `run_episode`


def stack_rows(*models: Callable) -> Callable:
  r"""One rows model from several (e.g. `envs.fov.fov_model()` and `envs.distance.distance_model(...)`): their
  rows stacked, G = [G_1; G_2; ...], g = [g_1; g_2; ...].

  Raises:
    QpjaxError: no model, or one that is not callable.
  """
  if not models or not all(callable(m) for m in models):
    raise QpjaxError(f"stack_rows: give one or more rows models (callables), got {models!r}")

  def stacked(scene, obs, s_used, A, h, qd_prev):
    rows = [m(scene, obs, s_used, A, h, qd_prev) for m in models]
    return jnp.concatenate([G for G, _ in rows]), jnp.concatenate([g for _, g in rows])
  return stacked


@dataclasses.dataclass(frozen=True)
class ControlSpec:
  """A controller with the models the runner evaluates for it at every step (`run_episode`'s arguments of the
  same names)."""

  controller: Callable
  limits_model: LimitsModel | None = None
  servo_model: ServoModel | None = None
  rows_model: RowsModel | None = None


class SwitchInfo(NamedTuple):
  """The info of a `Switch` step: what the runner reads of any controller's info."""

  fallback: jax.Array


@dataclasses.dataclass(frozen=True)
class Switch:
  """Several controllers in one program: ``run_episode(scene, Switch(specs, index), ...)`` runs ``specs[index]``
  (a `ControlSpec` each: the controller and its models), `jax.lax.switch` on a traced int ``index`` that is the
  same for the whole batch (an argument of the jitted function outside its `jax.vmap`, so that only the chosen
  branch runs). The episode program (observation, plant, metrics) is compiled once for all of them instead of
  once per controller; each branch returns the command and its info's ``fallback`` (`SwitchInfo`).

  A controller's results do not depend on which others share the switch (measured bitwise on the default
  sweep: qp alone, with one, two or four others), because each branch is its own computation of the
  conditional; a one-controller switch is padded with a branch that holds the previous command (an XLA
  conditional of one branch would be inlined, and fused differently, into the step). The index is clamped
  to the branches (`jax.lax.switch`): pass 0 .. len(specs) - 1."""

  specs: tuple
  index: Any

  def __post_init__(self):
    if not self.specs or not all(isinstance(c, ControlSpec) for c in self.specs):
      raise QpjaxError(f"Switch: give one or more ControlSpec, got {self.specs!r}")


def _check_switch(controller, *models) -> None:
  if isinstance(controller, Switch) and any(m is not None for m in models):
    raise QpjaxError("with a Switch of controllers, give the models in its ControlSpecs, not as arguments")


class StepResult(NamedTuple):
  """What `control_step` returns: the command qd (n,), the controller's info, the plant state after the
  period and the plant's `PlantEvents`."""

  qd: jax.Array
  info: Any
  state: Any
  events: Any


def control_step(scene: ibvs.IbvsScene, controller: Callable, plant: Plant, limits: JointLimits,
                 params: PlantParams, state, qd_cmd, obs: ibvs.Observation, s_used, s_star, h, lam, *,
                 depth_scale=1.0, focal_scale=1.0, limits_model: LimitsModel | None = None,
                 servo_model: ServoModel | None = None, rows_model: RowsModel | None = None) -> StepResult:
  """One control period (steps 3-5 of the module docstring): task from the measured features, controller,
  plant. Shared by `run_episode` and the rendered-image loop (`envs.render`).

  Args:
    scene, controller, plant: as `run_episode`; limits: the controller's estimate; params: the plant's.
    state: the plant state at the start of the period; qd_cmd: the previous command (n,).
    obs: the true `ibvs.Observation` at state.q (its depths and Jacobian); s_used: the measured features the
      controller gets (m,) [px]; s_star: target features; h: period [s]; lam: IBVS gain [1/s].
    depth_scale, focal_scale: the controller's depth / focal-length estimate factors.
    limits_model, servo_model, rows_model: as `run_episode`.
  """
  A, b = ibvs.task(scene, obs, s_star, s=s_used, Z_est=obs.Z * depth_scale, f_est=scene.f * focal_scale,
                   lam=lam)

  def command(spec: ControlSpec):
    lim = limits if spec.limits_model is None else spec.limits_model(limits, state, params)
    servo = {} if spec.servo_model is None else spec.servo_model(state, params)
    if spec.rows_model is not None:
      servo = dict(servo, **dict(zip(("G", "g"), spec.rows_model(scene, obs, s_used, A, h, qd_cmd))))
    return spec.controller(lim, state.q, qd_cmd, A, b, h, J=obs.kin.jac, **servo)

  _check_switch(controller, limits_model, servo_model, rows_model)
  if isinstance(controller, Switch):
    def branch(spec):
      def run(_):
        qd, info = command(spec)
        return match_varying((qd, SwitchInfo(jnp.asarray(info.fallback, bool))), A, b)
      return run

    def hold(_):  # pads a one-controller switch (never chosen by a valid index): see `Switch`
      return match_varying((jnp.asarray(qd_cmd, obs.s.dtype), SwitchInfo(jnp.ones((), bool))), A, b)

    branches = [branch(c) for c in controller.specs]
    branches += [hold] if len(branches) == 1 else []
    qd, info = jax.lax.switch(jnp.asarray(controller.index, jnp.int32), branches, None)
  else:
    qd, info = command(ControlSpec(controller, limits_model, servo_model, rows_model))
  new_state, events = plant.step(state, qd, h, params)
  return StepResult(qd=qd, info=info, state=new_state, events=events)


class _Acc(NamedTuple):
  """Running sums / maxima of the per-episode metrics (`_acc_init`, `_acc_update`, `_acc_finalize`)."""

  conv_step: jax.Array
  sq_err: jax.Array
  hits: jax.Array
  worst: jax.Array
  cross_sum: jax.Array
  vviol: jax.Array
  aviol: jax.Array
  dev_max: jax.Array
  dev_sum: jax.Array
  out: jax.Array
  nonfinite: jax.Array
  fallbacks: jax.Array
  track: jax.Array
  sat: jax.Array
  clear: jax.Array


def _acc_init(n: int, k: int, T: int, dtype) -> _Acc:
  zn, i0 = jnp.zeros(n, dtype), jnp.zeros((), jnp.int32)
  return _Acc(conv_step=jnp.asarray(T + 1, jnp.int32), sq_err=jnp.zeros((), dtype), hits=jnp.zeros(n, jnp.int32),
              worst=zn, cross_sum=jnp.zeros((), dtype), vviol=zn, aviol=zn, dev_max=jnp.zeros(k, dtype),
              dev_sum=jnp.zeros(k, dtype), out=i0, nonfinite=i0, fallbacks=i0, track=zn,
              sat=jnp.zeros(n, jnp.int32), clear=jnp.asarray(jnp.inf, dtype))


def _acc_update(a: _Acc, t, T: int, tol_px: float, true_limits: JointLimits, h, image, r: StepResult,
                qd_prev, finite) -> _Acc:
  """Fold one period into the sums: `image` = (err, dev, vis, clearance) at the period's start."""
  err, dev, vis, clear = image
  tl, ev, qd = true_limits, r.events, r.qd
  acc = (qd - qd_prev) / h
  return _Acc(
      conv_step=jnp.where((err < tol_px) & (a.conv_step > T), t, a.conv_step),
      sq_err=a.sq_err + err ** 2,
      hits=a.hits + ev.hit.astype(jnp.int32),
      worst=jnp.maximum(a.worst, ev.crossing),
      cross_sum=a.cross_sum + jnp.sum(ev.crossing),
      vviol=jnp.maximum(a.vviol, jnp.abs(qd) - tl.v_max),
      aviol=jnp.maximum(a.aviol, jnp.maximum(acc - tl.a_max, tl.a_min - acc)),
      dev_max=jnp.maximum(a.dev_max, dev), dev_sum=a.dev_sum + dev,
      out=a.out + (~vis).astype(jnp.int32),
      nonfinite=a.nonfinite + (~finite).astype(jnp.int32),
      fallbacks=a.fallbacks + jnp.asarray(r.info.fallback).astype(jnp.int32),
      track=jnp.maximum(a.track, jnp.abs(r.state.qd - qd)),
      sat=a.sat + ev.saturated.astype(jnp.int32),
      clear=jnp.minimum(a.clear, clear))


def _acc_finalize(a: _Acc, T: int, tol_px: float, h, image_T, finite_T) -> Metrics:
  """The `Metrics` from the sums and the final observation's image terms."""
  err_T, dev_T, vis_T, clear_T = image_T
  conv_step = jnp.where((err_T < tol_px) & (a.conv_step > T), T, a.conv_step)
  return Metrics(
      success=err_T < tol_px, converged=conv_step <= T, conv_step=conv_step,
      conv_time=conv_step.astype(h.dtype) * h, final_err=err_T, mean_sq_err=(a.sq_err + err_T ** 2) / (T + 1),
      limit_hits=a.hits, worst_crossing=a.worst, crossing_sum=a.cross_sum,
      vel_violation=jnp.maximum(a.vviol, 0.0), acc_violation=jnp.maximum(a.aviol, 0.0),
      line_dev_max=jnp.maximum(a.dev_max, dev_T), line_dev_mean=(a.dev_sum + dev_T) / (T + 1),
      out_of_image=a.out + (~vis_T).astype(jnp.int32), nonfinite=a.nonfinite + (~finite_T).astype(jnp.int32),
      fallbacks=a.fallbacks, track_error=a.track, saturation=a.sat, clearance=jnp.minimum(a.clear, clear_T))


class _Carry(NamedTuple):
  plant: Any
  qd_cmd: jax.Array
  s_prev: jax.Array
  key: jax.Array
  acc: _Acc


def run_episode(scene: ibvs.IbvsScene, controller: Callable, ep: Episode, *, T: int, plant: Plant | None = None,
                tol_px: float = 1.0, stride: int = 0, limits_model: LimitsModel | None = None,
                servo_model: ServoModel | None = None, rows_model: RowsModel | None = None,
                clearance_model: ClearanceModel | None = None) -> tuple[Metrics, Trace | None]:
  """Run one episode of T control steps (jittable; vmap over `ep` for a batch).

  Args:
    scene: the IBVS scene (closed over: constants).
    controller: `qd, info = controller(limits, q, qd_prev, A, b, h, J=J)`, or a `Switch` of several (each with
      its models; the model arguments below are then None).
    ep: the `Episode`.
    T: number of control steps (static).
    plant: a `Plant` (default: kinematic, ramp integration).
    tol_px: success tolerance on the feature error [px] (static).
    stride: 0 = no traces; else record every `stride`-th step (T must be a multiple of stride).
    limits_model: optional `(limits_est, plant_state, plant_params) -> JointLimits`, the limits the
      controller gets at each step (state-dependent estimates); default: `ep.limits` every step.
    servo_model: optional `(plant_state, plant_params) -> dict` of extra controller keywords at each step
      (e.g. ``lag`` and ``qd_meas`` of `qpjax.qp_control`); default: none.
    rows_model: optional `(scene, obs, s_used, A, h, qd_prev) -> (G, g)`, linear inequality rows G qd <= g on
      the command built at each step from the observation at the period's start (`ibvs.Observation`: true
      depths, the robot's `Kinematics` with its body frames), the measured features, the task matrix and the
      previous command, passed to the controller as ``G=``, ``g=`` (the controller must take them, as
      `qpjax.qp_control` does); e.g. `envs.fov.fov_model` (keep the features in the image) or
      `envs.distance.distance_model` (collision distances); `stack_rows(model, ...)` stacks the rows of several
      models. Default: none.
    clearance_model: optional `obs -> d (p,)`, signed distances [m] at an observation (e.g.
      `envs.distance.clearance_model`: link-obstacle distances), measured at every period's start and at the
      end; their minimum is `Metrics.clearance`. It only measures (the controller does not see it).

  Returns:
    (Metrics, Trace or None).
  """
  plant = kinematic_plant("ramp") if plant is None else plant
  _check_switch(controller, limits_model, servo_model, rows_model)
  if stride < 0 or (stride and T % stride):
    raise QpjaxError(f"stride must be 0 or divide T = {T}, got {stride}")
  k = scene.corners.shape[0]
  n = scene.robot.n
  params = PlantParams(limits=ep.true_limits, payload=ep.payload)
  h = ep.h
  s0 = ibvs.observe(scene, ep.q0).s
  s0_pts, star_pts = s0.reshape(k, 2), ep.s_star.reshape(k, 2)

  def image_terms(obs):
    err = _feature_error(obs.s, ep.s_star)
    dev = _segment_distance(obs.s.reshape(k, 2), s0_pts, star_pts)
    vis = jnp.all(servo.in_image(obs.s.reshape(k, 2), obs.Z, scene.width, scene.height))
    clear = (jnp.asarray(jnp.inf, err.dtype) if clearance_model is None
             else jnp.min(jnp.asarray(clearance_model(obs), err.dtype)))
    return err, dev, vis, clear

  def step(c: _Carry, t):
    q = c.plant.q
    obs = ibvs.observe(scene, q)
    key, sub = jax.random.split(c.key)
    s_meas = obs.s + ep.noise_std * jax.random.normal(sub, obs.s.shape, dtype=obs.s.dtype)
    s_used = jnp.where(ep.latency > 0.5, c.s_prev, s_meas)
    r = control_step(scene, controller, plant, ep.limits, params, c.plant, c.qd_cmd, obs, s_used, ep.s_star, h,
                     ep.lam, depth_scale=ep.depth_scale, focal_scale=ep.focal_scale, limits_model=limits_model,
                     servo_model=servo_model, rows_model=rows_model)
    image = image_terms(obs)
    acc = _acc_update(c.acc, t, T, tol_px, ep.true_limits, h, image, r, c.qd_cmd,
                      all_finite(r.qd, obs.s, r.state.q))
    c = _Carry(plant=r.state, qd_cmd=r.qd, s_prev=s_meas, key=key, acc=acc)
    return c, Trace(q=q, qd=r.qd, s=obs.s, err=image[0])

  c0 = _Carry(plant=plant.init(ep.q0, params), qd_cmd=jnp.zeros(n, dtype=s0.dtype), s_prev=s0, key=ep.key,
              acc=_acc_init(n, k, T, s0.dtype))
  c0 = match_varying(c0, ep)  # constants of the carry typed as the episode's data (under jax.shard_map)
  ts = jnp.arange(T, dtype=jnp.int32)
  if stride:
    def chunk(c, tt):
      c, tr = jax.lax.scan(step, c, tt)
      return c, jax.tree_util.tree_map(lambda x: x[0], tr)
    c, trace = jax.lax.scan(chunk, c0, ts.reshape(T // stride, stride))
  else:
    c, _ = jax.lax.scan(lambda c, t: (step(c, t)[0], None), c0, ts)
    trace = None

  obs_T = ibvs.observe(scene, c.plant.q)
  metrics = _acc_finalize(c.acc, T, tol_px, h, image_terms(obs_T), all_finite(obs_T.s))
  return metrics, trace


def make_runner(scene: ibvs.IbvsScene, controller: Callable, *, T: int, plant: Plant | None = None,
                tol_px: float = 1.0, stride: int = 0, batched: bool = True,
                limits_model: LimitsModel | None = None, servo_model: ServoModel | None = None,
                rows_model: RowsModel | None = None,
                clearance_model: ClearanceModel | None = None) -> Callable[[Episode], tuple]:
  """A jitted `episodes -> (Metrics, Trace | None)`; vmapped over a leading batch axis when `batched`.

  Compile once per (T, batch shape); reuse the returned function.
  """
  fn = functools.partial(run_episode, scene, controller, T=T, plant=plant, tol_px=tol_px, stride=stride,
                         limits_model=limits_model, servo_model=servo_model, rows_model=rows_model,
                         clearance_model=clearance_model)
  return jax.jit(jax.vmap(fn) if batched else fn)
