"""The paper's experiments on the MJX humanoid: `dcmjax experiment NAME --out DIR`.

`dob` (Sec. V-A, Fig. 6 and 7): the humanoid stands while pushes of up to 75 N
hit its pelvis, once with the DOB and once without (k_d = 0); writes
`summary.json` (the contract below, nested under `with_dob` and `without_dob`),
`dob.png` (the DOB estimate against the applied force) and `dcm.png` (DCM
setpoint and estimate, and the VRP, in x and y).

Both runs are the closed loop (`dcmjax.simulate` on `paper_config`, the step
experiments' config) with the paper's step trigger off (`trigger_margin` 1 km): the
PI law with the DOB and the whole-body controller, standing. Only a DCM that left
what the CMP can hold would still start a step (`controller.needs_step`).

summary.json, per run:
  recovered: bool, standing at the end (no fall, and the CoM back within 2 cm
    of where it started);
  fell: bool, a fall (`dcmjax.loop.fall_reason`) within the horizon;
  steps: [] (standing: no steps);
  peak_dcm_error: max |ξ_r − ξ| over x-y, m;
  dob_peak_estimate: max |l̇_d| per axis, N;
  applied_impulse: ∫F dt per axis, N·s.

`step-forward` (Sec. V-B.2, Fig. 9 and 10): 140 N forward on the pelvis for
0.25 s; `step-diagonal` (Fig. 11 and 12): 120 N forward plus 110 N to the
left, together for 0.25 s. Both from quiet stance, pushed at 0.3 s, over
`HORIZON` (7 s, as the dob experiment), on the full loop (`dcmjax.simulate`
with model humanoid: the trigger, the step QPs replanned during the swing,
the trajectory, the PI law with the DOB, and the whole-body controller). They write `summary.json` (the
contract above, with `steps` the steps taken: `foot`, `position` where it
landed, `start_position` where it stood before, `time` of heel strike, s;
and `momentum_rate_error_rms`, N per axis: the measured momentum rate less
the push and less the rate the whole-body controller's contact forces were
to realise), `stance_slip_max` (m) and `stance_yaw_max` (rad), the most a foot slides and
turns within one stretch of standing on the floor (`stance_motion`), and
`cmp_offset_realised_max` ((2,) m), the largest |CMP − CoP| per axis the contact forces
made (the upper body's centroidal moment),
and, from `dcmjax simulate`, `simulate.png` (Fig. 10/12 style: x and y
against time, and a top view), `dob.png` and `simulate.json` (every series).
Recovered: the rollout's outcome (`dcmjax.rollout.Outcome`: at rest inside
the support polygon at the end). Positions are world-frame x-y, m, with the
feet starting at (0, ∓0.076) (right, left): the paper's frame.

`--video FILE` also renders the rollout (`dcmjax.video`).
"""

import json
import os

import numpy as np

EXPERIMENTS = ("dob", "step-forward", "step-diagonal")
# (magnitude N, direction deg, onset s, duration s), as `SimulateConfig.pushes`: four pelvis
# pushes, the largest 75 N.
DOB_PUSHES = ((40.0, 0.0, 0.5, 0.3), (75.0, 0.0, 2.0, 0.3), (50.0, 180.0, 3.5, 0.3),
              (60.0, 90.0, 5.0, 0.3))
# One horizon for the three experiments, so that they share one compiled program.
HORIZON = 7.0


def _summary(outcome, series, dt):
  xy = lambda k: series[k][:, :2]
  error = np.linalg.norm(xy("xi_ref") - xy("xi"), axis=-1)
  drift = np.linalg.norm(series["com"][-1, :2] - series["com"][0, :2])
  fell = bool(np.isfinite(outcome["fall_time"]))
  return {
      "recovered": not fell and bool(drift < 0.02),
      "fell": fell,
      "steps": [],
      "peak_dcm_error": float(error.max()),
      "dob_peak_estimate": np.abs(series["disturbance"]).max(axis=0).tolist(),
      "applied_impulse": (series["push"].sum(axis=0) * dt).tolist(),
  }


STANDING_TRIGGER = 1e3  # m: a trigger margin no DCM reaches: it steps only where the CMP can't hold


