"""Cost-volume patchifier + CV ViT with mono fusers vs the full-model reference vectors.

Feeds the stored `intermediates/pass{0,1}/cost_volume` and `mono_feats` and compares the
patchifier tokens, block-0 input, fuser outputs and CV block outputs, with the CV ViT's blocks
unrolled and under `nn.scan` (one scan per run between fuse points); then runs the DPT head on
the JAX CV outputs and compares the raw decoder logits. Sizes come from the file.
"""
import pathlib
import types

import jax
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.models import cv_encoder
from drivemvs_jax.models import dpt

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
FULL_FILES = sorted(DATA.glob("full_model_*.safetensors"))
# About 10x the measured float32 error (XLA:CPU, public file, both passes, both layouts): CV
# block outputs 5.3e-6 (|ref| <= 12), their cls tokens 3.8e-6, block-0 input 3.1e-6, patch
# embedding 2.9e-6, fuser outputs 1.4e-6; the DPT logits on the CV outputs 8.6e-6 (sky s1;
# depth 7.4e-6).
TOL = dict(atol=6e-5, rtol=0.0)
LOGIT_TOL = dict(atol=9e-5, rtol=0.0)
CV_BLOCKS = (2, 5, 8, 11)


def _nhwc(a):
  return np.transpose(a, (0, 2, 3, 1))


def _mono_feats(vf):
  ref = vf.intermediates
  return [(ref[f"mono_feats/layer{i:02d}/patch_tokens"], ref[f"mono_feats/layer{i:02d}/cls_token"])
          for i in vf.metadata["config"]["mono_intermediate_layers"]]


@pytest.fixture(scope="module", params=[(f, s) for f in FULL_FILES for s in (False, True)],
                ids=lambda p: f"{p[0].stem}-{'scan' if p[1] else 'unrolled'}")
def cv(request):
  path, scan = request.param
  vf = common.load_vector_file(path)
  config = vf.metadata["config"]
  v, pe = config["vit"], config["cv_patch_embed"]
  assert tuple(config["cv_encoder_layers"]) == CV_BLOCKS
  model = cv_encoder.CostVolumeEncoder(
      v["embed_dim"], v["depth"], v["num_heads"], v["mlp_ratio"], tuple(pe["num_ch_outs"]),
      tuple(pe["num_ch_proj"]), fuse_blocks=CV_BLOCKS, output_blocks=CV_BLOCKS,
      scan_blocks=scan)
  mono = _mono_feats(vf)
  volume0 = _nhwc(vf.intermediates["pass0/cost_volume"])
  template = jax.eval_shape(model.init, jax.random.key(0), volume0, mono)
  params, report = vit_dpt.convert_cv_encoder(vf.params, template=template)
  fn = jax.jit(lambda p, c, m: model.apply({"params": p}, c, m))
  runs = {}
  for pas in ("pass0", "pass1"):
    runs[pas] = fn(params, _nhwc(vf.intermediates[f"{pas}/cost_volume"]), mono)
  return types.SimpleNamespace(vf=vf, params=params, report=report, runs=runs, mono=mono,
                               scan=scan)


def test_cv_params_are_in_the_template_layout(cv):
  depth = cv.vf.metadata["config"]["vit"]["depth"]
  blocks = {k for k in cv.params["vit"] if k.startswith("blocks_")}
  if cv.scan:
    runs = zip((0,) + CV_BLOCKS, CV_BLOCKS + (depth,))
    assert blocks == {f"blocks_scan_{a}_{b - 1}" for a, b in runs}
  else:
    assert blocks == {f"blocks_{i}" for i in range(depth)}


