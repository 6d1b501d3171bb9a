"""Capture maps: against capturability theory, the .npz contract, resuming, bad input."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from dcmjax import capture, cli, loop
from dcmjax import config as config_lib
from envs.humanoid import plant as humanoid_plant

REACH = {"Q": (0.001, 0.001), "R": (0.001, 0.001), "C": (10.0, 10.0)}
DCM_GRID = dict(space="dcm", directions=8, offset=(0.0, 0.4, 41), horizon=3.0, max_steps=1)
PAPER_SWING = dict(swing_min=None, swing_speed=None)  # the paper's fixed swing, step box alone


@pytest.fixture(scope="module")
def dcm_maps(tmp_path_factory):
  """The Koolen setting with weights for reach, and with the paper's weights (one compile);
  the paper's fixed swing."""
  out = tmp_path_factory.mktemp("dcm")
  reach = capture.CaptureConfig(**DCM_GRID, **REACH, **PAPER_SWING)
  paper = capture.CaptureConfig(**DCM_GRID, **PAPER_SWING)
  return (capture.run(reach, str(out / "reach.npz"), progress=False),
          capture.run(paper, str(out / "paper.npz"), progress=False), out)


def test_shorter_swings_fill_the_larger_one_step_region(dcm_maps, tmp_path):
  """With `swing_min` 0.3 s a step may swing 0.3, 0.4 or 0.5 s: the map fills the 1-step
  region of the 0.3 s swing (capturability theory: larger than the 0.5 s one wherever a
  step helps, the 0-step one elsewhere) and stays inside it; the steps beyond the 0.5 s
  region are the faster ones."""
  reach = dcm_maps[0]
  fast = capture.run(capture.CaptureConfig(**DCM_GRID, **REACH, swing_min=0.3,
                                           swing_speed=None),
                     str(tmp_path / "fast.npz"), progress=False)
  bound, slow = fast["analytic_offset"], reach["analytic_offset"]
  helps = slow > reach["analytic_zero_step"] + 1e-9
  assert helps.sum() >= 4 and np.all(bound[helps] > slow[helps] + 0.02)
  np.testing.assert_allclose(bound[~helps], slow[~helps])
  cell = fast["offset"][1] - fast["offset"][0]
  for j, row in enumerate(fast["recovered"]):
    assert np.all(fast["offset"][row] <= bound[j] + cell), np.degrees(fast["direction"][j])
  assert np.all(reach_per_direction(fast) / bound >= 0.9), reach_per_direction(fast) / bound
  beyond = fast["recovered"] & (fast["offset"][None] > reach["analytic_offset"][:, None] + cell)
  swing = fast["step_time"][..., 0] - fast["step_lift"][..., 0]
  assert beyond.any() and np.all(swing[beyond] < 0.5 - 1e-3)
  # A swing foot of 1 m/s reaches 0.3 m per axis in 0.3 s: the region is that of the
  # step boxes cut to the reach, smaller where a long step helped; the map fills it too.
  slow_foot = capture.run(capture.CaptureConfig(**DCM_GRID, **REACH, swing_min=0.3,
                                                swing_speed=1.0),
                          str(tmp_path / "slow_foot.npz"), progress=False)
  cut = slow_foot["analytic_offset"]
  assert np.all(cut <= bound + 1e-9) and np.any(cut < bound - 0.02)
  for j, row in enumerate(slow_foot["recovered"]):
    assert np.all(slow_foot["offset"][row] <= cut[j] + cell), np.degrees(slow_foot["direction"][j])
  assert np.all(reach_per_direction(slow_foot) / cut >= 0.9), reach_per_direction(slow_foot) / cut
  saved = json.loads(str(slow_foot["config"]))
  swing_foot = (np.asarray(saved["stance"]) + np.mean(saved["other_foot_corners"], 0)
                - np.mean(saved["corners"], 0))
  stepped = slow_foot["steps"] > 0
  travel = np.abs(slow_foot["step_pos"][..., 0, :] - swing_foot)[stepped]
  duration = (slow_foot["step_time"] - slow_foot["step_lift"])[..., 0][stepped]
  assert stepped.sum() > 20 and np.all(travel <= 1.0 * duration[:, None] + 1e-4)


