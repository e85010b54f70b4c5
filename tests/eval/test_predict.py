"""Prediction on a clip folder, and the Python API and exported weights on the same tiny model."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import eval_fixtures as ef
import drivemvs_jax
from drivemvs_jax import api, baselines, eval as evaluate, predict, visualize
from drivemvs_jax.data import clip_folder
from drivemvs_jax.data import transforms
from video_frames import read_rgb_frames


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
  # depth.npz: the whole clip as the per-frame files, with the K and poses the points use.
  npz = np.load(out / "depth.npz")
  assert sorted(npz.files) == summary["npz_keys"] == ["K", "depth", "frame_index", "world_T_cam"]
  assert npz["depth"].dtype == np.float32 and npz["depth"].shape == (ef.CLIP_FRAMES,) + ef.CLIP_HW
  np.testing.assert_array_equal(npz["frame_index"], np.arange(ef.CLIP_FRAMES))
  world_T_cam = np.linalg.inv(seq.cam_T_world.astype(np.float64))
  np.testing.assert_array_equal(npz["K"], seq.K)
  np.testing.assert_allclose(npz["world_T_cam"], world_T_cam, atol=1e-12)
  frames_depth = np.stack([np.load(out / "depth" / f"{f:06d}.npy") for f in range(ef.CLIP_FRAMES)])
  np.testing.assert_array_equal(npz["depth"], frames_depth)
  assert not list(out.glob(".*.tmp.npy"))  # the memory-mapped temporaries are gone
  # points_world.ply: every frame's stride-2 points in world coordinates, one mean point per
  # occupied 0.2 m voxel, as a float64 reference computes them.
  voxels = {}
  for f in range(ef.CLIP_FRAMES):
    sub = frames_depth[f][::2, ::2].astype(np.float64)
    rows, cols = np.nonzero(sub > 0)
    z = sub[rows, cols]
    fx, fy, cx, cy = seq.K[f][0, 0], seq.K[f][1, 1], seq.K[f][0, 2], seq.K[f][1, 2]
    cam = np.stack([(cols * 2 + 0.5 - cx) / fx * z, (rows * 2 + 0.5 - cy) / fy * z, z], -1)
    world = cam @ world_T_cam[f][:3, :3].T + world_T_cam[f][:3, 3]
    for key, point in zip(map(tuple, np.floor(world / 0.2).astype(np.int64)), world):
      voxels.setdefault(key, []).append(point)
  fused_xyz, _ = visualize.read_ply(out / "points_world.ply")
  assert summary["fuse_voxel"] == 0.2 and summary["fused_points"] == len(voxels)
  assert fused_xyz.shape[0] == len(voxels) < sum(map(len, voxels.values()))
  reference = np.array([np.mean(voxels[k], axis=0) for k in sorted(voxels)])
  np.testing.assert_allclose(fused_xyz, reference, rtol=1e-6, atol=1e-5)
  # The windows carried LiDAR prompts and a prompt-derived depth range.
  arrays = rec.calls[0][0]
  assert np.all(arrays["prompt"][0, :, 0].reshape(2, -1).max(-1) > 0)
  assert "depth" not in arrays


def test_prompt_images_stand_in_for_lidar(clip, tmp_path):
  # prompt/ PNGs made by projecting each frame's LiDAR at the clip's own size (the model's
  # size here) give the network the LiDAR prompts, to the PNG's quantum (1/256 m).
  seq = clip_folder.read_clip(clip)
  frames = []
  for f in range(len(seq)):
    frame = seq.frame(f)
    prompt = transforms.project_points(frame["lidar_points"], seq.cam_T_lidar, seq.K[f],
                                       seq.image_hw)
    frames.append({"image": frame["image"], "K": seq.K[f], "cam_T_world": seq.cam_T_world[f],
                   "prompt_depth": prompt})
  images_clip = clip_folder.write_clip(tmp_path / "prompt_clip", frames, fps=seq.fps)
  rec_lidar = Recorder(baselines.DensifyPredictor("nearest", transfer=False))
  rec_image = Recorder(baselines.DensifyPredictor("nearest", transfer=False))
  predict.predict_clip(rec_lidar, clip, tmp_path / "a", None, ply=False, progress=False)
  summary = predict.predict_clip(rec_image, images_clip, tmp_path / "b", None, ply=False,
                                 progress=False)
  assert summary["prompt_images"] and not summary["lidar"]
  assert len(rec_lidar.calls) == len(rec_image.calls)
  for (a, _), (b, _) in zip(rec_lidar.calls, rec_image.calls):
    np.testing.assert_array_equal(a["prompt"] > 0, b["prompt"] > 0)
    assert np.any(a["prompt"] > 0)
    np.testing.assert_allclose(b["prompt"], a["prompt"], atol=0.5 / 256 + 1e-6)
    np.testing.assert_allclose(b["depth_range"], a["depth_range"], rtol=2e-3)


def test_mean_combination_is_the_geometric_mean_over_windows(clip, tmp_path):
  summary = predict.predict_clip(WindowConstant(), clip, tmp_path, None, stride=1,
                                 combine="mean", fuse_voxel=0, max_frames=5, progress=False)
  assert summary["frames"] == 5 and summary["windows"] == 4
  # fuse_voxel=0: the per-frame clouds only; depth.npz holds the frames that ran.
  assert (tmp_path / "ply" / "000004.ply").is_file()
  assert not (tmp_path / "points_world.ply").exists() and summary["fused_points"] == 0
  assert np.load(tmp_path / "depth.npz")["depth"].shape == (5,) + ef.CLIP_HW
  # Frame f (1 <= f <= 3) is in windows f-1 and f: depths 2^(f-1), 2^f -> 2^(f-0.5).
  expected = [1.0, 2 ** 0.5, 2 ** 1.5, 2 ** 2.5, 8.0]
  for f, value in enumerate(expected):
    np.testing.assert_allclose(np.load(tmp_path / "depth" / f"{f:06d}.npy"), value, rtol=1e-6)


def test_clip_without_lidar_and_other_model_size(clip, tmp_path):
  bare = ef.no_lidar_copy(clip, tmp_path / "bare")
  config = evaluate.with_defaults(None)
  config.data.image_hw = (32, 64)  # aspect 2:1 on a 3:2 clip: the whole frame, resized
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
  np.testing.assert_array_equal(depth, 7.0)  # every pixel (the old centre crop: rows 8..55)
  assert summary["eval_fit"] == "resize" and summary["crop_box_xywh"] == [0, 0, 96, 64]
  assert summary["video"]
  assert summary["video_codec"] == ("h264" if visualize.h264_backend() else "mp4v")
  # The video holds one frame per clip frame, each the vis picture (image | depth) of that
  # frame at its size; mp4v is lossy, so the pixels are compared on average. (cv2 reports
  # no frame count for this container: the frames are counted by reading them.)
  frames = read_rgb_frames(out / "depth.mp4")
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


# ------------------------------------------------------------------------------------------
# The Python API, the CLI and exported weights on one tiny model
# ------------------------------------------------------------------------------------------

MODEL_HW = ef.MODEL_HW
FRAMES = ef.API_FRAMES
_clip_arrays = ef.clip_arrays


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  return ef.random_test_variant_workdir(tmp_path_factory)


def test_api_equals_the_predict_command(workdir, clip, tmp_path):
  out = tmp_path / "cli"
  assert predict.main(["--workdir", str(workdir), "--clip", str(clip), "--out", str(out),
                       "--no_ply", "--quiet", "--combine", "mean",
                       "--max_frames", str(FRAMES)]) == 0
  summary = json.loads((out / "predict.json").read_text())
  assert summary["model_hw"] == list(MODEL_HW) and summary["frames"] == FRAMES
  assert summary["model_dtype"] == "float32"
  model = drivemvs_jax.load(workdir)
  assert isinstance(model, api.DepthModel) and tuple(model.config.data.image_hw) == MODEL_HW
  depth = model.predict_clip(**_clip_arrays(clip), combine="mean")
  assert depth.shape == (FRAMES,) + ef.CLIP_HW and np.all(depth > 0)
  for f in range(FRAMES):
    np.testing.assert_array_equal(depth[f], np.load(out / "depth" / f"{f:06d}.npy"),
                                  err_msg=f"frame {f}")
  # The sky probability comes from the same forward (the depth is unchanged), in [0, 1].
  same, sky = model.predict_clip(**_clip_arrays(clip), combine="mean", return_sky=True)
  np.testing.assert_array_equal(same, depth)
  assert sky.shape == depth.shape and np.all((sky >= 0) & (sky <= 1)) and np.ptp(sky) > 0
  # The command's depth.npz holds both, as the API gives them; --no_ply: no fused cloud.
  npz = np.load(out / "depth.npz")
  assert summary["npz_keys"] == sorted(npz.files) and "sky_prob" in npz.files
  np.testing.assert_array_equal(npz["depth"], depth)
  np.testing.assert_array_equal(npz["sky_prob"], sky)
  assert not (out / "points_world.ply").exists() and not (out / "ply").exists()
  # The LiDAR prompts reach the network: without them the depth changes.
  bare = model.predict_clip(**_clip_arrays(clip), prompt_mode="none")
  assert np.abs(np.log(bare / depth)).mean() > 1e-4


def _resized_clip(clip, dst, hw, frames=FRAMES):
  """The clip's first frames resized to `hw` (K scaled per axis, LiDAR and poses as they are)."""
  seq = clip_folder.read_clip(clip)
  scale = np.diag([hw[1] / ef.CLIP_HW[1], hw[0] / ef.CLIP_HW[0], 1.0])
  rows = [{"image": cv2.resize(seq.image(f), (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR),
           "K": scale @ seq.K[f], "cam_T_world": seq.cam_T_world[f],
           "lidar_points": seq.lidar(f)} for f in range(frames)]
  return clip_folder.write_clip(dst, rows, cam_T_lidar=seq.cam_T_lidar, fps=seq.fps)


def test_predict_writes_depth_at_every_pixel_of_any_frame_size(workdir, clip, tmp_path):
  # The model's input is always its own 64x96 (no new compilation); the depth covers every
  # pixel of a 4:3 clip and of a KITTI-sized 1242x375 one (the old centre crop kept 40 %).
  for hw in ((192, 256), (375, 1242)):
    wide = _resized_clip(clip, tmp_path / f"clip_{hw[1]}", hw)
    out = tmp_path / f"out_{hw[1]}"
    assert predict.main(["--workdir", str(workdir), "--clip", str(wide), "--out", str(out),
                         "--no_ply", "--quiet"]) == 0
    summary = json.loads((out / "predict.json").read_text())
    assert summary["model_hw"] == list(MODEL_HW) and summary["image_hw"] == list(hw)
    assert summary["eval_fit"] == "resize" and summary["crop_box_xywh"] == [0, 0, hw[1], hw[0]]
    for f in range(FRAMES):
      depth = np.load(out / "depth" / f"{f:06d}.npy")
      assert depth.shape == hw and np.all(np.isfinite(depth)) and np.all(depth > 0), (hw, f)
  # --config.data.eval_fit=crop: MVSAnywhere's centre crop, 0 outside it.
  out = tmp_path / "out_crop"
  assert predict.main(["--workdir", str(workdir), "--clip", str(tmp_path / "clip_1242"),
                       "--out", str(out), "--no_ply", "--quiet",
                       "--config.data.eval_fit=crop"]) == 0
  summary = json.loads((out / "predict.json").read_text())
  assert summary["eval_fit"] == "crop" and summary["crop_box_xywh"] == [340, 0, 562, 375]
  depth = np.load(out / "depth" / "000000.npy")
  assert np.all(depth[:, 340:902] > 0) and not np.any(depth[:, :340]) and not np.any(
      depth[:, 902:])


def test_export_loads_and_predicts_as_the_run(workdir, clip, tmp_path):
  from safetensors.numpy import load_file  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.convert import __main__ as convert_main  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.convert import export  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.train import checkpoint  # pylint: disable=g-import-not-at-top
  out = tmp_path / "export"
  assert convert_main.main(["--kind", "export", "--workdir", str(workdir), "--out",
                            str(out)]) == 0
  assert sorted(p.name for p in out.iterdir()) == sorted(
      [export.WEIGHTS_FILE, export.CONFIG_FILE, export.CARD_FILE])
  assert json.loads((out / "config.json").read_text()) == json.loads(
      (workdir / "config.json").read_text())
  # Parameters and batch statistics only, bit for bit.
  flat = load_file(str(out / export.WEIGHTS_FILE))
  run = export.flatten_variables(checkpoint.restore_variables(workdir))
  assert sorted(flat) == sorted(run) and all(k.split("/")[0] in ("params", "batch_stats")
                                             for k in flat)
  assert any(k.startswith("batch_stats/") for k in flat)
  for k in run:
    np.testing.assert_array_equal(flat[k], run[k], err_msg=k)
  card = (out / export.CARD_FILE).read_text()
  assert card.startswith('---\nlicense: "apache-2.0"\n'), card[:80]   # trained from scratch
  assert export.read_metadata(out)["step"] == "1"
  # Loaded from the export: the same depth as from the run.
  arrays = _clip_arrays(clip)
  from_run = drivemvs_jax.load(workdir).predict_clip(**arrays)
  from_export = drivemvs_jax.load(out).predict_clip(**arrays)
  np.testing.assert_array_equal(from_export, from_run)
  assert predict.main(["--workdir", str(out), "--clip", str(clip), "--out", str(tmp_path / "p"),
                       "--no_ply", "--quiet", "--max_frames", str(FRAMES)]) == 0
  for f in range(FRAMES):
    np.testing.assert_array_equal(np.load(tmp_path / "p" / "depth" / f"{f:06d}.npy"),
                                  from_run[f], err_msg=f"frame {f}")
  # eval.py --workdir reads the same variables; config.init_from loads them (params and
  # batch_stats) through init_weights_path, as train/loop.py does.
  for k, v in export.flatten_variables(evaluate.load_variables(out)).items():
    np.testing.assert_array_equal(v, run[k], err_msg=k)
  with pytest.raises(FileNotFoundError, match=r"^--step 5: .* exported weights folder of step 1"):
    evaluate.load_variables(out, step=5)
  variables = checkpoint.restore_variables(workdir)
  for collection in ("params", "batch_stats"):
    zeros = {k: np.zeros_like(v) for k, v in export.flatten_variables(variables).items()
             if k.startswith(collection + "/")}
    template = export.unflatten_variables(zeros)[collection]
    loaded, report = checkpoint.load_params(template, export.init_weights_path(out),
                                            collection=collection)
    assert not report.missing and not report.unused and report.loaded
    for k, v in export.flatten_variables({collection: loaded}).items():
      np.testing.assert_array_equal(v, run[k], err_msg=k)


def test_command_errors_are_one_line(clip, tmp_path, capsys):
  with pytest.raises(SystemExit) as excinfo:
    predict.main(["--workdir", str(tmp_path / "no_run"), "--clip", str(clip), "--out",
                  str(tmp_path / "out")])
  assert excinfo.value.code == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and str(tmp_path / "no_run") in err, err
  assert err.startswith("python -m drivemvs_jax.predict: error: load: ")
  from drivemvs_jax.convert import __main__ as convert_main  # pylint: disable=g-import-not-at-top
  with pytest.raises(FileNotFoundError, match=r"^--workdir .*no_run: not a folder"):
    convert_main.main(["--kind", "export", "--workdir", str(tmp_path / "no_run"), "--out",
                       str(tmp_path / "exp")])
  with pytest.raises(SystemExit):
    convert_main.main(["--kind", "export", "--input", "x.pth", "--out", str(tmp_path / "e")])
  assert "--kind export: give --workdir" in capsys.readouterr().err
  assert not (tmp_path / "out").exists() and not (tmp_path / "exp").exists()


def test_config_overrides_reach_the_model_built_from_the_workdir(workdir):
  # The run's config.json with --config.a.b=v applied: the model's dtype and the input size
  # change, nothing else (the variables load; nothing is compiled).
  overrides = ["--config.model.dtype=bfloat16", "--config.data.image_hw=(32,64)",
               "--config.eval.devices", "1"]
  model, config = predict.build_predictor(str(workdir), None, overrides=overrides)
  assert model.model_config.dtype == "bfloat16" and config.model.dtype == "bfloat16"
  assert tuple(model.config.data.image_hw) == (32, 64) and model.devices == 1
  run = json.loads((workdir / "config.json").read_text())
  changed = json.loads(model.model_config.to_json())
  assert changed.pop("dtype") == "bfloat16" and run["model"].pop("dtype") == "float32"
  assert changed == run["model"]
  assert json.loads(predict.build_config(str(workdir)).model.to_json())["dtype"] == "float32"


def test_eval_dtype_sets_what_the_loaded_model_computes_in(workdir):
  # eval.dtype (auto: bfloat16 on GPU/TPU, the run's dtype on CPU) reaches the model that
  # predict and drivemvs_jax.load build, not the config's model section.
  model, config = predict.build_predictor(str(workdir), None,
                                          overrides=["--config.eval.dtype=bfloat16"])
  assert model.model_config.dtype == "bfloat16" and config.model.dtype == "float32"
  model, _ = predict.build_predictor(str(workdir), None)
  assert model.model_config.dtype == "float32"  # CPU, auto: the run's own


def test_eval_fit_override_works_on_a_run_saved_before_the_key(workdir, clip, tmp_path, capsys):
  run = json.loads((workdir / "config.json").read_text())
  assert run["data"].pop("eval_fit") == "resize"
  (tmp_path / "config.json").write_text(json.dumps(run))
  assert predict.build_config(str(tmp_path)).data.eval_fit == "resize"
  config = predict.build_config(str(tmp_path), overrides=["--config.data.eval_fit=crop"])
  assert config.data.eval_fit == "crop"
  with pytest.raises(SystemExit) as excinfo:
    predict.main(["--baseline", "constant", "--clip", str(clip), "--out",
                  str(tmp_path / "out"), "--config.data.eval_fit=stretch"])
  assert excinfo.value.code == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and err.endswith(
      "error: data.eval_fit='stretch': expected one of resize, crop, pad"), err
  assert not (tmp_path / "out").exists()


def test_unknown_config_override_is_one_line(clip, tmp_path, capsys):
  with pytest.raises(SystemExit) as excinfo:
    predict.main(["--baseline", "constant", "--clip", str(clip), "--out", str(tmp_path / "out"),
                  "--config.foo=1"])
  assert excinfo.value.code == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1, err
  assert err.startswith("python -m drivemvs_jax.predict: error: --config.foo: no such config "
                        "field (config has no 'foo'; "), err
  with pytest.raises(SystemExit) as excinfo:
    predict.main(["--baseline", "constant", "--clip", str(clip), "--out", str(tmp_path / "out"),
                  "--config.data.frames_per_clip=two"])
  assert excinfo.value.code == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "--config.data.frames_per_clip=two" in err, err
  assert not (tmp_path / "out").exists()
