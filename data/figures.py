# SPDX-License-Identifier: MIT
"""Figures of a finished dfslam run: each equation at work, drawn from the run's own map.

    python dfslam.py --scene data/tiny
    python data/figures.py out/tiny          # or data/evaluate.py, which draws them too

Six figures into the run's figures/ (the factor grids on a slice, one ray through Eq. (2)-(4),
a frame tracked again by both trackers, the mapping window, the run at a glance, model size
against scene size as in the paper's Fig. 7), and trajectory.png, the aligned trajectories from
above; data/evaluate.py also draws the re-rendered views with draw_view. Each figure has a
function that computes its numbers (plain arrays, testable) and one that draws exactly those
numbers as a matplotlib Figure (the object-oriented API: no pyplot state, headless, inline in a
notebook). The map is read, never changed. Bad input exits 2 with one line naming the file.
Needs dfslam.py (one folder up) and matplotlib.
"""
import math
import os
import sys
from typing import NamedTuple

import numpy as np
import torch
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import dfslam  # noqa: E402  (dfslam.py sits one folder up)
import lm_tracker  # noqa: E402  (beside this file: our tracker, drawn beside the paper's)
import reconstruct  # noqa: E402  (beside this file: the run's folder, the PLY reader)


# %% [markdown]
# ## Pictures: a view, the trajectory
#
# A figure is saved without a timestamp or a version in its metadata, so that the same figure
# gives the same bytes. A re-rendered view shows input, rendering and error for colour and depth;
# the trajectory is seen from above, down the cameras' mean up axis.


# %%
def save_figure(fig, path, dpi):
    """A matplotlib Figure as a PNG, with neither a timestamp nor a version in its metadata:
    the same figure, the same bytes."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=dpi, metadata={"Software": None})


def show_image(fig, ax, image, title, **style):
    """An image on ax without pixel ticks; a colour bar beside it unless it is RGB."""
    shown = ax.imshow(image, **style)
    ax.set_title(title, fontsize=10)
    ax.set_axis_off()
    if image.ndim == 2:
        fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.02)


# %%
def draw_view(colour, rgb, depth, d_hat, tr, frame):
    """Input | rendered | error of one view (numpy: colour, rgb (H, W, 3) in [0, 1], depth,
    d_hat (H, W) metres) -> a Figure: colour above, depth below (viridis, in metres, both on
    one scale), the depth error in cm up to 2 tr."""
    valid = depth > 0
    far = depth.max()
    depth_shown = np.where(valid, depth, np.nan)  # no depth: blank, not 0 m
    d_hat_shown = np.where(valid, d_hat, np.nan)
    colour_error = np.abs(rgb - colour).mean(-1)  # (H, W)
    depth_error = 100 * np.abs(d_hat_shown - depth_shown)  # (H, W) cm

    fig = Figure(figsize=(11, 5.6), layout="constrained")
    axes = fig.subplots(2, 3)

    show_image(fig, axes[0, 0], np.clip(colour, 0, 1), "input colour")
    show_image(fig, axes[0, 1], np.clip(rgb, 0, 1), "rendered colour, Eq. (6)")
    show_image(fig, axes[0, 2], colour_error, "|colour error| (mean of R, G, B)",
               cmap="viridis", vmin=0, vmax=0.25)

    depth_scale = dict(cmap="viridis", vmin=0, vmax=far)
    show_image(fig, axes[1, 0], depth_shown, "input depth [m]", **depth_scale)
    show_image(fig, axes[1, 1], d_hat_shown, "rendered depth [m], Eq. (4)", **depth_scale)
    show_image(fig, axes[1, 2], depth_error, "|depth error| [cm]",
               cmap="viridis", vmin=0, vmax=200 * tr)

    fig.suptitle(f"Frame {frame} re-rendered at its estimated pose")
    return fig


def up_axis(poses):
    """The world axis (0, 1 or 2) nearest the cameras' mean up (-y in OpenCV axes), from poses
    (N, 4, 4): rooms are filmed with the camera roughly upright."""
    down = poses[:, :3, 1].mean(0)  # (3,) the cameras' mean +y, in the world
    return int(np.abs(down).argmax())


def draw_trajectory(est_t, gt_t, up):
    """Top view, looking down world axis `up`, of the ground-truth and the rigidly aligned
    estimated camera centres (N, 3), in metres -> a Figure titled with the ATE."""
    ate_cm = dfslam.ate(est_t, gt_t)["ate_rmse_cm"]
    R, t = dfslam.align_rigid(est_t, gt_t)
    aligned = est_t @ R.T + t
    a, b = [k for k in range(3) if k != up]  # the floor's two axes

    fig = Figure(figsize=(6, 5.4), layout="constrained")
    ax = fig.subplots()

    truth = gt_t[:, [a, b]]  # (N, 2) on the floor
    estimate = aligned[:, [a, b]]
    ax.plot(*truth.T, color="0.15", lw=1.5, label="ground truth")
    ax.plot(*estimate.T, color="tab:orange", lw=1.5,
            label="estimate, aligned (rotation + translation)")
    ax.plot(*truth[0], "o", color="0.15", label="first frame")

    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{'xyz'[a]} [m]")
    ax.set_ylabel(f"{'xyz'[b]} [m]")
    ax.set_title(f"Camera centres, top view: ATE RMSE {ate_cm:.2f} cm")
    ax.legend(fontsize=9)
    ax.grid(alpha=0.3)
    return fig


# %% [markdown]
# ## Figures: each equation at work, drawn from the run's own map
#
# Each figure has a function that computes its numbers (plain arrays, from a model, a `Config` and
# the scene) and one that draws exactly those numbers as a matplotlib `Figure`; a `figure_of_`
# function reads what a finished run needs, and `write_figures` saves all six under `figures/`. In
# a notebook, call either half on a finished run, or on `reconstruct.load_map`'s.
#
# ### The factor grids on a slice (Sec. 3.1, Eq. (1))
#
# A horizontal slice through the objects: the height holding the most upright measured surface,
# between the 15th and 85th percentile of heights, so that the floor and the ceiling are left out.
# "Up" is the cameras' mean up vector.


# %%
def view_points(depth, c2w, K):
    """Every pixel's measured surface point (H, W, 3), world coordinates, of one view."""
    H, W = depth.shape
    rows = torch.arange(H, device=depth.device)
    cols = torch.arange(W, device=depth.device)
    v, u = torch.meshgrid(rows, cols, indexing="ij")
    uv = torch.stack([u, v], -1).reshape(-1, 2).float()  # (H W, 2)
    cameras = c2w.expand(len(uv), 4, 4)
    rays_o, rays_d = dfslam.pixel_rays(uv, K, cameras)
    points = rays_o + depth.reshape(-1, 1) * rays_d  # (H W, 3)
    return points.reshape(H, W, 3)


