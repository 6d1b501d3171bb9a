"""Benchmark of the reactive-step QP: dcmjax against quadprog and qpax.

Times `jax.jit(jax.vmap(dcmjax.step.solve))` over batches of random problems
(tests/reference.py) in float32 and float64, one unvmapped jitted solve, quadprog
called once per problem (with and without building its matrices) and, when it
imports, qpax vmapped over the same problems in quadprog's variables. Every
solver's plan is checked against the float64 quadprog reference on the first
`--ref` problems. Prints one markdown table.

On a CPU under dcmjax's classic kernel generator (`dcmjax.cpu`), the batches are also
timed as one program compiled under XLA's default generator, which a script that solves
QPs without `cpu.configure` gets: the batched float32 QP runs faster under it.

`--timing B` adds a second table: the QP with the swing time a variable
(`StepProblem.swing_time_min`), batch B, beside the fixed-time solve of the same
problems in the same run and the quadprog reference (tests/reference.py:
quadprog over a sweep of swing times refined by Brent's method), on the first
`--timing-ref` problems.

  PYTHONPATH=. python benchmarks/bench_step.py [--quick] [--corners N] [--timing B]
"""

import argparse
import datetime
import functools
import hashlib
import os
import statistics
import subprocess
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import quadprog  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
sys.path.append(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from reference import (quadprog_matrices, random_problem, random_timing_problem,  # noqa: E402
                       solve_quadprog, solve_quadprog_timing)

from common import machine  # noqa: E402
from dcmjax import cpu, step  # noqa: E402

COST_FLOOR = 1e-9   # relative cost errors divide by max(J*, COST_FLOOR)


def log(*args):
  print(*args, file=sys.stderr, flush=True)


def quadprog_solve(matrices):
  G, g, Cm, lo = matrices[:4]
  return quadprog.solve_qp(G, g, Cm, lo)[0]


def evaluate(x, problem, matrices):
  """Footstep, float64 cost and worst constraint violation of x = (cop, cmp0, cmpf)."""
  _, _, Cm, lo, A, b, w = matrices
  x = np.asarray(x, np.float64)
  r = A @ x + b
  footstep = x[4:] + x[2:4] - problem["stance"]
  return footstep, float(w @ r**2), float(np.max(np.maximum(lo - Cm.T @ x, 0.0)))


def errors(xs, problems, matrices, reference):
  """Worst footstep error (m), cost relative and absolute error, violation (m) over xs."""
  foot, cost, absolute, viol = 0.0, 0.0, 0.0, 0.0
  for x, p, mat, ref in zip(xs, problems, matrices, reference):
    f, j, v = evaluate(x, p, mat)
    foot = max(foot, float(np.linalg.norm(f - ref["footstep"])))
    cost = max(cost, abs(j - ref["cost"]) / max(ref["cost"], COST_FLOOR))
    absolute = max(absolute, abs(j - ref["cost"]))
    viol = max(viol, v)
  return foot, cost, absolute, viol


# --- timing --------------------------------------------------------------------

def time_call(fn, *args, budget_s=2.0, max_repeats=20):
  """Median seconds per call of a compiled fn (compile and a warm-up excluded)."""
  t0 = time.perf_counter()
  jax.block_until_ready(fn(*args))     # compile
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  jax.block_until_ready(fn(*args))     # warm-up
  first = time.perf_counter() - t0
  repeats = int(np.clip(budget_s / max(first, 1e-9), 3, max_repeats))
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t0)
  return statistics.median(times), compile_s, repeats


def time_loop(fn, items, repeats=5):
  """Median over repeats of the mean seconds per item of fn(item)."""
  times = []
  for _ in range(repeats + 1):          # the first pass is a warm-up
    t0 = time.perf_counter()
    for item in items:
      fn(item)
    times.append((time.perf_counter() - t0) / len(items))
  return statistics.median(times[1:])


def time_single(fn, arg, calls=2000):
  """Median seconds of one blocking call fn(arg), over `calls` calls after a warm-up."""
  for _ in range(100):
    jax.block_until_ready(fn(arg))
  times = []
  for _ in range(calls):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(arg))
    times.append(time.perf_counter() - t0)
  return statistics.median(times)


# --- problems ------------------------------------------------------------------

def stack_problem(problems, dtype):
  fields = {k: np.stack([p[k] for p in problems]) for k in problems[0]}
  return step.StepProblem(**{k: jnp.asarray(v, dtype) for k, v in fields.items()})


