"""The reactive-step QP against quadprog, its gradients against central differences."""

import functools

import hypothesis
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcmjax import polygon
from dcmjax.step import StepProblem, check_problem, solve_step
from reference import random_problem, solve_quadprog

N_RANDOM = 1000


def _stack(problems, dtype=jnp.float64):
  corners, mask = polygon.pad_corners([p["corners"] for p in problems], n=8)
  fields = {k: jnp.asarray(np.stack([p[k] for p in problems]), dtype)
            for k in problems[0] if k != "corners"}
  return StepProblem(**fields, corners=jnp.asarray(corners, dtype), corner_mask=jnp.asarray(mask))


@functools.lru_cache(maxsize=None)
def _random_set(seed=0):
  rng = np.random.default_rng(seed)
  problems = [random_problem(rng) for _ in range(N_RANDOM)]
  return problems, [solve_quadprog(**p) for p in problems]


_solve_batch = jax.jit(jax.vmap(solve_step))


def _plans(dtype):
  problems, _ = _random_set()
  batch = check_problem(_stack(problems, dtype))
  return batch, jax.tree.map(np.asarray, _solve_batch(batch))


def test_float64_matches_quadprog():
  problems, refs = _random_set()
  batch, plan = _plans(jnp.float64)
  ref = {k: np.stack([r[k] for r in refs]) for k in ("footstep", "cop", "cmp0", "cmpf", "xi_f")}
  cost = np.array([r["cost"] for r in refs])
  np.testing.assert_allclose(plan.footstep, ref["footstep"], atol=1e-6, rtol=0)
  np.testing.assert_allclose(plan.cop, ref["cop"], atol=1e-6, rtol=0)
  np.testing.assert_allclose(plan.cost, cost, rtol=1e-6, atol=1e-12)
  assert plan.converged.all()
  # Certificate: the gap bounds the distance to quadprog's optimum.
  assert np.all(plan.cost - cost <= plan.gap + 1e-9 * cost + 1e-15)
  # Constraints, to 1e-9.
  cop_out = jax.vmap(polygon.signed_distance)(jnp.asarray(plan.cop), batch.corners)
  assert np.max(np.asarray(cop_out)) <= 1e-9
  offset = np.abs(plan.cmp0 - plan.cop) - np.asarray(batch.cmp_offset_max)
  assert offset.max() <= 1e-9
  step = plan.footstep - np.asarray(batch.stance)
  assert np.max(np.asarray(batch.step_min) - step) <= 1e-9
  assert np.max(step - np.asarray(batch.step_max)) <= 1e-9
  # The footstep rule and Eq. 10.
  np.testing.assert_allclose(plan.footstep, plan.cmpf + plan.cmp0 - np.asarray(batch.stance),
                             atol=1e-12)
  growth = np.exp(np.asarray(batch.omega * batch.swing_time))[:, None]
  np.testing.assert_allclose(plan.xi_f, growth * (np.asarray(batch.xi0) - plan.cmp0) + plan.cmp0,
                             atol=1e-12)


def test_all_edges_boundary_matches_quadprog():
  """boundary="all" (one loop over every edge, for latency) gives quadprog's plans too."""
  problems, refs = _random_set()
  batch = check_problem(_stack(problems[:300]))
  plan = jax.jit(jax.vmap(functools.partial(solve_step, boundary="all")))(batch)
  np.testing.assert_allclose(plan.footstep, np.stack([r["footstep"] for r in refs[:300]]),
                             atol=1e-6, rtol=0)
  np.testing.assert_allclose(plan.cost, [r["cost"] for r in refs[:300]], rtol=1e-6, atol=1e-12)
  assert np.all(np.asarray(plan.converged))
  with pytest.raises(ValueError, match="boundary"):
    solve_step(jax.tree.map(lambda x: x[0], batch), boundary="every")


def test_cop_weights_reproduce_the_cop():
  batch, plan = _plans(jnp.float64)
  assert np.all(plan.beta >= 0)
  np.testing.assert_allclose(plan.beta.sum(-1), 1.0, atol=1e-12)
  filled = np.asarray(polygon.fill_masked(batch.corners, batch.corner_mask))
  np.testing.assert_allclose(np.einsum("bn,bnk->bk", plan.beta, filled), plan.cop, atol=1e-12)


