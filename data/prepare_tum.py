# SPDX-License-Identifier: MIT
"""Convert a TUM RGB-D sequence (or your own recording in its format) into the layout dfslam.py
reads, once:

    python data/prepare_tum.py Datasets/TUM/rgbd_dataset_freiburg1_desk data/fr1_desk
    python dfslam.py --scene data/fr1_desk

SRC holds rgb.txt and depth.txt ('timestamp filename' lines), the images they name, and
optionally groundtruth.txt ('timestamp tx ty tz qx qy qz qw', quaternion scalar-last, camera-to-
world). What it does:
- each RGB frame takes the nearest depth frame within 0.08 s (the peers' tolerance) or is left
  out, and the nearest ground-truth pose within 0.08 s, else a row of NaN (pose unknown); frames
  before the first one with a pose are left out, since frame 0's pose is the map's origin;
- the camera is TUM's calibration for freiburg1/2/3 when the folder's name says which; for
  other recordings it comes from SRC/scene.json ({"fx", "fy", "cx", "cy", "depth_scale",
  optional "distortion": [k1, k2, p1, p2, k3], "bound"}) or from the flags;
- freiburg1 / freiburg2 colour is undistorted (OpenCV's k1 k2 p1 p2 k3 model; depth is left as
  TUM registered it, as the peers do); the RGB timestamps go to timestamps.txt, so dfslam's
  traj_est.txt pairs with groundtruth.txt in `evo_ape tum`;
- scene.json gets the camera and the paper's TUM settings (15 tracking / 30 mapping iterations),
  the authors' where the paper is silent, per sequence where they differ (the SDF-centre weight).
"""
import argparse
import json
import os
import sys
from typing import NamedTuple

import imageio.v3 as iio
import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

from scene_layout import BadInput, new_scene_folder, run_main, write_frame, write_scene

MAX_DT = 0.08  # s: the peers' tolerance when pairing RGB with depth and pose timestamps
DEPTH_SCALE = 5000.0  # TUM depth png units per metre

# TUM's calibration: fx, fy, cx, cy, and OpenCV distortion k1 k2 p1 p2 k3 of colour.
CAMERAS = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), None),  # fr3 images come undistorted
}

# The paper's TUM iterations; the rest from the authors' configs (lr_R 0.0025 on a quaternion is
# about 0.005 rad); their SDF-centre weight differs per sequence: fr1 6000, fr2 250, fr3 2000.
CONFIG = dict(
    track_iters=15,
    map_iters=30,
    n_strat=48,
    detach_color_weights=False,
    track_lr_trans=0.005,
    track_lr_rot=0.005,
    map_lr_grid=0.005,
    crop_edge=8,
)
SDF_CENTRE = {"freiburg1": 6000.0, "freiburg2": 250.0, "freiburg3": 2000.0}
MESH_VOXEL = {"freiburg2": 0.02}  # authors: fr2 meshes at 2 cm, the others at 1 cm


class Camera(NamedTuple):
    """A recording's camera: freiburg1/2/3 (or None), fx fy cx cy, distortion (or None)."""
    freiburg: str
    intrinsics: tuple
    distortion: tuple
    depth_scale: float
    bound: list  # [[xmin, xmax], [ymin, ymax], [zmin, zmax]] or None


class Sequence(NamedTuple):
    """What the lists say, associated: per kept frame its stamp, colour and depth file, pose."""
    stamps: list
    colour_files: list
    depth_files: list
    poses: np.ndarray  # (N, 4, 4), NaN where unknown, or None


# ---- reading ---------------------------------------------------------------------------------
def read_list(path, columns):
    """The rows of a TUM list file ('#' lines are comments) -> stamps (N,) as written, as
    numbers (N,), and the other columns."""
    try:
        with open(path) as f:
            rows = [line.split() for line in f if line.strip() and not line.startswith("#")]
        if not rows or any(len(r) < columns for r in rows):
            raise ValueError(f"no lines, or a line with fewer than {columns} columns")
        stamps = [r[0] for r in rows]
        times = np.array([float(r[0]) for r in rows])
    except (OSError, ValueError) as e:
        raise BadInput(f"{path}: {e}") from None
    return stamps, times, [r[1:] for r in rows]


