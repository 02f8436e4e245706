# SPDX-License-Identifier: MIT
"""The reconstruction of a finished dfslam run: its mesh, and its held-out input views re-rendered.

    python dfslam.py --scene data/tiny
    python data/reconstruct.py out/tiny      # or data/evaluate.py, which runs this and more

It reads the run's folder through dfslam.py's own functions (metrics.json names the scene,
config.json holds the run's Config, map.pt the map and the poses) and writes, by its settings
(EvalConfig: scene.json's "tools" -> "evaluate", then the flags):
- mesh.ply: marching cubes of the SDF s at mesh_voxel inside the bound, coloured by the colour
  decoder, without the faces that no input view saw at its estimated pose (the authors' culling,
  `cull_mesh` in their src/tools/cull_mesh.py);
- depth_l1_cm and psnr_db into metrics.json: every eval_every-th held-out input view (a frame
  the run did not map, held_out_views) re-rendered at its estimated pose through Eq. (2)-(6),
  compared on eval_pixels of its pixels with depth (ours: the paper's Table 1 depth L1 renders
  both meshes instead, which data/evaluate.py scores as mesh_depth_l1_cm).
Bad input (no run there, a run without its map) exits 2 with one line naming the file.
Needs dfslam.py (one folder up) and scikit-image.
"""
import argparse
import dataclasses
import json
import math
import os
import sys
from typing import NamedTuple

import numpy as np
import torch
from skimage import measure

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import dfslam  # noqa: E402  (dfslam.py sits one folder up)
from scene_layout import progress  # noqa: E402  (beside this file)

need = dfslam.need


# %% [markdown]
# ## The evaluation's settings, and a run's folder
#
# What `dfslam.py` wrote: `metrics.json` names the scene, `config.json` holds the run's `Config`,
# `map.pt` the map and the poses. The scene is read again with the run's settings, so the
# frames are the run's own (crop, downscale, stride). The evaluation's own settings are
# `EvalConfig`'s: a scene sets them in its `scene.json` ("tools": {"evaluate": {...}}), a user
# by a flag of `data/evaluate.py`.


# %%
@dataclasses.dataclass(frozen=True)
class EvalConfig:
    # -- reconstruction and evaluation (the authors' meshing; the field's protocol)
    mesh_voxel: float = 0.01  # authors (Replica): marching-cubes grid spacing (m)
    mesh_samples: int = 200_000  # NICE-SLAM's samples a mesh for acc / comp (authors' 450,000)
    comp_threshold: float = 0.05  # NICE-SLAM's: completion ratio counts gt within 5 cm
    eval_every: int = 4  # ours: re-render every k-th held-out input view (depth L1, PSNR)
    eval_pixels: int = 8192  # ours: a view is scored on this many of its pixels with depth (0: all)
    n_pictures: int = 3  # input | rendered | error pictures written
    picture_dpi: int = 100  # pixels per inch of each picture and figure (PNG)
    render_chunk: int = 8192  # rays per batch when rendering whole images
    # -- depth L1 as the paper's Table 1 (the authors' eval_recon.py: 1000 views, 500 x 500, f 300)
    depth_views: int = 1000  # paper: synthetic views of both meshes kept and scored
    depth_view_size: int = 500  # authors: a view's width and height (px)
    depth_view_focal: float = 300.0  # authors: a view's focal length (px)
    depth_view_tries: int = 50  # ours: views drawn per view kept, before giving up


def read_json(path):
    """A JSON file the run wrote, its errors naming it."""
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise dfslam.InputError(f"{path}: not there or not JSON ({e})") from None


def quiet(message):
    """A log that says nothing: the run already said it."""


class RunScene(NamedTuple):
    """A finished run's metrics (dict), Config, prepared Scene, frame indices (N,), and the
    evaluation's settings (EvalConfig)."""
    metrics: dict
    cfg: dfslam.Config
    scene: dfslam.Scene
    ids: list
    ev: EvalConfig = EvalConfig()
    tools: dict = None  # config.json's: the settings of the tools the run used


