"""The clip folder format: round trip, validator errors, and the synthetic exporter CLI."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from drivemvs_jax.data import clip_folder
from drivemvs_jax.data.clip_folder import ClipFormatError

HW = (12, 16)


def _frames(n=3, seed=0, per_frame_k=False):
  rng = np.random.default_rng(seed)
  cam_T_lidar = np.eye(4)
  cam_T_lidar[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
  cam_T_lidar[:3, 3] = [0.0, -0.08, -0.27]
  frames = []
  for i in range(n):
    angle = 0.1 * i
    pose = np.eye(4)
    c, s = np.cos(angle), np.sin(angle)
    pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    pose[:3, 3] = [0.3 * i, -0.1, 2.0 * i]
    f = 10.0 + (i if per_frame_k else 0)
    frames.append({
        "image": rng.integers(0, 256, HW + (3,), dtype=np.uint8),
        "K": np.array([[f, 0, 8.0], [0, f, 6.0], [0, 0, 1.0]]),
        "cam_T_world": pose,
        "depth": np.where(rng.uniform(size=HW) < 0.2, 0.0, rng.uniform(0.5, 200.0, HW)),
        "sky": rng.uniform(size=HW) < 0.3,
        "lidar_points": rng.normal(0, 10, (50, 4)).astype(np.float32),
        "cam_T_lidar": cam_T_lidar,
        "condition": ["day", "rain", "dark"][i % 3],
    })
  return frames


@pytest.fixture
def clip(tmp_path):
  frames = _frames()
  root = clip_folder.write_clip(tmp_path / "clip", frames, metadata={"seed": 7})
  return root, frames


def test_round_trip(clip):
  root, frames = clip
  seq = clip_folder.read_clip(root, check_files=True)
  assert len(seq) == 3 and seq.image_hw == HW and seq.metadata["seed"] == 7
  assert seq.has_depth and seq.has_lidar and seq.has_sky
  for i, ref in enumerate(frames):
    fr = seq.frame(i)
    np.testing.assert_array_equal(fr["image"], ref["image"])
    np.testing.assert_array_equal(fr["K"], ref["K"])
    np.testing.assert_allclose(fr["cam_T_world"], ref["cam_T_world"], atol=1e-7)
    # uint16 PNG at 256 per metre: half a quantum of error, 0 stays invalid.
    assert fr["depth"].dtype == np.float32
    np.testing.assert_allclose(fr["depth"], ref["depth"], atol=0.5 / 256 + 1e-6)
    np.testing.assert_array_equal(fr["depth"] == 0, ref["depth"] == 0)
    np.testing.assert_array_equal(fr["sky"], ref["sky"])
    np.testing.assert_array_equal(fr["lidar_points"], ref["lidar_points"])
    np.testing.assert_allclose(fr["cam_T_lidar"], ref["cam_T_lidar"], atol=1e-9)
    assert fr["condition"] == ref["condition"]
  # The file holds world_T_cam (KITTI odometry style), 12 numbers per line.
  first = np.array(open(root / "poses.txt").readline().split(), float).reshape(3, 4)
  np.testing.assert_allclose(first, np.linalg.inv(frames[0]["cam_T_world"])[:3], atol=1e-7)
  assert len(open(root / "intrinsics.txt").read().split("\n")) == 2  # one shared line


def test_per_frame_intrinsics_and_optional_parts(tmp_path):
  frames = _frames(per_frame_k=True)
  for f in frames:
    for key in ("depth", "sky", "lidar_points", "condition"):
      del f[key]
  root = clip_folder.write_clip(tmp_path / "c", frames)
  seq = clip_folder.read_clip(root)
  assert not (seq.has_depth or seq.has_lidar or seq.has_sky) and seq.conditions is None
  assert set(seq.frame(2)) == {"index", "image", "K", "cam_T_world"}
  assert seq.frame(2)["K"][0, 0] == 12.0
  with pytest.raises(IndexError):
    seq.frame(3)


def test_write_refuses_existing_and_inconsistent(tmp_path, clip):
  root, frames = clip
  with pytest.raises(FileExistsError):
    clip_folder.write_clip(root, frames)
  clip_folder.write_clip(root, frames[:2], overwrite=True)  # stale frame 2 removed
  assert len(clip_folder.read_clip(root, check_files=True)) == 2
  mixed = _frames()
  del mixed[1]["depth"]
  with pytest.raises(ValueError, match="optional keys"):
    clip_folder.write_clip(tmp_path / "mixed", mixed)


def _expect(root, match):
  with pytest.raises(ClipFormatError, match=match):
    clip_folder.validate_clip(root)


def test_missing_clip_json(clip):
  root, _ = clip
  (root / "clip.json").unlink()
  _expect(root, r"clip\.json: missing")


def test_wrong_format(clip):
  root, _ = clip
  meta = json.loads((root / "clip.json").read_text())
  meta["format"] = "something/2"
  (root / "clip.json").write_text(json.dumps(meta))
  _expect(root, r"clip\.json.*\"format\" must be \"drivemvs-clip/1\"")


def test_frame_count_mismatch_images(clip):
  root, _ = clip
  (root / "images" / "000001.png").unlink()
  _expect(root, r"images: frame count mismatch.*missing \['000001'\]")


def test_frame_count_mismatch_poses(clip):
  root, _ = clip
  lines = (root / "poses.txt").read_text().splitlines()
  (root / "poses.txt").write_text("\n".join(lines[:2]) + "\n")
  _expect(root, r"poses\.txt: frame count mismatch: expected 3 lines")


def test_malformed_line(clip):
  root, _ = clip
  lines = (root / "poses.txt").read_text().splitlines()
  lines[1] = " ".join(lines[1].split()[:11])
  (root / "poses.txt").write_text("\n".join(lines) + "\n")
  _expect(root, r"poses\.txt:2: expected 12 numbers")
  (root / "intrinsics.txt").write_text("10 10 eight 6\n")
  _expect(root, r"intrinsics\.txt:1: not a number")


def test_non_finite_pose(clip):
  root, _ = clip
  lines = (root / "poses.txt").read_text().splitlines()
  parts = lines[2].split()
  parts[3] = "nan"
  lines[2] = " ".join(parts)
  (root / "poses.txt").write_text("\n".join(lines) + "\n")
  _expect(root, r"poses\.txt:3: non-finite")


def test_lidar_without_calibration(clip):
  root, _ = clip
  (root / "cam_T_lidar.txt").unlink()
  _expect(root, r"cam_T_lidar\.txt: missing; it is required when lidar/ exists")


def test_truncated_image(clip):
  root, _ = clip
  path = root / "images" / "000002.png"
  data = path.read_bytes()
  path.write_bytes(data[: len(data) // 2])
  _expect(root, r"000002\.png: truncated")
  path.write_bytes(b"not an image at all")
  _expect(root, r"000002\.png")


def test_empty_lidar_file(clip):
  root, _ = clip
  np.save(root / "lidar" / "000001.npy", np.zeros((0, 4), np.float32))
  _expect(root, r"000001\.npy: empty LiDAR file")


def test_wrong_image_size_and_depth_dtype(clip):
  root, _ = clip
  cv2.imwrite(str(root / "images" / "000000.png"), np.zeros((5, 5, 3), np.uint8))
  with pytest.raises(ClipFormatError, match=r"000000\.png: image size"):
    clip_folder.read_clip(root)
  root2 = root
  cv2.imwrite(str(root2 / "images" / "000000.png"), np.zeros(HW + (3,), np.uint8))
  cv2.imwrite(str(root2 / "depth" / "000001.png"), np.zeros(HW, np.uint8))
  _expect(root2, r"depth/000001\.png: expected a single-channel uint16")


def test_exporter_cli_writes_valid_clips(tmp_path):
  from drivemvs_jax.data.synthetic import __main__ as cli
  out = tmp_path / "export"
  assert cli.main(["export", "--out", str(out), "--clips", "2", "--frames", "2", "--size",
                   "24x32", "--seed", "5", "--condition", "rain", "--quiet"]) == 0
  for c in range(2):
    seq = clip_folder.read_clip(out / f"clip_{c:06d}", check_files=True)
    assert len(seq) == 2 and seq.image_hw == (24, 32) and seq.conditions == ["rain", "rain"]
    assert seq.metadata["seed"] == 5 + c and seq.has_lidar and seq.has_depth and seq.has_sky
    sheet = cv2.imread(str(out / f"clip_{c:06d}.png"))
    assert sheet is not None and sheet.shape[1] > 3 * 32
  # Depth survives the format within its quantisation.
  from drivemvs_jax.data.synthetic import SyntheticSequence
  ref = SyntheticSequence(5, "rain", num_frames=2, image_hw=(24, 32), with_lidar=False).frame(1)
  got = clip_folder.read_clip(out / "clip_000000").frame(1)
  np.testing.assert_allclose(got["depth"], ref["depth"], atol=0.5 / 256 + 1e-4)
  np.testing.assert_array_equal(got["image"], ref["image"])
  with pytest.raises(SystemExit):
    cli.main(["export", "--out", str(out), "--size", "24by32"])


def _check_cli(*args):
  return subprocess.run([sys.executable, "-m", "drivemvs_jax.data.clip_folder", *map(str, args)],
                        capture_output=True, text=True, timeout=120)


def test_check_cli_prints_one_line_summary_or_error(clip):
  root, _ = clip
  proc = _check_cli("--check", root)
  assert proc.returncode == 0, proc.stderr[-2000:]
  assert proc.stdout == (f"{root}: ok: 3 frames, 12x16, 10 fps, lidar, depth, sky, "
                         "conditions\n")
  assert proc.stderr == ""  # (no runpy double-import warning either)
  # A problem only decoding finds: the summary line is not printed, the error names the file.
  (root / "depth" / "000001.png").write_bytes(b"not a png")
  proc = _check_cli("--check", root)
  assert proc.returncode == 2 and proc.stdout == ""
  assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
  assert proc.stderr.startswith("python -m drivemvs_jax.data.clip_folder: error: "
                                f"{root / 'depth' / '000001.png'}"), proc.stderr
  # Without arguments it says what it needs instead of doing nothing.
  proc = _check_cli()
  assert proc.returncode == 2 and "--check" in proc.stderr.strip().splitlines()[-1]

