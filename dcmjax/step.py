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

1. Given p, each axis' (d, e) problem is solved exactly (`_inner`): e in
   closed form given d, then d on a convex function of at most three pieces.
   The formulas are free of cancellation, so float32 keeps its digits.
2. The reduced cost V(p) = Σ_axes V_k(p_k) is convex, C¹ and piecewise
   quadratic. Its minimiser over the polygon is either the interior one (a
   search along each axis, V being separable) or lies on the chain of edges
   that face it, along which V is unimodal; a walk over at most `_WALK` edges
   searches that chain (`_line_search`, a bracketed Newton / secant /
   bisection root search on V's piecewise-linear slope).

The budget is a static iteration count, so `solve_step` jits, vmaps and
reverse-differentiates; each search ends with a Newton step, whose derivative
at convergence is the exact implicit derivative of the optimum. The
certificate is the Frank–Wolfe gap max_i ∇V(p)·(p − q_i), an upper bound on
J(plan) − J*; `converged` is gap ≤ eps^(2/3)·(J + scale).

Shapes below are for one problem; use `jax.vmap(solve_step)` for a batch.
"""

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import polygon


_WALK = 3  # edges searched at most, a static budget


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
  """J per axis in z = (p, d, e), relative to the stance point:

  r1 = e − α,  α = d + 2p                 (r_cmp,f − r_cop,0, weight Q)
  r2 = d                                  (r_cmp,0 − r_cop,0, weight R)
  r3 = β − e,  β = a(ξ0 − p − d) + 2(p + d)  (ξ_f − r_cmp,f, weight C)

  Fields are (2,) arrays over x, y; a = e^{ωT} is a scalar. Everything below
  is written so that float32 loses no digits to cancellation: the weights are
  badly scaled (1e-3..10 times a² up to ~600) in practice. The fields after
  the box bounds depend on the weights and a only, so `_reduce` computes them
  once for all of a solve's `_inner` calls.
  """
  Q: jax.Array
  R: jax.Array
  C: jax.Array
  a: jax.Array
  xi0: jax.Array
  d_lo: jax.Array
  d_hi: jax.Array
  e_lo: jax.Array
  e_hi: jax.Array
  share: jax.Array     # C/(Q + C): e* = α + share·δ, δ = β − α
  q_share: jax.Array   # Q/(Q + C), not 1 − share: that would cancel
  slope: jax.Array     # de*/dd = 1 − share·(a − 1)
  first_e: jax.Array   # the e bound e* meets first as d grows
  second_e: jax.Array
  inv_slope: jax.Array
  free_gain: jax.Array  # the free piece's stationary d per unit of a(ξ0 − p)
  inv_fixed: jax.Array  # 1/(Q + R + C A²), A = 2 − a: the pieces with e at a bound
  curv: jax.Array      # (4, 2) V'' for (e, d) free/free, free/bound, bound/free, bound/bound


class _Inner(NamedTuple):
  d: jax.Array     # (2,)
  e: jax.Array     # (2,)
  cost: jax.Array  # (2,) V per axis
  grad: jax.Array  # (2,) dV/dp
  curv: jax.Array  # (2,) d²V/dp² on the current piece


def _safe_div(num, den):
  return num / jnp.where(den > 0, den, 1.0)


def _reduce(problem: StepProblem) -> _Reduced:
  Q, R, C = problem.Q, problem.R, problem.C
  a = jnp.exp(problem.omega * problem.swing_time)
  A = 2.0 - a
  twice = 2.0 * problem.stance
  e_lo, e_hi = problem.step_min + twice, problem.step_max + twice
  share = _safe_div(C, Q + C)
  slope = 1.0 - share * (a - 1.0)
  rising = slope > 0
  W = _safe_div(Q * C, Q + C)  # the weight of δ once e is free
  free_den = W * (a - 1.0) ** 2 + R
  # Each V'' is a ratio of sums of squares, free of cancellation.
  curv = jnp.stack([
      2.0 * a**2 * _safe_div(W * R, free_den),
      2.0 * W * a**2 * jnp.ones_like(R),
      2.0 * _safe_div(4.0 * Q * R + (Q + R) * C * A**2, Q + R + C * A**2),
      2.0 * (4.0 * Q + C * A**2)])
  return _Reduced(
      Q, R, C, a, problem.xi0, -problem.cmp_offset_max, problem.cmp_offset_max, e_lo, e_hi,
      share=share, q_share=_safe_div(Q, Q + C), slope=slope,
      first_e=jnp.where(rising, e_lo, e_hi), second_e=jnp.where(rising, e_hi, e_lo),
      inv_slope=1.0 / jnp.where(slope == 0, 1.0, slope),
      free_gain=_safe_div(W * (a - 1.0), free_den),
      inv_fixed=_safe_div(1.0, Q + R + C * A**2), curv=curv)


def _inner(m: _Reduced, p) -> _Inner:
  """Exact minimiser over the (d, e) boxes for a fixed CoP p, and V's derivatives.

  For fixed (p, d) the best e is the clamp of e* = α + C δ/(Q + C), a convex
  combination of α and β, δ = β − α = a(ξ0 − p) − (a − 1) d. What is left is
  a convex, piecewise-quadratic function J(d) with at most three pieces (e
  free, at e_lo, at e_hi), minimised exactly below.
  """
  Q, R, C, a = m.Q, m.R, m.C, m.a
  A = 2.0 - a
  u = m.xi0 - p
  e_star0 = 2.0 * p + m.share * a * u                 # e* at d = 0

  def residuals(d, e):  # r1 and r3
    return e - d - 2.0 * p, a * (u - d) + 2.0 * (p + d) - e

  def clamped_e_min(e_b):  # the stationary d of the piece with e fixed at e_b
    m1, m3 = residuals(0.0, e_b)
    return (Q * m1 - C * A * m3) * m.inv_fixed

  # J(d) is convex; its slope J'(d) = 2(−Q r1 + R d + A C r3) at the two
  # breakpoints (where e is exactly at a bound) tells the piece holding the
  # unconstrained minimiser, whose stationary point is then exact. Clamping
  # to the d box keeps it exact, J being convex in d.
  flat = m.slope == 0
  first, second = (m.first_e - e_star0) * m.inv_slope, (m.second_e - e_star0) * m.inv_slope

  def dslope(d, e):
    r1, r3 = residuals(d, e)
    return -Q * r1 + R * d + A * C * r3

  free = m.free_gain * a * u
  left = (dslope(first, m.first_e) >= 0) & ~flat
  right = (dslope(second, m.second_e) <= 0) & ~flat
  middle = jnp.clip(free, first, second)  # the breakpoint itself if the piece is empty
  d = jnp.where(left, clamped_e_min(m.first_e),
                jnp.where(right, clamped_e_min(m.second_e), middle))
  # With de*/dd = 0, e* is a constant and the piece is fixed by where it lies.
  d = jnp.where(flat & (e_star0 < m.e_lo), clamped_e_min(m.e_lo),
                jnp.where(flat & (e_star0 > m.e_hi), clamped_e_min(m.e_hi), d))
  d = jnp.clip(d, m.d_lo, m.d_hi)
  e_star = e_star0 + m.slope * d
  e = jnp.clip(e_star, m.e_lo, m.e_hi)
  e_free = (e_star > m.e_lo) & (e_star < m.e_hi)
  d_free = (d > m.d_lo) & (d < m.d_hi)
  # Residuals r1, r3; with e free they are shares of δ, free of cancellation.
  delta = a * u - (a - 1.0) * d
  r1_clamped, r3_clamped = residuals(d, e)
  r1 = jnp.where(e_free, m.share * delta, r1_clamped)
  r3 = jnp.where(e_free, m.q_share * delta, r3_clamped)
  grad = 2.0 * (-2.0 * Q * r1 + A * C * r3)            # Danskin
  curv = jnp.where(e_free, jnp.where(d_free, m.curv[0], m.curv[1]),
                   jnp.where(d_free, m.curv[2], m.curv[3]))
  return _Inner(d, e, Q * r1**2 + R * d**2 + C * r3**2, grad, curv)


def _line_search(m: _Reduced, origin, direction, iterations, per_axis=False):
  """Minimises φ(t) = V(origin + t·direction) over t ∈ [0, 1], exactly.

  With `per_axis`, t is (2,) and each axis is its own search of V_k, V being
  separable: both run on the same `_inner` calls, for the price of one.

  φ is convex, C¹ and piecewise quadratic, so its slope φ' is monotone and
  piecewise linear. After the two ends, a bracketed root search on φ' takes
  the Newton step of the current piece when it stays inside the bracket
  (exact once the piece is the right one), else the secant of the bracket
  (exact once both ends share the root's piece), and bisects whenever two
  steps have not halved the bracket. A last Newton step makes the result a
  fixed point whose derivative is the implicit one. All `iterations + 4`
  evaluations run in one loop, one `_inner` each.

  Returns (t, the point, its `_Inner`).
  """
  dtype = origin.dtype
  zero = jnp.zeros(origin.shape if per_axis else origin.shape[:-1], dtype)

  def point(t):  # lines along the last axis; per_axis: each axis its own line
    return origin + (t if per_axis else t[..., None]) * direction
  last = iterations + 3
  tol = 64 * jnp.finfo(dtype).eps  # in t, which spans [0, 1]

  def body(k, state):
    t, lo, s_lo, c_lo, hi, s_hi, c_hi, width, width_before, s_0, s_1, _ = state
    inner = _inner(m, point(t))
    s, c = inner.grad * direction, inner.curv * direction**2
    if not per_axis:
      s, c = jnp.sum(s, axis=-1), jnp.sum(c, axis=-1)
    # k = 0 evaluates t = 0 and k = 1 t = 1; they start the bracket.
    s_0, s_1 = jnp.where(k == 0, s, s_0), jnp.where(k == 1, s, s_1)
    left = jnp.where(k == 0, True, jnp.where(k == 1, False, s < 0))
    lo, s_lo, c_lo = jnp.where(left, t, lo), jnp.where(left, s, s_lo), jnp.where(left, c, c_lo)
    hi, s_hi, c_hi = jnp.where(left, hi, t), jnp.where(left, s_hi, s), jnp.where(left, c_hi, c)

    def usable(x):  # strictly inside the bracket: a new point
      return (x > lo + tol) & (x < hi - tol)

    newton = t - s / jnp.where(c > 0, c, 1.0)
    # The two-tangent model: the tangent at lo up to where it meets the
    # tangent at hi, then that one. Exact with one kink between the ends.
    kink = (s_hi - s_lo + c_lo * lo - c_hi * hi) / jnp.where(c_lo != c_hi, c_lo - c_hi, 1.0)
    on_lo = (c_lo == c_hi) | (s_lo + c_lo * (kink - lo) >= 0)
    model = jnp.where(on_lo, lo - s_lo / jnp.where(c_lo > 0, c_lo, 1.0),
                      hi - s_hi / jnp.where(c_hi > 0, c_hi, 1.0))
    converged = (hi - lo <= tol) | ((c > 0) & (jnp.abs(newton - t) <= tol)) | (s == 0)
    stalled = (k >= 3) & (hi - lo > 0.5 * width_before)
    proposal = jnp.where((c > 0) & usable(newton), newton,
                         jnp.where((c_lo > 0) & (c_hi > 0) & usable(model), model, 0.5 * (lo + hi)))
    proposal = jnp.where(converged & (k >= 2), t, jnp.where(stalled, 0.5 * (lo + hi), proposal))
    in_bracket = (c > 0) & (newton >= lo - tol) & (newton <= hi + tol)
    width, width_before = hi - lo, width
    # The last evaluation: the Newton step, or an end when φ is monotone.
    final = jnp.where(in_bracket, jnp.clip(newton, 0.0, 1.0), t)
    final = jnp.where(s_0 >= 0, 0.0, jnp.where(s_1 <= 0, 1.0, final))
    t_next = jnp.where(k == 0, 1.0, jnp.where(k == last - 1, final, proposal))
    return (jnp.where(k == last, t, t_next), lo, s_lo, c_lo, hi, s_hi, c_hi, width, width_before,
            s_0, s_1, inner)

  inner0 = jax.tree.map(jnp.zeros_like, jax.eval_shape(lambda: _inner(m, origin)))
  state = (zero, zero, zero, zero, zero + 1.0, zero, zero, zero + 1.0, zero + 1.0, zero, zero,
           inner0)
  t, *_, inner = jax.lax.fori_loop(0, last + 1, body, state)
  return t, point(t), inner


def _pick(flag, a, b):
  return jax.tree.map(lambda x, y: jnp.where(flag, x, y), a, b)


@functools.partial(jax.jit, static_argnames=("iterations", "boundary"))
def _solve(problem: StepProblem, iterations: int = 10, boundary: str = "walk") -> StepPlan:
  dtype = jnp.result_type(problem.xi0)
  # Work relative to the stance point: smaller numbers, less float32 rounding.
  origin = problem.stance
  corners = polygon.fill_masked(problem.corners, problem.corner_mask) - origin
  xi0 = problem.xi0 - origin
  m = _reduce(problem._replace(xi0=xi0, stance=jnp.zeros_like(origin)))
  search = functools.partial(_line_search, m, iterations=iterations)

  n = corners.shape[0]
  rows = [corners[i] for i in range(n)]  # reductions over corners written out (XLA:CPU)
  lo, hi = functools.reduce(jnp.minimum, rows), functools.reduce(jnp.maximum, rows)
  edges = jnp.roll(corners, -1, axis=0) - corners
  if boundary == "all":
    # Every edge and both interior axes in one loop of N + 2 lines: the
    # fewest sequential steps, for the latency of one solve. Line k < 2
    # moves along axis k only, so axis k of its point is the interior's.
    _, points, inners = search(jnp.concatenate([jnp.stack([lo, lo]), corners]),
                               jnp.concatenate([jnp.diag(hi - lo), edges]))
    interior, at_interior = jax.tree.map(lambda x: jnp.diagonal(x[:2]), (points, inners))
    # The cheapest edge, chosen elementwise (no gather).
    row = lambda x, i: jax.tree.map(lambda y: y[i], x)
    p, inner = row(points, 2), row(inners, 2)
    for i in range(3, n + 2):
      better = inners.cost[i, 0] + inners.cost[i, 1] < inner.cost[0] + inner.cost[1]
      p, inner = jnp.where(better, points[i], p), _pick(better, row(inners, i), inner)
  elif boundary == "walk":
    # The interior candidate: V separates by axis, so a per-axis search over
    # the polygon's bounding box gives its minimiser there.
    _, interior, at_interior = search(lo, hi - lo, per_axis=True)

    # Otherwise the optimum lies on the boundary, on the chain of edges that
    # face the interior candidate, and V restricted to that chain is unimodal.
    # Walk it from the edge of the interior candidate's projection in V's local
    # metric: a minimiser at an edge's end points on to the neighbouring edge.
    # Zero-length (padding) edges come last, so the walk runs modulo the others.
    real = jnp.sum(jnp.sum(edges**2, axis=-1) > 0)
    metric = jnp.maximum(at_interior.curv, 1e-9 * m.curv[3] + 1e-30)
    edge = polygon.nearest_edge(interior, corners, metric)

    def walk(state):
      edge, best_p, best = state
      t, p, inner = search(corners[edge], edges[edge])
      better = jnp.sum(inner.cost) < jnp.sum(best.cost)
      step = jnp.where(t >= 1, 1, jnp.where(t <= 0, -1, 0))
      return (edge + step) % real, jnp.where(better, p, best_p), _pick(better, inner, best)

    state = (edge, interior, jax.tree.map(lambda x: jnp.full_like(x, jnp.inf), at_interior))
    for _ in range(min(n, _WALK)):
      state = walk(state)
    _, p, inner = state
  else:
    raise ValueError(f"boundary: expected one of {BOUNDARIES}, got {boundary!r}")
  inside = polygon.signed_distance(interior, corners) <= 0
  p = jnp.where(inside, interior, p)
  inner = _pick(inside, at_interior, inner)
  cost = inner.cost[0] + inner.cost[1]

  cmp0 = p + inner.d
  g = inner.grad
  gap = functools.reduce(jnp.maximum, [(p[0] - q[0]) * g[0] + (p[1] - q[1]) * g[1]
                                       for q in rows] + [0.0])
  weights = m.Q + m.R + m.C
  scale = (weights[0] + weights[1]) * jnp.maximum(*(hi - lo)) ** 2
  return StepPlan(
      cop=p + origin,
      cmp0=cmp0 + origin,
      cmpf=inner.e - cmp0 + origin,
      footstep=inner.e + origin,
      xi_f=m.a * (xi0 - cmp0) + cmp0 + origin,
      cost=cost,
      gap=gap,
      converged=gap <= jnp.finfo(dtype).eps ** (2 / 3) * (cost + scale),
      beta=polygon.cop_weights(p, corners),
  )


BOUNDARIES = ("walk", "all")


def solve_step(problem: StepProblem, iterations: int = 10, boundary: str = "walk") -> StepPlan:
  """Solves Eq. 11–14 for one problem (see the module docstring).

  Concrete inputs are checked first (`check_problem`); under `jit` or `vmap`
  the caller checks the batch with `check_problem` beforehand.

  Args:
    problem: a `StepProblem`, float32 or float64 (the plan has the same dtype).
    iterations: static budget of each line search (it makes iterations + 4
      evaluations); 10 solved every one of 12 000 random test problems exactly.
    boundary: static. "walk" (default, for batches): the interior search, then
      a walk of at most 3 edges, one after another: the fewest evaluations.
      "all": the interior and every edge in one loop of N + 2 lines: about 3×
      the work in a batch, but the fewest sequential steps, so the lowest
      latency of one jitted solve on a CPU.
  """
  if boundary not in BOUNDARIES:
    raise ValueError(f"boundary: expected one of {BOUNDARIES}, got {boundary!r}")
  leaves = jax.tree.leaves(problem)
  if not any(isinstance(x, jax.core.Tracer) for x in leaves):
    problem = check_problem(problem)
  return _solve(problem, iterations, boundary)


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
