"""`dcmjax simulate`: one closed-loop scenario end to end, its files checked against the physics."""

import argparse
import contextlib
import io
import json

import numpy as np
import pytest

from dcmjax import simulate

PNG = b"\x89PNG\r\n\x1a\n"
HORIZON = 2.5  # s: both runs below share one compiled rollout (same shapes)


def _parser():
  parser = argparse.ArgumentParser(prog="dcmjax")
  simulate.add_parser(parser.add_subparsers(dest="command", required=True))
  return parser


def _main(argv):
  """Parses and runs like cli.main (without its ValueError → exit 2); returns stdout."""
  args = _parser().parse_args(argv)
  out = io.StringIO()
  with contextlib.redirect_stdout(out):
    args.func(args)
  return out.getvalue()


def _load(folder):
  with open(folder / "simulate.json") as f:
    data = json.load(f)
  return data, {k: np.asarray(v) for k, v in data["series"].items()}


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
  """The default (paper Fig. 12) push, shortened."""
  folder = tmp_path_factory.mktemp("paper")
  printed = _main(["simulate", "--horizon", str(HORIZON), "--out", str(folder)])
  return folder, printed


@pytest.fixture(scope="module")
def step_run(tmp_path_factory):
  """A forward push hard enough to need a step (two pushes, so the same shapes)."""
  folder = tmp_path_factory.mktemp("step")
  printed = _main(["simulate", "--push", "200", "0", "0.1", "0.25", "--push", "0", "90", "0.1",
                   "0.25", "--horizon", str(HORIZON), "--out", str(folder)])
  return folder, printed


def _force(pushes, t):
  """Independent of envs.push: the summed force (3,) N at times t (float32, like the plant)."""
  f = np.zeros((len(t), 3), np.float32)
  for mag, deg, onset, duration in pushes:
    on = (t >= np.float32(onset)) & (t < np.float32(onset) + np.float32(duration))
    f[:, 0] += np.where(on, mag * np.cos(np.radians(deg)), 0.0)
    f[:, 1] += np.where(on, mag * np.sin(np.radians(deg)), 0.0)
  return f


def test_files_and_summary(paper_run):
  folder, printed = paper_run
  for name in ("simulate.png", "dob.png"):
    png = (folder / name).read_bytes()
    assert png[:8] == PNG and len(png) > 20000, name
  data, s = _load(folder)
  assert data["config"]["pushes"] == [[120.0, 0.0, 0.1, 0.25], [110.0, 90.0, 0.1, 0.25]]
  assert data["config"]["horizon"] == HORIZON
  n = round(HORIZON / 0.005)
  assert s["t"].shape == (n,) and s["com"].shape == (n, 3) and s["feet"].shape == (n, 2, 2)
  np.testing.assert_allclose(s["t"], 0.005 * np.arange(1, n + 1), atol=1e-4)
  out = data["outcome"]
  assert out["reason_name"] in printed and "peak DCM error" in printed
  assert f"{out['peak_dcm_error']:.3f}" in printed


def test_recorded_push_is_the_schedule(paper_run):
  data, s = _load(paper_run[0])
  # The push recorded at row k acted over [t_{k−1}, t_k), t_{−1} = 0.
  start = np.concatenate([[0.0], s["t"][:-1]]).astype(np.float32)
  expected = _force(data["config"]["pushes"], start)
  np.testing.assert_allclose(s["push"], expected, atol=1e-3)
  assert np.abs(s["push"][:, 0]).max() == pytest.approx(120.0, abs=1e-3)


