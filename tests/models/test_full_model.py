"""The whole model against MVSAnywhere's full-model vectors, the converters, zero-init equivalence.

For every `tests/data/full_model_*.safetensors` (hidden variants use other sizes and a
near-stationary sample): DriveMVS built from the file's metadata (`vectors` variant), weights
converted from `params/`, run with MVSAnywhere's heuristic range and one refinement, and every
output and intermediate compared at `parity.TOL` with the vectors README §7 exclusions
(`drivemvs_jax.tools.parity` holds the comparison, shared with the parity tool). Then the same
file through DriveMVS with every branch on at zero init (`vectors_drivemvs`), with and without
prompts (issue 5's zero-init equivalence), and the converted checkpoint through Orbax.
"""
import pathlib
import re

import jax
import numpy as np
import pytest

from drivemvs_jax.convert import __main__ as convert_cli
from drivemvs_jax.convert import common
from drivemvs_jax.convert import mvsanywhere as convert_mvsa
from drivemvs_jax.tools import parity

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
FULL_FILES = sorted(DATA.glob("full_model_*.safetensors"))


@pytest.fixture(scope="module", params=FULL_FILES, ids=lambda p: p.stem)
def mvsa_run(request):
  vf = common.load_vector_file(request.param)
  return parity.run_full_model(vf)


def test_every_output_and_intermediate_matches(mvsa_run):
  checks = parity.full_model_checks(mvsa_run)
  names = {c.name for c in checks}
  for must in ("pass0/cost_volume", "pass1/cost_volume", "pass1/lowest_cost",
               "pass0/overall_mask", "pass1/cv_encoder/block11/patch_tokens",
               "pass1/decoder_raw/log_depth_pred_s0_b1hw", "outputs/depth_pred_s0_b1hw",
               "outputs/depth_masked_pred_s3_b1hw", "outputs/log_depth_pred_s2_b1hw",
               "outputs/sky_pred_s1_b1hw", "pass1/min_depth", "pass0/max_depth"):
    assert must in names
  parity.assert_checks("full model", checks)


def test_sizes_come_from_the_file(mvsa_run):
  h, w = mvsa_run.vf.inputs["cur_image"].shape[2:]
  depth = mvsa_run.out["depth"]
  assert depth.shape[2:] == (h, w)
  assert mvsa_run.out["aux"]["cost_volume"].shape[-1] == mvsa_run.vf.metadata["build"][
      "num_depth_bins"]


def test_refined_range_is_used_by_the_last_pass(mvsa_run):
  passes = mvsa_run.out["aux"]["passes"]
  assert len(passes) == 2
  np.testing.assert_array_equal(mvsa_run.out["depth_range"], passes[1]["depth_range"])
  assert not np.allclose(passes[0]["depth_range"], passes[1]["depth_range"])


def test_converter_report_is_complete(mvsa_run):
  report = mvsa_run.report
  assert report.unused == [] and report.missing == [] and report.new == []
  assert "cost_volume_net.model.mask_token" in report.skipped
  assert "cost_volume_net.model.norm.weight" in report.skipped
  assert "cost_volume.linear_ramp_1d11" in report.used  # checked, not silently dropped


def test_converter_rejects_a_wrong_shape(mvsa_run):
  sd = dict(mvsa_run.vf.params)
  key = "depth_decoder.projects.0.weight"
  sd[key] = sd[key][:-1]
  template = jax.tree.map(np.asarray, mvsa_run.variables)
  with pytest.raises(ValueError, match=re.escape(key)):
    convert_mvsa.convert_mvsanywhere_checkpoint(sd, template=template)


def test_converter_names_a_missing_tensor(mvsa_run):
  sd = {k: v for k, v in mvsa_run.vf.params.items() if k != "matching_model.net.5.bias"}
  with pytest.raises(KeyError, match=re.escape("matching_model.net.5.bias")):
    convert_mvsa.convert_mvsanywhere_checkpoint(sd, template=mvsa_run.variables)


def test_orbax_round_trip_loads_into_the_model(mvsa_run, tmp_path):
  out = convert_cli.save_variables(tmp_path / "ckpt", mvsa_run.variables, mvsa_run.report)
  assert (out / convert_cli.REPORT_FILE).is_file()
  restored = convert_cli.load_variables(out)
  flat_a = common.flatten_tree(mvsa_run.variables)
  flat_b = common.flatten_tree(restored)
  assert set(flat_a) == set(flat_b)
  for k in flat_a:
    np.testing.assert_array_equal(flat_b[k], flat_a[k], err_msg="/".join(k))
  again = parity.run_full_model(mvsa_run.vf, variables=restored,
                                converted=(mvsa_run.config, restored, mvsa_run.report))
  np.testing.assert_array_equal(again.out["depth"], mvsa_run.out["depth"])
  # train.checkpoint's init_from reader sees the same params.
  from drivemvs_jax.train import checkpoint  # pylint: disable=g-import-not-at-top
  flat = checkpoint.read_params_file(out)
  np.testing.assert_array_equal(flat["decoder/projects_0/kernel"],
                                mvsa_run.variables["params"]["decoder"]["projects_0"]["kernel"])


# ------------------------------------------------------------------------------------------
# Partial initialisations from other public checkpoints (renamed vector tensors).
# ------------------------------------------------------------------------------------------


