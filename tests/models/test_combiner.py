"""Tests of the Triple-Cues Combiner (models/combiner.py).

A 2-block ViT (width 32, 2 heads) merging before both blocks keeps compile time low; the merge
logic is the same as with 12 blocks merging at 2, 5, 8, 11 (the blocks are a parameter). One
jitted forward serves every test that changes only values (parameters, tokens, masks). The
12-block parity with MVSAnywhere's CV encoder runs on the reference vectors (marked slow).
"""

import functools
import pathlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.models import combiner as tcc
from drivemvs_jax.models import cv_encoder

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
B, T = 2, 3
GRID = (3, 4)
L = GRID[0] * GRID[1]
C = 32
VIT_KW = dict(embed_dim=C, depth=2, num_heads=2, fuse_blocks=(0, 1), output_blocks=(0, 1))
NUM_MERGES = len(VIT_KW["fuse_blocks"])
COMBINER = tcc.TripleCuesCombiner(temporal_radius=1, spatial_radius=1, **VIT_KW)
CV_VIT = cv_encoder.CostVolumeViT(**VIT_KW)
NEW_BRANCHES = ("mono_sa_", "metric_sa_", "metric_ca_")
# Cheap-to-compile PRNG for parameter init (threefry init programs compile several times slower).
INIT_KEY = jax.random.key(0, impl="unsafe_rbg")
FIRST_CA = f"metric_ca/before_block{VIT_KW['fuse_blocks'][0]:02d}"


def _inputs(seed: int = 0):
  rng = np.random.default_rng(seed)
  normal = lambda *shape: rng.normal(size=shape).astype(np.float32)
  tokens = normal(B * T, L, C)
  mono = [(normal(B * T, L, C), normal(B * T, C)) for _ in range(NUM_MERGES)]
  valid = rng.random((B * T, L)) < 0.6
  valid[0, [1, 2, 4, 5]] = True  # keys around query (frame 0, token 0), used below
  valid[1, 1] = valid[2, 0] = True
  metric = np.where(valid[..., None], normal(B * T, L, C), 0.0).astype(np.float32)
  return tokens, mono, metric, valid


@functools.lru_cache(maxsize=None)
def _init_params():
  tokens, mono, metric, valid = _inputs()
  init = jax.jit(lambda key: COMBINER.init(key, tokens, GRID, mono, metric, valid, num_frames=T))
  return nn.meta.unbox(init(INIT_KEY))


@jax.jit
def _forward(params, tokens, mono, metric, valid):
  return COMBINER.apply(params, tokens, GRID, mono, metric, valid, num_frames=T)


def _trained(params, seed: int = 1, keep_metric_sa_zero: bool = False):
  """Random values for the new branches (as if trained): their projections become non-zero."""
  rng = np.random.default_rng(seed)
  out = {}
  for name, sub in params["params"].items():
    if name.startswith(NEW_BRANCHES) and not (keep_metric_sa_zero and
                                              name.startswith("metric_sa_")):
      sub = jax.tree.map(lambda p: (0.3 * rng.normal(size=p.shape)).astype(np.float32), sub)
    out[name] = sub
  return {"params": out}


