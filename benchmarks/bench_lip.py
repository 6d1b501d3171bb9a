"""Benchmark of the closed-loop stack on the reduced-order model.

Times `dcmjax.rollout.rollout` on the LIP plant (`envs.make("lip")`) with the
controller (trigger, step QPs, trajectories, PI law with the DOB, outcome
monitor) over batches of push scenarios, and beside it, in the same run, a bare
loop: the point mass (`envs.lip.lip_step`) under the PI law alone
(`dcmjax.tracking.dcm_pi`), vmapped, same dt, batch and pushes, `lax.scan`
over the control steps, with no trigger, QP, trajectory, DOB, polygon or
monitor. The bare loop's throughput is the peer; its arrays are
(2, B), and the same loop with (B, 2) arrays (rollout's layout) is timed too.

One scenario-step is one scenario advanced one control step; a rollout of B
scenarios over a horizon T is B·round(T/dt) scenario-steps. Three sweeps share
their measurements where they coincide:

- throughput against batch (`--batches`) at one horizon (`--horizon`);
- wall time against horizon (`--horizons`) at one batch (`--sweep-batch`);
- a push map (`--map`: directions × magnitudes) over `--map-horizon`.

Every batch is a direction × magnitude grid with the map's magnitudes (0 to
`--max-force` N) and B / n_mag directions over [0, 2π), so the map's batch is
the map itself. Prints one markdown table (and notes) and writes a PNG with
two panels (throughput against batch, wall time against horizon) to `--out`.

  PYTHONPATH=. python benchmarks/bench_lip.py [--quick] [--out benchmarks/out]
"""

import argparse
import datetime
import hashlib
import os
import resource
import statistics
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.append(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import dcmjax  # noqa: E402
import envs  # noqa: E402
from common import machine  # noqa: E402
from dcmjax import controller, rollout, tracking  # noqa: E402
from dcmjax.types import quiet_stance  # noqa: E402
from envs import lip  # noqa: E402
from envs import push as push_lib  # noqa: E402

SOURCES = ("dcmjax/rollout.py", "dcmjax/loop.py", "dcmjax/controller.py", "dcmjax/types.py",
           "dcmjax/step.py", "dcmjax/tracking.py", "dcmjax/trajectory.py", "dcmjax/polygon.py",
           "dcmjax/dcm.py", "envs/base.py", "envs/lip.py", "envs/push.py")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(dcmjax.__file__)))


def log(*args):
  print(*args, file=sys.stderr, flush=True)


# --- machine and sources -------------------------------------------------------

def source_digest():
  """sha256 (12 hex digits) over the sources the rollout runs, as imported."""
  h = hashlib.sha256()
  for rel in SOURCES:
    try:
      with open(os.path.join(ROOT, rel), "rb") as f:
        h.update(f.read())
    except OSError:
      h.update(b"missing " + rel.encode())
  return h.hexdigest()[:12]


def commit():
  try:
    head = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True, check=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", ROOT, "diff", "--quiet", "HEAD", "--", *SOURCES],
                           capture_output=True).returncode != 0
  except (OSError, subprocess.CalledProcessError):
    return "unknown"
  return f"{head}{' + uncommitted changes' if dirty else ''}"


# --- memory --------------------------------------------------------------------

def memory():
  """(peak bytes so far, bytes available, what they are): the device's where it
  reports them (GPU), else the process's peak RSS and the host's MemAvailable."""
  stats = None
  try:
    stats = jax.devices()[0].memory_stats()
  except Exception:  # noqa: BLE001 — not every backend has them
    pass
  if stats and "peak_bytes_in_use" in stats and "bytes_limit" in stats:
    return stats["peak_bytes_in_use"], stats["bytes_limit"], "device peak"
  peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
  available = None
  try:
    with open("/proc/meminfo") as f:
      for line in f:
        if line.startswith("MemAvailable:"):
          available = int(line.split()[1]) * 1024 + peak   # what this process could reach
  except OSError:
    pass
  return peak, available, "process peak RSS"


# --- scenarios -----------------------------------------------------------------

