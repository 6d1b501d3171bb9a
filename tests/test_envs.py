"""Plant primitives against integration and closed forms."""

import jax.numpy as jnp
import numpy as np
import pytest

from dcmjax import dcm, polygon, types
from envs import lip, push


def test_lip_step_is_exact_against_rk4():
  omega, mass = np.sqrt(9.81 / 0.94), 59.0
  com, vel = np.array([0.02, -0.01]), np.array([0.3, 0.1])
  cmp, f = np.array([0.05, 0.0]), np.array([140.0, -30.0])

  def rhs(y):
    return np.concatenate([y[2:], omega**2 * (y[:2] - cmp) + f / mass])

  y, h = np.concatenate([com, vel]), 1e-4
  for _ in range(2000):
    k1 = rhs(y)
    k2 = rhs(y + h / 2 * k1)
    k3 = rhs(y + h / 2 * k2)
    k4 = rhs(y + h * k3)
    y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
  c, v, ldot = lip.lip_step(jnp.asarray(com), jnp.asarray(vel), jnp.asarray(cmp),
                            jnp.asarray(f), omega, mass, 0.2)
  np.testing.assert_allclose(c, y[:2], atol=1e-10)
  np.testing.assert_allclose(v, y[2:], atol=1e-9)
  np.testing.assert_allclose(ldot, mass * rhs(np.concatenate([com, vel]))[2:], atol=1e-9)


def test_lip_step_dcm_follows_eq10():
  omega, mass = 3.2, 59.0
  com, vel, cmp = jnp.array([0.0, 0.0]), jnp.array([0.4, -0.2]), jnp.array([0.03, 0.01])
  c, v, _ = lip.lip_step(com, vel, cmp, jnp.zeros(2), omega, mass, 0.35)
  np.testing.assert_allclose(dcm.dcm(c, v, jnp.asarray(omega)),
                             dcm.dcm_at(com + vel / omega, cmp, omega, 0.35), atol=1e-12)


def test_apply_limits():
  foot = jnp.asarray(polygon.rectangle((0.0, 0.0), 0.2, 0.1))
  cop, cmp = types.apply_limits(jnp.array([0.3, 0.0]), jnp.array([0.5, 0.02]), foot,
                                jnp.array([0.05, 0.05]))
  np.testing.assert_allclose(cop, [0.1, 0.0], atol=1e-12)
  np.testing.assert_allclose(cmp, [0.15, 0.02], atol=1e-12)


def test_push_schedule_impulse_and_force():
  s = push.make_schedule([120.0, 110.0], [0.0, np.pi / 2], [0.1, 0.1], [0.25, 0.25])
  dt = 1e-4
  ts = np.arange(0.0, 1.0, dt)
  total = sum(np.asarray(push.force(s, t)) for t in ts) * dt
  np.testing.assert_allclose(total, push.impulse(s), atol=0.03)
  np.testing.assert_allclose(push.impulse(s), [30.0, 27.5, 0.0], atol=1e-12)
  np.testing.assert_allclose(push.force(s, 0.2), [120.0, 110.0, 0.0], atol=1e-9)
  np.testing.assert_allclose(push.force(s, 0.35), [0.0, 0.0, 0.0])


@pytest.mark.parametrize("kwargs, field", [
    (dict(magnitude=[-1.0], direction=[0.0], onset=[0.0], duration=[0.1]), "magnitude"),
    (dict(magnitude=[1.0], direction=[np.nan], onset=[0.0], duration=[0.1]), "direction"),
    (dict(magnitude=[1.0], direction=[0.0], onset=[0.0], duration=[0.0]), "duration"),
    (dict(magnitude=[1.0], direction=[0.0], onset=[-1.0], duration=[0.1]), "onset"),
    (dict(magnitude=[1.0, 2.0], direction=[0.0], onset=[0.0], duration=[0.1]), "lengths"),
])
def test_bad_push_is_a_clear_error(kwargs, field):
  with pytest.raises(ValueError, match=field):
    push.make_schedule(**kwargs)


@pytest.mark.parametrize("box", [(0.01,), (0.01, -0.01), (0.01, float("nan")), "x"])
def test_bad_humanoid_cmp_box_is_a_clear_error(box):
  import envs
  with pytest.raises(ValueError, match="cmp_offset_max"):
    envs.make("humanoid", cmp_offset_max=box)
