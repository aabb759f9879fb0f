"""envs.sampling, envs.sharding and experiments.sweep (SPEC section 9).

One tiny sweep shape (6 episodes in chunks of 4, T = 8, two controllers) run three ways in-process:
uninterrupted, interrupted by --max-chunks and resumed; plus one subprocess on 4 forced host devices
(chunks of 3, padded to 4, sharded) and one real multi-process run (2 processes x 2 CPU devices, a local
coordinator, Gloo collectives) of one controller on the same chunks. A shared persistent compilation cache
makes the in-process reruns (corrupt chunks, stamps) cheap. The 4-device subprocess compiles programs of its
own (sharded over 4 devices: no cache hits), so it is started before the in-process run and runs alongside
it; the in-process sweeps compile their two controllers in two threads (--compile-workers 2; the programs
and results do not depend on it).
"""

import hashlib
import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import _mjx_import, ibvs, sampling
from experiments import _provenance, sweep
from qpjax import QpjaxError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CTRLS = "qp,inverse_jacobian"
N_EP, STEPS = 6, 8


def _args(out, cache, chunk=4, *extra):
  return ["--episodes", str(N_EP), "--chunk", str(chunk), "--steps", str(STEPS), "--controllers", CTRLS,
          "--out", str(out), "--cache-dir", str(cache), "--compile-workers", "2", *extra]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
  """The session's persistent compilation cache (tests/conftest.py; QPJAX_TEST_CACHE keeps it across runs), so
  that the sweep's subprocesses share it too; a folder of this module's own if there is none."""
  d = jax.config.jax_compilation_cache_dir
  if d:
    return d
  d = tmp_path_factory.mktemp("xla_cache")
  try:  # the persistent cache is initialised once per process: point it here
    from jax._src import compilation_cache
    compilation_cache.reset_cache()
  except Exception:  # noqa: BLE001 -- private API; without it the reruns only compile again
    pass
  return d


@pytest.fixture(scope="module")
def full_run(tmp_path_factory, cache, request):
  """The uninterrupted in-process run; if a selected test needs `sharded_run`, its subprocess is started
  first, so that it runs alongside."""
  if any("sharded_run" in getattr(it, "fixturenames", ()) for it in request.session.items):
    request.getfixturevalue("sharded_proc")
  out = tmp_path_factory.mktemp("full")
  assert sweep.main(_args(out, cache)) == 0
  return out


@pytest.fixture(scope="module")
def resumed_run(tmp_path_factory, cache, full_run):
  out = tmp_path_factory.mktemp("resumed")
  sweep.main(_args(out, cache, 4, "--max-chunks", "1"))  # "killed" after one chunk file
  first = sorted(os.listdir(out / "chunks" / "qp"))
  assert first == ["chunk_00000.npz"] and not (out / "chunks" / "inverse_jacobian").exists()
  assert not (out / "report.md").exists()
  mtime = os.path.getmtime(out / "chunks" / "qp" / "chunk_00000.npz")
  sweep.main(_args(out, cache))
  assert os.path.getmtime(out / "chunks" / "qp" / "chunk_00000.npz") == mtime  # skipped, not redone
  return out


def _merged(out, ctrl):
  return sweep.load_chunks(str(out), ctrl)


def test_resume_equals_uninterrupted(full_run, resumed_run):
  for c in CTRLS.split(","):
    files = sorted(os.listdir(full_run / "chunks" / c))
    assert files == ["chunk_00000.npz", "chunk_00001.npz"]
    assert sorted(os.listdir(resumed_run / "chunks" / c)) == files
    a, b = _merged(full_run, c), _merged(resumed_run, c)
    assert set(a) == set(b)
    for k in a:
      np.testing.assert_array_equal(a[k], b[k], err_msg=f"{c}: {k}")
    np.testing.assert_array_equal(a["index"], np.arange(N_EP))
  assert not [f for f in os.listdir(resumed_run / "chunks" / "qp") if f.startswith(".tmp")]


def test_same_episodes_for_every_controller(full_run):
  a, b = (_merged(full_run, c) for c in CTRLS.split(","))
  for k in a:
    if k.startswith("f_"):
      np.testing.assert_array_equal(a[k], b[k])


