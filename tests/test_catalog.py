"""envs.catalog: the explicit table of robots, home poses, make_scene, the old names, and the envs layering."""

import ast
import os

import numpy as np
import pytest

import envs
from envs import arms, catalog, ibvs, robots
from qpjax import QpjaxError

ENVS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "envs")


@pytest.fixture(scope="module")
def pa10():
  return catalog.load_robot("pa10")


def test_table():
  assert sorted(catalog.ROBOTS) == ["kinova", "pa10", "panda", "ur5"]
  assert catalog.ROBOTS["pa10"].home == ibvs.HOME_Q
  for name in arms.ARMS:
    assert catalog.ROBOTS[name].home == arms.ARM_HOME[name]
    assert catalog.ROBOTS[name].cube_center is None  # placed under the camera
  np.testing.assert_array_equal(catalog.home_q("pa10"), ibvs.HOME_Q)


def test_pa10_scene_is_the_default_cube(pa10):
  sc, ref = catalog.make_scene(pa10), ibvs.make_ibvs_scene(pa10)
  np.testing.assert_array_equal(sc.cube_center, ref.cube_center)
  np.testing.assert_array_equal(sc.corners, ref.corners)
  # with an explicit pose, or through the former make_arm_scene, the cube goes under the camera (1.6 mm off)
  placed = catalog.make_scene(pa10, ibvs.HOME_Q)
  np.testing.assert_allclose(placed.cube_center, catalog.make_arm_scene(pa10).cube_center)
  np.testing.assert_allclose(placed.cube_center, ibvs.CUBE_CENTER, atol=5e-3)
  assert catalog.robot_mjspec("pa10").compile().nq == 7


def test_unknown_and_register(pa10):
  with pytest.raises(QpjaxError, match="unknown robot 'nope'"):
    catalog.load_robot("nope")
  with pytest.raises(QpjaxError, match="no home pose"):
    catalog.home_q("nope")
  catalog.register_robot("pa10_copy", robots.load_pa10)
  try:
    assert catalog.load_robot("pa10_copy").n == 7
    with pytest.raises(QpjaxError, match="no home pose for robot 'pa10_copy'"):
      catalog.home_q("pa10_copy")
    with pytest.raises(QpjaxError, match="without an MJCF spec"):
      catalog.robot_mjspec("pa10_copy")
  finally:
    del catalog.ROBOTS["pa10_copy"]


def test_old_names_resolve():
  assert envs.load_robot is robots.load_robot is catalog.load_robot
  assert envs.register_robot is robots.register_robot is catalog.register_robot
  assert arms.home_q is catalog.home_q and arms.make_arm_scene is catalog.make_arm_scene
  assert arms.cube_under_camera is ibvs.cube_under_camera
  from envs.arms import home_q  # noqa: F401  (from-imports go through the module __getattr__ too)
  with pytest.raises(AttributeError):
    arms.no_such_name  # noqa: B018


def _envs_imports(module: str) -> set[str]:
  """The envs modules that `envs/<module>.py` imports at module level."""
  with open(os.path.join(ENVS, module + ".py")) as fh:
    tree = ast.parse(fh.read())
  out = set()
  for node in tree.body:
    if isinstance(node, ast.ImportFrom) and node.module == "envs":
      out |= {a.name for a in node.names}
    elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("envs."):
      out.add(node.module.split(".")[1])
    elif isinstance(node, ast.Import):
      out |= {a.name.split(".")[1] for a in node.names if a.name.startswith("envs.")}
  return out - {"_mjx_import"}


def test_layering():
  """multibody <- robots <- arms, ibvs <- catalog: no module-level import runs back up (the old circle robots ->
  arms -> ibvs -> robots went through a registry filled at import)."""
  assert _envs_imports("multibody") == set()
  assert _envs_imports("robots") == {"multibody"}
  assert _envs_imports("arms") == {"robots"}
  assert _envs_imports("ibvs") == {"robots"}
  assert _envs_imports("catalog") == {"arms", "ibvs", "robots"}
