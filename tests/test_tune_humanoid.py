"""Gain tuning on the MJX humanoid: `tune.make_loss("humanoid")`.

The loss runs the full controller (trigger, step QPs replanned in the swing,
trajectory, PI law with the DOB) on the humanoid plant over the
differentiable MJX configuration, float32, on short horizons. Checked here:
the loss is a finite scalar; its forward-mode gradient (`tune.loss_and_grad`,
what `fit` uses) points where central differences of the loss do; nothing
goes NaN when a rollout falls; `run` writes its files and hands the check
what it should; bad input fails clearly.

Compiled programs are shared: every humanoid problem here has B = 2 pushes
over `HORIZON`, so the loss (`tune.simulate`) and its derivatives
(`tune.loss_and_grad`) compile once each. Reverse mode is checked against forward mode
and central differences on the reduced-order model (tests/test_tune.py): on the
humanoid its program takes minutes to compile.
"""

import importlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from dcmjax import controller, tune

# The humanoid's loss, its forward-mode derivatives and its check each compile for
# minutes on a 2-core CPU: those tests run with `pytest -m slow` (README, Tests).
SLOW = pytest.mark.slow

HORIZON = 0.3  # s: 38 control steps of 8 ms
# Held without a step (magnitude N, direction deg, onset s, duration s): the loss
# is smooth in the gains here (no trigger, no QP, no fall).
STANDING = [(40.0, 0.0, 0.0, 0.25), (40.0, 90.0, 0.05, 0.2)]
# 2000 N for 0.1 s throws the DCM a metre out within 0.15 s: a fall, beside a
# standing push.
FALLING = [(2000.0, 0.0, 0.0, 0.1), (40.0, 0.0, 0.0, 0.25)]
# Central differences in θ = ln p, steps of 2 %: the float32 closed loop carries
# noise of ~1e-5 of the loss (tests/test_humanoid_grad.py), far below these.
LOG_STEP = 0.02


@pytest.fixture(scope="module")
def standing():
  loss, params0 = tune.make_loss("humanoid", scenarios=STANDING, horizon=HORIZON)
  problem = loss.args[0]
  space = tune.search_space(params0, "humanoid")
  return loss, params0, problem, space


@pytest.fixture(scope="module")
def at_paper(standing):
  _, params0, problem, space = standing
  value, grad, terms, outcome = tune.loss_and_grad(problem, params0, space.free)
  return float(value), np.asarray(ravel_pytree(grad)[0], float), terms, outcome


@SLOW
def test_the_loss_is_a_finite_scalar_on_the_paper_gains(standing, at_paper):
  loss, params0, problem, space = standing
  assert problem.model == "humanoid" and problem.replan and problem.size == 2
  assert problem.dtype == jnp.float32
  assert problem.plant.env.differentiable  # the one-iteration solver
  value = loss(params0)
  assert np.shape(value) == () and value.dtype == jnp.float32
  assert np.isfinite(float(value)) and float(value) > 0
  assert float(loss(params0)) == float(value)  # pure
  # The derivatives' program computes the same loss, to float32 rounding: the two
  # programs fuse differently, and over the MJX rollout that is up to about 1e-4.
  np.testing.assert_allclose(at_paper[0], float(value), rtol=3e-4)
  outcome = at_paper[3]
  assert np.all(np.asarray(outcome.steps) == 0)  # standing: no step, no fall
  assert not np.any(np.isfinite(np.asarray(outcome.fall_time)))
  # The z entries are tuned on the humanoid (its CoM height moves).
  assert "gains.k_xi[2]" in space.names and len(space.names) == 23


