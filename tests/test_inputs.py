"""Inputs checked before computing: config types by the defaults, writable outputs, flags."""

import argparse
import dataclasses
import json
import os
import shutil
import subprocess

import pytest

from dcmjax import capture, inputs, plan_step, simulate


def _write(tmp_path, text, name="c.json"):
  path = tmp_path / name
  path.write_bytes(text if isinstance(text, bytes) else text.encode())
  return str(path)


GAINS = {"k_xi": [2.0, 2.0, 7.5], "k_int": [0.75, 0.75, 0.75], "integral_limit": [0.1, 0.1, 0.1]}
DOB = {"cutoff": 5.0, "deadband": [3.0, 5.0, 20.0], "k_d": [1.0, 1.0, 0.7]}


@pytest.mark.parametrize("text, message", [
    ('{"horizon": "5"}', 'horizon: expected a finite number, got "5"'),
    ('{"horizon": null}', "horizon: expected a finite number, got null"),
    ('{"horizon": true}', "horizon: expected a finite number, got true"),
    ('{"horizon": [5]}', "horizon: expected a finite number, got [5]"),
    ('{"horizon": NaN}', "horizon: expected a finite number, got NaN"),
    ('{"omega": 1e999}', "omega: expected null or a finite number, got Infinity"),
    ('{"stance": [1]}', "stance: expected null or a list of 2 numbers, got [1]"),
    ('{"ldot_noise": "0"}', 'ldot_noise: expected null or a finite number, got "0"'),
    ('{"directions": 7.5}', "directions: expected an integer, got 7.5"),
    ('{"max_steps": false}', "max_steps: expected an integer, got false"),
    ('{"Q": 1}', "Q: expected a list of 2 numbers, got 1"),
    ('{"Q": [1, 2, 3]}', "Q: expected a list of 2 numbers, got [1, 2, 3]"),
    ('{"Q": [1, null]}', "Q[1]: expected a finite number, got null"),
    ('{"magnitude": [0, "100", 5]}', 'magnitude[1]: expected a finite number, got "100"'),
    ('{"duration": []}', "duration: expected a non-empty list of numbers, got []"),
    ('{"corners": [[0, 0, 0]]}', "corners[0]: expected a list of 2 numbers, got [0, 0, 0]"),
    ('{"corners": []}', "corners: expected null or a non-empty list of lists of 2 numbers, got "
     "[]"),
    ('{"model": 1}', "model: expected a string, got 1"),
    ('{"backend": 3}', "backend: expected null or a string, got 3"),
    ('{"replan": "yes"}', 'replan: expected null or a boolean, got "yes"'),
    ('{"swing_min": "fast"}', 'swing_min: expected null or a finite number, got "fast"'),
    ('{"swing_speed": 1e999}', "swing_speed: expected null or a finite number, got Infinity"),
    ('{"gains": [1]}', "gains: expected an object with keys k_xi, k_int, integral_limit, got [1]"),
    ('{"gains": {"k_xi": [2, 2, 7.5]}}', "gains: missing k_int, integral_limit (expected an "
     "object with keys k_xi, k_int, integral_limit)"),
    (json.dumps({"gains": {**GAINS, "k_p": 1}}), "gains: unknown key(s) k_p; known: k_xi, k_int, "
     "integral_limit"),
    (json.dumps({"gains": {**GAINS, "k_xi": [2, True, 7.5]}}),
     "gains.k_xi[1]: expected a finite number, got true"),
    (json.dumps({"dob": {**DOB, "k_d": "x"}}), 'dob.k_d: expected a list of 3 numbers, got "x"'),
    (json.dumps({"dob": {**DOB, "cutoff": [1, 2, 3]}}),
     "dob.cutoff: expected a finite number, got [1, 2, 3]"),
    (json.dumps({"dob": {**DOB, "smoothing": None}}),
     "dob.smoothing: expected a finite number or a list of 3 numbers, got null"),
    ('[1, 2]', "expected a JSON object of config keys, got [1, 2]"),
    ('{"Qx": 1}', "unknown config key(s) ['Qx']; known: "
     f"{sorted(f.name for f in dataclasses.fields(capture.CaptureConfig))}"),
])
def test_capture_config_values_are_typed_by_their_defaults(text, message, tmp_path):
  path = _write(tmp_path, text)
  with pytest.raises(ValueError) as e:
    inputs.load_config(capture.CaptureConfig, path, {})
  assert str(e.value) == f"--config {path}: {message}"


