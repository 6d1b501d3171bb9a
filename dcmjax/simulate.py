"""One closed-loop push-recovery scenario (paper Sec. V-B.2, Fig. 10 and 12).

`run(config, out_dir)` rolls a plant (`envs.make`: the reduced-order model by
default) under the controller (`dcmjax.controller`) from quiet double stance through a push
schedule, prints a summary and writes `simulate.json` (config, outcome, time
series), `simulate.png` (x and y against time and a top view, as Fig. 10/12)
and `dob.png` (the DOB estimate against the applied force).

Time series (`simulate.json` "series"), one row per control step k, t_k its
end: com, com_vel, xi (the DCM estimate ξ = x + ẋ/ω), feet and contact at
t_k; xi_ref, vrp (commanded), cop, cmp (realised), push (applied) and
disturbance (the DOB's low-passed l̇ − l̇_a, before the deadband) and ldot
(the measured momentum rate, N) and realised_rate (the momentum rate the
plant's actuation was to give, N) over [t_k − dt, t_k); support (the support
polygon), configuration (the plant's generalised positions: the humanoid's
qpos, the point mass's CoM) and fell at t_k (`dcmjax.loop.Record`).
Non-finite outcome values (fall_time, time_to_rest when there is none) are
written as null.
"""

import dataclasses
import json
import math
import os

import numpy as np

from dcmjax.config import ControllerConfig

PAPER_PUSHES = ((120.0, 0.0, 0.1, 0.25), (110.0, 90.0, 0.1, 0.25))
PUSH_SLOTS = 4  # a scenario's pushes are padded to this many


@dataclasses.dataclass
class SimulateConfig(ControllerConfig):
  """Fig. 12's push (120 N forward + 110 N to the left, 0.25 s) unless marked as ours; the
  controller's keys are `config.ControllerConfig`'s."""
  VARIABLE_LENGTH = ("pushes",)  # (not a field) keys of any length for the config loader
  model: str = "lip"           # a plant of `envs.make`: "lip" (reduced-order) or "humanoid"
  # (magnitude N, direction deg (0 = +x forward, 90 = +y left), onset s, duration s) per push
  pushes: tuple = dataclasses.field(default_factory=lambda: PAPER_PUSHES)
  horizon: float = 5.0        # s (ours)
  dt: float | None = None     # s, control period; None: the plant's (0.005 on the
                              #   reduced-order model, the model's 0.008 on the humanoid)
  ldot_noise: float | None = None  # N, std of the l̇ measurement noise (ours); None: the
                                   #   plant's (none)
  cmp_offset_max: tuple[float, float] | None = None  # m, the CMP box per axis (|CMP − CoP|);
                                                     #   None: the plant's
  seed: int = 0               # PRNG seed of the noise (ours)
  stance_width: float = 0.152  # m, distance between the foot centres


def _number(name, value, positive=False, nonnegative=False):
  """value as a finite float; ValueError naming `name` otherwise."""
  if isinstance(value, bool):
    raise ValueError(f"{name}: expected a number, got {value!r}")
  try:
    x = float(value)
  except (TypeError, ValueError):
    raise ValueError(f"{name}: expected a number, got {value!r}") from None
  if not math.isfinite(x):
    raise ValueError(f"{name}: must be finite, got {value!r}")
  if positive and x <= 0:
    raise ValueError(f"{name}: must be > 0, got {value!r}")
  if nonnegative and x < 0:
    raise ValueError(f"{name}: must be ≥ 0, got {value!r}")
  return x


def _integer(name, value, minimum):
  if isinstance(value, bool) or not float(_number(name, value)).is_integer():
    raise ValueError(f"{name}: expected an integer, got {value!r}")
  if int(value) < minimum:
    raise ValueError(f"{name}: must be ≥ {minimum}, got {value!r}")
  return int(value)


def _pushes(value):
  """The pushes as an (P, 4) float array (magnitude N, direction deg, onset s, duration s)."""
  if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) == 0:
    raise ValueError(f"pushes: expected a list of [magnitude N, direction deg, onset s, "
                     f"duration s], got {value!r}")
  rows = []
  for i, row in enumerate(value):
    if isinstance(row, (str, bytes)) or not hasattr(row, "__len__") or len(row) != 4:
      raise ValueError(f"push {i + 1}: expected 4 numbers (magnitude N, direction deg, "
                       f"onset s, duration s), got {row!r}")
    mag, direction, onset, duration = (
        _number(f"push {i + 1} {name}", x) for name, x in
        zip(("magnitude", "direction", "onset", "duration"), row))
    if mag < 0:
      raise ValueError(f"push {i + 1} magnitude: must be ≥ 0 N (use the direction for the "
                       f"sign), got {mag}")
    if onset < 0:
      raise ValueError(f"push {i + 1} onset: must be ≥ 0 s, got {onset}")
    if duration <= 0:
      raise ValueError(f"push {i + 1} duration: must be > 0 s, got {duration}")
    rows.append((mag, direction, onset, duration))
  return np.array(rows, float)


