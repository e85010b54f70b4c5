"""Export DDAD scenes to clip folders (DESIGN §8) with TRI's `dgp` toolkit (optional extra).

  python -m drivemvs_jax.data.export_ddad --ddad_json /data/ddad_train_val/ddad.json \
      --split val --camera CAMERA_01 --out /data/ddad_clips

One clip folder per scene: the camera's images, intrinsics and world_T_cam poses, the
`lidar` datum's points in the LiDAR frame with `cam_T_lidar`, and no dense depth (DDAD's
ground truth is the LiDAR; read with source `reader='ddad', gt='lidar', beams=16`). Needs
`pip install dgp` (github.com/TRI-ML/dgp); without it the script says so and exits.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

from drivemvs_jax.data import clip_folder


def _pose_matrix(pose) -> np.ndarray:
  return np.asarray(pose.matrix, np.float64)


def export(ddad_json: str, split: str, camera: str, out: str, max_scenes: int = 0) -> int:
  """Writes one clip folder per scene under `out`; returns the number of clips."""
  try:
    from dgp.datasets import SynchronizedSceneDataset  # pylint: disable=g-import-not-at-top
  except ImportError as e:
    raise SystemExit("export_ddad needs TRI's dgp toolkit (pip install dgp); " + str(e))
  dataset = SynchronizedSceneDataset(ddad_json, split=split, datum_names=(camera, "lidar"),
                                     generate_depth_from_datum=None)
  scenes: dict[int, list] = {}
  for idx in range(len(dataset)):
    scene_idx = dataset.dataset_item_index[idx][0]
    scenes.setdefault(scene_idx, []).append(idx)
  count = 0
  for scene_idx, items in sorted(scenes.items()):
    if max_scenes and count >= max_scenes:
      break
    frames = []
    for idx in items:
      sample = dataset[idx][0] if isinstance(dataset[idx], (list, tuple)) else dataset[idx]
      cam = next(d for d in sample if d["datum_name"] == camera)
      lid = next(d for d in sample if d["datum_name"] == "lidar")
      world_T_cam = _pose_matrix(cam["pose"])
      world_T_lidar = _pose_matrix(lid["pose"])
      frames.append({
          "image": np.asarray(cam["rgb"].convert("RGB")), "K": np.asarray(cam["intrinsics"]),
          "cam_T_world": np.linalg.inv(world_T_cam),
          "lidar_points": np.asarray(lid["point_cloud"], np.float32)[:, :3],
          "cam_T_lidar": np.linalg.inv(world_T_cam) @ world_T_lidar,
      })
    # One calibration per clip: DDAD's extrinsics are fixed per scene.
    for f in frames:
      f["cam_T_lidar"] = frames[0]["cam_T_lidar"]
    clip_folder.write_clip(pathlib.Path(out) / f"{scene_idx:06d}_{camera}", frames,
                           metadata={"source": "ddad", "split": split, "camera": camera})
    count += 1
  return count


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--ddad_json", required=True)
  parser.add_argument("--split", default="val")
  parser.add_argument("--camera", default="CAMERA_01")
  parser.add_argument("--out", required=True)
  parser.add_argument("--max_scenes", type=int, default=0)
  args = parser.parse_args(argv)
  n = export(args.ddad_json, args.split, args.camera, args.out, args.max_scenes)
  print(f"wrote {n} clip folders to {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
