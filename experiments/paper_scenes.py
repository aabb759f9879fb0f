"""Scene choices for the four experiments of the paper (SPEC section 8), with the reasons for each.

Everything here is a concrete number; `experiments/paper.py` only reads it. The numbers were chosen to
produce the phenomenon each experiment is about (SPEC 8: "choose concrete initial poses and targets that
produce each phenomenon"). The 8.1 scene comes from the search at the end of this file (`--search`), scored on
all five controllers with the program of `experiments/paper.py`; 8.3 and 8.4 are the paper's geometry (8.4 plus
variants near the base). How each was found is written next to it; where the search did not give what the
paper describes, docs/paper_results.md says so.

Conventions: joint order S1 S2 S3 E1 E2 W1 W2 (joint 4 = E1, index 3); radians; control period h [s];
IBVS gain lam [1/s]; the cube scene of `envs.ibvs` (f = 800 px, 640 x 480, corners 4 and 7: two diagonal
corners of the top face); the RoboCatcher scene of `envs.robocatcher`.

Plant limits (the kinematic plant's TRUE limits, `plant_limits`):
  * "fast":      the PA10's real position limits (hard stops), velocity/acceleration limits 1e6 (not
                 binding) -- the paper's first experiment ignores dynamics (8.1);
  * "real":      the PA10's data-sheet position, velocity and acceleration limits (8.2, 8.3, 8.4);
  * "unlimited": real position limits, velocity/acceleration 1e6 (the paper's Fig. 12 run, 8.3).
The controllers always get the robot's data-sheet limits (`robot.limits`); only the QP uses v/a.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import numpy as np

from envs import ibvs
from experiments import _cli
from qpjax.limits import JointLimits

HUGE = 1e6  # "no limit" for velocities [rad/s] and accelerations [rad/s^2]


@dataclasses.dataclass(frozen=True)
class IbvsCase:
  """One IBVS experiment: cube scene, start configuration, target, plant, horizon."""

  name: str
  title: str
  cube_center: tuple
  q0: tuple
  q_target: tuple | None  # target given as a configuration (features seen from it) ...
  swap_features: bool  # ... or as the start features with the two points swapped (8.3)
  plant: str  # key of `plant_limits`
  lam: float
  h: float
  T: int  # default steps (CPU-sized)
  why: str


# --------------------------------------------------------------------------- 8.1 / 8.2 joint limits
# Found by `python -m experiments.paper_scenes --search --samples 10000` (seed 0, CPU, 33 min; the search at the
# end of this file, with the program of experiments/paper.py; results/paper_search_cpu10k/search.json):
#   inverse Jacobian through the composite image Jacobian (A = L V J): fails at E1 in 0 of 10,000 samples
#     (succeeds in 9,974; E1 reaches >= 0.999 of its range in 23 without failing);
#   inverse Jacobian through the camera screw (A = V J, b = -lam L^+ e): fails at E1 in 28 of 10,000;
#   of those 28, QP, WLN, GPM and iterative GPM (image Jacobian) all succeed with zero hits and image paths within
#     10 px of the straight lines in 26 (GPM hits a stop in the other 2).
# Chosen by `rank` among the 26: start E1 below 0.8 of its range, then the earliest inverse-Jacobian failure:
# sample 4598. Its score (T = 800, lam = 1, plant "fast"): inverse Jacobian (screw) E1 at its upper stop from step
# 52, a feature leaves the image at step 138; through the image Jacobian it succeeds (E1 max 0.970). QP, WLN, GPM,
# iterative GPM (image): success, 0 hits, max line deviation 3.1 / 1.3 / 1.9 / 1.1 px; max E1 0.969 / 0.835 / 0.944 /
# 0.804.
CUBE_81 = (0.270832, 0.128707, 0.025)
Q0_81 = (-0.274543, -0.488718, -0.377707, 1.798733, 0.229984, 1.928056, -0.276569)
QT_81 = (0.194031, -0.126631, -0.072607, 2.247913, 0.298823, 1.381221, 0.697813)

JOINT_LIMITS = IbvsCase(
    name="joint_limits", title="8.1 joint limits (plant: real positions, no v/a limits)",
    cube_center=CUBE_81, q0=Q0_81, q_target=QT_81, swap_features=False, plant="fast", lam=1.0, h=0.01,
    T=800,
    why="the camera-screw inverse Jacobian's straight-line feature motion bends E1 into its upper stop; start E1 "
        "0.752, target 0.940 of the range; found by the scene search (sample 4598 of 10,000).")

# 8.2: the same task (start, target and gain, as in the paper: "the positioning task illustrated in Fig. 4") with the
# real velocity and acceleration limits in the plant. In this scene they bind at lam = 1 already (the avoidance
# baselines command up to 1.6 x v_max at the start); VELOCITY_GAINS: the same task at larger gains (faster task),
# a table in summary.json and docs/paper_results.md.
LAM_82 = 1.0
VELOCITY_LIMITS = dataclasses.replace(
    JOINT_LIMITS, name="velocity_limits", title="8.2 the 8.1 task + real v/a limits in the plant",
    plant="real", lam=LAM_82,
    why="the 8.1 task with the PA10's real velocity and acceleration limits imposed by the plant; they bind at "
        "the start.")
VELOCITY_GAINS = (2.0, 4.0, 8.0)
VELOCITY_SWEEP = tuple(dataclasses.replace(VELOCITY_LIMITS, name=f"velocity_limits_lam{g:g}", lam=g,
                                           title=f"8.2 sweep: lam = {g:g}") for g in VELOCITY_GAINS)
VELOCITY_WINDOW = 40  # steps of the 8.2 velocity-error figure and summary (the "first critical part", while the
# acceleration limits bind: the baselines' commands are clipped by the plant for ~30 steps)

# --------------------------------------------------------------------------- 8.3 singularity
# The scene's home pose looks straight down at the default cube (0.65 m in front of the base) from 0.40 m;
# the two tracked corners are a diagonal of the top face. The target swaps their image positions (a 180 deg
# rotation about the optical axis, Chaumette 1998): the IBVS law answers with a pure camera retreat, i.e.
# the camera rises vertically until the arm is stretched (boundary singularity, wrist ~0.95 m from the
# shoulder). Not tuned: the camera is 1.6 mm off the cube's centre at HOME_Q, so the two points are not
# exactly symmetric about the image centre (which would make any rotation useless to a least-squares law).
HOME_Q = ibvs.HOME_Q  # the scene's home pose (defined once, in envs/ibvs.py)

SINGULARITY = IbvsCase(
    name="singularity", title="8.3 singularity (swap the two corners; plant: real limits)",
    cube_center=(0.65, 0.0, 0.025), q0=HOME_Q, q_target=None, swap_features=True, plant="real", lam=1.0,
    h=0.01, T=800, why="180 deg rotation about the optical axis -> camera retreat -> stretched arm.")

SINGULARITY_UNLIMITED = dataclasses.replace(
    SINGULARITY, name="singularity_unlimited",
    title="8.3 singularity, plant v/a limits removed (Fig. 12)", plant="unlimited", T=200,
    why="as 8.3 without the plant's velocity/acceleration limits: shows the commanded joint-1 velocity.")

IBVS_CASES = (JOINT_LIMITS, VELOCITY_LIMITS, SINGULARITY, SINGULARITY_UNLIMITED) + VELOCITY_SWEEP
FILMSTRIP_83 = (0, 40, 60, 66, 80, 150, 300, 799)  # steps shown in the 8.3 filmstrips (Figs 10, 11)
VIEW_83 = dict(lookat=(0.4, 0.0, 0.6), distance=2.8, azimuth=90.0, elevation=-8.0)


# --------------------------------------------------------------------------- 8.4 RoboCatcher
@dataclasses.dataclass(frozen=True)
class RoboCatcherCase:
  name: str
  title: str
  q0: tuple
  center: tuple
  radius: float
  omega: float
  phase: float
  height: float
  lam: float
  h: float
  T: int
  plant: str
  why: str
  task_scale: tuple = (1.0, 1.0, 1.0, 1.0, 1.0)  # factors on the 5 PBVS rows (units: m and rad by default)


# The paper's geometry: circle of radius 0.45 m centred 0.83 m in front of the base, tool (flange) 0.30 m
# above the car (envs.robocatcher default), approach axis down. With the tool pointing down the wrist
# centre is 0.08 m above the flange, so the car is reachable while its distance from the base axis is below
# ~0.95 m: the half circle x > 0.83 m (angles -89..89 deg) is out of reach; the nearest point (0.38 m from
# the base) needs E1 ~ 133 deg of its 137 deg limit. The car starts at 100 deg (just inside the reachable
# half, moving counter-clockwise toward the base), at 0.25 rad/s (0.11 m/s; one lap = 25.1 s = 2513 steps of
# 10 ms): the approach (~300 steps at lam = 2) is over before the car passes the base (near the base, within
# 0.5 m of its axis, at steps ~340-780; out of reach at ~1190-2440; the paper: ~750 and 2200-3600 iterations);
# T = 2800 covers 1.1 laps so that the car is back in reach at the end. The robot starts at HOME_Q (tool above
# (0.65, 0), 0.49 m high), not on the car, as in the paper's Fig. 15 (the loop at the start).
ROBOCATCHER = RoboCatcherCase(
    name="robocatcher", title="8.4 RoboCatcher (PBVS, plant: real limits)", q0=HOME_Q,
    center=(0.83, 0.0, 0.0), radius=0.45, omega=0.25, phase=float(np.radians(100.0)), height=0.3, lam=2.0,
    h=0.01, T=2800, plant="real",
    why="car circle partly out of reach (boundary singularity) and partly close to the base (elbow limit).")

# Near the base. With the paper's numbers the nearest point of the circle is 0.38 m from the base axis: the
# wrist centre (0.08 m above the flange, 0.38 m high) is then 0.386 m from the shoulder (0.315 m high), which
# takes E1 = 132.5 deg < its 137 deg limit -- the elbow limit cannot bind for a tool pointing straight down
# (E1 is fixed by the wrist-shoulder distance, whatever the redundancy does). E1 reaches 137 deg at a
# wrist-shoulder distance of 0.3515 m, i.e. a horizontal distance of 0.345 m at this height. This variant moves
# the circle 5 cm toward the base (centre 0.78 m, radius kept): nearest point 0.33 m, E1 would need 139 deg.
ROBOCATCHER_NEAR = dataclasses.replace(
    ROBOCATCHER, name="robocatcher_near", center=(0.78, 0.0, 0.0),
    title="8.4 RoboCatcher, circle 5 cm closer to the base (elbow limit binds)",
    why="the paper's circle moved 5 cm toward the base so that the target near the base needs E1 beyond its limit.")
# The same near-base scene with the task's positions in centimetres (rows 0-2 x 100, angles in rad): only the QP's
# least-squares trade-off between position and tool-axis errors changes (the paper's units are not stated; its QP
# "compensates mainly with a rotation of the tool").
ROBOCATCHER_NEAR_CM = dataclasses.replace(
    ROBOCATCHER_NEAR, name="robocatcher_near_cm", task_scale=(100.0, 100.0, 100.0, 1.0, 1.0),
    title="8.4 RoboCatcher near the base, task positions in cm",
    why="as robocatcher_near with the position rows in cm: the QP trades tool tilt for position error.")
ROBOCATCHER_CASES = (ROBOCATCHER, ROBOCATCHER_NEAR, ROBOCATCHER_NEAR_CM)
FILMSTRIP_84 = (0, 300, 560, 900, 1300, 1800, 2300, 2799)  # steps shown in the 8.4 filmstrips (Fig. 14)
VIEW_84 = dict(lookat=(0.55, 0.05, 0.3), distance=2.3, azimuth=215.0, elevation=-38.0)


def plant_limits(robot_limits: JointLimits, kind: str) -> JointLimits:
  """The kinematic plant's TRUE limits for `kind` in {'fast', 'real', 'unlimited'} (see module doc)."""
  if kind == "real":
    return robot_limits
  if kind in ("fast", "unlimited"):
    one = np.ones_like(np.asarray(robot_limits.v_max))
    return robot_limits.replace(v_max=HUGE * one, a_max=HUGE * one, a_min=-HUGE * one)
  raise ValueError(f"unknown plant kind {kind!r}")


