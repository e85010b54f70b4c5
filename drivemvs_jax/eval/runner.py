"""The evaluation loop: every predictor over every setting of every suite, in every prompt mode.

For every suite and every setting of a sweep, the eval split of the data pipeline
(`drivemvs_jax.data`, non-overlapping clips, no augmentation) is read once and every predictor
runs on the same batches (prepared by `prompts.prepare_batch`). Metrics come from
`drivemvs_jax.metrics` (per image over GT > 0.5 m inside the setting's crop and max depth,
`scoring.scored_gt`; the prediction nearest-upsampled to the GT size, then the mean over
images; TAE over consecutive frames of each scene, averaged over scenes). `*_np` metrics
exclude GT pixels within `eval.np_radius` px of a valid reference prompt pixel of what the
predictors got (equal to the plain metrics when the reference view has no prompt, as the
release).
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping, Sequence

import grain
import ml_collections
import numpy as np
import tqdm

from drivemvs_jax import batch as batch_lib
from drivemvs_jax import metrics as metrics_lib
from drivemvs_jax import paths
from drivemvs_jax import visualize
from drivemvs_jax.data import pipeline
from drivemvs_jax.data import prompt_modes
from drivemvs_jax.eval import report
from drivemvs_jax.eval import scoring
from drivemvs_jax.eval.config import check_eval_config, with_defaults
from drivemvs_jax.eval.predictors import Predictor
from drivemvs_jax.eval.prompts import prepare_batch
from drivemvs_jax.eval.suites import Setting, suite_settings


class _TaeTracker:
  """Streaming TAEs over consecutive reference frames of each scene (one predictor, one mode).

  Consecutive means the same scene and frame id + stride (pairs may span two clips). Per pair:
  * `metrics.temporal_alignment_error` of the two frames (VDA-style, the mean of both
    directions); a scene's TAE is the mean over its pairs, i.e. VDA's sum / (2 (N - 1)) over
    the scene, and scenes count equally;
  * `metrics.release_tae_pair` without and with `tolerance` (the release's corrected TAE,
    frame a's K, b_T_a = cam_T_world_b inv(cam_T_world_a)); as the release, these are averaged
    over all pairs of the setting, pairs without a comparable pixel skipped.
  K is scaled to the prediction's size when it differs from the batch's.
  """

  def __init__(self, scene_poses: Mapping[str, np.ndarray], stride: int,
               tolerance: float = metrics_lib.RELEASE_TAE_TOLERANCE):
    self.scene_poses = scene_poses
    self.stride = stride
    self.tolerance = float(tolerance)
    self.last = None
    self.pairs: dict[str, list[float]] = {}
    self.release: list[tuple[str, float | None, float | None]] = []

  def add(self, scene: str, frame_id: int, depth: np.ndarray, K: np.ndarray):
    poses = self.scene_poses.get(scene)
    if poses is None:
      return
    pose = poses[frame_id]
    last = self.last
    if last is not None and last[0] == scene and frame_id == last[1] + self.stride:
      tae = metrics_lib.temporal_alignment_error(np.stack([last[2], depth]),
                                                 np.stack([last[3], K]), np.stack([last[4], pose]))
      self.pairs.setdefault(scene, []).append(tae)
      b_T_a = pose @ np.linalg.inv(last[4])
      plain = metrics_lib.release_tae_pair(last[2], depth, last[3], b_T_a)
      tol = metrics_lib.release_tae_pair(last[2], depth, last[3], b_T_a, self.tolerance)
      self.release.append((f"{scene}#{frame_id}", plain, tol))
    self.last = (scene, frame_id, depth, K, pose)

  def finish(self, acc: metrics_lib.MetricAccumulator):
    for scene, values in self.pairs.items():
      acc.add_tae(scene, float(np.mean(values)))
    # One entry per pair: the accumulator's mean over entries is the release's mean over pairs.
    for pair, plain, tol in self.release:
      acc.add_tae(pair, None if plain is None else 100.0 * plain, key="tae_release")
      acc.add_tae(pair, None if tol is None else 100.0 * tol, key="tae_release_tol")


def _scale_K(K: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
  """`[3,3]` intrinsics of an `from_hw` image rescaled to `to_hw` (pixel-centre convention)."""
  if tuple(from_hw) == tuple(to_hw):
    return K
  out = np.array(K, np.float64, copy=True)
  out[0] *= to_hw[1] / from_hw[1]
  out[1] *= to_hw[0] / from_hw[0]
  out[2] = (0.0, 0.0, 1.0)
  return out


def _scene_poses(data_config) -> dict[str, np.ndarray]:
  entries = pipeline.build_entries(data_config, "eval")
  return {seq.scene_id: np.asarray(seq.poses(), np.float64)
          for e in entries for seq in e["sequences"]}



def _check_output(name: str, suite: str, out: Mapping[str, Any], shape: tuple[int, ...]
                  ) -> np.ndarray:
  if "depth" not in out:
    raise KeyError(f"predictor {name!r} ({suite}): outputs lack 'depth' (found {sorted(out)})")
  depth = np.asarray(out["depth"], np.float32)
  if depth.ndim != 4 or depth.shape[:2] != tuple(shape[:2]):
    raise ValueError(f"predictor {name!r} ({suite}): depth expected [B,T,h,w] with B,T = "
                     f"{tuple(shape[:2])}, found {depth.shape}")
  if not np.all(np.isfinite(depth)):
    raise FloatingPointError(f"predictor {name!r} ({suite}): depth has non-finite values")
  return depth



def evaluate_setting(predictors: Mapping[str, Predictor], setting: Setting,
                     config: ml_collections.ConfigDict, out_dir: os.PathLike,
                     csv_acc: metrics_lib.MetricAccumulator, progress: bool = True
                     ) -> dict[str, dict[str, dict[str, Any]]]:
  """Runs every predictor over one setting in every prompt mode of `eval.prompt_mode`.

  Returns:
    `{mode: {predictor: metrics json}}`.
  """
  ecfg = check_eval_config(config)
  modes = prompt_modes.eval_modes(ecfg.prompt_mode)
  rule = ecfg.depth_range
  np_radius = int(ecfg.np_radius)
  data_cfg = setting.data_config
  protocol = setting.protocol
  crop = protocol.crop if protocol is not None else "none"
  max_depth = protocol.max_depth if protocol is not None else None
  n_sources, clip_len = int(data_cfg.num_sources), int(data_cfg.frames_per_clip)
  ds = pipeline.make_dataset(data_cfg, "eval", seed=int(ecfg.seed))
  num_batches = len(ds)
  per_batch = int(data_cfg.batch_size) * int(data_cfg.frames_per_clip)
  if int(ecfg.max_frames) > 0:
    num_batches = min(num_batches, -(-int(ecfg.max_frames) // per_batch))
  ds = ds[:num_batches]
  iterator = ds.to_iter_dataset(grain.ReadOptions(num_threads=int(ecfg.read_threads),
                                                  prefetch_buffer_size=2))
  accs = {m: {name: metrics_lib.MetricAccumulator() for name in predictors} for m in modes}
  scene_poses = _scene_poses(data_cfg) if ecfg.tae and int(data_cfg.frames_per_clip) else {}
  taes = {m: {name: _TaeTracker(scene_poses, int(data_cfg.frame_stride),
                                float(ecfg.tae_release_tolerance)) for name in predictors}
          for m in modes}
  num_pics = int(ecfg.num_pictures)
  picture_batches = set(np.unique(np.round(np.linspace(0, num_batches - 1, num_pics)).astype(
      int)).tolist()) if num_pics > 0 and num_batches else set()
  desc = setting.suite + (f" {setting.sweep_key}={setting.label}" if setting.label else "")
  for i, batch in enumerate(tqdm.tqdm(iterator, total=num_batches, desc=desc,
                                      disable=not progress, leave=False)):
    batch_arrays, meta = pipeline.split_batch(batch)
    # The GT the metrics see: outside the crop or beyond max_depth set to 0 (not scored).
    gt = scoring.scored_gt(batch_arrays["depth"], crop, max_depth)
    b_size, t_size = gt.shape[:2]
    frame_ids = np.asarray(meta["frame_ids"])
    base_rows = []
    for b in range(b_size):
      for t in range(t_size):
        base_rows.append({"suite": setting.suite, "setting": setting.label,
                          "source": str(meta["source"][b]), "scene": str(meta["scene"][b]),
                          "frame": int(frame_ids[b, t, 0]), "t": t, "clip": int(meta["clip"][b]),
                          "condition": str(meta["condition"][b]), "N": n_sources,
                          "T": clip_len})
    for mode in modes:
      key = report.suite_key(setting.suite, mode, ecfg.prompt_mode)
      mode_desc = desc + ("" if ecfg.prompt_mode == "both" else f" [{mode}]")
      arrays, used = prepare_batch(batch_arrays, mode, setting, rule)
      batch_lib.validate_batch(arrays, require_depth=True)
      ranges = np.asarray(arrays["depth_range"], np.float64)
      ref_prompt = np.asarray(arrays["prompt"][:, :, 0])
      preds, per_image = {}, {}
      for name, predictor in predictors.items():
        depth = _check_output(name, mode_desc, predictor.predict(arrays), gt.shape)
        m = metrics_lib.depth_metrics(depth, gt)
        m.update(metrics_lib.depth_metrics_np(depth, gt, prompt=ref_prompt, radius=np_radius))
        m.update(metrics_lib.depth_metrics_above(depth, gt, ref_prompt))
        own_range = getattr(predictor, "uses_batch_range", True)
        rows = [dict(r, predictor=name, prompt_mode=mode,
                     d_min=float(ranges[j // t_size, 0]) if own_range else float("nan"),
                     d_max=float(ranges[j // t_size, 1]) if own_range else float("nan"),
                     range_rule=(used[j // t_size] if own_range
                                 else getattr(predictor, "model_range_rule", None) or rule))
                for j, r in enumerate(base_rows)]
        accs[mode][name].add(m, rows)
        csv_acc.add(m, rows)
        preds[name], per_image[name] = depth, m
        if scene_poses:
          for b in range(b_size):
            for t in range(t_size):
              K = _scale_K(np.asarray(arrays["K"][b, t, 0], np.float64), gt.shape[2:],
                           depth.shape[2:])
              taes[mode][name].add(base_rows[b * t_size + t]["scene"],
                                   base_rows[b * t_size + t]["frame"], depth[b, t], K)
      if i in picture_batches:
        pic_dir = out_dir / "pictures" / report.safe_name(key)
        if setting.label:
          pic_dir = pic_dir / report.safe_name(setting.label)
        fm = {name: {k: float(per_image[name][k][0, 0]) for k in ("abs_rel", "mae", "tau")}
              for name in predictors}
        first = base_rows[0]
        title = f"{first['scene']} #{first['frame']}" + (
            "" if ecfg.prompt_mode == "both" else f" [{mode}]")
        pic_name = f"{report.safe_name(first['scene'])}_{first['frame']:06d}.png"
        visualize.write_rgb(pic_dir / pic_name,
                            report.picture(arrays, 0, 0, preds, fm, ecfg, title))
  results: dict[str, dict[str, dict[str, Any]]] = {}
  for mode in modes:
    results[mode] = {}
    for name in predictors:
      taes[mode][name].finish(accs[mode][name])
      summary = report.summary_json(accs[mode][name].summary())
      summary["prompt_mode"] = mode
      summary["depth_range"] = rule
      if setting.sweep_key:
        summary[setting.sweep_key] = setting.sweep_value
      if protocol is not None:
        summary["protocol"] = protocol.as_json()
      results[mode][name] = summary
  return results


def run_evaluation(predictors: Mapping[str, Predictor], suites: Sequence[str],
                   config: ml_collections.ConfigDict | None, out_dir: str | os.PathLike, *,
                   progress: bool = True, print_table: bool = True) -> dict[str, Any]:
  """Evaluates every predictor on every suite; writes the outputs (module docstring).

  Args:
    predictors: name -> Predictor (names become the predictor keys and CSV values).
    suites: suite names (`SUITES`, sweeps optionally as 'NAME:BASE'); each runs in every mode
      of `eval.prompt_mode`.
    config: the experiment config (`data`, optional `eval`, `model`); None for the defaults.
    out_dir: output folder (created); nothing is written elsewhere.
    progress: tqdm progress bars.
    print_table: print the markdown comparison table.

  Returns:
    The metrics.json dict.
  """
  if not predictors:
    raise ValueError("run_evaluation: no predictors")
  for name, p in predictors.items():
    if not isinstance(p, Predictor):
      raise TypeError(f"predictor {name!r}: expected a name and predict(arrays), found "
                      f"{type(p).__name__}")
  config = with_defaults(config)
  ecfg = check_eval_config(config)
  modes = prompt_modes.eval_modes(ecfg.prompt_mode)
  suites = list(suites) or list(ecfg.suites)
  out = paths.as_path(out_dir)     # any epath: --out gs://bucket/eval works
  out.mkdir(parents=True, exist_ok=True)
  all_settings = {suite: suite_settings(suite, config) for suite in suites}  # fail early
  csv_acc = metrics_lib.MetricAccumulator()
  results: dict[str, dict[str, dict[str, Any]]] = {}
  sweep_keys, shapes = {}, {}
  for suite, settings in all_settings.items():
    by_label = {setting.label: evaluate_setting(predictors, setting, config, out, csv_acc,
                                                progress) for setting in settings}
    for mode in modes:
      key = report.suite_key(suite, mode, ecfg.prompt_mode)
      results[key] = {label: by_mode[mode] for label, by_mode in by_label.items()}
      sweep_keys[key] = settings[0].sweep_key
      data0 = settings[0].data_config
      shapes[key] = (int(data0.num_sources), int(data0.frames_per_clip))
      if settings[0].sweep_key:
        labels = [s.label for s in settings]
        series = {p: [results[key][lab][p]["AbsRel"] for lab in labels] for p in predictors}
        x_title = ("LiDAR beams" if settings[0].sweep_key == "beams"
                   else "occlusion ratio (bottom-up)")
        visualize.write_rgb(out / f"{report.safe_name(key)}.png", visualize.line_plot(
            series, labels, title=f"AbsRel vs {settings[0].sweep_key} ({key})", x_title=x_title,
            y_title="AbsRel (%)"))
  names = list(predictors)
  nested = report.nest_results(results, {s: bool(k) for s, k in sweep_keys.items()}, names)
  (out / "metrics.json").write_text(json.dumps(nested, indent=1))
  csv_acc.write_csv(out / "frames.csv")
  table = report.comparison_table(results, sweep_keys, shapes)
  (out / "metrics.md").write_text(table + "\n")
  (out / "eval_config.json").write_text(config.eval.to_json(indent=1))
  if print_table:
    print(table)
  return nested
