"""The ray caster: one return per ray, the nearest surface, so objects occlude each other."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .profiles import SensorProfile
from .scene import Scene

VEHICLES = ("Car", "Van", "Truck")  # painted bodies: ``SensorProfile.vehicle_refl_scale`` applies


@dataclass
class Scan:
    points: np.ndarray  # (N, 4) float32 x y z reflectance
    hit_owner: np.ndarray  # (N,) object index of each point, -1 for background
    rays_alone: np.ndarray  # (n_objects,) rays that would hit each object were it alone
    rays_visible: np.ndarray  # (n_objects,) rays whose nearest hit is the object


def ray_directions(
    prof: SensorProfile, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit ray directions (B, K, 3) plus the elevation and azimuth grids (radians)."""
    elev = np.deg2rad(np.asarray(prof.elevations_deg()))
    az = np.arange(prof.azimuth_steps) * (2 * np.pi / prof.azimuth_steps) - np.pi
    shape = (len(elev), prof.azimuth_steps)
    e = elev[:, None] + np.deg2rad(prof.angle_noise_deg) * rng.standard_normal(shape)
    a = az[None, :] + np.deg2rad(prof.angle_noise_deg) * rng.standard_normal(shape)
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
    return d, elev, az


def _azimuth_window(cx, cy, radius, n_az: int) -> np.ndarray:
    """Azimuth indices of the rays that can reach a disc of ``radius`` around (cx, cy)."""
    dist = float(np.hypot(cx, cy))
    if dist <= radius + 0.05:
        return np.arange(n_az)
    half = float(np.arcsin(min(1.0, radius / dist)))
    step = 2 * np.pi / n_az
    centre = float(np.arctan2(cy, cx))
    lo = int(np.floor((centre - half + np.pi) / step)) - 1
    hi = int(np.ceil((centre + half + np.pi) / step)) + 1
    return np.arange(lo, hi + 1) % n_az


def _elevation_window(elev: np.ndarray, dist: float, radius: float, z_lo: float, z_hi: float) -> np.ndarray:
    r_min = max(dist - radius, 0.1)
    r_max = dist + radius
    e_hi = np.arctan2(z_hi, r_min if z_hi > 0 else r_max)
    e_lo = np.arctan2(z_lo, r_min if z_lo < 0 else r_max)
    pad = np.deg2rad(0.3)
    return np.nonzero((elev >= e_lo - pad) & (elev <= e_hi + pad))[0]