# =========================================================================== the 8.1 scene search
# python -m experiments.paper_scenes --search [--samples N --chunk B --seed S --out DIR]


def sample_pairs(robot, n: int, rng: np.random.Generator, *, f=800.0, margin_px=20.0) -> dict:
  """Random 8.1 candidates: a start configuration looking roughly down with E1 bent (0.55-0.95 of its upper
  range), the cube placed in its view, and a target configuration near the start from which the cube is
  visible. Rejection-sampled until `n` candidates pass (host side, MuJoCo C kinematics).

  Start: S1 U(-0.6, 0.6), S2 U(-0.6, 0.9), S3 U(-0.5, 0.5), E1 = U(0.55, 0.95) q4_max, E2 U(-0.6, 0.6),
  W1 = pi - S2 - E1 + U(-0.35, 0.35) (camera pitch near straight down), W2 U(-1, 1) [rad]. Cube (5 cm, on the
  floor: centre z = 0.025): where the optical axis meets its top face, shifted by up to +-0.3 of the view's
  half-width. Target: start + U(-d, d) per joint, d = (0.6, 0.5, 0.6, 0.6, 0.8, 0.6, 1.0) rad, E1 <= 0.97 of
  its upper range and every joint inside 0.95 of its range (up to 8 target draws per start). Accepted when both
  views see the two corners at least `margin_px` inside the 640 x 480 image at depths 0.1-1.0 m, and the feature
  error is >= 40 px.
  """
  from envs.ibvs import cube_corners
  lo, hi = np.asarray(robot.limits.q_min), np.asarray(robot.limits.q_max)
  mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
  d = np.array([0.6, 0.5, 0.6, 0.6, 0.8, 0.6, 1.0])
  out = dict(q0=[], q_target=[], cube_center=[], s_star=[])
  import mujoco
  m = robot.mj_model
  dat = mujoco.MjData(m)
  pl, rl = np.asarray(robot.cam_pos_local), np.asarray(robot.cam_rot_local)

  def cam(q):
    dat.qpos[:] = q
    mujoco.mj_kinematics(m, dat)
    R = dat.xmat[robot.cam_body].reshape(3, 3)
    return dat.xpos[robot.cam_body] + R @ pl, R @ rl

  def view(q, corners):
    c, Rc = cam(q)
    pc = (corners - c) @ Rc
    return (f * pc[:, :2] / pc[:, 2:3]).reshape(-1), pc[:, 2]

  def visible(s, Z):
    uv = s.reshape(-1, 2)
    return (np.all(Z > 0.1) and np.all(Z < 1.0) and np.all(np.abs(uv[:, 0]) < 320 - margin_px)
            and np.all(np.abs(uv[:, 1]) < 240 - margin_px))

  tries = 0
  while len(out["q0"]) < n:
    tries += 1
    q0 = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.9), rng.uniform(-0.5, 0.5),
                   rng.uniform(0.55, 0.95) * hi[3], rng.uniform(-0.6, 0.6), 0.0, rng.uniform(-1, 1)])
    q0[5] = np.pi - q0[1] - q0[3] + rng.uniform(-0.35, 0.35)
    if np.any(np.abs(q0 - mid) > 0.95 * half):
      continue
    c, Rc = cam(q0)
    ax = Rc[:, 2]
    if ax[2] > -0.3:  # not looking down enough to meet the floor in front
      continue
    t = (0.05 - c[2]) / ax[2]
    if not 0.12 < t < 0.9:
      continue
    p = c + t * ax + t * (320.0 / f) * 0.3 * (rng.uniform(-1, 1) * Rc[:, 0] + rng.uniform(-1, 1) * Rc[:, 1])
    centre = np.array([p[0], p[1], 0.025])
    if centre[0] < 0.15:
      continue
    corners = cube_corners(centre, 0.05)[[4, 7]]
    s0, Z0 = view(q0, corners)
    if not visible(s0, Z0):
      continue
    for _ in range(8):  # a few targets per start before drawing a new start
      qt = q0 + rng.uniform(-d, d)
      if qt[3] > 0.97 * hi[3] or np.any(np.abs(qt - mid) > 0.95 * half):
        continue
      st, Zt = view(qt, corners)
      if visible(st, Zt) and np.max(np.linalg.norm((st - s0).reshape(-1, 2), axis=-1)) >= 40.0:
        break
    else:
      continue
    out["q0"].append(q0)
    out["q_target"].append(qt)
    out["cube_center"].append(centre)
    out["s_star"].append(st)
  res = {k: np.array(v) for k, v in out.items()}
  res["tries"] = tries
  return res


