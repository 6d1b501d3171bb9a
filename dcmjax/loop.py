"""The closed loop, one control step at a time: controller, plant and monitor.

`step(plant, params, state, dispatch, replan, limits, adapt_timing)` is the one step of
the closed loop, on a batch of robots (leading axis B) that share the plant
and the controller's parameters. `dcmjax.rollout` scans it over a horizon,
`rollout.ClosedLoop` runs it for one robot, and the tuning loss reads its
`Record`. One control step:

  1. `controller.needs_step` for every robot; `controller.begin_step` (the
     step QPs) where a step starts, by `dispatch`; with `replan`,
     `controller.replan_step` likewise during a swing (with `adapt_timing`,
     the swing time left a variable too);
  2. `controller.finish`: the PI law with the DOB, the command;
  3. the plant's step; its realised momentum rate becomes the DOB's l̇_a
     (`controller.feedback`);
  4. the monitor: `fall_reason`, the one fall test, and the step plan's
     flags; a robot that falls is frozen (its plant state stays the last one
     before the fall, in the leaves the plant's `frozen_leaves` names), so nothing
     non-finite reaches an outcome, a map or a gradient.

`dispatch` decides how the step QPs of a batch run: `gathered(group)` solves
them only in the rows that ask, `group` rows at a time (a step starts in a
handful of a rollout's thousand control steps: the fast way for a batch);
`masked` solves every row under one `lax.cond`, taken when any row asks, and
keeps the result where it asked (reverse-differentiable). Both give each row
the same result: robots do not interact.

Outcome (`Outcome`), per robot:
  recovered: the CoM and the DCM at rest (speed < `rest_speed`) inside the
    final support polygon, both feet down, at the end of the horizon;
  otherwise `reason` (`REASONS`): the state went non-finite (nan), the CoM
    fell below `collapse` of the standing height (collapsed: a robot lying
    down), the DCM got `fall_distance` outside the support polygon
    (diverged), a step was needed and neither QP converged (no_plan), or more
    than `max_steps` (step_limit), or it was still moving at the end
    (not_at_rest).
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dcmjax import controller, cpu, dcm, polygon
from dcmjax.types import Scenario

REASONS = ("recovered", "nan", "collapsed", "diverged", "no_plan", "step_limit", "not_at_rest")
RECOVERED, NAN, COLLAPSED, DIVERGED, NO_PLAN, STEP_LIMIT, NOT_AT_REST = range(len(REASONS))


class Limits(NamedTuple):
  """The monitor's thresholds."""
  fall_distance: float = 1.0  # m, the DCM this far outside the support polygon: a fall
  rest_speed: float = 0.02    # m/s, CoM speed at rest
  collapse: float = 0.5       # share of the standing CoM height below which the robot is down


class Monitor(NamedTuple):
  fell: jax.Array        # () bool
  reason: jax.Array      # () int32
  fall_time: jax.Array   # () s (inf: did not fall)
  peak_error: jax.Array  # () max |ξ_r − ξ| over x-y, m
  rest_since: jax.Array  # () s, start of the current stretch at rest (inf: moving)


class Outcome(NamedTuple):
  recovered: jax.Array     # () bool
  reason: jax.Array        # () int32, index into REASONS
  fall_time: jax.Array     # () s, inf when it did not fall
  time_to_rest: jax.Array  # () s, inf when not at rest at the end
  peak_dcm_error: jax.Array  # () m
  steps: jax.Array         # () int32
  step_foot: jax.Array     # (S,) int32 swing foot (0 right, 1 left, −1 none)
  step_pos: jax.Array      # (S, 2) landing point, m
  step_lift: jax.Array     # (S,) lift-off time, s
  step_time: jax.Array     # (S,) heel-strike time, s


class Record(NamedTuple):
  """One control step k of a robot: the state at its end t_k; what was commanded and
  realised over [t_k − dt, t_k)."""
  t: jax.Array             # () s
  com: jax.Array           # (3,) m
  com_vel: jax.Array       # (3,) m/s
  xi: jax.Array            # (3,) DCM estimate, m
  xi_ref: jax.Array        # (3,) DCM setpoint, m
  vrp: jax.Array           # (2,) commanded CMP (the VRP's x-y), m
  cop: jax.Array           # (2,) realised CoP, m
  cmp: jax.Array           # (2,) realised CMP, m
  disturbance: jax.Array   # (3,) the DOB's low-passed l̇ − l̇_a, N
  push: jax.Array          # (3,) applied force, N
  feet: jax.Array          # (2, 2) m
  contact: jax.Array       # (2,) bool
  ldot: jax.Array          # (3,) measured momentum rate, N
  realised_rate: jax.Array  # (3,) the rate the plant's actuation was to realise, N
  support: jax.Array       # (2N, 2) support polygon, m
  configuration: jax.Array  # (nq,) the plant's generalised positions (`Plant.configuration`)
  fell: jax.Array          # () bool: fallen by t_k (the state is then frozen)


