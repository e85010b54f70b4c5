"""Test-session setup: CPU only, 8 host devices, strict markers.

XLA_FLAGS must be set before jax is first imported, so this runs at conftest import time.
"""
import os

os.environ["JAX_PLATFORMS"] = "cpu"
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
  os.environ["XLA_FLAGS"] = (_flags + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import pathlib  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", False)

DATA_DIR = pathlib.Path(__file__).parent / "data"


def _has_gpu() -> bool:
  # JAX_PLATFORMS=cpu hides GPUs from jax; look for the driver instead.
  return os.path.exists("/dev/nvidia0") and os.environ.get("DRIVEMVS_GPU_TESTS") == "1"


def pytest_collection_modifyitems(config, items):
  if _has_gpu():
    return
  skip_gpu = pytest.mark.skip(reason="needs a GPU (set DRIVEMVS_GPU_TESTS=1 on a GPU host)")
  for item in items:
    if "gpu" in item.keywords:
      item.add_marker(skip_gpu)


@pytest.fixture(scope="session")
def data_dir() -> pathlib.Path:
  return DATA_DIR
