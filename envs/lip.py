"""The reduced-order plant: a point mass at constant height under the LIP/DCM dynamics.

Horizontal dynamics (Eq. 2–4 with constant ω): ẍ = ω²(x − r_cmp) + F/m, with
F the external push. Over one control step the CMP and the push are held, so
with the effective VRP r = r_cmp − F/(m ω²) the DCM ξ = x + ẋ/ω and its
convergent twin ζ = x − ẋ/ω evolve in closed form:

    ξ(t) = e^{ωt}(ξ0 − r) + r,   ζ(t) = e^{−ωt}(ζ0 − r) + r,

which makes the step exact for any dt. Positions m, velocities m/s, mass kg,
forces N, time s. The CoP is held in the support polygon and the CMP − CoP
offset (angular momentum) is bounded by `apply_limits`.
"""

import jax.numpy as jnp

from dcmjax import polygon


def lip_step(com, com_vel, cmp, push_force, omega, mass, dt):
  """Advances the x-y CoM state by dt under a held CMP and push, exactly.

  Args:
    com, com_vel: (2,) x-y CoM position (m) and velocity (m/s).
    cmp: (2,) the applied CMP, m.
    push_force: (2,) the external horizontal force, N.
    omega: () 1/s; mass: () kg; dt: () s.

  Returns:
    (com, com_vel, ldot): the new state and the momentum rate m ẍ (2,) N at
    the start of the step (what a force sensor measures then).
  """
  vrp = cmp - push_force / (mass * omega**2)
  xi = com + com_vel / omega
  zeta = com - com_vel / omega
  xi = jnp.exp(omega * dt) * (xi - vrp) + vrp
  zeta = jnp.exp(-omega * dt) * (zeta - vrp) + vrp
  ldot = mass * omega**2 * (com - cmp) + push_force
  return 0.5 * (xi + zeta), 0.5 * omega * (xi - zeta), ldot


def apply_limits(cop_cmd, cmp_cmd, support, cmp_offset_max):
  """The CoP and CMP the plant can realise: CoP in the support polygon, offset clamped.

  Args:
    cop_cmd, cmp_cmd: (2,) commanded CoP and CMP, m.
    support: (N, 2) counter-clockwise support polygon, m.
    cmp_offset_max: (2,) bound on |CMP − CoP| per axis, m.
  """
  cop = polygon.project(cop_cmd, support)
  offset = jnp.clip(cmp_cmd - cop_cmd, -cmp_offset_max, cmp_offset_max)
  return cop, cop + offset
