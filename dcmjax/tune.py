"""Gain tuning through differentiable push-recovery rollouts (issue 5).

`make_loss("lip")` gives `(loss, params0)`: `loss(params)` is a pure scalar
function of a `Gains` pytree in natural units (1/s, Hz, N, m, as the
`ControllerParams` fields), and `params0` the paper's gains. `fit` descends
its gradient (optax Adam in log space); `cma_es` and `random_search` are the
zeroth-order baselines on the same rollout budget; `run` (`dcmjax tune`)
tunes, compares on held-out pushes and writes gains.json, result.json and
loss curves; `load_gains` reads a gains.json onto a `ControllerParams`.

The rollout. Each scenario is quiet double stance and one push, drawn from a
seeded distribution (`PushDistribution`: magnitude, direction, onset,
duration), run for `horizon` s under the controller of `dcmjax.controller`
on a plant: the reduced-order model (`envs.lip`, model "lip") or the MJX
humanoid under the whole-body controller (`dcmjax.wholebody.HumanoidPlant`,
model "humanoid"). It is `rollout.rollout`'s loop with one change that makes
it reverse-differentiable: the step QPs of the whole batch run under one
`lax.cond`, taken at the control steps where some scenario asks for a step (a
handful of a rollout's hundreds), and a scenario takes their result only
where it asked (`_simulate`; the outcome equals `rollout.rollout`'s). With
replanning (the humanoid's default, `rollout.replans`) the mid-swing
re-solves run the same way. A rollout that falls is frozen (its plant state
from then on is the last one before the fall), so its terms stay finite.

The humanoid (`make_problem("humanoid")`): the differentiable MJX
configuration (`envs.humanoid.HumanoidEnv(differentiable=True)`: one
constraint-solver iteration per physics step), float32 (its programs run with
x64 off whatever the caller's setting), and short, truncated horizons
(`DEFAULTS`: 4 pushes over 0.75 s, which ends about when a recovering step
lands). On 2 CPU cores one loss evaluation of those defaults with its
forward-mode gradient (23 tangents) runs in about 2 s and compiles in 1.5 to
2.5 minutes; the loss alone compiles in about 1 minute and runs in 0.2 s;
`dcmjax tune --model humanoid` on defaults took 250 s on a cold compilation
cache and 128 s on a warm one. The
truncation is the price: the loss sees a push, the trigger and the first
step, not whether the robot comes to rest, so `check` judges the result on
the true closed loop (the model's own solver, a few seconds).

The loss: the mean over the B scenarios of Σ_i w_i J_i, with, per scenario
over the horizon T (means over its N = T/dt control steps; x-y throughout):

  J_dcm  = (1/T)∫ |ξ_r − ξ|² dt           m²  DCM tracking error (Eq. 5's error),
                                              w = 1e4 /m² (so cm²);
  J_vrp  = (1/T)∫ |l̇_r / (m g)|² dt       1   VRP effort: the commanded horizontal
                                              momentum rate l̇_r = mω²(x − r_vrp)
                                              (Eq. 6), in body weights; w = 10;
  J_cop  = (1/T)∫ |r_cmp − r_cop|² dt      m²  CoP effort: the realised CMP's offset
                                              from the CoP, the torque about the CoM
                                              (Eq. 4: [τ_y, −τ_x]/(mg)); w = 1e4 /m²;
  J_step = Σ_k |p_k − p_k⁻|²               m²  step length: each footstep p_k against
                                              where that foot stood; w = 10 /m²;
  J_fall = (1/T)∫ s·softplus((d − b)/s) dt  m   falling surrogate: d the DCM's distance
                                              outside the support polygon, b = 0.3 m
                                              the capture bound (a recovering step
                                              keeps d about below it), s = 0.02 m;
                                              w = 100 /m.

After a fall (the DCM 1 m outside the polygon, `rollout.Limits`) J_dcm, J_vrp
and J_cop stop accumulating and d stays at its last value for the rest of
the horizon, so a fall costs about (1 − b)·w per unit of the horizon left.
`Weights` holds the weights, `LossConfig` b and s. The DOB's deadband is
smoothed (`tracking.dob_estimate`, width `smoothing`, 1 N) inside the loss.

Gradients. The loss is piecewise smooth in the gains: the discrete events
(the step trigger's control step, the QP's choice of stance foot, the fall's
control step) are piecewise constant in them, and `jax.grad` gives the
derivative within a piece, the pathwise one. `loss_and_grad` computes the
same derivative in forward mode (one rollout carrying the ~20 tangents),
whose program compiles in about a third of reverse mode's time. The trigger
margin enters only the trigger's comparison, so its gradient is zero; yet
it is the loss's strongest lever (it decides whether and when to step), so
`fit` searches it without derivatives (a scan, then ±δ steps). The jumps at
the events are where the pathwise gradient is blind: see `fit` and `run`'s
comparison with CMA-ES.

Search space (`Space`): θ = ln p on the free entries of the flat parameter
vector, in a box (`BOUNDS`, a factor of 10 either way of the paper's values
unless listed), so positivity and bounds hold by construction (the box by
projection). For the reduced-order model the z entries are fixed: its CoM
height is constant, so they change nothing. On the humanoid they are free
(23 entries): its CoM height moves, and the vertical PI law and DOB reach
the loss through ω (at the paper's gains on the default loss, ∂L/∂ln k_xi,z
is about a quarter of ∂L/∂ln k_xi,x).

Checks (`check`, `check_gains_file`): given `ControllerParams` on a plant's
true closed loop (`rollout.rollout`; the humanoid's non-differentiable
`HumanoidEnv()` with replanning, 3 s), the capture-map area (the share of
the `capture_grid` pushes survived), the RMS DCM error and the falls on
held-out pushes; `run` writes them for the paper's and the tuned gains, on
its plant and those of `check_on` (`dcmjax tune --check-on`), and `dcmjax
tune --check GAINS` checks a gains.json without tuning.
"""

import concurrent.futures
import contextlib
import dataclasses
import functools
import json
import math
import os
import sys
import time
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from dcmjax import controller, dcm, polygon, rollout, tracking
from envs import lip
from envs import push as push_lib

MODELS = ("lip", "humanoid")
TUNED = ("gains", "dob", "Q", "R", "C", "trigger_margin")  # the ControllerParams fields


class Gains(NamedTuple):
  """The tuned parameters, named as the `ControllerParams` fields, natural units."""
  gains: tracking.PIGains   # k_xi (3,) 1/s, k_int (3,) 1/s², integral_limit (3,) m·s
  dob: tracking.DOBParams   # cutoff () Hz, deadband (3,) N, k_d (3,); smoothing None (the
                            #   loss sets its own)
  Q: jax.Array              # (2,) Eq. 12 weights
  R: jax.Array              # (2,)
  C: jax.Array              # (2,)
  trigger_margin: jax.Array  # () m


def paper_gains(dtype=jnp.float32) -> Gains:
  """The paper's gains, weights and trigger (`controller.default_params`)."""
  return from_controller(controller.default_params(dtype))


def from_controller(params: controller.ControllerParams) -> Gains:
  return Gains(params.gains, params.dob._replace(smoothing=None),
               *[getattr(params, name) for name in TUNED[2:]])


def to_controller(params: controller.ControllerParams, gains: Gains,
                  smoothing=None) -> controller.ControllerParams:
  """`params` with the tuned fields of `gains`; the deadband smoothed by `smoothing` (N)."""
  dob = gains.dob._replace(smoothing=smoothing)
  return params._replace(gains=gains.gains, dob=dob,
                         **{name: getattr(gains, name) for name in TUNED[2:]})


# --- the scenarios ----------------------------------------------------------------

class PushDistribution(NamedTuple):
  """One push per scenario: uniform magnitude, direction, onset and duration (ours)."""
  magnitude: tuple = (40.0, 300.0)  # N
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


def scenarios_from_pushes(pushes, dtype=jnp.float32) -> lip.Scenario:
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
  one = [lip.quiet_stance(push_lib.push(m, np.radians(d), o, t), dtype=dtype)
         for m, d, o, t in pushes]
  return jax.tree.map(lambda *x: jnp.stack(x), *one)


