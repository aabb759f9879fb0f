"""Rendered-image visual servoing: the eye camera's image -> OpenCV marker detection -> the controller.

The analytic loop of `envs.runner` projects the cube corners with `qpjax.servo`; this module closes the loop
through pixels instead, for a single episode on the host:

1. `make_render_model(scene)` builds a MuJoCo model for rendering: the robot's MJCF
   (`envs.catalog.robot_mjspec`: `envs/assets/pa10.xml` or `envs.arms.arm_spec`) plus the cube (a box geom),
   one small coloured sphere marker centred on each tracked corner (emissive, so their colour does not
   depend on lighting), a floor if the robot MJCF has none, a light; the eye camera's fovy is set to
   2 atan(height / (2 f)) so that the rendered pinhole is the scene's (f, principal point at the image centre).
2. `EyeCamera.render(q)` renders the eye camera with `mujoco.Renderer` at the scene's image size times
   `scale` (e.g. 0.5 -> 320 x 240 for the 640 x 480 scene).
3. `detect_markers(img, colors)` thresholds each marker colour (cv2.inRange), takes the centroid of the
   largest blob (cv2.connectedComponentsWithStats) and returns pixel coordinates from the principal point in
   the scene's pixel units, pixel centres at (col + 0.5, row + 0.5); a missing marker is reported.
4. `run_rendered_episode(...)` feeds the detected features s to `envs.ibvs.task` (the Jacobian and the
   depths still come from the model: true depth, SPEC section 5) and the controller, and steps a
   `envs.plants.Plant`; one jitted function per step, the rendering and detection on the host.

Headless OpenGL: `MUJOCO_GL` is set to "egl" at import (if unset) before MuJoCo is imported here. If MuJoCo
was imported earlier with no usable backend (glfw without a display), `ensure_gl()` switches MuJoCo's
renderer to EGL, or OSMesa if EGL fails.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import functools  # noqa: E402
from typing import Callable, NamedTuple  # noqa: E402

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from envs import catalog, ibvs, runner  # noqa: E402
from envs.plants import Plant, PlantParams, kinematic_plant  # noqa: E402
from qpjax.errors import QpjaxError  # noqa: E402
from qpjax.limits import JointLimits  # noqa: E402

# Marker colours (RGB 0..1), one per tracked point: red, green, blue, magenta, ...
MARKER_COLORS = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 1.0), (0.0, 1.0, 1.0),
                 (1.0, 1.0, 0.0))
CUBE_RGBA = (0.55, 0.42, 0.25, 1.0)
FLOOR_RGBA = (0.35, 0.35, 0.38, 1.0)

_GL_OK: str | None = None


def _try_backend(name: str) -> bool:
  from mujoco.rendering.classic import gl_context
  try:
    if name == "egl":
      from mujoco.egl import GLContext
    elif name == "osmesa":
      from mujoco.osmesa import GLContext
    else:
      return False
    ctx = GLContext(8, 8)
    ctx.make_current()
    ctx.free()
  except Exception:  # noqa: BLE001 - any failure means "not this backend"
    return False
  gl_context.GLContext = GLContext
  return True


def ensure_gl() -> str:
  """Make `mujoco.Renderer` usable headless; returns the backend used ("egl" or "osmesa").

  Uses $MUJOCO_GL if it is egl or osmesa and works, else tries EGL then OSMesa and installs the first that
  creates a context as the class `mujoco.Renderer` instantiates.

  Raises:
    QpjaxError: no headless backend works.
  """
  global _GL_OK
  if _GL_OK is not None:
    return _GL_OK
  want = os.environ.get("MUJOCO_GL", "").lower()
  order = [want] if want in ("egl", "osmesa") else []
  order += [b for b in ("egl", "osmesa") if b not in order]
  for b in order:
    if _try_backend(b):
      _GL_OK = b
      return b
  raise QpjaxError("no headless OpenGL backend: neither EGL nor OSMesa could create a context")


def robot_spec(name: str) -> mujoco.MjSpec:
  """The editable MJCF spec of a catalog robot ("pa10", "panda", "ur5", "kinova"; `envs.catalog.robot_mjspec`)."""
  return catalog.robot_mjspec(name)


class RenderModel(NamedTuple):
  """A model for rendering a scene: mj_model (same qpos layout as the robot), camera id, marker colours (k, 3)."""

  mj_model: mujoco.MjModel
  camera: int
  colors: np.ndarray


def make_render_model(scene: ibvs.IbvsScene, *, marker_radius: float = 0.004, colors=None) -> RenderModel:
  """Robot + cube + coloured corner markers (+ floor, light) for rendering the eye camera (host side).

  Args:
    scene: the IBVS scene (its robot, cube, tracked corners, f and image size).
    marker_radius: sphere marker radius [m].
    colors: (k, 3) marker RGB in 0..1 (default `MARKER_COLORS`).

  Raises:
    QpjaxError: more tracked points than colours; robot without an eye camera.
  """
  k = scene.corners.shape[0]
  colors = np.asarray(MARKER_COLORS[:k] if colors is None else colors, float)
  if colors.shape != (k, 3):
    raise QpjaxError(f"make_render_model: need ({k}, 3) marker colours, got {colors.shape}")
  spec = robot_spec(scene.robot.name)
  spec.visual.global_.offwidth = max(int(spec.visual.global_.offwidth), 2 * scene.width)
  spec.visual.global_.offheight = max(int(spec.visual.global_.offheight), 2 * scene.height)
  wb = spec.worldbody
  if not any(g.type == mujoco.mjtGeom.mjGEOM_PLANE for g in spec.geoms):
    floor = wb.add_geom()
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [3.0, 3.0, 0.01]
    floor.rgba = list(FLOOR_RGBA)
  cube = wb.add_geom()
  cube.name = "cube"
  cube.type = mujoco.mjtGeom.mjGEOM_BOX
  cube.size = [0.5 * float(scene.cube_size)] * 3
  cube.pos = np.asarray(scene.cube_center, float).tolist()
  cube.rgba = list(CUBE_RGBA)
  for i, (p, c) in enumerate(zip(np.asarray(scene.corners), colors)):
    mat = spec.add_material()
    mat.name = f"marker{i}"
    mat.rgba = [*c, 1.0]
    mat.emission = 1.0
    mat.specular = 0.0
    mat.shininess = 0.0
    g = wb.add_geom()
    g.name = f"marker{i}"
    g.type = mujoco.mjtGeom.mjGEOM_SPHERE
    g.size = [marker_radius, 0, 0]
    g.pos = p.tolist()
    g.material = f"marker{i}"
    g.rgba = [*c, 1.0]
  for g in (cube,):
    g.contype = 0
    g.conaffinity = 0
  light = wb.add_light()
  light.pos = [0.5, -0.5, 3.0]
  light.dir = [-0.15, 0.15, -1.0]
  light.castshadow = False
  light.diffuse = [0.4, 0.4, 0.4]
  m = spec.compile()
  cam = scene.robot.camera
  if cam < 0:
    raise QpjaxError(f"robot {scene.robot.name!r} has no eye camera")
  m.cam_fovy[cam] = np.degrees(2.0 * np.arctan(0.5 * scene.height / float(scene.f)))
  m.geom_contype[:] = 0
  m.geom_conaffinity[:] = 0
  return RenderModel(mj_model=m, camera=int(cam), colors=colors)


class Detection(NamedTuple):
  """Detected markers: s (2k,) [px from the principal point, scene pixel units], found (k,) bool, area (k,) [px]."""

  s: np.ndarray
  found: np.ndarray
  area: np.ndarray


def detect_markers(img: np.ndarray, colors, *, scale: float = 1.0, hi: int = 150, lo: int = 100,
                   min_area: int = 2) -> Detection:
  """Find each coloured marker in an RGB image by colour threshold + blob centroid (OpenCV).

  A pixel belongs to marker colour c (RGB in {0, 1}) when every channel with c = 1 is >= `hi` and every
  channel with c = 0 is <= `lo` (the markers are emissive, so anti-aliased edges fall half-way); the
  largest 8-connected blob's centroid (col, row) gives u = (col + 0.5 - W/2) / scale,
  v = (row + 0.5 - H/2) / scale.

  Args:
    img: (H, W, 3) uint8 RGB image.
    colors: (k, 3) marker colours in 0..1 (each channel 0 or 1).
    scale: rendered pixels per scene pixel.
    hi, lo: channel thresholds; min_area: smallest blob [px].

  Returns:
    `Detection`; undetected markers have found = False and s = nan.
  """
  H, W = img.shape[:2]
  colors = np.asarray(colors, float)
  k = colors.shape[0]
  s = np.full((k, 2), np.nan)
  found = np.zeros(k, bool)
  area = np.zeros(k)
  for i, c in enumerate(colors):
    on = c > 0.5
    lower = np.where(on, hi, 0).astype(np.uint8)
    upper = np.where(on, 255, lo).astype(np.uint8)
    mask = cv2.inRange(img, lower, upper)
    n, _, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
      continue
    j = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[j, cv2.CC_STAT_AREA] < min_area:
      continue
    cx, cy = cents[j]
    s[i] = [(cx + 0.5 - 0.5 * W) / scale, (cy + 0.5 - 0.5 * H) / scale]
    found[i] = True
    area[i] = stats[j, cv2.CC_STAT_AREA]
  return Detection(s=s.reshape(-1), found=found, area=area)


class EyeCamera:
  """Renders the scene from the robot's eye camera and detects the markers.

  Args:
    scene: the IBVS scene.
    scale: rendered image size / scene image size (0.5 -> 320 x 240 for a 640 x 480 scene).
    marker_radius: marker sphere radius [m].
  """

  def __init__(self, scene: ibvs.IbvsScene, *, scale: float = 1.0, marker_radius: float = 0.004):
    ensure_gl()
    self.scene = scene
    self.scale = float(scale)
    self.width = int(round(scene.width * scale))
    self.height = int(round(scene.height * scale))
    if abs(self.width / scene.width - self.height / scene.height) > 1e-9:
      raise QpjaxError(f"scale {scale} gives a non-integer image size for {scene.width} x {scene.height}")
    self.rm = make_render_model(scene, marker_radius=marker_radius)
    self.model = self.rm.mj_model
    self.data = mujoco.MjData(self.model)
    self.renderer = mujoco.Renderer(self.model, self.height, self.width)

  def render(self, q) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of the eye camera at joint positions q."""
    self.data.qpos[:] = np.asarray(q, float)
    mujoco.mj_kinematics(self.model, self.data)
    mujoco.mj_camlight(self.model, self.data)
    self.renderer.update_scene(self.data, camera=self.rm.camera)
    return self.renderer.render()

  def detect(self, img: np.ndarray) -> Detection:
    """`detect_markers` with this camera's colours and scale."""
    return detect_markers(img, self.rm.colors, scale=self.scale)

  def features(self, q) -> tuple[Detection, np.ndarray]:
    """Render at q and detect: (Detection, image)."""
    img = self.render(q)
    return self.detect(img), img

  def close(self) -> None:
    self.renderer.close()


