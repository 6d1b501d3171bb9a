"""The step QP with the swing time a decision variable, against quadprog over a sweep of
swing times refined by Brent's method (tests/reference.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcmjax import step
from reference import (random_problem, random_timing_problem, solve_quadprog_timing,
                       timing_cost)

N_PROBLEMS = 1000
TIMING = ("swing_time_min", "swing_time_max", "timing_weight")
# One program per dtype and batch shape: every test here solves N_PROBLEMS 6-corner problems.
SOLVE = jax.jit(jax.vmap(step.solve))


def _stack(problems, dtype):
  return step.check_problem(step.StepProblem(**{
      k: jnp.asarray(np.stack([p[k] for p in problems]), dtype)
      for k in problems[0]}))


@pytest.fixture(scope="module")
def sweep():
  """N_PROBLEMS random timing problems, their quadprog references, and dcmjax's plans in
  float64 and float32 (one compile each)."""
  rng = np.random.default_rng(7)
  problems = [random_timing_problem(rng, 6) for _ in range(N_PROBLEMS)]
  refs = [solve_quadprog_timing(**p) for p in problems]
  plans = {dtype: {k: np.asarray(v) for k, v in SOLVE(_stack(problems, dtype))._asdict().items()}
           for dtype in (jnp.float64, jnp.float32)}
  return problems, refs, plans


def _total(p, t):
  """F(T) by quadprog at one swing time."""
  return timing_cost(t, p["timing_weight"], **{k: v for k, v in p.items() if k not in TIMING})


def test_timing_plans_match_the_quadprog_sweep_in_float64(sweep):
  """The same least cost F (to 1e-9 relative, 1e-13 absolute); where the least is sharp (F rises by 1e-7
  relative within 1e-4 s either side), the same swing time to 1e-6 s and footstep to
  1e-6 m."""
  problems, refs, plans = sweep
  plan = plans[jnp.float64]
  cost = np.array([r["cost"] for r in refs])
  np.testing.assert_array_less(np.abs(plan["cost"] - cost), 1e-9 * (cost + 1e-4))
  sharp = 0
  for i, (p, ref) in enumerate(zip(problems, refs)):
    t = ref["swing_time"]
    nearby = [_total(p, np.clip(t + s, p["swing_time_min"], p["swing_time_max"]))
              for s in (-1e-4, 1e-4)]
    moved = [x for x, s in zip(nearby, (-1e-4, 1e-4))
             if p["swing_time_min"] < t + s < p["swing_time_max"]]
    if moved and min(moved) > ref["cost"] * (1 + 1e-7) + 1e-12:
      sharp += 1
      assert abs(plan["swing_time"][i] - t) <= 1e-6, (i, plan["swing_time"][i], t)
      assert np.linalg.norm(plan["footstep"][i] - ref["footstep"]) <= 1e-6, i
  assert sharp > N_PROBLEMS // 4, sharp
  assert np.all((plan["swing_time"] >= [p["swing_time_min"] for p in problems]) &
                (plan["swing_time"] <= [p["swing_time_max"] for p in problems]))


def test_timing_plans_in_float32(sweep):
  """float32: the least cost to 1e-4 relative; where float32 resolves the same swing time
  (within 1e-5 s: F flat in T leaves it to the cost's rounding), the footstep within
  1e-4 m of float64's."""
  problems, refs, plans = sweep
  p32, p64 = plans[jnp.float32], plans[jnp.float64]
  cost = np.array([r["cost"] for r in refs])
  np.testing.assert_array_less(np.abs(p32["cost"] - cost), 1e-4 * (1.0 + cost))
  same_t = np.abs(p32["swing_time"] - p64["swing_time"]) < 1e-5
  assert same_t.mean() > 0.5, same_t.mean()
  error = np.linalg.norm(p32["footstep"] - p64["footstep"], axis=-1)[same_t]
  assert np.max(error) <= 1e-4, np.max(error)


def test_certificate_holds_for_the_chosen_swing_time(sweep):
  """The plan, its gap and `converged` are the fixed-T solve's at the chosen T (in both
  dtypes), and in float64 a converged plan's J is within its gap of quadprog's optimum at
  that T."""
  problems, _, plans = sweep
  for dtype in (jnp.float64, jnp.float32):
    plan = plans[dtype]
    stacked = _stack(problems, dtype)
    at_t = stacked._replace(swing_time=jnp.asarray(plan["swing_time"], dtype),
                            swing_time_min=None, swing_time_max=None, timing_weight=None)
    fixed = jax.jit(jax.vmap(step.solve, (0, None)), static_argnums=1)(
        at_t, step.TIMING_LINE_SEARCH)
    f64 = dtype == jnp.float64
    np.testing.assert_array_equal(plan["converged"], fixed.converged)
    np.testing.assert_allclose(plan["footstep"], fixed.footstep, rtol=0,
                               atol=1e-12 if f64 else 1e-5)
    # The gap is a bound with its rounding, computed in another program: in float32 the two
    # bounds differ by up to a fifth.
    np.testing.assert_allclose(plan["gap"], fixed.gap, rtol=1e-2 if f64 else 0.25,
                               atol=1e-15 if f64 else 1e-8)
    assert plan["converged"].mean() > 0.95
  plan = plans[jnp.float64]
  timing = np.array([p["timing_weight"] * (np.exp(p["omega"] * t) - np.exp(p["omega"] *
                     p["swing_time"])) ** 2 for p, t in zip(problems, plan["swing_time"])])
  for i in np.flatnonzero(plan["converged"])[:300]:
    best = _total(problems[i], float(plan["swing_time"][i]))
    # The gap bounds J's rounding; the timing term's (e^{ωT} by XLA and by numpy) is apart.
    assert plan["cost"][i] - best <= plan["gap"][i] * (1 + 1e-9) + 1e-13 * (1 + best), i
  assert np.all(timing <= plan["cost"] + 1e-15)


def test_a_window_of_one_time_is_the_fixed_problem():
  """swing_time_min = swing_time_max = swing_time: today's plan, its cost to rounding, its
  gap (a bound on the rounding) to 1e-12 of the cost, its positions to 1 nm. XLA compiles
  the solve inside another program, where its exp may differ in the last bit, and where
  the cost is flat in some direction the plan is fixed there only to about √(u·J/λ),
  1e-8 m with weights of 1e-3."""
  rng = np.random.default_rng(3)
  problems = [random_problem(rng, n_corners=6) for _ in range(N_PROBLEMS)]
  fixed = _stack(problems, jnp.float64)
  window = fixed._replace(swing_time_min=fixed.swing_time, swing_time_max=fixed.swing_time,
                          timing_weight=jnp.full(fixed.omega.shape, 3.0, fixed.omega.dtype))
  a, b = (SOLVE(x) for x in (fixed, window))
  for name in step.StepPlan._fields:
    if name in ("converged", "swing_time"):
      np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    elif name == "gap":
      moved = np.abs(np.asarray(a.gap) - np.asarray(b.gap))
      assert np.all(moved <= 1e-12 * np.asarray(a.cost) + 1e-15), np.max(moved)
    else:
      atol = 1e-15 if name == "cost" else 1e-9
      np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=atol,
                                 err_msg=name)


