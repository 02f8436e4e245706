# SPDX-License-Identifier: MIT
"""Our tracker beside the paper's: Levenberg-Marquardt on Eq. (11)'s residuals, with depth-noise
weights and a warm-up of the first frames, each a setting of its own. Not DF-SLAM: dfslam.py's
loop runs it in place of the paper's Adam, and everything else stays the paper's.

    python data/lm_tracker.py --scene data/tiny                  # dfslam.py's loop, LM tracking
    python data/lm_tracker.py --scene data/tiny --lm-iters 5 --depth-noise 0.0012 0.0019 0.4
    python data/lm_tracker.py --scene data/tiny --tracker adam --warmup-frames 3

It takes every flag dfslam.py takes, and its own (`--help` lists both); the scene's scene.json
may set its own in "tools": {"lm_tracker": {...}}, flags override that. It writes what dfslam.py
writes, its settings under "tools" in config.json. Bad input exits 2 with one line naming the
file, as dfslam.py does.
"""
import dataclasses
import os
import sys
from typing import NamedTuple

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import dfslam  # noqa: E402  (dfslam.py sits one folder up)


# %%
@dataclasses.dataclass(frozen=True)
class LMConfig:
    # -- ours: tracking (data/lm_tracker.py)
    tracker: str = "lm"  # ours: Levenberg-Marquardt; "adam": dfslam.py's, with the warm-up below
    lm_iters: int = 3  # ours: Levenberg-Marquardt steps a frame (a step's time: README, Table 5)
    lm_damping: float = 1e-3  # ours: Marquardt's first damping; x10 on a refused step, /10 kept
    lm_tol: float = 1e-5  # ours: Levenberg-Marquardt stops once a step is this small (m, rad)
    lm_max_trans: float = 0.05  # ours: a longer step is shortened to move 5 cm (a fixed cap)
    lm_max_rot: float = 0.0873  # ours: and to turn 0.0873 rad = 5 degrees
    lm_keep_seen: float = 0.9  # ours: a step must keep this share of the start's seen rays in bound
    depth_noise: tuple = (1.0, 0.0, 0.0)  # ours: depth sigma a + b (D - c)^2 weighs LM's rays; flat
    warmup_frames: int = 0  # ours: frames 1..n take warmup_factor x the iterations; 0: none
    warmup_factor: int = 5  # ours: the warm-up's multiple of lm_iters or track_iters


def three_numbers(value):
    """value a tuple of three ints or floats: scene.json's tools may hold anything (0.001, a
    string, a list of two)."""
    if not isinstance(value, tuple) or len(value) != 3:
        return False
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)


def check(lm, source):
    """lm (an LMConfig) if its values make sense, else InputError naming source."""
    dfslam.need(lm.tracker in ("adam", "lm"),
                f"{source}: tracker is 'adam' or 'lm', not {lm.tracker!r}")
    dfslam.need(three_numbers(lm.depth_noise) and lm.depth_noise[0] > 0,
                f"{source}: depth_noise is three numbers a b c, sigma = a + b (D - c)^2, a > 0, "
                f"not {lm.depth_noise!r}")
    return lm


# %% [markdown]
# ## Depth-noise weights (ours)
#
# A structured-light sensor's depth error grows with the square of the depth: for the Kinect,
# $\sigma_z \approx 1.2\,\mathrm{mm} + 1.9\,\mathrm{mm} \cdot (z/\mathrm{m} - 0.4)^2$ (Nguyen et
# al., 3DIMPVT 2012), 1.9 mm at 1 m and 14 mm at 3 m. With `depth_noise` = $(a, b, c)$ for
# $\sigma = a + b\,(D - c)^2$, the tracker's terms measured against the depth, Eq. (8) and (10),
# weigh ray $r$ by $w_r \propto 1/\sigma(D(r))^2$, scaled to mean 1 over the rays the depth term
# sees, so that the $\lambda$ keep their meaning. These are the maximum-likelihood weights under
# the sensor's noise: a residual of standard deviation $\sigma$ counts as $(r / \sigma)^2$, so a
# reading at 3 m counts about 55 times less than one at 1 m. Eq. (8) is then an exact weighted
# mean; the SDF bands are not quite, since their weights have mean 1 over the depth term's rays,
# not over each band's own. The default $b = 0$ weighs every ray alike, as the paper does.


