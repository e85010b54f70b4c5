"""Tests for drivemvs_jax.losses against float64 numpy references and hand-computed values.

The numpy references follow MVSAnywhere's semantics literally: invalid GT is NaN and NaN
spreads through every tap of a filter (PyTorch convolutions multiply NaN by zero taps too), so
"finite after filtering" is the reference's mask. The JAX code must reproduce that with masks.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage

from drivemvs_jax import losses
from drivemvs_jax.geometry import filters
from drivemvs_jax.geometry import normals as normals_lib
from drivemvs_jax.metrics import nearest_indices

# ------------------------------------------------------------------------------------------
# float64 numpy references (torch conv semantics: every tap multiplies, NaN * 0 = NaN)
# ------------------------------------------------------------------------------------------

SOBEL_X = np.array([[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]], np.float64) / 8.0
SOBEL_Y = SOBEL_X.T
PASCAL = np.outer([1, 2, 1], [1, 2, 1]).astype(np.float64) / 16.0


def gauss2d(size=5, sigma=2.0):
  x = np.arange(size, dtype=np.float64) - size // 2
  g = np.exp(-x ** 2 / (2 * sigma ** 2))
  g /= g.sum()
  return np.outer(g, g)


def ref_correlate(x, kernel, pad_mode, stride=1):
  """2-D cross-correlation of `[..., H, W]` float64 with padding and stride, every tap used."""
  x = np.asarray(x, np.float64)
  r = kernel.shape[0] // 2
  widths = [(0, 0)] * (x.ndim - 2) + [(r, r), (r, r)]
  if pad_mode == "zeros":
    padded = np.pad(x, widths, mode="constant")
  elif pad_mode == "replicate":
    padded = np.pad(x, widths, mode="edge")
  else:
    padded = np.pad(x, widths, mode=pad_mode)
  h, w = x.shape[-2:]
  oh, ow = (h - 1) // stride + 1, (w - 1) // stride + 1
  out = np.zeros(x.shape[:-2] + (oh, ow))
  for i in range(kernel.shape[0]):
    for j in range(kernel.shape[1]):
      out = out + kernel[i, j] * padded[..., i:i + stride * (oh - 1) + 1:stride,
                                        j:j + stride * (ow - 1) + 1:stride]
  return out


def ref_blur_pool(x):
  return ref_correlate(x, PASCAL, "zeros", stride=2)


def ref_sobel(x):
  return ref_correlate(x, SOBEL_X, "replicate"), ref_correlate(x, SOBEL_Y, "replicate")


def ref_normals(depth, invK):
  """depth [H, W] float64 (NaN allowed), invK [3, 3] -> [H, W, 3] (NaN spreads)."""
  h, w = depth.shape
  smooth = ref_correlate(depth, gauss2d(), "reflect")
  ys, xs = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
  pix = np.stack([xs, ys, np.ones_like(xs)], -1)
  pts = (pix @ invK.T) * smooth[..., None]
  gx = np.stack([ref_sobel(pts[..., c])[0] for c in range(3)], -1)
  gy = np.stack([ref_sobel(pts[..., c])[1] for c in range(3)], -1)
  n = np.cross(gx, gy)
  return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def ref_gradient_loss(pred, gt_nan, num_scales=4):
  """MSGradientLoss with NaN GT; pooled mean over both components of finite GT gradients."""
  total = 0.0
  p, g = np.asarray(pred, np.float64), np.asarray(gt_nan, np.float64)
  for s in range(num_scales):
    if s > 0:
      p, g = ref_blur_pool(p), ref_blur_pool(g)
    gp = np.stack(ref_sobel(1.0 / (p + 1e-6)))
    gg = np.stack(ref_sobel(1.0 / (g + 1e-6)))
    sel = np.isfinite(gg)
    if sel.any():
      total += np.mean(np.abs(gp[sel] - gg[sel]))
  return total


def rand_scene(seed, shape=(2, 3, 16, 20), invalid=0.0):
  """Smooth positive depth maps (so filters have something to do) plus an invalid mask."""
  rng = np.random.default_rng(seed)
  b, t, h, w = shape
  ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
  base = 8.0 + 0.3 * xs + 0.2 * ys + 2.0 * np.sin(xs / 3.0) * np.cos(ys / 4.0)
  gt = base * rng.uniform(0.8, 1.2, size=(b, t, 1, 1)) + rng.normal(0, 0.05, shape)
  mask = rng.uniform(size=shape) >= invalid
  return gt.astype(np.float32), mask


# Jitted once per module: op-by-op dispatch of the filter loops costs more than compiling.
gradient_loss = jax.jit(losses.gradient_loss)
normals_loss = jax.jit(losses.normals_loss)
normals_from_depth = jax.jit(normals_lib.normals_from_depth)
multiscale_log_l1 = jax.jit(losses.multiscale_log_l1, static_argnames=("trim", "weighting"))
masked_quantile = jax.jit(losses.masked_quantile, static_argnames=("q",))
erode_mask = jax.jit(losses.erode_mask, static_argnames=("size", "border"))
blur_pool_mask = jax.jit(losses.blur_pool_mask)
normals_valid_mask = jax.jit(losses.normals_valid_mask)
temporal_gradient_loss = jax.jit(losses.temporal_gradient_loss,
                                 static_argnames=("variant", "threshold"))
sky_loss = jax.jit(losses.sky_loss)


def intrinsics(h, w, f=18.0):
  return np.array([[f, 0, w / 2 + 0.3], [0, f * 1.1, h / 2 - 0.2], [0, 0, 1]], np.float64)


# ------------------------------------------------------------------------------------------
# Filters and masks
# ------------------------------------------------------------------------------------------


def test_ref_correlate_matches_scipy():
  """The numpy reference itself agrees with scipy.ndimage on NaN-free inputs."""
  x = np.random.default_rng(0).normal(size=(9, 12))
  np.testing.assert_allclose(ref_correlate(x, SOBEL_X, "replicate"),
                             scipy.ndimage.correlate(x, SOBEL_X, mode="nearest"), atol=1e-12)
  np.testing.assert_allclose(ref_correlate(x, gauss2d(), "reflect"),
                             scipy.ndimage.correlate(x, gauss2d(), mode="mirror"), atol=1e-12)
  np.testing.assert_allclose(ref_blur_pool(x),
                             scipy.ndimage.correlate(x, PASCAL, mode="constant")[::2, ::2],
                             atol=1e-12)


@pytest.mark.parametrize("hw", [(9, 12), (8, 11)])
def test_blur_pool_matches_reference(hw):
  x = np.random.default_rng(1).uniform(1, 5, size=(2,) + hw)
  out = np.asarray(filters.blur_pool2d(jnp.asarray(x, jnp.float32)))
  ref = ref_blur_pool(x)
  assert out.shape == ref.shape == (2, (hw[0] + 1) // 2, (hw[1] + 1) // 2)
  np.testing.assert_allclose(out, ref, rtol=1e-6)


def test_sobel_and_gaussian_match_reference():
  """The convolution filters match float64 correlations with kornia's borders."""
  mod = filters
  x = np.random.default_rng(2).uniform(1, 5, size=(2, 9, 12))
  gx, gy = jax.jit(mod.sobel)(jnp.asarray(x, jnp.float32))
  rx, ry = ref_sobel(x)
  np.testing.assert_allclose(np.asarray(gx), rx, atol=2e-6)
  np.testing.assert_allclose(np.asarray(gy), ry, atol=2e-6)
  blurred = jax.jit(mod.gaussian_blur)(jnp.asarray(x, jnp.float32))
  np.testing.assert_allclose(np.asarray(blurred), ref_correlate(x, gauss2d(), "reflect"),
                             rtol=1e-6)


