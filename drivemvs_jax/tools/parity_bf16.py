"""bfloat16 accuracy of the full models on the public reference vectors.

    python -m drivemvs_jax.tools.parity tests/data/full_model_public.safetensors \
        tests/data/release_full_model*_public.safetensors --dtype bfloat16

The full-model files (MVSAnywhere's `full_model` through the `vectors` port, the release's
sample sets through the release form in every prompt mode they hold) run with the model
computing in bfloat16 (`model.dtype='bfloat16'`: every matrix product, convolution and
activation; parameters, the cost volume's geometry, the depth decoding and the prompt refiner
stay float32) and their outputs are compared with the float32 PyTorch references.

bfloat16 keeps 8 significant bits (relative rounding 2^-9, 0.2 %), and its rounding noise
grows over the ViT blocks (the last block's tokens are ~1 % off in relative RMS on these
files), so element-wise float32 tolerances do not apply: each output gets summary statistics
instead, bounded by `BF16_TOL`: depths by the mean and the 99th percentile of |d - ref| / ref
over the pixels (the mean is what a benchmark's AbsRel sees, the percentile the worst
regions), sky probabilities by their mean |p - ref|. The bounds are about twice what this port
measures on the public files on XLA:CPU (the measured values beside them); an accelerator's
bfloat16 products round their inputs and outputs alike but may accumulate in another order.
They catch a bfloat16 path that breaks (non-finite values, a wrong cast, a layer that
saturates) and bound its drift; they are not a float32-grade parity. What bfloat16 costs a
trained model on the benchmark is measured in the README (Speed and memory).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from drivemvs_jax.convert import common
from drivemvs_jax.tools import parity
from drivemvs_jax.tools import parity_release
from drivemvs_jax.tools.parity import Check

DTYPE = "bfloat16"


@dataclasses.dataclass(frozen=True)
class Bf16Tol:
  """Bounds of one output's error statistics in bfloat16."""
  mean_rel: float = 0.0   # depths: mean |d - ref| / ref
  p99_rel: float = 0.0    # depths: 99th percentile of |d - ref| / ref
  mean_abs: float = 0.0   # probabilities: mean |p - ref|


# About 2x the statistics measured on the public files (XLA:CPU; the largest over the
# files, samples, scales and modes; the measured value and where beside each).
BF16_TOL = {
    # MVSAnywhere `full_model` (pass 0 and one refinement pass, scales s0..s3): mean 1.71e-2,
    # p99 7.42e-2 (both pass0/depth_pred_s0)
    "depth": Bf16Tol(mean_rel=3.5e-2, p99_rel=1.5e-1),
    "sky": Bf16Tol(mean_abs=8e-3),  # 3.76e-3 (sky_pred_s0)
    # The release form (refined and preliminary depths, every mode of the three sample
    # files): mean 2.22e-2, p99 7.50e-2 (both mode none, s0)
    "release_depth": Bf16Tol(mean_rel=4.5e-2, p99_rel=1.5e-1),
    "release_sky": Bf16Tol(mean_abs=7e-3),  # 3.22e-3 (full_model_n2, sky_pred_s0)
}


def relative_error_stats(got: Any, ref: Any) -> tuple[float, float]:
  """(mean, 99th percentile) of |got - ref| / |ref| over every element, in float64; NaN-free
  inputs expected (a non-finite value makes both inf)."""
  got = np.asarray(got, np.float64)
  ref = np.asarray(ref, np.float64)
  if got.shape != ref.shape:
    raise ValueError(f"shapes differ: {got.shape} vs reference {ref.shape}")
  if not np.all(np.isfinite(got)):
    return float("inf"), float("inf")
  rel = np.abs(got - ref) / np.abs(ref)
  return float(rel.mean()), float(np.quantile(rel, 0.99))


def _stat(name: str, shape, value: float, bound: float, what: str) -> Check:
  ok = bool(np.isfinite(value) and value <= bound)
  return Check(name, tuple(shape), value, float("nan"), f"{what} <= {bound:g}", int(not ok), 1,
               ok)


def bound_fraction(check: Check) -> float:
  """A statistic row's value as a fraction of its bound (the `<= bound` of its `tol`)."""
  return check.max_abs / float(check.tol.rsplit("<=", 1)[1])


def depth_checks(name: str, got: Any, ref: Any, tol: Bf16Tol) -> list[Check]:
  """Two rows: the mean and the 99th percentile of the relative depth error."""
  mean, p99 = relative_error_stats(got, ref)
  shape = np.shape(ref)
  return [_stat(name + " [mean rel]", shape, mean, tol.mean_rel, "mean |d-ref|/ref"),
          _stat(name + " [p99 rel]", shape, p99, tol.p99_rel, "p99 |d-ref|/ref")]


def probability_check(name: str, got: Any, ref: Any, tol: Bf16Tol) -> Check:
  got = np.asarray(got, np.float64)
  ref = np.asarray(ref, np.float64)
  value = float(np.abs(got - ref).mean()) if np.all(np.isfinite(got)) else float("inf")
  return _stat(name + " [mean abs]", ref.shape, value, tol.mean_abs, "mean |p-ref|")


