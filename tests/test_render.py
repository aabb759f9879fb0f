"""envs.render: eye-camera rendering (headless EGL / OSMesa), marker detection, the rendered-image loop."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import qpjax  # noqa: E402
from envs import catalog, ibvs, render  # noqa: E402


@pytest.fixture(scope="module")
def pa10_scene():
  return ibvs.make_ibvs_scene()


def _configs(robot, count=3, spread=0.08, seed=0):
  home = catalog.home_q(robot)
  rng = np.random.default_rng(seed)
  return [home] + [home + rng.uniform(-spread, spread, robot.n) for _ in range(count - 1)]


@pytest.mark.parametrize("scale", (1.0, 0.5))
def test_detection_matches_projection_pa10(pa10_scene, scale):
  cam = render.EyeCamera(pa10_scene, scale=scale)
  try:
    for q in _configs(pa10_scene.robot):
      det, img = cam.features(q)
      assert img.shape == (cam.height, cam.width, 3) and img.dtype == np.uint8
      s = np.asarray(ibvs.observe(pa10_scene, jnp.asarray(q)).s)
      assert np.all(det.found)
      np.testing.assert_allclose(det.s, s, atol=2.0)
  finally:
    cam.close()


def test_detection_matches_projection_panda():
  scene = catalog.make_scene("panda")
  cam = render.EyeCamera(scene, scale=0.5)
  try:
    for q in _configs(scene.robot, seed=1):
      det, _ = cam.features(q)
      s = np.asarray(ibvs.observe(scene, jnp.asarray(q)).s)
      assert np.all(det.found)
      np.testing.assert_allclose(det.s, s, atol=2.0)
  finally:
    cam.close()


def test_missing_marker_and_overlay(pa10_scene):
  cam = render.EyeCamera(pa10_scene, scale=0.5)
  try:
    q = np.array(ibvs.HOME_Q) + np.array([0.25, 0, 0, 0, 0, 0, 0])  # cube leaves the image
    det, img = cam.features(q)
    assert not np.all(det.found)
    assert np.all(np.isnan(det.s.reshape(-1, 2)[~det.found]))
    blank = render.detect_markers(np.zeros((60, 80, 3), np.uint8), render.MARKER_COLORS[:2])
    assert not np.any(blank.found)
    out = render.draw_overlay(img, det.s, np.zeros(4), scale=0.5, found=det.found, text="x")
    assert out.shape == img.shape and not np.shares_memory(out, img)
  finally:
    cam.close()


def test_rendered_loop_reduces_error(pa10_scene):
  home = np.array(ibvs.HOME_Q)
  s_star = np.asarray(ibvs.target_features(pa10_scene, home))
  q0 = home + np.array([0.03, -0.02, 0.02, 0.03, -0.03, 0.03, 0.15])
  ep = render.run_rendered_episode(pa10_scene, qpjax.qp_control, q0, s_star, T=12, h=0.02, lam=5.0, scale=0.5)
  assert ep.q.shape == (13, 7) and ep.qd.shape == (12, 7) and ep.err.shape == (13,)
  assert np.all(ep.found)
  assert np.all(ep.det_err < 2.0)
  assert ep.err[-1] < 0.5 * ep.err[0]
  assert not np.any(ep.fallbacks)
