"""One closed-loop push-recovery scenario (paper Sec. V-B.2, Fig. 10 and 12).

`run(config, out_dir)` rolls the reduced-order model (`envs.lip`) under the
controller (`dcmjax.controller`) from quiet double stance through a push
schedule, prints a summary and writes `simulate.json` (config, outcome, time
series), `simulate.png` (x and y against time and a top view, as Fig. 10/12)
and `dob.png` (the DOB estimate against the applied force).

Time series (`simulate.json` "series"), one row per control step k, t_k its
end: com, com_vel, xi (the DCM estimate ξ = x + ẋ/ω), feet and contact at
t_k; xi_ref, vrp (commanded), cop, cmp (realised), push (applied) and
disturbance (the DOB's low-passed l̇ − l̇_a, before the deadband) and ldot
(the measured momentum rate, N) over [t_k − dt, t_k). The humanoid's also
have qpos (its MuJoCo state at t_k) and realised_rate (the momentum rate its
whole-body controller's contact forces were to give, N). Non-finite outcome values (fall_time, time_to_rest when
there is none) are written as null.
"""

import dataclasses
import json
import math
import os

import numpy as np

MODELS = ("lip", "humanoid")
PAPER_PUSHES = ((120.0, 0.0, 0.1, 0.25), (110.0, 90.0, 0.1, 0.25))


@dataclasses.dataclass
class SimulateConfig:
  """Fig. 12's push (120 N forward + 110 N to the left, 0.25 s) unless marked as ours."""
  VARIABLE_LENGTH = ("pushes",)  # (not a field) keys of any length for cli._load_config
  model: str = "lip"           # "lip" (reduced-order) or "humanoid" (MJX, thor_lite)
  # (magnitude N, direction deg (0 = +x forward, 90 = +y left), onset s, duration s) per push
  pushes: tuple = dataclasses.field(default_factory=lambda: PAPER_PUSHES)
  horizon: float = 5.0        # s (ours)
  dt: float | None = None     # s, control period; None: 0.005 (ours) for the reduced-order
                              #   model, the model's 0.008 for the humanoid
  max_steps: int = 2          # (ours)
  ldot_noise: float = 0.0     # N, std of the l̇ measurement noise (ours)
  seed: int = 0               # PRNG seed of the noise (ours)
  stance_width: float = 0.152  # m, distance between the foot centres
  Q: tuple = (0.001, 0.001)   # Eq. 12 weights
  R: tuple = (5.0, 0.3)
  C: tuple = (0.1, 0.1)
  trigger_margin: float = 0.015  # m, DCM outside the support polygon that starts a step
  step_min: tuple = (-0.5, 0.12)  # m, footstep − stance for the right foot as stance (ours)
  step_max: tuple = (0.7, 0.6)    # m (ours)
  swing: float = 0.5                  # s
  double_support: float = 0.5         # s
  final_double_support: float = 1.0   # s
  preview: float = 0.0        # share of the DOB estimate the step QP assumes lasts the swing
                              #   (0: the paper's QP)
  plan_margin: float = 0.005  # m, CMP box shrink the QP plans with (ours)
  replan: bool | None = None  # re-solve the footstep during the swing (ours); None: on for
                              #   the humanoid, off (the paper) for the reduced-order model
  gains: str | None = None    # a gains.json (`dcmjax tune`) whose values replace the PI
                              #   gains, the DOB's and Q, R, C, trigger_margin above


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


def _check_model(model):
  if model not in MODELS:
    raise ValueError(f"model {model!r} is not one of {', '.join(MODELS)}")


