"""Trap tests for models/layers.py against float64 numpy references and hand-computed values.

The references below are written independently of the implementation: direct per-pixel loops
over PyTorch's documented formulas in float64.
"""
import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.models import layers
from drivemvs_jax.models import vit

# --------------------------------------------------------------------------------------------
# float64 numpy references of PyTorch's interpolate.
# --------------------------------------------------------------------------------------------


def _np_bicubic_scale(x, scale_hw, a=-0.75, out_hw=None):
  """PyTorch bicubic, align_corners=False, explicit scale: per-output-pixel 4x4 sums."""
  in_h, in_w = x.shape[:2]
  if out_hw is None:
    out_hw = (int(np.floor(in_h * scale_hw[0])), int(np.floor(in_w * scale_hw[1])))

  def kernel(d):
    d = abs(d)
    if d <= 1:
      return (a + 2) * d ** 3 - (a + 3) * d ** 2 + 1
    if d < 2:
      return a * d ** 3 - 5 * a * d ** 2 + 8 * a * d - 4 * a
    return 0.0

  def taps(dst, in_size, scale):
    src = (dst + 0.5) / scale - 0.5
    base = int(np.floor(src))
    t = src - base
    return [(min(max(base + k, 0), in_size - 1), kernel(t - k)) for k in (-1, 0, 1, 2)]

  out = np.zeros(out_hw + x.shape[2:], np.float64)
  for oy in range(out_hw[0]):
    for ox in range(out_hw[1]):
      for iy, wy in taps(oy, in_h, scale_hw[0]):
        for ix, wx in taps(ox, in_w, scale_hw[1]):
          out[oy, ox] += wy * wx * x[iy, ix]
  return out


def _np_bilinear(x, out_hw, align_corners, scale_hw=None):
  """PyTorch bilinear: align_corners=True (size) or False with an explicit scale."""
  in_h, in_w = x.shape[:2]

  def src_of(dst, in_size, out_size, scale):
    if align_corners:
      return dst * (in_size - 1) / (out_size - 1) if out_size > 1 else 0.0
    return max((dst + 0.5) / scale - 0.5, 0.0)

  out = np.zeros(tuple(out_hw) + x.shape[2:], np.float64)
  for oy in range(out_hw[0]):
    sy = src_of(oy, in_h, out_hw[0], None if scale_hw is None else scale_hw[0])
    y0 = min(int(np.floor(sy)), in_h - 1)
    y1, ly = min(y0 + 1, in_h - 1), sy - y0
    for ox in range(out_hw[1]):
      sx = src_of(ox, in_w, out_hw[1], None if scale_hw is None else scale_hw[1])
      x0 = min(int(np.floor(sx)), in_w - 1)
      x1, lx = min(x0 + 1, in_w - 1), sx - x0
      out[oy, ox] = ((1 - ly) * ((1 - lx) * x[y0, x0] + lx * x[y0, x1])
                     + ly * ((1 - lx) * x[y1, x0] + lx * x[y1, x1]))
  return out


def _np_conv(x, w_torch, stride, pad, mode="constant"):
  """PyTorch Conv2d (cross-correlation) on one HWC image with a (O, I, kh, kw) weight."""
  o, i, kh, kw = w_torch.shape
  xp = np.pad(x, ((pad, pad), (pad, pad), (0, 0)), mode=mode)
  oh = (xp.shape[0] - kh) // stride + 1
  ow = (xp.shape[1] - kw) // stride + 1
  out = np.zeros((oh, ow, o))
  for y in range(oh):
    for xx in range(ow):
      patch = xp[y * stride:y * stride + kh, xx * stride:xx * stride + kw]  # kh, kw, I
      out[y, xx] = np.einsum("hwi,oihw->o", patch, w_torch)
  return out


# --------------------------------------------------------------------------------------------
# Bicubic (pos-embed resize).
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("out_hw", [(7, 10), (30, 40), (6, 8), (1, 2), (40, 53)])
def test_bicubic_pos_embed_scale_matches_float64_torch_algorithm(out_hw):
  rng = np.random.default_rng(0)
  grid = rng.normal(size=(37, 37, 3))
  scales = ((out_hw[0] + 0.1) / 37, (out_hw[1] + 0.1) / 37)
  got = np.asarray(layers.resize_bicubic_by_scale(jnp.asarray(grid, jnp.float32), scales))
  want = _np_bicubic_scale(grid, scales)
  assert got.shape == want.shape == out_hw + (3,)
  np.testing.assert_allclose(got, want, atol=2e-5, rtol=0)


