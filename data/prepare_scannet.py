# SPDX-License-Identifier: MIT
"""Convert a ScanNet scene, as ScanNet's SensReader exports it, into the layout dfslam.py reads,
once:

    python data/prepare_scannet.py Datasets/scannet/scans/scene0000_00 data/scene0000_00
    python dfslam.py --scene data/scene0000_00

SRC holds color/N.jpg, depth/N.png (millimetres), pose/N.txt (camera-to-world 4x4, -inf where
the reconstruction lost the camera) and intrinsic/intrinsic_color.txt, directly or under
frames/. What it does:
- frames are ordered by the integer N (10.jpg after 9.jpg: the names are not zero-padded);
- colour (1296 x 968) is resized to the depth's 640 x 480 (bilinear) and written as PNG; the
  colour intrinsics are scaled to that size (without them, the peers' fixed 640 x 480 camera);
- poses with inf or NaN become rows of NaN (unknown; left out of the ATE); frames before the first
  known pose are left out, since frame 0's pose is the map's origin;
- scene.json gets the camera, a bound if SRC/scene.json or --bound gives one (else dfslam
  estimates one from the first frame), and the paper's ScanNet settings (15 tracking / 30
  mapping iterations), the authors' where the paper is silent, per scene where they differ.
"""
import argparse
import glob
import json
import os
import sys
from typing import NamedTuple

import imageio.v3 as iio
import numpy as np
from PIL import Image

from scene_layout import (BadInput, new_scene_folder, progress, run_main, write_frame,
                          write_scene)

DEPTH_SCALE = 1000.0  # ScanNet depth png units (mm) per metre
CAMERA = dict(  # the peers' fixed camera, for an export without intrinsics
    H=480,
    W=640,
    fx=577.590698,
    fy=578.729797,
    cx=318.905426,
    cy=242.683609,
)

# The paper's ScanNet iterations; the rest from the authors' configs (lr_R 0.0025 on a
# quaternion is about 0.005 rad), whose SDF weights differ per scene (their scannet.yaml: 500).
CONFIG = dict(
    track_iters=15,
    map_iters=30,
    n_strat=48,
    detach_color_weights=False,
    track_lr_trans=0.0005,
    track_lr_rot=0.005,
    crop_edge=10,
)
TOOLS = {"evaluate": {"mesh_voxel": 0.02}}  # the authors' ScanNet meshes, at 2 cm
PER_SCENE = {  # authors' per-scene configs: SDF-centre weight, and what else differs
    "scene0000": dict(sdf_centre=250.0, tr=0.04),
    "scene0059": dict(sdf_centre=250.0, map_tail=50.0),
    "scene0106": dict(sdf_centre=200.0),
    "scene0169": dict(sdf_centre=200.0),
    "scene0181": dict(sdf_centre=500.0),
    "scene0207": dict(sdf_centre=500.0),
}


class Export(NamedTuple):
    """The frames to convert: files (ordered by N), their N, poses (N, 4, 4) or None."""
    root: str
    colour_files: list
    depth_files: list
    ids: list
    poses: np.ndarray


def scene_config(name):
    """CONFIG with this scene's loss weights (and truncation), by its 'sceneNNNN' name."""
    own = next((v for k, v in PER_SCENE.items() if name.startswith(k)), {})
    centre = own.get("sdf_centre", 500.0)
    map_weights = {"sdf_centre": centre}
    if "map_tail" in own:
        map_weights["sdf_tail"] = own["map_tail"]
    config = dict(CONFIG, track_weights={"sdf_centre": centre}, map_weights=map_weights)
    if "tr" in own:
        config["tr"] = own["tr"]
    return config


# ---- reading ---------------------------------------------------------------------------------
def number(path):
    """N of a file N.ext."""
    return int(os.path.splitext(os.path.basename(path))[0])


def numbered(folder, ext):
    """Files N.ext of a folder, ordered by the integer N."""
    files = glob.glob(os.path.join(folder, f"*.{ext}"))
    files = [f for f in files if os.path.splitext(os.path.basename(f))[0].isdigit()]
    return sorted(files, key=number)


def read_matrix(path):
    """A 4x4 matrix from a text file, its errors naming the file."""
    try:
        return np.loadtxt(path).reshape(4, 4)
    except (OSError, ValueError) as e:
        raise BadInput(f"{path}: not a 4x4 matrix ({e})") from None


