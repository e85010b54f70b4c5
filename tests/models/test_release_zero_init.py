"""Zero-init equivalence of the release form (issue 17 item 4).

The release form (`model.form="release"`: prompt hint MLP on the cost volume, release prompt
encoder into additive prompt fusers, DPT with x2 heads and VDA's temporal modules, prompt
refiner on s0, source prompts transferred into the reference view) at the widths of
MVSAnywhere's full-model vectors, initialised from those MVSAnywhere weights
(`convert_mvsanywhere_checkpoint` with a release-form template) with its own pathways at
their initial values, against MVSAnywhere: the PyTorch vectors (T = 1) and the `vectors` port
run frame by frame (T = 2).

What the equivalence covers, and why not more:
* Range: both run MVSAnywhere's per-frame pose heuristic (`depth_range_mode="mvsanywhere"`).
  The release's own rule (`"release"`) takes its range from the prompts, so it is a different
  range and a different depth, not a different network.
* Heads: s0 (and the sky head s0). The release upsamples all four heads x2, MVSAnywhere
  x2, x1, x1/2, x1/4: s1..s3 are other resolutions computed from the same features.
* Prompt refiner: its head conv's kernel is zero, but its bias is the release's blend prior,
  so it is the identity only where no prompt is near; without prompts the refined s0 is the
  preliminary one exactly, with prompts the preliminary s0 (`prelim_*`) is MVSAnywhere's s0
  and the refined one moves towards the prompts.
* Refinement passes: the release shares each refined range over the clip (min of the
  frames' minima, max of their maxima); at T = 1 that is MVSAnywhere's refined range, at
  T = 2 pass 0 equals MVSAnywhere frame by frame and pass 1's range is the clip-wide one.
"""
import pathlib
import re

import jax
import ml_collections
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import mvsanywhere as convert_mvsa
from drivemvs_jax.models import variants
from drivemvs_jax.tools import parity

# Four compiles of the release form at the vectors' widths (two minutes): the heavy run's. CI
# holds the release form to the PyTorch release itself on every set
# (tests/models/test_release_full_model.py).
pytestmark = pytest.mark.heavy
DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
FULL_FILES = sorted(DATA.glob("full_model_*.safetensors"))
OTHER_HEADS = re.compile(r".*_s[123]_b1hw$")  # the release's x2 heads s1..s3
# Against the JAX MVSAnywhere port: not bitwise, unlike the paper form (test_temporal_zero_
# init.py), because the release form composes the relative poses in PyTorch's order
# (`cameras.compose_sequential`), an ulp away from MVSAnywhere's matmul (`src_T_ref` printed).
# Measured (printed; T = 1 and 2, with and without prompts): cost volume <= 1.4e-5, logits
# <= 6.2e-6, CV tokens <= 4.6e-6, ranges 3e-8 m; the bounds are ~10x that.
ATOL = 1e-4
RTOL = 1e-4


def release_config(vf: common.VectorFile) -> ml_collections.ConfigDict:
  """`release_vectors` with the widths of an MVSAnywhere full-model vector file."""
  cfg = variants.model_config("release_vectors")
  mvsa = parity.full_model_config(vf)
  for part in ("mono", "combiner"):
    for key in ("embed_dim", "depth", "num_heads", "mlp_ratio"):
      cfg[part][key] = mvsa[part][key]
  cfg.mono.layers = mvsa.mono.layers
  cfg.combiner.fuse_blocks = mvsa.combiner.fuse_blocks
  cfg.combiner.output_blocks = mvsa.combiner.output_blocks
  cfg.patch_embed = ml_collections.ConfigDict(mvsa.patch_embed.to_dict())
  cfg.decoder.features = mvsa.decoder.features
  cfg.decoder.out_channels = mvsa.decoder.out_channels
  cfg.matching.feature_dim = mvsa.matching.feature_dim
  cfg.num_planes = mvsa.num_planes
  return cfg


def _fn(cfg):
  frozen = ml_collections.FrozenConfigDict(cfg)
  # pylint: disable-next=protected-access
  return parity._full_model_fn(parity._freeze(frozen), frozen, 1)[1]


