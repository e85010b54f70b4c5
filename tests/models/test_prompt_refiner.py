"""The output-space prompt refiner: parity with the release vectors (R.9.11), the pyramid and
init blend against a float64 numpy reference on a hand-built case, identity without prompts."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax.core import meta

from drivemvs_jax.convert import common
from drivemvs_jax.convert import prompt_refiner as convert_refiner
from drivemvs_jax.models import layers, prompt_refiner

LEVELS, KINDS = 7, 2
NUM_MAPS = LEVELS * KINDS


# ------------------------------------------------------------------------------------------
# float64 numpy reference (loops; PyTorch's float32 bilinear coordinates, see R.7)
# ------------------------------------------------------------------------------------------


def _np_avg_pool_ceil(x, cell):
  """avg_pool2d(cell, cell, ceil_mode=True) over [H, W]: in-bounds divisor."""
  h, w = x.shape
  oh, ow = -(-h // cell), -(-w // cell)
  out = np.zeros((oh, ow))
  for i in range(oh):
    for j in range(ow):
      out[i, j] = x[i * cell:(i + 1) * cell, j * cell:(j + 1) * cell].mean()
  return out


def _np_taps(in_size, out_size):
  # PyTorch computes the coordinates in float32: scale = in/out, src = scale (dst + .5) - .5.
  f32 = np.float32
  scale = f32(in_size) / f32(out_size)
  taps = []
  for dst in range(out_size):
    src = max(f32(0.0), scale * (f32(dst) + f32(0.5)) - f32(0.5))
    i0 = int(np.floor(src))
    i1 = min(i0 + 1, in_size - 1)
    lam = float(src) - i0
    taps.append((i0, i1, 1.0 - lam, lam))
  return taps


def _np_resize(x, out_hw):
  rows, cols = _np_taps(x.shape[0], out_hw[0]), _np_taps(x.shape[1], out_hw[1])
  out = np.zeros(out_hw)
  for i, (r0, r1, a0, a1) in enumerate(rows):
    for j, (c0, c1, b0, b1) in enumerate(cols):
      out[i, j] = (a0 * (b0 * x[r0, c0] + b1 * x[r0, c1])
                   + a1 * (b0 * x[r1, c0] + b1 * x[r1, c1]))
  return out


def _np_pyramid(residual, mask, levels):
  """(means, sqrt densities) [H, W, L] of one image."""
  means, dens = [], []
  for level in range(levels):
    cell = 2 ** level
    if cell == 1:
      mean, density = residual * mask, mask
    else:
      density = _np_avg_pool_ceil(mask, cell)
      mean = np.where(density > 0, _np_avg_pool_ceil(residual * mask, cell)
                      / np.maximum(density, 1e-6), 0.0)
      mean, density = _np_resize(mean, residual.shape), _np_resize(density, residual.shape)
    means.append(mean)
    dens.append(np.sqrt(density))
  return np.stack(means, -1), np.stack(dens, -1)


def _init(model, *args):
  return meta.unbox(jax.jit(model.init)(jax.random.key(0), *args))


# ------------------------------------------------------------------------------------------
# Parity with the release (R.9.11)
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def release(data_dir):
  vf = common.load_vector_file(data_dir / "release_prompt_refiner_public.safetensors")
  nhwc = lambda x: np.transpose(x, (0, 2, 3, 1))
  pred = vf.inputs["prediction_b1hw"][:, 0]
  feats = nhwc(vf.inputs["features_bchw"])
  prompts = nhwc(vf.inputs["prompts_b4hw"])  # [logit_cur, mask_cur, logit_tr, mask_tr]
  args = (pred, feats, prompts[..., 0::2], prompts[..., 1::2])
  model = prompt_refiner.PromptRefiner(hidden=vf.metadata["config"]["reduced_widths"][
      "prompt_refiner_hidden"])
  template = jax.eval_shape(model.init, jax.random.key(0), *args)
  variables, report = convert_refiner.convert_prompt_refiner(vf.params, template=template)
  refined, aux = jax.jit(model.apply)(variables, *args)
  return dict(vf=vf, nhwc=nhwc, refined=refined, aux=aux, report=report)


def test_release_parity(release):
  vf, nhwc, aux = release["vf"], release["nhwc"], release["aux"]
  assert not release["report"].unused and not release["report"].missing
  outside = ~vf.intermediates["fragile_density_mask_b1hw"][:, 0].astype(bool)
  assert outside.all()  # R.10: the public file has no fragile pixel
  # Measured max |diff|: refined 3.1e-6, correction 3.1e-6 (logits, |ref| <= 3.7);
  # pyramid means 4.8e-7, densities 6e-8; stem_input 5.7e-6 (|ref| <= 80); stem / blocks
  # 2.7e-5 (|ref| <= 35); head 3.8e-6; blend weights 1e-6. Tolerances about 10x that (R.10
  # suggests logits atol 1e-4, intermediates atol 1e-4 + rtol 1e-4).
  np.testing.assert_allclose(np.asarray(release["refined"])[outside],
                             vf.outputs["refined_b1hw"][:, 0][outside], rtol=0, atol=4e-5)
  np.testing.assert_allclose(np.asarray(aux["correction"])[outside],
                             vf.intermediates["correction_b1hw"][:, 0][outside], rtol=0,
                             atol=4e-5)
  close = lambda got, want: np.testing.assert_allclose(np.asarray(got), want, rtol=0,
                                                       atol=3e-4)
  for kind in range(KINDS):
    pyramid = nhwc(vf.intermediates[f"kind{kind}/pyramid_b14hw"])
    maps = slice(kind * LEVELS, (kind + 1) * LEVELS)
    close(aux["pyramid_means"][..., maps], pyramid[..., 0::2])
    close(aux["pyramid_densities"][..., maps], pyramid[..., 1::2])
    close(aux["residuals"][..., kind], vf.intermediates[f"kind{kind}/residual_b1hw"][:, 0])
  for ours, theirs in (("feature_proj", "feature_proj_out"), ("stem_input", "stem_input"),
                       ("stem_out", "stem_out"), ("block_0_out", "block0_out"),
                       ("block_3_out", "block3_out"), ("head_out", "head_out"),
                       ("blend_weights", "blend_weights")):
    close(aux[ours], nhwc(vf.intermediates[theirs]))
  # Which blends are masked is a discrete decision: identical.
  np.testing.assert_array_equal(np.asarray(aux["blend_weights"]) == 0,
                                nhwc(vf.intermediates["blend_weights"]) == 0)


def test_release_vectors_hit_the_residual_clip(release):
  # The set puts two prompts at +-13.8 to reach the +-8 clip; frame 2 has no cur prompt.
  residuals = np.asarray(release["aux"]["residuals"])
  assert np.abs(residuals).max() == 8.0
  assert not np.any(residuals[2, ..., 0])


# ------------------------------------------------------------------------------------------
# Hand-built exact case and init behaviour
# ------------------------------------------------------------------------------------------

H, W = 24, 40  # cells 16/32/64 overhang the border (ceil mode, in-bounds divisor)


def _hand_built():
  c = 0.3
  pred = np.full((1, H, W), c, np.float32)
  logits = np.zeros((1, H, W, KINDS), np.float32)
  masks = np.zeros((1, H, W, KINDS), np.float32)
  for (y, x, kind, value) in ((5, 7, 0, c + 0.25), (20, 33, 1, c - 0.5), (2, 38, 1, c + 12.0)):
    logits[0, y, x, kind] = value
    masks[0, y, x, kind] = 1.0
  feats = np.random.default_rng(0).standard_normal((1, H // 2, W // 2, 8)).astype(np.float32)
  return pred, feats, logits, masks


@pytest.fixture(scope="module")
def hand_built():
  args = _hand_built()
  model = prompt_refiner.PromptRefiner(hidden=16)
  return dict(args=args, model=model, variables=_init(model, *args))


def test_pyramid_and_init_blend_match_float64_reference(hand_built):
  pred, feats, logits, masks = hand_built["args"]
  model = hand_built["model"]
  refined, aux = jax.jit(model.apply)(hand_built["variables"], pred, feats, logits, masks)

  residual = np.clip((logits.astype(np.float64) - pred[..., None]) * masks, -8.0, 8.0)[0]
  assert residual[2, 38, 1] == 8.0  # the third prompt is clipped
  ref = [_np_pyramid(residual[..., k], masks[0, ..., k].astype(np.float64), LEVELS)
         for k in range(KINDS)]
  means = np.concatenate([m for m, _ in ref], -1)
  dens = np.concatenate([d for _, d in ref], -1)
  # Measured max |diff|: means 3.2e-7 (|ref| <= 8), densities 8e-9.
  np.testing.assert_allclose(np.asarray(aux["pyramid_means"])[0], means, rtol=0, atol=2e-6)
  np.testing.assert_allclose(np.asarray(aux["pyramid_densities"])[0], dens, rtol=0, atol=2e-7)
  # The coarsest level (one 64-px cell) is the plain mean of each kind's residuals.
  # (The prompt logits are float32, hence rtol 1e-7.)
  np.testing.assert_allclose(means[..., LEVELS - 1], 0.25, rtol=1e-7)
  np.testing.assert_allclose(means[..., 2 * LEVELS - 1], (8.0 - 0.5) / 2, rtol=1e-7)

  # At init the head outputs its bias: blend logits (-3, -2, -1, 0, 1, 1, 1) per kind, keep 0.
  bias = np.tile(np.minimum(np.linspace(-3.0, 3.0, LEVELS), 1.0), KINDS)
  blend = np.where(dens <= 0, -1e4, bias)
  logit_all = np.concatenate([blend, np.zeros(blend.shape[:-1] + (1,))], -1)
  weights = np.exp(logit_all - logit_all.max(-1, keepdims=True))
  weights /= weights.sum(-1, keepdims=True)
  correction = np.sum(weights[..., :NUM_MAPS] * means, -1)
  np.testing.assert_array_equal(np.asarray(aux["blend_weights"])[0] == 0, weights == 0)
  # Measured max |diff|: 5.7e-7 (|correction| <= 4.1).
  np.testing.assert_allclose(np.asarray(refined)[0], pred[0] + correction, rtol=0, atol=2e-6)
  assert np.abs(correction).min() > 0.01  # every pixel sees the coarse levels


@pytest.fixture(scope="module")
def no_prompts():
  """Random prediction, features and (unmasked, hence ignored) prompt logits, no masks; the
  init variables (unboxed) and one compiled apply."""
  rng = np.random.default_rng(1)
  pred = rng.normal(0.0, 2.0, (2, 16, 24)).astype(np.float32)
  feats = rng.standard_normal((2, 8, 12, 8)).astype(np.float32)
  logits = rng.normal(0.0, 3.0, (2, 16, 24, KINDS)).astype(np.float32)
  masks = np.zeros_like(logits)
  model = prompt_refiner.PromptRefiner(hidden=16)
  variables = jax.tree.map(np.asarray, _init(model, pred, feats, logits, masks))
  apply = jax.jit(lambda v: model.apply(v, pred, feats, logits, masks))
  return dict(pred=pred, variables=variables, apply=apply)


def test_identity_without_prompts_at_init(no_prompts):
  refined, aux = no_prompts["apply"](no_prompts["variables"])
  np.testing.assert_array_equal(np.asarray(refined), no_prompts["pred"])
  np.testing.assert_array_equal(np.asarray(aux["blend_weights"])[..., -1], 1.0)


def test_without_prompts_only_the_free_term_acts(no_prompts):
  rng = np.random.default_rng(2)
  variables = jax.tree.map(np.copy, no_prompts["variables"])
  head = variables["params"]["head_conv"]
  head["kernel"] = rng.normal(0.0, 0.3, head["kernel"].shape).astype(np.float32)
  head["bias"] = rng.normal(0.0, 1.0, head["bias"].shape).astype(np.float32)
  refined, aux = no_prompts["apply"](variables)
  free = np.asarray(aux["head_out"])[..., NUM_MAPS + 1]
  assert np.abs(free).max() > 0.1
  np.testing.assert_array_equal(np.asarray(refined), no_prompts["pred"] + free)
  np.testing.assert_array_equal(np.asarray(aux["blend_weights"])[..., :NUM_MAPS], 0.0)


def test_head_init_and_param_names(hand_built):
  params = hand_built["variables"]["params"]
  params = {"/".join(k): v for k, v in common.flatten_tree(params).items()}
  assert float(np.abs(params["head_conv/kernel"]).max()) == 0.0
  np.testing.assert_array_equal(params["head_conv/bias"],
                                [-3, -2, -1, 0, 1, 1, 1, -3, -2, -1, 0, 1, 1, 1, 0, 0])
  assert params["stem/kernel"].shape == (3, 3, 32 + 1 + 2 * NUM_MAPS, 16)
  assert params["feature_proj/kernel"].shape == (1, 1, 8, 32)


def test_bad_inputs_are_rejected():
  pred, feats, logits, masks = _hand_built()
  with pytest.raises(ValueError, match="hidden=12"):
    _init(prompt_refiner.PromptRefiner(hidden=12), pred, feats, logits, masks)
  with pytest.raises(ValueError, match=r"\[B,H,W,K\]"):
    _init(prompt_refiner.PromptRefiner(hidden=16), pred, feats, logits[..., :1], masks)


def test_gradients_flow_to_prediction_and_head(hand_built):
  pred, feats, logits, masks = hand_built["args"]
  model, variables = hand_built["model"], hand_built["variables"]

  def loss(params, p):
    refined, _ = model.apply({"params": params}, p, feats, logits, masks)
    return jnp.sum(jnp.sin(refined))

  g_params, g_pred = jax.jit(jax.grad(loss, argnums=(0, 1)))(variables["params"],
                                                             jnp.asarray(pred))
  assert float(jnp.abs(g_params["head_conv"]["kernel"]).max()) > 0
  assert np.all(np.isfinite(np.asarray(g_pred)))


# ------------------------------------------------------------------------------------------
# The layers the refiner added (layers.py)
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("in_hw,out_hw", [((2, 3), (24, 40)), ((1, 1), (5, 7)), ((16, 20),
                                                                                (32, 40))])
def test_resize_bilinear_to_size_matches_reference(in_hw, out_hw):
  x = np.random.default_rng(3).standard_normal(in_hw + (2,))
  got = np.asarray(layers.resize_bilinear_to_size(jnp.asarray(x, jnp.float32), out_hw))
  want = np.stack([_np_resize(x[..., c], out_hw) for c in range(2)], -1)
  np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)  # measured 3e-7


@pytest.mark.parametrize("cell", [2, 8, 16, 64])
def test_avg_pool_ceil_divides_by_the_in_bounds_pixels(cell):
  x = np.random.default_rng(4).standard_normal((24, 40, 1))
  got = np.asarray(layers.avg_pool_ceil(jnp.asarray(x, jnp.float32), cell))[..., 0]
  np.testing.assert_allclose(got, _np_avg_pool_ceil(x[..., 0], cell), rtol=0,
                             atol=1e-6)  # measured 8e-8


def test_dilated_conv_matches_direct_sum():
  rng = np.random.default_rng(5)
  x = rng.standard_normal((1, 9, 11, 3))
  k = rng.standard_normal((3, 3, 3, 2))
  conv = layers.Conv(2, 3, 1, 2, dilation=2, kernel_axes=None)
  got = np.asarray(conv.apply({"params": {"kernel": jnp.asarray(k, jnp.float32),
                                          "bias": jnp.zeros(2)}}, jnp.asarray(x, jnp.float32)))
  xp = np.pad(x, ((0, 0), (2, 2), (2, 2), (0, 0)))
  want = sum(np.einsum("bhwc,co->bhwo", xp[:, 2 * i:2 * i + 9, 2 * j:2 * j + 11], k[i, j])
             for i in range(3) for j in range(3))
  np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)  # measured 1.5e-6


class _FramewiseRefiner(nn.Module):
  """The model's remat path (drivemvs.py `_refine` with "decoder" in model.remat)."""
  frames: int
  remat: bool

  def setup(self):
    self.prompt_refiner = prompt_refiner.PromptRefiner(hidden=16)

  def __call__(self, *args):
    if self.remat:
      return layers.call_per_frame_remat(self.prompt_refiner, args, self.frames,
                                         fn=lambda mdl, a: mdl(*a))
    return self.prompt_refiner(*args)


