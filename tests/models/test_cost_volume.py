"""View-agnostic cost volume: parity with MVSAnywhere's vectors, plus the static-pose branch.

Every `cost_volume_*.safetensors` in tests/data is checked (hidden variants use other sizes,
near-static and exactly static poses); sizes, planes and views are read from the file.
Tolerances and exclusions: vectors README §7, as `drivemvs_jax.tools.parity` applies them.
"""

import functools
import pathlib

import jax
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import mvsanywhere as convert_mvsa
from drivemvs_jax.models import cost_volume as cv
from drivemvs_jax.tools import parity as parity_tool

DATA_DIR = pathlib.Path(__file__).resolve().parents[1] / "data"
TOL = parity_tool.TOL
# Tighter than TOL["poses"]: the relative poses recomputed here from the file's own poses.
REL_POSE_TOL = parity_tool.Tol(1e-6, 1e-5)


def _vector_files():
  return sorted(DATA_DIR.glob("cost_volume_*.safetensors"))


def module_args(inputs):
  """The reference call's inputs in this port's layout (channels-last, 3x3 K)."""
  b, n = inputs["src_feats"].shape[:2]
  return (parity_tool.nchw_to_nhwc(inputs["cur_feats"]),
          parity_tool.nchw_to_nhwc(inputs["src_feats"]),
          inputs["cur_invK_matching"][:, :3, :3],
          inputs["src_K_matching"][:, :, :3, :3],
          inputs["src_cam_T_cur_cam"],
          inputs["cur_cam_T_src_cam"],
          np.ones((b, n), bool),
          inputs["min_depth"].reshape(b),
          inputs["max_depth"].reshape(b))


@functools.lru_cache(maxsize=None)
def _apply_fn(num_planes, plane_chunk=4, train=False):
  model = cv.CostVolume(num_planes=num_planes, plane_chunk=plane_chunk)
  return jax.jit(lambda v, *a: model.apply(v, *a, train=train, return_metadata=True))


@pytest.fixture(scope="module", params=_vector_files(), ids=lambda p: p.stem)
def parity(request):
  vf = common.load_vector_file(request.param)
  args = module_args(vf.inputs)
  num_planes = int(vf.params["linear_ramp_1d11"].size)
  model = cv.CostVolume(num_planes=num_planes)
  template = jax.eval_shape(lambda: model.init(jax.random.key(0), *args))
  variables, report = convert_mvsa.convert_cost_volume(vf.params, template=template)
  cost, aux = _apply_fn(num_planes)(variables, *args)
  return vf, args, variables, report, np.asarray(cost), jax.tree.map(np.asarray, aux)


@pytest.fixture(scope="module")
def checks(parity):
  """The parity tool's rows for the file: outputs and one per intermediate."""
  return parity_tool.cost_volume_checks(parity[0])


def _rows(checks, names):
  return [c for c in checks if c.name in names]


def test_converter_uses_every_tensor(parity):
  report = parity[3]
  assert report.unused == [] and report.missing == []


def test_cost_volume(checks):
  parity_tool.assert_checks("cost_volume", _rows(checks, ["cost_volume"]))


def test_depth_planes(checks):
  # (B, D, h, w) in the file, constant over pixels.
  parity_tool.assert_checks("depth_planes", _rows(checks, ["depth_planes"]))


def test_lowest_cost_outside_near_ties(parity):
  vf, _, _, _, _, aux = parity
  ref_cost = np.sort(vf.outputs["cost_volume"], axis=1)
  clear = (ref_cost[:, -1] - ref_cost[:, -2]) > parity_tool.NEAR_TIE
  assert clear.any()
  # A plane depth: equal up to the planes' own tolerance (an ulp of the ramp). Stricter than
  # the parity tool's row: no plane may change, not even in a near-stationary sample.
  check = parity_tool.compare("lowest_cost", aux["lowest_cost"], vf.outputs["lowest_cost"],
                              TOL["depth_planes_set"], where=clear)
  parity_tool.assert_checks("lowest_cost", [check])


def test_overall_mask_exact(parity):
  vf, _, _, _, _, aux = parity
  np.testing.assert_array_equal(aux["overall_mask"].astype(np.float32),
                                vf.outputs["overall_mask"])


def test_every_intermediate(parity, checks):
  vf = parity[0]
  assert vf.intermediates
  rows = _rows(checks, vf.intermediates)  # the tool raises on an unknown intermediate
  assert sorted(c.name for c in rows) == sorted(vf.intermediates)
  parity_tool.assert_checks("intermediates", rows)