def test_disabled_branches_are_exactly_the_cv_vit_param_tree():
  tokens, mono, _, _ = _inputs()
  plain = tcc.TripleCuesCombiner(use_mono_refine=False, use_metric=False, **VIT_KW)
  shapes = lambda m: jax.eval_shape(lambda k: m.init(k, tokens, GRID, mono), jax.random.key(0))
  a, b = shapes(plain), shapes(CV_VIT)
  assert jax.tree.structure(a) == jax.tree.structure(b)
  assert all(x.shape == y.shape for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_zero_init_equals_cv_vit_with_fusers():
  params = _init_params()
  for name, sub in params["params"].items():
    if name.startswith(NEW_BRANCHES):
      assert np.all(np.asarray(sub["proj"]["kernel"]) == 0), name
  tokens, mono, metric, valid = _inputs()
  outputs, _ = _forward(params, tokens, mono, metric, valid)
  cv_params = {"params": {k: v for k, v in params["params"].items()
                          if not k.startswith(NEW_BRANCHES)}}
  want, _ = jax.jit(lambda p: CV_VIT.apply(p, tokens, GRID, mono))(cv_params)
  assert len(outputs) == NUM_MERGES
  for (patch, cls), (want_patch, want_cls) in zip(outputs, want):
    np.testing.assert_array_equal(np.asarray(patch), np.asarray(want_patch))
    np.testing.assert_array_equal(np.asarray(cls), np.asarray(want_cls))
  # Once trained, the new branches change the result (guards the equality above).
  trained, _ = _forward(_trained(params), tokens, mono, metric, valid)
  assert float(jnp.max(jnp.abs(trained[-1][0] - want[-1][0]))) > 1e-3


def test_masked_metric_tokens_change_nothing():
  params = _trained(_init_params())
  tokens, mono, metric, valid = _inputs()
  base, _ = _forward(params, tokens, mono, metric, valid)
  garbage = np.where(valid[..., None], metric,
                     np.random.default_rng(3).normal(size=metric.shape) * 10).astype(np.float32)
  got, _ = _forward(params, tokens, mono, garbage, valid)
  for (a, a_cls), (b, b_cls) in zip(got, base):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(a_cls), np.asarray(b_cls))
  # A valid token does matter (a random change: LayerNorm would remove a constant shift).
  changed = metric.copy()
  changed[0, 5] += np.random.default_rng(4).normal(size=C).astype(np.float32)
  got, _ = _forward(params, tokens, mono, changed, valid)
  assert float(jnp.max(jnp.abs(got[-1][0] - base[-1][0]))) > 1e-4


@pytest.mark.parametrize("frame, token, inside", [
    (0, 5, True),    # same frame, grid (1, 1): Chebyshev distance 1 from (0, 0)
    (0, 2, False),   # same frame, grid (0, 2): distance 2 > spatial_radius
    (1, 1, True),    # next frame, grid (0, 1): within both radii
    (2, 0, False),   # two frames later, same grid position: outside temporal_radius
])
def test_cross_attention_neighbourhood(frame, token, inside):
  """The first CA output of query (clip 0, frame 0, token (0, 0)) moves only with keys in its
  spatio-temporal neighbourhood. MaskSA is kept at zero so metric tokens stay per-token."""
  params = _trained(_init_params(), keep_metric_sa_zero=True)
  tokens, mono, metric, valid = _inputs()
  _, aux = _forward(params, tokens, mono, metric, valid)
  changed = metric.copy()
  changed[frame, token] += 2.0 * np.random.default_rng(4).normal(size=C).astype(np.float32)
  _, aux2 = _forward(params, tokens, mono, changed, valid)
  query = lambda a: np.asarray(a[FIRST_CA][0, 1])  # row 0 = frame 0 of clip 0; +1 for cls
  if inside:
    assert np.max(np.abs(query(aux2) - query(aux))) > 1e-4
  else:
    np.testing.assert_array_equal(query(aux2), query(aux))
  # Clip 1 never sees clip 0's metric tokens.
  np.testing.assert_array_equal(np.asarray(aux2[FIRST_CA][T:]), np.asarray(aux[FIRST_CA][T:]))


def test_query_without_valid_key_gets_exact_zero():
  params = _trained(_init_params())
  tokens, mono, metric, valid = _inputs()
  valid = valid.copy()
  valid[0:2] = False  # clip 0: frames 0 and 1 have no prompt; frame 2 keeps some
  metric = np.where(valid[..., None], metric, 0.0).astype(np.float32)
  outputs, aux = _forward(params, tokens, mono, metric, valid)
  ca = np.asarray(aux[FIRST_CA])
  assert np.all(np.isfinite(ca))
  np.testing.assert_array_equal(ca[0], 0.0)  # frame 0 sees frames 0..1 only: no key at all
  np.testing.assert_array_equal(ca[:, 0], 0.0)  # the cls token never cross-attends
  assert np.max(np.abs(ca[1])) > 0  # frame 1 reaches frame 2's prompts
  assert all(bool(jnp.all(jnp.isfinite(p))) for p, _ in outputs)


