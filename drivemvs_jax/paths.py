"""Workdir and output paths: local folders or object stores (`gs://bucket/run`), via etils.epath.

Everything training, evaluation and `api.load` read or write under a workdir or `--out` goes
through `as_path`, so `--workdir gs://bucket/run` works wherever `epath` can reach (gs:// through
gcsfs, s3:// through s3fs; Orbax writes arrays through TensorStore's own gs:// / s3:// drivers).

Object stores cannot append and some libraries only write local files (tensorboardX's event
files, `jax.profiler` traces); `TextAppender` and `MirroredDir` cover those:

  TextAppender(W / "metrics.jsonl").append(line)  local: open("a"); remote: whole file again
  with MirroredDir(W / "profile") as local:        write under `local` (a temporary folder for
    jax.profiler.start_trace(str(local))           a remote W), copied to W/profile on exit
"""

from __future__ import annotations

import os
import pathlib
import shutil
import tempfile
import time

from etils import epath

PathLike = str | os.PathLike


def is_local(path: PathLike) -> bool:
  """Whether `path` is on the local file system (no `scheme://` prefix)."""
  return "://" not in os.fspath(path)


def as_path(path: PathLike) -> epath.Path:
  """`path` as an `epath.Path`: a URI (gs://, s3://, ...) as it is, a local path absolute.

  (`epath.Path.resolve()` / `.absolute()` would turn `gs://b/x` into `<cwd>/gs:/b/x`.)
  """
  if is_local(path):
    return epath.Path(os.path.abspath(os.fspath(path)))
  return epath.Path(path)


def display_name(path: PathLike) -> str:
  """The last component of `path` (a run's default name), local paths resolved first."""
  if is_local(path):
    return pathlib.Path(path).resolve().name
  return epath.Path(path).name


class TextAppender:
  """Appends text to the file `path` (created if missing); one writer per file.

  Local: append mode. Object stores have no append: the file is written again whole (what it
  held when this appender first wrote, then everything appended since, kept in memory), fine
  for a metrics log's few hundred KB.
  """

  def __init__(self, path: PathLike):
    self.path = as_path(path)
    self._text: str | None = None      # remote: the file's whole text as last written

  def append(self, text: str) -> None:
    if is_local(self.path):
      with self.path.open("a") as f:
        f.write(text)
      return
    if self._text is None:
      self._text = self.path.read_text() if self.path.exists() else ""
    self._text += text
    self.path.write_text(self._text)


def copy_tree(src: PathLike, dst: PathLike, *, skip_unchanged: dict[str, int] | None = None
              ) -> None:
  """Copies the files under the local folder `src` to `dst` (any epath), keeping the layout.

  `skip_unchanged`: {relative path: size} of files copied before; those whose size is the same
  are not copied again (updated in place).
  """
  src = pathlib.Path(src)
  dst = as_path(dst)
  for file in sorted(p for p in src.rglob("*") if p.is_file()):
    rel = file.relative_to(src).as_posix()
    size = file.stat().st_size
    if skip_unchanged is not None and skip_unchanged.get(rel) == size:
      continue
    target = dst / rel
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(file.read_bytes())
    if skip_unchanged is not None:
      skip_unchanged[rel] = size


class MirroredDir:
  """A local folder for a library that writes only local files, mirrored to `target`.

  A local `target` is used as it is. A remote one gets a temporary local folder whose files are
  copied to `target` by `sync()` (files whose size changed since the last copy; at most every
  `min_interval_s` unless forced) and on `close()`, which also deletes the temporary folder.
  """

  def __init__(self, target: PathLike, *, min_interval_s: float = 60.0):
    self.target = as_path(target)
    self.remote = not is_local(self.target)
    self.min_interval_s = float(min_interval_s)
    self._copied: dict[str, int] = {}
    self._last_sync = time.monotonic()
    if self.remote:
      self.local = pathlib.Path(tempfile.mkdtemp(prefix="drivemvs_mirror_"))
    else:
      self.local = pathlib.Path(os.fspath(self.target))

  def sync(self, force: bool = False) -> None:
    if not self.remote or not self.local.exists():
      return
    if not force and time.monotonic() - self._last_sync < self.min_interval_s:
      return
    copy_tree(self.local, self.target, skip_unchanged=self._copied)
    self._last_sync = time.monotonic()

  def close(self) -> None:
    if self.remote and self.local.exists():
      self.sync(force=True)
      shutil.rmtree(self.local, ignore_errors=True)

  def __enter__(self) -> pathlib.Path:
    return self.local

  def __exit__(self, *exc):
    self.close()
    return False
