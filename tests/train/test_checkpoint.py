"""Orbax checkpoints with the Grain iterator, resume precedence, init_from (train/checkpoint.py)."""

import os
import pathlib
import random
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

import train_standin as standin
from drivemvs_jax.train import checkpoint, optim, sharding, state as state_lib

HERE = pathlib.Path(__file__).parent


def _equal_trees(a, b):
  la, ta = jax.tree.flatten(a)
  lb, tb = jax.tree.flatten(b)
  assert ta == tb
  for x, y in zip(la, lb):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def trained():
  mesh = sharding.make_mesh({"data": 4, "fsdp": 2, "tensor": 1})
  st, shs, step, it, _ = standin.run(mesh, 3)
  return mesh, st, shs, step, it


def test_round_trip_bit_exact_with_data_iterator(trained, tmp_path):
  mesh, st, shs, step, it = trained
  with checkpoint.Checkpointer(tmp_path / "ck", keep=2) as ck:
    assert ck.save(3, st, it, {"model": {"x": (1, 2)}}, force=True)
    ck.wait()
    it_new = standin.make_iterator(8)
    restored, cfg = ck.restore(None, state_lib.abstract_with_shardings(st, shs), it_new)
  assert cfg == {"model": {"x": [1, 2]}}
  _equal_trees(restored, st)
  assert restored.params["combiner"]["fc1"]["kernel"].sharding == \
      st.params["combiner"]["fc1"]["kernel"].sharding
  # The restored iterator yields the identical next batches, and training continues the same.
  b_orig, b_new = next(it), next(it_new)
  for k in b_orig:
    np.testing.assert_array_equal(b_orig[k], b_new[k])
  st_copy = jax.tree.map(lambda x: x.copy(), st)   # the step donates its input state
  s1, m1 = step(st_copy, sharding.shard_batch(standin.device_batch(b_orig), mesh))
  s2, m2 = step(restored, sharding.shard_batch(standin.device_batch(b_new), mesh))
  assert m1["loss"] == m2["loss"]
  _equal_trees(s1.params, s2.params)
  assert (tmp_path / "ck" / "3" / "data").is_dir()
  assert (tmp_path / "ck" / "3" / "config").is_dir()


def test_restore_onto_a_different_mesh(trained, tmp_path):
  mesh, st, shs, _, _ = trained
  with checkpoint.Checkpointer(tmp_path / "ck") as ck:
    ck.save(3, st, force=True)
  other = sharding.make_mesh({"data": 1, "fsdp": 8, "tensor": 1})
  abstract, names = state_lib.abstract_train_state(
      standin.init_fn(standin.StandIn()),
      optim.build_optimizer(optim.default_optim_config(),
                            jax.tree.map(lambda x: x, st.params), total_steps=100)[0],
      jax.random.PRNGKey(0))
  shs8 = sharding.state_shardings(abstract, other, None, param_names=names, fsdp_min_size=64)
  with checkpoint.Checkpointer(tmp_path / "ck") as ck:
    restored, _ = ck.restore(3, state_lib.abstract_with_shardings(abstract, shs8))
  k = restored.params["combiner"]["fc1"]["kernel"]
  assert k.sharding.spec == P("fsdp", None) and k.sharding.mesh.shape["fsdp"] == 8
  assert k.addressable_shards[0].data.shape == (4, 64)
  _equal_trees(jax.tree.map(np.asarray, restored), jax.tree.map(np.asarray, st))


def test_keep_last_and_interval(tmp_path):
  tree = {"w": jnp.zeros((4,))}
  with checkpoint.Checkpointer(tmp_path / "ck", keep=2, save_every=2) as ck:
    saved = [ck.save(s, {"w": tree["w"] + s}) for s in range(1, 8)]
    ck.wait()
    # Orbax always writes the first save; after that only multiples of save_every.
    assert saved[1:] == [True, False, True, False, True, False]
    assert ck.save(7, {"w": tree["w"] + 7}, force=True)
    ck.wait()
    assert ck.all_steps() == [6, 7]
    out, _ = ck.restore(6, {"w": jax.ShapeDtypeStruct((4,), jnp.float32)})
  np.testing.assert_array_equal(out["w"], np.full(4, 6.0))


def test_config_json_round_trip(tmp_path):
  cfg = ml_collections.ConfigDict({"a": 1, "b": {"c": (1, 2), "d": "x"}})
  checkpoint.write_config(tmp_path, cfg)
  back = checkpoint.read_config(tmp_path)
  assert back.a == 1 and list(back.b.c) == [1, 2] and back.b.d == "x"