def test_mask_erosions_equal_nan_propagation():
  """Each mask rule is exactly where the NaN-filled reference stays finite."""
  rng = np.random.default_rng(3)
  mask = rng.uniform(size=(2, 13, 17)) > 0.08
  x = np.where(mask, 1.0, np.nan)
  jm = jnp.asarray(mask)
  np.testing.assert_array_equal(np.asarray(blur_pool_mask(jm)),
                                np.isfinite(ref_blur_pool(x)))
  np.testing.assert_array_equal(np.asarray(erode_mask(jm, size=3, border="replicate")),
                                np.isfinite(ref_sobel(x)[0]))
  np.testing.assert_array_equal(np.asarray(erode_mask(jm, size=5, border="reflect")),
                                np.isfinite(ref_correlate(x, gauss2d(), "reflect")))
  nan_normals = ref_normals(np.where(mask[0], 5.0, np.nan), np.linalg.inv(intrinsics(13, 17)))
  np.testing.assert_array_equal(np.asarray(normals_valid_mask(jm[0])),
                                np.isfinite(nan_normals).all(-1))


def test_nearest_indices_follow_torch_floor_rule():
  np.testing.assert_array_equal(nearest_indices(3, 7), [0, 0, 0, 1, 1, 2, 2])
  np.testing.assert_array_equal(nearest_indices(2, 4), [0, 0, 1, 1])
  np.testing.assert_array_equal(nearest_indices(5, 2), [0, 2])
  np.testing.assert_array_equal(nearest_indices(4, 4), [0, 1, 2, 3])


