"""Scanned transformer blocks (`scan_blocks=True`): runs, the two param layouts, equivalence.

The vector parity of the scanned ViT / CV ViT / combiner runs in test_vit.py,
test_cv_encoder.py and test_combiner.py (parametrized); here: `block_runs`, exact stack /
unstack round trips (arrays, shapes, logical-axis boxes), that the stacked layout is exactly the
tree `nn.scan` initialises (names, shapes, logical axes), the converters' scanned templates,
`to_scanned_layout` on a whole DriveMVS tree, that a small combiner with trained (non-zero)
branches gives the same outputs scanned and unrolled, and that gradients through the scan are the
unrolled ones.
"""

import functools
import pathlib

import flax.linen as nn
import jax
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.models import combiner as tcc
from drivemvs_jax.models import cv_encoder
from drivemvs_jax.models import vit

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
IS_BOX = lambda x: isinstance(x, nn.LogicallyPartitioned)


def _flat(tree):
  return {jax.tree_util.keystr(p): leaf for p, leaf in
          jax.tree_util.tree_flatten_with_path(tree, is_leaf=IS_BOX)[0]}


def test_block_runs():
  assert vit.block_runs(12, (2, 5, 8, 11)) == ((0, 2), (2, 5), (5, 8), (8, 11), (11, 12))
  assert vit.block_runs(6, (2, 3, 4, 5)) == ((0, 2), (2, 3), (3, 4), (4, 5), (5, 6))
  assert vit.block_runs(2, (0, 1)) == ((0, 1), (1, 2))
  assert vit.block_runs(12) == ((0, 12),)
  assert vit.scanned_run_name(2, 5) == "blocks_scan_2_4"
  with pytest.raises(ValueError, match="outside"):
    vit.block_runs(4, (2, 4))


@pytest.fixture(scope="module")
def dino_params():
  """The converted DINOv2 vector weights (numpy, per-block layout)."""
  vf = common.load_vector_file(DATA / "dinov2_public.safetensors")
  params, _ = vit_dpt.convert_dinov2(vf.params)
  return params


def test_stack_unstack_round_trip_is_exact(dino_params):
  depth = len([k for k in dino_params if k.startswith("blocks_")])
  runs = vit.block_runs(depth, (2, 5))
  stacked = vit.stack_scanned_blocks(dino_params, runs)
  assert sorted(k for k in stacked if k.startswith("blocks")) == sorted(
      vit.scanned_run_name(a, b) for a, b in runs)
  assert vit.scanned_runs(stacked) == runs
  # Leaf j of a run is block start + j.
  got = stacked["blocks_scan_2_4"]["mlp"]["fc1"]["kernel"]
  np.testing.assert_array_equal(got, np.stack([dino_params[f"blocks_{i}"]["mlp"]["fc1"]["kernel"]
                                               for i in (2, 3, 4)]))
  back = vit.unstack_scanned_blocks(stacked)
  want, have = _flat(dino_params), _flat(back)
  assert set(have) == set(want)
  for k in want:
    assert have[k].dtype == want[k].dtype
    np.testing.assert_array_equal(have[k], want[k], err_msg=k)
  # Whole-tree helpers: nested under other modules, in either direction.
  tree = {"params": {"a": {"vit": dino_params}}}
  layout = {("params", "a", "vit"): runs}
  nested = vit_dpt.apply_block_layout(tree, layout)
  assert vit_dpt.block_layout(nested) == layout
  again = vit_dpt.from_scanned_layout(nested)
  assert vit_dpt.block_layout(again) == {}
  assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(tree)))


def test_stack_errors_name_the_blocks(dino_params):
  with pytest.raises(KeyError, match="blocks_12"):
    vit.stack_scanned_blocks(dino_params, [(0, 13)])
  with pytest.raises(ValueError, match="in no run"):
    vit.stack_scanned_blocks(dino_params, [(0, 3)])
  bad = dict(dino_params, blocks_1=jax.tree.map(lambda a: a[..., :1], dino_params["blocks_1"]))
  with pytest.raises(ValueError, match="differ in shape"):
    vit.stack_scanned_blocks(bad, [(0, 2)])
  with pytest.raises(ValueError, match="run length"):
    vit.unstack_scanned_blocks({"blocks_scan_0_2": {"w": np.zeros((2, 4))}})


CV_KW = dict(embed_dim=16, depth=5, num_heads=2, fuse_blocks=(1, 3), output_blocks=(1, 3, 4))
GRID = (2, 3)


def _cv_inputs(seed=0, c_mono=8):
  rng = np.random.default_rng(seed)
  normal = lambda *s: rng.normal(size=s).astype(np.float32)
  tokens = normal(2, GRID[0] * GRID[1], CV_KW["embed_dim"])
  mono = [(normal(2, GRID[0] * GRID[1], c_mono), normal(2, c_mono)) for _ in CV_KW["fuse_blocks"]]
  return tokens, mono


