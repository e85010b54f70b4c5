"""Converts public PyTorch weights into a DriveMVS Orbax checkpoint that `config.init_from` loads.

    python -m drivemvs_jax.convert --kind mvsanywhere --input mvsanywhere_hero.ckpt \
        --config configs/mvsanywhere.py --out weights/mvsa
    python -m drivemvs_jax.convert --kind depth_anything_v2 --input depth_anything_v2_vitb.pth \
        --config configs/full.py --out weights/dav2_b
    python -m drivemvs_jax.convert --kind drivemvs_release --input drivemvs.ckpt \
        --config configs/release.py --out weights/release
    python -m drivemvs_jax.convert --kind video_depth_anything \
        --input video_depth_anything_vitb.pth --config configs/release.py --out weights/vda_b
    python -m drivemvs_jax.convert --kind export --workdir runs/tiny [--step S] --out weights/tiny

Kinds (see `convert/mvsanywhere.py`):
* `mvsanywhere`: a whole MVSAnywhere DepthModel; DriveMVS's own branches keep their
  (zero-initialised output projection) initial values.
* `depth_anything_v2`: `pretrained.*` -> mono encoder, `depth_head.*` -> decoder.
* `dinov2`: a DINOv2 hub checkpoint -> mono encoder and the combiner's blocks (`--targets`).
* `resnet18`: an (anti-aliased) ResNet-18 -> matching encoder stem and layer1.
* `drivemvs_release`: a whole DriveMVS release `DepthModel` (the authors' Lightning `.ckpt`,
  whose `state_dict` holds the vectors README R.8 keys, or the same keys in a .safetensors /
  .npz) into the release form (`model.form="release"`, `configs/release.py`); every model
  variable must come from the file (`convert/release.py::convert_release`).
* `video_depth_anything`: the four motion modules of a Video-Depth-Anything checkpoint
  (`head.motion_modules.{0..3}.*`, REFERENCE §15.2) -> the decoder's temporal layers
  `decoder/temporal_{0..3}` of either form, as the release initialises its temporal head
  (`convert/release.py::convert_vda_motion_modules`): `proj_out` zeroed again, so each layer
  starts as the identity (`--keep_proj_out` keeps VDA's); the paper form's motion embedding
  and every other parameter keep their fresh initialisation, VDA's encoder and head are
  skipped (named in the report). The model needs temporal layers (`model.decoder.temporal`)
  with VDA's 8 heads and the checkpoint's channel widths (`video_depth_anything_vitb.pth`:
  configs/full.py, configs/release.py).
Everything the file does not provide keeps the values of a fresh initialisation of the model
(seed `--seed`). The model comes from `--config` (a `configs/*.py` whose `get_config()` has a
`model` field; `FILE:arg` passes `arg`) or from `--variant`, with `--config.model.a.b=v`
overrides (the config convention of every command: `drivemvs_jax/cli.py`).

Output: `OUT/` is an `ocp.StandardCheckpointer` checkpoint of `{"params", "batch_stats"}`
(`config.init_from = OUT` loads its params; batch_stats hold the matching encoder's BatchNorm
statistics) plus `OUT/conversion_report.txt` and `OUT/conversion.json` (the kind, the input's
name, the ViT size and the weights' licence, which runs started from OUT inherit:
`convert/export.py`). OUT must not exist yet (nothing is overwritten).

`--kind export` goes the other way: a training run's checkpoint (`--workdir`, latest or
`--step`) to a weights folder `OUT/model.safetensors` (parameters and batch statistics only) +
`OUT/config.json` + `OUT/MODEL_CARD.md` (`convert/export.py`), which `api.load`, `predict`,
`eval.py --workdir` and `config.init_from` accept.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import ml_collections
import numpy as np
from flax.core import meta as flax_meta

from drivemvs_jax import cli
from drivemvs_jax.convert import common
from drivemvs_jax.convert import export
from drivemvs_jax.convert import mvsanywhere as convert_mvsa
from drivemvs_jax.convert import release as convert_release
from drivemvs_jax.models import drivemvs
from drivemvs_jax.models import variants

KINDS = ("mvsanywhere", "depth_anything_v2", "dinov2", "resnet18", "drivemvs_release",
         "video_depth_anything")
EXPORT_KIND = "export"  # a training run -> an exported weights folder (convert/export.py)
# --variant default per kind (without --config).
DEFAULT_VARIANT = {"mvsanywhere": "mvsanywhere", "drivemvs_release": "release"}
REPORT_FILE = "conversion_report.txt"
VDA_HEADS = 8  # attention heads of every VDA motion module (REFERENCE §15.2)
PROG = "python -m drivemvs_jax.convert"


def load_model_config(config: str | None, variant: str | None, overrides: Sequence[str] = (),
                      prog: str = PROG) -> ml_collections.ConfigDict:
  """The model config from a `configs/*.py` file (`PATH[:arg]`) or a variant name, with
  `--config.model.a.b=v` overrides (`cli.apply_overrides`)."""
  if config:
    path = pathlib.Path(config.partition(":")[0])
    if not path.is_file():
      raise FileNotFoundError(f"--config: {path} does not exist")
    full = cli.load_config_file(config)  # ConfigFileError (a ValueError) without get_config
    if "model" not in full:
      raise ValueError(f"--config: {path}: get_config() has no 'model' field")
  else:
    full = ml_collections.ConfigDict({"model": variants.model_config(variant or "full")})
  return cli.apply_overrides(full, overrides, prog).model


def template_variables(model_config: ml_collections.ConfigDict, seed: int = 0,
                       real: Sequence[str] = (".*",)) -> dict[str, Any]:
  """DriveMVS variables: shapes everywhere, real initial values where a regex in `real` matches.

  Parameter shapes do not depend on the input size, so the model is initialised on a small
  example batch; only the leaves matching `real` are computed (XLA drops the rest of the
  initialisation), the others are `jax.ShapeDtypeStruct`s to be filled by a conversion.
  """
  model = drivemvs.build_model(model_config)
  batch = drivemvs.example_batch(model_config)
  rngs = lambda key: {"params": key, "dropout": key}
  template = flax_meta.unbox(jax.eval_shape(lambda: model.init(rngs(jax.random.key(0)),
                                                                 batch)))
  patterns = [re.compile(p) for p in real]
  if not patterns:
    return template
  flat = common.flatten_tree(template)
  wanted = ["/".join(k) for k in flat if any(p.fullmatch("/".join(k)) for p in patterns)]

  def init(key):
    values = common.flatten_tree(flax_meta.unbox(model.init(rngs(key), batch)))
    return {name: values[tuple(name.split("/"))] for name in wanted}

  for name, value in jax.jit(init)(jax.random.key(seed)).items():
    flat[tuple(name.split("/"))] = np.asarray(value)
  return common.unflatten_tree(flat)


def _zero_views(shapes: Any) -> Any:
  """Read-only zero arrays of the template's shapes that take no memory (checks only)."""
  return jax.tree.map(lambda s: np.broadcast_to(np.zeros((), s.dtype), s.shape), shapes)