# ------------------------------------------------------------------------------------------
# Depth loss
# ------------------------------------------------------------------------------------------


def test_multiscale_log_l1_hand_computed():
  """2x2 GT with one invalid pixel; scale 1 is a 1x1 map nearest-upsampled to 2x2."""
  gt = np.array([[[[1.0, 2.0], [4.0, 0.0]]]], np.float32)
  mask = gt > 0
  s0 = np.log(np.array([[[[2.0, 2.0], [4.0, 9.0]]]], np.float32))
  s1 = np.log(np.array([[[[1.0]]]], np.float32))
  loss, per_scale = multiscale_log_l1([s0, s1], gt, mask)
  # s0 errors: log 2, 0, 0 -> mean log2 / 3; s1 errors: 0, log 2, log 4 -> mean log 2.
  ln2 = np.log(2.0)
  np.testing.assert_allclose(float(per_scale[0]), ln2 / 3, rtol=1e-6)
  np.testing.assert_allclose(float(per_scale[1]), ln2, rtol=1e-6)
  np.testing.assert_allclose(float(loss), ln2 / 3 + ln2 / 2, rtol=1e-6)
  paper, _ = multiscale_log_l1([s0, s1], gt, mask, weighting="paper")
  np.testing.assert_allclose(float(paper), ln2 / 3 + ln2 / 4, rtol=1e-6)


def test_density_trimming_matches_reference():
  """A sparse image (70% invalid) drops errors >= its q80; a dense one keeps all pixels."""
  gt, _ = rand_scene(4, shape=(1, 2, 10, 12))
  rng = np.random.default_rng(5)
  mask = np.ones(gt.shape, bool)
  mask[0, 0] = rng.uniform(size=(10, 12)) > 0.7  # sparse
  mask[0, 1] = rng.uniform(size=(10, 12)) > 0.1  # dense
  log_pred = np.log(gt) + rng.normal(0, 0.3, gt.shape).astype(np.float32)
  gt = gt * mask
  loss, _ = multiscale_log_l1([log_pred], gt, mask)

  err = np.abs(np.log(np.where(mask, gt, 1.0).astype(np.float64)) - log_pred)
  keep = mask.copy()
  for t in range(2):
    sparsity = 1.0 - mask[0, t].mean()
    if sparsity > 0.5:
      q = np.quantile(err[0, t][mask[0, t]], 0.8)  # linear interpolation, as torch.quantile
      keep[0, t] &= err[0, t] < q
  assert keep[0, 0].sum() < mask[0, 0].sum() and keep[0, 1].sum() == mask[0, 1].sum()
  np.testing.assert_allclose(float(loss), err[keep].mean(), rtol=1e-5)
  untrimmed, _ = multiscale_log_l1([log_pred], gt, mask, trim=False)
  np.testing.assert_allclose(float(untrimmed), err[mask].mean(), rtol=1e-5)


def test_masked_quantile_matches_numpy():
  rng = np.random.default_rng(6)
  values = rng.normal(size=(3, 7, 9)).astype(np.float32)
  mask = rng.uniform(size=values.shape) > 0.5
  mask[2] = False
  got = np.asarray(masked_quantile(jnp.asarray(values), jnp.asarray(mask), q=0.8))
  for i in range(2):
    np.testing.assert_allclose(got[i], np.quantile(values[i][mask[i]], 0.8), rtol=1e-6)
  assert got[2] == np.inf


# ------------------------------------------------------------------------------------------
# Gradient and normals losses
# ------------------------------------------------------------------------------------------


def test_gradient_loss_matches_nan_reference():
  gt, mask = rand_scene(7, shape=(2, 1, 24, 28), invalid=0.03)
  pred = gt * np.random.default_rng(8).uniform(0.9, 1.1, gt.shape).astype(np.float32)
  got = float(gradient_loss(pred, gt * mask, mask))
  ref = ref_gradient_loss(pred, np.where(mask, gt, np.nan))
  assert ref > 0
  np.testing.assert_allclose(got, ref, rtol=1e-5)  # measured 8e-8


