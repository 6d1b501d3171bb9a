"""Capture-region maps: which pushes (or initial DCMs) the closed loop survives.

`run(config, out)` sweeps a grid of scenarios through `rollout.rollout` in
chunks and writes `out` (.npz, the schema below) and a polar PNG beside it.

Sweep spaces:
  push (default): direction × magnitude (× duration × onset when more than one
    is given) of one push on the CoM, from quiet double stance;
  dcm: Koolen et al. 2012's setting: single support on the stance (right)
    foot, the swing starting at t = 0, the initial DCM at stance +
    offset·(cos θ, sin θ) with the CoM over the stance point.

The .npz schema (a contract):
  direction (n_dir,) rad, world frame;
  magnitude (N) [push] or offset (m) [dcm], then duration (s) and onset (s)
    when swept (more than one value);
  recovered: bool, one axis per swept variable in that order;
  reason (int, index into reason_names), fall_time, time_to_rest,
    peak_dcm_error, steps, step_foot (…, S), step_pos (…, S, 2), step_time
    (…, S): the full `rollout.Outcome`;
  analytic_offset (n_dir,): the 1-step bound (dcm space; the 0-step bound
    is analytic_zero_step); push space: analytic_zero_step_magnitude, the
    largest push held without a step (N);
  config: JSON, everything needed to rerun (`CaptureConfig`).

Chunks: the flattened grid is cut into chunks of one size (fixed at the first
run from the memory available, then kept in the manifest); each chunk is
written atomically to `out + ".chunks/"`. A rerun with the same config skips
the chunks already there, so an interrupted sweep resumes and gives exactly
the result of an uninterrupted one.

Devices and hosts: each chunk's scenarios are split over every local device
(`rollout.shard`: a `NamedSharding` over a 1-D mesh, the control code unchanged);
the result is bit for bit the single-device one (tests/test_sharding.py).
Launched on several hosts with `dcmjax capture --distributed` (which calls
`jax.distributed.initialize()`: on SLURM or another cluster JAX detects the
processes, else set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and
JAX_PROCESS_ID), host k runs chunks k, k + n, … into the shared output
folder, and each host assembles the map once every chunk is there.
"""

import dataclasses
import hashlib
import importlib.util
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import capturability, controller, dcm, polygon, rollout, tracking, trajectory
from envs import lip, push as push_lib

SPACES = ("push", "dcm")
MODELS = ("lip", "humanoid")
# The plant's keys, which for the humanoid come from its model (`plant_config`).
PLANT_KEYS = ("omega", "mass", "stance", "corners", "other_foot_corners", "cmp_offset_max",
              "ldot_noise", "dt")


def _foot(x, y):
  return tuple(map(tuple, polygon.rectangle((x, y), 0.2, 0.1).tolist()))


