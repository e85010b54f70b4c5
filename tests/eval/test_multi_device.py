"""Evaluation and prediction data parallel over the 8 host devices equal the one-device runs.

The stand-in model (cheap) checks `DataParallelStep`, `ModelPredictor` and `run_evaluation`;
one test runs the `test` variant through `drivemvs_jax.load(...).predict_clip` and the predict
command on 8 devices and on 1 (one compilation per device count).
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

import eval_fixtures as ef
import drivemvs_jax
from drivemvs_jax import api, baselines, eval as evaluate, predict
from drivemvs_jax.data import pipeline
from drivemvs_jax.train import sharding

DEVICES = 8  # tests/conftest.py


FRAMES = ef.API_FRAMES
_clip_arrays = ef.clip_arrays


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
  return ef.exported_clip(tmp_path_factory)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  return ef.random_test_variant_workdir(tmp_path_factory)


@pytest.fixture(scope="module")
def config(clip):
  return ef.clips_eval_config(clip, num_pictures=0)


@pytest.fixture(scope="module")
def stand_in(config):
  """(model, variables, the clips suite's first eval batch: 2 clips of the exported clip)."""
  setting = evaluate.suite_settings("clips", config)[0]
  arrays, _ = pipeline.split_batch(pipeline.make_dataset(setting.data_config, "eval",
                                                         seed=0)[0])
  model = ef.StandInDepth()
  variables = model.init(jax.random.key(0), {k: arrays[k] for k in ("images", "depth_range")})
  return model, variables, arrays


def test_device_counts_and_their_errors(tmp_path):
  assert jax.local_device_count() == DEVICES
  # Auto: the most local devices that divide the batch.
  assert [evaluate.resolve_devices(0, b) for b in (None, 1, 2, 3, 6, 12, 16)] == [
      8, 1, 2, 3, 6, 6, 8]
  assert evaluate.resolve_devices(3, 2) == 3   # an explicit count pads the batch instead
  with pytest.raises(evaluate.EvalConfigError,
                     match=r"^eval\.devices=9: this process has 8 local cpu device"):
    evaluate.resolve_devices(9)
  for bad in (-1, True, "2", 1.5):
    with pytest.raises(evaluate.EvalConfigError, match=r"^eval\.devices=.*: expected 0 \(auto"):
      evaluate.check_devices(bad)
  cfg = evaluate.with_defaults(None)
  assert cfg.eval.devices == 0
  cfg.eval.devices = -2
  with pytest.raises(evaluate.EvalConfigError, match=r"^eval\.devices=-2: "):
    evaluate.check_eval_config(cfg)
  # eval.py --workdir: a count beyond the local devices fails before any checkpoint is read
  # (this empty folder has none).
  from drivemvs_jax.config_lib import base_config  # pylint: disable=g-import-not-at-top
  run_cfg = base_config(variant="test", image_hw=ef.CLIP_HW, frames=2, sources=2, batch_size=1,
                        num_steps=1)
  run_cfg.eval.devices = 9
  with pytest.raises(evaluate.EvalConfigError, match=r"^eval\.devices=9: this process has 8"):
    evaluate.build_model_predictor(tmp_path, run_cfg)
  # Baselines run as they are.
  base = baselines.ConstantPredictor(1.0)
  assert api.data_parallel(base, 8, 1) == (base, 1, None)
  mesh = sharding.local_data_mesh(3)
  assert dict(mesh.shape) == {"data": 3, "fsdp": 1, "tensor": 1}
  assert list(mesh.devices.flat) == jax.local_devices()[:3]
  with pytest.raises(sharding.LayoutError, match=r"num_devices=9; expected 1\.\.8"):
    sharding.local_data_mesh(9)


def test_model_predictor_on_8_devices_equals_1(stand_in, config):
  model, variables, arrays = stand_in
  inputs = {k: arrays[k] for k in ("images", "depth_range")}
  reference = np.asarray(model.apply(variables, inputs)["depth"])   # eager, no jit
  # The 2 clips padded to 8 rows, one per device: the output really is split over 8.
  runner = evaluate.DataParallelStep(evaluate.make_eval_step(model, config), DEVICES)
  out, b = runner(variables, {k: np.asarray(arrays[k]) for k in ("images", "depth_range")})
  assert b == 2 and runner.batch_size == DEVICES and out["depth"].shape[0] == DEVICES
  assert len(out["depth"].sharding.device_set) == DEVICES
  assert {s.data.shape[0] for s in out["depth"].addressable_shards} == {1}
  np.testing.assert_allclose(np.asarray(out["depth"])[:2], reference, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(out["depth"])[2:], reference[[1] * 6], rtol=1e-5)

  one = evaluate.ModelPredictor(model, variables, config, name="one", devices=1)
  eight = evaluate.ModelPredictor(model, variables, config, name="eight", devices=DEVICES)
  auto = evaluate.ModelPredictor(model, variables, config, name="auto")   # eval.devices = 0
  for p in (one, eight, auto):
    full = p.predict(arrays)["depth"]
    last = p.predict({k: v[1:] for k, v in arrays.items()})["depth"]    # padded, trimmed
    assert full.shape == reference.shape and last.shape == (1,) + reference.shape[1:]
    np.testing.assert_allclose(full, reference, rtol=1e-5, err_msg=p.name)
    np.testing.assert_allclose(last, reference[1:], rtol=1e-5, err_msg=p.name)
    assert p._step._cache_size() == 1, p.name   # one compilation per device count
  assert (one.num_devices, eight.num_devices, auto.num_devices) == (1, DEVICES, 2)
  bad = config.copy_and_resolve_references()
  bad.eval.devices = 9
  with pytest.raises(evaluate.EvalConfigError, match=r"^eval\.devices=9: "):
    evaluate.ModelPredictor(model, variables, bad)


def test_run_evaluation_on_8_devices_equals_1(stand_in, config, tmp_path):
  model, variables, _ = stand_in
  preds = {"one": evaluate.ModelPredictor(model, variables, config, name="one", devices=1),
           "eight": evaluate.ModelPredictor(model, variables, config, name="eight",
                                            devices=DEVICES)}
  res = evaluate.run_evaluation(preds, ["clips"], config, tmp_path, progress=False,
                                print_table=False)["clips"]
  assert preds["eight"].num_devices == DEVICES
  assert res["one"]["frames"] == res["eight"]["frames"] == ef.CLIP_FRAMES
  numeric = [k for k, v in res["one"].items() if isinstance(v, float)]
  assert {"MAE", "AbsRel", "tau", "TAE", "TAE_release"} <= set(numeric)
  for key in numeric:
    np.testing.assert_allclose(res["eight"][key], res["one"][key], rtol=1e-5, err_msg=key)


def test_predict_clip_and_command_on_8_devices_equal_1(workdir, clip, tmp_path):  # noqa: F811
  model = drivemvs_jax.load(workdir)
  arrays = _clip_arrays(clip)
  one = model.predict_clip(**arrays, devices=1)
  eight = model.predict_clip(**arrays, devices=DEVICES)
  assert one.shape == (FRAMES,) + ef.CLIP_HW and np.all(one > 0)
  np.testing.assert_allclose(eight, one, rtol=1e-5)
  # batch_size 1 on 8 devices: the 2 windows in one call of 8 rows, one per device.
  runner = model._runners[DEVICES]
  assert (runner.num_devices, runner.batch_size) == (DEVICES, DEVICES)
  assert model._runners[1].batch_size == 1
  with pytest.raises(api.InputError, match=r"^devices=-1: expected 0 \(auto"):
    model.predict_clip(**arrays, devices=-1)
  with pytest.raises(api.InputError, match=r"^devices=9: this process has 8 local"):
    model.predict_clip(**arrays, devices=9)
  # The command's default (every local device) is the same program: the same depth.
  out = tmp_path / "cli"
  assert predict.main(["--workdir", str(workdir), "--clip", str(clip), "--out", str(out),
                       "--no_ply", "--quiet", "--max_frames", str(FRAMES)]) == 0
  summary = json.loads((out / "predict.json").read_text())
  assert (summary["devices"], summary["batch_size"]) == (DEVICES, DEVICES)
  for f in range(FRAMES):
    np.testing.assert_array_equal(np.load(out / "depth" / f"{f:06d}.npy"), eight[f],
                                  err_msg=f"frame {f}")
