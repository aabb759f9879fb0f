"""Import `mujoco.mjx` without the two lines it prints when its optional Warp backend is not installed.

mujoco-mjx 3.17.0 (`mujoco/mjx/warp/__init__.py`) does `print('Failed to import warp:', e)` and
`print('Failed to import mujoco_warp:', e)` on stdout when `import warp` fails. qpjax never uses the Warp
backend, so exactly those two lines, with the error "No module named 'warp...'" (the package is absent),
are dropped. Everything else printed during the import is passed on unchanged (a Warp that is installed
but broken still reports), and an exception raised by the import propagates. Imported first by
`envs/__init__.py`; a no-op if `mujoco.mjx` was already imported.
"""

from __future__ import annotations

import contextlib
import io
import re
import sys

EXPECTED = re.compile(r"Failed to import (warp|mujoco_warp): No module named 'warp(\.[\w.]+)?'")


def filter_expected(text: str) -> str:
  """`text` without the lines that are exactly the expected absent-Warp messages."""
  return "".join(line for line in text.splitlines(keepends=True) if not EXPECTED.fullmatch(line.rstrip("\r\n")))


def import_mjx():
  """`import mujoco.mjx` with the absent-Warp lines filtered from stdout; returns the module."""
  if "mujoco.mjx" in sys.modules:
    return sys.modules["mujoco.mjx"]
  buf = io.StringIO()
  try:
    with contextlib.redirect_stdout(buf):
      import mujoco.mjx  # noqa: F401
  finally:
    sys.stdout.write(filter_expected(buf.getvalue()))
  return sys.modules["mujoco.mjx"]


import_mjx()
