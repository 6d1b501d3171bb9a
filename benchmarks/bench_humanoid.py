"""Benchmark of the MJX humanoid: env-steps per second.

Times, for each batch size, batched rollouts of thor_lite:
- MJX physics only: the plant's physics (`plant.env`, an
  `envs.humanoid.HumanoidEnv`) stepped in a `fori_loop`, vmapped over robots,
  with a joint PD to the stand pose plus the bias forces, so the robot stands
  on its 8 corner contacts (zero torques would time a robot that falls through
  the floor, with no contact to solve);
- the full stack: `dcmjax.rollout.rollout` on the humanoid plant
  (`envs.make("humanoid", impl=..., max_batch=B)`: trigger, step QPs with
  replanning, trajectory, PI law with the DOB, force distribution, inverse
  dynamics, swing foot), pushed at 140 N forward;
and beside them, in the same run, MuJoCo C stepping the same model
(`mujoco.rollout`, open loop, the stand pose's gravity torques held) on every
core and on one thread.
One env-step is one robot advanced one control step (2 physics steps of
4 ms). Controller overhead = full stack time / physics time − 1, each the fastest of
`--repeats` calls, the two taken in turn (`paired`).

`--impls jax warp` times both MJX implementations (MJX-Warp needs
`warp-lang`: `pip install "mujoco-mjx[warp]"`), on the same model and batches.
Both run under the plant's JAX configuration (`plant.scope()`: x64 off).

`--groups G ...` also times the full stack with the step QPs of G rows solved at once
(`rollout.rollout`'s `group`; the default is `rollout.default_group`), in turn with the
rest.

`--cache-check` also times the full stack's first call in two fresh
processes sharing one new persistent compilation cache: cold, then warm.

`--options` times MJX-JAX physics under cheaper solver settings (`OPTIONS`: constraint
solver and line-search iterations, timestep and physics steps a control step) beside the
model's own, each with its accuracy: the largest CoM distance, over the horizon, of one
pushed robot under the same joint PD from MuJoCo C on the model's own settings in
float64 (the reference; the model's own settings in MJX give MJX's float32 error).

  PYTHONPATH=. python benchmarks/bench_humanoid.py [--batches 1 64 512 4096] [--horizon 1.0]
      [--impls jax warp]
"""

import argparse
import datetime
import os
import statistics
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

import envs  # noqa: E402
from common import machine  # noqa: E402
from dcmjax import controller, rollout  # noqa: E402
from dcmjax.types import quiet_stance  # noqa: E402
from envs import humanoid, push  # noqa: E402
from envs.humanoid import model as humanoid_model  # noqa: E402


def paired(calls, repeats):
  """[(first call s, fastest of `repeats` later calls s)] for each (fn, args) of `calls`,
  the later calls taken in turn (fn 0, fn 1, ..., fn 0, ...): a burst of noise on a shared
  machine then slows every one alike, and the fastest is the least disturbed."""
  firsts = []
  for fn, args in calls:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    firsts.append(time.perf_counter() - t0)
  best = [float("inf")] * len(calls)
  for _ in range(repeats):
    for i, (fn, args) in enumerate(calls):
      t0 = time.perf_counter()
      jax.block_until_ready(fn(*args))
      best[i] = min(best[i], time.perf_counter() - t0)
  return list(zip(firsts, best))


def scenarios(batch):
  one = quiet_stance(push.make_schedule([140.0, 0.0], [0.0, 0.0], [0.2, 0.0], [0.25, 1.0]))
  return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), one)


def physics(env, steps, batch):
  """The physics-only rollout of `env` (a plant's `HumanoidEnv`) and its input: vmapped
  over scenarios, not over unused keys (a vmap over an input the body ignores computes
  one robot, not `batch`)."""

  def hold(state):  # N·m: a stiff joint PD with the bias forces
    d = state.data
    return hold_torques(env, d.qpos, d.qvel, d.qfrc_bias)

  @jax.jit
  def run(scen):
    def one(scenario):
      state = env.reset(jax.random.key(0), scenario)
      return jax.lax.fori_loop(0, steps, lambda _, s: env.step(s, hold(s)), state).obs.com
    return jax.vmap(one)(scen)
  return run, scenarios(batch)


# (name, opt.iterations, opt.ls_iterations, opt.timestep s, physics steps a control step):
# the model's own first; every variant keeps the 8 ms control step.
OPTIONS = (("model's own", 4, 8, 0.004, 2), ("iterations 2", 2, 8, 0.004, 2),
           ("iterations 1", 1, 8, 0.004, 2), ("ls_iterations 4", 4, 4, 0.004, 2),
           ("timestep 8 ms", 4, 8, 0.008, 1))