def test_dcm_estimate_and_plant_from_the_recorded_state(paper_run):
  data, s = _load(paper_run[0])
  omega = np.sqrt(9.81 / 0.94)
  assert data["omega"] == pytest.approx(omega, rel=1e-6)
  np.testing.assert_allclose(s["xi"], s["com"] + s["com_vel"] / omega, atol=1e-5)
  assert np.all(s["com"][:, 2] == pytest.approx(0.94))
  # Each row from the previous one under its realised CMP and push (LIP, closed form).
  x, v = s["com"][:-1, :2].astype(float), s["com_vel"][:-1, :2].astype(float)
  vrp = s["cmp"][1:].astype(float) - s["push"][1:, :2] / (59.0 * omega**2)
  dt = 0.005
  xi = np.exp(omega * dt) * (x + v / omega - vrp) + vrp
  zeta = np.exp(-omega * dt) * (x - v / omega - vrp) + vrp
  np.testing.assert_allclose(s["com"][1:, :2], 0.5 * (xi + zeta), atol=2e-5)
  np.testing.assert_allclose(s["com_vel"][1:, :2], 0.5 * omega * (xi - zeta), atol=2e-4)


def test_outcome_matches_the_series(paper_run):
  data, s = _load(paper_run[0])
  out = data["outcome"]
  error = np.linalg.norm(s["xi_ref"][:, :2] - s["xi"][:, :2], axis=1)
  assert out["peak_dcm_error"] == pytest.approx(error.max(), abs=1e-5)
  # The paper's push is recovered; in the LIP it is within the ankle + CMP authority.
  assert out["recovered"] and out["reason_name"] == "recovered"
  assert 0.0 < out["time_to_rest"] <= HORIZON and out["fall_time"] is None
  if out["steps"] == 0:
    assert np.all(s["feet"] == s["feet"][0]) and np.all(s["contact"])
  # The realised CoP stays on the feet: |y| ≤ 0.126, |x| ≤ 0.1.
  assert np.all(np.abs(s["cop"][:, 0]) <= 0.1 + 1e-6)
  assert np.all(np.abs(s["cop"][:, 1]) <= 0.126 + 1e-6)


def test_dob_tracks_the_push(paper_run):
  _, s = _load(paper_run[0])
  start = np.concatenate([[0.0], s["t"][:-1]])
  late = (start > 0.3) & (start < 0.345)  # past the 20 Hz filter's rise
  np.testing.assert_allclose(s["disturbance"][late, :2],
                             np.broadcast_to([120.0, 110.0], (late.sum(), 2)), rtol=0.05)
  after = start > 1.0
  assert np.abs(s["disturbance"][after, :2]).max() < 3.0


def test_steps_in_the_json_and_series(step_run):
  folder, printed = step_run
  data, s = _load(folder)
  out = data["outcome"]
  taken = data["outcome"]["steps_taken"]
  assert out["steps"] >= 1 and len(taken) == out["steps"] and "step 1" in printed
  assert (folder / "simulate.png").read_bytes()[:8] == PNG
  for k, step in enumerate(taken):
    foot = ("right", "left").index(step["foot"])
    assert out["step_foot"][k] == foot
    assert min(abs(step["heel_strike"] - step["lift_off"] - T) for T in (0.3, 0.4, 0.5)) < 1e-5
    airborne = (s["t"] > step["lift_off"] + 0.0051) & (s["t"] < step["heel_strike"] - 0.0001)
    assert airborne.any() and not s["contact"][airborne, foot].any()
    assert s["contact"][airborne, 1 - foot].all()
    down = np.nonzero(s["t"] > step["heel_strike"] + 0.0051)[0][0]
    np.testing.assert_allclose(s["feet"][down, foot], step["position"], atol=1e-6)
    np.testing.assert_allclose(step["position"], out["step_pos"][k], atol=1e-6)


@pytest.mark.parametrize("argv, message", [
    (["--push", "-5", "0", "0.1", "0.25"], "magnitude"),
    (["--push", "10", "0", "0.1", "0"], "duration"),
    (["--model", "thor"], "not one of"),
    (["--config", "/nonexistent/c.json"], "cannot read"),
    (["--horizon", "0"], "horizon"),
    (["--max-steps", "0"], "max_steps"),
    (["--noise", "-1"], "ldot_noise"),
])
def test_bad_input_is_a_clear_error(argv, message, tmp_path):
  with pytest.raises(ValueError, match=message):
    _main(["simulate"] + argv + ["--out", str(tmp_path)])
  assert not (tmp_path / "simulate.json").exists()


