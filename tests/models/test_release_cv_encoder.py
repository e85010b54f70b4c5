"""The release's CV encoder with additive prompt-token fusion (vectors R.9.8): MVSAnywhere's
patchifier + CV ViT (`TripleCuesCombiner(use_mono_refine=False, use_metric=False)`) with
`prompt_fusion="additive"`, on the vector's prompt tokens and end to end from its prompts
through `PromptEncoder(style="release")`; the switch's identities on a 2-block combiner."""
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import release
from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.models import combiner as tcc
from drivemvs_jax.models import cv_encoder
from drivemvs_jax.models import prompt_encoder
from drivemvs_jax.tools import parity

FILE = "release_cv_encoder_public.safetensors"
# About 10x the measured max |diff| (XLA:CPU: <= 5.1e-6, the tests below; R.10 suggests
# 1e-4 + 1e-4 |ref|).
TOL = parity.Tol(6e-5, 0.0)
FUSE_BLOCKS = (2, 5, 8, 11)
MONO_LAYERS = (0, 2, 4, 5, 8, 11)  # img_feats/layerLL: 2 for the patchifier, 4 fused


def _models(vf):
  w = vf.metadata["config"]["reduced_widths"]
  c = w["vit_embed_dim"]
  patch = cv_encoder.CostVolumePatchEmbed(c, tuple(w["cv_patch_embed_num_ch_outs"]),
                                          tuple(w["cv_patch_embed_num_ch_proj"]))
  comb = tcc.TripleCuesCombiner(c, w["vit_depth"], w["vit_num_heads"], w["vit_mlp_ratio"],
                                fuse_blocks=FUSE_BLOCKS, output_blocks=FUSE_BLOCKS,
                                use_mono_refine=False, use_metric=False,
                                prompt_fusion="additive")
  return patch, comb


