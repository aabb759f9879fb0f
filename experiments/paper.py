"""Reproduce the four experiments of Ellekilde et al. 2007 (SPEC section 8) with all five controllers.

    python -m experiments.paper                       # all four, both IBVS interfaces, figures
    python -m experiments.paper --only 8.1,8.3 --no-figures --out results/p

Experiments (scenes and the reasons for them: experiments/paper_scenes.py):
  8.1 joint limits      IBVS cube task whose straight-line feature motion drives E1 (joint 4) into its upper
                        limit; plant: real position limits, no velocity/acceleration limits.
  8.2 velocity limits   the same start and target with a faster task (larger gain), plant with the PA10's real
                        velocity/acceleration limits.
  8.3 singularity       swap the two corners (camera retreat -> stretched arm); plant: real limits; plus the
                        same run with the plant's v/a limits removed (joint-1 normalised velocity, Fig. 12).
  8.4 RoboCatcher       PBVS: tool 0.3 m above a car on a circle (r 0.45 m, centre 0.83 m); real limits; plus
                        a variant whose circle passes closer to the base (the elbow limit binds).
8.1 and 8.2 run through both IBVS interfaces (SPEC section 5): "image", the composite image Jacobian
A = L V J (4 x 7), and "screw", the camera velocity screw v* = -lam L^+ e with A = V J (6 x 7).

One program per run: every episode of every experiment is one lane of a batch, all padded to the longest
horizon, and the controller is a traced switch index (`make_program`), so the whole run compiles once
(`experiments.paper_scenes --search` uses the same program).

Outputs under --out: summary.json (per experiment x interface x controller), outcomes.md (the paper-vs-here
table), figures (PNG, 150 dpi; MuJoCo-rendered filmstrips), traces.npz.

Failure (per episode, the step index is reported as `fail_step`):
  IBVS: the first step at which a feature leaves the 640 x 480 image or falls behind the camera, a command is
        non-finite, or a joint command exceeds 10 x its velocity limit ("runaway": a real robot faults);
        success = no failure within the horizon and the feature error < 1 px at its last step.
  PBVS: the first step at which a command is non-finite or exceeds 10 x the velocity limit ("abort");
        success = no abort and the tool within 2 cm of its target point above the car at the last step.
Metrics (joint ranges, hits, deviations) are taken up to and including the failure step.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import qpjax
from envs import ibvs
from envs.plants import kinematic_step
from envs.robots import kinematics, load_pa10
from experiments import _cli
from experiments import paper_scenes as S
from qpjax import servo
from qpjax.limits import JointLimits

CONTROLLER_NAMES = ("qp", "inverse_jacobian", "wln", "gpm", "iterative_gpm")
LABELS = {"qp": "QP", "inverse_jacobian": "inverse Jacobian", "wln": "WLN", "gpm": "GPM",
          "iterative_gpm": "iterative GPM"}
COLORS = {"qp": "C3", "inverse_jacobian": "C0", "wln": "C1", "gpm": "C2", "iterative_gpm": "C4"}
EXPERIMENTS = ("8.1", "8.2", "8.3", "8.4")
RUNAWAY = 10.0  # |qd_cmd| > RUNAWAY * v_max counts as a failure (abort)
TOL_PX = 1.0  # IBVS success: feature error below this at the last step
TOL_M = 0.02  # PBVS success: tool within this of its target at the last step
MODES = {"image": 0, "screw": 1, "pbvs": 2}
TASK_ROWS = 6  # every task is padded with zero rows to 6 (image 4, PBVS 5, screw 6)
DPI = 150
JOINTS = ("S1", "S2", "S3", "E1", "E2", "W1", "W2")


def controller(name: str):
  """The controller with this experiment's options (all library defaults; documented in paper_results)."""
  return qpjax.CONTROLLERS[name]


# ----------------------------------------------------------------------------------------------- the program


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
  """One episode of any experiment (all traced; `stack` a list for a batch).

  Attributes:
    mode: () int32, `MODES`: 0 IBVS through the composite image Jacobian, 1 IBVS through the camera screw,
      2 PBVS (RoboCatcher).
    T: () int32, this episode's horizon (<= the program's T; later steps are simulated and ignored).
    q0: (n,) start configuration [rad].
    corners: (k, 3) tracked cube corners [m] (IBVS); s_star: (2k,) target features [px] (IBVS).
    lam: () gain [1/s]; h: () control period [s].
    true_limits: the kinematic plant's TRUE limits (the controllers get the robot's data-sheet limits).
    car: (6,) RoboCatcher circle (centre x, y, z [m], radius [m], omega [rad/s], phase [rad]) (PBVS);
    height: () tool height above the car [m] (PBVS).
    task_scale: (6,) factors on the task rows (A and b): the task's units; an exactly solvable task keeps its
      solution, the QP's least-squares trade-off changes (the PBVS variant with positions in cm).
  """

  mode: jax.Array
  T: jax.Array
  q0: jax.Array
  corners: jax.Array
  s_star: jax.Array
  lam: jax.Array
  h: jax.Array
  true_limits: JointLimits
  car: jax.Array
  height: jax.Array
  task_scale: jax.Array


def stack(specs) -> EpisodeSpec:
  """Stack `EpisodeSpec`s into a batch (leading axis)."""
  return jax.tree.map(lambda *x: jnp.stack(x), *specs)


def _pad_rows(A, b):
  m = A.shape[0]
  return (jnp.concatenate([A, jnp.zeros((TASK_ROWS - m, A.shape[1]), A.dtype)]),
          jnp.concatenate([b, jnp.zeros(TASK_ROWS - m, b.dtype)]))


def _branch(ctrl):
  def run(lim, q, qd_prev, A, b, h, J):
    qd, info = ctrl(lim, q, qd_prev, A, b, h, J=J)
    return qd, jnp.asarray(info.fallback)
  return run