def test_all_prompts_missing_no_nan_and_finite_gradients():
  params = _trained(_init_params())
  tokens, mono, metric, _ = _inputs()
  valid = np.zeros((B * T, L), bool)
  metric = np.zeros_like(metric)

  def loss(p):
    outputs, _ = COMBINER.apply(p, tokens, GRID, mono, metric, valid, num_frames=T)
    return sum(jnp.sum(patch ** 2) + jnp.sum(cls ** 2) for patch, cls in outputs)

  value, grads = jax.jit(jax.value_and_grad(loss))(params)
  assert bool(jnp.isfinite(value))
  leaves = jax.tree.leaves(grads)
  assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
  # The CA contributes nothing, so its output projection gets no gradient; mono SA does.
  np.testing.assert_array_equal(np.asarray(grads["params"]["metric_ca_0"]["proj"]["kernel"]), 0)
  assert float(jnp.max(jnp.abs(grads["params"]["mono_sa_0"]["proj"]["kernel"]))) > 0


def test_neighbourhood_masks_against_brute_force():
  spatial = tcc.spatial_neighbourhood((3, 5), 1)
  for i in range(15):
    for j in range(15):
      want = max(abs(i // 5 - j // 5), abs(i % 5 - j % 5)) <= 1
      assert spatial[i, j] == want
  np.testing.assert_array_equal(tcc.temporal_neighbourhood(4, 1),
                                np.abs(np.arange(4)[:, None] - np.arange(4)[None]) <= 1)


def test_masked_attention_against_numpy():
  rng = np.random.default_rng(0)
  q, k, v = (rng.normal(size=s).astype(np.float32) for s in
             [(2, 3, 2, 4), (2, 5, 2, 4), (2, 5, 2, 4)])
  mask = rng.random((2, 1, 3, 5)) < 0.5
  mask[0, 0, 1] = False  # a row with no key
  mask[1, 0, 2] = True
  got = np.asarray(jax.jit(tcc.masked_attention)(q, k, v, mask))
  logits = np.einsum("bqhd,bkhd->bhqk", q.astype(np.float64), k) / 2.0
  for b in range(2):
    for h in range(2):
      for i in range(3):
        keys = mask[b, 0, i]
        if not keys.any():
          np.testing.assert_array_equal(got[b, i, h], 0.0)
          continue
        w = np.exp(logits[b, h, i, keys] - logits[b, h, i, keys].max())
        want = (w / w.sum()) @ v[b, keys, h].astype(np.float64)
        np.testing.assert_allclose(got[b, i, h], want, atol=1e-5)


def test_bad_inputs_raise():
  params = _init_params()
  tokens, mono, metric, valid = _inputs()
  with pytest.raises(ValueError, match="num_frames"):
    COMBINER.apply(params, tokens, GRID, mono, metric, valid, num_frames=4)
  with pytest.raises(ValueError, match="metric_valid"):
    COMBINER.apply(params, tokens, GRID, mono, metric, None, num_frames=T)


@pytest.mark.slow
@pytest.mark.parametrize("scan", [False, True], ids=["unrolled", "scan"])
def test_mvsanywhere_weights_load_and_match_reference_at_init(scan):
  """MVSAnywhere's CV ViT + fuser weights (the vectors' `cost_volume_net.*`) load into the
  12-block combiner unchanged; with the new branches at their zero init it reproduces the
  PyTorch CV encoder outputs, here with prompts present and the batch taken as one clip.
  With `scan` the blocks run as one nn.scan per run between fuse points, the converted
  per-block weights stacked into the template's layout."""
  vf = common.load_vector_file(DATA / "full_model_public.safetensors")
  v = vf.metadata["config"]["vit"]
  blocks = tuple(vf.metadata["config"]["cv_encoder_layers"])
  model = tcc.TripleCuesCombiner(v["embed_dim"], v["depth"], v["num_heads"], v["mlp_ratio"],
                                 fuse_blocks=blocks, output_blocks=blocks, scan_blocks=scan)
  converted, _ = vit_dpt.convert_cv_encoder(vf.params)
  ref = vf.intermediates
  tokens = ref["pass0/cv_patch_embed_tokens"]
  bt, l, c = tokens.shape
  h, w = vf.inputs["cur_image"].shape[2:]
  grid = (h // 16, w // 16)
  mono = [(ref[f"mono_feats/layer{i:02d}/patch_tokens"], ref[f"mono_feats/layer{i:02d}/cls_token"])
          for i in vf.metadata["config"]["mono_intermediate_layers"]][2:]
  rng = np.random.default_rng(0)
  valid = rng.random((bt, l)) < 0.5
  metric = np.where(valid[..., None], rng.normal(size=(bt, l, c)), 0).astype(np.float32)
  # New branches: random values except the output projections, zero as at init (checked above).
  template = jax.eval_shape(
      lambda k: model.init(k, tokens, grid, mono, metric, valid, num_frames=bt),
      jax.random.key(0))["params"]
  params = vit_dpt.apply_block_layout(converted["vit"], vit_dpt.block_layout(template))
  assert any(k.startswith("blocks_scan_") for k in params) == scan
  for name, sub in nn.meta.unbox(template).items():
    if name.startswith(NEW_BRANCHES):
      params[name] = {
          layer: jax.tree.map(lambda s: np.zeros(s.shape, np.float32) if layer == "proj" else
                              (0.3 * rng.normal(size=s.shape)).astype(np.float32), leaves)
          for layer, leaves in sub.items()}
  assert set(params) == set(template)
  outputs, _ = jax.jit(lambda p: model.apply({"params": p}, tokens, grid, mono, metric, valid,
                                             num_frames=bt))(params)
  for (patch, cls), b in zip(outputs, blocks):
    want = ref[f"pass0/cv_encoder/block{b:02d}/patch_tokens"]
    # Measured: max |error| 4.3e-6 on values up to 12.
    np.testing.assert_allclose(np.asarray(patch), want, atol=1e-4, rtol=1e-5,
                               err_msg=f"block{b:02d}")
    np.testing.assert_allclose(np.asarray(cls), ref[f"pass0/cv_encoder/block{b:02d}/cls_token"],
                               atol=1e-4, rtol=1e-5, err_msg=f"block{b:02d} cls")


@pytest.mark.parametrize("chunk", [1, 2, 3])
def test_chunked_masked_attention_equals_one_pass_with_gradients(chunk):
  """Queries in chunks (lax.map, rematerialised; 7 rows do not divide into 2 or 3): the same
  outputs and the same gradients for q, k and v as one pass, rows without keys 0."""
  rng = np.random.default_rng(1)
  q, k, v = (jnp.asarray(rng.normal(size=s).astype(np.float32)) for s in
             [(2, 7, 2, 4), (2, 9, 2, 4), (2, 9, 2, 4)])
  mask = rng.random((2, 1, 7, 9)) < 0.4
  mask[0, 0, 3] = False
  weights = jnp.asarray(rng.normal(size=(2, 7, 2, 4)).astype(np.float32))
  loss = lambda c: lambda q, k, v: jnp.sum(weights * tcc.masked_attention(q, k, v, mask,
                                                                          query_chunk=c))
  one = jax.jit(jax.value_and_grad(loss(None), argnums=(0, 1, 2)))(q, k, v)
  chunked = jax.jit(jax.value_and_grad(loss(chunk), argnums=(0, 1, 2)))(q, k, v)
  out = jax.jit(lambda q, k, v: tcc.masked_attention(q, k, v, mask, query_chunk=chunk))(q, k, v)
  np.testing.assert_array_equal(np.asarray(out[0, 3]), 0.0)
  np.testing.assert_allclose(float(chunked[0]), float(one[0]), rtol=1e-6)
  for got, want in zip(chunked[1], one[1]):
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)
