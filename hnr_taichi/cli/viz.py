"""``hnr-viz``: pictures of houses, panoramas, feature clouds, RGB point clouds and training
curves.

Headless by default (open3d offscreen renderer and matplotlib's Agg to PNG); ``--show`` opens
the interactive open3d window instead. ``log`` draws a run's ``log.jsonl`` (any of the
trainings: CLIP, HNR, policy, waypoints) and, with ``--tensorboard``, converts it into
TensorBoard events (for runs made before the trainings wrote them).

Examples::

    hnr-viz demo --seed 0 --rooms 6 --out viz/          # house, map, panorama, both clouds
    hnr-viz house --seed 3 --rooms 4 --out viz/house.png
    hnr-viz house --mesh assets/simple_room.glb --out viz/simple_room.png
    hnr-viz map --mesh scans/stage.glb --up y --out viz/stage_map.png   # a y-up file
    hnr-viz map --seed 3 --rooms 4 --out viz/map.png
    hnr-viz panorama --seed 3 --rooms 4 --out viz/pano.png
    hnr-viz cloud viz/feature_cloud.npz --out viz/cloud.png   # FeatureCloud or RGBPointCloud
    hnr-viz log runs/hnr                                  # -> runs/hnr/curves.png
    hnr-viz log runs/hnr --tensorboard                    # + runs/hnr/tensorboard/ events
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

import numpy as np
import torch

try:  # open3d needs system libraries (libusb, libgomp, EGL / Vulkan): report what is missing
    import open3d as o3d

    from hnr_taichi import geometry
    from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud, lift_features
    from hnr_taichi.world import World
    from hnr_taichi.world.up_axis import UP_HELP, up_argument
    from hnr_taichi.world.visualize import (
        OffscreenUnavailableError,
        mesh_to_open3d,
        panorama_strip,
        path_to_open3d,
        points_to_spheres,
        render_scene_png,
        show,
    )
except ImportError as _exc:  # pragma: no cover (depends on the machine)
    _IMPORT_ERROR: ImportError | None = _exc
else:
    _IMPORT_ERROR = None

logger = logging.getLogger("hnr_taichi.cli.viz")


def _add_world_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="house generator seed")
    p.add_argument("--rooms", type=int, default=4, help="number of rooms (2-8)")
    p.add_argument("--mesh", type=Path, default=None, help="load this mesh file instead")
    p.add_argument("--up", type=up_argument, default="auto", help="--mesh: " + UP_HELP)


def _add_view_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--width", type=int, default=800)
    p.add_argument("--height", type=int, default=600)
    p.add_argument("--eye", type=float, nargs=3, default=None, help="camera position (auto)")
    p.add_argument("--look-at", type=float, nargs=3, default=None, help="camera target (auto)")
    p.add_argument("--show", action="store_true", help="open the interactive window instead")


def _world(args: argparse.Namespace) -> World:
    if args.mesh is not None:
        return World.from_file(args.mesh, up=args.up)
    return World.from_seed(args.seed, args.rooms)


def _demo_path(world: World, rng: np.random.Generator) -> np.ndarray:
    """A shortest path between two random navigable points far apart."""
    pts = world.sample_navigable_point(rng, 16)
    start = pts[0]
    far = max(pts[1:], key=lambda p: float(np.linalg.norm(p[:2] - start[:2])))
    return world.shortest_path(start, far)


def _emit(geoms: list, out: Path, args: argparse.Namespace) -> None:
    if args.show:
        show(geoms)
        return
    render_scene_png(geoms, out, args.width, args.height, eye=args.eye, centre=args.look_at)
    print(f"wrote {out}")


def cmd_house(args: argparse.Namespace) -> None:
    world = _world(args)
    geoms = [mesh_to_open3d(world.mesh)]
    if args.path:
        path = _demo_path(world, np.random.default_rng(args.seed))
        geoms += [
            path_to_open3d(path + [0, 0, 0.1]),
            points_to_spheres(path[[0, -1]] + [0, 0, 0.1]),
        ]
    _emit(geoms, args.out, args)


def cmd_map(args: argparse.Namespace) -> None:
    from hnr_taichi.plots import save_figure, world_map_figure

    world = _world(args)
    path = _demo_path(world, np.random.default_rng(args.seed)) if args.path else None
    save_figure(world_map_figure(world, path, args.ppm, title=world.name), args.out)
    print(f"wrote {args.out}")


def cmd_log(args: argparse.Namespace) -> None:
    from hnr_taichi.plots import save_figure, training_log_figure
    from hnr_taichi.runlog import (
        SCHEMAS,
        clean_records,
        detect_schema,
        jsonl_to_tensorboard,
        log_series,
        read_log,
    )

    path = args.run if args.run.is_file() else args.run / "log.jsonl"
    records = read_log(path)
    schema = SCHEMAS[args.kind] if args.kind else detect_schema(records)
    kept, resumes = clean_records(records, schema)
    series = log_series(kept, schema)
    title = f"{path.parent} ({schema.name} training, {len(kept)} records)"
    out = args.out if args.out is not None else path.parent / "curves.png"
    save_figure(training_log_figure(series, schema.step_key, title, resumes), out)
    print(f"wrote {out} ({len(series)} curves)")
    if args.tensorboard:
        tb_dir, n = jsonl_to_tensorboard(path, args.tb_dir, schema, overwrite=args.overwrite)
        print(
            f"wrote {n} records as TensorBoard events to {tb_dir} (tensorboard --logdir {tb_dir})"
        )


def cmd_panorama(args: argparse.Namespace) -> None:
    world = _world(args)
    p = world.sample_navigable_point(np.random.default_rng(args.seed))[0]
    res = world.render_panorama(p, math.radians(args.heading), resolution=args.resolution)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    panorama_strip(res.rgb, res.depth).save(args.out)
    print(f"wrote {args.out} (agent at {np.round(p, 2).tolist()})")


def cmd_cloud(args: argparse.Namespace) -> None:
    if not args.cloud.is_file():
        raise ValueError(f"cloud: expected an existing .npz file, got {str(args.cloud)!r}")
    try:
        with np.load(args.cloud) as z:
            keys = set(z.files)
    except Exception as exc:
        raise ValueError(f"cloud: expected a readable .npz file, got {str(args.cloud)!r}") from exc
    if "features" in keys:
        pc = FeatureCloud.load(args.cloud).to_open3d(args.colours)
    else:
        pc = RGBPointCloud.load(args.cloud).to_open3d()
    _emit([pc], args.out, args)


def _patch_features(rgb: np.ndarray, depth: np.ndarray, grid: int) -> torch.Tensor:
    """Stand-in grid features without CLIP: per-region mean colour and colour spread,
    ``[n_views, grid, grid, 6]``. Only for pictures of the cloud machinery."""
    v, h, w, _ = rgb.shape
    x = torch.from_numpy(rgb.astype(np.float32) / 255.0)
    x = x.reshape(v, grid, h // grid, grid, w // grid, 3).permute(0, 1, 3, 2, 4, 5)
    x = x.reshape(v, grid, grid, -1, 3)
    return torch.cat([x.mean(3), x.std(3)], dim=-1)


def _below(pc: o3d.geometry.PointCloud, zmax: float) -> o3d.geometry.PointCloud:
    """The points of ``pc`` lower than ``zmax``."""
    keep = np.nonzero(np.asarray(pc.points)[:, 2] < zmax)[0]
    return pc.select_by_index(keep.tolist())


def cmd_demo(args: argparse.Namespace) -> None:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    world = _world(args)
    rng = np.random.default_rng(args.seed)
    path = _demo_path(world, rng)
    # walk the path: a panorama every ~1 m
    seg = np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    stops = np.interp(np.arange(0.0, s[-1] + 1e-9, 1.0), s, np.arange(len(path)))
    cloud = FeatureCloud.empty(6)
    rgb_cloud = RGBPointCloud.empty()
    for k, f in enumerate(stops):
        i = min(int(f), len(path) - 2)
        p = path[i] + (f - i) * (path[i + 1] - path[i])
        d = path[i + 1] - path[i]
        heading = math.atan2(d[1], d[0])
        res = world.render_panorama(p, heading, resolution=224, ids=False)
        poses = geometry.panorama_poses(p, heading)
        cloud.append(
            lift_features(_patch_features(res.rgb, res.depth, 7), res.depth, poses, step=k)
        )
        rgb_cloud.append(
            RGBPointCloud.from_rgbd(res.rgb, res.depth, poses, voxel_size=0.05), voxel_size=0.05
        )
        if k == 0:
            panorama_strip(res.rgb, res.depth).save(out / "panorama.png")
    cloud.save(out / "feature_cloud.npz")
    rgb_cloud.save(out / "rgb_cloud.npz")
    from hnr_taichi.plots import save_figure, world_map_figure

    save_figure(world_map_figure(world, path, title=world.name), out / "map.png")
    lifted = path + [0, 0, 0.1]
    view = {"width": args.width, "height": args.height}
    zmax = world.floor_z + 2.0  # hide ceiling points: the pictures look from above
    written = [out / "panorama.png", out / "map.png"]
    if args.show:
        show([mesh_to_open3d(world.mesh), path_to_open3d(lifted)])
        return
    written.append(
        render_scene_png(
            [_below(cloud.to_open3d("pca"), zmax), path_to_open3d(lifted)],
            out / "feature_cloud.png",
            point_size=6.0,
            **view,
        )
    )
    written.append(
        render_scene_png(
            [_below(rgb_cloud.to_open3d(), zmax), path_to_open3d(lifted)],
            out / "rgb_cloud.png",
            point_size=3.0,
            **view,
        )
    )
    written.append(
        render_scene_png(
            [
                mesh_to_open3d(world.mesh),
                path_to_open3d(lifted),
                points_to_spheres(lifted[[0, -1]]),
            ],
            out / "house.png",
            **view,
        )
    )
    for w in written:
        print(f"wrote {w}")
    print(
        f"feature cloud: {len(cloud)} points, RGB cloud: {len(rgb_cloud)} points, "
        f"path {s[-1]:.2f} m, {len(stops)} panoramas"
    )


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hnr-viz", description=__doc__.split("\n")[0])
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("house", help="render a house mesh (ceilings removed) to PNG")
    _add_world_args(p)
    _add_view_args(p)
    p.add_argument("--path", action="store_true", help="draw a random shortest path")
    p.add_argument("--out", type=Path, default=Path("outputs/house.png"))
    p.set_defaults(func=cmd_house)

    p = sub.add_parser("map", help="top-down map PNG (rooms, objects, navigable region)")
    _add_world_args(p)
    p.add_argument("--path", action="store_true", help="draw a random shortest path")
    p.add_argument("--ppm", type=float, default=80.0, help="pixels per metre of the map")
    p.add_argument("--out", type=Path, default=Path("outputs/map.png"))
    p.set_defaults(func=cmd_map)

    p = sub.add_parser("panorama", help="12-view RGB + depth strip at a random navigable point")
    _add_world_args(p)
    p.add_argument("--heading", type=float, default=0.0, help="degrees")
    p.add_argument("--resolution", type=int, default=224)
    p.add_argument("--out", type=Path, default=Path("outputs/panorama.png"))
    p.set_defaults(func=cmd_panorama)

    p = sub.add_parser("cloud", help="render a saved FeatureCloud / RGBPointCloud .npz")
    p.add_argument("cloud", type=Path)
    p.add_argument("--colours", choices=["pca", "rgb"], default="pca")
    _add_view_args(p)
    p.add_argument("--out", type=Path, default=Path("outputs/cloud.png"))
    p.set_defaults(func=cmd_cloud)

    p = sub.add_parser(
        "log", help="training curves of a run's log.jsonl (and TensorBoard events from it)"
    )
    p.add_argument("run", type=Path, help="run folder with log.jsonl, or the JSONL file")
    p.add_argument("--out", type=Path, default=None, help="PNG (default: <run>/curves.png)")
    p.add_argument(
        "--kind",
        choices=("clip", "hnr", "policy", "waypoints"),
        default=None,
        help="which training wrote the log (default: detected from its fields)",
    )
    p.add_argument(
        "--tensorboard",
        action="store_true",
        help="also convert the log into TensorBoard events (runs made before the trainings "
        "wrote them)",
    )
    p.add_argument(
        "--tb-dir", type=Path, default=None, help="events folder (default: <run>/tensorboard)"
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace the event files already in --tb-dir"
    )
    p.set_defaults(func=cmd_log)

    p = sub.add_parser("demo", help="walk a path: panorama, map, both clouds, house PNGs")
    _add_world_args(p)
    _add_view_args(p)
    p.add_argument("--out", type=Path, default=Path("outputs/viz"))
    p.set_defaults(func=cmd_demo)
    return ap


def _import_error_message(exc: ImportError) -> str:
    text = str(exc)
    libs = {
        "libusb": "libusb-1.0-0",
        "libgomp": "libgomp1",
        "libGL": "libgl1",
        "libEGL": "libegl1",
        "libvulkan": "libvulkan1",
    }
    missing = next((pkg for key, pkg in libs.items() if key in text), None)
    hint = f" Missing system library: install {missing}." if missing else ""
    return f"hnr-viz: cannot import open3d: {text}.{hint}"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if _IMPORT_ERROR is not None and args.command != "log":  # pragma: no cover (the machine)
        print(_import_error_message(_IMPORT_ERROR), file=sys.stderr)
        return 2
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        args.func(args)
    except OffscreenUnavailableError as exc:
        print(f"hnr-viz: {exc}", file=sys.stderr)
        return 2
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"hnr-viz: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
