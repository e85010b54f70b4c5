"""The batch: the contract between data, model, training and evaluation (DESIGN.md §3).

| key           | shape                | dtype   | meaning                                            |
|---------------|----------------------|---------|----------------------------------------------------|
| `images`      | `[B, T, V, H, W, 3]` | float32 | RGB in [0, 1]; view 0 reference, 1..N sources       |
| `K`           | `[B, T, V, 3, 3]`    | float32 | intrinsics in pixels of the H x W images            |
| `cam_T_world` | `[B, T, V, 4, 4]`    | float32 | extrinsics (world -> camera), rigid                 |
| `view_valid`  | `[B, T, V]`          | bool    | False for padding views (fewer than N sources)      |
| `prompt`      | `[B, T, V, H, W]`    | float32 | sparse LiDAR depth per view, metres, 0 = invalid    |
| `depth_range` | `[B, 2]`             | float32 | (d_min, d_max) for the clip, 0 < d_min < d_max      |
| `depth`       | `[B, T, H, W]`       | float32 | reference ground truth, metres, 0 = invalid (opt.)  |
| `sky`         | `[B, T, H, W]`       | bool    | sky mask of the reference view (optional)           |

Host-side metadata (scene ids, frame ids, condition tags) travels under `META_KEY` beside the
arrays and never enters jit: `split_meta` separates it.

`validate_batch` checks a batch once on entry and raises `BatchError` naming the key, the
expected and the found shape / dtype / value.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

# Field names.
IMAGES = "images"
K = "K"
CAM_T_WORLD = "cam_T_world"
VIEW_VALID = "view_valid"
PROMPT = "prompt"
DEPTH_RANGE = "depth_range"
DEPTH = "depth"
SKY = "sky"
META_KEY = "meta"

REQUIRED_KEYS = (IMAGES, K, CAM_T_WORLD, VIEW_VALID, PROMPT, DEPTH_RANGE)
OPTIONAL_KEYS = (DEPTH, SKY)

# Axis letters per field (used in error messages and by sharding code: axis 0 is always B).
AXES = {
    IMAGES: ("B", "T", "V", "H", "W", "3"),
    K: ("B", "T", "V", "3", "3"),
    CAM_T_WORLD: ("B", "T", "V", "4", "4"),
    VIEW_VALID: ("B", "T", "V"),
    PROMPT: ("B", "T", "V", "H", "W"),
    DEPTH_RANGE: ("B", "2"),
    DEPTH: ("B", "T", "H", "W"),
    SKY: ("B", "T", "H", "W"),
}
DTYPES = {
    IMAGES: np.float32, K: np.float32, CAM_T_WORLD: np.float32, VIEW_VALID: np.bool_,
    PROMPT: np.float32, DEPTH_RANGE: np.float32, DEPTH: np.float32, SKY: np.bool_,
}

# Tolerances of the value checks.
_RIGID_ATOL = 1e-3  # |R^T R - I| and |det R - 1| for float32 poses
_IMAGE_SLACK = 1e-3  # images may exceed [0, 1] by rounding only


class BatchError(ValueError):
  """A batch violates the contract; the message names the key, the expected and the found."""


def split_meta(batch: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
  """Separates the arrays that go to the device from host-side metadata."""
  arrays = {k: v for k, v in batch.items() if k != META_KEY}
  return arrays, dict(batch.get(META_KEY, {}))


def _where(mask: np.ndarray, axes: tuple[str, ...]) -> str:
  """Human-readable index of the first True entry, e.g. 'b=0,t=1,v=2'."""
  idx = np.argwhere(mask)[0]
  names = [a.lower() for a in axes[:len(idx)]]
  return ",".join(f"{n}={i}" for n, i in zip(names, idx))


def _fail(key: str, expected: str, found: str) -> None:
  raise BatchError(f"batch[{key!r}]: expected {expected}, found {found}")


def _check_shape(key: str, arr: np.ndarray, sizes: dict[str, int]) -> None:
  axes = AXES[key]
  expected = "[" + ",".join(str(sizes.get(a, a)) for a in axes) + "]"
  if arr.ndim != len(axes):
    _fail(key, f"rank {len(axes)} {expected} ({','.join(axes)})",
          f"rank {arr.ndim} shape {list(arr.shape)}")
  for axis, n in zip(axes, arr.shape):
    want = int(axis) if axis.isdigit() else sizes.setdefault(axis, n)
    if n != want:
      _fail(key, f"shape {expected} ({','.join(axes)})", f"shape {list(arr.shape)}")


def validate_batch(batch: Mapping[str, Any], *, require_depth: bool = False) -> dict[str, int]:
  """Checks shapes, dtypes and values of a host-side (numpy) batch.

  Args:
    batch: mapping with the keys of the table above (jax arrays are converted to numpy).
    require_depth: also require ground-truth `depth` (training and evaluation batches).

  Returns:
    The axis sizes found: {"B", "T", "V", "H", "W"}.

  Raises:
    BatchError: naming the key and the expected and found shape, dtype or value, for a missing
      key, wrong rank or size, wrong dtype, non-finite or non-rigid poses, singular or
      non-positive intrinsics, negative or non-finite prompts or depth, images outside [0, 1],
      a bad depth range, or `view_valid` without a valid reference view.
  """
  required = REQUIRED_KEYS + ((DEPTH,) if require_depth else ())
  for key in required:
    if key not in batch:
      _fail(key, "a present key", f"missing (keys: {sorted(k for k in batch)})")

  arrays = {k: np.asarray(batch[k]) for k in AXES if k in batch}
  sizes: dict[str, int] = {}
  for key, arr in arrays.items():
    _check_shape(key, arr, sizes)
    if arr.dtype != DTYPES[key]:
      _fail(key, f"dtype {np.dtype(DTYPES[key]).name}", f"dtype {arr.dtype}")

  for key in (IMAGES, K, CAM_T_WORLD, PROMPT, DEPTH_RANGE, DEPTH):
    if key in arrays:
      bad = ~np.isfinite(arrays[key])
      if bad.any():
        _fail(key, "finite values", f"non-finite value at {_where(bad, AXES[key])}")

  images = arrays[IMAGES]
  lo, hi = float(images.min()), float(images.max())
  if lo < -_IMAGE_SLACK or hi > 1.0 + _IMAGE_SLACK:
    _fail(IMAGES, "RGB values in [0, 1]", f"range [{lo:.4g}, {hi:.4g}]")

  # Intrinsics: positive focal lengths, last row (0, 0, 1), invertible.
  intr = arrays[K].astype(np.float64)
  bad = (intr[..., 0, 0] <= 0) | (intr[..., 1, 1] <= 0)
  if bad.any():
    i = _where(bad, AXES[K])
    _fail(K, "positive focal lengths fx, fy", f"fx={intr[..., 0, 0][bad][0]:.4g}, "
          f"fy={intr[..., 1, 1][bad][0]:.4g} at {i}")
  last = np.abs(intr[..., 2, :] - np.array([0.0, 0.0, 1.0])).max(-1) > 1e-6
  if last.any():
    _fail(K, "last row (0, 0, 1)", f"{intr[..., 2, :][last][0].tolist()} at {_where(last, AXES[K])}")
  lower = np.abs(intr[..., 1, 0]) + np.abs(intr[..., 2, 0]) + np.abs(intr[..., 2, 1])
  det = np.linalg.det(intr)
  bad = (np.abs(det) < 1e-9) | (lower > 1e-6)
  if bad.any():
    _fail(K, "an invertible upper-triangular pinhole matrix",
          f"det={det[bad][0]:.3g} at {_where(bad, AXES[K])}")

  # Poses: rigid rotation, last row (0, 0, 0, 1).
  pose = arrays[CAM_T_WORLD].astype(np.float64)
  rot = pose[..., :3, :3]
  ortho = np.abs(np.swapaxes(rot, -1, -2) @ rot - np.eye(3)).max((-1, -2))
  det = np.linalg.det(rot)
  last = np.abs(pose[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(-1)
  bad = (ortho > _RIGID_ATOL) | (np.abs(det - 1.0) > _RIGID_ATOL) | (last > 1e-6)
  if bad.any():
    i = _where(bad, AXES[CAM_T_WORLD])
    _fail(CAM_T_WORLD, "a rigid transform (R^T R = I, det R = +1, last row 0 0 0 1)",
          f"|R^T R - I|={ortho[bad][0]:.3g}, det R={det[bad][0]:.4g}, "
          f"last-row error={last[bad][0]:.3g} at {i}")

  for key in (PROMPT, DEPTH):
    if key in arrays:
      bad = arrays[key] < 0
      if bad.any():
        _fail(key, "depth >= 0 metres (0 = invalid)",
              f"{arrays[key][bad][0]:.4g} at {_where(bad, AXES[key])}")

  rng = arrays[DEPTH_RANGE]
  bad = (rng[:, 0] <= 0) | (rng[:, 1] <= rng[:, 0])
  if bad.any():
    b = int(np.argwhere(bad)[0, 0])
    _fail(DEPTH_RANGE, "0 < d_min < d_max", f"(d_min, d_max)=({rng[b, 0]:.4g}, {rng[b, 1]:.4g}) at b={b}")

  valid = arrays[VIEW_VALID]
  bad = ~valid[..., 0]
  if bad.any():
    _fail(VIEW_VALID, "the reference view (v=0) valid in every frame",
          f"False at {_where(bad, AXES[VIEW_VALID][:2])}")
  return {a: sizes[a] for a in ("B", "T", "V", "H", "W")}
