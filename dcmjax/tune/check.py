"""Checks on the true closed loop: the held-out capture map of given gains, with their RMS
DCM error and falls (`check`, `check_gains_file`)."""

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from dcmjax import controller, loop, rollout
from dcmjax.tune.loss import evaluate, total
from dcmjax.tune.params import from_controller, load_gains, to_controller
from dcmjax.tune.problem import (PushDistribution, make_problem, model_defaults,
                                 sample_pushes, scenarios_from_pushes)
from dcmjax.tune.space import search_space

MAP_DIRECTIONS = 24                                           # over 360°
MAP_MAGNITUDES = tuple(float(m) for m in np.linspace(25.0, 400.0, 16))  # N
MAP_STREAM = 2      # the map's onsets and durations: drawn apart from training (stream 0) and
                    #   the held-out loss's pushes (stream 1)
CHECK_HORIZON = {"lip": 5.0, "humanoid": 4.0}  # s: long enough that a recovery comes to rest
HARD_SMOOTHING = 1e-3  # N: a check runs the hard deadband (smoothing None) as this, within
                       #   1 mN of it, so that all candidates share one compiled program


def heldout_map(seed: int = 0, directions: int = MAP_DIRECTIONS,
                magnitudes=MAP_MAGNITUDES) -> np.ndarray:
  """(directions·len(magnitudes), 4) pushes (magnitude N, direction deg, onset s, duration
  s): every direction (0°, 360°/directions, …) at every magnitude, direction-major, each
  cell's onset and duration drawn from `PushDistribution` (`sample_pushes(…, seed,
  MAP_STREAM)`), never the training draws."""
  magnitudes = np.asarray(magnitudes, float)
  if not (isinstance(directions, int) and directions >= 1):
    raise ValueError(f"directions: expected an integer ≥ 1, got {directions!r}")
  if magnitudes.ndim != 1 or magnitudes.size < 1 or not np.all(np.isfinite(magnitudes)) \
      or np.any(magnitudes < 0):
    raise ValueError(f"magnitudes: expected a non-empty list of finite pushes ≥ 0 N, got "
                     f"{magnitudes.tolist()}")
  d, m = np.meshgrid(np.arange(directions) * 360.0 / directions, magnitudes, indexing="ij")
  timing = sample_pushes(d.size, seed, MAP_STREAM)[:, 2:]
  return np.column_stack([m.ravel(), d.ravel(), timing])


def check(candidates: dict, model: str = "humanoid", *, seed: int = 0,
          directions: int = MAP_DIRECTIONS, magnitudes=MAP_MAGNITUDES,
          horizon: float | None = None, max_steps: int = 2, plant=None) -> dict:
  """Each `ControllerParams` of `candidates` (name → params) on the held-out map
  (`heldout_map(seed, directions, magnitudes)`) of `model`'s true closed loop:
  `rollout.rollout` on `envs.make(model)` (the humanoid with its model's constraint
  solver, and its replanning) for `horizon` s (default `CHECK_HORIZON`).

  Returns {"model", "horizon_s", "heldout_map": {"directions", "magnitudes_N",
  "onsets_s", "durations_s" (per push, direction-major), "seed", "stream"}, and per
  name {"recovered": the share of the map at rest at the end (`loop.Outcome`),
  "rms_dcm_error_m": √ of the mean over the map of (1/T)Σ|ξ_r − ξ|² dt (x-y, up to a
  fall: J_dcm of `dcmjax.tune.loss`), "falls" (of "pushes"), "fall_reasons",
  "wall_s"}}. A fall is the loop's (`dcmjax.loop.fall_reason`, a collapse
  included). A hard deadband runs as `HARD_SMOOTHING`.
  """
  model_defaults(model)
  if not isinstance(candidates, dict) or not candidates:
    raise ValueError("candidates: expected a non-empty dict of name → ControllerParams")
  for name, params in candidates.items():
    if not isinstance(params, controller.ControllerParams):
      raise ValueError(f"candidates[{name!r}]: expected ControllerParams, got "
                       f"{type(params).__name__} (see to_controller, load_gains)")
    controller.check_params(params)
  horizon = CHECK_HORIZON[model] if horizon is None else horizon
  hard = lambda p: p._replace(dob=p.dob._replace(smoothing=jnp.asarray(
      HARD_SMOOTHING if p.dob.smoothing is None else p.dob.smoothing, jnp.float32)))
  pushes = heldout_map(seed, directions, magnitudes)
  n = len(pushes)
  plant = envs.make(model) if plant is None else plant
  with plant.scope():
    scenarios = scenarios_from_pushes(pushes)
    keys = jax.vmap(jax.random.key)(jnp.arange(n) + 1000 * int(seed) + 100 * MAP_STREAM)
    out = {"model": model, "horizon_s": float(horizon),
           "heldout_map": {"directions": directions,
                           "magnitudes_N": np.asarray(magnitudes, float).tolist(),
                           "onsets_s": pushes[:, 2].tolist(),
                           "durations_s": pushes[:, 3].tolist(), "seed": seed,
                           "stream": MAP_STREAM, "distribution": PushDistribution()._asdict()}}
    for name, params in candidates.items():
      start = time.perf_counter()
      outcome, rec = rollout.rollout(plant, hard(params), scenarios, float(horizon), keys=keys,
                                     max_steps=max_steps, record=True)
      survived = ~np.isfinite(np.asarray(outcome.fall_time))
      reasons = np.asarray(outcome.reason)
      # Up to the fall (a fallen robot is frozen).
      error = np.sum((np.asarray(rec.xi_ref) - np.asarray(rec.xi))[..., :2] ** 2, axis=-1)
      error = np.where(np.asarray(rec.fell), 0.0, error)
      out[name] = {
          "recovered": float(np.mean(np.asarray(outcome.recovered))),
          "rms_dcm_error_m": float(np.sqrt(np.mean(error.sum(axis=1) / error.shape[1]))),
          "falls": int((~survived).sum()), "pushes": n,
          "fall_reasons": {loop.REASONS[r]: int((reasons[~survived] == r).sum())
                           for r in np.unique(reasons[~survived])},
          "wall_s": time.perf_counter() - start}
  return out


