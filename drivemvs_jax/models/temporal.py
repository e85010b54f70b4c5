"""Temporal layer of the Spatio-Temporal Decoder, with the Geometry-aware Motion Module.

DESIGN §4.7, REFERENCE §15.2. `TemporalLayer` follows Video-Depth-Anything's `TemporalModule`
(one transformer block of two temporal attention blocks and a GEGLU feed-forward, between a
GroupNorm + `proj_in` and a zero-initialised `proj_out`, all inside a residual), preceded by
DriveMVS's Geometry-aware Motion Module (GMM): `x <- x + MLP(gamma([o, d]))`, where `o` and `d`
are each token's camera-ray origin and unit direction in the clip's frame-0 camera frame.

Where the GMM adds its embedding: the paper writes `F^ = F + E_geo` and feeds `F^` to the
temporal layer, so the embedding is added to the decoder features themselves (outside the
temporal residual). Its MLP's last layer is zero-initialised, as is `proj_out`, so at
initialisation the layer is exactly the identity for any number of frames T.

The layer fits the DPT head's hook: the head calls
`temporal_layer(name=f"temporal_{i}")(x, temporal_ctx)` with `x: [B*T,h,w,C]`, frames of one
clip contiguous (frame index fastest inside each clip: row `b*T + t`). Bind the layer's
hyper-parameters with `functools.partial(TemporalLayer, num_heads=...)`; the width C is read
from `x`.

Attention runs along T only: every spatial location of the h x w grid attends over the T
frames independently of every other location (only GroupNorm's statistics span space).
"""

from __future__ import annotations

import math
from typing import Any

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from drivemvs_jax.geometry import cameras
from drivemvs_jax.geometry import warp
from drivemvs_jax.models import layers

Array = jax.Array

# Ray origins are divided by this many metres before the Fourier features (DESIGN §4.7).
ORIGIN_SCALE_M = 10.0
# Octaves of the Fourier features: gamma(v) = [sin(2^k pi v), cos(2^k pi v)], k < 6.
NUM_OCTAVES = 6
# Video-Depth-Anything's sinusoidal frame-position buffer holds this many frames.
TEMPORAL_MAX_LEN = 32


@flax.struct.dataclass
class TemporalContext:
  """What the temporal layers need besides the features (passed opaquely through the DPT head).

  Attributes:
    num_frames: T, frames per clip (static). Features arrive as [B*T,h,w,C].
    image_hw: (H, W) of the input images that `K` describes (static).
    K: [B,T,3,3] float32 intrinsics of the reference views at H x W.
    cam_T_world: [B,T,4,4] float32 extrinsics of the reference views.
  """
  num_frames: int = flax.struct.field(pytree_node=False)
  image_hw: tuple[int, int] = flax.struct.field(pytree_node=False)
  K: Array | None = None
  cam_T_world: Array | None = None


def group_count(channels: int, max_groups: int = 32) -> int:
  """GroupNorm groups for `channels`: gcd(max_groups, channels).

  Equals 32 whenever C is a multiple of 32 (every real DPT width: 96..768, 64, 128), and falls
  back to the largest power of two dividing C for the narrow widths of tests (C=48 -> 16,
  C=24 -> 8), so GroupNorm is always defined.
  """
  return math.gcd(max_groups, channels)


def sinusoidal_frame_embedding(num_frames: int, channels: int) -> np.ndarray:
  """Video-Depth-Anything's absolute frame positions: [T,C] float32 (static, numpy).

  pe[t, 2i] = sin(t * 10000^(-2i/C)), pe[t, 2i+1] = cos(t * 10000^(-2i/C)).
  """
  if channels % 2:
    raise ValueError(f"sinusoidal frame embedding needs an even width, got C={channels}")
  position = np.arange(num_frames, dtype=np.float64)[:, None]
  inv_freq = np.exp(np.arange(0, channels, 2, dtype=np.float64) * (-math.log(10000.0) / channels))
  pe = np.zeros((num_frames, channels), np.float64)
  pe[:, 0::2] = np.sin(position * inv_freq)
  pe[:, 1::2] = np.cos(position * inv_freq)
  return pe.astype(np.float32)


