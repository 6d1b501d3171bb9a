"""The MJX humanoid plant against MuJoCo C and Newton's second law."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dcmjax.types import quiet_stance
from envs import humanoid, push

KP, KD = 1000.0, 20.0  # a stiff joint PD about the stand pose: a plant check, not the controller


@pytest.fixture(scope="module")
def env():
  return humanoid.HumanoidEnv()


def pd_torques(qpos_leg, qvel_leg, bias_leg, q_star):
  """The same hold law for both simulators: gravity/bias compensation plus joint PD."""
  return bias_leg + KP * (q_star - qpos_leg) - KD * qvel_leg


@pytest.fixture(scope="module")
def programs(env):
  """The compiled programs the tests here share (float32): the reset, and `run`: 1 s of
  control steps from a state under the hold law times `gain` (0: no torque), each step's
  qpos, measured momentum rate and contact flags."""
  idx = env.idx
  q_star = env.stand_qpos[idx.qadr]
  steps = int(round(1.0 / env.dt))

  @jax.jit
  def run(state, gain):
    def body(state, _):
      d = state.data
      tau = gain * pd_torques(d.qpos[idx.qadr], d.qvel[idx.dadr], d.qfrc_bias[idx.dadr],
                              jnp.asarray(q_star, d.qpos.dtype))
      state = env.step(state, tau)
      return state, (state.data.qpos, state.obs.ldot, state.obs.contact)
    return jax.lax.scan(body, state, None, length=steps)[1]

  return jax.jit(env.reset), run


def test_mjx_rollout_agrees_with_mujoco_c(env, programs):
  """1 s under the same controller and a 60 N pelvis push: float32 MJX beside float64 C."""
  idx = env.idx
  schedule = push.push(60.0, 0.4, onset=0.2, duration=0.25)
  q_star = env.stand_qpos[idx.qadr]
  reset, run = programs
  with jax.enable_x64(False):
    state = reset(jax.random.key(0), quiet_stance(schedule))
    mjx_qpos = np.asarray(run(state, jnp.float32(1.0))[0])
  steps = len(mjx_qpos)

  model = env.model
  data = mujoco.MjData(model)
  mujoco.mj_resetDataKeyframe(model, data, idx.key)
  mujoco.mj_forward(model, data)
  c_qpos = []
  for k in range(steps):
    t = k * env.dt
    data.ctrl[idx.actuators] = pd_torques(data.qpos[idx.qadr], data.qvel[idx.dadr],
                                          data.qfrc_bias[idx.dadr], q_star)
    data.xfrc_applied[:] = 0.0
    data.xfrc_applied[idx.pelvis, :3] = np.asarray(push.force(schedule, t))
    for _ in range(env.substeps):
      mujoco.mj_step(model, data)
    c_qpos.append(data.qpos.copy())
  c_qpos = np.array(c_qpos)
  moved = np.max(np.abs(c_qpos[:, 0] - c_qpos[0, 0]))
  assert moved > 0.005  # the push moved the pelvis, so the comparison means something
  error = np.max(np.abs(mjx_qpos - c_qpos), axis=0)
  print(f"\nMJX vs MuJoCo C over 1 s: pelvis max |Δx| {error[:3].max():.2e} m (moved {moved:.3f} m),"
        f" joints max {error[7:].max():.2e} rad")
  assert error[:3].max() < 1e-3
  assert error[7:].max() < 1e-2


def test_measured_momentum_rate_is_gravity_plus_push_in_free_fall(env, programs):
  """Off the ground, m·Δv_com/Δt must equal m g + F.

  To first order in the step: v_com = J_com(q) q̇ is evaluated at two
  configurations, and the push on the pelvis (not at the CoM) turns the body.
  The robot is lifted 1 m off the stand and falls without torque (`run`, gain 0); the
  third step's momentum rate is read, long before it lands. Each part is jitted (MJX op
  by op takes about a minute to dispatch a reset on this CPU).
  """
  from mujoco import mjx
  schedule = push.push(50.0, 1.0, onset=0.0, duration=1.0)
  reset, run = programs

  @jax.jit
  def lift(state):
    lifted = mjx.forward(env.mjx_model, state.data.replace(qpos=state.data.qpos.at[2].add(1.0)))
    return state._replace(data=lifted,
                          momentum=env.mass * humanoid.com_state(env.mjx_model, lifted)[1])

  with jax.enable_x64(False):
    state = reset(jax.random.key(0), quiet_stance(schedule))
    _, ldot, contact = run(lift(state), jnp.float32(0.0))
  expected = np.array([50 * np.cos(1.0), 50 * np.sin(1.0), -env.mass * 9.81])
  np.testing.assert_allclose(np.asarray(ldot[2]), expected, rtol=0.02, atol=0.05)
  assert not np.any(np.asarray(contact[2]))
  # The observation at the stand keyframe.
  np.testing.assert_allclose(np.asarray(state.obs.feet), [[0.0, -0.076], [0.0, 0.076]],
                             atol=2e-3)
  np.testing.assert_allclose(float(state.obs.com[2]), 0.94, atol=0.02)
  assert np.all(np.asarray(state.obs.contact))
  assert abs(env.mass - 59.0) < 0.5
  with pytest.raises(ValueError, match="substeps"):
    humanoid.HumanoidEnv(env.model, substeps=0)


def test_mjx_step_reads_only_the_integration_state(env, programs):
  """What a fallen humanoid's freeze rests on (`HumanoidPlant.frozen_leaves`): `mjx.step`
  from a state whose other `mjx.Data` fields are all NaN gives, bit for bit, the step from
  the state itself, mid-push with the feet in contact, in every field it computes; the few it
  does not compute (fluid forces, sensor-only quantities) it passes through. And
  `frozen_leaves` keeps those fields and every leaf of the plant state outside `mjx.Data`."""
  from mujoco import mjx
  from envs.humanoid.env import INTEGRATION_STATE
  reset, _ = programs
  schedule = push.push(60.0, 0.4, onset=0.0, duration=0.25)  # as above: the same reset program
  with jax.enable_x64(False):
    d = reset(jax.random.key(0), quiet_stance(schedule)).data
    step = jax.jit(lambda d: mjx.step(env.mjx_model, d))
    d = step(step(d))
    nan = lambda x: jnp.full_like(x, jnp.nan) if jnp.issubdtype(x.dtype, jnp.floating) else x
    scrambled = jax.tree.map(nan, d).replace(**{f: getattr(d, f) for f in INTEGRATION_STATE})
    assert np.isnan(np.asarray(scrambled.qfrc_bias)).all()
    passed = 0
    for (path, x), y, x0, y0 in zip(jax.tree_util.tree_leaves_with_path(step(d)),
                                    *(map(np.asarray, jax.tree.leaves(t))
                                      for t in (step(scrambled), d, scrambled))):
      x = np.asarray(x)
      through = np.array_equal(x, x0) and np.array_equal(y, y0, equal_nan=True)
      passed += int(through and not np.array_equal(y, x))
      if not through:
        np.testing.assert_array_equal(y, x, err_msg=jax.tree_util.keystr(path))
    assert 0 < passed <= 8
  plant = humanoid.HumanoidPlant(env)
  with plant.scope():
    state = jax.eval_shape(plant.reset, jax.random.key(0), quiet_stance(push.push(0.0, 0.0)))
  kept = plant.frozen_leaves(state)
  data = kept.data.physics.data
  assert all(all(jax.tree.leaves(getattr(data, f))) for f in INTEGRATION_STATE)
  assert not any(jax.tree.leaves(data.replace(**{f: False for f in INTEGRATION_STATE})))
  others = kept._replace(data=kept.data._replace(physics=kept.data.physics._replace(data=None)))
  assert all(jax.tree.leaves(others))


def test_another_humanoid_runs_through_its_spec(env):
  """A humanoid whose names differ (here thor_lite with every name changed) runs once a
  `HumanoidSpec` names its parts; the spec's names are what the plant reads."""
  from envs.humanoid import model as hm
  with open(hm.MODEL_PATH) as f:
    xml = f.read()
  renamed = xml.replace("left_", "l_").replace("right_", "r_").replace('"pelvis"', '"base"')
  other = hm.load_model_from_string(renamed)
  ren = lambda n: n.replace("left_", "l_").replace("right_", "r_")
  spec = hm.HumanoidSpec(
      pelvis_body="base", foot_sites=tuple(map(ren, hm.THOR_LITE_SPEC.foot_sites)),
      corner_sites=tuple(tuple(map(ren, c)) for c in hm.THOR_LITE_SPEC.corner_sites),
      leg_joints=tuple(map(ren, hm.THOR_LITE_SPEC.leg_joints)),
      actuators=tuple(map(ren, hm.THOR_LITE_SPEC.actuators)),
      upper_joints=hm.THOR_LITE_SPEC.upper_joints, torso_body="torso")
  with pytest.raises(ValueError, match="'pelvis' missing"):
    humanoid.HumanoidEnv(other)  # the bundled spec's names are not there
  mirrored = humanoid.HumanoidEnv(other, spec)
  with jax.enable_x64(False):
    obs = jax.jit(mirrored.reset)(jax.random.key(0),
                                  quiet_stance(push.push(0.0, 0.0))).obs
  # Against MuJoCo C on the bundled model, by the bundled names.
  stand = hm.stand_data(env.model)
  site = lambda n: stand.site_xpos[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, n)]
  np.testing.assert_allclose(np.asarray(obs.feet), [site("right_foot")[:2], site("left_foot")[:2]],
                             atol=1e-5)
  np.testing.assert_allclose(np.asarray(obs.com), stand.subtree_com[0], atol=1e-5)
  assert np.all(np.asarray(obs.contact))
  assert mirrored.idx.pelvis == env.idx.pelvis and mirrored.mass == env.mass


