"""The console script: plan-step end to end, help texts, bad input, Ctrl-C and chunks."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from dcmjax import cli, rollout
from reference import solve_quadprog
from test_inputs import read_only  # noqa: F401  (a fixture)


def test_plan_step_writes_plan_and_figure(tmp_path, capsys):
  assert cli.main(["plan-step", "--out", str(tmp_path)]) == 0
  out = capsys.readouterr().out
  assert "footstep" in out
  with open(tmp_path / "plan.json") as f:
    saved = json.load(f)
  stance = np.array([0.0, -0.076])
  corners = np.array([[-0.1, -0.126], [0.1, -0.126], [0.1, -0.026], [-0.1, -0.026]])
  ref = solve_quadprog(xi0=np.array([0.15, 0.0]), omega=np.sqrt(9.81 / 0.94), swing_time=0.5,
                       stance=stance, corners=corners, cmp_offset_max=np.full(2, 0.05),
                       step_min=np.full(2, -1.0), step_max=np.full(2, 1.0), Q=np.full(2, 1e-3),
                       R=np.array([5.0, 0.3]), C=np.full(2, 0.1))
  np.testing.assert_allclose(saved["plan"]["footstep"], ref["footstep"], atol=1e-6)
  png = (tmp_path / "plan.png").read_bytes()
  assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20000


def test_config_file_overrides_by_name(tmp_path):
  path = tmp_path / "c.json"
  path.write_text(json.dumps({"Q": [0.01, 0.01], "step_max": [0.3, 0.3]}))
  assert cli.main(["plan-step", "--config", str(path), "--out", str(tmp_path / "o")]) == 0
  saved = json.loads((tmp_path / "o" / "plan.json").read_text())
  assert saved["plan"]["footstep"][0] <= 0.3 + 1e-9


@pytest.mark.parametrize("argv, message", [
    (["plan-step", "--Q", "-1", "1"], "Q"),
    (["plan-step", "--xi0", "0.1", "0", "-0.9"], "xi0"),
    (["plan-step", "--step-min", "0.5", "0", "--step-max", "0.4", "1"], "step_min"),
    (["plan-step", "--foot-width", "0"], "corners"),
    (["plan-step", "--config", "/nonexistent.json"], "cannot read"),
    (["experiment", "dob", "--gains", "/nonexistent/g.json"], "gains file /nonexistent/g.json"),
    (["experiment", "step-forward", "--gains", "/nonexistent/g.json"], "gains file"),
])
def test_bad_input_is_a_clear_error(argv, message, tmp_path, capsys):
  assert cli.main(argv + ["--out", str(tmp_path)]) == 2
  assert message in capsys.readouterr().err


def test_unknown_config_key(tmp_path, capsys):
  path = tmp_path / "c.json"
  path.write_text(json.dumps({"Qx": 1}))
  assert cli.main(["plan-step", "--config", str(path), "--out", str(tmp_path)]) == 2
  assert "unknown config key" in capsys.readouterr().err


def test_help_for_every_subcommand():
  env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
  run = lambda *a: subprocess.run([sys.executable, "-m", "dcmjax", *a], capture_output=True,
                                  text=True, env=env)
  top = run("--help")
  assert top.returncode == 0 and "plan-step" in top.stdout
  sub = run("plan-step", "--help")
  assert sub.returncode == 0 and "--out" in sub.stdout


# ---- bad input: one line naming the flag or key and the file, exit 2, nothing computed ----

@pytest.fixture
def no_work(monkeypatch):
  """Each subcommand's work fails the test if it starts."""
  from dcmjax import capture, config, experiment, plan_step, protocol, simulate
  from dcmjax.tune import cli as tune_cli

  def started(*args, **kwargs):
    raise AssertionError("the work started before the input was checked")

  for module, name in ((capture, "run"), (capture, "compare"), (config, "with_gains"),
                       (simulate, "run"), (plan_step, "run"), (experiment, "run"),
                       (protocol, "run"),
                       (tune_cli, "run"), (tune_cli, "check_gains_file")):
    monkeypatch.setattr(module, name, started)


def _fails(argv, message, capsys):
  """main(argv) exits 2 with exactly `dcmjax CMD: error: message` on stderr."""
  assert cli.main(argv) == 2
  captured = capsys.readouterr()
  assert captured.err == f"dcmjax {argv[0]}: error: {message}\n"
  assert "wrote" not in captured.out


