"""The training loop's helpers without a model (train/loop.py, train/checkpoint.py): the
`train.*` settings it interprets, the step profiler, the TensorBoard writer, the data state a
checkpoint holds while the loop prefetches, and the SIGTERM watch (one process here, two
processes under jax.distributed in the slow test). Seconds each.
"""

import gzip
import json
import os
import pathlib
import signal
import struct
import subprocess
import sys
import textwrap

import grain
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import multihost
from drivemvs_jax import visualize
from drivemvs_jax.train import checkpoint, loop


def tensorboard_events(directory):
  """[(tag, step, kind, value)] of the TensorBoard event files under `directory`, read from
  the TFRecord framing (u64 length, u32 crc, record, u32 crc) with tensorboardX's protos.
  kind: 'scalar' (value: float), 'image' (value: (height, width, channels, PNG bytes)),
  'text' (str)."""
  from tensorboardX.proto import event_pb2  # pylint: disable=g-import-not-at-top
  out = []
  for path in sorted(pathlib.Path(directory).rglob("events.out.tfevents.*")):
    data = path.read_bytes()
    pos = 0
    while pos < len(data):
      (length,) = struct.unpack("<Q", data[pos:pos + 8])
      record = data[pos + 12:pos + 12 + length]
      pos += 12 + length + 4
      event = event_pb2.Event.FromString(record)
      for v in event.summary.value:
        if v.HasField("image"):
          out.append((v.tag, event.step, "image",
                      (v.image.height, v.image.width, v.image.colorspace,
                       v.image.encoded_image_string)))
        elif v.HasField("tensor") and v.tensor.string_val:
          out.append((v.tag, event.step, "text", v.tensor.string_val[0].decode()))
        else:
          out.append((v.tag, event.step, "scalar", v.simple_value))
  return out


# ------------------------------------------------------------------------------------------
# train.* settings
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value, expected", [
    ("auto", "auto"), ("AUTO", "auto"), (True, "on"), (False, "off"), ("true", "on"),
    ("True", "on"), ("false", "off"), ("off", "off"), ("1", "on"), ("0", "off")])
def test_tensorboard_setting(value, expected):
  assert loop.resolve_tensorboard(value) == expected


def test_tensorboard_setting_rejects_other_words():
  with pytest.raises(loop.TrainConfigError, match=r"config.train.tensorboard='sometimes': "
                     r"expected 'auto'"):
    loop.resolve_tensorboard("sometimes")


@pytest.mark.parametrize("value, log_every, backend, expected", [
    (0, 10, "cpu", 1), (0, 10, "gpu", 10), (0, 10, "tpu", 10), (0, 0, "gpu", 1),
    (3, 10, "cpu", 3), (3, 10, "gpu", 3)])
def test_check_finite_every(value, log_every, backend, expected):
  assert loop.resolve_check_finite_every(value, log_every, backend) == expected


@pytest.mark.parametrize("value", [-1, 1.5, "5", True])
def test_check_finite_every_rejects(value):
  with pytest.raises(loop.TrainConfigError, match="config.train.check_finite_every="):
    loop.resolve_check_finite_every(value, 10, "cpu")


@pytest.mark.parametrize("value, expected", [((0, 0), (0, 0)), ((5, 3), (5, 3)),
                                             ([1, 1], (1, 1)), ((7, 0), (7, 0))])
def test_profile_steps(value, expected):
  assert loop.resolve_profile_steps(value) == expected


@pytest.mark.parametrize("value", [(0, 2), (3, -1), (3,), (1, 2, 3), "5,3", 5, (1.5, 2)])
def test_profile_steps_rejects(value):
  with pytest.raises(loop.TrainConfigError, match=r"config.train.profile_steps=.*expected "
                     r"\(start, count\)"):
    loop.resolve_profile_steps(value)


def test_train_config_error_is_reported_as_a_user_error():
  """train.py prints a LayoutError as one line with exit status 2."""
  from drivemvs_jax.train import sharding  # pylint: disable=g-import-not-at-top
  assert issubclass(loop.TrainConfigError, sharding.LayoutError)


# ------------------------------------------------------------------------------------------
# Profiler
# ------------------------------------------------------------------------------------------


def _trace_events(log_dir):
  """Every event of the traces (`*.trace.json.gz`) under `log_dir`."""
  return [event for path in pathlib.Path(log_dir).rglob("*.trace.json.gz")
          for event in json.loads(gzip.decompress(path.read_bytes()))["traceEvents"]]


