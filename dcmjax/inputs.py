"""Command-line inputs, checked before anything is computed.

Each check raises ValueError with one line naming the flag or key and the file
(`dcmjax.cli` prints it and exits 2), so that a bad input costs no computation
and no written result is lost.

- `load_config(cls, path, overrides)`: a dataclass config from its defaults, a
  JSON file, then flags, each value checked against its field's default:
    a number (default int or float): a finite JSON number, not a boolean; an
      integer where the default is an int;
    a string or a boolean where the default is one;
    a list where the default is a tuple, of the default's length (any length
      ≥ 1 for the keys in the class's VARIABLE_LENGTH), each element checked
      against the default's (any number where the default's is a number);
    an object where the default is a dict, with exactly the default's keys,
      each checked against the default's value; the class's ALTERNATIVES,
      {dotted name ("dob.smoothing"): templates}, gives other forms a nested key
      may take, and keys an object may have beyond its default's;
    where the default is None: null or a value of the annotation's other type
      (`bool | None`: a boolean; `tuple[float, float] | None`: two numbers;
      `tuple[tuple[float, float], ...] | None`: a non-empty list of pairs);
    null also where the annotation allows None (`float | None = 0.3`).
- `read_json(path, flag)`: a JSON file; non-UTF-8 text or invalid JSON named.
- `check_output(path, flag)`: a file, or a folder made with its parents, that
  can be written; `check_figure`, `check_video`: and of a format that can be.
- `finite_float`, `positive_int`: argparse `type=` functions.
- `Interrupted`: Ctrl-C, with the line saying how to resume.
"""

import argparse
import dataclasses
import json
import math
import os
import shutil
import typing


class Interrupted(KeyboardInterrupt):
  """Ctrl-C during work that can be resumed; str() says how."""


# ---- argparse types ----

def finite_float(text: str) -> float:
  """argparse `type=`: a finite float ('nan' and 'inf' refused)."""
  try:
    value = float(text)
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
  if not math.isfinite(value):
    raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
  return value


def positive_int(text: str) -> int:
  """argparse `type=`: an integer ≥ 1."""
  try:
    value = int(text)
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
  if value < 1:
    raise argparse.ArgumentTypeError(f"expected an integer ≥ 1, got {text!r}")
  return value


# ---- JSON configs ----

def read_json(path: str, flag: str = "--config"):
  """The JSON value in the file `path`; ValueError `{flag} {path}: …` if it cannot be read,
  is not UTF-8 text or is not JSON."""
  try:
    with open(path, encoding="utf-8-sig") as f:
      text = f.read()
  except UnicodeDecodeError as e:
    raise ValueError(f"{flag} {path}: not UTF-8 text (byte {e.object[e.start]:#04x} at offset "
                     f"{e.start})") from None
  except OSError as e:
    raise ValueError(f"{flag} {path}: cannot read it ({e.strerror or e})") from None
  try:
    return json.loads(text)
  except json.JSONDecodeError as e:
    raise ValueError(f"{flag} {path}: not valid JSON ({e.msg} at line {e.lineno} column "
                     f"{e.colno})") from None
  except RecursionError:
    raise ValueError(f"{flag} {path}: not valid JSON (nested too deeply)") from None


def _show(value) -> str:
  """value as JSON spells it (null, true, "100"), cut to one short line."""
  try:
    text = json.dumps(value)
  except (TypeError, ValueError):
    text = repr(value)
  return text if len(text) <= 60 else text[:57] + "..."


def _plural(template) -> str:
  if isinstance(template, (tuple, list)):
    return f"lists of {len(template)} {_plural(template[0])}" if template else "lists"
  return "numbers" if _is_number(template) else f"{type(template).__name__}s"


def _describe(template, variable=False, nested=False) -> str:
  """What a value matching `template` is, in words."""
  if isinstance(template, bool):
    return "a boolean"
  if isinstance(template, int) and not nested:
    return "an integer"
  if _is_number(template):
    return "a finite number"
  if isinstance(template, str):
    return "a string"
  if isinstance(template, (tuple, list)):
    if variable:
      return f"a non-empty list of {_plural(template[0])}"
    return f"a list of {len(template)} {_plural(template[0])}"
  if isinstance(template, dict):
    return f"an object with keys {', '.join(template)}"
  return type(template).__name__


def _is_number(x) -> bool:
  return isinstance(x, (int, float)) and not isinstance(x, bool)


