"""experiments.paper: the outcomes of the paper's four experiments that this reproduction agrees with, asserted
on the full horizons (docs/paper_results.md), so that a regression fails.

One module-scoped run of every experiment lane (8.1 and 8.2 through both interfaces, the 8.2 gain sweep, 8.3 and
8.3 without plant v/a limits, 8.4 and its near-base variant) for the five controllers: one compiled program for
all of them (`experiments.paper.Program`: the controller is a traced switch index, the lanes a batch).
"""

import jax.numpy as jnp
import numpy as np
import pytest

import qpjax
from experiments import paper
from experiments import paper_scenes as S

BASELINES = ("inverse_jacobian", "wln", "gpm", "iterative_gpm")
AVOIDERS = ("qp", "wln", "gpm", "iterative_gpm")


@pytest.fixture(scope="module")
def run():
  res, traces, jobs, _ = paper.run_all()
  return res, traces, jobs


def C(res, key, name):
  return res[key]["controllers"][name]


def test_every_lane_and_controller(run):
  res, traces, jobs = run
  assert {j.key for j in jobs} <= set(res)
  for j in jobs:
    assert set(res[j.key]["controllers"]) == set(paper.CONTROLLER_NAMES)
    for n in paper.CONTROLLER_NAMES:
      assert np.all(np.isfinite(C(res, j.key, n)["max_norm_q"]))
      assert traces[j.key][n]["q"].shape == (j.case.T, 7)


def test_qp_never_crosses_a_limit_and_respects_velocities(run):
  res, _, jobs = run
  for j in jobs:
    qp = C(res, j.key, "qp")
    assert qp["limit_hits"] == 0 and qp["worst_crossing_rad"] == 0.0, j.key
    assert max(qp["max_norm_q"]) <= 1.0 and min(qp["min_norm_q"]) >= -1.0, j.key
    assert qp["max_norm_qd_cmd"] <= 1.0 + 1e-9, j.key
    assert qp["fallbacks"] == 0, j.key


def test_81_inverse_jacobian_fails_at_e1_the_others_succeed(run):
  """8.1 (Figs 5-6), with the paper's inverse Jacobian through the camera screw and the avoidance methods through
  the composite image Jacobian: E1 reaches its stop, the features leave the image; the others succeed along
  straight lines, QP using E1's range up to (not past) the limit."""
  res, _, _ = run
  ij = C(res, "joint_limits/screw", "inverse_jacobian")
  assert not ij["success"] and ij["fail_reason"] == "feature left the image"
  assert ij["first_hit_step"][3] is not None and ij["first_hit_step"][3] < ij["fail_step"]
  assert ij["max_norm_q4"] > 0.999
  for n in AVOIDERS:
    sm = C(res, "joint_limits/image", n)
    assert sm["success"] and sm["limit_hits"] == 0, n
    assert max(sm["line_dev_max_px"]) < 5.0, n
  qp4 = C(res, "joint_limits/image", "qp")["max_norm_q4"]
  assert qp4 > 0.95
  assert qp4 >= max(C(res, "joint_limits/image", n)["max_norm_q4"] for n in ("wln", "iterative_gpm"))


def test_81_uniform_interfaces_do_not_reproduce_it(run):
  """The documented disagreement: through one interface for all five controllers, 8.1 does not come out as in
  the paper (image: the inverse Jacobian succeeds; screw: E1 cannot be moved by the 1-dof self-motion, so every
  6-dof-exact controller drives it to the stop as the inverse Jacobian does, and only QP avoids the stop)."""
  res, _, _ = run
  assert C(res, "joint_limits/image", "inverse_jacobian")["success"]
  for n in ("wln", "gpm", "iterative_gpm"):
    sm = C(res, "joint_limits/screw", n)
    assert not sm["success"] and sm["limit_hits"] > 0, n
  assert C(res, "joint_limits/screw", "qp")["limit_hits"] == 0


