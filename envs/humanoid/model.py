"""The MuJoCo humanoid the MJX plant simulates: loading, naming, basic quantities.

The bundled model, `thor_lite.xml` (59 kg, sized after THOR; see
`envs/humanoid/assets/README.md`), is one choice: any humanoid MJCF can stand in if a
`HumanoidSpec` names its pelvis body, foot sites, foot corner sites, leg joints,
upper-body joints and torso (optional), actuators, and it has a `stand` keyframe. `check_spec` says what is missing.
"""

import dataclasses
import os

import mujoco
import numpy as np

MODEL_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "thor_lite.xml")

_SIDES = ("left", "right")
_LEG_JOINTS = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")
_WAIST = ("waist_yaw", "waist_pitch", "waist_roll")


@dataclasses.dataclass(frozen=True)
class HumanoidSpec:
  """Names in a humanoid MJCF that the plant relies on.

  Foot sites are at the sole centres; corner sites are at the sole corners,
  four per foot, counter-clockwise from above. Joints and actuators are in
  one fixed order (left leg, right leg, then the upper body's), actuator i
  driving joint i. The upper body (`torso_body` on `upper_joints`, a waist) is
  what makes a centroidal moment; a model without one has a zero CMP box.
  """
  pelvis_body: str
  foot_sites: tuple[str, ...]                    # (left, right)
  corner_sites: tuple[tuple[str, ...], ...]      # (left corners, right corners)
  leg_joints: tuple[str, ...]
  actuators: tuple[str, ...]
  stand_key: str = "stand"
  upper_joints: tuple[str, ...] = ()
  torso_body: str | None = None

  @property
  def joints(self) -> tuple[str, ...]:
    """Every actuated joint: the legs', then the upper body's."""
    return self.leg_joints + self.upper_joints


THOR_LITE_SPEC = HumanoidSpec(
    pelvis_body="pelvis",
    foot_sites=tuple(f"{s}_foot" for s in _SIDES),
    corner_sites=tuple(tuple(f"{s}_foot_corner_{i}" for i in range(4)) for s in _SIDES),
    leg_joints=tuple(f"{s}_{j}" for s in _SIDES for j in _LEG_JOINTS),
    actuators=tuple(f"{s}_{j}" for s in _SIDES for j in _LEG_JOINTS) + _WAIST,
    upper_joints=_WAIST,
    torso_body="torso",
)


def load_model(path=None) -> mujoco.MjModel:
  """Compiles an MJCF file (default: the bundled thor_lite); ValueError if it can't."""
  path = MODEL_PATH if path is None else os.fspath(path)
  if not os.path.isfile(path):
    raise ValueError(f"humanoid MJCF not found: {path}")
  try:
    return mujoco.MjModel.from_xml_path(path)
  except Exception as e:  # mujoco raises ValueError today; keep the message either way
    raise ValueError(f"humanoid MJCF {path} does not compile: {e}") from None


def load_model_from_string(xml: str) -> mujoco.MjModel:
  """Compiles MJCF text; ValueError if it can't."""
  try:
    return mujoco.MjModel.from_xml_string(xml)
  except Exception as e:
    raise ValueError(f"humanoid MJCF does not compile: {e}") from None


def _id(model, objtype, name):
  return mujoco.mj_name2id(model, objtype, name)


