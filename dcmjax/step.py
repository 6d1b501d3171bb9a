"""The reactive-step quadratic program (paper Sec. IV-A/B, Eq. 11–14).

Decision variables (Eq. 11, 14): the CoP r_cop,0 = Σ β_i q_i inside the stance
foot's convex polygon (Eq. 13), the swing-phase CMP r_cmp,0 and the CMP at the
end of swing r_cmp,f. With a = e^{ωT} the DCM at heel strike is (Eq. 10)

    ξ_f = a (ξ0 − r_cmp,0) + r_cmp,0,

and the cost (Eq. 12, diagonal weights, summed over x and y) is

    J = Q (r_cmp,f − r_cop,0)² + C (ξ_f − r_cmp,f)² + R (r_cmp,0 − r_cop,0)².

Constraints: |r_cmp,0 − r_cop,0| ≤ cmp_offset_max per axis, and
step_min ≤ footstep − stance ≤ step_max per axis, with the footstep rule (our
reading of Sec. IV-A, which fits the paper's planning example)

    footstep = r_cmp,f + (r_cmp,0 − stance).

Solver. In the variables p = r_cop,0, d = r_cmp,0 − r_cop,0 and
e = footstep + stance the feasible set is a product, polygon × box × box, and
J separates by axis once p is fixed. So:

1. Given p, each axis' (d, e) problem is a 2-variable box QP, solved exactly by
   enumerating its 5 candidate faces (interior, 4 edges).
2. The reduced cost V(p) = Σ_axes V_k(p_k) is convex, C¹ and piecewise quadratic
   with a diagonal Hessian, so on a piece a projected Newton step in the metric
   diag(V_x'', V_y'') (an exact, scaled polygon projection) lands on the piece's
   constrained minimiser. Each iteration also takes a projected-gradient step
   in the metric of the global curvature bound and keeps whichever candidate
   has the lower cost, so the cost never increases and convergence is that of
   projected gradient at worst.

The budget is a static iteration count, so `solve_step` jits, vmaps and
reverse-differentiates; at convergence the Newton step's derivative is the
exact implicit derivative of the optimum. The certificate is the Frank–Wolfe
gap max_i ∇V(p)·(p − q_i), an upper bound on J(plan) − J*.

Shapes below are for one problem; use `jax.vmap(solve_step)` for a batch.
"""

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import polygon


class StepProblem(NamedTuple):
  """One reactive-step QP. All positions world frame, x-y.

  Attributes:
    xi0: (2,) DCM at the start of swing, m.
    omega: () ω, 1/s.
    swing_time: () T, the swing duration, s.
    stance: (2,) stance-foot reference point, m.
    corners: (N, 2) counter-clockwise convex stance polygon, m.
    cmp_offset_max: (2,) bound on |r_cmp,0 − r_cop,0| per axis, m.
    step_min, step_max: (2,) bounds on footstep − stance, m.
    Q, R, C: (2,) the Eq. 12 weights per axis (≥ 0).
    corner_mask: optional (N,) bool, False for padding corners (see
      `polygon.pad_corners`).
  """
  xi0: jax.Array
  omega: jax.Array
  swing_time: jax.Array
  stance: jax.Array
  corners: jax.Array
  cmp_offset_max: jax.Array
  step_min: jax.Array
  step_max: jax.Array
  Q: jax.Array
  R: jax.Array
  C: jax.Array
  corner_mask: Optional[jax.Array] = None


class StepPlan(NamedTuple):
  """A solution of Eq. 11–14 with its certificate.

  Attributes:
    cop: (2,) r_cop,0, m.
    cmp0: (2,) r_cmp,0, m.
    cmpf: (2,) r_cmp,f, m.
    footstep: (2,) the recovery footstep, m.
    xi_f: (2,) DCM at heel strike (Eq. 10), m.
    cost: () J of Eq. 12 at this plan.
    gap: () Frank–Wolfe gap, an upper bound on cost − optimal cost.
    converged: () bool, gap within tolerance.
    beta: (N,) CoP weights on the corners (Eq. 13).
  """
  cop: jax.Array
  cmp0: jax.Array
  cmpf: jax.Array
  footstep: jax.Array
  xi_f: jax.Array
  cost: jax.Array
  gap: jax.Array
  converged: jax.Array
  beta: jax.Array