def paper_episode(robot, names, ctrl_index, sp: EpisodeSpec, *, T: int, scene: ibvs.IbvsScene,
                  traces: bool = True):
  """One episode of T steps on the kinematic plant (ramp integration), jittable and vmappable over `sp`.

  Per step: kinematics at q (MJX, once); the three tasks -- IBVS image Jacobian (`qpjax.servo.ibvs_task`),
  IBVS camera screw (`qpjax.servo.ibvs_screw_task`), PBVS (`qpjax.servo.pbvs_task`, tool `height` above the
  car, its velocity fed forward) -- padded to 6 rows (zero rows change none of the five controllers'
  solutions) and selected by `sp.mode`; the controller `names[ctrl_index]` (a `lax.switch`: one program for
  all five) with the robot's data-sheet limits; the kinematic plant against `sp.true_limits`.

  Returns:
    (metrics, trace): per-episode metrics (dict of arrays; see `_metrics`), and per-step records (dict of
    (T, ...) arrays) when `traces`, else None.
  """
  lim = robot.limits
  n = robot.n
  k = sp.corners.shape[0]
  f = scene.f
  h, lam = sp.h, sp.lam
  branches = [_branch(controller(nm)) for nm in names]
  up = jnp.array([0.0, 0.0, 1.0])

  def observe(q, t):
    kin = kinematics(robot, q)
    uv, Z = servo.project(servo.world_to_camera(sp.corners, kin.cam_pos, kin.cam_rot), f)
    s = uv.reshape(-1)
    a = sp.car[5] + sp.car[4] * (t * h)
    p_car = sp.car[:3] + sp.car[3] * jnp.stack([jnp.cos(a), jnp.sin(a), jnp.zeros_like(a)])
    v_car = sp.car[3] * sp.car[4] * jnp.stack([-jnp.sin(a), jnp.cos(a), jnp.zeros_like(a)])
    return kin, s, Z, p_car, v_car

  def step(c, t):
    q, qd_real, qd_cmd = c
    kin, s, Z, p_car, v_car = observe(q, t)
    target = p_car + up * sp.height
    Ai, bi = _pad_rows(*servo.ibvs_task(s, sp.s_star, Z, f, kin.jac, kin.cam_rot, kin.cam_pos, kin.pos, lam))
    As, bs = servo.ibvs_screw_task(s, sp.s_star, Z, f, kin.jac, kin.cam_rot, kin.cam_pos, kin.pos, lam)
    Ap, bp = _pad_rows(*servo.pbvs_task(kin.pos, kin.rot, kin.jac, target, lam, v_target=v_car))
    A = jnp.where(sp.mode == 0, Ai, jnp.where(sp.mode == 1, As, Ap))
    b = jnp.where(sp.mode == 0, bi, jnp.where(sp.mode == 1, bs, bp))
    A, b = A * sp.task_scale[:, None], b * sp.task_scale
    qd, fb = jax.lax.switch(ctrl_index, branches, lim, q, qd_cmd, A, b, h, kin.jac)
    q_new, qd_new, ev = kinematic_step(sp.true_limits, q, qd_real, qd, h)
    rec = dict(q=q, qd=qd, s=s, Z=Z, tool=kin.pos, axis=kin.rot[:, 2], car=p_car,
               dist=jnp.linalg.norm(kin.pos - target), hit=ev.hit, crossing=ev.crossing,
               saturated=jnp.any(ev.saturated), fallback=fb, cam=kin.cam_pos)
    return (q_new, qd_new, qd), rec

  def body(carry, t):
    c, acc = carry
    c, rec = step(c, t)
    acc = _metrics_update(acc, rec, t, sp, lim, scene, k)
    return (c, acc), (rec if traces else None)

  z = jnp.zeros(n, sp.q0.dtype)
  acc0 = _metrics_init(n, k, T, sp.q0.dtype)
  (_, acc), tr = jax.lax.scan(body, ((sp.q0, z, z), acc0), jnp.arange(T, dtype=jnp.int32))
  return _metrics_finalize(acc, sp), tr


def _metrics_init(n, k, T, dtype):
  i = lambda v: jnp.asarray(v, jnp.int32)
  zn = jnp.zeros(n, dtype)
  return dict(failed=jnp.asarray(False), fail_step=i(T), out_image=jnp.asarray(False), conv_step=i(T),
              final_err=jnp.zeros((), dtype), final_dist=jnp.zeros((), dtype), s0=jnp.zeros(2 * k, dtype),
              max_qn=jnp.full(n, -jnp.inf, dtype), min_qn=jnp.full(n, jnp.inf, dtype), hits=jnp.zeros(n, jnp.int32),
              first_hit=jnp.full(n, T, jnp.int32), worst_crossing=zn, max_qd_ratio=jnp.zeros((), dtype),
              line_dev_max=jnp.zeros(k, dtype), fallbacks=i(0), saturated_steps=i(0))


def _metrics_update(a, rec, t, sp, lim, scene, k):
  """Fold step t into the metrics: only steps t < sp.T count, and only up to and including the failure."""
  valid = t < sp.T
  alive = valid & ~a["failed"]  # this step counts (the failure step itself included)
  s, Z, qd, q = rec["s"], rec["Z"], rec["qd"], rec["q"]
  ibvs_mode = sp.mode < 2
  uv = s.reshape(k, 2)
  s0 = jnp.where(t == 0, s, a["s0"])
  out = ~jnp.all(servo.in_image(uv, Z, scene.width, scene.height))
  ratio = jnp.max(jnp.abs(qd) / lim.v_max)
  runaway = ~jnp.all(jnp.isfinite(qd)) | (ratio > RUNAWAY)
  bad = (ibvs_mode & out) | runaway
  err = jnp.max(jnp.linalg.norm((s - sp.s_star).reshape(k, 2), axis=-1))
  qn = qpjax.baselines.normalized_joints(lim, q)
  st = sp.s_star.reshape(k, 2)
  dev = _segment_distance(uv, s0.reshape(k, 2), st)
  w = lambda new, old: jnp.where(alive, new, old)
  return dict(
      failed=a["failed"] | (alive & bad),
      fail_step=jnp.where(alive & bad, t, a["fail_step"]),
      out_image=a["out_image"] | (alive & ibvs_mode & out),
      conv_step=jnp.where(alive & (err < TOL_PX) & (a["conv_step"] >= sp.T), t, a["conv_step"]),
      final_err=jnp.where(t == sp.T - 1, err, a["final_err"]),
      final_dist=jnp.where(t == sp.T - 1, rec["dist"], a["final_dist"]),
      s0=s0,
      max_qn=w(jnp.maximum(a["max_qn"], qn), a["max_qn"]),
      min_qn=w(jnp.minimum(a["min_qn"], qn), a["min_qn"]),
      hits=a["hits"] + (alive & rec["hit"]).astype(jnp.int32),
      first_hit=jnp.where(alive & rec["hit"] & (a["first_hit"] >= sp.T), t, a["first_hit"]),
      worst_crossing=w(jnp.maximum(a["worst_crossing"], rec["crossing"]), a["worst_crossing"]),
      max_qd_ratio=w(jnp.maximum(a["max_qd_ratio"], jnp.where(jnp.isfinite(ratio), ratio, jnp.inf)),
                     a["max_qd_ratio"]),
      line_dev_max=w(jnp.maximum(a["line_dev_max"], dev), a["line_dev_max"]),
      fallbacks=a["fallbacks"] + (alive & rec["fallback"]).astype(jnp.int32),
      saturated_steps=a["saturated_steps"] + (alive & rec["saturated"]).astype(jnp.int32))