@pytest.mark.parametrize("values, message", [
    ({"pushes": [[120, 0, 0.1]]}, "4 numbers"),
    ({"pushes": []}, "pushes"),
    ({"model": "thor"}, "not one of"),
    ({"Q": [1, 2, 3]}, "Q"),
    ({"push": [[1, 0, 0, 1]]}, "unknown config key"),
    ({"trigger_margin": -0.1}, "trigger_margin"),
    ({"cmp_offset_max": [0.01, -0.01]}, "cmp_offset_max"),
])
def test_bad_config_file_is_a_clear_error(values, message, tmp_path):
  path = tmp_path / "c.json"
  path.write_text(json.dumps(values))
  with pytest.raises(ValueError, match=message):
    _main(["simulate", "--config", str(path), "--out", str(tmp_path)])


def test_config_file_sets_pushes_and_flags_win(tmp_path, monkeypatch):
  path = tmp_path / "c.json"
  path.write_text(json.dumps({"pushes": [[50, 180, 0.2, 0.1]], "horizon": 9.0, "Q": [0.01, 0.01],
                              "ldot_noise": 2.0, "cmp_offset_max": [0.01, 0.02]}))
  seen = []
  monkeypatch.setattr(simulate, "run", lambda config, out, video: seen.append((config, out)))
  _main(["simulate", "--config", str(path), "--horizon", "1.0", "--out", "somewhere"])
  config, out = seen[0]
  assert out == "somewhere" and config.horizon == 1.0 and config.Q == (0.01, 0.01)
  assert config.ldot_noise == 2.0 and config.model == "lip"
  plant, _, scenario, pushes = simulate.build(config)
  np.testing.assert_allclose(pushes, [[50, 180, 0.2, 0.1]])
  # Padded to simulate.PUSH_SLOTS pushes, the others of zero force.
  np.testing.assert_allclose(np.asarray(scenario.push.direction), [np.pi, 0.0, 0.0, 0.0])
  np.testing.assert_allclose(np.asarray(scenario.push.magnitude), [50.0, 0.0, 0.0, 0.0])
  np.testing.assert_allclose(np.asarray(plant.ldot_noise), [2.0, 2.0, 2.0])
  np.testing.assert_allclose(np.asarray(plant.robot.cmp_offset_max), [0.01, 0.02])


def test_gains_file_reaches_the_controller(paper_run, tmp_path):
  """--gains: a gains.json with the DOB's gain k_d at 0 (no compensation, Eq. 9) lets the DCM
  stray further than the paper's gains do (same compiled rollout: the gains are traced)."""
  path = tmp_path / "gains.json"
  path.write_text(json.dumps({"dob": {"k_d": [0.0, 0.0, 0.0]}, "trigger_margin": 0.02}))
  _main(["simulate", "--gains", str(path), "--horizon", str(HORIZON), "--out", str(tmp_path)])
  data, s = _load(tmp_path)
  _, paper = _load(paper_run[0])
  assert data["config"]["dob"]["k_d"] == [0.0, 0.0, 0.0]
  assert data["config"]["trigger_margin"] == pytest.approx(0.02)
  error = lambda s: np.linalg.norm(s["xi_ref"][:, :2] - s["xi"][:, :2], axis=-1).max()
  assert error(s) > 1.5 * error(paper)


@pytest.mark.parametrize("text, message", [
    ("{not json", "cannot read"),
    ('{"dob": {"k_dd": [1, 1, 1]}}', "unknown parameter 'dob.k_dd'"),
    ('{"Q": [1.0, NaN]}', "Q: contains NaN"),
])
def test_bad_gains_file_is_a_clear_error(text, message, tmp_path):
  path = tmp_path / "gains.json"
  path.write_text(text)
  with pytest.raises(ValueError, match=message):
    _main(["simulate", "--gains", str(path), "--out", str(tmp_path)])
