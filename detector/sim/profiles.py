"""Sensor and world profiles of the two synthetic domains (stand-ins for KITTI and nuScenes)."""

from __future__ import annotations

import ast
import dataclasses
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SensorProfile:
    """A spinning LiDAR and the car-size mix of the city it drives in."""

    name: str
    index: int  # part of the random seed, so two profiles never share a scene
    n_beams: int
    elev_max_deg: float
    elev_min_deg: float
    azimuth_steps: int
    mount_height: float
    max_range: float
    range_noise: float  # std of the range error (m)
    dropout: float  # probability that a return is lost
    far_dropout: float  # extra loss probability at max range for dark surfaces
    angle_noise_deg: float  # beam pointing jitter
    car_length: tuple[float, float]  # mean, std (m)
    car_width: tuple[float, float]
    car_height: tuple[float, float]
    traffic: float  # scales the number of cars
    # Beam elevations: blocks of (top deg, bottom deg, lasers), e.g. the HDL-64E's two laser blocks;
    # empty = ``n_beams`` uniformly spaced from ``elev_max_deg`` to ``elev_min_deg``.
    elevation_blocks: tuple[tuple[float, float, int], ...] = ()
    # Reflectance: gain * albedo**gamma * ((1 - incidence) + incidence * cos_inc) + noise, clipped to
    # [0, 1] and floored to ``quantum``; a return whose received power (reflectance * (ref_range / r)**2)
    # falls below ``zero_power`` reads 0, as the HDL-64E reports weak far returns.
    refl_gain: float = 1.0
    refl_gamma: float = 1.0
    refl_incidence: float = 0.75
    refl_noise: float = 0.03
    refl_rel_noise: float = 0.0  # multiplicative (log-normal) noise per return
    refl_quantum: float = 0.0
    refl_ref_range: float = 10.0
    refl_zero_power: float = 0.0
    refl_zero_prob: float = 0.0  # chance that a black surface (reflectance 0) reports 0, scaled by 1 - r
    # Vehicle surfaces (clear-coated paint, glass, tyres) send little diffuse power back at the laser's
    # wavelength: their reflectance is scaled by ``vehicle_refl_scale`` (real KITTI cars read 0 for ~60 %
    # of their returns even within 10 m).
    vehicle_refl_scale: float = 1.0
    # Cars differ in paint: each car's reflectance is scaled by exp(spread * N(0, 1)) on top of
    # ``vehicle_refl_scale`` (0: every car alike but for its albedo)
    vehicle_refl_spread: float = 0.0
    # Detection threshold: a return is seen with probability 1 / (1 + (detect_power / P) ** detect_slope),
    # P = noise-free reflectance * (refl_ref_range / r) ** 2, the received power; 0 turns it off. Weak
    # (dark, far) surfaces lose returns first, as dark cars beyond ~30 m do in real scans.
    detect_power: float = 0.0
    detect_slope: float = 3.0
    # Labelling, as KITTI's annotators did: an object needs a 2D box at least ``label_min_height_px`` tall
    # and ``label_min_points`` LiDAR returns to be labelled; one that falls short but is seen by some ray
    # becomes DontCare (its 3D box kept, an ignore region), one that no ray reaches gets no label.
    label_min_height_px: float = 0.0
    label_min_points: int = 0
    # the city: road half width, building setback behind the sidewalk, trees / bushes per side (m, counts)
    road_half_width: tuple[float, float] = (4.5, 8.5)
    building_setback: tuple[float, float] = (0.5, 6.0)
    vegetation_per_side: tuple[int, int] = (0, 6)
    # front yards of buildings set back from the sidewalk: a fence or hedge along the property line (chance,
    # height range, m) and bushes in the yard (count range); none by default
    yard_fence: float = 0.0
    yard_fence_height: tuple[float, float] = (0.8, 1.6)
    yard_bushes: tuple[int, int] = (0, 0)
    # the layout: a lot of cars parked across the street on this share of roadside stretches; parked cars
    # along each kerb (chance per slot, times ``traffic``; metres between slots); moving vehicles in the
    # lanes (Poisson mean, times ``traffic``); cars on a cross street (0 .. this many)
    parking_lot_share: float = 0.3
    kerb_parking: float = 0.55
    kerb_gap: tuple[float, float] = (4.8, 9.0)
    lane_traffic: float = 6.0
    cross_cars_max: int = 4
    # kerbside cars face their own lane's direction of travel (right-hand traffic: the right kerb's along
    # the sensor's road direction, the left kerb's against it) with this chance; None: 70 % face along the
    # road on either kerb (the older rule, nuscenes32's)
    parked_with_traffic: float | None = None
    # the chance that a ray meeting a car's windows (the greenhouse's sides, windscreen and rear window;
    # not its roof) passes through without a return, as near-infrared light passes through clear glass
    glass_transmit: float = 0.0
    # the car body stands this far (m) inside its label box on every side: annotators' boxes have slack
    body_inset: float = 0.0
    car_length_range: tuple[float, float] = (3.2, 5.6)
    car_width_range: tuple[float, float] = (1.45, 2.1)
    car_height_range: tuple[float, float] = (1.3, 1.95)

    def __post_init__(self) -> None:
        if self.parked_with_traffic is not None and not 0.0 <= self.parked_with_traffic <= 1.0:
            raise ValueError(f"parked_with_traffic must be None or in [0, 1], got {self.parked_with_traffic}")
        if not 0.0 <= self.glass_transmit <= 1.0:
            raise ValueError(f"glass_transmit must be in [0, 1], got {self.glass_transmit}")
        if not 0.0 <= self.vehicle_refl_spread <= 3.0:
            raise ValueError(f"vehicle_refl_spread must be in [0, 3], got {self.vehicle_refl_spread}")

    def elevations_deg(self) -> list[float]:
        """Beam elevation angles, top to bottom (degrees)."""
        if not self.elevation_blocks:
            step = (self.elev_min_deg - self.elev_max_deg) / max(self.n_beams - 1, 1)
            return [self.elev_max_deg + i * step for i in range(self.n_beams)]
        out: list[float] = []
        for top, bottom, n in self.elevation_blocks:
            step = (bottom - top) / max(n - 1, 1)
            out.extend(top + i * step for i in range(n))
        return out


