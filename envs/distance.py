r"""Collision-distance rows: keep the arm's links off obstacles and itself (issue #19, item 3).

The sibling of `envs.fov`: at every control period a rows model turns signed distances d_k(q) of chosen
geometry pairs and their Jacobians D_k = dd_k/dq (1 x n) into inequality rows G qd <= g for
`qpjax.qp_control(..., G=, g=)`. For a pair closer than the influence distance d_i the velocity damper of NEO
(Haviland & Corke 2021) bounds the approach speed,

.. math::
   \dot d = D \dot q_{exec} \ \ge\ -\xi\, \frac{d - d_s}{d_i - d_s}
   \quad\Longleftrightarrow\quad -D \dot q_{exec} \le \xi\, \frac{d - d_s}{d_i - d_s},

so a pair approaches the stopping distance d_s at most geometrically and one already inside d_s is pushed
out at that rate. The gain is capped per period like `envs.fov`'s, xi_h = min(xi, (d_i - d_s) / h): in one
period a pair closes at most its distance to d_s in the first-order model. As in `envs.fov` the executed
velocity over the period is qd (a plant that holds the command) or (qd_prev + qd) / 2 (one that ramps to it,
the default kinematic plant); "both" writes both rows per pair. Pairs at d >= d_i give g = +inf (the row is
off; static shapes). The box always wins (`qpjax.solve_lsq`'s elastic rule): rows that cannot hold inside
the joint box are relaxed minimally and flagged in ``info.relaxed``.

Geometry (`distance_geometry`, host side, from an `mujoco.MjModel`):

* links: the arm's own capsule and sphere geoms (cylinders as their enclosing capsule, so the distance is a
  lower bound there), a segment a-b (body frame) and a radius r each;
* obstacles: world geoms -- planes (n . x = c, free side n . x > c) and boxes (centre, rotation, half sizes);
* self pairs: link vs link (capsule vs capsule).

Distances (`distances`, jittable): the signed distance of a point x to the obstacle, minus the link radius,
minimised over the link's segment x(t) = a + t (b - a), t in [0, 1]. The signed distance of a convex set is
convex, so t -> sdf(x(t)) is convex and a fixed golden-section search (`GOLDEN_ITERS` steps, static) finds
its minimum t*; a plane's minimum is at an endpoint (closed form). With the separating normal n at the
closest point p* (the gradient of the obstacle's signed distance there) the row is, by the envelope theorem,

.. math::
   D = n^T J_p(p^*) \quad (\text{obstacle}), \qquad D = n^T (J_p^A(p_A) - J_p^B(p_B)) \quad (\text{self}),

with J_p(p) the translational Jacobian of the body point at p, J_p[:, j] = axis_j x (p - anchor_j) over the
joints ancestral to the link's body (`envs.robots.point_jacobian` on the MJX frames `envs.robots.Frames`).

The obstacle scene (`obstacle_spec`, `load_pa10_obstacles`): the PA10 MJCF plus a side table (a slab, top at
z = 0.40 m, on the -y side of the cube) and a wall (a box, its face at y = 0.25 m), world geoms with
contype = conaffinity = 0 (and the MJCF disables contacts anyway): the simulator never touches them, so
reverse-mode gradients through `mjx.step` stay valid; penetration is measured, not prevented.

    geom = distance_geometry(load_pa10_obstacles().mj_model)
    rows_model = distance_model(geom, d_s=0.02, d_i=0.30, xi=0.5)
    run_episode(scene, qpjax.qp_control, ep, T=T, rows_model=rows_model)
    run_episode(..., rows_model=runner.stack_rows(fov.fov_model(), rows_model))  # with the fov rows
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import multibody, robots
from qpjax.errors import QpjaxError
from qpjax.numerics import match_varying

# The obstacle scene (world frame [m]): name -> (centre, half sizes) of axis-aligned boxes.
TABLE = ((0.55, -0.50, 0.38), (0.45, 0.30, 0.02))  # a side table: x 0.10..1.00, y -0.80..-0.20, top z 0.40
WALL = ((0.45, 0.30, 0.50), (0.55, 0.05, 0.50))  # a wall: x -0.10..1.00, face y = 0.25, z 0..1.00
OBSTACLES = ("table", "wall")  # the default obstacle geoms of `distance_geometry`
DEFAULT_D_S, DEFAULT_D_I, DEFAULT_XI = 0.02, 0.30, 0.5  # [m], [m], [m/s] (docs/rows.md "Distance rows")
INTEGRATIONS = ("hold", "ramp", "both")
GOLDEN_ITERS = 40  # golden-section steps over t in [0, 1]: bracket 0.618^40 ~ 4e-9
_INVPHI = (np.sqrt(5.0) - 1.0) / 2.0
_LINK_TYPES = tuple(int(t) for t in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE,
                                     mujoco.mjtGeom.mjGEOM_CYLINDER))
# Named rows models (as `envs.fov.ROWS_MODELS`): the obstacle scene's geometry with the defaults.
ROWS_MODELS = {"dist": dict(d_s=DEFAULT_D_S, d_i=DEFAULT_D_I, xi=DEFAULT_XI, integration="both")}


def obstacle_spec(table=TABLE, wall=WALL) -> mujoco.MjSpec:
  """The PA10 spec (`envs.robots.pa10_mjspec`) with the geoms "table" and "wall" (boxes (centre, half sizes),
  None to leave one out) in the world body, contype = conaffinity = 0, group 3 (drawn, never in contact)."""
  spec = robots.pa10_mjspec()
  for name, box, rgba in (("table", table, (0.55, 0.4, 0.25, 1.0)), ("wall", wall, (0.7, 0.7, 0.75, 0.5))):
    if box is None:
      continue
    c, e = (np.asarray(x, float) for x in box)
    if c.shape != (3,) or e.shape != (3,) or not np.all(np.isfinite(c)) or not np.all(e > 0):
      raise QpjaxError(f"obstacle_spec: {name} must be (centre (3,), half sizes (3,) > 0), got {box!r}")
    g = spec.worldbody.add_geom()
    g.name, g.type, g.pos, g.size = name, mujoco.mjtGeom.mjGEOM_BOX, c, e
    g.contype, g.conaffinity, g.group, g.rgba = 0, 0, 3, np.asarray(rgba)
  return spec


def load_pa10_obstacles(table=TABLE, wall=WALL) -> robots.Robot:
  """The PA10 `Robot` of the obstacle scene (`obstacle_spec`); its kinematics and dynamics are the PA10's."""
  m = obstacle_spec(table, wall).compile()
  return robots.robot_from_model(m, name="pa10_obstacles", v_max=robots.PA10_V_MAX, a_max=robots.PA10_A_MAX)


