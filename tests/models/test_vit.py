"""DINOv2 ViT / MonoEncoder parity with the MVSAnywhere reference vectors, converter, Block.

Sizes (image, patch grid, widths, layer list) are read from each vector file, so the hidden
variants (`*_hidden.safetensors`, other sizes) run through the same tests when present. The
parity tests run with the blocks unrolled (`blocks_{i}`) and under `nn.scan` (`scan`: params
stacked as `blocks_scan_0_{depth-1}`, converted into that layout from the template), and
are compared with `drivemvs_jax.tools.parity` (`parity.TOL`: about 10x the measured error).
"""
import pathlib
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.models import vit
from drivemvs_jax.tools import parity

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
DINO_FILES = sorted(DATA.glob("dinov2_*.safetensors"))
FULL_FILES = sorted(DATA.glob("full_model_*.safetensors"))
TOL = parity.TOL["dinov2"]  # tokens, cls, patch embedding, block inputs / outputs


def _mono_encoder(config, scan_blocks=False):
  v = config["vit"]
  return vit.MonoEncoder(v["embed_dim"], v["depth"], v["num_heads"], v["mlp_ratio"],
                         tuple(config["mono_intermediate_layers"]), scan_blocks=scan_blocks)


SCAN = [False, True]
SCAN_IDS = lambda s: "scan" if s else "unrolled"


@pytest.fixture(scope="module", params=[(f, s) for f in DINO_FILES for s in SCAN],
                ids=lambda p: f"{p[0].stem}-{SCAN_IDS(p[1])}")
def dino(request):
  path, scan = request.param
  vf = common.load_vector_file(path)
  model = _mono_encoder(vf.metadata["config"], scan)
  images = parity.nchw_to_nhwc(vf.inputs["image"])
  template = jax.eval_shape(model.init, jax.random.key(0), images)
  params, report = vit_dpt.convert_mono_encoder(vf.params, template=template)
  feats, aux = jax.jit(lambda p, x: model.apply({"params": p}, x))(params, images)
  return types.SimpleNamespace(vf=vf, model=model, params=params, report=report, feats=feats,
                               aux=aux, template=template, scan=scan)


def test_params_are_in_the_template_layout(dino):
  depth = dino.vf.metadata["config"]["vit"]["depth"]
  blocks = {k for k in dino.params["vit"] if k.startswith("blocks_")}
  if dino.scan:
    assert blocks == {f"blocks_scan_0_{depth - 1}"}
    qkv = dino.params["vit"][f"blocks_scan_0_{depth - 1}"]["attn"]["qkv"]["kernel"]
    assert qkv.shape[0] == depth
  else:
    assert blocks == {f"blocks_{i}" for i in range(depth)}


def _token_checks(feats, ref, layers, prefix, tol):
  """One row per patch / cls output of `feats` against `ref[prefix + "layerNN/..."]`."""
  checks = []
  for (patch, cls), i in zip(feats, layers):
    for kind, got in (("patch_tokens", patch), ("cls_token", cls)):
      name = f"{prefix}layer{i:02d}/{kind}"
      checks.append(parity.compare(name, got, ref[name], tol))
  return checks


def test_dinov2_outputs_match_reference(dino):
  idx = dino.vf.metadata["config"]["mono_intermediate_layers"]
  assert len(dino.feats) == len(idx)
  checks = _token_checks(dino.feats, dino.vf.outputs, idx, "", TOL)
  parity.assert_checks("dinov2 outputs", checks)


def test_dinov2_intermediates_match_reference(dino):
  ref = dino.vf.intermediates
  aux = dino.aux
  resize = parity.TOL["dinov2_resize"]
  checks = [parity.compare("resized_image", aux["resized_image"],
                           parity.nchw_to_nhwc(ref["resized_image"]), resize),
            parity.compare("pos_embed_interpolated", aux["pos_embed_interpolated"],
                           ref["pos_embed_interpolated"], resize)]
  blocks = sorted(k for k in ref if k.startswith("block_output_"))
  assert len(blocks) == dino.vf.metadata["config"]["vit"]["depth"]
  for k in ["patch_embed", "block_input_0"] + blocks:
    checks.append(parity.compare(k, aux[k], ref[k], TOL))
  parity.assert_checks("dinov2 intermediates", checks)


