"""The MJX humanoid's physics: the observation of the reduced-order model on full-body dynamics.

`HumanoidEnv(model)`: `reset(key, scenario) -> PhysicsState` and
`step(state, torques) -> PhysicsState`, pure and vmappable, with
`PhysicsState.data` the `mjx.Data`. The observation is the controller's
(`dcmjax.types.Observation`): the whole-body CoM and its velocity, the two
foot reference points (sole centres, x-y; right then left), contact flags and
the measured momentum rate. `envs.humanoid.plant` puts the whole-body
controller on top, as a plant of the `envs.base` interface.

Pushes from the same `envs.push` schedule act on the pelvis through
`xfrc_applied`. The measured momentum rate is m (v_com(t) − v_com(t − h))/h
over the last control step h: what the paper gets by fusing foot force
sensing with rigid-body dynamics, push included, here exact. The robot
balances only through its joint torques: nothing writes qpos or qvel after
`reset`.

Units: m, s, kg, N, N·m. One control step is `substeps` physics steps of the
model's timestep with the torques held.

`differentiable=True` steps a copy of the model with `opt.iterations = 1`, so
that `jax.grad` runs through `mjx.step`: with one iteration MJX's constraint
solver makes exactly one Newton step and no `while_loop`
(`envs.humanoid.mjx_adapter` says where). Its line search is a `scan` of
`opt.ls_iterations` steps with a `cond` that turns the rest into no-ops once
converged, so it differentiates as it is and `ls_iterations` stays the
model's. The cost: each physics step makes one Newton step from the warm start
(the last step's accelerations), not up to the model's 4. While the set of
loaded contact rows stays the same the solver's cost is one quadratic, which
that step solves.

`impl="warp"` steps the physics with MJX-Warp (MuJoCo Warp through MJX's FFI;
needs `warp-lang`, forward only, not differentiable) instead of MJX-JAX. The
`mjx.Data` keeps the fields the controller reads (positions, Jacobian rows
`cdof`, `cvel`, `qfrc_bias`), with two differences that `mjx_adapter.full_m`
and `_refresh` absorb: Warp stores the mass matrix in MuJoCo's sparse layout,
and has no `com_vel`, which is computed here by MJX-JAX's (it reads only the
model's tree, `cdof` and `qvel`). MJX-Warp allocates one contact buffer for
every robot stepped together (a vmap's batch is its worlds): `worlds` sizes
it, at MuJoCo Warp's per-world default times `worlds`, and the plant's
`max_batch` refuses a larger batch. A smaller buffer would overflow and drop
contacts, with only a printed warning.
"""

import copy
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from dcmjax.types import Observation, Scenario
from envs import push as push_lib
from envs.humanoid import mjx_adapter
from envs.humanoid import model as humanoid_model


# MuJoCo's integration state (mjSTATE_INTEGRATION, with the delay history): the fields of
# `mjx.Data` that `mjx.step` reads. It recomputes every other field from them, or passes
# it through unread (fluid forces, sensor-only quantities: tests/test_humanoid_env.py).
INTEGRATION_STATE = ("time", "qpos", "qvel", "act", "history", "qacc_warmstart", "plugin_state",
                     "ctrl", "qfrc_applied", "xfrc_applied", "eq_active", "mocap_pos",
                     "mocap_quat", "userdata")


class PhysicsState(NamedTuple):
  data: mjx.Data
  obs: Observation
  push: push_lib.PushSchedule
  key: jax.Array
  force: jax.Array     # (3,) N, the push applied over the last step
  momentum: jax.Array  # (3,) kg·m/s, m v_com at the end of the last step


class Indices(NamedTuple):
  """Static indices of the spec's parts in the model (numpy, not traced)."""
  pelvis: int
  foot_sites: np.ndarray    # (2,) right, left
  corner_sites: np.ndarray  # (2, 4) right, left
  qadr: np.ndarray          # (J,) the actuated joints' qpos addresses, spec order
  dadr: np.ndarray          # (J,) their dof addresses
  actuators: np.ndarray     # (J,)
  key: int                  # the stand keyframe
  torso: int                # the upper body on the waist (−1: none)
  upper: int                # how many of the actuated joints (the last) are the upper body's


