"""Outputs of an evaluation: metrics.json entries, the comparison table and the pictures.

Outputs in `out_dir`
--------------------
* `metrics.json`. With one predictor: `{suite: metrics}`, sweeps `{suite: {setting: metrics}}`.
  With several predictors a predictor level is inserted under the suite: `{suite: {predictor:
  metrics}}`, sweeps `{suite: {predictor: {setting: metrics}}}`. Every `metrics` entry holds
  `"protocol"`: the setting's `suites.Protocol` record (frames, crop, fit, image_hw,
  num_sources N, clip_length T, lidar_lines, gt, depth_range, max_depth, tae, release), so the
  predictor and setting levels stay as they were. With `eval.prompt_mode` other than `both`
  the suite keys carry the mode,
  `"synthetic[src_only]"` (with `all` one key per mode, `"synthetic[both]"` ...
  `"synthetic[none]"`). `metrics` holds `MAE` (m), `AbsRel` (%), `tau` (% of pixels with
  max(d/gt, gt/d) < 1.25), `MAE_np`, `AbsRel_np`, `tau_np` (the same away from the reference
  prompts), `MAE_above`, `AbsRel_above`, `tau_above` (the same above each column's top
  return of the reference prompt, where the LiDAR does not reach), `TAE` (%, VDA-style:
  integer pixels, round-and-splat, as before; also under `TAE_vda`), `TAE_release` and
  `TAE_release_tol` (%, the release's corrected TAE without and with the 0.25 tolerance, the
  mean over all frame pairs with a comparable pixel, counted in `TAE_release_pairs`), `frames`
  (images with valid GT), `frames_skipped`, `frames_np`, `frames_above`, `sequences`,
  `delta2`, `delta3` (%), `rmse` (m), `sq_rel` (m), `prompt_mode`, `depth_range` (the rule
  asked for), and for sweep settings the swept value (`beams` / `occlusion`).
  Setting keys are `"64"`, `"32"`, ... (beams) and `"0"`, `"0.25"`, ... (occlusion ratio).
* `frames.csv`: one row per (suite, setting, predictor, prompt mode, frame): source, scene,
  frame id, t, clip, condition, `N` and `T` (sources and clip length), `d_min`, `d_max` and
  `range_rule` (the clip's depth range and the rule actually used: prompt / heuristic / gt /
  fixed; NaN and 'mvsanywhere' or 'release' for a model that computes its own range), the
  per-image metrics and their `*_np` and `*_above` twins.
* `pictures/<suite>[/<setting>]/<scene>_<frame>.png`: image | prompt overlay | GT on top, then
  per predictor: depth | relative-error map | numbers; fixed colour scales
  (`drivemvs_jax.visualize`: inverse depth on 1-80 m, error 0-25 %).
* `<suite>.png` for sweeps: AbsRel against the swept value, one line per predictor.
* `metrics.md`: the comparison table that is also printed (with the N and T columns).
"""

from __future__ import annotations

import math
import re
from typing import Any, Mapping, Sequence

import numpy as np

from drivemvs_jax import metrics as metrics_lib
from drivemvs_jax import visualize

Arrays = Mapping[str, np.ndarray]


def summary_json(summary: Mapping[str, Any]) -> dict[str, Any]:
  out: dict[str, Any] = {"MAE": summary["mae"], "AbsRel": summary["abs_rel"],
                         "tau": summary["tau"]}
  for suffix in metrics_lib.REGION_SUFFIXES:
    if "mae" + suffix in summary:
      out.update({"MAE" + suffix: summary["mae" + suffix],
                  "AbsRel" + suffix: summary["abs_rel" + suffix],
                  "tau" + suffix: summary["tau" + suffix]})
  if "tae" in summary:
    out["TAE"] = summary["tae"]          # VDA-style; the key is kept for compatibility
    out["TAE_vda"] = summary["tae"]
  if "tae_release" in summary:
    out["TAE_release"] = summary["tae_release"]
    out["TAE_release_tol"] = summary.get("tae_release_tol")
    out["TAE_release_pairs"] = int(summary.get("num_sequences_tae_release", 0))
  out["frames"] = int(summary["num_images"])
  out["frames_skipped"] = int(summary["num_images_skipped"])
  for suffix in metrics_lib.REGION_SUFFIXES:
    if "num_images" + suffix in summary:
      out["frames" + suffix] = int(summary["num_images" + suffix])
  out["sequences"] = int(summary.get("num_sequences", 0))
  for k in ("delta2", "delta3", "rmse", "sq_rel"):
    out[k] = summary[k]
  return out



def safe_name(text: str) -> str:
  return re.sub(r"[^A-Za-z0-9._-]+", "_", str(text)).strip("_") or "x"


def _upscale(tile: np.ndarray, factor: int) -> np.ndarray:
  if factor <= 1:
    return tile
  return np.repeat(np.repeat(tile, factor, axis=0), factor, axis=1)