def test_report(full_run):
  for f in ("report.md", "summary.json", "episodes.csv", "episodes.json", "timing.json", "config.json",
            "conv_time_hist.png", "success_vs_accel_ratio.png", "success_vs_depth_scale.png",
            "success_vs_focal_scale.png", "success_vs_noise_std.png", "success_vs_latency.png"):
    assert (full_run / f).exists(), f
  summary = json.loads((full_run / "summary.json").read_text())
  assert set(summary) == set(CTRLS.split(","))
  for s in summary.values():
    assert s["episodes"] == N_EP
    lo, hi = s["success_ci95"]
    assert 0 <= lo <= s["success"] <= hi <= 1
    assert s["nonfinite_episodes"] == 0
  lines = (full_run / "episodes.csv").read_text().strip().splitlines()
  assert len(lines) == 1 + N_EP * 2 and lines[0].startswith("controller,index,")
  ep = json.loads((full_run / "episodes.json").read_text())
  assert len(ep["qp"]["success"]) == N_EP
  timing = json.loads((full_run / "timing.json").read_text())
  assert timing["_complete"] and timing["qp"]["episodes"] == N_EP and timing["qp"]["episodes_per_s"] > 0
  md = (full_run / "report.md").read_text()
  assert "| qp |" in md and "| inverse_jacobian |" in md


def _one_line_error(capsys, *names):
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("python -m experiments.sweep: error: "), err
  for n in names:
    assert n in err[0], (n, err[0])
  return err[0]


def test_settings_mismatch_refused(full_run, cache, capsys):
  capsys.readouterr()
  assert sweep.main(_args(full_run, cache, 4, "--seed", "1")) == 2
  _one_line_error(capsys, "other settings", "seed: 0 -> 1")
  with pytest.raises(QpjaxError, match="other settings"):
    sweep.run(sweep.parse_args(_args(full_run, cache, 4, "--seed", "1")))


def _clean_env(**extra):
  env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
  return dict(env, JAX_PLATFORMS="cpu", **extra)


@pytest.fixture(scope="module")
def sharded_proc(tmp_path_factory, cache):
  """Starts the 4-device sweep subprocess of `sharded_run` (it runs while the in-process fixtures run)."""
  out = tmp_path_factory.mktemp("sharded")
  env = _clean_env(XLA_FLAGS="--xla_force_host_platform_device_count=4")
  log = tmp_path_factory.mktemp("sharded_log") / "stderr.txt"
  with open(log, "w") as err:  # a file, not a pipe: nobody reads while it runs
    p = subprocess.Popen([sys.executable, "-m", "experiments.sweep", *_args(out, cache, 3)], cwd=ROOT, env=env,
                         stdout=subprocess.DEVNULL, stderr=err, text=True)
  yield p, out, log
  if p.poll() is None:
    p.kill()
    p.wait()


@pytest.fixture(scope="module")
def sharded_run(sharded_proc):
  """Chunks of 3 on 4 forced host devices of one process (padded to 4, sharded)."""
  p, out, log = sharded_proc
  try:
    p.wait(timeout=900)
  except subprocess.TimeoutExpired:
    p.kill()
    raise
  assert p.returncode == 0, log.read_text()[-3000:]
  return out


def test_sharded_4_devices_equals_1(full_run, sharded_run):
  """Chunks of 3 on 4 forced host devices (padded to 4, sharded) give the same per-episode results.

  Integer and boolean metrics (success, crossings, hits, fallbacks) are identical; floats agree to rounding
  amplified by the closed loop (1e-4 relative; measured 1.1e-5 on one episode's mean line deviation with the
  envs.multibody kinematics, 3e-7 before with MJX's). They are not bit-identical since the solver works in staged
  batches whose width follows the chunk (6 episodes on one device vs 1 per device here), and XLA's CPU
  kernels round differently across batch widths (vector body vs remainder loop): measured 3e-7 relative on
  the final feature error of unconverged episodes, 150 steps after the first difference."""
  assert json.loads((sharded_run / "timing.json").read_text())["_devices"]["count"] == 4
  assert len(os.listdir(sharded_run / "chunks" / "qp")) == 2
  for c in CTRLS.split(","):
    a, b = _merged(full_run, c), _merged(sharded_run, c)
    for k in a:
      if a[k].dtype.kind == "f":
        np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-9, err_msg=f"{c}: {k}")
      else:
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"{c}: {k}")


def test_episode_programs_trace_under_shard_map_type_check(tmp_path):
  """The sweep's episode programs run under `jax.shard_map` with its default type check of the varying mesh
  axes (check_vma): every loop carry and switch branch that starts as a constant (a zero command, a cleared
  saturation flag, a line search's bracket, the one-controller padding branch) is typed as the sharded data
  (`qpjax.numerics.match_varying`). Traced on the dynamic plant with obstacles and every kind of model
  (limits, servo, rows); tracing is enough (the check is on types), so nothing is compiled."""
  argv = ["--plant", "dynamic", "--obstacles", "--controllers", "inverse_jacobian,qp@torque+lag,qp@fovr+dist",
          "--episodes", "2", "--chunk", "2", "--steps", "2", "--out", str(tmp_path), "--cache-dir", ""]
  args = sweep.parse_args(argv)
  st = sweep.setup(args)
  progs = sweep.Programs(args, st, st.names)
  eps = jax.eval_shape(progs.sampler, progs.key, progs.indices(0))[0]
  for name, program in progs.programs.items():
    metrics, _ = jax.eval_shape(program, progs.index(0), eps)
    assert metrics.success.shape == (progs.B,), name


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