def _batch_specs(robot, samples, idx, *, lam, h, T, plant, interface, f=800.0):
  """A batched `experiments.paper.EpisodeSpec` for the samples `idx`."""
  import jax
  import jax.numpy as jnp
  from envs.ibvs import cube_corners
  from experiments import paper as P
  B = len(idx)
  corners = np.array([cube_corners(samples["cube_center"][i], 0.05)[[4, 7]] for i in idx])
  s_star = samples["s_star"][idx]
  tl = plant_limits(robot.limits, plant)
  full = lambda x, shape=(): jnp.full((B,) + shape, x)
  return P.EpisodeSpec(
      mode=jnp.full(B, P.MODES[interface], jnp.int32), T=jnp.full(B, T, jnp.int32),
      q0=jnp.asarray(samples["q0"][idx]), corners=jnp.asarray(corners), s_star=jnp.asarray(s_star),
      lam=full(float(lam)), h=full(float(h)),
      true_limits=jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (B,) + np.shape(x)), tl),
      car=jnp.zeros((B, 6)), height=jnp.zeros(B), task_scale=jnp.ones((B, P.TASK_ROWS)))


def ij_fails_at_e1(m, T) -> np.ndarray:
  """(B,) the paper's inverse-Jacobian failure: E1 reaches its upper hard stop, then a feature leaves the image."""
  fail = np.asarray(m["fail_step"])
  return ((fail < T) & np.asarray(m["out_image"]) & (np.asarray(m["first_hit"])[:, 3] < fail)
          & (np.asarray(m["max_qn"])[:, 3] > 0.999))


