# SPDX-License-Identifier: MIT
"""The scene layout dfslam.py reads, written by the dataset converters (prepare_tum.py,
prepare_scannet.py) so that each dataset's quirks are dealt with once, here in data/:

    DST/results/frame000000.png   colour, 8-bit RGB (.png, or .jpg copied as it came)
    DST/results/depth000000.png   depth, uint16, metres x depth_scale, 0 = no measurement
    DST/traj.txt                  ground truth: one camera-to-world 4x4 a line (16 numbers, OpenCV
                                  axes); a line of nan = pose unknown for that frame
    DST/timestamps.txt            the source's timestamp of each frame (traj_est.txt keeps them)
    DST/scene.json                camera (H, W, fx, fy, cx, cy, depth_scale), optional bound, and
                                  "config": the dataset's settings for dfslam.Config,
                                  "tools": those of the tools in data/ ({"evaluate": {...}})
"""
import json
import os
import shutil
import sys

import imageio.v3 as iio
import numpy as np


class BadInput(Exception):
    """A converter's bad input: its main prints one line naming it and exits with status 2."""


def run_main(convert, argv):
    """Call convert(argv); on BadInput print 'error: ...' on one line and return 2."""
    try:
        convert(argv)
        return 0
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def new_scene_folder(dst):
    """Make DST/results, refusing a DST that already holds files (stale frames would mix in)."""
    if os.path.isdir(dst) and os.listdir(dst):
        raise BadInput(f"{dst}: exists and is not empty (choose a new folder)")
    os.makedirs(os.path.join(dst, "results"))


def write_frame(dst, k, colour_file, depth_file, colour=None):
    """Frame k: the colour array if given (written as PNG), else the colour file copied as it
    is; the depth file copied as it is (its uint16 units are the scene's depth_scale)."""
    res = os.path.join(dst, "results")
    try:
        if colour is None:
            ext = os.path.splitext(colour_file)[1]
            shutil.copyfile(colour_file, os.path.join(res, f"frame{k:06d}{ext}"))
        else:
            # zlib's fastest level: 4x quicker to write than the default, files 18 % larger
            iio.imwrite(os.path.join(res, f"frame{k:06d}.png"), colour, compress_level=1)
        shutil.copyfile(depth_file, os.path.join(res, f"depth{k:06d}.png"))
    except OSError as e:  # a file the lists name is missing or unreadable
        raise BadInput(f"{e.filename}: {e.strerror}") from None


def progress(k, n, what="converted", out=None):
    """Frame k (0-based) of n done: on a terminal one line rewritten in place, frame by frame;
    into a file or a pipe (a log, CI) a line at each tenth of the work and at the end."""
    out = out or sys.stdout
    if out.isatty():
        end = "\n" if k + 1 == n else ""  # the last one ends the line
        print(f"\r{what} frame {k + 1} of {n}", end=end, flush=True, file=out)
        return
    tenth = 10 * (k + 1) // n > 10 * k // n
    if tenth or k + 1 == n:
        print(f"{what} frame {k + 1} of {n} ({100 * (k + 1) // n} %)", flush=True, file=out)


def write_scene(dst, camera, config, stamps, poses=None, bound=None, tools=None):
    """timestamps.txt, traj.txt (poses (N, 4, 4), NaN where unknown, or None) and scene.json
    (tools: the settings of the tools in data/, {tool: {name: value}})."""
    with open(os.path.join(dst, "timestamps.txt"), "w") as f:
        f.writelines(f"{t}\n" for t in stamps)
    if poses is not None:
        np.savetxt(os.path.join(dst, "traj.txt"), np.asarray(poses).reshape(len(poses), 16))
    meta = {**camera, **({} if bound is None else {"bound": bound}), "config": config}
    if tools:
        meta["tools"] = tools
    with open(os.path.join(dst, "scene.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(f"wrote {len(stamps)} frames to {dst}")