def test_resume_precedence(tmp_path):
  cfg = ml_collections.ConfigDict({"resume": "", "init_from": ""})
  work = tmp_path / "work"
  assert checkpoint.resolve_init(work, cfg).kind == "scratch"
  npz = tmp_path / "weights.npz"
  np.savez(npz, **{"decoder/kernel": np.zeros((2, 2), np.float32)})
  cfg.init_from = str(npz)
  src = checkpoint.resolve_init(work, cfg)
  assert (src.kind, src.directory) == ("init_from", npz)
  other = tmp_path / "other_run"
  with checkpoint.Checkpointer(other / checkpoint.CHECKPOINT_SUBDIR) as ck:
    ck.save(5, {"params": {"w": jnp.ones(3)}}, force=True)
    ck.save(9, {"params": {"w": jnp.ones(3)}}, force=True)
  cfg.resume = str(other)                             # a workdir: its latest step
  src = checkpoint.resolve_init(work, cfg)
  assert (src.kind, src.step) == ("resume", 9)
  cfg.resume = str(other / "checkpoints" / "5")       # one step directory
  src = checkpoint.resolve_init(work, cfg)
  assert (src.kind, src.step, src.directory) == ("resume", 5, other / "checkpoints")
  with checkpoint.Checkpointer(work / checkpoint.CHECKPOINT_SUBDIR) as ck:
    ck.save(2, {"params": {"w": jnp.ones(3)}}, force=True)
  src = checkpoint.resolve_init(work, cfg)
  assert (src.kind, src.step) == ("workdir", 2)
  cfg2 = ml_collections.ConfigDict({"resume": str(tmp_path / "nothing"), "init_from": ""})
  with pytest.raises(FileNotFoundError, match="not a checkpoint"):
    checkpoint.resolve_init(tmp_path / "w2", cfg2)


def test_init_from_with_dont_load(trained, tmp_path):
  _, st, _, _, _ = trained
  flat = {p: np.asarray(x) + 1.0 for p, x in zip(optim.param_paths(st.params),
                                                 jax.tree.leaves(st.params))}
  flat.pop("mono_encoder/cls_token")
  flat["unused/thing"] = np.zeros(3, np.float32)
  from safetensors.numpy import save_file
  for path in (tmp_path / "w.npz", tmp_path / "w.safetensors"):
    if path.suffix == ".npz":
      np.savez(path, **flat)
    else:
      save_file({k.replace("/", "."): v for k, v in flat.items()}, str(path))
    new, report = checkpoint.load_params(st.params, path, dont_load=[r"^decoder/"])
    assert sorted(report.skipped) == ["decoder/bias", "decoder/kernel"]
    assert report.missing == ["mono_encoder/cls_token"]
    assert report.unused == ["unused/thing"]
    assert len(report.loaded) == len(jax.tree.leaves(st.params)) - 3   # - skipped - missing
    np.testing.assert_array_equal(new["decoder"]["kernel"], st.params["decoder"]["kernel"])
    np.testing.assert_array_equal(new["combiner"]["fc1"]["kernel"],
                                  np.asarray(st.params["combiner"]["fc1"]["kernel"]) + 1.0)
    assert new["combiner"]["fc1"]["kernel"].sharding == \
        st.params["combiner"]["fc1"]["kernel"].sharding
  # An Orbax workdir as the params source.
  with checkpoint.Checkpointer(tmp_path / "run" / "checkpoints") as ck:
    ck.save(1, st, force=True)
  new, report = checkpoint.load_params(st.params, tmp_path / "run")
  assert not report.missing and not report.skipped
  _equal_trees(jax.tree.map(np.asarray, new), jax.tree.map(np.asarray, st.params))
  bad = {"decoder/kernel": np.zeros((1, 1), np.float32)}
  np.savez(tmp_path / "bad.npz", **bad)
  with pytest.raises(ValueError, match="'decoder/kernel' has shape"):
    checkpoint.load_params(st.params, tmp_path / "bad.npz")


_KILL_SCRIPT = r'''
import sys, jax, jax.numpy as jnp
sys.path.insert(0, sys.argv[2])
from drivemvs_jax.train import checkpoint
ck = checkpoint.Checkpointer(sys.argv[1], keep=3)
for step in range(1, 1000):
  ck.save(step, {"w": jnp.full((2_000_000,), float(step)), "step": jnp.int32(step)}, force=True)
  print(step, flush=True)
'''


