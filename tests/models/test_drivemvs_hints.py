"""`model.cost_volume.hints` wiring in DriveMVS (traced with eval_shape only: no compile):
the hint MLP's params appear only with the switch, in the paper form (with the PACV) and in
the release form (pacv off, hints on), and an old config without the key means off."""
import jax
import numpy as np
import pytest

from drivemvs_jax.models import drivemvs
from drivemvs_jax.models import variants

H, W, T, N = 64, 96, 1, 2
HINT_PARAMS = {"hint_fc0", "hint_fc1", "hint_out"}


def _batch():
  rng = np.random.default_rng(0)
  v = 1 + N
  K = np.array([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]], np.float32)
  cam_T_world = np.broadcast_to(np.eye(4, dtype=np.float32), (1, T, v, 4, 4)).copy()
  cam_T_world[0, :, :, 2, 3] = -0.3 * np.arange(v)
  prompt = np.where(rng.random((1, T, v, H, W)) < 0.05, 5.0, 0.0).astype(np.float32)
  return {"images": rng.random((1, T, v, H, W, 3), dtype=np.float32),
          "K": np.broadcast_to(K, (1, T, v, 3, 3)).copy(), "cam_T_world": cam_T_world,
          "view_valid": np.ones((1, T, v), bool), "prompt": prompt,
          "depth_range": np.array([[1.0, 40.0]], np.float32)}


def _cost_volume_params(cfg):
  model = drivemvs.build_model(cfg)
  shapes = jax.eval_shape(lambda k, b: model.init({"params": k, "dropout": k}, b),
                          jax.random.key(0), _batch())
  return shapes["params"]["cost_volume"]


@pytest.mark.parametrize("pacv,transfer", [(True, False), (False, True)],
                         ids=["paper_pacv", "release_form"])
def test_hints_add_only_the_hint_mlp(pacv, transfer):
  cfg = variants.model_config("test")
  cfg.cost_volume.pacv = pacv
  cfg.transfer_source_prompts = transfer
  off = _cost_volume_params(cfg)
  cfg.cost_volume.hints = True
  on = _cost_volume_params(cfg)
  assert set(on) - set(off) == HINT_PARAMS and set(off) <= set(on)
  shape = lambda name: tuple(on[name]["kernel"].shape)
  assert (shape("hint_fc0"), shape("hint_fc1"), shape("hint_out")) == ((6, 16), (16, 16),
                                                                        (16, 2))


def test_config_without_the_key_means_no_hints():
  cfg = variants.model_config("test")
  assert cfg.cost_volume.hints is False and cfg.prompt_encoder.style == "paper"
  del cfg.cost_volume.hints  # a config.json written before the switch existed
  assert not HINT_PARAMS & set(_cost_volume_params(cfg))