PROFILES: dict[str, SensorProfile] = {
    "kitti64": SensorProfile(
        name="kitti64",
        index=0,
        n_beams=64,
        elev_max_deg=2.0,
        elev_min_deg=-24.8,
        azimuth_steps=2048,
        mount_height=1.73,
        max_range=120.0,
        range_noise=0.02,
        dropout=0.02,
        far_dropout=0.45,
        angle_noise_deg=0.01,
        # KITTI's cars (label_2 statistics): 3.88 x 1.63 x 1.53 m, height std ~0.14 m
        car_length=(3.88, 0.40),
        car_width=(1.63, 0.10),
        car_height=(1.52, 0.14),
        traffic=0.5,  # ~5.0 labelled cars in the camera view (real KITTI: 4.3); 0.7 gave 4.7 while buildings
        # stood at the sidewalk and their reserved ground kept cars off the kerb beside them; 1.0 gave ~23
        # HDL-64E: two laser blocks of 32, the upper one denser. Nominal +2.0 .. -8.33 and -8.83 .. -24.33
        # deg; the returns of real KITTI scans (8-40 m) put the upper block at about +3.0 .. -8.4 deg
        # (0.37 deg apart) and the lower one at -8.9 .. -24.4 (0.5 deg): the sensor as mounted, measured.
        elevation_blocks=((3.0, -8.4, 32), (-8.9, -24.4, 32)),
        refl_gain=0.55,
        refl_gamma=0.35,
        refl_incidence=0.15,
        refl_zero_prob=0.1,
        refl_noise=0.03,
        refl_rel_noise=0.3,
        refl_quantum=0.01,
        refl_ref_range=10.0,
        refl_zero_power=0.02,
        # real KITTI cars: ~60 % of their returns read 0 within 10 m, ~90 % beyond 30 m, and they lose
        # returns beyond ~30 m (median points per car 42 at 30-40 m, 20 at 40-50 m; dev frames)
        vehicle_refl_scale=0.07,
        # cars differ in paint (white to black): a log-normal gain per car, sigma 0.8 (p10 / p90 0.36 /
        # 2.8x). Alike cars (0) left the 50-60 m band at 0.70x the real median points per car (4 real
        # cars, interval 14-22), the labelled cars there all dim ones just over the 10-return rule; with
        # bright cars seen farther and the threshold 0.0012 -> 0.0014 the bands of >= 10 real cars hold
        # 0.80-1.12x and 50-60 m 0.86x (800 simulated frames, reports/realism, column "paint (car to
        # car), fewer lots"; 0.77-1.15x and 0.92x on a seed-1 world)
        vehicle_refl_spread=0.8,
        detect_power=0.0014,
        detect_slope=2.5,
        # KITTI's labelled cars (dev frames): 2D boxes from 18 px up, 95 % with >= 10 returns
        label_min_height_px=18.0,
        # KITTI's cars are seen end-on (front or rear to the sensor) 97 % of the time (dev frames,
        # reports/realism); lots across the street on 30 % of roadside stretches made half the cars beyond
        # 20 m side-on. Rarer lots and cross traffic, denser kerbside rows and lanes keep ~4 labelled cars
        # per camera view (real: 4.3).
        # lots on 2 % of stretches (5 % until 2026-12-24): of the side-on labelled cars beyond 40 m, 19 of
        # 26 stood in lots (200 frames; real dev frames: 1 of 28 side-on there; none: 0.95 end-on there);
        # end-on beyond 40 m 0.81 -> 0.89 (800 frames, reports/realism; real 0.96)
        parking_lot_share=0.02,
        kerb_parking=0.9,
        kerb_gap=(4.8, 7.5),
        lane_traffic=8.0,
        cross_cars_max=2,
        # real KITTI's kerbside rows face their lane's traffic: left of the sensor 82 of 86 cars face it,
        # right of it 9 of 10 face away (dev frames, reports/realism); 90 %: the rest one-way streets
        parked_with_traffic=0.9,
        # a real car's nearest return lies 0.13-0.17 m inside its KITTI box (dev frames, reports/realism);
        # a body filling the box put it 0.02-0.03 m inside, and taught boxes that sit on the returns
        body_inset=0.12,
        # real cars' returns lie low on the body: of the camera-view cars' returns, pooled, 0.110 / 0.099
        # / 0.069 lie above 0.8 of the box height at 0-20 / 20-40 / 40-80 m in the dev frames, against the
        # simulator's 0.152 / 0.156 / 0.104 with opaque glass (0.104 / 0.105 / 0.064 now), and real windows
        # return little (near-infrared light passes through clear glass). 40 % of the rays meeting a
        # window pass (reports/realism, column "glass"; 60 % thinned the cars at 10-30 m to 0.81-0.84x
        # the real median)
        glass_transmit=0.4,
        label_min_points=10,
        # Karlsruhe's streets: narrower, more trees; front yards before the buildings. The structure 2-3 m
        # above the ground beside the sensor starts at a median 15.4 m to the side in the real dev frames
        # (reports/realism, p10 / p90 8.8 / 20.1); buildings 0-3 m behind the sidewalk put it at 9.1 m and
        # left real frames with twice the simulated returns at 20-70 m. 5-11 m: 15.0 m (9.8 / 18.3)
        road_half_width=(3.5, 7.0),
        building_setback=(5.0, 11.0),
        # front yards: open ground raised the ground fraction to 0.68 (real 0.63); fences and bushes: 0.65
        yard_fence=0.6,
        yard_bushes=(0, 3),
        vegetation_per_side=(2, 9),
        car_length_range=(3.0, 5.8),
        car_width_range=(1.4, 2.1),
        car_height_range=(1.2, 2.1),
    ),
    "nuscenes32": SensorProfile(
        name="nuscenes32",
        index=1,
        n_beams=32,
        elev_max_deg=10.0,
        elev_min_deg=-30.0,
        azimuth_steps=1084,
        mount_height=1.84,
        max_range=90.0,
        range_noise=0.05,
        dropout=0.08,
        far_dropout=0.45,
        angle_noise_deg=0.04,
        car_length=(4.6, 0.4),
        car_width=(1.88, 0.1),
        car_height=(1.68, 0.12),
        traffic=1.2,
    ),
}


