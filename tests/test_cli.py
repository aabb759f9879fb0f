"""experiments/_cli.py: the one configuration style of the programs (a settings dataclass, its generated argparse
parser, presets, JSON config files, one-line errors), and every program's command line built from it. Fast:
parsing only, no MJX compile."""

from __future__ import annotations

import dataclasses
import importlib
import json
import pathlib
import re
import shlex

import pytest

from experiments import _cli
from qpjax.errors import QpjaxError

ROOT = pathlib.Path(__file__).resolve().parents[1]
PROGRAMS = ("bench_envs", "bench_solver", "obstacles", "paper", "paper_scenes", "policy", "render_episode", "sweep",
            "tune")
_S = _cli.setting


@dataclasses.dataclass(frozen=True)
class Toy:
  preset: str = _S("small", "sizes", choices=("small", "big"))
  T: int = _S(10, "steps")
  tol_px: float = _S(1.0, "tolerance [px]")
  float32: bool = _S(False, "single precision")
  remat: bool = _S(True, "checkpointing")
  n_substeps: int = _S(5, "physics steps", flag="--substeps", aliases=("--subs",))
  starts: tuple[str, ...] | None = _S(None, "starts", metavar="A:D")
  model: tuple[str, ...] = _S(("const",), "models", choices=("const", "affine"))
  gains: tuple[float, ...] = _S((2.0, 8.0), "gains", sep=",")
  arms: str = _S("layer,clip", "arms", sep=",", choices=("layer", "clip", "none"))
  budget_s: float | None = _S(None, "budget [s]")
  sampling: dict = _S(default_factory=lambda: dict(lam=1.0), help="sampling overrides")
  process_id: int | None = _S(None, "launch only", config=False)


TOY = _cli.Program(Toy, "toy", "a toy program", preset_field="preset",
                   presets=dict(big=dict(T=100, tol_px=2.0, sampling=dict(h=0.02))))


def _config(tmp_path, obj, name="c.json") -> str:
  p = tmp_path / name
  p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
  return str(p)


def test_defaults_and_flags():
  assert TOY.parse([]).settings == Toy()
  r = TOY.parse(["--T", "3", "--no-remat", "--float32", "--substeps", "2", "--starts", "1:1", "2:1", "--model",
                 "const", "affine", "--gains", "1,2,3", "--arms", "none", "--budget-s", "9"])
  assert r.settings == Toy(T=3, remat=False, float32=True, n_substeps=2, starts=("1:1", "2:1"),
                           model=("const", "affine"), gains=(1.0, 2.0, 3.0), arms="none", budget_s=9.0)
  assert TOY.parse(["--subs", "4"]).settings.n_substeps == 4  # an alias
  assert r.sources["T"] == "flag" and r.sources["tol_px"] == "default" and r.where("n_substeps") == "--substeps"
  assert r.given("T") and not r.given("tol_px")
  help_ = TOY.parser().format_help()
  for flag in ("--config", "--T", "--tol-px", "--float32", "--no-float32", "--no-remat", "--substeps", "--starts",
               "--gains", "(default 2,8)", "(default 10)"):
    assert flag in help_, flag
  assert "--sampling" not in help_ and "--process-id" in help_


def test_precedence_preset_config_flags(tmp_path):
  """defaults < preset < --config file < flags; dict fields merge key by key over the lower layers."""
  r = TOY.parse(["--preset", "big"])
  assert (r.settings.T, r.settings.tol_px, r.settings.sampling) == (100, 2.0, dict(lam=1.0, h=0.02))
  assert r.where("T") == "--preset big: T"
  c = _config(tmp_path, dict(T=7, sampling=dict(lam=3.0), arms=["clip", "none"]))
  r = TOY.parse(["--preset", "big", "--config", c, "--tol-px", "5"])
  s = r.settings
  assert (s.T, s.tol_px, s.n_substeps, s.arms) == (7, 5.0, 5, "clip,none")  # config > preset, flag > config
  assert s.sampling == dict(lam=3.0, h=0.02)
  assert r.where("T") == f"--config {c}: T" and r.where("tol_px") == "--tol-px" and r.where("sampling").startswith(
      "--config")
  c2 = _config(tmp_path, dict(preset="big"), "p.json")  # the preset named by the file
  assert TOY.parse(["--config", c2]).settings.T == 100
  assert TOY.parse(["--config", c2, "--preset", "small"]).settings.T == 10  # the flag names it