@pytest.fixture(scope="module", params=FULL_FILES, ids=lambda p: p.stem)
def converted(request):
  """(vector file, release (config, variables, report), MVSAnywhere (config, variables, report))."""
  vf = common.load_vector_file(request.param)
  cfg = release_config(vf)
  frozen = ml_collections.FrozenConfigDict(cfg)
  template = parity._template(parity._freeze(frozen), frozen, 0,  # pylint: disable=protected-access
                              tuple(convert_mvsa.NEW_BRANCHES))
  variables, report = convert_mvsa.convert_mvsanywhere_checkpoint(vf.params, template=template)
  return vf, (cfg, variables, report), parity.convert_full_model(vf)


def _run(conv, batch):
  cfg, variables, _ = conv
  return jax.tree.map(np.asarray, _fn(cfg)(variables, batch))


def _clip(batch):
  """The file's B samples at T = 1 as one clip of T = B frames."""
  return {k: np.swapaxes(v, 0, 1) for k, v in batch.items()}


def test_conversion_fills_mvsanywhere_and_reports_the_release_pathways(converted):
  _, (cfg, variables, report), _ = converted
  assert cfg.form == "release"
  assert report.unused == [] and report.kept == []
  tops = {"/".join(p.split("/")[1:3]) for p in report.new}
  want = {"cost_volume/hint_fc0", "cost_volume/hint_fc1", "cost_volume/hint_out",
          "decoder/temporal_0", "decoder/temporal_3", "combiner/prompt_fusers_0",
          "combiner/prompt_fusers_3", "prompt_encoder/stage0", "prompt_encoder/proj",
          "prompt_refiner/head_conv"}
  assert want <= tops, sorted(want - tops)
  # Nothing MVSAnywhere has is left out: every new leaf is under a release pathway.
  assert all(re.fullmatch("|".join(convert_mvsa.RELEASE_NEW_BRANCHES + (
      r"params/prompt_encoder/.*", r"params/decoder/temporal_\d+/.*")), p) for p in report.new)
  assert "cost_volume_net.model.mask_token" in report.skipped
  flat = {"/".join(k): v for k, v in common.flatten_tree(variables).items()}
  zero = [k for k in flat if re.fullmatch(
      r"params/(cost_volume/hint_out|combiner/prompt_fusers_\d/fc2|decoder/temporal_\d/proj_out|"
      r"prompt_refiner/head_conv)/kernel", k)]
  assert len(zero) == 1 + 4 + 4 + 1
  for k in zero:
    assert not np.any(flat[k]), k
  assert not np.any(flat["params/cost_volume/hint_out/bias"])
  assert np.any(flat["params/prompt_refiner/head_conv/bias"])  # the blend prior, not zero
  assert np.any(flat["params/combiner/prompt_fusers_0/fc1/kernel"])  # real initial values


def test_t1_without_prompts_reproduces_the_pytorch_vectors(converted):
  """Every output and intermediate of the file at its tolerances, s1..s3 of the heads left out
  (other resolutions), with MVSAnywhere's range and one refinement pass."""
  vf, rel, _ = converted
  batch = parity.full_model_batch(vf, "none")
  out = _run(rel, batch)
  run = parity.FullModelRun(vf, rel[0], None, rel[1], rel[2], batch, out,
                            parity.near_stationary(vf))
  checks = parity.full_model_checks(run)
  other = [c for c in checks if OTHER_HEADS.fullmatch(c.name)]
  assert other and all(not c.passed and "shape" in c.note for c in other
                       if c.name.startswith("outputs/depth_pred"))
  parity.assert_checks("release form at zero init, T=1, no prompts",
                       [c for c in checks if not OTHER_HEADS.fullmatch(c.name)])
  # Without prompts the refiner is exactly the identity.
  np.testing.assert_array_equal(out["depth"], out["prelim_depth"])


def _pass0_rows(out, prelim):
  """{name: [B, T, ...]} of pass 0 (the refiner's input s0 when `prelim`)."""
  rec = out["aux"]["passes"][0]
  rows = {"cost_volume": rec["cost_volume"], "depth_range": rec["depth_range"],
          "sky_logits s0": rec["sky_logits"][0], "src_T_ref": out["aux"]["src_T_ref"]}
  rows["depth logits s0"] = rec["prelim_logit"] if prelim else rec["depth_logits"][0]
  for j, (patch, cls) in enumerate(rec["cv_outputs"]):
    rows[f"cv_outputs {j}"] = np.concatenate([cls[:, :, None], patch], axis=2)
  return rows


