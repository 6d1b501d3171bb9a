"""The DCM law on the MJX humanoid: standing, a pelvis push, the DOB's effect (issue 4 §4, §5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcmjax import tracking, wholebody
from envs import humanoid, lip, push

HORIZON = 10.0
PUSH = 60.0  # N for 0.25 s at 0.5 s, forward


@pytest.fixture(scope="module")
def runs():
  """One compile: quiet standing, the push with the DOB, the push without it."""
  env = humanoid.HumanoidEnv()
  scenarios = [lip.quiet_stance(push.push(m, 0.0, 0.5, 0.25)) for m in (0.0, PUSH, PUSH)]
  scenarios = jax.tree.map(lambda *x: jnp.stack(x), *scenarios)
  dob = tracking.paper_dob_params()
  k_d = jnp.stack([dob.k_d, dob.k_d, jnp.zeros(3, jnp.float32)])
  with jax.enable_x64(False):
    run = jax.jit(jax.vmap(lambda s, k: wholebody.balance(
        env, s, tracking.paper_pi_gains(), dob._replace(k_d=k), HORIZON)))
    out = jax.tree.map(np.asarray, run(scenarios, k_d))
  return env, out


def test_standing_ten_seconds_drifts_under_a_centimetre(runs):
  env, (com, ldot, commanded, _, pelvis_z) = runs
  drift = np.max(np.linalg.norm(com[0, :, :2] - com[0, 0, :2], axis=-1))
  rms = np.sqrt(np.mean((ldot[0, 1:] - commanded[0, :-1]) ** 2, axis=0))
  print(f"\nstanding {HORIZON:.0f} s: CoM drift {100 * drift:.2f} cm; momentum-rate tracking rms "
        f"{np.round(rms, 2)} N")
  assert drift < 0.01
  assert np.all(pelvis_z[0] > 0.85)


def test_the_dob_lowers_the_peak_com_excursion_of_a_push(runs):
  env, (com, _, _, estimate, pelvis_z) = runs
  peak = [np.max(np.abs(com[k, :, 0] - com[k, 0, 0])) for k in (1, 2)]
  t = np.arange(1, com.shape[1] + 1) * env.dt
  late = (t > 0.65) & (t < 0.75)  # the last 0.1 s of the push
  print(f"\n{PUSH:.0f} N push: peak CoM excursion {100 * peak[0]:.2f} cm with the DOB, "
        f"{100 * peak[1]:.2f} cm without; DOB estimate late in the push "
        f"{estimate[1, late, 0].mean():.1f} N")
  assert np.all(pelvis_z[1:] > 0.85)  # both stand through it
  assert peak[0] < 0.5 * peak[1]
  np.testing.assert_allclose(estimate[1, late, 0].mean(), PUSH, rtol=0.15)
