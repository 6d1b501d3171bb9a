"""The default push map (`dcmjax capture` on built-in defaults: the reduced-order model,
72 directions × 41 magnitudes, 5 s) against the one stored in tests/data/default_map.npz.

A change that is meant to keep the controller's behaviour (a faster formula, another
layout) keeps the map: every cell recovers or falls as stored, or the few that differ
(at most 0.2%) lie on the recovery boundary, next to a stored cell of the other outcome,
where float rounding may tip a rollout either way. A change that is meant to change the
behaviour stores a new map, after a look at what moved:

  python tests/test_stored_map.py     # writes tests/data/default_map.npz

The map is `dcmjax capture` as a user runs it, in a process of its own at XLA's default
optimisation level (the suite's, `conftest.py`, compiles faster but runs this map 14×
slower).
"""

import json
import os
import re
import subprocess
import sys

import numpy as np

STORED = os.path.join(os.path.dirname(__file__), "data", "default_map.npz")
SHARE = 0.002  # the largest share of cells that may differ, each on the boundary


def default_map(folder):
  """`dcmjax capture --out folder/map.npz` on built-in defaults, loaded."""
  out = os.path.join(folder, "map.npz")
  flags = re.sub(r"--xla_backend_optimization_level=\S+", "", os.environ.get("XLA_FLAGS", ""))
  env = dict(os.environ, XLA_FLAGS=flags.strip(), DCMJAX_JAX_CACHE="")
  done = subprocess.run([sys.executable, "-m", "dcmjax", "capture", "--out", out],
                        capture_output=True, text=True, env=env)
  assert done.returncode == 0, done.stderr[-2000:]
  return dict(np.load(out))


def on_boundary(recovered):
  """(D, M) bool: cells with a 4-neighbour of the other outcome (directions wrap around)."""
  other = np.zeros_like(recovered)
  for axis, wrap in ((0, True), (1, False)):
    for shift in (1, -1):
      moved = np.roll(recovered, shift, axis)
      differs = moved != recovered
      if not wrap:  # magnitudes do not wrap: the edge rows have no neighbour past them
        edge = [slice(None)] * 2
        edge[axis] = 0 if shift == 1 else -1
        differs[tuple(edge)] = False
      other |= differs
  return other


def test_the_default_map_is_the_stored_one(tmp_path):
  stored = np.load(STORED)
  result = default_map(str(tmp_path))
  assert json.loads(str(result["config"])) == json.loads(str(stored["config"])), \
      "the defaults changed: store a new map (this file's docstring)"
  np.testing.assert_allclose(result["direction"], stored["direction"])
  np.testing.assert_allclose(result["magnitude"], stored["magnitude"])
  was, now = stored["recovered"], result["recovered"]
  differ = was != now
  cells = lambda where: ", ".join(
      f"{np.degrees(stored['direction'][i]):.0f}° {stored['magnitude'][j]:.0f} N"
      for i, j in np.argwhere(where)[:10])
  assert differ.mean() <= SHARE, f"{differ.sum()} of {differ.size} cells differ: {cells(differ)}"
  inland = differ & ~on_boundary(was)
  assert not inland.any(), f"cells off the recovery boundary differ: {cells(inland)}"


def test_the_boundary_is_where_the_outcome_changes():
  """The neighbour test itself, on a map whose boundary is known."""
  recovered = np.zeros((4, 5), bool)
  recovered[:, :2] = True
  want = np.zeros((4, 5), bool)
  want[:, 1:3] = True
  np.testing.assert_array_equal(on_boundary(recovered), want)
  recovered[0, 4] = True  # a lone cell at the edge of the magnitudes: it and its neighbours
  want[0, 3:] = want[1, 4] = want[3, 4] = True
  np.testing.assert_array_equal(on_boundary(recovered), want)


if __name__ == "__main__":
  import tempfile
  with tempfile.TemporaryDirectory() as folder:
    result = default_map(folder)
  head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                        text=True).stdout.strip()
  np.savez_compressed(STORED, recovered=result["recovered"],
                      reason=result["reason"].astype(np.int8), direction=result["direction"],
                      magnitude=result["magnitude"], config=result["config"],
                      commit=np.array(head))
  print(f"wrote {STORED}: {result['recovered'].mean():.1%} recovered (code {head})",
        file=sys.stderr)
