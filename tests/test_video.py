"""dcmjax.video: GIF/MP4 of a rollout with the push arrow, headless, atomic."""

import os
import shutil
import stat

import numpy as np
import pytest
from PIL import Image, ImageSequence

from dcmjax import video
from envs.humanoid import model as humanoid_model

W, H = 160, 120


@pytest.fixture(scope="module")
def model():
  return humanoid_model.load_model()


@pytest.fixture(scope="module")
def stand(model):
  return humanoid_model.stand_data(model).qpos.copy()


def walk(stand, n=6, dx=0.3):
  """n stand poses with the pelvis moved dx m along x over the rows."""
  qpos = np.tile(stand, (n, 1))
  qpos[:, 0] += np.linspace(0.0, dx, n)
  return qpos


def test_frame_rows_real_time():
  np.testing.assert_array_equal(video.frame_rows(6, 1 / 30, 30.0), np.arange(6))
  np.testing.assert_array_equal(video.frame_rows(61, 0.01, 25.0), np.arange(0, 61, 4))
  np.testing.assert_array_equal(video.frame_rows(3, 0.1, 30.0), [0, 0, 1, 1, 1, 2, 2])  # repeats rows
  with pytest.raises(ValueError, match="dt"):
    video.frame_rows(3, 0.0, 20.0)
  with pytest.raises(ValueError, match="fps"):
    video.frame_rows(3, 0.1, -1.0)


def test_gif_frames_size_and_motion(model, stand, tmp_path):
  path = tmp_path / "walk.gif"
  assert video.render(model, walk(stand), path, dt=1 / 30, fps=30, width=W, height=H) == path
  frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(path))]
  assert len(frames) == 6
  assert frames[0].shape == (H, W, 3)
  for a, b in zip(frames, frames[1:]):
    assert np.any(a != b)  # the pelvis moved, so the floor scrolls past the tracking camera
  assert os.listdir(tmp_path) == ["walk.gif"]  # no temporary file left
  assert stat.S_IMODE(os.stat(path).st_mode) == 0o644


def test_push_arrow_is_drawn(model, stand):
  plain = video.frame(model, stand, width=W, height=H)
  zero = video.frame(model, stand, np.zeros(3), width=W, height=H)
  pushed = video.frame(model, stand, [300.0, 0.0, 0.0], width=W, height=H)
  assert plain.shape == (H, W, 3) and plain.dtype == np.uint8
  np.testing.assert_array_equal(plain, zero)  # no arrow for a zero force
  changed = np.any(pushed != plain, axis=2)
  assert changed.sum() > 50
  red = pushed[changed].astype(int)
  assert np.mean(red[:, 0] > red[:, 1] + 40) > 0.5  # mostly red pixels


def test_bad_inputs(model, stand, tmp_path):
  qpos = walk(stand)
  gif = tmp_path / "x.gif"
  with pytest.raises(ValueError, match=rf"qpos: expected shape \(T, {model.nq}\)"):
    video.render(model, stand, gif, dt=0.1)
  with pytest.raises(ValueError, match=r"qpos: expected shape"):
    video.render(model, qpos[:, :7], gif, dt=0.1)
  bad = qpos.copy()
  bad[3, 2] = np.nan
  with pytest.raises(ValueError, match="qpos: row 3 contains NaN"):
    video.render(model, bad, gif, dt=0.1)
  with pytest.raises(ValueError, match="'.avi'"):
    video.render(model, qpos, tmp_path / "x.avi", dt=0.1)
  with pytest.raises(ValueError, match="pelvis body 'torso_xyz'"):
    video.render(model, qpos, gif, dt=0.1, pelvis_body="torso_xyz")
  with pytest.raises(ValueError, match=r"push: expected shape \(T, 3\)"):
    video.render(model, qpos, gif, dt=0.1, push=np.zeros((6, 2)))
  with pytest.raises(ValueError, match="push: expected 6 rows"):
    video.render(model, qpos, gif, dt=0.1, push=np.zeros((5, 3)))
  with pytest.raises(ValueError, match="dt"):
    video.render(model, qpos, gif, dt=0.0)
  with pytest.raises(ValueError, match="fps"):
    video.render(model, qpos, gif, dt=0.1, fps=0.0)
  with pytest.raises(ValueError, match="qpos_row"):
    video.frame(model, qpos)
  assert os.listdir(tmp_path) == []


def test_mp4(model, stand, tmp_path):
  path = tmp_path / "walk.mp4"
  if shutil.which("ffmpeg") is None:
    with pytest.raises(RuntimeError, match=r"ffmpeg.*\.gif"):
      video.render(model, walk(stand), path, dt=1 / 30, width=W, height=H)
    assert os.listdir(tmp_path) == []
  else:
    video.render(model, walk(stand), path, dt=1 / 30, width=W, height=H)
    with open(path, "rb") as f:
      assert f.read(12)[4:8] == b"ftyp"  # an MP4 container


def test_mp4_pipes_raw_frames(model, stand, tmp_path, monkeypatch):
  """With a stand-in ffmpeg that stores its stdin: 6 frames of W×H×3 bytes reach it."""
  bin_dir = tmp_path / "bin"
  bin_dir.mkdir()
  fake = bin_dir / "ffmpeg"
  fake.write_text('#!/bin/sh\nfor a; do out="$a"; done\ncat > "$out"\n')
  fake.chmod(0o755)
  monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
  path = tmp_path / "walk.mp4"
  video.render(model, walk(stand), path, dt=1 / 30, fps=30, width=W, height=H)
  assert os.path.getsize(path) == 6 * W * H * 3
  assert sorted(os.listdir(tmp_path)) == ["bin", "walk.mp4"]


def test_no_headless_backend_says_how_to_fix(monkeypatch):
  monkeypatch.delenv("MUJOCO_GL", raising=False)
  monkeypatch.setattr(video, "_backend", None)
  monkeypatch.setattr(video, "_probe", lambda backend: f"lib{backend} not found")
  with pytest.raises(RuntimeError, match=r"egl: libegl not found; osmesa: libosmesa not found"
                     r".*libegl1.*libosmesa6"):
    video.gl_backend()