def test_bicubic_uses_scale_not_size_ratio():
  # The (n + 0.1)/37 factor moves the sampling positions; a size-based resize differs visibly.
  rng = np.random.default_rng(1)
  grid = rng.normal(size=(37, 37, 2))
  scales = (7.1 / 37, 10.1 / 37)
  got = np.asarray(layers.resize_bicubic_by_scale(jnp.asarray(grid, jnp.float32), scales))
  by_size = _np_bicubic_scale(grid, (7 / 37, 10 / 37), out_hw=(7, 10))
  assert np.abs(got - by_size).max() > 1e-2
  sized = np.asarray(layers.resize_bicubic_to_size(jnp.asarray(grid, jnp.float32), (7, 10)))
  np.testing.assert_allclose(sized, by_size, atol=2e-5)


def test_bicubic_preserves_constants():
  x = jnp.full((37, 37, 1), 2.5, jnp.float32)
  out = layers.resize_bicubic_by_scale(x, (30.1 / 37, 40.1 / 37))
  np.testing.assert_allclose(np.asarray(out), 2.5, atol=1e-5)


# --------------------------------------------------------------------------------------------
# Bilinear.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("in_hw,out_hw", [((3, 4), (7, 9)), ((9, 7), (4, 3)), ((5, 6), (1, 2)),
                                          ((6, 8), (12, 16)), ((4, 4), (1, 1))])
def test_bilinear_align_corners_matches_float64(in_hw, out_hw):
  rng = np.random.default_rng(2)
  x = rng.normal(size=in_hw + (2,))
  got = np.asarray(layers.resize_bilinear_align_corners(jnp.asarray(x, jnp.float32), out_hw))
  np.testing.assert_allclose(got, _np_bilinear(x, out_hw, True), atol=1e-5)


def test_bilinear_align_corners_hand_values():
  row = jnp.asarray([0.0, 1.0, 2.0, 3.0]).reshape(1, 4, 1)
  up = layers.resize_bilinear_align_corners(row, (1, 7))[0, :, 0]
  np.testing.assert_allclose(np.asarray(up), [0, 0.5, 1, 1.5, 2, 2.5, 3], atol=1e-6)
  # out == 1 samples index 0 (not the centre).
  one = layers.resize_bilinear_align_corners(row, (1, 1))
  assert float(one[0, 0, 0]) == 0.0
  # Corners are kept exactly.
  x = jnp.asarray(np.random.default_rng(3).normal(size=(5, 7, 1)), jnp.float32)
  y = layers.resize_bilinear_align_corners(x, (9, 4))
  for (a, b), (c, d) in [((0, 0), (0, 0)), ((0, -1), (0, -1)), ((-1, 0), (-1, 0)),
                         ((-1, -1), (-1, -1))]:
    assert float(y[a, b, 0]) == float(x[c, d, 0])


def test_bilinear_align_corners_by_scale_floor_sizes():
  x = jax.ShapeDtypeStruct((2, 7, 10, 3), jnp.float32)
  shape = lambda s: jax.eval_shape(
      lambda v: layers.resize_bilinear_align_corners_by_scale(v, s), x).shape
  assert shape(0.25) == (2, 1, 2, 3)
  assert shape(0.5) == (2, 3, 5, 3)
  assert shape(2.0) == (2, 14, 20, 3)
  with pytest.raises(ValueError, match="empty"):
    layers.resize_bilinear_align_corners_by_scale(jnp.zeros((1, 3, 3, 1)), 0.25)


@pytest.mark.parametrize("in_hw", [(16, 32), (32, 48), (20, 24)])
def test_bilinear_14_16_scale_matches_float64(in_hw):
  rng = np.random.default_rng(4)
  x = rng.normal(size=in_hw + (3,))
  s = 14 / 16
  got = np.asarray(layers.resize_bilinear_by_scale(jnp.asarray(x, jnp.float32), s))
  out_hw = (int(np.floor(in_hw[0] * s)), int(np.floor(in_hw[1] * s)))
  # PyTorch (and layers) compute the source coordinate in float32; against exact float64
  # coordinates that costs up to ~1e-5 on unit-variance noise at these widths.
  np.testing.assert_allclose(got, _np_bilinear(x, out_hw, False, (s, s)), atol=5e-5)


# --------------------------------------------------------------------------------------------
# Convolutions.
# --------------------------------------------------------------------------------------------


def _apply_conv(module, x_hwc, w_torch, b):
  params = {"kernel": jnp.asarray(np.transpose(w_torch, (2, 3, 1, 0)), jnp.float32)}
  if b is not None:
    params["bias"] = jnp.asarray(b, jnp.float32)
  return np.asarray(module.apply({"params": params}, jnp.asarray(x_hwc[None], jnp.float32)))[0]


