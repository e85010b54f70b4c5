"""Source-view selection (MVSAnywhere / DVMVS keyframe rule) and clip generation."""

import numpy as np

from drivemvs_jax.data import config as config_lib
from drivemvs_jax.data import tuples


def _straight(num_frames, step):
  """cam_T_world of a camera driving along +z at `step` m per frame."""
  poses = np.tile(np.eye(4), (num_frames, 1, 1))
  poses[:, 2, 3] = -step * np.arange(num_frames)
  return poses


def _rot_y(angle):
  c, s = np.cos(angle), np.sin(angle)
  pose = np.eye(4)
  pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
  return pose


def test_pose_distance_closed_forms():
  a = np.eye(4)
  b = np.eye(4)
  b[:3, 3] = [0.3, -0.4, 0.0]
  combined, rot, trans = tuples.pose_distance(a, b)
  np.testing.assert_allclose([combined, rot, trans], [0.5, 0.0, 0.5], atol=1e-12)
  theta = 0.3
  combined, rot, trans = tuples.pose_distance(a, _rot_y(theta))
  expect = np.sqrt(2 * (1 - (1 + 2 * np.cos(theta)) / 3))
  np.testing.assert_allclose([combined, rot, trans], [expect, expect, 0.0], atol=1e-12)


def test_driving_picks_nearest_keyframes():
  cfg = config_lib.default_data_config().tuples
  poses = _straight(30, 1.0)  # 1 m/frame: t >> optimal_t, so the nearest frames win
  ids, valid = tuples.select_sources(poses, 10, 2, cfg)
  assert sorted(ids.tolist()) == [9, 11] and valid.all()
  cfg.use_future = False
  ids, _ = tuples.select_sources(poses, 10, 3, cfg)
  assert ids.tolist() == [9, 8, 7]  # sorted by pose distance


def test_keyframe_rule_skips_near_duplicates():
  cfg = config_lib.default_data_config().tuples
  poses = _straight(20, 0.5)
  poses[11] = poses[10].copy()
  poses[11, 2, 3] -= 0.01        # 1 cm from the reference: not a keyframe
  poses[9] = poses[8].copy()     # duplicate of frame 8: only one of them is a keyframe
  ids, valid = tuples.select_sources(poses, 10, 3, cfg)
  assert valid.all()
  assert 11 not in ids.tolist()
  assert not {8, 9} <= set(ids.tolist())
  # The penalty prefers t near 0.15 m over farther frames (closed form, REFERENCE §12.2).
  pen = tuples.dvmvs_penalty(np.zeros(3), np.array([0.05, 0.15, 0.5]))
  np.testing.assert_allclose(pen, [5 * 0.1 ** 2, 0.0, 0.35 ** 2])


def test_ego_static_still_gives_tuples_and_short_sequences_pad():
  cfg = config_lib.default_data_config().tuples
  static = np.tile(np.eye(4), (6, 1, 1))
  ids, valid = tuples.select_sources(static, 3, 2, cfg)
  assert valid.all() and sorted(ids.tolist()) == [2, 4]  # nearest frames fill in
  clips = tuples.make_clips(static, 2, 2, 1, 1, cfg)
  assert len(clips) == 5 and all(c.src_valid.all() for c in clips)
  # Two frames, four sources: one real source, three padding views (valid False, id = ref).
  ids, valid = tuples.select_sources(_straight(2, 1.0), 0, 4, cfg)
  assert ids.tolist() == [1, 0, 0, 0] and valid.tolist() == [True, False, False, False]
  cfg.pad_with_nonkeyframes = False
  _, valid = tuples.select_sources(static, 3, 2, cfg)
  assert not valid.any()


def test_make_clips_strides_and_view_layout():
  poses = _straight(12, 1.0)
  clips = tuples.make_clips(poses, frames_per_clip=3, num_sources=2, frame_stride=2,
                            clip_step=3, cfg=None)
  assert [c.ref_ids.tolist() for c in clips] == [[0, 2, 4], [3, 5, 7], [6, 8, 10]]
  view_ids = clips[1].view_ids()
  assert view_ids.shape == (3, 3) and view_ids[:, 0].tolist() == [3, 5, 7]
  assert clips[1].view_valid().shape == (3, 3) and clips[1].view_valid()[:, 0].all()
  assert tuples.make_clips(poses[:4], 3, 2, 2, 1) == []  # too short for one clip
