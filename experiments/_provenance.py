"""Which code produced a result: the code version in a run's stamp, and captions naming the command and commit.

`code_version(patterns)` describes the running code:

* `source_sha256`: SHA-256 over the files matching `patterns` (relative to the repository root; their
  relative paths and bytes, in sorted order). This is the part that decides whether results are comparable:
  the files that define episodes and metrics. It is computed whether or not the tree is a git checkout;
* `git`: `{commit, dirty, changed}` when the root is the top of a git work tree (`changed`: the paths that
  `git status --porcelain` lists, untracked files included), else None;
* `package`: the installed `qpjax` distribution version (or "unknown"); `libraries`: jax, jaxlib, numpy,
  mujoco, mujoco-mjx versions.

`describe(code)` is the short form used in captions: "f48cb17", "f48cb17+dirty" or "0.1.0+src:1a2b3c4d5e6f".
`caption(fig, text)` writes a small grey line at the bottom of a matplotlib figure and `png_metadata(text)`
the matching PNG text chunk, so every figure carries its command and commit.
"""

from __future__ import annotations

import glob
import hashlib
import importlib.metadata
import os
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LIBRARIES = ("jax", "jaxlib", "numpy", "mujoco", "mujoco-mjx")


def source_files(patterns, root: str = ROOT) -> list[str]:
  """Sorted relative paths of the files under `root` matching the glob `patterns`."""
  out = set()
  for pat in patterns:
    out.update(os.path.relpath(p, root) for p in glob.glob(os.path.join(root, pat)) if os.path.isfile(p))
  return sorted(out)


def source_sha256(patterns, root: str = ROOT) -> str:
  """SHA-256 of the matching files' relative paths and contents (in sorted path order)."""
  h = hashlib.sha256()
  for rel in source_files(patterns, root):
    with open(os.path.join(root, rel), "rb") as fh:
      data = fh.read()
    h.update(rel.replace(os.sep, "/").encode() + b"\0" + str(len(data)).encode() + b"\0" + data)
  return h.hexdigest()


def _git(root: str, *args: str) -> str | None:
  try:
    r = subprocess.run(["git", "-C", root, *args], capture_output=True, text=True, timeout=20)
  except (OSError, subprocess.SubprocessError):
    return None
  return r.stdout if r.returncode == 0 else None


def git_state(root: str = ROOT) -> dict | None:
  """{commit, dirty, changed} if `root` is the top of a git work tree, else None."""
  top = _git(root, "rev-parse", "--show-toplevel")
  if top is None or os.path.realpath(top.strip()) != os.path.realpath(root):
    return None
  commit = _git(root, "rev-parse", "HEAD")
  status = _git(root, "status", "--porcelain")
  if commit is None or status is None:
    return None
  changed = sorted(line[3:].split(" -> ")[-1].strip('"') for line in status.splitlines() if line.strip())
  return dict(commit=commit.strip(), dirty=bool(changed), changed=changed)


def _version(dist: str) -> str:
  try:
    return importlib.metadata.version(dist)
  except importlib.metadata.PackageNotFoundError:
    return "unknown"


def code_version(patterns, root: str = ROOT) -> dict:
  """The stamp's `code` entry (see the module docstring)."""
  return dict(source_sha256=source_sha256(patterns, root), source_files=source_files(patterns, root),
              git=git_state(root), package=_version("qpjax"),
              libraries={d: _version(d) for d in LIBRARIES})


def describe(code: dict | None) -> str:
  """Short code version: the commit (12 hex digits, '+dirty' if the tree had changes), else the package
  version and the first 12 digits of the source hash."""
  if not code:
    return "unknown code version"
  g = code.get("git")
  if g:
    return g["commit"][:12] + ("+dirty" if g.get("dirty") else "")
  return f"{code.get('package', 'unknown')}+src:{code.get('source_sha256', '')[:12]}"


def caption(fig, text: str, fontsize: float = 5.0) -> None:
  """Small grey provenance line at the bottom left of a matplotlib figure (leaves room for it)."""
  import textwrap
  fig.subplots_adjust(bottom=min(0.4, fig.subplotpars.bottom + 0.07))
  # wrapped here by character count (~0.55 em per character): matplotlib's wrap=True measures the text word by
  # word at every draw, ~0.2 s per figure for a command line
  width = max(20, int(fig.get_figwidth() * 72.0 / (0.55 * fontsize)))
  fig.text(0.005, 0.005, textwrap.fill(text, width), fontsize=fontsize, color="0.45", ha="left", va="bottom")


def png_metadata(text: str) -> dict:
  """`savefig(metadata=...)` for a PNG: the provenance in the 'Description' text chunk."""
  return {"Description": text, "Software": "qpjax " + _version("qpjax")}