def check_vda_model(model_config: ml_collections.ConfigDict) -> None:
  """ValueError naming the key unless the model has temporal layers VDA's modules fit."""
  dcfg = model_config.decoder
  if not dcfg.get("temporal", False):
    raise ValueError("--kind video_depth_anything: the model config has "
                     "model.decoder.temporal=False (no temporal layers to fill); expected a "
                     "config with temporal layers (configs/release.py, configs/full.py, "
                     "configs/tiny.py)")
  heads = dcfg.get("temporal_heads", VDA_HEADS)
  if heads != VDA_HEADS:
    raise ValueError(f"--kind video_depth_anything: model.decoder.temporal_heads={heads}; "
                     f"expected {VDA_HEADS}, the heads of Video-Depth-Anything's motion "
                     "modules")


def convert_vda(state_dict: Mapping[str, np.ndarray], template: Mapping[str, Any], *,
                keep_proj_out: bool = False
                ) -> tuple[dict[str, Any], convert_mvsa.ModelConversionReport]:
  """A Video-Depth-Anything checkpoint into `template`'s temporal layers.

  Every other leaf keeps its template value: `report.new` the paper form's motion embeddings
  (`decoder/temporal_{i}/motion`), `report.kept` the rest.
  """
  if not any(k.startswith(convert_release.VDA_MOTION_PREFIX) for k in state_dict):
    raise ValueError(f"--kind video_depth_anything: the checkpoint has no "
                     f"'{convert_release.VDA_MOTION_PREFIX}*' tensors; expected a "
                     "Video-Depth-Anything checkpoint (video_depth_anything_vit{s,b,l}.pth)")
  variables, report = convert_release.convert_vda_motion_modules(
      state_dict, template=template, zero_proj_out=not keep_proj_out)
  motion = re.compile(convert_release.vda_motion_pattern())
  new = [p for p in report.missing if motion.fullmatch(p)]
  kept = [p for p in report.missing if not motion.fullmatch(p)]
  return variables, convert_mvsa.ModelConversionReport(
      used=report.used, unused=report.unused, skipped=report.skipped, missing=report.missing,
      new=new, kept=kept)


