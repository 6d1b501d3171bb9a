"""The reduced-order plant: a 3D point mass under the DCM dynamics, ω time-varying.

Dynamics (Eq. 1, 2, 6): ẍ = (ω² − ω̇)(x − r_vrp) + F/m in x, y and z, with
ω = √(g/z) and ω̇ = −½ω ż/z from the CoM height z above the ground, r_vrp =
(CMP x-y, VRP z) and F the external push. With the VRP's z at the CoM height
z stays constant and this is the linear inverted pendulum with constant ω;
otherwise ω varies (the time-varying ω form).

Over one control step the VRP and the push are held, and so is κ = √(ω² − ω̇)
of the step's start. With the effective VRP r = r_vrp − F/(m κ²) the DCM-like
ξ = x + ẋ/κ and its convergent twin ζ = x − ẋ/κ evolve in closed form,

    ξ(t) = e^{κt}(ξ0 − r) + r,   ζ(t) = e^{−κt}(ζ0 − r) + r,

exact for any dt at constant height, and first-order accurate in dt while the
height moves. Positions m, velocities m/s, mass kg, forces N, time s. The
CoP is held in the support polygon and the CMP − CoP offset (angular
momentum) is bounded by `apply_limits`.

The environment (`LipEnv`): two feet, translates of one convex polygon, each
in contact or not; the CoP stays in the support polygon (the stance foot, or
in double support the hull of both, `polygon.sweep`) and |CMP − CoP| stays in
a per-axis box. One control step (`LipEnv.step`), of dt:

  1. the command's contact flags take effect; a foot that comes down lands at
     the command's footstep (a point foot swing: where it is in the air does
     not matter to a point mass);
  2. the commanded CoP is projected on the support polygon and the CMP held
     within the box around it (`apply_limits`);
  3. the CoM moves under that CMP, the command's VRP height and the push
     (`lip_step` with κ);
  4. the observation gets the measured momentum rate l̇ = m ẍ at the start of
     the step, plus optional Gaussian noise.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import dcm, polygon
from envs import push as push_lib


def lip_step(com, com_vel, cmp, push_force, omega, mass, dt):
  """Advances the CoM state by dt under a held CMP (or VRP) and push, exactly.

  Works on any number of axes: (2,) for x-y, (3,) with the VRP's z.

  Args:
    com, com_vel: CoM position (m) and velocity (m/s).
    cmp: the applied CMP or VRP, m.
    push_force: the external force, N.
    omega: () the pendulum's rate, 1/s (√(ω² − ω̇) in the time-varying form); mass: () kg;
      dt: () s.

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
  """The CoP and CMP the plant can realise: the CoP projected on the support
  polygon, and the CMP the point nearest the commanded one within the offset
  box around that CoP.

  Args:
    cop_cmd, cmp_cmd: (2,) commanded CoP and CMP, m.
    support: (N, 2) counter-clockwise support polygon, m.
    cmp_offset_max: (2,) bound on |CMP − CoP| per axis, m.
  """
  cop = polygon.project(cop_cmd, support)
  return cop, cop + jnp.clip(cmp_cmd - cop, -cmp_offset_max, cmp_offset_max)


RIGHT, LEFT = 0, 1


class LipParams(NamedTuple):
  """The plant. Defaults (`default_params`) are THOR's: 59 kg, CoM 0.94 m, 20 × 10 cm feet."""
  mass: jax.Array            # () kg
  height: jax.Array          # () CoM height, m; ω = sqrt(g / height)
  dt: jax.Array              # () control period, s
  foot: jax.Array            # (N, 2) foot corners about the foot's reference point, CCW, m
  cmp_offset_max: jax.Array  # (2,) bound on |CMP − CoP| per axis, m
  ldot_noise: jax.Array | None  # (3,) std of the l̇ measurement noise, N; None: no noise

  @property
  def omega(self):
    return jnp.sqrt(dcm.GRAVITY / self.height)


def default_params(dt=0.005, ldot_noise=0.0, foot_length=0.2, foot_width=0.1,
                   cmp_offset_max=(0.05, 0.05), mass=59.0, height=0.94,
                   dtype=jnp.float32) -> LipParams:
  """Validated plant parameters; ValueError names a bad one."""
  for name, value in (("dt", dt), ("foot_length", foot_length), ("foot_width", foot_width),
                      ("mass", mass), ("height", height)):
    if not np.isfinite(value) or value <= 0:
      raise ValueError(f"{name}: must be a finite number > 0, got {value}")
  b = np.asarray(cmp_offset_max, float)
  if b.shape != (2,) or not np.all(np.isfinite(b)) or np.any(b < 0):
    raise ValueError(f"cmp_offset_max: expected 2 finite numbers ≥ 0, got {cmp_offset_max}")
  noise = np.broadcast_to(np.asarray(ldot_noise, float), (3,))
  if not np.all(np.isfinite(noise)) or np.any(noise < 0):
    raise ValueError(f"ldot_noise: must be ≥ 0, got {ldot_noise}")
  f = lambda x: jnp.asarray(x, dtype)
  return LipParams(f(mass), f(height), f(dt),
                   f(polygon.rectangle((0.0, 0.0), foot_length, foot_width)), f(b),
                   f(noise) if np.any(noise > 0) else None)