class _Reduced(NamedTuple):
  """J per axis in z = (p, d, e) with A = 2 − e^{ωT}:

  r1 = e − d − 2p          (r_cmp,f − r_cop,0, weight Q)
  r2 = d                   (r_cmp,0 − r_cop,0, weight R)
  r3 = aξ0 + A(p + d) − e  (ξ_f − r_cmp,f,     weight C)

  Fields are (2,) arrays over x, y (A is a scalar); the Hessian entries
  h·· are those of J, written out so that every operation stays elementwise.
  """
  Q: jax.Array
  R: jax.Array
  C: jax.Array
  A: jax.Array
  a_xi: jax.Array
  d_lo: jax.Array
  d_hi: jax.Array
  e_lo: jax.Array
  e_hi: jax.Array

  @property
  def hpp(self):
    return 2.0 * (4.0 * self.Q + self.C * self.A**2)

  @property
  def hpd(self):
    return 2.0 * (2.0 * self.Q + self.C * self.A**2)

  @property
  def hpe(self):
    return -2.0 * (2.0 * self.Q + self.C * self.A)

  @property
  def hdd(self):
    return 2.0 * (self.Q + self.R + self.C * self.A**2)

  @property
  def hde(self):
    return -2.0 * (self.Q + self.C * self.A)

  @property
  def hee(self):
    return 2.0 * (self.Q + self.C)

  def residuals(self, p, d, e):
    return e - d - 2.0 * p, d, self.a_xi + self.A * (p + d) - e

  def cost(self, p, d, e):
    r1, r2, r3 = self.residuals(p, d, e)
    return self.Q * r1**2 + self.R * r2**2 + self.C * r3**2


class _Inner(NamedTuple):
  d: jax.Array     # (2,)
  e: jax.Array     # (2,)
  cost: jax.Array  # ()
  grad: jax.Array  # (2,) dV/dp
  curv: jax.Array  # (2,) d²V/dp² on the current piece


def _reduce(problem: StepProblem) -> _Reduced:
  a = jnp.exp(problem.omega * problem.swing_time)
  twice = 2.0 * problem.stance
  return _Reduced(problem.Q, problem.R, problem.C, 2.0 - a, a * problem.xi0,
                  -problem.cmp_offset_max, problem.cmp_offset_max,
                  problem.step_min + twice, problem.step_max + twice)


def _clamp_min(g, h, lo, hi):
  """argmin of ½h t² + g t on [lo, hi], for h ≥ 0."""
  free = -g / jnp.where(h > 0, h, 1.0)
  free = jnp.where(h > 0, free, jnp.where(g > 0, lo, hi))
  return jnp.clip(free, lo, hi)


def _inner(m: _Reduced, p) -> _Inner:
  """Exact minimiser over the (d, e) boxes for a fixed CoP p, and V's derivatives.

  The 2-variable box QP's optimum is the interior stationary point if that is
  feasible, else the best of the clamped minimisers on the four box edges.
  """
  hdd, hde, hee = m.hdd, m.hde, m.hee
  r1, _, r3 = m.residuals(p, 0.0, 0.0)          # J's gradient at d = e = 0
  gd = 2.0 * (-m.Q * r1 + m.A * m.C * r3)
  ge = 2.0 * (m.Q * r1 - m.C * r3)
  det = hdd * hee - hde**2
  ok = det > 1e-12 * hdd * hee
  sdet = jnp.where(ok, det, 1.0)
  d0 = (-hee * gd + hde * ge) / sdet
  e0 = (hde * gd - hdd * ge) / sdet
  feasible = ok & (d0 >= m.d_lo) & (d0 <= m.d_hi) & (e0 >= m.e_lo) & (e0 <= m.e_hi)
  best_d, best_e = jnp.clip(d0, m.d_lo, m.d_hi), jnp.clip(e0, m.e_lo, m.e_hi)
  best = jnp.where(feasible, m.cost(p, best_d, best_e), jnp.inf)
  for d, e in ((m.d_lo, _clamp_min(ge + hde * m.d_lo, hee, m.e_lo, m.e_hi)),
               (m.d_hi, _clamp_min(ge + hde * m.d_hi, hee, m.e_lo, m.e_hi)),
               (_clamp_min(gd + hde * m.e_lo, hdd, m.d_lo, m.d_hi), m.e_lo),
               (_clamp_min(gd + hde * m.e_hi, hdd, m.d_lo, m.d_hi), m.e_hi)):
    cost = m.cost(p, d, e)
    better = cost < best
    best, best_d, best_e = (jnp.where(better, cost, best), jnp.where(better, d, best_d),
                            jnp.where(better, e, best_e))
  # V'(p) by Danskin; V''(p) the Schur complement over the free variables.
  r1, _, r3 = m.residuals(p, best_d, best_e)
  grad = 2.0 * (-2.0 * m.Q * r1 + m.A * m.C * r3)
  hpp, hpd, hpe = m.hpp, m.hpd, m.hpe
  d_free = (best_d > m.d_lo) & (best_d < m.d_hi)
  e_free = (best_e > m.e_lo) & (best_e < m.e_hi)
  both = hpp - (hee * hpd**2 - 2 * hde * hpd * hpe + hdd * hpe**2) / sdet
  only_d = hpp - hpd**2 / jnp.where(hdd > 0, hdd, 1.0)
  only_e = hpp - hpe**2 / jnp.where(hee > 0, hee, 1.0)
  curv = jnp.where(d_free & e_free & ok, both,
                   jnp.where(d_free, only_d, jnp.where(e_free, only_e, hpp)))
  return _Inner(best_d, best_e, jnp.sum(best), grad, curv)


