"""The step QP's certificate in float32, against an independent float64 optimum.

`solve_step` runs in float32 on extreme but valid problems (weights 0..1e8 with
exact zeros, e^{ωT} up to e^{50}, ξ0 up to a kilometre away, zero CMP boxes,
point step boxes, a stance 10 m from the origin) and on the paper's ranges.

The reference enumerates active sets in float64 in the variables (r_cop,0, w,
footstep), w = e^{ωT}(ξ0 − r_cmp,0), r_cmp,0 = ξ0 − w e^{−ωT}: there every
coefficient of the residuals and constraints is bounded, so it stays exact at
e^{50} (in the usual variables the cost's Hessian reaches 1e51 and quadprog
fails). On the paper's ranges it is checked against quadprog.

The measure. A plan is its float32 (r_cop,0, r_cmp,0, r_cmp,f); its cost J
(Eq. 10, 12) is evaluated in float64 at exactly those numbers, and J* is the
reference optimum. The plan is optimal when

    J − J* ≤ 1e-3 J* + Σ_j w_j (64 ε L_j)²,   ε = 2^-23,

L_j the largest |position| in residual j at the reference optimum (r_cmp,f and
r_cop,0 for Q, r_cmp,0 and r_cop,0 for R, r_cmp,0 and r_cmp,f for C): the floor is
the cost of moving each residual by 64 float32 ulps of its own positions, for
J* = 0. It does not grow with e^{ωT}: where float32 cannot place r_cmp,0 finely
enough for the C term, the solver must say so.
"""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import polygon
from dcmjax.step import StepProblem, check_problem, solve_step
from reference import random_polygon, random_problem, solve_quadprog

EPS32 = float(np.finfo(np.float32).eps)
MAX32 = float(np.finfo(np.float32).max)
N_EXTREME = 200
N_PAPER = 60

# --- The reference -----------------------------------------------------------------------

_STATES = np.array(list(itertools.product(range(3), repeat=4)))  # d_x, d_y, e_x, e_y: free/lo/hi


def _f64(problem, name):
  return np.asarray(problem[name], np.float64)


def _candidates(problem):
  """E x = h for every face of polygon × CMP box × step box; x = (p, w, e), 6 in all.

  p = r_cop,0 − stance and e = footstep − stance, per axis. Faces of the polygon:
  the interior, each edge (row 0) and each corner (rows 0, 1). Rows 2, 3: the CMP
  offset d = ξ0 − stance − w/a − p at a bound; rows 4, 5: e at a bound.
  """
  stance = _f64(problem, "stance")
  q = _f64(problem, "corners") - stance
  n = len(q)
  b = np.exp(-_f64(problem, "omega") * _f64(problem, "swing_time"))
  u0 = _f64(problem, "xi0") - stance
  m, lo, hi = (_f64(problem, k) for k in ("cmp_offset_max", "step_min", "step_max"))
  faces = 1 + 2 * n
  E = np.zeros((faces, len(_STATES), 6, 6))
  h = np.zeros((faces, len(_STATES), 6))
  valid = np.zeros((faces, len(_STATES), 6), bool)
  edges = np.roll(q, -1, axis=0) - q
  E[1:n + 1, :, 0, 0], E[1:n + 1, :, 0, 1] = -edges[:, None, 1], edges[:, None, 0]
  h[1:n + 1, :, 0] = (-edges[:, 1] * q[:, 0] + edges[:, 0] * q[:, 1])[:, None]
  valid[1:n + 1, :, 0] = True
  E[n + 1:, :, 0, 0] = E[n + 1:, :, 1, 1] = 1.0
  h[n + 1:, :, 0], h[n + 1:, :, 1] = q[:, None, 0], q[:, None, 1]
  valid[n + 1:, :, :2] = True
  for k in range(2):
    ds, es = _STATES[:, k], _STATES[:, 2 + k]
    E[:, :, 2 + k, k] = np.where(ds > 0, -1.0, 0.0)       # −p − w/a = ∓m − u0
    E[:, :, 2 + k, 2 + k] = np.where(ds > 0, -b, 0.0)
    h[:, :, 2 + k] = np.where(ds > 0, np.where(ds == 1, -m[k], m[k]) - u0[k], 0.0)
    valid[:, :, 2 + k] = ds > 0
    E[:, :, 4 + k, 4 + k] = np.where(es > 0, 1.0, 0.0)
    h[:, :, 4 + k] = np.where(es == 1, lo[k], np.where(es == 2, hi[k], 0.0))
    valid[:, :, 4 + k] = es > 0
  data = dict(b=b, u0=u0, m=m, lo=lo, hi=hi, q=q, edges=edges, stance=stance,
              W=np.concatenate([_f64(problem, k) for k in ("Q", "R", "C")]))
  count = faces * len(_STATES)
  return E.reshape(count, 6, 6), h.reshape(count, 6), valid.reshape(count, 6), data


