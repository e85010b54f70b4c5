"""Source prompts transferred into the reference view (geometry/prompt_transfer.py): a float64
numpy z-buffer on a random scene, occlusion, dropped points, padded views, the identity, and
parity with the release's `transfer_sparse_depth` (vectors README R.7, R.9.4, R.10)."""

import jax
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.geometry import prompt_transfer as pt
from drivemvs_jax.models import cost_volume

H, W = 24, 32
BORDER_PX = 1e-4  # samples this close to a pixel border may legitimately change cell
_transfer_jit = jax.jit(pt.transfer_source_prompts, static_argnames=("min_depth",))


def _rotation(rng, scale):
  a = rng.normal(size=3) * scale
  angle = np.linalg.norm(a)
  k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]) / angle
  return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _scene(seed=0, b=2, n=3):
  """Random sparse source prompts, intrinsics and poses (float64)."""
  rng = np.random.default_rng(seed)
  K = np.zeros((b, n + 1, 3, 3))
  K[..., 0, 0] = rng.uniform(20, 30, (b, n + 1))
  K[..., 1, 1] = rng.uniform(20, 30, (b, n + 1))
  K[..., 0, 2] = rng.uniform(14, 18, (b, n + 1))
  K[..., 1, 2] = rng.uniform(10, 14, (b, n + 1))
  K[..., 2, 2] = 1.0
  ref_T_src = np.tile(np.eye(4), (b, n, 1, 1))
  for i in range(b):
    for j in range(n):
      ref_T_src[i, j, :3, :3] = _rotation(rng, 0.1)
      ref_T_src[i, j, :3, 3] = rng.normal(size=3) * [0.5, 0.2, 1.0]
  ref_T_src[0, 0, 2, 3] = -4.0  # source 0 is 4 m ahead: many of its points fall behind ref
  prompt = np.where(rng.random((b, n, H, W)) < 0.15, rng.uniform(0.5, 12.0, (b, n, H, W)), 0)
  return prompt, K[:, 1:], K[:, 0], ref_T_src


def _reference(prompt, src_K, ref_K, ref_T_src, view_valid=None, min_depth=0.01):
  """Float64 z-buffer; also returns, per view, the cells touched by samples whose continuous
  projection lies within BORDER_PX of a pixel border (where float32 may pick the neighbour)."""
  b, n, h, w = prompt.shape
  per_view = np.full((b, n, h, w), np.inf)
  fragile = np.zeros((b, n, h, w), bool)
  dropped = {"behind": 0, "outside": 0}
  for i in range(b):
    for j in range(n):
      if view_valid is not None and not view_valid[i, j]:
        continue
      v, u = np.nonzero(prompt[i, j] > 0)
      z = prompt[i, j, v, u]
      pix = np.stack([u + 0.5, v + 0.5, np.ones_like(z)])
      p_src = np.linalg.inv(src_K[i, j]) @ pix * z
      p_ref = ref_T_src[i, j, :3, :3] @ p_src + ref_T_src[i, j, :3, 3:]
      q = ref_K[i] @ p_ref
      keep = q[2] > min_depth
      x, y, qz = q[0, keep] / q[2, keep], q[1, keep] / q[2, keep], q[2, keep]
      cu, cv = np.floor(x).astype(int), np.floor(y).astype(int)
      inside = (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)
      dropped["behind"] += int((~keep).sum())
      dropped["outside"] += int((~inside).sum())
      np.minimum.at(per_view[i, j], (cv[inside], cu[inside]), qz[inside])
      near = (np.abs(x - np.round(x)) < BORDER_PX) | (np.abs(y - np.round(y)) < BORDER_PX)
      for xx, yy in zip(x[near], y[near]):
        for du in (-1, 0, 1):
          for dv in (-1, 0, 1):
            uu, vv = int(np.floor(xx)) + du, int(np.floor(yy)) + dv
            if 0 <= uu < w and 0 <= vv < h:
              fragile[i, j, vv, uu] = True
  merged = per_view.min(axis=1)
  zero_inf = lambda x: np.where(np.isfinite(x), x, 0.0)
  return zero_inf(per_view), zero_inf(merged), fragile, dropped


