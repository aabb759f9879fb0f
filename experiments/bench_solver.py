"""Benchmark of qpjax.solve_box_lsq: throughput and accuracy on random box least squares.

Usage (CPU defaults; writes results/bench_solver/{table.md,results.json}):
  python -m experiments.bench_solver
On a GPU (float32 and float64, up to 4M problems):
  python -m experiments.bench_solver --sizes 1,16384,1048576,4194304 --iters 8,16,28 \
      --peer-max-batch 1048576 --out results/bench_solver_gpu

Random box least-squares problem families (numpy, seeded).

Families (SPEC section 4): Gaussian A, rank-deficient A, ill-conditioned A (condition
number 10^U(0, 8)); m = 2..6 rows, n = 7 variables; narrow or wide boxes, asymmetric
boxes not containing 0, a few lo == hi and a few infinite bounds; b reachable or not.
"""

from __future__ import annotations

import numpy as np

FAMILIES = ("gaussian", "rankdef", "illcond")


def make_problems(rng: np.random.Generator, count: int, m: int, n: int = 7,
                  family: str = "mixed"):
  """`count` problems with m rows: dict of float64 arrays A (count, m, n), b (count, m),
  lo, hi (count, n) and the family index (count,) into FAMILIES."""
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
  lo = np.where(rng.random((count, n)) < 0.03, -np.inf, lo)
  hi = np.where(rng.random((count, n)) < 0.03, np.inf, hi)
  # b = A x* (+ noise) with x* a few box widths out, so several bounds are active
  xs = rng.standard_normal((count, n)) * width * 10.0 ** rng.uniform(-0.5, 1, (count, 1))
  b = np.einsum("bij,bj->bi", A, xs)
  noisy = rng.random(count) < 0.5
  b = b + noisy[:, None] * rng.standard_normal((count, m)) * np.abs(b).mean(1, keepdims=True)
  return dict(A=A, b=b, lo=lo, hi=hi, family=fam)


def box_scale(lo, hi):
  """max finite |lo|, |hi| per problem (the unit of the success threshold)."""
  v = np.concatenate([lo, hi], axis=-1)
  v = np.where(np.isfinite(v), np.abs(v), 0.0)
  return np.maximum(v.max(-1), 1e-30)


def residual64(A, b, lo, hi, x, eps=1e-6):
  """Scaled natural residual (SolveInfo.residual) evaluated in float64, numpy, batched."""
  A = np.asarray(A, np.float64); b = np.asarray(b, np.float64); x = np.asarray(x, np.float64)
  fro2 = np.sum(A * A, axis=(1, 2))
  e = eps * np.maximum(fro2, 1e-30)
  sigma = fro2 + e
  F = np.einsum("bij,bi->bj", A, np.einsum("bij,bj->bi", A, x) - b) + e[:, None] * x
  nat = x - np.clip(x - F / sigma[:, None], lo, hi)
  return np.abs(nat).max(-1)


# ---------------------------------------------------------------------------
# The benchmark.

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402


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


def _time(f, args, repeats, budget_s=20.0):
  """Best wall time of f(*args) over repeats (after one compile call) and the compile time."""
  import jax
  t = time.perf_counter(); jax.block_until_ready(f(*args)); tc = time.perf_counter() - t
  best = float("inf"); t_all = time.perf_counter()
  for _ in range(repeats):
    t = time.perf_counter(); jax.block_until_ready(f(*args)); best = min(best, time.perf_counter() - t)
    if time.perf_counter() - t_all > budget_s:
      break
  return best, tc


def _limits_and_state(rng, B, n, dt):
  import jax.numpy as jnp
  import qpjax
  qmax = rng.uniform(1.0, 3.0, (B, n))
  lim = qpjax.JointLimits(q_min=jnp.asarray(-qmax, dt), q_max=jnp.asarray(qmax, dt),
                          v_max=jnp.asarray(rng.uniform(0.5, 2.0, (B, n)), dt),
                          a_max=jnp.asarray(rng.uniform(5.0, 20.0, (B, n)), dt))
  q = jnp.asarray(rng.uniform(-1, 1, (B, n)) * qmax, dt)
  qd = jnp.asarray(rng.uniform(-0.5, 0.5, (B, n)), dt)
  return lim, q, qd


