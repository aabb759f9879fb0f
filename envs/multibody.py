r"""Kinematics and dynamics of a tree of hinge joints in closed form: the small program behind the envs.

MJX is general (free, ball, slide and hinge joints, tendons, constraints, contacts); its kinematics
visits the tree level by level with quaternion helpers and its `mjx.step` runs every pipeline stage, which
makes large XLA programs that take long to compile, most of all under reverse mode (docs/compile_times.md).
The robots of this project are trees of hinge joints with no constraint rows (joints unlimited, contacts
off), actuated by affine joint servos and integrated by semi-implicit Euler. For exactly that class this
module computes the same quantities from the same `mjx.Model` fields (so a replaced payload mass or
timestep acts as it does in MJX), with 3 x 3 rotation matrices and dense Jacobians:

* **Frames** (`frames`): for each body b with parent p, joint axis a (body frame) and anchor offset r,

  .. math:: R_b = R_p R(\mathrm{quat}_b) \, \mathrm{Rot}(a, q_j), \qquad
            x_b = o_j - R_b r, \quad o_j = x_p + R_p \, \mathrm{pos}_b + R_p R(\mathrm{quat}_b) \, r

  (Rodrigues' formula for Rot), as `mjx.kinematics` computes them (``xpos``, ``xmat``, joint ``xaxis``,
  ``xanchor``).
* **Mass matrix** (`mass_matrix`): with :math:`J_{p,b}` the translational Jacobian of body b's centre of
  mass and :math:`J_{\omega,b}` its rotational Jacobian,

  .. math:: M = \sum_b m_b J_{p,b}^T J_{p,b} + J_{\omega,b}^T I_b^w J_{\omega,b} + \mathrm{diag}(\mathrm{armature}).

* **Bias** (`bias`): the Newton-Euler forces of the velocity-product accelerations and gravity,

  .. math:: c = \sum_b J_{p,b}^T m_b (\dot J_{p,b} \dot q - g)
                + J_{\omega,b}^T (I_b^w \dot J_{\omega,b} \dot q + \omega_b \times I_b^w \omega_b),

  with :math:`\dot J \dot q` in closed form from the joint axes' rates :math:`\dot a_j = \omega_j \times a_j`
  and the anchors' velocities (equal to MJX's recursive ``qfrc_bias`` to rounding).
* **Step** (`step`): MuJoCo's actuation (ctrl clamp, gain/bias, force clamp, actuator gravity compensation,
  total joint torque clamp), passive damping, and the Euler integrator with implicit joint damping,

  .. math:: (M + h\,\mathrm{diag}(b)) \ddot q = \tau_{act} - b \dot q - c, \qquad
            \dot q^+ = \dot q + h \ddot q, \quad q^+ = q + h \dot q^+ .

`check_model` raises `QpjaxError` for models outside the class (it names the feature); tests pin every
function to MJX and MuJoCo C (tests/test_multibody.py). Everything is jittable, vmappable and
differentiable; the tree structure is read from the model's static (NumPy) fields, the values from its
traced ones.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from qpjax.errors import QpjaxError

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)


class Frames(NamedTuple):
  """World frames of a configuration (`frames`; the fields of `mjx.Data` of the same name).

  Attributes:
    xpos: (nbody, 3) body origins [m].
    xmat: (nbody, 3, 3) body rotations (world <- body).
    xaxis: (njnt, 3) joint axes (unit, world frame).
    xanchor: (njnt, 3) joint anchors [m].
  """

  xpos: jax.Array
  xmat: jax.Array
  xaxis: jax.Array
  xanchor: jax.Array


class StepData(NamedTuple):
  """The state and outputs of one physics step (`step`; the `mjx.Data` fields of the same name).

  Attributes:
    qpos, qvel: (n,) joint positions and velocities after the step.
    ctrl: (n,) the actuator controls of the step.
    qacc: (n,) MuJoCo's ``qacc`` of the step: M^-1 (qfrc_smooth), the acceleration before the implicit
      damping of the integrator (what `mjx.step` reports).
    qfrc_actuator: (n,) the total joint actuator torque applied (after every clamp) [N m].
  """

  qpos: jax.Array
  qvel: jax.Array
  ctrl: jax.Array
  qacc: jax.Array
  qfrc_actuator: jax.Array


def ancestral_mask(m, body: int) -> np.ndarray:
  """(njnt,) 1.0 where the joint's body is `body` or one of its ancestors (static NumPy)."""
  anc = set()
  b = int(body)
  while b > 0:
    anc.add(b)
    b = int(m.body_parentid[b])
  return np.array([1.0 if int(m.jnt_bodyid[j]) in anc else 0.0 for j in range(m.njnt)])


