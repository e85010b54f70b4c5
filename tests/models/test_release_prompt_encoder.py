"""PromptEncoder(style="release") vs the release's `SparsePromptPatchEmbed` (vectors R.9.7),
the release encoding `normalized_log_prompt` in closed form, and a mutation check."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import release as convert_release
from drivemvs_jax.geometry import depth_bins
from drivemvs_jax.models import prompt_encoder as pe
from drivemvs_jax.tools import parity

FILE = "release_prompt_encoder_public.safetensors"
TOL = parity.Tol(1e-4, 1e-4)  # vectors R.10: component token/feature outputs, intermediates
NUM_STAGES = 4


def _model(vf):
  channels = tuple(vf.metadata["config"]["reduced_widths"]["prompt_encoder_channels"])
  embed = vf.outputs["tokens"].shape[-1]
  return pe.PromptEncoder(embed, stage_channels=channels, style="release")


def _convert(vf, model, x, mask, params=None):
  template = jax.eval_shape(lambda: model.init(jax.random.key(0), x, mask, method="encode"))
  mapper = common.KeyMapper(vf.params if params is None else params, template=template,
                            source_name="prompt embed")
  convert_release.map_prompt_embed(mapper, src_prefix="", dst_prefix="")
  return mapper.finish(strict_unused=True)


@pytest.fixture(scope="module")
def release(data_dir):
  vf = common.load_vector_file(data_dir / FILE)
  x = parity.nchw_to_nhwc(vf.inputs["x_b4hw"])
  mask = vf.inputs["mask_b1hw"][:, 0]
  model = _model(vf)
  variables, report = _convert(vf, model, x, mask)
  fn = jax.jit(lambda v, x, m: model.apply(v, x, m, method="encode",
                                           mutable=["intermediates"]))
  (tokens, token_mask), state = fn(variables, x, mask)
  inter = jax.tree.map(lambda a: np.asarray(a[0]) if isinstance(a, tuple) else np.asarray(a),
                       state["intermediates"], is_leaf=lambda a: isinstance(a, tuple))
  return dict(vf=vf, x=x, mask=mask, model=model, fn=fn, report=report,
              tokens=np.asarray(tokens), token_mask=np.asarray(token_mask), inter=inter)


def _checks(vf, tokens, token_mask, inter):
  ref, nhwc = vf.intermediates, parity.nchw_to_nhwc
  checks = [parity.compare("tokens", tokens, vf.outputs["tokens"], TOL),
            parity.exact("token_mask", token_mask.astype(np.float32), vf.outputs["token_mask"])]
  if inter is None:
    return checks
  checks.append(parity.compare("stem_out", inter["stage0"]["act1"], nhwc(ref["stem_out"]), TOL))
  for s in range(NUM_STAGES - 1):  # the release's stage s is our stage s + 1
    ours = inter[f"stage{s + 1}"]
    checks += [
        parity.compare(f"stage{s}/input_pooled", inter[f"pooled{s}"],
                       nhwc(ref[f"stage{s}/input_pooled"]), TOL),
        parity.compare(f"stage{s}/conv1_out", ours["act0"], nhwc(ref[f"stage{s}/conv1_out"]),
                       TOL),
        parity.compare(f"stage{s}/conv2_out", ours["act1"], nhwc(ref[f"stage{s}/conv2_out"]),
                       TOL)]
  for s in range(NUM_STAGES):
    checks.append(parity.exact(f"pooled_mask_{s}", inter[f"pooled_valid{s}"].astype(np.float32),
                               ref[f"pooled_mask_{s}"][:, 0]))
  checks += [
      parity.compare("proj_input_pooled", inter[f"pooled{NUM_STAGES - 1}"],
                     nhwc(ref["proj_input_pooled"]), TOL),
      parity.compare("proj_out", inter["proj_out"], nhwc(ref["proj_out"]), TOL),
      parity.compare("token_ln_out", inter["token_norm_out"], ref["token_ln_out"], TOL),
      parity.compare("sincos_pos_embed", inter["pos_embed"][None], ref["sincos_pos_embed"][None],
                     TOL)]
  return checks


def test_release_prompt_encoder_parity(release):
  """Measured max |diff| (XLA:CPU): tokens 1.8e-5 (|ref| <= 4.4), stem_out 3.6e-6 (|ref| <=
  5.6), stage activations <= 1.1e-4 (stage0/conv2_out, |ref| <= 24; max rel 8e-4 at small
  values), proj_out 1.8e-5, token_ln_out 1.8e-5, pos embed 6e-8; pooled and token masks exact.
  R.10: atol 1e-4 + rtol 1e-4, masks exact."""
  assert not release["report"].unused and not release["report"].missing
  checks = _checks(release["vf"], release["tokens"], release["token_mask"], release["inter"])
  print(parity.format_table("release prompt encoder", checks))
  parity.assert_checks("release prompt encoder", checks)
  # Frame 2 has no cur prompt and one transferred sample: exactly one valid token.
  assert release["token_mask"][2].sum() == 1


def test_mutation_of_one_weight_fails(release):
  """A 1% change of one stage-1 conv weight must fail the token comparison."""
  vf = release["vf"]
  params = dict(vf.params)
  w = params["stage1.0.conv.weight"].copy()
  idx = np.unravel_index(np.argmax(np.abs(w)), w.shape)
  w[idx] *= 1.01
  params["stage1.0.conv.weight"] = w
  variables, _ = _convert(vf, release["model"], release["x"], release["mask"], params)
  (tokens, token_mask), _ = release["fn"](variables, release["x"], release["mask"])
  checks = _checks(vf, np.asarray(tokens), np.asarray(token_mask), None)
  assert not checks[0].passed and checks[1].passed


def test_call_with_metres_equals_encode_of_release_channels(release):
  """`__call__` (metres, transfer=True) = `encode(release_prompt_channels(...))`."""
  rng = np.random.default_rng(0)
  b, h, w = release["mask"].shape
  cur = np.where(rng.random((b, h, w)) < 0.05, rng.uniform(0.5, 90.0, (b, h, w)), 0.0)
  tr = np.where(rng.random((b, h, w)) < 0.05, rng.uniform(0.5, 90.0, (b, h, w)), 0.0)
  cur[2] = 0.0
  cur, tr = cur.astype(np.float32), tr.astype(np.float32)
  ranges = np.array([[1.9, 86.1], [2.0, 60.0], [0.5, 150.0]], np.float32)
  model = release["model"].clone(transfer=True)
  variables, _ = _convert(release["vf"], model, release["x"], release["mask"])
  got, got_valid = jax.jit(model.apply)(variables, cur, ranges, transferred=tr)
  encoded, union = pe.release_prompt_channels(cur, tr, ranges)
  want, want_valid = release["fn"](variables, encoded, union)[0]
  # Two compilations: float32 reassociation only.
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(np.asarray(got_valid), np.asarray(want_valid))
  assert np.asarray(union)[2].any() and not np.asarray(encoded)[2, ..., 1].any()


def test_normalized_log_prompt_closed_form():
  d_min, d_max = np.float32(2.0), np.float32(50.0)
  depth = np.array([0.0, 1.0, 2.0, 10.0, 50.0, 80.0, np.nan], np.float32)
  mask = np.array([0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0], np.float32)
  got = np.asarray(depth_bins.normalized_log_prompt(depth, mask, d_min, d_max))
  p = (np.log(np.clip(depth[1:6].astype(np.float64), 2.0, 50.0)) - np.log(2.0)) / np.log(25.0)
  # The clip bounds are float32 (1 - 1e-6 rounds to 1 - 1.013e-6), as in torch.
  p = np.clip(p.astype(np.float32), np.float32(1e-6), np.float32(1 - 1e-6)).astype(np.float64)
  np.testing.assert_allclose(got[1:6], np.log(p / (1 - p)), rtol=1e-5, atol=1e-4)
  assert got[0] == 0.0 and got[6] == 0.0
  assert abs(got[1] - np.log(1e-6 / (1 - 1e-6))) < 1e-3  # below the range: clamped to d_min
  # Gradients stay finite where masked (NaN depth) and at the clamps.
  g = jax.grad(lambda d: jnp.sum(depth_bins.normalized_log_prompt(d, mask, d_min, d_max)))(
      jnp.asarray(depth))
  assert np.all(np.isfinite(np.asarray(g)))


def test_release_coordinates_and_embedding():
  coords = pe.linspace_coordinates(3, 5)
  np.testing.assert_array_equal(coords[:, 0, 0], [-1.0, 0.0, 1.0])
  np.testing.assert_allclose(coords[0, :, 1], [-1.0, -0.5, 0.0, 0.5, 1.0])
  emb = pe.sincos_pos_embed_2d(2, 3, 8, unit_positions=True)
  omega = 1.0 / 10000.0 ** (np.arange(2) / 2)
  # token (row 1, col 2) = index 5: row position 1.0, column position 1.0.
  np.testing.assert_allclose(emb[5], np.concatenate([np.sin(omega), np.cos(omega)] * 2),
                             atol=1e-6)
  # token (row 0, col 1): row 0, column 0.5.
  np.testing.assert_allclose(emb[1, 4:], np.concatenate([np.sin(omega / 2), np.cos(omega / 2)]),
                             atol=1e-6)
  with pytest.raises(ValueError, match="style"):
    pe.PromptEncoder(8, style="other").init(jax.random.key(0), np.zeros((1, 16, 16), np.float32),
                                             np.array([[1.0, 10.0]], np.float32))