def test_82_qp_straighter_and_error_in_length_not_direction(run):
  """8.2 (Figs 7-8): real v/a limits, faster task: QP's image paths stay near-straight, the others deviate; the
  desired - achieved image velocity is smaller for QP, and its angle (direction error) too."""
  res, _, _ = run
  key = "velocity_limits/image"
  qp = C(res, key, "qp")
  assert qp["success"]
  for n in BASELINES:
    sm = C(res, key, n)
    assert max(sm["line_dev_max_px"]) > 2 * max(qp["line_dev_max_px"]), n
    ve, vq = sm["velocity_error"], qp["velocity_error"]
    assert vq["mean_dv_px_s"] < ve["mean_dv_px_s"], n
    assert vq["mean_angle_deg"] < ve["mean_angle_deg"], n
    assert vq["max_angle_deg"] < 0.25 * ve["max_angle_deg"], n
  assert qp["velocity_error"]["mean_angle_deg"] < 5.0 and qp["saturated_steps"] == 0
  assert not C(res, "velocity_limits/screw", "inverse_jacobian")["success"]


def test_83_only_qp_completes(run):
  """8.3 (Figs 9-12): the swap task; QP completes with commands inside the velocity limits, the others fail
  during the retreat; without plant v/a limits their joint-1 commands run away (WLN: large, not > 10x)."""
  res, _, _ = run
  qp = C(res, "singularity/image", "qp")
  assert qp["success"] and qp["max_norm_qd_cmd"] <= 1.0 + 1e-9
  for n in BASELINES:
    sm = C(res, "singularity/image", n)
    assert not sm["success"] and sm["fail_step"] is not None and sm["fail_step"] < 100, n
  u = "singularity_unlimited/image"
  assert C(res, u, "qp")["max_norm_qd_cmd"] <= 1.0 + 1e-9
  for n in ("inverse_jacobian", "gpm", "iterative_gpm"):
    assert C(res, u, n)["fail_reason"] == "runaway command", n
  assert C(res, u, "wln")["max_norm_qd_cmd"] > 5.0


def test_84_qp_tracks_the_others_abort(run):
  """8.4 (Figs 13-16): QP tracks, stays stretched while the car is out of reach and blends back; the others
  abort; inverse Jacobian, WLN and GPM when the car leaves the reachable half (singularity); iterative GPM earlier
  (its stopped joint's null-space command). Near the base (circle 5 cm closer) E1 reaches its stop for the
  inverse Jacobian."""
  res, traces, _ = run
  for case in S.ROBOCATCHER_CASES:
    key = f"{case.name}/pbvs"
    qp = C(res, key, "qp")
    assert qp["success"] and qp["final_dist_m"] < 0.005, key
    for n in BASELINES:
      assert C(res, key, n)["fail_step"] is not None, (key, n)
  key = "robocatcher/pbvs"
  for n in ("inverse_jacobian", "gpm"):
    f = C(res, key, n)["fail_step"]
    assert not traces[key][n]["reach"][f], n  # aborted where the car is out of reach
  assert C(res, key, "iterative_gpm")["fail_step"] < min(C(res, key, n)["fail_step"] for n in ("inverse_jacobian", "gpm"))
  near = "robocatcher_near/pbvs"
  ij, qp = C(res, near, "inverse_jacobian"), C(res, near, "qp")
  assert ij["first_hit_step"][3] is not None and qp["first_hit_step"][3] is None
  assert ij["near_base_max_dz_m"] > 2 * qp["near_base_max_dz_m"]  # the tool rises when E1 is stopped
  cm = C(res, "robocatcher_near_cm/pbvs", "qp")  # positions weighted more: QP tilts the tool instead
  assert cm["near_base_max_tilt_deg"] > 5.0 and cm["near_base_max_dist_m"] < 0.005
  assert qp["near_base_max_tilt_deg"] < 1.0


def test_figures(run, tmp_path):
  """The paper's image and every-joint plots from the run's traces, at >= 150 dpi."""
  from PIL import Image
  res, traces, jobs = run
  key = "singularity/image"
  fail = {n: C(res, key, n)["fail_step"] for n in traces[key]}
  paper.fig_image(traces[key], str(tmp_path / "img.png"), "8.3", fail)
  paper.fig_joints(traces[key], str(tmp_path / "joints.png"), "8.3", fail)
  for f in ("img.png", "joints.png"):
    with Image.open(tmp_path / f) as im:
      assert im.info["dpi"][0] >= 149 and im.size[0] >= 1000, f


