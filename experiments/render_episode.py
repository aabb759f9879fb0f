"""One IBVS episode closed through rendered images, written as a video (envs.render).

    python -m experiments.render_episode                     # PA10, 100 steps, 320 x 240
    python -m experiments.render_episode --robot panda --steps 200 --scale 1 \
        --out results/render/panda.mp4

Each frame is the eye camera's image (mujoco.Renderer, headless EGL/OSMesa); the coloured corner markers are
detected with OpenCV and the detected features, not the analytic ones, drive the controller. The video shows
the detected features (white crosses), the desired ones (yellow circles) and the error. Outputs: the video
(mp4 via cv2.VideoWriter; a .gif path writes a GIF with Pillow), and next to it <stem>.json (per-step
feature error, detection error against the analytic projection, commands) and <stem>_first.png,
<stem>_last.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m experiments.render_episode", description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--robot", default="pa10", help="pa10, panda, ur5 or kinova (default pa10)")
  p.add_argument("--controller", default="qp", help="a name in qpjax.CONTROLLERS (default qp)")
  p.add_argument("--steps", type=int, default=100, help="control steps T (default 100)")
  p.add_argument("--h", type=float, default=0.02, help="control period [s] (default 0.02)")
  p.add_argument("--lam", type=float, default=3.0, help="IBVS gain [1/s] (default 3)")
  p.add_argument("--scale", type=float, default=0.5,
                 help="rendered size / scene size (640 x 480): 0.5 -> 320 x 240 (default), 1 -> 640 x 480")
  p.add_argument("--plant", choices=("kinematic", "dynamic"), default="kinematic", help="plant (default kinematic)")
  p.add_argument("--offset", type=float, default=1.0,
                 help="size of the target move: start q0 = home + offset * (0.05, -0.035, 0.03, 0.06, -0.06, 0.05, 0.3)[:n], target: the home view")
  p.add_argument("--fps", type=float, default=0.0, help="video frame rate (default 1 / h: real time)")
  p.add_argument("--out", default="results/render/episode.mp4", help="video path (.mp4 or .gif)")
  return p.parse_args(argv)


def _write_gif(path, frames, fps):
  from PIL import Image
  ims = [Image.fromarray(f) for f in frames]
  ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0)


def main(argv=None) -> int:
  args = parse_args(argv)
  import cv2
  import jax
  jax.config.update("jax_enable_x64", True)
  from tqdm import tqdm

  import qpjax
  from envs import arms, ibvs, plants, render
  from envs.robots import load_robot

  robot = load_robot(args.robot)
  scene = ibvs.make_ibvs_scene(robot) if args.robot == "pa10" else arms.make_arm_scene(robot)
  home = arms.home_q(robot)
  delta = np.array([0.05, -0.035, 0.03, 0.06, -0.06, 0.05, 0.3])[:robot.n] * args.offset
  q0 = home + delta
  s_star = np.asarray(ibvs.target_features(scene, home))  # servo back to the home view
  if args.controller not in qpjax.CONTROLLERS:
    raise SystemExit(f"unknown controller {args.controller!r}; known: {sorted(qpjax.CONTROLLERS)}")
  controller = qpjax.CONTROLLERS[args.controller]
  plant = plants.kinematic_plant("ramp") if args.plant == "kinematic" else plants.dynamic_plant(
      robot, n_substeps=max(1, int(np.ceil(args.h / 0.002 - 1e-9))))
  cam = render.EyeCamera(scene, scale=args.scale)
  frames = []
  bar = tqdm(total=args.steps + 1, desc=f"render {args.robot}", file=sys.stderr)

  def on_frame(t, img, det, s_star_):
    err = np.max(np.linalg.norm((det.s - s_star_).reshape(-1, 2), axis=-1))
    frames.append(render.draw_overlay(img, det.s, s_star_, scale=args.scale, found=det.found,
                                      text=f"{args.robot} {args.controller}  t = {t * args.h:.2f} s  err = {err:.1f} px"))
    bar.update(1)

  t0 = time.time()
  ep = render.run_rendered_episode(scene, controller, q0, s_star, T=args.steps, h=args.h, lam=args.lam,
                                   plant=plant, camera=cam, on_frame=on_frame)
  wall = time.time() - t0
  bar.close()
  cam.close()

  out = args.out
  os.makedirs(os.path.dirname(os.path.abspath(out)) or ".", exist_ok=True)
  fps = args.fps or 1.0 / args.h
  if out.lower().endswith(".gif"):
    _write_gif(out, frames, fps)
  else:
    H, W = frames[0].shape[:2]
    vw = cv2.VideoWriter(out, cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    if not vw.isOpened():
      raise SystemExit(f"cv2.VideoWriter could not open {out!r} (try a .gif path)")
    for f in frames:
      vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()
  stem = os.path.splitext(out)[0]
  cv2.imwrite(stem + "_first.png", cv2.cvtColor(frames[0], cv2.COLOR_RGB2BGR))
  cv2.imwrite(stem + "_last.png", cv2.cvtColor(frames[-1], cv2.COLOR_RGB2BGR))
  summary = dict(robot=args.robot, controller=args.controller, plant=args.plant, steps=args.steps, h=args.h,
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


if __name__ == "__main__":
  sys.exit(main())
