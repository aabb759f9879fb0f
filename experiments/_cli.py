"""Command-line plumbing shared by the experiment programs: one-line errors, JSON config files, FIELD=VALUE lists.

Every bad input ends in one line on stderr, `prog: error: <what>` naming the flag or field, and exit status 2:

* `ArgumentParser` is argparse's with `error()` printing that line (no usage block; `--help` has it);
* `guarded(main, prog)` runs `main(argv)` and turns a `qpjax.QpjaxError` (the project's bad-input error, a
  ValueError) into that line; any other exception is a bug and keeps its traceback;
* `load_config(path, defaults)` reads a JSON object and checks its keys and value types against `defaults`;
* `parse_assignments(items, types, flag)` parses `FIELD=VALUE` items against a {field: type} table.

`warn(prog, msg)` prints `prog: warning: msg` on stderr without breaking a tqdm progress bar.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Callable

from qpjax.errors import QpjaxError


def one_line(msg: str) -> str:
  return " ".join(str(msg).split())


class ArgumentParser(argparse.ArgumentParser):
  """argparse with one-line errors: `prog: error: message (see --help)`, exit status 2."""

  def error(self, message):
    self.exit(2, f"{self.prog}: error: {one_line(message)} (see --help)\n")


def guarded(main: Callable[[list[str] | None], int], prog: str, argv=None) -> int:
  """`main(argv)`, with a QpjaxError printed as one line (`prog: error: ...`) and exit status 2."""
  try:
    return main(argv)
  except QpjaxError as e:
    print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
    return 2


def warn(prog: str, msg: str) -> None:
  """`prog: warning: msg` on stderr (through tqdm.write, so an active progress bar stays intact)."""
  line = f"{prog}: warning: {one_line(msg)}"
  try:
    from tqdm import tqdm
    tqdm.write(line, file=sys.stderr)
  except ImportError:
    print(line, file=sys.stderr)


def _kind(t) -> str:
  return {int: "an integer", float: "a number", bool: "true or false", str: "a string", dict: "an object",
          list: "a list"}.get(t, t.__name__)


def check_value(where: str, value, t):
  """`value` as type `t` (int accepts integral numbers, float accepts ints; bool only bools), else QpjaxError
  naming `where`."""
  if t is bool:
    ok = isinstance(value, bool)
  elif t is int:
    ok = (isinstance(value, int) and not isinstance(value, bool)) or (isinstance(value, float) and value.is_integer())
    value = int(value) if ok else value
  elif t is float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    value = float(value) if ok else value
  else:
    ok = isinstance(value, t)
  if not ok:
    raise QpjaxError(f"{where} must be {_kind(t)}, got {value!r}")
  return value


def load_config(path: str, defaults: dict, types: dict | None = None) -> dict:
  """The JSON object in `path`, its keys checked against `defaults` and value types against `types`
  (default: the defaults' types; a type may be a tuple of accepted types, the first one converts).

  Raises:
    QpjaxError: missing / unreadable file, malformed JSON, not an object, unknown key, wrong value type.
  """
  try:
    with open(path) as fh:
      text = fh.read()
  except OSError as e:
    raise QpjaxError(f"--config {path}: cannot read it ({e.strerror or e})") from None
  try:
    user = json.loads(text)
  except json.JSONDecodeError as e:
    raise QpjaxError(f"--config {path}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
  if not isinstance(user, dict):
    raise QpjaxError(f"--config {path}: expected a JSON object of settings, got {type(user).__name__}")
  unknown = sorted(set(user) - set(defaults))
  if unknown:
    raise QpjaxError(f"--config {path}: unknown key(s) {unknown}; known: {sorted(defaults)}")
  types = types or {}
  out = {}
  for k, v in user.items():
    t = types.get(k, type(defaults[k]))
    ts = t if isinstance(t, tuple) else (t,)
    for ti in ts:
      try:
        out[k] = check_value(f"--config {path}: {k}", v, ti)
        break
      except QpjaxError:
        continue
    else:
      raise QpjaxError(f"--config {path}: {k} must be {' or '.join(_kind(ti) for ti in ts)}, got {v!r}")
  return out


def parse_assignments(items, types: dict[str, type], flag: str = "--set") -> dict:
  """{field: value} from `FIELD=VALUE` strings, each value converted to `types[field]`.

  Raises:
    QpjaxError: an item without '=', an unknown field, a value of the wrong type.
  """
  out = {}
  for item in items:
    if "=" not in item:
      raise QpjaxError(f"{flag} expects FIELD=VALUE, got {item!r}")
    k, v = item.split("=", 1)
    k = k.strip()
    if k not in types:
      raise QpjaxError(f"{flag} {k}: unknown field; known: {sorted(types)}")
    t = types[k]
    try:
      val = float(v) if t is float else int(v) if t is int else v
    except ValueError:
      raise QpjaxError(f"{flag} {k}={v}: {k} must be {_kind(t)}") from None
    out[k] = val
  return out
