"""Command-line plumbing shared by the experiment programs: one configuration style, one-line errors, JSON
config files, FIELD=VALUE lists.

One configuration style. A program's settings are one frozen dataclass; every field has a default and its
`--help` text in ``metadata`` (`setting` builds the field). `Program(cls, prog, description)` generates the
argparse parser from it and resolves a command line to an instance of it:

* field ``field_name`` is the flag ``--field-name`` (``metadata["flag"]`` names another one, e.g. ``--substeps``
  for ``n_substeps``; ``metadata["aliases"]`` adds more); the help gets "(default X)" unless it names its
  default itself;
* ``bool``: ``--x`` / ``--no-x`` (argparse's BooleanOptionalAction: ``--float32`` and ``--no-remat`` as
  before, and the opposite of either, to override a config file or a preset);
* ``int``, ``float``, ``str``, ``X | None``: one value; ``metadata["choices"]`` restricts it;
* ``tuple[X, ...]``: a list, ``nargs`` values (default "+"), or with ``metadata["sep"]`` one value split at
  that separator (``--ref-gains 2,8``); in a config file a JSON list;
* ``str`` with ``metadata["sep"]``: a separated list kept as one string (``--controllers qp,wln``); a config
  file may give a JSON list of strings instead; ``choices`` then restrict every item;
* ``dict``: config files only (no flag), merged key by key over the lower layers; ``metadata["check"]``
  (where, value) -> value checks it;
* ``metadata["config"] = False``: a flag that config files may not set (per-process launch settings).

Precedence, lowest first: the dataclass defaults < the named preset (where the program has one:
``Program(..., preset_field=, presets=)``, e.g. tune's ``--preset``, policy's ``--gpu``; the preset field
itself comes from the flag, else the config file, else its default) < the ``--config FILE.json`` object (keys:
field names; unknown keys and wrong types are refused) < the flags given. `Program.parse(argv)` returns a
`Parsed`: the instance, and where each value came from (`Parsed.where(name)`: ``--tol-px``,
``--config c.json: tol_px`` or ``--preset gpu: batch``, for error messages; `Parsed.at_least(field=low)`
range-checks with those names). Programs check values further themselves. `to_json(settings)` is the
config-file object of an instance (it reads back to the same instance).

Every bad input ends in one line on stderr, `prog: error: <what>` naming the flag or field, and exit status 2:

* `ArgumentParser` is argparse's with `error()` printing that line (no usage block; `--help` has it);
* `guarded(main, prog)` runs `main(argv)` and turns a `qpjax.QpjaxError` (the project's bad-input error, a
  ValueError) into that line; any other exception is a bug and keeps its traceback;
* `load_config(path, defaults)` reads a JSON object and checks its keys and value types against `defaults`;
* `parse_assignments(items, types, flag)` parses `FIELD=VALUE` items against a {field: type} table;
  `sampling_types()` / `check_sampling(where, d)` are those of `envs.sampling`'s fields (``--set``, a config
  file's ``"sampling"`` object).

`warn(prog, msg)` prints `prog: warning: msg` on stderr without breaking a tqdm progress bar.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import types as _types
import typing
from typing import Any, Callable

from qpjax.errors import QpjaxError


def one_line(msg: str) -> str:
  return " ".join(str(msg).split())


class ArgumentParser(argparse.ArgumentParser):
  """argparse with one-line errors: `prog: error: message (see --help)`, exit status 2."""

  def error(self, message):
    self.exit(2, f"{self.prog}: error: {one_line(message)} (see --help)\n")


def guarded(main: Callable[[list[str] | None], Any], prog: str, argv=None, *, raise_exit: bool = False):
  """`main(argv)`, with a QpjaxError printed as one line (`prog: error: ...`) and exit status 2: returned, or
  with ``raise_exit`` raised as SystemExit(2) (for a `main` that returns results rather than a status)."""
  try:
    return main(argv)
  except QpjaxError as e:
    print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
    if raise_exit:
      raise SystemExit(2) from None
    return 2


def warn(prog: str, msg: str) -> None:
  """`prog: warning: msg` on stderr (through tqdm.write, so an active progress bar stays intact)."""
  line = f"{prog}: warning: {one_line(msg)}"
  try:
    from tqdm import tqdm
    tqdm.write(line, file=sys.stderr)
  except ImportError:
    print(line, file=sys.stderr)


def host_devices(n: int, prog: str) -> None:
  """Ask XLA's CPU backend for `n` host devices (XLA_FLAGS --xla_force_host_platform_device_count), one per
  core: XLA runs one program on one CPU core, and a batch split over host devices (`jax.shard_map`) runs on
  all of them. XLA reads the flag when jax starts its backends: n <= 1 does nothing, and once they are
  started (a program called in-process after other jax work) the device count stays, with a warning.
  Other backends (GPU) are unaffected; their devices are used as they are."""
  if n <= 1:
    return
  from qpjax.xla_cpu import backends_started
  if backends_started():
    warn(prog, f"--cpu-devices {n}: jax has started already, its device count stays")
    return
  flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
  os.environ["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={n}"])


def _kind(t) -> str:
  return {int: "an integer", float: "a number", bool: "true or false", str: "a string", dict: "an object",
          list: "a list"}.get(t, t.__name__)


def _plural(t) -> str:
  return {int: "integers", float: "numbers", bool: "true or false values", str: "strings"}.get(t, t.__name__)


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
  (default: the defaults' types; a type may be a tuple of accepted types, the first one converts, or a
  function (where, value) -> value that converts or raises QpjaxError naming `where`).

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
    if not isinstance(t, (type, tuple)):
      out[k] = t(f"--config {path}: {k}", v)
      continue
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


def sampling_types() -> dict:
  """{field: int or float} of the scalar `envs.sampling` fields (`envs.sampling.DEFAULTS`): what --set takes."""
  from envs import sampling
  return {k: (int if isinstance(v, int) and not isinstance(v, bool) else float) for k, v in sampling.DEFAULTS.items()}


def check_sampling(where: str, samp) -> dict:
  """Field names and value types of a sampling override dict (a config file's "sampling" object; the values
  are range-checked later by `envs.sampling.make_config`).

  Raises:
    QpjaxError: not an object, an unknown field, a value of the wrong type, naming `where`.field.
  """
  if not isinstance(samp, dict):
    raise QpjaxError(f"{where} must be an object of sampling fields, got {samp!r}")
  types = sampling_types()
  out = {}
  for k, v in samp.items():
    if k in ("q_home", "q_stretch"):
      if not (isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise QpjaxError(f"{where}.{k} must be a list of numbers, got {v!r}")
      out[k] = [float(x) for x in v]
    elif k not in types:
      raise QpjaxError(f"{where}.{k}: unknown sampling field; known: {sorted(types) + ['q_home', 'q_stretch']}")
    else:
      out[k] = check_value(f"{where}.{k}", v, types[k])
  return out


# ----------------------------------------------------------------------------------- settings dataclasses

_META = frozenset({"flag", "aliases", "choices", "metavar", "nargs", "sep", "check", "config"})


def setting(default=dataclasses.MISSING, help: str = "", *, default_factory=dataclasses.MISSING, **meta):
  """A field of a settings dataclass: its default (or ``default_factory``) and ``metadata = dict(help=help,
  **meta)``; meta keys: flag, aliases, choices, metavar, nargs, sep, check, config (module docstring)."""
  unknown = set(meta) - _META
  if unknown:
    raise TypeError(f"setting(): unknown metadata {sorted(unknown)}; known: {sorted(_META)}")
  return dataclasses.field(default=default, default_factory=default_factory, metadata=dict(help=help, **meta))


@dataclasses.dataclass(frozen=True)
class Field:
  """One settings field as the command line sees it: `kind` the value type (bool, int, float, str or dict;
  of the items if `seq`: a tuple of them), `optional` whether None is a value, `meta` the field's metadata."""

  name: str
  kind: type
  seq: bool
  optional: bool
  default: Any
  meta: Any

  @property
  def flags(self) -> list[str]:
    """The flag names: metadata "flag" or ``--field-name``, then the aliases (none for dict fields)."""
    if self.kind is dict:
      return []
    return [self.meta.get("flag") or "--" + self.name.replace("_", "-"), *self.meta.get("aliases", ())]

  @property
  def in_config(self) -> bool:
    return self.meta.get("config", True)

  @property
  def sep(self) -> str | None:
    return self.meta.get("sep")


