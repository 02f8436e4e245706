# SPDX-License-Identifier: MIT
"""Our trajectory beside the authors': the keyframes' poses as the later windows refined them, and
every other frame carried with the keyframes on either side, blended by nearness. Not DF-SLAM:
the authors score each frame as tracked (`estimate_c2w_list`, by their src/tools/eval_ate.py),
and so does the run (dfslam.py's traj_est.txt).

    python dfslam.py --scene data/tiny
    python data/blend.py out/tiny         # traj_blend.txt, and its ATE into metrics.json

It reads the run's map.pt (the poses as tracked and the keyframes' refined poses) and writes
traj_blend.txt in traj_est.txt's format; with ground truth, blend_ate_rmse_cm (and mean, median,
max) into metrics.json. data/evaluate.py runs it too. Bad input exits 2 with one line.
"""
import argparse
import os
import sys

import numpy as np
import torch
from scipy.spatial.transform import Rotation

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import dfslam  # noqa: E402  (dfslam.py sits one folder up)
import reconstruct  # noqa: E402  (beside this file: the run's folder)


# %% [markdown]
# ## The frames between keyframes (ours)
#
# The windows go on refining keyframe poses long after each frame was tracked, and those
# refinements never reach the authors' evaluated trajectory (their `Mapper.run` writes back only
# the current frame's pose). This one takes them: each keyframe
# its last refined pose, and every other frame carried with the keyframes on either side, keeping
# its pose relative to each as tracking left it, $\mathbf{T}_k' \mathbf{T}_k^{-1} \mathbf{T}_n$,
# and blended by nearness in frames: frame 5, a quarter of the way from keyframe 4 to keyframe 8,
# takes three quarters of the pose carried with 4 and a quarter of that with 8. Carried with the
# keyframe before it alone, a frame would take all of that keyframe's correction, which mends the
# keyframe's own error, not the frame's. Frames before any keyframe stay as tracked; after the
# last, they are carried with it.


# %%
def blend_poses(A, B, w):
    """The pose w of the way from A to B (4, 4), numpy: the position along the line between
    them, the rotation along the shortest arc (slerp)."""
    start = Rotation.from_matrix(A[:3, :3])
    turn = (start.inv() * Rotation.from_matrix(B[:3, :3])).as_rotvec()  # A to B, in A's axes
    T = np.eye(4)
    T[:3, :3] = (start * Rotation.from_rotvec(w * turn)).as_matrix()
    T[:3, 3] = (1 - w) * A[:3, 3] + w * B[:3, 3]
    return T


def blended_trajectory(tracked, keyframes):
    """Poses (N, 4, 4) from those as tracked (N, 4, 4), numpy, and the keyframes' last poses
    {frame number: (4, 4)}: a keyframe's refined pose; another frame's tracked pose carried with
    each keyframe k on either side, T_k' T_k^-1 T_n, and blended by nearness in frames (with no
    keyframe after it, carried with the one before; before any: as is)."""
    final = tracked.copy()
    ids = sorted(keyframes)
    for n in range(len(tracked)):
        before = [k for k in ids if k <= n]
        after = [k for k in ids if k > n]
        if not before:
            continue
        a = before[-1]
        if a == n:  # a keyframe
            final[n] = keyframes[n]
            continue
        final[n] = keyframes[a] @ np.linalg.inv(tracked[a]) @ tracked[n]
        if after:
            b = after[0]
            with_b = keyframes[b] @ np.linalg.inv(tracked[b]) @ tracked[n]
            final[n] = blend_poses(final[n], with_b, (n - a) / (b - a))
    return final


# %%
def read_keyframes(run_dir):
    """The run's poses as tracked (N, 4, 4) and its keyframes' refined poses {frame: (4, 4)},
    numpy, from its map.pt."""
    path = os.path.join(run_dir, "map.pt")
    dfslam.need(os.path.exists(path), f"{path}: not there (the run did not finish its loop)")
    saved = torch.load(path, map_location="cpu", weights_only=True)
    dfslam.need("keyframe_ids" in saved, f"{path}: holds no keyframe poses (written by another "
                "version of dfslam.py: run the scene again)")
    ids = saved["keyframe_ids"].tolist()
    poses = saved["keyframe_poses"].double().numpy()
    return saved["poses"].double().numpy(), dict(zip(ids, poses))


def blend_run(run_dir):
    """traj_blend.txt for the run in run_dir, and with ground truth its ATE (blend_ate_*) added
    to metrics.json -> the metrics."""
    run = reconstruct.open_scene(run_dir)
    tracked, keyframes = read_keyframes(run_dir)
    blended = blended_trajectory(tracked, keyframes)
    dfslam.write_traj(os.path.join(run_dir, "traj_blend.txt"), run.scene, run.ids, blended)

    if run.scene.poses is None:
        return run.metrics
    gt = run.scene.poses[run.ids]
    ok = np.isfinite(gt).all((1, 2))
    scores = dfslam.ate(blended[ok, :3, 3], gt[ok, :3, 3])
    return reconstruct.add_metrics(run_dir, {f"blend_{k}": v for k, v in scores.items()})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="the folder dfslam.py wrote (out/<scene name>)")
    args = ap.parse_args(argv)
    try:
        m = blend_run(args.run)
    except dfslam.InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    print(f"wrote {os.path.join(args.run, 'traj_blend.txt')}")
    if "blend_ate_rmse_cm" in m:
        print(f"  ATE RMSE {m['blend_ate_rmse_cm']:.3f} cm blended; "
              f"{m['ate_rmse_cm']:.3f} cm as tracked (traj_est.txt)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
