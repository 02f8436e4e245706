"""DF-SLAM in one file: dictionary factor grids for neural implicit dense RGB-D SLAM.

Paper: "DF-SLAM: Dictionary Factors Representation for High-Fidelity Neural Implicit Dense Visual
SLAM System" (Wei et al.). Equations are numbered (1)-(12) in the order they appear in the paper.

Included: factor grids (multi-level basis grids tiled over the scene x a coefficient grid, for
geometry and for appearance), the decoders, TSDF-to-weight conversion, depth and feature-
integration colour rendering, the four losses, constant-velocity tracking, windowed keyframe
mapping with joint pose refinement; then the scene reader (one layout: data/prepare_*.py
convert other datasets), evaluation, meshing and the command line. Left out: the authors' two
processes (they strictly alternate: one loop is the same algorithm), a GUI, custom CUDA.
Shapes: R rays, S samples per ray, C feature channels, P points, B frames, H x W image. K is the
intrinsics (fx, fy, cx, cy); measured colour and depth are `colour`, `depth` (images) or
`rgb_m`, `depth_m` (rays). Poses: camera-to-world 4x4, OpenCV axes (x right, y down, z forward).

    python dfslam.py --scene data/tiny
"""
import argparse, dataclasses, functools, glob, inspect, json, math, os, sys, time
from pathlib import Path
from typing import NamedTuple

import imageio.v3 as iio
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as nnf
from PIL import Image, ImageDraw
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from skimage import draw, measure


# %% ---- Config: the only source of numbers ----
class Losses(NamedTuple):
    """The five terms of Eq. (11), Eq. (10) split into two bands, or the terms' weights."""
    colour: float  # Eq. (7)
    depth: float  # Eq. (8)
    free_space: float  # Eq. (9)
    sdf_centre: float  # Eq. (10), |z - D| < centre_band tr
    sdf_tail: float  # Eq. (10), the rest of the truncation region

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
    geo_hidden: int = 64  # paper: one hidden layer of 64; 0 = the authors' linear 18 -> 1
    color_hidden: int = 128  # paper: two layers of 128 (authors: GELU, sigmoid)
    shared_grids: bool = False  # ablation (paper Table 6): one grid set (geometry's) for both
    lookup_split: int = 2  # CPU lookup: points in this many batches (the sampler's threads)
    # -- rendering (Sec. 3.1-3.2, 4; sampling from the authors)
    tr: float = 0.06  # paper: truncation distance (m); the decoder's SDF is in units of tr
    beta: float = 10.0  # paper: sharpness of the TSDF-to-density map, Eq. (2)
    n_strat: int = 32  # authors (Replica): stratified samples over [0, strat_far * D]
    n_surf: int = 8  # authors (Replica): samples around the measured depth
    strat_far: float = 1.2  # authors: stratified samples end at 1.2 x measured depth
    surf_halfwidth: float = 1.5  # authors: surface samples span D +- 1.5 tr
    detach_color_weights: bool = True  # authors (Replica): colour loss does not move geometry
    volume_rendering: bool = False  # ablation (Table 8): decode each sample, then composite
    # -- losses, Eq. (7)-(11)
    track_weights: Losses = Losses(5.0, 0.1, 10.0, 5000.0, 50.0)  # authors' tracker (Replica)
    map_weights: Losses = Losses(5.0, 0.1, 5.0, 2000.0, 10.0)  # authors' mapper (Replica)
    centre_band: float = 0.4  # authors: SDF centre band |z - D| < 0.4 tr, tail the rest of tr
    # -- tracking (Sec. 3.3; learning rates and betas from the authors)
    track_pixels: int = 2000  # paper: R_t
    track_iters: int = 8  # paper (Replica)
    warmup_frames: int = 3  # ours: frames 1..3 lack a velocity prior from tracked motion; 0 = paper
    warmup_factor: int = 5  # ours: so they take this many times track_iters (see track_iters)
    track_edge: int = 75  # authors: border (px of the input, before --downscale) not tracked
    track_lr_trans: float = 0.002  # authors' lr_T (m)
    track_lr_rot: float = 0.002  # authors' lr_R 0.001 on a quaternion ~ 0.002 rad
    track_betas: tuple = (0.5, 0.999)  # authors: Adam betas for the pose
    track_outlier: float = 10.0  # authors: depth/SDF terms skip rays > 10 x median depth error
    # -- mapping (Sec. 3.3; learning rates, iterations of frame 0 and window logic from the authors)
    map_every: int = 4  # paper: map every k-th frame (each mapped frame becomes a keyframe)
    map_pixels: int = 4000  # paper: R_m, split evenly over the window
    map_iters: int = 15  # paper (Replica)
    map_iters_first: int = 1000  # authors: first frame, pose fixed, map only
    map_window: int = 20  # |W|: |W|-2 co-visible keyframes + last keyframe + current frame
    map_lr_grid: float = 0.02  # authors: all factor grids
    map_lr_mlp: float = 0.001  # authors: both decoders
    map_lr_trans: float = 0.001  # authors: joint pose refinement, translation (m)
    map_lr_rot: float = 0.002  # authors' 0.001 on a quaternion ~ 0.002 rad
    map_betas: tuple = (0.9, 0.99)  # authors: a fresh Adam per mapping call
    joint_after: int = 4  # authors: refine window poses once more than 4 keyframes exist
    covis_pixels: int = 50  # authors: pixels back-projected to measure co-visibility
    covis_points: int = 8  # authors: points per pixel, over [covis_near D, D + covis_behind]
    covis_near: float = 0.8  # authors: the nearest point, a fraction of the measured depth
    covis_behind: float = 0.5  # authors: metres behind the measured depth
    covis_margin: int = 20  # authors: image border (px) a projection must clear
    # -- reconstruction and evaluation (authors' meshing; the field's evaluation protocol)
    mesh_voxel: float = 0.01  # authors (Replica): marching-cubes grid spacing (m)
    mesh_samples: int = 200_000  # NICE-SLAM protocol: surface samples per mesh for acc / comp
    comp_threshold: float = 0.05  # NICE-SLAM protocol: completion ratio counts gt within 5 cm
    eval_every: int = 4  # re-render every k-th input view for depth L1 and PSNR
    n_pictures: int = 3  # input | rendered | error pictures written
    picture_width: int = 720  # pictures are enlarged by whole pixels to about this width
    render_chunk: int = 8192  # rays per batch when rendering whole images
    # -- input
    frames: int = 0  # use the first N frames (0 = all)
    stride: int = 1  # use every k-th frame
    downscale: int = 1  # shrink images and intrinsics together by this factor
    crop_edge: int = 0  # pixels cut from every border first (authors: TUM 8, ScanNet 10)
    bound_margin: float = 1.0  # metres added around a bound estimated from the first frame
    # -- run
    seed: int = 0  # same seed, device and thread count: the same trajectory
    device: str = "auto"  # auto = cuda, then mps, then cpu


# %% ---- Preliminaries: poses and rays ----
def hat(xi):
    """se(3) twist (..., 6) = (rho, phi) -> 4x4 matrix [[phi^, rho], [0, 0]]."""
    x, y, z, a, b, c = xi.unbind(-1)
    o = torch.zeros_like(a)
    rows = [[o, -c, b, x], [c, o, -a, y], [-b, a, o, z], [o, o, o, o]]
    return torch.stack([torch.stack(row, -1) for row in rows], -2)  # (..., 4, 4)

def se3_exp(xi):
    """Exponential map of se(3): a pose increment applied on the right, T = T0 exp(xi)."""
    return torch.linalg.matrix_exp(hat(xi))

def orthonormalize(T):
    """T (..., 4, 4) with its rotation replaced by the nearest one, U V^T: float32 products of
    poses drift off SO(3), compounding along a sequence (the authors re-normalise quaternions)."""
    U, _, Vh = torch.linalg.svd(T[..., :3, :3])
    return torch.cat([torch.cat([U @ Vh, T[..., :3, 3:]], -1), T[..., 3:, :]], -2)

