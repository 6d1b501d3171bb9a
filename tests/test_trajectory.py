"""Sec. IV-C trajectories against RK4 integration, Eq. 10 and their own invariants."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcmjax import dcm, polygon, step, trajectory

OMEGA = np.sqrt(9.81 / 0.94)
HEIGHT = 0.94
STANCE = np.array([0.0, -0.076])
TIMING = trajectory.StepTiming()
PUSHES = [[0.15, 0.0], [0.3, 0.12], [-0.1, -0.2]]


@pytest.fixture
def x64():
  previous = jax.config.jax_enable_x64
  jax.config.update("jax_enable_x64", True)
  yield
  jax.config.update("jax_enable_x64", previous)


def make_plan(xi0):
  a = lambda x: np.asarray(x, np.float64)
  problem = step.StepProblem(
      xi0=a(xi0), omega=a(OMEGA), swing_time=a(TIMING.swing), stance=a(STANCE),
      corners=polygon.rectangle(STANCE, 0.2, 0.1),
      cmp_offset_max=a([0.05, 0.05]), step_min=a([-1, -1]), step_max=a([1, 1]),
      Q=a([1e-3, 1e-3]), R=a([5, 0.3]), C=a([0.1, 0.1]))
  return step.solve_step(problem)


_build = jax.jit(trajectory.plan_trajectory)
_sample = jax.jit(jax.vmap(trajectory.sample, (None, 0)))


def make_traj(xi0, com0=None, dtype=np.float64):
  """A float64 plan (the solver compiles once), cast to `dtype`, and its trajectory."""
  com0 = np.array([0.0, -0.03, HEIGHT]) if com0 is None else com0
  plan = jax.tree.map(lambda x: x.astype(dtype) if x.dtype == np.float64 else x,
                      make_plan(xi0))
  a = lambda x: np.asarray(x, dtype)
  return plan, _build(plan, a(xi0), a(com0), a(OMEGA), a(STANCE), a(HEIGHT), TIMING)


def sample_at(traj, ts):
  return jax.tree.map(np.asarray, _sample(traj, jnp.asarray(ts, traj.omega.dtype)))


def boundaries(traj):
  return np.asarray(traj.start[1:])


def centre(plan):
  return np.append(0.5 * (STANCE + np.asarray(plan.footstep)), HEIGHT)


@pytest.mark.parametrize("xi0", PUSHES)
def test_matches_rk4_integration(x64, xi0):
  """RK4 of ξ̇ = ω(ξ − r_vrp), ẋ = ω(ξ − x) under the sampled VRP, from (ξ0, x0)."""
  plan, traj = make_traj(xi0)
  ends = np.append(boundaries(traj), boundaries(traj)[-1] + 1.0)
  starts = np.append(0.0, ends[:-1])
  state = np.concatenate([np.append(xi0, HEIGHT), [0.0, -0.03, HEIGHT]])
  times, states = [0.0], [state]
  for t0, t1 in zip(starts, ends):
    n = int(round((t1 - t0) / 1e-3))
    h = (t1 - t0) / n
    grid = t0 + h * np.arange(n + 1)
    # VRP at step starts (right limits), midpoints and step ends (left limits).
    left = np.nextafter(grid[1:], -np.inf)
    vrp = sample_at(traj, np.concatenate([grid[:-1], grid[:-1] + 0.5 * h, left])).vrp
    r_a, r_m, r_b = vrp[:n], vrp[n:2 * n], vrp[2 * n:]
    rate = lambda s, r: OMEGA * np.concatenate([s[:3] - r, s[:3] - s[3:]])
    for i in range(n):
      k1 = rate(state, r_a[i])
      k2 = rate(state + 0.5 * h * k1, r_m[i])
      k3 = rate(state + 0.5 * h * k2, r_m[i])
      k4 = rate(state + h * k3, r_b[i])
      state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
      times.append(grid[i + 1])
      states.append(state)
  states = np.array(states)
  ref = sample_at(traj, np.nextafter(np.array(times), -np.inf))
  np.testing.assert_allclose(ref.xi, states[:, :3], rtol=0, atol=1e-6)
  np.testing.assert_allclose(ref.com, states[:, 3:], rtol=0, atol=1e-6)
  assert np.abs(states[:, :3] - np.asarray(centre(plan))).max() > 0.05  # not trivial


@pytest.mark.parametrize("xi0", PUSHES)
def test_continuity_and_rest(x64, xi0):
  plan, traj = make_traj(xi0)
  tb = boundaries(traj)
  before, after = sample_at(traj, np.nextafter(tb, -np.inf)), sample_at(traj, tb)
  np.testing.assert_allclose(before.xi, after.xi, rtol=0, atol=1e-9)
  np.testing.assert_allclose(before.com, after.com, rtol=0, atol=1e-9)
  # VRP: jumps from the CMP to ξ_f at heel strike, continuous afterwards.
  np.testing.assert_allclose(before.vrp[0], np.append(plan.cmp0, HEIGHT), atol=1e-12)
  np.testing.assert_allclose(after.vrp[0], np.append(plan.xi_f, HEIGHT), atol=1e-9)
  np.testing.assert_allclose(before.vrp[1:], after.vrp[1:], rtol=0, atol=1e-12)
  # DCM momentarily at rest at heel strike; at rest at the centre from the end on.
  np.testing.assert_allclose(after.xi_dot[0], 0.0, atol=1e-9)
  c = centre(plan)
  late = sample_at(traj, tb[-1] + np.array([-1e-12, 0.0, 0.7, 3.0, 12.0]))
  np.testing.assert_allclose(late.xi, np.broadcast_to(c, late.xi.shape), atol=1e-9)
  np.testing.assert_allclose(late.vrp, np.broadcast_to(c, late.vrp.shape), atol=1e-9)
  np.testing.assert_allclose(late.xi_dot, 0.0, atol=1e-8)
  np.testing.assert_allclose(late.com[-1], c, atol=1e-9)
  # VRP linear within each double-support segment.
  t0, t1 = np.asarray(traj.start[1:3]), np.asarray(traj.start[2:4])
  mid = sample_at(traj, 0.5 * (t0 + t1)).vrp
  ends = 0.5 * (sample_at(traj, t0).vrp + sample_at(traj, np.nextafter(t1, -np.inf)).vrp)
  np.testing.assert_allclose(mid, ends, atol=1e-12)
  # ξ̇ = ω(ξ − r_vrp) (Eq. 2) everywhere.
  s = sample_at(traj, np.linspace(-0.1, tb[-1] + 1.0, 997))
  np.testing.assert_allclose(s.xi_dot, dcm.dcm_rate(s.xi, s.vrp, OMEGA), atol=1e-9)


@pytest.mark.parametrize("xi0", PUSHES)
def test_swing_is_eq10(x64, xi0):
  plan, traj = make_traj(xi0)
  ts = np.linspace(0.0, np.nextafter(TIMING.swing, 0.0), 51)
  s = sample_at(traj, ts)
  xi0_3, r = np.append(xi0, HEIGHT), np.append(plan.cmp0, HEIGHT)
  com0 = np.array([0.0, -0.03, HEIGHT])
  np.testing.assert_allclose(s.xi, dcm.dcm_at(xi0_3, r, OMEGA, ts), atol=1e-12)
  np.testing.assert_allclose(s.com, dcm.com_at(com0, xi0_3, r, OMEGA, ts), atol=1e-12)
  np.testing.assert_allclose(s.vrp, np.broadcast_to(r, s.vrp.shape), atol=0)
  np.testing.assert_allclose(s.xi[-1], np.append(plan.xi_f, HEIGHT), atol=1e-9)
  np.testing.assert_allclose(s.xi[:, 2], HEIGHT, atol=1e-12)


def test_vertical_dcm_from_off_height_start(x64):
  """ξ_z ≠ height at the start: the same reverse-time formulas bring z to rest at c_z."""
  plan, traj = make_traj(PUSHES[0], com0=np.array([0.0, -0.03, HEIGHT - 0.02]))
  s = sample_at(traj, np.linspace(0.0, float(traj.start[-1]) + 8.0, 200))
  np.testing.assert_allclose(s.xi[:, 2], HEIGHT, atol=1e-12)
  assert abs(s.com[0, 2] - (HEIGHT - 0.02)) < 1e-12
  assert abs(s.com[-1, 2] - HEIGHT) < 1e-9


def test_vmap_over_plans_and_times(x64):
  plans = [make_plan(x) for x in PUSHES]
  batch = jax.tree.map(lambda *x: jnp.stack(x), *plans)
  xi0s = jnp.asarray(PUSHES)
  com0 = jnp.array([0.0, -0.03, HEIGHT])
  build = jax.jit(jax.vmap(trajectory.plan_trajectory, (0, 0, None, None, None, None, None)))
  trajs = build(batch, xi0s, com0, OMEGA, STANCE, HEIGHT, TIMING)
  ts = jnp.linspace(0.0, 3.0, 31)
  grid = jax.jit(jax.vmap(_sample, (0, None)))(trajs, ts)
  assert grid.xi.shape == (3, 31, 3)
  for i, x in enumerate(PUSHES):
    _, traj = make_traj(x)
    one = sample_at(traj, ts)
    for name in trajectory.Sample._fields:
      np.testing.assert_allclose(getattr(grid, name)[i], getattr(one, name), atol=1e-12)


def test_float32_in_float32_out(x64):
  """Even with x64 on, float32 inputs give a float32 trajectory and samples."""
  _, traj = make_traj(PUSHES[1], dtype=np.float32)
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(traj))
  ts = np.linspace(0.0, 3.0, 7, dtype=np.float32)
  s = _sample(traj, ts)
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(s))
  _, ref = make_traj(PUSHES[1])
  ref = sample_at(ref, ts)
  for name in trajectory.Sample._fields:
    np.testing.assert_allclose(getattr(s, name), getattr(ref, name), atol=1e-5)


def test_gradients_finite_in_hold(x64):
  _, traj = make_traj(PUSHES[0])
  grad = jax.jit(jax.grad(lambda tr, t: trajectory.sample(tr, t).com.sum()))(traj, 10.0)
  assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(grad))