def cast(scene: Scene, prof: SensorProfile, rng: np.random.Generator) -> Scan:
    """Ray-cast the scene from a sensor at the origin; noise and dropout per profile."""
    d, elev, _ = ray_directions(prof, rng)
    n_b, n_a = d.shape[:2]
    t_best = np.full((n_b, n_a), np.inf)
    albedo = np.zeros((n_b, n_a))
    cos_inc = np.ones((n_b, n_a))
    owner = np.full((n_b, n_a), -1, dtype=np.int64)
    n_obj = len(scene.objects)
    alone: list[list[np.ndarray]] = [[] for _ in range(n_obj)]

    # the nearest surface whatever it returns (glass included) is what a camera sees, for the labels'
    # occlusion; t_best / owner keep the nearest surface that returns the ray. Tracked only with glass.
    seen = (
        (np.full((n_b, n_a), np.inf), np.full((n_b, n_a), -1, dtype=np.int64))
        if (scene.transmits > 0).any()
        else None
    )

    def update(bi, ai, t, alb, cosi, own, through=None):
        if own >= 0:
            alone[own].append(bi * n_a + ai)
        if seen is not None:
            _take_nearer(seen, bi, ai, t, own)
        if through is not None:
            stop = ~through
            bi, ai, t, cosi = bi[stop], ai[stop], t[stop], cosi[stop]
        better = t < t_best[bi, ai]
        bi, ai = bi[better], ai[better]
        t_best[bi, ai] = t[better]
        albedo[bi, ai] = alb
        cos_inc[bi, ai] = cosi[better]
        owner[bi, ai] = own

    boxes = zip(scene.boxes, scene.chamfers, scene.transmits, strict=True)
    for (cx, cy, cz, l, w, h, yaw, alb, own), cham, transmit in boxes:
        radius = 0.5 * float(np.hypot(l, w))
        ai = _azimuth_window(cx, cy, radius, n_a)
        bi = _elevation_window(elev, float(np.hypot(cx, cy)), radius, cz - h / 2, cz + h / 2)
        if len(ai) == 0 or len(bi) == 0:
            continue
        bb, aa = np.meshgrid(bi, ai, indexing="ij")
        bb, aa = bb.ravel(), aa.ravel()
        dirs = d[bb, aa]
        c, s = np.cos(yaw), np.sin(yaw)
        # ray origin and direction in the box frame
        o = np.array([-cx * c - cy * s, cx * s - cy * c, -cz])
        dl = np.stack([dirs[:, 0] * c + dirs[:, 1] * s, -dirs[:, 0] * s + dirs[:, 1] * c, dirs[:, 2]], axis=1)
        t_near, t_far, cosi = _convex_hit(o, dl, np.array([l / 2, w / 2, h / 2]), cham)
        hit = (t_far >= t_near) & (t_near > 0.05)
        if not hit.any():
            continue
        through = None
        if transmit > 0:
            # entering through the top face (the roof) stops the ray; any other face may let it pass
            z_entry = o[2] + t_near[hit] * dl[hit, 2]
            roof = np.abs(z_entry - h / 2) < 1e-6 * max(1.0, h)
            through = ~roof & (rng.random(len(z_entry)) < transmit)
        update(bb[hit], aa[hit], t_near[hit], alb, cosi[hit], int(own), through)

    for cx, cy, cz, rx, ry, rz, alb, own in scene.ellipsoids:
        radius = float(max(rx, ry))
        ai = _azimuth_window(cx, cy, radius, n_a)
        bi = _elevation_window(elev, float(np.hypot(cx, cy)), radius, cz - rz, cz + rz)
        if len(ai) == 0 or len(bi) == 0:
            continue
        bb, aa = np.meshgrid(bi, ai, indexing="ij")
        bb, aa = bb.ravel(), aa.ravel()
        scale = np.array([rx, ry, rz])
        o = -np.array([cx, cy, cz]) / scale
        dl = d[bb, aa] / scale
        qa = (dl * dl).sum(1)
        qb = 2 * (dl @ o)
        qc = float(o @ o) - 1.0
        disc = qb * qb - 4 * qa * qc
        hit = disc >= 0
        t = (-qb - np.sqrt(np.where(hit, disc, 0))) / (2 * qa)
        hit &= t > 0.05
        if not hit.any():
            continue
        normal = (o + t[hit, None] * dl[hit]) / scale
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        cosi = np.abs((normal * d[bb[hit], aa[hit]]).sum(1))
        update(bb[hit], aa[hit], t[hit], alb, cosi, int(own))

    _cast_ground(scene, d, t_best, albedo, cos_inc, owner, seen)

    # sensor effects: range limit, range noise, dropout (worse for far, dark returns)
    t_meas = t_best + prof.range_noise * rng.standard_normal(t_best.shape)
    gain = None
    own_gain = np.array([o.refl_gain for o in scene.objects] + [1.0])  # owner -1: the last
    if prof.vehicle_refl_scale != 1.0 or np.any(own_gain != 1.0):
        vehicle = np.array([o.cls in VEHICLES for o in scene.objects] + [False])
        gain = (np.where(vehicle, prof.vehicle_refl_scale, 1.0) * own_gain)[owner]
    refl = reflectance(albedo, cos_inc, prof, rng, gain)
    p_drop = prof.dropout + prof.far_dropout * (np.clip(t_best / prof.max_range, 0, 1) ** 2) * (1 - refl)
    keep = np.isfinite(t_best) & (t_best < prof.max_range) & (rng.random(t_best.shape) >= p_drop)
    if prof.detect_power > 0:
        keep &= rng.random(t_best.shape) < detection_probability(albedo, cos_inc, t_best, prof, gain)
    pts = d[keep] * t_meas[keep, None]
    rep = reported_reflectance(refl[keep], t_best[keep], prof, rng)
    points = np.column_stack([pts, rep]).astype(np.float32)
    own_kept = owner[keep]
    t_vis, owner_vis = seen if seen is not None else (t_best, owner)
    visible = np.bincount(owner_vis[np.isfinite(t_vis) & (owner_vis >= 0)], minlength=n_obj)[:n_obj]
    rays_alone = np.array([len(np.unique(np.concatenate(a))) if a else 0 for a in alone], dtype=np.int64)
    return Scan(points, own_kept, rays_alone, visible.astype(np.int64))


