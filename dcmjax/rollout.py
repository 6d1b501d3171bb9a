"""Closed-loop push-recovery rollouts: plant + controller, with each rollout's outcome.

Two ways to run the same controller functions (`dcmjax.controller`):

- `rollout(plant, params, scenarios, horizon)`: a whole batch, jitted. Each
  control step runs `controller.needs_step` for every scenario, then
  `controller.begin_step` (the two QPs) only for those that asked, gathered
  `group` at a time (a step starts in a handful of a rollout's thousand control
  steps), then `controller.finish` and the plant step. Scenarios do not
  interact: which others share the batch or the QP group changes nothing.
- `ClosedLoop(plant, params)`: `reset(key, scenario) -> State` and
  `step(state) -> State` for one scenario, pure and vmappable, with the QPs
  under `lax.cond` (under `vmap` both branches run: use `rollout` for batches).

Outcome (`Outcome`), per rollout:
  recovered: the CoM and the DCM at rest (speed < `rest_speed`) inside the
    final support polygon, both feet down, at the end of the horizon;
  otherwise `reason` (`REASONS`): the state went non-finite, the DCM got
    `fall_distance` outside the support polygon (diverged), a step was
    needed and neither QP converged (no_plan), or more than `max_steps`
    (step_limit), or it was still moving at the end (not_at_rest).
  The distances to the support polygon are `polygon.edge_distance`. A
  rollout that falls keeps its last observation from then on, so nothing
  non-finite reaches the outcome or a map.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import controller, dcm, polygon
from envs import lip

REASONS = ("recovered", "nan", "diverged", "no_plan", "step_limit", "not_at_rest")
RECOVERED, NAN, DIVERGED, NO_PLAN, STEP_LIMIT, NOT_AT_REST = range(len(REASONS))


class Limits(NamedTuple):
  """Outcome thresholds."""
  fall_distance: float = 1.0  # m, DCM outside the support polygon: a fall
  rest_speed: float = 0.02    # m/s, CoM speed at rest


class Monitor(NamedTuple):
  fell: jax.Array        # () bool
  reason: jax.Array      # () int32
  fall_time: jax.Array   # () s (inf: did not fall)
  peak_error: jax.Array  # () max |ξ_r − ξ| over x-y, m
  rest_since: jax.Array  # () s, start of the current stretch at rest (inf: moving)


class Outcome(NamedTuple):
  recovered: jax.Array   # () bool
  reason: jax.Array      # () int32, index into REASONS
  fall_time: jax.Array   # () s, inf when it did not fall
  time_to_rest: jax.Array  # () s, inf when not at rest at the end
  peak_dcm_error: jax.Array  # () m
  steps: jax.Array       # () int32
  step_foot: jax.Array   # (S,) int32 swing foot (0 right, 1 left, −1 none)
  step_pos: jax.Array    # (S, 2) landing point, m
  step_time: jax.Array   # (S,) heel-strike time, s


def _monitor_init(dtype):
  inf = jnp.asarray(jnp.inf, dtype)
  return Monitor(jnp.asarray(False), jnp.asarray(RECOVERED, jnp.int32), inf,
                 jnp.zeros((), dtype), inf)


def _check(plant, limits, ctrl_before, env_before, mon, ctrl, env):
  """The monitor after one control step; a rollout that falls keeps its last observation."""
  obs = env.obs
  xi = dcm.dcm(obs.com, obs.com_vel, controller.observed_omega(obs)[0])
  finite = jnp.all(jnp.isfinite(obs.com)) & jnp.all(jnp.isfinite(obs.com_vel))
  support = env.info["support"]
  beyond = polygon.edge_distance(xi[:2], support)
  reason = jnp.where(~finite, NAN, jnp.where(
      ctrl.no_plan & ~ctrl_before.no_plan, NO_PLAN, jnp.where(
          ctrl.over_limit & ~ctrl_before.over_limit, STEP_LIMIT,
          jnp.where(beyond > limits.fall_distance, DIVERGED, RECOVERED))))
  falls = ~mon.fell & (reason != RECOVERED)
  fell = mon.fell | falls
  error = jnp.where(finite, jnp.linalg.norm(ctrl.xi_ref[:2] - xi[:2]), 0.0)
  rest = ((jnp.linalg.norm(obs.com_vel[:2]) < limits.rest_speed) & (beyond <= 0)
          & (polygon.edge_distance(obs.com[:2], support) <= 0) & obs.contact[0] & obs.contact[1])
  mon = Monitor(
      fell=fell, reason=jnp.where(falls, reason, mon.reason),
      fall_time=jnp.where(falls, obs.t, mon.fall_time),
      peak_error=jnp.where(fell, mon.peak_error, jnp.maximum(mon.peak_error, error)),
      rest_since=jnp.where(fell, mon.rest_since, jnp.where(
          rest, jnp.minimum(mon.rest_since, obs.t), jnp.inf)))
  obs = jax.tree.map(lambda old, new: jnp.where(fell, old, new), env_before.obs, obs)
  return env._replace(obs=obs), mon


def _outcome(ctrl_state, mon) -> Outcome:
  at_rest = ~mon.fell & jnp.isfinite(mon.rest_since)
  return Outcome(
      recovered=at_rest, reason=jnp.where(mon.fell | at_rest, mon.reason, NOT_AT_REST),
      fall_time=mon.fall_time, time_to_rest=jnp.where(at_rest, mon.rest_since, jnp.inf),
      peak_dcm_error=mon.peak_error, steps=ctrl_state.steps, step_foot=ctrl_state.step_foot,
      step_pos=ctrl_state.step_pos, step_time=ctrl_state.step_time)


def _where_requested(fn, request, args, group: int):
  """args[0] updated by fn(*args) in the rows where `request`, `group` rows at a time."""
  n = request.shape[0]

  def body(carry):
    remaining, first = carry
    idx = jnp.nonzero(remaining, size=group, fill_value=n)[0]
    rows = jax.tree.map(lambda x: x.at[idx].get(mode="clip"), (first,) + tuple(args[1:]))
    new = fn(*rows)
    first = jax.tree.map(lambda x, y: x.at[idx].set(y, mode="drop"), first, new)
    return remaining.at[idx].set(False, mode="drop"), first

  return jax.lax.while_loop(lambda c: jnp.any(c[0]), body, (request, args[0]))[1]


class Record(NamedTuple):
  """Per control step of a recorded rollout (each with a leading time axis)."""
  t: jax.Array
  com: jax.Array        # (3,)
  com_vel: jax.Array    # (3,)
  xi: jax.Array         # (3,) DCM estimate
  xi_ref: jax.Array     # (3,) DCM setpoint
  vrp: jax.Array        # (2,) commanded VRP (x-y)
  cop: jax.Array        # (2,) realised CoP
  cmp: jax.Array        # (2,) realised CMP
  disturbance: jax.Array  # (3,) DOB estimate l̇_d, N
  push: jax.Array       # (3,) applied force, N
  feet: jax.Array       # (2, 2)
  contact: jax.Array    # (2,)
  ldot: jax.Array       # (3,) measured momentum rate, N
  plant: dict           # what else the plant reports (the humanoid: "qpos",
                        #   "realised_rate")


def _record(plant, env_state, ctrl_state, command):
  obs = env_state.obs
  return Record(obs.t, obs.com, obs.com_vel,
                dcm.dcm(obs.com, obs.com_vel, controller.observed_omega(obs)[0]),
                ctrl_state.xi_ref, command.cmp, env_state.metrics["cop"],
                env_state.metrics["cmp"], ctrl_state.tracker.dob.filtered,
                env_state.metrics["push"], obs.feet, obs.contact, obs.ldot,
                {k: v for k, v in env_state.metrics.items()
                 if k in ("qpos", "realised_rate")})


def _feedback(ctrl_state, env_state):
  """The DOB's l̇_a is the rate the plant realised, where the plant reports one."""
  rate = env_state.metrics.get("realised_rate")
  if rate is None:
    return ctrl_state
  return ctrl_state._replace(tracker=ctrl_state.tracker._replace(commanded=rate))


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


