"""Prompts given as sparse depth images (CLIP/prompt/NNNNNN.png) instead of LiDAR points: the
clip reader delivers them, build_sample resamples them as their returns would project."""

import numpy as np
import pytest

from drivemvs_jax.data import clip_folder
from drivemvs_jax.data import config as config_lib
from drivemvs_jax.data import sources
from drivemvs_jax.data import transforms
from drivemvs_jax.data.sources import base
from drivemvs_jax.geometry import lidar as lidar_lib

OUT_HW = (12, 16)
IN_HW = (24, 32)  # exactly twice OUT_HW: the eval crop is the whole image
CAM_T_LIDAR = np.array([[0.0, -1.0, 0.0, 0.05], [0.0, 0.0, -1.0, -0.3], [1.0, 0.0, 0.0, -0.2],
                        [0.0, 0.0, 0.0, 1.0]])


def _reference_resample(depth, box, out_hw):
  """Brute force in float64: each output pixel is the minimum over the input pixels whose
  centres fall inside it, mapped by the crop and scale of `crop_resize_K`."""
  x0, y0, w, h = box
  out = np.zeros(out_hw)
  for r in range(y0, y0 + h):
    for c in range(x0, x0 + w):
      if depth[r, c] <= 0:
        continue
      i = int(np.floor((r - y0 + 0.5) * out_hw[0] / h))
      j = int(np.floor((c - x0 + 0.5) * out_hw[1] / w))
      if out[i, j] == 0 or depth[r, c] < out[i, j]:
        out[i, j] = depth[r, c]
  return out


@pytest.mark.parametrize("seed", range(4))
def test_sparse_resample_is_min_pooling_of_returns_never_interpolation(seed):
  rng = np.random.default_rng(seed)
  hw = tuple(int(v) for v in rng.integers(10, 40, 2))
  depth = np.where(rng.uniform(size=hw) < 0.3, rng.uniform(1, 90, hw), 0).astype(np.float32)
  out_hw = tuple(int(v) for v in rng.integers(4, 50, 2))  # shrinking and growing
  box = transforms.crop_box(hw, out_hw, rng, (0.5, 1.0))
  got = transforms.crop_resize_sparse(depth, box, out_hw)
  assert got.dtype == np.float32 and got.shape == out_hw, seed
  np.testing.assert_array_equal(got, _reference_resample(depth.astype(np.float64), box, out_hw),
                                err_msg=f"seed {seed}")
  # Every value is one of the input's returns: nothing blurred between returns and holes.
  assert np.isin(got[got > 0], depth[depth > 0]).all(), seed


def _lidar_frames(rng, num):
  """Random LiDAR sweeps in front of the camera and poses moving forward."""
  K = np.array([[20.0, 0, 16.0], [0, 20.0, 12.0], [0, 0, 1]])
  frames = []
  for i in range(num):
    pose = np.eye(4)
    pose[:3, 3] = [0.1 * i, 0.0, -1.0 * i]  # cam_T_world
    pts = np.stack([rng.uniform(2, 60, 400), rng.uniform(-30, 30, 400),
                    rng.uniform(-3, 3, 400)], -1)
    frames.append({"image": rng.integers(0, 256, IN_HW + (3,), dtype=np.uint8), "K": K,
                   "cam_T_world": pose, "lidar_points": pts.astype(np.float32),
                   "cam_T_lidar": CAM_T_LIDAR})
  return frames


def _eval_sample(seq, beams=0):
  cfg = config_lib.default_data_config()
  cfg.image_hw = OUT_HW
  source_cfg = config_lib.source_config("clip", prompt="auto", beams=beams)
  frames = [[seq.frame(1), seq.frame(0), seq.frame(2)]]
  return transforms.build_sample(frames, np.ones((1, 3), bool), cfg, source_cfg,
                                 np.random.default_rng(0), False, 64)


