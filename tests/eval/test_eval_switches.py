"""Evaluation switches: prompt modes, depth-range rules, the LiDAR-GT view, *_np and release TAE."""

from __future__ import annotations

import csv
import pathlib
import subprocess
import sys

import flax.linen as nn
import numpy as np
import pytest
from safetensors.numpy import load_file

import eval_fixtures as ef
from drivemvs_jax import baselines, eval as evaluate
from drivemvs_jax.data import depth_ranges
from drivemvs_jax.data import config as data_config_lib
from drivemvs_jax.data import pipeline
from drivemvs_jax.data import sources as sources_lib
from drivemvs_jax.data import transforms
from drivemvs_jax.geometry import lidar

ROOT = pathlib.Path(__file__).resolve().parents[2]
MODES = ("both", "cur_only", "src_only", "none")


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
  return ef.exported_clip(tmp_path_factory)


@pytest.fixture(scope="module")
def config(clip):
  return ef.clips_eval_config(clip, num_pictures=0)


@pytest.fixture(scope="module")
def clip_batch(config):
  setting = evaluate.suite_settings("clips", config)[0]
  arrays, _ = pipeline.split_batch(pipeline.make_dataset(setting.data_config, "eval", seed=0)[0])
  return setting, arrays


def _hand_batch(moving=True, b=2, t=2, v=3, h=16, w=24):
  """Sources at x = 0.3 m and 0.6 m from the reference (or all at it), f = 20 px, W = 24."""
  rng = np.random.default_rng(0)
  K = np.array([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]], np.float32)
  poses = np.tile(np.eye(4, dtype=np.float32), (b, t, v, 1, 1))
  if moving:
    poses[..., 0, 3] = np.arange(v, dtype=np.float32) * 0.3
  depth = rng.uniform(2, 40, size=(b, t, h, w)).astype(np.float32)
  depth[:, :, 0, :3] = (0.0, 0.3, np.inf)            # invalid GT: no return, < 0.5 m, inf
  return {
      "images": rng.uniform(size=(b, t, v, h, w, 3)).astype(np.float32),
      "K": np.tile(K, (b, t, v, 1, 1)), "cam_T_world": poses,
      "view_valid": np.ones((b, t, v), bool),
      "prompt": np.where(rng.uniform(size=(b, t, v, h, w)) < 0.2,
                         rng.uniform(4, 30, size=(b, t, v, h, w)), 0.0).astype(np.float32),
      "depth_range": np.tile(np.array([[1.0, 50.0]], np.float32), (b, 1)),
      "depth": depth,
  }


# ------------------------------------------------------------------------------------------
# Depth-range rules
# ------------------------------------------------------------------------------------------


