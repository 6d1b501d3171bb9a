"""Analytic 0-step and 1-step capture regions of the LIP (Koolen et al. 2012, Part 1).

Generalised to a convex foot polygon, a CMP-offset box and a footstep box, for
the constant-ω plant of `envs/lip.py`. The horizontal DCM obeys ξ̇ = ω(ξ − r),
r the CMP. In single support r may be anywhere in

    S1 = P ⊕ B,

P the stance foot's convex polygon and B = [−b, b] per axis (b =
cmp_offset_max). The swing starts at t = 0 and lands after T at a footstep f
with f − stance in the box Δ = [step_min, step_max]; the new foot is
P_f = P + (f − stance). After landing r may be anywhere in
conv(P ∪ P_f) ⊕ B = P ⊕ [0, f − stance] ⊕ B, so over every allowed f

    S2 = P ⊕ conv({0} ∪ Δ) ⊕ B.

With a = e^{ωT}, ξ(T) = a ξ0 − (a − 1) r̄, r̄ the e^{ω(T−t)}-weighted mean of
r over the swing: any point of S1. Hence

    C0 = S1                                  (held without a step),
    C1 = ((a − 1) S1 ⊕ S2) / a = S1 ⊕ conv({0} ∪ Δ) / a,

the last form because (a − 1) S1 ⊕ S1 = a S1 for a convex S1; so C0 ⊆ C1.
C1 shrinks as T grows, so it is also the region for landing at any time ≥ T.
For a point foot, B = 0 and a disk of radius ℓ as step set, C1 is the disk of
radius ℓ e^{−ωT} (Koolen's d1).

N steps (`n_step_regions`). The feet alternate: after the first step the swing foot
stands, at f, and the old stance foot may swing at once (no double support, the best
case), with the step set mirrored in y, Δ' (the left foot as stance). With C_N the
region of the right foot as stance and C'_N the left's (the same with Δ'), each
relative to its stance foot,

    C_N = C1 ∪ ((a − 1) S1 ⊕ Δ ⊕ C'_{N−1}) / a,   C_0 = S1,

the first term standing after the first step, the second stepping again: ξ(T) must lie
in f + C'_{N−1} for some f − stance in Δ. Stepping the same foot again adds nothing (C_N
holds ((a − 1) S1 ⊕ C_{N−1})/a). So C_N is a union of at most N convex polygons,
C_0 ⊆ C_1 ⊆ … . For a disk foot of radius r, B = 0 and a disk step set of radius ℓ about
the stance point it is the disk of radius d_N = (d_{N−1} − r + ℓ) e^{−ωT} + r, d_0 = r:
Koolen's N-step capturability margin.

Pure numpy, float64. Polygons are (N, 2) counter-clockwise corners, world
frame, m; times s, ω 1/s, angles rad (world frame, 0 = +x).
"""

import math
from typing import NamedTuple

import numpy as np

from dcmjax import polygon

_HULL_TOL = 1e-12    # a turn below this × extent² counts as collinear
_POINT_TOL = 1e-12   # m per m of coordinate: an extent below this is one point
_INSIDE_TOL = 1e-9   # m per m of extent: how far outside a point may be and count as inside


class CaptureRegions(NamedTuple):
  """The capture regions, CCW corners, world frame, m."""
  zero_step: np.ndarray  # (N0, 2) C0 = S1
  one_step: np.ndarray   # (N1, 2) C1


def _array(name, value, shape=None):
  try:
    value = np.asarray(value, dtype=np.float64)
  except (TypeError, ValueError):
    raise ValueError(f"{name}: not a numeric array") from None
  if shape is not None and value.shape != shape:
    raise ValueError(f"{name}: expected shape {shape}, got {value.shape}")
  if not np.all(np.isfinite(value)):
    raise ValueError(f"{name}: contains NaN or inf")
  return value


def _points(name, value):
  value = _array(name, value)
  if value.ndim == 1 and value.shape == (2,):
    value = value[None]
  if value.ndim != 2 or value.shape[1] != 2 or value.shape[0] == 0:
    raise ValueError(f"{name}: expected shape (N, 2) with N ≥ 1, got {value.shape}")
  return value


def _turn(o, a, b):
  return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def convex_hull(points):
  """CCW convex hull of (M, 2) points (Andrew's monotone chain), m.

  Collinear and repeated points are dropped. Degenerate inputs stay
  degenerate: coincident points give (1, 2), collinear ones the two ends (2, 2).
  The hull starts at the lowest-x (then lowest-y) point.
  """
  pts = _points("points", points)
  extent = float(np.max(pts.max(0) - pts.min(0)))
  if extent <= _POINT_TOL * (1.0 + float(np.max(np.abs(pts)))):
    return pts.mean(0, keepdims=True)
  tol = _HULL_TOL * extent**2
  pts = pts[np.lexsort((pts[:, 1], pts[:, 0]))]

  def chain(seq):
    out = []
    for p in seq:
      while len(out) >= 2 and _turn(out[-2], out[-1], p) <= tol:
        out.pop()
      out.append(p)
    return out

  lower, upper = chain(pts), chain(pts[::-1])
  return np.array(lower[:-1] + upper[:-1])


