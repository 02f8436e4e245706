# SPDX-License-Identifier: MIT
"""Ours, composed: the one configuration we recommend for the best accuracy a CPU gives per
minute. Not DF-SLAM: dfslam.py's loop, with our Levenberg-Marquardt tracker (data/lm_tracker.py)
and our mapping switch below; everything else stays the paper's.

    python data/ours.py --scene data/tiny
    python data/ours.py --scene data/tiny --map-holes true      # mapping as the paper's Eq. (7)
    python data/ours.py --scene data/tiny --tracker adam        # the paper's Adam, our mapping

It takes every flag dfslam.py and data/lm_tracker.py take, and its own (`--help` lists them);
the scene's scene.json may set its own in "tools": {"ours": {...}, "lm_tracker": {...}}, flags
override that. It writes what dfslam.py writes, its settings and the tracker's under "tools" in
config.json. Bad input exits 2 with one line naming the file. How it was chosen (on a design
set) and what it scores where it was not chosen (a test set): the README, "What ours buys".
"""
import dataclasses
import functools
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)
import dfslam  # noqa: E402  (dfslam.py sits one folder up)
import lm_tracker  # noqa: E402  (beside this file)


# %% [markdown]
# ## Mapping without the rays that have no depth (ours)
#
# The paper's colour term, Eq. (7), is a mean over every ray drawn, and mapping draws its rays over
# the whole image: a ray whose pixel has no depth still meets the colour term, its samples spread
# from the camera to where it leaves the bound and then drawn by the map's own weights
# (`dfslam.sample_z_without_depth`, the authors' placement). No depth measures where such a ray
# ends, so its colour error is fitted at whatever surface the young map puts there; on a
# recording its pixels are the sensor's failures (glass, black, too near or too far). With
# `map_holes = False` these rays count nowhere in mapping: each window's rays are still drawn
# over the whole image, and those without depth are left out of every term, as tracking leaves
# them out, and are not sampled along the bound (`holes` of `dfslam.render_pixels`). Every
# mapping call takes it: frame 0's, the windows and their joint pose refinement.
#
# What it buys, and where it was measured: the README, "What ours buys".


# %%
@dataclasses.dataclass(frozen=True)
class OursConfig:
    # -- ours: mapping (data/ours.py)
    map_holes: bool = False  # ours: rays without depth count nowhere; true: Eq. (7)'s mean


def mapper(ours):
    """The mapping the loop calls in place of dfslam.map_keyframe: the same, with ours's
    map_holes."""
    return functools.partial(dfslam.map_keyframe, holes=ours.map_holes)


# %% [markdown]
# ## The command line: dfslam.py's, the tracker's and these settings


# %%
def main(argv=None):
    ap = dfslam.build_parser("dfslam.py's loop with ours: LM tracking, our mapping.")
    dfslam.add_flags(ap, lm_tracker.LMConfig)
    dfslam.add_flags(ap, OursConfig)
    args = vars(ap.parse_args(argv))
    lm_flags = lm_tracker.pop_fields(args, lm_tracker.LMConfig)
    ours_flags = lm_tracker.pop_fields(args, OursConfig)
    try:
        cfg, scene, out = dfslam.open_run(args)
        lm = lm_tracker.settings(scene, lm_flags)
        ours = lm_tracker.tool_settings(OursConfig, "ours", scene, ours_flags)
        tools = {"lm_tracker": dataclasses.asdict(lm), "ours": dataclasses.asdict(ours)}
        m = dfslam.run_and_save(cfg, scene, out, lm_tracker.make_tracker(lm), tools,
                                mapper(ours))
    except dfslam.InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    print(dfslam.summary(m, scene.name, out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
