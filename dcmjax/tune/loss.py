"""The tuning loss: the closed loop's record over a batch of pushes, and its derivatives.

The rollout is the closed loop's own step (`dcmjax.loop.step`) scanned over
the horizon, with the step QPs dispatched by `loop.masked` (the whole batch's
QPs under one `lax.cond`, taken at the control steps where some scenario asks
for a step, kept where it asked), which reverse mode differentiates; its
outcome equals `rollout.rollout`'s. The loss reads the step's `Record`.

The loss: the mean over the B scenarios of Σ_i w_i J_i, with, per scenario
over the horizon T (means over its N = T/dt control steps; x-y throughout):

  J_capture = s·softplus(m/s)             m   the capture margin, the main term: m
                                              the signed distance of the DCM ξ_T, at
                                              the end of the horizon (or at the fall,
                                              where the robot is frozen), beyond what
                                              the support polygon and the CMP box can
                                              capture without a step, P ⊕ B
                                              (`polygon.box_distance`; < 0 inside);
                                              s = 2 cm; w = 1e3 /m;
  J_dcm  = (1/T)∫ |ξ_r − ξ|² dt           m²  DCM tracking error (Eq. 5's error),
                                              w = 1e4 /m² (so cm²);
  J_vrp  = (1/T)∫ |l̇_a / (m g)|² dt       1   effort: the horizontal momentum rate
                                              the plant realised (the commanded
                                              l̇_r = mω²(x − r_vrp) of Eq. 6 within
                                              its limits), in body weights, each
                                              axis within ±3; w = 10;
  J_cop  = (1/T)∫ |r_cmp − r_cop|² dt      m²  CoP effort: the realised CMP's offset
                                              from the CoP, the torque about the CoM
                                              (Eq. 4: [τ_y, −τ_x]/(mg)), each axis
                                              within ±0.5 m; w = 1e4 /m²;
  J_step = Σ_k |p_k − p_k⁻|²               m²  step length: each footstep p_k against
                                              where that foot stood; w = 10 /m².

The capture margin is the surrogate for the capture map. A DCM in P ⊕ B at
rest can be held (0-step capturability of the reduced-order model), so a
rollout that ends with m < 0 is capturable where it stands; J_capture is
then about 0. A rollout that needed a step more than it may take (frozen
where it asked, m a few cm to tens of cm) or still drifts at T costs about
w·m, and its gradient moves the gains towards keeping the DCM capturable.
Over a distribution of pushes and their timing (`PushDistribution`) the mean
is a smoothed count of the pushes not captured, weighted by how far they
miss. A rollout that diverged is frozen about `loop.Limits.fall_distance`
out, where m barely depends on the gains; m is capped there (1 m).

After a fall (`dcmjax.loop.fall_reason`) J_dcm, J_vrp and J_cop stop
accumulating. `Weights` holds the weights, `LossConfig` s. The DOB's
deadband is smoothed (`tracking.dob_estimate`, width `smoothing`, 1 N)
inside the loss.

Gradients. The loss is piecewise smooth in the gains: the discrete events
(the step trigger's control step, the QP's choice of stance foot, the fall's
control step) are piecewise constant in them, and `jax.grad` gives the
derivative within a piece, the pathwise one. `loss_and_grad` computes the
same derivative in forward mode (one rollout carrying the ~20 tangents),
whose program compiles in about a third of reverse mode's time. The trigger
margin enters only the trigger's comparison, so its gradient is zero; yet it
decides whether and when to step, so `dcmjax.tune.optimise.fit` searches it
without derivatives.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from dcmjax import controller, dcm, loop, polygon, rollout
from dcmjax.tune.params import Gains, as_gains, from_controller, to_controller
from dcmjax.tune.problem import Problem, Terms, Weights, make_problem, model_defaults


EFFORT_CAP = (3.0, 0.5)  # per axis: the momentum rate in body weights, the CMP-CoP offset in m


def capture_margin(robot, obs, support, cap=loop.Limits().fall_distance):
  """m: the DCM's signed distance beyond the support polygon grown by the CMP box, P ⊕ B
  (`polygon.box_distance`; ≤ 0 where the feet can hold it without a step), at most `cap`
  (m, a fall's distance; `cap` also where it is not finite)."""
  xi = dcm.dcm(obs.com, obs.com_vel, controller.observed_omega(obs)[0])
  m = polygon.box_distance(xi[:2], support, robot.cmp_offset_max)
  return jnp.where(m < cap, m, cap)


def _step_lengths(feet, step_foot, step_pos):
  """Σ_k |p_k − p_k⁻|², m²: each logged footstep against where its foot stood."""
  total = jnp.zeros((), step_pos.dtype)
  for k in range(step_foot.shape[0]):
    foot, valid = step_foot[k], step_foot[k] >= 0
    before = jnp.where(foot == 1, feet[1], feet[0])
    total = total + jnp.where(valid, jnp.sum((step_pos[k] - before) ** 2), 0.0)
    feet = jnp.where(((jnp.arange(2) == foot) & valid)[:, None], step_pos[k], feet)
  return total


def _simulate(problem: Problem, params: controller.ControllerParams):
  """(Terms, loop.Outcome), each with leading axis B (the module docstring)."""
  plant, config = problem.plant, problem.config
  robot = plant.robot
  weight = 1.0 / (robot.mass * dcm.GRAVITY)
  state = loop.init(plant, params, problem.keys, problem.scenarios, problem.max_steps)
  feet0 = state.plant.obs.feet  # the plant's (the humanoid's come from its model)
  zero = jnp.zeros(problem.keys.shape, robot.mass.dtype)

  def body(carry, _):
    state, acc = carry
    state, rec = loop.step(plant, params, state, loop.masked, problem.replan)
    alive = ~rec.fell  # the effort and error terms stop at a fall
    sq = lambda x: jnp.where(alive, jnp.sum(x[:, :2] ** 2, axis=-1), 0.0)
    # The effort terms per axis at most EFFORT_CAP: a humanoid's contact forces can spike
    # in the control step before a collapse is seen.
    capped = lambda x, cap: jnp.clip(x[:, :2], -cap, cap)
    acc = Terms(capture=acc.capture, dcm=acc.dcm + sq(rec.xi_ref - rec.xi),
                vrp=acc.vrp + sq(capped(rec.realised_rate * weight, EFFORT_CAP[0])),
                cop=acc.cop + sq(capped(rec.cmp - rec.cop, EFFORT_CAP[1])), step=acc.step)
    return (state, acc), None

  if problem.remat:
    body = jax.checkpoint(body, prevent_cse=False)
  # Every float carry tied to the parameters by adding exact zeros: jvp and vmap
  # then find their fixed points over the scan's carry (which carries have
  # tangents, which are batched) at the first pass, which halves the tracing.
  anchor = 0.0 * sum(jnp.sum(x) for x in jax.tree.leaves(params)
                     if jnp.issubdtype(x.dtype, jnp.floating))
  floating = lambda x: jnp.issubdtype(x.dtype, jnp.floating)
  init = jax.tree.map(lambda x: x + anchor.astype(x.dtype) if floating(x) else x,
                      (state, Terms(zero, zero, zero, zero, zero)))
  (state, acc), _ = jax.lax.scan(body, init, None, length=problem.steps)
  ctrl = state.controller
  steps = problem.steps
  s = config.capture_width
  margin = jax.vmap(capture_margin, (None, 0, 0))(robot, state.plant.obs,
                                                  state.plant.info.support)
  terms = Terms(s * jax.nn.softplus(margin / s), acc.dcm / steps, acc.vrp / steps,
                acc.cop / steps, jax.vmap(_step_lengths)(feet0, ctrl.step_foot, ctrl.step_pos))
  return terms, loop.outcome(state)


@jax.jit
def _simulate_jit(problem, params):
  return _simulate(problem, params)


def simulate(problem: Problem, params: controller.ControllerParams):
  """(Terms, loop.Outcome) of whole `ControllerParams` (no smoothing added)."""
  with problem.plant.scope():
    return _simulate_jit(problem, rollout.cast(params, problem.dtype))


def evaluate(problem: Problem, gains):
  """(Terms, loop.Outcome) of the tuned parameters `gains` (a `Gains` or the dict of
  gains.json), the deadband smoothed as in the loss."""
  gains = as_gains(gains, problem.base)
  return simulate(problem, to_controller(problem.base, gains, problem.smoothing))


def total(weights: Weights, terms: Terms):
  """Σ_i w_i mean(J_i): the loss from per-scenario terms."""
  return sum(w * jnp.mean(t) for w, t in zip(weights, terms))


def objective(problem: Problem, gains) -> jax.Array:
  """The loss (the module docstring) of `gains` on the problem's scenarios; a scalar."""
  return total(problem.weights, evaluate(problem, gains)[0])


@jax.jit
def _derivatives(problem: Problem, gains: Gains, directions):
  """(loss, (D,) its derivatives along the rows of `directions` (D, P) in the flat natural
  parameters, Terms, Outcome): forward mode, D tangents carried through one rollout.

  A scenario whose derivative is not finite along some direction (a humanoid falling
  through its contact model: the state finite, its tangent not) is left out of that
  derivative's mean, not of the loss."""
  flat, unravel = ravel_pytree(gains)

  def per_scenario(x):
    terms, outcome = _simulate(problem, to_controller(problem.base, unravel(x),
                                                      problem.smoothing))
    return sum(w * t for w, t in zip(problem.weights, terms)), (terms, outcome)

  def along(v):
    return jax.jvp(per_scenario, (flat,), (v,), has_aux=True)

  values, slopes, aux = jax.vmap(along, out_axes=(None, 0, None))(directions)  # (B,), (D, B)
  slopes = jnp.sum(jnp.where(jnp.isfinite(slopes), slopes, 0.0), axis=1) / values.shape[0]
  return jnp.mean(values), slopes, *aux


def loss_and_grad(problem: Problem, gains, free=None):
  """(loss, ∂loss/∂gains as a `Gains`, Terms, Outcome) by forward mode, over the entries of
  the flat parameter vector where `free` ((P,) bool; default all), zero elsewhere.

  The same derivative as `jax.grad(objective)` (reverse mode), from a program that
  compiles about 3x faster on CPU (it has no transposed rollout), at about the same
  run time for the ~20 parameters here.
  """
  with problem.plant.scope():
    gains = rollout.cast(as_gains(gains, problem.base), problem.dtype)
    flat, unravel = ravel_pytree(gains)
    free = np.ones(flat.size, bool) if free is None else np.asarray(free, bool)
    directions = jnp.asarray(np.eye(flat.size)[free], flat.dtype)
    # Forward mode needs no checkpoints.
    value, slopes, terms, outcome = _derivatives(dataclasses.replace(problem, remat=False),
                                                 gains, directions)
    grad = jnp.zeros_like(flat).at[np.flatnonzero(free)].set(slopes)
    return value, unravel(grad), terms, outcome


def terms_at(problem: Problem, gains, free):
  """(Terms, Outcome) of `gains`, from the cheaper program to have (`DEFAULTS`'s
  "forward_search"): the forward loss (`evaluate`) where it compiles in seconds, else
  that of `loss_and_grad(problem, ·, free)`, the gradient discarded."""
  if model_defaults(problem.model)["forward_search"]:
    return evaluate(problem, gains)
  return loss_and_grad(problem, gains, free)[2:]


def make_loss(model: str = "lip", **options):
  """(loss, params0): `loss(params)` the scalar loss of a `Gains` pytree in natural units,
  `params0` the paper's gains. Options: `make_problem`'s (defaults `DEFAULTS`: the
  reduced-order model 32 seeded training pushes over 2.5 s, the humanoid 8 over 1.5 s
  on the differentiable MJX configuration; float32). The humanoid's loss runs with x64
  off whatever the caller's setting."""
  problem = make_problem(model, **options)
  return functools.partial(objective, problem), from_controller(problem.base)
