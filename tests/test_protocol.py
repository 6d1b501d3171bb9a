"""The IHMC-style push protocol and pushes in N·s and m/s: the pushes against the simulated
step, the units against the plant's dynamics, the interval against its definition, bad
input."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from dcmjax import cli, protocol, rollout
from dcmjax.types import Command, quiet_stance
from envs import push

LIP = protocol.ProtocolConfig(model="lip", trials=4, replan=True, horizon=4.0)


@pytest.fixture(scope="module")
def lip_trials():
  """The protocol's trials on the reduced-order model and their outcome, as `run` rolls
  them out (one compiled program for both)."""
  t = protocol.trials(LIP)
  outcome, _ = rollout.rollout(t.plant, t.params, t.scenarios, LIP.horizon,
                               max_steps=LIP.max_steps, replan=LIP.replan)
  return t, jax.tree.map(np.asarray, outcome)


def test_each_push_lies_within_the_swing_of_the_step_it_hits(lip_trials):
  """The swing time the protocol reads off the controller's first step is the one the
  rollout takes, and every push starts after lift-off and ends before heel strike, lasting
  `push_share` of it, with the force that gives the CoM its Δv."""
  t, outcome = lip_trials
  lift, strike = outcome.step_lift[:, 0], outcome.step_time[:, 0]
  assert np.all(outcome.steps >= 1) and np.all(outcome.step_foot[:, 0] == 1)  # left swings
  np.testing.assert_allclose(strike - lift, t.swing, atol=1e-6)
  onset = np.asarray(t.scenarios.push.onset[:, 0])
  duration = np.asarray(t.scenarios.push.duration[:, 0])
  np.testing.assert_allclose(duration, LIP.push_share * t.swing, rtol=1e-6)
  assert np.all(onset >= lift - 1e-6) and np.all(onset + duration <= strike + 1e-6)
  assert np.ptp(onset) > 0.02  # random phases
  force = np.asarray(t.scenarios.push.magnitude[:, 0]).reshape(len(t.names), LIP.trials)
  mass = float(t.plant.robot.mass)
  for k, name in enumerate(t.names):
    np.testing.assert_allclose(force[k] * duration[0] / mass, LIP.pushes[name], rtol=1e-6)
  direction = np.asarray(t.scenarios.push.direction[:, 0]).reshape(len(t.names), -1)[:, 0]
  np.testing.assert_allclose(np.sin(direction), [0, 0, 1, -1], atol=1e-6)  # outward: +y


def test_the_summary_counts_the_rollouts_outcomes(lip_trials, tmp_path):
  t, outcome = lip_trials
  summary = protocol.run(LIP, str(tmp_path))
  recovered = outcome.recovered.reshape(len(t.names), LIP.trials).sum(1)
  assert [summary["directions"][n]["recovered"] for n in t.names] == recovered.tolist()
  saved = json.loads((tmp_path / "summary.json").read_text())
  assert saved["swing_time"] == pytest.approx(t.swing) and saved["config"]["trials"] == 4
  assert "| outward | 0.5 |" in protocol.table(summary)


def test_a_velocity_change_push_changes_the_com_velocity_by_it():
  """m/s: on the reduced-order plant with the CMP moved to the CoM each control step (no
  gravity torque but within a step, O(ω² v dt τ / 2); a box that allows it), the push
  alone moves the CoM: its velocity changes by Δv."""
  dv, duration, direction = 0.6, 0.4, 0.7
  plant = envs.make("lip", cmp_offset_max=(10.0, 10.0), dt=0.001, dtype="float64")
  mass = float(plant.robot.mass)
  force = push.to_force(dv, "m/s", duration, mass)
  state = plant.reset(jax.random.key(0), quiet_stance(
      push.push(force, direction, 0.0, duration), dtype=jnp.float64))
  def step(state):
    com = state.obs.com
    return plant.step(state, Command(com[:2], com[:2], com[2], jnp.array([True, True]),
                                     jnp.zeros(2), jnp.zeros(())))
  steps = int(round(duration / float(plant.robot.dt)))
  state = jax.jit(lambda s: jax.lax.fori_loop(0, steps, lambda _, s: step(s), s))(state)
  change = np.asarray(state.obs.com_vel[:2])
  np.testing.assert_allclose(change, dv * np.array([math.cos(direction), math.sin(direction)]),
                             rtol=2e-3)
  assert push.to_force(30.0, "N*s", 0.25, mass) == pytest.approx(120.0)
  with pytest.raises(ValueError, match="push_unit: expected one of N, N\\*s, m/s, got 'kg'"):
    push.to_force(1.0, "kg", 0.25, mass)


@pytest.mark.parametrize("successes, trials", [(0, 20), (10, 20), (19, 20), (50, 50), (3, 7)])
def test_wilson_interval_solves_its_defining_equation(successes, trials):
  """Each end p of the interval solves |p̂ − p| = z √(p(1 − p)/n) (found here by bisection),
  or is 0 or 1 where p̂ is."""
  z, p_hat = 1.96, successes / trials
  lo, hi = protocol.wilson(successes, trials)

  def root(a, b):  # f changes sign on [a, b]
    f = lambda p: (p_hat - p) ** 2 - z * z * p * (1 - p) / trials
    for _ in range(200):
      m = 0.5 * (a + b)
      a, b = (m, b) if (f(a) > 0) == (f(m) > 0) else (a, m)
    return 0.5 * (a + b)
  assert lo == pytest.approx(0.0 if successes == 0 else root(0.0, p_hat), abs=1e-9)
  assert hi == pytest.approx(1.0 if successes == trials else root(p_hat, 1.0), abs=1e-9)


@pytest.mark.parametrize("config, message", [
    ({"trials": 0}, "trials: expected an integer ≥ 1"),
    ({"push_share": 1.5}, "push_share: expected a number in (0, 1]"),
    ({"pushes": {"forward": -0.1, "backward": 0.6, "outward": 0.5, "inward": 0.3}},
     "pushes.forward: expected a Δv ≥ 0 m/s"),
    ({"pushes": {"forward": 0.6}}, "pushes: missing backward"),
    ({"model": "thor"}, "model: 'thor' is not one of"),
    ({"model": "lip", "backend": "warp"}, "backend: the lip plant has one physics"),
    ({"horizon": 0}, "horizon: must be a finite number > 0 s"),
    ({"seed": -1}, "seed: expected an integer ≥ 0"),
])
def test_bad_protocol_config_is_one_line_before_any_work(config, message, tmp_path, capsys,
                                                         monkeypatch):
  monkeypatch.setattr(protocol, "first_swing", lambda *a: pytest.fail("ran"))
  path = tmp_path / "c.json"
  path.write_text(json.dumps(config))
  assert cli.main(["protocol", "--config", str(path), "--out", str(tmp_path / "p")]) == 2
  err = capsys.readouterr().err
  assert message in err and err.count("\n") == 1, err
