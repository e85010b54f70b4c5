"""DriveMVS invariances on the fast `test` variant (T=2, N=2 sources, 64x96), gradients,
modality dropout, and the issue-5 memory check of the `full` config (compile only, slow)."""
import re

import jax
from jax import ad_checkpoint
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.models import drivemvs
from drivemvs_jax.models import variants

# The whole `test` model's invariances (a minute of compiles; the cost volume's own
# permutation, padding and invalid-prompt tests run in CI: tests/models/test_pacv.py).
pytestmark = pytest.mark.heavy
H, W, T, N = 64, 96, 2, 2
# Zero-initialised output projections of DriveMVS's own branches.
ZERO_PROJ = re.compile(r"params/(cost_volume/fusion_abs|combiner/(mono_sa|metric_sa|metric_ca)"
                       r"_\d/proj|decoder/temporal_\d/proj_out)/kernel")


def _batch(seed=0, views=1 + N):
  """A textured clip: cameras moving forward 0.5 m per frame, sources +-0.3 m sideways."""
  rng = np.random.default_rng(seed)
  b = 1
  images = rng.random((b, T, views, H, W, 3), dtype=np.float32)
  K = np.array([[70.0, 0, W / 2], [0, 70.0, H / 2], [0, 0, 1]], np.float32)
  cam_T_world = np.broadcast_to(np.eye(4, dtype=np.float32), (b, T, views, 4, 4)).copy()
  for t in range(T):
    for v in range(views):
      cam_T_world[0, t, v, 2, 3] = -0.5 * t - 0.2 * v
      cam_T_world[0, t, v, 0, 3] = 0.3 * (v % 2) - 0.15
  prompt = np.where(rng.random((b, T, views, H, W)) < 0.05,
                    rng.uniform(2.0, 20.0, (b, T, views, H, W)), 0.0).astype(np.float32)
  return {"images": images, "K": np.broadcast_to(K, (b, T, views, 3, 3)).copy(),
          "cam_T_world": cam_T_world, "view_valid": np.ones((b, T, views), bool),
          "prompt": prompt, "depth_range": np.array([[1.0, 40.0]], np.float32)}


def _flat(tree):
  return {"/".join(k): v for k, v in common.flatten_tree(tree).items()}


def _unflat(flat):
  return common.unflatten_tree({tuple(k.split("/")): v for k, v in flat.items()})


@pytest.fixture(scope="module")
def setup():
  cfg = variants.model_config("test")
  model = drivemvs.build_model(cfg)
  batch = _batch()
  # unsafe_rbg: any initial values do here, and its init compiles several times faster.
  variables = jax.tree.map(np.asarray, jax.jit(lambda k, b: model.init(
      {"params": k, "dropout": k}, b))(jax.random.key(0, impl="unsafe_rbg"), batch))
  from flax.core import meta  # pylint: disable=g-import-not-at-top
  variables = meta.unbox(variables)
  # Wake the zero-initialised branches so that the invariances below are not trivially true.
  rng = np.random.default_rng(1)
  flat = _flat(variables)
  for k in flat:
    if ZERO_PROJ.fullmatch(k):
      flat[k] = (0.2 * rng.standard_normal(flat[k].shape)).astype(np.float32)
  awake = _unflat(flat)
  fwd = jax.jit(lambda v, b: model.apply(v, b))
  return dict(cfg=cfg, model=model, batch=batch, init=variables, awake=awake, fwd=fwd,
              out=fwd(awake, batch))


def _close(a, b, **kw):
  np.testing.assert_allclose(np.asarray(a), np.asarray(b), **(dict(rtol=1e-4, atol=1e-5) | kw))


def test_output_shapes_and_range(setup):
  out = setup["out"]
  assert out["depth"].shape == (1, T, H, W)
  d_min, d_max = setup["batch"]["depth_range"][0]
  for depth in out["depth_scales"]:
    depth = np.asarray(depth)
    assert np.all(np.isfinite(depth))
    assert depth.min() >= d_min * (1 - 1e-5) and depth.max() <= d_max * (1 + 1e-5)
  assert np.asarray(out["aux"]["metric_valid"]).any()


