"""Reproduce the four experiments of Ellekilde et al. 2007 (SPEC section 8) with all five controllers.

    python -m experiments.paper                       # all four, CPU-sized defaults
    python -m experiments.paper --only 8.1,8.3 --steps 0.25 --out results/p

Experiments (scenes: experiments/paper_scenes.py):
  8.1 joint limits      IBVS cube task driving E1 (joint 4) toward its upper limit; plant: real position
                        limits, no velocity/acceleration limits.
  8.2 velocity limits   the same task, plant with the PA10's real velocity/acceleration limits.
  8.3 singularity       swap the two corners (camera retreat -> stretched arm); plant: real limits; plus the
                        same run with the plant's v/a limits removed (joint-1 normalised velocity, Fig. 12).
  8.4 RoboCatcher       PBVS: tool 0.3 m above a car on a circle (r 0.45 m, centre 0.83 m); real limits.

Outputs under --out: summary.json (per experiment x controller), <exp>_*.png figures, traces.npz.

Failure (per episode, the step index is reported as `fail_step`):
  IBVS: the first step at which a feature leaves the 640 x 480 image or falls behind the camera, a command is
        non-finite, or a joint command exceeds 10 x its velocity limit ("runaway": a real robot faults);
        success = no failure and the feature error < 1 px at the end.
  PBVS: the first step at which a command is non-finite or exceeds 10 x the velocity limit ("abort");
        success = no abort and the tool within 2 cm of its target point above the car at the end.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import qpjax  # noqa: E402
from envs import ibvs, robocatcher, runner  # noqa: E402
from envs.plants import kinematic_step  # noqa: E402
from envs.robots import kinematics, load_pa10  # noqa: E402
from experiments import paper_scenes as S  # noqa: E402

CONTROLLER_NAMES = ("qp", "inverse_jacobian", "wln", "gpm", "iterative_gpm")
LABELS = {"qp": "QP", "inverse_jacobian": "inverse Jacobian", "wln": "WLN", "gpm": "GPM",
          "iterative_gpm": "iterative GPM"}
COLORS = {"qp": "C3", "inverse_jacobian": "C0", "wln": "C1", "gpm": "C2", "iterative_gpm": "C4"}
EXPERIMENTS = ("8.1", "8.2", "8.3", "8.4")
RUNAWAY = 10.0  # |qd_cmd| > RUNAWAY * v_max counts as a failure (abort)


def controller(name: str):
  """The controller with this experiment's options (all library defaults; documented in paper_results)."""
  return qpjax.CONTROLLERS[name]


# ----------------------------------------------------------------------------------------------- IBVS


def ibvs_setup(case: S.IbvsCase, robot):
  scene = ibvs.make_ibvs_scene(robot, cube_center=case.cube_center, lam=case.lam)
  if case.swap_features:
    s0 = np.asarray(ibvs.target_features(scene, case.q0))
    s_star = np.concatenate([s0[2:], s0[:2]])
    ep = dict(s_star=s_star)
  else:
    ep = dict(q_target=case.q_target)
  return scene, ep


