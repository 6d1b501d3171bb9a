"""XLA:CPU settings for dcmjax's programs.

XLA:CPU has two code generators for its fused kernels. The newer one (the default in
jaxlib 0.10) compiles dcmjax's programs more slowly and runs them more slowly than the
classic one. On a 2-core CPU the test suite took 3 min 37 s with the classic generator
and about 10 min without, and the reduced-order closed loop ran 1.4× faster (the
figures, with their commands, are in benchmarks/RESULTS.md). `configure` selects the
classic generator through XLA_FLAGS.

XLA reads XLA_FLAGS once, when JAX creates its CPU client at the first computation, so
`configure` must run before that. The `dcmjax` command calls it at start; a script that
imports dcmjax calls it first thing. It changes nothing on an accelerator.
"""

import os

FLAGS = ("--xla_cpu_use_fusion_emitters=false",)

# The jaxlib releases (major, minor) known to accept FLAGS. XLA aborts the process on a
# flag it does not know, so with any other jaxlib nothing is added.
KNOWN_JAXLIB = ((0, 10),)


def jaxlib_release():
  """(major, minor) of the installed jaxlib, or None where it cannot be read."""
  try:
    from jaxlib import version
    major, minor = version.__version__.split(".")[:2]
    return int(major), int(minor)
  except (ImportError, AttributeError, ValueError):
    return None


def configure(environ=None) -> tuple:
  """Adds `FLAGS` to XLA_FLAGS in `environ` (default `os.environ`), each unless XLA_FLAGS
  already sets that flag, and only for a jaxlib in `KNOWN_JAXLIB`. Returns the flags
  added."""
  environ = os.environ if environ is None else environ
  if jaxlib_release() not in KNOWN_JAXLIB:
    return ()
  current = environ.get("XLA_FLAGS", "")
  added = tuple(f for f in FLAGS if f.split("=")[0] not in current)
  if added:
    environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
  return added
