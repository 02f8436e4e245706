# SPDX-License-Identifier: MIT
"""Make the tiny synthetic RGB-D sequence that dfslam.py ships with.

A room (the inside of a box) holding four objects of different shapes, each with a procedural
texture that has real photometric gradients (smooth value noise, stripes, checkers) and fixed
Lambertian shading, so colour is a function of the surface point alone and is the same from
every view. Frames are rendered by sphere tracing the analytic signed distance function from a
pinhole camera moving smoothly (1.6-2.4 cm and 0.9-1.4 degrees a frame for the default 40).

Written in the Replica layout that NICE-SLAM's preprocessing uses:
    results/frame000000.png   colour, 8-bit RGB, lossless
    results/depth000000.png   depth along the optical axis, uint16, metres x 6553.5
    traj.txt                  one camera-to-world 4x4 a line (16 numbers), OpenCV camera axes
plus scene.json (intrinsics, depth scale, bound, small CPU settings for dfslam.Config) and
mesh_gt.ply (marching cubes of the analytic SDF, binary PLY).

    python data/make_tiny.py                       # rebuilds data/tiny exactly
    python data/make_tiny.py --out /tmp/room --seed 3 --width 320 --height 240 --frames 60
    python data/make_tiny.py --width 1200 --height 680 --frames 20 --ss 1 --paper-settings \\
        --out data/room0_synth                     # Replica's frame size, the paper's settings
    python data/make_tiny.py --width 320 --height 240 --frames 60 --photo --objects 13 \\
        --speed 1.2 --seed 1 --path 1 --gt-voxel 0.02 --ss 1 --out /tmp/hard1
                                                   # harder: photographs, clutter, own walk

Deterministic: the same arguments give byte-identical files. Uses numpy, scipy and
scikit-image (its photographs for --photo), imageio for the PNGs, and reconstruct.py's PLY writer.
"""
import argparse
import json
import os
import sys

import imageio.v3 as iio
import numpy as np
from scipy.ndimage import map_coordinates
from skimage import data, measure

HERE = os.path.dirname(os.path.abspath(__file__))
TOP = os.path.dirname(HERE)
sys.path.insert(0, TOP)  # dfslam.py
from reconstruct import write_ply  # noqa: E402  (beside this file)
from scene_layout import progress  # noqa: E402  (beside this file)

ROOM_MIN = np.array([-1.6, -1.3, 0.0])  # world frame: metres, z up
ROOM_MAX = np.array([1.6, 1.3, 2.4])
BOUND_MARGIN = 0.1  # the SLAM bound is the room plus this margin
DEPTH_SCALE = 6553.5  # Replica's uint16 depth scale
MESH_VOXEL = 0.04  # marching-cubes spacing of mesh_gt.ply (keeps it small)

# Small settings for a 2-core CPU, read by dfslam.py from scene.json's "config" (not tuned to
# this one sequence: the same values are meant for any room make_tiny.py makes).
CPU_CONFIG = {
    "param_budget": 1_000_000,
    "scene_reso_g": 128,
    "scene_reso_a": 256,
    "n_strat": 12,
    "n_surf": 8,
    "track_pixels": 300,
    "track_iters": 12,
    "track_edge": 4,
    "map_pixels": 800,
    "map_iters": 15,
    "map_iters_first": 60,
    "map_window": 8,
}
# The settings of the tools in data/: Table 1's depth L1 from 100 views of 100 x 100 pixels at
# focal 60 (the authors' field of view at a hundredth of their pixels).
CPU_TOOLS = {"evaluate": {"mesh_voxel": 0.02, "depth_views": 100, "depth_view_size": 100,
                          "depth_view_focal": 60.0}}

PHOTOS = (  # scikit-image's bundled photographs
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "immunohistochemistry",
    "hubble_deep_field",
    "colorwheel",
    "retina",
)


# ---- analytic scene ------------------------------------------------------------------------
def make_objects(rng):
    """Four objects on the floor near the far (+x) half of the room, jittered by the seed."""
    def jitter(s):
        return rng.uniform(-s, s)

    sphere = np.array([0.9 + jitter(.1), 0.55 + jitter(.1), 0.32])
    box = np.array([1.0 + jitter(.1), -0.6 + jitter(.1), 0.3])
    torus = np.array([0.3 + jitter(.1), 0.0 + jitter(.1), 0.12])
    cylinder = np.array([1.25 + jitter(.05), 0.0 + jitter(.1), 0.55])
    box_half = np.array([.25, .3, .3])
    return {
        "sphere": dict(c=sphere, r=0.32),
        "box": dict(c=box, h=box_half, r=.03),
        "torus": dict(c=torus, R=0.28, r=0.12),
        "cylinder": dict(c=cylinder, r=0.16, h=0.55),
    }


