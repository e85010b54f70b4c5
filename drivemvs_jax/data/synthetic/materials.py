"""Albedo of every surface type: multi-view-consistent procedural textures.

`surface_albedo` evaluates, per hit, a texture that depends only on the 3-D hit point, the
surface (kind, primitive, face) and its seed; `fp` (metres per pixel at the hit) only
band-limits the pattern. It also returns the night-time emission of lit windows and a flag for
wet-able ground (used by the conditions).
"""
from __future__ import annotations

import numpy as np

from drivemvs_jax.data.synthetic import raycast
from drivemvs_jax.data.synthetic import scene as scene_lib
from drivemvs_jax.data.synthetic import textures as tx

_WHITE = np.array([0.88, 0.88, 0.85])
_GLASS = np.array([0.10, 0.13, 0.17])


def _road_albedo(scene: scene_lib.Scene, s, t, fp, fp_iso):
  road = scene.road
  seed = scene.seed
  g = (0.31 + 0.30 * tx.fbm(s, t, seed + 11, fp, scale=0.3, octaves=4)
       + 0.16 * tx.fbm(s, t, seed + 12, fp, scale=2.5, octaves=2))
  albedo = np.stack([g, g, g * 1.02], -1)
  # Repaired patches: uniform, textureless (ambiguous for matching).
  cell = np.floor(s / 17.0)
  side = np.sign(t)
  patch = (tx.hash2(cell, side, seed + 13) < 0.15)
  ps = tx.hash2(cell, side, seed + 14) * 8.0
  length = 4.0 + 5.0 * tx.hash2(cell, side, seed + 15)
  within = patch & ((s - cell * 17.0) > ps) & ((s - cell * 17.0) < ps + length) & (
      np.abs(t) < road.lane_width - 0.3) & (np.abs(t) > 0.3)
  albedo = np.where(within[:, None], np.array([0.20, 0.20, 0.205]), albedo)
  # Lane markings: dashed centre line, solid edge lines (box-filtered).
  centre = tx.stripe(t, 0.0, 0.14, fp_iso) * tx.pulse_train(s, 9.0, 0.0, 3.0, fp)
  edge = tx.stripe(np.abs(t), road.lane_width - 0.15, 0.14, fp_iso)
  if road.parking_width > 0:
    bays = tx.stripe(np.abs(t), road.half_width - 0.5 * road.parking_width, road.parking_width,
                     fp_iso) * tx.pulse_train(s, 6.0, 0.0, 0.12, fp) * 0.8
    edge = np.maximum(edge, bays)
  mark = np.maximum(centre, edge) * 0.9
  return tx.lerp(albedo, _WHITE, mark)


def _sidewalk_albedo(scene: scene_lib.Scene, s, t, fp):
  road = scene.road
  seed = scene.seed
  at = np.abs(t) - road.half_width
  slab = 0.6
  i, j = np.floor(s / slab), np.floor(at / slab)
  shade = 0.52 + 0.12 * (tx.hash2(i, j, seed + 21) - 0.5) * tx.fade(slab, fp)
  joints = 1.0 - 0.35 * np.maximum(tx.pulse_train(s, slab, 0.0, 0.04, fp),
                                   tx.pulse_train(at, slab, 0.0, 0.04, fp)) * tx.fade(0.2, fp)
  g = (shade + 0.10 * tx.fbm(s, t, seed + 22, fp, scale=0.8)) * joints
  walk = np.stack([g * 1.02, g, g * 0.96], -1)
  # Verge beyond the sidewalk: grass and gravel, strongly textured.
  n1 = tx.fbm(s, t, seed + 23, fp, scale=0.5, octaves=4)
  n2 = tx.fbm(s, t, seed + 24, fp, scale=6.0, octaves=2)
  grass = np.stack([0.20 + 0.35 * n1 + 0.2 * n2, 0.36 + 0.4 * n1 + 0.15 * n2,
                    0.12 + 0.2 * n1], -1)
  verge = at > road.sidewalk_width
  return np.where(verge[:, None], grass, walk)