DIST_CTRL = "inverse_jacobian"  # the cheapest program to compile; the machinery doesn't depend on the controller


DISTRIBUTED = os.environ.get("QPJAX_TEST_DISTRIBUTED", "") not in ("", "0")


@pytest.fixture(scope="module")
def distributed_run(tmp_path_factory, cache):
  """`--distributed` for real: 2 processes on localhost (a local coordinator, Gloo CPU collectives), each with 2
  CPU devices (4 global devices), the same chunks of 3 as `sharded_run`. Process 0 gets the coordinator by
  flags, process 1 by the JAX_* environment variables; process 1 gets its own --out, which must stay unused."""
  out0, out1 = tmp_path_factory.mktemp("dist0"), tmp_path_factory.mktemp("dist1") / "unused"
  port = _free_port()
  base = ["--episodes", str(N_EP), "--chunk", "3", "--steps", str(STEPS), "--controllers", DIST_CTRL,
          "--cache-dir", str(cache), "--compile-workers", "1", "--distributed"]
  flags = dict(XLA_FLAGS="--xla_force_host_platform_device_count=2")
  procs = [
      subprocess.Popen([sys.executable, "-m", "experiments.sweep", *base, "--out", str(out0), "--coordinator",
                        f"localhost:{port}", "--num-processes", "2", "--process-id", "0"],
                       cwd=ROOT, env=_clean_env(**flags), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                       text=True),
      subprocess.Popen([sys.executable, "-m", "experiments.sweep", *base, "--out", str(out1)], cwd=ROOT,
                       env=_clean_env(**flags, JAX_COORDINATOR_ADDRESS=f"localhost:{port}",
                                      JAX_NUM_PROCESSES="2", JAX_PROCESS_ID="1"),
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)]
  res = []
  try:
    for p in procs:
      o, e = p.communicate(timeout=900)
      res.append((p.returncode, o, e))
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
  for i, (rc, o, e) in enumerate(res):
    assert rc == 0, f"process {i}: {e[-3000:]}"
  return out0, out1, res


@pytest.mark.skipif(not DISTRIBUTED, reason="set QPJAX_TEST_DISTRIBUTED=1: two more compiles, 1-6 min on 2 cores")
def test_distributed_two_processes_equal_one(distributed_run, sharded_run, full_run):
  """The merged chunks of the 2-process run equal the 1-process run on the same 4-device layout bit for bit
  (and the 1-device run within rounding, through test_sharded_4_devices_equals_1); only process 0 wrote."""
  out0, out1, res = distributed_run
  dev = json.loads((out0 / "timing.json").read_text())["_devices"]
  assert dev["processes"] == 2 and dev["count"] == 4, dev
  assert not out1.exists(), "process 1 wrote into its --out"
  report = [line for line in res[0][1].splitlines() if not line.startswith("[Gloo] ")]  # Gloo's C++ lines
  assert report[0] == "# Monte Carlo robustness sweep"
  assert "Monte Carlo" not in res[1][1]  # process 1 prints no report
  assert sorted(os.listdir(out0 / "chunks" / DIST_CTRL)) == ["chunk_00000.npz", "chunk_00001.npz"]
  a, b = _merged(sharded_run, DIST_CTRL), _merged(out0, DIST_CTRL)
  assert set(a) == set(b)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  np.testing.assert_array_equal(b["index"], np.arange(N_EP))
  c = _merged(full_run, DIST_CTRL)
  for k in ("success", "converged", "conv_step", "limit_hits", "nonfinite", "fallbacks"):
    np.testing.assert_array_equal(c[f"m_{k}"], b[f"m_{k}"], err_msg=k)
  man = json.loads((out0 / "manifest.json").read_text())
  assert set(man["chunks"]) == {f"{DIST_CTRL}/chunk_00000.npz", f"{DIST_CTRL}/chunk_00001.npz"}


# ------------------------------------------------------------------------------------------- sampling

@pytest.fixture(scope="module")
def scene():
  return ibvs.make_ibvs_scene()


@pytest.fixture(scope="module")
def cfg():
  return sampling.make_config()


@pytest.fixture(scope="module")
def default_sampler(scene, cfg):
  """make_sampler of the default config; called at one batch size (16) only, so it compiles once."""
  return sampling.make_sampler(scene, cfg)


@pytest.fixture(scope="module")
def drawn(default_sampler):
  key = jax.random.PRNGKey(3)
  return default_sampler(key, jnp.arange(16)), default_sampler(key, jnp.arange(8, 24))


