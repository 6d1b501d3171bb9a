"""The controller's config: the defaults, by name, and their conversion.

`ControllerConfig` holds every `controller.ControllerParams` field as plain
JSON values (numbers and lists of numbers, the PI gains and the DOB as
objects), with the defaults of `controller.default_params` (the paper's
gains, weights and trigger; the rest ours), so the values are written once.
The paper's fixed swing is `{"swing_min": null, "swing_speed": null}`.
The subcommands' configs (`capture.CaptureConfig`, `simulate.SimulateConfig`)
extend it, so the same keys mean the same thing everywhere, and `--config
FILE.json` and `--gains FILE` set them. `to_params` converts and validates
(a ValueError names the key), `with_gains` applies a gains.json from
`dcmjax tune`.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import controller, tracking, trajectory


def _plain(x):
  """An array as the shortest float (or list of them) that reads back to the same float32."""
  a = np.asarray(x, np.float32)
  if a.ndim == 0:
    return float(str(a))
  return [float(str(v)) for v in a]


_DEFAULTS = controller.default_params(jnp.float32)


def _tree(t):
  return {k: _plain(v) for k, v in t._asdict().items() if v is not None}


@dataclasses.dataclass
class ControllerConfig:
  """The controller's keys (units and meaning as the `ControllerParams` fields)."""
  gains: dict = dataclasses.field(default_factory=lambda: _tree(_DEFAULTS.gains))
  # k_xi (3,) 1/s, k_int (3,) 1/s², integral_limit (3,) m·s (Eq. 5)
  dob: dict = dataclasses.field(default_factory=lambda: _tree(_DEFAULTS.dob))
  # cutoff Hz, deadband (3,) N, k_d (3,) (Eq. 7-9)
  Q: tuple = tuple(_plain(_DEFAULTS.Q))           # Eq. 12 weights, per axis
  R: tuple = tuple(_plain(_DEFAULTS.R))
  C: tuple = tuple(_plain(_DEFAULTS.C))
  trigger_margin: float = _plain(_DEFAULTS.trigger_margin)  # m, DCM outside the support polygon
  step_min: tuple = tuple(_plain(_DEFAULTS.step_min))  # m, footstep − stance, right foot as stance
  step_max: tuple = tuple(_plain(_DEFAULTS.step_max))
  swing: float = _plain(_DEFAULTS.timing.swing)                  # s
  double_support: float = _plain(_DEFAULTS.timing.double_support)  # s
  final_double_support: float = _plain(_DEFAULTS.timing.final_double_support)  # s
  swing_min: float | None = _plain(_DEFAULTS.swing_times[0])
  # s, the shortest swing a step may take (ours; `controller.begin_step`); None: swing,
  # the paper's fixed timing
  swing_speed: float | None = _plain(_DEFAULTS.swing_speed)
  # m/s, the swing foot's most mean speed, lift-off to footstep, per axis (ours;
  # `controller.reach_bounds`); None: no limit, the paper's step box alone
  preview: float = _plain(_DEFAULTS.preview)            # share of the DOB estimate the QP previews
  plan_margin: float = _plain(_DEFAULTS.plan_margin)    # m, CMP box headroom left by the QP
  replan_until: float = _plain(_DEFAULTS.replan_until)  # s of a swing left when replanning stops
  max_steps: int = 2                                 # steps a rollout may take
  step_choice: str = "capture"  # of the two plans: "capture", one that captures the DCM
                                #   before a cheaper one (ours); "cost", the cheaper (the
                                #   paper's); `controller.begin_step`
  replan: bool | None = None  # re-solve the footstep during the swing; None: the plant's
                              #   default (on for the humanoid, off for the reduced-order model)
  adapt_timing: bool = False  # replan, and let the swing shorten (ours;
                              #   `controller.replan_step`); needs replan true or null
  timing_weight: float = _plain(_DEFAULTS.timing_weight)  # Eq. 12 cost units: W of a swing
                              #   moved from its lift-off plan, W (e^{ωT} − e^{ωT₀})²
  swing_left_min: float = _plain(_DEFAULTS.swing_left_min)  # s, the shortest swing left a
                              #   timing re-solve may set

  # (not a field) keys beyond the defaults' that `inputs.load_config` takes, by dotted name,
  # with their forms: the DOB's deadband smoothing (N; a tuned gains.json's), one value or
  # one per axis
  ALTERNATIVES = {"dob.smoothing": (0.0, (0.0, 0.0, 0.0))}


STEP_CHOICES = ("capture", "cost")
SWING_CHOICES = 3  # swing times a step chooses from where `swing_min` < swing


