"""The training loop end to end on the `test` model (train/loop.py, train/step.py, train.py).

Every process here pays over a minute before its first step on a 2-core CPU (tracing the
train step, loading it from the persistent compilation cache), so the runs are few and shared:
one uninterrupted 1-device run `A` (a subprocess that populates the cache the later 1-device
runs load from); in CI, a run resumed from run A's step 2 and stopped by SIGTERM at a random
step, and its finishing run, held to run A; in the heavy tier (`-m heavy`), a 1-step
`init_from` run, a NaN-weights run, a workdir SIGKILLed while a checkpoint is written, finished
and then extended, and one 2-process x 2-device run (data=2, fsdp=2) held to run A. The
state's FSDP layout is checked without training (tests/train/test_builder.py). Every test here
is marked slow.
"""

import json
import os
import pathlib
import random
import re
import shutil
import signal
import time

import numpy as np
import pytest

import loop_test_config
import multihost
from drivemvs_jax.train import checkpoint

pytestmark = pytest.mark.slow
# Every step of these runs costs 2-4 s of the (unoptimised, shared) CPU; 6 steps keep three
# periodic saves (2, 4, 6) and a step after the learning-rate boundary at 3.
STEPS = 6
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
  """1 device, STEPS steps from scratch, uninterrupted."""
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
  assert _committed_steps(work) == list(range(2, STEPS + 1, 2))
  assert (work / "checkpoints" / str(STEPS) / "data" / "process_0-of-1.json").exists()


@pytest.mark.heavy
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


@pytest.mark.heavy
def test_non_finite_weights_stop_the_run_naming_the_terms(run_a, tmp_path, cache_dir):
  """`init_from` weights with one NaN kernel (run A's otherwise, so the compiled step is run
  A's): the loop's finite check stops the run at step 1 with NonFiniteError naming the
  non-finite loss terms, saves nothing and exits non-zero."""
  from safetensors.numpy import save_file  # pylint: disable=g-import-not-at-top
  work_a, _ = run_a
  flat = {f"params/{k}": v for k, v in _final_params(work_a, STEPS).items()}
  flat.update({f"batch_stats/{k}": v for k, v in checkpoint.read_params_file(
      work_a / "checkpoints" / str(STEPS), "batch_stats").items()})
  poisoned = sorted(k for k in flat if "matching_encoder" in k and k.endswith("kernel"))[0]
  flat[poisoned] = np.full_like(flat[poisoned], np.nan)
  weights = tmp_path / "nan_weights.safetensors"
  save_file(flat, str(weights))
  work = tmp_path / "non_finite"
  proc = multihost.popen(["loop", CONFIG, str(work), json.dumps(
      {"train.compilation_cache_dir": cache_dir, "train.eval_every": 0,
       "init_from": str(weights)})], multihost.worker_env(devices=1))
  log, _ = proc.communicate(timeout=900)
  assert proc.returncode != 0, log[-3000:]
  error = re.search(r"NonFiniteError: step 1: non-finite (.+) \(loss=nan\); stopping \(last "
                    r"checkpoint: None\)", log)
  assert error, (poisoned, log[-3000:])
  named = set(error.group(1).split(", "))
  # The total, the gradient norm and the terms the NaN features reach (the depth term leaves
  # out non-finite pixels, of the GT and of the prediction alike, so it may stay finite).
  assert {"loss", "l2_grads"} <= named and named & {"normals", "temporal", "sky", "grad"}, named
  assert _committed_steps(work) == []


def _seeded_random(test_name):
  """A `random.Random` for a test's kill moments; the seed is printed (pytest shows it with a
  failure) and DRIVEMVS_TEST_SEED=<seed> replays the same draws."""
  seed = int(os.environ.get("DRIVEMVS_TEST_SEED") or random.SystemRandom().randrange(2 ** 32))
  print(f"{test_name}: seed {seed} (replay: DRIVEMVS_TEST_SEED={seed})")
  return random.Random(seed)


def _signal_at(work, overrides, step, delay, signum):
  """Starts a run in `work` and sends it `signum` `delay` s after it logs `step`.

  Returns (the process, the lines read so far); the caller reads the rest."""
  proc = multihost.popen(["loop", CONFIG, str(work), json.dumps(overrides)],
                         multihost.worker_env(devices=1))
  seen = []
  for line in proc.stdout:
    seen.append(line)
    m = re.search(r"step (\d+)/%d" % STEPS, line)
    if m and int(m.group(1)) >= step:
      break
  time.sleep(delay)
  proc.send_signal(signum)
  return proc, seen


def _committed_steps(work):
  ckpt_dir = pathlib.Path(work) / "checkpoints"
  return sorted(int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit()) \
      if ckpt_dir.is_dir() else []


