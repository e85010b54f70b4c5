"""The release's temporal DPT head: Video-Depth-Anything's motion modules (vectors R.9.10) and
`DPTHeadTemporal` with its x2 heads (R.9.9), against `TemporalLayer(use_motion=False)` and
`DPTHead(head_scales="release")`; the converters of convert/release.py."""
import functools

import flax.linen as nn
import jax
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import release
from drivemvs_jax.models import dpt
from drivemvs_jax.models import temporal
from drivemvs_jax.tools import parity

TOL = parity.Tol(1e-4, 1e-4)  # vectors R.10: component token/feature outputs, intermediates
LOGIT_TOL = parity.Tol(1e-4, 0.0)  # vectors R.10: log depths and logits (s0-s3)
HEADS = 8  # RELEASE §5.6: num_attention_heads=8 in every motion module
NUM_FRAMES = 6


def nhwc(x):
  return np.transpose(x, (0, 2, 3, 1))


def _layer(num_heads: int = HEADS) -> temporal.TemporalLayer:
  return temporal.TemporalLayer(num_heads=num_heads, use_motion=False)


def _ctx(frames: int, image_hw=(64, 96)) -> temporal.TemporalContext:
  # Without the motion embedding the layer reads only num_frames.
  return temporal.TemporalContext(num_frames=frames, image_hw=image_hw)


def _scale(params, path, factor):
  """A copy of the params tree with the leaf at `path` (a '/' path) multiplied by `factor`."""
  out = jax.tree.map(np.array, params)
  node = out
  *parents, leaf = path.split("/")
  for p in parents:
    node = node[p]
  node[leaf] = node[leaf] * np.float32(factor)
  return out


# ------------------------------------------------------------------------------------------
# One motion module (R.9.10).
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def motion(data_dir):
  vf = common.load_vector_file(data_dir / "release_motion_module_public.safetensors")
  b, c, f, h, w = vf.inputs["x_bcfhw"].shape
  # (b, C, T, h, w) -> our [B*T, h, w, C], frames of a clip contiguous.
  to_ours = lambda a: np.transpose(a, (0, 2, 3, 4, 1)).reshape(b * f, h, w, c)
  x = to_ours(vf.inputs["x_bcfhw"])
  layer, ctx = _layer(), _ctx(f)
  template = jax.eval_shape(layer.init, jax.random.key(0), x, ctx)
  variables, report = release.convert_motion_module(vf.params, template=template)
  apply = jax.jit(functools.partial(layer.apply, capture_intermediates=True))
  y, state = apply(variables, x, ctx)
  return dict(vf=vf, x=x, y=y, inter=state["intermediates"], variables=variables,
              report=report, apply=apply, ctx=ctx, to_ours=to_ours, shape=(b, c, f, h, w))


def _motion_checks(m, y, inter):
  vf, (b, c, f, h, w) = m["vf"], m["shape"]
  ref = vf.intermediates
  out = lambda *path: np.asarray(functools.reduce(lambda d, k: d[k], path, inter)["__call__"][0])
  per_frame = lambda a: np.asarray(a).reshape(b * f, h * w, c)  # [(b f), hw, C]
  # [(b h w), f, C] -> [(b f), hw, C]
  site_major = lambda a: np.swapaxes(np.asarray(a).reshape(b, h * w, f, c), 1, 2).reshape(
      b * f, h * w, c)
  checks = [parity.compare("y_bcfhw", y, m["to_ours"](vf.outputs["y_bcfhw"]), TOL),
            parity.compare("group_norm_out", out("norm"), nhwc(ref["group_norm_out"]), TOL),
            parity.compare("proj_in_out", per_frame(out("proj_in")), ref["proj_in_out"], TOL)]
  pe = temporal.sinusoidal_frame_embedding(f, c)
  for a in range(release.NUM_ATTENTION_BLOCKS):
    ln = out(f"attention_{a}", "norm")  # [b, T, hw, C]
    pos_encoded = np.swapaxes(ln + pe[None, :, None], 1, 2).reshape(b * h * w, f, c)
    checks += [
        parity.compare(f"attn{a}/layer_norm_out", per_frame(ln), ref[f"attn{a}/layer_norm_out"],
                       TOL),
        parity.compare(f"attn{a}/pos_encoded", pos_encoded, ref[f"attn{a}/pos_encoded"], TOL),
    ]
    for name in ("to_q", "to_k", "to_v"):
      checks.append(parity.compare(f"attn{a}/{name}", out(f"attention_{a}", name),
                                   ref[f"attn{a}/{name}"], TOL))
    checks.append(parity.compare(f"attn{a}/out", site_major(out(f"attention_{a}", "to_out")),
                                 ref[f"attn{a}/out"], TOL))
  checks += [
      parity.compare("ff_norm_out", per_frame(out("ff_norm")), ref["ff_norm_out"], TOL),
      parity.compare("ff_out", per_frame(out("ff")), ref["ff_out"], TOL),
      parity.compare("proj_out_out", per_frame(out("proj_out")), ref["proj_out_out"], TOL),
  ]
  return checks