@dataclasses.dataclass
class CaptureConfig:
  """A sweep. Keys are the .npz `config` keys; `--config FILE.json` overrides them."""
  model: str = "lip"
  space: str = "push"
  # The plant and its feet (world frame, m): the right foot is the stance foot.
  omega: float = math.sqrt(dcm.GRAVITY / 0.94)  # 1/s; sets the CoM height g/ω²
  mass: float = 59.0                            # kg
  stance: tuple = (0.0, -0.076)
  corners: tuple = _foot(0.0, -0.076)
  other_foot_corners: tuple = _foot(0.0, 0.076)
  cmp_offset_max: tuple = (0.05, 0.05)
  ldot_noise: float = 0.0                       # N
  # The controller.
  swing_time: float = 0.5
  double_support: float = 0.5
  final_double_support: float = 1.0
  step_min: tuple = (-0.5, 0.12)
  step_max: tuple = (0.7, 0.6)
  Q: tuple = (0.001, 0.001)
  R: tuple = (5.0, 0.3)
  C: tuple = (0.1, 0.1)
  trigger_margin: float = 0.015                 # m
  plan_margin: float = 0.005                    # m, CMP box headroom left by the QP
  preview: float = 0.0                          # share of the DOB estimate the QP previews
  gains: dict = dataclasses.field(default_factory=lambda: {
      "k_xi": [2.0, 2.0, 7.5], "k_int": [0.75, 0.75, 0.75], "integral_limit": [0.1, 0.1, 0.1]})
  dob: dict = dataclasses.field(default_factory=lambda: {
      "cutoff": 5.0, "deadband": [3.0, 5.0, 20.0], "k_d": [1.0, 1.0, 0.7]})
  max_steps: int = 2
  # The rollout.
  dt: float = 0.005                             # s
  horizon: float = 5.0                          # s
  # The grid.
  directions: int = 72                          # over [−π, π)
  magnitude: tuple = (0.0, 400.0, 41)           # N: min, max, count [push]
  duration: tuple = (0.25,)                     # s [push]
  onset: tuple = (0.1,)                         # s [push]
  offset: tuple = (0.0, 0.4, 41)                # m: min, max, count [dcm]
  chunk: int = 0                                # scenarios per chunk; 0: from memory
  replan: bool | None = None                    # re-solve the footstep during the swing;
                                                #   None: on for the humanoid only
  backend: str | None = None                    # the humanoid's physics: "jax" (MJX-JAX) or
                                                #   "warp" (MJX-Warp); None: default_backend()

  VARIABLE_LENGTH = ("corners", "other_foot_corners", "duration", "onset")


def _linspace(name, spec):
  if len(spec) != 3 or int(spec[2]) != spec[2] or spec[2] < 1:
    raise ValueError(f"{name}: expected (min, max, count) with count ≥ 1, got {spec}")
  if not spec[0] <= spec[1]:
    raise ValueError(f"{name}: min exceeds max in {spec}")
  return np.linspace(spec[0], spec[1], int(spec[2]))


def _values(name, values):
  values = np.asarray(values, float)
  if values.ndim != 1 or values.size == 0:
    raise ValueError(f"{name}: expected a non-empty list, got {values.tolist()}")
  return values


# The faster MJX implementation of the full stack on one GPU (benchmarks/RESULTS.md, issue 6:
# on an H100, MJX-Warp 1.8e6 env-steps/s at batch 32 768 against MJX-JAX's 1.08e6).
GPU_BACKEND = "warp"


def default_backend() -> str:
  """The humanoid's physics when the config names none: MJX-JAX on a CPU, `GPU_BACKEND`
  on a GPU (MJX-JAX there too when warp-lang is not installed)."""
  if jax.default_backend() == "gpu" and importlib.util.find_spec("warp") is not None:
    return GPU_BACKEND
  return "jax"


def _humanoid_plant(backend: str | None = None, worlds: int | None = None):
  """`worlds`: MJX-Warp's, the most robots stepped at once (`envs.humanoid`)."""
  from dcmjax import wholebody
  from envs import humanoid
  impl = backend or default_backend()
  return wholebody.HumanoidPlant(humanoid.HumanoidEnv(
      impl=impl, worlds=worlds if impl == "warp" else None))


def plant_config(config: CaptureConfig, plant=None) -> CaptureConfig:
  """The config with the plant's keys (`PLANT_KEYS`) of its model.

  The reduced-order model takes them as given. The humanoid's are its MJCF's:
  ω from the CoM height at stand, its mass, its feet where they stand, no CMP
  box, its control period; a key set to anything else is an error.
  """
  if config.model != "humanoid":
    if config.backend is not None:
      raise ValueError(f"backend: only the humanoid has an MJX backend; model "
                       f"{config.model!r} takes none, got {config.backend!r}")
    return config
  plant = _humanoid_plant(config.backend) if plant is None else plant
  robot, env = plant.robot, plant.env
  feet = env.reset(jax.random.key(0), lip.quiet_stance(push_lib.push(0.0, 0.0, 0.0, 1.0))).obs.feet
  feet = np.round(np.asarray(feet, float), 6)
  foot = np.asarray(robot.foot, float)
  model = dict(omega=float(robot.omega), mass=float(robot.mass), stance=tuple(feet[0]),
               corners=tuple(map(tuple, foot + feet[0])),
               other_foot_corners=tuple(map(tuple, foot + feet[1])),
               cmp_offset_max=(0.0, 0.0), ldot_noise=0.0, dt=float(robot.dt))
  default = CaptureConfig()
  for key, value in model.items():
    given = getattr(config, key)
    same = lambda a, b: np.allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-6)
    if not (same(given, value) or (np.shape(given) == np.shape(getattr(default, key))
                                   and same(given, getattr(default, key)))):
      raise ValueError(f"{key}: the humanoid's comes from its model ({value}); got {given}")
  return dataclasses.replace(config, backend=env.impl, **model)


