"""Measurement helpers shared by the benchmarks: timing, XLA cost and memory analysis, peaks.

Timing is wall clock of `jax.block_until_ready` around the call, the median over repeats after
warm-up (the first call of a compiled function is slower). Compile time is measured separately
by `lower().compile()`. FLOPs and memory come from XLA's own analyses of the compiled program,
so they are the same numbers on any machine with the same backend.
"""

from __future__ import annotations

import statistics
import time
from typing import Any, Callable

import jax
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
  analysis = compiled.cost_analysis()
  if isinstance(analysis, (list, tuple)):
    analysis = analysis[0] if analysis else {}
  return float((analysis or {}).get("flops", 0.0))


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


def gb(x: float) -> float:
  return x / 1e9
