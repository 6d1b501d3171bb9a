"""XLA:CPU settings for dcmjax's programs.

XLA:CPU has two code generators for its fused kernels. Under the classic one, dcmjax's
programs compile faster than under the newer one (jaxlib 0.10's default): on a 2-core CPU
the test suite in 60% of the time, the closed loops in 55–90%. Once compiled, the
reduced-order closed loop runs 1.3–1.7x slower under the classic one and the batched float32
step QP 2x slower (docs/scaling.md and benchmarks/RESULTS.md have the figures and their
commands). `configure` selects the classic generator through XLA_FLAGS, for the `dcmjax`
command, the tests and the benchmarks: their runs compile more than they run.

`materialise` is the other half: XLA:CPU fuses a cheap producer into every kernel that
reads it, so a value read by several kernels is computed again in each; the closed loop
passes the few values where that costs most through it, to have them computed once.

XLA reads XLA_FLAGS once, when JAX creates its CPU client at the first computation, so
`configure` must run before that. The `dcmjax` command calls it at start; a script that
imports dcmjax may call it first thing. It changes nothing on an accelerator.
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


def add_flags(flags, environ=None) -> tuple:
  """Adds each of `flags` to XLA_FLAGS in `environ` (default `os.environ`) unless XLA_FLAGS
  already sets that flag. Returns the flags added."""
  environ = os.environ if environ is None else environ
  current = environ.get("XLA_FLAGS", "")
  added = tuple(f for f in flags if f.split("=")[0] not in current)
  if added:
    environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
  return added


def configure(environ=None) -> tuple:
  """`add_flags(FLAGS, environ)`, only for a jaxlib in `KNOWN_JAXLIB`. Returns the flags
  added."""
  if jaxlib_release() not in KNOWN_JAXLIB:
    return ()
  return add_flags(FLAGS, environ)


def materialise(tree):
  """`tree`, its values unchanged, computed once and stored where XLA:CPU runs the program.

  XLA:CPU fuses a cheap producer into every kernel that reads it: a value that several
  kernels read (the support polygon, the command) is computed again in each, its whole
  chain of selects with it. Under an optimization barrier XLA computes it once and the
  kernels read it from memory. On an accelerator, where recomputing beats the memory
  traffic, `tree` is returned as it is and the program does not change. Decided by
  `jax.default_backend()` at trace time.
  """
  import jax
  if jax.default_backend() != "cpu":
    return tree
  return jax.lax.optimization_barrier(tree)
