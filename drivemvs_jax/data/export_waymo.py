"""Export Waymo Open Dataset (v1 TFRecord) segments to clip folders (optional extra).

  python -m drivemvs_jax.data.export_waymo --tfrecords /data/waymo/val/*.tfrecord \
      --camera FRONT --out /data/waymo_clips

One clip folder per segment: the camera's JPEG images, intrinsics, world_T_cam poses
(vehicle pose @ camera extrinsic, converted from Waymo's camera axes x forward, y left, z up
to OpenCV), and the TOP LiDAR's first-return points in the vehicle frame with cam_T_lidar.
Read with source `reader='waymo', gt='lidar', beams=8` (the paper's 8-beam prompts of the
64-beam TOP LiDAR). Needs `pip install waymo-open-dataset-tf-2-12-0` and TensorFlow; without
them the script says so and exits.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import cv2
import numpy as np

from drivemvs_jax.data import clip_folder

# Waymo camera frame (x forward, y left, z up) -> OpenCV (x right, y down, z forward).
CV_T_WAYMO_CAM = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]])


def export(tfrecords: list[str], camera: str, out: str) -> int:
  """Writes one clip folder per segment; returns the number written."""
  try:
    import tensorflow as tf  # pylint: disable=g-import-not-at-top
    from waymo_open_dataset import dataset_pb2  # pylint: disable=g-import-not-at-top
    from waymo_open_dataset.utils import frame_utils  # pylint: disable=g-import-not-at-top
  except ImportError as e:
    raise SystemExit("export_waymo needs tensorflow and waymo-open-dataset; " + str(e))
  cam_id = dataset_pb2.CameraName.Name.Value(camera)
  count = 0
  for path in tfrecords:
    frames, name = [], pathlib.Path(path).stem
    for data in tf.data.TFRecordDataset(path, compression_type=""):
      frame = dataset_pb2.Frame()
      frame.ParseFromString(bytearray(data.numpy()))
      calib = next(c for c in frame.context.camera_calibrations if c.name == cam_id)
      image = next(i for i in frame.images if i.name == cam_id)
      fx, fy, cx, cy = list(calib.intrinsic)[:4]
      vehicle_T_cam = np.array(calib.extrinsic.transform, np.float64).reshape(4, 4)
      world_T_vehicle = np.array(frame.pose.transform, np.float64).reshape(4, 4)
      world_T_cam = world_T_vehicle @ vehicle_T_cam @ np.linalg.inv(CV_T_WAYMO_CAM)
      ranges, cams, _, _ = frame_utils.parse_range_image_and_camera_projection(frame)
      points, _ = frame_utils.convert_range_image_to_point_cloud(frame, ranges, cams,
                                                                 None)  # vehicle frame
      rgb = cv2.imdecode(np.frombuffer(image.image, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
      frames.append({
          "image": np.ascontiguousarray(rgb),
          "K": np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]),
          "cam_T_world": np.linalg.inv(world_T_cam),
          "lidar_points": np.asarray(points[0], np.float32),  # TOP LiDAR
          "cam_T_lidar": np.linalg.inv(vehicle_T_cam @ np.linalg.inv(CV_T_WAYMO_CAM)),
      })
    clip_folder.write_clip(pathlib.Path(out) / f"{name}_{camera}", frames, image_ext=".jpg",
                           metadata={"source": "waymo", "segment": name, "camera": camera})
    count += 1
  return count


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--tfrecords", nargs="+", required=True)
  parser.add_argument("--camera", default="FRONT")
  parser.add_argument("--out", required=True)
  args = parser.parse_args(argv)
  n = export(args.tfrecords, args.camera, args.out)
  print(f"wrote {n} clip folders to {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
