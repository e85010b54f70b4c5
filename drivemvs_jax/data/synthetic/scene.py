"""Procedural driving scenes from a seed: the road, its furniture, buildings and traffic.

World frame: z up, metres; the road's centreline starts at the origin heading along +x and
has one constant curvature per scene (0 = straight, + = bending left). Road coordinates
(s, t) are arc length along the centreline and lateral offset (+ = left).

Everything that is not the ground is a primitive of one of three shapes, all described by an
oriented bounding box (centre, yaw about z, half extents): boxes (buildings, car bodies and
cabins, signs), vertical cylinders (poles, trunks; half = (r, r, h/2)) and ellipsoids (tree
crowns; half = radii). Static primitives are generated lazily in 40 m chunks along s, each
from its own seed, so any part of an infinite road is reproducible in any order; moving cars
are a short global list with constant speed along their lane.
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

# Shapes.
BOX, CYLINDER, ELLIPSOID = 0, 1, 2

# Materials of primitives (the ground has its own, see render.py).
MAT_FACADE = 0       # wall with windows and floor bands
MAT_PLAIN_WALL = 1   # deliberately textureless wall
MAT_CAR_BODY = 2
MAT_CAR_CABIN = 3    # glass sides, body-coloured roof
MAT_POLE = 4
MAT_TRUNK = 5
MAT_FOLIAGE = 6
MAT_SIGN = 7
MAT_HEDGE = 8
NUM_MATERIALS = 9

CHUNK_LENGTH = 40.0

_FACADE_COLOURS = np.array([
    [0.72, 0.62, 0.50], [0.60, 0.36, 0.28], [0.80, 0.78, 0.72], [0.55, 0.57, 0.60],
    [0.85, 0.75, 0.55], [0.45, 0.40, 0.38], [0.70, 0.50, 0.40], [0.62, 0.68, 0.70],
    [0.90, 0.88, 0.84], [0.50, 0.30, 0.22],
])
_CAR_COLOURS = np.array([
    [0.80, 0.80, 0.82], [0.08, 0.08, 0.09], [0.60, 0.05, 0.05], [0.10, 0.18, 0.45],
    [0.45, 0.46, 0.48], [0.90, 0.90, 0.88], [0.20, 0.32, 0.20], [0.85, 0.65, 0.10],
])
_SIGN_COLOURS = np.array([[0.1, 0.3, 0.8], [0.8, 0.1, 0.1], [0.9, 0.8, 0.1], [0.1, 0.55, 0.2]])


@dataclasses.dataclass(frozen=True)
class Road:
  """Road layout: one lane per direction, optional parking strips, raised sidewalks.

  Attributes:
    curvature: 1/m, + = bending left.
    lane_width: metres per driving lane.
    parking_width: metres of the parking strip on each side (0 = none).
    sidewalk_width: metres of raised sidewalk beyond the kerb.
    kerb_height: height of sidewalk and verge above the road.
    backdrop_offset: lateral distance of the far background from the centreline.
  """
  curvature: float
  lane_width: float
  parking_width: float
  sidewalk_width: float
  kerb_height: float
  backdrop_offset: float

  @property
  def half_width(self) -> float:
    """Centreline to kerb."""
    return self.lane_width + self.parking_width

  def to_road(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) -> road (s, t), float64."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    k = self.curvature
    if k == 0.0:
      return x, y
    radius = 1.0 / k
    qx, qy = x, y - radius
    phi0 = -np.sign(radius) * 0.5 * np.pi
    ang = np.mod(np.arctan2(qy, qx) - phi0 + np.pi, 2.0 * np.pi) - np.pi
    return radius * ang, np.sign(radius) * (abs(radius) - np.hypot(qx, qy))

  def to_world(self, s: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Road (s, t) -> world (x, y, heading)."""
    s = np.asarray(s, np.float64)
    t = np.asarray(t, np.float64)
    k = self.curvature
    heading = k * s
    if k == 0.0:
      return s, t + 0.0 * s, heading
    radius = 1.0 / k
    cx, cy = 0.0, radius
    x = cx + radius * np.sin(heading) - t * np.sin(heading)
    y = cy - radius * np.cos(heading) + t * np.cos(heading)
    return x, y, heading

  def lateral_crossing(self, origin: np.ndarray, dirs: np.ndarray, t_value: float) -> np.ndarray:
    """Smallest positive ray parameter where a ray crosses the line/circle t = t_value.

    origin: [3] world; dirs: [N,3] world. Returns [N] float64 (inf where none).
    """
    dx = dirs[:, 0].astype(np.float64)
    dy = dirs[:, 1].astype(np.float64)
    k = self.curvature
    with np.errstate(divide="ignore", invalid="ignore"):
      if k == 0.0:
        lam = (t_value - origin[1]) / dy
        return np.where(lam > 1e-6, lam, np.inf)
      radius = 1.0 / k
      rho = abs(radius) - np.sign(radius) * t_value
      if rho <= 0:
        return np.full(dx.shape, np.inf)
      ox, oy = origin[0], origin[1] - radius
      a = dx * dx + dy * dy
      b = 2.0 * (ox * dx + oy * dy)
      c = ox * ox + oy * oy - rho * rho
      disc = b * b - 4.0 * a * c
      sq = np.sqrt(np.maximum(disc, 0.0))
      # Numerically stable roots.
      qq = -0.5 * (b + np.copysign(sq, b))
      r1 = qq / a
      r2 = c / qq
      lo = np.minimum(r1, r2)
      hi = np.maximum(r1, r2)
      lam = np.where(lo > 1e-6, lo, np.where(hi > 1e-6, hi, np.inf))
      return np.where((disc >= 0) & (a > 0), lam, np.inf)


