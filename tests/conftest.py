"""Test-session setup: CPU only, 8 host devices, strict markers.

XLA_FLAGS must be set before jax is first imported, so this runs at conftest import time.
"""
import os

os.environ["JAX_PLATFORMS"] = "cpu"
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
  os.environ["XLA_FLAGS"] = (_flags + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
# The suite is dominated by XLA compiles of small programs, and XLA's optimisation passes are
# most of a compile: without them the model tests compile in about half the CPU time
# (tests/models/test_drivemvs.py + tests/train/test_step.py: 282 s vs 522 s of CPU) and run
# the same checks at the same tolerances (fusion and simplification reorder float32 arithmetic
# within the parity tolerances). Set in the environment so that every subprocess a test starts
# (train.py, eval.py, the multi-process runs) compiles the same way. DRIVEMVS_TEST_OPTIMIZED=1
# runs the suite with XLA's default optimisations, as users run.
if os.environ.get("DRIVEMVS_TEST_OPTIMIZED") != "1":
  os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

# One persistent compilation cache per test session, shared by the in-process tests and every
# subprocess they start: a program compiled once (the same model at the same shapes in several
# test files, a train step in a resumed run) is loaded instead of compiled again. Removed at
# exit; DRIVEMVS_TEST_JAX_CACHE (or JAX_COMPILATION_CACHE_DIR) keeps one across local reruns.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
  import atexit  # pylint: disable=g-import-not-at-top
  import shutil  # pylint: disable=g-import-not-at-top
  import tempfile  # pylint: disable=g-import-not-at-top
  _cache = os.environ.get("DRIVEMVS_TEST_JAX_CACHE")
  if not _cache:
    _cache = tempfile.mkdtemp(prefix="drivemvs_tests_jax_cache_")
    atexit.register(shutil.rmtree, _cache, True)
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
# Only compiles that take a while are worth a cache entry (writing one costs time too).
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import pathlib  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", False)

DATA_DIR = pathlib.Path(__file__).parent / "data"


def _has_gpu() -> bool:
  # JAX_PLATFORMS=cpu hides GPUs from jax; look for the driver instead.
  return os.path.exists("/dev/nvidia0") and os.environ.get("DRIVEMVS_GPU_TESTS") == "1"


# The files that take longest (CI's --durations), longest first, then the heavy run's. CI runs
# the suite on 2 workers that take whole groups of tests (`-n 2 --dist loadgroup`; every file
# is a group of its own, so module fixtures are built once, except the files of
# _SHARED_GROUPS) in this order (`--no-loadscope-reorder`; xdist would otherwise hand out the
# groups with the most tests first): the long ones alternate between the workers and none
# starts last on its own.
_LONGEST_FIRST = (
    "tests/train/test_loop.py",
    "tests/test_accelerator_check.py",
    "tests/models/test_release_full_model.py",
    "tests/train/test_sharding.py",
    "tests/models/test_full_model.py",
    "tests/models/test_temporal_zero_init.py",
    "tests/tools/test_parity_bf16.py",
    "tests/eval/test_predict.py",
    "tests/eval/test_multi_device.py",
    "tests/eval/test_eval_switches.py",
    "tests/tools/test_mutations.py",
    "tests/models/test_prompt_refiner.py",
    "tests/models/test_combiner.py",
    "tests/models/test_prompt_encoder.py",
    "tests/test_losses.py",
    # The heavy run's (`-m heavy`; deselected by default).
    "tests/train/test_release_end_to_end.py",
    "tests/convert/test_convert_vda.py",
    "tests/eval/test_evaluate.py",
    "tests/test_bench_parts.py",
    "tests/models/test_drivemvs.py",
    "tests/models/test_drivemvs_prompt_refiner.py",
    "tests/models/test_release_zero_init.py",
)


# Files that run one worker's process together: they convert the same MVSAnywhere full-model
# vector file and run the same programs on it (the converted variables, the templates and the
# jitted forwards are cached in the process: `tools/parity.py`), which on two workers were
# traced twice and compiled (or loaded from the compilation cache) twice.
_SHARED_GROUPS = {
    "tests/models/test_full_model.py": "mvsanywhere_full_model",
    "tests/models/test_temporal_zero_init.py": "mvsanywhere_full_model",
    "tests/tools/test_parity_bf16.py": "mvsanywhere_full_model",
}


def _file_path(item) -> str:
  return item.nodeid.split("::", 1)[0]


def _file_rank(item) -> int:
  path = _file_path(item)
  return _LONGEST_FIRST.index(path) if path in _LONGEST_FIRST else len(_LONGEST_FIRST)


def pytest_collection_modifyitems(config, items):
  items.sort(key=_file_rank)  # stable: the order within a file is kept
  for item in items:  # read by `--dist loadgroup` (inert otherwise)
    path = _file_path(item)
    item.add_marker(pytest.mark.xdist_group(_SHARED_GROUPS.get(path, path)))
  if _has_gpu():
    return
  skip_gpu = pytest.mark.skip(reason="needs a GPU (set DRIVEMVS_GPU_TESTS=1 on a GPU host)")
  for item in items:
    if "gpu" in item.keywords:
      item.add_marker(skip_gpu)


@pytest.fixture(scope="session")
def data_dir() -> pathlib.Path:
  return DATA_DIR


@pytest.fixture(scope="session")
def gcs_bucket():
  """`gs://bucket` served by an in-memory GCS emulator on localhost (`gcp-storage-emulator`).

  Both clients of a gs:// workdir are pointed at it by their documented endpoint variables:
  epath -> fsspec's gcsfs (`STORAGE_EMULATOR_HOST`, anonymous) for our own files and Orbax's
  metadata, TensorStore's gcs driver (`TENSORSTORE_GCS_HTTP_URL`, a fixed test token) for
  Orbax's arrays. No network and no credentials (`NO_GCE_CHECK`: google-auth does not probe the
  GCE metadata server). Skipped when the emulator is not installed (it is in the [test] extra).
  """
  server_lib = pytest.importorskip("gcp_storage_emulator.server")
  from unittest import mock  # pylint: disable=g-import-not-at-top
  from etils.epath import backend as epath_backend  # pylint: disable=g-import-not-at-top
  import gcsfs  # pylint: disable=g-import-not-at-top

  def forget_clients():
    # epath and fsspec cache their GCS clients, which read the endpoint when built.
    epath_backend.fsspec_backend._get_filesystem.cache_clear()  # pylint: disable=protected-access
    gcsfs.GCSFileSystem.clear_instance_cache()

  server = server_lib.create_server("127.0.0.1", 0, in_memory=True, default_bucket="bucket")
  server.start()
  host, port = server._api._httpd.server_address  # pylint: disable=protected-access
  url = f"http://{host}:{port}"
  env = {"STORAGE_EMULATOR_HOST": url, "TENSORSTORE_GCS_HTTP_URL": url,
         "GOOGLE_AUTH_TOKEN_FOR_TESTING": "emulator", "NO_GCE_CHECK": "True",
         "EPATH_USE_TF": "false"}
  with mock.patch.dict(os.environ, env):
    forget_clients()
    try:
      yield "gs://bucket"
    finally:
      forget_clients()
      server.stop()
