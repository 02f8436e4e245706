# SPDX-License-Identifier: MIT
"""Evaluate a finished dfslam run: its mesh and re-rendered views, their scores against the input
and the ground truth, and the figures of the method at work.

    python dfslam.py --scene data/tiny
    python data/evaluate.py out/tiny

It reads what the run wrote (metrics.json names the scene, config.json and map.pt hold the
run's Config, map and poses as tracked) through dfslam.py's own functions, then:
- data/reconstruct.py: mesh.ply, and every eval_every-th held-out input view (a frame the run
  did not map: reconstruct.held_out_views) re-rendered from the map at its estimated pose, for
  depth_l1_cm and PSNR (n_pictures of them drawn as view_NNNNNN.png): ours, not the paper's
  depth L1;
- with the scene's mesh_gt.ply (or --gt-mesh) and ground-truth poses, accuracy, completion and
  completion ratio as NICE-SLAM defines them, with NICE-SLAM's 200,000 samples a mesh and no
  alignment (NICE-SLAM's and the authors' eval_recon.py `calc_3d_metric` align by ICP first;
  the authors sample 450,000): the ground-truth mesh is culled as the run culled its own (faces
  that no input view saw are dropped, with the views at their ground-truth poses); mesh_samples
  points are drawn on each mesh by area; accuracy is the mean distance from a reconstructed
  sample to the nearest ground-truth one, completion the reverse, and the completion ratio the %
  of ground-truth samples within comp_threshold of it;
- with the same ground truth, the paper's Table 1 depth L1 (mesh_depth_l1_cm): both meshes
  rendered by a z-buffer (rasterize) from depth_views synthetic views the input frames observed,
  as the authors' `calc_2d_metric` renders 1000 (mesh_depth_l1, and the cell "Depth L1 as the
  paper's Table 1");
- data/figures.py: the six figures in figures/ and trajectory.png;
- data/blend.py (ours): traj_blend.txt, the refined keyframes with the frames between blended.
The numbers are added to the run's metrics.json as each is known, and the row is printed.
Without a ground-truth mesh (a real recording) the mesh scores are skipped and it says so.
Bad input (no run there, a run without its map, a mesh it cannot read) exits 2 with one line
naming the file. Needs dfslam.py (one folder up), scipy and matplotlib.
"""
import dataclasses
import os
import sys
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import dfslam  # noqa: E402  (dfslam.py sits one folder up)
import blend  # noqa: E402  (beside this file)
import figures  # noqa: E402  (beside this file)
import reconstruct  # noqa: E402  (beside this file)
from scene_layout import progress  # noqa: E402  (beside this file)

need = dfslam.need


def sample_surface(verts, faces, n, seed):
    """n points (n, 3) uniformly by area on a triangle mesh, from a seeded generator."""
    rng = np.random.default_rng(seed)
    a = verts[faces[:, 0]]  # (F, 3) each corner
    b = verts[faces[:, 1]]
    c = verts[faces[:, 2]]
    normal = np.cross(b - a, c - a)  # (F, 3), twice the area long
    area = np.linalg.norm(normal, axis=1)
    share = area / area.sum()
    tri = rng.choice(len(faces), n, p=share)

    # Uniform on a triangle: sqrt of one uniform number picks the distance from corner a.
    r1 = np.sqrt(rng.random((n, 1)))
    r2 = rng.random((n, 1))
    wa = 1 - r1
    wb = r1 * (1 - r2)
    wc = r1 * r2
    return a[tri] * wa + b[tri] * wb + c[tri] * wc


def mesh_metrics(rec, gt, n, seed, threshold):
    """Accuracy, completion (cm) and completion ratio (% of gt samples within threshold m) of
    meshes rec, gt = (verts, faces), from n area-weighted samples on each."""
    p_rec = sample_surface(*rec, n, seed)
    p_gt = sample_surface(*gt, n, seed)
    acc = cKDTree(p_gt).query(p_rec)[0]  # (n,) from each reconstructed sample
    comp = cKDTree(p_rec).query(p_gt)[0]  # (n,) from each ground-truth sample
    return {
        "acc_cm": 100 * float(acc.mean()),
        "comp_cm": 100 * float(comp.mean()),
        "comp_ratio_pct": 100 * float((comp < threshold).mean()),
    }


