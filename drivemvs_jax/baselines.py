"""Prompt-densification baselines and trivial predictors (DESIGN §9), evaluated by the same code.

Every class here follows `drivemvs_jax.evaluate.Predictor`: a `name` and
`predict(arrays) -> {"depth": [B,T,H,W] float32 metres}`, where `arrays` is a numpy batch
(DESIGN §3). They need no network and no weights.

* `densify_nearest`: every pixel takes the value of the nearest valid prompt pixel (Euclidean
  distance between pixel centres, `scipy.ndimage.distance_transform_edt` indices).
* `densify_linear`: piecewise-linear interpolation over a Delaunay triangulation of the valid
  prompt pixels (`scipy.interpolate.LinearNDInterpolator`), in **inverse depth** by default:
  the inverse depth of a plane is an affine function of pixel coordinates, so the
  interpolation is exact on planar surfaces (roads, walls) inside the triangulation. Outside
  the prompts' convex hull the nearest prompt value fills in. Fewer than 3 prompt pixels, or
  collinear ones, fall back to nearest.
* With no prompt at all in a reference view (the blind-view suite) both return the constant
  geometric mean of the clip's depth range, `sqrt(d_min * d_max)`.
* `constant`: that geometric mean everywhere (or a given value); `oracle`: the ground truth
  times a factor, for tests of the evaluation plumbing.

Only the reference view's prompt (`prompt[:, :, 0]`) is used.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import numpy as np
from scipy import interpolate, ndimage
from scipy.spatial import QhullError


def _check_prompt(prompt: np.ndarray) -> np.ndarray:
  prompt = np.asarray(prompt, np.float64)
  if prompt.ndim != 2:
    raise ValueError(f"prompt: expected [H,W], found shape {prompt.shape}")
  return prompt


def _valid(prompt: np.ndarray) -> np.ndarray:
  return np.isfinite(prompt) & (prompt > 0)


def densify_nearest(prompt: np.ndarray, fill: float | None = None) -> np.ndarray | None:
  """Dense `[H,W]` float32: each pixel takes the nearest valid prompt pixel's depth.

  Args:
    prompt: `[H,W]` sparse depth (metres, 0 / non-finite = invalid).
    fill: value when there is no valid prompt pixel; None returns None in that case.
  """
  prompt = _check_prompt(prompt)
  valid = _valid(prompt)
  if not valid.any():
    return None if fill is None else np.full(prompt.shape, fill, np.float32)
  _, (iy, ix) = ndimage.distance_transform_edt(~valid, return_indices=True)
  return prompt[iy, ix].astype(np.float32)


def densify_linear(prompt: np.ndarray, fill: float | None = None, space: str = "inverse"
                   ) -> np.ndarray | None:
  """Dense `[H,W]` float32 by linear interpolation of the valid prompt pixels.

  Args:
    prompt: `[H,W]` sparse depth (metres, 0 / non-finite = invalid).
    fill: value when there is no valid prompt pixel; None returns None in that case.
    space: 'inverse' (interpolate 1/depth: exact on planes) or 'depth'.
  """
  if space not in ("inverse", "depth"):
    raise ValueError(f"space: expected 'inverse' or 'depth', found {space!r}")
  prompt = _check_prompt(prompt)
  valid = _valid(prompt)
  nearest = densify_nearest(prompt, fill)
  if nearest is None or valid.sum() < 3:
    return nearest
  rows, cols = np.nonzero(valid)
  values = prompt[rows, cols]
  values = 1.0 / values if space == "inverse" else values
  points = np.stack([cols + 0.5, rows + 0.5], axis=-1)
  try:
    interp = interpolate.LinearNDInterpolator(points, values)
  except QhullError:  # collinear or degenerate prompt pixels
    return nearest
  height, width = prompt.shape
  gy, gx = np.mgrid[0:height, 0:width]
  # One [H*W, 2] query array: much faster than scipy's broadcast (x, y) grid form.
  query = np.stack([gx.reshape(-1) + 0.5, gy.reshape(-1) + 0.5], axis=-1)
  dense = interp(query).reshape(height, width)
  inside = np.isfinite(dense) & (dense > 0)
  dense = np.where(inside, dense, 1.0)
  dense = 1.0 / dense if space == "inverse" else dense
  return np.where(inside, dense, nearest).astype(np.float32)


def geometric_mean_range(depth_range: np.ndarray) -> np.ndarray:
  """`[B]` sqrt(d_min * d_max) of `depth_range [B,2]`."""
  depth_range = np.asarray(depth_range, np.float64)
  return np.sqrt(depth_range[:, 0] * depth_range[:, 1])


class DensifyPredictor:
  """Densifies the reference view's prompt of every frame (`densify_nearest` / `_linear`)."""

  def __init__(self, method: str = "linear", name: str | None = None, space: str = "inverse"):
    if method not in ("nearest", "linear"):
      raise ValueError(f"densify method: expected 'nearest' or 'linear', found {method!r}")
    self.method = method
    self.space = space
    self.name = name or f"densify_{method}"

  def densify(self, prompt: np.ndarray, fill: float) -> np.ndarray:
    """One `[H,W]` map; `fill` when the prompt is empty."""
    if self.method == "nearest":
      return densify_nearest(prompt, fill)
    return densify_linear(prompt, fill, self.space)

  def predict(self, arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """`{"depth": [B,T,H,W]}` from `arrays["prompt"][:, :, 0]` and `arrays["depth_range"]`."""
    prompt = np.asarray(arrays["prompt"])
    if prompt.ndim != 5:
      raise ValueError(f"{self.name}: batch['prompt'] expected [B,T,V,H,W], found "
                       f"{prompt.shape}")
    fills = geometric_mean_range(arrays["depth_range"])
    b, t = prompt.shape[:2]
    out = np.zeros((b, t) + prompt.shape[3:], np.float32)
    for i in range(b):
      for j in range(t):
        out[i, j] = self.densify(prompt[i, j, 0], float(fills[i]))
    return {"depth": out}


class ConstantPredictor:
  """A constant depth: `value`, or the geometric mean of each clip's depth range."""

  def __init__(self, value: float | None = None, name: str = "constant"):
    self.value = value
    self.name = name

  def predict(self, arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    images = np.asarray(arrays["images"])
    b, t, _, h, w, _ = images.shape
    values = (np.full((b,), self.value, np.float64) if self.value is not None
              else geometric_mean_range(arrays["depth_range"]))
    return {"depth": np.broadcast_to(values[:, None, None, None], (b, t, h, w)).astype(
        np.float32)}


class OraclePredictor:
  """Ground truth x `scale` where GT is valid, `fill` (1 m) elsewhere (tests of the plumbing)."""

  def __init__(self, scale: float = 1.0, fill: float = 1.0, name: str = "oracle"):
    self.scale = float(scale)
    self.fill = float(fill)
    self.name = name

  def predict(self, arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    if "depth" not in arrays:
      raise KeyError(f"{self.name}: the batch has no ground-truth 'depth'")
    gt = np.asarray(arrays["depth"], np.float32)
    return {"depth": np.where(gt > 0, gt * self.scale, self.fill).astype(np.float32)}


BASELINES: dict[str, Callable[[], Any]] = {
    "densify_nearest": lambda: DensifyPredictor("nearest"),
    "densify_linear": lambda: DensifyPredictor("linear"),
    "constant": ConstantPredictor,
    "oracle": OraclePredictor,
}


def make_baseline(name: str):
  """A baseline predictor by name (`BASELINES`); ValueError naming the choices otherwise."""
  if name not in BASELINES:
    raise ValueError(f"baseline {name!r}: expected one of {sorted(BASELINES)}")
  return BASELINES[name]()


__all__ = ["BASELINES", "ConstantPredictor", "DensifyPredictor", "OraclePredictor",
           "densify_linear", "densify_nearest", "geometric_mean_range", "make_baseline"]
