"""The parity tool: passes on every public vector file, fails on a corrupted copy."""
import json
import pathlib

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from drivemvs_jax.tools import parity

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
# The MVSAnywhere sets; the DriveMVS release's (`release_*`) are run in
# tests/models/test_release_full_model.py (the full-model and range sets through this tool).
PUBLIC = sorted(p for p in DATA.glob("*_public.safetensors")
                if not p.name.startswith("release_"))
RELEASE = sorted(DATA.glob("release_*_public.safetensors"))


def test_public_files_cover_every_set():
  from drivemvs_jax.convert import common  # pylint: disable=g-import-not-at-top
  assert sorted(common.load_vector_file(p).metadata["set"] for p in PUBLIC) == sorted(
      parity.SETS)


def test_every_release_set_is_run_by_the_tool_or_named_with_its_test():
  from drivemvs_jax.convert import common  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.tools import parity_release  # pylint: disable=g-import-not-at-top
  sets = {common.load_vector_file(p).metadata["set"] for p in RELEASE}
  tool = set(parity_release.SAMPLE_SETS) | {parity_release.DEPTH_RANGE_SET,
                                            parity_release.WEIGHTS_SET}
  assert sets == tool | set(parity_release.COMPONENT_TESTS)
  root = DATA.parents[1]
  for test in parity_release.COMPONENT_TESTS.values():
    assert (root / test).is_file(), test


def test_tool_passes_on_every_public_file(capsys):
  assert parity.main([str(p) for p in PUBLIC]) == 0
  text = capsys.readouterr().out
  assert "PARITY PASSED" in text and "FAIL " not in text
  assert text.count("== ") == len(PUBLIC)


@pytest.mark.heavy
def test_tool_as_drivemvs_with_random_prompts(capsys):
  path = DATA / "full_model_public.safetensors"
  assert parity.main([str(path), "--as", "drivemvs", "--prompts", "random"]) == 0
  assert "vectors_drivemvs" in capsys.readouterr().out


def _corrupted_copy(src, dst, key, scale):
  with safe_open(str(src), "np") as f:
    metadata = f.metadata()
  tensors = load_file(str(src))
  tensors[key] = (tensors[key] * scale).astype(np.float32)
  save_file(tensors, str(dst), metadata=metadata)
  return dst


@pytest.mark.parametrize("name,key", [
    ("dpt_head_public", "params/scratch.refinenet2.out_conv.weight"),
    ("cost_volume_public", "params/mlp.net.2.weight"),
])
def test_tool_fails_on_a_perturbed_weight(tmp_path, capsys, name, key):
  bad = _corrupted_copy(DATA / f"{name}.safetensors", tmp_path / f"{name}.safetensors", key, 1.01)
  assert parity.main([str(bad)]) == 1
  text = capsys.readouterr().out
  assert "FAIL" in text and "PARITY FAILED" in text


def test_tool_rejects_an_unknown_set(tmp_path, capsys):
  path = tmp_path / "x.safetensors"
  save_file({"inputs/a": np.zeros(2, np.float32)}, str(path),
            metadata={"set": "nonsense", "config": json.dumps({})})
  assert parity.main([str(path)]) == 1
  assert "nonsense" in capsys.readouterr().out


def test_compare_tolerance_and_exclusions():
  ref = np.array([[1.0, 2.0, 3.0]])
  got = ref + np.array([[0.0, 1e-3, 0.5]])
  c = parity.compare("x", got, ref, parity.Tol(0.0, 1e-3))
  assert not c.passed and c.num_bad == 1
  c = parity.compare("x", got, ref, parity.Tol(0.0, 1e-3), where=np.array([[1, 1, 0]], bool))
  assert c.passed
  c = parity.compare("x", got, ref, parity.Tol(0.0, 1e-3, (1.0, 0.0)),
                     stationary=np.array([True]))
  assert c.passed
  assert not parity.compare("x", np.array([np.nan]), np.array([1.0]), parity.Tol(1, 1)).passed


def test_assert_checks_reports_the_failing_rows():
  ref = np.ones((1, 3))
  good = parity.compare("good", ref, ref, parity.TOL["dinov2"])
  bad = parity.compare("bad", ref + 1e-2, ref, parity.TOL["dinov2"])
  parity.assert_checks("ok", [good])
  with pytest.raises(AssertionError, match=r"1 of 2 checks failed") as info:
    parity.assert_checks("title", [good, bad])
  assert "bad " in str(info.value) and "good " not in str(info.value)
  with pytest.raises(AssertionError, match="nothing was compared"):
    parity.assert_checks("empty", [])