@pytest.mark.heavy
def test_per_frame_remat_gives_the_same_params_outputs_and_gradients():
  rng = np.random.default_rng(6)
  bt, frames = 4, 2
  pred = rng.normal(0.0, 1.0, (bt, 16, 24)).astype(np.float32)
  feats = rng.standard_normal((bt, 8, 12, 8)).astype(np.float32)
  logits = rng.normal(0.0, 1.0, (bt, 16, 24, KINDS)).astype(np.float32)
  masks = (rng.random((bt, 16, 24, KINDS)) < 0.1).astype(np.float32)
  args = (pred, feats, logits, masks)
  plain, remat = _FramewiseRefiner(frames, False), _FramewiseRefiner(frames, True)
  variables = _init(plain, *args)
  shapes = lambda tree: jax.tree.map(lambda x: x.shape, tree)
  assert shapes(_init(remat, *args)) == shapes(variables)
  grad = lambda model: jax.jit(jax.value_and_grad(
      lambda v: jnp.sum(jnp.sin(model.apply(v, *args)[0]))))(variables)
  (value_plain, g_plain), (value_remat, g_remat) = grad(plain), grad(remat)
  np.testing.assert_allclose(float(value_remat), float(value_plain), rtol=1e-6)
  for a, b in zip(jax.tree.leaves(g_remat), jax.tree.leaves(g_plain)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------------------
# Our nearest-fill map (`nearest_fill=True`, not in the release)
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def with_fill():
  args = _hand_built()
  model = prompt_refiner.PromptRefiner(hidden=16, nearest_fill=True)
  variables = _init(model, *args)
  return dict(args=args, model=model, variables=variables,
              out=jax.jit(model.apply)(variables, *args))


def test_fill_map_is_the_nearest_prompt_residual(with_fill):
  """The fill map against a float64 brute-force nearest search over the hand-built prompts
  (a reference and a transferred return at one pixel: the reference's value wins there)."""
  pred, feats, logits, masks = with_fill["args"]
  refined, aux = with_fill["out"]
  pts = [(y, x, k) for y, x, k in zip(*np.nonzero(masks[0]))]
  yy, xx = np.mgrid[0:H, 0:W]
  d2 = np.stack([(yy - y) ** 2 + (xx - x) ** 2 for y, x, _ in pts], -1).astype(np.float64)
  nearest = np.argmin(d2, -1)
  fill = np.array([logits[0, y, x, k] for y, x, k in pts], np.float64)[nearest]
  residual = np.clip(fill - pred[0], -8.0, 8.0)
  np.testing.assert_allclose(np.asarray(aux["fill_distance"])[0], np.sqrt(d2.min(-1)), atol=1e-5)
  np.testing.assert_allclose(np.asarray(aux["pyramid_means"])[0, ..., NUM_MAPS], residual,
                             rtol=0, atol=1e-6)
  np.testing.assert_array_equal(np.asarray(aux["pyramid_densities"])[0, ..., NUM_MAPS], 1.0)
  # The release's maps are unchanged by the extra one.
  _, aux_plain = jax.jit(prompt_refiner.PromptRefiner(hidden=16).apply)(
      _init(prompt_refiner.PromptRefiner(hidden=16), pred, feats, logits, masks),
      pred, feats, logits, masks)
  np.testing.assert_array_equal(np.asarray(aux["pyramid_means"])[..., :NUM_MAPS],
                                np.asarray(aux_plain["pyramid_means"]))
  # At init (head kernel 0) the blend is the softmax of the head bias: the fill map's logit 0.
  dens = np.asarray(aux["pyramid_densities"])[0].astype(np.float64)
  means = np.asarray(aux["pyramid_means"])[0].astype(np.float64)
  bias = np.concatenate([np.tile(np.minimum(np.linspace(-3.0, 3.0, LEVELS), 1.0), KINDS), [0.0]])
  logit_all = np.concatenate([np.where(dens <= 0, -1e4, bias), np.zeros(dens.shape[:-1] + (1,))],
                             -1)
  weights = np.exp(logit_all - logit_all.max(-1, keepdims=True))
  weights /= weights.sum(-1, keepdims=True)
  np.testing.assert_allclose(np.asarray(refined)[0],
                             pred[0] + np.sum(weights[..., :-1] * means, -1), rtol=0, atol=2e-6)


def test_fill_map_takes_the_reference_return_where_both_kinds_have_one():
  pred, feats, logits, masks = _hand_built()
  logits[0, 5, 7, 1], masks[0, 5, 7, 1] = 0.3 - 2.0, 1.0  # a transferred return under the ref's
  model = prompt_refiner.PromptRefiner(hidden=16, nearest_fill=True)
  _, aux = jax.jit(model.apply)(_init(model, pred, feats, logits, masks), pred, feats, logits,
                                masks)
  assert float(np.asarray(aux["fill_logit"])[0, 5, 7]) == pytest.approx(0.3 + 0.25)
  assert float(np.asarray(aux["fill_logit"])[0, 6, 8]) == pytest.approx(0.3 + 0.25)


def test_fill_map_params_and_identity_without_prompts():
  pred, feats, logits, masks = _hand_built()
  model = prompt_refiner.PromptRefiner(hidden=16, nearest_fill=True)
  params = {"/".join(k): v for k, v in
            common.flatten_tree(_init(model, pred, feats, logits, masks)["params"]).items()}
  # Inputs: features, prediction, M = K*L + 1 means and densities, the distance feature.
  assert params["stem/kernel"].shape == (3, 3, 32 + 1 + 2 * (NUM_MAPS + 1) + 1, 16)
  np.testing.assert_array_equal(params["head_conv/bias"],
                                [-3, -2, -1, 0, 1, 1, 1, -3, -2, -1, 0, 1, 1, 1, 0, 0, 0])
  # Without any prompt the fill map is masked like the others: the refiner is the identity.
  rng = np.random.default_rng(7)
  p = rng.normal(0.0, 2.0, (2, 16, 24)).astype(np.float32)
  f = rng.standard_normal((2, 8, 12, 8)).astype(np.float32)
  lg = rng.normal(0.0, 3.0, (2, 16, 24, KINDS)).astype(np.float32)
  mk = np.zeros_like(lg)
  refined, aux = jax.jit(model.apply)(_init(model, p, f, lg, mk), p, f, lg, mk)
  np.testing.assert_array_equal(np.asarray(refined), p)
  assert np.all(np.isinf(np.asarray(aux["fill_distance"])))
  stem_in = np.asarray(aux["stem_input"])
  np.testing.assert_array_equal(stem_in[..., -1], 1.0)  # distance feature without prompts