def extra_objects(rng, n):
    """n small spheres and cubes (3-9 cm half-size) on the floor, away from the walls."""
    objects = []
    for k in range(n):
        r = rng.uniform(0.03, 0.09)
        x = rng.uniform(-1.3, 1.4)
        y = rng.uniform(-1.0, 1.0)
        c = np.array([x, y, r])
        kind = "sphere" if k % 2 else "cube"
        objects.append((kind, c, r))
    return objects


def length_outside(q):
    """|max(q, 0)| over the last axis: how far outside along the axes that are."""
    return np.linalg.norm(np.maximum(q, 0), axis=-1)


def box_sdf(p, c, h, r):
    """A box of half-size h with edges rounded by r, centred at c."""
    q = np.abs(p - c) - h + r
    outside = length_outside(q)
    return outside + np.minimum(q.max(-1), 0) - r


def cube_sdf(p, c, r):
    """A cube of half-size r centred at c."""
    q = np.abs(p - c) - r
    outside = length_outside(q)
    return outside + np.minimum(q.max(-1), 0)


def torus_sdf(p, c, R, r):
    """A torus about the z axis through c: tube radius r at distance R."""
    t = p - c
    ring = np.hypot(t[:, 0], t[:, 1]) - R
    return np.hypot(ring, t[:, 2]) - r


def cylinder_sdf(p, c, r, h):
    """An upright cylinder of radius r and half-height h centred at c."""
    q = p - c
    radial = np.hypot(q[:, 0], q[:, 1]) - r
    axial = np.abs(q[:, 2]) - h
    d = np.stack([radial, axial], -1)
    outside = length_outside(d)
    return np.minimum(d.max(-1), 0) + outside


def sphere_sdf(p, c, r):
    return np.linalg.norm(p - c, axis=-1) - r


def part_sdfs(p, obj):
    """Signed distances of each part at points p (N, 3); the room's is positive inside."""
    room = np.minimum(p - ROOM_MIN, ROOM_MAX - p).min(-1)
    sphere = obj["sphere"]
    box = obj["box"]
    torus = obj["torus"]
    cylinder = obj["cylinder"]

    parts = [
        room,
        sphere_sdf(p, sphere["c"], sphere["r"]),
        box_sdf(p, box["c"], box["h"], box["r"]),
        torus_sdf(p, torus["c"], torus["R"], torus["r"]),
        cylinder_sdf(p, cylinder["c"], cylinder["r"], cylinder["h"]),
    ]

    for kind, c, r in obj.get("extra", []):
        if kind == "sphere":
            parts.append(sphere_sdf(p, c, r))
        else:
            parts.append(cube_sdf(p, c, r))
    return np.stack(parts, -1)  # (N, 5 + extra objects)


def scene_sdf(p, obj):
    return part_sdfs(p, obj).min(-1)


def normals(p, obj, eps=1e-4):
    """Unit normals (N, 3) of the scene's surface at p, by central differences."""
    e = np.eye(3) * eps
    diffs = []
    for k in range(3):
        ahead = scene_sdf(p + e[k], obj)
        behind = scene_sdf(p - e[k], obj)
        diffs.append(ahead - behind)
    g = np.stack(diffs, -1)
    return g / np.linalg.norm(g, axis=-1, keepdims=True)


# ---- textures ------------------------------------------------------------------------------
def value_noise(p, table, freq):
    """Smooth 3-D value noise in [0, 1]: a periodic random lattice, smoothstep-interpolated."""
    g = table.shape[0]
    x = p * freq
    i = np.floor(x).astype(int)
    f = x - i
    f = f * f * (3 - 2 * f)  # smoothstep

    out = 0.0
    for corner in np.ndindex(2, 2, 2):
        o = np.array(corner)
        weights = np.where(o, f, 1 - f)  # (N, 3) per axis
        w = np.prod(weights, axis=-1)
        idx = (i + o) % g
        values = table[idx[:, 0], idx[:, 1], idx[:, 2]]
        out = out + w * values
    return out


def fbm(p, tables, freq):
    """Two octaves of value noise, in [0, 1]."""
    coarse = value_noise(p, tables[0], freq)
    fine = value_noise(p, tables[1], 2 * freq)
    return (coarse + 0.5 * fine) / 1.5


