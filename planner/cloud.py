"""Coloured point clouds: xyz float32 (N, 3) metres, rgb uint8 (N, 3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import CloudError
from .geometry import Pose


@dataclass(frozen=True, slots=True)
class RgbCloud:
    """An RGB point cloud.

    Attributes
    ----------
    xyz : (N, 3) float32, point positions in metres (frame given by context: the map
        cloud P_b is in the ENU map frame, the actor cloud P_a in the actor's body frame).
    rgb : (N, 3) uint8, colours.

    Construction validates shape, dtype (converted), finiteness and non-emptiness
    (unless ``allow_empty``). Arrays are made read-only.
    """

    xyz: np.ndarray
    rgb: np.ndarray

    def __post_init__(self) -> None:
        xyz = np.asarray(self.xyz)
        rgb = np.asarray(self.rgb)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise CloudError(f"cloud xyz has shape {xyz.shape}; expected (N, 3) xyz")
        if rgb.ndim != 2 or rgb.shape[1] != 3:
            raise CloudError(f"cloud rgb has shape {rgb.shape}; expected (N, 3) rgb")
        if xyz.shape[0] != rgb.shape[0]:
            raise CloudError(f"cloud has {xyz.shape[0]} points but {rgb.shape[0]} colours")
        if xyz.shape[0] == 0:
            raise CloudError("cloud is empty; expected at least one point")
        if rgb.dtype != np.uint8:
            if np.issubdtype(rgb.dtype, np.floating) or np.any((rgb < 0) | (rgb > 255)):
                raise CloudError(f"cloud rgb has dtype {rgb.dtype}; expected uint8 0..255")
            rgb = rgb.astype(np.uint8)
        xyz = np.ascontiguousarray(xyz, dtype=np.float32)
        if not np.all(np.isfinite(xyz)):
            bad = int(np.count_nonzero(~np.isfinite(xyz).all(axis=1)))
            raise CloudError(f"cloud has {bad} points with NaN or inf coordinates")
        rgb = np.ascontiguousarray(rgb)
        xyz.flags.writeable = False
        rgb.flags.writeable = False
        object.__setattr__(self, "xyz", xyz)
        object.__setattr__(self, "rgb", rgb)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def transformed(self, pose: Pose) -> RgbCloud:
        """The cloud with every point mapped by ``pose`` (body -> world)."""
        return RgbCloud(pose.apply(self.xyz).astype(np.float32), self.rgb)

    def voxel_downsample(self, voxel_m: float) -> RgbCloud:
        """One point per occupied voxel of edge ``voxel_m``: the centroid and mean colour."""
        if not (voxel_m > 0 and np.isfinite(voxel_m)):
            raise CloudError(f"voxel size must be positive and finite, got {voxel_m}")
        keys = np.floor(self.xyz / np.float32(voxel_m)).astype(np.int64)
        keys -= keys.min(axis=0)
        if np.any(keys.max(axis=0) >= 1 << 21):
            raise CloudError(
                f"cloud too extended for voxel {voxel_m} m (over 2^21 voxels per axis)"
            )
        flat = (keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2]
        _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        m = counts.shape[0]
        xyz = np.zeros((m, 3), np.float64)
        rgb = np.zeros((m, 3), np.float64)
        np.add.at(xyz, inv, self.xyz)
        np.add.at(rgb, inv, self.rgb)
        xyz /= counts[:, None]
        rgb = np.rint(rgb / counts[:, None])
        return RgbCloud(xyz.astype(np.float32), rgb.astype(np.uint8))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min (3,), max (3,)) corners of the axis-aligned bounding box."""
        return self.xyz.min(axis=0), self.xyz.max(axis=0)

    def centroid(self) -> np.ndarray:
        return self.xyz.astype(np.float64).mean(axis=0)

    @staticmethod
    def concatenate(clouds: list[RgbCloud]) -> RgbCloud:
        if not clouds:
            raise CloudError("cannot concatenate an empty list of clouds")
        return RgbCloud(
            np.concatenate([c.xyz for c in clouds]), np.concatenate([c.rgb for c in clouds])
        )
