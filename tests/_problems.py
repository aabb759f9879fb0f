"""Random box least-squares problem families and an exact enumeration reference.

The reference solves the problem as posed, min 1/2||A x - b||^2 (+ 1/2 damping ||A||_F^2 ||x||^2
when a deliberate damping is given) over a finite box, by enumerating the faces of the box
(SPEC section 4: each variable at its lower bound, free or at its upper bound, 3^n patterns).
"""

import numpy as np

N = 7
M_PAD = 6
OLD_FAMILIES = ("gaussian", "rank", "illcond", "wide", "narrow", "equality")
# colscale: a gaussian problem in mixed units (column j of A times s_j, its box divided by s_j,
#   s spanning 1e-4 .. 1e4): the same problem, so the same optimal objective, in other units.
# lever: tiny lever arms: columns times s_j (1e-4 .. 1e4), boxes unchanged, b = A x_t + noise
#   with x_t a few box widths out, so that the small columns are needed near the optimum.
FAMILIES = OLD_FAMILIES + ("colscale", "lever")
# consistent (not in FAMILIES: its own test): ill-conditioned (as illcond, condition up to 1e8) with
#   b = A x* for x* inside the box, so f* = 0 and f(x) must reach the rounding level of A x.


def _column_scales(rng, n):
  """n scales spanning exactly 8 decades, 1e-4 .. 1e4, log-uniform in between, shuffled."""
  s = np.concatenate([[-4.0, 4.0], rng.uniform(-4, 4, n - 2)])
  return 10.0 ** rng.permutation(s)


def make_problems(rng, count, family, n=N, m_pad=M_PAD):
  """`count` problems of one family; A padded with zero rows to (m_pad, n)."""
  A = np.zeros((count, m_pad, n)); b = np.zeros((count, m_pad))
  lo = np.zeros((count, n)); hi = np.zeros((count, n))
  for i in range(count):
    m = int(rng.integers(2, m_pad + 1))
    Ai = rng.standard_normal((m, n))
    if family == "rank":
      r = int(rng.integers(0, m + 1))
      Ai = rng.standard_normal((m, r)) @ rng.standard_normal((r, n)) if r else np.zeros((m, n))
    elif family in ("illcond", "consistent"):
      U, _, Vt = np.linalg.svd(rng.standard_normal((m, n)), full_matrices=False)
      Ai = (U * np.logspace(0, -rng.uniform(0, 8), m)) @ Vt
    Ai *= 10.0 ** rng.uniform(-2, 2)  # badly scaled
    bi = rng.standard_normal(m) * np.linalg.norm(Ai) * rng.uniform(0.1, 3)
    centre = rng.standard_normal(n) * 0.5
    width = {"wide": rng.uniform(1, 10, n), "narrow": rng.uniform(1e-3, 0.1, n)}.get(
        family, rng.uniform(0.01, 2, n))
    lo_i, hi_i = centre - width, centre + width
    if family == "equality":
      eq = rng.random(n) < 0.3
      hi_i = np.where(eq, lo_i, hi_i)
    if family == "colscale":
      s = _column_scales(rng, n)
      Ai = Ai * s
      lo_i, hi_i = lo_i / s, hi_i / s
    elif family == "lever":
      s = _column_scales(rng, n)
      Ai = Ai * s
      x_t = centre + width * rng.uniform(-3, 3, n)
      bi = Ai @ x_t
      bi = bi + rng.standard_normal(m) * np.abs(bi).mean() * rng.uniform(0, 0.3)
    elif family == "consistent":
      bi = Ai @ (centre + width * rng.uniform(-0.9, 0.9, n))
    A[i, :m] = Ai; b[i, :m] = bi; lo[i] = lo_i; hi[i] = hi_i
  return A, b, lo, hi


def make_families(rng, per_family, families=FAMILIES):
  """(A, b, lo, hi, family index) of `per_family` problems of each family, concatenated."""
  parts = [make_problems(rng, per_family, fam) for fam in families]
  A, b, lo, hi = [np.concatenate(p) for p in zip(*parts)]
  return A, b, lo, hi, np.repeat(np.arange(len(families)), per_family)