def check(config: CaptureConfig, plant=None):
  """ValueError naming the key for anything a sweep cannot run with."""
  if config.model not in MODELS:
    raise ValueError(f"model: {config.model!r} is not one of {', '.join(MODELS)}")
  if config.space not in SPACES:
    raise ValueError(f"space: expected one of {SPACES}, got {config.space!r}")
  if config.model == "humanoid" and config.space != "push":
    raise ValueError("space: the humanoid starts from its stand keyframe, so only push "
                     "space (dcm space sets an initial DCM)")
  rollout.replans(config.model, config.replan)
  for name in ("omega", "mass", "swing_time", "double_support", "final_double_support", "dt",
               "horizon"):
    value = getattr(config, name)
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
      raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
  if config.horizon < config.dt:
    raise ValueError("horizon: shorter than one control step (dt)")
  if not isinstance(config.directions, int) or config.directions < 1:
    raise ValueError(f"directions: expected a count ≥ 1, got {config.directions!r}")
  if not isinstance(config.max_steps, int) or config.max_steps < 1:
    raise ValueError(f"max_steps: expected an integer ≥ 1, got {config.max_steps!r}")
  if not isinstance(config.chunk, int) or config.chunk < 0:
    raise ValueError(f"chunk: expected an integer ≥ 0, got {config.chunk!r}")
  magnitudes = _linspace("magnitude", config.magnitude)
  if np.any(magnitudes < 0):
    raise ValueError("magnitude: must be ≥ 0 (direction gives the sign)")
  offsets = _linspace("offset", config.offset)
  if np.any(offsets < 0):
    raise ValueError("offset: must be ≥ 0")
  if np.any(_values("duration", config.duration) <= 0):
    raise ValueError("duration: must be > 0")
  if np.any(_values("onset", config.onset) < 0):
    raise ValueError("onset: must be ≥ 0")
  for name in ("gains", "dob"):
    if not isinstance(getattr(config, name), dict):
      raise ValueError(f"{name}: expected a JSON object")
  corners = np.asarray(config.corners, float)
  other = np.asarray(config.other_foot_corners, float)
  polygon.check_polygon("corners", corners)
  polygon.check_polygon("other_foot_corners", other)
  if other.shape != corners.shape or np.max(np.abs((other - other.mean(0)) -
                                                   (corners - corners.mean(0)))) > 1e-9:
    raise ValueError("other_foot_corners: must be the stance foot's corners translated "
                     "(the feet are one shape)")
  stance = np.asarray(config.stance, float)
  if stance.shape != (2,) or polygon.signed_distance(jnp.asarray(stance),
                                                     jnp.asarray(corners)) > 0:
    raise ValueError("stance: expected (x, y) inside corners")
  plant, params = build(config, plant)
  controller.check_params(params)


def build(config: CaptureConfig, plant=None):
  """The plant and controller parameters of a config (float32); `plant` (the humanoid's,
  if made already) is used as it is."""
  stance = np.asarray(config.stance, float)
  corners = np.asarray(config.corners, float)
  if config.model == "humanoid":
    plant = _humanoid_plant(config.backend) if plant is None else plant
  else:
    plant = lip.default_params(
        dt=config.dt, ldot_noise=config.ldot_noise, mass=config.mass,
        height=dcm.GRAVITY / config.omega**2, cmp_offset_max=config.cmp_offset_max)
    plant = plant._replace(foot=jnp.asarray(corners - stance, jnp.float32))
  return plant, controller_params(config)


