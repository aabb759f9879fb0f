import os
import shutil
import tempfile

import jax
import pytest

from qpjax import xla_cpu

jax.config.update("jax_enable_x64", True)
# The suite's programs compile with XLA's legacy fusion emitters, in ~0.6-0.8x the time: the same programs and the
# same numbers (tests/test_realtime.py::test_legacy_fusion_emitters_give_the_same_numbers checks them against
# XLA's default emitters in a fresh process), slower to run (`qpjax.xla_cpu`). Set here, before jax starts its
# backend, so that pytest-xdist's workers and the tests' subprocesses inherit it; QPJAX_TEST_XLA_EMITTERS=default
# runs the suite with XLA's default emitters.
if os.environ.get("QPJAX_TEST_XLA_EMITTERS", "legacy") != "default":
  xla_cpu.legacy_fusion_emitters()


def pytest_configure(config):
  """One compilation-cache folder per pytest run, made by the controlling process (pytest-xdist's workers inherit
  its name through the environment, so they share it) and removed when the run ends."""
  if os.environ.get("PYTEST_XDIST_WORKER") is None and not os.environ.get("QPJAX_TEST_CACHE"):
    config._qpjax_cache = tempfile.mkdtemp(prefix="qpjax-xla-")
    os.environ["QPJAX_TEST_CACHE_RUN"] = config._qpjax_cache


def pytest_unconfigure(config):
  path = getattr(config, "_qpjax_cache", None)
  if path is not None:
    shutil.rmtree(path, ignore_errors=True)
    os.environ.pop("QPJAX_TEST_CACHE_RUN", None)


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache():
  """The persistent XLA compilation cache of this pytest run (`pytest_configure`), so that a program compiled by
  one test file, in any worker, is not compiled again by another (identical programs hit the cache).
  QPJAX_TEST_CACHE names a folder to keep it across runs."""
  path = os.environ.get("QPJAX_TEST_CACHE") or os.environ.get("QPJAX_TEST_CACHE_RUN")
  tmp = None if path else tempfile.TemporaryDirectory(prefix="qpjax-xla-")
  jax.config.update("jax_compilation_cache_dir", path or tmp.name)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  yield
  if tmp is not None:
    tmp.cleanup()


def compile_in_threads(jobs: dict, workers: int | None = None) -> dict:
  """{name: (jitted function, args tuple)} -> {name: compiled executable}: `fn.lower(*args).compile()` of
  every job in a thread pool (XLA's compile releases the GIL, so the 2-core CPU compiles two programs at
  once instead of one after the other; tracing still takes turns). The same programs as calling the jitted
  functions, each compiled once; tests call the executables."""
  import concurrent.futures
  n = workers or min(len(jobs), max(2, os.cpu_count() or 2), 4)
  with concurrent.futures.ThreadPoolExecutor(max(1, n)) as pool:
    futs = {k: pool.submit(lambda f, a: f.lower(*a).compile(), f, a) for k, (f, a) in jobs.items()}
    return {k: f.result() for k, f in futs.items()}


@pytest.fixture(scope="session")
def compile_parallel():
  """`compile_in_threads` for the tests' module fixtures."""
  return compile_in_threads
