"""DF-SLAM in one file: dictionary factor grids for neural implicit dense RGB-D SLAM.

Paper: "DF-SLAM: Dictionary Factors Representation for High-Fidelity Neural Implicit Dense Visual
SLAM System" (Wei et al.). Equations are numbered (1)-(12) in the order they appear in the paper.

Included: factor grids (multi-level basis grids tiled over the scene x a coefficient grid, for
geometry and for appearance), the decoders, TSDF-to-weight conversion, depth and feature-
integration colour rendering, the four losses, constant-velocity tracking and windowed keyframe
mapping with joint pose refinement; then meshing, readers for Replica, TUM RGB-D, ScanNet and
your own folders, evaluation, a benchmark (--bench) and the CLI.
Left out on purpose: the authors' two processes (they strictly alternate, so one loop is the
same algorithm), a GUI, custom CUDA, pytorch3d / open3d / trimesh.

Shapes: R rays, S samples per ray, F feature channels, P points, K keyframes, H x W image.
Poses are camera-to-world 4x4 matrices in OpenCV camera axes (x right, y down, z forward).

    python dfslam.py --scene data/tiny
"""
import argparse
import dataclasses
import glob
import inspect
import json
import math
import os
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image, ImageDraw
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from skimage import draw, measure


# %% ---- Config: the only source of numbers ----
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
    shared_grids: bool = False  # ablation (paper Table 6): one grid set for geometry and colour
    # -- rendering (Sec. 3.1-3.2, 4; sampling from the authors)
    tr: float = 0.06  # paper: truncation distance (m); the decoder's SDF is in units of tr
    beta: float = 10.0  # paper: sharpness of the TSDF-to-density map, Eq. (2)
    n_strat: int = 32  # authors (Replica): stratified samples over [0, strat_far * D]
    n_surf: int = 8  # authors (Replica): samples around the measured depth
    strat_far: float = 1.2  # authors: stratified samples end at 1.2 x measured depth
    surf_halfwidth: float = 1.5  # authors: surface samples span D +- 1.5 tr
    detach_color_weights: bool = True  # authors (Replica): colour loss does not move geometry
    volume_rendering: bool = False  # ablation (Table 8): decode each sample, then composite
    # -- losses, Eq. (7)-(11): weights (colour, depth, free space, SDF centre, SDF tail)
    track_weights: tuple = (5.0, 0.1, 10.0, 5000.0, 50.0)  # authors' tracker (Replica)
    map_weights: tuple = (5.0, 0.1, 5.0, 2000.0, 10.0)  # authors' mapper (Replica)
    center_band: float = 0.4  # authors: SDF centre band |z - D| < 0.4 tr, tail the rest of tr
    # -- tracking (Sec. 3.3; learning rates and betas from the authors)
    track_pixels: int = 2000  # paper: R_t
    track_iters: int = 8  # paper (Replica)
    track_edge: int = 75  # authors: image border (px) left out of tracking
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
    map_lr_pose: float = 0.001  # authors: joint pose refinement
    map_betas: tuple = (0.9, 0.99)  # authors: a fresh Adam per mapping call
    joint_after: int = 4  # authors: refine window poses once more than 4 keyframes exist
    covis_pixels: int = 50  # authors: pixels back-projected to measure co-visibility
    covis_margin: int = 20  # authors: image border (px) a projection must clear
    # -- reconstruction and evaluation (authors' meshing; the field's evaluation protocol)
    mesh_voxel: float = 0.01  # authors (Replica): marching-cubes grid spacing (m)
    mesh_samples: int = 200_000  # NICE-SLAM protocol: surface samples per mesh for acc / comp
    eval_every: int = 4  # re-render every k-th input view for depth L1 and PSNR
    n_pictures: int = 3  # input | rendered | error pictures written
    render_chunk: int = 8192  # rays per batch when rendering whole images
    # -- input
    frames: int = 0  # use the first N frames (0 = all)
    stride: int = 1  # use every k-th frame
    downscale: int = 1  # shrink images and intrinsics together by this factor
    crop_edge: int = 0  # pixels cut from every border first (authors: TUM 8, ScanNet 10)
    bound_margin: float = 1.0  # metres added around a bound estimated from the first frame
    # -- run
    seed: int = 0  # same seed, same device: the same trajectory
    device: str = "auto"  # auto = cuda, then mps, then cpu
    bench_reps: int = 5  # --bench: timed repetitions of each line, after one warm-up


# Per-dataset settings: the paper's Sec. 4 (iterations; tr = 6 cm and 2000 / 4000 pixels for all),
# the authors' configs where it is silent (their SDF weight varies per scene: TUM fr1 6000, fr2 250,
# fr3 2000; ScanNet 200-500). Picked by the scene's layout, or by --preset.
PRESETS = {
    "replica": {},  # the defaults above
    "tum": dict(track_iters=15, map_iters=30, n_strat=48, detach_color_weights=False,
                track_lr_trans=0.005, track_lr_rot=0.005, map_lr_grid=0.005, crop_edge=8,
                track_weights=(5.0, 0.1, 10.0, 2000.0, 50.0),
                map_weights=(5.0, 0.1, 5.0, 2000.0, 10.0)),
    "scannet": dict(track_iters=15, map_iters=30, n_strat=48, detach_color_weights=False,
                    track_lr_trans=0.0005, track_lr_rot=0.005, crop_edge=10, mesh_voxel=0.02,
                    track_weights=(5.0, 0.1, 10.0, 500.0, 50.0),
                    map_weights=(5.0, 0.1, 5.0, 500.0, 10.0)),
}


# %% ---- Preliminaries: poses and rays ----
def hat(xi):
    """se(3) twist (..., 6) = (rho, phi) -> 4x4 matrix [[phi^, rho], [0, 0]]."""
    T = xi.new_zeros(*xi.shape[:-1], 4, 4)
    T[..., 2, 1], T[..., 0, 2], T[..., 1, 0] = xi[..., 3], xi[..., 4], xi[..., 5]
    T[..., 1, 2], T[..., 2, 0], T[..., 0, 1] = -xi[..., 3], -xi[..., 4], -xi[..., 5]
    T[..., :3, 3] = xi[..., :3]
    return T

def se3_exp(xi):
    """Exponential map of se(3): a pose increment applied on the right, T = T0 exp(xi)."""
    return torch.linalg.matrix_exp(hat(xi))

def pixel_rays(uv, K, c2w):
    """Rays through integer pixels uv (R, 2) of cameras c2w (R, 4, 4); |d_z| = 1 in the camera,
    so a sample's z_val is its depth along the optical axis, like the sensor's."""
    fx, fy, cx, cy = K
    d_cam = torch.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, torch.ones_like(uv[:, 0])], -1)
    rays_d = (c2w[:, :3, :3] @ d_cam[..., None])[..., 0]  # (R, 3)
    return c2w[:, :3, 3], rays_d