GAINS_FIELDS = "k_xi, k_int, integral_limit"


@pytest.mark.parametrize("command, content, message", [
    ("capture", b'{"horizon": "5"}', 'horizon: expected a finite number, got "5"'),
    ("capture", b'{"magnitude": [0, null, 5]}', "magnitude[1]: expected a finite number, got null"),
    ("capture", b'{"directions": true}', "directions: expected an integer, got true"),
    ("capture", b'{"gains": {"k_xi": [2, 2, 7.5]}}',
     f"gains: missing k_int, integral_limit (expected an object with keys {GAINS_FIELDS})"),
    ("capture", b'{"model": "lip"}\n\xe9', "not UTF-8 text (byte 0xe9 at offset 17)"),
    ("simulate", b'{"max_steps": null}', "max_steps: expected an integer, got null"),
    ("simulate", b'{"pushes": [[120, 0, 0.1, true]]}',
     "pushes[0][3]: expected a finite number, got true"),
    ("simulate", b'{"pushes": [120, 0, 0.1, 0.25]}',
     "pushes[0]: expected a list of 4 numbers, got 120"),
    ("plan-step", b'{"Q": [0.01, [1]]}', "Q[1]: expected a finite number, got [1]"),
    ("plan-step", b'{"swing": 0.5,}', "not valid JSON (Expecting property name enclosed in "
     "double quotes at line 1 column 15)"),
])
def test_wrong_config_types_are_one_line_before_any_work(command, content, message, tmp_path,
                                                          capsys, no_work):
  path = tmp_path / "c.json"
  path.write_bytes(content)
  out = tmp_path / ("out.npz" if command == "capture" else "out")
  _fails([command, "--config", str(path), "--out", str(out)], f"--config {path}: {message}",
         capsys)
  assert os.listdir(tmp_path) == ["c.json"]


@pytest.mark.parametrize("argv, flag, text", [
    (["capture", "--magnitude", "0", "nan", "5"], "--magnitude", "nan"),
    (["capture", "--space", "dcm", "--offset", "0", "inf", "5"], "--offset", "inf"),
    (["capture", "--dt=-inf"], "--dt", "-inf"),
    (["simulate", "--push", "100", "0", "NaN", "0.25"], "--push", "NaN"),
    (["plan-step", "--step-max", "1e999", "1"], "--step-max", "1e999"),
])
def test_nan_or_inf_in_a_flag_is_one_line(argv, flag, text, capsys, no_work):
  _fails(argv, f"argument {flag}: expected a finite number, got {text!r}", capsys)


@pytest.fixture
def paths(tmp_path):
  """A file `file`, a missing folder `missing` and a file `m.npz.chunks` under tmp_path."""
  (tmp_path / "file").write_text("x")
  (tmp_path / "m.npz.chunks").write_text("x")
  return tmp_path / "file", tmp_path / "missing"


@pytest.mark.parametrize("argv, message", [
    (["plan-step", "--out", "{file}/plan"], "--out {file}/plan: a file is in the way at {file}"),
    (["capture", "--out", "{missing}/m.npz"], "--out {missing}/m.npz: folder {missing} does not "
     "exist"),
    (["capture", "--out", "{tmp}/m"], "--out {tmp}/m: a file is in the way at {tmp}/m.npz.chunks"),
    (["compare", "{missing}/a.npz", "{missing}/b.npz", "--out", "{missing}/ab.png"],
     "--out {missing}/ab.png: folder {missing} does not exist"),
    (["compare", "{missing}/a.npz", "--out", "{file}/ab.png"],
     "--out {file}/ab.png: a file is in the way at {file}"),
    (["simulate", "--out", "{file}"], "--out {file}: a file is in the way"),
    (["simulate", "--model", "humanoid", "--video", "{missing}/v.gif"],
     "--video {missing}/v.gif: folder {missing} does not exist"),
    (["tune", "--out", "{file}"], "--out {file}: a file is in the way"),
    (["tune", "--check", "{missing}/gains.json", "--out", "{file}/check"],
     "--out {file}/check: a file is in the way at {file}"),
    (["experiment", "step-forward", "--out", "{file}"], "--out {file}: a file is in the way"),
    (["protocol", "--out", "{file}"], "--out {file}: a file is in the way"),
    (["experiment", "step-diagonal", "--video", "{missing}/v.gif", "--out", "{missing}"],
     "--video {missing}/v.gif: folder {missing} does not exist"),
])
def test_an_output_that_cannot_be_written_is_refused_before_any_work(argv, message, paths,
                                                                      capsys, no_work):
  file, missing = paths
  fill = lambda s: s.format(file=file, missing=missing, tmp=file.parent)
  _fails([fill(a) for a in argv], fill(message), capsys)
  assert sorted(os.listdir(file.parent)) == ["file", "m.npz.chunks"] and file.read_text() == "x"