def upright_heights(depth, c2w, K, axis):
    """Heights along world axis `axis` of a view's measured points whose surface stands upright
    (its normal, from the next pixels' points, within 45 degrees of horizontal) -> (P,)."""
    points = view_points(depth, c2w, K)
    corner = points[:-1, :-1]  # (H - 1, W - 1, 3)
    along_u = points[:-1, 1:] - corner
    along_v = points[1:, :-1] - corner
    normal = torch.linalg.cross(along_u, along_v)  # (H - 1, W - 1, 3)
    here = depth[:-1, :-1] > 0
    right = depth[:-1, 1:] > 0
    below = depth[1:, :-1] > 0
    measured = here & right & below  # all three points measured

    vertical = normal[..., axis].abs()
    upright = vertical < math.sqrt(0.5) * normal.norm(dim=-1)  # cos 45 degrees
    return corner[measured & upright][:, axis]


def slice_height(heights, *, band=0.15, bin_m=0.05):
    """A height through the objects: the bin_m-wide bin holding the most upright surface
    (walls hold the same at every height, objects add theirs), searched between the band and
    1 - band quantiles of the heights, so that floor and ceiling clutter is left out."""
    lo, hi = np.quantile(heights, [band, 1 - band])
    edges = np.arange(lo, hi + bin_m, bin_m)
    counts, _ = np.histogram(heights, edges)
    k = int(counts.argmax())
    return float(edges[k] + bin_m / 2)


def mesh_section(verts, faces, axis, height):
    """Where a triangle mesh (V, 3), (F, 3) crosses the plane x[axis] = height: segments
    (M, 2, 3), one a triangle that has vertices on both sides."""
    d = verts[:, axis] - height  # (V,)
    below = d[faces] < 0  # (F, 3)
    f = faces[below.any(1) & ~below.all(1)]  # (M, 3)

    # The two edges of each triangle whose ends lie on opposite sides, and where they cross.
    start = f
    end = np.roll(f, -1, 1)  # edges 0-1, 1-2, 2-0
    cuts = (d[start] < 0) != (d[end] < 0)  # (M, 3)
    t = d[start] / np.where(cuts, d[start] - d[end], 1)
    points = verts[start] + t[..., None] * (verts[end] - verts[start])  # (M, 3, 3)
    two = np.argsort(~cuts, 1, kind="stable")[:, :2]  # (M, 2)
    return np.take_along_axis(points, two[..., None], 1)  # (M, 2, 3)


# %% [markdown]
# On the slice: the coarsest and the finest basis level's channel (their tiles dashed), the
# coefficient channel, their product $f$, and $s$ with its zero level beside the ground truth's
# cross-section.


# %%
class GridSlice(NamedTuple):
    """The factor-grid figure's numbers on a horizontal slice, each image (n_b, n_a): world
    axes a, b across it; the coarsest and finest basis level's channel (its index in f)."""
    axes: tuple  # (a, b): the world axes along the image's columns and rows
    extent: tuple  # (a_lo, a_hi, b_lo, b_hi) metres
    height: float  # metres along the third (vertical) axis
    channels: tuple  # (coarse, finest): their index among the C channels of f
    periods: tuple  # (coarse, finest) metres: each level's tile
    basis_coarse: np.ndarray  # b at the coarse channel
    basis_fine: np.ndarray  # b at the finest channel
    coeff: np.ndarray  # c at the finest channel
    feature: np.ndarray  # f = b * c at the finest channel, Eq. (1)'s input
    sdf: np.ndarray  # s(x), Eq. (1), units of tr
    section: np.ndarray  # (M, 2, 2) the ground-truth mesh's cross-section on (a, b), or None


def factor_slice(model, axis, height, gt_mesh=None, pixels=240):
    """The geometry factor grids on the plane x[axis] = height across the bound, `pixels`
    along its longer side -> GridSlice; gt_mesh (verts, faces) adds its cross-section."""
    grids = model.geo
    bound = grids.bound.cpu().numpy()
    a, b = [k for k in range(3) if k != axis]
    step = max(np.ptp(bound[[a, b]], 1)) / pixels
    along_a = np.arange(bound[a, 0] + step / 2, bound[a, 1], step)
    along_b = np.arange(bound[b, 0] + step / 2, bound[b, 1], step)
    grid_b, grid_a = np.meshgrid(along_b, along_a, indexing="ij")  # (n_b, n_a)

    x = np.zeros((*grid_a.shape, 3))
    x[..., a] = grid_a
    x[..., b] = grid_b
    x[..., axis] = height

    dev = grids.bound.device
    points = torch.tensor(x.reshape(-1, 3), dtype=torch.float32, device=dev)  # (P, 3)
    with torch.no_grad():
        basis = grids.basis_features(points)  # (P, C)
        coeff = grids.coeff_features(points)  # (P, C)
        sdf = model.sdf(points)  # (P,)

    ends = np.cumsum([g.shape[1] for g in grids.basis]) - 1  # each level's last channel
    coarse = int(ends[0])  # the last: the first channels are the smoothest atoms
    fine = int(ends[-1])

    def image(values):
        return values.reshape(grid_a.shape).cpu().numpy()

    section = None
    if gt_mesh is not None:
        section = mesh_section(*gt_mesh, axis, height)[..., [a, b]]

    periods = grids.periods.tolist()
    return GridSlice(
        axes=(a, b),
        extent=(*bound[a], *bound[b]),
        height=height,
        channels=(coarse, fine),
        periods=(periods[0], periods[-1]),
        basis_coarse=image(basis[:, coarse]),
        basis_fine=image(basis[:, fine]),
        coeff=image(coeff[:, fine]),
        feature=image(basis[:, fine] * coeff[:, fine]),
        sdf=image(sdf),
        section=section,
    )