def _metrics_finalize(a, sp):
  ok_end = jnp.where(sp.mode < 2, a["final_err"] < TOL_PX, a["final_dist"] < TOL_M)
  m = {key: v for key, v in a.items() if key not in ("failed", "s0")}
  m["success"] = ~a["failed"] & ok_end
  return m


def _segment_distance(p, a, b):
  """(k,) distance of points p (k, 2) from the segments a -> b (k, 2)."""
  ab = b - a
  den = jnp.sum(ab * ab, -1)
  t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.where(den > 0, den, 1.0), 0.0, 1.0)
  r = p - a - t[:, None] * ab
  return jnp.sqrt(jnp.sum(r * r, -1))


class Program:
  """`run(name, specs) -> (metrics, traces)`: one jitted program for every controller in `names`.

  The controller is a traced index into a `lax.switch`, the episodes a vmapped batch (`stack`): one compile
  per (T, batch size, traces), whatever the controller and the experiment.
  """

  def __init__(self, robot, T: int, names=CONTROLLER_NAMES, traces: bool = True, scene=None):
    self.robot, self.T, self.names, self.traces = robot, int(T), tuple(names), traces
    self.scene = ibvs.make_ibvs_scene(robot) if scene is None else scene
    ep = lambda idx, sp: paper_episode(robot, self.names, idx, sp, T=self.T, scene=self.scene, traces=traces)
    self._fn = jax.jit(jax.vmap(ep, in_axes=(None, 0)))

  def run(self, name: str, specs: EpisodeSpec):
    out = self._fn(jnp.asarray(self.names.index(name), jnp.int32), specs)
    return jax.tree.map(np.asarray, out)


# ----------------------------------------------------------------------------------------------- cases -> specs


def host_features(robot, q, corners, f=800.0):
  """Features s (2k,) [px] and depths Z (k,) of world points seen from q, with MuJoCo's C kinematics on the
  host (the same camera model as `envs.robots.kinematics`; no compile). q may be (n,) or (B, n)."""
  import mujoco
  m = robot.mj_model
  d = mujoco.MjData(m)
  qs = np.atleast_2d(np.asarray(q, float))
  corners = np.asarray(corners, float)
  pl, rl = np.asarray(robot.cam_pos_local), np.asarray(robot.cam_rot_local)
  S_, Z_ = [], []
  for qi in qs:
    d.qpos[:] = qi
    mujoco.mj_kinematics(m, d)
    R = d.xmat[robot.cam_body].reshape(3, 3)
    c, Rc = d.xpos[robot.cam_body] + R @ pl, R @ rl
    pc = (corners - c) @ Rc
    S_.append((f * pc[:, :2] / pc[:, 2:3]).reshape(-1))
    Z_.append(pc[:, 2])
  S_, Z_ = np.array(S_), np.array(Z_)
  return (S_[0], Z_[0]) if np.ndim(q) == 1 else (S_, Z_)


def ibvs_spec(case: S.IbvsCase, robot, interface: str = "image", scene=None) -> tuple[EpisodeSpec, np.ndarray]:
  """The `EpisodeSpec` of an IBVS case through `interface` ("image" or "screw"), and its target features."""
  f0 = 800.0 if scene is None else float(scene.f)
  corners = np.asarray(ibvs.cube_corners(case.cube_center, 0.05)[[4, 7]])
  if case.swap_features:
    s0, _ = host_features(robot, case.q0, corners, f0)
    s_star = np.concatenate([s0[2:], s0[:2]])
  else:
    s_star, Z = host_features(robot, case.q_target, corners, f0)
    if np.any(Z <= 0):
      raise qpjax.QpjaxError(f"{case.name}: the target view has the cube behind the camera (Z = {Z})")
  f = lambda x: jnp.asarray(x, float)
  spec = EpisodeSpec(mode=jnp.asarray(MODES[interface], jnp.int32), T=jnp.asarray(case.T, jnp.int32),
                     q0=f(case.q0), corners=f(corners), s_star=f(s_star), lam=f(case.lam), h=f(case.h),
                     true_limits=S.plant_limits(robot.limits, case.plant), car=jnp.zeros(6), height=f(0.0),
                     task_scale=jnp.ones(TASK_ROWS))
  return spec, s_star


def pbvs_spec(case: S.RoboCatcherCase, robot) -> EpisodeSpec:
  f = lambda x: jnp.asarray(x, float)
  car = f([*case.center, case.radius, case.omega, case.phase])
  corners = ibvs.cube_corners((0.65, 0.0, 0.025), 0.05)[[4, 7]]  # unused by PBVS
  return EpisodeSpec(mode=jnp.asarray(MODES["pbvs"], jnp.int32), T=jnp.asarray(case.T, jnp.int32), q0=f(case.q0),
                     corners=f(corners), s_star=jnp.zeros(4), lam=f(case.lam), h=f(case.h),
                     true_limits=S.plant_limits(robot.limits, case.plant), car=car, height=f(case.height),
                     task_scale=f([*case.task_scale, 1.0]))