def build(config: SimulateConfig):
  """Validated (plant, controller params, scenario, pushes (P, 4)); ValueError names a bad key."""
  import jax.numpy as jnp

  import envs
  from dcmjax import config as config_lib
  from dcmjax.types import quiet_stance
  from envs import push as push_lib

  pushes = _pushes(config.pushes)
  _number("horizon", config.horizon, positive=True)
  _integer("seed", config.seed, 0)
  width = _number("stance_width", config.stance_width, positive=True)
  options = {}
  if config.dt is not None:
    options["dt"] = _number("dt", config.dt, positive=True)
  if config.ldot_noise is not None:
    options["ldot_noise"] = _number("ldot_noise", config.ldot_noise, nonnegative=True)
  if config.cmp_offset_max is not None:
    options["cmp_offset_max"] = config.cmp_offset_max  # the plant checks it
  known = envs.default_config(config.model) if config.model in envs.NAMES else {}
  for key in options:
    if config.model in envs.NAMES and key not in known:
      raise ValueError(f"{key}: the {config.model} plant takes none (its {key} comes from "
                       f"its model); leave it out or null")
  params = config_lib.to_params(config)
  plant = envs.make(config.model, **options)
  dt = float(plant.robot.dt)
  if round(float(config.horizon) / dt) < 1:
    raise ValueError(f"horizon: {config.horizon} s is shorter than one control step "
                     f"(dt = {dt} s)")
  # At least `PUSH_SLOTS` pushes (the others of zero force), so that runs of up to that
  # many pushes share a compiled program.
  padded = np.concatenate([pushes, np.tile([[0.0, 0.0, 0.0, 1.0]],
                                           (max(0, PUSH_SLOTS - len(pushes)), 1))])
  schedule = push_lib.make_schedule(padded[:, 0], np.radians(padded[:, 1]), padded[:, 2],
                                    padded[:, 3])
  scenario = quiet_stance(schedule, stance_width=width, dtype=jnp.float32)
  return plant, params, scenario, pushes


def simulate(config: SimulateConfig, built=None):
  """Runs the scenario; returns (outcome, series): the Outcome's and the Record's fields,
  numpy. `built`: `build(config)`'s result, if made already."""
  import jax
  import jax.numpy as jnp

  from dcmjax import rollout

  plant, params, scenario, _ = build(config) if built is None else built
  batched = jax.tree.map(lambda x: jnp.asarray(x)[None], scenario)
  keys = jax.random.key(int(config.seed))[None]
  outcome, rec = rollout.rollout(plant, params, batched, float(config.horizon), keys=keys,
                                 max_steps=int(config.max_steps), record=True,
                                 replan=config.replan, adapt_timing=config.adapt_timing)
  outcome = {k: np.asarray(v)[0] for k, v in outcome._asdict().items()}
  series = {k: np.asarray(v)[0] for k, v in rec._asdict().items()}
  return outcome, series


def _finite_or_none(x):
  """x as (nested) lists with NaN and inf as None (strict JSON)."""
  x = np.asarray(x)
  if x.ndim > 0 and (x.dtype == bool or np.all(np.isfinite(x))):
    return x.tolist()
  if x.ndim == 0:
    value = x.item()
    return None if isinstance(value, float) and not math.isfinite(value) else value
  return [_finite_or_none(v) for v in x]


def steps_taken(outcome):
  """[(k, swing foot name, landing (2,), lift-off s, heel strike s)] of the steps taken."""
  names = ("right", "left")
  out = []
  for k in range(int(outcome["steps"])):
    foot = int(outcome["step_foot"][k])
    if foot < 0:
      continue
    out.append((k, names[foot], np.asarray(outcome["step_pos"][k], float),
                float(outcome["step_lift"][k]), float(outcome["step_time"][k])))
  return out


