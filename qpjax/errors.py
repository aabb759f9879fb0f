"""Exceptions raised by qpjax at construction time (never inside jit)."""


class QpjaxError(ValueError):
  """Root of qpjax's errors. A ValueError, so callers may catch either."""