@dataclasses.dataclass(frozen=True)
class Job:
  """One lane of the run: experiment `key` (e.g. '8.1/image'), its case and interface."""

  key: str
  exp: str
  case: object
  interface: str


def jobs_for(only) -> list[Job]:
  out = []
  for e in only:
    if e in ("8.1", "8.2"):
      case = S.JOINT_LIMITS if e == "8.1" else S.VELOCITY_LIMITS
      out += [Job(f"{case.name}/{i}", e, case, i) for i in ("image", "screw")]
      if e == "8.2":
        out += [Job(f"{c.name}/image", e, c, "image") for c in S.VELOCITY_SWEEP]
    elif e == "8.3":
      out += [Job(f"{c.name}/image", e, c, "image") for c in (S.SINGULARITY, S.SINGULARITY_UNLIMITED)]
    else:
      out += [Job(f"{c.name}/pbvs", e, c, "pbvs") for c in S.ROBOCATCHER_CASES]
  return out


def specs_for(jobs, robot):
  specs, extra = [], []
  for j in jobs:
    if j.interface == "pbvs":
      specs.append(pbvs_spec(j.case, robot))
      extra.append(None)
    else:
      sp, s_star = ibvs_spec(j.case, robot, j.interface)
      specs.append(sp)
      extra.append(s_star)
  return stack(specs), extra


# ----------------------------------------------------------------------------------------------- summaries


def _int_or_none(v, T):
  v = int(v)
  return None if v >= T else v


def image_velocity_terms(s, lam, s_star, h, upto):
  """Desired (-lam (s - s*)) vs achieved ((s[t+1] - s[t]) / h) image velocity over steps 0..upto-2:
  the norm of the difference [px/s] and the angle between them [deg] per step."""
  des = -lam * (s[:-1] - s_star)
  ach = np.diff(s, axis=0) / h
  dv = np.linalg.norm(des - ach, axis=-1)
  cos = np.sum(des * ach, -1) / np.maximum(np.linalg.norm(des, axis=-1) * np.linalg.norm(ach, axis=-1), 1e-12)
  ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
  ratio = np.linalg.norm(ach, axis=-1) / np.maximum(np.linalg.norm(des, axis=-1), 1e-12)
  cut = max(0, min(upto, len(s)) - 1)
  return dv[:cut], ang[:cut], ratio[:cut]


def summarize(job: Job, m: dict, tr: dict | None, robot, i: int) -> tuple[dict, dict]:
  """Host-side summary of lane i of a run (metrics m and traces tr of the whole batch)."""
  case = job.case
  T = int(case.T)
  mi = {k: v[i] for k, v in m.items()}
  fail = _int_or_none(mi["fail_step"], T)
  upto = T if fail is None else fail + 1
  out = dict(
      success=bool(mi["success"]), fail_step=fail,
      max_norm_q=np.asarray(mi["max_qn"]).round(4).tolist(), min_norm_q=np.asarray(mi["min_qn"]).round(4).tolist(),
      max_norm_q4=float(mi["max_qn"][3]),
      limit_hits=int(np.sum(mi["hits"])), limit_hits_per_joint=np.asarray(mi["hits"]).tolist(),
      first_hit_step=[_int_or_none(x, T) for x in mi["first_hit"]],
      worst_crossing_rad=float(np.max(mi["worst_crossing"])), max_norm_qd_cmd=float(mi["max_qd_ratio"]),
      fallbacks=int(mi["fallbacks"]), saturated_steps=int(mi["saturated_steps"]))
  trace = {}
  if tr is not None:
    trace = {k: v[i, :T] for k, v in tr.items()}
  if job.interface == "pbvs":
    out["fail_reason"] = None if fail is None else "runaway command (abort)"
    out["final_dist_m"] = float(mi["final_dist"])
    if tr is not None:
      tgt = trace["car"] + np.array([0, 0, case.height])
      wrist = tgt + np.array([0, 0, 0.08])
      reach = np.linalg.norm(wrist - np.array([0, 0, 0.315]), axis=-1) < 0.95
      dist = trace["dist"]
      inr = reach[:upto] & (np.arange(upto) > 200)  # in reach, after the initial approach
      out.update(mean_dist_in_reach_m=float(dist[:upto][inr].mean()) if inr.any() else None,
                 max_dist_in_reach_m=float(dist[:upto][inr].max()) if inr.any() else None,
                 max_tool_z_in_reach_m=float(trace["tool"][:upto][inr, 2].max()) if inr.any() else None)
      near = _near_base_window(case, trace, upto)
      out.update(near)
      outr = ~reach[:upto] & (np.arange(upto) > 200)
      out["max_dist_out_of_reach_m"] = float(dist[:upto][outr].max()) if outr.any() else None
      # what the abort hides: the plant clips the command and the episode goes on
      out["dist_after_fail_max_m"] = None if fail is None else float(dist[fail:fail + 300].max())
      trace["reach"] = reach
      trace["qn"] = np.asarray(qpjax.baselines.normalized_joints(robot.limits, jnp.asarray(trace["q"])))
    return out, trace
  out["fail_reason"] = None if fail is None else (
      "feature left the image" if bool(mi["out_image"]) else "runaway command")
  out.update(conv_step=_int_or_none(mi["conv_step"], T), final_err_px=float(mi["final_err"]),
             line_dev_max_px=np.asarray(mi["line_dev_max"]).round(2).tolist())
  if tr is not None:
    s = trace["s"]
    trace["qn"] = np.asarray(qpjax.baselines.normalized_joints(robot.limits, jnp.asarray(trace["q"])))
    trace["s0"], trace["s_star"] = s[0], None
  return out, trace


