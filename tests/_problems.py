"""Random box least-squares problem families and an exact enumeration reference."""

import itertools

import numpy as np

N = 7
M_PAD = 6
FAMILIES = ("gaussian", "rank", "illcond", "wide", "narrow", "equality")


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
    elif family == "illcond":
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
    A[i, :m] = Ai; b[i, :m] = bi; lo[i] = lo_i; hi[i] = hi_i
  return A, b, lo, hi


def scale_of(lo, hi, x):
  return np.maximum(np.abs(np.concatenate([lo, hi, x], axis=-1)).max(-1), 1e-30)


def exact_reference(A, b, lo, hi, eps_rel=1e-6):
  """Solve a batch of problems exactly by trying all 3^n lower/free/upper patterns.

  For each pattern the free variables solve the reduced normal equations; the
  pattern whose point satisfies the MCP conditions (smallest natural residual) wins.
  Vectorised over the batch: 3^7 = 2187 batched solves.
  """
  B, m, n = A.shape
  fro2 = np.maximum((A * A).sum((1, 2)), 1e-30)
  eps = eps_rel * fro2
  H = np.einsum("bki,bkj->bij", A, A) + eps[:, None, None] * np.eye(n)
  c = -np.einsum("bki,bk->bi", A, b)
  sigma = fro2 + eps
  best_res = np.full(B, np.inf); best_x = np.zeros((B, n))
  eye = np.eye(n)
  for pat in itertools.product((0, 1, 2), repeat=n):
    pat = np.array(pat)
    free = pat == 1
    xb = np.where(pat == 0, lo, np.where(pat == 2, hi, 0.0))
    Mmat = np.where(free[:, None] & free[None, :], H, 0.0) + np.diag(~free * 1.0)
    rhs = np.where(free, -c - np.einsum("bij,bj->bi", H, xb), xb)
    x = np.linalg.solve(Mmat + 0 * eye, rhs[..., None])[..., 0]
    F = np.einsum("bij,bj->bi", H, x) + c
    res = np.abs(x - np.clip(x - F / sigma[:, None], lo, hi)).max(-1)
    better = res < best_res
    best_res = np.where(better, res, best_res)
    best_x = np.where(better[:, None], x, best_x)
  return best_x, best_res
