"""Capture regions against closed forms, support functions and a brute-force strategy search."""

import functools

import numpy as np
import pytest

from dcmjax import polygon
from dcmjax.capturability import (capture_bounds, capture_regions, convex_hull, minkowski_sum,
                                  n_step_bounds, n_step_regions, ray_exit)
from envs.lip import lip_step

OMEGA = np.sqrt(9.81 / 0.94)
STANCE = np.array([0.0, -0.076])
EXAMPLE = dict(corners=polygon.rectangle(STANCE, 0.20, 0.10), stance=STANCE,
               cmp_offset_max=np.array([0.05, 0.05]), step_min=np.array([-0.5, 0.12]),
               step_max=np.array([0.7, 0.6]), omega=OMEGA, swing_time=0.5)


def _angles(n):
  return np.arange(n) * 2 * np.pi / n + 0.1


def _support(points, u):
  """h(u) = max_p u·p for points (..., M, 2) and directions u (K, 2) → (..., K)."""
  return np.max(np.einsum("...mi,ki->...km", points, u), axis=-1)


def _in_hull(q, points, tol=1e-9):
  """Exact q ∈ conv(points), no hull: the directions from q to the points leave no gap > π.

  q (..., 2) and points (..., M, 2) broadcast; returns (...,) bool.
  """
  d = points - q[..., None, :]
  ang = np.sort(np.arctan2(d[..., 1], d[..., 0]), axis=-1)
  gap = np.maximum(np.max(np.diff(ang, axis=-1), axis=-1), ang[..., 0] + 2 * np.pi - ang[..., -1])
  return (gap <= np.pi + tol) | (np.min(np.linalg.norm(d, axis=-1), axis=-1) <= tol)


def _box(b):
  return np.array([[-b[0], -b[1]], [b[0], -b[1]], [b[0], b[1]], [-b[0], b[1]]])


def _sums(a, b):
  return (a[:, None] + b[None]).reshape(-1, 2)


def _random_problem(rng):
  n = rng.integers(3, 8)
  while True:
    pts = STANCE + rng.normal(size=(n + 3, 2)) * [0.08, 0.04]
    corners = convex_hull(pts)
    try:
      if len(corners) >= 3:
        polygon.check_polygon("corners", corners)
        break
    except ValueError:
      pass
  weights = rng.dirichlet(np.ones(len(corners)))
  lo = rng.uniform([-0.6, -0.2], [0.1, 0.25])
  return dict(corners=corners, stance=weights @ corners,
              cmp_offset_max=rng.uniform(0.0, 0.06, 2) * (rng.random() > 0.2),
              step_min=lo, step_max=lo + rng.uniform(0.0, 0.8, 2),
              omega=rng.uniform(2.5, 4.0), swing_time=rng.uniform(0.2, 0.7))


@functools.lru_cache(maxsize=None)
def _problems(n=8, seed=3):
  rng = np.random.default_rng(seed)
  return [EXAMPLE] + [_random_problem(rng) for _ in range(n)]


# Closed forms.

def _rectangle_exit(theta, lo, hi):
  """Distance from 0 along θ to the boundary of the box [lo, hi] ∋ 0."""
  u = np.stack([np.cos(theta), np.sin(theta)], -1)
  with np.errstate(divide="ignore"):
    t = np.where(u > 0, hi / u, np.where(u < 0, lo / u, np.inf))
  return np.min(t, axis=-1)


