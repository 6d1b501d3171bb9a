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
  magnitude [push], in the config's push_unit (N, N*s or m/s: a force, its impulse,
    or the CoM's Δv, `envs.push.to_force`), or offset (m) [dcm], then duration (s)
    and onset (s) when swept (more than one value);
  recovered: bool, one axis per swept variable in that order;
  reason (int, index into reason_names), fall_time, time_to_rest,
    peak_dcm_error, steps, step_foot (…, S), step_pos (…, S, 2), step_lift
    (…, S), step_time (…, S): the full `rollout.Outcome`;
  analytic_offset (n_dir,): the 1-step bound (dcm space; the union over the swing
    times a step may take, each with its step box cut to the swing foot's reach,
    `swing_speed`; the 0-step bound is analytic_zero_step);
    analytic_steps (max_steps + 1, n_dir), dcm space: row k the k-step bound
    (`capturability.n_step_bounds`), each step taking any of the swing times, within
    the step box alone (the reach is not applied: where `swing_speed` is set, an outer
    bound);
    push space: analytic_zero_step_magnitude, the largest push held without a
    step (in push_unit, at the first duration);
  config: JSON, everything needed to rerun (`CaptureConfig`).

Chunks: the flattened grid is cut into chunks of one size (fixed at the first
run from the memory available, then kept in the manifest); each chunk is
written atomically to `out + ".chunks/"`, beside manifest.json and
config.json (the config as given). A rerun with the same config skips the
chunks already there (recomputing any that is truncated or corrupt), so an
interrupted sweep (Ctrl-C: `inputs.Interrupted`) resumes and gives exactly
the result of an uninterrupted one. Once the map is written the folder is
removed; while it holds an unfinished sweep, another config's into the same
`out` is refused (`--config out.npz.chunks/config.json` finishes that one).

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
import json
import math
import os
import shutil
import sys
import time
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

import envs
from dcmjax import capturability, controller, dcm, inputs, polygon, rollout
from dcmjax import config as config_lib
from dcmjax.types import Scenario, quiet_stance
from envs import push as push_lib

SPACES = ("push", "dcm")
# The plant's keys: None takes the plant's own (the humanoid's come from its model); the
# .npz's config records the values that ran. Each maps to a key of the plant's config
# (`envs.make`): a plant without it takes none.
PLANT_KEYS = {"omega": "height", "mass": "mass", "stance": "foot", "corners": "foot",
              "other_foot_corners": "foot", "cmp_offset_max": "cmp_offset_max",
              "ldot_noise": "ldot_noise", "dt": "dt", "backend": "impl"}


@dataclasses.dataclass
class CaptureConfig(config_lib.ControllerConfig):
  """A sweep. Keys are the .npz `config` keys; `--config FILE.json` overrides them; the
  controller's keys are `config.ControllerConfig`'s."""
  model: str = "lip"
  space: str = "push"
  # The plant and its feet (world frame, m): the right foot is the stance foot. None: the
  # plant's (`PLANT_KEYS`).
  omega: float | None = None          # 1/s; sets the CoM height g/ω²
  mass: float | None = None           # kg
  stance: tuple[float, float] | None = None  # the stance (right) foot's reference point
  corners: tuple[tuple[float, float], ...] | None = None  # its corners, CCW
  other_foot_corners: tuple[tuple[float, float], ...] | None = None
  cmp_offset_max: tuple[float, float] | None = None  # m, per axis
  ldot_noise: float | None = None     # N
  dt: float | None = None             # s
  backend: str | None = None          # the humanoid's physics: "jax" (MJX-JAX) or "warp"
                                      #   (MJX-Warp); None: MJX-Warp on a GPU with warp-lang
  # The rollout.
  horizon: float = 5.0                          # s
  # The grid.
  directions: int = 72                          # over [−π, π)
  magnitude: tuple = (0.0, 400.0, 41)           # min, max, count, in push_unit [push]
  push_unit: str = "N"                          # "N" (force), "N*s" (impulse) or "m/s"
                                                #   (the CoM's Δv) [push]
  duration: tuple = (0.25,)                     # s [push]
  onset: tuple = (0.1,)                         # s [push]
  offset: tuple = (0.0, 0.4, 41)                # m: min, max, count [dcm]
  chunk: int = 0                                # scenarios per chunk; 0: from memory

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