def test_motion_module_matches_release(motion):
  assert motion["report"].unused == [] and motion["report"].missing == []
  checks = _motion_checks(motion, motion["y"], motion["inter"])
  assert sorted(c.name for c in checks) == sorted(
      ["y_bcfhw"] + list(motion["vf"].intermediates))
  # Measured max |diff|: y 2.4e-6, group_norm_out 7.2e-7, proj_in 9.5e-7, layer norms and
  # pos_encoded 1.2e-6, q/k/v 1.4e-6, attention out 1.4e-6, ff 1.4e-6, proj_out 2.9e-6.
  parity.assert_checks("release motion module", checks)


@pytest.mark.parametrize("path", ["attention_0/to_k/kernel", "ff/out/kernel"])
def test_motion_module_mutation_fails(motion, path):
  """One weight tensor 1% off must fail the comparison of the output."""
  params = _scale(motion["variables"]["params"], path, 1.01)
  y, _ = motion["apply"]({"params": params}, motion["x"], motion["ctx"])
  check = parity.compare("y_bcfhw", y, motion["to_ours"](motion["vf"].outputs["y_bcfhw"]), TOL)
  assert not check.passed, check


def test_motion_module_wrong_head_count_fails(motion):
  layer = _layer(num_heads=4)
  y = jax.jit(layer.apply)(motion["variables"], motion["x"], motion["ctx"])
  check = parity.compare("y_bcfhw", y, motion["to_ours"](motion["vf"].outputs["y_bcfhw"]), TOL)
  assert not check.passed, check


def test_motion_module_heads_and_eps_are_vdas(motion):
  """VDA's settings, read from the modules that run: 8 heads; GroupNorm(32 groups, eps 1e-6);
  every LayerNorm (2 attention blocks + the feed-forward) eps 1e-5; no q/k/v bias."""
  seen = []

  def record(next_fun, args, kwargs, context):
    mod = context.module
    if context.method_name == "__call__":
      seen.append((type(mod).__name__, mod.name, getattr(mod, "epsilon", None),
                   getattr(mod, "num_groups", None), getattr(mod, "num_heads", None),
                   getattr(mod, "use_bias", None)))
    return next_fun(*args, **kwargs)

  with nn.intercept_methods(record):
    jax.eval_shape(_layer().apply, motion["variables"], motion["x"], motion["ctx"])
  by_type = {}
  for kind, name, eps, groups, heads, bias in seen:
    by_type.setdefault(kind, []).append((name, eps, groups, heads, bias))
  assert by_type["GroupNorm"] == [("norm", 1e-6, 32, None, True)]
  assert sorted(by_type["LayerNorm"]) == [("ff_norm", 1e-5, None, None, True)] + [
      ("norm", 1e-5, None, None, True)] * 2
  assert [heads for _, _, _, heads, _ in by_type["TemporalAttentionBlock"]] == [HEADS] * 2
  biases = {name: bias for name, _, _, _, bias in by_type["Dense"]}
  assert biases["to_q"] is False and biases["to_k"] is False and biases["to_v"] is False
  assert biases["to_out"] is True and biases["proj_in"] is True


def test_frame_position_buffer_check(motion):
  sd = dict(motion["vf"].params)
  key = "temporal_transformer.transformer_blocks.0.attention_blocks.1.pos_encoder.pe"
  assert key in sd
  sd[key] = sd[key][:, :, ::-1].copy()  # not the 'ape' table
  with pytest.raises(ValueError, match="frame-position buffer"):
    release.convert_motion_module(sd)


# ------------------------------------------------------------------------------------------
# The whole DPTHeadTemporal (R.9.9).
# ------------------------------------------------------------------------------------------


def _release_head(config) -> dpt.DPTHead:
  d = config["reduced_widths"]["dpt"]
  return dpt.DPTHead(d["features"], tuple(d["out_channels"]), head_scales="release",
                     temporal_layer=functools.partial(temporal.TemporalLayer, num_heads=HEADS,
                                                      use_motion=False))


@pytest.fixture(scope="module")
def head(data_dir):
  vf = common.load_vector_file(data_dir / "release_temporal_dpt_head_public.safetensors")
  feats = [(vf.inputs[f"feat{i}/patch_tokens"], vf.inputs[f"feat{i}/cls_token"])
           for i in range(4)]
  patch_hw = tuple(int(v) for v in vf.inputs["patch_hw"])
  frames = int(vf.inputs["num_frames"])
  assert frames == NUM_FRAMES
  model = _release_head(vf.metadata["config"])
  ctx = _ctx(frames, (16 * patch_hw[0], 16 * patch_hw[1]))
  template = jax.eval_shape(lambda: model.init(jax.random.key(0), feats, patch_hw, ctx))
  variables, report = release.convert_temporal_dpt_head(vf.params, template=template)
  apply = jax.jit(lambda v, f: model.apply(v, f, patch_hw, ctx))
  out, aux = apply(variables, feats)
  return dict(vf=vf, feats=feats, patch_hw=patch_hw, variables=variables, report=report,
              apply=apply, out=out, aux=aux)