def test_rectangle_foot_and_box_step_closed_form():
  # P = s + [−h, h], Δ = [lo, hi] ∋ 0: C0 = s + [−(h + b), h + b], C1 = C0 ⊕ Δ/a. With h → 0,
  # b = 0 and Δ = [−L, L]² this is d1 = (L/a)/max(|cos θ|, |sin θ|).
  rng = np.random.default_rng(0)
  theta = _angles(37)
  for _ in range(20):
    stance, h = rng.normal(size=2), rng.uniform(0.01, 0.15, 2)
    b = rng.uniform(0.0, 0.05, 2) * (rng.random() > 0.3)
    lo, hi = -rng.uniform(0.0, 0.6, 2), rng.uniform(0.0, 0.6, 2)
    omega, T = rng.uniform(2.0, 4.0), rng.uniform(0.1, 0.8)
    a = np.exp(omega * T)
    d0, d1 = capture_bounds(theta, polygon.rectangle(stance, *(2 * h)), stance, b, lo, hi,
                            omega, T)
    np.testing.assert_allclose(d0, _rectangle_exit(theta, -(h + b), h + b), rtol=1e-12)
    np.testing.assert_allclose(d1, _rectangle_exit(theta, -(h + b) + lo / a, h + b + hi / a),
                               rtol=1e-12)


def _ngon(radius, n=64):
  t = np.arange(n) * 2 * np.pi / n
  return radius * np.stack([np.cos(t), np.sin(t)], -1)


@pytest.mark.parametrize("foot_radius", [0.0, 0.07])
def test_koolen_point_and_disk_foot(foot_radius):
  # Koolen et al. (2012): step disk of radius ℓ, B = 0: d1 = r_foot + ℓ e^{−ωT}, composed here
  # from the pieces C1 = ((a − 1) S1 ⊕ S2)/a with S1 = P, S2 = P ⊕ conv({0} ∪ disk).
  ell, T = 0.6, 0.4
  a = np.exp(OMEGA * T)
  foot = np.zeros((1, 2)) if foot_radius == 0 else _ngon(foot_radius)
  s1 = minkowski_sum(foot, np.zeros((1, 2)))
  s2 = minkowski_sum(s1, convex_hull(np.vstack([np.zeros(2), _ngon(ell)])))
  c1 = minkowski_sum((a - 1) * s1, s2) / a
  d1 = ray_exit(np.zeros(2), _angles(100), c1)
  exact = foot_radius + ell / a
  # A 64-gon inscribed in a disk lies between radii cos(π/64) R and R.
  assert np.all(d1 <= exact * (1 + 1e-12))
  assert np.all(d1 >= exact * np.cos(np.pi / 64) * (1 - 1e-12))
  assert np.ptp(d1) > 1e-4  # it is a polygon, not the disk
  if foot_radius == 0:
    assert s1.shape == (1, 2)  # the point foot stays a point: C0 has no area


def test_koolen_disk_foot_with_box_steps_exact():
  # A 64-gon foot of radius r (a corner every 5.625°), B = 0, Δ = [−L, L]²: C1 = P ⊕ Δ/a, so
  # along an axis d1 = r + L/a and along a diagonal d1 = r + √2 L/a, exactly.
  r, L, T = 0.08, 0.5, 0.5
  a = np.exp(OMEGA * T)
  theta = np.arange(8) * np.pi / 4
  d0, d1 = capture_bounds(theta, _ngon(r), np.zeros(2), [0, 0], [-L, -L], [L, L], OMEGA, T)
  np.testing.assert_allclose(d0, r, rtol=1e-12)
  np.testing.assert_allclose(d1, r + L / a * np.where(np.arange(8) % 2, np.sqrt(2), 1.0),
                             rtol=1e-12)


# N steps.

