"""Benchmark of qpjax.solve_box_lsq: latency, throughput and accuracy against peers.

Usage (CPU defaults; writes results/bench_solver/{table.md,results.json}):
  python -m experiments.bench_solver
On one GPU (float32 and float64, batches of 1M and 4M; see docs/bench_solver_gpu.md):
  python -m experiments.bench_solver --sizes 1048576,4194304 --peer-max-batch 1048576 \\
      --latency-reps 200 --control-episodes 0 --out results/bench_solver_gpu

Sections (every peer is measured in the same run, on the same problems):
1. latency, one robot (n = 7, m = 4), float64: jitted calls from numpy inputs, median and p99 of
   single calls, interleaved across the rows and each row alone (`_latency`): a trivial jitted
   function (the floor of a jitted call), `solve_box_lsq`,
   `qp_control` cold and warm (the previous call's active set passed back as `active0`),
   `qpjax.compile_control` (the real-robot recipe: one compiled call on one packed array, the
   warm start fed back; one kernel with `--xla-small-loops 1048576`), and daqp's C solver
   through its Python API on the same box problem.
2. throughput: vmapped `solve_box_lsq` at batch sizes `--sizes`, float64 and float32, against a
   Python loop over daqp (CPU), qpax (interior point, vmap) and jaxopt's BoxCDQP (vmap). XLA runs
   one program on one CPU core: with `--cpu-devices N` the batch is also split over N host devices
   (`jax.shard_map`, one core each) and the daqp loop run in N processes.
3. accuracy: every solver on `--acc-per-m` problems per m = 2..6 (mixed families, finite
   boxes), against the exact optimum of the problem as posed (`tests._problems.exact_optimum`,
   enumeration of the box's faces): the relative excess objective (f - f*) / max(f*, 1e-12 f(0));
   'ok' = below 1e-9 (float64) or 1e-4 (float32: evaluated in float64 on the float32-rounded
   data against that data's optimum).
4. control loop: the iterations `qp_control` needs on the sweep's own problems (the IBVS scene,
   `envs.sampling` episodes, kinematic plant; the step of `envs.runner.run_episode`), cold and warm
   started from the previous step's active set.
5. rows (`--rows`, p in {4, 16} by default): `qpjax.solve_lsq` with p inequality rows G x <= g
   besides the box (`make_row_problems`: feasible by construction, damping 1e-6 ||A||_F^2 so
   that x* is unique), float64, against daqp (box as simple bounds, rows as general
   constraints, Python loop) and qpax (box and rows stacked, vmap) on the same problems:
   errors in x, objective and violation against daqp at primal_tol 1e-12, and problems/s at
   `--rows-sizes`. Needs daqp (the reference); jaxopt's BoxCDQP takes no rows.

Problem families (SPEC section 4): Gaussian A, rank-deficient A, ill-conditioned A (condition
number 10^U(0, 8)); m rows, n = 7 variables; narrow or wide boxes, asymmetric boxes not
containing 0, a few lo == hi and (throughput problems only) a few infinite bounds; b reachable
or not.
"""

from __future__ import annotations

import numpy as np

FAMILIES = ("gaussian", "rankdef", "illcond")


def make_problems(rng: np.random.Generator, count: int, m: int, n: int = 7,
                  family: str = "mixed", p_inf: float = 0.03):
  """`count` problems with m rows: dict of float64 arrays A (count, m, n), b (count, m),
  lo, hi (count, n) and the family index (count,) into FAMILIES. A bound is infinite with
  probability p_inf."""
  fam = (rng.integers(0, len(FAMILIES), count) if family == "mixed"
         else np.full(count, FAMILIES.index(family)))
  A = rng.standard_normal((count, m, n))
  # rank deficient: A = U V with rank r in 1..m-1
  r = rng.integers(1, max(m, 2), count)
  U = rng.standard_normal((count, m, m))
  V = rng.standard_normal((count, m, n))
  keep = np.arange(m)[None, :] < r[:, None]
  Ar = np.einsum("bij,bjk->bik", U * keep[:, None, :], V)
  # ill conditioned: singular values 10^(-k * linspace(0, 1, m)), k in U(0, 8)
  k = rng.uniform(0, 8, count)
  s = 10.0 ** (-k[:, None] * np.linspace(0, 1, m)[None, :])
  Qu = np.linalg.qr(rng.standard_normal((count, m, m)))[0]
  Qv = np.linalg.qr(rng.standard_normal((count, n, m)))[0]
  Ai = np.einsum("bij,bj,bkj->bik", Qu, s, Qv)
  A = np.where((fam == 1)[:, None, None], Ar, A)
  A = np.where((fam == 2)[:, None, None], Ai, A)
  A = A * 10.0 ** rng.uniform(-1, 1, (count, 1, 1))
  # boxes: width scale narrow (1e-2) to wide (10), centre offset so 0 may be outside
  width = 10.0 ** rng.uniform(-2, 1, (count, 1)) * rng.uniform(0.2, 1.0, (count, n))
  centre = width * rng.uniform(-1.5, 1.5, (count, n)) * (rng.random((count, 1)) < 0.5)
  lo = centre - width
  hi = centre + width
  eq = rng.random((count, n)) < 0.04
  hi = np.where(eq, lo, hi)
  lo = np.where(rng.random((count, n)) < p_inf, -np.inf, lo)
  hi = np.where(rng.random((count, n)) < p_inf, np.inf, hi)
  # b = A x* (+ noise) with x* a few box widths out, so several bounds are active
  xs = rng.standard_normal((count, n)) * width * 10.0 ** rng.uniform(-0.5, 1, (count, 1))
  b = np.einsum("bij,bj->bi", A, xs)
  noisy = rng.random(count) < 0.5
  b = b + noisy[:, None] * rng.standard_normal((count, m)) * np.abs(b).mean(1, keepdims=True)
  return dict(A=A, b=b, lo=lo, hi=hi, family=fam)