class Geometry(NamedTuple):
  """The pairs of `distance_geometry` (NumPy constants, closed over by jitted code).

  Attributes:
    link_geom, link_body: (L,) geom and body ids of the link geoms; link_a, link_b: (L, 3) segment ends in
      the body frame [m]; link_r: (L,) radii [m].
    plane_link, plane_geom: (P,) pair link index / obstacle geom id; plane_n: (P, 3) unit normals; plane_c:
      (P,) offsets (n . x = c).
    box_link, box_geom: (Q,); box_c: (Q, 3) centres; box_R: (Q, 3, 3) world <- box; box_e: (Q, 3) half sizes.
    self_a, self_b: (S,) link indices of the self pairs.
    ancestral: (nbody, njnt) 1.0 where the joint moves the body.
  """

  link_geom: np.ndarray
  link_body: np.ndarray
  link_a: np.ndarray
  link_b: np.ndarray
  link_r: np.ndarray
  plane_link: np.ndarray
  plane_geom: np.ndarray
  plane_n: np.ndarray
  plane_c: np.ndarray
  box_link: np.ndarray
  box_geom: np.ndarray
  box_c: np.ndarray
  box_R: np.ndarray
  box_e: np.ndarray
  self_a: np.ndarray
  self_b: np.ndarray
  ancestral: np.ndarray

  @property
  def n_pairs(self) -> int:
    """Number of pairs p (planes, then boxes, then self pairs: the order of `distances`)."""
    return len(self.plane_link) + len(self.box_link) + len(self.self_a)

  def pair_geoms(self) -> list[tuple[int, int]]:
    """(geom1, geom2) ids of every pair in `distances` order (link geom first; for `mujoco.mj_geomDistance`)."""
    lg = self.link_geom
    return ([(int(lg[i]), int(g)) for i, g in zip(self.plane_link, self.plane_geom)]
            + [(int(lg[i]), int(g)) for i, g in zip(self.box_link, self.box_geom)]
            + [(int(lg[i]), int(lg[j])) for i, j in zip(self.self_a, self.self_b)])


