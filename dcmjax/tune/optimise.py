"""The optimisers: Adam on the log gains with a trigger-margin search (`fit`), and the
zeroth-order baselines on the same rollout budget (`cma_es`, `random_search`)."""

import math
import sys
import time
from typing import NamedTuple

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
  terms: np.ndarray | None = None  # (E, 5) the mean of each `Terms` term (`fit` only)
  gradient: np.ndarray | None = None  # (E,) bool: the loss and its gradient (`fit` only)


def history(losses, walls, batch, terms=None, gradient=None) -> History:
  losses = np.asarray(losses, float)
  return History(batch * np.arange(1, len(losses) + 1), losses, np.minimum.accumulate(losses),
                 np.asarray(walls, float), None if terms is None else np.asarray(terms, float),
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
  return space.params(best[1]), history(losses, walls, problem.size, terms, gradient)


def random_search(f, lo, hi, theta0, evaluations: int, seed: int = 0, progress=False):
  """Uniform samples of θ in the box [lo, hi], `theta0` first; (best θ, losses, walls)."""
  rng = np.random.default_rng([int(seed), 7])
  losses, walls, best, best_theta = [], [], np.inf, np.asarray(theta0, float)
  bar = Progress("random", evaluations, progress)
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
  bar = Progress("CMA-ES", evaluations, progress)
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
  dtype = problem.dtype
  f = lambda theta: objective(problem, space.params(jnp.asarray(theta, dtype)))
  run_method = {"cma-es": cma_es, "random": random_search}[method]
  theta, losses, walls = run_method(f, space.lo, space.hi, space.theta0(), evaluations, seed,
                                    progress=progress)
  return space.params(jnp.asarray(theta, dtype)), history(losses, walls, problem.size)