def check_gains_file(path: str, model: str = "humanoid", **options) -> dict:
  """`check` of a gains.json (`load_gains`, its smoothing included) beside the paper's
  gains (hard deadband) on `model`'s plant: the cross-check of gains tuned on one plant
  on the other. Options: `check`'s."""
  params = load_gains(path, controller.default_params())
  result = check({"paper": controller.default_params(), "gains": params}, model, **options)
  result["gains_file"] = os.path.abspath(path)
  return result


def spearman(a, b) -> float:
  """Spearman's rank correlation of two equal-length samples (ties get mean ranks)."""
  rank = lambda x: np.asarray(jax.scipy.stats.rankdata(np.asarray(x, float)), float)
  a, b = rank(a), rank(b)
  return float(np.corrcoef(a, b)[0, 1])


def surrogate_ranking(model: str = "lip", samples: int = 32, seed: int = 0, spread: float = 0.7,
                      n: int | None = None, directions: int = MAP_DIRECTIONS,
                      magnitudes=MAP_MAGNITUDES, horizon: float | None = None) -> dict:
  """Does the loss rank gains as the held-out map does? `samples` gain sets (the paper's,
  then alternately uniform in the search box and log-normal about the paper's with σ
  `spread`, seeded), each scored by the loss on the training pushes (`make_problem(model,
  n=n, seed=seed)`) and by `check` on the held-out map. Returns {"spearman_loss",
  "spearman_capture": Spearman's ρ of −loss (−J_capture) with the share recovered,
  "loss", "capture", "recovered", "names", "theta"}."""
  if not (isinstance(samples, int) and samples >= 3):
    raise ValueError(f"samples: expected an integer ≥ 3, got {samples!r}")
  heldout_map(seed, directions, magnitudes)
  problem = make_problem(model, n=n, seed=seed)
  space = search_space(from_controller(problem.base), model)
  rng = np.random.default_rng([int(seed), 13])
  thetas = [space.theta0()] + [
      rng.uniform(space.lo, space.hi) if k % 2 else
      space.clip(space.theta0() + rng.normal(0.0, spread, space.lo.size))
      for k in range(1, samples)]
  rows = []
  for theta in thetas:
    gains = space.params(theta)
    terms, _ = evaluate(problem, gains)
    params = to_controller(problem.base, gains, problem.smoothing)
    judged = check({"g": params}, model, seed=seed, directions=directions,
                   magnitudes=magnitudes, horizon=horizon)["g"]
    rows.append((float(total(problem.weights, terms)), float(np.mean(terms.capture)),
                 judged["recovered"]))
  loss, capture, recovered = map(np.asarray, zip(*rows))
  return {"spearman_loss": spearman(-loss, recovered),
          "spearman_capture": spearman(-capture, recovered),
          "loss": loss.tolist(), "capture": capture.tolist(), "recovered": recovered.tolist(),
          "names": list(space.names), "theta": np.asarray(thetas).tolist()}