def make_row_problems(rng: np.random.Generator, count: int, m: int, p: int, n: int = 7,
                      slack_zero: float = 0.25):
  """`count` problems of `make_problems` (finite boxes) with p inequality rows G x <= g,
  feasible by construction: g = G x_f + slack for a point x_f inside the box (at 10..90 % of
  each bound's width), slack_k = U(0, 0.3) ||G_k|| max(hi - lo), 0 for a fraction slack_zero
  of the rows (tight at x_f). Rows G_k ~ N(0, I) 10^U(-1, 1). The task target lies outside
  the box, so rows are often active at the optimum. Dict of make_problems' arrays plus
  G (count, p, n), g (count, p) and x_f (count, n)."""
  P = make_problems(rng, count, m, n, p_inf=0.0)
  lo, hi = P["lo"], P["hi"]
  xf = lo + (hi - lo) * rng.uniform(0.1, 0.9, (count, n))
  G = rng.standard_normal((count, p, n)) * 10.0 ** rng.uniform(-1, 1, (count, p, 1))
  slack = rng.uniform(0, 0.3, (count, p)) * np.linalg.norm(G, axis=2) * (hi - lo).max(1)[:, None]
  slack = np.where(rng.random((count, p)) < slack_zero, 0.0, slack)
  return dict(P, G=G, g=np.einsum("bij,bj->bi", G, xf) + slack, x_f=xf)


# ---------------------------------------------------------------------------
# The benchmark.

import dataclasses  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

from experiments import _cli  # noqa: E402
from qpjax.errors import QpjaxError  # noqa: E402


def _device_name(jax):
  d = jax.devices()[0]
  if d.platform == "cpu":
    try:
      with open("/proc/cpuinfo") as f:
        model = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
      model = platform.processor() or "cpu"
    return f"{model} ({os.cpu_count()} cores)"
  return d.device_kind


def _best(f, args, repeats, budget_s=30.0):
  """Best wall time of f(*args) over `repeats` calls (after one compile call), and the compile
  time. The best, not the mean: the machine may be shared."""
  import jax
  t = time.perf_counter(); jax.block_until_ready(f(*args)); tc = time.perf_counter() - t
  best = float("inf"); t_all = time.perf_counter()
  for _ in range(repeats):
    t = time.perf_counter(); jax.block_until_ready(f(*args)); best = min(best, time.perf_counter() - t)
    if time.perf_counter() - t_all > budget_s:
      break
  return best, tc


def _latency(calls: dict, reps: int) -> dict:
  """name -> (median, p99, median alone, p99 alone) in us of single calls. First interleaved
  round-robin (so that a load change on a shared machine hits every row alike), then each row
  alone, `reps` calls in a row: interleaving evicts one call's code and data from the caches for
  the next (measured 2026-12-18: a trivial jitted call 24 us alone, 37 us interleaved with
  `qp_control`, 57 us among this benchmark's nine rows). Each call is `fn(i)` -> host."""
  for fn in calls.values():
    fn(0)
  ts = {k: np.empty(reps) for k in calls}
  for i in range(reps):
    for k, fn in calls.items():
      t = time.perf_counter(); fn(i); ts[k][i] = time.perf_counter() - t
  alone = {k: np.empty(reps) for k in calls}
  for k, fn in calls.items():
    for i in range(reps):
      t = time.perf_counter(); fn(i); alone[k][i] = time.perf_counter() - t
  q = lambda v: (float(np.median(v) * 1e6), float(np.quantile(v, 0.99) * 1e6))
  return {k: q(ts[k]) + q(alone[k]) for k in calls}


def _daqp_solve(daqp, A, b, lo, hi, G=None, g=None, damping=0.0, full=False, **settings):
  """daqp (C, through its Python API) on min 1/2||Ax - b||^2 (+ 1/2 damping ||A||_F^2 ||x||^2),
  lo <= x <= hi (simple bounds), G x <= g (general constraints, optional); H = A^T A (daqp
  regularises a singular H by proximal iterations, its default eps_prox < 0). `settings` go to
  daqp.solve (primal_tol, ...). Returns x clipped to the box, or with full=True (x, exitflag)."""
  n = A.shape[1]
  H = A.T @ A + damping * np.sum(A * A) * np.eye(n)
  Gc = np.zeros((0, n)) if G is None else G
  up = np.clip(hi, -1e30, 1e30) if G is None else np.concatenate([np.clip(hi, -1e30, 1e30), g])
  low = np.clip(lo, -1e30, 1e30) if G is None else np.concatenate([np.clip(lo, -1e30, 1e30),
                                                                   np.full(len(g), -1e30)])
  x, _, flag, _ = daqp.solve(H, -(A.T @ b), Gc, up, low, np.zeros(len(up), dtype=np.intc), **settings)
  x = np.clip(x, lo, hi)  # daqp's bounds hold to its primal_tol
  return (x, flag) if full else x


def _qpax_ineq(lo, hi, G=None, g=None):
  """qpax's inequality form (Gq x <= h) of the box lo <= x <= hi and the rows G x <= g: infinite
  bounds at 1e6 max(|finite bound|, 1), lo == hi widened by a hair (qpax needs a strict interior)."""
  import jax.numpy as jnp
  n = lo.shape[0]
  big = 1e6 * jnp.maximum(jnp.max(jnp.where(jnp.isfinite(hi), jnp.abs(hi), 0.0)), 1.0)
  Gq = jnp.concatenate([jnp.eye(n, dtype=lo.dtype), -jnp.eye(n, dtype=lo.dtype)])
  h = jnp.concatenate([jnp.minimum(hi, big), -jnp.maximum(lo, -big)])
  h = h + jnp.concatenate([jnp.where(hi == lo, 1e-12 * big, 0.0)] * 2)
  if G is None:
    return Gq, h
  return jnp.concatenate([Gq, G.astype(lo.dtype)]), jnp.concatenate([h, g.astype(lo.dtype)])


def _peer_solvers(dt):
  """name -> (kind, batched solver(A, b, lo, hi)) for the installed peers, all on the problem
  as posed (a 1e-12 ||A||_F^2 Tikhonov term where a solver needs a positive definite H)."""
  import jax
  import jax.numpy as jnp
  peers = {}

  def qp_data(A, b):
    H = A.T @ A + 1e-12 * jnp.maximum(jnp.sum(A * A), 1e-30) * jnp.eye(A.shape[1], dtype=A.dtype)
    return H, -(A.T @ b)

  try:
    import daqp  # noqa: F401
    peers["daqp (C, Python loop)"] = ("loop", _daqp_loop)
  except ImportError:
    pass
  try:
    import qpax

    def one(A, b, lo, hi):
      H, c = qp_data(A, b)
      n = A.shape[1]
      G, h = _qpax_ineq(lo, hi)  # lo == hi widened by a hair: clip afterwards
      x = qpax.solve_qp(H, c, jnp.zeros((0, n), A.dtype), jnp.zeros((0,), A.dtype), G, h)[0]
      return jnp.clip(x, lo, hi)
    peers["qpax (IPM, vmap)"] = ("jax", jax.jit(jax.vmap(one)))
  except ImportError:
    pass
  try:
    from jaxopt import BoxCDQP

    def one_cd(A, b, lo, hi):
      H, c = qp_data(A, b)
      x0 = jnp.clip(jnp.zeros_like(lo), lo, hi)
      return BoxCDQP(maxiter=500, tol=1e-12 if A.dtype == jnp.float64 else 1e-6).run(
          x0, params_obj=(H, c), params_ineq=(lo, hi)).params
    peers["jaxopt BoxCDQP (vmap)"] = ("jax", jax.jit(jax.vmap(one_cd)))
  except ImportError:
    pass
  return peers