def stack_qpax(matrices, dtype):
  """qpax's (Q, q, A, b, G, h) for min ½xᵀQx + qᵀx, Ax = b, Gx ≤ h (no equalities)."""
  n = len(matrices)
  Q = np.stack([m[0] for m in matrices])
  q = -np.stack([m[1] for m in matrices])
  G = -np.stack([m[2].T for m in matrices])
  h = -np.stack([m[3] for m in matrices])
  A, b = np.zeros((n, 0, 6)), np.zeros((n, 0))
  return tuple(jnp.asarray(x, dtype) for x in (Q, q, A, b, G, h))


def plan_x(plan):
  """dcmjax plans as quadprog's x = (cop, cmp0, cmpf), float64 numpy."""
  return np.concatenate([np.asarray(plan.cop, np.float64), np.asarray(plan.cmp0, np.float64),
                         np.asarray(plan.cmpf, np.float64)], axis=-1)


def timing_table(batch, n_ref, corners, seed, compile_notes):
  """Rows (solver, dtype, batch, s per QP, worst footstep error m, worst T error s,
  worst F rel. error) for the QP with the swing time a variable, its fixed-time solve at
  T₀ and the quadprog sweep."""
  rng = np.random.default_rng(seed + 1)
  problems = [random_timing_problem(rng, corners) for _ in range(batch)]
  n_ref = min(n_ref, batch)
  log(f"timing the quadprog sweep on {n_ref} problems")
  t0 = time.perf_counter()
  refs = [solve_quadprog_timing(**p) for p in problems[:n_ref]]
  sweep_s = (time.perf_counter() - t0) / n_ref
  rows = [("quadprog sweep + Brent (tests/reference.py)", "float64", n_ref, sweep_s, 0.0, 0.0,
           0.0)]
  solve = jax.jit(jax.vmap(step.solve))
  fixed_fields = [k for k in problems[0] if k not in ("swing_time_min", "swing_time_max",
                                                      "timing_weight")]
  for dtype in (jnp.float32, jnp.float64):
    name = jnp.dtype(dtype).name
    pb = stack_problem(problems, dtype)
    fixed = stack_problem([{k: p[k] for k in fixed_fields} for p in problems], dtype)
    for label, arg in (("dcmjax jit(vmap), swing time a variable", pb),
                       ("dcmjax jit(vmap), fixed at T₀ (the same problems)", fixed)):
      log(f"timing {label} {name} batch {batch}")
      sec, comp, reps = time_call(solve, arg)
      compile_notes.append(f"{label} {name} batch {batch}: compile+first {comp:.2f} s, "
                           f"{reps} repeats")
      if arg is fixed:
        rows.append((label, name, batch, sec / batch, float("nan"), float("nan"),
                     float("nan")))
        continue
      plan = solve(arg)
      foot = np.asarray(plan.footstep, np.float64)[:n_ref]
      t = np.asarray(plan.swing_time, np.float64)[:n_ref]
      cost = np.asarray(plan.cost, np.float64)[:n_ref]
      ref_cost = np.array([r["cost"] for r in refs])
      rows.append((label, name, batch, sec / batch,
                   float(np.max(np.linalg.norm(foot - [r["footstep"] for r in refs], axis=1))),
                   float(np.max(np.abs(t - [r["swing_time"] for r in refs]))),
                   float(np.max(np.abs(cost - ref_cost) / np.maximum(ref_cost, COST_FLOOR)))))
  return rows