def swing_times(config: ControllerConfig) -> list:
  """The swing times a step may take, s: `swing` alone (the paper's), or SWING_CHOICES
  from `swing_min` to `swing`, evenly spaced; ValueError naming swing_min."""
  if config.swing_min is None or config.swing_min == config.swing:
    return [config.swing]
  try:
    lo, hi = float(config.swing_min), float(config.swing)
  except (TypeError, ValueError):
    raise ValueError(f"swing_min: expected a number, got {config.swing_min!r}") from None
  if not 0 < lo <= hi:
    raise ValueError(f"swing_min: must be > 0 and ≤ swing ({hi} s), got {lo}")
  return np.linspace(lo, hi, SWING_CHOICES).tolist()


def swing_speed(config: ControllerConfig) -> float:
  """`swing_speed`, m/s; inf where None (no limit). `to_params` checks it."""
  return math.inf if config.swing_speed is None else config.swing_speed


CONTROLLER_KEYS = tuple(f.name for f in dataclasses.fields(ControllerConfig))


def to_params(config: ControllerConfig) -> controller.ControllerParams:
  """The config's `ControllerParams` (float32); ValueError naming a bad key."""
  f = lambda x: jnp.asarray(x, jnp.float32)
  fields = {}
  for name, cls in (("gains", tracking.PIGains), ("dob", tracking.DOBParams)):
    value = getattr(config, name)
    if not isinstance(value, dict):
      raise ValueError(f"{name}: expected an object with keys {', '.join(cls._fields)}")
    required = [k for k in cls._fields if k not in cls._field_defaults]
    missing = [k for k in required if k not in value]
    unknown = [k for k in value if k not in cls._fields]
    if missing or unknown:
      raise ValueError(f"{name}: " + (f"missing {', '.join(missing)}" if missing else
                                      f"unknown key {unknown[0]!r}")
                       + f" (keys: {', '.join(cls._fields)})")
    fields[name] = cls(**{k: f(v) for k, v in value.items()})
  if config.step_choice not in STEP_CHOICES:
    raise ValueError(f"step_choice: expected one of {', '.join(STEP_CHOICES)}, got "
                     f"{config.step_choice!r}")
  times = swing_times(config)
  try:
    params = controller.ControllerParams(
        **fields, Q=f(config.Q), R=f(config.R), C=f(config.C), step_min=f(config.step_min),
        step_max=f(config.step_max), trigger_margin=f(config.trigger_margin),
        timing=trajectory.StepTiming(f(config.swing), f(config.double_support),
                                     f(config.final_double_support)),
        swing_times=f(times), swing_speed=f(swing_speed(config)),
        preview=f(config.preview), plan_margin=f(config.plan_margin),
        replan_until=f(config.replan_until),
        capture_first=f(float(config.step_choice == "capture")),
        timing_weight=f(config.timing_weight), swing_left_min=f(config.swing_left_min))
  except (TypeError, ValueError) as e:
    raise ValueError(f"controller config: not numbers ({e})") from None
  reference = dict(_paths(controller.default_params()))
  for name, leaf in _paths(params):
    if name in reference and name != "swing_times" and (np.shape(leaf)
                                                         != np.shape(reference[name])):
      raise ValueError(f"{name}: expected shape {np.shape(reference[name])}, got "
                       f"{np.shape(leaf)}")
  controller.check_params(params)
  if not (isinstance(config.max_steps, int) and not isinstance(config.max_steps, bool)
          and config.max_steps >= 1):
    raise ValueError(f"max_steps: expected an integer ≥ 1, got {config.max_steps!r}")
  if config.replan is not None and not isinstance(config.replan, bool):
    raise ValueError(f"replan: expected true, false or null, got {config.replan!r}")
  if not isinstance(config.adapt_timing, bool):
    raise ValueError(f"adapt_timing: expected true or false, got {config.adapt_timing!r}")
  from dcmjax import rollout
  rollout.check_replan(config.replan, config.adapt_timing)
  return params


def _paths(tree):
  return [(jax.tree_util.keystr(p).strip("."), leaf)
          for p, leaf in jax.tree_util.tree_leaves_with_path(tree)]


def with_gains(config, path: str):
  """`config` (a `ControllerConfig` or one that extends it) with the values of a
  gains.json (`dcmjax tune`'s; `tune.load_gains` reads it) in its keys gains, dob, Q, R,
  C and trigger_margin, so that what ran is what the config records."""
  from dcmjax.tune.params import load_gains

  params = load_gains(path, to_params(config))
  return dataclasses.replace(config, gains=_tree(params.gains), dob=_tree(params.dob),
                             Q=tuple(_plain(params.Q)), R=tuple(_plain(params.R)),
                             C=tuple(_plain(params.C)),
                             trigger_margin=_plain(params.trigger_margin))