def _paper_like(rng, n):
  """Problems with the paper's weights and foot, DCM pushed out in any direction."""
  problems = []
  for _ in range(n):
    stance = np.array([0.0, -0.076])
    angle, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.0, 0.3)
    problems.append(dict(
        xi0=stance + dist * np.array([np.cos(angle), np.sin(angle)]),
        omega=np.sqrt(9.81 / 0.94), swing_time=0.5, stance=stance,
        corners=polygon.rectangle(stance, 0.2, 0.1), cmp_offset_max=np.full(2, 0.05),
        step_min=np.array([-0.6, -0.6]), step_max=np.array([0.6, 0.6]),
        Q=np.full(2, 1e-3), R=np.array([5.0, 0.3]), C=np.full(2, 0.1)))
  return problems


def test_float32_paper_weights_within_1e4m():
  problems = _paper_like(np.random.default_rng(1), 500)
  refs = np.stack([solve_quadprog(**p)["footstep"] for p in problems])
  plan = _solve_batch(check_problem(_stack(problems, jnp.float32)))
  assert plan.footstep.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(plan.footstep), refs, atol=1e-4, rtol=0)


def test_float32_random_within_1e4m():
  _, refs = _random_set()
  _, plan = _plans(jnp.float32)
  assert plan.footstep.dtype == np.float32
  np.testing.assert_allclose(plan.footstep, np.stack([r["footstep"] for r in refs]), atol=1e-4,
                             rtol=0)


def test_paper_planning_example():
  stance = np.array([0.0, -0.076])
  problem = StepProblem(np.array([0.15, 0.0]), np.sqrt(9.81 / 0.94), 0.5, stance,
                        polygon.rectangle(stance, 0.2, 0.1), np.full(2, 0.05), np.full(2, -1.0),
                        np.full(2, 1.0), np.full(2, 1e-3), np.array([5.0, 0.3]), np.full(2, 0.1))
  plan = solve_step(problem)
  fields = {k: v for k, v in problem._asdict().items() if v is not None}
  ref = solve_quadprog(**{k: np.asarray(v) for k, v in fields.items()})
  np.testing.assert_allclose(plan.footstep, ref["footstep"], atol=1e-8)
  # The paper reports [0.475, 0.152] m; this formulation gives about [0.45, 0.15].
  np.testing.assert_allclose(plan.footstep, [0.45, 0.15], atol=0.005)


def _gradient_problem():
  # Both the CMP box and the step box active, CoP on an edge.
  stance = np.array([0.0, -0.076])
  return StepProblem(np.array([0.2, 0.05]), 3.2, 0.45, stance, polygon.rectangle(stance, 0.2, 0.1),
                     np.array([0.03, 0.04]), np.array([-0.4, -0.3]), np.array([0.35, 0.4]),
                     np.array([0.05, 0.02]), np.array([2.0, 0.3]), np.array([0.5, 0.4]))


GRADIENT_FIELDS = ("xi0", "omega", "swing_time", "cmp_offset_max", "step_min", "step_max", "Q",
                   "R", "C")


def test_gradients_match_central_differences():
  """Every input field at once: one program for the loss, one for its gradient."""
  problem = check_problem(_gradient_problem())
  probe = jnp.array([1.0, -0.7])

  @jax.jit
  def loss(fields):
    plan = solve_step(problem._replace(**fields))
    return (plan.footstep @ probe + 0.3 * plan.cop @ probe + plan.cmp0 @ probe + plan.cost)

  x = {f: jnp.asarray(getattr(problem, f), jnp.float64) for f in GRADIENT_FIELDS}
  grad = jax.jit(jax.grad(loss))(x)
  h = 1e-6
  for field in GRADIENT_FIELDS:
    flat = np.ravel(np.asarray(x[field]))
    fd = []
    for i in range(flat.size):
      e = np.zeros_like(flat)
      e[i] = h
      up, down = ({**x, field: jnp.asarray((flat + s * e).reshape(np.shape(x[field])))}
                  for s in (1, -1))
      fd.append((loss(up) - loss(down)) / (2 * h))
    np.testing.assert_allclose(np.ravel(grad[field]), fd, rtol=1e-5, atol=1e-7, err_msg=field)


def test_gradient_reaches_the_limits():
  # A non-zero derivative through an active step limit: the test above is not vacuous.
  problem = check_problem(_gradient_problem())
  grad = jax.grad(lambda v: solve_step(problem._replace(step_max=v)).footstep[0])(problem.step_max)
  assert abs(float(grad[0])) > 0.1