# --- the loss ---------------------------------------------------------------------

class Terms(NamedTuple):
  """The loss terms of each scenario (module docstring), SI units."""
  dcm: jax.Array   # m²
  vrp: jax.Array   # 1
  cop: jax.Array   # m²
  step: jax.Array  # m²
  fall: jax.Array  # m


class Weights(NamedTuple):
  """Each term's weight (module docstring), per its unit."""
  dcm: float = 1e4
  vrp: float = 10.0
  cop: float = 1e4
  step: float = 10.0
  fall: float = 100.0


class LossConfig(NamedTuple):
  """The falling surrogate's shape (module docstring)."""
  fall_bound: float = 0.3    # m, b: the DCM's distance outside the support polygon that a
                             #   recovering step stays within
  fall_width: float = 0.02   # m, s: the softplus's width


@functools.partial(jax.tree_util.register_dataclass,
                   data_fields=("env", "base", "scenarios", "keys", "weights", "config",
                                "smoothing"),
                   meta_fields=("steps", "max_steps", "remat", "replan"))
@dataclasses.dataclass(frozen=True)
class Problem:
  """A loss, as a pytree: plant, untuned controller fields, scenarios, the loss's settings.
  Problems of one shape (plant, B, steps, dtype) share compiled programs."""
  env: object               # the plant: `envs.lip.LipEnv` or `dcmjax.wholebody.HumanoidPlant`
                            #   (`rollout.as_env`'s interface)
  base: controller.ControllerParams
  scenarios: lip.Scenario   # leading axis B
  keys: jax.Array           # (B,) noise keys
  weights: Weights
  config: LossConfig
  smoothing: jax.Array      # () N, the deadband's smoothing inside the loss
  steps: int                # control steps of the horizon (static)
  max_steps: int            # (static)
  remat: bool               # jax.checkpoint each control step under reverse mode (static)
  replan: bool = False      # re-solve the footstep during each swing (static;
                            #   `rollout.replans`: on for the humanoid)

  @property
  def size(self) -> int:
    return int(self.keys.shape[0])

  @property
  def dtype(self):
    return self.env.robot.mass.dtype

  @property
  def model(self) -> str:
    return "lip" if isinstance(self.env, lip.LipEnv) else "humanoid"


def _precision(model: str):
  """The context a model's programs run in: the humanoid (MJX) in float32, whatever the
  caller's x64 setting (the tests turn x64 on); the reduced-order model as it is."""
  return jax.enable_x64(False) if model == "humanoid" else contextlib.nullcontext()


def _rows(mask, new, old):
  """Per row of a leading batch axis: `new` where mask, else `old`."""
  return jax.tree.map(lambda a, b: jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
                      new, old)


def _excursion(xi, support):
  """The DCM's distance outside the support polygon, m (0 inside), with finite gradients."""
  offset = xi - polygon.project(xi, support)
  d2 = jnp.sum(offset**2)
  return jnp.where(d2 > 0, jnp.sqrt(jnp.where(d2 > 0, d2, 1.0)), 0.0)


def _step_lengths(feet, step_foot, step_pos):
  """Σ_k |p_k − p_k⁻|², m²: each logged footstep against where its foot stood."""
  total = jnp.zeros((), step_pos.dtype)
  for k in range(step_foot.shape[0]):
    foot, valid = step_foot[k], step_foot[k] >= 0
    before = jnp.where(foot == 1, feet[1], feet[0])
    total = total + jnp.where(valid, jnp.sum((step_pos[k] - before) ** 2), 0.0)
    feet = jnp.where(((jnp.arange(2) == foot) & valid)[:, None], step_pos[k], feet)
  return total


COLLAPSE = 0.5  # share of the standing CoM height (`robot.height`) below which a robot is
                #   down: a fall (ours, beside `rollout.Limits`; the humanoid only)


def _collapsed(robot, obs):
  """() bool: the CoM below `COLLAPSE` of the standing height, or the DCM not finite.

  A fall `rollout._check` misses on the humanoid: a robot lying on the ground has
  its feet about its CoM, so the DCM is not far outside the support polygon;
  and with the CoM at the floor ω = √(g/z) is NaN while the CoM itself is finite.
  """
  xi = dcm.dcm(obs.com, obs.com_vel, controller.observed_omega(obs)[0])
  return ~(obs.com[2] > COLLAPSE * robot.height) | ~jnp.all(jnp.isfinite(xi))


def _where_any(request, fn, ctrl):
  """`fn(ctrl)` in the rows where `request`, under one `lax.cond` taken only when some
  row asks (the step QPs of the whole batch; the outcome is the per-row one)."""
  return jax.lax.cond(jnp.any(request), lambda c: _rows(request, fn(c), c), lambda c: c, ctrl)


def _simulate(problem: Problem, params: controller.ControllerParams):
  """(Terms, rollout.Outcome), each with leading axis B (module docstring), on any plant
  with `rollout.as_env`'s interface; with `problem.replan` the footstep is re-solved
  during the swing as in `rollout.rollout(..., replan=True)`."""
  env, scenarios, keys, config = problem.env, problem.scenarios, problem.keys, problem.config
  steps, max_steps = problem.steps, problem.max_steps
  robot = env.robot
  dtype = robot.mass.dtype
  over = lambda fn: jax.vmap(fn, (None, None, 0, 0))
  env_state = jax.vmap(env.reset)(keys, scenarios)
  feet0 = env_state.obs.feet  # the plant's (the humanoid's come from its model)
  ctrl = jax.vmap(controller.init, (None, None, 0, 0, 0, None))(
      robot, params, env_state.obs, scenarios.step_now, scenarios.stance, max_steps)
  mon = jax.tree.map(lambda x: jnp.broadcast_to(x, keys.shape), rollout._monitor_init(dtype))
  zero = jnp.zeros(keys.shape, dtype)
  weight = 1.0 / (robot.mass * dcm.GRAVITY)

  def body(carry, _):
    env_state, ctrl, mon, acc = carry
    obs = env_state.obs
    # A fallen rollout is frozen: it asks for no more steps (as in rollout.rollout).
    request = over(controller.needs_step)(robot, params, ctrl, obs) & ~mon.fell
    started = _where_any(request, lambda c: over(controller.begin_step)(robot, params, c, obs),
                         ctrl)
    if problem.replan:
      request = jax.vmap(controller.needs_replan, (None, 0, 0))(params, started, obs) & ~mon.fell
      started = _where_any(
          request, lambda c: over(controller.replan_step)(robot, params, c, obs), started)
    new_ctrl, command = over(controller.finish)(robot, params, started, obs)
    new_env = jax.vmap(env.step)(env_state, command)
    new_ctrl = jax.vmap(rollout._feedback)(new_ctrl, new_env)
    # The monitor only decides (fell, reason); the freeze is applied here on the
    # differentiable state. The whole plant state is frozen (rollout._check keeps the
    # observation): the humanoid's physics past a fall, which no term reads, may go
    # non-finite, and its support polygon is the state's.
    before = mon
    _, mon = jax.vmap(rollout._check, (None, None, 0, 0, 0, 0, 0))(
        robot, rollout.Limits(), *jax.lax.stop_gradient((ctrl, env_state, mon, new_ctrl,
                                                          new_env)))
    # A collapse is a fall too, from the monitor before the step (whose error and rest
    # then stay finite).
    down = jax.vmap(_collapsed, (None, 0))(robot, jax.lax.stop_gradient(new_env.obs)) & ~mon.fell
    mon = _rows(down, before._replace(
        fell=jnp.ones_like(before.fell), reason=jnp.full_like(before.reason, rollout.DIVERGED),
        fall_time=new_env.obs.t), mon)
    new_env = _rows(mon.fell, env_state, new_env)
    alive = ~mon.fell  # the effort and error terms stop at a fall; the fall term goes on
    xi = jax.vmap(dcm.dcm)(obs.com, obs.com_vel, jax.vmap(controller.observed_omega)(obs)[0])
    d = jax.vmap(_excursion)(xi[:, :2], env_state.info["support"])
    s = config.fall_width
    sq = lambda x: jnp.where(alive, jnp.sum(x[:, :2] ** 2, axis=-1), 0.0)
    acc = Terms(
        dcm=acc.dcm + sq(new_ctrl.xi_ref - xi),
        vrp=acc.vrp + sq(new_ctrl.tracker.commanded * weight),
        cop=acc.cop + sq(new_env.metrics["cmp"] - new_env.metrics["cop"]),
        step=acc.step,
        fall=acc.fall + s * jax.nn.softplus((d - config.fall_bound) / s))
    return (new_env, new_ctrl, mon, acc), None

  if problem.remat:
    body = jax.checkpoint(body, prevent_cse=False)
  # Every float carry tied to the parameters by adding exact zeros: jvp and vmap
  # then find their fixed points over the scan's carry (which carries have
  # tangents, which are batched) at the first pass, which halves the tracing.
  anchor = 0.0 * sum(jnp.sum(x) for x in jax.tree.leaves(params)
                     if jnp.issubdtype(x.dtype, jnp.floating))
  floating = lambda x: jnp.issubdtype(x.dtype, jnp.floating)
  init = jax.tree.map(lambda x: x + anchor.astype(x.dtype) if floating(x) else x,
                      (env_state, ctrl, mon, Terms(zero, zero, zero, zero, zero)))
  (env_state, ctrl, mon, acc), _ = jax.lax.scan(body, init, None, length=steps)
  steps_taken = jax.vmap(_step_lengths)(feet0, ctrl.step_foot, ctrl.step_pos)
  terms = Terms(acc.dcm / steps, acc.vrp / steps, acc.cop / steps, steps_taken,
                acc.fall / steps)
  return terms, jax.vmap(rollout._outcome)(ctrl, mon)


