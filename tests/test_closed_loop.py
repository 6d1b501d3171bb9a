"""The reduced-order plant and the closed loop, against geometry, closed forms and capturability."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from dcmjax import capturability, controller, loop, polygon, rollout, types
from envs import lip, push  # noqa: F401

PLANT = envs.make("lip")
PARAMS = controller.default_params()
# The paper's fixed 0.5 s swing and step box alone (`{"swing_min": null, "swing_speed": null}`).
PAPER_SWING = PARAMS._replace(swing_times=PARAMS.timing.swing[None],
                              swing_speed=jnp.asarray(jnp.inf, jnp.float32))


def stack(scenarios):
  return jax.tree.map(lambda *x: jnp.stack(x), *scenarios)


def pushes(magnitudes, directions, onset=0.1, duration=0.25):
  """Quiet-stance scenarios, one push each."""
  return stack([types.quiet_stance(push.push(m, d, onset, duration))
                for m, d in zip(magnitudes, directions)])


# --- the plant -------------------------------------------------------------------

def test_double_support_polygon_is_the_hull_of_both_feet():
  rng = np.random.default_rng(0)
  foot = jnp.asarray(polygon.rectangle((0.0, 0.0), 0.2, 0.1))
  # Jitted (one program each, not op by op); the hull's corner count varies, so its
  # functions compile per count.
  project, signed, edge = (jax.jit(f) for f in (polygon.project, polygon.signed_distance,
                                                polygon.edge_distance))
  sweep = jax.jit(types.support_polygon)
  for _ in range(20):
    feet = jnp.asarray(rng.uniform(-0.4, 0.4, (2, 2)))
    support = sweep(foot, feet, jnp.array([True, True]))
    hull = jnp.asarray(capturability.convex_hull(np.concatenate([foot + feet[0], foot + feet[1]])))
    for point in rng.uniform(-0.7, 0.7, (20, 2)):
      point = jnp.asarray(point)
      np.testing.assert_allclose(project(point, support), project(point, hull), atol=1e-12)
      np.testing.assert_allclose(signed(point, support), signed(point, hull), atol=1e-12)
      # edge_distance: equal inside, a lower bound outside.
      e, s = edge(point, support), signed(point, hull)
      assert (e <= 0) == (s <= 0)
      assert e <= s + 1e-12 if s > 0 else abs(e - s) < 1e-12
  single = types.support_polygon(foot, feet, jnp.array([False, True]))
  np.testing.assert_allclose(np.unique(np.asarray(single), axis=0),
                             np.unique(np.asarray(foot + feet[1]), axis=0))


def test_box_distance_is_the_minkowski_sum_with_the_box():
  """`polygon.box_distance` ≤ 0 exactly on P ⊕ B, against a Delaunay test of the hull of
  every corner moved by every box corner: staggered feet (slanted hull edges), random
  polygons, boxes of unequal sides; its value against the distance beyond the hull's
  faces."""
  from scipy.spatial import ConvexHull, Delaunay

  rng = np.random.default_rng(11)
  foot = jnp.asarray(polygon.rectangle((0.0, 0.0), 0.2, 0.1), jnp.float32)
  for trial in range(12):
    if trial < 6:
      feet = jnp.asarray([[0.0, -0.08], rng.uniform([-0.5, 0.15], [0.5, 0.6])], jnp.float32)
      corners = types.support_polygon(foot, feet, jnp.array([True, True]))
    else:
      from reference import random_polygon
      corners = jnp.asarray(random_polygon(rng, 6, (0.0, 0.0), 0.2), jnp.float32)
    half = rng.uniform(0.0, 0.05, 2)
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    grown = (np.asarray(corners, float)[:, None] + square[None]).reshape(-1, 2)
    hull, faces = Delaunay(grown), ConvexHull(grown).equations
    points = rng.uniform(grown.min(0) - 0.05, grown.max(0) + 0.05, (300, 2))
    got = np.asarray(jax.vmap(polygon.box_distance, (0, None, None))(
        jnp.asarray(points, jnp.float32), corners, jnp.asarray(half, jnp.float32)))
    beyond = np.max(points @ faces[:, :2].T + faces[:, 2], 1)
    np.testing.assert_allclose(got, beyond, atol=1e-5)
    keep = np.abs(beyond) > 1e-5
    np.testing.assert_array_equal((got <= 0)[keep], (hull.find_simplex(points) >= 0)[keep])


def test_farther_than_is_the_distance_beyond_the_polygon():
  """`polygon.farther_than` (the standing trigger's test) against the distance to the
  polygon computed in numpy: 0 inside (all half-planes), else the nearest of the edges'
  segments; points off the margin by more than 1e-9 m."""
  from reference import random_polygon

  rng = np.random.default_rng(12)
  for trial in range(8):
    corners = random_polygon(rng, int(rng.integers(3, 9)), (0.0, 0.0), 0.15)
    points = rng.uniform(-0.3, 0.3, (400, 2))
    start, edge = corners, np.roll(corners, -1, axis=0) - corners
    rel = points[:, None] - start[None]
    inside = np.all(edge[None, :, 0] * rel[..., 1] - edge[None, :, 1] * rel[..., 0] >= 0, 1)
    t = np.clip(np.sum(rel * edge[None], -1) / np.sum(edge**2, -1), 0.0, 1.0)
    nearest = np.min(np.linalg.norm(rel - t[..., None] * edge[None], axis=-1), 1)
    distance = np.where(inside, 0.0, nearest)
    margin = rng.uniform(0.0, 0.05)
    got = np.asarray(jax.vmap(polygon.farther_than, (0, None, None))(
        jnp.asarray(points), jnp.asarray(corners), margin))
    keep = np.abs(distance - margin) > 1e-9
    np.testing.assert_array_equal(got[keep], (distance > margin)[keep])
    assert (distance > margin).any() and (distance <= margin).any()


def test_polygon_distances_have_finite_gradients_at_repeated_corners():
  """A support polygon has zero-length edges (`polygon.sweep` doubles corners): reverse mode
  through the distances must stay finite there and agree with central differences in the
  feet's positions (float64)."""
  foot = jnp.asarray(polygon.rectangle((0.0, 0.0), 0.2, 0.1))
  half = jnp.array([0.05, 0.05])
  point = jnp.array([0.31, -0.02])
  for contact in ([True, False], [True, True]):
    contact = jnp.asarray(contact)

    def distances(feet):
      support = types.support_polygon(foot, feet, contact)
      return jnp.stack([polygon.box_distance(point, support, half),
                        polygon.edge_distance(point, support),
                        polygon.signed_distance(point, support)])

    feet = jnp.array([[0.0, -0.1], [0.05, 0.1]])
    jac = np.asarray(jax.jacrev(distances)(feet))
    assert np.all(np.isfinite(jac))
    h = 1e-6
    for i in range(2):
      for k in range(2):
        step = jnp.zeros((2, 2)).at[i, k].set(h)
        fd = (np.asarray(distances(feet + step)) - np.asarray(distances(feet - step))) / (2 * h)
        np.testing.assert_allclose(jac[:, i, k], fd, atol=1e-7)


def test_env_step_is_the_exact_lip_step_and_lands_the_foot():
  env = envs.make("lip", dtype="float64")
  scenario = types.quiet_stance(push.push(80.0, 0.3, 0.0, 1.0), dtype=jnp.float64)
  state = env.reset(jax.random.key(0), scenario._replace(com_vel=jnp.array([0.1, 0.0])))
  command = types.Command(cop=jnp.array([0.02, -0.05]), cmp=jnp.array([0.05, -0.05]),
                          vrp_z=env.robot.height, contact=jnp.array([True, False]),
                          footstep=jnp.zeros(2), touchdown=jnp.asarray(0.5))
  new = env.step(state, command)
  p = env.robot
  force = push.force(scenario.push, 0.0)[:2]
  com, vel, ldot = lip.lip_step(state.obs.com[:2], state.obs.com_vel[:2], command.cmp,
                                force, p.omega, p.mass, p.dt)
  np.testing.assert_allclose(new.metrics.cop, command.cop, atol=1e-12)
  np.testing.assert_allclose(new.obs.com[:2], com, atol=1e-12)
  np.testing.assert_allclose(new.obs.com_vel[:2], vel, atol=1e-12)
  np.testing.assert_allclose(new.obs.ldot[:2], ldot, atol=1e-9)
  np.testing.assert_allclose(new.obs.com[2], p.height, atol=1e-15)  # VRP at the CoM height
  # The right foot alone holds the CoP; a foot coming down lands at the footstep.
  far = env.step(state, command._replace(cop=jnp.array([0.0, 0.3]), cmp=jnp.array([0.0, 0.3])))
  np.testing.assert_allclose(far.metrics.cop, [0.0, -0.026], atol=1e-12)
  np.testing.assert_allclose(far.metrics.cmp, [0.0, 0.024], atol=1e-12)
  landed = env.step(new, command._replace(contact=jnp.array([True, True]),
                                          footstep=jnp.array([0.3, 0.1])))
  np.testing.assert_allclose(landed.obs.feet[1], [0.3, 0.1])
  np.testing.assert_allclose(landed.obs.feet[0], state.obs.feet[0])


def test_time_varying_omega_step_against_rk4():
  """Height moving: the plant's step (κ held per step) against RK4 of Eq. 1, 2 and 6."""
  env = envs.make("lip", dtype="float64")
  scenario = types.quiet_stance(push.push(60.0, 0.5, 0.0, 1.0), dtype=jnp.float64)
  state = env.reset(jax.random.key(0), scenario._replace(dz=jnp.asarray(-0.04)))
  command = types.Command(jnp.array([0.02, 0.0]), jnp.array([0.03, 0.01]), jnp.asarray(0.86),
                          jnp.array([True, True]), jnp.zeros(2), jnp.asarray(0.0))
  vrp = np.array([0.03, 0.01, 0.86])
  force = np.asarray(push.force(scenario.push, 0.0))
  mass = float(env.robot.mass)

  def rhs(y):
    x, v = y[:3], y[3:]
    omega = np.sqrt(9.81 / x[2])
    omega_dot = -0.5 * omega * v[2] / x[2]
    return np.concatenate([v, (omega**2 - omega_dot) * (x - vrp) + force / mass])

  y = np.concatenate([np.asarray(state.obs.com), np.asarray(state.obs.com_vel)])
  h = 1e-4
  steps = 40
  for _ in range(steps):
    state = env.step(state, command)
  for _ in range(int(round(steps * float(env.robot.dt) / h))):
    k1 = rhs(y)
    k2 = rhs(y + h / 2 * k1)
    k3 = rhs(y + h / 2 * k2)
    k4 = rhs(y + h * k3)
    y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
  assert y[2] - 0.90 > 0.005  # the height moved, so ω did
  np.testing.assert_allclose(state.obs.com, y[:3], atol=2e-5)
  np.testing.assert_allclose(state.obs.com_vel, y[3:], atol=2e-4)


def test_ldot_noise_has_the_configured_std():
  env = envs.make("lip", ldot_noise=(4.0, 2.0, 0.0))
  scenario = types.quiet_stance(push.push(0.0, 0.0))
  states = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.key(1), 4000), scenario)
  command = types.Command(jnp.zeros(2), jnp.zeros(2), env.robot.height,
                          jnp.array([True, True]), jnp.zeros(2), jnp.asarray(0.0))
  new = jax.vmap(env.step, (0, None))(states, command)
  std = np.std(np.asarray(new.obs.ldot), axis=0)
  np.testing.assert_allclose(std, [4.0, 2.0, 0.0], rtol=0.06, atol=1e-6)