def test_heuristic_and_auto_ranges_match_the_release_vectors(data_dir):
  """The release's estimate_depth_range (3 clips x 2 frames, 3 sources, 24 x 32) in our layout.

  Our K is at the image size: the release's K_matching (quarter scale) rows 0-1 times 4; the
  reference's cam_T_world is inv(world_T_cam). Clip 0 has prompts (auto = our prompt rule, not
  the release's 0.002 quantile of cur + transfer), clips 1 and 2 none (clip 2 exactly static:
  the fallback, the release's [0.5, 150] m).
  """
  vec = load_file(str(data_dir / "release_depth_range_public.safetensors"))
  clips, t, n = 3, 2, 3
  h, w = vec["inputs/cur/image_b3hw"].shape[-2:]
  k_full = vec["inputs/src/K_matching_b44"][..., :3, :3].astype(np.float64).copy()
  k_full[..., :2, :] *= 4.0
  K = np.concatenate([k_full[:, :1], k_full], axis=1).reshape(clips, t, n + 1, 3, 3)
  ref = np.linalg.inv(vec["inputs/cur/world_T_cam_b44"].astype(np.float64))[:, None]
  poses = np.concatenate([ref, vec["inputs/src/cam_T_world_b44"].astype(np.float64)], axis=1)
  prompt = np.zeros((clips * t, n + 1, h, w), np.float32)
  prompt[:, 0] = vec["inputs/prompts/cur_b1hw"][:, 0]
  arrays = {"images": np.zeros((clips, t, n + 1, h, w, 3), np.float32),
            "K": K.astype(np.float32), "cam_T_world": poses.reshape(clips, t, n + 1, 4, 4),
            "view_valid": np.ones((clips, t, n + 1), bool),
            "prompt": prompt.reshape(clips, t, n + 1, h, w)}
  data_cfg = data_config_lib.default_data_config()
  data_cfg.depth_range.fixed = (0.5, 150.0)

  ranges, used = depth_ranges.batch_depth_ranges(arrays, "heuristic", data_cfg)
  expected = np.stack([vec["outputs/heuristic/min_depth"][::t],
                       vec["outputs/heuristic/max_depth"][::t]], -1)
  np.testing.assert_allclose(ranges, expected, rtol=2e-5)
  assert used == ["heuristic", "heuristic", "fixed"]
  # Per frame, before the clip pooling (moving frames: the guards leave them unchanged).
  d_min, d_max, static = depth_ranges.heuristic_frame_ranges(
      arrays["K"].reshape(-1, n + 1, 3, 3), arrays["cam_T_world"].reshape(-1, n + 1, 4, 4),
      np.ones((clips * t, n + 1), bool), w, (0.5, 150.0))
  np.testing.assert_array_equal(static, [False] * 4 + [True] * 2)
  np.testing.assert_allclose(d_min[:4], vec["intermediates/heuristic_min_per_frame"][:4],
                             rtol=2e-5)
  np.testing.assert_allclose(d_max[:4], vec["intermediates/heuristic_max_per_frame"][:4],
                             rtol=2e-5)

  ranges, used = depth_ranges.batch_depth_ranges(arrays, "auto", data_cfg)
  assert used == ["prompt", "heuristic", "fixed"]
  np.testing.assert_allclose(ranges[1:, 0], vec["outputs/auto/min_depth"][2::t], rtol=2e-5)
  np.testing.assert_allclose(ranges[1:, 1], vec["outputs/auto/max_depth"][2::t], rtol=2e-5)
  np.testing.assert_array_equal(ranges[0], transforms.prompt_depth_range(
      arrays["prompt"][0].reshape(-1, h, w), tuple(data_cfg.depth_range.clamp), (0.5, 150.0)))


def test_each_range_rule_on_a_hand_built_batch():
  data_cfg = data_config_lib.default_data_config()
  fixed = np.asarray(data_cfg.depth_range.fixed, np.float32)
  arrays = _hand_batch()
  # heuristic: d_min = min|t| f / W = 0.3 * 20 / 24, d_max = max|t| f / (0.01 W) = 0.6 * 20 / 0.24.
  ranges, used = depth_ranges.batch_depth_ranges(arrays, "heuristic", data_cfg)
  np.testing.assert_allclose(ranges, [[0.25, 50.0]] * 2, rtol=1e-6)
  assert used == ["heuristic"] * 2
  # gt: min and max of the valid GT (finite, > 0.5 m), no widening.
  ranges, used = depth_ranges.batch_depth_ranges(arrays, "gt", data_cfg)
  for b in range(2):
    gt = arrays["depth"][b].astype(np.float64)
    valid = np.isfinite(gt) & (gt > 0.5)
    np.testing.assert_allclose(ranges[b], [gt[valid].min(), gt[valid].max()], rtol=1e-6)
  assert used == ["gt"] * 2
  # prompt / auto with prompts: (0.5 q02, 2 q98) of every valid view's prompts, clamped.
  # mvsanywhere / release: the models compute their own; the batch gets the prompt range.
  for rule in ("prompt", "auto", "mvsanywhere", "release"):
    ranges, used = depth_ranges.batch_depth_ranges(arrays, rule, data_cfg)
    for b in range(2):
      vals = arrays["prompt"][b][arrays["prompt"][b] > 0].astype(np.float64)
      q02, q98 = np.quantile(vals, [0.02, 0.98])
      np.testing.assert_allclose(ranges[b], np.clip([0.5 * q02, 2 * q98], 0.5, 250.0),
                                 rtol=1e-6)
    assert used == ["prompt"] * 2
  ranges, used = depth_ranges.batch_depth_ranges(arrays, "fixed", data_cfg)
  np.testing.assert_array_equal(ranges, [fixed] * 2)
  assert used == ["fixed"] * 2
  # Without prompts: prompt -> fixed; auto -> the heuristic, or fixed for a static clip.
  empty = dict(arrays, prompt=np.zeros_like(arrays["prompt"]))
  assert depth_ranges.batch_depth_ranges(empty, "prompt", data_cfg)[1] == ["fixed"] * 2
  ranges, used = depth_ranges.batch_depth_ranges(empty, "auto", data_cfg)
  np.testing.assert_allclose(ranges, [[0.25, 50.0]] * 2, rtol=1e-6)
  assert used == ["heuristic"] * 2
  static = dict(_hand_batch(moving=False), prompt=np.zeros_like(arrays["prompt"]))
  ranges, used = depth_ranges.batch_depth_ranges(static, "auto", data_cfg)
  np.testing.assert_array_equal(ranges, [fixed] * 2)
  assert used == ["fixed"] * 2
  # The near plane is bounded by d_max / 1000: a source 1 mm away, another 2 m away.
  near = _hand_batch()
  near["cam_T_world"][:, :, 1, 0, 3] = 0.001
  near["cam_T_world"][:, :, 2, 0, 3] = 2.0
  ranges, _ = depth_ranges.batch_depth_ranges(near, "heuristic", data_cfg)
  d_max = 2.0 * 20 / 0.24
  np.testing.assert_allclose(ranges, [[d_max / 1000, d_max]] * 2, rtol=1e-5)