# %%
def mark_tiles(ax, extent, origin, period):
    """Dashed lines where a basis level's tiles meet, inside extent (a_lo, a_hi, b_lo, b_hi)."""
    for edge in np.arange(origin[0], extent[1], period)[1:]:
        ax.axvline(edge, color="white", lw=0.8, ls="--")
    for edge in np.arange(origin[1], extent[3], period)[1:]:
        ax.axhline(edge, color="white", lw=0.8, ls="--")


def draw_factor_slice(g):
    """GridSlice -> a Figure: the coarse and finest basis channel (tiles marked), the
    coefficient channel, their product f, and s(x) with its zero level beside the ground
    truth's cross-section."""
    fig = Figure(figsize=(13, 7.6), layout="constrained")
    axes = fig.subplots(2, 3)
    names = "xyz"
    origin = (g.extent[0], g.extent[2])
    style = dict(extent=g.extent, origin="lower", cmap="viridis")
    coarse, fine = g.channels

    panels = [
        (g.basis_coarse, f"coarsest basis level, b channel {coarse}\ntile {g.periods[0]:.2f} m"),
        (g.basis_fine, f"finest basis level, b channel {fine}\ntile {g.periods[1]:.2f} m"),
        (g.coeff, f"coefficient grid, c channel {fine}"),
        (g.feature, f"f = b * c, channel {fine} (Sec. 3.1)"),
    ]
    for ax, (values, title) in zip(axes.flat, panels):
        shown = ax.imshow(values, **style)
        fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.03)
        ax.set_title(title, fontsize=10)

    mark_tiles(axes[0, 0], g.extent, origin, g.periods[0])
    mark_tiles(axes[0, 1], g.extent, origin, g.periods[1])

    sdf_ax = axes[1, 1]
    shown = sdf_ax.imshow(
        g.sdf.clip(-1, 1),
        extent=g.extent,
        origin="lower",
        cmap="RdBu",
        vmin=-1,
        vmax=1,
    )
    fig.colorbar(shown, ax=sdf_ax, fraction=0.046, pad=0.03)
    sdf_ax.set_title("s(x) = MLP_g(f_g(x)) [tr], Eq. (1)\nzero level black", fontsize=10)

    level_ax = axes[1, 2]
    level_ax.set_title("zero level of s against the ground truth", fontsize=10)
    for ax in (sdf_ax, level_ax):
        zero = dict(levels=[0], colors="black", linewidths=1)
        ax.contour(g.sdf, extent=g.extent, **zero)

    if g.section is not None:
        level_ax.add_collection(LineCollection(g.section, colors="tab:orange", linewidths=1,
                                               label="ground-truth mesh"))
        level_ax.legend(fontsize=8, loc="upper right")
    level_ax.set_xlim(g.extent[:2])
    level_ax.set_ylim(g.extent[2:])
    level_ax.set_aspect("equal")

    for ax in axes.flat:
        ax.set_xlabel(f"{names[g.axes[0]]} [m]", fontsize=9)
        ax.set_ylabel(f"{names[g.axes[1]]} [m]", fontsize=9)

    vertical = names[3 - sum(g.axes)]
    fig.suptitle(f"Factor grids (Sec. 3.1, Eq. 1): the geometry field on the slice "
                 f"{vertical} = {g.height:.2f} m")
    return fig


# %%
def figure_of_grids(model, scene, ids, est, every):
    """The factor-grid figure on a slice through the objects: at the height of most upright
    surface in every every-th view (at its estimated pose)."""
    axis = up_axis(est)
    heights = []
    for n in range(0, len(ids), every):
        depth = dfslam.read_frame(scene, ids[n])[1]
        c2w = torch.tensor(est[n], dtype=torch.float32)
        heights.append(upright_heights(depth, c2w, scene.K, axis).numpy())
    height = slice_height(np.concatenate(heights))

    gt_mesh = None
    if scene.gt_mesh:
        gt_mesh = reconstruct.read_ply(scene.gt_mesh)[:2]
    return draw_factor_slice(factor_slice(model, axis, height, gt_mesh))


# %% [markdown]
# ### One ray through Eq. (2)-(4) and the losses' bands
#
# The ray through the valid pixel nearest the image centre, sampled as training samples it: $s$ at
# each sample, coloured by the loss term that sees it, over the opacity, the transmittance and the
# weights; $\sum_i w_i z_i$ is drawn where Eq. (4) puts it, beside the measured $D$.


# %%
class RayProfile(NamedTuple):
    """One ray's samples (S,) and what Eq. (2)-(4) and the loss bands make of them."""
    z: np.ndarray  # sample depths along the optical axis (m)
    surface: np.ndarray  # True: one of the n_surf samples around D, else stratified
    sdf: np.ndarray  # s at each sample, units of tr
    alpha: np.ndarray  # opacity, Eq. (2)
    trans: np.ndarray  # transmittance prod_{j<i} (1 - alpha_j)
    weights: np.ndarray  # w = alpha * trans, Eq. (3)
    free: np.ndarray  # the samples the free-space term sees, Eq. (9)
    centre: np.ndarray  # ... the SDF term's centre band, Eq. (10)
    tail: np.ndarray  # ... the SDF term's tail, Eq. (10)
    depth_m: float  # D, measured
    depth: float  # sum w z, Eq. (4)
    tr: float
    centre_band: float


