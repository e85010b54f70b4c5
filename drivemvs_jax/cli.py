"""Command-line helpers of the entry points: a user's mistake is one line and exit status 2.

`usage_error` prints `PROG: error: MESSAGE` (argparse's form) and exits with status 2, without a
traceback; internal errors are left to raise with theirs. `config_flags_parser` is a
`flags_parser` for `absl.app.run` that turns an override of a config field that does not exist
(`--config.train.nonexistent=5`) into such a line. ml_collections raises a bare
`AttributeError: "'nonexistent'"` for it while the flags are parsed, before `main` runs, so it
cannot be caught there.

The one config convention of every entry point with a config: `--config FILE.py[:arg]`
(`get_config(arg)`) plus `--config.a.b=v` overrides, each value parsed as its field's type by
ml_collections' `config_flags`. train.py and eval.py are absl programs and use `config_flags`
directly; the argparse commands (predict, inspect, convert) load the file with
`load_config_file` and apply the overrides with `split_overrides` + `apply_overrides`, which
hand them to the same `config_flags` parser, so a value means the same everywhere and an
unknown field is the same one line (`unknown_field_message`).

Imports nothing heavy (no jax): the wrapper runs before the program's own work starts.
"""

from __future__ import annotations

import copy
import difflib
import importlib.util
import os
import re
import sys
from collections.abc import Mapping, Sequence
from typing import Any, Callable, NoReturn

from absl import flags
import ml_collections
from ml_collections import config_flags

# Console scripts ([project.scripts] in pyproject.toml) are named drivemvs-*.
CONSOLE_SCRIPT_PREFIX = "drivemvs-"


def prog_name(module_prog: str) -> str:
  """The name the user started the program by: the console script's (`drivemvs-predict`)
  when run as one, else `module_prog` (`python -m drivemvs_jax.predict`, `train.py`)."""
  name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
  return name if name.startswith(CONSOLE_SCRIPT_PREFIX) else module_prog


def one_line(message: object) -> str:
  """`message` on one line (its lines joined by '; ')."""
  return "; ".join(line.strip() for line in str(message).splitlines() if line.strip())


def usage_error(prog: str, message: object) -> NoReturn:
  """Prints `PROG: error: MESSAGE` (one line) to stderr and exits with status 2 (argparse's
  convention for a usage error)."""
  print(f"{prog}: error: {one_line(message)}", file=sys.stderr)
  sys.exit(2)


def _config_argument(argv: Sequence[str], name: str) -> str | None:
  """The value of the last `--NAME=V` / `--NAME V` in argv (absl: the last one wins)."""
  value = None
  for i, arg in enumerate(argv):
    for dashes in ("--", "-"):
      if arg.startswith(f"{dashes}{name}="):
        value = arg[len(dashes) + len(name) + 1:]
      elif arg == f"{dashes}{name}" and i + 1 < len(argv):
        value = argv[i + 1]
  return value


def _override_paths(argv: Sequence[str], name: str) -> list[str]:
  """Field paths of the `--NAME.a.b=v` (and boolean `--noNAME.a.b`) overrides, in order."""
  pattern = re.compile(r"^--?(?:no)?%s\.([^=]+)" % re.escape(name))
  return [m.group(1) for m in map(pattern.match, argv) if m]


def _is_section(node: Any) -> bool:
  # ConfigDict is no collections.abc.Mapping; plain dicts may sit inside a config too.
  return isinstance(node, (ml_collections.ConfigDict, Mapping))


