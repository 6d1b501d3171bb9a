"""Whole-body momentum control for the MJX humanoid.

Realises the DCM law's momentum rate (Eq. 6/8) with joint torques:

1. The wrench the ground must apply about the CoM: the force Σf = l̇_r − m g
   (l̇_r gravity-included, as `dcm.momentum_rate`), whose line through the CoM
   meets the ground at the commanded CMP, and the centroidal moment of the
   attitude law: τ = K_a e − K_L L, which turns the upper body back upright (e
   its rotation vector to upright, L the centroidal angular momentum).
2. Contact forces at the foot corners in contact, from the exact contact-wrench
   QP (`envs.humanoid.contact`): every foot's CoP in its sole, friction and yaw
   torque within the corners' friction pyramids, normal forces ≥ 0. The force
   comes first (the moment rows are weighed down by `moment_lever`), so where the
   CMP lies outside the feet the CoP goes to the sole's edge and the rest of the
   moment turns the upper body: the CMP − CoP offset is angular momentum.
3. Inverse dynamics (`torques`): the accelerations q̈ that satisfy, exactly,
   - the floating base's rows of M q̈ + h = Sᵀτ + J_cᵀ f (so that the contact
     forces are the ones the dynamics produce, whatever τ is),
   - each foot in contact held still (its sole frame's 6-D acceleration
     −J̇q̇, less a PD that presses it flat and holds its yaw where it was put
     down), and each foot in the air on its path (`swing_reference`), level;
   and, of those, best meet the pelvis's orientation PD (an acceleration) and
   a weak joint PD towards the stand pose (a least-squares problem under
   equalities, solved in the equalities' null space: `linalg.equality_qp`).
   Then τ = M q̈ + h − J_cᵀ f on the actuated joints. The waist is left to take
   the moment the feet make, as the pelvis is held.

`envs.humanoid.plant.HumanoidPlant` puts this under the closed loop. Pure JAX
on `mjx.Data`; units N, N·m, m, rad, s.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from dcmjax import dcm
from envs.humanoid import contact, linalg, mjx_adapter


class WholeBodyGains(NamedTuple):
  """Pytree of gains; defaults from `default_gains`."""
  orientation_kp: jax.Array  # (3,) 1/s², the pelvis's roll, pitch, yaw PD (an acceleration)
  orientation_kd: jax.Array  # (3,) 1/s
  attitude_kp: jax.Array     # (3,) N·m/rad: the centroidal moment turning the upper body upright
  momentum_kd: jax.Array     # (3,) 1/s: ... and damping the centroidal angular momentum
  posture_kp: jax.Array      # () 1/s², joint PD towards the stand pose (an acceleration)
  posture_kd: jax.Array      # () 1/s
  posture_weight: jax.Array  # () weight of that task beside the pelvis's orientation, legs
  upper_weight: jax.Array    # () ... and the upper body's joints (the waist): how much of the
                             #   upper body's turn the pelvis shares
  friction: jax.Array        # () μ of the contact QP's pyramids (below the model's 1.0)
  regularisation: jax.Array  # () ε of the contact QP, relative to its columns' scale
  moment_lever: jax.Array    # () m: the contact QP's moment rows are divided by this;
                             #   longer weighs the moment less against the force


def default_gains(dtype=jnp.float32) -> WholeBodyGains:
  f = lambda x: jnp.asarray(x, dtype)
  return WholeBodyGains(f([200.0, 200.0, 100.0]), f([30.0, 30.0, 20.0]),
                        f([60.0, 60.0, 30.0]), f([6.0, 6.0, 6.0]), f(60.0), f(4.0),
                        f(1e-3), f(0.1), f(0.7), f(1e-4), f(10.0))


def rotation_error(quat):
  """Rotation vector (3,) taking the body frame to upright with zero yaw (small angles), rad."""
  w, v = quat[0], quat[1:]
  return -2.0 * jnp.sign(w + 1e-12) * v


def centroidal_momentum(m: mjx.Model, d: mjx.Data):
  """Angular momentum (3,) kg·m²/s about the whole-body CoM: Σ_bodies of MuJoCo's
  com-based inertia times com-based velocity (`cinert`, `cvel`, both about the
  tree's CoM), the angular rows."""
  i, v = d.cinert, d.cvel                          # (nbody, 10), (nbody, 6)
  w, lin = v[:, :3], v[:, 3:]
  inertia = jnp.stack([jnp.stack([i[:, 0], i[:, 3], i[:, 4]], -1),
                       jnp.stack([i[:, 3], i[:, 1], i[:, 5]], -1),
                       jnp.stack([i[:, 4], i[:, 5], i[:, 2]], -1)], -2)
  angular = jnp.einsum("bij,bj->bi", inertia, w) + jnp.cross(i[:, 6:9], lin)
  return jnp.sum(angular, axis=0)


def wrench(m: mjx.Model, d: mjx.Data, idx, momentum_rate, mass, cop, gains: WholeBodyGains):
  """The force (3,) N and the moment (3,) N·m about the CoM the ground should apply.

  The force's line through the CoM meets the ground at the CMP q; with the
  resultant at the CoP p (2,) m, its moment about the CoM is (p − q, 0) × f, the
  centroidal moment of the CMP − CoP offset. The attitude law adds to it.
  """
  force = momentum_rate + jnp.array([0.0, 0.0, mass * dcm.GRAVITY], momentum_rate.dtype)
  com = d.subtree_com[0]
  cmp = com[:2] - com[2] * force[:2] / jnp.maximum(force[2], 1e-6)
  offset = jnp.concatenate([cop - cmp, jnp.zeros(1, cop.dtype)])
  upper = idx.pelvis if idx.torso < 0 else idx.torso
  moment = (jnp.cross(offset, force) + gains.attitude_kp * rotation_error(d.xquat[upper])
            - gains.momentum_kd * centroidal_momentum(m, d))
  return force, moment


def torques(m: mjx.Model, d: mjx.Data, idx, sole, momentum_rate, cop, mass, stand_qpos, active,
            held_yaw, gains: WholeBodyGains, swing=None):
  """Joint torques (J,) that realise `momentum_rate` (3,) N, with the resultant at `cop` (2,) m,
  the feet `active` (2,) down.

  Returns (τ, the momentum rate the distributed contact forces give, Σf + m g,
  their CoP (2,) m, the `contact.Distribution`): the rate differs from the request
  where that is outside the feet's contact wrench cones. It is the DOB's l̇_a
  (Eq. 7); compared with the raw request, saturation would read as a disturbance.

  A foot that is not `active` follows `swing`, (position, velocity,
  acceleration) of its sole centre, each (2, 3) for (right, left), by a PD in
  acceleration, and stays level (None: it holds still).

  Args:
    idx: `envs.humanoid.env.Indices`; sole: (2, P, 3) the points of each foot (right,
      left) where the contact forces act, in its foot site's frame, m (`HumanoidEnv.sole`);
    stand_qpos: (nq,) the posture's target; held_yaw: (2,) rad, the yaw each foot
      that is `active` is held at (where it was put down).
  """
  dtype = momentum_rate.dtype
  com = d.subtree_com[0]
  corners, Jc, (jacp, jacr) = contact_jacobians(m, d, idx, sole)
  in_contact = jnp.repeat(active, sole.shape[1])
  force, moment = wrench(m, d, idx, momentum_rate, mass, cop, gains)
  dist = contact.distribute(force, moment, corners, com, in_contact, gains.friction,
                            gains.regularisation, gains.moment_lever, CONTACT_ITERATIONS)
  f = dist.forces
  M, h = mjx_adapter.full_m(m, d), d.qfrc_bias
  contact_force = Jc.T @ f.reshape(-1)
  # Equalities: the floating base's dynamics (per unit mass), then each foot's 6-D task.
  rows, targets = [M[:6] / mass], [(contact_force[:6] - h[:6]) / mass]
  for k in range(2):
    A, b = _foot_task(m, d, idx, k, jacp[k], jacr[k], active[k], swing, held_yaw[k])
    rows.append(A)
    targets.append(b)
  E, e = jnp.concatenate(rows), jnp.concatenate(targets)
  # Soft tasks: the pelvis's orientation, and the joints' posture.
  pelvis = idx.pelvis
  jacr = mjx_adapter.jac(m, d, d.xpos[pelvis], pelvis)[1].T                    # (3, nv)
  spin = jacr @ d.qvel
  want = gains.orientation_kp * rotation_error(d.xquat[pelvis]) - gains.orientation_kd * spin
  dadr = jnp.asarray(idx.dadr)
  joint = jnp.zeros((dadr.shape[0], m.nv), dtype).at[jnp.arange(dadr.shape[0]), dadr].set(1.0)
  posture = (gains.posture_kp * (stand_qpos[idx.qadr] - d.qpos[idx.qadr])
             - gains.posture_kd * d.qvel[idx.dadr])
  upper = jnp.arange(dadr.shape[0]) >= dadr.shape[0] - idx.upper
  w = jnp.where(upper, gains.upper_weight, gains.posture_weight)[:, None] * joint
  H = jacr.T @ jacr + joint.T @ w + 1e-6 * jnp.eye(m.nv, dtype=dtype)
  g = jacr.T @ want + w.T @ posture
  qacc = linalg.equality_qp(H, g, E, e)
  gravity = jnp.array([0.0, 0.0, mass * dcm.GRAVITY], dtype)
  cop = jnp.sum(f[:, 2:] * corners[:, :2], axis=0) / jnp.maximum(jnp.sum(f[:, 2]), 1e-6)
  return (M @ qacc + h - contact_force)[dadr], jnp.sum(f, axis=0) - gravity, cop, dist


# Newton steps of the contact QP a control step (its default is 16). Its certificate held
# in every control step of 64 rollouts of 2.5 s (pushes of 0–400 N in every direction,
# falls included) from 6 steps on; `tests/test_contact.py` checks this budget on random
# loads with whole feet down, harder than those.
CONTACT_ITERATIONS = 10

SWING_KP, SWING_KD = 400.0, 40.0     # 1/s², 1/s: the swing foot's position
LEVEL_KP, LEVEL_KD = 400.0, 40.0     # the swing foot's orientation (kept level, yaw 0), and
                                     #   a held foot's yaw
HOLD_KP, HOLD_KD = 100.0, 20.0       # 1/s², 1/s: a foot in contact, pressed flat onto the
                                     #   floor (its height and tilt) and its slip damped


def heading(R):
  """The yaw (rad) of a frame with rotation matrix R (3, 3): its x axis's angle about z."""
  return jnp.arctan2(R[1, 0], R[0, 0])


def contact_jacobians(m: mjx.Model, d: mjx.Data, idx, sole):
  """The feet's contact points and their Jacobians.

  Returns (corners (C, 3) m, world frame, for C = 2P, right foot first; their
  translational Jacobians (3C, nv), three rows a corner; each foot site's
  (jacp, jacr), each (2, nv, 3)). A corner at arm r from its foot site moves at
  v + ω × r, so its Jacobian is jacpᵀ − [r]× jacrᵀ: two Jacobians a foot, not one a
  corner. sole: (2, P, 3) the corners in each foot site's frame, m.
  """
  sites = jnp.asarray(idx.foot_sites)
  frames = d.site_xmat[sites].reshape(2, 3, 3)
  arms = jnp.einsum("kij,kpj->kpi", frames, jnp.asarray(sole, frames.dtype))  # (2, P, 3)
  corners = (d.site_xpos[sites][:, None] + arms).reshape(-1, 3)
  jacp, jacr = jax.vmap(lambda p, b: mjx_adapter.jac(m, d, p, b))(
      d.site_xpos[sites], jnp.asarray(m.site_bodyid)[sites])
  Jc = (jnp.swapaxes(jacp, 1, 2)[:, None]
        - jnp.einsum("kpij,kjn->kpin", _skew(arms), jnp.swapaxes(jacr, 1, 2)))  # (2, P, 3, nv)
  return corners, Jc.reshape(-1, m.nv), (jacp, jacr)


def _skew(r):
  """[r]×, (..., 3, 3), for r (..., 3)."""
  x, y, z = r[..., 0], r[..., 1], r[..., 2]
  o = jnp.zeros_like(x)
  return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1),
                    jnp.stack([-y, x, o], -1)], -2)


