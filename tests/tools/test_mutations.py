"""The parity tolerances have meaning: each one-line numerical slip of a port is caught.

Each mutant changes one numerical detail of the Flax models without editing them
(`monkeypatch` on a module attribute the model reads when it is traced) and runs the parity
tool's own comparison (`parity.dinov2_checks` / `parity.dpt_head_checks`, `parity.TOL`) on
the smallest vector set that exercises the detail. Unmutated, every row passes; mutated, at
least one row must fail, while the rows computed before the slip still pass.

Mutants, with the max |error| each gives on the public files (XLA:CPU, float32; the correct
port's own is 3.6e-6 on dinov2 and 4.8e-6 on dpt_head, `parity.TOL` there 4e-5 and 5e-5) and
how many rows fail at `parity.TOL` and at the vectors README §7 tolerances used before
(dinov2 5e-4 + 1e-4 |ref|, dpt_head 2e-4 + 1e-4 |ref|):
* DINOv2 LayerNorm eps 1e-5 instead of 1e-6: 6.3e-5, 10 of 28 rows fail (before: none);
* tanh GELU instead of the exact (erf) one: 1.6e-3, 24 of 28 (before: 16);
* LayerScale gammas rounded to float16 (a half-precision residual scale): 2.1e-3, 24 of 28
  (before: 18);
* DPT bilinear resizes with align_corners=False instead of True: 5.5, 16 of 28 (before: 16).

The mutated compilations must not leak into other tests: the tool's cached jitted forwards
are dropped before and after every case.
"""
import functools
import pathlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.models import layers
from drivemvs_jax.models import vit
from drivemvs_jax.tools import parity

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"


def _ln_eps(monkeypatch):
  monkeypatch.setattr(vit, "LN_EPS", 1e-5)


def _tanh_gelu(monkeypatch):
  # vit.Mlp calls `nn.gelu(x, approximate=False)` through flax.linen.
  monkeypatch.setattr(vit.nn, "gelu", lambda x, approximate=False: jax.nn.gelu(
      x, approximate=True))


class _HalfPrecisionLayerScale(vit.LayerScale):
  """LayerScale whose gamma is rounded to float16 before it scales the residual branch."""

  @nn.compact
  def __call__(self, x):
    init = lambda key, shape, dtype: jnp.full(shape, self.init_value, dtype)
    gamma = self.param("gamma", init, (self.dim,), self.param_dtype)
    return x * gamma.astype(jnp.float16).astype(x.dtype)


def _half_layer_scale(monkeypatch):
  # vit.Block looks `LayerScale` up in its module when it is traced.
  monkeypatch.setattr(vit, "LayerScale", _HalfPrecisionLayerScale)


def _resize_without_align_corners(monkeypatch):
  # The DPT fusion blocks and output heads resize through this one function.
  monkeypatch.setattr(layers, "resize_bilinear_align_corners", layers.resize_bilinear_to_size)


# (mutant, vector set, checker, rows that must pass even mutated: upstream of the slip)
MUTANTS = {
    "layernorm_eps_1e-5": (_ln_eps, "dinov2", parity.dinov2_checks,
                           ("resized_image", "pos_embed_interpolated", "patch_embed",
                            "block_input_0")),
    "tanh_gelu": (_tanh_gelu, "dinov2", parity.dinov2_checks,
                  ("resized_image", "pos_embed_interpolated", "patch_embed", "block_input_0")),
    "float16_layer_scale": (_half_layer_scale, "dinov2", parity.dinov2_checks,
                            ("resized_image", "pos_embed_interpolated", "patch_embed",
                             "block_input_0")),
    "dpt_align_corners_false": (_resize_without_align_corners, "dpt_head",
                                parity.dpt_head_checks,
                                ("projected_0", "layer_1", "layer_1_rn", "layer_4_rn")),
}


def _clear_parity_caches():
  for fn in (parity._mono_fn, parity._dpt_fn):  # pylint: disable=protected-access
    fn.cache_clear()


@pytest.fixture
def fresh_compilations():
  _clear_parity_caches()
  yield
  _clear_parity_caches()


@functools.lru_cache(maxsize=None)
def _vector_file(name: str) -> common.VectorFile:
  return common.load_vector_file(DATA / f"{name}_public.safetensors")


@pytest.mark.parametrize("name", ["dinov2", "dpt_head"])
def test_unmutated_port_passes(name, fresh_compilations):
  del fresh_compilations
  checker = {"dinov2": parity.dinov2_checks, "dpt_head": parity.dpt_head_checks}[name]
  parity.assert_checks(f"{name} (unmutated)", checker(_vector_file(name)))


@pytest.mark.parametrize("mutant", sorted(MUTANTS))
def test_mutant_is_caught(mutant, monkeypatch, fresh_compilations):
  del fresh_compilations
  mutate, name, checker, upstream = MUTANTS[mutant]
  mutate(monkeypatch)
  checks = checker(_vector_file(name))
  failed = [c.name for c in checks if not c.passed]
  table = parity.format_table(f"{mutant} on {name}_public", checks)
  assert failed, f"the mutant '{mutant}' passes every parity check:\n{table}"
  # The slip enters where it should: the rows computed before it still pass.
  rows = {c.name: c for c in checks}
  assert all(rows[r].passed for r in upstream), table