def central_pixel(depth):
    """The pixel (u, v) with depth nearest the image's centre."""
    H, W = depth.shape
    v, u = torch.nonzero(depth > 0, as_tuple=True)
    du = u - (W - 1) / 2
    dv = v - (H - 1) / 2
    gap = du ** 2 + dv ** 2
    k = int(gap.argmin())
    return int(u[k]), int(v[k])


def ray_profile(model, cfg, K, depth, c2w, pixel, gen):
    """Render the ray through pixel (u, v) of a view (depth (H, W), c2w (4, 4)) as training
    samples it -> RayProfile."""
    u, v = pixel
    uv = torch.tensor([[u, v]], dtype=torch.float32, device=depth.device)
    rays_o, rays_d = dfslam.pixel_rays(uv, K, c2w[None])
    depth_m = depth[v, u][None]  # (1,)
    with torch.no_grad():
        _, d_hat, sdf, z = dfslam.render_pixels(model, cfg, rays_o, rays_d, depth_m, gen)

    nodes = dfslam.z_nodes(depth_m, n_strat=cfg.n_strat, n_surf=cfg.n_surf, far=cfg.strat_far,
                    halfwidth=cfg.surf_halfwidth, tr=cfg.tr)
    surface = torch.argsort(nodes, dim=-1, stable=True) >= cfg.n_strat  # jitter keeps the order

    alpha = dfslam.opacity(sdf, cfg.beta)
    bands = dfslam.sample_masks(z, depth_m, tr=cfg.tr, centre_band=cfg.centre_band)

    def row(values):
        return values[0].cpu().numpy()

    return RayProfile(
        z=row(z),
        surface=row(surface),
        sdf=row(sdf),
        alpha=row(alpha),
        trans=row(dfslam.transmittance(alpha)),
        weights=row(dfslam.sdf_to_weights(sdf, cfg.beta)),
        free=row(bands[0]),
        centre=row(bands[1]),
        tail=row(bands[2]),
        depth_m=depth_m.item(),
        depth=d_hat.item(),
        tr=cfg.tr,
        centre_band=cfg.centre_band,
    )


# %%
def shade_bands(ax, r):
    """The truncation region D +- tr and its centre band, and the measured and rendered depth."""
    D = r.depth_m
    ax.axvspan(D - r.tr, D + r.tr, color="tab:orange", alpha=0.15)
    band = r.centre_band * r.tr
    ax.axvspan(D - band, D + band, color="tab:red", alpha=0.2)
    ax.axvline(D, color="black", ls="--", lw=1, label="D, measured")
    ax.axvline(r.depth, color="tab:green", lw=1, label=r"$\sum_i w_i z_i$, Eq. (4)")


def draw_ray(r, title):
    """RayProfile -> a Figure: s at each sample, coloured by the loss term that sees it, over
    alpha, transmittance and weights; the whole ray on the left, D +- 2.5 tr on the right."""
    fig = Figure(figsize=(13, 7), layout="constrained")
    axes = fig.subplots(2, 2, sharex="col")

    terms = [
        (r.free, "tab:blue", "free space, Eq. (9)"),
        (r.centre, "tab:red", "SDF centre band, Eq. (10)"),
        (r.tail, "tab:orange", "SDF tail, Eq. (10)"),
        (~(r.free | r.centre | r.tail), "0.6", "no SDF term"),
    ]

    for column in range(2):
        top = axes[0, column]
        bottom = axes[1, column]
        for ax in (top, bottom):
            shade_bands(ax, r)

        top.plot(r.z, r.sdf, color="0.7", lw=1)
        for mask, colour, label in terms:
            top.plot([], [], "s", color=colour, label=label)  # the legend's entry
            for kind, marker in ((False, "o"), (True, "D")):
                keep = mask & (r.surface == kind)
                top.plot(r.z[keep], r.sdf[keep], marker, color=colour, ms=5)

        top.set_ylim(-1.6, 1.6)
        top.set_ylabel("s [tr]")

        bottom.plot(r.z, r.alpha, ".-", color="tab:purple", label="alpha, Eq. (2)")
        bottom.plot(r.z, r.trans, ".-", color="tab:gray", label="transmittance")
        bottom.plot(r.z, r.weights, ".-", color="tab:green", label="w, Eq. (3)")
        bottom.set_xlabel("z [m]")

    near = 2.5 * r.tr
    axes[1, 1].set_xlim(r.depth_m - near, r.depth_m + near)

    axes[0, 0].set_title("the whole ray (dots: stratified, diamonds: surface samples)")
    axes[0, 1].set_title(f"near the surface: D ± tr shaded, centre band "
                         f"± {r.centre_band} tr darker")

    axes[0, 1].legend(fontsize=8, loc="lower left")
    axes[1, 1].legend(fontsize=8, loc="upper right")

    fig.suptitle(title)
    return fig


def figure_of_ray(model, cfg, scene, ids, est, n):
    """The central ray of frame ids[n] at its estimated pose, sampled as training does."""
    dev = next(model.parameters()).device
    depth = dfslam.read_frame(scene, ids[n])[1].to(dev)
    c2w = torch.tensor(est[n], dtype=torch.float32, device=dev)
    gen = torch.Generator(dev).manual_seed(cfg.seed)

    ray = ray_profile(model, cfg, scene.K, depth, c2w, central_pixel(depth), gen)
    return draw_ray(ray, f"One ray of frame {ids[n]} through Eq. (2)-(4) and the losses' bands")