@SLOW
def test_forward_gradient_agrees_with_central_differences(standing, at_paper):
  """In θ = ln p: dL/dθ = p·dL/dp against (L(p e^δ) − L(p e^−δ))/2δ, every entry."""
  loss, params0, _, space = standing
  _, grad, _, _ = at_paper
  flat, unravel = ravel_pytree(params0)
  flat = np.asarray(flat, float)
  g = (flat * grad)[space.free]
  at = lambda x: float(loss(unravel(jnp.asarray(x, jnp.float32))))
  cd = []
  for i in np.flatnonzero(space.free):
    up, down = flat.copy(), flat.copy()
    up[i] *= np.exp(LOG_STEP)
    down[i] *= np.exp(-LOG_STEP)
    cd.append((at(up) - at(down)) / (2 * LOG_STEP))
  cd = np.array(cd)
  assert np.all(np.isfinite(g))
  cosine = g @ cd / (np.linalg.norm(g) * np.linalg.norm(cd))
  order = np.argsort(-np.abs(g))[:6]
  print(f"\ncosine {cosine:.5f}; " + ", ".join(
      f"{space.names[i]} {g[i]:.4g} (cd {cd[i]:.4g})" for i in order))
  assert cosine >= 0.99
  # The largest entries one by one, and the directional derivative along g.
  np.testing.assert_allclose(g[order[:3]], cd[order[:3]], rtol=0.05)
  theta = np.log(flat[space.free])
  u = g / np.linalg.norm(g)
  along = lambda s: at(np.asarray(ravel_pytree(space.params(theta + s * u))[0]))
  directional = (along(LOG_STEP) - along(-LOG_STEP)) / (2 * LOG_STEP)
  np.testing.assert_allclose(directional, np.linalg.norm(g), rtol=0.03)
  # Standing, the trigger margin and the step QP's weights do not reach the loss.
  for name in ("trigger_margin", "Q[0]", "R[0]", "C[0]"):
    assert g[space.names.index(name)] == 0.0, name


@SLOW
def test_a_baseline_runs_on_the_humanoid(standing):
  """`baseline` (CMA-ES, random search) evaluates the humanoid's loss (the forward program
  of the loss test above): its first point is the paper's gains."""
  loss, params0, problem, space = standing
  best, hist = tune.baseline("random", problem, space, 1)
  assert hist.rollouts.tolist() == [problem.size]
  np.testing.assert_allclose(hist.loss[0], float(loss(params0)), rtol=1e-6)


@SLOW
def test_no_nan_where_a_rollout_falls(standing):
  _, params0, problem, space = standing
  falling = tune.make_problem("humanoid", FALLING, horizon=HORIZON)
  value, grad, terms, outcome = tune.loss_and_grad(falling, params0, space.free)
  fall_time = np.asarray(outcome.fall_time)
  assert np.isfinite(fall_time[0]) and not np.isfinite(fall_time[1])
  assert np.isfinite(float(value))
  for name, t in zip(terms._fields, terms):
    assert np.all(np.isfinite(np.asarray(t))), name
  flat = np.asarray(ravel_pytree(grad)[0], float)
  assert np.all(np.isfinite(flat)) and np.count_nonzero(flat) >= 10
  # The fall dominates: its capture margin is far above the standing push's.
  assert float(terms.capture[0]) > 1e3 * float(terms.capture[1])


@SLOW
def test_run_writes_gains_results_and_the_check(tmp_path, standing, monkeypatch):
  """`run` on the humanoid: the fit (the programs above), its files, and what it hands the
  check and writes of it. A stand-in takes the check's place (`tune.check`): its rollouts
  on the humanoid's own solver are a program of their own, a minute to compile on 2 cores.
  The real check runs in tests/test_tune.py on the reduced-order model, and rollouts with
  their record on the humanoid in the experiments (tests/test_humanoid_step.py)."""
  run_module = importlib.import_module("dcmjax.tune.run")  # `tune.run` is the function
  calls = []

  def check(candidates, model, **options):
    calls.append((candidates, model, options))
    pushes = tune.heldout_map(options["seed"], options["directions"], options["magnitudes"])
    out = {"model": model, "horizon_s": float(options["horizon"]),
           "heldout_map": {"directions": options["directions"],
                           "magnitudes_N": [float(m) for m in options["magnitudes"]],
                           "onsets_s": pushes[:, 2].tolist(),
                           "durations_s": pushes[:, 3].tolist()}}
    for k, name in enumerate(candidates):
      out[name] = {"recovered": 0.5, "rms_dcm_error_m": 0.01 * (k + 1), "falls": k,
                   "pushes": len(pushes), "fall_reasons": {}, "wall_s": 0.0}
    return out

  monkeypatch.setattr(run_module, "check", check)
  out = str(tmp_path / "tune")
  # x64 is on (conftest): the humanoid's parts run in float32 all the same.
  result = tune.run("humanoid", out, steps=1, n=2, horizon=HORIZON, progress=False,
                    directions=2, magnitudes=(50.0,), check_horizon={"humanoid": 0.5})
  for name in ("gains.json", "result.json", "loss.png"):
    assert os.path.getsize(os.path.join(out, name)) > 0, name
  with open(os.path.join(out, "result.json")) as f:
    saved = json.load(f)
  for key in ("train_initial", "train_final", "heldout_initial", "heldout_final", "rollouts",
              "wall_s"):
    assert np.isfinite(saved[key]), key
  # θ0, the 6-point trigger-margin scan and 1 step: 8 batches of 2.
  assert saved["rollouts"] == 16 and saved["train_final"] <= saved["train_initial"]
  params = tune.load_gains(os.path.join(out, "gains.json"), controller.default_params())
  # One check, on the humanoid (the humanoid's programs compile one at a time): the
  # paper's gains and the tuned ones, on the map and horizon asked for.
  ((candidates, model, options),) = calls
  assert model == "humanoid" and list(candidates) == ["paper", "tuned"]
  assert options == dict(seed=0, directions=2, magnitudes=(50.0,), horizon=0.5)
  jax.tree.map(np.testing.assert_array_equal, candidates["paper"], controller.default_params())
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6), candidates["tuned"],
               params)
  check = saved["check"]["humanoid"]
  assert check["horizon_s"] == 0.5 and check["heldout_map"]["directions"] == 2
  assert np.isfinite(check["check_s"])
  assert saved["heldout_map"]["horizon_s"] == 0.5
  for k, name in enumerate(("paper", "tuned")):
    assert saved["heldout_map"][name] == {"recovered": 0.5, "rms_dcm_error_m": 0.01 * (k + 1),
                                          "falls": k}
  assert "gains.k_xi[2]" in saved["search_space"]
  with open(os.path.join(out, "gains.json")) as f:
    gains = json.load(f)
  np.testing.assert_allclose(params.gains.k_xi, gains["gains"]["k_xi"], rtol=1e-6)
  assert result["model"] == "humanoid"