def _sharded(f, devices: int):
  """(jit(shard_map(f)), put): the vmapped solve `f` with its batch split over the first `devices` devices
  (each runs its slice: no communication), and the function placing a list of arrays so."""
  import jax
  from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
  if jax.device_count() < devices:
    raise QpjaxError(f"--cpu-devices {devices}: jax sees {jax.device_count()} devices (XLA_FLAGS set before jax "
                     "started elsewhere?)")
  mesh = Mesh(np.asarray(jax.devices()[:devices]), ("batch",))
  sharding = NamedSharding(mesh, P("batch"))
  fs = jax.jit(jax.shard_map(f, mesh=mesh, in_specs=P("batch"), out_specs=P("batch")))
  return fs, lambda arrays: [jax.device_put(v, sharding) for v in arrays]


def _daqp_loop(A, b, lo, hi):
  """daqp on each problem of a batch, one after the other (module level: process pools pickle it)."""
  import daqp
  return np.stack([_daqp_solve(daqp, A[k], b[k], lo[k], hi[k]) for k in range(A.shape[0])])


def _daqp_processes(arrays, processes: int) -> float:
  """Wall time of the daqp loop over `arrays` split into `processes` slices, one process each (started and
  warmed up before the timing)."""
  import concurrent.futures
  import multiprocessing
  parts = [[v[i::processes] for v in arrays] for i in range(processes)]
  with concurrent.futures.ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn")) as pool:
    list(pool.map(_daqp_loop, *zip(*[[v[:2] for v in p] for p in parts])))  # start, import daqp in each
    t = time.perf_counter()
    list(pool.map(_daqp_loop, *zip(*parts)))
    return time.perf_counter() - t


def control_loop(episodes: int, steps: int, seed: int = 0) -> dict:
  """Iterations of `qp_control` on the sweep's problems, cold and warm started.

  The step of `envs.runner.run_episode` on the kinematic plant (feature noise included, no
  latency), `envs.sampling` episodes of the default sweep configuration; at every step the
  same problem is solved cold and warm (active0 = the previous step's warm answer's active set)
  and the plant follows the warm command.
  """
  import jax
  import jax.numpy as jnp
  import qpjax
  from envs import ibvs, plants, robots, sampling
  from envs.plants import PlantParams

  scene = ibvs.make_ibvs_scene(robots.load_pa10())
  cfg = sampling.make_config()
  eps_b, _ = sampling.sample_episodes(scene, cfg, jax.random.PRNGKey(seed), jnp.arange(episodes))
  plant = plants.kinematic_plant("ramp")
  n = scene.robot.n

  def episode(ep):
    params = PlantParams(limits=ep.true_limits, payload=ep.payload)

    def step(c, _):
      pstate, qd_cmd, key, al, au = c
      obs = ibvs.observe(scene, pstate.q)
      key, sub = jax.random.split(key)
      s_meas = obs.s + ep.noise_std * jax.random.normal(sub, obs.s.shape, dtype=obs.s.dtype)
      A, b = ibvs.task(scene, obs, ep.s_star, s=s_meas, Z_est=obs.Z * ep.depth_scale,
                       f_est=scene.f * ep.focal_scale, lam=ep.lam)
      qc, ic = qpjax.qp_control(ep.limits, pstate.q, qd_cmd, A, b, ep.h)
      qw, iw = qpjax.qp_control(ep.limits, pstate.q, qd_cmd, A, b, ep.h, active0=(al, au))
      pstate, _ = plant.step(pstate, qw, ep.h, params)
      same_set = jnp.all(iw.at_lower == al) & jnp.all(iw.at_upper == au)
      rel = jnp.max(jnp.abs(qw - qc)) / jnp.maximum(jnp.max(jnp.abs(qc)), 1e-30)
      dobj = (iw.objective - ic.objective) / jnp.maximum(ic.objective + 1e-12 * 0.5 * jnp.sum(b * b), 1e-300)
      cap = qpjax.solver.DEFAULT_ITERS  # ControlInfo has no converged flag: below the cap
      out = (ic.iterations, iw.iterations, same_set, rel, dobj,
             (ic.iterations < cap) & (iw.iterations < cap), jnp.sum(iw.at_lower | iw.at_upper))
      return (pstate, qw, key, iw.at_lower, iw.at_upper), out

    z = jnp.zeros(n, bool)
    c0 = (plant.init(ep.q0, params), jnp.zeros(n), ep.key, z, z)
    return jax.lax.scan(step, c0, None, length=steps)[1]

  t = time.perf_counter()
  it_c, it_w, same, rel, dobj, conv, nact = jax.tree.map(
      np.asarray, jax.jit(jax.vmap(episode))(eps_b))
  wall = time.perf_counter() - t
  q = lambda v: {"mean": float(v.mean()), "p50": float(np.median(v)), "p99": float(np.quantile(v, 0.99)),
                 "max": float(v.max())}
  return dict(episodes=episodes, steps=steps, cold=q(it_c), warm=q(it_w),
              active_set_unchanged=float(same.mean()), steps_with_active_bounds=float((nact > 0).mean()),
              warm_vs_cold_max_rel_diff=float(rel.max()), warm_vs_cold_objective=float(dobj.max()),
              converged=float(conv.mean()), wall_s=wall)


ROWS_DAMPING = 1e-6  # the rows section's Tikhonov term, relative to ||A||_F^2: a unique optimum x*
ROWS_TOL = 1e-6  # the rows section's 'ok': x error, objective error and violation all below it
ROWS_KEYS = ("A", "b", "lo", "hi", "G", "g")