@hypothesis.settings(max_examples=60, deadline=None)
@hypothesis.given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 8))
def test_plan_is_feasible_and_no_worse_than_a_feasible_point(seed, n):
  rng = np.random.default_rng(seed)
  p = random_problem(rng, n)
  problem = check_problem(_stack([p]))
  plan = jax.tree.map(lambda x: np.asarray(x)[0], _solve_batch(problem))
  assert np.isfinite(plan.cost) and plan.converged
  # A feasible point: CoP at the centroid, CMP on it, footstep mid-box.
  cop = p["corners"].mean(0)
  footstep = p["stance"] + 0.5 * (p["step_min"] + p["step_max"])
  cmpf = footstep + p["stance"] - cop
  a = np.exp(p["omega"] * p["swing_time"])
  xi_f = a * (p["xi0"] - cop) + cop
  cost = np.sum(p["Q"] * (cmpf - cop) ** 2 + p["C"] * (xi_f - cmpf) ** 2)
  assert plan.cost <= cost + 1e-12
  assert float(polygon.signed_distance(jnp.asarray(plan.cop), jnp.asarray(p["corners"]))) <= 1e-9


def test_cost_matches_eq12_at_the_plan():
  batch, plan = _plans(jnp.float64)
  a = np.exp(np.asarray(batch.omega * batch.swing_time))[:, None]
  xi_f = a * (np.asarray(batch.xi0) - plan.cmp0) + plan.cmp0
  j = (np.asarray(batch.Q) * (plan.cmpf - plan.cop) ** 2 + np.asarray(batch.C) * (xi_f - plan.cmpf)
       ** 2 + np.asarray(batch.R) * (plan.cmp0 - plan.cop) ** 2).sum(-1)
  np.testing.assert_allclose(plan.cost, j, rtol=1e-10, atol=1e-14)


# Bad input -----------------------------------------------------------------------------


@pytest.mark.parametrize("change, field", [
    (dict(omega=0.0), "omega"),
    (dict(omega=-1.0), "omega"),
    (dict(swing_time=0.0), "swing_time"),
    (dict(xi0=np.array([np.nan, 0.0])), "xi0"),
    (dict(stance=np.array([np.inf, 0.0])), "stance"),
    (dict(Q=np.array([-1.0, 1.0])), "Q"),
    (dict(R=np.array([1.0, -1e-3])), "R"),
    (dict(C=np.array([1.0, 1.0, 1.0])), "C"),
    (dict(step_min=np.array([0.5, 0.0]), step_max=np.array([0.4, 0.1])), "step_min"),
    (dict(cmp_offset_max=np.array([-0.1, 0.1])), "cmp_offset_max"),
    (dict(xi0=np.zeros(3)), "xi0"),
    (dict(corners=np.array([[0.0, 0.0], [1.0, 0.0]])), "corners"),
    (dict(corners=polygon.rectangle((0, 0), 0.2, 0.1)[::-1]), "clockwise"),
    (dict(corners=np.array([[0, 0], [1, 0], [0.2, 0.2], [0, 1.0]])), "convex"),
    (dict(corners=np.array([[0, 0], [1, 0], [1, 0], [0, 1.0]])), "degenerate"),
    (dict(corners=np.array([[0, 0], [0.5, 0], [1, 0], [0, 1.0]])), "convex"),
    (dict(corners=np.array([[1, 0], [-0.81, 0.59], [0.31, -0.95], [0.31, 0.95],
                            [-0.81, -0.59]])), "corners"),
])
def test_bad_input_names_the_problem(change, field):
  with pytest.raises(ValueError, match=field):
    solve_step(_gradient_problem()._replace(**change))


def test_bad_mask_and_type():
  corners, mask = polygon.pad_corners([polygon.rectangle((0, -0.076), 0.2, 0.1)], n=6)
  with pytest.raises(ValueError, match="corner_mask"):
    solve_step(_gradient_problem()._replace(corners=corners[0], corner_mask=mask[0][:4]))
  with pytest.raises(ValueError, match="StepProblem"):
    solve_step({"xi0": 1})
  with pytest.raises(ValueError, match="xi0"):
    solve_step(_gradient_problem()._replace(xi0="a"))


def test_padded_polygon_gives_the_same_plan():
  problem = _gradient_problem()
  corners, mask = polygon.pad_corners([np.asarray(problem.corners)], n=8)
  padded = solve_step(problem._replace(corners=corners[0], corner_mask=mask[0]))
  plain = solve_step(problem)
  np.testing.assert_allclose(padded.footstep, plain.footstep, atol=1e-12)


def test_no_nan_under_jit_on_edge_cases():
  # Zero weights, zero CMP box, a point step box, ξ0 on a corner.
  problem = _gradient_problem()._replace(Q=np.zeros(2), cmp_offset_max=np.zeros(2), step_min=np.zeros(2),
                              step_max=np.zeros(2), xi0=np.array([0.1, -0.126]))
  plan = jax.jit(solve_step)(check_problem(problem))
  assert all(np.all(np.isfinite(np.asarray(x))) for x in plan)