def open_scene(run_dir, flags=None):
    """The run in run_dir: its metrics.json and config.json, its scene read again with that
    Config, and the evaluation's settings (the scene's, then flags, a dict) -> RunScene."""
    need(os.path.isdir(run_dir), f"{run_dir}: no such folder (run dfslam.py first)")
    metrics = read_json(os.path.join(run_dir, "metrics.json"))
    need("scene" in metrics, f"{run_dir}/metrics.json: names no scene (re-run dfslam.py)")
    config = read_json(os.path.join(run_dir, "config.json"))
    tools = config.pop("tools", {})  # the settings of the tools the run used, not Config's
    cfg = dfslam.as_config(config, f"{run_dir}/config.json")
    scene = dfslam.load_scene(metrics["scene"])
    scene = dfslam.prepare_scene(scene, cfg, log=quiet)

    values = {**(scene.tools or {}).get("evaluate", {}), **(flags or {})}
    ev = dfslam.as_settings(EvalConfig, values, f"{scene.name}: the evaluation's settings")
    return RunScene(metrics, cfg, scene, dfslam.frame_ids(cfg, scene), ev, tools)


def load_map(path, device=None):
    """Rebuild (model, cfg, poses (N, 4, 4)) from a run's map.pt, ready to render: on device
    (None: the run's own, cfg.device), with the lookup a run there uses (scene_model)."""
    saved = torch.load(path, map_location="cpu", weights_only=True)

    cfg = dfslam.as_config(json.loads(saved["config"]), f"{path}: its config")
    device = dfslam.pick_device(device or cfg.device)
    model = dfslam.scene_model(cfg, saved["state"]["geo.bound"], device)
    model.load_state_dict(saved["state"])
    return model, cfg, saved["poses"].numpy()


def open_map(run_dir, device=None):
    """The run's map.pt -> (model, poses (N, 4, 4)), on device (None: the run's own)."""
    path = os.path.join(run_dir, "map.pt")
    need(os.path.exists(path), f"{path}: not there (the run did not finish its loop)")
    model, _, est = load_map(path, device)
    return model, est


# %% [markdown]
# ## The mesh: marching cubes, culling, PLY
#
# Marching cubes of $s$ at `mesh_voxel`, coloured by the colour decoder, with the faces no input
# frame saw removed (the authors' culling, `cull_mesh`). PLY is written and read here without a
# mesh library.


# %%
def extract_mesh(model, bound, voxel, chunk):
    """Marching cubes of the SDF at `voxel` spacing inside bound (3, 2), one x-slice at a time ->
    verts (V, 3), faces (F, 3), vertex colours (V, 3) uint8 decoded from f_a(v)."""
    dev = next(model.parameters()).device
    axes = []
    for lo, hi in bound:
        axes.append(torch.arange(lo, hi + 1e-9, voxel, dtype=torch.float32))
    yz = torch.cartesian_prod(axes[1], axes[2])  # (Y Z, 2)
    with torch.no_grad():
        slices = []
        for x in axes[0]:
            xs = x.expand(len(yz), 1)
            points = torch.cat([xs, yz], 1).to(dev)  # (Y Z, 3)
            sdf_x = model.sdf(points).cpu().numpy()
            slices.append(sdf_x.reshape(len(axes[1]), -1))  # (Y, Z)
        sdf = np.stack(slices)  # (X, Y, Z)
        if not sdf.min() < 0 < sdf.max():  # no surface inside the bound
            verts = np.zeros((0, 3))
            faces = np.zeros((0, 3), np.int64)
            colours = np.zeros((0, 3), np.uint8)
            return verts, faces, colours

        spacing = (voxel,) * 3
        verts, faces = measure.marching_cubes(sdf, 0.0, spacing=spacing)[:2]  # outward
        verts += [a[0].item() for a in axes]
        rgb = []
        for p in torch.from_numpy(verts).float().split(chunk):
            f_a = model.app(p.to(dev))
            rgb.append(model.color_decoder(f_a).cpu())
        rgb = torch.cat(rgb)  # (V, 3)
    colours = (rgb.numpy() * 255).round().astype(np.uint8)
    return verts, faces, colours


def cull_unseen(verts, faces, views, K, tr):
    """Faces with a vertex some view (c2w (4, 4), depth (H, W)) saw in front, inside the image and
    at most tr behind the depth (authors' culling) -> kept vertex ids, faces re-indexed."""
    seen = seen_vertices(verts, views, K, tr)
    kept = faces[seen[faces].any(1)]  # (F', 3) a vertex seen
    used, remap = np.unique(kept, return_inverse=True)
    return used, remap.reshape(-1, 3)


