"""Tests of the STD temporal layer and the Geometry-aware Motion Module (models/temporal.py)."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.models import dpt
from drivemvs_jax.models import temporal

B, H_IMG, W_IMG = 2, 48, 64
GRID = (3, 4)
C = 32
HEADS = 4
# Cheap-to-compile PRNG for parameter init (threefry init programs compile several times slower).
INIT_KEY = jax.random.key(0, impl="unsafe_rbg")


def _rotation(rng: np.random.Generator, max_angle: float = 0.3) -> np.ndarray:
  axis = rng.normal(size=3)
  axis /= np.linalg.norm(axis)
  angle = rng.uniform(-max_angle, max_angle)
  skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
  return np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew


def _clip(frames: int, seed: int = 0):
  """Random intrinsics at H_IMG x W_IMG and driving-like extrinsics, float64 numpy."""
  rng = np.random.default_rng(seed)
  K = np.zeros((B, frames, 3, 3))
  K[..., 0, 0] = rng.uniform(40, 60, (B, frames))
  K[..., 1, 1] = rng.uniform(40, 60, (B, frames))
  K[..., 0, 2] = rng.uniform(28, 36, (B, frames))
  K[..., 1, 2] = rng.uniform(20, 28, (B, frames))
  K[..., 2, 2] = 1.0
  cam_T_world = np.tile(np.eye(4), (B, frames, 1, 1))
  for b in range(B):
    for t in range(frames):
      cam_T_world[b, t, :3, :3] = _rotation(rng)
      cam_T_world[b, t, :3, 3] = rng.normal(scale=5.0, size=3)
  return K, cam_T_world


def _context(frames: int, seed: int = 0) -> temporal.TemporalContext:
  K, cam_T_world = _clip(frames, seed)
  return temporal.TemporalContext(num_frames=frames, image_hw=(H_IMG, W_IMG),
                                  K=jnp.asarray(K, jnp.float32),
                                  cam_T_world=jnp.asarray(cam_T_world, jnp.float32))


def _randomize(params, seed: int, scale: float = 0.3):
  """Adds host-side noise to every parameter, so zero-initialised projections become non-zero."""
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda p: p + (scale * rng.normal(size=p.shape)).astype(np.float32), params)


LAYER = temporal.TemporalLayer(num_heads=HEADS)


@functools.lru_cache(maxsize=None)
def _init_params():
  """Parameters do not depend on T: one init serves every clip length."""
  x = jnp.zeros((B * 2,) + GRID + (C,), jnp.float32)
  return nn.meta.unbox(jax.jit(LAYER.init)(INIT_KEY, x, _context(2)))


# One jitted apply; it retraces once per clip length (the shapes differ).
APPLY = jax.jit(LAYER.apply)


def _without_motion(params):
  """Zeroes the GMM's last layer: its embedding is then exactly 0 (the layer is VDA's)."""
  motion = dict(params["params"]["motion"])
  motion["fc2"] = jax.tree.map(jnp.zeros_like, motion["fc2"])
  return {"params": {**params["params"], "motion": motion}}


def _features(frames: int, seed: int = 1) -> jax.Array:
  shape = (B * frames,) + GRID + (C,)
  return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)


@pytest.mark.parametrize("frames", [1, 2, 4])
def test_identity_at_init(frames):
  params = _init_params()
  x = _features(frames)
  y = APPLY(params, x, _context(frames))
  np.testing.assert_array_equal(np.asarray(y), np.asarray(x))


def test_not_identity_once_projections_are_nonzero():
  """Guards the identity test: the layer really computes something once trained."""
  params = _init_params()
  x = _features(2)
  y = APPLY(_randomize(params, 3), x, _context(2))
  assert float(jnp.max(jnp.abs(y - x))) > 1e-2
  assert bool(jnp.all(jnp.isfinite(y)))


def test_commutes_with_spatial_permutations():
  """Attention runs along T only: permuting the h*w sites permutes the output the same way."""
  params = _without_motion(_randomize(_init_params(), 4))
  x = _features(4)
  ctx = _context(4)
  perm = np.random.default_rng(0).permutation(GRID[0] * GRID[1])
  permute = lambda a: a.reshape(a.shape[0], -1, C)[:, perm].reshape(a.shape)
  fn = APPLY
  y = fn(params, x, ctx)
  y_perm = fn(params, permute(x), ctx)
  np.testing.assert_allclose(np.asarray(y_perm), np.asarray(permute(y)), atol=1e-4, rtol=1e-4)


def test_mixes_frames_of_a_clip_but_not_clips():
  """Changing frame 1 of clip 0 changes frame 0 of clip 0 (temporal attention) and nothing of
  clip 1 (rows are b*T + t)."""
  frames = 4
  params = _init_params()
  params = _randomize(params, 5)
  x = _features(frames)
  ctx = _context(frames)
  fn = APPLY
  y = fn(params, x, ctx)
  # A random change (a constant shift would be removed by GroupNorm).
  noise = np.random.default_rng(9).normal(size=x.shape[1:]).astype(np.float32)
  y2 = fn(params, x.at[1].add(noise), ctx)
  assert float(jnp.max(jnp.abs(y2[0] - y[0]))) > 1e-3
  np.testing.assert_array_equal(np.asarray(y2[frames:]), np.asarray(y[frames:]))


def test_motion_embedding_depends_on_pose():
  """With the GMM trained (non-zero), moving camera 1 changes the features of frame 1."""
  frames = 2
  params = _init_params()
  params = _randomize(params, 6)
  x = _features(frames)
  ctx = _context(frames)
  moved = ctx.replace(cam_T_world=ctx.cam_T_world.at[:, 1, 0, 3].add(2.0))
  fn = APPLY
  diff = jnp.abs(fn(params, x, moved) - fn(params, x, ctx))
  assert float(jnp.max(diff[1])) > 1e-3


def test_token_rays_against_numpy():
  frames = 3
  K, cam_T_world = _clip(frames, seed=7)
  h, w = GRID
  rays = jax.jit(temporal.token_rays, static_argnums=(2, 3))
  origins, directions = rays(jnp.asarray(K, jnp.float32), jnp.asarray(cam_T_world, jnp.float32),
                             (H_IMG, W_IMG), GRID)
  assert origins.shape == (B, frames, h, w, 3) and directions.shape == (B, frames, h, w, 3)
  for b in range(B):
    rot0, t0 = cam_T_world[b, 0, :3, :3], cam_T_world[b, 0, :3, 3]
    for t in range(frames):
      rot, trans = cam_T_world[b, t, :3, :3], cam_T_world[b, t, :3, 3]
      centre_world = -rot.T @ trans
      np.testing.assert_allclose(np.asarray(origins[b, t, 1, 2]), rot0 @ centre_world + t0,
                                 atol=1e-4)
      for i in range(h):
        for j in range(w):
          pixel = np.array([(j + 0.5) * W_IMG / w, (i + 0.5) * H_IMG / h, 1.0])
          ray = rot0 @ rot.T @ np.linalg.solve(K[b, t], pixel)
          np.testing.assert_allclose(np.asarray(directions[b, t, i, j]),
                                     ray / np.linalg.norm(ray), atol=2e-6)
  # Frame 0 sits at the origin of its own frame.
  np.testing.assert_allclose(np.asarray(origins[:, 0]), 0.0, atol=1e-5)
  # Moving the world frame (cam_T_world @ world_T_new) changes nothing.
  new_T_world = np.eye(4)
  new_T_world[:3, :3] = _rotation(np.random.default_rng(1), 1.0)
  new_T_world[:3, 3] = [30.0, -4.0, 12.0]
  moved = cam_T_world @ np.linalg.inv(new_T_world)
  origins2, directions2 = rays(jnp.asarray(K, jnp.float32), jnp.asarray(moved, jnp.float32),
                               (H_IMG, W_IMG), GRID)
  np.testing.assert_allclose(np.asarray(origins2), np.asarray(origins), atol=5e-4)
  np.testing.assert_allclose(np.asarray(directions2), np.asarray(directions), atol=1e-5)


def test_fourier_features_and_frame_embedding_closed_form():
  v = np.random.default_rng(0).uniform(-1, 1, (5, 6)).astype(np.float32)
  got = np.asarray(jax.jit(temporal.fourier_features)(jnp.asarray(v)))
  angles = np.concatenate([2.0 ** k * np.pi * v.astype(np.float64) for k in range(6)], axis=-1)
  np.testing.assert_allclose(got, np.concatenate([np.sin(angles), np.cos(angles)], -1),
                             atol=2e-5)
  pe = temporal.sinusoidal_frame_embedding(5, 8)
  for t in range(5):
    for i in range(4):
      np.testing.assert_allclose(pe[t, 2 * i], np.sin(t * 10000.0 ** (-2 * i / 8)), atol=1e-6)
      np.testing.assert_allclose(pe[t, 2 * i + 1], np.cos(t * 10000.0 ** (-2 * i / 8)),
                                 atol=1e-6)


def test_group_count_rule():
  assert temporal.group_count(768) == 32
  assert temporal.group_count(128) == 32
  assert temporal.group_count(48) == 16
  assert temporal.group_count(24) == 8
  assert temporal.group_count(16) == 16


def test_bad_inputs_raise():
  params = _init_params()
  with pytest.raises(ValueError, match="num_frames"):
    LAYER.apply(params, jnp.zeros((3,) + GRID + (C,)), _context(2))
  ctx = _context(2)
  with pytest.raises(ValueError, match="cam_T_world"):
    LAYER.apply(params, _features(2), ctx.replace(cam_T_world=ctx.cam_T_world[:, :1]))


def test_fits_the_dpt_head_hook():
  """The real DPTHead accepts the layer at its four hook points (shapes only: eval_shape).

  With the identity test above (exact, for any input), this means the STD at zero init is the
  MVSAnywhere head exactly."""
  frames = 2
  ph, pw = 6, 8  # the head's 1/64 output needs at least 4 tokens per side
  head = dpt.DPTHead(features=16, out_channels=(16, 24, 32, 48), sky_heads=False,
                     temporal_layer=functools.partial(temporal.TemporalLayer, num_heads=8))
  feats = [(jnp.zeros((B * frames, ph * pw, C)), jnp.zeros((B * frames, C)))] * 4
  ctx = _context(frames)
  scale = (16 * ph) / H_IMG
  ctx = ctx.replace(image_hw=(16 * ph, 16 * pw), K=ctx.K.at[..., :2, :].multiply(scale))
  variables = nn.meta.unbox(
      jax.eval_shape(lambda k: head.init(k, feats, (ph, pw), ctx), jax.random.key(0)))
  widths = {i: variables["params"][f"temporal_{i}"]["proj_out"]["kernel"].shape[-1]
            for i in range(4)}
  assert widths == {0: 32, 1: 48, 2: 16, 3: 16}
  out, _ = jax.eval_shape(lambda v: head.apply(v, feats, (ph, pw), ctx), variables)
  assert out["depth_logits"][0].shape[:3] == (B * frames, 16 * ph, 16 * pw)