def as_env(plant):
  """`envs.lip.LipParams` → `envs.lip.LipEnv`; a plant with `robot`, `reset` and `step`
  (`LipEnv`, `dcmjax.wholebody.HumanoidPlant`) as it is."""
  if isinstance(plant, lip.LipParams):
    return lip.LipEnv(plant)
  if not all(hasattr(plant, a) for a in ("robot", "reset", "step")):
    raise TypeError(f"plant: expected LipParams or an env with robot, reset and step, "
                    f"got {type(plant).__name__}")
  return plant


@functools.partial(jax.jit, static_argnames=("steps", "max_steps", "group", "record", "replan"))
def _rollout(env, params, scenarios, keys, limits, steps, max_steps, group, record, replan):
  robot = env.robot
  batched = lambda fn, *axes: jax.vmap(fn, (None, None) + axes)
  env_state = jax.vmap(env.reset)(keys, scenarios)
  ctrl_state = batched(controller.init, 0, 0, 0, None)(
      robot, params, env_state.obs, scenarios.step_now, scenarios.stance, max_steps)
  mon = jax.tree.map(lambda x: jnp.broadcast_to(x, keys.shape), _monitor_init(robot.mass.dtype))
  begin = functools.partial(batched(controller.begin_step, 0, 0), robot, params)
  adjust = functools.partial(batched(controller.replan_step, 0, 0), robot, params)

  def body(carry, _):
    env_state, ctrl_state, mon = carry
    obs = env_state.obs
    # A fallen rollout is frozen: it asks for no more steps.
    request = batched(controller.needs_step, 0, 0)(robot, params, ctrl_state, obs) & ~mon.fell
    started = _where_requested(begin, request, (ctrl_state, obs), group)
    if replan:
      request = jax.vmap(controller.needs_replan, (None, 0, 0))(params, started, obs) & ~mon.fell
      started = _where_requested(adjust, request, (started, obs), group)
    new_ctrl, command = batched(controller.finish, 0, 0)(robot, params, started, obs)
    new_env = jax.vmap(env.step)(env_state, command)
    new_ctrl = jax.vmap(_feedback)(new_ctrl, new_env)
    new_env, mon = jax.vmap(_check, (None, None, 0, 0, 0, 0, 0))(
        robot, limits, ctrl_state, env_state, mon, new_ctrl, new_env)
    out = jax.vmap(_record, (None, 0, 0, 0))(robot, new_env, new_ctrl, command) if record else None
    return (new_env, new_ctrl, mon), out

  (env_state, ctrl_state, mon), trace = jax.lax.scan(body, (env_state, ctrl_state, mon), None,
                                                     length=steps)
  outcome = jax.vmap(_outcome)(ctrl_state, mon)
  if record:
    trace = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), trace)
  return outcome, trace


