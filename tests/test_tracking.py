"""PI DCM law (Eq. 5–6) and the momentum DOB (Eq. 7–9) against closed forms."""

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import dcm, tracking
from dcmjax.tracking import DCMRef

F64 = jnp.float64


def _gains(k_xi=(2.0, 2.0, 7.5), k_int=(0.75, 0.75, 0.75), limit=10.0):
  return tracking.PIGains(jnp.array(k_xi, F64), jnp.array(k_int, F64), jnp.full(3, limit, F64))


def test_pi_error_follows_second_order_closed_form():
  # Plant ξ̇ = ω(ξ − r_vrp), constant reference: ë + k_ξ ė + k_Ξ e = 0.
  omega, dt, steps = 3.23, 1e-4, 10000
  gains, state = _gains(), tracking.init_pi(F64)
  ref = DCMRef(jnp.zeros(3, F64), jnp.zeros(3, F64), jnp.asarray(omega), jnp.asarray(0.0))
  e0 = np.array([0.05, -0.03, 0.01])
  xi = -jnp.asarray(e0)

  def step(carry, _):
    xi, state = carry
    vrp, state = tracking.dcm_pi(gains, state, xi, ref, dt)
    return (xi + dt * dcm.dcm_rate(xi, vrp, omega), state), None

  (xi, _), _ = jax.lax.scan(step, (xi, state), None, length=steps)
  t = dt * steps
  expected = []
  for k, ki in zip([2.0, 2.0, 7.5], [0.75] * 3):
    r1, r2 = np.roots([1.0, k, ki])  # real, distinct for these gains
    a = np.array([[1, 1], [r1, r2]])
    c1, c2 = np.linalg.solve(a, [1.0, -k])  # e(0) = 1, ė(0) = −k e(0)
    expected.append(c1 * np.exp(r1 * t) + c2 * np.exp(r2 * t))
  np.testing.assert_allclose(-np.asarray(xi), e0 * np.array(expected), atol=2e-5)


def test_anti_windup_clamps_the_integral():
  gains = _gains(limit=0.02)
  ref = DCMRef(jnp.zeros(3, F64), jnp.zeros(3, F64), jnp.asarray(3.0), jnp.asarray(0.0))
  state = tracking.init_pi(F64)
  for _ in range(500):
    _, state = tracking.dcm_pi(gains, state, jnp.array([0.5, -0.5, 0.0]), ref, 0.01)
  np.testing.assert_allclose(state.integral, [-0.02, 0.02, 0.0])


