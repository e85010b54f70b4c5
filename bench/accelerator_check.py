"""One-shot accelerator check: parity, forward latency, train steps and memory in one table.

  bash bench/accelerator_check.sh                   # GPU / TPU: the sizes below; CPU: reduced
  bash bench/accelerator_check.sh --json OUT.json   # also every number as JSON
  bash bench/accelerator_check.sh --full            # the accelerator sizes on any backend
  bash bench/accelerator_check.sh --sections forward --budget forward=900   # more rows

Sections, in this order, each with a time budget (`--budget`): a row starts only while the
section's time so far plus its slowest row so far fits the budget (the first row always
runs); the rows left are listed as skipped, so the whole check stays under 8 minutes on one
GPU (the accelerator budgets add up to 7.5 minutes, start-up excluded).

  peak     f32 and bf16 matmul FLOP/s of one jitted n x n product: the practical limit the
           utilisations below are fractions of.
  parity   the public reference vectors (tests/data/*_public.safetensors that
           `python -m drivemvs_jax.tools.parity` runs: MVSAnywhere's five sets and the
           release's full-model and depth-range sets; `--full` or an accelerator runs all of
           them, the CPU preset two) on this backend. On GPU / TPU under
           `jax_default_matmul_precision='highest'`: their default f32 products run as TF32 /
           bf16 passes, whose ~1e-3 relative error is ten times the vectors' tolerances; CPU
           products are exact f32 at the default. Then the two full-model files (the CPU
           preset: MVSAnywhere's) with the model in bfloat16, their outputs' error statistics
           within `tools/parity_bf16.py`'s BF16_TOL. Any failing row makes the exit status 1.
  forward  latency (median after warm-up) of `mvsanywhere` and `full` at 640x480, N = 2 and
           7 sources, T = 1 and 4 frames, float32 and bfloat16, with the model FLOPs (matrix
           products and convolutions of the traced forward, loops counted as they run) per
           latency as a fraction of the same dtype's matmul peak, and XLA's compiled peak
           memory.
  train    the tiny and full train steps on one device (`configs/tiny.py`, batch 8;
           `configs/full.py:synthetic`, batch 1): step time, examples/s, model-FLOP
           utilisation (3 x the forward's matmul FLOPs per step time, against the f32 peak)
           and compiled peak memory.
  memory   the device's peak memory in use after each section (`peak_bytes_in_use`; on CPU,
           which keeps no such statistic, the process's peak resident set).

Presets: `accelerator` (above) is the default on GPU and TPU; `cpu` (the default on CPU,
so that CI runs the check): 64x96, the `test` widths standing in for `full` (6-block ViTs, 16
planes), N = 2, T = 1 and 2, float32 and bfloat16, the train step of the `test` widths at
64x96, T = 2, N = 2, batch 2, and two parity files.

Output: one markdown table (columns in `COLUMNS`), the parity tables of any failing file, and
with `--json OUT` the rows and the machine as JSON. Exit status 0; 1 when parity fails; 2 for
bad arguments.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import pathlib
import platform
import sys
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp

from bench import __main__ as bench_main
from bench import common

REPO = pathlib.Path(__file__).resolve().parents[1]
VECTORS = REPO / "tests" / "data"
SECTIONS = ("peak", "parity", "forward", "train", "memory")
COLUMNS = ("section", "case", "dtype", "wall s", "compile s", "time ms", "rate", "model GFLOP",
           "% of peak", "memory GB", "result")
# The parity's matmul precision per backend (module docstring).
PARITY_PRECISION = {"cpu": "default"}
DTYPE_NAMES = {"float32": "f32", "bfloat16": "bf16"}


@dataclasses.dataclass(frozen=True)
class Preset:
  """Sizes of one run of the check."""
  name: str
  image_hw: tuple[int, int]
  variants: tuple[tuple[str, str], ...]   # (what the row stands for, model variant)
  sources: tuple[int, ...]
  frames: tuple[int, ...]
  dtypes: tuple[str, ...]
  train: tuple[tuple[str, Callable[[], Any]], ...]   # (label, config factory)
  parity_files: tuple[str, ...] | None     # None: every file the parity tool runs
  bf16_parity_files: tuple[str, ...]       # full-model files also run in bfloat16
  peak_n: int
  repeats: int
  budgets: dict[str, float]


def _tiny_config():
  return bench_main._load_config("configs/tiny.py:batch=8")  # pylint: disable=protected-access


def _full_config():
  load = bench_main._load_config  # pylint: disable=protected-access
  # T=4, N=2 as the rows published before full.py's defaults became the release's T=6, N=7
  # (30 GB compiled peak per clip on the CPU backend, twice the time per step).
  return load("configs/full.py:synthetic,batch=1,frames=4,sources=2")


def _test_config():
  """The `test` widths (models/variants.py) in a run config at 64x96, T=2, N=2, batch 2."""
  from drivemvs_jax import config_lib  # pylint: disable=g-import-not-at-top
  return config_lib.base_config(variant="test", image_hw=(64, 96), frames=2, sources=2,
                                batch_size=2, num_steps=100)


PRESETS = {
    "accelerator": Preset(
        name="accelerator", image_hw=(480, 640),
        variants=(("mvsanywhere", "mvsanywhere"), ("full", "full")), sources=(2, 7),
        frames=(1, 4), dtypes=("float32", "bfloat16"),
        train=(("tiny", _tiny_config), ("full", _full_config)), parity_files=None,
        bf16_parity_files=("full_model_public.safetensors",
                           "release_full_model_public.safetensors"),
        peak_n=8192, repeats=5,
        budgets={"peak": 20, "parity": 110, "forward": 170, "train": 150}),
    "cpu": Preset(
        name="cpu", image_hw=(64, 96), variants=(("full", "test"),), sources=(2,),
        frames=(1, 2), dtypes=("float32", "bfloat16"), train=(("test", _test_config),),
        parity_files=("cost_volume_public.safetensors", "matching_encoder_public.safetensors"),
        bf16_parity_files=("full_model_public.safetensors",),
        peak_n=512, repeats=2,
        budgets={"peak": 20, "parity": 30, "forward": 45, "train": 90}),
}


# ------------------------------------------------------------------------------------------
# Rows and budgets.
# ------------------------------------------------------------------------------------------


class Section:
  """Runs the rows of one section within its time budget; collects rows, skips the rest."""

  def __init__(self, name: str, budget_s: float, rows: list[dict[str, Any]], log):
    self.name, self.budget_s, self.rows, self.log = name, budget_s, rows, log
    self.start = time.perf_counter()
    self.slowest = 0.0
    self.ran = 0

  def run(self, case: str, fn: Callable[[], dict[str, Any]], **fields) -> dict[str, Any] | None:
    """fn() -> row fields; None when skipped. Errors become the row's result."""
    elapsed = time.perf_counter() - self.start
    base = {"section": self.name, "case": case, **fields}
    if self.ran and elapsed + self.slowest > self.budget_s:
      self.rows.append({**base, "result": f"skipped: budget {self.name}={self.budget_s:g} s"})
      return None
    self.log(f"{self.name}: {case}")
    start = time.perf_counter()
    try:
      row = {**base, **fn()}
    except Exception as e:  # pylint: disable=broad-except
      # One row's failure (an accelerator's out-of-memory, say) must not lose the others.
      row = {**base, "result": f"error: {type(e).__name__}: {str(e).splitlines()[0][:160]}"}
    row["wall_s"] = time.perf_counter() - start
    row.setdefault("result", "ok")
    self.slowest = max(self.slowest, row["wall_s"])
    self.ran += 1
    self.rows.append(row)
    return row