def _row_peer_solvers(damping: float = ROWS_DAMPING):
  """name -> (kind, batched solver(A, b, lo, hi, G, g)) for the installed peers that take rows,
  all on min 1/2||Ax - b||^2 + 1/2 damping ||A||_F^2 ||x||^2 s.t. the box and G x <= g, default
  settings: daqp (box as simple bounds, rows as general constraints; a Python loop) and qpax
  (box and rows stacked in its G, vmap). jaxopt's BoxCDQP takes no rows (not run)."""
  import jax
  import jax.numpy as jnp
  peers = {}
  try:
    import daqp

    def daqp_loop(A, b, lo, hi, G, g):
      return np.stack([_daqp_solve(daqp, A[k], b[k], lo[k], hi[k], G[k], g[k], damping)
                       for k in range(A.shape[0])])
    peers["daqp (C, Python loop)"] = ("loop", daqp_loop)
  except ImportError:
    pass
  try:
    import qpax

    def one(A, b, lo, hi, G, g):
      n = A.shape[1]
      H = A.T @ A + damping * jnp.sum(A * A) * jnp.eye(n, dtype=A.dtype)
      Gq, h = _qpax_ineq(lo, hi, G, g)
      x = qpax.solve_qp(H, -(A.T @ b), jnp.zeros((0, n), A.dtype), jnp.zeros((0,), A.dtype), Gq, h)[0]
      return jnp.clip(x, lo, hi)
    peers["qpax (IPM, vmap)"] = ("jax", jax.jit(jax.vmap(one)))
  except ImportError:
    pass
  return peers


def row_reference(P: dict, damping: float = ROWS_DAMPING):
  """The reference optimum of each row problem: daqp at tight tolerances (primal_tol 1e-12,
  iter_limit 10^5), and its exit flags (1 = optimal). Raises ImportError without daqp."""
  import daqp
  out = [_daqp_solve(daqp, *[P[k][i] for k in ROWS_KEYS], damping, full=True, primal_tol=1e-12,
                     iter_limit=100000) for i in range(P["A"].shape[0])]
  return np.stack([x for x, _ in out]), np.array([f for _, f in out])


def row_errors(P: dict, x, x_ref, damping: float = ROWS_DAMPING) -> dict:
  """Per-problem errors of solutions x (count, n) against x_ref: 'x' = max|x - x_ref| / max(hi - lo),
  'objective' = |f - f_ref| / max(f_ref, 1e-12 f(0)) with f the damped objective, 'violation' =
  the largest of max_k (G_k x - g_k)^+ / ||G_k|| and the box violation, over max(hi - lo);
  non-finite x: inf."""
  x = np.asarray(x, np.float64)
  A, b, lo, hi, G, g = (P[k] for k in ROWS_KEYS)
  scale = np.maximum((hi - lo).max(1), 1e-300)

  def f(v):
    r = np.einsum("bij,bj->bi", A, v) - b
    return 0.5 * np.sum(r * r, 1) + 0.5 * damping * np.sum(A * A, (1, 2)) * np.sum(v * v, 1)

  f_ref = f(x_ref)
  f0 = 0.5 * np.sum(b * b, 1)
  rows = np.max(np.maximum(np.einsum("bij,bj->bi", G, x) - g, 0) / np.linalg.norm(G, axis=2), 1)
  box = np.max(np.maximum(np.maximum(lo - x, x - hi), 0), 1)
  finite = np.all(np.isfinite(x), 1)
  bad = lambda v: np.where(finite, v, np.inf)
  return dict(x=bad(np.max(np.abs(x - x_ref), 1) / scale),
              objective=bad(np.abs(f(x) - f_ref) / np.maximum(f_ref, 1e-12 * f0)),
              violation=bad(np.maximum(rows, box) / scale))


def _summary(e: dict, tol: float = ROWS_TOL) -> dict:
  """max / median of each error of `row_errors`, and the fraction of problems with all three <= tol."""
  ok = (e["x"] <= tol) & (e["objective"] <= tol) & (e["violation"] <= tol)
  return dict(ok=float(ok.mean()), problems=int(ok.size),
              **{f"{k}_{q}": float(fn(v)) for k, v in e.items() for q, fn in (("p50", np.median), ("max", np.max))})


