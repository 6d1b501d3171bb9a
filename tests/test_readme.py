"""The README's API tour runs as written (float32, as a user's session runs)."""

import pathlib
import re

import jax

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def tour() -> str:
  text = README.read_text()
  section = text.split("## API tour", 1)[1]
  return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_api_tour_runs_as_written(capsys):
  code = tour()
  assert "solve_step" in code and "rollout" in code
  with jax.enable_x64(False):
    exec(compile(code, str(README) + ":API tour", "exec"), {"__name__": "__tour__"})
  printed = capsys.readouterr().out
  assert printed.strip(), "the tour prints its results"
  # The closed loop's outcome is the one its comment states.
  stated = re.search(r"print\(outcome\.recovered, outcome\.steps\)\s*# (.*)", code).group(1)
  last = re.sub(r"\s+", " ", printed.strip().splitlines()[-1]).replace("[ ", "[")
  assert last == stated.strip(), (last, stated)