@jax.jit
def _simulate_jit(problem, params):
  return _simulate(problem, params)


def simulate(problem: Problem, params: controller.ControllerParams):
  """(Terms, rollout.Outcome) of whole `ControllerParams` (no smoothing added)."""
  with _precision(problem.model):
    return _simulate_jit(problem, rollout._cast(params, problem.dtype))


def evaluate(problem: Problem, gains):
  """(Terms, rollout.Outcome) of the tuned parameters `gains` (a `Gains` or the dict of
  gains.json), the deadband smoothed as in the loss."""
  gains = as_gains(gains, problem.base)
  return simulate(problem, to_controller(problem.base, gains, problem.smoothing))


def total(weights: Weights, terms: Terms):
  """Σ_i w_i mean(J_i): the loss from per-scenario terms."""
  return sum(w * jnp.mean(t) for w, t in zip(weights, terms))


def objective(problem: Problem, gains) -> jax.Array:
  """The loss (module docstring) of `gains` on the problem's scenarios; a scalar."""
  return total(problem.weights, evaluate(problem, gains)[0])


@jax.jit
def _derivatives(problem: Problem, gains: Gains, directions):
  """(loss, (D,) its derivatives along the rows of `directions` (D, P) in the flat natural
  parameters, Terms, Outcome): forward mode, D tangents carried through one rollout."""
  flat, unravel = ravel_pytree(gains)

  def loss(x):
    terms, outcome = _simulate(problem, to_controller(problem.base, unravel(x),
                                                      problem.smoothing))
    return total(problem.weights, terms), (terms, outcome)

  def along(v):
    return jax.jvp(loss, (flat,), (v,), has_aux=True)

  value, slopes, aux = jax.vmap(along, out_axes=(None, 0, None))(directions)
  return value, slopes, *aux


def _terms(problem: Problem, gains, free):
  """(Terms, Outcome) of `gains`, from the cheaper program to have: the forward loss
  (`evaluate`) on the reduced-order model, where it compiles in seconds; on the
  humanoid, where a second program would compile for minutes, that of
  `loss_and_grad(problem, ·, free)`, the gradient discarded."""
  if problem.model == "lip":
    return evaluate(problem, gains)
  return loss_and_grad(problem, gains, free)[2:]


def loss_and_grad(problem: Problem, gains, free=None):
  """(loss, ∂loss/∂gains as a `Gains`, Terms, Outcome) by forward mode, over the entries of
  the flat parameter vector where `free` ((P,) bool; default all), zero elsewhere.

  The same derivative as `jax.grad(objective)` (reverse mode), from a program that
  compiles about 3x faster on CPU (it has no transposed rollout), at about the same
  run time for the ~20 parameters here.
  """
  with _precision(problem.model):
    gains = rollout._cast(as_gains(gains, problem.base), problem.dtype)
    flat, unravel = ravel_pytree(gains)
    free = np.ones(flat.size, bool) if free is None else np.asarray(free, bool)
    directions = jnp.asarray(np.eye(flat.size)[free], flat.dtype)
    # Forward mode needs no checkpoints.
    value, slopes, terms, outcome = _derivatives(dataclasses.replace(problem, remat=False),
                                                 gains, directions)
    grad = jnp.zeros_like(flat).at[np.flatnonzero(free)].set(slopes)
    return value, unravel(grad), terms, outcome


# Defaults per model: the humanoid's are a handful of pushes over a short horizon
# (truncated: it ends about when a recovering step lands), so that one loss
# evaluation and its forward-mode gradient run in seconds on a CPU (compiling
# takes longer: see the module docstring).
DEFAULTS = {"lip": {"n": 24, "horizon": 2.5}, "humanoid": {"n": 4, "horizon": 0.75}}


def humanoid_plant(differentiable: bool = True):
  """`dcmjax.wholebody.HumanoidPlant` on `envs.humanoid.HumanoidEnv(differentiable)`,
  float32 (built with x64 off). `differentiable` (the loss's): one constraint-solver
  iteration per physics step; False: the model's solver (the true closed loop)."""
  from dcmjax import wholebody
  from envs import humanoid
  with jax.enable_x64(False):
    return wholebody.HumanoidPlant(humanoid.HumanoidEnv(differentiable=differentiable))


def make_problem(model: str = "lip", scenarios=None, *, n: int | None = None, seed: int = 0,
                 stream: int = 0, distribution: PushDistribution = PushDistribution(),
                 horizon: float | None = None, dtype=jnp.float32, ldot_noise: float = 0.0,
                 max_steps: int = 2, weights: Weights = Weights(),
                 config: LossConfig = LossConfig(), smoothing: float = 1.0,
                 remat: bool = True, plant=None, replan: bool | None = None) -> Problem:
  """A `Problem`: `scenarios` ((n, 4) pushes, or an `envs.lip.Scenario` batch), else n
  drawn from `distribution` with `seed` and `stream` (0 training, 1 held out).

  n and horizon (s) default per model (`DEFAULTS`). model "humanoid": the MJX humanoid
  under the whole-body controller (`humanoid_plant`, differentiable unless `plant`
  gives another), float32 only, no l̇ noise; its feet come from its model (the
  scenarios' feet are unused). `replan` as `rollout.replans` (None: on for the
  humanoid, off for the reduced-order model).
  """
  if model not in MODELS:
    raise ValueError(f"model {model!r} is not one of {', '.join(MODELS)}")
  n = DEFAULTS[model]["n"] if n is None else n
  horizon = DEFAULTS[model]["horizon"] if horizon is None else horizon
  if model == "humanoid":
    if jnp.dtype(dtype) != jnp.float32:
      raise ValueError(f"dtype: the humanoid runs in float32, got {jnp.dtype(dtype).name}")
    if ldot_noise:
      raise ValueError("ldot_noise: the humanoid measures l̇ without noise (use model lip)")
  replan = rollout.replans(model, replan)
  if scenarios is None:
    if n < 1:
      raise ValueError(f"n: the scenario set is empty (n = {n})")
    scenarios = sample_pushes(n, seed, stream, distribution)
  with _precision(model):
    if not isinstance(scenarios, lip.Scenario):
      scenarios = scenarios_from_pushes(scenarios, dtype)
    batch = int(np.shape(scenarios.feet)[0]) if np.ndim(scenarios.feet) == 3 else 0
    if batch == 0:
      raise ValueError("scenarios: the scenario set is empty")
    rollout._check_finite(scenarios)
    if not (isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0):
      raise ValueError(f"horizon: must be > 0 s, got {horizon}")
    if not smoothing > 0:
      raise ValueError(f"smoothing: must be > 0 N, got {smoothing}")
    if plant is not None:
      env = rollout.as_env(plant)
    elif model == "humanoid":
      env = humanoid_plant()
    else:
      env = lip.LipEnv(lip.default_params(ldot_noise=ldot_noise, dtype=dtype))
    steps = int(round(float(horizon) / float(env.robot.dt)))
    if steps < 1:
      raise ValueError(f"horizon: {horizon} s is shorter than one control step "
                       f"({float(env.robot.dt)} s)")
    keys = jax.vmap(jax.random.key)(jnp.arange(batch) + 1000 * int(seed) + 100 * int(stream))
    scenarios = jax.tree.map(
        lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.result_type(x), jnp.floating)
        else jnp.asarray(x), scenarios)
    # The scenario axis over every local device (issue 7), where it divides among them.
    if batch % jax.local_device_count() == 0:
      scenarios, keys = rollout.shard((scenarios, keys))
    else:
      warnings.warn(f"tune: {batch} scenarios do not divide among "
                    f"{jax.local_device_count()} devices; they run on one")
    return Problem(env, controller.default_params(dtype), scenarios, keys,
                   Weights(*map(float, weights)), LossConfig(*map(float, config)),
                   jnp.asarray(smoothing, dtype), steps, int(max_steps), bool(remat),
                   bool(replan))


