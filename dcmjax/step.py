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
at convergence is the exact implicit derivative of the optimum.

Range. The search runs relative to the stance with lengths and weights divided
by powers of two (exact, so no digit of the plan changes) and with a capped at
a_cap = float_max^0.3 (4e11 in float32): a² would overflow float32 past
ωT ≈ 44, and J (up to ~1e57 m² at ωT = 50, ξ0 a kilometre away, C = 1e8) past
less. Above a_cap the capped plan differs by O(1/a_cap) relative where ξ0 is out
of reach; within reach float cannot resolve r_cmp,0 to the 1/a it needs anyway,
and the certificate, which uses the true a, says so. Where ξ0 lies in the
polygon and the step 2(ξ0 − stance) is allowed, the plan r_cop,0 = r_cmp,0 =
r_cmp,f = ξ0 zeroes every residual: optimal, and exact in float, it is returned
as is.

Certificate. It is computed at the plan as returned: the float numbers
(r_cop,0, r_cmp,0, r_cmp,f), with ξ_f from Eq. 10 and the true a. Per axis write
the residuals of Eq. 12 as r1 = r_cmp,f − r_cop,0, r2 = r_cmp,0 − r_cop,0 and
r3 = w + r_cmp,0 − r_cmp,f with w = a(ξ0 − r_cmp,0) (m): each is one or two float
operations on the plan, so cost = Σ Q r1² + R r2² + C r3² (m² times the weights'
units, the units of gap too) is accurate to a few ulps even at a = e^50, where
a(ξ0 − r_cmp,0) and r_cmp,0 − r_cmp,f are 1e21 apart. The lower bound on the
optimum J* is a partial Lagrangian dual:

  * the polygon is dualised, λ ≥ 0 on the one or two edges nearest the CoP
    (from the search's CoP slope, dJ/dr_cop,0 with the rest minimised out), and
    λᵀ(N r_cop − h) is evaluated with the exact edges at the plan;
  * with the CoP then free, each axis is a convex quadratic in the residual
    changes ρ over the CMP-offset box d and the step box s. In ρ the cost is
    Σ g_j ρ_j + w_j ρ_j² (diagonal, no a), and the boxes are δd = ρ2 and
    δs = ν·ρ with ν = (1 − 2b, 2b − 1, −2b), b = 1/a: no a there either. Its
    minimum is the least of its 9 faces' (d and s each free, at the lower or at
    the upper bound) whose minimisers lie in the box, each face's value a dual
    one, −Σ (g_j + μ ν_j)²/(4 w_j) − μ c, valid for any multiplier μ.

