"""Shared machinery for converting PyTorch weights into Flax variable trees.

A converter reads a flat PyTorch `state_dict` (names like `net.4.0.conv1.weight`), consumes
its tensors *by name* through a `KeyMapper`, and writes them, re-laid-out, into a nested Flax
variables dict (`{"params": ..., "batch_stats": ...}`). At the end `KeyMapper.finish` reports,
by name, every source tensor that was not consumed and every target leaf that was not written,
and raises on the latter unless explicitly allowed; a shape mismatch raises at once, naming the
source key, the target path and both shapes.

Layout conversions (PyTorch -> Flax, channels-last):
* Conv2d weight (O, I, kh, kw) -> kernel (kh, kw, I, O).
* Linear weight (out, in) -> kernel (in, out).
* ConvTranspose2d weight (I, O, kh, kw) -> kernel (kh, kw, I, O) with both spatial axes
  flipped, for `flax.linen.ConvTranspose(transpose_kernel=False)` with padding
  `conv_transpose_padding(k, p)` (pinned by a numerical test against the transposed-conv
  definition in tests/convert/test_common.py).
* LayerNorm / GroupNorm / BatchNorm `weight` -> `scale`; BatchNorm running statistics go to
  the `batch_stats` collection as `mean` / `var`.

Files: `.safetensors` and `.npz` are read with numpy only. `.pth` / `.pth.tar` / `.pt` / `.ckpt`
/ `.bin` need torch
(`pip install drivemvs_jax[torch]`); Lightning checkpoints keep the weights under
`state_dict`, which is unwrapped.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import os
import pathlib
import re
import zipfile
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

StateDict = dict[str, np.ndarray]
PathLike = str | os.PathLike

_TORCH_SUFFIXES = (".pth", ".pt", ".ckpt", ".bin", ".pth.tar")


def _weights_suffix(path: pathlib.Path) -> str:
  """The format suffix of a weights file: `.pth.tar` (torch.save under the name the
  anti-aliased ResNet-18 and other ImageNet checkpoints use) or the last suffix, lower case."""
  name = path.name.lower()
  return ".pth.tar" if name.endswith(".pth.tar") else path.suffix.lower()


# ------------------------------------------------------------------------------------------
# Loading.
# ------------------------------------------------------------------------------------------


def _to_numpy_float32(value: Any) -> np.ndarray:
  """Returns a numpy copy of a torch tensor or array; floating types become float32."""
  if hasattr(value, "detach"):  # torch.Tensor without importing torch here.
    value = value.detach().cpu()
    if value.is_floating_point():
      value = value.float()
    value = value.numpy()
  arr = np.asarray(value)
  if np.issubdtype(arr.dtype, np.floating) and arr.dtype != np.float32:
    arr = arr.astype(np.float32)
  return arr


def _unwrap_checkpoint(obj: Any, path: PathLike) -> Mapping[str, Any]:
  """Finds the flat name -> tensor mapping inside a loaded torch checkpoint object."""
  if not isinstance(obj, Mapping):
    raise ValueError(f"{path}: expected a state dict (a mapping of names to tensors), "
                     f"found {type(obj).__name__}.")
  # Lightning puts the weights under `state_dict`; other trainers use `model` or `module`.
  for nest_key in ("state_dict", "model", "module"):
    inner = obj.get(nest_key)
    if isinstance(inner, Mapping) and inner and all(
        hasattr(v, "shape") for v in inner.values()):
      return inner
  tensors = {k: v for k, v in obj.items() if hasattr(v, "shape")}
  if not tensors:
    raise ValueError(f"{path}: no tensors found at the top level or under "
                     f"'state_dict'/'model'/'module'; top-level keys: {sorted(obj)[:20]}.")
  return tensors


def _load_torch(path: pathlib.Path) -> Mapping[str, Any]:
  try:
    import torch  # pylint: disable=g-import-not-at-top
  except ImportError as e:
    raise ImportError(
        f"Reading '{path}' ({_weights_suffix(path)}) needs PyTorch. Install it with "
        "`pip install drivemvs_jax[torch]`, or export the weights to .safetensors/.npz "
        "on a machine that has torch.") from e
  try:
    obj = torch.load(path, map_location="cpu", weights_only=True)
  except Exception:  # pylint: disable=broad-except
    # Lightning checkpoints pickle their hyper-parameters as project classes (e.g.
    # MVSAnywhere's Options) that are not importable here. Unpickle those as inert stubs;
    # tensors are rebuilt by torch's own machinery.
    import pickle  # pylint: disable=g-import-not-at-top

    class _Stub:

      def __init__(self, *args, **kwargs):
        del args, kwargs

      def __setstate__(self, state):
        del state

    class _StubUnpickler(pickle.Unpickler):

      def find_class(self, module, name):
        if module.split(".")[0] in ("torch", "collections", "numpy", "builtins", "_codecs"):
          return super().find_class(module, name)
        return _Stub

    class _StubPickleModule:
      Unpickler = _StubUnpickler
      load = pickle.load
      __name__ = "pickle"

    obj = torch.load(path, map_location="cpu", weights_only=False,
                     pickle_module=_StubPickleModule)
  return _unwrap_checkpoint(obj, path)


class WeightsFileError(ValueError):
  """A weights file cannot be read as its suffix says; the message names the file."""


# What each numpy-readable suffix must hold, said when a file does not.
_EXPECTED_CONTENT = {
    ".safetensors": "a safetensors file (8-byte header length, JSON header, tensor bytes), "
                    "as written by safetensors' save_file",
    ".npz": "a numpy .npz archive of arrays without pickled objects, as written by np.savez",
}


def _load_numpy_weights(path: pathlib.Path, suffix: str) -> dict[str, np.ndarray]:
  """A .safetensors or .npz file's arrays; WeightsFileError naming the file if it is not one.

  The libraries' own errors ("header too large", "File is not a zip file") name neither the
  file nor what it should hold; a truncated download or a renamed .pth looks like this.
  """
  from safetensors import SafetensorError  # pylint: disable=g-import-not-at-top
  from safetensors.numpy import load_file  # pylint: disable=g-import-not-at-top

  def error(cause: Exception | str) -> WeightsFileError:
    what = f"{type(cause).__name__}: {cause}" if isinstance(cause, Exception) else cause
    return WeightsFileError(f"{path}: cannot read the weights ({what}); expected "
                            f"{_EXPECTED_CONTENT[suffix]}")

  unreadable = (SafetensorError, OSError, ValueError, EOFError, zipfile.BadZipFile)
  try:
    if suffix == ".safetensors":
      return load_file(str(path))
    obj = np.load(path, allow_pickle=False)
  except unreadable as e:
    raise error(e) from e
  if not isinstance(obj, np.lib.npyio.NpzFile):  # a single .npy array under this name
    raise error(f"a single {type(obj).__name__}, not an archive")
  with obj as f:
    try:  # members are decompressed here: a damaged one fails only now
      return {k: f[k] for k in f.files}
    except unreadable as e:
      raise error(e) from e


def load_state_dict(path: PathLike) -> StateDict:
  """Loads a flat PyTorch state dict as numpy arrays (floating tensors as float32).

  Args:
    path: a `.safetensors`, `.npz`, or torch `.pth`/`.pth.tar`/`.pt`/`.ckpt`/`.bin` file.
      Lightning checkpoints (`{"state_dict": ...}`) are unwrapped.

  Returns:
    {name: array} with the original PyTorch key names.
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"weights file not found: {path}")
  suffix = _weights_suffix(path)
  if suffix in _EXPECTED_CONTENT:
    raw = _load_numpy_weights(path, suffix)
  elif suffix in _TORCH_SUFFIXES:
    raw = _load_torch(path)
  else:
    raise ValueError(f"{path}: unsupported weights format '{suffix}'; expected .safetensors, "
                     f".npz, or one of {_TORCH_SUFFIXES} (needs torch).")
  return {k: _to_numpy_float32(v) for k, v in raw.items()}