def build(config: SimulateConfig):
  """Validated (plant, controller params, scenario, pushes (P, 4)); ValueError names a bad key."""
  import jax.numpy as jnp

  from dcmjax import controller
  from dcmjax import rollout as rollout_lib
  from envs import lip
  from envs import push as push_lib

  _check_model(config.model)
  pushes = _pushes(config.pushes)
  _number("horizon", config.horizon, positive=True)
  _integer("max_steps", config.max_steps, 1)
  _integer("seed", config.seed, 0)
  noise = _number("ldot_noise", config.ldot_noise, nonnegative=True)
  width = _number("stance_width", config.stance_width, positive=True)
  rollout_lib.replans(config.model, config.replan)
  if config.model == "humanoid":
    from dcmjax import wholebody
    from envs import humanoid
    if noise > 0:
      raise ValueError("ldot_noise: the humanoid measures l̇ without noise (use model lip)")
    plant = wholebody.HumanoidPlant(humanoid.HumanoidEnv())
    if config.dt is not None and abs(float(config.dt) - float(plant.robot.dt)) > 1e-9:
      raise ValueError(f"dt: the humanoid's control period is its model's, "
                       f"{float(plant.robot.dt):g} s; got {config.dt}")
  else:
    dt = 0.005 if config.dt is None else _number("dt", config.dt, positive=True)
    plant = lip.default_params(dt=dt, ldot_noise=noise, dtype=jnp.float32)
  dt = float(rollout_lib.as_env(plant).robot.dt)
  steps = round(float(config.horizon) / dt)
  if steps < 1:
    raise ValueError(f"horizon: {config.horizon} s is shorter than one control step "
                     f"(dt = {dt} s)")
  vectors = {}
  for name in ("Q", "R", "C", "step_min", "step_max"):
    value = getattr(config, name)
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
      raise ValueError(f"{name}: expected 2 numbers (x, y), got {value!r}")
    vectors[name] = [_number(f"{name}[{i}]", v) for i, v in enumerate(value)]
  timing = [_number(name, getattr(config, name), positive=True)
            for name in ("swing", "double_support", "final_double_support")]
  scalars = {name: _number(name, getattr(config, name))
             for name in ("trigger_margin", "preview", "plan_margin")}
  params = controller.default_params(dtype=jnp.float32, **scalars, **vectors)
  params = params._replace(timing=type(params.timing)(*[jnp.asarray(t, jnp.float32)
                                                        for t in timing]))
  controller.check_params(params)
  if config.gains is not None:
    from dcmjax import tune
    params = tune.load_gains(config.gains, params)
  # At least two pushes (the others of zero force), so that runs of one and of
  # two pushes share a compiled program.
  padded = np.concatenate([pushes, np.tile([[0.0, 0.0, 0.0, 1.0]], (max(0, 2 - len(pushes)), 1))])
  schedule = push_lib.make_schedule(padded[:, 0], np.radians(padded[:, 1]), padded[:, 2],
                                    padded[:, 3])
  scenario = lip.quiet_stance(schedule, stance_width=width, dtype=jnp.float32)
  return plant, params, scenario, pushes


def simulate(config: SimulateConfig, built=None):
  """Runs the scenario; returns (outcome, series): the Outcome's and the Record's fields, numpy
  (the humanoid's also "qpos"). `built`: `build(config)`'s result, if made already."""
  import jax
  import jax.numpy as jnp

  from dcmjax import rollout

  plant, params, scenario, _ = build(config) if built is None else built
  batched = jax.tree.map(lambda x: jnp.asarray(x)[None], scenario)
  keys = jax.random.key(int(config.seed))[None]
  outcome, rec = rollout.rollout(plant, params, batched, float(config.horizon), keys=keys,
                                 max_steps=int(config.max_steps), record=True,
                                 replan=rollout.replans(config.model, config.replan))
  outcome = {k: np.asarray(v)[0] for k, v in outcome._asdict().items()}
  series = {k: np.asarray(v)[0] for k, v in rec._asdict().items() if k != "plant"}
  series.update({k: np.asarray(v)[0] for k, v in rec.plant.items()})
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


