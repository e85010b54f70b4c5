"""Matching encoder: parity with MVSAnywhere's PyTorch vectors, converter, numerics traps.

Every `matching_encoder_*.safetensors` in tests/data is checked (the hidden variant uses
other sizes); sizes are read from the file. The output and every intermediate are compared by
`drivemvs_jax.tools.parity` (`parity.TOL`, atol + rtol |ref|).
"""

import functools
import pathlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import mvsanywhere as convert_mvsa
from drivemvs_jax.models import matching_encoder as me
from drivemvs_jax.tools import parity as parity_tool

DATA_DIR = pathlib.Path(__file__).resolve().parents[1] / "data"


def _vector_files():
  return sorted(DATA_DIR.glob("matching_encoder_*.safetensors"))


@functools.lru_cache(maxsize=None)
def _apply_fn(train: bool):
  model = me.MatchingEncoder()
  mutable = ["intermediates", "batch_stats"] if train else ["intermediates"]
  return jax.jit(lambda v, x: model.apply(v, x, train=train, mutable=mutable))


@functools.lru_cache(maxsize=None)
def _converted(path):
  vf = common.load_vector_file(path)
  image = parity_tool.nchw_to_nhwc(vf.inputs["image"])
  template = jax.eval_shape(me.MatchingEncoder().init, jax.random.key(0), image)
  variables, report = convert_mvsa.convert_matching_encoder(vf.params, template=template)
  return vf, image, variables, report


@pytest.fixture(scope="module", params=_vector_files(), ids=lambda p: p.stem)
def parity(request):
  vf, image, variables, report = _converted(request.param)
  features, state = _apply_fn(False)(variables, image)
  inter = {k: v[0] for k, v in state["intermediates"].items()}
  return vf, image, variables, report, np.asarray(features), inter


@pytest.fixture(scope="module")
def checks(parity):
  """The parity tool's rows for the file: `features` and one per intermediate."""
  return parity_tool.matching_encoder_checks(parity[0])


def test_converter_uses_every_tensor(parity):
  _, _, _, report, _, _ = parity
  assert report.unused == [] and report.missing == []


def test_output_features(parity, checks):
  vf, image, _, _, _, _ = parity
  assert vf.outputs["features"].shape[2:] == me.output_hw(*image.shape[1:3])
  parity_tool.assert_checks("features", [c for c in checks if c.name == "features"])


def test_every_intermediate(parity, checks):
  vf = parity[0]
  assert vf.intermediates, "vector file holds no intermediates"
  rows = [c for c in checks if c.name in vf.intermediates]
  assert sorted(c.name for c in rows) == sorted(vf.intermediates)
  parity_tool.assert_checks("intermediates", rows)


@pytest.mark.parametrize("hw", [(64, 96), (50, 70), (47, 61), (45, 66), (33, 35)])
def test_output_size_formula(hw):
  """README: h1 = floor((H-1)/2)+1, then h1-1, then floor((h1-1+3-4)/2)+1."""
  def ref(n):
    h1 = (n - 1) // 2 + 1
    return (h1 - 1 + 3 - 4) // 2 + 1
  x = jax.ShapeDtypeStruct((1,) + hw + (3,), jnp.float32)
  v = jax.eval_shape(me.MatchingEncoder().init, jax.random.key(0), x)
  out = jax.eval_shape(me.MatchingEncoder().apply, v, x)
  assert out.shape == (1, ref(hw[0]), ref(hw[1]), 16)
  assert me.output_hw(*hw) == (ref(hw[0]), ref(hw[1]))


def test_resnet_key_style_converts_the_same_stem(parity):
  """torchvision / antialiased-cnns names map onto the same layers; the head stays as init."""
  vf, image, variables, _, _, _ = parity
  rename = {"net.0.": "conv1.", "net.1.": "bn1.", "net.3.1.": "maxpool.1.",
            "net.4.": "layer1."}
  sd = {}
  for k, v in vf.params.items():
    for old, new in rename.items():
      if k.startswith(old):
        sd[new + k[len(old):]] = v
  sd["layer2.0.conv1.weight"] = np.zeros((128, 64, 3, 3), np.float32)
  sd["fc.weight"] = np.zeros((1000, 512), np.float32)
  sd["bn1.num_batches_tracked"] = np.zeros((), np.int64)
  # A template with values: the head is not in a ResNet checkpoint and keeps these.
  init = jax.tree.map(lambda a: np.full(a.shape, 0.5, np.float32), variables)
  conv, report = convert_mvsa.convert_matching_encoder(sd, template=init, key_style="resnet")
  assert report.unused == []
  assert all("head_conv" in m for m in report.missing) and len(report.missing) == 4
  np.testing.assert_array_equal(conv["params"]["layer1_1"]["conv2"]["kernel"],
                                variables["params"]["layer1_1"]["conv2"]["kernel"])
  np.testing.assert_array_equal(conv["batch_stats"]["bn1"]["var"],
                                variables["batch_stats"]["bn1"]["var"])
  np.testing.assert_array_equal(conv["params"]["head_conv3x3"]["kernel"],
                                init["params"]["head_conv3x3"]["kernel"])


def test_full_checkpoint_prefix(parity):
  vf, image, variables, _, _, _ = parity
  sd = {"matching_model." + k: v for k, v in vf.params.items()}
  sd["cost_volume.mlp.net.0.weight"] = np.zeros((32, 46), np.float32)
  template = jax.eval_shape(me.MatchingEncoder().init, jax.random.key(0), image)
  conv, report = convert_mvsa.convert_matching_encoder(sd, prefix="matching_model.",
                                                       template=template)
  assert report.unused == []  # keys outside the prefix are not this converter's business
  np.testing.assert_array_equal(conv["params"]["head_conv1x1"]["bias"],
                                variables["params"]["head_conv1x1"]["bias"])