@dataclasses.dataclass(frozen=True)
class VectorFile:
  """The parts of a reference vector file (see /work/shared/vectors/README.md)."""
  params: StateDict
  inputs: StateDict
  outputs: StateDict
  intermediates: StateDict
  metadata: dict[str, Any]

  def __iter__(self):
    return iter((self.params, self.inputs, self.outputs, self.intermediates, self.metadata))


def load_vector_file(path: PathLike) -> VectorFile:
  """Reads a reference vector `.safetensors` file.

  Returns a `VectorFile`, which also unpacks as
  `(params, inputs, outputs, intermediates, metadata)`. Each of the first four maps names with
  their group prefix removed (`params/net.0.weight` -> `net.0.weight`) to float32 arrays.
  Metadata values that are JSON (`build`, `config`, ...) are decoded; others stay strings.
  """
  from safetensors import safe_open  # pylint: disable=g-import-not-at-top
  from safetensors.numpy import load_file  # pylint: disable=g-import-not-at-top
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"vector file not found: {path}")
  with safe_open(str(path), "np") as f:
    raw_meta = f.metadata() or {}
  metadata: dict[str, Any] = {}
  for k, v in raw_meta.items():
    try:
      metadata[k] = json.loads(v)
    except (TypeError, ValueError):
      metadata[k] = v
  groups: dict[str, StateDict] = {g: {} for g in ("params", "inputs", "outputs",
                                                  "intermediates")}
  for name, arr in load_file(str(path)).items():
    group, _, rest = name.partition("/")
    if group not in groups or not rest:
      raise ValueError(f"{path}: tensor '{name}' is not under params/, inputs/, outputs/ or "
                       "intermediates/.")
    groups[group][rest] = arr
  return VectorFile(metadata=metadata, **groups)


