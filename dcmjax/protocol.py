"""A push protocol in the style of IHMC's push-recovery tests: long pushes during a swing.

`dcmjax protocol` (`run`): every trial starts from quiet double stance with a step on the
right foot at t = 0 (the left foot swings; `Scenario.step_now`), and is pushed while the
foot is in the air:

  * the push lasts `push_share` (0.8) × the swing time T of that step, and starts at a
    random phase of the swing, uniform over [0, 1 − push_share)·T, so that it ends
    before heel strike;
  * its size is a velocity change of the CoM, Δv (m/s): the force m·Δv/duration
    (`envs.push.to_force`), m the robot's mass;
  * four directions, each with its Δv (`pushes`): forward (+x) and backward (−x)
    0.6 m/s; outward 0.5 m/s, towards the swing foot's side (+y, away from the stance
    foot: the swing foot can step under the push); inward 0.3 m/s, towards the stance
    foot's side (−y: the swing foot would have to cross over).

T is the swing the controller chooses for that step from rest (`first_swing`: the same
for every trial, the push coming later). A trial succeeds when the rollout recovers
(`dcmjax.loop.Outcome.recovered`: at rest in its support polygon at the end of the
horizon). Writes `OUT/summary.json`: per direction the Δv, the force, the trials, the
successes, the success rate with its 95% Wilson interval, and the reasons of the
failures (`dcmjax.loop.REASONS`); T, the push duration and the config.
"""

import dataclasses
import functools
import json
import math
import os
from typing import NamedTuple

import jax
import numpy as np

from dcmjax import controller, loop
from dcmjax.config import ControllerConfig

# name -> (direction, rad: world frame, the right foot the stance; Δv, m/s)
PUSHES = {"forward": (0.0, 0.6), "backward": (math.pi, 0.6),
          "outward": (0.5 * math.pi, 0.5), "inward": (-0.5 * math.pi, 0.3)}


@dataclasses.dataclass
class ProtocolConfig(ControllerConfig):
  """The protocol (the module docstring); the controller's keys are `ControllerConfig`'s."""
  model: str = "humanoid"     # a plant of `envs.make`: "humanoid" or "lip"
  backend: str | None = None  # the humanoid's physics: "jax", "warp"; None: the plant's
  trials: int = 50            # per direction
  seed: int = 0               # of the swing phases
  push_share: float = 0.8     # push duration / swing time
  pushes: dict = dataclasses.field(default_factory=lambda: {k: v[1] for k, v in PUSHES.items()})
  # m/s, the Δv of each direction of PUSHES
  horizon: float = 5.0        # s


def _check(config: ProtocolConfig):
  import envs
  known = envs.default_config(config.model)  # ValueError naming an unknown model
  if config.backend is not None and "impl" not in known:
    raise ValueError(f"backend: the {config.model} plant has one physics; leave it out")
  if isinstance(config.trials, bool) or not isinstance(config.trials, int) or config.trials < 1:
    raise ValueError(f"trials: expected an integer ≥ 1, got {config.trials!r}")
  if isinstance(config.seed, bool) or not isinstance(config.seed, int) or config.seed < 0:
    raise ValueError(f"seed: expected an integer ≥ 0, got {config.seed!r}")
  share = config.push_share
  if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 < share <= 1:
    raise ValueError(f"push_share: expected a number in (0, 1], got {share!r}")
  if not isinstance(config.pushes, dict) or not config.pushes:
    raise ValueError(f"pushes: expected {{direction: Δv m/s}} of {', '.join(PUSHES)}")
  for name, dv in config.pushes.items():
    if name not in PUSHES:
      raise ValueError(f"pushes: {name!r} is not one of {', '.join(PUSHES)}")
    if isinstance(dv, bool) or not isinstance(dv, (int, float)) or not (
        math.isfinite(dv) and dv >= 0):
      raise ValueError(f"pushes.{name}: expected a Δv ≥ 0 m/s, got {dv!r}")
  horizon = config.horizon
  if isinstance(horizon, bool) or not isinstance(horizon, (int, float)) or not (
      math.isfinite(horizon) and horizon > 0):
    raise ValueError(f"horizon: must be a finite number > 0 s, got {horizon!r}")