# ------------------------------------------------------------------------------------------
# Prompt modes
# ------------------------------------------------------------------------------------------


def test_each_prompt_mode_zeroes_the_right_views_then_rederives_the_range():
  arrays = _hand_batch()
  data_cfg = data_config_lib.default_data_config()
  setting = evaluate.Setting("x", "", data_cfg)
  keep = {"both": (1, 1, 1), "cur_only": (1, 0, 0), "src_only": (0, 1, 1), "none": (0, 0, 0)}
  for mode, kept in keep.items():
    out, used = evaluate.prepare_batch(arrays, mode, setting, "auto")
    for v, k in enumerate(kept):
      if k:
        np.testing.assert_array_equal(out["prompt"][:, :, v], arrays["prompt"][:, :, v])
      else:
        assert not np.any(out["prompt"][:, :, v]), (mode, v)
    expected, expected_used = depth_ranges.batch_depth_ranges(out, "auto", data_cfg)
    np.testing.assert_array_equal(out["depth_range"], expected)
    assert used == expected_used == (["heuristic"] * 2 if mode == "none" else ["prompt"] * 2)
    np.testing.assert_array_equal(out["images"], arrays["images"])
  # The suites blind / noprompt are the modes src_only / none on top of the eval mode.
  blind = evaluate.SuitePromptMode("src_only", False, data_cfg, "auto")
  out, _ = evaluate.prepare_batch(arrays, "both", evaluate.Setting("b", "", data_cfg, blind),
                                  "auto")
  ref, _ = evaluate.prepare_batch(arrays, "src_only", setting, "auto")
  np.testing.assert_array_equal(out["prompt"], ref["prompt"])
  np.testing.assert_array_equal(out["depth_range"], ref["depth_range"])
  noprompt = evaluate.Setting("n", "", data_cfg, evaluate.SuitePromptMode("none", True))
  out, used = evaluate.prepare_batch(arrays, "both", noprompt, "auto")
  both, _ = evaluate.prepare_batch(arrays, "both", setting, "auto")
  assert not np.any(out["prompt"]) and used == ["prompt"] * 2
  np.testing.assert_array_equal(out["depth_range"], both["depth_range"])


