"""The one config convention of the argparse commands (`drivemvs_jax/cli.py`): `--config.a.b=v`
split from the other arguments and applied by ml_collections' parser, typed as the field; a
missing field or a bad value is one line and exit status 2. No model is built."""

from __future__ import annotations

import json

import ml_collections
import pytest

from drivemvs_jax import cli


def _config():
  return ml_collections.ConfigDict({
      "model": {"dtype": "float32", "planes": 32, "sky": True},
      "data": {"image_hw": (64, 96), "root": "data"}})


def test_split_overrides_keeps_both_spellings_and_the_other_arguments_in_order():
  argv = ["--clip", "c", "--config.model.dtype=bfloat16", "--out", "o",
          "--config.data.image_hw", "(32,48)", "--noconfig.model.sky", "--config", "f.py"]
  overrides, rest = cli.split_overrides(argv)
  assert overrides == ["--config.model.dtype=bfloat16", "--config.data.image_hw", "(32,48)",
                       "--noconfig.model.sky"]
  assert rest == ["--clip", "c", "--out", "o", "--config", "f.py"]


def test_overrides_are_typed_as_their_fields_and_leave_the_input_alone():
  config = _config()
  out = cli.apply_overrides(config, ["--config.model.dtype=bfloat16", "--config.model.planes",
                                     "16", "--noconfig.model.sky",
                                     "--config.data.image_hw=(32,48)"], "prog")
  assert out.model.dtype == "bfloat16" and out.model.planes == 16 and out.model.sky is False
  assert out.data.image_hw == (32, 48) and isinstance(out.data.image_hw, tuple)
  assert config.model.dtype == "float32" and config.data.image_hw == (64, 96)


@pytest.mark.parametrize("override, expected", [
    ("--config.model.dtyp=bfloat16",
     "prog: error: --config.model.dtyp: no such config field (config.model has no 'dtyp'; did "
     "you mean --config.model.dtype?)"),
    ("--config.foo=1", "prog: error: --config.foo: no such config field (config has no 'foo'; "),
    ("--config.model.planes=many", "prog: error: flag --config.model.planes=many: "),
    ("--config.model.sky=maybe", "prog: error: --config.model.sky=maybe: expected a boolean "
     "(true or false, 1 or 0)"),
])
def test_a_bad_override_is_one_line_and_status_2(override, expected, capsys):
  with pytest.raises(SystemExit) as excinfo:
    cli.apply_overrides(_config(), [override], "prog")
  assert excinfo.value.code == 2
  err = capsys.readouterr().err
  assert len(err.strip().splitlines()) == 1 and err.startswith(expected), err


def test_a_config_read_from_json_takes_tuple_overrides():
  # config.json stores tuples as lists; ml_collections does not override list fields.
  from_json = ml_collections.ConfigDict(json.loads(_config().to_json()))
  assert isinstance(from_json.data.image_hw, list)
  config = cli.json_config(from_json)
  assert config.data.image_hw == (64, 96) and config.model.planes == 32
  assert cli.apply_overrides(config, ["--config.data.image_hw=(32,48)"],
                             "prog").data.image_hw == (32, 48)


def test_inspect_and_convert_take_the_same_overrides(capsys):
  from drivemvs_jax.convert import __main__ as convert_main  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.data import inspect as inspect_lib  # pylint: disable=g-import-not-at-top
  data = inspect_lib.load_data_config("default", ["--config.data.image_hw=(32,48)"],
                                      ["frames_per_clip=3"])
  assert data.image_hw == (32, 48) and data.frames_per_clip == 3
  model = convert_main.load_model_config(None, "test", ["--config.model.dtype=bfloat16"])
  assert model.dtype == "bfloat16"
  with pytest.raises(SystemExit) as excinfo:
    inspect_lib.load_data_config("default", ["--config.data.imagehw=(32,48)"])
  assert excinfo.value.code == 2
  assert "did you mean --config.data.image_hw?" in capsys.readouterr().err


def test_a_file_without_get_config_is_named(tmp_path):
  path = tmp_path / "not_a_config.py"
  path.write_text("x = 1\n")
  with pytest.raises(cli.ConfigFileError, match=r"not_a_config\.py: defines no get_config"):
    cli.load_config_file(str(path))
  with pytest.raises(FileNotFoundError, match=r"config file .*missing\.py: not found"):
    cli.load_config_file(str(tmp_path / "missing.py"))