def summary(config, outcome, series, reasons) -> str:
  """One paragraph on the run."""
  pushes = _pushes(config.pushes)
  push_text = " + ".join(f"{m:g} N at {d:g}° from {o:g} s for {dur:g} s"
                         for m, d, o, dur in pushes)
  reason = reasons[int(outcome["reason"])]
  text = [f"{config.model} push recovery ({push_text}; horizon {float(config.horizon):g} s, "
          f"dt {float(config.dt):g} s, l-dot noise {float(config.ldot_noise):g} N):"]
  text.append("recovered" if bool(outcome["recovered"]) else f"NOT recovered ({reason})")
  if math.isfinite(float(outcome["fall_time"])):
    text[-1] += f" at t = {float(outcome['fall_time']):.3f} s"
  steps = steps_taken(outcome)
  fall = float(outcome["fall_time"])
  if steps:
    text.append(f"after {len(steps)} step(s): " + "; ".join(
        f"step {k + 1}, {foot} foot to [{p[0]:.3f}, {p[1]:.3f}] m (lift-off {lift:.3f} s, "
        f"heel strike {strike:.3f} s{', after the fall' if strike > fall else ''})"
        for k, foot, p, lift, strike in steps))
  else:
    text.append("without a step")
  rest = float(outcome["time_to_rest"])
  text.append(f"at rest from t = {rest:.3f} s" if math.isfinite(rest) else "not at rest")
  text.append(f"peak DCM error {float(outcome['peak_dcm_error']):.3f} m")
  peak = np.max(np.abs(series["disturbance"][:, :2]), axis=0)
  push_peak = np.max(np.abs(series["push"][:, :2]), axis=0)
  text.append(f"peak |DOB estimate| x {peak[0]:.0f} N, y {peak[1]:.0f} N "
              f"(applied: {push_peak[0]:.0f} N, {push_peak[1]:.0f} N)")
  return text[0] + " " + ", ".join(text[1:]) + "."


def run(config: SimulateConfig, out_dir: str | None, video: str | None = None):
  """Runs the scenario, prints a summary and writes simulate.json, simulate.png and dob.png;
  with `video` (the humanoid only) also that MP4 or GIF (`dcmjax.video.render`)."""
  from dcmjax import rollout

  built = build(config)
  plant, params, _, pushes = built
  if video is not None and plant.render_model is None:
    raise ValueError(f"--video: the {config.model} plant has no model to render (the "
                     f"humanoid has)")
  robot = plant.robot
  config = dataclasses.replace(config, dt=float(robot.dt),
                               ldot_noise=float(config.ldot_noise or 0.0))
  outcome, series = simulate(config, built)
  print(summary(config, outcome, series, rollout.REASONS))
  if out_dir:
    os.makedirs(out_dir, exist_ok=True)
    saved_config = dataclasses.asdict(config)
    saved_config["pushes"] = pushes.tolist()
    result = {k: _finite_or_none(v) for k, v in outcome.items()}
    result["reason_name"] = rollout.REASONS[int(outcome["reason"])]
    result["steps_taken"] = [
        {"foot": foot, "position": p.tolist(), "lift_off": lift, "heel_strike": strike}
        for _, foot, p, lift, strike in steps_taken(outcome)]
    data = {"config": saved_config, "omega": float(robot.omega), "outcome": result,
            "series": {k: _finite_or_none(v) for k, v in series.items()}}
    with open(os.path.join(out_dir, "simulate.json"), "w") as f:
      json.dump(data, f, allow_nan=False)
    _figure(config, outcome, series, np.asarray(robot.foot), rollout.REASONS,
            os.path.join(out_dir, "simulate.png"))
    _dob_figure(config, outcome, series, np.asarray(params.dob.deadband, float),
                os.path.join(out_dir, "dob.png"))
    print(f"wrote {out_dir}/simulate.json, {out_dir}/simulate.png and {out_dir}/dob.png")
  if video is not None:
    render_video(plant.render_model, series, float(robot.dt), video)
  return outcome, series


def render_video(model, series, dt, path):
  """The rollout (its `configuration` series, the qpos of `model`) as a video, the push
  drawn on the pelvis; stops at a fall."""
  from dcmjax import video as video_lib

  end = int(np.argmax(series["fell"])) + 1 if series["fell"].any() else len(series["t"])
  video_lib.render(model, series["configuration"][:end], path, dt=dt,
                   push=series["push"][:end])
  print(f"wrote {path}")


def _until_fall(series, outcome):
  """The rows up to a fall: from it on the plant's rows repeat its last observation (t stops)."""
  if not math.isfinite(float(outcome["fall_time"])):
    return series
  stalled = np.nonzero(np.diff(series["t"]) <= 0)[0]
  end = stalled[0] + 1 if stalled.size else len(series["t"])
  return {k: v[:end] for k, v in series.items()}