def test_sampling_deterministic_per_index(drawn):
  (ep, fac), (ep2, fac2) = drawn
  for a, b in zip(jax.tree_util.tree_leaves((ep, fac)), jax.tree_util.tree_leaves((ep2, fac2))):
    np.testing.assert_array_equal(np.asarray(a)[8:], np.asarray(b)[:8])
  assert not np.array_equal(np.asarray(ep.q0[0]), np.asarray(ep.q0[1]))


def test_sampling_feasible_and_in_range(scene, cfg, drawn):
  ep, fac = drawn[0]
  obs = jax.jit(jax.vmap(lambda q: ibvs.observe(scene, q)))(ep.q0)  # one compile, not one per operation
  uv = np.asarray(obs.s).reshape(16, -1, 2)
  m = float(cfg.margin_px)
  assert np.all(np.asarray(obs.Z) > float(cfg.z_min))
  assert np.all(np.abs(uv[..., 0]) <= scene.width / 2 - m) and np.all(np.abs(uv[..., 1]) <= scene.height / 2 - m)
  st = np.asarray(ep.s_star).reshape(16, -1, 2)
  assert np.all(np.abs(st[..., 0]) <= scene.width / 2 - m) and np.all(np.abs(st[..., 1]) <= scene.height / 2 - m)
  lim = scene.robot.limits
  assert np.all(np.asarray(ep.q0) >= np.asarray(lim.q_min)) and np.all(np.asarray(ep.q0) <= np.asarray(lim.q_max))
  f = lambda x: np.asarray(x)
  assert np.all(np.abs(f(fac.focal_scale) - 1) <= 0.1 + 1e-12)
  assert np.all((f(fac.depth_scale) >= 1 / 1.5 - 1e-12) & (f(fac.depth_scale) <= 1.5 + 1e-12))
  assert np.all((f(fac.accel_ratio) >= 0.5 - 1e-12) & (f(fac.accel_ratio) <= 2 + 1e-12))
  assert np.all((f(ep.h) >= 0.01) & (f(ep.h) <= 0.02)) and set(np.unique(f(ep.latency))) <= {0.0, 1.0}
  np.testing.assert_allclose(f(ep.true_limits.a_max), f(ep.limits.a_max) * f(fac.accel_ratio)[:, None])
  np.testing.assert_allclose(f(ep.true_limits.a_min), f(ep.limits.a_min) * f(fac.accel_ratio)[:, None])
  np.testing.assert_array_equal(f(ep.limits.a_max), np.broadcast_to(f(lim.a_max), (16, 7)))
  assert np.all(f(fac.start_err) > 0)


def test_sampling_config_validation(scene):
  with pytest.raises(QpjaxError, match="unknown"):
    sampling.make_config(bogus=1.0)
  with pytest.raises(QpjaxError, match="accel_ratio_min"):
    sampling.make_config(accel_ratio_min=2.0, accel_ratio_max=1.0)
  with pytest.raises(QpjaxError, match="latency_prob"):
    sampling.make_config(latency_prob=1.5)
  with pytest.raises(QpjaxError, match="q_home"):
    sampling.check_config(scene, sampling.make_config(q_home=np.zeros(7)))  # looks away from the cube


def test_wilson():
  lo, hi = sweep.wilson(5, 10)
  np.testing.assert_allclose([lo, hi], [0.2366, 0.7634], atol=1e-4)
  lo, hi = sweep.wilson(0, 10)
  assert lo == 0 and abs(hi - 0.2775) < 1e-4
  assert sweep.wilson(0, 0) == (0.0, 1.0)


def test_cli_config_file(tmp_path):
  p = tmp_path / "c.json"
  p.write_text(json.dumps(dict(episodes=7, steps=5, sampling=dict(noise_max=0.0))))
  a = sweep.parse_args(["--config", str(p), "--steps", "9", "--set", "latency_prob=0"])
  # the default preset (mixture) is the base that the file and --set override
  assert a.episodes == 7 and a.steps == 9 and a.preset == "mixture"
  assert a.sampling == {**sampling.MIXTURE, "noise_max": 0.0, "latency_prob": 0.0}
  a = sweep.parse_args(["--config", str(p), "--preset", "plain", "--set", "latency_prob=0"])
  assert a.sampling == dict(noise_max=0.0, latency_prob=0.0)
  assert a.controllers == sweep.DEFAULTS["controllers"]
  with pytest.raises(SystemExit):
    sweep.parse_args(["--help"])