def parity_files(preset: Preset) -> list[pathlib.Path]:
  """The vector files of the preset: all that the parity tool runs, or the preset's own."""
  if preset.parity_files is not None:
    return [VECTORS / name for name in preset.parity_files]
  from safetensors import safe_open  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.tools import parity  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.tools import parity_release  # pylint: disable=g-import-not-at-top
  release_sets = set(parity_release.SAMPLE_SETS) | {parity_release.DEPTH_RANGE_SET}
  out = []
  # The two full models first: within the budget they are what parity is about.
  first = ("full_model_public.safetensors", "release_full_model_public.safetensors")
  paths = sorted(VECTORS.glob("*_public.safetensors"),
                 key=lambda p: (first.index(p.name) if p.name in first else len(first), p.name))
  for path in paths:
    with safe_open(str(path), "np") as f:
      name = (f.metadata() or {}).get("set")
    if (path.name.startswith("release_") and name in release_sets) or (
        not path.name.startswith("release_") and name in parity.SETS):
      out.append(path)
  return out


def _parity_fields(title: str, checks: list, dtype: str, precision: str, note: str,
                   failures: list[str]) -> dict[str, Any]:
  """The row of one parity file's checks (the failing table appended to `failures`)."""
  from drivemvs_jax.tools import parity  # pylint: disable=g-import-not-at-top
  passed = sum(c.passed for c in checks)
  ok = passed == len(checks) and checks
  if not ok:
    failures.append(parity.format_table(title, checks))
  bad = [c.name for c in checks if not c.passed]
  return {"dtype": dtype, "checks_passed": passed, "checks": len(checks), "passed": bool(ok),
          "precision": precision,
          "result": (f"PASS {passed}/{len(checks)}" if ok else
                     f"FAIL {passed}/{len(checks)}: {', '.join(bad[:3])}") + f" ({note})"}


