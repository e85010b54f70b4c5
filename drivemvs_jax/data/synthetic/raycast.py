"""Vectorised ray casting of a `Scene` (numpy, host side).

A `RayGrid` is a 2-D grid of rays from one origin: a pinhole camera (rows = image rows, ray
directions scaled so that their camera z is 1, hence the ray parameter is z-depth) or a
spinning LiDAR (rows = beams from the lowest, columns = azimuth from -pi; unit directions,
hence the parameter is range). Each primitive is only tested against the rays inside its
conservative footprint on the grid (projected bounding box with near-plane clipping, or the
azimuth/elevation interval of its footprint), so the cost scales with the screen area the
objects cover, not with rays x objects.

The ground is analytic: the road plane z = 0 between the kerbs, the sidewalk/verge plane
z = kerb_height beyond them, the kerb faces (vertical lines or cylinders in road
coordinates) in between, and a far backdrop at |t| = backdrop_offset with a skyline.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from drivemvs_jax.data.synthetic import scene as scene_lib
from drivemvs_jax.data.synthetic import textures

KIND_SKY, KIND_ROAD, KIND_SIDEWALK, KIND_KERB, KIND_BACKDROP, KIND_PRIM = 0, 1, 2, 3, 4, 5

_BOX_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                      np.float64)
_BOX_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7],
                       [0, 4], [1, 5], [2, 6], [3, 7]])


@dataclasses.dataclass
class RayGrid:
  """Rays from `origin` (world [3]) with world directions `dirs` [R,C,3] float64.

  kind 'pinhole': `cam_R_world` [3,3], `K` [3,3]; kind 'spherical': `elevations` [R] and
  `azimuths` [C] radians in the sensor frame, `world_R_sensor` [3,3].
  """
  kind: str
  origin: np.ndarray
  dirs: np.ndarray
  cam_R_world: np.ndarray | None = None
  K: np.ndarray | None = None
  elevations: np.ndarray | None = None
  azimuths: np.ndarray | None = None
  world_R_sensor: np.ndarray | None = None

  @property
  def shape(self) -> tuple[int, int]:
    return self.dirs.shape[:2]


def pinhole_grid(world_T_cam: np.ndarray, K: np.ndarray, hw: tuple[int, int],
                 cam_dirs: np.ndarray | None = None) -> RayGrid:
  """Camera rays through pixel centres (+0.5); directions have camera z = 1."""
  height, width = hw
  if cam_dirs is None:
    cam_dirs = camera_directions(K, hw)
  rot = world_T_cam[:3, :3]
  return RayGrid("pinhole", world_T_cam[:3, 3].copy(), cam_dirs @ rot.T, cam_R_world=rot.T,
                 K=np.asarray(K, np.float64))


def camera_directions(K: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
  """[H,W,3] camera-frame directions K^-1 (x+0.5, y+0.5, 1)."""
  height, width = hw
  xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
  pix = np.stack([xs, ys, np.ones_like(xs)], axis=-1)
  return pix @ np.linalg.inv(np.asarray(K, np.float64)).T


def spherical_directions(elevations: np.ndarray, azimuths: np.ndarray) -> np.ndarray:
  """[R,C,3] unit directions in the sensor frame (x fwd, y left, z up)."""
  el = elevations[:, None]
  az = azimuths[None, :]
  return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                   np.sin(el) * np.ones_like(az)], axis=-1)


def spherical_grid(world_T_sensor: np.ndarray, elevations: np.ndarray, azimuths: np.ndarray,
                   sensor_dirs: np.ndarray | None = None) -> RayGrid:
  if sensor_dirs is None:
    sensor_dirs = spherical_directions(elevations, azimuths)
  rot = world_T_sensor[:3, :3]
  return RayGrid("spherical", world_T_sensor[:3, 3].copy(), sensor_dirs @ rot.T,
                 elevations=elevations, azimuths=azimuths, world_R_sensor=rot)


# ----------------------------------------------------------------------------------------------
# Footprints of primitives on a grid.
# ----------------------------------------------------------------------------------------------


def _rot_z(yaw: np.ndarray) -> np.ndarray:
  c, s = np.cos(yaw), np.sin(yaw)
  rot = np.zeros(yaw.shape + (3, 3))
  rot[..., 0, 0], rot[..., 0, 1], rot[..., 1, 0], rot[..., 1, 1] = c, -s, s, c
  rot[..., 2, 2] = 1.0
  return rot


def box_corners(prims: scene_lib.Primitives) -> np.ndarray:
  """[M,8,3] world corners of each primitive's oriented bounding box."""
  local = _BOX_SIGNS[None] * prims.half[:, None, :]
  return np.einsum("mij,mkj->mki", _rot_z(prims.yaw), local) + prims.centre[:, None, :]


