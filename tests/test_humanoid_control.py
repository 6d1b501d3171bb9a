"""The DCM law on the MJX humanoid, standing: drift, momentum-rate tracking, the DOB's effect
(paper Sec. V-A, Fig. 6 and 7), from the shared runs (`humanoid_runs`, tests/conftest.py)."""

import numpy as np

from dcmjax import experiment
from envs import push


def test_standing_seven_seconds_drifts_under_a_centimetre(humanoid_runs):
  _, outcome, s = humanoid_runs["standing"]
  com = s["com"]
  drift = np.max(np.linalg.norm(com[:, :2] - com[0, :2], axis=-1))
  # The measured momentum rate against the rate the contact forces were to realise
  # (the whole-body controller's tracking), after the first control step.
  rms = np.sqrt(np.mean((s["ldot"][1:] - s["realised_rate"][1:]) ** 2, axis=0))
  print(f"\nstanding 7 s: CoM drift {100 * drift:.2f} cm; momentum-rate tracking rms "
        f"{np.round(rms, 2)} N")
  assert bool(outcome["recovered"]) and int(outcome["steps"]) == 0
  assert drift < 0.01
  assert np.all(com[:, 2] > 0.85)
  assert np.all(rms < 10.0)  # N, of a 580 N weight


def test_dob_experiment_writes_the_summary_contract(humanoid_runs):
  folder, summary, _ = humanoid_runs["dob"]
  # The applied impulse, summed independently over the control steps (force held over
  # each, from the step's start time, which the float32 plant accumulates).
  dt = 0.008
  force, direction, onset, duration = np.asarray(experiment.DOB_PUSHES).T
  schedule = push.make_schedule(force, np.radians(direction), onset, duration)
  times = np.concatenate([[0.0], np.cumsum(np.full(int(round(experiment.HORIZON / dt)) - 1,
                                                   dt, np.float32), dtype=np.float32)])
  impulse = sum(np.asarray(push.force(schedule, t)) for t in times.astype(np.float32)) * dt
  for run in ("with_dob", "without_dob"):
    s = summary[run]
    assert set(s) >= {"recovered", "fell", "steps", "peak_dcm_error", "dob_peak_estimate",
                      "applied_impulse"}
    assert s["steps"] == []  # the trigger is off
  # With the DOB the robot stands through all four pushes and ends where it started;
  # without it (k_d = 0) the PI law alone lets the DCM stray further.
  s = summary["with_dob"]
  assert not s["fell"] and s["recovered"]
  np.testing.assert_allclose(s["applied_impulse"], impulse, atol=1e-3)
  # The DOB lowers the peak DCM error, and its estimate reaches the largest push (75 N).
  print(f"\npeak DCM error {100 * summary['with_dob']['peak_dcm_error']:.2f} cm with the DOB, "
        f"{100 * summary['without_dob']['peak_dcm_error']:.2f} cm without")
  assert summary["with_dob"]["peak_dcm_error"] < 0.7 * summary["without_dob"]["peak_dcm_error"]
  np.testing.assert_allclose(summary["with_dob"]["dob_peak_estimate"][0], 75.0, rtol=0.1)
  assert (folder / "dob.png").stat().st_size > 10_000
  assert (folder / "dcm.png").stat().st_size > 10_000


def test_dob_experiment_refuses_a_video_before_running(tmp_path, capsys):
  from dcmjax import cli
  assert cli.main(["experiment", "dob", "--out", str(tmp_path), "--video", "x.gif"]) == 2
  assert "--video" in capsys.readouterr().err
  assert not (tmp_path / "summary.json").exists()


def test_the_upper_body_realises_the_cmp_box_for_0p3_s():
  """The CMP commanded `cmp_offset_max` beyond the CoP at the support polygon's edge, in
  each of ±x and ±y, for 0.3 s in double support: the CMP the physics makes (from the
  measured momentum rate, not from the controller's plan) is the commanded one within
  6 mm on average, the CMP − CoP offset the physics makes (from the centroidal angular
  momentum's rate, (L̇_y, −L̇_x)/f_z) is most of the box, the waist stays inside its
  range and the feet hold."""
  import jax
  import jax.numpy as jnp

  import envs
  from dcmjax import dcm
  from dcmjax.types import Command, quiet_stance
  from envs.humanoid import wholebody

  plant = envs.make("humanoid")
  env, box = plant.env, np.asarray(plant.cmp_offset_max)
  steps = round(0.3 / env.dt)
  directions = jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])

  def run(u):
    state = plant.reset(jax.random.PRNGKey(0), quiet_stance(push.make_schedule(
        [0.0], [0.0], [0.0], [1.0])))
    feet = state.obs.feet
    support = plant.robot.foot.max(axis=0) + jnp.array([0.0, 0.076])
    cop = 0.5 * (feet[0] + feet[1]) + u * support
    cmp = cop + u * jnp.asarray(box, jnp.float32)
    command = Command(cop=cop, cmp=cmp, vrp_z=state.obs.com[2], contact=jnp.array([True, True]),
                      footstep=feet[1], touchdown=jnp.asarray(1e3, jnp.float32))
    momentum = lambda s: wholebody.centroidal_momentum(env.mjx_model, s.data.physics.data)

    def tick(carry, _):
      s, L = carry
      s = plant.step(s, command)
      weight = s.obs.ldot[2] + env.mass * dcm.GRAVITY
      made = s.obs.com[:2] - s.obs.com[2] * s.obs.ldot[:2] / weight
      L_next = momentum(s)
      dL = (L_next - L) / env.dt
      offset = jnp.array([dL[1], -dL[0]]) / weight
      return (s, L_next), (made, offset, s.data.physics.data.qpos[jnp.asarray(
          env.idx.qadr[-env.idx.upper:])], s.obs.feet - feet)

    _, out = jax.lax.scan(tick, (state, momentum(state)), None, length=steps)
    return cmp, out

  with plant.scope():
    cmp, (made, offset, upper, slip) = jax.jit(jax.vmap(run))(directions)
  cmp, made, offset, upper, slip = map(np.asarray, (cmp, made, offset, upper, slip))
  u = np.asarray(directions)
  realised = np.einsum("dti,di->dt", offset[:, 1:], u)      # along each command, m
  miss = np.linalg.norm(made[:, 1:] - cmp[:, None], axis=-1)  # the first row: the reset's
  print("\nCMP box", box, "m; realised offset along it, mean per direction",
        np.round(realised.mean(axis=1), 4), "min", np.round(realised.min(axis=1), 4),
        "; |CMP made − commanded| mean", np.round(miss.mean(axis=1), 4), "max",
        np.round(miss.max(axis=1), 4))
  assert np.all(miss.mean(axis=1) < 6e-3)  # 6 mm of CMP: 3.7 N of the force
  assert np.all(realised.mean(axis=1) > 0.6 * np.einsum("i,di->d", box, np.abs(u)))
  ranges = env.model.jnt_range[[env.model.dof_jntid[d] for d in env.idx.dadr[-env.idx.upper:]]]
  assert np.all(upper > ranges[:, 0]) and np.all(upper < ranges[:, 1])
  assert np.abs(slip).max() < 5e-3