def _plant_options(config: CaptureConfig) -> dict:
  """The plant config (`envs.make`) of the plant keys the config sets; ValueError naming
  a key the plant has no setting for."""
  known = envs.default_config(config.model)
  options = {}
  for key, target in PLANT_KEYS.items():
    if getattr(config, key) is None:
      continue
    if target not in known:
      raise ValueError(f"{key}: the {config.model} plant takes none (its {key} comes from "
                       f"its model); leave it out or null")
  if config.omega is not None:
    omega = float(config.omega)
    if not (math.isfinite(omega) and omega > 0):
      raise ValueError(f"omega: must be a finite number > 0, got {config.omega!r}")
    options["height"] = dcm.GRAVITY / omega**2
  if config.corners is not None:  # the foot's shape about the stance point
    corners = np.asarray(config.corners, float)
    polygon.check_polygon("corners", corners)
    stance = corners.mean(0) if config.stance is None else np.asarray(config.stance, float)
    if stance.shape != (2,) or polygon.signed_distance(jnp.asarray(stance),
                                                       jnp.asarray(corners)) > 0:
      raise ValueError("stance: expected (x, y) inside corners")
    options["foot"] = corners - stance
  for key in ("mass", "cmp_offset_max", "ldot_noise", "dt"):
    if getattr(config, key) is not None:
      options[PLANT_KEYS[key]] = getattr(config, key)
  if config.backend is not None:
    options["impl"] = config.backend
  return options


def make_plant(config: CaptureConfig, max_batch: int | None = None):
  """The plant of `config` (its keys not yet resolved); ValueError naming a bad key.
  `max_batch`: the most robots a chunk steps together, for a plant that sizes buffers by
  it (MJX-Warp's contacts)."""
  if config.model not in envs.NAMES:
    raise ValueError(f"model: {config.model!r} is not one of {', '.join(envs.NAMES)}")
  options = _plant_options(config)
  if max_batch is not None and "max_batch" in envs.default_config(config.model):
    options["max_batch"] = max_batch
  return envs.make(config.model, **options)


# The plant's reset, jitted (one small program, not MJX's forward op by op) once for every
# map of a process: plants of equal configuration share its compiled program.
_reset = jax.jit(lambda plant, key, scenario: plant.reset(key, scenario))


def resolve(config: CaptureConfig, max_batch: int | None = None):
  """(the config with every plant key the plant's value, the plant); ValueError naming a
  bad key. `max_batch`: as for `make_plant`."""
  plant = make_plant(config, max_batch)
  robot = plant.robot
  with plant.scope():
    feet = np.asarray(_reset(plant, jax.random.key(0), quiet_stance(
        push_lib.push(0.0, 0.0, 0.0, 1.0))).obs.feet, float)
  foot = np.asarray(robot.foot, float)
  stance = (np.asarray(config.stance, float) if config.stance is not None else
            np.asarray(config.corners, float).mean(0) if config.corners is not None else feet[0])
  other = (np.asarray(config.other_foot_corners, float) if config.other_foot_corners
           is not None else foot + feet[1])
  plain = lambda x: tuple(np.round(np.asarray(x, float), 6).tolist())
  table = lambda x: tuple(map(tuple, np.round(np.asarray(x, float), 6).tolist()))
  noise = envs.default_config(config.model).get("ldot_noise", 0.0)
  resolved = dataclasses.replace(
      config, omega=float(np.round(float(robot.omega), 6)), mass=float(robot.mass),
      stance=plain(stance), corners=table(foot + stance), other_foot_corners=table(other),
      cmp_offset_max=plain(robot.cmp_offset_max), dt=float(np.round(float(robot.dt), 6)),
      ldot_noise=float(config.ldot_noise if config.ldot_noise is not None else noise),
      backend=plant.config.get("impl"))
  return resolved, plant


def check_space(config: CaptureConfig, plant):
  """ValueError unless `plant` (made, not yet reset) can start the config's sweep space."""
  if config.space not in SPACES:
    raise ValueError(f"space: expected one of {SPACES}, got {config.space!r}")
  if config.space == "dcm" and not plant.sets_initial_state:
    raise ValueError(f"space: the {config.model} plant starts from its own model, so only "
                     "push space (dcm space sets an initial DCM)")