@pytest.mark.parametrize("steps", [2, 3])
def test_n_step_map_stays_inside_the_n_step_region_and_covers_it(steps, tmp_path):
  """With up to N steps of the default swing times, the step box alone (no reach limit)
  and weights for reach, the map recovers no initial DCM more than a grid cell beyond the
  exact N-step region (`capturability.n_step_bounds`), at least 85% of the grid points
  inside it in every direction, and some beyond the 1-step region."""
  config = capture.CaptureConfig(space="dcm", directions=8, offset=(0.0, 0.6, 61),
                                 horizon=4.0, max_steps=steps, swing_speed=None, **REACH)
  result = capture.run(config, str(tmp_path / "n.npz"), progress=False)
  offsets, recovered = result["offset"], result["recovered"]
  cell = offsets[1] - offsets[0]
  bound = result["analytic_steps"][steps]
  assert result["analytic_steps"].shape == (steps + 1, 8)
  assert np.all(np.diff(result["analytic_steps"], axis=0) >= -1e-12)
  for j, row in enumerate(recovered):
    assert np.all(offsets[row] <= bound[j] + cell), np.degrees(result["direction"][j])
  inside = offsets[None] <= bound[:, None]
  cover = (recovered & inside).sum(1) / inside.sum(1)
  assert np.all(cover >= 0.85), cover
  assert np.any(recovered & (offsets[None] > result["analytic_offset"][:, None] + cell))


def reach_per_direction(result):
  """The first offset that fails, per direction (the recovered set's radius)."""
  offsets, recovered = result["offset"], result["recovered"]
  return np.array([offsets[np.argmin(r)] if not r.all() else np.inf for r in recovered])


def test_one_step_map_stays_inside_the_analytic_region_and_fills_it(dcm_maps):
  reach, paper, _ = dcm_maps
  cell = reach["offset"][1] - reach["offset"][0]
  bound = reach["analytic_offset"]
  for result in (reach, paper):
    # Nothing beyond the 1-step region (one grid cell of slack): a broken
    # constraint would show here.
    for j, row in enumerate(result["recovered"]):
      assert np.all(result["offset"][row] <= bound[j] + cell), np.degrees(result["direction"][j])
  # Weights for reach: the recovered set covers ≥ 90% of the region along every direction.
  coverage = reach_per_direction(reach) / bound
  assert np.all(coverage >= 0.9), coverage
  # The region is no smaller than the 0-step one, which needs no step.
  assert np.all(bound >= reach["analytic_zero_step"] - 1e-12)


def test_paper_weights_coverage_is_reported(dcm_maps, capsys):
  _, paper, _ = dcm_maps
  coverage = reach_per_direction(paper) / paper["analytic_offset"]
  with capsys.disabled():
    print("\ncoverage of the 1-step region with the paper's weights, per direction:",
          dict(zip(np.round(np.degrees(paper["direction"])).astype(int).tolist(),
                   np.round(coverage, 2).tolist())))
  assert np.all(coverage > 0)  # at least the origin is recovered everywhere


def test_push_bound_without_a_step_is_the_largest_push_the_cmp_can_hold():
  """The push-space bound against the rectangle's per-axis closed form, and against an
  integration of the DCM under the best CMP (each axis at its edge): just below the bound
  the DCM ends the push inside polygon ⊕ box, just above it outside."""
  m, omega, tau, box, half = 59.0, 3.23, 0.25, 0.05, np.array([0.1, 0.05])
  foot = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
  config = capture.CaptureConfig(
      corners=tuple(map(tuple, foot + [0, -0.076])), duration=(tau,), mass=m, omega=omega,
      other_foot_corners=tuple(map(tuple, foot + [0, 0.076])), cmp_offset_max=(box, box))
  theta = np.radians([0.0, 20.0, 45.0, 60.0, 90.0, 135.0, -100.0])
  bound = capture.analytic(config, theta)["analytic_zero_step_magnitude"]
  room = np.array([half[0] + box, 0.076 + half[1] + box])  # H = [−room, room], m
  u = np.stack([np.cos(theta), np.sin(theta)], -1)
  scale = m * omega**2 / (1 - np.exp(-omega * tau))
  with np.errstate(divide="ignore"):
    np.testing.assert_allclose(bound, scale * np.min(room / np.abs(u), axis=1), rtol=1e-12)

  cmp = np.sign(np.round(u, 12)) * room  # H's edge towards the push, per pushed axis

  def end_of_push(force):  # ξ̇ = ω(ξ − r) + F/(mω), from rest at the feet's mean
    xi, steps = np.zeros((len(theta), 2)), 20_000
    for _ in range(steps):
      xi = xi + tau / steps * (omega * (xi - cmp) + force[:, None] * u / (m * omega))
    return np.max(np.abs(xi) / room, axis=1)  # ≤ 1: inside H
  assert np.all(end_of_push(0.995 * bound) < 1) and np.all(end_of_push(1.005 * bound) > 1)