def run_ibvs(case: S.IbvsCase, name: str, T: int, robot, cache: dict) -> dict:
  scene, tgt = ibvs_setup(case, robot)
  true = S.plant_limits(robot.limits, case.plant)
  ep = runner.make_episode(scene, case.q0, true_limits=true, h=case.h, lam=case.lam, **tgt)
  key = (case.cube_center, name, T)
  if key not in cache:  # one compile per (scene, controller, T): 8.1/8.2 and 8.3/8.3-unlimited share it
    cache[key] = runner.make_runner(scene, controller(name), T=T, stride=1, batched=False)
  m, tr = cache[key](ep)
  obs = jax.jit(jax.vmap(lambda q: ibvs.observe(scene, q)))(tr.q)
  q, qd, s, Z = (np.asarray(x) for x in (tr.q, tr.qd, tr.s, obs.Z))
  lim = robot.limits
  v_max = np.asarray(lim.v_max)
  uv = s.reshape(T, -1, 2)
  out_img = (np.any(np.abs(uv[..., 0]) > scene.width / 2, -1) | np.any(np.abs(uv[..., 1]) > scene.height / 2, -1)
             | np.any(Z <= 0, -1))
  runaway = np.any(~np.isfinite(qd), -1) | np.any(np.abs(qd) > RUNAWAY * v_max, -1)
  bad = out_img | runaway
  fail = int(np.argmax(bad)) if bad.any() else None
  qn = np.asarray(qpjax.baselines.normalized_joints(lim, jnp.asarray(q)))
  s_star = np.asarray(ep.s_star)
  success = bool(m.success) and fail is None
  summary = dict(
      success=success, fail_step=fail,
      fail_reason=None if fail is None else ("feature left the image" if out_img[fail] else "runaway command"),
      conv_step=int(m.conv_step) if bool(m.converged) else None,
      conv_time_s=float(m.conv_time) if bool(m.converged) else None,
      final_err_px=float(m.final_err),
      max_norm_q=np.abs(qn).max(0).round(4).tolist(), max_norm_q4=float(qn[:, 3].max()),
      limit_hits=int(np.sum(m.limit_hits)), limit_hits_per_joint=np.asarray(m.limit_hits).tolist(),
      worst_crossing_rad=float(np.max(m.worst_crossing)),
      max_norm_qd_cmd=float(np.max(np.abs(qd) / v_max)),
      line_dev_max_px=np.asarray(m.line_dev_max).round(2).tolist(), out_of_image_steps=int(m.out_of_image))
  # desired vs achieved image velocity (8.2): desired b = -lam (s - s*), achieved (s[t+1] - s[t]) / h
  des = -case.lam * (s - s_star)
  ach = np.diff(s, axis=0) / case.h
  trace = dict(q=q, qd=qd, s=s, qn=qn, dv=np.linalg.norm(des[:-1] - ach, axis=-1),
               s0=s[0], s_star=s_star)
  return summary, trace


# ----------------------------------------------------------------------------------------------- PBVS


def robocatcher_episode(scene, ctrl, limits, true, q0, h, T):
  """Jittable PBVS episode on the kinematic plant (ramp integration): per-step traces."""

  def step(c, t):
    q, qd_real, qd_cmd = c
    k = kinematics(scene.robot, q)
    time_s = t * h
    p_car, v_car = robocatcher.car_state(scene, time_s)
    target = p_car + jnp.array([0.0, 0.0, 1.0]) * scene.height
    A, b = qpjax.servo.pbvs_task(k.pos, k.rot, k.jac, target, scene.lam, v_target=v_car)
    qd, info = ctrl(limits, q, qd_cmd, A, b, h, J=k.jac)
    q_new, qd_new, ev = kinematic_step(true, q, qd_real, qd, h)
    rec = dict(q=q, qd=qd, tool=k.pos, axis=k.rot[:, 2], car=p_car, dist=jnp.linalg.norm(k.pos - target),
               hit=ev.hit, crossing=ev.crossing)
    return (q_new, qd_new, qd), rec

  z = jnp.zeros_like(q0)
  _, rec = jax.lax.scan(step, (q0, z, z), jnp.arange(T))
  return rec


