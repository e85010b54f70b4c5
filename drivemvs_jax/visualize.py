"""Pictures and exports shared by evaluation, prediction and data inspection (host-side numpy/OpenCV).

* Colourisation with **fixed, documented scales** so that pictures of different frames, runs
  and predictors are comparable:
  - depth: turbo colour map of inverse depth between `VIS_DEPTH_RANGE` = (1 m, 80 m); near is
    red, far is blue, beyond 80 m saturates to the far colour, invalid (0) is black;
  - error: magma colour map of the per-pixel relative error |pred - gt| / gt from 0 to
    `VIS_ERROR_MAX` = 0.25 (bright = 25 % or worse), pixels without valid GT are black.
* Panels: labelled tiles, a depth colour bar, grids of tiles.
* A line plot drawn with OpenCV (matplotlib is not a dependency): AbsRel against beams /
  occlusion ratio for the robustness sweeps.
* Exports: 16-bit depth PNGs in the KITTI convention (metres x 256, 0 = invalid), binary
  little-endian PLY point clouds (float32 x y z, uint8 r g b) and their reader, a voxel grid
  that fuses the point clouds of many frames (`VoxelCloud`), and an mp4 writer (`VideoWriter`:
  H.264 with the [video] extra, else OpenCV's mp4v).

Images are RGB uint8 `[H,W,3]` unless a docstring says otherwise (OpenCV's BGR order appears
only inside the writers).
"""

from __future__ import annotations

import logging
import os
import pathlib
import warnings
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

from drivemvs_jax import paths

# Fixed colour scales (see the module docstring).
VIS_DEPTH_RANGE = (1.0, 80.0)   # metres, inverse-depth scale of depth pictures
VIS_ERROR_MAX = 0.25            # relative error at which the error colour saturates
KITTI_DEPTH_SCALE = 256.0       # uint16 depth PNG value per metre

PathLike = str | os.PathLike

_log = logging.getLogger(__name__)

# Distinct line colours (RGB) for plots.
_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))


# ------------------------------------------------------------------------------------------
# Colourisation
# ------------------------------------------------------------------------------------------


def to_uint8_rgb(image: np.ndarray) -> np.ndarray:
  """`[H,W,3]` float in [0,1] or uint8 to uint8 RGB."""
  image = np.asarray(image)
  if image.ndim != 3 or image.shape[-1] != 3:
    raise ValueError(f"image: expected [H,W,3], found shape {image.shape}")
  if image.dtype == np.uint8:
    return image
  return (np.clip(np.nan_to_num(image.astype(np.float32)), 0.0, 1.0) * 255.0 + 0.5).astype(
      np.uint8)