@dataclasses.dataclass
class Primitives:
  """A struct of arrays of M primitives (see the module docstring).

  Attributes:
    shape: [M] int8 (BOX, CYLINDER, ELLIPSOID).
    centre: [M,3] float64 world.
    yaw: [M] float64 radians about z.
    half: [M,3] float64 half extents in the local frame.
    material: [M] int8.
    colour: [M,3] float32 base albedo.
    params: [M,4] float32 material parameters (window grid for facades, ...).
    seed: [M] int32 texture seed.
    dynamic: [M] bool (moving objects).
  """
  shape: np.ndarray
  centre: np.ndarray
  yaw: np.ndarray
  half: np.ndarray
  material: np.ndarray
  colour: np.ndarray
  params: np.ndarray
  seed: np.ndarray
  dynamic: np.ndarray

  def __len__(self) -> int:
    return int(self.shape.shape[0])

  @staticmethod
  def empty() -> "Primitives":
    return Primitives(np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)),
                      np.zeros(0, np.int8), np.zeros((0, 3), np.float32),
                      np.zeros((0, 4), np.float32), np.zeros(0, np.int32), np.zeros(0, bool))

  @staticmethod
  def concat(parts: list["Primitives"]) -> "Primitives":
    parts = [p for p in parts if len(p)]
    if not parts:
      return Primitives.empty()
    fields = [f.name for f in dataclasses.fields(Primitives)]
    return Primitives(**{f: np.concatenate([getattr(p, f) for p in parts]) for f in fields})

  def select(self, mask: np.ndarray) -> "Primitives":
    fields = [f.name for f in dataclasses.fields(Primitives)]
    return Primitives(**{f: getattr(self, f)[mask] for f in fields})


class _PrimBuilder:
  """Accumulates primitives as Python lists (scene generation is tiny)."""

  def __init__(self):
    self.rows = []

  def add(self, shape, centre, yaw, half, material, colour, params=(0, 0, 0, 0), seed=0,
          dynamic=False):
    self.rows.append((shape, tuple(centre), float(yaw), tuple(half), material, tuple(colour),
                      tuple(params), int(seed) & 0x7FFFFFFF, bool(dynamic)))

  def build(self) -> Primitives:
    if not self.rows:
      return Primitives.empty()
    cols = list(zip(*self.rows))
    return Primitives(
        shape=np.asarray(cols[0], np.int8), centre=np.asarray(cols[1], np.float64),
        yaw=np.asarray(cols[2], np.float64), half=np.asarray(cols[3], np.float64),
        material=np.asarray(cols[4], np.int8), colour=np.asarray(cols[5], np.float32),
        params=np.asarray(cols[6], np.float32), seed=np.asarray(cols[7], np.int32),
        dynamic=np.asarray(cols[8], bool))