def run_robocatcher(case: S.RoboCatcherCase, name: str, T: int, robot, cache: dict) -> tuple[dict, dict]:
  scene = robocatcher.make_robocatcher_scene(robot, center=case.center, radius=case.radius, omega=case.omega,
                                             phase=case.phase, height=case.height, lam=case.lam)
  true = S.plant_limits(robot.limits, case.plant)
  fn = jax.jit(functools.partial(robocatcher_episode, ctrl=controller(name), h=case.h, T=T))
  rec = jax.tree_util.tree_map(np.asarray, fn(scene, limits=robot.limits, true=true,
                                              q0=jnp.asarray(case.q0, float)))
  v_max = np.asarray(robot.limits.v_max)
  qd = rec["qd"]
  bad = np.any(~np.isfinite(qd), -1) | np.any(np.abs(qd) > RUNAWAY * v_max, -1)
  fail = int(np.argmax(bad)) if bad.any() else None
  # reachability of the target point: wrist centre (0.08 m above the tool) within 0.95 m of the shoulder
  tgt = rec["car"] + np.array([0, 0, case.height])
  wrist = tgt + np.array([0, 0, 0.08])
  reach = np.linalg.norm(wrist - np.array([0, 0, 0.315]), axis=-1) < 0.95
  dist = rec["dist"]
  upto = fail if fail is not None else T
  inr = reach[:upto] & (np.arange(upto) > 200)  # after the initial approach
  qn = np.asarray(qpjax.baselines.normalized_joints(robot.limits, jnp.asarray(rec["q"])))
  summary = dict(
      success=fail is None and bool(dist[-1] < 0.02), fail_step=fail,
      fail_reason=None if fail is None else "runaway command (abort)",
      final_dist_m=float(dist[-1]),
      mean_dist_in_reach_m=float(dist[:upto][inr].mean()) if inr.any() else None,
      max_dist_in_reach_m=float(dist[:upto][inr].max()) if inr.any() else None,
      max_norm_q=np.abs(qn).max(0).round(4).tolist(), max_norm_q4=float(np.abs(qn[:, 3]).max()),
      limit_hits=int(rec["hit"].sum()), limit_hits_per_joint=rec["hit"].sum(0).tolist(),
      worst_crossing_rad=float(rec["crossing"].max()), max_norm_qd_cmd=float(np.max(np.abs(qd) / v_max)))
  trace = dict(q=rec["q"], qd=qd, tool=rec["tool"], car=rec["car"], dist=dist, reach=reach, qn=qn)
  return summary, trace


# ----------------------------------------------------------------------------------------------- figures


def _plt():
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  return plt


def fig_image(traces: dict, path: str, title: str, fail: dict):
  plt = _plt()
  names = list(traces)
  fig, axs = plt.subplots(1, len(names), figsize=(2.6 * len(names), 2.4), sharex=True, sharey=True)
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
    ax.set_title(LABELS[n] + ("" if fail.get(n) is None else f"\n(fails at {fail[n]})"), fontsize=8)
    ax.tick_params(labelsize=6)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=80)
  plt.close(fig)


def fig_lines(series: dict, path: str, title: str, ylabel: str, hlines=(), xmax=None, ylim=None):
  plt = _plt()
  fig, ax = plt.subplots(figsize=(5.0, 2.8))
  for n, y in series.items():
    ax.plot(np.arange(len(y)), y, color=COLORS[n], lw=1.2, label=LABELS[n])
  for h in hlines:
    ax.axhline(h, color="k", lw=0.6, ls="--")
  if xmax:
    ax.set_xlim(0, xmax)
  if ylim:
    ax.set_ylim(*ylim)
  ax.set_xlabel("iteration", fontsize=8); ax.set_ylabel(ylabel, fontsize=8); ax.tick_params(labelsize=7)
  ax.set_title(title, fontsize=9); ax.legend(fontsize=6)
  fig.tight_layout()
  fig.savefig(path, dpi=80)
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
  fig.savefig(path, dpi=80)
  plt.close(fig)