def test_chunking_and_remat_do_not_change_the_result(parity):
  vf, args, variables, _, cost, _ = parity
  d = int(vf.params["linear_ramp_1d11"].size)
  # A chunk that does not divide D, and the training path (rematerialised).
  other, _ = _apply_fn(d, plane_chunk=3, train=True)(variables, *args)
  np.testing.assert_allclose(np.asarray(other), cost, atol=1e-6, rtol=0)


def test_exactly_static_poses(parity):
  """All relative poses identity: pose distances are 0 (divisor 1), rays coincide, no NaN."""
  vf, args, variables, _, _, _ = parity
  b, n = args[6].shape
  eye = np.broadcast_to(np.eye(4, dtype=np.float32), (b, n, 4, 4))
  static = list(args)
  static[3] = np.broadcast_to(np.linalg.inv(args[2])[:, None],
                              (b, n, 3, 3)).astype(np.float32)  # source K = reference K
  static[4] = static[5] = eye
  d = int(vf.params["linear_ramp_1d11"].size)
  cost, aux = _apply_fn(d)(variables, *static)
  meta = np.asarray(aux["mlp_input"])
  assert np.isfinite(np.asarray(cost)).all() and np.isfinite(meta).all()
  c = args[0].shape[-1]
  np.testing.assert_array_equal(meta[..., 2 * c + 11:], 0.0)  # pose channels 43-45
  np.testing.assert_allclose(meta[..., 2 * c + 4], 1.0, atol=1e-6)  # cosine of equal rays
  np.testing.assert_allclose(meta[..., 2 * c + 5:2 * c + 8], meta[..., 2 * c + 8:2 * c + 11],
                             atol=1e-6)
  # An identity warp: every plane samples each source feature map at its own pixel centres.
  np.testing.assert_allclose(meta[..., :c], np.broadcast_to(args[1][:, :, None], meta.shape[:-1]
                                                            + (c,)), atol=1e-4)
  planes = np.asarray(aux["depth_planes"])
  dmin, dmax = args[7], args[8]
  z_norm = (planes[:, None, :, None, None] + 1e-8 - dmin[:, None, None, None, None]) / dmax[
      :, None, None, None, None]
  np.testing.assert_allclose(meta[..., 2 * c + 1], np.broadcast_to(z_norm, meta.shape[:-1]),
                             atol=1e-6)


def test_pose_distance_normalisation_closed_form():
  rng = np.random.default_rng(0)
  angle = 0.3
  rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                  [0, 0, 1]])
  poses = np.tile(np.eye(4), (1, 3, 1, 1))
  poses[0, 0, :3, :3] = rot
  poses[0, 1, :3, 3] = [0.3, 0.4, 0.0]
  poses[0, 2, :3, 3] = rng.normal(size=3) * 10  # a padded view with a huge baseline
  combined, r, t = (np.asarray(x) for x in cv.pose_distance(poses.astype(np.float32)))
  r_want = np.sqrt(2 * (1 - (1 + 2 * np.cos(angle)) / 3))
  np.testing.assert_allclose(r[0, :2], [r_want, 0.0], atol=1e-6)
  np.testing.assert_allclose(t[0, :2], [0.0, 0.5], atol=1e-6)
  valid = np.array([[True, True, False]])
  norm_t = np.asarray(cv._normalize_over_views(t, valid))
  np.testing.assert_allclose(norm_t[0, :2], [0.0, 1.0], atol=1e-6)  # padded view ignored
  zeros = np.zeros((1, 2), np.float32)
  np.testing.assert_array_equal(cv._normalize_over_views(zeros, np.ones((1, 2), bool)), zeros)


def test_bad_inputs_name_the_argument(parity):
  _, args, variables, _, _, _ = parity
  model = cv.CostVolume(num_planes=4)
  bad = list(args)
  bad[3] = args[3][:, :, :2]
  with pytest.raises(ValueError, match="src_K"):
    jax.eval_shape(lambda: model.apply(variables, *bad))
  with pytest.raises(ValueError, match="prompts"):
    jax.eval_shape(lambda: cv.CostVolume(num_planes=4, pacv=True).init(
        jax.random.key(0), *args))


@pytest.mark.parametrize("path", sorted(DATA_DIR.glob("full_model_*.safetensors")),
                         ids=lambda p: p.stem)
