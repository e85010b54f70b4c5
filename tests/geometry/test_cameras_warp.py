"""Camera algebra, projection and sampling against float64 numpy references."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from safetensors.numpy import load_file

from drivemvs_jax.geometry import cameras, warp


def random_pose(rng, max_angle=0.5, max_t=2.0):
  axis = rng.normal(size=3)
  axis /= np.linalg.norm(axis)
  angle = rng.uniform(-max_angle, max_angle)
  k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
  rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
  pose = np.eye(4)
  pose[:3, :3] = rot
  pose[:3, 3] = rng.uniform(-max_t, max_t, size=3)
  return pose


def rel_err(a, b):
  a = np.asarray(a, np.float64)
  b = np.asarray(b, np.float64)
  return np.abs(a - b).max() / max(np.abs(b).max(), 1e-12)


K64 = np.array([[120.0, 0.0, 80.5], [0.0, 118.0, 60.25], [0.0, 0.0, 1.0]])


def test_pose_algebra_matches_float64():
  rng = np.random.default_rng(0)
  a_T_b = np.stack([random_pose(rng) for _ in range(5)])
  b_T_c = np.stack([random_pose(rng) for _ in range(5)])
  inv = cameras.invert_pose(jnp.asarray(a_T_b, jnp.float32))
  assert rel_err(inv, np.linalg.inv(a_T_b)) < 1e-5
  assert rel_err(cameras.compose(jnp.asarray(a_T_b, jnp.float32), jnp.asarray(b_T_c, jnp.float32)),
                 a_T_b @ b_T_c) < 1e-5
  # relative_pose(a_T_w, b_T_w) maps b-frame points into a.
  a_T_w, b_T_w = a_T_b, b_T_c
  rel = cameras.relative_pose(jnp.asarray(a_T_w, jnp.float32), jnp.asarray(b_T_w, jnp.float32))
  assert rel_err(rel, a_T_w @ np.linalg.inv(b_T_w)) < 1e-5
  # numpy in, numpy out (host-side data code).
  assert isinstance(cameras.invert_pose(a_T_b), np.ndarray)


def test_intrinsics_scale_crop_flip():
  K = K64.astype(np.float32)
  scaled = cameras.scale_intrinsics(K, 0.5, 0.25)
  np.testing.assert_allclose(scaled, [[60, 0, 40.25], [0, 29.5, 15.0625], [0, 0, 1]], rtol=1e-7)
  cropped = cameras.crop_intrinsics(jnp.asarray(K), 10, 20)
  np.testing.assert_allclose(cropped, [[120, 0, 70.5], [0, 118, 40.25], [0, 0, 1]], rtol=1e-7)
  np.testing.assert_allclose(cameras.crop_intrinsics(K, 10, 20), cropped)
  resized = cameras.resize_intrinsics(K, (120, 160), (60, 40))
  np.testing.assert_allclose(resized, cameras.scale_intrinsics(K, 0.25, 0.5))
  flipped = cameras.flip_intrinsics_horizontal(K, 160)
  assert flipped[0, 2] == pytest.approx(160 - 80.5)


def test_project_backproject_identity_and_float64_reference():
  rng = np.random.default_rng(1)
  height, width = 24, 32
  depth = rng.uniform(1.0, 50.0, size=(2, height, width))
  invK = np.linalg.inv(K64)
  pts = warp.backproject(jnp.asarray(depth, jnp.float32), jnp.asarray(invK, jnp.float32)[None])
  # float64 numpy reference of the back-projection at pixel centres.
  xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
  pix = np.stack([xs, ys, np.ones_like(xs)], -1)
  ref = depth[..., None] * (pix @ invK.T)
  assert rel_err(pts, ref) < 1e-5
  uv, z = warp.project(pts, jnp.asarray(K64, jnp.float32))
  np.testing.assert_allclose(uv, np.broadcast_to(pix[..., :2], uv.shape), atol=2e-4)
  np.testing.assert_allclose(z, depth, rtol=1e-5)
  # With a pose: K @ cam_T_points applied to points equals the float64 chain.
  pose = random_pose(rng, max_t=0.5)
  uv2, z2 = warp.project(pts, jnp.asarray(K64, jnp.float32), jnp.asarray(pose, jnp.float32))
  cam = ref @ pose[:3, :3].T + pose[:3, 3]
  proj = cam @ K64.T
  assert rel_err(z2, proj[..., 2] + 1e-8) < 1e-5
  good = proj[..., 2] > 0.5
  np.testing.assert_allclose(np.asarray(uv2)[good], (proj[..., :2] / proj[..., 2:])[good],
                             rtol=1e-5, atol=1e-3)


def test_project_z_guard_keeps_points_on_the_camera_plane_finite():
  uv, z = warp.project(jnp.array([[1.0, 2.0, 0.0], [1.0, 1.0, 1e-9]]), jnp.eye(3))
  assert np.isfinite(np.asarray(uv)).all()
  np.testing.assert_allclose(uv[0], [1.0, 2.0])
  np.testing.assert_allclose(z, [1e-8, 1e-9 + 1e-8], rtol=1e-6)


def test_transform_points_broadcasts_per_pixel():
  rng = np.random.default_rng(2)
  pose = np.stack([random_pose(rng) for _ in range(3)])
  pts = rng.normal(size=(3, 5, 7, 3))
  out = warp.transform_points(jnp.asarray(pose[:, None, None], jnp.float32), jnp.asarray(pts, jnp.float32))
  ref = np.einsum("bij,bhwj->bhwi", pose[:, :3, :3], pts) + pose[:, None, None, :3, 3]
  assert rel_err(out, ref) < 1e-5


def _plane_inverse_depth(K, height, width, normal, offset):
  """Analytic inverse depth of the plane n.X = offset at every pixel centre: 1/z = n.(K^-1 p)/offset."""
  xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
  rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
  return rays @ normal / offset


def test_resizing_image_and_K_together_preserves_3d_points():
  # Inverse depth of a plane is affine in pixel coordinates, so an area-aligned bilinear
  # resize is exact for it; back-projecting with the resized K must land on the same plane.
  normal = np.array([0.1, -0.3, 0.95])
  normal /= np.linalg.norm(normal)
  offset = 6.0
  inv_depth = _plane_inverse_depth(K64, 96, 128, normal, offset).astype(np.float32)
  for out_hw in [(48, 64), (24, 32), (64, 80)]:
    resized, K_new = cameras.crop_and_resize(
        jnp.asarray(inv_depth)[..., None], jnp.asarray(K64, jnp.float32), out_hw)
    depth = 1.0 / np.asarray(resized[..., 0], np.float64)
    pts = np.asarray(warp.backproject(jnp.asarray(depth, jnp.float32), jnp.linalg.inv(K_new)))
    interior = (slice(2, -2), slice(2, -2))  # the resize clamps at the border
    residual = pts[interior] @ normal - offset
    assert np.abs(residual).max() < 1e-3 * offset, out_hw
  # Crop then resize: the same plane.
  resized, K_new = cameras.crop_and_resize(
      jnp.asarray(inv_depth)[..., None], jnp.asarray(K64, jnp.float32), (40, 50),
      crop_box=(8, 16, 100, 80))
  depth = 1.0 / np.asarray(resized[..., 0], np.float64)
  pts = np.asarray(warp.backproject(jnp.asarray(depth, jnp.float32), jnp.linalg.inv(K_new)))
  assert np.abs(pts[2:-2, 2:-2] @ normal - offset).max() < 1e-3 * offset


# ---------------------------------------------------------------------------------------------
# Sampler semantics: PyTorch grid_sample(bilinear, zeros, align_corners=False)
# ---------------------------------------------------------------------------------------------


def torch_grid_sample_reference(feat, uv):
  """float64 transcription of PyTorch's algorithm: normalise, unnormalise, 4 zero-padded taps."""
  height, width = feat.shape[:2]
  gx = 2.0 * uv[..., 0] / width - 1.0
  gy = 2.0 * uv[..., 1] / height - 1.0
  ix = ((gx + 1.0) * width - 1.0) / 2.0
  iy = ((gy + 1.0) * height - 1.0) / 2.0
  x0 = np.floor(ix).astype(int)
  y0 = np.floor(iy).astype(int)
  out = np.zeros(uv.shape[:-1] + feat.shape[2:])
  for dx in (0, 1):
    for dy in (0, 1):
      xi, yi = x0 + dx, y0 + dy
      w = (1 - np.abs(ix - xi)) * (1 - np.abs(iy - yi))
      inside = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
      vals = feat[np.clip(yi, 0, height - 1), np.clip(xi, 0, width - 1)]
      out += (w * inside)[..., None] * vals
  return out