def _steps(outcome, swing):
  """[(k, swing foot name, landing (2,), lift-off s, heel strike s)] of the steps taken."""
  names = ("right", "left")
  out = []
  for k in range(int(outcome["steps"])):
    foot = int(outcome["step_foot"][k])
    if foot < 0:
      continue
    strike = float(outcome["step_time"][k])
    out.append((k, names[foot], np.asarray(outcome["step_pos"][k], float), strike - swing, strike))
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
  steps = _steps(outcome, float(config.swing))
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

  if video is not None and config.model != "humanoid":
    raise ValueError("--video: renders the humanoid (--model humanoid), not the point mass")
  built = build(config)
  plant, params, _, pushes = built
  robot = rollout.as_env(plant).robot
  config = dataclasses.replace(config, dt=float(robot.dt))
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
        for _, foot, p, lift, strike in _steps(outcome, float(config.swing))]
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
    render_video(plant.env.model, series, float(robot.dt), video)
  return outcome, series


def render_video(model, series, dt, path):
  """The humanoid's rollout as a video, the push drawn on the pelvis; stops at a fall."""
  from dcmjax import video as video_lib

  rows = len(series["t"])
  finite = np.all(np.isfinite(series["qpos"]), axis=1)
  end = rows if finite.all() else int(np.argmin(finite))
  video_lib.render(model, series["qpos"][:end], path, dt=dt, push=series["push"][:end])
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
  for _, _, _, lift, strike in _steps(outcome, float(config.swing)):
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
  for k, foot_name, p, _, strike in _steps(outcome, float(config.swing)):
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
  from dcmjax import cli

  if args.model is not None:
    _check_model(args.model)
  pushes = None if args.push is None else tuple(tuple(p) for p in args.push)
  overrides = {"model": args.model, "pushes": pushes, "horizon": args.horizon,
               "dt": args.dt, "max_steps": args.max_steps, "ldot_noise": args.noise,
               "gains": args.gains}
  config = cli._load_config(SimulateConfig, args.config, overrides)
  run(config, args.out, args.video)


def add_parser(subparsers):
  """Registers the `simulate` subcommand on an argparse subparsers object; returns its parser."""
  p = subparsers.add_parser(
      "simulate", help="one closed-loop push-recovery scenario (Fig. 10/12)",
      description="Runs one closed-loop push-recovery scenario from quiet double stance "
      "(default: the paper's Fig. 12 push, 120 N forward + 110 N to the left at 0.1 s for "
      "0.25 s), prints the outcome and writes simulate.json, simulate.png (x, y against time "
      "and a top view) and dob.png (DOB estimate against the applied force).")
  p.add_argument("--model", default=None, metavar="{lip,humanoid}",
                 help="plant: lip, the reduced-order model (default), or humanoid, the MJX "
                 "thor_lite")
  p.add_argument("--push", type=float, nargs=4, action="append",
                 metavar=("MAG", "DIR_DEG", "ONSET", "DURATION"),
                 help="a push: magnitude N, direction deg (0 forward, 90 left), onset s, "
                 "duration s; repeat for several (default: 120 0 0.1 0.25 and 110 90 0.1 0.25)")
  p.add_argument("--horizon", type=float, help="simulated time, s (default 5)")
  p.add_argument("--dt", type=float, help="control period, s (default 0.005)")
  p.add_argument("--max-steps", type=int, help="most reactive steps (default 2)")
  p.add_argument("--noise", type=float, help="std of the l̇ measurement noise, N (default 0)")
  p.add_argument("--gains", metavar="FILE", help="a gains.json from `dcmjax tune`: its values "
                 "replace the PI gains, the DOB's, Q, R, C and the trigger margin")
  p.add_argument("--config", help="JSON file overriding any SimulateConfig key by name")
  p.add_argument("--out", default="simulate", help="output folder (default ./simulate)")
  p.add_argument("--video", metavar="FILE", help="the humanoid only: render the rollout to "
                 "FILE (.mp4 needs ffmpeg; .gif always works)")
  p.set_defaults(func=_handler)
  return p
