# SPDX-License-Identifier: MIT
"""Time the hot path at the paper's settings: ms a tracking step (the paper's Adam iteration, and
our Levenberg-Marquardt's from data/lm_tracker.py), ms a mapping iteration, and peak memory, with
a profile by operator.

    python data/make_tiny.py --width 1200 --height 680 --frames 20 --ss 1 --paper-settings \\
        --out data/room0_synth                                   # once, about 3 minutes
    python data/benchmark.py --scene data/room0_synth --lookup-split 2
    python data/benchmark.py --code /tmp/old/dfslam.py dfslam.py   # two copies side by side
    python data/benchmark.py --device cuda                         # on a GPU

Each step is timed on a map fitted briefly to frame 0 (`--fit` iterations; a step's cost does not
depend on how well the map fits), frame 1 tracked from frame 0's pose (or, for a single step, its
own), a window of `--window` keyframes for mapping. The Levenberg-Marquardt rows run this
checkout's data/lm_tracker.py on each copy's map. Each copy of dfslam.py given to `--code` runs
every step once a round, the copies in turn, so that a machine whose speed drifts meets them
alike; printed: the median of `--repeats` rounds, the fastest, and the ratio of the medians;
with `--profile`, the operators one tracking frame and one mapping iteration spend their time
in. Time it alone: two torch processes on two cores slow each other many times over. The
seconds a frame of the whole loop are the README's Table 5 command's (its steps.txt).
On CUDA (`--device cuda`) the model runs the paper's lookup, every timing waits for the GPU
before and after (torch.cuda.synchronize), and the memory printed is the GPU's peak
(torch.cuda.max_memory_allocated) beside the process's.
"""
import argparse
import importlib.util
import os
import resource
import statistics
import sys
import time

import torch

import lm_tracker  # beside this file: our tracker, timed on each copy's map


def load_code(path, name):
    """The dfslam module at path, imported as name (so that two copies can be timed side by
    side in one process)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def profile_table(fn, rows, device):
    """The operators fn() spends most of its own time in, as torch.profiler's table."""
    from torch.profiler import ProfilerActivity, profile

    fn()
    activities = [ProfilerActivity.CPU]
    sort_by = "self_cpu_time_total"
    if device.startswith("cuda"):
        activities.append(ProfilerActivity.CUDA)
        sort_by = "self_cuda_time_total"
    with profile(activities=activities) as prof:
        fn()
    return prof.key_averages().table(sort_by=sort_by, row_limit=rows)


def hot_path(df, args):
    """The functions to time, on one copy df of dfslam: {name: fn()}, each run on the same map,
    frame and window (the same seeds)."""
    scene = df.load_scene(args.scene)
    cfg = df.as_config({**scene.config, "lookup_split": args.lookup_split,
                        "device": args.device})
    scene = df.prepare_scene(scene, cfg)
    dev = torch.device(args.device)
    torch.manual_seed(0)
    gen = torch.Generator(dev).manual_seed(0)
    if dev.type == "cpu":
        model = df.SceneModel(cfg, scene.bound, df.cpu_lookup(cfg.lookup_split))
    else:  # the paper's lookup
        model = df.SceneModel(cfg, scene.bound).to(dev)
    n_params = sum(q.numel() for q in model.parameters())
    print(f"{df.__file__}: {scene.name} {scene.W}x{scene.H}, {n_params:,} parameters, "
          f"{dev}, {torch.get_num_threads()} threads, lookup_split {cfg.lookup_split}")

    poses = torch.tensor(scene.poses, dtype=torch.float32, device=dev)
    frames = [[t.to(dev) for t in df.read_frame(scene, i)] for i in range(args.window)]
    keyframes = [df.make_keyframe(c, d, poses[i], scene.depth_scale, i)
                 for i, (c, d) in enumerate(frames)]
    t0 = time.perf_counter()
    df.map_window(model, cfg, scene.K, keyframes[:1], gen, iters=args.fit, n_fixed=1)
    print(f"  map fitted to frame 0: {args.fit} iterations in {time.perf_counter() - t0:.1f} s")

    colour, depth = frames[1]
    T = poses[1]
    T_guess = poses[0]  # frame 1's start without a velocity: frame 0's pose
    lm = lm_tracker.LMConfig(lm_tol=0.0)  # every step taken

    def lm_start():  # the frame's start alone: draw the rays, linearise
        steps = lm_tracker.lm_steps(model, cfg, lm, scene.K, colour, depth, T, gen, 1)
        next(steps)
        steps.close()

    def lm_step():  # and one step: the Jacobian, the solve, the trial pose's residuals
        for _ in lm_tracker.lm_steps(model, cfg, lm, scene.K, colour, depth, T, gen, 1):
            pass

    def lm_frame():
        lm_tracker.track_lm(model, cfg, lm, scene.K, colour, depth, T_guess, gen, lm.lm_iters)

    def adam_frame():
        df.track(model, cfg, scene.K, colour, depth, T_guess, gen)

    def map_call():
        df.map_window(model, cfg, scene.K, keyframes, gen, iters=cfg.map_iters, n_fixed=1)

    def map_first():  # as frame 0's 1000 iterations: one frame, its pose held
        df.map_window(model, cfg, scene.K, keyframes[:1], gen, iters=cfg.map_iters, n_fixed=1)

    return {
        "LM start (draw + linearise)": (lm_start, 1),
        "LM start + one step": (lm_step, 1),
        f"LM tracking frame ({lm.lm_iters} steps), a step": (lm_frame, lm.lm_iters),
        f"Adam tracking frame ({cfg.track_iters} its), an it": (adam_frame, cfg.track_iters),
        f"mapping ({cfg.map_iters} its, {args.window} kf), an it": (map_call, cfg.map_iters),
        "mapping frame 0 (its pose held), an it": (map_first, cfg.map_iters),
    }