def _line_search(m: _Reduced, origin, direction, iterations):
  """Minimises φ(t) = V(origin + t·direction) over t ∈ [0, 1], exactly.

  φ is convex, C¹ and piecewise quadratic, so φ' is monotone and piecewise
  linear. A bracketed Newton iteration finds its root: the Newton step of the
  current piece when it stays inside the bracket (exact once the piece is the
  right one), bisection otherwise. A last unsafeguarded Newton step makes the
  result a fixed point whose derivative is the implicit one.

  Returns the point and its `_Inner`.
  """
  def slope(t):
    inner = _inner(m, origin + t * direction)
    return inner, inner.grad @ direction, inner.curv @ direction**2

  zero, one = jnp.zeros((), origin.dtype), jnp.ones((), origin.dtype)
  _, s_lo, _ = slope(zero)
  _, s_hi, _ = slope(one)

  def body(_, state):
    t, lo, hi = state
    _, s, c = slope(t)
    lo, hi = jnp.where(s < 0, t, lo), jnp.where(s < 0, hi, t)
    newton = t - s / jnp.where(c > 0, c, 1.0)
    inside = (c > 0) & (newton >= lo) & (newton <= hi)
    return jnp.where(inside, newton, 0.5 * (lo + hi)), lo, hi

  # Start at the secant root of the end slopes.
  t0 = jnp.clip(s_lo / jnp.where(s_hi > s_lo, s_lo - s_hi, -1.0), 0.0, 1.0)
  t, lo, hi = jax.lax.fori_loop(0, iterations, body, (t0, zero, one))
  _, s, c = slope(t)
  newton = t - s / jnp.where(c > 0, c, 1.0)
  t = jnp.where((c > 0) & (newton >= lo) & (newton <= hi), newton, t)
  t = jnp.where(s_lo >= 0, 0.0, jnp.where(s_hi <= 0, 1.0, t))
  point = origin + t * direction
  return point, _inner(m, point)


@functools.partial(jax.jit, static_argnames="iterations")
def _solve(problem: StepProblem, iterations: int = 8) -> StepPlan:
  dtype = jnp.result_type(problem.xi0)
  # Work relative to the stance point: smaller numbers, less float32 rounding.
  origin = problem.stance
  corners = polygon.fill_masked(problem.corners, problem.corner_mask) - origin
  xi0 = problem.xi0 - origin
  m = _reduce(problem._replace(xi0=xi0, stance=jnp.zeros_like(origin)))
  search = jax.vmap(lambda o, v: _line_search(m, o, v, iterations))

  # Candidates: the interior minimiser (V separates by axis, so one search
  # along each axis of the polygon's bounding box) and the minimiser on every
  # edge. The optimum is the cheapest feasible one.
  lo, hi = jnp.min(corners, axis=0), jnp.max(corners, axis=0)
  axes = jnp.diag(hi - lo)
  along_axes, _ = search(jnp.stack([lo, lo]), axes)
  interior = jnp.stack([along_axes[0, 0], along_axes[1, 1]])
  edges = jnp.roll(corners, -1, axis=0) - corners
  on_edges, edge_inner = search(corners, edges)
  inside = polygon.signed_distance(interior, corners) <= 0
  at_interior = _inner(m, interior)
  points = jnp.concatenate([interior[None], on_edges])
  inners = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), at_interior, edge_inner)
  costs = inners.cost.at[0].set(jnp.where(inside, inners.cost[0], jnp.inf))
  best = jnp.argmin(costs)
  p, inner = points[best], jax.tree.map(lambda x: x[best], inners)

  a = jnp.exp(problem.omega * problem.swing_time)
  cmp0 = p + inner.d
  gap = jnp.maximum(jnp.max((p - corners) @ inner.grad), 0.0)
  scale = jnp.sum(m.Q + m.R + m.C) * jnp.max(hi - lo) ** 2
  return StepPlan(
      cop=p + origin,
      cmp0=cmp0 + origin,
      cmpf=inner.e - cmp0 + origin,
      footstep=inner.e + origin,
      xi_f=a * (xi0 - cmp0) + cmp0 + origin,
      cost=inner.cost,
      gap=gap,
      converged=gap <= jnp.sqrt(jnp.finfo(dtype).eps) * (inner.cost + scale),
      beta=polygon.cop_weights(p, corners),
  )


