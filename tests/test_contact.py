"""The humanoid's contact-wrench QP (`envs.humanoid.contact`) against quadprog, float64 and
float32, with its certificate checked where it is weakest."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import quadprog

from envs.humanoid import contact

FOOT = np.array([[-0.08, -0.05], [0.12, -0.05], [0.12, 0.05], [-0.08, 0.05]])  # thor_lite's sole


def _problems(rng, n, extreme=False):
  """(corners (n, 8, 3), com (n, 3), active (n, 8), force, moment, mu) around a standing robot."""
  feet = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, -0.05, n)], 1)
  other = feet + np.stack([rng.uniform(-0.5, 0.5, n), rng.uniform(0.12, 0.5, n)], 1)
  corners = np.concatenate([FOOT[None] + feet[:, None], FOOT[None] + other[:, None]], 1)
  corners = np.concatenate([corners, np.zeros((n, 8, 1))], -1)
  com = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n),
                  rng.uniform(0.6, 1.0, n)], 1)
  active = rng.uniform(size=(n, 8)) < 0.8
  active[:, :4] |= rng.uniform(size=(n, 1)) < 0.5      # a whole foot down, often
  force = np.stack([rng.normal(0, 150, n), rng.normal(0, 150, n), rng.uniform(50, 1200, n)], 1)
  moment = rng.normal(0, 40, (n, 3))
  mu = rng.uniform(0.3, 1.0, n)
  if extreme:
    scale = 10.0 ** rng.uniform(-3, 5, (n, 1))         # 1 mN to 100 kN
    force, moment = force * scale, moment * scale * 10.0 ** rng.uniform(-2, 2, (n, 1))
    force[: n // 4, 2] *= -1.0                          # pulling on the floor: infeasible
    active[n // 4: n // 2] = False
    active[n // 4: n // 2, rng.integers(0, 8, n // 4)] = True  # a single corner or two
  return corners, com, active, force, moment, mu


def _reference(A, w, eps):
  """quadprog, float64: min ½λᵀ(AᵀA + ε)λ − (Aᵀw)ᵀλ, λ ≥ 0; returns (λ*, P*)."""
  n = A.shape[1]
  G = A.T @ A + eps * np.eye(n)
  lam = quadprog.solve_qp(G, A.T @ w, np.eye(n), np.zeros(n))[0]
  lam = np.maximum(lam, 0.0)
  return lam, _cost(A, w, eps, lam)


def _cost(A, w, eps, lam):
  return 0.5 * np.sum((A @ lam - w) ** 2) + 0.5 * eps * np.sum(lam**2)


def _data(problem, dtype, lever=3.0, reg=1e-4):
  corners, com, active, force, moment, mu = problem
  A = np.asarray(contact.wrench_matrix(jnp.asarray(corners, dtype), jnp.asarray(com, dtype),
                                       jnp.asarray(active), jnp.asarray(mu, dtype), lever))
  w = np.concatenate([force, moment / lever]).astype(dtype)
  eps = np.asarray(reg * max(np.sum(A.astype(float) ** 2) / A.shape[1], 1.0), dtype)
  return A, w, eps


@pytest.fixture(scope="module")
def solve():
  return jax.jit(jax.vmap(contact.solve, (0, 0, 0)))


def _batch(rng, n, dtype, extreme=False):
  problems = _problems(rng, n, extreme)
  # Extreme conditioning too: the moment weighed 1/30 to 10 times the force, ε from 1e-8
  # to 1e-2 of the columns' scale.
  lever = 10.0 ** rng.uniform(-1, 1.5, n) if extreme else np.full(n, 3.0)
  reg = 10.0 ** rng.uniform(-8, -2, n) if extreme else np.full(n, 1e-4)
  data = [_data(tuple(x[i] for x in problems), dtype, lever[i], reg[i]) for i in range(n)]
  return [np.stack(x) for x in zip(*data)]


def test_float64_matches_quadprog(solve):
  rng = np.random.default_rng(1)
  A, w, eps = _batch(rng, 200, np.float64)
  lam, cost, gap, converged = map(np.asarray, solve(A, w, eps))
  assert np.all(converged) and np.all(lam >= 0)
  for i in range(len(A)):
    ref, best = _reference(A[i], w[i], eps[i])
    assert _cost(A[i], w[i], eps[i], lam[i]) - best <= 1e-9 * best
    np.testing.assert_allclose(A[i] @ lam[i], A[i] @ ref, rtol=1e-5,
                               atol=1e-6 * np.linalg.norm(w[i]))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("extreme", [False, True])
def test_the_certificate_never_lies(solve, dtype, extreme):
  """Converged means within 1e-3 of the optimum of the data as given (float32 data in
  float32), by quadprog in float64, and the gap bounds the true excess; the outputs are
  finite whatever the data. Extreme: loads from 1 mN to 100 kN, pulls on the floor, one
  or two corners, friction 0.3 to 1, the moment weighed 1/30 to 10 times the force, ε
  from 1e-8 to 1e-2."""
  rng = np.random.default_rng(3 + extreme)
  A, w, eps = _batch(rng, 300, dtype, extreme)
  lam, cost, gap, converged = map(np.asarray, solve(A, w, eps))
  assert np.all(np.isfinite(lam)) and np.all(np.isfinite(gap)) and np.all(lam >= 0)
  lying = []
  for i in range(len(A)):
    A64, w64, e64 = A[i].astype(float), w[i].astype(float), float(eps[i])
    _, best = _reference(A64, w64, e64)
    excess = _cost(A64, w64, e64, lam[i].astype(float)) - best
    scale = max(best, 1e-300)
    if converged[i] and excess > 1e-3 * scale:
      lying.append((i, excess / scale))
    assert gap[i] >= excess - 1e-9 * scale, i   # the gap bounds the true excess
  assert not lying
  share = converged.mean()
  print(f"\n{np.dtype(dtype).name} converged: {share:.1%} "
        f"({'extreme' if extreme else 'standing'} problems)")
  assert share >= (0.85 if extreme else 0.99)


def test_forces_stay_in_the_feet_and_their_cones():
  rng = np.random.default_rng(5)
  corners, com, active, force, moment, mu = (x[0] for x in _problems(rng, 1))
  out = jax.jit(contact.distribute)(*map(jnp.asarray, (force, moment, corners, com)),
                                     jnp.asarray(active), jnp.asarray(mu), 1e-4, 3.0)
  f = np.asarray(out.forces)
  assert np.all(f[:, 2] >= 0) and np.all(f[~active] == 0)
  assert np.all(np.abs(f[:, :2]) <= mu * f[:, 2:] + 1e-9)
  # A standing load is met: the total force, and the moment within the feet's reach.
  standing = jax.jit(contact.distribute)(
      jnp.array([0.0, 0.0, 579.0]), jnp.zeros(3), jnp.asarray(corners), jnp.asarray(
          [corners[:, 0].mean(), corners[:, 1].mean(), 0.94]), jnp.ones(8, bool), 0.7, 1e-4, 3.0)
  np.testing.assert_allclose(np.asarray(standing.forces).sum(0), [0.0, 0.0, 579.0], atol=0.5)
  assert bool(standing.converged)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_controllers_budget_converges_with_whole_feet_down(dtype):
  """The whole-body controller runs `wholebody.CONTACT_ITERATIONS` Newton steps, not the
  default 16, and it puts whole feet down: on random loads on both feet, the right or the
  left, 99% converge (the loads of humanoid rollouts need 6)."""
  from envs.humanoid import wholebody
  rng = np.random.default_rng(11)
  n = 400
  corners, com, _, force, moment, mu = _problems(rng, n)
  feet = rng.integers(0, 3, n)                      # both, the right only, the left only
  active = np.repeat(np.stack([feet != 2, feet != 1], 1), 4, axis=1)
  A, w, eps = (np.stack(x) for x in zip(*[
      _data((corners[i], com[i], active[i], force[i], moment[i], mu[i]), dtype)
      for i in range(n)]))
  budget = jax.jit(jax.vmap(lambda A, w, e: contact.solve(A, w, e,
                                                          wholebody.CONTACT_ITERATIONS)))
  converged = np.asarray(budget(A, w, eps)[3])
  assert converged.mean() >= 0.99, converged.mean()