def check(config: CaptureConfig, plant):
  """ValueError naming the key for anything a sweep of a resolved config cannot run with."""
  check_space(config, plant)
  for name in ("horizon",):
    value = getattr(config, name)
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
      raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
  if config.horizon < config.dt:
    raise ValueError("horizon: shorter than one control step (dt)")
  if not isinstance(config.directions, int) or config.directions < 1:
    raise ValueError(f"directions: expected a count ≥ 1, got {config.directions!r}")
  if not isinstance(config.chunk, int) or config.chunk < 0:
    raise ValueError(f"chunk: expected an integer ≥ 0, got {config.chunk!r}")
  if config.push_unit not in push_lib.UNITS:
    raise ValueError(f"push_unit: expected one of {', '.join(push_lib.UNITS)}, got "
                     f"{config.push_unit!r}")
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
  corners = np.asarray(config.corners, float)
  other = np.asarray(config.other_foot_corners, float)
  polygon.check_polygon("other_foot_corners", other)
  if other.shape != corners.shape or np.max(np.abs((other - other.mean(0)) -
                                                   (corners - corners.mean(0)))) > 1e-9:
    raise ValueError("other_foot_corners: must be the stance foot's corners translated "
                     "(the feet are one shape)")
  return config_lib.to_params(config)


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


def _scenarios(config: CaptureConfig, flat: dict) -> Scenario:
  """The scenarios of flattened grid points {axis: (n,) values}."""
  n = flat["direction"].shape[0]
  stance = np.asarray(config.stance, float)
  other = np.asarray(config.other_foot_corners, float)
  other_ref = stance + other.mean(0) - np.asarray(config.corners, float).mean(0)
  feet = np.broadcast_to(np.stack([stance, other_ref]), (n, 2, 2))
  u = np.stack([np.cos(flat["direction"]), np.sin(flat["direction"])], -1)
  zeros = np.zeros((n, 1))
  if config.space == "push":
    duration = flat.get("duration", np.full(n, config.duration[0]))
    force = push_lib.to_force(flat["magnitude"], config.push_unit, duration, config.mass)
    pushes = push_lib.PushSchedule(
        magnitude=force[:, None], direction=flat["direction"][:, None],
        onset=flat.get("onset", np.full(n, config.onset[0]))[:, None],
        duration=duration[:, None])
    com, vel = feet.mean(1), np.zeros((n, 2))
    contact, step_now = np.ones((n, 2), bool), np.zeros(n, bool)
  else:
    pushes = push_lib.PushSchedule(zeros, zeros, zeros, zeros + 1.0)
    com = np.broadcast_to(stance, (n, 2))
    vel = config.omega * flat["offset"][:, None] * u  # ξ0 = com + vel/ω
    contact = np.broadcast_to(np.array([True, False]), (n, 2))
    step_now = np.ones(n, bool)
  f = lambda x: jnp.asarray(x, jnp.float32)
  return Scenario(jax.tree.map(f, pushes), f(feet), jnp.asarray(contact), f(com), f(vel),
                  jnp.zeros(n, jnp.float32), jnp.asarray(step_now), jnp.zeros(n, jnp.int32))


def _chunk_size(config: CaptureConfig, plant, total: int) -> int:
  """Scenarios per chunk: a quarter of the memory the rollouts run in (the device's on a
  GPU, else the host's available memory), at most 2^16 (2^20 on GPU), and the chunks
  balanced so that the last is not mostly padding."""
  if config.chunk:
    return min(config.chunk, total)
  # bytes of state, buffers and outcome, generously: 32 plant states and 16 kB
  with plant.scope():
    state = jax.eval_shape(plant.reset, jax.random.key(0), quiet_stance(
        push_lib.push(0.0, 0.0, 0.0, 1.0)))
  per_scenario = (16 << 10) + 32 * sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state)
                                       if hasattr(x, "dtype"))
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


MANIFEST = "manifest.json"  # in the chunk folder, beside config.json and the chunks


def check_out(out: str, flag: str = "--out") -> str:
  """The map's .npz path for `out` (".npz" appended if missing); ValueError
  (`inputs.check_output`) unless the .npz, its PNG and its chunk folder can be written."""
  path = out if out.endswith(".npz") else out + ".npz"
  inputs.check_output(path, flag, given=out)
  inputs.check_output(path[:-4] + ".png", flag, given=out)
  inputs.check_output(path + ".chunks", flag, folder=True, given=out)
  return path


def _chunk_path(chunk_dir, c):
  return os.path.join(chunk_dir, f"chunk_{c:05d}.npz")