# ------------------------------------------------------------------------------------------
# Layout conversions.
# ------------------------------------------------------------------------------------------


def _check_ndim(w: np.ndarray, ndim: int, what: str, layout: str) -> None:
  if w.ndim != ndim:
    raise ValueError(f"{what} weight must be {ndim}-D {layout}, found shape {w.shape}.")


def conv2d_kernel(w: np.ndarray) -> np.ndarray:
  """PyTorch Conv2d weight (O, I, kh, kw) -> Flax Conv kernel (kh, kw, I, O)."""
  _check_ndim(w, 4, "Conv2d", "(O, I, kh, kw)")
  return np.ascontiguousarray(np.transpose(w, (2, 3, 1, 0)))


def linear_kernel(w: np.ndarray) -> np.ndarray:
  """PyTorch Linear weight (out, in) -> Flax Dense kernel (in, out)."""
  _check_ndim(w, 2, "Linear", "(out, in)")
  return np.ascontiguousarray(w.T)


def conv_transpose2d_kernel(w: np.ndarray) -> np.ndarray:
  """PyTorch ConvTranspose2d weight (I, O, kh, kw) -> Flax ConvTranspose kernel (kh, kw, I, O).

  For `flax.linen.ConvTranspose(..., transpose_kernel=False)` (the default), which runs a
  plain correlation over the stride-dilated input. PyTorch's transposed conv is the adjoint of
  its correlation, i.e. a correlation with the spatially flipped kernel, hence the flip. Use
  `conv_transpose_padding` for the matching padding.
  """
  _check_ndim(w, 4, "ConvTranspose2d", "(I, O, kh, kw)")
  return np.ascontiguousarray(np.transpose(w, (2, 3, 0, 1))[::-1, ::-1])


def conv_transpose_padding(kernel_size: int, padding: int = 0,
                           output_padding: int = 0) -> tuple[int, int]:
  """Flax ConvTranspose padding (low, high) equal to PyTorch's `padding`/`output_padding`.

  Output size is then (in - 1) * stride - 2 * padding + kernel_size + output_padding, as in
  PyTorch (dilation 1).
  """
  lo = kernel_size - 1 - padding
  return (lo, lo + output_padding)


# ------------------------------------------------------------------------------------------
# Key mapping with a report.
# ------------------------------------------------------------------------------------------

TargetPath = str | tuple[str, ...]


def _split_path(path: TargetPath) -> tuple[str, ...]:
  parts = tuple(path.split("/")) if isinstance(path, str) else tuple(path)
  if len(parts) < 2 or not all(isinstance(p, str) and p for p in parts):
    raise ValueError(f"target path must be 'collection/.../leaf' with at least two parts, "
                     f"found {path!r}.")
  return parts


def flatten_tree(tree: Mapping[str, Any], prefix: tuple[str, ...] = ()) -> dict[
    tuple[str, ...], Any]:
  """Flattens a nested dict to {path tuple: leaf}."""
  out: dict[tuple[str, ...], Any] = {}
  for k, v in tree.items():
    if isinstance(v, Mapping):
      out.update(flatten_tree(v, prefix + (str(k),)))
    else:
      # Flax boxes logically partitioned params (nn.LogicallyPartitioned); use the value.
      out[prefix + (str(k),)] = v.unbox() if hasattr(v, "unbox") else v
  return out


def unflatten_tree(flat: Mapping[tuple[str, ...], Any]) -> dict[str, Any]:
  """Inverse of `flatten_tree`."""
  root: dict[str, Any] = {}
  for path, leaf in flat.items():
    node = root
    for p in path[:-1]:
      node = node.setdefault(p, {})
    node[path[-1]] = leaf
  return root