def avoids(m, max_dev_px: float) -> np.ndarray:
  """(B,) a successful avoidance run: success, no joint at a hard stop, image paths within `max_dev_px` of the
  straight lines."""
  return (np.asarray(m["success"]) & (np.asarray(m["hits"]).sum(-1) == 0)
          & (np.asarray(m["line_dev_max"]).max(-1) <= max_dev_px))


SEARCH_METRICS = ("success", "fail_step", "out_image", "conv_step", "final_err", "max_qn", "hits", "first_hit",
                  "line_dev_max", "max_qd_ratio")


def search(n_samples: int, *, seed: int = 0, chunk: int = 512, lam: float = 1.0, h: float = 0.01, T: int = 800,
           max_dev_px: float = 10.0, staged: bool = True, budget_s: float | None = None, out: str | None = None,
           progress=True) -> dict:
  """Sample up to `n_samples` start/target pairs (`sample_pairs`, `chunk` at a time) and score each 8.1 candidate
  on all five controllers (plant "fast": real positions, no v/a limits; gain `lam`, period `h`, `T` steps), with
  the same program as `experiments.paper` (one compile for the five).

  A candidate reproduces the paper's 8.1 when the inverse Jacobian fails at E1 (`ij_fails_at_e1`) and QP, WLN,
  GPM and iterative GPM all avoid the limit (`avoids`), all four through the composite image Jacobian; the
  inverse Jacobian is scored through both interfaces ("image": A = L V J, "screw": camera screw, A = V J).
  `staged`: the four avoidance controllers run only on the candidates where an inverse Jacobian fails at E1 (the
  same qualifying set, fewer episodes); else on every sample (their success rates over all samples too).
  `budget_s`: stop drawing new chunks once this much wall time has gone (leaving room for the staged runs);
  the summary says how many samples were scored.

  Returns a dict of counts and the qualifying samples ranked (see `rank`); with `out`, also search.json and
  search.npz (per-sample metrics).
  """
  from experiments import paper as P
  from envs.robots import load_pa10
  from tqdm import tqdm
  robot = load_pa10()
  rng = np.random.default_rng(seed)
  t_start = time.time()
  prog = P.Program(robot, T, traces=False)
  runs = [("inverse_jacobian", "image"), ("inverse_jacobian", "screw")]
  others = ("qp", "wln", "gpm", "iterative_gpm")
  first = runs + ([] if staged else [(o, "image") for o in others])
  bar = tqdm(total=n_samples, desc="8.1 search samples", file=sys.stderr, disable=not progress)
  parts = {f"{c}/{i}": [] for c, i in first}
  smp_parts = []
  t_sample = 0.0

  def run_on(c, i, smp, idx):
    """Metrics of controller c through interface i on the samples idx of smp, in full chunks (last padded)."""
    vals = {k: [] for k in SEARCH_METRICS}
    for s0 in range(0, len(idx), chunk):
      sub = idx[s0:s0 + chunk]
      pad = np.concatenate([sub, np.full(chunk - len(sub), sub[0])])
      m, _ = prog.run(c, _batch_specs(robot, smp, pad, lam=lam, h=h, T=T, plant="fast", interface=i))
      for k in SEARCH_METRICS:
        vals[k].append(np.asarray(m[k])[:len(sub)])
    return {k: np.concatenate(v) for k, v in vals.items()}

  done = 0
  while done < n_samples:
    if budget_s is not None and done and time.time() - t_start > 0.75 * budget_s:
      break
    t0 = time.time()
    smp = sample_pairs(robot, min(chunk, n_samples - done), rng)
    t_sample += time.time() - t0
    smp_parts.append(smp)
    idx = np.arange(len(smp["q0"]))
    for c, i in first:
      parts[f"{c}/{i}"].append(run_on(c, i, smp, idx))
    done += len(idx)
    bar.update(len(idx))
  bar.close()
  n = done
  samples = {k: np.concatenate([p[k] for p in smp_parts]) for k in ("q0", "q_target", "cube_center", "s_star")}
  samples["tries"] = sum(p["tries"] for p in smp_parts)
  res = {key: {k: np.concatenate([p[k] for p in v]) for k in SEARCH_METRICS} for key, v in parts.items()}
  evaluated = {key: np.ones(n, bool) for key in res}
  fails = {i: ij_fails_at_e1(res[f"inverse_jacobian/{i}"], T) for i in ("image", "screw")}
  if staged:
    cand = np.nonzero(fails["image"] | fails["screw"])[0]
    for o in others:
      key = f"{o}/image"
      full = {k: np.zeros((n,) + v.shape[1:], v.dtype) for k, v in res["inverse_jacobian/image"].items()}
      if len(cand):
        vals = run_on(o, "image", samples, cand)
        for k in SEARCH_METRICS:
          full[k][cand] = vals[k]
      res[key] = full
      evaluated[key] = np.isin(np.arange(n), cand)
  wall = time.time() - t_start
  ok = {o: avoids(res[f"{o}/image"], max_dev_px) & evaluated[f"{o}/image"] for o in others}
  all_ok = np.logical_and.reduce([ok[o] for o in others])
  qual = {i: fails[i] & all_ok for i in fails}
  summary = dict(
      samples=n, samples_asked=n_samples, sampler_tries=int(samples["tries"]), seed=seed, lam=lam, h=h, T=T,
      max_dev_px=max_dev_px, staged=staged, budget_s=budget_s, sample_s=round(t_sample, 1), wall_s=round(wall, 1),
      episodes_run={k: int(v.sum()) for k, v in evaluated.items()},
      ij_fails_at_e1={i: int(v.sum()) for i, v in fails.items()},
      ij_success={i: int(res[f"inverse_jacobian/{i}"]["success"].sum()) for i in fails},
      ij_e1_max_ge_0999={i: int((res[f"inverse_jacobian/{i}"]["max_qn"][:, 3] > 0.999).sum()) for i in fails},
      ij_e1_max_quantiles={i: np.quantile(res[f"inverse_jacobian/{i}"]["max_qn"][:, 3], [0.5, 0.9, 0.99, 1.0])
                           .round(4).tolist() for i in fails},
      avoid_success_on_evaluated={o: int((res[f"{o}/image"]["success"] & evaluated[f"{o}/image"]).sum())
                                  for o in others},
      avoid_ok_on_evaluated={o: int(ok[o].sum()) for o in others},
      qualifying={i: int(v.sum()) for i, v in qual.items()},
      qualifying_both=int((qual["image"] & qual["screw"]).sum()))
  ranked = rank(res, qual, T, samples["q0"], float(np.asarray(robot.limits.q_max)[3]))
  summary["ranked"] = [dict(i=int(i), why=w, q0=samples["q0"][i].round(4).tolist(),
                            q_target=samples["q_target"][i].round(4).tolist(),
                            cube_center=samples["cube_center"][i].round(4).tolist(),
                            scores={k: {mk: np.asarray(res[k][mk][i], float).round(4).tolist() for mk in SEARCH_METRICS}
                                    for k in res if evaluated[k][i]})
                       for i, w in ranked[:20]]
  if out:
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "search.json"), "w") as fh:
      json.dump(summary, fh, indent=1)
    np.savez_compressed(os.path.join(out, "search.npz"), **{k: v for k, v in samples.items() if k != "tries"},
                        **{f"{key}/{k}": v for key, d in res.items() for k, v in d.items()},
                        **{f"evaluated/{k}": v for k, v in evaluated.items()})
  return summary


