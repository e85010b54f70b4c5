"""The embedded synthetic driving world (DESIGN §8): procedural scenes, renderer, LiDAR.

  seq = SyntheticSequence(seed=3, condition="day", num_frames=24, image_hw=(96, 128))
  fr = seq.frame(5)   # image, K, cam_T_world, depth, sky, lidar_points, cam_T_lidar, ...

`export_clip` / `export_clips` write clips in the clip folder format
(`python -m drivemvs_jax.data.synthetic export --help`).
"""
from drivemvs_jax.data.synthetic.conditions import CONDITIONS
from drivemvs_jax.data.synthetic.export import contact_sheet
from drivemvs_jax.data.synthetic.export import export_clip
from drivemvs_jax.data.synthetic.export import export_clips
from drivemvs_jax.data.synthetic.lidar_sensor import LidarSpec
from drivemvs_jax.data.synthetic.sequence import SyntheticSequence
from drivemvs_jax.data.synthetic.sequence import default_intrinsics

__all__ = ["CONDITIONS", "LidarSpec", "SyntheticSequence", "contact_sheet", "default_intrinsics",
           "export_clip", "export_clips"]