@dataclasses.dataclass
class ConversionReport:
  """What a conversion consumed and what it left over (all by name)."""
  used: list[str]
  unused: list[str]
  skipped: list[str]
  missing: list[str]  # target paths not written (only non-empty when allowed)

  def __str__(self) -> str:
    lines = [f"converted {len(self.used)} tensors, skipped {len(self.skipped)} on purpose"]
    if self.unused:
      lines.append(f"{len(self.unused)} source tensors unused: " + ", ".join(self.unused))
    if self.missing:
      lines.append(f"{len(self.missing)} target leaves kept from init: "
                   + ", ".join(self.missing))
    return "\n".join(lines)


class KeyMapper:
  """Consumes PyTorch tensors by name and builds a nested Flax variables dict.

  Usage:
    mapper = KeyMapper(state_dict, template=jax.eval_shape(model.init, ...))
    mapper.conv("net.0", "params/conv1", bias=False)
    mapper.batch_norm("net.1", "bn1")
    mapper.skip("net.3.1.filt")
    variables, report = mapper.finish()

  `template` (optional) is a variables tree of arrays or ShapeDtypeStructs; with it every
  write is shape-checked immediately, and `finish` reports target leaves that were never
  written.
  """

  def __init__(self, state_dict: Mapping[str, np.ndarray], *,
               template: Mapping[str, Any] | None = None, source_name: str = "checkpoint"):
    self._sd = dict(state_dict)
    self._used: set[str] = set()
    self._skipped: set[str] = set()
    self._out: dict[tuple[str, ...], np.ndarray] = {}
    self._source_of: dict[tuple[str, ...], str] = {}
    self._template = flatten_tree(template) if template is not None else None
    self.source_name = source_name

  # -- source side --------------------------------------------------------------------------

  def has(self, key: str) -> bool:
    return key in self._sd

  def keys(self, prefix: str = "") -> list[str]:
    return sorted(k for k in self._sd if k.startswith(prefix))

  def get(self, key: str) -> np.ndarray:
    """Returns source tensor `key` and marks it used; a clear KeyError if absent."""
    if key not in self._sd:
      close = difflib.get_close_matches(key, list(self._sd), n=3, cutoff=0.6)
      hint = f"; closest names: {close}" if close else ""
      raise KeyError(f"{self.source_name}: expected tensor '{key}' is missing{hint}.")
    self._used.add(key)
    return self._sd[key]

  def skip(self, *patterns: str) -> None:
    """Marks source keys matching the regexes (full match) as intentionally unused."""
    for pat in patterns:
      rx = re.compile(pat)
      for k in self._sd:
        if rx.fullmatch(k):
          self._skipped.add(k)

  # -- target side --------------------------------------------------------------------------

  def set(self, path: TargetPath, value: np.ndarray, *, source: str = "<computed>") -> None:
    """Writes `value` at target `path`, shape-checked against the template if any."""
    parts = _split_path(path)
    value = np.asarray(value)
    if parts in self._out:
      raise ValueError(f"target '{'/'.join(parts)}' written twice (from "
                       f"'{self._source_of[parts]}' and '{source}').")
    if self._template is not None:
      if parts not in self._template:
        near = difflib.get_close_matches("/".join(parts),
                                         ["/".join(p) for p in self._template], n=3)
        raise KeyError(f"{self.source_name}: '{source}' maps to target "
                       f"'{'/'.join(parts)}', which the model does not have; closest: {near}.")
      want = tuple(self._template[parts].shape)
      if tuple(value.shape) != want:
        raise ValueError(f"{self.source_name}: shape mismatch for '{source}' -> "
                         f"'{'/'.join(parts)}': converted source has {tuple(value.shape)}, "
                         f"model expects {want}.")
    self._out[parts] = value
    self._source_of[parts] = source

  def copy(self, src: str, dst: TargetPath) -> None:
    """Copies a tensor without any layout change."""
    self.set(dst, self.get(src), source=src)

  def conv(self, src: str, dst: TargetPath, *, bias: bool = True) -> None:
    """Conv2d `src.weight` (+ `src.bias`) -> `dst/kernel` (+ `dst/bias`), under params."""
    dst = _module_path(dst)
    self.set(dst + ("kernel",), conv2d_kernel(self.get(f"{src}.weight")), source=f"{src}.weight")
    if bias:
      self.set(dst + ("bias",), self.get(f"{src}.bias"), source=f"{src}.bias")

  def conv_transpose(self, src: str, dst: TargetPath, *, bias: bool = True) -> None:
    """ConvTranspose2d -> Flax ConvTranspose(transpose_kernel=False) kernel (+ bias)."""
    dst = _module_path(dst)
    self.set(dst + ("kernel",), conv_transpose2d_kernel(self.get(f"{src}.weight")),
             source=f"{src}.weight")
    if bias:
      self.set(dst + ("bias",), self.get(f"{src}.bias"), source=f"{src}.bias")

  def linear(self, src: str, dst: TargetPath, *, bias: bool = True) -> None:
    """Linear -> Dense kernel (in, out) (+ bias)."""
    dst = _module_path(dst)
    self.set(dst + ("kernel",), linear_kernel(self.get(f"{src}.weight")), source=f"{src}.weight")
    if bias:
      self.set(dst + ("bias",), self.get(f"{src}.bias"), source=f"{src}.bias")

  def norm(self, src: str, dst: TargetPath, *, bias: bool = True) -> None:
    """LayerNorm / GroupNorm weight -> scale (+ bias)."""
    dst = _module_path(dst)
    self.set(dst + ("scale",), self.get(f"{src}.weight"), source=f"{src}.weight")
    if bias:
      self.set(dst + ("bias",), self.get(f"{src}.bias"), source=f"{src}.bias")

  def batch_norm(self, src: str, dst: TargetPath) -> None:
    """BatchNorm2d -> params {scale, bias} and batch_stats {mean, var}; skips the counter."""
    mod = _module_path(dst)[1:]
    self.set(("params",) + mod + ("scale",), self.get(f"{src}.weight"), source=f"{src}.weight")
    self.set(("params",) + mod + ("bias",), self.get(f"{src}.bias"), source=f"{src}.bias")
    self.set(("batch_stats",) + mod + ("mean",), self.get(f"{src}.running_mean"),
             source=f"{src}.running_mean")
    self.set(("batch_stats",) + mod + ("var",), self.get(f"{src}.running_var"),
             source=f"{src}.running_var")
    self.skip(re.escape(f"{src}.num_batches_tracked"))

  # -- report -------------------------------------------------------------------------------

  def unused(self, prefix: str = "") -> list[str]:
    """Source keys under `prefix` that were neither consumed nor skipped."""
    return sorted(k for k in self._sd if k.startswith(prefix)
                  and k not in self._used and k not in self._skipped)

  def finish(self, *, prefix: str = "", allow_missing: Iterable[str] = (),
             allow_unused: Iterable[str] = (), strict_unused: bool = False
             ) -> tuple[dict[str, Any], ConversionReport]:
    """Returns (variables, report).

    Args:
      prefix: only source keys under this prefix count for the unused report.
      allow_missing: regexes (full match on 'collection/a/b') of template leaves that may stay
        unwritten; they are filled from the template (which must then hold arrays).
      allow_unused: regexes of source keys that may stay unused without being listed.
      strict_unused: raise if any source key is unused.

    Raises:
      KeyError: a template leaf was not written and is not allowed to be missing, or
        `strict_unused` and some source key was not consumed.
    """
    allow_missing_rx = [re.compile(p) for p in allow_missing]
    self.skip(*allow_unused)
    out = dict(self._out)
    missing: list[str] = []
    if self._template is not None:
      not_written = [p for p in self._template if p not in out]
      bad = [p for p in not_written
             if not any(rx.fullmatch("/".join(p)) for rx in allow_missing_rx)]
      if bad:
        raise KeyError(f"{self.source_name}: {len(bad)} model variables have no source "
                       f"tensor: {['/'.join(p) for p in bad]}.")
      for p in not_written:
        leaf = self._template[p]
        if not isinstance(leaf, (np.ndarray,)) and not hasattr(leaf, "__array__"):
          raise KeyError(f"{self.source_name}: model variable '{'/'.join(p)}' may be missing "
                         "but the template holds no value for it (pass initialised "
                         "variables, not shapes).")
        out[p] = np.asarray(leaf)
        missing.append("/".join(p))
    unused = self.unused(prefix)
    if strict_unused and unused:
      raise KeyError(f"{self.source_name}: {len(unused)} source tensors were not used: "
                     f"{unused}.")
    report = ConversionReport(used=sorted(self._used), unused=unused,
                              skipped=sorted(self._skipped), missing=sorted(missing))
    return unflatten_tree(out), report


def _module_path(dst: TargetPath) -> tuple[str, ...]:
  """A module path: 'a/b' means params/a/b; an explicit collection may lead."""
  parts = tuple(dst.split("/")) if isinstance(dst, str) else tuple(dst)
  if not parts or not all(parts):
    raise ValueError(f"bad module path {dst!r}.")
  if parts[0] not in ("params", "batch_stats"):
    parts = ("params",) + parts
  return parts
