"""The optimisers: Adam on the log gains with a trigger-margin search (`fit`), and the
zeroth-order baselines on the same rollout budget: CMA-ES from evosax (`cma_es`; the
`baselines` extra) and random search (`random_search`)."""

import math
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from dcmjax.tune.loss import loss_and_grad, objective, terms_at, total
from dcmjax.tune.params import Gains, as_gains
from dcmjax.tune.problem import Problem
from dcmjax.tune.space import Space, search_space

class History(NamedTuple):
  """One row per loss evaluation (each a batch of B rollouts)."""
  rollouts: np.ndarray  # rollouts spent up to and including this evaluation
  loss: np.ndarray      # the evaluated loss
  best: np.ndarray      # the lowest loss so far
  wall_s: np.ndarray    # s since the optimiser started (compile included)
  theta: np.ndarray     # (E, D) the point evaluated, θ = ln p of the free entries
  terms: np.ndarray | None = None  # (E, 5) the mean of each `Terms` term (`fit` only)
  gradient: np.ndarray | None = None  # (E,) bool: the loss and its gradient (`fit` only)

  def incumbents(self) -> np.ndarray:
    """(K,) the indices of the evaluations that lowered the best loss so far."""
    return np.flatnonzero(self.loss < np.concatenate([[np.inf], self.best[:-1]]))


def history(losses, walls, batch, thetas, terms=None, gradient=None) -> History:
  losses = np.asarray(losses, float)
  return History(batch * np.arange(1, len(losses) + 1), losses, np.minimum.accumulate(losses),
                 np.asarray(walls, float), np.asarray(thetas, float),
                 None if terms is None else np.asarray(terms, float),
                 None if gradient is None else np.asarray(gradient, bool))


class Progress:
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
  space = search_space(params0, problem.model) if space is None else space
  opt = optax.adam(learning_rate)
  theta = space.theta0()
  state = opt.init(theta)
  delta = np.where(space.event_only, search_step, 0.0)
  rows, best = [], (np.inf, theta)
  bar = Progress("gradient", steps, progress)

  def evaluate_at(theta, gradient=True):
    nonlocal best
    if gradient:
      value, grad, parts, _ = loss_and_grad(problem, space.params(theta), space.free)
    else:  # the search's points need the loss alone (`terms_at`: its cheaper program)
      parts, _ = terms_at(problem, space.params(theta), space.free)
      value = total(problem.weights, parts)
    value = float(value)
    rows.append((value, time.perf_counter() - bar.start, theta,
                 [float(jnp.mean(t)) for t in parts], gradient))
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
  losses, walls, thetas, terms, gradient = zip(*rows)
  return space.params(best[1]), history(losses, walls, problem.size, thetas, terms, gradient)


class _Recorder:
  """Evaluates f, keeping every point, its loss, the wall time and the best so far."""

  def __init__(self, f, label, evaluations, progress):
    self.f, self.evaluations = f, evaluations
    self.losses, self.walls, self.thetas = [], [], []
    self.best, self.best_theta = np.inf, None
    self.bar = Progress(label, evaluations, progress)

  def __call__(self, theta):
    value = float(self.f(theta))
    self.losses.append(value)
    self.walls.append(time.perf_counter() - self.bar.start)
    self.thetas.append(np.asarray(theta, float))
    if value < self.best:
      self.best, self.best_theta = value, np.asarray(theta, float)
    self.bar(len(self.losses), self.best)
    return value

  @property
  def left(self) -> int:
    return self.evaluations - len(self.losses)

  def result(self):
    return self.best_theta, self.losses, self.walls, self.thetas


def random_search(f, lo, hi, theta0, evaluations: int, seed: int = 0, progress=False):
  """Uniform samples of θ in the box [lo, hi], `theta0` first; (best θ, losses, walls,
  points)."""
  rng = np.random.default_rng([int(seed), 7])
  record = _Recorder(f, "random", evaluations, progress)
  record(np.asarray(theta0, float))
  while record.left > 0:
    record(rng.uniform(lo, hi))
  return record.result()


def evosax_cma_es():
  """evosax's `CMA_ES` class; ImportError saying how to install it where it is missing."""
  try:
    from evosax.algorithms import CMA_ES
  except ImportError:
    raise ImportError('CMA-ES: needs evosax, the JAX evolution-strategies library: '
                      'pip install "dcmjax[baselines]"') from None
  return CMA_ES


def cma_es(f, lo, hi, theta0, evaluations: int, seed: int = 0, sigma0: float = 0.15,
           population: int | None = None, progress=False):
  """CMA-ES (Hansen, "The CMA evolution strategy: a tutorial", 2016), evosax's
  `CMA_ES`, on the box [lo, hi] scaled to [0, 1]^D, from `theta0`, initial step
  `sigma0` (of the box); (best θ, losses, walls, points). `theta0` is evaluated
  first.

  A candidate outside the box is evaluated at its projection and ranked with a
  quadratic penalty on its distance, which keeps the mean inside. The last
  generation may be cut short by the budget of `evaluations` (and is then not told).
  Needs evosax: `pip install "dcmjax[baselines]"`.
  """
  CMA_ES = evosax_cma_es()
  lo, hi = np.asarray(lo, float), np.asarray(hi, float)
  n, width = len(lo), hi - lo
  lam = population or 4 + int(3 * math.log(n))
  mean = (np.asarray(theta0, float) - lo) / width
  record = _Recorder(f, "CMA-ES", evaluations, progress)
  record(np.asarray(theta0, float))
  es = CMA_ES(population_size=lam, solution=jnp.zeros(n, jnp.float32))
  params = es.default_params.replace(std_init=jnp.float32(sigma0))
  key, k = jax.random.split(jax.random.key(int(seed)))
  state = es.init(k, jnp.asarray(mean, jnp.float32), params)
  while record.left > 0:
    key, k_ask, k_tell = jax.random.split(key, 3)
    x, state = es.ask(k_ask, state, params)
    x = np.asarray(x, float)
    if record.left < lam:  # the budget ends within this generation
      for candidate in x[:record.left]:
        record(lo + np.clip(candidate, 0.0, 1.0) * width)
      break
    inside = np.clip(x, 0.0, 1.0)
    fitness = np.array([record(lo + c * width) for c in inside])
    fitness += 1e3 * np.sum((x - inside) ** 2, axis=1)
    state, _ = es.tell(k_tell, jnp.asarray(x, jnp.float32), jnp.asarray(fitness, jnp.float32),
                       state, params)
  return record.result()


def baseline(method: str, problem: Problem, space: Space, evaluations: int, seed: int = 0,
             progress: bool = False):
  """"cma-es" or "random" on `problem`'s loss over `space`; (best Gains, History).
  Each evaluation is B forward rollouts."""
  dtype = problem.dtype
  f = lambda theta: objective(problem, space.params(jnp.asarray(theta, dtype)))
  run_method = {"cma-es": cma_es, "random": random_search}[method]
  theta, losses, walls, thetas = run_method(f, space.lo, space.hi, space.theta0(), evaluations,
                                            seed, progress=progress)
  return space.params(jnp.asarray(theta, dtype)), history(losses, walls, problem.size, thetas)
