"""The training loop end to end on the `test` model (train/loop.py, train/step.py, train.py).

Compiling the test model's init, train and eval steps takes minutes on a 2-core CPU, so the
runs are shared: one 1-device run `A` (a subprocess, populating a persistent compilation cache
that the resumed and SIGKILLed runs reuse), one in-process 8-device run `B` (data=4, fsdp=2)
and one 2-process x 4-device run. Every test here is marked slow.
"""

import json
import os
import pathlib
import random
import re
import signal
import time

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

import loop_test_config
import multihost
from drivemvs_jax.train import checkpoint, loop

pytestmark = pytest.mark.slow
STEPS = 10
CONFIG = str(pathlib.Path(loop_test_config.__file__))
REQUIRED = ("step", "loss", "depth", "grad", "normals", "temporal", "sky", "l2_grads",
            "lr/matching", "lr/tcc", "lr/mono")


def _metrics(workdir):
  """{step: last logged train row} (a resumed run may log a step twice)."""
  rows = [json.loads(l) for l in (pathlib.Path(workdir) / "metrics.jsonl").read_text()
          .splitlines()]
  train = {r["step"]: r for r in rows if "loss" in r}
  evals = [r for r in rows if "eval/abs_rel" in r]
  return train, evals


def _final_params(workdir, step):
  """{param path: numpy array} of a checkpoint step."""
  return checkpoint.read_params_file(pathlib.Path(workdir) / "checkpoints" / str(step))


def _run_subprocess(workdir, overrides, devices=1, num_processes=1):
  args = ["loop", CONFIG, str(workdir), json.dumps(overrides)]
  return multihost.launch(args, num_processes=num_processes, devices_per_process=devices)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
  """The subprocesses' persistent compilation cache (DRIVEMVS_TEST_JAX_CACHE keeps one across
  sessions for local reruns; the default is fresh per session)."""
  return os.environ.get("DRIVEMVS_TEST_JAX_CACHE") or str(tmp_path_factory.mktemp("jax_cache"))


@pytest.fixture(scope="module")
def run_a(tmp_path_factory, cache_dir):
  """1 device, 10 steps from scratch, uninterrupted."""
  work = tmp_path_factory.mktemp("run_a")
  logs = _run_subprocess(work, {"train.compilation_cache_dir": cache_dir})
  return work, logs


def test_run_writes_everything(run_a):
  work, _ = run_a
  cfg = json.loads((work / "config.json").read_text())
  assert cfg["train"]["num_steps"] == STEPS and cfg["model"]["combiner"]["depth"] == 6
  train, evals = _metrics(work)
  assert sorted(train) == list(range(1, STEPS + 1))
  for row in train.values():
    missing = [k for k in REQUIRED if k not in row]
    assert not missing, missing
    assert np.isfinite(row["loss"])
  base_lr = cfg["optim"]["schedules"]["matching"]["base_lr"]
  assert base_lr == pytest.approx(2e-5)   # the paper's 1e-4 x 0.2 (loop_test_config)
  np.testing.assert_allclose(train[1]["lr/matching"], base_lr, rtol=1e-6)
  np.testing.assert_allclose(train[4]["lr/matching"], 0.1 * base_lr, rtol=1e-6)  # boundary 3
  assert len(evals) == 1 and evals[0]["step"] == STEPS
  assert all(k in evals[0] for k in ("eval/mae", "eval/abs_rel", "eval/tau"))
  assert (work / "pictures" / f"step_{STEPS:06d}_0.png").stat().st_size > 0
  steps = sorted(int(p.name) for p in (work / "checkpoints").iterdir() if p.name.isdigit())
  assert steps == [2, 4, 6, 8, 10]
  assert (work / "checkpoints" / str(STEPS) / "data" / "process_0-of-1.json").exists()


