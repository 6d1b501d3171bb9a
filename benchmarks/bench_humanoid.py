"""Benchmark of the MJX humanoid (issue 4 §8, issue 6; work in progress): env-steps per second.

Times batched `envs.humanoid.HumanoidEnv` rollouts (`lax.scan` over control
steps, vmapped over robots) physics only (zero torques) and with the standing
controller (`dcmjax.wholebody.balance`: PI law + DOB + force distribution +
inverse dynamics), and beside them, in the same run, MuJoCo C stepping the
same model on one thread (`mujoco.mj_step` in a Python loop). One env-step is
one robot advanced one control step (2 physics steps of 4 ms). Prints one
markdown table.

  PYTHONPATH=. python benchmarks/bench_humanoid.py [--batches 1 64 512] [--horizon 1.0]
"""

import argparse
import datetime
import statistics
import time

import jax
import jax.numpy as jnp
import mujoco

from common import machine  # noqa: E402
from dcmjax import tracking, wholebody  # noqa: E402
from envs import humanoid, lip, push  # noqa: E402


def timed(fn, *args, repeats=3):
  t0 = time.perf_counter()
  jax.block_until_ready(fn(*args))
  first = time.perf_counter() - t0
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t0)
  return first, statistics.median(times)


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--batches", type=lambda s: int(float(s)), nargs="+", default=[1, 64, 512])
  parser.add_argument("--horizon", type=float, default=1.0, help="s")
  parser.add_argument("--repeats", type=int, default=3)
  args = parser.parse_args()
  jax.config.update("jax_enable_x64", False)
  env = humanoid.HumanoidEnv()
  steps = int(round(args.horizon / env.dt))
  scenario = lip.quiet_stance(push.push(60.0, 0.0, 0.2, 0.25))
  pi, dob = tracking.paper_pi_gains(), tracking.paper_dob_params()

  def physics(batch):
    def one(key):
      state = env.reset(key, scenario)
      state = jax.lax.fori_loop(0, steps, lambda _, s: env.step(s, jnp.zeros(12)), state)
      return state.obs.com
    return jax.jit(jax.vmap(one)), jax.vmap(jax.random.key)(jnp.arange(batch))

  def controlled(batch):
    def one(_):
      return wholebody.balance(env, scenario, pi, dob, args.horizon)["com"][-1]
    return jax.jit(jax.vmap(one)), jnp.arange(batch)

  rows = []
  for name, make in (("MJX physics only", physics), ("MJX + standing controller", controlled)):
    for batch in args.batches:
      fn, arg = make(batch)
      first, median = timed(fn, arg, repeats=args.repeats)
      rows.append((name, batch, first - median, median, batch * steps / median))
  model, data = env.model, mujoco.MjData(env.model)
  mujoco.mj_resetDataKeyframe(model, data, env.idx.key)
  n = steps * env.substeps * 10
  t0 = time.perf_counter()
  for _ in range(n):
    mujoco.mj_step(model, data)
  c = (time.perf_counter() - t0) / n * env.substeps
  rows.append(("MuJoCo C physics only (1 thread)", 1, 0.0, c * steps, 1.0 / c))
  print(f"date: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}")
  print(f"machine: {machine()}")
  print(f"horizon {args.horizon} s = {steps} control steps of {env.dt * 1e3:.0f} ms\n")
  print("| run | batch | compile ≈ (s) | wall per rollout (s) | env-steps/s |")
  print("|---|---:|---:|---:|---:|")
  for name, batch, compile_s, wall, rate in rows:
    print(f"| {name} | {batch:,} | {compile_s:.1f} | {wall:.4f} | {rate:.3g} |")


if __name__ == "__main__":
  main()