# --- the closed loop ---------------------------------------------------------------

@pytest.fixture(scope="module")
def push_sweep():
  """One compiled rollout of 7 pushes along +x with the paper's trigger off (a huge margin):
  a step starts only where the DCM leaves what the CMP can hold."""
  bound = capture_free_bound()
  magnitudes = np.concatenate([bound * np.array([0.5, 0.8, 1.02, 1.2, 1.5]), [0.0, 30.0]])
  no_trigger = PARAMS._replace(trigger_margin=jnp.float32(10.0))
  out, rec = rollout.rollout(PLANT, no_trigger, pushes(magnitudes, np.zeros(7)), 4.0,
                             record=True)
  return magnitudes, bound, out, rec


def capture_free_bound():
  """The largest +x push (0.25 s) any CMP history can hold without a step, the CMP at the
  limit from the onset: F = m ω² h / (1 − e^{−ωτ}), h = 0.1 m (toe) + 0.05 m (CMP box)."""
  omega, mass = float(PLANT.robot.omega), float(PLANT.robot.mass)
  return mass * omega**2 * 0.15 / (1.0 - np.exp(-omega * 0.25))


def test_pushes_above_the_analytic_bound_need_a_step(push_sweep):
  """Under the bound the CMP holds the push without a step; above it (the bound is for a
  CMP at its limit from the push's onset, and the PI law and the DOB take tens of ms to
  get there, so they hold less, never more) the DCM leaves polygon ⊕ CMP box and a step
  starts, though the paper's trigger is off."""
  _, _, out, _ = push_sweep
  steps = np.asarray(out.steps)
  np.testing.assert_array_equal(np.asarray(out.recovered)[:2], True)
  np.testing.assert_array_equal(steps[:2], 0)
  assert np.all(steps[2:5] >= 1)
  np.testing.assert_array_equal(steps[5:], 0)


