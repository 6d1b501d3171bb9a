"""Diagnostic: the whole-body controller's planned contact forces against MuJoCo C's, per foot.
Run on the humanoid-wbc branch. Physics in C MuJoCo, torques from the JAX whole-body controller."""
import sys, numpy as np, jax, jax.numpy as jnp, mujoco
from mujoco import mjx
sys.path.insert(0, "/work/wbc")
from envs.humanoid import env as henv, wholebody, model as hm
from dcmjax import dcm

case = sys.argv[1] if len(sys.argv) > 1 else "double"
E = henv.HumanoidEnv()
m, idx = E.model, E.idx
gains = wholebody.default_gains()
stand_q = jnp.asarray(E.stand_qpos, jnp.float32)

@jax.jit
def control(d, cmp, active, swing_target):
  com = d.subtree_com[0]
  omega = jnp.sqrt(9.81 / com[2])
  vrp = jnp.concatenate([cmp, com[2:3]])
  rate = dcm.momentum_rate(com, vrp, omega, E.mass, 0.0)
  feet = d.site_xpos[jnp.asarray(idx.foot_sites)]
  pos = jnp.where(active[:, None], feet * jnp.array([1, 1, 0.0]), swing_target)
  swing = (pos, jnp.zeros((2, 3)), jnp.zeros((2, 3)))
  tau, realised, cop, dist = wholebody.torques(E.mjx_model, d, idx, E.sole, rate, E.mass, stand_q,
                                               active, gains, swing)
  return tau, realised, cop, dist.forces, dist.converged

data = mujoco.MjData(m)
mujoco.mj_resetDataKeyframe(m, data, idx.key)
mujoco.mj_forward(m, data)
feet0 = data.site_xpos[idx.foot_sites].copy()
active = np.array([True, True])
cmp = np.array(feet0[:, :2].mean(0))
target = feet0.copy()
if case == "single":
  active = np.array([True, False]); target[1, 2] = 0.05
  cmp = feet0[0, :2].copy()
if case == "single_toe":
  active = np.array([True, False]); target[1, 2] = 0.05
  cmp = feet0[0, :2] + np.array([0.07, 0.0])
with jax.enable_x64(False):
  for k in range(int(sys.argv[2]) if len(sys.argv) > 2 else 60):
    if case.startswith("single") and k < 15:  # shift the weight first
      a, c = np.array([True, True]), feet0[0, :2]
    else:
      a, c = active, cmp
    d = mjx.put_data(m, data)
    tau, realised, cop, f, ok = control(d, jnp.asarray(c, jnp.float32), jnp.asarray(a),
                                        jnp.asarray(target, jnp.float32))
    data.ctrl[idx.actuators] = np.asarray(tau)
    for _ in range(E.substeps):
      mujoco.mj_step(m, data)
    # C MuJoCo's contact forces per foot (world), and the planned ones.
    sim = np.zeros((2, 3))
    for i in range(data.ncon):
      con = data.contact[i]
      fr = np.zeros(6); mujoco.mj_contactForce(m, data, i, fr)
      frame = con.frame.reshape(3, 3)
      fw = frame.T @ fr[:3]
      body = m.geom_bodyid[con.geom2] if m.geom_bodyid[con.geom1] == 0 else m.geom_bodyid[con.geom1]
      foot = 0 if m.body(body).name.startswith("right") else 1
      sign = 1.0 if m.geom_bodyid[con.geom1] == 0 else -1.0
      sim[foot] += sign * fw
    planned = np.asarray(f).reshape(2, -1, 3).sum(1)
    slip = np.linalg.norm(data.site_xpos[idx.foot_sites][:, :2] - feet0[:, :2], axis=1)
    if k % 5 == 0:
      print(f"{k:3d} conv {bool(ok)} tau|max {np.abs(np.asarray(tau)).max():6.1f} "
            f"planned R {np.round(planned[0],1)} L {np.round(planned[1],1)} | sim R {np.round(sim[0],1)} L {np.round(sim[1],1)} "
            f"slip {np.round(slip*1000,2)} mm  pelvis z {data.qpos[2]:.4f}")
