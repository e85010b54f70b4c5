"""bench/accelerator_check.sh on CPU (reduced sizes): one table, consistent numbers; and the
compile-only FSDP memory rows' helpers (their compiles are too slow for CI: README)."""
import json
import math
import os
import pathlib
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from bench import accelerator_check
from bench import common
from bench import train_memory

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _cpu_env():
  """A user's CPU environment: one host device (the tests' 8 forced devices removed)."""
  flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "",
                 os.environ.get("XLA_FLAGS", "")).strip()
  return dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags, PYTHON=sys.executable)


def _table_rows(text):
  lines = [l for l in text.splitlines() if l.startswith("|")]
  header = [c.strip() for c in lines[0].strip("|").split("|")]
  assert lines[1].startswith("|---")
  return header, [[c.strip() for c in l.strip("|").split("|")] for l in lines[2:]]


# The CPU preset's train row compiles the `test` widths' train step, minutes on a 2-core CPU:
# CI leaves the section out; DRIVEMVS_CHECK_SECTIONS=peak,parity,forward,train,memory runs it.
SECTIONS = os.environ.get("DRIVEMVS_CHECK_SECTIONS", "peak,parity,forward,memory")
# A forward budget of 1 s runs the section's first row (a row always runs first) and skips the
# other three (the budget rule, each 13-15 s of a 2-core CPU); DRIVEMVS_CHECK_BUDGET="" runs
# them within the CPU preset's own budget.
BUDGET = os.environ.get("DRIVEMVS_CHECK_BUDGET", "forward=1")


@pytest.mark.slow
def test_check_runs_on_cpu_and_prints_one_consistent_table(tmp_path):
  out = tmp_path / "check.json"
  res = subprocess.run(["bash", str(ROOT / "bench" / "accelerator_check.sh"), "--json",
                        str(out), "--quiet", "--sections", SECTIONS]
                       + (["--budget", BUDGET] if BUDGET else []), cwd=tmp_path,
                       env=_cpu_env(), capture_output=True, text=True, timeout=900,
                       check=False)
  assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
  assert "backend cpu, preset cpu" in res.stderr
  header, cells = _table_rows(res.stdout)
  assert tuple(header) == accelerator_check.COLUMNS
  assert all(len(row) == len(header) for row in cells), cells
  results = json.loads(out.read_text())
  rows = results["rows"]
  assert len(rows) == len(cells)
  assert [r["section"] for r in rows] == [c[0] for c in cells]
  assert results["preset"] == "cpu" and results["parity_ok"]
  assert "parity PASSED" in res.stdout and "parity matmul precision: default" in res.stdout
  by_section = {}
  for r in rows:
    assert not r["result"].startswith("error"), r
    by_section.setdefault(r["section"], []).append(r)
  assert set(by_section) == {"peak"} | set(SECTIONS.split(","))
  measured = lambda s: [r for r in by_section[s] if not r["result"].startswith("skipped")]
  peaks = results["peaks"]
  assert [r["dtype"] for r in by_section["peak"]] == ["float32", "bfloat16"]
  assert all(peaks[d] > 0 and math.isfinite(peaks[d]) for d in ("float32", "bfloat16"))
  # Parity: every file that ran passed all its rows; the full model in bfloat16 is a row.
  assert [r["case"] for r in by_section["parity"] if r["dtype"] == "bfloat16"] == ["full_model"]
  for r in measured("parity"):
    assert r["passed"] and r["checks_passed"] == r["checks"] > 0
    assert r["result"].startswith("PASS")
  # Forward: rate = model FLOPs / latency, % of peak = rate / that dtype's peak.
  assert measured("forward")
  if BUDGET == "forward=1":
    assert [r["result"].startswith("skipped: budget forward=1 s")
            for r in by_section["forward"]] == [False, True, True, True], by_section["forward"]
  for r in measured("forward"):
    for key in ("compile_s", "time_ms", "model_gflop", "rate", "memory_bytes", "wall_s"):
      assert r[key] > 0 and math.isfinite(r[key]), (key, r)
    assert r["rate"] == pytest.approx(r["model_gflop"] * 1e9 / (r["time_ms"] / 1e3), rel=1e-9)
    assert r["fraction_of_peak"] == pytest.approx(r["rate"] / peaks[r["dtype"]], rel=1e-9)
  # Train: examples/s = batch / step time; utilisation = model FLOPs / step time / f32 peak.
  for r in measured("train") if "train" in by_section else []:
    assert r["rate"] == pytest.approx(r["batch"] / (r["time_ms"] / 1e3), rel=1e-9)
    assert r["fraction_of_peak"] == pytest.approx(
        r["model_gflop"] * 1e9 / (r["time_ms"] / 1e3) / peaks["float32"], rel=1e-9)
    # Executed products include the backward and recomputation: more than the forward.
    assert r["executed_gflop"] > r["model_gflop"] / 3 > 0
  assert all(r["memory_bytes"] > 0 for r in by_section["memory"])
  # The printed cells are the JSON's numbers.
  fmt = accelerator_check._fmt  # pylint: disable=protected-access
  for r, c in zip(rows, cells):
    if r["section"] == "forward" and "rate" in r:
      assert c[6] == f"{fmt(r['rate'] / 1e12)} TFLOP/s"
      assert c[8] == fmt(100 * r["fraction_of_peak"])