def rollout(plant, params: controller.ControllerParams, scenarios: lip.Scenario,
            horizon: float, keys=None, limits: Limits = Limits(), max_steps: int = 2,
            group: int | None = None, record: bool = False, replan: bool = False):
  """Runs a batch of closed-loop rollouts for `horizon` seconds.

  Args:
    plant: `envs.lip.LipParams` (the reduced-order model), or a plant with
      its interface (`as_env`), e.g. `dcmjax.wholebody.HumanoidPlant`; shared
      by the batch.
    params: `ControllerParams`, shared by the batch.
    scenarios: a `Scenario` with a leading batch axis B.
    horizon: s; runs round(horizon / dt) control steps.
    keys: (B,) PRNG keys for the measurement noise (default: keys 0..B−1).
    max_steps: static, the most steps a rollout may take.
    group: static, QPs solved at once (default: B/16, at least 8).
    record: static; also return a `Record` with a (B, steps) leading shape.
    replan: static; re-solve the footstep during each swing (`controller.replan_step`).

  Returns:
    (Outcome with leading axis B, Record or None).
  """
  env = as_env(plant)
  batch = scenarios.feet.shape[0]
  if batch == 0:
    raise ValueError("scenarios: the batch is empty")
  worlds = getattr(getattr(env, "env", None), "worlds", None)
  if worlds is not None and batch > worlds:
    raise ValueError(f"scenarios: a batch of {batch} exceeds the MJX-Warp env's worlds "
                     f"({worlds}), which size its contact buffer; make it with "
                     f"HumanoidEnv(impl='warp', worlds={batch})")
  _check_finite(scenarios)
  if not horizon > 0:
    raise ValueError(f"horizon: must be > 0, got {horizon}")
  if max_steps < 1:
    raise ValueError(f"max_steps: must be ≥ 1, got {max_steps}")
  robot = env.robot
  steps = int(round(float(horizon) / float(robot.dt)))
  params = _cast(params, robot.mass.dtype)
  if keys is None:
    keys = jax.vmap(jax.random.key)(jnp.arange(batch))
  group = max(8, batch // 16) if group is None else int(group)
  group = min(group, batch)
  return _rollout(env, params, scenarios, keys, limits, steps, max_steps, group, record,
                  bool(replan))


def replans(model: str, replan) -> bool:
  """A config's `replan`: true or false as given; None (null) for the model's default,
  on for the humanoid, off (the paper) for the reduced-order model."""
  if replan is None:
    return model == "humanoid"
  if not isinstance(replan, bool):
    raise ValueError(f"replan: expected true, false or null, got {replan!r}")
  return replan


def _check_finite(scenarios: lip.Scenario):
  """ValueError naming a scenario field with NaN or inf (concrete arrays only: under a
  trace, values are unknown)."""
  for path, leaf in jax.tree_util.tree_leaves_with_path(scenarios):
    if isinstance(leaf, jax.core.Tracer) or not jnp.issubdtype(jnp.result_type(leaf), jnp.floating):
      continue
    bad = ~np.isfinite(np.asarray(leaf))
    if bad.any():
      row = int(np.argwhere(bad)[0][0])
      raise ValueError(f"scenarios{jax.tree_util.keystr(path)}: NaN or inf (first in "
                       f"scenario {row})")


def _cast(tree, dtype):
  """Floating leaves to the plant's dtype, so float64 gains cannot promote a float32 loop."""
  return jax.tree.map(lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.result_type(x),
                                                                         jnp.floating) else x,
                      tree)


