"""The humanoid's reactive steps: the paper's two step experiments, end to end.

Both experiments run through `dcmjax experiment` in the shared runs
(`humanoid_runs`, tests/conftest.py: one compiled program). The checks compare with the
paper's outcomes (Sec. V-B.2): a 140 N forward push is recovered by one step
of the left foot forward; 120 N forward + 110 N left, by one forward, inward
step of the right foot (paper: [0.395, −0.053] m). The feet hold: the stance
foot slides less than 1 cm and turns less than 2°.
"""

import numpy as np
import pytest


@pytest.fixture(scope="module")
def experiments(humanoid_runs):
  return {name: humanoid_runs[name] for name in ("step-forward", "step-diagonal")}


def test_summaries_follow_the_contract(experiments):
  for name, (folder, summary, _) in experiments.items():
    assert {"recovered", "steps", "peak_dcm_error", "dob_peak_estimate",
            "applied_impulse", "stance_slip_max", "stance_yaw_max",
            "cmp_offset_realised_max"} <= set(summary), name
    assert len(summary["cmp_offset_realised_max"]) == 2
    assert isinstance(summary["recovered"], bool)
    for step in summary["steps"]:
      assert step["foot"] in ("left", "right")
      assert len(step["position"]) == 2 and len(step["start_position"]) == 2
      assert step["time"] > 0
    assert len(summary["dob_peak_estimate"]) == 3
    print(name, "momentum-rate tracking error, RMS N:", summary["momentum_rate_error_rms"])
    assert np.all(np.isfinite(summary["momentum_rate_error_rms"]))
    for figure in ("simulate.png", "dob.png"):
      assert (folder / figure).stat().st_size > 10_000, (name, figure)
  # 140 N for 0.25 s is 35 N·s (the control steps that overlap the push).
  impulse = experiments["step-forward"][1]["applied_impulse"]
  np.testing.assert_allclose(impulse, [35.0, 0.0, 0.0], atol=0.5)


def test_forward_push_is_recovered_by_one_forward_step_of_the_left_foot(experiments):
  summary = experiments["step-forward"][1]
  assert summary["recovered"]
  assert [s["foot"] for s in summary["steps"]] == ["left"]
  step = summary["steps"][0]
  np.testing.assert_allclose(step["start_position"], [0.0, 0.076], atol=0.01)
  # Forward by more than a foot length (paper: 0.40 m), and outward.
  assert 0.3 < step["position"][0] < 0.65
  assert step["position"][1] > 0.076
  assert summary["dob_peak_estimate"][0] > 100.0  # the observer sees the 140 N push
  # The contact forces realise the commanded momentum rate to within a tenth of the
  # weight (580 N) in x-y, RMS over the run.
  assert max(summary["momentum_rate_error_rms"][:2]) < 58.0


def test_diagonal_push_is_recovered_by_one_forward_inward_step_of_the_right_foot(experiments):
  summary = experiments["step-diagonal"][1]
  assert summary["recovered"]
  assert [s["foot"] for s in summary["steps"]] == ["right"]
  first = summary["steps"][0]
  np.testing.assert_allclose(first["start_position"], [0.0, -0.076], atol=0.01)
  assert 0.3 < first["position"][0] < 0.55                  # paper: 0.395
  assert -0.076 < first["position"][1] < 0.0                 # inward; paper: −0.053


@pytest.mark.parametrize("name", ["step-forward", "step-diagonal"])
def test_feet_hold_and_the_upper_body_makes_the_cmp_offset(experiments, name):
  """No foot slides 1 cm or turns 2° while the robot stands on it; the contact forces
  put the CMP off the CoP (the upper body's centroidal moment: the planned CMP box, and
  the attitude law's return)."""
  from envs.humanoid.plant import CMP_OFFSET_MAX

  summary = experiments[name][1]
  print(f"\n{name}: stance slip {100 * summary['stance_slip_max']:.2f} cm, turn "
        f"{np.degrees(summary['stance_yaw_max']):.2f}°, |CMP − CoP| max "
        f"{np.round(summary['cmp_offset_realised_max'], 4)} m")
  assert summary["stance_slip_max"] < 0.01
  assert summary["stance_yaw_max"] < np.radians(2.0)
  assert np.max(summary["cmp_offset_realised_max"]) > 0.5 * np.max(CMP_OFFSET_MAX)


@pytest.mark.parametrize("name", ["step-forward", "step-diagonal"])
def test_swing_feet_land_where_the_steps_say(experiments, name):
  """Where the swing foot touches down, within 0.1 s of the planned heel
  strike, is the step's position (the swing-foot tracking), and no foot is in
  the air at the end."""
  _, summary, series = experiments[name]
  t, feet, contact = series["t"], series["feet"], series["contact"].astype(bool)
  for step in summary["steps"]:
    k = ("right", "left").index(step["foot"])
    near = np.nonzero(contact[:, k] & (np.abs(t - step["time"]) < 0.1))[0]
    assert near.size  # down within 0.1 s of the planned heel strike
    np.testing.assert_allclose(feet[near[0], k], step["position"], atol=0.02)
  assert contact[-1].all()
  assert np.isfinite(series["configuration"]).all()
  assert series["configuration"][:, 2].min() > 0.7  # the pelvis never drops: no fall


def test_stance_motion_measures_slide_and_turn_within_a_stretch_of_standing():
  """Synthetic feet: the right foot slides 3 cm and turns 0.1 rad while down; the left
  lifts off (its swing rows excluded), lands 0.4 m ahead and turns 0.02 rad there. Each
  stretch is measured from where it began, so the 0.4 m step is no slide."""
  from dcmjax.experiment import stance_motion

  T = 100
  feet = np.zeros((T, 2, 2))
  feet[:, 0, 0] = np.linspace(0.0, 0.03, T)
  feet[:, 1, 1] = 0.076
  feet[50:, 1, 0] = 0.4
  yaw = np.zeros((T, 2))
  yaw[:, 0] = np.linspace(0.0, 0.1, T)
  yaw[60:, 1] = 0.02
  contact = np.ones((T, 2), bool)
  swinging = np.zeros((T, 2), bool)
  swinging[20:50, 1] = True
  slide, turn = stance_motion(feet, contact, yaw, swinging)
  assert slide == pytest.approx(0.03) and turn == pytest.approx(0.1)
  feet[:, 0] = 0.0
  yaw[:, 0] = 0.0
  slide, turn = stance_motion(feet, contact, yaw, swinging)
  assert slide == pytest.approx(0.0) and turn == pytest.approx(0.02)
  # The left foot's swing counted as standing, the step reads as a 0.4 m slide.
  assert stance_motion(feet, contact, yaw, np.zeros((T, 2), bool))[0] == pytest.approx(0.4)