def _checked(where, name, value, template, *, variable=False, nested=False, alternatives=None,
             nullable=False):
  """`value` checked against `template` (see the module docstring); lists become tuples,
  objects are kept as they are. ValueError `{where}{name}: expected …, got …` (`expected
  null or …` where `nullable`)."""
  alternatives = alternatives or {}
  expected = lambda: _describe(template, variable, nested)
  fail = lambda what: ValueError(f"{where}{name}: expected {'null or ' if nullable else ''}"
                                 f"{what}, got {_show(value)}")
  if isinstance(template, bool):
    if not isinstance(value, bool):
      raise fail(expected())
    return value
  if _is_number(template):
    if not _is_number(value) or (isinstance(template, int) and not nested
                                 and not isinstance(value, int)):
      raise fail(expected())
    try:
      finite = math.isfinite(value)
    except OverflowError:  # an integer beyond float's range
      finite = False
    if not finite:
      raise fail("a finite number")
    return value
  if isinstance(template, str):
    if not isinstance(value, str):
      raise fail(expected())
    return value
  if isinstance(template, (tuple, list)):
    if not isinstance(value, (tuple, list)) or (len(value) == 0 if variable else
                                                len(value) != len(template)):
      raise fail(expected())
    elements = [template[0]] * len(value) if variable else template
    return tuple(_checked(where, f"{name}[{i}]", v, t, nested=True)
                 for i, (v, t) in enumerate(zip(value, elements)))
  if isinstance(template, dict):
    if not isinstance(value, dict):
      raise fail(expected())
    optional = {key.rsplit(".", 1)[1]: forms for key, forms in alternatives.items()
                if key.rsplit(".", 1)[0] == name and key.rsplit(".", 1)[1] not in template}
    missing = [k for k in template if k not in value]
    if missing:
      raise ValueError(f"{where}{name}: missing {', '.join(missing)} (expected "
                       f"{expected()})")
    unknown = [k for k in value if k not in template and k not in optional]
    if unknown:
      raise ValueError(f"{where}{name}: unknown key(s) {', '.join(map(str, unknown))}; known: "
                       f"{', '.join([*template, *optional])}")
    for key, v in value.items():
      path = f"{name}.{key}"
      forms = ((template[key],) if key in template else ()) + tuple(alternatives.get(path, ()))
      if len(forms) == 1:
        _checked(where, path, v, forms[0], nested=True)
        continue
      for form in forms:
        try:
          _checked(where, path, v, form, nested=True)
          break
        except ValueError:
          continue
      else:
        what = " or ".join(_describe(form, nested=True) for form in forms)
        raise ValueError(f"{where}{path}: expected {what}, got {_show(v)}")
    return dict(value)
  return value


_PLAIN = {bool: False, int: 0, float: 0.0, str: ""}


def _template(annotation):
  """(template, variable) of a type: bool, int, float, str, tuple[X, Y] (of that length)
  or tuple[X, ...] (any length ≥ 1); template None for another type."""
  if annotation in _PLAIN:
    return _PLAIN[annotation], False
  if typing.get_origin(annotation) is tuple:
    args = typing.get_args(annotation)
    if len(args) == 2 and args[1] is Ellipsis:
      element = _template(args[0])[0]
      return (None if element is None else (element,)), True
    elements = [_template(a)[0] for a in args]
    return (tuple(elements) if args and None not in elements else None), False
  return None, False


def _tuples(value):
  return tuple(map(_tuples, value)) if isinstance(value, (list, tuple)) else value


def _typed(where, name, value, annotation):
  """A value whose default is None: null or a value of the annotation's other type."""
  if value is None:
    return None
  kinds = [t for t in typing.get_args(annotation) if t is not type(None)] or [annotation]
  forms = [_template(t) for t in kinds]
  if any(template is None for template, _ in forms):  # a type without a check here
    return _tuples(value)
  for template, variable in forms:
    try:
      return _checked(where, name, value, template, variable=variable)
    except ValueError as e:
      if len(forms) == 1 and not str(e).startswith(f"{where}{name}: "):
        raise  # inside the value: that element named
  what = " or ".join(["null"] + [_describe(t, v) for t, v in forms])
  raise ValueError(f"{where}{name}: expected {what}, got {_show(value)}")