def test_normals_from_depth_matches_reference_and_tilted_plane():
  h, w = 24, 30
  K = intrinsics(h, w)
  invK = np.linalg.inv(K)
  # Plane n . X = d with a tilted normal (pointing away from the camera, like +z).
  n = np.array([0.3, -0.2, 1.0])
  n /= np.linalg.norm(n)
  plane_d = 10.0
  ys, xs = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
  rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ invK.T
  depth = plane_d / (rays @ n)
  got = np.asarray(normals_from_depth(jnp.asarray(depth, jnp.float32),
                                             jnp.asarray(invK, jnp.float32)))
  np.testing.assert_allclose(got, ref_normals(depth, invK), atol=1e-5)  # measured 2.6e-6
  # Away from the 2 + 1 pixel border the blurred plane is still (almost) the plane.
  inner = got[3:-3, 3:-3]
  cos = inner @ n
  assert np.min(cos) > 1 - 1e-5, np.min(cos)  # measured 1 - 2.3e-7


def test_normals_loss_matches_reference_with_dense_rule():
  h, w = 20, 24
  gt, _ = rand_scene(9, shape=(1, 2, h, w))
  mask = np.ones(gt.shape, bool)
  mask[0, 0, 5:8, 6:9] = False  # dense image with a hole
  mask[0, 1, :, : w * 2 // 3] = False  # sparse image: no normals loss at all
  pred = (gt * np.random.default_rng(10).uniform(0.95, 1.05, gt.shape)).astype(np.float32)
  K = np.broadcast_to(intrinsics(h, w), (1, 2, 3, 3))
  invK = np.linalg.inv(K)
  got = float(normals_loss(pred, gt * mask, mask, invK.astype(np.float32)))
  n_pred = ref_normals(pred[0, 0].astype(np.float64), invK[0, 0])
  n_gt = ref_normals(np.where(mask[0, 0], gt[0, 0], np.nan).astype(np.float64), invK[0, 0])
  sel = np.isfinite(n_gt).all(-1)
  ref = np.mean(0.5 * (1 - np.sum(n_pred * n_gt, -1))[sel])
  assert ref > 0
  np.testing.assert_allclose(got, ref, rtol=1e-4)  # measured 1.2e-5 (float32 1 - cos)


# ------------------------------------------------------------------------------------------
# Temporal and sky
# ------------------------------------------------------------------------------------------


def test_temporal_gradient_loss_hand_computed():
  # One clip, T = 2, 1x3 pixels. GT frame 1 range: 20 - 10 = 10 -> threshold 0.5.
  gt = np.array([[[[10.0, 14.0, 20.0]], [[10.2, 15.0, 20.0]]]], np.float32)
  pred = np.array([[[[11.0, 14.0, 21.0]], [[11.5, 14.0, 20.0]]]], np.float32)
  mask = np.ones(gt.shape, bool)
  # dg = (0.2, 1.0, 0.0): pixel 1 exceeds 0.5 -> dropped. dp = (0.5, 0, -1).
  # default: |0.5 - 0.2| = 0.3, |-1 - 0| = 1 -> 0.65.
  got = float(temporal_gradient_loss(pred, gt, mask))
  np.testing.assert_allclose(got, 0.65, rtol=1e-5)
  # paper (absolute tau = 0.05 m): only pixel 2 (dg = 0) survives; | |-1| - 0 | = 1.
  got = float(temporal_gradient_loss(pred, gt, mask, variant="paper"))
  np.testing.assert_allclose(got, 1.0, rtol=1e-6)
  # paper with tau = 0.5: pixels 0 and 2: | 0.5 - 0.2 | = 0.3 and 1 -> 0.65 (signs don't matter).
  flipped = pred.copy()
  flipped[0, 1, 0, 0] = 10.5  # dp = -0.5 instead of +0.5
  got = float(temporal_gradient_loss(flipped, gt, mask, variant="paper", threshold=0.5))
  np.testing.assert_allclose(got, 0.65, rtol=1e-5)
  got = float(temporal_gradient_loss(flipped, gt, mask, threshold=0.05))
  np.testing.assert_allclose(got, (0.7 + 1.0) / 2, rtol=1e-5)  # signed: |-0.5 - 0.2| = 0.7
  # Invalid pixel in either frame removes the pair.
  mask[0, 0, 0, 2] = False
  got = float(temporal_gradient_loss(pred, gt, mask))
  np.testing.assert_allclose(got, 0.3, rtol=1e-5)
  # T = 1 gives 0.
  assert float(temporal_gradient_loss(pred[:, :1], gt[:, :1], mask[:, :1])) == 0.0


def test_sky_loss_hand_computed():
  logits_s0 = np.array([[[[2.0, -1.0], [0.0, 3.0]]]], np.float32)
  logits_s1 = np.array([[[[1.0]]]], np.float32)
  sky = np.array([[[[True, False], [True, False]]]])
  valid = np.array([[[[True, True], [True, False]]]])

  def bce(x, y):
    return -(y * np.log(1 / (1 + np.exp(-x))) + (1 - y) * np.log(1 - 1 / (1 + np.exp(-x))))

  s0 = np.mean([bce(2.0, 1), bce(-1.0, 0), bce(0.0, 1)])
  s1 = np.mean([bce(1.0, 1), bce(1.0, 0), bce(1.0, 1)])
  loss, per_scale = sky_loss([logits_s0, logits_s1], sky, valid)
  np.testing.assert_allclose([float(p) for p in per_scale], [s0, s1], rtol=1e-5)
  np.testing.assert_allclose(float(loss), s0 + s1 / 2, rtol=1e-5)


# ------------------------------------------------------------------------------------------
# Total loss
# ------------------------------------------------------------------------------------------

B, T, H, W = 2, 3, 16, 20


def make_batch(seed=11, invalid=0.0):
  gt, mask = rand_scene(seed, shape=(B, T, H, W), invalid=invalid)
  K = np.broadcast_to(intrinsics(H, W), (B, T, 2, 3, 3)).astype(np.float32)
  sky = np.zeros(gt.shape, bool)
  sky[..., :2, :] = True
  return {"depth": jnp.asarray(gt * mask), "K": jnp.asarray(K), "sky": jnp.asarray(sky)}


def make_outputs(depth):
  depth = jnp.asarray(depth)
  return {
      "depth": depth,
      "log_depth_scales": [jnp.log(depth), jnp.log(depth[..., ::4, ::4])],
      "sky_logits": [jnp.zeros_like(depth)],
  }


@pytest.fixture(scope="module")
def loss_and_grad():
  """One compilation for every total-loss test: ((loss, terms), d loss / d outputs)."""
  cfg = losses.default_loss_config()
  cfg.sky_weight = 0.1
  return jax.jit(jax.value_and_grad(lambda o, b: losses.total_loss(o, b, cfg), has_aux=True))


def test_total_loss_zero_at_gt_and_positive_otherwise(loss_and_grad):
  batch = make_batch()
  gt = batch["depth"]
  (_, terms), _ = loss_and_grad(make_outputs(gt), batch)
  for name in ("depth_s0", "grad", "normals", "temporal"):
    assert abs(float(terms[name])) < 1e-6, (name, float(terms[name]))
  assert float(terms["depth_s1"]) > 0  # the coarse scale is not equal to the GT
  assert float(terms["valid_px"]) == B * T * H * W
  noisy = gt * jnp.asarray(np.random.default_rng(12).uniform(0.8, 1.2, gt.shape), jnp.float32)
  (loss, terms), _ = loss_and_grad(make_outputs(noisy), batch)
  for name in ("depth_s0", "grad", "normals", "temporal", "sky"):
    assert float(terms[name]) > 1e-4, name
  expected = (terms["depth"] + terms["grad"] + terms["normals"] + terms["temporal"]
              + 0.1 * terms["sky"])
  np.testing.assert_allclose(float(loss), float(expected), rtol=1e-6)
  np.testing.assert_allclose(float(terms["sky"]), np.log(2.0), rtol=1e-5)  # logits 0


def test_total_loss_all_invalid_is_zero_and_finite(loss_and_grad):
  batch = make_batch()
  batch["depth"] = jnp.zeros_like(batch["depth"])
  noisy = make_outputs(jnp.full((B, T, H, W), 7.0, jnp.float32))
  (loss, terms), grads = loss_and_grad(noisy, batch)
  assert all(np.isfinite(float(v)) for v in terms.values())
  assert float(terms["valid_px"]) == 0.0
  for name in ("depth", "grad", "normals", "temporal"):
    assert float(terms[name]) == 0.0, name
  np.testing.assert_allclose(float(loss), 0.1 * float(terms["sky"]), rtol=1e-6)
  assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
  assert float(jnp.sum(jnp.abs(grads["depth"]))) == 0.0


def test_total_loss_gradients_finite_with_holes(loss_and_grad):
  batch = make_batch(seed=13, invalid=0.02)
  outputs = make_outputs(batch["depth"] + 0.3 + jnp.where(batch["depth"] > 0, 0.0, 5.0))
  (loss, _), grads = loss_and_grad(outputs, batch)
  assert np.isfinite(float(loss))
  leaves = jax.tree.leaves(grads)
  assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
  assert float(jnp.sum(jnp.abs(grads["depth"]))) > 0
  assert float(jnp.sum(jnp.abs(grads["log_depth_scales"][1]))) > 0


def test_zero_weighted_terms_are_logged_but_not_differentiated():
  """sky_weight 0 (the default): the sky term is reported, yet neither its value nor its
  gradient reaches the loss: NaN sky logits leave loss and gradients finite, and the sky
  logits get no gradient at all (no backward pass through the sky heads)."""
  cfg = losses.default_loss_config()
  assert cfg.sky_weight == 0.0
  fn = jax.jit(jax.value_and_grad(lambda o, b: losses.total_loss(o, b, cfg), has_aux=True))
  batch = make_batch(seed=14)
  outputs = make_outputs(batch["depth"] * 1.1 + 0.2)
  outputs["sky_logits"] = [jnp.full_like(outputs["depth"], jnp.nan)]
  (loss, terms), grads = fn(outputs, batch)
  assert np.isnan(float(terms["sky"]))          # logged as it is (the NaN guard sees it)
  expected = terms["depth"] + terms["grad"] + terms["normals"] + terms["temporal"]
  np.testing.assert_allclose(float(loss), float(expected), rtol=1e-6)
  assert float(jnp.max(jnp.abs(grads["sky_logits"][0]))) == 0.0
  assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads["log_depth_scales"]))
  cfg.sky_weight = 0.1                          # weighted: the NaN reaches the loss
  (loss, _), _ = jax.jit(jax.value_and_grad(lambda o, b: losses.total_loss(o, b, cfg),
                                            has_aux=True))(outputs, batch)
  assert np.isnan(float(loss))