def settings_fields(cls) -> list[Field]:
  """The `Field`s of the settings dataclass `cls` (annotations resolved; every field needs a default).

  Raises:
    TypeError: a type other than bool, int, float, str, dict, X | None, tuple[X, ...]; a field without default.
  """
  hints = typing.get_type_hints(cls)
  out = []
  for f in dataclasses.fields(cls):
    t = hints[f.name]
    args = typing.get_args(t)
    optional = typing.get_origin(t) in (typing.Union, _types.UnionType) and type(None) in args
    if optional:
      rest = [a for a in args if a is not type(None)]
      t = rest[0] if len(rest) == 1 else t
    seq = typing.get_origin(t) is tuple
    if seq and (len(typing.get_args(t)) != 2 or typing.get_args(t)[1] is not Ellipsis):
      raise TypeError(f"{cls.__name__}.{f.name}: a tuple setting is tuple[X, ...], got {hints[f.name]!r}")
    kind = typing.get_args(t)[0] if seq else (typing.get_origin(t) or t)
    if kind not in (bool, int, float, str, dict) or (seq and kind is dict):
      raise TypeError(f"{cls.__name__}.{f.name}: unsupported settings type {hints[f.name]!r}")
    if f.default is not dataclasses.MISSING:
      default = f.default
    elif f.default_factory is not dataclasses.MISSING:
      default = f.default_factory()
    else:
      raise TypeError(f"{cls.__name__}.{f.name}: a setting needs a default")
    out.append(Field(f.name, kind, seq, optional, default, f.metadata))
  return out