def scale_of(lo, hi, x):
  return np.maximum(np.abs(np.concatenate([lo, hi, x], axis=-1)).max(-1), 1e-30)


def _split(a):
  c = a * 134217729.0  # 2^27 + 1: Dekker's split, hi with 26 bits
  hi = c - (c - a)
  return hi, a - hi


def residual(A, x, b):
  """A x - b for A (..., m, n), x (..., n), b (..., m) (broadcast), float64, as if computed in twice
  the precision and rounded once (Ogita-Rump-Oishi Dot2: Dekker's exact products, Knuth's exact
  sums). The plain sum's rounding, eps |A| |x|, is above the residual of a nearly consistent
  ill-conditioned problem's optimum, so float64 objectives of two points near it differ by noise
  (measured: 3e-9 relative between two answers 3e-17 apart, whose exact objectives are equal)."""
  A = np.asarray(A, np.float64); x = np.asarray(x, np.float64)[..., None, :]
  s = -np.asarray(b, np.float64); c = np.zeros_like(s)
  ah, al = _split(A); xh, xl = _split(x)
  with np.errstate(invalid="ignore", over="ignore"):
    for j in range(A.shape[-1]):
      p = A[..., j] * x[..., j]
      e = ((ah[..., j] * xh[..., j] - p) + ah[..., j] * xl[..., j] + al[..., j] * xh[..., j]) + al[..., j] * xl[..., j]
      t = s + p
      bb = t - s
      c = c + (e + ((s - (t - bb)) + (p - bb)))
      s = t
  r = s + c
  return np.where(np.isfinite(r), r, np.einsum("...ij,...j->...i", A, x[..., 0, :]) - b)


def objective(A, b, x, damping=0.0):
  """1/2||A x - b||^2 + 1/2 damping ||A||_F^2 ||x||^2, batched, float64 (the residual accurate to
  its own relative precision: `residual`)."""
  r = residual(A, x, b)
  d = damping * np.sum(A * A, axis=(1, 2))
  return 0.5 * np.sum(r * r, -1) + 0.5 * d * np.sum(x * x, -1)


def objective_error(A, b, x, f_ref, damping=0.0):
  """(f(x) - f*) / max(f*, 1e-12 f(0)): the relative excess objective of x.

  f(0) = 1/2||b||^2 is the objective scale; the floor makes a task realised exactly
  (f* = 0) count as solved to 1e-9 when f(x) <= 1e-21 f(0), a residual of 4.5e-11 ||b||.
  """
  f = objective(A, b, x, damping)
  f0 = 0.5 * np.sum(b * b, -1)
  return (f - f_ref) / np.maximum(np.maximum(f_ref, 1e-12 * f0), 1e-300)


def duality_gap(A, b, lo, hi, x):
  """f(x) minus the Lagrangian dual value at y = A x - b (finite boxes): an upper bound on
  f(x) - f* for any x in the box, computed without cancellation.

  Weak duality: min_{lo<=x<=hi} 1/2||Ax - b||^2 >= D(y) = -1/2||y||^2 - b^T y
  + sum_j min(g_j lo_j, g_j hi_j), g = A^T y, for every y; at y = A x - b,
  f(x) - D(y) = sum_j g_j x_j - min(g_j lo_j, g_j hi_j) >= 0, zero at the optimum.
  """
  y = np.einsum("bij,bj->bi", A, x) - b
  g = np.einsum("bij,bi->bj", A, y)
  return np.sum(g * x - np.minimum(g * lo, g * hi), -1)


