"""Gain tuning: the loss's gradients against central differences, no NaN through
falls, the loop against `rollout.rollout`, the optimisers, `run`'s files and bad input."""

import importlib.util
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from dcmjax import controller, rollout, tracking, tune

F64 = jnp.float64
# The CMA-ES baseline's tests need evosax, an extra of its own (pyproject.toml).
NEEDS_EVOSAX = pytest.mark.skipif(importlib.util.find_spec("evosax") is None,
                                  reason='needs evosax: pip install ".[test,baselines]"')
# Pushes (magnitude N, direction deg, onset s, duration s) over a 2 s horizon:
# held without a step, one reactive step, a hard push that falls.
PUSHES = [(60.0, 30.0, 0.1, 0.2), (170.0, 10.0, 0.1, 0.25), (600.0, 200.0, 0.1, 0.3)]
HELD, STEPS, FALLS = range(3)
MAP = (6, (150.0, 250.0, 350.0))  # a small held-out map: directions, magnitudes (N)


@pytest.fixture(scope="module")
def problem64():
  return tune.make_problem("lip", PUSHES, horizon=2.0, plant_config={"dtype": "float64"})


def _events(outcome):
  """The discrete events of each rollout: steps, their feet and times, the fall."""
  return {name: np.asarray(getattr(outcome, name)) for name in
          ("steps", "step_foot", "step_time", "fall_time", "reason")}


def test_smoothed_deadband_is_odd_smooth_and_tends_to_the_hard_one():
  x = jnp.linspace(-30.0, 30.0, 601, dtype=F64)
  hard = tracking.DOBParams(jnp.asarray(5.0, F64), jnp.full(3, 4.0, F64), jnp.ones(3, F64))
  est = lambda p, x: tracking.dob_estimate(p, tracking.DOBState(jnp.stack([x] * 3)))[0]
  h = jax.vmap(lambda v: est(hard, v))(x)
  np.testing.assert_allclose(h, np.sign(x) * np.maximum(np.abs(x) - 4.0, 0.0))  # default: hard
  for s in (1.0, 0.1, 0.01):
    soft = hard._replace(smoothing=jnp.asarray(s, F64))
    y = jax.vmap(lambda v: est(soft, v))(x)
    bound = s * (np.exp(-np.abs(np.abs(x) - 4.0) / s) + np.exp(-(np.abs(x) + 4.0) / s))
    assert np.all(np.abs(y - h) <= bound + 1e-12)
    np.testing.assert_allclose(y, -y[::-1], atol=1e-12)  # odd
    slope = jax.vmap(jax.grad(lambda v: est(soft, v)))(x)
    assert np.all(np.isfinite(slope)) and np.all((slope >= 0) & (slope <= 1))
  # The deadband's derivative is smooth: −1 far above it, near 0 inside it.
  soft = hard._replace(smoothing=jnp.asarray(1.0, F64))
  d_db = jax.grad(lambda db: est(soft._replace(deadband=jnp.full(3, db)), jnp.asarray(20.0)))
  np.testing.assert_allclose(d_db(4.0), -1.0, atol=1e-6)


def test_the_loop_matches_rollout(problem64):
  """The loss's loop (all QPs under one lax.cond) gives rollout.rollout's outcome."""
  terms, out = tune.simulate(problem64, problem64.base)
  ref, _ = rollout.rollout(problem64.plant, problem64.base, problem64.scenarios, 2.0,
                           keys=problem64.keys)
  for name, a, b in zip(out._fields, out, ref):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-9, err_msg=name)
  events = _events(out)
  assert events["steps"][HELD] == 0 and events["steps"][STEPS] >= 1
  assert not np.isfinite(events["fall_time"][STEPS])
  assert np.isfinite(events["fall_time"][FALLS])  # the hard push falls
  for name, t in zip(terms._fields, terms):
    assert np.all(np.isfinite(np.asarray(t))), name
  assert float(terms.step[HELD]) == 0.0 and float(terms.step[STEPS]) > 0.01
  # The capture margin: about 0 where the robot ends within P ⊕ B, the DCM's distance
  # beyond it (frozen at the fall) where it falls.
  assert float(terms.capture[HELD]) < 1e-3 and float(terms.capture[FALLS]) > 0.5