# Each texture runs between two colours (RGB in [0, 1]).
PALETTE = {
    "wall": ((.75, .55, .35), (.25, .45, .7)),
    "floor": ((.2, .2, .25), (.85, .8, .7)),
    "ceiling": ((.6, .6, .6), (.95, .9, .8)),
    "sphere": ((.9, .2, .1), (.95, .85, .2)),
    "box": ((.1, .5, .2), (.8, .9, .6)),
    "torus": ((.3, .1, .5), (.9, .6, .9)),
    "cylinder": ((.1, .3, .6), (.9, .9, .95)),
}


def mix(texture, t):
    """The colour a + (b - a) t between the texture's two colours a, b at t (N, 1) -> (N, 3)."""
    a = np.array(PALETTE[texture][0])
    b = np.array(PALETTE[texture][1])
    return a + (b - a) * t


def paint(col, mask, colour):
    """col (N, 3) with colour (N, 3) where mask (N,)."""
    return np.where(mask[:, None], colour, col)


def albedo(p, part, n, tables, obj=None):
    """Procedural colour (N, 3) in [0, 1] of surface points p, by part and surface normal n."""
    nz = fbm(p, tables, 2.5)[:, None]
    col = np.zeros_like(p)

    # The room: striped walls, a checkered floor, a mottled ceiling.
    room = part == 0
    up = n[:, 2]  # the normal's z: +1 on the floor, -1 on the ceiling
    wall = room & (np.abs(up) < 0.5)
    floor = room & (up >= 0.5)
    ceil = room & (up <= -0.5)
    phase = p[:, 2] / 0.35 + 0.8 * nz[:, 0]
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * phase)[:, None]
    t = 0.6 * nz + 0.4 * stripes
    col = paint(col, wall, mix("wall", t))
    tile_x = np.floor(p[:, 0] / 0.3)
    tile_y = np.floor(p[:, 1] / 0.3)
    tiles = tile_x + tile_y
    check = (tiles % 2)[:, None]
    t = 0.7 * check + 0.3 * nz
    col = paint(col, floor, mix("floor", t))
    col = paint(col, ceil, mix("ceiling", nz))

    # The four objects: latitude bands, small checks, noise, angular stripes.
    bands = 2 * np.pi * p[:, 2] / 0.12
    lat = 0.5 + 0.5 * np.sin(bands)[:, None]
    col = paint(col, part == 1, mix("sphere", lat))
    cells = np.floor(p / 0.1).sum(-1)
    small = (cells % 2)[:, None]
    t = 0.6 * small + 0.4 * nz
    col = paint(col, part == 2, mix("box", t))
    fine = fbm(p, tables, 6.0)[:, None]
    col = paint(col, part == 3, mix("torus", fine))
    ang = np.arctan2(p[:, 1], p[:, 0])[:, None]
    rays = 0.5 + 0.5 * np.sin(12 * ang + 3 * nz)
    col = paint(col, part == 4, mix("cylinder", rays))

    # The small objects: a colour each, mottled.
    thirds = np.array([0, 1 / 3, 2 / 3])
    hue = (part[:, None] * 0.618 + thirds) % 1
    base = 0.5 + 0.45 * np.cos(2 * np.pi * hue)
    small_colour = base * (0.6 + 0.4 * nz)
    col = paint(col, part >= 5, small_colour)

    if obj is not None and obj.get("photos"):
        col = photo_albedo(p, part, n, obj["photos"])
    return col


def photo_albedo(p, part, n, photos, tile=0.8):
    """Each part textured with a photograph, projected along the normal's main axis, one image
    every `tile` metres (wrapped, bilinear)."""
    axis = np.abs(n).argmax(-1)
    x, y, z = p.T
    u = np.where(axis == 0, y, x)  # the two other coordinates
    v = np.where(axis == 2, y, z)

    col = np.zeros_like(p)
    for k in np.unique(part):
        img = photos[k % len(photos)]
        m = part == k
        rows = (v[m] / tile % 1) * img.shape[0]
        cols = (u[m] / tile % 1) * img.shape[1]
        channels = []
        for c in range(3):
            plane = img[..., c]
            sampled = map_coordinates(plane, [rows, cols], order=1, mode="grid-wrap")
            channels.append(sampled)
        col[m] = np.stack(channels, -1)
    return col