def _trace_steps(log_dir):
  """{step_num of every 'train' StepTraceAnnotation} of the traces under `log_dir`."""
  return {int(e["args"]["step_num"]) for e in _trace_events(log_dir)
          if e.get("name") == "train" and "step_num" in e.get("args", {})}


def test_profiler_traces_the_window_with_step_annotations(tmp_path):
  """Window (2, 2) over steps 1..5: one trace holding steps 2 and 3 (and no others)."""
  profiler = loop.StepProfiler(tmp_path / "profile", 2, 2)
  f = jax.jit(lambda x: jnp.sin(x) * 2.0)
  x = jnp.ones((8,))
  for step in range(1, 6):
    with profiler.step(step):
      x = f(x)
    profiler.step_done(step, x)
    assert profiler.tracing == (step == 2), step   # stopped after step 3, never restarted
  profiler.stop()
  xplanes = list((tmp_path / "profile").rglob("*.xplane.pb"))
  assert len(xplanes) == 1 and xplanes[0].stat().st_size > 0
  assert xplanes[0].parent.parent.name == "profile"   # profile/plugins/profile/<run>/
  assert _trace_steps(tmp_path / "profile") == {2, 3}
  assert profiler.traced == [2, 3]


def test_profiler_stop_writes_a_window_cut_short(tmp_path):
  """The run ends (last step, preemption) inside the window: `stop()` writes what it has."""
  profiler = loop.StepProfiler(tmp_path / "p", 1, 10)
  f = jax.jit(lambda x: x + 1.0)
  x = jnp.zeros(())
  for step in (1, 2):
    with profiler.step(step):
      x = f(x)
    profiler.step_done(step, x)
  assert profiler.tracing
  profiler.stop(x)
  assert not profiler.tracing and _trace_steps(tmp_path / "p") == {1, 2}


def _host_side_python_marker(x):
  return x + 1.0


@pytest.mark.parametrize("python_tracer", [False, True])
def test_profiler_records_python_calls_only_when_asked(tmp_path, python_tracer):
  """`train.profile_python`: the Python tracer's events (a function called inside the traced
  step) are in the trace only when it is on; the step annotations either way."""
  profiler = loop.StepProfiler(tmp_path / "p", 1, 1, python_tracer=python_tracer)
  with profiler.step(1):
    x = _host_side_python_marker(jnp.zeros(()))
  profiler.step_done(1, x)
  names = [e.get("name", "") for e in _trace_events(tmp_path / "p")]
  assert _trace_steps(tmp_path / "p") == {1}
  assert any("_host_side_python_marker" in n for n in names) == python_tracer


@pytest.mark.parametrize("start, count, active", [(1, 0, True), (1, 3, False)])
def test_profiler_off_writes_nothing(tmp_path, start, count, active):
  profiler = loop.StepProfiler(tmp_path / "p", start, count, active=active)
  for step in (1, 2, 3):
    with profiler.step(step):
      pass
    profiler.step_done(step)
  profiler.stop()
  assert not (tmp_path / "p").exists()


# ------------------------------------------------------------------------------------------
# TensorBoard
# ------------------------------------------------------------------------------------------


def test_tensorboard_writer_scalars_config_and_pictures(tmp_path):
  pytest.importorskip("tensorboardX")
  config = {"train": {"num_steps": 7, "tensorboard": "auto"}, "model": {"name": "test"}}
  writer = loop._MetricWriter(tmp_path, "auto", config)
  writer.write(1, {"loss": 0.5, "lr/matching": 2e-5, "lr/tcc": 1e-4, "lr/mono": 3e-6})
  writer.write(2, {"loss": 0.25, "lr/matching": 2e-6, "lr/tcc": 1e-4, "lr/mono": 3e-6})
  picture = np.zeros((20, 30, 3), np.uint8)
  picture[5:10, :, 0] = 255
  pngs = [visualize.write_rgb(tmp_path / "a.png", picture),
          visualize.write_rgb(tmp_path / "b.png", picture[:10])]
  writer.write(2, {"eval/abs_rel": 0.125})
  writer.images(2, pngs)
  writer.close()
  events = tensorboard_events(tmp_path / "tensorboard")
  scalars = {(tag, step): v for tag, step, kind, v in events if kind == "scalar"}
  assert scalars == {("train/loss", 1): 0.5, ("train/loss", 2): 0.25,
                     ("lr/matching", 1): pytest.approx(2e-5),
                     ("lr/matching", 2): pytest.approx(2e-6),
                     ("lr/tcc", 1): pytest.approx(1e-4), ("lr/tcc", 2): pytest.approx(1e-4),
                     ("lr/mono", 1): pytest.approx(3e-6), ("lr/mono", 2): pytest.approx(3e-6),
                     ("eval/abs_rel", 2): 0.125}
  images = sorted((tag, step, v) for tag, step, kind, v in events if kind == "image")
  assert [(tag, step, v[:3]) for tag, step, v in images] == [
      ("eval/picture_0", 2, (20, 30, 3)), ("eval/picture_1", 2, (10, 30, 3))]
  assert [v[3] for _, _, v in images] == [p.read_bytes() for p in pngs]
  texts = [v for tag, _, kind, v in events if kind == "text" and tag.startswith("config")]
  assert len(texts) == 1
  shown = json.loads("\n".join(line[4:] for line in texts[0].splitlines()))
  assert shown == config
  rows = [json.loads(l) for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in rows] == [1, 2, 2]


