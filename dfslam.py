"""DF-SLAM in one file: dictionary factor grids for neural implicit dense RGB-D SLAM.

Paper: "DF-SLAM: Dictionary Factors Representation for High-Fidelity Neural Implicit Dense Visual
SLAM System" (Wei et al.). Equations are numbered (1)-(12) in the order they appear in the paper.

Included: factor grids (multi-level basis grids tiled over the scene x one coefficient grid,
separate for geometry and appearance), the geometry and colour decoders, TSDF-to-weight
conversion, depth rendering and feature-integration colour rendering, the colour, depth,
free-space and SDF losses, constant-velocity tracking and windowed keyframe mapping with joint
pose refinement; then a Replica-layout reader, ATE evaluation and the command line.
Left out on purpose: the authors' two processes (they strictly alternate, so one loop is the
same algorithm), a GUI, custom CUDA, pytorch3d / open3d / trimesh.

Shapes: R rays, S samples per ray, F feature channels, P points, K keyframes, H x W image.
Poses are camera-to-world 4x4 matrices in OpenCV camera axes (x right, y down, z forward).

    python dfslam.py --scene data/tiny
"""
import argparse
import dataclasses
import glob
import json
import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


# %% ---- Config: the only source of numbers ----
@dataclass(frozen=True)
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
    # -- rendering (Sec. 3.1-3.2, 4; sampling from the authors)
    tr: float = 0.06  # paper: truncation distance (m); the decoder's SDF is in units of tr
    beta: float = 10.0  # paper: sharpness of the TSDF-to-density map, Eq. (2)
    n_strat: int = 32  # authors (Replica): stratified samples over [0, strat_far * D]
    n_surf: int = 8  # authors (Replica): samples around the measured depth
    strat_far: float = 1.2  # authors: stratified samples end at 1.2 x measured depth
    surf_halfwidth: float = 1.5  # authors: surface samples span D +- 1.5 tr
    detach_color_weights: bool = True  # authors (Replica): colour loss does not move geometry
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
    # -- run
    frames: int = 0  # use the first N frames (0 = all)
    stride: int = 1  # use every k-th frame
    seed: int = 0  # same seed, same device: the same trajectory
    device: str = "auto"  # auto = cuda, then mps, then cpu


# %% ---- Preliminaries: poses and rays ----
def hat(xi):
    """se(3) twist (..., 6) = (rho, phi) -> 4x4 matrix [[phi^, rho], [0, 0]]."""
    rho, phi = xi[..., :3], xi[..., 3:]
    zero = torch.zeros_like(phi[..., 0])
    w = torch.stack([zero, -phi[..., 2], phi[..., 1], phi[..., 2], zero, -phi[..., 0],
                     -phi[..., 1], phi[..., 0], zero], -1).unflatten(-1, (3, 3))
    top = torch.cat([w, rho[..., None]], -1)  # (..., 3, 4)
    return torch.cat([top, torch.zeros_like(top[..., :1, :])], -2)  # (..., 4, 4)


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


def backproject(uv, D, K, c2w):
    """World points (R, 3) of pixels uv (R, 2) with depth D (R,) seen from c2w (4, 4)."""
    rays_o, rays_d = pixel_rays(uv.float(), K, c2w.expand(len(uv), 4, 4))
    return rays_o + D[:, None] * rays_d