# %% [markdown]
# ### Tracking one frame again (Eq. (11)-(12))
#
# A middle frame tracked again on the final map from two starts, to see what the velocity prior
# is worth: Eq. (12)'s guess from the two previous estimates, and the previous pose itself; and
# by both trackers, Adam and Levenberg-Marquardt, to see which settles. After each step, the
# loss and the pose's error against the ground truth; the rotation's error is the angle of the
# relative rotation $R$, $\arccos((\mathrm{tr}\,R - 1)/2)$. A Levenberg-Marquardt step costs
# more than an Adam iteration (a Jacobian of six columns), so the steps are not equal work.


# %%
class TrackTrace(NamedTuple):
    """Tracking one frame again, from each start: after each step (starts, steps) the loss of
    Eq. (11) and the pose's error against the ground truth (nan without it)."""
    starts: tuple  # the starts' names
    loss: np.ndarray  # (starts, steps)
    trans_cm: np.ndarray  # (starts, steps)
    rot_deg: np.ndarray  # (starts, steps)
    kept: np.ndarray  # (starts,) the lowest-loss step: the pose track keeps
    poses: np.ndarray  # (starts, steps, 4, 4)


def pose_error(T, gt):
    """Translation (cm) and rotation (degrees) between two poses (4, 4), numpy."""
    trans_cm = 100 * np.linalg.norm(T[:3, 3] - gt[:3, 3])
    relative = T[:3, :3].T @ gt[:3, :3]
    cos = (np.trace(relative) - 1) / 2
    return trans_cm, math.degrees(math.acos(np.clip(cos, -1, 1)))


def tracking_trace(model, cfg, K, frame, starts, gt, *, iters, seed, steps_of):
    """Track frame (colour, depth) from each of starts (a dict: name -> (4, 4)) for iters by
    steps_of (dfslam.track_steps, or a function called as it is), the generator seeded alike
    each time -> TrackTrace, the poses after 0, 1, 2 ... steps (rows padded with nan where
    Levenberg-Marquardt stopped early); gt (4, 4) numpy or None."""
    colour, depth = frame
    rows = []
    for T_init in starts.values():
        gen = torch.Generator(depth.device).manual_seed(seed)
        steps = steps_of(model, cfg, K, colour, depth, T_init, gen, iters)
        row = []
        for T, loss in steps:
            row.append((T.cpu().double().numpy(), loss.item()))
        rows.append(row)

    width = max(len(row) for row in rows)
    poses = np.full((len(rows), width, 4, 4), np.nan)  # (starts, steps, 4, 4)
    loss = np.full((len(rows), width), np.nan)  # (starts, steps)
    errors = np.full((len(rows), width, 2), np.nan)
    for k, row in enumerate(rows):
        for i, (T, value) in enumerate(row):
            poses[k, i] = T
            loss[k, i] = value
            if gt is not None:
                errors[k, i] = pose_error(T, gt)
    return TrackTrace(
        starts=tuple(starts),
        loss=loss,
        trans_cm=errors[..., 0],
        rot_deg=errors[..., 1],
        kept=np.nanargmin(loss, 1),  # the first lowest, as track's strict "<" keeps
        poses=poses,
    )


def join_traces(a, b):
    """Two TrackTraces as one, b's starts after a's, the shorter rows padded with nan."""
    width = max(a.loss.shape[1], b.loss.shape[1])

    def padded(x):
        missing = width - x.shape[1]
        shape = (x.shape[0], missing, *x.shape[2:])
        return np.concatenate([x, np.full(shape, np.nan)], 1)

    arrays = {}
    for name in ("loss", "trans_cm", "rot_deg", "poses"):
        rows = [padded(getattr(a, name)), padded(getattr(b, name))]
        arrays[name] = np.concatenate(rows)
    starts = a.starts + b.starts
    kept = np.concatenate([a.kept, b.kept])
    return TrackTrace(starts=starts, kept=kept, **arrays)


# %%
def draw_tracking(t, title, budgets):
    """TrackTrace -> a Figure: loss, translation and rotation error after each step, a line a
    start (and tracker), the kept pose starred, and each tracker's budget of steps in a run
    dotted (budgets: {label: steps})."""
    fig = Figure(figsize=(13, 4.4), layout="constrained")
    axes = fig.subplots(1, 3)

    series = [
        (t.loss, "loss, Eq. (11)"),
        (t.trans_cm, "|t - t_gt| [cm]"),
        (t.rot_deg, "rotation error [degrees]"),
    ]

    steps = np.arange(t.loss.shape[1])  # 0: the start
    for ax, (values, label) in zip(axes, series):
        for k, name in enumerate(t.starts):
            style = "s--" if name.startswith("Levenberg") else ".-"
            line = ax.plot(steps, values[k], style, ms=4, label=name)[0]
            kept = t.kept[k]
            colour = line.get_color()
            ax.plot(steps[kept], values[k, kept], "*", ms=14, color=colour)

        for (what, budget), dots in zip(budgets.items(), (":", "-.")):
            ax.axvline(budget, color="0.4", ls=dots, label=what)
        ax.set_xlabel("steps taken (0: the start)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)

    axes[0].set_yscale("log")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=3, fontsize=8)  # off the curves

    fig.suptitle(title + " (stars: the pose tracking keeps)")
    return fig