def _read_chunk(path, rows):
  """(arrays, None) of a whole chunk file of `rows` scenarios; (None, why) if it is missing,
  unreadable, truncated or holds anything else."""
  if not os.path.exists(path):
    return None, "missing"
  try:
    with np.load(path) as data:
      arrays = {k: data[k] for k in data.files}
  except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
    return None, f"{type(e).__name__}: {e}"
  if sorted(arrays) != sorted(rollout.Outcome._fields) or any(
      a.shape[:1] != (rows,) for a in arrays.values()):
    return None, "not a whole chunk"
  return arrays, None


def _open_chunks(chunk_dir, digest, given, total, chunk_size, out):
  """The manifest of `chunk_dir` ({"config": digest, "chunk": scenarios per chunk, "total":
  scenarios}), written with the config as given (`given`, JSON: config.json, which
  `--config` reruns) when the sweep is new (`chunk_size()` then fixes the size); ValueError
  naming the way out if the folder holds another config's sweep or chunks without a
  manifest."""
  os.makedirs(chunk_dir, exist_ok=True)
  path = os.path.join(chunk_dir, MANIFEST)
  chunks = [n for n in os.listdir(chunk_dir) if n.startswith("chunk_") and n.endswith(".npz")]
  if os.path.exists(path):
    try:
      with open(path) as f:
        manifest = json.load(f)
      manifest["config"], manifest["chunk"], manifest["total"]
    except (OSError, ValueError, KeyError, TypeError) as e:
      raise ValueError(f"{chunk_dir}: its {MANIFEST} cannot be read ({e}), so its "
                       f"{len(chunks)} chunk(s) cannot be resumed; remove the folder to start "
                       "over") from None
    if manifest["config"] != digest:
      saved = os.path.join(chunk_dir, "config.json")
      finish = f"--config {saved} --out {out}" if os.path.exists(saved) else "that config"
      raise ValueError(
          f"--out {out}: {chunk_dir} holds an unfinished sweep of a different config "
          f"({len(chunks)} of {-(-manifest['total'] // manifest['chunk'])} chunks done); "
          f"finish it (rerun with {finish}), or remove {chunk_dir} or choose another --out "
          "to run this one")
    return manifest
  if chunks:
    raise ValueError(f"{chunk_dir}: holds {len(chunks)} chunk(s) but no {MANIFEST}, so their "
                     "config is unknown; remove the folder to start over")
  manifest = {"config": digest, "chunk": chunk_size(), "total": total}
  _atomic_write(os.path.join(chunk_dir, "config.json"), given)
  _atomic_write(path, json.dumps(manifest))
  return manifest


def _wait_for_chunks(chunk_dir, parts, rows, timeout=24 * 3600.0):
  """Several hosts (`jax.distributed`): each writes its own chunks; wait until the others'
  can be read, filling `parts`."""
  start = time.perf_counter()
  while True:
    for c, part in enumerate(parts):
      if part is None:
        parts[c], _ = _read_chunk(_chunk_path(chunk_dir, c), rows(c))
    if all(p is not None for p in parts):
      return
    if time.perf_counter() - start > timeout:
      raise RuntimeError(f"{chunk_dir}: other hosts' chunks did not appear in {timeout:.0f} s")
    time.sleep(1.0)