def test_dinov2_patch_grid_is_h_over_16(dino):
  h, w = dino.vf.inputs["image"].shape[2:]
  assert tuple(int(v) for v in dino.aux["patch_hw"]) == (h // 16, w // 16)
  assert dino.feats[0][0].shape[1] == (h // 16) * (w // 16)


def test_converter_report_is_complete(dino):
  assert dino.report.unused == []
  assert dino.report.missing == []
  assert dino.report.skipped == ["model.mask_token"]


@pytest.mark.parametrize("new_prefix", ["", "pretrained.", "encoder.model.",
                                        "cost_volume_net.model."])
def test_converter_detects_prefixes(dino, new_prefix):
  sd = {new_prefix + k[len("model."):]: v for k, v in dino.vf.params.items()}
  params, report = vit_dpt.convert_dinov2(sd)
  assert report.unused == []
  ref = common.flatten_tree(vit_dpt.from_scanned_layout(dino.params["vit"]))
  got = common.flatten_tree(params)
  assert set(got) == set(ref)
  for k in ref:
    np.testing.assert_array_equal(got[k], ref[k])


def test_dinov2_arch_read_from_weights(dino):
  v = dino.vf.metadata["config"]["vit"]
  arch = vit_dpt.dinov2_arch(dino.vf.params, "model.")
  assert arch["embed_dim"] == v["embed_dim"] and arch["depth"] == v["depth"]
  assert arch["mlp_ratio"] == v["mlp_ratio"]


def test_converter_rejects_registers(dino):
  sd = dict(dino.vf.params, **{"model.register_tokens": np.zeros((1, 4, 8), np.float32)})
  with pytest.raises(ValueError, match="register"):
    vit_dpt.convert_dinov2(sd)


def test_converter_errors_name_the_key(dino):
  sd = dict(dino.vf.params)
  sd["model.blocks.3.attn.qkv.weight"] = sd["model.blocks.3.attn.qkv.weight"][:, :-1]
  with pytest.raises(ValueError, match=r"blocks\.3\.attn\.qkv\.weight"):
    vit_dpt.convert_mono_encoder(sd, template=dino.template)
  sd = dict(dino.vf.params)
  del sd["model.blocks.5.ls2.gamma"]
  with pytest.raises(KeyError, match=r"blocks\.5\.ls2\.gamma"):
    vit_dpt.convert_mono_encoder(sd, template=dino.template)


def test_mono_encoder_rejects_sizes_not_multiple_of_16():
  model = vit.MonoEncoder(8, 1, 2, layer_indices=(0,))
  with pytest.raises(ValueError, match="multiples of 16"):
    jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 40, 64, 3)))


def test_pos_embed_unchanged_on_native_grid():
  pos = jnp.asarray(np.random.default_rng(0).normal(size=(1, 1 + 37 * 37, 4)), jnp.float32)
  assert vit.interpolate_pos_embed(pos, (37, 37)) is pos
  out = vit.interpolate_pos_embed(pos, (6, 8))
  assert out.shape == (1, 49, 4)
  np.testing.assert_array_equal(np.asarray(out[:, 0]), np.asarray(pos[:, 0]))


# --------------------------------------------------------------------------------------------
# Block / attention mask.
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def block_fn():
  block = vit.Block(8, 2)
  x = jnp.asarray(np.random.default_rng(1).normal(size=(2, 5, 8)), jnp.float32)
  variables = jax.jit(block.init)(jax.random.key(0), x)
  return jax.jit(lambda x, m: block.apply(variables, x, m)), jax.jit(
      lambda x: block.apply(variables, x)), x


def test_block_mask_hides_keys(block_fn):
  masked, unmasked, x = block_fn
  key_valid = jnp.asarray([True, True, True, False, False])
  mask = jnp.broadcast_to(key_valid[None, None, None, :], (2, 1, 5, 5))
  y = masked(x, mask)
  x2 = x.at[:, 3:].set(100.0)  # change only the masked tokens
  y2 = masked(x2, mask)
  np.testing.assert_allclose(np.asarray(y2[:, :3]), np.asarray(y[:, :3]), atol=1e-6)
  assert np.abs(np.asarray(y2[:, 3:]) - np.asarray(y[:, 3:])).max() > 1.0
  # An all-true mask is the unmasked block.
  np.testing.assert_allclose(np.asarray(masked(x, jnp.ones((2, 1, 5, 5), bool))),
                             np.asarray(unmasked(x)), atol=1e-6)