def hold_torques(env, qpos, qvel, bias):
  """The joint PD of `physics` (N·m), for numpy or jax arrays."""
  idx = env.idx
  return (300.0 * (env.stand_qpos[idx.qadr] - qpos[idx.qadr]) - 20.0 * qvel[idx.dadr]
          + bias[idx.dadr])


def c_com_path(env, steps):
  """(steps, 3) CoM after each control step: MuJoCo C (float64) on env's model, the joint
  PD held over each control step, pushed as `scenarios`."""
  model, idx = env.model, env.idx
  data = mujoco.MjData(model)
  mujoco.mj_resetDataKeyframe(model, data, idx.key)
  mujoco.mj_forward(model, data)
  sched = jax.tree.map(np.asarray, scenarios(1).push)
  force = lambda t: np.asarray(push.force(jax.tree.map(lambda x: x[0], sched), t))
  path, t = [], 0.0
  for _ in range(steps):
    data.ctrl[:] = 0.0
    data.ctrl[idx.actuators] = hold_torques(env, data.qpos, data.qvel, data.qfrc_bias)
    data.xfrc_applied[:] = 0.0
    data.xfrc_applied[idx.pelvis, :3] = force(t)
    for _ in range(env.substeps):
      mujoco.mj_step(model, data)
    t += env.dt
    path.append(np.array(data.subtree_com[0]))
  return np.array(path)


def options_sweep(reference, horizon, batch, repeats):
  """Rows (name, physics env-steps/s, compile s, worst CoM distance from C's path m);
  `reference`: the `HumanoidEnv` on the model's own settings, whose C path they are
  measured from."""
  steps = int(round(horizon / reference.dt))
  c_path = c_com_path(reference, steps)
  rows = []
  for name, iterations, ls_iterations, timestep, substeps in OPTIONS:
    model = humanoid_model.load_model()
    model.opt.iterations, model.opt.ls_iterations = iterations, ls_iterations
    model.opt.timestep = timestep
    env = humanoid.HumanoidEnv(model, substeps=substeps)
    fn, arg = physics(env, steps, batch)
    (first, wall), = paired([(fn, (arg,))], repeats)

    @jax.jit
    def path(scen):
      state = env.reset(jax.random.key(0), jax.tree.map(lambda x: x[0], scen))
      def body(state, _):
        d = state.data
        state = env.step(state, hold_torques(env, d.qpos, d.qvel, d.qfrc_bias))
        return state, state.obs.com
      return jax.lax.scan(body, state, None, length=steps)[1]
    error = float(np.max(np.linalg.norm(np.asarray(path(arg)) - c_path, axis=1)))
    rows.append((name, iterations, ls_iterations, timestep, substeps, batch * steps / wall,
                 first - wall, error))
    print(f"done: options {name}", file=sys.stderr, flush=True)
  return rows


def full_stack(plant, horizon, batch, group=None):
  """The closed-loop rollout on `plant` (`envs.make("humanoid", ...)`) and its input;
  `group`: the rows whose step QPs are solved at once (`rollout.rollout`'s)."""
  params = controller.default_params()
  scen = scenarios(batch)
  run = lambda s: rollout.rollout(plant, params, s, horizon, replan=True,
                                  group=group)[0].recovered
  return run, scen


def mujoco_c(env, steps, batch, threads):
  """Seconds per env-step of `mujoco.rollout` over `batch` robots (at most 256 a thread:
  C's rate does not depend on the batch)."""
  batch = min(batch, 256 * threads)
  model = env.model
  data = [mujoco.MjData(model) for _ in range(threads)]
  mujoco.mj_resetDataKeyframe(model, data[0], env.idx.key)
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  state = np.empty(mujoco.mj_stateSize(model, spec))
  mujoco.mj_getState(model, data[0], state, spec)
  initial = np.tile(state, (batch, 1))
  nstep = steps * env.substeps
  mujoco.mj_forward(model, data[0])
  control = np.zeros((batch, nstep, model.nu))
  control[..., env.idx.actuators] = data[0].qfrc_bias[env.idx.dadr]  # gravity held at stand
  mj_rollout.rollout(model, data, initial, control)  # warm the pool
  t0 = time.perf_counter()
  mj_rollout.rollout(model, data, initial, control)
  return (time.perf_counter() - t0) / (batch * steps)


