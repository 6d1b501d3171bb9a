"""Independent references: the reactive-step QP in quadprog, random problems."""

import numpy as np
import quadprog


def quadprog_matrices(xi0, omega, swing_time, stance, corners, cmp_offset_max, step_min,
                      step_max, Q, R, C):
  """Eq. 11–14 in the variables x = (r_cop,0, r_cmp,0, r_cmp,f), 6 in all.

  Unlike dcmjax, the CoP is kept in the polygon by its N half-planes and the
  footstep rule enters the step box directly. Returns (G, g, Cm, lo, A, b, w):
  quadprog minimises ½xᵀGx − gᵀx s.t. Cmᵀx ≥ lo, and J = Σ w (A x + b)².
  """
  a = np.exp(omega * swing_time)
  rows, offs, weights = [], [], []
  for k in range(2):
    cop, cmp0, cmpf = np.zeros(6), np.zeros(6), np.zeros(6)
    cop[k], cmp0[2 + k], cmpf[4 + k] = 1, 1, 1
    rows += [cmpf - cop, cmp0 - cop, a * (-cmp0) + cmp0 - cmpf]
    offs += [0.0, 0.0, a * xi0[k]]
    weights += [Q[k], R[k], C[k]]
  A, b, w = np.array(rows), np.array(offs), np.array(weights)
  G = 2 * A.T @ (w[:, None] * A)
  g = -2 * A.T @ (w * b)
  cons, lo = [], []
  n = len(corners)
  for i in range(n):
    q, r = corners[i], corners[(i + 1) % n]
    e = r - q
    row = np.zeros(6)
    row[0], row[1] = -e[1], e[0]     # cross(e, cop − q) ≥ 0
    cons.append(row)
    lo.append(-e[1] * q[0] + e[0] * q[1])
  for k in range(2):
    row = np.zeros(6)
    row[2 + k], row[k] = 1, -1       # cmp0 − cop in [−m, m]
    cons += [row, -row]
    lo += [-cmp_offset_max[k], -cmp_offset_max[k]]
    row = np.zeros(6)
    row[4 + k], row[2 + k] = 1, 1    # footstep − stance = cmpf + cmp0 − 2 stance
    cons += [row, -row]
    lo += [step_min[k] + 2 * stance[k], -(step_max[k] + 2 * stance[k])]
  return G, g, np.array(cons).T, np.array(lo), A, b, w


def solve_quadprog(**problem):
  """The plan of one problem (the fields of StepProblem, numpy) by quadprog, as a dict."""
  G, g, Cm, lo, A, b, w = quadprog_matrices(**problem)
  x = quadprog.solve_qp(G, g, Cm, lo)[0]
  cop, cmp0, cmpf = x[:2], x[2:4], x[4:]
  r = A @ x + b
  a = np.exp(problem["omega"] * problem["swing_time"])
  return dict(cop=cop, cmp0=cmp0, cmpf=cmpf, footstep=cmpf + cmp0 - problem["stance"],
              xi_f=a * (problem["xi0"] - cmp0) + cmp0, cost=float(w @ r**2),
              violation=float(np.max(np.maximum(lo - Cm.T @ x, 0.0))))


def solve_quadprog_timing(swing_time_min, swing_time_max, timing_weight, grid=61, **problem):
  """The plan with the swing time a variable, by quadprog: F(T) = J*(T) + W (e^{ωT} −
  e^{ωT₀})² on `grid` evenly spaced times, then Brent's method (scipy) on the interval
  around the least. The dict of `solve_quadprog` at the chosen T, with `swing_time` and
  `cost` = F there."""
  from scipy.optimize import minimize_scalar
  total = lambda t: timing_cost(t, timing_weight, **problem)
  times = np.linspace(swing_time_min, swing_time_max, grid)
  values = [total(t) for t in times]
  k = int(np.argmin(values))
  best = times[k]
  left, right = times[max(k - 1, 0)], times[min(k + 1, grid - 1)]
  if right > left:
    found = minimize_scalar(total, bounds=(left, right), method="bounded",
                            options={"xatol": 1e-13})
    if found.fun < values[k]:
      best = found.x
  plan = solve_quadprog(**{**problem, "swing_time": best})
  return dict(plan, swing_time=float(best), cost=total(best))


def timing_cost(t, timing_weight, **problem):
  """F(T) = J*(T) + W (e^{ωT} − e^{ωT₀})² by quadprog, at swing time t (the fixed
  problem's fields, T₀ its swing_time)."""
  omega = problem["omega"]
  timing = timing_weight * (np.exp(omega * t) - np.exp(omega * problem["swing_time"])) ** 2
  return solve_quadprog(**{**problem, "swing_time": t})["cost"] + timing


def random_polygon(rng, n, center, radius):
  """A random strictly convex counter-clockwise polygon of n corners."""
  while True:
    angles = np.sort(rng.uniform(0, 2 * np.pi, n))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
    if gaps.min() > 0.15 and gaps.max() < np.pi - 0.15:
      break
  radii = radius * rng.uniform(0.8, 1.0) * np.stack([rng.uniform(0.5, 1.5), 1.0])
  return center + np.stack([np.cos(angles), np.sin(angles)], 1) * radii


def random_problem(rng, n_corners=None):
  """A random problem: ξ0 inside or far outside, weights 1e-3..10, limits on or off."""
  n = n_corners or rng.integers(3, 9)
  stance = rng.uniform(-0.2, 0.2, 2)
  corners = random_polygon(rng, n, stance + rng.uniform(-0.03, 0.03, 2), rng.uniform(0.05, 0.15))
  far = rng.uniform() < 0.7
  direction = rng.uniform(0, 2 * np.pi)
  xi0 = stance + (rng.uniform(0.1, 0.5) if far else rng.uniform(0, 0.05)) * np.array(
      [np.cos(direction), np.sin(direction)])
  tight = rng.uniform() < 0.5
  step_lo = rng.uniform(-0.8, -0.1, 2) if tight else np.full(2, -5.0)
  step_hi = rng.uniform(0.1, 0.8, 2) if tight else np.full(2, 5.0)
  return dict(
      xi0=xi0, omega=rng.uniform(2.5, 4.0), swing_time=rng.uniform(0.2, 0.8), stance=stance,
      corners=corners, cmp_offset_max=rng.uniform(0.0, 0.1, 2) if rng.uniform() < 0.8
      else np.full(2, 1.0), step_min=step_lo, step_max=step_hi,
      Q=10 ** rng.uniform(-3, 1, 2), R=10 ** rng.uniform(-3, 1, 2), C=10 ** rng.uniform(-3, 1, 2))


def random_timing_problem(rng, n_corners=None):
  """`random_problem` with the swing time a variable: a window about T₀ and a timing
  weight from none to dominant."""
  p = random_problem(rng, n_corners)
  lo = rng.uniform(0.15, p["swing_time"])
  hi = rng.uniform(p["swing_time"], 0.9)
  weight = 0.0 if rng.uniform() < 0.15 else 10 ** rng.uniform(-5, 0)
  return dict(p, swing_time_min=lo, swing_time_max=hi, timing_weight=weight)
