"""config.distributed (auto | on | off) and the start-of-run layout checks (train/sharding.py).

JAX's cluster detection is never re-implemented here: the fallback test runs the real
`jax.distributed.initialize()` in a cluster-free environment, the SLURM test mocks only
`jax.distributed.initialize` itself and asks JAX's own detector what it makes of the
simulated environment. The 2-process localhost run over the explicit JAX_* variables is
tests/train/test_sharding.py::test_two_processes_match_one_process (slow).
"""

import logging

import jax
import pytest
from jax._src import clusters
from jax._src import xla_bridge

import loop_test_config
from drivemvs_jax.train import loop
from drivemvs_jax.train import sharding

# Everything a launcher or JAX's detectors read (jax/_src/clusters/*.py, jax 0.10.2).
CLUSTER_VARS = (
    "JAX_COORDINATOR_ADDRESS", "JAX_COORDINATOR_PORT", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID",
    "JAX_LOCAL_DEVICE_IDS", "SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS",
    "SLURM_PROCID", "SLURM_LOCALID", "SLURM_STEP_NUM_NODES", "OMPI_MCA_orte_hnp_uri",
    "OMPI_COMM_WORLD_SIZE", "OMPI_COMM_WORLD_RANK", "OMPI_COMM_WORLD_LOCAL_RANK",
    "TPU_WORKER_HOSTNAMES", "TPU_PROCESS_ADDRESSES", "TPU_WORKER_ID",
    "MEGASCALE_COORDINATOR_ADDRESS", "KUBERNETES_SERVICE_HOST")
SLURM_ENV = {"SLURM_JOB_ID": "12345", "SLURM_STEP_NODELIST": "gpu[003-004]",
             "SLURM_NTASKS": "2", "SLURM_PROCID": "1", "SLURM_LOCALID": "1",
             "SLURM_STEP_NUM_NODES": "2", "JAX_COORDINATOR_PORT": "4321"}


@pytest.fixture
def no_cluster(monkeypatch):
  """A cluster-free environment in a process whose backends JAX believes not yet created (the
  test session created them; the calls below never reach a backend)."""
  for k in CLUSTER_VARS:
    monkeypatch.delenv(k, raising=False)
  monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
  assert not jax.distributed.is_initialized()
  return monkeypatch


@pytest.fixture
def recorded(no_cluster):
  """jax.distributed.initialize replaced by a recorder: the list of its kwargs per call."""
  calls = []
  no_cluster.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
  return calls


def test_auto_falls_back_to_one_process_on_jax_not_a_cluster(no_cluster, caplog):
  """The real jax.distributed.initialize() without a cluster: JAX's own outcome (a ValueError
  before anything is set up) is the one and only single-process fallback."""
  with pytest.raises(ValueError, match=sharding._JAX_NOT_A_CLUSTER):
    jax.distributed.initialize(initialization_timeout=5)    # what `auto` builds on
  with caplog.at_level(logging.INFO, logger="drivemvs_jax.train.sharding"):
    assert sharding.initialize_distributed("auto", 5) == (0, 1)
  assert "found no cluster: one process" in caplog.text
  assert not jax.distributed.is_initialized()
  with pytest.raises(sharding.LayoutError, match=r"^--config.distributed='on': jax.distributed"
                     r".initialize found no cluster"):
    sharding.initialize_distributed("on", 5)


def test_auto_propagates_other_jax_errors(no_cluster):
  """Only "not a cluster" falls back: a half-set environment is an error naming the variables."""
  no_cluster.setenv("JAX_COORDINATOR_ADDRESS", "10.0.0.1:1234")
  with pytest.raises(sharding.LayoutError, match="Number of processes must be defined.*"
                     "JAX_NUM_PROCESSES"):
    sharding.initialize_distributed("auto", 5)
  assert not jax.distributed.is_initialized()


def test_simulated_slurm_reaches_initialize_for_jax_to_detect(recorded, no_cluster):
  for k, v in SLURM_ENV.items():
    no_cluster.setenv(k, v)
  # The simulated environment is one JAX's own detector recognises as a 2-task SLURM step...
  assert clusters.ClusterEnv.auto_detect_unset_distributed_params(
      None, None, None, None, None, 42) == ("gpu003:4321", 2, 1, [1])
  # ...so `auto` and `on` hand it over untouched: no argument that would take detection away
  # from JAX, and the configured timeout.
  assert sharding.initialize_distributed("auto", 42) == (0, 1)   # (the mock joins nothing)
  assert sharding.initialize_distributed("on", 7) == (0, 1)
  assert recorded == [{"initialization_timeout": 42}, {"initialization_timeout": 7}]


