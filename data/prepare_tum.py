# SPDX-License-Identifier: MIT
"""Convert a TUM RGB-D sequence (or your own recording in its format) into the layout dfslam.py
reads, once:

    python data/prepare_tum.py Datasets/TUM/rgbd_dataset_freiburg1_desk data/fr1_desk
    python dfslam.py --scene data/fr1_desk
    python data/prepare_tum.py SRC data/fr1_rpy_240 --start 240 --frames 121   # a segment

SRC holds rgb.txt and depth.txt ('timestamp filename' lines), the images they name, and
optionally groundtruth.txt ('timestamp tx ty tz qx qy qz qw', quaternion scalar-last, camera-to-
world). What it does:
- each RGB frame takes the nearest depth frame within 0.08 s (the peers' tolerance) or is left
  out, and the nearest ground-truth pose within 0.08 s, else a row of NaN (pose unknown); frames
  before the first one with a pose are left out, since frame 0's pose is the map's origin;
  `--start S --frames N` keeps frames S to S + N - 1 of the rest, their stamps the recording's;
- the camera is TUM's calibration for freiburg1/2/3 when the folder's name says which; for
  other recordings it comes from SRC/scene.json ({"fx", "fy", "cx", "cy", "depth_scale",
  optional "distortion": [k1, k2, p1, p2, k3], "bound"}) or from the flags;
- freiburg1 / freiburg2 colour is undistorted (OpenCV's k1 k2 p1 p2 k3 model; depth is left as
  TUM registered it, as the peers do); the RGB timestamps go to timestamps.txt, so dfslam's
  traj_est.txt pairs with groundtruth.txt in `evo_ape tum`. TUM also advises, for its registered
  depth, the ROS default camera without undistortion (`--camera 525 525 319.5 239.5 --distortion
  0 0 0 0 0`); that is not the default here, since the authors' configs use the calibration;
- with ground truth and no bound given, the bound is the box the converted frames' measured
  surface fills at the ground-truth poses (surface_bound), as the authors set one by hand per
  sequence; without ground truth none is written and dfslam.py estimates one from frame 0, which
  a camera that turns away soon leaves (fr1/rpy: 64 % of frame 36's surface lies outside it);
- scene.json gets the camera and the paper's TUM settings (15 tracking / 30 mapping iterations),
  the authors' where the paper is silent, per camera where they differ (the SDF-centre weight of
  the authors' one config for that camera's recordings); for a freiburg camera (a Kinect), also
  the sensor's depth noise, which our tracker (data/lm_tracker.py, data/ours.py) weighs its rays
  by ("tools": {"lm_tracker": {"depth_noise": ...}}; the paper's Adam does not read it).

The lens's resampling is built once per sequence and frames are written on every core: the 723
frames of fr1/rpy convert in 32 s on a 2-core AMD EPYC VM.
"""
import argparse
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import imageio.v3 as iio
import numpy as np
from scipy.spatial.transform import Rotation

from scene_layout import (BadInput, new_scene_folder, progress, run_main, write_frame,
                          write_scene)

BOUND_MARGIN = 0.2  # m around the surface a bound from the ground truth holds
MAX_DT = 0.08  # s: the peers' tolerance when pairing RGB with depth and pose timestamps
DEPTH_SCALE = 5000.0  # TUM depth png units per metre

# TUM's calibration: fx, fy, cx, cy, and OpenCV distortion k1 k2 p1 p2 k3 of colour.
CAMERAS = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), None),  # fr3 images come undistorted
}

# The paper's TUM iterations; the rest from the authors' configs (lr_R 0.0025 on a quaternion is
# about 0.005 rad). Their SDF-centre weight differs per sequence (freiburg1_desk 6000, freiburg2_xyz
# 250, freiburg3_office 2000, their three configs); here it is keyed by camera, so every freiburg1
# recording gets fr1/desk's 6000, and so on.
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
KINECT_NOISE = (0.0012, 0.0019, 0.4)  # sigma = 1.2 mm + 1.9 mm (z/m - 0.4)^2, Nguyen et al. 2012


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
    depth_scale = args.depth_scale or own.get("depth_scale", DEPTH_SCALE)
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


def read_sequence(src, frames, start=0):
    """rgb.txt, depth.txt and groundtruth.txt associated: `frames` (0: all) RGB frames with a
    depth frame, from the start-th of those from the first one with a pose on."""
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

    end = start + frames if frames else None
    keep = keep[start:end]
    if poses is not None:
        poses = poses[start:end]
    return Sequence(
        stamps=[stamps[i] for i in keep],
        colour_files=[os.path.join(src, rgb[i][0]) for i in keep],
        depth_files=[os.path.join(src, dep[j[i]][0]) for i in keep],
        poses=poses,
    )


