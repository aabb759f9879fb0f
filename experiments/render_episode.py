"""One IBVS episode closed through rendered images, written as a video (envs.render).

    python -m experiments.render_episode                     # PA10, 100 steps, 320 x 240
    python -m experiments.render_episode --robot panda --steps 200 --scale 1 \
        --out results/render/panda.mp4
    python -m experiments.render_episode --paper 8.3 --controller qp --view both --every 4 \
        --out results/render/singularity_qp.mp4     # the paper's 8.3 episode (SPEC 8.3)

Each frame is the eye camera's image (mujoco.Renderer, headless EGL/OSMesa); the coloured corner markers are
detected with OpenCV and the detected features, not the analytic ones, drive the controller. The video shows
the detected features (white crosses), the desired ones (yellow circles) and the error. Outputs: the video
(mp4 via cv2.VideoWriter; a .gif path writes a GIF with Pillow), and next to it <stem>.json (per-step
feature error, detection error against the analytic projection, commands) and <stem>_first.png,
<stem>_last.png.

`--paper 8.3` runs the paper's singularity experiment instead (experiments/paper_scenes.py: HOME_Q looking down
at the cube, the two corners' image positions swapped, h = 0.01 s, lam = 1, 800 steps, the PA10's real limits in
the kinematic plant); `--view both` puts an external view of the robot (the filmstrip camera) beside the eye
camera's image. The module also draws the robot-motion filmstrips of `experiments.paper` (`filmstrip`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

import qpjax  # noqa: E402
from experiments import _cli  # noqa: E402
from qpjax.errors import QpjaxError  # noqa: E402


# ----------------------------------------------------------------------------------------------- filmstrips
# Robot-motion pictures (the paper's Figs 10, 11 and 14): a fixed external camera, a handful of configurations.

CAR_RGBA = (0.85, 0.15, 0.1, 1.0)
PATH_RGBA = (1.0, 0.85, 0.2, 1.0)


def world_model(robot, *, cube_center=None, car_circle=None, width=640, height=480):
  """A MuJoCo model for external views: the robot's MJCF, a floor and a light, plus the IBVS cube with its two
  tracked corners (`cube_center`, via `envs.render.make_render_model`) or the RoboCatcher car (a box geom named
  "car" on a mocap body, moved per frame) and its circle drawn as small floor dots (`car_circle` = (centre,
  radius)). Returns (mj_model, eye camera id or -1, the car's mocap index or -1)."""
  import mujoco
  from envs import ibvs, render
  render.ensure_gl()
  if cube_center is not None:
    rm = render.make_render_model(ibvs.make_ibvs_scene(robot, cube_center=cube_center))
    m = rm.mj_model
    m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), width)
    m.vis.global_.offheight = max(int(m.vis.global_.offheight), height)
    return m, rm.camera, -1
  spec = render.robot_spec(robot.name)
  spec.visual.global_.offwidth = max(int(spec.visual.global_.offwidth), width)
  spec.visual.global_.offheight = max(int(spec.visual.global_.offheight), height)
  wb = spec.worldbody
  body = wb.add_body()
  body.name = "car"
  body.mocap = True
  car = body.add_geom()
  car.name = "car"
  car.type = mujoco.mjtGeom.mjGEOM_BOX
  car.size = [0.06, 0.04, 0.025]
  car.rgba = list(CAR_RGBA)
  if car_circle is not None:
    c, r = np.asarray(car_circle[0], float), float(car_circle[1])
    for a in np.linspace(0, 2 * np.pi, 72, endpoint=False):
      g = wb.add_geom()
      g.type = mujoco.mjtGeom.mjGEOM_SPHERE
      g.size = [0.008, 0, 0]
      g.pos = [c[0] + r * np.cos(a), c[1] + r * np.sin(a), 0.004]
      g.rgba = list(PATH_RGBA)
  m = spec.compile()
  m.geom_contype[:] = 0
  m.geom_conaffinity[:] = 0
  return m, robot.camera, int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "car")])


def render_views(model, qs, *, view: dict, cars=None, car_geom=-1, eye_camera=-1, width=640, height=480,
                 eye_size=(320, 240)):
  """Images of the robot at each configuration in `qs` from the free camera `view` (lookat, distance, azimuth,
  elevation), and from its eye camera when `eye_camera` >= 0 (smaller, `eye_size`). Returns (external, eye)."""
  import mujoco
  data = mujoco.MjData(model)
  r_ext = mujoco.Renderer(model, height, width)
  r_eye = mujoco.Renderer(model, eye_size[1], eye_size[0]) if eye_camera >= 0 else None
  cam = mujoco.MjvCamera()
  cam.type = mujoco.mjtCamera.mjCAMERA_FREE
  cam.lookat[:] = view["lookat"]
  cam.distance, cam.azimuth, cam.elevation = view["distance"], view["azimuth"], view["elevation"]
  ext, eye = [], []
  try:
    for i, q in enumerate(qs):
      data.qpos[:] = np.asarray(q, float)
      if cars is not None and car_geom >= 0:
        data.mocap_pos[car_geom] = np.asarray(cars[i], float) + np.array([0.0, 0.0, 0.025])
      mujoco.mj_kinematics(model, data)
      mujoco.mj_camlight(model, data)
      r_ext.update_scene(data, camera=cam)
      ext.append(r_ext.render().copy())
      if r_eye is not None:
        r_eye.update_scene(data, camera=eye_camera)
        eye.append(r_eye.render().copy())
  finally:
    r_ext.close()
    if r_eye is not None:
      r_eye.close()
  return ext, eye


