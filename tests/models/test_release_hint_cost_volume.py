"""CostVolume(hints=True) vs the release's `ViewAgnosticFeatureVolumeManager(use_prompt_hints=
True)` (vectors R.9.6): volume with and without hints, planes, lowest cost, overall mask and
the hint MLP's per-plane input and output; a mutation check; the hints' zero init."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax.core import meta

from drivemvs_jax.convert import common
from drivemvs_jax.convert import mvsanywhere as convert_mvsa
from drivemvs_jax.convert import release as convert_release
from drivemvs_jax.models import cost_volume as cost_volume_lib
from drivemvs_jax.tools import parity

FILE = "release_hint_cost_volume_public.safetensors"
# About 10x the measured max |diff| (test_release_hint_cost_volume_parity; R.10 suggests
# 1e-4 + 1e-4 |ref| and planes 1e-6 relative): cost volumes and the hint MLP input / output
# <= 8.8e-6, planes 3.3e-7 relative; overall mask exact; lowest cost exact outside near ties
# (top-1 / top-2 within 1e-4).
TOL_CV = parity.Tol(9e-5, 0.0)
TOL_PLANES = parity.Tol(0.0, 4e-6)


def _args(vf):
  inp = vf.inputs
  b, n = inp["src_feats"].shape[:2]
  cur_depth = inp["prompt_hints/cur_depth_b1hw"][:, 0]  # [B, h, w] min-pooled reference
  src_depth = inp["prompt_hints/src_depth_bk1hw"][:, :, 0]  # [B, N, h, w] per source view
  # The hints read view 0 of `prompts` only; the source views' own prompts stay empty.
  prompts = np.concatenate([cur_depth[:, None], np.zeros_like(src_depth)], axis=1)
  args = (parity.nchw_to_nhwc(inp["cur_feats"]), parity.nchw_to_nhwc(inp["src_feats"]),
          inp["cur_invK"][:, :3, :3], inp["src_Ks"][:, :, :3, :3], inp["src_extrinsics"],
          inp["src_poses"], np.ones((b, n), bool), inp["min_depth"].reshape(b),
          inp["max_depth"].reshape(b))
  return args, prompts, src_depth


def _convert(params, template, hints=True):
  mapper = common.KeyMapper(params, template=template, source_name="hint cost volume")
  convert_mvsa.map_cost_volume(mapper)
  if hints:
    convert_release.map_hint_mlp(mapper, src_prefix="hint_mlp.", dst_prefix="")
  return mapper.finish(strict_unused=hints)


@pytest.fixture(scope="module")
def release(data_dir):
  vf = common.load_vector_file(data_dir / FILE)
  args, prompts, transferred = _args(vf)
  num_planes = int(vf.params["linear_ramp_1d11"].size)
  model = cost_volume_lib.CostVolume(num_planes, pacv=False, hints=True)
  plain = cost_volume_lib.CostVolume(num_planes, pacv=False)
  kw = dict(prompts=prompts, transferred_prompts=transferred)
  template = jax.eval_shape(lambda: model.init(jax.random.key(0), *args, **kw))
  variables, report = _convert(vf.params, template)
  fn = jax.jit(lambda v, *a, **k: model.apply(v, *a, return_metadata=True, **k))
  cost, aux = jax.tree.map(np.asarray, fn(variables, *args, **kw))
  plain_template = jax.eval_shape(lambda: plain.init(jax.random.key(0), *args))
  plain_vars, _ = _convert(vf.params, plain_template, hints=False)
  plain_cost, _ = jax.jit(plain.apply)(plain_vars, *args)
  return dict(vf=vf, args=args, kw=kw, model=model, fn=fn, template=template, report=report,
              cost=cost, aux=aux, plain_cost=np.asarray(plain_cost))


def _checks(vf, cost, aux, plain_cost=None):
  out = vf.outputs
  cost_ref = out["cost_volume"]
  checks = [parity.compare("cost_volume", np.moveaxis(cost, -1, 1), cost_ref, TOL_CV)]
  if plain_cost is not None:
    checks.append(parity.compare("cost_volume_without_hints", np.moveaxis(plain_cost, -1, 1),
                                 out["cost_volume_without_hints"], TOL_CV))
  checks.append(parity.compare("depth_planes_bd", aux["depth_planes"], out["depth_planes_bd"],
                               TOL_PLANES))
  top2 = np.sort(cost_ref, axis=1)[:, -2:]
  checks.append(parity.compare("lowest_cost_bhw", aux["lowest_cost"], out["lowest_cost_bhw"],
                               TOL_PLANES, where=(top2[:, 1] - top2[:, 0]) > parity.NEAR_TIE,
                               note="as a plane, near ties skipped"))
  checks.append(parity.exact("overall_mask_bhw", aux["overall_mask"].astype(np.float32),
                             out["overall_mask_bhw"]))
  num_planes = aux["hint_input"].shape[2]
  for d in range(num_planes):
    for ours, ref in (("hint_input", "hint_input_bkhw6"), ("hint_output", "hint_output_bkhw2")):
      checks.append(parity.compare(f"plane{d:02d}/{ref}", aux[ours][:, :, d],
                                   vf.intermediates[f"plane{d:02d}/{ref}"], TOL_CV))
  checks.append(parity.compare("plane08/mlp_input_bkhwc", aux["mlp_input"][:, :, 8],
                               vf.intermediates["plane08/mlp_input_bkhwc"],
                               parity.TOL["mlp_input"]))
  return checks


def test_release_hint_cost_volume_parity(release):
  """Measured max |diff| (XLA:CPU): cost_volume 4.1e-6 (|ref| <= 4.1), without hints 5.8e-6,
  hint input 8.8e-6 (|ref| <= 4.3), hint output 3.5e-6 (|ref| <= 1.6), planes rel 3.3e-7,
  mlp_input (plane 8) 4.0e-5; lowest cost exact as a plane outside near ties (2 pixels
  excluded), overall mask exact."""
  assert not release["report"].unused and not release["report"].missing
  checks = _checks(release["vf"], release["cost"], release["aux"], release["plain_cost"])
  print(parity.format_table("release hint cost volume", checks))
  parity.assert_checks("release hint cost volume", checks)
  # The hints matter in this file: the volumes with and without them differ.
  assert np.abs(release["cost"] - release["plain_cost"]).max() > 1e-2


def test_mutation_of_one_hint_weight_fails(release):
  vf = release["vf"]
  params = dict(vf.params)
  w = params["hint_mlp.net.2.weight"].copy()
  idx = np.unravel_index(np.argmax(np.abs(w)), w.shape)
  w[idx] *= 1.01
  params["hint_mlp.net.2.weight"] = w
  variables, _ = _convert(params, release["template"])
  cost, aux = jax.tree.map(np.asarray, release["fn"](variables, *release["args"],
                                                     **release["kw"]))
  checks = {c.name: c for c in _checks(vf, cost, aux)}
  assert not checks["cost_volume"].passed
  assert not checks["plane08/hint_output_bkhw2"].passed
  assert checks["plane08/hint_input_bkhw6"].passed  # upstream of the perturbed weight


def test_hints_at_init_are_the_identity_and_see_empty_prompts(release):
  """Zero-initialised `hint_out`: the plain volume at init. With no prompt at all the hint
  input is (s, w, -1, 0, -1, 0) (and None transferred prompts mean none)."""
  args, model = release["args"], release["model"]
  b, n = args[1].shape[:2]
  h, w = args[0].shape[1:3]
  empty = np.zeros((b, 1 + n, h, w), np.float32)
  variables = meta.unbox(jax.jit(lambda: model.init(jax.random.key(1), *args,
                                                   prompts=empty))())
  assert not np.any(np.asarray(variables["params"]["hint_out"]["kernel"]))
  cost, aux = jax.tree.map(np.asarray, release["fn"](variables, *args, prompts=empty))
  plain = cost_volume_lib.CostVolume(model.num_planes, pacv=False)
  plain_vars = {"params": {k: v for k, v in variables["params"].items()
                           if not k.startswith("hint_")}}
  plain_cost, _ = jax.jit(plain.apply)(plain_vars, *args)
  np.testing.assert_array_equal(cost, np.asarray(plain_cost))
  hint_in = aux["hint_input"]
  np.testing.assert_array_equal(hint_in[..., :2], aux["mlp_output"])
  np.testing.assert_array_equal(hint_in[..., 2:], np.broadcast_to(
      np.array([-1.0, 0.0, -1.0, 0.0], np.float32), hint_in[..., 2:].shape))


def test_hints_need_prompts(release):
  with pytest.raises(ValueError, match="needs prompts"):
    release["model"].init(jax.random.key(0), *release["args"])