def make_loss(model: str = "lip", **options):
  """(loss, params0): `loss(params)` the scalar loss of a `Gains` pytree in natural units,
  `params0` the paper's gains. Options: `make_problem`'s (defaults `DEFAULTS`: the
  reduced-order model 24 seeded training pushes over 2.5 s, the humanoid 4 over 0.75 s
  on the differentiable MJX configuration; float32). The humanoid's loss runs with x64
  off whatever the caller's setting."""
  problem = make_problem(model, **options)
  return functools.partial(objective, problem), from_controller(problem.base)


# --- parameters by name -----------------------------------------------------------

def _names(tree, prefix=""):
  """The dotted names of a NamedTuple tree's leaves (fields that are None have none)."""
  out = []
  for field in tree._fields:
    value = getattr(tree, field)
    if hasattr(value, "_fields"):
      out += _names(value, f"{prefix}{field}.")
    elif value is not None:
      out.append(prefix + field)
  return out


def _assign(tree, values, where, prefix=""):
  """`tree` (NamedTuple) with the leaves named in the dict `values`; ValueError naming an
  unknown name, a non-numeric, misshapen or non-finite value."""
  if not isinstance(values, dict):
    raise ValueError(f"{where}: {prefix.rstrip('.') or 'the parameters'}: expected an object "
                     f"of parameter names, got {type(values).__name__}")
  changes = {}
  dtype = jnp.result_type(jax.tree.leaves(tree)[0])  # for a field that is None (dob.smoothing)
  for key, value in values.items():
    if key not in tree._fields:
      raise ValueError(f"{where}: unknown parameter {prefix + str(key)!r}; known: "
                       f"{', '.join(tree._fields)}")
    old = getattr(tree, key)
    name = prefix + key
    if hasattr(old, "_fields"):
      changes[key] = _assign(old, value, where, name + ".")
      continue
    if value is None and old is None:
      continue
    if isinstance(value, bool) or isinstance(value, str) or value is None:
      raise ValueError(f"{where}: {name}: expected numbers, got {value!r}")
    try:
      array = np.asarray(value, float)
    except (TypeError, ValueError):
      raise ValueError(f"{where}: {name}: expected numbers, got {value!r}") from None
    if not np.all(np.isfinite(array)):
      raise ValueError(f"{where}: {name}: contains NaN or inf")
    shape = np.shape(old) if old is not None else array.shape
    if array.shape != shape:
      raise ValueError(f"{where}: {name}: expected shape {shape}, got {array.shape}")
    if name == "dob.smoothing" and array.size and np.any(array <= 0):
      raise ValueError(f"{where}: {name}: must be > 0 N")
    changes[key] = jnp.asarray(array, dtype if old is None else old.dtype)
  return tree._replace(**changes)


def as_gains(gains, base: controller.ControllerParams | None = None) -> Gains:
  """A `Gains` from a `Gains` or a dict by name (as gains.json); ValueError naming an
  unknown name, a bad shape or, for concrete values, a non-finite one."""
  base = controller.default_params() if base is None else base
  if isinstance(gains, dict):
    return _assign(from_controller(base), gains, "params")
  if not isinstance(gains, Gains):
    raise ValueError(f"params: expected a tune.Gains or a dict of parameter names, got "
                     f"{type(gains).__name__}")
  gains = gains._replace(dob=gains.dob._replace(smoothing=None))  # the loss sets its own
  reference = from_controller(base)
  if jax.tree.structure(gains) != jax.tree.structure(reference):
    raise ValueError(f"params: expected the fields {', '.join(_names(reference))}")
  for name, leaf, ref in zip(_names(reference), jax.tree.leaves(gains),
                             jax.tree.leaves(reference)):
    if np.shape(leaf) != np.shape(ref):
      raise ValueError(f"params: {name}: expected shape {np.shape(ref)}, got {np.shape(leaf)}")
    if not isinstance(leaf, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(leaf))):
      raise ValueError(f"params: {name}: contains NaN or inf")
  return gains


def gains_dict(gains: Gains, smoothing=None) -> dict:
  """The gains.json object: the tuned fields by name, natural units (and the deadband's
  smoothing, N, that the tuning ran with)."""
  def tree(t):
    return {k: tree(v) if hasattr(v, "_fields") else np.asarray(v, float).tolist()
            for k, v in t._asdict().items() if v is not None}
  out = tree(gains)
  if smoothing is not None:
    out["dob"]["smoothing"] = float(smoothing)
  return out


def load_gains(path: str, params: controller.ControllerParams) -> controller.ControllerParams:
  """`params` with the values of a gains.json (any `ControllerParams` fields by name, nested
  as the NamedTuples); ValueError for an unreadable file, an unknown name, a value that is
  non-numeric, misshapen or non-finite, or a result `controller.check_params` refuses."""
  try:
    with open(path) as f:
      values = json.load(f)
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ValueError(f"gains file {path}: cannot read it ({e})") from None
  where = f"gains file {path}"
  if not isinstance(values, dict):
    raise ValueError(f"{where}: expected a JSON object of parameter names")
  params = _assign(params, values, where)
  try:
    controller.check_params(params)
  except ValueError as e:
    raise ValueError(f"{where}: {e}") from None
  return params


# --- the search space -------------------------------------------------------------

EVENT_ONLY = ("trigger_margin",)
# The humanoid's z entries stay within this factor of the paper's: its short training
# horizons constrain them weakly (their gradient is a fraction of x-y's, yet Adam's
# normalised steps move them as fast). With the full box `dcmjax tune --model humanoid`
# took k_xi,z 7.5 → 51 and the z deadband 20 → 3.8 N, and the held-out RMS DCM error on
# the true loop rose 12.2 → 19.4 cm (with this box: → 15.3 cm; see the README).
Z_FACTOR = 2.0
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
  """The `Space` around `params0`; ValueError naming a non-finite or non-positive entry."""
  flat, unravel = ravel_pytree(params0)
  flat = np.asarray(flat, np.float64)
  names, free, lo, hi = [], [], [], []
  for name, leaf in zip(_names(params0), jax.tree.leaves(params0)):
    size = int(np.size(leaf))
    for i in range(size):
      entry = f"{name}[{i}]" if np.ndim(leaf) else name
      value = float(np.ravel(np.asarray(leaf, float))[i])
      if not math.isfinite(value):
        raise ValueError(f"params0: {entry}: the initial value is not finite ({value})")
      # z (the third entry of the per-axis fields) is inert on the constant-height LIP.
      inert = model == "lip" and size == 3 and i == 2
      if inert:
        free.append(False)
        continue
      if value <= 0:
        raise ValueError(f"params0: {entry}: must be > 0 (tuned in log space), got {value}")
      a, b = BOUNDS.get(name, (value / 10, value * 10))
      if size == 3 and i == 2:  # z on the humanoid: a factor of Z_FACTOR either way
        a, b = max(a, value / Z_FACTOR), min(b, value * Z_FACTOR)
      if not a <= value <= b:
        raise ValueError(f"params0: {entry}: {value} lies outside the search box [{a}, {b}]")
      names.append(entry)
      free.append(True)
      lo.append(math.log(a))
      hi.append(math.log(b))
  return Space(flat, np.array(free), np.array(lo), np.array(hi), tuple(names), unravel)


