"""The fixed synthetic camera: a KITTI-like calib, and KITTI labels (2D box, truncation, occlusion)."""

from __future__ import annotations

import numpy as np

from ..kitti import KittiCalib, KittiObject, lidar_to_camera_box, project_boxes_to_image

IMAGE_W, IMAGE_H = 1242.0, 375.0


def synthetic_calib() -> KittiCalib:
    """KITTI-like calibration: the camera 0.27 m ahead of and 0.08 m below the LiDAR, slightly rectified."""
    f, cu, cv = 721.5377, 609.5593, 172.854
    P = []
    for tx in (0.0, -386.1448, 45.38225, -337.2877):
        P.append(np.array([[f, 0, cu, tx], [0, f, cv, 0.2163791], [0, 0, 1, 0.002745884]]))
    rot = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    cam_in_lidar = np.array([0.27, 0.0, -0.08])
    tr = np.hstack([rot, -(rot @ cam_in_lidar)[:, None]])
    a = np.deg2rad(0.4)
    r0 = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return KittiCalib(P=P, R0_rect=r0, Tr_velo_to_cam=tr)


def occlusion_level(rays_alone: int, rays_visible: int) -> int:
    """0 fully visible, 1 partly, 2 largely occluded, 3 unknown (no ray reaches it)."""
    if rays_alone <= 0:
        return 3
    frac = rays_visible / rays_alone
    if frac >= 0.8:
        return 0
    if frac >= 0.4:
        return 1
    return 2


def make_label(cls: str, box: np.ndarray, calib: KittiCalib, occluded: int) -> KittiObject:
    """A label_2 object for a LiDAR-frame box, with the 2D box and truncation of the synthetic camera."""
    size = (IMAGE_W, IMAGE_H)
    bbox = (0.0, 0.0, 0.0, 0.0)
    trunc = 1.0
    clipped = project_boxes_to_image(box, calib, size)[0]
    if clipped[2] > clipped[0] and clipped[3] > clipped[1]:
        u0, v0, u1, v1 = project_boxes_to_image(box, calib, size, clip=False)[0]
        full = max((u1 - u0) * (v1 - v0), 1e-9)
        area = (clipped[2] - clipped[0]) * (clipped[3] - clipped[1])
        trunc = float(np.clip(1.0 - area / full, 0.0, 1.0))
        bbox = tuple(float(v) for v in clipped)
    loc, ry = lidar_to_camera_box(box, calib)
    alpha = ry - float(np.arctan2(loc[0], loc[2]))
    alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
    return KittiObject(
        type=cls,
        truncated=round(trunc, 2),
        occluded=int(occluded),
        alpha=float(alpha),
        bbox=bbox,
        dimensions=(float(box[5]), float(box[4]), float(box[3])),
        location=loc,
        rotation_y=ry,
    )
