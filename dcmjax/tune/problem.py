"""The tuning problem: seeded push scenarios on a plant, and the loss's settings.

`make_problem(model)` draws the scenarios (`PushDistribution`, `sample_pushes`)
and builds the plant (`envs.make`) with the model's tuning defaults
(`DEFAULTS`); `Problem` holds them as a pytree, so problems of one shape share
compiled programs. The loss itself is `dcmjax.tune.loss`.
"""

import dataclasses
import functools
import math
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from dcmjax import controller, rollout
from dcmjax.types import Scenario, quiet_stance
from envs import push as push_lib

class PushDistribution(NamedTuple):
  """One push per scenario: uniform magnitude, direction, onset and duration (ours)."""
  magnitude: tuple = (40.0, 400.0)  # N
  direction: tuple = (0.0, 360.0)   # deg, world frame (0 forward, 90 left)
  onset: tuple = (0.05, 0.4)        # s
  duration: tuple = (0.1, 0.3)      # s


def sample_pushes(n: int, seed: int, stream: int = 0,
                  distribution: PushDistribution = PushDistribution()) -> np.ndarray:
  """(n, 4) pushes (magnitude N, direction deg, onset s, duration s), seeded.

  `stream` separates independent sets of one seed (0: training, 1: held out).
  """
  rng = np.random.default_rng([int(seed), int(stream)])
  return np.stack([rng.uniform(*getattr(distribution, f), size=n)
                   for f in PushDistribution._fields], axis=1)


def scenarios_from_pushes(pushes, dtype=jnp.float32) -> Scenario:
  """A batch of quiet-stance scenarios, one push (magnitude N, direction deg, onset s,
  duration s) each; ValueError for an empty or malformed set."""
  pushes = np.asarray(pushes, float)
  if pushes.size == 0:
    raise ValueError("scenarios: the scenario set is empty")
  if pushes.ndim != 2 or pushes.shape[1] != 4:
    raise ValueError(f"scenarios: expected (n, 4) pushes (magnitude N, direction deg, onset s, "
                     f"duration s), got shape {pushes.shape}")
  if pushes.shape[0] == 0:
    raise ValueError("scenarios: the scenario set is empty")
  one = [quiet_stance(push_lib.push(m, np.radians(d), o, t), dtype=dtype)
         for m, d, o, t in pushes]
  return jax.tree.map(lambda *x: jnp.stack(x), *one)


class Terms(NamedTuple):
  """The loss terms of each scenario (`dcmjax.tune.loss`), SI units."""
  capture: jax.Array  # m
  dcm: jax.Array      # m²
  vrp: jax.Array      # 1
  cop: jax.Array      # m²
  step: jax.Array     # m²


class Weights(NamedTuple):
  """Each term's weight (`dcmjax.tune.loss`), per its unit."""
  capture: float = 1e3
  dcm: float = 1e4
  vrp: float = 10.0
  cop: float = 1e4
  step: float = 10.0


class LossConfig(NamedTuple):
  """The capture margin's smoothing (`dcmjax.tune.loss`)."""
  capture_width: float = 0.02  # m, s: the softplus's width


@functools.partial(jax.tree_util.register_dataclass,
                   data_fields=("plant", "base", "scenarios", "keys", "weights", "config",
                                "smoothing"),
                   meta_fields=("steps", "max_steps", "remat", "replan"))
@dataclasses.dataclass(frozen=True)
class Problem:
  """A loss, as a pytree: plant, untuned controller fields, scenarios, the loss's settings.
  Problems of one shape (plant, B, steps, dtype) share compiled programs."""
  plant: object             # a plant of the `envs.base` interface
  base: controller.ControllerParams
  scenarios: Scenario       # leading axis B
  keys: jax.Array           # (B,) noise keys
  weights: Weights
  config: LossConfig
  smoothing: jax.Array      # () N, the deadband's smoothing inside the loss
  steps: int                # control steps of the horizon (static)
  max_steps: int            # (static)
  remat: bool               # jax.checkpoint each control step under reverse mode (static)
  replan: bool = False      # re-solve the footstep during each swing (static)

  @property
  def size(self) -> int:
    return int(self.keys.shape[0])

  @property
  def dtype(self):
    return self.plant.robot.mass.dtype

  @property
  def model(self) -> str:
    return self.plant.name