def test_densify_in_src_only_uses_the_transferred_source_prompts(clip_batch):
  setting, arrays = clip_batch
  src_only, _ = evaluate.prepare_batch(arrays, "src_only", setting, "auto")
  assert not np.any(src_only["prompt"][:, :, 0])
  transfer = baselines.transferred_source_prompts(src_only)
  assert (transfer > 0).mean() > 0.02
  # The transferred depth is the depth seen from the reference camera (static synthetic world).
  gt = arrays["depth"]
  both_valid = (transfer > 0) & (gt > 0.5)
  rel = np.abs(transfer[both_valid] - gt[both_valid]) / gt[both_valid]
  assert np.median(rel) < 0.03, np.median(rel)
  lin = baselines.DensifyPredictor("linear").predict(src_only)["depth"]
  fill = baselines.geometric_mean_range(src_only["depth_range"])
  assert np.ptp(lin.reshape(lin.shape[0], -1), axis=1).min() > 1.0  # not the constant fill
  np.testing.assert_allclose(lin[0, 0], baselines.densify_linear(transfer[0, 0], fill[0]),
                             rtol=1e-6)
  assert np.median(np.abs(lin - gt)[gt > 0.5] / gt[gt > 0.5]) < 0.25
  ref_only = baselines.make_baseline("densify_linear_ref").predict(src_only)["depth"]
  np.testing.assert_allclose(ref_only, np.broadcast_to(fill[:, None, None, None], ref_only.shape),
                             rtol=1e-6)
  # In mode both the reference prompt wins where it has a return.
  both, _ = evaluate.prepare_batch(arrays, "both", setting, "auto")
  merged = baselines.model_prompts(both)
  ref = both["prompt"][:, :, 0]
  np.testing.assert_array_equal(merged[ref > 0], ref[ref > 0])
  assert (merged > 0).sum() > (ref > 0).sum()


def test_all_modes_give_four_rows_per_suite_and_predictor(config, tmp_path):
  cfg = evaluate.with_defaults(config)
  cfg.eval.prompt_mode = "all"
  cfg.eval.max_frames = 4
  preds = {"constant": baselines.ConstantPredictor(),
           "densify_nearest": baselines.DensifyPredictor("nearest")}
  res = evaluate.run_evaluation(preds, ["clips", "blind"], cfg, tmp_path, progress=False,
                                print_table=False)
  assert list(res) == [f"{s}[{m}]" for s in ("clips", "blind") for m in MODES]
  for key, by_pred in res.items():
    assert set(by_pred) == set(preds)
    for m in by_pred.values():
      assert m["prompt_mode"] == key[key.index("[") + 1:-1] and m["depth_range"] == "auto"
      assert m["frames"] == 4
      for k in ("MAE_np", "AbsRel_np", "tau_np", "TAE", "TAE_vda", "TAE_release",
                "TAE_release_tol"):
        assert np.isfinite(m[k]), (key, k)
      assert m["TAE_vda"] == m["TAE"] and m["TAE_release_pairs"] > 0
      assert m["TAE_release_tol"] <= m["TAE_release"] + 1e-9
  # No reference prompt (src_only, none, blind): the *_np metrics are the plain metrics.
  for key in ("clips[src_only]", "clips[none]", "blind[both]", "blind[cur_only]"):
    for m in res[key].values():
      assert (m["MAE_np"], m["AbsRel_np"], m["tau_np"]) == (m["MAE"], m["AbsRel"], m["tau"])
  near = res["clips[both]"]["densify_nearest"]
  assert near["AbsRel_np"] > near["AbsRel"]          # away from the prompts is harder
  # Mode none leaves densification nothing: it is the constant geometric-mean fill.
  assert res["clips[none]"]["densify_nearest"]["AbsRel"] == pytest.approx(
      res["clips[none]"]["constant"]["AbsRel"], rel=1e-9)
  # blind in mode both is mode src_only.
  for name in preds:
    assert res["blind[both]"][name]["AbsRel"] == res["clips[src_only]"][name]["AbsRel"]

  table = (tmp_path / "metrics.md").read_text()
  assert "TAE VDA (%)" in table and "AbsRel_np (%)" in table and "TAE rel. tol (%)" in table
  assert table.count("| clips[src_only] |") == 2 and len(table.splitlines()) == 2 + 2 * 4 * 2
  with open(tmp_path / "frames.csv") as f:
    rows = list(csv.DictReader(f))
  assert len(rows) == 2 * 4 * 2 * 4
  assert {"prompt_mode", "d_min", "d_max", "range_rule", "abs_rel_np", "valid_px_np"} <= set(
      rows[0])
  for r in rows:
    assert float(r["d_min"]) < float(r["d_max"])
    expected_rule = "heuristic" if (r["prompt_mode"] == "none" or (
        r["suite"] == "blind" and r["prompt_mode"] == "cur_only")) else "prompt"
    assert r["range_rule"] == expected_rule, r
    no_ref = r["prompt_mode"] in ("src_only", "none") or r["suite"] == "blind"
    assert (int(r["valid_px_np"]) == int(r["valid_px"])) == no_ref, r