def test_init_from_a_run_loads_params_and_batch_stats(run_a, tmp_path, cache_dir):
  """`config.init_from` = another run's workdir: every parameter and BatchNorm statistic
  loads (nothing missing, nothing unused), and training starts at step 1."""
  work_a, _ = run_a
  work = tmp_path / "init_from"
  logs = _run_subprocess(work, {"train.compilation_cache_dir": cache_dir, "train.num_steps": 1,
                                "train.eval_every": 0, "init_from": str(work_a)})
  loaded = re.search(r"init_from \S+: loaded (\d+), skipped 0 \(init_dont_load\), missing 0 "
                     r"\(kept at init\), unused 0", logs[0])
  assert loaded and int(loaded.group(1)) == len(_final_params(work_a, STEPS)), logs[0][-3000:]
  stats = re.search(r"init_from \S+ batch_stats: loaded (\d+), skipped 0 \(init_dont_load\), "
                    r"missing 0", logs[0])
  assert stats and int(stats.group(1)) > 0, logs[0][-3000:]
  train, _ = _metrics(work)
  assert sorted(train) == [1]


def test_second_invocation_resumes(run_a, tmp_path, cache_dir):
  import shutil
  work_a, _ = run_a
  work = tmp_path / "resumed"
  shutil.copytree(work_a, work)
  logs = _run_subprocess(work, {"train.compilation_cache_dir": cache_dir,
                                "train.num_steps": STEPS + 2})
  assert f"resumed from {work / 'checkpoints'} step {STEPS} (workdir)" in logs[0]
  assert "training from scratch" not in logs[0]
  train, _ = _metrics(work)
  assert sorted(train) == list(range(1, STEPS + 3))
  assert (work / "checkpoints" / str(STEPS + 2)).is_dir()


def _seeded_random(test_name):
  """A `random.Random` for a test's kill moments; the seed is printed (pytest shows it with a
  failure) and DRIVEMVS_TEST_SEED=<seed> replays the same draws."""
  seed = int(os.environ.get("DRIVEMVS_TEST_SEED") or random.SystemRandom().randrange(2 ** 32))
  print(f"{test_name}: seed {seed} (replay: DRIVEMVS_TEST_SEED={seed})")
  return random.Random(seed)


def _kill_at(work, overrides, step, delay):
  """Starts the run in `work`, SIGKILLs it `delay` s after it logs `step`; returns its log."""
  proc = multihost.popen(["loop", CONFIG, str(work), overrides], multihost.worker_env(devices=1))
  seen = []
  for line in proc.stdout:
    seen.append(line)
    m = re.search(r"step (\d+)/%d" % STEPS, line)
    if m and int(m.group(1)) >= step:
      break
  time.sleep(delay)
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  assert any(f"step {step}/" in l for l in seen), "".join(seen[-20:])
  return seen


def test_exact_resume_after_sigkill(run_a, tmp_path, cache_dir):
  """Killed twice, first while the step-k checkpoint is being written (the loop logs step k
  and then saves it asynchronously), then at a random moment of a later step; the third
  invocation finishes. Losses of every step and the final parameters equal run A's bits."""
  work_a, _ = run_a
  work = tmp_path / "killed"
  overrides = json.dumps({"train.compilation_cache_dir": cache_dir})
  rng = _seeded_random("test_exact_resume_after_sigkill")
  save_step = rng.choice([2, 4])
  _kill_at(work, overrides, save_step, rng.uniform(0.0, 0.05))
  # Orbax commits a step by renaming its temporary folder to the step number: what survived
  # the kill (step 2's save may still have been finishing when step 4 was logged).
  ckpt_dir = work / "checkpoints"
  committed = sorted(int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit()) \
      if ckpt_dir.is_dir() else []
  later = rng.randint(save_step + 2, STEPS - 1)
  log = "".join(_kill_at(work, overrides, later, rng.uniform(0.0, 1.0)))
  if committed:
    assert f"step {committed[-1]} (workdir)" in log, (committed, log[-3000:])
  else:
    assert "training from scratch" in log, log[-3000:]
  _run_subprocess(work, {"train.compilation_cache_dir": cache_dir})
  train_k, _ = _metrics(work)
  train_a, _ = _metrics(work_a)
  assert sorted(train_k) == sorted(train_a)
  for s in train_a:
    assert train_k[s]["loss"] == train_a[s]["loss"], (s, save_step, later)
  pa, pk = _final_params(work_a, STEPS), _final_params(work, STEPS)
  assert sorted(pa) == sorted(pk) and len(pa) > 100
  for key in pa:
    np.testing.assert_array_equal(pk[key], pa[key], err_msg=key)


