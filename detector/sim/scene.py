"""Random street scenes: ground, road, kerbs, buildings, vegetation, poles, traffic and people.

A scene is a set of solid primitives (yaw-rotated boxes and ellipsoids) plus labelled objects, each
owning some primitives. The ray caster sees only primitives; labels see only objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .profiles import SensorProfile


@dataclass
class Ground:
    """A gently undulating, slightly sloped ground: z = base + slope . (x, y) + waves."""

    base: float
    slope: tuple[float, float]
    amps: np.ndarray  # (K,)
    freqs: np.ndarray  # (K, 2) rad/m
    phases: np.ndarray  # (K,)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = self.base + self.slope[0] * x + self.slope[1] * y
        for a, (fx, fy), ph in zip(self.amps, self.freqs, self.phases, strict=True):
            z = z + a * np.sin(fx * x + fy * y + ph)
        return z


@dataclass
class SceneObject:
    """A labelled object: KITTI class and its LiDAR-frame box ``[x, y, z, l, w, h, yaw]``."""

    cls: str
    box: np.ndarray
    primitives: list[int] = field(default_factory=list)
    refl_gain: float = 1.0  # this object's own reflectance factor (a car's paint), on top of its class's


@dataclass
class Road:
    angle: float
    offset: float
    half_width: float
    sidewalk: float

    def to_world(self, s: np.ndarray | float, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        c, sn = np.cos(self.angle), np.sin(self.angle)
        return s * c - t * sn, s * sn + t * c + self.offset

    def to_road(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, sn = np.cos(self.angle), np.sin(self.angle)
        yy = y - self.offset
        return x * c + yy * sn, -x * sn + yy * c


class Scene:
    """Primitives and objects of one frame."""

    def __init__(self, ground: Ground, road: Road) -> None:
        self.ground = ground
        self.road = road
        self._boxes: list[tuple[float, ...]] = []  # cx cy cz l w h yaw albedo owner
        self._chamfers: list[tuple[float, float, float, float]] = []  # per box, see add_box
        self._transmit: list[float] = []  # per box, see add_box
        self._ells: list[tuple[float, ...]] = []  # cx cy cz rx ry rz albedo owner
        self.objects: list[SceneObject] = []
        self._discs: list[tuple[float, float, float]] = []

    # -- placement -------------------------------------------------------------------------------
    def free(self, x: float, y: float, r: float) -> bool:
        if x * x + y * y < (r + 2.2) ** 2:  # the ego vehicle stands at the origin
            return False
        for ox, oy, orad in self._discs:
            if (x - ox) ** 2 + (y - oy) ** 2 < (r + orad) ** 2:
                return False
        return True

    def reserve(self, x: float, y: float, r: float) -> None:
        self._discs.append((x, y, r))

    def add_box(
        self, cx, cy, bottom, l, w, h, yaw, albedo, owner=-1, chamfer=(0.0, 0.0, 0.0, 0.0), transmit=0.0
    ) -> int:
        """A yaw-rotated box; ``chamfer`` = (front run, front drop, rear run, rear drop) cuts its top front
        and top rear edges into slopes (a hood, a windscreen, a rear window). ``transmit``: the chance that
        a ray entering through any face but the top passes through the box without a return (glass)."""
        self._boxes.append((cx, cy, bottom + h / 2, l, w, h, yaw, albedo, owner))
        self._chamfers.append(tuple(float(v) for v in chamfer))
        self._transmit.append(float(transmit))
        return len(self._boxes) - 1

    def add_ellipsoid(self, cx, cy, cz, rx, ry, rz, albedo, owner=-1) -> int:
        self._ells.append((cx, cy, cz, rx, ry, rz, albedo, owner))
        return -(len(self._ells))  # negative ids name ellipsoids

    def add_object(self, cls: str, box: np.ndarray) -> SceneObject:
        obj = SceneObject(cls, np.asarray(box, dtype=np.float64))
        self.objects.append(obj)
        return obj

    @property
    def boxes(self) -> np.ndarray:
        return np.array(self._boxes, dtype=np.float64).reshape(-1, 9)

    @property
    def chamfers(self) -> np.ndarray:
        return np.array(self._chamfers, dtype=np.float64).reshape(-1, 4)

    @property
    def transmits(self) -> np.ndarray:
        return np.array(self._transmit, dtype=np.float64)

    @property
    def ellipsoids(self) -> np.ndarray:
        return np.array(self._ells, dtype=np.float64).reshape(-1, 8)

    def label_boxes(self) -> np.ndarray:
        return np.array([o.box for o in self.objects]).reshape(-1, 7)


# -- object builders ------------------------------------------------------------------------------
def _car(scene: Scene, rng: np.random.Generator, x, y, yaw, prof: SensorProfile) -> None:
    l = float(np.clip(rng.normal(*prof.car_length), *prof.car_length_range))
    w = float(np.clip(rng.normal(*prof.car_width), *prof.car_width_range))
    h = float(np.clip(rng.normal(*prof.car_height), *prof.car_height_range))
    z0 = float(scene.ground.height(np.array(x), np.array(y)))
    obj = scene.add_object("Car", np.array([x, y, z0 + h / 2, l, w, h, yaw]))
    paint = float(rng.uniform(0.15, 0.8))
    if prof.vehicle_refl_spread > 0:  # drawn only when asked, so that worlds without it stay bit for bit
        obj.refl_gain = float(np.exp(prof.vehicle_refl_spread * rng.standard_normal()))
    c, s = np.cos(yaw), np.sin(yaw)
    k = len(scene.objects) - 1
    clear = 0.18
    body_h = float(rng.uniform(0.5, 0.6)) * h
    # the label box holds the car with some slack all round, as an annotator's box does
    l, w = l - 2 * prof.body_inset, w - 2 * prof.body_inset
    # the body: a sloped hood in front, a shorter slope at the boot
    hood = (0.22 * l, 0.35 * (body_h - clear), 0.1 * l, 0.25 * (body_h - clear))
    obj.primitives.append(scene.add_box(x, y, z0 + clear, l, w, body_h - clear, yaw, paint, k, hood))
    # wheels below the body, so the body does not float, set into the body's corners (wheel arches)
    for sl in (0.32, -0.32):
        for sw in (0.5, -0.5):
            wx = x + c * sl * l - s * sw * (w - 0.25)
            wy = y + s * sl * l + c * sw * (w - 0.25)
            obj.primitives.append(scene.add_box(wx, wy, z0, 0.62, 0.22, clear + 0.12, yaw, 0.05, k))
    # the greenhouse: windscreen and rear window slopes, dark glass that passes some of the laser's rays
    # (``glass_transmit``; the roof, the top face, stays opaque)
    cab_l = l * float(rng.uniform(0.5, 0.65))
    shift = -l * float(rng.uniform(0.0, 0.1))
    cab_h = h - body_h
    glass = (0.4 * cab_l, 0.9 * cab_h, 0.25 * cab_l, 0.8 * cab_h)
    obj.primitives.append(
        scene.add_box(
            x + c * shift,
            y + s * shift,
            z0 + body_h,
            cab_l,
            0.86 * w,
            cab_h,
            yaw,
            0.08,
            k,
            glass,
            transmit=prof.glass_transmit,
        )
    )


def _van(scene: Scene, rng: np.random.Generator, x, y, yaw) -> None:
    l, w, h = rng.uniform(4.8, 5.8), rng.uniform(1.9, 2.1), rng.uniform(1.9, 2.5)
    z0 = float(scene.ground.height(np.array(x), np.array(y)))
    obj = scene.add_object("Van", np.array([x, y, z0 + h / 2, l, w, h, yaw]))
    k = len(scene.objects) - 1
    obj.primitives.append(scene.add_box(x, y, z0 + 0.2, l, w, h - 0.2, yaw, float(rng.uniform(0.3, 0.8)), k))


def _truck(scene: Scene, rng: np.random.Generator, x, y, yaw) -> None:
    l, w, h = rng.uniform(8.0, 13.0), rng.uniform(2.4, 2.6), rng.uniform(3.0, 3.8)
    z0 = float(scene.ground.height(np.array(x), np.array(y)))
    obj = scene.add_object("Truck", np.array([x, y, z0 + h / 2, l, w, h, yaw]))
    k = len(scene.objects) - 1
    c, s = np.cos(yaw), np.sin(yaw)
    cab = 2.3
    fx, fy = x + c * (l / 2 - cab / 2), y + s * (l / 2 - cab / 2)
    obj.primitives.append(scene.add_box(fx, fy, z0 + 0.4, cab, w, h * 0.8 - 0.4, yaw, 0.5, k))
    bx, by = x - c * cab / 2, y - s * cab / 2
    obj.primitives.append(scene.add_box(bx, by, z0 + 1.0, l - cab - 0.2, w, h - 1.0, yaw, 0.6, k))


def _pedestrian(scene: Scene, rng: np.random.Generator, x, y, yaw) -> None:
    h = rng.uniform(1.5, 1.9)
    z0 = float(scene.ground.height(np.array(x), np.array(y)))
    obj = scene.add_object("Pedestrian", np.array([x, y, z0 + h / 2, 0.6, 0.5, h, yaw]))
    k = len(scene.objects) - 1
    obj.primitives.append(scene.add_box(x, y, z0, 0.35, 0.4, h * 0.82, yaw, float(rng.uniform(0.2, 0.6)), k))
    obj.primitives.append(scene.add_ellipsoid(x, y, z0 + h * 0.91, 0.12, 0.12, h * 0.09, 0.3, k))


def _cyclist(scene: Scene, rng: np.random.Generator, x, y, yaw) -> None:
    h = rng.uniform(1.6, 1.9)
    z0 = float(scene.ground.height(np.array(x), np.array(y)))
    obj = scene.add_object("Cyclist", np.array([x, y, z0 + h / 2, 1.75, 0.6, h, yaw]))
    k = len(scene.objects) - 1
    obj.primitives.append(scene.add_box(x, y, z0, 1.7, 0.08, 1.0, yaw, 0.4, k))
    obj.primitives.append(
        scene.add_box(x, y, z0 + 0.9, 0.5, 0.45, h - 0.9, yaw, float(rng.uniform(0.2, 0.6)), k)
    )


def _tree(scene: Scene, rng: np.random.Generator, x, y) -> None:
    z0 = float(scene.ground.height(np.array(x), np.array(y)))
    trunk = rng.uniform(1.8, 3.0)
    scene.add_box(x, y, z0, 0.3, 0.3, trunk, 0.0, 0.35)
    r = rng.uniform(1.2, 2.6)
    scene.add_ellipsoid(
        x, y, z0 + trunk + r * 0.8, r, r, r * rng.uniform(0.8, 1.2), float(rng.uniform(0.25, 0.45))
    )


def _bush(scene: Scene, rng: np.random.Generator, x, y) -> None:
    z0 = float(scene.ground.height(np.array(x), np.array(y)))
    r = rng.uniform(0.5, 1.3)
    scene.add_ellipsoid(x, y, z0 + r * 0.5, r * rng.uniform(1, 2), r, r * 0.8, float(rng.uniform(0.25, 0.45)))


# -- the scene ------------------------------------------------------------------------------------
S_MIN, S_MAX = -45.0, 95.0  # along-road extent of a scene, metres (the sensor at 0)


def make_scene(prof: SensorProfile, rng: np.random.Generator) -> Scene:
    """One random street scene around a sensor at the origin, on the road. The steps draw from ``rng`` in
    a fixed order, so a seed gives the same scene."""
    ground = _ground(prof, rng)
    road = _road(prof, rng)
    scene = Scene(ground, road)
    place = _placer(scene, rng, road)
    cross_s = float(rng.uniform(15, 70)) if rng.random() < 0.5 else None  # a cross street, or none
    cross_half = float(rng.uniform(5, 8))
    for side in (-1, 1):
        _roadside(scene, rng, prof, side, cross_s, cross_half, place)
    _parked_cars(rng, prof, road, place)
    _traffic(rng, prof, road, place)
    if cross_s is not None:
        _cross_traffic(rng, prof, road, cross_s, place)
    return scene


def _ground(prof: SensorProfile, rng: np.random.Generator) -> Ground:
    k = 3
    return Ground(
        base=-prof.mount_height + float(rng.normal(0, 0.03)),
        slope=(float(rng.normal(0, 0.004)), float(rng.normal(0, 0.004))),
        amps=rng.uniform(0.02, 0.08, k),
        freqs=rng.normal(0, 0.12, (k, 2)),
        phases=rng.uniform(0, 2 * np.pi, k),
    )


def _road(prof: SensorProfile, rng: np.random.Generator) -> Road:
    return Road(
        angle=float(rng.normal(0, 0.12)),
        offset=float(rng.uniform(-2.5, 2.5)),
        half_width=float(rng.uniform(*prof.road_half_width)),
        sidewalk=float(rng.uniform(2.0, 4.0)),
    )


def _placer(scene: Scene, rng: np.random.Generator, road: Road):
    """``place(kind, s, t, yaw, radius, *args)``: an object at road coordinates if its disc is free."""

    def place(kind, s_pos, t_pos, yaw, r, *args) -> bool:
        x, y = road.to_world(s_pos, t_pos)
        x, y = float(x), float(y)
        if not scene.free(x, y, r):
            return False
        scene.reserve(x, y, r)
        kind(scene, rng, x, y, yaw, *args)
        return True

    return place


def _roadside(scene: Scene, rng, prof: SensorProfile, side: int, cross_s, cross_half: float, place) -> None:
    """One side of the street: kerb and sidewalk slabs (cut at a cross street), buildings, walls or a
    parking lot behind them, then poles, vegetation and pedestrians on the sidewalk."""
    road, ground = scene.road, scene.ground
    t_mid = side * (road.half_width + road.sidewalk / 2)
    pieces = (
        [(S_MIN, S_MAX)]
        if cross_s is None
        else [(S_MIN, cross_s - cross_half), (cross_s + cross_half, S_MAX)]
    )
    for a, b in pieces:
        mid = (a + b) / 2
        x, y = road.to_world(mid, t_mid)
        zc = float(ground.height(np.array(x), np.array(y)))
        scene.add_box(float(x), float(y), zc - 0.6, b - a, road.sidewalk, 0.75, road.angle, 0.3)
        t_b = side * (road.half_width + road.sidewalk)
        if rng.random() < prof.parking_lot_share:
            _parking_lot(scene, rng, prof, road, a, b, side, t_b)
            continue
        _frontage(scene, rng, prof, side, a, b, t_b)
    for _ in range(int(rng.integers(3, 9))):  # poles
        sp = float(rng.uniform(S_MIN, S_MAX))
        x, y = road.to_world(sp, side * (road.half_width + 0.4))
        if scene.free(float(x), float(y), 0.3):
            z0 = float(ground.height(np.array(x), np.array(y)))
            scene.add_box(float(x), float(y), z0, 0.18, 0.18, float(rng.uniform(3, 8)), 0.0, 0.6)
            scene.reserve(float(x), float(y), 0.3)
    for _ in range(int(rng.integers(*prof.vegetation_per_side))):
        x, y = road.to_world(float(rng.uniform(S_MIN, S_MAX)), side * (road.half_width + road.sidewalk * 0.7))
        if scene.free(float(x), float(y), 1.5):
            scene.reserve(float(x), float(y), 1.5)
            (_tree if rng.random() < 0.6 else _bush)(scene, rng, float(x), float(y))
    for _ in range(int(rng.integers(0, 5))):
        place(
            _pedestrian,
            float(rng.uniform(S_MIN, S_MAX)),
            side * (road.half_width + rng.uniform(0.5, road.sidewalk - 0.5)),
            road.angle + (0 if rng.random() < 0.5 else np.pi) + rng.normal(0, 0.3),
            0.5,
        )


def _frontage(scene: Scene, rng, prof: SensorProfile, side: int, a: float, b: float, t_b: float) -> None:
    """Buildings, or walls with vegetation behind them, along one sidewalk piece from ``a`` to ``b``."""
    road, ground = scene.road, scene.ground
    pos = a
    while pos < b - 4:
        length = float(rng.uniform(8, 30))
        gap = float(rng.uniform(0, 8))
        e = min(pos + length, b)
        depth = float(rng.uniform(6, 14))
        setback = float(rng.uniform(*prof.building_setback))
        t_c = t_b + side * (setback + depth / 2)
        bx, by = road.to_world((pos + e) / 2, t_c)
        z0 = float(ground.height(np.array(bx), np.array(by)))
        if rng.random() < 0.8:
            scene.add_box(
                float(bx),
                float(by),
                z0 - 0.3,
                e - pos,
                depth,
                float(rng.uniform(3.5, 14)),
                road.angle,
                float(rng.uniform(0.25, 0.6)),
            )
            scene.reserve(float(bx), float(by), 0.5 * float(np.hypot(e - pos, depth)))
            _front_yard(scene, rng, prof, side, pos, e, t_b, setback)
        else:  # a wall with vegetation behind it
            wx, wy = road.to_world((pos + e) / 2, t_b + side * setback)
            scene.add_box(
                float(wx), float(wy), z0 - 0.3, e - pos, 0.3, float(rng.uniform(1.0, 2.5)), road.angle, 0.4
            )
            for _ in range(int(rng.integers(1, 4))):
                tx, ty = road.to_world(rng.uniform(pos, e), t_b + side * (setback + rng.uniform(1.5, 6)))
                _tree(scene, rng, float(tx), float(ty))
        pos = e + gap


def _front_yard(
    scene: Scene, rng, prof: SensorProfile, side: int, a: float, b: float, t_b: float, setback: float
) -> None:
    """What stands between the sidewalk and a building set back from it: a fence or hedge along the
    property line (chance ``yard_fence``), bushes in the yard. Nothing is drawn from ``rng`` for a
    profile without yards, so its scenes stay as they were."""
    if prof.yard_fence <= 0 and prof.yard_bushes[1] <= 0:
        return
    road, ground = scene.road, scene.ground
    if rng.random() < prof.yard_fence:
        fx, fy = road.to_world((a + b) / 2, t_b + side * 0.15)
        z0 = float(ground.height(np.array(fx), np.array(fy)))
        height = float(rng.uniform(*prof.yard_fence_height))
        scene.add_box(
            float(fx), float(fy), z0 - 0.1, b - a, 0.25, height, road.angle, float(rng.uniform(0.2, 0.45))
        )
    if setback > 2.0:
        for _ in range(int(rng.integers(prof.yard_bushes[0], prof.yard_bushes[1] + 1))):
            x, y = road.to_world(
                float(rng.uniform(a, b)), t_b + side * float(rng.uniform(1.0, setback - 1.0))
            )
            _bush(scene, rng, float(x), float(y))


def _parked_cars(rng, prof: SensorProfile, road: Road, place) -> None:
    """Cars (and some vans) parked along both kerbs."""
    for side in (-1, 1):
        pos = S_MIN + float(rng.uniform(0, 6))
        while pos < S_MAX:
            if rng.random() < prof.kerb_parking * prof.traffic:
                u = rng.random()
                if prof.parked_with_traffic is None:
                    turned = u >= 0.7
                else:  # right-hand traffic: the lane beside the kerb at t < 0 runs along the road
                    turned = (u < prof.parked_with_traffic) == (side > 0)
                heading = road.angle + (np.pi if turned else 0.0) + float(rng.normal(0, 0.04))
                t_pos = side * (road.half_width - 1.1 - rng.uniform(0, 0.3))
                if rng.random() < 0.1:
                    place(_van, pos, t_pos, heading, 3.0)
                else:
                    place(_car, pos, t_pos, heading, 2.4, prof)
            pos += float(rng.uniform(*prof.kerb_gap))


def _traffic(rng, prof: SensorProfile, road: Road, place) -> None:
    """Moving traffic in the lanes, both directions: cars, vans, trucks, cyclists."""
    for _ in range(int(rng.poisson(prof.lane_traffic * prof.traffic))):
        lane = float(rng.choice([-1, 1]))
        heading = road.angle + (0.0 if lane < 0 else np.pi) + float(rng.normal(0, 0.03))
        t_pos = lane * road.half_width * float(rng.uniform(0.15, 0.5))
        sp = float(rng.uniform(S_MIN + 5, S_MAX))
        u = rng.random()
        if u < 0.08:
            place(_truck, sp, t_pos, heading, 6.5)
        elif u < 0.16:
            place(_van, sp, t_pos, heading, 3.0)
        elif u < 0.22:
            place(_cyclist, sp, t_pos, heading, 1.0)
        else:
            place(_car, sp, t_pos, heading, 2.4, prof)


def _cross_traffic(rng, prof: SensorProfile, road: Road, cross_s: float, place) -> None:
    """Cars on the cross street, turning, any heading."""
    for _ in range(int(rng.integers(0, prof.cross_cars_max + 1))):
        t_pos = float(rng.choice([-1, 1])) * float(rng.uniform(road.half_width + 3, 40))
        heading = road.angle + np.pi / 2 * float(rng.choice([-1, 1])) + float(rng.normal(0, 0.3))
        place(_car, cross_s + float(rng.uniform(-2.5, 2.5)), t_pos, heading, 2.4, prof)


def _parking_lot(scene, rng, prof, road: Road, a, b, side, t_b) -> None:
    """Rows of cars parked across the street direction, some with random headings."""
    depth = float(rng.uniform(10, 25))
    for row_t in np.arange(3.0, depth, 6.0):
        pos = a + float(rng.uniform(0, 2))
        while pos < b - 2:
            if rng.random() < 0.6 * prof.traffic:
                if rng.random() < 0.8:
                    heading = (
                        road.angle
                        + side * np.pi / 2
                        + (0 if rng.random() < 0.5 else np.pi)
                        + rng.normal(0, 0.08)
                    )
                else:
                    heading = float(rng.uniform(-np.pi, np.pi))
                x, y = road.to_world(pos, t_b + side * row_t)
                if scene.free(float(x), float(y), 2.4):
                    scene.reserve(float(x), float(y), 2.4)
                    _car(scene, rng, float(x), float(y), float(heading), prof)
            pos += float(rng.uniform(2.6, 3.5))