def add_car(builder: _PrimBuilder, x: float, y: float, heading: float, rng: np.random.Generator,
            dynamic: bool, colour=None, dims=None) -> None:
  """A car as a body box and a cabin box (about 4.5 x 1.8 x 1.5 m)."""
  length, width, height = dims if dims is not None else (rng.uniform(4.1, 4.9),
                                                         rng.uniform(1.72, 1.92),
                                                         rng.uniform(1.40, 1.60))
  colour = colour if colour is not None else _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]
  seed = rng.integers(1 << 30)
  body_top = 0.95
  builder.add(BOX, (x, y, 0.5 * (0.12 + body_top)), heading,
              (0.5 * length, 0.5 * width, 0.5 * (body_top - 0.12)), MAT_CAR_BODY, colour,
              (length, 0, 0, 0), seed, dynamic)
  cabin_len = 0.52 * length
  back = -0.06 * length
  cx = x + back * np.cos(heading)
  cy = y + back * np.sin(heading)
  builder.add(BOX, (cx, cy, 0.5 * (body_top + height)), heading,
              (0.5 * cabin_len, 0.5 * width - 0.08, 0.5 * (height - body_top)), MAT_CAR_CABIN,
              colour, (cabin_len, 0, 0, 0), seed, dynamic)


@dataclasses.dataclass(frozen=True)
class MovingCar:
  """A car driving at constant speed `speed` (m/s along +s; negative = oncoming) in lane `t`."""
  s0: float
  t: float
  speed: float
  colour: tuple[float, float, float]
  dims: tuple[float, float, float]
  seed: int


