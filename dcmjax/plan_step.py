"""The paper's planning example (Sec. V-B.1, Fig. 8): one reactive-step plan and its figure."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import dcm, polygon, trajectory
from dcmjax.config import ControllerConfig
from dcmjax.step import StepProblem, solve_step


_PAPER = ControllerConfig()


@dataclasses.dataclass
class PlanConfig:
  """The paper's values (Sec. V-B.1; the weights and timing `config.ControllerConfig`'s)
  unless marked as ours."""
  xi0: tuple = (0.15, 0.0, 0.94)       # m; z sets ω = sqrt(g / ξ0_z)
  Q: tuple = _PAPER.Q
  R: tuple = _PAPER.R
  C: tuple = _PAPER.C
  foot_length: float = 0.20            # m, along x
  foot_width: float = 0.10             # m
  stance: tuple = (0.0, -0.076)        # m, right-foot centre (ours)
  cmp_offset_max: tuple = (0.05, 0.05)  # m (ours)
  step_min: tuple = (-1.0, -1.0)       # m, loose (ours)
  step_max: tuple = (1.0, 1.0)         # m, loose (ours)
  swing: float = _PAPER.swing                                # s
  double_support: float = _PAPER.double_support              # s
  final_double_support: float = _PAPER.final_double_support  # s
  mass: float = 59.0                   # kg, THOR; scales the angular-momentum plot only

  def problem(self) -> StepProblem:
    stance = np.asarray(self.stance, float)
    omega, _ = dcm.omega_from_height(self.xi0[2])
    return StepProblem(
        xi0=np.asarray(self.xi0[:2], float), omega=np.asarray(omega, float),
        swing_time=np.asarray(self.swing, float), stance=stance,
        corners=polygon.rectangle(stance, self.foot_length, self.foot_width),
        cmp_offset_max=np.asarray(self.cmp_offset_max, float),
        step_min=np.asarray(self.step_min, float), step_max=np.asarray(self.step_max, float),
        Q=np.asarray(self.Q, float), R=np.asarray(self.R, float), C=np.asarray(self.C, float))


def run(config: PlanConfig, out_dir: str | None):
  """Solves the plan, prints it, and writes `plan.json` and `plan.png` to out_dir."""
  if config.xi0[2] <= 0:
    raise ValueError("xi0: the height (z) must be > 0")
  problem = config.problem()
  plan = solve_step(problem)
  height = config.xi0[2]
  timing = trajectory.StepTiming(config.swing, config.double_support, config.final_double_support)
  # The paper gives ξ0 only: the CoM starts there, at rest.
  traj = trajectory.plan_trajectory(plan, jnp.asarray(config.xi0), jnp.asarray(config.xi0),
                                    problem.omega, problem.stance, height, timing)
  total = sum(timing) + 0.5
  times = jnp.linspace(0.0, total, 600)
  refs = jax.vmap(trajectory.sample, (None, 0))(traj, times)
  result = {k: np.asarray(v).tolist() for k, v in plan._asdict().items()}
  result["omega"] = float(problem.omega)
  summary = (f"footstep  [{plan.footstep[0]:.3f}, {plan.footstep[1]:.3f}] m   (paper: [0.475, 0.152])\n"
             f"cop       [{plan.cop[0]:.3f}, {plan.cop[1]:.3f}] m\n"
             f"cmp0      [{plan.cmp0[0]:.3f}, {plan.cmp0[1]:.3f}] m\n"
             f"cmpf      [{plan.cmpf[0]:.3f}, {plan.cmpf[1]:.3f}] m\n"
             f"xi_f      [{plan.xi_f[0]:.3f}, {plan.xi_f[1]:.3f}] m\n"
             f"cost {float(plan.cost):.3e}   gap {float(plan.gap):.1e}   "
             f"converged {bool(plan.converged)}")
  print(summary)
  if out_dir:
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "plan.json"), "w") as f:
      json.dump({"config": dataclasses.asdict(config), "plan": result}, f, indent=2)
    _figure(problem, plan, config, times, refs, os.path.join(out_dir, "plan.png"))
    print(f"wrote {out_dir}/plan.json and {out_dir}/plan.png")
  return plan


def _figure(problem, plan, config, times, refs, path):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  t = np.asarray(times)
  fig = plt.figure(figsize=(13, 6.5), constrained_layout=True)
  grid = fig.add_gridspec(3, 2, width_ratios=[1.6, 1])
  weight = config.mass * dcm.GRAVITY
  offset = np.asarray(plan.cmp0 - plan.cop)
  in_swing = t < config.swing
  torque = np.stack([-weight * offset[1] * in_swing, weight * offset[0] * in_swing], 1)
  for row, axis in enumerate("xy"):
    ax = fig.add_subplot(grid[row, 0])
    k = row
    ax.plot(t, np.asarray(refs.xi)[:, k], label="DCM ξ")
    ax.plot(t, np.asarray(refs.com)[:, k], label="CoM")
    ax.plot(t, np.asarray(refs.vrp)[:, k], "--", label="VRP")
    ax.axvline(config.swing, color="0.6", lw=0.8)
    ax.axvline(config.swing + config.double_support, color="0.6", lw=0.8)
    ax.set_ylabel(f"{axis} (m)")
    ax.legend(loc="best", fontsize=8)
  ax = fig.add_subplot(grid[2, 0])
  ax.plot(t, torque[:, 0], label="τ_x (N·m)")
  ax.plot(t, torque[:, 1], label="τ_y (N·m)")
  ax.set_ylabel("angular momentum rate")
  ax.set_xlabel("time (s)")
  ax.legend(loc="best", fontsize=8)
  top = fig.add_subplot(grid[:, 1])
  stance = np.asarray(problem.corners)
  swing_foot = stance - np.asarray(problem.stance) + np.asarray(plan.footstep)
  for corners, name in ((stance, "stance foot"), (swing_foot, "recovery footstep")):
    closed = np.vstack([corners, corners[:1]])
    top.plot(closed[:, 0], closed[:, 1], label=name)
  step_box = np.asarray(problem.stance) + np.array(
      [[problem.step_min[0], problem.step_min[1]], [problem.step_max[0], problem.step_min[1]],
       [problem.step_max[0], problem.step_max[1]], [problem.step_min[0], problem.step_max[1]],
       [problem.step_min[0], problem.step_min[1]]])
  top.plot(step_box[:, 0], step_box[:, 1], ":", color="tab:red", lw=0.8, label="step limits")
  xi = np.asarray(refs.xi)
  top.plot(xi[:, 0], xi[:, 1], color="gold", label="DCM plan")
  for point, style, name in ((problem.xi0, "k*", "ξ0"), (plan.cop, "bs", "CoP"),
                             (plan.cmp0, "r^", "CMP₀"), (plan.cmpf, "rv", "CMP_f"),
                             (plan.xi_f, "yo", "ξ_f"), (plan.footstep, "g+", "footstep")):
    top.plot(*np.asarray(point), style, label=name)
  pts = np.vstack([stance, swing_foot, xi[:, :2]])
  lo, hi = pts.min(0) - 0.08, pts.max(0) + 0.08
  top.set_xlim(lo[0], hi[0])
  top.set_ylim(lo[1], hi[1])
  top.set_aspect("equal")
  top.set_xlabel("x (m)")
  top.set_ylabel("y (m)")
  top.legend(loc="best", fontsize=8)
  top.set_title("top view")
  fig.suptitle("Reactive-step plan (paper Fig. 8): "
               f"footstep [{plan.footstep[0]:.3f}, {plan.footstep[1]:.3f}] m")
  fig.savefig(path, dpi=110)
  plt.close(fig)