def sample_pixels(valid, n, gen):
    """n pixels per image (with replacement) uniformly over valid (B, H, W) -> (B, n, 2) uv."""
    idx = torch.multinomial(valid.flatten(1).float(), n, replacement=True, generator=gen)
    W = valid.shape[-1]
    return torch.stack([idx % W, idx // W], -1)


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
    """The authors' basis init: `channels` of the 8 separable atoms built from a constant and
    the mean-free cos(n pi / 2) along (D, H, W), each of unit norm -> (1, channels, R, R, R)."""
    n = torch.arange(reso, dtype=torch.float32)
    wave = torch.cos(n * math.pi / 2)
    atoms_1d = (torch.ones(reso), wave - wave.mean())
    vols = []
    for k in [part[0] for part in np.array_split(np.arange(8), channels)]:
        a, b, c = (atoms_1d[(k >> s) & 1] for s in (2, 1, 0))  # frequency along D, H, W
        vol = a[:, None, None] * b[None, :, None] * c[None, None, :]
        vols.append(vol / vol.norm())
    return torch.stack(vols)[None]


def trilinear(grid, u, align_corners, padding_mode="zeros"):
    """Trilinear lookup of grid (1, C, D, H, W) at u (P, 3) in [-1, 1], (x, y, z) -> (W, H, D)."""
    out = F.grid_sample(grid, u.view(1, 1, 1, -1, 3), mode="bilinear",
                        padding_mode=padding_mode, align_corners=align_corners)
    return out.view(grid.shape[1], -1).t()  # (P, C)


def periodic_coords(x, origin, period):
    """The authors' sawtooth map: basis grids tile the scene with the given period (P, 3)."""
    return (torch.remainder(x - origin, period) / (period / 2) - 1).clamp(-1, 1)


class FactorGrids(nn.Module):
    """One set of factor grids: multi-level basis grids B^l times one coefficient grid C."""

    def __init__(self, bound, dims, basis_resos, coeff_cells, periods, coeff_init):
        super().__init__()
        self.basis = nn.ParameterList([nn.Parameter(dct_atoms(c, r)) for c, r in
                                       zip(dims, basis_resos)])
        d, h, w = coeff_cells[::-1]  # grid axes (D, H, W) = (z, y, x)
        self.coeff = nn.Parameter(torch.full((1, sum(dims), d, h, w), coeff_init))
        self.register_buffer("bound", bound)  # (3, 2) world box
        self.register_buffer("periods", periods)  # (levels,) metres

    def forward(self, x):
        """Feature f(x) = b(x) * c(x), per channel, at world points x (P, 3) -> (P, F)."""
        lo, hi = self.bound[:, 0], self.bound[:, 1]
        b = torch.cat([trilinear(B, periodic_coords(x, lo, p), align_corners=True)
                       for B, p in zip(self.basis, self.periods)], -1)  # (P, F)
        c = trilinear(self.coeff, 2 * (x - lo) / (hi - lo) - 1, False, "border")  # (P, F)
        return b * c


def mlp(n_in, hidden, n_out, bias_out=True):
    """n_in -> hidden -> GELU -> n_out; hidden = 0 gives one bias-free linear layer."""
    if hidden == 0:
        return nn.Linear(n_in, n_out, bias=False)
    return nn.Sequential(nn.Linear(n_in, hidden), nn.GELU(),
                         nn.Linear(hidden, n_out, bias=bias_out))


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
        fields = {}
        for name, reso, init in (("geo", cfg.scene_reso_g, cfg.coeff_init_g),
                                 ("app", cfg.scene_reso_a, cfg.coeff_init_a)):
            periods = max(extent) / (freqs * reso)  # finest cells ~ max extent / reso
            fields[name] = FactorGrids(bound, cfg.basis_dims, resos, cells, periods, init)
        self.geo, self.app = fields["geo"], fields["app"]
        self.geo_decoder = mlp(n_feat, cfg.geo_hidden, 1)
        self.color_decoder = nn.Sequential(mlp(n_feat, cfg.color_hidden, 3, bias_out=False),
                                           nn.Sigmoid())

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


def render_rays(model, rays_o, rays_d, z_vals, *, beta, detach_color_weights):
    """Colour (R, 3), depth (R,) and samples' SDF (R, S) of rays (R, 3) sampled at z_vals (R, S)."""
    x = (rays_o[:, None] + z_vals[..., None] * rays_d[:, None]).reshape(-1, 3)  # (R*S, 3)
    sdf = model.sdf(x).view(z_vals.shape)  # (R, S)
    weights = sdf_to_weights(sdf, beta)
    depth = render_depth(weights, z_vals)
    f_a = model.app(x).view(*z_vals.shape, -1)  # (R, S, F)
    w_c = weights.detach() if detach_color_weights else weights
    rgb = model.color_decoder(integrate_features(w_c, f_a))  # Eq. (6): C(r) = MLP_a(f_a(r))
    return rgb, depth, sdf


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
    count = mask.sum(-1)
    per_ray = (err * mask).sum(-1) / count.clamp(min=1)
    has = count > 0
    return (per_ray * has).sum() / has.sum().clamp(min=1)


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



def frame_loss(model, cfg, K, uv, c2w, C, D, weights, outlier, gen):
    """Render pixels uv (R, 2) from poses c2w (R, 4, 4) with measured colour C (R, 3) and depth
    D (R,); rays whose depth error exceeds `outlier` x the median skip the depth and SDF terms.
    Returns the weighted loss of Eq. (11) and its five terms."""
    rays_o, rays_d = pixel_rays(uv.float(), K, c2w)
    z_vals = sample_z(D, n_strat=cfg.n_strat, n_surf=cfg.n_surf, far=cfg.strat_far,
                      halfwidth=cfg.surf_halfwidth, tr=cfg.tr, gen=gen)  # (R, S)
    rgb, depth, sdf = render_rays(model, rays_o, rays_d, z_vals, beta=cfg.beta,
                                  detach_color_weights=cfg.detach_color_weights)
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
    H, W = depth.shape
    e = cfg.track_edge
    usable = torch.zeros_like(depth, dtype=torch.bool)
    usable[e:H - e, e:W - e] = depth[e:H - e, e:W - e] > 0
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
    w2c = torch.linalg.inv(c2w)
    p = (w2c[:, None, :3, :3] @ points[None, :, :, None])[..., 0] + w2c[:, None, :3, 3]  # (K, P, 3)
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
    """Optimise the map jointly with the poses c2w (F, 4, 4) of a window of frames colours
    (F, H, W, 3), depths (F, H, W); the first n_fixed poses stay fixed. Returns the poses and
    the last iteration's loss."""
    n_frames = len(c2w)
    xi = torch.zeros(n_frames, 6, device=c2w.device, requires_grad=n_frames > n_fixed)
    free = (torch.arange(n_frames, device=c2w.device) >= n_fixed).float()[:, None]  # (F, 1)
    grids = [p for field in (model.geo, model.app) for p in field.parameters()]
    decoders = [*model.geo_decoder.parameters(), *model.color_decoder.parameters()]
    groups = [{"params": grids, "lr": cfg.map_lr_grid}, {"params": decoders, "lr": cfg.map_lr_mlp}]
    if n_frames > n_fixed:
        groups.append({"params": [xi], "lr": cfg.map_lr_pose})
    opt = torch.optim.Adam(groups, betas=cfg.map_betas)  # fresh every call, as the authors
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
        pts = backproject(uv, depth[uv[:, 1], uv[:, 0]], K, T)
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


def run(cfg, scene, out_dir, log=print):
    """Track every frame, map every k-th over a co-visible window, and write the trajectory as it
    goes. Returns the metrics dict, the model and the estimated poses (N, 4, 4)."""
    device = pick_device(cfg.device)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator(device).manual_seed(cfg.seed)
    ids = list(range(0, len(scene.colour_paths), cfg.stride))[:cfg.frames or None]
    model = SceneModel(cfg, scene.bound).to(device)
    n_params = sum(p.numel() for p in model.parameters())
    log(f"{scene.name}: {len(ids)} frames of {scene.W}x{scene.H} on {device}, "
        f"{n_params:,} parameters")
    gt = None if scene.poses is None else torch.tensor(scene.poses[ids], dtype=torch.float32)
    est, keyframes, clock = [], [], np.zeros(4)  # clock: track s, iters, map s, iters
    start = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "traj_est.txt"), "w") as traj:
        for n, i in enumerate(ids):
            colour, depth = (t.to(device) for t in read_frame(scene, i))
            has_depth = bool((depth > 0).any())  # without it: constant velocity, no mapping
            t0 = time.perf_counter()
            track_loss = map_loss = "-"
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
            clock[0] += t1 - t0
            clock[2] += t2 - t1
            est.append(T)
            traj.write(tum_line(scene.timestamps[i], T.cpu().double().numpy()) + "\n")
            traj.flush()
            dist = float("nan") if gt is None else 100 * (T.cpu() - gt[n])[:3, 3].norm()
            log(f"frame {n + 1:4d}/{len(ids)}  track {track_loss:>7} ({1e3 * (t1 - t0):4.0f} ms)"
                f"  map {map_loss:>7} ({1e3 * (t2 - t1):5.0f} ms)  |t - t_gt| {dist:5.2f} cm")
    wall = time.perf_counter() - start
    est = torch.stack(est).cpu().double().numpy()
    metrics = {"n_frames": len(ids), "n_params": n_params, "n_params_2e20": n_params / 2 ** 20,
               "wall_s": wall, "fps": len(ids) / wall,
               "track_ms_per_iter": 1e3 * clock[0] / max(clock[1], 1),
               "map_ms_per_iter": 1e3 * clock[2] / max(clock[3], 1)}
    if gt is not None:
        metrics.update(write_ground_truth(out_dir, scene, ids, est, gt.double().numpy()))
    return metrics, model, est