def paper_config(pushes, gains: str | None = None, **overrides):
  """The experiments' `simulate.SimulateConfig`: the humanoid under the paper's controller
  (its fixed 0.5 s swing and step box, not dcmjax's default step timing, as in the
  paper's simulations) for `HORIZON`, `pushes` as `SimulateConfig.pushes`, with the
  gains of the `gains` JSON file (`config.with_gains`), then `overrides`. Runs of it
  share one compiled program."""
  import dataclasses

  from dcmjax import config as config_lib
  from dcmjax import simulate

  config = simulate.SimulateConfig(model="humanoid", pushes=pushes, horizon=HORIZON,
                                   swing_min=None, swing_speed=None)
  if gains is not None:
    config = config_lib.with_gains(config, gains)
  return dataclasses.replace(config, **overrides)


def run_dob(out_dir: str, gains: str | None = None) -> dict:
  from dcmjax import simulate

  config = paper_config(DOB_PUSHES, gains, trigger_margin=STANDING_TRIGGER)
  plant, params, scenario, pushes = simulate.build(config)
  os.makedirs(out_dir, exist_ok=True)
  runs, outcomes = {}, {}
  with plant.scope():
    for name, k_d in (("with_dob", params.dob.k_d), ("without_dob", 0.0 * params.dob.k_d)):
      built = (plant, params._replace(dob=params.dob._replace(k_d=k_d)), scenario, pushes)
      outcome, runs[name] = simulate.simulate(config, built)
      outcomes[name] = outcome
  dt = float(plant.robot.dt)
  summary = {name: _summary(outcomes[name], s, dt) for name, s in runs.items()}
  better = 1.0 - summary["with_dob"]["peak_dcm_error"] / summary["without_dob"]["peak_dcm_error"]
  summary["peak_dcm_error_reduction"] = float(better)
  with open(os.path.join(out_dir, "summary.json"), "w") as f:
    json.dump(summary, f, indent=2)
  _figures(runs, out_dir)
  for name in ("with_dob", "without_dob"):
    s = summary[name]
    print(f"{name:12s} recovered {s['recovered']}  peak DCM error {100 * s['peak_dcm_error']:.2f} cm"
          f"  DOB peak estimate {np.round(s['dob_peak_estimate'], 1).tolist()} N")
  print(f"the DOB lowers the peak DCM error by {100 * better:.0f}%; wrote {out_dir}/summary.json, "
        f"{out_dir}/dob.png and {out_dir}/dcm.png")
  return summary


def _figures(runs, out_dir):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  s = runs["with_dob"]
  t = s["t"]
  fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
  for k, (ax, name) in enumerate(zip(axes, "xyz")):
    ax.plot(t, s["push"][:, k], "k-", lw=1, label="applied force")
    ax.plot(t, s["disturbance"][:, k], "C3-", label="DOB estimate l̇_d")
    ax.set_ylabel(f"{name} (N)")
  axes[0].legend(fontsize=8)
  axes[0].set_title("DOB estimate against the pelvis push (cf. paper Fig. 6)")
  axes[-1].set_xlabel("time (s)")
  fig.tight_layout()
  fig.savefig(os.path.join(out_dir, "dob.png"), dpi=110)
  plt.close(fig)

  fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
  for k, (ax, name) in enumerate(zip(axes, "xy")):
    for label, run, style in (("with DOB", runs["with_dob"], "-"),
                              ("without DOB", runs["without_dob"], "--")):
      ax.plot(t, run["xi"][:, k], "C1" + style, label=f"DCM estimate, {label}")
      ax.plot(t, run["vrp"][:, k], "C0" + style, lw=0.8, label=f"VRP, {label}")
    ax.plot(t, s["xi_ref"][:, k], "y-", lw=2, alpha=0.7, label="DCM setpoint")
    ax.set_ylabel(f"{name} (m)")
  axes[0].legend(fontsize=7, ncol=2)
  axes[0].set_title("DCM setpoint and estimate, VRP (cf. paper Fig. 7)")
  axes[-1].set_xlabel("time (s)")
  fig.tight_layout()
  fig.savefig(os.path.join(out_dir, "dcm.png"), dpi=110)
  plt.close(fig)


# (magnitude N, direction deg, onset s, duration s)
STEP_PUSHES = {"step-forward": ((140.0, 0.0, 0.3, 0.25),),
               "step-diagonal": ((120.0, 0.0, 0.3, 0.25), (110.0, 90.0, 0.3, 0.25))}


