"""bfloat16 on the public vectors: within the stated bounds (tools/parity_bf16.py BF16_TOL),
and really bfloat16 (the same outputs fail the float32 tolerances)."""
import pathlib
import re

import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.tools import parity
from drivemvs_jax.tools import parity_bf16

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"


def test_error_statistics_on_a_hand_built_case():
  ref = np.full((1, 10, 10), 2.0)
  got = ref.copy()
  got[0, 0, :] = 2.2    # 10 pixels 10 % off, 90 exact: mean 1 %, p99 10 %
  mean, p99 = parity_bf16.relative_error_stats(got, ref)
  assert mean == pytest.approx(0.01) and p99 == pytest.approx(0.1)
  tol = parity_bf16.Bf16Tol(mean_rel=0.02, p99_rel=0.05)
  rows = parity_bf16.depth_checks("d", got, ref, tol)
  assert [r.passed for r in rows] == [True, False]
  assert [parity_bf16.bound_fraction(r) for r in rows] == pytest.approx([0.5, 2.0])
  got[0, 5, 5] = np.nan  # a non-finite output fails every statistic
  assert not any(r.passed for r in parity_bf16.depth_checks("d", got, ref, tol))
  sky = parity_bf16.probability_check("p", np.full(4, 0.51), np.full(4, 0.5),
                                      parity_bf16.Bf16Tol(mean_abs=0.02))
  assert sky.passed and sky.max_abs == pytest.approx(0.01)


def test_mvsanywhere_full_model_in_bfloat16_is_within_the_stated_bounds(capsys):
  path = DATA / "full_model_public.safetensors"
  assert parity.main([str(path), "--dtype", "bfloat16"]) == 0
  out = capsys.readouterr().out
  assert "in bfloat16" in out and "PARITY PASSED" in out and "FAIL " not in out
  # The run was bfloat16 (one run, read from its printed row): the final depth's mean relative
  # error (1.1e-2 measured) is above 1e-3 and above every relative bound of the float32
  # tolerance including its atol at the smallest reference depth, so the same output fails
  # float32 parity (6.6e-6 measured there) at some pixel.
  row = re.search(r"^outputs/depth_pred_s0_b1hw \[mean rel\]\s+\[[^]]*\]\s+(\S+)", out, re.M)
  assert row, out
  mean = float(row.group(1))
  ref = common.load_vector_file(path).outputs["depth_pred_s0_b1hw"][:, 0]
  tol = parity.TOL["depth"]
  float32_rel = max(tol.rtol, tol.stationary[1]) + max(tol.atol, tol.stationary[0]) / np.abs(
      ref).min()
  assert max(1e-3, float32_rel) < mean < parity_bf16.BF16_TOL["depth"].mean_rel, (mean,
                                                                                  float32_rel)


@pytest.mark.heavy
def test_release_full_models_in_bfloat16_are_within_the_stated_bounds(capsys):
  files = [DATA / f"release_full_model{s}_public.safetensors" for s in ("", "_modes", "_n2")]
  assert parity.main([str(p) for p in files] + ["--dtype", "bfloat16"]) == 0
  out = capsys.readouterr().out
  assert out.count("in bfloat16 (release form") == 3 and "PARITY PASSED" in out


def test_bfloat16_runs_only_full_model_files(capsys):
  assert parity.main([str(DATA / "dpt_head_public.safetensors"), "--dtype", "bfloat16"]) == 1
  assert "runs in float32 only" in capsys.readouterr().out
  with pytest.raises(SystemExit):
    parity.main([str(DATA / "full_model_public.safetensors"), "--dtype", "bfloat16", "--as",
                 "drivemvs"])
  assert "drop --as / --prompts" in capsys.readouterr().err


def test_a_weights_file_has_no_checks_and_does_not_fail(capsys):
  path = DATA / "release_full_model_weights_public.safetensors"
  assert parity.main([str(path)]) == 0
  assert "weights only (no inputs)" in capsys.readouterr().out
