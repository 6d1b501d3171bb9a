"""The plant interface, its state, and the registry of plants.

A plant is an object with

  robot                      `dcmjax.types.Robot`: what the controller knows of it;
  reset(key, scenario)       -> `State` at t = 0;
  step(state, command)       -> `State` one control step (robot.dt) later;
  configuration(state)       -> (nq,) its generalised positions (what a video renders);
  config                     the keys it was made with (`make`'s);

optionally `frozen_leaves(state)` (the state's structure, a bool for each leaf: those a
fallen robot keeps, `dcmjax.loop`, where its `step` recomputes the others from them;
without it, every leaf); and the attributes `name`, `replan` (the closed loop's default
for replanning the footstep during a swing), `sets_initial_state` (whether `reset` takes the
scenario's feet, CoM and contact, or only its pushes), `max_batch` (the most
robots stepped together, or None), `render_model` (a `mujoco.MjModel`, or
None) and `scope()` (the JAX configuration its programs run under, a context
manager). `reset` and `step` are pure and `jax.vmap` over a batch of states;
a plant is a pytree or hashable, so it passes through `jax.jit`.

`make(name, **config)` builds a registered plant from its default config
(`default_config(name)`) with `config`'s keys replaced; an unknown name or key
is a ValueError that names it. Nothing outside a plant's own module asks
which plant it has.
"""

import importlib
from typing import Any, NamedTuple, Protocol

import jax

from dcmjax.types import Command, Observation, Robot, Scenario


class Metrics(NamedTuple):
  """What the plant realised over the last control step (zeros at reset)."""
  cop: jax.Array            # (2,) CoP, m
  cmp: jax.Array            # (2,) CMP, m
  push: jax.Array           # (3,) applied push, N
  realised_rate: jax.Array  # (3,) the momentum rate its actuation was to realise, N
                            #   (the DOB's l̇_a, Eq. 7)


class Info(NamedTuple):
  support: jax.Array  # (2N, 2) the support polygon of the feet in contact at the step's end, m


class State(NamedTuple):
  """A plant's state: `data` is the plant's own pytree; the rest is the same for every plant."""
  data: Any
  obs: Observation
  metrics: Metrics
  info: Info


class Plant(Protocol):
  name: str
  replan: bool
  sets_initial_state: bool
  max_batch: int | None
  render_model: Any

  @property
  def robot(self) -> Robot: ...

  def reset(self, key: jax.Array, scenario: Scenario) -> State: ...

  def step(self, state: State, command: Command) -> State: ...

  def configuration(self, state: State) -> jax.Array: ...

  @property
  def config(self) -> dict: ...

  def scope(self): ...


# name -> module: each module has `default_config() -> dict` and `make(**config) -> Plant`.
_REGISTRY = {"lip": "envs.lip", "humanoid": "envs.humanoid"}
NAMES = tuple(_REGISTRY)


def _module(name):
  if name not in _REGISTRY:
    raise ValueError(f"model: {name!r} is not one of {', '.join(NAMES)}")
  return importlib.import_module(_REGISTRY[name])


def default_config(name: str) -> dict:
  """The plant's default config, by key."""
  return _module(name).default_config()


def make(name: str, **config) -> Plant:
  """The plant `name` ("lip" or "humanoid") with `config`'s keys over its defaults."""
  module = _module(name)
  known = module.default_config()
  unknown = sorted(set(config) - set(known))
  if unknown:
    raise ValueError(f"{unknown[0]}: not a key of the {name} plant; its keys: "
                     f"{', '.join(sorted(known))}")
  return module.make(**{**known, **config})