def figure_of_tracking(model, cfg, scene, ids, est, n, lm):
    """Frame ids[n] tracked again on the final map by Adam and by Levenberg-Marquardt (ours, by
    lm's settings), each from Eq. (12)'s guess and from the previous pose, for 1.5 x its budget;
    None before the third frame, or for a frame that cannot be tracked (untracked)."""
    if n < 2:
        return None

    dev = next(model.parameters()).device
    frame = dfslam.read_frame(scene, ids[n])
    frame = [t.to(dev) for t in frame]
    previous = torch.tensor(est[n - 1], dtype=torch.float32, device=dev)
    before = torch.tensor(est[n - 2], dtype=torch.float32, device=dev)
    if dfslam.untracked(model.geo.bound, cfg, scene.K, frame[1], previous):
        return None

    starts = {
        "constant velocity, Eq. (12)": dfslam.const_velocity(previous, before),
        "the previous pose": previous,
    }

    truth = None
    if scene.poses is not None:
        truth = scene.poses[ids[n]]
    if truth is not None and not np.isfinite(truth).all():
        truth = None  # no ground truth for this frame

    def lm_steps(model, cfg, K, colour, depth, T_init, gen, iters):  # as track_steps is called
        return lm_tracker.lm_steps(model, cfg, lm, K, colour, depth, T_init, gen, iters)

    trackers = [
        ("Adam", dfslam.track_steps, cfg.track_iters),
        ("Levenberg-Marquardt (ours)", lm_steps, lm_tracker.frame_iters(lm, lm.lm_iters, n)),
    ]
    traces = []
    budgets = {}
    for name, steps_of, budget in trackers:
        iters = budget + budget // 2  # past the budget: does either start still improve?
        named = {f"{name}, from {k}": T for k, T in starts.items()}
        trace = tracking_trace(model, cfg, scene.K, frame, named, truth, iters=iters,
                               seed=cfg.seed, steps_of=steps_of)
        traces.append(trace)
        # Adam's last iteration moves a pose it never evaluates; LM evaluates each step.
        steps = budget - 1 if steps_of is dfslam.track_steps else budget
        budgets[f"{name}: the budget's {steps} steps"] = steps

    title = f"Tracking (Eq. 11-12): frame {ids[n]} again on the final map"
    return draw_tracking(join_traces(*traces), title, budgets)


# %% [markdown]
# ### The mapping window (Sec. 3.3)
#
# The last keyframe's window: how much of it each earlier keyframe sees, which `select_window`
# takes, and the cameras from above, an arrow along each optical axis.


# %%
def read_keyframes(scene, ids, est, mapped):
    """Keyframes of the run's mapped frames (positions in ids) at their estimated poses."""
    keyframes = []
    for n in mapped:
        colour, depth = dfslam.read_frame(scene, ids[n])
        c2w = torch.tensor(est[n], dtype=torch.float32)
        keyframes.append(dfslam.make_keyframe(colour, depth, c2w, scene.depth_scale))
    return keyframes


class WindowChoice(NamedTuple):
    """The mapping window of one keyframe: every earlier keyframe's co-visibility and choice."""
    frames: np.ndarray  # (B + 1,) frame numbers: the earlier keyframes, then this one
    overlap: np.ndarray  # (B,) the fraction of this keyframe's points each one sees
    window: list  # indices into frames[:-1], oldest first: select_window's
    centres: np.ndarray  # (B + 1, 3) camera centres
    forward: np.ndarray  # (B + 1, 3) viewing directions (camera z)


def window_choice(cfg, K, keyframes, frames, gen):
    """The window map_keyframe chooses for keyframes[-1] among the earlier ones (frame numbers
    `frames`), as choose_window measures it -> WindowChoice."""
    earlier = keyframes[:-1]
    overlap, window = dfslam.choose_window(cfg, K, earlier, keyframes[-1], gen)
    poses = torch.stack([kf.c2w for kf in keyframes]).cpu().numpy()  # (B + 1, 4, 4)
    return WindowChoice(
        frames=np.asarray(frames),
        overlap=overlap.cpu().numpy(),
        window=window,
        centres=poses[:, :3, 3],
        forward=poses[:, :3, 2],
    )


# %%
def draw_window(w, up, map_window):
    """WindowChoice -> a Figure: the co-visibility bars, the window's in orange, beside a top
    view (across world axis `up`) of the keyframe cameras, the window's highlighted."""
    fig = Figure(figsize=(13, 5), layout="constrained")
    bars, top = fig.subplots(1, 2, width_ratios=(1.3, 1))

    chosen = np.isin(np.arange(len(w.overlap)), w.window)
    colours = np.where(chosen, "tab:orange", "0.65")
    width = 0.8 * np.diff(w.frames).min()

    bars.bar(w.frames[:-1], w.overlap, width=width, color=colours)
    bars.bar(
        w.frames[-2],
        w.overlap[-1],
        width=width,
        color="none",
        edgecolor="black",
        hatch="//",
        label="the last keyframe: always in",
    )

    bars.set_xlabel("keyframe (frame number)")
    bars.set_ylabel("co-visibility: share of its points seen")
    bars.set_title(f"|W| - 2 = {map_window - 2} most co-visible + the last keyframe "
                   f"+ frame {w.frames[-1]}", fontsize=10)
    bars.legend(fontsize=8)

    a, b = [k for k in range(3) if k != up]
    span = np.ptp(w.centres[:, [a, b]], 0).max()
    arrow = 0.15 * max(span, 0.1)  # metres

    current = np.arange(len(w.frames)) == len(w.frames) - 1
    earlier = np.append(~chosen, False)
    groups = [
        (earlier, "0.65", "earlier keyframes"),
        (np.append(chosen, False), "tab:orange", "in the window"),
        (current, "tab:red", f"frame {w.frames[-1]}"),
    ]

    for keep, colour, label in groups:
        c = w.centres[keep][:, [a, b]]
        f = w.forward[keep][:, [a, b]]
        top.quiver(
            *c.T,
            *f.T,
            color=colour,
            angles="xy",
            scale_units="xy",
            scale=1 / arrow,  # an arrow `arrow` metres long
            width=0.004,
            label=label,
        )
        top.plot(c[:, 0], c[:, 1], "o", color=colour, ms=3)

    tips = w.centres + arrow * w.forward
    tips = tips[:, [a, b]]
    top.update_datalim(tips)  # the arrows' tips inside the axes too
    top.autoscale_view()

    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel(f"{'xyz'[a]} [m]")
    top.set_ylabel(f"{'xyz'[b]} [m]")
    top.set_title("keyframe cameras, top view (arrows: viewing direction)", fontsize=10)
    top.legend(fontsize=8)

    fig.suptitle("Mapping window (Sec. 3.3): which keyframes are optimised with this one")
    return fig