def test_bilinear_sampler_hand_built_cases():
  feat = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])[..., None]  # H=2, W=3
  cases = {
      (0.5, 0.5): 1.0,          # centre of pixel (0, 0)
      (2.5, 1.5): 6.0,          # centre of the last pixel
      (1.0, 0.5): 1.5,          # halfway between pixels 0 and 1 of row 0
      (1.5, 1.0): 3.5,          # halfway between rows at column 1
      (0.0, 0.5): 0.5,          # on the left image edge: half weight from the zero padding
      (3.0, 1.5): 3.0,          # on the right edge: half of 6
      (0.0, 0.0): 0.25,         # corner: a quarter of pixel (0, 0)
      (-0.5, 0.5): 0.0,         # one pixel-centre outside: only padding
      (-3.0, 7.0): 0.0,         # far outside
      (3.25, 2.25): 6.0 * 0.25 * 0.25,  # outside bottom-right corner, still touching pixel (1, 2)
  }
  uv = np.array(list(cases.keys()))
  got = np.asarray(warp.bilinear_sample(jnp.asarray(feat, jnp.float32), jnp.asarray(uv, jnp.float32)))
  np.testing.assert_allclose(got[:, 0], list(cases.values()), atol=1e-6)
  np.testing.assert_allclose(got, torch_grid_sample_reference(feat, uv), atol=1e-6)