def _near_base_window(case, trace, upto):
  """Tracking error while the car is near the base (horizontal distance < 0.5 m, after step 100, up to the
  failure): mean/max tool-target distance, the tool's largest height above its target, the largest tilt of the
  tool axis from straight down [deg]."""
  near = np.linalg.norm(trace["car"][:, :2], axis=-1) < 0.5
  idx = np.nonzero(near[:upto] & (np.arange(upto) > 100))[0]
  if idx.size == 0:
    return dict(near_base_steps=None)
  d = trace["dist"][idx]
  dz = trace["tool"][idx, 2] - (trace["car"][idx, 2] + case.height)
  tilt = np.degrees(np.arccos(np.clip(-trace["axis"][idx, 2], -1.0, 1.0)))
  return dict(near_base_steps=[int(idx[0]), int(idx[-1])], near_base_mean_dist_m=float(d.mean()),
              near_base_max_dist_m=float(d.max()), near_base_max_dz_m=float(dz.max()),
              near_base_max_tilt_deg=float(tilt.max()))


def velocity_error_summary(trace, case, s_star, window):
  """8.2: |desired - achieved| image velocity and the angle between them over the first `window` steps."""
  dv, ang, ratio = image_velocity_terms(trace["s"], case.lam, s_star, case.h, window + 1)
  return dict(window_steps=window, mean_dv_px_s=float(dv.mean()), max_dv_px_s=float(dv.max()),
              mean_angle_deg=float(ang.mean()), max_angle_deg=float(ang.max()),
              mean_speed_ratio=float(ratio.mean()))


# ----------------------------------------------------------------------------------------------- figures


def _plt():
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  return plt


def fig_image(traces: dict, path: str, title: str, fail: dict, labels=None):
  plt = _plt()
  labels = labels or {}
  names = list(traces)
  fig, axs = plt.subplots(1, len(names), figsize=(3.0 * len(names), 2.9), sharex=True, sharey=True)
  for ax, n in zip(np.atleast_1d(axs), names):
    tr = traces[n]
    s = tr["s"].reshape(len(tr["s"]), -1, 2)
    upto = fail.get(n)
    upto = len(s) if upto is None else upto + 1
    for k in range(s.shape[1]):
      ax.plot([tr["s0"][2 * k], tr["s_star"][2 * k]], [tr["s0"][2 * k + 1], tr["s_star"][2 * k + 1]], "k:", lw=0.8)
      ax.plot(s[:upto, k, 0], s[:upto, k, 1], color=COLORS[n], lw=1.2)
      ax.plot(*tr["s0"][2 * k:2 * k + 2], "ko", ms=3)
      ax.plot(*tr["s_star"][2 * k:2 * k + 2], "kx", ms=4)
    ax.add_patch(plt.Rectangle((-320, -240), 640, 480, fill=False, lw=0.8))
    ax.set_xlim(-360, 360); ax.set_ylim(280, -280); ax.set_aspect("equal")
    ax.set_title(labels.get(n, LABELS[n]) + ("" if fail.get(n) is None else f"\n(fails at {fail[n]})"), fontsize=8)
    ax.tick_params(labelsize=6)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=DPI)
  plt.close(fig)


def fig_lines(series: dict, path: str, title: str, ylabel: str, hlines=(), xmax=None, ylim=None, fail=None,
              logy=False, labels=None):
  plt = _plt()
  labels = labels or {}
  fig, ax = plt.subplots(figsize=(5.6, 3.0))
  for n, y in series.items():
    ax.plot(np.arange(len(y)), y, color=COLORS[n], lw=1.2, label=labels.get(n, LABELS[n]))
    if fail and fail.get(n) is not None and fail[n] < len(y):
      ax.plot(fail[n], y[fail[n]], "x", color=COLORS[n], ms=6)
  for hl in hlines:
    ax.axhline(hl, color="k", lw=0.6, ls="--")
  if xmax:
    ax.set_xlim(0, xmax)
  if logy:
    ax.set_yscale("log")
  if ylim:
    ax.set_ylim(*ylim)
  ax.set_xlabel("iteration", fontsize=8); ax.set_ylabel(ylabel, fontsize=8); ax.tick_params(labelsize=7)
  ax.set_title(title, fontsize=8); ax.legend(fontsize=6)
  fig.tight_layout()
  fig.savefig(path, dpi=DPI)
  plt.close(fig)


def fig_joints(traces: dict, path: str, title: str, fail: dict, key="qn", ylabel="normalised position",
               hlines=(-1.0, 1.0), ylim=(-1.1, 1.1), xmax=None, labels=None):
  """The paper's joint plots, every joint: one panel per joint, one line per controller (up to its failure)."""
  plt = _plt()
  labels = labels or {}
  fig, axs = plt.subplots(2, 4, figsize=(10.0, 4.4), sharex=True)
  axs = axs.ravel()
  for j in range(7):
    ax = axs[j]
    for n, t in traces.items():
      y = t[key][:, j]
      upto = len(y) if fail.get(n) is None else fail[n] + 1
      ax.plot(np.arange(upto), y[:upto], color=COLORS[n], lw=1.0, label=labels.get(n, LABELS[n]))
    for hl in hlines:
      ax.axhline(hl, color="k", lw=0.5, ls="--")
    if ylim:
      ax.set_ylim(*ylim)
    if xmax:
      ax.set_xlim(0, xmax)
    ax.set_title(f"joint {j + 1} ({JOINTS[j]})", fontsize=8)
    ax.tick_params(labelsize=6)
  axs[7].axis("off")
  h_, l_ = axs[0].get_legend_handles_labels()
  axs[7].legend(h_, l_, fontsize=7, loc="center")
  fig.supxlabel("iteration", fontsize=8)
  fig.supylabel(ylabel, fontsize=8)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=DPI)
  plt.close(fig)


def fig_floor(traces: dict, path: str, title: str, fail: dict):
  plt = _plt()
  fig, ax = plt.subplots(figsize=(4.2, 4.0))
  car = next(iter(traces.values()))["car"]
  ax.plot(car[:, 0], car[:, 1], "k-", lw=2.5, alpha=0.3, label="car")
  th = np.linspace(0, 2 * np.pi, 200)
  ax.plot(0.95 * np.cos(th), 0.95 * np.sin(th), "k:", lw=0.7, label="reach (approx.)")
  for n, tr in traces.items():
    upto = len(tr["tool"]) if fail.get(n) is None else fail[n] + 1
    ax.plot(tr["tool"][:upto, 0], tr["tool"][:upto, 1], color=COLORS[n], lw=1.0, label=LABELS[n])
  ax.plot(*traces[next(iter(traces))]["tool"][0, :2], "ks", ms=4)
  ax.plot(*car[0, :2], "ko", ms=4)
  ax.plot(0, 0, "k+", ms=8)
  ax.set_aspect("equal"); ax.set_xlabel("x [m]", fontsize=8); ax.set_ylabel("y [m]", fontsize=8)
  ax.tick_params(labelsize=7); ax.legend(fontsize=6, loc="lower right"); ax.set_title(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=DPI)
  plt.close(fig)


