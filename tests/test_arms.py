"""envs.arms: Panda, UR5 and Kinova Jaco2 from example-robot-data URDFs.

Loading, limits, FK/Jacobian/camera against MuJoCo C, and the IBVS cube scene with the QP controller on
the Panda and the UR5 (each compiles its own runner: ~1 min each on a loaded 2-core machine).
"""

import numpy as np
import jax
import jax.numpy as jnp
import mujoco
import pytest

from envs import arms, catalog, ibvs, plants, robots, runner
import qpjax
from qpjax import QpjaxError

NAMES = ("panda", "ur5", "kinova")
N_DOF = dict(panda=7, ur5=6, kinova=6)


@pytest.fixture(scope="module", params=NAMES)
def robot(request):
  return catalog.load_robot(request.param)


def test_load_and_limits(robot):
  m = robot.mj_model
  assert robot.n == N_DOF[robot.name] == m.nu
  assert np.all(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
  assert not np.any(m.jnt_limited)  # unlimited in the simulator
  assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
  assert m.nmesh == 0  # meshes stripped
  lim = robot.limits
  assert np.all(lim.q_min < lim.q_max) and np.all(np.isfinite(lim.q_min))
  assert np.all(lim.v_max > 0) and np.all(lim.a_max > 0) and np.all(lim.a_min < 0)
  assert np.all(np.isfinite(robot.torque_limits))
  home = catalog.home_q(robot)
  assert np.all((home > lim.q_min) & (home < lim.q_max))
  if robot.name == "panda":  # URDF values
    np.testing.assert_allclose(lim.q_min[3], -3.0718)
    np.testing.assert_allclose(lim.v_max, [2.175] * 4 + [2.61] * 3)
  if robot.name == "ur5":
    np.testing.assert_allclose(lim.v_max, [3.15] * 3 + [3.2] * 3)


def test_fk_matches_mujoco_c(robot):
  m = robot.mj_model
  d = mujoco.MjData(m)
  rng = np.random.default_rng(0)
  lim = robot.limits
  qs = [catalog.home_q(robot)] + [rng.uniform(np.maximum(lim.q_min, -3), np.minimum(lim.q_max, 3))
                               for _ in range(3)]
  ks = jax.jit(jax.vmap(robots.kinematics, in_axes=(None, 0)))(robot, jnp.asarray(np.array(qs)))
  for i, q in enumerate(qs):
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(ks.pos[i], d.site_xpos[robot.flange_site], atol=1e-9)
    np.testing.assert_allclose(ks.rot[i], d.site_xmat[robot.flange_site].reshape(3, 3), atol=1e-9)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, robot.flange_site)
    np.testing.assert_allclose(ks.jac[i], np.vstack([jp, jr]), atol=1e-9)
    np.testing.assert_allclose(ks.cam_pos[i], d.cam_xpos[robot.camera], atol=1e-9)
    cv = d.cam_xmat[robot.camera].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(ks.cam_rot[i], cv, atol=1e-9)
    # camera 4 cm beyond the flange on the tool axis, looking along it
    np.testing.assert_allclose(ks.cam_pos[i], ks.pos[i] + arms.CAMERA_OFFSET * ks.rot[i][:, 2], atol=1e-9)
    np.testing.assert_allclose(ks.cam_rot[i][:, 2], ks.rot[i][:, 2], atol=1e-9)


def test_home_camera_sees_cube(robot):
  scene = catalog.make_scene(robot)
  obs = ibvs.observe(scene, jnp.asarray(catalog.home_q(robot)))
  uv = np.asarray(obs.s).reshape(-1, 2)
  assert np.all(np.asarray(obs.Z) > 0.2)
  assert np.all(np.abs(uv) < 150)  # near the image centre
  np.testing.assert_allclose(uv.mean(0), 0.0, atol=0.01)  # top-face centre on the optical axis


def test_unknown_and_bad():
  with pytest.raises(QpjaxError, match="unknown arm"):
    arms.arm_spec("nope")
  with pytest.raises(QpjaxError, match="unknown robot"):
    catalog.load_robot("nope")
  r = catalog.load_robot("ur5")
  with pytest.raises(QpjaxError, match="look down"):
    ibvs.cube_under_camera(r, np.zeros(6))  # upright-ish UR5: camera looks sideways


def test_dynamic_plant_servo_tracks():
  """The velocity servos track a constant command in the dynamic plant (MuJoCo C, 0.2 s)."""
  for name in NAMES:
    spec, _ = arms.arm_spec(name)
    m = spec.compile()
    d = mujoco.MjData(m)
    d.qpos[:] = arms.ARM_HOME[name]
    d.ctrl[:] = 0.5 * np.where(np.arange(m.nu) % 2, 1.0, -1.0)
    for _ in range(100):
      mujoco.mj_step(m, d)
    np.testing.assert_allclose(d.qvel, d.ctrl, atol=0.05)


@pytest.mark.parametrize("name", ("panda", "ur5"))
def test_ibvs_qp_reduces_error(name):
  robot = catalog.load_robot(name)
  scene = catalog.make_scene(robot)
  home = catalog.home_q(robot)
  rng = np.random.default_rng(1)
  target = home + rng.uniform(-0.08, 0.08, robot.n)
  ep = runner.make_episode(scene, home, q_target=target, h=0.02, lam=5.0)
  fn = runner.make_runner(scene, qpjax.qp_control, T=30, stride=10, batched=False,
                          plant=plants.kinematic_plant("ramp"))
  m, tr = fn(ep)
  err = np.asarray(tr.err)
  assert err[0] > 20.0
  assert np.all(np.diff(err) < 0)
  assert float(m.final_err) < 0.2 * err[0]
  assert int(m.fallbacks) == 0 and int(m.nonfinite) == 0 and int(m.out_of_image) == 0
  assert np.all(np.asarray(m.limit_hits) == 0)
