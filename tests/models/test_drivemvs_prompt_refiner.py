"""DriveMVS with the prompt refiner (`model.prompt_refiner.enabled`) on the `test` variant:
exactly the refiner-off model where a frame has no prompts, the pre-refiner s0 kept as
`prelim_log_depth`, only `prompt_refiner` added to the params, gradients through the loss."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax.core import meta

from drivemvs_jax import losses
from drivemvs_jax.models import drivemvs
from drivemvs_jax.models import variants

# Three compiles of the whole `test` model (about a minute and a half): the heavy run's; the
# refiner's own tests (tests/models/test_prompt_refiner.py) run in CI.
pytestmark = pytest.mark.heavy
H, W, T, N = 64, 96, 2, 2


def _batch(seed=0):
  """A textured clip; frame 0 has no prompt in any view, frame 1 has 5 % of its pixels."""
  rng = np.random.default_rng(seed)
  v = 1 + N
  images = rng.random((1, T, v, H, W, 3), dtype=np.float32)
  K = np.array([[70.0, 0, W / 2], [0, 70.0, H / 2], [0, 0, 1]], np.float32)
  cam_T_world = np.broadcast_to(np.eye(4, dtype=np.float32), (1, T, v, 4, 4)).copy()
  for t in range(T):
    for j in range(v):
      cam_T_world[0, t, j, 2, 3] = -0.5 * t - 0.2 * j
      cam_T_world[0, t, j, 0, 3] = 0.3 * (j % 2) - 0.15
  prompt = np.where(rng.random((1, T, v, H, W)) < 0.05,
                    rng.uniform(2.0, 20.0, (1, T, v, H, W)), 0.0).astype(np.float32)
  prompt[:, 0] = 0.0
  depth = rng.uniform(2.0, 20.0, (1, T, H, W)).astype(np.float32)
  return {"images": images, "K": np.broadcast_to(K, (1, T, v, 3, 3)).copy(),
          "cam_T_world": cam_T_world, "view_valid": np.ones((1, T, v), bool),
          "prompt": prompt, "depth_range": np.array([[1.0, 40.0]], np.float32), "depth": depth}


def _config(enabled):
  cfg = variants.model_config("test")
  cfg.prompt_refiner.enabled = enabled
  cfg.prompt_refiner.hidden = 16
  return cfg


@pytest.fixture(scope="module")
def setup():
  batch = _batch()
  model_on, model_off = drivemvs.build_model(_config(True)), drivemvs.build_model(_config(False))
  key = jax.random.key(0, impl="unsafe_rbg")
  variables = jax.jit(lambda k, b: model_on.init({"params": k, "dropout": k}, b))(key, batch)
  variables = jax.tree.map(np.asarray, meta.unbox(variables))
  off = {c: {k: x for k, x in tree.items() if k != "prompt_refiner"}
         for c, tree in variables.items()}
  # Two applies (not init_with_output, whose program XLA fuses differently: 1.5e-6 off), so
  # that refiner-on and refiner-off compute the shared part identically.
  out_on = jax.jit(lambda v, b: model_on.apply(v, b))(variables, batch)
  out_off = jax.jit(lambda v, b: model_off.apply(v, b))(off, batch)
  return dict(batch=batch, model=model_on, variables=variables, off=off, out_on=out_on,
              out_off=out_off, off_params=jax.eval_shape(
                  lambda k, b: model_off.init({"params": k, "dropout": k}, b), key, batch))


def test_params_gain_only_the_refiner(setup):
  on = setup["variables"]["params"]
  off = meta.unbox(setup["off_params"])["params"]
  assert set(on) - set(off) == {"prompt_refiner"}
  shapes = lambda tree: jax.tree.map(lambda x: tuple(x.shape), tree)
  assert shapes({k: v for k, v in on.items() if k != "prompt_refiner"}) == shapes(off)


def test_refiner_off_config_without_the_key_means_disabled():
  cfg = variants.model_config("test")
  del cfg.prompt_refiner  # a config.json written before the refiner existed
  model = drivemvs.build_model(cfg)
  shapes = jax.eval_shape(lambda k, b: model.init({"params": k, "dropout": k}, b),
                          jax.random.key(0), _batch())
  assert "prompt_refiner" not in shapes["params"]


def test_no_prompts_means_the_refiner_off_output_exactly(setup):
  on, off = setup["out_on"], setup["out_off"]
  # The pre-refiner s0 is the refiner-off model's s0 (every frame).
  np.testing.assert_array_equal(np.asarray(on["prelim_log_depth"]),
                                np.asarray(off["log_depth_scales"][0]))
  np.testing.assert_array_equal(np.asarray(on["prelim_depth"]),
                                np.asarray(off["depth_scales"][0]))
  # Frame 0 has no prompt: at init the refiner is an identity there.
  for key in ("depth",):
    np.testing.assert_array_equal(np.asarray(on[key])[:, 0], np.asarray(off[key])[:, 0])
  for key in ("logits", "log_depth_scales", "depth_scales"):
    np.testing.assert_array_equal(np.asarray(on[key][0])[:, 0], np.asarray(off[key][0])[:, 0])
    for a, b in zip(on[key][1:], off[key][1:]):  # only s0 is refined
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # Frame 1 has prompts: the init blend of the coarse residuals moves s0 everywhere.
  moved = np.abs(np.asarray(on["logits"][0])[:, 1] - np.asarray(off["logits"][0])[:, 1])
  assert moved.min() > 0


def test_refined_s0_moves_towards_the_prompts(setup):
  # At init the correction is a blend of mean residuals: the log-L1 to the prompt samples of
  # frame 1 drops.
  on, batch = setup["out_on"], setup["batch"]
  prompt = batch["prompt"][0, 1, 0]
  valid = prompt > 0
  err = lambda log_depth: np.mean(np.abs(np.asarray(log_depth)[0, 1][valid] - np.log(
      prompt[valid])))
  assert err(on["log_depth_scales"][0]) < 0.8 * err(on["prelim_log_depth"])


@pytest.mark.slow  # compiles the whole forward again
def test_gradients_reach_the_refiner_head_through_the_loss(setup):
  # Differentiated w.r.t. the refiner only (the rest closed over): the backward pass stays
  # small, and the loss sees the refined s0 and the prelim term.
  model, batch = setup["model"], setup["batch"]
  variables = setup["variables"]
  params = dict(variables["params"])
  refiner = params.pop("prompt_refiner")
  rest = {k: v for k, v in variables.items() if k != "params"}

  def loss(refiner_params):
    out = model.apply({"params": dict(params, prompt_refiner=refiner_params), **rest}, batch)
    return losses.total_loss(out, batch)

  (value, terms), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(refiner)
  assert np.isfinite(float(value)) and float(terms["prelim"]) > 0
  assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
  head = grads["head_conv"]
  assert float(jnp.abs(head["kernel"]).max()) > 0 and float(jnp.abs(head["bias"]).max()) > 0
  assert float(jnp.abs(grads["stem"]["kernel"]).max()) == 0  # zero head: second order