def load_config(cls, path: str | None = None, overrides: dict | None = None,
                flag: str = "--config"):
  """A dataclass config `cls` from its defaults, then the JSON object in `path`, then
  `overrides` (None values are not given); every value checked against its field's default
  (the module docstring). ValueError `{flag} {path}: {key}: …` naming the key (and the file,
  for the file's values), unknown keys included."""
  fields = {f.name: f for f in dataclasses.fields(cls)}
  hints = typing.get_type_hints(cls)
  variable = set(getattr(cls, "VARIABLE_LENGTH", ()))
  alternatives = getattr(cls, "ALTERNATIVES", {})

  def checked(where, values):
    unknown = sorted(set(values) - set(fields))
    if unknown:
      raise ValueError(f"{where}unknown config key(s) {unknown}; known: {sorted(fields)}")
    out = {}
    for name, value in values.items():
      field = fields[name]
      default = field.default if field.default is not dataclasses.MISSING else \
          field.default_factory()
      if default is None:
        out[name] = _typed(where, name, value, hints[name])
      elif type(None) in typing.get_args(hints[name]):  # X | None, its default an X
        out[name] = None if value is None else _checked(
            where, name, value, default, variable=name in variable, nullable=True)
      else:
        out[name] = _checked(where, name, value, default, variable=name in variable,
                             alternatives=alternatives)
    return out

  values = {}
  if path:
    data = read_json(path, flag)
    if not isinstance(data, dict):
      raise ValueError(f"{flag} {path}: expected a JSON object of config keys, got "
                       f"{_show(data)}")
    values = checked(f"{flag} {path}: ", data)
  values.update(checked("", {k: v for k, v in (overrides or {}).items() if v is not None}))
  return cls(**values)


# ---- outputs ----

def check_output(path: str, flag: str = "--out", *, folder: bool = False,
                 given: str | None = None):
  """ValueError `{flag} {given}: …` unless `path` can be written: a file whose folder exists
  and is writable, with no folder in its place and, if it exists, writable itself; or
  (`folder`) a folder, made with its parents, with no file in the way and the nearest folder
  that exists writable. `given`: the flag's value, if `path` is derived from it (default
  `path`)."""
  given = path if given is None else given
  where = f"{flag} {given}"
  at = "" if os.path.abspath(path) == os.path.abspath(given) else f" at {path}"
  if folder:
    if os.path.exists(path) and not os.path.isdir(path):
      raise ValueError(f"{where}: a file is in the way{at}")
    existing = os.path.abspath(path)
    while not os.path.exists(existing):
      existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
      raise ValueError(f"{where}: a file is in the way at {existing}")
    if not os.access(existing, os.W_OK | os.X_OK):
      raise ValueError(f"{where}: folder {existing} is read-only")
    return
  if os.path.isdir(path):
    raise ValueError(f"{where}: a folder is in the way{at}")
  parent = os.path.dirname(os.path.abspath(path))
  if not os.path.isdir(parent):
    if os.path.exists(parent):
      raise ValueError(f"{where}: a file is in the way at {parent}")
    raise ValueError(f"{where}: folder {parent} does not exist")
  if not os.access(parent, os.W_OK | os.X_OK):
    raise ValueError(f"{where}: folder {parent} is read-only")
  if os.path.exists(path) and not os.access(path, os.W_OK):
    raise ValueError(f"{where}: {path} is read-only")


def _suffix(path) -> str:
  return os.path.splitext(os.fspath(path))[1].lower()


def check_figure(path: str, flag: str = "--out"):
  """`check_output`, and a suffix matplotlib writes (.png, .pdf, .svg, …)."""
  from matplotlib.backend_bases import FigureCanvasBase

  formats = FigureCanvasBase.get_supported_filetypes()
  if _suffix(path)[1:] not in formats:
    raise ValueError(f"{flag} {path}: a figure is written as one of "
                     f"{', '.join('.' + f for f in sorted(formats))}; got "
                     f"{_suffix(path) or 'no suffix'}")
  check_output(path, flag)


def check_video(path: str, flag: str = "--video"):
  """`check_output`, and what `dcmjax.video.render` needs to write `path`: its suffix (.gif
  or .mp4), ffmpeg on PATH for .mp4, and an OpenGL backend that renders."""
  from dcmjax import video

  if _suffix(path) not in video.SUFFIXES:
    raise ValueError(f"{flag} {path}: a video is written as {' or '.join(video.SUFFIXES)}; got "
                     f"{_suffix(path) or 'no suffix'}")
  check_output(path, flag)
  if _suffix(path) == ".mp4" and shutil.which("ffmpeg") is None:
    raise ValueError(f"{flag} {path}: writing .mp4 needs an ffmpeg binary on PATH and there "
                     "is none: install ffmpeg or write a .gif")
  try:
    video.gl_backend()
  except RuntimeError as e:
    raise ValueError(f"{flag} {path}: {e}") from None
