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
    python data/make_tiny.py --width 1200 --height 680 --frames 20 --ss 1 --paper-settings \
        --out data/room0_synth                     # Replica's frame size, the paper's settings
    python data/make_tiny.py --width 320 --height 240 --frames 60 --photo --objects 13 \
        --speed 1.2 --seed 1 --path 1 --gt-voxel 0.02 --ss 1 --out /tmp/hard1
                                                   # harder: photographs, clutter, own walk

Deterministic: the same arguments give byte-identical files. Uses numpy and scikit-image only.
"""
import argparse
import json
import os

import imageio.v3 as iio
import numpy as np
from skimage import measure

ROOM_MIN = np.array([-1.6, -1.3, 0.0])    # world frame: metres, z up
ROOM_MAX = np.array([1.6, 1.3, 2.4])
BOUND_MARGIN = 0.1                        # the SLAM bound is the room plus this margin
DEPTH_SCALE = 6553.5                      # Replica's uint16 depth scale
MESH_VOXEL = 0.04                         # marching-cubes spacing of mesh_gt.ply (keeps it small)
# Small settings for a 2-core CPU, read by dfslam.py from scene.json's "config" (not tuned to
# this one sequence: the same values are meant for any room make_tiny.py makes).
CPU_CONFIG = {
    "param_budget": 1_000_000, "scene_reso_g": 128, "scene_reso_a": 256,
    "n_strat": 12, "n_surf": 8, "track_pixels": 300, "track_iters": 12, "track_edge": 4,
    "map_pixels": 800, "map_iters": 15, "map_iters_first": 60, "map_window": 8,
    "mesh_voxel": 0.02,
}


# ---- analytic scene ------------------------------------------------------------------------
def make_objects(rng):
    """Four objects on the floor near the far (+x) half of the room, jittered by the seed."""
    j = lambda s: rng.uniform(-s, s)
    return {
        "sphere": dict(c=np.array([0.9 + j(.1), 0.55 + j(.1), 0.32]), r=0.32),
        "box": dict(c=np.array([1.0 + j(.1), -0.6 + j(.1), 0.3]), h=np.array([.25, .3, .3]), r=.03),
        "torus": dict(c=np.array([0.3 + j(.1), 0.0 + j(.1), 0.12]), R=0.28, r=0.12),
        "cylinder": dict(c=np.array([1.25 + j(.05), 0.0 + j(.1), 0.55]), r=0.16, h=0.55),
    }


def part_sdfs(p, obj):
    """Signed distances of each part at points p (N, 3); the room's is positive inside."""
    q = np.abs(p - obj["box"]["c"]) - obj["box"]["h"] + obj["box"]["r"]
    box = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0) - obj["box"]["r"]
    t = p - obj["torus"]["c"]
    torus = np.hypot(np.hypot(t[:, 0], t[:, 1]) - obj["torus"]["R"], t[:, 2]) - obj["torus"]["r"]
    c = p - obj["cylinder"]["c"]
    d = np.stack([np.hypot(c[:, 0], c[:, 1]) - obj["cylinder"]["r"],
                  np.abs(c[:, 2]) - obj["cylinder"]["h"]], -1)
    cyl = np.minimum(d.max(-1), 0) + np.linalg.norm(np.maximum(d, 0), axis=-1)
    sphere = np.linalg.norm(p - obj["sphere"]["c"], axis=-1) - obj["sphere"]["r"]
    room = np.minimum(p - ROOM_MIN, ROOM_MAX - p).min(-1)
    extra = [np.linalg.norm(p - c, axis=-1) - r if kind == "sphere" else
             np.linalg.norm(np.maximum(np.abs(p - c) - r, 0), axis=-1)
             + np.minimum((np.abs(p - c) - r).max(-1), 0) for kind, c, r in obj.get("extra", [])]
    return np.stack([room, sphere, box, torus, cyl, *extra], -1)  # (N, 5 + extra objects)


