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

import imageio.v3 as iio
import numpy as np
from PIL import Image

from scene_layout import BadInput, new_scene_folder, run_main, write_frame, write_scene

DEPTH_SCALE = 1000.0  # ScanNet depth png units (mm) per metre
CAMERA = dict(H=480, W=640, fx=577.590698, fy=578.729797, cx=318.905426, cy=242.683609)  # peers'
# The paper's ScanNet iterations; the rest from the authors' configs (lr_R 0.0025 on a
# quaternion is about 0.005 rad), whose SDF weights differ per scene (their scannet.yaml: 500).
CONFIG = dict(track_iters=15, map_iters=30, n_strat=48, detach_color_weights=False,
              track_lr_trans=0.0005, track_lr_rot=0.005, crop_edge=10, mesh_voxel=0.02)
PER_SCENE = {  # authors' per-scene configs: SDF-centre weight, and what else differs
    "scene0000": dict(sdf_centre=250.0, tr=0.04),
    "scene0059": dict(sdf_centre=250.0, map_tail=50.0),
    "scene0106": dict(sdf_centre=200.0), "scene0169": dict(sdf_centre=200.0),
    "scene0181": dict(sdf_centre=500.0), "scene0207": dict(sdf_centre=500.0)}


def scene_config(name):
    """CONFIG with this scene's loss weights (and truncation), by its 'sceneNNNN' name."""
    own = next((v for k, v in PER_SCENE.items() if name.startswith(k)), {})
    centre = own.get("sdf_centre", 500.0)
    map_weights = {"sdf_centre": centre, **({"sdf_tail": own["map_tail"]} if "map_tail" in own
                                            else {})}
    extra = {"tr": own["tr"]} if "tr" in own else {}
    return dict(CONFIG, track_weights={"sdf_centre": centre}, map_weights=map_weights, **extra)


def numbered(folder, ext):
    """Files N.ext of a folder, ordered by the integer N."""
    files = glob.glob(os.path.join(folder, f"*.{ext}"))
    return sorted((f for f in files if os.path.splitext(os.path.basename(f))[0].isdigit()),
                  key=lambda f: int(os.path.splitext(os.path.basename(f))[0]))


def read_matrix(path):
    """A 4x4 matrix from a text file, its errors naming the file."""
    try:
        return np.loadtxt(path).reshape(4, 4)
    except (OSError, ValueError) as e:
        raise BadInput(f"{path}: not a 4x4 matrix ({e})") from None


def convert(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--frames", type=int, default=0, help="convert the first N frames (0: all)")
    ap.add_argument("--bound", type=float, nargs=6, help="xmin xmax ymin ymax zmin zmax (m)")
    args = ap.parse_args(argv)
    src = args.src
    if not os.path.isdir(src):
        raise BadInput(f"{src}: no such folder")
    root = os.path.join(src, "frames") if os.path.isdir(os.path.join(src, "frames")) else src
    colour, depth = numbered(f"{root}/color", "jpg"), numbered(f"{root}/depth", "png")
    pose_files = numbered(f"{root}/pose", "txt")
    if not colour or len(colour) != len(depth) or pose_files and len(pose_files) != len(colour):
        raise BadInput(f"{root}: {len(colour)} color/*.jpg, {len(depth)} depth/*.png and "
                       f"{len(pose_files)} pose/*.txt (want as many of each, poses optional)")
    ids = [int(os.path.splitext(os.path.basename(f))[0]) for f in colour]
    poses, start = None, 0
    if pose_files:
        poses = np.stack([read_matrix(p) for p in pose_files])
        poses[~np.isfinite(poses).all((1, 2))] = np.nan  # -inf rows: the pose is unknown
        known = np.isfinite(poses).all((1, 2))
        start = np.argmax(known) if known.any() else len(poses)  # the map's origin needs one
    stop = len(colour) if not args.frames else min(len(colour), start + args.frames)
    if start >= stop:
        raise BadInput(f"{root}/pose: no frame has a finite pose")
    try:
        (hc, wc), (hd, wd) = (iio.improps(p).shape[:2] for p in (colour[0], depth[0]))
    except Exception as e:  # imageio raises many kinds; name the files
        raise BadInput(f"{colour[0]} / {depth[0]}: unreadable ({e})") from None
    camera, intr = dict(CAMERA, H=hd, W=wd), f"{root}/intrinsic/intrinsic_color.txt"
    if os.path.exists(intr):  # colour intrinsics at the depth's size (pixel centres preserved)
        K, sx, sy = read_matrix(intr), wd / wc, hd / hc
        camera.update(fx=K[0, 0] * sx, fy=K[1, 1] * sy, cx=(K[0, 2] + 0.5) * sx - 0.5,
                      cy=(K[1, 2] + 0.5) * sy - 0.5)
    own = os.path.join(src, "scene.json")
    try:
        bound = json.load(open(own)).get("bound") if os.path.exists(own) else None
    except ValueError as e:
        raise BadInput(f"{own}: not valid JSON ({e})") from None
    bound = np.reshape(args.bound, (3, 2)).tolist() if args.bound else bound
    new_scene_folder(args.dst)
    for n, i in enumerate(range(start, stop)):
        try:
            image = Image.fromarray(iio.imread(colour[i])[..., :3])
        except Exception as e:
            raise BadInput(f"{colour[i]}: unreadable ({e})") from None
        small = np.asarray(image.resize((wd, hd), Image.BILINEAR)) if (hc, wc) != (hd, wd) else None
        write_frame(args.dst, n, colour[i], depth[i], small)
    name = os.path.basename(os.path.normpath(src))
    write_scene(args.dst, dict(camera, depth_scale=DEPTH_SCALE), scene_config(name),
                ids[start:stop], None if poses is None else poses[start:stop], bound)


if __name__ == "__main__":
    sys.exit(run_main(convert, sys.argv[1:]))