def seen_vertices(verts, views, K, tr):
    """Which vertices (V,) some view (c2w (4, 4), depth (H, W)) saw: in front, inside the image
    and at most tr behind the depth measured there."""
    fx, fy, cx, cy = K
    seen = np.zeros(len(verts), bool)  # (V,) seen by any view yet

    for c2w, depth in views:
        H, W = depth.shape
        p = (verts - c2w[:3, 3]) @ c2w[:3, :3]  # camera coordinates (V, 3)
        z = np.maximum(p[:, 2], 1e-6)
        u = np.round(fx * p[:, 0] / z + cx)
        v = np.round(fy * p[:, 1] / z + cy)
        in_front = p[:, 2] > 0
        inside_u = (u >= 0) & (u < W)
        inside_v = (v >= 0) & (v < H)
        ok = in_front & inside_u & inside_v
        rows = v.clip(0, H - 1).astype(int)
        cols = u.clip(0, W - 1).astype(int)
        d = np.where(ok, depth[rows, cols], 0)  # (V,) the depth measured there
        seen |= ok & (d > 0) & (d + tr >= p[:, 2])
    return seen


# %%
def write_ply(path, verts, faces, colours=None):
    """Binary little-endian PLY: float x y z, uchar red green blue (if colours), triangles."""
    names = ["x", "y", "z"]
    fields = [("xyz", "<f4", 3)]
    if colours is not None:
        names += ["red", "green", "blue"]
        fields += [("rgb", "u1", 3)]
    v = np.zeros(len(verts), fields)
    v["xyz"] = verts
    if colours is not None:
        v["rgb"] = colours
    face_fields = [("n", "u1"), ("idx", "<i4", 3)]
    f = np.zeros(len(faces), face_fields)
    f["n"] = 3
    f["idx"] = faces

    props = "".join(f"property {'float' if k < 3 else 'uchar'} {name}\n"
                    for k, name in enumerate(names))
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n{props}"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as out:
        out.write(header.encode())
        out.write(v.tobytes() + f.tobytes())


PLY_TYPES = dict(  # PLY's type names; numpy's own (int8, float32, ...) are allowed too
    char="i1",
    uchar="u1",
    short="i2",
    ushort="u2",
    int="i4",
    uint="u4",
    float="f4",
    double="f8",
)


def ply_dtype(name):
    """A PLY property type -> a little-endian numpy type string."""
    if name in PLY_TYPES:
        return "<" + PLY_TYPES[name]
    return "<" + np.dtype(name).str[1:]


def read_ply(path):
    """Vertices (V, 3), triangles (F, 3), colours (V, 3) or None of a binary little-endian PLY
    (a vertex element of scalar properties, then a face element of one list property)."""
    try:
        with open(path, "rb") as fh:
            head, _, body = fh.read().partition(b"end_header\n")
    except OSError as e:
        raise dfslam.InputError(f"{path}: {e.strerror}") from None
    text = head.decode("ascii", "replace")
    words = [line.split() for line in text.splitlines()]
    need(["format", "binary_little_endian", "1.0"] in words,
         f"{path}: not a binary little-endian PLY (MeshLab can convert it)")
    try:
        elements = [w for w in words if w[:1] == ["element"]]
        counts = {w[1]: int(w[2]) for w in elements}
        props = [w[1:] for w in words if w[:1] == ["property"]]
        vertex_type = [(name, ply_dtype(kind)) for kind, name in props[:-1]]
        count_type, index_type = props[-1][1], props[-1][2]  # 'list uchar int vertex_indices'
        count = ("n", ply_dtype(count_type))
        indices = ("i", ply_dtype(index_type), 3)
        face_type = [count, indices]
        v = np.frombuffer(body, vertex_type, counts["vertex"])
        f = np.frombuffer(body, face_type, counts["face"], v.nbytes)["i"]
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise dfslam.InputError(f"{path}: not a triangle mesh this reader knows ({e})") from None

    xyz = [v[c] for c in "xyz"]
    verts = np.stack(xyz, 1).astype(float)
    colours = None
    if "red" in v.dtype.names:
        rgb = [v[c] for c in ("red", "green", "blue")]
        colours = np.stack(rgb, 1)
    return verts, f.astype(np.int64), colours


# %% [markdown]
# ## The input views, re-rendered
#
# Every `eval_every`-th held-out input view (a frame the run did not map, so that no view the map
# was fitted to is scored) is rendered again at its estimated pose, sampled as training samples
# it; depth L1 and PSNR compare it with the input on `eval_pixels` of its pixels with depth, drawn
# at random (all of them where it has fewer). The views a picture shows are rendered whole (every
# pixel with depth). Ours, and another quantity than the paper's depth L1, which the authors'
# eval_recon.py `calc_2d_metric` takes from 1000 random views of the two meshes (data/evaluate.py
# scores that one, `mesh_depth_l1`).