def _foot_task(m, d, idx, k, jacp, jacr, down, swing, held_yaw):
  """(6, nv) rows and (6,) targets of foot k's sole frame, its site's Jacobians (jacp,
  jacr) each (nv, 3): held if `down` (its yaw at `held_yaw`, rad), else on `swing`."""
  site = idx.foot_sites[k]
  body = jnp.asarray(m.site_bodyid)[site]
  p = d.site_xpos[site]
  jdp, jdr = mjx_adapter.jac_dot(m, d, p, body)
  v, spin = jacp.T @ d.qvel, jacr.T @ d.qvel
  drift = jnp.concatenate([jdp.T @ d.qvel, jdr.T @ d.qvel])
  R = d.site_xmat[site].reshape(3, 3)
  tilt = 0.5 * jnp.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
  turn = jnp.sin(heading(R) - held_yaw)
  hold = -HOLD_KD * jnp.concatenate([v, spin[:2]]) - HOLD_KP * jnp.concatenate(
      [jnp.array([0.0, 0.0, 1.0], p.dtype) * p[2], tilt[:2]])
  hold = jnp.concatenate([hold, -LEVEL_KP * turn[None] - LEVEL_KD * spin[2:]])
  if swing is None:
    return jnp.concatenate([jacp.T, jacr.T]), hold - drift
  position, velocity, acceleration = (x[k] for x in swing)
  path = jnp.concatenate([acceleration + SWING_KP * (position - p) + SWING_KD * (velocity - v),
                          -LEVEL_KP * tilt - LEVEL_KD * spin])
  return jnp.concatenate([jacp.T, jacr.T]), jnp.where(down, hold, path) - drift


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
