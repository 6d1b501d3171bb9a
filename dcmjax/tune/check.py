"""Checks on the true closed loop: the capture-grid area, the RMS DCM error and the falls
of given gains on held-out pushes (`check`, `check_gains_file`)."""

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from dcmjax import controller, loop, rollout
from dcmjax.tune.params import load_gains
from dcmjax.tune.problem import (PushDistribution, model_defaults, sample_pushes,
                                 scenarios_from_pushes)

CAPTURE_DIRECTIONS = 8                       # over 360°
CAPTURE_MAGNITUDES = (60.0, 120.0, 180.0, 240.0, 300.0, 360.0)  # N, 0.25 s from 0.1 s


def capture_grid() -> np.ndarray:
  """(n, 4) pushes: `CAPTURE_DIRECTIONS` × `CAPTURE_MAGNITUDES`, 0.25 s from 0.1 s."""
  directions = np.arange(CAPTURE_DIRECTIONS) * 360.0 / CAPTURE_DIRECTIONS
  return np.array([(m, d, 0.1, 0.25) for m in CAPTURE_MAGNITUDES for d in directions])


CHECK_N = 24                                  # held-out pushes (stream 1)
CHECK_HORIZON = {"lip": 2.5, "humanoid": 3.0}  # s: long enough that falls show
HARD_SMOOTHING = 1e-3  # N: a check runs the hard deadband (smoothing None) as this, within
                       #   1 mN of it, so that all candidates share one compiled program


def check(candidates: dict, model: str = "humanoid", *, n: int = CHECK_N, seed: int = 0,
          horizon: float | None = None, max_steps: int = 2, plant=None) -> dict:
  """Each `ControllerParams` of `candidates` (name → params) on the true closed loop of
  `model`: `rollout.rollout` on `envs.make(model)` (the humanoid with its model's
  constraint solver, and its replanning), for `horizon` s (default `CHECK_HORIZON`), on
  n held-out pushes (`sample_pushes(n, seed, stream=1)`, the ones `run` holds out) and
  the `capture_grid` pushes, in one batch.

  Returns {"model", "horizon_s", "heldout_pushes", "capture_grid", and per name
  {"capture_area": the share of the grid survived (no fall within the horizon),
  "capture_recovered": the share at rest at the end, "rms_dcm_error_m": √ of the
  mean over the held-out pushes of (1/T)Σ|ξ_r − ξ|² dt (x-y, up to a fall: J_dcm of
  `dcmjax.tune.loss`, on the rollout's record), "falls", "recovered" (of
  "scenarios" held-out pushes), "fall_reasons"}}. A fall is the loop's
  (`dcmjax.loop.fall_reason`: a collapse included). A hard deadband runs as
  `HARD_SMOOTHING`.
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
  if n < 1:
    raise ValueError(f"n: the held-out set is empty (n = {n})")
  heldout, grid = sample_pushes(n, seed, 1), capture_grid()
  plant = envs.make(model) if plant is None else plant
  with plant.scope():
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
                                     max_steps=max_steps, record=True)
      fall_time = np.asarray(outcome.fall_time)
      reasons = np.asarray(outcome.reason)[:n]
      survived = ~np.isfinite(fall_time)
      recovered = np.asarray(outcome.recovered)
      # Up to the fall (a fallen robot is frozen).
      error = np.sum((np.asarray(rec.xi_ref) - np.asarray(rec.xi))[..., :2] ** 2, axis=-1)
      error = np.where(np.asarray(rec.fell), 0.0, error)
      j_dcm = error[:n].sum(axis=1) / error.shape[1]
      out[name] = {
          "capture_area": float(survived[n:].mean()),
          "capture_recovered": float(recovered[n:].mean()),
          "rms_dcm_error_m": float(np.sqrt(np.mean(j_dcm))),
          "falls": int((~survived[:n]).sum()), "recovered": int(recovered[:n].sum()),
          "scenarios": n,
          "fall_reasons": {loop.REASONS[r]: int((reasons[~survived[:n]] == r).sum())
                           for r in np.unique(reasons[~survived[:n]])},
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
