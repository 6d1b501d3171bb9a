"""The MJX humanoid under its whole-body controller, as a plant of the `envs.base` interface.

A step realises what it can of the controller's `Command` (`apply_limits`: the
CoP in the support polygon, the CMP in the box around it), turns its CMP and
VRP height into the momentum rate of Eq. 6/8, and
`wholebody.torques` realises it; a foot commanded up follows
`wholebody.swing_reference` from where it lifted off to the footstep, landing
at `touchdown`. The realised CoP, CMP and momentum rate are those of the
distributed contact forces; a CMP outside the CoP, within `cmp_offset_max`, is
a centroidal moment the upper body makes (`wholebody`).

`robot` is read off the model: its mass, the CoM height at the stand
keyframe, the control period, the right foot's sole corners about its sole
centre (shrunk by `cop_margin`); the CMP box is `cmp_offset_max`.
"""

import importlib.util
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from dcmjax import dcm
from dcmjax.types import (Command, Robot, Scenario, apply_limits, command_support,
                          support_polygon)
from envs.base import Info, Metrics, State
from envs.humanoid import model as humanoid_model
from envs.humanoid import wholebody
from envs.humanoid.env import COP_MARGIN, IMPLS, INTEGRATION_STATE, HumanoidEnv, PhysicsState


# m, |CMP − CoP| per axis (x, y): the box the upper body measurably realises over 0.3 s
# (tests/test_humanoid_control.py commands its edges).
CMP_OFFSET_MAX = (0.01, 0.01)


class HumanoidData(NamedTuple):
  physics: PhysicsState
  lift: jax.Array       # (2, 2) m, each foot's position at its last lift-off
  lift_time: jax.Array  # (2,) s, the time of it
  down: jax.Array       # (2,) bool, the last commanded contact
  held: jax.Array       # (2,) bool, the feet the last step held on the floor
  held_yaw: jax.Array   # (2,) rad, each foot's yaw when it was last put down (held from)


@jax.tree_util.register_pytree_node_class
class HumanoidPlant:
  """See the module docstring. A pytree: `gains` are leaves (so `jax.grad` reaches them),
  `env` is static (equal envs share compiled programs)."""

  name = "humanoid"
  replan = True              # the footstep re-solved during the swing (see controller)
  sets_initial_state = False  # it starts from its stand keyframe; a scenario gives the pushes

  def __init__(self, env: HumanoidEnv, gains: wholebody.WholeBodyGains | None = None,
               cmp_offset_max=CMP_OFFSET_MAX):
    self.env = env
    self.gains = wholebody.default_gains() if gains is None else gains
    self.cmp_offset_max = tuple(float(x) for x in cmp_offset_max)

  def tree_flatten(self):
    return (self.gains,), (self.env, self.cmp_offset_max)

  @classmethod
  def tree_unflatten(cls, static, children):
    env, box = static
    return cls(env, *children, cmp_offset_max=box)

  @property
  def max_batch(self):
    return self.env.worlds

  @property
  def config(self) -> dict:
    """The keys it was made with (`make`)."""
    env = self.env
    return dict(impl=env.impl, max_batch=env.worlds, differentiable=env.differentiable,
                substeps=env.substeps, cop_margin=env.cop_margin, cmp_offset_max=self.cmp_offset_max)

  @property
  def render_model(self) -> mujoco.MjModel:
    return self.env.model

  def scope(self):
    """MJX runs in float32: its programs run with x64 off, whatever the caller's setting."""
    return jax.enable_x64(False)

  @property
  def robot(self) -> Robot:
    env = self.env
    f = lambda x: jnp.asarray(x, jnp.float32)
    return Robot(f(env.mass), f(env.stand_com_height), f(env.dt), f(env.foot),
                 f(self.cmp_offset_max))

  def configuration(self, state: State):
    """(nq,) qpos."""
    return state.data.physics.data.qpos

  def frozen_leaves(self, state: State) -> State:
    """The leaves of `state` a fallen robot keeps (`envs.base`): all but the fields of its
    `mjx.Data` that `mjx.step` recomputes from MuJoCo's integration state
    (`env.INTEGRATION_STATE`). A fallen robot's controller, whose torques are discarded,
    reads those as its last step left them."""
    kept = jax.tree.map(lambda _: True, state)
    d = state.data.physics.data
    flags = jax.tree.map(lambda _: False, d).replace(
        **{f: jax.tree.map(lambda _: True, getattr(d, f)) for f in INTEGRATION_STATE})
    physics = kept.data.physics._replace(data=flags)
    return kept._replace(data=kept.data._replace(physics=physics))

  def _state(self, physics, metrics, lift, lift_time, down, held, held_yaw) -> State:
    obs = physics.obs
    return State(HumanoidData(physics, lift, lift_time, down, held, held_yaw), obs, metrics,
                 Info(support_polygon(self.robot.foot, obs.feet, obs.contact)))

  def reset(self, key, scenario: Scenario) -> State:
    physics = self.env.reset(key, scenario)
    obs = physics.obs
    zeros = lambda n: jnp.zeros(n, obs.com.dtype)
    return self._state(physics, Metrics(zeros(2), zeros(2), zeros(3), zeros(3)), obs.feet,
                       zeros(2), obs.contact, jnp.ones(2, bool), self._feet_yaw(physics))

  def _feet_yaw(self, physics):
    frames = physics.data.site_xmat[jnp.asarray(self.env.idx.foot_sites)].reshape(2, 3, 3)
    return jax.vmap(wholebody.heading)(frames)

  def step(self, state: State, command: Command) -> State:
    env, obs, data = self.env, state.obs, state.data
    # What the feet and the upper body can realise of the command: the CoP in the support
    # polygon of the feet commanded down, the CMP in the box around it.
    robot = self.robot
    _, support = command_support(robot.foot, obs.feet, obs.contact, command)
    wanted_cop, wanted_cmp = apply_limits(command.cop, command.cmp, support,
                                          robot.cmp_offset_max)
    omega, omega_dot = dcm.omega_from_height(obs.com[2], obs.com_vel[2])
    vrp = jnp.concatenate([wanted_cmp, command.vrp_z[None]])
    rate = dcm.momentum_rate(obs.com, vrp, omega, env.mass, omega_dot)
    lifting = data.down & ~command.contact
    lift = jnp.where(lifting[:, None], obs.feet, data.lift)
    lift_time = jnp.where(lifting, obs.t, data.lift_time)
    swing = jax.vmap(wholebody.swing_reference, (0, None, 0, 0))(
        lift, command.footstep, obs.t - lift_time,
        jnp.maximum(command.touchdown - lift_time, env.dt))
    # A foot commanded down that has not touched yet comes straight down where it is; a
    # foot bears load only once it touches.
    landing = (jnp.concatenate([obs.feet, jnp.zeros((2, 1), obs.feet.dtype)], 1),
               jnp.zeros((2, 3), obs.feet.dtype), jnp.zeros((2, 3), obs.feet.dtype))
    swing = jax.tree.map(lambda a, b: jnp.where(command.contact[:, None], a, b), landing, swing)
    # A swing foot that touches in the second half of its swing has landed early: it is
    # held where it touched, and may bear load.
    late = obs.t - lift_time > 0.5 * (command.touchdown - lift_time)
    active = obs.contact & (command.contact | late)
    held_yaw = jnp.where(active & ~data.held, self._feet_yaw(data.physics), data.held_yaw)
    tau, realised, cop, _ = wholebody.torques(
        env.mjx_model, data.physics.data, env.idx, env.sole, rate, wanted_cop, env.mass,
        jnp.asarray(env.stand_qpos, obs.com.dtype), active, held_yaw, self.gains, swing)
    physics = env.step(data.physics, tau)
    cmp = obs.com[:2] - realised[:2] / (env.mass * omega**2)
    return self._state(physics, Metrics(cop, cmp, physics.force, realised), lift, lift_time,
                       command.contact, active, held_yaw)