class GroundTruth(NamedTuple):
    """The ground truth a run is scored against: its mesh culled by the input views (verts,
    faces), the whole mesh, which of its faces culling keeps (F,), and the input views (c2w
    (4, 4), depth (H, W)) at their ground-truth poses."""
    mesh: tuple
    full: tuple
    seen: np.ndarray
    views: list


def ground_truth(run, gt_mesh=None):
    """The ground truth (GroundTruth) of a run (reconstruct.RunScene) and "" -> or (None, why)
    when the scene has none. A mesh given as gt_mesh must be scored: without the poses to cull
    it, bad input."""
    scene = run.scene
    name = run.metrics["scene"]
    path = gt_mesh or scene.gt_mesh
    if not path:
        return None, f"{name} has no mesh_gt.ply (give one with --gt-mesh)"

    gt_poses = None
    if scene.poses is not None and np.isfinite(scene.poses[run.ids]).all():
        gt_poses = scene.poses[run.ids]
    if gt_poses is None and not gt_mesh:
        return None, f"{name}: not every frame of the run has a ground-truth pose to cull by"
    need(gt_poses is not None, f"{name}: no ground-truth pose for every frame of the run (a "
         "traj.txt), so the ground-truth mesh cannot be culled by its views")

    verts, faces, _ = reconstruct.read_ply(path)
    views = list(reconstruct.input_views(scene, run.ids, gt_poses))
    seen_verts = reconstruct.seen_vertices(verts, views, scene.K, run.cfg.tr)  # (V,)
    seen = seen_verts[faces].any(1)  # (F,) a face with a vertex seen
    used, kept = np.unique(faces[seen], return_inverse=True)
    culled = (verts[used], kept.reshape(-1, 3))
    return GroundTruth(culled, (verts, faces), seen, views), ""


def mesh_scores(run_dir, run, gt, mesh=None):
    """Accuracy, completion and completion ratio of the run's mesh.ply (or `mesh`, a path) against
    the culled ground truth gt (GroundTruth) -> a dict."""
    path = mesh or os.path.join(run_dir, "mesh.ply")
    rec_verts, rec_faces, _ = reconstruct.read_ply(path)
    need(len(rec_faces), f"{path}: no faces (the map holds no surface)")
    return mesh_metrics(
        (rec_verts, rec_faces),
        gt.mesh,
        run.ev.mesh_samples,
        run.cfg.seed,
        run.ev.comp_threshold,
    )


# %% [markdown]
# ## Depth L1 as the paper's Table 1
#
# The paper's depth L1 (after ESLAM) renders the depth of the reconstructed and of the ground-truth
# mesh from synthetic views and takes the mean absolute difference over every pixel, a pixel where a
# mesh shows nothing counting as depth 0 (the authors' `calc_2d_metric`, which renders with open3d's
# visualiser: a display, after aligning the meshes by ICP). Here a z-buffer of our own renders both
# meshes on the CPU, without the alignment. Views: the centre drawn uniformly in the ground-truth
# mesh's box, a direction uniformly on the sphere, `depth_view_size` pixels square at focal
# `depth_view_focal` (the authors' 500 and 300); a view is kept only if the input frames observed
# it: its centre lies in space an input frame saw as empty (in front of a measured depth), and every
# pixel of it shows a ground-truth face that culling keeps (the authors reject a view into which any
# unseen point projects).


# %%
def project_faces(verts, faces, c2w, K, near):
    """The faces of a mesh (verts (V, 3), faces (F, 3)) wholly in front of camera c2w (4, 4) by
    more than `near` -> their indices (F',), corners' depths z (F', 3) and pixel coordinates u,
    v (F', 3) through K = (fx, fy, cx, cy)."""
    fx, fy, cx, cy = K
    points = torch.as_tensor(verts, dtype=torch.float64)  # (V, 3)
    centre = torch.as_tensor(c2w[:3, 3])
    rotation = torch.as_tensor(c2w[:3, :3])
    p = (points - centre) @ rotation  # camera coordinates (V, 3)
    tri = p[torch.as_tensor(faces)]  # (F, 3 corners, 3)
    keep = (tri[..., 2] > near).all(1)
    tri = tri[keep]
    z = tri[..., 2]  # (F', 3)
    u = fx * tri[..., 0] / z + cx  # (F', 3) the corners in the image
    v = fy * tri[..., 1] / z + cy
    return torch.nonzero(keep)[:, 0], z, u, v