def lens_map(H, W, intrinsics, distortion):
    """Where OpenCV's lens model (k1 k2 p1 p2 k3) imaged the ray of each pixel of an undistorted
    (H, W) image: rows (H, W) and columns (H, W) in the distorted one. The same for every frame
    of a sequence, so it is computed once."""
    fx, fy, cx, cy = intrinsics
    k1, k2, p1, p2, k3 = distortion
    v, u = np.mgrid[:H, :W].astype(float)
    x = (u - cx) / fx
    y = (v - cy) / fy

    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return yd * fy + cy, xd * fx + cx


class Bilinear(NamedTuple):
    """A bilinear resampling fixed once: for each output pixel (P = H * W), the flat indices
    (4, P) of its four neighbours in the input and their weights (4, P)."""
    index: np.ndarray
    weight: np.ndarray


def bilinear(rows, cols, H, W):
    """The Bilinear that samples an (H, W) image at rows, cols (H', W'); points past the border
    take the border's value (scipy's mode 'nearest')."""
    r = np.clip(rows, 0, H - 1).ravel()
    c = np.clip(cols, 0, W - 1).ravel()
    r0 = np.floor(r).astype(int)
    c0 = np.floor(c).astype(int)
    r1 = np.minimum(r0 + 1, H - 1)
    c1 = np.minimum(c0 + 1, W - 1)
    fr = r - r0  # how far past the upper-left neighbour, in [0, 1)
    fc = c - c0

    index = np.stack([r0 * W + c0, r0 * W + c1, r1 * W + c0, r1 * W + c1])
    weight = np.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc])
    return Bilinear(index.astype(np.int32), weight.astype(np.float32))


def resample(image, sampler, shape):
    """image (H, W, C) through a Bilinear -> (H', W', C) float32, one channel plane at a time
    (gathers from a contiguous plane are 3-4x quicker than from interleaved pixels)."""
    planes = np.ascontiguousarray(np.moveaxis(image, -1, 0)).reshape(image.shape[-1], -1)
    out = np.zeros((len(planes), sampler.index.shape[1]), np.float32)  # (C, P)
    for plane, channel in zip(planes, out):
        for index, weight in zip(sampler.index, sampler.weight):
            channel += weight * np.take(plane, index)
    return np.moveaxis(out, 0, -1).reshape(*shape, -1)


def undistort(colour, intrinsics, distortion):
    """One colour image (H, W, 3) through the lens model: each output pixel samples (bilinearly)
    the point where the lens imaged its ray. write_frames builds the sampler once instead."""
    H, W = colour.shape[:2]
    sampler = bilinear(*lens_map(H, W, intrinsics, distortion), H, W)
    return resample(colour, sampler, (H, W))


def read_image(path):
    """An image file as an array, or BadInput naming the file."""
    try:
        return iio.imread(path)
    except Exception as e:  # imageio raises many kinds; name the file
        raise BadInput(f"{path}: unreadable ({e})") from None


def surface_points(depth_file, c2w, camera, every):
    """One frame's measured surface (P, 3) in world coordinates, every `every`-th pixel each way."""
    fx, fy, cx, cy = camera.intrinsics
    depth = read_image(depth_file)[::every, ::every] / camera.depth_scale
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    x = (u * every - cx) / fx * z
    y = (v * every - cy) / fy * z
    cam = np.stack([x, y, z], 1)  # (P, 3) in the camera's OpenCV axes
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def surface_bound(sequence, camera, margin, every=8):
    """The box (3, 2) that the measured surface of the whole sequence fills, at the ground-truth
    poses, as the authors set a bound by hand per sequence: per axis from the 0.1st to the 99.9th
    percentile of every frame's back-projected depth (every `every`-th pixel each way), and the
    camera centres, plus margin (m), rounded outward to the cm. The percentiles leave out the
    few far readings (fr1/rpy measures some at up to 9.8 m) that would double the box and
    halve the map's resolution; rays to them are skipped, as to any surface outside a bound."""
    known = np.isfinite(sequence.poses).all((1, 2))
    depth_files = np.array(sequence.depth_files)[known]
    poses = sequence.poses[known]
    centres = poses[:, :3, 3]  # (N, 3)

    def points(k):
        return surface_points(depth_files[k], poses[k], camera, every)

    with ThreadPoolExecutor(os.cpu_count()) as pool:
        surface = np.concatenate(list(pool.map(points, range(len(poses)))))

    lo = np.minimum(np.percentile(surface, 0.1, 0), centres.min(0))
    hi = np.maximum(np.percentile(surface, 99.9, 0), centres.max(0))
    lo = np.floor((lo - margin) * 100) / 100
    hi = np.ceil((hi + margin) * 100) / 100
    return np.stack([lo, hi], 1).round(2).tolist()