def test_stacked_layout_is_what_nn_scan_initialises():
  """Names, shapes and logical axes ("layers" first) of the scanned init = stacked unrolled."""
  tokens, mono = _cv_inputs()
  init = lambda scan: jax.eval_shape(
      lambda k: cv_encoder.CostVolumeViT(**CV_KW, scan_blocks=scan).init(k, tokens, GRID, mono),
      jax.random.key(0))["params"]
  unrolled, scanned = init(False), init(True)
  assert vit_dpt.block_layout(scanned) == {(): ((0, 1), (1, 3), (3, 5))}
  stacked = vit.stack_scanned_blocks(unrolled, vit.block_runs(5, CV_KW["fuse_blocks"]))
  a, b = _flat(stacked), _flat(scanned)
  assert set(a) == set(b)
  for k in a:
    assert a[k].names == b[k].names, k
    assert a[k].value.shape == b[k].value.shape and a[k].value.dtype == b[k].value.dtype, k
  assert b["['blocks_scan_1_2']['attn']['qkv']['kernel']"].names == ("layers", "embed", "qkv")
  back = _flat(vit.unstack_scanned_blocks(scanned))
  assert {k: (v.names, v.value.shape) for k, v in back.items()} == {
      k: (v.names, v.value.shape) for k, v in _flat(unrolled).items()}


def test_converters_follow_a_scanned_template():
  """convert_mvsanywhere_vit_dpt with a template in the scanned layout returns that layout,
  equal to stacking its per-block result; a wrong shape still names the PyTorch key."""
  vf = common.load_vector_file(DATA / "full_model_public.safetensors")
  plain, _ = vit_dpt.convert_mvsanywhere_vit_dpt(vf.params)
  depth = vf.metadata["config"]["vit"]["depth"]
  blocks = tuple(vf.metadata["config"]["cv_encoder_layers"])
  layout = {("mono_encoder", "vit"): vit.block_runs(depth),
            ("cv_encoder", "vit"): vit.block_runs(depth, blocks)}
  template = vit_dpt.apply_block_layout(plain, layout)
  got, report = vit_dpt.convert_mvsanywhere_vit_dpt(vf.params, template=template)
  assert report.unused == [] and report.missing == []
  assert vit_dpt.block_layout(got) == layout
  want, have = _flat(template), _flat(got)
  assert set(have) == set(want)
  for k in want:
    np.testing.assert_array_equal(have[k], want[k], err_msg=k)
  bad = dict(vf.params)
  bad["cost_volume_net.model.blocks.3.mlp.fc1.bias"] = bad[
      "cost_volume_net.model.blocks.3.mlp.fc1.bias"][:-1]
  with pytest.raises(ValueError, match=r"cost_volume_net\.model\.blocks\.3\.mlp\.fc1\.bias"):
    vit_dpt.convert_mvsanywhere_vit_dpt(bad, template=template)


def test_to_scanned_layout_of_a_drivemvs_tree():
  """The `test` variant's unrolled init tree, put in the scanned layout, is the scanned init
  tree (names, shapes, logical axes), and back."""
  from drivemvs_jax.models import drivemvs, variants  # pylint: disable=g-import-not-at-top
  trees = {}
  for scan in (False, True):
    cfg = variants.model_config("test", scan_blocks=scan)
    model = drivemvs.build_model(cfg)
    batch = drivemvs.example_batch(cfg, image_hw=(64, 64))
    trees[scan] = jax.eval_shape(
        lambda b: drivemvs.init_variables(model, b, jax.random.key(0)), batch)
  assert variants.model_config("test").scan_blocks is False
  spec = lambda t: {k: (v.names, v.value.shape) if IS_BOX(v) else v.shape
                    for k, v in _flat(t).items()}
  scanned = vit_dpt.to_scanned_layout(trees[False], cfg)
  assert spec(scanned) == spec(trees[True])
  assert "['params']['combiner']['blocks_scan_0_1']['mlp']['fc2']['bias']" in spec(scanned)
  assert spec(vit_dpt.to_model_layout(trees[True], variants.model_config("test"))) == spec(
      trees[False])
  assert spec(vit_dpt.to_model_layout(trees[False]["params"], cfg)) == spec(trees[True]["params"])


# --------------------------------------------------------------------------------------------
# A small combiner with trained branches: scanned == unrolled, forward and gradients.
# --------------------------------------------------------------------------------------------