class LoopState(NamedTuple):
  plant: object                        # the plant's `envs.base.State`
  controller: controller.ControllerState
  monitor: Monitor


def fall_reason(robot, limits: Limits, obs, support):
  """The one fall test: () int32 `NAN`, `COLLAPSED`, `DIVERGED` or `RECOVERED` (no fall).

  NaN: the CoM, its velocity or the DCM non-finite. Collapsed: the CoM below
  `limits.collapse` × `robot.height` (on the floor ω = √(g/z) is not finite,
  and the feet lie about the CoM, so the DCM need not leave the support
  polygon). Diverged: the DCM `limits.fall_distance` outside `support`.
  """
  xi = dcm.dcm(obs.com, obs.com_vel, controller.observed_omega(obs)[0])
  finite = (jnp.all(jnp.isfinite(obs.com)) & jnp.all(jnp.isfinite(obs.com_vel))
            & jnp.all(jnp.isfinite(xi)))
  down = ~(obs.com[2] > limits.collapse * robot.height)
  beyond = polygon.edge_distance(xi[:2], support)
  return jnp.where(~finite, NAN, jnp.where(down, COLLAPSED, jnp.where(
      beyond > limits.fall_distance, DIVERGED, RECOVERED))).astype(jnp.int32)


def _watch(robot, limits, ctrl_before, mon, ctrl, plant_state) -> Monitor:
  obs, support = plant_state.obs, plant_state.info.support
  reason = fall_reason(robot, limits, obs, support)
  reason = jnp.where(reason != RECOVERED, reason, jnp.where(
      ctrl.no_plan & ~ctrl_before.no_plan, NO_PLAN, jnp.where(
          ctrl.over_limit & ~ctrl_before.over_limit, STEP_LIMIT, RECOVERED)))
  falls = ~mon.fell & (reason != RECOVERED)
  fell = mon.fell | falls
  xi = dcm.dcm(obs.com, obs.com_vel, controller.observed_omega(obs)[0])
  # Norms written out: elementwise, where a reduction over a trailing axis of 2 is a
  # separate, slow kernel on XLA:CPU under vmap.
  miss = ctrl.xi_ref[:2] - xi[:2]
  error = jnp.sqrt(miss[0] ** 2 + miss[1] ** 2)
  speed2 = obs.com_vel[0] ** 2 + obs.com_vel[1] ** 2
  inside = lambda p: polygon.edge_distance(p, support) <= 0
  rest = ((speed2 < limits.rest_speed**2) & inside(xi[:2])
          & inside(obs.com[:2]) & obs.contact[0] & obs.contact[1])
  return Monitor(
      fell=fell, reason=jnp.where(falls, reason, mon.reason),
      fall_time=jnp.where(falls, obs.t, mon.fall_time),
      peak_error=jnp.where(fell, mon.peak_error, jnp.maximum(mon.peak_error, error)),
      rest_since=jnp.where(fell, mon.rest_since, jnp.where(
          rest, jnp.minimum(mon.rest_since, obs.t), jnp.inf)))


def _rows(mask, new, old):
  """Per row of a leading batch axis: `new` where mask, else `old`. A leaf without the
  batch axis is `new`'s: MJX-Warp keeps its contact buffers (sized for all of its worlds,
  more rows than robots, rewritten every physics step) outside the batch."""
  n = mask.shape[0]

  def pick(a, b):
    if a.ndim == 0 or a.shape[0] != n:
      return a
    return jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
  return jax.tree.map(pick, new, old)


def _freeze(plant, mask, before, after):
  """`before` in the rows of `mask`, else `after`, in every leaf of the plant state that the
  plant's `frozen_leaves(state)` marks (all of them where it has none): its next step
  recomputes the others from those."""
  before_leaves, tree = jax.tree.flatten(before)
  kept = (jax.tree.leaves(plant.frozen_leaves(before)) if hasattr(plant, "frozen_leaves")
          else [True] * len(before_leaves))
  return jax.tree.unflatten(tree, [_rows(mask, b, a) if k else a for k, b, a in zip(
      kept, before_leaves, jax.tree.leaves(after))])


def gathered(group: int):
  """A dispatch: `fn` on the rows that ask, `group` at a time (a `while_loop`)."""
  def dispatch(request, fn, ctrl, obs):
    n = request.shape[0]

    def body(carry):
      remaining, ctrl = carry
      idx = jnp.nonzero(remaining, size=group, fill_value=n)[0]
      take = lambda x: x.at[idx].get(mode="clip")
      new = fn(jax.tree.map(take, ctrl), jax.tree.map(take, obs))
      ctrl = jax.tree.map(lambda x, y: x.at[idx].set(y, mode="drop"), ctrl, new)
      return remaining.at[idx].set(False, mode="drop"), ctrl

    return jax.lax.while_loop(lambda c: jnp.any(c[0]), body, (request, ctrl))[1]
  return dispatch