def test_a_read_only_output_folder_in_every_subcommand(read_only, capsys, no_work):
  for argv, out in ((["plan-step"], "plan"), (["capture"], "m.npz"), (["compare", "a.npz"], "c.png"),
                    (["simulate"], "sim"), (["tune"], "tune"), (["experiment", "dob"], "exp"),
                    (["protocol"], "proto")):
    path = read_only / out
    _fails([*argv, "--out", str(path)], f"--out {path}: folder {read_only} is read-only", capsys)


@pytest.mark.parametrize("argv, message", [
    (["simulate", "--model", "humanoid", "--video", "{tmp}/v.avi"],
     "--video {tmp}/v.avi: a video is written as .gif or .mp4; got .avi"),
    (["experiment", "step-forward", "--video", "{tmp}/v", "--out", "{tmp}/e"],
     "--video {tmp}/v: a video is written as .gif or .mp4; got no suffix"),
    (["compare", "{tmp}/a.npz", "--out", "{tmp}/ab.txt"], "--out {tmp}/ab.txt: a figure is "
     "written as one of .avif, .eps, .gif, .jpeg, .jpg, .pdf, .pgf, .png, .ps, .raw, .rgba, .svg, "
     ".svgz, .tif, .tiff, .webp; got .txt"),
    (["capture", "--offset", "0", "0.3", "5"], "--offset: not swept in push space (--space dcm "
     "sweeps it)"),
    (["capture", "--space", "dcm", "--onset", "0.2"], "--onset: not swept in dcm space (--space "
     "push sweeps it)"),
    (["tune", "--evaluations", "50"], "--evaluations: sets the baselines' budget; add "
     "--baselines to run them"),
    (["tune", "--check", "{tmp}/g.json", "--baselines"], "--baselines: --check tunes nothing, so "
     "there is nothing to compare them to"),
])
def test_options_a_subcommand_cannot_honour_are_refused_before_any_work(argv, message, tmp_path,
                                                                         capsys, no_work):
  fill = lambda s: s.format(tmp=tmp_path)
  _fails([fill(a) for a in argv], fill(message), capsys)
  assert os.listdir(tmp_path) == []


@pytest.mark.skipif(shutil.which("ffmpeg") is not None, reason="ffmpeg is installed")
def test_an_mp4_without_ffmpeg_is_refused_before_any_work(tmp_path, capsys, no_work):
  video = tmp_path / "v.mp4"
  _fails(["simulate", "--model", "humanoid", "--video", str(video)],
         f"--video {video}: writing .mp4 needs an ffmpeg binary on PATH and there is none: "
         "install ffmpeg or write a .gif", capsys)


def test_a_space_the_humanoid_lacks_is_refused_before_its_model_runs(tmp_path, capsys,
                                                                      monkeypatch):
  from dcmjax import capture

  def resolved(*args, **kwargs):
    raise AssertionError("the humanoid was reset (minutes of MJX) before the space was checked")

  monkeypatch.setattr(capture, "resolve", resolved)
  _fails(["capture", "--model", "humanoid", "--space", "dcm", "--out", str(tmp_path / "m.npz")],
         "space: the humanoid plant starts from its own model, so only push space (dcm space "
         "sets an initial DCM)", capsys)
  assert os.listdir(tmp_path) == []


def test_ctrl_c_outside_a_sweep_is_one_line(monkeypatch, tmp_path, capsys):
  from dcmjax import simulate

  def interrupted(*args, **kwargs):
    raise KeyboardInterrupt

  monkeypatch.setattr(simulate, "run", interrupted)
  assert cli.main(["simulate", "--out", str(tmp_path / "s")]) == 130
  assert capsys.readouterr().err == "dcmjax simulate: interrupted\n"


# ---- capture maps: Ctrl-C, resuming, corrupt chunks, the chunk folder ----

# 8 pushes in 4 chunks of 2 on the reduced-order model: one small compile.
SMALL = ["--model", "lip", "--directions", "4", "--magnitude", "0", "100", "2", "--horizon", "0.5",
         "--chunk", "2", "--quiet"]