B, T = 1, 2
L = GRID[0] * GRID[1]
C = 16
# Runs [0, 1) and [1, 3): a merge between runs, an output inside a run (block 1) and at its end.
COMBINER_KW = dict(embed_dim=C, depth=3, num_heads=2, fuse_blocks=(1,), output_blocks=(1, 2))


def _combiner(scan):
  return tcc.TripleCuesCombiner(temporal_radius=1, spatial_radius=1, scan_blocks=scan,
                                **COMBINER_KW)


def _combiner_inputs():
  rng = np.random.default_rng(1)
  normal = lambda *s: rng.normal(size=s).astype(np.float32)
  tokens = normal(B * T, L, C)
  mono = [(normal(B * T, L, C), normal(B * T, C)) for _ in COMBINER_KW["fuse_blocks"]]
  valid = rng.random((B * T, L)) < 0.6
  metric = np.where(valid[..., None], normal(B * T, L, C), 0.0).astype(np.float32)
  return tokens, mono, metric, valid


@functools.lru_cache(maxsize=None)
def _unrolled_trained_params():
  """Random values for every parameter (non-zero CA / SA projections: the merges matter)."""
  tokens, mono, metric, valid = _combiner_inputs()
  shapes = jax.eval_shape(lambda k: _combiner(False).init(k, tokens, GRID, mono, metric, valid,
                                                          num_frames=T), jax.random.key(0))
  rng = np.random.default_rng(2)
  return jax.tree.map(lambda s: (0.2 * rng.normal(size=s.shape)).astype(np.float32),
                      nn.meta.unbox(shapes)["params"])


def _combiner_forward(scan):
  tokens, mono, metric, valid = _combiner_inputs()
  return jax.jit(lambda p: _combiner(scan).apply({"params": p}, tokens, GRID, mono, metric,
                                                 valid, num_frames=T))


def test_scanned_combiner_matches_unrolled():
  params = _unrolled_trained_params()
  runs = vit.block_runs(COMBINER_KW["depth"], COMBINER_KW["fuse_blocks"])
  assert runs == ((0, 1), (1, 3))
  out0, aux0 = _combiner_forward(False)(params)
  out1, aux1 = _combiner_forward(True)(vit.stack_scanned_blocks(params, runs))
  assert set(aux0) == set(aux1)
  assert len(out0) == len(out1) == len(COMBINER_KW["output_blocks"])
  for (p0, c0), (p1, c1) in zip(out0, out1):
    np.testing.assert_allclose(np.asarray(p1), np.asarray(p0), atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(c1), np.asarray(c0), atol=1e-5, rtol=1e-5)
  for k in aux0:
    np.testing.assert_allclose(np.asarray(aux1[k]), np.asarray(aux0[k]), atol=1e-5, rtol=1e-5,
                               err_msg=k)
  # The merge made a difference (non-zero CA), so the order of merges and blocks is tested.
  assert float(np.abs(np.asarray(aux0["metric_ca/before_block01"])).max()) > 1e-2


class _ThreeBlocks(nn.Module):
  """vit.run_blocks over blocks [0, 3) of width 16: every block output."""
  scan: bool

  @nn.compact
  def __call__(self, x):
    _, outputs = vit.run_blocks(lambda name: vit.Block(16, 2, name=name), 0, 3, x, self.scan)
    return outputs


def test_scanned_block_gradients_match_unrolled():
  """d(loss)/d(params, input) through nn.scan = the unrolled gradients (params stacked)."""
  x = np.random.default_rng(3).normal(size=(2, 5, 16)).astype(np.float32)
  shapes = jax.eval_shape(lambda k: _ThreeBlocks(False).init(k, x), jax.random.key(0))
  rng = np.random.default_rng(4)
  params = jax.tree.map(lambda s: (0.3 * rng.normal(size=s.shape)).astype(np.float32),
                        nn.meta.unbox(shapes)["params"])

  def grad_fn(scan):
    def loss(p, x):
      outputs = _ThreeBlocks(scan).apply({"params": p}, x)
      return sum(np.float32(k + 1) * (y ** 2).sum() for k, y in enumerate(outputs))
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))

  runs = vit.block_runs(3)
  loss0, (grad0, dx0) = grad_fn(False)(params, x)
  loss1, (grad1, dx1) = grad_fn(True)(vit.stack_scanned_blocks(params, runs), x)
  np.testing.assert_allclose(float(loss1), float(loss0), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(dx1), np.asarray(dx0), atol=1e-4, rtol=1e-4)
  want, got = _flat(vit.stack_scanned_blocks(grad0, runs)), _flat(grad1)
  assert set(got) == set(want)
  for k in want:
    np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), atol=1e-4, rtol=1e-4,
                               err_msg=k)
  assert float(np.abs(np.asarray(want["['blocks_scan_0_2']['mlp']['fc1']['kernel']"])).max()) > 0