# %%
def figure_of_window(cfg, scene, ids, est, steps):
    """The last keyframe's mapping window, from the run's mapped frames (steps.txt) at their
    estimated poses; None with fewer than two keyframes."""
    mapped = np.flatnonzero(~np.isnan(steps["map_loss"]))
    if len(mapped) < 2:
        return None

    keyframes = read_keyframes(scene, ids, est, mapped)
    gen = torch.Generator().manual_seed(cfg.seed)
    numbers = [ids[n] for n in mapped]  # the keyframes' frame numbers
    w = window_choice(cfg, scene.K, keyframes, numbers, gen)
    return draw_window(w, up_axis(est), cfg.map_window)


# %% [markdown]
# ### The run at a glance
#
# From `steps.txt`: each frame's camera error as printed and after the ATE's alignment, the
# tracking loss and the mapping loss. Where a long run goes wrong shows here.


# %%
def draw_glance(steps, aligned_cm):
    """A run's steps.txt columns (read_steps) and the per-frame aligned error (N,) or None ->
    a Figure: the error, the tracking loss and the mapping loss against the frame."""
    fig = Figure(figsize=(12, 7.5), layout="constrained")
    error, track, mapping = fig.subplots(3, 1, sharex=True)

    frame = steps["frame"] + 1  # as the per-frame line counts
    error.plot(frame, steps["dist_cm"], color="tab:blue", label="|t - t_gt| (as printed)")
    if aligned_cm is not None:
        rmse = np.sqrt(np.nanmean(aligned_cm ** 2))
        error.plot(frame, aligned_cm, color="tab:orange",
                   label=f"after alignment (ATE RMSE {rmse:.2f} cm)")
    error.set_ylabel("camera error [cm]")
    error.legend(fontsize=8)

    track.plot(frame, steps["track_loss"], ".", ms=3, color="tab:green")
    track.set_ylabel("tracking loss, Eq. (11)")

    mapped = ~np.isnan(steps["map_loss"])
    map_loss = steps["map_loss"][mapped]
    mapping.plot(frame[mapped], map_loss, "o-", ms=3, color="tab:purple")
    mapping.set_ylabel("mapping loss, Eq. (11)")
    mapping.set_xlabel("frame")

    for ax, values in ((track, steps["track_loss"]), (mapping, steps["map_loss"])):
        if (values > 0).any():  # a loss of 0 (nothing seen) has no place on a log axis
            ax.set_yscale("log")
    for ax in (error, track, mapping):
        ax.grid(alpha=0.3)

    fig.suptitle("The run at a glance (Sec. 3.3): every frame's error and losses")
    return fig


def figure_of_glance(scene, ids, est, steps):
    """The run at a glance, with each frame's aligned error where there is ground truth."""
    errors = None
    if scene.poses is not None:
        gt = scene.poses[ids]
        ok = np.isfinite(gt).all((1, 2))
        errors = np.full(len(est), np.nan)  # (N,) cm
        centres = est[ok, :3, 3]  # (N', 3)
        errors[ok] = dfslam.aligned_errors(centres, gt[ok, :3, 3])
    return draw_glance(steps, errors)


# %% [markdown]
# ### Model size against scene size (Fig. 7)
#
# `SceneModel`'s parameters on cubes of 1 to 40 m stay the same: the budget fixes them, and
# tiling is what lets that budget reach cells as fine as M / 384. The price is resolution,
# since the tiles, and so the cells, grow with the scene (`SceneModel`'s
# periods follow the bound's largest extent). Two dense grids of as many channels compare like
# with like: one with cells as fine as the factor grids' finest at each size (as many parameters
# at every size, about 100 times ours), and one whose cells stay as fine as this map's (it grows
# with the volume). The right panel shows the resolution each gets.


# %%
class ModelSizes(NamedTuple):
    """Fig. 7's numbers, each (sides,): parameters and the finest geometry cell (m)."""
    sides: np.ndarray  # side of a cubic scene (m)
    ours: np.ndarray  # SceneModel's parameters
    ours_cell: np.ndarray  # its finest geometry cell: a finest tile / its cells
    dense_same: np.ndarray  # a dense grid with ours_cell cells, as many channels
    dense_fixed: np.ndarray  # a dense grid with `cell`-metre cells at every size
    cell: float  # the fixed cell (m)


def finest_cell(model):
    """The geometry's finest basis cell (m): its tile over the cells between end nodes."""
    finest = model.geo
    reso = finest.basis[-1].shape[-1]
    return finest.periods[-1].item() / (reso - 1)


def model_sizes(cfg, cell, sides=(1, 2, 5, 10, 20, 40)):
    """SceneModel's parameters and finest cell on cubes of these sides (m), and those of dense
    grids of as many channels, at those cells and at `cell`-metre cells -> ModelSizes."""
    channels = sum(cfg.basis_dims)
    ours = []
    ours_cell = []
    for side in sides:
        model = dfslam.SceneModel(cfg, [[0, side]] * 3)
        ours.append(sum(p.numel() for p in model.parameters()))
        ours_cell.append(finest_cell(model))

    sides = np.array(sides, float)
    ours_cell = np.array(ours_cell)
    dense_same = channels * (sides / ours_cell) ** 3
    dense_fixed = channels * (sides / cell) ** 3
    ours = np.array(ours, float)
    return ModelSizes(sides, ours, ours_cell, dense_same, dense_fixed, cell)