def pinhole_rects(grid: RayGrid, prims: scene_lib.Primitives, near: float = 0.05) -> np.ndarray:
  """[M,4] int (r0, r1, c0, c1) pixel rectangles (empty when r0 >= r1 or c0 >= c1)."""
  height, width = grid.shape
  pc = (box_corners(prims) - grid.origin) @ grid.cam_R_world.T
  z = pc[..., 2]
  front = z > near
  a, b = pc[:, _BOX_EDGES[:, 0]], pc[:, _BOX_EDGES[:, 1]]
  za, zb = a[..., 2], b[..., 2]
  cross = (za > near) != (zb > near)
  with np.errstate(divide="ignore", invalid="ignore"):
    w = np.where(cross, (near - za) / (zb - za), 0.0)
  clipped = a + w[..., None] * (b - a)
  pts = np.concatenate([pc, clipped], axis=1)
  valid = np.concatenate([front, cross], axis=1)
  zz = np.where(valid, np.maximum(pts[..., 2], near), 1.0)
  K = grid.K
  u = K[0, 0] * pts[..., 0] / zz + K[0, 2]
  v = K[1, 1] * pts[..., 1] / zz + K[1, 2]
  umin = np.where(valid, u, np.inf).min(axis=1)
  umax = np.where(valid, u, -np.inf).max(axis=1)
  vmin = np.where(valid, v, np.inf).min(axis=1)
  vmax = np.where(valid, v, -np.inf).max(axis=1)
  ok = valid.any(axis=1)
  with np.errstate(invalid="ignore"):
    c0 = np.clip(np.floor(umin - 0.5), 0, width)
    c1 = np.clip(np.ceil(umax - 0.5) + 1, 0, width)
    r0 = np.clip(np.floor(vmin - 0.5), 0, height)
    r1 = np.clip(np.ceil(vmax - 0.5) + 1, 0, height)
  rects = np.stack([r0, r1, c0, c1], axis=1)
  rects = np.where(ok[:, None], np.nan_to_num(rects), 0).astype(np.int64)
  return rects


