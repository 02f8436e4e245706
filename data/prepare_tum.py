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

import imageio.v3 as iio
import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

from scene_layout import BadInput, new_scene_folder, run_main, write_frame, write_scene

MAX_DT = 0.08  # s: the peers' tolerance when pairing RGB with depth and pose timestamps
DEPTH_SCALE = 5000.0  # TUM depth png units per metre
CAMERAS = {  # TUM's calibration: fx, fy, cx, cy, and OpenCV distortion k1 k2 p1 p2 k3 of colour
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), None)}  # fr3 images come undistorted
# The paper's TUM iterations; the rest from the authors' configs (lr_R 0.0025 on a quaternion is
# about 0.005 rad); their SDF-centre weight differs per sequence: fr1 6000, fr2 250, fr3 2000.
CONFIG = dict(track_iters=15, map_iters=30, n_strat=48, detach_color_weights=False,
              track_lr_trans=0.005, track_lr_rot=0.005, map_lr_grid=0.005, crop_edge=8)
SDF_CENTRE = {"freiburg1": 6000.0, "freiburg2": 250.0, "freiburg3": 2000.0}
MESH_VOXEL = {"freiburg2": 0.02}  # authors: fr2 meshes at 2 cm, the others at 1 cm


def read_list(path, columns):
    """The rows of a TUM list file ('#' lines are comments) -> stamps (N,) as written, as
    numbers (N,), and the other columns."""
    try:
        rows = [ln.split() for ln in open(path) if ln.strip() and not ln.startswith("#")]
        if not rows or any(len(r) < columns for r in rows):
            raise ValueError(f"no lines, or a line with fewer than {columns} columns")
        return [r[0] for r in rows], np.array([float(r[0]) for r in rows]), [r[1:] for r in rows]
    except (OSError, ValueError) as e:
        raise BadInput(f"{path}: {e}") from None


def nearest(t, ref):
    """Index of the entry of ref (M,) nearest to each t (N,), and the time between them."""
    order = np.argsort(ref, kind="stable")
    s = ref[order]
    hi = np.clip(np.searchsorted(s, t), 0, len(s) - 1)
    lo = np.clip(hi - 1, 0, None)
    j = np.where(np.abs(s[lo] - t) <= np.abs(s[hi] - t), lo, hi)
    return order[j], np.abs(s[j] - t)


def undistort(colour, intrinsics, distortion):
    """Colour (H, W, 3) through OpenCV's lens model: each output pixel samples (bilinearly) the
    point where the lens imaged its ray."""
    (fx, fy, cx, cy), (k1, k2, p1, p2, k3) = intrinsics, distortion
    v, u = np.mgrid[:colour.shape[0], :colour.shape[1]].astype(float)
    x, y = (u - cx) / fx, (v - cy) / fy
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([map_coordinates(colour[..., c].astype(float), [yd * fy + cy, xd * fx + cx],
                                     order=1, mode="nearest") for c in range(3)], -1)


def camera_of(src, args):
    """(intrinsics, distortion, depth scale, bound): freiburg by name, SRC/scene.json, or flags."""
    name = os.path.basename(os.path.normpath(src))
    own = os.path.join(src, "scene.json")
    meta = {}
    if os.path.exists(own):
        try:
            meta = json.load(open(own))
        except ValueError as e:
            raise BadInput(f"{own}: not valid JSON ({e})") from None
    fr = next((k for k in CAMERAS if k in name), None)
    intr, dist = CAMERAS[fr] if fr else (None, None)
    if all(k in meta for k in ("fx", "fy", "cx", "cy")):
        intr, dist = tuple(meta[k] for k in ("fx", "fy", "cx", "cy")), meta.get("distortion")
    intr, dist = args.camera or intr, args.distortion or dist
    if intr is None:
        raise BadInput(f"{src}: no camera: the folder name names no freiburg1/2/3, and neither "
                       f"{own} (fx, fy, cx, cy) nor --camera gives one")
    bound = args.bound and np.reshape(args.bound, (3, 2)).tolist()
    return fr, intr, dist, meta.get("depth_scale", args.depth_scale), bound or meta.get("bound")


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
    src, dst = args.src, args.dst
    if not os.path.isdir(src):
        raise BadInput(f"{src}: no such folder")
    fr, intr, dist, depth_scale, bound = camera_of(src, args)
    stamps, t_rgb, rgb = read_list(os.path.join(src, "rgb.txt"), 2)
    _, t_dep, dep = read_list(os.path.join(src, "depth.txt"), 2)
    j, gap = nearest(t_rgb, t_dep)
    keep = np.flatnonzero(gap < MAX_DT)
    poses, gt_path = None, os.path.join(src, "groundtruth.txt")
    if os.path.exists(gt_path):
        _, t_gt, gt = read_list(gt_path, 8)
        k, gap = nearest(t_rgb[keep], t_gt)
        try:
            gt = np.array([g[:7] for g in gt], float)[k]  # (N, 7): tx ty tz qx qy qz qw
        except ValueError as e:
            raise BadInput(f"{gt_path}: {e}") from None
        poses = np.full((len(keep), 4, 4), np.nan)
        known = gap < MAX_DT
        poses[known] = np.eye(4)
        poses[known, :3, :3] = Rotation.from_quat(gt[known, 3:]).as_matrix()  # scalar last
        poses[known, :3, 3] = gt[known, :3]
        first = np.argmax(known) if known.any() else len(keep)  # the map's origin needs a pose
        keep, poses = keep[first:], poses[first:]
    keep = keep[:args.frames or None]
    poses = None if poses is None else poses[:len(keep)]
    if not len(keep):
        raise BadInput(f"{src}: no RGB frame has a depth frame (and a pose) within {MAX_DT} s")
    new_scene_folder(dst)
    for n, i in enumerate(keep):
        colour_file, depth_file = os.path.join(src, rgb[i][0]), os.path.join(src, dep[j[i]][0])
        try:
            colour = iio.imread(colour_file)[..., :3]
        except Exception as e:  # imageio raises many kinds; name the file
            raise BadInput(f"{colour_file}: unreadable ({e})") from None
        H, W = colour.shape[:2]
        if dist:  # else the file is copied as it is
            colour = np.clip(np.round(undistort(colour, intr, dist)), 0, 255).astype(np.uint8)
        write_frame(dst, n, colour_file, depth_file, colour if dist else None)
    config = dict(CONFIG, mesh_voxel=MESH_VOXEL.get(fr, 0.01))
    if fr:
        config.update(track_weights={"sdf_centre": SDF_CENTRE[fr]},
                      map_weights={"sdf_centre": SDF_CENTRE[fr]})
    camera = dict(H=H, W=W, fx=intr[0], fy=intr[1], cx=intr[2], cy=intr[3], depth_scale=depth_scale)
    write_scene(dst, camera, config, [stamps[i] for i in keep], poses, bound)


if __name__ == "__main__":
    sys.exit(run_main(convert, sys.argv[1:]))