def test_permuting_source_views(setup):
  batch = dict(setup["batch"])
  perm = [0, 2, 1]
  for k in ("images", "K", "cam_T_world", "view_valid", "prompt"):
    batch[k] = batch[k][:, :, perm]
  out = setup["fwd"](setup["awake"], batch)
  _close(out["depth"], setup["out"]["depth"])


def _padded(batch, seed):
  """The batch plus one padded source view full of garbage (images, pose, prompts)."""
  rng = np.random.default_rng(seed)
  out = {}
  for k in ("images", "K", "cam_T_world", "view_valid", "prompt"):
    extra = batch[k][:, :, -1:].copy()
    if k == "images":
      extra = rng.random(extra.shape, dtype=np.float32)
    elif k == "cam_T_world":
      extra[..., :3, 3] += rng.normal(0, 5, extra[..., :3, 3].shape).astype(np.float32)
    elif k == "view_valid":
      extra[:] = False
    elif k == "prompt":
      extra = rng.uniform(0.5, 80.0, extra.shape).astype(np.float32)  # dense, all "valid"
    out[k] = np.concatenate([batch[k], extra], axis=2)
  out["depth_range"] = batch["depth_range"]
  return out


def test_padded_view_and_its_prompts_change_nothing(setup):
  out_a = setup["fwd"](setup["awake"], _padded(setup["batch"], 1))
  _close(out_a["depth"], setup["out"]["depth"])
  out_b = setup["fwd"](setup["awake"], _padded(setup["batch"], 2))
  np.testing.assert_array_equal(np.asarray(out_b["depth"]), np.asarray(out_a["depth"]))


def test_invalid_prompt_pixels_are_ignored(setup):
  # Negative and NaN prompts are invalid: replacing the zeros by them changes nothing.
  batch = dict(setup["batch"])
  prompt = batch["prompt"].copy()
  off = prompt <= 0
  prompt[off] = np.where(np.random.default_rng(3).random(off.sum()) < 0.5, -5.0, np.nan)
  batch["prompt"] = prompt
  out = setup["fwd"](setup["awake"], batch)
  np.testing.assert_array_equal(np.asarray(out["depth"]), np.asarray(setup["out"]["depth"]))


def test_prompts_matter_once_branches_are_awake(setup):
  batch = dict(setup["batch"], prompt=np.zeros_like(setup["batch"]["prompt"]))
  out = setup["fwd"](setup["awake"], batch)
  assert np.all(np.isfinite(np.asarray(out["depth"])))
  assert np.abs(np.asarray(out["depth"]) - np.asarray(setup["out"]["depth"])).max() > 1e-4


def _train_loss(model):
  """(params, rest, batch, key) -> (a scalar of the train-mode outputs, {depth, dropped flags})."""

  def loss(params, rest, batch, key):
    out, _ = model.apply({"params": params, **rest}, batch, train=True, rngs={"dropout": key},
                         mutable=["batch_stats"])
    value = jnp.mean(jnp.log(out["depth"])) + sum(jnp.mean(x) for x in out["sky_logits"])
    return value, {"depth": out["depth"], "metric_dropped": out["aux"]["metric_dropped"],
                   "mono_dropped": out["aux"]["mono_dropped"]}

  return loss


@pytest.fixture(scope="module")
def grad_fn(setup):
  """One compiled train-mode forward + backward: (loss, out), grads."""
  fn = jax.jit(jax.value_and_grad(_train_loss(setup["model"]), has_aux=True))
  # A key under which neither cue is dropped (B = 1), for the gradient checks.
  for seed in range(32):
    (_, aux), _ = fn(setup["init"]["params"], {"batch_stats": setup["init"]["batch_stats"]},
                     setup["batch"], jax.random.key(seed))
    if not (bool(aux["metric_dropped"][0]) or bool(aux["mono_dropped"][0])):
      return fn, jax.random.key(seed)
  raise AssertionError("modality dropout dropped a cue under 32 keys")


