"""Local multi-process helpers: N processes x D CPU devices joined by jax.distributed.

`launch(worker_args, num_processes=2, devices_per_process=4)` starts this file as a script in
N subprocesses on 127.0.0.1 (a free port), each with `--xla_force_host_platform_device_count=D`
and `JAX_PLATFORMS=cpu`, waits, and raises with their logs if one fails.

Worker modes (the script's first argument):
  standin OUT STEPS      the stand-in model on a data=4 x fsdp=2 mesh over all global devices;
                         each process reads only its own shard of the stand-in data; process 0
                         writes the per-step losses to OUT (JSON).
  loop CONFIG WORKDIR    `train_and_evaluate` with the environment variables the loop's
                         `initialize_distributed` reads (JAX_COORDINATOR_ADDRESS, ...).
With `num_processes=1` the same workers run as one process (the reference run).
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys

HERE = pathlib.Path(__file__).resolve().parent
REPO = HERE.parents[1]


# Every YNN fusion type removed from XLA:CPU's default list (the flag's '-' form).
NO_YNN_FUSIONS = "-individual_dot,-individual_convolution,-dot,-eltwise,-reduce"


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def worker_env(*, devices: int, process_id: int = 0, num_processes: int = 1, port: int = 0,
               extra_env: dict[str, str] | None = None) -> dict[str, str]:
  """The environment of one worker process."""
  env = dict(os.environ)
  env.update(extra_env or {})
  env["JAX_PLATFORMS"] = "cpu"
  # Without XLA:CPU's YNNPACK fusions: loading a cached executable rebuilds each YNN fusion
  # thunk with a lookup over all the program's instructions, which made loading the loop
  # tests' cached train step take 22 s (10 s without them; measured with perf, 2026-12-21).
  # These processes load far more than they compile (every later run of a test loads run A's
  # programs); in-process tests keep XLA's defaults (there the flag made compiles slower).
  env["XLA_FLAGS"] = (f"--xla_force_host_platform_device_count={devices} "
                      f"--xla_cpu_experimental_ynn_fusion_type={NO_YNN_FUSIONS}")
  env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO), env.get("PYTHONPATH", "")])
  for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
    env.pop(k, None)
  if num_processes > 1:
    env.update(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
               JAX_NUM_PROCESSES=str(num_processes), JAX_PROCESS_ID=str(process_id))
  return env


def popen(worker_args: list[str], env: dict[str, str]) -> subprocess.Popen:
  return subprocess.Popen([sys.executable, str(HERE / "multihost.py"), *worker_args], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def launch(worker_args: list[str], *, num_processes: int = 2, devices_per_process: int = 4,
           timeout: float = 1200, extra_env: dict[str, str] | None = None) -> list[str]:
  """Runs the worker in `num_processes` processes; returns their combined logs."""
  port = free_port()
  procs = []
  for pid in range(num_processes):
    env = worker_env(devices=devices_per_process, process_id=pid, num_processes=num_processes,
                     port=port, extra_env=extra_env)
    procs.append(popen(worker_args, env))
  logs, failed, timed_out = [], [], None
  for pid, p in enumerate(procs):
    try:
      out, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
      for q in procs:
        q.kill()
      out, _ = p.communicate()
      timed_out = pid          # the others are dead now: their communicate() returns
    logs.append(out)
    # After a timeout every process is killed: their exit codes say nothing more.
    if p.returncode != 0 and timed_out is None:
      failed.append(pid)
  if failed or timed_out is not None:
    # A timeout is named as such: on a loaded machine a healthy run can outlast it, and its log
    # then ends mid-run without an error.
    why = [f"non-zero exit in processes {failed}"] if failed else []
    if timed_out is not None:
      why.append(f"process {timed_out} outlasted the {timeout:g} s timeout, all were killed")
    raise RuntimeError(f"multi-process run failed ({'; '.join(why)}):\n"
                       + "\n----\n".join(l[-4000:] for l in logs))
  return logs


def _standin_worker(out: str, steps: int):
  import jax  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.train import sharding  # pylint: disable=g-import-not-at-top
  import train_standin  # pylint: disable=g-import-not-at-top
  pi, pc = sharding.initialize_distributed()
  mesh = sharding.make_mesh({"data": 4, "fsdp": 2, "tensor": 1})
  st, _, _, it, history = train_standin.run(mesh, steps, process_index=pi, process_count=pc)
  spec = str(st.params["combiner"]["fc1"]["kernel"].sharding.spec)
  pathlib.Path(f"{out}.p{pi}").write_text(json.dumps([m["indices"] for m in history]))
  if pi == 0:
    pathlib.Path(out).write_text(json.dumps({
        "losses": [m["loss"] for m in history], "l2_grads": [m["l2_grads"] for m in history],
        "process_count": pc, "devices": jax.device_count(),
        "local_devices": jax.local_device_count(), "kernel_spec": spec}))


def _loop_worker(config_path: str, workdir: str, overrides_json: str):
  import logging  # pylint: disable=g-import-not-at-top
  import importlib.util  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.train import loop  # pylint: disable=g-import-not-at-top
  logging.basicConfig(level=logging.WARNING)
  logging.getLogger("drivemvs_jax").setLevel(logging.INFO)
  spec = importlib.util.spec_from_file_location("loop_test_config", config_path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  config = module.get_config(json.loads(overrides_json))
  loop.train_and_evaluate(config, workdir)


if __name__ == "__main__":
  mode = sys.argv[1]
  if mode == "standin":
    _standin_worker(sys.argv[2], int(sys.argv[3]))
  elif mode == "loop":
    _loop_worker(sys.argv[2], sys.argv[3], sys.argv[4] if len(sys.argv) > 4 else "{}")
  else:
    raise SystemExit(f"unknown worker mode {mode!r}")