def parity_row(path: pathlib.Path, precision: str, failures: list[str]) -> dict[str, Any]:
  from drivemvs_jax.tools import parity  # pylint: disable=g-import-not-at-top
  context = (contextlib.nullcontext() if precision == "default"
             else jax.default_matmul_precision(precision))
  with context:
    title, checks = parity.file_checks(path)
  return _parity_fields(title, checks, "float32", precision, f"precision {precision}",
                        failures)


def bf16_parity_row(path: pathlib.Path, failures: list[str]) -> dict[str, Any]:
  """A full-model file with the model in bfloat16 (`tools/parity_bf16.py`: the outputs' error
  statistics against the float32 reference, within `BF16_TOL`)."""
  from drivemvs_jax.tools import parity_bf16  # pylint: disable=g-import-not-at-top
  title, checks = parity_bf16.file_checks(path)
  worst = max((parity_bf16.bound_fraction(c) for c in checks), default=0.0)
  return _parity_fields(title, checks, "bfloat16", "default",
                        f"worst statistic {100 * worst:.0f}% of its bound", failures)


def forward_fields(variant: str, image_hw, sources: int, frames: int, dtype: str,
                   repeats: int, peaks: dict[str, float]) -> dict[str, Any]:
  row = bench_main.forward_row(variant, image_hw, sources, frames, dtype, repeats,
                               peaks["float32"], remeasure_peak=False)
  latency_s = row["latency_ms"] / 1e3
  rate = row["matmul_gflop"] * 1e9 / latency_s
  return {**row, "compile_s": row["compile_s"], "time_ms": row["latency_ms"],
          "model_gflop": row["matmul_gflop"], "rate": rate, "rate_unit": "TFLOP/s",
          "fraction_of_peak": rate / peaks[dtype], "memory_bytes": row.get("peak_bytes")}


def train_fields(config, label: str, repeats: int, peaks: dict[str, float]) -> dict[str, Any]:
  # One device (what "per device" means below), the whole batch on it.
  config.mesh.data, config.mesh.fsdp, config.mesh.tensor = 1, 1, 1
  row = bench_main.train_config_row(config, label, repeats, devices=jax.local_devices()[:1],
                                    model_flops=True)
  dtype = row["dtype"] if row["dtype"] in peaks else "float32"
  return {**row, "dtype": dtype, "time_ms": 1e3 * row["step_s"],
          "rate": row["examples_per_s"], "rate_unit": "ex/s",
          "fraction_of_peak": row["model_gflop"] * 1e9 / row["step_s"] / peaks[dtype],
          "memory_bytes": row.get("peak_bytes")}


# ------------------------------------------------------------------------------------------
# The check.
# ------------------------------------------------------------------------------------------


