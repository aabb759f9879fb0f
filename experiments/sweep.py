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
disturbance observer; lagdiag, lagonly = ablations; docs/lag_bounds.md); "qp@torque+lag" both; "qp@fov" adds the
field-of-view rows of `envs.fov` (the features kept inside the image minus a margin; `qpjax.solve_lsq`); "qp@fovr"
the robust ones (`envs.fov.ROWS_MODELS`: held for depth errors up to 1.5x and one period of latency, with a slow
zone near the border where commands change no faster than a plant at 0.4x the estimated accelerations follows).

Chunked, resumable, checked (docs/sweep_runs.md): the episodes are processed in chunks of --chunk; each
chunk's per-episode metrics are written atomically (temp file + os.replace) to
OUT/chunks/<controller>/chunk_00012.npz and its SHA-256 to OUT/manifest.json (rewritten atomically after
every chunk). A restarted run skips the chunks whose checksum matches, so an interrupted and resumed sweep
equals an uninterrupted one; a chunk that is truncated, corrupt, missing from the manifest or made by
other code is recomputed with a warning (--report-only leaves it out with a warning).
OUT/config.json stamps the settings that define the episodes and the code version (`code`: the git commit
and whether the tree was dirty, the package version, the SHA-256 of `EPISODE_SOURCES`, library
versions). Resuming refuses other settings or other episode-defining sources (`code.source_sha256`); it
warns about another commit with the same sources, a dirty tree and other library versions. --controllers
may change: new controllers get their own chunks.

