import ast
import pathlib

import qpjax

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_public_names():
  for name in ["JointLimits", "velocity_bounds", "solve_box_lsq", "qp_control", "inverse_jacobian",
               "weighted_least_norm", "gradient_projection", "iterative_gpm", "QpjaxError", "Limit"]:
    assert name in qpjax.__all__ and hasattr(qpjax, name)
  assert set(qpjax.CONTROLLERS) == {"qp", "inverse_jacobian", "wln", "gpm", "iterative_gpm"}


def test_core_does_not_import_mujoco():
  for path in (ROOT / "qpjax").glob("*.py"):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
      if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
      elif isinstance(node, ast.ImportFrom):
        names = [node.module or ""]
      else:
        continue
      assert not any(n.split(".")[0] in ("mujoco", "envs") for n in names), f"{path.name} imports {names}"