def filmstrip(robot, qs, path: str, *, labels=None, cube_center=None, cars=None, car_circle=None, title="",
              view=None, dpi: int = 150, eye: bool | None = None) -> str:
  """Render a filmstrip of the robot at the configurations `qs` and save it as a PNG (`dpi`).

  IBVS (`cube_center` given): the external view above, the eye camera's image below (the cube's two tracked
  corners red and green). RoboCatcher (`cars`: the car position per frame, `car_circle`: its path): the external
  view with the car."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  view = view or dict(lookat=(0.4, 0.0, 0.4), distance=2.2, azimuth=90.0, elevation=-15.0)
  model, eye_cam, car_geom = world_model(robot, cube_center=cube_center, car_circle=car_circle)
  eye = (cube_center is not None) if eye is None else eye
  ext, eyes = render_views(model, qs, view=view, cars=cars, car_geom=car_geom, eye_camera=eye_cam if eye else -1)
  rows = 2 if eyes else 1
  k = len(qs)
  fig, axs = plt.subplots(rows, k, figsize=(1.9 * k, 1.55 * rows + 0.35), squeeze=False,
                          gridspec_kw=dict(height_ratios=[1.0] * rows))
  for i in range(k):
    axs[0, i].imshow(ext[i])
    if labels:
      axs[0, i].set_title(labels[i], fontsize=7)
    if eyes:
      axs[1, i].imshow(eyes[i])
  for a in axs.ravel():
    a.set_xticks([]); a.set_yticks([])
  if eyes:
    axs[0, 0].set_ylabel("robot", fontsize=7)
    axs[1, 0].set_ylabel("eye camera", fontsize=7)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout(pad=0.3)
  os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
  fig.savefig(path, dpi=dpi)
  plt.close(fig)
  return path


PROG = "python -m experiments.render_episode"
_S = _cli.setting


@dataclasses.dataclass(frozen=True)
class RenderEpisodeConfig:
  """The settings of a rendered episode (`python -m experiments.render_episode --help`)."""

  robot: str = _S("pa10", "pa10, panda, ur5 or kinova")
  controller: str = _S("qp", "a name in qpjax.CONTROLLERS", choices=tuple(qpjax.CONTROLLERS))
  steps: int = _S(100, "control steps T")
  h: float = _S(0.02, "control period [s]")
  lam: float = _S(3.0, "IBVS gain [1/s]")
  scale: float = _S(0.5, "rendered size / scene size (640 x 480): 0.5 -> 320 x 240 (default), 1 -> 640 x 480")
  plant: str = _S("kinematic", "plant", choices=("kinematic", "dynamic"))
  offset: float = _S(1.0, "size of the target move: start q0 = home + offset * (0.05, -0.035, 0.03, 0.06, -0.06, "
                    "0.05, 0.3)[:n], target: the home view")
  fps: float = _S(0.0, "video frame rate (default 1 / h: real time)")
  out: str = _S("results/render/episode.mp4", "video path (.mp4 or .gif)")
  paper: str | None = _S(None, "run a paper experiment's scene (8.3: singularity; sets q0, target, h, lam, steps "
                        "unless given, limits)", choices=("8.3",))
  view: str = _S("eye", "eye: the eye camera's image (default); both: an external view of the robot beside it",
                choices=("eye", "both"))
  every: int = _S(1, "write every k-th frame to the video")


CLI = _cli.Program(RenderEpisodeConfig, PROG, __doc__.split("\n\n")[0])


def build_parser():
  """The argparse parser generated from the settings dataclass (`_cli.Program`)."""
  return CLI.parser()


def parse_args(argv=None) -> _cli.Parsed:
  """The resolved settings (`Parsed.settings`) and where each came from.

  Raises:
    SystemExit(2): a malformed flag. QpjaxError: a bad --config file, --every < 1, --paper without the PA10.
  """
  r = CLI.parse(argv)
  if r.settings.every < 1:
    raise QpjaxError(f"{r.where('every')} must be >= 1, got {r.settings.every}")
  if r.settings.paper and r.settings.robot != "pa10":
    raise QpjaxError(f"{r.where('paper')} needs --robot pa10, got {r.settings.robot!r}")
  return r


def _write_gif(path, frames, fps):
  from PIL import Image
  ims = [Image.fromarray(f) for f in frames]
  ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0)


def _main(argv=None) -> int:
  parsed = parse_args(argv)
  args = parsed.settings
  import cv2
  import jax
  jax.config.update("jax_enable_x64", True)
  from tqdm import tqdm

  from envs import catalog, ibvs, plants, render

  robot = catalog.load_robot(args.robot)
  if args.paper == "8.3":
    from experiments import paper_scenes as S
    case = S.SINGULARITY
    scene = ibvs.make_ibvs_scene(robot, cube_center=case.cube_center)
    q0 = np.asarray(case.q0, float)
    s0 = np.asarray(ibvs.target_features(scene, q0))
    s_star = np.concatenate([s0[2:], s0[:2]])  # swap the two corners (a 180 deg rotation)
    args = dataclasses.replace(args, h=case.h, lam=case.lam, steps=args.steps if parsed.given("steps") else case.T)
  else:
    scene = catalog.make_scene(robot)
    home = catalog.home_q(robot)
    delta = np.array([0.05, -0.035, 0.03, 0.06, -0.06, 0.05, 0.3])[:robot.n] * args.offset
    q0 = home + delta
    s_star = np.asarray(ibvs.target_features(scene, home))  # servo back to the home view
  controller = qpjax.CONTROLLERS[args.controller]
  plant = plants.kinematic_plant("ramp") if args.plant == "kinematic" else plants.dynamic_plant(
      robot, n_substeps=plants.substeps_for(robot, args.h))
  cam = render.EyeCamera(scene, scale=args.scale)
  ext = None
  if args.view == "both":
    import mujoco
    from experiments import paper_scenes as S
    ext = mujoco.Renderer(cam.model, cam.height, cam.width)
    ext_cam = mujoco.MjvCamera()
    ext_cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    v = S.VIEW_83
    ext_cam.lookat[:] = v["lookat"]
    ext_cam.distance, ext_cam.azimuth, ext_cam.elevation = v["distance"], v["azimuth"], v["elevation"]
  frames = []
  bar = tqdm(total=args.steps + 1, desc=f"render {args.robot}", file=sys.stderr)

  def on_frame(t, img, det, s_star_):
    bar.update(1)
    if t % args.every and t != args.steps:
      return
    err = np.max(np.linalg.norm((det.s - s_star_).reshape(-1, 2), axis=-1))
    frame = render.draw_overlay(img, det.s, s_star_, scale=args.scale, found=det.found,
                                text=f"{args.robot} {args.controller}  t = {t * args.h:.2f} s  err = {err:.1f} px")
    if ext is not None:  # cam.data holds the configuration just rendered
      ext.update_scene(cam.data, camera=ext_cam)
      frame = np.concatenate([ext.render(), frame], axis=1)
    frames.append(frame)

  t0 = time.time()
  ep = render.run_rendered_episode(scene, controller, q0, s_star, T=args.steps, h=args.h, lam=args.lam,
                                   plant=plant, camera=cam, on_frame=on_frame)
  wall = time.time() - t0
  bar.close()
  cam.close()
  if ext is not None:
    ext.close()

  out = args.out
  os.makedirs(os.path.dirname(os.path.abspath(out)) or ".", exist_ok=True)
  fps = args.fps or 1.0 / (args.h * args.every)
  if out.lower().endswith(".gif"):
    _write_gif(out, frames, fps)
  else:
    H, W = frames[0].shape[:2]
    vw = cv2.VideoWriter(out, cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    if not vw.isOpened():
      raise QpjaxError(f"--out {out}: cv2.VideoWriter could not open it (try a .gif path)")
    for f in frames:
      vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()
  stem = os.path.splitext(out)[0]
  cv2.imwrite(stem + "_first.png", cv2.cvtColor(frames[0], cv2.COLOR_RGB2BGR))
  cv2.imwrite(stem + "_last.png", cv2.cvtColor(frames[-1], cv2.COLOR_RGB2BGR))
  summary = dict(robot=args.robot, paper=args.paper, view=args.view, every=args.every,
                 controller=args.controller, plant=args.plant, steps=args.steps, h=args.h,
                 lam=args.lam, scale=args.scale, image=[int(frames[0].shape[1]), int(frames[0].shape[0])],
                 q0=q0.tolist(), s_star=s_star.tolist(), wall_s=wall, frames=len(frames),
                 final_err_px=float(ep.err[-1]), initial_err_px=float(ep.err[0]),
                 max_detection_err_px=float(np.nanmax(ep.det_err)), missed_detections=int((~ep.found).sum()),
                 fallbacks=int(ep.fallbacks.sum()), err_px=ep.err.tolist(), det_err_px=ep.det_err.tolist(),
                 qd=ep.qd.tolist(), video=out)
  with open(stem + ".json", "w") as fh:
    json.dump(summary, fh, indent=1)
  print(f"{out}: {len(frames)} frames {frames[0].shape[1]}x{frames[0].shape[0]}, error {ep.err[0]:.1f} -> "
        f"{ep.err[-1]:.2f} px, max detection error {np.nanmax(ep.det_err):.2f} px, {wall:.1f} s")
  return 0


def main(argv=None) -> int:
  """The command line; bad input ends in one line `python -m experiments.render_episode: error: ...`, status 2."""
  return _cli.guarded(_main, PROG, argv)


if __name__ == "__main__":
  sys.exit(main())
