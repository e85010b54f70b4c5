"""Command-line helpers of the entry points: a user's mistake is one line and exit status 2.

`usage_error` prints `PROG: error: MESSAGE` (argparse's form) and exits with status 2, without a
traceback; internal errors are left to raise with theirs. `config_flags_parser` is a
`flags_parser` for `absl.app.run` that turns an override of a config field that does not exist
(`--config.train.nonexistent=5`) into such a line. ml_collections raises a bare
`AttributeError: "'nonexistent'"` for it while the flags are parsed, before `main` runs, so it
cannot be caught there.

Imports nothing heavy (no jax): the wrapper runs before the program's own work starts.
"""

from __future__ import annotations

import difflib
import re
import sys
from collections.abc import Mapping, Sequence
from typing import Any, Callable, NoReturn

from absl import app
from absl import flags
import ml_collections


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


def config_flags_parser(prog: str, name: str = "config"
                        ) -> Callable[[list[str]], list[str]]:
  """A `flags_parser` for `app.run`: absl's own, except that an override of a missing config
  field ends the program with `PROG: error: --config.a.b: no such config field (...)`."""

  def parse(argv: list[str]) -> list[str]:
    try:
      return app.parse_flags_with_usage(argv)
    except (AttributeError, KeyError):
      message = unknown_override(argv, name)
      if message is None:
        raise  # not a missing field: an internal error keeps its traceback
      usage_error(prog, message)

  return parse