def test_n_step_regions_are_koolens_margins_along_the_axes():
  """A rectangle foot ± (h + b) with a symmetric step box [−ℓ, ℓ]²: every region is a union
  of axis-aligned rectangles, so along ±x and ±y its reach is its support, and the
  recursion is Koolen et al.'s d_N = (d_{N−1} − r + ℓ)/a + r, d_0 = r, with r = h + b per
  axis (the feet alternate, but the mirrored box is the same)."""
  rng = np.random.default_rng(1)
  axes = np.array([0.0, np.pi / 2, np.pi, -np.pi / 2])
  for _ in range(10):
    stance, h = rng.normal(size=2), rng.uniform(0.02, 0.12, 2)
    b, ell = rng.uniform(0.0, 0.05, 2), rng.uniform(0.1, 0.8, 2)
    omega, T = rng.uniform(2.5, 4.0), rng.uniform(0.2, 0.7)
    a = np.exp(omega * T)
    d = n_step_bounds(axes, polygon.rectangle(stance, *(2 * h)), stance, b, -ell, ell,
                      omega, T, 4)
    r = np.tile(h + b, 2)
    ell = np.tile(ell, 2)
    margin = r.copy()
    for n in range(5):
      np.testing.assert_allclose(d[n], margin, rtol=1e-12)
      margin = (margin - r + ell) / a + r


def test_n_step_regions_nest_and_start_from_the_one_step_ones():
  theta = _angles(24)
  for p in _problems():
    regions = n_step_regions(**p, steps=3)
    one = capture_regions(**p)
    np.testing.assert_allclose(regions[0][0], one.zero_step, atol=1e-15)
    np.testing.assert_allclose(regions[1][0], one.one_step, atol=1e-15)
    assert [len(r) <= max(k, 1) for k, r in enumerate(regions)] == [True] * 4
    d = n_step_bounds(theta, **p, steps=3)
    np.testing.assert_allclose(d[:2], capture_bounds(theta, **p), atol=1e-12)
    assert np.all(np.diff(d, axis=0) >= -1e-12)
  d = n_step_bounds(theta, **EXAMPLE, steps=3)
  assert np.any(d[2] > d[1] + 0.02) and np.any(d[3] > d[2] + 1e-3)


def test_several_swing_times_reach_at_least_as_far_as_each():
  """Each step taking any of several swing times: at least each time's own region, and for
  one step the union of the one-step regions (each holds the stance, so along a ray the
  largest)."""
  theta = _angles(24)
  for p in _problems(4):
    times = [0.6 * p["swing_time"], p["swing_time"]]
    both = n_step_bounds(theta, **{**p, "swing_time": times}, steps=3)
    each = [n_step_bounds(theta, **{**p, "swing_time": t}, steps=3) for t in times]
    assert np.all(both >= np.maximum(*each) - 1e-12)
    np.testing.assert_allclose(both[1], np.maximum(each[0][1], each[1][1]), atol=1e-12)


def _two_step_plan(p, xi0):
  """A two-step strategy for ξ0 by linear programming over the raw constraints, or None:
  the swing CMP r1 ∈ S1 = P ⊕ B, the footstep f − s ∈ Δ, the second swing's CMP
  f + r2 with r2 ∈ S1 − s, and d ∈ conv({0} ∪ Δ') (Δ' the step box mirrored in y) with
  a ξ0 − (a − 1) r1 − f = r2 + d/a: each a convex combination of corners."""
  from scipy.optimize import linprog
  a = np.exp(p["omega"] * p["swing_time"])
  s = p["stance"]
  s1 = _sums(p["corners"], _box(p["cmp_offset_max"]))                  # world, about s
  lo, hi = p["step_min"], p["step_max"]
  delta = np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
  mirrored = np.vstack([np.zeros(2), delta * [1.0, -1.0]])
  # Variables: weights w1 (S1), w2 (S1 − s), wf (Δ corners), wd (conv(0 ∪ Δ')).
  blocks = [(a - 1.0) * s1, s1 - s, delta + s, mirrored / a]
  sizes = [len(b) for b in blocks]
  A_eq = np.zeros((2 + 4, sum(sizes)))
  A_eq[:2] = np.hstack([b.T for b in blocks])
  col = 0
  for k, n in enumerate(sizes):
    A_eq[2 + k, col:col + n] = 1.0
    col += n
  b_eq = np.concatenate([a * xi0, np.ones(4)])
  res = linprog(np.zeros(sum(sizes)), A_eq=A_eq, b_eq=b_eq, bounds=(0, None), method="highs")
  if res.status != 0:
    return None
  w = np.split(res.x, np.cumsum(sizes)[:-1])
  # d = λ δ' with λ = 1 − (weight of 0) and δ' ∈ Δ' the mean of the box corners' weights.
  lam = 1.0 - w[3][0]
  second = w[3][1:] @ mirrored[1:] / lam if lam > 1e-12 else mirrored[1]
  return w[0] @ s1, w[2] @ (delta + s), w[1] @ (s1 - s), second