def body_masks(m) -> np.ndarray:
  """(nbody, njnt) `ancestral_mask` of every body (static NumPy)."""
  return np.stack([ancestral_mask(m, b) for b in range(m.nbody)])


def check_model(m, dynamics: bool = False) -> None:
  """Raises `QpjaxError` unless this module computes the model exactly.

  Kinematics: every joint a hinge, at most one per body, one dof per joint. With ``dynamics``, also: the
  Euler integrator, no constraint rows (no enforced joint limits, no equality constraints, no friction
  loss, contacts disabled or no colliding geom pair), no tendons, no springs, and actuators that are
  joint transmissions with fixed or affine gain, no or affine bias and no activation dynamics.

  Args:
    m: a `mujoco.MjModel` or `mjx.Model`.
    dynamics: also check what `mass_matrix`, `bias` and `step` need.
  """
  bad = []
  jt = np.asarray(m.jnt_type)
  if np.any(jt != _HINGE):
    bad.append(f"joint types {sorted(set(jt.tolist()))} (hinges only, type {_HINGE})")
  jb = np.asarray(m.jnt_bodyid)
  if len(set(jb.tolist())) != len(jb):
    bad.append("a body with several joints")
  if int(m.nv) != int(m.njnt) or int(m.nq) != int(m.njnt):
    bad.append(f"nq = {m.nq}, nv = {m.nv}, njnt = {m.njnt} (one dof per joint)")
  if dynamics:
    if int(m.opt.integrator) != int(mujoco.mjtIntegrator.mjINT_EULER):
      bad.append(f"integrator {int(m.opt.integrator)} (Euler only)")
    if np.any(np.asarray(m.jnt_limited)):
      bad.append("enforced joint limits (constraint rows)")
    if int(m.neq) or int(m.ntendon):
      bad.append("equality constraints or tendons")
    if np.any(np.asarray(m.dof_frictionloss) != 0) or np.any(np.asarray(m.jnt_stiffness) != 0):
      bad.append("joint friction loss or springs")
    unsupported_flags = {"gravity": mujoco.mjtDisableBit.mjDSBL_GRAVITY, "actuation": mujoco.mjtDisableBit.mjDSBL_ACTUATION,
                         "damper": mujoco.mjtDisableBit.mjDSBL_DAMPER, "clampctrl": mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL,
                         "spring": mujoco.mjtDisableBit.mjDSBL_SPRING}
    off = [k for k, v in unsupported_flags.items() if int(m.opt.disableflags) & int(v)]
    if off:
      bad.append(f"disabled {', '.join(off)} (only contact and eulerdamp may be disabled)")
    contact_on = not (int(m.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_CONTACT))
    if contact_on and int(m.ngeom) and np.any(np.asarray(m.geom_contype) | np.asarray(m.geom_conaffinity)):
      bad.append("contacts (enabled, with colliding geoms)")
    if int(m.nu):
      if np.any(np.asarray(m.actuator_trntype) != int(mujoco.mjtTrn.mjTRN_JOINT)):
        bad.append("actuators with non-joint transmissions")
      if np.any(np.asarray(m.actuator_dyntype) != 0):
        bad.append("actuator activation dynamics")
      if np.any(~np.isin(np.asarray(m.actuator_gaintype), (0, 1))) or np.any(
          ~np.isin(np.asarray(m.actuator_biastype), (0, 1))):
        bad.append("actuator gain or bias types other than fixed / affine")
  if bad:
    raise QpjaxError("envs.multibody does not model " + "; ".join(bad))


def _quat_mat(q):
  w, x, y, z = q[0], q[1], q[2], q[3]
  return jnp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _axis_rotation(a, t):
  k = jnp.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]], dtype=a.dtype)
  return jnp.eye(3, dtype=a.dtype) + jnp.sin(t) * k + (1.0 - jnp.cos(t)) * (k @ k)


def frames(m: mjx.Model, q: jax.Array) -> Frames:
  """Every body's and joint's world frame at joint positions q (n,) (as `mjx.kinematics`)."""
  q = jnp.asarray(q, m.body_pos.dtype)
  joint_of = {int(b): j for j, b in enumerate(np.asarray(m.jnt_bodyid))}
  dt = m.body_pos.dtype
  xpos, xmat = [jnp.zeros(3, dt)], [jnp.eye(3, dtype=dt)]
  xaxis, xanchor = [None] * m.njnt, [None] * m.njnt
  for b in range(1, m.nbody):
    p = int(m.body_parentid[b])
    pos = xpos[p] + xmat[p] @ m.body_pos[b]
    rot = xmat[p] @ _quat_mat(m.body_quat[b])
    j = joint_of.get(b)
    if j is not None:
      anchor = pos + rot @ m.jnt_pos[j]
      xaxis[j] = rot @ m.jnt_axis[j]
      xanchor[j] = anchor
      rot = rot @ _axis_rotation(m.jnt_axis[j], q[int(m.jnt_qposadr[j])])
      pos = anchor - rot @ m.jnt_pos[j]
    xpos.append(pos)
    xmat.append(rot)
  return Frames(xpos=jnp.stack(xpos), xmat=jnp.stack(xmat), xaxis=jnp.stack(xaxis), xanchor=jnp.stack(xanchor))


