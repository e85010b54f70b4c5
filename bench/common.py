"""Measurement helpers shared by the benchmarks: timing, XLA cost and memory analysis, peaks.

Timing is wall clock of `jax.block_until_ready` around the call, the median over repeats after
warm-up (the first call of a compiled function is slower). Compile time is measured separately
by `lower().compile()`. FLOPs and memory come from XLA's own analyses of the compiled program,
so they are the same numbers on any machine with the same backend. `matmul_flops` counts the
matrix products and convolutions of the traced program instead, loops times their trip count:
the model FLOPs that utilisation (achieved / matmul peak) is computed from.
"""

from __future__ import annotations

import math
import resource
import statistics
import time
from typing import Any, Callable

import jax
import jax.extend.core as jax_core
import jax.numpy as jnp


def compile_fn(fn: Callable, *args, **jit_kwargs) -> tuple[Any, float]:
  """AOT-compiles `fn` for `args` (arrays or ShapeDtypeStructs); returns (compiled, seconds)."""
  start = time.perf_counter()
  compiled = jax.jit(fn, **jit_kwargs).lower(*args).compile()
  return compiled, time.perf_counter() - start


def time_compiled(compiled, *args, warmup: int = 1, repeats: int = 5) -> dict[str, float]:
  """Median / min wall time in seconds of a compiled function over `repeats` runs."""
  for _ in range(warmup):
    jax.block_until_ready(compiled(*args))
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - start)
  return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats}


def flops(compiled) -> float:
  """FLOPs of one call from XLA's cost analysis (0 if the backend does not report them).

  XLA counts a while loop's body once, whatever its trip count: for programs with `lax.scan`
  / `lax.map` (scanned ViT blocks, plane or query chunks) this is a lower bound."""
  return _cost(compiled, "flops")


def bytes_accessed(compiled) -> float:
  """'bytes accessed' of one call from XLA's cost analysis (0 if not reported; a lower bound
  for programs with while loops, as `flops`)."""
  return _cost(compiled, "bytes accessed")


def _cost(compiled, key: str) -> float:
  analysis = compiled.cost_analysis()
  if isinstance(analysis, (list, tuple)):
    analysis = analysis[0] if analysis else {}
  return float((analysis or {}).get(key, 0.0))


def memory(compiled) -> dict[str, float]:
  """Compiled memory analysis in bytes: arguments, outputs, temporaries and their peak sum."""
  m = compiled.memory_analysis()
  if m is None:
    return {}
  out = {
      "argument_bytes": float(m.argument_size_in_bytes),
      "output_bytes": float(m.output_size_in_bytes),
      "temp_bytes": float(m.temp_size_in_bytes),
      "alias_bytes": float(getattr(m, "alias_size_in_bytes", 0)),
  }
  out["peak_bytes"] = (out["argument_bytes"] + out["output_bytes"] + out["temp_bytes"]
                       - out["alias_bytes"])
  return out


def matmul_peak(n: int = 2048, dtype=jnp.float32, repeats: int = 5) -> dict[str, float]:
  """Achieved FLOP/s of one jitted n x n matmul: the machine's practical matmul limit."""
  key = jax.random.key(0)
  a = jax.random.normal(key, (n, n), dtype)
  b = jax.random.normal(jax.random.fold_in(key, 1), (n, n), dtype)
  compiled, _ = compile_fn(lambda x, y: x @ y, a, b)
  t = time_compiled(compiled, a, b, warmup=2, repeats=repeats)
  return {"n": n, "dtype": jnp.dtype(dtype).name, "flops_per_s": 2.0 * n ** 3 / t["median_s"],
          **t}


