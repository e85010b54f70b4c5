"""Tests for drivemvs_jax.convert.common: loaders, layout conversions, KeyMapper report."""

import importlib.util
import pathlib
import sys
import types

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import save_file

from drivemvs_jax.convert import common


def _np_conv2d(x, w, b, stride, pad):
  """Reference correlation in float64: x [H,W,I], torch w (O,I,kh,kw) -> [H',W',O]."""
  x = np.pad(x.astype(np.float64), ((pad, pad), (pad, pad), (0, 0)))
  o, _, kh, kw = w.shape
  hh = (x.shape[0] - kh) // stride + 1
  ww = (x.shape[1] - kw) // stride + 1
  y = np.zeros((hh, ww, o))
  for i in range(hh):
    for j in range(ww):
      patch = x[i * stride:i * stride + kh, j * stride:j * stride + kw]  # kh,kw,I
      y[i, j] = np.einsum("hwc,ochw->o", patch, w.astype(np.float64))
  return y + b


def _np_conv_transpose2d(x, w, b, stride, pad):
  """Transposed conv by its definition (scatter-add), torch w (I,O,kh,kw)."""
  h, wd, _ = x.shape
  _, o, kh, kw = w.shape
  full = np.zeros(((h - 1) * stride + kh, (wd - 1) * stride + kw, o))
  for yy in range(h):
    for xx in range(wd):
      full[yy * stride:yy * stride + kh, xx * stride:xx * stride + kw] += np.einsum(
          "c,cohw->hwo", x[yy, xx].astype(np.float64), w.astype(np.float64))
  full = full[pad:full.shape[0] - pad, pad:full.shape[1] - pad]
  return full + b


def test_conv2d_kernel_matches_reference_correlation():
  rng = np.random.default_rng(0)
  x = rng.normal(size=(1, 9, 11, 3)).astype(np.float32)
  w = rng.normal(size=(5, 3, 3, 3)).astype(np.float32)
  b = rng.normal(size=(5,)).astype(np.float32)
  conv = nn.Conv(5, (3, 3), strides=2, padding=((1, 1), (1, 1)))
  y = conv.apply({"params": {"kernel": common.conv2d_kernel(w), "bias": b}}, x)
  np.testing.assert_allclose(np.asarray(y[0]), _np_conv2d(x[0], w, b, 2, 1), atol=1e-5)


def test_linear_kernel():
  rng = np.random.default_rng(1)
  w = rng.normal(size=(4, 6)).astype(np.float32)
  x = rng.normal(size=(2, 6)).astype(np.float32)
  y = nn.Dense(4).apply({"params": {"kernel": common.linear_kernel(w), "bias": np.zeros(4)}}, x)
  np.testing.assert_allclose(np.asarray(y), x @ w.T, atol=1e-5)


@pytest.mark.parametrize("kernel,stride,pad", [(4, 4, 0), (2, 2, 0), (4, 2, 1), (3, 1, 1)])
def test_conv_transpose2d_orientation(kernel, stride, pad):
  """Pins the kernel flip: both non-overlapping (k = s) and overlapping cases."""
  rng = np.random.default_rng(kernel * 10 + stride)
  x = rng.normal(size=(1, 3, 4, 3)).astype(np.float32)
  w = rng.normal(size=(3, 2, kernel, kernel)).astype(np.float32)  # (I, O, kh, kw)
  b = rng.normal(size=(2,)).astype(np.float32)
  p = common.conv_transpose_padding(kernel, pad)
  layer = nn.ConvTranspose(2, (kernel, kernel), strides=(stride, stride), padding=(p, p))
  y = layer.apply({"params": {"kernel": common.conv_transpose2d_kernel(w), "bias": b}}, x)
  ref = _np_conv_transpose2d(x[0], w, b, stride, pad)
  assert y.shape[1:3] == ref.shape[:2]
  np.testing.assert_allclose(np.asarray(y[0]), ref, atol=1e-5)


def test_layout_helpers_reject_wrong_rank():
  with pytest.raises(ValueError, match="Conv2d"):
    common.conv2d_kernel(np.zeros((3, 3)))
  with pytest.raises(ValueError, match="Linear"):
    common.linear_kernel(np.zeros((3, 3, 1)))