def controller_params(config: CaptureConfig) -> controller.ControllerParams:
  """The config's `ControllerParams` (float32)."""
  f = lambda x: jnp.asarray(x, jnp.float32)
  try:
    gains = tracking.PIGains(**{k: f(v) for k, v in config.gains.items()})
    dob = tracking.DOBParams(**{k: f(v) for k, v in config.dob.items()})
  except TypeError as e:
    raise ValueError(f"gains/dob: {e}") from None
  return controller.default_params()._replace(
      gains=gains, dob=dob, Q=f(config.Q), R=f(config.R), C=f(config.C),
      step_min=f(config.step_min), step_max=f(config.step_max),
      trigger_margin=f(config.trigger_margin), plan_margin=f(config.plan_margin),
      preview=f(config.preview),
      timing=trajectory.StepTiming(f(config.swing_time), f(config.double_support),
                                   f(config.final_double_support)))


def with_gains(config: CaptureConfig, path: str) -> CaptureConfig:
  """The config with the values of a gains.json (`dcmjax tune`'s, read by
  `tune.load_gains`) in its keys gains, dob, Q, R, C and trigger_margin, so that
  the map's .npz records the gains it ran with."""
  from dcmjax import tune

  params = tune.load_gains(path, controller_params(config))
  plain = lambda t: {k: np.asarray(v, float).tolist() for k, v in t._asdict().items()
                     if v is not None}
  vector = lambda x: tuple(np.asarray(x, float).tolist())
  return dataclasses.replace(config, gains=plain(params.gains), dob=plain(params.dob),
                             Q=vector(params.Q), R=vector(params.R), C=vector(params.C),
                             trigger_margin=float(params.trigger_margin))


def grid(config: CaptureConfig):
  """{axis name: values} in the .npz order."""
  axes = {"direction": np.linspace(-np.pi, np.pi, config.directions, endpoint=False)}
  if config.space == "push":
    axes["magnitude"] = _linspace("magnitude", config.magnitude)
    for name in ("duration", "onset"):
      values = _values(name, getattr(config, name))
      if values.size > 1:
        axes[name] = values
  else:
    axes["offset"] = _linspace("offset", config.offset)
  return axes


def _scenarios(config: CaptureConfig, flat: dict) -> lip.Scenario:
  """The scenarios of flattened grid points {axis: (n,) values}."""
  n = flat["direction"].shape[0]
  stance = np.asarray(config.stance, float)
  other = np.asarray(config.other_foot_corners, float)
  other_ref = stance + other.mean(0) - np.asarray(config.corners, float).mean(0)
  feet = np.broadcast_to(np.stack([stance, other_ref]), (n, 2, 2))
  u = np.stack([np.cos(flat["direction"]), np.sin(flat["direction"])], -1)
  zeros = np.zeros((n, 1))
  if config.space == "push":
    pushes = push_lib.PushSchedule(
        magnitude=flat["magnitude"][:, None], direction=flat["direction"][:, None],
        onset=flat.get("onset", np.full(n, config.onset[0]))[:, None],
        duration=flat.get("duration", np.full(n, config.duration[0]))[:, None])
    com, vel = feet.mean(1), np.zeros((n, 2))
    contact, step_now = np.ones((n, 2), bool), np.zeros(n, bool)
  else:
    pushes = push_lib.PushSchedule(zeros, zeros, zeros, zeros + 1.0)
    com = np.broadcast_to(stance, (n, 2))
    vel = config.omega * flat["offset"][:, None] * u  # ξ0 = com + vel/ω
    contact = np.broadcast_to(np.array([True, False]), (n, 2))
    step_now = np.ones(n, bool)
  f = lambda x: jnp.asarray(x, jnp.float32)
  return lip.Scenario(jax.tree.map(f, pushes), f(feet), jnp.asarray(contact), f(com), f(vel),
                      jnp.zeros(n, jnp.float32), jnp.asarray(step_now), jnp.zeros(n, jnp.int32))