def _eliminate(E, h, valid):
  """Gauss–Jordan on E x = h, as x = x0 + T z, pivoting on p first, then e, then w.

  w enters the CMP box rows as w/a, so a row that also holds p eliminates p
  (p = … − w/a) rather than w (w = a(…) would multiply p's rounding by e^{50});
  w is solved for only where p is fixed already.
  """
  E, h = E.copy(), h.copy()
  count = E.shape[0]
  used, pivot = ~valid, np.zeros((count, 6), bool)
  pivot_row = np.zeros((count, 6), int)
  at = np.arange(count)
  for group in (np.array([0, 1]), np.array([4, 5]), np.array([2, 3])):
    for _ in range(len(group)):
      size = np.where(used[:, :, None] | pivot[:, None, group], 0.0, np.abs(E[:, :, group]))
      flat = size.reshape(count, -1)
      best = np.argmax(flat, axis=1)
      go = flat[at, best] > 0
      r, c = best // len(group), group[best % len(group)]
      scale = np.where(go, E[at, r, c], 1.0)
      E[at, r] /= scale[:, None]
      h[at, r] /= scale
      factor = np.where(go[:, None], E[at, :, c], 0.0)
      factor[at, r] = 0.0
      E -= factor[:, :, None] * E[at, r][:, None, :]
      h -= factor * h[at, r][:, None]
      used[at, r] |= go
      pivot[at, c] |= go
      pivot_row[at, c] = np.where(go, r, pivot_row[at, c])
  consistent = ~np.any(valid & ~used & (np.abs(h) > 1e-12), axis=1)
  x0, T = np.zeros((count, 6)), np.zeros((count, 6, 6))
  for c in range(6):
    row = E[at, pivot_row[:, c]]
    x0[:, c] = np.where(pivot[:, c], h[at, pivot_row[:, c]], 0.0)
    T[:, c, :] = np.where(pivot[:, c, None], -row * ~pivot, 0.0)
    T[:, c, c] = np.where(pivot[:, c], 0.0, 1.0)
  return x0, T, consistent


