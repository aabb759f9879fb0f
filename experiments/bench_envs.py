"""Environment throughput: env-steps/s of the batched IBVS runner with the QP controller vs bare MJX.

The runner's physics and kinematics are `envs.multibody` (closed form, equal to MJX for hinge trees); the
bare-MJX rows measure MJX's general pipeline on the same robot.

    python -m experiments.bench_envs                         # CPU-sized defaults
    python -m experiments.bench_envs --sizes 1024,4096,16384,65536 --steps 100   # a GPU

For every batch size B of --sizes, side by side in one run (same robot, same dtype, same device):

* ``runner-qp-kinematic``: `envs.runner.make_runner(scene, qpjax.qp_control, plant=kinematic_plant("ramp"))`,
  one env step = observe (`envs.multibody` kinematics + Jacobian + projection) + IBVS task + QP solve + plant;
* ``runner-qp-dynamic``: the same with `envs.plants.dynamic_plant(robot, --substeps)` (h = --substeps x the
  MJCF timestep; one env step = --substeps `envs.multibody.step` calls, the physics of mjx.step);
* ``mjx-kinematics+jac``: bare `mjx.kinematics` + `mjx.com_pos` + `mjx.jac` at the flange, vmapped over B and
  scanned over T (each step's q depends on the previous Jacobian so nothing is hoisted);
* ``mjx-step``: bare `mjx.step` (velocity-servo ctrl, contacts off) vmapped over B, scanned over T x --substeps;
  its env-steps/s counts control periods (--substeps physics steps each) to compare with the dynamic runner,
  and the table also lists physics steps/s.

Each measurement: compile once (seconds reported), then --repeats timed calls of B x T env steps
(block_until_ready), the best is reported. Outputs: OUT/bench.md (table + machine), OUT/bench.json, and the
with ``--docs PATH`` also a copy of the table there (docs are updated on purpose:
``--docs docs/bench_envs.md``; default: none).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import sys
import time

import numpy as np

from experiments import _cli
from qpjax.errors import QpjaxError

KINDS = ("runner-qp-kinematic", "runner-qp-dynamic", "mjx-kinematics+jac", "mjx-step")


PROG = "python -m experiments.bench_envs"
_S = _cli.setting


@dataclasses.dataclass(frozen=True)
class BenchEnvsConfig:
  """The settings of the throughput benchmark (`python -m experiments.bench_envs --help`)."""

  sizes: tuple[int, ...] = _S((256, 1024), "comma-separated batch sizes B (default 256,1024; a GPU: "
                             "1024,4096,16384,65536)", sep=",", metavar="B1,B2")
  steps: int = _S(20, "control steps T per call")
  substeps: int = _S(5, "physics steps per control period")
  repeats: int = _S(3, "timed calls per measurement, best kept")
  robot: str = _S("pa10", "pa10, panda, ur5 or kinova")
  kinds: str = _S(",".join(KINDS), f"comma-separated subset of {','.join(KINDS)} (default: all)", sep=",",
                 choices=KINDS)
  float32: bool = _S(False, "single precision (default float64)")
  out: str = _S("results/bench_envs", "output folder")
  docs: str = _S("", "also copy the table here, e.g. docs/bench_envs.md (default: none)")
  report_only: bool = _S(False, "rebuild bench.md (and --docs) from OUT/bench.json without measuring", config=False)


CLI = _cli.Program(BenchEnvsConfig, PROG, __doc__.split("\n\n")[0])
REPORT_KEYS = ("robot", "steps", "substeps", "float32", "repeats")  # the settings the table names


def build_parser():
  """The argparse parser generated from the settings dataclass (`_cli.Program`)."""
  return CLI.parser()


def parse_args(argv=None) -> BenchEnvsConfig:
  """The resolved settings.

  Raises:
    SystemExit(2): a malformed flag. QpjaxError: a bad --config file, a size or count below 1, an unknown kind.
  """
  r = CLI.parse(argv)
  r.at_least(sizes=1, steps=1, substeps=1, repeats=1)
  if not r.settings.sizes:
    raise QpjaxError(f"{r.where('sizes')}: no batch size given")
  return r.settings


def machine_info() -> dict:
  import jax
  import mujoco
  cpu = platform.processor() or platform.machine()
  try:
    with open("/proc/cpuinfo") as fh:
      for line in fh:
        if line.startswith("model name"):
          cpu = line.split(":", 1)[1].strip()
          break
  except OSError:
    pass
  dev = jax.devices()[0]
  return dict(date=datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
              cpu=cpu, cpu_count=os.cpu_count(), loadavg=list(os.getloadavg()),
              backend=jax.default_backend(), device=getattr(dev, "device_kind", str(dev)),
              device_count=jax.device_count(), jax=jax.__version__, mujoco=mujoco.__version__,
              python=platform.python_version())


def build(kind: str, robot, scene, B: int, T: int, substeps: int):
  """(jitted fn, args, env steps per call, physics steps per call) for one measurement."""

  import jax
  import jax.numpy as jnp
  from mujoco import mjx

  import qpjax
  from envs import catalog, ibvs, plants, runner

  home = catalog.home_q(robot)
  n = robot.n
  rng = np.random.default_rng(0)
  dt = float(robot.mj_model.opt.timestep)
  h = dt * substeps
  fdt = jnp.zeros(()).dtype
  if kind.startswith("runner"):
    plant = plants.kinematic_plant("ramp") if kind.endswith("kinematic") else plants.dynamic_plant(robot, substeps)
    s_star = np.asarray(ibvs.target_features(scene, home))
    base = runner.make_episode(scene, home, s_star=s_star, h=h, lam=3.0)
    q0 = home + rng.uniform(-0.05, 0.05, (B, n))
    eps = dataclasses.replace(runner.stack_episodes([base] * B), q0=jnp.asarray(q0, fdt))
    fn = runner.make_runner(scene, qpjax.qp_control, T=T, plant=plant)
    return fn, (eps,), B * T, (B * T * substeps if kind.endswith("dynamic") else 0)

  m = robot.mjx_model
  q0 = jnp.asarray(home + rng.uniform(-0.05, 0.05, (B, n)), fdt)
  if kind == "mjx-kinematics+jac":
    body = robot.flange_body

    def one(q):
      def step(q, _):
        d = mjx.make_data(m).replace(qpos=q)
        d = mjx.kinematics(m, d)
        d = mjx.com_pos(m, d)
        jp, jr = mjx.jac(m, d, d.site_xpos[robot.flange_site], body)
        return q + 1e-6 * (jp[:, 0] + jr[:, 2]), None
      return jax.lax.scan(step, q, None, length=T)[0]

    return jax.jit(jax.vmap(one)), (q0,), B * T, 0
  if kind == "mjx-step":
    mm = m.replace(opt=m.opt.replace(timestep=jnp.asarray(dt, m.opt.timestep.dtype)))
    ctrl = jnp.asarray(rng.uniform(-0.3, 0.3, (B, n)), fdt)

    def one(q, u):
      d = mjx.make_data(mm).replace(qpos=q, ctrl=u)
      d = jax.lax.scan(lambda d, _: (mjx.step(mm, d), None), d, None, length=T * substeps)[0]
      return d.qpos

    return jax.jit(jax.vmap(one)), (q0, ctrl), B * T, B * T * substeps
  raise SystemExit(f"unknown kind {kind!r}")


def measure(fn, args, repeats: int) -> tuple[float, float]:
  import jax
  t0 = time.perf_counter()
  jax.block_until_ready(fn(*args))
  compile_s = time.perf_counter() - t0
  best = np.inf
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - t0)
  return compile_s, best


def table(rows, info, args) -> str:
  sizes = sorted({r["B"] for r in rows})
  kinds = [k for k in KINDS if any(r["kind"] == k for r in rows)]
  lines = [f"# Environment throughput ({info['backend']}: {info['device']})", "",
           f"- date: {info['date']}", f"- CPU: {info['cpu']} ({info['cpu_count']} cores; load average at start "
           f"{', '.join(f'{x:.1f}' for x in info['loadavg'])})", f"- device: {info['backend']} {info['device']} "
           f"x {info['device_count']}", f"- jax {info['jax']}, mujoco {info['mujoco']}, Python {info['python']}",
           f"- robot {args.robot}, T = {args.steps} control steps per call, {args.substeps} physics steps per "
           f"control period (dynamic plant, mjx-step), {'float32' if args.float32 else 'float64'}, best of "
           f"{args.repeats}", "",
           "env-steps/s (one env step = one control period of one episode; compile seconds in parentheses):", "",
           "| B | " + " | ".join(kinds) + " |", "|---|" + "---|" * len(kinds)]
  for B in sizes:
    cells = []
    for k in kinds:
      r = [x for x in rows if x["B"] == B and x["kind"] == k]
      cells.append(f"{r[0]['env_steps_per_s']:.3g} ({r[0]['compile_s']:.0f} s)" if r else "")
    lines.append(f"| {B} | " + " | ".join(cells) + " |")
  phys = [r for r in rows if r["physics_steps_per_s"]]
  if phys:
    lines += ["", "physics steps/s (mjx.step calls x B per second): " + "; ".join(
        f"{r['kind']} B={r['B']}: {r['physics_steps_per_s']:.3g}" for r in phys)]
  lines += ["", "Reading: runner-qp-dynamic / mjx-step is the cost of observation + IBVS task + QP on top of the "
            "physics (the dynamic runner runs --substeps physics steps per env step, as mjx-step does, but "
            "with envs.multibody.step, the same physics in closed form). "
            "mjx-kinematics+jac is MJX's generic path (mjx.kinematics + mjx.com_pos + mjx.jac on a fresh "
            "mjx.Data each step); the runner's observe uses envs.multibody.frames and builds the hinge "
            "Jacobian from xaxis / xanchor (envs.robots.kinematics), so it can be faster than that baseline. "
            "On a shared CPU the numbers vary by 2x between runs (load average above).", ""]
  return "\n".join(lines)


def _main(argv=None) -> int:
  args = parse_args(argv)
  import jax
  if not args.float32:
    jax.config.update("jax_enable_x64", True)
  from tqdm import tqdm

  from envs import catalog

  sizes = list(args.sizes)
  kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
  if args.report_only:
    path = os.path.join(args.out, "bench.json")
    try:
      with open(path) as fh:
        saved = json.load(fh)
    except (OSError, ValueError) as e:
      raise QpjaxError(f"--report-only: cannot read {path} ({e})") from None
    args = dataclasses.replace(args, **{k: v for k, v in saved["args"].items() if k in REPORT_KEYS})
    _write_report(saved["rows"], saved["machine"], args)
    return 0
  info = machine_info()
  robot = catalog.load_robot(args.robot)
  scene = catalog.make_scene(robot)
  rows = []
  os.makedirs(args.out, exist_ok=True)
  for B in sizes:
    for k in tqdm(kinds, desc=f"B={B}", file=sys.stderr):
      fn, fargs, env_steps, phys_steps = build(k, robot, scene, B, args.steps, args.substeps)
      comp, best = measure(fn, fargs, args.repeats)
      row = dict(kind=k, B=B, T=args.steps, substeps=args.substeps, compile_s=comp, run_s=best,
                 env_steps_per_s=env_steps / best, physics_steps_per_s=phys_steps / best if phys_steps else 0.0)
      rows.append(row)
      print(f"{k:22s} B={B:6d}: {row['env_steps_per_s']:.4g} env-steps/s (run {best:.3f} s, compile {comp:.1f} s)",
            file=sys.stderr, flush=True)
      with open(os.path.join(args.out, "bench.json"), "w") as fh:  # partial results survive an interruption
        json.dump(dict(machine=info, args=_cli.to_json(args), rows=rows), fh, indent=1)
  _write_report(rows, info, args)
  return 0


def _write_report(rows, info, args) -> None:
  md = table(rows, info, args)
  with open(os.path.join(args.out, "bench.md"), "w") as fh:
    fh.write(md)
  if args.docs:
    os.makedirs(os.path.dirname(os.path.abspath(args.docs)), exist_ok=True)
    with open(args.docs, "w") as fh:
      fh.write(md.replace("# Environment throughput", "# Environment throughput (experiments/bench_envs.py)", 1))
  print(md)


def main(argv=None) -> int:
  """The command line; bad input ends in one line `python -m experiments.bench_envs: error: ...`, status 2."""
  return _cli.guarded(_main, PROG, argv)


if __name__ == "__main__":
  sys.exit(main())
