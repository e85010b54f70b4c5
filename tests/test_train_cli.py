"""train.py's user errors: one line naming what to fix, exit status 2, no traceback.

Each run fails before a model is built (at flag parsing, or when the data sources open), so
these are seconds each; an internal error keeps its traceback.
"""

from __future__ import annotations

import pathlib
import subprocess
import sys

import ml_collections
import pytest

from drivemvs_jax import cli

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _train(*args, cwd=ROOT):
  return subprocess.run([sys.executable, str(ROOT / "train.py"), *map(str, args)],
                        capture_output=True, text=True, cwd=cwd, timeout=300)


def _last_line(proc):
  return proc.stderr.strip().splitlines()[-1]


def test_train_py_names_a_config_field_that_does_not_exist(tmp_path):
  proc = _train("--config", ROOT / "configs" / "tiny.py", "--workdir", tmp_path / "w",
                "--config.train.nonexistent=5")
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert "Traceback" not in proc.stderr
  assert _last_line(proc).startswith(
      "train.py: error: --config.train.nonexistent: no such config field (config.train has no "
      "'nonexistent'; its fields: "), proc.stderr
  assert "num_steps" in _last_line(proc)  # the fields there are, to pick from
  assert not (tmp_path / "w").exists()  # nothing ran


def test_unknown_field_message_points_at_the_first_missing_part():
  cfg = ml_collections.ConfigDict({"train": {"num_steps": 5, "seed": 0}, "data": {}})
  assert cli.unknown_field_message(cfg, "train.num_steps") is None
  assert cli.unknown_field_message(cfg, "train.num_stepz") == (
      "--config.train.num_stepz: no such config field (config.train has no 'num_stepz'; did "
      "you mean --config.train.num_steps?)")
  assert cli.unknown_field_message(cfg, "trian.seed") == (
      "--config.trian.seed: no such config field (config has no 'trian'; did you mean "
      "--config.train?)")
  assert cli.unknown_field_message(cfg, "train.seed.x") == (
      "--config.train.seed.x: no such config field (config.train.seed is the int 0, not a "
      "section)")
  assert cli.unknown_field_message(cfg, "data.root").endswith("its fields: none)")


def test_train_py_keeps_the_traceback_of_an_internal_error(tmp_path):
  """An AttributeError inside a config file is not a user's misspelt flag: it is re-raised."""
  config = tmp_path / "broken.py"
  config.write_text("def get_config():\n  return None.missing_attribute\n")
  proc = _train("--config", config, "--workdir", tmp_path / "w", "--config.train.seed=1")
  assert proc.returncode == 1, proc.stderr[-3000:]
  assert "Traceback" in proc.stderr and "missing_attribute" in proc.stderr
  assert "train.py: error" not in proc.stderr


def test_train_py_full_config_without_data_root_names_the_flag(tmp_path):
  # The conftest's 8 host devices: the paper's batch 6 would stop at the layout check first.
  proc = _train("--config", ROOT / "configs" / "full.py", "--workdir", tmp_path / "w",
                "--config.train.batch_size=8")
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert "Traceback" not in proc.stderr
  # The first source in name order is mvssynth; its root is data_root ('') + '/mvssynth'.
  assert _last_line(proc) == (
      "train.py: error: data source 'mvssynth': root '/mvssynth' does not exist; set "
      "--config.data_root to the folder holding tartanair/, tartanground/, vkitti2/, "
      "mvssynth/"), proc.stderr[-3000:]
  assert not (tmp_path / "w" / "checkpoints").exists()


def test_train_py_names_the_mesh_that_does_not_fit_the_devices(tmp_path):
  """A fresh process: `distributed=auto` runs the real jax.distributed.initialize(), finds no
  cluster, and the mesh check stops the run before data or model exist."""
  proc = _train("--config", ROOT / "configs" / "tiny.py", "--workdir", tmp_path / "w",
                "--config.mesh.data=3")
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert "Traceback" not in proc.stderr
  assert _last_line(proc) == (
      "train.py: error: --config.mesh {'data': 3, 'fsdp': 1, 'tensor': 1}: product 3 != 8 "
      "devices; set --config.mesh.data / fsdp / tensor to multiply to 8, or one of them to -1"
      ), proc.stderr[-3000:]
  assert not (tmp_path / "w" / "config.json").exists()


def test_train_py_flag_errors_are_one_line_and_status_2(tmp_path):
  """absl's own flag parser says `FATAL Flags parsing error` and exits with 1; ours names the
  flag and what it takes. A value its boolean field cannot take, a --config file that does
  not exist (with an override after it, which is where ml_collections first reads the file)."""
  proc = _train("--config", ROOT / "configs" / "tiny.py", "--workdir", tmp_path / "w",
                "--config.train.profile_python=maybe")
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert "Traceback" not in proc.stderr and "FATAL" not in proc.stderr
  assert _last_line(proc) == ("train.py: error: --config.train.profile_python=maybe: expected "
                              "a boolean (true or false, 1 or 0)"), proc.stderr[-3000:]
  missing = tmp_path / "no_such_config.py"
  proc = _train("--config", f"{missing}:size=64x96", "--workdir", tmp_path / "w",
                "--config.train.seed=1")
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert "Traceback" not in proc.stderr
  assert _last_line(proc) == f"train.py: error: --config {missing}: no such file", proc.stderr
  assert not (tmp_path / "w").exists()


def test_flag_error_messages_name_the_flag_and_what_it_takes():
  from absl import flags  # pylint: disable=g-import-not-at-top
  values = flags.FlagValues()
  flags.DEFINE_boolean("fast", False, "", flag_values=values)
  flags.DEFINE_integer("steps", 1, "", flag_values=values)
  flags.DEFINE_string("out", None, "", flag_values=values)
  flags.mark_flag_as_required("out", flag_values=values)
  messages = []
  for argv in (["p", "--fast=maybe", "--out=o"], ["p", "--steps=abc", "--out=o"], ["p"],
               ["p", "--slow", "--out=o"]):
    with pytest.raises(flags.Error) as excinfo:
      values(argv)
    values.unparse_flags()
    messages.append(cli.flag_error_message(excinfo.value))
  assert messages == [
      "--fast=maybe: expected a boolean (true or false, 1 or 0)",
      "flag --steps=abc: invalid literal for int() with base 10: 'abc'",
      "--out is required",
      "Unknown command line flag 'slow'"], messages
  assert cli.missing_config_file(["p", "--config", "nowhere.py:size=3"]) == (
      "--config nowhere.py: no such file")
  assert cli.missing_config_file(["p", f"--config={__file__}:x"]) is None
  assert cli.missing_config_file(["p", "--workdir", "w"]) is None