def test_random_scene_matches_float64_zbuffer():
  prompt, src_K, ref_K, ref_T_src = _scene()
  per_view, transfer = map(np.asarray, _transfer_jit(prompt, src_K, ref_K, ref_T_src))
  ref_pv, ref_tr, fragile, dropped = _reference(prompt, src_K, ref_K, ref_T_src)
  # The scene exercises every rule: collisions, points behind the camera, outside the image.
  assert (ref_pv > 0).sum() > 200 and (ref_pv > 0).sum() < (prompt > 0).sum() - sum(
      dropped.values())
  assert dropped["behind"] > 10 and dropped["outside"] > 10
  assert fragile.sum() < 0.01 * fragile.size
  ok = ~fragile
  np.testing.assert_array_equal(per_view[ok] > 0, ref_pv[ok] > 0)
  # Values: float32 rounding of the chain, measured max relative error 2.1e-7.
  np.testing.assert_allclose(per_view[ok], ref_pv[ok], rtol=1e-6, atol=0)
  ok_tr = ~fragile.any(axis=1)
  np.testing.assert_array_equal(transfer[ok_tr] > 0, ref_tr[ok_tr] > 0)
  np.testing.assert_allclose(transfer[ok_tr], ref_tr[ok_tr], rtol=1e-6, atol=0)
  # transfer = min over views of the positive values.
  inf = np.where(per_view > 0, per_view, np.inf).min(axis=1)
  np.testing.assert_array_equal(transfer, np.where(np.isfinite(inf), inf, 0.0))


def test_point_lands_where_the_reference_camera_sees_it():
  """A 3-D point seen at a source pixel centre appears at the reference pixel containing its
  continuous float64 projection, with its reference-camera depth."""
  rng = np.random.default_rng(3)
  _, src_K, ref_K, ref_T_src = _scene(seed=3, b=1, n=1)
  ref_T_src[0, 0, :3, 3] = [0.4, -0.1, 0.3]
  hits = 0
  for _ in range(20):
    u, v, z = rng.integers(0, W), rng.integers(0, H), rng.uniform(3.0, 10.0)
    point_src = np.linalg.inv(src_K[0, 0]) @ np.array([u + 0.5, v + 0.5, 1.0]) * z
    point_ref = ref_T_src[0, 0, :3, :3] @ point_src + ref_T_src[0, 0, :3, 3]
    seen = ref_K[0] @ (point_ref / point_ref[2])  # where the reference camera sees it
    col, row = np.floor(seen[:2]).astype(int)
    prompt = np.zeros((1, 1, H, W))
    prompt[0, 0, v, u] = z
    per_view, transfer = map(np.asarray, _transfer_jit(prompt, src_K, ref_K, ref_T_src))
    if not (0 <= col < W and 0 <= row < H):
      assert not per_view.any() and not transfer.any()
      continue
    assert min(abs(seen[0] - round(seen[0])), abs(seen[1] - round(seen[1]))) > BORDER_PX
    hits += 1
    assert np.count_nonzero(per_view) == 1
    np.testing.assert_allclose(per_view[0, 0, row, col], point_ref[2], rtol=1e-6)
    np.testing.assert_array_equal(transfer[0], per_view[0, 0])
  assert hits >= 10