def grid(batch, n_mag, max_force, dtype):
  """(magnitude, direction), (batch,) each: n_mag magnitudes 0..max_force fastest,
  ceil(batch / n_mag) directions over [0, 2π), truncated to batch."""
  n_dir = -(-batch // n_mag)
  mag = np.tile(np.linspace(0.0, max_force, n_mag), n_dir)[:batch]
  direction = np.repeat(np.linspace(0.0, 2 * np.pi, n_dir, endpoint=False), n_mag)[:batch]
  return mag.astype(dtype), direction.astype(dtype)


def scenarios(batch, n_mag, max_force, onset, duration, dtype):
  base = quiet_stance(push_lib.push(1.0, 0.0, onset, duration))
  batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), base)
  mag, direction = grid(batch, n_mag, max_force, dtype)
  push = batched.push._replace(magnitude=jnp.asarray(mag)[:, None],
                               direction=jnp.asarray(direction)[:, None])
  return batched._replace(push=push)


# --- the bare loop -------------------------------------------------------------

def make_bare(plant, params, batch_major=False):
  """jit(scenarios, steps) -> (com, vel): point mass + PI law to the centre of the feet,
  with the plant's robot (mass, ω, dt).

  vmapped over the scenarios' axis; by default the loop's arrays are (2, B)
  (batch last), with `batch_major` (B, 2) as in `rollout`.
  """
  gains = jax.tree.map(lambda g: g[:2], params.gains)    # x-y only
  ax = 0 if batch_major else 1
  law = jax.vmap(tracking.dcm_pi, (None, ax, ax, tracking.DCMRef(ax, ax, None, None), None), ax)
  plant_step = jax.vmap(lip.lip_step, (ax, ax, ax, ax, None, None, None), ax)
  layout = (lambda x: x) if batch_major else (lambda x: x.T)

  def run(scen, steps):
    robot = plant.robot
    dtype = robot.mass.dtype
    omega, mass, dt = robot.omega, robot.mass, robot.dt
    sched = jax.tree.map(lambda x: x.astype(dtype), scen.push)
    # The push's force while it acts (one push per schedule), computed once.
    force = layout(jax.vmap(push_lib.force)(sched, sched.onset[:, 0])[:, :2])
    onset, end = sched.onset[:, 0], sched.onset[:, 0] + sched.duration[:, 0]
    centre = layout(jnp.mean(scen.feet.astype(dtype), axis=1))
    ref = tracking.DCMRef(centre, jnp.zeros_like(centre), omega, jnp.zeros((), dtype))
    pi = tracking.PIState(jnp.zeros_like(centre))
    on = (lambda a: a[:, None]) if batch_major else (lambda a: a[None])

    def body(carry, _):
      com, vel, pi, t = carry
      xi = com + vel / omega
      vrp, pi = law(gains, pi, xi, ref, dt)
      f = jnp.where(on((t >= onset) & (t < end)), force, 0.0)
      com, vel, _ = plant_step(com, vel, vrp, f, omega, mass, dt)
      return (com, vel, pi, t + dt), None

    com0, vel0 = layout(scen.com.astype(dtype)), layout(scen.com_vel.astype(dtype))
    (com, vel, _, _), _ = jax.lax.scan(body, (com0, vel0, pi, jnp.zeros((), dtype)), None,
                                       length=steps)
    return layout(com), layout(vel)

  return jax.jit(run, static_argnames="steps")


def load():
  try:
    with open("/proc/loadavg") as f:
      return " ".join(f.read().split()[:3])
  except OSError:
    return "unknown"


# --- timing --------------------------------------------------------------------

def time_calls(fn, repeats, budget_s=None, max_repeats=20):
  """(first call s, median s, repeats, last result): the first call (compile and
  one run) alone, then `repeats` calls, or as many as fit budget_s (3 to max)."""
  t0 = time.perf_counter()
  out = jax.block_until_ready(fn())
  first = time.perf_counter() - t0
  if budget_s is not None:
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    one = time.perf_counter() - t0
    repeats = int(np.clip(budget_s / max(one, 1e-9), 3, max_repeats))
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    times.append(time.perf_counter() - t0)
  return first, statistics.median(times), repeats, out