def fig_velocity_error(traces: dict, path: str, title: str, case, s_star, window: int, labels=None):
  """8.2 (Fig. 8): |desired - achieved| image velocity, and the angle between the two, first `window` steps."""
  plt = _plt()
  labels = labels or {}
  fig, (a1, a2) = plt.subplots(1, 2, figsize=(8.0, 2.8))
  for n, t in traces.items():
    dv, ang, _ = image_velocity_terms(t["s"], case.lam, s_star, case.h, window + 1)
    a1.plot(dv, color=COLORS[n], lw=1.1, label=labels.get(n, LABELS[n]))
    a2.plot(ang, color=COLORS[n], lw=1.1, label=labels.get(n, LABELS[n]))
  a1.set_ylabel("|desired - achieved| [px/s]", fontsize=8)
  a2.set_ylabel("angle(desired, achieved) [deg]", fontsize=8)
  for a in (a1, a2):
    a.set_xlabel("iteration", fontsize=8); a.tick_params(labelsize=7)
  a1.legend(fontsize=6)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=DPI)
  plt.close(fig)


def make_figures(out_dir, results, traces, robot, jobs):
  """Every figure of the paper this run can draw (PNG, `DPI`).

  Names: `<case>_<what>.png` for the setup that reproduces the paper (8.1 / 8.2: the inverse Jacobian through the
  camera screw, the four others through the composite image Jacobian; 8.3 and 8.4 as run), and
  `<case>_<interface>_<what>.png` for 8.1 / 8.2 with all five controllers through one interface. <what>: features
  (image-plane paths), joints (every joint, normalised), joint4, velocity_error (8.2), joint1_velocity and
  joint_velocities (8.3), floor and distance (8.4)."""
  p = lambda name: os.path.join(out_dir, name + ".png")

  def ibvs_figs(stem, trs, fail, title, case, labels=None):
    fig_image(trs, p(stem + "_features"), title, fail, labels=labels)
    fig_joints(trs, p(stem + "_joints"), title + ": joints", fail, hlines=(-1, 1, -0.8, 0.8), labels=labels)
    if case.name in ("joint_limits", "velocity_limits"):
      fig_lines({n: np.where(np.arange(len(t["qn"])) <= (fail[n] if fail[n] is not None else 1 << 30),
                             t["qn"][:, 3], np.nan) for n, t in trs.items()},
                p(stem + "_joint4"), title + ":\njoint 4 (E1)", "normalised position", hlines=(1.0, 0.8), fail=fail,
                labels=labels)
    if case.name == "velocity_limits":
      fig_velocity_error(trs, p(stem + "_velocity_error"), title + ": image velocity, first steps", case,
                         trs["qp"]["s_star"] if "qp" in trs else next(iter(trs.values()))["s_star"],
                         S.VELOCITY_WINDOW, labels=labels)

  for j in jobs:
    if j.case.name.startswith("velocity_limits_lam"):  # the 8.2 gain sweep: summary only
      continue
    trs = traces[j.key]
    fail = {n: results[j.key]["controllers"][n]["fail_step"] for n in trs}
    name = j.case.name
    if j.interface == "pbvs":
      title = results[j.key]["title"]
      fig_floor(trs, p(name + "_floor"), f"8.4 {name}: tool and car paths", fail)
      fig_lines({n: np.where(np.arange(len(t["dist"])) <= (fail[n] if fail[n] is not None else 1 << 30),
                             t["dist"], np.nan) for n, t in trs.items()},
                p(name + "_distance"), title + ":\ntool - target distance", "distance [m]", fail=fail, logy=True,
                ylim=(1e-4, 1.0))
      fig_joints(trs, p(name + "_joints"), title + ": joints", fail, hlines=(-1, 1, -0.8, 0.8))
      continue
    if name.startswith("singularity"):
      title = results[j.key]["title"]
      ibvs_figs(name, trs, fail, title, j.case)
      v1 = float(robot.limits.v_max[0])
      fig_lines({n: t["qd"][:, 0] / v1 for n, t in trs.items()}, p(name + "_joint1_velocity"),
                title + ": joint 1 command", "normalised velocity", hlines=(-1, 1),
                ylim=(-20, 20) if name == "singularity_unlimited" else None, fail=fail)
      fig_joints({n: dict(qv=t["qd"] / np.asarray(robot.limits.v_max)) for n, t in trs.items()},
                 p(name + "_joint_velocities"), title + ": joint velocity commands", fail, key="qv",
                 ylabel="normalised velocity", ylim=(-3, 3))
      continue
    title = results[j.key]["title"] + f" [all through the {j.interface} interface]"
    ibvs_figs(f"{name}_{j.interface}", trs, fail, title, j.case)
  # 8.1 / 8.2 in the setup that reproduces the paper (docs/paper_results.md)
  for case in (S.JOINT_LIMITS, S.VELOCITY_LIMITS):
    im, sc = f"{case.name}/image", f"{case.name}/screw"
    if im not in traces or sc not in traces or "inverse_jacobian" not in traces[sc]:
      continue
    trs = dict(traces[im])
    trs["inverse_jacobian"] = traces[sc]["inverse_jacobian"]
    fail = {n: results[im]["controllers"][n]["fail_step"] for n in trs}
    fail["inverse_jacobian"] = results[sc]["controllers"]["inverse_jacobian"]["fail_step"]
    ibvs_figs(case.name, trs, fail, results[im]["title"] + " [paper's setup]", case,
              labels={"inverse_jacobian": "inverse Jacobian (screw)"})


