"""Exported weights: one folder with a run's variables as safetensors, its config and a model card.

    python -m drivemvs_jax.convert --kind export --workdir runs/tiny [--step S] --out weights/tiny

    DIR/model.safetensors  the model variables only (no optimiser state): '/'-joined paths
                           'params/...' and 'batch_stats/...', dtypes as trained; metadata:
                           format, step, the workdir, the licence (JSON)
    DIR/config.json        the run's config (W/config.json, unchanged)
    DIR/MODEL_CARD.md      a model card template: YAML front matter (`license`, `base_model`,
                           ...) and what to fill in

The folder loads wherever a run does: `drivemvs_jax.api.load(DIR)`, `predict --workdir DIR`,
`eval.py --workdir DIR` (`evaluate.load_variables`), and `--config.init_from=DIR` starts a new
run from it (`init_weights_path`). `is_export_dir` recognises it by model.safetensors +
config.json.

Licence
-------
A derived checkpoint inherits the licence of the weights its run started from (README,
"Licences"). `run_licence` follows the run's `config.init_from` (or `config.resume`) to a
folder written by `python -m drivemvs_jax.convert` (its `conversion.json` names the kind and
the ViT size), an earlier export (its licence), or another run (its own start), and maps it
with `weights_licence`; a run from scratch has only the code's Apache-2.0. Where the source
cannot be told (an older conversion without conversion.json, a bare .npz), the licence is
'unknown' and the card says to check it.
"""

from __future__ import annotations

import datetime
import json
import os
from typing import Any, Mapping

import numpy as np
from etils import epath

from drivemvs_jax import paths

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
CARD_FILE = "MODEL_CARD.md"
CONVERSION_FILE = "conversion.json"   # written by `convert` next to the converted checkpoint
FORMAT = "drivemvs-export/1"

NC = "non-commercial"
# The README's licence paragraph: (SPDX id or 'other' / 'unknown', name, terms) per source.
LICENCES: dict[str, dict[str, Any]] = {
    "scratch": {"license": "apache-2.0", "name": "Apache-2.0 (the code's; no initialisation "
                "weights)", "non_commercial": False},
    "dinov2": {"license": "apache-2.0", "name": "Apache-2.0 (DINOv2)", "non_commercial": False},
    "depth_anything_v2/S": {"license": "apache-2.0", "name": "Apache-2.0 (Depth-Anything-V2 "
                            "ViT-S)", "non_commercial": False},
    "depth_anything_v2/B": {"license": "cc-by-nc-4.0", "name": "CC-BY-NC-4.0 "
                            "(Depth-Anything-V2 ViT-B)", "non_commercial": True},
    "depth_anything_v2/L": {"license": "cc-by-nc-4.0", "name": "CC-BY-NC-4.0 "
                            "(Depth-Anything-V2 ViT-L)", "non_commercial": True},
    "video_depth_anything/B": {"license": "cc-by-nc-4.0", "name": "CC-BY-NC-4.0 "
                               "(Video-Depth-Anything ViT-B)", "non_commercial": True},
    "video_depth_anything/L": {"license": "cc-by-nc-4.0", "name": "CC-BY-NC-4.0 "
                               "(Video-Depth-Anything ViT-L)", "non_commercial": True},
    "mvsanywhere": {"license": "other", "name": "MVSAnywhere licence (non-commercial): its "
                    "repository's terms apply to its checkpoint and anything derived from it",
                    "non_commercial": True},
    "drivemvs_release": {"license": "other", "name": "DriveMVS release (built on MVSAnywhere): "
                         "the same non-commercial terms", "non_commercial": True},
}
UNKNOWN = {"license": "unknown", "name": "unknown: check the licence of the initialisation "
           "weights", "non_commercial": None}
VIT_SIZES = {384: "S", 768: "B", 1024: "L", 1536: "G"}


# ------------------------------------------------------------------------------------------
# Licences
# ------------------------------------------------------------------------------------------