class Scenario(NamedTuple):
  """One rollout's initial condition and disturbances (vmap over a batch of them)."""
  push: push_lib.PushSchedule  # (P,) pushes on the CoM
  feet: jax.Array      # (2, 2) right, left foot reference points, m
  contact: jax.Array   # (2,) bool, feet on the ground at t = 0
  com: jax.Array       # (2,) initial CoM x-y, m
  com_vel: jax.Array   # (2,) initial CoM velocity, m/s
  dz: jax.Array        # () initial CoM height minus the plant's height, m
  step_now: jax.Array  # () bool: start a step at t = 0 ...
  stance: jax.Array    # () int32: ... on this foot (RIGHT or LEFT)


class Observation(NamedTuple):
  """What a controller sees: the centroidal state, the feet and the sensed l̇."""
  t: jax.Array         # () s
  com: jax.Array       # (3,) m
  com_vel: jax.Array   # (3,) m/s
  feet: jax.Array      # (2, 2) right, left foot reference points, m
  contact: jax.Array   # (2,) bool
  ldot: jax.Array      # (3,) measured momentum rate, N


class Command(NamedTuple):
  """What a controller asks of the plant for one step."""
  cop: jax.Array       # (2,) desired CoP, m
  cmp: jax.Array       # (2,) desired CMP, m
  vrp_z: jax.Array     # () the VRP's height, m (the CoM height keeps z constant)
  contact: jax.Array   # (2,) bool, desired contact
  footstep: jax.Array  # (2,) where a foot coming down lands, m
  touchdown: jax.Array | None = None  # () s, when it lands (a swing foot's timing)


class State(NamedTuple):
  obs: Observation
  push: push_lib.PushSchedule
  key: jax.Array
  metrics: dict        # realised "cop", "cmp" (2,) m and "push" (3,) N of the last step
  info: dict           # "support": (2N, 2) the support polygon of the last step


def quiet_stance(push: push_lib.PushSchedule, stance_width=0.152, dtype=jnp.float32) -> Scenario:
  """Quiet double stance, feet side by side (paper: centres at y = ±0.076 m), CoM between."""
  half = 0.5 * stance_width
  return Scenario(push, jnp.array([[0.0, -half], [0.0, half]], dtype), jnp.array([True, True]),
                  jnp.zeros(2, dtype), jnp.zeros(2, dtype), jnp.zeros((), dtype),
                  jnp.asarray(False), jnp.asarray(0))


def support_polygon(foot, feet, contact):
  """The support polygon of the feet in contact, (2N, 2) corners (see `polygon.sweep`).

  With no foot in contact it is the right foot's, so shapes stay static; a
  rollout reports that state as a fall.
  """
  base = jnp.where(contact[0] | ~contact[1], 0, 1)
  shift = jnp.where(contact[0] & contact[1], feet[1] - feet[0], 0.0)
  return polygon.sweep(foot + feet[base], shift)


class LipEnv(NamedTuple):
  """The reduced-order plant with the interface the humanoid shares.

  `reset(key, scenario) -> State`, `step(state, command) -> State`; both are
  pure and `jax.vmap` over a batch of states (the params broadcast).
  """
  params: LipParams

  @property
  def robot(self) -> LipParams:
    """What the controller knows of the plant (`dcmjax.rollout` reads it)."""
    return self.params

  def reset(self, key, scenario: Scenario) -> State:
    p = self.params
    dtype = p.mass.dtype
    com = jnp.concatenate([scenario.com.astype(dtype), (p.height + scenario.dz)[None]])
    vel = jnp.concatenate([scenario.com_vel.astype(dtype), jnp.zeros(1, dtype)])
    obs = Observation(jnp.zeros((), dtype), com, vel, scenario.feet.astype(dtype),
                      scenario.contact, jnp.zeros(3, dtype))
    support = support_polygon(p.foot, obs.feet, obs.contact)
    zero2 = jnp.zeros(2, dtype)
    return State(obs, jax.tree.map(lambda x: x.astype(dtype), scenario.push), key,
                 {"cop": zero2, "cmp": zero2, "push": jnp.zeros(3, dtype)},
                 {"support": support})

  def step(self, state: State, command: Command) -> State:
    p, obs = self.params, state.obs
    landing = command.contact & ~obs.contact
    feet = jnp.where(landing[:, None], command.footstep, obs.feet)
    support = support_polygon(p.foot, feet, command.contact)
    cop, cmp = apply_limits(command.cop, command.cmp, support, p.cmp_offset_max)
    force = push_lib.force(state.push, obs.t)
    omega, omega_dot = dcm.omega_from_height(obs.com[2], obs.com_vel[2])
    kappa = jnp.sqrt(jnp.maximum(omega**2 - omega_dot, 1e-6))
    vrp = jnp.concatenate([cmp, command.vrp_z[None]])
    com, vel, ldot = lip_step(obs.com, obs.com_vel, vrp, force, kappa, p.mass, p.dt)
    key = state.key
    if p.ldot_noise is not None:
      key, noise_key = jax.random.split(key)
      ldot = ldot + p.ldot_noise * jax.random.normal(noise_key, (3,), ldot.dtype)
    obs = Observation(obs.t + p.dt, com, vel, feet, command.contact, ldot)
    return State(obs, state.push, key, {"cop": cop, "cmp": cmp, "push": force},
                 {"support": support})