@pytest.mark.parametrize("text,words", [
    ('{"bogus": 1}', ("unknown key", "bogus", "known")),
    ('{"process_id": 1}', ("unknown key", "process_id")),  # config=False: a flag only
    ('{"T": "ten"}', ("T must be an integer", "'ten'")),
    ('{"T": 2.5}', ("T must be an integer",)),
    ('{"float32": 1}', ("float32 must be true or false",)),
    ('{"model": "const"}', ("model must be a list of strings",)),
    ('{"model": ["cubic"]}', ("model", "'cubic'", "choose among")),
    ('{"arms": "layer,x"}', ("arms", "'x'")),
    ('{"gains": [1, "a"]}', ("gains[1] must be a number",)),
    ('{"preset": "huge"}', ("preset must be one of", "'huge'")),
    ('{"sampling": 3}', ("sampling must be an object",)),
    ('[1]', ("expected a JSON object",)),
    ('{"T": ', ("not valid JSON", "line 1")),
])
def test_bad_config_one_line(text, words, tmp_path, capsys):
  c = _config(tmp_path, text)
  with pytest.raises(QpjaxError):
    TOY.parse(["--config", c])
  assert _cli.guarded(lambda argv: TOY.parse(argv), "toy", ["--config", c]) == 2
  err = capsys.readouterr().err.splitlines()
  assert len(err) == 1 and err[0].startswith(f"toy: error: --config {c}: "), err
  for w in words:
    assert w in err[0], (w, err[0])
  with pytest.raises(SystemExit) as e:
    _cli.guarded(lambda argv: TOY.parse(argv), "toy", ["--config", c], raise_exit=True)
  assert e.value.code == 2


@pytest.mark.parametrize("argv,words", [
    (["--T", "x"], ("--T", "'x'")),
    (["--model", "cubic"], ("--model", "'cubic'")),
    (["--gains", "1,a"], ("--gains", "numbers")),
    (["--bogus"], ("--bogus",)),
])
def test_bad_flag_one_line(argv, words, capsys):
  with pytest.raises(SystemExit) as e:
    TOY.parse(argv)
  assert e.value.code == 2
  err = capsys.readouterr().err.splitlines()
  assert len(err) == 1 and err[0].startswith("toy: error: ") and err[0].endswith("(see --help)"), err
  for w in words:
    assert w in err[0]


def test_choices_of_separated_flag():
  with pytest.raises(QpjaxError, match=r"--arms: unknown 'x'"):
    TOY.parse(["--arms", "layer,x"])


def test_json_round_trip(tmp_path):
  r = TOY.parse(["--preset", "big", "--gains", "3", "--starts", "1:2", "--process-id", "3"])
  js = _cli.to_json(r.settings)
  assert "process_id" not in js and js["gains"] == [3.0]
  back = TOY.parse(["--config", _config(tmp_path, js), "--process-id", "3"]).settings
  assert back == r.settings


def test_settings_types_refused():
  @dataclasses.dataclass(frozen=True)
  class Bad:
    x: list = _S(default_factory=list, help="a list is a tuple[X, ...]")

  with pytest.raises(TypeError, match="unsupported"):
    _cli.Program(Bad, "bad")
  with pytest.raises(TypeError, match="metadata"):
    _S(1, "x", flags="--y")
  with pytest.raises(TypeError, match="not fields"):
    _cli.Program(Toy, "toy", preset_field="preset", presets=dict(big=dict(bogus=1)))


# ------------------------------------------------------------------------------------------------ programs

def _module(name):
  return importlib.import_module(f"experiments.{name}")


def _resolved(name, argv):
  """The program's resolved settings for `argv` (its own parse entry, with its checks)."""
  m = _module(name)
  if name in ("tune", "policy"):
    return m.parse_args(argv)[0]
  if name == "render_episode":
    return m.parse_args(argv).settings
  if name in ("paper", "paper_scenes"):
    return m.CLI.parse(argv).settings
  return m.parse_args(argv)