@pytest.mark.parametrize("cls, text, message", [
    (simulate.SimulateConfig, '{"pushes": [[100, 0, 0.1]]}',
     "pushes[0]: expected a list of 4 numbers, got [100, 0, 0.1]"),
    (simulate.SimulateConfig, '{"pushes": []}',
     "pushes: expected a non-empty list of lists of 4 numbers, got []"),
    (simulate.SimulateConfig, '{"dt": "0.005"}', 'dt: expected null or a finite number, got "0.005"'),
    (simulate.SimulateConfig, '{"ldot_noise": true}',
     "ldot_noise: expected null or a finite number, got true"),
    (simulate.SimulateConfig, '{"gains": "g.json"}', "gains: expected an object with keys "
     "k_xi, k_int, integral_limit, got \"g.json\""),
    (simulate.SimulateConfig, '{"seed": 1.5}', "seed: expected an integer, got 1.5"),
    (plan_step.PlanConfig, '{"xi0": [0.15, 0]}', "xi0: expected a list of 3 numbers, got [0.15, 0]"),
    (plan_step.PlanConfig, '{"swing": "0.5"}', 'swing: expected a finite number, got "0.5"'),
])
def test_other_configs_are_typed_too(cls, text, message, tmp_path):
  path = _write(tmp_path, text)
  with pytest.raises(ValueError) as e:
    inputs.load_config(cls, path, {})
  assert str(e.value) == f"--config {path}: {message}"


def test_saved_configs_load_back_unchanged(tmp_path):
  """A map's saved config (the .npz's `config`, the chunk folder's config.json) reloads to the
  same config, so the same digest; the forms its comments allow pass."""
  foot = lambda y: ((-0.1, y - 0.05), (0.1, y - 0.05), (0.1, y + 0.05), (-0.1, y + 0.05))
  config = capture.CaptureConfig(
      dob={**DOB, "smoothing": [1.0, 1.0, 2.0]}, omega=3.2, mass=59.0, stance=(0.0, -0.076),
      corners=foot(-0.076), other_foot_corners=foot(0.076), cmp_offset_max=(0.05, 0.05),
      ldot_noise=0.0, dt=0.005, backend="jax", replan=True)
  path = _write(tmp_path, capture.config_json(config))
  loaded = inputs.load_config(capture.CaptureConfig, path, {})
  assert capture.config_json(loaded) == capture.config_json(config)
  assert loaded == inputs.load_config(capture.CaptureConfig, path, {"horizon": None})
  for cls in (simulate.SimulateConfig, plan_step.PlanConfig, capture.CaptureConfig):
    path = _write(tmp_path, json.dumps(dataclasses.asdict(cls())))
    assert inputs.load_config(cls, path, {}) == cls()
  path = _write(tmp_path, '{"dt": null, "ldot_noise": 1, "pushes": [[100, 0, 0.1, 0.25]]}')
  loaded = inputs.load_config(simulate.SimulateConfig, path, {"horizon": 2.0})
  assert loaded.pushes == ((100, 0, 0.1, 0.25),) and loaded.ldot_noise == 1
  assert loaded.horizon == 2.0 and loaded.dt is None
  path = _write(tmp_path, '{"swing_min": null, "swing_speed": null}')  # the paper's swing
  loaded = inputs.load_config(capture.CaptureConfig, path, {})
  assert loaded.swing_min is None and loaded.swing_speed is None


@pytest.mark.parametrize("content, message", [
    (b'{"horizon": 5}\xff', "not UTF-8 text (byte 0xff at offset 14)"),
    (b'{"horizon": 5,}', "not valid JSON (Expecting property name enclosed in double quotes at "
     "line 1 column 15)"),
    (b"", "not valid JSON (Expecting value at line 1 column 1)"),
])
def test_unreadable_config_files_are_named(content, message, tmp_path):
  path = _write(tmp_path, content)
  with pytest.raises(ValueError) as e:
    inputs.load_config(capture.CaptureConfig, path, {})
  assert str(e.value) == f"--config {path}: {message}"
  with pytest.raises(ValueError) as e:
    inputs.read_json(str(tmp_path / "none.json"), "--gains")
  assert str(e.value) == f"--gains {tmp_path / 'none.json'}: cannot read it (No such file or " \
                         "directory)"


@pytest.mark.parametrize("text", ["nan", "NaN", "inf", "-inf", "1e400"])
def test_finite_float_refuses_nan_and_inf(text):
  with pytest.raises(argparse.ArgumentTypeError, match=f"expected a finite number, got '{text}'"):
    inputs.finite_float(text)
  assert inputs.finite_float("-2.5") == -2.5
  with pytest.raises(argparse.ArgumentTypeError, match="expected an integer ≥ 1, got '0'"):
    inputs.positive_int("0")