def draw_overlay(img: np.ndarray, s_det, s_star, *, scale: float = 1.0, found=None, text: str = "",
                 colors=None) -> np.ndarray:
  """Copy of an RGB image with detected features (crosses) and desired features (circles) drawn on it.

  Args:
    img: (H, W, 3) uint8 RGB.
    s_det, s_star: (2k,) detected and desired features [scene px from the principal point].
    scale: rendered pixels per scene pixel.
    found: (k,) bool; undetected points are not drawn.
    text: a caption (top-left).
    colors: (k, 3) colours in 0..1 for the points (default `MARKER_COLORS`).
  """
  out = np.ascontiguousarray(img.copy())
  H, W = out.shape[:2]
  sd, ss = np.asarray(s_det, float).reshape(-1, 2), np.asarray(s_star, float).reshape(-1, 2)
  k = sd.shape[0]
  colors = np.asarray(MARKER_COLORS[:k] if colors is None else colors, float)
  found = np.ones(k, bool) if found is None else np.asarray(found, bool)
  r = max(3, int(round(8 * scale)))

  def pix(p):
    return int(round(p[0] * scale + 0.5 * W - 0.5)), int(round(p[1] * scale + 0.5 * H - 0.5))

  for i in range(k):
    col = tuple(int(255 * x) for x in colors[i])
    cv2.circle(out, pix(ss[i]), r, (255, 255, 0), 1, cv2.LINE_AA)
    cv2.circle(out, pix(ss[i]), 1, (255, 255, 0), -1)
    if found[i] and np.all(np.isfinite(sd[i])):
      cv2.drawMarker(out, pix(sd[i]), (255, 255, 255), cv2.MARKER_CROSS, 2 * r, 1, cv2.LINE_AA)
      cv2.line(out, pix(sd[i]), pix(ss[i]), col, 1, cv2.LINE_AA)
  if text:
    fs = 0.35 * W / 320.0
    cv2.putText(out, text, (4, int(round(12 * W / 320.0))), cv2.FONT_HERSHEY_SIMPLEX, fs, (255, 255, 255), 1,
                cv2.LINE_AA)
  return out