def vit_size(state_dict: Mapping[str, Any], input_name: str = "") -> str | None:
  """'S' | 'B' | 'L' | 'G' of a ViT checkpoint (its cls_token width, else vits/vitb/... in the
  file name), or None."""
  for key, value in state_dict.items():
    if key.endswith("cls_token") and np.ndim(value) >= 1:
      size = VIT_SIZES.get(int(np.shape(value)[-1]))
      if size:
        return size
  name = input_name.lower()
  for tag in ("s", "b", "l", "g"):
    if f"vit{tag}" in name:
      return tag.upper()
  return None


def weights_licence(kind: str, size: str | None = None) -> dict[str, Any]:
  """The licence of weights converted with `--kind kind` (ViT `size` where it matters)."""
  for key in (f"{kind}/{size}", kind):
    if key in LICENCES:
      return dict(LICENCES[key], source=kind + (f" ViT-{size}" if size else ""))
  return dict(UNKNOWN, source=kind + (f" ViT-{size}" if size else ""),
              name=f"unknown: the README gives no licence for {kind}"
                   f"{' ViT-' + size if size else ''} weights; check the checkpoint's own")


def conversion_record(kind: str, input_path: str, state_dict: Mapping[str, Any]
                      ) -> dict[str, Any]:
  """What `convert` writes to OUT/conversion.json: the kind, the input and its licence."""
  size = vit_size(state_dict, os.path.basename(input_path)) if kind in (
      "depth_anything_v2", "video_depth_anything", "dinov2") else None
  return {"kind": kind, "input": os.path.basename(input_path), "vit_size": size,
          "licence": weights_licence(kind, size)}


def _config_licence(config: Any, depth: int) -> dict[str, Any]:
  init_from = str(config.get("init_from", "") or "")
  resume = str(config.get("resume", "") or "")
  start = resume or init_from
  if not start:
    return dict(LICENCES["scratch"], source="scratch")
  what = "config.resume" if resume else "config.init_from"
  licence = path_licence(paths.as_path(start), depth + 1)
  return dict(licence, via=f"{what}={start}" + (f" <- {licence['via']}" if "via" in licence
                                                else ""))


def path_licence(path: epath.Path, depth: int = 0) -> dict[str, Any]:
  """The licence of the weights at `path` (a converted folder, an export, a run, a file)."""
  if depth > 8:
    return dict(UNKNOWN, source=str(path))
  if path.is_file():
    if path.name == WEIGHTS_FILE and is_export_dir(path.parent):
      return path_licence(path.parent, depth)
    return dict(UNKNOWN, source=str(path))
  if is_export_dir(path):
    meta = read_metadata(path)
    return json.loads(meta["licence"]) if "licence" in meta else dict(UNKNOWN, source=str(path))
  if (path / CONVERSION_FILE).is_file():
    return dict(json.loads((path / CONVERSION_FILE).read_text())["licence"])
  # A run (workdir, W/checkpoints or W/checkpoints/<step>): where that run started.
  from drivemvs_jax.train import checkpoint as ckpt  # pylint: disable=g-import-not-at-top
  runs = [path]
  if path.name == ckpt.CHECKPOINT_SUBDIR:
    runs.append(path.parent)
  if path.parent.name == ckpt.CHECKPOINT_SUBDIR:
    runs.append(path.parent.parent)
  for folder in runs:
    if (folder / CONFIG_FILE).is_file():
      from drivemvs_jax.train import checkpoint  # pylint: disable=g-import-not-at-top
      return _config_licence(checkpoint.read_config(folder), depth)
  return dict(UNKNOWN, source=str(path))


def run_licence(config: Any) -> dict[str, Any]:
  """The licence a run's weights inherit (module docstring): `license` (SPDX id, 'other' or
  'unknown'), `name`, `non_commercial` (None: unknown), `source`, `via` (the chain)."""
  return _config_licence(config, 0)