class ClosedLoopState(NamedTuple):
  env: lip.State
  controller: controller.ControllerState
  monitor: Monitor


class ClosedLoop(NamedTuple):
  """Plant + controller as one environment: `reset(key, scenario)`, `step(state)`.

  Pure and vmappable; `outcome(state)` reads the result so far. The same
  functions as `rollout`, with each QP pair under `lax.cond`. `plant` as in
  `rollout`.
  """
  plant: object
  params: controller.ControllerParams
  limits: Limits = Limits()
  max_steps: int = 2
  replan: bool = False

  def reset(self, key, scenario: lip.Scenario) -> ClosedLoopState:
    env = as_env(self.plant)
    env_state = env.reset(key, scenario)
    ctrl = controller.init(env.robot, self.params, env_state.obs, scenario.step_now,
                           scenario.stance, self.max_steps)
    return ClosedLoopState(env_state, ctrl, _monitor_init(env.robot.mass.dtype))

  def step(self, state: ClosedLoopState) -> ClosedLoopState:
    env, obs = as_env(self.plant), state.env.obs
    ctrl, command = controller.control(env.robot, self.params, state.controller, obs, self.replan)
    env_state = env.step(state.env, command)
    ctrl = _feedback(ctrl, env_state)
    env_state, mon = _check(env.robot, self.limits, state.controller, state.env, state.monitor,
                            ctrl, env_state)
    return ClosedLoopState(env_state, ctrl, mon)

  def outcome(self, state: ClosedLoopState) -> Outcome:
    return _outcome(state.controller, state.monitor)
