"""The release form (`model.form="release"`) against the DriveMVS release's whole model.

Vectors README R.9.1-R.9.3: `release_full_model_weights_public` converted once by
`convert.release.convert_release`, then every output and intermediate of
`release_full_model_public` (mode both), `release_full_model_modes_public` (cur_only,
src_only, none, applied to the stored inputs here) and `release_full_model_n2_public` (K = 2)
at R.10's tolerances (`drivemvs_jax.tools.parity_release` holds the comparison, shared with
the parity tool); the in-graph range rule on R.9.5; a weight 1 % off failing; the
converter's report and errors; the command-line converter on a .safetensors checkpoint; the
parity tool on these files; the form switch and the release variants (shapes only).
"""
import pathlib
import re

import jax
import ml_collections
import numpy as np
import pytest
from flax.core import meta
from safetensors.numpy import save_file

from drivemvs_jax.convert import __main__ as convert_cli
from drivemvs_jax.convert import common
from drivemvs_jax.convert import release as convert_release
from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.models import drivemvs
from drivemvs_jax.models import variants
from drivemvs_jax.tools import parity
from drivemvs_jax.tools import parity_release

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
ROOT = DATA.parents[1]
MAIN = DATA / "release_full_model_public.safetensors"
MODES = DATA / "release_full_model_modes_public.safetensors"
N2 = DATA / "release_full_model_n2_public.safetensors"
WEIGHTS = DATA / "release_full_model_weights_public.safetensors"
RANGES = DATA / "release_depth_range_public.safetensors"
# The parts R.8 lists that the port does not map: the CV ViT's unused patch embed, final norm
# and mask token, the mono ViT's mask token, refinenet4's never-run first residual unit.
SKIPPED = sorted(
    ["cost_volume_net.model.mask_token", "encoder.model.mask_token"]
    + [f"cost_volume_net.model.{m}.{p}" for m in ("norm", "patch_embed.proj")
       for p in ("weight", "bias")]
    + [f"depth_decoder.scratch.refinenet4.resConfUnit1.conv{i}.{p}" for i in (1, 2)
       for p in ("weight", "bias")])


@pytest.fixture(scope="module")
def files():
  return {p: common.load_vector_file(p) for p in (MAIN, MODES, N2)}


@pytest.fixture(scope="module")
def main_run(files):
  return parity_release.run_release(files[MAIN], "both", path=MAIN)


# (file, prompt mode, key prefix). Measured max |diff| (this CPU, float32), R.10 tolerances in
# brackets: log depths s0..s3 and prelim 1.3e-6 .. 6.4e-6 [1e-4 abs] (`none` s0 6.4e-6, the
# others <= 4.1e-6); depths 4.1e-6 relative [1e-4]; sky 1.2e-6 [1e-4]; refined / raw logits
# <= 6.4e-6 [1e-4]; cost volume with hints 6.1e-6, without 4.9e-6, hint MLP input 6.0e-6 and
# output 1.5e-6 [1e-4 + 1e-4]; tokens: mono <= 3.3e-6, prompt tokens 6.0e-6, CV blocks <= 1.2e-5,
# fused streams <= 1.2e-5; decoder features <= 3.2e-5 (path_2, |ref| ~ 30) [1e-4 + 1e-4];
# depth planes 4.7e-7 relative (`none`, heuristic range; 2.2e-7 with prompts) [1e-6];
# lowest cost as planes 4.5e-7 relative with 4-27 near ties skipped; the prompt range, the
# relative poses, the transfer, the hints, the prompt encoding's masks, the token masks and
# the overall mask exactly equal; the heuristic range 1.1e-7 relative.
CASES = [(MAIN, "both", ""), (MODES, "cur_only", "cur_only/"), (MODES, "src_only", "src_only/"),
         (MODES, "none", "none/"), (N2, "both", "")]


@pytest.mark.parametrize("path,mode,prefix", CASES,
                         ids=["both", "cur_only", "src_only", "none", "n2"])