def indices(model: mujoco.MjModel, spec=humanoid_model.THOR_LITE_SPEC) -> Indices:
  humanoid_model.check_spec(model, spec)
  site = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n)
  left, right = 0, 1  # the spec's order
  qadr, dadr, act = humanoid_model.joint_indices(model, spec)
  body = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
  return Indices(
      pelvis=body(spec.pelvis_body),
      foot_sites=np.array([site(spec.foot_sites[right]), site(spec.foot_sites[left])]),
      corner_sites=np.array([[site(n) for n in spec.corner_sites[right]],
                             [site(n) for n in spec.corner_sites[left]]]),
      qadr=qadr, dadr=dadr, actuators=act,
      key=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, spec.stand_key),
      torso=-1 if spec.torso_body is None else body(spec.torso_body),
      upper=len(spec.upper_joints))


def com_state(m: mjx.Model, d: mjx.Data):
  """Whole-body CoM (3,) m and its velocity (3,) m/s from positions and cvel."""
  com = d.subtree_com[0]
  root = jnp.asarray(m.body_rootid)
  offset = d.xipos - d.subtree_com[root]
  vel = d.cvel[:, 3:] + jnp.cross(d.cvel[:, :3], offset)  # each body's CoM velocity
  mass = jnp.asarray(m.body_mass)
  return com, jnp.sum(mass[:, None] * vel, axis=0) / jnp.sum(mass)


def _contact(d: mjx.Data, corner_sites):
  """(2,) bool: a foot is in contact when one of its corners is within 2 mm of the floor."""
  z = d.site_xpos[corner_sites.reshape(-1), 2].reshape(2, -1)
  return jnp.any(z < 2e-3, axis=-1)


IMPLS = ("jax", "warp")
COP_MARGIN = 0.01  # m: the CoP's least distance from a sole's edge