def exact_optimum(A, b, lo, hi, damping=0.0):
  """The exact optimum of a batch of box least-squares problems (finite boxes).

  Minimises 1/2||A x - b||^2 (+ 1/2 damping ||A||_F^2 ||x||^2, as extra rows sqrt(d) I) over
  lo <= x <= hi. Some optimal point is basic: its free columns are linearly independent (from
  any optimum, moving along a null direction of the free columns keeps A x, so the objective,
  until a variable reaches its bound). So the optimum is the best of the points obtained, for
  every set S of free variables and every assignment of the others to a bound, by least squares
  on S with a QR factorisation of A_S (Gram-Schmidt, twice, grown one column at a time in a
  depth-first walk over S: 2^n factorisations, each shared by its 2^(n-|S|) bound assignments).
  A candidate counts if it is inside the box up to 1e-12 of the box scale; it is clipped to the
  box, so each candidate's objective is an upper bound on the optimum, and the best one is the
  optimum to rounding. Returns (x, f): (B, n) and (B,).
  """
  A = np.asarray(A, np.float64); b = np.asarray(b, np.float64)
  lo = np.asarray(lo, np.float64); hi = np.asarray(hi, np.float64)
  if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
    raise ValueError("exact_optimum needs finite boxes")
  B, m, n = A.shape
  Aa, ba = A, b
  if damping:
    d = np.sqrt(damping * np.sum(A * A, axis=(1, 2)))
    Aa = np.concatenate([A, d[:, None, None] * np.eye(n)], axis=1)
    ba = np.concatenate([b, np.zeros((B, n))], axis=1)
  tol = 1e-12 * scale_of(lo, hi, np.zeros((B, 0)))[:, None, None]
  best_f = np.full(B, np.inf); best_x = np.clip(np.zeros((B, n)), lo, hi)

  def visit(S, Q, R):
    nonlocal best_f, best_x
    k = len(S)
    fixed = [j for j in range(n) if j not in S]
    # every assignment of the fixed variables to lower (0) / upper (1): (P, n - k)
    pats = (np.arange(2 ** (n - k))[:, None] >> np.arange(n - k)[None, :]) & 1
    xb = np.where(pats[None].astype(bool), hi[:, None, fixed], lo[:, None, fixed])  # (B, P, n-k)
    rhs = ba[:, None, :] - np.einsum("bij,bpj->bpi", Aa[:, :, fixed], xb)  # (B, P, ma)
    x = np.zeros((B, len(pats), n))
    x[..., fixed] = xb
    if k:
      c = np.einsum("bik,bpi->bpk", Q, rhs)
      xs = np.zeros_like(c)
      with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for i in reversed(range(k)):
          t = c[..., i] - np.einsum("bj,bpj->bp", R[:, i, i + 1:], xs[..., i + 1:])
          xs[..., i] = t / R[:, i, i][:, None]
      x[..., S] = xs
      ok = np.all(np.isfinite(xs), -1)
      ok &= np.all((xs >= lo[:, None, S] - tol) & (xs <= hi[:, None, S] + tol), -1)
    else:
      ok = np.ones((B, len(pats)), bool)
    x = np.clip(x, lo[:, None], hi[:, None])
    r = residual(Aa[:, None], x, ba[:, None, :])
    f = np.where(ok, 0.5 * np.sum(r * r, -1), np.inf)
    p = np.argmin(f, -1)
    fp = f[np.arange(B), p]
    better = fp < best_f
    best_f = np.where(better, fp, best_f)
    best_x = np.where(better[:, None], x[np.arange(B), p], best_x)
    # children: add one column with a larger index (each subset visited once)
    for j in range((S[-1] + 1) if S else 0, n):
      if k + 1 > Aa.shape[1]:
        break
      v = Aa[:, :, j].copy()
      rj = np.zeros((B, k + 1))
      for _ in range(2):  # classical Gram-Schmidt, twice (orthogonal to rounding)
        if k:
          h = np.einsum("bik,bi->bk", Q, v)
          v -= np.einsum("bik,bk->bi", Q, h)
          rj[:, :k] += h
      nv = np.linalg.norm(v, axis=-1)
      rj[:, k] = nv
      with np.errstate(divide="ignore", invalid="ignore"):
        q = v / nv[:, None]
      Rn = np.zeros((B, k + 1, k + 1)); Rn[:, :k, :k] = R; Rn[:, :, k] = rj
      visit(S + [j], np.concatenate([Q, q[:, :, None]], -1), Rn)

  visit([], np.zeros((B, Aa.shape[1], 0)), np.zeros((B, 0, 0)))
  return best_x, best_f