def token_rays(K: Array, cam_T_world: Array, image_hw: tuple[int, int],
               grid_hw: tuple[int, int]) -> tuple[Array, Array]:
  """Per-token camera rays of a clip, in the frame-0 camera frame.

  Token (i, j) of an h x w grid covers the input image's pixels around
  ((j + 0.5) * W / w, (i + 0.5) * H / h); its ray is `d = R_0t K_t^-1 [u, v, 1]` normalised to
  unit length, and its origin the centre of camera t, both expressed in camera 0's frame (so
  the result does not depend on the world frame). The grid is taken to tile the image evenly;
  for the DPT's stride-2 level on an odd token grid (ceil(n/2) cells) this places the cell
  centres up to a quarter cell away from the conv's sampling centres, which is harmless for a
  learned embedding.

  Args:
    K: [B,T,3,3] intrinsics at `image_hw`.
    cam_T_world: [B,T,4,4] extrinsics.
    image_hw: (H, W) that `K` describes.
    grid_hw: (h, w) of the feature grid.

  Returns:
    (origins [B,T,h,w,3] in metres, directions [B,T,h,w,3] unit length), in camera 0's frame.
  """
  h, w = grid_hw
  K_grid = cameras.resize_intrinsics(K, tuple(image_hw), (h, w))
  cam0_T_cam = cameras.relative_pose(cam_T_world[:, :1], cam_T_world)  # [B,T,4,4]
  return warp.pixel_rays(jnp.linalg.inv(K_grid), h, w, frame_T_cam=cam0_T_cam)


def fourier_features(v: Array, num_octaves: int = NUM_OCTAVES) -> Array:
  """gamma(v): [..., F] -> [..., 2*num_octaves*F], laid out [sin (k-major, F-minor), cos (same)]."""
  freqs = (2.0 ** jnp.arange(num_octaves, dtype=v.dtype)) * jnp.pi  # [K]
  angles = (v[..., None, :] * freqs[:, None]).reshape(v.shape[:-1] + (-1,))
  return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def _dense(features: int, name: str, *, use_bias: bool = True, zero: bool = False,
           axes: tuple[str, str] = layers.DENSE_KERNEL_AXES,
           dtype: Any = jnp.float32) -> layers.Dense:
  """A `layers.Dense` with logical axis names, zero-initialised when `zero`."""
  kernel_init = nn.initializers.zeros_init() if zero else nn.initializers.lecun_normal()
  return layers.Dense(features, use_bias=use_bias, kernel_init=kernel_init, kernel_axes=axes,
                      dtype=dtype, name=name)


class GeometryMotionEmbedding(nn.Module):
  """GMM embedding E_geo = MLP(gamma([o/10 m, d])): rays -> [B,T,h,w,C].

  The MLP is Dense(72 -> C), GELU, Dense(C -> C); the last Dense is zero-initialised.
  """
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, origins: Array, directions: Array) -> Array:
    """origins, directions: [B,T,h,w,3] -> [B,T,h,w,C]."""
    rays = jnp.concatenate([origins / ORIGIN_SCALE_M, directions], axis=-1)
    y = fourier_features(rays)
    y = nn.gelu(_dense(self.features, "fc1", dtype=self.dtype)(y), approximate=False)
    return _dense(self.features, "fc2", zero=True, dtype=self.dtype)(y)


class TemporalAttentionBlock(nn.Module):
  """Pre-LN self-attention along T with the frame positions added before q/k/v (VDA).

  x: [B,T,S,C] -> [B,T,S,C] (residual included); S spatial locations attend independently.
  """
  num_heads: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    batch, frames, sites, channels = x.shape
    if frames > TEMPORAL_MAX_LEN:
      raise ValueError(f"TemporalLayer supports at most {TEMPORAL_MAX_LEN} frames, got T={frames}")
    head_dim = channels // self.num_heads
    h = nn.LayerNorm(epsilon=1e-5, dtype=self.dtype, name="norm")(x)
    h = h + jnp.asarray(sinusoidal_frame_embedding(frames, channels), h.dtype)[None, :, None]
    # [B,T,S,C] -> [B*S,T,heads,hd]: every spatial site is its own attention problem.
    h = jnp.swapaxes(h, 1, 2).reshape(batch * sites, frames, channels)

    def project_heads(name):
      q = _dense(channels, name, use_bias=False, axes=(layers.EMBED, layers.HEADS),
                 dtype=self.dtype)(h)
      return q.reshape(batch * sites, frames, self.num_heads, head_dim)

    out = jax.nn.dot_product_attention(
        project_heads("to_q"), project_heads("to_k"), project_heads("to_v"))
    out = _dense(channels, "to_out", axes=(layers.HEADS, layers.EMBED), dtype=self.dtype)(
        out.reshape(batch * sites, frames, channels))
    out = jnp.swapaxes(out.reshape(batch, sites, frames, channels), 1, 2)
    return x + out


