# SPDX-License-Identifier: MIT
"""Time the hot path at the paper's settings: ms a tracking step (Levenberg-Marquardt's, and an
Adam iteration), ms a mapping iteration, and peak memory, with a profile by operator.

    python data/make_tiny.py --width 1200 --height 680 --frames 20 --ss 1 --paper-settings \\
        --out data/room0_synth                                   # once, about 3 minutes
    python data/benchmark.py --scene data/room0_synth --lookup-split 2
    python data/benchmark.py --code /tmp/old/dfslam.py dfslam.py   # two copies side by side

Each step is timed on a map fitted briefly to frame 0 (`--fit` iterations; a step's cost does not
depend on how well the map fits), from frame 1's ground-truth pose, a window of `--window`
keyframes for mapping; the median of `--repeats` runs of each is printed, and with `--profile`
the operators that took the most time in one of each. Time it alone: two torch processes on two
cores slow each other many times over. The seconds a frame of the whole loop are the README's
Table 5 command's (its steps.txt).
"""
import argparse
import importlib.util
import os
import resource
import statistics
import sys
import time

import torch


def load_code(path, name):
    """The dfslam module at path, imported as name (so that two copies can be timed side by
    side in one process)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def profile_table(fn, rows):
    """The operators fn() spends most of its own time in, as torch.profiler's table."""
    from torch.profiler import ProfilerActivity, profile

    fn()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def hot_path(df, args):
    """The functions to time, on one copy df of dfslam: {name: fn()}, each run on the same map,
    frame and window (the same seeds)."""
    scene = df.load_scene(args.scene)
    cfg = df.as_config({**scene.config, "lookup_split": args.lookup_split, "device": "cpu"})
    scene = df.prepare_scene(scene, cfg)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    model = df.SceneModel(cfg, scene.bound, df.cpu_lookup(cfg.lookup_split))
    n_params = sum(q.numel() for q in model.parameters())
    print(f"{df.__file__}: {scene.name} {scene.W}x{scene.H}, {n_params:,} parameters, "
          f"{torch.get_num_threads()} threads, lookup_split {cfg.lookup_split}")

    poses = torch.tensor(scene.poses, dtype=torch.float32)
    frames = [df.read_frame(scene, i) for i in range(args.window)]
    keyframes = [df.make_keyframe(c, d, poses[i], scene.depth_scale, i)
                 for i, (c, d) in enumerate(frames)]
    t0 = time.perf_counter()
    df.map_window(model, cfg, scene.K, keyframes[:1], gen, iters=args.fit, n_fixed=1)
    print(f"  map fitted to frame 0: {args.fit} iterations in {time.perf_counter() - t0:.1f} s")

    colour, depth = frames[1]
    T = poses[1]
    lm = df.dataclasses.replace(cfg, tracker="lm", lm_tol=0.0)
    adam = df.dataclasses.replace(cfg, tracker="adam")

    def lm_start():  # the frame's start alone: draw the rays, linearise
        steps = df.lm_steps(model, lm, scene.K, colour, depth, T, gen, 1)
        next(steps)
        steps.close()

    def lm_step():  # and one step: the Jacobian, the solve, the trial pose's residuals
        for _ in df.lm_steps(model, lm, scene.K, colour, depth, T, gen, 1):
            pass

    def adam_iter():
        for _ in df.track_steps(model, adam, scene.K, colour, depth, T, gen, 1):
            pass

    def map_iter():
        df.map_window(model, cfg, scene.K, keyframes, gen, iters=1, n_fixed=1)

    return {
        "LM start (draw + linearise)": lm_start,
        "LM start + one step": lm_step,
        "Adam tracking iteration": adam_iter,
        f"mapping iteration ({args.window} keyframes)": map_iter,
    }


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="data/room0_synth")
    p.add_argument("--code", nargs="+", default=[os.path.join(here, "..", "dfslam.py")],
                   help="the dfslam.py to time (default: this checkout's); several: side by "
                        "side, their runs interleaved")
    p.add_argument("--lookup-split", type=int, default=2)
    p.add_argument("--fit", type=int, default=30, help="mapping iterations on frame 0 first")
    p.add_argument("--window", type=int, default=5, help="keyframes in the mapping window")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--profile", action="store_true", help="print a profile by operator")
    p.add_argument("--rows", type=int, default=18, help="operators in each profile")
    args = p.parse_args()

    codes = [hot_path(load_code(path, f"dfslam_{k}"), args) for k, path in enumerate(args.code)]
    times = [{name: [] for name in fns} for fns in codes]
    for fns in codes:  # warm up
        for fn in fns.values():
            fn()
    for _ in range(args.repeats):  # interleaved: each copy meets the machine's moods alike
        for fns, spent in zip(codes, times):
            for name, fn in fns.items():
                t0 = time.perf_counter()
                fn()
                spent[name].append(1e3 * (time.perf_counter() - t0))

    print(f"\nmedians of {args.repeats} runs, ms" + (" (copy 0 | copy 1 ... | ratio 0 / last)"
                                                    if len(codes) > 1 else ""))
    names = list(codes[0])
    rows = {name: [statistics.median(spent[name]) for spent in times] for name in names}
    start, both = names[0], names[1]
    rows["LM step (the difference)"] = [b - a for a, b in zip(rows[start], rows[both])]
    for name, meds in rows.items():
        cells = " | ".join(f"{m:8.1f}" for m in meds)
        ratio = f"  x{meds[0] / meds[-1]:.2f}" if len(meds) > 1 else ""
        print(f"{name:40s} {cells}{ratio}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    print(f"peak memory (RSS, the whole process) {peak:.2f} GiB")

    if args.profile:
        for k, fns in enumerate(codes):
            for name in (both, names[-1]):
                print(f"\n## copy {k}, {name}: operators by their own time\n")
                print(profile_table(fns[name], args.rows))


if __name__ == "__main__":
    main()