def test_sampling_blocking_limit(scene, default_sampler):
  """block_prob = 1: every episode has one of joints 1-4 limited (true = estimated) between q0 and the
  target, on the target side, at block_min..block_max of the way; every other limit is the data sheet's.
  The default config's no-block check draws 16 episodes with the module's default sampler (its one compiled
  shape; episodes 0-3 are those of a 4-episode draw, test_sampling_deterministic_per_index)."""
  cfg_b = sampling.make_config(block_prob=1.0, block_min=0.4, block_max=0.6)
  ep, fac = sampling.make_sampler(scene, cfg_b)(jax.random.PRNGKey(5), jnp.arange(16))
  f = lambda x: np.asarray(x)
  lim = scene.robot.limits
  jb = f(fac.block)
  assert np.all((jb >= 0) & (jb < 4))
  np.testing.assert_array_equal(f(ep.limits.q_min), f(ep.true_limits.q_min))
  np.testing.assert_array_equal(f(ep.limits.q_max), f(ep.true_limits.q_max))
  for i in range(16):
    j = jb[i]
    changed = (f(ep.limits.q_min[i]) != f(lim.q_min)) | (f(ep.limits.q_max[i]) != f(lim.q_max))
    assert changed.sum() == 1 and changed[j]
    q0 = f(ep.q0[i])[j]
    new = f(ep.limits.q_max[i])[j] if f(ep.limits.q_max[i])[j] != f(lim.q_max)[j] else f(ep.limits.q_min[i])[j]
    assert f(ep.limits.q_min[i])[j] < q0 < f(ep.limits.q_max[i])[j]
    frac = (new - q0) / (f(fac.q_target[i])[j] - q0)  # the target configuration is beyond the limit
    assert 0.4 - 1e-9 <= frac <= 0.6 + 1e-9
  none = default_sampler(jax.random.PRNGKey(5), jnp.arange(16))[1]
  assert np.all(f(none.block) == -1)
  with pytest.raises(QpjaxError, match="block_prob"):
    sampling.make_config(block_prob=2.0)
  with pytest.raises(QpjaxError, match="block_min"):
    sampling.make_config(block_min=0.8, block_max=0.5)


def test_unknown_limits_model_refused(tmp_path, capsys):
  argv = ["--episodes", "2", "--controllers", "qp@bogus", "--out", str(tmp_path / "x"), "--cache-dir", ""]
  with pytest.raises(QpjaxError, match="limits model"):
    sweep.parse_args(argv)
  assert sweep.main(argv) == 2
  _one_line_error(capsys, "--controllers qp@bogus", "'bogus'")
  assert not (tmp_path / "x").exists()


# ------------------------------------------------------------------------------------------- bad input

BAD_INPUT = [  # (argv, (words the one-line error must contain))
    (["--set", "noise_max=abc"], ("--set noise_max=abc", "a number")),
    (["--set", "bogus=1"], ("--set bogus", "unknown field", "noise_max")),
    (["--set", "noise_max"], ("--set expects FIELD=VALUE",)),
    (["--set", "n_candidates=2.5"], ("n_candidates", "an integer")),
    (["--controllers", "nope"], ("--controllers nope", "'nope'", "inverse_jacobian")),
    (["--controllers", "wln@lag"], ("--controllers wln@lag", "QP controller")),
    (["--controllers", "qp@lag"], ("--controllers qp@lag", "'lag'", "--plant dynamic")),
    (["--controllers", "qp@torque+torque80"], ("--controllers qp@torque+torque80", "at most one")),
    (["--controllers", ","], ("--controllers", "no controller")),
    (["--config", "/nonexistent/c.json"], ("--config /nonexistent/c.json", "cannot read")),
    (["--episodes", "0"], ("--episodes must be >= 1",)),
    (["--tol-px", "-1"], ("--tol-px",)),
]


@pytest.mark.parametrize("argv,words", BAD_INPUT, ids=[" ".join(a) for a, _ in BAD_INPUT])
def test_bad_input_one_line(argv, words, capsys, tmp_path):
  assert sweep.main([*argv, "--out", str(tmp_path / "o"), "--cache-dir", ""]) == 2
  _one_line_error(capsys, *words)
  assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("text,words", [
    ("{not json", ("not valid JSON", "line 1")),
    ("[1, 2]", ("expected a JSON object",)),
    ('{"episodes": "abc"}', ("episodes must be an integer", "'abc'")),
    ('{"bogus": 1}', ("unknown key", "bogus")),
    ('{"float32": 1}', ("float32 must be true or false",)),
    ('{"controllers": [1]}', ("controllers",)),
    ('{"plant": "mjx"}', ("plant must be one of",)),
    ('{"sampling": {"noise_max": "x"}}', ("sampling.noise_max must be a number",)),
    ('{"sampling": {"bogus": 1}}', ("sampling.bogus", "unknown sampling field")),
    ('{"sampling": 3}', ("sampling must be an object",)),
])
def test_bad_config_file_one_line(text, words, tmp_path, capsys):
  p = tmp_path / "c.json"
  p.write_text(text)
  assert sweep.main(["--config", str(p), "--out", str(tmp_path / "o")]) == 2
  _one_line_error(capsys, str(p), *words)


