"""The types a controller and a plant exchange, owned by neither plant.

`Robot` is what the controller knows of a plant; `Scenario` is one rollout's
initial condition and pushes; each control step the plant gives an
`Observation` and takes a `Command`. Geometry shared by both sides: the
support polygon of the feet in contact (`support_polygon`, `command_support`) and
the CoP and CMP a plant can realise (`apply_limits`). World frame, x forward, y left,
z up; m, s, kg, N.
"""

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

from dcmjax import cpu, dcm, polygon

if TYPE_CHECKING:
  from envs.push import PushSchedule

RIGHT, LEFT = 0, 1  # the feet's order in every (2, ...) array


class Robot(NamedTuple):
  """What the controller knows of a plant."""
  mass: jax.Array            # () kg
  height: jax.Array          # () standing CoM height above the ground, m
  dt: jax.Array              # () control period, s
  foot: jax.Array            # (N, 2) foot corners about the foot's reference point, CCW, m
  cmp_offset_max: jax.Array  # (2,) bound on |CMP − CoP| per axis the plant realises, m

  @property
  def omega(self):
    """ω = √(g/height) at the standing height, 1/s (Eq. 1)."""
    return jnp.sqrt(dcm.GRAVITY / self.height)


class Scenario(NamedTuple):
  """One rollout's initial condition and disturbances (vmap over a batch of them).

  A plant that starts from its own model (the humanoid's stand keyframe) takes
  only the pushes; see the plant's `sets_initial_state`.
  """
  push: "PushSchedule"  # (P,) pushes on the CoM (`envs.push`)
  feet: jax.Array      # (2, 2) right, left foot reference points, m
  contact: jax.Array   # (2,) bool, feet on the ground at t = 0
  com: jax.Array       # (2,) initial CoM x-y, m
  com_vel: jax.Array   # (2,) initial CoM velocity, m/s
  dz: jax.Array        # () initial CoM height minus the robot's height, m
  step_now: jax.Array  # () bool: start a step at t = 0 ...
  stance: jax.Array    # () int32: ... on this foot (RIGHT or LEFT)


class Observation(NamedTuple):
  """What a controller sees: the centroidal state, the feet and the sensed l̇."""
  t: jax.Array         # () s
  com: jax.Array       # (3,) m
  com_vel: jax.Array   # (3,) m/s
  feet: jax.Array      # (2, 2) right, left foot reference points, m
  contact: jax.Array   # (2,) bool
  ldot: jax.Array      # (3,) measured momentum rate, N


class Command(NamedTuple):
  """What a controller asks of the plant for one control step."""
  cop: jax.Array        # (2,) desired CoP, m
  cmp: jax.Array        # (2,) desired CMP, m
  vrp_z: jax.Array      # () the VRP's height, m
  contact: jax.Array    # (2,) bool, desired contact
  footstep: jax.Array   # (2,) where a foot coming down lands, m
  touchdown: jax.Array  # () s, when it lands (a swing foot's timing)


def quiet_stance(push: "PushSchedule", stance_width=0.152, dtype=jnp.float32) -> Scenario:
  """Quiet double stance, feet side by side (paper: centres at y = ±0.076 m), CoM between."""
  half = 0.5 * stance_width
  return Scenario(push, jnp.array([[0.0, -half], [0.0, half]], dtype), jnp.array([True, True]),
                  jnp.zeros(2, dtype), jnp.zeros(2, dtype), jnp.zeros((), dtype),
                  jnp.asarray(False), jnp.asarray(0))


def support_polygon(foot, feet, contact):
  """The support polygon of the feet in contact, (2N, 2) corners (see `polygon.sweep`).

  With no foot in contact it is the right foot's, so shapes stay static; a
  rollout reports that state as a fall.
  """
  # The base foot by a select, not feet[index]: a gather under vmap, slow on XLA:CPU.
  base = jnp.where(contact[0] | ~contact[1], feet[0], feet[1])
  shift = jnp.where(contact[0] & contact[1], feet[1] - feet[0], 0.0)
  # Read by the projection, the trigger and the monitor: computed once (`cpu.materialise`).
  return cpu.materialise(polygon.sweep(foot + base, shift))


def command_support(foot, feet, contact, command: Command):
  """The feet once `command`'s contact flags take effect, (2, 2) m (a foot coming down
  lands at the command's footstep), and the support polygon of those commanded down
  (`support_polygon`): where a plant holds the command's CoP (`apply_limits`). `feet`,
  `contact`: the observed ones."""
  landing = command.contact & ~contact
  feet = jnp.where(landing[:, None], command.footstep, feet)
  return feet, support_polygon(foot, feet, command.contact)


def apply_limits(cop_cmd, cmp_cmd, support, cmp_offset_max):
  """The CoP and CMP a plant can realise: the CoP projected on the support
  polygon, and the CMP the point nearest the commanded one within the offset
  box around that CoP.

  Args:
    cop_cmd, cmp_cmd: (2,) commanded CoP and CMP, m.
    support: (N, 2) counter-clockwise support polygon, m.
    cmp_offset_max: (2,) bound on |CMP − CoP| per axis, m.
  """
  cop = polygon.project(cop_cmd, support)
  return cop, cop + jnp.clip(cmp_cmd - cop, -cmp_offset_max, cmp_offset_max)