def memory_bandwidth(nbytes: int = 256 * 2**20, repeats: int = 5) -> dict[str, float]:
  """Achieved bytes/s of a jitted streaming `x * a + b` on an f32 array of `nbytes`, far
  larger than any cache: each call reads the array once and writes it once (2 x nbytes), the
  machine's practical memory limit. The input is donated and the output fed back, so the
  write reuses the same buffer: a fresh output each call would time the first-touch page
  faults of new memory instead (on a CPU host ~15x slower than the stream itself)."""
  x = jnp.ones((nbytes // 4,), jnp.float32)
  a, b = jnp.float32(1.0), jnp.float32(0.0)
  step = jax.jit(lambda x, a, b: x * a + b, donate_argnums=0)
  for _ in range(2):
    x = jax.block_until_ready(step(x, a, b))
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    x = jax.block_until_ready(step(x, a, b))
    times.append(time.perf_counter() - start)
  median = statistics.median(times)
  return {"array_bytes": float(x.size * 4), "bytes_per_s": 2.0 * x.size * 4 / median,
          "median_s": median, "min_s": min(times), "repeats": repeats}


def gb(x: float) -> float:
  return x / 1e9


# ------------------------------------------------------------------------------------------
# Model FLOPs from the traced program (exact through loops, unlike XLA's cost analysis).
# ------------------------------------------------------------------------------------------


def _conv_flops(eqn) -> float:
  """2 x output elements x (input channels per group x kernel taps) of one convolution."""
  rhs = eqn.invars[1].aval.shape
  spec = eqn.params["dimension_numbers"].rhs_spec  # (out feature, in feature, spatial...)
  taps = math.prod(rhs[i] for i in spec[2:])
  return 2.0 * math.prod(eqn.outvars[0].aval.shape) * rhs[spec[1]] * taps


def matmul_flops(jaxpr) -> float:
  """FLOPs of every matrix product and convolution in a (closed) jaxpr: 2 x output elements x
  contracted size for `dot_general`, likewise for `conv_general_dilated`.

  Unlike XLA's cost analysis (`flops`), loop bodies count as often as they run: a `scan` (also
  `lax.map` and Flax's `nn.scan`) its `length` times; `cond` its most expensive branch;
  `jax.checkpoint` regions and nested jits once. A `while_loop` with a data-dependent trip
  count counts once (the model has none). Elementwise work is left out: this is the work a
  matmul peak bounds, so achieved / peak is a utilisation.
  """
  jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
  total = 0.0
  for eqn in jaxpr.eqns:
    name = eqn.primitive.name
    if name == "dot_general":
      (lhs_contract, _), _ = eqn.params["dimension_numbers"]
      lhs = eqn.invars[0].aval.shape
      total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * math.prod(
          lhs[i] for i in lhs_contract)
    elif name == "conv_general_dilated":
      total += _conv_flops(eqn)
    elif name == "cond":
      total += max(matmul_flops(b) for b in eqn.params["branches"])
    else:
      inner = sum(matmul_flops(j) for j in jax_core.jaxprs_in_params(eqn.params))
      total += inner * (eqn.params["length"] if name == "scan" else 1)
  return total


def compile_with_flops(fn: Callable, *args, **jit_kwargs) -> tuple[Any, float, float]:
  """AOT-compiles `fn` (or an already jitted function) for `args` from one trace: (compiled,
  compile seconds (trace + lower + compile), matmul FLOPs of the trace (`matmul_flops`))."""
  jitted = fn if hasattr(fn, "trace") else jax.jit(fn, **jit_kwargs)
  start = time.perf_counter()
  traced = jitted.trace(*args)
  compiled = traced.lower().compile()
  return compiled, time.perf_counter() - start, matmul_flops(traced.jaxpr)


# ------------------------------------------------------------------------------------------
# Memory: what a run used, and which accelerators a compiled peak fits.
# ------------------------------------------------------------------------------------------

# HBM per device, bytes (vendor figures). What a program may use is less: the runtime keeps
# some, and JAX on GPUs preallocates 75% of it by default (XLA_PYTHON_CLIENT_MEM_FRACTION).
ACCELERATOR_MEMORY = {
    "TPU v5e": 16 * 2**30,
    "TPU v4": 32 * 2**30,
    "A100-40GB": 40 * 2**30,
    "A100-80GB": 80 * 2**30,
    "H100-80GB": 80 * 2**30,
}
FIT_FRACTION = 0.9  # a compiled peak "fits" a device when it is at most this fraction of HBM


def fits(peak_bytes: float | None, fraction: float = FIT_FRACTION) -> list[str]:
  """The accelerators of `ACCELERATOR_MEMORY` whose HBM x `fraction` holds `peak_bytes`."""
  if peak_bytes is None:
    return []
  return [name for name, hbm in ACCELERATOR_MEMORY.items() if peak_bytes <= fraction * hbm]


def peak_memory(device=None) -> dict[str, Any]:
  """The most memory this process has held so far: the device allocator's `peak_bytes_in_use`
  on GPU / TPU; on CPU (no allocator statistics) the process's peak resident set instead.
  Returns {'bytes', 'source'}."""
  device = device or jax.local_devices()[0]
  stats = device.memory_stats() if hasattr(device, "memory_stats") else None
  if stats and "peak_bytes_in_use" in stats:
    return {"bytes": float(stats["peak_bytes_in_use"]),
            "source": f"{device.platform} peak_bytes_in_use"}
  # ru_maxrss is KiB on Linux.
  return {"bytes": 1024.0 * resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
          "source": "host peak RSS (no device allocator statistics)"}