# %%
def noise_weights(depth_m, geo, noise):
    """Each ray's inverse variance of its measured depth depth_m (R,), sigma = a + b (D - c)^2
    for noise = (a, b, c), divided by its mean over the rays geo (R,) keeps: (R,), mean 1
    there. b = 0: every ray 1."""
    a, b, c = noise
    inverse_variance = 1 / (a + b * (depth_m - c) ** 2) ** 2  # (R,)
    mean = dfslam.masked_mean(inverse_variance, geo)
    return inverse_variance / torch.where(mean > 0, mean, 1)


# %% [markdown]
# ## Tracking by Levenberg-Marquardt (ours)
#
# Every term of Eq. (7)-(10) is a mean of squared residuals, so Eq. (11) is a weighted sum of
# squares, $\mathcal{L}(\xi) = \sum_k r_k(\xi)^2$, with each residual scaled by
# $\sqrt{\lambda / n}$ for its term's weight $\lambda$ and count $n$. Sums of squares have their
# own optimisers, the Gauss-Newton family that dense RGB-D trackers use: KinectFusion's ICP
# (Newcombe et al., ISMAR 2011) on point-to-plane distances, DVO-SLAM (Kerl et al., IROS 2013) on
# photometric and depth residuals. Here it is Levenberg-Marquardt on Eq. (11) itself. The pose is
# never updated additively: each step composes $\mathbf{T} \leftarrow \mathbf{T}\exp(\delta^\wedge)$
# and the next is linearised afresh at $\delta = 0$, where
# $r(\mathbf{T}\exp(\delta^\wedge)) \approx r(\mathbf{T}) + J\delta$ and $\delta$ solves
#
# $$
# \left(J^\top J + \mu \, \mathrm{diag}(J^\top J)\right) \delta = -J^\top r
# $$
#
# With $\mu \to 0$ it is Gauss-Newton's step; a step that raises the loss is refused and $\mu$
# grows tenfold, a kept one shrinks it tenfold. Large $\mu$ tends to a short step along the
# gradient scaled by $\mathrm{diag}(J^\top J)^{-1}$ (Marquardt's scaling), not along the gradient
# itself. It has no learning rate: its steps are as long as the loss says, where Adam's are
# about its rate whatever the gradient.
#
# $J$ has 6 columns, one per component of the twist $\xi = (\rho, \phi)$. A sample at $p$ in the
# camera lands at $x = \mathbf{R}(p + \rho + \phi \times p) + t$ to first order, so
# $\partial x / \partial \rho = \mathbf{R}$ and
# $\partial x / \partial \phi = -\mathbf{R}[p]_\times$.
# Each residual depends on the samples of one ray only, and each SDF residual on one sample only,
# so every sample gets its own copy of the increment, and a backward pass yields a row per ray
# (or per sample) at once. The passes are what it costs, so they are few: every route from a
# residual to the pose through the geometry runs through the samples' SDF $s_i$, each moved by
# its own copy alone, so one pass through the geometry grids gives every $\partial s_i /
# \partial \xi$, and the depth and SDF rows are their (cheap) derivatives by $s_i$ times those.
# Colour's three rows take a pass each through the appearance grids. `jacobian` so makes nine
# `autograd.grad` calls: four through the grids (geometry once, appearance once a colour) and
# five cheap ones, from residuals to the samples' SDF only (a test counts them). With the colour
# weights detached, colour's rows see the features only, as Adam's gradient does. The
# depth-noise weights scale a ray's depth and SDF rows; they depend on the measured depth and
# the rays seen only, so they too stay fixed for the frame.
#
# What keeps it from running away where the map is young or the view leaves it:
# - **One function a frame.** The pixels and their samples are drawn once, and so are the rays
#   each term sees, the depth outliers and the counts that scale every residual, all at the start
#   pose. Recomputed at each trial pose, a step that carried rays out of the bound or into the
#   outliers would drop their residuals, and "lower" the loss by seeing less.
# - **A cap on the step.** A step is shortened, as a whole, to move at most `lm_max_trans` (5 cm)
#   and turn at most `lm_max_rot` (5°): a fixed cap, not an adaptive trust region (no radius grows
#   or shrinks with the ratio of actual to predicted decrease; the damping does that work). A step
#   is refused if fewer than `lm_keep_seen` (90 %) of the start's seen rays still meet the surface
#   inside the bound.
# - **No solve that cannot succeed.** A column of zeros in $J$ (a direction nothing depends on)
#   gets a floor on its damping and no motion; a system with no solution refuses the step.