def spherical_rects(grid: RayGrid, prims: scene_lib.Primitives, pad_deg: float = 1.5
                    ) -> list[tuple[int, int, int, int, int]]:
  """(prim, r0, r1, c0, c1) rectangles on a LiDAR grid (azimuth wrap-around split in two)."""
  pad = np.radians(pad_deg)
  rows, cols = grid.shape
  yaw_sensor = np.arctan2(grid.world_R_sensor[1, 0], grid.world_R_sensor[0, 0])
  rel = prims.centre - grid.origin
  # Horizontal distance interval from the sensor to each footprint rectangle.
  c, s = np.cos(prims.yaw), np.sin(prims.yaw)
  lx = c * (-rel[:, 0]) + s * (-rel[:, 1])
  ly = -s * (-rel[:, 0]) + c * (-rel[:, 1])
  dmin = np.hypot(np.maximum(np.abs(lx) - prims.half[:, 0], 0.0),
                  np.maximum(np.abs(ly) - prims.half[:, 1], 0.0))
  corners = box_corners(prims)[:, ::2, :2] - grid.origin[:2]  # the 4 footprint corners
  dmax = np.linalg.norm(corners, axis=-1).max(axis=1)
  ztop = rel[:, 2] + prims.half[:, 2]
  zbot = rel[:, 2] - prims.half[:, 2]
  el_max = np.arctan2(ztop, np.where(ztop > 0, dmin, dmax)) + pad
  el_min = np.arctan2(zbot, np.where(zbot < 0, dmin, dmax)) - pad
  r0 = np.searchsorted(grid.elevations, el_min)
  r1 = np.searchsorted(grid.elevations, el_max, side="right")
  az_c = np.arctan2(rel[:, 1], rel[:, 0]) - yaw_sensor
  az_corner = np.arctan2(corners[..., 1], corners[..., 0]) - yaw_sensor
  d_az = np.mod(az_corner - az_c[:, None] + np.pi, 2.0 * np.pi) - np.pi
  amin = az_c + d_az.min(axis=1) - pad
  amax = az_c + d_az.max(axis=1) + pad
  full = (dmin < 1e-6) | (amax - amin > np.pi)
  step = float(grid.azimuths[1] - grid.azimuths[0]) if cols > 1 else 2.0 * np.pi
  start = float(grid.azimuths[0]) - 0.5 * step
  out = []
  for m in np.nonzero(r1 > r0)[0]:
    if full[m]:
      out.append((int(m), int(r0[m]), int(r1[m]), 0, cols))
      continue
    lo = start + np.mod(amin[m] - start, 2.0 * np.pi)
    hi = lo + (amax[m] - amin[m])
    for shift in (0.0, -2.0 * np.pi):  # the interval may wrap past the grid's start
      c0 = max(int(np.floor((lo + shift - start) / step)) - 1, 0)
      c1 = min(int(np.ceil((hi + shift - start) / step)) + 1, cols)
      if c1 > c0:
        out.append((int(m), int(r0[m]), int(r1[m]), c0, c1))
  return out


# ----------------------------------------------------------------------------------------------
# Intersections (origin-relative: `o` is the ray origin minus the primitive centre).
# ----------------------------------------------------------------------------------------------


def intersect_box(o: np.ndarray, d: np.ndarray, yaw: float, half: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
  """Entry parameter [N] (inf = miss) and face [N] int8 (2*axis + (normal > 0))."""
  c, s = np.cos(yaw), np.sin(yaw)
  ol = np.array([c * o[0] + s * o[1], -s * o[0] + c * o[1], o[2]])
  dl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=-1)
  dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
  inv = 1.0 / dl
  t1 = (-half - ol) * inv
  t2 = (half - ol) * inv
  tn = np.minimum(t1, t2)
  tf = np.maximum(t1, t2).min(axis=1)
  axis = tn.argmax(axis=1)
  tnear = np.take_along_axis(tn, axis[:, None], axis=1)[:, 0]
  hit = (tnear <= tf) & (tnear > 1e-4)
  dsign = np.take_along_axis(dl, axis[:, None], axis=1)[:, 0]
  face = (2 * axis + (dsign < 0)).astype(np.int8)
  return np.where(hit, tnear, np.inf), face


def intersect_cylinder(o: np.ndarray, d: np.ndarray, radius: float, half_h: float
                       ) -> tuple[np.ndarray, np.ndarray]:
  """Vertical capped cylinder: parameter [N] and face [N] (0 side, 1 top cap)."""
  a = d[:, 0] ** 2 + d[:, 1] ** 2
  b = 2.0 * (o[0] * d[:, 0] + o[1] * d[:, 1])
  cc = o[0] ** 2 + o[1] ** 2 - radius ** 2
  disc = b * b - 4.0 * a * cc
  with np.errstate(invalid="ignore", divide="ignore"):
    lam = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
  z = o[2] + lam * d[:, 2]
  side = (disc >= 0) & (a > 1e-12) & (lam > 1e-4) & (np.abs(z) <= half_h)
  with np.errstate(divide="ignore", invalid="ignore"):
    lam_cap = (half_h - o[2]) / d[:, 2]
  px = o[0] + lam_cap * d[:, 0]
  py = o[1] + lam_cap * d[:, 1]
  cap = (o[2] > half_h) & (lam_cap > 1e-4) & (px * px + py * py <= radius ** 2)
  lam_side = np.where(side, lam, np.inf)
  lam_top = np.where(cap, lam_cap, np.inf)
  return np.minimum(lam_side, lam_top), (lam_top < lam_side).astype(np.int8)