# ----------------------------------------------------------------------------------------------- main


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                               formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
  ap.add_argument("--only", default=",".join(EXPERIMENTS),
                  help="comma-separated experiments among 8.1,8.2,8.3,8.4 (default: all)")
  ap.add_argument("--out", default="results/paper", help="output folder (default results/paper)")
  ap.add_argument("--controllers", default=",".join(CONTROLLER_NAMES), help="comma-separated controllers")
  ap.add_argument("--steps", type=float, default=1.0,
                  help="scale the default number of control steps of every experiment (default 1.0)")
  ap.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
  args = ap.parse_args(argv)
  only = [x.strip() for x in args.only.split(",") if x.strip()]
  for x in only:
    if x not in EXPERIMENTS:
      ap.error(f"unknown experiment {x!r}; choose among {EXPERIMENTS}")
  names = [x.strip() for x in args.controllers.split(",") if x.strip()]
  for n in names:
    if n not in qpjax.CONTROLLERS:
      ap.error(f"unknown controller {n!r}; choose among {tuple(qpjax.CONTROLLERS)}")
  os.makedirs(args.out, exist_ok=True)
  from tqdm import tqdm

  robot = load_pa10()
  steps = lambda T: max(2, int(round(T * args.steps)))
  cases = {"8.1": [S.JOINT_LIMITS], "8.2": [S.VELOCITY_LIMITS], "8.3": [S.SINGULARITY, S.SINGULARITY_UNLIMITED],
           "8.4": [S.ROBOCATCHER]}
  jobs = [(c, n) for e in only for c in cases[e] for n in names]
  results, traces, cache = {}, {}, {}
  t_start = time.time()
  for case, n in tqdm(jobs, desc="episodes", file=sys.stderr):
    t0 = time.time()
    if isinstance(case, S.IbvsCase):
      summ, tr = run_ibvs(case, n, steps(case.T), robot, cache)
    else:
      summ, tr = run_robocatcher(case, n, steps(case.T), robot, cache)
    summ["wall_s"] = round(time.time() - t0, 2)
    results.setdefault(case.name, {"title": case.title, "why": case.why, "T": steps(case.T), "h": case.h,
                                   "controllers": {}})["controllers"][n] = summ
    traces.setdefault(case.name, {})[n] = tr
  total = time.time() - t_start

  results["_meta"] = dict(total_wall_s=round(total, 1), controllers=names, steps_scale=args.steps,
                          jax=jax.__version__, backend=jax.default_backend())
  with open(os.path.join(args.out, "summary.json"), "w") as f:
    json.dump(results, f, indent=1)
  np.savez_compressed(os.path.join(args.out, "traces.npz"),
                      **{f"{c}/{n}/{k}": v for c, d in traces.items() for n, t in d.items() for k, v in t.items()
                         if isinstance(v, np.ndarray)})
  if not args.no_figures:
    for cname, trs in traces.items():
      fail = {n: results[cname]["controllers"][n]["fail_step"] for n in trs}
      title = results[cname]["title"]
      p = lambda suffix: os.path.join(args.out, f"{cname}_{suffix}.png")
      if cname == "robocatcher":
        fig_floor(trs, p("floor"), "8.4 tool and car paths (floor plane)", fail)
        fig_lines({n: np.where(np.arange(len(t["dist"])) <= (fail[n] if fail[n] is not None else 1 << 30),
                               t["dist"], np.nan) for n, t in trs.items()},
                  p("distance"), "8.4 tool - target distance", "distance [m]")
        fig_lines({n: t["qn"][:, 3] for n, t in trs.items()}, p("joint4"), "8.4 E1 (joint 4)",
                  "normalised position", hlines=(-1, 1, 0.8))
        continue
      fig_image(trs, p("image"), title, fail)
      if cname in ("joint_limits", "velocity_limits"):
        fig_lines({n: t["qn"][:, 3] for n, t in trs.items()}, p("joint4"), title.split("(")[0] + ": joint 4",
                  "normalised position", hlines=(1.0, 0.8))
      if cname == "velocity_limits":
        fig_lines({n: t["dv"] for n, t in trs.items()}, p("velocity_error"),
                  "8.2 |desired - achieved| image velocity", "[px/s]", xmax=min(300, len(next(iter(trs.values()))["dv"])))
      if cname.startswith("singularity"):
        v1 = float(robot.limits.v_max[0])
        ys = {n: t["qd"][:, 0] / v1 for n, t in trs.items()}
        fig_lines(ys, p("joint1_velocity"), title.split("(")[0] + ": joint 1", "normalised velocity",
                  hlines=(-1, 1), ylim=(-20, 20) if cname == "singularity_unlimited" else None)
  # the table
  print(f"{'experiment':<22}{'controller':<18}{'ok':<4}{'fail@':>7}{'conv@':>7}{'max q4~':>9}{'hits':>6}"
        f"{'cross':>9}{'max|qd|/v':>11}")
  for cname, r in results.items():
    if cname.startswith("_"):
      continue
    for n, sm in r["controllers"].items():
      print(f"{cname:<22}{n:<18}{'Y' if sm['success'] else 'n':<4}{str(sm['fail_step']):>7}"
            f"{str(sm.get('conv_step')):>7}{sm['max_norm_q4']:>9.3f}{sm['limit_hits']:>6}"
            f"{sm['worst_crossing_rad']:>9.2e}{sm['max_norm_qd_cmd']:>11.2f}")
  print(f"total {total:.1f} s; outputs in {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