def test_npz_schema(dcm_maps):
  reach, _, out = dcm_maps
  data = np.load(out / "reach.npz")
  assert data["direction"].shape == (8,)
  assert data["offset"].shape == (41,)
  assert data["recovered"].shape == (8, 41) and data["recovered"].dtype == bool
  for name in ("reason", "fall_time", "time_to_rest", "peak_dcm_error", "steps"):
    assert data[name].shape == (8, 41), name
  assert data["step_pos"].shape == (8, 41, 1, 2)
  assert data["analytic_offset"].shape == (8,)
  assert list(data["reason_names"]) == list(loop.REASONS)
  config = json.loads(str(data["config"]))
  for key in ("omega", "swing", "stance", "corners", "other_foot_corners", "cmp_offset_max",
              "step_min", "step_max", "Q", "R", "C", "dt", "horizon", "trigger_margin", "gains"):
    assert key in config, key
  assert np.asarray(config["corners"]).shape == (4, 2)
  assert (out / "reach.png").stat().st_size > 10_000


def test_an_interrupted_sweep_resumes_to_the_same_result(tmp_path, monkeypatch):
  config = capture.CaptureConfig(directions=4, magnitude=(100.0, 300.0, 3), horizon=1.0, chunk=4)
  whole = capture.run(config, str(tmp_path / "whole.npz"), progress=False)
  calls = {"n": 0}
  real = capture.rollout.rollout

  def interrupted(*args, **kwargs):
    calls["n"] += 1
    if calls["n"] == 2:
      raise KeyboardInterrupt
    return real(*args, **kwargs)

  monkeypatch.setattr(capture.rollout, "rollout", interrupted)
  with pytest.raises(KeyboardInterrupt):
    capture.run(config, str(tmp_path / "part.npz"), progress=False)
  assert sorted(os.listdir(tmp_path / "part.npz.chunks")) == ["chunk_00000.npz", "config.json",
                                                               "manifest.json"]
  monkeypatch.setattr(capture.rollout, "rollout", real)
  # A different config cannot reuse those chunks.
  with pytest.raises(ValueError, match="different config"):
    capture.run(capture.CaptureConfig(directions=4, magnitude=(100.0, 300.0, 3), horizon=2.0,
                                      chunk=4), str(tmp_path / "part.npz"), progress=False)
  resumed = capture.run(config, str(tmp_path / "part.npz"), progress=False)
  for key, value in whole.items():
    np.testing.assert_array_equal(resumed[key], value, err_msg=key)
  assert not os.path.exists(tmp_path / "part.npz.chunks")  # the map written, its chunks go


def test_push_units_sweep_the_same_forces(tmp_path):
  """A map in N·s or in m/s (the CoM's Δv) is the map in N at force = impulse/duration =
  mass·Δv/duration, cell for cell, with its bound without a step converted alike."""
  tau, mass = 0.25, 59.0
  grid = dict(directions=4, horizon=1.0, chunk=4, duration=(tau,))
  run = lambda name, **kw: capture.run(capture.CaptureConfig(**grid, **kw),
                                       str(tmp_path / name), progress=False)
  newton = run("n.npz", magnitude=(100.0, 300.0, 3))
  assert 0 < newton["recovered"].mean() < 1
  for unit, per_unit in (("N*s", 1 / tau), ("m/s", mass / tau)):
    result = run(f"{unit[-1]}.npz", magnitude=(100.0 / per_unit, 300.0 / per_unit, 3),
                 push_unit=unit)
    np.testing.assert_array_equal(result["recovered"], newton["recovered"], err_msg=unit)
    np.testing.assert_allclose(result["magnitude"] * per_unit, newton["magnitude"], rtol=1e-12)
    np.testing.assert_allclose(result["analytic_zero_step_magnitude"] * per_unit,
                               newton["analytic_zero_step_magnitude"], rtol=1e-12)
    assert json.loads(str(result["config"]))["push_unit"] == unit