def sample_pixels(valid, n, gen):
    """n pixels per image (with replacement) uniformly over valid (B, H, W) -> (B, n, 2) uv."""
    idx = torch.multinomial(valid.flatten(1).float(), n, replacement=True, generator=gen)
    return torch.stack([idx % valid.shape[-1], idx // valid.shape[-1]], -1)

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
    """The authors' basis init: `channels` of the p^3 separable atoms cos(n k pi / p), mean-free
    for k > 0, along (D, H, W), of unit norm (p = 2 up to 7 channels) -> (1, C, R, R, R)."""
    p, n = int(channels ** (1 / 3) + 1), torch.arange(reso)
    waves = [torch.cos(n * k * math.pi / p) for k in range(p)]
    atoms_1d = [w - w.mean() if k else w for k, w in enumerate(waves)]
    picks = [part[0] for part in np.array_split(np.arange(p ** 3), channels)]  # k in base p
    vols = [torch.einsum("i,j,k->ijk", atoms_1d[k // p ** 2], atoms_1d[k // p % p], atoms_1d[k % p])
            for k in picks]
    return torch.stack([v / v.norm() for v in vols])[None]

def trilinear(grid, pos):
    """Trilinear lookup of grid (1, C, D, H, W) at pos (P, 3) = (x, y, z) in cells, inside
    [0, W-1] x [0, H-1] x [0, D-1] -> (P, C): F.grid_sample(grid, ..., align_corners=True) (a
    test checks it), done as two bilinear lookups in the z-slices stacked into one (D H, W) image,
    because torch's 2-D sampler is vectorised on CPU and its 3-D one is not. The points are split
    over the CPU threads, which the sampler parallelises."""
    _, C, D, H, W = grid.shape
    x, y, z = pos.unbind(-1)
    z0 = z.detach().floor().clamp(max=D - 2)  # the slice below each point (P,)
    rows = torch.stack([z0, z0 + 1]) * H + y  # (2, P) in the stacked image
    xy = torch.stack([x.expand_as(rows) * (2 / (W - 1)) - 1, rows * (2 / (D * H - 1)) - 1], -1)
    m, P = torch.get_num_threads() if pos.device.type == "cpu" else 1, len(pos)
    xy = F.pad(xy, (0, 0, 0, -P % m)).view(2, m, -1, 2).transpose(0, 1)  # (m, 2, P / m, 2)
    image = grid.view(1, C, D * H, W).expand(m, -1, -1, -1)  # a view: no copy
    v = F.grid_sample(image, xy, align_corners=True)  # (m, C, 2, P / m)
    v0, v1 = v.permute(2, 1, 0, 3).reshape(2, C, -1)[:, :, :P].unbind()  # (C, P) each
    return torch.lerp(v0, v1, z - z0).t()  # (P, C)

def periodic_coords(x, origin, period):
    """The authors' sawtooth map: where in its tile each point (P, 3) lies, in [0, 1)."""
    return torch.remainder(x - origin, period) / period

class FactorGrids(nn.Module):
    """One set of factor grids: multi-level basis grids B^l times one coefficient grid C."""
    def __init__(self, bound, dims, basis_resos, coeff_cells, periods, coeff_init):
        super().__init__()
        self.basis = nn.ParameterList([dct_atoms(c, r) for c, r in zip(dims, basis_resos)])
        self.coeff = nn.Parameter(torch.full((1, sum(dims), *coeff_cells[::-1]), coeff_init))
        self.register_buffer("bound", bound)  # (3, 2) world box
        self.register_buffer("periods", periods)  # (levels,) metres

    def forward(self, x):
        """Feature f(x) = b(x) * c(x), per channel, at world points x (P, 3) -> (P, F)."""
        lo, hi = self.bound[:, 0], self.bound[:, 1]
        cells = lambda grid: x.new_tensor(grid.shape[:1:-1])  # (W, H, D)
        b = torch.cat([trilinear(B, periodic_coords(x, lo, p) * (cells(B) - 1))
                       for B, p in zip(self.basis, self.periods)], -1)  # (P, F)
        pos = (x - lo) / (hi - lo) * cells(self.coeff) - 0.5  # align_corners=False: cell centres
        c = trilinear(self.coeff, pos.clamp(x.new_zeros(3), cells(self.coeff) - 1))  # border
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
            bound, cfg.basis_dims, resos, cells, max(extent) / (freqs * reso), init)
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
    """Ray feature f_a(r) = sum_i w_i f_a(x_i), Eq. (5): (R, S), (R, S, F) -> (R, F)."""
    return (weights[..., None] * feats).sum(-2)  # Eq. (5)

def render_rays(model, rays_o, rays_d, z_vals, *, beta, detach_color_weights,
                volume_rendering=False):
    """Colour (R, 3), depth (R,) and samples' SDF (R, S) of rays (R, 3) sampled at z_vals (R, S)."""
    x = (rays_o[:, None] + z_vals[..., None] * rays_d[:, None]).reshape(-1, 3)  # (R*S, 3)
    sdf = model.sdf(x).view(z_vals.shape)  # (R, S)
    weights = sdf_to_weights(sdf, beta)
    depth = render_depth(weights, z_vals)
    f_a = model.app(x).view(*z_vals.shape, -1)  # (R, S, F)
    w_c = weights.detach() if detach_color_weights else weights
    if volume_rendering:  # the ablation: decode every sample's colour, then composite
        return integrate_features(w_c, model.color_decoder(f_a)), depth, sdf
    return model.color_decoder(integrate_features(w_c, f_a)), depth, sdf  # Eq. (6)


# %% ---- Sec. 3.3: losses ----
def sample_masks(z_vals, depth, *, tr, center_band):
    """Which samples each SDF term sees (R, S): free space (in front of the truncation region),
    centre and tail of the truncation region. Samples behind D + tr get no SDF loss."""
    gap = z_vals - depth[:, None]
    front = gap < -tr
    center = gap.abs() < center_band * tr
    tail = (gap.abs() <= tr) & ~front & ~center
    return front, center, tail

def ray_mean(err, mask):
    """Mean over each ray's masked samples, then over the rays that have any: (R, S) -> ()."""
    count = mask.sum(-1)  # (R,)
    per_ray = (err * mask).sum(-1) / count.clamp(min=1)  # 0 for a ray without such samples
    return per_ray.sum() / (count > 0).sum().clamp(min=1)

def loss_terms(rgb, depth, sdf, z_vals, C, D, valid, *, tr, center_band):
    """The four losses of Eq. (7)-(10), the SDF one split into centre and tail bands.
    rgb, C (R, 3); depth, D (R,); sdf, z_vals (R, S); valid (R,) rays with usable depth."""
    front, center, tail = sample_masks(z_vals, D, tr=tr, center_band=center_band)
    front, center, tail = (m & valid[:, None] for m in (front, center, tail))
    sdf_err = (sdf * tr + z_vals - D[:, None]) ** 2  # metres^2; s is in units of tr
    return (((C - rgb) ** 2).mean(),  # Eq. (7)
            ((D - depth) ** 2 * valid).sum() / valid.sum().clamp(min=1),  # Eq. (8)
            ray_mean((sdf - 1) ** 2, front),  # Eq. (9): target s = tr, i.e. 1 in units of tr
            ray_mean(sdf_err, center),  # Eq. (10), centre band
            ray_mean(sdf_err, tail))  # Eq. (10), tail band

def total_loss(terms, weights):
    """L = lambda_c L_c + lambda_d L_d + lambda_fs L_fs + lambda_sdf L_sdf, Eq. (11)."""
    return sum(w * term for w, term in zip(weights, terms))  # Eq. (11)

def render_pixels(model, cfg, K, uv, c2w, D, gen):
    """Render pixels uv (R, 2) seen from c2w (R, 4, 4), sampling around the measured depth D
    (R,) -> rgb (R, 3), depth (R,), sdf (R, S), z_vals (R, S)."""
    rays_o, rays_d = pixel_rays(uv.float(), K, c2w)
    z_vals = sample_z(D, n_strat=cfg.n_strat, n_surf=cfg.n_surf, far=cfg.strat_far,
                      halfwidth=cfg.surf_halfwidth, tr=cfg.tr, gen=gen)
    return (*render_rays(model, rays_o, rays_d, z_vals, beta=cfg.beta,
                         detach_color_weights=cfg.detach_color_weights,
                         volume_rendering=cfg.volume_rendering), z_vals)

def frame_loss(model, cfg, K, uv, c2w, C, D, weights, outlier, gen):
    """Loss of Eq. (11) and its five terms for pixels uv (R, 2) seen from c2w (R, 4, 4) with
    measured colour C (R, 3) and depth D (R,); rays whose depth error exceeds `outlier` x the
    median skip the depth and SDF terms."""
    rgb, depth, sdf, z_vals = render_pixels(model, cfg, K, uv, c2w, D, gen)
    err = (D - depth.detach()).abs()
    valid = (D > 0) & ~(err > outlier * err.median())  # ~(>) so that outlier = inf keeps all
    terms = loss_terms(rgb, depth, sdf, z_vals, C, D, valid, tr=cfg.tr, center_band=cfg.center_band)
    return total_loss(terms, weights), terms


# %% ---- Sec. 3.3: tracking ----
def const_velocity(T_prev, T_prev2):
    """Constant-velocity initialisation, Eq. (12): T_i = T_{i-1} T_{i-2}^-1 T_{i-1}."""
    return T_prev @ torch.linalg.inv(T_prev2) @ T_prev  # Eq. (12)

def track(model, cfg, K, colour, depth, T_init, gen):
    """Pose-only optimisation of one frame (H, W, 3), (H, W) on the frozen map, starting from
    T_init (4, 4); returns the pose with the lowest loss seen (as the authors do) and that loss."""
    e, (H, W) = cfg.track_edge, depth.shape
    usable = torch.zeros_like(depth, dtype=torch.bool)
    usable[e:H - e, e:W - e] = depth[e:H - e, e:W - e] > 0  # valid depth, off the border
    rho = torch.zeros(3, device=depth.device, requires_grad=True)  # translation increment (m)
    phi = torch.zeros(3, device=depth.device, requires_grad=True)  # rotation increment (rad)
    opt = torch.optim.Adam([{"params": [rho], "lr": cfg.track_lr_trans},
                            {"params": [phi], "lr": cfg.track_lr_rot}], betas=cfg.track_betas)
    best_loss, best_T = torch.tensor(float("inf"), device=depth.device), T_init
    model.requires_grad_(False)  # the map is frozen: no gradients into grids or decoders
    for _ in range(cfg.track_iters):
        T = T_init @ se3_exp(torch.cat([rho, phi]))
        uv = sample_pixels(usable[None], cfg.track_pixels, gen)[0]  # (R, 2)
        C, D = colour[uv[:, 1], uv[:, 0]], depth[uv[:, 1], uv[:, 0]]
        loss, _ = frame_loss(model, cfg, K, uv, T.expand(len(uv), 4, 4), C, D,
                             cfg.track_weights, cfg.track_outlier, gen)
        better = loss.detach() < best_loss  # kept on the device: no host sync per iteration
        best_loss = torch.where(better, loss.detach(), best_loss)
        best_T = torch.where(better, T.detach(), best_T)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.requires_grad_(True)
    return best_T, best_loss


# %% ---- Sec. 3.3: mapping ----
def covisibility(points, c2w, K, H, W, margin):
    """Fraction of world points (P, 3) that land inside each camera c2w (K, 4, 4) -> (K,)."""
    fx, fy, cx, cy = K
    p = (points[None] - c2w[:, None, :3, 3]) @ c2w[:, :3, :3]  # camera coordinates (K, P, 3)
    z = p[..., 2].clamp(min=1e-6)
    u, v = fx * p[..., 0] / z + cx, fy * p[..., 1] / z + cy
    inside = ((p[..., 2] > 0) & (u > margin) & (u < W - 1 - margin)
              & (v > margin) & (v < H - 1 - margin))
    return inside.float().mean(-1)

def select_window(overlap, size):
    """Window keyframes: the size-2 keyframes (last one excluded) that see most of the current
    frame, ranked by overlap (K,), then the last keyframe; sorted oldest first."""
    rest = overlap[:-1]
    ranked = torch.argsort(rest, descending=True, stable=True)[:max(size - 2, 0)]
    return sorted(ranked[rest[ranked] > 0].tolist()) + [len(overlap) - 1]

def map_window(model, cfg, K, colours, depths, c2w, iters, n_fixed, gen):
    """Optimise the map with the poses c2w (F, 4, 4) of window frames colours (F, H, W, 3),
    depths (F, H, W), the first n_fixed held; returns the poses and the last loss."""
    n_frames = len(c2w)
    xi = torch.zeros(n_frames, 6, device=c2w.device, requires_grad=n_frames > n_fixed)
    free = (torch.arange(n_frames, device=c2w.device) >= n_fixed).float()[:, None]  # (F, 1)
    grids = [p for name, p in model.named_parameters() if "decoder" not in name]  # each once
    decoders = [p for name, p in model.named_parameters() if "decoder" in name]
    opt = torch.optim.Adam([{"params": grids, "lr": cfg.map_lr_grid},  # fresh every call
                            {"params": decoders, "lr": cfg.map_lr_mlp},  # (as the authors)
                            {"params": [xi], "lr": cfg.map_lr_pose}], betas=cfg.map_betas)
    n = max(cfg.map_pixels // n_frames, 1)
    fid = torch.arange(n_frames, device=c2w.device).repeat_interleave(n)  # (R,)
    loss = torch.zeros(())
    for _ in range(iters):
        T = c2w @ se3_exp(xi * free)  # (F, 4, 4)
        uv = sample_pixels(depths > 0, n, gen).reshape(-1, 2)  # (R, 2)
        C, D = colours[fid, uv[:, 1], uv[:, 0]], depths[fid, uv[:, 1], uv[:, 0]]
        loss, _ = frame_loss(model, cfg, K, uv, T[fid], C, D, cfg.map_weights, float("inf"), gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return (c2w @ se3_exp(xi * free)).detach(), loss.detach()


# %% ---- The SLAM loop ----
def map_keyframe(model, cfg, K, keyframes, colour, depth, T, gen):
    """Map the current frame over its window and make it a keyframe; keyframes is a list of
    [colour, depth, c2w] whose poses the joint refinement updates. Returns (pose, loss, iters)."""
    if not keyframes:  # first frame: pose fixed, map only
        window, iters, n_fixed = [], cfg.map_iters_first, 1
    else:
        uv = sample_pixels((depth > 0)[None], cfg.covis_pixels, gen)[0]
        rays_o, rays_d = pixel_rays(uv.float(), K, T.expand(len(uv), 4, 4))
        pts = rays_o + depth[uv[:, 1], uv[:, 0], None] * rays_d  # back-projected (P, 3)
        overlap = covisibility(pts, torch.stack([kf[2] for kf in keyframes]), K, *depth.shape,
                               cfg.covis_margin)
        window, iters = select_window(overlap, cfg.map_window), cfg.map_iters
        n_fixed = 1 if len(keyframes) > cfg.joint_after else len(window) + 1
    frames = [keyframes[k] for k in window] + [[colour, depth, T]]
    colours, depths, poses = (torch.stack(parts) for parts in zip(*frames))
    poses, loss = map_window(model, cfg, K, colours, depths, poses, iters, n_fixed, gen)
    for k, pose in zip(window, poses):
        keyframes[k][2] = pose
    keyframes.append([colour, depth, poses[-1]])
    return poses[-1], loss.item(), iters

def frame_ids(cfg, scene):
    """Indices of the frames a run uses: every stride-th, the first `frames` of them."""
    return list(range(0, len(scene.colour_paths), cfg.stride))[:cfg.frames or None]

def run(cfg, scene, out_dir, log=print):
    """Track every frame, map every k-th over a co-visible window, and write the trajectory as it
    goes. Returns the metrics dict, the model and the estimated poses (N, 4, 4)."""
    device, ids = pick_device(cfg.device), frame_ids(cfg, scene)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator(device).manual_seed(cfg.seed)
    model = SceneModel(cfg, scene.bound).to(device)
    n_params = sum(p.numel() for p in model.parameters())
    log(f"{scene.name}: {len(ids)} frames, {scene.W}x{scene.H}, {device}, {n_params:,} parameters")
    gt = None if scene.poses is None else torch.tensor(scene.poses[ids], dtype=torch.float32)
    est, keyframes, clock = [], [], np.zeros(4)  # clock: track s, iters, map s, iters
    start = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "traj_est.txt"), "w") as traj:
        for n, i in enumerate(ids):
            colour, depth = (t.to(device) for t in read_frame(scene, i))
            has_depth = bool((depth > 0).any())  # without it: constant velocity, no mapping
            t0 = time.perf_counter()
            track_loss, map_loss = "-" if has_depth else "no depth", "-"
            if n == 0:
                T = (gt[0] if gt is not None else torch.eye(4)).to(device)  # the map's origin
            else:
                T = est[-1] if n == 1 else const_velocity(est[-1], est[-2])
                if has_depth:
                    T, loss = track(model, cfg, scene.K, colour, depth, T, gen)
                    track_loss, clock[1] = f"{loss.item():.5f}", clock[1] + cfg.track_iters
            t1 = time.perf_counter()
            if (n % cfg.map_every == 0 or n == len(ids) - 1) and has_depth:
                T, loss, iters = map_keyframe(model, cfg, scene.K, keyframes, colour, depth, T, gen)
                map_loss = f"{loss:.5f}"
                clock[3] += iters
            t2 = time.perf_counter()
            clock[[0, 2]] += (t1 - t0, t2 - t1)
            est.append(T)
            traj.write(tum_line(scene.timestamps[i], T.cpu().double().numpy()) + "\n")
            traj.flush()
            dist = float("nan") if gt is None else 100 * (T.cpu() - gt[n])[:3, 3].norm()
            log(f"frame {n + 1:4d}/{len(ids)}  track {track_loss:>7} ({1e3 * (t1 - t0):4.0f} ms)"
                f"  map {map_loss:>7} ({1e3 * (t2 - t1):5.0f} ms)  |t - t_gt| {dist:5.2f} cm")
    wall = time.perf_counter() - start
    est = torch.stack(est).cpu().double().numpy()
    metrics = {"n_frames": len(ids), "n_params": n_params, "n_params_2e20": n_params / 2 ** 20,
               "wall_s": wall, "fps": len(ids) / wall, "track_ms_per_iter": 1e3 * clock[0] /
               max(clock[1], 1), "map_ms_per_iter": 1e3 * clock[2] / max(clock[3], 1)}
    if gt is not None:  # traj_gt.txt and ATE over the frames with finite ground truth
        gt, ok = gt.double().numpy(), torch.isfinite(gt).all(2).all(1).numpy()
        with open(os.path.join(out_dir, "traj_gt.txt"), "w") as f:
            f.writelines(tum_line(scene.timestamps[i], g) + "\n" for i, g in
                         zip(np.array(ids)[ok], gt[ok]))
        metrics.update(ate(est[ok, :3, 3], gt[ok, :3, 3]))
    return metrics, model, est


# %% ---- Reconstruction: mesh, culling, pictures, map.pt ----
def extract_mesh(model, bound, voxel, chunk):
    """Marching cubes of the SDF at `voxel` spacing inside bound (3, 2), queried one x-slice at a
    time -> verts (V, 3), faces (F, 3), vertex colours (V, 3) uint8 decoded from f_a(v)."""
    dev = next(model.parameters()).device
    axes = [torch.arange(lo, hi + 1e-9, voxel, dtype=torch.float32) for lo, hi in bound]
    yz = torch.cartesian_prod(axes[1], axes[2])  # (Y * Z, 2)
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

def view_picture(colour, rgb, depth, d_hat, tr):
    """Input | rendered | error, colour above (error x 4) and depth below (error full scale
    2 tr), colour-mapped -> (2H, 3W, 3) uint8, enlarged to about 720 pixels wide."""
    stops = np.array([[13, 8, 90], [25, 100, 150], [50, 180, 115], [240, 230, 40]])  # blue-yellow
    colormap = lambda x: np.stack([np.interp(np.clip(x, 0, 1), np.linspace(0, 1, 4), stops[:, c])
                                   for c in range(3)], -1).astype(np.uint8)
    to8 = lambda a: (np.clip(a, 0, 1) * 255).astype(np.uint8)
    top = [to8(colour), to8(rgb), colormap(4 * np.abs(rgb - colour).mean(-1))]
    bottom = [colormap(depth / depth.max()), colormap(d_hat / depth.max()),
              colormap((depth > 0) * np.abs(d_hat - depth) / (2 * tr))]
    image = np.concatenate([np.concatenate(top, 1), np.concatenate(bottom, 1)])
    k = -(-720 // image.shape[1])
    return image.repeat(k, 0).repeat(k, 1)

def polylines(tracks, title, size=480):
    """Polylines tracks = [(points (N, 2) in [0, 1]^2, rgb)] on a dark square, title at the top."""
    image = np.full((size, size, 3), 30, np.uint8)
    for pts, colour in tracks:
        q = (pts * (size - 60) + 30).astype(int)
        for (x0, y0), (x1, y1) in zip(q[:-1], q[1:]):
            rr, cc, val = draw.line_aa(size - 1 - y0, x0, size - 1 - y1, x1)
            image[rr, cc] = val[:, None] * colour + (1 - val[:, None]) * image[rr, cc]
    picture = Image.fromarray(image)
    ImageDraw.Draw(picture).text((10, 8), title, fill=(255, 255, 255))
    return np.asarray(picture)

def trajectory_picture(est_t, gt_t):
    """Top view of the ground-truth (white) and aligned estimated (orange) camera centres."""
    R, t = align_rigid(est_t, gt_t)
    ate_cm, est_t = ate(est_t, gt_t)["ate_rmse_cm"], est_t @ R.T + t
    axes = np.sort(np.argsort(gt_t.std(0))[1:])  # drop the axis the cameras move least along
    lo = np.concatenate([gt_t, est_t])[:, axes].min(0)
    span = max(np.ptp(np.concatenate([gt_t, est_t])[:, axes], 0).max(), 1e-6)
    return polylines([((gt_t[:, axes] - lo) / span, (255, 255, 255)),
                      ((est_t[:, axes] - lo) / span, (255, 140, 0))],
                     f"ATE RMSE {ate_cm:.2f} cm (white: ground truth, orange: estimate, aligned)")

def save_map(path, model, cfg, poses):
    """The map, decoders and poses as a plain dict: torch.load(path, weights_only=True)."""
    torch.save({"state": model.state_dict(), "poses": torch.as_tensor(poses),
                "config": json.dumps(dataclasses.asdict(cfg))}, path)

def load_map(path):
    """Rebuild (model, cfg, poses (N, 4, 4)) from a map.pt, on the CPU, ready to render."""
    d = torch.load(path, map_location="cpu", weights_only=True)
    cfg = as_config(json.loads(d["config"]))
    model = SceneModel(cfg, d["state"]["geo.bound"].numpy())
    model.load_state_dict(d["state"])
    return model, cfg, d["poses"].numpy()

def reconstruct(cfg, scene, ids, model, est, out_dir, gt_mesh=None):
    """After the run: the culled mesh.ply with accuracy / completion, depth L1 and PSNR of input
    views re-rendered at their estimated poses, pictures, and map.pt. Returns the metrics."""
    dev = next(model.parameters()).device
    gen = torch.Generator(dev).manual_seed(cfg.seed)
    views = lambda poses: ((p, read_frame(scene, i)[1].numpy()) for i, p in zip(ids, poses))
    verts, faces, rgb = extract_mesh(model, scene.bound, cfg.mesh_voxel, cfg.render_chunk)
    used, faces = cull_unseen(verts, faces, views(est), scene.K, cfg.tr)
    write_ply(os.path.join(out_dir, "mesh.ply"), verts[used], faces, rgb[used])
    metrics, gt_mesh = {}, gt_mesh or scene.gt_mesh
    if gt_mesh and scene.poses is not None and len(faces):
        g_verts, g_faces, _ = read_ply(gt_mesh)  # culled like ours, at the ground-truth poses
        g_used, g_faces = cull_unseen(g_verts, g_faces, views(scene.poses[ids]), scene.K, cfg.tr)
        metrics.update(mesh_metrics((verts[used], faces), (g_verts[g_used], g_faces),
                                    cfg.mesh_samples, cfg.seed))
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
            iio.imwrite(os.path.join(out_dir, f"view_{ids[n]:06d}.png"), view_picture(
                *(t.cpu().numpy() for t in (colour, rgb_hat, depth, d_hat)), cfg.tr))
    metrics.update(depth_l1_cm=float(np.mean(l1)), psnr_db=float(np.mean(psnr)))
    ok = None if scene.poses is None else np.isfinite(scene.poses[ids]).all((1, 2))
    if ok is not None and ok.sum() > 2:
        iio.imwrite(os.path.join(out_dir, "trajectory.png"),
                    trajectory_picture(est[ok, :3, 3], scene.poses[ids][ok, :3, 3]))
    save_map(os.path.join(out_dir, "map.pt"), model, cfg, est)
    return metrics


# %% ---- Data: scene layouts ----
CAMERAS = {  # each layout's standard camera: NICE-SLAM's Replica, TUM's freiburg 1-3, ScanNet's
    "replica": dict(H=680, W=1200, fx=600.0, fy=600.0, cx=599.5, cy=339.5, depth_scale=6553.5),
    "freiburg1": dict(H=480, W=640, fx=517.3, fy=516.5, cx=318.6, cy=255.3, depth_scale=5000.0),
    "freiburg2": dict(H=480, W=640, fx=520.9, fy=521.0, cx=325.1, cy=249.7, depth_scale=5000.0),
    "freiburg3": dict(H=480, W=640, fx=535.4, fy=539.2, cx=320.1, cy=247.6, depth_scale=5000.0),
    "scannet": dict(H=480, W=640, fx=577.590698, fy=578.729797, cx=318.905426, cy=242.683609,
                    depth_scale=1000.0)}
TUM_DISTORTION = {"freiburg1": (0.2624, -0.9531, -0.0054, 0.0026, 1.1633),  # OpenCV k1 k2 p1 p2 k3
                  "freiburg2": (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)}  # (colour only)
ROOM0_BOUND = [[-2.9, 8.9], [-3.2, 5.5], [-3.5, 3.3]]  # the authors' Replica room0 bound (m)
TUM_MAX_DT = 0.08  # s: the peers' tolerance when pairing RGB with depth and pose timestamps

@dataclasses.dataclass
class Scene:
    """An RGB-D sequence, whatever its layout. poses: ground-truth camera-to-world (N, 4, 4) in
    OpenCV axes (x right, y down, z forward), NaN where unknown, or None. H, W, K = (fx, fy, cx,
    cy) describe the frames read_frame returns (after prepare_scene's crop and downscale)."""
    name: str
    layout: str  # replica, tum or scannet: picks the preset
    colour_paths: list
    depth_paths: list
    timestamps: list  # traj_est.txt's first column: TUM's own, else the frame index
    poses: np.ndarray
    H: int
    W: int
    K: tuple
    depth_scale: float
    bound: np.ndarray  # (3, 2) metres, or None: prepare_scene estimates one
    config: dict  # Config overrides from scene.json
    gt_mesh: str = None
    distortion: tuple = None  # (fx, fy, cx, cy, k1, k2, p1, p2, k3) of the source colour camera
    colour_to_depth: bool = False  # colour is resized to the depth's size (ScanNet)
    crop: int = 0
    downscale: int = 1

class InputError(Exception):
    """Bad input: main prints the message (naming the file) and exits with status 2."""

def read_table(path, dtype=float):
    """A text table ('#' lines are comments), its errors named after the file -> (N, columns)."""
    try:
        rows = [ln.split() for ln in Path(path).read_text().splitlines()
                if ln.strip() and not ln.lstrip().startswith("#")]
        return np.array(rows, dtype).reshape(len(rows), -1)
    except (ValueError, OSError) as e:
        raise InputError(f"{path}: {e}") from None

def make_scene(path, layout, camera, colour, depth, stamps, poses, **extra):
    """The Scene of a reader's files: scene.json, if there, overrides the layout's camera and adds
    a bound and Config overrides; mesh_gt.ply beside it is the ground-truth mesh."""
    if not colour or len(colour) != len(depth):
        raise InputError(f"{path}: {len(colour)} colour and {len(depth)} depth frames")
    meta_path, mesh = os.path.join(path, "scene.json"), os.path.join(path, "mesh_gt.ply")
    try:
        meta = {**camera, **(json.loads(Path(meta_path).read_text()) if os.path.exists(meta_path)
                             else {})}
    except ValueError as e:
        raise InputError(f"{meta_path}: not valid JSON ({e})") from None
    keys = ("H", "W", "fx", "fy", "cx", "cy", "depth_scale")
    if set(meta) - {*keys, "bound", "config"} or set(keys) - set(meta):
        raise InputError(f"{meta_path}: needs {list(keys)} for this camera, may have 'bound' and "
                         f"'config', has {sorted(meta)}")
    K = tuple(float(meta[k]) for k in ("fx", "fy", "cx", "cy"))
    try:
        bound = np.array(meta["bound"], float).reshape(3, 2) if "bound" in meta else None
    except (ValueError, TypeError):
        raise InputError(f"{meta_path}: 'bound' is not [[xmin, xmax], [ymin, ymax], [zmin, zmax]]"
                         ) from None
    if extra.get("distortion"):
        extra["distortion"] = K + extra["distortion"]
    return Scene(os.path.basename(os.path.normpath(path)), layout, colour, depth, stamps, poses,
                 int(meta["H"]), int(meta["W"]), K, float(meta["depth_scale"]), bound,
                 meta.get("config", {}), mesh if os.path.exists(mesh) else None, **extra)

def load_replica(path):
    """Replica as NICE-SLAM preprocessed it: results/frame*.{jpg,png}, results/depth*.png and
    traj.txt (a camera-to-world 4x4 a line, optional)."""
    res = os.path.join(path, "results")
    colour = sorted(glob.glob(f"{res}/frame*.jpg") + glob.glob(f"{res}/frame*.png"))
    depth, traj, poses = sorted(glob.glob(f"{res}/depth*.png")), f"{path}/traj.txt", None
    if os.path.exists(traj):
        rows = read_table(traj)
        if rows.shape[1] != 16 or len(rows) < len(colour):
            raise InputError(f"{traj}: {len(rows)} lines of {rows.shape[1]} numbers for "
                             f"{len(colour)} frames (want 16 a line)")
        poses = rows[:len(colour)].reshape(-1, 4, 4)
    return make_scene(path, "replica", CAMERAS["replica"], colour, depth,
                      list(range(len(colour))), poses)

def nearest(t, ref):
    """Index of the nearest entry of sorted ref (M,) to each t (N,), and its distance."""
    j = np.clip(np.searchsorted(ref, t), 1, len(ref) - 1)
    j -= (t - ref[j - 1]) < (ref[j] - t)
    return j, np.abs(ref[j] - t)

def load_tum(path):
    """TUM RGB-D: rgb.txt, depth.txt, groundtruth.txt ('t tx ty tz qx qy qz qw', optional); each
    RGB frame takes the nearest depth and pose within TUM_MAX_DT; camera by freiburg1/2/3 in the
    folder name (or scene.json)."""
    rgb, dep = (read_table(os.path.join(path, f), dtype=str) for f in ("rgb.txt", "depth.txt"))
    t_rgb = rgb[:, 0].astype(float)
    j, gap = nearest(t_rgb, dep[:, 0].astype(float))
    keep, gt_path, poses = gap < TUM_MAX_DT, os.path.join(path, "groundtruth.txt"), None
    if os.path.exists(gt_path):
        gt = read_table(gt_path)
        k, gap = nearest(t_rgb, gt[:, 0])
        keep &= gap < TUM_MAX_DT
        poses = np.tile(np.eye(4), (keep.sum(), 1, 1))
        poses[:, :3, :3] = Rotation.from_quat(gt[k[keep], 4:8]).as_matrix()  # scalar last
        poses[:, :3, 3] = gt[k[keep], 1:4]
    name = os.path.basename(os.path.normpath(path))
    cam = next((c for c in ("freiburg1", "freiburg2", "freiburg3") if c in name), None)
    return make_scene(path, "tum", CAMERAS.get(cam, {}), [os.path.join(path, f) for f in
                      rgb[keep, 1]], [os.path.join(path, f) for f in dep[j[keep], 1]],
                      list(rgb[keep, 0]), poses, distortion=TUM_DISTORTION.get(cam))

def load_scannet(path):
    """ScanNet as SensReader exports it, directly or under frames/: color/N.jpg, depth/N.png
    (mm), pose/N.txt (camera-to-world, -inf where unknown), intrinsic/intrinsic_color.txt."""
    root = os.path.join(path, "frames") if os.path.isdir(os.path.join(path, "frames")) else path
    stem = lambda p: int(Path(p).stem) if Path(p).stem.isdigit() else -1  # N is not zero-padded
    files = lambda sub, ext: sorted(glob.glob(f"{root}/{sub}/*.{ext}"), key=stem)
    colour, depth, pose_files = files("color", "jpg"), files("depth", "png"), files("pose", "txt")
    poses, cam, intr = None, dict(CAMERAS["scannet"]), f"{root}/intrinsic/intrinsic_color.txt"
    if pose_files:
        if len(pose_files) != len(colour):
            raise InputError(f"{root}/pose: {len(pose_files)} poses for {len(colour)} frames")
        poses = np.stack([read_table(p).reshape(4, 4) for p in pose_files])
    if os.path.exists(intr) and colour and depth:  # colour intrinsics scaled to the depth's size
        (hc, wc), (hd, wd) = (iio.improps(p).shape[:2] for p in (colour[0], depth[0]))
        Kc, sx, sy = read_table(intr), wd / wc, hd / hc
        cam.update(H=hd, W=wd, fx=Kc[0, 0] * sx, fy=Kc[1, 1] * sy, cx=(Kc[0, 2] + 0.5) * sx - 0.5,
                   cy=(Kc[1, 2] + 0.5) * sy - 0.5)
    return make_scene(path, "scannet", cam, colour, depth, [stem(p) for p in colour], poses,
                      colour_to_depth=True)

def load_scene(path):
    """Read a scene folder, telling its layout apart by what it holds."""
    if not os.path.isdir(path):
        raise InputError(f"{path}: no such folder")
    has = lambda *names: any(os.path.exists(os.path.join(path, n)) for n in names)
    if has("results"):
        return load_replica(path)
    if has("rgb.txt"):
        return load_tum(path)
    if has("color", "frames/color"):
        return load_scannet(path)
    raise InputError(f"{path}: not a known layout (looked for results/ of Replica, rgb.txt of "
                     f"TUM RGB-D, color/ or frames/color/ of ScanNet)")

def prepare_scene(scene, cfg, log=print):
    """Apply cfg's crop and downscale to the camera, check the first frame and its pose, and
    estimate a bound when there is none: frame 0's back-projected depth plus a margin."""
    e, s, (fx, fy, cx, cy) = cfg.crop_edge, cfg.downscale, scene.K
    c = (s - 1) / 2  # a block's centre, in source pixels
    scene = dataclasses.replace(scene, crop=e, downscale=s, H=(scene.H - 2 * e) // s,
                                W=(scene.W - 2 * e) // s,
                                K=(fx / s, fy / s, (cx - e - c) / s, (cy - e - c) / s))
    ids = frame_ids(cfg, scene)
    if 2 * cfg.track_edge >= min(scene.H, scene.W):
        raise InputError(f"{scene.name}: track_edge {cfg.track_edge} leaves no pixels of the "
                         f"{scene.W}x{scene.H} frames to track (set --track-edge)")
    if not ids:
        raise InputError(f"{scene.name}: no frames (frames={cfg.frames}, stride={cfg.stride})")
    _, depth = read_frame(scene, ids[0])
    if not (depth > 0).any():
        raise InputError(f"{scene.depth_paths[ids[0]]}: no valid depth in the first frame")
    T0 = np.eye(4) if scene.poses is None else scene.poses[ids[0]]
    if not np.isfinite(T0).all():
        raise InputError(f"{scene.name}: the first frame's ground-truth pose is not finite")
    if scene.bound is None:
        v, u = torch.nonzero(depth > 0, as_tuple=True)
        rays_o, rays_d = pixel_rays(torch.stack([u, v], -1).float(), scene.K,
                                    torch.tensor(T0, dtype=torch.float32).expand(len(u), 4, 4))
        pts = torch.cat([rays_o[:1], rays_o + depth[v, u, None] * rays_d]).numpy()
        bound = np.stack([pts.min(0) - cfg.bound_margin, pts.max(0) + cfg.bound_margin], 1)
        scene = dataclasses.replace(scene, bound=bound.round(2))
        log(f"{scene.name}: no bound given; estimated {scene.bound.tolist()} from the first "
            f"frame's depth + {cfg.bound_margin} m (set 'bound' in scene.json to pin it)")
    if not ((scene.bound[:, 0] < T0[:3, 3]) & (T0[:3, 3] < scene.bound[:, 1])).all():
        raise InputError(f"{scene.name}: the bound {scene.bound.tolist()} does not contain the "
                         f"first camera at {T0[:3, 3].round(3).tolist()}")
    return scene

def undistort(colour, camera):
    """Colour (H, W, 3) float through OpenCV's lens model, camera = (fx, fy, cx, cy, k1, k2, p1,
    p2, k3): each output pixel samples (bilinear) where the lens imaged its ray."""
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = camera
    v, u = np.mgrid[:colour.shape[0], :colour.shape[1]]
    x, y = (u - cx) / fx, (v - cy) / fy
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([map_coordinates(colour[..., k], [yd * fy + cy, xd * fx + cx], order=1,
                                     mode="nearest") for k in range(3)], -1)

def read_frame(scene, i):
    """Colour (H, W, 3) in [0, 1] and depth (H, W) in metres of frame i, float32 tensors: colour
    undistorted or resized to depth's size where the layout says so; both cropped; then s x s
    blocks averaged (colour) or, depth, the block's middle value where the whole block is valid."""
    try:
        colour, depth = iio.imread(scene.colour_paths[i])[..., :3], iio.imread(scene.depth_paths[i])
    except Exception as e:  # imageio raises many kinds; name the file, not the library
        raise InputError(f"{scene.colour_paths[i]} / {scene.depth_paths[i]}: unreadable ({e})")
    if scene.colour_to_depth and colour.shape[:2] != depth.shape:
        colour = np.asarray(Image.fromarray(colour).resize(depth.shape[::-1], Image.BILINEAR))
    colour, depth = colour.astype(np.float32) / 255, depth.astype(np.float32) / scene.depth_scale
    if scene.distortion:
        colour = undistort(colour, scene.distortion)
    e, s, (H, W) = scene.crop, scene.downscale, (scene.H, scene.W)
    if colour.shape[:2] != depth.shape or ((np.array(depth.shape) - 2 * e) // s != (H, W)).any():
        raise InputError(f"{scene.colour_paths[i]}: colour {colour.shape[:2]} and depth "
                         f"{depth.shape} do not match the camera's {scene.H}x{scene.W}")
    blocks = lambda a: a[e:e + H * s, e:e + W * s].reshape(H, s, W, s, -1).swapaxes(1, 2)
    d = blocks(depth).reshape(H, W, -1)  # (H, W, s s)
    depth = np.where(d.min(-1) > 0, np.sort(d, -1)[..., s * s // 2], 0)
    return torch.from_numpy(blocks(colour).mean((2, 3))), torch.from_numpy(depth)


# %% ---- Evaluation ----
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

def mesh_metrics(rec, gt, n, seed):
    """Accuracy, completion (cm), completion ratio (% of gt samples within 5 cm) of meshes
    rec, gt = (verts, faces), from n area-weighted samples on each."""
    p_rec, p_gt = sample_surface(*rec, n, seed), sample_surface(*gt, n, seed)
    acc, comp = cKDTree(p_gt).query(p_rec)[0], cKDTree(p_rec).query(p_gt)[0]
    return {"acc_cm": 100 * float(acc.mean()), "comp_cm": 100 * float(comp.mean()),
            "comp_ratio_pct": 100 * float((comp < 0.05).mean())}

PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2",
             "ushort": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
             "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8"}

def write_ply(path, verts, faces, colours):
    """Binary little-endian PLY: float x y z, uchar red green blue, triangle faces."""
    v = np.zeros(len(verts), [("xyz", "<f4", 3), ("rgb", "u1", 3)])
    f = np.zeros(len(faces), [("n", "u1"), ("idx", "<i4", 3)])
    v["xyz"], v["rgb"], f["n"], f["idx"] = verts, colours, 3, faces
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
              "property float x\nproperty float y\nproperty float z\nproperty uchar red\n"
              f"property uchar green\nproperty uchar blue\nelement face {len(f)}\n"
              "property list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as out:
        out.write(header.encode("ascii") + v.tobytes() + f.tobytes())

def read_ply(path):
    """Vertices (V, 3), triangles (F, 3), colours (V, 3) or None of an ASCII or binary LE PLY
    (a vertex element, then a face element of one list property)."""
    with open(path, "rb") as fh:
        head, _, body = fh.read().partition(b"end_header\n")
    header = head.decode("ascii", "replace").splitlines()
    words = [ln.split() for ln in header]
    count = {w[1]: int(w[2]) for w in words if w[0] == "element"}
    props = [w[1:] for w in words if w[0] == "property"]
    nv, nf, vprops, (_, n_type, i_type, _) = count["vertex"], count["face"], props[:-1], props[-1]
    names = [name for _, name in vprops]
    if header[1] == "format ascii 1.0":
        rows = body.split()
        v = np.array(rows[:nv * len(names)], float).reshape(nv, -1)
        f = np.array(rows[nv * len(names):][:4 * nf], np.int64).reshape(nf, 4)[:, 1:]
    elif header[1] == "format binary_little_endian 1.0":
        vd = np.dtype([(name, PLY_TYPES[t]) for t, name in vprops])
        v = np.stack([np.frombuffer(body, vd, nv)[name].astype(float) for name in names], 1)
        f = np.frombuffer(body, [("n", PLY_TYPES[n_type]), ("i", PLY_TYPES[i_type], 3)], nf,
                          nv * vd.itemsize)["i"]
    else:
        raise InputError(f"{path}: {header[1]!r} is not a PLY format this reader knows")
    col = [names.index(c) for c in ("red", "green", "blue") if c in names]
    return v[:, :3], f.astype(np.int64), v[:, col].astype(np.uint8) if len(col) == 3 else None


# %% ---- Benchmark (python dfslam.py --bench) ----
def median_time(fn, reps, device):
    """Median wall seconds of fn() over reps calls, after one warm-up call."""
    times = []
    for _ in range(reps + 1):
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))

def bench(cfg, bound, H, W):
    """Seconds per tracking and mapping iteration at cfg's settings on a synthetic frame (depth
    1-3 m, random colour; a whole call, optimiser set-up included, over its iterations), their
    floor (the same field queries, forward and backward, alone), the lookup both ways, and
    rendering the mapping batch with feature integration and with volume rendering."""
    dev = pick_device(cfg.device)
    gen = torch.Generator(dev).manual_seed(cfg.seed)
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    model = SceneModel(cfg, bound).to(dev)
    K, c2w = (W / 2, W / 2, (W - 1) / 2, (H - 1) / 2), torch.eye(4, device=dev)
    depth = 1 + 2 * torch.rand(2, H, W, generator=gen, device=dev)
    colour = torch.rand(2, H, W, 3, generator=gen, device=dev)
    S = cfg.n_strat + cfg.n_surf
    lo, hi = (torch.tensor(b, dtype=torch.float32, device=dev) for b in np.array(bound).T)
    def floor(rays, grids):  # sdf of R S points, colour of R rays, backward into x (and grids)
        model.requires_grad_(grids)
        x = (lo + (hi - lo) * torch.rand(rays * S, 3, generator=gen, device=dev)).requires_grad_()
        f_a = model.app(x).view(rays, S, -1).mean(1)
        (model.sdf(x).sum() + model.color_decoder(f_a).sum()).backward()
        model.requires_grad_(True)
    def lookup(fast, P=cfg.map_pixels * S):  # the finest geometry basis grid, with its gradient
        B = model.geo.basis[-1]
        pos = torch.rand(P, 3, generator=gen, device=dev) * (B.shape[-1] - 1)
        u = (2 * pos / (B.shape[-1] - 1) - 1).view(1, 1, 1, -1, 3)
        out = trilinear(B, pos) if fast else F.grid_sample(B, u, align_corners=True)
        out.sum().backward()
    uv = torch.stack([torch.randint(0, W, (cfg.map_pixels,), generator=gen, device=dev),
                      torch.randint(0, H, (cfg.map_pixels,), generator=gen, device=dev)], -1)
    def render(c):  # colour and depth of the mapping batch, no gradient
        with torch.no_grad():
            render_pixels(model, c, K, uv, c2w.expand(len(uv), 4, 4), depth[0, uv[:, 1], uv[:, 0]],
                          gen)
    calls = [  # name, call, iterations a call (a whole tracking / mapping call, as in the run)
        ("track_iter", lambda: track(model, cfg, K, colour[0], depth[0], c2w, gen),
         cfg.track_iters),
        ("track_floor", lambda: floor(cfg.track_pixels, False), 1),
        ("map_iter", lambda: map_window(model, cfg, K, colour, depth, c2w.repeat(2, 1, 1),
                                        cfg.map_iters, 1, gen), cfg.map_iters),
        ("map_floor", lambda: floor(cfg.map_pixels, True), 1),
        ("lookup_stacked_2d", lambda: lookup(True), 1),
        ("lookup_grid_sample_3d", lambda: lookup(False), 1),
        ("render_feature_integration", lambda: render(cfg), 1),
        ("render_volume", lambda: render(dataclasses.replace(cfg, volume_rendering=True)), 1)]
    t = {name: median_time(fn, cfg.bench_reps if k == 1 else 1, dev) / k for name, fn, k in calls}
    n_params = sum(p.numel() for p in model.parameters())
    t.update(track_ratio=t["track_iter"] / t["track_floor"],
             map_ratio=t["map_iter"] / t["map_floor"],
             lookup_ratio=t["lookup_grid_sample_3d"] / t["lookup_stacked_2d"],
             render_ratio=t["render_volume"] / t["render_feature_integration"],
             n_params=n_params, n_params_2e20=n_params / 2 ** 20, rays_track=cfg.track_pixels,
             rays_map=cfg.map_pixels, samples=S)
    if dev.type == "cuda":
        t["peak_gb"] = torch.cuda.max_memory_allocated() / 1e9
    return t

def size_curve(cfg, sizes):
    """Fig. 7: parameters against scene size (cubes of side L metres): the factor grids as built
    here, and in closed form, with the same channels at room0's finest cells (geometry, colour),
    a dense feature grid (cubic growth) and three axis-aligned feature planes (quadratic)."""
    extent = max(hi - lo for lo, hi in ROOM0_BOUND)  # room0's largest side, 11.8 m
    cells = [extent / cfg.scene_reso_g, extent / cfg.scene_reso_a]
    n = lambda L: [round(L / c) + 1 for c in cells]  # grid nodes per axis
    return [(L, sum(p.numel() for p in SceneModel(cfg, [[0, L]] * 3).parameters()),
             sum(cfg.basis_dims) * sum(k ** 3 for k in n(L)),
             3 * sum(cfg.basis_dims) * sum(k ** 2 for k in n(L))) for L in sizes]

def size_picture(rows):
    """The size curve on log-log axes: factor grids white, dense grid red, planes blue."""
    xy = np.log10(np.array(rows, float))  # (sizes, 4)
    lo, hi = xy[:, 1:].min(), xy[:, 1:].max()
    scale = lambda x, y: np.stack([(x - x[0]) / (x[-1] - x[0]), (y - lo) / (hi - lo)], -1)
    title = (f"parameters (log, 10^{lo:.1f}-10^{hi:.1f}) against scene size (log, {rows[0][0]}-"
             f"{rows[-1][0]} m)\nwhite: factor grids as built; at room0's finest cells,\n"
             "red: a dense feature grid, blue: three feature planes")
    return polylines([(scale(xy[:, 0], xy[:, k]), c) for k, c in
                      ((1, (255, 255, 255)), (2, (230, 60, 60)), (3, (80, 140, 255)))], title)


# %% ---- Command line ----
def pick_device(name):
    mps = getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()
    ok = {"cuda": torch.cuda.is_available(), "mps": mps, "cpu": True}
    if name == "auto":  # cuda, then mps, then cpu
        name = next(k for k, v in ok.items() if v)
    if not ok.get(name.split(":")[0]):
        raise InputError(f"--device {name}: not available here (have {[k for k in ok if ok[k]]})")
    return torch.device(name)

def build_parser():
    """--scene, --out, --gt-mesh, and one flag per Config field with its comment as help."""
    src = [ln.strip() for ln in inspect.getsource(Config).splitlines()]
    notes = {ln.split(":")[0]: ln.split("# ", 1)[1] for ln in src if " = " in ln and "# " in ln}
    ap = argparse.ArgumentParser(description="DF-SLAM, one file: track and map an RGB-D scene.")
    ap.add_argument("--scene", help="scene folder: Replica, TUM RGB-D or ScanNet")
    ap.add_argument("--bench", action="store_true", help="time iterations (no dataset needed)")
    ap.add_argument("--preset", choices=sorted(PRESETS), help="settings (default: by layout)")
    ap.add_argument("--out", help="output folder (default out/<scene name>)")
    ap.add_argument("--gt-mesh", help="ground-truth mesh (default: the scene's mesh_gt.ply)")
    for f in dataclasses.fields(Config):
        d = f.default
        boolean = lambda text: ("false", "true").index(text.lower()) == 1  # ValueError: exit 2
        kw = ({"type": boolean} if isinstance(d, bool) else
              {"type": type(d[0]), "nargs": "+"} if isinstance(d, tuple) else {"type": type(d)})
        ap.add_argument("--" + f.name.replace("_", "-"), dest=f.name, default=argparse.SUPPRESS,
                        help=f"{notes.get(f.name, '')} [default {d}]", **kw)
    return ap

def as_config(values, source="config"):
    """A Config from a dict of field values (JSON lists become tuples)."""
    unknown = set(values) - {f.name for f in dataclasses.fields(Config)}
    if unknown:
        raise InputError(f"{source}: unknown config key(s) {sorted(unknown)}")
    cfg = Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
    if len({len(cfg.basis_dims), len(cfg.basis_resos), len(cfg.freq_bands)}) > 1:
        raise InputError(f"{source}: basis_dims, basis_resos and freq_bands: one value a level")
    return cfg

def resolve_config(scene, flags, preset=None):
    """Config defaults, the preset (by layout), the scene's own 'config' (scene.json), flags."""
    return as_config({**PRESETS[preset or scene.layout], **scene.config, **flags},
                     f"{scene.name}/scene.json")

def summary(m, name):
    """The closing table: a row laid out like the paper's Table 1 (plus PSNR, ATE), then cost."""
    cols = [k for k in ("acc_cm", "comp_cm", "comp_ratio_pct", "depth_l1_cm", "psnr_db",
                        "ate_rmse_cm") if k in m]
    cost = (f"tracking {m['track_ms_per_iter']:.1f} ms/iter, mapping {m['map_ms_per_iter']:.1f} "
            f"ms/iter, {m['fps']:.2f} frames/s, {m['wall_s']:.1f} s in all, {m['n_params']:,} "
            f"parameters ({m['n_params_2e20']:.2f} x 2^20, the paper's Table 5 'MB')")
    return (f"\n  {'scene':<10}" + "".join(f"{k:>15}" for k in cols) + f"\n  {name:<10}"
            + "".join(f"{m[k]:>15.3f}" for k in cols) + f"\n\n  {cost}")

def run_bench(scene_dir, flags, out):
    """--bench: the paper's Replica room0 settings on synthetic input, then the scene's own
    (data/tiny by default); prints the table, writes bench.json and size.png (Fig. 7)."""
    print("bench: the paper's Replica room0 settings, 1200x680 synthetic frames ...", flush=True)
    rows = {"room0 (paper)": bench(as_config(flags), ROOM0_BOUND, 680, 1200)}
    if sys.platform != "win32":  # the process's peak resident memory: KB on Linux, B on macOS
        import resource
        rows["room0 (paper)"]["peak_rss_gb"] = resource.getrusage(
            resource.RUSAGE_SELF).ru_maxrss / (1e9 if sys.platform == "darwin" else 1e6)
    scene = load_scene(scene_dir or os.path.join(os.path.dirname(__file__), "data", "tiny"))
    cfg = resolve_config(scene, flags)
    print(f"bench: {scene.name}'s own settings, {scene.W}x{scene.H} ...", flush=True)
    rows[scene.name] = bench(cfg, ROOM0_BOUND if scene.bound is None else scene.bound, scene.H,
                             scene.W)
    curve = size_curve(as_config(flags), (5, 10, 20, 40))
    os.makedirs(out, exist_ok=True)
    iio.imwrite(os.path.join(out, "size.png"), size_picture(curve))
    dev = pick_device(cfg.device)
    where = (f"{torch.cuda.get_device_name(dev) if dev.type == 'cuda' else dev.type}, torch "
             f"{torch.__version__}, {torch.get_num_threads()} threads")
    with open(os.path.join(out, "bench.json"), "w") as f:
        json.dump({"device": where, "settings": rows, "size_curve_L_factor_dense_planes": curve},
                  f, indent=1)
    names = list(rows)
    print(f"\n  {where}; seconds: *_iter one whole call after a warm-up over its iterations, "
          f"the rest medians of {cfg.bench_reps}\n  {'':<28}"
          + "".join(f"{n:>18}" for n in names))
    for k in rows[names[0]]:
        print(f"  {k:<28}" + "".join(f"{rows[n].get(k, float('nan')):>18.4g}" for n in names))
    print("\n  size curve (L m, factor grids, dense grid, planes): " + "; ".join(
        f"{L}: {a:,} {b:,} {c:,}" for L, a, b, c in curve) + f"\n  written to {out}/")

def main(argv=None):
    parser = build_parser()
    args = vars(parser.parse_args(argv))
    scene_dir, out, gt_mesh, preset, bench_only = (
        args.pop(k, None) for k in ("scene", "out", "gt_mesh", "preset", "bench"))
    if not (scene_dir or bench_only):
        parser.error("--scene is required (or --bench)")
    try:
        if bench_only:
            return run_bench(scene_dir, args, out or os.path.join("out", "bench")) or 0
        scene = load_scene(scene_dir)
        cfg = resolve_config(scene, args, preset)
        scene = prepare_scene(scene, cfg)
        out = out or os.path.join("out", scene.name)
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "config.json"), "w") as f:
            json.dump(dataclasses.asdict(cfg), f, indent=1)
        start = time.perf_counter()
        metrics, model, est = run(cfg, scene, out)
        metrics.update(reconstruct(cfg, scene, frame_ids(cfg, scene), model, est, out, gt_mesh))
        metrics["wall_s"] = time.perf_counter() - start  # tracking, mapping and evaluation
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    with open(os.path.join(out, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=1)
    print(summary(metrics, scene.name) + f"\n  written to {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