@pytest.mark.parametrize("pas", ["pass0", "pass1"])
def test_cv_encoder_matches_reference(cv, pas):
  ref = cv.vf.intermediates
  outputs, aux = cv.runs[pas]
  np.testing.assert_allclose(np.asarray(aux["patch_embed_tokens"]),
                             ref[f"{pas}/cv_patch_embed_tokens"], err_msg="patch embed", **TOL)
  np.testing.assert_allclose(np.asarray(aux["block0_input"]), ref[f"{pas}/cv_block0_input"],
                             err_msg="block0 input", **TOL)
  for b in CV_BLOCKS:
    name = f"cv_fuser_out/before_block{b:02d}"
    np.testing.assert_allclose(np.asarray(aux[f"fuser_out/before_block{b:02d}"]),
                               ref[f"{pas}/{name}"], err_msg=name, **TOL)
  assert len(outputs) == len(CV_BLOCKS)
  for (patch, cls), b in zip(outputs, CV_BLOCKS):
    np.testing.assert_allclose(np.asarray(patch),
                               ref[f"{pas}/cv_encoder/block{b:02d}/patch_tokens"],
                               err_msg=f"block{b:02d}", **TOL)
    np.testing.assert_allclose(np.asarray(cls), ref[f"{pas}/cv_encoder/block{b:02d}/cls_token"],
                               err_msg=f"block{b:02d} cls", **TOL)


def test_cv_token_grid_is_h_over_16(cv):
  h, w = cv.vf.inputs["cur_image"].shape[2:]
  _, aux = cv.runs["pass0"]
  assert tuple(int(g) for g in aux["patch_hw"]) == (h // 16, w // 16)


def test_cv_converter_report(cv):
  assert cv.report.unused == [] and cv.report.missing == []
  # The CV ViT never uses its own patch_embed, final norm or mask token.
  assert set(cv.report.skipped) == {
      k for k in cv.vf.params if k.startswith(("cost_volume_net.model.patch_embed.",
                                               "cost_volume_net.model.norm.",
                                               "cost_volume_net.model.mask_token"))}


def test_dpt_head_on_cv_outputs_matches_decoder_raw(cv):
  if cv.scan:
    pytest.skip("the head does not depend on the block layout (runs on the unrolled CV ViT)")
  config = cv.vf.metadata["config"]
  head = dpt.DPTHead(config["dpt"]["features"], tuple(config["dpt"]["out_channels"]))
  h, w = cv.vf.inputs["cur_image"].shape[2:]
  patch_hw = (h // 16, w // 16)
  outputs, _ = cv.runs["pass0"]
  sd = {k: v for k, v in cv.vf.params.items() if k.startswith("depth_decoder.")}
  params, report = vit_dpt.convert_dpt_head(sd)
  assert report.unused == []
  out, _ = jax.jit(lambda p, f: head.apply({"params": p}, f, patch_hw))(params, outputs)
  ref = cv.vf.intermediates
  for i in range(4):
    np.testing.assert_allclose(np.asarray(out["depth_logits"][i]),
                               ref[f"pass0/decoder_raw/log_depth_pred_s{i}_b1hw"][:, 0],
                               err_msg=f"depth s{i}", **LOGIT_TOL)
    np.testing.assert_allclose(np.asarray(out["sky_logits"][i]),
                               ref[f"pass0/decoder_raw/sky_pred_s{i}_b1hw"][:, 0],
                               err_msg=f"sky s{i}", **LOGIT_TOL)


def test_mvsanywhere_converter_one_pass(cv):
  params, report = vit_dpt.convert_mvsanywhere_vit_dpt(cv.vf.params)
  assert report.unused == []
  assert set(params) == {"mono_encoder", "cv_encoder", "depth_decoder"}
  got = common.flatten_tree(params["cv_encoder"])
  want = common.flatten_tree(vit_dpt.from_scanned_layout(cv.params))
  assert set(got) == set(want)
  for k in want:
    np.testing.assert_array_equal(got[k], want[k])
  n_vit = len([k for k in cv.vf.params if k.startswith("encoder.model.")]) - 1  # mask_token
  assert len(common.flatten_tree(params["mono_encoder"])) == n_vit


def test_mvsanywhere_converter_uses_only_its_template_subtrees(cv):
  params, _ = vit_dpt.convert_mvsanywhere_vit_dpt(cv.vf.params)
  template = dict(params, matching_encoder={"conv1": {"kernel": np.zeros((7, 7, 3, 64))}})
  again, report = vit_dpt.convert_mvsanywhere_vit_dpt(cv.vf.params, template=template)
  assert report.missing == [] and "matching_encoder" not in again
  with pytest.raises(KeyError, match="depth_decoder"):
    vit_dpt.convert_mvsanywhere_vit_dpt(
        cv.vf.params, template={k: v for k, v in params.items() if k != "depth_decoder"})