def main(argv=None, clock=time.perf_counter):
    """The command line (argv: its words, None for sys.argv's); clock() in seconds times each
    step (a test gives a fake one: a loaded machine's timings are no test of the arithmetic)."""
    here = os.path.dirname(os.path.abspath(__file__))
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="data/room0_synth")
    p.add_argument("--code", nargs="+", default=[os.path.join(here, "..", "dfslam.py")],
                   help="the dfslam.py to time (default: this checkout's); several: side by "
                        "side, their runs interleaved")
    p.add_argument("--lookup-split", type=int, default=2)
    p.add_argument("--device", default="cpu", help="cpu or cuda (a GPU: timed with synchronize)")
    p.add_argument("--fit", type=int, default=30, help="mapping iterations on frame 0 first")
    p.add_argument("--window", type=int, default=5, help="keyframes in the mapping window")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--profile", action="store_true", help="print a profile by operator")
    p.add_argument("--rows", type=int, default=18, help="operators in each profile")
    args = p.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA here")
    cuda = args.device.startswith("cuda")

    def timed(fn, count):
        """ms a count of fn(), the GPU's queue drained before and after."""
        if cuda:
            torch.cuda.synchronize()
        t0 = clock()
        fn()
        if cuda:
            torch.cuda.synchronize()
        return 1e3 * (clock() - t0) / count

    codes = [hot_path(load_code(path, f"dfslam_{k}"), args) for k, path in enumerate(args.code)]
    times = [{name: [] for name in fns} for fns in codes]
    for fns in codes:  # warm up
        for fn, _ in fns.values():
            fn()
    for _ in range(args.repeats):  # interleaved: each copy meets the machine's moods alike
        for fns, spent in zip(codes, times):
            for name, (fn, count) in fns.items():
                spent[name].append(timed(fn, count))

    several = len(codes) > 1
    print(f"\nms: the median of {args.repeats} runs (the fastest)"
          + (": copy 0 | copy 1 ... | median ratio 0 / last" if several else ""))
    names = list(codes[0])
    rows = {name: [(statistics.median(spent[name]), min(spent[name])) for spent in times]
            for name in names}
    start, both = names[0], names[1]
    rows["LM one step (the difference)"] = [(b[0] - a[0], b[1] - a[1])
                                            for a, b in zip(rows[start], rows[both])]
    for name, cells in rows.items():
        text = " | ".join(f"{med:7.1f} ({low:6.1f})" for med, low in cells)
        ratio = f"  x{cells[0][0] / cells[-1][0]:.2f}" if several else ""
        print(f"{name:44s} {text}{ratio}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    print(f"peak memory (RSS, the whole process) {peak:.2f} GiB")
    if cuda:
        gpu = torch.cuda.max_memory_allocated() / 2 ** 30
        name = torch.cuda.get_device_name()
        print(f"peak GPU memory (max_memory_allocated) {gpu:.2f} GiB, {name}")

    if args.profile:
        for k, fns in enumerate(codes):
            for name in (names[2], names[4]):  # a tracking frame, a mapping iteration
                print(f"\n## copy {k}, {name.split(',')[0]}: operators by their own time\n")
                print(profile_table(fns[name][0], args.rows, args.device))


if __name__ == "__main__":
    main()