@pytest.mark.parametrize("frames", [1, 2])
@pytest.mark.parametrize("prompts", ["none", "random"])
def test_release_at_zero_init_is_mvsanywhere_frame_by_frame(converted, frames, prompts):
  """T = 1 (the file's samples as a batch) and T = 2 (as one clip): pass 0 up to the refiner
  equals MVSAnywhere on each frame; without prompts the refined s0 too, and pass 1 runs on the
  clip-wide refined range of MVSAnywhere's per-frame ones."""
  vf, rel, mvsa = converted
  seed = 17
  print(f"seed={seed}")
  batch = parity.full_model_batch(vf, prompts, seed=seed)
  ref = _run(mvsa, batch)  # [B, 1, ...]
  out = _run(rel, batch if frames == 1 else _clip(batch))
  if frames == 2:
    out = jax.tree.map(lambda x: np.swapaxes(x, 0, 1) if x.ndim >= 2 and x.shape[:2] == (1, 2)
                       else x, out)
  if prompts == "random":
    assert out["aux"]["metric_valid"].any() and out["aux"]["transferred_prompt"].any()
  got, want = _pass0_rows(out, prelim=True), _pass0_rows(ref, prelim=False)
  errs = {k: float(np.max(np.abs(got[k] - want[k]))) for k in want}
  print(f"T={frames} prompts={prompts}: max abs errors vs MVSAnywhere " +
        ", ".join(f"{k} {v:.3g}" for k, v in errs.items()))
  for k in want:
    np.testing.assert_allclose(got[k], want[k], rtol=RTOL, atol=ATOL, err_msg=k)
  rec0, ref0 = out["aux"]["passes"][0], ref["aux"]["passes"][0]
  refined_moved = np.max(np.abs(rec0["depth_logits"][0] - rec0["prelim_logit"]))
  if prompts == "none":
    assert refined_moved == 0.0
    pass1 = ref["aux"]["passes"][1]["depth_range"][:, 0]  # [B, 2] MVSAnywhere per frame
    if frames == 1:
      np.testing.assert_allclose(out["depth_range"][:, 0], pass1, rtol=RTOL)
      np.testing.assert_allclose(out["depth"], ref["depth"], rtol=RTOL, atol=ATOL)
    else:
      clip_range = np.array([pass1[:, 0].min(), pass1[:, 1].max()])
      for t in range(2):
        np.testing.assert_allclose(out["depth_range"][t, 0], clip_range, rtol=RTOL)
    np.testing.assert_allclose(rec0["depth_scales"][0], ref0["depth_scales"][0], rtol=RTOL,
                               atol=ATOL)
  else:
    assert refined_moved > 1e-3  # the refiner's blend prior acts on prompts at init
  # VDA's temporal modules are the identity at init, bit for bit.
  dec = rec0["decoder"]
  for name in ("layer_3", "layer_4", "path_4", "path_3"):
    np.testing.assert_array_equal(dec[name + "_temporal"], dec[name], err_msg=name)


def test_a_scanned_template_gets_the_scanned_layout(converted):
  """`scan_blocks=True` templates (configs/release.py:size=full, configs/full.py): the same
  tensors, stacked per run of blocks as the model holds them."""
  from drivemvs_jax.convert import __main__ as convert_cli  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.convert import vit_dpt  # pylint: disable=g-import-not-at-top
  vf, _, (mvsa_cfg, per_block, _) = converted
  cfg = ml_collections.ConfigDict(mvsa_cfg.to_dict())
  cfg.scan_blocks = True
  shapes = convert_cli.template_variables(cfg, real=())
  got, report = convert_mvsa.convert_mvsanywhere_checkpoint(vf.params, template=shapes)
  assert report.missing == [] and report.unused == []
  want = vit_dpt.to_scanned_layout(per_block, cfg)
  flat_got, flat_want = common.flatten_tree(got), common.flatten_tree(want)
  flat_shapes = common.flatten_tree(shapes)
  assert set(flat_got) == set(flat_want) == set(flat_shapes)
  assert any("blocks_scan_" in "/".join(k) for k in flat_got)
  for k, v in flat_got.items():
    assert v.shape == flat_shapes[k].shape, k
    np.testing.assert_array_equal(v, flat_want[k], err_msg="/".join(k))
