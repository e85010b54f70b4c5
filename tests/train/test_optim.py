"""Optimiser groups, schedules, weight-decay mask and frozen groups (train/optim.py)."""

import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import train_standin as standin
from drivemvs_jax.train import optim


@pytest.fixture(scope="module")
def params():
  boxed = jax.eval_shape(standin.init_fn(standin.StandIn()), jax.random.PRNGKey(0))
  shapes = nn.meta.unbox(boxed["params"])
  # Concrete values (the optimiser tests apply updates).
  leaves, tree = jax.tree.flatten(shapes)
  rng = np.random.default_rng(0)
  return jax.tree.unflatten(tree, [jnp.asarray(rng.normal(size=x.shape), jnp.float32)
                                   for x in leaves])


def _linear(a, b, n, s):
  return a + (b - a) * min(s, n) / n


@pytest.mark.parametrize("group,expected", [
    ("matching", {0: 1e-4, 23_999: 1e-4, 24_000: 1e-5, 240_000: 1e-5}),
    ("tcc", {s: _linear(5e-5, 5e-8, 240_000, s) for s in (0, 24_000, 240_000)}),
    ("mono", {s: _linear(5e-6, 5e-9, 240_000, s) for s in (0, 24_000, 240_000)}),
])
def test_paper_learning_rates(group, expected):
  lr_fns = optim.make_lr_fns(optim.default_optim_config(), total_steps=240_000)
  for step, lr in expected.items():
    got = float(optim.learning_rates(lr_fns, step)[group])
    np.testing.assert_allclose(got, lr, rtol=1e-5, err_msg=f"{group} at step {step}")
  # Spot values the paper states: 5e-5 -> 5e-8 and 5e-6 -> 5e-9 at the end.
  if group != "matching":
    assert abs(float(lr_fns[group](240_000)) / float(lr_fns[group](0)) - 1e-3) < 1e-6


def test_num_steps_follow_the_run_and_onecycle():
  cfg = optim.default_optim_config()
  cfg.schedules.tcc.num_steps = -1
  fns = optim.make_lr_fns(cfg, total_steps=1000)
  np.testing.assert_allclose(float(fns["tcc"](500)), _linear(5e-5, 5e-8, 1000, 500), rtol=1e-5)
  with pytest.raises(ValueError, match="total_steps"):
    optim.make_lr_fns(cfg)
  cfg.schedule = "onecycle"
  fns = optim.make_lr_fns(cfg, total_steps=1000)
  # OneCycle: starts at peak/div_factor, peaks at base_lr after pct_start of the run.
  np.testing.assert_allclose(float(fns["matching"](0)), 1e-4 / 25.0, rtol=1e-5)
  np.testing.assert_allclose(float(fns["matching"](300)), 1e-4, rtol=1e-5)
  np.testing.assert_allclose(float(fns["mono"](300)), 5e-6, rtol=1e-5)
  assert float(fns["tcc"](1000)) < 5e-5 / 25.0 / 1e3
  cfg.onecycle.anneal = "linear"
  fns = optim.make_lr_fns(cfg, total_steps=1000)
  np.testing.assert_allclose(float(fns["tcc"](300)), 5e-5, rtol=1e-5)


def test_every_param_in_exactly_one_group(params):
  cfg = optim.default_optim_config()
  labels = dict(zip(optim.param_paths(params), jax.tree.leaves(optim.group_labels(cfg, params))))
  expected_top = {"matching": {"matching_encoder", "cost_volume"}, "mono": {"mono_encoder"},
                  "tcc": {"combiner", "prompt_encoder", "decoder", "patch_embed"}}
  for path, label in labels.items():
    hits = [n for n, rx in cfg.groups if re.search(rx, path)]
    assert len(hits) == 1, (path, hits)
    assert path.split("/")[0] in expected_top[label], (path, label)
  assert set(labels.values()) == {"matching", "mono", "tcc"}


def test_unmatched_params_name_the_paths(params):
  cfg = optim.default_optim_config()
  cfg.groups = (("matching", r"^matching_encoder/"),)
  with pytest.raises(ValueError, match="cost_volume/kernel"):
    optim.group_labels(cfg, params)
  cfg.default_group = "tcc"
  labels = optim.group_labels(cfg, params)
  assert labels["cost_volume"]["kernel"] == "tcc"
  assert labels["matching_encoder"]["conv"]["kernel"] == "matching"