def _reference_chunk(problems):
  cands = [_candidates(p) for p in problems]
  sizes = [c[0].shape[0] for c in cands]
  E, h, valid = (np.concatenate([c[i] for c in cands]) for i in range(3))
  data = [c[3] for c in cands]
  which = np.repeat(np.arange(len(problems)), sizes)
  x0, T, consistent = _eliminate(E, h, valid)
  b, u0, W, m, lo, hi = (np.array([d[k] for d in data])[which]
                         for k in ("b", "u0", "W", "m", "lo", "hi"))
  # Residuals r = M x + r0 (rows r1x, r1y, r2x, r2y, r3x, r3y):
  #   r1 = e − u0 + b w − p,  r2 = u0 − b w − p,  r3 = (1 − 2b) w + 2 u0 − e.
  count = len(which)
  M, r0 = np.zeros((count, 6, 6)), np.zeros((count, 6))
  for k in range(2):
    M[:, k, k], M[:, k, 2 + k], M[:, k, 4 + k] = -1.0, b, 1.0
    M[:, 2 + k, k], M[:, 2 + k, 2 + k] = -1.0, -b
    M[:, 4 + k, 2 + k], M[:, 4 + k, 4 + k] = 1.0 - 2.0 * b, -1.0
    r0[:, k], r0[:, 2 + k], r0[:, 4 + k] = -u0[:, k], u0[:, k], 2.0 * u0[:, k]
  # The least-squares minimiser over each face's free directions, columns scaled to one
  # (w's and p's differ by up to e^{50}); pinv takes the least-norm one where a zero
  # weight leaves a direction free (a lower face then holds the minimum too).
  root = np.sqrt(W)
  A = root[:, :, None] * (M @ T)
  y = -root * (np.einsum("bij,bj->bi", M, x0) + r0)
  norms = np.linalg.norm(A, axis=1)
  scale = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
  z = scale * np.einsum("bij,bj->bi", np.linalg.pinv(A * scale[:, None, :]), y)
  x = x0 + np.einsum("bij,bj->bi", T, z)
  residual = np.einsum("bij,bj->bi", M, x) + r0
  cost = np.sum(W * residual**2, axis=1)
  p, w, e = x[:, :2], x[:, 2:4], x[:, 4:]
  d = u0 - b[:, None] * w - p
  # Each constraint holds to the rounding of its own terms: a face's point solves its
  # active constraints to ~1e-16 of them, and one outside another by more is no
  # feasible point.
  rel = 1e-12
  feasible = consistent & np.all(
      np.abs(d) <= m + rel * (np.abs(u0) + np.abs(b[:, None] * w) + np.abs(p) + m), axis=1)
  slack = rel * (np.abs(e) + np.abs(lo) + np.abs(hi))
  feasible &= np.all((e >= lo - slack) & (e <= hi + slack), axis=1)
  results, start = [], 0
  for k, dd in enumerate(data):
    part = slice(start, start + sizes[k])
    start += sizes[k]
    q, edges, pp = dd["q"], dd["edges"], p[part]
    cross = edges[None, :, 0] * (pp[:, None, 1] - q[None, :, 1]) - edges[None, :, 1] * (
        pp[:, None, 0] - q[None, :, 0])
    reach = np.abs(pp[:, None, :] - q[None]).sum(-1) + np.abs(q).sum(-1)[None]
    ok = feasible[part] & np.all(
        cross >= -rel * np.linalg.norm(edges, axis=1)[None] * reach, axis=1)
    index = np.nonzero(ok)[0]
    best = index[np.argmin(cost[part][index])]
    cmp0 = dd["u0"] - dd["b"] * w[part][best] + dd["stance"]
    footstep = e[part][best] + dd["stance"]
    results.append(dict(cost=float(cost[part][best]), cop=pp[best] + dd["stance"], cmp0=cmp0,
                        cmpf=footstep - cmp0 + dd["stance"], footstep=footstep))
  return results


def reference(problems, chunk=40):
  """The optimum of each problem (dicts of StepProblem fields), float64: cost and plan."""
  return sum((_reference_chunk(problems[i:i + chunk]) for i in range(0, len(problems), chunk)),
             [])


# --- Problems ----------------------------------------------------------------------------


def extreme_problem(rng):
  """A valid problem at the edges of every range, float32."""
  n = int(rng.integers(3, 9))
  stance = rng.uniform(-0.3, 0.3, 2) if rng.uniform() < 0.8 else rng.uniform(-10, 10, 2)
  corners = random_polygon(rng, n, stance + rng.uniform(-0.03, 0.03, 2), rng.uniform(0.03, 0.2))
  omega_t = 50.0 if rng.uniform() < 0.15 else float(np.exp(rng.uniform(np.log(0.05), np.log(50))))
  omega = rng.uniform(1.0, 10.0)
  angle = rng.uniform(0, 2 * np.pi)
  dist = rng.uniform(0, 0.05) if rng.uniform() < 0.2 else 10 ** rng.uniform(-4, 3)
  xi0 = stance + dist * np.array([np.cos(angle), np.sin(angle)])

  def cmp_box():
    v = rng.uniform()
    return 0.0 if v < 0.3 else (rng.uniform(0, 0.1) if v < 0.8 else rng.uniform(0.1, 2.0))

  v = rng.uniform()
  if v < 0.4:
    step_min, step_max = rng.uniform(-0.8, -0.1, 2), rng.uniform(0.1, 0.8, 2)
  elif v < 0.7:
    step_min, step_max = np.full(2, -5.0), np.full(2, 5.0)
  elif v < 0.9:
    size = rng.uniform(10, 2000)
    step_min, step_max = np.full(2, -size), np.full(2, size)
  else:
    step_min = step_max = rng.uniform(-0.5, 0.5, 2)

  def weights():
    if rng.uniform() < 0.25:
      return 10 ** rng.uniform(-3, 1, 2)
    return np.where(rng.uniform(size=2) < 0.15, 0.0, 10 ** rng.uniform(-4, 8, 2))

  problem = dict(xi0=xi0, omega=omega, swing_time=omega_t / omega, stance=stance,
                 corners=corners, cmp_offset_max=np.array([cmp_box(), cmp_box()]),
                 step_min=step_min, step_max=step_max, Q=weights(), R=weights(), C=weights())
  return {k: np.asarray(v, np.float32) for k, v in problem.items()}


