"""Clip-level training augmentation: one crop / sensor / jitter per clip, prompt modes, stereo
failures, the far-range prompt cut and the mixed depth-range rule (data/transforms.py)."""

import numpy as np
import pytest

from drivemvs_jax.data import config as config_lib
from drivemvs_jax.data import prompt_modes
from drivemvs_jax.data import transforms
from drivemvs_jax.data.sources import clip as clip_source
from drivemvs_jax.geometry import cameras
from drivemvs_jax.geometry import lidar
import pipeline_fixtures as pf

REFS = (1, 2, 3)


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
  root = tmp_path_factory.mktemp("clipaug")
  pf.write_plane_clip(root / "moving", num_frames=5, hw=(48, 96))
  pf.write_plane_clip(root / "still", num_frames=5, hw=(48, 96), speed=0.0)
  return {s.scene_id.split("/")[-1]: s for s in clip_source.read_clips(str(root))}


def _cfg(**kw):
  cfg = config_lib.default_data_config()
  cfg.image_hw = (24, 32)
  cfg.color_aug.enabled = False
  if "prompt_modes" in kw:  # assigned, not merged into the default weights
    cfg.prompt_modes = kw.pop("prompt_modes")
  cfg.update(kw)
  return cfg


def _frames(seq):
  return [[seq.frame(r), seq.frame(r - 1), seq.frame(r + 1)] for r in REFS]


def _recentred(raw):
  """Raw poses `[T,V,4,4]` re-centred on frame 0's reference (what an unscaled sample holds)."""
  return raw @ cameras.invert_pose(raw[0, 0])[None, None]


def _sample(seq, cfg, seed, train=True, prompt="lidar"):
  src_cfg = config_lib.source_config("clip", prompt=prompt)
  return transforms.build_sample(_frames(seq), np.ones((len(REFS), 3), bool), cfg, src_cfg,
                                 np.random.default_rng(seed), train)


# ------------------------------------------------------------------------------------------
# One crop / sensor / colour jitter per clip
# ------------------------------------------------------------------------------------------


def test_reference_frames_of_a_clip_share_K_and_crop(seqs):
  for seed in range(6):
    s = _sample(seqs["moving"], _cfg(), seed)
    # The raw K is the same for every frame: equal K after the crop means the same crop box.
    np.testing.assert_array_equal(s["K"][1:, 0], np.broadcast_to(s["K"][0, 0], (2, 3, 3)))
  # Sources keep their own crops (RELEASE §8.3), and the old per-image rule differs per frame.
  src_K = np.stack([_sample(seqs["moving"], _cfg(), seed)["K"][:, 1] for seed in range(6)])
  assert np.unique(src_K[..., 0, 2]).size > 6
  old = [_sample(seqs["moving"], _cfg(clip_consistent=False), seed)["K"][:, 0]
         for seed in range(6)]
  assert all(not np.array_equal(k[0], k[1]) for k in old)


def test_still_camera_reference_frames_are_pixel_aligned_with_colour_jitter(seqs):
  cfg = _cfg()
  cfg.color_aug.enabled = True
  s = _sample(seqs["still"], cfg, 1)
  np.testing.assert_array_equal(s["images"][1:, 0], np.broadcast_to(
      s["images"][0, 0], s["images"][1:, 0].shape))
  plain = _sample(seqs["still"], _cfg(), 1)
  assert np.abs(s["images"][0, 0] - plain["images"][0, 0]).mean() > 1e-3  # jitter applied
  cfg.clip_consistent = False
  old = _sample(seqs["still"], cfg, 1)
  assert not np.array_equal(old["images"][0, 0], old["images"][1, 0])


def test_one_virtual_sensor_scans_every_view_of_a_clip(seqs, monkeypatch):
  sensors = []
  simulate = lidar.simulate_lidar

  def recording(depth, K, sensor, *args, **kw):
    sensors.append(sensor)
    return simulate(depth, K, sensor, *args, **kw)

  monkeypatch.setattr(lidar, "simulate_lidar", recording)
  for consistent, seed in ((True, 0), (True, 1), (False, 0)):
    sensors.clear()
    _sample(seqs["moving"], _cfg(clip_consistent=consistent, prompt_modes=dict(both=1.0)),
            seed, prompt="synthesize")
    assert len(sensors) == 3 * len(REFS)
    elevations = {s.beam_elevations_deg for s in sensors}
    assert len(elevations) == (1 if consistent else len(sensors))
    if consistent:
      assert len(set(sensors)) == 1