# %% ---- Data: scene layouts ----
@dataclass
class Scene:
    """An RGB-D sequence: files, intrinsics K = (fx, fy, cx, cy), camera-to-world ground truth
    (N, 4, 4) in OpenCV axes or None, bound (3, 2) in metres, and Config overrides."""
    name: str
    colour_paths: list
    depth_paths: list
    depth_scale: float
    H: int
    W: int
    K: tuple
    poses: np.ndarray
    bound: np.ndarray
    config: dict
    timestamps: list


class InputError(Exception):
    """Bad input: main prints the message (naming the file) and exits with status 2."""


REPLICA_CAMERA = {"H": 680, "W": 1200, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5,
                  "depth_scale": 6553.5}  # NICE-SLAM's preprocessed Replica


def load_replica(path):
    """Replica as preprocessed by NICE-SLAM: results/frame*.{jpg,png}, results/depth*.png,
    traj.txt (a camera-to-world 4x4 a line); optional scene.json overrides the camera."""
    meta_path = os.path.join(path, "scene.json")
    meta = dict(REPLICA_CAMERA)
    if os.path.exists(meta_path):
        with open(meta_path) as f:
            meta.update(json.load(f))
    colour = sorted(glob.glob(os.path.join(path, "results", "frame*.jpg")) +
                    glob.glob(os.path.join(path, "results", "frame*.png")))
    depth = sorted(glob.glob(os.path.join(path, "results", "depth*.png")))
    if not colour or len(colour) != len(depth):
        raise InputError(f"{path}/results: {len(colour)} colour and {len(depth)} depth frames")
    poses = None
    traj_path = os.path.join(path, "traj.txt")
    if os.path.exists(traj_path):
        rows = np.loadtxt(traj_path, ndmin=2)
        if rows.shape[1] != 16 or len(rows) < len(colour):
            raise InputError(f"{traj_path}: {len(rows)} poses of {rows.shape[1]} numbers "
                             f"for {len(colour)} frames (want 16 numbers a line)")
        poses = rows[:len(colour)].reshape(-1, 4, 4)
    if "bound" not in meta:
        raise InputError(f"{meta_path}: no 'bound' [[xmin, xmax], [ymin, ymax], [zmin, zmax]]")
    return Scene(os.path.basename(os.path.normpath(path)), colour, depth,
                 float(meta["depth_scale"]), int(meta["H"]), int(meta["W"]),
                 tuple(float(meta[k]) for k in ("fx", "fy", "cx", "cy")), poses,
                 np.array(meta["bound"], dtype=float), meta.get("config", {}),
                 list(range(len(colour))))