def _apply_colormap(values01: np.ndarray, colormap: int) -> np.ndarray:
  """`[H,W]` values in [0,1] to RGB uint8 with an OpenCV colour map."""
  idx = (np.clip(values01, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
  return cv2.applyColorMap(idx, colormap)[..., ::-1].copy()


def depth_to_unit(depth: np.ndarray, depth_range: Sequence[float] = VIS_DEPTH_RANGE
                  ) -> np.ndarray:
  """Position of depth `[...]` on the fixed inverse-depth scale: 1 at d_min (near), 0 at d_max."""
  d_min, d_max = float(depth_range[0]), float(depth_range[1])
  if not 0 < d_min < d_max:
    raise ValueError(f"depth_range: expected 0 < d_min < d_max, found {tuple(depth_range)}")
  depth = np.asarray(depth, np.float64)
  safe = np.where(np.isfinite(depth) & (depth > 0), depth, d_max)
  inv = 1.0 / safe
  return np.clip((inv - 1.0 / d_max) / (1.0 / d_min - 1.0 / d_max), 0.0, 1.0)


def colourise_depth(depth: np.ndarray, depth_range: Sequence[float] = VIS_DEPTH_RANGE,
                    colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
  """RGB uint8 `[H,W,3]` of depth `[H,W]` metres on the fixed inverse-depth scale; 0 = black."""
  depth = np.asarray(depth)
  if depth.ndim != 2:
    raise ValueError(f"depth: expected [H,W], found shape {depth.shape}")
  valid = np.isfinite(depth) & (depth > 0)
  rgb = _apply_colormap(depth_to_unit(depth, depth_range), colormap)
  rgb[~valid] = 0
  return rgb


def colourise_error(pred: np.ndarray, gt: np.ndarray, max_rel: float = VIS_ERROR_MAX,
                    min_depth: float = 0.5, colormap: int = cv2.COLORMAP_MAGMA) -> np.ndarray:
  """RGB uint8 `[H,W,3]` of |pred - gt| / gt on [0, max_rel]; black where GT <= min_depth.

  `pred` is nearest-resized to the GT size first if they differ (as the metrics do).
  """
  gt = np.asarray(gt, np.float64)
  pred = np.asarray(pred, np.float64)
  if pred.shape != gt.shape:
    from drivemvs_jax import metrics  # pylint: disable=g-import-not-at-top
    pred = metrics.nearest_resize(pred, gt.shape)
  valid = np.isfinite(gt) & (gt > min_depth) & np.isfinite(pred)
  rel = np.where(valid, np.abs(pred - np.where(valid, gt, 1.0)) / np.where(valid, gt, 1.0), 0.0)
  rgb = _apply_colormap(rel / max_rel, colormap)
  rgb[~valid] = 0
  return rgb


def prompt_overlay(image: np.ndarray, prompt: np.ndarray,
                   depth_range: Sequence[float] = VIS_DEPTH_RANGE, dim: float = 0.45,
                   radius: int | None = None) -> np.ndarray:
  """The image darkened by `dim`, with the sparse prompt `[H,W]` drawn as coloured dots.

  Dots use the depth colour scale; `radius` None picks 0 (single pixels) below 400 px width.
  """
  base = (to_uint8_rgb(image).astype(np.float32) * dim).astype(np.uint8)
  prompt = np.asarray(prompt)
  if prompt.shape != base.shape[:2]:
    raise ValueError(f"prompt {prompt.shape} and image {base.shape[:2]} differ in size")
  colours = colourise_depth(prompt, depth_range)
  ys, xs = np.nonzero(np.isfinite(prompt) & (prompt > 0))
  radius = (1 if base.shape[1] >= 400 else 0) if radius is None else int(radius)
  if radius <= 0:
    base[ys, xs] = colours[ys, xs]
    return base
  for y, x in zip(ys, xs):
    cv2.circle(base, (int(x), int(y)), radius, tuple(int(c) for c in colours[y, x]), -1)
  return base


# ------------------------------------------------------------------------------------------
# Panels
# ------------------------------------------------------------------------------------------


def label(tile: np.ndarray, text: str, bar_height: int = 16) -> np.ndarray:
  """The tile with a white title bar above it."""
  tile = to_uint8_rgb(tile)
  bar = np.full((bar_height, tile.shape[1], 3), 255, np.uint8)
  scale = 0.35 if bar_height <= 16 else 0.5
  cv2.putText(bar, text, (3, bar_height - 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1,
              cv2.LINE_AA)
  return np.concatenate([bar, tile], axis=0)


def text_tile(lines: Sequence[str], hw: tuple[int, int]) -> np.ndarray:
  """A white `[H,W,3]` tile with lines of black text."""
  tile = np.full(tuple(hw) + (3,), 255, np.uint8)
  for i, line in enumerate(lines):
    cv2.putText(tile, line, (4, 14 + 14 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1,
                cv2.LINE_AA)
  return tile


def grid(rows: Sequence[Sequence[np.ndarray]], gap: int = 4) -> np.ndarray:
  """Tiles `rows[i][j]` (RGB uint8, any sizes) on a white background, row-major."""
  if not rows or not all(rows):
    raise ValueError("grid: expected a non-empty list of non-empty rows")
  heights = [max(t.shape[0] for t in row) for row in rows]
  widths = [sum(t.shape[1] for t in row) + gap * (len(row) - 1) for row in rows]
  out = np.full((sum(heights) + gap * (len(rows) - 1), max(widths), 3), 255, np.uint8)
  y = 0
  for row, h in zip(rows, heights):
    x = 0
    for t in row:
      t = to_uint8_rgb(t)
      out[y:y + t.shape[0], x:x + t.shape[1]] = t
      x += t.shape[1] + gap
    y += h + gap
  return out


def depth_colour_bar(width: int, depth_range: Sequence[float] = VIS_DEPTH_RANGE,
                     height: int = 28, ticks: Sequence[float] = (1, 2, 3, 5, 10, 20, 80)
                     ) -> np.ndarray:
  """A horizontal legend of the depth colour scale with tick labels in metres."""
  d_min, d_max = float(depth_range[0]), float(depth_range[1])
  # Left = far (d_max), right = near (d_min), matching the inverse-depth mapping.
  unit = np.linspace(0.0, 1.0, max(width, 2))[None, :].repeat(12, axis=0)
  bar = _apply_colormap(unit, cv2.COLORMAP_TURBO)
  out = np.full((height, bar.shape[1], 3), 255, np.uint8)
  out[:12] = bar
  for d in ticks:
    if not d_min <= d <= d_max:
      continue
    x = int(round(float(depth_to_unit(np.array([d]), depth_range)[0]) * (bar.shape[1] - 1)))
    cv2.line(out, (x, 8), (x, 14), (0, 0, 0), 1)
    cv2.putText(out, f"{d:g}", (max(0, min(x - 6, bar.shape[1] - 18)), height - 3),
                cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
  return out


def write_rgb(path: PathLike, rgb: np.ndarray) -> os.PathLike:
  """Writes an RGB uint8 image (PNG/JPEG by suffix); creates parent folders.

  `path` may be any `etils.epath` location (gs://...): the image is encoded in memory and
  written as bytes. Returns the path (a pathlib.Path for a local one)."""
  local = paths.is_local(path)
  path = pathlib.Path(path) if local else paths.as_path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  ok, encoded = cv2.imencode(path.suffix or ".png",
                             cv2.cvtColor(to_uint8_rgb(rgb), cv2.COLOR_RGB2BGR))
  if not ok:
    raise OSError(f"{path}: cv2.imencode failed")
  path.write_bytes(encoded.tobytes())
  return path


# ------------------------------------------------------------------------------------------
# Line plot (OpenCV)
# ------------------------------------------------------------------------------------------


def _nice_ticks(lo: float, hi: float, count: int = 5) -> np.ndarray:
  span = max(hi - lo, 1e-9)
  raw = span / max(count, 1)
  mag = 10 ** np.floor(np.log10(raw))
  step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=raw)
  start = np.ceil(lo / step) * step
  return np.arange(start, hi + 0.5 * step, step)


def line_plot(series: Mapping[str, Sequence[float]], x_labels: Sequence[str], *,
              title: str = "", x_title: str = "", y_title: str = "",
              size: tuple[int, int] = (360, 520)) -> np.ndarray:
  """RGB uint8 `[H,W,3]` line plot of one or more series over categorical x positions.

  Args:
    series: name -> y values (one per x label; NaN leaves a gap).
    x_labels: the x tick labels, drawn evenly spaced in the given order.
    title, x_title, y_title: texts.
    size: (H, W) of the picture.
  """
  height, width = size
  n = len(x_labels)
  if n == 0:
    raise ValueError("line_plot: no x positions")
  for name, ys in series.items():
    if len(ys) != n:
      raise ValueError(f"line_plot: series {name!r} has {len(ys)} values for {n} x labels")
  img = np.full((height, width, 3), 255, np.uint8)
  left, right, top, bottom = 58, 16, 30, 48
  legend_h = 14 * len(series)
  x0, x1, y0, y1 = left, width - right, top + legend_h, height - bottom
  values = np.array([v for ys in series.values() for v in ys], np.float64)
  values = values[np.isfinite(values)]
  lo, hi = (float(values.min()), float(values.max())) if values.size else (0.0, 1.0)
  pad = 0.08 * max(hi - lo, abs(hi) * 0.1, 1e-6)
  lo, hi = lo - pad, hi + pad
  if values.size and values.min() >= 0:
    lo = max(lo, 0.0)

  def px(i, v):
    x = x0 + (x1 - x0) * (0.5 if n == 1 else i / (n - 1))
    y = y1 - (y1 - y0) * (v - lo) / (hi - lo)
    return int(round(x)), int(round(y))

  font = cv2.FONT_HERSHEY_SIMPLEX
  for tick in _nice_ticks(lo, hi):
    _, y = px(0, tick)
    cv2.line(img, (x0, y), (x1, y), (225, 225, 225), 1)
    cv2.putText(img, f"{tick:.3g}", (4, y + 4), font, 0.38, (60, 60, 60), 1, cv2.LINE_AA)
  cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
  for i, lab in enumerate(x_labels):
    x, _ = px(i, lo)
    cv2.line(img, (x, y1), (x, y1 + 4), (0, 0, 0), 1)
    (tw, _), _ = cv2.getTextSize(str(lab), font, 0.4, 1)
    cv2.putText(img, str(lab), (x - tw // 2, y1 + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
  if x_title:
    (tw, _), _ = cv2.getTextSize(x_title, font, 0.45, 1)
    cv2.putText(img, x_title, ((x0 + x1 - tw) // 2, height - 8), font, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
  if y_title:
    cv2.putText(img, y_title, (4, top - 10 + legend_h), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
  if title:
    cv2.putText(img, title, (x0, 18), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
  for k, (name, ys) in enumerate(series.items()):
    colour = _PALETTE[k % len(_PALETTE)]
    pts = [px(i, v) if np.isfinite(v) else None for i, v in enumerate(np.asarray(ys, float))]
    for a, b in zip(pts[:-1], pts[1:]):
      if a is not None and b is not None:
        cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
    for p in pts:
      if p is not None:
        cv2.circle(img, p, 4, colour, -1, cv2.LINE_AA)
    ly = top + 14 * k
    cv2.line(img, (x1 - 150, ly), (x1 - 130, ly), colour, 2)
    cv2.putText(img, name[:22], (x1 - 124, ly + 4), font, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
  return img


# ------------------------------------------------------------------------------------------
# Depth PNGs (KITTI convention)
# ------------------------------------------------------------------------------------------


def depth_to_png16(depth: np.ndarray, scale: float = KITTI_DEPTH_SCALE) -> np.ndarray:
  """uint16 `[H,W]` = round(depth * scale), 0 for invalid; depths beyond 65535 / scale saturate."""
  depth = np.asarray(depth, np.float64)
  valid = np.isfinite(depth) & (depth > 0)
  raw = np.where(valid, np.round(depth * scale), 0.0)
  # A valid depth below half a quantum would round to 0 (= invalid): keep it as the smallest step.
  raw = np.where(valid & (raw < 1), 1.0, raw)
  return np.clip(raw, 0, 65535).astype(np.uint16)


def write_depth_png(path: PathLike, depth: np.ndarray, scale: float = KITTI_DEPTH_SCALE
                    ) -> pathlib.Path:
  """Writes depth `[H,W]` metres as a 16-bit PNG (metres x scale, 0 = invalid)."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  if not cv2.imwrite(str(path), depth_to_png16(depth, scale)):
    raise OSError(f"{path}: cv2.imwrite failed")
  return path


def read_depth_png(path: PathLike, scale: float = KITTI_DEPTH_SCALE) -> np.ndarray:
  """float32 `[H,W]` metres of a 16-bit depth PNG (0 = invalid)."""
  raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
  if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
    raise ValueError(f"{path}: expected a single-channel uint16 PNG")
  return (raw.astype(np.float32) / np.float32(scale)).astype(np.float32)


# ------------------------------------------------------------------------------------------
# Point clouds
# ------------------------------------------------------------------------------------------


def depth_to_points(depth: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray | None = None,
                    image: np.ndarray | None = None, stride: int = 1,
                    max_depth: float | None = None, dtype: Any = np.float32
                    ) -> tuple[np.ndarray, np.ndarray]:
  """Back-projects valid depth pixels (centres at +0.5) into the world frame.

  Args:
    depth: `[H,W]` metres, 0 = invalid.
    K: `[3,3]` intrinsics in pixels of `depth`.
    world_T_cam: `[4,4]` camera-to-world pose (None: camera frame).
    image: optional `[H,W,3]` colours (uint8 or float in [0,1]); grey without.
    stride: keep every `stride`-th row and column (subsampling).
    max_depth: optional cut (e.g. to drop sky at the far end of the depth range).
    dtype: of xyz (computed in float64; float32 is what a PLY stores).

  Returns:
    (xyz `[P,3]` dtype, rgb `[P,3]` uint8), row-major over the kept pixels.
  """
  depth = np.asarray(depth, np.float64)
  if depth.ndim != 2:
    raise ValueError(f"depth: expected [H,W], found shape {depth.shape}")
  stride = max(int(stride), 1)
  rows = np.arange(0, depth.shape[0], stride)
  cols = np.arange(0, depth.shape[1], stride)
  sub = depth[np.ix_(rows, cols)]
  valid = np.isfinite(sub) & (sub > 0)
  if max_depth is not None:
    valid &= sub <= max_depth
  r, c = np.nonzero(valid)
  z = sub[r, c]
  v_px, u_px = rows[r] + 0.5, cols[c] + 0.5
  inv_k = np.linalg.inv(np.asarray(K, np.float64))
  pix = np.stack([u_px, v_px, np.ones_like(z)], axis=-1)
  pts = (pix @ inv_k.T) * z[:, None]
  if world_T_cam is not None:
    world_T_cam = np.asarray(world_T_cam, np.float64)
    pts = pts @ world_T_cam[:3, :3].T + world_T_cam[:3, 3]
  if image is not None:
    img = to_uint8_rgb(image)
    if img.shape[:2] != depth.shape:
      raise ValueError(f"image {img.shape[:2]} and depth {depth.shape} differ in size")
    rgb = img[rows[r], cols[c]]
  else:
    rgb = np.full((z.size, 3), 200, np.uint8)
  return pts.astype(dtype), rgb.astype(np.uint8)


_PLY_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                       ("green", "u1"), ("blue", "u1")])


def write_ply(path: PathLike, xyz: np.ndarray, rgb: np.ndarray | None = None) -> pathlib.Path:
  """Writes a binary little-endian PLY: float32 x y z and uint8 red green blue per vertex."""
  xyz = np.asarray(xyz, np.float32)
  if xyz.ndim != 2 or xyz.shape[1] != 3:
    raise ValueError(f"xyz: expected [P,3], found shape {xyz.shape}")
  rgb = np.full(xyz.shape, 200, np.uint8) if rgb is None else np.asarray(rgb, np.uint8)
  if rgb.shape != xyz.shape:
    raise ValueError(f"rgb: expected shape {xyz.shape}, found {rgb.shape}")
  vertices = np.empty(xyz.shape[0], _PLY_DTYPE)
  vertices["x"], vertices["y"], vertices["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
  vertices["red"], vertices["green"], vertices["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
  header = ("ply\nformat binary_little_endian 1.0\ncomment drivemvs_jax\n"
            f"element vertex {xyz.shape[0]}\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
            "end_header\n")
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  with open(path, "wb") as f:
    f.write(header.encode("ascii"))
    f.write(vertices.tobytes())
  return path


def read_ply(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
  """Reads a PLY written by `write_ply`: (xyz `[P,3]` float32, rgb `[P,3]` uint8)."""
  data = pathlib.Path(path).read_bytes()
  end = data.find(b"end_header\n")
  if not data.startswith(b"ply\n") or end < 0:
    raise ValueError(f"{path}: not a PLY file")
  header = data[:end].decode("ascii").splitlines()
  if "format binary_little_endian 1.0" not in header:
    raise ValueError(f"{path}: expected binary_little_endian PLY")
  count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
  body = np.frombuffer(data[end + len(b"end_header\n"):], _PLY_DTYPE, count=count)
  xyz = np.stack([body["x"], body["y"], body["z"]], axis=-1)
  rgb = np.stack([body["red"], body["green"], body["blue"]], axis=-1)
  return xyz, rgb


class VoxelCloud:
  """Point clouds of many frames fused on a world-aligned voxel grid, one frame at a time.

  A point p falls in voxel `floor(p / voxel)` (per axis: the cube [i v, (i + 1) v)); every
  occupied voxel becomes one point, the mean position and the mean colour of the points in
  it, whichever frames they came from. The grid is fixed to the world frame, so the same
  surface seen from two frames lands in the same voxels instead of doubling. Memory grows
  with the occupied voxels (per voxel: key, sums, count), not with the points added; a frame
  costs a sort of its own points and a binary search into the occupied voxels.

  The voxel indices are kept as one int64 per voxel, 21 bits per axis relative to the first
  point's voxel, so the points may span 2^20 voxels (210 km at 0.2 m) either way from it.
  """

  _BITS = 21
  _HALF = 1 << (_BITS - 1)

  def __init__(self, voxel: float):
    if not voxel > 0:
      raise ValueError(f"voxel: expected a size > 0 metres, found {voxel}")
    self.voxel = float(voxel)
    self._origin: np.ndarray | None = None        # [3] voxel index of the first point
    self._keys = np.zeros((0,), np.int64)         # [V] packed voxel indices, sorted
    self._sums = np.zeros((0, 6), np.float64)     # [V,6] sums of x y z r g b
    self._counts = np.zeros((0,), np.int64)       # [V] points per voxel

  def __len__(self) -> int:
    return int(self._keys.shape[0])

  @property
  def counts(self) -> np.ndarray:
    """`[V]` int64: how many added points each occupied voxel holds (the order of `points`)."""
    return self._counts.copy()

  def _packed(self, index: np.ndarray) -> np.ndarray:
    """`[P]` int64 of voxel indices `[P,3]`; ordered as the indices lexicographically."""
    if self._origin is None:
      self._origin = index[0].copy()
    rel = index - self._origin + self._HALF
    if rel.min() < 0 or rel.max() >= 1 << self._BITS:
      raise ValueError(f"points span more than {self._HALF} voxels of {self.voxel} m from the "
                       "first point; use a larger voxel")
    return (rel[:, 0] << (2 * self._BITS)) | (rel[:, 1] << self._BITS) | rel[:, 2]

  def add(self, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Adds points xyz `[P,3]` (metres, world frame; float64 for exact voxel indices) with
    colours rgb `[P,3]` uint8."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    rgb = np.asarray(rgb, np.float64).reshape(-1, 3)
    if xyz.shape != rgb.shape:
      raise ValueError(f"rgb: expected shape {xyz.shape}, found {rgb.shape}")
    if not xyz.shape[0]:
      return
    keys, inverse = np.unique(self._packed(np.floor(xyz / self.voxel).astype(np.int64)),
                              return_inverse=True)
    inverse = inverse.reshape(-1)
    values = np.concatenate([xyz, rgb], axis=1)
    sums = np.stack([np.bincount(inverse, values[:, c], keys.size) for c in range(6)], axis=1)
    counts = np.bincount(inverse, minlength=keys.size).astype(np.int64)
    # Voxels already occupied take the sums; the others are inserted where they sort.
    pos = np.searchsorted(self._keys, keys)
    found = np.zeros(keys.size, bool)
    inside = pos < self._keys.size
    found[inside] = self._keys[pos[inside]] == keys[inside]
    self._sums[pos[found]] += sums[found]
    self._counts[pos[found]] += counts[found]
    new = ~found
    self._keys = np.insert(self._keys, pos[new], keys[new])
    self._sums = np.insert(self._sums, pos[new], sums[new], axis=0)
    self._counts = np.insert(self._counts, pos[new], counts[new])

  def points(self) -> tuple[np.ndarray, np.ndarray]:
    """(xyz `[V,3]` float32 voxel means, rgb `[V,3]` uint8 rounded mean colours), one row per
    occupied voxel in lexicographic order of the voxel indices."""
    mean = self._sums / np.maximum(self._counts, 1)[:, None]
    return (mean[:, :3].astype(np.float32),
            np.clip(np.round(mean[:, 3:]), 0, 255).astype(np.uint8))


# ------------------------------------------------------------------------------------------
# Video
# ------------------------------------------------------------------------------------------

H264 = "h264"
MP4V = "mp4v"
H264_HINT = 'pip install -e ".[video]" (imageio-ffmpeg) writes H.264 instead'


def h264_backend():
  """The `imageio_ffmpeg` module (the [video] extra: an ffmpeg with libx264), or None when
  it is not installed."""
  try:
    import imageio_ffmpeg  # pylint: disable=g-import-not-at-top
  except ImportError:
    return None
  return imageio_ffmpeg


class VideoWriter:
  """An mp4 of RGB uint8 frames `[H,W,3]`, all of one size, opened at the first frame.

  H.264 (libx264, yuv420p, CRF 18: plays in browsers and every player) through imageio-ffmpeg
  when it is installed (the [video] extra); its 4:2:0 chroma needs an even size, so a frame of
  odd height or width gets one black row or column at the bottom or right. Otherwise OpenCV's
  MPEG-4 Part 2 (`mp4v`, which many browsers do not play), with one warning saying how to get
  H.264. `codec` is 'h264' or 'mp4v' once a frame is written; None before, or when OpenCV
  cannot write mp4 here (then nothing is written, with a warning).
  """

  def __init__(self, path: PathLike, fps: float):
    self.path = pathlib.Path(path)
    self.fps = float(fps)
    self.codec: str | None = None
    self.frames = 0
    self._h264 = None     # the imageio-ffmpeg frame generator
    self._cv2 = None      # the cv2.VideoWriter
    self._failed = False

  def _open(self, hw: tuple[int, int]) -> None:
    backend = h264_backend()
    self.path.parent.mkdir(parents=True, exist_ok=True)
    if backend is not None:
      height, width = hw[0] + hw[0] % 2, hw[1] + hw[1] % 2
      self._h264 = backend.write_frames(
          str(self.path), (width, height), fps=self.fps, codec="libx264",
          pix_fmt_in="rgb24", pix_fmt_out="yuv420p", quality=None, macro_block_size=1,
          ffmpeg_log_level="error", output_params=["-crf", "18"])
      with warnings.catch_warnings():
        # JAX warns on every fork; subprocess's fork is followed by exec in C (no Python runs
        # in the child), so the deadlock it warns of cannot happen here.
        warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
        self._h264.send(None)  # starts ffmpeg
      self.codec = H264
      return
    _log.warning("%s: imageio-ffmpeg is not installed, writing MPEG-4 Part 2 (mp4v) with "
                 "OpenCV; %s", self.path, H264_HINT)
    writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*MP4V), self.fps,
                             (hw[1], hw[0]))
    if not writer.isOpened():
      _log.warning("%s: cv2.VideoWriter cannot write mp4 here; no video (%s)", self.path,
                   H264_HINT)
      self._failed = True
      return
    self._cv2 = writer
    self.codec = MP4V

  def write(self, rgb: np.ndarray) -> None:
    """Appends one frame (RGB uint8 or float in [0, 1], `[H,W,3]`)."""
    rgb = to_uint8_rgb(rgb)
    if self._failed:
      return
    if self.codec is None:
      self._open(rgb.shape[:2])
      if self._failed:
        return
    if self._h264 is not None:
      pad = ((0, rgb.shape[0] % 2), (0, rgb.shape[1] % 2), (0, 0))
      self._h264.send(np.ascontiguousarray(np.pad(rgb, pad)))
    else:
      self._cv2.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    self.frames += 1

  def close(self) -> None:
    """Finishes the file (waits for ffmpeg)."""
    if self._h264 is not None:
      self._h264.close()
      self._h264 = None
    if self._cv2 is not None:
      self._cv2.release()
      self._cv2 = None

  def __enter__(self) -> "VideoWriter":
    return self

  def __exit__(self, *exc) -> None:
    self.close()


__all__ = [
    "H264", "KITTI_DEPTH_SCALE", "MP4V", "VIS_DEPTH_RANGE", "VIS_ERROR_MAX", "VideoWriter",
    "VoxelCloud", "colourise_depth",
    "colourise_error", "depth_colour_bar", "depth_to_png16", "depth_to_points",
    "depth_to_unit", "grid", "label", "line_plot", "prompt_overlay", "read_depth_png",
    "read_ply", "text_tile", "to_uint8_rgb", "write_depth_png", "write_ply", "write_rgb",
]