@pytest.fixture(scope="module")
def cv(data_dir):
  vf = common.load_vector_file(data_dir / FILE)
  patch, comb = _models(vf)
  cost_volume = parity.nchw_to_nhwc(vf.inputs["cost_volume_bdhw"])
  mono = [(vf.inputs[f"img_feats/layer{i:02d}/patch_tokens"],
           vf.inputs[f"img_feats/layer{i:02d}/cls_token"]) for i in MONO_LAYERS]
  tokens_in = vf.intermediates["prompt_embed/tokens"]
  valid_in = vf.intermediates["prompt_embed/token_mask"] > 0.5
  grid = (cost_volume.shape[1] // 4, cost_volume.shape[2] // 4)

  def run(params, metric, valid):
    tokens, grid_hw = patch.apply({"params": params["patch_embed"]}, cost_volume, mono[0][0],
                                  mono[1][0])
    outputs, aux = comb.apply({"params": params["combiner"]}, tokens, grid_hw, mono[2:],
                              metric, valid)
    return outputs, dict(aux, patch_embed_tokens=tokens)

  templates = {
      "patch_embed": jax.eval_shape(lambda k: patch.init(k, cost_volume, mono[0][0], mono[1][0]),
                                    jax.random.key(0))["params"],
      "combiner": jax.eval_shape(lambda k: comb.init(k, jnp.zeros(tokens_in.shape), grid,
                                                     mono[2:], tokens_in, valid_in),
                                 jax.random.key(0))["params"]}
  mapper = common.KeyMapper(vf.params, template={"params": templates},
                            source_name="release CV encoder")
  vit_dpt.map_cv_patch_embed(mapper, "patch_embed.", "patch_embed")
  vit_dpt.map_cv_vit(mapper, "", "combiner", comb.depth)
  release.map_prompt_fusers(mapper, "prompt_feat_fusers.", "combiner")
  mapper.skip(r"prompt_embed\..*")  # the prompt encoder's, converted in the end-to-end test
  variables, report = mapper.finish(strict_unused=True)
  fn = jax.jit(run)
  outputs, aux = fn(variables["params"], tokens_in, valid_in)
  return dict(vf=vf, fn=fn, params=variables["params"], report=report, outputs=outputs,
              aux=aux, tokens_in=tokens_in, valid_in=valid_in)


def _output_checks(vf, outputs, prefix=""):
  checks = []
  for (patch, cls), b in zip(outputs, FUSE_BLOCKS):
    for name, got in (("patch_tokens", patch), ("cls_token", cls)):
      key = f"{prefix}block{b:02d}/{name}"
      checks.append(parity.compare(key, got, vf.outputs[key], TOL))
  return checks


def _intermediate_checks(vf, aux):
  ref = vf.intermediates
  checks = [parity.compare("patch_embed_tokens", aux["patch_embed_tokens"],
                           ref["patch_embed_tokens"], TOL),
            parity.compare("block00_input", aux["block0_input"], ref["block00_input"], TOL)]
  for b in FUSE_BLOCKS:
    for theirs, ours in (("mono_fuser_out", "fuser_out"), ("prompt_fuser_out",) * 2,
                         ("fused_tokens",) * 2):
      key = f"{theirs}/before_block{b:02d}"
      checks.append(parity.compare(key, aux[f"{ours}/before_block{b:02d}"], ref[key], TOL))
  return checks


def test_cv_encoder_with_prompts_matches_release(cv):
  vf = cv["vf"]
  assert cv["report"].unused == [] and cv["report"].missing == []
  checks = _output_checks(vf, cv["outputs"]) + _intermediate_checks(vf, cv["aux"])
  assert len(checks) == 8 + len(vf.intermediates) - 2  # all but the prompt_embed/* inputs
  # Measured max |diff|: patch tokens 4.1e-6 (block02) .. 5.0e-6 (block05), cls 1.3e-6 ..
  # 2.4e-6; prompt_fuser_out 4.8e-7; fused_tokens 4.3e-6 .. 5.1e-6; mono_fuser_out 0;
  # patch_embed_tokens 2.4e-6; block00_input 2.5e-6.
  parity.assert_checks("release CV encoder (prompt tokens from the vector)", checks)


def test_cv_encoder_without_prompt_matches_release(cv):
  """The release's path without prompts skips the fusers; ours adds exactly 0 (empty mask)."""
  outputs, _ = cv["fn"](cv["params"], jnp.zeros_like(cv["tokens_in"]),
                        jnp.zeros_like(cv["valid_in"]))
  # Measured max |diff|: patch tokens 4.2e-6 .. 5.0e-6, cls 1.3e-6 .. 3.1e-6.
  parity.assert_checks("release CV encoder without prompt",
                       _output_checks(cv["vf"], outputs, prefix="without_prompt/"))


def test_prompt_fuser_mutation_fails(cv):
  """prompt_fusers_1 (before block 5) with fc2 1% off: block02 still matches, block05 fails."""
  params = jax.tree.map(np.array, cv["params"])
  params["combiner"]["prompt_fusers_1"]["fc2"]["kernel"] *= np.float32(1.01)
  outputs, _ = cv["fn"](params, cv["tokens_in"], cv["valid_in"])
  checks = {c.name: c for c in _output_checks(cv["vf"], outputs)}
  assert checks["block02/patch_tokens"].passed
  assert not checks["block05/patch_tokens"].passed


def test_end_to_end_with_release_prompt_encoder(cv):
  """The vector's prompts through PromptEncoder(style="release"), then the fusion."""
  vf = cv["vf"]
  w = vf.metadata["config"]["reduced_widths"]
  enc = prompt_encoder.PromptEncoder(w["vit_embed_dim"],
                                     stage_channels=tuple(w["prompt_encoder_channels"]),
                                     style="release")
  x = parity.nchw_to_nhwc(vf.inputs["prompt_b4hw"])
  mask = vf.inputs["prompt_mask_b1hw"][:, 0]
  template = jax.eval_shape(lambda: enc.init(jax.random.key(0), x, mask, method="encode"))
  mapper = common.KeyMapper(vf.params, template=template, source_name="prompt embed")
  release.map_prompt_embed(mapper, src_prefix="prompt_embed.", dst_prefix="")
  enc_vars, _ = mapper.finish(prefix="prompt_embed.", strict_unused=True)
  tokens, token_mask = jax.jit(functools.partial(enc.apply, method="encode"))(enc_vars, x, mask)
  checks = [parity.compare("prompt_embed/tokens", tokens, vf.intermediates["prompt_embed/tokens"],
                           TOL),
            parity.exact("prompt_embed/token_mask", np.asarray(token_mask, np.float32),
                         vf.intermediates["prompt_embed/token_mask"])]
  outputs, _ = cv["fn"](cv["params"], tokens, token_mask)
  # Measured max |diff|: prompt tokens 1.2e-5 (|ref| <= 4.2); patch tokens 1.9e-5 .. 2.3e-5,
  # cls 1.4e-6 .. 5.3e-6 (the encoder's error carried through the blocks).
  parity.assert_checks("release CV encoder end to end", checks + _output_checks(vf, outputs))


# ------------------------------------------------------------------------------------------
# The switch on a 2-block combiner (cheap to compile).
# ------------------------------------------------------------------------------------------

B, GRID, C = 2, (3, 4), 32
L = GRID[0] * GRID[1]
SMALL = dict(embed_dim=C, depth=2, num_heads=2, fuse_blocks=(0, 1), output_blocks=(0, 1),
             use_mono_refine=False, use_metric=False)


def _small_inputs():
  rng = np.random.default_rng(0)
  normal = lambda *shape: rng.normal(size=shape).astype(np.float32)
  valid = rng.random((B, L)) < 0.5
  metric = np.where(valid[..., None], normal(B, L, C), 0.0).astype(np.float32)
  return normal(B, L, C), [(normal(B, L, C), normal(B, C)) for _ in range(2)], metric, valid


def test_prompt_fusion_switch_identities():
  tokens, mono, metric, valid = _small_inputs()
  plain = tcc.TripleCuesCombiner(**SMALL)
  additive = tcc.TripleCuesCombiner(prompt_fusion="additive", **SMALL)
  key = jax.random.key(0, impl="unsafe_rbg")
  p_plain = nn.meta.unbox(jax.jit(lambda k: plain.init(k, tokens, GRID, mono))(key))
  p_add = nn.meta.unbox(jax.jit(
      lambda k: additive.init(k, tokens, GRID, mono, metric, valid))(key))["params"]
  # The switch only adds the fusers; their last Linear starts at zero.
  assert set(p_add) == set(p_plain["params"]) | {"prompt_fusers_0", "prompt_fusers_1"}
  for m in range(2):
    assert not np.any(p_add[f"prompt_fusers_{m}"]["fc2"]["kernel"])
    assert not np.any(p_add[f"prompt_fusers_{m}"]["fc2"]["bias"])
  params = {k: v for k, v in p_add.items() if not k.startswith("prompt_fusers_")}
  want, _ = jax.jit(lambda p: plain.apply({"params": p}, tokens, GRID, mono))(params)
  apply = jax.jit(lambda p, mt, mv: additive.apply({"params": p}, tokens, GRID, mono, mt, mv))
  got, _ = apply(p_add, metric, valid)
  # Zero init: the CV ViT (x + 0; another XLA program, so up to float32 reassociation).
  jax.tree.map(functools.partial(np.testing.assert_allclose, rtol=0, atol=1e-6), got, want)

  # Trained fusers: prompts change the patch tokens; prompts whose mask is empty add exactly 0
  # (the same program as `got`: bit-identical), as do no prompts (None); the cls token is not
  # a fusion target.
  rng = np.random.default_rng(1)
  trained = dict(p_add)
  for m in range(2):
    trained[f"prompt_fusers_{m}"] = jax.tree.map(
        lambda a: (0.3 * rng.normal(size=a.shape)).astype(np.float32),
        p_add[f"prompt_fusers_{m}"])
  with_prompts, aux = apply(trained, metric, valid)
  assert float(np.max(np.abs(np.asarray(with_prompts[0][0]) - np.asarray(want[0][0])))) > 1e-2
  fused = np.asarray(aux["fused_tokens/before_block00"])
  np.testing.assert_array_equal(fused[:, 0], np.asarray(aux["block0_input"])[:, 0]
                                + np.asarray(aux["fuser_out/before_block00"])[:, 0])
  empty, _ = apply(trained, metric, np.zeros_like(valid))
  jax.tree.map(np.testing.assert_array_equal, empty, got)
  no_prompts, _ = jax.jit(lambda p: additive.apply({"params": p}, tokens, GRID, mono))(trained)
  jax.tree.map(functools.partial(np.testing.assert_allclose, rtol=0, atol=1e-6), no_prompts,
               want)
  with pytest.raises(ValueError, match="prompt_fusion"):
    tcc.TripleCuesCombiner(prompt_fusion="cross", **SMALL).init(key, tokens, GRID, mono)