# ---- camera and rendering ------------------------------------------------------------------
def look(yaw, pitch, roll):
    """OpenCV camera-to-world rotation (x right, y down, z forward) in a z-up world."""
    f = np.array([
        np.cos(pitch) * np.cos(yaw),
        np.cos(pitch) * np.sin(yaw),
        np.sin(pitch),
    ])  # forward
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)

    c = np.cos(roll)  # roll about the forward axis
    s = np.sin(roll)
    right = c * r + s * d
    down = -s * r + c * d
    return np.stack([right, down, f], 1)


def trajectory(n, speed=1.0, path=0):
    """A smooth walk, about 2 cm and 1 degree a frame (times speed), swaying and bobbing. Path 0
    is data/tiny's; any other number draws its own phases and turn rate (a different walk)."""
    i = np.arange(n, dtype=float) * speed
    ph = np.zeros(6)  # phases of the sway, bob, yaw wobble, pitch and roll
    turn = 1.0  # degrees a frame
    if path:
        r = np.random.default_rng(1000 + path)
        ph = r.uniform(0, 2 * np.pi, 6)
        rate = r.uniform(0.9, 1.5)
        turn = rate * r.choice([-1, 1])  # either way round

    x = -0.9 + 0.015 * i
    y = 0.25 * np.sin(i / 14.0 + ph[0])
    z = 1.25 + 0.06 * np.sin(i / 9.0 + ph[1])
    centres = np.stack([x, y, z], 1)  # (n, 3)
    wobble = 4.0 * np.sin(i / 11.0 + ph[2])
    yaw = np.deg2rad(25.0 - turn * i + wobble)
    nod = 5.0 * np.sin(i / 13.0 + ph[3])
    pitch = np.deg2rad(-18.0 + nod)
    roll = np.deg2rad(3.0 * np.sin(i / 10.0 + ph[4]))

    poses = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        R = look(yaw[k], pitch[k], roll[k])
        poses[k, :3, :3] = R
        poses[k, :3, 3] = centres[k]
    return poses


def sphere_trace(o, d, obj, steps=160, t_max=12.0):
    """Distance along each unit ray d (N, 3) from o to the first surface (at most t_max)."""
    t = np.zeros(len(d))
    live = np.arange(len(d))  # rays still marching
    for _ in range(steps):
        s = scene_sdf(o + t[live, None] * d[live], obj)
        t[live] = np.minimum(t[live] + s, t_max)
        live = live[np.abs(s) > 1e-6]
        if len(live) == 0:
            break
    return t


def cast(c2w, K, H, W, obj, du, dv):
    """Surface points (H W, 3) and z-depths (H W,) of the rays through pixels offset by du, dv."""
    fx, fy, cx, cy = K
    o = c2w[:3, 3]
    rows = np.arange(H) + dv
    cols = np.arange(W) + du
    v, u = np.meshgrid(rows, cols, indexing="ij")

    x = (u - cx) / fx
    y = (v - cy) / fy
    dirs = np.stack([x, y, np.ones_like(u)], -1)
    dirs = dirs.reshape(-1, 3)  # (H W, 3)
    dw = dirs @ c2w[:3, :3].T  # world directions, |d_z| = 1 in the camera

    norm = np.linalg.norm(dw, axis=-1, keepdims=True)
    t = sphere_trace(o, dw / norm, obj)
    p = o + t[:, None] * dw / norm
    return p, t / norm[:, 0]  # z-depth = t / |d| (d_z = 1)


def render(c2w, K, H, W, obj, tables, ss):
    """Colour (H, W, 3) averaged over ss x ss sub-pixel rays, depth (H, W) of the centre ray."""
    p, depth = cast(c2w, K, H, W, obj, 0.0, 0.0)
    light = np.array([0.4, 0.3, 0.85])
    light = light / np.linalg.norm([0.4, 0.3, 0.85])

    colour = 0.0
    offsets = (np.arange(ss) + 0.5) / ss - 0.5
    for du in offsets:
        for dv in offsets:
            q = p
            if ss > 1:
                q, _ = cast(c2w, K, H, W, obj, du, dv)
            part = part_sdfs(q, obj).argmin(-1)
            n = normals(q, obj)
            shade = 0.55 + 0.45 * np.abs(n @ light)
            lit = albedo(q, part, n, tables, obj) * shade[:, None]
            colour = colour + lit
    colour = colour / ss ** 2
    return colour.reshape(H, W, 3), depth.reshape(H, W)