# Per model: the training set (n pushes over `horizon` s), the plant's config for the
# loss, the box of the z entries of the per-axis gains (None: fixed; a factor either way
# of the paper's value), and whether the search points run the forward loss (a program
# of its own) or the gradient's program (where a second program compiles for minutes).
# The humanoid's loss runs on its differentiable configuration (one constraint-solver
# iteration per physics step) over a short, truncated horizon: it ends about when a
# recovering step lands, so that one loss evaluation and its forward-mode gradient run in
# seconds on a CPU. The reduced-order model's CoM height is constant, so its z entries
# change nothing.
DEFAULTS = {
    "lip": {"n": 32, "horizon": 2.5, "plant": {}, "z_factor": None, "forward_search": True},
    "humanoid": {"n": 8, "horizon": 1.5, "plant": {"differentiable": True}, "z_factor": 2.0,
                 "forward_search": False},
}


def model_defaults(model: str) -> dict:
  if model not in DEFAULTS:
    raise ValueError(f"model: {model!r} is not one of {', '.join(DEFAULTS)}")
  return DEFAULTS[model]


def make_problem(model: str = "lip", scenarios=None, *, n: int | None = None, seed: int = 0,
                 stream: int = 0, distribution: PushDistribution = PushDistribution(),
                 horizon: float | None = None, plant_config: dict | None = None,
                 max_steps: int = 2, weights: Weights = Weights(),
                 config: LossConfig = LossConfig(), smoothing: float = 1.0,
                 remat: bool = True, plant=None, replan: bool | None = None) -> Problem:
  """A `Problem`: `scenarios` ((n, 4) pushes, or a `dcmjax.types.Scenario` batch), else n
  drawn from `distribution` with `seed` and `stream` (0 training, 1 held out).

  n, horizon (s) and the plant default per model (`DEFAULTS`); `plant_config` adds keys
  to the plant's config (`envs.make`), e.g. {"dtype": "float64", "ldot_noise": 2.0} on
  the reduced-order model; `plant` gives a plant instead. A plant that starts from its
  own model (the humanoid) takes only the scenarios' pushes. `replan`: None for the
  plant's default.
  """
  defaults = model_defaults(model)
  n = defaults["n"] if n is None else n
  horizon = defaults["horizon"] if horizon is None else horizon
  if plant is None:
    plant = envs.make(model, **{**defaults["plant"], **(plant_config or {})})
  dtype = plant.robot.mass.dtype
  replan = plant.replan if replan is None else bool(replan)
  if scenarios is None:
    if n < 1:
      raise ValueError(f"n: the scenario set is empty (n = {n})")
    scenarios = sample_pushes(n, seed, stream, distribution)
  with plant.scope():
    if not isinstance(scenarios, Scenario):
      scenarios = scenarios_from_pushes(scenarios, dtype)
    batch = rollout.check_scenarios(scenarios, plant)
    if not (isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0):
      raise ValueError(f"horizon: must be > 0 s, got {horizon}")
    if not smoothing > 0:
      raise ValueError(f"smoothing: must be > 0 N, got {smoothing}")
    steps = int(round(float(horizon) / float(plant.robot.dt)))
    if steps < 1:
      raise ValueError(f"horizon: {horizon} s is shorter than one control step "
                       f"({float(plant.robot.dt)} s)")
    keys = jax.vmap(jax.random.key)(jnp.arange(batch) + 1000 * int(seed) + 100 * int(stream))
    scenarios = rollout.cast(scenarios, dtype)
    # The scenario axis over every local device, where it divides among them.
    if batch % jax.local_device_count() == 0:
      scenarios, keys = rollout.shard((scenarios, keys))
    else:
      warnings.warn(f"tune: {batch} scenarios do not divide among "
                    f"{jax.local_device_count()} devices; they run on one")
    return Problem(plant, controller.default_params(dtype), scenarios, keys,
                   Weights(*map(float, weights)), LossConfig(*map(float, config)),
                   jnp.asarray(smoothing, dtype), steps, int(max_steps), bool(remat), replan)
