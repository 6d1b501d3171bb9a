"""The search space: θ = ln p on the free entries of the flat parameter vector, in a box.

`BOUNDS` gives the box where it is not a factor of 10 either way of the paper's
values, so positivity and bounds hold by construction (the box by
projection). The z entries of the per-axis gains are fixed on the
reduced-order model (its CoM height is constant, so they change nothing) and
free within a factor on the humanoid (its CoM height moves, and the vertical
PI law and DOB reach the loss through ω).
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from dcmjax.tune.params import Gains
from dcmjax.tune.params import names as param_names
from dcmjax.tune.problem import model_defaults

EVENT_ONLY = ("trigger_margin",)
# (lo, hi) where not a factor of 10 either way of the paper's value.
BOUNDS = {"dob.k_d": (0.05, 1.5), "trigger_margin": (0.002, 0.1), "dob.cutoff": (0.5, 40.0),
          "Q": (1e-5, 0.1), "R": (1e-3, 100.0), "C": (1e-3, 10.0)}


class Space(NamedTuple):
  """θ = ln p on the free entries of the flat parameter vector, within [lo, hi]."""
  base: np.ndarray    # (P,) the flat parameters, natural units
  free: np.ndarray    # (P,) bool
  lo: np.ndarray      # (D,) θ bounds of the free entries
  hi: np.ndarray
  names: tuple        # (D,) their names, e.g. "gains.k_xi[0]"
  unravel: object     # flat (P,) -> Gains

  @property
  def event_only(self) -> np.ndarray:
    """(D,) bool: entries that reach the loss only through a discrete event (the trigger
    margin, through the trigger's comparison), so their pathwise gradient is 0."""
    return np.array([name in EVENT_ONLY for name in self.names])

  def theta0(self):
    return np.log(self.base[self.free])

  def params(self, theta) -> Gains:
    """The `Gains` at θ (D,)."""
    flat = self.base.copy()
    flat[self.free] = np.exp(np.asarray(theta, float))
    return self.unravel(jnp.asarray(flat))

  def clip(self, theta):
    return np.clip(np.asarray(theta, float), self.lo, self.hi)


def search_space(params0: Gains, model: str = "lip") -> Space:
  """The `Space` around `params0` for `model` (its z entries per `DEFAULTS`' "z_factor":
  fixed, or within that factor either way); ValueError naming a non-finite or
  non-positive entry.

  The humanoid's z entries stay within a factor of 2 of the paper's: its short
  training horizons constrain them weakly (their gradient is a fraction of x-y's, yet
  Adam's normalised steps move them as fast)."""
  z_factor = model_defaults(model)["z_factor"]
  flat, unravel = ravel_pytree(params0)
  flat = np.asarray(flat, np.float64)
  names, free, lo, hi = [], [], [], []
  for name, leaf in zip(param_names(params0), jax.tree.leaves(params0)):
    size = int(np.size(leaf))
    for i in range(size):
      entry = f"{name}[{i}]" if np.ndim(leaf) else name
      value = float(np.ravel(np.asarray(leaf, float))[i])
      if not math.isfinite(value):
        raise ValueError(f"params0: {entry}: the initial value is not finite ({value})")
      z = size == 3 and i == 2  # the third entry of the per-axis fields
      if z and z_factor is None:
        free.append(False)
        continue
      if value <= 0:
        raise ValueError(f"params0: {entry}: must be > 0 (tuned in log space), got {value}")
      a, b = BOUNDS.get(name, (value / 10, value * 10))
      if z:
        a, b = max(a, value / z_factor), min(b, value * z_factor)
      if not a <= value <= b:
        raise ValueError(f"params0: {entry}: {value} lies outside the search box [{a}, {b}]")
      names.append(entry)
      free.append(True)
      lo.append(math.log(a))
      hi.append(math.log(b))
  return Space(flat, np.array(free), np.array(lo), np.array(hi), tuple(names), unravel)