def test_bad_value_in_run_one_line(tmp_path, capsys):
  """Range checks of envs.sampling.make_config (run time, before any compile) end in one line too."""
  assert sweep.main(["--set", "noise_max=-1", "--out", str(tmp_path / "o"), "--cache-dir", ""]) == 2
  _one_line_error(capsys, "noise_max must be >= 0")


def test_argparse_error_one_line(capsys):
  with pytest.raises(SystemExit) as e:
    sweep.main(["--plant", "mjx"])
  assert e.value.code == 2
  _one_line_error(capsys, "--plant", "'mjx'")
  with pytest.raises(SystemExit):
    sweep.main(["--episodes", "many"])
  _one_line_error(capsys, "--episodes", "'many'")


def test_report_only_without_chunks_one_line(tmp_path, capsys):
  assert sweep.main(["--report-only", "--out", str(tmp_path / "none")]) == 2
  _one_line_error(capsys, "no chunks to report")


def test_command_line_quiet_and_one_line_error():
  """The real command: nothing on stdout (no 'Failed to import warp' lines from MJX), one line on stderr."""
  r = subprocess.run([sys.executable, "-m", "experiments.sweep", "--set", "noise_max=abc"], cwd=ROOT,
                     env=_clean_env(), capture_output=True, text=True, timeout=300)
  assert r.returncode == 2
  assert r.stdout == ""
  assert r.stderr.splitlines() == ["python -m experiments.sweep: error: --set noise_max=abc: noise_max must be "
                                   "a number"], r.stderr


def test_mjx_import_filter():
  """Only the exact absent-Warp lines are dropped; a broken Warp or anything else still prints."""
  text = ("Failed to import warp: No module named 'warp'\n"
          "Failed to import mujoco_warp: No module named 'warp'\n"
          "Failed to import mujoco_warp: No module named 'warp.config'\n"
          "Failed to import warp: CUDA driver too old\n"
          "something else\n")
  assert _mjx_import.filter_expected(text) == "Failed to import warp: CUDA driver too old\nsomething else\n"


# ------------------------------------------------------------------------------------------- report

def _summary(**over):
  base = dict(episodes=100, success=0.5, success_ci95=[0.4, 0.6], median_conv_time_s=1.0, converged=50,
              crossing_episodes=3, worst_crossing_max_rad=0.004, nonfinite_episodes=0)
  return {**base, **over}


def test_verdict_sentences():
  s = {"qp": _summary(success=0.9, success_ci95=[0.83, 0.94], crossing_episodes=0, worst_crossing_max_rad=0.0,
                      median_conv_time_s=1.2, converged=90),
       "wln": _summary(success=0.7, success_ci95=[0.6, 0.78], crossing_episodes=5, median_conv_time_s=0.8),
       "gpm": _summary(success=0.7, success_ci95=[0.6, 0.78], crossing_episodes=5, median_conv_time_s=None,
                       converged=0, nonfinite_episodes=2)}
  v = sweep.verdict(s)
  assert v[0].startswith("Highest success: qp, 0.900 [0.830, 0.940] (90 of 100 episodes")
  assert "next: wln and gpm (tie), 0.700" in v[0] and v[0].endswith("the intervals separate.")
  assert v[1].startswith("Fewest episodes crossing a true position limit: qp, 0 of 100")
  assert "most: wln and gpm (tie), 5 of 100 (worst 4 mrad)" in v[1]
  assert v[2].startswith("Fastest median convergence (converged episodes only): wln, 0.800 s over 50")
  assert "slowest: qp, 1.200 s over 90" in v[2] and v[2].endswith("never converged: gpm.")
  assert v[3] == "Non-finite values in gpm (2 episodes)."
  s["wln"]["success_ci95"] = [0.6, 0.85]  # overlapping intervals
  assert sweep.verdict(s)[0].endswith("overlap, so this ranking is not conclusive.")
  one = sweep.verdict({"qp": _summary()})
  assert one[0].startswith("Success: qp, 0.500") and one[3] == "No non-finite values in any episode."
  tie = sweep.verdict({"a": _summary(median_conv_time_s=None), "b": _summary(median_conv_time_s=None)})
  assert tie[0].startswith("Success (every controller the same): 0.500")
  assert tie[2] == "No controller converged in any episode (convergence time undefined)."


def test_report_head_and_provenance(full_run):
  md = (full_run / "report.md").read_text().splitlines()
  summary = json.loads((full_run / "summary.json").read_text())
  assert md[0] == "# Monte Carlo robustness sweep" and md[2:6] == sweep.verdict(summary)
  stamp = json.loads((full_run / "config.json").read_text())
  version = _provenance.describe(stamp["code"])
  assert f"Produced by `{stamp['command']}`" in md and any(version in line for line in md)
  # the recorded command reproduces the stamp's settings
  a = sweep.parse_args(shlex.split(stamp["command"])[3:])
  for k in sweep.STAMP_KEYS:
    assert getattr(a, k) == stamp[k], k
  assert a.controllers == CTRLS
  png = (full_run / "success_vs_latency.png").read_bytes()
  assert b"Description" in png and b"experiments.sweep --episodes 6" in png and version.encode() in png


