r"""Field-of-view rows: keep the tracked points inside the image (issue #19, item 2).

With the "image" interface the task matrix is the feature Jacobian, A = L_s V J = ds/dq (`envs.ibvs.task`),
so to first order the features after one control period are s + h A qd_exec, where the executed velocity
over the period is qd_exec = qd with a plant that holds the command and (qd_prev + qd) / 2 with one that
ramps to it (the default kinematic plant, SPEC section 2). The rows keep every coordinate inside the image
shrunk by a margin, c = W/2 - margin for u and H/2 - margin for v (pixel coordinates from the principal
point, `qpjax.servo.project`), as a velocity damper (the form NEO uses for distances): a feature closes at
most a fraction r = min(1, gain h) of its distance to the margin per period, so it approaches the margin
geometrically (time constant 1 / gain, long against the period so that the acceleration limits can follow)
and never crosses it in the first-order model, and one already beyond it (a negative distance) is pulled
back at that rate. With both integrations (the safe choice when the plant is not known) that is 4m rows:

.. math::
   h A \dot q \le r (c - s), \quad -h A \dot q \le r (c + s), \quad
   \tfrac h2 A \dot q \le r (c - s) - \tfrac h2 A \dot q_{prev}, \quad
   -\tfrac h2 A \dot q \le r (c + s) + \tfrac h2 A \dot q_{prev}.

`qpjax.qp_control(..., G=G, g=g)` solves the box problem with these rows (`qpjax.solve_lsq`): away from the
image border the rows are inactive and the answer is the box-only QP's; a feature about to leave is slowed
down at the margin. The box always wins: where the rows cannot all hold inside the joint box (a feature
moving out faster than the acceleration limits can stop, a joint at its limit) the elastic rule of
`qpjax.solve_lsq` minimises their violation first.

What it does not guarantee: the prediction is first order and uses the controller's estimates (depths,
focal length in L_s; measured, possibly noisy or one period old features s), so the margin has to cover the
noise, a period of feature motion and the one-period curvature; a servo lag beyond the ramp is not modelled.

    rows_model = fov_model(margin=16.0, gain=5.0)
    run_episode(scene, controller, ep, T=T, rows_model=rows_model)   # controller takes G=, g=
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import ibvs
from qpjax.errors import QpjaxError

DEFAULT_MARGIN = 16.0  # [px] inside the image border
DEFAULT_GAIN = 5.0  # [1/s] damper gain: a feature approaches the margin at most at gain x its distance
INTEGRATIONS = ("hold", "ramp", "both")  # the executed velocity the rows assume (module docstring)
# Named rows models (the sweep's controller specs, e.g. "qp@fov"; QP controller only)
ROWS_MODELS = {"fov": dict(margin=DEFAULT_MARGIN, gain=DEFAULT_GAIN, integration="both")}


def _check_options(margin: float, gain: float, integration: str) -> None:
  """The options alone (`fov_model`): margin >= 0, gain > 0 (finite), a known integration."""
  if not np.isfinite(margin) or margin < 0:
    raise QpjaxError(f"field-of-view margin must be finite and >= 0 px, got {margin!r}")
  if not np.isfinite(gain) or gain <= 0:
    raise QpjaxError(f"field-of-view gain must be positive and finite [1/s], got {gain!r}")
  if integration not in INTEGRATIONS:
    raise QpjaxError(f"field-of-view integration must be one of {INTEGRATIONS}, got {integration!r}")


def _check_scene(scene: ibvs.IbvsScene, margin: float) -> None:
  """The options against a scene (`fov_rows`): the "image" interface, a margin below half the image."""
  if scene.interface != "image":
    raise QpjaxError(f"field-of-view rows need the scene's 'image' interface (A = ds/dq), got {scene.interface!r}")
  if margin >= 0.5 * min(scene.width, scene.height):
    raise QpjaxError(f"field-of-view margin must be in [0, {0.5 * min(scene.width, scene.height)}) px, got "
                     f"{margin!r}")


def fov_rows(scene: ibvs.IbvsScene, s: jax.Array, A: jax.Array, h, qd_prev=None, margin: float = DEFAULT_MARGIN,
             gain: float = DEFAULT_GAIN, integration: str = "both"):
  """The rows (G, g) of the module docstring for features s (m,) [px], A = ds/dq (m, n), the period h [s]
  and the previous command qd_prev (n,) (needed unless integration = "hold"): (2m, n) and (2m,) for "hold"
  or "ramp", (4m, n) and (4m,) for "both".

  Raises:
    QpjaxError: a scene without the "image" interface, a margin outside [0, min(W, H) / 2), a gain <= 0, an
      unknown integration, a missing qd_prev.
  """
  margin, gain = float(margin), float(gain)
  _check_options(margin, gain, integration)
  _check_scene(scene, margin)
  if qd_prev is None and integration != "hold":
    raise QpjaxError(f"field-of-view rows with integration {integration!r} need qd_prev")
  k = s.shape[-1] // 2
  c = jnp.tile(jnp.asarray([0.5 * scene.width - margin, 0.5 * scene.height - margin], s.dtype), k)
  h = jnp.asarray(h, A.dtype)
  r = jnp.minimum(gain * h, 1.0)
  G, g = [], []
  if integration in ("hold", "both"):
    G += [h * A, -h * A]
    g += [r * (c - s), r * (c + s)]
  if integration in ("ramp", "both"):
    ds_prev = 0.5 * h * (A @ jnp.asarray(qd_prev, A.dtype))
    G += [0.5 * h * A, -0.5 * h * A]
    g += [r * (c - s) - ds_prev, r * (c + s) + ds_prev]
  return jnp.concatenate(G), jnp.concatenate(g)


def fov_model(margin: float = DEFAULT_MARGIN, gain: float = DEFAULT_GAIN, integration: str = "both"):
  """A `envs.runner.run_episode` ``rows_model``: `(scene, obs, s_used, A, h, qd_prev) -> fov_rows(scene, s_used,
  A, h, qd_prev, ...)` with these options (the rows use the measured features, not the observation). Checked
  here and again against each scene's image size."""
  margin, gain = float(margin), float(gain)
  _check_options(margin, gain, integration)
  return lambda scene, obs, s, A, h, qd_prev: fov_rows(scene, s, A, h, qd_prev, margin, gain, integration)


def make_rows_model(name: str):
  """The named rows model of `ROWS_MODELS`."""
  if name not in ROWS_MODELS:
    raise QpjaxError(f"unknown rows model {name!r}; known: {sorted(ROWS_MODELS)}")
  return fov_model(**ROWS_MODELS[name])
