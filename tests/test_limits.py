import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qpjax


def _kw(**over):
  kw = dict(q_min=[-1.0, -2.0], q_max=[1.0, 2.0], v_max=[1.0, 2.0], a_max=[5.0, 6.0])
  kw.update(over)
  return kw


@pytest.mark.parametrize("over, msg", [
    (dict(q_max=[1.0, -3.0]), "joint 1: q_min .* must be < q_max"),
    (dict(v_max=[1.0, 0.0]), "joint 1: v_max .* must be > 0"),
    (dict(a_max=[-5.0, 6.0]), "joint 0: a_max .* must be > 0"),
    (dict(a_min=[-5.0, 1.0]), "joint 1: a_min .* must be < 0"),
    (dict(v_max=[1.0, np.nan]), "joint 1: v_max .* not finite"),
    (dict(q_min=[-1.0, -2.0, -3.0]), "shape mismatch"),
])
def test_invalid_limits_raise_naming_joint_and_field(over, msg):
  with pytest.raises(ValueError, match=msg):
    qpjax.JointLimits(**_kw(**over))
  with pytest.raises(qpjax.QpjaxError):
    qpjax.JointLimits(**_kw(**over))


def test_defaults_broadcast_and_pytree():
  lim = qpjax.JointLimits(q_min=[-1.0, -2.0], q_max=[1.0, 2.0], v_max=1.0, a_max=5.0)
  assert np.allclose(lim.a_min, [-5.0, -5.0]) and lim.v_max.shape == (2,) and lim.n == 2
  leaves = jax.tree.leaves(lim)
  assert len(leaves) == 5
  doubled = jax.tree.map(lambda x: 2 * x, lim)
  assert np.allclose(doubled.a_max, 10.0)
  out = jax.jit(lambda l: l.a_max + 1)(lim)
  assert np.allclose(out, 6.0)
  batched = jax.vmap(lambda s: lim.replace(a_max=lim.a_max * s).a_max)(np.array([1.0, 2.0]))
  assert batched.shape == (2, 2)


# ------------------------------------------------- the constructor under jit / vmap / grad

QMIN = np.array([-1.0, -2.0, -0.5])
QMAX = np.array([1.0, 2.0, 3.0])
VMAX = np.array([1.0, 2.0, 0.5])
AMAX = np.array([5.0, 6.0, 20.0])
H = 0.01


def _fields(lim):
  return [np.asarray(getattr(lim, f)) for f in ("q_min", "q_max", "v_max", "a_max", "a_min")]


def _assert_same(lim, ref):
  assert isinstance(lim, qpjax.JointLimits)
  for f in ("q_min", "q_max", "v_max", "a_max", "a_min"):
    got, want = getattr(lim, f), getattr(ref, f)
    assert got.dtype == want.dtype and got.shape == want.shape, f
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want), err_msg=f)


def test_jit_with_every_field_traced_and_a_min_omitted():
  ref = qpjax.JointLimits(q_min=QMIN, q_max=QMAX, v_max=VMAX, a_max=AMAX)
  build = jax.jit(lambda q0, q1, v, a: qpjax.JointLimits(q_min=q0, q_max=q1, v_max=v, a_max=a))
  lim = build(*map(jnp.asarray, (QMIN, QMAX, VMAX, AMAX)))
  _assert_same(lim, ref)
  np.testing.assert_array_equal(np.asarray(lim.a_min), -AMAX)
  # The bound built from traced limits (used to fail: a_min None inside jit).
  q = jnp.array([0.9, -1.9, 0.0]); qd_prev = jnp.array([0.5, -0.5, 0.1])
  bounds = jax.jit(lambda q0, q1, v, a: qpjax.velocity_bounds(
      qpjax.JointLimits(q_min=q0, q_max=q1, v_max=v, a_max=a), q, qd_prev, H)[:2])
  lo, hi = bounds(*map(jnp.asarray, (QMIN, QMAX, VMAX, AMAX)))
  lo_ref, hi_ref, _ = qpjax.velocity_bounds(ref, q, qd_prev, H)
  np.testing.assert_array_equal(np.asarray(lo), np.asarray(lo_ref))
  np.testing.assert_array_equal(np.asarray(hi), np.asarray(hi_ref))
  # Python scalars mixed with tracers broadcast and are weak, as eagerly.
  mixed = jax.jit(lambda a: qpjax.JointLimits(q_min=-1.0, q_max=jnp.ones(3, jnp.float32), v_max=2.0,
                                              a_max=a))(jnp.full(3, 4.0, jnp.float32))
  eager = qpjax.JointLimits(q_min=-1.0, q_max=jnp.ones(3, jnp.float32), v_max=2.0,
                            a_max=jnp.full(3, 4.0, jnp.float32))
  _assert_same(mixed, eager)
  assert mixed.a_min.dtype == jnp.float32 and mixed.v_max.shape == (3,)