# ------------------------------------------------------------------------------------------
# The folder
# ------------------------------------------------------------------------------------------


def is_export_dir(path: str | os.PathLike) -> bool:
  """Whether `path` (any epath) is an exported weights folder (model.safetensors and
  config.json)."""
  path = paths.as_path(path)
  return (path / WEIGHTS_FILE).is_file() and (path / CONFIG_FILE).is_file()


def init_weights_path(path: str | os.PathLike) -> epath.Path:
  """What `config.init_from` reads: an export folder's model.safetensors, else `path` itself."""
  path = paths.as_path(path)
  return path / WEIGHTS_FILE if is_export_dir(path) else path


def flatten_variables(variables: Mapping[str, Any]) -> dict[str, np.ndarray]:
  """{'params/a/b': array, 'batch_stats/...': array} of a variables tree (host numpy)."""
  out: dict[str, np.ndarray] = {}

  def walk(node, prefix):
    for key, value in node.items():
      name = f"{prefix}/{key}" if prefix else str(key)
      if isinstance(value, Mapping):
        walk(value, name)
      else:
        out[name] = np.ascontiguousarray(np.asarray(value))

  walk({k: variables[k] for k in ("params", "batch_stats") if variables.get(k)}, "")
  return out


def unflatten_variables(flat: Mapping[str, np.ndarray]) -> dict[str, Any]:
  """The nested {'params': ..., 'batch_stats': ...} of `flatten_variables`' keys."""
  tree: dict[str, Any] = {}
  for key, value in flat.items():
    node = tree
    *parents, leaf = key.split("/")
    for p in parents:
      node = node.setdefault(p, {})
    node[leaf] = value
  return tree


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
  """The safetensors metadata of an export folder (format, step, workdir, licence)."""
  # The safetensors header (8-byte little-endian length, then JSON), read alone from any epath.
  with (paths.as_path(path) / WEIGHTS_FILE).open("rb") as f:
    size = int.from_bytes(f.read(8), "little")
    header = json.loads(f.read(size))
  return dict(header.get("__metadata__") or {})


def load_variables(path: str | os.PathLike, step: int | None = None) -> dict[str, Any]:
  """The variables of an export folder; `step` must be None or the exported step."""
  from safetensors.numpy import load, load_file  # pylint: disable=g-import-not-at-top
  path = paths.as_path(path)
  if not is_export_dir(path):
    raise FileNotFoundError(f"{path}: not an exported weights folder (expected {WEIGHTS_FILE} "
                            f"and {CONFIG_FILE})")
  if step is not None:
    exported = read_metadata(path).get("step")
    if exported is None or int(exported) != int(step):
      raise FileNotFoundError(f"--step {step}: {path} is an exported weights folder of step "
                              f"{exported}; leave out --step")
  weights = path / WEIGHTS_FILE
  return unflatten_variables(load_file(os.fspath(weights)) if paths.is_local(weights)
                             else load(weights.read_bytes()))