def unknown_field_message(config: Any, path: str, name: str = "config") -> str | None:
  """Why `--NAME.PATH` names no field of `config` (one line), or None if it names one."""
  node = config
  parts = path.split(".")
  for i, part in enumerate(parts):
    where = ".".join([name] + parts[:i])
    if not _is_section(node):
      # A dataclass value's attributes are fields too; any other value has none.
      if hasattr(node, part):
        node = getattr(node, part)
        continue
      return (f"--{name}.{path}: no such config field ({where} is the "
              f"{type(node).__name__} {node!r}, not a section)")
    # `a[0]` indexes field `a`: only the field's name is checked here.
    key = part.split("[", 1)[0]
    if key in node:
      node = node[key]
      continue
    fields = sorted(str(k) for k in node.keys())
    close = difflib.get_close_matches(key, fields, n=1)
    hint = (f"did you mean --{where}.{close[0]}?" if close
            else f"its fields: {', '.join(fields) or 'none'}")
    return f"--{name}.{path}: no such config field ({where} has no {key!r}; {hint})"
  return None


def unknown_override(argv: Sequence[str], name: str = "config") -> str | None:
  """The message for the first `--NAME.a.b=v` in argv naming no field of the config file that
  `--NAME` loads (through the flag's own parser, so as absl would), or None."""
  value = _config_argument(argv, name)
  if value is None or name not in flags.FLAGS:
    return None
  try:
    config = flags.FLAGS[name].parser.parse(value)
  except Exception:  # pylint: disable=broad-except
    return None  # the config file itself fails: that error is the one to show
  for path in _override_paths(argv, name):
    message = unknown_field_message(config, path, name)
    if message is not None:
      return message
  return None


def absl_help_shows(doc: str | None, flag_names: Sequence[str],
                    flag_values: flags.FlagValues = flags.FLAGS) -> None:
  """Makes absl's `--help` show `doc` and the flags `flag_names` when the program's main
  module is not the one that defines them (a console script, or train.py / eval.py wrapping
  train_main / eval_main): absl prints the main module's docstring and the flags registered
  for `sys.argv[0]`."""
  main_module = sys.modules.get("__main__")
  if main_module is not None:
    main_module.__doc__ = doc
  for flag_name in flag_names:
    flag_values.register_flag_by_module(sys.argv[0], flag_values[flag_name])


# absl's value errors: `flag --NAME=VALUE: DETAIL`.
_FLAG_VALUE_ERROR = re.compile(r"^flag (--\S+?)=(.*?): (.*)$")


def flag_error_message(error: BaseException) -> str:
  """absl's flag error as one line, a boolean's in words: absl says `flag --x=maybe:
  ('Non-boolean argument to boolean flag', 'maybe')`, the tuple of its ValueError."""
  text = one_line(error)
  match = _FLAG_VALUE_ERROR.match(text)
  if match and "Non-boolean argument to boolean flag" in match.group(3):
    return (f"{match.group(1)}={match.group(2)}: expected a boolean "
            "(true or false, 1 or 0)")
  required = re.search(r"Flag (--\S+) must have a value other than None", text)
  if required:
    return f"{required.group(1)} is required"
  return text


def missing_config_file(argv: Sequence[str], name: str = "config") -> str | None:
  """Why the `--NAME FILE[:arg]` of argv cannot be loaded because FILE does not exist (one
  line), or None. ml_collections defers that error to the config's first use, where it is a
  traceback."""
  value = _config_argument(argv, name)
  if value is None:
    return None
  path = value.partition(":")[0]
  return None if os.path.isfile(path) else f"--{name} {path}: no such file"


def config_flags_parser(prog: str, name: str = "config"
                        ) -> Callable[[list[str]], list[str]]:
  """A `flags_parser` for `app.run`: absl's, except that a flag error is one line `PROG:
  error: ...` with exit status 2 (absl's own parser prints `FATAL Flags parsing error` and
  exits with 1): a value its field cannot take (`--config.train.num_steps=abc`), an unknown
  flag, a required flag left out, a `--config` file that does not exist and an override of a
  missing config field (`--config.a.b: no such config field (...)`)."""

  def parse(argv: list[str]) -> list[str]:
    try:
      rest = flags.FLAGS(argv)
    except (AttributeError, KeyError, OSError):
      # OSError: an override of a config whose file failed to load.
      message = missing_config_file(argv, name) or unknown_override(argv, name)
      if message is None:
        raise  # not the user's file or field: an internal error keeps its traceback
      usage_error(prog, message)
    except flags.Error as error:
      usage_error(prog, flag_error_message(error))
    missing = missing_config_file(argv, name)
    if missing is not None:
      usage_error(prog, missing)
    return rest

  return parse