@pytest.mark.slow  # compiles forward + backward of the whole model
def test_gradients_reach_every_module_and_zero_init_branches_learn(setup, grad_fn):
  fn, key = grad_fn
  variables = setup["init"]
  params = variables["params"]
  rest = {k: v for k, v in variables.items() if k != "params"}
  _, grads = fn(params, rest, setup["batch"], key)
  for name, g in grads.items():
    norm = float(sum(np.sum(np.square(np.asarray(x))) for x in jax.tree.leaves(g)))
    if name != "prompt_encoder":
      assert norm > 0, f"no gradient reaches {name}"
  flat_g = _flat(grads)
  zero = [k for k in flat_g if ZERO_PROJ.fullmatch("params/" + k)]
  assert len(zero) >= 1 + 12 + 4
  # MaskSA refines the metric stream, which reaches the output only through the (zero) CA
  # projection: its own projection learns from the second step on.
  second_order = [k for k in zero if "/metric_sa_" in k]
  for k in zero:
    if k not in second_order:
      assert np.any(np.asarray(flat_g[k])), f"zero-initialised {k} gets no gradient"
    else:
      assert not np.any(np.asarray(flat_g[k])), k
  # At init the prompt encoder is cut off by the zero projections; one SGD step on them
  # opens the path.
  pe = float(sum(np.abs(np.asarray(x)).sum() for x in jax.tree.leaves(grads["prompt_encoder"])))
  assert pe == 0.0
  flat_p = _flat(params)
  for k in zero:
    flat_p[k] = flat_p[k] - 1.0 * np.asarray(flat_g[k])
  _, grads2 = fn(_unflat(flat_p), rest, setup["batch"], key)
  pe2 = float(sum(np.abs(np.asarray(x)).sum() for x in jax.tree.leaves(grads2["prompt_encoder"])))
  assert pe2 > 0
  flat_g2 = _flat(grads2)
  for k in second_order:
    assert np.any(np.asarray(flat_g2[k])), k


@pytest.mark.slow
def test_no_nan_without_any_prompt(setup, grad_fn):
  fn, key = grad_fn
  batch = dict(setup["batch"], prompt=np.zeros_like(setup["batch"]["prompt"]))
  params = setup["awake"]["params"]
  rest = {k: v for k, v in setup["awake"].items() if k != "params"}
  (value, aux), grads = fn(params, rest, batch, key)
  assert np.isfinite(float(value)) and np.all(np.isfinite(np.asarray(aux["depth"])))
  for k, g in _flat(grads).items():
    assert np.all(np.isfinite(np.asarray(g))), k


@pytest.mark.slow
def test_modality_dropout(setup, grad_fn):
  fn, _ = grad_fn
  params = setup["awake"]["params"]
  rest = {k: v for k, v in setup["awake"].items() if k != "params"}
  runs = {}
  for seed in range(16):
    (_, aux), _ = fn(params, rest, setup["batch"], jax.random.key(seed))
    flags = (bool(aux["metric_dropped"][0]), bool(aux["mono_dropped"][0]))
    runs.setdefault(flags, np.asarray(aux["depth"]))
    if len(runs) >= 2:
      break
  assert len(runs) >= 2, "modality dropout never changed its decision over 16 keys"
  (fa, da), (fb, db) = list(runs.items())[:2]
  assert np.abs(da - db).max() > 1e-4, f"dropout {fa} vs {fb} gave the same depth"
  with pytest.raises(ValueError, match="dropout"):
    setup["model"].apply(setup["awake"], setup["batch"], train=True, mutable=["batch_stats"])