def _geom_id(m: mujoco.MjModel, name) -> int:
  gid = name if isinstance(name, (int, np.integer)) else mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
  if not 0 <= gid < m.ngeom:
    raise QpjaxError(f"distance_geometry: no geom {name!r}")
  return int(gid)


def _link_segment(m: mujoco.MjModel, g: int):
  """Body-frame segment ends and radius of a capsule, sphere or cylinder (its enclosing capsule) geom."""
  t = int(m.geom_type[g])
  if t not in _LINK_TYPES:
    raise QpjaxError(f"distance_geometry: link geom {g} must be a capsule, sphere or cylinder, got type {t}")
  mat = np.zeros(9)
  mujoco.mju_quat2Mat(mat, m.geom_quat[g])
  half = 0.0 if t == int(mujoco.mjtGeom.mjGEOM_SPHERE) else float(m.geom_size[g, 1])
  axis = mat.reshape(3, 3)[:, 2]
  return m.geom_pos[g] - half * axis, m.geom_pos[g] + half * axis, float(m.geom_size[g, 0])


def default_links(m: mujoco.MjModel, skip: int = 2) -> tuple[int, ...]:
  """The capsule, sphere and cylinder geoms of the bodies that joints move, except those of the first `skip`
  of them (the PA10's link1 and link2, the shoulder: within 0.35 m of the base axis, near no obstacle here)."""
  moving = [b for b in range(1, m.nbody) if _has_joint_above(m, b)][skip:]
  return tuple(g for g in range(m.ngeom) if m.geom_bodyid[g] in moving and int(m.geom_type[g]) in _LINK_TYPES)


def _has_joint_above(m: mujoco.MjModel, b: int) -> bool:
  while b > 0:
    if m.body_jntnum[b] > 0:
      return True
    b = int(m.body_parentid[b])
  return False


def distance_geometry(m: mujoco.MjModel, obstacles=OBSTACLES, links=None, self_pairs=()) -> Geometry:
  """The pairs (every link geom x every obstacle, then the self pairs) of a model (host side).

  Args:
    m: the `mujoco.MjModel` (e.g. `load_pa10_obstacles().mj_model`).
    obstacles: names or ids of world geoms, planes or boxes.
    links: names or ids of link geoms (capsules, spheres, cylinders); default `default_links(m)`.
    self_pairs: ((link geom, link geom), ...) names or ids of self-collision pairs (capsule vs capsule).
      Pick links that are not neighbours in the chain (neighbours overlap at their joint: d < 0 always).

  Raises:
    QpjaxError: an unknown geom, an obstacle that is not a world plane or box, a link of another type, a
      self pair of geoms on one body.
  """
  links = default_links(m) if links is None else tuple(_geom_id(m, g) for g in links)
  pairs_self = [tuple(_geom_id(m, g) for g in p) for p in self_pairs]
  lg = list(dict.fromkeys(list(links) + [g for p in pairs_self for g in p]))
  seg = [_link_segment(m, g) for g in lg]
  planes, boxes = [], []
  for name in obstacles:
    g = _geom_id(m, name)
    if m.geom_bodyid[g] != 0:
      raise QpjaxError(f"distance_geometry: obstacle {name!r} must be a world geom")
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, m.geom_quat[g])
    R = mat.reshape(3, 3)
    if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_PLANE):
      planes += [(i, g, R[:, 2], float(R[:, 2] @ m.geom_pos[g])) for i in range(len(links))]
    elif int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_BOX):
      boxes += [(i, g, m.geom_pos[g].copy(), R, m.geom_size[g].copy()) for i in range(len(links))]
    else:
      raise QpjaxError(f"distance_geometry: obstacle {name!r} must be a plane or a box, got type {m.geom_type[g]}")
  for a, b in pairs_self:
    if m.geom_bodyid[a] == m.geom_bodyid[b]:
      raise QpjaxError(f"distance_geometry: self pair ({a}, {b}) is on one body")
  col = lambda rows, k, shape, dt=float: (np.array([r[k] for r in rows], dt) if rows else np.zeros(shape, dt))
  anc = multibody.body_masks(m)
  return Geometry(
      link_geom=np.array(lg, int), link_body=np.array([m.geom_bodyid[g] for g in lg], int),
      link_a=np.array([s[0] for s in seg]).reshape(-1, 3), link_b=np.array([s[1] for s in seg]).reshape(-1, 3),
      link_r=np.array([s[2] for s in seg]),
      plane_link=col(planes, 0, (0,), int), plane_geom=col(planes, 1, (0,), int),
      plane_n=col(planes, 2, (0, 3)), plane_c=col(planes, 3, (0,)),
      box_link=col(boxes, 0, (0,), int), box_geom=col(boxes, 1, (0,), int), box_c=col(boxes, 2, (0, 3)),
      box_R=col(boxes, 3, (0, 3, 3)), box_e=col(boxes, 4, (0, 3)),
      self_a=np.array([lg.index(a) for a, _ in pairs_self], int),
      self_b=np.array([lg.index(b) for _, b in pairs_self], int), ancestral=anc)


