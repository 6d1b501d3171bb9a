"""The tuned parameters by name: `Gains`, to and from `ControllerParams` and gains.json.

`Gains` holds the tuned `ControllerParams` fields (`TUNED`) in natural units
(1/s, Hz, N, m); gains.json holds them by name, nested as the NamedTuples
(`gains_dict`, read back by `load_gains` onto any `ControllerParams`).
"""

import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dcmjax import controller, tracking

TUNED = ("gains", "dob", "Q", "R", "C", "trigger_margin")  # the ControllerParams fields


class Gains(NamedTuple):
  """The tuned parameters, named as the `ControllerParams` fields, natural units."""
  gains: tracking.PIGains   # k_xi (3,) 1/s, k_int (3,) 1/s², integral_limit (3,) m·s
  dob: tracking.DOBParams   # cutoff () Hz, deadband (3,) N, k_d (3,); smoothing None (the
                            #   loss sets its own)
  Q: jax.Array              # (2,) Eq. 12 weights
  R: jax.Array              # (2,)
  C: jax.Array              # (2,)
  trigger_margin: jax.Array  # () m


def paper_gains(dtype=jnp.float32) -> Gains:
  """The paper's gains, weights and trigger (`controller.default_params`)."""
  return from_controller(controller.default_params(dtype))


def from_controller(params: controller.ControllerParams) -> Gains:
  return Gains(params.gains, params.dob._replace(smoothing=None),
               *[getattr(params, name) for name in TUNED[2:]])


def to_controller(params: controller.ControllerParams, gains: Gains,
                  smoothing=None) -> controller.ControllerParams:
  """`params` with the tuned fields of `gains`; the deadband smoothed by `smoothing` (N)."""
  dob = gains.dob._replace(smoothing=smoothing)
  return params._replace(gains=gains.gains, dob=dob,
                         **{name: getattr(gains, name) for name in TUNED[2:]})


def names(tree, prefix=""):
  """The dotted names of a NamedTuple tree's leaves (fields that are None have none)."""
  out = []
  for field in tree._fields:
    value = getattr(tree, field)
    if hasattr(value, "_fields"):
      out += names(value, f"{prefix}{field}.")
    elif value is not None:
      out.append(prefix + field)
  return out


def assign(tree, values, where, prefix=""):
  """`tree` (NamedTuple) with the leaves named in the dict `values`; ValueError naming an
  unknown name, a non-numeric, misshapen or non-finite value."""
  if not isinstance(values, dict):
    raise ValueError(f"{where}: {prefix.rstrip('.') or 'the parameters'}: expected an object "
                     f"of parameter names, got {type(values).__name__}")
  changes = {}
  dtype = jnp.result_type(jax.tree.leaves(tree)[0])  # for a field that is None (dob.smoothing)
  for key, value in values.items():
    if key not in tree._fields:
      raise ValueError(f"{where}: unknown parameter {prefix + str(key)!r}; known: "
                       f"{', '.join(tree._fields)}")
    old = getattr(tree, key)
    name = prefix + key
    if hasattr(old, "_fields"):
      changes[key] = assign(old, value, where, name + ".")
      continue
    if value is None and old is None:
      continue
    if isinstance(value, bool) or isinstance(value, str) or value is None:
      raise ValueError(f"{where}: {name}: expected numbers, got {value!r}")
    try:
      array = np.asarray(value, float)
    except (TypeError, ValueError):
      raise ValueError(f"{where}: {name}: expected numbers, got {value!r}") from None
    if not np.all(np.isfinite(array)):
      raise ValueError(f"{where}: {name}: contains NaN or inf")
    shape = np.shape(old) if old is not None else array.shape
    if array.shape != shape:
      raise ValueError(f"{where}: {name}: expected shape {shape}, got {array.shape}")
    if name == "dob.smoothing" and array.size and np.any(array <= 0):
      raise ValueError(f"{where}: {name}: must be > 0 N")
    changes[key] = jnp.asarray(array, dtype if old is None else old.dtype)
  return tree._replace(**changes)


def as_gains(gains, base: controller.ControllerParams | None = None) -> Gains:
  """A `Gains` from a `Gains` or a dict by name (as gains.json); ValueError naming an
  unknown name, a bad shape or, for concrete values, a non-finite one."""
  base = controller.default_params() if base is None else base
  if isinstance(gains, dict):
    return assign(from_controller(base), gains, "params")
  if not isinstance(gains, Gains):
    raise ValueError(f"params: expected a tune.Gains or a dict of parameter names, got "
                     f"{type(gains).__name__}")
  gains = gains._replace(dob=gains.dob._replace(smoothing=None))  # the loss sets its own
  reference = from_controller(base)
  if jax.tree.structure(gains) != jax.tree.structure(reference):
    raise ValueError(f"params: expected the fields {', '.join(names(reference))}")
  for name, leaf, ref in zip(names(reference), jax.tree.leaves(gains),
                             jax.tree.leaves(reference)):
    if np.shape(leaf) != np.shape(ref):
      raise ValueError(f"params: {name}: expected shape {np.shape(ref)}, got {np.shape(leaf)}")
    if not isinstance(leaf, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(leaf))):
      raise ValueError(f"params: {name}: contains NaN or inf")
  return gains


def gains_dict(gains: Gains, smoothing=None) -> dict:
  """The gains.json object: the tuned fields by name, natural units (and the deadband's
  smoothing, N, that the tuning ran with)."""
  def tree(t):
    return {k: tree(v) if hasattr(v, "_fields") else np.asarray(v, float).tolist()
            for k, v in t._asdict().items() if v is not None}
  out = tree(gains)
  if smoothing is not None:
    out["dob"]["smoothing"] = float(smoothing)
  return out


def load_gains(path: str, params: controller.ControllerParams) -> controller.ControllerParams:
  """`params` with the values of a gains.json (any `ControllerParams` fields by name, nested
  as the NamedTuples); ValueError for an unreadable file, an unknown name, a value that is
  non-numeric, misshapen or non-finite, or a result `controller.check_params` refuses."""
  try:
    with open(path) as f:
      values = json.load(f)
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ValueError(f"gains file {path}: cannot read it ({e})") from None
  where = f"gains file {path}"
  if not isinstance(values, dict):
    raise ValueError(f"{where}: expected a JSON object of parameter names")
  params = assign(params, values, where)
  try:
    controller.check_params(params)
  except ValueError as e:
    raise ValueError(f"{where}: {e}") from None
  return params