def fmt_rate(x):
  return f"{x:.3g}"


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batches", type=lambda s: int(float(s)), nargs="+",
                      default=[1_000, 10_000, 100_000, 1_000_000])
  parser.add_argument("--horizon", type=float, default=0.15,
                      help="s, horizon of the batch sweep (default 0.15: 30 control steps, "
                           "through the push's onset and the first steps)")
  parser.add_argument("--horizons", type=float, nargs="+", default=[0.15, 0.5, 1.0, 2.0, 5.0],
                      help="s, horizons of the horizon sweep")
  parser.add_argument("--sweep-batch", type=lambda s: int(float(s)), default=1_000,
                      help="batch of the horizon sweep")
  parser.add_argument("--map", type=int, nargs=2, default=[100, 100], metavar=("N_DIR", "N_MAG"),
                      help="push map: directions × magnitudes")
  parser.add_argument("--map-horizon", type=float, default=5.0, help="s")
  parser.add_argument("--max-force", type=float, default=400.0, help="N, the largest push")
  parser.add_argument("--onset", type=float, default=0.1, help="s, push onset")
  parser.add_argument("--duration", type=float, default=0.25, help="s, push duration")
  parser.add_argument("--dt", type=float, default=0.005, help="s, control period")
  parser.add_argument("--repeats", type=int, default=2,
                      help="timed calls of each rollout after the first (median taken)")
  parser.add_argument("--bare-budget", type=float, default=0.5,
                      help="s of timed calls of each bare loop (3 to 20 calls)")
  parser.add_argument("--memory-fraction", type=float, default=0.8,
                      help="a batch whose extrapolated peak memory exceeds this fraction of "
                           "what is available is scaled down")
  parser.add_argument("--quick", action="store_true",
                      help="batches 1e3 and 1e4, horizons 0.15 and 1 s, a 10 × 100 map over 1 s")
  parser.add_argument("--out", default=os.path.join("benchmarks", "out"),
                      help="folder of the PNG (bench_lip.png)")
  args = parser.parse_args()
  if args.quick:
    args.batches, args.horizons, args.sweep_batch = [1_000, 10_000], [0.15, 1.0], 1_000
    args.map, args.map_horizon = [10, 100], 1.0
  if args.repeats < 2:
    parser.error("--repeats: at least 2")
  n_dir, n_mag = args.map
  map_batch = n_dir * n_mag
  batches = sorted(set(args.batches))
  horizons = sorted(set(args.horizons))

  started = datetime.datetime.now().astimezone()
  wall0 = time.perf_counter()
  digest = source_digest()
  print(f"date: {started.isoformat(timespec='seconds')}")
  print(f"machine: {machine()}")
  print(f"command: {' '.join([os.path.basename(sys.executable)] + sys.argv)}")
  print(f"sources: sha256 {digest} over {', '.join(SOURCES)} (commit {commit()})")
  load0 = load()

  plant = envs.make("lip", dt=args.dt)
  params = controller.default_params()
  dtype = np.dtype(plant.robot.mass.dtype)
  dt = float(plant.robot.dt)
  steps_of = lambda h: int(round(h / dt))
  bare = make_bare(plant, params)
  bare_bm = make_bare(plant, params, batch_major=True)

  # The measurements: (batch, horizon) -> roles.
  plan = {}
  for b in batches:
    plan.setdefault((b, args.horizon), []).append("batch")
  for h in horizons:
    plan.setdefault((args.sweep_batch, h), []).append("horizon")
  plan.setdefault((map_batch, args.map_horizon), []).append(f"map {n_dir}×{n_mag}")

  results = {}
  notes = []
  prev = None   # (batch, peak bytes) of the largest batch run so far
  for batch, horizon in sorted(plan):
    steps = steps_of(horizon)
    roles = plan[(batch, horizon)]
    run_batch = batch
    _, available, _ = memory()
    if prev is not None and available is not None and batch > prev[0]:
      estimate = prev[1] * batch / prev[0]
      if estimate > args.memory_fraction * available:
        run_batch = max(prev[0], int(prev[0] * args.memory_fraction * available / prev[1]))
        notes.append(f"batch {batch:,}: extrapolated peak memory {estimate / 2**30:.1f} GiB "
                     f"exceeds {args.memory_fraction:g} of {available / 2**30:.1f} GiB "
                     f"available; ran batch {run_batch:,} instead")
    log(f"full stack: batch {run_batch:,}, horizon {horizon:g} s ({steps} steps) "
        f"[{', '.join(roles)}]")
    scen = scenarios(run_batch, n_mag, args.max_force, args.onset, args.duration, dtype)
    jax.block_until_ready(scen)
    full_fn = lambda s=scen, h=horizon: rollout.rollout(plant, params, s, h)[0]
    first, median, reps, outcome = time_calls(full_fn, args.repeats)
    peak, _, _ = memory()
    if prev is None or run_batch >= prev[0]:
      prev = (run_batch, peak)
    counts = np.bincount(np.asarray(outcome.reason), minlength=len(rollout.REASONS))
    recovered = float(np.mean(np.asarray(outcome.recovered)))
    log(f"  first call {first:.2f} s, median {median:.3f} s over {reps}, "
        f"{run_batch * steps / median:.3g} scenario-steps/s, recovered {recovered:.3f}, "
        f"peak memory {peak / 2**30:.2f} GiB")
    bare_times = []
    for fn in (bare, bare_bm):
      b_first, b_median, b_reps, _ = time_calls(lambda f=fn, s=scen, n=steps: f(s, n), None,
                                                budget_s=args.bare_budget)
      bare_times.append((b_first, b_median, b_reps))
    log(f"  bare loop: median {bare_times[0][1] * 1e3:.2f} ms over {bare_times[0][2]}, "
        f"{run_batch * steps / bare_times[0][1]:.3g} scenario-steps/s; batch-major "
        f"{run_batch * steps / bare_times[1][1]:.3g}")
    results[(batch, horizon)] = dict(
        roles=roles, batch=run_batch, horizon=horizon, steps=steps, first=first,
        median=median, reps=reps, rate=run_batch * steps / median, counts=counts,
        recovered=recovered, peak=peak, b_median=bare_times[0][1], b_reps=bare_times[0][2],
        b_rate=run_batch * steps / bare_times[0][1], bm_rate=run_batch * steps / bare_times[1][1])
    del scen, outcome

  # --- table -------------------------------------------------------------------
  print()
  print("| role | batch | horizon (s) | control steps | scenario-steps per call "
        "| full: first call (s) | full: compile ≈ (s) | full: median (s) | repeats "
        "| full (scenario-steps/s) | bare (scenario-steps/s) | full / bare "
        "| bare, batch-major (scenario-steps/s) | recovered (fraction) | "
        + " | ".join(rollout.REASONS) + " |")
  print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
        + "---:|" * len(rollout.REASONS))
  for key in sorted(results):
    r = results[key]
    print(f"| {', '.join(r['roles'])} | {r['batch']:,} | {r['horizon']:g} | {r['steps']:,} "
          f"| {r['batch'] * r['steps']:.3g} | {r['first']:.2f} "
          f"| {max(r['first'] - r['median'], 0.0):.2f} | {r['median']:.3g} | {r['reps']} "
          f"| {r['rate']:.3g} | {r['b_rate']:.3g} | {r['rate'] / r['b_rate']:.3g} "
          f"| {r['bm_rate']:.3g} | {r['recovered']:.3f} | "
          + " | ".join(f"{c:,}" for c in r["counts"]) + " |")
  print()

  # --- notes -------------------------------------------------------------------
  m = results[(map_batch, args.map_horizon)]
  print(f"- Push map {n_dir} directions × {n_mag} magnitudes (0 to {args.max_force:g} N, "
        f"onset {args.onset:g} s, {args.duration:g} s long), {args.map_horizon:g} s horizon "
        f"({m['steps']} steps of dt = {dt:g} s): wall time {m['median']:.3g} s "
        f"(median of {m['reps']}; first call, with compilation, {m['first']:.2f} s), "
        f"{m['recovered']:.1%} recovered.")
  def slopes(rows, key):
    """Exponents of wall time against `key`, full and bare: least squares on log-log."""
    x = np.log([r[key] for r in rows])
    return [np.polyfit(x, np.log([r[k] for r in rows]), 1)[0] for k in ("median", "b_median")]

  rows = [results[(b, args.horizon)] for b in batches]
  if len(rows) > 1:
    slope, b_slope = slopes(rows, "batch")
    print(f"- Batch sweep at {args.horizon:g} s: wall time ∝ batch^{slope:.2f} (full), "
          f"batch^{b_slope:.2f} (bare), least squares on log-log over batches "
          f"{rows[0]['batch']:,} to {rows[-1]['batch']:,}.")
  hrows = [results[(args.sweep_batch, h)] for h in horizons]
  if len(hrows) > 1:
    slope, b_slope = slopes(hrows, "horizon")
    print(f"- Horizon sweep at batch {args.sweep_batch:,}: wall time ∝ horizon^{slope:.2f} "
          f"(full), horizon^{b_slope:.2f} (bare), least squares on log-log over "
          f"{hrows[0]['horizon']:g} to {hrows[-1]['horizon']:g} s.")
  best = max(results.values(), key=lambda r: r["rate"])
  best_b = max(results.values(), key=lambda r: r["b_rate"])
  print(f"- Best full stack {best['rate']:.3g} scenario-steps/s (batch {best['batch']:,}, "
        f"{best['horizon']:g} s), best bare loop {best_b['b_rate']:.3g} (batch "
        f"{best_b['batch']:,}, {best_b['horizon']:g} s).")
  print(f"- Full: `rollout.rollout(plant, params, scenarios, horizon)` with "
        f"`envs.make(\"lip\", dt={dt:g})`, `controller.default_params()` "
        f"({dtype.name}) and rollout's defaults (max_steps 2, group `default_group`, keys "
        f"0..B−1 made in each call), blocked on with `jax.block_until_ready`. Its first call "
        f"compiles and runs once; compile ≈ first − median. Bare: `jit(lax.scan)` of "
        f"vmapped `tracking.dcm_pi` (x-y gains, reference at rest at the feet's centre) and "
        f"`lip.lip_step` under the same pushes (each force computed once, switched on in its "
        f"window), arrays (2, B); batch-major is the same loop with (B, 2) arrays, the "
        f"layout of rollout's state. Bare loops: first call apart, then about "
        f"{args.bare_budget:g} s of calls (3 to 20), median.")
  peak, available, kind = memory()
  print(f"- Every batch is a direction × magnitude grid: {n_mag} magnitudes and B / {n_mag} "
        f"directions. Peak memory of the run ({kind}): {peak / 2**30:.2f} GiB of "
        f"{(available or float('nan')) / 2**30:.1f} GiB available.")
  print(f"- Load average (1, 5, 15 min) at the start: {load0}; at the end: {load()}.")
  for note in notes:
    print(f"- {note}")

  # --- figure ------------------------------------------------------------------
  path = plot(args, results, batches, horizons)
  print(f"- Figure: {path}")
  if source_digest() != digest:
    print("- WARNING: the sources changed on disk during the run (timed: the version above)")
  print(f"\ntotal wall time {time.perf_counter() - wall0:.0f} s")