@pytest.mark.parametrize("args, message", [
    (["--model", "thor"], "model"),
    (["--magnitude", "-10", "100", "5"], "magnitude"),
    (["--magnitude", "0", "100", "0"], "magnitude"),
    (["--directions", "0"], "directions"),
    (["--duration", "0"], "duration"),
    (["--config", "/nonexistent.json"], "cannot read"),
    (["--gains", "/nonexistent/gains.json"], "gains file /nonexistent/gains.json: cannot read"),
    (["--backend", "warp"], "backend: the lip plant takes none"),
    (["--space", "dcm", "--push-unit", "m/s"], "--push-unit: not swept in dcm space"),
])
def test_capture_cli_rejects_bad_input(args, message, tmp_path, capsys):
  assert cli.main(["capture", "--out", str(tmp_path / "m.npz"), *args]) == 2
  assert message in capsys.readouterr().err


def test_gains_file_sets_the_config_keys(tmp_path):
  """with_gains (--gains): a gains.json's values land in the config's keys, so the map's .npz
  records them; the keys it does not name keep the config's values."""
  path = tmp_path / "gains.json"
  path.write_text(json.dumps({"gains": {"k_xi": [3.0, 2.5, 7.5]}, "dob": {"smoothing": 1.0},
                              "R": [4.0, 0.5], "trigger_margin": 0.03}))
  config = config_lib.with_gains(capture.CaptureConfig(Q=(0.002, 0.002)), str(path))
  assert config.gains["k_xi"] == [3.0, 2.5, 7.5] and config.gains["k_int"] == [0.75] * 3
  assert config.dob["smoothing"] == 1.0 and config.dob["k_d"] == pytest.approx([1.0, 1.0, 0.7])
  assert config.R == (4.0, 0.5) and config.Q == pytest.approx((0.002, 0.002))
  assert config.trigger_margin == pytest.approx(0.03)
  params = config_lib.to_params(config)
  assert float(params.dob.smoothing) == 1.0 and float(params.gains.k_xi[0]) == 3.0
  path.write_text(json.dumps({"gains": {"k_p": [1, 1, 1]}}))
  with pytest.raises(ValueError, match="unknown parameter 'gains.k_p'"):
    config_lib.with_gains(capture.CaptureConfig(), str(path))


@pytest.mark.parametrize("config, message", [
    ({"corners": [[0.1, -0.026], [0.1, -0.126], [-0.1, -0.126], [-0.1, -0.026]]}, "clockwise"),
    ({"other_foot_corners": [[-0.1, 0.0], [0.1, 0.0], [0.1, 0.2], [-0.1, 0.2]]}, "translated"),
    ({"stance": [1.0, 1.0], "corners": [[-0.1, -0.126], [0.1, -0.126], [0.1, -0.026],
                                          [-0.1, -0.026]]}, "stance: expected (x, y) inside"),
    ({"gains": {"k_xi": [2.0, 2.0, 7.5]}}, "gains"),
    ({"Q": [-1.0, 0.0]}, "Q"),
    ({"bogus": 1}, "unknown config key"),
    ({"push_unit": "kg"}, "push_unit: expected one of N, N*s, m/s, got 'kg'"),
    ({"swing_min": 0.6}, "swing_min: must be > 0 and ≤ swing"),
    ({"swing": 0.4, "swing_min": 0.45}, "swing_min: must be > 0 and ≤ swing"),
    ({"swing_min": 0.0}, "swing_min"),
    ({"swing_speed": 0}, "swing_speed: expected one speed > 0 m/s"),
    ({"swing_speed": "fast"}, "swing_speed: expected null or a finite number"),
    ({"adapt_timing": "yes"}, "adapt_timing: expected a boolean"),
    ({"adapt_timing": True, "replan": False}, "adapt_timing: shortens the swing by replanning"),
    ({"timing_weight": -1.0}, "timing_weight: must be ≥ 0"),
])
def test_capture_config_errors_name_the_key(config, message, tmp_path, capsys):
  path = tmp_path / "c.json"
  path.write_text(json.dumps(config))
  assert cli.main(["capture", "--config", str(path), "--out", str(tmp_path / "m.npz")]) == 2
  assert message in capsys.readouterr().err


