"""Videos of a humanoid rollout: qpos rows to a GIF or an MP4, the push as an arrow.

`render` shows the rows nearest to the frame times k/fps (s), k = 0, 1, …, so
the video plays in real time whatever the row spacing `dt` (s). Each frame sets
`qpos` on an `MjData`, runs `mj_forward` (no stepping) and draws it with
`mujoco.Renderer` from a free camera that follows the pelvis from the side
(`View`; +x runs left to right). The push (N, world frame, applied at the
pelvis centre of mass) is a red arrow whose head touches the pelvis, pointing
along the force, `View.push_scale` m long per N (1 m per 200 N); no arrow
while the force is zero.

".gif" is written with Pillow (it merges identical consecutive frames into one
longer frame; GIF delays are whole centiseconds), ".mp4" by piping raw frames
to an `ffmpeg` binary on PATH. Writing is atomic: a temporary file in the
target's folder, then `os.replace`.

Rendering is headless. If MUJOCO_GL is set it is used as is; otherwise the
first of "egl" (libEGL, e.g. Debian's libegl1) and "osmesa" (libOSMesa,
libosmesa6) that can render is chosen, checked in a subprocess, and
MUJOCO_GL and PYOPENGL_PLATFORM are set to it before the first GL context.
"""

import dataclasses
import importlib
import os
import shutil
import subprocess
import sys
import tempfile

import mujoco
import numpy as np
from PIL import Image

SUFFIXES = (".gif", ".mp4")
HEADLESS_BACKENDS = ("egl", "osmesa")


@dataclasses.dataclass(frozen=True)
class View:
  """The tracking camera and the push arrow."""
  distance: float = 3.0         # m, camera to look-at point
  azimuth: float = 100.0        # deg; 90 looks along +y, so +x is to the right
  elevation: float = -12.0      # deg; negative looks down
  lookat_z: float = 0.8         # m, fixed height of the look-at point
  push_scale: float = 1 / 200   # m of arrow per N
  arrow_width: float = 0.04     # m
  arrow_rgba: tuple[float, float, float, float] = (0.9, 0.1, 0.1, 1.0)


# ---- headless GL ----

_PROBE = ("import mujoco\n"
          "r = mujoco.Renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), 8, 8)\n"
          "r.render()\n"
          "r.close()\n")
_backend = None


def _probe(backend):
  """None if `backend` renders in a fresh process, else why not (one line)."""
  env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
  try:
    p = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                       text=True, timeout=60)
  except (OSError, subprocess.TimeoutExpired) as e:
    return str(e)
  if p.returncode == 0:
    return None
  lines = [l for l in p.stderr.strip().splitlines() if l.strip()]
  return lines[-1] if lines else f"exit status {p.returncode}"


def gl_backend() -> str:
  """The MuJoCo GL backend renders use: MUJOCO_GL if set, else the first headless one that works.

  RuntimeError if none works, saying what was tried and how to fix it.
  """
  global _backend
  if _backend is not None:
    return _backend
  chosen = os.environ.get("MUJOCO_GL", "").strip()
  if not chosen:
    errors = {}
    for backend in HEADLESS_BACKENDS:
      errors[backend] = _probe(backend)
      if errors[backend] is None:
        chosen = backend
        break
    else:
      tried = "; ".join(f"{b}: {e}" for b, e in errors.items())
      raise RuntimeError(
          f"no headless OpenGL backend works (tried {tried}). Install libEGL "
          "(apt-get install libegl1) or OSMesa (apt-get install libosmesa6), "
          "or set MUJOCO_GL to a backend that works here.")
    os.environ["MUJOCO_GL"] = chosen
    os.environ["PYOPENGL_PLATFORM"] = chosen
    # mujoco picks its GLContext class from MUJOCO_GL when it is imported, which
    # has happened by now; re-import the module the Renderer takes it from.
    gl_context = getattr(sys.modules[mujoco.Renderer.__module__], "gl_context", None)
    if gl_context is not None:
      importlib.reload(gl_context)
  _backend = chosen
  return _backend


def _renderer(model, width, height):
  if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))
          and width > 0 and height > 0):
    raise ValueError(f"video size must be positive integers, got {width}x{height}")
  backend = gl_backend()
  try:
    return mujoco.Renderer(model, int(height), int(width))
  except ValueError:
    raise  # larger than the model's offscreen buffer; mujoco's message says so
  except Exception as e:
    raise RuntimeError(f"cannot render with MUJOCO_GL={backend!r}: {e}. Unset MUJOCO_GL to "
                       f"try {', '.join(HEADLESS_BACKENDS)}, or install libegl1 or libosmesa6."
                       ) from e


# ---- input checks ----

def _body(model, name):
  body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
  if body < 0:
    raise ValueError(f"pelvis body {name!r} not in the model")
  return body


def _rows(name, value, width):
  """`value` as a finite float64 (T, width) array; ValueError naming the problem."""
  try:
    a = np.asarray(value, float)
  except (TypeError, ValueError):
    raise ValueError(f"{name}: not numeric") from None
  if a.ndim != 2 or a.shape[1] != width:
    raise ValueError(f"{name}: expected shape (T, {width}), got {a.shape}")
  if a.shape[0] == 0:
    raise ValueError(f"{name}: no rows")
  bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
  if bad.size:
    raise ValueError(f"{name}: row {bad[0]} contains NaN or inf ({bad.size} bad rows)")
  return a


def _row(name, value, width):
  if np.shape(value) != (width,):
    raise ValueError(f"{name}: expected shape ({width},), got {np.shape(value)}")
  return _rows(name, np.reshape(value, (1, width)), width)[0]


def _positive(name, value):
  if not (np.isfinite(value) and value > 0):
    raise ValueError(f"{name} must be finite and > 0, got {value}")
  return float(value)