Sharding: each chunk is padded to a multiple of the device count and sharded over all devices
(`envs.sharding`: 1-D mesh on the episode axis, shard_map, no communication).
Multi-process / multi-host: start the same command in every process with --distributed
(`envs.sharding.initialize_distributed`: --coordinator / --num-processes / --process-id, else
JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, else JAX's cluster detection, e.g. SLURM).
Process 0 decides which chunks to run and tells the others; every process samples and runs its shard of
each chunk, results are all-gathered, and only process 0 reads or writes OUT (so OUT needs to be on
process 0's disk only). docs/sweep_runs.md has the SLURM and localhost commands.

Outputs in OUT (also rebuilt by --report-only): report.md (first lines: which controller did best on what,
the command and code version; then the summary table), summary.json, episodes.csv and episodes.json (every
episode's factors and metrics, per controller), success_vs_<factor>.png, conv_time_hist.png (each figure
captioned with the command and code version), timing.json (compile and run seconds, episodes/s per
controller, devices). Progress: one bar per phase (compile, run, report) on stderr; warnings are one line.
Bad input (flags, --set fields, --config files, controller names) ends in one line `... error: ...`, status 2.

Compiled programs are cached on disk (--cache-dir, jax's persistent compilation cache), so a second
run with the same shapes skips compilation.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import math
import os
import shlex
import sys
import tempfile
import time
import zipfile
from typing import Any

import numpy as np

from experiments import _cli
from experiments import _provenance
from qpjax.errors import QpjaxError

PROG = "python -m experiments.sweep"
# Sampling presets (`--preset`): the base that --config's "sampling" and --set override. "mixture" (the
# default): envs.sampling.MIXTURE -- a quarter of the episodes each with a blocking limit, a start near a limit
# and a target near the boundary singularity, IBVS gains up to 3x -- so that the default run separates the
# controllers; "plain": envs.sampling.DEFAULTS alone (the runs documented before the mixture existed).
PRESETS = ("mixture", "plain")
PLANTS = ("kinematic", "dynamic")

FACTORS = ("accel_ratio", "depth_scale", "focal_scale", "noise_std", "latency", "payload", "h", "start_err",
           "block", "near_limit", "stretch", "lam")
STAMP_KEYS = ("episodes", "steps", "chunk", "plant", "substeps", "seed", "tol_px", "float32", "obstacles")
# the files that define the episodes and the per-episode metrics (relative to the repository root): a resumed
# run refuses chunks made when their SHA-256 differed. experiments/ (chunking, report) is not among them.
EPISODE_SOURCES = ("envs/sampling.py", "envs/runner.py", "envs/plants.py", "envs/ibvs.py", "envs/robots.py",
                   "envs/multibody.py",
                   "envs/dynamics.py", "envs/fov.py", "envs/distance.py", "envs/assets/*.xml", "qpjax/*.py")
MANIFEST = "manifest.json"
_warn = functools.partial(_cli.warn, PROG)


# ----------------------------------------------------------------------------------------------- arguments

_S = _cli.setting


@dataclasses.dataclass(frozen=True)
class SweepConfig:
  """The settings of a sweep (`python -m experiments.sweep --help`; a --config file takes the same keys and
  "sampling": {field: value}). Resolved by `parse_args`: ``sampling`` is then the whole override dict (the
  preset's base, the file's "sampling", --set), ``set`` is empty."""

  episodes: int = _S(512, "number of episodes")
  steps: int = _S(150, "control steps T per episode")
  chunk: int = _S(256, "episodes per chunk")
  plant: str = _S("kinematic", "kinematic (ramp) or dynamic (MJX)", choices=PLANTS)
  preset: str = _S("mixture", "sampling base that --set overrides: mixture (default: blocking limits, starts near "
                  "limits, targets near the singularity, fast tasks; envs.sampling.MIXTURE) or plain "
                  "(envs.sampling.DEFAULTS)", choices=PRESETS)
  substeps: int = _S(0, "dynamic plant physics steps per period (0: the fewest of at most the MJCF timestep, "
                    "envs.plants.substeps_for(robot, h_max))")
  controllers: str = _S("qp,inverse_jacobian,wln,gpm,iterative_gpm", "comma-separated names (a config file may "
                       "give a list)", sep=",")
  out: str = _S("results/sweep", "output folder")
  seed: int = _S(0, "PRNG seed of the episode stream")
  tol_px: float = _S(1.0, "success tolerance [px]")
  float32: bool = _S(False, "single precision (default: float64)")
  cache_dir: str = _S(os.path.expanduser("~/.cache/qpjax/xla"), "persistent compilation cache ('' = off)")
  obstacles: bool = _S(False, "measure every episode's closest approach of the arm's links to the obstacle scene's "
                       "table and wall (envs.distance; the simulator never touches them): the report's "
                       "penetration column; the dist rows keep the links off them")
  cpu_devices: int = _S(1, "CPU: split every chunk over this many host devices, one per core (XLA runs one "
                        "program on one core; 0: one per core). Results equal a one-device run to rounding, "
                        "not bitwise (the per-device batch changes XLA's vectorisation)")
  compile_workers: int = _S(2, "parallel compiles (the sampler beside the episode programs)")
  programs: int = _S(1, "episode programs the controllers are grouped into (1: one program for all, the least "
                     "compile work; more: smaller programs that compile in parallel where cores are free)")
  max_chunks: int = _S(0, "stop after writing this many chunk files (0 = all; for tests / time slicing)")
  distributed: bool = _S(False, "multi-process: envs.sharding.initialize_distributed() (docs/sweep_runs.md)")
  coordinator: str | None = _S(None, "with --distributed: coordinator HOST:PORT (default: JAX_COORDINATOR_ADDRESS "
                              "or the cluster's)", config=False)
  num_processes: int | None = _S(None, "with --distributed: process count", config=False)
  process_id: int | None = _S(None, "with --distributed: this process's id", config=False)
  set: tuple[str, ...] = _S((), "envs.sampling.SamplingConfig overrides, e.g. accel_ratio_min=1 noise_max=0",
                           nargs="*", metavar="FIELD=VALUE", config=False)
  report_only: bool = _S(False, "only rebuild the report from OUT/chunks", config=False)
  sampling: dict = _S(default_factory=dict, help="sampling overrides (config file only)", check=_cli.check_sampling)


CLI = _cli.Program(SweepConfig, PROG, __doc__.split("\n\n")[0],
                   config_help="JSON file with any of the settings below by field name (tol_px for --tol-px; not "
                               "the --distributed launch flags, --set or --report-only) and 'sampling': {field: "
                               "value}; flags given override it")
DEFAULTS = _cli.to_json(SweepConfig())  # the config-file keys and their defaults


def build_parser():
  """The argparse parser generated from the settings dataclass (`_cli.Program`)."""
  return CLI.parser()


def split_controller(name: str) -> tuple[str, str | None]:
  """'qp@torque+lag' -> ('qp', 'torque+lag'); 'wln' -> ('wln', None)."""
  ctrl, _, spec = name.partition("@")
  return ctrl, (spec or None)


def _rows_registry() -> dict:
  """{name: maker} of the named rows models: `envs.fov.ROWS_MODELS` and `envs.distance.ROWS_MODELS`."""
  from envs import distance, fov
  return {**{n: fov.make_rows_model for n in fov.ROWS_MODELS}, **{n: distance.make_rows_model for n in distance.ROWS_MODELS}}


def check_controllers(names, where: str = "--controllers", plant: str | None = None) -> None:
  """Controller names: `qpjax.CONTROLLERS` keys, optionally '@' + at most one limits model, one servo model and
  any distinct rows models joined by '+' (servo and rows models with the QP controller only; several rows
  models are stacked, `envs.runner.stack_rows`; servo models with the dynamic plant only: `plant` = the
  --plant given, None for a program without one).

  Raises:
    QpjaxError: naming `where` (the flag or config field) and the bad name.
  """
  import qpjax
  from envs import dynamics
  known = (f"known: {sorted(qpjax.CONTROLLERS)}, optionally '@' + models joined by '+': limits models "
           f"{sorted(dynamics.LIMITS_MODELS)}, servo models {sorted(dynamics.SERVO_MODELS)} (QP only), rows "
           f"models {sorted(_rows_registry())} (QP only)")
  if not names:
    raise QpjaxError(f"{where}: no controller given; {known}")
  if len(set(names)) != len(names):
    raise QpjaxError(f"{where}: a name is repeated in {names}")
  for n in names:
    ctrl, spec = split_controller(n)
    if ctrl not in qpjax.CONTROLLERS:
      raise QpjaxError(f"{where} {n}: unknown controller {ctrl!r}; {known}")
    kinds = model_kinds(spec, f"{where} {n}", known)
    for kind in ("servo", "rows"):
      if kind in kinds and qpjax.CONTROLLERS[ctrl] is not qpjax.qp_control:
        given = kinds[kind] if isinstance(kinds[kind], str) else "+".join(kinds[kind])
        raise QpjaxError(f"{where} {n}: {kind} models ({given}) need the QP controller")
    if "servo" in kinds and plant == "kinematic":
      raise QpjaxError(f"{where} {n}: the servo model {kinds['servo']!r} describes the velocity servos of the "
                       "dynamic plant; the kinematic plant has none (use --plant dynamic)")


def model_kinds(spec, where="model spec", known=""):
  """{kind: name} of a controller's model spec (after '@'), kind in limits, servo (one name each) and rows (a
  tuple of names, in the spec's order).

  Raises:
    QpjaxError: an unknown model name, two limits or two servo models, a repeated rows model (naming `where`).
  """
  from envs import dynamics
  rows_names = _rows_registry()
  kinds = {}
  for m in [x for x in (spec or "").split("+") if x]:
    kind = ("limits" if m in dynamics.LIMITS_MODELS else "servo" if m in dynamics.SERVO_MODELS
            else "rows" if m in rows_names else None)
    if kind is None:
      raise QpjaxError(f"{where}: unknown limits, servo or rows model {m!r}; {known}")
    if kind == "rows":
      if m in kinds.get("rows", ()):
        raise QpjaxError(f"{where}: the rows model {m!r} is repeated; {known}")
      kinds["rows"] = kinds.get("rows", ()) + (m,)
      continue
    if kind in kinds:
      raise QpjaxError(f"{where}: at most one limits and one servo model; {known}")
    kinds[kind] = m
  return kinds


def controller_models(robot, spec):
  """(limits_model, servo_model, rows_model) of a controller's model spec (after '@'; `check_controllers`):
  `envs.dynamics.make_models` of the limits and servo models; the rows models stacked in the spec's order."""
  from envs import dynamics, runner
  kinds = model_kinds(spec)
  lm, sm = dynamics.make_models(robot, "+".join(kinds[k] for k in ("limits", "servo") if k in kinds))
  makers = _rows_registry()
  rows = [makers[n](n) for n in kinds.get("rows", ())]
  return lm, sm, (None if not rows else rows[0] if len(rows) == 1 else runner.stack_rows(*rows))


def parse_args(argv=None) -> SweepConfig:
  """The resolved settings: flags override the JSON --config file, which overrides the defaults; the sampling
  overrides are the preset's base (mixture: `envs.sampling.MIXTURE`), then the file's "sampling", then --set.

  Raises:
    SystemExit(2): a malformed flag (one line on stderr). QpjaxError: a bad --config file, --set item,
    controller name or value, naming the flag or field.
  """
  r = CLI.parse(argv)
  a = r.settings
  samp = dict(a.sampling)
  if a.set:
    samp.update(_cli.parse_assignments(a.set, _cli.sampling_types(), "--set"))
  if a.preset == "mixture":
    from envs import sampling as _sampling
    samp = {**_sampling.MIXTURE, **samp}
  r.at_least(episodes=1, steps=1, chunk=1, substeps=0, cpu_devices=0, compile_workers=1, programs=1, max_chunks=0,
             num_processes=1, process_id=0)
  if not (math.isfinite(a.tol_px) and a.tol_px > 0):
    raise QpjaxError(f"{r.where('tol_px')} must be > 0, got {a.tol_px}")
  if not a.out:
    raise QpjaxError(f"{r.where('out')} must not be empty")
  launch = (a.coordinator, a.num_processes, a.process_id)
  a = dataclasses.replace(a, sampling=samp, set=(),
                          distributed=a.distributed or any(v is not None for v in launch))
  if not a.report_only:
    check_controllers([c for c in a.controllers.split(",") if c], plant=a.plant)
  return a


# ----------------------------------------------------------------------------------------------- files

def _atomic_write_bytes(path: str, data: bytes) -> None:
  d = os.path.dirname(path) or "."
  os.makedirs(d, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp_")
  try:
    with os.fdopen(fd, "wb") as fh:
      fh.write(data)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def _atomic_write_text(path: str, text: str) -> None:
  _atomic_write_bytes(path, text.encode())


def _npz_bytes(**arrays) -> bytes:
  buf = io.BytesIO()
  np.savez(buf, **arrays)
  return buf.getvalue()


def chunk_name(controller: str, c: int) -> str:
  """The chunk's key in the manifest: '<controller>/chunk_00012.npz' (relative to OUT/chunks)."""
  return f"{controller}/chunk_{c:05d}.npz"


def chunk_path(out: str, controller: str, c: int) -> str:
  return os.path.join(out, "chunks", controller, f"chunk_{c:05d}.npz")


def read_manifest(out: str) -> dict | None:
  """OUT/manifest.json ({'format': 1, 'chunks': {name: {sha256, bytes, first, episodes, source_sha256,
  code}}}), None if absent; an unreadable one warns and counts as empty (every chunk is then recomputed)."""
  path = os.path.join(out, MANIFEST)
  if not os.path.exists(path):
    return None
  try:
    with open(path) as fh:
      man = json.load(fh)
    if not isinstance(man, dict) or not isinstance(man.get("chunks"), dict):
      raise ValueError("no 'chunks' object")
    return man
  except (OSError, ValueError) as e:
    _warn(f"{path} is unreadable ({e}); treating every chunk as unverified")
    return {"format": 1, "chunks": {}}


def _file_sha256(path: str) -> tuple[str, int]:
  h = hashlib.sha256()
  n = 0
  with open(path, "rb") as fh:
    for block in iter(lambda: fh.read(1 << 20), b""):
      h.update(block)
      n += len(block)
  return h.hexdigest(), n


def check_chunk(out: str, name: str, manifest: dict | None, source_sha256: str | None = None) -> str | None:
  """Why the chunk file `name` can't be used (None: it can). With a manifest: missing from it, size or SHA-256
  mismatch, or (if `source_sha256` is given) made by other episode-defining code. Without one (folders from
  before checksums): it must load as an npz with an 'index' array."""
  path = os.path.join(out, "chunks", name)
  if not os.path.exists(path):
    return "missing"
  if manifest is None:
    try:
      with np.load(path) as z:
        for k in z.files:
          z[k]
        if "index" not in z.files:
          return "unreadable (no 'index' array)"
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as e:
      return f"unreadable ({type(e).__name__}: {e})"
    return None
  entry = manifest["chunks"].get(name)
  if entry is None:
    return "not in the manifest (written by an interrupted run or copied in)"
  sha, size = _file_sha256(path)
  if size != entry.get("bytes") or sha != entry.get("sha256"):
    return (f"checksum mismatch (truncated or corrupt: {size} bytes, sha256 {sha[:12]}, manifest "
            f"{entry.get('bytes')} bytes, {str(entry.get('sha256'))[:12]})")
  if source_sha256 is not None and entry.get("source_sha256") != source_sha256:
    return f"made by other code ({entry.get('code')}, sources {str(entry.get('source_sha256'))[:12]})"
  return None


def load_chunks(out: str, controller: str, manifest="auto") -> dict[str, np.ndarray]:
  """The usable chunks of one controller concatenated in episode order (keys: index, m_<metric>, f_<factor>).

  Every chunk is checked (`check_chunk`) against `manifest` (default: OUT/manifest.json if present);
  unusable ones are left out with a warning."""
  if isinstance(manifest, str):
    manifest = read_manifest(out)
  d = os.path.join(out, "chunks", controller)
  files = sorted(f for f in os.listdir(d) if f.startswith("chunk_") and f.endswith(".npz")) if os.path.isdir(d) else []
  parts = []
  for f in files:
    name = f"{controller}/{f}"
    why = check_chunk(out, name, manifest)
    if why:
      _warn(f"chunk {name}: {why}; left out of the report (rerun the sweep without --report-only to recompute it)")
      continue
    with np.load(os.path.join(d, f)) as z:
      parts.append({k: z[k] for k in z.files})
  if not parts:
    return {}
  return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# ----------------------------------------------------------------------------------------------- stamp

@functools.lru_cache(maxsize=1)
def running_code() -> dict:
  """The code version of this process (`_provenance.code_version(EPISODE_SOURCES)`), computed once: the first
  call stands for the code this process imported, even if the files change on disk later."""
  return _provenance.code_version(EPISODE_SOURCES)


def make_stamp(args, sampling_dict: dict, substeps: int, code: dict) -> dict:
  """config.json: the settings that define the episodes, the code version and (informational) the command."""
  stamp = {k: getattr(args, k) for k in STAMP_KEYS}
  stamp["substeps"] = substeps if args.plant == "dynamic" else 0
  stamp["sampling"] = sampling_dict
  stamp["code"] = code
  return json.loads(json.dumps(stamp))


def compare_stamps(old: dict, new: dict, path: str) -> list[str]:
  """Warnings for a resume from the stamp `old` with `new`.

  Raises:
    QpjaxError: other settings (STAMP_KEYS, sampling), no code version in `old`, or other episode-defining
      sources (`code.source_sha256`).
  """
  diffs = [f"{k}: {old.get(k)!r} -> {new[k]!r}" for k in STAMP_KEYS if old.get(k) != new[k]]
  os_, ns_ = old.get("sampling") or {}, new["sampling"]
  diffs += [f"sampling.{k}: {os_.get(k)!r} -> {ns_.get(k)!r}" for k in sorted(set(os_) | set(ns_))
            if os_.get(k) != ns_.get(k)]
  if diffs:
    raise QpjaxError(f"{path} was written with other settings ({'; '.join(diffs)}); use another --out or "
                     "delete it")
  oc, nc = old.get("code"), new["code"]
  if not oc:
    raise QpjaxError(f"{path} has no code version (written before code stamps): its chunks can't be checked "
                     "against this code; use another --out (--report-only still reads it)")
  if oc.get("source_sha256") != nc["source_sha256"]:
    raise QpjaxError(f"{path}: its chunks were made by other episode-defining code (sources "
                     f"{oc.get('source_sha256', '')[:12]} at {_provenance.describe(oc)}, now "
                     f"{nc['source_sha256'][:12]} at {_provenance.describe(nc)}; files: "
                     f"{' '.join(EPISODE_SOURCES)}); use another --out")
  warns = []
  if _provenance.describe(oc) != _provenance.describe(nc):
    warns.append(f"resuming a run started at {_provenance.describe(oc)} with {_provenance.describe(nc)} "
                 "(same episode-defining sources)")
  libs = [f"{k} {v} -> {nc['libraries'].get(k)}" for k, v in (oc.get("libraries") or {}).items()
          if v != nc["libraries"].get(k)]
  if libs:
    warns.append(f"other library versions than the run's start ({', '.join(libs)}): results may differ in "
                 "the last bits")
  return warns


def dirty_warning(code: dict) -> str | None:
  g = code.get("git")
  if not g or not g.get("dirty"):
    return None
  srcs = set(code["source_files"])
  mine = [f for f in g["changed"] if f in srcs]
  what = (f"episode-defining files changed: {' '.join(mine[:6])}{' ...' if len(mine) > 6 else ''}" if mine
          else f"{len(g['changed'])} other file(s) changed")
  return (f"uncommitted changes at commit {g['commit'][:12]} ({what}); the stamp's source hash "
          f"{code['source_sha256'][:12]} identifies the episode-defining code, the commit alone does not")


def command_line(stamp: dict, controllers, out: str) -> str:
  """The canonical command that reproduces a run with this stamp (non-default sampling fields as --set)."""
  from envs import ibvs, sampling
  s = stamp
  parts = ["python", "-m", "experiments.sweep", "--episodes", str(s["episodes"]), "--steps", str(s["steps"]),
           "--chunk", str(s["chunk"]), "--plant", s["plant"]]
  if s["plant"] == "dynamic":
    parts += ["--substeps", str(s["substeps"])]
  parts += ["--seed", str(s["seed"]), "--tol-px", format(s["tol_px"], "g")]
  if s["float32"]:
    parts.append("--float32")
  parts += ["--controllers", ",".join(controllers), "--out", out, "--preset", "plain"]
  samp = s.get("sampling") or {}
  sets = [f"{k}={format(v, 'g') if isinstance(v, float) else v}" for k, v in samp.items()
          if k in sampling.DEFAULTS and v != sampling.DEFAULTS[k]]
  if sets:
    parts += ["--set", *sets]
  cmd = shlex.join(parts)
  if "q_home" in samp and not np.allclose(samp["q_home"], ibvs.HOME_Q):
    cmd += "  # plus sampling.q_home in a --config file"
  return cmd


# ----------------------------------------------------------------------------------------------- running

def _process_local(robot):
  """`robot` with its MJX model on this process's first device. `mjx.put_model(m)` (envs.robots.load_robot)
  places it on `jax.devices()[0]`, which in a multi-process run belongs to process 0: the other processes
  would hold a model they can't address ("Closing over jax.Array that spans non-addressable devices")."""
  import jax
  from mujoco import mjx
  if jax.process_count() == 1:
    return robot
  return dataclasses.replace(robot, mjx_model=mjx.put_model(robot.mj_model, device=jax.local_devices()[0]))


def _plan(args, names, stamp, n_chunks) -> dict:
  """Process 0: check / write the stamp, check the existing chunks; the (chunk, controller) pairs to run."""
  try:
    os.makedirs(args.out, exist_ok=True)
  except OSError as e:
    raise QpjaxError(f"--out {args.out}: cannot create it ({e.strerror or e})") from None
  stamp_path = os.path.join(args.out, "config.json")
  warns = []
  w = dirty_warning(stamp["code"])
  if w:
    warns.append(w)
  if os.path.exists(stamp_path):
    try:
      with open(stamp_path) as fh:
        old = json.load(fh)
    except (OSError, ValueError) as e:
      raise QpjaxError(f"{stamp_path} is unreadable ({e}); use another --out or delete it") from None
    warns += compare_stamps(old, stamp, stamp_path)
  command = command_line(stamp, names, args.out)
  _atomic_write_text(stamp_path, json.dumps({**stamp, "controllers": names, "command": command}, indent=1))
  manifest = read_manifest(args.out)
  src = stamp["code"]["source_sha256"]
  pairs = []
  for c in range(n_chunks):
    for n in names:
      name = chunk_name(n, c)
      if not os.path.exists(chunk_path(args.out, n, c)):
        pairs.append((c, n))
        continue
      why = check_chunk(args.out, name, manifest if manifest is not None else {"chunks": {}}, src)
      if why:
        warns.append(f"chunk {name}: {why}; recomputing it")
        pairs.append((c, n))
  remaining = max(0, len(pairs) - args.max_chunks) if args.max_chunks else 0
  if args.max_chunks:
    pairs = pairs[:args.max_chunks]
  for w in warns:
    _warn(w)
  return dict(pairs=pairs, remaining=remaining, error=None)


@dataclasses.dataclass(frozen=True)
class Setup:
  """What a run builds before its first chunk (`setup`): the controllers (names and their '@' models), the
  scene, the sampling configuration, the plant and the stamp of the settings and code."""

  names: list
  split: dict  # name -> (controller, model spec)
  models: dict  # name -> (limits model, servo model, rows model): envs.dynamics.make_models and envs.fov
  scene: Any
  sampling: Any  # envs.sampling.SamplingConfig
  substeps: int
  plant: Any
  code: dict
  stamp: dict

  @property
  def n_chunks(self) -> int:
    return -(-self.stamp["episodes"] // self.stamp["chunk"])


def setup(args: SweepConfig) -> Setup:
  """Stage 1: JAX settings (x64, compilation cache, multi-process start), the scene, models, sampling
  configuration (range-checked), plant and stamp.

  Raises:
    QpjaxError: a bad controller name or sampling value.
  """
  _cli.host_devices(args.cpu_devices or os.cpu_count() or 1, PROG)
  import jax
  if args.distributed:
    from envs import sharding as _sh
    _sh.initialize_distributed(args.coordinator, args.num_processes, args.process_id)
  jax.config.update("jax_enable_x64", not args.float32)
  if args.cache_dir:
    jax.config.update("jax_compilation_cache_dir", args.cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  from envs import ibvs, plants, robots, sampling

  names = [c for c in args.controllers.split(",") if c]
  check_controllers(names)
  split = {c: split_controller(c) for c in names}
  scene = ibvs.make_ibvs_scene(_process_local(robots.load_pa10()))
  models = {c: controller_models(scene.robot, spec) for c, (_, spec) in split.items()}
  cfg = sampling.make_config(**args.sampling)
  sampling.check_config(scene, cfg)
  substeps = args.substeps or plants.substeps_for(scene.robot, cfg.h_max)
  plant = (plants.kinematic_plant("ramp") if args.plant == "kinematic"
           else plants.dynamic_plant(scene.robot, n_substeps=substeps))
  code = running_code()
  stamp = make_stamp(args, sampling.config_to_dict(cfg), substeps, code)
  return Setup(names, split, models, scene, cfg, substeps, plant, code, stamp)


def plan(args: SweepConfig, st: Setup) -> dict:
  """Stage 2: process 0 checks / writes the stamp and the existing chunks (`_plan`) and tells every process
  {pairs: [(chunk, controller)] to run, remaining: the pairs --max-chunks leaves for later}.

  Raises:
    QpjaxError: a stamp mismatch, an unusable --out (on every process of a multi-process run).
  """
  import jax
  from envs import sharding
  out = None
  if jax.process_index() == 0:
    try:
      out = _plan(args, st.names, st.stamp, st.n_chunks)
    except QpjaxError as e:
      if jax.process_count() == 1:
        raise
      out = dict(pairs=[], remaining=0, error=str(e))
  out = sharding.broadcast_json(out)
  if out["error"]:
    raise QpjaxError(out["error"])
  return dict(pairs=[(int(c), n) for c, n in out["pairs"]], remaining=out["remaining"])


class Programs:
  """The sharded programs of a run: the episode sampler and the episode programs of the controllers still
  `needed`, one program per group of the run's controllers (`envs.runner.Switch`: the controller is a traced
  index, so the observation, plant and metrics are compiled once per group, not once per controller; --programs
  groups, compiled in --compile-workers threads with the sampler), with compile / run seconds and episode
  counts in `timing` (per controller, "_sampler" and "_program<g>" with its controllers)."""

  def __init__(self, args: SweepConfig, st: Setup, needed: list):
    import jax

    import qpjax
    from envs import distance, runner, sampling, sharding
    self.args = args
    clearance = distance.clearance_model() if args.obstacles else None
    self.mesh = sharding.episode_mesh()
    self.B = sharding.padded_size(args.chunk, self.mesh)
    self.key = jax.random.PRNGKey(args.seed)
    self.sampler = sharding.shard_batched(lambda k, idx: sampling.sample_episodes(st.scene, st.sampling, k, idx),
                                          self.mesh, n_replicated=1)
    # The run's controllers in --programs groups, one program each (the observation, plant and metrics are
    # compiled once per program: one program is the least compile work, measured on the 2-core CPU). Every
    # controller of the run is in a program, not only those still `needed`, so that a resumed run compiles the
    # same programs as the first invocation (persistent-cache hits); a program none of whose controllers is
    # needed is not compiled.
    n_groups = max(1, min(len(st.names), self.args.programs))
    groups = [st.names[i::n_groups] for i in range(n_groups)]
    self.groups = [g for g in groups if any(n in needed for n in g)]
    self.slot = {n: (f"_program{g}", i) for g, group in enumerate(self.groups) for i, n in enumerate(group)}

    def program(group):
      specs = tuple(runner.ControlSpec(qpjax.CONTROLLERS[st.split[n][0]], *st.models[n]) for n in group)

      def episodes(index, eps):
        return jax.vmap(lambda ep: runner.run_episode(st.scene, runner.Switch(specs, index), ep, T=args.steps,
                                                      plant=st.plant, tol_px=args.tol_px,
                                                      clearance_model=clearance))(eps)
      return sharding.shard_batched(episodes, self.mesh, n_replicated=1)

    self.programs = {f"_program{g}": program(group) for g, group in enumerate(self.groups)}
    self.timing = {n: dict(run_s=0.0, episodes=0) for n in st.names}
    self.timing["_sampler"] = dict(compile_s=0.0, run_s=0.0, episodes=0)
    for g, group in enumerate(self.groups):
      self.timing[f"_program{g}"] = dict(compile_s=0.0, controllers=list(group))
    self.compiled = {}

  def valid(self, c: int) -> int:
    """Episodes of chunk c (the last one may be short; the padding up to B is dropped)."""
    return min(self.args.chunk, self.args.episodes - c * self.args.chunk)

  def indices(self, c: int):
    from envs import sharding
    start = c * self.args.chunk
    return sharding.global_array(np.arange(start, start + self.B, dtype=np.int32), self.mesh)

  def sample(self, c: int):
    """(episodes (sharded), factors (gathered)) of chunk c."""
    import jax
    from envs import sharding
    t = time.perf_counter()
    eps, fac = self.compiled["_sampler"](self.key, self.indices(c))
    jax.block_until_ready(eps)
    self.timing["_sampler"]["run_s"] += time.perf_counter() - t
    self.timing["_sampler"]["episodes"] += self.valid(c)
    return eps, sharding.gather(fac)

  def compile(self, c0: int, progress: bool):
    """Compile the sampler and the episode programs (--compile-workers threads; the programs are lowered on
    the sampler's output shapes), then sample chunk c0; returns (c0, episodes, factors) to reuse."""
    import concurrent.futures

    import jax
    from tqdm import tqdm

    from envs import sharding

    def compile_one(fn, *a):
      t = time.perf_counter()
      c = fn.lower(*a).compile()
      return c, time.perf_counter() - t

    idx = self.indices(c0)
    eps_shape = jax.eval_shape(self.sampler, self.key, idx)[0]
    split = sharding.episode_sharding(self.mesh)
    eps_abs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=split), eps_shape)
    jobs = {"_sampler": (self.sampler, self.key, idx)}
    jobs.update({k: (p, self.index(0), eps_abs) for k, p in self.programs.items()})
    bar = tqdm(total=len(jobs), unit="program", desc="compile", disable=not progress)
    bar.set_postfix_str(f"sampler, {len(self.slot)} controllers in {len(self.programs)} programs")
    with concurrent.futures.ThreadPoolExecutor(max(1, self.args.compile_workers)) as pool:
      futures = {pool.submit(compile_one, *job): k for k, job in jobs.items()}
      for f in concurrent.futures.as_completed(futures):
        k = futures[f]
        self.compiled[k], self.timing[k]["compile_s"] = f.result()
        bar.update(1)
        bar.set_postfix_str(f"{'sampler' if k == '_sampler' else ', '.join(self.timing[k]['controllers'])} done")
    bar.close()
    return (c0, *self.sample(c0))

  def index(self, i: int):
    """The episode program's controller index i, replicated over the mesh (every process passes the same)."""
    import jax
    return jax.make_array_from_callback((), jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec()),
                                        lambda _: np.asarray(i, np.int32))

  def run(self, n: str, c: int, eps):
    """Controller n's metrics on chunk c's episodes (gathered to every process)."""
    import jax
    from envs import sharding
    t = time.perf_counter()
    prog, i = self.slot[n]
    m, _ = self.compiled[prog](self.index(i), eps)
    jax.block_until_ready(m)
    self.timing[n]["run_s"] += time.perf_counter() - t
    self.timing[n]["episodes"] += self.valid(c)
    return sharding.gather(m)


def run_chunks(args: SweepConfig, st: Setup, progs: Programs, pairs: list, first) -> None:
  """Stage 4: every (chunk, controller) pair, chunk by chunk (each chunk sampled once); process 0 writes each
  chunk's npz atomically and its entry in the manifest after it."""
  import jax
  from tqdm import tqdm
  main_proc = jax.process_index() == 0
  todo = {}
  for c, n in pairs:
    todo.setdefault(c, []).append(n)
  manifest = (read_manifest(args.out) or {"format": 1, "chunks": {}}) if main_proc else None
  commit = _provenance.describe(st.code)
  bar = tqdm(total=sum(progs.valid(c) for c, _ in pairs), unit="episode", desc="run",
             disable=not main_proc or not pairs)
  for c, ns in todo.items():
    eps, fac_np = first[1:] if first is not None and first[0] == c else progs.sample(c)
    valid = progs.valid(c)
    for n in ns:
      bar.set_postfix_str(f"{n}, chunk {c + 1}/{st.n_chunks}")
      m = progs.run(n, c, eps)
      if main_proc:
        arrays = {f"m_{k}": np.asarray(v)[:valid] for k, v in m._asdict().items()}
        arrays.update({f"f_{k}": np.asarray(v)[:valid] for k, v in fac_np._asdict().items()})
        arrays["index"] = np.arange(c * args.chunk, c * args.chunk + valid)
        data = _npz_bytes(**arrays)
        _atomic_write_bytes(chunk_path(args.out, n, c), data)
        manifest["chunks"][chunk_name(n, c)] = dict(
            sha256=hashlib.sha256(data).hexdigest(), bytes=len(data), first=c * args.chunk, episodes=valid,
            source_sha256=st.code["source_sha256"], code=commit)
        _atomic_write_text(os.path.join(args.out, MANIFEST), json.dumps(manifest, indent=0, sort_keys=True))
      bar.update(valid)
  bar.close()


def run(args: SweepConfig) -> dict:
  """Run (or resume) the sweep: `setup`, `plan`, compile (`Programs.compile`), `run_chunks`, then timing.json
  and, when every chunk exists, the report (`write_report`); returns the timing dict. Process 0 writes chunks,
  the manifest, timing.json and the report.

  Raises:
    QpjaxError: bad settings or sampling values, a stamp mismatch (`compare_stamps`).
  """
  import jax
  st = setup(args)
  todo = plan(args, st)
  pairs = todo["pairs"]
  needed = [n for n in st.names if any(n == m for _, m in pairs)]
  progs = Programs(args, st, needed)
  main_proc = jax.process_index() == 0
  t_all = time.perf_counter()
  first = progs.compile(pairs[0][0], progress=main_proc) if pairs else None  # stage 3: compile
  timing = progs.timing
  timing["_compile_wall_s"] = time.perf_counter() - t_all
  t_run = time.perf_counter()
  run_chunks(args, st, progs, pairs, first)
  complete = todo["remaining"] == 0
  for n in st.names + ["_sampler"]:
    tm = timing[n]
    tm["episodes_per_s"] = tm["episodes"] / tm["run_s"] if tm["run_s"] > 0 else None
  timing["_run_wall_s"] = time.perf_counter() - t_run
  timing["_total_s"] = time.perf_counter() - t_all
  timing["_devices"] = dict(count=jax.device_count(), processes=jax.process_count(),
                            kind=jax.devices()[0].device_kind, platform=jax.devices()[0].platform,
                            cpu_count=os.cpu_count())
  timing["_complete"] = complete
  timing["_process"] = jax.process_index()
  if main_proc:
    if pairs or not os.path.exists(os.path.join(args.out, "timing.json")):
      _atomic_write_text(os.path.join(args.out, "timing.json"), json.dumps(timing, indent=1))
    if complete:
      write_report(args.out, st.names, n_episodes=args.episodes)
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
  if "m_clearance" in data and np.isfinite(data["m_clearance"]).any():  # --obstacles
    cols["clearance"] = m("clearance")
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
                       if "block" in cols and (cols["block"] >= 0).any() else None),
      **({} if "clearance" not in cols or not n else dict(
          penetrating_episodes=int((cols["clearance"] < 0).sum()),
          deepest_penetration_m=float(max(0.0, -cols["clearance"].min())),
          median_clearance_m=float(np.median(cols["clearance"])))))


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


def _plots(out: str, tables: dict[str, dict], provenance: str = "") -> list[str]:
  """success_vs_<factor>.png and conv_time_hist.png, each captioned with `provenance` (command, code version)."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  files = []
  labels = dict(accel_ratio="true / estimated acceleration limit", depth_scale="depth estimate / true depth",
                focal_scale="focal estimate / true focal length", noise_std="feature noise std [px]",
                latency="one-step latency (0/1)", payload="payload [kg]", h="control period [s]",
                start_err="initial feature error [px]", block="blocked joint (-1: none)",
                near_limit="joint starting near a limit (-1: none)",
                stretch="target near the boundary singularity (0/1)", lam="IBVS gain [1/s]")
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
    if provenance:
      _provenance.caption(fig, provenance)
    f = f"success_vs_{fac}.png"
    fig.savefig(os.path.join(out, f), dpi=110, metadata=_provenance.png_metadata(provenance))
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
  if provenance:
    _provenance.caption(fig, provenance)
  fig.savefig(os.path.join(out, "conv_time_hist.png"), dpi=110, metadata=_provenance.png_metadata(provenance))
  plt.close(fig)
  files.append("conv_time_hist.png")
  return files


def _fmt(x, spec=".3g") -> str:
  return "-" if x is None else format(x, spec)


def _names(ns) -> str:
  return ns[0] if len(ns) == 1 else ", ".join(ns[:-1]) + " and " + ns[-1] + " (tie)"


def verdict(summary: dict) -> list[str]:
  """Sentences saying which controller did best on what (success, crossings, convergence time, non-finite
  values), with the numbers, computed from a `write_report` summary."""
  if not summary:
    return ["No results yet."]
  names = list(summary)
  one = len(names) == 1
  out = []

  def ranked(key, higher):
    vals = sorted({summary[n][key] for n in names if summary[n][key] is not None}, reverse=higher)
    return [[n for n in names if summary[n][key] == v] for v in vals]

  def ci(n):
    s = summary[n]
    return f"{s['success']:.3f} [{s['success_ci95'][0]:.3f}, {s['success_ci95'][1]:.3f}]"

  r = ranked("success", True)
  best = r[0]
  s = summary[best[0]]
  what = "Success" if one else "Highest success" if len(r) > 1 else "Success (every controller the same)"
  who = _names(best) + ", " if len(r) > 1 or one else ""
  text = (f"{what}: {who}{ci(best[0])} ({round(s['success'] * s['episodes'])} of {s['episodes']} episodes, "
          "95 % Wilson interval)")
  if len(r) > 1:
    nxt = r[1]
    sep = summary[best[0]]["success_ci95"][0] > max(summary[n]["success_ci95"][1] for n in nxt)
    text += (f"; next: {_names(nxt)}, {ci(nxt[0])}; the intervals "
             + ("separate." if sep else "overlap, so this ranking is not conclusive."))
  else:
    text += "."
  out.append(text)

  r = ranked("crossing_episodes", False)
  best, worst = r[0], r[-1]
  s = summary[best[0]]
  what = ("Episodes crossing a true position limit" if one else "Fewest episodes crossing a true position limit"
          if len(r) > 1 else "Episodes crossing a true position limit (every controller the same)")
  who = _names(best) + ", " if len(r) > 1 or one else ""
  text = (f"{what}: {who}{s['crossing_episodes']} of "
          f"{s['episodes']} (worst crossing {1e3 * s['worst_crossing_max_rad']:.3g} mrad)")
  if len(r) > 1:
    w = summary[worst[0]]
    text += (f"; most: {_names(worst)}, {w['crossing_episodes']} of {w['episodes']} (worst "
             f"{1e3 * w['worst_crossing_max_rad']:.3g} mrad).")
  else:
    text += "."
  out.append(text)

  r = ranked("median_conv_time_s", False)
  if not r:
    out.append("No controller converged in any episode (convergence time undefined).")
  else:
    best, s = r[0], summary[r[0][0]]
    what = "Median convergence time" if one else "Fastest median convergence"
    text = (f"{what} (converged episodes only): {_names(best)}, "
            f"{s['median_conv_time_s']:.3f} s over {s['converged']} converged episodes")
    if len(r) > 1:
      w = summary[r[-1][0]]
      text += f"; slowest: {_names(r[-1])}, {w['median_conv_time_s']:.3f} s over {w['converged']}"
    never = [n for n in names if summary[n]["median_conv_time_s"] is None]
    text += (f"; never converged: {', '.join(never)}." if never else ".")
    out.append(text)

  bad = [n for n in names if summary[n]["nonfinite_episodes"]]
  out.append("No non-finite values in any episode." if not bad else
             "Non-finite values in " + ", ".join(f"{n} ({summary[n]['nonfinite_episodes']} episodes)" for n in bad)
             + ".")
  return out


def write_report(out: str, controllers=None, n_episodes: int | None = None) -> dict:
  """Build summary.json, episodes.csv/json, plots and report.md from the usable chunks in OUT/chunks
  (`load_chunks`); returns the summary.

  Raises:
    QpjaxError: OUT has no chunks folder.
  """
  from tqdm import tqdm
  cdir = os.path.join(out, "chunks")
  if not os.path.isdir(cdir):
    raise QpjaxError(f"--out {out}: no chunks to report ({cdir} does not exist)")
  if controllers is None:
    controllers = sorted(d for d in os.listdir(cdir) if os.path.isdir(os.path.join(cdir, d)))
  cfgp = os.path.join(out, "config.json")
  try:
    stamp = json.load(open(cfgp)) if os.path.exists(cfgp) else {}
  except (OSError, ValueError) as e:
    _warn(f"{cfgp} is unreadable ({e}); the report has no settings")
    stamp = {}
  if n_episodes is None:
    n_episodes = stamp.get("episodes")
  manifest = read_manifest(out)
  if manifest is None and controllers:
    _warn(f"{out} has no {MANIFEST} (written before chunk checksums): chunks are only checked to be readable")
  bar = tqdm(total=len(controllers) + 2, unit="step", desc="report")
  tables, breakdown = {}, {}
  for n in controllers:
    bar.set_postfix_str(n)
    data = load_chunks(out, n, manifest)
    if data:
      tables[n] = episode_table(data)
      breakdown[n] = crossing_breakdown(data)
    bar.update(1)
  summary = {n: {**summarize(t), "crossings": breakdown[n]} for n, t in tables.items()}
  _atomic_write_text(os.path.join(out, "summary.json"), json.dumps(summary, indent=1))
  # every episode, long format (controller column)
  bar.set_postfix_str("episodes.csv/json")
  header = ["controller"] + list(next(iter(tables.values())).keys()) if tables else ["controller"]
  lines = [",".join(header)]
  for n, t in tables.items():
    colv = [t[h] for h in header[1:]]
    for i in range(len(t["index"])):
      lines.append(",".join([n] + [repr(float(c[i])) if c.dtype.kind == "f" else str(int(c[i])) for c in colv]))
  _atomic_write_text(os.path.join(out, "episodes.csv"), "\n".join(lines) + "\n")
  _atomic_write_text(os.path.join(out, "episodes.json"), json.dumps(
      {n: {k: v.tolist() for k, v in t.items()} for n, t in tables.items()}))
  bar.update(1)
  code = stamp.get("code")
  version = _provenance.describe(code) if code else "unknown code version (stamp without one)"
  made_by = sorted({e.get("code") for e in (manifest or {"chunks": {}})["chunks"].values() if e.get("code")})
  command = command_line(stamp, controllers, out) if "episodes" in stamp else None
  prov = f"{command or 'python -m experiments.sweep --out ' + out}  @ {version}"
  bar.set_postfix_str("plots")
  plots = _plots(out, tables, prov) if tables else []
  bar.update(1)
  bar.close()
  timing = {}
  tpath = os.path.join(out, "timing.json")
  if os.path.exists(tpath):
    with open(tpath) as fh:
      timing = json.load(fh)
  md = ["# Monte Carlo robustness sweep", ""] + verdict(summary) + [""]
  md += [f"Produced by `{command}`" if command else "Produced by an unknown command (no config.json)",
         f"at code version {version}" + (f" (chunks made at {', '.join(made_by)})" if made_by and made_by != [version]
                                         else "") + "; settings and code stamp in config.json, chunk checksums in "
         f"{MANIFEST}.", ""]
  if stamp:
    md += [f"Episodes {stamp.get('episodes')}, T = {stamp.get('steps')} steps, plant {stamp.get('plant')}, "
           f"seed {stamp.get('seed')}, success tolerance {stamp.get('tol_px')} px.", "",
           "Sampling: " + ", ".join(f"{k}={v}" for k, v in stamp.get("sampling", {}).items() if k != "q_home"),
           ""]
  obst = any("penetrating_episodes" in x for x in summary.values())
  md += ["| controller | episodes | success [95% CI] | median conv. time [s] | limit-hit episodes | "
         "crossing episodes (max [rad]) | vel. viol. episodes (max) | acc. viol. episodes (max) | "
         "non-finite episodes | out-of-image episodes | blocked: episodes (success) | "
         "track error median / p99 [rad/s] | " + ("penetrating episodes (deepest [mm]) | " if obst else "") +
         "episodes/s |",
         "|---" * (14 if obst else 13) + "|"]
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
              + (f"{s['penetrating_episodes']} ({1e3 * s['deepest_penetration_m']:.3g}) | "
                 if "penetrating_episodes" in s else "- | " if obst else "")
              + f"{'-' if eps is None else f'{eps:.0f}'} |")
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
  missing = [n for n in controllers if n not in summary]
  if (n_episodes is not None and any(s["episodes"] != n_episodes for s in summary.values())) or missing:
    md += ["", f"Incomplete: some controllers have fewer than {n_episodes} episodes"
           + (f" (none: {', '.join(missing)})" if missing else "") + "."]
  if timing.get("_devices"):
    md += ["", f"Devices: {timing['_devices']}; total wall time of the last run {timing.get('_total_s', 0):.1f} s "
           "(episodes/s: run time only, compile excluded; see timing.json)."]
  md += ["", "Plots: " + ", ".join(f"[{p}]({p})" for p in plots), "",
         f"Violations count episodes above {VIOL_TOL:g}. Limit hits: steps at/over a true position limit (kinematic "
         "plant: stopped there); crossings: how far past it the command would have gone (kinematic) or went "
         "(dynamic). Blocked: episodes with a blocking position limit on the way to the target (success is "
         "then often impossible). Track error: max over steps and joints of |realised - commanded velocity| "
         "at the end of a period. 'ctrl@model': the controller with models joined by '+': configuration-"
         "dependent acceleration limits (envs.dynamics.LIMITS_MODELS: torque, ...) and the lag-aware bound's "
         "servo model (envs.dynamics.SERVO_MODELS: lag, lagdiag, lagonly; docs/lag_bounds.md), and rows "
         "models, stacked in order (fov: keep the features in the image, envs.fov; fovr: the same, robust to "
         "depth errors, latency and over-estimated accelerations; dist: keep the links off "
         "the obstacle scene's table and wall, envs.distance; --obstacles reports the penetrations; "
         "docs/rows.md). Penetrating (--obstacles): episodes whose closest link-obstacle signed distance over "
         "steps 0..T was below 0 (envs.distance.clearance_model; deepest in mm)."]
  _atomic_write_text(os.path.join(out, "report.md"), "\n".join(md) + "\n")
  return summary


def _main(argv=None) -> int:
  running_code()  # the code version as this process starts (its modules are being imported now)
  args = parse_args(argv)
  if args.report_only:
    write_report(args.out)
    print(open(os.path.join(args.out, "report.md")).read())
    return 0
  timing = run(args)
  if timing["_process"] != 0:
    return 0
  if timing["_complete"]:
    print(open(os.path.join(args.out, "report.md")).read())
  else:
    print(f"stopped after --max-chunks {args.max_chunks}; rerun to resume", file=sys.stderr)
  return 0


def main(argv=None) -> int:
  """The command line; bad input ends in one line `python -m experiments.sweep: error: ...` and status 2."""
  return _cli.guarded(_main, PROG, argv)


if __name__ == "__main__":
  sys.exit(main())