# %%
def hat(xi):
    """se(3) twist (..., 6) = (rho, phi) -> 4x4 matrix [[phi^, rho], [0, 0]]."""
    x, y, z, a, b, c = xi.unbind(-1)
    o = torch.zeros_like(a)
    rows = [[o, -c, b, x],
            [c, o, -a, y],
            [-b, a, o, z],
            [o, o, o, o]]
    return torch.stack([torch.stack(row, -1) for row in rows], -2)  # (..., 4, 4)


def se3_exp(xi):
    """Exponential map of se(3), (..., 6) -> (..., 4, 4): a pose increment applied on the right,
    T = T0 exp(xi), in closed form (Rodrigues), so that no step waits for the host:
    R = I + A Phi + B Phi^2, t = (I + B Phi + C Phi^2) rho, Phi = phi^ and theta = |phi|."""
    rho = xi[..., :3, None]  # (..., 3, 1)
    phi_hat = hat(xi)[..., :3, :3]  # (..., 3, 3)
    theta2 = (xi[..., 3:] ** 2).sum(-1)[..., None, None]  # (..., 1, 1)

    # A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3 with t = theta. Below
    # t = 0.5, their Taylor series: exact in float32 and smooth at t = 0, where every step
    # starts. Above, the closed forms, with theta = 1 where they go unused (no 0 / 0 in a
    # gradient).
    t2 = theta2
    small = t2 < 0.25
    theta = torch.where(small, torch.ones_like(t2), t2).sqrt()
    a_series = 1 - t2 / 6 + t2 ** 2 / 120 - t2 ** 3 / 5040 + t2 ** 4 / 362880
    b_series = 1 / 2 - t2 / 24 + t2 ** 2 / 720 - t2 ** 3 / 40320 + t2 ** 4 / 3628800
    c_series = 1 / 6 - t2 / 120 + t2 ** 2 / 5040 - t2 ** 3 / 362880 + t2 ** 4 / 39916800
    a = torch.where(small, a_series, torch.sin(theta) / theta)
    b = torch.where(small, b_series, (1 - torch.cos(theta)) / theta ** 2)
    c = torch.where(small, c_series, (theta - torch.sin(theta)) / theta ** 3)

    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    phi_hat2 = phi_hat @ phi_hat
    R = eye + a * phi_hat + b * phi_hat2
    V = eye + b * phi_hat + c * phi_hat2
    return dfslam.rigid(R, (V @ rho)[..., 0])


# %%
class Linearised(NamedTuple):
    """Eq. (11)'s residuals at a pose, with what their Jacobian needs: per ray, colour's three
    (R, 3) and depth's one (R,), kept apart so that each row's backward pass runs through its
    own field only; per sample (R, S), the SDF terms'; the samples' SDF twice, (R, S) each:
    `sdf_grid`, decoded from the grids at the moved points, and `sdf`, a detached copy that
    the residuals were computed from (jacobian joins them); each sample's copy of the twist
    increment (rho, phi), both (R, S, 3), from which the points were moved; the rays (R,) the
    terms saw (`seen`, `geo`, as rays_seen's), and those whose measured surface point lies
    inside the bound at this pose (`inside`)."""
    colour: torch.Tensor
    depth: torch.Tensor
    per_sample: torch.Tensor
    sdf_grid: torch.Tensor
    sdf: torch.Tensor
    rho: torch.Tensor
    phi: torch.Tensor
    seen: torch.Tensor
    geo: torch.Tensor
    inside: torch.Tensor

    def per_ray(self):
        """The residuals of each ray (R, 4): colour's three, then depth's."""
        return torch.cat([self.colour, self.depth[:, None]], -1)

    def residuals(self):
        """All residuals, detached (R * (4 + S),), whose squares sum to Eq. (11)."""
        rays = self.per_ray().reshape(-1)
        samples = self.per_sample.reshape(-1)
        return torch.cat([rays, samples]).detach()


