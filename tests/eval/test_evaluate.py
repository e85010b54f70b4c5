"""Evaluation: jitted eval step, densification baselines, run_evaluation outputs, sweeps, blind view."""

from __future__ import annotations

import csv
import json

import cv2
import jax
import ml_collections
import numpy as np
import pytest

import eval_fixtures as ef
from drivemvs_jax import baselines, eval as evaluate
from drivemvs_jax.data import pipeline
from drivemvs_jax.geometry import lidar


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
  return ef.exported_clip(tmp_path_factory)


@pytest.fixture(scope="module")
def config(clip):
  return ef.clips_eval_config(clip, num_pictures=2)


def _random_batch(rng, b=2, t=2, v=3, h=16, w=24):
  K = np.array([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]], np.float32)
  poses = np.tile(np.eye(4, dtype=np.float32), (b, t, v, 1, 1))
  poses[..., 0, 3] = np.arange(v, dtype=np.float32) * 0.3
  return {
      "images": rng.uniform(size=(b, t, v, h, w, 3)).astype(np.float32),
      "K": np.tile(K, (b, t, v, 1, 1)), "cam_T_world": poses,
      "view_valid": np.ones((b, t, v), bool),
      "prompt": np.where(rng.uniform(size=(b, t, v, h, w)) < 0.1, 5.0, 0.0).astype(np.float32),
      "depth_range": np.tile(np.array([[1.0, 50.0]], np.float32), (b, 1)),
      "depth": rng.uniform(1, 40, size=(b, t, h, w)).astype(np.float32),
  }


def test_eval_step_jits_the_model_and_pads_small_batches():
  rng = np.random.default_rng(0)
  arrays = _random_batch(rng)
  model = ef.StandInDepth()
  inputs = {k: arrays[k] for k in ("images", "depth_range")}
  variables = model.init(jax.random.key(0), inputs)
  step = evaluate.make_eval_step(model, None)
  out = step(variables, inputs)
  assert set(out) == {"depth"}  # default output_keys: no aux, no logits
  ref = model.apply(variables, inputs)["depth"]
  np.testing.assert_allclose(np.asarray(out["depth"]), np.asarray(ref), rtol=1e-6)
  assert np.all((np.asarray(out["depth"]) >= 1.0 - 1e-5) & (np.asarray(out["depth"]) <= 50.0))

  predictor = evaluate.ModelPredictor(model, variables, None, name="stand_in")
  assert isinstance(predictor, evaluate.Predictor)
  full = predictor.predict(arrays)["depth"]          # GT in `arrays` must not reach the model
  one = predictor.predict({k: v[:1] for k, v in arrays.items()})["depth"]
  assert full.shape == (2, 2, 16, 24) and one.shape == (1, 2, 16, 24)
  np.testing.assert_allclose(one, full[:1], rtol=1e-6)
  assert predictor._step._cache_size() == 1  # the B=1 batch was padded: one compilation


def _plane(hw=(48, 64)):
  """Depth of the plane n.X = d seen by a pinhole camera (closed form, 1/z affine in u, v)."""
  h, w = hw
  K = np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
  n = np.array([0.1, -0.3, -1.0])
  d = -10.0
  v, u = np.mgrid[0:h, 0:w] + 0.5
  rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
  return d / (rays @ n)  # z of the intersection (ray z-component is 1)


def test_densify_on_a_plane_is_exact_inside_the_prompts_and_reasonable_outside():
  depth = _plane()
  assert depth.min() > 5 and depth.max() < 20
  prompt = np.zeros_like(depth)
  prompt[2::4] = depth[2::4]  # scan lines every 4th row
  lin = baselines.densify_linear(prompt)
  near = baselines.densify_nearest(prompt)
  rel_lin = np.abs(lin - depth) / depth
  rel_near = np.abs(near - depth) / depth
  inside = np.zeros_like(depth, bool)
  inside[2:43] = True                    # between the first and last scan line
  assert rel_lin[inside].max() < 1e-5    # inverse depth is affine on a plane
  assert rel_near[prompt > 0].max() < 1e-6  # float32 output
  assert rel_lin.max() < 0.05 and rel_near.max() < 0.05
  assert rel_lin.mean() < rel_near.mean()
  # Sparse random prompts: linear stays exact inside the convex hull.
  rng = np.random.default_rng(1)
  sparse = np.where(rng.uniform(size=depth.shape) < 0.03, depth, 0.0)
  lin = baselines.densify_linear(sparse)
  rows, cols = np.nonzero(sparse)
  hull = cv2.convexHull(np.stack([cols, rows], -1).astype(np.int32))
  mask = np.zeros(depth.shape, np.uint8)
  cv2.fillConvexPoly(mask, hull, 1)
  mask = cv2.erode(mask, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                   borderValue=0).astype(bool)
  assert mask.mean() > 0.5
  assert (np.abs(lin - depth) / depth)[mask].max() < 1e-4
  assert (np.abs(lin - depth) / depth).max() < 0.2