@pytest.mark.parametrize("argv,flag", [(["--budget", "forwrd=5"], "--budget 'forwrd=5'"),
                                       (["--sections", "peak,nope"], "--sections 'peak,nope'")])
def test_bad_arguments_name_the_flag_and_exit_2(argv, flag, capsys):
  with pytest.raises(SystemExit) as exit_info:
    accelerator_check.main(argv)
  assert exit_info.value.code == 2
  assert flag in capsys.readouterr().err.strip().splitlines()[-1]


def test_sections_skip_rows_past_their_budget():
  rows = []
  section = accelerator_check.Section("forward", 0.0, rows, lambda *a: None)
  assert section.run("first", lambda: {"time_ms": 1.0}) is not None   # always runs
  assert section.run("second", lambda: {"time_ms": 1.0}) is None
  failing = accelerator_check.Section("train", 100.0, rows, lambda *a: None)
  failing.run("broken", lambda: 1 / 0)
  assert [r["result"].split(":")[0] for r in rows] == ["ok", "skipped", "error"]


def test_matmul_flops_count_loops_as_they_run():
  def f(x, w, k):
    y = jax.lax.scan(lambda c, wi: (jnp.tanh(c @ wi), None), x, w)[0]      # 10 x 16^3
    img = y.reshape(1, 16, 16, 1)
    z = jax.lax.conv_general_dilated(img, k, (1, 1), "SAME",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    z = jax.checkpoint(lambda a: a @ jnp.ones((8, 4)))(z)
    return jax.lax.map(lambda r: r @ jnp.ones((4, 4)), z.reshape(-1, 4, 4)).sum()

  args = (jnp.ones((16, 16)), jnp.ones((10, 16, 16)), jnp.ones((3, 3, 1, 8)))
  _, _, flops = common.compile_with_flops(f, *args)
  assert flops == 10 * 2 * 16**3 + 2 * 256 * 8 * 9 + 2 * 256 * 8 * 4 + 64 * 2 * 4**3


def test_fsdp_table_and_fits():
  assert common.fits(15e9) == list(common.ACCELERATOR_MEMORY)
  assert common.fits(50e9) == ["A100-80GB", "H100-80GB"]
  assert common.fits(100e9) == []
  assert train_memory.parse_batches("", 8) == [8, 16, 32]
  with pytest.raises(ValueError, match="--batches '12'"):
    train_memory.parse_batches("12", 8)
  rows = [{"config": "configs/full.py", "devices": 8, "batch": 8, "per_device_batch": 1.0,
           "mesh": {"data": 1, "fsdp": 8, "tensor": 1}, "compile_s": 200.0,
           "argument_bytes": 2e9, "temp_bytes": 14e9, "peak_bytes": 16.5e9,
           "fits": common.fits(16.5e9)},
          {"config": "configs/full.py", "devices": 8, "batch": 16, "per_device_batch": 2.0,
           "mesh": {"data": 1, "fsdp": 8, "tensor": 1}, "error": "killed"}]
  header, cells = _table_rows(train_memory.format_fsdp_table(rows))
  assert len(header) == 10 and all(len(c) == 10 for c in cells)
  assert cells[0][2] == "fsdp=8" and cells[0][8] == "16.50"
  assert cells[0][9] == "TPU v4, A100-40GB, A100-80GB, H100-80GB"
  assert cells[1][9].startswith("error")