def convert_state_dict(kind: str, state_dict: Mapping[str, np.ndarray],
                       model_config: ml_collections.ConfigDict, *, seed: int = 0,
                       dinov2_targets: Sequence[str] = ("mono_encoder", "combiner"),
                       keep_proj_out: bool = False
                       ) -> tuple[dict[str, Any], convert_mvsa.ModelConversionReport]:
  """(DriveMVS variables {params, batch_stats} as numpy, report) for one checkpoint.

  keep_proj_out: `video_depth_anything` only: keep VDA's `proj_out` instead of zeroing it.
  """
  if kind == "mvsanywhere":
    template = template_variables(model_config, seed, real=convert_mvsa.NEW_BRANCHES)
    variables, report = convert_mvsa.convert_mvsanywhere_checkpoint(state_dict,
                                                                     template=template)
  elif kind == "drivemvs_release":
    form = model_config.get("form", "paper")
    if form != "release":
      raise ValueError(f"--kind drivemvs_release: the model config has model.form={form!r}; "
                       "expected 'release' (--config configs/release.py[:size=...] or "
                       "--variant release)")
    # Every variable comes from the checkpoint: shapes are enough.
    template = template_variables(model_config, seed, real=())
    variables, report = convert_release.convert_release(state_dict, template=template)
  elif kind == "video_depth_anything":
    check_vda_model(model_config)
    # Against the shapes first: a missing tensor or a channel width that does not fit fails
    # at once, before the (slow to compile) initialisation of the whole model.
    shapes = template_variables(model_config, seed, real=())
    convert_vda(state_dict, _zero_views(shapes), keep_proj_out=keep_proj_out)
    template = template_variables(model_config, seed)
    variables, report = convert_vda(state_dict, template, keep_proj_out=keep_proj_out)
  else:
    template = template_variables(model_config, seed)
    if kind == "depth_anything_v2":
      variables, report = convert_mvsa.convert_depth_anything_v2(state_dict, template=template)
    elif kind == "dinov2":
      variables, report = convert_mvsa.convert_dinov2(state_dict, template=template,
                                                      targets=tuple(dinov2_targets))
    elif kind == "resnet18":
      variables, report = convert_mvsa.convert_resnet18(state_dict, template=template)
    else:
      raise ValueError(f"--kind must be one of {KINDS}, found {kind!r}")
  variables = {k: jax.tree.map(np.asarray, variables.get(k, {}))
               for k in ("params", "batch_stats")}
  return variables, report


def save_variables(out_dir: str | pathlib.Path, variables: Mapping[str, Any],
                   report: Any = None, record: Mapping[str, Any] | None = None
                   ) -> pathlib.Path:
  """Writes `{"params", "batch_stats"}` with `ocp.StandardCheckpointer` into `out_dir`, the
  report and `record` (`export.conversion_record`: kind, input, licence) beside it."""
  import orbax.checkpoint as ocp  # pylint: disable=g-import-not-at-top
  out = pathlib.Path(out_dir).absolute()
  if out.exists():
    raise FileExistsError(f"--out: {out} exists; choose a new directory (nothing is "
                          "overwritten)")
  tree = {k: dict(variables.get(k, {})) for k in ("params", "batch_stats")}
  with ocp.StandardCheckpointer() as ckptr:
    ckptr.save(out, tree)
    ckptr.wait_until_finished()
  if report is not None:
    (out / REPORT_FILE).write_text(_report_text(report) + "\n")
  if record is not None:
    (out / export.CONVERSION_FILE).write_text(json.dumps(dict(record), indent=1) + "\n")
  return out