def _events(ax, config, outcome):
  """Vertical lines at lift-off (the trigger) and heel strike before a fall, and at the fall."""
  fall = float(outcome["fall_time"])
  labels = {"trigger / lift-off", "heel strike", "push"}
  label = lambda name: (labels.discard(name) or name) if name in labels else None
  for _, _, _, lift, strike in steps_taken(outcome):
    if lift < fall:
      ax.axvline(lift, color="tab:red", lw=0.8, ls=":", label=label("trigger / lift-off"))
    if strike < fall:
      ax.axvline(strike, color="tab:green", lw=0.8, ls="--", label=label("heel strike"))
  if math.isfinite(fall):
    ax.axvline(fall, color="k", lw=1.0, label="fall")
  for _, _, onset, duration in _pushes(config.pushes):
    ax.axvspan(onset, onset + duration, color="0.9", zorder=0, label=label("push"))


def _figure(config, outcome, series, foot, reasons, path):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  series = _until_fall(series, outcome)
  t = series["t"]
  t0 = t - float(config.dt)  # the held quantities act over [t − dt, t)
  fig = plt.figure(figsize=(14, 7), constrained_layout=True)
  grid = fig.add_gridspec(2, 2, width_ratios=[1.6, 1])
  for row, axis in enumerate("xy"):
    ax = fig.add_subplot(grid[row, 0])
    _events(ax, config, outcome)
    ax.plot(t0, series["xi_ref"][:, row], color="gold", lw=2, label="DCM setpoint ξ_r")
    ax.plot(t, series["xi"][:, row], color="tab:orange", label="DCM estimate ξ")
    ax.plot(t0, series["vrp"][:, row], color="tab:blue", ls="--", lw=1, drawstyle="steps-post",
            label="VRP (commanded)")
    ax.plot(t0, series["cmp"][:, row], color="tab:purple", ls=":", lw=1, drawstyle="steps-post",
            label="CMP (realised)")
    ax.plot(t, series["com"][:, row], color="k", label="CoM")
    ax.set_ylabel(f"{axis} (m)")
    ax.set_xlim(0.0, t[-1] + (0.02 * t[-1] if math.isfinite(float(outcome["fall_time"])) else 0))
    ax.legend(loc="best", fontsize=7, ncol=2)
  ax.set_xlabel("time (s)")
  top = fig.add_subplot(grid[:, 1])
  # Each foot where it stood: at the start and wherever it is in contact 5 cm
  # or more from where it was last drawn (a humanoid's feet creep, and a swing
  # foot is in the air).
  feet, contact = series["feet"], series["contact"]
  names = ("right", "left")
  colors = ("tab:blue", "tab:red")
  for f in range(2):
    drawn = None
    for i in range(len(t)):
      if drawn is not None and (not contact[i, f] or np.linalg.norm(feet[i, f] - drawn) < 0.05):
        continue
      corners = foot + feet[i, f]
      closed = np.vstack([corners, corners[:1]])
      label = f"{names[f]} foot" + (" (initial)" if drawn is None else f" after t = {t[i]:.2f} s")
      top.plot(closed[:, 0], closed[:, 1], color=colors[f], lw=1.0 if drawn is None else 1.5,
               ls="--" if drawn is None else "-", label=label)
      drawn = feet[i, f]
  for k, foot_name, p, _, strike in steps_taken(outcome):
    top.plot(*p, "x", color=colors[names.index(foot_name)], ms=9, mew=2,
             label=f"footstep {k + 1} [{p[0]:.3f}, {p[1]:.3f}]")
  top.plot(series["xi"][:, 0], series["xi"][:, 1], color="tab:orange", label="DCM ξ")
  top.plot(series["xi_ref"][:, 0], series["xi_ref"][:, 1], color="gold", lw=2, alpha=0.7,
           label="DCM setpoint")
  top.plot(series["com"][:, 0], series["com"][:, 1], color="k", label="CoM")
  impulse = np.sum([m * d * np.array([np.cos(np.radians(a)), np.sin(np.radians(a))])
                    for m, a, _, d in _pushes(config.pushes)], axis=0)
  scale = np.linalg.norm(impulse)
  if scale > 0:
    arrow = 0.15 * impulse / scale
    top.annotate("", xy=arrow, xytext=(0, 0),
                 arrowprops=dict(arrowstyle="->", color="tab:green", lw=1.5))
    top.plot([], [], color="tab:green", label=f"push impulse ({scale:.0f} N·s)")
  top.set_aspect("equal", adjustable="datalim")
  top.set_xlabel("x (m)")
  top.set_ylabel("y (m)")
  top.legend(loc="best", fontsize=7)
  top.set_title("top view")
  result = "recovered" if bool(outcome["recovered"]) else reasons[int(outcome["reason"])]
  push_text = " + ".join(f"{m:g} N at {d:g}°" for m, d, _, _ in _pushes(config.pushes))
  fig.suptitle(f"{config.model} closed loop (cf. paper Fig. 10/12): {push_text}: {result}, "
               f"{int(outcome['steps'])} step(s)")
  fig.savefig(path, dpi=110)
  plt.close(fig)