def test_still_camera_noiseless_sensor_gives_the_same_prompt_every_frame(seqs):
  cfg = _cfg(prompt_modes=dict(both=1.0))
  cfg.prompt_synthesis.update(noise_std_m=0.0, noise_std_rel=0.0, dropout=0.0,
                              outlier_frac=0.0, edge_perturb=0.0)
  s = _sample(seqs["still"], cfg, 2, prompt="synthesize")
  assert (s["prompt"][0, 0] > 0).sum() > 20
  for t in (1, 2):
    np.testing.assert_array_equal(s["prompt"][t, 0], s["prompt"][0, 0])
  cfg.clip_consistent = False
  old = _sample(seqs["still"], cfg, 2, prompt="synthesize")
  assert not np.array_equal(old["prompt"][1, 0], old["prompt"][0, 0])


# ------------------------------------------------------------------------------------------
# Prompt modes
# ------------------------------------------------------------------------------------------


def test_prompt_modes_drop_the_right_views_at_the_configured_rates(seqs):
  weights = dict(both=0.4, cur_only=0.2, src_only=0.2, none=0.2)
  cfg = _cfg(prompt_modes=weights, image_hw=(12, 16), flip_prob=0.0)
  counts = np.zeros(4)
  for seed in range(300):
    s = _sample(seqs["moving"], cfg, seed)
    mode = prompt_modes.PROMPT_MODES[int(s["meta_prompt_mode"])]
    counts[int(s["meta_prompt_mode"])] += 1
    has = (s["prompt"] > 0).any(axis=(-1, -2)).any(axis=0)
    np.testing.assert_array_equal(has, prompt_modes.view_keep_mask(mode, 3))
    np.testing.assert_array_equal(s["meta_avail"], prompt_modes.view_keep_mask(mode, 3))
  # Binomial std at n=300 is <= 0.029: 3.5 sigma.
  np.testing.assert_allclose(counts / 300, [0.4, 0.2, 0.2, 0.2], atol=0.1)
  assert int(_sample(seqs["moving"], _cfg(prompt_modes=dict(none=1.0)), 0, train=False)[
      "meta_prompt_mode"]) == 0  # eval: always 'both'


def test_old_prompt_availability_maps_to_modes():
  cfg = config_lib.default_data_config()
  assert config_lib.resolve_prompt_modes(cfg) == dict(both=0.5, cur_only=0.25, src_only=0.25,
                                                      none=0.0)
  cfg.prompt_availability = (0.2, 0.3, 0.5)
  assert config_lib.resolve_prompt_modes(cfg) == dict(both=0.2, cur_only=0.3, src_only=0.5,
                                                      none=0.0)
  cfg.prompt_modes.none = 0.2
  with pytest.raises(ValueError, match="prompt_availability.*prompt_modes"):
    config_lib.resolve_prompt_modes(cfg)


# ------------------------------------------------------------------------------------------
# Stereo failures
# ------------------------------------------------------------------------------------------


def test_static_failure_makes_every_source_a_copy_of_its_reference(seqs):
  stereo = dict(static_prob=1.0, pose_scale_prob=0.0, pose_scale_range=0.3)
  cfg = _cfg(stereo_failure=stereo)
  cfg.color_aug.enabled = True
  for seed, mode in ((0, "both"), (1, "src_only")):
    cfg.prompt_modes = {mode: 1.0}
    s = _sample(seqs["moving"], cfg, seed)
    assert int(s["meta_stereo_failure"]) == transforms.STEREO_FAILURES.index("static")
    for key in ("images", "K", "cam_T_world"):
      np.testing.assert_array_equal(s[key][:, 1:], np.broadcast_to(s[key][:, :1],
                                                                   s[key][:, 1:].shape))
    ref_prompt = _sample(seqs["moving"], _cfg(stereo_failure=stereo, prompt_modes=dict(
        both=1.0)), seed)["prompt"][:, 0]
    np.testing.assert_array_equal(s["prompt"][:, 1], ref_prompt)  # copied, then the mode
    assert (s["prompt"][:, 0] > 0).any() == (mode == "both")