def test_two_step_region_against_a_planned_and_replayed_strategy():
  """Just inside the 2-step bound, where the 1-step region does not reach, a strategy found
  by linear programming on the raw constraints, replayed in the plant (`lip_step`) for two
  swings, lands the DCM where the last double support holds it; just outside, neither the
  1-step region nor any such strategy holds ξ0."""
  theta = _angles(16)
  for p in _problems():
    d = n_step_bounds(theta, **p, steps=2)
    s, a = p["stance"], np.exp(p["omega"] * p["swing_time"])
    u = np.stack([np.cos(theta), np.sin(theta)], -1)
    for k in np.flatnonzero(d[2] > d[1] + 1e-3):
      inside = s + 0.995 * d[2, k] * u[k]
      plan = _two_step_plan(p, inside)
      assert plan is not None, (k, theta[k])
      r1, f, r2, second = plan
      xi = inside
      for cmp in (r1, f + r2):  # two swings, each under its held CMP
        com, vel, _ = lip_step(xi, np.zeros(2), cmp, np.zeros(2), p["omega"], 1.0,
                               p["swing_time"])
        xi = np.asarray(com) + np.asarray(vel) / p["omega"]
      # The second step lands at f + δ': conv(P_f ∪ P_{f + δ'}) ⊕ B must hold ξ.
      assert np.all((p["step_min"][0] - 1e-9 <= second[0]) & (second[0] <= p["step_max"][0] + 1e-9))
      held = _landing_support({**p, "corners": p["corners"] + (f - s)}, second[None])[0]
      assert _in_hull(xi, held, tol=1e-9), (k, theta[k])
    for k in range(len(theta)):
      outside = s + 1.005 * d[2, k] * u[k]
      assert _two_step_plan(p, outside) is None, (k, theta[k])
      assert not _in_hull(outside, capture_regions(**p).one_step[None])[0], (k, theta[k])


# The pieces.

def test_minkowski_sum_support_function():
  # h_{A⊕B} = h_A + h_B, and the result is a strictly convex CCW polygon of sums of corners.
  rng = np.random.default_rng(1)
  t = _angles(720)
  u = np.stack([np.cos(t), np.sin(t)], -1)
  shapes = [np.zeros((1, 2)) + 0.3, np.array([[0.0, 0.0], [0.2, 0.1]])]
  for _ in range(10):
    shapes.append(convex_hull(rng.normal(size=(rng.integers(3, 9), 2))))
  for a in shapes:
    for b in shapes:
      s = minkowski_sum(a, b)
      np.testing.assert_allclose(_support(s, u), _support(a, u) + _support(b, u), atol=1e-12)
      if len(s) >= 3:
        polygon.check_polygon("sum", s)
  point_and_segment = minkowski_sum(shapes[0], shapes[1])
  np.testing.assert_allclose(point_and_segment, shapes[1] + 0.3)
  square = minkowski_sum(shapes[1], np.array([[0.0, 0.0], [-0.1, 0.2]]))
  assert square.shape == (4, 2)


