"""Push schedules: external forces on the CoM (or pelvis) as a pure function of time.

A schedule holds P pushes, each a horizontal force of constant magnitude (N)
and direction (rad, world frame, 0 = +x) applied on [onset, onset + duration)
(s). Pushes add up where they overlap. Zero-magnitude pushes pad a batch of
schedules to one P. Both plants read the same schedule.

A push may also be stated in the units the field reports (`to_force`): its impulse
J = F·duration (N·s), or the change of the CoM's velocity it makes, Δv = J/m (m/s, for
a robot of mass m: the push's share of the momentum change, whatever the feet do).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class PushSchedule(NamedTuple):
  magnitude: jax.Array  # (P,) N, ≥ 0
  direction: jax.Array  # (P,) rad, world frame
  onset: jax.Array      # (P,) s
  duration: jax.Array   # (P,) s, > 0


def push(magnitude, direction, onset=0.1, duration=0.25) -> PushSchedule:
  """One push (the paper's are 0.25 s long), validated at the Python boundary."""
  return make_schedule([magnitude], [direction], [onset], [duration])


def make_schedule(magnitude, direction, onset, duration) -> PushSchedule:
  """A schedule from equal-length sequences; ValueError names a bad field."""
  fields = {"magnitude": magnitude, "direction": direction, "onset": onset, "duration": duration}
  arrays = {}
  for name, value in fields.items():
    try:
      arrays[name] = np.atleast_1d(np.asarray(value, float))
    except (TypeError, ValueError):
      raise ValueError(f"push {name}: not numeric") from None
    if arrays[name].ndim != 1:
      raise ValueError(f"push {name}: expected a 1-D sequence, got shape {arrays[name].shape}")
    if not np.all(np.isfinite(arrays[name])):
      raise ValueError(f"push {name}: contains NaN or inf")
  sizes = {a.shape[0] for a in arrays.values()}
  if len(sizes) != 1:
    raise ValueError(f"push fields have different lengths: "
                     f"{ {k: v.shape[0] for k, v in arrays.items()} }")
  if np.any(arrays["magnitude"] < 0):
    raise ValueError("push magnitude: must be ≥ 0 (use direction for the sign)")
  if np.any(arrays["duration"] <= 0):
    raise ValueError("push duration: must be > 0")
  if np.any(arrays["onset"] < 0):
    raise ValueError("push onset: must be ≥ 0")
  return PushSchedule(**{k: jnp.asarray(v) for k, v in arrays.items()})


UNITS = ("N", "N*s", "m/s")  # a push's magnitude as a force, an impulse, or a Δv of the CoM


def to_force(magnitude, unit, duration, mass):
  """The force (N) of a push of `magnitude` in `unit` (`UNITS`) lasting `duration` (s) on a
  robot of `mass` (kg): a force as is; an impulse J (N·s) as J/duration; a velocity change
  Δv (m/s) as m·Δv/duration. numpy or jax arrays; ValueError for another unit."""
  if unit == "N":
    return magnitude
  if unit == "N*s":
    return magnitude / duration
  if unit == "m/s":
    return mass * magnitude / duration
  raise ValueError(f"push_unit: expected one of {', '.join(UNITS)}, got {unit!r}")


def force(schedule: PushSchedule, t):
  """The total push force at time t, (3,) N (z = 0)."""
  active = (t >= schedule.onset) & (t < schedule.onset + schedule.duration)
  f = jnp.where(active, schedule.magnitude, 0.0)
  fx = jnp.sum(f * jnp.cos(schedule.direction))
  fy = jnp.sum(f * jnp.sin(schedule.direction))
  return jnp.stack([fx, fy, jnp.zeros_like(fx)])


def impulse(schedule: PushSchedule):
  """The total impulse ∫F dt, (3,) N·s."""
  j = schedule.magnitude * schedule.duration
  return jnp.stack([jnp.sum(j * jnp.cos(schedule.direction)),
                    jnp.sum(j * jnp.sin(schedule.direction)), jnp.zeros(())])