def _coerce(where: str, v, fld: Field):
  """`v` (from JSON, a preset or argparse) as the value of `fld`: lists become tuples, a list of strings for a
  separated string is joined, dicts go through metadata "check"; else QpjaxError naming `where`."""
  if v is None and fld.optional:
    return None
  if fld.kind is dict:
    if not isinstance(v, dict):
      raise QpjaxError(f"{where} must be an object, got {v!r}")
    check = fld.meta.get("check")
    return check(where, v) if check else dict(v)
  if fld.seq:
    if not isinstance(v, (list, tuple)):
      raise QpjaxError(f"{where} must be a list of {_plural(fld.kind)}, got {v!r}")
    return tuple(check_value(f"{where}[{i}]", x, fld.kind) for i, x in enumerate(v))
  if fld.kind is str and fld.sep and isinstance(v, (list, tuple)):
    if not all(isinstance(x, str) for x in v):
      raise QpjaxError(f"{where} must be a string or a list of strings, got {v!r}")
    return fld.sep.join(v)
  if fld.kind is str and fld.sep and not isinstance(v, str):
    raise QpjaxError(f"{where} must be a string or a list of strings, got {v!r}")
  return check_value(where, v, fld.kind)


def _check_choices(where: str, v, fld: Field) -> None:
  choices = fld.meta.get("choices")
  if choices is None or v is None:
    return
  if fld.seq or fld.sep:
    items = v if fld.seq else [x for x in v.split(fld.sep) if x]
    bad = [x for x in items if x not in choices]
    if bad:
      raise QpjaxError(f"{where}: unknown {bad[0]!r}; choose among {list(choices)}")
  elif v not in choices:
    raise QpjaxError(f"{where} must be one of {list(choices)}, got {v!r}")


def _show(v, fld: Field) -> str:
  if isinstance(v, tuple):
    return (fld.sep or " ").join(_show(x, fld) for x in v)
  return format(v, "g") if isinstance(v, float) else str(v)


def _split(kind: type, sep: str):
  conv = {int: int, float: float, str: str}[kind]

  def split(text: str) -> tuple:
    try:
      return tuple(conv(x) for x in text.split(sep) if x.strip())
    except ValueError:
      raise argparse.ArgumentTypeError(f"expected {_plural(kind)} separated by {sep!r}, got {text!r}") from None
  return split


def _add_flag(p: argparse.ArgumentParser, fld: Field) -> None:
  meta = fld.meta
  help_ = meta.get("help", "")
  shown = fld.default not in (None, "", ()) and fld.kind is not bool and "default" not in help_.lower()
  help_ = (help_ + (f" (default {_show(fld.default, fld)})" if shown else "")).replace("%", "%%")
  kw = dict(dest=fld.name, default=argparse.SUPPRESS, help=help_)
  if fld.kind is bool:
    p.add_argument(*fld.flags, action=argparse.BooleanOptionalAction, **kw)
    return
  if meta.get("metavar") or "choices" not in meta or fld.sep:  # named after the flag, not the field
    kw["metavar"] = meta.get("metavar") or fld.flags[0].lstrip("-").replace("-", "_").upper()
  if fld.seq and fld.sep:
    kw["type"] = _split(fld.kind, fld.sep)
  else:
    kw["type"] = fld.kind
    if fld.seq:
      kw["nargs"] = meta.get("nargs", "+")
    if meta.get("choices") is not None and not fld.sep:
      kw["choices"] = meta["choices"]
  p.add_argument(*fld.flags, **kw)


@dataclasses.dataclass(frozen=True)
class Parsed:
  """A resolved command line: `settings` (the dataclass instance) and, per field, where its value came from
  (`sources`: "default", "preset", "config" or "flag")."""

  settings: Any
  sources: dict
  flags: dict
  config: str | None = None
  preset: str | None = None

  def where(self, name: str) -> str:
    """How to name field `name` in an error message: ``--config c.json: tol_px``, ``--preset gpu: batch``, or
    its flag (``--tol-px``; given or not)."""
    src = self.sources[name]
    if src == "config":
      return f"--config {self.config}: {name}"
    if src == "preset":
      return f"{self.preset}: {name}"
    return self.flags[name]

  def at_least(self, **lows) -> None:
    """Check field >= low for each field=low (every item of a tuple; None passes).

    Raises:
      QpjaxError: `where(field) must be >= low, got value`.
    """
    for name, lo in lows.items():
      v = getattr(self.settings, name)
      for x in v if isinstance(v, tuple) else (v,):
        if x is not None and x < lo:
          raise QpjaxError(f"{self.where(name)} must be >= {lo}, got {v if isinstance(v, tuple) else x}")

  def given(self, name: str) -> bool:
    """Whether field `name` was set by a flag, the config file or the preset (not its default)."""
    return self.sources[name] != "default"