def extra_objects(rng, n):
    """n small spheres and cubes (3-9 cm half-size) on the floor, away from the walls."""
    objects = []
    for k in range(n):
        r = rng.uniform(0.03, 0.09)
        c = np.array([rng.uniform(-1.3, 1.4), rng.uniform(-1.0, 1.0), r])
        objects.append(("sphere" if k % 2 else "cube", c, r))
    return objects


PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry",
          "hubble_deep_field", "colorwheel", "retina")  # scikit-image's bundled photographs


def photo_albedo(p, part, n, photos, tile=0.8):
    """Each part textured with a photograph, projected along the normal's main axis, one image
    every `tile` metres (wrapped, bilinear)."""
    from scipy.ndimage import map_coordinates
    axis = np.abs(n).argmax(-1)
    uv = np.stack([np.where(axis == 0, p[:, 1], p[:, 0]),
                   np.where(axis == 2, p[:, 1], p[:, 2])], -1)  # the two other coordinates
    col = np.zeros_like(p)
    for k in np.unique(part):
        img, m = photos[k % len(photos)], part == k
        rows, cols = (uv[m, 1] / tile % 1) * img.shape[0], (uv[m, 0] / tile % 1) * img.shape[1]
        col[m] = np.stack([map_coordinates(img[..., c], [rows, cols], order=1, mode="grid-wrap")
                           for c in range(3)], -1)
    return col


def scene_sdf(p, obj):
    return part_sdfs(p, obj).min(-1)


def value_noise(p, table, freq):
    """Smooth 3-D value noise in [0, 1]: a periodic random lattice, smoothstep-interpolated."""
    g = table.shape[0]
    x = p * freq
    i = np.floor(x).astype(int)
    f = x - i
    f = f * f * (3 - 2 * f)
    out = 0.0
    for corner in np.ndindex(2, 2, 2):
        o = np.array(corner)
        w = np.prod(np.where(o, f, 1 - f), axis=-1)
        idx = (i + o) % g
        out = out + w * table[idx[:, 0], idx[:, 1], idx[:, 2]]
    return out


def albedo(p, part, n, tables, obj=None):
    """Procedural colour (N, 3) in [0, 1] of surface points p, by part and surface normal n."""
    fbm = lambda q, f: (value_noise(q, tables[0], f) + 0.5 * value_noise(q, tables[1], 2 * f)) / 1.5
    nz = fbm(p, 2.5)[:, None]
    col = np.zeros_like(p)
    pal = lambda a, b, t: a + (b - a) * t
    wall = (part == 0) & (np.abs(n[:, 2]) < 0.5)
    floor = (part == 0) & (n[:, 2] >= 0.5)
    ceil = (part == 0) & (n[:, 2] <= -0.5)
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * (p[:, 2] / 0.35 + 0.8 * nz[:, 0]))[:, None]
    col = np.where(wall[:, None], pal(np.array([.75, .55, .35]), np.array([.25, .45, .7]),
                                      0.6 * nz + 0.4 * stripes), col)
    check = ((np.floor(p[:, 0] / 0.3) + np.floor(p[:, 1] / 0.3)) % 2)[:, None]
    col = np.where(floor[:, None], pal(np.array([.2, .2, .25]), np.array([.85, .8, .7]),
                                       0.7 * check + 0.3 * nz), col)
    col = np.where(ceil[:, None], pal(np.array([.6, .6, .6]), np.array([.95, .9, .8]), nz), col)
    lat = 0.5 + 0.5 * np.sin(2 * np.pi * p[:, 2] / 0.12)[:, None]
    col = np.where((part == 1)[:, None], pal(np.array([.9, .2, .1]), np.array([.95, .85, .2]),
                                             lat), col)
    small = ((np.floor(p / 0.1).sum(-1)) % 2)[:, None]
    col = np.where((part == 2)[:, None], pal(np.array([.1, .5, .2]), np.array([.8, .9, .6]),
                                             0.6 * small + 0.4 * nz), col)
    col = np.where((part == 3)[:, None], pal(np.array([.3, .1, .5]), np.array([.9, .6, .9]),
                                             fbm(p, 6.0)[:, None]), col)
    ang = np.arctan2(p[:, 1], p[:, 0])[:, None]
    col = np.where((part == 4)[:, None], pal(np.array([.1, .3, .6]), np.array([.9, .9, .95]),
                                             0.5 + 0.5 * np.sin(12 * ang + 3 * nz)), col)
    hue = (part[:, None] * 0.618 + np.array([0, 1 / 3, 2 / 3])) % 1  # a colour per small object
    col = np.where((part >= 5)[:, None], (0.5 + 0.45 * np.cos(2 * np.pi * hue)) * (0.6 + 0.4 * nz),
                   col)
    if obj is not None and obj.get("photos"):
        col = photo_albedo(p, part, n, obj["photos"])
    return col