def test_bilinear_sampler_random_against_reference():
  rng = np.random.default_rng(3)
  feat = rng.normal(size=(9, 13, 4))
  uv = rng.uniform(-2.0, 16.0, size=(500, 2))
  got = warp.bilinear_sample(jnp.asarray(feat, jnp.float32), jnp.asarray(uv, jnp.float32))
  np.testing.assert_allclose(got, torch_grid_sample_reference(feat, uv), atol=1e-5)
  # vmappable over views.
  feats = rng.normal(size=(2, 9, 13, 4))
  uvs = rng.uniform(-2.0, 16.0, size=(2, 50, 2))
  got = jax.vmap(warp.bilinear_sample)(jnp.asarray(feats, jnp.float32), jnp.asarray(uvs, jnp.float32))
  for v in range(2):
    np.testing.assert_allclose(got[v], torch_grid_sample_reference(feats[v], uvs[v]), atol=1e-5)


def test_nearest_sampler():
  feat = np.arange(6.0).reshape(2, 3, 1)
  uv = np.array([[0.1, 0.1], [0.99, 1.99], [2.999, 1.5], [3.0, 0.5], [-0.01, 0.5], [np.nan, 0.5]])
  vals, inside = warp.nearest_sample(jnp.asarray(feat, jnp.float32), jnp.asarray(uv, jnp.float32))
  np.testing.assert_array_equal(inside, [True, True, True, False, False, False])
  np.testing.assert_allclose(vals[:, 0], [0.0, 3.0, 5.0, 0.0, 0.0, 0.0])