def _edge_cases():
  """ωT = 50 with ξ0 a kilometre away or just beyond the foot; all weights zero; huge C."""
  stance = np.array([0.0, -0.076])
  base = dict(xi0=stance + [0.15, 0.0], omega=10.0, swing_time=5.0, stance=stance,
              corners=polygon.rectangle(stance, 0.2, 0.1), cmp_offset_max=np.full(2, 0.05),
              step_min=np.full(2, -0.6), step_max=np.full(2, 0.6), Q=np.full(2, 1e-3),
              R=np.array([5.0, 0.3]), C=np.full(2, 0.1))
  cases = [base,
           dict(base, xi0=stance + [1000.0, 300.0]),
           dict(base, xi0=stance + [1000.0, 0.0], C=np.full(2, 1e8), cmp_offset_max=np.zeros(2)),
           dict(base, Q=np.zeros(2), R=np.zeros(2), C=np.zeros(2)),
           dict(base, swing_time=0.05, C=np.full(2, 1e8), Q=np.zeros(2)),
           dict(base, xi0=stance + [0.02, 0.01], swing_time=0.3),       # ξ0 on the foot: J* = 0
           dict(base, step_min=np.array([0.3, 0.1]), step_max=np.array([0.3, 0.1]),
                cmp_offset_max=np.zeros(2), swing_time=0.05)]
  return [{k: np.asarray(v, np.float32) for k, v in c.items()} for c in cases]


def _stack(problems):
  corners, mask = polygon.pad_corners([p["corners"].astype(np.float64) for p in problems], n=8)
  fields = {k: jnp.asarray(np.stack([p[k] for p in problems]), jnp.float32)
            for k in problems[0] if k != "corners"}
  return StepProblem(**fields, corners=jnp.asarray(corners, jnp.float32),
                     corner_mask=jnp.asarray(mask))


def _cost64(problem, plan):
  """J of Eq. 12 at the plan's float32 numbers, in float64 (ξ_f by Eq. 10)."""
  a = np.exp(_f64(problem, "omega") * _f64(problem, "swing_time"))
  cop, cmp0, cmpf = (np.asarray(plan[k], np.float64) for k in ("cop", "cmp0", "cmpf"))
  xi_f = a * (_f64(problem, "xi0") - cmp0) + cmp0
  return float(np.sum(_f64(problem, "Q") * (cmpf - cop)**2 + _f64(problem, "R") * (cmp0 - cop)**2
                      + _f64(problem, "C") * (xi_f - cmpf)**2))


def _violation(problem, plan):
  """The plan's largest constraint violation, m (the footstep rule in float64)."""
  cop, cmp0, cmpf = (np.asarray(plan[k], np.float64) for k in ("cop", "cmp0", "cmpf"))
  q = _f64(problem, "corners")
  edges = np.roll(q, -1, axis=0) - q
  inside = (edges[:, 0] * (cop[1] - q[:, 1]) - edges[:, 1] * (cop[0] - q[:, 0])) / np.linalg.norm(
      edges, axis=1)
  step = cmpf + cmp0 - 2 * _f64(problem, "stance")
  return max(-inside.min(), np.max(np.abs(cmp0 - cop) - _f64(problem, "cmp_offset_max")),
             np.max(_f64(problem, "step_min") - step), np.max(step - _f64(problem, "step_max")))


def _floor(problem, optimum):
  """Σ_j w_j (64 ε L_j)², L_j the largest |position| of residual j at the optimum."""
  size = {k: np.abs(optimum[k]) for k in ("cop", "cmp0", "cmpf")}
  ulp = 64 * EPS32
  return float(np.sum(_f64(problem, "Q") * (ulp * np.maximum(size["cmpf"], size["cop"]))**2
                      + _f64(problem, "R") * (ulp * np.maximum(size["cmp0"], size["cop"]))**2
                      + _f64(problem, "C") * (ulp * np.maximum(size["cmp0"], size["cmpf"]))**2))


