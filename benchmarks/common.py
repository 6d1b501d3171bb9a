"""What the benchmarks share: the machine's description for RESULTS.md."""

import os
import platform

import jax


def machine():
  """CPU model, core count, architecture, JAX device and version, in one line."""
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
          f"{device.device_kind}, jax {jax.__version__}")