def minkowski_sum(a, b):
  """A ⊕ B of convex polygons (N, 2), (M, 2) (any order, points and segments allowed).

  Returns the CCW hull of all pairwise sums, (K, 2), m; see `convex_hull`.
  """
  a, b = _points("a", a), _points("b", b)
  return convex_hull((a[:, None, :] + b[None, :, :]).reshape(-1, 2))


def _unit(name, directions):
  d = _array(name, directions)
  if d.ndim <= 1:
    return np.stack([np.cos(d), np.sin(d)], axis=-1), d.shape
  if d.ndim == 2 and d.shape[1] == 2:
    norm = np.linalg.norm(d, axis=1)
    if np.any(norm == 0):
      raise ValueError(f"{name}: zero direction vector")
    return d / norm[:, None], d.shape[:1]
  raise ValueError(f"{name}: expected angles (n,) or vectors (n, 2), got shape {d.shape}")


def ray_exit(origin, directions, polygon):
  """Distance along each ray from `origin` to the boundary of a convex polygon, m.

  Args:
    origin: (2,) a point inside (or on) the polygon, m.
    directions: angles (n,) rad (or a scalar), or direction vectors (n, 2)
      (normalised here).
    polygon: (N, 2) corners of a convex polygon with area, m (its hull is used).

  Returns:
    (n,) distances (the angles' shape for angles), m, ≥ 0.

  Raises:
    ValueError: origin outside the polygon, a degenerate polygon, bad shapes.
  """
  origin = _array("origin", origin, (2,))
  u, shape = _unit("directions", directions)
  hull = convex_hull(_points("polygon", polygon))
  if len(hull) < 3:
    raise ValueError("polygon: has no area (a point or a segment)")
  _, hi, slack = _spans(origin, u.reshape(-1, 2), hull)
  extent = float(np.max(hull.max(0) - hull.min(0)))
  if np.min(slack) < -_INSIDE_TOL * extent:
    raise ValueError(f"origin: {origin.tolist()} lies outside the polygon "
                     f"(by {-np.min(slack):.3g} m)")
  return np.maximum(hi, 0.0).reshape(shape)


def _spans(origin, u, hull):
  """(lo, hi, slack): the ray origin + t u lies in the convex `hull` (CCW, with area) for t
  in [lo, hi], each (n,) for unit directions u (n, 2) (lo > hi: for no t); slack (N,) m,
  each edge line's distance from the origin, ≥ 0 on its inner side."""
  edge = np.roll(hull, -1, axis=0) - hull
  normal = np.stack([edge[:, 1], -edge[:, 0]], axis=1) / np.linalg.norm(edge, axis=1)[:, None]
  slack = np.sum(normal * (hull - origin), axis=1)
  rate = u @ normal.T  # (n, N) outward speed towards each edge line
  with np.errstate(divide="ignore", invalid="ignore"):
    t = slack / rate
  hi = np.min(np.where(rate > 0, t, np.inf), axis=1)
  lo = np.max(np.where(rate < 0, t, -np.inf), axis=1)
  never = np.any((rate == 0) & (slack < 0), axis=1)
  return np.where(never, np.inf, lo), np.where(never, -np.inf, hi), slack


def _check(corners, stance, cmp_offset_max, step_min, step_max, omega, swing_time):
  corners = _array("corners", corners)
  if corners.ndim != 2 or corners.shape[1] != 2:
    raise ValueError(f"corners: expected shape (N, 2), got {corners.shape}")
  polygon.check_polygon("corners", corners)
  values = dict(corners=corners)
  for name, value in (("stance", stance), ("cmp_offset_max", cmp_offset_max),
                      ("step_min", step_min), ("step_max", step_max)):
    values[name] = _array(name, value, (2,))
  for name, value in (("omega", omega), ("swing_time", swing_time)):
    values[name] = float(_array(name, value, ()))
  if values["omega"] <= 0:
    raise ValueError("omega: must be > 0")
  if values["swing_time"] <= 0:
    raise ValueError("swing_time: must be > 0")
  if np.any(values["cmp_offset_max"] < 0):
    raise ValueError("cmp_offset_max: must be ≥ 0")
  if np.any(values["step_min"] > values["step_max"]):
    raise ValueError("step_min: exceeds step_max")
  edge = np.roll(corners, -1, axis=0) - corners
  rel = values["stance"] - corners
  depth = (edge[:, 0] * rel[:, 1] - edge[:, 1] * rel[:, 0]) / np.linalg.norm(edge, axis=1)
  extent = float(np.max(corners.max(0) - corners.min(0)))
  if np.min(depth) < -_INSIDE_TOL * extent:
    raise ValueError(f"stance: {values['stance'].tolist()} lies outside the foot polygon "
                     "`corners`")
  return values