def mvsanywhere_checks(vf: common.VectorFile, tol: Mapping[str, Bf16Tol] = BF16_TOL
                       ) -> list[Check]:
  """A `full_model` file through the `vectors` port in bfloat16: the pass-0 and final depths
  and sky probabilities of every scale."""
  run = parity.run_full_model(vf, dtype=DTYPE)
  out, ref = run.out, vf.outputs
  checks: list[Check] = []
  for i, depth in enumerate(out["aux"]["passes"][0]["depth_scales"]):
    name = f"pass0/depth_pred_s{i}_b1hw"
    checks += depth_checks("outputs/" + name, depth[:, 0], ref[name][:, 0], tol["depth"])
  for i in range(len(out["depth_scales"])):
    sfx = f"_s{i}_b1hw"
    checks += depth_checks("outputs/depth_pred" + sfx, out["depth_scales"][i][:, 0],
                           ref["depth_pred" + sfx][:, 0], tol["depth"])
    checks.append(probability_check("outputs/sky_pred" + sfx, out["sky_prob"][i][:, 0],
                                    ref["sky_pred" + sfx][:, 0], tol["sky"]))
  return checks


def release_checks(path: Any, vf: common.VectorFile, tol: Mapping[str, Bf16Tol] = BF16_TOL
                   ) -> list[Check]:
  """A release sample file through the release form in bfloat16, every mode it holds: the
  refined and preliminary depths and the sky probabilities."""
  checks: list[Check] = []
  for mode, prefix in parity_release.file_modes(vf):
    run = parity_release.run_release(vf, mode, path=path, dtype=DTYPE)
    out = run.out
    ref = {k[len(prefix):]: v for k, v in vf.outputs.items() if k.startswith(prefix)}
    for i in range(4):
      sfx = f"_s{i}_b1hw"
      name, want = _reference_depth(ref, sfx)
      if want is not None:
        checks += depth_checks(prefix + name, out["depth_scales"][i], want,
                               tol["release_depth"])
      if "sky_pred" + sfx in ref:
        checks.append(probability_check(prefix + "sky_pred" + sfx, out["sky_prob"][i],
                                        ref["sky_pred" + sfx][:, 0], tol["release_sky"]))
    name, want = _reference_depth(ref, "_prelim_b1hw")
    if want is not None:
      checks += depth_checks(prefix + name, out["prelim_depth"], want, tol["release_depth"])
  return checks


def _reference_depth(ref: Mapping[str, np.ndarray], suffix: str
                     ) -> tuple[str, np.ndarray | None]:
  """(row name, reference depth [B,H,W]) of one output: `depth_pred<suffix>`, or the exp of
  `log_depth_pred<suffix>` in the files that store only log depths; (name, None) if neither."""
  if "depth_pred" + suffix in ref:
    return "depth_pred" + suffix, ref["depth_pred" + suffix][:, 0]
  if "log_depth_pred" + suffix in ref:
    return (f"exp(log_depth_pred{suffix})",
            np.exp(np.asarray(ref["log_depth_pred" + suffix], np.float64))[:, 0])
  return "depth_pred" + suffix, None


def file_checks(path: Any, tol_scale: float = 1.0) -> tuple[str, list[Check]]:
  """(title, checks) of one full-model vector file in bfloat16 (bounds times `tol_scale`);
  ValueError for a file that is not a full-model sample file."""
  vf = common.load_vector_file(path)
  tol = {k: Bf16Tol(*(tol_scale * x for x in dataclasses.astuple(t)))
         for k, t in BF16_TOL.items()}
  name = vf.metadata.get("set")
  if parity_release.is_release_file(vf):
    if name == parity_release.WEIGHTS_SET:
      return f"== {path}: release set={name}" + parity_release.WEIGHTS_ONLY, []
    if name not in parity_release.SAMPLE_SETS:
      raise ValueError(f"{path}: --dtype bfloat16 runs the full-model sample sets "
                       f"{parity_release.SAMPLE_SETS}; release set {name!r} runs in float32 "
                       "only")
    title = (f"== {path}: release set={name} in bfloat16 (release form, modes "
             f"{[m for m, _ in parity_release.file_modes(vf)]}) against the float32 reference")
    return title, release_checks(path, vf, tol)
  if parity.vector_set(vf, path) != "full_model":
    raise ValueError(f"{path}: --dtype bfloat16 runs full-model files; set "
                     f"{parity.vector_set(vf, path)!r} runs in float32 only")
  title = f"== {path}: set=full_model in bfloat16 (vectors port) against the float32 reference"
  return title, mvsanywhere_checks(vf, tol)


__all__ = ["BF16_TOL", "Bf16Tol", "DTYPE", "bound_fraction", "depth_checks", "file_checks",
           "mvsanywhere_checks", "probability_check", "relative_error_stats", "release_checks"]