def test_gradient_matches_central_differences(problem64):
  """Every entry of the tuned pytree, float64, relative error ≤ 1e-4: forward mode
  (`tune.loss_and_grad`, what `fit` uses; reverse mode in the slow test below).

  The loss is piecewise smooth: the trigger's control step, the QP's stance foot
  and the fall's control step are piecewise constant in the gains, and a
  difference across such a jump would measure the jump. A relative step of 1e-4
  shifts these scenarios' trigger and fall times by far less than the 5 ms
  control step, so no event flips (checked below: the events at p ± h are those
  at p). It is large enough that rounding (~1e-16·L/h) stays below 1e-6 of the
  smallest derivative here, and small enough that the truncation error (~h²) is
  negligible; steps of 1e-3 to 1e-5 agree as well, 1e-7 is rounding noise. Zero
  derivatives (the trigger margin enters only a comparison; the z entries, as
  the CoM height is constant; the integral limit, as no integral reaches it
  here) are zero in both.
  """
  params0 = tune.from_controller(problem64.base)
  flat, unravel = ravel_pytree(params0)
  names = [f"{n}[{i}]" for n, leaf in zip(tune.names(params0), jax.tree.leaves(params0))
           for i in range(max(1, np.size(leaf)))]
  _, forward, _, _ = tune.loss_and_grad(problem64, params0)
  grad = np.asarray(ravel_pytree(forward)[0])
  assert np.all(np.isfinite(grad)), dict(zip(names, grad))  # through the fall too
  base = _events(tune.evaluate(problem64, params0)[1])
  rel = 1e-4
  fd = np.zeros_like(grad)
  for i in range(flat.size):
    h = rel * float(flat[i])
    values = []
    for sign in (1.0, -1.0):
      terms, out = tune.evaluate(problem64, unravel(flat.at[i].add(sign * h)))
      for key, ev in _events(out).items():
        np.testing.assert_array_equal(ev, base[key], err_msg=f"{names[i]}: {key} flipped")
      values.append(float(tune.total(problem64.weights, terms)))
    fd[i] = (values[0] - values[1]) / (2 * h)
  print("\n" + "\n".join(f"{n:24s} grad {g: .8e}  fd {f: .8e}" for n, g, f in
                          zip(names, grad, fd)))
  np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-15)
  assert np.count_nonzero(grad) >= 12  # the PI, DOB and QP entries all reach the loss
  for n, g in zip(names, grad):
    if n.startswith("trigger_margin") or n.endswith("[2]"):
      assert g == 0.0, n


def test_the_loss_is_a_pure_scalar_function_of_the_natural_gains():
  # The problem of the fit test below (one compiled program for both).
  loss, params0 = tune.make_loss("lip", scenarios=PUSHES, horizon=1.0)
  paper = controller.default_params()
  assert isinstance(params0, tune.Gains)
  np.testing.assert_array_equal(params0.gains.k_xi, paper.gains.k_xi)
  np.testing.assert_array_equal(params0.R, paper.R)
  value = loss(params0)
  assert np.shape(value) == () and np.isfinite(float(value)) and float(value) > 0
  assert float(loss(params0)) == float(value)  # pure: the same value again
  # A dict by name works as well, and changes only what it names.
  assert float(loss(tune.gains_dict(params0))) == float(value)
  softer = params0._replace(gains=params0.gains._replace(k_xi=params0.gains.k_xi * 0.5))
  assert float(loss(softer)) != float(value)


def test_unknown_model():
  # The humanoid's loss: tests/test_tune_humanoid.py.
  with pytest.raises(ValueError, match="model"):
    tune.make_loss("thor")


def _quadratic():
  """The box [-1, 1]⁶ and an ill-conditioned quadratic with its minimum inside."""
  target = np.linspace(-0.5, 0.6, 6)
  return -np.ones(6), np.ones(6), target, lambda x: float(
      np.sum((np.arange(1, 7) * (x - target)) ** 2))


@NEEDS_EVOSAX
def test_cma_es_on_a_quadratic():
  """evosax's CMA-ES through `cma_es` (the box scaling, the penalty, the budget) finds the
  minimum of an ill-conditioned quadratic."""
  lo, hi, target, f = _quadratic()
  theta, losses, _, points = tune.cma_es(f, lo, hi, np.zeros(6), 601, seed=1)
  assert len(losses) == len(points) == 601 and losses[0] == f(np.zeros(6))
  assert min(losses) < 1e-4
  np.testing.assert_allclose(theta, target, atol=0.01)
  assert np.all(np.asarray(points) >= lo) and np.all(np.asarray(points) <= hi)
  # A minimum on the box's face: the penalty keeps the candidates evaluated inside.
  edge = lambda x: float(np.sum((x - 1.5) ** 2))
  theta, losses, _, _ = tune.cma_es(edge, lo, hi, np.zeros(6), 300, seed=2)
  np.testing.assert_allclose(theta, hi, atol=0.02)