def _dob_figure(config, outcome, series, deadband, path):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  series = _until_fall(series, outcome)
  t0 = series["t"] - float(config.dt)  # both act over [t − dt, t)
  fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True, constrained_layout=True)
  for k, (ax, axis) in enumerate(zip(axes, "xyz")):
    for i, (_, _, onset, duration) in enumerate(_pushes(config.pushes)):
      ax.axvspan(onset, onset + duration, color="0.92", zorder=0)
    ax.axhspan(-deadband[k], deadband[k], color="tab:red", alpha=0.08, lw=0,
               label=f"deadband ±{deadband[k]:g} N")
    ax.plot(t0, series["push"][:, k], color="k", drawstyle="steps-post", label="applied push")
    ax.plot(t0, series["disturbance"][:, k], color="tab:red",
            label=r"DOB estimate (low-passed $\dot{l} - \dot{l}_a$)")
    values = np.concatenate([series["push"][:, k], series["disturbance"][:, k]])
    lo, hi = min(values.min(), -2 * deadband[k]), max(values.max(), 2 * deadband[k])
    pad = 0.05 * (hi - lo)
    ax.set_ylim(lo - pad, hi + pad)
    ax.set_ylabel(f"{axis} (N)")
    ax.legend(loc="best", fontsize=8)
  axes[-1].set_xlabel("time (s)")
  fig.suptitle("Momentum disturbance observer against the applied push (cf. paper Fig. 6)")
  fig.savefig(path, dpi=110)
  plt.close(fig)


def _handler(args):
  from dcmjax import config as config_lib
  from dcmjax import inputs

  pushes = None if args.push is None else tuple(tuple(p) for p in args.push)
  overrides = {"model": args.model, "pushes": pushes, "horizon": args.horizon,
               "dt": args.dt, "max_steps": args.max_steps, "ldot_noise": args.noise}
  config = inputs.load_config(SimulateConfig, args.config, overrides)
  if args.out:
    inputs.check_output(args.out, folder=True)
  if args.video is not None:
    inputs.check_video(args.video)
  if args.gains is not None:
    config = config_lib.with_gains(config, args.gains)
  run(config, args.out, args.video)


def add_parser(subparsers):
  """Registers the `simulate` subcommand on an argparse subparsers object; returns its parser."""
  from dcmjax.inputs import finite_float
  p = subparsers.add_parser(
      "simulate", help="one closed-loop push-recovery scenario (Fig. 10/12)",
      description="Runs one closed-loop push-recovery scenario from quiet double stance "
      "(default: the paper's Fig. 12 push, 120 N forward + 110 N to the left at 0.1 s for "
      "0.25 s), prints the outcome and writes simulate.json, simulate.png (x, y against time "
      "and a top view) and dob.png (DOB estimate against the applied force).")
  p.add_argument("--model", default=None, metavar="{lip,humanoid}",
                 help="plant: lip, the reduced-order model (default), or humanoid, the MJX "
                 "thor_lite")
  p.add_argument("--push", type=finite_float, nargs=4, action="append",
                 metavar=("MAG", "DIR_DEG", "ONSET", "DURATION"),
                 help="a push: magnitude N, direction deg (0 forward, 90 left), onset s, "
                 "duration s; repeat for several (default: 120 0 0.1 0.25 and 110 90 0.1 0.25)")
  p.add_argument("--horizon", type=finite_float, help="simulated time, s (default 5)")
  p.add_argument("--dt", type=finite_float, help="control period, s (default 0.005)")
  p.add_argument("--max-steps", type=int, help="most reactive steps (default 2)")
  p.add_argument("--noise", type=finite_float,
                 help="std of the l̇ measurement noise, N (default 0)")
  p.add_argument("--gains", metavar="FILE", help="a gains.json from `dcmjax tune`: its values "
                 "replace the PI gains, the DOB's, Q, R, C and the trigger margin")
  p.add_argument("--config", help="JSON file overriding any SimulateConfig key by name")
  p.add_argument("--out", default="simulate", help="output folder (default ./simulate)")
  p.add_argument("--video", metavar="FILE", help="the humanoid only: render the rollout to "
                 "FILE (.mp4 needs ffmpeg; .gif always works)")
  p.set_defaults(func=_handler)
  return p