def source_version():
  """The git commit, and the sha256 of dcmjax/step.py as imported (with a dirty flag)."""
  path = os.path.abspath(step.__file__)
  with open(path, "rb") as f:
    digest = hashlib.sha256(f.read()).hexdigest()[:12]
  root = os.path.dirname(os.path.dirname(path))
  try:
    commit = subprocess.run(["git", "-C", root, "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True, check=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", root, "diff", "--quiet", "HEAD", "--", path],
                           capture_output=True).returncode != 0
  except (OSError, subprocess.CalledProcessError):
    commit, dirty = "unknown", False
  return digest, f"{commit}{' + uncommitted changes' if dirty else ''}"


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--corners", type=int, default=4, help="corners of the stance polygon")
  parser.add_argument("--batches", type=lambda s: int(float(s)), nargs="+",
                      default=[1, 100, 10_000, 100_000])
  parser.add_argument("--ref", type=int, default=2000, help="problems in the reference set")
  parser.add_argument("--iterations", type=int, default=None,
                      help="static iterations of step.solve (default: its own)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--quick", action="store_true", help="batches 1 and 100 only")
  parser.add_argument("--no-qpax", action="store_true")
  parser.add_argument("--no-async-dispatch", action="store_true",
                      help="jax_cpu_enable_async_dispatch=False: lower latency for small calls")
  parser.add_argument("--timing", type=lambda s: int(float(s)), default=0, metavar="B",
                      help="also time the QP with the swing time a variable at batch B")
  parser.add_argument("--timing-ref", type=int, default=200,
                      help="problems checked against the quadprog sweep (default 200)")
  args = parser.parse_args()
  if args.no_async_dispatch:
    jax.config.update("jax_cpu_enable_async_dispatch", False)
  batches = [1, 100] if args.quick else sorted(args.batches)
  n_ref = min(args.ref, max(batches)) if args.quick else args.ref

  started = datetime.datetime.now().astimezone()
  print(f"date: {started.isoformat(timespec='seconds')}")
  print(f"machine: {machine()}")
  print(f"command: {' '.join([os.path.basename(sys.executable)] + sys.argv)}")
  digest, commit = source_version()
  print(f"dcmjax/step.py: sha256 {digest} (commit {commit})")

  rng = np.random.default_rng(args.seed)
  n_all = max(max(batches), n_ref)
  log(f"generating {n_all} problems with {args.corners} corners")
  problems = [random_problem(rng, args.corners) for _ in range(n_all)]
  ref_problems = problems[:n_ref]
  ref_mats = [quadprog_matrices(**p) for p in ref_problems]
  reference = [solve_quadprog(**p) for p in ref_problems]

  rows = []   # (solver, dtype, batch, seconds per QP, (foot, cost, viol) or None)

  # quadprog, once per problem, float64.
  log("timing quadprog")
  build_s = time_loop(lambda p: quadprog_matrices(**p), ref_problems)
  solve_s = time_loop(quadprog_solve, ref_mats)
  both_s = time_loop(lambda p: quadprog_solve(quadprog_matrices(**p)), ref_problems)
  qp_x = [quadprog_solve(m) for m in ref_mats]
  qp_err = errors(qp_x, ref_problems, ref_mats, reference)
  rows.append(("quadprog (build + solve)", "float64", n_ref, both_s, qp_err))
  rows.append(("quadprog (solve only)", "float64", n_ref, solve_s, qp_err))
  log(f"  build {build_s * 1e6:.1f} µs, solve {solve_s * 1e6:.1f} µs, "
      f"both {both_s * 1e6:.1f} µs per QP")

  solve = step.solve if args.iterations is None else functools.partial(
      step.solve, iterations=args.iterations)
  batched = [("dcmjax jit(vmap)", jax.jit(jax.vmap(solve)))]
  if jax.default_backend() == "cpu" and cpu.FLAGS[0] in os.environ.get("XLA_FLAGS", ""):
    batched.append(("dcmjax jit(vmap), XLA's default kernel generator", jax.jit(
        jax.vmap(solve), compiler_options={"xla_cpu_use_fusion_emitters": True})))
  single = jax.jit(solve)
  single_all = jax.jit(functools.partial(solve, boundary="all"))
  compile_notes = []

  for dtype in (jnp.float32, jnp.float64):
    name = jnp.dtype(dtype).name
    # One unvmapped jitted solve.
    one = stack_problem(problems[:1], dtype)
    one = jax.tree.map(lambda x: x[0], one)
    for boundary, fn in (("walk", single), ("all", single_all)):
      log(f"timing dcmjax single {name}, boundary={boundary}")
      t0 = time.perf_counter()
      plan = jax.block_until_ready(fn(one))
      compile_notes.append(f"dcmjax jit single {name} boundary={boundary}: first call "
                           f"{time.perf_counter() - t0:.2f} s")
      assert plan.cop.dtype == dtype, plan.cop.dtype
      lat = time_single(fn, one)
      err = errors(plan_x(plan)[None], problems[:1], ref_mats[:1], reference[:1])
      rows.append((f"dcmjax jit (single, unvmapped, boundary={boundary})", name, 1, lat, err))

    for batch in batches:
      pb = stack_problem(problems[:batch], dtype)
      for solver, fn in batched:
        log(f"timing {solver} {name} batch {batch}")
        sec, comp, reps = time_call(fn, pb)
        compile_notes.append(f"{solver} {name} batch {batch}: compile+first {comp:.2f} s, "
                             f"{reps} repeats")
        plan = fn(pb)
        assert plan.cop.dtype == dtype, plan.cop.dtype
        k = min(batch, n_ref)
        x = plan_x(plan)[:k]
        err = errors(x, problems[:k], ref_mats[:k], reference[:k])
        unconverged = int(batch - np.sum(np.asarray(plan.converged)))
        if unconverged:
          compile_notes.append(f"{solver} {name} batch {batch}: {unconverged} not converged "
                               "(gap above tolerance)")
        rows.append((solver, name, batch, sec / batch, err))

  if not args.no_qpax:
    try:
      import qpax
      qpax_batched = jax.jit(jax.vmap(qpax.solve_qp))
      for dtype in (jnp.float32, jnp.float64):
        name = jnp.dtype(dtype).name
        for batch in batches:
          mats = ref_mats[:batch] if batch <= n_ref else \
              ref_mats + [quadprog_matrices(**p) for p in problems[n_ref:batch]]
          data = stack_qpax(mats, dtype)
          log(f"timing qpax vmap {name} batch {batch}")
          sec, comp, reps = time_call(qpax_batched, *data)
          compile_notes.append(f"qpax vmap {name} batch {batch}: compile+first {comp:.2f} s, "
                               f"{reps} repeats")
          out = qpax_batched(*data)
          x, converged = np.asarray(out[0], np.float64), np.asarray(out[4])
          k = min(batch, n_ref)
          err = errors(x[:k], problems[:k], ref_mats[:k], reference[:k])
          if np.any(converged != 1):
            compile_notes.append(f"qpax vmap {name} batch {batch}: "
                                 f"{int(np.sum(converged != 1))} not converged")
          rows.append(("qpax jit(vmap) (matrices prebuilt)", name, batch, sec / batch, err))
    except Exception as exc:  # noqa: BLE001 — report and skip, whatever the cause
      print(f"qpax skipped: {type(exc).__name__}: {exc}")

  print()
  print("| solver | dtype | batch | µs/QP | QPs/s | speed-up vs quadprog (build + solve) "
        "| speed-up vs quadprog (solve only) | worst footstep error (m) "
        "| worst cost rel. error | worst cost abs. error | worst violation (m) |")
  print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
  for solver, name, batch, sec, (foot, cost, absolute, viol) in rows:
    print(f"| {solver} | {name} | {batch:,} | {sec * 1e6:.3g} | {1 / sec:,.0f} "
          f"| {both_s / sec:.3g}× | {solve_s / sec:.3g}× | {foot:.2e} | {cost:.2e} "
          f"| {absolute:.2e} | {viol:.2e} |")
  print()
  print(f"Errors against float64 quadprog (tests/reference.py) on the first "
        f"min(batch, {n_ref}) problems; footstep error is the Euclidean norm, cost rel. error "
        f"|J(x) − J*| / max(J*, {COST_FLOOR:g}) with J(x) evaluated in float64 at the "
        f"solver's (cop, cmp0, cmpf); violation is the worst constraint violation of that "
        f"point; worst cost abs. error is max |J(x) − J*|. quadprog rows: one call per problem "
        f"in a Python loop over {n_ref} problems, matrix building alone "
        f"{build_s * 1e6:.3g} µs/QP. qpax runs with its defaults (backend 'e', solver_tol "
        f"1e-5, max_iter 30) on matrices built beforehand. "
        f"{sum(r['cost'] < COST_FLOOR for r in reference)} of {n_ref} reference costs "
        f"are below the floor.")
  if args.timing:
    print()
    print("The swing time a variable (`swing_time_min`, `swing_time_max`, `timing_weight`; "
          "tests/reference.py's random_timing_problem):")
    print()
    print("| solver | dtype | batch | µs/QP | QPs/s | worst footstep error (m) | worst T error (s) "
          "| worst F rel. error |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for solver, name, batch, sec, foot, terr, ferr in timing_table(
        args.timing, args.timing_ref, args.corners, args.seed, compile_notes):
      show = lambda x: "—" if np.isnan(x) else f"{x:.2e}"
      print(f"| {solver} | {name} | {batch:,} | {sec * 1e6:.3g} | {1 / sec:,.0f} | {show(foot)} "
            f"| {show(terr)} | {show(ferr)} |")
    print()
    print("Errors against the quadprog sweep on its problems; the footstep and T where the "
          "least of F(T) is flat are not unique, so the worst errors there measure flatness, "
          "not the solver (tests/test_step_timing.py checks them where the least is sharp).")
  print()
  for note in compile_notes:
    print(f"- {note}")
  if source_version()[0] != digest:
    print("- WARNING: dcmjax/step.py changed on disk during the run (timed: the version above)")
  print(f"\ntotal wall time {(datetime.datetime.now().astimezone() - started).total_seconds():.0f} s")


if __name__ == "__main__":
  main()