def rank(res, qual, T, q0=None, q_max4=None) -> list[tuple[int, str]]:
  """Qualifying samples, best first: qualifying through both interfaces before one, the image interface before
  the screw; then, when the starts `q0` are given, a start with E1 below iterative GPM's critical area (0.8
  normalised, so that its stop at 0.8 of the paper's Fig. 6 can show) before one inside it; then the earliest
  failure of the (qualifying) inverse Jacobian (the most decisive); then the smallest worst straight-line
  deviation of the four avoidance controllers."""
  dev = np.max([res[f"{o}/image"]["line_dev_max"].max(-1) for o in ("qp", "wln", "gpm", "iterative_gpm")], 0)
  idx = np.nonzero(qual["image"] | qual["screw"])[0]
  both = qual["image"] & qual["screw"]
  im, sc = res["inverse_jacobian/image"], res["inverse_jacobian/screw"]
  fail = np.where(qual["image"], im["fail_step"], sc["fail_step"])
  inside = np.zeros(len(fail), bool) if q0 is None else (np.asarray(q0)[:, 3] / q_max4 > 0.8)
  order = sorted(idx, key=lambda i: (not both[i], not qual["image"][i], bool(inside[i]), int(fail[i]), dev[i]))
  why = lambda i: ("both interfaces" if both[i] else "image interface" if qual["image"][i] else "screw interface")
  return [(int(i), why(i)) for i in order]


