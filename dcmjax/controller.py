"""The push-recovery controller: PI DCM law with the DOB, step trigger, QP step choice.

Plant-agnostic: it reads an observation (`envs.lip.Observation`: CoM, its
velocity, the feet, contact flags, measured l̇, time) and returns a command
(`envs.lip.Command`: CoP, CMP, contact, footstep). The reduced-order model and
the humanoid run the same functions.

One control step is split in two so that a batch can solve the step QP only
where it is needed (`dcmjax.rollout`):

  `prepare`: is a step needed now? — the DCM is outside the support polygon by
      more than `trigger_margin` (paper: 1.5 cm) in double support, or the
      scenario starts with a step — and the two QPs (Eq. 11–14), one with each
      foot as the stance foot;
  `finish`: with the two plans (solved only where `prepare` asked), take the
      cheaper converged one, plan its DCM trajectory (Sec. IV-C), and track
      the reference with the DOB-augmented PI law (Eq. 5–9).

The reference is, standing, the centre of the support polygon at rest and,
after a step, the step's trajectory: swing on the stance foot, heel strike at
the planned footstep, double support, final double support to the centre.
A new step may start once the foot is down (a second step when the first did
not capture the DCM), up to `max_steps`.

Step limits are given for the right foot as stance (the left foot steps);
for the left foot as stance they are mirrored in y.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import dcm, polygon, step, tracking, trajectory
from envs.lip import LEFT, RIGHT, Command, LipParams, Observation, support_polygon


class ControllerParams(NamedTuple):
  """Everything tunable, as a pytree of arrays (so `jax.grad` reaches it)."""
  gains: tracking.PIGains
  dob: tracking.DOBParams
  Q: jax.Array               # (2,) Eq. 12 weights
  R: jax.Array               # (2,)
  C: jax.Array               # (2,)
  step_min: jax.Array        # (2,) footstep − stance bounds for the right foot as stance, m
  step_max: jax.Array        # (2,)
  trigger_margin: jax.Array  # () m
  timing: trajectory.StepTiming  # swing, double support, final double support, s


def default_params(dtype=jnp.float32, **overrides) -> ControllerParams:
  """The paper's gains and weights; step limits and the DOB cutoff are ours."""
  f = lambda x: jnp.asarray(x, dtype)
  params = ControllerParams(
      gains=tracking.paper_pi_gains(dtype), dob=tracking.paper_dob_params(dtype),
      Q=f([0.001, 0.001]), R=f([5.0, 0.3]), C=f([0.1, 0.1]),
      step_min=f([-0.5, 0.12]), step_max=f([0.7, 0.6]), trigger_margin=f(0.015),
      timing=trajectory.StepTiming(f(0.5), f(0.5), f(1.0)))
  return params._replace(**{k: f(v) for k, v in overrides.items()})


def check_params(params: ControllerParams):
  """ValueError naming the field: non-finite, negative weights or times, min > max."""
  for path, leaf in jax.tree_util.tree_leaves_with_path(params):
    name = jax.tree_util.keystr(path)
    if not np.all(np.isfinite(np.asarray(leaf))):
      raise ValueError(f"controller{name}: contains NaN or inf")
  for name in ("Q", "R", "C"):
    if np.any(np.asarray(getattr(params, name)) < 0):
      raise ValueError(f"{name}: must be ≥ 0")
  if np.any(np.asarray(params.step_min) > np.asarray(params.step_max)):
    raise ValueError("step_min: exceeds step_max")
  if np.asarray(params.step_min)[1] <= 0:
    raise ValueError("step_min: y must be > 0 (the left foot steps left of the right one)")
  if np.any(np.asarray(params.timing) <= 0):
    raise ValueError("timing: phase durations must be > 0")
  if np.asarray(params.trigger_margin) < 0:
    raise ValueError("trigger_margin: must be ≥ 0")


class ControllerState(NamedTuple):
  tracker: tracking.TrackerState
  stepping: jax.Array   # () bool: following a step trajectory
  stance: jax.Array     # () int32, the current step's stance foot
  start: jax.Array      # () s, the current step's start (lift-off)
  traj: trajectory.Trajectory
  footstep: jax.Array   # (2,) the current step's landing point, m
  steps: jax.Array      # () int32, steps started
  pending: jax.Array    # () bool: a step must start at the next `prepare` ...
  forced: jax.Array     # () int32: ... on this stance foot (−1: either)
  no_plan: jax.Array    # () bool: a step was needed and neither QP converged
  step_foot: jax.Array  # (S,) int32 swing foot of step k (−1: none)
  step_pos: jax.Array   # (S, 2) its landing point, m
  step_time: jax.Array  # (S,) its heel-strike time, s
  xi_ref: jax.Array     # (3,) the last DCM reference, m


def init(plant: LipParams, params: ControllerParams, obs: Observation, step_now, stance,
         max_steps: int) -> ControllerState:
  dtype = obs.com.dtype
  # A placeholder trajectory (unused until a step starts): a plan at the CoM.
  still = step.StepPlan(*[obs.com[:2]] * 5, *[jnp.zeros((), dtype)] * 2, jnp.asarray(False),
                        jnp.zeros(plant.foot.shape[0], dtype))
  traj = trajectory.plan_trajectory(still, obs.com, obs.com, plant.omega, obs.com[:2],
                                    plant.height, params.timing)
  return ControllerState(
      tracking.init_tracker(dtype), jnp.asarray(False), jnp.asarray(0, jnp.int32),
      jnp.zeros((), dtype), traj, jnp.zeros(2, dtype), jnp.asarray(0, jnp.int32),
      jnp.asarray(step_now), jnp.where(step_now, stance, -1).astype(jnp.int32),
      jnp.asarray(False), jnp.full((max_steps,), -1, jnp.int32),
      jnp.zeros((max_steps, 2), dtype), jnp.zeros((max_steps,), dtype), obs.com)