def test_total_loss_rejects_bad_batch():
  batch = make_batch()
  outputs = make_outputs(batch["depth"] + 1.0)
  with pytest.raises(KeyError, match="'K'"):
    losses.total_loss(outputs, {"depth": batch["depth"]})
  with pytest.raises(ValueError, match=r"batch\['K'\]"):
    losses.total_loss(outputs, {"depth": batch["depth"], "K": batch["K"][:, :, 0]})


def test_prelim_term_supervises_the_pre_refiner_s0_on_the_s0_trimmed_mask():
  """`prelim_log_depth` (a prompt refiner's pre-refiner s0): log-L1 on the mask trimmed by the
  refined s0's errors (the release's mask_b_top20), weighted prelim_weight relative to the
  depth term; absent, the loss is unchanged (and the term logs 0)."""
  cfg = losses.default_loss_config()
  cfg.prelim_weight = 0.37
  fn = jax.jit(jax.value_and_grad(lambda o, b: losses.total_loss(o, b, cfg), has_aux=True))
  batch = make_batch(seed=15, invalid=0.6)  # sparse GT: the top-20 % trimming applies
  rng = np.random.default_rng(16)
  gt = np.asarray(batch["depth"], np.float64)
  refined = gt * rng.uniform(0.7, 1.3, gt.shape) + (gt == 0)
  prelim = np.log(gt * rng.uniform(0.5, 1.5, gt.shape) + (gt == 0))
  outputs = make_outputs(jnp.asarray(refined, jnp.float32))
  (loss_without, terms_without), _ = fn(outputs, batch)
  assert float(terms_without["prelim"]) == 0.0
  outputs["prelim_log_depth"] = jnp.asarray(prelim, jnp.float32)
  (loss, terms), grads = fn(outputs, batch)

  valid = gt > 0
  log_gt = np.log(np.where(valid, gt, 1.0))
  err_s0 = np.abs(log_gt - np.log(refined))
  selected = np.zeros_like(valid)
  for i in np.ndindex(gt.shape[:2]):
    cut = np.quantile(err_s0[i][valid[i]], 0.8)  # every image is sparse here
    selected[i] = valid[i] & (err_s0[i] < cut)
  expected = np.abs(log_gt - prelim)[selected].mean()
  # Measured relative error 1e-7 (float32 sums).
  np.testing.assert_allclose(float(terms["prelim"]), expected, rtol=1e-5)
  # Trimming by the prelim's own errors would give another value: the mask is the s0's.
  err_prelim = np.abs(log_gt - prelim)
  own = np.zeros_like(valid)
  for i in np.ndindex(gt.shape[:2]):
    own[i] = valid[i] & (err_prelim[i] < np.quantile(err_prelim[i][valid[i]], 0.8))
  assert abs(err_prelim[own].mean() - expected) > 1e-2
  np.testing.assert_allclose(float(loss), float(loss_without) + 0.37 * expected, rtol=1e-5)
  # d loss / d prelim = 0.37 sign(prelim - log gt) / |selected| on the selected pixels, else 0.
  want = np.where(selected, 0.37 * np.sign(prelim - log_gt) / selected.sum(), 0.0)
  np.testing.assert_allclose(np.asarray(grads["prelim_log_depth"]), want, rtol=1e-5,
                             atol=1e-9)