def test_quiet_standing_stays_put_and_the_dob_sees_the_push(push_sweep):
  magnitudes, _, out, rec = push_sweep
  assert bool(out.recovered[5]) and float(out.time_to_rest[5]) <= 0.01
  np.testing.assert_allclose(np.asarray(rec.xi[5, :, :2]), 0.0, atol=1e-6)
  # Push of 30 N for 0.25 s: the DOB's filtered estimate reaches it (20 Hz, 8 ms time constant).
  t = np.asarray(rec.t[6])
  during = (t > 0.25) & (t < 0.35)
  np.testing.assert_allclose(np.asarray(rec.disturbance[6, during, 0]), 30.0, rtol=0.03)
  np.testing.assert_allclose(np.asarray(rec.push[6, during, 0]), 30.0)


def test_height_offset_recovers_with_time_varying_omega():
  """4 cm low at t = 0: the z law (k_ξ,z = 7.5) lifts the CoM back while x-y stay balanced,
  standing and under pushes up to 120 N. (7 pushes, 4 s, recorded: `push_sweep`'s
  program.)"""
  scen = pushes(np.linspace(0.0, 120.0, 7), np.zeros(7))
  scen = scen._replace(dz=jnp.full(7, -0.04, jnp.float32))
  out, rec = rollout.rollout(PLANT, PARAMS, scen, 4.0, record=True)
  z = np.asarray(rec.com[:, :, 2])
  assert np.all(np.asarray(out.recovered))
  assert np.all(np.asarray(out.steps) == 0)
  np.testing.assert_allclose(z[:, -1], float(PLANT.robot.height), atol=2e-3)
  omega = np.sqrt(9.81 / z)
  assert omega.max() - omega.min() > 0.05  # ω did vary


