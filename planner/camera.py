"""Pinhole camera and camera poses.

Camera (optical) frame: z forward along the optical axis, x right, y down (image rows).
A ``CameraPose`` maps camera-frame vectors into the ENU world: p_world = R @ p_cam + eye.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError

WORLD_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, slots=True)
class PinholeCamera:
    """Pinhole intrinsics with square pixels and the principal point at the image centre.

    Attributes
    ----------
    width_px, height_px : image size in pixels.
    hfov_rad : horizontal field of view (default 120 degrees, as in the paper).
    """

    width_px: int = 64
    height_px: int = 48
    hfov_rad: float = float(np.deg2rad(120.0))

    def __post_init__(self) -> None:
        if self.width_px < 2 or self.height_px < 2:
            raise InputError(f"image size {self.width_px}x{self.height_px} too small")
        if not (0 < self.hfov_rad < np.pi):
            raise InputError(f"hfov_rad {self.hfov_rad} outside (0, pi)")

    @property
    def fx(self) -> float:
        return 0.5 * self.width_px / float(np.tan(0.5 * self.hfov_rad))

    @property
    def fy(self) -> float:
        return self.fx

    @property
    def cx(self) -> float:
        return 0.5 * self.width_px

    @property
    def cy(self) -> float:
        return 0.5 * self.height_px

    @property
    def vfov_rad(self) -> float:
        return 2.0 * float(np.arctan(0.5 * self.height_px / self.fy))

    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def scaled(self, width_px: int, height_px: int) -> PinholeCamera:
        """The same field of view at another resolution."""
        return PinholeCamera(width_px, height_px, self.hfov_rad)

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) (u = column, v = row, continuous; pixel centres at +0.5)
        of camera-frame points (N, 3) with z > 0."""
        p = np.asarray(p_cam, dtype=np.float64)
        return np.stack(
            [self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], axis=1
        )


@dataclass(frozen=True, slots=True)
class CameraPose:
    """Camera -> world rigid transform.

    Attributes
    ----------
    R_world_cam : (3, 3) float64, columns are the camera x (right), y (down), z (optical
        axis) axes expressed in ENU.
    eye_enu_m : (3,) float64, camera centre in ENU metres.
    """

    R_world_cam: np.ndarray
    eye_enu_m: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.R_world_cam, dtype=np.float64)
        e = np.asarray(self.eye_enu_m, dtype=np.float64)
        if R.shape != (3, 3) or e.shape != (3,):
            raise InputError(f"camera pose shapes {R.shape}, {e.shape}; expected (3, 3), (3,)")
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(e))):
            raise InputError("camera pose contains NaN or inf")
        object.__setattr__(self, "R_world_cam", R)
        object.__setattr__(self, "eye_enu_m", e)

    @property
    def optical_axis(self) -> np.ndarray:
        return self.R_world_cam[:, 2]

    @staticmethod
    def look_at(eye_enu_m: np.ndarray, target_enu_m: np.ndarray) -> CameraPose:
        """Camera at ``eye`` with its optical axis through ``target`` and no roll
        (image x axis horizontal). Looking straight up or down, image x is east."""
        eye = np.asarray(eye_enu_m, dtype=np.float64)
        d = np.asarray(target_enu_m, dtype=np.float64) - eye
        n = float(np.linalg.norm(d))
        if not n > 1e-9:
            raise InputError("camera eye and target coincide; cannot build a look-at pose")
        z = d / n
        x = np.cross(z, WORLD_UP)
        nx = float(np.linalg.norm(x))
        x = np.array([1.0, 0.0, 0.0]) if nx < 1e-9 else x / nx
        y = np.cross(z, x)
        return CameraPose(np.stack([x, y, z], axis=1), eye)

    @staticmethod
    def from_yaw_pitch(eye_enu_m: np.ndarray, yaw_rad: float, pitch_rad: float = 0.0) -> CameraPose:
        """Camera whose optical axis has ENU heading ``yaw_rad`` (CCW from east) and
        elevation ``pitch_rad`` (negative looks down), with no roll."""
        eye = np.asarray(eye_enu_m, dtype=np.float64)
        cp = np.cos(pitch_rad)
        d = np.array([np.cos(yaw_rad) * cp, np.sin(yaw_rad) * cp, np.sin(pitch_rad)])
        return CameraPose.look_at(eye, eye + d)

    def world_to_cam(self, p_world: np.ndarray) -> np.ndarray:
        """Camera-frame coordinates (N, 3) of world points (N, 3)."""
        return (np.asarray(p_world) - self.eye_enu_m) @ self.R_world_cam