@pytest.mark.parametrize("name", PROGRAMS)
def test_program_parser_and_help(name, capsys):
  """Every program has one settings dataclass, a parser with a flag per field, --config, and --help exits 0."""
  m = _module(name)
  assert isinstance(m.CLI, _cli.Program) and dataclasses.is_dataclass(m.CLI.cls)
  assert m.CLI.cls.__dataclass_params__.frozen
  help_ = m.build_parser().format_help()
  assert "--config" in help_
  for f in _cli.settings_fields(m.CLI.cls):
    for flag in f.flags:
      assert flag in help_, (name, flag)
  with pytest.raises(SystemExit) as e:
    m.main(["--help"])
  assert e.value.code == 0
  assert f"usage: python -m experiments.{name}" in capsys.readouterr().out


@pytest.mark.parametrize("name", PROGRAMS)
def test_program_config_round_trip(name, tmp_path):
  """A JSON config written from a program's resolved defaults reads back to the same settings (resolved by the
  program: sweep's and tune's with their sampling base merged in; and as `Program.parse` gives them)."""
  s = _resolved(name, [])
  assert _resolved(name, ["--config", _config(tmp_path, _cli.to_json(s))]) == s
  cli = _module(name).CLI
  s = cli.parse([]).settings
  assert cli.parse(["--config", _config(tmp_path, _cli.to_json(s), "raw.json")]).settings == s


def test_program_presets(tmp_path):
  """tune --preset and policy --gpu sit between the defaults and the config file."""
  from experiments import policy, tune
  c = _config(tmp_path, dict(batch=64))
  a, cfg, _ = policy.parse_args(["--gpu", "--config", c, "--iters", "7"])
  assert (cfg.batch, cfg.iters, cfg.hidden, cfg.depth) == (64, 7, policy.GPU_PRESET["hidden"], 2)
  a = tune.parse_args(["--preset", "gpu", "--config", _config(tmp_path, dict(T=50, sampling=dict(lam=6.0)), "t.json"),
                       "--steps", "3", "--set", "h_max=0.015"])[0]
  assert (a.batch, a.T, a.steps, a.rows) == (4096, 50, 3, "paper,torque")
  assert a.sampling == {**tune.SAMPLING, "h_min": 0.01, "h_max": 0.015, "lam": 6.0}


@pytest.mark.parametrize("name,argv,words", [
    ("tune", ["--test", "5"], ("--test (5) must be a positive multiple of --batch (8)",)),
    ("tune", ["--set", "lam=x"], ("--set lam=x", "a number")),
    ("tune", ["--rows", "bogus"], ("--rows", "'bogus'")),
    ("policy", ["--arms", "layer,qp"], ("--arms", "'qp'")),
    ("policy", ["--batch", "0"], ("--batch must be >= 1",)),
    ("paper", ["--only", "9.9"], ("--only", "'9.9'")),
    ("render_episode", ["--every", "0"], ("--every must be >= 1",)),
    ("bench_envs", ["--kinds", "mjx"], ("--kinds", "'mjx'")),
    ("bench_solver", ["--sizes", "0"], ("--sizes must be >= 1",)),
    ("bench_solver", ["--rows", "4,17"], ("--rows must be <= 16",)),
    ("paper_scenes", ["--samples", "0"], ("--samples must be >= 1",)),
    ("sweep", ["--episodes", "0"], ("--episodes must be >= 1",)),
    ("sweep", ["--cpu-devices", "-1"], ("--cpu-devices must be >= 0",)),
    ("bench_solver", ["--cpu-devices", "0"], ("--cpu-devices must be >= 1",)),
    ("obstacles", ["--controllers", "wln@dist"], ("--controllers wln@dist", "need the QP controller")),
    ("obstacles", ["--controllers", "qp@lag+dist"], ("--controllers qp@lag+dist", "rows models only")),
    ("sweep", ["--controllers", "qp@fov+dist+fov"], ("--controllers qp@fov+dist+fov", "'fov' is repeated")),
])
def test_program_bad_input_one_line(name, argv, words, capsys, tmp_path):
  argv = [*argv, "--config", _config(tmp_path, {})]
  try:
    rc = _module(name).main(argv)
  except SystemExit as e:
    rc = e.code
  assert rc == 2
  err = capsys.readouterr().err.splitlines()
  assert len(err) == 1 and err[0].startswith(f"python -m experiments.{name}: error: "), err
  for w in words:
    assert w in err[0], (w, err[0])


