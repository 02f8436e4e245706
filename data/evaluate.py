# SPDX-License-Identifier: MIT
"""Evaluate a dfslam run's mesh against the scene's ground truth: accuracy, completion and
completion ratio by the NICE-SLAM protocol, the mesh columns of the paper's Table 1.

    python dfslam.py --scene data/tiny
    python data/evaluate.py out/tiny

It reads what the run wrote (metrics.json names the scene, config.json holds the run's Config,
mesh.ply is the reconstruction) and the scene's mesh_gt.ply (or --gt-mesh) and traj.txt.
- The ground-truth mesh is culled as the run culled its own: faces that no input view saw are
  dropped, with the views at their ground-truth poses.
- Then mesh_samples points are drawn on each mesh by area. Accuracy is the mean distance from
  a reconstructed sample to the nearest ground-truth one, completion the reverse, and the
  completion ratio the % of ground-truth samples within comp_threshold of the reconstruction.
- The row is printed and its numbers are added to the run's metrics.json.
Bad input (no run there, a scene without a mesh or poses, a mesh it cannot read) exits 2 with
one line naming the file. Needs dfslam.py (one folder up) and scipy.
"""
import argparse
import json
import os
import sys

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import dfslam  # noqa: E402  (dfslam.py sits one folder up)

need = dfslam.need

read_ply = dfslam.read_ply  # the reader beside dfslam.write_ply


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


def read_json(path):
    """A JSON file the run wrote, its errors naming it."""
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise dfslam.InputError(f"{path}: not there or not JSON ({e})") from None


def quiet(message):
    """A log that says nothing: the run already said it."""


def evaluate(run_dir, gt_mesh=None):
    """The mesh metrics of the run in run_dir against its scene's ground truth -> a dict."""
    need(os.path.isdir(run_dir), f"{run_dir}: no such folder (run dfslam.py first)")
    metrics = read_json(os.path.join(run_dir, "metrics.json"))
    need("scene" in metrics, f"{run_dir}/metrics.json: names no scene (re-run dfslam.py)")
    cfg = dfslam.as_config(read_json(os.path.join(run_dir, "config.json")),
                           f"{run_dir}/config.json")
    scene = dfslam.prepare_scene(dfslam.load_scene(metrics["scene"]), cfg, log=quiet)
    ids = dfslam.frame_ids(cfg, scene)

    gt_mesh = gt_mesh or scene.gt_mesh
    need(gt_mesh, f"{metrics['scene']}: no mesh_gt.ply (give one with --gt-mesh)")
    need(scene.poses is not None, f"{metrics['scene']}: no traj.txt, so the ground-truth mesh "
         "cannot be culled at the ground-truth poses")
    gt_poses = scene.poses[ids]
    need(np.isfinite(gt_poses).all(), f"{metrics['scene']}: a frame of the run has no "
         "ground-truth pose, so the ground-truth mesh cannot be culled by its view")

    rec_verts, rec_faces, _ = read_ply(os.path.join(run_dir, "mesh.ply"))
    need(len(rec_faces), f"{run_dir}/mesh.ply: no faces (the map holds no surface)")
    gt_verts, gt_faces, _ = read_ply(gt_mesh)
    views = dfslam.input_views(scene, ids, gt_poses)
    used, gt_faces = dfslam.cull_unseen(gt_verts, gt_faces, views, scene.K, cfg.tr)
    return mesh_metrics((rec_verts, rec_faces), (gt_verts[used], gt_faces),
                        cfg.mesh_samples, cfg.seed, cfg.comp_threshold)


def table_row(name, m):
    """The paper's Table 1 row for one scene: accuracy, completion, ratio, depth L1."""
    cols = [k for k in ("acc_cm", "comp_cm", "comp_ratio_pct", "depth_l1_cm") if k in m]
    header = f"  {'scene':<10}" + "".join(f"{k:>15}" for k in cols)
    row = f"  {name:<10}" + "".join(f"{m[k]:>15.3f}" for k in cols)
    return header + "\n" + row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="the folder dfslam.py wrote (out/<scene name>)")
    ap.add_argument("--gt-mesh", help="ground-truth mesh (default: the scene's mesh_gt.ply)")
    args = ap.parse_args(argv)
    try:
        mesh = evaluate(args.run, args.gt_mesh)
    except dfslam.InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    path = os.path.join(args.run, "metrics.json")
    metrics = {**read_json(path), **mesh}
    with open(path, "w") as f:
        json.dump(metrics, f, indent=1)
    name = os.path.basename(os.path.normpath(metrics["scene"]))
    print(table_row(name, metrics))
    print(f"  added to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
