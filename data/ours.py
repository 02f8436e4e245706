# SPDX-License-Identifier: MIT
"""Ours, composed: the one configuration we recommend, the lowest mean ATE / the paper's on the
design set (the README, "What ours buys"). Not DF-SLAM: dfslam.py's loop, with
- our Levenberg-Marquardt tracker (data/lm_tracker.py), its rays weighed by the sensor's depth
  noise where the scene's scene.json gives one (data/prepare_tum.py writes the Kinect's for a
  freiburg recording);
- a hidden layer in the geometry decoder, 18 -> 64 -> 1 (dfslam.py's `geo_hidden`, the paper's
  words read as a hidden layer; the authors' code: one linear layer);
- and the paper's mapping; `--map-holes false` switches to our mapping without depth-less rays
  (below), which the recommended configuration leaves off.

    python data/ours.py --scene data/tiny
    python data/ours.py --scene data/tiny --geo-hidden 0        # the authors' linear decoder
    python data/ours.py --scene data/tiny --map-holes false     # mapping without depth-less rays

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
# ## The geometry decoder: a hidden layer (ours)
#
# The paper calls its geometry decoder "a single-layer MLP with 64 channels in the hidden layer";
# the authors' code decodes the 18 geometry channels by one linear layer, 18 -> 1, and dfslam.py
# follows the code (`geo_hidden = 0`). Read as one hidden layer, 18 -> 64 -> 1 (GELU, biases:
# dfslam.py's `geo_hidden = 64`), the SDF is a small non-linear function of the 18 channels, not
# their weighted sum: 1,263 parameters more in a map of millions. Here it is the default.
#
# ## Mapping without the rays that have no depth (ours, not the default)
#
# The paper's colour term, Eq. (7), is a mean over every ray drawn, and mapping draws its rays
# over the whole image (the authors' code): a ray whose pixel has no depth still meets the colour term, its samples
# spread from the camera to where it leaves the bound and then drawn by the map's own weights
# (`dfslam.sample_z_without_depth`, the authors' placement). No depth measures where such a ray
# ends, so its colour error is fitted at whatever surface the young map puts there; on a
# recording its pixels are the sensor's failures (glass, black, too near or too far). With
# `map_holes = False` these rays count nowhere in mapping: each window's rays are still drawn
# over the whole image, and those without depth are left out of every term, as tracking leaves
# them out, and are not sampled along the bound (`holes` of `dfslam.render_pixels`). Every
# mapping call takes it: frame 0's, the windows and their joint pose refinement. The default
# keeps the paper's: with the hidden decoder it cost fr1/rpy.
#
# What each buys, and where it was measured: the README, "What ours buys".


# %%
@dataclasses.dataclass(frozen=True)
class OursConfig:
    # -- ours: mapping (data/ours.py)
    map_holes: bool = True  # paper: Eq. (7)'s mean over every ray; false: ours, none without depth


CONFIG = {"geo_hidden": 64}  # ours: dfslam.Config's fields set, under scene.json's and the flags


def mapper(ours):
    """The mapping the loop calls in place of dfslam.map_keyframe: the same, with ours's
    map_holes."""
    return functools.partial(dfslam.map_keyframe, holes=ours.map_holes)


# %% [markdown]
# ## The command line: dfslam.py's, the tracker's and these settings


# %%
def open_ours(args):
    """dfslam.open_run with ours's CONFIG where neither scene.json's config nor a flag sets the
    field -> the run's Config, Scene and output folder."""
    scene = dfslam.load_scene(args["scene"])
    unset = {k: v for k, v in CONFIG.items() if k not in scene.config}
    return dfslam.open_run({**unset, **args})


def main(argv=None):
    ap = dfslam.build_parser("dfslam.py's loop with ours: LM tracking, a hidden geometry layer.")
    dfslam.add_flags(ap, lm_tracker.LMConfig)
    dfslam.add_flags(ap, OursConfig)
    args = vars(ap.parse_args(argv))
    lm_flags = lm_tracker.pop_fields(args, lm_tracker.LMConfig)
    ours_flags = lm_tracker.pop_fields(args, OursConfig)

    def plug_ins(cfg, scene):
        lm = lm_tracker.settings(scene, lm_flags)
        ours = lm_tracker.tool_settings(OursConfig, "ours", scene, ours_flags)
        dfslam.need(isinstance(ours.map_holes, bool),
                    f"{scene.path}/scene.json's tools: ours's map_holes is true or false")
        tools = {"lm_tracker": dataclasses.asdict(lm), "ours": dataclasses.asdict(ours)}
        return lm_tracker.make_tracker(lm), mapper(ours), tools
    return lm_tracker.run_tool(open_ours, args, plug_ins)

if __name__ == "__main__":
    sys.exit(main())
