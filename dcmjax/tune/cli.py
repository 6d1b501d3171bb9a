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
    lines.append(f"  {check_result['model']} ({check_result['horizon_s']:g} s): {name}: "
                 f"capture area {100 * r['capture_area']:.0f} %, RMS DCM error "
                 f"{100 * r['rms_dcm_error_m']:.2f} cm, falls {r['falls']} of {r['scenarios']}")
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
  result = run(args.model, args.out, args.steps, args.seed, baselines=args.baselines,
               evaluations=args.evaluations, progress=not args.quiet,
               check_on=tuple(args.check_on or ()))
  paper, tuned = result["heldout"]["paper"], result["heldout"]["tuned"]
  print(f"tune {result['model']}: training loss {result['train_initial']:.4g} -> "
        f"{result['train_final']:.4g}, held out {result['heldout_initial']:.4g} -> "
        f"{result['heldout_final']:.4g} ({result['rollouts']} rollouts, "
        f"{result['wall_s']:.1f} s); held-out RMS DCM error {100 * paper['rms_dcm_error_m']:.2f} "
        f"-> {100 * tuned['rms_dcm_error_m']:.2f} cm, falls {paper['falls']} -> "
        f"{tuned['falls']} of {paper['scenarios']}; wrote {args.out}/gains.json, result.json, "
        f"loss.png" + (", compare.png" if args.baselines else ""))
  print("\n".join(_check_line(r, ("paper", "tuned")) for r in result["check"].values()))


def add_parser(subparsers):
  """Registers the `tune` subcommand on an argparse subparsers object; returns its parser."""
  p = subparsers.add_parser(
      "tune", help="tune the gains by gradient descent through batched rollouts",
      description="Tunes the PI gains, the DOB (gain, cutoff, smoothed deadband), the step "
      "QP's weights Q, R, C and the trigger margin by gradient descent (Adam in log space) "
      "on a differentiable push-recovery loss over seeded pushes; writes DIR/gains.json "
      "(read by --gains), DIR/result.json (training and held-out losses; on the true "
      "closed loop, the capture-map area, held-out RMS DCM error and falls against the "
      "paper's gains) and loss curves. With --check GAINS, tunes nothing: checks a "
      "gains.json beside the paper's gains and writes DIR/check.json.")
  p.add_argument("--model", default="lip", choices=tuple(DEFAULTS),
                 help="plant: lip, the reduced-order model (default); humanoid, the MJX "
                 "humanoid (short horizons on its differentiable configuration)")
  p.add_argument("--out", default="tune", help="output folder (default ./tune)")
  p.add_argument("--steps", type=int, default=20, help="gradient steps (default 20)")
  p.add_argument("--seed", type=int, default=0, help="seed of the training and held-out "
                 "pushes (default 0)")
  p.add_argument("--baselines", action="store_true", help="also run CMA-ES and random search "
                 "on the same rollout budget and plot DIR/compare.png")
  p.add_argument("--evaluations", type=inputs.positive_int,
                 help="loss evaluations of each baseline (default: as many as the gradient "
                 "method made)")
  p.add_argument("--check-on", action="append", choices=tuple(DEFAULTS), metavar="{lip,humanoid}",
                 help="also check on this plant's true closed loop (repeatable), e.g. gains "
                 "tuned on lip checked on the humanoid")
  p.add_argument("--check", metavar="GAINS", help="tune nothing: check this gains.json (and "
                 "the paper's gains) on --model's plant and those of --check-on")
  p.add_argument("--quiet", action="store_true", help="no progress bar")
  p.set_defaults(func=_handler)
  return p