def test_weight_decay_mask(params):
  cfg = optim.default_optim_config()
  mask = dict(zip(optim.param_paths(params), jax.tree.leaves(optim.decay_mask(cfg, params))))
  for path, decays in mask.items():
    leaf = path.split("/")[-1]
    if leaf in ("bias", "scale", "pos_embed", "cls_token"):
      assert not decays, path
    else:
      assert decays and leaf == "kernel", path
  cfg.decay_embeddings = True
  mask = optim.decay_mask(cfg, params)
  assert mask["mono_encoder"]["pos_embed"] and mask["mono_encoder"]["cls_token"]
  assert not mask["mono_encoder"]["norm"]["scale"]


def test_adamw_decay_closed_form_and_frozen_group(params):
  """Zero gradients: AdamW moves exactly p <- p (1 - lr wd) on decayed leaves only."""
  cfg = optim.default_optim_config()
  cfg.weight_decay = 0.1
  cfg.frozen = ("mono",)
  tx, lr_fns = optim.build_optimizer(cfg, params, total_steps=240_000)
  opt_state = tx.init(params)
  # The frozen group holds no optimiser state: no moment tree mentions mono_encoder.
  state_paths = optim.param_paths(opt_state)
  assert not any("mono_encoder" in p for p in state_paths), state_paths
  assert any("matching_encoder/conv/kernel" in p for p in state_paths)
  zeros = jax.tree.map(jnp.zeros_like, params)
  p = params
  update = jax.jit(tx.update)
  for _ in range(3):
    updates, opt_state = update(zeros, opt_state, p)
    p = optax.apply_updates(p, updates)
  shrink = (1 - 1e-4 * 0.1) ** 3
  np.testing.assert_allclose(p["matching_encoder"]["conv"]["kernel"],
                             params["matching_encoder"]["conv"]["kernel"] * shrink, rtol=1e-6)
  np.testing.assert_allclose(p["decoder"]["kernel"],
                             params["decoder"]["kernel"] * (1 - 5e-5 * 0.1) ** 3, rtol=1e-6)
  np.testing.assert_array_equal(p["decoder"]["bias"], params["decoder"]["bias"])
  np.testing.assert_array_equal(p["matching_encoder"]["bn"]["scale"],
                                params["matching_encoder"]["bn"]["scale"])
  # Frozen: unchanged even with real gradients.
  grads = jax.tree.map(jnp.ones_like, params)
  updates, opt_state = update(grads, opt_state, p)
  p2 = optax.apply_updates(p, updates)
  for a, b in zip(jax.tree.leaves(p2["mono_encoder"]), jax.tree.leaves(params["mono_encoder"])):
    np.testing.assert_array_equal(a, b)
  assert float(lr_fns["mono"](10)) == 0.0
  assert not np.allclose(p2["combiner"]["fc1"]["kernel"], p["combiner"]["fc1"]["kernel"])


def test_clip_excludes_frozen_grads(params):
  """Clipping uses the global norm of the trainable grads only: huge frozen grads must not
  shrink the others. With grads (1e-9) far below Adam's eps (1e-8) the first update is
  -lr g / (g + eps), so it reveals the clipped gradient's scale."""
  cfg = optim.default_optim_config()
  cfg.frozen = ("mono",)
  cfg.clip_norm = 1.0
  cfg.weight_decay = 0.0
  tx, _ = optim.build_optimizer(cfg, params, total_steps=240_000)
  grads = jax.tree.map(lambda x: jnp.full_like(x, 1e-9), params)
  grads["mono_encoder"] = jax.tree.map(lambda x: jnp.full_like(x, 1e6), grads["mono_encoder"])
  updates, _ = jax.jit(tx.update)(grads, tx.init(params), params)
  np.testing.assert_allclose(updates["decoder"]["kernel"], -5e-5 * 1e-9 / (1e-9 + 1e-8),
                             rtol=1e-4)
  assert float(optax.tree.norm(updates["mono_encoder"])) == 0.0


def test_bad_configs_raise(params):
  cfg = optim.default_optim_config()
  cfg.schedules.matching.kind = "cosine"
  with pytest.raises(ValueError, match="unknown schedule kind 'cosine'"):
    optim.build_optimizer(cfg, params, total_steps=10)
  cfg = optim.default_optim_config()
  cfg.schedules.matching.factors = (0.1, 0.1)
  with pytest.raises(ValueError, match="as many factors as boundaries"):
    optim.build_optimizer(cfg, params, total_steps=10)
  cfg = optim.default_optim_config()
  cfg.groups = (("matching", "^(matching"),)
  with pytest.raises(ValueError, match="bad regex"):
    optim.build_optimizer(cfg, params, total_steps=10)
