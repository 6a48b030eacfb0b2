"""Camera geometry and frame conventions shared by the renderer, the world and the feature cloud.

Conventions (DESIGN.md):

- World frame: right-handed, z up, metres. Heading / yaw is counter-clockwise from +x.
- Camera frame: OpenCV style, x right, y down, z forward (the viewing direction).
- Poses are camera-to-world 4 x 4 matrices ``[..., 4, 4]``.
- Panorama: view k (k = 0..11) looks at heading + k * 30 deg, counter-clockwise.
- Pinhole camera from the horizontal field of view, square pixels, rays through pixel (or region)
  centres: pixel ``(row i, column j)`` has image coordinates ``(u, v) = (j + 0.5, i + 0.5)``.
- Depth is z-depth (distance along the camera's forward axis), metres, 0 = no return.
- Habitat data (y up, agent faces -z) enters and leaves through :func:`habitat_to_world_position`,
  :func:`world_to_habitat_position`, :func:`habitat_quaternion_to_yaw` and
  :func:`yaw_to_habitat_quaternion`, which all use the one matrix :data:`HABITAT_TO_WORLD`.

Every function accepts numpy arrays or torch tensors and returns torch tensors (float64 unless
the input is a floating torch tensor, whose dtype is kept), except :func:`wrap_angle`, which keeps
the kind of its input (angles are wrapped to ``[-pi, pi)`` everywhere in the project).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from hnr_taichi import checks

__all__ = [
    "CAMERA_HEIGHT",
    "DEPTH_MAX",
    "HABITAT_TO_WORLD",
    "HFOV_DEG",
    "N_VIEWS",
    "VIEW_STEP",
    "camera_rays",
    "camera_to_world",
    "downsize_depth",
    "habitat_quaternion_to_yaw",
    "habitat_to_world_position",
    "intrinsics_from_hfov",
    "lift_depth",
    "panorama_poses",
    "panorama_yaws",
    "ray_directions_camera",
    "ray_yaws",
    "world_to_habitat_position",
    "wrap_angle",
    "yaw_to_habitat_quaternion",
]

CAMERA_HEIGHT: float = 1.25  # camera height above the floor, metres
HFOV_DEG: float = 90.0  # default horizontal field of view, degrees
N_VIEWS: int = 12  # views per panorama, 30 deg apart
VIEW_STEP: float = 2.0 * math.pi / N_VIEWS  # radians between neighbouring panorama views
DEPTH_MAX: float = 10.0  # depth is clipped to [0, DEPTH_MAX] metres

#: Habitat (x right, y up, z backwards; the agent faces -z) to world (z up) rotation:
#: ``p_world = HABITAT_TO_WORLD @ p_habitat``, i.e. ``(x, y, z)_h -> (x_h, -z_h, y_h)``.
HABITAT_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _as_float_tensor(
    x: Any, name: str, dtype: torch.dtype | None = None, device: torch.device | None = None
) -> torch.Tensor:
    """Convert ``x`` to a floating tensor, keeping a floating torch dtype."""
    if isinstance(x, torch.Tensor):
        t = x
        if not t.is_floating_point():
            t = t.to(torch.float64)
    else:
        try:
            t = torch.as_tensor(np.asarray(x, dtype=np.float64))
        except (TypeError, ValueError) as exc:
            raise TypeError(
                f"{name}: expected an array of numbers, got {type(x).__name__}"
            ) from exc
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype, device=device)
    return t


def wrap_angle(angle: Any) -> Any:
    """Wrap angles (radians) to ``[-pi, pi)``: ``(angle + pi) mod 2 pi - pi``.

    A torch tensor gives a tensor of its dtype and device (``torch.remainder``); a number or a
    0-d array gives a float; anything else array-like gives a float64 numpy array. Floats, numpy
    and float64 tensors give the same bits.

    Raises:
        TypeError: ``angle`` is not a number, an array of numbers or a tensor.
    """
    if isinstance(angle, torch.Tensor):
        return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi
    try:
        a = np.asarray(angle, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(
            f"angle: expected a number, an array of numbers or a tensor, got "
            f"{type(angle).__name__}: {angle!r}"
        ) from exc
    wrapped = (a + math.pi) % (2.0 * math.pi) - math.pi
    return float(wrapped) if wrapped.ndim == 0 else wrapped


def _check_hfov(hfov_deg: Any) -> float:
    try:
        h = float(hfov_deg)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"hfov_deg: expected a number of degrees, got {hfov_deg!r}") from exc
    if not (0.0 < h < 180.0):
        raise ValueError(f"hfov_deg: expected a value in (0, 180) degrees, got {h}")
    return h


def _check_finite(t: torch.Tensor, name: str) -> None:
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")


def intrinsics_from_hfov(
    width: int, height: int | None = None, hfov_deg: float = HFOV_DEG
) -> torch.Tensor:
    """Pinhole intrinsics ``K`` ``[3, 3]`` (float64) from the horizontal field of view.

    ``fx = fy = (width / 2) / tan(hfov / 2)``, principal point at the image centre
    ``(width / 2, height / 2)`` (pixel centres sit at half-integers).
    """
    width = checks.integer("width", width, minimum=1)
    height = width if height is None else checks.integer("height", height, minimum=1)
    h = _check_hfov(hfov_deg)
    f = (width / 2.0) / math.tan(math.radians(h) / 2.0)
    return torch.tensor(
        [[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64
    )


def ray_directions_camera(
    height: int, width: int, hfov_deg: float = HFOV_DEG, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """Camera-frame ray directions through pixel centres, ``[height, width, 3]``.

    Directions are ``K^-1 [u, v, 1]`` (not normalised: the z component is 1), so a ray parameter
    ``t`` along them is the z-depth. For a coarse ``height x width`` region grid with the same
    field of view these are the rays through the region centres.
    """
    height = checks.integer("height", height, minimum=1)
    width = checks.integer("width", width, minimum=1)
    k = intrinsics_from_hfov(width, height, hfov_deg)
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    u = torch.arange(width, dtype=torch.float64) + 0.5
    v = torch.arange(height, dtype=torch.float64) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    d = torch.stack([(uu - cx) / fx, (vv - cy) / fy, torch.ones_like(uu)], dim=-1)
    return d.to(dtype)


def camera_to_world(position: Any, yaw: Any, pitch: Any = 0.0) -> torch.Tensor:
    """Camera-to-world matrices ``[..., 4, 4]`` for cameras at ``position`` ``[..., 3]``.

    The camera looks along heading ``yaw`` (radians, CCW from +x) tilted up by ``pitch``
    (radians); its x axis points right and its y axis down (image rows).
    """
    p = _as_float_tensor(position, "position")
    if p.shape[-1:] != (3,):
        raise ValueError(f"position: expected shape [..., 3], got {list(p.shape)}")
    y = _as_float_tensor(yaw, "yaw", p.dtype, p.device)
    e = _as_float_tensor(pitch, "pitch", p.dtype, p.device)
    _check_finite(p, "position")
    _check_finite(y, "yaw")
    _check_finite(e, "pitch")
    shape = torch.broadcast_shapes(p.shape[:-1], y.shape, e.shape)
    p = p.expand(*shape, 3)
    y = y.expand(shape)
    e = e.expand(shape)
    cy, sy, ce, se = torch.cos(y), torch.sin(y), torch.cos(e), torch.sin(e)
    zero = torch.zeros_like(cy)
    forward = torch.stack([cy * ce, sy * ce, se], dim=-1)
    right = torch.stack([sy, -cy, zero], dim=-1)
    down = torch.linalg.cross(forward, right)
    m = torch.zeros(*shape, 4, 4, dtype=p.dtype, device=p.device)
    m[..., :3, 0] = right
    m[..., :3, 1] = down
    m[..., :3, 2] = forward
    m[..., :3, 3] = p
    m[..., 3, 3] = 1.0
    return m


def panorama_yaws(heading: Any, n_views: int = N_VIEWS) -> torch.Tensor:
    """Yaws ``[..., n_views]`` of the panorama views: ``heading + k * 2 pi / n_views``."""
    n_views = checks.integer("n_views", n_views, minimum=1)
    h = _as_float_tensor(heading, "heading")
    _check_finite(h, "heading")
    k = torch.arange(n_views, dtype=h.dtype, device=h.device)
    return h[..., None] + k * (2.0 * math.pi / n_views)


def panorama_poses(
    agent_position: Any,
    heading: Any,
    camera_height: float = CAMERA_HEIGHT,
    n_views: int = N_VIEWS,
) -> torch.Tensor:
    """Camera-to-world poses ``[..., n_views, 4, 4]`` of the panorama at an agent pose.

    ``agent_position`` ``[..., 3]`` is the agent's point on the floor; cameras sit
    ``camera_height`` above it. View k looks at ``heading + k * 360 / n_views`` deg (CCW).
    """
    p = _as_float_tensor(agent_position, "agent_position")
    if p.shape[-1:] != (3,):
        raise ValueError(f"agent_position: expected shape [..., 3], got {list(p.shape)}")
    _check_finite(p, "agent_position")
    yaws = panorama_yaws(_as_float_tensor(heading, "heading", p.dtype, p.device), n_views)
    cam = p.clone()
    cam[..., 2] = cam[..., 2] + float(camera_height)
    cam = cam[..., None, :].expand(*torch.broadcast_shapes(cam.shape[:-1], yaws.shape[:-1]), 1, 3)
    return camera_to_world(cam, yaws)


def camera_rays(
    poses: Any, height: int, width: int, hfov_deg: float = HFOV_DEG, normalize: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-space rays through pixel (or region) centres of cameras ``poses`` ``[..., 4, 4]``.

    Returns ``origins [..., height, width, 3]`` and ``directions [..., height, width, 3]``.
    With ``normalize=False`` the directions have unit forward component, so the ray parameter is
    z-depth; with ``normalize=True`` they have unit length.
    """
    m = _as_float_tensor(poses, "poses")
    if m.shape[-2:] != (4, 4):
        raise ValueError(f"poses: expected shape [..., 4, 4], got {list(m.shape)}")
    _check_finite(m, "poses")
    d_cam = ray_directions_camera(height, width, hfov_deg, m.dtype).to(m.device)
    rot = m[..., None, None, :3, :3]
    d = (rot @ d_cam[..., None]).squeeze(-1)
    if normalize:
        d = d / torch.linalg.norm(d, dim=-1, keepdim=True)
    o = m[..., None, None, :3, 3].expand(d.shape)
    return o, d