def mean_scale(mask):
    """sqrt(1 / count) where mask (R,) is set: a masked mean of squares as a sum of squares."""
    return mask / mask.sum().clamp(min=1).sqrt()


def ray_mean_scale(mask):
    """The same for ray_mean (R, S): a mean over each ray's masked samples, then over rays."""
    count = mask.sum(-1, keepdim=True)  # (R, 1)
    rays = (count > 0).sum()
    return mask / (count.clamp(min=1) * rays.clamp(min=1)).sqrt()


def residuals(rgb, depth, sdf, z_vals, rgb_m, depth_m, seen, geo, *, tr, centre_band, weights,
              noise=LMConfig.depth_noise):
    """Eq. (11) as residuals whose squares sum to dfslam's total_loss(loss_terms(...)) (with
    noise, each ray's depth and SDF residuals weighed by noise_weights), arguments as
    loss_terms' -> colour's (R, 3), depth's (R,), per sample (R, S). A sample is in one SDF
    band at most."""
    masks = dfslam.sample_masks(z_vals, depth_m, tr=tr, centre_band=centre_band)
    front, centre, tail = [m & geo[:, None] for m in masks]  # (R, S) each
    lam = weights
    w = noise_weights(depth_m, geo, noise).sqrt()  # (R,)

    colour = (rgb_m - rgb) * (lam.colour / 3) ** 0.5 * mean_scale(seen)[:, None]  # Eq. (7)
    depth = (depth_m - depth) * lam.depth ** 0.5 * mean_scale(geo) * w  # Eq. (8)
    free_space = (sdf - 1) * lam.free_space ** 0.5 * ray_mean_scale(front)  # Eq. (9)
    band = (lam.sdf_centre ** 0.5 * ray_mean_scale(centre)
            + lam.sdf_tail ** 0.5 * ray_mean_scale(tail)) * w[:, None]
    sdf_band = (sdf * tr + z_vals - depth_m[:, None]) * band  # Eq. (10), both bands
    return colour, depth, free_space + sdf_band


# %%
def linearise(model, cfg, K, uv, T, z_vals, rgb_m, depth_m, noise, masks=None):
    """Eq. (11)'s residuals for pixels uv (R, 2) seen from T (4, 4), samples at z_vals (R, S),
    with the tracking weights and outlier rule, depth-noise weights `noise` -> Linearised. Each
    sample's point is moved by its own increment, p + rho + phi x p in the camera: exp(xi) p to
    first order, so the derivatives at zero are the exponential's. masks, the rays (seen, geo)
    (R,) the terms see: None, those rays_seen finds at T."""
    d_cam = dfslam.camera_directions(uv.to(z_vals.dtype), K)  # (R, 3)
    p = z_vals[..., None] * d_cam[:, None]  # camera coordinates of the samples (R, S, 3)

    rho = torch.zeros_like(p, requires_grad=True)
    phi = torch.zeros_like(p, requires_grad=True)

    moved = p + rho + torch.linalg.cross(phi, p, dim=-1)
    R = T[:3, :3]
    t = T[:3, 3]
    x = moved @ R.T + t  # world (R, S, 3)

    sdf_grid, f_a = model.sdf_and_features(x.reshape(-1, 3))
    sdf_grid = sdf_grid.view(z_vals.shape)  # (R, S), back to the increments
    sdf = sdf_grid.detach().requires_grad_()  # where the geometric rows meet the grids
    rgb, depth = dfslam.composite(model.color_decoder, sdf, f_a.view(*z_vals.shape, -1), z_vals,
                                  beta=cfg.beta, detach_color_weights=cfg.detach_color_weights,
                                  volume_rendering=cfg.volume_rendering)
    rays_o = t.expand(len(uv), 3)
    rays_d = d_cam @ R.T
    inside, geo_here = dfslam.rays_seen(model.geo.bound, rays_o, rays_d, depth_m, depth.detach(),
                                        cfg.track_outlier)
    seen, geo = masks or (inside, geo_here)
    colour, depth, per_sample = residuals(rgb, depth, sdf, z_vals, rgb_m, depth_m, seen, geo,
                                          tr=cfg.tr, centre_band=cfg.centre_band,
                                          weights=cfg.track_weights, noise=noise)
    return Linearised(colour, depth, per_sample, sdf_grid, sdf, rho, phi, seen, geo, inside)