def test_rollout_matches_the_per_scenario_closed_loop():
  """The batched rollout (QPs gathered) gives what the vmapped ClosedLoop (lax.cond) gives."""
  scen = pushes([0.0, 150.0, 230.0, 260.0, 180.0], [0.0, 0.0, 0.4, np.pi, -2.0])
  horizon = 3.0
  out, _ = rollout.rollout(PLANT, PARAMS, scen, horizon, group=2)
  loop = rollout.ClosedLoop(PLANT, PARAMS)
  steps = int(round(horizon / float(PLANT.robot.dt)))

  @jax.jit
  def run(scen):
    state = jax.vmap(loop.reset)(jax.vmap(jax.random.key)(jnp.arange(5)), scen)
    state = jax.lax.fori_loop(0, steps, lambda _, s: jax.vmap(loop.step)(s), state)
    return jax.vmap(loop.outcome)(state)

  ref = run(scen)
  assert np.asarray(ref.steps).sum() >= 3  # steps were taken
  for name, a, b in zip(out._fields, out, ref):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, err_msg=name)


def test_lateral_push_picks_the_inward_right_step():
  """Paper Sec. V-B.2: 120 N forward + 110 N left; the right foot steps forward and inward.

  Like THOR, which limits angular momentum, a small CMP box and no DOB make it step.
  """
  plant = envs.make("lip", cmp_offset_max=(0.02, 0.02))
  params = PAPER_SWING._replace(dob=PARAMS.dob._replace(k_d=jnp.zeros(3, jnp.float32)))
  both = push.make_schedule([120.0, 110.0], [0.0, np.pi / 2], [0.1, 0.1], [0.25, 0.25])
  out, _ = rollout.rollout(plant, params, stack([types.quiet_stance(both)]), 4.0)
  assert bool(out.recovered[0])
  assert int(out.step_foot[0, 0]) == types.RIGHT
  x, y = np.asarray(out.step_pos[0, 0])
  assert x > 0.15 and -0.076 < y < 0.0