def normals(p, obj, eps=1e-4):
    e = np.eye(3) * eps
    g = np.stack([scene_sdf(p + e[k], obj) - scene_sdf(p - e[k], obj) for k in range(3)], -1)
    return g / np.linalg.norm(g, axis=-1, keepdims=True)


# ---- camera and rendering ------------------------------------------------------------------
def look(yaw, pitch, roll):
    """OpenCV camera-to-world rotation (x right, y down, z forward) in a z-up world."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    c, s = np.cos(roll), np.sin(roll)
    return np.stack([c * r + s * d, -s * r + c * d, f], 1)


def trajectory(n, speed=1.0, path=0):
    """A smooth walk, about 2 cm and 1 degree a frame (times speed), swaying and bobbing. Path 0
    is data/tiny's; any other number draws its own phases and turn rate (a different walk)."""
    i = np.arange(n, dtype=float) * speed
    ph, turn = np.zeros(6), 1.0  # phases of sway, bob, yaw wobble, pitch, roll; turn (deg/frame)
    if path:
        r = np.random.default_rng(1000 + path)
        ph, turn = r.uniform(0, 2 * np.pi, 6), r.uniform(0.9, 1.5) * r.choice([-1, 1])
    pos = np.stack([-0.9 + 0.015 * i, 0.25 * np.sin(i / 14.0 + ph[0]),
                    1.25 + 0.06 * np.sin(i / 9.0 + ph[1])], 1)
    yaw = np.deg2rad(25.0 - turn * i + 4.0 * np.sin(i / 11.0 + ph[2]))
    pitch = np.deg2rad(-18.0 + 5.0 * np.sin(i / 13.0 + ph[3]))
    roll = np.deg2rad(3.0 * np.sin(i / 10.0 + ph[4]))
    poses = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        poses[k, :3, :3] = look(yaw[k], pitch[k], roll[k])
        poses[k, :3, 3] = pos[k]
    return poses


def sphere_trace(o, d, obj, steps=160, t_max=12.0):
    t = np.zeros(len(d))
    live = np.arange(len(d))                                      # rays still marching
    for _ in range(steps):
        s = scene_sdf(o + t[live, None] * d[live], obj)
        t[live] = np.minimum(t[live] + s, t_max)
        live = live[np.abs(s) > 1e-6]
        if len(live) == 0:
            break
    return t


def render(c2w, K, H, W, obj, tables, ss):
    """Colour (H, W, 3) averaged over ss x ss sub-pixel rays, depth (H, W) of the centre ray."""
    fx, fy, cx, cy = K
    o = c2w[:3, 3]

    def cast(du, dv):
        v, u = np.meshgrid(np.arange(H) + dv, np.arange(W) + du, indexing="ij")
        dirs = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
        dw = dirs @ c2w[:3, :3].T
        n = np.linalg.norm(dw, axis=-1, keepdims=True)
        t = sphere_trace(o, dw / n, obj)
        p = o + t[:, None] * dw / n
        return p, t / n[:, 0]                                     # z-depth = t / |d| (d_z = 1)

    p, depth = cast(0.0, 0.0)
    light = np.array([0.4, 0.3, 0.85]) / np.linalg.norm([0.4, 0.3, 0.85])
    colour = 0.0
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    for du in offs:
        for dv in offs:
            q = p if ss == 1 else cast(du, dv)[0]
            part = part_sdfs(q, obj).argmin(-1)
            n = normals(q, obj)
            shade = 0.55 + 0.45 * np.abs(n @ light)
            colour = colour + albedo(q, part, n, tables, obj) * shade[:, None]
    colour = colour / ss ** 2
    return colour.reshape(H, W, 3), depth.reshape(H, W)