# ---- checking --------------------------------------------------------------------------------
def check(src, sequence):
    """Refuse a sequence with no frame to convert."""
    if not sequence.stamps:
        raise BadInput(f"{src}: no RGB frame has a depth frame (and a pose) within {MAX_DT} s")


# ---- writing ---------------------------------------------------------------------------------
def write_frames(dst, sequence, camera):
    """Each frame's colour (undistorted where the lens needs it) and depth -> (H, W). Frames are
    written by as many threads as there are cores (PNG coding and numpy release the GIL)."""
    first = read_image(sequence.colour_files[0])
    size = first.shape[:2]
    sampler = None  # the lens's resampling, the same for every frame
    if camera.distortion:
        sampler = bilinear(*lens_map(*size, camera.intrinsics, camera.distortion), *size)

    def write(n):
        colour_file = sequence.colour_files[n]
        colour = read_image(colour_file)[..., :3]
        if colour.shape[:2] != size:
            raise BadInput(f"{colour_file}: {colour.shape[1]}x{colour.shape[0]}, but the first "
                           f"frame is {size[1]}x{size[0]}")
        if sampler is None:  # the file is copied as it is
            write_frame(dst, n, colour_file, sequence.depth_files[n])
        else:
            flat = resample(colour, sampler, size)
            colour = np.clip(np.round(flat), 0, 255).astype(np.uint8)
            write_frame(dst, n, colour_file, sequence.depth_files[n], colour)

    n_frames = len(sequence.colour_files)
    with ThreadPoolExecutor(os.cpu_count()) as pool:
        try:
            for n, _ in enumerate(pool.map(write, range(n_frames))):  # in order, errors raised
                progress(n, n_frames)
        except BadInput:
            pool.shutdown(cancel_futures=True)  # stop at the first bad frame
            raise
    return size


def scene_config(freiburg):
    """CONFIG with, for freiburg1/2/3, the sequence's SDF-centre weight."""
    config = dict(CONFIG)
    if freiburg:
        centre = {"sdf_centre": SDF_CENTRE[freiburg]}
        config.update(track_weights=centre, map_weights=centre)
    return config


def convert(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--frames", type=int, default=0, help="convert N frames (0: all)")
    ap.add_argument("--start", type=int, default=0,
                    help="from frame S on (0: the first with a pose): a segment, frames S..S+N-1")
    ap.add_argument("--camera", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"))
    ap.add_argument("--distortion", type=float, nargs=5, metavar=("K1", "K2", "P1", "P2", "K3"))
    ap.add_argument("--depth-scale", type=float,
                    help=f"png units a metre (default SRC/scene.json's, else {DEPTH_SCALE:g})")
    ap.add_argument("--bound", type=float, nargs=6, help="xmin xmax ymin ymax zmin zmax (m); "
                    "default: the surface every frame's depth shows at the ground-truth poses")
    ap.add_argument("--bound-margin", type=float, default=BOUND_MARGIN, help="metres around it")
    args = ap.parse_args(argv)
    if not os.path.isdir(args.src):
        raise BadInput(f"{args.src}: no such folder")

    camera = camera_of(args.src, args)
    sequence = read_sequence(args.src, args.frames, args.start)
    check(args.src, sequence)

    bound = camera.bound
    if bound is None and sequence.poses is not None:
        bound = surface_bound(sequence, camera, args.bound_margin)
        print(f"bound {bound}: the measured surface at the ground-truth poses")

    new_scene_folder(args.dst)
    H, W = write_frames(args.dst, sequence, camera)
    fx, fy, cx, cy = camera.intrinsics
    intrinsics = dict(H=H, W=W, fx=fx, fy=fy, cx=cx, cy=cy, depth_scale=camera.depth_scale)
    tools = {"evaluate": {"mesh_voxel": MESH_VOXEL.get(camera.freiburg, 0.01)}}
    if camera.freiburg:
        tools["lm_tracker"] = {"depth_noise": list(KINECT_NOISE)}
    write_scene(args.dst, intrinsics, scene_config(camera.freiburg), sequence.stamps,
                sequence.poses, bound, tools)


if __name__ == "__main__":
    sys.exit(run_main(convert, sys.argv[1:]))