def _kerb_albedo(scene, s, z, fp):
  g = 0.62 + 0.15 * tx.fbm(s, z, scene.seed + 31, fp, scale=0.3)
  g = g * (1.0 - 0.4 * tx.pulse_train(s, 1.0, 0.0, 0.03, fp) * tx.fade(0.3, fp))
  return np.stack([g, g, g * 0.98], -1)


def _backdrop_albedo(scene, s, z, fp):
  n = tx.fbm(s, z, scene.skyline_seed, fp, scale=6.0, octaves=3)
  blocks = tx.hash2(np.floor(s / 9.0), np.floor(z / 7.0), scene.skyline_seed + 3) - 0.5
  base = scene.backdrop_colour
  return np.clip(base[None] * (1.0 + 0.5 * n + 0.25 * blocks)[:, None], 0, 1)


def _facade_albedo(prims, m, local, face, z_world, fp, kerb):
  """Walls with floor bands, window grids (per-window tint) and shopfronts; roofs dark."""
  colour = prims.colour[m].astype(np.float64)
  floor_h, spacing, win_w, win_h = (prims.params[m, k].astype(np.float64) for k in range(4))
  seed = prims.seed[m].astype(np.int64)
  half = prims.half[m]
  axis = face // 2
  u = np.where(axis == 0, local[:, 1] + half[:, 1], local[:, 0] + half[:, 0])
  width = np.where(axis == 0, 2 * half[:, 1], 2 * half[:, 0])
  h = z_world - kerb
  stain = 1.0 + 0.35 * tx.fbm(u, h, 5, fp, scale=2.5, octaves=3) + 0.15 * (
      tx.vnoise(u * 3.1, h * 3.1, 9) - 0.5) * tx.fade(0.3, fp)
  wall = colour * stain[:, None]
  band = tx.pulse_train(h, floor_h, 0.0, 0.25, fp) * (h > floor_h * 0.9)
  wall = tx.lerp(wall, wall * 0.72, band)
  # Window grid: columns along u (centred in each bay), rows per floor above the ground floor.
  bays = np.maximum(np.floor(width / spacing), 1.0)
  bay = width / bays
  col = tx.pulse_train(u, bay, 0.5 * bay * (1 - win_w), bay * win_w, fp)
  row = tx.pulse_train(h, floor_h, floor_h * (0.55 - 0.5 * win_h), floor_h * win_h, fp)
  upper = (h > floor_h) & (h < 2 * half[:, 2] - 0.6)
  cell_u = np.floor(u / bay)
  cell_h = np.floor(h / floor_h)
  tint = tx.hash2(cell_u + 37 * (seed % 1000), cell_h, 41)
  glass = _GLASS[None] + (0.35 * tint ** 2)[:, None] * np.array([0.9, 0.95, 1.0])
  win = col * row * upper
  # Ground floor: wide shop windows.
  shop_col = tx.pulse_train(u, bay, 0.1 * bay, 0.8 * bay, fp)
  shop_row = tx.pulse_train(h, 1000.0, 0.3, floor_h * 0.6, fp)
  shop = shop_col * shop_row * (h < floor_h)
  out = tx.lerp(wall, glass, np.maximum(win, shop))
  roof = np.array([0.25, 0.24, 0.24])
  out = np.where((face >= 4)[:, None], roof, out)
  lit = (tx.hash2(cell_u + 11 * (seed % 977), cell_h, 43) < 0.35) * win + 0.6 * shop
  return np.clip(out, 0, 1), np.clip(lit * (face < 4), 0, 1)


