"""Closed-loop push-recovery rollouts: `dcmjax.loop.step` over a horizon.

- `rollout(plant, params, scenarios, horizon)`: a whole batch, jitted, the
  step QPs solved only where a step starts (`loop.gathered`).
- `ClosedLoop(plant, params)`: `reset(key, scenario)`, `step(state)` and
  `outcome(state)` for one robot, pure and vmappable (its QPs under
  `lax.cond`: under `vmap` both branches run, so use `rollout` for batches).

Both run the same step; the outcome and its reasons are `dcmjax.loop`'s.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import controller, loop
from dcmjax.loop import REASONS, Limits, Outcome, Record  # noqa: F401  (the rollout's types)
from dcmjax.types import Scenario


def shard(tree, devices=None):
  """`tree`'s leaves split over `devices` (default: every local device) along their
  leading (scenario) axis, by a `NamedSharding` over a 1-D mesh; on one device, as they
  are. The scenarios do not interact, so a rollout's result is the single-device one.
  ValueError if the leading axis does not divide among the devices."""
  devices = jax.local_devices() if devices is None else devices
  if len(devices) == 1:
    return tree
  for leaf in jax.tree.leaves(tree):
    if np.shape(leaf)[0] % len(devices):
      raise ValueError(f"shard: a leading axis of {np.shape(leaf)[0]} does not divide among "
                       f"{len(devices)} devices")
  mesh = jax.sharding.Mesh(np.array(devices), ("scenario",))
  spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("scenario"))
  return jax.device_put(tree, spec)


def check_scenarios(scenarios: Scenario, plant=None) -> int:
  """The batch size B of `scenarios`; ValueError for an empty batch, a scenario field
  with NaN or inf (concrete arrays only: under a trace, values are unknown), or a
  batch larger than the plant's `max_batch`."""
  if not isinstance(scenarios, Scenario):
    raise ValueError(f"scenarios: expected a dcmjax.types.Scenario, got "
                     f"{type(scenarios).__name__}")
  if np.ndim(scenarios.feet) != 3 or np.shape(scenarios.feet)[0] == 0:
    raise ValueError("scenarios: the batch is empty (expected a leading batch axis)")
  batch = int(np.shape(scenarios.feet)[0])
  for path, leaf in jax.tree_util.tree_leaves_with_path(scenarios):
    if isinstance(leaf, jax.core.Tracer) or not jnp.issubdtype(jnp.result_type(leaf),
                                                                 jnp.floating):
      continue
    bad = ~np.isfinite(np.asarray(leaf))
    if bad.any():
      row = int(np.argwhere(bad)[0][0])
      raise ValueError(f"scenarios{jax.tree_util.keystr(path)}: NaN or inf (first in "
                       f"scenario {row})")
  limit = getattr(plant, "max_batch", None)
  if limit is not None and batch > limit:
    raise ValueError(f"scenarios: a batch of {batch} exceeds the {plant.name} plant's "
                     f"max_batch ({limit}); make the plant for a larger batch")
  return batch


def cast(tree, dtype):
  """Floating leaves to `dtype` (the plant's), so float64 gains cannot promote a float32
  loop."""
  floating = lambda x: jnp.issubdtype(jnp.result_type(x), jnp.floating)
  return jax.tree.map(lambda x: jnp.asarray(x, dtype) if floating(x) else x, tree)


def default_group(batch: int) -> int:
  """The rows whose step QPs `rollout` solves at once, by default. On a CPU 32: the work
  grows with the rows solved, and a step starts in a few rows of a control step at a time
  (on the 100 × 100 push map 32 beat B/16, 16, 64 and 128). On an accelerator, where a
  loop iteration costs more than its rows, B/16, at least 8."""
  if jax.default_backend() == "cpu":
    return min(32, batch)
  return max(8, batch // 16)


@functools.partial(jax.jit, static_argnames=("steps", "max_steps", "group", "record", "replan",
                                             "adapt_timing"))
def _rollout(plant, params, scenarios, keys, limits, steps, max_steps, group, record, replan,
             adapt_timing):
  dispatch = loop.gathered(group)

  def body(state, _):
    state, row = loop.step(plant, params, state, dispatch, replan, limits, adapt_timing)
    return state, row if record else None

  state = loop.init(plant, params, keys, scenarios, max_steps)
  state, trace = jax.lax.scan(body, state, None, length=steps)
  if record:
    trace = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), trace)
  return loop.outcome(state), trace