@pytest.mark.slow
def test_sigkill_during_async_save_leaves_a_restorable_step(tmp_path):
  # The kill moment is random; the seed is printed (shown with a failure) and
  # DRIVEMVS_TEST_SEED=<seed> replays it.
  seed = int(os.environ.get("DRIVEMVS_TEST_SEED") or random.SystemRandom().randrange(2 ** 32))
  print(f"seed {seed} (replay: DRIVEMVS_TEST_SEED={seed})")
  rng = random.Random(seed)
  env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")
  proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(tmp_path / "ck"),
                           str(HERE.parents[1])], stdout=subprocess.PIPE, env=env, text=True)
  started = 0
  while started < 3:                       # let it write a few steps, then kill mid-save
    line = proc.stdout.readline()
    if not line:
      raise AssertionError(f"save loop exited early (rc {proc.poll()})")
    started = int(line)
  time.sleep(rng.uniform(0.0, 0.3))
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  with checkpoint.Checkpointer(tmp_path / "ck") as ck:
    latest = ck.latest_step()
    assert latest is not None and latest >= 2
    target = {"w": jax.ShapeDtypeStruct((2_000_000,), jnp.float32),
              "step": jax.ShapeDtypeStruct((), jnp.int32)}
    out, _ = ck.restore(latest, target)
  assert int(out["step"]) == latest
  np.testing.assert_array_equal(np.asarray(out["w"][:5]), np.full(5, float(latest)))
  assert float(jnp.min(out["w"])) == float(jnp.max(out["w"])) == latest


def test_restore_variables_reads_params_and_batch_stats_without_a_model(tmp_path):
  from drivemvs_jax.train import state as state_lib
  params = {"dense": {"kernel": np.arange(6, dtype=np.float32).reshape(2, 3)}}
  stats = {"bn": {"mean": np.ones(3, np.float32)}}
  st = state_lib.TrainState(step=jnp.asarray(5, jnp.int32), params=params, batch_stats=stats,
                            opt_state={"mu": np.zeros(3, np.float32)},
                            rng=jnp.zeros(2, jnp.uint32))
  with checkpoint.Checkpointer(tmp_path / checkpoint.CHECKPOINT_SUBDIR, async_save=False) as c:
    c.save(5, st, force=True)
  variables = checkpoint.restore_variables(tmp_path)
  np.testing.assert_array_equal(variables["params"]["dense"]["kernel"], params["dense"]["kernel"])
  np.testing.assert_array_equal(variables["batch_stats"]["bn"]["mean"], stats["bn"]["mean"])
  with pytest.raises(FileNotFoundError, match="no checkpoints"):
    checkpoint.restore_variables(tmp_path / "elsewhere")


def test_init_from_loads_per_block_weights_into_a_scanned_model_and_back(tmp_path):
  """Converted weights are written per block; `scan_blocks=True` models stack them: with the
  model config, every leaf loads in either direction and the values are the stacked blocks."""
  from flax.core import meta  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.models import drivemvs, variants  # pylint: disable=g-import-not-at-top

  def params_of(scan):
    cfg = variants.model_config("test", scan_blocks=scan)
    model = drivemvs.build_model(cfg)
    shapes = meta.unbox(jax.eval_shape(lambda: model.init(
        {"params": jax.random.key(0), "dropout": jax.random.key(0)},
        drivemvs.example_batch(cfg, image_hw=(64, 96)))))["params"]
    return cfg, jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)

  rng = np.random.default_rng(0)
  plain_cfg, plain = params_of(False)
  scan_cfg, scanned = params_of(True)
  plain = jax.tree.map(lambda x: rng.normal(size=x.shape).astype(x.dtype), plain)
  flat = {optim.path_str(p): np.asarray(x)
          for p, x in jax.tree_util.tree_flatten_with_path(plain)[0]}
  np.savez(tmp_path / "per_block.npz", **flat)
  new, report = checkpoint.load_params(scanned, tmp_path / "per_block.npz",
                                       model_config=scan_cfg)
  assert not report.missing and not report.unused, report.summary()
  np.testing.assert_array_equal(
      new["mono_encoder"]["vit"]["blocks_scan_0_5"]["mlp"]["fc1"]["kernel"][3],
      plain["mono_encoder"]["vit"]["blocks_3"]["mlp"]["fc1"]["kernel"])
  np.testing.assert_array_equal(new["combiner"]["blocks_scan_2_2"]["attn"]["qkv"]["bias"][0],
                                plain["combiner"]["blocks_2"]["attn"]["qkv"]["bias"])
  # Without the model config the layouts do not meet: every block would stay at its init.
  _, blind = checkpoint.load_params(scanned, tmp_path / "per_block.npz")
  assert any("blocks_scan_0_5" in k for k in blind.missing)
  # And back: a scanned checkpoint into the per-block model.
  flat = {optim.path_str(p): np.asarray(x)
          for p, x in jax.tree_util.tree_flatten_with_path(new)[0]}
  np.savez(tmp_path / "scanned.npz", **flat)
  back, report = checkpoint.load_params(plain, tmp_path / "scanned.npz", model_config=plain_cfg)
  assert not report.missing and not report.unused, report.summary()
  _equal_trees(back, plain)