def make_filmstrips(out_dir, traces, robot):
  """Robot-motion filmstrips rendered with MuJoCo (the paper's Figs 10, 11 and 14)."""
  from experiments import render_episode as R
  made = []
  k83 = f"{S.SINGULARITY.name}/image"
  if k83 in traces:
    for n in ("qp", "gpm"):
      if n in traces[k83]:
        q = traces[k83][n]["q"]
        steps = S.FILMSTRIP_83
        path = os.path.join(out_dir, f"singularity_filmstrip_{n}.png")
        R.filmstrip(robot, [q[min(t, len(q) - 1)] for t in steps], path, labels=[f"t = {t}" for t in steps],
                    cube_center=S.SINGULARITY.cube_center, title=f"8.3 {LABELS[n]}", view=S.VIEW_83)
        made.append(path)
  for c in S.ROBOCATCHER_CASES:
    key = f"{c.name}/pbvs"
    if key in traces and "qp" in traces[key]:
      tr = traces[key]["qp"]
      steps = S.FILMSTRIP_84
      path = os.path.join(out_dir, f"{c.name}_filmstrip_qp.png")
      R.filmstrip(robot, [tr["q"][t] for t in steps], path, labels=[f"t = {t}" for t in steps],
                  cars=[tr["car"][t] for t in steps], car_circle=(c.center, c.radius), title=f"8.4 QP ({c.name})",
                  view=S.VIEW_84)
      made.append(path)
  return made


# ----------------------------------------------------------------------------------------------- main


