"""drivemvs_jax: DriveMVS (LiDAR-prompted spatio-temporal multi-view stereo) in JAX/Flax.

    import drivemvs_jax
    model = drivemvs_jax.load("runs/tiny")   # = drivemvs_jax.api.load: a workdir or an export
    depth = model.predict_clip(images, K, world_T_cam, lidar=points, cam_T_lidar=cam_T_lidar)

The API (`drivemvs_jax.api`) is imported on first use, so that importing a light submodule
(`drivemvs_jax.cli`, the clip-folder checker) does not import JAX.
"""

__version__ = "0.1.0"

_API_NAMES = ("load", "DepthModel", "InputError")


def __getattr__(name):
  if name == "api" or name in _API_NAMES:
    import importlib  # pylint: disable=g-import-not-at-top
    api = importlib.import_module("drivemvs_jax.api")
    return api if name == "api" else getattr(api, name)
  raise AttributeError(f"module 'drivemvs_jax' has no attribute {name!r}")


def __dir__():
  return sorted(list(globals()) + ["api", *_API_NAMES])
