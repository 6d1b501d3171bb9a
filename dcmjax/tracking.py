"""DCM tracking (Eq. 5–6) and the momentum disturbance observer (Sec. III, Eq. 7–9).

Each piece is `(params, state, inputs) -> (outputs, state)` on pytrees, with
per-axis (x, y, z) gains, so `jax.grad` reaches every gain and `jax.vmap` runs
a batch. Units: m, m/s, s, 1/s, kg, N.

Anti-windup rule (Eq. 5's integral): the integral ∫(ξ_r − ξ) dt is advanced
by forward Euler and then clamped per axis to ±`integral_limit` (m·s), so the
integral term k_Ξ ∫ can never shift the VRP by more than
k_Ξ·integral_limit / (ω − ω̇/ω). The VRP uses the updated integral.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dcmjax import dcm


class PIGains(NamedTuple):
  """Gains of Eq. 5 per axis (x, y, z). Paper: k_ξ = (2, 2, 7.5), k_Ξ = 0.75."""
  k_xi: jax.Array          # (3,) 1/s
  k_int: jax.Array         # (3,) 1/s²
  integral_limit: jax.Array  # (3,) m·s, the anti-windup clamp


class DOBParams(NamedTuple):
  """Momentum disturbance observer (Sec. III). Paper: deadband (3, 5, 20) N, k_d = 0.7 in z.

  `smoothing` (ours) softens the deadband's corners for gradients (`dob_estimate`);
  None, the default, is the paper's hard deadband.
  """
  cutoff: jax.Array    # () or (3,) low-pass cutoff, Hz
  deadband: jax.Array  # (3,) N
  k_d: jax.Array       # (3,) gain on the estimate (0 disables the DOB)
  smoothing: jax.Array | None = None  # () or (3,) N, width of the softened corners


class PIState(NamedTuple):
  integral: jax.Array  # (3,) ∫(ξ_r − ξ) dt, m·s


class DOBState(NamedTuple):
  filtered: jax.Array  # (3,) low-passed l̇ − l̇_a, N


class DCMRef(NamedTuple):
  """The DCM reference and the plant's ω at one instant."""
  xi: jax.Array        # (3,) ξ_r, m
  xi_dot: jax.Array    # (3,) ξ̇_r, m/s
  omega: jax.Array     # () 1/s
  omega_dot: jax.Array  # () 1/s²


def paper_pi_gains(dtype=jnp.float32) -> PIGains:
  return PIGains(k_xi=jnp.array([2.0, 2.0, 7.5], dtype), k_int=jnp.full(3, 0.75, dtype),
                 integral_limit=jnp.full(3, 0.1, dtype))


def paper_dob_params(dtype=jnp.float32) -> DOBParams:
  """The paper gives the deadband and k_d = 0.7 in z; x-y use k_d = 1 (full
  compensation) and the cutoff is ours (20 Hz): the paper states neither."""
  return DOBParams(cutoff=jnp.asarray(20.0, dtype), deadband=jnp.array([3.0, 5.0, 20.0], dtype),
                   k_d=jnp.array([1.0, 1.0, 0.7], dtype))


def init_pi(dtype=jnp.float32) -> PIState:
  return PIState(jnp.zeros(3, dtype))


def init_dob(dtype=jnp.float32) -> DOBState:
  return DOBState(jnp.zeros(3, dtype))


def _pi_update(gains: PIGains, state: PIState, xi, ref: DCMRef, dt):
  """PI(ξ) of Eq. 5 with the clamped integral; returns (PI term in m/s, state)."""
  error = ref.xi - xi
  integral = jnp.clip(state.integral + error * dt, -gains.integral_limit, gains.integral_limit)
  return gains.k_xi * error + gains.k_int * integral, PIState(integral)


def dcm_pi(gains: PIGains, state: PIState, xi, ref: DCMRef, dt, disturbance_term=0.0):
  """The VRP of the PI DCM law, Eq. 5 (Eq. 9 with `disturbance_term`).

  r_vrp = ξ − (ξ̇_r + PI(ξ) − disturbance_term) / (ω − ω̇/ω).

  Args:
    gains: `PIGains`.
    state: `PIState`.
    xi: (3,) the DCM estimate, m.
    ref: `DCMRef`.
    dt: control period, s.
    disturbance_term: (3,) k_d l̇_d / (m ω) of Eq. 9, m/s (0 for Eq. 5).

  Returns:
    (vrp (3,) m, new state).
  """
  pi, state = _pi_update(gains, state, xi, ref, dt)
  rate = dcm.effective_omega(ref.omega, ref.omega_dot)
  return xi - (ref.xi_dot + pi - disturbance_term) / rate, state