def _car_body_albedo(prims, m, local, face, z_world, fp):
  colour = prims.colour[m].astype(np.float64)
  length = prims.half[m, 0] * 2
  out = colour * (1.0 + 0.12 * tx.fbm(local[:, 0], z_world, 3, fp, scale=0.6))[:, None]
  # Wheels on the side faces: dark tyres with grey hubs.
  side = face // 2 == 1
  wheel = np.zeros(local.shape[0])
  hub = np.zeros(local.shape[0])
  for xw in (-0.32, 0.32):
    r = np.hypot(local[:, 0] - xw * length, z_world - 0.34)
    wheel = np.maximum(wheel, np.clip((0.34 - r) / np.maximum(fp, 0.01) + 0.5, 0, 1))
    hub = np.maximum(hub, np.clip((0.17 - r) / np.maximum(fp, 0.01) + 0.5, 0, 1))
  out = tx.lerp(out, np.array([0.04, 0.04, 0.04]), wheel * side)
  out = tx.lerp(out, np.array([0.55, 0.55, 0.56]), hub * side)
  # Lights on the ends (axis 0): bright front, red rear; a dark bumper strip.
  ends = face // 2 == 0
  lamp = tx.stripe(np.abs(local[:, 1]), prims.half[m, 1] - 0.3, 0.35, fp) * tx.stripe(
      z_world, 0.75, 0.14, fp)
  front = face == 1
  lamp_col = np.where(front[:, None], np.array([0.95, 0.95, 0.9]), np.array([0.8, 0.05, 0.05]))
  out = np.where(ends[:, None], tx.lerp(out, lamp_col, lamp), out)
  bumper = tx.stripe(z_world, 0.32, 0.18, fp) * (face < 4)
  out = tx.lerp(out, np.array([0.08, 0.08, 0.08]), bumper * ends)
  return np.clip(out, 0, 1)