def load_scene(path):
    """Read a scene folder, telling the layout apart by what it holds."""
    if not os.path.isdir(path):
        raise InputError(f"{path}: no such folder")
    if os.path.isdir(os.path.join(path, "results")):
        return load_replica(path)
    raise InputError(f"{path}: not a known layout (looked for results/ of the Replica layout)")


def read_frame(scene, i):
    """Colour (H, W, 3) in [0, 1] and depth (H, W) in metres of frame i, as float32 tensors."""
    import imageio.v3 as iio
    try:
        colour = iio.imread(scene.colour_paths[i])[..., :3]
        depth = iio.imread(scene.depth_paths[i])
    except Exception as e:  # imageio raises many kinds; name the file, not the library
        raise InputError(f"{scene.colour_paths[i]} / {scene.depth_paths[i]}: unreadable ({e})")
    if colour.shape[:2] != depth.shape or depth.shape != (scene.H, scene.W):
        raise InputError(f"{scene.colour_paths[i]}: colour {colour.shape[:2]} and depth "
                         f"{depth.shape} differ from the camera's {scene.H}x{scene.W}")
    return (torch.from_numpy(colour.astype(np.float32) / 255),
            torch.from_numpy(depth.astype(np.float32) / scene.depth_scale))


# %% ---- Evaluation ----
def align_rigid(src, dst):
    """Rotation R and translation t minimising sum |R src + t - dst|^2 over points (N, 3),
    no scale (Horn / Umeyama closed form, as evo_ape -a)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ S @ Vt
    return R, mu_d - R @ mu_s


def ate(est_t, gt_t):
    """ATE of camera positions (N, 3) after rigid alignment, in cm."""
    R, t = align_rigid(est_t, gt_t)
    err = np.linalg.norm(est_t @ R.T + t - gt_t, axis=1) * 100
    return {"ate_rmse_cm": float(np.sqrt((err ** 2).mean())), "ate_mean_cm": float(err.mean()),
            "ate_median_cm": float(np.median(err)), "ate_max_cm": float(err.max())}


def write_ground_truth(out_dir, scene, ids, est, gt):
    """traj_gt.txt (frames with finite ground truth) and the ATE over those frames."""
    ok = np.isfinite(gt).all((1, 2))
    with open(os.path.join(out_dir, "traj_gt.txt"), "w") as f:
        f.writelines(tum_line(scene.timestamps[i], g) + "\n" for i, g, good in zip(ids, gt, ok)
                     if good)
    return ate(est[ok, :3, 3], gt[ok, :3, 3])


def matrix_to_quat(R):
    """Unit quaternion (qx, qy, qz, qw), scalar last with qw >= 0, of a rotation matrix (3, 3)."""
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    q = np.array([x, y, z, w])
    return q / np.linalg.norm(q)


def tum_line(stamp, c2w):
    """One TUM trajectory line: 'timestamp tx ty tz qx qy qz qw'."""
    values = [*c2w[:3, 3], *matrix_to_quat(c2w[:3, :3])]
    return f"{stamp} " + " ".join(f"{v:.9f}" for v in values)


# %% ---- Command line ----
def pick_device(name):
    if name != "auto":
        return torch.device(name)
    if torch.cuda.is_available():
        return torch.device("cuda")
    if getattr(torch.backends, "mps", None) and torch.backends.mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


def field_comments():
    """The '# ...' comment of each Config field, for --help."""
    import inspect
    lines = inspect.getsource(Config).splitlines()
    return {ln.split(":")[0].strip(): ln.split("#", 1)[1].strip() for ln in lines
            if "#" in ln and ":" in ln.split("#")[0] and "=" in ln.split("#")[0]}


def parse_bool(text):
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"not a boolean: {text}")


def build_parser():
    ap = argparse.ArgumentParser(description="DF-SLAM, one file: track and map an RGB-D scene.")
    ap.add_argument("--scene", required=True, help="scene folder (Replica layout + scene.json)")
    ap.add_argument("--out", help="output folder (default out/<scene name>)")
    notes = field_comments()
    for f in dataclasses.fields(Config):
        d = f.default
        kw = ({"type": parse_bool} if isinstance(d, bool) else
              {"type": type(d[0]), "nargs": len(d)} if isinstance(d, tuple) else {"type": type(d)})
        ap.add_argument("--" + f.name.replace("_", "-"), dest=f.name, default=argparse.SUPPRESS,
                        help=f"{notes.get(f.name, '')} [default {d}]", **kw)
    return ap


def resolve_config(scene, flags):
    """Config defaults, then the scene's own 'config' overrides, then command-line flags."""
    names = {f.name for f in dataclasses.fields(Config)}
    unknown = set(scene.config) - names
    if unknown:
        raise InputError(f"scene.json: unknown config key(s) {sorted(unknown)}")
    scene_cfg = {k: tuple(v) if isinstance(v, list) else v for k, v in scene.config.items()}
    return dataclasses.replace(Config(), **{**scene_cfg, **flags})