def _renamed(sd, old, new, drop=()):
  return {new + k[len(old):]: v for k, v in sd.items()
          if k.startswith(old) and not any(d in k for d in drop)}


def _flat(variables):
  return common.flatten_tree(variables)


def test_depth_anything_v2_replaces_mono_encoder_and_dpt_body(mvsa_run):
  sd = mvsa_run.vf.params
  dav2 = _renamed(sd, "encoder.model.", "pretrained.")
  dav2.update(_renamed(sd, "depth_decoder.", "depth_head.", drop=("output_convs", "sky_convs")))
  template = jax.tree.map(lambda x: np.asarray(x) * 0 + 0.5, mvsa_run.variables)
  got, report = convert_mvsa.convert_depth_anything_v2(dav2, template=template)
  want, ref = _flat(mvsa_run.variables), _flat(template)
  for k, v in _flat(got).items():
    name = "/".join(k)
    from_file = (name.startswith("params/mono_encoder/") or (
        name.startswith("params/decoder/") and "_convs_" not in name))
    np.testing.assert_array_equal(v, want[k] if from_file else ref[k], err_msg=name)
  assert report.unused == []
  assert any(p.startswith("params/decoder/sky_convs_0") for p in report.kept)


def test_dinov2_hub_checkpoint_into_mono_and_combiner(mvsa_run):
  hub = _renamed(mvsa_run.vf.params, "encoder.model.", "")
  template = jax.tree.map(lambda x: np.asarray(x) * 0 + 0.5, mvsa_run.variables)
  got, report = convert_mvsa.convert_dinov2(hub, template=template)
  g, m = got["params"], mvsa_run.variables["params"]
  np.testing.assert_array_equal(g["combiner"]["blocks_3"]["attn"]["qkv"]["kernel"],
                                m["mono_encoder"]["vit"]["blocks_3"]["attn"]["qkv"]["kernel"])
  np.testing.assert_array_equal(g["mono_encoder"]["vit"]["norm"]["scale"],
                                m["mono_encoder"]["vit"]["norm"]["scale"])
  assert np.all(g["combiner"]["fusers_0"]["kernel"] == 0.5)  # kept from the template
  assert np.all(g["decoder"]["projects_0"]["kernel"] == 0.5)
  assert report.unused == []


def test_resnet18_into_matching_encoder(mvsa_run):
  sd = mvsa_run.vf.params
  names = {"net.0.": "conv1.", "net.1.": "bn1.", "net.4.0.": "layer1.0.", "net.4.1.": "layer1.1."}
  resnet = {}
  for k, v in sd.items():
    for old, new in names.items():
      if k.startswith("matching_model." + old):
        resnet[new + k[len("matching_model." + old):]] = v
  resnet["fc.weight"] = np.zeros((10, 512), np.float32)
  template = jax.tree.map(lambda x: np.asarray(x) * 0 + 0.5, mvsa_run.variables)
  got, report = convert_mvsa.convert_resnet18(resnet, template=template)
  np.testing.assert_array_equal(got["batch_stats"]["matching_encoder"]["bn1"]["var"],
                                mvsa_run.variables["batch_stats"]["matching_encoder"]["bn1"]["var"])
  assert np.all(got["params"]["matching_encoder"]["head_conv1x1"]["kernel"] == 0.5)
  assert report.unused == []


# ------------------------------------------------------------------------------------------
# Zero-init equivalence (issue 5): DriveMVS with every branch on reproduces MVSAnywhere.
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module", params=FULL_FILES, ids=lambda p: p.stem)
def drivemvs_converted(request):
  vf = common.load_vector_file(request.param)
  return vf, parity.convert_full_model(vf, as_drivemvs=True)


def test_new_branches_are_listed_and_zero_initialised(drivemvs_converted):
  _, (cfg, variables, report) = drivemvs_converted
  assert cfg.cost_volume.pacv and cfg.prompt_encoder.enabled and cfg.decoder.temporal
  tops = {"/".join(p.split("/")[1:3]) for p in report.new}
  for want in ("prompt_encoder/stage0", "cost_volume/fusion_abs", "combiner/metric_ca_0",
               "combiner/mono_sa_3", "decoder/temporal_2"):
    assert want in tops
  flat = {"/".join(k): v for k, v in common.flatten_tree(variables).items()}
  zero = [k for k in flat if re.fullmatch(
      r"params/(cost_volume/fusion_abs|combiner/(mono_sa|metric_sa|metric_ca)_\d/proj|"
      r"decoder/temporal_\d/(proj_out|motion/.*out.*))/kernel", k)]
  assert len(zero) >= 1 + 12 + 4
  for k in zero:
    assert not np.any(flat[k]), k
  # The other new leaves are real initial values, not zeros.
  assert np.any(flat["params/combiner/metric_ca_0/q/kernel"])


@pytest.mark.parametrize("prompts", ["none", "random"])
def test_zero_init_drivemvs_reproduces_mvsanywhere(drivemvs_converted, prompts):
  vf, converted = drivemvs_converted
  run = parity.run_full_model(vf, as_drivemvs=True, prompts=prompts, converted=converted)
  if prompts == "random":
    assert run.batch["prompt"].max() > 0
    assert run.out["aux"]["metric_valid"].any()
  parity.assert_checks(f"DriveMVS at zero init (prompts={prompts})",
                       parity.full_model_checks(run))