def test_random_search_keeps_its_first_point():
  lo, hi, _, f = _quadratic()
  theta, losses, _, _ = tune.random_search(f, lo, hi, np.zeros(6), 200, seed=1)
  assert losses[0] == f(np.zeros(6)) and min(losses) < losses[0]


@pytest.mark.slow
def test_reverse_mode_matches_forward_mode(problem64):
  """`jax.grad` of the loss (reverse mode, its own program of minutes) against forward mode."""
  params0 = tune.from_controller(problem64.base)
  flat, unravel = ravel_pytree(params0)
  value, grad = jax.value_and_grad(lambda x: tune.objective(problem64, unravel(x)))(flat)
  assert np.all(np.isfinite(np.asarray(grad)))
  forward_value, forward, _, _ = tune.loss_and_grad(problem64, params0)
  np.testing.assert_allclose(float(forward_value), float(value), rtol=1e-12)
  np.testing.assert_allclose(np.asarray(ravel_pytree(forward)[0]), grad, rtol=1e-9, atol=1e-15)


def test_fit_lowers_the_loss_and_keeps_the_bounds():
  """The float32 problem `run` makes below (one derivatives' program for both)."""
  problem = tune.make_problem("lip", PUSHES, horizon=1.0)
  params0 = tune.from_controller(problem.base)
  space = tune.search_space(params0)
  tuned, hist = tune.fit(problem, params0, steps=4, learning_rate=0.1, space=space)
  assert hist.rollouts.tolist()[:2] == [3, 6]
  assert hist.best[-1] < hist.loss[0]
  theta = np.log(np.asarray(ravel_pytree(tuned)[0], float))[space.free]
  assert np.all(theta >= space.lo - 1e-6) and np.all(theta <= space.hi + 1e-6)
  # The z entries are not tuned on the reduced-order model.
  np.testing.assert_array_equal(tuned.gains.k_xi[2], params0.gains.k_xi[2])


RUN = dict(steps=2, n=3, horizon=1.0, directions=MAP[0], magnitudes=MAP[1], progress=False)


def test_run_writes_gains_and_results(tmp_path):
  out = str(tmp_path / "tune")
  # The held-out map of the ranking test below and of the cross-check: one program.
  tune.run("lip", out, **RUN)
  for name in ("gains.json", "result.json", "loss.png"):
    assert os.path.getsize(os.path.join(out, name)) > 0, name
  with open(os.path.join(out, "result.json")) as f:
    saved = json.load(f)
  for key in ("train_initial", "train_final", "heldout_initial", "heldout_final", "rollouts",
              "wall_s"):
    assert np.isfinite(saved[key]), key
  # θ0, the 6-point trigger-margin scan and 2 steps: 9 batches of 3.
  assert saved["rollouts"] == 27 and saved["train_final"] <= saved["train_initial"]
  held = saved["heldout_map"]
  assert held["directions"] == 6 and held["magnitudes_N"] == list(MAP[1])
  assert len(held["onsets_s"]) == len(held["durations_s"]) == 18
  for name in ("paper", "tuned"):
    assert set(held[name]) == {"recovered", "rms_dcm_error_m", "falls"}
    # Some pushes are recovered, some fall, none does both.
    recovered, falls = round(18 * held[name]["recovered"]), held[name]["falls"]
    assert 0 < recovered < 18 and 0 < falls <= 18 - recovered
  with open(os.path.join(out, "gains.json")) as f:
    gains = json.load(f)
  assert set(gains) == {"gains", "dob", "Q", "R", "C", "trigger_margin"}
  assert len(gains["gains"]["k_xi"]) == 3 and gains["dob"]["smoothing"] == 1.0
  params = tune.load_gains(os.path.join(out, "gains.json"), controller.default_params())
  assert isinstance(params, controller.ControllerParams)
  np.testing.assert_allclose(params.gains.k_xi, gains["gains"]["k_xi"], rtol=1e-6)
  np.testing.assert_allclose(params.R, gains["R"], rtol=1e-6)
  assert float(params.dob.smoothing) == 1.0