def masked(request, fn, ctrl, obs):
  """A dispatch: `fn` on every row under one `lax.cond` taken when any row asks, kept in
  the rows that asked (no `while_loop`: reverse mode differentiates it)."""
  return jax.lax.cond(jnp.any(request), lambda c: _rows(request, fn(c, obs), c),
                      lambda c: c, ctrl)


def init(plant, params: controller.ControllerParams, keys, scenarios: Scenario,
         max_steps: int) -> LoopState:
  """The batch's state at t = 0 (leading axis B of `keys` and `scenarios`)."""
  robot = plant.robot
  plant_state = jax.vmap(plant.reset)(keys, scenarios)
  ctrl = jax.vmap(controller.init, (None, None, 0, 0, 0, None))(
      robot, params, plant_state.obs, scenarios.step_now, scenarios.stance, max_steps)
  dtype = robot.mass.dtype
  inf = jnp.full(keys.shape, jnp.inf, dtype)
  mon = Monitor(jnp.zeros(keys.shape, bool), jnp.full(keys.shape, RECOVERED, jnp.int32), inf,
                jnp.zeros(keys.shape, dtype), inf)
  return LoopState(plant_state, ctrl, mon)


def step(plant, params: controller.ControllerParams, state: LoopState, dispatch,
         replan: bool, limits: Limits = Limits(), adapt_timing: bool = False):
  """One control step of the batch (the module docstring); returns (LoopState, Record).
  `adapt_timing` (static): replan, and the swing may shorten (`controller.replan_step`)."""
  robot = plant.robot
  over = lambda fn, *axes: jax.vmap(fn, (None, None) + axes)
  plant_state, ctrl, mon = state
  obs = plant_state.obs
  # A fallen robot is frozen: it asks for no more steps.
  request = over(controller.needs_step, 0, 0)(robot, params, ctrl, obs) & ~mon.fell
  begin = lambda c, o: over(controller.begin_step, 0, 0)(robot, params, c, o)
  started = dispatch(request, begin, ctrl, obs)
  if replan or adapt_timing:
    needs_replan = functools.partial(controller.needs_replan, adapt_timing=adapt_timing)
    request = jax.vmap(needs_replan, (None, 0, 0))(params, started, obs) & ~mon.fell
    replan_step = functools.partial(controller.replan_step, adapt_timing=adapt_timing)
    adjust = lambda c, o: over(replan_step, 0, 0)(robot, params, c, o)
    started = dispatch(request, adjust, started, obs)
  new_ctrl, command = over(controller.finish, 0, 0)(robot, params, started, obs)
  # The command is read by the plant's every use of it and by the record: computed once.
  command = cpu.materialise(command)
  new_plant = jax.vmap(plant.step)(plant_state, command)
  new_ctrl = jax.vmap(controller.feedback)(new_ctrl, new_plant.metrics.realised_rate)
  mon = jax.vmap(_watch, (None, None, 0, 0, 0, 0))(robot, limits, ctrl, mon, new_ctrl,
                                                    new_plant)
  new_plant = _freeze(plant, mon.fell, plant_state, new_plant)
  record = jax.vmap(lambda p, c, cmd, fell: _record(plant, p, c, cmd, fell))(
      new_plant, new_ctrl, command, mon.fell)
  return LoopState(new_plant, new_ctrl, mon), record


def _record(plant, plant_state, ctrl, command, fell) -> Record:
  obs, metrics = plant_state.obs, plant_state.metrics
  xi = dcm.dcm(obs.com, obs.com_vel, controller.observed_omega(obs)[0])
  return Record(obs.t, obs.com, obs.com_vel, xi, ctrl.xi_ref, command.cmp, metrics.cop,
                metrics.cmp, ctrl.tracker.dob.filtered, metrics.push, obs.feet, obs.contact,
                obs.ldot, metrics.realised_rate, plant_state.info.support,
                plant.configuration(plant_state), fell)


def outcome(state: LoopState) -> Outcome:
  """Each robot's `Outcome` so far (leading axis B)."""
  ctrl, mon = state.controller, state.monitor
  at_rest = ~mon.fell & jnp.isfinite(mon.rest_since)
  return Outcome(
      recovered=at_rest, reason=jnp.where(mon.fell | at_rest, mon.reason, NOT_AT_REST),
      fall_time=mon.fall_time, time_to_rest=jnp.where(at_rest, mon.rest_since, jnp.inf),
      peak_dcm_error=mon.peak_error, steps=ctrl.steps, step_foot=ctrl.step_foot,
      step_pos=ctrl.step_pos, step_lift=ctrl.step_lift, step_time=ctrl.step_time)
