"""Tests of the sparsity-aware prompt encoder (models/prompt_encoder.py)."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.models import prompt_encoder as pe

B, H, W = 3, 32, 48  # token grid 2 x 3
GRID_H, GRID_W = H // 16, W // 16
EMBED = 32
ENCODER = pe.PromptEncoder(embed_dim=EMBED, stage_channels=(8, 8, 16, 16), num_groups=4)
DEPTH_RANGE = np.array([[0.5, 100.0], [1.0, 50.0], [2.0, 80.0]], np.float32)
# Cheap-to-compile PRNG for parameter init (threefry init programs compile several times slower).
INIT_KEY = jax.random.key(0, impl="unsafe_rbg")


def _prompts(seed: int = 0, density: float = 0.03):
  """Sparse prompts; sample 2 has none, sample 1 has an empty 16x16 cell (token 4)."""
  rng = np.random.default_rng(seed)
  valid = rng.random((B, H, W)) < density
  valid[0, 3, 5] = valid[1, 20, 2] = True  # at least one point in some cells
  valid[1, 16:32, 16:32] = False  # token (1, 1) of sample 1 sees nothing
  valid[2] = False
  prompt = np.where(valid, rng.uniform(1.0, 60.0, (B, H, W)), 0.0).astype(np.float32)
  return prompt, valid


@functools.lru_cache(maxsize=None)
def _params():
  prompt, valid = _prompts()
  return nn.meta.unbox(jax.jit(ENCODER.init)(INIT_KEY, prompt, DEPTH_RANGE, valid))


_apply = jax.jit(ENCODER.apply)


def _numpy_masked_max_pool(x, valid):
  b, h, w, c = x.shape
  out = np.zeros((b, h // 2, w // 2, c), x.dtype)
  out_valid = np.zeros((b, h // 2, w // 2), bool)
  for n in range(b):
    for i in range(h // 2):
      for j in range(w // 2):
        win = valid[n, 2 * i:2 * i + 2, 2 * j:2 * j + 2].reshape(-1)
        vals = x[n, 2 * i:2 * i + 2, 2 * j:2 * j + 2].reshape(4, c)
        if win.any():
          out[n, i, j] = vals[win].max(axis=0)
          out_valid[n, i, j] = True
  return out, out_valid


def test_masked_max_pool_against_numpy():
  rng = np.random.default_rng(1)
  x = rng.normal(size=(2, 6, 8, 5)).astype(np.float32) - 3.0  # mostly negative: 0 would win
  valid = rng.random((2, 6, 8)) < 0.3
  valid[0, :2, :2] = False  # an all-invalid window
  got, got_valid = pe.masked_max_pool_2x2(jnp.asarray(x), jnp.asarray(valid))
  want, want_valid = _numpy_masked_max_pool(x, valid)
  np.testing.assert_array_equal(np.asarray(got_valid), want_valid)
  np.testing.assert_array_equal(np.asarray(got), want)
  assert not want_valid[0, 0, 0] and np.all(np.asarray(got)[0, 0, 0] == 0)


def test_masked_max_pool_gradient_goes_to_the_first_valid_maximum():
  """d sum(pool) / dx is one-hot at the first maximum (row-major in the window) among the
  valid positions, as PyTorch's max-pool; all-invalid windows get no gradient."""
  rng = np.random.default_rng(2)
  x = rng.normal(size=(1, 4, 6, 3)).astype(np.float32)
  x[0, 0, 1] = x[0, 1, 0] = 9.0                # a tie in window (0, 0): (0, 1) comes first
  valid = rng.random((1, 4, 6)) < 0.6
  valid[0, :2, :2] = True
  valid[0, 2:, 4:] = False                     # window (1, 2) all invalid
  grad = jax.jit(jax.grad(lambda f: jnp.sum(pe.masked_max_pool_2x2(f, jnp.asarray(valid))[0])))(
      jnp.asarray(x))
  want = np.zeros_like(x)
  for i in range(2):
    for j in range(3):
      win = valid[0, 2 * i:2 * i + 2, 2 * j:2 * j + 2].reshape(-1)
      vals = x[0, 2 * i:2 * i + 2, 2 * j:2 * j + 2].reshape(4, 3)
      for c in range(3):
        if win.any():
          k = int(np.argmax(np.where(win, vals[:, c], -np.inf)))
          want[0, 2 * i + k // 2, 2 * j + k % 2, c] = 1.0
  np.testing.assert_array_equal(np.asarray(grad), want)
  assert want[0, 0, 1].sum() == 3 and want[0, 1, 0].sum() == 0


def test_token_mask_and_zeroed_invalid_tokens():
  prompt, valid = _prompts()
  tokens, token_valid = _apply(_params(), prompt, DEPTH_RANGE, valid)
  assert tokens.shape == (B, GRID_H * GRID_W, EMBED) and token_valid.dtype == jnp.bool_
  want = valid.reshape(B, GRID_H, 16, GRID_W, 16).any(axis=(2, 4)).reshape(B, -1)
  np.testing.assert_array_equal(np.asarray(token_valid), want)
  assert not want[1, 4] and want[0].any() and not want[2].any()
  tokens = np.asarray(tokens)
  assert np.all(tokens[~want] == 0.0)
  assert np.all(np.abs(tokens[want]).max(axis=-1) > 0)
  assert np.all(np.isfinite(tokens))


def test_masked_pixel_values_change_nothing():
  """Values at pixels the mask marks invalid (here non-zero garbage, even NaN/inf) are ignored;
  values at valid pixels matter."""
  prompt, valid = _prompts()
  params = _params()
  base, base_valid = _apply(params, prompt, DEPTH_RANGE, valid)
  rng = np.random.default_rng(5)
  garbage = np.where(valid, prompt, rng.uniform(-50, 500, prompt.shape)).astype(np.float32)
  garbage[~valid & (rng.random(prompt.shape) < 0.01)] = np.nan
  garbage[2, 0, 0] = np.inf
  got, got_valid = _apply(params, garbage, DEPTH_RANGE, valid)
  np.testing.assert_array_equal(np.asarray(got), np.asarray(base))
  np.testing.assert_array_equal(np.asarray(got_valid), np.asarray(base_valid))
  changed = prompt.copy()
  changed[0, 3, 5] *= 1.7
  got, _ = _apply(params, changed, DEPTH_RANGE, valid)
  assert float(jnp.max(jnp.abs(got - base))) > 1e-4


def test_all_prompts_missing_no_nan_and_finite_gradients():
  """Gradients are finite with no prompt at all; the same compiled function (default mask =
  prompt > 0) also checks that the default mask gives the explicit-mask result."""

  def loss(p, x):
    tok, tok_valid = ENCODER.apply(p, x, DEPTH_RANGE)
    return jnp.sum(tok ** 2), (tok, tok_valid)

  grad_fn = jax.jit(jax.grad(loss, has_aux=True))
  params = _params()
  grads, (tokens, token_valid) = grad_fn(params, np.zeros((B, H, W), np.float32))
  assert not bool(jnp.any(token_valid))
  np.testing.assert_array_equal(np.asarray(tokens), 0.0)
  assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))

  prompt, valid = _prompts()
  grads, (tokens, token_valid) = grad_fn(params, prompt)
  leaves = jax.tree.leaves(grads)
  assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
  assert float(sum(jnp.sum(jnp.abs(g)) for g in leaves)) > 0
  want_tokens, want_valid = _apply(params, prompt, DEPTH_RANGE, valid)
  np.testing.assert_array_equal(np.asarray(token_valid), np.asarray(want_valid))
  np.testing.assert_allclose(np.asarray(tokens), np.asarray(want_tokens), atol=1e-5)


