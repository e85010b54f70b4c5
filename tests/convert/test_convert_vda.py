"""`python -m drivemvs_jax.convert --kind video_depth_anything`: VDA's motion modules into the
temporal layers of either form, everything else at its fresh initialisation."""

import pathlib
import re

import jax
import numpy as np
import pytest
from safetensors.numpy import save_file

from drivemvs_jax.convert import __main__ as convert_cli
from drivemvs_jax.convert import common
from drivemvs_jax.models import variants

ROOT = pathlib.Path(__file__).resolve().parents[2]
RELEASE_VECTORS = str(ROOT / "configs/release.py") + ":size=vectors"
SEED = 3
# Other parts of a VDA checkpoint: skipped, and named in the report.
OTHER_VDA_KEYS = {"pretrained.cls_token": (1, 1, 40),
                  "head.scratch.output_conv1.weight": (16, 32, 3, 3)}


def _vda_state_dict(data_dir) -> dict[str, np.ndarray]:
  """The release vectors' motion modules (widths 32) under VDA's `head.motion_modules.`."""
  vf = common.load_vector_file(data_dir / "release_temporal_dpt_head_public.safetensors")
  sd = {f"head.{k}": v for k, v in vf.params.items() if k.startswith("motion_modules.")}
  assert len(sd) == 4 * 28  # per module: 26 weights and biases, 2 frame-position buffers
  for key, shape in OTHER_VDA_KEYS.items():
    sd[key] = np.ones(shape, np.float32)
  return sd


def _expected_temporal(sd: dict[str, np.ndarray], zero_proj_out: bool = True) -> dict:
  """Our `temporal_{i}` params from the source tensors, read off by hand (REFERENCE §15.2)."""
  out = {}
  for i in range(4):
    t = f"head.motion_modules.{i}.temporal_transformer."
    blk = f"{t}transformer_blocks.0."
    dense = lambda src, bias=True: dict(
        {"kernel": sd[f"{src}.weight"].T}, **({"bias": sd[f"{src}.bias"]} if bias else {}))
    norm = lambda src: {"scale": sd[f"{src}.weight"], "bias": sd[f"{src}.bias"]}
    layer = {"norm": norm(f"{t}norm"), "proj_in": dense(f"{t}proj_in"),
             "proj_out": dense(f"{t}proj_out"), "ff_norm": norm(f"{blk}ff_norm"),
             "ff": {"proj": dense(f"{blk}ff.net.0.proj"), "out": dense(f"{blk}ff.net.2")}}
    if zero_proj_out:
      layer["proj_out"] = jax.tree.map(np.zeros_like, layer["proj_out"])
    for m in range(2):
      att = f"{blk}attention_blocks.{m}."
      layer[f"attention_{m}"] = {
          "norm": norm(f"{blk}norms.{m}"), "to_out": dense(f"{att}to_out.0"),
          **{name: dense(f"{att}{name}", bias=False) for name in ("to_q", "to_k", "to_v")}}
    out[f"temporal_{i}"] = layer
  return out


@pytest.fixture(scope="module")
def vda_file(data_dir, tmp_path_factory):
  sd = _vda_state_dict(data_dir)
  path = tmp_path_factory.mktemp("vda") / "video_depth_anything_vectors.safetensors"
  save_file({k: np.ascontiguousarray(v) for k, v in sd.items()}, str(path))
  return path, sd


@pytest.fixture(scope="module")
def converted(vda_file, tmp_path_factory):
  path, sd = vda_file
  out = tmp_path_factory.mktemp("vda_out") / "converted"
  assert convert_cli.main(["--kind", "video_depth_anything", "--input", str(path), "--config",
                           RELEASE_VECTORS, "--seed", str(SEED), "--out", str(out)]) == 0
  return out, sd, convert_cli.load_variables(out)


@pytest.mark.slow
@pytest.mark.heavy
def test_temporal_layers_come_from_vda_and_the_rest_is_a_fresh_init(converted):
  out, sd, variables = converted
  got = common.flatten_tree(variables)
  want_temporal = common.flatten_tree(
      {"params": {"decoder": _expected_temporal(sd, zero_proj_out=True)}})
  for k, v in want_temporal.items():
    np.testing.assert_array_equal(got[k], v, err_msg="/".join(k))
  # Everything else: the model's initialisation with the same seed (the proj_out the
  # release zeroes is zero in a fresh TemporalLayer too, but that init is not what is read).
  cfg = convert_cli.load_model_config(RELEASE_VECTORS, None)
  fresh = common.flatten_tree(convert_cli.template_variables(cfg, SEED))
  assert set(got) == set(fresh)
  others = [k for k in fresh if k not in want_temporal]
  assert len(others) > 100 and any(k[1] == "mono_encoder" for k in others)
  for k in others:
    np.testing.assert_array_equal(got[k], np.asarray(fresh[k]), err_msg="/".join(k))
  # A leaf VDA fills is not what a fresh init holds (attention weights are random there).
  key = ("params", "decoder", "temporal_1", "attention_0", "to_q", "kernel")
  assert not np.array_equal(np.asarray(fresh[key]), got[key])

  report = (out / convert_cli.REPORT_FILE).read_text()
  assert "skipped:" in report and "kept:" in report
  for key in OTHER_VDA_KEYS:
    assert f"  {key}\n" in report  # named, one per line
  assert "  params/mono_encoder/" in report and "  params/decoder/temporal_" not in report
  assert "unused" not in report  # every motion-module tensor was consumed


