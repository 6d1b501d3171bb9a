"""`dcmjax tune`: tune, compare on held-out pushes and on the true closed loop, write
gains.json, result.json and the loss curves (`run`)."""

import concurrent.futures
import json
import os
import time

import jax.numpy as jnp
import numpy as np

from dcmjax import controller
from dcmjax.tune.check import CHECK_HORIZON, CHECK_N, check
from dcmjax.tune.loss import objective, terms_at, total
from dcmjax.tune.optimise import History, baseline, fit
from dcmjax.tune.params import from_controller, gains_dict, to_controller
from dcmjax.tune.problem import (DEFAULTS, PushDistribution, Terms, make_problem,
                                 model_defaults)
from dcmjax.tune.space import search_space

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
  defaults = model_defaults(model)
  if steps < 1:
    raise ValueError(f"steps: must be ≥ 1, got {steps}")
  check_on = (check_on,) if isinstance(check_on, str) else tuple(check_on)
  for other in check_on:
    if other not in DEFAULTS:
      raise ValueError(f"check_on: {other!r} is not one of {', '.join(DEFAULTS)}")
  plants = (model,) + tuple(m for m in dict.fromkeys(check_on) if m != model)
  horizons = {**CHECK_HORIZON, **(check_horizon or {})}
  check_options = lambda m: dict(n=check_n, seed=seed, horizon=horizons[m])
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