def ray_yaws(poses: Any, height: int, width: int, hfov_deg: float = HFOV_DEG) -> torch.Tensor:
    """Horizontal orientation (yaw, radians CCW from +x) of each pixel ray, ``[..., h, w]``."""
    _, d = camera_rays(poses, height, width, hfov_deg)
    return torch.atan2(d[..., 1], d[..., 0])


def lift_depth(
    depth: Any, poses: Any, hfov_deg: float = HFOV_DEG
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lift z-depth maps to world points.

    ``P = R (d K^-1 [u, v, 1]^T) + t`` for camera-to-world ``[R | t]``; this is PAPER.md's
    ``d R^-1 K^-1 [h, w, 1]^T - T`` written for camera-to-world poses.

    Args:
        depth: ``[..., H, W]`` z-depth in metres, 0 = no return.
        poses: ``[..., 4, 4]`` camera-to-world.
        hfov_deg: horizontal field of view of the depth map.

    Returns:
        ``points [..., H, W, 3]`` and ``valid [..., H, W]`` (bool, finite depth > 0: NaN and
        inf, as some sensors report for no return, are invalid too).
        Differentiable with respect to ``depth`` and ``poses``.
    """
    d = _as_float_tensor(depth, "depth")
    if d.dim() < 2:
        raise ValueError(f"depth: expected shape [..., H, W], got {list(d.shape)}")
    m = _as_float_tensor(poses, "poses", d.dtype, d.device)
    if m.shape[-2:] != (4, 4):
        raise ValueError(f"poses: expected shape [..., 4, 4], got {list(m.shape)}")
    if m.shape[:-2] != d.shape[:-2]:
        raise ValueError(
            f"poses: expected batch shape {list(d.shape[:-2])} to match depth, "
            f"got {list(m.shape[:-2])}"
        )
    h, w = d.shape[-2:]
    o, r = camera_rays(m, h, w, hfov_deg)
    points = o + r * d[..., None]
    return points, (d > 0) & torch.isfinite(d)


def downsize_depth(
    depth: Any, out_height: int, out_width: int, mode: str = "median"
) -> torch.Tensor:
    """Downsize z-depth ``[..., H, W]`` to ``[..., out_height, out_width]`` region depths.

    ``H`` and ``W`` must be multiples of the output size. Each output cell summarises its block
    of pixels: ``"median"`` (default) or ``"mean"`` of the valid (finite, > 0) pixels, or
    ``"center"`` (the pixel at the block centre, 0 when invalid). A block with fewer than half
    valid pixels gets 0 (no return).
    """
    d = _as_float_tensor(depth, "depth")
    out_height = checks.integer("out_height", out_height, minimum=1)
    out_width = checks.integer("out_width", out_width, minimum=1)
    if d.dim() < 2:
        raise ValueError(f"depth: expected shape [..., H, W], got {list(d.shape)}")
    h, w = d.shape[-2:]
    if h % out_height or w % out_width:
        raise ValueError(
            f"depth: expected H, W multiples of ({out_height}, {out_width}), got ({h}, {w})"
        )
    bh, bw = h // out_height, w // out_width
    blocks = d.reshape(*d.shape[:-2], out_height, bh, out_width, bw).transpose(-3, -2)
    blocks = blocks.reshape(*d.shape[:-2], out_height, out_width, bh * bw)
    valid = (blocks > 0) & torch.isfinite(blocks)
    frac = valid.to(d.dtype).mean(-1)
    if mode == "center":
        c = (bh // 2) * bw + bw // 2
        out = torch.where(valid[..., c], blocks[..., c], torch.zeros_like(blocks[..., c]))
    elif mode == "mean":
        kept = torch.where(valid, blocks, torch.zeros_like(blocks))
        out = kept.sum(-1) / valid.sum(-1).clamp(min=1)
    elif mode == "median":
        masked = torch.where(valid, blocks, torch.full_like(blocks, float("nan")))
        out = torch.nan_to_num(torch.nanmedian(masked, dim=-1).values, nan=0.0)
    else:
        raise ValueError(f"mode: expected 'median', 'mean' or 'center', got {mode!r}")
    return torch.where(frac >= 0.5, out, torch.zeros_like(out))


# --------------------------------------------------------------------------- Habitat frame


def habitat_to_world_position(position: Any) -> torch.Tensor:
    """Habitat positions ``[..., 3]`` (y up, agent faces -z) to world positions (z up)."""
    p = _as_float_tensor(position, "position")
    if p.shape[-1:] != (3,):
        raise ValueError(f"position: expected shape [..., 3], got {list(p.shape)}")
    return p @ torch.as_tensor(HABITAT_TO_WORLD, dtype=p.dtype, device=p.device).T


def world_to_habitat_position(position: Any) -> torch.Tensor:
    """World positions ``[..., 3]`` (z up) to Habitat positions (y up); inverse of the above."""
    p = _as_float_tensor(position, "position")
    if p.shape[-1:] != (3,):
        raise ValueError(f"position: expected shape [..., 3], got {list(p.shape)}")
    return p @ torch.as_tensor(HABITAT_TO_WORLD, dtype=p.dtype, device=p.device)


def _quat_order(order: str) -> str:
    return checks.one_of("order", order, ("xyzw", "wxyz"))


def habitat_quaternion_to_yaw(rotation: Any, order: str = "xyzw") -> torch.Tensor:
    """Yaw (radians CCW from +x, world frame) of Habitat agent rotations ``[..., 4]``.

    Habitat episode files store ``start_rotation`` as ``(x, y, z, w)`` (``order="xyzw"``). The
    agent's forward vector ``-z`` is rotated by the quaternion, mapped to the world frame and
    projected on the floor: the identity faces world +y, so yaw = pi/2 + the angle about Habitat's
    +y axis.
    """
    q = _as_float_tensor(rotation, "rotation")
    if q.shape[-1:] != (4,):
        raise ValueError(f"rotation: expected shape [..., 4], got {list(q.shape)}")
    _check_finite(q, "rotation")
    if _quat_order(order) == "xyzw":
        x, y, z, w = q.unbind(-1)
    else:
        w, x, y, z = q.unbind(-1)
    n = torch.sqrt(w * w + x * x + y * y + z * z)
    if bool((n < 1e-8).any()):
        raise ValueError("rotation: expected non-zero quaternions, got a zero quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    # third column of the rotation matrix, negated: R @ (0, 0, -1)
    fx = -(2 * (x * z + w * y))
    fy = -(2 * (y * z - w * x))
    fz = -(1 - 2 * (x * x + y * y))
    fw = habitat_to_world_position(torch.stack([fx, fy, fz], dim=-1))
    return torch.atan2(fw[..., 1], fw[..., 0])


def yaw_to_habitat_quaternion(yaw: Any, order: str = "xyzw") -> torch.Tensor:
    """Habitat rotations ``[..., 4]`` (about Habitat's +y axis) for world yaws ``[...]``."""
    y = _as_float_tensor(yaw, "yaw")
    _check_finite(y, "yaw")
    phi = y - math.pi / 2.0
    zero = torch.zeros_like(phi)
    c, s = torch.cos(phi / 2.0), torch.sin(phi / 2.0)
    if _quat_order(order) == "xyzw":
        return torch.stack([zero, s, zero, c], dim=-1)
    return torch.stack([c, zero, s, zero], dim=-1)