def _head_checks(vf, out, aux):
  checks = []
  for i in range(4):
    for kind, ours in (("log_depth_pred", "depth_logits"), ("sky_pred", "sky_logits")):
      name = f"{kind}_s{i}_b1hw"
      checks.append(parity.compare(name, out[ours][i], vf.outputs[name][:, 0], LOGIT_TOL))
  checks.append(parity.compare("decoder_features", aux["path_1"],
                               nhwc(vf.outputs["decoder_features"]), TOL))
  for name in sorted(vf.intermediates):
    checks.append(parity.compare(name, aux[name], nhwc(vf.intermediates[name]), TOL))
  return checks


def test_temporal_dpt_head_matches_release(head):
  vf = head["vf"]
  assert head["report"].unused == [] and head["report"].missing == []
  assert head["report"].skipped == sorted(
      k for k in vf.params if k.startswith("scratch.refinenet4.resConfUnit1."))
  checks = _head_checks(vf, head["out"], head["aux"])
  assert len(checks) == len(vf.outputs) + len(vf.intermediates)
  # Measured max |diff|: depth logits s0..s3 2.3e-6, 1.7e-6, 1.3e-6, 7.5e-7; sky logits
  # 1.9e-6 .. 7.5e-7; decoder_features (path_1) 1.2e-5; layer_3/4_temporal 2.9e-6;
  # path_4_temporal 7.4e-6, path_3_temporal 7.9e-6; path_2 1.0e-5.
  parity.assert_checks("release temporal DPT head", checks)


def test_release_head_sizes(head):
  """All four heads upsample x2: s_i at 16*patch/2^i (MVSAnywhere: 16, 4, 1, 1/4 x patch)."""
  ph, pw = head["patch_hw"]
  sizes = [tuple(x.shape[1:]) for x in head["out"]["depth_logits"]]
  assert sizes == [(16 * ph // 2 ** i, 16 * pw // 2 ** i) for i in range(4)]
  assert [dpt.DPTHead(head_scales="release").head_scale(i) for i in range(4)] == [2.0] * 4
  assert [dpt.DPTHead().head_scale(i) for i in range(4)] == [2.0, 1.0, 0.5, 0.25]
  with pytest.raises(ValueError, match="head_scales"):
    dpt.DPTHead(head_scales="x2").head_scale(0)


def test_temporal_dpt_head_mutation_fails(head):
  """Motion module 2 (on path_4) with to_v 1% off must fail downstream of it."""
  params = _scale(head["variables"]["params"], "temporal_2/attention_1/to_v/kernel", 1.01)
  out, aux = head["apply"]({"params": params}, head["feats"])
  checks = {c.name: c for c in _head_checks(head["vf"], out, aux)}
  assert checks["layer_4_temporal"].passed  # upstream: unchanged
  assert not checks["path_4_temporal"].passed
  assert not checks["log_depth_pred_s0_b1hw"].passed


def test_release_checkpoint_and_vda_layouts(head):
  vf, params = head["vf"], head["variables"]["params"]
  # A DriveMVS checkpoint: `depth_decoder.`; other parts are someone else's keys.
  sd = {f"depth_decoder.{k}": v for k, v in vf.params.items()}
  sd["cost_volume.hint_mlp.net.0.weight"] = np.zeros((16, 6), np.float32)
  variables, report = release.convert_temporal_dpt_head(sd, prefix="depth_decoder.")
  jax.tree.map(np.testing.assert_array_equal, variables["params"], params)

  # Video-Depth-Anything: `head.motion_modules.*` next to its own head and encoder.
  vda = {f"head.{k}": v for k, v in vf.params.items() if k.startswith("motion_modules.")}
  vda["head.scratch.output_conv1.weight"] = np.zeros((16, 32, 3, 3), np.float32)
  vda["pretrained.cls_token"] = np.zeros((1, 1, 40), np.float32)
  template = {"params": jax.tree.map(np.zeros_like, params)}
  for zero in (True, False):
    got, report = release.convert_vda_motion_modules(vda, template=template, dst="",
                                                     zero_proj_out=zero)
    got = got["params"]
    assert report.unused == []
    assert "pretrained.cls_token" in report.skipped
    assert report.missing and not any(m.startswith("params/temporal_") for m in report.missing)
    for i in range(4):
      want = dict(params[f"temporal_{i}"])
      if zero:  # the release's `load_temporal_weights` zeroes proj_out again
        want["proj_out"] = jax.tree.map(np.zeros_like, want["proj_out"])
      jax.tree.map(np.testing.assert_array_equal, got[f"temporal_{i}"], want)
    np.testing.assert_array_equal(got["projects_0"]["kernel"], 0.0)  # kept from the template