def test_every_output_and_intermediate_matches_release(files, main_run, path, mode, prefix):
  vf = files[path]
  run = main_run if path == MAIN else parity_release.run_release(vf, mode, path=path)
  checks = parity_release.release_checks(run, prefix)
  names = {c.name for c in checks}
  for must in ("log_depth_pred_s0_b1hw", "log_depth_pred_prelim_b1hw", "min_depth",
               "prompts/transfer_b1hw", "prompts/hints/src_depth_bk1hw",
               "cost_volume/with_hints", "cv_encoder/prompt_embed/tokens",
               "cv_encoder/fused_tokens/before_block11", "cv_encoder/block11/patch_tokens",
               "decoder/path_3_temporal", "prompt_refiner/refined_logits_b1hw",
               "depth_range/has_prompt_per_clip"):
    assert prefix + must in names, must
  if path == MAIN:
    assert len(checks) == 103  # every tensor of the file has a row (release_checks raises else)
  parity.assert_checks(f"release full model ({path.name}, {mode})", checks)


def test_modes_change_what_they_should(files, main_run):
  """The modes reach the model: the range, the transfer and the prediction differ."""
  none = parity_release.run_release(files[MODES], "none", path=MODES)
  assert not none.out["aux"]["transferred_prompt"].any()
  assert not none.out["aux"]["depth_range_rule"]["has_prompt_per_clip"].any()
  assert main_run.out["aux"]["depth_range_rule"]["has_prompt_per_clip"].all()
  gap = np.abs(none.out["log_depth_scales"][0] - main_run.out["log_depth_scales"][0]).max()
  assert gap > 1e-2


def _perturbed(variables, path, factor=1.01):
  out = jax.tree.map(np.array, variables)
  node = out["params"]
  *parents, leaf = path.split("/")
  for p in parents:
    node = node[p]
  node[leaf] = node[leaf] * np.float32(factor)
  return out


def test_a_weight_one_percent_off_fails(files, main_run):
  vf = files[MAIN]
  # The third prompt fuser (before CV block 8): block 5 still matches, block 8 and the
  # outputs do not.
  fuser = _perturbed(main_run.variables, "combiner/prompt_fusers_2/fc2/kernel")
  run = parity_release.run_release(vf, path=MAIN, variables=fuser)
  checks = {c.name: c for c in parity_release.release_checks(run)}
  assert checks["cv_encoder/block05/patch_tokens"].passed
  assert not checks["cv_encoder/block08/patch_tokens"].passed
  assert not checks["log_depth_pred_s0_b1hw"].passed
  # The refiner's head: the prelim s0 still matches, the refined one does not.
  head = _perturbed(main_run.variables, "prompt_refiner/head_conv/kernel")
  run = parity_release.run_release(vf, path=MAIN, variables=head)
  checks = {c.name: c for c in parity_release.release_checks(run)}
  assert checks["log_depth_pred_prelim_b1hw"].passed
  assert checks["decoder_raw/log_depth_pred_s0_b1hw"].passed
  assert not checks["prompt_refiner/refined_logits_b1hw"].passed
  assert not checks["log_depth_pred_s0_b1hw"].passed


# ------------------------------------------------------------------------------------------
# The in-graph range rule (R.9.5) and the parity tool.
# ------------------------------------------------------------------------------------------


def test_release_depth_range_matches_release():
  # Measured: every range, per-frame heuristic and per-clip prompt range bit-equal.
  checks = parity_release.depth_range_checks(common.load_vector_file(RANGES))
  assert len(checks) == 13
  parity.assert_checks("release depth range", checks)


def test_parity_tool_accepts_the_release_files(main_run, capsys):
  del main_run  # compiled and converted once for the module
  assert parity.main([str(MAIN), str(MODES), str(N2), str(RANGES)]) == 0
  out = capsys.readouterr().out
  assert "PARITY PASSED" in out and "103/103 passed" in out and "135/135 passed" in out
  assert "49/49 passed" in out and "13/13 passed" in out
  # The weights file has no checks of its own (a glob over the release files passes); a
  # component set names the test that checks it and fails the run.
  assert parity.main([str(WEIGHTS), str(DATA / "release_cv_encoder_public.safetensors")]) == 1
  out = capsys.readouterr().out
  assert "checked through the sample files that name it in 'params_file'" in out
  assert "checked by tests/models/test_release_cv_encoder.py" in out