def _distance_to_hull(point, corners):
  """Euclidean distance (m) from `point` to the convex hull of `corners` (0 inside)."""
  from scipy.spatial import ConvexHull, Delaunay
  if Delaunay(corners).find_simplex(point) >= 0:
    return 0.0
  hull = corners[ConvexHull(corners).vertices]
  best = np.inf
  for a, b in zip(hull, np.roll(hull, -1, axis=0)):
    t = np.clip(np.dot(point - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
    best = min(best, float(np.linalg.norm(point - (a + t * (b - a)))))
  return best


@pytest.mark.parametrize("box", [0.05, 0.01])
def test_standing_trigger_leaves_no_dcm_it_cannot_hold(box):
  """Standing, a step starts where the DCM is more than `trigger_margin` (1.5 cm) from the
  support polygon (the paper's trigger) or outside polygon ⊕ CMP box, which the CMP can
  no longer hold: against a point-to-hull distance and a Delaunay test of the Minkowski
  sum. With the 5 cm box it is the paper's trigger alone; with a 1 cm box, under the
  margin, a DCM outside the box steps too."""
  from scipy.spatial import Delaunay

  robot = PLANT.robot._replace(cmp_offset_max=jnp.full(2, box, jnp.float32))
  feet = jnp.array([[0.0, -0.076], [0.0, 0.076]], jnp.float32)
  rng = np.random.default_rng(5)
  xi = jnp.asarray(rng.uniform(-0.15, 0.15, (400, 2)) * [1.0, 1.5], jnp.float32)

  def trigger(xi):
    obs = types.Observation(jnp.float32(0.0), jnp.concatenate([xi, robot.height[None]]),
                            jnp.zeros(3), feet, jnp.array([True, True]), jnp.zeros(3))
    state = controller.init(robot, PARAMS, obs, False, 0, 2)
    return controller.needs_step(robot, PARAMS, state, obs)

  fired = np.asarray(jax.jit(jax.vmap(trigger))(xi))
  corners = np.concatenate([np.asarray(robot.foot) + f for f in np.asarray(feet)])
  square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * box
  holdable = Delaunay((corners[:, None] + square[None]).reshape(-1, 2))
  margin = float(PARAMS.trigger_margin)
  for point, f in zip(np.asarray(xi, float), fired):
    distance = _distance_to_hull(point, corners)
    if abs(distance - margin) < 1e-4:
      continue  # on the trigger's edge, float32 decides
    assert f == (distance > margin or holdable.find_simplex(point) < 0), point
  assert 0 < fired.sum() < len(fired)


# The humanoid-sized foot (its sole less the CoP margin) with a 1 cm CMP box.
HUMANOID_SIZED = PLANT.robot._replace(
    foot=jnp.asarray(polygon.rectangle((0.0, 0.0), 0.17, 0.07)),
    cmp_offset_max=jnp.full(2, 0.01, jnp.float32))


def _double_stance(robot, feet, xi, v):
  """An observation in double stance at t = 0 whose DCM is `xi` (2,), CoM velocity `v` (2,)
  at the robot's height."""
  omega = jnp.sqrt(9.81 / robot.height)
  return types.Observation(jnp.float32(0.0), jnp.concatenate([xi - v / omega, robot.height[None]]),
                           jnp.concatenate([v, jnp.zeros(1)]), feet, jnp.array([True, True]),
                           jnp.zeros(3))


def test_step_choice_takes_a_capturing_plan_first():
  """`captures` against an independent test (the point in the hull of the double support's
  corners each moved by the corners of the CMP box grown by the trigger margin, a
  Minkowski sum), and `begin_step`'s choice against the rule (capture first, then
  cost; "cost": the cheaper) over random DCM states on the humanoid-sized foot and a
  1 cm box, where both rules' plans are computed (the paper's fixed swing: two plans)."""
  from scipy.spatial import Delaunay

  from dcmjax import config as config_lib
  from dcmjax import step

  robot = HUMANOID_SIZED
  feet = jnp.array([[0.0, -0.076], [0.0, 0.076]], jnp.float32)
  rng = np.random.default_rng(3)
  xi = jnp.asarray(rng.uniform(-0.3, 0.3, (300, 2)), jnp.float32)
  v = jnp.asarray(rng.uniform(-1.0, 1.0, (300, 2)), jnp.float32)

  def choose(params, xi, v):
    obs = _double_stance(robot, feet, xi, v)
    state = controller.init(robot, params, obs, False, 0, 2)
    plans = jax.vmap(step.solve)(controller.problems(robot, params, state, obs))
    captured = jax.vmap(controller.captures, (None, 0, 0, 0, None))(
        robot, plans, feet, jnp.arange(2), params.trigger_margin)
    chosen = controller.begin_step(robot, params, state, obs)
    return plans, captured, chosen.stance

  run = jax.jit(jax.vmap(choose, (None, 0, 0)))
  plans, captured, stance = run(PAPER_SWING, xi, v)
  grow = float(robot.cmp_offset_max[0] + PARAMS.trigger_margin)
  box = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * grow
  checked = 0
  for i in range(xi.shape[0]):
    for k in range(2):
      if not bool(plans.converged[i, k]):
        continue
      placed = np.where((np.arange(2) == k)[:, None], np.asarray(feet),
                        np.asarray(plans.footstep[i, k]))
      corners = np.concatenate([np.asarray(robot.foot) + f for f in placed])
      grown = (corners[:, None] + box[None]).reshape(-1, 2)
      inside = Delaunay(grown).find_simplex(np.asarray(plans.xi_f[i, k], float)) >= 0
      assert bool(captured[i, k]) == inside, (i, k)
      checked += 1
  assert checked > 400
  cost = np.where(np.asarray(plans.converged), np.asarray(plans.cost) * [1.0, 1.0 + 1e-4], np.inf)
  ok = np.asarray(plans.converged)
  pool = np.where((ok & np.asarray(captured)).any(1, keepdims=True), ok & np.asarray(captured), ok)
  np.testing.assert_array_equal(np.asarray(stance)[ok.any(1)],
                                np.argmin(np.where(pool, cost, np.inf), 1)[ok.any(1)])
  cheaper = config_lib.to_params(config_lib.ControllerConfig(step_choice="cost", swing_min=None,
                                                             swing_speed=None))
  _, _, stance_cost = run(cheaper, xi, v)
  np.testing.assert_array_equal(np.asarray(stance_cost)[ok.any(1)], np.argmin(cost, 1)[ok.any(1)])
  with pytest.raises(ValueError, match="step_choice"):
    config_lib.to_params(config_lib.ControllerConfig(step_choice="nearest"))


def test_step_timing_takes_the_longest_swing_that_holds_the_dcm_under_the_disturbance():
  """With `swing_min` < swing and `swing_speed`, `begin_step` against the rule recomputed
  another way: each candidate swing time's two QPs by quadprog, the footstep bounded
  also by |footstep − swing foot| ≤ swing_speed·T (no plan where that misses the step
  box), ξ_f moved by (e^{ωT} − 1)·l̇_d/(mω²) for the
  DOB's disturbance lasting the swing, held where it lies in the hull of the double
  support's corners; the longest swing that holds it (else the shortest), then capture
  (the corners moved by the CMP box grown by the trigger margin) first and cost. Random DCM
  states and disturbances on the humanoid-sized foot with a 1 cm box."""
  from scipy.spatial import ConvexHull

  from reference import solve_quadprog

  from dcmjax import config as config_lib
  from dcmjax import tracking

  robot = HUMANOID_SIZED
  speed = 1.2
  params = config_lib.to_params(config_lib.ControllerConfig(swing_min=0.3, swing_speed=speed))
  np.testing.assert_allclose(np.asarray(params.swing_times), [0.3, 0.4, 0.5])
  feet = jnp.array([[0.0, -0.076], [0.0, 0.076]], jnp.float32)
  rng = np.random.default_rng(7)
  n = 200
  xi = jnp.asarray(rng.uniform(-0.25, 0.25, (n, 2)), jnp.float32)
  v = jnp.asarray(rng.uniform(-0.8, 0.8, (n, 2)), jnp.float32)
  force = jnp.asarray(np.concatenate([rng.uniform(-150, 150, (n, 2)) * (rng.random((n, 1)) < 0.7),
                                      np.zeros((n, 1))], 1), jnp.float32)

  def choose(xi, v, force):
    obs = _double_stance(robot, feet, xi, v)
    state = controller.init(robot, params, obs, False, 0, 2)
    state = state._replace(tracker=state.tracker._replace(dob=tracking.DOBState(force)))
    disturbance = tracking.dob_estimate(params.dob, state.tracker.dob)
    chosen = controller.begin_step(robot, params, state, obs)
    return (controller.problems(robot, params, state, obs), disturbance, chosen.swing,
            chosen.stance, chosen.footstep, chosen.stepping)

  problems, disturbance, swing, stance, footstep, stepping = jax.jit(jax.vmap(choose))(
      xi, v, force)
  box = float(robot.cmp_offset_max[0])
  square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
  mass, omega = float(robot.mass), float(np.sqrt(9.81 / robot.height))
  times = (0.3, 0.4, 0.5)
  checked, fast, cut = 0, 0, 0
  for i in range(n):
    plans = {}
    for T in times:
      for k in range(2):
        problem = {f: np.asarray(getattr(problems, f)[i, k], float)
                   for f in problems._fields if getattr(problems, f) is not None}
        lift = np.asarray(feet[1 - k], float) - problem["stance"]
        lo = np.maximum(problem["step_min"], lift - speed * T)
        hi = np.minimum(problem["step_max"], lift + speed * T)
        if np.any(lo > hi):
          continue
        plan = solve_quadprog(**{**problem, "swing_time": T, "step_min": lo, "step_max": hi})
        placed = np.where((np.arange(2) == k)[:, None], np.asarray(feet), plan["footstep"])
        corners = np.concatenate([np.asarray(robot.foot) + f for f in placed])
        # Signed distances to the faces of the hull grown by `grow` (≤ 0 inside).
        faces = {grow: ConvexHull((corners[:, None] + grow * square[None]).reshape(-1, 2))
                 .equations for grow in (0.0, box + float(params.trigger_margin))}
        side = lambda p, grow: float(np.max(faces[grow][:, :2] @ p + faces[grow][:, 2]))
        drift = np.asarray(disturbance[i, :2], float) / (mass * omega**2)
        lasting = plan["xi_f"] + (np.exp(omega * T) - 1) * drift
        capture = side(plan["xi_f"], box + float(params.trigger_margin))
        holds = side(lasting, 0.0)
        plans[T, k] = (plan, capture <= 0, holds <= 0, min(abs(capture), abs(holds)))
    robust = [T for (T, k), p in plans.items() if p[2]]
    pick = max(robust) if robust else min(T for T, _ in plans)
    pool = [k for k in range(2) if (pick, k) in plans and plans[pick, k][1]] or [
        k for k in range(2) if (pick, k) in plans]
    k = min(pool, key=lambda k: plans[pick, k][0]["cost"] * (1.0 + 1e-4 * k))
    # Near a capture boundary or a cost tie float32 may decide the other way: skip those.
    edges = [p[3] for p in plans.values()]
    costs = [plans[pick, j][0]["cost"] for j in pool]
    if min(edges) < 2e-3 or (len(costs) == 2 and abs(costs[0] - costs[1]) <
                              1e-3 * max(costs) + 1e-7):
      continue
    assert bool(stepping[i])
    assert float(swing[i]) == pytest.approx(pick, abs=1e-6), i
    assert int(stance[i]) == k, i
    np.testing.assert_allclose(np.asarray(footstep[i]), plans[pick, k][0]["footstep"], atol=2e-3)
    assert np.all(np.abs(np.asarray(footstep[i]) - np.asarray(feet[1 - k])) <= speed * pick + 1e-5)
    checked += 1
    fast += pick < 0.5
    cut += bool(np.any(np.abs(np.asarray(footstep[i]) - np.asarray(feet[1 - k]))
                       > speed * pick - 1e-3))
  assert checked > 100 and 10 < fast < checked and cut > 5, (checked, fast, cut)


def test_reach_bounds_are_the_step_box_cut_to_the_swing_foot():
  """`reach_bounds` against membership tested point by point: a footstep is allowed iff it
  lies in the step box about the stance foot and within swing_speed·T of the lift-off
  point on each axis; where the two boxes miss, `meet` is false and the bounds stay a
  point of the step box."""
  rng = np.random.default_rng(5)
  n = 400
  robot, feet, zero = PLANT.robot, jnp.array([[0.0, -0.076], [0.0, 0.076]]), jnp.zeros(2)
  obs = _double_stance(robot, feet, zero, zero)
  one = controller.problems(robot, PARAMS, controller.init(robot, PARAMS, obs, False, 0, 2), obs)
  problem = jax.tree.map(lambda x: jnp.broadcast_to(x[0], (n,) + x.shape[1:]), one)
  stance = jnp.asarray(rng.uniform(-0.3, 0.3, (n, 2)), jnp.float32)
  lift = stance + jnp.asarray(rng.uniform(-1.0, 1.0, (n, 2)), jnp.float32)
  speed = jnp.asarray(rng.uniform(0.3, 3.0, n), jnp.float32)
  swing = jnp.asarray(rng.uniform(0.2, 0.6, n), jnp.float32)
  cut, meet = jax.jit(jax.vmap(controller.reach_bounds))(problem._replace(stance=stance), lift,
                                                          speed, swing)
  lo, hi = np.asarray(problem.step_min), np.asarray(problem.step_max)
  grid = np.stack(np.meshgrid(np.linspace(-1.2, 1.2, 97), np.linspace(-1.2, 1.2, 97)), -1)
  grid = grid.reshape(-1, 2)
  met = 0
  for i in range(n):
    reach = float(speed[i] * swing[i])
    inside = (np.all((grid >= lo[i]) & (grid <= hi[i]), 1)
              & np.all(np.abs(grid - (np.asarray(lift[i]) - np.asarray(stance[i]))) <= reach, 1))
    a, b = np.asarray(cut.step_min[i]), np.asarray(cut.step_max[i])
    assert np.all(a <= b) and np.all(a >= lo[i] - 1e-6) and np.all(b <= hi[i] + 1e-6)
    if bool(meet[i]):
      met += 1
      mine = np.all((grid >= a - 1e-6) & (grid <= b + 1e-6), 1)
      # Grid points within float rounding of an edge may differ; none further.
      margin = np.min(np.abs(np.concatenate([grid - a, grid - b], 1)), 1)
      assert np.all((mine == inside) | (margin < 1e-5)), i
    else:
      assert not inside.any(), i
  assert 50 < met < n - 50, met


def test_timing_adaptation_shortens_swings_the_foot_can_make_and_recovers_more(push_sweep):
  """With `adapt_timing` a swing may shorten during the swing (`controller.replan_step`):
  every swing lasts at least `swing_left_min` past its first control step and at most
  the longest of `swing_times`; its footstep lies where the swing foot gets from lift-off
  at `swing_speed` in that swing; some swings end sooner than any lift-off plan would
  (the shortest of `swing_times`); and it recovers every push the defaults (planned at
  lift-off) recover, and more: 250 N sideways, beyond one 0.3 s step's reach, and 300 N
  forward and backward. (7 pushes, 4 s, recorded: `push_sweep`'s program for the
  defaults.)"""
  directions = np.radians([90.0, -90.0, 0.0, 180.0, 45.0, -135.0, 0.0])
  scen = pushes([250.0, 250.0, 300.0, 300.0, 300.0, 300.0, 150.0], directions)
  fixed, _ = rollout.rollout(PLANT, PARAMS, scen, 4.0, record=True)
  adapted, _ = rollout.rollout(PLANT, PARAMS, scen, 4.0, record=True, adapt_timing=True)
  before, after = np.asarray(fixed.recovered), np.asarray(adapted.recovered)
  assert np.all(after >= before) and after.sum() >= before.sum() + 3, (before, after)
  assert np.all(after[:4]) and not np.any(before[:2])   # 250 N sideways
  taken = np.asarray(adapted.step_foot) >= 0
  swing = np.asarray(adapted.step_time - adapted.step_lift)[taken]
  dt = float(PLANT.robot.dt)
  assert np.all(swing >= float(PARAMS.swing_left_min) + dt - 1e-5), swing.min()
  assert np.all(swing <= float(PARAMS.swing_times[-1]) + 1e-5)
  assert np.any(swing < float(PARAMS.swing_times[0]) - dt)
  # The first step's swing foot lifts off where the scenario put it.
  first = np.asarray(adapted.step_foot[:, 0])
  lift = np.asarray(scen.feet)[np.arange(first.size), np.maximum(first, 0)]
  reach = float(PARAMS.swing_speed) * np.asarray(adapted.step_time - adapted.step_lift)[:, 0]
  moved = np.abs(np.asarray(adapted.step_pos[:, 0]) - lift)[first >= 0]
  assert np.all(moved <= reach[first >= 0, None] + 1e-4)


def test_a_fall_is_recorded_and_nothing_non_finite_escapes():
  scen = pushes([0.0, 900.0], [0.0, 1.0], duration=0.5)
  scen = scen._replace(com_vel=scen.com_vel.at[0].set(jnp.nan))
  # Traced, as a blow-up inside a larger program would be: a concrete NaN input is
  # rejected up front (test_bad_rollout_input).
  out, rec = jax.jit(lambda s: rollout.rollout(PLANT, PARAMS, s, 2.0, record=True))(scen)
  assert not np.any(np.asarray(out.recovered))
  assert loop.REASONS[int(out.reason[0])] == "nan"
  assert loop.REASONS[int(out.reason[1])] in ("diverged", "step_limit")
  for name, value in out._asdict().items():
    if name not in ("fall_time", "time_to_rest"):
      assert np.all(np.isfinite(np.asarray(value))), name
  assert np.all(np.isfinite(np.asarray(rec.com[1])))


def test_a_fallen_robot_keeps_the_leaves_its_plant_holds():
  """`loop._freeze`: the state before the fall in the fallen rows, in the leaves the plant's
  `frozen_leaves` marks; the rest, and every leaf of a row still up, as the step left
  them."""

  class Plant:  # keeps `a`, recomputes `b`
    def frozen_leaves(self, state):
      return {"a": True, "b": False}

  before = {"a": jnp.zeros((3, 2)), "b": jnp.zeros(3)}
  after = {"a": jnp.ones((3, 2)), "b": jnp.ones(3)}
  fell = jnp.array([True, False, True])
  out = loop._freeze(Plant(), fell, before, after)
  np.testing.assert_array_equal(out["a"], [[0, 0], [1, 1], [0, 0]])
  np.testing.assert_array_equal(out["b"], [1, 1, 1])
  every = loop._freeze(object(), fell, before, after)   # none marked: every leaf
  np.testing.assert_array_equal(every["b"], [0, 1, 0])


def test_bad_rollout_input():
  with pytest.raises(ValueError, match="horizon"):
    rollout.rollout(PLANT, PARAMS, pushes([1.0], [0.0]), 0.0)
  with pytest.raises(ValueError, match="max_steps"):
    rollout.rollout(PLANT, PARAMS, pushes([1.0], [0.0]), 1.0, max_steps=0)
  with pytest.raises(ValueError, match="empty"):
    rollout.rollout(PLANT, PARAMS, jax.tree.map(lambda x: x[:0], pushes([1.0], [0.0])), 1.0)
  with pytest.raises(ValueError, match="push magnitude: contains NaN"):
    pushes([float("nan")], [0.0])
  nan_com = pushes([1.0, 1.0], [0.0, 0.0])
  nan_com = nan_com._replace(com=nan_com.com.at[1, 0].set(jnp.nan))
  with pytest.raises(ValueError, match=r"com.*NaN.*scenario 1"):
    rollout.rollout(PLANT, PARAMS, nan_com, 1.0)
  with pytest.raises(ValueError, match="plant"):
    rollout.rollout("thor", PARAMS, pushes([1.0], [0.0]), 1.0)
  with pytest.raises(ValueError, match="step_min"):
    controller.check_params(PARAMS._replace(step_min=jnp.array([0.0, 0.7])))
  with pytest.raises(ValueError, match="Q"):
    controller.check_params(PARAMS._replace(Q=jnp.array([-1.0, 0.0])))
  for times in ([0.3, 0.6], [0.4, 0.3], [0.0, 0.5], []):
    with pytest.raises(ValueError, match="swing_times: expected ascending times in"):
      controller.check_params(PARAMS._replace(swing_times=jnp.array(times)))
  for speed in (0.0, -1.0, float("nan"), [1.0, 2.0]):
    with pytest.raises(ValueError, match="swing_speed: expected one speed > 0"):
      controller.check_params(PARAMS._replace(swing_speed=jnp.array(speed)))
  for name in ("timing_weight", "swing_left_min"):
    with pytest.raises(ValueError, match=f"{name}: must be ≥ 0"):
      controller.check_params(PARAMS._replace(**{name: jnp.float32(-0.1)}))
  with pytest.raises(ValueError, match="adapt_timing: shortens the swing by replanning"):
    rollout.rollout(PLANT, PARAMS, pushes([1.0], [0.0]), 1.0, replan=False, adapt_timing=True)
  with pytest.raises(ValueError, match="foot"):
    envs.make("lip", foot=((0.0, 0.0), (0.1, 0.0), (0.2, 0.0)))
  with pytest.raises(ValueError, match="mass"):
    envs.make("lip", mass="59")
  with pytest.raises(ValueError, match="thor"):
    envs.make("thor")
  with pytest.raises(ValueError, match="not a key of the lip plant"):
    envs.make("lip", impl="warp")