def test_vmap_with_every_field_traced_and_a_min_omitted():
  rng = np.random.default_rng(0)
  B = 8
  q0 = QMIN + rng.uniform(-0.1, 0.1, (B, 3)); q1 = QMAX + rng.uniform(-0.1, 0.1, (B, 3))
  v = VMAX * rng.uniform(0.5, 2, (B, 3)); a = AMAX * rng.uniform(0.5, 2, (B, 3))
  q = rng.uniform(-0.5, 0.5, (B, 3)); qd_prev = rng.uniform(-0.5, 0.5, (B, 3))
  build = lambda *x: qpjax.JointLimits(q_min=x[0], q_max=x[1], v_max=x[2], a_max=x[3])
  out = jax.vmap(build)(*map(jnp.asarray, (q0, q1, v, a)))  # a JointLimits (B, 3) comes out
  assert isinstance(out, qpjax.JointLimits) and out.a_min.shape == (B, 3) and out.n == 3
  np.testing.assert_array_equal(np.asarray(out.a_min), -a)
  f = jax.vmap(lambda *x: qpjax.velocity_bounds(build(*x[:4]), x[4], x[5], H)[:2])
  lo, hi = f(*map(jnp.asarray, (q0, q1, v, a, q, qd_prev)))
  for i in range(B):
    _assert_same(jax.tree.map(lambda x: x[i], out), build(q0[i], q1[i], v[i], a[i]))
    lo_i, hi_i, _ = qpjax.velocity_bounds(build(q0[i], q1[i], v[i], a[i]), q[i], qd_prev[i], H)
    np.testing.assert_allclose(np.asarray(lo[i]), np.asarray(lo_i), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(hi[i]), np.asarray(hi_i), rtol=1e-15)


def test_grad_with_every_field_traced_and_a_min_omitted():
  # At rest mid-range the box is the acceleration box [h a_min, h a_max] = [-h a, h a]:
  # d(sum(hi - lo))/da = 2h per joint, the second h only through the default a_min = -a_max.
  q = jnp.asarray(0.5 * (QMIN + QMAX)); qd_prev = jnp.zeros(3)

  def width(q0, q1, v, a, a_min=None):
    lim = qpjax.JointLimits(q_min=q0, q_max=q1, v_max=v, a_max=a, a_min=a_min)
    lo, hi, _ = qpjax.velocity_bounds(lim, q, qd_prev, H)
    return jnp.sum(hi - lo)

  args = tuple(map(jnp.asarray, (QMIN, QMAX, VMAX * 10, AMAX)))
  grads = jax.grad(width, argnums=(0, 1, 2, 3))(*args)
  np.testing.assert_allclose(np.asarray(grads[3]), 2 * H, rtol=1e-12)
  for g in grads[:3]:
    assert np.all(np.isfinite(np.asarray(g)))
  explicit = jax.grad(lambda a: width(*args[:3], a, -a))(args[3])
  np.testing.assert_allclose(np.asarray(explicit), np.asarray(grads[3]), rtol=1e-15)
  # The same under jit(vmap(grad)).
  g = jax.jit(jax.vmap(jax.grad(width, argnums=3)))(*(jnp.stack([x, x]) for x in args))
  np.testing.assert_allclose(np.asarray(g), 2 * H, rtol=1e-12)


