import os
import tempfile

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache():
  """One persistent XLA compilation cache per pytest run, so that a program compiled by one test file is
  not compiled again by another (identical programs hit the cache). QPJAX_TEST_CACHE names a folder to keep
  it across runs."""
  keep = os.environ.get("QPJAX_TEST_CACHE")
  tmp = None if keep else tempfile.TemporaryDirectory(prefix="qpjax-xla-")
  jax.config.update("jax_compilation_cache_dir", keep or tmp.name)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  yield
  if tmp is not None:
    tmp.cleanup()
