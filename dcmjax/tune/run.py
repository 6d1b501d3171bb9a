"""`dcmjax tune`: tune, judge on the held-out map of the true closed loop, compare with the
baselines, write gains.json, result.json and the figures (`run`, `compare`)."""

import concurrent.futures
import json
import os
import time

import jax.numpy as jnp
import numpy as np

from dcmjax import controller
from dcmjax.tune.check import CHECK_HORIZON, MAP_DIRECTIONS, MAP_MAGNITUDES, check, heldout_map
from dcmjax.tune.loss import terms_at, total
from dcmjax.tune.optimise import History, baseline, evosax_cma_es, fit
from dcmjax.tune.params import from_controller, gains_dict, to_controller
from dcmjax.tune.problem import (DEFAULTS, PushDistribution, Terms, make_problem,
                                 model_defaults)
from dcmjax.tune.space import search_space

def _plot(path: str, title: str, ylabel: str, draw, figsize, **scales):
  """One figure against rollouts: `draw(ax)` the curves, then labels, legend, file."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
  draw(ax)
  ax.set(xlabel="rollouts", ylabel=ylabel, title=title, **scales)
  ax.legend(fontsize=8)
  fig.savefig(path, dpi=110)
  plt.close(fig)


def _plot_loss(hist: History, path: str, title: str, heldout):
  def draw(ax):
    ax.plot(hist.rollouts, hist.loss, ".", color="tab:blue", alpha=0.3, ms=3)
    ax.plot(hist.rollouts, hist.best, "-", color="tab:blue",
            label="gradient (Adam) + trigger search: best so far")
    ax.plot(heldout[0], heldout[1], "s", color="k", mfc="none",
            label="held-out loss (paper gains, tuned)")
  _plot(path, title, "loss", draw, (7, 4.5), yscale="log")


COLORS = {"gradient": "tab:blue", "cma-es": "tab:orange", "random": "tab:green"}
LABELS = {"gradient": "gradient (Adam) + trigger search", "cma-es": "CMA-ES (evosax)",
          "random": "random search"}


def _plot_comparison(curves: dict, targets, path: str, title: str):
  """Held-out loss of each method's best-so-far gains against rollouts, per seed."""
  styles = ("-", "--", ":")

  def draw(ax):
    for method, runs in curves.items():
      for k, (rollouts, values) in enumerate(runs):
        ax.step(rollouts, np.minimum.accumulate(values), where="post", color=COLORS[method],
                ls=styles[k % 3], label=LABELS[method] if k == 0 else None)
    for k, target in enumerate(targets):
      ax.axhline(target, color="tab:orange", ls=styles[k % 3], lw=0.8, alpha=0.6,
                 label="CMA-ES's best held-out value, per seed" if k == 0 else None)
  _plot(path, title, "held-out loss of the best gains so far", draw, (7.5, 4.8),
        xscale="log")


def _heldout_curve(hist: History, space, heldout):
  """(rollouts, held-out loss) at each evaluation that lowered the best training loss."""
  rows = hist.incumbents()
  values = [float(total(heldout.weights, terms_at(heldout, space.params(hist.theta[i]),
                                                  space.free)[0])) for i in rows]
  return hist.rollouts[rows].tolist(), values


def _first_reaching(curve, target: float):
  """The rollouts at which a held-out curve first reaches `target` (None: never)."""
  rollouts, values = curve
  hit = [r for r, v in zip(rollouts, values) if v <= target]
  return int(hit[0]) if hit else None