def pixel_boxes(u, v, H, W):
    """Each projected face's box of pixel centres (corners u, v (F, 3)), clipped to the image
    -> its first column and row (F,), its width (F,) and its count of pixels (F,)."""
    u0 = u.min(1).values.ceil().clamp(0, W)
    u1 = u.max(1).values.floor().clamp(-1, W - 1)
    v0 = v.min(1).values.ceil().clamp(0, H)
    v1 = v.max(1).values.floor().clamp(-1, H - 1)
    width = (u1 - u0 + 1).clamp(min=0).long()  # (F,)
    height = (v1 - v0 + 1).clamp(min=0).long()
    return u0, v0, width, width * height


def cross2(x, y):
    """The 2-D cross product of rows of x and y (P, 2) -> (P,)."""
    return x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0]


def rasterize(verts, faces, c2w, K, H, W, near=1e-3, chunk=1 << 22):
    """Depth (H, W) of a triangle mesh, verts (V, 3) faces (F, 3), seen from c2w (4, 4) through
    K = (fx, fy, cx, cy): at each pixel centre the nearest surface's depth along the optical
    axis (0 where none), and the face shown there (-1 where none). A z-buffer: every face is
    projected, the pixels inside it get its depth, perspective-correct (1 / z is affine in the
    image), and each pixel keeps the nearest. Faces reaching within `near` of the camera plane
    are left out (no clipping)."""
    if not len(faces):
        return np.zeros((H, W)), np.full((H, W), -1)
    ids, z, u, v = project_faces(verts, faces, c2w, K, near)
    u0, v0, width, count = pixel_boxes(u, v, H, W)

    best = torch.full((H * W,), torch.inf, dtype=torch.float64)
    face = torch.full((H * W,), -1, dtype=torch.long)
    per_part = max(1, chunk // max(int(count.max()), 1))  # faces a batch
    for part in torch.arange(len(count)).split(per_part):
        f = part.repeat_interleave(count[part])  # (P,) a face for each (face, pixel) pair
        if not len(f):
            continue
        start = torch.cumsum(count[part], 0) - count[part]  # (n,)
        k = torch.arange(len(f)) - start.repeat_interleave(count[part])  # index in its box
        pu = u0[f] + k % width[f]  # (P,) the pixel centre
        pv = v0[f] + k // width[f]

        # Barycentric coordinates of the pixel centre in the projected triangle.
        corners = torch.stack([u[f], v[f]], -1)  # (P, 3, 2)
        a = corners[:, 0]
        e1 = corners[:, 1] - a  # (P, 2)
        e2 = corners[:, 2] - a
        q = torch.stack([pu, pv], -1) - a
        det = cross2(e1, e2)
        b1 = cross2(q, e2) / det
        b2 = cross2(e1, q) / det
        b0 = 1 - b1 - b2
        inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0) & (det != 0)

        zf = z[f]  # (P, 3) the corners' depths
        inv_z = b0 / zf[:, 0] + b1 / zf[:, 1] + b2 / zf[:, 2]  # perspective-correct
        depth = torch.where(inside, 1 / inv_z, torch.inf)
        pix = (pv * W + pu).long()
        best.scatter_reduce_(0, pix, depth, "amin")
        won = inside & (depth == best[pix])
        face[pix[won]] = ids[f[won]]

    depth = torch.where(torch.isinf(best), 0.0, best)
    return depth.view(H, W).numpy(), face.view(H, W).numpy()