def test_pose_scale_failure_scales_source_translations_only(seqs):
  frames = _frames(seqs["moving"])
  raw = np.array([[f["cam_T_world"] for f in row] for row in frames], np.float64)
  raw_rel = raw[:, :1] @ cameras.invert_pose(raw[:, 1:])       # ref_T_src
  scales = []
  for seed in range(8):
    cfg = _cfg(flip_prob=0.0, stereo_failure=dict(static_prob=0.0, pose_scale_prob=1.0,
                                                  pose_scale_range=0.3))
    s = _sample(seqs["moving"], cfg, seed)
    assert int(s["meta_stereo_failure"]) == transforms.STEREO_FAILURES.index("pose_scale")
    pose = s["cam_T_world"].astype(np.float64)
    rel = pose[:, :1] @ cameras.invert_pose(pose[:, 1:])
    ratio = np.linalg.norm(rel[..., :3, 3], axis=-1) / np.linalg.norm(raw_rel[..., :3, 3],
                                                                      axis=-1)
    np.testing.assert_allclose(ratio, ratio[0, 0], rtol=2e-5)   # one factor per clip
    np.testing.assert_allclose(rel[..., :3, 3], ratio[0, 0] * raw_rel[..., :3, 3], atol=2e-5)
    np.testing.assert_allclose(rel[..., :3, :3], raw_rel[..., :3, :3], atol=2e-6)
    # Reference poses are untouched (relative to frame 0's reference).
    np.testing.assert_allclose(pose[:, 0], _recentred(raw)[:, 0], atol=2e-5)
    scales.append(ratio[0, 0])
    # Prompts and images are those of the unscaled clip (range 0 keeps the draws, scale 1).
    cfg.stereo_failure.pose_scale_range = 0.0
    same = _sample(seqs["moving"], cfg, seed)
    np.testing.assert_allclose(same["cam_T_world"], _recentred(raw), atol=2e-5)
    for key in ("prompt", "images", "K"):
      np.testing.assert_array_equal(s[key], same[key])
  assert 0.7 <= min(scales) < 0.95 and 1.05 < max(scales) <= 1.3


def test_stereo_failure_rates_follow_one_uniform(seqs):
  rng = np.random.default_rng(0)
  cfg = config_lib.default_data_config().stereo_failure
  cfg.update(static_prob=0.15, pose_scale_prob=0.25)
  draws = [transforms.draw_stereo_failure(rng, cfg)[0] for _ in range(4000)]
  rates = [np.mean([d == f for d in draws]) for f in transforms.STEREO_FAILURES]
  np.testing.assert_allclose(rates, [0.6, 0.15, 0.25], atol=0.025)
  off = config_lib.default_data_config().stereo_failure
  state = rng.bit_generator.state
  assert transforms.draw_stereo_failure(rng, off) == ("none", 1.0)
  assert rng.bit_generator.state == state  # off: no draw


# ------------------------------------------------------------------------------------------
# Far-range prompt cut
# ------------------------------------------------------------------------------------------


def test_cut_prompt_range_matches_the_numpy_quantile():
  rng = np.random.default_rng(0)
  prompt = np.where(rng.random((2, 3, 8, 8)) < 0.3, rng.uniform(1, 80, (2, 3, 8, 8)), 0.0
                    ).astype(np.float32)
  pool = prompt[:, 0]
  cut, limit = transforms.cut_prompt_range(prompt, pool, 0.7, 16)
  assert limit == pytest.approx(np.quantile(pool[pool > 0].astype(np.float64), 0.7))
  np.testing.assert_array_equal(cut, np.where(prompt > limit, 0, prompt))
  few = np.zeros_like(pool)
  few.reshape(-1)[:15] = 5.0
  same, none = transforms.cut_prompt_range(prompt, few, 0.7, 16)
  assert none is None and np.array_equal(same, prompt)


def test_range_cut_zeroes_every_view_above_a_reference_quantile(seqs):
  cuts = 0
  for seed in range(6):
    cut_cfg = dict(prob=1.0, q_range=(0.5, 1.0), min_samples=16)
    s = _sample(seqs["moving"], _cfg(prompt_range_cut=cut_cfg, prompt_modes=dict(both=1.0)),
                seed)
    # The same draws without a cut (min_samples unreachable).
    full = _sample(seqs["moving"], _cfg(prompt_range_cut={**cut_cfg, "min_samples": 10**9},
                                        prompt_modes=dict(both=1.0)), seed)
    limit = s["prompt"].max()
    np.testing.assert_array_equal(s["prompt"], np.where(full["prompt"] > limit, 0,
                                                         full["prompt"]))
    ref = full["prompt"][:, 0]
    kept = (ref[ref > 0] <= limit).mean()
    assert kept >= 0.5 - 1e-6
    cuts += int((full["prompt"] > limit).any())
  assert cuts >= 4