def pixel_rays(uv, K, c2w):
    """Rays through integer pixels uv (R, 2) of cameras c2w (R, 4, 4); |d_z| = 1 in the camera,
    so a sample's z_val is its depth along the optical axis, like the sensor's."""
    fx, fy, cx, cy = K
    d_cam = torch.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, torch.ones_like(uv[:, 0])], -1)
    rays_d = (c2w[:, :3, :3] @ d_cam[..., None])[..., 0]  # (R, 3)
    return c2w[:, :3, 3], rays_d

def sample_pixels(valid, n, valid_frac, gen, edge=0):
    """n pixels (B, n, 2) uv per image, uniform (with replacement) over valid (B, H, W), `edge`
    px clear of the border: the first valid of enough uniform candidates that a shortfall (the
    loss masks such rays) is vanishingly rare at valid_frac. Fixed shapes: no host sync."""
    B, H, W = valid.shape  # under 1/128 valid, fewer candidates than needed (memory's sake)
    m = math.ceil((2 * n + 32) / max(valid_frac, 1 / 128))  # 2 n + 32 valid expected
    u = torch.randint(edge, W - edge, (B, m), generator=gen, device=valid.device)
    v = torch.randint(edge, H - edge, (B, m), generator=gen, device=valid.device)
    ok = valid[torch.arange(B, device=valid.device)[:, None], v, u]  # (B, m)
    first = torch.argsort((~ok).to(torch.uint8), dim=-1, stable=True)[:, :n]  # valid ones first
    return torch.stack([u.gather(1, first), v.gather(1, first)], -1)

def sample_z(depth, *, n_strat, n_surf, far, halfwidth, tr, gen):
    """Depths of samples along each ray (R,) -> (R, S): stratified over [0, far * D] plus n_surf
    around D, merged, sorted and each jittered uniformly between its neighbours' midpoints."""
    t_strat = torch.linspace(0, 1, n_strat, device=depth.device)
    t_surf = torch.linspace(-1, 1, n_surf, device=depth.device)
    z = torch.cat([far * depth[:, None] * t_strat, depth[:, None] + halfwidth * tr * t_surf], -1)
    z = z.sort(-1).values  # (R, S)
    mids = 0.5 * (z[:, 1:] + z[:, :-1])
    lo, hi = torch.cat([z[:, :1], mids], -1), torch.cat([mids, z[:, -1:]], -1)
    return lo + (hi - lo) * torch.rand(z.shape, generator=gen, device=z.device)


# %% ---- Sec. 3.1: dictionary factor grids ----
def cells_by_aspect(n_cells, extent):
    """Per-axis cell counts with about n_cells cubic cells over a box (authors' N_to_reso)."""
    voxel = (np.prod(extent) / n_cells) ** (1 / 3)
    return [int(round(e / voxel)) for e in extent]

def basis_resolutions(dims, resos, n_basis_params):
    """Scale the linearly rising resolutions so the cubic basis grids hold n_basis_params."""
    scale = (n_basis_params / sum(c * r ** 3 for c, r in zip(dims, resos))) ** (1 / 3)
    return [int(round(r * scale)) for r in resos]