CONFIG_HELP = ("JSON file: an object of settings, keyed by field name (the flag without '--', '-' as '_': "
               "tol_px for --tol-px); it overrides the defaults (and a preset), flags given override it")


class Program:
  """The command line of one program, generated from its settings dataclass `cls` (module docstring).

  Args:
    cls: a frozen dataclass whose fields all have defaults (`setting`).
    prog, description, epilog: of the parser (RawDescriptionHelpFormatter: line breaks kept).
    preset_field, presets: the field that names a preset and {its value: {field: value}} (a value absent from
      `presets` applies none); presets sit between the defaults and the config file.
    config_help: the --config flag's help.
  """

  def __init__(self, cls, prog: str, description: str = "", *, epilog: str | None = None,
               preset_field: str | None = None, presets: dict | None = None, config_help: str = CONFIG_HELP):
    self.cls, self.prog, self.description, self.epilog = cls, prog, description, epilog
    self.fields = {f.name: f for f in settings_fields(cls)}
    if preset_field is not None and preset_field not in self.fields:
      raise TypeError(f"preset_field {preset_field!r} is not a field of {cls.__name__}")
    for name, table in (presets or {}).items():
      unknown = set(table) - set(self.fields)
      if unknown:
        raise TypeError(f"preset {name!r}: {sorted(unknown)} are not fields of {cls.__name__}")
    self.preset_field, self.presets, self.config_help = preset_field, presets or {}, config_help

  def defaults(self) -> dict:
    """{field: default} of every field."""
    return {n: f.default for n, f in self.fields.items()}

  def parser(self) -> ArgumentParser:
    """The argparse parser: --config, then one flag per field (dict fields have none)."""
    p = ArgumentParser(prog=self.prog, description=self.description, epilog=self.epilog,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE.json", default=None, help=self.config_help.replace("%", "%%"))
    for f in self.fields.values():
      if f.flags:
        _add_flag(p, f)
    return p

  def parse(self, argv=None) -> Parsed:
    """Resolve `argv`: defaults < preset < --config file < flags (module docstring).

    Raises:
      SystemExit(2): a malformed flag (one line on stderr), SystemExit(0) after --help.
      QpjaxError: a bad config file (unreadable, not JSON, unknown key, wrong type), a value outside its
        choices, naming the flag or the file and key.
    """
    ns = vars(self.parser().parse_args(argv))
    path = ns.pop("config")
    conf = {n: f for n, f in self.fields.items() if f.in_config}
    user = (load_config(path, {n: f.default for n, f in conf.items()},
                        {n: (lambda w, v, f=f: _coerce(w, v, f)) for n, f in conf.items()}) if path else {})
    flags = {n: _coerce(self.fields[n].flags[0], v, self.fields[n]) for n, v in ns.items()}
    values, sources = self.defaults(), dict.fromkeys(self.fields, "default")

    def layer(src: str, vals: dict):
      for k, v in vals.items():
        values[k] = {**values[k], **v} if self.fields[k].kind is dict else v
        sources[k] = src

    label = None
    pf = self.preset_field
    if pf is not None:
      src, name = (("flag", flags[pf]) if pf in flags else ("config", user[pf]) if pf in user
                   else ("default", values[pf]))
      fld = self.fields[pf]
      _check_choices(f"--config {path}: {pf}" if src == "config" else fld.flags[0], name, fld)
      label = fld.flags[0] if fld.kind is bool else f"{fld.flags[0]} {name}"
      layer("preset", {k: _coerce(f"{label}: {k}", v, self.fields[k])
                       for k, v in self.presets.get(name, {}).items()})
    layer("config", user)
    layer("flag", flags)
    parsed = Parsed(None, sources, {n: (f.flags or [n])[0] for n, f in self.fields.items()}, path, label)
    for n, f in self.fields.items():
      _check_choices(parsed.where(n), values[n], f)
    return dataclasses.replace(parsed, settings=self.cls(**values))


def to_json(settings) -> dict:
  """The config-file object of a settings instance (the fields config files may set; tuples as lists):
  `Program.parse(["--config", file])` of it gives the same instance back."""
  out = {}
  for f in settings_fields(type(settings)):
    if f.in_config:
      v = getattr(settings, f.name)
      out[f.name] = list(v) if isinstance(v, tuple) else v
  return out