def test_explicit_variables_are_passed_through(recorded, no_cluster):
  no_cluster.setenv("JAX_NUM_PROCESSES", "2")
  no_cluster.setenv("JAX_PROCESS_ID", "1")
  with pytest.raises(sharding.LayoutError, match="needs JAX_COORDINATOR_ADDRESS"):
    sharding.initialize_distributed("auto")
  no_cluster.setenv("JAX_COORDINATOR_ADDRESS", "127.0.0.1:1234")
  no_cluster.setenv("JAX_LOCAL_DEVICE_IDS", "2,3")
  sharding.initialize_distributed("auto", 60)
  assert recorded == [dict(coordinator_address="127.0.0.1:1234", num_processes=2, process_id=1,
                           local_device_ids=[2, 3], initialization_timeout=60)]


def test_off_never_initializes_and_late_backends(recorded, no_cluster):
  for k, v in SLURM_ENV.items():
    no_cluster.setenv(k, v)
  assert sharding.initialize_distributed("off") == (0, 1)
  assert recorded == []
  # Backends created before the loop: `auto` stays one process, `on` cannot keep its promise.
  no_cluster.setattr(xla_bridge, "backends_are_initialized", lambda: True)
  assert sharding.initialize_distributed("auto") == (0, 1)
  with pytest.raises(sharding.LayoutError, match="backends were already initialised"):
    sharding.initialize_distributed("on")
  assert recorded == []


def test_mode_and_timeout_are_checked(recorded):
  with pytest.raises(sharding.LayoutError, match=r"^--config.distributed='yes': expected one "
                     r"of 'auto', 'on', 'off'$"):
    sharding.initialize_distributed("yes")
  for bad in (0, -5, 2.5, "300", True):
    with pytest.raises(sharding.LayoutError, match="--config.distributed_timeout_s"):
      sharding.initialize_distributed("auto", bad)
  assert recorded == []


def test_describe_layout_names_processes_and_devices():
  line = sharding.describe_layout()
  assert line.startswith("process 0 of 1 on ")
  assert "8 local / 8 global cpu devices" in line and "local device ids [0, 1, 2" in line


def test_check_layout_mesh_batch_and_processes():
  mesh = {"data": -1, "fsdp": 2, "tensor": 1}
  assert sharding.check_layout(mesh, 8, num_devices=8, process_count=2) == (4, 2, 1)
  with pytest.raises(sharding.LayoutError, match=r"^--config.mesh \{'data': 3, 'fsdp': 1, "
                     r"'tensor': 1\}: product 3 != 8 devices"):
    sharding.check_layout({"data": 3, "fsdp": 1, "tensor": 1}, 6, num_devices=8,
                          process_count=1)
  with pytest.raises(sharding.LayoutError, match=r"^--config.train.batch_size=6 does not divide "
                     r"over the mesh's batch axes data x fsdp = 4 x 2 = 8; use a multiple of 8 "
                     r"\(e.g. 8\)"):
    sharding.check_layout(mesh, 6, num_devices=8, process_count=1)
  for bad in (0, -8, 8.0, True):
    with pytest.raises(sharding.LayoutError, match="--config.train.batch_size.*positive int"):
      sharding.check_layout(mesh, bad, num_devices=8, process_count=1)
  # 4 processes x 2 devices with tensor = 4: two processes would have to read the same clips.
  with pytest.raises(sharding.LayoutError, match=r"^--config.mesh.data x --config.mesh.fsdp = "
                     r"2 x 1 = 2 is no multiple of the 4 processes"):
    sharding.check_layout({"data": 2, "fsdp": 1, "tensor": 4}, 8, num_devices=8,
                          process_count=4)


@pytest.mark.parametrize("overrides,match", [
    ({"mesh.data": 3}, r"^--config.mesh .*product 3 != 8 devices"),
    ({"mesh.data": -1, "train.batch_size": 6}, r"^--config.train.batch_size=6 does not divide"),
])
def test_loop_checks_layout_before_data_and_model(overrides, match, tmp_path, monkeypatch):
  """The loop's layout errors come before the data pipeline, the model and config.json."""
  def built(*args, **kwargs):
    raise AssertionError("built before the layout check")
  monkeypatch.setattr(loop.data_lib, "make_iterator", built)
  monkeypatch.setattr(loop.builder, "build_training", built)
  config = loop_test_config.get_config({"distributed": "off", **overrides})
  with pytest.raises(sharding.LayoutError, match=match):
    loop.train_and_evaluate(config, tmp_path / "w")
  assert not (tmp_path / "w" / "config.json").exists()
