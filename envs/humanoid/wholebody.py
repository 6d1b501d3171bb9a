"""Whole-body momentum control for the MJX humanoid.

Realises the DCM law's momentum rate (Eq. 6/8) with joint torques:

1. The wrench the ground must apply about the CoM: force Σf = l̇_r − m g
   (l̇_r gravity-included, as `dcm.momentum_rate`), and a moment that
   regulates the pelvis's orientation (PD on its tilt and yaw, damping its
   angular velocity).
2. Contact forces at the foot corners in contact, each a non-negative mix of
   the four edges of its friction pyramid: min ‖A λ − w‖² + ε‖λ‖², λ ≥ 0, by
   FISTA with a static iteration count (so it jits, vmaps and differentiates).
   The moment rows are weighed down (`moment_lever`), so the force, which
   moves the DCM, comes first.
3. Inverse dynamics (`torques`): accelerations consistent with the floating
   base's dynamics under those forces, with the feet in contact held and a
   swing foot on its path (`swing_reference`), then τ.

`envs.humanoid.plant.HumanoidPlant` puts this under the closed loop. Pure JAX
on `mjx.Data`; units N, N·m, m, rad.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from dcmjax import dcm
from envs.humanoid import mjx_adapter


class WholeBodyGains(NamedTuple):
  """Pytree of gains; defaults from `default_gains`."""
  orientation_kp: jax.Array  # (3,) N·m/rad on the pelvis's roll, pitch, yaw
  orientation_kd: jax.Array  # (3,) N·m·s/rad
  posture_kp: jax.Array      # () 1/s², joint PD towards the stand pose (an acceleration)
  posture_kd: jax.Array      # () 1/s
  posture_weight: jax.Array  # () weight of that task beside the dynamics and contacts
  friction: jax.Array        # () μ used for the pyramid (below the model's 1.0)
  regularisation: jax.Array  # () ε on the pyramid weights
  moment_lever: jax.Array    # () m: the moment rows are divided by this; longer weighs the
                             #   moment less against the force


def default_gains(dtype=jnp.float32) -> WholeBodyGains:
  f = lambda x: jnp.asarray(x, dtype)
  return WholeBodyGains(f([400.0, 400.0, 100.0]), f([40.0, 40.0, 10.0]), f(60.0), f(4.0),
                        f(1e-4), f(0.7), f(1e-4), f(3.0))


def _pyramid(mu):
  """(4, 3) unit edge directions of the friction pyramid about +z."""
  edges = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]) * mu
  d = jnp.concatenate([edges, jnp.ones((4, 1))], axis=1)
  return d / jnp.linalg.norm(d, axis=1, keepdims=True)


def distribute(force, moment, corners, com, active, gains: WholeBodyGains, iterations=100):
  """Contact forces (C, 3) at `corners` (C, 3) whose wrench about `com` best matches.

  Args:
    force, moment: (3,) the desired total force (N) and moment about com (N·m).
    corners: (C, 3) contact points, m; active: (C,) bool, in contact.
  """
  d = _pyramid(gains.friction)                                   # (4, 3)
  arm = corners - com                                            # (C, 3)
  columns_f = jnp.broadcast_to(d, arm.shape[:1] + d.shape)       # (C, 4, 3)
  columns_m = jnp.cross(arm[:, None, :], columns_f)              # (C, 4, 3)
  # The moment rows over a lever arm: at 3 m (default) the momentum rate, which
  # moves the DCM, comes first; orientation gets what the feet leave (at a
  # foot's edge a moment would take CoP authority from the DCM law).
  lever = gains.moment_lever
  A = jnp.concatenate([columns_f, columns_m / lever], axis=-1)   # (C, 4, 6)
  A = jnp.where(active[:, None, None], A, 0.0).reshape(-1, 6).T  # (6, 4C)
  w = jnp.concatenate([force, moment / lever])
  H = A.T @ A
  H = H + gains.regularisation * jnp.mean(jnp.diag(H)) * jnp.eye(A.shape[1])
  g = A.T @ w
  step = 1.0 / (jnp.max(jnp.sum(jnp.abs(H), axis=1)) + 1e-9)    # Gershgorin: ≤ 1 / λ_max
  lam = jnp.zeros(A.shape[1], force.dtype)

  def body(_, carry):  # FISTA on the non-negative weights
    lam, y, t = carry
    new = jnp.maximum(y - step * (H @ y - g), 0.0)
    t_next = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
    return new, new + (t - 1.0) / t_next * (new - lam), t_next

  lam, _, _ = jax.lax.fori_loop(0, iterations, body, (lam, lam, jnp.ones((), force.dtype)))
  return (lam.reshape(-1, 4)[:, :, None] * d).sum(axis=1)        # (C, 3)


def _tilt_error(quat):
  """Rotation vector (3,) taking the pelvis frame to upright, yaw included (small angles)."""
  w, v = quat[0], quat[1:]
  return -2.0 * jnp.sign(w + 1e-12) * v


def torques(m: mjx.Model, d: mjx.Data, idx, momentum_rate, mass, stand_qpos, active,
            gains: WholeBodyGains, swing=None):
  """Leg torques (12,) that realise `momentum_rate` (3,) N with the feet `active` (2,) down.

  Returns (τ, the momentum rate the distributed contact forces give, Σf + m g,
  their CoP (2,) m):
  the two differ when the request is outside the friction pyramids or moves
  the CoP off the feet. That realisable rate is the DOB's l̇_a (Eq. 7);
  compared with the raw request, saturation would read as a disturbance.

  Inverse dynamics with the distributed contact forces f: the accelerations q̈
  are the least-squares solution of
  - the floating base's rows of M q̈ + h = Sᵀτ + J_cᵀ f, which hold whatever τ
    is, so that the contact forces are the ones the dynamics produce;
  - the corners in contact stay put: J_c q̈ + J̇_c q̇ = 0;
  - a joint PD towards the stand pose, weighted by `posture_weight`, for the
    joints the first two leave free (a swing leg);
  then τ = M q̈ + h − J_cᵀ f on the leg joints.

  A foot that is not `active` follows `swing`, (position, velocity,
  acceleration) of its sole centre, each (2, 3) for (right, left), by a PD in
  acceleration, and stays level.

  Args:
    idx: `envs.humanoid.env.Indices`; stand_qpos: (nq,) the posture's target.
  """
  com = d.subtree_com[0]
  corner_ids = idx.corner_sites.reshape(-1)
  corners = d.site_xpos[corner_ids]
  in_contact = jnp.repeat(active, idx.corner_sites.shape[1])
  force = momentum_rate + jnp.array([0.0, 0.0, mass * dcm.GRAVITY], momentum_rate.dtype)
  pelvis = idx.pelvis
  moment = (gains.orientation_kp * _tilt_error(d.xquat[pelvis])
            - gains.orientation_kd * d.cvel[pelvis, :3])
  f = distribute(force, moment, corners, com, in_contact, gains)
  bodies = jnp.asarray(m.site_bodyid)[corner_ids]
  jac = jax.vmap(lambda p, b: mjx_adapter.jac(m, d, p, b)[0])(corners, bodies)       # (C, nv, 3)
  jac_dot = jax.vmap(lambda p, b: mjx_adapter.jac_dot(m, d, p, b))(corners, bodies)
  Jc = jnp.swapaxes(jac, 1, 2).reshape(-1, m.nv)                                # (3C, nv)
  drift = jnp.einsum("cvk,v->ck", jac_dot, d.qvel).reshape(-1)
  M, h = mjx_adapter.full_m(m, d), d.qfrc_bias
  contact = Jc.T @ f.reshape(-1)
  held = jnp.repeat(in_contact, 3).astype(M.dtype)
  dadr = jnp.asarray(idx.dadr)
  joint = jnp.zeros((dadr.shape[0], m.nv), M.dtype).at[jnp.arange(dadr.shape[0]), dadr].set(1.0)
  posture = (gains.posture_kp * (stand_qpos[idx.qadr] - d.qpos[idx.qadr])
             - gains.posture_kd * d.qvel[idx.dadr])
  tasks = [(M[:6] / mass, (contact[:6] - h[:6]) / mass, 1.0),
           (Jc * held[:, None], -drift * held, 1.0),
           (joint, posture, gains.posture_weight)]
  if swing is not None:
    tasks += _swing_tasks(m, d, idx, active, swing)
  normal = sum(w * A.T @ A for A, _, w in tasks) + 1e-8 * jnp.eye(m.nv, dtype=M.dtype)
  qacc = jnp.linalg.solve(normal, sum(w * A.T @ b for A, b, w in tasks))
  gravity = jnp.array([0.0, 0.0, mass * dcm.GRAVITY], f.dtype)
  cop = jnp.sum(f[:, 2:] * corners[:, :2], axis=0) / jnp.maximum(jnp.sum(f[:, 2]), 1e-6)
  return (M @ qacc + h - contact)[dadr], jnp.sum(f, axis=0) - gravity, cop


SWING_KP, SWING_KD = 400.0, 40.0     # 1/s², 1/s: the swing foot's position
LEVEL_KP, LEVEL_KD = 400.0, 40.0     # the swing foot's orientation (kept level)


def _swing_tasks(m, d, idx, active, swing):
  """Acceleration tasks of the feet in the air: sole position, and a level sole."""
  position, velocity, acceleration = swing
  tasks = []
  for k in range(2):
    site = idx.foot_sites[k]
    body = jnp.asarray(m.site_bodyid)[site]
    p = d.site_xpos[site]
    jacp, jacr = mjx_adapter.jac(m, d, p, body)
    jdp = mjx_adapter.jac_dot(m, d, p, body)
    v = jacp.T @ d.qvel
    want = (acceleration[k] + SWING_KP * (position[k] - p) + SWING_KD * (velocity[k] - v)
            - jdp.T @ d.qvel)
    R = d.site_xmat[site].reshape(3, 3)
    tilt = 0.5 * jnp.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    spin = jacr.T @ d.qvel
    level = -LEVEL_KP * tilt - LEVEL_KD * spin
    weight = jnp.where(active[k], 0.0, 1.0)
    tasks += [(jacp.T * weight, want * weight, 1.0), (jacr.T * weight, level * weight, 1.0)]
  return tasks


SWING_HEIGHT = 0.06  # m, the swing foot's apex


def swing_reference(start, target, tau, duration):
  """Sole position, velocity, acceleration (3,) from `start` to `target` (x-y) over `duration`.

  x-y: a minimum-jerk blend; z: 64 h s³(1 − s)³, apex h at mid-swing, level
  with the ground at both ends.
  """
  s = jnp.clip(tau / duration, 0.0, 1.0)
  b = 10 * s**3 - 15 * s**4 + 6 * s**5
  db = 30 * s**2 - 60 * s**3 + 30 * s**4
  ddb = 60 * s - 180 * s**2 + 120 * s**3
  z = 64 * SWING_HEIGHT * s**3 * (1 - s) ** 3
  dz = 64 * SWING_HEIGHT * (3 * s**2 * (1 - s) ** 3 - 3 * s**3 * (1 - s) ** 2)
  ddz = 64 * SWING_HEIGHT * (6 * s * (1 - s) ** 3 - 18 * s**2 * (1 - s) ** 2 + 6 * s**3 * (1 - s))
  delta = target - start
  position = jnp.concatenate([start + delta * b, z[None]])
  velocity = jnp.concatenate([delta * db, dz[None]]) / duration
  acceleration = jnp.concatenate([delta * ddb, ddz[None]]) / duration**2
  return position, velocity, acceleration
