"""The bundled humanoid MJCF (thor_lite): numbers, names, contacts, physics, MJX against C."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs.humanoid import model as hm


@pytest.fixture(scope="module")
def model():
  return hm.load_model()


@pytest.fixture(scope="module")
def xml():
  with open(hm.MODEL_PATH) as f:
    return f.read()


def test_loads_in_c_and_converts_to_mjx(model):
  assert (model.nq, model.nv, model.nu) == (22, 21, 15)
  assert model.opt.timestep <= 0.005
  mx = mjx.put_model(model)
  assert mx.nv == model.nv and mx.nu == model.nu


def test_mass_com_and_feet_at_stand(model):
  d = hm.stand_data(model)
  assert hm.total_mass(model) == pytest.approx(59.0, abs=0.5)
  assert hm.com_height(model, d) == pytest.approx(0.94, abs=0.02)
  left, right = (d.site(n).xpos for n in hm.THOR_LITE_SPEC.foot_sites)
  assert left[1] == pytest.approx(0.076, abs=0.005)
  assert right[1] == pytest.approx(-0.076, abs=0.005)
  # Quiet stance: the CoM over the middle of the two feet (m).
  np.testing.assert_allclose(d.subtree_com[0, :2], 0.5 * (left[:2] + right[:2]), atol=0.01)
  for corners, centre in zip(hm.THOR_LITE_SPEC.corner_sites, (left, right)):
    xyz = np.array([d.site(n).xpos for n in corners])
    np.testing.assert_allclose(xyz[:, 2], 0.0, atol=1e-3)   # soles flat on the ground
    np.testing.assert_allclose(xyz[:, :2].mean(0), centre[:2], atol=1e-9)
    size = xyz[:, :2].max(0) - xyz[:, :2].min(0)
    np.testing.assert_allclose(size, [0.20, 0.10], atol=1e-6)  # long side along x
  assert abs(left[2]) < 1e-3 and abs(right[2]) < 1e-3


def test_bundled_model_matches_its_spec(model):
  hm.check_spec(model, hm.THOR_LITE_SPEC)


@pytest.mark.parametrize("old, new, missing", [
    ('<site name="left_foot_corner_2" pos="0.12 0.05 -0.08"/>', "", "left_foot_corner_2"),
    ('<motor name="right_knee"', '<motor name="right_knee_motor"', "right_knee"),
    ('<key name="stand"', '<key name="crouch"', "stand"),
])
def test_spec_check_names_what_is_missing(xml, old, new, missing):
  assert old in xml
  modified = hm.load_model_from_string(xml.replace(old, new))
  with pytest.raises(ValueError, match=missing):
    hm.check_spec(modified, hm.THOR_LITE_SPEC)


def test_stand_touches_the_ground_at_the_eight_corners_only(model):
  d = hm.stand_data(model)
  assert d.ncon == 8
  floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
  corners = np.array([d.site(n).xpos for c in hm.THOR_LITE_SPEC.corner_sites for n in c])
  for c in d.contact[:d.ncon]:
    assert floor in (c.geom1, c.geom2)
    assert np.min(np.linalg.norm(corners[:, :2] - c.pos[:2], axis=1)) < 1e-3


def test_pd_with_gravity_compensation_holds_stand_for_2s(model):
  """Model check only: joint PD + qfrc_bias feedforward, torques clipped to the limits."""
  d = hm.stand_data(model)
  qadr, dadr, act = hm.joint_indices(model)
  q_ref, z0 = d.qpos[qadr].copy(), d.qpos[2]
  lo, hi = model.actuator_ctrlrange[act].T
  kp, kd = 2000.0, 40.0   # N*m/rad, N*m*s/rad
  heights, uprights = [], []
  for _ in range(int(round(2.0 / model.opt.timestep))):
    tau = d.qfrc_bias[dadr] + kp * (q_ref - d.qpos[qadr]) - kd * d.qvel[dadr]
    d.ctrl[act] = np.clip(tau, lo, hi)
    mujoco.mj_step(model, d)
    heights.append(d.qpos[2])
    uprights.append(d.body("pelvis").xmat[8])   # z of the pelvis z axis
  assert np.all(np.isfinite(d.qpos))
  assert np.max(np.abs(np.array(heights) - z0)) < 0.02
  assert np.min(uprights) > np.cos(np.deg2rad(5.0))
  assert d.ncon == 8


def test_mjx_float32_tracks_c_float64_for_20_steps(model):
  d = hm.stand_data(model)
  c = mujoco.MjData(model)
  mujoco.mj_copyData(c, model, d)
  with jax.enable_x64(False):
    mx, dx = mjx.put_model(model), mjx.put_data(model, d)
    assert dx.qpos.dtype == np.float32
    step = jax.jit(mjx.step)
    errors = []
    for _ in range(20):
      dx = step(mx, dx)
      mujoco.mj_step(model, c)
      errors.append(np.max(np.abs(np.asarray(dx.qpos, np.float64) - c.qpos)))
  print(f"max |qpos_mjx - qpos_c| over 20 steps: {max(errors):.2e}")
  # Zero control: the knees start to fold, so the state does move (m).
  assert np.max(np.abs(c.qpos - d.qpos)) > 1e-4
  assert max(errors) < 1e-4


def test_malformed_or_missing_mjcf_raises_value_error(tmp_path):
  with pytest.raises(ValueError, match="does not compile"):
    hm.load_model_from_string("<mujoco><worldbody><body name='a'></worldbody></mujoco>")
  bad = tmp_path / "bad.xml"
  bad.write_text("<mujoco><worldbody><geom type='sphere' size='x'/></worldbody></mujoco>")
  with pytest.raises(ValueError, match="does not compile"):
    hm.load_model(bad)
  with pytest.raises(ValueError, match="not found"):
    hm.load_model(tmp_path / "missing.xml")


def test_foot_yaw_is_the_pelvis_turn_at_stand(model):
  """Turning the whole stand pose by θ about z turns both feet by θ (closed form)."""
  stand = hm.stand_data(model).qpos.copy()
  rows = []
  for theta in (0.0, 0.3, -1.2, 3.0):
    q = stand.copy()
    q[3:7] = [np.cos(theta / 2), 0.0, 0.0, np.sin(theta / 2)]
    rows.append(q)
  yaw = hm.foot_yaw(model, np.array(rows))
  np.testing.assert_allclose(yaw, np.repeat([[0.0], [0.3], [-1.2], [3.0]], 2, axis=1), atol=1e-9)
  with pytest.raises(ValueError, match="qpos"):
    hm.foot_yaw(model, stand)