def _assert_finished_run_equals_run_a(work, work_a, why):
  """A run finished after an interruption: every step's loss, the data iterator states both
  runs saved (the loop prefetches one batch: the saved state must be of the consumed one) and
  the final parameters equal run A's bits."""
  train_k, _ = _metrics(work)
  train_a, _ = _metrics(work_a)
  assert sorted(train_k) == sorted(train_a), why
  for s in train_a:
    assert train_k[s]["loss"] == train_a[s]["loss"], (s, why)
  both = sorted(set(_committed_steps(work)) & set(_committed_steps(work_a)))
  assert STEPS in both
  for s in both:
    data = pathlib.Path("checkpoints", str(s), "data", "process_0-of-1.json")
    assert (work / data).read_text() == (work_a / data).read_text(), (s, why)
  pa, pk = _final_params(work_a, STEPS), _final_params(work, STEPS)
  assert sorted(pa) == sorted(pk) and len(pa) > 100
  for key in pa:
    np.testing.assert_array_equal(pk[key], pa[key], err_msg=key)


def _workdir_at_step(work_a, work, step):
  """`work` as run A's workdir was after `step`: its config, that step's checkpoint and the
  train rows of steps 1..step (the loop appends to metrics.jsonl)."""
  (work / "checkpoints").mkdir(parents=True)
  shutil.copytree(work_a / "checkpoints" / str(step), work / "checkpoints" / str(step))
  shutil.copy(work_a / "config.json", work / "config.json")
  rows = [json.loads(l) for l in (work_a / "metrics.jsonl").read_text().splitlines()]
  (work / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows
                                              if "loss" in r and r["step"] <= step))


def test_sigterm_commits_the_step_reached_and_the_next_run_resumes_bit_identically(
    run_a, tmp_path, cache_dir):
  """`train.py` gets SIGTERM a moment after a random step k: it exits 0 having committed a
  checkpoint at the step it stopped at (k or the next; odd steps are no periodic save) and runs
  no eval. The next invocation resumes there (profiling its first steps on the way) and ends
  with run A's losses, data iterator states and parameters, bit for bit.

  The interrupted process starts from run A's step-2 checkpoint (a workdir as run A left it
  after step 2), not from scratch: run A is the from-scratch start, and this spares the test a
  third model init and two steps (~10 s of a 2-core CPU with nothing beside it)."""
  work_a, _ = run_a
  work = tmp_path / "sigterm"
  cached = {"train.compilation_cache_dir": cache_dir}
  rng = _seeded_random("test_sigterm_commits_the_step_reached_and_the_next_run_resumes")
  start = 2
  k, delay = rng.randint(start + 1, STEPS - 2), rng.uniform(0.0, 0.3)
  why = dict(k=k, delay=delay)
  _workdir_at_step(work_a, work, start)

  proc, seen = _signal_at(work, cached, k, delay, signal.SIGTERM)
  rest, _ = proc.communicate(timeout=600)
  log = "".join(seen) + rest
  assert proc.returncode == 0, (why, log[-3000:])
  assert f"resumed from {work / 'checkpoints'} step {start} (workdir)" in log, (why, log[-3000:])
  stopped = re.search(r"preempted: stopped after step (\d+)/%d, checkpoint (\S+) committed"
                      % STEPS, log)
  assert stopped, (why, log[-3000:])
  stop = int(stopped.group(1))
  assert k <= stop < STEPS, (why, stop)
  assert pathlib.Path(stopped.group(2)) == work / "checkpoints" / str(stop)
  assert _committed_steps(work)[-1] == stop, (why, _committed_steps(work))
  assert not list((work / "checkpoints").glob("*tmp*"))
  train_t, evals_t = _metrics(work)
  assert sorted(train_t) == list(range(1, stop + 1)) and not evals_t, why

  # The finishing run traces its first steps (up to 2: the stop step may be STEPS - 1).
  profile_start, profile_count = stop + 1, min(2, STEPS - stop)
  # (No eval: run A's evaluation is checked above; the parameters are what must match.)
  logs = _run_subprocess(work, {**cached, "train.eval_every": 0,
                                "train.profile_steps": [profile_start, profile_count]})
  assert f"resumed from {work / 'checkpoints'} step {stop} (workdir)" in logs[0]
  _assert_finished_run_equals_run_a(work, work_a, (why, stop))
  traces = list((work / "profile" / "plugins" / "profile").glob("*/*.xplane.pb"))
  assert len(traces) == 1 and traces[0].stat().st_size > 0, traces
  profile_end = profile_start + profile_count - 1
  assert f"profile of steps {profile_start}-{profile_end} written to" in logs[0], (why, stop)


