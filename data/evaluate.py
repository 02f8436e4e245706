# SPDX-License-Identifier: MIT
"""Evaluate a finished dfslam run: its mesh and re-rendered views, their scores against the input
and the ground truth, and the figures of the method at work.

    python dfslam.py --scene data/tiny
    python data/evaluate.py out/tiny

It reads what the run wrote (metrics.json names the scene, config.json and map.pt hold the
run's Config, map and poses as tracked) through dfslam.py's own functions, then:
- data/reconstruct.py: mesh.ply, and every eval_every-th input view re-rendered at its estimated
  pose, for depth L1 and PSNR (n_pictures of them drawn as view_NNNNNN.png). Not the paper's
  depth L1: the authors' eval_recon.py renders 1000 random views of both meshes; this scores the
  input views, re-rendered from the map at the estimated poses;
- with the scene's mesh_gt.ply (or --gt-mesh) and ground-truth poses, accuracy, completion and
  completion ratio as NICE-SLAM defines them, with NICE-SLAM's 200,000 samples a mesh and no
  alignment (the authors' eval_recon.py: 450,000, ICP first): the ground-truth mesh is culled
  as the run culled its own (faces that no input view saw are dropped, with the views at their
  ground-truth poses); mesh_samples points are drawn on each mesh by area; accuracy is the mean
  distance from a reconstructed sample to the nearest ground-truth one, completion the reverse,
  and the completion ratio the % of ground-truth samples within comp_threshold of it;
- data/figures.py: the six figures in figures/ and trajectory.png;
- data/blend.py (ours): traj_blend.txt, the refined keyframes with the frames between blended.
The numbers are added to the run's metrics.json as each is known, and the row is printed.
Without a ground-truth mesh (a real recording) the mesh scores are skipped and it says so.
Bad input (no run there, a run without its map, a mesh it cannot read) exits 2 with one line
naming the file. Needs dfslam.py (one folder up), scipy and matplotlib.
"""
import os
import sys

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import dfslam  # noqa: E402  (dfslam.py sits one folder up)
import blend  # noqa: E402  (beside this file)
import figures  # noqa: E402  (beside this file)
import reconstruct  # noqa: E402  (beside this file)

need = dfslam.need


def sample_surface(verts, faces, n, seed):
    """n points (n, 3) uniformly by area on a triangle mesh, from a seeded generator."""
    rng = np.random.default_rng(seed)
    a = verts[faces[:, 0]]  # (F, 3) each corner
    b = verts[faces[:, 1]]
    c = verts[faces[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(faces), n, p=area / area.sum())

    # Uniform on a triangle: sqrt of one uniform number picks the distance from corner a.
    r1 = np.sqrt(rng.random((n, 1)))
    r2 = rng.random((n, 1))
    return a[tri] * (1 - r1) + b[tri] * (r1 * (1 - r2)) + c[tri] * (r1 * r2)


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


def ground_truth(run, gt_mesh=None):
    """The ground-truth mesh (verts, faces) of a run (reconstruct.RunScene), culled by the
    run's input views at their ground-truth poses, and "" -> or (None, why) when the scene has
    none. A mesh given as gt_mesh must be scored: without the poses to cull it, bad input."""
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
    views = reconstruct.input_views(scene, run.ids, gt_poses)
    used, faces = reconstruct.cull_unseen(verts, faces, views, scene.K, run.cfg.tr)
    return (verts[used], faces), ""


def mesh_scores(run_dir, run, gt):
    """Accuracy, completion and completion ratio of the run's mesh.ply against the culled
    ground truth gt (verts, faces) -> a dict."""
    path = os.path.join(run_dir, "mesh.ply")
    rec_verts, rec_faces, _ = reconstruct.read_ply(path)
    need(len(rec_faces), f"{path}: no faces (the map holds no surface)")
    return mesh_metrics((rec_verts, rec_faces), gt, run.ev.mesh_samples, run.cfg.seed,
                        run.ev.comp_threshold)


def table_row(name, m):
    """The paper's Table 1 row for one scene: accuracy, completion, ratio, depth L1, PSNR."""
    keys = ("acc_cm", "comp_cm", "comp_ratio_pct", "depth_l1_cm", "psnr_db")
    cols = [k for k in keys if k in m]
    header = f"  {'scene':<10}" + "".join(f"{k:>15}" for k in cols)
    row = f"  {name:<10}" + "".join(f"{m[k]:>15.3f}" for k in cols)
    return header + "\n" + row


def evaluate(run_dir, gt_mesh=None, device=None, flags=None):
    """Reconstruct, score and draw the run in run_dir by the evaluation's settings (the
    scene's, then flags, a dict), adding each number to its metrics.json as it is known, and
    our blended trajectory beside the run's (data/blend.py) -> the metrics, the figures drawn,
    and why the mesh was not scored ("")."""
    run = reconstruct.open_scene(run_dir, flags)
    gt, why = ground_truth(run, gt_mesh)  # first: a bad mesh stops it before the work
    model, est = reconstruct.open_map(run_dir, device)

    shown = reconstruct.shown_views(run.ev, len(run.ids))
    views, pictures = reconstruct.reconstruct(run_dir, run, model, est, shown)
    figures.write_views(pictures, run.cfg, run_dir, run.ev.picture_dpi)
    metrics = reconstruct.add_metrics(run_dir, views)

    if gt is not None:
        metrics = reconstruct.add_metrics(run_dir, mesh_scores(run_dir, run, gt))
    drawn = figures.write_all(run_dir, model, run, est)
    metrics = blend.blend_run(run_dir)
    return metrics, drawn, why


def main(argv=None):
    ap = reconstruct.run_parser(__doc__.split("\n")[0])
    ap.add_argument("--gt-mesh", help="ground-truth mesh (default: the scene's mesh_gt.ply)")
    args = ap.parse_args(argv)
    try:
        flags = reconstruct.eval_flags(args)
        metrics, drawn, why = evaluate(args.run, args.gt_mesh, args.device, flags)
    except dfslam.InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    print(f"figures: {', '.join(drawn)} in {args.run}/figures/")
    if why:
        print(f"  accuracy and completion not scored: {why}")
    name = os.path.basename(os.path.normpath(metrics["scene"]))
    print(table_row(name, metrics))
    if "blend_ate_rmse_cm" in metrics:
        print(f"  ours, traj_blend.txt: ATE RMSE {metrics['blend_ate_rmse_cm']:.3f} cm "
              f"(traj_est.txt: {metrics['ate_rmse_cm']:.3f})")
    print(f"  added to {os.path.join(args.run, 'metrics.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
