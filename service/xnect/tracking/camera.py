"""Pinhole camera (intrinsics in pixels) and an optional ground plane.

Camera frame: x right, y down, z forward, metres. Pixels: x right, y down, origin top-left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

DEFAULT_HFOV_DEG = 60.0  # the one default field of view (Settings.default_fov_deg's default)


@dataclass(frozen=True)
class GroundPlane:
    """The floor seen by the camera: camera height above the floor (metres, > 0), the camera's
    pitch (radians, positive when it looks down) and roll (radians, positive when the image
    turns clockwise, i.e. the floor's up direction leans toward +x in the image).

    It also defines the **world frame** on the floor: origin on the floor straight below the
    camera, y up (the floor normal), z away from the camera (the optical axis projected onto
    the floor), x = y × z (to the camera's left, as Kinect's camera space); metres,
    right-handed. The camera sits at (0, camera_height, 0)."""

    camera_height: float
    pitch: float = 0.0
    roll: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.camera_height) and self.camera_height > 0):
            raise ValueError(f"camera_height: expected > 0 metres, got {self.camera_height}")
        if not -math.pi / 2 < self.pitch < math.pi / 2:
            raise ValueError(f"pitch: expected in (-pi/2, pi/2) radians, got {self.pitch}")
        if not -math.pi / 2 < self.roll < math.pi / 2:
            raise ValueError(f"roll: expected in (-pi/2, pi/2) radians, got {self.roll}")

    @classmethod
    def from_up(cls, up: np.ndarray, camera_height: float) -> GroundPlane:
        """The plane whose upward unit normal, in the camera frame, is ``up`` (3,)."""
        u = np.asarray(up, np.float64)
        u = u / np.linalg.norm(u)
        pitch = math.asin(float(np.clip(-u[2], -1.0, 1.0)))
        roll = math.atan2(float(u[0]), float(-u[1]))
        return cls(float(camera_height), pitch, roll)

    @cached_property
    def up(self) -> np.ndarray:
        """(3,) unit normal of the floor pointing up, in the camera frame."""
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        cr, sr = math.cos(self.roll), math.sin(self.roll)
        # Level camera: up is -y. Pitching down tilts it toward -z; rolling turns it in x/y.
        return np.array([cp * sr, -cp * cr, -sp])

    @cached_property
    def world_rotation(self) -> np.ndarray:
        """(3, 3) rotation taking camera-frame vectors to the world frame (rows: the world's
        x, y, z axes in camera coordinates)."""
        y = self.up
        fwd = np.array([0.0, 0.0, 1.0]) - y[2] * y  # optical axis projected onto the floor
        z = fwd / np.linalg.norm(fwd)
        return np.stack([np.cross(y, z), y, z])

    @cached_property
    def world_quaternion(self) -> np.ndarray:
        """(4,) x, y, z, w: the rotation ``world_rotation`` as a unit quaternion (w ≥ 0)."""
        from scipy.spatial.transform import Rotation

        return np.asarray(Rotation.from_matrix(self.world_rotation).as_quat(canonical=True))

    @property
    def camera_position(self) -> np.ndarray:
        """(3,) the camera centre in the world frame, metres."""
        return np.array([0.0, self.camera_height, 0.0])

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """points (..., 3) camera frame → (..., 3) world frame, metres."""
        return np.asarray(points @ self.world_rotation.T + self.camera_position)

    def height_above(self, points: np.ndarray) -> np.ndarray:
        """points (..., 3) camera frame → height above the floor (...,) metres."""
        return np.asarray(points @ self.up + self.camera_height)

    def intersect_rays(self, rays: np.ndarray, height: float = 0.0) -> np.ndarray:
        """rays (..., 3) directions from the camera centre → points (..., 3) where they cross
        the plane ``height`` metres above the floor; NaN for rays that do not cross it in
        front of the camera."""
        denom = rays @ self.up
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (height - self.camera_height) / denom
        t = np.where(t > 0, t, np.nan)
        return np.asarray(rays * t[..., None])


@dataclass(frozen=True)
class Camera:
    """Intrinsics fx, fy, cx, cy in pixels, image size in pixels, optional ground plane."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0
    ground: GroundPlane | None = None

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Camera.{name}: expected a positive focal length (px), got {v}")
        for name in ("cx", "cy"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"Camera.{name}: expected a finite principal point, got {v}")

    @classmethod
    def from_fov(
        cls,
        width: int,
        height: int,
        hfov_deg: float = DEFAULT_HFOV_DEG,
        ground: GroundPlane | None = None,
    ) -> Camera:
        """Square pixels, principal point at the image centre, horizontal field of view in
        degrees (default 60°)."""
        if width <= 0 or height <= 0:
            raise ValueError(f"Camera.from_fov: expected a positive size, got {width}x{height}")
        if not 1.0 < hfov_deg < 179.0:
            raise ValueError(f"hfov_deg: expected in (1, 179) degrees, got {hfov_deg}")
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return cls(f, f, width / 2, height / 2, width, height, ground)

    @classmethod
    def from_intrinsics(
        cls, text: str, width: int = 0, height: int = 0, ground: GroundPlane | None = None
    ) -> Camera:
        """'fx,fy,cx,cy' (the CLI's --intrinsics, parsed by ``xnect.wire.Intrinsics.parse``)
        → Camera; ValueError if malformed."""
        from xnect.wire import Intrinsics

        k = Intrinsics.parse(text)
        return cls(k.fx, k.fy, k.cx, k.cy, width, height, ground)

    def with_size(self, width: int, height: int) -> Camera:
        return Camera(self.fx, self.fy, self.cx, self.cy, width, height, self.ground)

    def project(self, points: np.ndarray) -> np.ndarray:
        """points (..., 3) metres camera frame → pixels (..., 2). Points at z ≤ 1 mm are
        projected as if at 1 mm."""
        z = np.maximum(points[..., 2], 1e-3)
        u = self.fx * points[..., 0] / z + self.cx
        v = self.fy * points[..., 1] / z + self.cy
        return np.stack([u, v], axis=-1)

    def project_jacobian(self, points: np.ndarray) -> np.ndarray:
        """points (..., 3) → ∂pixels/∂points (..., 2, 3)."""
        z = np.maximum(points[..., 2], 1e-3)
        iz = 1.0 / z
        out = np.zeros((*points.shape[:-1], 2, 3), points.dtype)
        out[..., 0, 0] = self.fx * iz
        out[..., 0, 2] = -self.fx * points[..., 0] * iz * iz
        out[..., 1, 1] = self.fy * iz
        out[..., 1, 2] = -self.fy * points[..., 1] * iz * iz
        return out

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """pixels (..., 2) → view-ray directions (..., 3) with z = 1."""
        x = (pixels[..., 0] - self.cx) / self.fx
        y = (pixels[..., 1] - self.cy) / self.fy
        return np.stack([x, y, np.ones_like(x)], axis=-1)