def test_densify_predictor_without_prompt_returns_the_range_geometric_mean():
  arrays = _random_batch(np.random.default_rng(2))
  arrays["prompt"][:] = 0
  for method in ("nearest", "linear"):
    depth = baselines.DensifyPredictor(method).predict(arrays)["depth"]
    np.testing.assert_allclose(depth, np.sqrt(50.0), rtol=1e-6)


def test_run_evaluation_writes_metrics_csv_pictures(config, tmp_path):
  preds = {"oracle": baselines.OraclePredictor(scale=1.1),
           "densify_nearest": baselines.DensifyPredictor("nearest")}
  res = evaluate.run_evaluation(preds, ["clips", "blind"], config, tmp_path, progress=False,
                                print_table=False)
  on_disk = json.loads((tmp_path / "metrics.json").read_text())
  assert on_disk == json.loads(json.dumps(res))
  assert set(on_disk) == {"clips", "blind"}
  for suite in ("clips", "blind"):
    assert set(on_disk[suite]) == {"oracle", "densify_nearest"}
    for m in on_disk[suite].values():
      assert (m["protocol"]["num_sources"], m["protocol"]["clip_length"]) == (
          config.data.num_sources, config.data.frames_per_clip)
      assert m["frames"] == ef.CLIP_FRAMES and m["sequences"] == 1
      assert {"MAE", "AbsRel", "tau", "TAE"} <= set(m)
  oracle = on_disk["clips"]["oracle"]
  assert abs(oracle["AbsRel"] - 10.0) < 1e-3 and oracle["tau"] == 100.0
  assert on_disk["blind"]["densify_nearest"]["AbsRel"] > on_disk["clips"]["densify_nearest"][
      "AbsRel"]
  with open(tmp_path / "frames.csv") as f:
    rows = list(csv.DictReader(f))
  assert len(rows) == 2 * 2 * ef.CLIP_FRAMES
  assert {"suite", "setting", "predictor", "scene", "frame", "condition", "abs_rel"} <= set(rows[0])
  frames = sorted(int(r["frame"]) for r in rows if r["suite"] == "clips" and r["predictor"] == "oracle")
  assert frames == list(range(ef.CLIP_FRAMES))
  for suite in ("clips", "blind"):
    pics = sorted((tmp_path / "pictures" / suite).glob("*.png"))
    assert len(pics) == 2
    assert cv2.imread(str(pics[0])).shape[0] > 3 * ef.CLIP_HW[0]
  assert "| clips | oracle |" in (tmp_path / "metrics.md").read_text()


def test_run_evaluation_writes_to_gcs(config, gcs_bucket, tmp_path, monkeypatch):
  """`--out gs://...` (the in-memory GCS emulator of `gcs_bucket`): metrics.json, frames.csv,
  metrics.md and the pictures land on the bucket, nothing locally."""
  from etils import epath  # pylint: disable=g-import-not-at-top
  monkeypatch.chdir(tmp_path)
  cfg = evaluate.with_defaults(config)
  cfg.eval.max_frames = 2
  cfg.eval.num_pictures = 1
  out = epath.Path(f"{gcs_bucket}/eval_out")
  res = evaluate.run_evaluation({"c": baselines.ConstantPredictor(10.0)}, ["clips"], cfg,
                                str(out), progress=False, print_table=False)
  assert json.loads((out / "metrics.json").read_text()) == json.loads(json.dumps(res))
  rows = list(csv.DictReader((out / "frames.csv").read_text().splitlines()))
  assert len(rows) == res["clips"]["frames"] and rows[0]["predictor"] == "c"
  assert "| clips |" in (out / "metrics.md").read_text()
  pics = list((out / "pictures" / "clips").iterdir())
  assert len(pics) == 1 and cv2.imdecode(np.frombuffer(pics[0].read_bytes(), np.uint8),
                                         cv2.IMREAD_COLOR).shape[0] > ef.CLIP_HW[0]
  assert not any(tmp_path.iterdir())