# The MJX implementation of the full stack on one GPU (`benchmarks/gpu.sh` times both).
GPU_IMPL = "warp"


def default_impl() -> str:
  """MJX-JAX on a CPU; `GPU_IMPL` on a GPU (MJX-JAX there too without warp-lang)."""
  if jax.default_backend() == "gpu" and importlib.util.find_spec("warp") is not None:
    return GPU_IMPL
  return "jax"


def default_config() -> dict:
  """The bundled thor_lite, the model's own constraint solver, 2 physics steps a control
  step, MJX-JAX on a CPU (`default_impl`)."""
  return dict(impl=None, max_batch=None, differentiable=False, substeps=2,
              cop_margin=COP_MARGIN, cmp_offset_max=CMP_OFFSET_MAX, model=None,
              spec=humanoid_model.THOR_LITE_SPEC, gains=None)


def make(impl, max_batch, differentiable, substeps, cop_margin, cmp_offset_max, model, spec,
         gains) -> HumanoidPlant:
  """A `HumanoidPlant` on `HumanoidEnv` (float32, built with x64 off); ValueError names a
  bad key.

  impl: "jax" (MJX-JAX), "warp" (MJX-Warp, needs warp-lang) or None (`default_impl`);
  max_batch: MJX-Warp's most robots stepped together, which size its contact buffer
  (default 1024); differentiable: one constraint-solver iteration per physics step, so
  that reverse mode runs through it; cop_margin: the CoP's least distance from a sole's
  edge, m (the controller's foot is the sole shrunk by it); cmp_offset_max: (2,) m, the
  CMP box the controller may plan with (|CMP − CoP| per axis, made by the upper body);
  model: a `mujoco.MjModel` or an MJCF path (None: thor_lite), named by `spec`.
  """
  impl = default_impl() if impl is None else impl
  if impl not in IMPLS:
    raise ValueError(f"impl: must be one of {', '.join(IMPLS)}, got {impl!r}")
  try:
    box = np.asarray(cmp_offset_max, dtype=float)
  except (TypeError, ValueError):
    box = np.full(0, np.nan)
  if box.shape != (2,) or not np.all(np.isfinite(box)) or np.any(box < 0):
    raise ValueError(f"cmp_offset_max: expected (x, y) finite ≥ 0 m, got {cmp_offset_max!r}")
  if isinstance(model, str):
    model = humanoid_model.load_model(model)
  with jax.enable_x64(False):
    env = HumanoidEnv(model, spec, substeps=substeps, differentiable=bool(differentiable),
                      cop_margin=cop_margin,
                      impl=impl, worlds=max_batch if impl == "warp" else None)
    return HumanoidPlant(env, gains, cmp_offset_max)