def _card(config: Mapping[str, Any], licence: Mapping[str, Any], step: int, workdir: str,
          num_arrays: int, num_params: int) -> str:
  model = config.get("model", {})
  data = config.get("data", {})
  nc = licence.get("non_commercial")
  terms = ("non-commercial use only, inherited" if nc else
           "terms unknown: check them before any use" if nc is None else "permissive")
  front = {"license": licence["license"], "library_name": "drivemvs_jax",
           "pipeline_tag": "depth-estimation", "tags": ["depth-estimation",
                                                        "multi-view-stereo", "lidar", "jax"]}
  if licence["license"] in ("other", "unknown"):
    front["license_name"] = licence["name"]
  if licence.get("source") and licence.get("source") != "scratch":
    front["base_model"] = licence["source"]
  lines = ["---"] + [f"{k}: {json.dumps(v)}" for k, v in front.items()] + ["---", ""]
  lines += [
      f"# DriveMVS ({model.get('form', 'paper')} form): exported weights", "",
      "Metric depth for driving clips from images, poses, intrinsics and optional LiDAR "
      "prompts (drivemvs_jax, a JAX/Flax reimplementation of DriveMVS, CVPR 2026).", "",
      "## Licence", "",
      f"- weights: **{licence['name']}**; {terms}",
      f"- inherited from: {licence.get('source', '?')}"
      + (f" (via {licence['via']})" if licence.get("via") else ""),
      "- code: Apache-2.0", "",
      "## Use", "",
      "```python",
      "import drivemvs_jax",
      "model = drivemvs_jax.load('THIS_FOLDER')",
      "depth = model.predict_clip(images, K, world_T_cam, lidar=points, cam_T_lidar=T)",
      "```", "",
      "`python -m drivemvs_jax.predict --workdir THIS_FOLDER --clip CLIP --out OUT`, "
      "`eval.py --workdir THIS_FOLDER`, `train.py --config.init_from=THIS_FOLDER`.", "",
      "## Model", "",
      f"- exported from `{workdir}`, step {step}: {num_arrays} arrays, {num_params:,} numbers "
      "(parameters and batch statistics)",
      f"- input {list(data.get('image_hw', []))} (H, W), T = {data.get('frames_per_clip')} "
      f"frames per window, N = {data.get('num_sources')} sources; `config.json` is the run's "
      "config", "",
      "## Training data, evaluation, limitations", "",
      "TODO: the data the run trained on (config.json `data`), its evaluation "
      "(`eval.py --workdir THIS_FOLDER --out O`, metrics.md), known failure cases.", ""]
  return "\n".join(lines)


def export_run(workdir: str | os.PathLike, out_dir: str | os.PathLike,
               step: int | None = None) -> epath.Path:
  """Writes the export folder of a run's checkpoint (latest, or `step`) to a new `out_dir`
  (either may be any epath: gs://...)."""
  from safetensors.numpy import save  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.train import checkpoint  # pylint: disable=g-import-not-at-top
  workdir = paths.as_path(workdir)
  out = paths.as_path(out_dir)
  if not workdir.is_dir():
    raise FileNotFoundError(f"--workdir {workdir}: not a folder (expected a training run)")
  if not (workdir / CONFIG_FILE).is_file():
    raise FileNotFoundError(f"--workdir {workdir}: no {CONFIG_FILE} (expected a training run)")
  if out.exists():
    raise FileExistsError(f"--out: {out} exists; choose a new directory (nothing is "
                          "overwritten)")
  if step is None:
    step = checkpoint.checkpoint_location(workdir)[1]
  variables = checkpoint.restore_variables(workdir, step=step)
  config = checkpoint.read_config(workdir)
  licence = run_licence(config)
  flat = flatten_variables(variables)
  metadata = {"format": FORMAT, "step": str(int(step)), "workdir": str(workdir),
              "licence": json.dumps(licence),
              "exported": datetime.datetime.now(datetime.timezone.utc).isoformat()}
  out.mkdir(parents=True)
  (out / WEIGHTS_FILE).write_bytes(save(flat, metadata=metadata))
  num_params = int(sum(v.size for v in flat.values()))
  raw = json.loads((workdir / CONFIG_FILE).read_text())
  (out / CARD_FILE).write_text(_card(raw, licence, int(step), str(workdir), len(flat),
                                     num_params))
  # config.json last: a folder left half-written by a crash is not taken for an export.
  (out / CONFIG_FILE).write_bytes((workdir / CONFIG_FILE).read_bytes())
  return out


__all__ = ["CARD_FILE", "CONFIG_FILE", "FORMAT", "LICENCES", "WEIGHTS_FILE", "export_run",
           "flatten_variables", "init_weights_path", "is_export_dir", "load_variables",
           "path_licence", "read_metadata", "run_licence", "unflatten_variables", "vit_size",
           "weights_licence"]
