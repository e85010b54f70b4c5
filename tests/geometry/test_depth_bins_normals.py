"""Depth planes, depth/logit transforms and normals from depth."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from safetensors.numpy import load_file

from drivemvs_jax.geometry import depth_bins, filters, normals


def test_linear_ramp_is_torch_linspace():
  # torch.linspace fills the second half from the end: 1 - (D-1-i)*step, so the last value is
  # exactly 1 and the ramp is symmetric in float32.
  for d in (2, 5, 16, 32, 64):
    ramp = depth_bins.linear_ramp(d)
    assert ramp.dtype == np.float32 and ramp[0] == 0.0 and ramp[-1] == 1.0
    np.testing.assert_allclose(ramp, np.linspace(0, 1, d), atol=1e-7)
  with pytest.raises(ValueError, match="num_planes"):
    depth_bins.linear_ramp(1)


def test_planes_match_mvsanywhere_vectors(data_dir):
  vec = load_file(str(data_dir / "cost_volume_public.safetensors"))
  ref = vec["outputs/depth_planes"][:, :, 0, 0]
  planes = depth_bins.log_depth_planes(vec["inputs/min_depth"].reshape(-1),
                                       vec["inputs/max_depth"].reshape(-1), ref.shape[1])
  np.testing.assert_allclose(planes, ref, rtol=1e-6, atol=0)


def test_planes_are_log_uniform_float64():
  planes = np.asarray(depth_bins.log_depth_planes(jnp.array([0.5, 2.0]), jnp.array([80.0, 8.0]), 9))
  for b, (lo, hi) in enumerate([(0.5, 80.0), (2.0, 8.0)]):
    ref = np.exp(np.log(lo) + np.linspace(0, 1, 9) * np.log(hi / lo))
    np.testing.assert_allclose(planes[b], ref, rtol=1e-6)


def test_depth_logit_round_trip_and_clip():
  d_min, d_max = 1.0, 100.0
  depth = jnp.array([0.0, 0.5, 1.0, 3.0, 10.0, 99.0, 100.0, 400.0])
  logit = depth_bins.depth_to_logit(depth, d_min, d_max)
  assert np.isfinite(np.asarray(logit)).all()
  assert float(logit[0]) == 0.0  # invalid stays 0 (the mask says it is invalid)
  eps = 1e-3
  lim = np.log(eps / (1 - eps))
  np.testing.assert_allclose(np.asarray(logit)[[1, 2]], [lim, lim], rtol=1e-5)   # below range -> clipped
  np.testing.assert_allclose(np.asarray(logit)[[6, 7]], [-lim, -lim], rtol=1e-5)  # above range -> clipped
  back = depth_bins.logits_to_depth(logit, d_min, d_max)
  np.testing.assert_allclose(back[3:6], depth[3:6], rtol=1e-5)
  # float64 reference of the normalised value.
  n = (np.log(10.0) - np.log(d_min)) / (np.log(d_max) - np.log(d_min))
  assert float(depth_bins.depth_to_normalized(jnp.array(10.0), d_min, d_max)) == pytest.approx(n, rel=1e-6)
  assert float(depth_bins.normalized_to_depth(jnp.array(n), d_min, d_max)) == pytest.approx(10.0, rel=1e-5)


def test_logit_gradient_is_finite_at_invalid_pixels():
  g = jax.grad(lambda d: depth_bins.depth_to_logit(d, 1.0, 50.0).sum())(jnp.array([0.0, 5.0, 60.0]))
  assert np.isfinite(np.asarray(g)).all()


def test_normals_of_tilted_plane_match_analytic_normal():
  height, width = 40, 56
  K = np.array([[50.0, 0, 28.0], [0, 50.0, 20.0], [0, 0, 1]])
  normal = np.array([0.3, -0.4, -1.0])
  normal /= np.linalg.norm(normal)
  offset = -4.0
  xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
  rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
  depth = offset / (rays @ normal)
  n = np.asarray(normals.normals_from_depth(jnp.asarray(depth, jnp.float32),
                                            jnp.asarray(np.linalg.inv(K), jnp.float32)))
  interior = n[4:-4, 4:-4].reshape(-1, 3)
  cos = np.abs(interior @ normal)
  assert cos.min() > 0.999
  # Orientation of the cross product d/dx x d/dy: +z for a fronto-parallel plane.
  flat = normals.normals_from_depth(jnp.full((10, 12), 3.0), jnp.asarray(np.linalg.inv(K), jnp.float32))
  np.testing.assert_allclose(flat[5, 6], [0, 0, 1], atol=1e-6)


def test_blur_and_sobel_against_numpy():
  rng = np.random.default_rng(0)
  x = rng.normal(size=(7, 9))
  k = filters.gaussian_kernel1d(5, 2.0).astype(np.float64)
  xp = np.pad(x, 2, mode="reflect")
  ref = np.zeros_like(x)
  for i in range(5):
    for j in range(5):
      ref += k[i] * k[j] * xp[i:i + 7, j:j + 9]
  np.testing.assert_allclose(filters.gaussian_blur(jnp.asarray(x, jnp.float32)), ref, atol=1e-5)
  xe = np.pad(x, 1, mode="edge")
  sob = np.array([[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]]) / 8.0
  ref_dx = sum(sob[i, j] * xe[i:i + 7, j:j + 9] for i in range(3) for j in range(3))
  ref_dy = sum(sob.T[i, j] * xe[i:i + 7, j:j + 9] for i in range(3) for j in range(3))
  dx, dy = filters.sobel(jnp.asarray(x, jnp.float32))
  np.testing.assert_allclose(dx, ref_dx, atol=1e-5)
  np.testing.assert_allclose(dy, ref_dy, atol=1e-5)