def read_own_camera(path):
    """SRC/scene.json as a dict, or {} without one."""
    if not os.path.exists(path):
        return {}
    try:
        with open(path) as f:
            return json.load(f)
    except ValueError as e:
        raise BadInput(f"{path}: not valid JSON ({e})") from None


def camera_of(src, args):
    """The Camera: freiburg by the folder's name, else SRC/scene.json, and the flags over both."""
    name = os.path.basename(os.path.normpath(src))
    own_path = os.path.join(src, "scene.json")
    own = read_own_camera(own_path)

    freiburg = next((k for k in CAMERAS if k in name), None)
    intrinsics, distortion = CAMERAS.get(freiburg, (None, None))
    if all(k in own for k in ("fx", "fy", "cx", "cy")):
        intrinsics = tuple(own[k] for k in ("fx", "fy", "cx", "cy"))
        distortion = own.get("distortion")
    intrinsics = args.camera or intrinsics
    distortion = args.distortion or distortion
    if intrinsics is None:
        raise BadInput(f"{src}: no camera: the folder name names no freiburg1/2/3, and neither "
                       f"{own_path} (fx, fy, cx, cy) nor --camera gives one")

    bound = own.get("bound")
    if args.bound:
        bound = np.reshape(args.bound, (3, 2)).tolist()
    depth_scale = own.get("depth_scale", args.depth_scale)
    return Camera(freiburg, intrinsics, distortion, depth_scale, bound)


def nearest(t, ref):
    """Index of the entry of ref (M,) nearest to each t (N,), and the time between them."""
    order = np.argsort(ref, kind="stable")
    s = ref[order]
    hi = np.clip(np.searchsorted(s, t), 0, len(s) - 1)
    lo = np.clip(hi - 1, 0, None)
    j = np.where(np.abs(s[lo] - t) <= np.abs(s[hi] - t), lo, hi)
    return order[j], np.abs(s[j] - t)


def read_poses(path, t_rgb):
    """groundtruth.txt's pose nearest each RGB time (N,) within MAX_DT -> (N, 4, 4), NaN rows
    where none is that close."""
    _, t_gt, rows = read_list(path, 8)
    k, gap = nearest(t_rgb, t_gt)
    try:
        gt = np.array([r[:7] for r in rows], float)[k]  # (N, 7): tx ty tz qx qy qz qw
    except ValueError as e:
        raise BadInput(f"{path}: {e}") from None

    known = gap < MAX_DT
    poses = np.full((len(t_rgb), 4, 4), np.nan)
    poses[known] = np.eye(4)
    poses[known, :3, :3] = Rotation.from_quat(gt[known, 3:]).as_matrix()  # scalar last
    poses[known, :3, 3] = gt[known, :3]
    return poses


def read_sequence(src, frames):
    """rgb.txt, depth.txt and groundtruth.txt associated: the first `frames` (0: all) RGB frames
    with a depth frame, from the first one with a pose on."""
    stamps, t_rgb, rgb = read_list(os.path.join(src, "rgb.txt"), 2)
    _, t_dep, dep = read_list(os.path.join(src, "depth.txt"), 2)
    j, gap = nearest(t_rgb, t_dep)
    keep = np.flatnonzero(gap < MAX_DT)

    poses = None
    gt_path = os.path.join(src, "groundtruth.txt")
    if os.path.exists(gt_path):
        poses = read_poses(gt_path, t_rgb[keep])
        known = np.isfinite(poses).all((1, 2))
        first = np.argmax(known) if known.any() else len(keep)  # the map's origin needs one
        keep = keep[first:]
        poses = poses[first:]

    keep = keep[:frames or None]
    if poses is not None:
        poses = poses[:len(keep)]
    return Sequence(
        stamps=[stamps[i] for i in keep],
        colour_files=[os.path.join(src, rgb[i][0]) for i in keep],
        depth_files=[os.path.join(src, dep[j[i]][0]) for i in keep],
        poses=poses,
    )


