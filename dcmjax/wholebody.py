"""Whole-body momentum control for the MJX humanoid (issue 4, first part: standing).

Realises the DCM law's momentum rate (Eq. 6/8) with joint torques:

1. The wrench the ground must apply about the CoM: force Σf = l̇_r − m g
   (l̇_r gravity-included, as `dcm.momentum_rate`), and a moment that
   regulates the pelvis's orientation (PD on its tilt and yaw, damping its
   angular velocity).
2. Contact forces at the foot corners in contact, each a non-negative mix of
   the four edges of its friction pyramid: min ‖A λ − w‖² + ε‖λ‖², λ ≥ 0, by
   projected gradient with a static iteration count (so it jits, vmaps and
   differentiates).
3. Torques τ = (h − Σ J_iᵀ f_i) on the leg joints (h the bias forces: the
   quasi-static balance of the legs), plus a weak joint PD towards the stand
   pose that holds what the contact forces leave free (hip yaw, knee bend).

Pure JAX on `mjx.Data`; units N, N·m, m, rad.

Status (work in progress, not wired into a command or the tests yet). With
the PI law and the DOB on top, measured on thor_lite:
- it stands for 10 s; the CoM deviates by at most 1.3 cm and ends within 4 mm;
- it holds a 60 N, 0.25 s pelvis push without a step;
- it tracks the commanded momentum rate poorly: rms error 13–18 N standing and
  141–219 N under that push. The quasi-static torques ignore the body's
  accelerations.

The DOB then reads the tracking error as a disturbance (it estimates 260–290 N
for the 60 N push), and that wound-up estimate is what holds the robot: with
k_d = 0 the CoM drifts 6 cm in 3 s standing, and the 60 N push diverges.

A first try at accelerations tracked worse (rms 523 N under the push) and was
dropped: q̈ by least squares on the base's rows of the dynamics, the contact
constraints and the posture, then τ = M q̈ + h − J_cᵀ f. The next step is a
proper acceleration-level controller: one QP on q̈, the contact forces and the
torques together.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx
from mujoco.mjx._src import support

from dcmjax import dcm


class WholeBodyGains(NamedTuple):
  """Pytree of gains; defaults from `default_gains`."""
  orientation_kp: jax.Array  # (3,) N·m/rad on the pelvis's roll, pitch, yaw
  orientation_kd: jax.Array  # (3,) N·m·s/rad
  posture_kp: jax.Array      # () N·m/rad, joint PD towards the stand pose
  posture_kd: jax.Array      # () N·m·s/rad
  friction: jax.Array        # () μ used for the pyramid (below the model's 1.0)
  regularisation: jax.Array  # () ε on the pyramid weights


def default_gains(dtype=jnp.float32) -> WholeBodyGains:
  f = lambda x: jnp.asarray(x, dtype)
  return WholeBodyGains(f([400.0, 400.0, 100.0]), f([40.0, 40.0, 10.0]), f(60.0), f(4.0),
                        f(0.7), f(1e-6))


def _pyramid(mu):
  """(4, 3) unit edge directions of the friction pyramid about +z."""
  edges = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]) * mu
  d = jnp.concatenate([edges, jnp.ones((4, 1))], axis=1)
  return d / jnp.linalg.norm(d, axis=1, keepdims=True)


def distribute(force, moment, corners, com, active, gains: WholeBodyGains, iterations=60):
  """Contact forces (C, 3) at `corners` (C, 3) whose wrench about `com` best matches.

  Args:
    force, moment: (3,) the desired total force (N) and moment about com (N·m).
    corners: (C, 3) contact points, m; active: (C,) bool, in contact.
  """
  d = _pyramid(gains.friction)                                   # (4, 3)
  arm = corners - com                                            # (C, 3)
  columns_f = jnp.broadcast_to(d, arm.shape[:1] + d.shape)       # (C, 4, 3)
  columns_m = jnp.cross(arm[:, None, :], columns_f)              # (C, 4, 3)
  # Scale the moment rows by a typical lever arm so both rows weigh alike.
  lever = 0.1
  A = jnp.concatenate([columns_f, columns_m / lever], axis=-1)   # (C, 4, 6)
  A = jnp.where(active[:, None, None], A, 0.0).reshape(-1, 6).T  # (6, 4C)
  w = jnp.concatenate([force, moment / lever])
  H = A.T @ A + gains.regularisation * jnp.sum(force**2) * jnp.eye(A.shape[1])
  g = A.T @ w
  step = 1.0 / (jnp.trace(H) + 1e-9)                             # ≤ 1 / λ_max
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
            gains: WholeBodyGains):
  """Leg torques (12,) that realise `momentum_rate` (3,) N with the corners in contact.

  Args:
    idx: `envs.humanoid.Indices`; active: (2,) bool, right and left foot in contact.
  """
  com = d.subtree_com[0]
  corner_ids = idx.corner_sites.reshape(-1)
  corners = d.site_xpos[corner_ids]
  in_contact = jnp.repeat(active, idx.corner_sites.shape[1])
  force = momentum_rate + jnp.array([0.0, 0.0, mass * dcm.GRAVITY], momentum_rate.dtype)
  pelvis = idx.pelvis
  omega = d.cvel[pelvis, :3]
  moment = (gains.orientation_kp * _tilt_error(d.xquat[pelvis])
            - gains.orientation_kd * omega)
  f = distribute(force, moment, corners, com, in_contact, gains)
  bodies = jnp.asarray(m.site_bodyid)[corner_ids]
  jacs = jax.vmap(lambda p, b: support.jac(m, d, p, b)[0])(corners, bodies)  # (C, nv, 3)
  generalised = jnp.einsum("cvk,ck->v", jacs, f)
  q, qd = d.qpos[idx.qadr], d.qvel[idx.dadr]
  posture = gains.posture_kp * (stand_qpos[idx.qadr] - q) - gains.posture_kd * qd
  return (d.qfrc_bias - generalised)[idx.dadr] + posture

