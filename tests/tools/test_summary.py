"""The summary tool on the fast `test` variant."""
import numpy as np
import pytest

from drivemvs_jax.models import variants
from drivemvs_jax.tools import summary


@pytest.mark.heavy
def test_summary_counts_and_flops(capsys):
  cfg = variants.model_config("test")
  s = summary.summarize(cfg, (64, 96), frames=2, sources=2)
  assert set(s.params_per_module) == {"matching_encoder", "cost_volume", "mono_encoder",
                                      "patch_embed", "combiner", "prompt_encoder", "decoder"}
  # Cost-volume MLP: 46*32+32 + 32*32+32 + 32*2+2, plus PACV 4*16+16 + 16*16+16 + 16*2.
  assert s.params_per_module["cost_volume"] == (46 * 32 + 32 + 32 * 32 + 32 + 32 * 2 + 2
                                                + 4 * 16 + 16 + 16 * 16 + 16 + 16 * 2)
  assert s.flops is not None and s.flops > 1e8 and s.temp_bytes > 0
  mvsa = summary.summarize(variants.model_config("test", prompt_encoder=cfg.prompt_encoder),
                           (64, 96), 2, 2, flops=False)
  assert mvsa.total_params == s.total_params
  assert summary.main(["--variant", "test", "--image_hw", "64x96", "--frames", "2",
                       "--sources", "2", "--no_flops"]) == 0
  out = capsys.readouterr().out
  assert "total" in out and f"{s.total_params:,d}" in out
  assert np.isfinite(s.flops)