def _scenarios(pushes, onsets, duration):
  """Quiet stance, a step on the right foot at t = 0, one push each: pushes (n, 2) of
  (force N, direction rad), onsets (n,) s."""
  import jax.numpy as jnp

  from dcmjax.types import RIGHT, quiet_stance
  from envs import push as push_lib

  n = len(onsets)
  schedule = push_lib.PushSchedule(
      magnitude=jnp.asarray(pushes[:, :1], jnp.float32),
      direction=jnp.asarray(pushes[:, 1:], jnp.float32),
      onset=jnp.asarray(np.asarray(onsets)[:, None], jnp.float32),
      duration=jnp.full((n, 1), duration, jnp.float32))
  one = quiet_stance(push_lib.push(0.0, 0.0))._replace(step_now=jnp.asarray(True),
                                                      stance=jnp.asarray(RIGHT))
  scenarios = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), one)
  return scenarios._replace(push=schedule)


@functools.partial(jax.jit, static_argnames="max_steps")
def _first_plan(plant, params, keys, scenarios, max_steps):
  """`controller.begin_step` at the loop's first control step, jitted once a process (plant
  and parameters are arguments: equal plants share the compiled program)."""
  state = loop.init(plant, params, keys, scenarios, max_steps)
  begin = jax.vmap(controller.begin_step, (None, None, 0, 0))
  return begin(plant.robot, params, state.controller, state.plant.obs)


def first_swing(plant, params, max_steps: int) -> float:
  """T, s: the swing the controller chooses for the protocol's step, from rest (the loop's
  first control step, `controller.begin_step`, before any push acts); ValueError if it
  finds no plan."""
  scenario = _scenarios(np.zeros((1, 2)), np.zeros(1), 1.0)
  with plant.scope():
    ctrl = _first_plan(plant, params, jax.vmap(jax.random.key)(np.arange(1)), scenario,
                       max_steps)
  if not bool(ctrl.stepping[0]):
    raise ValueError("the controller finds no step from quiet stance (no_plan); the "
                     "protocol needs one")
  return float(ctrl.swing[0])


def wilson(successes: int, trials: int, z: float = 1.96):
  """The Wilson score interval (lo, hi) of a success rate."""
  p = successes / trials
  centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
  half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials**2)) / (1 + z * z / trials)
  return max(0.0, centre - half), min(1.0, centre + half)


class Trials(NamedTuple):
  """The protocol's rollouts: `scenarios` (a batch, direction-major, `trials` a direction)
  on `plant` under `params`."""
  plant: object
  params: object
  scenarios: object
  names: list           # the directions, in the batch's order
  forces: np.ndarray    # (directions,) N
  swing: float          # s, the step's swing time T
  duration: float       # s, each push's


def trials(config: ProtocolConfig) -> Trials:
  """The checked config's plant, controller and scenarios; ValueError names a bad key."""
  import envs
  from dcmjax import config as config_lib
  from envs import push as push_lib

  _check(config)
  params = config_lib.to_params(config)
  options = {} if config.backend is None else {"impl": config.backend}
  plant = envs.make(config.model, **options)
  swing = first_swing(plant, params, config.max_steps)
  duration = config.push_share * swing
  mass = float(plant.robot.mass)
  rng = np.random.default_rng(config.seed)
  names = list(config.pushes)
  forces = np.array([float(push_lib.to_force(config.pushes[name], "m/s", duration, mass))
                     for name in names])
  rows = np.repeat(np.stack([forces, [PUSHES[name][0] for name in names]], -1),
                   config.trials, axis=0)
  onsets = rng.uniform(0.0, (1.0 - config.push_share) * swing, rows.shape[0])
  return Trials(plant, params, _scenarios(rows, onsets, duration), names, forces, swing,
                duration)