def test_pad_modes_hand_values():
  x = jnp.asarray([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]).reshape(2, 3, 1)
  refl = np.asarray(layers.pad_hw(x, 1, "reflect"))[..., 0]
  np.testing.assert_array_equal(refl, [[5, 4, 5, 6, 5], [2, 1, 2, 3, 2], [5, 4, 5, 6, 5],
                                       [2, 1, 2, 3, 2]])
  rep = np.asarray(layers.pad_hw(x, 1, "replicate"))[..., 0]
  np.testing.assert_array_equal(rep, [[1, 1, 2, 3, 3], [1, 1, 2, 3, 3], [4, 4, 5, 6, 6],
                                      [4, 4, 5, 6, 6]])
  # BlurPool's asymmetric reflect pad (left/top 1, right/bottom 2).
  asym = np.asarray(layers.pad_hw(jnp.arange(4.0).reshape(1, 4, 1), ((0, 0), (1, 2)),
                                  "reflect"))[0, :, 0]
  np.testing.assert_array_equal(asym, [1, 0, 1, 2, 3, 2, 1])
  with pytest.raises(ValueError, match="padding mode"):
    layers.pad_hw(x, 1, "circular")


@pytest.mark.parametrize("mode,np_mode", [("zeros", "constant"), ("reflect", "reflect"),
                                          ("replicate", "edge")])
def test_conv_padding_modes_match_numpy(mode, np_mode):
  rng = np.random.default_rng(5)
  x = rng.normal(size=(6, 7, 3))
  w = rng.normal(size=(4, 3, 3, 3))
  b = rng.normal(size=(4,))
  got = _apply_conv(layers.Conv(4, 3, 1, 1, padding_mode=mode), x, w, b)
  np.testing.assert_allclose(got, _np_conv(x, w, 1, 1, np_mode) + b, atol=1e-5)


def test_conv_stride2_symmetric_padding():
  # PyTorch pads (1, 1) for 3x3 s2 p1; Flax 'SAME' would pad (0, 1) on an even size.
  rng = np.random.default_rng(6)
  x = rng.normal(size=(8, 6, 2))
  w = rng.normal(size=(3, 2, 3, 3))
  got = _apply_conv(layers.Conv(3, 3, 2, 1), x, w, np.zeros(3))
  want = _np_conv(x, w, 2, 1)
  assert got.shape == (4, 3, 3)
  np.testing.assert_allclose(got, want, atol=1e-5)
  same = np.asarray(nn.Conv(3, (3, 3), 2, padding="SAME").apply(
      {"params": {"kernel": jnp.asarray(np.transpose(w, (2, 3, 1, 0)), jnp.float32),
                  "bias": jnp.zeros(3)}}, jnp.asarray(x[None], jnp.float32)))[0]
  assert np.abs(same - want).max() > 1e-3


@pytest.mark.parametrize("stride", [2, 4])
def test_conv_transpose_orientation_matches_torch_definition(stride):
  # PyTorch: y[o, s*Y+i, s*X+j] = b[o] + sum_c x[c, Y, X] * W[c, o, i, j] (no flip).
  rng = np.random.default_rng(7)
  cin, cout, h, w = 3, 2, 3, 4
  x = rng.normal(size=(h, w, cin))
  wt = rng.normal(size=(cin, cout, stride, stride))  # torch layout (in, out, kh, kw)
  b = rng.normal(size=(cout,))
  want = np.zeros((h * stride, w * stride, cout))
  for yy in range(h):
    for xx in range(w):
      for i in range(stride):
        for j in range(stride):
          want[stride * yy + i, stride * xx + j] += np.einsum("c,co->o", x[yy, xx], wt[:, :, i, j])
  want += b
  params = {"kernel": jnp.asarray(vit_dpt.conv_transpose_ks_kernel(wt), jnp.float32),
            "bias": jnp.asarray(b, jnp.float32)}
  got = np.asarray(layers.ConvTransposeKS(cout, stride).apply(
      {"params": params}, jnp.asarray(x[None], jnp.float32)))[0]
  np.testing.assert_allclose(got, want, atol=1e-5)
  # A spatially flipped kernel (the other convention) gives a different answer.
  flipped = dict(params, kernel=params["kernel"][::-1, ::-1])
  got_f = np.asarray(layers.ConvTransposeKS(cout, stride).apply(
      {"params": flipped}, jnp.asarray(x[None], jnp.float32)))[0]
  assert np.abs(got_f - want).max() > 1e-2