def point_jacobian(fr: Frames, mask, p: jax.Array) -> jax.Array:
  r"""Translational Jacobians of world points p (..., 3) fixed to bodies moved by the joints in mask (..., n)
  (1.0 for the joints ancestral to the point's body, else 0.0): (..., 3, n) with, for hinges,

  .. math:: J[:, j] = \text{mask}_j\, a_j \times (p - o_j)

  (a_j the joint's axis, o_j its anchor, both from ``fr``)."""
  p = jnp.asarray(p)
  jl = jnp.cross(fr.xaxis, p[..., None, :] - fr.xanchor)  # (..., n, 3)
  return jnp.swapaxes(jl * jnp.asarray(mask, jl.dtype)[..., :, None], -1, -2)


class _Bodies(NamedTuple):
  xipos: jax.Array  # (nbody, 3) centres of mass
  jp: jax.Array  # (nbody, 3, n) their translational Jacobians
  jw: jax.Array  # (nbody, 3, n) rotational Jacobians
  inertia: jax.Array  # (nbody, 3, 3) inertia tensors about the centres of mass, world frame


def _bodies(m: mjx.Model, fr: Frames) -> _Bodies:
  mask = jnp.asarray(body_masks(m), fr.xpos.dtype)
  xipos = fr.xpos + jnp.einsum("bij,bj->bi", fr.xmat, m.body_ipos)
  ximat = jnp.einsum("bij,bjk->bik", fr.xmat, jax.vmap(_quat_mat)(m.body_iquat))
  inertia = jnp.einsum("bij,bj,bkj->bik", ximat, m.body_inertia, ximat)
  return _Bodies(xipos=xipos, jp=point_jacobian(fr, mask, xipos), jw=fr.xaxis.T[None] * mask[:, None, :],
                 inertia=inertia)


def _mass(m: mjx.Model, bd: _Bodies) -> jax.Array:
  return (jnp.einsum("b,bin,bim->nm", m.body_mass, bd.jp, bd.jp)
          + jnp.einsum("bin,bij,bjm->nm", bd.jw, bd.inertia, bd.jw) + jnp.diag(m.dof_armature))


def _bias(m: mjx.Model, fr: Frames, bd: _Bodies, qd: jax.Array) -> jax.Array:
  bmask = jnp.asarray(body_masks(m), qd.dtype)
  jmask = bmask[np.asarray(m.jnt_bodyid)]  # (n, n): joint k moves joint j's body
  a, o = fr.xaxis, fr.xanchor
  aq = a * qd[:, None]
  omega_j = jmask @ aq  # angular velocity of each joint's body
  adot = jnp.cross(omega_j, a)
  v_anchor = jnp.einsum("jk,jkc->jc", jmask, jnp.cross(aq[None], o[:, None, :] - o[None]))
  r = bd.xipos[:, None, :] - o[None]  # (nbody, n, 3)
  v_com = jnp.einsum("bk,bkc->bc", bmask, jnp.cross(aq[None], r))
  wq = bmask * qd[None]
  acc = jnp.einsum("bj,bjc->bc", wq, jnp.cross(adot[None], r) + jnp.cross(a[None], v_com[:, None, :] - v_anchor[None]))
  alpha, omega = wq @ adot, wq @ a
  force = m.body_mass[:, None] * (acc - m.opt.gravity[None])
  torque = jnp.einsum("bij,bj->bi", bd.inertia, alpha) + jnp.cross(omega, jnp.einsum("bij,bj->bi", bd.inertia, omega))
  return jnp.einsum("bcn,bc->n", bd.jp, force) + jnp.einsum("bcn,bc->n", bd.jw, torque)


def _gravcomp(m: mjx.Model, bd: _Bodies) -> jax.Array:
  w = -(m.body_mass * m.body_gravcomp)[:, None] * m.opt.gravity[None]
  return jnp.einsum("bcn,bc->n", bd.jp, w)


def mass_matrix(m: mjx.Model, q: jax.Array) -> jax.Array:
  """M(q) (n, n), armature included (as `mjx.full_m` after `mjx.crb`)."""
  return _mass(m, _bodies(m, frames(m, q)))