def load_variables(out_dir: str | pathlib.Path) -> dict[str, Any]:
  """Reads a checkpoint written by `save_variables` back as numpy arrays."""
  import orbax.checkpoint as ocp  # pylint: disable=g-import-not-at-top
  with ocp.StandardCheckpointer() as ckptr:
    tree = ckptr.restore(pathlib.Path(out_dir).absolute())
  return jax.tree.map(np.asarray, dict(tree))


def _report_text(report: Any) -> str:
  lines = [str(report)]
  for field in ("unused", "skipped", "new", "kept"):
    names = getattr(report, field, [])
    if names:
      lines.append(f"{field}:")
      lines.extend(f"  {n}" for n in names)
  return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
  prog = cli.prog_name(PROG)
  overrides, argv = cli.split_overrides(sys.argv[1:] if argv is None else list(argv))
  parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                                   epilog="--config.model.a.b=v overrides a field of the "
                                          "model config")
  parser.add_argument("--kind", required=True, choices=KINDS + (EXPORT_KIND,))
  parser.add_argument("--input", help=".safetensors/.npz/.pth/.ckpt weights (every kind but "
                                      "export)")
  parser.add_argument("--workdir", help="--kind export: the training run to export")
  parser.add_argument("--step", type=int, default=None,
                      help="--kind export: the checkpoint step (default: the latest)")
  parser.add_argument("--config", default=None, help="configs/*.py[:arg] with get_config()")
  parser.add_argument("--variant", default=None,
                      help=f"model variant without --config: {variants.VARIANTS} (default: "
                           "'mvsanywhere' for --kind mvsanywhere, 'release' for --kind "
                           "drivemvs_release, else 'full')")
  parser.add_argument("--targets", default="mono_encoder,combiner",
                      help="--kind dinov2: comma-separated targets")
  parser.add_argument("--keep_proj_out", action="store_true",
                      help="--kind video_depth_anything: keep VDA's proj_out (default: zeroed "
                           "as the release does, each temporal layer starting as the identity)")
  parser.add_argument("--seed", type=int, default=0, help="init seed of what is not converted")
  parser.add_argument("--out", required=True, help="new output directory")
  args = parser.parse_args(argv)
  if args.kind == EXPORT_KIND:
    if not args.workdir or args.input:
      parser.error("--kind export: give --workdir (a training run), not --input")
    out = export.export_run(args.workdir, args.out, args.step)
    licence = json.loads(export.read_metadata(out)["licence"])
    print(f"wrote {out} ({export.WEIGHTS_FILE}, {export.CONFIG_FILE}, {export.CARD_FILE}); "
          f"licence: {licence['name']}")
    return 0
  if not args.input or args.workdir or args.step is not None:
    parser.error(f"--kind {args.kind}: give --input (weights to convert); --workdir and --step "
                 "are for --kind export")
  if args.keep_proj_out and args.kind != "video_depth_anything":
    parser.error("--keep_proj_out: only for --kind video_depth_anything")
  variant = args.variant or DEFAULT_VARIANT.get(args.kind, "full")
  model_config = load_model_config(args.config, variant, overrides, prog)
  state_dict = common.load_state_dict(args.input)
  variables, report = convert_state_dict(args.kind, state_dict, model_config, seed=args.seed,
                                         dinov2_targets=args.targets.split(","),
                                         keep_proj_out=args.keep_proj_out)
  out = save_variables(args.out, variables, report,
                       export.conversion_record(args.kind, args.input, state_dict))
  print(report)
  print(f"wrote {out} (params + batch_stats); use it as config.init_from")
  return 0


def run() -> None:
  """The `drivemvs-convert` console script and `python -m drivemvs_jax.convert`."""
  try:
    sys.exit(main())
  except (FileNotFoundError, FileExistsError, KeyError, ValueError) as e:
    # The user's files or config (the messages name the file, key or tensor): one line, no
    # traceback, argparse's exit status.
    cli.usage_error(cli.prog_name(PROG), e.args[0] if isinstance(e, KeyError) and e.args else e)


if __name__ == "__main__":
  run()