def test_bad_blur_filter_is_rejected(parity):
  vf = parity[0]
  sd = dict(vf.params)
  sd["net.3.1.filt"] = np.ones_like(sd["net.3.1.filt"]) / 16.0
  with pytest.raises(ValueError, match="net.3.1.filt"):
    convert_mvsa.convert_matching_encoder(sd)


# ---- numerics traps (REFERENCE §20) ---------------------------------------------------------


def test_blur_pool_reflect_padding_against_numpy():
  rng = np.random.default_rng(0)
  x = rng.normal(size=(1, 7, 9, 2)).astype(np.float32)
  filt = np.outer([1, 3, 3, 1], [1, 3, 3, 1]) / 64.0

  def ref(mode):
    xp = np.pad(x[0].astype(np.float64), ((1, 2), (1, 2), (0, 0)), mode=mode)
    oh, ow = (xp.shape[0] - 4) // 2 + 1, (xp.shape[1] - 4) // 2 + 1
    out = np.zeros((oh, ow, 2))
    for i in range(oh):
      for j in range(ow):
        out[i, j] = np.einsum("hwc,hw->c", xp[2 * i:2 * i + 4, 2 * j:2 * j + 4], filt)
    return out

  got = np.asarray(me.blur_pool(jnp.asarray(x))[0])
  np.testing.assert_allclose(got, ref("reflect"), atol=1e-6)
  # The test can tell reflect from the look-alike modes.
  assert np.abs(got - ref("symmetric")).max() > 1e-2
  assert np.abs(got - ref("edge")).max() > 1e-2


def test_head_uses_replicate_padding(parity):
  """Zero padding of net.8 changes only the border; the parity output must match replicate."""
  _, _, variables, _, _, inter = parity
  x = jax.nn.leaky_relu(inter["head_norm1_out"], 0.2)
  kernel = variables["params"]["head_conv3x3"]["kernel"]
  bias = variables["params"]["head_conv3x3"]["bias"]

  def conv(xp):
    return jax.lax.conv_general_dilated(xp, kernel, (1, 1), "VALID",
                                        dimension_numbers=("NHWC", "HWIO", "NHWC")) + bias

  pad = ((0, 0), (1, 1), (1, 1), (0, 0))
  edge = np.asarray(conv(jnp.pad(x, pad, mode="edge")))
  zeros = np.asarray(conv(jnp.pad(x, pad)))
  np.testing.assert_allclose(inter["head_conv3x3_out"], edge, atol=1e-5)
  assert np.abs(edge - zeros)[:, 1:-1, 1:-1].max() < 1e-5
  assert np.abs(edge - zeros).max() > 1e-2


def test_instance_norm_biased_variance():
  rng = np.random.default_rng(3)
  x = rng.normal(size=(2, 2, 3, 4)).astype(np.float32) * 3 + 1
  x64 = x.astype(np.float64)
  mean = x64.mean(axis=(1, 2), keepdims=True)
  var = x64.var(axis=(1, 2), keepdims=True)  # biased (ddof=0), as InstanceNorm2d
  np.testing.assert_allclose(np.asarray(me.instance_norm(jnp.asarray(x))),
                             (x64 - mean) / np.sqrt(var + 1e-5), atol=1e-5)


def test_batch_norm_eval_vs_train(parity):
  """train=False uses running stats (parity above); train=True uses batch stats and updates
  the running mean with PyTorch's momentum 0.1."""
  vf, image, variables, _, features_eval, inter = parity
  features_train, state = _apply_fn(True)(variables, image)
  assert np.abs(np.asarray(features_train) - features_eval).max() > 1e-3
  batch_mean = np.asarray(inter["conv1_out"], np.float64).mean(axis=(0, 1, 2))
  want = 0.9 * vf.params["net.1.running_mean"] + 0.1 * batch_mean
  np.testing.assert_allclose(np.asarray(state["batch_stats"]["bn1"]["mean"]), want,
                             rtol=1e-4, atol=1e-5)


def test_imagenet_normalize():
  x = jnp.asarray([[0.485, 0.456, 0.406], [1.0, 0.0, 0.5]], jnp.float32)
  y = np.asarray(me.imagenet_normalize(x))
  np.testing.assert_allclose(y[0], 0.0, atol=1e-7)
  np.testing.assert_allclose(y[1], [(1 - 0.485) / 0.229, -0.456 / 0.224, (0.5 - 0.406) / 0.225],
                             rtol=1e-6)
  with pytest.raises(ValueError, match="RGB"):
    me.imagenet_normalize(jnp.zeros((2, 4)))


def test_max_pool_2x2_stride_1_against_numpy():
  rng = np.random.default_rng(3)
  x = rng.normal(size=(2, 5, 7, 3)).astype(np.float32)
  want = np.max(np.stack([x[:, :-1, :-1], x[:, :-1, 1:], x[:, 1:, :-1], x[:, 1:, 1:]]), axis=0)
  got = np.asarray(jax.jit(me.max_pool_2x2_stride_1)(x))
  np.testing.assert_array_equal(got, want)
  np.testing.assert_array_equal(got, np.asarray(nn.max_pool(x, (2, 2), strides=(1, 1))))
  # Without ties each output's gradient goes to its argmax, as a reduce-window max.
  g = np.asarray(jax.grad(lambda v: jnp.sum(me.max_pool_2x2_stride_1(v)))(x))
  g_ref = np.asarray(jax.grad(lambda v: jnp.sum(nn.max_pool(v, (2, 2), strides=(1, 1))))(x))
  np.testing.assert_array_equal(g, g_ref)