def jacobian(lin):
    """The residuals' Jacobian (R * (4 + S), 6) in Linearised.residuals' order, with respect to
    the twist (rho, phi) applied on the right of the pose.

    Every route from a residual to the twist through the geometry passes through the samples'
    SDF, and each sample's SDF moves with its own increment only. So one backward pass through
    the geometry grids gives each sample's ds/d(rho, phi) (6,), and a residual's geometric part
    is its derivative by the SDF (cheap: no grid lookup on the way) times those. What is left,
    the colour residuals' way through the appearance features, takes a pass each."""
    increments = (lin.rho, lin.phi)
    grads = torch.autograd.grad(lin.sdf_grid.sum(), increments, retain_graph=True)
    per_sample_s = torch.cat(grads, -1)  # (R, S, 6)

    def through_sdf(r):  # sum over samples of dr/ds_i ds_i/dxi_i -> per sample (R, S, 6)
        (d_sdf,) = torch.autograd.grad(r.sum(), lin.sdf, retain_graph=True, allow_unused=True)
        if d_sdf is None:  # r does not depend on the SDF (colour with detached weights)
            return torch.zeros_like(per_sample_s)
        return d_sdf[..., None] * per_sample_s

    rows = []
    for r in lin.colour.unbind(-1):  # (R,) each: through the features and the SDF
        grads = torch.autograd.grad(r.sum(), increments, retain_graph=True)
        both = torch.cat(grads, -1) + through_sdf(r)  # (R, S, 6)
        rows.append(both.sum(1))  # (R, 6)
    rows.append(through_sdf(lin.depth).sum(1))  # depth's: through the SDF alone
    per_ray = torch.stack(rows, 1).reshape(-1, 6)  # (R * 4, 6)
    per_sample = through_sdf(lin.per_sample).reshape(-1, 6)  # (R * S, 6): a sample's own
    return torch.cat([per_ray, per_sample])


# %%
def lm_step(J, r, damping):
    """Levenberg-Marquardt's step (6,) for Jacobian J (M, 6) and residuals r (M,), or None when
    the damped normal equations have no solution (no residual moves with the twist). A column
    of zeros (a twist component nothing depends on) gets a floor on its damping and no step."""
    H = J.T @ J
    diagonal = H.diagonal()
    floor = diagonal.max() * torch.finfo(H.dtype).eps
    A = H + damping * torch.diag(diagonal.clamp(min=floor))
    delta, info = torch.linalg.solve_ex(A, -J.T @ r)
    if info.item() != 0 or not torch.isfinite(delta).all():
        return None
    return delta


def shortened(delta, max_trans, max_rot):
    """The step delta (6,) = (rho, phi), scaled down as a whole until it moves at most max_trans
    (m) and turns at most max_rot (rad): a fixed cap, so no step leaps where the map was never
    fitted."""
    move = delta[:3].norm() / max_trans
    turn = delta[3:].norm() / max_rot
    lengths = torch.stack([move, turn])
    return delta / lengths.max().clamp(min=1)


# %%
def draw_track_rays(cfg, colour, depth, frac, gen):
    """track_pixels pixels uv (R, 2) with valid depth, track_edge clear of the border of a
    frame (H, W, 3), (H, W) whose valid share there is frac, their measured rgb_m (R, 3) and
    depth_m (R,), and their samples' depths z_vals (R, S)."""
    e = cfg.track_edge // cfg.downscale
    has_depth = (depth > 0)[None]  # (1, H, W)
    uv = dfslam.sample_pixels(has_depth, cfg.track_pixels, frac, gen, edge=e)[0]
    rgb_m = colour[uv[:, 1], uv[:, 0]]  # (R, 3)
    depth_m = depth[uv[:, 1], uv[:, 0]]  # (R,)
    z_vals = dfslam.sample_z(depth_m, n_strat=cfg.n_strat, n_surf=cfg.n_surf, far=cfg.strat_far,
                             halfwidth=cfg.surf_halfwidth, tr=cfg.tr, gen=gen)  # (R, S)
    return uv, rgb_m, depth_m, z_vals