@functools.lru_cache(maxsize=None)
def _solved():
  """Problems (extreme, paper, edge), references and float32 plans: one batch, one compile."""
  rng = np.random.default_rng(2026)
  extreme = [extreme_problem(rng) for _ in range(N_EXTREME)]
  paper = [{k: np.asarray(v, np.float32) for k, v in random_problem(rng).items()}
           for _ in range(N_PAPER)]
  problems = extreme + paper + _edge_cases()
  kind = ["extreme"] * N_EXTREME + ["paper"] * N_PAPER + ["edge"] * len(_edge_cases())
  batch = check_problem(_stack(problems))
  plans = jax.tree.map(np.asarray, jax.jit(jax.vmap(solve_step))(batch))
  plans = [{k: getattr(plans, k)[i] for k in plans._fields} for i in range(len(problems))]
  return problems, kind, reference(problems), plans


# --- Tests -------------------------------------------------------------------------------


def test_reference_matches_quadprog():
  problems, kind, refs, _ = _solved()
  for problem, k, ref in zip(problems, kind, refs):
    if k != "paper":
      continue
    qp = solve_quadprog(**{name: _f64(problem, name) for name in problem})
    np.testing.assert_allclose(ref["cost"], qp["cost"], rtol=1e-7, atol=1e-14)
    np.testing.assert_allclose(ref["footstep"], qp["footstep"], atol=1e-7)


def test_reference_is_feasible():
  problems, _, refs, _ = _solved()
  for problem, ref in zip(problems, refs):
    assert _violation(problem, ref) <= 1e-9 * (1 + np.abs(ref["footstep"]).max())


def test_outputs_are_finite():
  _, _, _, plans = _solved()
  for plan in plans:
    for name, value in plan.items():
      assert np.all(np.isfinite(value)), name
    assert plan["gap"] >= 0


def test_converged_plans_are_optimal_and_feasible():
  problems, _, refs, plans = _solved()
  for i, (problem, ref, plan) in enumerate(zip(problems, refs, plans)):
    if not plan["converged"]:
      continue
    excess = _cost64(problem, plan) - ref["cost"]
    assert excess <= 1e-3 * ref["cost"] + _floor(problem, ref), i
    size = max(np.abs(ref[k]).max() for k in ("cop", "cmp0", "cmpf")) + np.abs(
        _f64(problem, "stance")).max()
    assert _violation(problem, plan) <= 64 * EPS32 * size, i
    np.testing.assert_allclose(plan["cost"], _cost64(problem, plan), rtol=2e-5,
                               atol=_floor(problem, ref), err_msg=str(i))


def test_gap_bounds_the_excess():
  """The gap is a bound on J(plan) − J* for every plan, converged or not, where it is finite."""
  problems, _, refs, plans = _solved()
  for i, (problem, ref, plan) in enumerate(zip(problems, refs, plans)):
    if plan["gap"] < MAX32:
      excess = _cost64(problem, plan) - ref["cost"]
      assert excess <= plan["gap"] * (1 + 1e-4) + 1e-6 * ref["cost"] + 1e-30, i


def test_paper_ranges_converge():
  _, kind, _, plans = _solved()
  assert all(plan["converged"] for plan, k in zip(plans, kind) if k == "paper")


def test_extreme_problems_mostly_converge():
  # Not all can: at e^{50} inside reach float32 cannot place r_cmp,0 finely enough, and
  # J can exceed float32's range. Most can, and a certificate that says False too often
  # is no use either.
  _, kind, _, plans = _solved()
  rate = np.mean([plan["converged"] for plan, k in zip(plans, kind) if k == "extreme"])
  assert rate >= 0.7


def test_what_float32_cannot_solve_says_so():
  problems, kind, refs, plans = _solved()
  edge = [(p, r, plan) for p, k, r, plan in zip(problems, kind, refs, plans) if k == "edge"]
  # ωT = 50, ξ0 a kilometre away with C = 1e8: J ~ 1e57 does not fit in float32.
  _, ref, plan = edge[2]
  assert ref["cost"] > MAX32 and not plan["converged"] and plan["cost"] == np.float32(MAX32)
  # ωT = 50, ξ0 just beyond the foot: the optimal r_cmp,0 sits 1e-22 m from ξ0, below
  # float32's resolution, so no float32 plan is optimal.
  _, ref, plan = edge[0]
  assert not plan["converged"]
  # ξ0 on the foot with the step 2(ξ0 − stance) allowed: zero residuals, exactly.
  _, ref, plan = edge[5]
  assert ref["cost"] < 1e-20 and plan["converged"] and plan["cost"] == 0
  # All weights zero: any feasible plan is optimal.
  assert edge[3][2]["converged"] and edge[3][2]["cost"] == 0