def test_full_model_pass0_encoder_and_cost_volume(path):
  """Composition at the full model's sizes: images -> matching features -> pass-0 volume,
  with the relative poses computed from cam_T_world as DepthModel.forward does (float32)."""
  from drivemvs_jax.models import matching_encoder as me  # pylint: disable=g-import-not-at-top
  vf = common.load_vector_file(path)
  inp, inter = vf.inputs, vf.intermediates
  b, n = inp["src_images"].shape[:2]
  images = np.concatenate([inp["cur_image"][:, None], inp["src_images"]], axis=1)
  images = parity_tool.nchw_to_nhwc(images.reshape((b * (1 + n),) + images.shape[2:]))
  enc_vars, report = convert_mvsa.convert_matching_encoder(vf.params, prefix="matching_model.")
  assert report.unused == []
  # The reference runs the encoder one image at a time; in eval mode that is the same maths.
  feats = np.asarray(jax.jit(me.MatchingEncoder().apply)(enc_vars, images))
  feats = feats.reshape((b, 1 + n) + feats.shape[1:])
  checks = [parity_tool.compare(name, got, parity_tool.nchw_to_nhwc(inter[name]),
                                TOL["matching_feats"])  # as the parity tool's full-model run
            for name, got in (("matching_feats_cur", feats[:, 0]),
                              ("matching_feats_src", feats[:, 1:]))]

  src_T_ref = np.einsum("bnij,bjk->bnik", inp["src_cam_T_world"], inp["cur_world_T_cam"])
  ref_T_src = np.einsum("bij,bnjk->bnik", inp["cur_cam_T_world"], inp["src_world_T_cam"])
  checks.append(parity_tool.compare("src_cam_T_cur_cam", src_T_ref, inter["src_cam_T_cur_cam"],
                                    REL_POSE_TOL))
  checks.append(parity_tool.compare("cur_cam_T_src_cam", ref_T_src, inter["cur_cam_T_src_cam"],
                                    REL_POSE_TOL))
  d = int(vf.params["cost_volume.linear_ramp_1d11"].size)
  cv_vars, _ = convert_mvsa.convert_cost_volume(vf.params, prefix="cost_volume.")
  model = cv.CostVolume(num_planes=d)
  cost, aux = jax.jit(model.apply)(
      cv_vars, feats[:, 0], feats[:, 1:], inp["cur_invK_matching"][:, :3, :3],
      inp["src_K_matching"][:, :, :3, :3], src_T_ref.astype(np.float32),
      ref_T_src.astype(np.float32), np.ones((b, n), bool),
      inter["pass0/min_depth"].reshape(b), inter["pass0/max_depth"].reshape(b))
  # TOL["full_cost_volume"]: 2e-4 (10x the measured 1.6e-5), or README §7's 1e-2 for a
  # near-stationary sample (largest baseline below 1 cm), whose reprojection is ill-conditioned
  # even in the float32 reference.
  baseline = np.linalg.norm(ref_T_src[..., :3, 3], axis=-1).max(axis=1)  # [B]
  checks.append(parity_tool.compare("pass0/cost_volume", np.transpose(cost, (0, 3, 1, 2)),
                                    inter["pass0/cost_volume"], TOL["full_cost_volume"],
                                    stationary=baseline < parity_tool.NEAR_STATIONARY_M))
  checks.append(parity_tool.compare("pass0/depth_planes", aux["depth_planes"],
                                    inter["pass0/depth_planes"], TOL["depth_planes_set"]))
  checks.append(parity_tool.exact("pass0/overall_mask",
                                  np.asarray(aux["overall_mask"]).astype(np.float32),
                                  inter["pass0/overall_mask"]))
  parity_tool.assert_checks(f"{path.stem}: encoder and pass-0 cost volume", checks)


def test_logs_taken_outside_the_plane_loop_equal_the_per_plane_cost_bit_for_bit():
  # The plane loop reads the prompts' logs precomputed (cv.safe_log) and one log per plane
  # (cv._plane_log): the absolute costs must be the per-pixel formula's exactly.
  seed = 7
  rng = np.random.default_rng(seed)
  depth = rng.uniform(0.2, 90.0, (3,)).astype(np.float32)  # one plane per sample
  prompt = np.where(rng.random((3, 2, 5, 6)) < 0.4, rng.uniform(0.5, 80.0, (3, 2, 5, 6)),
                    0.0).astype(np.float32)
  valid = prompt > 0
  direct = cv.absolute_log_cost(depth[:, None, None, None], prompt, valid)
  hoisted = cv.log_cost_from_logs(cv._plane_log(depth, valid),  # pylint: disable=protected-access
                                  cv.safe_log(prompt, valid), valid)
  np.testing.assert_array_equal(np.asarray(hoisted), np.asarray(direct), err_msg=f"seed {seed}")
  expected = np.where(valid, np.abs(np.log(depth[:, None, None, None].astype(np.float64))
                                    - np.log(np.where(valid, prompt, 1.0))), cv.ABSENT_COST)
  np.testing.assert_allclose(np.asarray(direct), expected, rtol=0, atol=1e-6)