@pytest.mark.slow  # a humanoid capture program of its own: about 50 s on 2 cores
def test_humanoid_map_has_the_same_outputs_and_agrees_with_the_experiments(tmp_path):
  """`--model humanoid`: the same .npz contract and PNG, its plant keys from the model
  (its CMP box the plant's); 140 N forward is recovered by a step (as in the
  step-forward experiment) and 280 N sideways is not."""
  import jax
  out = tmp_path / "humanoid.npz"
  config = capture.CaptureConfig(model="humanoid", directions=4, magnitude=(0.0, 280.0, 3),
                                 onset=(0.3,), horizon=5.0)
  with jax.enable_x64(False):  # the humanoid runs in float32 (conftest turns x64 on)
    result = capture.run(config, str(out), progress=False)
  assert os.path.getsize(str(out)[:-4] + ".png") > 10_000
  saved = json.loads(str(np.load(out)["config"]))
  from envs.humanoid.plant import CMP_OFFSET_MAX
  assert saved["model"] == "humanoid"
  np.testing.assert_allclose(saved["cmp_offset_max"], CMP_OFFSET_MAX)
  assert abs(saved["dt"] - 0.008) < 1e-9
  assert result["recovered"].shape == (4, 3)
  directions, magnitudes = result["direction"], result["magnitude"]
  forward = np.argmin(np.abs(directions))
  assert result["recovered"][:, 0].all()                        # no push
  assert (result["steps"][:, 0] == 0).all()
  # 140 N forward (beyond the 0-step bound): recovered with a step.
  assert magnitudes[1] > result["analytic_zero_step_magnitude"][forward]
  assert result["recovered"][forward, 1] and result["steps"][forward, 1] >= 1
  left = np.argmin(np.abs(directions - np.pi / 2))
  assert not result["recovered"][left, 2]                        # 280 N sideways: falls
  # Beside the reduced-order model over the same pushes (`dcmjax compare`).
  lip_map = tmp_path / "lip.npz"
  lip_config = capture.CaptureConfig(directions=4, magnitude=(0.0, 280.0, 3), onset=(0.3,),
                                     horizon=5.0)
  lip_result = capture.run(lip_config, str(lip_map), progress=False)
  assert lip_result["recovered"][forward, 1]  # the point mass holds 140 N forward too
  assert cli.main(["compare", str(lip_map), str(out), "--out", str(tmp_path / "pair.png")]) == 0
  assert os.path.getsize(tmp_path / "pair.png") > 20_000
  # Another grid of the same shape (the same compiled rollout).
  other = capture.run(dataclasses.replace(lip_config, magnitude=(0.0, 300.0, 3)),
                      str(tmp_path / "o.npz"), progress=False)
  assert other["recovered"].shape == (4, 3)
  with pytest.raises(ValueError, match="same grid"):
    capture.compare([str(lip_map), str(tmp_path / "o.npz")], str(tmp_path / "bad.png"))


@pytest.mark.parametrize("override, message", [
    ({"space": "dcm"}, "space: the humanoid plant starts from its own model"),
    ({"omega": 4.0}, "omega: the humanoid plant takes none"),
    ({"dt": 0.01}, "dt: the humanoid plant takes none")])
def test_humanoid_map_rejects_keys_its_model_fixes(override, message, tmp_path):
  config = capture.CaptureConfig(model="humanoid", **override)
  # x64 off, as the humanoid runs: the model's keys are read off an (eager) MJX reset,
  # whose ops then are the ones the map test above compiled.
  with pytest.raises(ValueError, match=message), jax.enable_x64(False):
    capture.run(config, str(tmp_path / "x.npz"), progress=False)
  assert not os.path.exists(tmp_path / "x.npz.chunks")


def test_default_impl_follows_the_device_and_warp(monkeypatch):
  """MJX-JAX on a CPU; on a GPU, MJX-Warp (measured faster) where warp-lang is installed,
  else MJX-JAX."""
  assert jax.default_backend() == "cpu" and humanoid_plant.default_impl() == "jax"
  monkeypatch.setattr(humanoid_plant.jax, "default_backend", lambda: "gpu")
  with monkeypatch.context() as m:
    m.setattr(humanoid_plant.importlib.util, "find_spec", lambda name: object())
    assert humanoid_plant.default_impl() == humanoid_plant.GPU_IMPL == "warp"
  with monkeypatch.context() as m:
    m.setattr(humanoid_plant.importlib.util, "find_spec", lambda name: None)
    assert humanoid_plant.default_impl() == "jax"