def _atomic_write(path, text):
  tmp = f"{path}.{os.getpid()}.tmp"
  try:
    with open(tmp, "w") as f:
      f.write(text)
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def _atomic_save(path, **arrays):
  tmp = f"{path}.{os.getpid()}.tmp.npz"
  try:
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def _remove_chunks(chunk_dir):
  """Removes a finished sweep's chunk folder, its manifest last: a removal cut short leaves
  a folder that a rerun of the same config completes and another config's refuses."""
  for name in sorted(os.listdir(chunk_dir), key=lambda name: name == MANIFEST):
    path = os.path.join(chunk_dir, name)
    if os.path.isdir(path) and not os.path.islink(path):
      shutil.rmtree(path)
    else:
      os.remove(path)
  os.rmdir(chunk_dir)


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
    # C1 of each swing time, its step box cut to the swing foot's reach from the other
    # foot (`controller.reach_box`); a step may take any of them, so C1 is their union.
    # Each is convex and holds C0 ∋ stance, so along a ray the union's bound is the largest.
    lift = np.asarray(config.other_foot_corners, float).mean(0) - corners.mean(0)
    speed = config_lib.swing_speed(config)
    # With no swing time reaching the step box, no step: C1 = C0.
    d0 = capturability.capture_bounds(directions, corners, config.stance,
                                      config.cmp_offset_max, config.step_min,
                                      config.step_max, config.omega, config.swing)[0]
    d1 = d0
    for swing in config_lib.swing_times(config):
      lo, hi, meet = (np.asarray(x, float) for x in controller.reach_box(
          np.asarray(config.step_min, float), np.asarray(config.step_max, float), lift, speed,
          swing))
      if meet:
        d1 = np.maximum(d1, capturability.capture_bounds(
            directions, corners, config.stance, config.cmp_offset_max, lo, hi, config.omega,
            swing)[1])
    steps = capturability.n_step_bounds(
        directions, corners, config.stance, config.cmp_offset_max, config.step_min,
        config.step_max, config.omega, config_lib.swing_times(config), config.max_steps)
    return {"analytic_offset": d1, "analytic_zero_step": d0, "analytic_steps": steps}
  # Push space, no step. A push F along u for τ, from rest at o (the feet's mean), gives
  # ξ(τ) − o = (e^{ωτ} − 1)(F u/(mω²) − (r̄ − o)), r̄ in H = double-support polygon ⊕ B
  # (the CMP's weighted mean over the push). The CMP holds ξ(τ) iff it lies in H, so
  # iff F u/(mω²) ∈ (H − o)·e^{ωτ}/(e^{ωτ} − 1): F ≤ m ω² ρ / (1 − e^{−ωτ}), ρ the
  # distance from o to H's boundary along u (`capturability.ray_exit`; not the support
  # function, which lets one axis borrow the other's room).
  feet = np.concatenate([corners, np.asarray(config.other_foot_corners, float)])
  box = polygon.rectangle((0.0, 0.0), *(2.0 * np.asarray(config.cmp_offset_max, float)))
  hull = capturability.minkowski_sum(capturability.convex_hull(feet),
                                     capturability.convex_hull(box))
  reach = capturability.ray_exit(feet.mean(0), directions, hull)
  tau = float(np.asarray(config.duration, float)[0])
  scale = config.mass * config.omega**2 / (1.0 - math.exp(-config.omega * tau))
  per_unit = push_lib.to_force(1.0, config.push_unit, tau, config.mass)  # N per unit
  return {"analytic_zero_step_magnitude": scale * reach / per_unit}