def test_concrete_values_are_validated_even_next_to_tracers():
  # The closed-over jax arrays are concrete while a_max is traced: the position check still runs.
  q_min, q_max = jnp.array([1.0, -1.0]), jnp.array([0.0, 1.0])
  f = jax.jit(lambda a: qpjax.JointLimits(q_min=q_min, q_max=q_max, v_max=1.0, a_max=a).a_min)
  with pytest.raises(qpjax.QpjaxError, match="joint 0: q_min .* must be < q_max"):
    f(jnp.ones(2))
  g = jax.vmap(lambda a: qpjax.JointLimits(q_min=-1.0, q_max=1.0, v_max=[1.0, -1.0], a_max=a).n)
  with pytest.raises(qpjax.QpjaxError, match="joint 1: v_max .* must be > 0"):
    g(jnp.ones((3, 2)))
  # Checks that involve a tracer are skipped (no exceptions inside jit).
  out = jax.jit(lambda a: qpjax.JointLimits(q_min=-1.0, q_max=1.0, v_max=1.0, a_max=a).a_min)(-jnp.ones(2))
  np.testing.assert_array_equal(np.asarray(out), [1.0, 1.0])
  # Shapes are static: checked under jit too.
  with pytest.raises(qpjax.QpjaxError, match="shape mismatch"):
    jax.jit(lambda a: qpjax.JointLimits(q_min=jnp.zeros(3), q_max=1.0, v_max=1.0, a_max=a))(jnp.ones(2))


# ------------------------------------------------------- concrete JAX arrays stay on device


@pytest.mark.parametrize("over, msg", [
    (dict(q_max=[1.0, -3.0]), "joint 1: q_min .* must be < q_max"),
    (dict(v_max=[1.0, 0.0]), "joint 1: v_max .* must be > 0"),
    (dict(a_max=[-5.0, 6.0]), "joint 0: a_max .* must be > 0"),
    (dict(a_min=[-5.0, 1.0]), "joint 1: a_min .* must be < 0"),
    (dict(v_max=[1.0, np.inf]), "joint 1: v_max .* not finite"),
    (dict(a_max=[[5.0, 6.0], [5.0, -6.0]]), "joint 1: a_max .* must be > 0"),  # batched (2, n)
])
def test_invalid_jax_arrays_raise_like_numpy(over, msg):
  kw = {k: jnp.asarray(v) for k, v in _kw(**over).items()}
  with pytest.raises(qpjax.QpjaxError, match=msg):
    qpjax.JointLimits(**kw)


def test_concrete_jax_arrays_are_kept_not_copied():
  kw = {k: jnp.asarray(v) for k, v in _kw(a_min=[-1.0, -2.0]).items()}
  lim = qpjax.JointLimits(**kw)
  for f, x in kw.items():
    assert getattr(lim, f) is x, f  # no NumPy round trip, not even a device copy
  # Scalars, other dtypes and the default a_min are converted with jnp.
  lim = qpjax.JointLimits(q_min=jnp.array([-1.0, -2.0], jnp.float32), q_max=jnp.array([1, 2]),
                          v_max=1.0, a_max=jnp.float32(3.0))
  assert all(isinstance(x, jax.Array) and x.dtype == jnp.float32 and x.shape == (2,)
             for x in jax.tree.leaves(lim))
  assert not any(jax.typeof(x).weak_type for x in jax.tree.leaves(lim))
  np.testing.assert_array_equal(np.asarray(lim.a_min), [-3.0, -3.0])


