"""The `dcmjax` command line."""

import argparse
import sys

from dcmjax import cpu, inputs


def _enable_compilation_cache():
  """JAX's persistent compilation cache in DCMJAX_JAX_CACHE (default ~/.cache/dcmjax/jax),
  so that a rerun skips compiling; DCMJAX_JAX_CACHE set but empty turns it off."""
  import os

  import jax
  folder = os.environ.get("DCMJAX_JAX_CACHE", os.path.expanduser("~/.cache/dcmjax/jax"))
  if folder:
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def _plan_step(args):
  from dcmjax import plan_step
  overrides = {k: getattr(args, k) for k in ("xi0", "Q", "R", "C", "stance", "cmp_offset_max",
                                             "step_min", "step_max", "swing", "foot_length",
                                             "foot_width")}
  config = inputs.load_config(plan_step.PlanConfig, args.config, overrides)
  if args.out:
    inputs.check_output(args.out, folder=True)
  plan_step.run(config, args.out)


def _capture(args):
  from dcmjax import capture
  overrides = {"model": args.model, "space": args.space, "directions": args.directions,
               "magnitude": args.magnitude, "push_unit": args.push_unit, "offset": args.offset,
               "duration": args.duration,
               "onset": args.onset, "horizon": args.horizon, "dt": args.dt,
               "max_steps": args.max_steps, "chunk": args.chunk, "backend": args.backend,
               "adapt_timing": args.adapt_timing}
  config = inputs.load_config(capture.CaptureConfig, args.config, overrides)
  other = {"push": ("--offset",), "dcm": ("--magnitude", "--push-unit", "--duration", "--onset")}
  for flag in other.get(config.space, ()):
    if getattr(args, flag[2:].replace("-", "_")) is not None:
      raise ValueError(f"{flag}: not swept in {config.space} space (--space "
                       f"{'dcm' if config.space == 'push' else 'push'} sweeps it)")
  out = capture.check_out(args.out)
  if args.gains is not None:
    from dcmjax import config as config_lib
    config = config_lib.with_gains(config, args.gains)
  if args.distributed:
    import jax
    jax.distributed.initialize()
  result = capture.run(config, args.out, progress=not args.quiet)
  rate = float(result["recovered"].mean())
  print(f"{config.space} space, {result['recovered'].size} rollouts: {100 * rate:.1f}% recovered; "
        f"wrote {out} and {out[:-4]}.png")


def _compare(args):
  from dcmjax import capture
  inputs.check_figure(args.out)
  capture.compare(args.maps, args.out)
  print(f"wrote {args.out}")


def _experiment(args):
  from dcmjax import experiment
  inputs.check_output(args.out, folder=True)
  if args.video is not None:
    inputs.check_video(args.video)
  experiment.run(args.name, args.out, args.video, args.gains)