def _peer_solvers(dt, eps):
  """name -> batched numpy solver(A, b, lo, hi) for the installed peers."""
  import jax
  import jax.numpy as jnp
  peers = {}

  def qp_data(A, b):
    fro2 = jnp.sum(A * A)
    H = A.T @ A + eps * jnp.maximum(fro2, 1e-30) * jnp.eye(A.shape[1], dtype=A.dtype)
    return H, -(A.T @ b)

  try:
    import daqp
    import ctypes  # noqa: F401

    def daqp_loop(A, b, lo, hi):
      out = np.zeros(lo.shape)
      for k in range(A.shape[0]):
        fro2 = np.sum(A[k] * A[k])
        H = A[k].T @ A[k] + eps * max(fro2, 1e-30) * np.eye(A.shape[2])
        f = -(A[k].T @ b[k])
        x, *_ = daqp.solve(H, f, np.zeros((0, A.shape[2])), np.clip(hi[k], -1e30, 1e30),
                           np.clip(lo[k], -1e30, 1e30), np.zeros(A.shape[2], dtype=np.intc))
        out[k] = np.clip(x, lo[k], hi[k])  # daqp's bounds hold to its primal_tol
      return out
    peers["daqp (C, Python loop)"] = ("loop", daqp_loop)
  except ImportError:
    pass
  try:
    import qpax

    def one(A, b, lo, hi):
      H, c = qp_data(A, b)
      n = A.shape[1]
      big = 1e6 * jnp.maximum(jnp.max(jnp.where(jnp.isfinite(hi), jnp.abs(hi), 0.0)), 1.0)
      G = jnp.concatenate([jnp.eye(n, dtype=A.dtype), -jnp.eye(n, dtype=A.dtype)])
      h = jnp.concatenate([jnp.minimum(hi, big), -jnp.maximum(lo, -big)])
      # lo == hi: qpax needs a strict interior; widen by a hair and clip afterwards
      h = h + jnp.concatenate([jnp.where(hi == lo, 1e-12 * big, 0.0)] * 2)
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


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0] + " Throughput and accuracy of "
                               "qpjax.solve_box_lsq (and qp_control) against peers.")
  ap.add_argument("--sizes", default="1,1024,16384",
                  help="comma-separated batch sizes (GPU: e.g. 1,16384,1048576,4194304)")
  ap.add_argument("--dtypes", default="float64,float32")
  ap.add_argument("--iters", default="28", help="comma-separated iteration counts")
  ap.add_argument("--m", type=int, default=4, help="task rows of the throughput problems")
  ap.add_argument("--acc-per-m", type=int, default=400,
                  help="accuracy problems per m = 2..6 (mixed families)")
  ap.add_argument("--repeats", type=int, default=3)
  ap.add_argument("--peers", default="auto", help="'auto' (installed ones), 'none'")
  ap.add_argument("--peer-max-batch", type=int, default=16384,
                  help="largest batch timed for jax peers (daqp loop: 2000, rate extrapolated)")
  ap.add_argument("--out", default="results/bench_solver")
  ap.add_argument("--seed", type=int, default=0)
  args = ap.parse_args(argv)

  import jax
  jax.config.update("jax_enable_x64", True)
  import jax.numpy as jnp
  from tqdm import tqdm
  import qpjax
  from qpjax.solver import DEFAULT_EPS

  sizes = [int(s) for s in args.sizes.split(",")]
  dtypes = args.dtypes.split(",")
  iters_list = [int(s) for s in args.iters.split(",")]
  n = 7
  rng = np.random.default_rng(args.seed)
  acc_sets = [make_problems(rng, args.acc_per_m, m) for m in range(2, 7)]
  thr = make_problems(rng, max(sizes), args.m)
  lim_state = {}
  rows = []
  tol = {"float64": 1e-9, "float32": 1e-4}

  def accuracy(solve_np, dt):
    rs = []
    for P in acc_sets:
      x = np.asarray(solve_np(*[P[k].astype(dt) for k in ("A", "b", "lo", "hi")]), np.float64)
      r = residual64(P["A"].astype(dt), P["b"].astype(dt), P["lo"].astype(dt), P["hi"].astype(dt), x)
      r = r / box_scale(P["lo"], P["hi"])
      inbox = (x >= P["lo"].astype(dt)) & (x <= P["hi"].astype(dt)) & np.isfinite(x)
      rs.append(np.where(inbox.all(1), r, np.inf))
    r = np.concatenate(rs)
    return r

  jobs = [(d, K) for d in dtypes for K in iters_list]
  peers_done = set()
  for d, K in tqdm(jobs, desc="configs"):
    dt = np.dtype(d)
    solve1 = lambda A, b, lo, hi: qpjax.solve_box_lsq(A, b, lo, hi, iters=K)[0]
    fv = jax.jit(jax.vmap(solve1))
    r = accuracy(lambda *a: fv(*[jnp.asarray(v) for v in a]), dt)
    acc = dict(frac=float(np.mean(r < tol[d])), p50=float(np.median(r)), p9999=float(np.quantile(r, 0.9999)),
               max=float(r.max()))
    ctl = jax.jit(jax.vmap(lambda lim, q, qd, A, b: qpjax.qp_control(lim, q, qd, A, b, 0.01, iters=K)[0]))
    for B in tqdm(sizes, desc=f"{d} K={K}", leave=False):
      A, b, lo, hi = [jnp.asarray(thr[k][:B].astype(dt)) for k in ("A", "b", "lo", "hi")]
      if B == 1:
        f1 = jax.jit(solve1)
        ts, tc = _time(f1, (A[0], b[0], lo[0], hi[0]), max(args.repeats, 50))
      else:
        ts, tc = _time(fv, (A, b, lo, hi), args.repeats)
      if (B, d) not in lim_state:
        lim_state[(B, d)] = _limits_and_state(np.random.default_rng(1), B, n, dt)
      lim, q, qd = lim_state[(B, d)]
      tq, _ = _time(ctl, (lim, q, qd, A, b), args.repeats)
      rows.append(dict(solver="qpjax", dtype=d, iters=K, B=B, m=args.m, solve_per_s=B / ts,
                       control_per_s=B / tq, compile_s=tc, acc=acc))
    if args.peers != "none" and d not in peers_done:
      peers_done.add(d)
      for name, (kind, fp) in tqdm(_peer_solvers(dt, DEFAULT_EPS).items(), desc="peers", leave=False):
        if kind == "loop" and d != "float64":
          continue
        if kind == "loop":
          r = accuracy(fp, dt)
          Bt = min(2000, max(sizes))
          a = [thr[k][:Bt] for k in ("A", "b", "lo", "hi")]
          t = time.perf_counter(); fp(*a); ts = time.perf_counter() - t
          rate = {B: Bt / ts for B in sizes}
        else:
          r = accuracy(lambda *a: fp(*[jnp.asarray(v) for v in a]), dt)
          rate = {}
          for B in sizes:
            if B > args.peer_max_batch:
              continue
            a = [jnp.asarray(thr[k][:B].astype(dt)) for k in ("A", "b", "lo", "hi")]
            ts, _ = _time(fp, a, args.repeats)
            rate[B] = B / ts
        acc = dict(frac=float(np.mean(r < tol[d])), p50=float(np.median(r)),
                   p9999=float(np.quantile(r, 0.9999)), max=float(r.max()))
        for B, v in rate.items():
          rows.append(dict(solver=name, dtype=d, iters=None, B=B, m=args.m, solve_per_s=v,
                           control_per_s=None, compile_s=None, acc=acc))

  meta = dict(device=_device_name(jax), backend=jax.default_backend(), jax=jax.__version__,
              date=datetime.datetime.now().isoformat(timespec="seconds"),
              load_avg=os.getloadavg() if hasattr(os, "getloadavg") else None,
              n=n, acc_problems=5 * args.acc_per_m, tolerance=tol, argv=vars(args))
  os.makedirs(args.out, exist_ok=True)
  with open(os.path.join(args.out, "results.json"), "w") as f:
    json.dump(dict(meta=meta, rows=rows), f, indent=1)
  md = [f"Device: {meta['device']}; jax {meta['jax']}; {meta['date']}; load average {meta['load_avg']}",
        "",
        f"Throughput: m = {args.m}, n = {n}, mixed families. Accuracy: {5 * args.acc_per_m} problems, "
        "m = 2..6, mixed families; residual = scaled natural residual (f64 evaluation) / box scale; "
        "'ok' = fraction below 1e-9 (float64) or 1e-4 (float32), in the box and finite.",
        "",
        "| solver | dtype | K | B | solve problems/s | bounds+solve (qp_control) /s | ok | residual p50 | p99.99 | max |",
        "|---|---|---|---|---|---|---|---|---|---|"]
  for r in rows:
    a = r["acc"]
    md.append(f"| {r['solver']} | {r['dtype']} | {r['iters'] or ''} | {r['B']} | {r['solve_per_s']:.3g} | "
              f"{'' if r['control_per_s'] is None else format(r['control_per_s'], '.3g')} | "
              f"{100 * a['frac']:.2f}% | {a['p50']:.1e} | {a['p9999']:.1e} | {a['max']:.1e} |")
  with open(os.path.join(args.out, "table.md"), "w") as f:
    f.write("\n".join(md) + "\n")
  print("\n".join(md))


if __name__ == "__main__":
  main()