def _problems(plant: LipParams, params: ControllerParams, obs: Observation, xi) -> step.StepProblem:
  """The two QPs, stance = right then left, as a StepProblem with a leading axis of 2."""
  mirror = jnp.array([1.0, -1.0], xi.dtype)
  lo = jnp.stack([params.step_min, jnp.minimum(params.step_min * mirror, params.step_max * mirror)])
  hi = jnp.stack([params.step_max, jnp.maximum(params.step_min * mirror, params.step_max * mirror)])
  two = lambda x: jnp.broadcast_to(x, (2,) + jnp.shape(x))
  return step.StepProblem(
      xi0=two(xi[:2]), omega=two(plant.omega), swing_time=two(params.timing.swing),
      stance=obs.feet, corners=plant.foot[None] + obs.feet[:, None],
      cmp_offset_max=two(plant.cmp_offset_max), step_min=lo, step_max=hi,
      Q=two(params.Q), R=two(params.R), C=two(params.C))


def prepare(plant: LipParams, params: ControllerParams, state: ControllerState,
            obs: Observation):
  """Returns (request, problems): whether a step starts now, and its two QPs."""
  xi = dcm.dcm(obs.com, obs.com_vel, plant.omega)
  support = support_polygon(plant.foot, obs.feet, obs.contact)
  double = obs.contact[0] & obs.contact[1]
  outside = polygon.signed_distance(xi[:2], support) > params.trigger_margin
  request = state.pending | (double & outside)
  return request, _problems(plant, params, obs, xi)


def finish(plant: LipParams, params: ControllerParams, state: ControllerState,
           obs: Observation, request, plans: step.StepPlan, max_steps: int):
  """Starts the chosen step where `request`, tracks the reference; returns (state, command).

  `plans` holds the two QPs' plans (leading axis 2), meaningful only where `request`.
  """
  omega = plant.omega
  dtype = obs.com.dtype
  # The step: the cheaper of the converged plans (the forced stance foot only, if any).
  allowed = plans.converged & jnp.isfinite(plans.cost) & (
      (state.forced < 0) | (jnp.arange(2) == state.forced))
  cost = jnp.where(allowed, plans.cost, jnp.inf)
  stance = jnp.argmin(cost).astype(jnp.int32)
  feasible = jnp.any(allowed)
  start = request & feasible & (state.steps < max_steps)
  plan = jax.tree.map(lambda x: x[stance], plans)
  xi = dcm.dcm(obs.com, obs.com_vel, omega)
  new_traj = trajectory.plan_trajectory(plan, xi, obs.com, omega, obs.feet[stance],
                                        plant.height, params.timing)
  k = jnp.minimum(state.steps, max_steps - 1)
  t_land = obs.t + params.timing.swing
  state = state._replace(
      stepping=state.stepping | start,
      stance=jnp.where(start, stance, state.stance),
      start=jnp.where(start, obs.t, state.start),
      traj=jax.tree.map(lambda a, b: jnp.where(start, a, b), new_traj, state.traj),
      footstep=jnp.where(start, plan.footstep, state.footstep),
      steps=state.steps + start.astype(jnp.int32),
      pending=state.pending & ~request,
      forced=jnp.where(request, -1, state.forced),
      no_plan=state.no_plan | (request & ~feasible),
      step_foot=state.step_foot.at[k].set(jnp.where(start, 1 - stance, state.step_foot[k])),
      step_pos=state.step_pos.at[k].set(jnp.where(start, plan.footstep, state.step_pos[k])),
      step_time=state.step_time.at[k].set(jnp.where(start, t_land, state.step_time[k])))

  # The reference: the step's trajectory, or rest at the support's centre.
  tau = obs.t - state.start
  sample = trajectory.sample(state.traj, tau)
  centre = jnp.concatenate([jnp.mean(obs.feet, axis=0), plant.height[None]])
  xi_ref = jnp.where(state.stepping, sample.xi, centre)
  xi_dot_ref = jnp.where(state.stepping, sample.xi_dot, 0.0)
  ref = tracking.DCMRef(xi_ref, xi_dot_ref, omega, jnp.zeros((), dtype))
  out, tracker = tracking.track(params.gains, params.dob, state.tracker, obs.com, obs.com_vel,
                                ref, plant.mass, obs.ldot, plant.dt)
  swinging = state.stepping & (tau < params.timing.swing)
  contact = jnp.where(swinging, jnp.arange(2) == state.stance, True)
  vrp = out.vrp[:2]
  command = Command(cop=vrp, cmp=vrp, contact=contact, footstep=state.footstep)
  return state._replace(tracker=tracker, xi_ref=xi_ref), command


__all__ = ["ControllerParams", "ControllerState", "default_params", "check_params", "init",
           "prepare", "finish", "RIGHT", "LEFT"]