def git_describe() -> str:
  try:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    c = subprocess.run(["git", "-C", root, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                       timeout=20).stdout.strip()
    d = subprocess.run(["git", "-C", root, "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                       text=True, timeout=20).stdout.strip()
    return c + ("+dirty" if d else "") if c else "unknown"
  except (OSError, subprocess.SubprocessError):
    return "unknown"


def run_all(only=EXPERIMENTS, names=CONTROLLER_NAMES, robot=None, program: Program | None = None, progress=None):
  """Run the experiments `only` for the controllers `names`: (results, traces, jobs, program).

  `program` (a `Program` with traces) is reused when its T covers every job (tests share one compile).
  """
  robot = load_pa10() if robot is None else robot
  jobs = jobs_for(only)
  T = max(int(j.case.T) for j in jobs)
  if program is None or program.T < T or not program.traces or not set(names) <= set(program.names):
    program = Program(robot, T, names=CONTROLLER_NAMES)
  specs, s_stars = specs_for(jobs, robot)
  results, traces = {}, {}
  for j in jobs:
    results[j.key] = dict(experiment=j.exp, case=j.case.name, interface=j.interface, title=j.case.title,
                          why=j.case.why, T=int(j.case.T), h=j.case.h, lam=j.case.lam, controllers={})
  for n in names:
    t0 = time.time()
    m, tr = program.run(n, specs)
    wall = time.time() - t0
    for i, j in enumerate(jobs):
      sm, trace = summarize(j, m, tr, robot, i)
      if s_stars[i] is not None:
        trace["s_star"] = s_stars[i]
      if j.case.name.startswith("velocity_limits"):
        sm["velocity_error"] = velocity_error_summary(trace, j.case, s_stars[i], S.VELOCITY_WINDOW)
      results[j.key]["controllers"][n] = sm
      traces.setdefault(j.key, {})[n] = trace
    results.setdefault("_wall_s", {})[n] = round(wall, 2)
    if progress:
      progress(n, wall)
  return results, traces, jobs, program


PAPER_SAYS = {
    ("8.1", "qp"): "success, straight lines; uses E1's range up to the limit",
    ("8.1", "inverse_jacobian"): "fails: E1 reaches its limit, features move back and leave the image",
    ("8.1", "wln"): "success, straight lines; approaches the limit slowly",
    ("8.1", "gpm"): "success, straight lines",
    ("8.1", "iterative_gpm"): "success, straight lines; E1 stopped at 0.8",
    ("8.2", "qp"): "~straight lines; smaller desired - achieved image velocity, error in length not direction",
    ("8.2", "inverse_jacobian"): "still fails",
    ("8.2", "wln"): "success, strong initial deviation",
    ("8.2", "gpm"): "success, strong initial deviation",
    ("8.2", "iterative_gpm"): "success, strong initial deviation",
    ("8.3", "qp"): "completes (rotates the camera at the singularity), velocities within limits",
    ("8.3", "*"): "fails near the singularity",
    ("8.3u", "qp"): "joint-1 velocity within +-1",
    ("8.3u", "*"): "joint-1 velocity very large",
    ("8.4", "qp"): "tracks; tool rotation near the base; stretched while out of reach; blends back",
    ("8.4", "inverse_jacobian"): "elbow limit near the base (tracking error); aborts at the singularity",
    ("8.4", "wln"): "aborts at the singularity",
    ("8.4", "gpm"): "aborts at the singularity",
    ("8.4", "iterative_gpm"): "tracking error near the base (rapid null-space motion); aborts at the singularity",
}


def _cell(sm: dict, interface: str) -> str:
  """A 'here' cell of the outcomes table, from one summary."""
  if interface == "pbvs":
    if sm["fail_step"] is not None:
      txt = f"aborts at {sm['fail_step']} ({sm['max_norm_qd_cmd']:.3g} x v_max)"
    else:
      txt = f"tracks, final {1e3 * sm['final_dist_m']:.1f} mm" + ("" if sm["success"] else " (> 2 cm: fails)")
    if sm.get("near_base_steps"):
      txt += (f"; near base: max {1e3 * sm['near_base_max_dist_m']:.1f} mm, tool up to "
              f"{1e3 * sm['near_base_max_dz_m']:.1f} mm high, tilt {sm['near_base_max_tilt_deg']:.1f}°")
    e1 = sm["first_hit_step"][3]
    return txt + (f"; E1 at its stop from {e1}" if e1 is not None else f"; max E1 {sm['max_norm_q4']:.3f}")
  if sm["fail_step"] is not None:
    txt = f"fails at {sm['fail_step']} ({'feature left image' if sm['fail_reason'].startswith('feature') else 'runaway'})"
  elif sm["success"]:
    txt = f"success (conv. {sm['conv_step']})"
  else:
    txt = f"no convergence ({sm['final_err_px']:.1f} px left)"
  e1 = sm["first_hit_step"][3]
  txt += f"; max E1 {sm['max_norm_q4']:.3f}" + (f", at its stop from {e1}" if e1 is not None else "")
  txt += f"; line dev. {max(sm['line_dev_max_px']):.1f} px; max q̇/v_max {sm['max_norm_qd_cmd']:.2f}"
  if "velocity_error" in sm:
    ve = sm["velocity_error"]
    txt += (f"; first {ve['window_steps']} steps: mean ‖ṡ* − ṡ‖ {ve['mean_dv_px_s']:.0f} px/s, "
            f"angle {ve['mean_angle_deg']:.1f}° (max {ve['max_angle_deg']:.0f}°)")
  return txt


def outcomes_markdown(results: dict) -> str:
  """The outcomes table (paper vs here) as markdown, from a run's results."""
  rows = ["| experiment | controller | paper | here: image Jacobian A = L V J (8.3, 8.4: the task) | here: camera screw |",
          "|---|---|---|---|---|"]
  lanes = [("8.1", "joint_limits"), ("8.2", "velocity_limits"), ("8.3", "singularity"), ("8.3u", "singularity_unlimited")]
  lanes += [("8.4", c.name) for c in S.ROBOCATCHER_CASES]
  for exp, name in lanes:
    keys = [k for k in results if not k.startswith("_") and k.split("/")[0] == name]
    if not keys:
      continue
    main = next(k for k in keys if not k.endswith("/screw"))
    screw = f"{name}/screw" if f"{name}/screw" in results else None
    for n in results[main]["controllers"]:
      paper_txt = PAPER_SAYS.get((exp, n), PAPER_SAYS.get((exp, "*"), ""))
      here = _cell(results[main]["controllers"][n], results[main]["interface"])
      scr = _cell(results[screw]["controllers"][n], "screw") if screw else "-"
      label = f"{exp} {name}" if n == next(iter(results[main]["controllers"])) else ""
      rows.append(f"| {label} | {LABELS[n]} | {paper_txt} | {here} | {scr} |")
  return "\n".join(rows) + "\n"


def print_table(results):
  print(f"{'experiment':<30}{'controller':<18}{'ok':<4}{'fail@':>7}{'conv@':>7}{'max q4~':>9}{'hits':>6}"
        f"{'cross':>9}{'max|qd|/v':>11}")
  for key, r in results.items():
    if key.startswith("_"):
      continue
    for n, sm in r["controllers"].items():
      print(f"{key:<30}{n:<18}{'Y' if sm['success'] else 'n':<4}{str(sm['fail_step']):>7}"
            f"{str(sm.get('conv_step')):>7}{sm['max_norm_q4']:>9.3f}{sm['limit_hits']:>6}"
            f"{sm['worst_crossing_rad']:>9.2e}{sm['max_norm_qd_cmd']:>11.2f}")


PROG = "python -m experiments.paper"
_S = _cli.setting


@dataclasses.dataclass(frozen=True)
class PaperConfig:
  """The settings of the paper run (`python -m experiments.paper --help`)."""

  only: str = _S(",".join(EXPERIMENTS), "comma-separated experiments among 8.1,8.2,8.3,8.4 (default: all)", sep=",",
                 choices=EXPERIMENTS)
  out: str = _S("results/paper", "output folder")
  controllers: str = _S(",".join(CONTROLLER_NAMES), "comma-separated controllers", sep=",",
                        choices=tuple(qpjax.CONTROLLERS))
  figures: bool = _S(True, "the PNG figures and the filmstrips (--no-figures: skip them)")
  filmstrips: bool = _S(True, "the MuJoCo-rendered filmstrips (--no-filmstrips: skip them)")
  float32: bool = _S(False, "run in float32 (default float64, as the documented run)")


CLI = _cli.Program(PaperConfig, PROG, __doc__.split("\n")[0], epilog=__doc__)


def build_parser():
  """The argparse parser generated from the settings dataclass (`_cli.Program`)."""
  return CLI.parser()


def _main(argv=None) -> int:
  args = CLI.parse(argv).settings
  only = [x.strip() for x in args.only.split(",") if x.strip()]
  names = [x.strip() for x in args.controllers.split(",") if x.strip()]
  jax.config.update("jax_enable_x64", not args.float32)
  os.makedirs(args.out, exist_ok=True)
  t_start = time.time()
  log = lambda n, w: print(f"  {n}: {w:.1f} s", file=sys.stderr, flush=True)
  print(f"experiments {only}, controllers {names}: one program, compiled with the first controller",
        file=sys.stderr, flush=True)
  results, traces, jobs, _ = run_all(only, names, progress=log)
  t_run = time.time() - t_start
  robot = load_pa10()
  figs = []
  if args.figures:
    make_figures(args.out, results, traces, robot, jobs)
    if args.filmstrips:
      figs = make_filmstrips(args.out, traces, robot)
  total = time.time() - t_start
  results["_meta"] = dict(total_wall_s=round(total, 1), episodes_wall_s=round(t_run, 1), controllers=names,
                          jax=jax.__version__, backend=jax.default_backend(), x64=not args.float32,
                          code=git_describe(), filmstrips=[os.path.basename(f) for f in figs],
                          command="python -m experiments.paper " + " ".join(argv if argv is not None else sys.argv[1:]))
  with open(os.path.join(args.out, "summary.json"), "w") as fh:
    json.dump(results, fh, indent=1)
  np.savez_compressed(os.path.join(args.out, "traces.npz"),
                      **{f"{c}/{n}/{k}": v for c, d in traces.items() for n, t in d.items() for k, v in t.items()
                         if isinstance(v, np.ndarray)})
  with open(os.path.join(args.out, "outcomes.md"), "w") as fh:
    fh.write(outcomes_markdown(results))
  print_table(results)
  print(f"total {total:.1f} s (episodes {t_run:.1f} s); outputs in {args.out}")
  return 0


def main(argv=None) -> int:
  """The command line; bad input ends in one line `python -m experiments.paper: error: ...` (SystemExit(2))."""
  return _cli.guarded(_main, PROG, argv, raise_exit=True)


if __name__ == "__main__":
  sys.exit(main())
