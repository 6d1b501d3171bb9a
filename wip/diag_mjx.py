import sys; sys.path.insert(0, "/work/wbc")
exec(open("/work/scratch/diag_wbc.py").read().split("data = mujoco.MjData(m)")[0])
data = mujoco.MjData(m); mujoco.mj_resetDataKeyframe(m, data, idx.key); mujoco.mj_forward(m, data)
feet0 = data.site_xpos[idx.foot_sites].copy()
target = feet0.copy(); target[1, 2] = 0.05
with jax.enable_x64(False):
  d = mjx.put_data(m, data)
  @jax.jit
  def step(d, k):
    a = jnp.where(k < 15, jnp.array([True, True]), jnp.array([True, False]))
    c = jnp.where(k < 15, feet0[0, :2], feet0[0, :2] + jnp.array([0.07, 0.0]))
    tau, realised, cop, f, ok = control(d, c.astype(jnp.float32), a, jnp.asarray(target, jnp.float32))
    d = d.replace(ctrl=d.ctrl.at[jnp.asarray(idx.actuators)].set(tau))
    d = jax.lax.fori_loop(0, E.substeps, lambda _, d: mjx.step(E.mjx_model, d), d)
    return mjx.forward(E.mjx_model, d), f
  for k in range(60):
    d, f = step(d, k)
    if k % 5 == 0:
      feet = np.asarray(d.site_xpos)[idx.foot_sites]
      slip = np.linalg.norm(feet[:, :2] - feet0[:, :2], axis=1)
      print(k, "planned R", np.round(np.asarray(f).reshape(2,-1,3).sum(1)[0],1), "slip mm", np.round(slip*1000,2), "pelvis z", float(d.qpos[2]))