def compare(model: str, seeds=(0, 1, 2), evaluations: int = 150, steps: int | None = None,
            learning_rate: float = 0.1, n: int | None = None, horizon: float | None = None,
            progress: bool = False) -> tuple[dict, dict]:
  """The gradient method (`fit`) against CMA-ES (evosax) and random search, on an equal
  budget of `evaluations` loss evaluations (each B rollouts) per method, for each seed
  (its own training pushes, held-out pushes and optimiser seed).

  Each method's progress is the held-out loss (the loss on the seed's held-out pushes,
  stream 1) of its best-so-far gains. The target of a seed is CMA-ES's best held-out
  value; each method's rollouts to it are those of its first best-so-far gains at or
  below it (None: never). Returns (the "comparison" dict of result.json, the curves).
  `steps`: the gradient's (default: as many as fit in the budget).
  """
  curves = {m: [] for m in COLORS}
  out = {"target": "CMA-ES's best held-out value", "seeds": list(seeds),
         "evaluations": int(evaluations), "targets": [],
         **{f"{key}_rollouts_to_target": [] for key in ("gradient", "cmaes", "random")},
         "final_heldout": {m: [] for m in COLORS}, "wall_s": {m: [] for m in COLORS}}
  for seed in seeds:
    train = make_problem(model, n=n, seed=seed, stream=0, horizon=horizon)
    heldout = make_problem(model, n=n, seed=seed, stream=1, horizon=horizon)
    params0 = from_controller(train.base)
    space = search_space(params0, model)
    out["budget_rollouts"] = int(evaluations) * train.size
    per_seed = {}
    t = time.perf_counter()
    # fit makes 1 + 6 (the trigger-margin scan) + steps + 2·⌊steps/10⌋ evaluations.
    k = steps if steps is not None else max(1, int((evaluations - 7) / 1.2))
    _, hist = fit(train, params0, k, learning_rate, space, progress=progress)
    per_seed["gradient"] = (hist, time.perf_counter() - t)
    for method in ("cma-es", "random"):
      t = time.perf_counter()
      _, h = baseline(method, train, space, evaluations, seed, progress)
      per_seed[method] = (h, time.perf_counter() - t)
    for method, (h, wall) in per_seed.items():
      curves[method].append(_heldout_curve(h, space, heldout))
      out["final_heldout"][method].append(curves[method][-1][1][-1])
      out["wall_s"][method].append(wall)
    target = min(curves["cma-es"][-1][1])
    out["targets"].append(target)
    for method, key in (("gradient", "gradient"), ("cma-es", "cmaes"), ("random", "random")):
      out[f"{key}_rollouts_to_target"].append(_first_reaching(curves[method][-1], target))
  ratios = [None if g is None else g / c for g, c in
            zip(out["gradient_rollouts_to_target"], out["cmaes_rollouts_to_target"])]
  median = float(np.median([np.inf if r is None else r for r in ratios]))
  out["gradient_to_cmaes_ratio"] = ratios
  out["median_ratio"] = median if np.isfinite(median) else None  # None: not reached
  return out, curves


