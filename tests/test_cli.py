"""The console script: plan-step end to end, help texts, bad input."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from dcmjax import cli
from reference import solve_quadprog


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
