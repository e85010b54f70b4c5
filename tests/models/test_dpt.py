"""MVSAnywhere DPT head parity with the reference vectors, converter and the temporal hook.

The patch grid and widths come from each vector file (hidden variants run too when present).
Outputs and intermediates are compared by `drivemvs_jax.tools.parity` (`parity.TOL`).
"""
import pathlib
import types
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.models import dpt
from drivemvs_jax.tools import parity

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
DPT_FILES = sorted(DATA.glob("dpt_head_*.safetensors"))


def _head(config, **kw):
  d = config["dpt"]
  return dpt.DPTHead(d["features"], tuple(d["out_channels"]), **kw)


def _inputs(vf):
  feats = [(vf.inputs[f"feat{i}/patch_tokens"], vf.inputs[f"feat{i}/cls_token"])
           for i in range(4)]
  patch_hw = tuple(int(v) for v in vf.inputs["patch_hw"])
  return feats, patch_hw


@pytest.fixture(scope="module", params=DPT_FILES, ids=lambda p: p.stem)
def head(request):
  vf = common.load_vector_file(request.param)
  model = _head(vf.metadata["config"])
  feats, patch_hw = _inputs(vf)
  template = jax.eval_shape(lambda: model.init(jax.random.key(0), feats, patch_hw))
  params, report = vit_dpt.convert_dpt_head(vf.params, template=template)
  out, aux = jax.jit(lambda p, f: model.apply({"params": p}, f, patch_hw))(params, feats)
  return types.SimpleNamespace(vf=vf, model=model, params=params, report=report, out=out,
                               aux=aux, feats=feats, patch_hw=patch_hw)


@pytest.fixture(scope="module")
def checks(head):
  """The parity tool's rows for the file: depth / sky logits and one per intermediate."""
  return parity.dpt_head_checks(head.vf)


def test_dpt_outputs_match_reference(checks):
  names = [f"{kind}_s{i}_b1hw" for i in range(4) for kind in ("log_depth_pred", "sky_pred")]
  rows = [c for c in checks if c.name in names]
  assert sorted(c.name for c in rows) == sorted(names)
  parity.assert_checks("dpt outputs", rows)


def test_dpt_output_sizes_follow_patch_grid(head):
  ph, pw = head.patch_hw
  sizes = [tuple(x.shape[1:]) for x in head.out["depth_logits"]]
  assert sizes == [(16 * ph, 16 * pw), (4 * ph, 4 * pw), (ph, pw), (ph // 4, pw // 4)]


def test_dpt_intermediates_match_reference(head, checks):
  names = sorted(head.vf.intermediates)
  assert any(n.startswith("layer_1") for n in names)  # ConvTranspose orientation pin
  rows = [c for c in checks if c.name in head.vf.intermediates]  # `__sampleN`: element N only
  assert sorted(c.name for c in rows) == names
  parity.assert_checks("dpt intermediates", rows)


def test_dpt_converter_report(head):
  assert head.report.unused == [] and head.report.missing == []
  assert head.report.skipped == sorted(
      k for k in head.vf.params if k.startswith("scratch.refinenet4.resConfUnit1."))


def test_dpt_converter_depth_anything_v2_head(head):
  # A DA-V2 checkpoint: `depth_head.` prefix, its own output_conv* head, no MVSA heads.
  sd = {f"depth_head.{k}": v for k, v in head.vf.params.items()
        if not k.startswith(("output_convs.", "sky_convs."))}
  sd["depth_head.scratch.output_conv1.weight"] = np.zeros((8, 16, 3, 3), np.float32)
  sd["depth_head.scratch.output_conv2.0.bias"] = np.zeros((32,), np.float32)
  sd["pretrained.cls_token"] = np.zeros((1, 1, 4), np.float32)  # other part: not reported
  template = {"params": head.params}
  params, report = vit_dpt.convert_dpt_head(sd, template=template)
  assert report.unused == []
  assert "depth_head.scratch.output_conv1.weight" in report.skipped
  assert all(m.startswith(("params/output_convs_", "params/sky_convs_"))
             for m in report.missing) and len(report.missing) == 8 * 6
  np.testing.assert_array_equal(params["projects_2"]["kernel"],
                                head.params["projects_2"]["kernel"])


# --------------------------------------------------------------------------------------------
# Temporal hook.
# --------------------------------------------------------------------------------------------


class _ZeroTemporal(nn.Module):
  """x + Dense_zero(x): a stand-in for a zero-initialised temporal layer; records shapes."""
  record: Callable[[tuple], None]

  @nn.compact
  def __call__(self, x, ctx):
    self.record((self.name, x.shape, ctx))
    return x + nn.Dense(x.shape[-1], kernel_init=nn.initializers.zeros)(x)


def test_temporal_hook_points_and_identity_at_zero_init(head):
  seen = []
  config = head.vf.metadata["config"]
  model = _head(config, temporal_layer=lambda name: _ZeroTemporal(seen.append, name=name))
  variables = jax.eval_shape(
      lambda: model.init(jax.random.key(0), head.feats, head.patch_hw, temporal_ctx="ctx"))
  ph, pw = head.patch_hw
  oc, f = config["dpt"]["out_channels"], config["dpt"]["features"]
  b = head.feats[0][0].shape[0]
  assert [(n, s) for n, s, _ in seen] == [
      ("temporal_0", (b, ph, pw, oc[2])),
      ("temporal_1", (b, (ph + 1) // 2, (pw + 1) // 2, oc[3])),
      ("temporal_2", (b, ph, pw, f)),
      ("temporal_3", (b, 2 * ph, 2 * pw, f)),
  ]
  assert all(ctx == "ctx" for _, _, ctx in seen)
  # The head's own params are unchanged by the hook; zero-init temporal layers are identity.
  params = dict(head.params)
  for i in range(4):
    tp = variables["params"][f"temporal_{i}"]
    params[f"temporal_{i}"] = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), tp)
  assert set(params) == set(variables["params"])
  out, _ = jax.jit(lambda p, fe: model.apply({"params": p}, fe, head.patch_hw))(params,
                                                                                 head.feats)
  for i in range(4):
    np.testing.assert_allclose(np.asarray(out["depth_logits"][i]),
                               np.asarray(head.out["depth_logits"][i]), atol=1e-6)