def run(model: str = "lip", out_dir: str = "tune", steps: int = 20, seed: int = 0,
        baselines: bool = False, evaluations: int = 150, seeds=(0, 1, 2), n: int | None = None,
        horizon: float | None = None, learning_rate: float = 0.1, progress: bool = True,
        check_on=(), directions: int = MAP_DIRECTIONS, magnitudes=MAP_MAGNITUDES,
        check_horizon: dict | None = None) -> dict:
  """Tunes the gains on n seeded training pushes (n, horizon: `DEFAULTS` of the model)
  and writes, in `out_dir`:

  gains.json   the tuned `Gains` by name, natural units, and the deadband's
               smoothing (`load_gains` reads it);
  loss.png     training loss against rollouts, held-out loss before and after;
  result.json  train/held-out losses before and after (n held-out pushes, stream 1,
               never trained on, the loss's horizon), rollouts, wall time, the loss
               terms; "heldout_map": the paper's controller (hard deadband) beside the
               tuned one on the held-out map of the model's true closed loop (`check`:
               `directions` × `magnitudes`, over `check_horizon[model]` s, default
               `CHECK_HORIZON`): the share recovered, the RMS DCM error and the falls;
               "check": the same per plant (the model's, then `check_on`'s);
               with `baselines`, "comparison" (`compare`: gradient, CMA-ES and random
               search, `evaluations` loss evaluations each, per seed of `seeds`);
  compare.png  with `baselines`: the held-out loss of each method's best gains so far
               against rollouts, per seed, and the targets.
  Returns the result.json dict.
  """
  start = time.perf_counter()
  defaults = model_defaults(model)
  if steps < 1:
    raise ValueError(f"steps: must be ≥ 1, got {steps}")
  if baselines:
    if not (isinstance(evaluations, int) and evaluations >= 8):
      raise ValueError(f"evaluations: must be an integer ≥ 8 (the gradient method's first "
                       f"step and trigger-margin scan), got {evaluations!r}")
    if not seeds or not all(isinstance(s, int) for s in seeds):
      raise ValueError(f"seeds: expected a non-empty list of integers, got {seeds!r}")
    evosax_cma_es()  # installed, before any long computation
  check_on = (check_on,) if isinstance(check_on, str) else tuple(check_on)
  for other in check_on:
    if other not in DEFAULTS:
      raise ValueError(f"check_on: {other!r} is not one of {', '.join(DEFAULTS)}")
  heldout_map(seed, directions, magnitudes)  # checks the map before any long computation
  plants = (model,) + tuple(m for m in dict.fromkeys(check_on) if m != model)
  horizons = {**CHECK_HORIZON, **(check_horizon or {})}
  check_options = lambda m: dict(seed=seed, directions=directions, magnitudes=magnitudes,
                                 horizon=horizons[m])
  train = make_problem(model, n=n, seed=seed, stream=0, horizon=horizon)
  heldout = make_problem(model, n=n, seed=seed, stream=1, horizon=horizon)
  n, horizon = train.size, train.steps * float(train.plant.robot.dt)
  params0 = from_controller(train.base)
  space = search_space(params0, model)
  paper = controller.default_params()
  # The check of the paper's gains needs no tuning: where the model's programs compile
  # in seconds (`DEFAULTS`' "forward_search") it runs beside the fit. The humanoid's
  # checks run after it: on 2 CPU cores two humanoid programs compiled at once take
  # longer than one after the other.
  with concurrent.futures.ThreadPoolExecutor(1) as pool:
    early = pool.submit(check, {"paper": paper}, model, **check_options(model)) \
        if defaults["forward_search"] else None
    tuned, hist = fit(train, params0, steps, learning_rate, space, progress=progress)
    fit_s = time.perf_counter() - start
    os.makedirs(out_dir, exist_ok=True)
    gains = gains_dict(tuned, float(train.smoothing))
    with open(os.path.join(out_dir, "gains.json"), "w") as f:
      json.dump(gains, f, indent=1)
    # Held out, with the search's program (compiled by the fit).
    initial, final = (terms_at(heldout, p, space.free) for p in (params0, tuned))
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
  summary = lambda r: {k: r[k] for k in ("recovered", "rms_dcm_error_m", "falls")}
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
      "heldout_map": {**{k: own["heldout_map"][k] for k in
                         ("directions", "magnitudes_N", "onsets_s", "durations_s")},
                      "horizon_s": own["horizon_s"],
                      **{name: summary(own[name]) for name in candidates}},
      "check": checks,
      "search_space": list(space.names),
      "history": {"rollouts": hist.rollouts.tolist(), "loss": hist.loss.tolist()},
  }
  _plot_loss(hist, os.path.join(out_dir, "loss.png"), f"{model}: training loss",
             heldout=([0, hist.rollouts[-1]], [result["heldout_initial"],
                                               result["heldout_final"]]))
  if baselines:
    comparison, curves = compare(model, seeds, evaluations, None, learning_rate, n, horizon,
                                 progress)
    result["comparison"] = comparison
    _plot_comparison(curves, comparison["targets"], os.path.join(out_dir, "compare.png"),
                     f"{model}: held-out loss against rollouts, {len(seeds)} seeds, equal budget")
  # Each kind of evaluation's mean time, its first (which compiles) left out; the
  # humanoid's search points run the gradient's program (`terms_at`).
  spent = np.diff(hist.wall_s, prepend=0.0)
  step_s, forward_s = (float(np.mean(spent[rows][1:])) if rows.sum() > 1 else None
                       for rows in (hist.gradient, ~hist.gradient))
  forward_s = forward_s if defaults["forward_search"] else None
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
