"""drivemvs_jax: DriveMVS (LiDAR-prompted spatio-temporal multi-view stereo) in JAX/Flax."""

__version__ = "0.1.0"