def run_check(preset: Preset, sections: Sequence[str], budgets: dict[str, float],
              repeats: int, log) -> dict[str, Any]:
  """Every section's rows, the machine and the parity outcome (see the module docstring)."""
  backend = jax.default_backend()
  dev = jax.local_devices()[0]
  precision = PARITY_PRECISION.get(backend, "highest")
  results: dict[str, Any] = {
      "machine": {"device": getattr(dev, "device_kind", str(dev)), "backend": backend,
                  "devices": jax.device_count(), "cpu_count": os.cpu_count(),
                  "platform": platform.platform(), "jax": jax.__version__},
      "preset": preset.name, "parity_precision": precision, "budgets": budgets,
      "rows": [], "parity_failures": []}
  rows = results["rows"]
  peaks = {"float32": 1.0, "bfloat16": 1.0}

  def section(name):
    return Section(name, budgets[name], rows, log)

  if "peak" in sections or "forward" in sections or "train" in sections:
    sec = section("peak")
    for dtype in ("float32", "bfloat16"):
      def peak_fields(dtype=dtype):
        p = common.matmul_peak(preset.peak_n, jnp.dtype(dtype), repeats=max(3, repeats))
        peaks[dtype] = p["flops_per_s"]
        return {"time_ms": 1e3 * p["median_s"], "model_gflop": 2.0 * preset.peak_n ** 3 / 1e9,
                "rate": p["flops_per_s"], "rate_unit": "TFLOP/s", "fraction_of_peak": 1.0}
      sec.run(f"matmul {preset.peak_n}x{preset.peak_n}", peak_fields, dtype=dtype)
    results["peaks"] = dict(peaks)

  if "parity" in sections:
    sec = section("parity")
    jobs = [("float32", path) for path in parity_files(preset)]
    # The bfloat16 rows right after the float32 rows of the same files (the full models come
    # first): within the budget they are what follows.
    after = max((i + 1 for i, (_, p) in enumerate(jobs) if p.name in preset.bf16_parity_files),
                default=len(jobs))
    jobs[after:after] = [("bfloat16", VECTORS / n) for n in preset.bf16_parity_files]
    for dtype, path in jobs:
      case = path.name.replace("_public.safetensors", "")
      if dtype == "float32":
        fn = lambda path=path: parity_row(path, precision, results["parity_failures"])
      else:
        fn = lambda path=path: bf16_parity_row(path, results["parity_failures"])
      row = sec.run(case, fn, dtype=dtype)
      if row is not None and "passed" not in row:   # the file did not load or run
        row["passed"] = False
        results["parity_failures"].append(f"== {path} ({dtype}): {row['result']}")
    if "memory" in sections:
      memory_row(rows, "after parity")

  if "forward" in sections:
    sec = section("forward")
    h, w = preset.image_hw
    for frames in preset.frames:
      for sources in preset.sources:
        for dtype in preset.dtypes:
          for label, variant in preset.variants:
            name = label if label == variant else f"{label} ({variant} widths)"
            sec.run(f"{name} {h}x{w} N={sources} T={frames}",
                    lambda v=variant, n=sources, t=frames, d=dtype: forward_fields(
                        v, preset.image_hw, n, t, d, repeats, peaks), dtype=dtype)
    if "memory" in sections:
      memory_row(rows, "after forward")

  if "train" in sections:
    sec = section("train")
    for label, factory in preset.train:
      def fields(label=label, factory=factory):
        config = factory()
        h, w = config.data.image_hw
        out = train_fields(config, label, repeats, peaks)
        out["case_detail"] = (f"{h}x{w} N={config.data.num_sources} "
                              f"T={config.data.frames_per_clip} batch {out['batch']}")
        return out
      row = sec.run(label, fields, dtype="float32")
      if row is not None and "case_detail" in row:
        row["case"] = f"{label} {row.pop('case_detail')}"
    if "memory" in sections:
      memory_row(rows, "after train")

  results["parity_ok"] = not results["parity_failures"]
  return results


def memory_row(rows: list[dict[str, Any]], case: str) -> None:
  m = common.peak_memory()
  rows.append({"section": "memory", "case": case, "memory_bytes": m["bytes"],
               "result": m["source"]})


def _fmt(x: Any) -> str:
  if x is None:
    return "-"
  if isinstance(x, float):
    return f"{x:.3g}" if abs(x) < 1e4 else f"{x:.0f}"
  return str(x)