def plot(args, results, batches, horizons):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  import matplotlib.ticker

  fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
  rows = [results[(b, args.horizon)] for b in batches]
  x = [r["batch"] for r in rows]
  ax1.loglog(x, [r["rate"] for r in rows], "o-", label="full stack (rollout)")
  ax1.loglog(x, [r["b_rate"] for r in rows], "s--", label="bare loop (PI + point mass)")
  ax1.loglog(x, [r["bm_rate"] for r in rows], "^:", label="bare loop, batch-major")
  ax1.set_xlabel("batch (scenarios)")
  ax1.set_ylabel("scenario-steps / s")
  ax1.set_title(f"throughput vs batch, horizon {args.horizon:g} s")
  ax1.grid(True, which="both", alpha=0.3)
  ax1.legend(fontsize=8)
  hrows = [results[(args.sweep_batch, h)] for h in horizons]
  hx = [r["horizon"] for r in hrows]
  ax2.loglog(hx, [r["median"] for r in hrows], "o-", label="full stack (rollout)")
  ax2.loglog(hx, [r["b_median"] for r in hrows], "s--", label="bare loop")
  ax2.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
  ax2.set_xticks(hx, [f"{h:g}" for h in hx])
  ax2.set_xlabel("horizon (s)")
  ax2.set_ylabel("wall time per call (s)")
  ax2.set_title(f"wall time vs horizon, batch {args.sweep_batch:,}")
  ax2.grid(True, which="both", alpha=0.3)
  ax2.legend(fontsize=8)
  fig.suptitle(f"dcmjax closed loop, {jax.devices()[0].platform}, dt {args.dt:g} s", fontsize=10)
  fig.tight_layout()
  os.makedirs(args.out, exist_ok=True)
  path = os.path.join(args.out, "bench_lip.png")
  fig.savefig(path, dpi=120)
  plt.close(fig)
  return path


if __name__ == "__main__":
  main()
