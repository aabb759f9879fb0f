r"""XLA's CPU backend: small while loops as one kernel each (a process setting, made before jax starts).

XLA's CPU runtime executes a compiled program as a sequence of kernels ("thunks"), one per fused
operation, at a fixed cost of a few tenths of a microsecond each. The solver's iteration is a while loop
of ~50-60 fused operations per step (an unrolled 7 x 7 masked Cholesky, its substitutions, the
multipliers, the ratio test and the certificate), run on one problem or on a chunk of 256 (`qpjax.solver`):
there the kernels' fixed cost is a large part of the time. XLA's CPU compiler emits a while loop whose
iteration touches fewer bytes than the extra backend option ``xla_cpu_small_while_loop_byte_threshold``
(1 KiB by default in jax 0.11) as ONE kernel, which removes that cost. The option is read from
``XLA_FLAGS`` when jax starts its CPU backend, for every program of the process; `jax.jit`'s
``compiler_options`` do not take it (a map-valued option).

`small_loop_kernels` sets it in ``os.environ["XLA_FLAGS"]``: call it before the first jax computation of
the process (`experiments.bench_solver`'s ``--xla-small-loops BYTES`` does). It is a trade, measured with jax
0.11.2 (docs/bench_solver.md, "One kernel per small loop"): at `DEFAULT_THRESHOLD` the vmapped solver at
B = 16,384 float64 ran at 1.2-1.4x the problems/s on the 2-core CPU and 1.1-1.2x on a 16-core host, with the
same answers bit for bit, and the default sweep's episodes at 1.2x; but the compile of a large program can
grow several-fold (each hoisted loop is one LLVM function; the test suite under the flag took 15.6 min against
10.4), so it pays for long runs of few programs, not for many short ones, and it is not set by default. A
one-robot control step needs far less (`qpjax.compile_control`'s one-kernel step: 65,536 bytes).
"""

from __future__ import annotations

import os

from qpjax.errors import QpjaxError

DEFAULT_THRESHOLD = 16 << 20  # bytes touched per iteration: 16 MiB
_KEY = "xla_cpu_small_while_loop_byte_threshold"
_OPT = "--xla_backend_extra_options="


def backends_started() -> bool:
  """Whether jax has started its backends (XLA has read XLA_FLAGS: a change to it no longer applies)."""
  try:
    from jax._src import xla_bridge
    return bool(xla_bridge.backends_are_initialized())
  except (ImportError, AttributeError):  # no jax, or another jax: assume not started
    return False


def threshold_in(flags: str) -> int | None:
  """The small-loop threshold an XLA_FLAGS string sets (None: not set)."""
  for tok in flags.split():
    if tok.startswith(_OPT):
      for entry in tok[len(_OPT):].split(","):
        key, sep, value = entry.partition("=")
        if sep and key == _KEY:
          try:
            return int(value)
          except ValueError:
            return None
  return None


def with_threshold(flags: str, threshold: int | None) -> str:
  """The XLA_FLAGS string `flags` with the small-loop threshold set to `threshold` bytes (None: removed);
  other flags and other extra backend options are kept as they are."""
  toks, extra = [], []
  for tok in flags.split():
    if tok.startswith(_OPT):
      extra += [e for e in tok[len(_OPT):].split(",") if e and e.partition("=")[0] != _KEY]
    else:
      toks.append(tok)
  if threshold is not None:
    extra.append(f"{_KEY}={int(threshold)}")
  if extra:
    toks.append(_OPT + ",".join(extra))
  return " ".join(toks)


def small_loop_kernels(threshold: int | None = DEFAULT_THRESHOLD, *, override: bool = False) -> bool:
  """Ask XLA's CPU backend to emit each while loop whose iteration touches fewer than `threshold` bytes
  as one kernel (module docstring), through ``os.environ["XLA_FLAGS"]``.

  Call it before the process's first jax computation (importing jax and defining jitted functions is
  fine). GPU programs are unaffected.

  Args:
    threshold: bytes per iteration (default `DEFAULT_THRESHOLD`, 16 MiB); None removes the setting
      (XLA's own default).
    override: replace a threshold that XLA_FLAGS already sets (by default a user's setting stays).

  Returns:
    Whether XLA will use `threshold`: False when jax has started its backends already (XLA_FLAGS is then
    left unchanged: it is read once), or when XLA_FLAGS sets another threshold and `override` is False.
  """
  if threshold is not None and (not isinstance(threshold, int) or isinstance(threshold, bool) or threshold < 0):
    raise QpjaxError(f"small_loop_kernels: threshold must be a non-negative int (bytes) or None, got {threshold!r}")
  flags = os.environ.get("XLA_FLAGS", "")
  current = threshold_in(flags)
  if current == threshold:  # already so (set before jax started, as far as this process can tell)
    return True
  if backends_started() or (current is not None and not override):
    return False
  new = with_threshold(flags, threshold)
  if new:
    os.environ["XLA_FLAGS"] = new
  else:
    os.environ.pop("XLA_FLAGS", None)
  return True