# --- optimisers -------------------------------------------------------------------

class History(NamedTuple):
  """One row per loss evaluation (each a batch of B rollouts)."""
  rollouts: np.ndarray  # rollouts spent up to and including this evaluation
  loss: np.ndarray      # the evaluated loss
  best: np.ndarray      # the lowest loss so far
  wall_s: np.ndarray    # s since the optimiser started (compile included)
  terms: np.ndarray | None = None  # (E, 5) the mean of each `Terms` term (`fit` only)
  gradient: np.ndarray | None = None  # (E,) bool: the loss and its gradient (`fit` only)


def _history(losses, walls, batch, terms=None, gradient=None) -> History:
  losses = np.asarray(losses, float)
  return History(batch * np.arange(1, len(losses) + 1), losses, np.minimum.accumulate(losses),
                 np.asarray(walls, float), None if terms is None else np.asarray(terms, float),
                 None if gradient is None else np.asarray(gradient, bool))


class _Progress:
  """A progress bar on stderr (or nothing)."""

  def __init__(self, label, total, show):
    self.label, self.total, self.show = label, total, show
    self.start = time.perf_counter()

  def __call__(self, done, best):
    if not self.show:
      return
    width = 24
    filled = int(width * done / max(self.total, 1))
    elapsed = time.perf_counter() - self.start
    eta = elapsed / max(done, 1) * (self.total - done)
    sys.stderr.write(f"\r{self.label:>9} [{'#' * filled}{'-' * (width - filled)}] "
                     f"{done}/{self.total}  best loss {best:.4g}  {elapsed:.0f} s, "
                     f"ETA {eta:.0f} s ")
    if done >= self.total:
      sys.stderr.write("\n")
    sys.stderr.flush()


def fit(problem: Problem, params0: Gains, steps: int = 20, learning_rate: float = 0.1,
        space: Space | None = None, scan: int = 6, search_every: int = 10,
        search_step: float = math.log(1.5), progress: bool = False):
  """Adam on θ = ln p (`Space`), projected on the box; returns (best Gains, History).

  Each step evaluates the loss and its gradient (`loss_and_grad`, forward mode)
  at the current θ: B rollouts, each carrying the D tangents (counted as B
  rollouts; the tangents' cost shows in History.wall_s). dL/dθ = p·dL/dp.

  The entries `space.event_only` (the trigger margin) have a zero gradient and
  a rugged loss, so each is searched instead: first θ and a scan of `scan`
  points log-spaced over its box (0: none), moving to the best, then every
  `search_every` steps (0: never) the loss at θ_j ± δ_j, moving to the better
  if it beats θ, else halving δ_j (from `search_step`). Every evaluation
  counts its B rollouts. Returned are the parameters of the lowest loss seen.
  """
  if steps < 1:
    raise ValueError(f"steps: must be ≥ 1, got {steps}")
  as_gains(params0, problem.base)
  space = search_space(params0) if space is None else space
  opt = optax.adam(learning_rate)
  theta = space.theta0()
  state = opt.init(theta)
  delta = np.where(space.event_only, search_step, 0.0)
  rows, best = [], (np.inf, theta)
  bar = _Progress("gradient", steps, progress)

  def evaluate_at(theta, gradient=True):
    nonlocal best
    if gradient:
      value, grad, parts, _ = loss_and_grad(problem, space.params(theta), space.free)
    else:  # the search's points need the loss alone (`_terms`: its cheaper program)
      parts, _ = _terms(problem, space.params(theta), space.free)
      value = total(problem.weights, parts)
    value = float(value)
    rows.append((value, time.perf_counter() - bar.start, [float(jnp.mean(t)) for t in parts],
                 gradient))
    if value < best[0]:
      best = (value, theta)
    if gradient:
      return value, np.asarray(ravel_pytree(grad)[0], float)[space.free] * np.exp(theta)
    return value

  for j in np.flatnonzero(space.event_only) if scan else ():
    grid = [theta] + [space.clip(np.where(np.arange(theta.size) == j, x, theta))
                      for x in np.linspace(space.lo[j], space.hi[j], scan)]
    values = [evaluate_at(t, gradient=False) for t in grid]
    theta = grid[int(np.argmin(values))]
  for k in range(steps):
    value, grad = evaluate_at(theta)
    if search_every and k % search_every == search_every - 1:
      for j in np.flatnonzero(space.event_only):
        trials = [space.clip(theta + sign * delta[j] * (np.arange(theta.size) == j))
                  for sign in (1.0, -1.0)]
        values = [evaluate_at(t, gradient=False) for t in trials]
        if min(values) < value:
          theta, value = trials[int(np.argmin(values))], min(values)
        else:
          delta[j] *= 0.5
    bar(k + 1, best[0])
    updates, state = opt.update(np.where(np.isfinite(grad), grad, 0.0), state, theta)
    theta = space.clip(optax.apply_updates(theta, updates))
  losses, walls, terms, gradient = zip(*rows)
  return space.params(best[1]), _history(losses, walls, problem.size, terms, gradient)


def random_search(f, lo, hi, theta0, evaluations: int, seed: int = 0, progress=False):
  """Uniform samples of θ in the box [lo, hi], `theta0` first; (best θ, losses, walls)."""
  rng = np.random.default_rng([int(seed), 7])
  losses, walls, best, best_theta = [], [], np.inf, np.asarray(theta0, float)
  bar = _Progress("random", evaluations, progress)
  for k in range(evaluations):
    theta = np.asarray(theta0, float) if k == 0 else rng.uniform(lo, hi)
    value = float(f(theta))
    losses.append(value)
    walls.append(time.perf_counter() - bar.start)
    if value < best:
      best, best_theta = value, theta
    bar(k + 1, best)
  return best_theta, losses, walls


