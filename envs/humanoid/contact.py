"""The humanoid's contact-wrench distribution: a small QP, solved exactly, with a certificate.

The feet touch the floor at their sole corners (`thor_lite.xml`), so the
wrenches a foot can hold are exactly those of non-negative forces at its
corners inside their friction cones. With each cone replaced by the pyramid
of its four edges d_k (friction μ, below the model's), a corner force is
Σ_k λ_k d_k with λ ≥ 0, and the set of foot wrenches spanned this way is the
foot's contact wrench cone: its CoP inside the sole, its tangential force
within friction, its normal force unilateral, and its yaw torque within the
limit the corner forces' friction sets. Nothing outside it can be asked for.

The distribution: λ ∈ ℝⁿ (n = 4 edges × corners) minimising

    P(λ) = ½‖A λ − w‖² + ½ ε‖λ‖²,   λ ≥ 0,

where the columns of A are each edge's wrench about the CoM, [d; (p − c) × d / ℓ],
and w = [f; τ/ℓ] is the wanted total force f (N) and moment τ about the CoM
(N·m). The lever ℓ (m) weighs the moment against the force: the force moves the
DCM and comes first. ε > 0 makes the minimiser unique (columns of corners not
in contact are zero, so their λ are too).

Solver: its Lagrangian dual in z ∈ ℝ⁶ (z = (A λ − w)/ε at the optimum),

    D(z) = −½‖max(−Aᵀz, 0)‖² − zᵀw − ½ ε‖z‖²,   λ(z) = max(−Aᵀz, 0),

is concave, C¹ and piecewise quadratic, so Newton's method on it (a 6 × 6
solve a step, with an exact line search along its piecewise-linear slope) ends exactly once it has found
the set of edges in use. The primal λ(z) is feasible at every iterate.
Weak duality gives the certificate: for any z, P* ≥ ε D(z), and at λ = λ(z)

    P(λ) − ε D(z) = ½‖A λ − w − ε z‖²  (= ½‖∇D(z)‖²),

a sum of squares that float arithmetic evaluates without cancellation. `gap`
bounds P(λ) − P* with the rounding of λ and of that residual included
(`certificate`), and `converged` says gap ≤ `tolerance` × P. Static
iteration counts: it jits, vmaps and differentiates.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.humanoid import linalg


class Distribution(NamedTuple):
  forces: jax.Array     # (C, 3) N, at the corners, world frame
  weights: jax.Array    # (C, 4) λ ≥ 0, on each corner's pyramid edges (N)
  cost: jax.Array       # () P(λ), N²
  gap: jax.Array        # () ≥ P(λ) − P*, rounding included, N²
  converged: jax.Array  # () bool: gap ≤ tolerance × P


def pyramid(mu):
  """(4, 3) unit edge directions of the friction pyramid about +z, friction μ."""
  edges = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]) * mu
  d = jnp.concatenate([edges, jnp.ones((4, 1))], axis=1)
  return d / jnp.linalg.norm(d, axis=1, keepdims=True)


def wrench_matrix(corners, com, active, mu, lever):
  """(6, 4C) A: each edge's unit force and its moment about `com` over `lever`; zero where
  the corner is not `active`."""
  d = pyramid(mu).astype(corners.dtype)                            # (4, 3)
  arm = corners - com                                              # (C, 3)
  force = jnp.broadcast_to(d, arm.shape[:1] + d.shape)             # (C, 4, 3)
  moment = jnp.cross(arm[:, None, :], force) / lever               # (C, 4, 3)
  A = jnp.concatenate([force, moment], axis=-1)                    # (C, 4, 6)
  return jnp.where(active[:, None, None], A, 0.0).reshape(-1, 6).T


def _dual(A, w, eps, z):
  lam = jnp.maximum(-(A.T @ z), 0.0)
  return -0.5 * jnp.sum(lam**2) - z @ w - 0.5 * eps * jnp.sum(z**2), lam


def _line_search(A, w, eps, z, direction):
  """The exact maximiser t ≥ 0 of D(z + t·direction).

  φ'(t) = Σ_j b_j max(c_j − t b_j, 0) − directionᵀ(w + ε z) − t ε‖direction‖², with
  c = −Aᵀz and b = Aᵀ direction, is piecewise linear and non-increasing, with breaks at
  t_j = c_j / b_j: its root is found on the last piece where φ' ≥ 0, from the largest
  point t0 where φ' ≥ 0 to the next larger point (a max and a min over the points: the
  pieces they would have in sorted order, without sorting).
  """
  c, b = -(A.T @ z), A.T @ direction
  base = direction @ (w + eps * z)
  curve = eps * jnp.sum(direction**2)
  breaks = jnp.where(b != 0, c / jnp.where(b != 0, b, 1.0), 0.0)
  points = jnp.concatenate([jnp.zeros(1, z.dtype), jnp.maximum(breaks, 0.0)])
  # φ' at every point, its sum over j as one matrix-vector product (a dot is several times
  # cheaper on a CPU than a vmapped sum).
  values = jnp.maximum(c - points[:, None] * b, 0.0) @ b - base - points * curve
  # The largest point where φ' ≥ 0 (0, the first point, when none is: then t = 0 below).
  rising = values >= 0
  t0 = jnp.max(jnp.where(rising, points, 0.0))
  v0 = jnp.max(jnp.where(rising & (points == t0), values, -jnp.inf))
  # The piece after t0 (to the next point, or unbounded): its active set is that just past t0.
  later = points > t0
  has_next = jnp.any(later)
  nxt = jnp.min(jnp.where(later, points, jnp.inf))
  mid = jnp.where(has_next, 0.5 * (t0 + nxt), t0 + 1.0)
  used = (c - mid * b) > 0
  decline = jnp.sum(jnp.where(used, b * b, 0.0)) + curve
  t = t0 + jnp.maximum(v0, 0.0) / jnp.maximum(decline, jnp.finfo(z.dtype).tiny)
  t = jnp.where(has_next, jnp.minimum(t, nxt), t)
  return jnp.where(values[0] > 0, t, 0.0)


def solve(A, w, eps, iterations: int = 16, tolerance: float = 1e-4):
  """min ½‖Aλ − w‖² + ½ε‖λ‖² over λ ≥ 0 (see the module docstring); (λ, cost, gap, converged).

  A: (6, n); w: (6,); eps: () > 0.
  """
  dtype = w.dtype
  eye = jnp.eye(A.shape[0], dtype=dtype)
  # Start at the unconstrained least squares, λ = −Aᵀz0 with z0 = −(AAᵀ + ε)⁻¹ w.
  z = -linalg.small_solve(A @ A.T + eps * eye, w)

  def newton(_, z):
    lam = jnp.maximum(-(A.T @ z), 0.0)
    grad = A @ lam - w - eps * z
    used = (lam > 0).astype(dtype)
    hess = (A * used) @ A.T + eps * eye
    direction = linalg.small_solve(hess, grad)
    return z + _line_search(A, w, eps, z, direction) * direction

  z = jax.lax.fori_loop(0, iterations, newton, z)
  lam = jnp.maximum(-(A.T @ z), 0.0)
  residual = A @ lam - w
  cost = 0.5 * jnp.sum(residual**2) + 0.5 * eps * jnp.sum(lam**2)
  return lam, cost, *certificate(A, w, eps, z, lam, cost, tolerance)


def certificate(A, w, eps, z, lam, cost, tolerance):
  """(gap, converged) for the returned λ and the dual point z.

  With λ_z = max(−Aᵀz, 0) exactly, P(λ) − ε D(z) = ½‖Aλ − w − εz‖² + ε Σ_j
  max(a_jᵀz, 0)(λ − λ_z)_j + ½ε‖λ − λ_z‖², free of cancellation: ½‖∇D‖² where λ = λ_z.
  The rounding of λ (≤ γ₆ |A|ᵀ|z| entrywise) and of Aλ − w − εz (≤ γ_{n+2}(|A|λ + |w| +
  ε|z|)) enter as bounds, so the gap is an upper bound on P(λ) − P* in exact arithmetic.
  """
  dtype = w.dtype
  u = 0.5 * jnp.finfo(dtype).eps
  gamma = lambda k: k * u / (1.0 - k * u)
  n = A.shape[1]
  gradient = A @ lam - w - eps * z
  spread = gamma(n + 2) * (jnp.abs(A) @ lam + jnp.abs(w) + eps * jnp.abs(z))
  slack = gamma(A.shape[0]) * (jnp.abs(A.T) @ jnp.abs(z))
  gap = 0.5 * (jnp.sqrt(jnp.sum(gradient**2)) + jnp.sqrt(jnp.sum(spread**2)))**2
  gap = (gap + 1.5 * eps * jnp.sum(slack**2)) * (1.0 + gamma(2 * n + 12))
  scale = jnp.maximum(cost * (1.0 - gamma(2 * n + 12)), jnp.finfo(dtype).tiny)
  return gap, gap <= tolerance * scale


def distribute(force, moment, corners, com, active, mu, regularisation, lever,
               iterations: int = 16) -> Distribution:
  """Corner forces whose total wrench about `com` best matches (force, moment).

  Args:
    force: (3,) N; moment: (3,) N·m about com; corners: (C, 3) m; com: (3,) m;
    active: (C,) bool, the corners in contact; mu: () friction of the pyramids;
    regularisation: () ε relative to the mean of diag(AᵀA); lever: () m.
  """
  A = wrench_matrix(corners, com, active, mu, lever)
  w = jnp.concatenate([force, moment / lever])
  eps = regularisation * jnp.maximum(jnp.sum(A**2) / A.shape[1], 1.0)
  lam, cost, gap, converged = solve(A, w, eps, iterations)
  weights = lam.reshape(-1, 4)
  forces = jnp.einsum("ck,kj->cj", weights, pyramid(mu).astype(force.dtype))
  return Distribution(forces, weights, cost, gap, converged)