# ---- files ---------------------------------------------------------------------------------
def gt_mesh(obj, bound, voxel=MESH_VOXEL):
    """Marching cubes of the analytic SDF inside bound -> verts (V, 3), faces (F, 3)."""
    axes = [np.arange(lo, hi + 1e-9, voxel) for lo, hi in bound]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    sdf = scene_sdf(grid.reshape(-1, 3), obj)
    sdf = sdf.reshape(grid.shape[:3])  # (X, Y, Z)
    spacing = (voxel,) * 3
    verts, faces, _, _ = measure.marching_cubes(sdf, level=0.0, spacing=spacing)
    return verts + bound[:, 0], faces  # winding: normals point into free space (SDF > 0)


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=os.path.join(HERE, "tiny"))
    ap.add_argument("--seed", type=int, default=0,
                    help="object placement and textures")
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--ss", type=int, default=2,
                    help="colour supersampling per axis")

    # rooms harder than data/tiny
    ap.add_argument("--photo", action="store_true",
                    help="photographic textures (scikit-image's)")
    ap.add_argument("--objects", type=int, default=0,
                    help="small objects added on the floor")
    ap.add_argument("--speed", type=float, default=1.0,
                    help="scale of the per-frame motion")
    ap.add_argument("--path", type=int, default=0,
                    help="camera walk (0: data/tiny's)")
    ap.add_argument("--gt-voxel", type=float, default=MESH_VOXEL,
                    help="mesh_gt.ply spacing (m)")
    ap.add_argument("--paper-settings", action="store_true",
                    help="no 'config' in scene.json: dfslam.Config's defaults (the paper's) apply")
    return ap.parse_args(argv)


def make_room(a):
    """The objects (with their extras and photographs) and noise tables of seed a.seed."""
    rng = np.random.default_rng(a.seed)
    obj = make_objects(rng)
    tables = []
    for _ in range(2):
        tables.append(rng.random((32, 32, 32)))
    obj["extra"] = extra_objects(rng, a.objects)
    if a.photo:
        photos = [getattr(data, name)() for name in PHOTOS]
        obj["photos"] = [photo[..., :3] / 255.0 for photo in photos]
    return obj, tables


def write_frames(out, poses, K, H, W, obj, tables, ss):
    """results/frameNNNNNN.png and depthNNNNNN.png of each pose."""
    results = os.path.join(out, "results")
    os.makedirs(results, exist_ok=True)
    for k, c2w in enumerate(poses):
        colour, depth = render(c2w, K, H, W, obj, tables, ss)
        colour = np.clip(colour, 0, 1)
        colour8 = np.round(colour * 255).astype(np.uint8)
        depth16 = np.round(depth * DEPTH_SCALE).astype(np.uint16)
        iio.imwrite(os.path.join(results, f"frame{k:06d}.png"), colour8)
        iio.imwrite(os.path.join(results, f"depth{k:06d}.png"), depth16)
        progress(k, len(poses), "rendered")


def main(argv=None):
    a = parse_args(argv)
    obj, tables = make_room(a)
    H = a.height
    W = a.width
    fx = fy = 0.75 * W  # ~67 degree horizontal view
    cx = (W - 1) / 2  # pixel centres at integers
    cy = (H - 1) / 2
    K = (fx, fy, cx, cy)
    bound = np.stack([ROOM_MIN - BOUND_MARGIN, ROOM_MAX + BOUND_MARGIN], 1)
    poses = trajectory(a.frames, a.speed, a.path)

    write_frames(a.out, poses, K, H, W, obj, tables, a.ss)
    flat = poses.reshape(len(poses), 16)
    np.savetxt(os.path.join(a.out, "traj.txt"), flat)
    scene = {
        "H": H,
        "W": W,
        "fx": K[0],
        "fy": K[1],
        "cx": K[2],
        "cy": K[3],
        "depth_scale": DEPTH_SCALE,
        "bound": bound.round(4).tolist(),
    }
    if not a.paper_settings:
        scene["config"] = CPU_CONFIG
        scene["tools"] = CPU_TOOLS
    with open(os.path.join(a.out, "scene.json"), "w") as f:
        json.dump(scene, f, indent=1)
    verts, faces = gt_mesh(obj, bound, a.gt_voxel)
    write_ply(os.path.join(a.out, "mesh_gt.ply"), verts, faces)
    print(f"wrote {a.frames} frames of {W}x{H} to {a.out}")


if __name__ == "__main__":
    main()