# ------------------------------------------------------------------------------------------
# --config FILE[:arg] and --config.a.b=v for argparse commands
# ------------------------------------------------------------------------------------------


class ConfigFileError(ValueError):
  """A `--config` file that is no config file (it defines no `get_config`)."""


def load_config_file(spec: str) -> ml_collections.ConfigDict:
  """`path/to/config.py[:arg]` -> `get_config(arg)` (`get_config()` without an arg), as
  ml_collections' `DEFINE_config_file` loads it for train.py and eval.py. A missing file is a
  FileNotFoundError, one without `get_config` a ConfigFileError, both naming it; errors inside
  the file keep their traceback."""
  path, _, arg = str(spec).partition(":")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"config file {path}: not found")
  module_spec = importlib.util.spec_from_file_location("_drivemvs_config", path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  if not hasattr(module, "get_config"):
    raise ConfigFileError(f"config file {path}: defines no get_config()")
  return module.get_config(arg) if arg else module.get_config()


def split_overrides(argv: Sequence[str], name: str = "config"
                    ) -> tuple[list[str], list[str]]:
  """(the `--NAME.a.b=v`, `--NAME.a.b v` and boolean `--[no]NAME.a.b` overrides, the other
  arguments) of argv, each in their order. A value given as the next argument is one that
  does not start with '--'."""
  pattern = re.compile(r"^--?(?:no)?%s\.[^=]+" % re.escape(name))
  overrides, rest = [], []
  i = 0
  while i < len(argv):
    arg = argv[i]
    if pattern.match(arg):
      overrides.append(arg)
      if "=" not in arg and i + 1 < len(argv) and not argv[i + 1].startswith("--"):
        overrides.append(argv[i + 1])
        i += 1
    else:
      rest.append(arg)
    i += 1
  return overrides, rest


def _lists_as_tuples(node: Any) -> Any:
  if isinstance(node, Mapping):
    return {key: _lists_as_tuples(value) for key, value in node.items()}
  if isinstance(node, list):
    return tuple(_lists_as_tuples(value) for value in node)
  return node


def json_config(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """A new config of one read from JSON (a run's config.json) whose lists are tuples again,
  as the config files wrote them: ml_collections overrides tuple fields, not list ones (and a
  ConfigDict keeps a field's type, so the config is rebuilt rather than assigned into)."""
  return ml_collections.ConfigDict(_lists_as_tuples(config.to_dict()))


def apply_overrides(config: ml_collections.ConfigDict, overrides: Sequence[str], prog: str,
                    name: str = "config") -> ml_collections.ConfigDict:
  """A copy of `config` with the `--NAME.a.b=v` overrides (`split_overrides`) applied by
  ml_collections' `config_flags`, as train.py applies them: each value parsed as its field's
  type (`--config.model.dtype=bfloat16`, `--config.data.image_hw='(96,128)'`), no new fields.
  An override naming no field, or a value its field cannot take, ends the program with one
  line `PROG: error: ...` (exit status 2)."""
  config = copy.deepcopy(config)
  if not overrides:
    return config
  argv = [prog] + list(overrides)
  flag_values = flags.FlagValues()
  try:
    # The field flags are defined (and the file's types looked up) when the flag is.
    config_flags.DEFINE_config_dict(name, config, flag_values=flag_values, lock_config=True,
                                    sys_argv=argv)
    flag_values(argv)
  except (AttributeError, KeyError):
    for path in _override_paths(argv, name):
      message = unknown_field_message(config, path, name)
      if message is not None:
        usage_error(prog, message)
    raise  # every field exists: not the user's misspelling, keep the traceback
  except flags.Error as e:
    usage_error(prog, flag_error_message(e))
  return flag_values[name].value