def test_init_from_loads_batch_stats_of_a_converted_checkpoint(tmp_path):
  """`python -m drivemvs_jax.convert` writes {params, batch_stats}: both collections load
  (BatchNorm running statistics included); a params-only file leaves the statistics alone."""
  from drivemvs_jax.convert import __main__ as convert_main  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(0)
  variables = {"params": {"matching_encoder": {"bn1": {"scale": rng.random(4, np.float32)}}},
               "batch_stats": {"matching_encoder": {"bn1": {
                   "mean": rng.random(4, np.float32), "var": rng.random(4, np.float32)}}}}
  out = convert_main.save_variables(tmp_path / "converted", variables)
  zeros = lambda tree: jax.tree.map(np.zeros_like, tree)
  params, report = checkpoint.load_params(zeros(variables["params"]), out)
  _equal_trees(params, variables["params"])
  stats, report = checkpoint.load_params(zeros(variables["batch_stats"]), out,
                                         collection="batch_stats")
  assert sorted(report.loaded) == ["matching_encoder/bn1/mean", "matching_encoder/bn1/var"]
  _equal_trees(stats, variables["batch_stats"])
  np.savez(tmp_path / "params_only.npz", **{"matching_encoder/bn1/scale": np.ones(4, np.float32)})
  stats, report = checkpoint.load_params(zeros(variables["batch_stats"]),
                                         tmp_path / "params_only.npz", collection="batch_stats")
  assert not report.loaded and len(report.missing) == 2
  _equal_trees(stats, zeros(variables["batch_stats"]))


def test_resume_with_another_model_config_names_the_keys_and_the_override(trained, tmp_path):
  """A config changed since the run started (a new default in a config file) is refused
  before Orbax's restore with the keys that differ and the override that gives them back."""
  import types  # pylint: disable=g-import-not-at-top
  _, st, shs, _, _ = trained
  saved_model = {"prompt_refiner": {"enabled": True, "nearest_fill": False}, "num_planes": 32}
  target = state_lib.abstract_with_shardings(st, shs)
  with checkpoint.Checkpointer(tmp_path / "ck", keep=2, async_save=False) as ck:
    ck.save(3, st, None, {"model": saved_model}, force=True)
    ck.wait()
    ck.check_restorable(3, target, ml_collections.ConfigDict(saved_model))  # same model: fine
    params = jax.tree.map(lambda x: x, target.params)
    params["prompt_refiner"] = {"fill_head": jax.ShapeDtypeStruct((3,), jnp.float32)}
    kernel = params["combiner"]["fc1"]["kernel"]
    params["combiner"]["fc1"]["kernel"] = jax.ShapeDtypeStruct(
        kernel.shape[:-1] + (kernel.shape[-1] + 1,), kernel.dtype)
    new_model = {"prompt_refiner": {"enabled": True, "nearest_fill": True}, "num_planes": 32,
                 "motion": False}   # a newer option, off: not a difference
    with pytest.raises(checkpoint.ResumeMismatchError) as e:
      ck.check_restorable(3, types.SimpleNamespace(params=params),
                          ml_collections.ConfigDict(new_model))
  message = str(e.value)
  assert "\n" not in message and f"{tmp_path / 'ck'}/3" in message
  assert "1 not in the checkpoint (e.g. prompt_refiner/fill_head)" in message
  assert f"(e.g. combiner/fc1/kernel: {tuple(kernel.shape)} saved" in message
  assert "model.prompt_refiner.nearest_fill (saved False, --config True)" in message
  assert "resume with --config.model.prompt_refiner.nearest_fill=False," in message
  assert "motion" not in message and "num_planes" not in message


def test_resume_mismatch_message_cases():
  saved, wanted = {"a/k": (2, 3)}, {"a/k": (2, 4)}
  msg = checkpoint.resume_mismatch_message("W/checkpoints/5", saved, wanted, None, {})
  assert msg.startswith("W/checkpoints/5: its parameters do not fit --config's model (1 of "
                        "another shape (e.g. a/k: (2, 3) saved, (2, 4) wanted))")
  assert "no saved config" in msg
  same = checkpoint.resume_mismatch_message("S", saved, wanted, {"x": 1}, {"x": 1})
  assert "the code's model changed" in same
  # A newer option switched on, a tuple value and a string value: the overrides parse back.
  msg = checkpoint.resume_mismatch_message(
      "S", saved, wanted, {"stages": [16, 24], "form": "paper"},
      {"stages": [16, 32], "form": "release", "transfer": True})
  assert "--config.model.form=paper --config.model.stages=(16,24) " in msg
  assert "model.transfer (saved 'absent', --config True)" in msg
  assert "--config.model.transfer=False" in msg   # a newer switch: off in the older run