def look_along(origin, direction):
    """A camera-to-world pose (4, 4), OpenCV axes, at origin (3,) looking along direction (3,)."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([0.0, 0.0, 1.0])  # any direction not along z
    if abs(z[2]) >= 0.9:
        helper = np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, y, z], 1)
    c2w[:3, 3] = origin
    return c2w


def in_observed_space(point, views, K):
    """Whether a point (3,) lies in front of the measured depth of some input view (c2w,
    depth (H, W)): space an input frame saw as empty."""
    fx, fy, cx, cy = K
    for c2w, depth in views:
        H, W = depth.shape
        p = (point - c2w[:3, 3]) @ c2w[:3, :3]
        if p[2] <= 0:
            continue
        u = round(fx * p[0] / p[2] + cx)
        v = round(fy * p[1] / p[2] + cy)
        in_image = 0 <= u < W and 0 <= v < H
        if in_image and depth[v, u] > p[2]:
            return True
    return False


def mesh_depth_l1(rec, gt, seen_faces, views, frame_K, ev, seed, log=None):
    """Table 1's depth L1 (cm): the mean over ev.depth_views kept views (the markdown above) of
    the mean |depth_gt - depth_rec| over all their pixels, of meshes rec and gt (verts, faces);
    seen_faces (F_gt,) the ground-truth faces culling keeps; views the input views (c2w,
    depth (H, W)) at their ground-truth poses, seen through frame_K -> (depth L1 in cm, views
    kept, views drawn)."""
    rng = np.random.default_rng(seed)
    n = ev.depth_view_size
    f = ev.depth_view_focal
    c = (n - 1) / 2  # the principal point, at the image's centre
    K = (f, f, c, c)
    lo = gt[0].min(0)  # the ground-truth mesh's box
    hi = gt[0].max(0)

    errors = []
    drawn = 0
    most = ev.depth_views * ev.depth_view_tries  # views drawn before giving up
    while len(errors) < ev.depth_views and drawn < most:
        drawn += 1
        origin = rng.uniform(lo, hi)
        direction = rng.normal(size=3)
        if not in_observed_space(origin, views, frame_K):
            continue
        c2w = look_along(origin, direction)
        d_gt, shown = rasterize(*gt, c2w, K, n, n)
        unseen = (shown < 0).any() or not seen_faces[shown].all()
        if unseen:
            continue  # it shows a face no input frame saw, or nothing
        d_rec = rasterize(*rec, c2w, K, n, n)[0]
        errors.append(np.abs(d_gt - d_rec).mean())
        progress(len(errors) - 1, ev.depth_views, "Table 1's depth L1: synthetic", log)
    need(errors, f"no view of {most} drawn was observed by the input frames (Table 1's depth L1)")
    return 100 * float(np.mean(errors)), len(errors), drawn


TABLE_KEYS = ("acc_cm", "comp_cm", "comp_ratio_pct", "mesh_depth_l1_cm", "depth_l1_cm", "psnr_db")


def table_row(name, m):
    """The paper's Table 1 row for one scene: accuracy, completion, ratio, depth L1 (the
    meshes'), then the held-out views' depth L1 and PSNR."""
    cols = [k for k in TABLE_KEYS if k in m]
    header = f"  {'scene':<10}" + "".join(f"{k:>17}" for k in cols)
    row = f"  {name:<10}" + "".join(f"{m[k]:>17.3f}" for k in cols)
    return header + "\n" + row


def table1_depth(run_dir, run, gt, log=None):
    """Table 1's depth L1 of the run's mesh.ply against the ground truth gt (GroundTruth) ->
    {"mesh_depth_l1_cm", "mesh_depth_views"}."""
    rec = reconstruct.read_ply(os.path.join(run_dir, "mesh.ply"))[:2]
    l1, kept, drawn = mesh_depth_l1(
        rec,
        gt.full,
        gt.seen,
        gt.views,
        run.scene.K,
        run.ev,
        run.cfg.seed,
        log,
    )
    print(f"  Table 1's depth L1: {kept} views kept of {drawn} drawn", file=log)
    return {"mesh_depth_l1_cm": l1, "mesh_depth_views": kept}


def evaluate(run_dir, gt_mesh=None, device=None, flags=None):
    """Reconstruct, score and draw the run in run_dir by the evaluation's settings (the
    scene's, then flags, a dict), adding each number to its metrics.json as it is known, and
    our blended trajectory beside the run's (data/blend.py) -> the metrics, the figures drawn,
    and why the mesh was not scored ("")."""
    run = reconstruct.open_scene(run_dir, flags)
    gt, why = ground_truth(run, gt_mesh)  # first: a bad mesh stops it before the work
    model, est = reconstruct.open_map(run_dir, device)

    held_out = reconstruct.held_out_views(run_dir, run)
    shown = reconstruct.shown_views(run.ev, held_out)
    views, pictures = reconstruct.reconstruct(run_dir, run, model, est, held_out, shown)
    figures.write_views(pictures, run.cfg, run_dir, run.ev.picture_dpi)
    metrics = reconstruct.add_metrics(run_dir, views)

    if gt is not None:
        metrics = reconstruct.add_metrics(run_dir, mesh_scores(run_dir, run, gt))
        metrics = reconstruct.add_metrics(run_dir, table1_depth(run_dir, run, gt))
    drawn = figures.write_all(run_dir, model, run, est)
    metrics = blend.blend_run(run_dir)
    return metrics, drawn, why


# %% [markdown]
# ## Another system's run, scored the same way
#
# A trajectory in TUM format (`t tx ty tz qx qy qz qw`, camera-to-world, OpenCV axes, t the
# scene's timestamp or, without timestamps.txt, its frame number) and a mesh (binary PLY) from any
# system are laid out as a run folder (config.json, metrics.json, traj_est.txt, mesh.ply culled
# by the input views at that trajectory's poses, as dfslam's mesh is), and scored by the code
# above: the same alignment, samples, culling and views.


# %%
INPUT_FIELDS = ("frames", "stride", "downscale", "crop_edge", "tr")  # Config's, for the frames


def read_tum(path, stamps, tolerance=0.005):
    """Camera-to-world poses (N, 4, 4) at the N stamps (numbers, or their text) from a TUM
    trajectory file, NaN where it has no line within tolerance (s) of a stamp."""
    try:
        rows = np.atleast_2d(np.loadtxt(path, comments="#"))
    except (OSError, ValueError) as e:
        raise dfslam.InputError(f"{path}: not a TUM trajectory ({e})") from None
    need(rows.shape[1] == 8, f"{path}: {rows.shape[1]} columns, a TUM trajectory has 8")
    poses = np.full((len(stamps), 4, 4), np.nan)
    for n, t in enumerate(np.asarray(stamps, dtype=float)):
        k = np.abs(rows[:, 0] - t).argmin()
        if abs(rows[k, 0] - t) <= tolerance:
            poses[n] = np.eye(4)
            quaternion = rows[k, 4:8]  # qx qy qz qw, scalar-last as scipy's
            poses[n, :3, :3] = Rotation.from_quat(quaternion).as_matrix()
            poses[n, :3, 3] = rows[k, 1:4]
    return poses


def foreign_run(scene_dir, traj, mesh, out, settings):
    """Another system's trajectory (and mesh, or None) on the scene in scene_dir, read with the
    scene's Config and `settings` (INPUT_FIELDS), laid out as a run folder out -> its
    metrics (the ATE over the frames it has a pose for)."""
    scene = dfslam.load_scene(scene_dir)
    cfg = dfslam.as_config({**scene.config, **settings}, f"{scene_dir}/scene.json")
    scene = dfslam.prepare_scene(scene, cfg, log=reconstruct.quiet)
    ids = dfslam.frame_ids(cfg, scene)
    stamps = [scene.timestamps[i] for i in ids]
    poses = read_tum(traj, stamps)
    has = np.isfinite(poses).all((1, 2))
    need(has.any(), f"{traj}: no pose at any of the scene's {len(ids)} frames' timestamps")

    os.makedirs(out, exist_ok=True)
    dfslam.write_json(os.path.join(out, "config.json"), dataclasses.asdict(cfg))
    metrics = {
        "scene": os.path.abspath(scene_dir),
        "n_frames": int(has.sum()),
    }
    if scene.poses is not None:
        known = np.isfinite(scene.poses[ids]).all((1, 2))
        ok = has & known
        est_t = poses[ok, :3, 3]
        gt_t = scene.poses[ids][ok, :3, 3]
        metrics.update(dfslam.ate(est_t, gt_t))
    with open(os.path.join(out, "traj_est.txt"), "w") as f:
        for n in np.nonzero(has)[0]:
            f.write(dfslam.tum_line(stamps[n], poses[n]) + "\n")
    if mesh:
        verts, faces, colours = reconstruct.read_ply(mesh)
        posed = np.array(ids)[has]
        views = reconstruct.input_views(scene, posed, poses[has])
        used, faces = reconstruct.cull_unseen(verts, faces, views, scene.K, cfg.tr)
        if colours is not None:
            colours = colours[used]
        reconstruct.write_ply(os.path.join(out, "mesh.ply"), verts[used], faces, colours)
    dfslam.write_json(os.path.join(out, "metrics.json"), metrics)
    return metrics


def evaluate_files(scene_dir, traj, mesh, out, settings, gt_mesh=None, flags=None):
    """Score another system's trajectory and mesh (foreign_run) as evaluate scores a dfslam run
    -> the metrics, and why the mesh was not scored ("")."""
    metrics = foreign_run(scene_dir, traj, mesh, out, settings)
    run = reconstruct.open_scene(out, flags)
    gt, why = ground_truth(run, gt_mesh)
    if not mesh:
        why = "no --mesh given"
    elif gt is not None:
        metrics = reconstruct.add_metrics(out, mesh_scores(out, run, gt))
        metrics = reconstruct.add_metrics(out, table1_depth(out, run, gt))
    return metrics, why


def parser():
    """evaluate's command line: a dfslam run's folder, or --scene with --traj (and --mesh)."""
    ap = reconstruct.run_parser(__doc__.split("\n")[0], run_required=False)
    ap.add_argument("--gt-mesh", help="ground-truth mesh (default: the scene's mesh_gt.ply)")
    files = ap.add_argument_group("another system's run (instead of RUN)")
    files.add_argument("--scene", help="the scene it ran on (dfslam's layout)")
    files.add_argument("--traj", help="its trajectory, TUM format, camera-to-world, OpenCV axes")
    files.add_argument("--mesh", help="its mesh, binary PLY, world coordinates")
    files.add_argument("--out", help="where the scores go (default: the trajectory's folder"
                       " + /scored)")
    for name in INPUT_FIELDS:
        kind = type(getattr(dfslam.Config, name))
        files.add_argument("--" + name.replace("_", "-"), type=kind,
                           help=f"the frames it ran on: dfslam's --{name.replace('_', '-')}")
    return ap


def main(argv=None):
    args = parser().parse_args(argv)
    try:
        flags = reconstruct.eval_flags(args)
        if args.traj:
            need(args.scene and not args.run, "--traj needs --scene (and no run folder)")
            given = {k: getattr(args, k) for k in INPUT_FIELDS}
            settings = {k: value for k, value in given.items() if value is not None}
            folder = os.path.dirname(os.path.abspath(args.traj))
            out = args.out or os.path.join(folder, "scored")
            metrics, why = evaluate_files(
                args.scene,
                args.traj,
                args.mesh,
                out,
                settings,
                args.gt_mesh,
                flags,
            )
        else:
            need(args.run, "give a run's folder, or --scene and --traj")
            out = args.run
            metrics, drawn, why = evaluate(args.run, args.gt_mesh, args.device, flags)
            print(f"figures: {', '.join(drawn)} in {args.run}/figures/")
    except dfslam.InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    if why:
        print(f"  accuracy and completion not scored: {why}")
    name = os.path.basename(os.path.normpath(metrics["scene"]))
    if "ate_rmse_cm" in metrics and args.traj:
        print(f"  {name}: ATE RMSE {metrics['ate_rmse_cm']:.3f} cm ({args.traj})")
    if any(k in metrics for k in TABLE_KEYS):
        print(table_row(name, metrics))
    if "blend_ate_rmse_cm" in metrics:
        print(f"  ours, traj_blend.txt: ATE RMSE {metrics['blend_ate_rmse_cm']:.3f} cm "
              f"(traj_est.txt: {metrics['ate_rmse_cm']:.3f})")
    print(f"  added to {os.path.join(out, 'metrics.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