def test_dtype_promotion_follows_jnp():
  f32 = np.float32
  lim = qpjax.JointLimits(q_min=np.full(2, -1, f32), q_max=np.ones(2, f32), v_max=1.0, a_max=5)
  assert {x.dtype for x in jax.tree.leaves(lim)} == {np.dtype(f32)}  # Python scalars are weak
  lim = qpjax.JointLimits(q_min=[-1, -2], q_max=[1, 2], v_max=1, a_max=5)
  assert {x.dtype for x in jax.tree.leaves(lim)} == {np.dtype(np.float64)}  # ints: default float
  lim = qpjax.JointLimits(q_min=np.full(2, -1, np.float16), q_max=1.0, v_max=1.0, a_max=5.0)
  assert {x.dtype for x in jax.tree.leaves(lim)} == {np.dtype(f32)}  # at least float32
  with pytest.raises(qpjax.QpjaxError, match="v_max must be real"):
    qpjax.JointLimits(q_min=-1.0, q_max=1.0, v_max=np.array([1j]), a_max=5.0)


# ----------------------------------------------------- unflattening never runs the constructor


def test_tree_unflatten_takes_leaves_as_they_are():
  lim = qpjax.JointLimits(**_kw())
  treedef = jax.tree.structure(lim)
  marks = [object() for _ in range(5)]
  odd = jax.tree_util.tree_unflatten(treedef, marks)
  assert isinstance(odd, qpjax.JointLimits) and [getattr(odd, f) for f in
                                                 ("q_min", "q_max", "v_max", "a_max", "a_min")] == marks
  none = jax.tree_util.tree_unflatten(treedef, [None] * 5)
  assert none.a_min is None and none.q_min is None
  # Invalid values and host arrays pass through a tree map untouched (no validation, no conversion).
  flipped = jax.tree.map(lambda x: -x, lim)
  assert float(flipped.q_min[0]) == 1.0 and float(flipped.v_max[0]) == -1.0
  host = jax.tree.map(np.asarray, lim)
  assert all(type(x) is np.ndarray for x in jax.tree.leaves(host))
  paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(lim)[0]]
  assert paths == [".q_min", ".q_max", ".v_max", ".a_max", ".a_min"]
  # The constructor is what validates: replace goes through it.
  with pytest.raises(qpjax.QpjaxError, match="joint 0: v_max"):
    lim.replace(v_max=-1.0)
  assert lim.replace(v_max=3.0).v_max.shape == (2,)


def test_stack_index_scan_and_vmap_over_limits():
  rng = np.random.default_rng(1)
  lims = [qpjax.JointLimits(q_min=-rng.uniform(1, 2, 3), q_max=rng.uniform(1, 2, 3),
                            v_max=rng.uniform(1, 2, 3), a_max=rng.uniform(1, 9, 3)) for _ in range(4)]
  batched = jax.tree.map(lambda *x: jnp.stack(x), *lims)
  assert isinstance(batched, qpjax.JointLimits) and batched.a_min.shape == (4, 3) and batched.n == 3
  for i, l in enumerate(lims):
    _assert_same(jax.tree.map(lambda x: x[i], batched), l)
  q = jnp.zeros(3); qd_prev = jnp.full(3, 0.1)
  lo, hi, _ = jax.vmap(lambda l: qpjax.velocity_bounds(l, q, qd_prev, H))(batched)
  for i, l in enumerate(lims):
    lo_i, hi_i, _ = qpjax.velocity_bounds(l, q, qd_prev, H)
    np.testing.assert_array_equal(np.asarray(hi[i]), np.asarray(hi_i))
    np.testing.assert_array_equal(np.asarray(lo[i]), np.asarray(lo_i))
  # Limits in a scan carry, changed by replace inside the loop, and as a scan output.
  def body(l, s):
    l = l.replace(a_max=l.a_max * s, a_min=l.a_min * s)
    return l, l
  last, seq = jax.lax.scan(body, lims[0], jnp.array([2.0, 0.5, 3.0]))
  assert isinstance(last, qpjax.JointLimits) and isinstance(seq, qpjax.JointLimits)
  np.testing.assert_allclose(np.asarray(last.a_max), 3.0 * np.asarray(lims[0].a_max), rtol=1e-15)
  assert seq.a_min.shape == (3, 3)
  # A jit output is a JointLimits too.
  out = jax.jit(lambda l: jax.tree.map(lambda x: 2 * x, l))(lims[1])
  np.testing.assert_allclose(np.asarray(out.a_min), 2 * np.asarray(lims[1].a_min))
