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

Robust rows (keyword options of `fov_rows` / `fov_model`; the named model "fovr"). In the default sweep the
rows above still let features out (issue #19; docs/rows.md) because the controller's model is wrong, not the
rows' algebra: with true accelerations below the estimates the plant lags the command (traced: |qd_real -
qd_cmd| up to 3.8 rad/s, the command moving a feature inward by 15 px a period while it moves out by 5), and
with a depth error the predicted feature velocity is wrong even where the plant tracks (predicted 1.5 px a
period, 5.7 with the true depths, 7.3 moved). Every hypothesis below is one more bound on the same
commanded feature velocity v_k = (A qd)_k or on A's translational part, so rows of one A are all parallel
to +-A_k and are merged into two per coordinate with the tightest bound (the same feasible set as the
separate rows; 2m rows instead of "both"'s 4m, also with ``merge=True`` alone):

* ``depth`` = e > 0: A = A_t + A_r with A_r = L_r(s, f) V J the rotational (depth-free) columns of the
  interaction matrix (the scene's nominal f; needs the observation's kinematics) and A_t the translational
  part, proportional to 1 / Z_est. The true Jacobian is kappa A_t + A_r with kappa = Z_est / Z in
  [1/(1+e), 1+e]; the rows are affine in kappa, so holding them at both ends holds them for every depth
  error in between (4m rows: 2m per end).
* ``slow`` < 1, ``zone`` [px]: near the border the command may change by at most phi h a per period
  (a = the scene robot's data-sheet accelerations, the controller's estimates in the sweep), phi = slow +
  (1 - slow) min(1, d / zone), d the smallest distance of any coordinate to the margin: 2n joint rows
  -h phi a_max <= qd - qd_prev <= ... With slow below the smallest true / estimated acceleration ratio the
  plant executes every such command, and a lag built up outside the zone shrinks every period, so the
  one-period prediction of the rows is about what the plant does where it matters.
* ``latency``: the features may be one period old; the rows also hold for s + h A qd_prev (the previous
  command's motion since the measurement).
* ``rho_min`` < 1: the executed velocity qd_prev + rho (qd - qd_prev) for rho in [rho_min, 1] (an
  acceleration-limited plant reaching only part of the step); the displacement is affine in rho, so rows at
  both ends hold for every rho between.
* ``brake`` = b > 0: the braking-distance bound of SPEC section 2 in image space,
  v_k <= P(c - s_k) and -v_k <= P(c + s_k) with `qpjax.bounds.position_speed` and the image deceleration
  b sum_j |A_kj| min(a_max_j, -a_min_j).

Measured on the sweep's default episodes (docs/rows.md, "Robust rows in the sweep"): ``depth`` and ``slow``
remove the out-of-image episodes, ``rho_min``, ``brake`` and ``latency`` alone do not (the plant's lag is
outside [qd_prev, qd] and the rows are not what binds).

    rows_model = fov_model(margin=16.0, gain=5.0)
    run_episode(scene, controller, ep, T=T, rows_model=rows_model)   # controller takes G=, g=
    robust = make_rows_model("fovr")   # fov_model(depth=0.5, slow=0.4, zone=150.0, latency=True)
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs import ibvs
from qpjax import bounds, servo
from qpjax.errors import QpjaxError

DEFAULT_MARGIN = 16.0  # [px] inside the image border
DEFAULT_GAIN = 5.0  # [1/s] damper gain: a feature approaches the margin at most at gain x its distance
INTEGRATIONS = ("hold", "ramp", "both")  # the executed velocity the rows assume (module docstring)
# Named rows models (the sweep's controller specs, e.g. "qp@fov"; QP controller only). "fovr": the robust rows
# (module docstring) for the sweep's uncertainty: depth_scale in [1/1.5, 1.5] (depth=0.5), true / estimated
# accelerations >= 0.5 (slow=0.4 below it), one period of latency; zone=150 px chosen on seed 0 among 60-200.
ROWS_MODELS = {"fov": dict(margin=DEFAULT_MARGIN, gain=DEFAULT_GAIN, integration="both"),
               "fovr": dict(margin=DEFAULT_MARGIN, gain=DEFAULT_GAIN, integration="both", depth=0.5, slow=0.4,
                            zone=150.0, latency=True)}


def _check_options(margin: float, gain: float, integration: str, rho_min: float = 1.0, latency: bool = False,
                   brake: float = 0.0, slow: float = 1.0, zone: float = 0.0, depth: float = 0.0) -> None:
  """The options alone (`fov_model`): margin >= 0, gain > 0 (finite), a known integration; the robust options
  rho_min in (0, 1], latency a bool, brake >= 0, slow in (0, 1], zone >= 0 (> 0 with slow < 1), depth >= 0."""
  if not np.isfinite(margin) or margin < 0:
    raise QpjaxError(f"field-of-view margin must be finite and >= 0 px, got {margin!r}")
  if not np.isfinite(gain) or gain <= 0:
    raise QpjaxError(f"field-of-view gain must be positive and finite [1/s], got {gain!r}")
  if integration not in INTEGRATIONS:
    raise QpjaxError(f"field-of-view integration must be one of {INTEGRATIONS}, got {integration!r}")
  if not np.isfinite(rho_min) or not 0 < rho_min <= 1:
    raise QpjaxError(f"field-of-view rho_min must be in (0, 1], got {rho_min!r}")
  if not isinstance(latency, (bool, np.bool_)):
    raise QpjaxError(f"field-of-view latency must be a bool, got {latency!r}")
  if not np.isfinite(brake) or brake < 0:
    raise QpjaxError(f"field-of-view brake must be finite and >= 0 (0 = off), got {brake!r}")
  if not np.isfinite(slow) or not 0 < slow <= 1:
    raise QpjaxError(f"field-of-view slow must be in (0, 1] (1 = off), got {slow!r}")
  if not np.isfinite(zone) or zone < 0 or (slow < 1 and zone <= 0):
    raise QpjaxError(f"field-of-view zone must be finite and >= 0 px (> 0 with slow < 1), got {zone!r}")
  if not np.isfinite(depth) or depth < 0:
    raise QpjaxError(f"field-of-view depth must be finite and >= 0 (0 = off), got {depth!r}")


def _num(name: str, x) -> float:
  """A numeric option as a float (`QpjaxError` if it is not a number)."""
  try:
    return float(x)
  except (TypeError, ValueError):
    raise QpjaxError(f"field-of-view {name} must be a number, got {x!r}") from None


def _check_scene(scene: ibvs.IbvsScene, margin: float) -> None:
  """The options against a scene (`fov_rows`): the "image" interface, a margin below half the image."""
  if scene.interface != "image":
    raise QpjaxError(f"field-of-view rows need the scene's 'image' interface (A = ds/dq), got {scene.interface!r}")
  if margin >= 0.5 * min(scene.width, scene.height):
    raise QpjaxError(f"field-of-view margin must be in [0, {0.5 * min(scene.width, scene.height)}) px, got "
                     f"{margin!r}")


def fov_rows(scene: ibvs.IbvsScene, s: jax.Array, A: jax.Array, h, qd_prev=None, margin: float = DEFAULT_MARGIN,
             gain: float = DEFAULT_GAIN, integration: str = "both", *, rho_min: float = 1.0, latency: bool = False,
             brake: float = 0.0, slow: float = 1.0, zone: float = 0.0, depth: float = 0.0, obs=None,
             merge: bool = False):
  """The rows (G, g) of the module docstring for features s (m,) [px], A = ds/dq (m, n), the period h [s]
  and the previous command qd_prev (n,) (needed unless integration = "hold"): (2m, n) and (2m,) for "hold"
  or "ramp", (4m, n) and (4m,) for "both".

  With any of the robust options (section "Robust rows" of the module docstring) or ``merge``, the rows of
  every hypothesis, all parallel to +-A_k, are merged into 2m rows h A qd <= h U, -h A qd <= -h L with the
  tightest bounds (the same feasible set as the separate rows); ``depth > 0`` writes them for the two end
  Jacobians (4m rows; needs ``obs``, the `ibvs.Observation` whose kinematics A was built from) and
  ``slow < 1`` appends 2n joint rows on qd - qd_prev. Keyword options: rho_min (0, 1], latency (bool),
  brake >= 0, slow (0, 1] with zone > 0 [px], depth >= 0, merge (bool); the defaults are the rows above.

  Raises:
    QpjaxError: a scene without the "image" interface, a margin outside [0, min(W, H) / 2), a gain <= 0, an
      unknown integration, bad robust options (`_check_options`), a missing qd_prev.
  """
  margin, gain, rho_min, brake, slow, zone, depth = (_num(n, x) for n, x in zip(
      ("margin", "gain", "rho_min", "brake", "slow", "zone", "depth"), (margin, gain, rho_min, brake, slow, zone, depth)))
  _check_options(margin, gain, integration, rho_min, latency, brake, slow, zone, depth)
  _check_scene(scene, margin)
  robust = rho_min < 1 or latency or brake > 0 or slow < 1 or depth > 0
  if qd_prev is None and (integration != "hold" or robust):
    raise QpjaxError(f"field-of-view rows with integration {integration!r} or robust options need qd_prev")
  if not isinstance(merge, (bool, np.bool_)):
    raise QpjaxError(f"field-of-view merge must be a bool, got {merge!r}")
  if depth > 0 and obs is None:
    raise QpjaxError("field-of-view rows with a depth uncertainty need the observation obs (its kinematics)")
  k = s.shape[-1] // 2
  c = jnp.tile(jnp.asarray([0.5 * scene.width - margin, 0.5 * scene.height - margin], s.dtype), k)
  h = jnp.asarray(h, A.dtype)
  r = jnp.minimum(gain * h, 1.0)
  if robust or merge:
    return _robust_rows(scene, s, A, h, jnp.asarray(qd_prev, A.dtype) if qd_prev is not None else None, c, r,
                        integration, rho_min, bool(latency), brake, slow, zone, depth, obs)
  G, g = [], []
  if integration in ("hold", "both"):
    G += [h * A, -h * A]
    g += [r * (c - s), r * (c + s)]
  if integration in ("ramp", "both"):
    ds_prev = 0.5 * h * (A @ jnp.asarray(qd_prev, A.dtype))
    G += [0.5 * h * A, -0.5 * h * A]
    g += [r * (c - s) - ds_prev, r * (c + s) + ds_prev]
  return jnp.concatenate(G), jnp.concatenate(g)


def _accel_estimates(scene: ibvs.IbvsScene, dtype):
  """(a_max, a_min) (n,) of the scene robot's data-sheet limits, the controller's estimates in the sweep."""
  lim = scene.robot.limits
  n = scene.robot.n
  return (jnp.broadcast_to(jnp.asarray(lim.a_max, dtype), (n,)), jnp.broadcast_to(jnp.asarray(lim.a_min, dtype), (n,)))


def _depth_split(scene, obs, s, A):
  """(A_t, A_r): A = A_t + A_r, A_r = L_r(s, f) V J the rotational columns of the interaction matrix (no depth;
  the scene's nominal focal length f), A_t the translational part, proportional to 1 / Z_est."""
  k = obs.kin
  L = servo.stacked_interaction(s.reshape(-1, 2), jnp.ones(s.shape[-1] // 2, s.dtype), scene.f)
  L_r = L.at[:, :3].set(0.0)
  A_r = L_r @ servo.twist_transform(k.cam_rot, k.cam_pos - k.pos) @ k.jac
  return A - A_r, A_r


def _robust_rows(scene, s, A, h, qd_prev, c, r, integration, rho_min, latency, brake, slow, zone, depth, obs):
  """The merged rows of `fov_rows` (module docstring, "Robust rows")."""
  if depth > 0:
    A_t, A_r = _depth_split(scene, obs, s, A)
    jacs = [kappa * A_t + A_r for kappa in (1.0 / (1.0 + depth), 1.0 + depth)]
  else:
    jacs = [A]
  ends = [1.0] + ([rho_min] if rho_min < 1 else [])  # the blend qd_exec = qd_prev + rho (qd - qd_prev)
  kinds = {"hold": ("hold",), "ramp": ("ramp",), "both": ("hold", "ramp")}[integration]
  G, g, dists = [], [], []
  for Ak in jacs:
    w = None if qd_prev is None else Ak @ qd_prev  # the previous command's feature velocity [px/s]
    starts = [s] + ([s + h * w] if latency else [])  # the features now: as measured, or one period later
    up, lo = [], []
    for s0 in starts:
      dists.append(jnp.min(jnp.minimum(c - s0, c + s0)))
      for kind in kinds:
        for rho in ends:
          # displacement over the period: h (alpha qd + beta qd_prev) A
          alpha, beta = (rho, 1.0 - rho) if kind == "hold" else (0.5 * rho, 1.0 - 0.5 * rho)
          shift = 0.0 if beta == 0.0 else beta * h * w
          up.append((r * (c - s0) - shift) / (alpha * h))
          lo.append(-(r * (c + s0) + shift) / (alpha * h))
      if brake > 0:
        a_max, a_min = _accel_estimates(scene, A.dtype)
        decel = brake * (jnp.abs(Ak) @ jnp.minimum(a_max, -a_min))  # (m,) [px/s^2]
        up.append(bounds.position_speed(c - s0, decel, h))
        lo.append(-bounds.position_speed(c + s0, decel, h))
    G += [h * Ak, -h * Ak]
    g += [h * functools.reduce(jnp.minimum, up), -h * functools.reduce(jnp.maximum, lo)]
  if slow < 1:
    phi = slow + (1.0 - slow) * jnp.clip(functools.reduce(jnp.minimum, dists) / zone, 0.0, 1.0)
    a_max, a_min = _accel_estimates(scene, A.dtype)
    eye = jnp.eye(A.shape[-1], dtype=A.dtype)
    G += [eye, -eye]
    g += [qd_prev + h * phi * a_max, -(qd_prev + h * phi * a_min)]
  return jnp.concatenate(G), jnp.concatenate(g)


ROBUST_KEYS = ("rho_min", "latency", "brake", "slow", "zone", "depth", "merge")


def fov_model(margin: float = DEFAULT_MARGIN, gain: float = DEFAULT_GAIN, integration: str = "both", **robust):
  """A `envs.runner.run_episode` ``rows_model``: `(scene, obs, s_used, A, h, qd_prev) -> fov_rows(scene, s_used,
  A, h, qd_prev, ...)` with these options (the rows use the measured features, not the observation's; the
  ``depth`` option uses its kinematics for A's rotational part; the robust options ``rho_min``, ``latency``,
  ``brake``, ``slow``, ``zone``, ``depth``, ``merge`` as `fov_rows`). Checked here and again against each
  scene's image size."""
  margin, gain = _num("margin", margin), _num("gain", gain)
  bad = sorted(set(robust) - set(ROBUST_KEYS))
  if bad:
    raise QpjaxError(f"fov_model: unknown options {bad}; known: margin, gain, integration, {', '.join(ROBUST_KEYS)}")
  if not isinstance(robust.get("merge", False), (bool, np.bool_)):
    raise QpjaxError(f"field-of-view merge must be a bool, got {robust['merge']!r}")
  opts = {kk: v for kk, v in robust.items() if kk != "merge"}
  _check_options(margin, gain, integration, **{kk: (_num(kk, v) if kk != "latency" else v) for kk, v in opts.items()})
  return lambda scene, obs, s, A, h, qd_prev: fov_rows(scene, s, A, h, qd_prev, margin, gain, integration, obs=obs,
                                                       **robust)


def make_rows_model(name: str):
  """The named rows model of `ROWS_MODELS`."""
  if name not in ROWS_MODELS:
    raise QpjaxError(f"unknown rows model {name!r}; known: {sorted(ROWS_MODELS)}")
  return fov_model(**ROWS_MODELS[name])