def run(config: ProtocolConfig, out_dir: str | None = None) -> dict:
  """Runs the protocol; returns (and writes to `out_dir`/summary.json) the summary."""
  from dcmjax import rollout

  t = trials(config)
  with t.plant.scope():
    outcome, _ = rollout.rollout(t.plant, t.params, t.scenarios, float(config.horizon),
                                 max_steps=config.max_steps, replan=config.replan,
                                 adapt_timing=config.adapt_timing)
  recovered = np.asarray(outcome.recovered).reshape(len(t.names), config.trials)
  reasons = np.asarray(outcome.reason).reshape(len(t.names), config.trials)
  directions = {}
  for k, name in enumerate(t.names):
    wins = int(recovered[k].sum())
    failed = reasons[k][~recovered[k]]
    directions[name] = {
        "delta_v": float(config.pushes[name]), "force": float(t.forces[k]),
        "direction_deg": math.degrees(PUSHES[name][0]),
        "trials": config.trials, "recovered": wins, "success_rate": wins / config.trials,
        "wilson_95": list(wilson(wins, config.trials)),
        "failures": {loop.REASONS[r]: int(np.sum(failed == r)) for r in np.unique(failed)}}
  summary = {"model": config.model, "swing_time": t.swing, "push_duration": t.duration,
             "mass": float(t.plant.robot.mass), "directions": directions,
             "config": dataclasses.asdict(config)}
  if out_dir is not None:
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
      json.dump(summary, f, indent=2)
  return summary


def table(summary: dict) -> str:
  """The summary as a Markdown table."""
  lines = [f"{summary['model']}: swing {summary['swing_time']:.2f} s, pushes of "
           f"{summary['push_duration']:.2f} s during it, {summary['mass']:.1f} kg", "",
           "| push | Δv (m/s) | force (N) | recovered | success rate | 95% interval | failures |",
           "|---|---:|---:|---:|---:|---|---|"]
  for name, d in summary["directions"].items():
    lo, hi = d["wilson_95"]
    fails = ", ".join(f"{k} {v}" for k, v in d["failures"].items()) or "—"
    lines.append(f"| {name} | {d['delta_v']:g} | {d['force']:.0f} | {d['recovered']}/"
                 f"{d['trials']} | {100 * d['success_rate']:.0f}% | {100 * lo:.0f}–"
                 f"{100 * hi:.0f}% | {fails} |")
  return "\n".join(lines)


def _handler(args):
  from dcmjax import config as config_lib
  from dcmjax import inputs

  overrides = {"model": args.model, "backend": args.backend, "trials": args.trials,
               "seed": args.seed}
  config = inputs.load_config(ProtocolConfig, args.config, overrides)
  inputs.check_output(args.out, folder=True)
  if args.gains is not None:
    config = config_lib.with_gains(config, args.gains)
  summary = run(config, args.out)
  print(table(summary))
  print(f"\nwrote {args.out}/summary.json")


def add_parser(subparsers):
  """Registers the `protocol` subcommand; returns its parser."""
  p = subparsers.add_parser(
      "protocol", help="IHMC-style pushes during a swing: success rates",
      description="Pushes a robot during a step's swing, in the style of IHMC's "
      "push-recovery tests: pushes lasting 0.8 of the swing time at a random phase of it, "
      "0.6 m/s forward and backward, 0.5 outward and 0.3 inward (a Δv of the CoM); prints "
      "each direction's success rate and writes OUT/summary.json.")
  p.add_argument("--model", help="plant: humanoid (default, the MJX thor_lite) or lip")
  p.add_argument("--backend", choices=("jax", "warp"), help="the humanoid's physics")
  p.add_argument("--trials", type=int, help="trials per direction (default 50)")
  p.add_argument("--seed", type=int, help="seed of the swing phases (default 0)")
  p.add_argument("--gains", metavar="FILE", help="a gains.json from `dcmjax tune`")
  p.add_argument("--config", help="JSON file overriding any ProtocolConfig key by name")
  p.add_argument("--out", default="protocol", help="output folder (default ./protocol)")
  p.set_defaults(func=_handler)
  return p