def test_paper_form_keeps_its_motion_embedding(vda_file):
  """The paper form (motion embedding on) at widths the vectors fit: shapes only."""
  _, sd = vda_file
  cfg = variants.model_config("test")
  cfg.decoder.features = 32  # temporal widths: out_channels[2:] = (32, 32), features 32
  cfg.decoder.temporal_heads = convert_cli.VDA_HEADS
  assert cfg.form == "paper" and cfg.decoder.motion
  shapes = convert_cli.template_variables(cfg, real=())
  for keep in (False, True):
    variables, report = convert_cli.convert_vda(sd, convert_cli._zero_views(shapes),
                                                keep_proj_out=keep)
    want = _expected_temporal(sd, zero_proj_out=not keep)
    got = variables["params"]["decoder"]
    for i in range(4):
      layer = dict(got[f"temporal_{i}"])
      assert set(layer.pop("motion")) and set(layer) == set(want[f"temporal_{i}"])
      jax.tree.map(np.testing.assert_array_equal, layer, want[f"temporal_{i}"])
    assert report.new and all(re.fullmatch(r"params/decoder/temporal_\d/motion/.*", p)
                              for p in report.new)
    assert {p.split("/")[1] for p in report.kept} >= {"mono_encoder", "decoder", "combiner"}
    assert report.unused == [] and sorted(OTHER_VDA_KEYS) == report.skipped


def test_a_model_without_temporal_layers_is_refused(vda_file, tmp_path):
  path, _ = vda_file
  with pytest.raises(ValueError, match=re.escape("model.decoder.temporal=False")):
    convert_cli.main(["--kind", "video_depth_anything", "--input", str(path), "--config",
                      str(ROOT / "configs/mvsanywhere.py") + ":size=vectors",
                      "--out", str(tmp_path / "o")])
  assert not (tmp_path / "o").exists()


def test_widths_and_heads_that_do_not_fit_name_the_key(vda_file):
  _, sd = vda_file
  cfg = variants.model_config("test")  # temporal_2, temporal_3 on the features: 16 wide
  with pytest.raises(ValueError, match=re.escape("model.decoder.temporal_heads=4; expected 8")):
    convert_cli.convert_state_dict("video_depth_anything", sd, cfg)
  cfg.decoder.temporal_heads = convert_cli.VDA_HEADS
  key = "head.motion_modules.2.temporal_transformer.norm.weight"
  with pytest.raises(ValueError, match=re.escape(key) + r".*\(32,\).*\(16,\)"):
    convert_cli.convert_state_dict("video_depth_anything", sd, cfg)


def test_a_checkpoint_without_motion_modules_is_refused():
  with pytest.raises(ValueError, match=r"no 'head\.motion_modules\.\*' tensors"):
    convert_cli.convert_vda({"pretrained.cls_token": np.zeros((1, 1, 40), np.float32)},
                            {"params": {}})


def test_command_line_errors_are_one_line(vda_file, tmp_path):
  import subprocess  # pylint: disable=g-import-not-at-top
  import sys  # pylint: disable=g-import-not-at-top
  path, _ = vda_file
  proc = subprocess.run(
      [sys.executable, "-m", "drivemvs_jax.convert", "--kind", "video_depth_anything",
       "--input", str(path), "--config", str(ROOT / "configs/mvsanywhere.py") + ":size=vectors",
       "--out", str(tmp_path / "o")], capture_output=True, text=True, cwd=ROOT, timeout=300)
  assert proc.returncode == 2, proc.stderr[-2000:]
  assert "Traceback" not in proc.stderr
  lines = proc.stderr.strip().splitlines()
  assert lines[-1].startswith("python -m drivemvs_jax.convert: error: --kind "
                              "video_depth_anything: the model config has "
                              "model.decoder.temporal=False"), lines
  proc = subprocess.run(
      [sys.executable, "-m", "drivemvs_jax.convert", "--kind", "mvsanywhere", "--keep_proj_out",
       "--input", str(path), "--out", str(tmp_path / "o")], capture_output=True, text=True,
      cwd=ROOT, timeout=300)
  assert proc.returncode == 2 and "--keep_proj_out: only for --kind video_depth_anything" in (
      proc.stderr)