def test_bad_input():
  with pytest.raises(ValueError, match="unknown parameter 'k_p'"):
    tune.as_gains({"k_p": 1.0})
  with pytest.raises(ValueError, match=r"gains\.k_xi: contains NaN"):
    tune.as_gains({"gains": {"k_xi": [2.0, float("nan"), 7.5]}})
  paper = tune.paper_gains()
  bad = paper._replace(dob=paper.dob._replace(cutoff=jnp.asarray(jnp.inf)))
  with pytest.raises(ValueError, match=r"dob\.cutoff: contains NaN or inf"):
    tune.as_gains(bad)
  with pytest.raises(ValueError, match=r"dob\.cutoff: the initial value is not finite"):
    tune.search_space(bad, "humanoid")
  with pytest.raises(ValueError, match="dtype: not a key of the humanoid plant"):
    tune.make_problem("humanoid", STANDING, horizon=HORIZON, plant_config={"dtype": "float64"})
  with pytest.raises(ValueError, match="ldot_noise: not a key of the humanoid plant"):
    tune.make_problem("humanoid", STANDING, horizon=HORIZON, plant_config={"ldot_noise": 1.0})
  with pytest.raises(ValueError, match="horizon"):
    tune.make_problem("humanoid", STANDING, horizon=0.001)
  with pytest.raises(ValueError, match="empty"):
    tune.make_problem("humanoid", np.zeros((0, 4)))
  with pytest.raises(ValueError, match="candidates"):
    tune.check({"paper": tune.paper_gains()}, "humanoid")
  with pytest.raises(ValueError, match="model"):
    tune.check({"paper": controller.default_params()}, "thor")
  with pytest.raises(ValueError, match="check_on"):
    tune.run("humanoid", "unused", check_on=("thor",))
  with pytest.raises(ValueError, match="magnitudes"):
    tune.run("humanoid", "unused", magnitudes=(100.0, float("nan")))
  with pytest.raises(ValueError, match="directions"):
    tune.check({"paper": controller.default_params()}, "lip", directions=0)
  with pytest.raises(ValueError, match="magnitudes"):
    tune.heldout_map(magnitudes=())


@SLOW
def test_bad_loss_input(standing):
  loss, params0, _, _ = standing
  with pytest.raises(ValueError, match="unknown parameter 'k_p'"):
    loss({"k_p": 1.0})
  bad = params0._replace(gains=params0.gains._replace(k_xi=jnp.array([2.0, jnp.nan, 7.5])))
  with pytest.raises(ValueError, match=r"gains\.k_xi: contains NaN"):
    loss(bad)
  with pytest.raises(ValueError, match=r"Q: expected shape"):
    loss(params0._replace(Q=jnp.ones(3)))