def test_single_predictor_nesting_and_max_frames(config, tmp_path):
  cfg = evaluate.with_defaults(config)
  cfg.eval.max_frames = 3  # rounded up to whole batches of 2 clips x 2 frames
  res = evaluate.run_evaluation({"c": baselines.ConstantPredictor(10.0)}, ["clips"], cfg,
                                tmp_path, progress=False, print_table=False)
  assert set(res) == {"clips"} and res["clips"]["frames"] == 4
  assert "MAE" in res["clips"]


def test_sweeps_one_row_per_setting_and_fewer_beams_is_worse(config, tmp_path):
  cfg = evaluate.with_defaults(config)
  cfg.eval.beams_sweep = (32, 16, 4)
  cfg.eval.occlusion_sweep = (0.0, 0.5)
  cfg.eval.num_pictures = 0
  # Nearest densification: fast, and just as sensitive to the prompt density.
  res = evaluate.run_evaluation({"near": baselines.DensifyPredictor("nearest")},
                                ["beams", "occlusion"], cfg, tmp_path, progress=False,
                                print_table=False)
  assert list(res["beams"]) == ["32", "16", "4"]
  assert [res["beams"][k]["beams"] for k in ("32", "16", "4")] == [32, 16, 4]
  absrel = [res["beams"][k]["AbsRel"] for k in ("32", "16", "4")]
  assert absrel[0] < absrel[1] < absrel[2], absrel
  assert list(res["occlusion"]) == ["0", "0.5"]
  assert res["occlusion"]["0.5"]["AbsRel"] > res["occlusion"]["0"]["AbsRel"]
  # Occlusion 0 on 16 beams is the beams=16 setting: same prompts, same GT.
  assert abs(res["occlusion"]["0"]["AbsRel"] - res["beams"]["16"]["AbsRel"]) < 1e-6
  for name in ("beams", "occlusion"):
    plot = cv2.imread(str(tmp_path / f"{name}.png"))
    assert plot is not None and plot.shape[0] > 100


def test_blind_removes_only_the_reference_prompt_and_rederives_the_range(config):
  setting = evaluate.suite_settings("blind", config)[0]
  batch = pipeline.make_dataset(setting.data_config, "eval", seed=0)[0]
  arrays, _ = pipeline.split_batch(batch)
  blind = setting.postprocess(dict(arrays))
  assert np.any(arrays["prompt"][:, :, 0] > 0)
  assert not np.any(blind["prompt"][:, :, 0])
  np.testing.assert_array_equal(blind["prompt"][:, :, 1:], arrays["prompt"][:, :, 1:])
  for b in range(blind["prompt"].shape[0]):
    src = arrays["prompt"][b][:, 1:][arrays["view_valid"][b][:, 1:]]
    q02, q98 = np.quantile(src[src > 0].astype(np.float64), [0.02, 0.98])
    np.testing.assert_allclose(blind["depth_range"][b],
                               np.clip([0.5 * q02, 2.0 * q98], 0.5, 250.0), rtol=1e-6)


def test_noprompt_removes_every_prompt_and_keeps_the_range(config):
  setting = evaluate.suite_settings("noprompt", config)[0]
  batch = pipeline.make_dataset(setting.data_config, "eval", seed=0)[0]
  arrays, _ = pipeline.split_batch(batch)
  out = setting.postprocess(dict(arrays))
  assert np.any(arrays["prompt"] > 0) and not np.any(out["prompt"])
  np.testing.assert_array_equal(out["depth_range"], arrays["depth_range"])
  np.testing.assert_array_equal(out["images"], arrays["images"])


def test_degraded_lidar_removes_the_lowest_beams(clip):
  from drivemvs_jax.data.sources import clip as clip_source
  inner = clip_source.read_clips(str(clip))[0]
  seq = evaluate.DegradedLidarSequence(inner, keep_beams=16, occlusion=0.5, source_beams=64,
                                       gt_from_lidar=True)
  full = inner.frame(0)
  fr = seq.frame(0)
  kept = lidar.downsample_beams(full["lidar_points"], 16, 64)
  expected = lidar.occlude_bottom_up(kept, 0.5, 16)
  np.testing.assert_array_equal(fr["lidar_points"], expected)
  assert lidar.elevation_deg(fr["lidar_points"]).min() > lidar.elevation_deg(kept).min()
  gt = lidar.lidar_to_prompt(full["lidar_points"], full["cam_T_lidar"], full["K"],
                             full["image"].shape[:2])
  np.testing.assert_array_equal(fr["depth"], gt)  # GT keeps the full sweep