class Distances(NamedTuple):
  """`distances` of p pairs: d (p,) signed distance [m] (negative: penetration depth), D (p, n) = dd/dq,
  point (p, 3) the closest point on the (first) link's segment, normal (p, 3) the separating normal (from the
  obstacle / second link towards the first link)."""

  d: jax.Array
  D: jax.Array
  point: jax.Array
  normal: jax.Array


def _box_sdf(x, c, R, e):
  """Signed distance of points x (..., 3) to boxes (centre c, world <- box R, half sizes e) and its unit
  gradient (the outward normal at the nearest boundary point; inside, that of the nearest face)."""
  y = jnp.einsum("...ji,...j->...i", R, x - c)
  q = jnp.abs(y) - e
  out = jnp.maximum(q, 0.0)
  no = jnp.sqrt(jnp.sum(out * out, -1))
  sdf = no + jnp.minimum(jnp.max(q, -1), 0.0)
  sgn = jnp.where(y >= 0, 1.0, -1.0)
  n_out = sgn * out / jnp.maximum(no, 1e-300)[..., None]
  n_in = sgn * jax.nn.one_hot(jnp.argmax(q, -1), 3, dtype=x.dtype)
  n_loc = jnp.where((no > 0)[..., None], n_out, n_in)
  return sdf, jnp.einsum("...ij,...j->...i", R, n_loc)