def _lines(err):
  """stderr's lines but the short-horizon warning SMALL's maps print."""
  return [line for line in err.splitlines() if "warning: horizon" not in line]


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
  """SMALL's map run uninterrupted: (its .npz path, its arrays); no chunk folder is left."""
  out = tmp_path_factory.mktemp("whole") / "m.npz"
  assert cli.main(["capture", *SMALL, "--out", str(out)]) == 0
  assert sorted(os.listdir(out.parent)) == ["m.npz", "m.png"]
  with np.load(out) as data:
    return out, {k: data[k] for k in data.files}


def test_the_next_map_into_the_same_out_is_not_blocked(whole, capsys):
  out, _ = whole
  other = [("50" if a == "100" else a) for a in SMALL]
  assert cli.main(["capture", *other, "--out", str(out)]) == 0
  assert _lines(capsys.readouterr().err) == []
  assert json.loads(str(np.load(out)["config"]))["magnitude"] == [0.0, 50.0, 2.0]
  assert sorted(os.listdir(out.parent)) == ["m.npz", "m.png"]


def test_ctrl_c_resume_a_corrupt_chunk_and_another_configs_refusal(whole, tmp_path, monkeypatch,
                                                                   capsys):
  out, chunks = tmp_path / "m.npz", tmp_path / "m.npz.chunks"
  argv = ["capture", *SMALL, "--out", str(out)]
  real, calls = rollout.rollout, []

  def sweep(argv, interrupt_at=None):
    """main(argv) with Ctrl-C in rollout call `interrupt_at`; (status, stderr's lines, calls)."""
    calls.clear()

    def counted(*args, **kwargs):
      calls.append(1)
      if len(calls) == interrupt_at:
        raise KeyboardInterrupt
      return real(*args, **kwargs)

    monkeypatch.setattr(rollout, "rollout", counted)
    status = cli.main(argv)
    return status, _lines(capsys.readouterr().err), len(calls)

  resume = f"kept in {chunks}: rerun the same command to resume"
  # Ctrl-C during the second chunk: one line says how to resume; the first chunk is kept.
  assert sweep(argv, 2) == (130, [f"dcmjax capture: interrupted with 1 of 4 chunks done, "
                                  f"{resume}"], 2)
  assert sorted(os.listdir(chunks)) == ["chunk_00000.npz", "config.json", "manifest.json"]
  # The same command resumes from chunk 1 (chunk 0 is read, not run) until Ctrl-C in chunk 2.
  assert sweep(argv, 2) == (130, [f"dcmjax capture: interrupted with 2 of 4 chunks done, "
                                  f"{resume}"], 2)
  assert sorted(os.listdir(chunks)) == ["chunk_00000.npz", "chunk_00001.npz", "config.json",
                                        "manifest.json"]
  # Another config into the same --out is refused, naming the ways out; the chunks are kept.
  kept = {name: (chunks / name).read_bytes() for name in os.listdir(chunks)}
  other = [("50" if a == "100" else a) for a in argv]
  assert sweep(other) == (2, [
      f"dcmjax capture: error: --out {out}: {chunks} holds an unfinished sweep of a different "
      f"config (2 of 4 chunks done); finish it (rerun with --config {chunks}/config.json --out "
      f"{out}), or remove {chunks} or choose another --out to run this one"], 0)
  assert {name: (chunks / name).read_bytes() for name in os.listdir(chunks)} == kept
  # A truncated chunk is found and run again, by the way out the refusal named; the map is
  # that of the uninterrupted sweep, and its chunk folder is gone.
  truncated = chunks / "chunk_00001.npz"
  truncated.write_bytes(kept["chunk_00001.npz"][:len(kept["chunk_00001.npz"]) // 2])
  status, err, ran = sweep(["capture", "--config", str(chunks / "config.json"), "--out", str(out),
                            "--quiet"])
  assert (status, ran) == (0, 3)  # chunks 1 (again), 2 and 3
  assert err == [f"dcmjax capture: warning: recomputing 1 corrupt or truncated chunk(s) in "
                 f"{chunks}: chunk_00001.npz (BadZipFile: File is not a zip file)"]
  with np.load(out) as data:
    assert sorted(data.files) == sorted(whole[1])
    for key, value in whole[1].items():
      np.testing.assert_array_equal(data[key], value, err_msg=key)
  assert sorted(os.listdir(tmp_path)) == ["m.npz", "m.png"]