def solve_step(problem: StepProblem, iterations: int = 8) -> StepPlan:
  """Solves Eq. 11–14 for one problem (see the module docstring).

  Concrete inputs are checked first (`check_problem`); under `jit` or `vmap`
  the caller checks the batch with `check_problem` beforehand.

  Args:
    problem: a `StepProblem`, float32 or float64 (the plan has the same dtype).
    iterations: static budget of safeguarded projected Newton iterations.
  """
  leaves = jax.tree.leaves(problem)
  if not any(isinstance(x, jax.core.Tracer) for x in leaves):
    problem = check_problem(problem)
  return _solve(problem, iterations)


_VECTORS = ("xi0", "stance", "cmp_offset_max", "step_min", "step_max", "Q", "R", "C")


def check_problem(problem: StepProblem) -> StepProblem:
  """Validates a problem or a batch of them (any leading batch shape).

  Raises:
    ValueError naming the field: wrong shape, NaN or inf, ω ≤ 0, T ≤ 0,
    negative weights or CMP bound, step_min > step_max, or a bad polygon.

  Returns:
    The problem with every field a jnp array of one floating dtype.
  """
  if not isinstance(problem, StepProblem):
    raise ValueError(f"expected a StepProblem, got {type(problem).__name__}")
  fields = problem._asdict()
  values = {}
  for name, value in fields.items():
    if name == "corner_mask":
      continue
    try:
      values[name] = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
      raise ValueError(f"{name}: not a numeric array") from None
    if not np.all(np.isfinite(values[name])):
      raise ValueError(f"{name}: contains NaN or inf")
  batch = values["omega"].shape
  for name in ("swing_time",):
    if values[name].shape != batch:
      raise ValueError(f"{name}: shape {values[name].shape} does not match omega's {batch}")
  for name in _VECTORS:
    if values[name].shape != batch + (2,):
      raise ValueError(f"{name}: expected shape {batch + (2,)}, got {values[name].shape}")
  corners = values["corners"]
  if corners.ndim != len(batch) + 2 or corners.shape[:len(batch)] != batch \
      or corners.shape[-1] != 2:
    raise ValueError(f"corners: expected shape {batch + ('N', 2)}, got {corners.shape}")
  if np.any(values["omega"] <= 0):
    raise ValueError("omega: must be > 0")
  if np.any(values["swing_time"] <= 0):
    raise ValueError("swing_time: must be > 0")
  for name in ("Q", "R", "C", "cmp_offset_max"):
    if np.any(values[name] < 0):
      raise ValueError(f"{name}: must be ≥ 0")
  if np.any(values["step_min"] > values["step_max"]):
    raise ValueError("step_min: exceeds step_max")
  mask = problem.corner_mask
  if mask is not None:
    mask = np.asarray(mask)
    if mask.shape != corners.shape[:-1]:
      raise ValueError(f"corner_mask: expected shape {corners.shape[:-1]}, got {mask.shape}")
    if mask.dtype != bool:
      raise ValueError("corner_mask: must be boolean")
  polygon.check_polygon("corners", corners, mask)
  dtype = jnp.result_type(*[jnp.asarray(v) for k, v in fields.items() if k != "corner_mask"])
  if not jnp.issubdtype(dtype, jnp.floating):
    dtype = jnp.result_type(float)
  cast = {k: jnp.asarray(v, dtype) for k, v in fields.items() if k != "corner_mask"}
  return StepProblem(**cast, corner_mask=None if mask is None else jnp.asarray(mask))