def test_basic_block_structure():
  shapes = lambda blk: nn.meta.unbox(jax.eval_shape(blk.init, jax.random.key(0),
                                                    jnp.zeros((1, 8, 8, 3))))["params"]
  p = shapes(layers.BasicBlock(5, stride=2))
  assert set(p) == {"conv1", "conv2", "downsample"}
  assert p["conv1"]["kernel"].shape == (3, 3, 3, 5)
  assert p["downsample"]["kernel"].shape == (3, 3, 3, 5)  # 3x3 stride-2 downsample
  assert shapes(layers.BasicBlock(5))["downsample"]["kernel"].shape == (1, 1, 3, 5)
  assert "downsample" not in shapes(layers.BasicBlock(3))


def test_basic_block_matches_numpy():
  rng = np.random.default_rng(8)
  x = rng.normal(size=(8, 8, 3))
  w = {n: (rng.normal(size=(5, ci, 3, 3)) / 3, rng.normal(size=(5,)) * 0.1)
       for n, ci in (("conv1", 3), ("conv2", 5), ("downsample", 3))}
  params = {n: {"kernel": jnp.asarray(np.transpose(k, (2, 3, 1, 0)), jnp.float32),
                "bias": jnp.asarray(b, jnp.float32)} for n, (k, b) in w.items()}
  got = np.asarray(jax.jit(layers.BasicBlock(5, stride=2).apply)(
      {"params": params}, jnp.asarray(x[None], jnp.float32)))[0]
  # lrelu(conv2(lrelu(conv1(x))) + down(x)), slope 0.2, conv1 and down at stride 2.
  lrelu = lambda v: np.where(v > 0, v, 0.2 * v)
  h = lrelu(_np_conv(x, w["conv1"][0], 2, 1) + w["conv1"][1])
  h = _np_conv(h, w["conv2"][0], 1, 1) + w["conv2"][1]
  d = _np_conv(x, w["downsample"][0], 2, 1) + w["downsample"][1]
  assert got.shape == (4, 4, 5)
  np.testing.assert_allclose(got, lrelu(h + d), atol=1e-4)


def test_logical_axis_names_are_strings():
  for name in (layers.EMBED, layers.MLP, layers.HEADS, layers.QKV, layers.CONV_IN,
               layers.CONV_OUT):
    assert isinstance(name, str)
  spec = nn.get_partition_spec(jax.eval_shape(vit.Block(8, 2).init, jax.random.key(0),
                                              jnp.zeros((1, 3, 8))))["params"]
  assert tuple(spec["mlp"]["fc1"]["kernel"]) == (layers.EMBED, layers.MLP)
  assert tuple(spec["attn"]["qkv"]["kernel"]) == (layers.EMBED, layers.QKV)
  assert tuple(spec["norm1"]["scale"]) == (layers.EMBED,)


def test_logical_axes_are_optional_boxes():
  conv = layers.Conv(4, 3, 1, 1)
  x = jnp.ones((1, 5, 5, 2))
  boxed = conv.init(jax.random.key(0), x)
  spec = nn.get_partition_spec(boxed)["params"]
  assert tuple(spec["kernel"]) == (None, None, layers.CONV_IN, layers.CONV_OUT)
  assert tuple(spec["bias"]) == (layers.CONV_OUT,)
  plain = nn.meta.unbox(boxed)
  assert isinstance(plain["params"]["kernel"], jax.Array)
  np.testing.assert_array_equal(np.asarray(conv.apply(boxed, x)), np.asarray(conv.apply(plain, x)))
  # kernel_axes=None gives plain arrays.
  raw = layers.Conv(4, 3, 1, 1, kernel_axes=None).init(jax.random.key(0), x)
  assert isinstance(raw["params"]["kernel"], jax.Array)


class _WithDeclared(nn.Module):
  """A kernel declared by `layers.declare_param` beside one declared by Flax's `param`."""

  @nn.compact
  def __call__(self, x):
    init = layers.partitioned(nn.initializers.lecun_normal(), (layers.CONV_IN, layers.CONV_OUT))
    declared = layers.declare_param(self, "declared", init, (x.shape[-1], 3), jnp.float32)
    flax_param = self.param("flax_param", init, (x.shape[-1], 3), jnp.float32)
    return x @ declared + x @ flax_param