def rows_benchmark(ps, m: int, count: int, sizes, repeats: int, seed: int = 0, peers: bool = True,
                   peer_max_batch: int = 16384, damping: float = ROWS_DAMPING) -> dict:
  """The rows section: for each p in `ps`, `make_row_problems` (n = 7, m task rows), float64;
  accuracy of `qpjax.solve_lsq` and the peers (`_row_peer_solvers`) on the first `count`
  problems against `row_reference`, throughput (problems/s, best of `repeats` calls; daqp:
  the rate of a loop over min(2000, B) problems) at batch sizes `sizes`. Same problems for
  every solver. Returns {"p": {accuracy, throughput, reference}} (keys as strings)."""
  import jax
  import jax.numpy as jnp
  import qpjax
  peer_fns = _row_peer_solvers(damping) if peers else {}
  f = jax.jit(jax.vmap(lambda A, b, lo, hi, G, g: qpjax.solve_lsq(A, b, lo, hi, G=G, g=g, damping=damping)))
  out = {}
  for p in ps:
    P = make_row_problems(np.random.default_rng(seed + 100 + p), max(count, *sizes), m, p)
    acc = {k: P[k][:count] for k in (*ROWS_KEYS, "x_f")}
    x_ref, flags = row_reference(acc, damping)
    tight = np.abs(np.einsum("bij,bj->bi", acc["G"], x_ref) - acc["g"]) <= (
        1e-9 * np.linalg.norm(acc["G"], axis=2) * (acc["hi"] - acc["lo"]).max(1)[:, None])
    res = dict(reference=dict(daqp_optimal=float(np.mean(flags == 1)), problems_with_active_row=float(tight.any(1).mean()),
                              active_rows_mean=float(tight.sum(1).mean())),
               accuracy={}, throughput=[])
    x, info = f(*[jnp.asarray(acc[k]) for k in ROWS_KEYS])
    res["accuracy"]["qpjax solve_lsq"] = dict(_summary(row_errors(acc, x, x_ref, damping)),
                                              converged=float(np.mean(info.converged)))
    for name, (kind, fp) in peer_fns.items():
      xs = fp(*[acc[k] if kind == "loop" else jnp.asarray(acc[k]) for k in ROWS_KEYS])
      res["accuracy"][name] = _summary(row_errors(acc, xs, x_ref, damping))
    for B in sizes:
      a = [jnp.asarray(P[k][:B]) for k in ROWS_KEYS]
      ts, tc = _best(f, a, repeats)
      it = np.asarray(f(*a)[1].iterations)
      res["throughput"].append(dict(solver="qpjax solve_lsq", B=B, per_s=B / ts, compile_s=tc,
                                    iters_mean=float(it.mean()), iters_max=int(it.max())))
      for name, (kind, fp) in peer_fns.items():
        if kind == "loop":
          Bt = min(2000, B)
          t = time.perf_counter(); fp(*[P[k][:Bt] for k in ROWS_KEYS]); ts = time.perf_counter() - t
          res["throughput"].append(dict(solver=name, B=B, per_s=Bt / ts, compile_s=None, note=f"rate of {Bt} problems"))
        elif B <= peer_max_batch:
          ts, tc = _best(fp, a, max(1, repeats // 2))
          res["throughput"].append(dict(solver=name, B=B, per_s=B / ts, compile_s=tc))
    out[str(p)] = res
  return out


def rows_table(rows: dict, m: int, repeats: int) -> list[str]:
  """Markdown lines of the rows section (`rows_benchmark`'s result)."""
  md = []
  for p, r in rows.items():
    ref = r["reference"]
    md += ["", f"Rows: n = 7, m = {m}, p = {p} rows G x <= g besides the box (mixed families, finite boxes, "
           f"feasible by construction), damping {ROWS_DAMPING:g} ||A||_F^2 (unique optimum), float64. "
           f"Reference: daqp, primal_tol 1e-12 (optimal on {100 * ref['daqp_optimal']:.1f} %); "
           f"{100 * ref['problems_with_active_row']:.1f} % of the problems have a row active at the reference "
           f"({ref['active_rows_mean']:.2f} on average). Errors: x = max|x - x_ref| / max(hi - lo), objective "
           "= |f - f_ref| / max(f_ref, 1e-12 f(0)), violation = max(row distance (G_k x - g_k)^+ / ||G_k||, "
           f"box) / max(hi - lo); ok = all three <= {ROWS_TOL:g}.", "",
           "| solver | ok | x err p50 | x err max | obj err p50 | obj err max | violation p50 | violation max |",
           "|---|---|---|---|---|---|---|---|"]
    for k, a in r["accuracy"].items():
      md.append(f"| {k} | {100 * a['ok']:.2f} % of {a['problems']} | {a['x_p50']:.1e} | {a['x_max']:.1e} | "
                f"{a['objective_p50']:.1e} | {a['objective_max']:.1e} | {a['violation_p50']:.1e} | "
                f"{a['violation_max']:.1e} |")
    md += ["", f"Rows throughput, p = {p}, float64; best of {repeats} calls:", "",
           "| solver | B | problems/s | iterations mean / max | compile s |", "|---|---|---|---|---|"]
    for t in r["throughput"]:
      its = f"{t['iters_mean']:.2f} / {t['iters_max']}" if "iters_mean" in t else t.get("note", "")
      md.append(f"| {t['solver']} | {t['B']} | {t['per_s']:.3g} | {its} | "
                f"{'' if t['compile_s'] is None else format(t['compile_s'], '.1f')} |")
  return md


PROG = "python -m experiments.bench_solver"
_S = _cli.setting


@dataclasses.dataclass(frozen=True)
class BenchSolverConfig:
  """The settings of the solver benchmark (`python -m experiments.bench_solver --help`)."""

  sizes: tuple[int, ...] = _S((1024, 16384), "comma-separated batch sizes", sep=",", metavar="B1,B2")
  dtypes: str = _S("float64,float32", "comma-separated dtypes of the throughput section", sep=",",
                  choices=("float64", "float32"))
  iters: int | None = _S(None, "iteration cap (default: qpjax.solver.DEFAULT_ITERS)")
  m: int = _S(4, "task rows of the throughput and latency problems")
  acc_per_m: int = _S(300, "accuracy problems per m = 2..6 (mixed families, finite boxes)")
  repeats: int = _S(5, "throughput: best of this many calls")
  latency_reps: int = _S(3000, "single calls per latency row (0: skip)")
  xla_small_loops: int = _S(0, "set XLA's CPU small-loop hoisting threshold to this many bytes before jax starts "
                            "(qpjax.xla_cpu.small_loop_kernels: e.g. 16777216, its default, for compile_control's one-kernel "
                            "step and the batched solver's chunks; 0: leave XLA_FLAGS as it is)")
  inline_execution: bool = _S(False, "run each CPU computation on the calling thread (qpjax.xla_cpu.inline_execution, "
                              "set before jax starts: the real-robot recipe of qpjax.compile_control); default: jax's "
                              "asynchronous dispatch")
  cpu_devices: int = _S(1, "CPU: also time the throughput batches split over this many host devices (XLA_FLAGS "
                        "--xla_force_host_platform_device_count, set before jax starts; jax.shard_map), and the daqp "
                        "loop in as many processes: XLA runs one program on one core (1: one device only)")
  peers: str = _S("auto", "'auto' (the installed ones), 'none'", choices=("auto", "none"))
  peer_max_batch: int = _S(16384, "largest batch timed for the jax peers (daqp loop: 2000 problems, rate)")
  gpu_program: str = _S("xla", "a batch on an NVIDIA GPU: 'xla' (the staged batch program) or 'pallas' (every "
                        "block of --gpu-lanes problems solved in one Pallas kernel, qpjax._pallas; "
                        "qpjax.solver.GPU_PROGRAM)", choices=("xla", "pallas"))
  gpu_lanes: int = _S(64, "problems per program of the Pallas kernel's grid (qpjax.solver.GPU_LANES)")
  gpu_warps: int = _S(2, "warps per program of the Pallas kernel (qpjax.solver.GPU_WARPS)")
  stages: str = _S("default", "'default' (qpjax.solver.STAGES) or 'single' (no straggler compaction)",
                  choices=("default", "single"))
  rows: tuple[int, ...] = _S((4, 16), "comma-separated row counts p of the rows section (solve_lsq against "
                             "daqp / qpax; '' skips it)", sep=",", metavar="P1,P2")
  rows_acc: int = _S(500, "rows section: accuracy problems per p")
  rows_sizes: tuple[int, ...] = _S((1024,), "rows section: comma-separated batch sizes", sep=",", metavar="B1,B2")
  control_episodes: int = _S(64, "control-loop episodes (0: skip)")
  control_steps: int = _S(150, "control steps per control-loop episode")
  out: str = _S("results/bench_solver", "output folder (table.md, results.json)")
  seed: int = _S(0, "seed of the problems")


CLI = _cli.Program(BenchSolverConfig, PROG, __doc__.split("\n")[0])


def build_parser():
  """The argparse parser generated from the settings dataclass (`_cli.Program`)."""
  return CLI.parser()


def parse_args(argv=None) -> BenchSolverConfig:
  """The resolved settings.

  Raises:
    SystemExit(2): a malformed flag. QpjaxError: a bad --config file, a size or count out of range.
  """
  r = CLI.parse(argv)
  r.at_least(sizes=1, iters=1, m=1, cpu_devices=1, acc_per_m=1, repeats=1, latency_reps=0, peer_max_batch=1,
             control_episodes=0, control_steps=1, rows=1, rows_acc=1, rows_sizes=1, xla_small_loops=0, gpu_lanes=1,
             gpu_warps=1)
  if not r.settings.sizes:
    raise QpjaxError(f"{r.where('sizes')}: no batch size given")
  if max(r.settings.rows, default=0) > 16:
    raise QpjaxError(f"{r.where('rows')} must be <= 16 (solve_lsq's problem size), got {r.settings.rows}")
  if r.settings.rows and not r.settings.rows_sizes:
    raise QpjaxError(f"{r.where('rows_sizes')}: no batch size given")
  return r.settings


def _main(argv=None) -> int:
  args = parse_args(argv)
  if args.xla_small_loops:  # read when jax starts its CPU backend (below)
    from qpjax import xla_cpu
    if not xla_cpu.small_loop_kernels(args.xla_small_loops, override=True):
      _cli.warn(PROG, f"--xla-small-loops {args.xla_small_loops}: jax has started already, XLA's setting stays")
  if args.inline_execution:
    from qpjax import xla_cpu
    if not xla_cpu.inline_execution():
      _cli.warn(PROG, "--inline-execution: jax has started already, its CPU dispatch stays")
  _cli.host_devices(args.cpu_devices, PROG)

  import jax
  jax.config.update("jax_enable_x64", True)
  import jax.numpy as jnp
  from tqdm import tqdm
  import qpjax
  from qpjax import solver
  from tests._problems import exact_optimum, objective_error

  if args.stages == "single":
    solver.STAGES = ((None, 1),)
  solver.GPU_PROGRAM, solver.GPU_LANES, solver.GPU_WARPS = args.gpu_program, args.gpu_lanes, args.gpu_warps
  K = solver.DEFAULT_ITERS if args.iters is None else args.iters
  sizes = list(args.sizes)
  dtypes = [d for d in args.dtypes.split(",") if d]
  n = 7
  rng = np.random.default_rng(args.seed)
  results = dict(latency={}, throughput=[], accuracy={}, control=None)
  peers = {} if args.peers == "none" else _peer_solvers(np.float64)

  # 1. latency ---------------------------------------------------------------
  if args.latency_reps:
    P = make_problems(np.random.default_rng(args.seed + 1), 64, args.m, p_inf=0.0)
    lim = qpjax.JointLimits(q_min=-2 * np.ones(n), q_max=2 * np.ones(n), v_max=np.full(n, 1.5),
                            a_max=np.array([5, 5, 10, 10, 30, 30, 30.0]))
    qs = np.random.default_rng(2).uniform(-2.0, 2.0, (64, n))
    qps = np.random.default_rng(3).uniform(-1.0, 1.0, (64, n))
    bs = 0.5 * P["b"] / np.maximum(np.abs(P["b"]).max(1, keepdims=True), 1e-30)
    triv = jax.jit(lambda A, b, lo, hi: lo + hi)
    solve1 = jax.jit(lambda A, b, lo, hi: qpjax.solve_box_lsq(A, b, lo, hi, iters=K)[0])
    ctl = jax.jit(lambda q, qd, A, b: qpjax.qp_control(lim, q, qd, A, b, 0.01, iters=K))
    ctl_x = jax.jit(lambda q, qd, A, b: qpjax.qp_control(lim, q, qd, A, b, 0.01, iters=K)[0])
    ctl_w = jax.jit(lambda q, qd, A, b, al, au: qpjax.qp_control(
        lim, q, qd, A, b, 0.01, iters=K, active0=(al, au)))
    # a control loop: q drifts a little from step to step, qd_prev is the last command
    seq_q = 1.9 * np.tanh(qs[0] + 0.01 * np.cumsum(np.random.default_rng(4).standard_normal((256, n)), 0))
    seq_b = 3 * bs[0] / np.maximum(np.abs(bs[0]).max(), 1e-30)  # a task that hits limits
    cold = {"qd": np.zeros(n)}
    warm = {"qd": np.zeros(n), "al": np.zeros(n, bool), "au": np.zeros(n, bool)}

    def warm_call(i):
      qd, info = ctl_w(seq_q[i % 256], warm["qd"], P["A"][0], seq_b, warm["al"], warm["au"])
      warm["qd"], warm["al"], warm["au"] = (np.asarray(qd), np.asarray(info.at_lower),
                                            np.asarray(info.at_upper))
      return warm["qd"]

    def cold_seq(i):
      cold["qd"] = np.asarray(ctl_x(seq_q[i % 256], cold["qd"], P["A"][0], seq_b))
      return cold["qd"]

    calls = {
        "trivial jitted function (floor)": lambda i: np.asarray(triv(P["A"][i % 64], P["b"][i % 64], P["lo"][i % 64], P["hi"][i % 64])),
        "solve_box_lsq": lambda i: np.asarray(solve1(P["A"][i % 64], P["b"][i % 64], P["lo"][i % 64], P["hi"][i % 64])),
        "qp_control (qd only)": lambda i: np.asarray(ctl_x(qs[i % 64], qps[i % 64], P["A"][i % 64], bs[i % 64])),
        "qp_control (qd and info)": lambda i: jax.tree.map(np.asarray, ctl(qs[i % 64], qps[i % 64], P["A"][i % 64], bs[i % 64])),
        "qp_control, control-loop sequence, cold": cold_seq,
        "qp_control, control-loop sequence, warm": warm_call,
    }
    # the real-robot recipe: one compiled call on one packed array (qpjax.compile_control), the
    # input filled in place, the output's active set fed back as the next warm start
    packed = qpjax.compile_control(lim, 0.01, args.m, iters=K)
    xbuf = np.zeros(4 * n + args.m * n + args.m)
    pk = {"y": np.zeros(3 * n + 3)}

    def packed_call(i):
      packed.pack(qs[i % 64], qps[i % 64], P["A"][i % 64], bs[i % 64], out=xbuf)
      return np.asarray(packed(xbuf))

    def packed_warm(i):
      packed.pack(seq_q[i % 256], pk["y"][:n], P["A"][0], seq_b, pk["y"][n:2 * n], pk["y"][2 * n:3 * n], out=xbuf)
      pk["y"] = np.asarray(packed(xbuf))
      return pk["y"]

    one = "one kernel" if packed.one_kernel else "many kernels"
    calls[f"compile_control, packed (qd, active set, flags; {one})"] = packed_call
    calls[f"compile_control, packed, control-loop sequence, warm ({one})"] = packed_warm
    if "daqp (C, Python loop)" in peers:
      import daqp
      calls["daqp (C, Python API), same box problem"] = lambda i: _daqp_solve(
          daqp, P["A"][i % 64], P["b"][i % 64], P["lo"][i % 64], P["hi"][i % 64])
    results["latency"] = _latency(calls, args.latency_reps)
    # which programs XLA compiled as one kernel (the small-loop setting and qpjax.numerics.one_trip)
    results["one_kernel"] = {
        "solve_box_lsq": qpjax.xla_cpu.one_kernel(
            solve1.lower(P["A"][0], P["b"][0], P["lo"][0], P["hi"][0]).compile().as_text()),
        "qp_control": qpjax.xla_cpu.one_kernel(ctl_x.lower(qs[0], qps[0], P["A"][0], bs[0]).compile().as_text()),
        "compile_control": packed.one_kernel}

  # 3. accuracy sets (finite boxes: the enumeration needs them) ----------------
  acc = [make_problems(rng, args.acc_per_m, m, p_inf=0.0) for m in range(2, 7)]
  refs = {}
  for d in dtypes:
    data = [{k: (P[k].astype(d).astype(np.float64) if k != "family" else P[k]) for k in P} for P in acc]
    refs[d] = (data, [exact_optimum(P["A"], P["b"], P["lo"], P["hi"])[1] for P in data])
  tol = {"float64": 1e-9, "float32": 1e-4}

  def accuracy(solve_np, d):
    data, f_refs = refs[d]
    errs = []
    for P, f_ref in zip(data, f_refs):
      x = np.asarray(solve_np(*[P[k].astype(d) for k in ("A", "b", "lo", "hi")]), np.float64)
      inbox = np.all((x >= P["lo"]) & (x <= P["hi"]) & np.isfinite(x), 1)
      if d == "float64":
        e = objective_error(P["A"], P["b"], x, f_ref)
      else:  # float32: the excess objective relative to f(0)
        r = np.einsum("bij,bj->bi", P["A"], x) - P["b"]
        e = (0.5 * np.sum(r * r, 1) - f_ref) / np.maximum(0.5 * np.sum(P["b"] ** 2, 1), 1e-300)
      errs.append(np.where(inbox, e, np.inf))
    e = np.concatenate(errs)
    return dict(ok=float(np.mean(e <= tol[d])), p50=float(np.median(e)), p99=float(np.quantile(e, 0.99)),
                max=float(e.max()), problems=int(e.size))

  # 2. throughput -------------------------------------------------------------
  thr = make_problems(rng, max(sizes), args.m)
  for d in tqdm(dtypes, desc="dtypes"):
    f = jax.jit(jax.vmap(lambda A, b, lo, hi: qpjax.solve_box_lsq(A, b, lo, hi, iters=K)))
    multi = _sharded(f, args.cpu_devices) if args.cpu_devices > 1 and jax.default_backend() == "cpu" else None
    results["accuracy"][f"qpjax {d}"] = accuracy(lambda *a: f(*a)[0], d)
    for B in tqdm(sizes, desc=f"qpjax {d}", leave=False):
      a = [jnp.asarray(thr[k][:B].astype(d)) for k in ("A", "b", "lo", "hi")]
      ts, tc = _best(f, a, args.repeats)
      it = np.asarray(f(*a)[1].iterations)
      results["throughput"].append(dict(solver="qpjax", dtype=d, B=B, per_s=B / ts, compile_s=tc,
                                        iters_mean=float(it.mean()), iters_max=int(it.max())))
      if multi is not None and B % args.cpu_devices == 0:
        fs, put = multi
        a_s = put(a)
        ts, tc = _best(fs, a_s, args.repeats)
        out_s, out_1 = fs(*a_s), f(*a)
        same = all(np.array_equal(np.asarray(u), np.asarray(v))
                   for u, v in zip(jax.tree.leaves(out_s), jax.tree.leaves(out_1)))
        dx = np.abs(np.asarray(out_s[0], np.float64) - np.asarray(out_1[0], np.float64)).max(axis=1)
        results["throughput"].append(dict(solver=f"qpjax, {args.cpu_devices} CPU devices (shard_map)", dtype=d,
                                          B=B, per_s=B / ts, compile_s=tc, iters_mean=float(it.mean()),
                                          iters_max=int(it.max()), same_as_one_device=same,
                                          x_differs=float(np.mean(dx > 0)), x_max_diff=float(dx.max())))
    for name, (kind, fp) in tqdm(peers.items(), desc="peers", leave=False):
      if kind == "loop" and d != "float64":
        continue
      if kind == "loop":
        results["accuracy"][f"{name} {d}"] = accuracy(fp, d)
        Bt = min(2000, max(sizes))
        a = [thr[k][:Bt] for k in ("A", "b", "lo", "hi")]
        t = time.perf_counter(); fp(*a); ts = time.perf_counter() - t
        for B in sizes:
          results["throughput"].append(dict(solver=name, dtype=d, B=B, per_s=Bt / ts, compile_s=None,
                                            note=f"rate of {Bt} problems"))
        if multi is not None:
          N = args.cpu_devices
          a = [thr[k][:N * Bt] for k in ("A", "b", "lo", "hi")]
          ts = _daqp_processes(a, N)
          for B in sizes:
            results["throughput"].append(dict(solver=f"daqp (C, Python loop), {N} processes", dtype=d, B=B,
                                              per_s=N * Bt / ts, compile_s=None,
                                              note=f"rate of {N} x {Bt} problems"))
      else:
        results["accuracy"][f"{name} {d}"] = accuracy(lambda *a: fp(*[jnp.asarray(v) for v in a]), d)
        for B in sizes:
          if B > args.peer_max_batch:
            continue
          a = [jnp.asarray(thr[k][:B].astype(d)) for k in ("A", "b", "lo", "hi")]
          ts, tc = _best(fp, a, max(1, args.repeats // 2))
          results["throughput"].append(dict(solver=name, dtype=d, B=B, per_s=B / ts, compile_s=tc))

  # 5. rows (box + G x <= g; the reference is daqp) -------------------------------
  try:
    import daqp  # noqa: F401
  except ImportError:
    if args.rows:
      _cli.warn(PROG, "--rows: daqp (the reference) is not installed; the rows section is skipped")
    args = dataclasses.replace(args, rows=())
  if args.rows:
    results["rows"] = rows_benchmark(args.rows, args.m, args.rows_acc, args.rows_sizes, args.repeats, args.seed,
                                     peers=args.peers != "none", peer_max_batch=args.peer_max_batch)

  # 4. control loop -----------------------------------------------------------
  if args.control_episodes:
    results["control"] = control_loop(args.control_episodes, args.control_steps, args.seed)

  meta = dict(device=_device_name(jax), backend=jax.default_backend(), jax=jax.__version__,
              date=datetime.datetime.now().isoformat(timespec="seconds"),
              load_avg=os.getloadavg() if hasattr(os, "getloadavg") else None, n=n, iters=K,
              stages=[list(s) for s in solver.STAGES], argv=_cli.to_json(args), gpu_program=solver.GPU_PROGRAM,
              cpu_dispatch="inline" if qpjax.xla_cpu.inline_execution_on() else "asynchronous",
              xla_flags=os.environ.get("XLA_FLAGS", ""))
  os.makedirs(args.out, exist_ok=True)
  with open(os.path.join(args.out, "results.json"), "w") as fh:
    json.dump(dict(meta=meta, **results), fh, indent=1)
  md = [f"Device: {meta['device']}; jax {meta['jax']}; {meta['date']}; load average {meta['load_avg']}; "
        f"iters cap {K}; stages {meta['stages']}; GPU program {meta['gpu_program']}; "
        f"CPU dispatch {meta['cpu_dispatch']}; "
        f"XLA_FLAGS '{meta['xla_flags']}'", ""]
  if results["latency"]:
    lat = results["latency"]
    ref = lat.get("daqp (C, Python API), same box problem")
    md += [f"Latency, one problem (n = 7, m = {args.m}), float64, numpy in / numpy out, "
           f"{args.latency_reps} single calls per row, interleaved round-robin, then each row alone "
           "(its calls in a row):", "",
           "| call | median us | p99 us | median / daqp | alone: median us | alone: p99 us | alone: median / daqp |",
           "|---|---|---|---|---|---|---|"]
    rel = lambda x, r: "" if ref is None else format(x / r, ".2f")
    for k, (p50, p99, a50, a99) in lat.items():
      md.append(f"| {k} | {p50:.1f} | {p99:.1f} | {rel(p50, ref and ref[0])} | {a50:.1f} | {a99:.1f} | "
                f"{rel(a50, ref and ref[2])} |")
    md += ["", "One kernel (qpjax.xla_cpu.one_kernel of the compiled program): "
           + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in results["one_kernel"].items()), ""]
  md += [f"Throughput: m = {args.m}, n = 7, mixed families (3 % infinite bounds); best of "
         f"{args.repeats} calls.", "",
         "| solver | dtype | B | problems/s | iterations mean / max | compile s |", "|---|---|---|---|---|---|"]
  for r in results["throughput"]:
    its = f"{r['iters_mean']:.2f} / {r['iters_max']}" if "iters_mean" in r else r.get("note", "")
    if "same_as_one_device" in r:
      its += ("; bitwise the 1-device answers" if r["same_as_one_device"] else
              f"; NOT bitwise the 1-device answers (x differs on {100 * r['x_differs']:.2f} % of the problems, "
              f"by at most {r['x_max_diff']:.1e})")
    md.append(f"| {r['solver']} | {r['dtype']} | {r['B']} | {r['per_s']:.3g} | {its} | "
              f"{'' if r['compile_s'] is None else format(r['compile_s'], '.1f')} |")
  md += ["", f"Accuracy: {5 * args.acc_per_m} problems (m = 2..6, mixed families, finite boxes) against "
         "the exact optimum (enumeration); error = (f - f*) / max(f*, 1e-12 f(0)) in float64, "
         "(f - f*) / f(0) in float32 (float64 evaluation, float32-rounded data); ok = below "
         "1e-9 / 1e-4, in the box and finite.", "",
         "| solver | ok | error p50 | p99 | max |", "|---|---|---|---|---|"]
  for k, a in results["accuracy"].items():
    md.append(f"| {k} | {100 * a['ok']:.2f} % | {a['p50']:.1e} | {a['p99']:.1e} | {a['max']:.1e} |")
  if results.get("rows"):
    md += rows_table(results["rows"], args.m, args.repeats)
  c = results["control"]
  if c:
    md += ["", f"Control loop: {c['episodes']} sweep episodes x {c['steps']} steps (IBVS, PA10, kinematic "
           "plant); qp_control iterations per step:", "",
           "| start | mean | p50 | p99 | max |", "|---|---|---|---|---|",
           f"| cold | {c['cold']['mean']:.2f} | {c['cold']['p50']:.0f} | {c['cold']['p99']:.0f} | {c['cold']['max']:.0f} |",
           f"| warm (previous step's active set) | {c['warm']['mean']:.2f} | {c['warm']['p50']:.0f} | "
           f"{c['warm']['p99']:.0f} | {c['warm']['max']:.0f} |", "",
           f"Active set unchanged from the previous step: {100 * c['active_set_unchanged']:.1f} % of steps; "
           f"steps with an active bound: {100 * c['steps_with_active_bounds']:.1f} %; warm vs cold: max relative "
           f"difference of qd {c['warm_vs_cold_max_rel_diff']:.1e}, of the objective {c['warm_vs_cold_objective']:.1e}; "
           f"below the iteration cap {100 * c['converged']:.2f} %."]
  with open(os.path.join(args.out, "table.md"), "w") as fh:
    fh.write("\n".join(md) + "\n")
  print("\n".join(md))
  return 0


def main(argv=None) -> int:
  """The command line; bad input ends in one line `python -m experiments.bench_solver: error: ...`, status 2."""
  return _cli.guarded(_main, PROG, argv)


if __name__ == "__main__":
  sys.exit(main())