def check_spec(model: mujoco.MjModel, spec: HumanoidSpec = THOR_LITE_SPEC) -> None:
  """ValueError naming every name of `spec` the model lacks or gets wrong."""
  problems = []
  if spec.torso_body is not None and _id(model, mujoco.mjtObj.mjOBJ_BODY, spec.torso_body) < 0:
    problems.append(f"body {spec.torso_body!r} missing")
  if bool(spec.upper_joints) != (spec.torso_body is not None):
    problems.append("upper_joints and torso_body: give both or neither")
  if _id(model, mujoco.mjtObj.mjOBJ_BODY, spec.pelvis_body) < 0:
    problems.append(f"body {spec.pelvis_body!r} missing")
  else:
    body = _id(model, mujoco.mjtObj.mjOBJ_BODY, spec.pelvis_body)
    jnt = model.body_jntadr[body]
    if model.body_jntnum[body] != 1 or int(model.jnt_type[jnt]) != int(mujoco.mjtJoint.mjJNT_FREE):
      problems.append(f"body {spec.pelvis_body!r} has no free joint (floating base)")
  if len(spec.foot_sites) != 2 or len(spec.corner_sites) != 2:
    problems.append("spec needs two feet (left, right)")
  sites = list(spec.foot_sites) + [s for corners in spec.corner_sites for s in corners]
  for name in sites:
    if _id(model, mujoco.mjtObj.mjOBJ_SITE, name) < 0:
      problems.append(f"site {name!r} missing")
  for corners in spec.corner_sites:
    if len(corners) < 3:
      problems.append(f"foot corners {corners}: need at least 3")
  for name in spec.joints:
    j = _id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if j < 0:
      problems.append(f"joint {name!r} missing")
    elif int(model.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
      problems.append(f"joint {name!r} is not a hinge or slide")
  if len(spec.actuators) != len(spec.joints):
    problems.append(f"{len(spec.actuators)} actuators for {len(spec.joints)} joints")
  for name, joint in zip(spec.actuators, spec.joints):
    a = _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
    if a < 0:
      problems.append(f"actuator {name!r} missing")
      continue
    j = _id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
    if (int(model.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT)
        or (j >= 0 and model.actuator_trnid[a, 0] != j)):
      problems.append(f"actuator {name!r} does not drive joint {joint!r}")
  if _id(model, mujoco.mjtObj.mjOBJ_KEY, spec.stand_key) < 0:
    problems.append(f"keyframe {spec.stand_key!r} missing")
  if problems:
    raise ValueError("humanoid model does not match its spec: " + "; ".join(problems))


def total_mass(model: mujoco.MjModel) -> float:
  """Mass of everything attached to the world, kg."""
  return float(model.body_subtreemass[0])


def stand_data(model: mujoco.MjModel, key: str = "stand") -> mujoco.MjData:
  """MjData at keyframe `key` after mj_forward (positions, contacts, bias forces)."""
  k = _id(model, mujoco.mjtObj.mjOBJ_KEY, key)
  if k < 0:
    raise ValueError(f"keyframe {key!r} missing")
  data = mujoco.MjData(model)
  mujoco.mj_resetDataKeyframe(model, data, k)
  mujoco.mj_forward(model, data)
  return data


def com_height(model: mujoco.MjModel, data: mujoco.MjData) -> float:
  """Height of the whole-body CoM above z = 0, m (needs positions computed)."""
  del model
  return float(data.subtree_com[0, 2])


def joint_indices(model: mujoco.MjModel, spec: HumanoidSpec = THOR_LITE_SPEC):
  """(qpos addresses, dof addresses, actuator ids) of the actuated joints, spec order."""
  joints = [_id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in spec.joints]
  qadr = np.array([model.jnt_qposadr[j] for j in joints])
  dadr = np.array([model.jnt_dofadr[j] for j in joints])
  act = np.array([_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in spec.actuators])
  return qadr, dadr, act


def foot_yaw(model: mujoco.MjModel, qpos, spec: HumanoidSpec = THOR_LITE_SPEC) -> np.ndarray:
  """(T, 2) the feet's yaw (right, left), rad, at each (nq,) row of `qpos` (T, nq): the
  angle of the foot site's x axis about world z (C MuJoCo's kinematics)."""
  qpos = np.asarray(qpos, dtype=float)
  if qpos.ndim != 2 or qpos.shape[1] != model.nq:
    raise ValueError(f"qpos: expected (T, {model.nq}), got {qpos.shape}")
  sites = [_id(model, mujoco.mjtObj.mjOBJ_SITE, n) for n in reversed(spec.foot_sites)]
  data = mujoco.MjData(model)
  yaw = np.empty((len(qpos), 2))
  for k, q in enumerate(qpos):
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    R = data.site_xmat[sites].reshape(2, 3, 3)
    yaw[k] = np.arctan2(R[:, 1, 0], R[:, 0, 0])
  return yaw