def cache_check(horizon):
  """First-call seconds of a batch-64 full stack in two fresh processes sharing a new cache."""
  code = "\n".join([
      "import time, jax", "t0 = time.perf_counter()", "import bench_humanoid as b, envs",
      "plant = envs.make('humanoid', impl='jax')", "with plant.scope():",
      f"  fn, s = b.full_stack(plant, {horizon}, 64)", "  jax.block_until_ready(fn(s))",
      "print(time.perf_counter() - t0)"])
  with tempfile.TemporaryDirectory() as cache:
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               PYTHONPATH=os.pathsep.join([os.path.dirname(__file__), os.getcwd()]))
    out = [float(subprocess.run([sys.executable, "-c", code], env=env, check=True,
                                capture_output=True, text=True).stdout.split()[-1])
           for _ in range(2)]
  return out


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--batches", type=lambda s: int(float(s)), nargs="+",
                      default=[1, 64, 512, 4096])
  parser.add_argument("--horizon", type=float, default=1.0, help="s")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--impls", nargs="+", default=["jax"], choices=humanoid.IMPLS,
                      help="MJX implementations to time (default: jax)")
  parser.add_argument("--groups", type=int, nargs="+", default=[],
                      help="also time the full stack with these step-QP groups")
  parser.add_argument("--cache-check", action="store_true")
  parser.add_argument("--options", action="store_true",
                      help="also time MJX-JAX physics under cheaper solver settings, with "
                           "their accuracy against MuJoCo C (at the largest batch)")
  args = parser.parse_args()
  if any(g < 1 for g in args.groups):
    parser.error(f"--groups: each must be ≥ 1, got {args.groups}")
  jax.config.update("jax_enable_x64", False)
  # The MJX-JAX plant: MuJoCo C steps its model, and its control step counts the horizon.
  reference = envs.make("humanoid", impl="jax")
  env = reference.env
  steps = int(round(args.horizon / env.dt))
  threads = os.cpu_count() or 1
  rows = []
  for batch in args.batches:
    c_all = mujoco_c(env, steps, batch, threads)
    c_one = mujoco_c(env, steps, batch, 1)
    for impl in args.impls:
      # MJX-Warp's contact buffer is sized for the batch (the plant's max_batch).
      plant = (reference if impl == "jax" else
               envs.make("humanoid", impl=impl, max_batch=batch))
      with plant.scope():
        fn_p, arg_p = physics(plant.env, steps, batch)
        groups = [rollout.default_group(batch)] + args.groups
        fulls = [full_stack(plant, args.horizon, batch, g) for g in groups]
        (first_p, wall_p), *timed = paired(
            [(fn_p, (arg_p,))] + [(fn, (arg,)) for fn, arg in fulls], args.repeats)
      for group, (first_f, wall_f) in zip(groups, timed):
        rows.append((impl, batch, group, first_p - wall_p, batch * steps / wall_p,
                     first_f - wall_f, batch * steps / wall_f, wall_f / wall_p - 1.0,
                     1.0 / c_all, 1.0 / c_one))
      print(f"done: {impl} batch {batch}", file=sys.stderr, flush=True)
  print(f"date: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}")
  print(f"machine: {machine()}; JAX backend: {jax.default_backend()}")
  print(f"horizon {args.horizon} s = {steps} control steps of {env.dt * 1e3:.0f} ms; "
        f"MuJoCo C on {threads} threads and on 1\n")
  print("| MJX impl | batch | step-QP group | MJX physics env-steps/s | full stack env-steps/s "
        f"| controller overhead | C MuJoCo ({threads} threads) | C MuJoCo (1 thread) | "
        f"full stack / C ({threads}) | compile: physics, full stack (s) |")
  print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
  for impl, batch, group, cp, rp, cf, rf, overhead, c_all, c_one in rows:
    print(f"| {impl} | {batch:,} | {group:,} | {rp:.3g} | {rf:.3g} | {100 * overhead:.0f}% | "
          f"{c_all:.3g} | {c_one:.3g} | {rf / c_all:.2f} | {cp:.0f}, {cf:.0f} |")
  if args.options:
    batch = max(args.batches)
    print(f"\nMJX-JAX physics under other solver settings, batch {batch:,}, one 8 ms control "
          "step each; CoM error: the largest distance, over the horizon, of one robot's CoM "
          "from MuJoCo C's (float64, the model's own settings) under the same joint PD and "
          "push\n")
    print("| settings | iterations | ls_iterations | timestep (ms) | physics steps a control "
          "step | MJX physics env-steps/s | compile (s) | CoM error from C (mm) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, it, ls, ts, sub, rate, compile_s, error in options_sweep(env, args.horizon,
                                                                       batch, args.repeats):
      print(f"| {name} | {it} | {ls} | {ts * 1e3:g} | {sub} | {rate:.3g} | {compile_s:.0f} | "
            f"{error * 1e3:.2f} |")
  if args.cache_check:
    cold, warm = cache_check(args.horizon)
    print(f"\nfull stack, batch 64, first call in a fresh process: {cold:.1f} s with an empty "
          f"persistent cache, {warm:.1f} s with it warm")


if __name__ == "__main__":
  main()