PROG = "python -m experiments.paper_scenes"
_S = _cli.setting


@dataclasses.dataclass(frozen=True)
class PaperScenesConfig:
  """The settings of the 8.1 scene search (`python -m experiments.paper_scenes --help`)."""

  search: bool = _S(False, "run the 8.1 scene search")
  samples: int = _S(10_000, "start/target pairs (default 10,000; GPU: 100,000+)")
  chunk: int = _S(512, "episodes per batch (default 512; GPU: 8192+)")
  seed: int = _S(0, "seed of the samples")
  lam: float = _S(1.0, "IBVS gain [1/s] (default 1, as 8.1)")
  steps: int = _S(800, "control steps (default 800, as 8.1)")
  max_dev: float = _S(10.0, "straight-line tolerance of the avoidance runs [px]")
  full: bool = _S(False, "run the four avoidance controllers on every sample")
  budget_s: float | None = _S(None, "stop drawing samples after 0.75 x this wall time [s] (the summary reports how "
                              "many ran)")
  out: str = _S("results/paper_search", "output folder (search.json, search.npz)")


CLI = _cli.Program(PaperScenesConfig, PROG, "The paper scenes; --search runs the 8.1 scene search.")


def build_parser():
  """The argparse parser generated from the settings dataclass (`_cli.Program`)."""
  return CLI.parser()


def _main(argv=None) -> int:
  r = CLI.parse(argv)
  r.at_least(samples=1, chunk=1, steps=1)
  args = r.settings
  if not args.search:
    CLI.parser().print_help()
    return 0
  import jax
  jax.config.update("jax_enable_x64", True)
  s = search(args.samples, seed=args.seed, chunk=args.chunk, lam=args.lam, T=args.steps, max_dev_px=args.max_dev,
             staged=not args.full, budget_s=args.budget_s, out=args.out)
  print(json.dumps({k: v for k, v in s.items() if k != "ranked"}, indent=1))
  for r in s["ranked"][:5]:
    print(r["i"], r["why"], "q0", r["q0"], "q_target", r["q_target"], "cube", r["cube_center"])
  return 0


def main(argv=None) -> int:
  """The command line; bad input ends in one line `python -m experiments.paper_scenes: error: ...`, status 2."""
  return _cli.guarded(_main, PROG, argv)


if __name__ == "__main__":
  sys.exit(main())
