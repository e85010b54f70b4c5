"""Real PyTorch weight files, written with torch, read by the converters, checked for parity.

Each test writes the file a user would download, in the layout the public checkpoint has
(REFERENCE §11.4, §14; vectors README §5), filled with the reference vectors' tensors, then
reads it with `common.load_state_dict` (the CLI's reader) and checks the converted weights on
the model against the vectors' outputs at the parity tool's tolerances (`parity.TOL`):

* DINOv2 hub `dinov2_vits14_pretrain.pth`: a flat state dict without prefix;
* Depth-Anything-V2 `depth_anything_v2_vits.pth`: a flat dict, `pretrained.*` (the ViT) and
  `depth_head.*` (DPT, with DA-V2's own `scratch.output_conv*` head that MVSAnywhere drops);
* antialiased-cnns `resnet18_lpf4_finetune.pth.tar`: the ImageNet trainer's dict (`epoch`,
  `arch`, `state_dict`, `best_acc1`, `optimizer`);
* MVSAnywhere `mvsanywhere_hero.ckpt`: a Lightning checkpoint, `state_dict` beside the trainer
  state and `hyper_parameters` holding a pickled `Options` of a module that is not importable
  here (the reader's stub unpickler), plus the loss helpers' buffers and the int64
  `num_batches_tracked` counters the vectors leave out.

They need torch (`pip install drivemvs_jax[torch]`): marked `torch` and skipped without it.
CI runs them in a second pytest call with the extra installed (`.ci/run`).
"""
import collections
import dataclasses
import pathlib
import sys
import types

import jax
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import mvsanywhere as convert_mvsa
from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.models import matching_encoder as me
from drivemvs_jax.tools import parity

pytestmark = pytest.mark.torch
torch = pytest.importorskip("torch")

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"


def _vectors(name: str) -> common.VectorFile:
  return common.load_vector_file(DATA / f"{name}_public.safetensors")


def _tensors(arrays):
  """{name: torch tensor} in an OrderedDict, as `nn.Module.state_dict()` returns."""
  return collections.OrderedDict((k, torch.from_numpy(np.array(v))) for k, v in arrays.items())


def _save(obj, path: pathlib.Path) -> pathlib.Path:
  torch.save(obj, path)
  return path


def _assert_same_arrays(got, want):
  assert sorted(got) == sorted(want)
  for k in want:
    assert got[k].dtype == np.float32, k
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_dinov2_hub_pth(tmp_path):
  vf = _vectors("dinov2")
  hub = {k.removeprefix("model."): v for k, v in vf.params.items()}
  path = _save(_tensors(hub), tmp_path / "dinov2_vits14_pretrain.pth")
  sd = common.load_state_dict(path)
  _assert_same_arrays(sd, hub)
  # The parity tool's DINOv2 run on the file's weights (prefix '' detected).
  parity.assert_checks("dinov2 from a hub .pth",
                       parity.dinov2_checks(dataclasses.replace(vf, params=sd)))


def test_depth_anything_v2_pth(tmp_path):
  dino, dpt_vf = _vectors("dinov2"), _vectors("dpt_head")
  mvsa_heads = ("output_convs.", "sky_convs.")  # MVSAnywhere's own; DA-V2 has other heads
  file = {"pretrained." + k.removeprefix("model."): v for k, v in dino.params.items()}
  file.update({"depth_head." + k: v for k, v in dpt_vf.params.items()
               if not k.startswith(mvsa_heads)})
  rng = np.random.default_rng(0)
  da_head = {"depth_head.scratch.output_conv1.weight": (8, 16, 3, 3),
             "depth_head.scratch.output_conv1.bias": (8,),
             "depth_head.scratch.output_conv2.0.weight": (32, 8, 3, 3),
             "depth_head.scratch.output_conv2.0.bias": (32,),
             "depth_head.scratch.output_conv2.2.weight": (1, 32, 1, 1),
             "depth_head.scratch.output_conv2.2.bias": (1,)}
  file.update({k: rng.normal(size=s).astype(np.float32) for k, s in da_head.items()})
  path = _save(_tensors(file), tmp_path / "depth_anything_v2_vits.pth")
  sd = common.load_state_dict(path)
  _assert_same_arrays(sd, file)

  # Mono encoder: `pretrained.*` through the parity tool's DINOv2 run.
  parity.assert_checks("DA-V2 .pth: mono encoder",
                       parity.dinov2_checks(dataclasses.replace(dino, params=sd)))
  # Decoder: `depth_head.*`; the depth and sky heads exist only in MVSAnywhere, so the run
  # takes them from the vectors (a DriveMVS conversion keeps them at their initialisation).
  heads = {"depth_head." + k: v for k, v in dpt_vf.params.items() if k.startswith(mvsa_heads)}
  parity.assert_checks("DA-V2 .pth: DPT head", parity.dpt_head_checks(
      dataclasses.replace(dpt_vf, params={**sd, **heads})))
  # DA-V2's own head is skipped on purpose, by name; nothing else is left over.
  _, report = vit_dpt.convert_dpt_head(sd)
  assert report.unused == [] and set(da_head) <= set(report.skipped)