def _car_cabin_albedo(prims, m, local, face, fp):
  colour = prims.colour[m].astype(np.float64)
  glass = _GLASS[None] * 0.8 + 0.12 * (tx.fbm(local[:, 0], local[:, 2], 7, fp, scale=0.4)
                                      + 0.5)[:, None]
  pillar = tx.pulse_train(local[:, 0] + prims.half[m, 0], prims.half[m, 0], 0.0, 0.12, fp)
  glass = tx.lerp(glass, colour, pillar * (face // 2 == 1))
  return np.where((face == 5)[:, None], colour, glass)


def _triplanar(p: np.ndarray, seed: int, fp: np.ndarray, scale: float, octaves: int
               ) -> np.ndarray:
  """Seamless noise on a curved surface: the mean of fbm on the three coordinate planes."""
  return (tx.fbm(p[:, 0], p[:, 2], seed, fp, scale, octaves)
          + tx.fbm(p[:, 1], p[:, 2], seed + 1, fp, scale, octaves)
          + tx.fbm(p[:, 0], p[:, 1], seed + 2, fp, scale, octaves)) * (2.0 / 3.0)


def surface_albedo(grid: raycast.RayGrid, scene: scene_lib.Scene,
                   prims: scene_lib.Primitives, hits: raycast.Hits, points: np.ndarray,
                   normals: np.ndarray, fp: np.ndarray, fp_iso: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
  """Albedo [R,C,3] in [0,1] and window emission [R,C] of every hit (sky: zeros).

  points/normals: [R,C,3] world; fp: [R,C] footprint on the surface (m/px); fp_iso: [R,C]
  footprint perpendicular to the ray.
  """
  shape = hits.kind.shape
  albedo = np.zeros(shape + (3,))
  emit = np.zeros(shape)
  kind = hits.kind
  road = scene.road
  for k in (raycast.KIND_ROAD, raycast.KIND_SIDEWALK, raycast.KIND_KERB,
            raycast.KIND_BACKDROP):
    sel = kind == k
    if not sel.any():
      continue
    p = points[sel]
    s, t = road.to_road(p[:, 0], p[:, 1])
    f = fp[sel]
    if k == raycast.KIND_ROAD:
      albedo[sel] = _road_albedo(scene, s, t, f, fp_iso[sel])
    elif k == raycast.KIND_SIDEWALK:
      albedo[sel] = _sidewalk_albedo(scene, s, t, f)
    elif k == raycast.KIND_KERB:
      albedo[sel] = _kerb_albedo(scene, s, p[:, 2], f)
    else:
      albedo[sel] = _backdrop_albedo(scene, s, p[:, 2], f)
  sel = kind == raycast.KIND_PRIM
  if sel.any():
    idx = np.nonzero(sel)
    m = hits.prim[idx]
    p = points[idx]
    rel = p - prims.centre[m]
    c, s = np.cos(prims.yaw[m]), np.sin(prims.yaw[m])
    local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]],
                     -1)
    face = hits.face[idx]
    f = fp[idx]
    mat = prims.material[m]
    out = np.zeros((m.size, 3))
    out_emit = np.zeros(m.size)
    for material in np.unique(mat):
      g = mat == material
      mg, lg, fg, zg, f_g = m[g], local[g], face[g], p[g, 2], f[g]
      col = prims.colour[mg].astype(np.float64)
      seed = 0
      if material == scene_lib.MAT_FACADE:
        out[g], out_emit[g] = _facade_albedo(prims, mg, lg, fg, zg, f_g, road.kerb_height)
      elif material == scene_lib.MAT_PLAIN_WALL:
        roof = (fg >= 4)[:, None]
        out[g] = np.where(roof, np.array([0.25, 0.24, 0.24]), col)
      elif material == scene_lib.MAT_CAR_BODY:
        out[g] = _car_body_albedo(prims, mg, lg, fg, zg, f_g)
      elif material == scene_lib.MAT_CAR_CABIN:
        out[g] = _car_cabin_albedo(prims, mg, lg, fg, f_g)
      elif material == scene_lib.MAT_POLE:
        bands = tx.pulse_train(zg, 1.5, 0.0, 0.2, f_g)
        out[g] = tx.lerp(col, col * 0.55, bands)
      elif material == scene_lib.MAT_TRUNK:
        n = _triplanar(lg * np.array([3.0, 3.0, 0.4]), 51, f_g * 3, 0.15, 2)
        out[g] = col * (1.0 + 1.2 * n)[:, None]
      elif material == scene_lib.MAT_FOLIAGE:
        off = (prims.seed[mg].astype(np.int64) % 97)[:, None] * 3.7
        n = _triplanar(lg + off, 61, f_g, 0.35, 4)
        n2 = _triplanar(lg + off, 62, f_g, 1.2, 2)
        out[g] = col * (1.0 + 1.8 * n + 0.8 * n2)[:, None]
      elif material == scene_lib.MAT_SIGN:
        big = (fg // 2 == 0)
        border = 1.0 - tx.stripe(np.abs(lg[:, 1]), 0.0, 2 * prims.half[mg, 1] - 0.12, f_g) * \
            tx.stripe(np.abs(lg[:, 2]), 0.0, 2 * prims.half[mg, 2] - 0.12, f_g)
        bar = tx.stripe(lg[:, 2], 0.0, 0.12, f_g)
        face_col = tx.lerp(col, _WHITE, np.maximum(border, bar))
        out[g] = np.where(big[:, None], face_col, np.array([0.5, 0.5, 0.5]))
      elif material == scene_lib.MAT_HEDGE:
        n = tx.fbm(lg[:, 0] + lg[:, 1], zg, 71, f_g, scale=0.3, octaves=4)
        out[g] = col * (1.0 + 1.3 * n)[:, None]
      else:
        out[g] = col
    albedo[idx] = np.clip(out, 0.0, 1.0)
    emit[idx] = out_emit
  return albedo, emit


def sky_colour(dirs_unit: np.ndarray, sun: np.ndarray, seed: int) -> np.ndarray:
  """Sky radiance [N,3] for unit world directions [N,3]: gradient, sun glow, clouds at infinity."""
  el = np.clip(dirs_unit[:, 2], -0.2, 1.0)
  horizon = np.array([0.80, 0.86, 0.92])
  zenith = np.array([0.30, 0.50, 0.82])
  w = np.clip(el, 0, 1) ** 0.6
  col = horizon[None] * (1 - w[:, None]) + zenith[None] * w[:, None]
  # Clouds on a plane at infinity: a function of direction only.
  zc = np.maximum(dirs_unit[:, 2], 0.03)
  cx, cy = dirs_unit[:, 0] / zc, dirs_unit[:, 1] / zc
  cloud = np.clip(2.2 * tx.fbm(cx * 2.0, cy * 2.0, seed + 81, 0.0, scale=1.0, octaves=4) + 0.1,
                  0, 1)
  col = col * (1 - 0.8 * cloud[:, None]) + 0.95 * 0.8 * cloud[:, None]
  glow = np.clip(dirs_unit @ sun, 0, 1) ** 32
  return np.clip(col + 0.5 * glow[:, None], 0, 1)