# Distinct weights: any swap (alpha <-> beta, grad <-> normals, ...) or a dropped factor changes
# the total by far more than the float32 rounding of the terms.
DISTINCT_WEIGHTS = {"alpha": 0.7, "beta": 1.9, "depth_weight": 1.3, "grad_weight": 0.45,
                    "normals_weight": 2.2, "sky_weight": 0.15, "prelim_weight": 0.6}


def _ref_temporal(pred, gt, valid, threshold=0.05):
  """VDA's signed TGM in float64: |dp - dg| where both frames are valid and |dg| is below
  threshold x (max - min) of frame t+1's valid GT, pooled over the batch."""
  dp, dg = np.diff(pred, axis=1), np.diff(np.where(valid, gt, 0.0), axis=1)
  pair = valid[:, 1:] & valid[:, :-1]
  nxt = np.where(valid, gt, np.nan)[:, 1:]
  g_range = np.nanmax(nxt, axis=(-2, -1)) - np.nanmin(nxt, axis=(-2, -1))
  keep = pair & (np.abs(dg) < threshold * g_range[..., None, None])
  assert keep.sum() > 0
  return np.abs(dp - dg)[keep].mean()


def _ref_terms(pred, log_s1, prelim, sky_logits, batch):
  """Every term of `total_loss` recomputed in float64 numpy from its definition (dense GT with
  a few holes: no image is sparse, so the depth and prelim terms are untrimmed means)."""
  gt = np.asarray(batch["depth"], np.float64)
  valid = gt > 0
  assert np.all(valid.mean(axis=(-2, -1)) > 0.5)  # no density trimming, all normals dense
  log_gt = np.log(np.where(valid, gt, 1.0))
  up = np.repeat(np.repeat(log_s1, H // log_s1.shape[-2], -2), W // log_s1.shape[-1], -1)
  depth = np.abs(log_gt - np.log(pred))[valid].mean() + 0.5 * np.abs(log_gt - up)[valid].mean()
  grad = ref_gradient_loss(pred, np.where(valid, gt, np.nan))
  invK = np.linalg.inv(np.asarray(batch["K"], np.float64)[:, :, 0])
  cos_err = []
  for i in np.ndindex(gt.shape[:2]):
    n_pred = ref_normals(pred[i], invK[i])
    n_gt = ref_normals(np.where(valid[i], gt[i], np.nan), invK[i])
    sel = np.isfinite(n_gt).all(-1)
    cos_err.append((0.5 * (1 - np.sum(n_pred * n_gt, -1)))[sel])
  normals = np.concatenate(cos_err).mean()
  temporal = _ref_temporal(np.log(pred), log_gt, valid)
  target = np.asarray(batch["sky"], np.float64)
  x = sky_logits
  sky = np.mean(np.maximum(x, 0) - x * target + np.log1p(np.exp(-np.abs(x))))
  prelim_term = np.abs(log_gt - prelim)[valid].mean()
  return {"depth": depth, "grad": grad, "normals": normals, "temporal": temporal, "sky": sky,
          "prelim": prelim_term}


def _distinct_weight_case(seed):
  batch = make_batch(seed=seed)
  scene, mask = rand_scene(seed, shape=(B, T, H, W), invalid=0.03)
  rng = np.random.default_rng(seed + 1)
  # Slowly changing frames (the TGM keeps |d log gt| < 0.05 x the frame's log range, ~0.045):
  # 1 % drift per frame plus per-pixel jitter, so some pixels are kept and some are not.
  drift = (1.0 + 0.01 * np.arange(T))[None, :, None, None]
  gt = scene[:, :1] * drift * np.exp(rng.normal(0, 0.03, scene.shape)) * mask
  batch["depth"] = jnp.asarray(gt, jnp.float32)
  gt = np.asarray(batch["depth"], np.float64)
  # Positive predictions everywhere (also on GT holes); float32, then float64 for the reference.
  pred = (np.where(gt > 0, gt, 9.0) * rng.uniform(0.85, 1.15, gt.shape)).astype(np.float32)
  log_s1 = np.log(pred[..., ::4, ::4] * rng.uniform(0.9, 1.1, (B, T, H // 4, W // 4))
                  ).astype(np.float32)
  prelim = (np.log(np.where(gt > 0, gt, 9.0)) + rng.normal(0, 0.2, gt.shape)).astype(np.float32)
  sky_logits = rng.normal(0, 2.0, gt.shape).astype(np.float32)
  outputs = {"depth": jnp.asarray(pred),
             "log_depth_scales": [jnp.log(jnp.asarray(pred)), jnp.asarray(log_s1)],
             "sky_logits": [jnp.asarray(sky_logits)],
             "prelim_log_depth": jnp.asarray(prelim)}
  ref = _ref_terms(pred.astype(np.float64), log_s1.astype(np.float64),
                   prelim.astype(np.float64), sky_logits.astype(np.float64), batch)
  return batch, outputs, ref


def test_total_loss_weights_every_term_by_its_own_weight():
  """alpha (dw depth + gw grad + nw normals) + beta temporal + sky_weight sky
  + alpha dw prelim_weight prelim, with every weight different and every term recomputed
  independently in float64 (numpy references of this module, not the JAX term functions)."""
  seed = 31
  print(f"seed {seed}")
  cfg = losses.default_loss_config()
  cfg.update(DISTINCT_WEIGHTS)
  batch, outputs, ref = _distinct_weight_case(seed)
  loss, terms = jax.jit(lambda o, b: losses.total_loss(o, b, cfg))(outputs, batch)
  # The terms themselves (float32 against float64; measured <= 8e-7 relative).
  for name, value in ref.items():
    assert value > 1e-3, name
    np.testing.assert_allclose(float(terms[name]), value, rtol=1e-4, err_msg=name)
  w = DISTINCT_WEIGHTS
  spatial = (w["depth_weight"] * ref["depth"] + w["grad_weight"] * ref["grad"]
             + w["normals_weight"] * ref["normals"]
             + w["depth_weight"] * w["prelim_weight"] * ref["prelim"])
  want = w["alpha"] * spatial + w["beta"] * ref["temporal"] + w["sky_weight"] * ref["sky"]
  np.testing.assert_allclose(float(loss), want, rtol=1e-5)
  np.testing.assert_allclose(float(terms["loss"]), want, rtol=1e-5)
  # The wiring mistakes this test exists for move the total far outside that tolerance.
  wrong = {
      "alpha<->beta": w["beta"] * spatial + w["alpha"] * ref["temporal"]
                      + w["sky_weight"] * ref["sky"],
      "no alpha": spatial + w["beta"] * ref["temporal"] + w["sky_weight"] * ref["sky"],
      "grad<->normals": want + w["alpha"] * (w["grad_weight"] - w["normals_weight"])
                        * (ref["normals"] - ref["grad"]),
      "prelim without depth_weight": want - w["alpha"] * (w["depth_weight"] - 1)
                                     * w["prelim_weight"] * ref["prelim"],
      "no sky_weight": want + (1 - w["sky_weight"]) * ref["sky"],
  }
  for what, value in wrong.items():
    assert abs(value - want) > 1e-3 * want, what


def test_default_temporal_term_is_the_tgm_of_log_depth():
  """`total_loss` with the default config: the temporal term is `temporal_gradient_loss` on
  log depth (prediction everywhere, GT on its valid pixels) with the relative 0.05 threshold,
  and equals an independent float64 TGM of log depth; metres or inverse depth differ."""
  seed = 32
  print(f"seed {seed}")
  cfg = losses.default_loss_config()
  assert cfg.temporal_space == "log_depth" and cfg.temporal_variant == "default"
  batch, outputs, ref = _distinct_weight_case(seed)
  _, terms = jax.jit(losses.total_loss)(outputs, batch)
  got = float(terms["temporal"])
  gt = np.asarray(batch["depth"])
  valid = gt > 0
  pred = np.asarray(outputs["depth"])
  direct = float(temporal_gradient_loss(np.log(pred), np.log(np.where(valid, gt, 1.0)), valid))
  np.testing.assert_allclose(got, direct, rtol=1e-6)
  np.testing.assert_allclose(got, ref["temporal"], rtol=1e-4)  # measured 2e-7
  metres = float(temporal_gradient_loss(pred, gt, valid))
  inverse = float(temporal_gradient_loss(1.0 / pred, np.where(valid, 1.0 / np.where(valid, gt, 1),
                                                              0.0), valid))
  for other in (metres, inverse):
    assert abs(other - got) > 0.1 * got, (got, metres, inverse)