def lm_steps(model, cfg, lm, K, colour, depth, T_init, gen, iters):
    """Levenberg-Marquardt on track_pixels pixels drawn once, and their samples: yields the pose
    (4, 4) and its loss (), Eq. (11), at the start and after each of up to iters steps (a
    refused step keeps the pose), stopping once a step is under lm.lm_tol; nothing when no valid
    depth lies clear of the border, or no drawn ray is seen.

    The loss stays one function of the pose for the whole frame: the rays its terms see, the
    depth outliers and so every residual's scale are fixed at the start pose. A step is kept
    only if it lowers that loss and keeps lm_keep_seen of those rays' surface points inside
    the bound (a step may not win by looking away from the map); it is shortened to the cap
    (lm_max_trans, lm_max_rot) first, and refused when it cannot be solved."""
    H, W = depth.shape
    e = cfg.track_edge // cfg.downscale
    inner = depth[e:H - e, e:W - e]
    frac = (inner > 0).float().mean().item()
    if not frac > 0:
        return

    model.requires_grad_(False)  # the map is frozen
    try:
        T = T_init
        uv, rgb_m, depth_m, z_vals = draw_track_rays(cfg, colour, depth, frac, gen)
        noise = lm.depth_noise
        lin = linearise(model, cfg, K, uv, T, z_vals, rgb_m, depth_m, noise)
        masks = (lin.seen, lin.geo)  # fixed for the frame
        n_seen = lin.seen.sum().item()
        if not n_seen:
            return

        r = lin.residuals()
        loss = r.square().sum()
        J = None
        yield T, loss

        damping = lm.lm_damping
        for _ in range(iters):
            if J is None:  # only for a step that will be taken: none after the last
                J = jacobian(lin)
            delta = lm_step(J, r, damping)
            if delta is None:  # nothing to solve for: a refused step
                damping = damping * 10
                yield T, loss
                continue

            delta = shortened(delta, lm.lm_max_trans, lm.lm_max_rot)
            T_new = dfslam.orthonormalize(T @ se3_exp(delta))
            trial = linearise(model, cfg, K, uv, T_new, z_vals, rgb_m, depth_m, noise, masks)
            r_new = trial.residuals()
            loss_new = r_new.square().sum()
            kept_in_bound = (trial.inside & lin.seen).sum().item()

            if loss_new < loss and kept_in_bound >= lm.lm_keep_seen * n_seen:  # kept
                T = T_new
                lin = trial
                r = r_new
                loss = loss_new
                J = None
                damping = damping / 10
            else:  # refused: towards a short, scaled gradient step
                damping = damping * 10
            yield T, loss

            if delta.abs().max() < lm.lm_tol:
                break
    finally:
        model.requires_grad_(True)


# %% [markdown]
# ## The tracker the loop calls, and the warm-up (ours)
#
# `dfslam.slam` calls a tracker as it calls `dfslam.track`. This one runs Levenberg-Marquardt
# (or, with `tracker = "adam"`, dfslam's own Adam), `warmup_factor` times the iterations for
# frames 1 to `warmup_frames`. Why a warm-up: frame 1 has no velocity prior and starts from frame
# 0's pose, and every frame's motion (1.6-2.9 cm in the bundled rooms' traj.txt) is larger than
# the steps Adam takes at the authors' rates (about 2 mm an iteration: Kingma and Ba, ICLR 2015,
# Sec. 2.1), so the first frames end short of their poses; frames 2 and 3 have Eq. (12)'s guess,
# but it extrapolates frame 1's shortfall. The paper has none: `warmup_frames = 0`.
# Levenberg-Marquardt seldom needs it: its steps shrink tenfold or
# more each time (data/tiny, seed 0, frame 1: 1.8 cm, 1.5 mm, 0.05 mm, then 0.009 mm, under
# `lm_tol`), so within its 3 steps it has converged; there the warm-up's extra steps stopped on
# `lm_tol` within one to five more, each refused (no lower loss), the poses kept were the 3-step
# ones and, its rays drawn once a frame, so was the random stream: the same bytes (frames 0-4).


