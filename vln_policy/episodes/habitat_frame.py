"""Habitat-frame episode fields (numpy, validated) converted to and from the world frame.

The conversion itself lives in one place, :mod:`hnr_taichi.geometry`
(``habitat_to_world_position``, ``habitat_quaternion_to_yaw`` and their inverses); this module
validates R2R-CE fields (unit, yaw-only quaternions) and calls it.

Habitat (R2R-CE files): right-handed, **y up**, the agent faces **-z** at zero rotation, and a
heading is a quaternion ``[x, y, z, w]`` of a rotation about +y.

World frame (this project): right-handed, **z up**, metres, yaw counter-clockwise from +x.

Conversions::

    world = (x_h, -z_h, y_h)            habitat = (x_w, z_w, -y_w)
    world_yaw = habitat_angle + pi / 2  habitat_angle = world_yaw - pi / 2

where ``habitat_angle`` is the angle of the rotation about habitat +y. Habitat's forward
direction -z_h is world +y (yaw pi/2), hence the offset. Yaws are wrapped to ``[-pi, pi)``
(:func:`hnr_taichi.geometry.wrap_angle`).

World-frame episode files (written by this project) store the start heading as a quaternion
``[x, y, z, w]`` of a rotation by ``yaw`` about world +z; `world_quaternion_to_yaw` and
`yaw_to_world_quaternion` handle those.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from hnr_taichi import geometry
from hnr_taichi.geometry import wrap_angle

QUATERNION_NORM_TOLERANCE = 1e-3
"""Allowed deviation of a heading quaternion's norm from 1 (it is normalised afterwards)."""

YAW_ONLY_TOLERANCE = 1e-4
"""Allowed magnitude of the off-axis components of a normalised yaw quaternion."""


def _as_positions(name: str, position: object) -> np.ndarray:
    arr = np.asarray(position, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape [..., 3], got {tuple(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite coordinates, got non-finite values")
    return arr


def habitat_to_world_position(position: object) -> np.ndarray:
    """Habitat ``(x_h, y_h, z_h)`` -> world ``(x_h, -z_h, y_h)``.

    Args:
        position: ``[..., 3]`` habitat-frame points (y up).

    Returns:
        ``[..., 3]`` float64 world-frame points (z up).
    """
    p = _as_positions("position", position)
    return geometry.habitat_to_world_position(torch.from_numpy(p)).numpy()


def world_to_habitat_position(position: object) -> np.ndarray:
    """World ``(x_w, y_w, z_w)`` -> habitat ``(x_w, z_w, -y_w)``; inverse of the above.

    Args:
        position: ``[..., 3]`` world-frame points.

    Returns:
        ``[..., 3]`` float64 habitat-frame points.
    """
    p = _as_positions("position", position)
    return geometry.world_to_habitat_position(torch.from_numpy(p)).numpy()


def _unit_quaternion(name: str, quaternion: object) -> np.ndarray:
    q = np.asarray(quaternion, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"{name}: expected a quaternion [x, y, z, w] of shape [4], got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{name}: expected finite values, got {q.tolist()}")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ValueError(f"{name}: expected a unit quaternion, got norm {norm:.6f} ({q.tolist()})")
    return q / norm


def _yaw_about_axis(name: str, quaternion: object, axis: int) -> float:
    """Angle of a unit quaternion that must be a rotation about coordinate ``axis`` only."""
    q = _unit_quaternion(name, quaternion)
    off = [i for i in range(3) if i != axis]
    if np.max(np.abs(q[off])) > YAW_ONLY_TOLERANCE:
        axis_name = "xyz"[axis]
        raise ValueError(
            f"{name}: expected a rotation about +{axis_name} only (yaw), got {q.tolist()}"
        )
    return 2.0 * math.atan2(q[axis], q[3])


def habitat_quaternion_to_world_yaw(quaternion: object) -> float:
    """Habitat heading quaternion ``[x, y, z, w]`` (rotation about +y) -> world yaw (radians).

    ``world_yaw = wrap(2 * atan2(q_y, q_w) + pi / 2)``. The identity quaternion (agent facing
    habitat -z) gives world yaw ``pi / 2`` (facing world +y).

    Raises:
        ValueError: the quaternion is not unit length (within 1e-3) or has a rotation
            component about another axis (a non-yaw rotation).
    """
    q = _unit_quaternion("quaternion", quaternion)
    _yaw_about_axis("quaternion", q, axis=1)  # rejects non-yaw rotations
    yaw = geometry.habitat_quaternion_to_yaw(torch.from_numpy(q), order="xyzw")
    return float(wrap_angle(float(yaw)))


def world_yaw_to_habitat_quaternion(yaw: float) -> np.ndarray:
    """World yaw (radians) -> habitat heading quaternion ``[0, sin(a/2), 0, cos(a/2)]``.

    ``a = wrap(yaw - pi / 2)``, so ``w >= 0`` always; inverse of
    `habitat_quaternion_to_world_yaw` (up to the sign of the quaternion).
    """
    if not math.isfinite(yaw):
        raise ValueError(f"yaw: expected a finite angle in radians, got {yaw!r}")
    q = geometry.yaw_to_habitat_quaternion(
        torch.tensor(float(wrap_angle(yaw)), dtype=torch.float64)
    )
    q = q.numpy()
    return -q if q[3] < 0 else q  # the sign with w >= 0


def world_quaternion_to_yaw(quaternion: object) -> float:
    """World-frame heading quaternion ``[x, y, z, w]`` (rotation about +z) -> yaw in radians."""
    return float(wrap_angle(_yaw_about_axis("quaternion", quaternion, axis=2)))


def yaw_to_world_quaternion(yaw: float) -> np.ndarray:
    """Yaw in radians -> world-frame quaternion ``[0, 0, sin(yaw/2), cos(yaw/2)]``."""
    if not math.isfinite(yaw):
        raise ValueError(f"yaw: expected a finite angle in radians, got {yaw!r}")
    y = float(wrap_angle(yaw))
    return np.array([0.0, 0.0, math.sin(y / 2.0), math.cos(y / 2.0)])
