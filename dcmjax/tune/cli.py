"""The `dcmjax tune` subcommand."""

import json
import os

from dcmjax import inputs
from dcmjax.tune.check import check_gains_file
from dcmjax.tune.problem import DEFAULTS
from dcmjax.tune.run import run

def _check_line(check_result: dict, names) -> str:
  """One line per candidate of a `check` result."""
  lines = []
  for name in names:
    r = check_result[name]
    lines.append(f"  {check_result['model']} held-out map ({r['pushes']} pushes, "
                 f"{check_result['horizon_s']:g} s): {name}: recovered "
                 f"{100 * r['recovered']:.1f} %, RMS DCM error "
                 f"{100 * r['rms_dcm_error_m']:.2f} cm, falls {r['falls']}")
  return "\n".join(lines)


def _handler(args):
  if args.evaluations is not None and not args.baselines:
    raise ValueError("--evaluations: sets the baselines' budget; add --baselines to run them")
  if args.check and args.baselines:
    raise ValueError("--baselines: --check tunes nothing, so there is nothing to compare them to")
  inputs.check_output(args.out, folder=True)
  if args.check:
    os.makedirs(args.out, exist_ok=True)
    plants = (args.model,) + tuple(m for m in args.check_on or () if m != args.model)
    result = {m: check_gains_file(args.check, m) for m in plants}
    path = os.path.join(args.out, "check.json")
    with open(path, "w") as f:
      json.dump(result, f, indent=1, allow_nan=False)
    print(f"check {args.check}:\n" + "\n".join(_check_line(r, ("paper", "gains"))
                                                for r in result.values()) + f"\nwrote {path}")
    return
  options = {} if args.evaluations is None else {"evaluations": args.evaluations}
  result = run(args.model, args.out, args.steps, args.seed, baselines=args.baselines,
               progress=not args.quiet, check_on=tuple(args.check_on or ()), **options)
  paper, tuned = result["heldout_map"]["paper"], result["heldout_map"]["tuned"]
  print(f"tune {result['model']}: training loss {result['train_initial']:.4g} -> "
        f"{result['train_final']:.4g}, held out {result['heldout_initial']:.4g} -> "
        f"{result['heldout_final']:.4g} ({result['rollouts']} rollouts, "
        f"{result['wall_s']:.1f} s); held-out map recovered {100 * paper['recovered']:.1f} -> "
        f"{100 * tuned['recovered']:.1f} %, RMS DCM error {100 * paper['rms_dcm_error_m']:.2f} "
        f"-> {100 * tuned['rms_dcm_error_m']:.2f} cm, falls {paper['falls']} -> "
        f"{tuned['falls']}; wrote {args.out}/gains.json, result.json, loss.png"
        + (", compare.png" if args.baselines else ""))
  print("\n".join(_check_line(r, ("paper", "tuned")) for r in result["check"].values()))
  if args.baselines:
    c = result["comparison"]
    fmt = lambda xs: "[" + ", ".join("never" if x is None else str(x) for x in xs) + "]"
    print(f"  rollouts to CMA-ES's best held-out loss, seeds {c['seeds']}: gradient "
          f"{fmt(c['gradient_rollouts_to_target'])}, CMA-ES {fmt(c['cmaes_rollouts_to_target'])}, "
          f"random {fmt(c['random_rollouts_to_target'])}; median gradient/CMA-ES "
          + ("never" if c["median_ratio"] is None else f"{c['median_ratio']:.2f}"))


def add_parser(subparsers):
  """Registers the `tune` subcommand on an argparse subparsers object; returns its parser."""
  p = subparsers.add_parser(
      "tune", help="tune the gains by gradient descent through batched rollouts",
      description="Tunes the PI gains, the DOB (gain, cutoff, smoothed deadband), the step "
      "QP's weights Q, R, C and the trigger margin by gradient descent (Adam in log space) "
      "on a differentiable push-recovery loss over seeded pushes, its main term a capture "
      "margin; writes DIR/gains.json (read by --gains), DIR/result.json (training and "
      "held-out losses; on a held-out capture map of the true closed loop, the share "
      "recovered, the RMS DCM error and the falls against the paper's gains) and loss "
      "curves. With --check GAINS, tunes nothing: checks a "
      "gains.json beside the paper's gains and writes DIR/check.json.")
  p.add_argument("--model", default="lip", choices=tuple(DEFAULTS),
                 help="plant: lip, the reduced-order model (default); humanoid, the MJX "
                 "humanoid (short horizons on its differentiable configuration)")
  p.add_argument("--out", default="tune", help="output folder (default ./tune)")
  p.add_argument("--steps", type=int, default=20, help="gradient steps (default 20)")
  p.add_argument("--seed", type=int, default=0, help="seed of the training and held-out "
                 "pushes (default 0)")
  p.add_argument("--baselines", action="store_true", help="also compare the gradient method "
                 "with CMA-ES (evosax: pip install 'dcmjax[baselines]') and random search on "
                 "an equal rollout budget, 3 seeds each, and plot DIR/compare.png")
  p.add_argument("--evaluations", type=inputs.positive_int,
                 help="with --baselines: loss evaluations of each method per seed (default "
                 "150)")
  p.add_argument("--check-on", action="append", choices=tuple(DEFAULTS), metavar="{lip,humanoid}",
                 help="also check on this plant's true closed loop (repeatable), e.g. gains "
                 "tuned on lip checked on the humanoid")
  p.add_argument("--check", metavar="GAINS", help="tune nothing: check this gains.json (and "
                 "the paper's gains) on --model's plant and those of --check-on")
  p.add_argument("--quiet", action="store_true", help="no progress bar")
  p.set_defaults(func=_handler)
  return p