# ------------------------------------------------------------------------------------------
# The converter.
# ------------------------------------------------------------------------------------------


def _template(cfg):
  return convert_cli.template_variables(cfg, 0, real=())


def test_converter_report_is_complete(main_run):
  report = main_run.report
  assert report.unused == [] and report.missing == []
  assert report.skipped == SKIPPED
  assert len(report.used) == 741  # R.8's 751 tensors minus the 10 skipped ones
  # Constant buffers checked against what the port computes, then dropped.
  for key in ("cost_volume.linear_ramp_1d11", "cost_volume.backprojector.pix_coords_13N",
              "cost_volume.projector.eps",
              "depth_decoder.motion_modules.3.temporal_transformer.transformer_blocks.0."
              "attention_blocks.1.pos_encoder.pe"):
    assert key in report.used, key


@pytest.fixture(scope="module")
def weights():
  return common.load_vector_file(WEIGHTS).params


def test_converter_checks_the_frame_position_buffer(main_run, weights):
  sd = dict(weights)
  key = ("depth_decoder.motion_modules.0.temporal_transformer.transformer_blocks.0."
         "attention_blocks.0.pos_encoder.pe")
  sd[key] = sd[key] + np.float32(1e-3)
  with pytest.raises(ValueError, match=re.escape(key)):
    convert_release.convert_release(sd, template=_template(main_run.config))


def test_converter_names_a_missing_or_misshaped_tensor(main_run, weights):
  template = _template(main_run.config)
  sd = {k: v for k, v in weights.items() if k != "prompt_refiner.head.2.weight"}
  with pytest.raises(KeyError, match=re.escape("prompt_refiner.head.2.weight")):
    convert_release.convert_release(sd, template=template)
  sd = dict(weights)
  key = "cost_volume.hint_mlp.net.4.weight"
  sd[key] = sd[key][:1]
  with pytest.raises(ValueError, match=re.escape(key)):
    convert_release.convert_release(sd, template=template)


def test_converter_needs_the_models_pathways(main_run, weights):
  """A checkpoint with the refiner into a model without one names the tensor."""
  cfg = ml_collections.ConfigDict(main_run.config.to_dict())
  cfg.prompt_refiner.enabled = False
  with pytest.raises(KeyError, match="prompt_refiner"):
    convert_release.convert_release(weights, template=_template(cfg))


def test_converter_writes_the_scanned_block_layout(main_run, weights):
  cfg = ml_collections.ConfigDict(main_run.config.to_dict())
  cfg.scan_blocks = True
  scanned, _ = convert_release.convert_release(weights, template=_template(cfg))
  want = vit_dpt.to_scanned_layout(main_run.variables, cfg)
  flat, flat_want = common.flatten_tree(scanned), common.flatten_tree(want)
  assert set(flat) == set(flat_want)
  assert any("blocks_scan_" in "/".join(k) for k in flat)
  for k, v in flat.items():
    np.testing.assert_array_equal(v, flat_want[k], err_msg="/".join(k))


def test_command_line_converter_on_a_safetensors_checkpoint(main_run, weights, tmp_path):
  ckpt = tmp_path / "drivemvs_release.safetensors"  # the R.8 keys, as a Lightning state_dict
  save_file({k: np.ascontiguousarray(v) for k, v in weights.items()}, str(ckpt))
  out = tmp_path / "converted"
  assert convert_cli.main(["--kind", "drivemvs_release", "--input", str(ckpt), "--config",
                           str(ROOT / "configs/release.py") + ":size=vectors",
                           "--out", str(out)]) == 0
  assert (out / convert_cli.REPORT_FILE).is_file()
  restored = common.flatten_tree(convert_cli.load_variables(out))
  want = common.flatten_tree(main_run.variables)
  assert set(restored) == set(want)
  for k, v in want.items():
    np.testing.assert_array_equal(restored[k], v, err_msg="/".join(k))
  with pytest.raises(ValueError, match=r"model\.form='paper'"):
    convert_cli.main(["--kind", "drivemvs_release", "--input", str(ckpt), "--config",
                      str(ROOT / "configs/tiny.py"), "--out", str(tmp_path / "paper")])