def summary(m):
    """The closing table of a run."""
    rows = []
    if "ate_rmse_cm" in m:
        rows.append(f"ATE RMSE      {m['ate_rmse_cm']:8.3f} cm   (mean {m['ate_mean_cm']:.3f}, "
                    f"median {m['ate_median_cm']:.3f}, max {m['ate_max_cm']:.3f})")
    rows += [f"tracking      {m['track_ms_per_iter']:8.1f} ms per iteration",
             f"mapping       {m['map_ms_per_iter']:8.1f} ms per iteration",
             f"speed         {m['fps']:8.2f} frames/s "
             f"({m['n_frames']} frames, {m['wall_s']:.1f} s)",
             f"parameters  {m['n_params']:10,d}      ({m['n_params_2e20']:.2f} x 2^20, the paper's "
             f"Table 5 unit)"]
    return "\n".join(["", "summary", *("  " + r for r in rows)])


def main(argv=None):
    args = vars(build_parser().parse_args(argv))
    scene_dir, out = args.pop("scene"), args.pop("out", None)
    try:
        scene = load_scene(scene_dir)
        cfg = resolve_config(scene, args)
        lo, hi = scene.bound[:, 0], scene.bound[:, 1]
        if scene.poses is not None and not np.all((lo < scene.poses[0, :3, 3]) &
                                                  (scene.poses[0, :3, 3] < hi)):
            raise InputError(f"{scene_dir}: the bound {scene.bound.tolist()} does not contain "
                             f"the first camera at {scene.poses[0, :3, 3].round(3).tolist()}")
        out = out or os.path.join("out", scene.name)
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "config.json"), "w") as f:
            json.dump(dataclasses.asdict(cfg), f, indent=1)
        metrics, _, _ = run(cfg, scene, out)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    with open(os.path.join(out, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=1)
    print(summary(metrics))
    print(f"  written to {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