def test_coordinates_and_position_embedding_closed_form():
  coords = pe.normalized_coordinates(4, 6)
  np.testing.assert_allclose(coords[:, 0, 0], [-0.75, -0.25, 0.25, 0.75])
  np.testing.assert_allclose(coords[0, :, 1], (np.arange(6) + 0.5) / 3 - 1, atol=1e-7)
  emb = pe.sincos_pos_embed_2d(2, 3, 8)
  assert emb.shape == (6, 8)
  # token (row 1, col 2) = index 5: rows encode in channels [0,4), cols in [4,8).
  omega = 1.0 / 10000.0 ** (np.arange(2) / 2)
  np.testing.assert_allclose(emb[5], np.concatenate([np.sin(omega), np.cos(omega),
                                                     np.sin(2 * omega), np.cos(2 * omega)]),
                             atol=1e-6)


def test_bad_shapes_raise():
  params = _params()
  with pytest.raises(ValueError, match="multiples of 16"):
    ENCODER.apply(params, np.zeros((1, 24, 48), np.float32), DEPTH_RANGE[:1])
  with pytest.raises(ValueError, match="depth_range"):
    ENCODER.apply(params, np.zeros((1, 32, 48), np.float32), DEPTH_RANGE)


def test_remat_one_frame_at_a_time_changes_nothing():
  """remat with the rows as B*T = 1*3 frames (stages scanned over T): the same parameter tree
  (it loads the plain encoder's params), tokens and gradients."""
  prompt, valid = _prompts()
  params = _params()
  remat = pe.PromptEncoder(embed_dim=EMBED, stage_channels=(8, 8, 16, 16), num_groups=4,
                           remat=True)
  shapes = jax.eval_shape(lambda: nn.meta.unbox(remat.init(
      INIT_KEY, prompt, DEPTH_RANGE, valid, num_frames=3)))
  assert jax.tree.map(lambda a: a.shape, shapes) == jax.tree.map(lambda a: a.shape, params)

  def loss(module, p, **kw):
    tok, tok_valid = module.apply(p, prompt, DEPTH_RANGE, valid, **kw)
    return jnp.sum(jnp.sin(tok)), (tok, tok_valid)

  g0, (t0, v0) = jax.jit(jax.grad(functools.partial(loss, ENCODER), has_aux=True))(params)
  g1, (t1, v1) = jax.jit(jax.grad(functools.partial(loss, remat, num_frames=3),
                                  has_aux=True))(params)
  np.testing.assert_allclose(np.asarray(t1), np.asarray(t0), rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(np.asarray(v1), np.asarray(v0))
  # float32 noise per leaf norm. Measured (the suite's unoptimised XLA, 2-core AMD EPYC with
  # AVX-512): at most 1.27e-5 relative (stage1.conv0.bias, a sum over every pixel of the 3
  # frames; remat against a float64 run of the plain encoder 1.31e-5, plain 1.9e-6); below
  # 1e-5 with XLA's default optimisations and on the earlier VM. A frame left out of the scan
  # changes these gradients by O(1).
  for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g0)):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert np.linalg.norm(a - b) <= 5e-5 * np.linalg.norm(b) + 1e-7, np.linalg.norm(a - b)