def _committed_steps(work):
  ckpt_dir = pathlib.Path(work) / "checkpoints"
  return sorted(int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit()) \
      if ckpt_dir.is_dir() else []


def test_sigterm_checkpoints_the_step_and_resumes_exactly(run_a, tmp_path, cache_dir):
  """SIGTERM a moment after a random step k is logged: the run exits 0 having committed a
  checkpoint at the step it stopped at (k or the next; odd steps are no periodic save) and
  no eval; the second invocation resumes there (profiling its first steps on the way). Losses of
  every step, the data iterator states both runs saved and the final parameters equal run
  A's bits (the loop prefetches one batch: the saved state must be of the consumed one)."""
  work_a, _ = run_a
  work = tmp_path / "terminated"
  rng = _seeded_random("test_sigterm_checkpoints_the_step_and_resumes_exactly")
  k, delay = rng.randint(3, STEPS - 3), rng.uniform(0.0, 0.3)
  proc = multihost.popen(["loop", CONFIG, str(work),
                          json.dumps({"train.compilation_cache_dir": cache_dir})],
                         multihost.worker_env(devices=1))
  seen = []
  for line in proc.stdout:
    seen.append(line)
    m = re.search(r"step (\d+)/%d" % STEPS, line)
    if m and int(m.group(1)) >= k:
      break
  time.sleep(delay)
  proc.send_signal(signal.SIGTERM)
  rest, _ = proc.communicate(timeout=600)
  log = "".join(seen) + rest
  assert proc.returncode == 0, (k, delay, log[-3000:])
  stopped = re.search(r"preempted: stopped after step (\d+)/%d, checkpoint (\S+) committed"
                      % STEPS, log)
  assert stopped, (k, delay, log[-3000:])
  stop = int(stopped.group(1))
  assert k <= stop < STEPS, (k, delay, stop)
  assert pathlib.Path(stopped.group(2)) == work / "checkpoints" / str(stop)
  assert _committed_steps(work)[-1] == stop, (k, delay, _committed_steps(work))
  assert not list((work / "checkpoints").glob("*tmp*"))
  train_t, evals_t = _metrics(work)
  assert sorted(train_t) == list(range(1, stop + 1)) and not evals_t, (k, delay)

  # The resumed run traces its first steps (up to 2): the stop step is random and may be 9.
  profile_start, profile_count = stop + 1, min(2, STEPS - stop)
  logs = _run_subprocess(work, {"train.compilation_cache_dir": cache_dir,
                                "train.profile_steps": [profile_start, profile_count]})
  assert f"resumed from {work / 'checkpoints'} step {stop} (workdir)" in logs[0]
  train_k, _ = _metrics(work)
  train_a, _ = _metrics(work_a)
  assert sorted(train_k) == sorted(train_a)
  for s in train_a:
    assert train_k[s]["loss"] == train_a[s]["loss"], (s, k, delay, stop)
  both = sorted(set(_committed_steps(work)) & set(_committed_steps(work_a)))
  assert STEPS in both
  for s in both:
    data = pathlib.Path("checkpoints", str(s), "data", "process_0-of-1.json")
    assert (work / data).read_text() == (work_a / data).read_text(), (s, k, delay, stop)
  pa, pk = _final_params(work_a, STEPS), _final_params(work, STEPS)
  assert sorted(pa) == sorted(pk) and len(pa) > 100
  for key in pa:
    np.testing.assert_array_equal(pk[key], pa[key], err_msg=key)
  traces = list((work / "profile" / "plugins" / "profile").glob("*/*.xplane.pb"))
  assert len(traces) == 1 and traces[0].stat().st_size > 0, traces
  profile_end = profile_start + profile_count - 1
  assert f"profile of steps {profile_start}-{profile_end} written to" in logs[0], (k, delay, stop)


