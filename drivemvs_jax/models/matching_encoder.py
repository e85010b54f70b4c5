"""MVSAnywhere's matching encoder: anti-aliased ResNet-18 stem + layer1 and a 16-channel head.

Structure (REFERENCE §2; PyTorch `ResnetMatchingEncoder`, one `nn.Sequential` called `net`):

| PyTorch        | here              | op                                                        |
|----------------|-------------------|-----------------------------------------------------------|
| net.0          | conv1             | 7x7 conv, stride 2, zero pad 3, no bias, 3 -> 64          |
| net.1, net.2   | bn1, ReLU         | BatchNorm (running stats unless `train`)                  |
| net.3.0        | (max_pool)        | 2x2 max-pool, stride 1, no padding (size shrinks by 1)    |
| net.3.1        | (blur_pool)       | reflect pad (1, 2), fixed 4x4 binomial filter, stride 2   |
| net.4.{0,1}    | layer1_{0,1}      | torchvision BasicBlocks 64 -> 64 (ReLU, BN, no bias)      |
| net.5          | head_conv1x1      | 1x1 conv 64 -> 128 with bias                              |
| net.6, net.7   | InstanceNorm, LReLU(0.2)                                                      |
| net.8          | head_conv3x3      | 3x3 conv 128 -> 16 with bias, REPLICATE padding 1         |
| net.9          | InstanceNorm      | no affine, eps 1e-5, biased variance                      |

Output: [N, h, w, 16] with h = floor((floor((H-1)/2)+1 - 2)/2) + 1 (= H/4 when 4 | H), the
same floor as the PyTorch code for any H, W >= 8.

Named intermediates are sown into the `intermediates` collection (free unless the caller
asks for it with `mutable=["intermediates"]`): conv1_out, max_pool_out, blur_pool_out,
layer1_{0,1}_out, head_conv1x1_out, head_norm1_out, head_conv3x3_out.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from drivemvs_jax import conventions
from drivemvs_jax.models import layers

BN_EPS = 1e-5
BN_MOMENTUM = 0.9  # Flax convention; PyTorch momentum 0.1.
INSTANCE_NORM_EPS = 1e-5
HEAD_LEAKY_SLOPE = 0.2


def imagenet_normalize(images: jax.Array) -> jax.Array:
  """images: [..., 3] float32 RGB in [0, 1] -> ImageNet-normalised [..., 3]."""
  if images.shape[-1] != 3:
    raise ValueError(f"imagenet_normalize expects RGB in the last axis, found shape "
                     f"{images.shape}.")
  mean = jnp.asarray(conventions.IMAGENET_MEAN, images.dtype)
  std = jnp.asarray(conventions.IMAGENET_STD, images.dtype)
  return (images - mean) / std


def blur_filter_4x4() -> np.ndarray:
  """The anti-aliasing filter outer([1,3,3,1], [1,3,3,1]) / 64, shape [4, 4] float32."""
  a = np.array([1.0, 3.0, 3.0, 1.0], np.float64)
  return (np.outer(a, a) / np.sum(np.outer(a, a))).astype(np.float32)


def blur_pool(x: jax.Array) -> jax.Array:
  """Anti-aliased stride-2 downsampling (antialiased-cnns BlurPool, filt_size 4).

  x: [N, H, W, C] -> [N, floor((H - 1) / 2) + 1, ..., C]. Reflect padding (1 before, 2
  after) on both spatial axes, then a depthwise 4x4 binomial filter at stride 2.
  """
  c = x.shape[-1]
  x = layers.pad_hw(x, ((1, 2), (1, 2)), "reflect")
  kernel = jnp.broadcast_to(jnp.asarray(blur_filter_4x4(), x.dtype)[:, :, None, None],
                            (4, 4, 1, c))
  return jax.lax.conv_general_dilated(
      x, kernel, window_strides=(2, 2), padding="VALID",
      dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=c)


def max_pool_2x2_stride_1(x: jax.Array) -> jax.Array:
  """2x2 max-pool at stride 1 without padding: [N, H, W, C] -> [N, H-1, W-1, C].

  The maximum of the four shifted views, elementwise: the same values as a reduce-window max,
  and a backward pass of selects instead of XLA's select-and-scatter, which on CPU builds
  index tensors of 4 x int32 per input element (0.9 GB for the 12 views of a 640x480 clip).
  """
  top = jnp.maximum(x[:, :-1, :-1], x[:, :-1, 1:])
  bottom = jnp.maximum(x[:, 1:, :-1], x[:, 1:, 1:])
  return jnp.maximum(top, bottom)


def instance_norm(x: jax.Array, eps: float = INSTANCE_NORM_EPS) -> jax.Array:
  """InstanceNorm2d without affine: per sample and channel over H, W; biased variance.

  x: [N, H, W, C].
  """
  mean = jnp.mean(x, axis=(1, 2), keepdims=True)
  var = jnp.mean(jnp.square(x - mean), axis=(1, 2), keepdims=True)
  return (x - mean) * jax.lax.rsqrt(var + eps)


class BasicBlock(nn.Module):
  """torchvision ResNet BasicBlock at stride 1 with identity shortcut (layer1 of ResNet-18)."""
  features: int = 64

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
    """x: [N, H, W, features] -> same shape."""
    bn = lambda name: nn.BatchNorm(use_running_average=not train, momentum=BN_MOMENTUM,
                                   epsilon=BN_EPS, name=name)
    conv = lambda name: layers.Conv(self.features, 3, 1, 1, use_bias=False, name=name)
    y = nn.relu(bn("bn1")(conv("conv1")(x)))
    y = bn("bn2")(conv("conv2")(y))
    return nn.relu(y + x)


class MatchingEncoder(nn.Module):
  """Anti-aliased ResNet-18 stem + layer1 + 16-channel matching head (MVSAnywhere).

  Attributes:
    feature_dim: output channels (16 in MVSAnywhere).
    stem_dim: channels of the ResNet stem and layer1 (64 for ResNet-18).
    head_dim: width of the 1x1 head conv (128).
  """
  feature_dim: int = 16
  stem_dim: int = 64
  head_dim: int = 128

  @nn.compact
  def __call__(self, images: jax.Array, train: bool = False) -> jax.Array:
    """Matching features.

    Args:
      images: [N, H, W, 3] float32, ImageNet-normalised (see `imagenet_normalize`).
      train: BatchNorm uses batch statistics over the N images (and updates
        `batch_stats`) when True; running statistics when False.

    Returns:
      [N, h, w, feature_dim] float32 at stride 4.
    """
    if images.ndim != 4 or images.shape[-1] != 3:
      raise ValueError(f"MatchingEncoder expects images [N, H, W, 3], found {images.shape}.")
    if min(images.shape[1:3]) < 8:
      raise ValueError(f"MatchingEncoder needs H, W >= 8, found {images.shape[1:3]}.")
    x = layers.Conv(self.stem_dim, 7, 2, 3, use_bias=False, name="conv1")(images)
    self.sow("intermediates", "conv1_out", x)
    x = nn.BatchNorm(use_running_average=not train, momentum=BN_MOMENTUM, epsilon=BN_EPS,
                     name="bn1")(x)
    x = nn.relu(x)
    x = max_pool_2x2_stride_1(x)
    self.sow("intermediates", "max_pool_out", x)
    x = blur_pool(x)
    self.sow("intermediates", "blur_pool_out", x)
    for i in range(2):
      x = BasicBlock(self.stem_dim, name=f"layer1_{i}")(x, train)
      self.sow("intermediates", f"layer1_{i}_out", x)
    x = layers.Conv(self.head_dim, 1, 1, 0, name="head_conv1x1")(x)
    self.sow("intermediates", "head_conv1x1_out", x)
    x = instance_norm(x)
    self.sow("intermediates", "head_norm1_out", x)
    x = nn.leaky_relu(x, HEAD_LEAKY_SLOPE)
    # padding_mode='replicate' as in the PyTorch head (zero padding would shift the border).
    x = layers.Conv(self.feature_dim, 3, 1, 1, padding_mode="replicate",
                    name="head_conv3x3")(x)
    self.sow("intermediates", "head_conv3x3_out", x)
    return instance_norm(x)


def output_hw(h: int, w: int) -> tuple[int, int]:
  """Feature-map size of `MatchingEncoder` for an H x W input (PyTorch's floors)."""
  def one(n: int) -> int:
    n = (n - 1) // 2 + 1  # conv1 7x7/2 pad 3
    n = n - 1  # max-pool 2x2/1
    return (n - 1) // 2 + 1  # reflect pad 3 then 4x4/2
  return one(h), one(w)