def test_declare_param_initialises_like_flax_and_reads_what_apply_is_given():
  x = jnp.ones((2, 4))
  boxed = _WithDeclared().init(jax.random.key(3), x)
  params = nn.meta.unbox(boxed)["params"]
  # Init is Flax's `param` (same RNG stream per name, same boxes).
  assert tuple(nn.get_partition_spec(boxed)["params"]["declared"]) == (layers.CONV_IN,
                                                                       layers.CONV_OUT)
  rng = np.random.default_rng(11)
  print("seed=11")
  given = {"declared": rng.normal(size=(4, 3)).astype(np.float32),
           "flax_param": rng.normal(size=(4, 3)).astype(np.float32)}
  expected = np.ones((2, 4)) @ (given["declared"] + given["flax_param"])
  for variables in ({"params": given}, {"params": jax.tree.map(jnp.asarray, given)}):
    got = jax.jit(_WithDeclared().apply)(variables, x)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-6)
  # Boxed variables (as `init` returns them) are unboxed.
  np.testing.assert_array_equal(np.asarray(_WithDeclared().apply(boxed, x)),
                                np.asarray(_WithDeclared().apply({"params": params}, x)))


def test_declare_param_rejects_a_wrong_shape_as_flax_does():
  x = jnp.ones((2, 4))
  params = nn.meta.unbox(_WithDeclared().init(jax.random.key(0), x))["params"]
  for name in ("declared", "flax_param"):
    bad = dict(params, **{name: jnp.zeros((5, 3))})
    expected = rf'"{name}".*shape \(4, 3\).*shape \(5, 3\)'  # Flax's wording, either way
    with pytest.raises(flax.errors.ScopeParamShapeError, match=expected):
      _WithDeclared().apply({"params": bad}, x)


def test_matmul_last_axis_is_the_einsum_it_replaces():
  rng = np.random.default_rng(5)
  print("seed=5")
  for shape in ((7, 5), (2, 3, 11, 5)):
    x = rng.normal(size=shape).astype(np.float32)
    k = rng.normal(size=(5, 6)).astype(np.float32)
    got = np.asarray(jax.jit(layers.matmul_last_axis)(x, k))
    np.testing.assert_allclose(got, x.astype(np.float64) @ k.astype(np.float64), rtol=1e-5,
                               atol=1e-5)
    einsum = jax.jit(lambda a, b: jnp.einsum("...i,io->...o", a, b))(x, k)
    np.testing.assert_array_equal(got, np.asarray(einsum))


def test_mlp_matches_numpy():
  rng = np.random.default_rng(9)
  x = rng.normal(size=(5, 6))
  dims = (6, 8, 4, 2)
  p = {f"dense_{i}": {"kernel": rng.normal(size=(dims[i], dims[i + 1])),
                      "bias": rng.normal(size=(dims[i + 1],))} for i in range(3)}
  h = x
  for i in range(3):
    h = h @ p[f"dense_{i}"]["kernel"] + p[f"dense_{i}"]["bias"]
    if i < 2:
      h = np.where(h > 0, h, 0.01 * h)
  p32 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), p)
  got = np.asarray(layers.MLPStack((8, 4, 2)).apply({"params": p32}, jnp.asarray(x, jnp.float32)))
  np.testing.assert_allclose(got, h, atol=1e-4)


# --------------------------------------------------------------------------------------------
# Short-axis reductions written as chains (the cost volume's and softmax-over-views' sums).
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape,axis", [((5, 7, 16), -1), ((3, 7, 4, 5), 1), ((2, 3), 0),
                                        ((4, 1), -1)])
def test_short_axis_sum_and_max_match_float64(shape, axis):
  seed = 1234 + len(shape)
  print(f"seed {seed}")
  x = np.random.default_rng(seed).normal(size=shape).astype(np.float32)
  got_sum = np.asarray(jax.jit(lambda v: layers.sum_short_axis(v, axis))(x))
  got_max = np.asarray(jax.jit(lambda v: layers.max_short_axis(v, axis))(x))
  want_sum = np.sum(x.astype(np.float64), axis=axis)
  assert got_sum.shape == want_sum.shape
  # A chain of n float32 adds: error below n ulps of the running magnitude.
  bound = shape[axis] * np.finfo(np.float32).eps * np.sum(np.abs(x), axis=axis)
  assert np.all(np.abs(got_sum - want_sum) <= bound + 1e-30)
  np.testing.assert_array_equal(got_max, np.max(x, axis=axis))


def test_short_axis_sum_gradient_is_ones_and_max_gradient_one_hot():
  x = jnp.asarray([[1.0, 3.0, 2.0], [-1.0, -5.0, -0.5]], jnp.float32)
  np.testing.assert_array_equal(jax.grad(lambda v: jnp.sum(layers.sum_short_axis(v)))(x),
                                np.ones((2, 3), np.float32))
  np.testing.assert_array_equal(jax.grad(lambda v: jnp.sum(layers.max_short_axis(v)))(x),
                                [[0, 1, 0], [0, 0, 1]])