def bias(m: mjx.Model, q: jax.Array, qd: jax.Array | None = None):
  """(qfrc_bias (n,), qfrc_gravcomp (n,)) at (q, qd) (qd defaults to 0): Coriolis, centrifugal and gravity
  forces (as `mjx.rne`), and the gravity compensation of the bodies' ``gravcomp`` (as MJX's passive stage)."""
  fr = frames(m, q)
  bd = _bodies(m, fr)
  qd = jnp.zeros_like(fr.xaxis[:, 0]) if qd is None else jnp.asarray(qd, fr.xpos.dtype)
  return _bias(m, fr, bd, qd), _gravcomp(m, bd)


def mass_and_bias(m: mjx.Model, q: jax.Array, qd: jax.Array | None = None):
  """(M (n, n), qfrc_bias (n,), qfrc_gravcomp (n,)) at (q, qd) from one pass over the frames
  (`mass_matrix` and `bias` together; qd defaults to 0)."""
  fr = frames(m, q)
  bd = _bodies(m, fr)
  qd = jnp.zeros_like(fr.xaxis[:, 0]) if qd is None else jnp.asarray(qd, fr.xpos.dtype)
  return _mass(m, bd), _bias(m, fr, bd, qd), _gravcomp(m, bd)


def _inf_range(limited, rng):
  inf = jnp.array([-jnp.inf, jnp.inf], rng.dtype)
  return jnp.where(jnp.asarray(limited)[:, None], rng, inf)


def actuation(m: mjx.Model, q, qd, ctrl, qfrc_gravcomp):
  """qfrc_actuator (n,): MuJoCo's actuation stage for joint servos (ctrl clamp, gain and bias, force clamp,
  the actuators' gravity compensation, the total joint torque clamp)."""
  dt = q.dtype
  if not m.nu:
    return jnp.zeros_like(q)
  ctrl = jnp.asarray(ctrl, dt)
  cr = _inf_range(m.actuator_ctrllimited, m.actuator_ctrlrange)
  ctrl = jnp.clip(ctrl, cr[:, 0], cr[:, 1])
  dof = np.asarray(m.actuator_trnid[:, 0])
  gear = m.actuator_gear[:, 0]
  length, vel = gear * q[dof], gear * qd[dof]
  gp, bp = m.actuator_gainprm, m.actuator_biasprm
  affine_gain = jnp.asarray(np.asarray(m.actuator_gaintype) == 1, dt)
  gain = gp[:, 0] + affine_gain * (gp[:, 1] * length + gp[:, 2] * vel)
  bias_on = jnp.asarray(np.asarray(m.actuator_biastype) == 1, dt)
  force = gain * ctrl + bias_on * (bp[:, 0] + bp[:, 1] * length + bp[:, 2] * vel)
  fr = _inf_range(m.actuator_forcelimited, m.actuator_forcerange)
  force = jnp.clip(force, fr[:, 0], fr[:, 1])
  onehot = jnp.asarray(np.eye(m.nv)[dof], dt)  # (nu, nv)
  tau = (gear * force) @ onehot + qfrc_gravcomp * jnp.asarray(m.jnt_actgravcomp, dt)
  ar = _inf_range(m.jnt_actfrclimited, m.jnt_actfrcrange)
  return jnp.clip(tau, ar[:, 0], ar[:, 1])


def passive(m: mjx.Model, qd: jax.Array, qfrc_gravcomp: jax.Array) -> jax.Array:
  """qfrc_passive (n,): joint damping and the gravity compensation not delivered by actuators."""
  return -m.dof_damping * qd + qfrc_gravcomp * (1.0 - jnp.asarray(m.jnt_actgravcomp, qd.dtype))


def step(m: mjx.Model, qpos: jax.Array, qvel: jax.Array, ctrl: jax.Array) -> StepData:
  """One physics step of `m.opt.timestep` (as `mjx.step` on a model `check_model(m, dynamics=True)`
  accepts): actuation, damping, gravity compensation, and the Euler integrator with implicit damping."""
  qpos = jnp.asarray(qpos, m.body_pos.dtype)
  qvel = jnp.asarray(qvel, qpos.dtype)
  M, c, gc = mass_and_bias(m, qpos, qvel)
  tau = actuation(m, qpos, qvel, ctrl, gc)
  f = tau + passive(m, qvel, gc) - c
  h = m.opt.timestep
  qacc_smooth = jnp.linalg.solve(M, f)
  if int(m.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP):
    qacc = qacc_smooth
  else:
    qacc = jnp.linalg.solve(M + jnp.diag(h * m.dof_damping), f)
  qvel1 = qvel + h * qacc
  return StepData(qpos=qpos + h * qvel1, qvel=qvel1, ctrl=jnp.asarray(ctrl, qpos.dtype), qacc=qacc_smooth,
                  qfrc_actuator=tau)