def draw_model_sizes(m):
    """ModelSizes -> a Figure: parameters against the side, as the paper's Fig. 7, and the
    cell each gets, both axes logarithmic."""
    fig = Figure(figsize=(11, 4.6), layout="constrained")
    size, resolution = fig.subplots(1, 2)
    fixed_cm = 100 * m.cell

    ours = "factor grids + decoders (this model)"
    same = "dense grid, cells as fine as ours at each size"
    fixed = f"dense grid, {fixed_cm:.1f} cm cells at every size"
    size.loglog(m.sides, m.ours, "o-", color="tab:orange", label=ours)
    size.loglog(m.sides, m.dense_same, "^:", color="tab:blue", label=same)
    size.loglog(m.sides, m.dense_fixed, "s--", color="0.3", label=fixed)
    size.set_ylabel("parameters")
    size.set_title("Model size against scene size (Fig. 7)")

    resolution.loglog(m.sides, 100 * m.ours_cell, "o-", color="tab:orange", label=ours)
    resolution.loglog(m.sides, np.full(len(m.sides), fixed_cm), "s--", color="0.3",
                      label=fixed)
    resolution.set_ylabel("finest geometry cell [cm]")
    resolution.set_title("The resolution each gets")

    for ax in (size, resolution):
        ax.set_xlabel("side of a cubic scene [m]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    return fig


def figure_of_model_size(cfg, bound):
    """Fig. 7, the fixed dense grid with this map's finest geometry cells (about M /
    scene_reso_g)."""
    model = dfslam.SceneModel(cfg, bound)
    return draw_model_sizes(model_sizes(cfg, finest_cell(model)))


# %% [markdown]
# All of them, for a finished run: the ray and the tracked frame are the frame nearest the middle
# of the run that has depth; the run's own numbers come from `steps.txt`.


# %%
def read_steps(path):
    """A run's steps.txt -> a dict of its columns (N,), nan where a step did not run."""
    table = dfslam.read_table(path)
    names = dfslam.STEPS_HEADER[2:].split()
    return {name: table[:, k] for k, name in enumerate(names)}


def figure_of_trajectory(scene, ids, est):
    """The aligned trajectories from above, or None without ground truth for 3 frames."""
    if scene.poses is None:
        return None
    ok = np.isfinite(scene.poses[ids]).all((1, 2))
    if ok.sum() <= 2:
        return None
    gt_t = scene.poses[ids][ok, :3, 3]
    return draw_trajectory(est[ok, :3, 3], gt_t, up_axis(est))


def write_views(pictures, cfg, out_dir, dpi=reconstruct.EvalConfig.picture_dpi):
    """view_NNNNNN.png in out_dir for each re-rendered view's images {frame number: (colour,
    rgb, depth, d_hat)} (reconstruct.rerender_views')."""
    for frame, images in pictures.items():
        fig = draw_view(*images, cfg.tr, frame)
        save_figure(fig, os.path.join(out_dir, f"view_{frame:06d}.png"), dpi)


def middle_frame(scene, ids):
    """The position in ids nearest the middle whose frame has depth, from 2 on where there
    are 3 frames (tracking's Eq. (12) needs two before); the first frame has depth."""
    first = min(2, len(ids) - 1)
    middle = len(ids) // 2
    for gap in range(len(ids)):
        for n in (middle - gap, middle + gap):
            if not first <= n < len(ids):
                continue
            depth = dfslam.read_frame(scene, ids[n])[1]
            if (depth > 0).any():
                return n
    return 0


def write_figures(model, cfg, scene, ids, est, out_dir, ev=reconstruct.EvalConfig(),
                  lm=lm_tracker.LMConfig()):
    """The six figures of the run in out_dir (its map, poses est (N, 4, 4) of frames ids, and
    steps.txt) as figures/NAME.png, by the evaluation's settings ev and our tracker's lm -> the
    names drawn. The map is read, never changed."""
    steps = read_steps(os.path.join(out_dir, "steps.txt"))
    n = middle_frame(scene, ids)  # the ray's and the tracked frame

    figures = {
        "factor_grids": figure_of_grids(model, scene, ids, est, ev.eval_every),
        "ray": figure_of_ray(model, cfg, scene, ids, est, n),
        "tracking": figure_of_tracking(model, cfg, scene, ids, est, n, lm),
        "window": figure_of_window(cfg, scene, ids, est, steps),
        "glance": figure_of_glance(scene, ids, est, steps),
        "model_size": figure_of_model_size(cfg, scene.bound),
    }

    drawn = {name: fig for name, fig in figures.items() if fig is not None}
    for name, fig in drawn.items():
        save_figure(fig, os.path.join(out_dir, "figures", f"{name}.png"), ev.picture_dpi)
    return list(drawn)


def write_all(run_dir, model, run, est):
    """The six figures and trajectory.png of the run in run_dir (reconstruct.open_scene's run,
    its map and poses) -> the names drawn."""
    lm = dfslam.as_settings(lm_tracker.LMConfig, run.tools.get("lm_tracker", {}),
                            f"{run_dir}/config.json: lm_tracker's settings")
    drawn = write_figures(model, run.cfg, run.scene, run.ids, est, run_dir, run.ev, lm)
    fig = figure_of_trajectory(run.scene, run.ids, est)
    if fig is not None:
        save_figure(fig, os.path.join(run_dir, "trajectory.png"), run.ev.picture_dpi)
    return drawn


def main(argv=None):
    args = reconstruct.run_parser(__doc__.split("\n")[0]).parse_args(argv)
    try:
        run = reconstruct.open_scene(args.run, reconstruct.eval_flags(args))
        model, est = reconstruct.open_map(args.run, args.device)
        drawn = write_all(args.run, model, run, est)
    except dfslam.InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    print(f"figures: {', '.join(drawn)} in {args.run}/figures/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
