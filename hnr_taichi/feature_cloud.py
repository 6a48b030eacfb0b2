"""The feature cloud of HNR (PAPER.md, step 1) and an RGB point cloud.

:class:`FeatureCloud` stores, for every lifted grid cell of every observed view, its feature
``g`` ``[D]``, world position ``P`` ``[3]``, horizontal orientation ``theta`` (yaw of its ray) and
size ``s = (1 / W) * tan(HFOV / 2) * d``. It grows step by step (``M_t = M_{t-1} U {...}``),
saves to and loads from ``.npz`` (atomically), and exports an open3d point cloud coloured by a
PCA of the features or by RGB.

:class:`RGBPointCloud` lifts RGB-D images through open3d's ``create_from_rgbd_image`` and
voxel-down-samples them.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import torch

from hnr_taichi import checks, geometry

from .files import atomic_open

__all__ = ["FeatureCloud", "RGBPointCloud", "lift_features", "pca_colours"]

logger = logging.getLogger(__name__)


def _atomic_savez(path: str | Path, **arrays: np.ndarray) -> Path:
    p = Path(path)
    if p.suffix != ".npz":
        p = p.with_suffix(p.suffix + ".npz") if p.suffix else p.with_suffix(".npz")
    with atomic_open(p, "wb") as f:
        np.savez(f, **arrays)
    return p


def _load_npz(path: str | Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"path: expected an existing .npz file, got {str(p)!r}")
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # numpy raises OSError, ValueError, zipfile.BadZipFile, ...
        raise ValueError(f"path: expected a readable .npz file, got {str(p)!r}: {exc}") from exc
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ValueError(f"path: {str(p)!r} lacks arrays {missing} (has {sorted(arrays)})")
    return arrays


def pca_colours(features: torch.Tensor) -> np.ndarray:
    """RGB ``[n, 3]`` float64 in [0, 1] from the first three principal components of
    ``features`` ``[n, D]`` (each component stretched between its 1st and 99th percentile)."""
    x = features.detach().to(torch.float64).cpu()
    n = x.shape[0]
    if n == 0:
        return np.zeros((0, 3))
    x = x - x.mean(0, keepdim=True)
    k = min(3, x.shape[1], n)
    if n > 1 and float(x.abs().max()) > 0:
        _, _, v = torch.linalg.svd(x, full_matrices=False)
        proj = (x @ v[:k].T).numpy()
        # fix the sign of each component (largest |loading| positive) for reproducible colours
        signs = np.sign(v[:k].numpy()[np.arange(k), np.abs(v[:k].numpy()).argmax(1)])
        proj = proj * np.where(signs == 0, 1.0, signs)
    else:
        proj = np.zeros((n, k))
    if k < 3:
        proj = np.concatenate([proj, np.zeros((n, 3 - k))], 1)
    lo = np.percentile(proj, 1, axis=0)
    hi = np.percentile(proj, 99, axis=0)
    return np.clip((proj - lo) / np.where(hi - lo > 1e-12, hi - lo, 1.0), 0.0, 1.0)


def lift_features(
    features: torch.Tensor,
    depth: Any,
    poses: Any,
    hfov_deg: float = geometry.HFOV_DEG,
    keep_invalid: bool = False,
    depth_mode: str = "median",
    step: int = 0,
) -> FeatureCloud:
    """Lift per-view feature grids into a :class:`FeatureCloud` (PAPER.md step 1).

    Args:
        features: ``[n_views, H, W, D]`` grid features (e.g. CLIP patch features, 7 x 7 x 512).
        depth: ``[n_views, H_d, W_d]`` z-depth in metres; downsized to ``H x W`` with
            :func:`hnr_taichi.geometry.downsize_depth` (``depth_mode``) when larger.
        poses: ``[n_views, 4, 4]`` camera-to-world.
        hfov_deg: field of view of the views.
        keep_invalid: keep cells without depth (they sit at the camera with size 0).
        depth_mode: ``"median"``, ``"mean"`` or ``"center"`` (see ``downsize_depth``).
        step: navigation step index stored with each feature.

    Returns:
        A cloud of ``n_views * H * W`` features (fewer when invalid cells are dropped), with
        positions ``P = d R K^-1 [u, v, 1] + t``, yaw of the cell's ray and size
        ``(1 / W) tan(HFOV / 2) d``. Positions are differentiable w.r.t. depth and poses.
    """
    if not isinstance(features, torch.Tensor):
        raise TypeError(f"features: expected a torch.Tensor, got {type(features).__name__}")
    if features.dim() != 4:
        raise ValueError(f"features: expected shape [n_views, H, W, D], got {list(features.shape)}")
    v, h, w, _ = features.shape
    dt = features.dtype if features.is_floating_point() else torch.float32
    dev = features.device
    d = torch.as_tensor(depth, dtype=dt, device=dev)
    if d.dim() != 3 or d.shape[0] != v:
        raise ValueError(f"depth: expected shape [{v}, H_d, W_d], got {list(d.shape)}")
    m = torch.as_tensor(poses, dtype=dt, device=dev)
    if m.shape != (v, 4, 4):
        raise ValueError(f"poses: expected shape [{v}, 4, 4], got {list(m.shape)}")
    if not bool(torch.isfinite(m).all()):
        raise ValueError("poses: expected finite matrices, got NaN or inf")
    if d.shape[1:] != (h, w):
        d = geometry.downsize_depth(d, h, w, mode=depth_mode).to(dt)
    points, valid = geometry.lift_depth(d, m, hfov_deg)
    yaw = geometry.ray_yaws(m, h, w, hfov_deg).to(dt)
    size = (1.0 / w) * math.tan(math.radians(hfov_deg) / 2.0) * d
    flat_valid = (
        valid.reshape(-1)
        if not keep_invalid
        else torch.ones(v * h * w, dtype=torch.bool, device=dev)
    )
    cloud = FeatureCloud(
        features=features.reshape(-1, features.shape[-1])[flat_valid],
        positions=points.reshape(-1, 3)[flat_valid],
        yaw=yaw.reshape(-1)[flat_valid],
        size=size.reshape(-1)[flat_valid],
        step=torch.full((int(flat_valid.sum()),), int(step), dtype=torch.int64, device=dev),
    )
    return cloud


class FeatureCloud:
    """A growing cloud of features with positions, yaws and sizes (torch tensors).

    Attributes:
        features: ``[n_points, D]``.
        positions: ``[n_points, 3]`` world coordinates (z up).
        yaw: ``[n_points]`` orientation (radians CCW from +x) of the ray that observed each one.
        size: ``[n_points]`` footprint size ``(1 / W) tan(HFOV / 2) d`` in metres.
        step: ``[n_points]`` int64 navigation step that added each feature.
    """

    def __init__(
        self,
        features: torch.Tensor,
        positions: torch.Tensor,
        yaw: torch.Tensor,
        size: torch.Tensor,
        step: torch.Tensor | None = None,
    ):
        for name, t in (
            ("features", features),
            ("positions", positions),
            ("yaw", yaw),
            ("size", size),
        ):
            if not isinstance(t, torch.Tensor):
                raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
            if not t.is_floating_point():
                raise TypeError(f"{name}: expected a floating-point tensor, got {t.dtype}")
        n = features.shape[0] if features.dim() == 2 else -1
        if features.dim() != 2 or features.shape[1] == 0:
            raise ValueError(
                f"features: expected shape [n_points, D] with D >= 1, got {list(features.shape)}"
            )
        if positions.shape != (n, 3):
            raise ValueError(f"positions: expected shape [{n}, 3], got {list(positions.shape)}")
        if yaw.shape != (n,):
            raise ValueError(f"yaw: expected shape [{n}], got {list(yaw.shape)}")
        if size.shape != (n,):
            raise ValueError(f"size: expected shape [{n}], got {list(size.shape)}")
        if step is None:
            step = torch.zeros(n, dtype=torch.int64)
        if not isinstance(step, torch.Tensor):
            raise TypeError(f"step: expected a torch.Tensor, got {type(step).__name__}")
        if step.is_floating_point() or step.is_complex() or step.dtype == torch.bool:
            raise TypeError(f"step: expected an integer tensor, got {step.dtype}")
        if step.shape != (n,):
            raise ValueError(f"step: expected shape [{n}], got {list(step.shape)}")
        self.features = features
        self.positions = positions
        self.yaw = yaw
        self.size = size
        self.step = step.to(torch.int64)

    @classmethod
    def empty(
        cls, dim: int, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
    ) -> FeatureCloud:
        """A cloud with no points and feature dimension ``dim``."""
        dim = checks.integer("dim", dim, minimum=1, wrong_type=ValueError)
        z = torch.zeros(0, dtype=dtype, device=device)
        return cls(
            torch.zeros(0, dim, dtype=dtype, device=device),
            torch.zeros(0, 3, dtype=dtype, device=device),
            z,
            z.clone(),
            torch.zeros(0, dtype=torch.int64, device=device),
        )

    def __len__(self) -> int:
        return int(self.features.shape[0])

    @property
    def dim(self) -> int:
        return int(self.features.shape[1])

    def __repr__(self) -> str:
        return f"FeatureCloud(n_points={len(self)}, dim={self.dim}, dtype={self.features.dtype})"

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> FeatureCloud:
        """A copy on ``device`` with floating tensors cast to ``dtype``."""

        def f(t: torch.Tensor) -> torch.Tensor:
            return t.to(device=device, dtype=dtype)

        return FeatureCloud(
            f(self.features),
            f(self.positions),
            f(self.yaw),
            f(self.size),
            self.step.to(device=device),
        )

    def append(self, other: FeatureCloud) -> FeatureCloud:
        """Add another cloud's points in place (``M_t = M_{t-1} U new``); returns self."""
        if not isinstance(other, FeatureCloud):
            raise TypeError(f"other: expected a FeatureCloud, got {type(other).__name__}")
        if other.dim != self.dim:
            raise ValueError(f"other: expected feature dim {self.dim}, got {other.dim}")
        dev, dt = self.features.device, self.features.dtype
        self.features = torch.cat([self.features, other.features.to(dev, dt)])
        self.positions = torch.cat([self.positions, other.positions.to(dev, self.positions.dtype)])
        self.yaw = torch.cat([self.yaw, other.yaw.to(dev, self.yaw.dtype)])
        self.size = torch.cat([self.size, other.size.to(dev, self.size.dtype)])
        self.step = torch.cat([self.step, other.step.to(dev)])
        return self

    def add_views(
        self,
        features: torch.Tensor,
        depth: Any,
        poses: Any,
        hfov_deg: float = geometry.HFOV_DEG,
        step: int | None = None,
        **kw: Any,
    ) -> FeatureCloud:
        """Lift one step's views (see :func:`lift_features`) and append them; returns self."""
        s = int(self.step.max()) + 1 if step is None and len(self) else (step or 0)
        return self.append(lift_features(features, depth, poses, hfov_deg, step=s, **kw))

    # ------------------------------------------------------------------ io
    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` (temporary file + ``os.replace``, so readers never see half a file)."""
        return _atomic_savez(
            path,
            features=self.features.detach().cpu().numpy(),
            positions=self.positions.detach().cpu().numpy(),
            yaw=self.yaw.detach().cpu().numpy(),
            size=self.size.detach().cpu().numpy(),
            step=self.step.detach().cpu().numpy(),
        )

    @classmethod
    def load(cls, path: str | Path) -> FeatureCloud:
        """Read a cloud written by :meth:`save`."""
        z = _load_npz(path, ("features", "positions", "yaw", "size"))
        step = torch.from_numpy(z["step"]) if "step" in z else None
        return cls(
            torch.from_numpy(z["features"]),
            torch.from_numpy(z["positions"]),
            torch.from_numpy(z["yaw"]),
            torch.from_numpy(z["size"]),
            step,
        )

    def to_open3d(self, colours: str | np.ndarray = "pca") -> o3d.geometry.PointCloud:
        """An open3d point cloud: ``colours="pca"`` (first 3 principal components of the
        features), ``"rgb"`` (the first 3 feature channels read as RGB in [0, 1] or [0, 255]),
        or an explicit ``[n_points, 3]`` array in [0, 1]."""
        pc = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(self.positions.detach().cpu().to(torch.float64).numpy())
        )
        if isinstance(colours, str):
            if colours == "pca":
                c = pca_colours(self.features)
            elif colours == "rgb":
                if self.dim < 3:
                    raise ValueError(f"colours: 'rgb' needs >= 3 feature channels, got {self.dim}")
                c = self.features[:, :3].detach().cpu().to(torch.float64).numpy()
                c = c / 255.0 if c.size and c.max() > 1.0 else c
            else:
                raise ValueError(f"colours: expected 'pca', 'rgb' or an array, got {colours!r}")
        else:
            c = np.asarray(colours, np.float64)
            if c.shape != (len(self), 3):
                raise ValueError(f"colours: expected shape [{len(self)}, 3], got {list(c.shape)}")
        pc.colors = o3d.utility.Vector3dVector(np.clip(c, 0.0, 1.0))
        return pc


def _check_rgbd(rgb: np.ndarray, depth: np.ndarray) -> None:
    """RGB-D views: ``rgb`` uint8 ``[n_views, H, W, 3]``, ``depth [n_views, H, W]``."""
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(
            f"rgb: expected uint8 [n_views, H, W, 3], got {rgb.dtype} {list(rgb.shape)}"
        )
    if depth.shape != rgb.shape[:3]:
        raise ValueError(f"depth: expected shape {list(rgb.shape[:3])}, got {list(depth.shape)}")


class RGBPointCloud:
    """An RGB point cloud: positions ``[n_points, 3]`` float32, colours ``[n_points, 3]`` float32
    in [0, 1] (torch tensors)."""

    def __init__(self, positions: torch.Tensor, colours: torch.Tensor):
        if positions.dim() != 2 or positions.shape[1] != 3:
            raise ValueError(
                f"positions: expected shape [n_points, 3], got {list(positions.shape)}"
            )
        if colours.shape != positions.shape:
            raise ValueError(
                f"colours: expected shape {list(positions.shape)}, got {list(colours.shape)}"
            )
        self.positions = positions
        self.colours = colours

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    @classmethod
    def empty(cls) -> RGBPointCloud:
        return cls(torch.zeros(0, 3), torch.zeros(0, 3))

    @classmethod
    def from_rgbd(
        cls,
        rgb: np.ndarray,
        depth: np.ndarray,
        poses: Any,
        hfov_deg: float = geometry.HFOV_DEG,
        voxel_size: float | None = 0.05,
        depth_max: float = geometry.DEPTH_MAX,
    ) -> RGBPointCloud:
        """Lift RGB-D views through open3d's ``PointCloud.create_from_rgbd_image``.

        Args:
            rgb: ``[n_views, H, W, 3]`` uint8 (or ``[H, W, 3]``).
            depth: ``[n_views, H, W]`` float32 z-depth metres, 0 = no return.
            poses: ``[n_views, 4, 4]`` camera-to-world (OpenCV camera axes, as everywhere here).
            voxel_size: down-sampling voxel in metres (None or 0 = keep every point).
            depth_max: depths beyond this are dropped.
        """
        rgb = np.asarray(rgb)
        depth = np.asarray(depth, np.float32)
        if rgb.ndim == 3:
            rgb, depth = rgb[None], depth[None]
        m = poses.detach().cpu().numpy() if isinstance(poses, torch.Tensor) else np.asarray(poses)
        m = m.reshape(-1, 4, 4).astype(np.float64)
        _check_rgbd(rgb, depth)
        if len(m) != len(rgb):
            raise ValueError(f"poses: expected {len(rgb)} poses, got {len(m)}")
        if not np.isfinite(m).all():
            raise ValueError("poses: expected finite matrices, got NaN or inf")
        h, w = depth.shape[1:]
        k = geometry.intrinsics_from_hfov(w, h, hfov_deg).numpy()
        # open3d's pinhole puts pixel centres at integers: shift the principal point by 0.5
        intr = o3d.camera.PinholeCameraIntrinsic(
            w, h, k[0, 0], k[1, 1], k[0, 2] - 0.5, k[1, 2] - 0.5
        )
        total = o3d.geometry.PointCloud()
        for i in range(len(rgb)):
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(np.ascontiguousarray(rgb[i])),
                o3d.geometry.Image(np.ascontiguousarray(depth[i])),
                depth_scale=1.0,
                depth_trunc=float(depth_max),
                convert_rgb_to_intensity=False,
            )
            total += o3d.geometry.PointCloud.create_from_rgbd_image(
                rgbd, intr, extrinsic=np.linalg.inv(m[i])
            )
        if voxel_size:
            total = total.voxel_down_sample(float(voxel_size))
        return cls(
            torch.from_numpy(np.asarray(total.points, np.float32).copy()),
            torch.from_numpy(np.asarray(total.colors, np.float32).copy()),
        )

    @classmethod
    def from_views(
        cls,
        rgb: np.ndarray,
        depth: np.ndarray,
        poses: Any,
        stride: int = 1,
        hfov_deg: float = geometry.HFOV_DEG,
    ) -> RGBPointCloud:
        """Lift every ``stride``-th pixel (rows and columns) of RGB-D views with a return.

        HNR's pre-training lifts its 224 x 224 panoramas with stride 8 (28 x 28 points per
        view); navigation lifts the agent's panoramas with the stride that gives the same
        count. Unlike :meth:`from_rgbd` (open3d, voxel averages) the points are the pixels'
        own, so the density per view does not depend on the distance to the surface.

        Args:
            rgb: ``[n_views, H, W, 3]`` uint8.
            depth: ``[n_views, H, W]`` z-depth metres (0, NaN or inf = no return: skipped).
            poses: ``[n_views, 4, 4]`` camera-to-world.
            stride: pixel stride, an int >= 1.
        """
        stride = checks.integer("stride", stride, minimum=1, wrong_type=ValueError)
        rgb = np.asarray(rgb)
        depth = np.asarray(depth, np.float32)
        _check_rgbd(rgb, depth)
        d = np.ascontiguousarray(depth[:, ::stride, ::stride])
        c = np.ascontiguousarray(rgb[:, ::stride, ::stride])
        m = torch.as_tensor(poses)
        pts, valid = geometry.lift_depth(torch.from_numpy(d), m.reshape(-1, 4, 4), hfov_deg)
        col = torch.from_numpy(c).float() / 255.0
        keep = valid.reshape(-1)
        return cls(
            pts.reshape(-1, 3)[keep].float().contiguous(), col.reshape(-1, 3)[keep].contiguous()
        )

    def append(self, other: RGBPointCloud, voxel_size: float | None = None) -> RGBPointCloud:
        """Add another cloud in place (optionally re-down-sampling); returns self."""
        self.positions = torch.cat([self.positions, other.positions])
        self.colours = torch.cat([self.colours, other.colours])
        if voxel_size:
            self.voxel_down_sample(voxel_size)
        return self

    def voxel_down_sample(self, voxel_size: float) -> RGBPointCloud:
        """Replace the points by open3d voxel-grid averages (in place); returns self."""
        if not (voxel_size > 0 and math.isfinite(voxel_size)):
            raise ValueError(f"voxel_size: expected a positive number of metres, got {voxel_size}")
        pc = self.to_open3d().voxel_down_sample(float(voxel_size))
        self.positions = torch.from_numpy(np.asarray(pc.points, np.float32).copy())
        self.colours = torch.from_numpy(np.asarray(pc.colors, np.float32).copy())
        return self

    def to_open3d(self) -> o3d.geometry.PointCloud:
        pc = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(self.positions.numpy().astype(np.float64))
        )
        pc.colors = o3d.utility.Vector3dVector(self.colours.numpy().astype(np.float64))
        return pc

    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` atomically (``positions``, ``colours``)."""
        return _atomic_savez(path, positions=self.positions.numpy(), colours=self.colours.numpy())

    @classmethod
    def load(cls, path: str | Path) -> RGBPointCloud:
        z = _load_npz(path, ("positions", "colours"))
        return cls(torch.from_numpy(z["positions"]), torch.from_numpy(z["colours"]))
