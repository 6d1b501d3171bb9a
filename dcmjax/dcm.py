"""Divergent component of motion: definitions and closed forms (paper Sec. II).

All functions are pure and work on the last axis of their arguments, so they
broadcast over any batch shape and compose with `jax.vmap`, `jax.jit` and
`jax.grad`. Positions are in m, velocities in m/s, ω in 1/s, forces in N,
torques in N·m, mass in kg. The world z axis points up; the ground is z = 0.
"""

import jax.numpy as jnp

GRAVITY = 9.81  # m/s², the paper's g


def omega_from_height(dz_com, dz_com_dot=0.0, gravity=GRAVITY):
  """ω(t) = sqrt(g / Δz_com) and its rate ω̇ (Eq. 1).

  Args:
    dz_com: CoM height above the VRP's ground reference, m (> 0).
    dz_com_dot: its rate of change, m/s.
    gravity: g, m/s².

  Returns:
    (omega, omega_dot) in 1/s and 1/s². ω̇ = −½ ω Δż/Δz.
  """
  omega = jnp.sqrt(gravity / dz_com)
  return omega, -0.5 * omega * dz_com_dot / dz_com


def effective_omega(omega, omega_dot=0.0):
  """ω − ω̇/ω, the DCM's divergence rate in the time-varying form (Eq. 2, 5)."""
  return omega - omega_dot / omega


def dcm(com, com_vel, omega):
  """ξ = x + ẋ/ω (Eq. 1). `omega` broadcasts against the last axis."""
  return com + com_vel / jnp.expand_dims(omega, -1)


def dcm_rate(xi, vrp, omega, omega_dot=0.0):
  """ξ̇ = (ω − ω̇/ω)(ξ − r_vrp) (Eq. 2; ω̇ = 0 gives the invariant form)."""
  return jnp.expand_dims(effective_omega(omega, omega_dot), -1) * (xi - vrp)


def com_accel(com, vrp, omega, omega_dot=0.0):
  """ẍ = (ω² − ω̇)(x − r_vrp): the CoM dynamics the VRP encodes (Eq. 6 / m)."""
  return jnp.expand_dims(omega**2 - omega_dot, -1) * (com - vrp)


def momentum_rate(com, vrp, omega, mass, omega_dot=0.0):
  """l̇ = m (ω² − ω̇)(x − r_vrp), N (Eq. 6). Gravity included: l̇ = Σf_c + m g."""
  return mass * com_accel(com, vrp, omega, omega_dot)


def vrp_from_momentum_rate(com, ldot, omega, mass, omega_dot=0.0):
  """The inverse of Eq. 6: r_vrp = x − l̇ / (m (ω² − ω̇))."""
  return com - ldot / jnp.expand_dims(mass * (omega**2 - omega_dot), -1)


def vrp_from_ecmp(ecmp, dz_com):
  """r_vrp = r_ecmp + [0, 0, Δz_com] (Eq. 3)."""
  return ecmp + _up(dz_com, ecmp)


def ecmp_from_vrp(vrp, dz_com):
  """The inverse of Eq. 3."""
  return vrp - _up(dz_com, vrp)


def ecmp_from_forces(com, contact_force, omega, mass):
  """r_ecmp = x − Σf_c / (m ω0²) (Eq. 4, first form). `contact_force` is Σf_c, N."""
  return com - contact_force / jnp.expand_dims(mass * omega**2, -1)


def ecmp_from_cop(cop, torque, mass, gravity=GRAVITY):
  """r_ecmp = r_cop + [τ_y, −τ_x, 0] / (m g) (Eq. 4, second form).

  Args:
    cop: (..., 3) CoP, m.
    torque: (..., 3) the centroidal torque τ, N·m (only τ_x, τ_y enter).
  """
  tx, ty = torque[..., 0], torque[..., 1]
  shift = jnp.stack([ty, -tx, jnp.zeros_like(tx)], axis=-1)
  return cop + shift / jnp.expand_dims(jnp.asarray(mass * gravity), -1)


def cop_from_ecmp(ecmp, torque, mass, gravity=GRAVITY):
  """The inverse of Eq. 4's second form: the CoP that, with τ, gives this eCMP."""
  tx, ty = torque[..., 0], torque[..., 1]
  shift = jnp.stack([ty, -tx, jnp.zeros_like(tx)], axis=-1)
  return ecmp - shift / jnp.expand_dims(jnp.asarray(mass * gravity), -1)


def dcm_at(xi0, vrp, omega, t):
  """ξ(t) = e^{ωt}(ξ0 − r_vrp) + r_vrp under a constant VRP (Eq. 10)."""
  growth = jnp.expand_dims(jnp.exp(omega * t), -1)
  return growth * (xi0 - vrp) + vrp


def vrp_for_transition(xi0, xi_t, omega, t):
  """The constant VRP that takes ξ0 to ξ_t in time t > 0 (Eq. 10 inverted).

  r_vrp = (ξ_t − e^{ωt} ξ0) / (1 − e^{ωt}).
  """
  growth = jnp.expand_dims(jnp.exp(omega * t), -1)
  return (xi_t - growth * xi0) / (1.0 - growth)


def com_at(com0, xi0, vrp, omega, t):
  """CoM under a constant VRP with ẋ = ω(ξ − x) and ξ from Eq. 10, m.

  x(t) = r + ½(ξ0 − r) e^{ωt} + (x0 − r − ½(ξ0 − r)) e^{−ωt}.
  """
  w = jnp.expand_dims(omega * t, -1)
  half = 0.5 * (xi0 - vrp)
  return vrp + half * jnp.exp(w) + (com0 - vrp - half) * jnp.exp(-w)


def _up(dz, like):
  dz = jnp.asarray(dz, dtype=like.dtype)
  zeros = jnp.zeros_like(dz)
  return jnp.stack([zeros, zeros, dz], axis=-1)