def test_default_mode_keeps_the_layout_and_the_pipeline_range(config, tmp_path, clip_batch):
  """`both` + `auto` on prompted clips: untagged keys, and the range the pipeline computed."""
  setting, arrays = clip_batch
  out, used = evaluate.prepare_batch(arrays, "both", setting, "auto")
  np.testing.assert_array_equal(out["depth_range"], arrays["depth_range"])
  assert used == ["prompt"] * arrays["prompt"].shape[0]
  cfg = evaluate.with_defaults(config)
  cfg.eval.max_frames = 4
  cfg.eval.prompt_mode = "cur_only"
  res = evaluate.run_evaluation({"c": baselines.ConstantPredictor(10.0)}, ["clips"], cfg,
                                tmp_path, progress=False, print_table=False)
  assert list(res) == ["clips[cur_only]"] and res["clips[cur_only]"]["frames"] == 4
  assert evaluate.default_eval_config().prompt_mode == "both"


# ------------------------------------------------------------------------------------------
# LiDAR-GT view of the synthetic benchmark
# ------------------------------------------------------------------------------------------


def test_lidar64_gt_scores_only_at_the_pixels_of_the_full_sweep(tmp_path):
  cfg = evaluate.with_defaults(None)
  cfg.eval.synthetic.num_sequences = 1
  cfg.eval.synthetic.num_frames = 4
  cfg.eval.batch_size = 1
  cfg.eval.num_pictures = 0
  cfg.eval.tae = False
  dense_cfg = evaluate.with_defaults(cfg)
  cfg.eval.synthetic.gt = "lidar64"
  dense_set = evaluate.suite_settings("synthetic_day", dense_cfg)[0]
  lidar_set = evaluate.suite_settings("synthetic_day", cfg)[0]
  dense, _ = pipeline.split_batch(pipeline.make_dataset(dense_set.data_config, "eval",
                                                        seed=0)[0])
  sparse, meta = pipeline.split_batch(pipeline.make_dataset(lidar_set.data_config, "eval",
                                                            seed=0)[0])
  np.testing.assert_array_equal(sparse["prompt"], dense["prompt"])
  # The GT is the frame's whole 64-beam sweep projected into the reference view.
  source = lidar_set.data_config.eval_sources["synthetic"]
  seq = sources_lib.open_source(source, "eval")[0]
  for t, frame_id in enumerate(np.asarray(meta["frame_ids"])[0, :, 0]):
    fr = seq.frame(int(frame_id))
    assert seq.lidar_beams == 64
    assert fr["image"].shape[:2] == sparse["depth"].shape[-2:]   # no crop, no resize: K as is
    expected = lidar.lidar_to_prompt(fr["lidar_points"], fr["cam_T_lidar"], fr["K"],
                                     sparse["depth"].shape[-2:])
    np.testing.assert_allclose(sparse["depth"][0, t], expected, rtol=1e-6)
  hit = sparse["depth"] > 0
  assert 0.05 < hit.mean() < 0.8 * (dense["depth"] > 0).mean()
  assert np.all(hit[sparse["prompt"][:, :, 0] > 0])   # the 16 prompt beams are among the 64
  both = hit & (dense["depth"] > 0.5)
  rel = np.abs(sparse["depth"][both] - dense["depth"][both]) / dense["depth"][both]
  assert np.median(rel) < 0.02
  res = evaluate.run_evaluation({"c": baselines.ConstantPredictor(10.0)}, ["synthetic_day"],
                                cfg, tmp_path, progress=False, print_table=False)
  assert res["synthetic_day"]["frames"] == 4
  with open(tmp_path / "frames.csv") as f:
    rows = list(csv.DictReader(f))
  first = [r for r in rows if r["clip"] == "0"]
  assert [int(r["valid_px"]) for r in first] == [int((sparse["depth"][0, t] > 0.5).sum())
                                                 for t in range(2)]


