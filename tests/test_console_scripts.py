"""The installed commands: pyproject's [project.scripts] resolve to callables, their parsers
answer --help, train.py / eval.py parse as before, and bench/ stays out of the package.

No subprocess and no reinstall: the callables are imported and their parsers called.
"""

from __future__ import annotations

import ast
import importlib
import pathlib
import sys

from absl import flags
import pytest

from drivemvs_jax import cli

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPTS = {"drivemvs-train", "drivemvs-eval", "drivemvs-predict", "drivemvs-convert",
           "drivemvs-make-clip", "drivemvs-inspect", "drivemvs-pack"}


def _pyproject():
  tomllib = pytest.importorskip("tomllib", reason="tomllib is Python >= 3.11's")
  return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_console_script_resolves_to_a_callable():
  scripts = _pyproject()["project"]["scripts"]
  assert set(scripts) == SCRIPTS
  for name, target in scripts.items():
    module_name, _, attr = target.partition(":")
    assert attr, f"{name}: {target!r} names no function"
    function = getattr(importlib.import_module(module_name), attr)
    assert callable(function), (name, target)
  assert scripts["drivemvs-train"] == "drivemvs_jax.train_main:run"
  assert scripts["drivemvs-eval"] == "drivemvs_jax.eval_main:run"


def test_bench_is_a_checkout_folder_not_an_installed_package():
  assert _pyproject()["tool"]["setuptools"]["packages"]["find"]["include"] == ["drivemvs_jax*"]
  # Nothing installed may need it.
  for path in sorted((ROOT / "drivemvs_jax").rglob("*.py")):
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
      names = ([a.name for a in node.names] if isinstance(node, ast.Import)
               else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level
               else [])
      assert not any(n == "bench" or n.startswith("bench.") for n in names), path


@pytest.mark.parametrize("module_name, expected", [
    ("drivemvs_jax.predict", ("--fuse_voxel", "--config.a.b=v", "--no_ply")),
    ("drivemvs_jax.convert.__main__", ("--kind", "--config.model.a.b=v")),
    ("drivemvs_jax.data.make_clip.__main__", ("folder", "kitti_raw", "colmap", "nuscenes")),
    ("drivemvs_jax.data.inspect", ("--split", "--config.data.a.b=v")),
])
def test_argparse_commands_answer_help_with_the_console_script_name(
    module_name, expected, monkeypatch, capsys):
  monkeypatch.setattr(sys, "argv", ["/venv/bin/drivemvs-x"])
  module = importlib.import_module(module_name)
  with pytest.raises(SystemExit) as excinfo:
    module.main(["--help"])
  assert excinfo.value.code == 0
  out = capsys.readouterr().out
  assert out.startswith("usage: drivemvs-x "), out[:200]
  for text in expected:
    assert text in out, (text, out)


@pytest.mark.parametrize("module_name", ["drivemvs_jax.train_main", "drivemvs_jax.eval_main"])
def test_train_and_eval_flags_parse_a_config_with_overrides(module_name, monkeypatch):
  module = importlib.import_module(module_name)
  flag_values = flags.FlagValues()
  module.define_flags(flag_values)
  argv = ["train.py", "--config", f"{ROOT / 'configs' / 'tiny.py'}:steps=3", "--workdir",
          "runs/x", "--out", "o", "--config.train.log_every=7"]
  if module_name.endswith("train_main"):
    argv.remove("--out")
    argv.remove("o")
  monkeypatch.setattr(sys, "argv", argv)  # config_flags reads the overrides from sys.argv
  flag_values(argv)
  assert flag_values.config.train.num_steps == 3 and flag_values.config.train.log_every == 7


def test_prog_name_is_the_console_scripts_when_run_as_one(monkeypatch):
  monkeypatch.setattr(sys, "argv", ["/usr/bin/drivemvs-predict", "--help"])
  assert cli.prog_name("python -m drivemvs_jax.predict") == "drivemvs-predict"
  monkeypatch.setattr(sys, "argv", [str(ROOT / "train.py")])
  assert cli.prog_name("train.py") == "train.py"