def _residual_bytes(loss, params, rest, batch, key, capsys) -> int:
  """Bytes of the activations the backward pass of `loss` keeps (jax's own listing of its
  residuals, without the parameters)."""
  capsys.readouterr()
  ad_checkpoint.print_saved_residuals(lambda p: loss(p, rest, batch, key)[0], params)
  total = 0
  for line in capsys.readouterr().out.splitlines():
    # e.g. "f32[2,8,96] output of dot_general from ...": bits from the short dtype name.
    found = re.match(r"([a-z]+)(\d*)\[([\d,]*)\] (?!from the argument)", line)
    if found:
      dims = [int(d) for d in found.group(3).split(",") if d]
      total += int(np.prod(dims)) * max(1, int(found.group(2) or 8) // 8)
  return total


@pytest.mark.slow
def test_remat_gives_the_same_loss_and_gradients_and_keeps_fewer_residuals(setup, grad_fn,
                                                                            capsys):
  fn, key = grad_fn
  cfg = variants.model_config("test", remat=variants.REMAT_PARTS)
  model = drivemvs.build_model(cfg)
  # The same parameter tree: checkpoints and converted weights load either way.
  from flax.core import meta  # pylint: disable=g-import-not-at-top
  shapes = meta.unbox(jax.eval_shape(lambda: model.init(
      {"params": jax.random.key(0), "dropout": jax.random.key(0)}, setup["batch"])))
  want = {k: v.shape for k, v in _flat(setup["init"]).items()}
  assert {k: v.shape for k, v in _flat(shapes).items()} == want
  # With the zero-initialised branches awake every part's backward is exercised.
  params = setup["awake"]["params"]
  rest = {k: v for k, v in setup["awake"].items() if k != "params"}
  (value, aux), grads = fn(params, rest, setup["batch"], key)
  remat_fn = jax.jit(jax.value_and_grad(_train_loss(model), has_aux=True))
  (value_r, aux_r), grads_r = remat_fn(params, rest, setup["batch"], key)
  np.testing.assert_allclose(float(value_r), float(value), rtol=1e-4, atol=1e-5)
  _close(aux_r["depth"], aux["depth"], rtol=1e-5, atol=1e-6)
  flat, flat_r = _flat(grads), _flat(grads_r)
  # Per leaf, relative to its norm; leaves whose true gradient is 0 (a bias before an instance
  # norm) hold float32 noise, measured against the whole gradient's norm.
  total = float(np.sqrt(sum(np.sum(np.square(np.asarray(g))) for g in flat.values())))
  for k, g in flat.items():
    g, g_r = np.asarray(g, np.float64), np.asarray(flat_r[k], np.float64)
    err = float(np.linalg.norm(g_r - g))
    assert err <= 1e-4 * float(np.linalg.norm(g)) + 1e-6 * total, (k, err, np.linalg.norm(g))
  plain = _residual_bytes(_train_loss(setup["model"]), params, rest, setup["batch"], key,
                          capsys)
  rematted = _residual_bytes(_train_loss(model), params, rest, setup["batch"], key, capsys)
  assert 0 < rematted < 0.7 * plain, (rematted, plain)


def test_query_chunks_in_the_combiner_change_nothing(setup):
  """combiner.query_chunk: SA_m, MaskSA_m and CA_m over chunks of 5 of the 24 tokens (the last
  chunk padded) give the plain model's depth."""
  cfg = variants.model_config("test")
  cfg.combiner.query_chunk = 5
  model = drivemvs.build_model(cfg)
  out = jax.jit(lambda v, b: model.apply(v, b))(setup["awake"], setup["batch"])
  _close(out["depth"], setup["out"]["depth"], rtol=1e-5, atol=1e-5)


def test_unknown_remat_part_is_rejected(setup):
  model = drivemvs.build_model(variants.model_config("test", remat=("mono", "vit")))
  with pytest.raises(ValueError, match=r"model.remat: unknown parts \['vit'\]"):
    jax.eval_shape(lambda: model.init({"params": jax.random.key(0)}, setup["batch"]))


@pytest.mark.slow
def test_full_config_memory_at_640x480_with_7_sources():
  """Issue 5: the full model's forward must not hold the [7,64,120,160,46] metadata tensor."""
  cfg = variants.model_config("full")
  model = drivemvs.build_model(cfg)
  batch = drivemvs.example_batch(cfg, frames=1, views=8, image_hw=(480, 640))
  abstract = lambda tree: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
  from flax.core import meta  # pylint: disable=g-import-not-at-top
  variables = meta.unbox(jax.eval_shape(lambda: model.init(
      {"params": jax.random.key(0), "dropout": jax.random.key(0)},
      drivemvs.example_batch(cfg))))
  compiled = jax.jit(lambda v, b: model.apply(v, b)["depth"]).lower(
      variables, abstract(batch)).compile()
  mem = compiled.memory_analysis()
  metadata_bytes = 7 * 64 * 120 * 160 * 46 * 4  # 1.6 GB in float32
  peak = mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes
  print(f"full 640x480 V=8: temp {mem.temp_size_in_bytes / 2**20:.0f} MiB, arguments "
        f"{mem.argument_size_in_bytes / 2**20:.0f} MiB, peak {peak / 2**20:.0f} MiB vs "
        f"metadata {metadata_bytes / 2**20:.0f} MiB")
  # Parameters alone are ~1 GB at ViT-B, so the check is on what the forward allocates: its
  # temporaries must stay well below the one tensor the chunked cost volume never builds.
  assert mem.temp_size_in_bytes < metadata_bytes / 2