# ------------------------------------------------------------------------------------------
# Bad values
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("key,value,choices", [
    ("prompt_mode", "sometimes", "both, cur_only, src_only, none or all"),
    ("depth_range", "lidar", "auto, prompt, heuristic, gt, fixed, mvsanywhere, release"),
    ("synthetic.gt", "sparse", "dense, lidar64"),
    ("dtype", "float16", "auto, float32, bfloat16"),
])
def test_bad_switch_values_are_one_line_errors(key, value, choices, tmp_path):
  cfg = evaluate.with_defaults(None)
  section, _, leaf = ("eval." + key).rpartition(".")
  node = cfg
  for part in section.split("."):
    node = node[part]
  node[leaf] = value
  with pytest.raises(evaluate.EvalConfigError) as info:
    evaluate.run_evaluation({"c": baselines.ConstantPredictor()}, ["synthetic"], cfg, tmp_path,
                            progress=False, print_table=False)
  message = str(info.value)
  assert f"eval.{key}={value!r}" in message and choices in message and "\n" not in message
  assert isinstance(info.value, ValueError)
  assert not (tmp_path / "metrics.json").exists()


@pytest.mark.parametrize("override,message", [
    ("--config.eval.depth_range=lidar", "eval.depth_range='lidar': expected one of auto"),
    ("--config.eval.no_such_switch=1", "--config.eval.no_such_switch"),
    ("--workdir={tmp}/no_run", "--workdir {tmp}/no_run: not a directory (expected a training "
     "run or an exported weights folder)"),
    ("--workdir={tmp}", "{tmp}/checkpoints: no checkpoints (expected a training run's "
     "workdir)"),
])
def test_eval_py_prints_a_user_error_in_one_line(tmp_path, override, message):
  override, message = (s.replace("{tmp}", str(tmp_path)) for s in (override, message))
  proc = subprocess.run(
      [sys.executable, str(ROOT / "eval.py"), "--config", str(ROOT / "configs" / "tiny.py"),
       "--baseline", "constant", "--out", str(tmp_path / "o"), override],
      capture_output=True, text=True, cwd=ROOT, timeout=300)
  assert proc.returncode == 2, proc.stderr[-2000:]
  assert "Traceback" not in proc.stderr
  last = proc.stderr.strip().splitlines()[-1]
  assert last.startswith(f"eval.py: error: {message}"), last
  assert not (tmp_path / "o" / "metrics.json").exists()


def test_host_heuristic_equals_the_models_jnp_heuristic():
  """data/depth_ranges' numpy heuristic (used in data workers) is models/depth_range's."""
  from drivemvs_jax.models import depth_range as model_depth_range  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(7)
  print("seed 7")
  f, v, w = 5, 4, 160
  K = np.tile(np.array([[100.0, 0, 80], [0, 100.0, 64], [0, 0, 1]], np.float32), (f, v, 1, 1))
  K[:, :, 0, 0] += rng.uniform(-5, 5, (f, v)).astype(np.float32)
  poses = np.tile(np.eye(4), (f, v, 1, 1))
  poses[:, 1:, :3, 3] = rng.normal(0, 0.5, (f, v - 1, 3))
  valid = rng.random((f, v)) > 0.2
  valid[:, :2] = True
  d_min, d_max, static = depth_ranges.heuristic_frame_ranges(K, poses, valid, w, (0.5, 100.0))
  assert not static.any()
  src_T_ref = (poses[:, 1:] @ np.linalg.inv(poses[:, :1])).astype(np.float32)
  ref_min, ref_max = model_depth_range.heuristic_depth_range(src_T_ref, K[:, 1, 0, 0], w,
                                                             valid[:, 1:])
  ref_min = np.maximum(np.asarray(ref_min), np.asarray(ref_max) / 1000)
  np.testing.assert_allclose(d_min, ref_min, rtol=1e-6)
  np.testing.assert_allclose(d_max, np.asarray(ref_max), rtol=1e-6)