class GEGLUFeedForward(nn.Module):
  """VDA's feed-forward: Linear C->8C split into [hidden, gate], hidden*GELU(gate), Linear 4C->C."""
  mult: int = 4
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    channels = x.shape[-1]
    projected = _dense(2 * self.mult * channels, "proj", axes=(layers.EMBED, layers.MLP),
                       dtype=self.dtype)(x)
    hidden, gate = jnp.split(projected, 2, axis=-1)
    return _dense(channels, "out", axes=(layers.MLP, layers.EMBED), dtype=self.dtype)(
        hidden * nn.gelu(gate, approximate=False))


class TemporalLayer(nn.Module):
  """One temporal layer of the STD: GMM, then VDA's TemporalModule. x: [B*T,h,w,C] -> same.

  Attributes:
    num_heads: attention heads (VDA: 8); C must be divisible by it.
    num_attention_blocks: temporal attention blocks before the feed-forward (VDA: 2).
    ff_mult: GEGLU hidden width as a multiple of C (VDA: 4).
    use_motion: add the Geometry-aware Motion Module's ray embedding (needs K and cam_T_world
      in the context); False gives VDA's layer.
    dtype: compute dtype (params stay float32).
  """
  num_heads: int = 8
  num_attention_blocks: int = 2
  ff_mult: int = 4
  use_motion: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: Array, temporal_ctx: TemporalContext) -> Array:
    """x: [B*T,h,w,C] with frames of a clip contiguous; returns [B*T,h,w,C]."""
    frames = temporal_ctx.num_frames
    bt, h, w, channels = x.shape
    if bt % frames:
      raise ValueError(f"TemporalLayer: leading axis {bt} of x is not a multiple of "
                       f"num_frames={frames} (expected [B*T,h,w,C])")
    if channels % self.num_heads:
      raise ValueError(f"TemporalLayer: width C={channels} not divisible by "
                       f"num_heads={self.num_heads}")
    batch = bt // frames

    if self.use_motion:
      if temporal_ctx.K is None or temporal_ctx.cam_T_world is None:
        raise ValueError("TemporalLayer(use_motion=True) needs temporal_ctx.K [B,T,3,3] and "
                         "temporal_ctx.cam_T_world [B,T,4,4]")
      expected = {"K": (batch, frames, 3, 3), "cam_T_world": (batch, frames, 4, 4)}
      for key, shape in expected.items():
        found = getattr(temporal_ctx, key).shape
        if tuple(found) != shape:
          raise ValueError(f"temporal_ctx.{key}: expected shape {shape}, found {tuple(found)}")
      origins, directions = token_rays(temporal_ctx.K.astype(jnp.float32),
                                       temporal_ctx.cam_T_world.astype(jnp.float32),
                                       temporal_ctx.image_hw, (h, w))
      geo = GeometryMotionEmbedding(channels, dtype=self.dtype, name="motion")(origins,
                                                                               directions)
      x = x + geo.reshape(bt, h, w, channels).astype(x.dtype)

    residual = x
    y = nn.GroupNorm(num_groups=group_count(channels), epsilon=1e-6, dtype=self.dtype,
                     name="norm")(x)
    y = _dense(channels, "proj_in", dtype=self.dtype)(y)
    y = y.reshape(batch, frames, h * w, channels)
    for i in range(self.num_attention_blocks):
      y = TemporalAttentionBlock(self.num_heads, dtype=self.dtype, name=f"attention_{i}")(y)
    y = y + GEGLUFeedForward(self.ff_mult, dtype=self.dtype, name="ff")(
        nn.LayerNorm(epsilon=1e-5, dtype=self.dtype, name="ff_norm")(y))
    y = _dense(channels, "proj_out", zero=True, dtype=self.dtype)(y)
    return residual + y.reshape(bt, h, w, channels).astype(residual.dtype)