def stance_motion(feet, contact, yaw, swinging):
  """(slide m, turn rad): the most a foot moves within one stretch of standing on the
  floor, from where it was when that stretch began, over both feet; feet (T, 2, 2) m,
  contact (T, 2) bool, yaw (T, 2) rad; swinging (T, 2) bool, the rows from a foot's
  commanded lift-off to its heel strike (a foot leaving the floor is not standing)."""
  slide = turn = 0.0
  for f in range(2):
    touching = np.asarray(contact[:, f], bool) & ~np.asarray(swinging[:, f], bool)
    begins = touching & ~np.concatenate([[False], touching[:-1]])
    phase = np.cumsum(begins)
    for p in np.unique(phase[touching]):
      rows = np.flatnonzero(touching & (phase == p))
      slide = max(slide, float(np.linalg.norm(feet[rows, f] - feet[rows[0], f], axis=-1).max()))
      turn = max(turn, float(np.abs(np.angle(np.exp(1j * (yaw[rows, f] - yaw[rows[0], f])))).max()))
  return slide, turn


def _rms(error, rows):
  return np.sqrt(np.mean(error[rows] ** 2, axis=0)).tolist()


def run_step(name: str, out_dir: str, video: str | None = None,
             gains: str | None = None) -> dict:
  from dcmjax import simulate
  from envs.humanoid import model as humanoid_model

  config = paper_config(STEP_PUSHES[name], gains)
  outcome, series = simulate.run(config, out_dir, video)
  t = series["t"]
  steps = []
  swinging = np.zeros(series["contact"].shape, bool)
  for _, foot, position, lift, strike in simulate.steps_taken(outcome):
    swinging[(t >= lift) & (t < strike), ("right", "left").index(foot)] = True
    before = max(int(np.searchsorted(t, lift)) - 1, 0)  # the last row before lift-off
    steps.append({"foot": foot, "position": position.tolist(),
                  "start_position": series["feet"][before, ("right", "left").index(foot)].tolist(),
                  "time": strike})
  error = np.linalg.norm(series["xi_ref"][:, :2] - series["xi"][:, :2], axis=-1)
  finite = np.isfinite(error)
  summary = {
      "recovered": bool(outcome["recovered"]),
      "steps": steps,
      "peak_dcm_error": float(error[finite].max()) if finite.any() else None,
      "dob_peak_estimate": np.abs(series["disturbance"]).max(axis=0).tolist(),
      "applied_impulse": (series["push"].sum(axis=0) * float(t[1] - t[0])).tolist(),
      # The whole-body controller's momentum-rate tracking: measured l̇ less the push
      # and the rate its contact forces were to realise, RMS per axis (N), while
      # standing on at least one foot.
      "momentum_rate_error_rms": _rms(series["ldot"] - series["push"] - series["realised_rate"],
                                      series["contact"].any(axis=1) & finite),
  }
  yaw = humanoid_model.foot_yaw(humanoid_model.load_model(), series["configuration"])
  slide, turn = stance_motion(series["feet"], series["contact"], yaw, swinging)
  standing = series["contact"].any(axis=1) & finite
  summary.update(
      stance_slip_max=slide, stance_yaw_max=turn,
      cmp_offset_realised_max=np.abs(series["cmp"] - series["cop"])[standing].max(axis=0).tolist())
  with open(os.path.join(out_dir, "summary.json"), "w") as f:
    json.dump(summary, f, indent=2, allow_nan=False)
  print(f"wrote {out_dir}/summary.json")
  return summary


def run(name: str, out_dir: str, video: str | None = None, gains: str | None = None) -> dict:
  """Runs experiment `name` into `out_dir`; `gains`: a gains.json (`dcmjax tune`) to run
  with instead of the paper's gains."""
  if name not in EXPERIMENTS:
    raise ValueError(f"experiment: {name!r} is not one of {', '.join(EXPERIMENTS)}")
  if name == "dob":
    if video is not None:
      raise ValueError("--video: the dob experiment renders no video (step-forward and "
                       "step-diagonal do)")
    return run_dob(out_dir, gains)
  return run_step(name, out_dir, video, gains)
