# SPDX-License-Identifier: MIT
"""DF-SLAM in one file: dictionary factor grids for neural implicit dense RGB-D SLAM.

Paper: "DF-SLAM: Dictionary Factors Representation for High-Fidelity Neural Implicit Dense Visual
SLAM System" (Wei et al., arXiv 2404.17876). Equations are numbered (1)-(12) in the order they
appear in the paper.

Included, in the paper's order, as the paper gives it and, where it is silent, as the authors'
code runs it: factor grids (multi-level basis grids tiled over the scene x a coefficient grid,
for geometry and for appearance), the decoders, TSDF-to-weight conversion, depth and
feature-integration colour rendering, the four losses, constant-velocity tracking by Adam,
windowed keyframe mapping with joint pose refinement. Where this file departs from both the
paper and the authors' code (the ranked window, the SDF bands' means, the untracked-frame rule,
a faster CPU lookup with the same values, ...), the README's "Departures" table lists each with
its reason. Then what the command needs: the scene reader (one layout: data/prepare_*.py
convert other datasets), the run's trajectory, metrics and map, and the command line.
Beside it in data/, each plugging into this file's loop or reading a run's folder through its
functions: our additions that change results (data/lm_tracker.py: Levenberg-Marquardt tracking,
depth-noise weights, a warm-up; data/blend.py: a trajectory from the refined keyframes), the
mesh and the re-rendered views (data/reconstruct.py), the figures (data/figures.py), the
evaluation that runs them (data/evaluate.py), the benchmark.
Left out: the authors' two processes (`DF_SLAM.run` in their src/DF_SLAM.py; the handshakes in
`Tracker.run` and `Mapper.run` make them strictly alternate: one loop is the same algorithm),
a GUI, custom CUDA.

Shapes: R rays, S samples per ray, C feature channels, P points, B frames, H x W image. K is the
intrinsics (fx, fy, cx, cy); measured colour and depth are `colour`, `depth` (images) or
`rgb_m`, `depth_m` (rays). Poses: camera-to-world 4x4, OpenCV axes (x right, y down, z forward).

    python dfslam.py --scene data/tiny
    python data/evaluate.py out/tiny
"""
import argparse
import dataclasses
import functools
import glob
import inspect
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

import imageio.v3 as iio
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as nnf
from scipy.spatial.transform import Rotation


# %% [markdown]
# # DF-SLAM, read beside the paper
#
# This notebook is `dfslam.py` itself, opened by Jupytext: the file is the program, and its
# `# %% [markdown]` cells are these notes. It is DF-SLAM as the paper gives it, and where the paper
# is silent, as the authors' code runs it, in the paper's order: the scene representation
# (Sec. 3.1), feature integration rendering (Sec. 3.2), the losses, tracking and mapping
# (Sec. 3.3); then what a run needs around the method: the scene reader, the trajectory, and the
# command line. Where it departs from the paper and from the authors' code, the README's
# "Departures" table lists each choice with its reason, and the cell that makes it says so; a
# faster CPU lookup with the same values sits after the loop. What is not the method lives beside
# this file in `data/`, and so does every addition of ours that changes a result
# (`lm_tracker.py`, `blend.py`).
#
# Each section opens with the paper's equations, numbered as the paper numbers them, and then the
# code; the line that computes an equation carries `# Eq. (k)`. The cells only define functions:
# run them all, then call `run` or `main` (the README's "In a notebook" shows how).
#
# | paper | equations | here |
# |---|---|---|
# | Sec. 3.1, dictionary factors | (1)-(4) | `FactorGrids`, `SceneModel`, `sdf_to_weights` |
# | Sec. 3.2, feature integration | (5)-(6) | `integrate_features`, `render_rays` |
# | Sec. 3.3, losses | (7)-(11) | `loss_terms`, `total_loss`, `frame_loss` |
# | Sec. 3.3, tracking | (12) | `const_velocity`, `track` |
# | Sec. 3.3, mapping | (11) | `select_window`, `map_window`, `slam` |
# | ours: the same lookup, faster on a CPU | | `trilinear_stacked` |
#
# Conventions: poses are camera-to-world 4 x 4 matrices in OpenCV axes (x right, y down, z
# forward); shapes in comments use `R` rays, `S` samples a ray, `C` feature channels, `P`
# points, `B` frames, `H, W` pixels.


# %% [markdown]
# ## The numbers: `Config`
#
# Every number the method uses is a field of one frozen dataclass, and each says where it comes
# from. The paper fixes the representation (six basis levels of 4, 4, 4, 2, 2, 2 channels, a
# coefficient grid of resolution 32), $tr = 6$ cm, $\beta = 10$, and the pixel and iteration
# counts; the authors' code supplies what the paper leaves out (grid sizes, sampling, loss weights,
# learning rates). A scene changes fields through its `scene.json`, a user through one flag a
# field: nothing edits the defaults.
#
# `Losses` names the five terms of the total loss of Sec. 3.3: the paper's colour, depth,
# free-space and SDF terms, with the SDF term split into a centre band and a tail, which the paper
# weighs differently "following ESLAM".


# %%
class Losses(NamedTuple):
    """The five terms of the total loss (Sec. 3.3), L_sdf split into two bands, or their
    weights lambda."""
    colour: float  # L_c
    depth: float  # L_d
    free_space: float  # L_fs
    sdf_centre: float  # L_sdf where |z - D| < centre_band tr
    sdf_tail: float  # L_sdf in the rest of the truncation region


# %%
@dataclasses.dataclass(frozen=True)
class Config:
    # -- representation (paper Sec. 3.1 and 4; the authors' FactorFields.py where it is silent)
    basis_dims: tuple = (4, 4, 4, 2, 2, 2)  # paper: channels of the 6 basis levels (18 in all)
    basis_resos: tuple = (32, 51, 70, 89, 108, 128)  # paper/authors: linearly rising, rescaled
    param_budget: int = 5_313_942  # authors: parameters per field (basis + coefficient grid)
    coeff_reso: int = 32  # paper: coefficient resolution; authors spread 32^3 cells by aspect
    freq_bands: tuple = (2.0, 3.2, 4.4, 5.6, 6.8, 8.0)  # authors: tiling frequency per level
    scene_reso_g: int = 384  # authors: finest geometry cells across the largest extent
    scene_reso_a: int = 768  # authors: finest appearance cells across the largest extent
    coeff_init_g: float = 0.05  # authors: constant initial geometry coefficients
    coeff_init_a: float = 1.0  # authors: constant initial appearance coefficients
    geo_hidden: int = 0  # authors: linear 18 -> 1; 64: the paper's words read as a hidden layer
    color_hidden: int = 128  # paper: "two-layer, 128 channels": 18 -> 128 -> 3 (authors')
    shared_grids: bool = False  # ablation (paper Tables 6-8): one grid set (geometry's) for both
    # -- rendering (Sec. 3.1-3.2, 4; sampling from the authors)
    tr: float = 0.06  # paper: truncation distance (m)
    beta: float = 10.0  # paper: sharpness of the TSDF-to-opacity map (Sec. 3.1)
    n_strat: int = 32  # authors (Replica): stratified samples over [0, strat_far * D]
    n_surf: int = 8  # authors (Replica): samples around the measured depth
    strat_far: float = 1.2  # authors: stratified samples end at 1.2 x measured depth
    surf_halfwidth: float = 1.5  # authors: surface samples span D +- 1.5 tr
    detach_color_weights: bool = True  # authors' Replica: colour leaves geometry (TUM, ScanNet: no)
    volume_rendering: bool = False  # ablation (paper Fig. 8, Tables 6-8): decode samples, composite
    # -- losses (Sec. 3.3)
    track_weights: Losses = Losses(5.0, 0.1, 10.0, 5000.0, 50.0)  # authors' tracker (Replica)
    map_weights: Losses = Losses(5.0, 0.1, 5.0, 2000.0, 10.0)  # authors' mapper (Replica)
    centre_band: float = 0.4  # authors: SDF centre band |z - D| < 0.4 tr, tail the rest of tr
    # -- tracking (Sec. 3.3; learning rates and betas from the authors)
    track_pixels: int = 2000  # paper: R_t
    track_iters: int = 8  # paper (Replica)
    track_edge: int = 75  # authors: border (px of the input, before --downscale) not tracked
    track_lr_trans: float = 0.002  # authors' lr_T (m)
    track_lr_rot: float = 0.002  # rad; the quaternion takes half: the authors' lr_R 0.001
    track_betas: tuple = (0.5, 0.999)  # authors: Adam betas for the pose
    track_outlier: float = 10.0  # authors: depth/SDF terms skip rays > 10 x median depth error
    # -- mapping (Sec. 3.3; learning rates, iterations of frame 0 and window logic from the authors)
    map_every: int = 4  # paper: map every k-th frame (each mapped frame becomes a keyframe)
    map_pixels: int = 4000  # paper: R_m, split evenly over the window
    map_iters: int = 15  # paper (Replica)
    map_iters_first: int = 1000  # authors: first frame, pose fixed, map only
    map_window: int = 20  # |W|, frames: 18 co-visible (ranked) + last + current (authors' 20: 22)
    map_lr_grid: float = 0.02  # authors: all factor grids
    map_lr_mlp: float = 0.001  # authors: both decoders
    map_lr_trans: float = 0.001  # authors: joint pose refinement, translation (m)
    map_lr_rot: float = 0.002  # rad; the quaternion takes half: the authors' 0.001
    map_betas: tuple = (0.9, 0.99)  # authors: a fresh Adam per mapping call
    joint_after: int = 4  # authors: refine window poses once more than 4 keyframes exist
    covis_pixels: int = 50  # authors: pixels back-projected to measure co-visibility
    covis_points: int = 8  # authors: points per pixel, over [covis_near D, D + covis_behind]
    covis_near: float = 0.8  # authors: the nearest point, a fraction of the measured depth
    covis_behind: float = 0.5  # authors: metres behind the measured depth
    covis_margin: int = 20  # authors: image border (px) a projection must clear
    # -- input and run
    frames: int = 0  # use the first N frames (0 = all)
    stride: int = 1  # use every k-th frame
    downscale: int = 1  # shrink images and intrinsics together by this factor
    crop_edge: int = 0  # pixels cut from every border first (authors: TUM 8, ScanNet 10)
    bound_margin: float = 1.0  # metres added around a bound estimated from the first frame
    seed: int = 0  # on a CPU, same seed and threads: same bytes (CUDA: close, not equal)
    device: str = "auto"  # auto: cuda, else cpu; mps only when named (pick_device)
    lookup_split: int = 8  # ours: batches of points in trilinear_stacked, the CPU lookup


# %% [markdown]
# ## Preliminaries: poses, rays and samples
#
# A pose is a rigid motion $\mathbf{T} \in SE(3)$. Tracking and mapping never optimise its sixteen
# entries. As the authors' code (`src/common.py`, `Tracker.run`), Adam moves a quaternion
# $q = (w, x, y, z)$, made a rotation after normalising, and the camera centre $t$ in world
# coordinates, both started at the pose to refine: every iterate is a rotation and a translation.
# A unit quaternion's $(x, y, z)$ is $\sin(\theta / 2)$ times the axis, so a rate in radians is
# halved for it. Which variables matters to Adam, whose early steps are about its rate along each
# variable whatever the gradient's size (Kingma and Ba, ICLR 2015, Sec. 2.1): a twist on the right,
# $\mathbf{T}_0 \exp(\xi^\wedge)$, moves the pose in the camera's axes, and a 2.5 cm move that lies
# 1.8 cm along its largest world axis but 2.2 cm along its largest camera axis (frames 0-1 of
# harder room 1, the README's `data/make_tiny.py` command with R = 1) is within reach of ten
# 2 mm steps in the first and not the second. Our Levenberg-Marquardt tracker
# (`data/lm_tracker.py`) steps such a twist: its steps are not Adam's.
#
# A pixel $(u, v)$ casts a ray from the camera centre $\mathbf{o}$ along $\mathbf{d}$, and the
# paper's samples on it are
#
# $$
# x_i = \mathbf{o} + z_i \mathbf{d}, \qquad i \in \{1, \ldots, N\}
# $$
#
# Here $\mathbf{d}$ is scaled so that its component along the optical axis is 1, not to unit
# length: then $z_i$ is a depth, the quantity the sensor measures, and $z_i - D(r)$ compares like
# with like at every pixel. A unit-length $\mathbf{d}$ would make $z_i$ a distance along the ray,
# longer than the depth away from the image centre.


# %%
def rigid(R, t):
    """Poses (..., 4, 4) of rotations R (..., 3, 3) and translations t (..., 3)."""
    top = torch.cat([R, t[..., None]], -1)  # (..., 3, 4)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


# %%
def quaternion_to_rotation(q):
    """Rotations (..., 3, 3) of quaternions q (..., 4) = (w, x, y, z), normalised first (as the
    authors' `cam_pose_to_matrix`, src/common.py, by pytorch3d: any nonzero q is a rotation)."""
    w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
    rows = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    return torch.stack([torch.stack(row, -1) for row in rows], -2)