def test_missing_benchmark_data_names_what_is_missing(config, tmp_path):
  cfg = evaluate.with_defaults(config)
  with pytest.raises(FileNotFoundError, match="kitti_root"):
    evaluate.suite_settings("kitti", cfg)
  cfg.eval.kitti_root = str(tmp_path)
  with pytest.raises(FileNotFoundError, match="splits/val.txt"):
    evaluate.suite_settings("kitti", cfg)
  (tmp_path / "splits").mkdir()
  (tmp_path / "splits" / "val.txt").write_text("2011_09_26_drive_0002_sync\n")
  with pytest.raises(FileNotFoundError, match="2011_09_26_drive_0002_sync"):
    evaluate.suite_settings("kitti", cfg)
  with pytest.raises(FileNotFoundError, match="export_ddad"):
    evaluate.suite_settings("ddad", cfg)
  with pytest.raises(FileNotFoundError, match="waymo_root"):
    evaluate.suite_settings("beams:waymo", cfg)
  with pytest.raises(ValueError, match="expected one of"):
    evaluate.suite_settings("nonsense", cfg)


@pytest.mark.slow
@pytest.mark.heavy
def test_jitted_eval_step_of_the_tiny_model(config, tmp_path):
  """configs/tiny.py's DriveMVS (randomly initialised) through the jitted eval step on a clip.

  One compilation serves the suite: a batch of one clip is padded to the first batch's size
  and gives the same depth as that clip inside the full batch; depths lie in each clip's
  range; run_evaluation scores every frame of the clip with finite metrics.
  """
  import pathlib  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.models import drivemvs  # pylint: disable=g-import-not-at-top
  root = pathlib.Path(__file__).resolve().parents[2]
  tiny = evaluate.load_config_file(f"{root / 'configs' / 'tiny.py'}:size=64x96")
  assert tuple(tiny.data.image_hw) == ef.CLIP_HW and tiny.model.mono.embed_dim == 96
  cfg = config.copy_and_resolve_references()
  cfg.model = tiny.model
  cfg.eval.num_pictures = 0
  model = drivemvs.build_model(tiny.model)
  example = drivemvs.example_batch(tiny.model, batch_size=2, frames=2, views=3,
                                   image_hw=ef.CLIP_HW)
  variables = drivemvs.init_variables(model, example, jax.random.key(0))
  predictor = evaluate.ModelPredictor(model, variables, cfg, name="tiny")

  setting = evaluate.suite_settings("clips", cfg)[0]
  arrays, _ = pipeline.split_batch(pipeline.make_dataset(setting.data_config, "eval",
                                                         seed=0)[0])
  depth = predictor.predict(arrays)["depth"]
  assert depth.shape == (2, 2) + ef.CLIP_HW and np.all(np.isfinite(depth))
  one = predictor.predict({k: v[1:] for k, v in arrays.items()})["depth"]
  np.testing.assert_allclose(one, depth[1:], rtol=1e-5)
  lo, hi = arrays["depth_range"][:, 0], arrays["depth_range"][:, 1]
  assert np.all(depth >= lo[:, None, None, None] * (1 - 1e-5))
  assert np.all(depth <= hi[:, None, None, None] * (1 + 1e-5))

  res = evaluate.run_evaluation({"tiny": predictor}, ["clips"], cfg, tmp_path, progress=False,
                                print_table=False)
  m = res["clips"]
  assert m["frames"] == ef.CLIP_FRAMES
  assert all(np.isfinite(m[k]) for k in ("MAE", "AbsRel", "tau", "TAE"))
  assert predictor._step._cache_size() == 1


def test_a_run_is_evaluated_with_its_own_model_config(tmp_path):
  """`--workdir` of another config (e.g. mvsanywhere) builds the model the run trained."""
  cfg = evaluate.with_defaults(None)
  cfg.model = ml_collections.ConfigDict({"num_planes": 32})
  run = tmp_path / "run"
  run.mkdir()
  assert evaluate.run_model_config(run, cfg).num_planes == 32  # no config.json: --config's
  (run / "config.json").write_text(json.dumps({"model": {"num_planes": 16}, "data": {}}))
  assert evaluate.run_model_config(run, cfg).num_planes == 16
  (run / "config.json").write_text(json.dumps({"data": {}}))
  with pytest.raises(KeyError, match="config.json.*'model'"):
    evaluate.run_model_config(run, cfg)
  (run / "config.json").write_text("{not json")
  with pytest.raises(ValueError, match="config.json: not valid JSON"):
    evaluate.run_model_config(run, cfg)
  (run / "config.json").unlink()
  with pytest.raises(KeyError, match="no config.json and config.model is missing"):
    evaluate.run_model_config(run, evaluate.with_defaults(None))