class HumanoidEnv:
  """See the module docstring. `substeps` physics steps per control step.

  `differentiable`: one constraint-solver iteration per physics step, so that
  reverse-mode `jax.grad` runs through `step` (`self.model` is then a copy
  with `opt.iterations = 1`; the model passed in is left as it is).
  `impl`: "jax" (MJX-JAX) or "warp" (MJX-Warp: CUDA GPU or CPU, forward only).
  `worlds`: MJX-Warp only, the most robots stepped together (see the module docstring).
  """

  def __init__(self, model: mujoco.MjModel | None = None, spec=humanoid_model.THOR_LITE_SPEC,
               substeps: int = 2, differentiable: bool = False, impl: str = "jax",
               worlds: int | None = None, cop_margin: float = COP_MARGIN):
    if impl not in IMPLS:
      raise ValueError(f"impl: must be one of {', '.join(IMPLS)}, got {impl!r}")
    if impl == "warp" and differentiable:
      raise ValueError("impl 'warp' is forward only: differentiable=True needs impl 'jax'")
    if impl == "jax" and worlds is not None:
      raise ValueError("worlds: sizes MJX-Warp's contact buffer; impl 'jax' takes none")
    if impl == "warp":
      worlds = 1024 if worlds is None else worlds
      if not (isinstance(worlds, int) and worlds >= 1):
        raise ValueError(f"worlds: must be an integer ≥ 1, got {worlds!r}")
    # Equal envs share compiled programs (an env is static in jit): the bundled
    # model by name, a model passed in by identity.
    self._key = ("thor_lite" if model is None else id(model), spec, substeps, differentiable,
                 impl, worlds, float(cop_margin))
    self.model = humanoid_model.load_model() if model is None else model
    self.differentiable = differentiable
    if differentiable:
      self.model = copy.copy(self.model)
      self.model.opt.iterations = 1  # solver.solve skips its while_loop (see the module docstring)
    self.idx = indices(self.model, spec)
    if substeps < 1:
      raise ValueError(f"substeps: must be ≥ 1, got {substeps}")
    self.substeps = substeps
    self.impl, self.worlds = impl, worlds
    self.mjx_model = mjx.put_model(self.model, impl=impl)
    if impl == "warp":  # MuJoCo Warp's per-world default, for all worlds
      self._naconmax = worlds * mjx_adapter.warp_contacts_per_world(self.model)
      self.mjx_model = mjx_adapter.quiet_iteration_limits(self.mjx_model)
    # com_vel's model: MJX-Warp has no com_vel (see the module docstring).
    self._jax_model = self.mjx_model if impl == "jax" else mjx.put_model(self.model)
    self.mass = float(self.model.body_subtreemass[0])
    self.dt = float(self.model.opt.timestep) * substeps
    stand = mujoco.MjData(self.model)
    mujoco.mj_resetDataKeyframe(self.model, stand, self.idx.key)
    mujoco.mj_forward(self.model, stand)
    self.stand_qpos = np.array(stand.qpos)
    self.stand_com_height = float(stand.subtree_com[0, 2])
    # (2, 4, 3) each sole's corners in its foot site's frame, moved `cop_margin` inwards
    # along both sole axes: where the whole-body controller places contact forces, so the
    # CoP keeps that margin from the sole's edge (at the edge a foot tips).
    if not (np.isfinite(cop_margin) and cop_margin >= 0):
      raise ValueError(f"cop_margin: must be a finite number ≥ 0 m, got {cop_margin!r}")
    sole = []
    for k in range(2):
      R = stand.site_xmat[self.idx.foot_sites[k]].reshape(3, 3)
      local = (stand.site_xpos[self.idx.corner_sites[k]] - stand.site_xpos[self.idx.foot_sites[k]]) @ R
      half = np.abs(local[:, :2]).min(axis=0)
      if np.any(cop_margin >= half):
        raise ValueError(f"cop_margin: {cop_margin} m leaves no sole (half sizes {half} m)")
      local[:, :2] -= cop_margin * np.sign(local[:, :2])
      sole.append(local)
    self.cop_margin = float(cop_margin)
    self.sole = np.round(np.array(sole), 6)
    # (4, 2) that region of the right sole about its centre, m: the controller's foot.
    self.foot = self.sole[0, :, :2]

  def __eq__(self, other):
    return isinstance(other, HumanoidEnv) and self._key == other._key

  def __hash__(self):
    return hash(self._key)

  def _refresh(self, d: mjx.Data) -> mjx.Data:
    """mjx.step leaves the kinematics of the state it started from: brings the
    positions, CoM and cvel up to the new state (no collision or solve)."""
    m = self.mjx_model
    d = mjx.com_pos(m, mjx.kinematics(m, d))
    if self.impl == "jax":
      return mjx.com_vel(m, d)
    shell = mjx.make_data(self._jax_model).replace(cdof=d.cdof, qvel=d.qvel)
    shell = mjx.com_vel(self._jax_model, shell)
    return d.replace(cvel=shell.cvel, cdof_dot=shell.cdof_dot)

  def _observe(self, d: mjx.Data, t, ldot):
    m, idx = self.mjx_model, self.idx
    com, vel = com_state(m, d)
    feet = d.site_xpos[idx.foot_sites, :2]
    return Observation(t, com, vel, feet, _contact(d, idx.corner_sites), ldot)

  def reset(self, key, scenario: Scenario) -> PhysicsState:
    """The stand keyframe; the scenario gives the pushes (feet and CoM come from the model)."""
    m = self.mjx_model
    if self.impl == "warp":
      d = mjx.make_data(self.model, impl="warp", naconmax=self._naconmax)
    else:
      d = mjx.make_data(m)
    d = d.replace(qpos=jnp.asarray(self.stand_qpos, d.qpos.dtype))
    d = mjx.forward(m, d)
    dtype = d.qpos.dtype
    obs = self._observe(d, jnp.zeros((), dtype), jnp.zeros(3, dtype))
    return PhysicsState(d, obs, jax.tree.map(lambda x: jnp.asarray(x, dtype), scenario.push), key,
                        jnp.zeros(3, dtype), self.mass * obs.com_vel)

  def step(self, state: PhysicsState, torques) -> PhysicsState:
    """Holds the (J,) joint torques (N·m, spec order, clipped to the actuator limits)."""
    m, idx = self.mjx_model, self.idx
    force = push_lib.force(state.push, state.obs.t)
    xfrc = jnp.zeros_like(state.data.xfrc_applied).at[idx.pelvis, :3].set(force)
    ctrl = jnp.zeros_like(state.data.ctrl).at[idx.actuators].set(torques)
    d = state.data.replace(ctrl=ctrl, xfrc_applied=xfrc)
    d = jax.lax.fori_loop(0, self.substeps, lambda _, d: mjx.step(m, d), d)
    d = self._refresh(d)
    _, vel = com_state(m, d)
    momentum = self.mass * vel
    ldot = (momentum - state.momentum) / self.dt
    obs = self._observe(d, state.obs.t + self.dt, ldot)
    return PhysicsState(d, obs, state.push, state.key, force, momentum)