def rotation_to_quaternion(R):
    """Unit quaternions (..., 4) = (w, x, y, z) of rotations R (..., 3, 3): of the four ways to
    read one off R, the best conditioned, whose largest component comes out positive (as the
    authors' `matrix_to_cam_pose`, src/common.py, by pytorch3d 0.7.1: their environment.yaml)."""
    m = R.unbind(-1)
    m = [c.unbind(-1) for c in m]  # m[j][i] = R[i, j]
    (r00, r10, r20), (r01, r11, r21), (r02, r12, r22) = m
    candidates = torch.stack([
        torch.stack([1 + r00 + r11 + r22, r21 - r12, r02 - r20, r10 - r01], -1),
        torch.stack([r21 - r12, 1 + r00 - r11 - r22, r10 + r01, r02 + r20], -1),
        torch.stack([r02 - r20, r10 + r01, 1 - r00 + r11 - r22, r21 + r12], -1),
        torch.stack([r10 - r01, r02 + r20, r21 + r12, 1 - r00 - r11 + r22], -1),
    ], -2)  # (..., 4, 4): row k is 4 q_k q, up to its scale
    k = torch.diagonal(candidates, dim1=-2, dim2=-1).argmax(-1)  # the largest 4 q_k^2
    q = candidates.gather(-2, k[..., None, None].expand(*k.shape, 1, 4))[..., 0, :]
    return q / q.norm(dim=-1, keepdim=True)


def pose_variables(T0, lr_trans, lr_rot, trainable=True):
    """What Adam moves to refine poses T0 (..., 4, 4), as the authors: a quaternion and the
    world translation, started at T0 -> their parameter groups at lr_trans (m) and lr_rot / 2
    (rad, halved for the quaternion), and a function giving the poses they stand for now."""
    q = rotation_to_quaternion(T0[..., :3, :3]).requires_grad_(trainable)
    t = T0[..., :3, 3].clone().requires_grad_(trainable)
    groups = [{"params": [t], "lr": lr_trans}, {"params": [q], "lr": lr_rot / 2}]

    def poses():
        return rigid(quaternion_to_rotation(q), t)
    return groups, poses


# %%
def orthonormalize(T):
    """T (..., 4, 4) with its rotation replaced by the nearest one, U V^T: float32 products of
    poses drift off SO(3), compounding along a sequence (the authors' quaternions are normalised
    when made matrices, by `cam_pose_to_matrix`)."""
    U, _, Vh = torch.linalg.svd(T[..., :3, :3])
    return rigid(U @ Vh, T[..., :3, 3])


def camera_directions(uv, K):
    """Directions (R, 3) through pixels uv (R, 2, float) in the camera, scaled to d_z = 1."""
    fx, fy, cx, cy = K
    u = uv[:, 0]
    v = uv[:, 1]
    x = (u - cx) / fx
    y = (v - cy) / fy
    return torch.stack([x, y, torch.ones_like(u)], -1)


def pixel_rays(uv, K, c2w):
    """Rays through integer pixels uv (R, 2) of cameras c2w (R, 4, 4); |d_z| = 1 in the camera,
    so a sample's z_val is its depth along the optical axis, like the sensor's."""
    d_cam = camera_directions(uv, K)  # (R, 3)
    rays_d = (c2w[:, :3, :3] @ d_cam[..., None])[..., 0]  # (R, 3)
    rays_o = c2w[:, :3, 3]  # (R, 3)
    return rays_o, rays_d


# %% [markdown]
# Where the $N$ samples lie follows the authors (`FactorFields.sample_point`): 32 spread evenly
# over $[0, 1.2\,D]$ and 8 over $D \pm 1.5\,tr$, around the *measured* depth $D$, each jittered
# within its interval. Pixels are drawn uniformly, with replacement: tracking's among those with
# depth, mapping's over the whole image (a ray without depth is sampled otherwise: the cell
# "Rays without depth", after Sec. 3.2's).


# %%
def sample_pixels(valid, n, valid_frac, gen, edge=0):
    """n pixels (B, n, 2) uv per image, uniform (with replacement) over valid (B, H, W), `edge`
    px clear of the border: the first valid ones among enough uniform candidates that a
    shortfall (the loss skips such rays) is vanishingly rare at valid_frac.

    Why candidates and not torch.multinomial over the valid pixels: the multinomial reads
    every pixel of every frame (B H W), this draw (2 n + 32) / valid_frac candidates a frame. Its
    shapes are fixed, so it never waits for the host either."""
    B, H, W = valid.shape
    dev = valid.device

    # 2 n + 32 valid candidates expected; under 1/128 valid, fewer (for memory's sake).
    m = math.ceil((2 * n + 32) / max(valid_frac, 1 / 128))
    u = torch.randint(edge, W - edge, (B, m), generator=gen, device=dev)
    v = torch.randint(edge, H - edge, (B, m), generator=gen, device=dev)
    frame = torch.arange(B, device=dev)[:, None]
    ok = valid[frame, v, u]  # (B, m)

    # A stable sort of "not valid" puts the valid candidates first, in the order drawn.
    invalid = (~ok).to(torch.uint8)
    first = torch.argsort(invalid, dim=-1, stable=True)[:, :n]  # (B, n)
    u = u.gather(1, first)
    v = v.gather(1, first)
    return torch.stack([u, v], -1)  # (B, n, 2)


def z_nodes(depth, *, n_strat, n_surf, far, halfwidth, tr):
    """The samples' depths before jitter (R,) -> (R, S), unsorted: n_strat evenly over
    [0, far D], then n_surf evenly over D +- halfwidth tr."""
    t_strat = torch.linspace(0, 1, n_strat, device=depth.device)
    t_surf = torch.linspace(-1, 1, n_surf, device=depth.device)
    z_strat = far * depth[:, None] * t_strat  # (R, n_strat)
    z_surf = depth[:, None] + halfwidth * tr * t_surf  # (R, n_surf)
    return torch.cat([z_strat, z_surf], -1)  # (R, S)


def sample_z(depth, *, n_strat, n_surf, far, halfwidth, tr, gen):
    """Depths of samples along each ray (R,) -> (R, S): z_nodes, sorted, each jittered uniformly
    between its neighbours' midpoints (so the order stays)."""
    nodes = z_nodes(depth, n_strat=n_strat, n_surf=n_surf, far=far, halfwidth=halfwidth, tr=tr)
    return jitter(nodes.sort(-1).values, gen)


def jitter(z, gen):
    """Sorted depths z (R, S), each redrawn uniformly between its neighbours' midpoints (the
    first and last within their half-intervals), so the order stays -> (R, S)."""
    mids = 0.5 * (z[:, 1:] + z[:, :-1])  # (R, S - 1)
    lo = torch.cat([z[:, :1], mids], -1)  # (R, S)
    hi = torch.cat([mids, z[:, -1:]], -1)  # (R, S)
    u = torch.rand(z.shape, generator=gen, device=z.device)
    return lo + (hi - lo) * u


def ray_exit(rays_o, rays_d, bound):
    """Depth (R,) at which each ray (R, 3) from inside the bound (3, 2) leaves it: the nearest
    of the faces ahead of it, one an axis."""
    t = (bound[None] - rays_o[..., None]) / rays_d[..., None]  # (R, 3, 2), +-inf where d = 0
    return t.max(-1).values.min(-1).values


def sample_pdf(bins, weights, n, gen):
    """n depths (R, n) drawn from the piecewise-constant density of weights (R, M) over the
    bins' edges (R, M + 1), by inverting its CDF (NeRF's hierarchical sampling)."""
    pdf = weights / weights.sum(-1, keepdim=True).clamp(min=1e-10)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), pdf.cumsum(-1)], -1)  # (R, M + 1)
    u = torch.rand(len(bins), n, generator=gen, device=bins.device)  # (R, n)

    above = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[-1] - 1)  # (R, n)
    below = above - 1
    c0 = cdf.gather(1, below)
    c1 = cdf.gather(1, above)
    z0 = bins.gather(1, below)
    z1 = bins.gather(1, above)
    step = torch.where(c1 - c0 < 1e-5, torch.ones_like(c0), c1 - c0)
    return z0 + (u - c0) / step * (z1 - z0)


# %% [markdown]
# ## Sec. 3.1: dictionary factors
#
# A point's feature is the element-wise product of a basis factor and a coefficient factor, each
# read by trilinear interpolation from learnable grids:
#
# $$
# f_g(x) = b_g(x) \odot c_g(x), \qquad f_a(x) = b_a(x) \odot c_a(x)
# $$
#
# Geometry ($g$) and appearance ($a$) have a set each: geometry settles sooner than colour, and one
# shared set lets the colour loss overwrite it (the paper's reason, Sec. 3.1; the
# `--shared-grids true` ablation). The basis $b$ comes from six levels of grids $B^l$ of linearly
# rising resolution, 18 channels in all; the coefficient $c$ from one coarse grid $C$ of 18
# channels over the scene's bound.
#
# Sizes: the paper's formula for the basis resolution has no reading in metres, so the authors'
# code fixes a budget of parameters instead (`FactorFields.setup_params`). The coefficient grid
# takes about $32^3$ cells, spread by the bound's aspect; the basis grids share the rest, keeping
# the linear rise. The coefficients start as a constant, the basis as the authors' separable
# cosine atoms (`init_coef`, `init_basis` and `dct_dict` in their model/FactorFields.py). With 4
# or 2 channels a level, their formula gives $p = 2$ cosines an axis: the constant, and
# $\cos(n\pi/2) = 1, 0, -1, 0$, which repeats every 4 cells (four samples a period: not smooth).
# The 4 channels take 3-D atoms 0, 2, 4, 6 of the 8 (the 2 channels 0 and 4): the constant, and
# that wave along the grid's H axis, its D axis, and both; none varies along W, which
# `grid_sample` reads as x.


# %%
def cells_by_aspect(n_cells, extent):
    """Per-axis cell counts with about n_cells cubic cells over a box (authors' N_to_reso)."""
    voxel = (np.prod(extent) / n_cells) ** (1 / 3)
    return [int(round(e / voxel)) for e in extent]


def basis_resolutions(dims, resos, n_basis_params):
    """Scale the linearly rising resolutions so the cubic basis grids hold n_basis_params."""
    unscaled = sum(c * r ** 3 for c, r in zip(dims, resos))
    scale = (n_basis_params / unscaled) ** (1 / 3)
    return [int(round(r * scale)) for r in resos]