def run(config: CaptureConfig, out: str, progress: bool = True) -> dict:
  """Runs (or resumes) a sweep and writes `out` (.npz) and its PNG; returns the arrays.

  The plant keys left None are the plant's (`resolve`); the .npz's config holds the
  values that ran. Ctrl-C raises `inputs.Interrupted`, the chunks done kept."""
  out = check_out(out)
  if config.space != "push":  # before `resolve` resets the plant (minutes for the humanoid)
    check_space(config, envs.make(config.model))
  given = config_json(config)  # what reruns it exactly: the plant made from the same keys
  requested = config
  # A plant whose buffers are sized for all the robots it steps together (MJX-Warp's
  # contacts) is made for one robot here: it resolves the config and measures the chunk
  # size, and the rollouts get one sized for a chunk (below).
  config, plant = resolve(config, max_batch=1)
  params = check(config, plant)
  phases = config.swing + config.double_support + config.final_double_support
  if config.horizon < phases + 0.5:
    print(f"dcmjax capture: warning: horizon {config.horizon} s is shorter than a step's phases "
          f"({phases} s) plus 0.5 s to settle; rollouts that step cannot come to rest in it",
          file=sys.stderr)
  axes = grid(config)
  shape = tuple(v.size for v in axes.values())
  mesh = np.meshgrid(*axes.values(), indexing="ij")
  flat = {k: m.reshape(-1) for k, m in zip(axes, mesh)}
  total = flat["direction"].size
  text = config_json(config)
  digest = hashlib.sha256(text.encode()).hexdigest()[:16]
  chunk_dir = out + ".chunks"
  manifest = _open_chunks(chunk_dir, digest, given, total,
                          lambda: _chunk_size(config, plant, total), out)
  size = manifest["chunk"]
  n_chunks = -(-total // size)
  rows = lambda c: min((c + 1) * size, total) - c * size
  host, hosts = jax.process_index(), jax.process_count()
  mine = range(host, n_chunks, hosts)
  parts = [None] * n_chunks
  done = 0
  try:
    corrupt = []
    for c in mine:
      parts[c], why = _read_chunk(_chunk_path(chunk_dir, c), rows(c))
      if parts[c] is None and why != "missing":
        corrupt.append(f"{os.path.basename(_chunk_path(chunk_dir, c))} ({why})")
    if corrupt:
      print(f"dcmjax capture: warning: recomputing {len(corrupt)} corrupt or truncated "
            f"chunk(s) in {chunk_dir}: {', '.join(corrupt)}", file=sys.stderr)
    devices = jax.local_devices()
    padded = -(-size // len(devices)) * len(devices)  # a whole share for every device
    if plant.max_batch is not None:  # buffers sized for a chunk
      plant = make_plant(requested, max_batch=padded)
    steps = int(round(config.horizon / config.dt))
    t0, ran = time.perf_counter(), 0
    for c in mine:
      if parts[c] is None:
        lo, hi = c * size, c * size + rows(c)
        index = np.minimum(np.arange(lo, lo + padded), total - 1)  # pad the last chunk
        scen = rollout.shard(_scenarios(config, {k: v[index] for k, v in flat.items()}),
                             devices)
        outcome, _ = rollout.rollout(plant, params, scen, config.horizon,
                                     max_steps=config.max_steps, replan=config.replan,
                                     adapt_timing=config.adapt_timing)
        parts[c] = {k: np.asarray(v)[:hi - lo] for k, v in outcome._asdict().items()}
        _atomic_save(_chunk_path(chunk_dir, c), **parts[c])
        ran += 1
      done += 1
      if progress:
        elapsed = time.perf_counter() - t0
        rate = ran * size * steps / elapsed if ran else 0.0
        eta = elapsed / max(ran, 1) * (len(mine) - done)
        _progress(done, len(mine), rate, eta)
    if progress:
      sys.stderr.write("\n")
    if hosts > 1:
      _wait_for_chunks(chunk_dir, parts, rows)
    result = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    result = {k: v.reshape(shape + v.shape[1:]) for k, v in result.items()}
    result.update(axes)
    result.update(analytic(config, axes["direction"]))
    result["reason_names"] = np.array(rollout.REASONS)
    result["config"] = np.array(text)
    _atomic_save(out, **result)
    figure(result, config, out[:-4] + ".png")
  except KeyboardInterrupt:
    if progress and 0 < done < len(mine):  # end the progress bar's line
      sys.stderr.write("\n")
    kept = sum(parts[c] is not None for c in mine)
    raise inputs.Interrupted(f"interrupted with {kept} of {len(mine)} chunks done, kept in "
                             f"{chunk_dir}: rerun the same command to resume") from None
  if hosts > 1:  # every host has read every chunk before one removes them
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices("dcmjax capture: map written")
  if host == 0:
    try:
      _remove_chunks(chunk_dir)
    except OSError as e:
      print(f"dcmjax capture: warning: the map is written but its chunk folder is not removed "
            f"({e}); remove {chunk_dir} before another config's map into {out}",
            file=sys.stderr)
  return result


PUSH_LABELS = {"N": "push force (N)", "N*s": "push impulse (N·s)",
               "m/s": "push Δv of the CoM (m/s)"}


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
    if config.max_steps >= 2 and "analytic_steps" in result:
      ax.plot(closed(directions), closed(result["analytic_steps"][config.max_steps]), "k:",
              lw=1.5, label=f"analytic {config.max_steps}-step bound (step box)")
    unit = "initial DCM offset from the stance foot (m)"
  else:
    ax.plot(closed(directions), closed(np.minimum(result["analytic_zero_step_magnitude"],
                                             radius[-1] * 1.05)), "k--", lw=1,
            label="analytic bound without a step")
    unit = PUSH_LABELS[config.push_unit]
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
  except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as e:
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
  # Each title names the map's plant and the controller keys whose values differ between
  # the maps (a plant's keys follow its model).
  keys = [dataclasses.asdict(config) for _, config in maps]
  differ = [k for k in keys[0] if k not in ("model", "chunk", "backend", *PLANT_KEYS)
            and any(str(d[k]) != str(keys[0][k]) for d in keys)]
  fig = plt.figure(figsize=(6.5 * len(maps), 6))
  for i, (result, config) in enumerate(maps):
    share = 100 * float(np.mean(result["recovered"]))
    name = ", ".join([config.model] + [f"{k} {keys[i][k]}" for k in differ[:3]])
    _draw(fig, fig.add_subplot(1, len(maps), i + 1, projection="polar"), result, config,
          f"{name}: {share:.0f}% recovered")
  fig.suptitle(f"capture maps over the same pushes ({config0.space} space)")
  fig.savefig(out, dpi=110, bbox_inches="tight")
  plt.close(fig)