def _box(lo, hi):
  (lx, ly), (hx, hy) = lo, hi
  return np.array([[lx, ly], [hx, ly], [hx, hy], [lx, hy]])


def _relative_regions(corners, stance, cmp_offset_max, step_min, step_max, omega,
                      swing_time):
  """(S1, C1) relative to `stance`, for checked inputs."""
  b = np.asarray(cmp_offset_max)
  reach = convex_hull(np.concatenate([np.zeros((1, 2)), _box(step_min, step_max)]))
  s1 = minkowski_sum(corners - stance, _box(-b, b))
  return s1, minkowski_sum(s1, math.exp(-omega * swing_time) * reach)


def _covered(piece, pieces):
  """Whether convex `piece` lies in one of `pieces` (to a relative 1e-12)."""
  scale = 1.0 + float(np.max(np.abs(piece)))
  for other in pieces:
    if len(other) < 3:
      continue
    edge = np.roll(other, -1, axis=0) - other
    rel = piece[:, None, :] - other[None]
    cross = edge[None, :, 0] * rel[..., 1] - edge[None, :, 1] * rel[..., 0]
    if np.all(cross >= -1e-12 * scale * np.linalg.norm(edge, axis=1)[None]):
      return True
  return False


def _union(pieces):
  """The pieces less those inside another."""
  kept = []
  for piece in pieces:
    if not _covered(piece, kept):
      kept = [q for q in kept if not _covered(q, [piece])] + [piece]
  return kept


def _n_step_relative(corners, stance, cmp_offset_max, step_min, step_max, omega, swing_times,
                     steps):
  """[C_0, …, C_steps] of the right foot as stance (the module docstring), each step taking
  any of `swing_times`, relative to `stance`: lists of convex polygons, none inside
  another of its list."""
  mirrored = (np.array([step_min[0], -step_max[1]]), np.array([step_max[0], -step_min[1]]))
  s1 = _relative_regions(corners, stance, cmp_offset_max, step_min, step_max, omega,
                         swing_times[0])[0]
  feet, regions = {}, {}
  for side, (lo, hi) in (("right", (step_min, step_max)), ("left", mirrored)):
    c1 = [_relative_regions(corners, stance, cmp_offset_max, lo, hi, omega, t)[1]
          for t in swing_times]
    feet[side] = (c1, _box(lo, hi))
    regions[side] = [[s1], _union(c1)]
  for n in range(2, steps + 1):
    for side, other in (("right", "left"), ("left", "right")):
      c1, box = feet[side]
      pieces = list(c1)
      for t in swing_times:
        a = math.exp(omega * t)
        pieces += [minkowski_sum(minkowski_sum(box, piece), (a - 1.0) * s1) / a
                   for piece in regions[other][n - 1]]
      regions[side].append(_union(pieces))
  return regions["right"]


def _ray_reach(origin, u, pieces):
  """(n,) how far along each unit ray origin + t u, t ≥ 0 (u (n, 2)), the union of convex
  `pieces` holds it without a gap from t = 0 (0 where no piece holds the origin)."""
  spans = [_spans(origin, u, piece)[:2] for piece in pieces]
  lo = np.maximum(np.stack([s[0] for s in spans], axis=1), 0.0)  # (n, pieces)
  hi = np.stack([s[1] for s in spans], axis=1)
  tol = 1e-12 * (1.0 + max(float(np.max(np.abs(p))) for p in pieces))
  held = np.any((lo <= tol) & (hi >= -tol), axis=1)
  reach = np.zeros(len(u))
  for _ in pieces:  # each pass joins the pieces that meet the reach so far
    joined = (lo <= reach[:, None] + tol) & (hi > reach[:, None] + tol)
    reach = np.max(np.where(joined, hi, reach[:, None]), axis=1)
  return np.where(held, reach, 0.0)


def capture_regions(corners, stance, cmp_offset_max, step_min, step_max, omega, swing_time):
  """The 0-step and 1-step capture regions C0, C1 (see the module docstring).

  Args:
    corners: (N, 2) CCW convex stance-foot polygon, world frame, m.
    stance: (2,) the stance foot's reference point (inside `corners`), m.
    cmp_offset_max: (2,) b, the bound on |CMP − CoP| per axis, m (≥ 0).
    step_min, step_max: (2,) bounds on footstep − stance per axis, m.
    omega: () ω, 1/s (> 0).
    swing_time: () T, s (> 0).

  Returns:
    CaptureRegions(zero_step, one_step): CCW corners, world frame, m.

  Raises:
    ValueError naming the field: wrong shape, NaN or inf, ω ≤ 0, T ≤ 0,
    negative cmp_offset_max, step_min > step_max, a bad polygon, or stance
    outside it.
  """
  v = _check(corners, stance, cmp_offset_max, step_min, step_max, omega, swing_time)
  s1, c1 = _relative_regions(**v)
  return CaptureRegions(zero_step=s1 + v["stance"], one_step=c1 + v["stance"])