@pytest.mark.parametrize("same_view", [True, False])
def test_nearer_point_wins(same_view):
  """Sideways baseline 1 m, f = 50 px: a sample at source x-centre xs and depth z lands at
  xs + 50 / z; (10.5, 10 m) and (5.5, 5 m) both land on the centre of column 15."""
  K = np.array([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
  ref_T_src = np.tile(np.eye(4), (1, 2, 1, 1))
  ref_T_src[0, :, 0, 3] = 1.0
  prompt = np.zeros((1, 2, H, W))
  prompt[0, 0, 7, 10] = 10.0
  prompt[0, 0 if same_view else 1, 7, 5] = 5.0
  per_view, transfer = map(np.asarray, _transfer_jit(
      prompt, np.broadcast_to(K, (1, 2, 3, 3)), K[None], ref_T_src))
  expected = np.zeros((H, W))
  expected[7, 15] = 5.0
  np.testing.assert_array_equal(transfer[0], expected)
  if same_view:
    np.testing.assert_array_equal(per_view[0, 0], expected)
    assert not per_view[0, 1].any()
  else:
    assert per_view[0, 0, 7, 15] == 10.0 and per_view[0, 1, 7, 15] == 5.0


def test_points_behind_the_camera_or_outside_the_image_are_dropped():
  K = np.array([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
  ref_T_src = np.eye(4)[None, None].copy()
  ref_T_src[0, 0, 2, 3] = -2.0  # the source is 2 m ahead of the reference
  prompt = np.zeros((1, 1, H, W))
  prompt[0, 0, 12, 16] = 1.5   # 0.5 m behind the reference camera
  prompt[0, 0, 12, 17] = 2.005  # 5 mm in front: below min_depth = 0.01
  prompt[0, 0, 0, 0] = 4.0      # near the corner: lands outside once seen from farther back
  prompt[0, 0, 13, 16] = 6.0    # kept: 4 m in front
  per_view, _ = map(np.asarray, _transfer_jit(prompt, K[None, None], K[None], ref_T_src))
  assert np.count_nonzero(per_view) == 1
  # (16.5, 13.5) at z=6 -> x = 16 + 0.5 * 6/4, y = 12 + 1.5 * 6/4 -> pixel (16, 14).
  assert per_view[0, 0, 14, 16] == pytest.approx(4.0, rel=1e-6)


def test_padded_views_contribute_nothing():
  prompt, src_K, ref_K, ref_T_src = _scene(seed=1)
  view_valid = np.array([[True, False, True], [False, False, False]])
  per_view, transfer = map(np.asarray,
                           _transfer_jit(prompt, src_K, ref_K, ref_T_src, view_valid))
  assert not per_view[~view_valid].any() and not transfer[1].any()
  zeroed = np.where(view_valid[:, :, None, None], prompt, 0.0)
  per_view0, transfer0 = map(np.asarray, _transfer_jit(zeroed, src_K, ref_K, ref_T_src))
  np.testing.assert_array_equal(per_view, per_view0)
  np.testing.assert_array_equal(transfer, transfer0)


def test_invalid_values_are_ignored():
  prompt, src_K, ref_K, ref_T_src = _scene(seed=2, b=1)
  dirty = prompt.copy()
  empty = prompt == 0
  dirty[empty & (np.arange(W) % 3 == 0)] = np.nan
  dirty[empty & (np.arange(W) % 3 == 1)] = -2.0
  a = _transfer_jit(prompt, src_K, ref_K, ref_T_src)
  b = _transfer_jit(dirty, src_K, ref_K, ref_T_src)
  for x, y in zip(a, b):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_identity_pose_gives_back_the_prompt():
  prompt, src_K, _, _ = _scene(seed=4, b=2, n=1)
  prompt = prompt.astype(np.float32)
  per_view, transfer = map(np.asarray, _transfer_jit(
      prompt, src_K, src_K[:, 0], np.tile(np.eye(4), (2, 1, 1, 1))))
  np.testing.assert_array_equal(per_view, prompt)
  np.testing.assert_array_equal(transfer, prompt[:, 0])


def test_bad_shapes_raise():
  prompt, src_K, ref_K, ref_T_src = _scene(b=1)
  with pytest.raises(ValueError, match="ref_T_src"):
    pt.transfer_source_prompts(prompt, src_K, ref_K, ref_T_src[:, :2])
  with pytest.raises(ValueError, match="view_valid"):
    pt.transfer_source_prompts(prompt, src_K, ref_K, ref_T_src, np.ones((1, 2), bool))


@pytest.fixture(scope="module")
def release(data_dir):
  vf = common.load_vector_file(data_dir / "release_prompt_transfer_public.safetensors")
  return vf


def _release_fragile(release):
  """Per-view [B,K,H,W] cells that the R.10 exclusion allows to differ: the cells around each
  sample whose projection lies within 1e-4 px of a pixel border (4 of 9761 samples)."""
  pv = release.outputs["per_view_bk1hw"][:, :, 0]
  b, k, h, w = pv.shape
  q = release.intermediates["samples/proj_xyz"].astype(np.float64)
  views = release.intermediates["samples/view_index"].astype(int)
  x, y = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
  near = (np.abs(x - np.round(x)) < BORDER_PX) | (np.abs(y - np.round(y)) < BORDER_PX)
  assert near.sum() == 4  # README R.10
  fragile = np.zeros((b * k, h, w), bool)
  for view, xx, yy in zip(views[near], x[near], y[near]):
    for du in (-1, 0, 1):
      for dv in (-1, 0, 1):
        uu, vv = int(np.floor(xx)) + du, int(np.floor(yy)) + dv
        if 0 <= uu < w and 0 <= vv < h:
          fragile[view, vv, uu] = True
  return fragile.reshape(b, k, h, w)


@pytest.mark.parametrize("path", ["invK_eager", "invK_jit", "K_jit"])
def test_release_parity(release, path):
  """Exact (max |diff| = 0 measured on all three paths, fragile cells included)."""
  inp, out = release.inputs, release.outputs
  src = inp["src_sparse_prompt_bk1hw"][:, :, 0]
  src_invK = inp["src_invK_s0_bk44"][..., :3, :3]
  ref_K = inp["cur_K_s0_b44"][..., :3, :3]
  T = inp["cur_cam_T_src_cam_bk44"]
  # Our K-based path: the batch carries K; inv(K) in float32 must give the release's invK.
  src_K = np.linalg.inv(src_invK.astype(np.float64)).astype(np.float32)
  if path == "invK_eager":
    per_view, transfer = pt.transfer_source_prompts(src, None, ref_K, T, src_invK=src_invK)
  elif path == "invK_jit":
    per_view, transfer = jax.jit(lambda *a: pt.transfer_source_prompts(
        a[0], None, a[1], a[2], src_invK=a[3]))(src, ref_K, T, src_invK)
  else:
    per_view, transfer = _transfer_jit(src, src_K, ref_K, T)
  per_view, transfer = np.asarray(per_view), np.asarray(transfer)
  fragile = _release_fragile(release)
  ref_pv = out["per_view_bk1hw"][:, :, 0]
  ref_tr = out["transfer_b1hw"][:, 0]
  np.testing.assert_array_equal(per_view[~fragile], ref_pv[~fragile])
  ok = ~fragile.any(axis=1)
  np.testing.assert_array_equal(transfer[ok], ref_tr[ok])
  np.testing.assert_array_equal((transfer > 0)[ok], out["transfer_mask_b1hw"][:, 0][ok] > 0.5)
  assert (ref_pv > 0).sum() == 7522


def test_release_hints_are_min_pooled_transfers(release):
  """The matching-resolution per-view transfer is `min_pool_prompts` of the full one."""
  ref_pv = release.outputs["per_view_bk1hw"][:, :, 0]
  pooled = np.asarray(cost_volume.min_pool_prompts(ref_pv, 4, out_hw=(20, 32)))
  np.testing.assert_array_equal(pooled, release.outputs["hints/src_depth_bk1hw"][:, :, 0])
  np.testing.assert_array_equal(pooled > 0, release.outputs["hints/src_mask_bk1hw"][:, :, 0] > 0)