# %%
def render_at(model, cfg, K, c2w, depth, v, u, gen, chunk=EvalConfig.render_chunk):
    """Render the pixels (v, u) (P,) of one view whose measured depth (H, W) they have, chunk
    rays at a time -> colour (P, 3), depth (P,)."""
    rgb = []
    d_hat = []
    with torch.no_grad():
        pixels = torch.arange(len(u), device=depth.device)
        for k in pixels.split(chunk):
            uv = torch.stack([u[k], v[k]], -1)  # (R, 2)
            c2w_k = c2w.expand(len(k), 4, 4)
            rays_o, rays_d = dfslam.pixel_rays(uv.float(), K, c2w_k)
            depth_m = depth[v[k], u[k]]
            rgb_k, d_k, _, _ = dfslam.render_pixels(model, cfg, rays_o, rays_d, depth_m, gen)
            rgb.append(rgb_k)
            d_hat.append(d_k)
    if not rgb:  # no pixel
        return depth.new_zeros(0, 3), depth.new_zeros(0)
    return torch.cat(rgb), torch.cat(d_hat)


def render_image(model, cfg, K, c2w, depth, gen, chunk=EvalConfig.render_chunk):
    """Render every pixel with measured depth of one view -> colour (H, W, 3), depth (H, W)."""
    v, u = torch.nonzero(depth > 0, as_tuple=True)
    rgb = depth.new_zeros(*depth.shape, 3)
    d_hat = torch.zeros_like(depth)
    rgb_at, d_at = render_at(model, cfg, K, c2w, depth, v, u, gen, chunk)
    rgb[v, u] = rgb_at
    d_hat[v, u] = d_at
    return rgb, d_hat


def scored_pixels(depth, n, gen):
    """The pixels (v, u) (P,) a view is scored on: n of those with depth (H, W), drawn at random
    without repeats, in raster order; all of them where there are at most n (n = 0: all)."""
    v, u = torch.nonzero(depth > 0, as_tuple=True)
    if 0 < n < len(u):
        keep = torch.randperm(len(u), generator=gen, device=gen.device)[:n]
        keep = keep.sort().values.to(u.device)
        v = v[keep]
        u = u[keep]
    return v, u



# %%
def input_views(scene, ids, poses, log=False):
    """(c2w (4, 4), depth (H, W) numpy) of each frame ids[n] at poses[n], read as needed; a
    progress line into log (False: none)."""
    for k, (i, pose) in enumerate(zip(ids, poses)):
        yield pose, dfslam.read_frame(scene, i)[1].numpy()
        if log is not False:
            progress(k, len(ids), "the mesh culled by", log)


def write_mesh(path, model, cfg, ev, scene, ids, est, log=None):
    """mesh.ply: the SDF's zero level at ev's mesh_voxel, without the faces that no input view
    (at its estimated pose) saw; a progress line into log. -> the number of faces kept."""
    verts, faces, rgb = extract_mesh(model, scene.bound, ev.mesh_voxel, ev.render_chunk)
    views = input_views(scene, ids, est, log)
    used, faces = cull_unseen(verts, faces, views, scene.K, cfg.tr)
    write_ply(path, verts[used], faces, rgb[used])
    return len(faces)


def view_scores(colour, depth, rgb_hat, d_hat):
    """Depth L1 (cm) and PSNR (dB) of one view's re-rendered pixels against the input's: colour
    (P, 3) in [0, 1], depth (P,) metres."""
    l1 = 100 * (d_hat - depth).abs().mean().item()
    mse = ((rgb_hat - colour) ** 2).mean().item()
    return l1, -10 * math.log10(mse)


