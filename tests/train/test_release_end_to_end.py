"""The release form end to end through the command lines (issue 17 item 5).

`configs/release.py:size=test` (the release form at the `test` widths, 64x96, T=2, N=2) trains
2 steps with `train.py` on 2 devices (data parallel, batch 2), resumes to step 4 from its
checkpoint, is evaluated by `eval.py` on a small synthetic suite beside a LiDAR baseline, and
predicts a 4-frame exported synthetic clip with `python -m drivemvs_jax.predict`. Each command
is its own process, as a user runs them, all sharing one persistent compilation cache (the
resumed run reuses the first run's compiled train step).
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from drivemvs_jax.train import checkpoint

pytestmark = [pytest.mark.slow, pytest.mark.heavy]
ROOT = pathlib.Path(__file__).resolve().parents[2]
CONFIG = f"{ROOT / 'configs' / 'release.py'}:size=test"
CLIP_FRAMES = 4
CLIP_SEED = 1_000_000  # the held-out benchmark's seeds


def _env(cache_dir):
  env = dict(os.environ)
  # Two host devices instead of the test session's 8: the batch of 2 is split over them.
  flags = [f for f in env.get("XLA_FLAGS", "").split()
           if "xla_force_host_platform_device_count" not in f]
  env["XLA_FLAGS"] = " ".join(flags + ["--xla_force_host_platform_device_count=2"])
  env["JAX_PLATFORMS"] = "cpu"
  env["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
  env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
  return env


def _run(args, cache_dir, timeout=1800):
  proc = subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True,
                        cwd=ROOT, env=_env(cache_dir), timeout=timeout)
  assert proc.returncode == 0, (args, proc.stdout[-3000:], proc.stderr[-6000:])
  return proc


def _train(workdir, steps, cache_dir):
  return _run([ROOT / "train.py", "--config", CONFIG, "--workdir", workdir,
               f"--config.train.num_steps={steps}",
               f"--config.train.compilation_cache_dir={cache_dir}"], cache_dir)


def _train_rows(workdir):
  rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
  return {r["step"]: r for r in rows if "loss" in r}


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
  return os.environ.get("DRIVEMVS_TEST_JAX_CACHE") or str(tmp_path_factory.mktemp("jax_cache"))


@pytest.fixture(scope="module")
def trained(tmp_path_factory, cache_dir):
  """(workdir, first run's process, resumed run's process, params at step 2)."""
  work = tmp_path_factory.mktemp("release_run")
  first = _train(work, 2, cache_dir)
  params_2 = checkpoint.read_params_file(work / "checkpoints" / "2")
  resumed = _train(work, 4, cache_dir)
  return work, first, resumed, params_2


def test_trains_sharded_and_resumes_from_its_checkpoint(trained):
  work, first, resumed, params_2 = trained
  cfg = json.loads((work / "config.json").read_text())
  assert cfg["model"]["form"] == "release" and cfg["model"]["prompt_refiner"]["enabled"]
  assert cfg["model"]["combiner"]["prompt_fusion"] == "additive"
  logs = first.stderr + first.stdout
  assert "training from scratch" in logs, logs[-3000:]
  assert "2 global" in logs, logs[-3000:]  # the layout line: both devices in the mesh
  rlogs = resumed.stderr + resumed.stdout
  assert f"resumed from {work / 'checkpoints'} step 2 (workdir)" in rlogs, rlogs[-3000:]
  assert "training from scratch" not in rlogs
  rows = _train_rows(work)
  assert sorted(rows) == [1, 2, 3, 4]
  assert all(math.isfinite(r["loss"]) for r in rows.values())
  steps = sorted(int(p.name) for p in (work / "checkpoints").iterdir() if p.name.isdigit())
  assert steps[-1] == 4 and 2 in steps
  params_4 = checkpoint.read_params_file(work / "checkpoints" / "4")
  assert set(params_4) == set(params_2)
  changed = [k for k in params_2 if not np.array_equal(params_2[k], params_4[k])]
  assert len(changed) > len(params_2) // 2, f"{len(changed)} of {len(params_2)} changed"
  assert any(k.startswith("prompt_refiner/") for k in changed)  # the release's own parts learn
  assert any(k.startswith("cost_volume/hint_") for k in changed)


def test_eval_py_scores_the_run_beside_a_baseline(trained, tmp_path, cache_dir):
  work, *_ = trained
  out = tmp_path / "eval"
  proc = _run([ROOT / "eval.py", "--config", CONFIG, "--workdir", work, "--out", out,
               "--suite", "synthetic", "--baseline", "densify_linear",
               "--config.eval.synthetic.num_sequences=4",
               "--config.eval.synthetic.num_frames=4", "--config.eval.max_frames=2",
               "--config.eval.num_pictures=1"], cache_dir)
  metrics = json.loads((out / "metrics.json").read_text())
  assert "synthetic" in metrics, metrics.keys()
  rows = metrics["synthetic"]
  assert len(rows) == 2, rows.keys()  # the run and the baseline in one table
  for name, row in rows.items():
    for key in ("AbsRel", "MAE", "tau"):
      assert math.isfinite(row[key]), (name, key, row)
  assert (out / "frames.csv").stat().st_size > 0
  assert "AbsRel" in proc.stdout + proc.stderr


def test_predict_writes_finite_positive_depth(trained, tmp_path, cache_dir):
  work, *_ = trained
  clips = tmp_path / "clips"
  _run(["-m", "drivemvs_jax.data.synthetic", "export", "--out", clips, "--clips", 1,
        "--frames", CLIP_FRAMES, "--size", "64x96", "--seed", CLIP_SEED], cache_dir)
  clip = clips / "clip_000000"
  out = tmp_path / "pred"
  _run(["-m", "drivemvs_jax.predict", "--workdir", work, "--clip", clip, "--out", out,
        "--quiet", "--ply_stride", 4], cache_dir)
  summary = json.loads((out / "predict.json").read_text())
  assert summary["frames"] == CLIP_FRAMES, summary
  for f in range(CLIP_FRAMES):
    depth = np.load(out / "depth" / f"{f:06d}.npy")
    assert depth.shape == (64, 96)
    assert np.all(np.isfinite(depth))
    valid = depth > 0
    assert valid.mean() > 0.99  # same aspect ratio: no crop border
    assert (out / "depth" / f"{f:06d}.png").is_file()
    assert (out / "ply" / f"{f:06d}.ply").is_file()