def test_load_state_dict_formats(tmp_path):
  sd = {"a.weight": np.arange(6, dtype=np.float32).reshape(2, 3),
        "a.bias": np.ones(2, np.float64)}
  save_file({k: v.astype(np.float32) for k, v in sd.items()}, str(tmp_path / "w.safetensors"))
  np.savez(tmp_path / "w.npz", **sd)
  for name in ("w.safetensors", "w.npz"):
    got = common.load_state_dict(tmp_path / name)
    assert set(got) == set(sd)
    assert got["a.bias"].dtype == np.float32  # floating types normalised to float32
    np.testing.assert_array_equal(got["a.weight"], sd["a.weight"])
  with pytest.raises(ValueError, match="unsupported weights format"):
    (tmp_path / "w.txt").write_text("x")
    common.load_state_dict(tmp_path / "w.txt")
  with pytest.raises(FileNotFoundError, match="nothere"):
    common.load_state_dict(tmp_path / "nothere.safetensors")


def test_corrupt_weights_files_are_named_with_what_was_expected(tmp_path):
  """A file that is not what its suffix says: the error names the file and the format, with
  the library's own reason ("header too large" alone names neither)."""
  save_file({"w": np.arange(64, dtype=np.float32)}, str(tmp_path / "good.safetensors"))
  data = (tmp_path / "good.safetensors").read_bytes()
  np.savez(tmp_path / "good.npz", w=np.arange(64, dtype=np.float32))
  np.save(tmp_path / "one.npy", np.zeros(3))
  cases = {
      "text.safetensors": (b"this is not a safetensors file", "header too large"),
      "truncated.safetensors": (data[: len(data) // 2], "SafetensorError"),
      "text.npz": (b"this is not a zip archive", "pickled"),
      "truncated.npz": ((tmp_path / "good.npz").read_bytes()[:40], "BadZipFile"),
      "array.npz": ((tmp_path / "one.npy").read_bytes(), "a single ndarray, not an archive"),
  }
  for name, (content, reason) in cases.items():
    path = tmp_path / name
    path.write_bytes(content)
    expected = "a safetensors file" if name.endswith(".safetensors") else "a numpy .npz archive"
    with pytest.raises(common.WeightsFileError) as info:
      common.load_state_dict(path)
    message = str(info.value)
    assert message.startswith(f"{path}: cannot read the weights ("), message
    assert reason in message and f"; expected {expected}" in message, message
    assert "\n" not in message and isinstance(info.value, ValueError)
    if name != "array.npz":  # (np.load succeeded there: no library exception)
      assert info.value.__cause__ is not None  # the library's exception stays chained
  # The good files still load.
  assert common.load_state_dict(tmp_path / "good.safetensors")["w"].shape == (64,)
  assert common.load_state_dict(tmp_path / "good.npz")["w"].shape == (64,)


@pytest.mark.parametrize("name", ["m.ckpt", "m.pth"])
def test_torch_files_without_torch_give_install_hint(tmp_path, monkeypatch, name):
  # As on a machine without torch, whether or not this one has it (None in sys.modules makes
  # `import torch` raise ImportError).
  monkeypatch.setitem(sys.modules, "torch", None)
  (tmp_path / name).write_bytes(b"\0")
  with pytest.raises(ImportError, match=r"pip install drivemvs_jax\[torch\]") as info:
    common.load_state_dict(tmp_path / name)
  assert str(tmp_path / name) in str(info.value)


def test_pth_tar_without_torch_names_its_format(tmp_path, monkeypatch):
  monkeypatch.setitem(sys.modules, "torch", None)  # as on a machine without torch
  (tmp_path / "resnet18_lpf4_finetune.pth.tar").write_bytes(b"\0")
  with pytest.raises(ImportError, match=r"\(\.pth\.tar\) needs PyTorch.*drivemvs_jax\[torch\]"):
    common.load_state_dict(tmp_path / "resnet18_lpf4_finetune.pth.tar")


def test_pth_tar_is_read_as_a_torch_checkpoint(tmp_path, monkeypatch):
  """`resnet18_lpf4_finetune.pth.tar` (the README's conversion input) goes to torch.load, and
  its `{"epoch", "arch", "state_dict"}` wrapper is unwrapped; a bare `.tar` stays rejected."""
  calls = []
  weights = {"conv1.weight": np.arange(12, dtype=np.float64).reshape(1, 3, 2, 2),
             "bn1.num_batches_tracked": np.zeros((), np.int64)}

  def fake_load(path, map_location=None, weights_only=None):
    calls.append((pathlib.Path(path).name, map_location, weights_only))
    return {"epoch": 90, "arch": "resnet18_lpf4", "state_dict": weights}

  monkeypatch.setitem(sys.modules, "torch", types.SimpleNamespace(load=fake_load))
  path = tmp_path / "resnet18_lpf4_finetune.PTH.TAR"
  path.write_bytes(b"\0")
  got = common.load_state_dict(path)
  assert calls == [("resnet18_lpf4_finetune.PTH.TAR", "cpu", True)]
  assert set(got) == set(weights) and got["conv1.weight"].dtype == np.float32
  np.testing.assert_array_equal(got["conv1.weight"], weights["conv1.weight"])
  (tmp_path / "archive.tar").write_bytes(b"\0")
  with pytest.raises(ValueError, match=r"archive\.tar: unsupported weights format '\.tar'.*"
                     r"'\.pth\.tar'"):
    common.load_state_dict(tmp_path / "archive.tar")


def test_unwrap_lightning_nesting():
  inner = {"w": np.zeros(2)}
  assert common._unwrap_checkpoint({"state_dict": inner, "epoch": 3}, "x") is inner
  with pytest.raises(ValueError, match="no tensors"):
    common._unwrap_checkpoint({"epoch": 3}, "x")


def test_load_vector_file(data_dir):
  params, inputs, outputs, inter, meta = common.load_vector_file(
      data_dir / "matching_encoder_public.safetensors")
  assert "net.0.weight" in params and "image" in inputs and "features" in outputs
  assert any(k.startswith("net.") for k in inter)
  assert meta["set"] == "matching_encoder"
  assert isinstance(meta["build"], dict) and len(meta["build"]["image_hw"]) == 2


class _Tiny(nn.Module):

  @nn.compact
  def __call__(self, x, train: bool = False):
    x = nn.Dense(3, name="fc")(x)
    return nn.BatchNorm(use_running_average=not train, name="bn")(x)


def test_key_mapper_report_and_errors():
  template = jax.eval_shape(_Tiny().init, jax.random.key(0), jnp.zeros((1, 4)))
  sd = {"fc.weight": np.ones((3, 4), np.float32), "fc.bias": np.zeros(3, np.float32),
        "bn.weight": np.ones(3, np.float32), "bn.bias": np.zeros(3, np.float32),
        "bn.running_mean": np.zeros(3, np.float32), "bn.running_var": np.ones(3, np.float32),
        "bn.num_batches_tracked": np.zeros((), np.int64), "extra.buffer": np.zeros(1)}
  m = common.KeyMapper(sd, template=template, source_name="tiny")
  m.linear("fc", "fc")
  m.batch_norm("bn", "bn")
  variables, report = m.finish()
  assert report.unused == ["extra.buffer"]
  assert "bn.num_batches_tracked" in report.skipped
  assert variables["batch_stats"]["bn"]["var"].shape == (3,)
  y = _Tiny().apply(variables, np.ones((1, 4), np.float32))
  np.testing.assert_allclose(np.asarray(y), 4.0 / np.sqrt(1 + 1e-5) * np.ones((1, 3)),
                             rtol=1e-6)

  # Missing target leaves raise by name.
  m2 = common.KeyMapper(sd, template=template)
  m2.linear("fc", "fc")
  with pytest.raises(KeyError, match="params/bn/scale"):
    m2.finish()
  # Shape mismatch names the source key and both shapes.
  m3 = common.KeyMapper({**sd, "fc.weight": np.ones((3, 5), np.float32)}, template=template)
  with pytest.raises(ValueError, match=r"fc\.weight.*\(5, 3\).*\(4, 3\)"):
    m3.linear("fc", "fc")
  # Missing source key names it.
  with pytest.raises(KeyError, match="nope.weight"):
    m3.linear("nope", "fc")
  with pytest.raises(KeyError, match="not used"):
    m4 = common.KeyMapper(sd, template=template)
    m4.linear("fc", "fc")
    m4.batch_norm("bn", "bn")
    m4.finish(strict_unused=True)