def read_export(src):
    """The export's colour, depth and pose files, and the poses (-inf rows become NaN)."""
    root = src
    if os.path.isdir(os.path.join(src, "frames")):
        root = os.path.join(src, "frames")
    colour = numbered(f"{root}/color", "jpg")
    depth = numbered(f"{root}/depth", "png")
    pose_files = numbered(f"{root}/pose", "txt")
    counts_differ = len(colour) != len(depth) or (pose_files and len(pose_files) != len(colour))
    if not colour or counts_differ:
        raise BadInput(f"{root}: {len(colour)} color/*.jpg, {len(depth)} depth/*.png and "
                       f"{len(pose_files)} pose/*.txt (want as many of each, poses optional)")

    poses = None
    if pose_files:
        poses = np.stack([read_matrix(p) for p in pose_files])
        poses[~np.isfinite(poses).all((1, 2))] = np.nan  # -inf rows: the pose is unknown
    return Export(root, colour, depth, [number(f) for f in colour], poses)


def read_camera(export):
    """The camera at the depth's size: the colour intrinsics scaled (pixel centres preserved)."""
    try:
        colour_size = iio.improps(export.colour_files[0]).shape[:2]
        depth_size = iio.improps(export.depth_files[0]).shape[:2]
    except Exception as e:  # imageio raises many kinds; name the files
        raise BadInput(f"{export.colour_files[0]} / {export.depth_files[0]}: unreadable ({e})"
                       ) from None
    hc, wc = colour_size
    hd, wd = depth_size
    camera = dict(CAMERA, H=hd, W=wd)

    path = f"{export.root}/intrinsic/intrinsic_color.txt"
    if os.path.exists(path):
        K = read_matrix(path)
        sx = wd / wc
        sy = hd / hc
        camera.update(
            fx=K[0, 0] * sx,
            fy=K[1, 1] * sy,
            cx=(K[0, 2] + 0.5) * sx - 0.5,
            cy=(K[1, 2] + 0.5) * sy - 0.5,
        )
    return camera, colour_size


def read_bound(src, flag):
    """--bound if given, else SRC/scene.json's 'bound', else None."""
    if flag:
        return np.reshape(flag, (3, 2)).tolist()
    own = os.path.join(src, "scene.json")
    if not os.path.exists(own):
        return None
    try:
        with open(own) as f:
            return json.load(f).get("bound")
    except ValueError as e:
        raise BadInput(f"{own}: not valid JSON ({e})") from None


# ---- checking --------------------------------------------------------------------------------
def frame_range(export, frames):
    """The frames to write (start, stop): from the first known pose, `frames` of them (0: all)."""
    start = 0
    if export.poses is not None:
        known = np.isfinite(export.poses).all((1, 2))
        start = np.argmax(known) if known.any() else len(known)  # the map's origin needs one
    stop = len(export.colour_files)
    if frames:
        stop = min(stop, start + frames)
    if start >= stop:
        raise BadInput(f"{export.root}/pose: no frame has a finite pose")
    return start, stop


# ---- writing ---------------------------------------------------------------------------------
def write_frames(dst, export, start, stop, camera, colour_size):
    """Frames start..stop-1, colour resized to the depth's size where they differ."""
    size = (camera["W"], camera["H"])
    for n, i in enumerate(range(start, stop)):
        try:
            image = Image.fromarray(iio.imread(export.colour_files[i])[..., :3])
        except Exception as e:
            raise BadInput(f"{export.colour_files[i]}: unreadable ({e})") from None
        small = None
        if colour_size != (camera["H"], camera["W"]):
            small = np.asarray(image.resize(size, Image.BILINEAR))
        write_frame(dst, n, export.colour_files[i], export.depth_files[i], small)
        progress(n, stop - start)


def convert(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--frames", type=int, default=0, help="convert the first N frames (0: all)")
    ap.add_argument("--bound", type=float, nargs=6, help="xmin xmax ymin ymax zmin zmax (m)")
    args = ap.parse_args(argv)
    if not os.path.isdir(args.src):
        raise BadInput(f"{args.src}: no such folder")

    export = read_export(args.src)
    start, stop = frame_range(export, args.frames)
    camera, colour_size = read_camera(export)
    bound = read_bound(args.src, args.bound)

    new_scene_folder(args.dst)
    write_frames(args.dst, export, start, stop, camera, colour_size)
    poses = None
    if export.poses is not None:
        poses = export.poses[start:stop]
    name = os.path.basename(os.path.normpath(args.src))
    write_scene(args.dst, dict(camera, depth_scale=DEPTH_SCALE), scene_config(name),
                export.ids[start:stop], poses, bound, TOOLS)


if __name__ == "__main__":
    sys.exit(run_main(convert, sys.argv[1:]))