def rerender_views(model, cfg, ev, scene, ids, est, evals, shown=(), log=None):
    """Depth L1 (cm) and PSNR (dB), the means over the input views at positions `evals`
    (held_out_views) re-rendered at their estimated poses (scored on scored_pixels'
    eval_pixels), and for the positions in `shown` the images {frame number: (colour, rgb,
    depth, d_hat)} (numpy) a picture of the view needs, rendered whole. A progress line into
    log. No view: no scores."""
    dev = next(model.parameters()).device
    gen = torch.Generator(dev).manual_seed(cfg.seed)
    if not evals:
        return {}, {}

    l1 = []
    psnr = []
    pictures = {}
    for k, n in enumerate(evals):
        frame = dfslam.read_frame(scene, ids[n])
        colour, depth = (t.to(dev) for t in frame)
        c2w = torch.tensor(est[n]).float().to(dev)
        v, u = scored_pixels(depth, ev.eval_pixels, gen)
        if n in shown:  # the whole image, scored on the same pixels
            rgb_image, d_image = render_image(model, cfg, scene.K, c2w, depth, gen,
                                              ev.render_chunk)
            images = (colour, rgb_image, depth, d_image)
            pictures[ids[n]] = [t.cpu().numpy() for t in images]
            rgb_hat = rgb_image[v, u]
            d_hat = d_image[v, u]
        else:
            rgb_hat, d_hat = render_at(model, cfg, scene.K, c2w, depth, v, u, gen,
                                       ev.render_chunk)

        scores = view_scores(colour[v, u], depth[v, u], rgb_hat, d_hat)
        l1.append(scores[0])
        psnr.append(scores[1])
        progress(k, len(evals), "re-rendered", log)

    metrics = {
        "depth_l1_cm": float(np.mean(l1)),
        "psnr_db": float(np.mean(psnr)),
    }
    return metrics, pictures


def held_out_views(run_dir, run):
    """The positions of the views scored: every eval_every-th of the frames the run did not map
    (map.pt's keyframes), so that no view the map was fitted to is scored."""
    saved = torch.load(os.path.join(run_dir, "map.pt"), map_location="cpu", weights_only=True)
    mapped = set(saved["keyframe_ids"].tolist()) if "keyframe_ids" in saved else set()
    held = [n for n in range(len(run.ids)) if n not in mapped]
    return held[::run.ev.eval_every]


def shown_views(ev, evals):
    """The n_pictures positions, evenly among the re-rendered ones (evals), given a picture."""
    if not evals:
        return set()
    spread = np.linspace(0, len(evals) - 1, ev.n_pictures)
    picks = spread.round().astype(int)
    return {evals[k] for k in picks}


# %%
def reconstruct(run_dir, run, model, est, evals, shown=(), log=None):
    """The run in run_dir (open_scene's run, its map and poses): mesh.ply written, then the
    views at positions evals re-rendered -> their depth L1 and PSNR, and the pictures' images
    (rerender_views)."""
    cfg = run.cfg
    ev = run.ev
    print(f"{run_dir}: the mesh at {ev.mesh_voxel} m, held-out views re-rendered: {len(evals)}",
          file=log)

    path = os.path.join(run_dir, "mesh.ply")
    write_mesh(path, model, cfg, ev, run.scene, run.ids, est, log)
    return rerender_views(model, cfg, ev, run.scene, run.ids, est, evals, shown, log)


def add_metrics(run_dir, new):
    """metrics.json of the run with the new keys added (or replaced) -> the whole dict."""
    path = os.path.join(run_dir, "metrics.json")
    metrics = {**read_json(path), **new}
    dfslam.write_json(path, metrics)
    return metrics


def run_parser(description, run_required=True):
    """The tools' command line: the run's folder, --device, and a flag per EvalConfig field."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("run", nargs=None if run_required else "?",
                    help="the folder dfslam.py wrote (out/<scene name>)")
    ap.add_argument("--device", help="where to render (default: the run's own)")
    dfslam.add_flags(ap, EvalConfig)
    return ap


def eval_flags(args):
    """The EvalConfig fields among parsed flags (a Namespace) -> a dict."""
    names = [f.name for f in dataclasses.fields(EvalConfig)]
    return {k: getattr(args, k) for k in names if hasattr(args, k)}


def main(argv=None):
    args = run_parser(__doc__.split("\n")[0]).parse_args(argv)
    try:
        run = open_scene(args.run, eval_flags(args))
        model, est = open_map(args.run, args.device)
        metrics = reconstruct(args.run, run, model, est, held_out_views(args.run, run))[0]
    except dfslam.InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    add_metrics(args.run, metrics)
    if metrics:
        print(f"  held-out views: depth L1 {metrics['depth_l1_cm']:.3f} cm, PSNR "
              f"{metrics['psnr_db']:.3f} dB")
    else:
        print("  no held-out view to re-render: the run mapped every frame")
    print(f"  mesh.ply and metrics.json in {args.run}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
