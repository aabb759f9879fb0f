import jax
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