# antialiased-cnns' ResNet-18 layer widths beyond layer1 (layer2-4, fc: not converted).
_RESNET_REST = {"layer2.0.conv1.weight": (128, 64, 3, 3),
                "layer2.0.downsample.1.filt": (64, 1, 4, 4),
                "layer4.1.bn2.running_var": (512,), "fc.weight": (1000, 512), "fc.bias": (1000,)}
_RESNET_NAMES = {"net.0": "conv1", "net.1": "bn1", "net.3.1.filt": "maxpool.1.filt",
                 "net.4.": "layer1."}


def _resnet_name(key: str) -> str:
  for ours, theirs in _RESNET_NAMES.items():
    if key.startswith(ours):
      return theirs + key[len(ours):]
  raise KeyError(key)


def test_resnet18_pth_tar(tmp_path):
  vf = _vectors("matching_encoder")
  stem = {_resnet_name(k): v for k, v in vf.params.items() if not k.startswith(("net.5",
                                                                               "net.8"))}
  rng = np.random.default_rng(1)
  rest = {k: rng.normal(size=s).astype(np.float32) for k, s in _RESNET_REST.items()}
  state = _tensors({**stem, **rest})
  for bn in ("bn1", "layer1.0.bn1", "layer1.0.bn2", "layer1.1.bn1", "layer1.1.bn2"):
    state[f"{bn}.num_batches_tracked"] = torch.tensor(450360, dtype=torch.int64)
  checkpoint = {"epoch": 90, "arch": "resnet18_lpf4", "state_dict": state,
                "best_acc1": torch.tensor(72.18),
                "optimizer": {"state": {}, "param_groups": [{"lr": 1e-4, "momentum": 0.9,
                                                             "params": [0, 1]}]}}
  path = _save(checkpoint, tmp_path / "resnet18_lpf4_finetune.pth.tar")
  sd = common.load_state_dict(path)
  assert sorted(sd) == sorted(state)

  # The 16-channel head has no ImageNet counterpart: a conversion keeps the template's. Here
  # the template holds the vectors' head (so that every row can be compared) and NaN
  # everywhere else: the stem and layer1 must all come from the file.
  template = common.flatten_tree(convert_mvsa.convert_matching_encoder(vf.params)[0])
  poison = lambda k, v: v if k[1].startswith("head_") else np.full_like(v, np.nan)
  template = common.unflatten_tree({k: poison(k, v) for k, v in template.items()})
  variables, report = convert_mvsa.convert_resnet18(
      sd, template={c: {"matching_encoder": template[c]} for c in ("params", "batch_stats")})
  assert report.unused == []  # layer2-4 and fc are skipped on purpose
  assert {"fc.weight", "layer2.0.conv1.weight"} <= set(report.skipped)
  assert sorted(report.kept) == sorted(
      f"params/matching_encoder/{conv}/{leaf}" for conv in ("head_conv1x1", "head_conv3x3")
      for leaf in ("kernel", "bias"))
  mine = {c: variables[c]["matching_encoder"] for c in ("params", "batch_stats")}
  # On the model: every row of the parity tool's matching-encoder table.
  matching_fn = parity._matching_fn  # pylint: disable=protected-access
  _, fn = matching_fn(int(vf.metadata["config"]["matching_feature_dims"]))
  image = parity.nchw_to_nhwc(vf.inputs["image"])
  features, sown = fn(mine, image)
  inter = {k: np.asarray(v[0]) for k, v in sown["intermediates"].items()}
  tol = parity.TOL["matching_encoder"]
  checks = [parity.compare("features", features, parity.nchw_to_nhwc(vf.outputs["features"]),
                           tol)]
  for name in sorted(vf.intermediates):
    base, _, sample = name.partition("__sample")
    got = inter[parity.MATCHING_INTERMEDIATES[base]]
    got = got[int(sample):int(sample) + 1] if sample else got
    checks.append(parity.compare(name, got, parity.nchw_to_nhwc(vf.intermediates[name]), tol))
  parity.assert_checks("ResNet-18 .pth.tar (stem and layer1 from the file)", checks)


