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


def test_readme_examples_run():
  """The README's Python blocks run as written (in one namespace) and give finite commands in the box."""
  import re

  import numpy as np

  text = (ROOT / "README.md").read_text()
  blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
  assert len(blocks) >= 2
  ns = {}
  for code in blocks:
    exec(compile(code, "README.md", "exec"), ns)  # noqa: S102 -- our own README
  assert np.all(np.isfinite(np.asarray(ns["qd"]))) and not np.any(np.asarray(ns["flag"]))
  for name in ("qd1", "qd2", "qd3"):
    assert np.all(np.isfinite(np.asarray(ns[name])))
  info3 = ns["info3"]  # the lag-aware box contains the command
  assert np.all(np.asarray(ns["qd3"]) >= np.asarray(info3.lo) - 1e-12)
  assert np.all(np.asarray(ns["qd3"]) <= np.asarray(info3.hi) + 1e-12)
  lim = ns["tight"]
  assert np.all(np.asarray(lim.a_max) <= np.asarray(ns["limits"].a_max))
  assert np.all(np.abs(np.asarray(ns["qd1"])) <= 0.01 * np.asarray(lim.a_max) + 1e-12)  # from rest