@pytest.mark.parametrize("mode, expected_log", [
    ("auto", "TensorBoard off: tensorboardX is not installed"),
    ("true", "config.train.tensorboard=true but tensorboardX is not installed "
             "(pip install 'drivemvs_jax[tensorboard]')")])
def test_tensorboard_writer_without_tensorboardx(tmp_path, monkeypatch, caplog, mode,
                                                 expected_log):
  monkeypatch.setitem(sys.modules, "tensorboardX", None)   # `import` raises ImportError
  caplog.set_level("INFO", logger="drivemvs_jax.train")
  writer = loop._MetricWriter(tmp_path, mode, {"a": 1})
  writer.write(3, {"loss": 1.0})
  writer.images(3, [visualize.write_rgb(tmp_path / "a.png", np.zeros((4, 4, 3), np.uint8))])
  writer.close()
  assert writer.tb is None and expected_log in caplog.text
  assert not (tmp_path / "tensorboard").exists()
  assert json.loads((tmp_path / "metrics.jsonl").read_text()) == {"step": 3, "loss": 1.0}


def test_tensorboard_off_writes_no_events(tmp_path):
  writer = loop._MetricWriter(tmp_path, "false", {"a": 1})
  writer.write(1, {"loss": 1.0})
  writer.close()
  assert writer.tb is None and not (tmp_path / "tensorboard").exists()


# ------------------------------------------------------------------------------------------
# The data state a checkpoint holds while the loop prefetches
# ------------------------------------------------------------------------------------------


def _grain_iterator():
  return iter(grain.MapDataset.range(40).shuffle(seed=3).batch(2).to_iter_dataset())


def test_iterator_state_saves_the_captured_position(tmp_path):
  """State captured after 3 batches, saved after 5: the checkpoint's file is the one Grain
  writes for an iterator at batch 3, and a fresh iterator restored from it yields batch 4."""
  reference = [next(it) for it in [_grain_iterator()] for _ in range(6)]
  live = _grain_iterator()
  for _ in range(3):
    next(live)
  captured = checkpoint.IteratorState(live)
  at_three = _grain_iterator()
  for _ in range(3):
    next(at_three)
  for _ in range(2):
    next(live)
  state = {"w": jnp.arange(3.0)}
  with checkpoint.Checkpointer(tmp_path / "snap", keep=None) as ckpt:
    ckpt.save(3, state, captured, force=True)
  with checkpoint.Checkpointer(tmp_path / "live", keep=None) as ckpt:
    ckpt.save(3, state, at_three, force=True)
  name = "process_0-of-1.json"
  assert ((tmp_path / "snap" / "3" / "data" / name).read_text()
          == (tmp_path / "live" / "3" / "data" / name).read_text())
  fresh = _grain_iterator()
  with checkpoint.Checkpointer(tmp_path / "snap", keep=None) as ckpt:
    one_device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    restored, _ = ckpt.restore(
        3, {"w": jax.ShapeDtypeStruct((3,), jnp.float32, sharding=one_device)}, fresh)
  np.testing.assert_array_equal(restored["w"], np.arange(3.0))
  np.testing.assert_array_equal(next(fresh), reference[3])
  np.testing.assert_array_equal(next(fresh), reference[4])


