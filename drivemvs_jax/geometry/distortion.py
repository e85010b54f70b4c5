"""Lens distortion removal: images of a distorted camera resampled into its pinhole camera.

The model is OpenCV's (Brown-Conrady, "plumb bob"): coefficients `k1 k2 p1 p2 k3`, as camera
calibrations (KITTI, nuScenes, Waymo, COLMAP's OPENCV model) give them. A clip folder with
`distortion.txt` is read through these functions, so everything downstream sees a pinhole
camera with the same K: the undistorted image keeps K (`newCameraMatrix = K`), and 3-D points
(LiDAR) project into it with K alone.

* Dense images (RGB) are resampled bilinearly with `cv2.initUndistortRectifyMap` maps.
* Dense labels (ground-truth depth, sky masks) are resampled with the nearest source pixel,
  never blended (a blend of two depths is a depth that exists nowhere).
* Sparse depth (prompt images: one return per pixel, most pixels empty) is moved forward: each
  return's pixel centre goes through `cv2.undistortPoints` to its pinhole position and lands in
  the pixel that contains it, the nearest return winning, as a LiDAR point projected with K
  would. An inverse (nearest) remap would duplicate some returns and drop others.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from drivemvs_jax import conventions
from drivemvs_jax.geometry import lidar

NUM_COEFFICIENTS = 5  # k1 k2 p1 p2 k3


def _check(K: np.ndarray, coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  K = np.asarray(K, np.float64)
  coefficients = np.asarray(coefficients, np.float64).reshape(-1)
  if K.shape != (3, 3) or coefficients.shape != (NUM_COEFFICIENTS,):
    raise ValueError(f"distortion: expected K [3,3] and {NUM_COEFFICIENTS} coefficients "
                     f"(k1 k2 p1 p2 k3), found {K.shape} and {coefficients.shape}")
  return K, coefficients


def _opencv_K(K: np.ndarray) -> np.ndarray:
  """K in OpenCV's pixel convention (pixel centres at integers; ours at +0.5)."""
  K = np.array(K, np.float64)
  K[0, 2] -= conventions.PIXEL_CENTER_OFFSET
  K[1, 2] -= conventions.PIXEL_CENTER_OFFSET
  return K


@functools.lru_cache(maxsize=16)
def _maps(K_bytes: bytes, coefficient_bytes: bytes, image_hw: tuple[int, int]
          ) -> tuple[np.ndarray, np.ndarray]:
  K = np.frombuffer(K_bytes, np.float64).reshape(3, 3)
  coefficients = np.frombuffer(coefficient_bytes, np.float64)
  h, w = image_hw
  map_x, map_y = cv2.initUndistortRectifyMap(K, coefficients, None, K, (w, h), cv2.CV_32FC1)
  return map_x, map_y


def undistortion_maps(K: np.ndarray, coefficients: np.ndarray, image_hw: tuple[int, int]
                      ) -> tuple[np.ndarray, np.ndarray]:
  """(map_x, map_y) float32 [H,W]: the distorted-image position of every pinhole pixel
  centre (cached per camera: a clip's frames usually share one)."""
  K, coefficients = _check(K, coefficients)
  return _maps(_opencv_K(K).tobytes(), coefficients.tobytes(),
               (int(image_hw[0]), int(image_hw[1])))


def undistort_image(image: np.ndarray, K: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
  """An image [H,W] or [H,W,C] of the distorted camera as its pinhole camera (same K) sees it,
  bilinear; pixels that see outside the distorted image are 0."""
  map_x, map_y = undistortion_maps(K, coefficients, np.shape(image)[:2])
  return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                   borderValue=0)


def undistort_labels(labels: np.ndarray, K: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
  """Dense labels [H,W] (depth in metres with 0 = invalid, or a mask) resampled with the
  nearest distorted pixel: every output value is one of the input's (0 outside it)."""
  labels = np.asarray(labels)
  map_x, map_y = undistortion_maps(K, coefficients, labels.shape[:2])
  as_uint8 = labels.dtype == bool
  source = labels.astype(np.uint8) if as_uint8 else labels
  out = cv2.remap(source, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=0)
  return out.astype(bool) if as_uint8 else out


def undistort_sparse_depth(depth: np.ndarray, K: np.ndarray, coefficients: np.ndarray
                           ) -> np.ndarray:
  """Sparse depth [H,W] (metres, 0 = no return) of the distorted camera in its pinhole camera:
  each return moved to the pixel its undistorted position falls in, the nearest winning;
  returns that leave the image are dropped. float32 [H,W]."""
  K, coefficients = _check(K, coefficients)
  depth = np.asarray(depth, np.float32)
  h, w = depth.shape
  rows, cols = np.nonzero(depth > 0)
  if rows.size == 0:
    return np.zeros((h, w), np.float32)
  z = depth[rows, cols]
  # Pixel centres in OpenCV's convention (integers) through its K; back to ours (+0.5).
  centres = np.stack([cols, rows], -1).astype(np.float64)[:, None, :]
  cv_K = _opencv_K(K)
  pinhole = (cv2.undistortPoints(centres, cv_K, coefficients, P=cv_K)[:, 0, :]
             + conventions.PIXEL_CENTER_OFFSET)
  u = np.floor(pinhole[:, 0]).astype(np.int64)
  v = np.floor(pinhole[:, 1]).astype(np.int64)
  inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
  return lidar.nearest_return_depth(v[inside], u[inside], z[inside], (h, w))
