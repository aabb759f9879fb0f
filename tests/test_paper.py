"""experiments.paper: every experiment runs end-to-end at a small size; the QP never crosses a joint limit.

One module-scoped run of the whole program (all four experiments, all five controllers, a few steps each),
so each (scene, controller) compiles once.
"""

import json
import os

import numpy as np
import pytest

from experiments import paper
from experiments import paper_scenes as S

STEPS = 0.05  # 40 steps for 8.1-8.3, 10 for 8.3-unlimited, 70 for 8.4


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
  out = tmp_path_factory.mktemp("paper")
  assert paper.main(["--steps", str(STEPS), "--out", str(out)]) == 0
  with open(os.path.join(out, "summary.json")) as f:
    return json.load(f), out


def test_all_experiments_and_controllers(summary):
  res, _ = summary
  names = {c.name for c in S.IBVS_CASES} | {S.ROBOCATCHER.name}
  assert names <= set(res)
  for name in names:
    ctrls = res[name]["controllers"]
    assert set(ctrls) == set(paper.CONTROLLER_NAMES)
    for sm in ctrls.values():
      for key in ("success", "fail_step", "max_norm_q", "limit_hits", "worst_crossing_rad"):
        assert key in sm
      assert np.all(np.isfinite(sm["max_norm_q"]))


def test_qp_never_crosses_a_limit(summary):
  res, _ = summary
  for name, r in res.items():
    if name.startswith("_"):
      continue
    qp = r["controllers"]["qp"]
    assert qp["limit_hits"] == 0, name
    assert qp["worst_crossing_rad"] == 0.0, name
    assert max(qp["max_norm_q"]) <= 1.0, name


def test_figures_written(summary):
  _, out = summary
  for f in ("joint_limits_image.png", "joint_limits_joint4.png", "velocity_limits_velocity_error.png",
            "singularity_unlimited_joint1_velocity.png", "robocatcher_floor.png", "robocatcher_distance.png"):
    assert os.path.getsize(os.path.join(out, f)) > 1000, f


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