def _chunk_size(config: CaptureConfig, total: int) -> int:
  """Scenarios per chunk: a quarter of the memory the rollouts run in (the device's on a
  GPU, else the host's available memory), at most 2^16 (2^20 on GPU), and the chunks
  balanced so that the last is not mostly padding."""
  if config.chunk:
    return min(config.chunk, total)
  # bytes of state, buffers and outcome, generously
  per_scenario = (512 << 10) if config.model == "humanoid" else 16 << 10
  available = 8 << 30
  stats = None
  if jax.default_backend() == "gpu":
    try:
      stats = jax.local_devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 — not every backend reports it
      pass
  if stats and "bytes_limit" in stats:
    available = int(stats["bytes_limit"])
  else:
    try:
      with open("/proc/meminfo") as f:
        for line in f:
          if line.startswith("MemAvailable:"):
            available = int(line.split()[1]) * 1024
    except OSError:
      pass
  cap = 1 << (20 if jax.default_backend() == "gpu" else 16)
  size = int(max(1, min(total, cap, available // 4 // per_scenario)))
  chunks = -(-total // size)
  return -(-total // chunks)


def config_json(config: CaptureConfig) -> str:
  return json.dumps(dataclasses.asdict(config), sort_keys=True)


def _wait_for_chunks(chunk_dir, n_chunks, timeout=24 * 3600.0):
  """Several hosts (`jax.distributed`): each writes its own chunks; wait for the others'."""
  paths = [os.path.join(chunk_dir, f"chunk_{c:05d}.npz") for c in range(n_chunks)]
  start = time.perf_counter()
  while not all(os.path.exists(p) for p in paths):
    if time.perf_counter() - start > timeout:
      raise RuntimeError(f"{chunk_dir}: other hosts' chunks did not appear in {timeout:.0f} s")
    time.sleep(1.0)


def _atomic_save(path, **arrays):
  tmp = f"{path}.{os.getpid()}.tmp.npz"
  np.savez(tmp, **arrays)
  os.replace(tmp, path)


def _progress(done, total, rate, eta):
  width = 30
  filled = int(width * done / max(total, 1))
  sys.stderr.write(f"\r[{'#' * filled}{'-' * (width - filled)}] {done}/{total} chunks  "
                   f"{rate:.3g} scenario-steps/s  ETA {eta:.0f} s ")
  sys.stderr.flush()


def analytic(config: CaptureConfig, directions):
  """The analytic bounds of the .npz (module docstring)."""
  corners = np.asarray(config.corners, float)
  if config.space == "dcm":
    d0, d1 = capturability.capture_bounds(directions, corners, config.stance,
                                          config.cmp_offset_max, config.step_min,
                                          config.step_max, config.omega, config.swing_time)
    return {"analytic_offset": d1, "analytic_zero_step": d0}
  # Push space, no step: with the CMP held at the edge of the double-support
  # polygon ⊕ B (support function h from the CoM), a push F for τ leaves
  # ξ(τ) = (F/(mω²) − h)(e^{ωτ} − 1), which the CMP can hold iff ≤ h:
  # F ≤ m ω² h / (1 − e^{−ωτ}).
  feet = np.concatenate([corners, np.asarray(config.other_foot_corners, float)])
  hull = capturability.minkowski_sum(capturability.convex_hull(feet),
                                     capturability.convex_hull(
                                         np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) *
                                         np.asarray(config.cmp_offset_max, float)))
  u = np.stack([np.cos(directions), np.sin(directions)], -1)
  support = np.max((hull - feet.mean(0)) @ u.T, axis=0)
  tau = float(np.asarray(config.duration, float)[0])
  scale = config.mass * config.omega**2 / (1.0 - math.exp(-config.omega * tau))
  return {"analytic_zero_step_magnitude": scale * support}


def run(config: CaptureConfig, out: str, progress: bool = True) -> dict:
  """Runs (or resumes) a sweep and writes `out` (.npz) and its PNG; returns the arrays.

  The humanoid's plant keys are its model's (`plant_config`); the .npz's
  config holds those."""
  humanoid = _humanoid_plant(config.backend) if config.model == "humanoid" else None
  config = plant_config(config, humanoid)
  check(config, humanoid)
  phases = config.swing_time + config.double_support + config.final_double_support
  if config.horizon < phases + 0.5:
    print(f"dcmjax capture: warning: horizon {config.horizon} s is shorter than a step's phases "
          f"({phases} s) plus 0.5 s to settle; rollouts that step cannot come to rest in it",
          file=sys.stderr)
  if not out.endswith(".npz"):
    out += ".npz"
  axes = grid(config)
  shape = tuple(v.size for v in axes.values())
  mesh = np.meshgrid(*axes.values(), indexing="ij")
  flat = {k: m.reshape(-1) for k, m in zip(axes, mesh)}
  total = flat["direction"].size
  text = config_json(config)
  digest = hashlib.sha256(text.encode()).hexdigest()[:16]
  chunk_dir = out + ".chunks"
  os.makedirs(chunk_dir, exist_ok=True)
  manifest_path = os.path.join(chunk_dir, "manifest.json")
  manifest = None
  if os.path.exists(manifest_path):
    with open(manifest_path) as f:
      manifest = json.load(f)
    if manifest.get("config") != digest:
      raise ValueError(f"{chunk_dir}: holds chunks of a different config; remove it or "
                       "choose another output")
  if manifest is None:
    manifest = {"config": digest, "chunk": _chunk_size(config, total), "total": total}
    tmp = manifest_path + ".tmp"
    with open(tmp, "w") as f:
      json.dump(manifest, f)
    os.replace(tmp, manifest_path)
  size = manifest["chunk"]
  n_chunks = -(-total // size)
  devices = jax.local_devices()
  padded = -(-size // len(devices)) * len(devices)  # a whole share for every device
  if config.backend == "warp":  # its contact buffer sized for a chunk
    humanoid = _humanoid_plant("warp", worlds=padded)
  plant, params = build(config, humanoid)
  steps = int(round(config.horizon / config.dt))
  done, t0, ran = 0, time.perf_counter(), 0
  host, hosts = jax.process_index(), jax.process_count()
  for c in range(n_chunks):
    path = os.path.join(chunk_dir, f"chunk_{c:05d}.npz")
    if not os.path.exists(path) and c % hosts == host:
      lo, hi = c * size, min((c + 1) * size, total)
      rows = np.minimum(np.arange(lo, lo + padded), total - 1)  # pad the last chunk
      scen = rollout.shard(_scenarios(config, {k: v[rows] for k, v in flat.items()}),
                           devices)
      outcome, _ = rollout.rollout(plant, params, scen, config.horizon,
                                   max_steps=config.max_steps,
                                   replan=rollout.replans(config.model, config.replan))
      arrays = {k: np.asarray(v)[:hi - lo] for k, v in outcome._asdict().items()}
      _atomic_save(path, **arrays)
      ran += 1
    done += 1
    if progress:
      elapsed = time.perf_counter() - t0
      rate = ran * size * steps / elapsed if ran else 0.0
      eta = elapsed / max(ran, 1) * (n_chunks - done)
      _progress(done, n_chunks, rate, eta)
  if progress:
    sys.stderr.write("\n")
  if hosts > 1:
    _wait_for_chunks(chunk_dir, n_chunks)
  parts = [dict(np.load(os.path.join(chunk_dir, f"chunk_{c:05d}.npz"))) for c in range(n_chunks)]
  result = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
  result = {k: v.reshape(shape + v.shape[1:]) for k, v in result.items()}
  result.update(axes)
  result.update(analytic(config, axes["direction"]))
  result["reason_names"] = np.array(rollout.REASONS)
  result["config"] = np.array(text)
  _atomic_save(out, **result)
  figure(result, config, out[:-4] + ".png")
  return result


def _draw(fig, ax, result: dict, config: CaptureConfig, title: str):
  """One polar map on `ax`: angle = direction, radius = magnitude or offset; green = recovered."""
  radial = "magnitude" if config.space == "push" else "offset"
  directions = result["direction"]  # the analytic curves keep every direction
  theta, radius = directions, result[radial]
  recovered = result["recovered"].reshape(theta.size, radius.size, -1).mean(-1)
  # Plot at most 360 × 400 cells: block means of a finer map.
  for axis, limit in ((0, 360), (1, 400)):
    n = recovered.shape[axis]
    if n > limit:
      k = -(-n // limit)
      keep = n // k * k
      recovered = np.moveaxis(recovered, axis, 0)[:keep]
      recovered = recovered.reshape(keep // k, k, -1).mean(1)
      recovered = np.moveaxis(recovered, 0, axis)
      coords = (theta if axis == 0 else radius)[:keep].reshape(-1, k).mean(1)
      theta, radius = (coords, radius) if axis == 0 else (theta, coords)
  dth = 2 * np.pi / theta.size
  dr = radius[1] - radius[0] if radius.size > 1 else 1.0
  edges_t = np.append(theta - dth / 2, theta[-1] + dth / 2)
  edges_r = np.append(radius - dr / 2, radius[-1] + dr / 2).clip(0)
  mesh = ax.pcolormesh(edges_t, edges_r, recovered.T, cmap="RdYlGn", vmin=0, vmax=1,
                       shading="flat")
  closed = lambda x: np.append(x, x[:1])
  if config.space == "dcm":
    ax.plot(closed(directions), closed(result["analytic_offset"]), "k-", lw=1.5,
            label="analytic 1-step bound")
    ax.plot(closed(directions), closed(result["analytic_zero_step"]), "k--", lw=1,
            label="analytic 0-step bound")
    unit = "initial DCM offset from the stance foot (m)"
  else:
    ax.plot(closed(directions), closed(np.minimum(result["analytic_zero_step_magnitude"],
                                             radius[-1] * 1.05)), "k--", lw=1,
            label="analytic bound without a step")
    unit = "push magnitude (N)"
  ax.set_ylim(0, edges_r[-1])
  ax.set_title(f"{title}\nradius: {unit}", fontsize=10)
  ax.legend(loc="lower left", bbox_to_anchor=(-0.1, -0.12), fontsize=8)
  fig.colorbar(mesh, ax=ax, shrink=0.7, label="fraction recovered")


def figure(result: dict, config: CaptureConfig, path: str):
  """The polar map of one sweep as a PNG."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig = plt.figure(figsize=(6.5, 6))
  _draw(fig, fig.add_subplot(projection="polar"), result, config,
        f"capture map, {config.model}, {config.space} space")
  fig.savefig(path, dpi=120, bbox_inches="tight")
  plt.close(fig)


def load(path: str):
  """(result dict, CaptureConfig) of a map .npz; ValueError if it is not one."""
  try:
    with np.load(path) as data:
      result = {k: data[k] for k in data.files}
    config = CaptureConfig(**json.loads(str(result["config"])))
  except (OSError, KeyError, ValueError, TypeError) as e:
    raise ValueError(f"{path}: not a capture map .npz ({e})") from None
  return result, config


def compare(paths, out: str):
  """Maps over the same grid side by side in one PNG (e.g. the humanoid beside the
  reduced-order model), with each one's recovered share; ValueError if the grids differ."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  maps = [load(p) for p in paths]
  first, config0 = maps[0]
  for (result, config), path in zip(maps[1:], paths[1:]):
    axes = grid(config0)
    if config.space != config0.space or any(
        k not in result or result[k].shape != v.shape or not np.allclose(result[k], v)
        for k, v in axes.items()):
      raise ValueError(f"{path}: not over the same grid as {paths[0]} (space, directions, "
                       "magnitudes or offsets, durations, onsets)")
  fig = plt.figure(figsize=(6.5 * len(maps), 6))
  for i, (result, config) in enumerate(maps):
    share = 100 * float(np.mean(result["recovered"]))
    _draw(fig, fig.add_subplot(1, len(maps), i + 1, projection="polar"), result, config,
          f"{config.model}: {share:.0f}% recovered")
  fig.suptitle(f"capture maps over the same pushes ({config0.space} space)")
  fig.savefig(out, dpi=110, bbox_inches="tight")
  plt.close(fig)