def _options_class():
  """A stand-in for MVSAnywhere's `Options`, importable only while the file is written."""
  module = types.ModuleType("mvsanywhere_options_for_test")

  class Options:  # pylint: disable=too-few-public-methods
    def __init__(self):
      self.image_encoder_name = "dinov2_vitb14"
      self.matching_num_depth_bins = 64

  Options.__module__ = module.__name__
  Options.__qualname__ = "Options"
  module.Options = Options
  return module, Options


def test_mvsanywhere_lightning_ckpt(tmp_path, monkeypatch):
  vf = _vectors("full_model")
  state = _tensors(vf.params)
  # What the vectors leave out and a real checkpoint holds (vectors README §5).
  rng = np.random.default_rng(2)
  loss_buffers = {"mv_depth_loss.backproject.pix_coords_13N": (1, 3, 96 * 128),
                  "mv_depth_loss.project.eps": (), "compute_normals.backproject.pix_coords_13N":
                  (1, 3, 96 * 128)}
  for key, shape in loss_buffers.items():
    state[key] = torch.from_numpy(np.asarray(rng.normal(size=shape), np.float32))
  counters = [k.removesuffix(".running_mean") for k in vf.params if k.endswith("running_mean")]
  assert counters
  for bn in counters:
    state[f"{bn}.num_batches_tracked"] = torch.tensor(1000, dtype=torch.int64)
  module, options = _options_class()
  monkeypatch.setitem(sys.modules, module.__name__, module)
  checkpoint = {
      "epoch": 11, "global_step": 120000, "pytorch-lightning_version": "2.2.0",
      "state_dict": state, "loops": {}, "callbacks": {},
      "optimizer_states": [{"state": {}, "param_groups": [{"lr": 1e-4, "params": [0]}]}],
      "lr_schedulers": [{"last_epoch": 11}], "hparams_name": "opts",
      "hyper_parameters": {"opts": options()}}
  path = _save(checkpoint, tmp_path / "mvsanywhere_hero.ckpt")
  monkeypatch.delitem(sys.modules, module.__name__)  # as on a machine without MVSAnywhere
  with pytest.raises(Exception, match=module.__name__):  # what the reader's fallback is for
    torch.load(path, map_location="cpu", weights_only=True)

  sd = common.load_state_dict(path)
  assert sorted(sd) == sorted(state)
  variables, report = convert_mvsa.convert_mvsanywhere_checkpoint(sd)
  assert report.unused == []
  assert set(loss_buffers) | {f"{bn}.num_batches_tracked" for bn in counters} <= set(
      report.skipped)
  # Every converted leaf equals the conversion of the vectors' own safetensors weights.
  want, _ = convert_mvsa.convert_mvsanywhere_checkpoint(vf.params)
  got_flat, want_flat = common.flatten_tree(variables), common.flatten_tree(want)
  assert sorted(got_flat) == sorted(want_flat)
  for k in want_flat:
    np.testing.assert_array_equal(got_flat[k], want_flat[k], err_msg="/".join(k))

  # On the model (the whole tree is the safetensors path's, whose parity the full-model tests
  # check): the converted matching encoder on the reference images.
  conf, ref = vf.metadata["config"], vf.intermediates
  matching = me.MatchingEncoder(int(conf["matching_feature_dims"]))
  features = jax.jit(matching.apply)(
      {c: variables[c]["matching_encoder"] for c in ("params", "batch_stats")},
      parity.nchw_to_nhwc(vf.inputs["cur_image"]))
  parity.assert_checks("MVSAnywhere .ckpt: matching encoder", [parity.compare(
      "matching_feats_cur", features, parity.nchw_to_nhwc(ref["matching_feats_cur"]),
      parity.TOL["matching_feats"])])