def test_host_devices(monkeypatch, capsys):
  """--cpu-devices: the XLA flag replaces an earlier device count and keeps the other flags, before jax starts its
  backends; after, the count stays and one warning says so; n <= 1 touches nothing."""
  from jax._src import xla_bridge
  monkeypatch.setenv("XLA_FLAGS", "--xla_foo=1 --xla_force_host_platform_device_count=4")
  monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
  _cli.host_devices(1, "prog")
  assert _cli.os.environ["XLA_FLAGS"] == "--xla_foo=1 --xla_force_host_platform_device_count=4"
  _cli.host_devices(2, "prog")
  assert _cli.os.environ["XLA_FLAGS"] == "--xla_foo=1 --xla_force_host_platform_device_count=2"
  monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: True)
  _cli.host_devices(3, "prog")
  assert _cli.os.environ["XLA_FLAGS"] == "--xla_foo=1 --xla_force_host_platform_device_count=2"
  err = capsys.readouterr().err.splitlines()
  assert len(err) == 1 and err[0].startswith("prog: warning: --cpu-devices 3"), err


# Documented command lines that name flags of older versions of a program (kept as the record of how a figure
# or table was made) or are not one command: they are not expected to parse today.
HISTORICAL = (("docs/figures.md", "--w-cross"), ("docs/tune_results.md", "--lam 12"),
              ("docs/bench_solver_gpu.md", "--iters 16,28"), ("docs/sweep_runs.md", "$i"))


def documented_commands():
  """(file:line, program, argv) of every `python -m experiments.X ...` in README.md, docs/*.md and the programs'
  own text (continuation lines joined; lines with placeholders, config files or '...' left out)."""
  files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "experiments").glob("*.py"))]
  out = []
  for f in files:
    lines = f.read_text().splitlines()
    i = 0
    while i < len(lines):
      line, j = lines[i], i
      while line.rstrip().endswith("\\") and j + 1 < len(lines):
        line, j = line.rstrip().rstrip("\\") + " " + lines[j + 1].strip(), j + 1
      for m in re.finditer(r"python -m experiments\.([a-z_]+)(?=[\s`]|$)", line):
        seg = re.split(r"\s#", line[m.start():].split("`")[0])[0].strip().rstrip(".,;:")
        rel = str(f.relative_to(ROOT))
        if (any(c in seg for c in "\"'[<{|(") or "..." in seg or "--config" in seg
                or any(rel == h and pat in seg for h, pat in HISTORICAL)):
          continue
        out.append((f"{rel}:{i + 1}", m.group(1), shlex.split(seg)[3:]))
      i = j + 1
  return out


def test_documented_command_lines_parse():
  cmds = documented_commands()
  assert len(cmds) > 60 and {p for _, p, _ in cmds} == set(PROGRAMS)
  for where, name, argv in cmds:
    if argv == ["--help"]:
      continue
    try:
      _resolved(name, argv)
    except (SystemExit, QpjaxError) as e:
      raise AssertionError(f"{where}: python -m experiments.{name} {shlex.join(argv)}: {e!r}") from None


def test_documented_values():
  """A few documented command lines resolve to the settings they name."""
  s = _resolved("sweep", shlex.split("--preset plain --episodes 100000 --steps 100 --chunk 2048 --controllers qp "
                                     "--out results/sweep_1e5 --set accel_ratio_min=1 accel_ratio_max=1 h_min=0.015 "
                                     "h_max=0.02"))
  assert (s.episodes, s.steps, s.chunk, s.controllers, s.preset) == (100000, 100, 2048, "qp", "plain")
  assert s.sampling == dict(accel_ratio_min=1.0, accel_ratio_max=1.0, h_min=0.015, h_max=0.02)
  r = _module("render_episode").parse_args(shlex.split("--paper 8.3 --controller qp --view both --every 4"))
  assert (r.settings.paper, r.settings.every, r.given("steps")) == ("8.3", 4, False)
  s = _resolved("bench_solver", shlex.split("--sizes 1048576,4194304 --peer-max-batch 1048576 --latency-reps 200 "
                                            "--control-episodes 0 --out results/bench_solver_gpu"))
  assert s.sizes == (1048576, 4194304) and s.control_episodes == 0 and s.latency_reps == 200
  s = _resolved("paper", ["--only", "8.1,8.3", "--no-figures"])
  assert s.only == "8.1,8.3" and not s.figures and s.filmstrips