# ------------------------------------------------------------------------------------------
# Depth-range rule
# ------------------------------------------------------------------------------------------


def test_mixed_depth_range_rule(seqs):
  def sample(gt_prob, seed, **kw):
    cfg = _cfg(**kw)
    cfg.depth_range.train = "mixed"
    cfg.depth_range.train_gt_prob = gt_prob
    return _sample(seqs["moving"], cfg, seed)

  gt, prompt = transforms.RANGE_RULES.index("gt"), transforms.RANGE_RULES.index("prompt")
  for seed in range(3):
    s = sample(0.0, seed, prompt_modes=dict(cur_only=1.0))
    assert int(s["meta_range_rule"]) == prompt
    # The test-time range of the prompts the model sees (after the mode).
    np.testing.assert_array_equal(s["depth_range"], transforms.prompt_depth_range(
        s["prompt"][s["view_valid"]], (0.5, 250.0), (0.5, 100.0)))
    s = sample(1.0, seed)
    valid = s["depth"][s["depth"] > 0]
    assert int(s["meta_range_rule"]) == gt
    assert 0.5 * valid.min() <= s["depth_range"][0] <= valid.min()
    assert valid.max() <= s["depth_range"][1] <= 2 * valid.max()
    # No prompt left (mode none): the GT rule, not the fixed range.
    s = sample(0.0, seed, prompt_modes=dict(none=1.0))
    assert int(s["meta_range_rule"]) == gt and s["depth_range"][1] >= valid.max() * 0.9
  rules = [int(sample(0.5, seed, image_hw=(12, 16))["meta_range_rule"]) for seed in range(200)]
  assert 0.38 < np.mean(np.array(rules) == gt) < 0.62
  with pytest.raises(ValueError, match="depth_range.eval='mixed'"):
    cfg = _cfg()
    cfg.depth_range.eval = "mixed"
    _sample(seqs["moving"], cfg, 0, train=False)


def test_everything_on_is_deterministic_per_seed(seqs):
  cfg = _cfg(stereo_failure=dict(static_prob=0.15, pose_scale_prob=0.25, pose_scale_range=0.3),
             prompt_range_cut=dict(prob=0.5, q_range=(0.5, 1.0), min_samples=16),
             prompt_modes=dict(both=0.4, cur_only=0.2, src_only=0.2, none=0.2))
  cfg.color_aug.enabled = True
  cfg.depth_range.train = "mixed"
  a, b, c = (_sample(seqs["moving"], cfg, s, prompt="synthesize") for s in (4, 4, 5))
  for key in a:
    np.testing.assert_array_equal(a[key], b[key])
  assert not np.array_equal(a["images"], c["images"])


def test_prompt_rule_without_prompts_takes_the_pose_heuristic(seqs):
  """`depth_range.no_prompt='heuristic'`: a clip whose mode removes every prompt gets the
  heuristic range evaluation's 'auto' rule gives it (not the fixed fallback)."""
  from drivemvs_jax.data import depth_ranges  # pylint: disable=g-import-not-at-top
  cfg = _cfg(prompt_modes=dict(none=1.0))
  cfg.depth_range.train = "prompt"
  cfg.depth_range.no_prompt = "heuristic"
  sample = _sample(seqs["moving"], cfg, 3)
  assert not np.any(sample["prompt"] > 0)
  expected, rule = depth_ranges.heuristic_clip_range(
      sample["K"], sample["cam_T_world"], sample["view_valid"], sample["images"].shape[-2],
      tuple(cfg.depth_range.fixed))
  assert rule == "heuristic"
  np.testing.assert_allclose(sample["depth_range"], expected, rtol=1e-5)
  assert transforms.RANGE_RULES[int(sample["meta_range_rule"])] == "heuristic"
  cfg.depth_range.no_prompt = "fixed"
  np.testing.assert_array_equal(_sample(seqs["moving"], cfg, 3)["depth_range"],
                                cfg.depth_range.fixed)