def test_zero_task_rows_change_no_controller():
  """The program pads every task to 6 rows with zeros: the same command as the unpadded task, every controller."""
  import jax
  from envs.robots import load_pa10
  lim = load_pa10().limits
  rng = np.random.default_rng(0)
  q = rng.uniform(-0.7, 0.7, 7) * np.asarray(lim.q_max)
  A, b, J = rng.normal(size=(4, 7)), rng.normal(size=4), rng.normal(size=(6, 7))
  qd_prev = 0.1 * rng.normal(size=7)

  @jax.jit
  def both(A, b):
    Ap, bp = paper._pad_rows(A, b)
    return [(qpjax.CONTROLLERS[n](lim, q, qd_prev, A, b, 0.01, J=J)[0],
             qpjax.CONTROLLERS[n](lim, q, qd_prev, Ap, bp, 0.01, J=J)[0]) for n in paper.CONTROLLER_NAMES]

  for n, (x, y) in zip(paper.CONTROLLER_NAMES, both(jnp.asarray(A), jnp.asarray(b))):
    np.testing.assert_allclose(y, x, atol=1e-9, err_msg=n)
    assert np.linalg.norm(x) > 0.01, n


def test_search_scoring_and_sampler():
  """The 8.1 search: the sampler's candidates satisfy its constraints; the scores read the metrics as documented."""
  from envs.robots import load_pa10
  robot = load_pa10()
  smp = S.sample_pairs(robot, 5, np.random.default_rng(1))
  hi, lo = np.asarray(robot.limits.q_max), np.asarray(robot.limits.q_min)
  assert smp["q0"].shape == (5, 7) and smp["s_star"].shape == (5, 4)
  assert np.all(smp["q_target"][:, 3] <= 0.97 * hi[3])
  for q0, qt, c, st in zip(smp["q0"], smp["q_target"], smp["cube_center"], smp["s_star"]):
    assert np.all((qt > lo) & (qt < hi)) and np.all((q0 > lo) & (q0 < hi))
    s, Z = paper.host_features(robot, qt, paper.ibvs.cube_corners(c, 0.05)[[4, 7]])
    np.testing.assert_allclose(s, st, atol=1e-9)
    assert np.all(Z > 0.1) and np.all(np.abs(s.reshape(-1, 2)) < [300, 220])
  T = 800
  m = dict(fail_step=np.array([400, 400, T, 400]), out_image=np.array([True, True, False, False]),
           first_hit=np.array([[T] * 3 + [100] + [T] * 3, [T] * 7, [T] * 3 + [100] + [T] * 3,
                               [T] * 3 + [100] + [T] * 3]),
           max_qn=np.array([[0, 0, 0, 1.0, 0, 0, 0], [0, 0, 0, 0.9, 0, 0, 0], [0, 0, 0, 1.0, 0, 0, 0],
                            [0, 0, 0, 1.0, 0, 0, 0]]))
  np.testing.assert_array_equal(S.ij_fails_at_e1(m, T), [True, False, False, False])
  ok = dict(success=np.array([True, True, False]), hits=np.array([[0] * 7, [0, 0, 0, 1, 0, 0, 0], [0] * 7]),
            line_dev_max=np.array([[1.0, 2.0], [1.0, 1.0], [0.0, 0.0]]))
  np.testing.assert_array_equal(S.avoids(ok, 5.0), [True, False, False])
  np.testing.assert_array_equal(S.avoids(ok, 1.5), [False, False, False])


def test_help_and_bad_arguments(capsys):
  with pytest.raises(SystemExit) as e:
    paper.main(["--help"])
  assert e.value.code == 0
  assert "--only" in capsys.readouterr().out
  with pytest.raises(SystemExit):
    paper.main(["--only", "9.9"])


def test_plant_limits():
  from envs.robots import load_pa10
  lim = load_pa10().limits
  assert S.plant_limits(lim, "real") is lim
  fast = S.plant_limits(lim, "fast")
  np.testing.assert_array_equal(fast.q_max, lim.q_max)
  assert np.all(np.asarray(fast.v_max) >= S.HUGE)
  with pytest.raises(ValueError):
    S.plant_limits(lim, "nope")
