"""Export synthetic clips in the clip folder format, with a contact sheet per clip.

`export_clip(out_dir, seed=..., condition=..., num_frames=..., image_hw=...)` renders one
`SyntheticSequence` into a clip folder (`drivemvs_jax.data.clip_folder`); `export_clips` does N
of them (seeds seed, seed+1, ...) with a progress bar; `contact_sheet` draws image, depth and
LiDAR overlay rows for a person to look at.
"""
from __future__ import annotations

import pathlib
from typing import Any, Sequence

import cv2
import numpy as np

from drivemvs_jax.data import clip_folder
from drivemvs_jax.data.synthetic import sequence as sequence_lib
from drivemvs_jax.geometry import lidar as lidar_tools


def colourise_depth(depth: np.ndarray, max_depth: float = 80.0) -> np.ndarray:
  """RGB uint8 [H,W,3] of depth [H,W] (inverse-depth turbo colour map; invalid = black)."""
  valid = depth > 0
  inv = np.where(valid, 1.0 / np.maximum(depth, 1e-3), 0.0)
  lo = 1.0 / max_depth
  hi = max(float(inv[valid].max()) if valid.any() else 1.0, lo * 1.01)
  norm = np.clip((inv - lo) / (hi - lo), 0.0, 1.0)
  rgb = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
  return np.where(valid[..., None], rgb, 0).astype(np.uint8)


def lidar_overlay(image: np.ndarray, prompt: np.ndarray, max_depth: float = 80.0) -> np.ndarray:
  """The image darkened, with the sparse prompt [H,W] drawn as coloured dots."""
  out = (image.astype(np.float32) * 0.45).astype(np.uint8)
  colour = colourise_depth(prompt, max_depth)
  ys, xs = np.nonzero(prompt > 0)
  radius = 1 if image.shape[1] >= 400 else 0
  for y, x in zip(ys, xs):
    if radius:
      cv2.circle(out, (int(x), int(y)), radius, tuple(int(c) for c in colour[y, x]), -1)
    else:
      out[y, x] = colour[y, x]
  return out


def contact_sheet(frames: Sequence[dict[str, Any]], path: str | pathlib.Path,
                  title: str = "") -> pathlib.Path:
  """Writes a PNG with one row per frame: image | depth | LiDAR overlay."""
  rows = []
  for fr in frames:
    image = fr["image"]
    depth = fr.get("depth")
    depth_rgb = colourise_depth(depth) if depth is not None else np.zeros_like(image)
    if fr.get("lidar_points") is not None:
      prompt = lidar_tools.lidar_to_prompt(fr["lidar_points"], fr["cam_T_lidar"], fr["K"],
                                           image.shape[:2])
      overlay = lidar_overlay(image, prompt)
    else:
      overlay = np.zeros_like(image)
    sep = np.full((image.shape[0], 4, 3), 255, np.uint8)
    rows.append(np.concatenate([image, sep, depth_rgb, sep, overlay], axis=1))
    rows.append(np.full((4, rows[-1].shape[1], 3), 255, np.uint8))
  sheet = np.concatenate(rows[:-1], axis=0)
  if title:
    bar = np.full((22, sheet.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, title, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    sheet = np.concatenate([bar, sheet], axis=0)
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
  return path


def export_clip(out_dir: str | pathlib.Path, seed: int, condition: str = "day",
                num_frames: int = 24, image_hw: tuple[int, int] = (96, 128),
                K: np.ndarray | None = None, with_lidar: bool = True,
                sheet_path: str | pathlib.Path | None = None, sheet_rows: int = 4,
                overwrite: bool = False, progress: Any = None) -> pathlib.Path:
  """Renders SyntheticSequence(seed, condition, num_frames, image_hw) into a clip folder.

  Args:
    out_dir: the clip directory (created).
    seed, condition, num_frames, image_hw, K, with_lidar: as SyntheticSequence.
    sheet_path: where to write the contact sheet PNG (None: `<out_dir>/contact_sheet.png`;
      '' to skip).
    sheet_rows: frames shown on the sheet (evenly spaced).
    overwrite: allow an existing non-empty out_dir.
    progress: optional tqdm-like object updated per frame.

  Returns:
    The clip directory.
  """
  seq = sequence_lib.SyntheticSequence(seed, condition, num_frames, image_hw, K=K,
                                       with_lidar=with_lidar)
  picks = set(np.linspace(0, num_frames - 1, min(sheet_rows, num_frames)).round().astype(int)
              .tolist())
  kept = []

  def frames():
    for i in range(num_frames):
      fr = seq.frame(i)
      if i in picks:
        kept.append(fr)
      yield {k: fr[k] for k in ("image", "K", "cam_T_world", "depth", "sky", "lidar_points",
                                "cam_T_lidar", "condition") if k in fr}

  meta = {"source": "drivemvs_jax.data.synthetic", "seed": int(seed), "condition": condition,
          "lidar": "HDL-64E-like, 64 beams" if with_lidar else "none"}
  root = clip_folder.write_clip(out_dir, frames(), fps=seq.fps, metadata=meta,
                                overwrite=overwrite, progress=progress)
  if sheet_path is None:
    sheet_path = root / "contact_sheet.png"
  if sheet_path:
    contact_sheet(kept, sheet_path, title=f"seed {seed}  {condition}  {image_hw[0]}x{image_hw[1]}"
                  f"  frames {sorted(picks)}")
  return root


def export_clips(out_dir: str | pathlib.Path, num_clips: int, num_frames: int,
                 image_hw: tuple[int, int], seed: int = 0, condition: str | None = None,
                 with_lidar: bool = True, overwrite: bool = False, show_progress: bool = True
                 ) -> list[pathlib.Path]:
  """Writes clips `<out_dir>/clip_000000 ...` (seeds seed..seed+N-1) and their contact sheets.

  condition None cycles day, dark, rain, static over the clips.
  """
  from tqdm import tqdm  # local: only the exporter needs it

  from drivemvs_jax.data.synthetic import conditions as conditions_lib
  out_dir = pathlib.Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  roots = []
  with tqdm(total=num_clips * num_frames, unit="frame", disable=not show_progress) as bar:
    for c in range(num_clips):
      cond = condition or conditions_lib.CONDITIONS[c % len(conditions_lib.CONDITIONS)]
      clip_dir = out_dir / f"clip_{c:06d}"
      bar.set_description(f"clip {c + 1}/{num_clips} ({cond})")
      roots.append(export_clip(clip_dir, seed + c, cond, num_frames, image_hw,
                               with_lidar=with_lidar, sheet_path=out_dir / f"clip_{c:06d}.png",
                               overwrite=overwrite, progress=bar))
  return roots
