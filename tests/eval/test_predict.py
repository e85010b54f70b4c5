"""Prediction on a clip folder: sliding windows, combination, written files, no-LiDAR clips, errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import eval_fixtures as ef
from drivemvs_jax import baselines, evaluate, predict, visualize
from drivemvs_jax.data import clip_folder


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
  return ef.exported_clip(tmp_path_factory)


class Recorder:
  """Wraps a predictor and records every window's input arrays and output depth."""

  def __init__(self, inner):
    self.inner = inner
    self.name = "recorder"
    self.calls = []

  def predict(self, arrays):
    out = self.inner.predict(arrays)
    self.calls.append(({k: np.array(v) for k, v in arrays.items()}, np.array(out["depth"])))
    return out


class WindowConstant:
  """Depth 2 ** (index of the call) everywhere: makes the window combination a closed form."""

  name = "window_constant"

  def __init__(self):
    self.calls = 0

  def predict(self, arrays):
    b, t, _, h, w, _ = arrays["images"].shape
    self.calls += 1
    return {"depth": np.full((b, t, h, w), 2.0 ** (self.calls - 1), np.float32)}


def test_sliding_windows():
  assert predict.sliding_windows(12, 4, 3) == [0, 3, 6, 8]
  assert predict.sliding_windows(12, 4, 4) == [0, 4, 8]
  assert predict.sliding_windows(3, 4, 2) == [0]


def test_predict_writes_png_npy_ply_matching_the_predictor(clip, tmp_path):
  # Reference prompt only: a function of the frame alone. The transferred source prompts also
  # depend on the window's re-centred float32 poses (1-ulp differences between windows).
  rec = Recorder(baselines.DensifyPredictor("nearest", transfer=False))
  out = tmp_path / "out"
  summary = predict.predict_clip(rec, clip, out, None, stride=1, combine="last", ply_stride=2,
                                 progress=False)
  assert summary["frames"] == ef.CLIP_FRAMES and summary["windows"] == ef.CLIP_FRAMES - 1
  assert json.loads((out / "predict.json").read_text())["combine"] == "last"
  seq = clip_folder.read_clip(clip)
  # combine='last' with stride 1 and T=2: frame f comes from window f - 1 (frame 0: window 0).
  for f in range(ef.CLIP_FRAMES):
    w = max(f - 1, 0)
    expected = rec.calls[w][1][0, f - w]
    npy = np.load(out / "depth" / f"{f:06d}.npy")
    np.testing.assert_array_equal(npy, expected)  # model size == clip size here
    png = visualize.read_depth_png(out / "depth" / f"{f:06d}.png")
    assert np.abs(png - expected).max() <= 0.5 / 256 + 1e-6
    xyz, rgb = visualize.read_ply(out / "ply" / f"{f:06d}.ply")
    sub = npy[::2, ::2]
    assert xyz.shape[0] == int(np.count_nonzero(sub > 0))
    # The points reproject onto the subsampled pixel centres at their depth.
    cam = xyz.astype(np.float64) @ seq.cam_T_world[f][:3, :3].T + seq.cam_T_world[f][:3, 3]
    uv = cam @ seq.K[f].T
    rows, cols = np.nonzero(sub > 0)
    np.testing.assert_allclose(uv[:, 0] / uv[:, 2], cols * 2 + 0.5, atol=1e-3)
    np.testing.assert_allclose(uv[:, 1] / uv[:, 2], rows * 2 + 0.5, atol=1e-3)
    np.testing.assert_allclose(cam[:, 2], sub[rows, cols], rtol=1e-5)
    np.testing.assert_array_equal(rgb, seq.image(f)[::2, ::2][rows, cols])
  assert (out / "vis" / "000000.png").is_file()
  # The windows carried LiDAR prompts and a prompt-derived depth range.
  arrays = rec.calls[0][0]
  assert np.all(arrays["prompt"][0, :, 0].reshape(2, -1).max(-1) > 0)
  assert "depth" not in arrays


def test_mean_combination_is_the_geometric_mean_over_windows(clip, tmp_path):
  summary = predict.predict_clip(WindowConstant(), clip, tmp_path, None, stride=1,
                                 combine="mean", ply=False, max_frames=5, progress=False)
  assert summary["frames"] == 5 and summary["windows"] == 4
  # Frame f (1 <= f <= 3) is in windows f-1 and f: depths 2^(f-1), 2^f -> 2^(f-0.5).
  expected = [1.0, 2 ** 0.5, 2 ** 1.5, 2 ** 2.5, 8.0]
  for f, value in enumerate(expected):
    np.testing.assert_allclose(np.load(tmp_path / "depth" / f"{f:06d}.npy"), value, rtol=1e-6)


def test_clip_without_lidar_and_other_model_size(clip, tmp_path):
  bare = ef.no_lidar_copy(clip, tmp_path / "bare")
  config = evaluate.with_defaults(None)
  config.data.image_hw = (32, 64)  # aspect 2:1 on a 3:2 clip: centre crop of 96x48
  config.data.frames_per_clip = 3
  rec = Recorder(baselines.ConstantPredictor(7.0))
  out = tmp_path / "out"
  summary = predict.predict_clip(rec, bare, out, config, stride=3, ply=False, video=True,
                                 progress=False)
  assert not summary["lidar"] and summary["windows"] == 4
  for arrays, _ in rec.calls:
    assert not np.any(arrays["prompt"])
    np.testing.assert_allclose(arrays["depth_range"][0], config.data.depth_range.fixed)
    assert arrays["images"].shape[3:5] == (32, 64)
  depth = np.load(out / "depth" / "000004.npy")
  assert depth.shape == ef.CLIP_HW
  np.testing.assert_array_equal(depth[8:56], 7.0)  # the crop box rows 8..55
  assert not np.any(depth[:8]) and not np.any(depth[56:])
  assert summary["video"]
  # The video holds one frame per clip frame, each the vis picture (image | depth) of that
  # frame at its size; mp4v is lossy, so the pixels are compared on average. (cv2 reports
  # no frame count for this container: the frames are counted by reading them.)
  cap = cv2.VideoCapture(str(out / "depth.mp4"))
  assert cap.isOpened()
  frames = []
  while True:
    ok, frame = cap.read()
    if not ok:
      break
    frames.append(frame[..., ::-1])
  cap.release()
  assert len(frames) == ef.CLIP_FRAMES
  for f, frame in enumerate(frames):
    vis = cv2.imread(str(out / "vis" / f"{f:06d}.png"))[..., ::-1]
    assert frame.shape == vis.shape == (ef.CLIP_HW[0], 2 * ef.CLIP_HW[1], 3)
    error = np.abs(frame.astype(np.float64) - vis).mean()
    assert error < 4.0, (f, error)  # measured <= 2.9; the next frame's picture: >= 5.7


def test_malformed_clip_error_names_the_file(clip, tmp_path):
  bad = ef.no_lidar_copy(clip, tmp_path / "bad")
  lines = (bad / "poses.txt").read_text().splitlines()
  (bad / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
  with pytest.raises(clip_folder.ClipFormatError, match=r"predict: .*poses\.txt"):
    predict.predict_clip(baselines.ConstantPredictor(1.0), bad, tmp_path / "out", None,
                         progress=False)