def test_convex_hull_drops_collinear_and_repeats():
  square = polygon.rectangle((0.0, 0.0), 2.0, 2.0)
  mids = 0.5 * (square + np.roll(square, -1, 0))
  pts = np.vstack([mids, square, square, [[0.1, 0.2]]])[::-1]
  hull = convex_hull(pts)
  assert hull.shape == (4, 2)
  np.testing.assert_array_equal(hull, square)  # CCW from the lowest-x, lowest-y corner
  np.testing.assert_array_equal(convex_hull([[1.0, 2.0]] * 3), [[1.0, 2.0]])
  np.testing.assert_array_equal(convex_hull([[0, 0], [2, 2], [1, 1], [2, 2]]), [[0, 0], [2, 2]])


def test_ray_exit_box_and_vectors():
  rng = np.random.default_rng(2)
  lo, hi = np.array([-1.0, -0.5]), np.array([2.0, 0.3])
  box = np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
  theta = _angles(50)
  for origin in [np.zeros(2), np.array([1.5, 0.1]), np.array([2.0, 0.0])]:
    exact = _rectangle_exit(theta, lo - origin, hi - origin)
    np.testing.assert_allclose(ray_exit(origin, theta, box), exact, rtol=1e-12, atol=1e-15)
    vectors = np.stack([np.cos(theta), np.sin(theta)], -1) * rng.uniform(0.1, 5, (50, 1))
    np.testing.assert_allclose(ray_exit(origin, vectors, box), exact, rtol=1e-12, atol=1e-15)
  with pytest.raises(ValueError, match="origin"):
    ray_exit([2.1, 0.0], theta, box)
  with pytest.raises(ValueError, match="polygon"):
    ray_exit([0.0, 0.0], theta, [[0, 0], [1, 0]])


# Brute force: build a strategy and replay it in the plant, or prove that none exists.