@NEEDS_EVOSAX
def test_run_compares_the_gradient_with_cma_es_and_random_search(tmp_path):
  out = str(tmp_path / "tune")
  tune.run("lip", out, baselines=True, evaluations=9, seeds=(0, 1), **RUN)
  assert os.path.getsize(os.path.join(out, "compare.png")) > 0
  with open(os.path.join(out, "result.json")) as f:
    c = json.load(f)["comparison"]
  assert c["target"] == "CMA-ES's best held-out value" and c["seeds"] == [0, 1]
  for key in ("gradient", "cmaes", "random"):
    assert len(c[f"{key}_rollouts_to_target"]) == 2
  # CMA-ES reaches its own best, within its budget of 9 evaluations of 3 rollouts.
  assert all(3 <= r <= 27 for r in c["cmaes_rollouts_to_target"])
  assert c["budget_rollouts"] == 27


def test_cli_registers_tune():
  import argparse
  parser = argparse.ArgumentParser()
  tune.add_parser(parser.add_subparsers(dest="command"))
  args = parser.parse_args(["tune", "--model", "lip", "--out", "x", "--steps", "3",
                            "--seed", "2"])
  assert (args.model, args.out, args.steps, args.seed) == ("lip", "x", 3, 2)


def _write(tmp_path, text):
  path = tmp_path / "gains.json"
  path.write_text(text)
  return str(path)


def test_load_gains_bad_files(tmp_path):
  params = controller.default_params()
  with pytest.raises(ValueError, match="cannot read"):
    tune.load_gains(str(tmp_path / "missing.json"), params)
  with pytest.raises(ValueError, match="cannot read"):
    tune.load_gains(_write(tmp_path, "{not json"), params)
  with pytest.raises(ValueError, match="JSON object"):
    tune.load_gains(_write(tmp_path, "[1, 2]"), params)
  with pytest.raises(ValueError, match="unknown parameter 'k_p'"):
    tune.load_gains(_write(tmp_path, '{"k_p": 1.0}'), params)
  with pytest.raises(ValueError, match="unknown parameter 'gains.k_xy'"):
    tune.load_gains(_write(tmp_path, '{"gains": {"k_xy": [1, 2, 3]}}'), params)
  with pytest.raises(ValueError, match=r"gains\.k_xi: contains NaN"):
    tune.load_gains(_write(tmp_path, '{"gains": {"k_xi": [1, NaN, 3]}}'), params)
  with pytest.raises(ValueError, match="trigger_margin: contains NaN or inf"):
    tune.load_gains(_write(tmp_path, '{"trigger_margin": Infinity}'), params)
  with pytest.raises(ValueError, match=r"Q: expected shape \(2,\)"):
    tune.load_gains(_write(tmp_path, '{"Q": [1, 2, 3]}'), params)
  with pytest.raises(ValueError, match="R: expected numbers"):
    tune.load_gains(_write(tmp_path, '{"R": "big"}'), params)
  with pytest.raises(ValueError, match="C: must be ≥ 0"):
    tune.load_gains(_write(tmp_path, '{"C": [-1, 0.1]}'), params)
  # A partial file changes only what it names.
  loaded = tune.load_gains(_write(tmp_path, '{"dob": {"cutoff": 8}}'), params)
  assert float(loaded.dob.cutoff) == 8.0
  np.testing.assert_array_equal(loaded.dob.deadband, params.dob.deadband)


def test_bad_tuning_input():
  with pytest.raises(ValueError, match="empty"):
    tune.make_problem("lip", np.zeros((0, 4)))
  with pytest.raises(ValueError, match="empty"):
    tune.make_problem("lip", n=0)
  problem = tune.make_problem("lip", PUSHES[:1], horizon=0.5)
  loss, params0 = tune.make_loss("lip", scenarios=PUSHES[:1], horizon=0.5)
  bad = params0._replace(gains=params0.gains._replace(k_xi=jnp.array([2.0, jnp.nan, 7.5])))
  with pytest.raises(ValueError, match=r"gains\.k_xi: contains NaN"):
    tune.fit(problem, bad, steps=1)
  with pytest.raises(ValueError, match=r"gains\.k_xi: contains NaN"):
    loss(bad)
  with pytest.raises(ValueError, match=r"gains\.k_xi\[1\]: the initial value is not finite"):
    tune.search_space(bad)
  with pytest.raises(ValueError, match="unknown parameter 'k_p'"):
    loss({"k_p": 1.0})
  with pytest.raises(ValueError, match=r"Q: expected shape"):
    loss(params0._replace(Q=jnp.ones(3)))
  with pytest.raises(ValueError, match="steps"):
    tune.fit(problem, params0, steps=0)