class Scene:
  """A procedural driving scene; cheap to construct, primitives generated on demand.

  Attributes:
    seed: the scene seed.
    road: the road layout.
    sun: [3] unit vector towards the sun (world).
    moving_cars: the traffic.
    ego_speed: nominal ego speed (m/s) of non-static sequences; ego_accel (m/s^2).
  """

  def __init__(self, seed: int):
    self.seed = int(seed)
    rng = np.random.default_rng([self.seed, 0])
    curved = rng.uniform() < 0.5
    curvature = 0.0
    if curved:
      curvature = float(rng.choice([-1.0, 1.0]) / rng.uniform(220.0, 700.0))
    else:
      rng.uniform()
      rng.uniform()
    parking = float(rng.choice([0.0, 2.0, 2.2]))
    self.road = Road(curvature=curvature, lane_width=float(rng.uniform(3.2, 3.7)),
                     parking_width=parking, sidewalk_width=float(rng.uniform(2.0, 4.0)),
                     kerb_height=float(rng.uniform(0.12, 0.18)),
                     backdrop_offset=float(rng.uniform(150.0, 190.0)))
    sun_az = rng.uniform(-np.pi, np.pi)
    sun_el = rng.uniform(np.radians(25), np.radians(60))
    self.sun = np.array([np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az),
                         np.sin(sun_el)])
    self.density = float(rng.uniform(0.6, 1.0))       # how built-up the street is
    self.tree_prob = float(rng.uniform(0.2, 0.8))
    self.ego_speed = float(rng.uniform(0.0, 15.0))
    self.ego_accel = float(rng.uniform(-0.4, 0.4))
    self.ego_lane_wobble = float(rng.uniform(0.0, 0.25))
    self.ego_wobble_period = float(rng.uniform(4.0, 10.0))
    self.ego_phase = rng.uniform(0, 2 * np.pi, 6)
    self.camera_pitch_deg = float(rng.uniform(-1.5, 0.5))
    self.skyline_seed = int(rng.integers(1 << 30))
    self.backdrop_colour = np.array([0.55, 0.60, 0.68]) * rng.uniform(0.8, 1.1)
    self.moving_cars = self._make_traffic(rng)

  def _make_traffic(self, rng: np.random.Generator) -> list[MovingCar]:
    lane = self.road.lane_width
    cars = []
    # Same direction, ahead of the ego in its lane, a little faster (never reach the ego).
    n_ahead = int(rng.integers(0, 3))
    speed_ahead = self.ego_speed + rng.uniform(0.5, 4.0)
    s = rng.uniform(14.0, 30.0)
    for _ in range(n_ahead):
      cars.append(self._car(rng, s, -0.5 * lane, speed_ahead))
      s += rng.uniform(12.0, 40.0)
    # Oncoming platoon (one speed, so they never overlap).
    n_oncoming = int(rng.integers(1, 6))
    speed_on = -rng.uniform(5.0, 14.0)
    s = rng.uniform(10.0, 60.0)
    for _ in range(n_oncoming):
      cars.append(self._car(rng, s, 0.5 * lane, speed_on))
      s += rng.uniform(12.0, 45.0)
    return cars

  def _car(self, rng, s0, t, speed) -> MovingCar:
    colour = tuple(float(c) for c in _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))])
    dims = (float(rng.uniform(4.1, 4.9)), float(rng.uniform(1.72, 1.92)),
            float(rng.uniform(1.40, 1.60)))
    return MovingCar(float(s0), float(t), float(speed), colour, dims, int(rng.integers(1 << 30)))

  # --------------------------------------------------------------------------------------------

  @functools.lru_cache(maxsize=64)
  def chunk(self, index: int) -> Primitives:
    """Static primitives whose anchor lies in s in [index*L, (index+1)*L), L = 40 m."""
    rng = np.random.default_rng([self.seed, 1, int(index) + (1 << 20)])
    b = _PrimBuilder()
    s_lo = index * CHUNK_LENGTH
    s_hi = s_lo + CHUNK_LENGTH
    road = self.road
    hw = road.half_width
    kerb = road.kerb_height
    for side in (-1.0, 1.0):
      # Buildings.
      cursor = s_lo + rng.uniform(0.0, 3.0)
      while cursor < s_hi - 4.0:
        if rng.uniform() > self.density:
          cursor += rng.uniform(6.0, 15.0)
          continue
        width = min(rng.uniform(8.0, 25.0), s_hi - cursor)
        if width < 4.0:
          break
        setback = rng.uniform(max(8.0, hw + road.sidewalk_width + 0.5), 30.0)
        if rng.uniform() < 0.5:
          setback = rng.uniform(max(8.0, hw + road.sidewalk_width + 0.5), 14.0)
        depth = rng.uniform(10.0, 20.0)
        height = rng.uniform(6.0, 30.0)
        floor_h = rng.uniform(2.9, 3.6)
        win_spacing = rng.uniform(2.2, 4.0)
        win_w = rng.uniform(0.45, 0.75)
        win_h = rng.uniform(0.40, 0.65)
        plain = rng.uniform() < 0.18
        colour = _FACADE_COLOURS[rng.integers(len(_FACADE_COLOURS))] * rng.uniform(0.85, 1.1)
        s_mid = cursor + 0.5 * width
        x, y, heading = road.to_world(s_mid, side * (setback + 0.5 * depth))
        b.add(BOX, (x, y, 0.5 * height + kerb - 0.05), heading,
              (0.5 * width, 0.5 * depth, 0.5 * height + 0.05),
              MAT_PLAIN_WALL if plain else MAT_FACADE, np.clip(colour, 0, 1),
              (floor_h, win_spacing, win_w, win_h), rng.integers(1 << 30))
        cursor += width + (rng.uniform(2.0, 12.0) if rng.uniform() < 0.3 else 0.0)
      # Poles (street lights, some with a sign).
      s = s_lo + rng.uniform(0.0, 25.0)
      while s < s_hi:
        x, y, heading = road.to_world(s, side * (hw + 0.45))
        h = rng.uniform(5.0, 8.0)
        r = rng.uniform(0.07, 0.12)
        b.add(CYLINDER, (x, y, kerb + 0.5 * h), 0.0, (r, r, 0.5 * h), MAT_POLE,
              (0.55, 0.56, 0.58), seed=rng.integers(1 << 30))
        if rng.uniform() < 0.4:
          sw = rng.uniform(0.6, 1.0)
          b.add(BOX, (x, y, kerb + rng.uniform(2.2, 3.0)), heading,
                (0.04, 0.5 * sw, 0.5 * sw * rng.uniform(0.7, 1.2)), MAT_SIGN,
                _SIGN_COLOURS[rng.integers(len(_SIGN_COLOURS))], seed=rng.integers(1 << 30))
        s += rng.uniform(18.0, 35.0)
      # Trees on the sidewalk.
      if rng.uniform() < self.tree_prob:
        s = s_lo + rng.uniform(0.0, 10.0)
        while s < s_hi:
          x, y, _ = road.to_world(s, side * (hw + road.sidewalk_width * rng.uniform(0.5, 0.8)))
          trunk_h = rng.uniform(1.8, 3.0)
          r = rng.uniform(0.12, 0.22)
          b.add(CYLINDER, (x, y, kerb + 0.5 * trunk_h), 0.0, (r, r, 0.5 * trunk_h), MAT_TRUNK,
                (0.35, 0.25, 0.17), seed=rng.integers(1 << 30))
          crown = np.array([rng.uniform(1.4, 2.6), 0.0, rng.uniform(1.6, 3.0)])
          crown[1] = crown[0] * rng.uniform(0.85, 1.15)
          green = np.array([0.22, 0.42, 0.16]) * rng.uniform(0.7, 1.2)
          b.add(ELLIPSOID, (x, y, kerb + trunk_h + 0.8 * crown[2]), rng.uniform(0, np.pi),
                crown, MAT_FOLIAGE, np.clip(green, 0, 1), seed=rng.integers(1 << 30))
          s += rng.uniform(7.0, 16.0)
      # Hedges / low walls along the verge.
      if rng.uniform() < 0.3:
        length = rng.uniform(5.0, 15.0)
        s = s_lo + rng.uniform(0.0, CHUNK_LENGTH - length)
        x, y, heading = road.to_world(s + 0.5 * length, side * (hw + road.sidewalk_width + 0.6))
        hh = rng.uniform(0.6, 1.4)
        b.add(BOX, (x, y, kerb + 0.5 * hh), heading, (0.5 * length, 0.4, 0.5 * hh), MAT_HEDGE,
              (0.25, 0.40, 0.18) if rng.uniform() < 0.6 else (0.62, 0.60, 0.56),
              seed=rng.integers(1 << 30))
      # Parked cars.
      if road.parking_width > 0:
        s = s_lo + rng.uniform(0.0, 4.0)
        while s < s_hi - 2.5:
          if rng.uniform() < 0.55:
            x, y, heading = road.to_world(s + 2.5, side * (road.lane_width + 1.0))
            add_car(b, x, y, heading + (np.pi if side > 0 else 0.0), rng, dynamic=False)
          s += rng.uniform(5.5, 8.0)
    return b.build()

  def static_primitives(self, s_lo: float, s_hi: float) -> Primitives:
    """Static primitives of every chunk overlapping [s_lo, s_hi]."""
    first = int(np.floor(s_lo / CHUNK_LENGTH)) - 1  # buildings extend past their chunk a bit
    last = int(np.floor(s_hi / CHUNK_LENGTH)) + 1
    return Primitives.concat([self.chunk(i) for i in range(first, last + 1)])

  def dynamic_primitives(self, time_s: float) -> Primitives:
    """The moving cars at time `time_s` (seconds since frame 0)."""
    b = _PrimBuilder()
    for car in self.moving_cars:
      s = car.s0 + car.speed * time_s
      x, y, heading = self.road.to_world(s, car.t)
      if car.speed < 0:
        heading = heading + np.pi
      add_car(b, float(x), float(y), float(heading), np.random.default_rng(car.seed),
              dynamic=True, colour=car.colour, dims=car.dims)
    return b.build()

  def primitives(self, time_s: float, s_lo: float, s_hi: float) -> Primitives:
    """All primitives near [s_lo, s_hi] at time `time_s`."""
    return Primitives.concat([self.static_primitives(s_lo, s_hi),
                              self.dynamic_primitives(time_s)])