def undistort(colour, intrinsics, distortion):
    """Colour (H, W, 3) through OpenCV's lens model: each output pixel samples (bilinearly) the
    point where the lens imaged its ray."""
    fx, fy, cx, cy = intrinsics
    k1, k2, p1, p2, k3 = distortion
    v, u = np.mgrid[:colour.shape[0], :colour.shape[1]].astype(float)
    x = (u - cx) / fx
    y = (v - cy) / fy

    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y

    where = [yd * fy + cy, xd * fx + cx]  # rows, columns in the distorted image
    channels = []
    for c in range(3):
        plane = colour[..., c].astype(float)
        channels.append(map_coordinates(plane, where, order=1, mode="nearest"))
    return np.stack(channels, -1)


# ---- checking --------------------------------------------------------------------------------
def check(src, sequence):
    """Refuse a sequence with no frame to convert."""
    if not sequence.stamps:
        raise BadInput(f"{src}: no RGB frame has a depth frame (and a pose) within {MAX_DT} s")


# ---- writing ---------------------------------------------------------------------------------
def write_frames(dst, sequence, camera):
    """Each frame's colour (undistorted where the lens needs it) and depth -> (H, W)."""
    for n, (colour_file, depth_file) in enumerate(zip(sequence.colour_files,
                                                       sequence.depth_files)):
        try:
            colour = iio.imread(colour_file)[..., :3]
        except Exception as e:  # imageio raises many kinds; name the file
            raise BadInput(f"{colour_file}: unreadable ({e})") from None
        H, W = colour.shape[:2]

        if camera.distortion:
            flat = undistort(colour, camera.intrinsics, camera.distortion)
            colour = np.clip(np.round(flat), 0, 255).astype(np.uint8)
            write_frame(dst, n, colour_file, depth_file, colour)
        else:  # the file is copied as it is
            write_frame(dst, n, colour_file, depth_file)
    return H, W


def scene_config(freiburg):
    """CONFIG with the sequence's mesh voxel and, for freiburg1/2/3, its SDF-centre weight."""
    config = dict(CONFIG, mesh_voxel=MESH_VOXEL.get(freiburg, 0.01))
    if freiburg:
        centre = {"sdf_centre": SDF_CENTRE[freiburg]}
        config.update(track_weights=centre, map_weights=centre)
    return config


def convert(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--frames", type=int, default=0, help="convert the first N frames (0: all)")
    ap.add_argument("--camera", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"))
    ap.add_argument("--distortion", type=float, nargs=5, metavar=("K1", "K2", "P1", "P2", "K3"))
    ap.add_argument("--depth-scale", type=float, default=DEPTH_SCALE, help="png units a metre")
    ap.add_argument("--bound", type=float, nargs=6, help="xmin xmax ymin ymax zmin zmax (m)")
    args = ap.parse_args(argv)
    if not os.path.isdir(args.src):
        raise BadInput(f"{args.src}: no such folder")

    camera = camera_of(args.src, args)
    sequence = read_sequence(args.src, args.frames)
    check(args.src, sequence)

    new_scene_folder(args.dst)
    H, W = write_frames(args.dst, sequence, camera)
    fx, fy, cx, cy = camera.intrinsics
    intrinsics = dict(H=H, W=W, fx=fx, fy=fy, cx=cx, cy=cy, depth_scale=camera.depth_scale)
    write_scene(args.dst, intrinsics, scene_config(camera.freiburg), sequence.stamps,
                sequence.poses, camera.bound)


if __name__ == "__main__":
    sys.exit(run_main(convert, sys.argv[1:]))