# ------------------------------------------------------------------------------------------
# The release's in-graph range rule (eval.depth_range='release')
# ------------------------------------------------------------------------------------------


def _release_test_model_config():
  """The release form at `release_tiny`'s widths with 6-block ViTs (as the `test` variant)."""
  from drivemvs_jax.models import variants  # pylint: disable=g-import-not-at-top
  cfg = variants.model_config("release_tiny")
  cfg.mono.depth, cfg.mono.layers = 6, (0, 1, 2, 3, 4, 5)
  cfg.combiner.depth = 6
  cfg.combiner.fuse_blocks = cfg.combiner.output_blocks = (2, 3, 4, 5)
  return cfg


def _release_rule_batch():
  """Clip 0: prompts in every view (sources 0.3 / 0.6 m along x, so their transfer lands
  shifted in the reference); clip 1: none, frame 0 moving, frame 1 static."""
  b, t, v, h, w = 2, 2, 3, 32, 48
  arrays = _hand_batch(b=b, t=t, v=v, h=h, w=w)
  arrays["prompt"][1] = 0.0
  arrays["cam_T_world"][1, 1, :, 0, 3] = 0.0
  arrays["depth_range"][:] = (1.0, 50.0)  # what a model with its own rule must not read
  return arrays


def test_release_rule_is_the_models_in_graph_range():
  """`eval.depth_range=release` runs the model with depth_range_mode='release': its range is
  `models.depth_range.release_depth_range` of the batch, not the batch's range."""
  import jax  # pylint: disable=g-import-not-at-top
  from flax.core import meta  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.geometry import prompt_transfer  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.models import depth_range as model_depth_range  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.models import drivemvs  # pylint: disable=g-import-not-at-top
  arrays = _release_rule_batch()
  b, t, v, h, w = arrays["prompt"].shape
  model = drivemvs.build_model(_release_test_model_config())
  inputs = {k: arrays[k] for k in ("images", "K", "cam_T_world", "view_valid", "prompt",
                                   "depth_range")}
  # The range depends on the batch only: any parameter values do (zeros, no init to compile).
  shapes = meta.unbox(jax.eval_shape(lambda k: drivemvs.init_variables(model, inputs, k),
                                     jax.random.key(0)))
  variables = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
  cfg = evaluate.with_defaults(None)
  cfg.eval.depth_range = "release"
  cfg.eval.output_keys = ("depth_range",)  # the rest of the network is never compiled
  out = np.asarray(evaluate.make_eval_step(model, cfg)(variables, inputs)["depth_range"])
  assert out.shape == (b, t, 2)

  bt = b * t
  K = arrays["K"].reshape(bt, v, 3, 3)
  poses = arrays["cam_T_world"].reshape(bt, v, 4, 4).astype(np.float64)
  prompt = arrays["prompt"].reshape(bt, v, h, w)
  valid = arrays["view_valid"].reshape(bt, v)
  src_T_ref = (poses[:, 1:] @ np.linalg.inv(poses[:, :1])).astype(np.float32)
  ref_T_src = (poses[:, :1] @ np.linalg.inv(poses[:, 1:])).astype(np.float32)
  _, transferred = prompt_transfer.transfer_source_prompts(prompt[:, 1:], K[:, 1:], K[:, 0],
                                                           ref_T_src, valid[:, 1:])
  assert np.asarray(transferred)[:t].any()
  d_min, d_max, rule = model_depth_range.release_depth_range(
      src_T_ref, K[:, 1, 0, 0], w, prompt[:, 0], transferred, t, valid[:, 1:])
  want = np.stack([np.asarray(d_min), np.asarray(d_max)], -1).reshape(b, t, 2)
  np.testing.assert_allclose(out, want, rtol=1e-6)
  np.testing.assert_array_equal(np.asarray(rule["has_prompt_per_clip"]), [True, False])
  # Clip 1 by hand: frame 0's heuristic (min |t| f / W, max |t| f / (0.01 W)), frame 1 static
  # (the release's [0.5, 150] m fallback), shared over the clip.
  np.testing.assert_allclose(out[1], [[0.3 * 20 / w, 150.0]] * t, rtol=1e-6)
  # Clip 0: the release's quantiles, not the host's prompt rule (0.5 q02, 2 q98, clamped).
  host, _ = depth_ranges.batch_depth_ranges(arrays, "prompt", data_config_lib.default_data_config())
  assert not np.allclose(out[0, 0], host[0], rtol=1e-3)
  assert not np.allclose(out[0, 0], arrays["depth_range"][0], rtol=1e-3)