def test_contact_jacobians_match_mujoco_c_at_each_corner(env):
  """The corners' Jacobians, built from the two foot sites' (jacp − [r]× jacr), against C
  MuJoCo's `mj_jac` at each corner, on a pose with every joint moved off the stand."""
  from mujoco import mjx

  from envs.humanoid import wholebody
  model = env.model
  data = mujoco.MjData(model)
  mujoco.mj_resetDataKeyframe(model, data, env.idx.key)
  data.qpos[7:] += 0.1 * np.sin(np.arange(model.nq - 7))
  data.qpos[3:7] = [0.98, 0.1, -0.1, 0.1]
  data.qpos[3:7] /= np.linalg.norm(data.qpos[3:7])
  mujoco.mj_forward(model, data)
  with jax.enable_x64(False):
    corners, jc, _ = jax.jit(lambda m, d: wholebody.contact_jacobians(m, d, env.idx, env.sole))(
        env.mjx_model, mjx.put_data(model, data))
  corners, jc = np.asarray(corners), np.asarray(jc).reshape(-1, 3, model.nv)
  bodies = np.repeat(model.site_bodyid[list(env.idx.foot_sites)], env.sole.shape[1])
  for c, (point, body) in enumerate(zip(corners, bodies)):
    jacp = np.zeros((3, model.nv))
    mujoco.mj_jac(model, data, jacp, None, point.astype(float), int(body))
    np.testing.assert_allclose(jc[c], jacp, atol=2e-6)