def rollout(plant, params: controller.ControllerParams, scenarios: Scenario,
            horizon: float, keys=None, limits: Limits = Limits(), max_steps: int = 2,
            group: int | None = None, record: bool = False, replan: bool | None = None,
            adapt_timing: bool = False):
  """Runs a batch of closed-loop rollouts for `horizon` seconds.

  Args:
    plant: a plant (`envs.make`), shared by the batch.
    params: `ControllerParams`, shared by the batch.
    scenarios: a `Scenario` with a leading batch axis B.
    horizon: s; runs round(horizon / dt) control steps.
    keys: (B,) PRNG keys for the measurement noise (default: keys 0..B−1).
    max_steps: static, the most steps a rollout may take.
    group: static, rows whose step QPs are solved at once (default: `default_group`).
    record: static; also return a `Record` with a (B, steps) leading shape.
    replan: static; re-solve the footstep during each swing
      (`controller.replan_step`); None: the plant's default (`plant.replan`).
    adapt_timing: static; replanning may also shorten the swing (`controller.replan_step`);
      it replans, so `replan` must not be False.

  Returns:
    (Outcome with leading axis B, Record or None).
  """
  if not all(hasattr(plant, a) for a in ("robot", "reset", "step", "replan")):
    raise ValueError(f"plant: expected a plant of the envs.base interface (envs.make), got "
                     f"{type(plant).__name__}")
  batch = check_scenarios(scenarios, plant)
  if not (isinstance(horizon, (int, float, np.floating)) and np.isfinite(horizon)
          and horizon > 0):
    raise ValueError(f"horizon: must be a finite number > 0 s, got {horizon!r}")
  if max_steps < 1:
    raise ValueError(f"max_steps: must be ≥ 1, got {max_steps}")
  if not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(params)):
    controller.check_params(params)
  robot = plant.robot
  steps = int(round(float(horizon) / float(robot.dt)))
  if steps < 1:
    raise ValueError(f"horizon: {horizon} s is shorter than one control step "
                     f"({float(robot.dt)} s)")
  params = cast(params, robot.mass.dtype)
  if keys is None:
    keys = jax.vmap(jax.random.key)(jnp.arange(batch))
  group = default_group(batch) if group is None else int(group)
  group = min(group, batch)
  replan = check_replan(replan, adapt_timing, plant.replan)
  return _rollout(plant, params, scenarios, keys, limits, steps, max_steps, group, record,
                  replan, bool(adapt_timing))


def check_replan(replan, adapt_timing, default: bool = False) -> bool:
  """Whether the loop replans: `replan`, `default` (the plant's) where None, on with
  `adapt_timing`; ValueError for `adapt_timing` with `replan` False."""
  if adapt_timing and replan is False:
    raise ValueError("adapt_timing: shortens the swing by replanning; it needs replan true "
                     "or null, got false")
  return bool(adapt_timing) or (default if replan is None else bool(replan))


class ClosedLoop(NamedTuple):
  """Plant + controller as one environment for one robot: `reset(key, scenario)`,
  `step(state)`, `outcome(state)`; pure and vmappable. `replan` None: the plant's
  default; `adapt_timing` as for `rollout`."""
  plant: object
  params: controller.ControllerParams
  limits: Limits = Limits()
  max_steps: int = 2
  replan: bool | None = None
  adapt_timing: bool = False

  def reset(self, key, scenario: Scenario) -> loop.LoopState:
    one = lambda x: jnp.asarray(x)[None]
    state = loop.init(self.plant, self.params, one(key), jax.tree.map(one, scenario),
                      self.max_steps)
    return jax.tree.map(lambda x: x[0], state)

  def step(self, state: loop.LoopState) -> loop.LoopState:
    replan = check_replan(self.replan, self.adapt_timing, self.plant.replan)
    batch = jax.tree.map(lambda x: x[None], state)
    batch, _ = loop.step(self.plant, self.params, batch, loop.masked, replan, self.limits,
                         self.adapt_timing)
    return jax.tree.map(lambda x: x[0], batch)

  def outcome(self, state: loop.LoopState) -> Outcome:
    return jax.tree.map(lambda x: x[0], loop.outcome(jax.tree.map(lambda x: x[None], state)))