def n_step_regions(corners, stance, cmp_offset_max, step_min, step_max, omega, swing_time,
                   steps):
  """The 0- to N-step capture regions of the right foot as stance (the module docstring).

  Args:
    corners, stance, cmp_offset_max, step_min, step_max, omega: as in `capture_regions`
      (step_min, step_max: the right foot as stance; the left foot's are mirrored in y).
    swing_time: () or (K,) s: each step takes one of these, the next swing starting at
      heel strike.
    steps: N ≥ 0.

  Returns:
    [C_0, …, C_N]: C_k a list of CCW convex polygons, world frame, m, whose union is the
    k-step capture region (C_0 and C_1 those of `capture_regions`).

  Raises:
    ValueError naming the field, as `capture_regions`; steps not an integer ≥ 0.
  """
  times = np.atleast_1d(_array("swing_time", swing_time))
  if times.ndim != 1 or times.size == 0:
    raise ValueError(f"swing_time: expected one time or a list of them, got shape {times.shape}")
  for t in times:
    v = _check(corners, stance, cmp_offset_max, step_min, step_max, omega, t)
  if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
    raise ValueError(f"steps: expected an integer ≥ 0, got {steps!r}")
  del v["swing_time"]
  regions = _n_step_relative(**v, swing_times=times.tolist(),
                             steps=max(int(steps), 1))[:int(steps) + 1]
  return [[piece + v["stance"] for piece in pieces] for pieces in regions]


def n_step_bounds(directions, corners, stance, cmp_offset_max, step_min, step_max, omega,
                  swing_time, steps):
  """How far from `stance` along each direction the k-step capture regions reach, m.

  Args: `directions` (n_dir,) angles θ, rad, world frame, 0 = +x; the rest as in
  `n_step_regions`.

  Returns:
    (steps + 1, n_dir) float64: row k the distance along each ray from the stance point
    that C_k holds without a gap, m; row 0 and 1 `capture_bounds`'s.
  """
  theta = _array("directions", directions)
  if theta.ndim > 1:
    raise ValueError(f"directions: expected angles of shape (n_dir,), got {theta.shape}")
  u = np.stack([np.cos(np.atleast_1d(theta)), np.sin(np.atleast_1d(theta))], -1)
  regions = n_step_regions(corners, stance, cmp_offset_max, step_min, step_max, omega,
                           swing_time, steps)
  origin = np.asarray(stance, float)
  return np.array([_ray_reach(origin, u, pieces) for pieces in regions])


def capture_bounds(directions, corners, stance, cmp_offset_max, step_min, step_max, omega,
                   swing_time):
  """Distances from `stance` to the boundaries of C0 and C1 along each direction, m.

  Args:
    directions: (n_dir,) angles θ, rad, world frame, 0 = +x.
    corners, stance, cmp_offset_max, step_min, step_max, omega, swing_time: as
      in `capture_regions`.

  Returns:
    (d0, d1), each (n_dir,) float64, m, with d0 ≤ d1.

  Example (20×10 cm foot, b = 5 cm, ω = √(9.81/0.94), T = 0.5 s):

    >>> stance = np.array([0.0, -0.076])
    >>> d0, d1 = capture_bounds(np.arange(8) * np.pi / 4, polygon.rectangle(stance, 0.2, 0.1),
    ...                         stance, [0.05, 0.05], [-0.5, 0.12], [0.7, 0.6],
    ...                         np.sqrt(9.81 / 0.94), 0.5)
    >>> np.round(d0, 3)
    array([0.15 , 0.141, 0.1  , 0.141, 0.15 , 0.141, 0.1  , 0.141])
    >>> np.round(d1, 3)
    array([0.289, 0.31 , 0.219, 0.31 , 0.249, 0.141, 0.1  , 0.141])
  """
  theta = _array("directions", directions)
  if theta.ndim > 1:
    raise ValueError(f"directions: expected angles of shape (n_dir,), got {theta.shape}")
  theta = np.atleast_1d(theta)
  v = _check(corners, stance, cmp_offset_max, step_min, step_max, omega, swing_time)
  s1, c1 = _relative_regions(**v)
  origin = np.zeros(2)
  return ray_exit(origin, theta, s1), ray_exit(origin, theta, c1)
