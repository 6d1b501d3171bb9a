"""DCM maths (Eq. 1–4, 10) against closed forms and numerical integration."""

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import dcm


def _rk4(f, y, t0, t1, n=2000):
  h = (t1 - t0) / n
  t = t0
  for _ in range(n):
    k1 = f(t, y)
    k2 = f(t + h / 2, y + h / 2 * k1)
    k3 = f(t + h / 2, y + h / 2 * k2)
    k4 = f(t + h, y + h * k3)
    y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    t += h
  return y


def test_dcm_at_and_com_at_match_integration():
  omega, vrp = 3.2, np.array([0.05, -0.02, 0.9])
  x0, v0 = np.array([0.0, 0.01, 0.94]), np.array([0.3, -0.1, 0.0])
  xi0 = np.asarray(dcm.dcm(x0, v0, omega))

  def f(t, y):  # CoM state under ẍ = ω²(x − r_vrp)
    return np.concatenate([y[3:], omega**2 * (y[:3] - vrp)])

  y = _rk4(f, np.concatenate([x0, v0]), 0.0, 0.6)
  np.testing.assert_allclose(dcm.dcm_at(xi0, vrp, omega, 0.6), dcm.dcm(y[:3], y[3:], omega),
                             atol=1e-9)
  np.testing.assert_allclose(dcm.com_at(x0, xi0, vrp, omega, 0.6), y[:3], atol=1e-9)


def test_vrp_for_transition_inverts_eq10():
  rng = np.random.default_rng(0)
  xi0, xi_t = rng.normal(size=(2, 5, 3))
  omega, t = rng.uniform(2, 4, 5), rng.uniform(0.1, 1, 5)
  vrp = dcm.vrp_for_transition(xi0, xi_t, omega, t)
  np.testing.assert_allclose(dcm.dcm_at(xi0, vrp, omega, t), xi_t, atol=1e-10)


def test_omega_from_height_and_its_rate():
  z = lambda t: 0.94 + 0.05 * jnp.sin(3 * t)
  t = 0.3
  omega, omega_dot = dcm.omega_from_height(z(t), jax.grad(z)(t))
  np.testing.assert_allclose(omega, np.sqrt(9.81 / float(z(t))))
  h = 1e-6
  fd = (np.sqrt(9.81 / float(z(t + h))) - np.sqrt(9.81 / float(z(t - h)))) / (2 * h)
  np.testing.assert_allclose(omega_dot, fd, rtol=1e-7)


def test_time_varying_dcm_dynamics_eq2():
  # Any smooth CoM and ω(t): with r_vrp from ẍ = (ω² − ω̇)(x − r_vrp), ξ̇ obeys Eq. 2.
  x = lambda t: jnp.array([0.1 * jnp.sin(2 * t), 0.05 * t**2, 0.9 + 0.02 * jnp.cos(t)])
  omega = lambda t: 3.2 + 0.3 * jnp.sin(1.5 * t)
  t = 0.7
  xdd = jax.jacfwd(jax.jacfwd(x))(t)
  w, wd = omega(t), jax.grad(omega)(t)
  vrp = x(t) - xdd / (w**2 - wd)
  xi = lambda s: dcm.dcm(x(s), jax.jacfwd(x)(s), omega(s))
  np.testing.assert_allclose(jax.jacfwd(xi)(t), dcm.dcm_rate(xi(t), vrp, w, wd), atol=1e-12)
  np.testing.assert_allclose(dcm.com_accel(x(t), vrp, w, wd), xdd, atol=1e-12)
  # Eq. 6 and its inverse.
  ldot = dcm.momentum_rate(x(t), vrp, w, 59.0, wd)
  np.testing.assert_allclose(dcm.vrp_from_momentum_rate(x(t), ldot, w, 59.0, wd), vrp, atol=1e-12)


def test_ecmp_forms_agree_with_momentum():
  # Eq. 3–4: the VRP from forces equals the VRP of Eq. 6 with l̇ = Σf + m g.
  mass, dz = 59.0, 0.94
  omega = np.sqrt(9.81 / dz)
  com = np.array([0.03, -0.02, dz])
  force = np.array([12.0, -7.0, mass * 9.81 + 30.0])
  ecmp = dcm.ecmp_from_forces(com, force, omega, mass)
  vrp = dcm.vrp_from_ecmp(ecmp, dz)
  ldot = force + mass * np.array([0.0, 0.0, -9.81])
  np.testing.assert_allclose(vrp, dcm.vrp_from_momentum_rate(com, ldot, omega, mass), atol=1e-12)
  np.testing.assert_allclose(dcm.ecmp_from_vrp(vrp, dz), ecmp, atol=1e-15)
  # Standing still: the eCMP is the ground point under the CoM.
  still = dcm.ecmp_from_forces(com, np.array([0, 0, mass * 9.81]), omega, mass)
  np.testing.assert_allclose(still, [com[0], com[1], 0.0], atol=1e-12)


def test_ecmp_from_cop_torque_roundtrip():
  cop, torque = np.array([0.02, 0.01, 0.0]), np.array([3.0, -4.0, 1.0])
  ecmp = dcm.ecmp_from_cop(cop, torque, 59.0)
  np.testing.assert_allclose(ecmp - cop, np.array([-4.0, -3.0, 0.0]) / (59.0 * 9.81), atol=1e-15)
  np.testing.assert_allclose(dcm.cop_from_ecmp(ecmp, torque, 59.0), cop, atol=1e-15)


def test_float32_in_float32_out():
  x = jnp.ones(3, jnp.float32)
  assert dcm.dcm_at(x, x * 0.5, jnp.float32(3.0), jnp.float32(0.5)).dtype == jnp.float32
  assert dcm.vrp_from_ecmp(x, jnp.float32(0.9)).dtype == jnp.float32