def test_prompt_pngs_give_the_prompts_of_the_lidar_they_came_from(tmp_path):
  """Sweeps projected into the full-size images and stored as prompt/ PNGs give, at half the
  resolution, the prompts the sweeps give projected there (within the PNG's 1/512 m)."""
  seed = 7
  rng = np.random.default_rng(seed)
  lidar_frames = _lidar_frames(rng, 3)
  image_frames = []
  for fr in lidar_frames:
    prompt = lidar_lib.lidar_to_prompt(fr["lidar_points"], fr["cam_T_lidar"], fr["K"], IN_HW)
    assert (prompt > 0).sum() > 30, seed
    image_frames.append({k: fr[k] for k in ("image", "K", "cam_T_world")}
                        | {"prompt_depth": prompt})
  lidar_seq = clip_folder.read_clip(clip_folder.write_clip(tmp_path / "lidar", lidar_frames))
  image_root = clip_folder.write_clip(tmp_path / "prompt", image_frames)
  image_seq = clip_folder.read_clip(image_root, check_files=True)
  assert image_seq.has_prompt and not image_seq.has_lidar
  assert clip_folder.summary_line(image_seq).endswith("prompt images")
  assert sorted(p.name for p in (image_root / "prompt").iterdir()) == [
      "000000.png", "000001.png", "000002.png"]

  from_lidar, from_images = _eval_sample(lidar_seq), _eval_sample(image_seq)
  assert (from_lidar["prompt"] > 0).sum(axis=(-1, -2)).min() > 20, seed  # every view has some
  np.testing.assert_array_equal(from_images["prompt"] > 0, from_lidar["prompt"] > 0,
                                err_msg=f"seed {seed}")
  np.testing.assert_allclose(from_images["prompt"], from_lidar["prompt"], rtol=0,
                             atol=0.5 / 256 + 1e-5, err_msg=f"seed {seed}")
  np.testing.assert_allclose(from_images["depth_range"], from_lidar["depth_range"], rtol=1e-3)
  # The clip source hands the pipeline the same images.
  seq = sources.open_source(config_lib.source_config("clip", root=str(image_root)), "eval")[0]
  np.testing.assert_array_equal(seq.frame(2)["prompt_depth"], image_seq.prompt(2))


def test_beam_downsampling_of_prompt_images_says_it_is_not_available(tmp_path):
  rng = np.random.default_rng(0)
  frames = [{k: fr[k] for k in ("image", "K", "cam_T_world")}
            | {"prompt_depth": np.where(rng.uniform(size=IN_HW) < 0.1, 10.0, 0.0)}
            for fr in _lidar_frames(rng, 3)]
  seq = clip_folder.read_clip(clip_folder.write_clip(tmp_path / "c", frames))
  with pytest.raises(base.DataError, match="beam downsampling is not available for prompt "
                     r"depth images \(prompt/ has no scan lines\)"):
    _eval_sample(seq, beams=16)
  assert (_eval_sample(seq, beams=0)["prompt"] > 0).any()


def test_training_crops_keep_prompt_values(tmp_path):
  """Random crops, flips and the training draws: every prompt value is one of the image's."""
  rng = np.random.default_rng(3)
  values = rng.uniform(1, 50, IN_HW).astype(np.float32)
  frames = [{k: fr[k] for k in ("image", "K", "cam_T_world")}
            | {"prompt_depth": np.where(rng.uniform(size=IN_HW) < 0.2, values, 0.0),
               "depth": values} for fr in _lidar_frames(rng, 3)]
  seq = clip_folder.read_clip(clip_folder.write_clip(tmp_path / "c", frames))
  cfg = config_lib.default_data_config()
  cfg.image_hw = (10, 15)
  source_cfg = config_lib.source_config("clip", prompt="auto")
  stored = np.concatenate([seq.prompt(i).reshape(-1) for i in range(3)])
  for seed in range(3):
    sample = transforms.build_sample([[seq.frame(1), seq.frame(0), seq.frame(2)]],
                                     np.ones((1, 3), bool), cfg, source_cfg,
                                     np.random.default_rng(seed), True)
    prompt = sample["prompt"]
    assert np.isin(prompt[prompt > 0], stored[stored > 0]).all(), seed


def test_prompt_folder_errors_name_the_file(tmp_path):
  rng = np.random.default_rng(1)
  frames = [{k: fr[k] for k in ("image", "K", "cam_T_world")}
            | {"prompt_depth": np.full(IN_HW, 5.0)} for fr in _lidar_frames(rng, 2)]
  root = clip_folder.write_clip(tmp_path / "c", frames)
  import cv2  # pylint: disable=g-import-not-at-top
  cv2.imwrite(str(root / "prompt" / "000001.png"), np.zeros(IN_HW, np.uint8))
  with pytest.raises(clip_folder.ClipFormatError,
                     match=r"prompt/000001\.png: expected a single-channel uint16 prompt PNG"):
    clip_folder.read_clip(root, check_files=True)
  cv2.imwrite(str(root / "prompt" / "000001.png"), np.zeros((4, 4), np.uint16))
  with pytest.raises(clip_folder.ClipFormatError, match=r"000001\.png: prompt size \(4, 4\)"):
    clip_folder.read_clip(root, check_files=True)
  (root / "prompt" / "000001.png").unlink()
  with pytest.raises(clip_folder.ClipFormatError, match=r"prompt: frame count mismatch"):
    clip_folder.read_clip(root)