def _convex_hit(
    o: np.ndarray, dl: np.ndarray, half: np.ndarray, chamfer: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entry and exit distances of rays (origin ``o``, directions ``dl``, box frame) through a box of
    half-extents ``half`` whose top front / top rear edges may be cut by planes (``chamfer``), and the
    cosine of incidence at the entry face: the slab test, then each cut's half-space."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dl
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    tn = np.minimum(t1, t2)
    tf = np.maximum(t1, t2)
    tn = np.where(np.isnan(tn), -np.inf, tn)
    tf = np.where(np.isnan(tf), np.inf, tf)
    axis = tn.argmax(1)
    rows = np.arange(len(dl))
    t_near = tn[rows, axis]
    t_far = tf.min(1)
    cosi = np.abs(dl[rows, axis])
    lx, hz = half[0], half[2]
    for sgn, run, drop in ((1.0, chamfer[0], chamfer[1]), (-1.0, chamfer[2], chamfer[3])):
        if run <= 0 or drop <= 0:
            continue
        # inside where n . p <= n . p0, p0 a point on the cut
        n = np.array([sgn * drop, 0.0, run]) / np.hypot(run, drop)
        num = float(n @ np.array([sgn * (lx - run), 0.0, hz]) - n @ o)
        den = dl @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        enter = (den < 0) & (t > t_near)
        t_near = np.where(enter, t, t_near)
        cosi = np.where(enter, np.abs(den), cosi)
        t_far = np.where(den > 0, np.minimum(t_far, t), t_far)
        if num < 0:  # the origin lies outside the cut: a ray parallel to it never enters
            t_far = np.where(den == 0, -np.inf, t_far)
    return t_near, t_far, cosi


def base_reflectance(
    albedo: np.ndarray, cos_inc: np.ndarray, prof: SensorProfile, gain: np.ndarray | None = None
) -> np.ndarray:
    """Noise-free reflectance of a surface (material and incidence angle); ``gain`` scales it per ray."""
    base = prof.refl_gain * np.power(np.clip(albedo, 0.0, None), prof.refl_gamma)
    r = base * ((1.0 - prof.refl_incidence) + prof.refl_incidence * cos_inc)
    return r if gain is None else r * gain


def detection_probability(
    albedo: np.ndarray, cos_inc: np.ndarray, t: np.ndarray, prof: SensorProfile, gain: np.ndarray | None
) -> np.ndarray:
    """Chance that a return is strong enough to be seen: a soft threshold on the received power."""
    power = received_power(base_reflectance(albedo, cos_inc, prof, gain), t, prof)  # 0 for rays that miss
    ratio = prof.detect_power / np.maximum(power, 1e-12)
    return 1.0 / (1.0 + ratio**prof.detect_slope)


def received_power(refl: np.ndarray, r: np.ndarray, prof: SensorProfile) -> np.ndarray:
    """Reflectance scaled by the inverse square of the range beyond ``refl_ref_range`` (1 within it)."""
    return refl * (prof.refl_ref_range / np.maximum(r, prof.refl_ref_range)) ** 2


def reflectance(
    albedo: np.ndarray,
    cos_inc: np.ndarray,
    prof: SensorProfile,
    rng: np.random.Generator,
    gain: np.ndarray | None = None,
) -> np.ndarray:
    """Surface reflectance as the sensor estimates it (0..1): material, incidence angle and noise."""
    r = base_reflectance(albedo, cos_inc, prof, gain)
    if prof.refl_rel_noise > 0:
        r = r * np.exp(prof.refl_rel_noise * rng.standard_normal(r.shape))
    r = r + prof.refl_noise * rng.standard_normal(r.shape)
    return np.clip(r, 0.0, 1.0)


def reported_reflectance(
    refl: np.ndarray, rng_m: np.ndarray, prof: SensorProfile, rng: np.random.Generator
) -> np.ndarray:
    """The value written per point: quantised, and 0 where the received power is below the sensor's floor
    (and, at random, more often the darker the surface)."""
    out = refl
    if prof.refl_zero_power > 0:
        out = np.where(received_power(refl, rng_m, prof) < prof.refl_zero_power, 0.0, out)
    if prof.refl_zero_prob > 0:
        out = np.where(rng.random(out.shape) < prof.refl_zero_prob * (1.0 - refl), 0.0, out)
    if prof.refl_quantum > 0:
        out = np.floor(out / prof.refl_quantum + 1e-6) * prof.refl_quantum
    return out


def _cast_ground(scene, d, t_best, albedo, cos_inc, owner, seen=None) -> None:
    """Ground hits into the per-ray buffers (and into ``seen``, the nearest-surface pair, if given)."""
    down = d[..., 2] < -1e-3
    dz = d[..., 2][down]
    dx, dy = d[..., 0][down], d[..., 1][down]
    g = scene.ground
    t = g.base / dz
    for _ in range(4):
        t = g.height(t * dx, t * dy) / dz
    t = np.where(t > 0, t, np.inf)
    x, y = t * dx, t * dy
    s_road, t_lat = scene.road.to_road(x, y)
    on_road = np.abs(t_lat) < scene.road.half_width
    marking = (np.abs(t_lat) < 0.08) & ((s_road % 6.0) < 3.0)
    alb = np.where(on_road, 0.12, 0.3)
    alb = np.where(marking, 0.75, alb)
    bi, ai = np.nonzero(down)
    if seen is not None:
        _take_nearer(seen, bi, ai, t, -1)
    better = t < t_best[bi, ai]
    bi, ai = bi[better], ai[better]
    t_best[bi, ai] = t[better]
    albedo[bi, ai] = alb[better]
    cos_inc[bi, ai] = np.abs(dz[better])
    owner[bi, ai] = -1


def _take_nearer(seen: tuple[np.ndarray, np.ndarray], bi, ai, t, own: int) -> None:
    """Where ``t`` is nearer than the nearest surface seen so far on its ray, it becomes that surface."""
    nearer = t < seen[0][bi, ai]
    seen[0][bi[nearer], ai[nearer]] = t[nearer]
    seen[1][bi[nearer], ai[nearer]] = own