def cma_es(f, lo, hi, theta0, evaluations: int, seed: int = 0, sigma0: float = 0.15,
           population: int | None = None, progress=False):
  """(μ/μ_w, λ)-CMA-ES (Hansen, "The CMA evolution strategy: a tutorial", 2016) on the
  box [lo, hi] scaled to [0, 1]^D, from `theta0`; (best θ, losses, walls).

  Cumulative step-size adaptation, rank-one and rank-μ covariance updates. A
  candidate outside the box is evaluated at its projection, and ranked with a
  quadratic penalty on its distance, which keeps the mean inside. The last
  generation may be cut short by the budget of `evaluations`.
  """
  lo, hi = np.asarray(lo, float), np.asarray(hi, float)
  n, width = len(lo), hi - lo
  lam = population or 4 + int(3 * math.log(n))
  mu = lam // 2
  w = math.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
  w /= w.sum()
  mueff = 1.0 / np.sum(w**2)
  cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
  cs = (mueff + 2) / (n + mueff + 5)
  c1 = 2 / ((n + 1.3) ** 2 + mueff)
  cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
  damps = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (n + 1)) - 1) + cs
  chi_n = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2))
  rng = np.random.default_rng([int(seed), 11])
  mean = (np.asarray(theta0, float) - lo) / width
  sigma, cov = sigma0, np.eye(n)
  pc, ps = np.zeros(n), np.zeros(n)
  basis, scale = np.eye(n), np.ones(n)
  losses, walls, best, best_theta = [], [], np.inf, np.asarray(theta0, float)
  bar = _Progress("CMA-ES", evaluations, progress)
  generation = 0
  while len(losses) < evaluations:
    y = rng.standard_normal((lam, n)) @ (basis * scale).T
    x = mean + sigma * y
    fitness = []
    for candidate in x[:evaluations - len(losses)]:
      inside = np.clip(candidate, 0.0, 1.0)
      theta = lo + inside * width
      value = float(f(theta))
      losses.append(value)
      walls.append(time.perf_counter() - bar.start)
      if value < best:
        best, best_theta = value, theta
      fitness.append(value + 1e3 * float(np.sum((candidate - inside) ** 2)))
      bar(len(losses), best)
    if len(fitness) < lam:  # the budget ended within the generation
      break
    order = np.argsort(fitness)[:mu]
    y_w = w @ y[order]
    mean = mean + sigma * y_w
    inv_sqrt = (basis / scale) @ basis.T
    ps = (1 - cs) * ps + math.sqrt(cs * (2 - cs) * mueff) * inv_sqrt @ y_w
    generation += 1
    hsig = float(np.linalg.norm(ps) / math.sqrt(1 - (1 - cs) ** (2 * generation)) / chi_n
                 < 1.4 + 2 / (n + 1))
    pc = (1 - cc) * pc + hsig * math.sqrt(cc * (2 - cc) * mueff) * y_w
    rank_mu = (y[order].T * w) @ y[order]
    cov = ((1 - c1 - cmu) * cov + c1 * (np.outer(pc, pc) + (1 - hsig) * cc * (2 - cc) * cov)
           + cmu * rank_mu)
    sigma *= math.exp((cs / damps) * (np.linalg.norm(ps) / chi_n - 1))
    cov = 0.5 * (cov + cov.T)
    eigenvalues, basis = np.linalg.eigh(cov)
    scale = np.sqrt(np.maximum(eigenvalues, 1e-20))
  return best_theta, losses, walls


def baseline(method: str, problem: Problem, space: Space, evaluations: int, seed: int = 0,
             progress: bool = False):
  """"cma-es" or "random" on `problem`'s loss over `space`; (best Gains, History).
  Each evaluation is B forward rollouts."""
  dtype = problem.env.params.mass.dtype
  f = lambda theta: objective(problem, space.params(jnp.asarray(theta, dtype)))
  run_method = {"cma-es": cma_es, "random": random_search}[method]
  theta, losses, walls = run_method(f, space.lo, space.hi, space.theta0(), evaluations, seed,
                                    progress=progress)
  return space.params(jnp.asarray(theta, dtype)), _history(losses, walls, problem.size)


# --- the result -------------------------------------------------------------------

CAPTURE_DIRECTIONS = 8                       # over 360°
CAPTURE_MAGNITUDES = (60.0, 120.0, 180.0, 240.0, 300.0, 360.0)  # N, 0.25 s from 0.1 s


def capture_grid() -> np.ndarray:
  """(n, 4) pushes: `CAPTURE_DIRECTIONS` × `CAPTURE_MAGNITUDES`, 0.25 s from 0.1 s."""
  directions = np.arange(CAPTURE_DIRECTIONS) * 360.0 / CAPTURE_DIRECTIONS
  return np.array([(m, d, 0.1, 0.25) for m in CAPTURE_MAGNITUDES for d in directions])


# --- checks on the true closed loop ------------------------------------------------

CHECK_N = 24                                  # held-out pushes (stream 1)
CHECK_HORIZON = {"lip": 2.5, "humanoid": 3.0}  # s: long enough that falls show
HARD_SMOOTHING = 1e-3  # N: a check runs the hard deadband (smoothing None) as this, within
                       #   1 mN of it, so that all candidates share one compiled program


def check_plant(model: str):
  """The plant a check runs on: the reduced-order model's default, or the humanoid with
  the model's own contact solver (`humanoid_plant(differentiable=False)`)."""
  if model not in MODELS:
    raise ValueError(f"model {model!r} is not one of {', '.join(MODELS)}")
  if model == "humanoid":
    return humanoid_plant(differentiable=False)
  return lip.default_params()


def check(candidates: dict, model: str = "humanoid", *, n: int = CHECK_N, seed: int = 0,
          horizon: float | None = None, max_steps: int = 2, plant=None) -> dict:
  """Each `ControllerParams` of `candidates` (name → params) on the true closed loop of
  `model`: `rollout.rollout` (the humanoid's with `replan=True` on
  `envs.humanoid.HumanoidEnv()`, the model's solver), for `horizon` s (default
  `CHECK_HORIZON`), on n held-out pushes (`sample_pushes(n, seed, stream=1)`, the
  ones `run` holds out) and the `capture_grid` pushes, in one batch.

  Returns {"model", "horizon_s", "heldout_pushes", "capture_grid", and per name
  {"capture_area": the share of the grid survived (no fall within the horizon),
  "capture_recovered": the share at rest at the end, "rms_dcm_error_m": √ of the
  mean over the held-out pushes of (1/T)Σ|ξ_r − ξ|² dt (x-y, up to a fall: J_dcm of
  the module docstring, on the rollout's record), "falls", "recovered" (of
  "scenarios" held-out pushes), "fall_reasons"}}. A fall is `rollout.rollout`'s
  or a collapse (`_collapsed`: the CoM below `COLLAPSE` of its standing height,
  read off the record), whichever comes first. A hard deadband runs as
  `HARD_SMOOTHING`. Runs with x64 off for the humanoid.
  """
  if model not in MODELS:
    raise ValueError(f"model {model!r} is not one of {', '.join(MODELS)}")
  if not isinstance(candidates, dict) or not candidates:
    raise ValueError("candidates: expected a non-empty dict of name → ControllerParams")
  for name, params in candidates.items():
    if not isinstance(params, controller.ControllerParams):
      raise ValueError(f"candidates[{name!r}]: expected ControllerParams, got "
                       f"{type(params).__name__} (see to_controller, load_gains)")
    controller.check_params(params)
  horizon = CHECK_HORIZON.get(model, 0.0) if horizon is None else horizon
  hard = lambda p: p._replace(dob=p.dob._replace(smoothing=jnp.asarray(
      HARD_SMOOTHING if p.dob.smoothing is None else p.dob.smoothing, jnp.float32)))
  if n < 1:
    raise ValueError(f"n: the held-out set is empty (n = {n})")
  heldout, grid = sample_pushes(n, seed, 1), capture_grid()
  with _precision(model):
    plant = check_plant(model) if plant is None else plant
    height = float(rollout.as_env(plant).robot.height)
    scenarios = scenarios_from_pushes(np.concatenate([heldout, grid]))
    keys = jax.vmap(jax.random.key)(jnp.arange(len(heldout) + len(grid)) + 1000 * int(seed))
    out = {"model": model, "horizon_s": float(horizon),
           "heldout_pushes": {"n": n, "seed": seed, "stream": 1,
                              "distribution": PushDistribution()._asdict()},
           "capture_grid": {"pushes": len(grid), "directions": CAPTURE_DIRECTIONS,
                            "magnitudes_N": list(CAPTURE_MAGNITUDES), "onset_s": 0.1,
                            "duration_s": 0.25}}
    for name, params in candidates.items():
      start = time.perf_counter()
      outcome, rec = rollout.rollout(plant, hard(params), scenarios, float(horizon), keys=keys,
                                     max_steps=max_steps, record=True,
                                     replan=rollout.replans(model, None))
      # A collapse (`_collapsed`, read off the record) is a fall as well.
      t, xi = np.asarray(rec.t), np.asarray(rec.xi)
      down = ~(np.asarray(rec.com)[..., 2] > COLLAPSE * height) | ~np.isfinite(xi).all(-1)
      collapse = np.where(down.any(axis=1), t[np.arange(len(t)), np.argmax(down, axis=1)],
                          np.inf)
      fall_time = np.asarray(outcome.fall_time)
      reasons = np.where(collapse < fall_time, -1, np.asarray(outcome.reason))[:n]
      fall_time = np.minimum(fall_time, collapse)
      survived = ~np.isfinite(fall_time)
      recovered = np.asarray(outcome.recovered) & survived
      # Up to the fall (the record keeps the observation of a fallen rollout).
      error = np.sum((np.asarray(rec.xi_ref) - xi)[..., :2] ** 2, axis=-1)
      error = np.where(t < fall_time[:, None], error, 0.0)
      j_dcm = error[:n].sum(axis=1) / t.shape[1]
      label = lambda r: "collapsed" if r < 0 else rollout.REASONS[r]
      out[name] = {
          "capture_area": float(survived[n:].mean()),
          "capture_recovered": float(recovered[n:].mean()),
          "rms_dcm_error_m": float(np.sqrt(np.mean(j_dcm))),
          "falls": int((~survived[:n]).sum()), "recovered": int(recovered[:n].sum()),
          "scenarios": n,
          "fall_reasons": {label(r): int((reasons[~survived[:n]] == r).sum())
                           for r in np.unique(reasons[~survived[:n]])},
          "wall_s": time.perf_counter() - start}
  return out