# %%
def track_lm(model, cfg, lm, K, colour, depth, T_init, gen, iters):
    """Tracking as dfslam.track, by Levenberg-Marquardt (lm_steps) -> the last kept pose (4, 4),
    whose loss is the lowest seen, that loss and the steps taken; (T_init, None, 0) when no
    valid depth lies clear of the border."""
    T = T_init
    loss = None
    steps = -1  # the first pose yielded is the start's
    for T, loss in lm_steps(model, cfg, lm, K, colour, depth, T_init, gen, iters):
        steps += 1
    if loss is None:
        return T_init, None, 0
    return T, loss.item(), steps


def frame_iters(lm, iters, n):
    """A frame's iterations: iters, warmup_factor x that for frames 1..warmup_frames."""
    if 1 <= n <= lm.warmup_frames:
        return iters * lm.warmup_factor
    return iters


def make_tracker(lm):
    """A tracker for dfslam.slam's loop, as dfslam.track is: (model, cfg, K, colour, depth,
    T_init, gen, n) -> (pose (4, 4), loss or None, iterations), by lm's settings (LMConfig)."""

    def tracker(model, cfg, K, colour, depth, T_init, gen, n):
        if lm.tracker == "adam":
            adam = dataclasses.replace(cfg, track_iters=frame_iters(lm, cfg.track_iters, n))
            return dfslam.track(model, adam, K, colour, depth, T_init, gen, n)
        iters = frame_iters(lm, lm.lm_iters, n)
        return track_lm(model, cfg, lm, K, colour, depth, T_init, gen, iters)

    return tracker


# %% [markdown]
# ## The command line: dfslam.py's, and this tracker's settings


# %%
def pop_fields(args, cls):
    """The flags given (a dict of parsed flags, emptied of them) that set fields of cls."""
    names = [f.name for f in dataclasses.fields(cls)]
    return {k: args.pop(k) for k in names if k in args}


def tool_settings(cls, name, scene, flags):
    """The settings (a cls) of the tool `name` in a run: scene.json's "tools" -> name, then the
    flags (a dict)."""
    values = {**(scene.tools or {}).get(name, {}), **flags}
    source = f"{scene.path}/scene.json's tools and the flags: {name}'s settings"
    return dfslam.as_settings(cls, values, source)


def settings(scene, flags):
    """The LMConfig of a run: scene.json's "tools" -> "lm_tracker", then the flags (a dict)."""
    lm = tool_settings(LMConfig, "lm_tracker", scene, flags)
    return check(lm, f"{scene.path}/scene.json's tools and the flags: lm_tracker's settings")


def run_tool(open_run, args, plug_ins):
    """A tool's run: open_run(args) -> (Config, Scene, output folder), plug_ins(cfg, scene) ->
    (tracker, mapper, the tools' settings), then dfslam's loop and files and its summary ->
    the exit status: 2, with one line, on bad input."""
    try:
        cfg, scene, out = open_run(args)
        tracker, mapper, tools = plug_ins(cfg, scene)
        m = dfslam.run_and_save(cfg, scene, out, tracker, tools, mapper)
    except dfslam.InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    print(dfslam.summary(m, scene.name, out))
    return 0


def main(argv=None):
    ap = dfslam.build_parser("dfslam.py's loop with our Levenberg-Marquardt tracker.")
    dfslam.add_flags(ap, LMConfig)
    args = vars(ap.parse_args(argv))
    flags = pop_fields(args, LMConfig)

    def plug_ins(cfg, scene):
        lm = settings(scene, flags)
        tools = {"lm_tracker": dataclasses.asdict(lm)}
        return make_tracker(lm), dfslam.map_keyframe, tools
    return run_tool(dfslam.open_run, args, plug_ins)


if __name__ == "__main__":
    sys.exit(main())