# ------------------------------------------------------------------------------------------
# The form switch and the release variants (shapes only: no compilation).
# ------------------------------------------------------------------------------------------


def _params(cfg, t=2):
  model = drivemvs.build_model(cfg)
  batch = drivemvs.example_batch(cfg, frames=t, views=3, image_hw=(64, 96))
  return meta.unbox(jax.eval_shape(lambda k: drivemvs.init_variables(model, batch, k),
                                   jax.random.key(0)))["params"]


def test_release_variants_hold_the_release_parts():
  cfg = variants.model_config("release_tiny")
  assert cfg.form == "release" and cfg.prompt_refiner.hidden == 8
  p = _params(cfg)
  assert set(p) == {"matching_encoder", "cost_volume", "mono_encoder", "patch_embed", "combiner",
                    "prompt_encoder", "decoder", "prompt_refiner"}
  assert {"hint_fc0", "hint_fc1", "hint_out"} <= set(p["cost_volume"])
  assert not any(k.startswith("abs_fc") for k in p["cost_volume"])  # no PACV
  assert {f"prompt_fusers_{m}" for m in range(4)} <= set(p["combiner"])
  assert not any(k.startswith(("metric_", "mono_sa")) for k in p["combiner"])
  assert "token_ln" in p["prompt_encoder"]  # the release's SparsePromptPatchEmbed
  assert p["prompt_encoder"]["stage0"]["conv0"]["kernel"].shape[2] == 6  # 4 prompt + 2 coords
  assert {f"temporal_{i}" for i in range(4)} <= set(p["decoder"])
  assert "motion" not in p["decoder"]["temporal_0"]  # VDA's modules, no motion embedding
  assert p["prompt_refiner"]["stem"]["kernel"].shape[-1] == 8
  for name, width in (("release", 768), ("release_vectors", 40), ("release_tiny", 96)):
    c = variants.model_config(name)
    assert c.form == "release" and c.mono.embed_dim == width
    # Built by switches on `_base`: the same keys as every other variant.
    assert set(_flat_keys(c)) == set(_flat_keys(variants.model_config("tiny")))


def _flat_keys(cfg, prefix=""):
  for k, v in cfg.items():
    if isinstance(v, ml_collections.ConfigDict):
      yield from _flat_keys(v, f"{prefix}{k}.")
    else:
      yield prefix + k


def test_form_defaults_to_paper_and_rejects_unknown_forms():
  cfg = variants.model_config("test")
  assert cfg.form == "paper"
  before = _params(cfg)
  old = ml_collections.ConfigDict(cfg.to_dict())  # a config.json without the new keys
  del old.form, old.combiner.prompt_fusion, old.decoder.head_scales, old.prompt_encoder.style
  assert jax.tree.map(lambda x: x.shape, _params(old)) == jax.tree.map(lambda x: x.shape, before)
  cfg.form = "arxiv"
  with pytest.raises(ValueError, match=r"model\.form='arxiv'"):
    _params(cfg)


def test_release_range_mode_needs_no_batch_range():
  cfg = variants.model_config("release_tiny")
  model = drivemvs.build_model(cfg)
  batch = drivemvs.example_batch(cfg, frames=2, views=3, image_hw=(64, 96))
  variables = jax.eval_shape(lambda k: drivemvs.init_variables(model, batch, k),
                             jax.random.key(0))
  del batch["depth_range"]
  out = jax.eval_shape(lambda v: model.apply(v, batch, depth_range_mode="release"), variables)
  assert out["depth_range"].shape == (1, 2, 2)
  assert out["aux"]["depth_range_rule"]["has_prompt_per_clip"].shape == (1,)
  with pytest.raises(ValueError, match="depth_range_mode"):
    jax.eval_shape(lambda v: model.apply(v, batch, depth_range_mode="gt"), variables)
