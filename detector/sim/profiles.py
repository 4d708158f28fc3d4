"""Sensor and world profiles of the two synthetic domains (stand-ins for KITTI and nuScenes)."""

from __future__ import annotations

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
        far_dropout=0.25,
        angle_noise_deg=0.01,
        car_length=(3.9, 0.3),
        car_width=(1.62, 0.08),
        car_height=(1.50, 0.08),
        traffic=1.0,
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