@pytest.mark.slow
def test_the_loss_ranks_gains_as_the_held_out_map_does():
  """Spearman's ρ between −loss on the training pushes and the share of the held-out map
  recovered, over gain sets scattered about the paper's (a small map here; the docs give
  the full one's). Marked slow: its two programs compile for most of a minute."""
  r = tune.surrogate_ranking("lip", samples=10, directions=MAP[0], magnitudes=MAP[1])
  assert len(r["recovered"]) == 10 and len(set(r["recovered"])) >= 4
  print(r["spearman_loss"], r["spearman_capture"], r["recovered"])
  assert r["spearman_capture"] >= 0.8 and r["spearman_loss"] >= 0.8  # 0.97 both, here
  assert tune.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
  assert tune.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
  with pytest.raises(ValueError, match="samples"):
    tune.surrogate_ranking("lip", samples=2)


def test_baselines_without_evosax_say_how_to_install_it(monkeypatch, tmp_path):
  """Before any rollout: one line naming the extra."""
  import sys
  monkeypatch.setitem(sys.modules, "evosax.algorithms", None)  # the import fails
  with pytest.raises(ImportError, match=r'pip install "dcmjax\[baselines\]"'):
    tune.run("lip", str(tmp_path / "t"), baselines=True)
  from dcmjax import cli
  assert cli.main(["tune", "--baselines", "--out", str(tmp_path / "t")]) == 2
  assert not (tmp_path / "t").exists()


def test_the_held_out_map_is_drawn_apart_from_training():
  pushes = tune.heldout_map(seed=0)
  assert pushes.shape == (24 * 16, 4)
  np.testing.assert_allclose(np.unique(pushes[:, 0]), np.linspace(25.0, 400.0, 16))
  np.testing.assert_allclose(np.unique(pushes[:, 1]), np.arange(24) * 15.0)
  d = tune.PushDistribution()
  assert np.all((pushes[:, 2] >= d.onset[0]) & (pushes[:, 2] <= d.onset[1]))
  assert np.all((pushes[:, 3] >= d.duration[0]) & (pushes[:, 3] <= d.duration[1]))
  for stream in (0, 1):  # neither the training pushes nor the held-out loss's
    other = tune.sample_pushes(len(pushes), 0, stream)
    assert not np.any(np.isin(pushes[:, 2:], other[:, 2:]))
  np.testing.assert_array_equal(tune.heldout_map(seed=0), pushes)  # seeded


def test_bad_comparison_input(tmp_path):
  with pytest.raises(ValueError, match="evaluations: must be an integer ≥ 8"):
    tune.run("lip", str(tmp_path / "t"), baselines=True, evaluations=5)
  with pytest.raises(ValueError, match="seeds"):
    tune.run("lip", str(tmp_path / "t"), baselines=True, seeds=())
  assert not (tmp_path / "t").exists()


def test_check_a_gains_file_on_the_other_plant(tmp_path):
  """The cross-check: a gains.json checked on the reduced-order model beside the paper's
  gains. On the humanoid the tests do not run `check`: its rollouts there, with their
  record, are those of the experiments (tests/test_humanoid_step.py)."""
  path = tmp_path / "gains.json"
  path.write_text(json.dumps({"gains": {"k_xi": [3.0, 3.0, 7.5]}, "dob": {"smoothing": 1.0}}))
  result = tune.check_gains_file(str(path), "lip", directions=MAP[0], magnitudes=MAP[1])
  assert set(result) >= {"paper", "gains", "model", "horizon_s", "heldout_map"}
  for name in ("paper", "gains"):
    assert 0.0 <= result[name]["recovered"] <= 1.0
    assert np.isfinite(result[name]["rms_dcm_error_m"])
  assert result["paper"]["rms_dcm_error_m"] != result["gains"]["rms_dcm_error_m"]
  (tmp_path / "bad.json").write_text('{"gains": {"k_xi": [1, NaN, 3]}}')
  with pytest.raises(ValueError, match=r"gains\.k_xi: contains NaN"):
    tune.check_gains_file(str(tmp_path / "bad.json"), "humanoid")
