"""Obstacle scene: penetrations of the side table and the wall with and without the distance rows (#19 item 4).

    python -m experiments.obstacles                                   # CPU-sized default, 256 episodes
    python -m experiments.obstacles --episodes 512 --controllers qp,qp@dist

The PA10 IBVS episodes of the sweep (`envs.sampling`, the default mixture: a quarter each with a blocking limit,
a start near a limit, a target near the boundary singularity, gains up to 12 / s; true accelerations 0.5-2 x the
estimates, noise, latency, depth and focal errors) run on the obstacle scene (`envs.distance.load_pa10_obstacles`:
a side table and a wall that the simulator never touches) with each controller of --controllers: a
`qpjax.CONTROLLERS` key, for "qp" optionally rows models as in the sweep (`experiments.sweep.check_controllers`):
"@dist" (the distance rows, `envs.distance.ROWS_MODELS`) or "@fov+dist" (the field-of-view rows stacked on
them, `envs.runner.stack_rows`). After each run the signed
distance of every link-obstacle pair (`envs.distance.distances`) is evaluated at the start of every period
(steps 0..T-1, the traces). Episodes that start within 2 d_s of an obstacle are left out (counted). Outputs:
OUT/obstacles.md (the table, the settings, the machine), OUT/obstacles.json (the rows and every episode's
closest approach per controller), OUT/obstacles.png (the distribution of the closest approach per controller;
--fig copies it, e.g. to docs/figures/obstacles_cpu.png).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import shutil
import sys
import time

import numpy as np

from experiments import _cli
from qpjax.errors import QpjaxError

PROG = "python -m experiments.obstacles"
_S = _cli.setting


@dataclasses.dataclass(frozen=True)
class ObstaclesConfig:
  """The settings of the obstacle-scene measurement (`python -m experiments.obstacles --help`)."""

  controllers: str = _S("qp,qp@dist,qp@fov+dist,inverse_jacobian,wln,gpm,iterative_gpm",
                        "comma-separated controllers: qpjax.CONTROLLERS keys, qp optionally with rows models, e.g. @dist or "
                        "@fov+dist",
                        sep=",")
  episodes: int = _S(256, "episodes (one batch)")
  steps: int = _S(100, "control steps T")
  seed: int = _S(0, "sampling seed")
  preset: str = _S("mixture", "sampling: mixture (envs.sampling.MIXTURE, the sweep's default) or plain "
                   "(envs.sampling.DEFAULTS)", choices=("mixture", "plain"))
  out: str = _S("results/obstacles", "output folder")
  fig: str = _S("", "also copy the PNG here (e.g. docs/figures/obstacles_cpu.png)")


CLI = _cli.Program(ObstaclesConfig, PROG, __doc__.split("\n\n")[0])


def build_parser():
  """The argparse parser generated from the settings dataclass (`_cli.Program`)."""
  return CLI.parser()


def parse_args(argv=None) -> ObstaclesConfig:
  """The resolved settings.

  Raises:
    SystemExit(2): a malformed flag. QpjaxError: a count below 1, an unknown controller or rows model.
  """
  from experiments import sweep
  r = CLI.parse(argv)
  r.at_least(episodes=1, steps=1)
  names = [c.strip() for c in r.settings.controllers.split(",") if c.strip()]
  sweep.check_controllers(names, r.where("controllers"))
  for n in names:
    extra = sorted(set(sweep.model_kinds(sweep.split_controller(n)[1])) - {"rows"})
    if extra:
      raise QpjaxError(f"{r.where('controllers')} {n}: this program runs the kinematic plant: rows models only, "
                       f"not {' or '.join(extra)} models")
  return r.settings


def measure(args: ObstaclesConfig) -> tuple[list[dict], dict]:
  """One row per controller: the counts and the timings (module docstring)."""
  import jax
  import jax.numpy as jnp

  from tqdm import tqdm

  import qpjax
  from envs import distance, ibvs, runner, sampling
  from experiments import sweep

  robot = distance.load_pa10_obstacles()
  scene = ibvs.make_ibvs_scene(robot)
  geom = distance.distance_geometry(robot.mj_model)
  over = dict(sampling.MIXTURE) if args.preset == "mixture" else {}
  cfg = sampling.make_config(**over)
  sampling.check_config(scene, cfg)
  eps, _ = sampling.make_sampler(scene, cfg)(jax.random.PRNGKey(args.seed), jnp.arange(args.episodes))
  dist = jax.jit(jax.vmap(jax.vmap(lambda q: distance.distances(robot, geom, q).d)))
  d_s = distance.ROWS_MODELS["dist"]["d_s"]
  rows = []
  bar = tqdm([c.strip() for c in args.controllers.split(",") if c.strip()], desc="controllers (compile + run)")
  for name in bar:
    bar.set_postfix_str(name)
    ctrl, spec = sweep.split_controller(name)
    rows_model = sweep.controller_models(robot, spec)[2]
    fn = jax.jit(jax.vmap(lambda e, ctrl=ctrl, rows_model=rows_model: runner.run_episode(
        scene, qpjax.CONTROLLERS[ctrl], e, T=args.steps, stride=1, rows_model=rows_model)))
    t = time.time()
    exe = fn.lower(eps).compile()
    comp = time.time() - t
    t = time.time()
    m, tr = jax.block_until_ready(exe(eps))
    run = time.time() - t
    d = np.asarray(dist(tr.q)).min(-1)  # (B, T): the closest pair at each period
    clear = d[:, 0] > 2 * d_s
    low = d.min(1)[clear]
    hits = (np.asarray(m.limit_hits).sum(-1) > 0)[clear]
    row = dict(controller=name, episodes=int(clear.sum()), left_out=int((~clear).sum()),
               penetrating=int((low < 0).sum()), worst_depth_mm=float(max(0.0, -low.min()) * 1e3),
               below_d_s=int((low < d_s).sum()), success=float(np.asarray(m.success)[clear].mean()),
               limit_hit=int(hits.sum()), out_of_image=int((np.asarray(m.out_of_image)[clear] > 0).sum()),
               nonfinite=int((np.asarray(m.nonfinite)[clear] > 0).sum()),
               episodes_per_s=args.episodes / run, compile_s=comp,
               closest_m=[float(x) for x in low])  # per kept episode, in episode order
    rows.append(row)
    bar.write(f"{name:16s} " + " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                     for k, v in row.items() if k not in ("controller", "closest_m")), file=sys.stderr)
  info = dict(date=datetime.datetime.now().astimezone().isoformat(timespec="seconds"), cpu_count=os.cpu_count(),
              loadavg=list(os.getloadavg()), backend=jax.default_backend(), jax=jax.__version__,
              python=platform.python_version(), d_s=d_s, d_i=distance.ROWS_MODELS["dist"]["d_i"],
              xi=distance.ROWS_MODELS["dist"]["xi"])
  return rows, info


def table(rows, info, args) -> str:
  """The markdown report."""
  lines = ["# Obstacle scene (experiments/obstacles.py)", "",
           f"{args.episodes} episodes ({args.preset} sampling, seed {args.seed}), T = {args.steps}, obstacle scene "
           f"(side table, wall); rows d_s = {info['d_s']} m, d_i = {info['d_i']} m, xi = {info['xi']} m/s; "
           f"{info['date']}, {info['backend']} ({info['cpu_count']} cores, load average "
           f"{', '.join(f'{x:.1f}' for x in info['loadavg'])}), jax {info['jax']}", "",
           "| controller | episodes | penetrating | worst depth [mm] | closer than d_s | success | limit-hit | "
           "out-of-image | episodes/s (compile s) |", "|---|---|---|---|---|---|---|---|---|"]
  for r in rows:
    lines.append(f"| {r['controller']} | {r['episodes']} | {r['penetrating']} | {r['worst_depth_mm']:.1f} | "
                 f"{r['below_d_s']} | {r['success']:.3f} | {r['limit_hit']} | {r['out_of_image']} | "
                 f"{r['episodes_per_s']:.3g} ({r['compile_s']:.0f}) |")
  left = rows[0]["left_out"] if rows else 0
  lines += ["", f"Left out: {left} episodes that start within 2 d_s of an obstacle. Distances at the start of every "
            "period (steps 0..T-1).", ""]
  return "\n".join(lines)


def plot(rows, info, args, path) -> None:
  """The closest approach of each episode (min over the link-obstacle pairs and the periods), one empirical
  distribution per controller, with the penetration line (0) and the rows' safety distance d_s."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=150)
  for r in rows:
    d = np.sort(np.asarray(r["closest_m"])) * 1e3
    ax.step(d, np.arange(1, d.size + 1) / max(d.size, 1), where="post",
            label=f"{r['controller']} ({r['penetrating']} penetrating)", lw=1.8 if r["controller"].startswith("qp")
            else 1.0, ls="-" if r["controller"].startswith("qp") else "--")
  ax.axvline(0.0, color="k", lw=0.8)
  ax.axvline(1e3 * info["d_s"], color="grey", lw=0.8, ls=":")
  ax.text(1e3 * info["d_s"], 0.02, " d_s", color="grey", fontsize=8)
  ax.set_xlim(-100, 400)
  ax.set_xlabel("closest approach of a link to the table or the wall over the episode [mm] (< 0: penetration)")
  ax.set_ylabel("fraction of episodes")
  ax.set_title(f"Obstacle scene: {rows[0]['episodes'] if rows else 0} episodes ({args.preset}, seed {args.seed}, "
               f"T = {args.steps}), {info['backend']}", fontsize=9)
  ax.legend(fontsize=7, loc="lower right")
  ax.grid(alpha=0.3)
  fig.tight_layout()
  fig.savefig(path)
  plt.close(fig)


def _main(argv=None) -> int:
  args = parse_args(argv)
  import jax
  jax.config.update("jax_enable_x64", True)
  rows, info = measure(args)
  os.makedirs(args.out, exist_ok=True)
  with open(os.path.join(args.out, "obstacles.json"), "w") as fh:
    json.dump(dict(machine=info, args=_cli.to_json(args), rows=rows), fh, indent=1)
  md = table(rows, info, args)
  with open(os.path.join(args.out, "obstacles.md"), "w") as fh:
    fh.write(md)
  png = os.path.join(args.out, "obstacles.png")
  plot(rows, info, args, png)
  if args.fig:
    os.makedirs(os.path.dirname(args.fig) or ".", exist_ok=True)
    shutil.copyfile(png, args.fig)
  print(md)
  return 0


def main(argv=None) -> int:
  """The command line; bad input ends in one line `python -m experiments.obstacles: error: ...`, status 2."""
  return _cli.guarded(_main, PROG, argv)


if __name__ == "__main__":
  sys.exit(main())