def tuned_params(gains, smoothing=None) -> controller.ControllerParams:
  """The paper's `ControllerParams` with `gains` (a `Gains` or a gains.json dict) and the
  deadband smoothing `smoothing` (N; None: that of the dict, else hard)."""
  if isinstance(gains, dict) and smoothing is None:
    smoothing = gains.get("dob", {}).get("smoothing") if isinstance(gains.get("dob"), dict) \
        else None
  base = controller.default_params()
  params = to_controller(base, as_gains(gains, base))
  if smoothing is not None:
    params = params._replace(dob=params.dob._replace(smoothing=jnp.asarray(smoothing,
                                                                           jnp.float32)))
  return params


def check_gains_file(path: str, model: str = "humanoid", **options) -> dict:
  """`check` of a gains.json (`load_gains`, its smoothing included) beside the paper's
  gains (hard deadband) on `model`'s plant: the cross-check of gains tuned on one plant
  on the other. Options: `check`'s."""
  params = load_gains(path, controller.default_params())
  result = check({"paper": controller.default_params(), "gains": params}, model, **options)
  result["gains_file"] = os.path.abspath(path)
  return result


def _plot_curves(curves, path, title, heldout=None, target=None):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
  colors = {"gradient (Adam) + trigger search": "tab:blue", "gradient alone": "tab:purple",
            "CMA-ES": "tab:orange", "random search": "tab:green"}
  for name, hist in curves.items():
    color = colors.get(name)
    ax.plot(hist.rollouts, hist.loss, ".", color=color, alpha=0.3, ms=3)
    ax.plot(hist.rollouts, hist.best, "-", color=color, label=f"{name}: best so far")
  if heldout is not None:
    ax.plot(heldout[0], heldout[1], "s", color="k", mfc="none",
            label="held-out loss (paper gains, tuned)")
  if target is not None:
    ax.axhline(target, color="tab:orange", ls=":", lw=1, label="CMA-ES final")
  ax.set_xlabel("rollouts")
  ax.set_ylabel("loss")
  ax.set_yscale("log")
  ax.set_title(title)
  ax.legend(fontsize=8)
  fig.savefig(path, dpi=110)
  plt.close(fig)


def _first_reaching(hist: History, target: float):
  """The rollouts at which `hist` first reaches `target` (None: never)."""
  hit = np.nonzero(hist.best <= target)[0]
  return int(hist.rollouts[hit[0]]) if hit.size else None


def run(model: str = "lip", out_dir: str = "tune", steps: int = 20, seed: int = 0,
        baselines: bool = False, evaluations: int | None = None, n: int | None = None,
        horizon: float | None = None, learning_rate: float = 0.1, progress: bool = True,
        check_on=(), check_n: int = CHECK_N, check_horizon: dict | None = None) -> dict:
  """Tunes the gains on n seeded training pushes (n, horizon: `DEFAULTS` of the model)
  and writes, in `out_dir`:

  gains.json   the tuned `Gains` by name, natural units, and the deadband's
               smoothing (`load_gains` reads it);
  loss.png     training loss against rollouts, held-out loss before and after;
  compare.png  with `baselines`: the gradient method (`fit`), the gradient alone
               (no trigger-margin search), CMA-ES and random search, each with
               `evaluations` loss evaluations (default: as many as `fit` made:
               the same rollout budget);
  result.json  train/held-out losses before and after (n held-out pushes, never
               trained on, the loss's horizon), rollouts, wall time, the loss terms;
               "check": per plant (the model's, then `check_on`'s), the paper's
               controller (hard deadband) beside the tuned one on the true closed
               loop (`check`: `check_n` held-out pushes and the capture grid over
               `check_horizon[plant]` s, default `CHECK_HORIZON`): capture-map area,
               RMS DCM error, falls. "heldout" and "capture" (paper, tuned): the
               model's own check.
  Returns the result.json dict.
  """
  start = time.perf_counter()
  if steps < 1:
    raise ValueError(f"steps: must be ≥ 1, got {steps}")
  check_on = (check_on,) if isinstance(check_on, str) else tuple(check_on)
  for other in check_on:
    if other not in MODELS:
      raise ValueError(f"check_on: {other!r} is not one of {', '.join(MODELS)}")
  plants = (model,) + tuple(m for m in dict.fromkeys(check_on) if m != model)
  horizons = {**CHECK_HORIZON, **(check_horizon or {})}
  check_options = lambda m: dict(n=check_n, seed=seed, horizon=horizons[m])
  train = make_problem(model, n=n, seed=seed, stream=0, horizon=horizon)
  heldout = make_problem(model, n=n, seed=seed, stream=1, horizon=horizon)
  n, horizon = train.size, train.steps * float(train.env.robot.dt)
  params0 = from_controller(train.base)
  space = search_space(params0, model)
  paper = controller.default_params()
  # The reduced-order model's check of the paper's gains needs no tuning: it runs (and
  # compiles) beside the fit. The humanoid's checks run after it: on 2 CPU cores two
  # humanoid programs compiled at once take longer than one after the other.
  with concurrent.futures.ThreadPoolExecutor(1) as pool:
    early = pool.submit(check, {"paper": paper}, model, **check_options(model)) \
        if model == "lip" else None
    tuned, hist = fit(train, params0, steps, learning_rate, space, progress=progress)
    fit_s = time.perf_counter() - start
    os.makedirs(out_dir, exist_ok=True)
    gains = gains_dict(tuned, float(train.smoothing))
    with open(os.path.join(out_dir, "gains.json"), "w") as f:
      json.dump(gains, f, indent=1)
    # Held out, with the search's program (compiled by the fit).
    initial, final = (_terms(heldout, p, space.free) for p in (params0, tuned))
    candidates = {"paper": paper, "tuned": to_controller(train.base, tuned, train.smoothing)}
    checks = {}
    for m in plants:
      t = time.perf_counter()
      if m == model and early is not None:
        checks[m] = {**early.result(), **check({"tuned": candidates["tuned"]}, m,
                                               **check_options(m))}
      else:
        checks[m] = check(candidates, m, **check_options(m))
      checks[m]["check_s"] = time.perf_counter() - t
  own = checks[model]
  capture = {name: {"survived": own[name]["capture_area"],
                    "recovered": own[name]["capture_recovered"], **own["capture_grid"]}
             for name in candidates}
  terms = lambda row: dict(zip(Terms._fields, map(float, row)))
  result = {
      "model": model, "seed": seed, "steps": steps, "learning_rate": learning_rate,
      "train_initial": float(hist.loss[0]), "train_final": float(hist.best[-1]),
      "heldout_initial": float(total(heldout.weights, initial[0])),
      "heldout_final": float(total(heldout.weights, final[0])),
      "rollouts": int(hist.rollouts[-1]),
      "rollout_counting": "every loss evaluation is one batch of B rollouts: a gradient "
                          "step's is run once, in forward mode, carrying the D parameter "
                          "tangents (no extra rollouts counted for the derivatives; see "
                          "timing for their cost), and each trigger-margin search point's "
                          "is counted as well",
      "scenarios": {"train": n, "heldout": n, "horizon_s": horizon,
                    "distribution": PushDistribution()._asdict(),
                    "train_stream": 0, "heldout_stream": 1},
      "weights": train.weights._asdict(), "loss_config": train.config._asdict(),
      "deadband_smoothing_N": float(train.smoothing),
      "terms": {"train_initial": terms(hist.terms[0]),
                "train_final": terms(hist.terms[int(np.argmin(hist.loss))]),
                "heldout_initial": terms(map(jnp.mean, initial[0])),
                "heldout_final": terms(map(jnp.mean, final[0]))},
      "heldout": {name: own[name] for name in candidates},
      "capture": capture,
      "check": checks,
      "search_space": list(space.names),
      "history": {"rollouts": hist.rollouts.tolist(), "loss": hist.loss.tolist()},
  }
  label = "gradient (Adam) + trigger search"
  curves = {label: hist}
  _plot_curves(curves, os.path.join(out_dir, "loss.png"), f"{model}: training loss",
               heldout=([0, hist.rollouts[-1]], [result["heldout_initial"],
                                                 result["heldout_final"]]))
  if baselines:
    evaluations = len(hist.loss) if evaluations is None else int(evaluations)
    compare = {"evaluations": evaluations, "budget_rollouts": evaluations * train.size}
    t = time.perf_counter()
    _, plain = fit(train, params0, evaluations, learning_rate, space, scan=0, search_every=0,
                   progress=progress)
    curves["gradient alone"] = plain
    compare["gradient_alone"] = {"final": float(plain.best[-1]),
                                 "rollouts": int(plain.rollouts[-1]),
                                 "wall_s": time.perf_counter() - t}
    for method, name in (("cma-es", "CMA-ES"), ("random", "random search")):
      t = time.perf_counter()
      best, h = baseline(method, train, space, evaluations, seed, progress)
      curves[name] = h
      compare[method] = {"final": float(h.best[-1]), "rollouts": int(h.rollouts[-1]),
                         "wall_s": time.perf_counter() - t, "gains": gains_dict(best),
                         "heldout": float(objective(heldout, best))}
    target = compare["cma-es"]["final"]
    for key, h in (("gradient", hist), ("gradient_alone", plain)):
      reached = _first_reaching(h, target)
      compare.setdefault(key, {}).update(
          final=float(h.best[-1]), rollouts=int(h.rollouts[-1]), wall_s=float(h.wall_s[-1]),
          rollouts_to_cma_es_final=reached,
          ratio_to_cma_es_rollouts=None if reached is None else
          reached / compare["cma-es"]["rollouts"])
    result["baselines"] = compare
    _plot_curves(curves, os.path.join(out_dir, "compare.png"),
                 f"{model}: gradient vs zeroth-order, same rollout budget", target=target)
  # Each kind of evaluation's mean time, its first (which compiles) left out; the
  # humanoid's search points run the gradient's program (`_terms`).
  spent = np.diff(hist.wall_s, prepend=0.0)
  step_s, forward_s = (float(np.mean(spent[rows][1:])) if rows.sum() > 1 else None
                       for rows in (hist.gradient, ~hist.gradient))
  forward_s = forward_s if model == "lip" else None
  result["timing"] = {
      "fit_s": fit_s, "first_evaluation_s (compile included)": float(hist.wall_s[0]),
      "evaluation_s (loss and forward-mode gradient of B rollouts)": step_s,
      "forward_batch_s (loss of B rollouts, no gradient)": forward_s,
      "gradient_cost_in_forward_batches": None if step_s is None or forward_s is None else
      step_s / forward_s,
      "check_s (after the fit, compile included)": {m: checks[m]["check_s"] for m in plants}}
  result["wall_s"] = time.perf_counter() - start
  with open(os.path.join(out_dir, "result.json"), "w") as f:
    json.dump(result, f, indent=1, allow_nan=False)
  return result