def _segment_point(x, a, b):
  """Closest points on segments a-b (..., 3) to points x (..., 3)."""
  ab = b - a
  t = jnp.clip(jnp.sum((x - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
  return a + t[..., None] * ab


def _golden_min(f, shape, dtype):
  """t* in [0, 1] (shape) minimising the convex f(t) (vectorised), `GOLDEN_ITERS` golden-section steps."""
  def body(_, s):
    lo, hi = s
    t1, t2 = hi - _INVPHI * (hi - lo), lo + _INVPHI * (hi - lo)
    left = f(t1) <= f(t2)
    return jnp.where(left, lo, t1), jnp.where(left, t2, hi)
  ends = (jnp.zeros(shape, dtype), jnp.ones(shape, dtype))
  f0 = f(ends[0])  # typed as the data f reads (under jax.shard_map), so is the bracket
  lo, hi = jax.lax.fori_loop(0, GOLDEN_ITERS, body, match_varying(ends, f0))
  t = 0.5 * (lo + hi)
  # the ends exactly where they are the minimum (the search's bracket never reaches them)
  t = jnp.where(f0 <= f(t), ends[0], t)
  return jnp.where(f(ends[1]) < f(t), ends[1], t)


def _plane_pairs(geom: Geometry, pa, pb, r, jac, dt):
  """Capsule vs plane in closed form: the nearer segment end."""
  i, n, c = geom.plane_link, jnp.asarray(geom.plane_n, dt), jnp.asarray(geom.plane_c, dt)
  ha, hb = jnp.sum(n * pa[i], -1) - c, jnp.sum(n * pb[i], -1) - c
  p = jnp.where((ha <= hb)[:, None], pa[i], pb[i])
  return jnp.minimum(ha, hb) - r[i], jnp.einsum("ki,kij->kj", n, jac(i, p)), p, n


def _box_pairs(geom: Geometry, pa, pb, r, jac, dt):
  """Capsule vs box: the box's signed distance minimised along the segment (golden section)."""
  i = geom.box_link
  c, R, e = (jnp.asarray(x, dt) for x in (geom.box_c, geom.box_R, geom.box_e))
  seg = lambda t: pa[i] + t[:, None] * (pb[i] - pa[i])
  p = seg(_golden_min(lambda t: _box_sdf(seg(t), c, R, e)[0], (len(i),), dt))
  sdf, n = _box_sdf(p, c, R, e)
  return sdf - r[i], jnp.einsum("ki,kij->kj", n, jac(i, p)), p, n


def _self_pairs(geom: Geometry, pa, pb, r, jac, dt):
  """Capsule vs capsule: the distance to the second segment minimised along the first (golden section)."""
  a, b = geom.self_a, geom.self_b
  seg = lambda t: pa[a] + t[:, None] * (pb[a] - pa[a])
  gap = lambda x: x - _segment_point(x, pa[b], pb[b])
  p = seg(_golden_min(lambda t: jnp.linalg.norm(gap(seg(t)), axis=-1), (len(a),), dt))
  v = gap(p)
  nv = jnp.sqrt(jnp.sum(v * v, -1))
  n = v / jnp.maximum(nv, 1e-300)[:, None]
  D = jnp.einsum("ki,kij->kj", n, jac(a, p) - jac(b, p - v))
  return nv - r[a] - r[b], D, p, n


def distances(robot: robots.Robot, geom: Geometry, q: jax.Array) -> Distances:
  """Signed distances and their Jacobians of every pair of `geom` at q (n,) (jittable, vmappable; module
  docstring): `frame_distances` of `envs.robots.frames` at q.

  Raises:
    QpjaxError: a geometry without pairs.
  """
  return frame_distances(geom, robots.frames(robot, q))


def frame_distances(geom: Geometry, fr: robots.Frames) -> Distances:
  """`distances` from the body and joint frames at q (e.g. ``obs.kin.frames`` of an observation: the rows model
  reuses the kinematics the runner computed anyway). Order: plane pairs, box pairs, self pairs.

  Raises:
    QpjaxError: a geometry without pairs.
  """
  if geom.n_pairs == 0:
    raise QpjaxError("distances: the geometry has no pairs")
  dt = fr.xpos.dtype
  body = geom.link_body
  pa = fr.xpos[body] + jnp.einsum("kij,kj->ki", fr.xmat[body], jnp.asarray(geom.link_a, dt))
  pb = fr.xpos[body] + jnp.einsum("kij,kj->ki", fr.xmat[body], jnp.asarray(geom.link_b, dt))
  r = jnp.asarray(geom.link_r, dt)
  mask = jnp.asarray(geom.ancestral, dt)[body]
  jac = lambda links, p: robots.point_jacobian(fr, mask[links], p)
  parts = [f(geom, pa, pb, r, jac, dt) for f, k in ((_plane_pairs, geom.plane_link), (_box_pairs, geom.box_link),
                                                      (_self_pairs, geom.self_a)) if len(k)]
  return Distances(*(jnp.concatenate(x) for x in zip(*parts)))


def _check_options(d_s: float, d_i: float, xi: float, integration: str) -> None:
  if not np.isfinite(d_s) or d_s < 0:
    raise QpjaxError(f"distance rows: d_s (stopping distance) must be finite and >= 0 m, got {d_s!r}")
  if not np.isfinite(d_i) or d_i <= d_s:
    raise QpjaxError(f"distance rows: d_i (influence distance) must be finite and > d_s = {d_s!r} m, got {d_i!r}")
  if not np.isfinite(xi) or xi <= 0:
    raise QpjaxError(f"distance rows: xi (damper gain) must be positive and finite [m/s], got {xi!r}")
  if integration not in INTEGRATIONS:
    raise QpjaxError(f"distance rows: integration must be one of {INTEGRATIONS}, got {integration!r}")


def distance_rows(dist: Distances, h, qd_prev=None, d_s: float = DEFAULT_D_S, d_i: float = DEFAULT_D_I,
                  xi: float = DEFAULT_XI, integration: str = "both"):
  r"""The velocity-damper rows (G, g) of the module docstring for `Distances` of p pairs, the period h [s]
  and the previous command qd_prev (n,) (needed unless integration = "hold"): (p, n) and (p,) for "hold" or
  "ramp", (2p, n) and (2p,) for "both" (hold rows first). Rows of pairs at d >= d_i have g = +inf.

  hold: -D qd <= xi_h (d - d_s) / (d_i - d_s); ramp: -D qd <= 2 xi_h (d - d_s) / (d_i - d_s) + D qd_prev,
  xi_h = min(xi, (d_i - d_s) / h).

  Raises:
    QpjaxError: d_s < 0, d_i <= d_s, xi <= 0, an unknown integration, a missing qd_prev.
  """
  d_s, d_i, xi = float(d_s), float(d_i), float(xi)
  _check_options(d_s, d_i, xi, integration)
  if qd_prev is None and integration != "hold":
    raise QpjaxError(f"distance rows with integration {integration!r} need qd_prev")
  D, d = dist.D, dist.d
  h = jnp.asarray(h, D.dtype)
  rate = jnp.minimum(xi, (d_i - d_s) / h) * (d - d_s) / (d_i - d_s)
  near = d < d_i
  G, g = [], []
  if integration in ("hold", "both"):
    G.append(-D)
    g.append(jnp.where(near, rate, jnp.inf))
  if integration in ("ramp", "both"):
    G.append(-D)
    g.append(jnp.where(near, 2.0 * rate + D @ jnp.asarray(qd_prev, D.dtype), jnp.inf))
  return jnp.concatenate(G), jnp.concatenate(g)


def distance_model(geom: Geometry, d_s: float = DEFAULT_D_S, d_i: float = DEFAULT_D_I, xi: float = DEFAULT_XI,
                   integration: str = "both"):
  """A `envs.runner.run_episode` ``rows_model``: `(scene, obs, s_used, A, h, qd_prev) ->
  distance_rows(frame_distances(geom, obs.kin.frames), h, qd_prev, ...)`, the distances at the period's start
  from the observation's kinematics (its robot must be the model that `geom` was built from, or one with the
  same bodies).

  Raises:
    QpjaxError: bad options (`distance_rows`), a geometry without pairs.
  """
  d_s, d_i, xi = float(d_s), float(d_i), float(xi)
  _check_options(d_s, d_i, xi, integration)
  if geom.n_pairs == 0:
    raise QpjaxError("distance_model: the geometry has no pairs")

  def rows(scene, obs, s_used, A, h, qd_prev):
    del scene, s_used, A
    if obs.kin.frames is None:
      raise QpjaxError("distance_model: the observation's kinematics carry no frames (envs.robots.kinematics "
                       "gives them)")
    return distance_rows(frame_distances(geom, obs.kin.frames), h, qd_prev, d_s, d_i, xi, integration)
  return rows


def clearance_model(geom: Geometry | None = None):
  """A `envs.runner.run_episode` ``clearance_model``: `obs -> d (p,)`, the signed distances of `geom`'s pairs
  (default: the obstacle scene's, `distance_geometry(load_pa10_obstacles().mj_model)`) from the observation's
  body frames, so `Metrics.clearance` is the run's closest approach [m] (< 0: penetration).

  Raises:
    QpjaxError: a geometry without pairs.
  """
  geom = distance_geometry(load_pa10_obstacles().mj_model) if geom is None else geom
  if geom.n_pairs == 0:
    raise QpjaxError("clearance_model: the geometry has no pairs")
  return lambda obs: frame_distances(geom, obs.kin.frames).d


def make_rows_model(name: str, geom: Geometry | None = None):
  """The named rows model of `ROWS_MODELS` on `geom` (default: the obstacle scene's)."""
  if name not in ROWS_MODELS:
    raise QpjaxError(f"unknown distance rows model {name!r}; known: {sorted(ROWS_MODELS)}")
  geom = distance_geometry(load_pa10_obstacles().mj_model) if geom is None else geom
  return distance_model(geom, **ROWS_MODELS[name])