def dct_atoms(channels, reso):
    """The authors' basis init (`dct_dict`) -> (1, C, R, R, R) over (D, H, W): `channels` of
    the p^3 separable atoms, products of cos(n k pi / p) along each axis (mean-free for k > 0,
    unit norm). p = 2 up to 7 channels, so the one non-constant 1-D atom is cos(n pi / 2) = 1,
    0, -1, 0, repeating every 4 cells. A zero basis would leave the coefficients without a gradient
    until the basis moved; the atoms give both factors one from the first step."""
    p = int(channels ** (1 / 3) + 1)  # 1-D atoms per axis
    n = torch.arange(reso)

    waves = [torch.cos(n * k * math.pi / p) for k in range(p)]
    atoms_1d = [waves[0]] + [w - w.mean() for w in waves[1:]]

    # Channel c takes the 3-D atom k, k spread evenly over the p^3 of them; k's digits in base p
    # are its frequencies along D, H, W (grid_sample's z, y, x). With p = 2 the picks are 0, 2, 4,
    # 6 (or 0, 4): even, so their W digit is 0 and none varies along x.
    picks = [part[0] for part in np.array_split(np.arange(p ** 3), channels)]
    volumes = []
    for k in picks:
        along_d = atoms_1d[k // p ** 2]
        along_h = atoms_1d[k // p % p]
        along_w = atoms_1d[k % p]
        volume = torch.einsum("i,j,k->ijk", along_d, along_h, along_w)  # (D, H, W) = (R, R, R)
        volumes.append(volume / volume.norm())
    return torch.stack(volumes)[None]  # (1, C, R, R, R)


# %% [markdown]
# ### Tiling: how a fixed budget reaches fine cells
#
# The paper does not describe this step: it is the authors' code (`grid_mapping`, `get_basis`),
# taken from Factor Fields (which the paper cites, with TensoRF, as the inspiration for its
# dictionary factors). A basis level is not stretched over the room; it is tiled. Level $l$
# repeats every $P_l$ metres, and a point reads it at its position inside its tile, counted from
# $x_{min}$, the bound's lower corner (its smallest x, y and z):
#
# $$
# b^l(x) = B^l\left(\frac{(x - x_{min}) \;\mathrm{mod}\; P_l}{P_l}\right)
# $$
#
# so the basis grids hold a dictionary of local patterns, reused in every tile, and what differs
# from place to place is carried by the coefficient grid, whose cells cover the bound once. What
# keeps the model's size fixed whatever the scene's (the paper's Fig. 7) is the budget; what tiling
# buys is how fine its cells get for that budget. The periods are set from $M$, the bound's largest
# extent: a larger bound makes every tile and every cell larger in proportion, each level repeats as
# many times across it whatever its size (the coarsest geometry level about once: its period is a
# little more than $M$), and the finest geometry level keeps about $M / 384$ metres a cell
# ($M / 768$ for appearance): 1 cm across a 3.8 m room, 10 cm across a 40 m cube. At the authors'
# room0 bound (configs/Replica/room0.yaml, $M = 11.8$ m) that level is a grid of 99 nodes repeating
# every $M \cdot 99 / 384 = 3.0$ m, cells of 3.1 cm; a dense 18-channel grid of $M / 384$ cells over
# the same bound would hold $4.3 \cdot 10^8$ parameters, about 80 times the geometry's budget. The
# price of a fixed size is resolution, which falls as the scene grows.
#
# Tiles do not join smoothly. The map jumps from 1 back to 0 at every tile border, and a basis
# grid's two end faces hold different values (its cosine atoms already do: 1, 0, -1, 0, ...), so
# $b(x)$, and with it $f$ and $s$, jump there (a test measures all three); so the SDF's normals,
# the pose gradients and the mesh can all meet a seam, which the factor-grid figure draws dashed
# (`mark_tiles` in data/figures.py).


# %%
def trilinear(grid, t, align_corners):
    """Trilinear interpolation of grid (1, C, D, H, W) at t (P, 3) = (x, y, z) in [0, 1] across
    the grid (0 and 1: its end nodes if align_corners, else its outer cell edges), border padding
    -> (P, C). The paper's lookup, as torch writes it."""
    coords = (2 * t - 1).view(1, 1, 1, -1, 3)  # grid_sample's [-1, 1]
    out = nnf.grid_sample(
        grid,
        coords,
        align_corners=align_corners,
        padding_mode="border",
    )  # (1, C, 1, 1, P)
    return out.view(grid.shape[1], -1).t()  # (P, C)


def periodic_coords(x, origin, period):
    """The authors' sawtooth map (`grid_mapping`) to [0, 1)^3 in each point's tile (P, 3): one
    small grid read again in every tile, which is how a fixed budget reaches cells of about
    M / 384."""
    return torch.remainder(x - origin, period) / period


class FactorGrids(nn.Module):
    """One set of factor grids: multi-level basis grids B^l times one coefficient grid C.
    `lookup(grid, t, align_corners)` interpolates them: `trilinear`, or a function equal to it."""

    def __init__(self, bound, dims, basis_resos, coeff_cells, periods, coeff_init, lookup):
        super().__init__()
        atoms = [dct_atoms(c, r) for c, r in zip(dims, basis_resos)]
        self.basis = nn.ParameterList(atoms)
        coeff_shape = (1, sum(dims), *coeff_cells[::-1])  # (1, C, D, H, W)
        self.coeff = nn.Parameter(torch.full(coeff_shape, coeff_init))
        self.register_buffer("bound", bound)  # (3, 2) world box
        self.register_buffer("periods", periods)  # (levels,) metres
        self.lookup = lookup

    def basis_features(self, x):
        """b(x) at world points x (P, 3) -> (P, C): each level tiles the scene with its period
        (a tile's ends are end nodes), the levels' channels side by side."""
        lo = self.bound[:, 0]
        levels = []
        for grid, period in zip(self.basis, self.periods):
            levels.append(self.lookup(grid, periodic_coords(x, lo, period), True))
        return torch.cat(levels, -1)  # (P, C)

    def coeff_features(self, x):
        """c(x) at world points x (P, 3) -> (P, C): one grid of cells over the bound, clamped
        at its faces."""
        lo = self.bound[:, 0]
        hi = self.bound[:, 1]
        return self.lookup(self.coeff, (x - lo) / (hi - lo), False)  # (P, C)

    def forward(self, x):
        """Feature f(x) = b(x) * c(x), per channel, at world points x (P, 3) -> (P, C)."""
        return self.basis_features(x) * self.coeff_features(x)


# %% [markdown]
# ### The decoders: the TSDF, Eq. (1), and colour
#
# $$
# s(x_i) = \mathrm{MLP}_g(f_g(x_i)) \tag{1}
# $$
#
# The geometry decoder turns a geometry feature into a truncated signed distance. Here $s$ is in
# units of $tr$, as in the authors' code (their `sdf_losses` compare $z + s\,tr$ with $D$, after
# ESLAM): $s = 1$ is $tr = 6$ cm or more in front of a surface, $s = 0$ on it, $s < 0$ behind
# it. The paper's Eq. (9)-(10) write it in metres, $(s - tr)^2$ and $(s + z - D)^2$; this file
# follows the code, a departure the README lists, because Eq. (2)'s $\beta = 10$ works only on
# that scale: with $s$ in metres, $\sigma(-10 s)$ stays within 0.35-0.65 across the band
# $|s| < tr$, an opacity above 0.97 at every sample of it, so no sample near a surface would be
# empty.
# Eq. (9)-(10) then compare $s$ with 1 and $s\,tr$ with a distance in metres.
#
# How many layers: the paper's "single-layer MLP with 64 channels in the hidden layer" (geometry)
# and "two-layer MLP with 128 channels" (colour) count linear layers, as the authors' configs do
# (DF_SLAM.yaml): their geometry decoder (`num_layers: 1, hidden_dim: 64`, an `MLPMixer` in
# model/FactorFields.py) is one bias-free linear layer 18 $\to$ 1, its 64 unused; their colour
# decoder (`MLPRender_Fea`) two, 18 $\to$ 128, GELU, 128 $\to$ 3 without a bias, sigmoid, which
# is $\mathrm{MLP}_a$ here. Both are the defaults. Read the other
# way, the words give a hidden layer of 64: `--geo-hidden 64` (18 $\to$ 64, GELU, $\to$ 1; the
# GELU is ours, taken from the colour decoder; the README measures the two).


# %%
class SceneModel(nn.Module):
    """Geometry and appearance factor grids with their decoders, in world coordinates."""

    def __init__(self, cfg, bound, lookup=trilinear):
        super().__init__()
        bound = torch.as_tensor(bound, dtype=torch.float32)
        extent = (bound[:, 1] - bound[:, 0]).tolist()
        n_feat = sum(cfg.basis_dims)

        # The coefficient grid takes its share of the budget; the basis grids the rest.
        cells = cells_by_aspect(cfg.coeff_reso ** 3, extent)
        n_basis = cfg.param_budget - n_feat * int(np.prod(cells))
        resos = basis_resolutions(cfg.basis_dims, cfg.basis_resos, n_basis)

        # Tiling periods (authors): with M the largest extent, level l repeats every
        #   period_l = M / (q_l * scene_reso),  q_l = freq_l / (max(freq) * max(reso)),
        # so the finest level (highest frequency, largest grid) has about M / scene_reso
        # metres a cell, and coarser levels repeat less often.
        q = torch.tensor(cfg.freq_bands) / max(resos) / max(cfg.freq_bands)  # (levels,)
        periods_g = max(extent) / (q * cfg.scene_reso_g)
        periods_a = max(extent) / (q * cfg.scene_reso_a)

        grids = functools.partial(FactorGrids, bound, cfg.basis_dims, resos, cells)
        self.geo = grids(periods_g, cfg.coeff_init_g, lookup)  # geometry
        if cfg.shared_grids:
            self.app = self.geo  # the ablation: one grid set for both
        else:
            self.app = grids(periods_a, cfg.coeff_init_a, lookup)  # appearance

        h = cfg.geo_hidden
        if h:  # the paper's words read as a hidden layer: 18 -> h -> 1
            self.geo_decoder = nn.Sequential(
                nn.Linear(n_feat, h),
                nn.GELU(),
                nn.Linear(h, 1),
            )
        else:  # the authors': one bias-free linear layer 18 -> 1
            self.geo_decoder = nn.Linear(n_feat, 1, bias=False)
        self.color_decoder = nn.Sequential(
            nn.Linear(n_feat, cfg.color_hidden),
            nn.GELU(),
            nn.Linear(cfg.color_hidden, 3, bias=False),
            nn.Sigmoid(),
        )

    def sdf(self, x):
        """s(x) = MLP_g(f_g(x)), Eq. (1): (P, 3) -> (P,)."""
        return self.geo_decoder(self.geo(x))[:, 0]  # Eq. (1)

    def sdf_and_features(self, x):
        """s(x) (P,) and the appearance features f_a(x) (P, C), one lookup when grids are shared."""
        f_g = self.geo(x)
        sdf = self.geo_decoder(f_g)[:, 0]  # Eq. (1)
        if self.app is self.geo:
            return sdf, f_g
        return sdf, self.app(x)


# %% [markdown]
# ### From the TSDF to weights and depth, Eq. (2)-(4)
#
# $$
# \sigma(x_i) = 1 - \exp\left(-\beta \cdot \mathrm{sigmoid}(-s(x_i) \cdot \beta)\right) \tag{2}
# $$
#
# $$
# w_i = \sigma(x_i) \prod_{j=1}^{i-1} \left(1 - \sigma(x_j)\right) \tag{3}
# $$
#
# $$
# \hat{D}(r) = \sum_{i=1}^{N} w_i z_i \tag{4}
# $$
#
# The paper calls $\sigma$ a volume density, but Eq. (2) makes it an opacity: the chance, between 0
# and $1 - e^{-\beta}$, that the ray ends at sample $i$, with no spacing between samples in it
# (NeRF's $1 - e^{-\sigma \delta}$ needs one; this does not). Eq. (3)'s weight is one opacity times
# the transmittances $1 - \sigma_j$ of the samples before it, so it is never negative, and the
# weights telescope: $\sum_i w_i = 1 - \prod_i (1 - \sigma_i) \leq 1$. The product runs over
# samples sorted by depth.
#
# Where the weight gathers: not at the zero crossing, but in front of it. With $\beta = 10$ the
# opacity is 0.065 at $s = 0.5$, 0.38 at $s = 0.3$, 0.70 at $s = 0.2$ and 0.99 at $s = 0$, so a
# ray's transmittance is spent before $s$ reaches 0, centimetres ($tr = 6$ cm) before the
# surface, and its weight peaks there. How far before depends on the samples' spacing: the
# opacity is a sample's, not a length's, so denser samples spend it sooner. Eq. (4)'s depth
# inherits that bias. The losses then pull against each other: Eq. (10) puts $s$'s zero on the
# measured depth $D$, while Eq. (8) wants $\sum_i w_i z_i = D$, which needs the zero as far
# behind $D$ as that bias. The fit settles between the two; the README's ray figure shows where,
# on data/tiny.


# %%
def opacity(sdf, beta):
    """A sample's opacity alpha from its TSDF, Eq. (2): (R, S) -> (R, S)."""
    return 1 - torch.exp(-beta * torch.sigmoid(-sdf * beta))  # Eq. (2)


def transmittance(alpha):
    """prod_{j<i} (1 - alpha_j) along each ray (R, S) -> (R, S); the authors' 1e-10 (their
    `FactorFields.run_network`) keeps it from reaching 0."""
    trans = torch.cumprod(1 - alpha + 1e-10, -1)  # prod over j <= i
    ones = torch.ones_like(trans[:, :1])
    return torch.cat([ones, trans[:, :-1]], -1)  # over j < i


def sdf_to_weights(sdf, beta):
    """TSDF to opacity and rendering weights, Eq. (2)-(3): (R, S) -> (R, S)."""
    alpha = opacity(sdf, beta)
    return alpha * transmittance(alpha)  # Eq. (3)


def render_depth(weights, z_vals):
    """Rendered depth D(r) = sum_i w_i z_i, Eq. (4): (R, S) -> (R,)."""
    return (weights * z_vals).sum(-1)  # Eq. (4)


# %% [markdown]
# ## Sec. 3.2: feature integration rendering, Eq. (5)-(6)
#
# $$
# f_a(r) = \sum_{i=1}^{N} w_i f_a(x_i) \tag{5}
# $$
#
# $$
# \hat{C}(r) = \mathrm{MLP}_a(f_a(r)) \tag{6}
# $$
#
# Volume rendering decodes a colour at each of a ray's $N$ samples and blends the colours; DF-SLAM
# blends the samples' appearance features with the same weights and decodes once a ray, $N$ times
# fewer runs of the colour decoder. The two agree only when $\mathrm{MLP}_a$ is linear and adds
# nothing of its own: without its GELU, its output sigmoid and its first layer's bias, since with
# $\sum_i w_i < 1$ volume rendering keeps only $\sum_i w_i$ of that bias and feature integration all
# of it, a gap of $(1 - \sum_i w_i) W_2 b_1$ (a test shows both, on bias-free decoders). The real
# decoder has all three, so they differ. The paper's Fig. 8 shows the integrated feature rendering
# colour as well, 60 % faster (its Table 6 gives the ablation's reconstruction, Tables 7-8 its
# tracking); `--volume-rendering true` runs the other. As in the authors' Replica configs
# (DF_SLAM.yaml, `weight_c_requires_grad: False`), the colour loss does not reach the weights by
# default ($w$ is detached in Eq. (5)), so colour cannot bend the geometry (with separate grids:
# `--shared-grids true` lets it); their TUM and ScanNet configs let it (tum.yaml, scannet.yaml:
# `weight_c_requires_grad: True`), and so do the scenes this repository's converters write.


# %%
def integrate_features(weights, feats):
    """Ray feature f_a(r) = sum_i w_i f_a(x_i), Eq. (5): (R, S), (R, S, C) -> (R, C)."""
    return (weights[..., None] * feats).sum(-2)  # Eq. (5)


def render_rays(model, rays_o, rays_d, z_vals, *, beta, detach_color_weights,
                volume_rendering=False):
    """Colour (R, 3), depth (R,) and samples' SDF (R, S) of rays (R, 3) sampled at z_vals (R, S).
    Detached colour weights (authors, Replica) keep the colour loss from bending geometry."""
    x = rays_o[:, None] + z_vals[..., None] * rays_d[:, None]  # (R, S, 3)
    return render_points(model, x, z_vals, beta=beta, detach_color_weights=detach_color_weights,
                         volume_rendering=volume_rendering)


def render_points(model, x, z_vals, *, beta, detach_color_weights, volume_rendering=False):
    """render_rays from the samples' world points x (R, S, 3) at depths z_vals (R, S), for a
    caller that places the points itself."""
    sdf, f_a = model.sdf_and_features(x.reshape(-1, 3))
    sdf = sdf.view(z_vals.shape)  # (R, S)
    f_a = f_a.view(*z_vals.shape, -1)  # (R, S, C)
    rgb, depth = composite(model.color_decoder, sdf, f_a, z_vals, beta=beta,
                           detach_color_weights=detach_color_weights,
                           volume_rendering=volume_rendering)
    return rgb, depth, sdf


def composite(color_decoder, sdf, f_a, z_vals, *, beta, detach_color_weights,
              volume_rendering=False):
    """Colour (R, 3) and depth (R,) of rays from their samples' SDF (R, S) and appearance
    features (R, S, C) at depths z_vals (R, S): Eq. (2)-(6)."""
    weights = sdf_to_weights(sdf, beta)
    depth = render_depth(weights, z_vals)

    w_c = weights.detach() if detach_color_weights else weights
    if volume_rendering:  # the ablation: decode every sample's colour, then composite
        rgb = integrate_features(w_c, color_decoder(f_a))
    else:
        rgb = color_decoder(integrate_features(w_c, f_a))  # Eq. (6)
    return rgb, depth


# %% [markdown]
# ### Rays without depth
#
# Eq. (7) is a mean over all the rays $R$; only Eq. (8)-(10) need a measured depth. So mapping draws
# its pixels over the whole image, with depth or without, as the authors' mapper does
# (`Mapper.optimize_mapping`), and samples a ray without depth as they do
# (`FactorFields.sample_point`): `n_strat` depths evenly from the camera to where the ray leaves the
# bound, jittered, then `n_surf` more drawn by the weights of Eq. (3) that the map gives those
# (NeRF's hierarchical sampling), so that they gather where the map already holds a surface. Such a
# ray reaches the colour term alone (its samples lie nowhere near a measured depth, so Eq. (8)-(10)
# have nothing to compare them with). Tracking draws its $R_t$ pixels among those with depth; the
# authors' tracker (`Tracker.optimize_tracking`) draws them over the image and drops those without,
# so it keeps fewer of its 2000. Only the sample *depths* are placed without a gradient, as the
# authors' sampler runs that branch under `no_grad`; the points $\mathbf{o} + z_i \mathbf{d}$ still
# move with the window's poses, so through the colour term such a ray sends gradients to those
# poses, the appearance grids and the colour decoder, and to the geometry where colour weights are
# attached (a test checks both). Two slips of their sampler are not copied: it reads those points'
# TSDF at coordinates normalised twice (`normalize_3d_coordinate`, then `get_coding` again), and it
# inverts a CDF it never normalises (`sample_pdf` in their src/common.py).


# %%
def sample_z_without_depth(model, rays_o, rays_d, *, n_strat, n_surf, beta, gen):
    """Depths of samples (R, S) along rays (R, 3) without a measured depth, placed as the
    authors' mapper places them, and like theirs under no_grad (the depths carry no gradient;
    the points o + z d built from them do): n_strat evenly from the camera to 1 cm past where
    the ray leaves the bound, jittered; then n_surf more drawn by the weights, Eq. (3), the map
    gives those."""
    with torch.no_grad():
        far = ray_exit(rays_o, rays_d, model.geo.bound) + 0.01  # (R,)
        t = torch.linspace(0, 1, n_strat, device=far.device)
        z = jitter(far[:, None] * t, gen)  # (R, n_strat)

        x = rays_o[:, None] + z[..., None] * rays_d[:, None]  # (R, n_strat, 3)
        weights = sdf_to_weights(model.sdf(x.reshape(-1, 3)).view(z.shape), beta)
        mids = 0.5 * (z[:, 1:] + z[:, :-1])  # (R, n_strat - 1), the bins' edges
        z_surf = sample_pdf(mids, weights[:, 1:-1], n_surf, gen)  # (R, n_surf)
    return torch.cat([z, z_surf], -1).sort(-1).values  # (R, S)


def render_pixels(model, cfg, rays_o, rays_d, depth_m, gen, holes=False):
    """Render rays (R, 3), sampling around the measured depth depth_m (R,) -> rgb (R, 3),
    depth (R,), sdf (R, S), z_vals (R, S). With `holes` (mapping), a ray without
    depth is sampled as sample_z_without_depth; without, its samples are meaningless (tracking
    drops such rays)."""
    z_vals = sample_z(
        depth_m,
        n_strat=cfg.n_strat,
        n_surf=cfg.n_surf,
        far=cfg.strat_far,
        halfwidth=cfg.surf_halfwidth,
        tr=cfg.tr,
        gen=gen,
    )

    no_depth = depth_m <= 0
    if holes and no_depth.any():  # the host counts them and indexes by them: it waits
        z_vals[no_depth] = sample_z_without_depth(
            model,
            rays_o[no_depth],
            rays_d[no_depth],
            n_strat=cfg.n_strat,
            n_surf=cfg.n_surf,
            beta=cfg.beta,
            gen=gen,
        )

    rgb, depth, sdf = render_rays(
        model,
        rays_o,
        rays_d,
        z_vals,
        beta=cfg.beta,
        detach_color_weights=cfg.detach_color_weights,
        volume_rendering=cfg.volume_rendering,
    )
    return rgb, depth, sdf, z_vals


# %% [markdown]
# ## Sec. 3.3: the losses, Eq. (7)-(10)
#
# For a batch $R$ of rays, $R_{vd}$ those with valid depth:
#
# $$
# \mathcal{L}_c = \frac{1}{|R|} \sum_{r \in R} \left(C(r) - \hat{C}(r)\right)^2 \tag{7}
# $$
#
# $$
# \mathcal{L}_d = \frac{1}{|R_{vd}|} \sum_{r \in R_{vd}} \left(D(r) - \hat{D}(r)\right)^2 \tag{8}
# $$
#
# $$
# \mathcal{L}_{fs} = \frac{1}{|R_{vd}|} \sum_{r \in R_{vd}} \frac{1}{|P^{fs}_r|}
# \sum_{x_i \in P^{fs}_r} \left(s(x_i) - tr\right)^2 \tag{9}
# $$
#
# $$
# \mathcal{L}_{sdf} = \frac{1}{|R_{vd}|} \sum_{r \in R_{vd}} \frac{1}{|P^{t}_r|}
# \sum_{x_i \in P^{t}_r} \left(s(x_i) + z_i - D(r)\right)^2 \tag{10}
# $$
#
# Which samples each SDF term sees is set by a sample's gap $z_i - D(r)$ to the measured surface:
#
# | samples | gap | term | target |
# |---|---|---|---|
# | free space, $P^{fs}_r$ | $< -tr$ | Eq. (9) | $s = 1$, that is $tr$ |
# | centre band of $P^t_r$ | within $\pm 0.4\,tr$ | Eq. (10), the centre weight | $s\,tr = D - z$ |
# | tail of $P^t_r$ | the rest of $\pm tr$ | Eq. (10), the tail weight | the same |
# | behind the surface | $> tr$ | none | |
#
# Eq. (9)'s target $tr$ is $s = 1$, and Eq. (10)'s residual is
# $s\,tr + z_i - D(r)$ in metres. Samples more than $tr$ behind the measured surface get no SDF
# loss: one depth reading says nothing of what lies behind it.
#
# What the code averages (`ray_mean`): each SDF term is a mean over a ray's samples in its band,
# then over the rays, as the paper writes it (the authors take one flat mean over all the batch's
# samples: `sdf_losses` in their Tracker.py and Mapper.py). Two departures from the formulas, both
# forced by the split into bands: Eq. (10) is two terms, the centre band and the tail, each with its
# own weight (the authors', and the paper's "following ESLAM", Sec. 3.3), so each takes its own
# per-ray mean where the paper has one over $P^t_r$; and each term divides by the rays that have a
# sample in its band, not by $|R_{vd}|$, so that a ray with no sample there (a centre band of
# $\pm 0.4\,tr$ can miss a ray's jittered samples) does not dilute the rest.
#
# Units, for reading `Config`'s weights: Eq. (9)'s $(s - 1)^2$ has none (the paper's
# $(s - tr)^2 / tr^2$), Eq. (10)'s residual is in metres, so its square is of the order of
# $tr^2 = 0.0036\,\mathrm{m}^2$. That is why $\lambda_{sdf} = 5000$ against $\lambda_{fs} = 10$: the
# two weights are not comparable as numbers.


# %%
def sample_masks(z_vals, depth_m, *, tr, centre_band):
    """Which samples each SDF term sees (R, S): free space (in front of the truncation region),
    centre and tail of the truncation region. Samples behind D + tr get no SDF loss."""
    gap = z_vals - depth_m[:, None]  # (R, S)
    front = gap < -tr
    centre = gap.abs() < centre_band * tr
    tail = (gap.abs() <= tr) & ~front & ~centre
    return front, centre, tail


def masked_mean(err, mask):
    """Mean of err over the entries mask keeps (0 when it keeps none): any shape -> ()."""
    return (err * mask).sum() / mask.sum().clamp(min=1)


def ray_mean(err, mask):
    """Mean over each ray's masked samples, then over the rays that have any: (R, S) -> ()."""
    count = mask.sum(-1)  # (R,)
    per_ray = (err * mask).sum(-1) / count.clamp(min=1)  # 0 for a ray without such samples
    return per_ray.sum() / (count > 0).sum().clamp(min=1)


def loss_terms(rgb, depth, sdf, z_vals, rgb_m, depth_m, seen, geo, *, tr, centre_band):
    """The losses of Eq. (7)-(10) -> Losses. rgb, rgb_m (R, 3) rendered and measured; depth,
    depth_m (R,); sdf, z_vals (R, S); seen (R,) rays the colour term sees, geo (R,) those the
    depth and SDF terms see."""
    front, centre, tail = sample_masks(z_vals, depth_m, tr=tr, centre_band=centre_band)
    front = front & geo[:, None]  # (R, S)
    centre = centre & geo[:, None]
    tail = tail & geo[:, None]

    sdf_err = (sdf * tr + z_vals - depth_m[:, None]) ** 2  # (R, S) metres^2
    colour = masked_mean(((rgb_m - rgb) ** 2).mean(-1), seen)  # Eq. (7)
    depth = masked_mean((depth_m - depth) ** 2, geo)  # Eq. (8)
    free_space = ray_mean((sdf - 1) ** 2, front)  # Eq. (9): target s = 1, i.e. tr
    sdf_centre = ray_mean(sdf_err, centre)  # Eq. (10), centre band
    sdf_tail = ray_mean(sdf_err, tail)  # Eq. (10), tail band
    return Losses(colour, depth, free_space, sdf_centre, sdf_tail)


# %% [markdown]
# ### The total loss, Eq. (11), and the rays it sees
#
# $$
# \mathcal{L} = \lambda_c \mathcal{L}_c + \lambda_d \mathcal{L}_d + \lambda_{fs} \mathcal{L}_{fs}
# + \lambda_{sdf} \mathcal{L}_{sdf} \tag{11}
# $$
#
# Tracking and mapping use the same loss with their own weights $\lambda$ (`track_weights`,
# `map_weights`: five each, $\lambda_{sdf}$ split into centre and tail). A ray whose measured
# surface point lies outside the bound is skipped by every term; a ray without depth reaches the
# colour term alone, and only in mapping (tracking never draws one). While tracking, a ray whose
# depth error exceeds 10 times the median, taken over the rays with depth inside the bound,
# skips the depth and SDF terms (the authors' rule, in `Tracker.optimize_tracking`); mapping
# keeps every ray.


# %%
def total_loss(terms, weights):
    """L = lambda_c L_c + lambda_d L_d + lambda_fs L_fs + lambda_sdf L_sdf, Eq. (11)."""
    return sum(w * term for w, term in zip(weights, terms))  # Eq. (11)


def inside_bound(x, bound):
    """Which points x (P, 3) lie inside the bound (3, 2), faces included -> (P,)."""
    return ((x >= bound[:, 0]) & (x <= bound[:, 1])).all(-1)


def rays_seen(bound, rays_o, rays_d, depth_m, depth, outlier, holes=False):
    """Which rays (R,) the terms see. `geo`, the depth and SDF terms': rays with depth whose
    measured surface point lies inside the bound (3, 2) and whose depth error against the
    rendered depth (R,) is at most `outlier` x the median over those rays. `seen`, the colour
    term's: the same rays before the outlier rule, and with `holes` (mapping) every ray without
    depth too, Eq. (7) being a mean over all rays."""
    x = rays_o + depth_m[:, None] * rays_d  # measured surface points (R, 3)
    has_depth = depth_m > 0
    inside = has_depth & inside_bound(x, bound)  # (R,)
    seen = inside | ~has_depth if holes else inside

    # The median of the inside rays' errors (the lower middle one, as torch.median), read from a
    # sorted copy at the index their count gives: no host trip.
    err = (depth_m - depth).abs()
    ranked = torch.where(inside, err, torch.inf).sort().values  # (R,), the outside ones last
    middle = ((inside.sum() - 1) // 2).clamp(min=0)
    median = ranked.gather(0, middle[None])[0]
    geo = inside & ~(err > outlier * median)  # ~(>): outlier = inf keeps every inside ray
    return seen, geo


def frame_loss(model, cfg, K, uv, c2w, rgb_m, depth_m, gen, *, weights, outlier, holes=False):
    """Eq. (11) and its terms for pixels uv (R, 2) seen from c2w (R, 4, 4), measured rgb_m
    (R, 3), depth_m (R,), on the rays rays_seen keeps (its `outlier`; `holes`: rays without
    depth reach the colour term, mapping's)."""
    rays_o, rays_d = pixel_rays(uv.float(), K, c2w)
    rgb, depth, sdf, z_vals = render_pixels(model, cfg, rays_o, rays_d, depth_m, gen, holes)
    seen, geo = rays_seen(model.geo.bound, rays_o, rays_d, depth_m, depth.detach(), outlier,
                          holes)
    terms = loss_terms(rgb, depth, sdf, z_vals, rgb_m, depth_m, seen, geo, tr=cfg.tr,
                       centre_band=cfg.centre_band)
    return total_loss(terms, weights), terms


# %% [markdown]
# ### Tracking: constant velocity, Eq. (12)
#
# $$
# \mathbf{T}_i = \mathbf{T}_{i-1} \mathbf{T}_{i-2}^{-1} \mathbf{T}_{i-1} \tag{12}
# $$
#
# Each frame's tracking starts from this guess. Why compose and not add:
# $\mathbf{T}_{i-1} \mathbf{T}_{i-2}^{-1}$ is the last motion, a rigid motion in the world frame,
# and applying it once more gives a rigid motion again. Extrapolating the matrices' entries,
# $2\mathbf{T}_{i-1} - \mathbf{T}_{i-2}$, leaves $SE(3)$: its rotation block shears and scales
# (the authors extrapolate quaternions and translations linearly, `Tracker.run`, which is close
# for small motions). Composition is exact for motion at constant velocity, which a test checks.
#
# Until two poses exist there is no velocity: frame 1 starts from frame 0's pose.


# %%
def const_velocity(T_prev, T_prev2):
    """Constant velocity, Eq. (12): T_i = T_{i-1} T_{i-2}^-1 T_{i-1}, kept on SE(3)."""
    return orthonormalize(T_prev @ torch.linalg.inv(T_prev2) @ T_prev)  # Eq. (12)


def initial_pose(poses):
    """Where tracking of the next frame starts, from the poses so far (N >= 1 of (4, 4)):
    Eq. (12) needs two earlier poses, so frame 1 starts from frame 0's."""
    if len(poses) == 1:
        return poses[-1]
    return const_velocity(poses[-1], poses[-2])


def untracked(bound, cfg, K, depth, T):
    """Why a frame with depth (H, W) cannot be tracked from the guess T (4, 4), or "" when it
    can: "no depth" clear of the border, or "out of bound": none of its measured surface
    points lies inside the map's bound (3, 2), so no term of Eq. (11) sees the frame."""
    H, W = depth.shape
    e = cfg.track_edge // cfg.downscale
    inner = depth[e:H - e, e:W - e]
    v, u = torch.nonzero(inner > 0, as_tuple=True)  # the usable pixels (P,)
    if not len(u):
        return "no depth"

    uv = torch.stack([u + e, v + e], -1).float()  # (P, 2) in the whole image
    rays_o, rays_d = pixel_rays(uv, K, T.expand(len(uv), 4, 4))
    x = rays_o + inner[v, u, None] * rays_d  # measured surface points (P, 3)
    if not inside_bound(x, bound).any():
        return "out of bound"
    return ""


# %% [markdown]
# Tracking proper (Sec. 3.3): the map is frozen and only the pose moves. Each of `track_iters`
# iterations draws $R_t = 2000$ fresh pixels with depth, clear of the image border, evaluates
# Eq. (11) with the tracking weights, and takes an Adam step; the pose kept is the one with the
# lowest loss seen, not the last (as the authors' `Tracker.run`; each loss is that iteration's own
# batch of pixels, so two losses compare different rays). The optimiser, its betas, rates and
# variables (a quaternion and a world translation: the preliminaries) are the authors'
# (`Tracker.run`). `slam` takes the tracker as a
# parameter: any function called as `track` is (`data/lm_tracker.py` has ours).


# %%
def track_steps(model, cfg, K, colour, depth, T_init, gen, iters):
    """Tracking's iterations on the frozen map, frame (H, W, 3), (H, W), from T_init (4, 4):
    yields each iteration's pose (4, 4) and its loss (), Eq. (11), before Adam's step, both
    detached; nothing when no valid depth lies clear of the border."""
    H, W = depth.shape
    e = cfg.track_edge // cfg.downscale

    usable = depth > 0
    inner = usable[e:H - e, e:W - e]
    frac = inner.float().mean().item()  # once a frame, not per iteration
    if not frac > 0:
        return

    # Adam moves the pose's variables (the preliminaries), not the matrix.
    groups, pose = pose_variables(T_init, cfg.track_lr_trans, cfg.track_lr_rot)
    opt = torch.optim.Adam(groups, betas=cfg.track_betas)

    model.requires_grad_(False)  # the map is frozen: no gradients into grids or decoders
    try:
        for _ in range(iters):
            T = pose()
            uv = sample_pixels(usable[None], cfg.track_pixels, frac, gen, edge=e)[0]  # (R, 2)
            u = uv[:, 0]
            v = uv[:, 1]
            c2w = T.expand(len(uv), 4, 4)  # (R, 4, 4)
            rgb_m = colour[v, u]  # (R, 3)
            depth_m = depth[v, u]  # (R,)
            loss, _ = frame_loss(model, cfg, K, uv, c2w, rgb_m, depth_m, gen,
                                 weights=cfg.track_weights, outlier=cfg.track_outlier)
            yield T.detach(), loss.detach()

            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        model.requires_grad_(True)


# %%
def track(model, cfg, K, colour, depth, T_init, gen, n=0):
    """Pose-only optimisation of frame n, (H, W, 3), (H, W), on the frozen map from T_init
    (4, 4), for track_iters -> the pose with the lowest loss seen (as the authors), that loss
    and the iterations run; (T_init, None, 0) when no valid depth lies clear of the border.
    The paper's tracker runs every frame alike; n is for a tracker that does not."""
    iters = cfg.track_iters
    best_loss = torch.tensor(float("inf"), device=depth.device)
    best_T = T_init

    n_steps = 0

    # Keep the lowest-loss pose, on the device: no host sync per iteration.
    for T, loss in track_steps(model, cfg, K, colour, depth, T_init, gen, iters):
        better = loss < best_loss
        best_loss = torch.where(better, loss, best_loss)
        best_T = torch.where(better, T, best_T)
        n_steps += 1

    if not n_steps:
        return T_init, None, 0
    return orthonormalize(best_T), best_loss.item(), n_steps


# %% [markdown]
# ### Mapping: keyframes and the window
#
# Every $k = 4$th frame (and the last) with any depth is mapped and then kept as a keyframe. Its
# window holds at most $|W|$ frames, as the paper has it: $|W| - 2$ co-visible earlier keyframes,
# the last keyframe, and the current frame; $R_m = 4000$ rays are spread evenly over them. Which
# keyframes count as co-visible is this file's reading: the $|W| - 2$ that see most of what the
# current frame sees, ranked. The authors' code draws them at random instead
# (`Mapper.optimize_mapping`, `keyframe_selection_method` in their configs): with its $|W| = 20$,
# up to 19 among the keyframes that overlap the current frame at all (Replica's `'overlap'`,
# `keyframe_selection_overlap`) or among all of them (TUM and ScanNet: `'global'`,
# `random_select`), plus the last two keyframes and the current frame. The README lists this as a
# departure.
#
# Why rank by co-visibility and not take the latest keyframes: mapping must correct the map where
# the current frame looks, and the frames that pin those surfaces are the ones that saw them,
# which after the camera comes back may be old. The latest keyframes would re-fit what was just
# fitted. Co-visibility is measured much as the authors do: points along 50 of the current frame's
# rays with depth, over $[0.8\,D, D + 0.5$ m$]$, and for each keyframe the share of them inside
# its image; the keyframes are projected at their poses as the windows have refined them so far
# (the authors', in `Mapper.keyframe_selection_overlap`, at `estimate_c2w_list`: as tracked, or
# for a keyframe mapped with joint refinement the pose after its own window, never a later
# window's), and the 50 are drawn among the pixels with depth (theirs: drawn, then kept if they
# have depth).


# %%
@dataclasses.dataclass
class Keyframe:
    """A mapped frame, kept in 5 bytes a pixel: colour (H, W, 3) uint8; depth (H, W) in the
    sensor's uint16 units, held in an int16 tensor (the same bits: torch's uint16 is partial);
    the pose c2w (4, 4), which later windows refine; its fraction of pixels with depth; its
    frame number in the run (-1: none given)."""
    colour: torch.Tensor
    depth: torch.Tensor
    c2w: torch.Tensor
    depth_scale: float
    valid_frac: float
    n: int = -1

    def depth_metres(self):
        """The depth (H, W) in metres: the int16 bits read back as uint16 units."""
        return (self.depth.int() & 0xFFFF).float() / self.depth_scale


def make_keyframe(colour, depth, c2w, depth_scale, n=-1):
    """A Keyframe of colour (H, W, 3) in [0, 1] and depth (H, W) in metres (exact round trip)
    of frame n."""
    colour8 = (colour * 255).round().to(torch.uint8)
    units = (depth * depth_scale).round().int()  # (H, W) in [0, 65535]
    bits = torch.where(units > 32767, units - 65536, units).to(torch.int16)
    valid_frac = (depth > 0).float().mean().item()
    return Keyframe(colour8, bits, c2w, depth_scale, valid_frac, n)


# %%
def covisible_points(frame, K, gen, *, pixels, points, near, behind):
    """Points (pixels points, 3) that stand for what the Keyframe sees: `points` along each
    of `pixels` rays with depth, over [near D, D + behind] (the authors' co-visibility test)."""
    depth = frame.depth_metres()
    uv = sample_pixels((depth > 0)[None], pixels, frame.valid_frac, gen)[0]  # (P, 2)
    c2w = frame.c2w.expand(len(uv), 4, 4)
    rays_o, rays_d = pixel_rays(uv.float(), K, c2w)
    d_m = depth[uv[:, 1], uv[:, 0], None]  # measured (P, 1)
    t = torch.linspace(0, 1, points, device=d_m.device)
    z = torch.lerp(near * d_m, d_m + behind, t)  # (P, points)
    pts = rays_o[:, None] + z[..., None] * rays_d[:, None]  # (P, points, 3)
    return pts.reshape(-1, 3)


def covisibility(points, c2w, K, H, W, margin):
    """Fraction of world points (P, 3) that land inside each camera c2w (B, 4, 4) -> (B,)."""
    fx, fy, cx, cy = K
    offsets = points[None] - c2w[:, None, :3, 3]  # (B, P, 3)
    p = offsets @ c2w[:, :3, :3]  # camera coordinates (B, P, 3)
    z = p[..., 2].clamp(min=1e-6)
    u = fx * p[..., 0] / z + cx  # (B, P)
    v = fy * p[..., 1] / z + cy
    in_front = p[..., 2] > 0
    inside_u = (u > margin) & (u < W - 1 - margin)
    inside_v = (v > margin) & (v < H - 1 - margin)
    return (in_front & inside_u & inside_v).float().mean(-1)


def select_window(overlap, size):
    """Window keyframes: the size-2 keyframes (last one excluded) that see most of the current
    frame, ranked by overlap (B,), then the last keyframe; sorted oldest first."""
    rest = overlap[:-1]
    ranked = torch.argsort(rest, descending=True, stable=True)
    ranked = ranked[:max(size - 2, 0)]  # the best size - 2
    seeing = ranked[rest[ranked] > 0]  # never one that sees nothing
    return sorted(seeing.tolist()) + [len(overlap) - 1]


def choose_window(cfg, K, keyframes, frame, gen):
    """How much of the current frame (a Keyframe) each earlier Keyframe sees (B,), and the
    window select_window takes from that: keyframe indices, oldest first."""
    pts = covisible_points(frame, K, gen, pixels=cfg.covis_pixels, points=cfg.covis_points,
                           near=cfg.covis_near, behind=cfg.covis_behind)
    H, W = frame.depth.shape
    kf_poses = torch.stack([kf.c2w for kf in keyframes])  # (B, 4, 4)

    overlap = covisibility(pts, kf_poses, K, H, W, cfg.covis_margin)
    return overlap, select_window(overlap, cfg.map_window)


# %% [markdown]
# ### Mapping: one window, optimised jointly
#
# The first frame fixes the world: its pose is held and the map alone is fitted, for 1000 iterations
# (the authors' `iters_first`, DF_SLAM.yaml). Each later window runs Eq. (11) with the mapping
# weights for `map_iters` iterations, with a fresh Adam whose rates differ for grids, decoders and
# poses (as the authors' `Mapper.optimize_mapping`). Once more than four keyframes exist, every
# window pose but the oldest moves with the map (joint refinement, from the 6th keyframe on as the
# authors' `Mapper.run`; the paper's Sec. 3.3 has it "every k frames": a departure the README
# lists); the refined poses are written back into the keyframes, where later windows start from
# them.


# %%
def map_window(model, cfg, K, frames, gen, *, iters, n_fixed, holes=True):
    """Optimise the map and the poses of the window's Keyframes (oldest first, the first n_fixed
    held) on map_pixels rays split evenly over them -> poses (B, 4, 4), the last loss. `holes`:
    rays without depth reach the colour term, Eq. (7) (False: they count nowhere, ours)."""
    colours = torch.stack([f.colour for f in frames])  # (B, H, W, 3) uint8
    depths = torch.stack([f.depth_metres() for f in frames])  # (B, H, W) metres
    c2w = torch.stack([f.c2w for f in frames])  # (B, 4, 4)

    B = len(frames)
    dev = c2w.device
    every = torch.ones_like(depths, dtype=torch.bool)  # (B, H, W): rays with depth or without

    # The poses' variables as in track; frames before n_fixed are held at c2w.
    pose_groups, pose = pose_variables(c2w, cfg.map_lr_trans, cfg.map_lr_rot,
                                       trainable=B > n_fixed)
    free = (torch.arange(B, device=dev) >= n_fixed)[:, None, None]  # (B, 1, 1)

    # A fresh Adam every call (as the authors). Shared grids are listed once.
    grids = [*model.geo.parameters(), *model.app.parameters()]
    grids = list(dict.fromkeys(grids))
    decoders = [*model.geo_decoder.parameters(), *model.color_decoder.parameters()]
    groups = [{"params": grids, "lr": cfg.map_lr_grid},
              {"params": decoders, "lr": cfg.map_lr_mlp},
              *pose_groups]
    fused = dev.type in ("cpu", "cuda")  # a step in one pass over the ~10 M parameters
    opt = torch.optim.Adam(groups, betas=cfg.map_betas, fused=fused)

    n = max(cfg.map_pixels // B, 1)  # rays a frame
    fid = torch.arange(B, device=dev).repeat_interleave(n)  # each ray's frame (R,)
    loss = torch.zeros((), device=dev)
    for _ in range(iters):
        T = torch.where(free, pose(), c2w)  # (B, 4, 4)
        uv = sample_pixels(every, n, 1.0, gen).reshape(-1, 2)  # (R, 2)
        u = uv[:, 0]
        v = uv[:, 1]
        rgb_m = colours[fid, v, u].float() / 255  # (R, 3)
        depth_m = depths[fid, v, u]  # (R,)
        loss, _ = frame_loss(model, cfg, K, uv, T[fid], rgb_m, depth_m, gen,
                             weights=cfg.map_weights, outlier=float("inf"), holes=holes)

        opt.zero_grad()
        loss.backward()
        opt.step()

    T = torch.where(free, pose(), c2w)
    return orthonormalize(T).detach(), loss.item()


# %%
def map_keyframe(model, cfg, K, keyframes, frame, gen, holes=True):
    """Map the current frame (a Keyframe) over its window, refine the window's poses from the
    (joint_after + 2)-th keyframe on, and keep the frame as a keyframe. -> its pose, the loss.
    `holes` as map_window's."""
    if not keyframes:  # the first frame: its pose is fixed, the map is learnt from scratch
        frames = [frame]
        iters = cfg.map_iters_first
        n_fixed = 1
    else:
        _, window = choose_window(cfg, K, keyframes, frame, gen)
        frames = [keyframes[k] for k in window] + [frame]
        iters = cfg.map_iters
        if len(keyframes) > cfg.joint_after:
            n_fixed = 1  # joint refinement: every window pose but the oldest moves
        else:
            n_fixed = len(frames)  # too few keyframes yet: the map alone is refined

    poses, loss = map_window(model, cfg, K, frames, gen, iters=iters, n_fixed=n_fixed,
                             holes=holes)
    for f, pose in zip(frames, poses):
        f.c2w = pose
    keyframes.append(frame)
    return poses[-1], loss


# %% [markdown]
# ### The loop
#
# Sec. 3.3 as one generator: track every frame from its constant-velocity guess, map every
# `map_every`-th and the last over its window, and report a `Step` a frame. The authors run
# tracking and mapping in two processes (`DF_SLAM.run`) that strictly alternate (the waits in
# `Tracker.run` and `Mapper.run`); one loop is the same algorithm.
# Timing, printing and files are `run`'s, further down.


# %%
class Step(NamedTuple):
    """What the loop reports for a frame: its pose (4, 4), as tracked (a keyframe's after its
    own window), the tracking and mapping losses (None: not run), the seconds each took, after
    a mapping every keyframe's pose as the windows have refined it so far, {frame number:
    (4, 4)} (None: not mapped), why the frame was not tracked (untracked's reason; "" when it
    was, or for frame 0), and the tracker's iterations."""
    pose: torch.Tensor
    track_loss: float
    map_loss: float
    track_s: float
    map_s: float
    keyframes: dict = None
    untracked: str = ""
    track_iters: int = 0


def slam(model, cfg, K, frames, T0, gen, *, n_frames, depth_scale, tracker=track,
         mapper=map_keyframe):
    """Track every frame (colour (H, W, 3), depth (H, W) from `frames`) from its constant-
    velocity guess, and map every map_every-th (and the last) over a co-visible window, keeping
    it as a keyframe. Frame 0 takes pose T0, the map's origin. A frame that cannot be tracked
    (untracked) keeps its guess, and the next starts there, without Eq. (12)'s velocity: it
    rests on two poses, and one was not tracked. `tracker` is called as `track` is, `mapper` as
    `map_keyframe`. Yields a Step a frame."""
    poses = []
    keyframes = []
    why = ""
    for n, (colour, depth) in enumerate(frames):
        t0 = time.perf_counter()
        T = T0
        track_loss = None
        iters = 0
        if n > 0:
            T = initial_pose(poses[-1:] if why else poses)  # why: the last frame's
            why = untracked(model.geo.bound, cfg, K, depth, T)

        if n > 0 and not why:
            T, track_loss, iters = tracker(model, cfg, K, colour, depth, T, gen, n)
            if track_loss is None:  # none of the drawn rays was seen
                why = "out of bound"

        t1 = time.perf_counter()
        map_loss = None
        refined = None
        is_keyframe = n % cfg.map_every == 0 or n == n_frames - 1
        if is_keyframe and bool((depth > 0).any()):
            frame = make_keyframe(colour, depth, T, depth_scale, n)
            T, map_loss = mapper(model, cfg, K, keyframes, frame, gen)
            refined = {kf.n: kf.c2w for kf in keyframes}

        poses.append(T)
        map_s = time.perf_counter() - t1
        yield Step(T, track_loss, map_loss, t1 - t0, map_s, refined, why, iters)


# %% [markdown]
# ## Speed on a CPU: the stacked-slice lookup
#
# Not part of the paper. A CPU's 3-D `grid_sample` is not vectorised, its 2-D one is (PyTorch:
# `grid_sampler_3d_cpu_impl` in aten/src/ATen/native/GridSampler.cpp is a scalar loop, the 2-D
# kernel in native/cpu/GridSamplerKernel.cpp is vectorised): stacking a grid's z-slices into one
# tall image and blending two bilinear lookups along z gives the same values (a test), faster.
# The README's Table 5 gives this build's times with it (5 keyframes). `run` hands it to the model
# on a CPU; the method above uses `trilinear`.


# %%
def trilinear_stacked(grid, t, align_corners, split):
    """The lookup `trilinear` does (tested equal; with align_corners, for t in [0, 1] only, as
    the periodic basis always is), faster on a CPU, whose 3-D sampler is not vectorised and
    2-D one is: z-slices stacked into one (D H, W) image (a view), two bilinear lookups blended
    along z. Points go in `split` batches, which the sampler runs on parallel threads: a fixed
    split, not the thread count, keeps the float sums the same on any machine. Splits 2, 4 and
    8 cost the same on 2 cores; 16 made mapping 17-33 % slower (the grids' gradient is summed
    over the batches; data/benchmark.py --lookup-split N measures it). The default, 8, leaves
    threads to use on a larger machine."""
    _, C, n_z, n_y, n_x = grid.shape  # (1, C, D, H, W)
    n = t.new_tensor([n_x, n_y, n_z])  # CPU only: no host-to-device copy

    # Positions in cells; border padding where a cell-centred lookup can leave the grid.
    if align_corners:
        pos = t * (n - 1)
    else:
        pos = (t * n - 0.5).clamp(torch.zeros_like(n), n - 1)

    # The points in `split` batches (padded to a multiple of it), one image a batch.
    P = len(t)
    pos = nnf.pad(pos, (0, 0, 0, -P % split))  # (P', 3)
    x, y, z = pos.t().reshape(3, split, -1)  # (split, P' / split) each
    z0 = z.detach().floor().clamp(max=n_z - 2)  # the slice below each point

    # Each point twice, in the slice below it and the one above, in grid_sample's units.
    rows = torch.stack([z0, z0 + 1], 1) * n_y + y[:, None]  # (split, 2, P' / split)
    u = x[:, None].expand_as(rows) * (2 / (n_x - 1)) - 1
    v = rows * (2 / (n_z * n_y - 1)) - 1
    xy = torch.stack([u, v], -1)  # (split, 2, P' / split, 2)
    image = grid.view(1, C, n_z * n_y, n_x)  # a view: no copy
    image = image.expand(split, -1, -1, -1)  # (split, C, D H, W), still a view
    values = nnf.grid_sample(image, xy, align_corners=True)  # (split, C, 2, P' / split)

    below, above = values.unbind(2)  # (split, C, P' / split) each
    blended = torch.lerp(below, above, (z - z0)[:, None])  # (split, C, P' / split)
    return blended.transpose(1, 2).reshape(-1, C)[:P]  # (P, C)


def cpu_lookup(split):
    """The stacked lookup with a fixed split, as FactorGrids calls a lookup."""
    return functools.partial(trilinear_stacked, split=split)


# %% [markdown]
# ## Data: the one scene layout
#
# `dfslam.py` reads one layout, NICE-SLAM's Replica folders: `results/frame*.jpg|png` and
# `depth*.png`, an optional `traj.txt` of ground-truth camera-to-world poses, `timestamps.txt`, and
# `scene.json` with the camera, the bound and `Config` overrides. Other datasets are converted to
# it once (`data/prepare_tum.py`, `data/prepare_scannet.py`), so their quirks stay out of the
# method. Bad input raises `InputError`, which `main` prints as one line naming the file.


# %%
REPLICA_CAMERA = dict(  # NICE-SLAM's Replica renders (the authors' configs/Replica/replica.yaml)
    H=680,
    W=1200,
    fx=600.0,
    fy=600.0,
    cx=599.5,
    cy=339.5,
    depth_scale=6553.5,
)


class InputError(Exception):
    """Bad input: main prints the message (naming the file) and exits with status 2."""


def need(ok, message):
    """Raise InputError(message) unless ok."""
    if not ok:
        raise InputError(message)


class Scene(NamedTuple):
    """A sequence on disk. poses (N, 4, 4): ground-truth camera-to-world, OpenCV axes, NaN where
    unknown, or None; H, W, K = (fx, fy, cx, cy): the frames read_frame returns."""
    name: str
    colour_paths: list
    depth_paths: list
    timestamps: list  # traj_est.txt's first column: timestamps.txt, else the frame index
    poses: np.ndarray
    H: int
    W: int
    K: tuple
    depth_scale: float  # depth png units per metre
    bound: np.ndarray  # (3, 2) metres, or None: prepare_scene estimates one
    config: dict  # Config overrides, from scene.json
    gt_mesh: str = None
    crop: int = 0
    downscale: int = 1
    path: str = ""  # the scene's folder
    tools: dict = None  # scene.json's settings of the tools in data/, {tool: {name: value}}


# %%
def read_table(path, dtype=float):
    """A text table ('#' lines are comments) -> (N, columns), its errors naming the file."""
    try:
        return np.loadtxt(path, dtype, ndmin=2)
    except (ValueError, OSError) as e:
        raise InputError(f"{path}: {e}") from None


def read_poses(path, n):
    """traj.txt's camera-to-world 4x4s (n, 4, 4), a row of NaN where unknown, or None."""
    if not os.path.exists(path):
        return None
    poses = read_table(path)
    need(poses.shape[1] == 16 and len(poses) >= n,
         f"{path}: {len(poses)} lines of {poses.shape[1]} numbers for {n} frames (want 16 a line)")
    return poses[:n].reshape(-1, 4, 4)


def read_timestamps(path, n):
    """timestamps.txt's first column (n strings), or the frame indices 0..n-1."""
    if not os.path.exists(path):
        return list(range(n))
    stamps = list(read_table(path, str)[:n, 0])
    need(len(stamps) == n, f"{path}: {len(stamps)} lines for {n} frames")
    return stamps


def read_meta(path):
    """scene.json as a dict (camera, 'bound' as (3, 2), 'config'), or {} without one."""
    if not os.path.exists(path):
        return {}
    try:
        meta = json.loads(Path(path).read_text())
        if "bound" in meta:
            meta["bound"] = np.array(meta["bound"], float).reshape(3, 2)
    except (ValueError, TypeError) as e:
        raise InputError(f"{path}: not JSON, or 'bound' is not [[xmin, xmax], [ymin, ymax], "
                         f"[zmin, zmax]] ({e})") from None

    extra = sorted(set(meta) - {*REPLICA_CAMERA, "bound", "config", "tools"})
    need(not extra, f"{path}: keys are {list(REPLICA_CAMERA)}, 'bound', 'config' and 'tools', "
         f"not {extra}")
    return meta


# %%
def load_scene(path):
    """results/frame*.{png,jpg} and depth*.png, optional traj.txt (a camera-to-world 4x4 a line),
    timestamps.txt, scene.json (camera, bound, Config overrides) and mesh_gt.ply."""
    need(os.path.isdir(path), f"{path}: no such folder")
    results = os.path.join(path, "results")
    need(os.path.isdir(results), f"{path}: no results/ folder (convert TUM RGB-D or ScanNet "
         "with data/prepare_tum.py or data/prepare_scannet.py first)")

    jpg = glob.glob(os.path.join(results, "frame*.jpg"))
    png = glob.glob(os.path.join(results, "frame*.png"))
    colour = sorted(jpg + png)
    depth = sorted(glob.glob(os.path.join(results, "depth*.png")))
    n = len(colour)
    need(n and n == len(depth), f"{results}: {n} colour and {len(depth)} depth frames")

    meta = read_meta(os.path.join(path, "scene.json"))
    cam = {**REPLICA_CAMERA, **meta}
    mesh = os.path.join(path, "mesh_gt.ply")
    return Scene(
        name=os.path.basename(os.path.normpath(path)),
        colour_paths=colour,
        depth_paths=depth,
        timestamps=read_timestamps(os.path.join(path, "timestamps.txt"), n),
        poses=read_poses(os.path.join(path, "traj.txt"), n),
        H=int(cam["H"]),
        W=int(cam["W"]),
        K=tuple(float(cam[k]) for k in ("fx", "fy", "cx", "cy")),
        depth_scale=float(cam["depth_scale"]),
        bound=meta.get("bound"),
        config=meta.get("config", {}),
        gt_mesh=mesh if os.path.exists(mesh) else None,
        path=path,
        tools=meta.get("tools", {}),
    )


def frame_ids(cfg, scene):
    """Indices of the frames a run uses: every stride-th, the first `frames` of them."""
    ids = list(range(0, len(scene.colour_paths), cfg.stride))
    return ids[:cfg.frames or None]


# %% [markdown]
# Reading and preparing a scene. Frames are read one at a time; crop and downscale change the
# intrinsics with the images, and a downscaled depth pixel is its block's middle reading, or none
# where the block has a hole. Without a given bound, the map's box comes from frame 0's depth
# plus a margin.


# %%
def pixel_blocks(image, crop, s, H, W):
    """The s x s blocks of an image (H s + 2 crop, W s + 2 crop, ...) -> (H, W, s, s, channels)."""
    inner = image[crop:crop + H * s, crop:crop + W * s]
    return inner.reshape(H, s, W, s, -1).swapaxes(1, 2)


def read_frame(scene, i):
    """Colour (H, W, 3) in [0, 1] and depth (H, W) in metres of frame i, float32 tensors, cropped;
    then s x s blocks averaged (colour) or, depth, the block's middle value where all are valid."""
    colour_path = scene.colour_paths[i]
    try:
        colour = iio.imread(colour_path)[..., :3]
        depth = iio.imread(scene.depth_paths[i])
    except Exception as e:  # imageio raises many kinds; name the file, not the library
        raise InputError(f"{colour_path} / {scene.depth_paths[i]}: unreadable ({e})")

    colour = colour.astype(np.float32) / 255
    depth = depth.astype(np.float32) / scene.depth_scale

    e = scene.crop
    s = scene.downscale
    H, W = scene.H, scene.W
    inner = (np.array(depth.shape) - 2 * e) // s
    need(colour.shape[:2] == depth.shape and (inner == (H, W)).all(),
         f"{colour_path}: colour {colour.shape[:2]} and depth {depth.shape} do not match the "
         f"camera's {H}x{W}")

    d = pixel_blocks(depth, e, s, H, W).reshape(H, W, -1)  # (H, W, s s)
    middle = np.sort(d, -1)[..., s * s // 2]
    depth = np.where(d.min(-1) > 0, middle, 0)  # a block with a hole has no depth
    colour = pixel_blocks(colour, e, s, H, W).mean((2, 3))
    return torch.from_numpy(colour), torch.from_numpy(depth)


# %%
def estimate_bound(depth, K, T0, margin):
    """A box (3, 2) around the camera and frame 0's back-projected depth (H, W), plus margin m."""
    v, u = torch.nonzero(depth > 0, as_tuple=True)
    c2w = torch.tensor(T0, dtype=torch.float32).expand(len(u), 4, 4)
    uv = torch.stack([u, v], -1).float()
    rays_o, rays_d = pixel_rays(uv, K, c2w)
    surface = rays_o + depth[v, u, None] * rays_d  # (P, 3)
    pts = torch.cat([rays_o[:1], surface]).numpy()  # and the camera

    lo = pts.min(0) - margin
    hi = pts.max(0) + margin
    bound = np.stack([lo, hi], 1).astype(np.float64)  # float32 would print -2.180000066757202
    return bound.round(2)  # to the cm, so that the printed bound is the one used


def prepare_scene(scene, cfg, log=print):
    """Apply cfg's crop and downscale to the camera, check the first frame and its pose, and
    estimate a bound when there is none: frame 0's back-projected depth plus a margin."""
    e = cfg.crop_edge
    s = cfg.downscale
    fx, fy, cx, cy = scene.K
    c = (s - 1) / 2  # a block's centre, in pixels right of and below its first pixel
    cx = (cx - e - c) / s
    cy = (cy - e - c) / s
    K = (fx / s, fy / s, cx, cy)
    H = (scene.H - 2 * e) // s
    W = (scene.W - 2 * e) // s

    scene = scene._replace(crop=e, downscale=s, H=H, W=W, K=K)

    name = scene.name
    ids = frame_ids(cfg, scene)
    need(2 * (cfg.track_edge // s) < min(H, W), f"{name}: track_edge {cfg.track_edge} leaves "
         f"no pixels of the {W}x{H} frames to track (set --track-edge)")
    need(ids, f"{name}: no frames (frames={cfg.frames}, stride={cfg.stride})")
    depth = read_frame(scene, ids[0])[1]
    need((depth > 0).any(), f"{scene.depth_paths[ids[0]]}: no valid depth in the first frame")
    T0 = np.eye(4) if scene.poses is None else scene.poses[ids[0]]
    need(np.isfinite(T0).all(), f"{name}: the first frame's ground-truth pose is not finite")

    if scene.bound is None:
        scene = scene._replace(bound=estimate_bound(depth, K, T0, cfg.bound_margin))
        log(f"{name}: no bound given; estimated {scene.bound.tolist()} from the first frame's "
            f"depth + {cfg.bound_margin} m; surfaces outside it are never mapped, so if the "
            f"camera turns away, set 'bound' in scene.json")
    camera = T0[:3, 3]
    inside = (scene.bound[:, 0] < camera) & (camera < scene.bound[:, 1])
    need(inside.all(), f"{name}: the bound {scene.bound.tolist()} does not contain the first "
         f"camera at {camera.round(3).tolist()}")
    return scene


# %% [markdown]
# ## The trajectory: ATE, TUM files and the per-frame log
#
# The ATE RMSE aligns the estimated camera centres to the ground truth by a rotation and a
# translation (Horn's method, no scale, as `evo_ape -a`), then takes the root of the mean squared
# distance. Trajectories are written in TUM's format, scalar-last quaternions.


# %%
def align_rigid(src, dst):
    """R, t minimising sum |R src + t - dst|^2 over (N, 3), no scale (Horn; as evo_ape -a)."""
    mu_s = src.mean(0)
    mu_d = dst.mean(0)
    U, _, Vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s))
    flip = np.sign(np.linalg.det(U @ Vt))  # -1 would make a reflection: a rotation instead
    R = U @ np.diag([1.0, 1.0, flip]) @ Vt
    return R, mu_d - R @ mu_s


def aligned_errors(est_t, gt_t):
    """Each camera's distance (cm) from the ground truth (N, 3) after rigid alignment, (N,)."""
    R, t = align_rigid(est_t, gt_t)
    return 100 * np.linalg.norm(est_t @ R.T + t - gt_t, axis=1)


def ate(est_t, gt_t):
    """ATE of camera positions (N, 3) after rigid alignment, in cm."""
    err = aligned_errors(est_t, gt_t)
    return {
        "ate_rmse_cm": float(np.sqrt((err ** 2).mean())),
        "ate_mean_cm": float(err.mean()),
        "ate_median_cm": float(np.median(err)),
        "ate_max_cm": float(err.max()),
    }


def tum_line(stamp, c2w):
    """One TUM trajectory line 'timestamp tx ty tz qx qy qz qw' (scalar last, qw >= 0)."""
    q = Rotation.from_matrix(c2w[:3, :3]).as_quat()
    if q[3] < 0:
        q = -q
    numbers = [*c2w[:3, 3], *q]
    return f"{stamp} " + " ".join(f"{x:.9f}" for x in numbers)


# %%
def step_line(n, step, dist_cm):
    """One line of steps.txt: the frame, the tracking and mapping losses and ms, |t - t_gt| in
    cm (nan: not run, or no ground truth)."""
    numbers = [step.track_loss, 1e3 * step.track_s, step.map_loss, 1e3 * step.map_s, dist_cm]
    numbers = [np.nan if x is None else x for x in numbers]
    return f"{n} " + " ".join(f"{x:.6g}" for x in numbers)


STEPS_HEADER = "# frame track_loss track_ms map_loss map_ms dist_cm\n"


# %% [markdown]
# ## Running a scene
#
# `run` is the loop with what a user needs around it: the device, the model, a line printed a
# frame, and `traj_est.txt` and `steps.txt` written frame by frame, so that an interrupted run
# keeps what it did. The trajectory is the authors' evaluated one (`estimate_c2w_list`, which
# their src/tools/eval_ate.py scores): each frame as tracked, a keyframe's pose after its own
# window (`Mapper.run` writes that one back; later windows refine the keyframes' poses, which go
# to `map.pt`, not to the trajectory).


# %%
def loop_operations(device):
    """The operations of the loop a backend most likely lacks, each run once on tiny tensors on
    `device` -> the name of the first that fails, or "" when all run."""
    grid = torch.rand(1, 2, 3, 3, 3, device=device, requires_grad=True)
    t = torch.rand(5, 3, device=device)
    x = torch.rand(4, 4, device=device) + 4 * torch.eye(4, device=device)

    def backward(grid, t):
        trilinear(grid, t, True).sum().backward()

    probes = [
        ("3-D grid_sample", trilinear, (grid, t, True)),
        ("3-D grid_sample's backward", backward, (grid, t)),
        ("cumprod", torch.cumprod, (x, -1)),
        ("searchsorted", torch.searchsorted, (x.cumsum(-1), x)),
        ("linalg.svd", torch.linalg.svd, (x,)),
        ("linalg.inv", torch.linalg.inv, (x,)),
    ]
    for name, op, args in probes:
        try:
            op(*args)
        except (RuntimeError, NotImplementedError):
            return name
    return ""


def pick_device(name):
    """The device named, or for 'auto' cuda if available, else the cpu. MPS only when asked,
    and only if loop_operations all run there (one line naming the missing one, else)."""
    mps = getattr(torch.backends, "mps", None)
    available = {
        "cuda": torch.cuda.is_available(),
        "mps": mps is not None and mps.is_available(),
        "cpu": True,
    }
    have = [k for k, ok in available.items() if ok]
    if name == "auto":
        name = "cuda" if available["cuda"] else "cpu"
    kind = name.split(":")[0]
    need(available.get(kind), f"--device {name}: not available here (have {have})")
    if kind == "mps":
        missing = loop_operations(torch.device(name))
        need(not missing, f"--device mps: torch {torch.__version__} lacks {missing} on MPS; "
                          "a newer torch may have it, or use --device cpu")
    return torch.device(name)


def scene_model(cfg, bound, device):
    """A SceneModel over bound (3, 2) on device, with the lookup a run there uses: on a CPU the
    stacked one (the same values, faster), elsewhere the paper's trilinear."""
    lookup = trilinear
    if device.type == "cpu":
        lookup = cpu_lookup(cfg.lookup_split)
    return SceneModel(cfg, bound, lookup).to(device)


def show_loss(loss, none="-"):
    """A loss as the per-frame line prints it, or `none` for a step that did not run."""
    if loss is None:
        return none
    return f"{loss:.5f}"


def clock(seconds):
    """A duration as h:mm:ss, or m:ss under an hour."""
    minutes, s = divmod(round(seconds), 60)
    hours, m = divmod(minutes, 60)
    if hours:
        return f"{hours}:{m:02d}:{s:02d}"
    return f"{m}:{s:02d}"


def frame_line(n, n_frames, step, dist_cm, left_s):
    """The line printed for frame n (0-based), with the time the run has left (s)."""
    track = show_loss(step.track_loss, step.untracked or "-")  # frame 0: the origin, "-"
    return (f"frame {n + 1:4d}/{n_frames}  track {track:>8} ({1e3 * step.track_s:4.0f} ms)"
            f"  map {show_loss(step.map_loss):>7} ({1e3 * step.map_s:5.0f} ms)"
            f"  |t - t_gt| {dist_cm:5.2f} cm  {clock(left_s):>7} left")


# %%
def out_of_bound_warning(n, bound):
    """What run says, once, when frame n (0-based) sees nothing inside the bound (3, 2)."""
    box = np.asarray(bound).round(3).tolist()
    return (f"warning: frame {n + 1} sees no surface inside the bound {box}: it keeps its "
            f"guess, as will every frame that looks outside it. The bound is scene.json's "
            f"'bound', or without one the box around frame 0's depth (--bound-margin): set "
            f"one that holds the whole scene")


def write_traj(path, scene, ids, poses):
    """A trajectory of frames ids, poses (N, 4, 4), in TUM's format with their timestamps."""
    with open(path, "w") as f:
        for i, pose in zip(ids, poses):
            f.write(tum_line(scene.timestamps[i], pose) + "\n")


def write_traj_gt(path, scene, ids):
    """traj_gt.txt beside traj_est.txt: the frames with finite ground truth -> their mask (N,)."""
    gt = scene.poses[ids]

    ok = np.isfinite(gt).all((1, 2))
    write_traj(path, scene, np.array(ids)[ok], gt[ok])
    return ok


def device_frames(scene, ids, device):
    """Colour (H, W, 3) and depth (H, W) of each frame in ids, read one at a time, on device."""
    for i in ids:
        colour, depth = read_frame(scene, i)
        yield colour.to(device), depth.to(device)


def speed_metrics(cfg, steps, wall):
    """ms per tracking and mapping iteration and frames per second of a run's Steps."""
    track_s = sum(step.track_s for step in steps)
    map_s = sum(step.map_s for step in steps)

    track_n = sum(step.track_iters for step in steps)
    map_n = 0
    for n, step in enumerate(steps):
        if step.map_loss is not None:
            map_n += cfg.map_iters_first if n == 0 else cfg.map_iters

    return {
        "wall_s": wall,
        "fps": len(steps) / wall,
        "track_ms_per_iter": 1e3 * track_s / max(track_n, 1),
        "map_ms_per_iter": 1e3 * map_s / max(map_n, 1),
    }


class Run(NamedTuple):
    """What run returns: the metrics (dict), the model, the poses as tracked (N, 4, 4), numpy,
    and the keyframes' poses as the windows left them, {frame number: (4, 4)}."""
    metrics: dict
    model: nn.Module
    poses: np.ndarray
    keyframes: dict


# %%
def run(cfg, scene, out_dir, log=print, tracker=track, mapper=map_keyframe):
    """The SLAM loop over a prepared scene, tracking with `tracker` and mapping with `mapper`
    (the paper's by default), writing traj_est.txt and steps.txt (a line a frame, flushed: an
    interrupted run keeps what it did) and printing a line a frame -> Run, its metrics with the
    ATE where there is ground truth."""
    device = pick_device(cfg.device)
    ids = frame_ids(cfg, scene)
    torch.manual_seed(cfg.seed)  # the decoders' initialisation
    gen = torch.Generator(device).manual_seed(cfg.seed)
    model = scene_model(cfg, scene.bound, device)

    n_params = sum(p.numel() for p in model.parameters())
    log(f"{scene.name}: {len(ids)} frames, {scene.W}x{scene.H}, {device}, {n_params:,} parameters;"
        f" frame 1 is mapped {cfg.map_iters_first} iterations first")

    gt = None if scene.poses is None else scene.poses[ids]
    T0 = np.eye(4) if gt is None else gt[0]
    T0 = torch.tensor(T0, dtype=torch.float32, device=device)
    frames = device_frames(scene, ids, device)
    steps = slam(model, cfg, scene.K, frames, T0, gen, n_frames=len(ids),
                 depth_scale=scene.depth_scale, tracker=tracker, mapper=mapper)

    tracked = []
    done = []
    keyframes = {}
    warned = False
    start = time.perf_counter()

    os.makedirs(out_dir, exist_ok=True)
    traj = open(os.path.join(out_dir, "traj_est.txt"), "w")
    lines = open(os.path.join(out_dir, "steps.txt"), "w")
    lines.write(STEPS_HEADER)
    with traj, lines:
        for n, step in enumerate(steps):
            tracked.append(step.pose.cpu().double().numpy())
            done.append(step)
            if step.keyframes is not None:
                keyframes = step.keyframes

            dist = np.nan
            if gt is not None:
                dist = 100 * np.linalg.norm(tracked[-1][:3, 3] - gt[n, :3, 3])

            traj.write(tum_line(scene.timestamps[ids[n]], tracked[-1]) + "\n")
            lines.write(step_line(n, step, dist) + "\n")
            traj.flush()  # an interrupted run keeps what it did
            lines.flush()

            # The time left, at the mean pace so far (frame 0's long first mapping included).
            pace = (time.perf_counter() - start) / (n + 1)
            log(frame_line(n, len(ids), step, dist, pace * (len(ids) - n - 1)))
            if step.untracked == "out of bound" and not warned:  # once a run
                log(out_of_bound_warning(n, scene.bound))
                warned = True

    tracked = np.stack(tracked)
    refined = {n: T.cpu().double().numpy() for n, T in keyframes.items()}
    metrics = {"n_frames": len(ids), "n_params": n_params, "n_params_2e20": n_params / 2 ** 20}
    metrics.update(speed_metrics(cfg, done, time.perf_counter() - start))
    if gt is not None:  # traj_gt.txt and the ATE over the frames with finite ground truth
        ok = write_traj_gt(os.path.join(out_dir, "traj_gt.txt"), scene, ids)
        metrics.update(ate(tracked[ok, :3, 3], gt[ok, :3, 3]))
    return Run(metrics, model, tracked, refined)


# %% [markdown]
# ## The command line
#
# One flag a `Config` field, its comment as the help; `scene.json`'s `config` sets fields, flags
# override that. `main` runs a scene and writes the metrics and the map, from which
# `data/evaluate.py` reconstructs, evaluates and draws; bad input exits with status 2 and one
# line. A tool beside this file (`data/lm_tracker.py`) adds its own settings' flags to the same
# parser and runs the same loop with its tracker. The last cell runs `main` only when Python
# runs this file as a program, not when a notebook kernel runs the cells.


# %%
def field_notes(cls):
    """Each field's comment and section (the `# -- section (sources)` line above it) of the
    dataclass cls, for its flag's help -> two dicts by field name; {} where the source is not at
    hand (a cell pasted into a notebook, or a class made by exec)."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}, {}

    notes = {}
    sections = {}
    section = None

    for line in source.splitlines():
        line = line.strip()
        if line.startswith("# -- "):
            section = line[len("# -- "):]
        elif " = " in line and "# " in line:
            name = line.split(":")[0]
            notes[name] = line.split("# ", 1)[1]
            sections[name] = section
    return notes, sections


def parse_bool(text):
    """'true' or 'false', any case (anything else: ValueError, which argparse reports)."""
    return ("false", "true").index(text.lower()) == 1


def flag_kwargs(default):
    """argparse keywords for a Config field from its default's type."""
    if isinstance(default, bool):
        return {"type": parse_bool}
    if isinstance(default, Losses):
        return {"type": float, "nargs": 5, "metavar": default._fields}
    if isinstance(default, tuple):
        return {"type": type(default[0]), "nargs": "+"}
    return {"type": type(default)}


def add_flags(ap, cls):
    """One flag per field of the dataclass cls, its comment as help, in a group for each of its
    sections."""
    notes, sections = field_notes(cls)
    groups = {}
    for f in dataclasses.fields(cls):
        title = sections.get(f.name) or "settings"
        if title not in groups:
            groups[title] = ap.add_argument_group(title)
        groups[title].add_argument(
            "--" + f.name.replace("_", "-"),
            dest=f.name,
            default=argparse.SUPPRESS,
            help=f"{notes.get(f.name, '')} [default {f.default}]",
            **flag_kwargs(f.default),
        )


def build_parser(description="DF-SLAM, one file: track and map an RGB-D scene."):
    """--scene, --out, and one flag per Config field (add_flags)."""
    ap = argparse.ArgumentParser(
        description=description,
        usage="%(prog)s --scene DIR [--out DIR] [the flags below, each a setting]",
    )

    ap.add_argument("--scene", required=True, help="scene folder (results/, scene.json, ...)")
    ap.add_argument("--out", help="output folder (default out/<scene name>)")
    add_flags(ap, Config)
    return ap


# %%
def field_value(default, value):
    """A value for a Config field from JSON: lists become tuples; loss weights may be a list of
    five or a dict of the ones to change ({"sdf_centre": 6000})."""
    if isinstance(value, dict):
        return default._replace(**value)
    if isinstance(default, Losses):
        return Losses(*value)
    if isinstance(value, list):
        return tuple(value)
    return value


def as_settings(cls, values, source):
    """An instance of the frozen dataclass cls from a dict of field values (see field_value)."""
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(defaults))

    need(not unknown, f"{source}: unknown key(s) {unknown} (from another version of the code? "
         f"then run the scene again)")

    try:
        fields = {k: field_value(defaults[k], v) for k, v in values.items()}
        return cls(**fields)
    except (TypeError, ValueError) as e:
        raise InputError(f"{source}: {e}") from None


def as_config(values, source="config"):
    """A Config from a dict of field values (see field_value)."""
    cfg = as_settings(Config, values, source)
    need(len(cfg.basis_dims) == len(cfg.basis_resos) == len(cfg.freq_bands),
         f"{source}: basis_dims, basis_resos and freq_bands: one value a level")
    return cfg


def save_map(path, cfg, result):
    """map.pt: the map and decoders (state_dict), the poses as tracked (N, 4, 4), the keyframes'
    frame numbers (K,) and refined poses (K, 4, 4), and the run's Config, as plain tensors and a
    string, so torch.load(path, weights_only=True) reads it. result: run's Run."""
    ids = sorted(result.keyframes)
    saved = {
        "state": result.model.state_dict(),
        "poses": torch.as_tensor(result.poses),
        "keyframe_ids": torch.tensor(ids, dtype=torch.long),
        "keyframe_poses": torch.as_tensor(np.array([result.keyframes[k] for k in ids])),
        "config": json.dumps(dataclasses.asdict(cfg)),
    }
    torch.save(saved, path)


# %%
def summary(m, name, out):
    """The closing lines: the ATE (with ground truth), then speed and size, and where the mesh,
    the re-rendered views and the figures come from."""
    speed = (f"  tracking {m['track_ms_per_iter']:.1f} ms/iter, mapping "
             f"{m['map_ms_per_iter']:.1f} ms/iter, {m['fps']:.2f} frames/s, "
             f"{m['wall_s']:.1f} s the loop")
    size = (f"  {m['n_params']:,} parameters ({m['n_params_2e20']:.2f} x 2^20, "
            f"the paper's Table 5 'MB')")

    lines = ["", speed, size]
    if "ate_rmse_cm" in m:
        ate_line = f"  {name}: ATE RMSE {m['ate_rmse_cm']:.3f} cm (traj_est.txt, as tracked)"
        lines.insert(1, ate_line)
    lines.append(f"  written to {out}/; the mesh, re-rendered views and figures: "
                 f"python data/evaluate.py {out}")
    return "\n".join(lines)


def write_json(path, value):
    """value as indented JSON at path (metrics.json, config.json)."""
    with open(path, "w") as f:
        json.dump(value, f, indent=1)


# %%
def open_run(args):
    """The parsed flags (a dict: scene, out, Config fields) -> the run's Config, its prepared
    Scene and its output folder (run_and_save makes it)."""
    scene_dir = args.pop("scene")
    out = args.pop("out", None)

    scene = load_scene(scene_dir)
    cfg = as_config({**scene.config, **args}, f"{scene_dir}/scene.json")
    scene = prepare_scene(scene, cfg)

    out = out or os.path.join("out", scene.name)
    return cfg, scene, out


def run_and_save(cfg, scene, out, tracker=track, tools=None, mapper=map_keyframe):
    """config.json (cfg, and the settings of the tools that run, {name: dict}), then run, then
    metrics.json and map.pt -> the metrics."""
    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, "config.json"), {**dataclasses.asdict(cfg), "tools": tools or {}})

    result = run(cfg, scene, out, tracker=tracker, mapper=mapper)

    result.metrics["scene"] = os.path.abspath(scene.path)  # for the tools in data/
    write_json(os.path.join(out, "metrics.json"), result.metrics)
    save_map(os.path.join(out, "map.pt"), cfg, result)
    return result.metrics


def main(argv=None):
    args = vars(build_parser().parse_args(argv))
    try:
        cfg, scene, out = open_run(args)
        m = run_and_save(cfg, scene, out)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    print(summary(m, scene.name, out))
    return 0


# %%
def run_as_a_program():
    """True when Python runs this file as a program (python dfslam.py ..., or IPython's %run),
    whose command line sys.argv holds. A Jupyter kernel also runs a notebook's cells as
    __main__, but with the kernel's own command line and no __file__, or another file's."""
    here = globals().get("__file__")
    return here is not None and os.path.abspath(sys.argv[0]) == os.path.abspath(here)


if __name__ == "__main__" and run_as_a_program():
    sys.exit(main())
