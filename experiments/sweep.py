"""Monte Carlo robustness sweep (SPEC section 9): every controller on the SAME randomised IBVS episodes.

    python -m experiments.sweep                          # CPU-sized default, all controllers
    python -m experiments.sweep --episodes 100000 --controllers qp --out results/sweep_1e5 \
        --set accel_ratio_min=1 accel_ratio_max=1                       # exact acceleration estimates
    python -m experiments.sweep --config sweep.json      # a JSON file of the same keys
    python -m experiments.sweep --report-only --out results/sweep

Episodes come from `envs.sampling` (start / target configuration, focal-length error, depth-estimate
error, feature noise, one-step latency, true / estimated acceleration limits, payload, control period);
episode i depends only on (--seed, i). The runner is `envs.runner.run_episode` (jit + vmap + scan).

Controller names are keys of `qpjax.CONTROLLERS`, optionally with models after '@', joined by '+': "qp@torque"
runs the QP controller with configuration-dependent acceleration limits (the torque-feasible box at the current
state, `envs.dynamics.LIMITS_MODELS`: torque, torque80 / torque50 = 0.8 / 0.5 x the box, torque_cap = the box
capped by the constant estimate) on the same episodes as "qp" with the constant estimates; "qp@lag" runs the
lag-aware bound (`envs.dynamics.SERVO_MODELS`: lag = the servos' lag matrix, the measured velocity and a
disturbance observer; lagdiag, lagonly = ablations; docs/lag_bounds.md); "qp@torque+lag" both.

Chunked and resumable: the episodes are processed in chunks of --chunk; each chunk's per-episode metrics
are written atomically (temp file + os.replace) to OUT/chunks/<controller>/chunk_00012.npz. A restarted
run skips the chunks that exist, so an interrupted and resumed sweep equals an uninterrupted one.
OUT/config.json stamps the settings that define the episodes; resuming with other settings is an error
(--controllers may change: new controllers get their own chunks).

Sharding: each chunk is padded to a multiple of the device count and sharded over all devices
(`envs.sharding`: 1-D mesh on the episode axis, shard_map, no communication).
Multi-host: start the same command on every host with --distributed (`jax.distributed.initialize()`
reads the coordinator address / process count / id from the cluster environment, e.g. SLURM, or from
JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID); every process samples and runs its shard of
each chunk, results are all-gathered, and process 0 writes the files (OUT must be on a shared disk only
for resuming from another host).

Outputs in OUT (also rebuilt by --report-only): report.md (summary table), summary.json, episodes.csv and
episodes.json (every episode's factors and metrics, per controller), success_vs_<factor>.png,
conv_time_hist.png, timing.json (compile and run seconds, episodes/s per controller, devices).

Compiled programs are cached on disk (--cache-dir, jax's persistent compilation cache), so a second
run with the same shapes skips compilation.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import functools
import json
import math
import os
import sys
import tempfile
import time

import numpy as np

DEFAULTS = dict(episodes=512, steps=150, chunk=256, plant="kinematic", substeps=0,
                controllers="qp,inverse_jacobian,wln,gpm,iterative_gpm", out="results/sweep", seed=0, tol_px=1.0,
                float32=False, cache_dir=os.path.expanduser("~/.cache/qpjax/xla"), compile_workers=2,
                max_chunks=0, distributed=False, sampling={})

FACTORS = ("accel_ratio", "depth_scale", "focal_scale", "noise_std", "latency", "payload", "h", "start_err",
           "block")
STAMP_KEYS = ("episodes", "steps", "chunk", "plant", "substeps", "seed", "tol_px", "float32")


def parse_args(argv=None) -> argparse.Namespace:
  """Flags override the JSON --config file, which overrides DEFAULTS."""
  p = argparse.ArgumentParser(prog="python -m experiments.sweep", description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--config", help="JSON file with any of the keys below (and 'sampling': {field: value})")
  p.add_argument("--episodes", type=int, help=f"number of episodes (default {DEFAULTS['episodes']})")
  p.add_argument("--steps", type=int, help=f"control steps T per episode (default {DEFAULTS['steps']})")
  p.add_argument("--chunk", type=int, help=f"episodes per chunk (default {DEFAULTS['chunk']})")
  p.add_argument("--plant", choices=("kinematic", "dynamic"), help="kinematic (ramp) or dynamic (MJX)")
  p.add_argument("--substeps", type=int, help="dynamic plant physics steps per period (0: ceil(h_max/2ms))")
  p.add_argument("--controllers", help=f"comma-separated names (default {DEFAULTS['controllers']})")
  p.add_argument("--out", help=f"output folder (default {DEFAULTS['out']})")
  p.add_argument("--seed", type=int, help="PRNG seed of the episode stream (default 0)")
  p.add_argument("--tol-px", dest="tol_px", type=float, help="success tolerance [px] (default 1)")
  p.add_argument("--float32", action="store_true", default=None, help="single precision (default: float64)")
  p.add_argument("--cache-dir", dest="cache_dir", help="persistent compilation cache ('' = off)")
  p.add_argument("--compile-workers", dest="compile_workers", type=int, help="parallel compiles (default 2)")
  p.add_argument("--max-chunks", dest="max_chunks", type=int,
                 help="stop after writing this many chunk files (0 = all; for tests / time slicing)")
  p.add_argument("--distributed", action="store_true", default=None, help="multi-host: jax.distributed.initialize()")
  p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                 help="envs.sampling.SamplingConfig overrides, e.g. accel_ratio_min=1 noise_max=0")
  p.add_argument("--report-only", action="store_true", help="only rebuild the report from OUT/chunks")
  a = p.parse_args(argv)
  cfg = dict(DEFAULTS)
  cfg["sampling"] = {}
  if a.config:
    with open(a.config) as fh:
      user = json.load(fh)
    unknown = set(user) - set(DEFAULTS)
    if unknown:
      p.error(f"unknown key(s) in {a.config}: {sorted(unknown)}")
    cfg.update(user)
  for k in DEFAULTS:
    v = getattr(a, k, None)
    if v is not None and k != "sampling":
      cfg[k] = v
  samp = dict(cfg.get("sampling") or {})
  for item in a.set:
    if "=" not in item:
      p.error(f"--set expects FIELD=VALUE, got {item!r}")
    k, v = item.split("=", 1)
    samp[k] = float(v)
  cfg["sampling"] = samp
  if isinstance(cfg["controllers"], (list, tuple)):
    cfg["controllers"] = ",".join(cfg["controllers"])
  ns = argparse.Namespace(**cfg, report_only=a.report_only)
  for k in ("episodes", "steps", "chunk"):
    if getattr(ns, k) < 1:
      p.error(f"--{k} must be >= 1")
  return ns


# ----------------------------------------------------------------------------------------------- running

def _atomic_savez(path: str, **arrays) -> None:
  d = os.path.dirname(path)
  os.makedirs(d, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp_", suffix=".npz")
  try:
    with os.fdopen(fd, "wb") as fh:
      np.savez(fh, **arrays)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def _atomic_write_text(path: str, text: str) -> None:
  d = os.path.dirname(path) or "."
  os.makedirs(d, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp_")
  with os.fdopen(fd, "w") as fh:
    fh.write(text)
  os.replace(tmp, path)


def chunk_path(out: str, controller: str, c: int) -> str:
  return os.path.join(out, "chunks", controller, f"chunk_{c:05d}.npz")


def run(args: argparse.Namespace) -> dict:
  """Run (or resume) the sweep; returns the timing dict. Writes chunks, timing.json and the report."""
  import jax
  if args.distributed:
    from envs import sharding as _sh
    _sh.initialize_distributed()
  jax.config.update("jax_enable_x64", not args.float32)
  if args.cache_dir:
    jax.config.update("jax_compilation_cache_dir", args.cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  import jax.numpy as jnp
  from tqdm import tqdm

  import qpjax
  from envs import ibvs, plants, runner, sampling, sharding
  from qpjax.errors import QpjaxError

  from envs import dynamics
  names = [c for c in args.controllers.split(",") if c]
  split = {c: (c.split("@", 1) + [None])[:2] for c in names}
  scene = ibvs.make_ibvs_scene()
  models = {}
  bad = [c for c, (ctrl, _) in split.items() if ctrl not in qpjax.CONTROLLERS]
  if bad or not names:
    raise QpjaxError(f"unknown controller(s) {bad}; known: {sorted(qpjax.CONTROLLERS)}, optionally "
                     f"'@' + models joined by '+': limits models {sorted(dynamics.LIMITS_MODELS)}, servo "
                     f"models {sorted(dynamics.SERVO_MODELS)} (QP only)")
  for c, (ctrl, spec) in split.items():
    models[c] = dynamics.make_models(scene.robot, spec)
    if models[c][1] is not None and qpjax.CONTROLLERS[ctrl] is not qpjax.qp_control:
      raise QpjaxError(f"controller {c!r}: servo models (lag) need the QP controller")
  cfg = sampling.make_config(**args.sampling)
  sampling.check_config(scene, cfg)
  substeps = args.substeps or max(1, math.ceil(float(cfg.h_max) / 0.002 - 1e-9))
  plant = (plants.kinematic_plant("ramp") if args.plant == "kinematic"
           else plants.dynamic_plant(scene.robot, n_substeps=substeps))

  stamp = {k: getattr(args, k) for k in STAMP_KEYS}
  stamp["substeps"] = substeps if args.plant == "dynamic" else 0
  stamp["sampling"] = sampling.config_to_dict(cfg)
  main_proc = jax.process_index() == 0
  os.makedirs(args.out, exist_ok=True)
  stamp_path = os.path.join(args.out, "config.json")
  if os.path.exists(stamp_path):
    with open(stamp_path) as fh:
      old = json.load(fh)
    old.pop("controllers", None)
    if old != json.loads(json.dumps(stamp)):
      raise QpjaxError(f"{stamp_path} was written with other settings; use another --out or delete it:\n"
                       f"  old {old}\n  new {stamp}")
  if main_proc:
    _atomic_write_text(stamp_path, json.dumps({**stamp, "controllers": names}, indent=1))

  mesh = sharding.episode_mesh()
  B = sharding.padded_size(args.chunk, mesh)
  key = jax.random.PRNGKey(args.seed)
  sampler = sharding.shard_batched(lambda k, idx: sampling.sample_episodes(scene, cfg, k, idx), mesh,
                                   n_replicated=1)
  runners = {n: sharding.shard_batched(jax.vmap(functools.partial(
      runner.run_episode, scene, qpjax.CONTROLLERS[split[n][0]], T=args.steps, plant=plant, tol_px=args.tol_px,
      limits_model=models[n][0], servo_model=models[n][1])), mesh)
      for n in names}

  n_chunks = -(-args.episodes // args.chunk)
  todo = [(c, [n for n in names if not os.path.exists(chunk_path(args.out, n, c))]) for c in range(n_chunks)]
  todo = [(c, ns) for c, ns in todo if ns]
  timing = {n: dict(compile_s=0.0, run_s=0.0, episodes=0) for n in names}
  timing["_sampler"] = dict(compile_s=0.0, run_s=0.0, episodes=0)
  compiled, futures = {}, {}
  pool = concurrent.futures.ThreadPoolExecutor(max(1, args.compile_workers))

  def compile_one(fn, *a):
    t = time.perf_counter()
    c = fn.lower(*a).compile()
    return c, time.perf_counter() - t

  written = 0
  stopped = False
  bar = tqdm(total=sum(len(ns) for _, ns in todo), unit="chunk", desc="sweep", disable=not main_proc)
  t_all = time.perf_counter()
  for c, ns in todo:
    idx = sharding.global_array(np.arange(c * args.chunk, c * args.chunk + B, dtype=np.int32), mesh)
    if "_sampler" not in compiled:
      compiled["_sampler"], timing["_sampler"]["compile_s"] = compile_one(sampler, key, idx)
    t = time.perf_counter()
    eps, fac = compiled["_sampler"](key, idx)
    jax.block_until_ready(eps)
    timing["_sampler"]["run_s"] += time.perf_counter() - t
    valid = min(args.chunk, args.episodes - c * args.chunk)
    timing["_sampler"]["episodes"] += valid
    fac_np = sharding.gather(fac)
    for n in names:  # compile every controller still needed, in parallel threads
      if n not in compiled and n not in futures and any(n in x for _, x in todo):
        futures[n] = pool.submit(compile_one, runners[n], eps)
    for n in ns:
      if n not in compiled:
        bar.set_postfix_str(f"compiling {n}")
        compiled[n], timing[n]["compile_s"] = futures.pop(n).result()
      bar.set_postfix_str(n)
      t = time.perf_counter()
      m, _ = compiled[n](eps)
      jax.block_until_ready(m)
      timing[n]["run_s"] += time.perf_counter() - t
      timing[n]["episodes"] += valid
      m = sharding.gather(m)
      if main_proc:
        arrays = {f"m_{k}": np.asarray(v)[:valid] for k, v in m._asdict().items()}
        arrays.update({f"f_{k}": np.asarray(v)[:valid] for k, v in fac_np._asdict().items()})
        arrays["index"] = np.arange(c * args.chunk, c * args.chunk + valid)
        _atomic_savez(chunk_path(args.out, n, c), **arrays)
      written += 1
      bar.update(1)
      if args.max_chunks and written >= args.max_chunks:
        stopped = True
        break
    if stopped:
      break
  bar.close()
  pool.shutdown(wait=True, cancel_futures=True)
  for n in names + ["_sampler"]:
    tm = timing[n]
    tm["episodes_per_s"] = tm["episodes"] / tm["run_s"] if tm["run_s"] > 0 else None
  timing["_total_s"] = time.perf_counter() - t_all
  timing["_devices"] = dict(count=jax.device_count(), processes=jax.process_count(),
                            kind=jax.devices()[0].device_kind, platform=jax.devices()[0].platform,
                            cpu_count=os.cpu_count())
  timing["_complete"] = not stopped
  if main_proc:
    _atomic_write_text(os.path.join(args.out, "timing.json"), json.dumps(timing, indent=1))
    if not stopped:
      write_report(args.out, names, n_episodes=args.episodes)
  return timing


# ----------------------------------------------------------------------------------------------- report

def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
  """Wilson score interval of a binomial proportion k / n (default 95 %)."""
  if n == 0:
    return (0.0, 1.0)
  p = k / n
  den = 1 + z * z / n
  centre = (p + z * z / (2 * n)) / den
  half = z / den * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
  return (max(0.0, centre - half), min(1.0, centre + half))


def load_chunks(out: str, controller: str) -> dict[str, np.ndarray]:
  """All chunks of one controller concatenated in episode order (keys: index, m_<metric>, f_<factor>)."""
  d = os.path.join(out, "chunks", controller)
  files = sorted(f for f in os.listdir(d) if f.startswith("chunk_") and f.endswith(".npz")) if os.path.isdir(d) else []
  if not files:
    return {}
  parts = []
  for f in files:
    with np.load(os.path.join(d, f)) as z:
      parts.append({k: z[k] for k in z.files})
  return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def episode_table(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
  """Scalar columns per episode (vectors reduced: totals / maxima over joints or points)."""
  m = lambda k: data[f"m_{k}"]
  cols = {"index": data["index"]}
  for k in FACTORS + ("start_fallback", "target_fallback"):
    if f"f_{k}" in data:  # older chunks lack newer factors
      cols[k] = data[f"f_{k}"]
  cols.update(success=m("success"), converged=m("converged"), conv_step=m("conv_step"),
              conv_time=m("conv_time"), final_err=m("final_err"), mean_sq_err=m("mean_sq_err"),
              limit_hits=m("limit_hits").sum(-1), worst_crossing=m("worst_crossing").max(-1),
              crossing_sum=m("crossing_sum"), vel_violation=m("vel_violation").max(-1),
              acc_violation=m("acc_violation").max(-1), line_dev_max=m("line_dev_max").max(-1),
              line_dev_mean=m("line_dev_mean").mean(-1), out_of_image=m("out_of_image"),
              nonfinite=m("nonfinite"), fallbacks=m("fallbacks"))
  if "m_track_error" in data:  # chunks written before the metric existed lack it
    cols["track_error"] = m("track_error").max(-1)
  if "m_saturation" in data:
    cols["saturation"] = m("saturation").max(-1)
  return cols


VIOL_TOL = 1e-9  # violations below this [rad/s, rad/s^2] are rounding


def crossing_breakdown(data: dict[str, np.ndarray]) -> dict:
  """Where the crossings happen (per joint; at the blocked joint or elsewhere; with torque saturation)."""
  wc = data["m_worst_crossing"]
  crossed = wc > VIOL_TOL
  out = dict(episodes_by_joint=crossed.sum(0).tolist(), worst_by_joint_rad=wc.max(0).tolist())
  if "f_block" in data:
    at_block = np.zeros_like(crossed)
    blk = data["f_block"]
    rows = np.nonzero(blk >= 0)[0]
    at_block[rows, blk[rows]] = True
    out.update(at_blocked_joint=int((crossed & at_block).sum()), at_other_joints=int((crossed & ~at_block).sum()))
  if "m_saturation" in data:
    out["crossed_joints_saturated"] = int((crossed & (data["m_saturation"] > 0)).sum())
    out["saturated_episodes"] = int((data["m_saturation"] > 0).any(-1).sum())
  return out


def summarize(cols: dict[str, np.ndarray]) -> dict:
  n = int(cols["success"].size)
  k = int(cols["success"].sum())
  lo, hi = wilson(k, n)
  conv = cols["conv_time"][cols["converged"].astype(bool)]
  hits = cols["limit_hits"]
  return dict(
      episodes=n, success=k / n if n else float("nan"), success_ci95=[lo, hi],
      median_conv_time_s=float(np.median(conv)) if conv.size else None,
      converged=int(cols["converged"].sum()),
      limit_hit_episodes=int((hits > 0).sum()), limit_hit_steps=int(hits.sum()),
      crossing_episodes=int((cols["worst_crossing"] > 0).sum()),
      worst_crossing_max_rad=float(cols["worst_crossing"].max()) if n else 0.0,
      vel_violation_episodes=int((cols["vel_violation"] > VIOL_TOL).sum()),
      vel_violation_max=float(cols["vel_violation"].max()) if n else 0.0,
      acc_violation_episodes=int((cols["acc_violation"] > VIOL_TOL).sum()),
      acc_violation_max=float(cols["acc_violation"].max()) if n else 0.0,
      nonfinite_episodes=int((cols["nonfinite"] > 0).sum()), nonfinite_steps=int(cols["nonfinite"].sum()),
      out_of_image_episodes=int((cols["out_of_image"] > 0).sum()),
      fallback_steps=int(cols["fallbacks"].sum()),
      median_line_dev_max_px=float(np.median(cols["line_dev_max"])) if n else None,
      median_final_err_px=float(np.median(cols["final_err"])) if n else None,
      median_track_error=float(np.median(cols["track_error"])) if n and "track_error" in cols else None,
      p99_track_error=float(np.quantile(cols["track_error"], 0.99)) if n and "track_error" in cols else None,
      blocked_episodes=int((cols["block"] >= 0).sum()) if "block" in cols else 0,
      blocked_success=(float(cols["success"][cols["block"] >= 0].mean())
                       if "block" in cols and (cols["block"] >= 0).any() else None))


def _bins(x: np.ndarray, nb: int = 8):
  if np.unique(x).size <= 2:
    vals = np.unique(x)
    return [(v, x == v) for v in vals]
  edges = np.quantile(x, np.linspace(0, 1, nb + 1))
  edges = np.unique(edges)
  out = []
  for i in range(len(edges) - 1):
    sel = (x >= edges[i]) & ((x < edges[i + 1]) if i < len(edges) - 2 else (x <= edges[i + 1]))
    if sel.any():
      out.append((0.5 * (edges[i] + edges[i + 1]), sel))
  return out


def _plots(out: str, tables: dict[str, dict]) -> list[str]:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  files = []
  labels = dict(accel_ratio="true / estimated acceleration limit", depth_scale="depth estimate / true depth",
                focal_scale="focal estimate / true focal length", noise_std="feature noise std [px]",
                latency="one-step latency (0/1)", payload="payload [kg]", h="control period [s]",
                start_err="initial feature error [px]", block="blocked joint (-1: none)")
  for fac in FACTORS:
    if not all(fac in cols for cols in tables.values()):
      continue
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name, cols in tables.items():
      xs, ys, lo, hi = [], [], [], []
      for c, sel in _bins(np.asarray(cols[fac], float)):
        k, n = int(cols["success"][sel].sum()), int(sel.sum())
        w = wilson(k, n)
        xs.append(c), ys.append(k / n), lo.append(max(0.0, k / n - w[0])), hi.append(max(0.0, w[1] - k / n))
      ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=2, label=name)
    ax.set_xlabel(labels[fac])
    ax.set_ylabel("success rate (95% Wilson)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    f = f"success_vs_{fac}.png"
    fig.savefig(os.path.join(out, f), dpi=110)
    plt.close(fig)
    files.append(f)
  fig, ax = plt.subplots(figsize=(5, 3.5))
  allc = np.concatenate([c["conv_time"][c["converged"].astype(bool)] for c in tables.values()] + [np.zeros(1)])
  bins = np.linspace(0, max(float(allc.max()), 1e-3), 30)
  for name, cols in tables.items():
    ax.hist(cols["conv_time"][cols["converged"].astype(bool)], bins=bins, histtype="step", label=name)
  ax.set_xlabel("convergence time [s] (converged episodes)")
  ax.set_ylabel("episodes")
  ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(os.path.join(out, "conv_time_hist.png"), dpi=110)
  plt.close(fig)
  files.append("conv_time_hist.png")
  return files


def _fmt(x, spec=".3g") -> str:
  return "-" if x is None else format(x, spec)


def write_report(out: str, controllers=None, n_episodes: int | None = None) -> dict:
  """Build summary.json, episodes.csv/json, plots and report.md from OUT/chunks; returns the summary."""
  cdir = os.path.join(out, "chunks")
  if controllers is None:
    controllers = sorted(os.listdir(cdir)) if os.path.isdir(cdir) else []
  tables, breakdown = {}, {}
  for n in controllers:
    data = load_chunks(out, n)
    if data:
      tables[n] = episode_table(data)
      breakdown[n] = crossing_breakdown(data)
  summary = {n: {**summarize(t), "crossings": breakdown[n]} for n, t in tables.items()}
  _atomic_write_text(os.path.join(out, "summary.json"), json.dumps(summary, indent=1))
  # every episode, long format (controller column)
  header = ["controller"] + list(next(iter(tables.values())).keys()) if tables else ["controller"]
  lines = [",".join(header)]
  for n, t in tables.items():
    colv = [t[h] for h in header[1:]]
    for i in range(len(t["index"])):
      lines.append(",".join([n] + [repr(float(c[i])) if c.dtype.kind == "f" else str(int(c[i])) for c in colv]))
  _atomic_write_text(os.path.join(out, "episodes.csv"), "\n".join(lines) + "\n")
  _atomic_write_text(os.path.join(out, "episodes.json"), json.dumps(
      {n: {k: v.tolist() for k, v in t.items()} for n, t in tables.items()}))
  plots = _plots(out, tables) if tables else []
  timing = {}
  tpath = os.path.join(out, "timing.json")
  if os.path.exists(tpath):
    with open(tpath) as fh:
      timing = json.load(fh)
  cfgp = os.path.join(out, "config.json")
  stamp = json.load(open(cfgp)) if os.path.exists(cfgp) else {}
  md = ["# Monte Carlo robustness sweep", ""]
  if stamp:
    md += [f"Episodes {stamp.get('episodes')}, T = {stamp.get('steps')} steps, plant {stamp.get('plant')}, "
           f"seed {stamp.get('seed')}, success tolerance {stamp.get('tol_px')} px.", "",
           "Sampling: " + ", ".join(f"{k}={v}" for k, v in stamp.get("sampling", {}).items() if k != "q_home"),
           ""]
  md += ["| controller | episodes | success [95% CI] | median conv. time [s] | limit-hit episodes | "
         "crossing episodes (max [rad]) | vel. viol. episodes (max) | acc. viol. episodes (max) | "
         "non-finite episodes | out-of-image episodes | blocked: episodes (success) | "
         "track error median / p99 [rad/s] | episodes/s |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
  for n, s in summary.items():
    eps = (timing.get(n) or {}).get("episodes_per_s")
    mct = s["median_conv_time_s"]
    md.append(f"| {n} | {s['episodes']} | {s['success']:.3f} [{s['success_ci95'][0]:.3f}, "
              f"{s['success_ci95'][1]:.3f}] | {'-' if mct is None else f'{mct:.3f}'} | "
              f"{s['limit_hit_episodes']} | {s['crossing_episodes']} ({s['worst_crossing_max_rad']:.3g}) | "
              f"{s['vel_violation_episodes']} ({s['vel_violation_max']:.3g}) | "
              f"{s['acc_violation_episodes']} ({s['acc_violation_max']:.3g}) | {s['nonfinite_episodes']} | "
              f"{s['out_of_image_episodes']} | {s['blocked_episodes']} ({_fmt(s['blocked_success'])}) | "
              f"{_fmt(s['median_track_error'])} / {_fmt(s['p99_track_error'])} | "
              f"{'-' if eps is None else f'{eps:.0f}'} |")
  crossing_rows = [(n, b) for n, b in breakdown.items() if sum(b["episodes_by_joint"])]
  if crossing_rows:
    md += ["", "Where the crossings are (joint-episodes; a crossing counts at every joint that crossed):", "",
           "| controller | crossing episodes by joint | worst by joint [mrad] | at the blocked joint / other joints | "
           "crossed joints torque-saturated |", "|---|---|---|---|---|"]
    for n, b in crossing_rows:
      md.append(f"| {n} | {' / '.join(str(x) for x in b['episodes_by_joint'])} | "
                f"{' / '.join(f'{1e3 * x:.3g}' for x in b['worst_by_joint_rad'])} | "
                f"{b.get('at_blocked_joint', '-')} / {b.get('at_other_joints', '-')} | "
                f"{b.get('crossed_joints_saturated', '-')} |")
  if n_episodes is not None and any(s["episodes"] != n_episodes for s in summary.values()):
    md += ["", f"Incomplete: some controllers have fewer than {n_episodes} episodes."]
  if timing.get("_devices"):
    md += ["", f"Devices: {timing['_devices']}; total wall time of the last run {timing.get('_total_s', 0):.1f} s "
           "(episodes/s: run time only, compile excluded; see timing.json)."]
  md += ["", "Plots: " + ", ".join(f"[{p}]({p})" for p in plots), "",
         "Violations count episodes above 1e-9. Limit hits: steps at/over a true position limit (kinematic "
         "plant: stopped there); crossings: how far past it the command would have gone (kinematic) or went "
         "(dynamic). Blocked: episodes with a blocking position limit on the way to the target (success is "
         "then often impossible). Track error: max over steps and joints of |realised - commanded velocity| "
         "at the end of a period. 'ctrl@model': the controller with models joined by '+': configuration-"
         "dependent acceleration limits (envs.dynamics.LIMITS_MODELS: torque, ...) and the lag-aware bound's "
         "servo model (envs.dynamics.SERVO_MODELS: lag, lagdiag, lagonly; docs/lag_bounds.md)."]
  _atomic_write_text(os.path.join(out, "report.md"), "\n".join(md) + "\n")
  return summary


def main(argv=None) -> int:
  args = parse_args(argv)
  if args.report_only:
    write_report(args.out)
    print(open(os.path.join(args.out, "report.md")).read())
    return 0
  timing = run(args)
  if timing["_complete"]:
    print(open(os.path.join(args.out, "report.md")).read())
  else:
    print(f"stopped after --max-chunks {args.max_chunks}; rerun to resume", file=sys.stderr)
  return 0


if __name__ == "__main__":
  sys.exit(main())