def test_attention_rows_without_keys_are_zero():
  rng = np.random.default_rng(2)
  q, k, v = (jnp.asarray(rng.normal(size=(1, 3, 2, 4)), jnp.float32) for _ in range(3))
  mask = jnp.asarray([[True, True, False], [False, False, False], [True, False, False]])
  out = vit.dot_product_attention(q, k, v, mask=mask[None, None])
  assert np.all(np.isfinite(np.asarray(out)))
  np.testing.assert_array_equal(np.asarray(out[0, 1]), 0.0)
  # Row 2 sees only key 0: its output is v[0].
  np.testing.assert_allclose(np.asarray(out[0, 2]), np.asarray(v[0, 0]), atol=1e-6)


# --------------------------------------------------------------------------------------------
# The mono encoder inside the full model (same weights under `encoder.model.`).
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scan", SCAN, ids=SCAN_IDS)
@pytest.mark.parametrize("path", FULL_FILES, ids=lambda p: p.stem)
def test_mono_encoder_in_full_model(path, scan):
  vf = common.load_vector_file(path)
  config = vf.metadata["config"]
  model = _mono_encoder(config, scan)
  images = parity.nchw_to_nhwc(vf.inputs["cur_image"])
  template = jax.eval_shape(model.init, jax.random.key(0), images)
  sd = {k: v for k, v in vf.params.items() if k.startswith("encoder.")}
  params, report = vit_dpt.convert_mono_encoder(sd, template=template)
  assert report.unused == []
  feats, _ = jax.jit(lambda p, x: model.apply({"params": p}, x))(params, images)
  layers = config["mono_intermediate_layers"]
  assert len(feats) == len(layers)
  # TOL["tokens"] without its near-stationary relaxation: the mono encoder sees one image.
  checks = _token_checks(feats, vf.intermediates, layers, "mono_feats/", parity.TOL["tokens"])
  parity.assert_checks(f"{path.stem} mono_feats", checks)


def _np_attention(q, k, v):
  """float64 softmax(q k^T / sqrt(hd)) v; q [B, Lq, heads, hd], k / v [B, Lk, heads, hd]."""
  q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
  logits = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(q.shape[-1])
  weights = np.exp(logits - logits.max(-1, keepdims=True))
  weights /= weights.sum(-1, keepdims=True)
  return np.einsum("bhqk,bkhd->bqhd", weights, v)


@pytest.mark.parametrize("lq,lk", [(2 * vit.CPU_QUERY_BLOCK + 37, 300),
                                   (vit.CPU_QUERY_BLOCK + 1, 7)])
def test_query_blocked_attention_matches_float64_and_its_gradient_the_one_pass(lq, lk):
  # On this (CPU) backend Lq > CPU_QUERY_BLOCK takes the blocked path: a last block that is
  # mostly padding and keys fewer than the block must give the same rows as one pass.
  seed = 77 + lq
  print(f"seed {seed}")
  rng = np.random.default_rng(seed)
  q = rng.normal(size=(2, lq, 3, 8)).astype(np.float32)
  k, v = (rng.normal(size=(2, lk, 3, 8)).astype(np.float32) for _ in range(2))
  assert jax.default_backend() == "cpu"
  got = np.asarray(jax.jit(vit.dot_product_attention)(q, k, v))
  np.testing.assert_allclose(got, _np_attention(q, k, v), rtol=0, atol=2e-6)
  loss = lambda fn: lambda *a: jnp.sum(jnp.sin(fn(*a)))
  blocked = jax.jit(jax.grad(loss(vit.dot_product_attention), argnums=(0, 1, 2)))(q, k, v)
  one_pass = jax.jit(jax.grad(loss(jax.nn.dot_product_attention), argnums=(0, 1, 2)))(q, k, v)
  for a, b in zip(blocked, one_pass):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=2e-5)


def test_cpu_query_blocks_switch_gives_the_one_call_program():
  # bench.train_memory compiles the accelerator's program on CPU with the blocks off.
  q = jnp.zeros((1, vit.CPU_QUERY_BLOCK + 1, 2, 4), jnp.float32)
  # A fresh function per trace: JAX caches the trace of one function object.
  has_loop = lambda: "scan" in str(jax.make_jaxpr(
      lambda *a: vit.dot_product_attention(*a))(q, q, q))
  assert has_loop()
  with vit.cpu_query_blocks(False):
    assert not has_loop()
  assert has_loop()