class RenderedEpisode(NamedTuple):
  """Traces of `run_rendered_episode` (T + 1 rows: steps 0..T; qd has T rows).

  q (T+1, n), qd (T, n) commands, s_det (T+1, m) detected features [px] (nan if missing),
  s_true (T+1, m) analytic features, found (T+1, k), err (T+1,) detected feature error [px] (max over points
  of the distance to s*), det_err (T+1,) max |s_det - s_true| [px], fallbacks (T,) bool.
  """

  q: np.ndarray
  qd: np.ndarray
  s_det: np.ndarray
  s_true: np.ndarray
  found: np.ndarray
  err: np.ndarray
  det_err: np.ndarray
  fallbacks: np.ndarray


@functools.partial(jax.jit, static_argnames=("controller", "plant"))
def _control_step(scene, controller, plant, limits, params, state, qd_cmd, s_meas, s_star, h, lam):
  """`envs.runner.control_step` on the detected features (true depths and focal length)."""
  obs = ibvs.observe(scene, state.q)
  r = runner.control_step(scene, controller, plant, limits, params, state, qd_cmd, obs, s_meas, s_star, h, lam)
  return r.state, r.qd, jnp.asarray(r.info.fallback)


_observe = jax.jit(ibvs.observe)


def run_rendered_episode(scene: ibvs.IbvsScene, controller: Callable, q0, s_star, *, T: int = 100,
                         h: float = 0.02, lam: float | None = None, plant: Plant | None = None,
                         limits: JointLimits | None = None, true_limits: JointLimits | None = None,
                         payload: float = 0.0, camera: EyeCamera | None = None, scale: float = 0.5,
                         on_frame: Callable | None = None) -> RenderedEpisode:
  """One IBVS episode closed through rendered images (host loop; see the module docstring).

  Args:
    scene: the IBVS scene.
    controller: `qd, info = controller(limits, q, qd_prev, A, b, h, J=J)` (hashable: a function or a
      `functools.partial`).
    q0: (n,) start configuration; s_star: (m,) desired features [px].
    T: control steps; h: period [s]; lam: IBVS gain (default scene.lam).
    plant: a `Plant` (default kinematic, ramp); limits / true_limits: controller / plant limits (default the
      robot's); payload [kg] (dynamic plant).
    camera: an `EyeCamera` to reuse (else one is made with `scale`).
    on_frame: optional callback `on_frame(t, img, detection, s_star)` per rendered frame (t = 0..T).

  Returns:
    `RenderedEpisode`. A marker that is not detected keeps its last detected value (the first frame must
    detect all markers).

  Raises:
    QpjaxError: markers not all visible in the first frame; bad q0 / s_star (as `envs.ibvs.validate`).
  """
  robot = scene.robot
  ibvs.validate(scene, q0, h=h, name="q0")
  s_star = np.asarray(s_star, float)
  if s_star.shape != (scene.m,):
    raise QpjaxError(f"s_star must have shape ({scene.m},), got {s_star.shape}")
  plant = kinematic_plant("ramp") if plant is None else plant
  limits = robot.limits if limits is None else limits
  true_limits = robot.limits if true_limits is None else true_limits
  own = camera is None
  cam = EyeCamera(scene, scale=scale) if own else camera
  params = PlantParams(limits=true_limits, payload=jnp.asarray(float(payload)))
  lam = float(scene.lam if lam is None else lam)
  # committed like the outputs of the jitted step, so that step 1 does not compile a second executable
  dev = jax.devices()[0]
  state = jax.device_put(plant.init(jnp.asarray(q0, float), params), dev)
  qd_cmd = jax.device_put(jnp.zeros(robot.n), dev)
  k = scene.corners.shape[0]
  qs, qds, sdet, strue, founds, fbs = [], [], [], [], [], []
  s_last = None
  try:
    for t in range(T + 1):
      q = np.asarray(state.q)
      det, img = cam.features(q)
      if s_last is None and not np.all(det.found):
        raise QpjaxError(f"markers not visible in the first frame (found = {det.found.tolist()})")
      s_meas = det.s.copy()
      if s_last is not None:
        miss = np.repeat(~det.found, 2)
        s_meas[miss] = s_last[miss]
      s_last = s_meas
      if on_frame is not None:
        on_frame(t, img, det, s_star)
      qs.append(q)
      sdet.append(det.s)
      founds.append(det.found)
      strue.append(np.asarray(_observe(scene, jnp.asarray(q)).s))
      if t == T:
        break
      state, qd_cmd, fb = _control_step(scene, controller, plant, limits, params, state, qd_cmd,
                                        jnp.asarray(s_meas), jnp.asarray(s_star), jnp.asarray(h),
                                        jnp.asarray(lam))
      qds.append(np.asarray(qd_cmd))
      fbs.append(bool(fb))
  finally:
    if own:
      cam.close()
  sdet, strue = np.array(sdet), np.array(strue)
  err = np.max(np.linalg.norm((sdet - s_star).reshape(-1, k, 2), axis=-1), axis=-1)
  det_err = np.max(np.linalg.norm((sdet - strue).reshape(-1, k, 2), axis=-1), axis=-1)
  return RenderedEpisode(q=np.array(qs), qd=np.array(qds).reshape(T, robot.n), s_det=sdet, s_true=strue,
                         found=np.array(founds), err=err, det_err=det_err, fallbacks=np.array(fbs, bool))