def _pieces(p):
  """Corners of P (world), of B and of conv({0} ∪ Δ) (offsets), m."""
  lo, hi = p["step_min"], p["step_max"]
  reach = np.array([[0.0, 0.0], lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
  return p["corners"], _box(p["cmp_offset_max"]), reach


def _normals(p, n=3600):
  """Unit directions: a fine fan plus every edge normal of P, B, Δ and of conv({0} ∪ Δ)."""
  corners, _, reach = _pieces(p)
  edges = np.vstack([np.roll(corners, -1, 0) - corners, reach[1:], np.eye(2)])
  length = np.linalg.norm(edges, axis=1)
  edges = edges[length > 1e-12] / length[length > 1e-12, None]
  t = np.arange(n) * 2 * np.pi / n
  return np.vstack([np.stack([np.cos(t), np.sin(t)], -1), edges @ [[0, -1], [1, 0]],
                    edges @ [[0, 1], [-1, 0]]])


def _strategy(p, xi0, boundary):
  """A CMP r ∈ S1 held through the swing and a step δ ∈ Δ that capture ξ0 = s + f (boundary − s).

  Construction (the verification in the test does not rely on it): a swing CMP r = q + o
  (q ∈ P, o ∈ B) and landing DCM y = q + o + d (d = λδ ∈ conv({0} ∪ Δ)) give
  (1 − 1/a) r + y/a = q + o + d/a. The boundary point is split this way at the vertices of the
  face it lies on (argmax over corners along normals just either side of the face's normal);
  ξ0 then mixes that split with the stance's own (q = s, o = d = 0).
  """
  s, k = p["stance"], np.exp(-p["omega"] * p["swing_time"])
  pieces = _pieces(p)
  u = _normals(p)
  h = sum(w * _support(c, u) for w, c in zip((1, 1, k), pieces))  # support of P ⊕ B ⊕ kD
  normal = u[np.argmin(np.abs(h - u @ boundary))]
  ends = []
  for eps in (1e-7, -1e-7):
    n = normal + eps * np.array([-normal[1], normal[0]])
    ends.append([c[np.argmax(c @ n)] for c in pieces])
  x = [q + o + k * d for q, o, d in ends]
  span = x[0] - x[1]
  mu = 0.5 if span @ span < 1e-24 else np.clip((boundary - x[1]) @ span / (span @ span), 0, 1)
  q, o, d = (mu * e0 + (1 - mu) * e1 for e0, e1 in zip(*ends))
  assert np.linalg.norm(q + o + k * d - boundary) < 1e-9
  f = np.linalg.norm(xi0 - s) / np.linalg.norm(boundary - s)
  q, o, d = f * q + (1 - f) * s, f * o, f * d
  # d = λ δ with δ ∈ Δ: λ lo ≤ d ≤ λ hi is an interval of λ; take its top, capped at 1.
  lo, hi = p["step_min"], p["step_max"]
  if np.allclose(d, 0.0, atol=1e-15):
    return q + o, lo
  top = min([1.0] + [dk / lk for dk, lk in zip(d, lo) if lk > 0]
            + [dk / hk for dk, hk in zip(d, hi) if hk < 0])
  return q + o, d / top


def _no_strategy_certificate(p, xi0):
  """A direction u along which every strategy ends past the landing support (a proof)."""
  u = _normals(p)
  a = np.exp(p["omega"] * p["swing_time"])
  corners, box, reach = _pieces(p)
  # u·ξ(T) = a u·ξ0 − (a − 1) u·r̄ ≥ a u·ξ0 − (a − 1) max_{S1} u·r, for any CMP history.
  least = a * (u @ xi0) - (a - 1) * _support(_sums(corners, box), u)
  # max u·c over conv(P ∪ P_f) ⊕ B and every f: h_P + max(0, u·δ) + h_B, δ at a corner of Δ.
  most = _support(corners, u) + np.maximum(0.0, _support(reach[1:], u)) + _support(box, u)
  return np.max(least - most) > 0


@pytest.mark.parametrize("inner,outer", [(0.98, 1.02), (0.999, 1.001)])
def test_brute_force_boundaries(inner, outer):
  theta = _angles(12)
  u = np.stack([np.cos(theta), np.sin(theta)], -1)
  for p in _problems():
    d0, d1 = capture_bounds(theta, **p)
    assert np.all(d0 <= d1 + 1e-12)
    s, (lo, hi) = p["stance"], (p["step_min"], p["step_max"])
    s1_corners = _sums(p["corners"], _box(p["cmp_offset_max"]))
    # C0: the DCM is held (ξ̇ = 0) iff the CMP can sit on it, i.e. ξ ∈ P ⊕ B.
    assert _in_hull(s + inner * d0[:, None] * u, s1_corners).all()
    assert not _in_hull(s + outer * d0[:, None] * u, s1_corners).any()
    for k in range(len(theta)):
      inside = s + inner * d1[k] * u[k]
      cmp, step = _strategy(p, inside, s + d1[k] * u[k])
      assert _in_hull(cmp, s1_corners) and np.all((lo - 1e-12 <= step) & (step <= hi + 1e-12))
      # Replay the swing in the plant; the landed DCM must be holdable on the new support.
      com, com_vel, _ = lip_step(inside, np.zeros(2), cmp, np.zeros(2), p["omega"], 1.0,
                                 p["swing_time"])
      xi_t = np.asarray(com) + np.asarray(com_vel) / p["omega"]
      assert _in_hull(xi_t, _landing_support(p, step[None])[0]), (k, theta[k])
      assert _no_strategy_certificate(p, s + outer * d1[k] * u[k]), (k, theta[k])


def _landing_support(p, steps):
  """Corners whose hull is conv(P ∪ P_f) ⊕ B, per step: (D, 8N, 2)."""
  corners, box = p["corners"], _box(p["cmp_offset_max"])
  both = np.concatenate([np.broadcast_to(corners, (len(steps),) + corners.shape),
                         corners + steps[:, None]], axis=1)
  return (both[:, :, None] + box).reshape(len(steps), -1, 2)


# Monotonicity.

def test_monotone_in_swing_time_step_box_and_cmp_offset():
  theta = _angles(48)
  for p in _problems():
    d0, d1 = capture_bounds(theta, **p)
    shorter = capture_bounds(theta, **{**p, "swing_time": 0.7 * p["swing_time"]})[1]
    assert np.all(shorter >= d1 - 1e-12) and np.any(shorter > d1 + 1e-6)
    wider = capture_bounds(theta, **{**p, "step_min": p["step_min"] - 0.1,
                                     "step_max": p["step_max"] + 0.1})[1]
    assert np.all(wider >= d1 - 1e-12) and np.any(wider > d1 + 1e-6)
    more = capture_bounds(theta, **{**p, "cmp_offset_max": p["cmp_offset_max"] + 0.02})
    assert np.all(more[0] >= d0 + 0.02 - 1e-12)  # S1 grows by at least 2 cm each way
    assert np.all(more[1] >= d1 - 1e-12) and np.any(more[1] > d1 + 1e-6)


def test_regions_match_bounds_and_nest():
  for p in _problems():
    regions = capture_regions(**p)
    theta = _angles(30)
    d0, d1 = capture_bounds(theta, **p)
    np.testing.assert_allclose(ray_exit(p["stance"], theta, regions.zero_step), d0, atol=1e-12)
    np.testing.assert_allclose(ray_exit(p["stance"], theta, regions.one_step), d1, atol=1e-12)
    polygon.check_polygon("one_step", regions.one_step)
    assert _in_hull(regions.zero_step, regions.one_step[None], tol=1e-12).all()  # C0 ⊆ C1


# Bad input.

BAD = [
    ("corners", dict(corners=np.full((4, 2), np.nan))),
    ("corners", dict(corners=EXAMPLE["corners"][::-1])),
    ("corners", dict(corners=np.zeros((4, 3)))),
    ("stance", dict(stance=np.zeros(3))),
    ("stance", dict(stance=[np.inf, 0.0])),
    ("stance", dict(stance=[0.3, 0.0])),
    ("cmp_offset_max", dict(cmp_offset_max=[-0.01, 0.05])),
    ("cmp_offset_max", dict(cmp_offset_max="x")),
    ("step_min", dict(step_min=[0.8, 0.12])),
    ("step_min", dict(step_min=[0.0])),
    ("step_max", dict(step_max=[np.nan, 0.6])),
    ("omega", dict(omega=0.0)),
    ("omega", dict(omega=-3.0)),
    ("omega", dict(omega=np.nan)),
    ("omega", dict(omega=[3.0, 3.0])),
    ("swing_time", dict(swing_time=0.0)),
    ("swing_time", dict(swing_time=np.inf)),
]


@pytest.mark.parametrize("field,change", BAD, ids=[f"{f}-{i}" for i, (f, _) in enumerate(BAD)])
def test_bad_input_names_the_field(field, change):
  with pytest.raises(ValueError, match=field):
    capture_bounds(_angles(4), **{**EXAMPLE, **change})
  with pytest.raises(ValueError, match=field):
    capture_regions(**{**EXAMPLE, **change})
  with pytest.raises(ValueError, match=field):
    n_step_bounds(_angles(4), **{**EXAMPLE, **change}, steps=2)


@pytest.mark.parametrize("steps", [-1, 1.5, True, "2"])
def test_bad_step_count_names_it(steps):
  with pytest.raises(ValueError, match="steps: expected an integer ≥ 0"):
    n_step_regions(**EXAMPLE, steps=steps)


def test_bad_directions_and_points():
  for bad in ([np.nan], np.zeros((2, 2))):
    with pytest.raises(ValueError, match="directions"):
      capture_bounds(bad, **EXAMPLE)
  with pytest.raises(ValueError, match="a: "):
    minkowski_sum([[np.nan, 0.0]], [[0.0, 0.0]])
  with pytest.raises(ValueError, match="b: "):
    minkowski_sum([[0.0, 0.0]], np.zeros((3, 3)))