def dct_atoms(channels, reso):
    """The authors' basis init -> (1, C, R, R, R): `channels` of the p^3 separable atoms
    cos(n k pi / p) (mean-free for k > 0, unit norm, p = 2 up to 7 channels). Distinct smooth
    atoms give every channel a gradient at once; zeros would give none, noise a noisy map."""
    p, n = int(channels ** (1 / 3) + 1), torch.arange(reso)
    waves = [torch.cos(n * k * math.pi / p) for k in range(p)]
    atoms_1d = [w - w.mean() if k else w for k, w in enumerate(waves)]
    picks = [part[0] for part in np.array_split(np.arange(p ** 3), channels)]  # k in base p
    vols = [torch.einsum("i,j,k->ijk", atoms_1d[k // p ** 2], atoms_1d[k // p % p], atoms_1d[k % p])
            for k in picks]
    return torch.stack([v / v.norm() for v in vols])[None]

def trilinear(grid, t, align_corners):
    """Trilinear interpolation of grid (1, C, D, H, W) at t (P, 3) = (x, y, z) in [0, 1] across
    the grid (0 and 1: its end nodes if align_corners, else its outer cell edges), border padding
    -> (P, C). The paper's lookup, as torch writes it."""
    out = nnf.grid_sample(grid, (2 * t - 1).view(1, 1, 1, -1, 3), align_corners=align_corners,
                          padding_mode="border")  # (1, C, 1, 1, P)
    return out.view(grid.shape[1], -1).t()

def trilinear_stacked(grid, t, align_corners, split):
    """The same lookup (tested equal; with align_corners, for t in [0, 1] only, as the periodic
    basis always is), faster on CPU, whose 3-D sampler is not vectorised and 2-D one is: z-slices
    stacked into one (D H, W) image (a view), two bilinear lookups blended along z. Points go in
    `split` batches, run on parallel threads: a fixed split, not the thread count, keeps the
    lookup's float sums the same on any machine."""
    _, C, n_z, n_y, n_x = grid.shape  # (N, C, D, H, W)
    n = t.new_tensor([n_x, n_y, n_z])  # CPU only: no host-to-device copy
    pos = t * (n - 1) if align_corners else (t * n - 0.5).clamp(torch.zeros_like(n), n - 1)
    x, y, z = pos.unbind(-1)  # (P,) each, in cells; border padding where a lookup can need it
    z0 = z.detach().floor().clamp(max=n_z - 2)  # the slice below each point (P,)
    rows = torch.stack([z0, z0 + 1]) * n_y + y  # (2, P) in the stacked image
    xy = torch.stack([x.expand_as(rows) * (2 / (n_x - 1)) - 1,
                      rows * (2 / (n_z * n_y - 1)) - 1], -1)  # (2, P, 2) in grid_sample's units
    P = len(t)  # padded to a multiple of split
    xy = nnf.pad(xy, (0, 0, 0, -P % split)).view(2, split, -1, 2).transpose(0, 1)  # (m, 2, P/m, 2)
    image = grid.view(1, C, n_z * n_y, n_x).expand(split, -1, -1, -1)  # a view: no copy
    v = nnf.grid_sample(image, xy, align_corners=True)  # (m, C, 2, P / m)
    v0, v1 = v.permute(2, 1, 0, 3).reshape(2, C, -1)[:, :, :P].unbind()  # (C, P) each
    return torch.lerp(v0, v1, z - z0).t()  # (P, C)

def periodic_coords(x, origin, period):
    """The authors' sawtooth map to [0, 1)^3 in each point's tile (P, 3): tiling is what keeps
    the model's size fixed whatever the scene's (the paper's Fig. 7)."""
    return torch.remainder(x - origin, period) / period

class FactorGrids(nn.Module):
    """One set of factor grids: multi-level basis grids B^l times one coefficient grid C."""
    def __init__(self, bound, dims, basis_resos, coeff_cells, periods, coeff_init, split):
        super().__init__()
        self.basis = nn.ParameterList([dct_atoms(c, r) for c, r in zip(dims, basis_resos)])
        self.coeff = nn.Parameter(torch.full((1, sum(dims), *coeff_cells[::-1]), coeff_init))
        self.register_buffer("bound", bound)  # (3, 2) world box
        self.register_buffer("periods", periods)  # (levels,) metres
        self.split = split

    def forward(self, x):
        """Feature f(x) = b(x) * c(x), per channel, at world points x (P, 3) -> (P, C)."""
        lookup = functools.partial(trilinear_stacked, split=self.split) if x.is_cpu else trilinear
        lo, hi = self.bound[:, 0], self.bound[:, 1]
        b = torch.cat([lookup(B, periodic_coords(x, lo, p), True)  # a tile's ends: end nodes
                       for B, p in zip(self.basis, self.periods)], -1)  # (P, C)
        c = lookup(self.coeff, (x - lo) / (hi - lo), False)  # cells, clamped at the bound
        return b * c

class SceneModel(nn.Module):
    """Geometry and appearance factor grids with their decoders, in world coordinates."""
    def __init__(self, cfg, bound):
        super().__init__()
        bound = torch.as_tensor(bound, dtype=torch.float32)
        extent = (bound[:, 1] - bound[:, 0]).tolist()
        n_feat = sum(cfg.basis_dims)
        cells = cells_by_aspect(cfg.coeff_reso ** 3, extent)
        resos = basis_resolutions(cfg.basis_dims, cfg.basis_resos,
                                  cfg.param_budget - n_feat * int(np.prod(cells)))
        freqs = torch.tensor(cfg.freq_bands) / max(resos) / max(cfg.freq_bands)
        grids = lambda reso, init: FactorGrids(  # the finest period has ~ max extent / reso cells
            bound, cfg.basis_dims, resos, cells, max(extent) / (freqs * reso), init,
            cfg.lookup_split)
        self.geo = grids(cfg.scene_reso_g, cfg.coeff_init_g)  # geometry
        self.app = self.geo if cfg.shared_grids else grids(cfg.scene_reso_a, cfg.coeff_init_a)
        h = cfg.geo_hidden  # paper: 18 -> 64 -> 1 (GELU); 0: the authors' linear 18 -> 1
        self.geo_decoder = (nn.Sequential(nn.Linear(n_feat, h), nn.GELU(), nn.Linear(h, 1)) if h
                            else nn.Linear(n_feat, 1, bias=False))
        self.color_decoder = nn.Sequential(nn.Linear(n_feat, cfg.color_hidden), nn.GELU(),
                                           nn.Linear(cfg.color_hidden, 3, bias=False), nn.Sigmoid())

    def sdf(self, x):
        """s(x) = MLP_g(f_g(x)), Eq. (1), in units of the truncation distance (P, 3) -> (P,)."""
        return self.geo_decoder(self.geo(x))[:, 0]  # Eq. (1)

    def sdf_and_features(self, x):
        """s(x) (P,) and the appearance features f_a(x) (P, C), one lookup when grids are shared."""
        f_g = self.geo(x)
        return self.geo_decoder(f_g)[:, 0], f_g if self.app is self.geo else self.app(x)  # Eq. (1)

def sdf_to_weights(sdf, beta):
    """TSDF to density and rendering weights, Eq. (2)-(3): (R, S) -> (R, S)."""
    sigma = 1 - torch.exp(-beta * torch.sigmoid(-sdf * beta))  # Eq. (2)
    trans = torch.cumprod(1 - sigma + 1e-10, -1)  # prod_{j<=i}(1 - sigma_j); 1e-10 as authors
    trans = torch.cat([torch.ones_like(trans[:, :1]), trans[:, :-1]], -1)  # j < i
    return sigma * trans  # Eq. (3)

def render_depth(weights, z_vals):
    """Rendered depth D(r) = sum_i w_i z_i, Eq. (4): (R, S) -> (R,)."""
    return (weights * z_vals).sum(-1)  # Eq. (4)


# %% ---- Sec. 3.2: feature integration rendering ----
def integrate_features(weights, feats):
    """Ray feature f_a(r) = sum_i w_i f_a(x_i), Eq. (5): (R, S), (R, S, C) -> (R, C)."""
    return (weights[..., None] * feats).sum(-2)  # Eq. (5)

def render_rays(model, rays_o, rays_d, z_vals, *, beta, detach_color_weights,
                volume_rendering=False):
    """Colour (R, 3), depth (R,) and samples' SDF (R, S) of rays (R, 3) sampled at z_vals (R, S).
    Detached colour weights (authors, Replica) keep the colour loss from bending geometry."""
    x = (rays_o[:, None] + z_vals[..., None] * rays_d[:, None]).reshape(-1, 3)  # (R S, 3)
    sdf, f_a = model.sdf_and_features(x)
    sdf, f_a = sdf.view(z_vals.shape), f_a.view(*z_vals.shape, -1)  # (R, S), (R, S, C)
    weights = sdf_to_weights(sdf, beta)
    depth = render_depth(weights, z_vals)
    w_c = weights.detach() if detach_color_weights else weights
    if volume_rendering:  # the ablation: decode every sample's colour, then composite
        return integrate_features(w_c, model.color_decoder(f_a)), depth, sdf
    return model.color_decoder(integrate_features(w_c, f_a)), depth, sdf  # Eq. (6)

def render_pixels(model, cfg, K, uv, c2w, depth_m, gen):
    """Render pixels uv (R, 2) seen from c2w (R, 4, 4), sampling around the measured depth
    depth_m (R,) -> rgb (R, 3), depth (R,), sdf (R, S), z_vals (R, S)."""
    rays_o, rays_d = pixel_rays(uv.float(), K, c2w)
    z_vals = sample_z(depth_m, n_strat=cfg.n_strat, n_surf=cfg.n_surf, far=cfg.strat_far,
                      halfwidth=cfg.surf_halfwidth, tr=cfg.tr, gen=gen)
    return (*render_rays(model, rays_o, rays_d, z_vals, beta=cfg.beta,
                         detach_color_weights=cfg.detach_color_weights,
                         volume_rendering=cfg.volume_rendering), z_vals)


# %% ---- Sec. 3.3: losses ----
def sample_masks(z_vals, depth_m, *, tr, centre_band):
    """Which samples each SDF term sees (R, S): free space (in front of the truncation region),
    centre and tail of the truncation region. Samples behind D + tr get no SDF loss."""
    gap = z_vals - depth_m[:, None]
    front = gap < -tr
    centre = gap.abs() < centre_band * tr
    tail = (gap.abs() <= tr) & ~front & ~centre
    return front, centre, tail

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
    front, centre, tail = (m & geo[:, None] for m in (front, centre, tail))
    sdf_err = (sdf * tr + z_vals - depth_m[:, None]) ** 2  # metres^2; s is in units of tr
    mean = lambda err, mask: (err * mask).sum() / mask.sum().clamp(min=1)
    return Losses(mean(((rgb_m - rgb) ** 2).mean(-1), seen),  # Eq. (7)
                  mean((depth_m - depth) ** 2, geo),  # Eq. (8)
                  ray_mean((sdf - 1) ** 2, front),  # Eq. (9): target s = tr, i.e. 1 in units of tr
                  ray_mean(sdf_err, centre),  # Eq. (10), centre band
                  ray_mean(sdf_err, tail))  # Eq. (10), tail band

def total_loss(terms, weights):
    """L = lambda_c L_c + lambda_d L_d + lambda_fs L_fs + lambda_sdf L_sdf, Eq. (11)."""
    return sum(w * term for w, term in zip(weights, terms))  # Eq. (11)

def frame_loss(model, cfg, K, uv, c2w, rgb_m, depth_m, gen, *, weights, outlier):
    """Eq. (11) and its terms for pixels uv (R, 2) seen from c2w (R, 4, 4), measured rgb_m
    (R, 3), depth_m (R,). Rays without depth, or whose measured surface point lies outside the
    map's bound, are skipped (as the authors); rays whose depth error exceeds `outlier` x the
    median skip the depth and SDF terms."""
    rgb, depth, sdf, z_vals = render_pixels(model, cfg, K, uv, c2w, depth_m, gen)
    rays_o, rays_d = pixel_rays(uv.float(), K, c2w)
    x = rays_o + depth_m[:, None] * rays_d  # measured surface points (R, 3)
    lo, hi = model.geo.bound[:, 0], model.geo.bound[:, 1]
    seen = (depth_m > 0) & ((x >= lo) & (x <= hi)).all(-1)
    err = (depth_m - depth.detach()).abs()
    median = torch.where(seen, err, torch.nan).nanmedian()  # no boolean indexing: no host sync
    geo = seen & ~(err > outlier * median)  # ~(>): outlier = inf keeps all
    terms = loss_terms(rgb, depth, sdf, z_vals, rgb_m, depth_m, seen, geo, tr=cfg.tr,
                       centre_band=cfg.centre_band)
    return total_loss(terms, weights), terms


# %% ---- Sec. 3.3: tracking ----
def const_velocity(T_prev, T_prev2):
    """Constant velocity, Eq. (12): T_i = T_{i-1} T_{i-2}^-1 T_{i-1}, kept on SE(3)."""
    return orthonormalize(T_prev @ torch.linalg.inv(T_prev2) @ T_prev)  # Eq. (12)

def track_iters(cfg, n):
    """Tracking iterations of frame n. Eq. (12) needs two earlier poses, so frame 1 starts from
    frame 0's pose, and Adam's steps of about lr each cannot cover a 2-3 cm move in track_iters:
    until the velocity prior rests on tracked motion, frames get warmup_factor x more."""
    return cfg.track_iters * (cfg.warmup_factor if 1 <= n <= cfg.warmup_frames else 1)

def track(model, cfg, K, colour, depth, T_init, gen, iters=None):
    """Pose-only optimisation of one frame (H, W, 3), (H, W) on the frozen map, from T_init
    (4, 4), for iters (default track_iters): the pose with the lowest loss seen (as the authors)
    and that loss, or (T_init, None) when no valid depth lies clear of the border."""
    e, (H, W) = cfg.track_edge // cfg.downscale, depth.shape
    usable = depth > 0
    frac = usable[e:H - e, e:W - e].float().mean().item()  # once a frame, not per iteration
    if not frac > 0:
        return T_init, None
    rho = torch.zeros(3, device=depth.device, requires_grad=True)  # translation increment (m)
    phi = torch.zeros(3, device=depth.device, requires_grad=True)  # rotation increment (rad)
    opt = torch.optim.Adam([{"params": [rho], "lr": cfg.track_lr_trans},
                            {"params": [phi], "lr": cfg.track_lr_rot}], betas=cfg.track_betas)
    best_loss, best_T = torch.tensor(float("inf"), device=depth.device), T_init
    model.requires_grad_(False)  # the map is frozen: no gradients into grids or decoders
    for _ in range(cfg.track_iters if iters is None else iters):
        T = T_init @ se3_exp(torch.cat([rho, phi]))
        uv = sample_pixels(usable[None], cfg.track_pixels, frac, gen, edge=e)[0]  # (R, 2)
        loss, _ = frame_loss(model, cfg, K, uv, T.expand(len(uv), 4, 4), colour[uv[:, 1], uv[:, 0]],
                             depth[uv[:, 1], uv[:, 0]], gen, weights=cfg.track_weights,
                             outlier=cfg.track_outlier)
        better = loss.detach() < best_loss  # kept on the device: no host sync per iteration
        best_loss = torch.where(better, loss.detach(), best_loss)
        best_T = torch.where(better, T.detach(), best_T)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.requires_grad_(True)
    return orthonormalize(best_T), best_loss.item()


# %% ---- Sec. 3.3: mapping ----
@dataclasses.dataclass
class Keyframe:
    """A mapped frame, kept in 5 bytes a pixel: colour (H, W, 3) uint8; depth (H, W) in the
    sensor's uint16 units, held in an int16 tensor (the same bits: torch's uint16 is partial);
    the pose c2w (4, 4), which later windows refine; its fraction of pixels with depth."""
    colour: torch.Tensor
    depth: torch.Tensor
    c2w: torch.Tensor
    depth_scale: float
    valid_frac: float

def make_keyframe(colour, depth, c2w, depth_scale):
    """A Keyframe of colour (H, W, 3) in [0, 1] and depth (H, W) in metres (exact round trip)."""
    units = (depth * depth_scale).round().int()  # (H, W) in [0, 65535]
    return Keyframe((colour * 255).round().to(torch.uint8),
                    torch.where(units > 32767, units - 65536, units).to(torch.int16), c2w,
                    depth_scale, (depth > 0).float().mean().item())

def covisibility(points, c2w, K, H, W, margin):
    """Fraction of world points (P, 3) that land inside each camera c2w (B, 4, 4) -> (B,)."""
    fx, fy, cx, cy = K
    p = (points[None] - c2w[:, None, :3, 3]) @ c2w[:, :3, :3]  # camera coordinates (B, P, 3)
    z = p[..., 2].clamp(min=1e-6)
    u, v = fx * p[..., 0] / z + cx, fy * p[..., 1] / z + cy
    inside = ((p[..., 2] > 0) & (u > margin) & (u < W - 1 - margin)
              & (v > margin) & (v < H - 1 - margin))
    return inside.float().mean(-1)

def select_window(overlap, size):
    """Window keyframes: the size-2 keyframes (last one excluded) that see most of the current
    frame, ranked by overlap (B,), then the last keyframe; sorted oldest first."""
    rest = overlap[:-1]
    ranked = torch.argsort(rest, descending=True, stable=True)[:max(size - 2, 0)]
    return sorted(ranked[rest[ranked] > 0].tolist()) + [len(overlap) - 1]

def map_window(model, cfg, K, frames, gen, *, iters, n_fixed):
    """Optimise the map and the poses of the window's Keyframes (oldest first, the first n_fixed
    held) on map_pixels rays split evenly over them -> poses (B, 4, 4), the last loss."""
    colours, depths, c2w = (torch.stack([getattr(f, k) for f in frames]) for k in
                            ("colour", "depth", "c2w"))  # (B, H, W, 3), (B, H, W), (B, 4, 4)
    B, dev = len(frames), c2w.device
    valid, frac = depths != 0, min(f.valid_frac for f in frames)  # (B, H, W), once a call
    rho = torch.zeros(B, 3, device=dev, requires_grad=B > n_fixed)  # pose increments, as track
    phi = torch.zeros(B, 3, device=dev, requires_grad=B > n_fixed)
    free = (torch.arange(B, device=dev) >= n_fixed).float()[:, None]  # (B, 1)
    grids = list(dict.fromkeys([*model.geo.parameters(), *model.app.parameters()]))  # each once
    decoders = [*model.geo_decoder.parameters(), *model.color_decoder.parameters()]
    opt = torch.optim.Adam([{"params": grids, "lr": cfg.map_lr_grid},  # fresh every call
                            {"params": decoders, "lr": cfg.map_lr_mlp},  # (as the authors)
                            {"params": [rho], "lr": cfg.map_lr_trans},
                            {"params": [phi], "lr": cfg.map_lr_rot}], betas=cfg.map_betas)
    n = max(cfg.map_pixels // B, 1)
    fid = torch.arange(B, device=dev).repeat_interleave(n)  # (R,)
    loss, scale = torch.zeros((), device=dev), frames[0].depth_scale
    for _ in range(iters):
        T = c2w @ se3_exp(torch.cat([rho, phi], -1) * free)  # (B, 4, 4)
        uv = sample_pixels(valid, n, frac, gen).reshape(-1, 2)  # (R, 2)
        rgb_m = colours[fid, uv[:, 1], uv[:, 0]].float() / 255  # (R, 3)
        depth_m = (depths[fid, uv[:, 1], uv[:, 0]].int() & 0xFFFF).float() / scale  # (R,)
        loss, _ = frame_loss(model, cfg, K, uv, T[fid], rgb_m, depth_m, gen,
                             weights=cfg.map_weights, outlier=float("inf"))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return orthonormalize(c2w @ se3_exp(torch.cat([rho, phi], -1) * free)).detach(), loss.item()

def map_keyframe(model, cfg, K, keyframes, frame, gen):
    """Map the current frame (a Keyframe) over its window, refine the window's poses from the
    (joint_after + 2)-th keyframe on, and keep the frame as a keyframe. -> its pose, the loss."""
    if not keyframes:  # first frame: pose fixed, map only
        window, iters, n_fixed = [], cfg.map_iters_first, 1
    else:  # co-visibility: 8 points along each of a few rays, projected into every keyframe
        depth = (frame.depth.int() & 0xFFFF).float() / frame.depth_scale
        uv = sample_pixels((depth > 0)[None], cfg.covis_pixels, frame.valid_frac, gen)[0]
        rays_o, rays_d = pixel_rays(uv.float(), K, frame.c2w.expand(len(uv), 4, 4))
        d_m = depth[uv[:, 1], uv[:, 0], None]  # measured (P, 1)
        z = torch.lerp(cfg.covis_near * d_m, d_m + cfg.covis_behind, torch.linspace(  # (P, points)
            0, 1, cfg.covis_points, device=d_m.device))
        pts = (rays_o[:, None] + z[..., None] * rays_d[:, None]).reshape(-1, 3)
        overlap = covisibility(pts, torch.stack([kf.c2w for kf in keyframes]), K, *depth.shape,
                               cfg.covis_margin)
        window, iters = select_window(overlap, cfg.map_window), cfg.map_iters
        n_fixed = 1 if len(keyframes) > cfg.joint_after else len(window) + 1
    frames = [keyframes[k] for k in window] + [frame]
    poses, loss = map_window(model, cfg, K, frames, gen, iters=iters, n_fixed=n_fixed)
    for f, pose in zip(frames, poses):
        f.c2w = pose
    keyframes.append(frame)
    return poses[-1], loss


# %% ---- The SLAM loop (paper Sec. 3.3) ----
def slam(model, cfg, K, frames, T0, gen, *, n_frames, depth_scale):
    """Track every frame (colour (H, W, 3), depth (H, W) from `frames`) from its constant-
    velocity guess, and map every map_every-th (and the last) over a co-visible window, keeping
    it as a keyframe. Frame 0 takes pose T0, the map's origin. Yields, a frame at a time, its
    pose, the tracking and mapping losses (None: not run) and the seconds each took."""
    poses, keyframes = [], []
    for n, (colour, depth) in enumerate(frames):
        t0, track_loss, map_loss = time.perf_counter(), None, None
        if n == 0:
            T = T0
        else:  # Eq. (12) needs two earlier poses: frame 1 starts from frame 0's
            T = poses[-1] if n == 1 else const_velocity(poses[-1], poses[-2])
            T, track_loss = track(model, cfg, K, colour, depth, T, gen, track_iters(cfg, n))
        t1 = time.perf_counter()
        if (n % cfg.map_every == 0 or n == n_frames - 1) and bool((depth > 0).any()):
            T, map_loss = map_keyframe(model, cfg, K, keyframes,
                                       make_keyframe(colour, depth, T, depth_scale), gen)
        poses.append(T)
        yield T, track_loss, map_loss, t1 - t0, time.perf_counter() - t1


# %% ---- Data: the one scene layout (NICE-SLAM's Replica, plus scene.json) ----
REPLICA_CAMERA = dict(H=680, W=1200, fx=600.0, fy=600.0, cx=599.5, cy=339.5, depth_scale=6553.5)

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

def read_table(path, dtype=float):
    """A text table ('#' lines are comments) -> (N, columns), its errors naming the file."""
    try:
        return np.loadtxt(path, dtype, ndmin=2)
    except (ValueError, OSError) as e:
        raise InputError(f"{path}: {e}") from None

def load_scene(path):
    """results/frame*.{png,jpg} and depth*.png, optional traj.txt (a camera-to-world 4x4 a line),
    timestamps.txt, scene.json (camera, bound, Config overrides) and mesh_gt.ply."""
    file = lambda name: os.path.join(path, name)
    need(os.path.isdir(path), f"{path}: no such folder")
    need(os.path.isdir(file("results")), f"{path}: no results/ folder (convert TUM RGB-D or "
         "ScanNet with data/prepare_tum.py or data/prepare_scannet.py first)")
    colour = sorted(glob.glob(file("results/frame*.jpg")) + glob.glob(file("results/frame*.png")))
    depth, n = sorted(glob.glob(file("results/depth*.png"))), len(colour)
    need(n and n == len(depth), f"{file('results')}: {n} colour and {len(depth)} depth frames")
    poses = read_table(file("traj.txt")) if os.path.exists(file("traj.txt")) else None
    if poses is not None:  # a row of nan: that frame's pose is unknown
        need(poses.shape[1] == 16 and len(poses) >= n, f"{file('traj.txt')}: {len(poses)} lines "
             f"of {poses.shape[1]} numbers for {n} frames (want 16 a line)")
    stamps = (list(read_table(file("timestamps.txt"), str)[:n, 0])
              if os.path.exists(file("timestamps.txt")) else list(range(n)))
    need(len(stamps) == n, f"{file('timestamps.txt')}: {len(stamps)} lines for {n} frames")
    try:
        meta = json.loads(Path(file("scene.json")).read_text()) if os.path.exists(
            file("scene.json")) else {}
        bound = np.array(meta["bound"], float).reshape(3, 2) if "bound" in meta else None
    except (ValueError, TypeError) as e:
        raise InputError(f"{file('scene.json')}: not JSON, or 'bound' is not [[xmin, xmax], "
                         f"[ymin, ymax], [zmin, zmax]] ({e})") from None
    extra = sorted(set(meta) - {*REPLICA_CAMERA, "bound", "config"})
    need(not extra, f"{file('scene.json')}: keys are {list(REPLICA_CAMERA)}, 'bound' and "
         f"'config', not {extra}")
    cam = {**REPLICA_CAMERA, **meta}
    return Scene(os.path.basename(os.path.normpath(path)), colour, depth, stamps,
                 None if poses is None else poses[:n].reshape(-1, 4, 4), int(cam["H"]),
                 int(cam["W"]), tuple(float(cam[k]) for k in ("fx", "fy", "cx", "cy")),
                 float(cam["depth_scale"]), bound, meta.get("config", {}),
                 file("mesh_gt.ply") if os.path.exists(file("mesh_gt.ply")) else None)

def frame_ids(cfg, scene):
    """Indices of the frames a run uses: every stride-th, the first `frames` of them."""
    return list(range(0, len(scene.colour_paths), cfg.stride))[:cfg.frames or None]

def prepare_scene(scene, cfg, log=print):
    """Apply cfg's crop and downscale to the camera, check the first frame and its pose, and
    estimate a bound when there is none: frame 0's back-projected depth plus a margin."""
    e, s, (fx, fy, cx, cy), c = cfg.crop_edge, cfg.downscale, scene.K, (cfg.downscale - 1) / 2
    scene = scene._replace(crop=e, downscale=s, H=(scene.H - 2 * e) // s, W=(scene.W - 2 * e) // s,
                           K=(fx / s, fy / s, (cx - e - c) / s, (cy - e - c) / s))  # c: centre
    ids, name = frame_ids(cfg, scene), scene.name
    need(2 * (cfg.track_edge // s) < min(scene.H, scene.W), f"{name}: track_edge {cfg.track_edge}"
         f" leaves no pixels of the {scene.W}x{scene.H} frames to track (set --track-edge)")
    need(ids, f"{name}: no frames (frames={cfg.frames}, stride={cfg.stride})")
    depth = read_frame(scene, ids[0])[1]
    need((depth > 0).any(), f"{scene.depth_paths[ids[0]]}: no valid depth in the first frame")
    T0 = np.eye(4) if scene.poses is None else scene.poses[ids[0]]
    need(np.isfinite(T0).all(), f"{name}: the first frame's ground-truth pose is not finite")
    if scene.bound is None:
        v, u = torch.nonzero(depth > 0, as_tuple=True)
        rays_o, rays_d = pixel_rays(torch.stack([u, v], -1).float(), scene.K,
                                    torch.tensor(T0, dtype=torch.float32).expand(len(u), 4, 4))
        pts = torch.cat([rays_o[:1], rays_o + depth[v, u, None] * rays_d]).numpy()
        bound = np.stack([pts.min(0) - cfg.bound_margin, pts.max(0) + cfg.bound_margin], 1)
        scene = scene._replace(bound=bound.round(2))  # to the cm, so the printed one is used
        log(f"{name}: no bound given; estimated {scene.bound.tolist()} from the first frame's "
            f"depth + {cfg.bound_margin} m (set 'bound' in scene.json to pin it)")
    need(((scene.bound[:, 0] < T0[:3, 3]) & (T0[:3, 3] < scene.bound[:, 1])).all(), f"{name}: "
         f"the bound {scene.bound.tolist()} does not contain the first camera at "
         f"{T0[:3, 3].round(3).tolist()}")
    return scene

def read_frame(scene, i):
    """Colour (H, W, 3) in [0, 1] and depth (H, W) in metres of frame i, float32 tensors, cropped;
    then s x s blocks averaged (colour) or, depth, the block's middle value where all are valid."""
    try:
        colour, depth = iio.imread(scene.colour_paths[i])[..., :3], iio.imread(scene.depth_paths[i])
    except Exception as e:  # imageio raises many kinds; name the file, not the library
        raise InputError(f"{scene.colour_paths[i]} / {scene.depth_paths[i]}: unreadable ({e})")
    colour, depth = colour.astype(np.float32) / 255, depth.astype(np.float32) / scene.depth_scale
    e, s, (H, W) = scene.crop, scene.downscale, (scene.H, scene.W)
    need(colour.shape[:2] == depth.shape and ((np.array(depth.shape) - 2 * e) // s == (H, W)).all(),
         f"{scene.colour_paths[i]}: colour {colour.shape[:2]} and depth {depth.shape} do not "
         f"match the camera's {scene.H}x{scene.W}")
    blocks = lambda a: a[e:e + H * s, e:e + W * s].reshape(H, s, W, s, -1).swapaxes(1, 2)
    d = blocks(depth).reshape(H, W, -1)  # (H, W, s s)
    depth = np.where(d.min(-1) > 0, np.sort(d, -1)[..., s * s // 2], 0)
    return torch.from_numpy(blocks(colour).mean((2, 3))), torch.from_numpy(depth)


# %% ---- Evaluation: ATE, mesh accuracy and completion, files ----
def align_rigid(src, dst):
    """R, t minimising sum |R src + t - dst|^2 over (N, 3), no scale (Horn; as evo_ape -a)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    return R, mu_d - R @ mu_s

def ate(est_t, gt_t):
    """ATE of camera positions (N, 3) after rigid alignment, in cm."""
    R, t = align_rigid(est_t, gt_t)
    err = np.linalg.norm(est_t @ R.T + t - gt_t, axis=1) * 100
    return {"ate_rmse_cm": float(np.sqrt((err ** 2).mean())), "ate_mean_cm": float(err.mean()),
            "ate_median_cm": float(np.median(err)), "ate_max_cm": float(err.max())}

def tum_line(stamp, c2w):
    """One TUM trajectory line 'timestamp tx ty tz qx qy qz qw' (scalar last, qw >= 0)."""
    q = Rotation.from_matrix(c2w[:3, :3]).as_quat()
    return f"{stamp} " + " ".join(f"{v:.9f}" for v in [*c2w[:3, 3], *(q if q[3] >= 0 else -q)])

def sample_surface(verts, faces, n, seed):
    """n points (n, 3) uniformly by area on a triangle mesh, from a seeded generator."""
    rng, (a, b, c) = np.random.default_rng(seed), (verts[faces[:, k]] for k in range(3))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(faces), n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random((n, 1))), rng.random((n, 1))
    return a[tri] * (1 - r1) + b[tri] * (r1 * (1 - r2)) + c[tri] * (r1 * r2)

def mesh_metrics(rec, gt, n, seed, threshold):
    """Accuracy, completion (cm) and completion ratio (% of gt samples within threshold m) of
    meshes rec, gt = (verts, faces), from n area-weighted samples on each."""
    p_rec, p_gt = sample_surface(*rec, n, seed), sample_surface(*gt, n, seed)
    acc, comp = cKDTree(p_gt).query(p_rec)[0], cKDTree(p_rec).query(p_gt)[0]
    return {"acc_cm": 100 * float(acc.mean()), "comp_cm": 100 * float(comp.mean()),
            "comp_ratio_pct": 100 * float((comp < threshold).mean())}

def write_ply(path, verts, faces, colours):
    """Binary little-endian PLY: float x y z, uchar red green blue, triangle faces."""
    v = np.zeros(len(verts), [("xyz", "<f4", 3), ("rgb", "u1", 3)])
    f = np.zeros(len(faces), [("n", "u1"), ("idx", "<i4", 3)])
    v["xyz"], v["rgb"], f["n"], f["idx"] = verts, colours, 3, faces
    props = "".join(f"property {'float' if k < 3 else 'uchar'} {name}\n"
                    for k, name in enumerate(["x", "y", "z", "red", "green", "blue"]))
    with open(path, "wb") as out:
        out.write(f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n{props}element "
                  f"face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n".encode())
        out.write(v.tobytes() + f.tobytes())

PLY_TYPES = dict(char="i1", uchar="u1", short="i2", ushort="u2", int="i4", uint="u4", float="f4",
                 double="f8")  # and numpy's own names (int8, float32, ...), which PLY allows too

def read_ply(path):
    """Vertices (V, 3), triangles (F, 3), colours (V, 3) or None of a binary little-endian PLY
    (a vertex element of scalar properties, then a face element of one list property)."""
    with open(path, "rb") as fh:
        head, _, body = fh.read().partition(b"end_header\n")
    words = [ln.split() for ln in head.decode("ascii", "replace").splitlines()]
    need(["format", "binary_little_endian", "1.0"] in words,
         f"{path}: not a binary little-endian PLY (MeshLab can convert it)")
    nv, nf = (next(int(w[2]) for w in words if w[:2] == ["element", e]) for e in ("vertex", "face"))
    props = [w[1:] for w in words if w[0] == "property"]
    dtype = lambda t: "<" + (PLY_TYPES[t] if t in PLY_TYPES else np.dtype(t).str[1:])
    v = np.frombuffer(body, [(name, dtype(t)) for t, name in props[:-1]], nv)
    f = np.frombuffer(body, [("n", dtype(props[-1][1])), ("i", dtype(props[-1][2]), 3)], nf,
                      v.nbytes)["i"]
    rgb = np.stack([v[c] for c in ("red", "green", "blue")], 1) if "red" in v.dtype.names else None
    return np.stack([v[c] for c in "xyz"], 1).astype(float), f.astype(np.int64), rgb


# %% ---- Reconstruction: mesh, culling, re-rendered views, pictures ----
def extract_mesh(model, bound, voxel, chunk):
    """Marching cubes of the SDF at `voxel` spacing inside bound (3, 2), one x-slice at a time ->
    verts (V, 3), faces (F, 3), vertex colours (V, 3) uint8 decoded from f_a(v)."""
    dev = next(model.parameters()).device
    axes = [torch.arange(lo, hi + 1e-9, voxel, dtype=torch.float32) for lo, hi in bound]
    yz = torch.cartesian_prod(axes[1], axes[2])  # (Y Z, 2)
    with torch.no_grad():
        sdf = np.stack([model.sdf(torch.cat([x.expand(len(yz), 1), yz], 1).to(dev)).cpu()
                        .numpy().reshape(len(axes[1]), -1) for x in axes[0]])  # (X, Y, Z)
        if not sdf.min() < 0 < sdf.max():  # no surface inside the bound
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8)
        verts, faces = measure.marching_cubes(sdf, 0.0, spacing=(voxel,) * 3)[:2]  # outward
        verts += [a[0].item() for a in axes]
        rgb = torch.cat([model.color_decoder(model.app(p.to(dev))).cpu()
                         for p in torch.from_numpy(verts).float().split(chunk)])
    return verts, faces, (rgb.numpy() * 255).round().astype(np.uint8)

def cull_unseen(verts, faces, views, K, tr):
    """Faces with a vertex some view (c2w (4, 4), depth (H, W)) saw in front, inside the image and
    at most tr behind the depth (authors' culling) -> kept vertex ids, faces re-indexed."""
    fx, fy, cx, cy = K
    seen = np.zeros(len(verts), bool)
    for c2w, depth in views:
        p = (verts - c2w[:3, 3]) @ c2w[:3, :3]  # camera coordinates (V, 3)
        z = np.maximum(p[:, 2], 1e-6)
        u, v = np.round(fx * p[:, 0] / z + cx), np.round(fy * p[:, 1] / z + cy)
        ok = (p[:, 2] > 0) & (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
        d = np.where(ok, depth[v.clip(0, depth.shape[0] - 1).astype(int),
                               u.clip(0, depth.shape[1] - 1).astype(int)], 0)
        seen |= ok & (d > 0) & (d + tr >= p[:, 2])
    used, remap = np.unique(faces[seen[faces].any(1)], return_inverse=True)
    return used, remap.reshape(-1, 3)

def render_image(model, cfg, K, c2w, depth, gen):
    """Render every pixel with measured depth of one view -> colour (H, W, 3), depth (H, W)."""
    v, u = torch.nonzero(depth > 0, as_tuple=True)
    rgb, d_hat = depth.new_zeros(*depth.shape, 3), torch.zeros_like(depth)
    with torch.no_grad():
        for k in torch.arange(len(u), device=depth.device).split(cfg.render_chunk):
            uv = torch.stack([u[k], v[k]], -1)
            rgb[v[k], u[k]], d_hat[v[k], u[k]] = render_pixels(
                model, cfg, K, uv, c2w.expand(len(k), 4, 4), depth[v[k], u[k]], gen)[:2]
    return rgb, d_hat

COLOUR_STOPS = np.array([[13, 8, 90], [25, 100, 150], [50, 180, 115], [240, 230, 40]])  # ~viridis

def view_picture(colour, rgb, depth, d_hat, tr, width):
    """Input | rendered | error, colour above (error x 4) and depth below (error full scale
    2 tr), colour-mapped -> (2H, 3W, 3) uint8, enlarged by whole pixels to about `width`."""
    cmap = lambda x: np.stack([np.interp(np.clip(x, 0, 1), np.linspace(0, 1, 4), stop)
                               for stop in COLOUR_STOPS.T], -1).astype(np.uint8)
    to8 = lambda a: (np.clip(a, 0, 1) * 255).astype(np.uint8)
    image = np.concatenate([np.concatenate(row, 1) for row in (
        [to8(colour), to8(rgb), cmap(4 * np.abs(rgb - colour).mean(-1))],
        [cmap(depth / depth.max()), cmap(d_hat / depth.max()),
         cmap((depth > 0) * np.abs(d_hat - depth) / (2 * tr))])])
    k = -(-width // image.shape[1])
    return image.repeat(k, 0).repeat(k, 1)

def trajectory_picture(est_t, gt_t, size=480):
    """Top view of the ground-truth (white) and aligned estimated (orange) camera centres."""
    R, t = align_rigid(est_t, gt_t)
    ate_cm, est_t = ate(est_t, gt_t)["ate_rmse_cm"], est_t @ R.T + t
    axes = np.sort(np.argsort(gt_t.std(0))[1:])  # drop the axis the cameras move least along
    both = np.concatenate([gt_t, est_t])[:, axes]
    lo, span, image = both.min(0), max(np.ptp(both, 0).max(), 1e-6), np.full((size, size, 3), 30)
    for pts, colour in ((gt_t, (255, 255, 255)), (est_t, (255, 140, 0))):
        q = ((pts[:, axes] - lo) / span * (size - 60) + 30).astype(int)
        for (x0, y0), (x1, y1) in zip(q[:-1], q[1:]):
            rr, cc, val = draw.line_aa(size - 1 - y0, x0, size - 1 - y1, x1)
            image[rr, cc] = val[:, None] * colour + (1 - val[:, None]) * image[rr, cc]
    picture = Image.fromarray(image.astype(np.uint8))
    ImageDraw.Draw(picture).text((10, 8), f"ATE RMSE {ate_cm:.2f} cm (white: ground truth, "
                                 "orange: estimate, aligned)", fill=(255, 255, 255))
    return np.asarray(picture)

def reconstruct(cfg, scene, ids, model, est, out_dir, gt_mesh=None):
    """After the run: the culled mesh.ply with accuracy / completion, depth L1 and PSNR of input
    views re-rendered at their estimated poses, pictures, and map.pt. Returns the metrics."""
    dev, out = next(model.parameters()).device, lambda name: os.path.join(out_dir, name)
    gen = torch.Generator(dev).manual_seed(cfg.seed)
    views = lambda poses: ((p, read_frame(scene, i)[1].numpy()) for i, p in zip(ids, poses))
    verts, faces, rgb = extract_mesh(model, scene.bound, cfg.mesh_voxel, cfg.render_chunk)
    used, faces = cull_unseen(verts, faces, views(est), scene.K, cfg.tr)
    write_ply(out("mesh.ply"), verts[used], faces, rgb[used])
    metrics, gt_mesh = {}, gt_mesh or scene.gt_mesh
    ok = None if scene.poses is None else np.isfinite(scene.poses[ids]).all((1, 2))
    if gt_mesh and ok is not None and ok.all() and len(faces):
        g_verts, g_faces, _ = read_ply(gt_mesh)  # culled like ours, at the ground-truth poses
        g_used, g_faces = cull_unseen(g_verts, g_faces, views(scene.poses[ids]), scene.K, cfg.tr)
        metrics.update(mesh_metrics((verts[used], faces), (g_verts[g_used], g_faces),
                                    cfg.mesh_samples, cfg.seed, cfg.comp_threshold))
    l1, psnr, evals = [], [], list(range(0, len(ids), cfg.eval_every))
    shown = {evals[k] for k in np.linspace(0, len(evals) - 1, cfg.n_pictures).round().astype(int)}
    for n in evals:
        colour, depth = (t.to(dev) for t in read_frame(scene, ids[n]))
        rgb_hat, d_hat = render_image(model, cfg, scene.K, torch.tensor(est[n]).float().to(dev),
                                      depth, gen)
        valid = depth > 0
        l1.append(100 * (d_hat - depth)[valid].abs().mean().item())
        psnr.append(-10 * math.log10(((rgb_hat - colour)[valid] ** 2).mean().item()))
        if n in shown:
            iio.imwrite(out(f"view_{ids[n]:06d}.png"), view_picture(*(t.cpu().numpy() for t in (
                colour, rgb_hat, depth, d_hat)), cfg.tr, cfg.picture_width))
    metrics.update(depth_l1_cm=float(np.mean(l1)), psnr_db=float(np.mean(psnr)))
    if ok is not None and ok.sum() > 2:
        iio.imwrite(out("trajectory.png"), trajectory_picture(est[ok, :3, 3],
                                                              scene.poses[ids][ok, :3, 3]))
    torch.save({"state": model.state_dict(), "poses": torch.as_tensor(est),  # plain tensors
                "config": json.dumps(dataclasses.asdict(cfg))}, out("map.pt"))
    return metrics


# %% ---- Running a scene, and the command line ----
def pick_device(name):
    """The device named, or for 'auto' the first of cuda, mps, cpu that is available."""
    mps = getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()
    ok = {"cuda": torch.cuda.is_available(), "mps": mps, "cpu": True}
    name = next(k for k, v in ok.items() if v) if name == "auto" else name
    need(ok.get(name.split(":")[0]), f"--device {name}: not available here (have "
         f"{[k for k in ok if ok[k]]})")
    return torch.device(name)

def run(cfg, scene, out_dir, log=print):
    """The SLAM loop over a prepared scene, writing traj_est.txt as it goes and a line a frame.
    Returns the metrics dict, the model and the estimated poses (N, 4, 4)."""
    device, ids = pick_device(cfg.device), frame_ids(cfg, scene)
    torch.manual_seed(cfg.seed)  # the decoders' initialisation
    gen = torch.Generator(device).manual_seed(cfg.seed)
    model = SceneModel(cfg, scene.bound).to(device)
    n_params = sum(p.numel() for p in model.parameters())
    log(f"{scene.name}: {len(ids)} frames, {scene.W}x{scene.H}, {device}, {n_params:,} parameters;"
        f" frame 1 is mapped {cfg.map_iters_first} iterations first")
    gt = None if scene.poses is None else scene.poses[ids]
    T0 = torch.tensor(np.eye(4) if gt is None else gt[0], dtype=torch.float32, device=device)
    frames = ((c.to(device), d.to(device)) for c, d in (read_frame(scene, i) for i in ids))
    est, spent, iters, start = [], np.zeros(2), np.zeros(2), time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "traj_est.txt"), "w") as traj:
        steps = slam(model, cfg, scene.K, frames, T0, gen, n_frames=len(ids),
                     depth_scale=scene.depth_scale)
        for n, (T, track_loss, map_loss, track_s, map_s) in enumerate(steps):
            est.append(T.cpu().double().numpy())
            traj.write(tum_line(scene.timestamps[ids[n]], est[-1]) + "\n")
            traj.flush()  # an interrupted run keeps what it did
            spent += track_s, map_s
            iters += [track_iters(cfg, n) * (track_loss is not None), (map_loss is not None) * (
                cfg.map_iters_first if n == 0 else cfg.map_iters)]
            show = lambda x, none="-": none if x is None else f"{x:.5f}"
            dist = np.nan if gt is None else 100 * np.linalg.norm(est[-1][:3, 3] - gt[n, :3, 3])
            untracked = "no depth" if n else "-"  # frame 0 is not tracked: it is the origin
            log(f"frame {n + 1:4d}/{len(ids)}  track {show(track_loss, untracked):>8}"
                f" ({1e3 * track_s:4.0f} ms)  map {show(map_loss):>7} ({1e3 * map_s:5.0f} ms)"
                f"  |t - t_gt| {dist:5.2f} cm")
    wall, est = time.perf_counter() - start, np.stack(est)
    metrics = {"n_frames": len(ids), "n_params": n_params, "n_params_2e20": n_params / 2 ** 20,
               "wall_s": wall, "fps": len(ids) / wall, "track_ms_per_iter": 1e3 * spent[0] /
               max(iters[0], 1), "map_ms_per_iter": 1e3 * spent[1] / max(iters[1], 1)}
    if gt is not None:  # traj_gt.txt and ATE over the frames with finite ground truth
        ok = np.isfinite(gt).all((1, 2))
        with open(os.path.join(out_dir, "traj_gt.txt"), "w") as f:
            f.writelines(tum_line(scene.timestamps[i], g) + "\n" for i, g in
                         zip(np.array(ids)[ok], gt[ok]))
        metrics.update(ate(est[ok, :3, 3], gt[ok, :3, 3]))
    return metrics, model, est

def build_parser():
    """--scene, --out, --gt-mesh, and one flag per Config field with its comment as help."""
    src = [ln.strip() for ln in inspect.getsource(Config).splitlines()]
    notes = {ln.split(":")[0]: ln.split("# ", 1)[1] for ln in src if " = " in ln and "# " in ln}
    ap = argparse.ArgumentParser(description="DF-SLAM, one file: track and map an RGB-D scene.")
    ap.add_argument("--scene", required=True, help="scene folder (results/, scene.json, ...)")
    ap.add_argument("--out", help="output folder (default out/<scene name>)")
    ap.add_argument("--gt-mesh", help="ground-truth mesh (default: the scene's mesh_gt.ply)")
    boolean = lambda text: ("false", "true").index(text.lower()) == 1  # ValueError: exit 2
    for f in dataclasses.fields(Config):
        d = f.default
        kw = ({"type": boolean} if isinstance(d, bool) else {"type": type(d)} if not isinstance(
            d, tuple) else {"type": float, "nargs": 5, "metavar": d._fields} if isinstance(
            d, Losses) else {"type": type(d[0]), "nargs": "+"})
        ap.add_argument("--" + f.name.replace("_", "-"), dest=f.name, default=argparse.SUPPRESS,
                        help=f"{notes.get(f.name, '')} [default {d}]", **kw)
    return ap

def as_config(values, source="config"):
    """A Config from a dict of field values: lists become tuples; loss weights may be a dict of
    the ones to change ({"sdf_centre": 6000})."""
    defaults = {f.name: f.default for f in dataclasses.fields(Config)}
    need(not set(values) - set(defaults), f"{source}: unknown config key(s) "
         f"{sorted(set(values) - set(defaults))}")
    value = lambda k, v: (defaults[k]._replace(**v) if isinstance(v, dict) else Losses(*v)
                          if isinstance(defaults[k], Losses) else tuple(v) if isinstance(v, list)
                          else v)
    try:
        cfg = Config(**{k: value(k, v) for k, v in values.items()})
    except (TypeError, ValueError) as e:
        raise InputError(f"{source}: {e}") from None
    need(len(cfg.basis_dims) == len(cfg.basis_resos) == len(cfg.freq_bands),
         f"{source}: basis_dims, basis_resos and freq_bands: one value a level")
    return cfg

def load_map(path):
    """Rebuild (model, cfg, poses (N, 4, 4)) from a run's map.pt, on the CPU, ready to render."""
    d = torch.load(path, map_location="cpu", weights_only=True)
    cfg = as_config(json.loads(d["config"]))
    model = SceneModel(cfg, d["state"]["geo.bound"].numpy())
    model.load_state_dict(d["state"])
    return model, cfg, d["poses"].numpy()

def main(argv=None):
    args = vars(build_parser().parse_args(argv))
    scene_dir, out, gt_mesh = (args.pop(k, None) for k in ("scene", "out", "gt_mesh"))
    try:
        scene = load_scene(scene_dir)
        cfg = as_config({**scene.config, **args}, f"{scene_dir}/scene.json")
        scene = prepare_scene(scene, cfg)
        out = out or os.path.join("out", scene.name)
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "config.json"), "w") as f:
            json.dump(dataclasses.asdict(cfg), f, indent=1)
        start = time.perf_counter()
        m, model, est = run(cfg, scene, out)
        m.update(reconstruct(cfg, scene, frame_ids(cfg, scene), model, est, out, gt_mesh))
        m["wall_s"] = time.perf_counter() - start  # tracking, mapping and evaluation
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    with open(os.path.join(out, "metrics.json"), "w") as f:
        json.dump(m, f, indent=1)
    cols = [k for k in ("acc_cm", "comp_cm", "comp_ratio_pct", "depth_l1_cm", "psnr_db",
                        "ate_rmse_cm") if k in m]  # a row like the paper's Table 1, + PSNR, ATE
    print(f"\n  {'scene':<10}" + "".join(f"{k:>15}" for k in cols) + f"\n  {scene.name:<10}"
          + "".join(f"{m[k]:>15.3f}" for k in cols) + f"\n\n  tracking {m['track_ms_per_iter']:.1f}"
          f" ms/iter, mapping {m['map_ms_per_iter']:.1f} ms/iter, {m['fps']:.2f} frames/s, "
          f"{m['wall_s']:.1f} s in all, {m['n_params']:,} parameters ({m['n_params_2e20']:.2f} x "
          f"2^20, the paper's Table 5 'MB')\n  written to {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