def intersect_ellipsoid(o: np.ndarray, d: np.ndarray, yaw: float, radii: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
  c, s = np.cos(yaw), np.sin(yaw)
  ol = np.array([c * o[0] + s * o[1], -s * o[0] + c * o[1], o[2]]) / radii
  dl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], -1) / radii
  a = (dl * dl).sum(axis=1)
  b = 2.0 * dl @ ol
  cc = ol @ ol - 1.0
  disc = b * b - 4.0 * a * cc
  lam = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
  hit = (disc >= 0) & (lam > 1e-4)
  return np.where(hit, lam, np.inf), np.zeros(lam.shape, np.int8)


# ----------------------------------------------------------------------------------------------
# Casting.
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Hits:
  """Nearest hit per ray, all [R,C]: `lam` (inf = none), `kind`, `prim` index, `face`."""
  lam: np.ndarray
  kind: np.ndarray
  prim: np.ndarray
  face: np.ndarray


def skyline_height(scene: scene_lib.Scene, s: np.ndarray) -> np.ndarray:
  """Height (m) of the far background along s: rolling hills and distant blocks."""
  base = 10.0 + 28.0 * textures.fbm1(s / 90.0, scene.skyline_seed, octaves=3)
  blocks = 14.0 * (textures.hash1(np.floor(s / 23.0), scene.skyline_seed + 7) > 0.55)
  return base + blocks


def cast_ground(grid: RayGrid, scene: scene_lib.Scene, hits: Hits) -> None:
  """Road, sidewalk/verge, kerb faces and the far backdrop, over the full grid."""
  road = scene.road
  o = grid.origin
  d = grid.dirs.reshape(-1, 3)
  n = d.shape[0]
  lam = np.full(n, np.inf)
  kind = np.zeros(n, np.int8)
  dz = d[:, 2]
  down = np.nonzero(dz < -1e-9)[0]
  hw = road.half_width
  if down.size:
    dd = d[down]
    lam_top = (road.kerb_height - o[2]) / dd[:, 2]
    _, t_top = road.to_road(o[0] + lam_top * dd[:, 0], o[1] + lam_top * dd[:, 1])
    on_walk = np.abs(t_top) >= hw
    lam_road = -o[2] / dd[:, 2]
    _, t_road = road.to_road(o[0] + lam_road * dd[:, 0], o[1] + lam_road * dd[:, 1])
    on_road = ~on_walk & (np.abs(t_road) < hw)
    on_kerb = ~on_walk & ~on_road
    lam_d = np.where(on_walk, lam_top, lam_road)
    kind_d = np.where(on_walk, KIND_SIDEWALK, KIND_ROAD).astype(np.int8)
    if on_kerb.any():
      idx = np.nonzero(on_kerb)[0]
      lam_k = np.full(idx.size, np.inf)
      for side in (-1.0, 1.0):
        sel = np.sign(t_road[idx]) == side
        if sel.any():
          lam_k[sel] = road.lateral_crossing(o, dd[idx[sel]], side * hw)
      lam_k = np.clip(np.where(np.isfinite(lam_k), lam_k, lam_road[idx]), lam_top[idx],
                      lam_road[idx])
      lam_d[idx] = lam_k
      kind_d[idx] = KIND_KERB
    lam[down] = lam_d
    kind[down] = kind_d
  # Far backdrop on both sides.
  for side in (-1.0, 1.0):
    lam_b = road.lateral_crossing(o, d, side * road.backdrop_offset)
    cand = np.nonzero(np.isfinite(lam_b) & (lam_b < lam))[0]
    if cand.size:
      pb = o + lam_b[cand, None] * d[cand]
      s_b, _ = road.to_road(pb[:, 0], pb[:, 1])
      below = pb[:, 2] <= skyline_height(scene, s_b)
      cand = cand[below]
      lam[cand] = lam_b[cand]
      kind[cand] = KIND_BACKDROP
  hits.lam[...] = lam.reshape(grid.shape)
  hits.kind[...] = kind.reshape(grid.shape)