def get_profile(name: str) -> SensorProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown sensor profile {name!r} (known: {', '.join(PROFILES)})") from None


FIXED_FIELDS = ("name", "index")  # a profile's identity and seed stream: never overridden


def with_overrides(prof: SensorProfile, overrides: dict[str, str]) -> SensorProfile:
    """``prof`` with some fields set from text (``calidet simulate --set field=value``): each value is a
    Python literal of the field's current type (a number, a tuple of the same length, or None where the
    field allows it), so an experiment's world is one command, not a patched source tree."""
    if not overrides:
        return prof
    fields = {f.name: f for f in dataclasses.fields(prof)}
    changes: dict[str, object] = {}
    for key, text in overrides.items():
        if key not in fields or key in FIXED_FIELDS:
            known = ", ".join(k for k in fields if k not in FIXED_FIELDS)
            raise ValueError(f"--set {key}: not a settable profile field (settable: {known})")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError, OverflowError, MemoryError, RecursionError):
            raise ValueError(f"--set {key}={text}: not a Python literal") from None
        changes[key] = _coerce(key, value, getattr(prof, key), "None" in str(fields[key].type))
    return dataclasses.replace(prof, **changes)


def _coerce(key: str, value: object, current: object, optional: bool) -> object:
    """``value`` in the shape and element types of ``current`` (ints stay ints, floats accept ints)."""
    if value is None:
        if optional:
            return None
        raise ValueError(f"--set {key}: None is not allowed here")
    if current is None:  # an optional field unset today: a number
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"--set {key}: expected a finite number or None, got {value!r}")
        return float(value)
    if isinstance(current, tuple):
        if not current:
            raise ValueError(f"--set {key}: its default is empty, so its element types are unknown here")
        if not isinstance(value, tuple | list):
            raise ValueError(f"--set {key}: expected a tuple like {current!r}, got {value!r}")
        if current and not isinstance(current[0], tuple) and len(value) != len(current):
            raise ValueError(f"--set {key}: expected {len(current)} values like {current!r}, got {value!r}")
        if current and isinstance(current[0], tuple):  # a tuple of tuples (elevation blocks)
            return tuple(
                _coerce(key, tuple(v) if isinstance(v, list) else v, current[0], False) for v in value
            )
        return tuple(_coerce(key, v, c, False) for v, c in zip(value, current, strict=True))
    if isinstance(current, bool) or isinstance(value, bool):
        raise ValueError(f"--set {key}: booleans are not profile values")
    if isinstance(current, int):
        if not isinstance(value, int):
            raise ValueError(f"--set {key}: expected an integer, got {value!r}")
        return value
    if isinstance(current, float):
        if not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"--set {key}: expected a finite number, got {value!r}")
        return float(value)
    raise ValueError(f"--set {key}: this field cannot be set from the command line")


def overrides_text(prof: SensorProfile, keys: list[str] | dict[str, str]) -> str:
    """One canonical line for a world's stamp: the set fields in name order, each with the value the
    profile holds (``0`` and ``0.0`` name the same world)."""
    return ",".join(f"{k}={getattr(prof, k)!r}" for k in sorted(keys))