class _Parser(argparse.ArgumentParser):
  """Errors in one line, `prog: error: message` (no usage; --help gives it)."""

  def error(self, message):
    self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser():
  number = inputs.finite_float
  parser = _Parser(
      prog="dcmjax", description="DCM push recovery (PI law, DOB, reactive-step QP) in JAX.")
  sub = parser.add_subparsers(dest="command", required=True)
  p = sub.add_parser("plan-step", help="the paper's reactive-step planning example (Fig. 8)",
                     description="Solves one reactive-step QP (Eq. 11-14) with the paper's "
                     "values as defaults, prints the plan and writes plan.json and a "
                     "Fig. 8-style plan.png.")
  p.add_argument("--xi0", type=number, nargs=3, metavar=("X", "Y", "Z"),
                 help="initial DCM, m (default 0.15 0 0.94); Z sets omega")
  for name in ("Q", "R", "C"):
    p.add_argument(f"--{name}", type=number, nargs=2, metavar=("X", "Y"),
                   help=f"Eq. 12 weight {name}")
  p.add_argument("--stance", type=number, nargs=2, metavar=("X", "Y"), help="stance-foot centre, m")
  p.add_argument("--cmp-offset-max", type=number, nargs=2, metavar=("X", "Y"),
                 help="bound on |CMP - CoP| per axis, m")
  p.add_argument("--step-min", type=number, nargs=2, metavar=("X", "Y"),
                 help="lower bound on footstep - stance, m")
  p.add_argument("--step-max", type=number, nargs=2, metavar=("X", "Y"),
                 help="upper bound on footstep - stance, m")
  p.add_argument("--swing", type=number, help="swing duration, s (default 0.5)")
  p.add_argument("--foot-length", type=number, help="foot length along x, m (default 0.2)")
  p.add_argument("--foot-width", type=number, help="foot width, m (default 0.1)")
  p.add_argument("--config", help="JSON file overriding any PlanConfig key by name")
  p.add_argument("--out", default="plan-step", help="output folder (default ./plan-step)")
  p.set_defaults(func=_plan_step)

  p = sub.add_parser("capture", help="a capture-region map (which pushes are survived)",
                     description="Sweeps push direction x magnitude (push space) or initial "
                     "DCM direction x offset (dcm space) through batched closed-loop rollouts; "
                     "writes an .npz map and a polar PNG. Resumable: rerun the same command "
                     "after an interruption.")
  p.add_argument("--model", help="plant: lip (default, the reduced-order model) or humanoid "
                 "(the MJX thor_lite; push space)")
  p.add_argument("--space", choices=("push", "dcm"), help="sweep space (default push)")
  p.add_argument("--directions", type=int, help="number of directions over 360 deg (default 72)")
  p.add_argument("--magnitude", type=number, nargs=3, metavar=("MIN", "MAX", "N"),
                 help="push magnitudes, in --push-unit (default 0 400 41 N)")
  p.add_argument("--push-unit", choices=("N", "N*s", "m/s"),
                 help="the magnitudes' unit: N (force, the default), N*s (the push's "
                 "impulse) or m/s (the CoM's velocity change, impulse / mass)")
  p.add_argument("--offset", type=number, nargs=3, metavar=("MIN", "MAX", "N"),
                 help="initial DCM offsets, m (dcm space; default 0 0.4 41)")
  p.add_argument("--duration", type=number, nargs="+", help="push durations, s (default 0.25)")
  p.add_argument("--onset", type=number, nargs="+", help="push onsets, s (default 0.1)")
  p.add_argument("--horizon", type=number, help="rollout length, s (default 5)")
  p.add_argument("--dt", type=number, help="control period, s (default 0.005)")
  p.add_argument("--max-steps", type=int, help="steps a rollout may take (default 2)")
  p.add_argument("--adapt-timing", action="store_const", const=True,
                 help="replan during each swing with the swing time left a variable too, so "
                 "a swing may shorten (config keys adapt_timing, timing_weight, swing_left_min)")
  p.add_argument("--chunk", type=int, help="scenarios per chunk (default: from memory)")
  p.add_argument("--backend", choices=("jax", "warp"),
                 help="the humanoid's physics: jax (MJX-JAX) or warp (MJX-Warp, needs "
                 "warp-lang); default: warp on a GPU where warp-lang is installed (the faster there), "
                 "else jax")
  p.add_argument("--gains", metavar="FILE", help="a gains.json from `dcmjax tune`: its values "
                 "replace the gains, dob, Q, R, C and trigger_margin keys")
  p.add_argument("--config", help="JSON file overriding any CaptureConfig key by name")
  p.add_argument("--out", default="capture.npz", help="output .npz (default ./capture.npz)")
  p.add_argument("--quiet", action="store_true", help="no progress bar")
  p.add_argument("--distributed", action="store_true",
                 help="one of several hosts (jax.distributed.initialize()); each runs its "
                 "share of the chunks into the same, shared --out folder")
  p.set_defaults(func=_capture)

  p = sub.add_parser("compare", help="capture maps over the same grid, side by side",
                     description="Draws capture maps (.npz from `dcmjax capture`) over the "
                     "same pushes side by side in one PNG, e.g. the humanoid beside the "
                     "reduced-order model.")
  p.add_argument("maps", nargs="+", help="capture .npz files")
  p.add_argument("--out", default="compare.png", help="output PNG (default ./compare.png)")
  p.set_defaults(func=_compare)

  from dcmjax import experiment, protocol, simulate, tune
  simulate.add_parser(sub)
  tune.add_parser(sub)
  protocol.add_parser(sub)

  p = sub.add_parser("experiment", help="the paper's experiments on the MJX humanoid",
                     description="Runs one of the paper's experiments on the MJX humanoid and "
                     "writes DIR/summary.json and figures. dob: standing under pelvis pushes "
                     "up to 75 N, with and without the DOB (Fig. 6, 7); step-forward: 140 N "
                     "forward for 0.25 s, recovered by a reactive step (Fig. 9, 10); "
                     "step-diagonal: 120 N forward + 110 N left (Fig. 11, 12).")
  p.add_argument("name", choices=experiment.EXPERIMENTS, help="dob, step-forward or step-diagonal")
  p.add_argument("--out", default="experiment", help="output folder (default ./experiment)")
  p.add_argument("--video", metavar="FILE", help="step experiments: also render the rollout "
                 "to FILE (.gif; .mp4 needs ffmpeg)")
  p.add_argument("--gains", metavar="FILE", help="a gains.json from `dcmjax tune` to run with "
                 "instead of the paper's gains")
  p.set_defaults(func=_experiment)
  return parser


def main(argv=None):
  """Runs a subcommand; returns the exit status: 0, 2 for bad input or a missing optional
  extra (one line on stderr), 130 for Ctrl-C (one line, saying how to resume where the
  work can be)."""
  try:
    args = build_parser().parse_args(argv)
  except SystemExit as e:  # --help, or argparse's one-line error
    return e.code
  cpu.configure()
  _enable_compilation_cache()
  try:
    args.func(args)
  except (ValueError, ImportError) as e:  # bad input, or an optional extra not installed
    print(f"dcmjax {args.command}: error: {e}", file=sys.stderr)
    return 2
  except KeyboardInterrupt as e:
    print(f"dcmjax {args.command}: {str(e) or 'interrupted'}", file=sys.stderr)
    return 130
  return 0


if __name__ == "__main__":
  sys.exit(main())