def _check_line(check_result: dict, names) -> str:
  """One line per candidate of a `check` result."""
  lines = []
  for name in names:
    r = check_result[name]
    lines.append(f"  {check_result['model']} ({check_result['horizon_s']:g} s): {name}: "
                 f"capture area {100 * r['capture_area']:.0f} %, RMS DCM error "
                 f"{100 * r['rms_dcm_error_m']:.2f} cm, falls {r['falls']} of {r['scenarios']}")
  return "\n".join(lines)


def _handler(args):
  if args.check:
    os.makedirs(args.out, exist_ok=True)
    plants = (args.model,) + tuple(m for m in args.check_on or () if m != args.model)
    result = {m: check_gains_file(args.check, m) for m in plants}
    path = os.path.join(args.out, "check.json")
    with open(path, "w") as f:
      json.dump(result, f, indent=1, allow_nan=False)
    print(f"check {args.check}:\n" + "\n".join(_check_line(r, ("paper", "gains"))
                                                for r in result.values()) + f"\nwrote {path}")
    return
  result = run(args.model, args.out, args.steps, args.seed, baselines=args.baselines,
               evaluations=args.evaluations, progress=not args.quiet,
               check_on=tuple(args.check_on or ()))
  paper, tuned = result["heldout"]["paper"], result["heldout"]["tuned"]
  print(f"tune {result['model']}: training loss {result['train_initial']:.4g} -> "
        f"{result['train_final']:.4g}, held out {result['heldout_initial']:.4g} -> "
        f"{result['heldout_final']:.4g} ({result['rollouts']} rollouts, "
        f"{result['wall_s']:.1f} s); held-out RMS DCM error {100 * paper['rms_dcm_error_m']:.2f} "
        f"-> {100 * tuned['rms_dcm_error_m']:.2f} cm, falls {paper['falls']} -> "
        f"{tuned['falls']} of {paper['scenarios']}; wrote {args.out}/gains.json, result.json, "
        f"loss.png" + (", compare.png" if args.baselines else ""))
  print("\n".join(_check_line(r, ("paper", "tuned")) for r in result["check"].values()))


def add_parser(subparsers):
  """Registers the `tune` subcommand on an argparse subparsers object; returns its parser."""
  p = subparsers.add_parser(
      "tune", help="tune the gains by gradient descent through batched rollouts",
      description="Tunes the PI gains, the DOB (gain, cutoff, smoothed deadband), the step "
      "QP's weights Q, R, C and the trigger margin by gradient descent (Adam in log space) "
      "on a differentiable push-recovery loss over seeded pushes; writes DIR/gains.json "
      "(read by --gains), DIR/result.json (training and held-out losses; on the true "
      "closed loop, the capture-map area, held-out RMS DCM error and falls against the "
      "paper's gains) and loss curves. With --check GAINS, tunes nothing: checks a "
      "gains.json beside the paper's gains and writes DIR/check.json.")
  p.add_argument("--model", default="lip", choices=MODELS,
                 help="plant: lip, the reduced-order model (default); humanoid, the MJX "
                 "humanoid (short horizons on its differentiable configuration)")
  p.add_argument("--out", default="tune", help="output folder (default ./tune)")
  p.add_argument("--steps", type=int, default=20, help="gradient steps (default 20)")
  p.add_argument("--seed", type=int, default=0, help="seed of the training and held-out "
                 "pushes (default 0)")
  p.add_argument("--baselines", action="store_true", help="also run CMA-ES and random search "
                 "on the same rollout budget and plot DIR/compare.png")
  p.add_argument("--evaluations", type=int, help="loss evaluations of each baseline (default: "
                 "as many as the gradient method made)")
  p.add_argument("--check-on", action="append", choices=MODELS, metavar="{lip,humanoid}",
                 help="also check on this plant's true closed loop (repeatable), e.g. gains "
                 "tuned on lip checked on the humanoid")
  p.add_argument("--check", metavar="GAINS", help="tune nothing: check this gains.json (and "
                 "the paper's gains) on --model's plant and those of --check-on")
  p.add_argument("--quiet", action="store_true", help="no progress bar")
  p.set_defaults(func=_handler)
  return p