# ------------------------------------------------------------------------------------------- stamps, checksums

def test_code_version(tmp_path):
  (tmp_path / "a").mkdir()
  (tmp_path / "a" / "x.py").write_text("x = 1\n")
  (tmp_path / "b.py").write_text("y = 2\n")
  pats = ("a/*.py", "b.py")
  h1 = _provenance.source_sha256(pats, str(tmp_path))
  assert _provenance.source_files(pats, str(tmp_path)) == ["a/x.py", "b.py"]
  (tmp_path / "a" / "x.py").write_text("x = 2\n")
  assert _provenance.source_sha256(pats, str(tmp_path)) != h1
  (tmp_path / "a" / "x.py").write_text("x = 1\n")
  assert _provenance.source_sha256(pats, str(tmp_path)) == h1
  (tmp_path / "a" / "new.py").write_text("")  # a new file counts
  assert _provenance.source_sha256(pats, str(tmp_path)) != h1
  code = _provenance.code_version(pats, str(tmp_path))
  assert code["git"] is None and code["package"] and code["libraries"]["jax"] == jax.__version__
  assert _provenance.describe(code) == f"{code['package']}+src:{code['source_sha256'][:12]}"
  assert _provenance.describe(dict(code, git=dict(commit="ab" * 20, dirty=True))) == "abababababab+dirty"
  here = _provenance.code_version(sweep.EPISODE_SOURCES)
  assert "envs/sampling.py" in here["source_files"] and "qpjax/solver.py" in here["source_files"]
  if os.path.isdir(os.path.join(ROOT, ".git")):
    assert here["git"] is not None and len(here["git"]["commit"]) == 40


def _copy(src, dst):
  shutil.copytree(src, dst)
  return dst


def _edit_json(path, fn):
  d = json.loads(path.read_text())
  fn(d)
  path.write_text(json.dumps(d))


def test_code_stamp_refuses_other_sources(full_run, cache, tmp_path, capsys):
  out = _copy(full_run, tmp_path / "other_code")
  _edit_json(out / "config.json", lambda d: d["code"].update(source_sha256="0" * 64))
  capsys.readouterr()
  assert sweep.main(_args(out, cache)) == 2
  _one_line_error(capsys, "other episode-defining code", "000000000000")
  _edit_json(out / "config.json", lambda d: d.pop("code"))  # a stamp from before code versions
  assert sweep.main(_args(out, cache)) == 2
  _one_line_error(capsys, "no code version")


def test_other_commit_same_sources_warns_and_resumes(full_run, cache, tmp_path, capsys):
  out = _copy(full_run, tmp_path / "other_commit")
  _edit_json(out / "config.json", lambda d: d["code"].update(git=dict(commit="0" * 40, dirty=False, changed=[])))
  mtimes = {p: os.path.getmtime(p) for p in (out / "chunks").rglob("*.npz")}
  capsys.readouterr()
  assert sweep.main(_args(out, cache)) == 0
  err = capsys.readouterr().err
  assert "warning: resuming a run started at 000000000000" in err
  assert {p: os.path.getmtime(p) for p in (out / "chunks").rglob("*.npz")} == mtimes  # nothing recomputed


def test_corrupt_chunks_detected_and_recomputed(full_run, cache, tmp_path, capsys):
  """The first 100 bytes of a chunk kept, a chunk missing from the manifest: --report-only leaves them out
  with a warning (it used to crash with BadZipFile); a resumed run recomputes exactly them, with a warning,
  and equals the uninterrupted run."""
  out = _copy(full_run, tmp_path / "corrupt")
  trunc = out / "chunks" / "qp" / "chunk_00001.npz"
  trunc.write_bytes(trunc.read_bytes()[:100])
  _edit_json(out / "manifest.json", lambda d: d["chunks"].pop("qp/chunk_00000.npz"))
  untouched = {p: os.path.getmtime(p) for p in (out / "chunks" / "inverse_jacobian").glob("*.npz")}
  capsys.readouterr()
  assert sweep.main(["--report-only", "--out", str(out)]) == 0
  err = capsys.readouterr().err
  assert "chunk qp/chunk_00001.npz: checksum mismatch (truncated or corrupt: 100 bytes" in err
  assert "chunk qp/chunk_00000.npz: not in the manifest" in err and "left out of the report" in err
  summary = json.loads((out / "summary.json").read_text())
  assert "qp" not in summary and summary["inverse_jacobian"]["episodes"] == N_EP
  assert "Incomplete: some controllers have fewer than 6 episodes (none: qp)" in (out / "report.md").read_text()

  assert sweep.main(_args(out, cache)) == 0
  err = capsys.readouterr().err
  assert "chunk qp/chunk_00001.npz: checksum mismatch" in err and "chunk qp/chunk_00000.npz: not in the manifest" in err
  assert err.count("recomputing it") == 2, err
  assert {p: os.path.getmtime(p) for p in untouched} == untouched
  for c in CTRLS.split(","):
    a, b = _merged(full_run, c), _merged(out, c)
    for k in a:
      np.testing.assert_array_equal(a[k], b[k], err_msg=f"{c}: {k}")
  man = json.loads((out / "manifest.json").read_text())
  assert len(man["chunks"]) == 4
  for name, e in man["chunks"].items():
    assert sweep.check_chunk(str(out), name, man, e["source_sha256"]) is None
  assert json.loads((out / "summary.json").read_text())["qp"]["episodes"] == N_EP


