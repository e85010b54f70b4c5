"""Every config file loads with its arguments, and the paper mixture names missing folders."""

import functools
import importlib.util
import pathlib

import pytest

from drivemvs_jax import config_lib, data

ROOT = pathlib.Path(__file__).resolve().parents[1]


def load(path: str, arg=None):
  spec = importlib.util.spec_from_file_location("cfg", ROOT / path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(arg)


REQUIRED_TRAIN_KEYS = ("num_steps", "batch_size", "log_every", "checkpoint_every")


@pytest.mark.parametrize("path,arg", [
    ("configs/tiny.py", None), ("configs/tiny.py", "steps=300,size=64x96,batch=4"),
    ("configs/full.py", None), ("configs/full.py", "synthetic"),
    ("configs/mvsanywhere.py", None), ("configs/mvsanywhere.py", "size=tiny"),
    ("configs/mvsanywhere.py", "size=vectors"),
    ("configs/ablations/pacv_off.py", None), ("configs/ablations/tcc_off.py", "base=full"),
    ("configs/ablations/std_off.py", None), ("configs/ablations/no_temporal_loss.py", None),
    ("configs/release.py", None), ("configs/release.py", "size=full,synthetic"),
    ("configs/release.py", "size=tiny"), ("configs/release.py", "size=vectors"),
    ("configs/release.py", "size=test"),
])
def test_configs_load_with_required_fields(path, arg):
  c = load(path, arg)
  for key in REQUIRED_TRAIN_KEYS:
    assert key in c.train, key
  for key in ("data", "fsdp", "tensor"):
    assert key in c.mesh, key
  h, w = c.data.image_hw
  assert h % 16 == 0 and w % 16 == 0


def test_ablations_flip_exactly_their_switch():
  base = load("configs/tiny.py")
  assert base.model.cost_volume.pacv and base.model.combiner.metric and base.model.decoder.temporal
  assert not load("configs/ablations/pacv_off.py").model.cost_volume.pacv
  tcc = load("configs/ablations/tcc_off.py").model
  assert not tcc.combiner.metric and not tcc.prompt_encoder.enabled
  assert not load("configs/ablations/std_off.py").model.decoder.temporal
  assert load("configs/ablations/no_temporal_loss.py").loss.beta == 0.0
  assert load("configs/mvsanywhere.py", "size=tiny").model.cost_volume.pacv is False
  # The ablations of the prompt pathways and of the nearest-fill map: one switch each.
  flipped = {"refiner_off": ("model", "prompt_refiner", "enabled"),
             "transfer_off": ("model", "transfer_source_prompts"),
             "clip_aug_off": ("data", "clip_consistent"),
             "nearest_fill_off": ("model", "prompt_refiner", "nearest_fill")}
  base_dict = base.to_dict()
  for name, key in flipped.items():
    other = load(f"configs/ablations/{name}.py").to_dict()
    get = lambda d: functools.reduce(lambda x, k: x[k], key, d)
    assert get(other) != get(base_dict), name
    set_back = functools.reduce(lambda x, k: x[k], key[:-1], other)
    set_back[key[-1]] = get(base_dict)
    assert other == base_dict, name


def test_release_tiny_is_tiny_with_the_release_model():
  """The release's model on configs/tiny.py's data and recipe; the full size keeps the
  release's 4,000 updates as 8,000 batches of two accumulated halves."""
  tiny = load("configs/tiny.py", "steps=500").to_dict()
  release = load("configs/release.py", "size=tiny,steps=500").to_dict()
  assert release["model"]["form"] == "release" and tiny["model"]["form"] == "paper"
  del tiny["model"], release["model"]
  assert release == tiny
  full = load("configs/release.py")
  assert full.model.form == "release" and full.train.num_steps == 8000
  assert full.optim.grad_accum_steps == 2 and full.optim.groups[0][0] == "prompt"
  assert full.optim.schedules.matching.boundaries == (2800, 3600)


def test_mvsanywhere_tiny_is_tiny_without_the_drivemvs_branches():
  """The same-budget baseline differs from configs/tiny.py only in the model switches."""
  tiny = load("configs/tiny.py", "steps=500").to_dict()
  mvsa = load("configs/mvsanywhere.py", "size=tiny,steps=500").to_dict()
  assert {k for k in tiny if tiny[k] != mvsa[k]} == {"model"}
  differs = {(k, kk) for k in tiny["model"] if isinstance(tiny["model"][k], dict)
             for kk in tiny["model"][k] if tiny["model"][k][kk] != mvsa["model"][k][kk]}
  assert differs == {("cost_volume", "pacv"), ("combiner", "mono_refine"),
                     ("combiner", "metric"), ("prompt_encoder", "enabled"),
                     ("decoder", "temporal"), ("decoder", "motion"),
                     ("prompt_refiner", "enabled"), ("modality_dropout", "mono")}
  scalars = {k for k in tiny["model"] if not isinstance(tiny["model"][k], dict)
             and tiny["model"][k] != mvsa["model"][k]}
  assert scalars == {"transfer_source_prompts"}
  assert mvsa["model"]["modality_dropout"] == {"metric": 0.0, "mono": 0.0}


def test_short_runs_keep_the_schedule_shape():
  c = config_lib.base_config(variant="test", image_hw=(64, 96), frames=2, sources=2,
                             batch_size=2, num_steps=1000)
  assert c.optim.schedules.matching.boundaries == (100,)
  assert c.optim.schedules.tcc.num_steps == 1000
  tiny = load("configs/tiny.py", "steps=1000")  # from scratch: drop at 80%, higher rates
  assert tiny.optim.schedules.matching.boundaries == (800,)
  assert tiny.optim.schedules.mono.base_lr == tiny.optim.schedules.tcc.base_lr == 2e-4
  paper = load("configs/full.py")
  assert paper.optim.schedules.matching.boundaries == (24_000,)
  assert paper.optim.schedules.tcc.num_steps == 240_000


def test_parse_arg_types_and_errors():
  a = config_lib.parse_arg("synthetic,steps=10,size=64x96", synthetic=False, steps=1, size="")
  assert a.synthetic is True and a.steps == 10 and a.size == "64x96"
  with pytest.raises(ValueError, match="unknown"):
    config_lib.parse_arg("nope=1", steps=1)


@pytest.mark.parametrize("arg,batch,devices,processes", [
    (None, 6, None, 1),                      # no preset: the paper's 6, mesh fills the devices
    ("gpus=4", 8, 4, 1), ("gpus=8", 8, 8, 2),   # 6 rounded up to a multiple of the devices
    ("tpu=v4-8", 8, 4, 1), ("tpu=v5e-16", 16, 16, 4),
    ("gpus=4,per_device_batch=3", 12, 4, 1), ("gpus=8,batch=16", 16, 8, 1),
    ("synthetic,tpu=v5e-16,per_device_batch=1", 16, 16, 4),
])
def test_full_config_hardware_presets(arg, batch, devices, processes):
  """Presets set the global batch by the rule and an exact data-parallel mesh, which passes
  the loop's start-of-run check on its own hardware and fails it on other device counts."""
  from drivemvs_jax.train import sharding  # pylint: disable=g-import-not-at-top
  c = load("configs/full.py", arg)
  assert c.train.batch_size == c.data.batch_size == batch
  assert (c.mesh.fsdp, c.mesh.tensor) == (1, 1)
  assert c.mesh.data == (devices or -1)
  assert c.distributed == "auto" and c.distributed_timeout_s == 300
  n = devices or 2
  assert sharding.check_layout(c.mesh, c.train.batch_size, num_devices=n,
                               process_count=processes) == (n, 1, 1)
  if devices:
    with pytest.raises(sharding.LayoutError, match=f"product {devices} != {2 * devices} "
                       "devices; set --config.mesh.data"):
      sharding.check_layout(c.mesh, c.train.batch_size, num_devices=2 * devices,
                            process_count=1)


@pytest.mark.parametrize("arg,match", [
    ("gpus=4,batch=6", r"^configs/full.py: batch=6 does not divide over 4 devices; use a "
                       r"multiple of 4, per_device_batch=N, or no batch \(the paper's 6 "
                       r"rounded up: 8\)$"),
    ("tpu=v3-8", r"^configs/full.py: tpu='v3-8' unknown; known: v4-8, v5e-16"),
    ("gpus=4,tpu=v4-8", r"^configs/full.py: gpus=4 and tpu='v4-8' both set"),
    ("per_device_batch=2", r"^configs/full.py: per_device_batch=2 needs a device count"),
    ("gpus=4,batch=8,per_device_batch=2", r"^configs/full.py: batch=8 and per_device_batch=2 "
                                          r"both set"),
])
def test_full_config_preset_errors(arg, match):
  with pytest.raises(ValueError, match=match):
    load("configs/full.py", arg)


def test_full_config_names_the_missing_dataset_folder(tmp_path):
  c = load("configs/full.py", f"root={tmp_path}/drivemvs")
  assert c.data.sources.vkitti2.root == f"{tmp_path}/drivemvs/vkitti2"
  c.data_root = str(tmp_path / "elsewhere")  # one override moves every source root
  assert c.data.sources.tartanair.root == f"{tmp_path}/elsewhere/tartanair"
  with pytest.raises(data.sources.DataError, match=str(tmp_path / "elsewhere")):
    data.make_iterator(c.data, "train", seed=0)


def test_model_config_written_before_the_prompt_pathways_builds_the_old_model():
  """A run's config.json from before source-prompt transfer and the prompt refiner (no such
  keys) builds the model it was trained with: no refiner params, 4-input prompt encoder and
  PACV (eval.py / predict read the model config from config.json)."""
  import json  # pylint: disable=g-import-not-at-top
  import jax  # pylint: disable=g-import-not-at-top
  import ml_collections  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.models import drivemvs, variants  # pylint: disable=g-import-not-at-top
  old = json.loads(variants.model_config("test").to_json())
  del old["transfer_source_prompts"], old["prompt_refiner"]
  model = drivemvs.build_model(ml_collections.ConfigDict(old))
  new_cfg = variants.model_config("test")
  new_cfg.transfer_source_prompts = True
  new_cfg.prompt_refiner.enabled = True
  batch = drivemvs.example_batch(old, image_hw=(64, 64))
  import flax.linen as nn  # pylint: disable=g-import-not-at-top
  shapes = lambda m: nn.unbox(jax.eval_shape(lambda: drivemvs.init_variables(
      m, batch, jax.random.PRNGKey(0)))["params"])
  old_params, new_params = shapes(model), shapes(drivemvs.build_model(new_cfg))
  assert "prompt_refiner" not in old_params and "prompt_refiner" in new_params
  assert old_params["prompt_encoder"]["stage0"]["conv0"]["kernel"].shape[-2] == 4
  assert new_params["prompt_encoder"]["stage0"]["conv0"]["kernel"].shape[-2] == 6
  assert old_params["cost_volume"]["abs_fc0"]["kernel"].shape[0] == 4
  assert new_params["cost_volume"]["abs_fc0"]["kernel"].shape[0] == 6


def test_full_config_has_the_release_views_clip_length_and_range_rule():
  """7 sources in clips of 6 frames (the release's 8-view clip6 lists, train and test), GT or
  prompt range per clip, sources mixed by size; the arguments still set N and T."""
  c = load("configs/full.py")
  assert (c.data.num_sources, c.data.frames_per_clip) == (7, 6)
  assert c.data.depth_range.train == "mixed" and c.data.depth_range.train_gt_prob == 0.5
  assert c.data.mixture == "size"
  assert sorted(c.data.sources) == ["mvssynth", "tartanair", "tartanground", "vkitti2"]
  small = load("configs/full.py", "sources=2,frames=4")
  assert (small.data.num_sources, small.data.frames_per_clip) == (2, 4)


FINE_TUNING_MONO_LR = 1e-5  # the paper's mono encoder rate is 5e-6; from-scratch recipes 2e-4


@pytest.mark.parametrize("path,arg", [
    ("configs/tiny.py", None), ("configs/full.py", None), ("configs/full.py", "synthetic"),
    ("configs/mvsanywhere.py", None), ("configs/mvsanywhere.py", "size=tiny"),
    ("configs/mvsanywhere.py", "size=vectors"), ("configs/ablations/tcc_off.py", "base=full"),
    ("configs/ablations/pacv_off.py", None), ("configs/release.py", None),
    ("configs/release.py", "size=tiny"), ("configs/release.py", "size=vectors"),
    ("configs/release.py", "size=test"),
])
def test_fine_tuning_configs_refuse_to_start_from_scratch(path, arg):
  """Exactly the configs whose mono encoder learns at a fine-tuning rate refuse a start
  without weights (one line naming both flags); a checkpoint or init_from lets them start."""
  from drivemvs_jax.train import loop  # pylint: disable=g-import-not-at-top
  c = load(path, arg)
  fine_tuning = c.optim.schedules.mono.base_lr < FINE_TUNING_MONO_LR
  assert c.train.allow_scratch is (not fine_tuning)
  for kind in ("workdir", "resume", "init_from"):
    loop.check_init_source(kind, c)
  if not fine_tuning:
    loop.check_init_source("scratch", c)
    return
  with pytest.raises(loop.TrainConfigError) as info:
    loop.check_init_source("scratch", c)
  message = str(info.value)
  assert "\n" not in message and message.startswith("config.init_from is empty")
  assert "--config.init_from=" in message and "--config.train.allow_scratch=True" in message
  c.train.allow_scratch = True
  loop.check_init_source("scratch", c)