def test_a_heavy_weight_keeps_the_nominal_swing_time(sweep):
  """W large: T = T₀ (inside the window) to the search's resolution."""
  problems = [dict(p, timing_weight=1e8) for p in sweep[0]]
  plan = SOLVE(_stack(problems, jnp.float64))
  nominal = np.array([p["swing_time"] for p in problems])
  np.testing.assert_allclose(plan.swing_time, nominal, atol=1e-5)


def test_gradients_hold_the_chosen_swing_time(sweep):
  """jax.grad of the footstep through the timing solve is the fixed-T solve's at the chosen
  T (the sweep's float64 plan), and that matches central differences at that T."""
  problems, _, plans = sweep
  one = jax.tree.map(lambda x: x[0], _stack(problems[:1], jnp.float64))
  at_t = one._replace(swing_time=jnp.asarray(plans[jnp.float64]["swing_time"][0]),
                      swing_time_min=None, swing_time_max=None, timing_weight=None)
  f = lambda q, xi0: step.solve(q._replace(xi0=xi0)).footstep[0]
  g_timing = jax.jit(jax.grad(lambda x: f(one, x)))(one.xi0)
  h = 1e-6
  shifts = jnp.concatenate([jnp.eye(2), -jnp.eye(2)]) * h

  @jax.jit
  def fixed(x):  # the fixed-T solve's gradient and its values at x ± h along each axis
    return jax.grad(lambda y: f(at_t, y))(x), jax.vmap(lambda d: f(at_t, x + d))(shifts)

  g_fixed, values = fixed(one.xi0)
  assert np.abs(np.asarray(g_fixed)).max() > 0.1  # the footstep moves with the DCM
  np.testing.assert_allclose(g_timing, g_fixed, rtol=1e-10, atol=1e-12)
  central = (values[:2] - values[2:]) / (2 * h)
  np.testing.assert_allclose(g_fixed, central, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("change, message", [
    (dict(swing_time_max=None), "swing_time_max: the swing time is a variable only with all"),
    (dict(swing_time_min=0.6, swing_time_max=0.4), "swing_time_min: exceeds swing_time_max"),
    (dict(swing_time_min=0.0), "swing_time_min: must be > 0"),
    (dict(timing_weight=-1.0), "timing_weight: must be ≥ 0"),
    (dict(timing_weight=np.nan), "timing_weight: contains NaN or inf"),
    (dict(swing_time_min=[0.2, 0.3]), "swing_time_min: shape (2,) does not match omega's ()"),
])
def test_bad_timing_fields_name_the_field(change, message):
  p = dict(random_timing_problem(np.random.default_rng(0), 6))
  p.update(change)
  with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
    step.solve_step(step.StepProblem(**p))