def cast(grid: RayGrid, scene: scene_lib.Scene, prims: scene_lib.Primitives,
         cull: bool = True) -> Hits:
  """Nearest hit of every ray of `grid` against the ground, backdrop and `prims`.

  cull=False tests every primitive against every ray (the reference for the culling).
  """
  rows, cols = grid.shape
  hits = Hits(np.full((rows, cols), np.inf), np.zeros((rows, cols), np.int8),
              np.full((rows, cols), -1, np.int32), np.zeros((rows, cols), np.int8))
  cast_ground(grid, scene, hits)
  if not cull:
    todo = [(m, 0, rows, 0, cols) for m in range(len(prims))]
  elif grid.kind == "pinhole":
    rects = pinhole_rects(grid, prims)
    todo = [(m, *rects[m]) for m in np.nonzero((rects[:, 1] > rects[:, 0])
                                               & (rects[:, 3] > rects[:, 2]))[0]]
  else:
    todo = spherical_rects(grid, prims)
  o_world = grid.origin
  for m, r0, r1, c0, c1 in todo:
    d = grid.dirs[r0:r1, c0:c1].reshape(-1, 3)
    o = o_world - prims.centre[m]
    shape = prims.shape[m]
    if shape == scene_lib.BOX:
      lam, face = intersect_box(o, d, prims.yaw[m], prims.half[m])
    elif shape == scene_lib.CYLINDER:
      lam, face = intersect_cylinder(o, d, prims.half[m, 0], prims.half[m, 2])
    else:
      lam, face = intersect_ellipsoid(o, d, prims.yaw[m], prims.half[m])
    lam = lam.reshape(r1 - r0, c1 - c0)
    cur = hits.lam[r0:r1, c0:c1]
    better = lam < cur
    if better.any():
      cur[better] = lam[better]
      hits.kind[r0:r1, c0:c1][better] = KIND_PRIM
      hits.prim[r0:r1, c0:c1][better] = m
      hits.face[r0:r1, c0:c1][better] = face.reshape(r1 - r0, c1 - c0)[better]
  return hits


# ----------------------------------------------------------------------------------------------
# Surface attributes.
# ----------------------------------------------------------------------------------------------


def surface_normals(grid: RayGrid, scene: scene_lib.Scene, prims: scene_lib.Primitives,
                    hits: Hits, points: np.ndarray) -> np.ndarray:
  """[R,C,3] world unit normals at the hits (zeros for sky). points: [R,C,3] world."""
  normals = np.zeros(points.shape)
  kind = hits.kind
  flat = (kind == KIND_ROAD) | (kind == KIND_SIDEWALK)
  normals[flat] = (0.0, 0.0, 1.0)
  for k in (KIND_KERB, KIND_BACKDROP):
    sel = kind == k
    if sel.any():
      p = points[sel]
      s, t = scene.road.to_road(p[:, 0], p[:, 1])
      heading = scene.road.curvature * s
      left = np.stack([-np.sin(heading), np.cos(heading), np.zeros_like(s)], -1)
      normals[sel] = -np.sign(t)[:, None] * left  # facing the road
  sel = kind == KIND_PRIM
  if sel.any():
    m = hits.prim[sel]
    p = points[sel] - prims.centre[m]
    yaw = prims.yaw[m]
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1], p[:, 2]], -1)
    shape = prims.shape[m]
    face = hits.face[sel]
    n_local = np.zeros_like(local)
    is_box = shape == scene_lib.BOX
    axis = face // 2
    sign = np.where(face % 2 == 1, 1.0, -1.0)
    n_local[is_box, axis[is_box]] = sign[is_box]
    is_cyl = shape == scene_lib.CYLINDER
    radial = np.concatenate([local[:, :2], np.zeros_like(local[:, :1])], -1)
    n_local[is_cyl] = np.where((face[is_cyl] == 1)[:, None], (0.0, 0.0, 1.0), radial[is_cyl])
    is_ell = shape == scene_lib.ELLIPSOID
    n_local[is_ell] = local[is_ell] / prims.half[m][is_ell] ** 2
    n_local /= np.maximum(np.linalg.norm(n_local, axis=-1, keepdims=True), 1e-12)
    normals[sel] = np.stack([c * n_local[:, 0] - s * n_local[:, 1],
                             s * n_local[:, 0] + c * n_local[:, 1], n_local[:, 2]], -1)
  return normals