def format_table(results: dict[str, Any]) -> str:
  """The one markdown table (COLUMNS), with the machine above and the units below."""
  m = results["machine"]
  lines = [f"# drivemvs_jax accelerator check: {m['device']} ({m['backend']}, "
           f"{m['devices']} devices, jax {m['jax']}), preset {results['preset']}", "",
           "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
  for r in results["rows"]:
    rate = r.get("rate")
    if rate is not None:
      rate = (f"{_fmt(rate / 1e12)} TFLOP/s" if r.get("rate_unit") == "TFLOP/s"
              else f"{_fmt(rate)} {r['rate_unit']}")
    frac = r.get("fraction_of_peak")
    cells = [r["section"], r["case"], DTYPE_NAMES.get(r.get("dtype"), r.get("dtype")),
             _fmt(r.get("wall_s")), _fmt(r.get("compile_s")), _fmt(r.get("time_ms")), rate,
             _fmt(r.get("model_gflop")), None if frac is None else _fmt(100 * frac),
             None if r.get("memory_bytes") is None else _fmt(common.gb(r["memory_bytes"])),
             r.get("result")]
    lines.append("| " + " | ".join("-" if c is None else str(c) for c in cells) + " |")
  lines += [
      "",
      "wall s: the row's whole time (trace, compile, runs); time ms: the median forward or "
      "train step after warm-up; rate: model FLOPs per second (forward, peak) or examples "
      "per second (train); model GFLOP: matrix products and convolutions of the traced "
      "program, loops counted as they run (train: 3 x the training forward per step); "
      "% of peak: rate / the same dtype's matmul peak (train: model-FLOP utilisation against "
      "the f32 peak); memory GB (1e9 bytes): XLA's compiled peak of the row, or the peak in "
      "use (memory rows).",
      f"parity matmul precision: {results['parity_precision']}; "
      f"parity {'PASSED' if results['parity_ok'] else 'FAILED'}."]
  return "\n".join(lines)


def _budgets(text: str, preset: Preset) -> dict[str, float]:
  budgets = dict(preset.budgets)
  for item in filter(None, text.split(",")):
    key, sep, value = item.partition("=")
    try:
      seconds = float(value)
    except ValueError:
      seconds = -1.0
    if not sep or key not in budgets or seconds < 0:
      raise ValueError(f"--budget {item!r}: expected SECTION=SECONDS with SECTION one of "
                       f"{', '.join(budgets)}")
    budgets[key] = seconds
  return budgets


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="bash bench/accelerator_check.sh", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--preset", choices=("auto",) + tuple(PRESETS), default="auto",
                      help="sizes (auto: accelerator on GPU / TPU, cpu on CPU)")
  parser.add_argument("--full", action="store_true", help="the accelerator sizes on any backend")
  parser.add_argument("--sections", default=",".join(SECTIONS),
                      help=f"comma list of: {','.join(SECTIONS)}")
  parser.add_argument("--budget", default="", metavar="SECTION=S,...",
                      help="per-section time budgets in seconds, replacing the preset's")
  parser.add_argument("--repeats", type=int, default=0, help="timed runs per row")
  parser.add_argument("--json", default="", help="also write the results here as JSON")
  parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
  args = parser.parse_args(argv)
  name = "accelerator" if args.full else args.preset
  if name == "auto":
    name = "cpu" if jax.default_backend() == "cpu" else "accelerator"
  preset = PRESETS[name]
  sections = [s for s in args.sections.split(",") if s]
  unknown = sorted(set(sections) - set(SECTIONS))
  if unknown or not sections:
    parser.error(f"--sections {args.sections!r}: expected a comma list of {','.join(SECTIONS)}")
  try:
    budgets = _budgets(args.budget, preset)
  except ValueError as e:
    parser.error(str(e))
  if args.repeats < 0:
    parser.error(f"--repeats {args.repeats}: expected a positive count")
  log = (lambda *a: None) if args.quiet else (
      lambda *a: print(*a, file=sys.stderr, flush=True))
  results = run_check(preset, sections, budgets, args.repeats or preset.repeats, log)
  print(format_table(results))
  for text in results["parity_failures"]:
    print("\n" + text)
  if args.json:
    with open(args.json, "w", encoding="utf-8") as f:
      json.dump(results, f, indent=1, default=float)
  return 0 if results["parity_ok"] else 1


if __name__ == "__main__":
  sys.exit(main())