def test_tensorboard_events_of_a_run(run_a):
  """tensorboard='auto' with tensorboardX installed: the train scalars, the three groups'
  learning rates, the eval metrics and picture and the config, as in metrics.jsonl."""
  pytest.importorskip("tensorboardX")
  from test_loop_helpers import tensorboard_events  # pylint: disable=g-import-not-at-top
  work, _ = run_a
  events = tensorboard_events(work / "tensorboard")
  scalars = {(tag, step): v for tag, step, kind, v in events if kind == "scalar"}
  train, evals = _metrics(work)
  for step, row in train.items():
    for key in ("loss", "l2_grads"):
      assert scalars[(f"train/{key}", step)] == pytest.approx(row[key], rel=1e-6)
    for group in ("matching", "tcc", "mono"):
      assert scalars[(f"lr/{group}", step)] == pytest.approx(row[f"lr/{group}"], rel=1e-6)
  assert scalars[("eval/abs_rel", STEPS)] == pytest.approx(evals[0]["eval/abs_rel"], rel=1e-6)
  png = (work / "pictures" / f"step_{STEPS:06d}_0.png").read_bytes()
  assert [(tag, step, v[3]) for tag, step, kind, v in events if kind == "image"] == [
      ("eval/picture_0", STEPS, png)]
  texts = [v for tag, _, kind, v in events if kind == "text"]
  assert len(texts) == 1 and '"num_steps": 10' in texts[0]


@pytest.fixture(scope="module")
def run_b(tmp_path_factory):
  """In-process, the conftest's 8 host devices: data=4, fsdp=2."""
  work = tmp_path_factory.mktemp("run_b")
  config = loop_test_config.get_config({"mesh.data": 4, "mesh.fsdp": 2,
                                        "train.eval_every": 0})
  state = loop.train_and_evaluate(config, work)
  return work, state


def _compare(rows, ref):
  """The total loss to rtol 1e-4 at every step. Step 1 (identical params) to 1e-5 in every
  term and the gradient norm; after that Adam turns reduction-order noise into parameter
  differences (measured: gradient norm 3.5e-3, temporal term 1.8e-4 relative by step 4), so
  the terms and gradient norms are held to 1e-2."""
  assert sorted(rows) == sorted(ref)
  steps = sorted(ref)
  np.testing.assert_allclose([rows[s]["loss"] for s in steps], [ref[s]["loss"] for s in steps],
                             rtol=1e-4)
  for key in ("loss", "depth", "temporal", "l2_grads"):
    np.testing.assert_allclose(rows[1][key], ref[1][key], rtol=1e-5, err_msg=key)
    np.testing.assert_allclose([rows[s][key] for s in steps], [ref[s][key] for s in steps],
                               rtol=1e-2, err_msg=key)


def test_sharded_equals_unsharded(run_a, run_b):
  _compare(_metrics(run_b[0])[0], _metrics(run_a[0])[0])


def test_params_and_opt_state_are_sharded(run_b):
  _, state = run_b
  specs = {p: x.sharding.spec for p, x in
           ((jax.tree_util.keystr(p), x) for p, x in
            jax.tree_util.tree_flatten_with_path(state.params)[0])}
  fsdp = [p for p, s in specs.items() if "fsdp" in str(s)]
  assert len(fsdp) > len(specs) // 3, (len(fsdp), len(specs))
  qkv = [p for p in specs if "combiner" in p and "qkv" in p and "kernel" in p][0]
  assert specs[qkv] == P("fsdp", None), specs[qkv]
  opt_sharded = [x for x in jax.tree.leaves(state.opt_state)
                 if hasattr(x, "sharding") and "fsdp" in str(x.sharding.spec)]
  assert len(opt_sharded) >= 2 * len(fsdp) - 4      # mu and nu of (nearly) every sharded param
  x = opt_sharded[0]
  assert x.addressable_shards[0].data.size * 2 == x.size


def test_two_processes_match_one_process(run_b, tmp_path, cache_dir):
  work = tmp_path / "two"
  _run_subprocess(work, {"mesh.data": 4, "mesh.fsdp": 2, "train.eval_every": 0,
                        "train.compilation_cache_dir": cache_dir}, devices=4, num_processes=2)
  _compare(_metrics(work)[0], _metrics(run_b[0])[0])
  assert (work / "checkpoints" / str(STEPS) / "data" / "process_1-of-2.json").exists()
