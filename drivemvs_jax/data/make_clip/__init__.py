r"""Importers from users' data to the clip folder format (`drivemvs_jax.data.clip_folder`).

  python -m drivemvs_jax.data.make_clip folder --images DIR|VIDEO --poses FILE \
      --intrinsics FILE --out CLIP [--lidar DIR --cam_T_lidar FILE] [--pose_format tum]
  python -m drivemvs_jax.data.make_clip kitti_raw --drive DATE/DATE_drive_XXXX_sync \
      --camera 2|3 --out CLIP
  python -m drivemvs_jax.data.make_clip colmap --model sparse/ --images images/ --out CLIP \
      (--scale S | --lidar DIR --cam_T_lidar FILE)
  python -m drivemvs_jax.data.make_clip nuscenes --dataroot DIR --version v1.0-mini \
      --scene scene-0061 --out CLIP [--camera CAM_FRONT] [--sweeps]

One module per importer (`folder`, `kitti_raw`, `colmap`, `nuscenes`), each with
`add_arguments(parser)` and `run(args) -> ClipSequence`; `common` holds the checked readers and
the writer they share.
Every importer checks its inputs before it writes, links or copies frame files into CLIP
(nothing is written elsewhere), writes clip.json last, and opens the result with the clip
reader. A problem with an input is one line naming the file (and line) and what was expected,
with exit status 2.
"""