class _OwnRangeStandIn(nn.Module):
  """The stand-in with DriveMVS's `depth_range_mode` argument (it must be 'release')."""

  @nn.compact
  def __call__(self, batch, *, train: bool = False, depth_range_mode: str = "batch"):
    assert depth_range_mode == "release", depth_range_mode
    return ef.StandInDepth(name="inner")(batch, train=train)


def test_release_rule_rows_log_the_rule_and_no_host_range(config, tmp_path, clip_batch):
  import jax  # pylint: disable=g-import-not-at-top
  cfg = evaluate.with_defaults(config)
  cfg.eval.depth_range = "release"
  cfg.eval.max_frames = 4
  _, arrays = clip_batch
  model = _OwnRangeStandIn()
  variables = model.init(jax.random.key(0), {k: arrays[k] for k in ("images", "depth_range")},
                         depth_range_mode="release")
  predictor = evaluate.ModelPredictor(model, variables, cfg, name="release_rule")
  assert not predictor.uses_batch_range and predictor.model_range_rule == "release"
  res = evaluate.run_evaluation({"release_rule": predictor, "c": baselines.ConstantPredictor()},
                                ["clips"], cfg, tmp_path, progress=False, print_table=False)
  assert res["clips"]["release_rule"]["depth_range"] == "release"
  with open(tmp_path / "frames.csv") as f:
    rows = list(csv.DictReader(f))
  assert {r["predictor"] for r in rows} == {"release_rule", "c"}
  for r in rows:
    if r["predictor"] == "release_rule":
      assert r["range_rule"] == "release" and np.isnan(float(r["d_min"])), r
      assert np.isnan(float(r["d_max"]))
    else:  # the baseline still gets the host's range (the prompt rule)
      assert r["range_rule"] == "prompt" and float(r["d_min"]) < float(r["d_max"]), r


# ------------------------------------------------------------------------------------------
# Compute dtype at inference (eval.dtype)
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("requested,model_dtype,backend,expected", [
    ("auto", "float32", "cpu", "float32"),      # CPU: the run's own dtype
    ("auto", "bfloat16", "cpu", "bfloat16"),    # ... which predict's --config.model.dtype sets
    ("auto", "float32", "gpu", "bfloat16"),     # accelerators: bfloat16
    ("auto", "float32", "tpu", "bfloat16"),
    ("float32", "bfloat16", "gpu", "float32"),  # an explicit value wins everywhere
    ("bfloat16", "float32", "cpu", "bfloat16"),
])
def test_inference_dtype_is_bfloat16_on_accelerators_unless_asked(requested, model_dtype,
                                                                   backend, expected):
  assert evaluate.inference_dtype(requested, model_dtype, backend) == expected


def test_inference_model_config_copies_only_when_the_dtype_changes():
  from drivemvs_jax.models import variants  # pylint: disable=g-import-not-at-top
  model_config = variants.model_config("test")
  cfg = evaluate.with_defaults(None)
  assert model_config.dtype == "float32" and cfg.eval.dtype == "auto"
  assert evaluate.inference_model_config(model_config, cfg, backend="cpu") is model_config
  on_gpu = evaluate.inference_model_config(model_config, cfg, backend="gpu")
  assert on_gpu.dtype == "bfloat16" and model_config.dtype == "float32"
  assert ({k: v for k, v in on_gpu.to_dict().items() if k != "dtype"}
          == {k: v for k, v in model_config.to_dict().items() if k != "dtype"})
  cfg.eval.dtype = "float32"
  assert evaluate.inference_model_config(model_config, cfg, backend="gpu") is model_config
  cfg.eval.dtype = "half"
  with pytest.raises(evaluate.EvalConfigError, match=r"^eval.dtype='half': expected one of "):
    evaluate.inference_model_config(model_config, cfg, backend="gpu")
