"""Pinhole camera, agent pose and the world↔camera maths shared by the renderer, the simulator and
Algorithm 1.

Frames (metres, radians):
  * World: x and z span the floor plane, y is up, the floor is y = 0. Seen from above with x to the right
    and z up the page, the agent's yaw is a compass heading: yaw 0 faces +z, yaw π/2 faces +x, so
    turn_right ADDS π/2 and turn_left subtracts it.
  * Camera (the paper's s' = (u', v', w')): u' to the image right, v' to the image bottom, w' forward along
    the optical axis (OpenCV convention). Pitch > 0 tilts the optical axis DOWN.
  * Pixels: x to the right, y down, continuous coordinates in [0, W) × [0, H); pixel (row i, column j) has
    its centre at (j + 0.5, i + 0.5).
  * Depth is z-depth (w', the distance along the optical axis, not the ray length). Back-projection uses
    the same convention: P_cam = ((x − W/2)·d/f, (y − H/2)·d/f, d).

Paper eq. 1 writes s' = r⁻¹ × (s_{k+1} − s_k) × r; we implement the standard rigid world→camera transform
s' = R_wc (s_{k+1} − c), with R_wc the rotation whose rows are the camera axes in world coordinates and c the
camera centre (the agent position lifted to the camera height).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Pinhole RGB-D camera mounted on the agent.

    Attributes:
      width, height: image size in pixels (the paper's embodied frames are 1980×1080 after resizing).
      hfov_deg: horizontal field of view; the focal length is f = (W/2) / tan(hfov/2) (square pixels).
      focal_px: optional focal length in pixels; when set it overrides hfov_deg.
      camera_height: camera centre above the floor, metres.
      base_pitch_deg: downward tilt after reset / any moveto (VLMnav uses 0.45 rad ≈ 25.8°).
      pitch_step_deg: how far one look_down tilts further down.
      max_pitch_deg: look_down never tilts beyond this.
    """

    width: int = 640
    height: int = 360
    hfov_deg: float = 90.0
    focal_px: float | None = None
    camera_height: float = 1.25
    base_pitch_deg: float = 25.0
    pitch_step_deg: float = 30.0
    max_pitch_deg: float = 85.0

    def __post_init__(self):
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(
                f"CameraConfig: image size must be positive, got width={self.width}, height={self.height}"
            )
        if not 1.0 <= self.hfov_deg <= 170.0:
            raise ValueError(f"CameraConfig.hfov_deg must be in [1, 170], got {self.hfov_deg}")
        if self.focal_px is not None and not self.focal_px > 0:
            raise ValueError(f"CameraConfig.focal_px must be > 0 when set, got {self.focal_px}")
        if self.camera_height <= 0:
            raise ValueError(f"CameraConfig.camera_height must be > 0, got {self.camera_height}")
        if not 0 <= self.base_pitch_deg <= self.max_pitch_deg < 90:
            raise ValueError(
                "CameraConfig: need 0 <= base_pitch_deg <= max_pitch_deg < 90, got "
                f"{self.base_pitch_deg}, {self.max_pitch_deg}"
            )

    @property
    def focal(self) -> float:
        """Focal length in pixels."""
        if self.focal_px is not None:
            return float(self.focal_px)
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)


class Pose(NamedTuple):
    """Agent pose: floor position (x, z), yaw (compass heading, rad) and camera pitch (rad, + = down)."""

    x: float
    z: float
    yaw: float
    pitch: float

    def to_dict(self) -> dict[str, float]:
        return {"x": float(self.x), "z": float(self.z), "yaw": float(self.yaw), "pitch": float(self.pitch)}


def wrap_angle(a: float) -> float:
    """Wraps an angle to (−π, π]."""
    a = math.fmod(a + math.pi, 2 * math.pi)
    if a <= 0:
        a += 2 * math.pi
    return a - math.pi


def rotation_world_to_camera(yaw: float, pitch: float) -> np.ndarray:
    """R_wc (3, 3): rows are the camera axes (right, down, forward) expressed in world coordinates."""
    sy, cy, sp, cp = math.sin(yaw), math.cos(yaw), math.sin(pitch), math.cos(pitch)
    right = np.array([cy, 0.0, -sy])
    fwd0 = np.array([sy, 0.0, cy])  # level forward
    down0 = np.array([0.0, -1.0, 0.0])
    fwd = cp * fwd0 + sp * down0
    down = cp * down0 - sp * fwd0
    return np.stack([right, down, fwd]).astype(np.float64)


def camera_center(pose: Pose, cam: CameraConfig) -> np.ndarray:
    """Camera centre (3,) in world coordinates."""
    return np.array([pose.x, cam.camera_height, pose.z], np.float64)


def world_to_camera(points: np.ndarray, pose: Pose, cam: CameraConfig) -> np.ndarray:
    """Paper eq. 1: world points (..., 3) → camera frame (u', v', w') (..., 3)."""
    r = rotation_world_to_camera(pose.yaw, pose.pitch)
    return (np.asarray(points, np.float64) - camera_center(pose, cam)) @ r.T


def camera_to_world(points_cam: np.ndarray, pose: Pose, cam: CameraConfig) -> np.ndarray:
    """Inverse of `world_to_camera`."""
    r = rotation_world_to_camera(pose.yaw, pose.pitch)
    return np.asarray(points_cam, np.float64) @ r + camera_center(pose, cam)


def project(points_cam: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """Paper eq. 2: p = (W/2 + f·u'/w', H/2 + f·v'/w') for camera-frame points (..., 3) → (..., 2).

    Points with w' <= 0 (behind the camera) give meaningless pixels; callers check w' first.
    """
    p = np.asarray(points_cam, np.float64)
    w = np.where(np.abs(p[..., 2]) < 1e-12, 1e-12, p[..., 2])
    return np.stack(
        [cam.width / 2 + cam.focal * p[..., 0] / w, cam.height / 2 + cam.focal * p[..., 1] / w], -1
    )


def backproject(pixels: np.ndarray, depth: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """Pixels (..., 2) with z-depth (...) → camera-frame points (..., 3)."""
    px = np.asarray(pixels, np.float64)
    d = np.asarray(depth, np.float64)
    f = cam.focal
    return np.stack([(px[..., 0] - cam.width / 2) * d / f, (px[..., 1] - cam.height / 2) * d / f, d], -1)


def in_image(pixel: np.ndarray, cam: CameraConfig) -> bool:
    """Whether a continuous pixel (x, y) lies in [0, W) × [0, H)."""
    x, y = float(pixel[0]), float(pixel[1])
    return 0.0 <= x < cam.width and 0.0 <= y < cam.height


def pixel_rays(cam: CameraConfig) -> np.ndarray:
    """Camera-frame ray directions through pixel centres, scaled so w' = 1 (H, W, 3) float32.

    With this scaling the ray parameter t of a hit equals its z-depth.
    """
    xs = (np.arange(cam.width) + 0.5 - cam.width / 2) / cam.focal
    ys = (np.arange(cam.height) + 0.5 - cam.height / 2) / cam.focal
    gx, gy = np.meshgrid(xs, ys)  # (H, W)
    return np.stack([gx, gy, np.ones_like(gx)], -1).astype(np.float32)