def test_check_chunk_reasons(full_run, tmp_path):
  out = _copy(full_run / "chunks", tmp_path / "chunks").parent
  man = json.loads((full_run / "manifest.json").read_text())
  name = "qp/chunk_00000.npz"
  src = man["chunks"][name]["source_sha256"]
  assert sweep.check_chunk(str(out), name, man, src) is None
  assert sweep.check_chunk(str(out), name, man, "0" * 64).startswith("made by other code")
  assert sweep.check_chunk(str(out), "qp/chunk_00009.npz", man) == "missing"
  assert sweep.check_chunk(str(out), name, None) is None  # no manifest: readable is enough
  p = out / "chunks" / name
  p.write_bytes(p.read_bytes()[:100])
  assert sweep.check_chunk(str(out), name, None).startswith("unreadable (BadZipFile")
  assert sweep.check_chunk(str(out), name, man).startswith("checksum mismatch")
  data = bytearray((full_run / "chunks" / name).read_bytes())
  data[-30] ^= 1  # same size, one bit flipped
  p.write_bytes(bytes(data))
  assert sweep.check_chunk(str(out), name, man).startswith("checksum mismatch")


def test_manifest_matches_chunk_files(full_run):
  man = json.loads((full_run / "manifest.json").read_text())
  files = sorted(str(p.relative_to(full_run / "chunks")) for p in (full_run / "chunks").rglob("*.npz"))
  assert sorted(man["chunks"]) == files
  stamp = json.loads((full_run / "config.json").read_text())
  for name, e in man["chunks"].items():
    data = (full_run / "chunks" / name).read_bytes()
    assert e["sha256"] == hashlib.sha256(data).hexdigest() and e["bytes"] == len(data)
    assert e["source_sha256"] == stamp["code"]["source_sha256"]


# ------------------------------------------------------------------------------------------- docs

def test_every_figure_has_provenance():
  """docs/figures.md names the command and the commit of every figure in docs/figures/."""
  text = open(os.path.join(ROOT, "docs", "figures.md")).read()
  rows = {line.split("|")[1].strip().strip("`"): line for line in text.splitlines() if line.startswith("| `")}
  figs = sorted(f for f in os.listdir(os.path.join(ROOT, "docs", "figures")) if f.endswith(".png"))
  missing = [f for f in figs if f not in rows]
  assert not missing, f"docs/figures.md lacks {missing}"
  for f in figs:
    cols = [c.strip() for c in rows[f].split("|")[1:-1]]
    assert "python -m experiments." in cols[1], f
    assert re.fullmatch(r"`?[0-9a-f]{7,40}`?", cols[2]), (f, cols[2])


def test_clearance_columns_only_with_obstacles():
  """--obstacles: `Metrics.clearance` becomes the summary's penetration counts; without it (+inf) no column."""
  N, n, k = 4, 7, 4
  data = {"index": np.arange(N), "m_success": np.array([1, 0, 1, 1], bool), "m_converged": np.array([1, 0, 1, 1], bool)}
  for name in ("conv_step", "conv_time", "final_err", "mean_sq_err", "crossing_sum", "out_of_image", "nonfinite",
               "fallbacks"):
    data[f"m_{name}"] = np.zeros(N)
  for name in ("limit_hits", "worst_crossing", "vel_violation", "acc_violation", "track_error", "saturation"):
    data[f"m_{name}"] = np.zeros((N, n))
  for name in ("line_dev_max", "line_dev_mean"):
    data[f"m_{name}"] = np.zeros((N, k))
  data["m_clearance"] = np.array([0.1, -0.004, 0.2, 0.05])
  s = sweep.summarize(sweep.episode_table(data))
  assert s["penetrating_episodes"] == 1 and s["deepest_penetration_m"] == 0.004
  assert s["median_clearance_m"] == pytest.approx(0.075)
  data["m_clearance"] = np.full(N, np.inf)
  assert "penetrating_episodes" not in sweep.summarize(sweep.episode_table(data))