def test_momentum_form_eq8_equals_vrp_form_eq9():
  rng = np.random.default_rng(0)
  gains = _gains()
  dob = tracking.DOBParams(jnp.asarray(5.0), jnp.array([3.0, 5.0, 20.0]), jnp.array([1.0, 1.0, 0.7]))
  mass = 59.0
  for _ in range(5):
    com, vel, xr, xrd, ld = (jnp.asarray(v) for v in rng.normal(size=(5, 3)))
    omega, omega_dot = rng.uniform(2.5, 4.0), rng.uniform(-1.0, 1.0)
    ref = DCMRef(xr, xrd, jnp.asarray(omega), jnp.asarray(omega_dot))
    state = tracking.PIState(jnp.asarray(rng.normal(size=3)) * 0.01)
    xi = com + vel / omega  # Eq. 1
    vrp, s9 = tracking.dcm_pi(gains, state, xi, ref, 0.008,
                              tracking.dob_vrp_term(dob, ld * 30, mass, omega))
    via_vrp = dcm.momentum_rate(com, vrp, omega, mass, omega_dot)  # Eq. 6
    direct, s8 = tracking.momentum_rate_law(gains, state, vel, xi, ref, mass, 0.008,
                                            dob.k_d * ld * 30)
    np.testing.assert_allclose(via_vrp, direct, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(s9.integral, s8.integral)


def test_dob_step_response_matches_closed_form():
  params = tracking.DOBParams(jnp.asarray(2.0), jnp.array([3.0, 5.0, 20.0]), jnp.ones(3))
  dt, force = 0.002, jnp.array([40.0, -25.0, 60.0])
  state = tracking.init_dob(F64)
  n = np.arange(1, 1001)
  out = []
  for _ in n:
    est, state = tracking.dob_update(params, state, force, jnp.zeros(3), dt)
    out.append(est)
  out = np.stack(out)
  tau = 1.0 / (2 * np.pi * 2.0)
  filtered = np.asarray(force) * (1 - np.exp(-(n * dt) / tau))[:, None]
  expected = np.sign(filtered) * np.maximum(np.abs(filtered) - np.array([3.0, 5.0, 20.0]), 0)
  np.testing.assert_allclose(out, expected, atol=1e-9)
  # Converges to the true value less the deadband.
  np.testing.assert_allclose(out[-1], [37.0, -20.0, 40.0], atol=1e-3)


def test_track_with_dob_cancels_a_constant_push():
  # Point mass, constant 30 N push in x: the DOB estimate converges to it and
  # lowers the peak DCM error against k_d = 0.
  mass, dt = 59.0, 0.002
  omega = np.sqrt(9.81 / 0.94)
  gains = tracking.PIGains(jnp.array([2.0, 2.0, 7.5]), jnp.full(3, 0.75), jnp.full(3, 0.1))
  push = jnp.array([30.0, 0.0, 0.0])
  ref = DCMRef(jnp.array([0.0, 0.0, 0.94]), jnp.zeros(3), jnp.asarray(omega), jnp.asarray(0.0))

  def run(k_d):
    dob = tracking.DOBParams(jnp.asarray(5.0), jnp.array([3.0, 5.0, 20.0]), jnp.full(3, k_d))

    def step(carry, _):
      com, vel, state, measured = carry
      out, state = tracking.track(gains, dob, state, com, vel, ref, mass, measured, dt)
      ldot = out.momentum_rate + push  # the plant realises the command, plus the push
      vel = vel + dt * ldot / mass
      com = com + dt * vel
      xi = dcm.dcm(com, vel, omega)
      return (com, vel, state, ldot), (jnp.abs(xi[0]), out.disturbance[0])

    init = (jnp.array([0.0, 0.0, 0.94]), jnp.zeros(3), tracking.init_tracker(F64), jnp.zeros(3))
    _, (err, est) = jax.lax.scan(step, init, None, length=1500)
    return np.asarray(err), np.asarray(est)

  err_dob, est = run(1.0)
  err_pi, _ = run(0.0)
  np.testing.assert_allclose(est[-1], 27.0, atol=0.5)  # 30 N less the 3 N deadband
  assert err_dob.max() < 0.5 * err_pi.max()


def test_gradient_of_closed_loop_wrt_gains():
  omega, dt = 3.23, 0.005
  ref = DCMRef(jnp.zeros(3), jnp.zeros(3), jnp.asarray(omega), jnp.asarray(0.0))

  def loss(k_xi):
    gains = tracking.PIGains(k_xi, jnp.full(3, 0.75), jnp.full(3, 0.1))

    def step(carry, _):
      xi, state = carry
      vrp, state = tracking.dcm_pi(gains, state, xi, ref, dt)
      xi = xi + dt * (dcm.dcm_rate(xi, vrp, omega) + jnp.array([0.1, 0.0, 0.0]))
      return (xi, state), jnp.sum(xi**2)

    _, cost = jax.lax.scan(step, (jnp.array([0.05, 0.02, 0.0]), tracking.init_pi(F64)), None,
                           length=200)
    return jnp.sum(cost) * dt

  k = jnp.array([2.0, 2.0, 7.5])
  g = jax.grad(loss)(k)
  h = 1e-6
  fd = [(loss(k.at[i].add(h)) - loss(k.at[i].add(-h))) / (2 * h) for i in range(3)]
  np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-12)


def test_paper_gains():
  # Sec. V-A: k_ξ 2 (7.5 in z), k_Ξ 0.75, deadband 3, 5, 20 N, k_d 0.7 in z.
  gains, dob = tracking.paper_pi_gains(F64), tracking.paper_dob_params(F64)
  np.testing.assert_array_equal(gains.k_xi, [2.0, 2.0, 7.5])
  np.testing.assert_array_equal(gains.k_int, [0.75] * 3)
  np.testing.assert_array_equal(dob.deadband, [3.0, 5.0, 20.0])
  assert float(dob.k_d[2]) == 0.7