def test_resume_with_another_model_is_refused_naming_the_key(run_a, tmp_path, cache_dir):
  """A workdir resumed with a changed model config (a default changed in a config file since
  the run started): the loop stops before Orbax's restore with the key, both values and the
  override that resumes, and leaves the run's config.json as it was (eval and predict read
  the model from it)."""
  work_a, _ = run_a
  work = tmp_path / "changed"
  _workdir_at_step(work_a, work, 2)
  before = (work / "config.json").read_text()
  proc = multihost.popen(["loop", CONFIG, str(work), json.dumps(
      {"train.compilation_cache_dir": cache_dir, "model.prompt_refiner.enabled": True})],
      multihost.worker_env(devices=1))
  log, _ = proc.communicate(timeout=600)
  assert proc.returncode != 0, log[-3000:]
  assert re.search(r"ResumeMismatchError: \S+/checkpoints/2: its parameters do not fit "
                   r"--config's model \(", log), log[-3000:]
  assert re.search(r"\(\d+ not in the checkpoint \(e.g. prompt_refiner/", log), log[-3000:]
  assert ("model.prompt_refiner.enabled (saved False, --config True): resume with "
          "--config.model.prompt_refiner.enabled=False, or train into a new workdir") in log, \
      log[-3000:]
  assert (work / "config.json").read_text() == before
  assert _committed_steps(work) == [2]


@pytest.mark.heavy
def test_sigkill_while_saving_keeps_committed_steps_and_a_second_invocation_extends(
    run_a, tmp_path, cache_dir):
  """One workdir through three invocations.

  1. SIGKILL 0-50 ms after step 2 or 4 is logged: the loop logs step k and then saves it
     asynchronously, so the kill lands while the step-k checkpoint is being written (and
     in the middle of step k+1); only committed steps survive.
  2. The finishing run resumes from what survived (or from scratch) and ends with run A's
     losses, data iterator states and parameters, bit for bit.
  3. A second invocation with 2 more steps resumes from the finished run's last step.
  """
  work_a, _ = run_a
  work = tmp_path / "killed"
  cached = {"train.compilation_cache_dir": cache_dir}
  rng = _seeded_random("test_sigkill_while_saving_keeps_committed_steps")
  save_step, delay = rng.choice([2, 4]), rng.uniform(0.0, 0.05)
  why = dict(save_step=save_step, delay=delay)

  proc, seen = _signal_at(work, cached, save_step, delay, signal.SIGKILL)
  proc.wait()
  assert any(f"step {save_step}/" in l for l in seen), "".join(seen[-20:])
  # Orbax commits a step by renaming its temporary folder to the step number: what survived
  # the kill (step 2's save may still have been finishing when step 4 was logged).
  committed = _committed_steps(work)

  logs = _run_subprocess(work, cached)
  if committed:
    assert f"resumed from {work / 'checkpoints'} step {committed[-1]} (workdir)" in logs[0], (
        committed, why, logs[0][-3000:])
  else:
    assert "training from scratch" in logs[0], (why, logs[0][-3000:])
  _assert_finished_run_equals_run_a(work, work_a, (why, committed))

  logs = _run_subprocess(work, {**cached, "train.num_steps": STEPS + 2, "train.eval_every": 0})
  assert f"resumed from {work / 'checkpoints'} step {STEPS} (workdir)" in logs[0]
  assert "training from scratch" not in logs[0]
  train, _ = _metrics(work)
  assert sorted(train) == list(range(1, STEPS + 3))
  assert (work / "checkpoints" / str(STEPS + 2)).is_dir()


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
  assert len(texts) == 1 and f'"num_steps": {STEPS}' in texts[0]


def _compare(rows, ref):
  """Every step's loss terms to rtol 1e-4 and the total to 1e-5, the gradient norm to 2e-4.

  Measured between 2 processes x 2 devices (data=2, fsdp=2) and 1 device over 4 steps: the
  total loss within 2.0e-7 (relative), the terms within 4.3e-6 and the gradient norm within
  4.8e-6, except step 1's gradient norm at 3.8e-5 (its gradients are summed over the devices'
  batch slices and reduce-scattered in another order than the 1-device sum)."""
  assert sorted(rows) == sorted(ref)
  steps = sorted(ref)
  np.testing.assert_allclose([rows[s]["loss"] for s in steps], [ref[s]["loss"] for s in steps],
                             rtol=1e-5)
  for key, rtol in (("depth", 1e-4), ("temporal", 1e-4), ("normals", 1e-4), ("grad", 1e-4),
                    ("sky", 1e-4), ("l2_grads", 2e-4)):
    np.testing.assert_allclose([rows[s][key] for s in steps], [ref[s][key] for s in steps],
                               rtol=rtol, err_msg=key)


TWO_PROCESS_STEPS = 4


@pytest.mark.heavy
def test_two_processes_sharded_match_one_device(run_a, tmp_path, cache_dir):
  """2 processes x 2 devices, data=2 x fsdp=2 (parameters and optimiser state split over
  the processes' devices, each process reading its own half of the batch): the first steps
  equal run A's on one device."""
  work = tmp_path / "two"
  _run_subprocess(work, {"mesh.data": 2, "mesh.fsdp": 2, "train.eval_every": 0,
                        "train.num_steps": TWO_PROCESS_STEPS,
                        "train.compilation_cache_dir": cache_dir}, devices=2, num_processes=2)
  ref = {s: r for s, r in _metrics(run_a[0])[0].items() if s <= TWO_PROCESS_STEPS}
  _compare(_metrics(work)[0], ref)
  last = work / "checkpoints" / str(TWO_PROCESS_STEPS) / "data"
  assert (last / "process_1-of-2.json").exists()