def momentum_rate_law(gains: PIGains, state: PIState, com_vel, xi, ref: DCMRef, mass, dt,
                      compensation=0.0):
  """The desired momentum rate in the momentum form, Eq. 8.

  l̇_r = m ω (ξ̇_r − (1 − ω̇/ω²) ẋ + PI(ξ)) − compensation, with
  compensation = k_d l̇_d (N; 0 gives Eq. 6 of the plain PI law).

  Returns:
    (l̇_r (3,) N, new state).
  """
  pi, state = _pi_update(gains, state, xi, ref, dt)
  omega, omega_dot = ref.omega, ref.omega_dot
  ldot = mass * omega * (ref.xi_dot - (1.0 - omega_dot / omega**2) * com_vel + pi)
  return ldot - compensation, state


def dob_update(params: DOBParams, state: DOBState, measured_ldot, commanded_ldot, dt):
  """One step of the momentum disturbance observer (Eq. 7).

  The raw estimate l̇ − l̇_a goes through a first-order low-pass (time
  constant 1/(2π·cutoff), exact discretisation α = 1 − e^{−2π·cutoff·dt}),
  then a per-axis deadband that shrinks it towards zero: sign(x)·max(|x| − db, 0).

  Args:
    measured_ldot: (3,) the measured l̇, N.
    commanded_ldot: (3,) l̇_a, the commanded momentum rate, N.

  Returns:
    (l̇_d (3,) N, new state). The compensation of Eq. 8 is `params.k_d * l̇_d`.
  """
  alpha = 1.0 - jnp.exp(-2.0 * jnp.pi * params.cutoff * dt)
  state = DOBState(state.filtered + alpha * (measured_ldot - commanded_ldot - state.filtered))
  return dob_estimate(params, state), state


def dob_estimate(params: DOBParams, state: DOBState):
  """l̇_d (3,) N: the filtered estimate x through the deadband db.

  Hard (`smoothing` None, the paper): sign(x)·max(|x| − db, 0), whose derivative
  jumps where |x| = db. Smoothed, with width s (N): each max(·, 0) becomes
  s·softplus(·/s),

      s·softplus((x − db)/s) − s·softplus((−x − db)/s),

  odd in x, C^∞ in x and db; it differs from the hard deadband by less than
  s·(e^{−||x| − db|/s} + e^{−(|x| + db)/s}) (about s·ln 2 at |x| = db), so s → 0
  gives the hard one.
  """
  x, db = state.filtered, params.deadband
  if params.smoothing is None:
    return jnp.sign(x) * jnp.maximum(jnp.abs(x) - db, 0.0)
  s = params.smoothing
  return s * (jax.nn.softplus((x - db) / s) - jax.nn.softplus((-x - db) / s))


def dob_vrp_term(params: DOBParams, estimate, mass, omega):
  """k_d l̇_d / (m ω), the disturbance term of Eq. 9, m/s."""
  return params.k_d * estimate / (mass * omega)


class TrackerState(NamedTuple):
  pi: PIState
  dob: DOBState
  commanded: jax.Array  # (3,) the last l̇_r sent to the plant, N (l̇_a of Eq. 7)


class TrackerOutput(NamedTuple):
  vrp: jax.Array            # (3,) m
  momentum_rate: jax.Array  # (3,) l̇_r of Eq. 6, N
  disturbance: jax.Array    # (3,) l̇_d, the DOB estimate, N


def init_tracker(dtype=jnp.float32) -> TrackerState:
  return TrackerState(init_pi(dtype), init_dob(dtype), jnp.zeros(3, dtype))


def track(gains: PIGains, dob: DOBParams, state: TrackerState, com, com_vel, ref: DCMRef,
          mass, measured_ldot, dt):
  """One control step of the DOB-augmented DCM law (Fig. 2, Eq. 9 then Eq. 6).

  The observer compares the measured l̇ with the last command (Eq. 7), the
  VRP follows from Eq. 9, and the commanded momentum rate from Eq. 6.

  Args:
    com, com_vel: (3,) CoM position m and velocity m/s.
    measured_ldot: (3,) measured momentum rate, N (gravity included).
  """
  disturbance, dob_state = dob_update(dob, state.dob, measured_ldot, state.commanded, dt)
  xi = dcm.dcm(com, com_vel, ref.omega)
  vrp, pi_state = dcm_pi(gains, state.pi, xi, ref, dt,
                         dob_vrp_term(dob, disturbance, mass, ref.omega))
  ldot = dcm.momentum_rate(com, vrp, ref.omega, mass, ref.omega_dot)
  return TrackerOutput(vrp, ldot, disturbance), TrackerState(pi_state, dob_state, ldot)