def test_iterator_state_keeps_bytes_states():
  class BytesIterator:
    def get_state(self):
      return b"\x01opaque"
  assert checkpoint.IteratorState(BytesIterator()).get_state() == b"\x01opaque"


# ------------------------------------------------------------------------------------------
# SIGTERM
# ------------------------------------------------------------------------------------------


class _NoService:
  def reached_preemption(self, step):
    raise AssertionError("one process without jax.distributed: the local flag decides")


def test_sigterm_sets_the_flag_and_the_previous_handler_comes_back():
  calls = []
  previous = signal.signal(signal.SIGTERM, lambda *a: calls.append(a))
  try:
    with loop._Preemption(_NoService()) as preemption:
      assert not preemption.jax_service
      assert not preemption.reached(1, sync=True)
      os.kill(os.getpid(), signal.SIGTERM)
      assert preemption.reached(2, sync=False) and preemption.reached(2, sync=True)
      assert not calls            # caught by the loop's handler, not passed on
    handler = signal.getsignal(signal.SIGTERM)
    os.kill(os.getpid(), signal.SIGTERM)
    assert len(calls) == 1, handler
  finally:
    signal.signal(signal.SIGTERM, previous)


_WORKER = textwrap.dedent("""
    import json, os, signal, sys, time
    import jax
    from drivemvs_jax.train import checkpoint, loop, sharding
    sharding.initialize_distributed()   # from the JAX_* variables, as the loop does
    ckpt = checkpoint.Checkpointer(sys.argv[1], keep=None)
    with loop._Preemption(ckpt) as preemption:
      stopped = None
      for step in range(1, 200):
        if jax.process_index() == 1 and step == 4:
          os.kill(os.getpid(), signal.SIGTERM)   # one process gets the notice
        time.sleep(0.05)
        if preemption.reached(step, sync=step % 3 == 0):
          stopped = step
          break
    ckpt.close()
    print("RESULT", json.dumps({"stopped": stopped, "service": preemption.jax_service}))
""")


def test_without_jax_service_processes_exchange_flags_at_sync_steps(monkeypatch):
  """Several processes without JAX's preemption service: the flags are all-gathered at sync
  steps only (here one process stands in; the gather is the real one)."""
  with loop._Preemption(_NoService()) as preemption:
    monkeypatch.setattr(preemption, "multi_process", True)
    os.kill(os.getpid(), signal.SIGTERM)
    assert not preemption.reached(5, sync=False)
    assert preemption.reached(6, sync=True)


@pytest.mark.slow
@pytest.mark.parametrize("service", ["1"])
def test_two_processes_stop_at_the_same_step(tmp_path, service):
  """SIGTERM to process 1 only: both processes stop after the same step and exit 0, through
  JAX's preemption sync manager (service on; "0" runs the all-gathered flags instead)."""
  port = multihost.free_port()
  procs = []
  for pid in range(2):
    env = multihost.worker_env(devices=1, process_id=pid, num_processes=2, port=port,
                               extra_env={"JAX_ENABLE_PREEMPTION_SERVICE": service})
    procs.append(subprocess.Popen([sys.executable, "-c", _WORKER, str(tmp_path / "ckpt")],
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True))
  results = []
  for p in procs:
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out[-3000:]
    results.append(json.loads(out.split("RESULT ", 1)[1].splitlines()[0]))
  assert [r["service"] for r in results] == [service == "1"] * 2, results
  stops = [r["stopped"] for r in results]
  assert stops[0] == stops[1] and stops[0] is not None and stops[0] >= 4, results
  if service == "0":
    assert stops[0] % 3 == 0, results      # only at sync steps


@pytest.mark.slow
def test_train_py_reports_a_bad_profile_window_in_one_line(tmp_path):
  """Before anything is built or written: exit status 2, one line naming the key."""
  root = pathlib.Path(__file__).resolve().parents[2]
  proc = subprocess.run([sys.executable, str(root / "train.py"), "--config",
                         str(root / "configs" / "tiny.py"), "--workdir", str(tmp_path / "w"),
                         "--config.train.profile_steps=(0, 3)"],
                        capture_output=True, text=True, cwd=root, timeout=300)
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert "Traceback" not in proc.stderr
  assert proc.stderr.strip().splitlines()[-1].startswith(
      "train.py: error: config.train.profile_steps=(0, 3): expected (start, count)")
  assert not (tmp_path / "w").exists()