def test_warped_features_match_mvsanywhere_cost_volume_vectors(data_dir):
  """Channels 0..15 of the reference metadata are grid_sample-warped source features."""
  vec = load_file(str(data_dir / "cost_volume_public.safetensors"))
  meta = vec["intermediates/mlp_input"]  # [B, K, D, h, w, 46]
  planes = vec["outputs/depth_planes"][:, :, 0, 0]  # [B, D]
  invK = vec["inputs/cur_invK_matching"][:, :3, :3]
  src_K = vec["inputs/src_K_matching"][:, :, :3, :3]
  src_T_ref = vec["inputs/src_cam_T_cur_cam"]
  src_feats = np.moveaxis(vec["inputs/src_feats"], 2, -1)  # [B, K, h, w, C]
  h, w = src_feats.shape[2:4]
  for b in range(meta.shape[0]):
    for k in range(meta.shape[1]):
      pts = warp.backproject(jnp.asarray(planes[b])[:, None, None] * jnp.ones((1, h, w)),
                             jnp.asarray(invK[b]))
      uv, z = warp.project(pts, jnp.asarray(src_K[b, k]), jnp.asarray(src_T_ref[b, k]))
      warped = warp.bilinear_sample(jnp.asarray(src_feats[b, k]), uv)
      np.testing.assert_allclose(warped, meta[b, k, ..., :16], atol=1e-3, rtol=1e-4)
      np.testing.assert_array_equal(np.asarray(z > 0, np.float32), meta[b, k, ..., 32])


def _render_textured_plane(K, cam_T_world, height, width, normal, offset):
  """Ray-casts the plane n.X = offset (world frame) with a smooth procedural texture."""
  world_T_cam = np.linalg.inv(cam_T_world)
  xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
  rays_cam = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
  rays = rays_cam @ world_T_cam[:3, :3].T
  centre = world_T_cam[:3, 3]
  s = (offset - centre @ normal) / (rays @ normal)
  hit = centre + s[..., None] * rays
  depth = s  # rays_cam has z = 1, so the ray parameter is the z-depth
  tex = (0.5 + 0.2 * np.sin(3.1 * hit[..., 0]) * np.cos(2.3 * hit[..., 1])
         + 0.15 * np.sin(7.0 * hit[..., 0] + 5.0 * hit[..., 1]))
  image = np.stack([tex, 0.5 + 0.3 * np.cos(4.0 * hit[..., 1]), 1.0 - tex], -1)
  return image, depth


def test_warping_with_true_depth_reproduces_reference():
  height, width = 60, 80
  K = np.array([[70.0, 0, 40.0], [0, 70.0, 30.0], [0, 0, 1]])
  normal = np.array([0.0, 0.2, -1.0])
  normal /= np.linalg.norm(normal)
  offset = -5.0  # plane about 5 m in front of the reference camera
  ref_T_world = np.eye(4)
  world_T_src = random_pose(np.random.default_rng(4), max_angle=0.05, max_t=0.1)
  world_T_src[:3, 3] += [0.8, 0.1, 0.3]  # a lateral baseline so that depth errors show
  src_T_world = np.linalg.inv(world_T_src)
  ref_img, ref_depth = _render_textured_plane(K, ref_T_world, height, width, normal, offset)
  src_img, _ = _render_textured_plane(K, src_T_world, height, width, normal, offset)
  src_T_ref = src_T_world @ np.linalg.inv(ref_T_world)
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  warped = np.asarray(warp.warp_image(f32(src_img), f32(ref_depth), f32(K), f32(K), f32(src_T_ref)))
  wrong = np.asarray(warp.warp_image(f32(src_img), f32(ref_depth * 1.2), f32(K), f32(K), f32(src_T_ref)))
  # Compare where the true reprojection lands at least 2 px inside the source image.
  pts = warp.backproject(f32(ref_depth), f32(np.linalg.inv(K)))
  uv, _ = warp.project(pts, f32(K), f32(src_T_ref))
  uv = np.asarray(uv)
  interior = ((uv[..., 0] > 2) & (uv[..., 0] < width - 2) & (uv[..., 1] > 2)
              & (uv[..., 1] < height - 2))
  assert interior.mean() > 0.5
  err_true = np.abs(warped - ref_img)[interior].mean()
  err_wrong = np.abs(wrong - ref_img)[interior].mean()
  assert err_true < 0.01
  assert err_wrong > 8 * err_true
