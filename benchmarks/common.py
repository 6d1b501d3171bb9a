"""What the benchmarks share: dcmjax's XLA:CPU settings, the machine's description for
RESULTS.md."""

import os
import platform

import jax

from dcmjax import cpu

# Before any benchmark's first computation, when JAX's CPU client reads XLA_FLAGS. An
# XLA_FLAGS that sets a flag itself keeps it: with --xla_cpu_use_fusion_emitters=true a
# benchmark runs under XLA's own default.
cpu.configure()


def machine():
  """CPU model, core count, architecture, JAX device and version, XLA_FLAGS, in one line."""
  model = "unknown"
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          model = line.split(":", 1)[1].strip()
          break
  except OSError:
    pass
  cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
  device = jax.devices()[0]
  return (f"{model}, {cores} cores ({platform.machine()}), {device.platform} device "
          f"{device.device_kind}, jax {jax.__version__}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