def picture(arrays: Arrays, b: int, t: int, preds: Mapping[str, np.ndarray],
             frame_metrics: Mapping[str, Mapping[str, float]], ecfg, title: str) -> np.ndarray:
  """image | prompt | GT, then per predictor depth | error | numbers (fixed scales)."""
  vis_range = tuple(float(v) for v in ecfg.vis_depth_range)
  gt = np.asarray(arrays["depth"][b, t])
  h, w = gt.shape
  factor = max(1, int(math.ceil(200 / w)))
  up = lambda x: _upscale(x, factor)  # noqa: E731
  image = visualize.to_uint8_rgb(np.asarray(arrays["images"][b, t, 0]))
  rows = [[visualize.label(up(image), title[:40]),
           visualize.label(up(visualize.prompt_overlay(image, arrays["prompt"][b, t, 0],
                                                       vis_range)), "prompt (reference)"),
           visualize.label(up(visualize.colourise_depth(gt, vis_range)), "ground truth")]]
  for name, depth in preds.items():
    d = np.asarray(depth[b, t])
    if d.shape != gt.shape:
      d = metrics_lib.nearest_resize(d, gt.shape)
    m = frame_metrics[name]
    rows.append([
        visualize.label(up(visualize.colourise_depth(d, vis_range)), f"{name}"[:30]),
        visualize.label(up(visualize.colourise_error(d, gt, float(ecfg.vis_error_max))),
                        f"|d-gt|/gt, 0-{100 * float(ecfg.vis_error_max):g}%"),
        visualize.label(visualize.text_tile(
            [name[:26], f"AbsRel {m['abs_rel']:.2f} %", f"MAE {m['mae']:.3f} m",
             f"tau {m['tau']:.1f} %"], (h * factor, w * factor)), "frame metrics")])
  sheet = visualize.grid(rows)
  bar = visualize.depth_colour_bar(sheet.shape[1], vis_range)
  return visualize.grid([[sheet], [visualize.label(bar, f"depth (m), inverse scale "
                                                   f"{vis_range[0]:g}-{vis_range[1]:g}")]])


def suite_key(suite: str, mode: str, prompt_mode: str) -> str:
  """The results key of `suite` in `mode`: the suite itself under the default `both`, else
  `suite[mode]` (every mode of `all` tagged, `both` included)."""
  return suite if prompt_mode == "both" else f"{suite}[{mode}]"



def nest_results(results: Mapping[str, Mapping[str, Mapping[str, Any]]],
                 sweeps: Mapping[str, bool], predictor_names: Sequence[str]) -> dict[str, Any]:
  """results[suite][label][predictor] -> the metrics.json nesting (module docstring)."""
  single = len(predictor_names) == 1
  out: dict[str, Any] = {}
  for suite, by_label in results.items():
    if single:
      p = predictor_names[0]
      out[suite] = ({label: r[p] for label, r in by_label.items()} if sweeps[suite]
                    else by_label[""][p])
    else:
      out[suite] = {p: ({label: r[p] for label, r in by_label.items()} if sweeps[suite]
                        else by_label[""][p]) for p in predictor_names}
  return out


def _fmt(value: Any, digits: int) -> str:
  return "-" if value is None else f"{value:.{digits}f}"


def comparison_table(results: Mapping[str, Mapping[str, Mapping[str, Any]]],
                     sweep_keys: Mapping[str, str | None],
                     shapes: Mapping[str, tuple[int, int]] | None = None) -> str:
  """Markdown table: one row per (suite key, setting, predictor).

  N / T: sources per reference frame and clip length (`shapes[suite]`, '-' when unknown);
  `_np` columns: away from the reference prompts; TAE VDA: `TAE` (VDA-style); TAE rel. / rel.
  tol: the release's corrected TAE without / with its 0.25 tolerance.
  """
  shapes = shapes or {}
  lines = ["| suite | predictor | N | T | MAE (m) | AbsRel (%) | τ<1.25 (%) | MAE_np (m) | "
           "AbsRel_np (%) | τ_np (%) | TAE VDA (%) | TAE rel. (%) | TAE rel. tol (%) | frames |",
           "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
  for suite, by_label in results.items():
    n, t = shapes.get(suite, ("-", "-"))
    for label, by_pred in by_label.items():
      name = suite if not label else f"{suite} {sweep_keys[suite]}={label}"
      for pred, m in by_pred.items():
        lines.append(f"| {name} | {pred} | {n} | {t} | {_fmt(m['MAE'], 3)} | "
                     f"{_fmt(m['AbsRel'], 2)} | "
                     f"{_fmt(m['tau'], 2)} | {_fmt(m.get('MAE_np'), 3)} | "
                     f"{_fmt(m.get('AbsRel_np'), 2)} | {_fmt(m.get('tau_np'), 2)} | "
                     f"{_fmt(m.get('TAE'), 3)} | {_fmt(m.get('TAE_release'), 3)} | "
                     f"{_fmt(m.get('TAE_release_tol'), 3)} | {m['frames']} |")
  return "\n".join(lines)