Everything is in differences from the plan, so nothing large cancels; the
rounding of the residuals (a's relative error, (ωT + 4)·u, included), of the
CoP's distances to the edges and of the gradient g is bounded explicitly, a
quarter of each w_j held back to absorb the last. gap = J − (lower bound) is
then an upper bound on J(plan) − J* in the precision used; and J* ≥ 0, so
gap ≤ J(plan) too. `converged` is

    gap ≤ 5e-4 · (cost − gap) + Σ_j w_j (16 ε L_j)²,

L_j the largest |position| in residual j (r_cmp,f, r_cop,0 for Q; r_cmp,0, r_cop,0
for R; r_cmp,0, r_cmp,f for C), ε the float's epsilon: 1e-3 relative with a
margin of 2, or each residual within 16 ulps of its own positions where J* = 0.
The floor does not grow with a: where float cannot place r_cmp,0 finely enough
for the C term (at ωT = 50 with ξ0 within reach the optimal r_cmp,0 lies ~1e-22 m
from ξ0) the plan is not converged.
Nor is one that violates a constraint by more than 16 ulps, whose J or gap does
not fit the float (then reported as its largest value), or with ωT ≥ 80. All
outputs are finite for finite input. J/σ² and the like are computed with one
power-of-two scale σ, so nothing overflows inside.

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
    swing_time_min, swing_time_max, timing_weight: optional, all three or none.
      Given, the swing time T is a decision variable too, in [swing_time_min,
      swing_time_max] (s), and the cost gains W (e^{ωT} − e^{ωT₀})², W =
      timing_weight (≥ 0, the cost's units per unit of e^{ωT} squared), T₀ =
      swing_time (see `solve`).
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
  swing_time_min: Optional[jax.Array] = None
  swing_time_max: Optional[jax.Array] = None
  timing_weight: Optional[jax.Array] = None


class StepPlan(NamedTuple):
  """A solution of Eq. 11–14 with its certificate.

  Attributes:
    cop: (2,) r_cop,0, m.
    cmp0: (2,) r_cmp,0, m.
    cmpf: (2,) r_cmp,f, m.
    footstep: (2,) the recovery footstep, m.
    xi_f: (2,) DCM at heel strike (Eq. 10), m.
    cost: () J of Eq. 12 at this plan (ξ_f by Eq. 10), plus the timing term where the
      swing time is a variable; the float's largest value where it does not fit.
    gap: () an upper bound on cost − J*, the optimal cost, in the precision used
      (see the module docstring); the float's largest value where it does not fit.
    converged: () bool: the plan is feasible and optimal to 1e-3 relative, or to
      rounding where J* = 0 (the module docstring has the test), for its swing time.
    beta: (N,) CoP weights on the corners (Eq. 13).
    swing_time: () T, s: the problem's, or the one chosen where it is a variable.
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
  swing_time: jax.Array


class _Reduced(NamedTuple):
  """J per axis in z = (p, d, e), relative to the stance point:

  r1 = e − α,  α = d + 2p                 (r_cmp,f − r_cop,0, weight Q)
  r2 = d                                  (r_cmp,0 − r_cop,0, weight R)
  r3 = β − e,  β = a(ξ0 − p − d) + 2(p + d)  (ξ_f − r_cmp,f, weight C)

  Fields are (2,) arrays over x, y; a = e^{ωT} is a scalar (capped by the
  caller, see `_search`). Everything below is written so that float32 loses
  no digits to cancellation: the weights are badly scaled (1e-3..10 times a²
  up to ~600) in practice. The fields after the box bounds depend on the
  weights and a only, so `_reduce` computes them once for all of a solve's
  `_inner` calls.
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


def _reduce(problem: StepProblem, a) -> _Reduced:
  Q, R, C = problem.Q, problem.R, problem.C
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


def _search(m: _Reduced, corners, iterations: int, boundary: str):
  """The CoP minimising V over the polygon `corners` (N, 2) and its `_Inner`."""
  search = functools.partial(_line_search, m, iterations=iterations)
  n = corners.shape[0]
  lo, hi = polygon.bounds(corners)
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
  return jnp.where(inside, interior, p), _pick(inside, at_interior, inner)


def _power_of_two_above(x):
  """A power of two in (x, 4x] for finite x > 0: dividing by it loses no digits.

  The exponent bits of x, plus one: cheaper than frexp and ldexp on XLA:CPU.
  """
  info = jnp.finfo(x.dtype)
  bits = jnp.dtype(f"int{info.bits}")
  mantissa = info.nmant
  exponent = jax.lax.bitcast_convert_type(x, bits) >> mantissa
  exponent = jnp.minimum(exponent + 1, 2 * info.maxexp - 2)   # stays finite
  return jax.lax.bitcast_convert_type(exponent << mantissa, x.dtype)


def _growth(problem: StepProblem):
  """(ωT, a = e^{ωT}, 1/a), with a kept finite: e^{ωT} overflows float32 past ωT ≈ 88."""
  dtype = jnp.result_type(problem.xi0)
  omega_t = problem.omega * problem.swing_time
  largest = float(np.log(np.finfo(dtype).max)) - 1.0
  return omega_t, jnp.exp(jnp.minimum(omega_t, largest)), jnp.exp(-omega_t)


def _normalised(problem: StepProblem, corners):
  """The problem relative to the stance, lengths and weights divided by powers of two.

  The plan scales exactly with the lengths and does not depend on the
  weights' scale, so this changes no digit of it; it keeps J, V'' and the
  slopes of `_line_search` inside float32's range (J up to ~1e50 m² at ωT = 50,
  ξ0 a kilometre away). Returns (problem, corners, length, origin, weight).
  """
  origin = problem.stance
  xi0 = problem.xi0 - origin
  corners = corners - origin
  sg = jax.lax.stop_gradient
  tiny = jnp.finfo(xi0.dtype).tiny
  extent = functools.reduce(jnp.maximum, [
      jnp.max(jnp.abs(sg(xi0))), jnp.max(jnp.abs(sg(corners))),
      jnp.max(sg(problem.cmp_offset_max)), jnp.max(jnp.abs(sg(problem.step_min))),
      jnp.max(jnp.abs(sg(problem.step_max)))])
  length = _power_of_two_above(jnp.maximum(extent, tiny))
  weight = _power_of_two_above(jnp.maximum(sg(jnp.max(jnp.stack(
      [problem.Q, problem.R, problem.C]))), tiny))
  scaled = problem._replace(
      xi0=xi0 / length, stance=jnp.zeros_like(origin), corners=corners / length,
      cmp_offset_max=problem.cmp_offset_max / length, step_min=problem.step_min / length,
      step_max=problem.step_max / length, Q=problem.Q / weight, R=problem.R / weight,
      C=problem.C / weight)
  return scaled, corners / length, length, origin, weight


# --- The certificate ---------------------------------------------------------------------
#
# In the box coordinates (p, d, s) of one axis, p = r_cop,0, d = r_cmp,0 − r_cop,0 and
# s = footstep − stance, the residuals of Eq. 12 are r = M (p, d, s) + const with
#
#   M = [[−2, −1, 1], [0, 1, 0], [A, A, −1]],   A = 2 − a,   det M = a,
#
# and M⁻¹ = [[−b, b − 1, −b], [0, 1, 0], [1 − 2b, 2b − 1, −2b]], b = 1/a ∈ (0, 1]. A move
# of the plan moves the residuals by ρ = M δ, and back: δp = κ·ρ, δd = ρ2, δs = ν·ρ with
# κ = (−b, b − 1, −b) and ν = (1 − 2b, 2b − 1, −2b), both free of a. Everything below is
# elementwise on (2,) per-axis arrays, with sums over residuals and faces written out:
# XLA:CPU runs reductions over small trailing axes as separate, slow kernels under vmap.

TOLERANCE = 5e-4    # converged: gap ≤ TOLERANCE · (cost − gap) + the rounding floor
FLOOR_ULPS = 16     # the rounding floor: each residual moved by this many ulps of its positions


def _ratio(num, den):
  """num/den for den ≥ 0, with 0/0 = 0 and x/0 = ±inf (an unbounded direction)."""
  safe = jnp.where(den > 0, den, 1.0)
  return jnp.where(den > 0, num / safe, jnp.where(num == 0, 0.0, jnp.sign(num) * jnp.inf))


def _box_minimum(g, w, b, box, tol):
  """A lower bound on min over p ∈ ℝ, d ∈ [d_lo, d_hi], s ∈ [s_lo, s_hi] of Σ_j g_j ρ_j + w_j ρ_j².

  ρ = M δ (see above); g, w per residual j, (2,) per axis; box = (d_lo, d_hi,
  s_lo, s_hi), tol = (d, s). A convex quadratic's minimum over a box is the
  least of its faces' minima whose minimisers lie in the box (to `tol`): 9
  faces, d and s each free, at its lower or at its upper bound; p is free. On a
  face ρ2 = δd is pinned where d is fixed, and ν·ρ = δs is one constraint where
  s is fixed, whose minimum is the dual value −Σ (g_j + μ ν_j)²/(4 w_j) − μ c: a
  lower bound for any μ, so rounding in μ costs tightness, not validity. A zero
  weight leaves its ρ_j free, unbounded unless ν pins it: such a face is −inf,
  or left out where the unbounded ρ_j moves a free d or s out of the box.
  Returns (2,); −inf where no face counts.
  """
  u = 0.5 * jnp.finfo(g[0].dtype).eps
  tiny = jnp.finfo(g[0].dtype).tiny
  nu = (1 - 2 * b, 2 * b - 1, -2 * b)
  d_lo, d_hi, s_lo, s_hi = box
  zero = [wj == 0 for wj in w]
  half_inv = [jnp.where(z, 0.0, 0.5 / jnp.where(z, 1.0, wj)) for z, wj in zip(zero, w)]

  def minimise(h, j):
    """argmin and min of h ρ + w_j ρ²: −h/(2w), −h²/(4w); a zero weight: 0 or ∓inf."""
    unbounded = zero[j] & (h != 0)
    rho = jnp.where(unbounded, -jnp.sign(h) * jnp.inf, -h * half_inv[j])
    return rho, jnp.where(unbounded, -jnp.inf, -0.5 * h * h * half_inv[j])

  free = [minimise(g[j], j) for j in range(3)]
  # A zero-weight residual that ν meets is fixed by the constraint ν·ρ = c, and fixes
  # μ = −g_j/ν_j (the first such j).
  pins = [z & (n != 0) for z, n in zip(zero, nu)]

  def first_pin(idx):
    taken, mu, firsts = False, 0.0, {}
    for j in idx:
      firsts[j] = pins[j] & ~taken
      taken = taken | pins[j]
      mu = jnp.where(firsts[j], -g[j] / jnp.where(firsts[j], nu[j], 1.0), mu)
    nu_first = sum(jnp.where(firsts[j], nu[j], 0.0) for j in idx)
    return taken, mu, firsts, jnp.where(taken, nu_first, 1.0)

  pin_d_free, pin_d_fixed = first_pin([0, 1, 2]), first_pin([0, 2])
  spread13 = nu[0]**2 * 2 * half_inv[0] + nu[2]**2 * 2 * half_inv[2]
  pull13 = nu[0] * g[0] * 2 * half_inv[0] + nu[2] * g[2] * 2 * half_inv[2]
  spread2, pull2 = nu[1]**2 * 2 * half_inv[1], nu[1] * g[1] * 2 * half_inv[1]
  best = None
  for d_pin in (None, d_lo, d_hi):
    idx = [0, 1, 2] if d_pin is None else [0, 2]
    const = 0.0 if d_pin is None else d_pin * (g[1] + w[1] * d_pin)
    for c in (None, s_lo, s_hi):
      if c is None:
        rho = {j: free[j][0] for j in idx}
        terms = [free[j][1] for j in idx]
        value = sum(terms) + const
        size = jnp.abs(const)
      else:
        pinned, mu_pin, firsts, nu_first = pin_d_free if d_pin is None else pin_d_fixed
        if d_pin is not None:
          c = c - nu[1] * d_pin
        spread = spread13 + (spread2 if d_pin is None else 0.0)
        pull = pull13 + (pull2 if d_pin is None else 0.0)
        mu = jnp.where(pinned, mu_pin, -(2 * c + pull) / jnp.maximum(spread, tiny))
        rho, terms = {}, []
        for j in idx:
          rho[j], term = minimise(jnp.where(firsts[j], 0.0, g[j] + mu * nu[j]), j)
          terms.append(term)
        # The pinned ρ_j closes the constraint; its term g_j ρ_j is exact up to μ's
        # rounding.
        solved = (c - sum(jnp.where(firsts[j], 0.0, nu[j] * rho[j]) for j in idx)) / nu_first
        for j in idx:
          rho[j] = jnp.where(firsts[j], solved, rho[j])
        value = sum(terms) + const - mu * c
        size = (jnp.abs(const) + jnp.abs(mu * c)
                + jnp.where(pinned, jnp.abs(mu * nu_first * solved), 0.0))
      value = value - 8 * u * (size - sum(terms))
      ok = True
      if d_pin is None:
        ok = (rho[1] >= d_lo - tol[0]) & (rho[1] <= d_hi + tol[0])
      if c is None:
        d_move = rho[1] if d_pin is None else d_pin
        ds = nu[0] * rho[0] + nu[1] * d_move + nu[2] * rho[2]
        ok = ok & (ds >= s_lo - tol[1]) & (ds <= s_hi + tol[1])
      face = jnp.where(ok & ~jnp.isnan(value), value, jnp.inf)
      best = face if best is None else jnp.minimum(best, face)
  return jnp.where(best == jnp.inf, -jnp.inf, best)


def _max2(x):
  return jnp.maximum(x[0], x[1])


def _two_difference(a, b):
  """a − b as hi + lo exactly (Knuth's TwoSum: additions only, so fused multiply-adds
  cannot break it)."""
  s = a - b
  v = s - a
  return s, (a - (s - v)) - (b + v)


def _split(x):
  """x = hi + lo exactly, hi with half the significand: a product of two his is exact."""
  info = jnp.finfo(x.dtype)
  bits = jnp.dtype(f"int{info.bits}")
  keep = ~((1 << ((info.nmant + 2) // 2)) - 1)
  hi = jax.lax.bitcast_convert_type(jax.lax.bitcast_convert_type(x, bits) & keep, x.dtype)
  return hi, x - hi


def _cross_from_corners(cop, q0, q1):
  """cross(cop − q0, cop − q1), m², to ~u of itself plus 2^-8 u |cop − q0| |cop − q1|.

  The CoP's distance inside an edge times its length. For a CoP on the edge the
  two products cancel; the plain formula rounds by ~u |v1| |v2|, which a large
  multiplier turns into the whole gap. Returns (value, bound on its error).
  """
  u = 0.5 * jnp.finfo(cop.dtype).eps
  (ax, ax_lo), (ay, ay_lo) = _two_difference(cop[0], q0[0]), _two_difference(cop[1], q0[1])
  (bx, bx_lo), (by, by_lo) = _two_difference(cop[0], q1[0]), _two_difference(cop[1], q1[1])
  (axh, axl), (ayh, ayl), (bxh, bxl), (byh, byl) = _split(ax), _split(ay), _split(bx), _split(by)
  main = axh * byh - ayh * bxh                                      # exact products
  rest = (axh * byl + axl * byh + axl * byl) - (ayh * bxl + ayl * bxh + ayl * bxl)
  low = (ax_lo * by - ay_lo * bx) + (ax * by_lo - ay * bx_lo)
  c = main + (rest + low)
  size = jnp.sqrt((ax * ax + ay * ay) * (bx * bx + by * by))
  return c, 3 * u * jnp.abs(c) + u * size / 256


def _certificate(problem: StepProblem, corners, omega_t, a, b, cop, cmp0, cmpf, slope):
  """(gap, converged) of the plan (cop, cmp0, cmpf): see the module docstring.

  `slope` (2,) is the search's dJ/dr_cop,0 with r_cmp,0 − r_cop,0 and the footstep
  minimised out, an estimate of the polygon's multipliers: any estimate keeps the
  bound valid, a good one makes it tight.
  """
  dtype = cop.dtype
  fin = jnp.finfo(dtype)
  u = 0.5 * fin.eps
  Q, R, C = problem.Q, problem.R, problem.C
  m, stance = problem.cmp_offset_max, problem.stance

  # 1. The plan's residuals (Eq. 10, 12), and bounds on their rounding here.
  r1, r2 = cmpf - cop, cmp0 - cop
  dx = problem.xi0 - cmp0
  w_dcm = jnp.where(dx == 0, 0.0, a * dx)       # a (ξ0 − r_cmp,0), m
  cf = cmp0 - cmpf
  r3 = w_dcm + cf
  da = (jnp.abs(omega_t) + 4) * u               # relative error of a: ωT rounded, then exp
  e1, e2 = u * jnp.abs(r1), u * jnp.abs(r2)
  e3 = u * (jnp.abs(r3) + jnp.abs(cf)) + (2 * u + da) * jnp.abs(w_dcm)

  # 2. The plan's d and s, and their boxes relative to it, widened by the rounding of
  #    d and s (a wider box only lowers the bound).
  d = r2
  s1, s2 = cmpf - stance, cmp0 - stance
  s = s1 + s2
  widen_d = u * (2 * m + 3 * jnp.abs(d))
  widen_s = u * (jnp.abs(s) + jnp.abs(s1) + jnp.abs(s2) + jnp.abs(cmpf) + jnp.abs(cmp0)
                 + 2 * jnp.abs(stance) + jnp.abs(problem.step_max - s)
                 + jnp.abs(problem.step_min - s))
  box = (-m - d - widen_d, m - d + widen_d, problem.step_min - s - widen_s,
         problem.step_max - s + widen_s)

  # 3. One scale σ, a power of two, for every length: J/σ² stays inside float's range.
  #    A zero-weight residual (a(ξ0 − r_cmp,0) with C = 0 can be 1e20) sets no scale;
  #    the box sets one only as far as its squares must stay finite.
  big = functools.reduce(jnp.maximum, [jnp.where(wj > 0, jnp.abs(rj), 0.0) for wj, rj in
                                       zip((Q, R, C), (r1, r2, r3))])
  box_scale = 1e-12 * functools.reduce(jnp.maximum, [jnp.abs(x) for x in box])
  sigma = _power_of_two_above(jnp.maximum(_max2(jnp.maximum(big, box_scale)), fin.tiny))
  r1, r2, r3, e1, e2, e3 = (jnp.where(wj > 0, x / sigma, 0.0) for wj, x in
                            zip((Q, R, C, Q, R, C), (r1, r2, r3, e1, e2, e3)))
  box = tuple(x / sigma for x in box)
  tol = (8 * u * (jnp.abs(box[0]) + jnp.abs(box[1])), 8 * u * (jnp.abs(box[2]) + jnp.abs(box[3])))

  # 4. The polygon, dualised: multipliers λ ≥ 0 on the one or two edges nearest the CoP
  #    from the search's CoP slope (at the rounded plan a stiff axis' slope would be
  #    mostly its rounding times its stiffness), and λᵀ(N p − h) at the plan with the
  #    exact edges: the CoP's distance inside each, to ~u of itself (`_cross_from_corners`).
  n = corners.shape[0]
  rows = [corners[i] for i in range(n)]
  inf = jnp.full((), jnp.inf, dtype)
  zero = jnp.zeros((), dtype)
  first = second = inf
  n1 = n2 = (zero, zero)
  ends1 = ends2 = (rows[0], rows[0])
  for i in range(n):
    q0, q1 = rows[i], rows[(i + 1) % n]
    ex, ey = q1[0] - q0[0], q1[1] - q0[1]
    length = jnp.sqrt(ex * ex + ey * ey)
    inv = jnp.where(length > 0, 1 / jnp.where(length > 0, length, 1.0), 0.0)
    normal = (ey * inv, -ex * inv)                         # outward, unit
    c = (cop[0] - q0[0]) * (cop[1] - q1[1]) - (cop[1] - q0[1]) * (cop[0] - q1[0])
    inside = jnp.where(length > 0, c * inv, jnp.inf)     # roughly: to choose the edges
    nearer = inside < first
    closer = ~nearer & (inside < second)
    pick = lambda new, one, two: jnp.where(nearer, one, jnp.where(closer, new, two))
    second = pick(inside, first, second)
    n2 = tuple(pick(x, y, z) for x, y, z in zip(normal, n1, n2))
    ends2 = tuple(pick(x, y, z) for x, y, z in zip((q0, q1), ends1, ends2))
    first = jnp.where(nearer, inside, first)
    n1 = tuple(jnp.where(nearer, x, y) for x, y in zip(normal, n1))
    ends1 = tuple(jnp.where(nearer, x, y) for x, y in zip((q0, q1), ends1))

  def distance(ends):
    q0, q1 = ends
    e = q1 - q0
    length = jnp.sqrt(e[0]**2 + e[1]**2)
    c, error = _cross_from_corners(cop, q0, q1)
    safe = jnp.where(length > 0, length, 1.0)
    return c / safe, (error + 4 * u * jnp.abs(c)) / safe

  first, first_err = distance(ends1)
  second, second_err = distance(ends2)
  force = -slope / sigma
  p_lo, p_hi = polygon.bounds(corners)
  extent = p_hi - p_lo
  near = 1e-4 * jnp.sqrt(extent[0]**2 + extent[1]**2) + 64 * u * (
      _max2(jnp.abs(cop)) + _max2(jnp.maximum(jnp.abs(p_lo), jnp.abs(p_hi))))
  det = n1[0] * n2[1] - n1[1] * n2[0]
  safe_det = jnp.where(det != 0, det, 1.0)
  lam1 = (force[0] * n2[1] - force[1] * n2[0]) / safe_det
  lam2 = (n1[0] * force[1] - n1[1] * force[0]) / safe_det
  two = (second <= near) & (jnp.abs(det) > 1e-3) & (lam1 >= 0) & (lam2 >= 0)
  # One edge: the λ that fits the force best where V is flattest, each axis weighed by
  # 1/V''(p), the curvature of J in p with d and s minimised out on their pieces (times
  # b², against overflow).
  at_d = m - jnp.abs(d) <= 1e-3 * m + 16 * u * (jnp.abs(cop) + jnp.abs(cmp0))
  at_s = jnp.minimum(box[3], -box[2]) <= 1e-3 * (box[3] - box[2]) + 2 * widen_s / sigma + tol[1]
  W = _safe_div(Q * C, Q + C)
  B = 1 - 2 * b
  curv_b = jnp.where(
      at_d, jnp.where(at_s, 2 * (4 * Q * b**2 + C * B**2), 2 * W),
      jnp.where(at_s, 2 * b**2 * (4 * Q * R * b**2 + (Q + R) * C * B**2)
                / jnp.maximum((Q + R) * b**2 + C * B**2, fin.tiny),
                2 * W * R / jnp.maximum(W * (1 - b)**2 + R * b**2, fin.tiny)))
  trust = 1 / jnp.maximum(curv_b, fin.tiny)

  def fit(normal, close):
    lam = ((trust[0] * force[0] * normal[0] + trust[1] * force[1] * normal[1])
           / jnp.maximum(trust[0] * normal[0]**2 + trust[1] * normal[1]**2, fin.tiny))
    return jnp.where(close, jnp.maximum(lam, 0.0), 0.0)

  def misfit(l1, l2):
    return sum(trust[k] * (force[k] - l1 * n1[k] - l2 * n2[k])**2 for k in range(2))

  # Both edges where their multipliers come out ≥ 0 (a corner), else the one edge, of
  # the two, that leaves the smaller misfit: at a corner whose multiplier on one edge
  # is ~0 the nearer edge need not be the one that carries the force.
  one1, one2 = fit(n1, first <= near), fit(n2, second <= near)
  use2 = misfit(0.0, one2) < misfit(one1, 0.0)
  lam1 = jnp.where(two, lam1, jnp.where(use2, 0.0, one1))
  lam2 = jnp.where(two, lam2, jnp.where(use2, one2, 0.0))
  g_poly = jnp.stack([lam1 * n1[0] + lam2 * n2[0], lam1 * n1[1] + lam2 * n2[1]])
  finite = lambda x: jnp.where(jnp.isfinite(x), x, 0.0)
  poly = (lam1 * finite(first + first_err) + lam2 * finite(second + second_err)) / sigma

  # 5. Per axis, the minimum over the box (p free) of the Lagrangian's change
  #    J(plan + δ) − J(plan) + g_poly δp = Σ_j g_j ρ_j + w_j ρ_j², g = 2 w r + g_poly κ.
  #    A quarter of the curvature is kept back for the rounding Δ of g, which costs at
  #    most Δ²/w_j, or Δ |ρ_j| over the box.
  weights = (Q, R, C)
  kappa = (-b, b - 1, -b)
  wr = tuple(wj * rj for wj, rj in zip(weights, (r1, r2, r3)))   # r_j, e_j are 0 where w_j is
  we = tuple(wj * ej for wj, ej in zip(weights, (e1, e2, e3)))
  g = tuple(2 * wrj + g_poly * kj for wrj, kj in zip(wr, kappa))
  delta = tuple(2 * wej + 4 * u * (2 * jnp.abs(wrj) + jnp.abs(g_poly * kj))
                + jnp.abs(g_poly) * b * da for wrj, wej, kj in zip(wr, we, kappa))
  box_minimum = _box_minimum(g, tuple(0.75 * wj for wj in weights), b, box, tol)
  # (The box for Δ keeps p in the polygon's bounding box: it needs no face enumeration.)
  span_p = _max2(jnp.maximum(jnp.abs(p_lo - cop), jnp.abs(p_hi - cop))) / sigma
  span_d = jnp.maximum(jnp.abs(box[0]), jnp.abs(box[1]))
  span_s = jnp.maximum(jnp.abs(box[2]), jnp.abs(box[3]))
  reach = (2 * span_p + span_d + span_s, span_d,
           jnp.abs(2 - a) * (span_p + span_d) + span_s)
  rounding = sum(jnp.minimum(_ratio(dj**2, wj), dj * rj)
                 for dj, wj, rj in zip(delta, weights, reach))
  cost = sum(wrj * rj for wrj, rj in zip(wr, (r1, r2, r3)))
  per_axis = rounding - jnp.minimum(box_minimum, 0.0) + 4 * da * cost
  gap = poly + per_axis[0] + per_axis[1]
  # J* ≥ 0, so J itself (rounded up) bounds J − J* too: the bound for a plan of zero
  # residuals.
  cost_hi = sum(wej * (2 * jnp.abs(rj) + ej) for wej, rj, ej in zip(we, (r1, r2, r3), (e1, e2, e3)))
  cost, cost_hi = cost[0] + cost[1], cost_hi[0] + cost_hi[1]
  gap = jnp.minimum(gap, cost * (1 + 4 * u + 4 * da) + cost_hi)

  # 6. The plan must meet the constraints to rounding, and the gap the tolerance plus
  #    the floor: each residual off by FLOOR_ULPS ulps of its largest position.
  scale = _max2(functools.reduce(jnp.maximum, [jnp.abs(x) for x in (cop, cmp0, cmpf, stance)]))
  slack = 16 * u * (scale + _max2(jnp.maximum(jnp.abs(p_lo), jnp.abs(p_hi))))
  fits = ((jnp.abs(d) <= m + slack) & (s >= problem.step_min - slack)
          & (s <= problem.step_max + slack))
  feasible = (first >= -slack) & fits[0] & fits[1]
  ulp = FLOOR_ULPS * fin.eps / sigma
  floor = (Q * (ulp * jnp.maximum(jnp.abs(cmpf), jnp.abs(cop)))**2
           + R * (ulp * jnp.maximum(jnp.abs(cmp0), jnp.abs(cop)))**2
           + C * (ulp * jnp.maximum(jnp.abs(cmp0), jnp.abs(cmpf)))**2)  # positions only, no a
  converged = (feasible & jnp.isfinite(gap) & jnp.isfinite(cost) & (omega_t < 80)
               & (gap <= TOLERANCE * jnp.maximum(cost - gap, 0.0) + floor[0] + floor[1]))
  gap = gap * sigma * sigma
  return jnp.where(jnp.isfinite(gap), jnp.maximum(gap, 0.0), fin.max), converged


@functools.partial(jax.jit, static_argnames=("iterations", "boundary"))
def solve(problem: StepProblem, iterations: int = 10, boundary: str = "walk") -> StepPlan:
  """`solve_step` without the Python-side checks, for use inside jit, vmap and grad.

  The entry point for traced callers (the controller): check the batch with
  `check_problem` beforehand. Arguments as for `solve_step`.

  With the swing time a variable (`StepProblem.swing_time_min` given) the cost
  F(T) = J*(T) + W (e^{ωT} − e^{ωT₀})², J*(T) the optimum at swing time T, is
  minimised over [swing_time_min, swing_time_max]: F and dF/dT (the envelope theorem's)
  at `TIMING_GRID` evenly spaced times (each an exact solve, with at least
  `TIMING_LINE_SEARCH` line-search iterations), then at most `TIMING_ITERATIONS` steps of
  a safeguarded secant search on dF/dT in a bracket about the least (`_solve_timing`),
  the plan that of the least F met. J*(T) need not be convex in T (nor in e^{ωT}: Eq. 10
  couples it with r_cmp,0), hence the grid. The certificate is the plan's at its swing
  time; derivatives hold the chosen T fixed.
  """
  if problem.swing_time_min is None:
    return _solve_fixed(problem, iterations, boundary)
  return _solve_timing(problem, iterations, boundary)


TIMING_GRID = 16        # swing times tried over [swing_time_min, swing_time_max]
TIMING_ITERATIONS = 12  # most steps of the search around the best of them (a bisection's
                        # worst case: the interval to 2e-10 of the window)
TIMING_TOLERANCE = 1e-9  # the search stops at this share of the window (float32: 16 ulps of
                         # it; at least 4 ulps of T)
TIMING_LINE_SEARCH = 16  # each solve's line-search budget at least this: a plan short of
                         # its optimum at one T would send the search astray


def _cell_minimum(grid, values, slopes):
  """Per grid cell [t_i, t_i+1]: the interior local minimum of the cubic through F and F' at
  its ends, as (its T, its value); the value inf where the cubic has none inside."""
  h = grid[1:] - grid[:-1]
  p0, p1, m0, m1 = values[:-1], values[1:], slopes[:-1] * h, slopes[1:] * h
  # The cubic's derivative in s ∈ [0, 1]: A s² + B s + m0; its minimum where 2 A s + B > 0.
  A = 6 * (p0 - p1) + 3 * (m0 + m1)
  B = -6 * (p0 - p1) - 4 * m0 - 2 * m1
  disc = B * B - 4 * A * m0
  root = jnp.sqrt(jnp.maximum(disc, 0.0))
  # The root where the second derivative 2 A s + B = ±root is positive, in a form free of
  # cancellation; a linear derivative (A = 0) has its root at −m0/B.
  s = jnp.where(B < 0, (-B + root) / jnp.where(A != 0, 2 * A, 1.0),
                2 * m0 / jnp.where(-B - root != 0, -B - root, 1.0))
  s = jnp.where(A == 0, -m0 / jnp.where(B != 0, B, 1.0), s)
  ok = (disc >= 0) & (s > 0) & (s < 1) & (2 * A * s + B > 0) & jnp.isfinite(s)
  s = jnp.where(ok, s, 0.5)
  cubic = (p0 * (1 + 2 * s) * (1 - s) ** 2 + m0 * s * (1 - s) ** 2
           + p1 * s * s * (3 - 2 * s) + m1 * s * s * (s - 1))
  return grid[:-1] + s * h, jnp.where(ok, cubic, jnp.inf)


def _solve_timing(problem: StepProblem, iterations, boundary) -> StepPlan:
  fixed = problem._replace(swing_time_min=None, swing_time_max=None, timing_weight=None)
  iterations = max(iterations, TIMING_LINE_SEARCH)
  dtype = jnp.result_type(problem.xi0)
  fin = jnp.finfo(dtype)
  tau = lambda t: _growth(fixed._replace(swing_time=t))[1]   # e^{ωT}, kept finite
  p = jax.lax.stop_gradient(fixed)   # the search: derivatives hold the chosen T fixed
  weight = jax.lax.stop_gradient(problem.timing_weight)
  nominal = tau(p.swing_time)

  def total(cost, a, w, a0):  # F = J + W (a − a0)², a zero weight no cost, kept finite
    return jnp.minimum(cost + jnp.where(w > 0, w * (a - a0) ** 2, 0.0), fin.max)

  def evaluate(t):
    """F(T) = J*(T) + W (e^{ωT} − e^{ωT₀})² and dF/dT, the envelope's: J*'s derivative in
    a = e^{ωT} is ∂J/∂a at the plan, Σ 2C r3 (ξ0 − r_cmp,0), r3 = ξ_f − r_cmp,f."""
    plan = _solve_fixed(p._replace(swing_time=t), iterations, boundary)
    a = tau(t)
    slope = jnp.sum(2 * p.C * (plan.xi_f - plan.cmpf) * (p.xi0 - plan.cmp0))
    slope = slope + jnp.where(weight > 0, 2 * weight * (a - nominal), 0.0)
    return (total(plan.cost, a, weight, nominal), jnp.nan_to_num(slope * p.omega * a),
            plan.gap)

  lo, hi = jax.lax.stop_gradient((problem.swing_time_min, problem.swing_time_max))
  grid = lo + (hi - lo) * jnp.linspace(0.0, 1.0, TIMING_GRID, dtype=dtype)
  values, slopes, gaps = jax.vmap(evaluate)(grid)
  k = jnp.argmin(values)
  near = lambda j: jnp.clip(j, 0, TIMING_GRID - 1)
  triple = (grid[near(k - 1)], grid[k], grid[near(k + 1)], values[k], slopes[k], gaps[k])
  # A dip inside a grid cell, which the grid's values miss where both of the cell's ends lie
  # above the grid's least: each cell's cubic through F and F' at its ends, its interior
  # minimum, and F at the cell's lowest one; lower than the grid's least, the cell is the
  # bracket.
  u, dip = _cell_minimum(grid, values, slopes)
  cell = jnp.argmin(dip)
  # A bracket (l, x, r), F(x) least of the three, so a local minimum in it; where F'(x) > 0
  # there is one in (l, x), else in (x, r). Each step probes that side: the secant root of
  # F' through x and w (the last other point) where it falls inside and at most half the
  # step before last (Brent's rule), else the side's midpoint; the probe replaces x or an
  # end, so the bracket keeps its property, and the bisections halve the side.
  # It stops where the side is 2 tol wide, or where F(x) is within x's gap of 0 (F ≥ 0:
  # x is then a least to the certificate's precision; F is flat there).
  # The loop's first pass (count −1) probes the dip instead, and starts the search from
  # the bracket it picks: one solve in the program for both.
  tol = jnp.maximum(max(TIMING_TOLERANCE, 16 * float(fin.eps)) * (hi - lo), 4 * fin.eps * hi)
  side_of = lambda x, g, l, r: (jnp.where(g > 0, l, x), jnp.where(g > 0, x, r))

  def bracket(fu, gu, gap_u):
    """The search's start, from the dip's probe: the cell where F there is below the
    grid's least, else the grid's least and its neighbours."""
    inside = (fu < values[k]) & jnp.isfinite(dip[cell])
    l, x, r, fx, gx, gap = [jnp.where(inside, y, z) for y, z in zip(
        (grid[cell], u[cell], grid[cell + 1], fu, gu, gap_u), triple)]
    far = jnp.where(gx > 0, l, r)   # the secant's second point: the side's far end
    g_far = jnp.where(inside, jnp.where(gx > 0, slopes[cell], slopes[cell + 1]),
                      jnp.where(gx > 0, slopes[near(k - 1)], slopes[near(k + 1)]))
    return dict(l=l, r=r, x=x, fx=fx, gx=gx, gap=gap, w=far, gw=g_far, before=hi - lo,
                last=hi - lo, count=jnp.zeros((), jnp.int32))

  start = {**bracket(*triple[3:]), "count": -jnp.ones((), jnp.int32)}

  def going(c):
    s0, s1 = side_of(c["x"], c["gx"], c["l"], c["r"])
    return (c["count"] < 0) | ((c["count"] < TIMING_ITERATIONS) & (s1 - s0 > 2 * tol)
                               & (c["fx"] > c["gap"]))

  def body(c):
    x, gx = c["x"], c["gx"]
    s0, s1 = side_of(x, gx, c["l"], c["r"])
    den = gx - c["gw"]
    secant = x - gx * (x - c["w"]) / jnp.where(den != 0, den, 1.0)
    take = ((den != 0) & (secant > s0) & (secant < s1)
            & (jnp.abs(secant - x) < 0.5 * c["before"]))
    u_next = jnp.where(take, secant, 0.5 * (s0 + s1))
    # At least `tol` from x, towards the side.
    toward = jnp.where(gx > 0, -1.0, 1.0).astype(dtype)
    u_next = jnp.where(jnp.abs(u_next - x) < tol, x + toward * tol, u_next)
    first = c["count"] < 0
    probe = jnp.where(first, u[cell], u_next)
    fu, gu, gap = evaluate(probe)
    better = fu <= c["fx"]
    left_of = probe < x
    l = jnp.where(better, jnp.where(left_of, c["l"], x), jnp.where(left_of, probe, c["l"]))
    r = jnp.where(better, jnp.where(left_of, x, c["r"]), jnp.where(left_of, c["r"], probe))
    searched = dict(l=l, r=r, x=jnp.where(better, probe, x),
                    fx=jnp.where(better, fu, c["fx"]), gx=jnp.where(better, gu, gx),
                    gap=jnp.where(better, gap, c["gap"]), w=jnp.where(better, x, probe),
                    gw=jnp.where(better, gx, gu),
                    before=jnp.where(take, c["last"], s1 - s0), last=jnp.abs(probe - x),
                    count=c["count"] + 1)
    return jax.tree.map(lambda a, b: jnp.where(first, a, b), bracket(fu, gu, gap), searched)

  best = jax.lax.while_loop(going, body, start)["x"]
  plan = _solve_fixed(fixed._replace(swing_time=best), iterations, boundary)
  return plan._replace(cost=total(plan.cost, tau(plan.swing_time), problem.timing_weight,
                                   tau(problem.swing_time)))


def _solve_fixed(problem: StepProblem, iterations, boundary) -> StepPlan:
  """The plan for the problem's own swing time (the module docstring)."""
  dtype = jnp.result_type(problem.xi0)
  fin = jnp.finfo(dtype)
  corners_abs = polygon.fill_masked(problem.corners, problem.corner_mask)
  omega_t, a, b = _growth(problem)
  scaled, corners, length, origin, weight = _normalised(problem, corners_abs)
  # Past a_cap the search would overflow; the capped problem's plan differs from the
  # true one by O(1/a_cap) relative where ξ0 is out of reach, and inside reach float
  # cannot resolve r_cmp,0 to 1/a anyway. The certificate below uses the true a.
  a_cap = float(np.finfo(dtype).max) ** 0.3
  m = _reduce(scaled, jnp.minimum(a, a_cap))
  p, inner = _search(m, corners, iterations, boundary)

  cmp0 = p + inner.d
  plan = [origin + length * x for x in (p, cmp0, inner.e, inner.e - cmp0)]
  # ξ0 in the polygon with the step 2(ξ0 − stance) allowed: the plan r_cop,0 = r_cmp,0 =
  # r_cmp,f = ξ0 zeroes every residual of Eq. 12, so it is optimal, and exact in float.
  xi0 = scaled.xi0
  n = corners.shape[0]
  inside = functools.reduce(jnp.logical_and, [
      (corners[(i + 1) % n, 0] - corners[i, 0]) * (xi0[1] - corners[i, 1])
      >= (corners[(i + 1) % n, 1] - corners[i, 1]) * (xi0[0] - corners[i, 0]) for i in range(n)])
  step_ok = (2 * xi0 >= scaled.step_min) & (2 * xi0 <= scaled.step_max)
  zero = inside & step_ok[0] & step_ok[1]
  exact = [problem.xi0, problem.xi0, 2 * problem.xi0 - origin, problem.xi0]
  cop, cmp0, footstep, cmpf = [jnp.where(zero, x, y) for x, y in zip(exact, plan)]

  dx = problem.xi0 - cmp0
  w_dcm = jnp.where(dx == 0, 0.0, a * dx)
  r3 = w_dcm + cmp0 - cmpf
  term = lambda w, r: jnp.where(w > 0, w * r**2, 0.0)   # a zero weight times 1e40 is no cost
  cost = jnp.sum(term(problem.Q, cmpf - cop) + term(problem.R, cmp0 - cop) + term(problem.C, r3))
  sg = jax.lax.stop_gradient
  slope = jnp.where(zero, 0.0, inner.grad * length * weight)   # dJ/dr_cop,0 at the search's CoP
  gap, converged = _certificate(sg(problem), sg(corners_abs), sg(omega_t), sg(a), sg(b),
                                sg(cop), sg(cmp0), sg(cmpf), sg(slope))
  finite = lambda x: jnp.clip(x, -fin.max, fin.max)
  return StepPlan(
      cop=cop, cmp0=cmp0, cmpf=cmpf, footstep=footstep, xi_f=finite(w_dcm + cmp0),
      cost=jnp.where(jnp.isfinite(cost), cost, fin.max), gap=gap,
      converged=converged & jnp.isfinite(cost),
      beta=polygon.cop_weights((cop - origin) / length, corners),
      swing_time=problem.swing_time)



BOUNDARIES = ("walk", "all")


def solve_step(problem: StepProblem, iterations: int = 10, boundary: str = "walk") -> StepPlan:
  """Solves Eq. 11–14 for one problem (see the module docstring).

  Concrete inputs are checked first (`check_problem`); under `jit` or `vmap`
  the caller checks the batch with `check_problem` beforehand, or calls `solve`.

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
  return solve(problem, iterations, boundary)


_VECTORS = ("xi0", "stance", "cmp_offset_max", "step_min", "step_max", "Q", "R", "C")
_TIMING = ("swing_time_min", "swing_time_max", "timing_weight")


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
  timing = [name for name in _TIMING if fields[name] is not None]
  if timing and len(timing) < len(_TIMING):
    missing = [name for name in _TIMING if fields[name] is None]
    raise ValueError(f"{missing[0]}: the swing time is a variable only with all of "
                     f"{', '.join(_TIMING)} given")
  values = {}
  for name, value in fields.items():
    if name == "corner_mask" or value is None:
      continue
    try:
      values[name] = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
      raise ValueError(f"{name}: not a numeric array") from None
    if not np.all(np.isfinite(values[name])):
      raise ValueError(f"{name}: contains NaN or inf")
  batch = values["omega"].shape
  for name in ("swing_time",) + tuple(timing):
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
  if timing:
    if np.any(values["swing_time_min"] <= 0):
      raise ValueError("swing_time_min: must be > 0")
    if np.any(values["swing_time_min"] > values["swing_time_max"]):
      raise ValueError("swing_time_min: exceeds swing_time_max")
    if np.any(values["timing_weight"] < 0):
      raise ValueError("timing_weight: must be ≥ 0")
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
  numbers = {k: v for k, v in fields.items() if k != "corner_mask" and v is not None}
  dtype = jnp.result_type(*[jnp.asarray(v) for v in numbers.values()])
  if not jnp.issubdtype(dtype, jnp.floating):
    dtype = jnp.result_type(float)
  cast = {k: jnp.asarray(v, dtype) for k, v in numbers.items()}
  return StepProblem(**cast, corner_mask=None if mask is None else jnp.asarray(mask))