# ---- files ---------------------------------------------------------------------------------
def write_ply(path, verts, faces):
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(verts)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    face_rec = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face_rec["n"], face_rec["i"] = 3, faces
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(verts.astype("<f4").tobytes())
        f.write(face_rec.tobytes())


def gt_mesh(obj, bound, voxel=MESH_VOXEL):
    axes = [np.arange(lo, hi + 1e-9, voxel) for lo, hi in bound]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    sdf = scene_sdf(grid.reshape(-1, 3), obj).reshape(grid.shape[:3])
    verts, faces, _, _ = measure.marching_cubes(sdf, level=0.0, spacing=(voxel,) * 3)
    return verts + bound[:, 0], faces  # winding: normals point into free space (SDF > 0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "tiny"))
    ap.add_argument("--seed", type=int, default=0, help="object placement and textures")
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--ss", type=int, default=2, help="colour supersampling per axis")
    ap.add_argument("--photo", action="store_true", help="photographic textures (scikit-image's)")
    ap.add_argument("--objects", type=int, default=0, help="small objects added on the floor")
    ap.add_argument("--speed", type=float, default=1.0, help="scale of the per-frame motion")
    ap.add_argument("--path", type=int, default=0, help="camera walk (0: data/tiny's)")
    ap.add_argument("--gt-voxel", type=float, default=MESH_VOXEL, help="mesh_gt.ply spacing (m)")
    ap.add_argument("--paper-settings", action="store_true",
                    help="no 'config' in scene.json: dfslam.Config's defaults (the paper's) apply")
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    obj = make_objects(rng)
    tables = [rng.random((32, 32, 32)) for _ in range(2)]
    obj["extra"] = extra_objects(rng, a.objects)
    if a.photo:
        from skimage import data
        obj["photos"] = [getattr(data, name)()[..., :3] / 255.0 for name in PHOTOS]
    H, W = a.height, a.width
    fx = fy = 0.75 * W                                             # ~67 degree horizontal view
    K = (fx, fy, (W - 1) / 2, (H - 1) / 2)                         # pixel centres at integers
    bound = np.stack([ROOM_MIN - BOUND_MARGIN, ROOM_MAX + BOUND_MARGIN], 1)
    poses = trajectory(a.frames, a.speed, a.path)
    os.makedirs(os.path.join(a.out, "results"), exist_ok=True)
    for k, c2w in enumerate(poses):
        colour, depth = render(c2w, K, H, W, obj, tables, a.ss)
        iio.imwrite(os.path.join(a.out, "results", f"frame{k:06d}.png"),
                    np.round(np.clip(colour, 0, 1) * 255).astype(np.uint8))
        iio.imwrite(os.path.join(a.out, "results", f"depth{k:06d}.png"),
                    np.round(depth * DEPTH_SCALE).astype(np.uint16))
        print(f"frame {k + 1}/{a.frames}", end="\r", flush=True)
    np.savetxt(os.path.join(a.out, "traj.txt"), poses.reshape(len(poses), 16))
    scene = {"H": H, "W": W, "fx": K[0], "fy": K[1], "cx": K[2], "cy": K[3],
             "depth_scale": DEPTH_SCALE, "bound": bound.round(4).tolist()}
    if not a.paper_settings:
        scene["config"] = CPU_CONFIG
    with open(os.path.join(a.out, "scene.json"), "w") as f:
        json.dump(scene, f, indent=1)
    write_ply(os.path.join(a.out, "mesh_gt.ply"), *gt_mesh(obj, bound, a.gt_voxel))
    print(f"wrote {a.frames} frames of {W}x{H} to {a.out}")


if __name__ == "__main__":
    main()
