"""MJX-Warp against MJX-JAX and MuJoCo C: the mass matrix, and the full stack's
closed loop on the humanoid. Warp runs on the CPU too (about 2 minutes here); the file runs
where warp-lang is installed (`pip install ".[test,warp]"`), which the default test install
leaves out."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from dcmjax import capture, controller, rollout
from dcmjax.types import quiet_stance
from envs import humanoid, push
from envs.humanoid import mjx_adapter

pytest.importorskip("warp", reason="needs warp-lang: pip install \".[test,warp]\"")


def _c_full_m(model, qpos, qvel):
  data = mujoco.MjData(model)
  data.qpos[:], data.qvel[:] = qpos, qvel
  mujoco.mj_forward(model, data)
  dense = np.zeros((model.nv, model.nv))
  mujoco.mj_fullM(model, data, dense)
  return dense


@pytest.mark.parametrize("impl", humanoid.IMPLS)
def test_full_m_is_mujoco_c_mass_matrix(impl):
  """Dense (MJX-JAX) and sparse (MJX-Warp) storage give C's mj_fullM at a bent pose."""
  env = humanoid.HumanoidEnv(impl=impl, worlds=1 if impl == "warp" else None)
  qpos = env.stand_qpos.copy()
  qpos[env.idx.qadr] += 0.2 * np.sin(np.arange(len(env.idx.qadr)))
  with jax.enable_x64(False):
    d = env.reset(jax.random.key(0), quiet_stance(push.push(0.0, 0.0, 0.0, 1.0))).data
    d = d.replace(qpos=jnp.asarray(qpos, jnp.float32))
    from mujoco import mjx
    d = mjx.forward(env.mjx_model, d)
    M = np.asarray(mjx_adapter.full_m(env.mjx_model, d))
  want = _c_full_m(env.model, qpos, np.zeros(env.model.nv))
  np.testing.assert_allclose(M, want, atol=1e-5 * np.abs(want).max())
  assert np.abs(M - M.T).max() == 0.0


@pytest.fixture(scope="module")
def rollouts():
  """A 0.6 s full-stack rollout of two pushes (40 N sideways, 250 N forward: it steps)
  under each implementation."""
  pushes = [push.make_schedule([40.0, 0.0], [1.2, 0.0], [0.1, 0.0], [0.25, 1.0]),
            push.make_schedule([250.0, 0.0], [0.0, 0.0], [0.1, 0.0], [0.25, 1.0])]
  scen = jax.tree.map(lambda *x: jnp.stack(x), *[quiet_stance(p) for p in pushes])
  out = {}
  with jax.enable_x64(False):
    for impl in humanoid.IMPLS:
      plant = envs.make("humanoid", impl=impl, max_batch=2)
      _, rec = rollout.rollout(plant, controller.default_params(), scen, 0.6, replan=True,
                               record=True)
      out[impl] = jax.tree.map(np.asarray, rec)
  return out


def test_warp_closed_loop_matches_jax(rollouts):
  """The two physics implementations give the same closed loop, step included."""
  jx, wp = rollouts["jax"], rollouts["warp"]
  assert np.isfinite(wp.com).all()
  np.testing.assert_allclose(wp.com, jx.com, atol=2e-4)          # m
  np.testing.assert_allclose(wp.xi, jx.xi, atol=1e-3)            # m
  np.testing.assert_array_equal(wp.contact, jx.contact)
  assert not jx.contact[1, -1].all(), "the 250 N push should have lifted a foot"
  # the pushes moved the robots: the comparison is not of two robots at rest
  assert np.abs(jx.com[:, -1, :2] - jx.com[:, 0, :2]).max() > 0.02


def test_batch_over_warp_worlds_is_refused():
  """MJX-Warp's contact buffer holds `worlds` robots: a larger batch would drop contacts."""
  plant = envs.make("humanoid", impl="warp", max_batch=1)
  scen = jax.tree.map(lambda x: jnp.stack([x, x]),
                      quiet_stance(push.make_schedule([0.0, 0.0], [0.0, 0.0], [0.1, 0.0],
                                                          [0.25, 1.0])))
  with pytest.raises(ValueError, match=r"batch of 2 exceeds the humanoid plant's max_batch \(1\)"):
    rollout.rollout(plant, controller.default_params(), scen, 0.1)


def test_bad_impl_is_refused():
  with pytest.raises(ValueError, match="impl: must be one of jax, warp"):
    humanoid.HumanoidEnv(impl="cuda")
  with pytest.raises(ValueError, match="forward only"):
    humanoid.HumanoidEnv(impl="warp", differentiable=True)
  with pytest.raises(ValueError, match="worlds: must be an integer"):
    humanoid.HumanoidEnv(impl="warp", worlds=0)
  with pytest.raises(ValueError, match="impl 'jax' takes none"):
    humanoid.HumanoidEnv(worlds=4)
  with pytest.raises(ValueError, match="backend: the lip plant takes none"):
    capture.resolve(capture.CaptureConfig(backend="warp"))
