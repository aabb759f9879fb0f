"""envs.sampling, envs.sharding and experiments.sweep (SPEC section 9).

One tiny sweep shape (6 episodes in chunks of 4, T = 8, two controllers) run three ways in-process:
uninterrupted, interrupted by --max-chunks and resumed; plus one subprocess on 4 forced host devices
(chunks of 3, padded to 4, sharded). A shared persistent compilation cache makes the reruns cheap.
"""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import ibvs, sampling
from experiments import sweep
from qpjax import QpjaxError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CTRLS = "qp,inverse_jacobian"
N_EP, STEPS = 6, 8


def _args(out, cache, chunk=4, *extra):
  return ["--episodes", str(N_EP), "--chunk", str(chunk), "--steps", str(STEPS), "--controllers", CTRLS,
          "--out", str(out), "--cache-dir", str(cache), "--compile-workers", "1", *extra]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
  d = tmp_path_factory.mktemp("xla_cache")
  try:  # the persistent cache is initialised once per process: point it here
    from jax._src import compilation_cache
    compilation_cache.reset_cache()
  except Exception:  # noqa: BLE001 -- private API; without it the reruns only compile again
    pass
  return d


@pytest.fixture(scope="module")
def full_run(tmp_path_factory, cache):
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


def test_settings_mismatch_refused(full_run, cache):
  with pytest.raises(QpjaxError, match="other settings"):
    sweep.main(_args(full_run, cache, 4, "--seed", "1"))


def test_sharded_4_devices_equals_1(full_run, cache, tmp_path):
  """Chunks of 3 on 4 forced host devices (padded to 4, sharded) give the same per-episode results."""
  out = tmp_path / "sharded"
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
  code = ("import sys, jax; from experiments import sweep; sweep.main(sys.argv[1:]); "
          "import json; assert json.load(open(sys.argv[sys.argv.index('--out') + 1] + '/timing.json'))"
          "['_devices']['count'] == 4")
  r = subprocess.run([sys.executable, "-c", code, *_args(out, cache, 3)], cwd=ROOT, env=env,
                     capture_output=True, text=True, timeout=900)
  assert r.returncode == 0, r.stderr[-3000:]
  assert len(os.listdir(out / "chunks" / "qp")) == 2
  for c in CTRLS.split(","):
    a, b = _merged(full_run, c), _merged(out, c)
    for k in a:
      if a[k].dtype.kind == "f":
        np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-9, err_msg=f"{c}: {k}")
      else:
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"{c}: {k}")


# ------------------------------------------------------------------------------------------- sampling

@pytest.fixture(scope="module")
def scene():
  return ibvs.make_ibvs_scene()


@pytest.fixture(scope="module")
def cfg():
  return sampling.make_config()


@pytest.fixture(scope="module")
def drawn(scene, cfg):
  f = sampling.make_sampler(scene, cfg)
  key = jax.random.PRNGKey(3)
  return f(key, jnp.arange(16)), f(key, jnp.arange(8, 24))


def test_sampling_deterministic_per_index(drawn):
  (ep, fac), (ep2, fac2) = drawn
  for a, b in zip(jax.tree_util.tree_leaves((ep, fac)), jax.tree_util.tree_leaves((ep2, fac2))):
    np.testing.assert_array_equal(np.asarray(a)[8:], np.asarray(b)[:8])
  assert not np.array_equal(np.asarray(ep.q0[0]), np.asarray(ep.q0[1]))


def test_sampling_feasible_and_in_range(scene, cfg, drawn):
  ep, fac = drawn[0]
  obs = jax.vmap(lambda q: ibvs.observe(scene, q))(ep.q0)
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
  assert a.episodes == 7 and a.steps == 9 and a.sampling == dict(noise_max=0.0, latency_prob=0.0)
  assert a.controllers == sweep.DEFAULTS["controllers"]
  with pytest.raises(SystemExit):
    sweep.parse_args(["--help"])


def test_sampling_blocking_limit(scene):
  """block_prob = 1: every episode has one of joints 1-4 limited (true = estimated) between q0 and the
  target, on the target side, at block_min..block_max of the way; every other limit is the data sheet's."""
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
  none = sampling.make_sampler(scene, sampling.make_config())(jax.random.PRNGKey(5), jnp.arange(4))[1]
  assert np.all(f(none.block) == -1)
  with pytest.raises(QpjaxError, match="block_prob"):
    sampling.make_config(block_prob=2.0)
  with pytest.raises(QpjaxError, match="block_min"):
    sampling.make_config(block_min=0.8, block_max=0.5)


def test_unknown_limits_model_refused(tmp_path):
  with pytest.raises(QpjaxError, match="limits model"):
    sweep.main(["--episodes", "2", "--controllers", "qp@bogus", "--out", str(tmp_path / "x"), "--cache-dir", ""])