def _suffix(path):
  suffix = os.path.splitext(os.fspath(path))[1].lower()
  if suffix not in SUFFIXES:
    raise ValueError(f"video suffix {suffix or '(none)'!r} not supported: use .gif or .mp4")
  return suffix


def _ffmpeg():
  exe = shutil.which("ffmpeg")
  if exe is None:
    raise RuntimeError("writing .mp4 needs an ffmpeg binary on PATH and there is none: "
                       "install ffmpeg (e.g. apt-get install ffmpeg) or write a .gif")
  return exe


# ---- frames ----

def frame_rows(n_rows: int, dt: float, fps: float) -> np.ndarray:
  """Indices of the rows (spaced dt s) nearest to the frame times k/fps s, up to the last row."""
  dt, fps = _positive("dt", dt), _positive("fps", fps)
  n = int(np.floor((n_rows - 1) * dt * fps + 1e-9)) + 1
  return np.minimum(np.rint(np.arange(n) / (fps * dt)).astype(int), n_rows - 1)


def _draw(renderer, data, body, qpos, push, view):
  """Sets qpos, runs mj_forward and renders one (H, W, 3) uint8 frame."""
  model = renderer.model
  data.qpos[:] = qpos
  mujoco.mj_forward(model, data)
  cam = mujoco.MjvCamera()
  cam.type = mujoco.mjtCamera.mjCAMERA_FREE
  cam.distance, cam.azimuth, cam.elevation = view.distance, view.azimuth, view.elevation
  cam.lookat[:] = (data.xpos[body, 0], data.xpos[body, 1], view.lookat_z)
  renderer.update_scene(data, camera=cam)
  scene = renderer.scene
  if push is not None and np.any(push != 0) and scene.ngeom < scene.maxgeom:
    tip = data.xipos[body].copy()
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3),
                        np.eye(3).ravel(), np.asarray(view.arrow_rgba, np.float32))
    mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_ARROW, view.arrow_width,
                         tip - view.push_scale * push, tip)
    scene.ngeom += 1
  return renderer.render()


def frame(model: mujoco.MjModel, qpos_row, push_row=None, *, pelvis_body: str = "pelvis",
          width: int = 640, height: int = 480, view: View = View()) -> np.ndarray:
  """One (height, width, 3) uint8 image of qpos_row (nq,), push_row (3,) N at the pelvis."""
  qpos = _row("qpos_row", qpos_row, model.nq)
  push = None if push_row is None else _row("push_row", push_row, 3)
  body = _body(model, pelvis_body)
  with _renderer(model, width, height) as renderer:
    return _draw(renderer, mujoco.MjData(model), body, qpos, push, view)


# ---- writers ----

def _write_gif(tmp, images, fps):
  first = next(images)
  first.save(tmp, format="GIF", save_all=True, append_images=images,
             duration=round(1000 / fps), loop=0)


def _write_mp4(tmp, images, fps, exe, width, height):
  cmd = [exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
         "-s", f"{width}x{height}", "-r", repr(fps), "-i", "-", "-an",
         "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-pix_fmt", "yuv420p", "-f", "mp4", tmp]
  with tempfile.TemporaryFile() as log:
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=log)
    try:
      for image in images:
        proc.stdin.write(image.tobytes())
    except BrokenPipeError:
      pass  # ffmpeg quit; its log says why
    finally:
      try:
        proc.stdin.close()
      except BrokenPipeError:
        pass
      rc = proc.wait()
    if rc != 0:
      log.seek(0)
      tail = log.read().decode(errors="replace").strip()[-2000:]
      raise RuntimeError(f"ffmpeg failed (exit status {rc}): {tail}")


def _atomic_write(path, suffix, write):
  """Calls write(tmp) on a temporary file beside path, then moves it onto path."""
  folder = os.path.dirname(os.path.abspath(os.fspath(path)))
  fd, tmp = tempfile.mkstemp(suffix=suffix, prefix=f".{os.path.basename(os.fspath(path))}.",
                             dir=folder)
  os.close(fd)
  try:
    write(tmp)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
  except BaseException:
    try:
      os.unlink(tmp)
    except FileNotFoundError:
      pass
    raise


def render(model: mujoco.MjModel, qpos, path, *, dt: float, push=None,
           pelvis_body: str = "pelvis", fps: float = 30.0, width: int = 640,
           height: int = 480, view: View = View()):
  """Writes the rollout qpos (T, nq), rows dt s apart, as a video at fps to path (.gif/.mp4).

  push: optional (T, 3) N, world frame, applied at the pelvis, drawn as an arrow.
  Returns path. ValueError on bad input; RuntimeError if GL or ffmpeg is missing.
  """
  suffix = _suffix(path)
  qpos = _rows("qpos", qpos, model.nq)
  if push is not None:
    push = _rows("push", push, 3)
    if push.shape[0] != qpos.shape[0]:
      raise ValueError(f"push: expected {qpos.shape[0]} rows like qpos, got {push.shape[0]}")
  body = _body(model, pelvis_body)
  fps = _positive("fps", fps)
  rows = frame_rows(qpos.shape[0], dt, fps)
  exe = _ffmpeg() if suffix == ".mp4" else None

  with _renderer(model, width, height) as renderer:
    data = mujoco.MjData(model)
    images = (Image.fromarray(_draw(renderer, data, body, qpos[i],
                                    None if push is None else push[i], view)) for i in rows)
    if suffix == ".gif":
      _atomic_write(path, suffix, lambda tmp: _write_gif(tmp, images, fps))
    else:
      _atomic_write(path, suffix, lambda tmp: _write_mp4(tmp, images, fps, exe, width, height))
  return path
