"""Shared test set-up: float64 available, and the humanoid's closed-loop runs that several
test files read (one compiled program).

JAX's persistent compilation cache is on only where DCMJAX_JAX_CACHE names its folder
(then reruns skip compiling): in a long suite, XLA:CPU has aborted while serialising a
large humanoid program for the cache, and within one run the compiled programs are
shared in memory anyway."""

import json
import os
import sys

# XLA:CPU's backend optimisation off: compiling is most of the suite's time, and this
# takes about a quarter off it, though the reduced-order loop runs 4x slower; and
# dcmjax's own settings. Before jax starts its CPU client, which reads XLA_FLAGS once.
from dcmjax import cpu  # noqa: E402

cpu.add_flags(["--xla_backend_optimization_level=0"])
cpu.configure()

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
if os.environ.get("DCMJAX_JAX_CACHE"):
  jax.config.update("jax_compilation_cache_dir", os.environ["DCMJAX_JAX_CACHE"])
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
else:
  os.environ["DCMJAX_JAX_CACHE"] = ""  # the CLI's cache off too (`dcmjax.cli`)
sys.path.insert(0, os.path.dirname(__file__))

HUMANOID_EXPERIMENTS = ("dob", "step-forward", "step-diagonal")


# The files by the time they take on 2 cores, longest first: with `--no-loadscope-reorder`
# (pyproject.toml) pytest-xdist hands them out in this order, so that the workers finish
# together.
HEAVY = ("test_tune_humanoid.py", "test_warp.py", "test_closed_loop.py", "test_tune.py",
         "test_capture.py", "test_humanoid_step.py", "test_humanoid_control.py",
         "test_step_timing.py", "test_step.py", "test_sharding.py", "test_protocol.py",
         "test_cli.py", "test_humanoid_env.py", "test_readme.py", "test_stored_map.py",
         "test_humanoid_model.py", "test_simulate.py", "test_step_certificate.py",
         "test_contact.py")


def pytest_collection_modifyitems(items):
  """With pytest-xdist (`-n`, `--dist loadgroup`): each test file runs on one worker, so its
  module fixtures' compiled programs are made once; the files that read `humanoid_runs`
  share one, so the session fixture runs once. The heaviest files start first."""
  shared = {item.path for item in items if "humanoid_runs" in item.fixturenames}
  for item in items:
    group = "humanoid_runs" if item.path in shared else item.path.name
    item.add_marker(pytest.mark.xdist_group(group))
  rank = lambda item: HEAVY.index(item.path.name) if item.path.name in HEAVY else len(HEAVY)
  items.sort(key=rank)


@pytest.fixture(scope="session")
def humanoid_runs(tmp_path_factory):
  """The humanoid's closed loop, `experiment.HORIZON` (7 s), one robot: the paper's three
  experiments through the CLI (`dcmjax experiment`), and quiet standing (`dcmjax.simulate`). All four run one
  compiled rollout: the same plant, batch, horizon and padded push schedule, the gains
  traced. {name: (folder, summary or None, series)}."""
  from dcmjax import cli, experiment, simulate

  out = {}
  with jax.enable_x64(False):  # the humanoid runs in float32
    for name in HUMANOID_EXPERIMENTS:
      folder = tmp_path_factory.mktemp(name)
      assert cli.main(["experiment", name, "--out", str(folder)]) == 0
      with open(folder / "summary.json") as f:
        summary = json.load(f)
      series = None
      if (folder / "simulate.json").exists():
        with open(folder / "simulate.json") as f:
          series = {k: np.asarray(v, float) for k, v in json.load(f)["series"].items()
                    if k in ("t", "feet", "contact", "configuration", "push", "com")}
      out[name] = (folder, summary, series)
    outcome, series = simulate.simulate(experiment.paper_config(((0.0, 0.0, 0.3, 0.25),)))
  out["standing"] = (None, outcome, series)
  return out