@pytest.fixture
def read_only(tmp_path):
  """A folder holding a file `f`, both made read-only (for root: immutable)."""
  folder = tmp_path / "ro"
  folder.mkdir()
  (folder / "f").write_text("x")
  paths = [str(folder / "f"), str(folder)]
  if os.geteuid() == 0:
    if shutil.which("chattr") is None or any(
        subprocess.run(["chattr", "+i", p], capture_output=True).returncode for p in paths):
      pytest.skip("root, and no chattr +i here to make a folder read-only")
    yield folder
    for p in paths[::-1]:
      subprocess.run(["chattr", "-i", p], check=True)
  else:
    for p in paths:
      os.chmod(p, 0o555)
    yield folder
    for p in paths[::-1]:
      os.chmod(p, 0o755)


def test_unwritable_outputs(tmp_path, read_only):
  (tmp_path / "file").write_text("x")
  (tmp_path / "dir").mkdir()
  cases = [
      (tmp_path / "missing" / "m.npz", {}, f"folder {tmp_path / 'missing'} does not exist"),
      (tmp_path / "dir", {}, "a folder is in the way"),
      (tmp_path / "file" / "m.npz", {}, f"a file is in the way at {tmp_path / 'file'}"),
      (read_only / "m.npz", {}, f"folder {read_only} is read-only"),
      (read_only / "f", {}, f"folder {read_only} is read-only"),
      (tmp_path / "file", {"folder": True}, "a file is in the way"),
      (tmp_path / "file" / "a" / "b", {"folder": True},
       f"a file is in the way at {tmp_path / 'file'}"),
      (read_only / "a" / "b", {"folder": True}, f"folder {read_only} is read-only"),
  ]
  for path, options, message in cases:
    with pytest.raises(ValueError) as e:
      inputs.check_output(str(path), "--out", **options)
    assert str(e.value) == f"--out {path}: {message}", path
  # Written things are named beside the flag's value they come from.
  with pytest.raises(ValueError) as e:
    inputs.check_output(str(tmp_path / "dir"), "--out", given="m")
  assert str(e.value) == f"--out m: a folder is in the way at {tmp_path / 'dir'}"
  # Outputs that can be written pass and are not made by the check.
  inputs.check_output(str(tmp_path / "new.npz"))
  inputs.check_output(str(tmp_path / "file"))
  inputs.check_output(str(tmp_path / "a" / "b"), folder=True)
  inputs.check_output(str(tmp_path / "dir"), folder=True)
  assert sorted(os.listdir(tmp_path)) == ["dir", "file", "ro"]


def test_a_read_only_file_in_a_writable_folder(tmp_path):
  path = tmp_path / "plan.png"
  path.write_text("x")
  if os.geteuid() == 0:
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", path]).returncode:
      pytest.skip("root, and no chattr +i here to make a file read-only")
  else:
    path.chmod(0o444)
  try:
    with pytest.raises(ValueError) as e:
      inputs.check_output(str(path))
    assert str(e.value) == f"--out {path}: {path} is read-only"
  finally:
    if os.geteuid() == 0:
      subprocess.run(["chattr", "-i", path], check=True)


def test_formats_that_cannot_be_written(tmp_path):
  with pytest.raises(ValueError) as e:
    inputs.check_video(str(tmp_path / "v.avi"))
  assert str(e.value) == f"--video {tmp_path / 'v.avi'}: a video is written as .gif or .mp4; " \
                         "got .avi"
  with pytest.raises(ValueError) as e:
    inputs.check_figure(str(tmp_path / "pair"))
  assert str(e.value).startswith(f"--out {tmp_path / 'pair'}: a figure is written as one of ")
  assert str(e.value).endswith(".pdf, .pgf, .png, .ps, .raw, .rgba, .svg, .svgz, .tif, .tiff, "
                               ".webp; got no suffix")
  inputs.check_figure(str(tmp_path / "pair.PDF"))
  if shutil.which("ffmpeg") is None:
    with pytest.raises(ValueError) as e:
      inputs.check_video(str(tmp_path / "v.mp4"))
    assert str(e.value) == f"--video {tmp_path / 'v.mp4'}: writing .mp4 needs an ffmpeg binary " \
                           "on PATH and there is none: install ffmpeg or write a .gif"
