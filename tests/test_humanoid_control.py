"""The DCM law on the MJX humanoid: standing, a pelvis push, the DOB's effect (issue 4 §4, §5)."""

import json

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
  env, out = runs
  com, ldot, commanded, pelvis_z = out["com"], out["ldot"], out["ldot_commanded"], out["pelvis_z"]
  drift = np.max(np.linalg.norm(com[0, :, :2] - com[0, 0, :2], axis=-1))
  rms = np.sqrt(np.mean((ldot[0, 1:] - commanded[0, :-1]) ** 2, axis=0))
  print(f"\nstanding {HORIZON:.0f} s: CoM drift {100 * drift:.2f} cm; momentum-rate tracking rms "
        f"{np.round(rms, 2)} N")
  assert drift < 0.01
  assert np.all(pelvis_z[0] > 0.85)


def test_the_dob_lowers_the_peak_com_excursion_of_a_push(runs):
  env, out = runs
  com, estimate, pelvis_z = out["com"], out["disturbance"], out["pelvis_z"]
  peak = [np.max(np.abs(com[k, :, 0] - com[k, 0, 0])) for k in (1, 2)]
  t = np.arange(1, com.shape[1] + 1) * env.dt
  late = (t > 0.65) & (t < 0.75)  # the last 0.1 s of the push
  print(f"\n{PUSH:.0f} N push: peak CoM excursion {100 * peak[0]:.2f} cm with the DOB, "
        f"{100 * peak[1]:.2f} cm without; DOB estimate late in the push "
        f"{estimate[1, late, 0].mean():.1f} N")
  assert np.all(pelvis_z[1:] > 0.85)  # both stand through it
  assert peak[0] < 0.5 * peak[1]
  np.testing.assert_allclose(estimate[1, late, 0].mean(), PUSH, rtol=0.15)


def test_dob_experiment_writes_the_summary_contract(tmp_path, capsys):
  from dcmjax import cli
  assert cli.main(["experiment", "dob", "--out", str(tmp_path)]) == 0
  summary = json.loads((tmp_path / "summary.json").read_text())
  # The applied impulse, summed independently over the control steps (force held over
  # each, from the step's start time, which the float32 plant accumulates).
  from dcmjax import experiment
  dt = humanoid.HumanoidEnv().dt
  schedule = push.make_schedule(*zip(*experiment.DOB_PUSHES))
  times = np.concatenate([[0.0], np.cumsum(np.full(int(round(experiment.DOB_HORIZON / dt)) - 1,
                                                   dt, np.float32), dtype=np.float32)])
  impulse = sum(np.asarray(push.force(schedule, t)) for t in times.astype(np.float32)) * dt
  for run in ("with_dob", "without_dob"):
    s = summary[run]
    assert set(s) >= {"recovered", "steps", "peak_dcm_error", "dob_peak_estimate",
                      "applied_impulse"}
    assert s["recovered"] and s["steps"] == []
    np.testing.assert_allclose(s["applied_impulse"], impulse, atol=1e-3)
  # The DOB lowers the peak DCM error, and its estimate reaches the largest push (75 N).
  assert summary["with_dob"]["peak_dcm_error"] < 0.7 * summary["without_dob"]["peak_dcm_error"]
  np.testing.assert_allclose(summary["with_dob"]["dob_peak_estimate"][0], 75.0, rtol=0.1)
  assert (tmp_path / "dob.png").stat().st_size > 10_000
  assert (tmp_path / "dcm.png").stat().st_size > 10_000
  assert cli.main(["experiment", "dob", "--out", str(tmp_path), "--video", "x.gif"]) == 2
  assert "--video" in capsys.readouterr().err
