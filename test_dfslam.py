# SPDX-License-Identifier: MIT
"""Tests for dfslam.py and data/: each equation against a slow, obvious computation, the
properties the paper states, and end-to-end runs on data/tiny. The sections follow dfslam.py's,
then the tools' in data/.

    python -m pytest -q                  # everything
    python -m pytest -q -k "not slow"    # without the tests that run SLAM (names with 'slow')
"""
import argparse
import copy
import dataclasses
import functools
import importlib.util
import inspect
import io
import itertools
import json
import math
import os
import re
import shutil
import sys
import types
import warnings

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import dfslam

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "data"))  # the tools beside dfslam.py, which import it
import blend  # noqa: E402  (data/blend.py)
import evaluate  # noqa: E402  (data/evaluate.py)
import figures  # noqa: E402  (data/figures.py)
import lm_tracker  # noqa: E402  (data/lm_tracker.py)
import ours  # noqa: E402  (data/ours.py)
import reconstruct  # noqa: E402  (data/reconstruct.py)

TINY = os.path.join(HERE, "data", "tiny")
ROOM0 = [[-2.9, 8.9], [-3.2, 5.5], [-3.5, 3.3]]  # the authors' Replica room0 bound (m)
K_SMALL = (50.0, 50.0, 31.5, 23.5)  # a 64 x 48 camera
FIGURES = sorted(["factor_grids", "ray", "tracking", "window", "glance", "model_size"])


# ---- fixtures and the slow, obvious versions -------------------------------------------------
def data_script(name):
    """Import data/<name>.py afresh (the converters, make_tiny and the benchmark are scripts)."""
    path = os.path.join(HERE, "data", f"{name}.py")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def small_cfg(**changes):
    """A Config small enough for a test to build models in milliseconds."""
    base = dict(
        param_budget=100_000,
        coeff_reso=16,
        scene_reso_g=64,
        scene_reso_a=64,
        n_strat=12,
        n_surf=8,
    )
    return dfslam.Config(**{**base, **changes})


def n_params(model):
    return sum(p.numel() for p in model.parameters())


def quiet(message):
    """A log that drops what it is given."""


@pytest.fixture
def spy(monkeypatch):
    """spy("name") records each call of dfslam.name (its arguments by name) and still runs it;
    spy("name", fake) runs fake instead; module=figures (say) spies on a tool of data/.
    Returns the list of calls."""
    def install(name, fake=None, module=dfslam):
        real = inspect.unwrap(getattr(module, name))  # not an earlier spy
        signature = inspect.signature(real)
        calls = []

        def wrapper(*args, **kwargs):
            calls.append(signature.bind(*args, **kwargs).arguments)
            return (fake or real)(*args, **kwargs)
        wrapper.__wrapped__ = real
        monkeypatch.setattr(module, name, wrapper)
        return calls
    return install


@pytest.fixture(scope="module")
def tiny_model():
    """data/tiny's scene, settings and a map fitted to its first frame (a few seconds), with
    the lookup a CPU run uses."""
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config({**scene.config, "device": "cpu"})
    scene = dfslam.prepare_scene(scene, cfg, log=quiet)
    torch.manual_seed(0)
    model = dfslam.SceneModel(cfg, scene.bound, dfslam.cpu_lookup(cfg.lookup_split))
    colour, depth = dfslam.read_frame(scene, 0)
    T0 = torch.tensor(scene.poses[0], dtype=torch.float32)
    kf = dfslam.make_keyframe(colour, depth, T0, scene.depth_scale)
    gen = torch.Generator().manual_seed(0)
    dfslam.map_window(model, cfg, scene.K, [kf], gen, iters=40, n_fixed=1)
    return scene, cfg, model


def tiny_frame(scene, i):
    """Frame i of a scene with its ground-truth pose as a float32 tensor."""
    colour, depth = dfslam.read_frame(scene, i)
    return colour, depth, torch.tensor(scene.poses[i], dtype=torch.float32)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The README's command on data/tiny (CPU), then data/evaluate.py on what it wrote."""
    out = str(tmp_path_factory.mktemp("tiny"))
    assert dfslam.main(["--scene", TINY, "--out", out, "--device", "cpu"]) == 0
    assert evaluate.main([out]) == 0
    with open(os.path.join(out, "metrics.json")) as f:
        metrics = json.load(f)
    return dfslam.load_scene(TINY), metrics, out


def slow_trilinear(grid, u, align_corners, border):
    """One point at a time, eight corners at a time: grid (1, C, D, H, W), u (3,) -> (C,)."""
    _, C, D, H, W = grid.shape
    pos = []
    for coord, size in zip(u.tolist(), (W, H, D)):
        if align_corners:
            p = (coord + 1) / 2 * (size - 1)
        else:
            p = ((coord + 1) * size - 1) / 2
        if border:
            p = min(max(p, 0.0), size - 1)
        pos.append(p)
    out = torch.zeros(C, dtype=grid.dtype)
    corner = [math.floor(p) for p in pos]
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                x = corner[0] + dx
                y = corner[1] + dy
                z = corner[2] + dz
                if not (0 <= x < W and 0 <= y < H and 0 <= z < D):
                    continue
                w = 1.0
                for p, c, d in zip(pos, corner, (dx, dy, dz)):
                    w *= (p - c) if d else (1 - p + c)
                out += w * grid[0, :, z, y, x]
    return out


def slow_weights(sdf, beta):
    """Eq. (2)-(3), one ray and one sample at a time."""
    R, S = sdf.shape
    w = torch.zeros_like(sdf)
    for r in range(R):
        trans = 1.0
        for i in range(S):
            sigma = beta / (1 + math.exp(beta * sdf[r, i].item()))
            alpha = 1 - math.exp(-sigma)
            w[r, i] = alpha * trans
            trans *= 1 - alpha + 1e-10
    return w


def rodrigues(xi):
    """The closed form of exp(xi) for se(3), with its own skew matrix (not the code's hat)."""
    rho = xi[:3]
    phi = xi[3:]
    th = phi.norm()
    a, b, c = (phi / th).tolist()
    Kx = torch.tensor([
        [0, -c, b],
        [c, 0, -a],
        [-b, a, 0],
    ], dtype=xi.dtype)
    eye = torch.eye(3, dtype=xi.dtype)
    R = eye + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx
    k1 = (1 - math.cos(th)) / th
    k2 = (th - math.sin(th)) / th
    V = eye + k1 * Kx + k2 * Kx @ Kx
    T = torch.eye(4, dtype=xi.dtype)
    T[:3, :3] = R
    T[:3, 3] = V @ rho
    return T


def yawed(yaw_deg, t):
    """A camera-to-world pose turned by yaw_deg about the camera's y axis (its rotation is not
    symmetric, so R and R^T differ), centred at t."""
    T = torch.eye(4)
    R = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    T[:3, :3] = torch.tensor(R).float()
    T[:3, 3] = torch.tensor(t)
    return T


def is_rotation(R):
    """R (3, 3) orthonormal with determinant 1, to float32's precision."""
    orthonormal = (R.T @ R - torch.eye(3)).abs().max() < 1e-6
    return bool(orthonormal) and abs(torch.det(R) - 1) < 1e-6


def ray_batch(g, n=64, samples=16):
    """n rays from the origin in random directions, sorted samples in [0, 0.9] m."""
    o = torch.zeros(n, 3)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    z = torch.sort(torch.rand(n, samples, generator=g) * 0.9, -1).values
    return o, d, z


# ---- Config ----------------------------------------------------------------------------------
def test_loss_weights_are_the_authors_and_each_phase_uses_its_own(tiny_model, spy):
    """Config's weights pinned to their sources (the authors' tracker and mapper on Replica), and
    tracking passes track_weights to the loss while mapping passes map_weights."""
    assert dfslam.Config().track_weights == dfslam.Losses(
        colour=5.0, depth=0.1, free_space=10.0, sdf_centre=5000.0, sdf_tail=50.0)
    assert dfslam.Config().map_weights == dfslam.Losses(
        colour=5.0, depth=0.1, free_space=5.0, sdf_centre=2000.0, sdf_tail=10.0)

    scene, cfg, model = tiny_model
    cfg = dataclasses.replace(
        cfg,
        track_iters=1,
        map_iters=1,
        track_weights=dfslam.Losses(1, 2, 3, 4, 5),
        map_weights=dfslam.Losses(6, 7, 8, 9, 10),
    )
    calls = spy("frame_loss")
    colour, depth, T = tiny_frame(scene, 2)
    g = torch.Generator().manual_seed(0)
    dfslam.track(model, cfg, scene.K, colour, depth, T, g)
    kf = dfslam.make_keyframe(colour, depth, T, 6553.5)
    dfslam.map_window(model, cfg, scene.K, [kf], g, iters=1, n_fixed=1)
    assert [c["weights"] for c in calls] == [cfg.track_weights, cfg.map_weights]


# Config's defaults and where each comes from: the paper (DF-SLAM.tex, Sec. 4 "Experimental
# Details"), or the authors' released code (their replica.yaml and DF_SLAM.yaml) where it is silent.
DEFAULTS = [
    ("basis_dims", (4, 4, 4, 2, 2, 2), "paper"),  # "[4, 4, 4, 2, 2, 2]"
    ("coeff_reso", 32, "paper"),  # "a resolution of 32"
    ("geo_hidden", 0, "authors"),  # num_layers 1: linear 18 -> 1, their hidden_dim 64 unused
    ("color_hidden", 128, "paper"),  # "a two-layer MLP with 128 channels"
    ("tr", 0.06, "paper"),  # "truncation distance tr to 6 cm"
    ("beta", 10.0, "paper"),  # "beta to 10"
    ("track_pixels", 2000, "paper"),  # "R_t = 2000 pixels for tracking"
    ("map_pixels", 4000, "paper"),  # "R_m = 4000 pixels"
    ("map_every", 4, "paper"),  # "from every 4th frame"
    ("track_iters", 8, "paper"),  # Replica: "8 iterations for tracking"
    ("map_iters", 15, "paper"),  # Replica: "15 iterations for mapping"
    ("param_budget", 5_313_942, "authors"),
    ("scene_reso_g", 384, "authors"),
    ("scene_reso_a", 768, "authors"),
    ("coeff_init_g", 0.05, "authors"),
    ("coeff_init_a", 1.0, "authors"),
    ("n_strat", 32, "authors"),
    ("n_surf", 8, "authors"),
    ("strat_far", 1.2, "authors"),
    ("surf_halfwidth", 1.5, "authors"),
    ("detach_color_weights", True, "authors"),
    ("track_weights", (5.0, 0.1, 10.0, 5000.0, 50.0), "authors"),
    ("map_weights", (5.0, 0.1, 5.0, 2000.0, 10.0), "authors"),
    ("centre_band", 0.4, "authors"),
    ("track_edge", 75, "authors"),
    ("track_lr_trans", 0.002, "authors"),
    ("track_betas", (0.5, 0.999), "authors"),
    ("track_outlier", 10.0, "authors"),
    ("map_iters_first", 1000, "authors"),
    ("map_window", 20, "authors"),  # their mapping_window_size; the paper names |W| only
    ("map_lr_grid", 0.02, "authors"),
    ("map_lr_mlp", 0.001, "authors"),
    ("map_lr_trans", 0.001, "authors"),
    ("map_betas", (0.9, 0.99), "authors"),
    ("joint_after", 4, "authors"),  # poses refined from the 6th keyframe on
    ("covis_pixels", 50, "authors"),
    ("covis_margin", 20, "authors"),
    ("lookup_split", 8, "ours"),  # the same values, faster on a CPU
]


def check_default(cls, name, value, source):
    """A settings class's default against its source, and the field's comment names that
    source."""
    assert getattr(cls(), name) == value
    notes, _ = dfslam.field_notes(cls)
    assert source in notes[name], notes[name]


@pytest.mark.parametrize("name,value,source", DEFAULTS, ids=[row[0] for row in DEFAULTS])
def test_config_defaults_are_the_numbers_the_paper_and_the_authors_give(name, value, source):
    check_default(dfslam.Config, name, value, source)


def test_the_rotation_rates_are_the_authors_quaternion_rates_in_radians():
    """The authors' lr_R 0.001 moves a unit quaternion; a rotation by phi changes its
    components by about phi / 2, so the same step in phi is 0.002 rad."""
    cfg = dfslam.Config()
    assert cfg.track_lr_rot == 2 * 0.001
    assert cfg.map_lr_rot == 2 * 0.001


# ---- Preliminaries: poses and rays -----------------------------------------------------------
def test_se3_exp_matches_closed_form_and_passes_gradcheck():
    xi = torch.tensor([0.1, -0.2, 0.3, 0.4, -0.1, 0.25], dtype=torch.float64)
    xi.requires_grad_()
    torch.testing.assert_close(lm_tracker.se3_exp(xi), rodrigues(xi.detach()))
    assert torch.autograd.gradcheck(lm_tracker.se3_exp, (xi,))

    T0 = rodrigues(torch.tensor([1.0, 2, 3, 0.3, 0.2, 0.1], dtype=torch.float64))

    def moved(x):
        return T0 @ lm_tracker.se3_exp(x)
    assert torch.autograd.gradcheck(moved, (xi,))


@pytest.mark.parametrize("theta", [1.0, 2.0, 3.0])
def test_se3_exp_is_the_matrix_exponential_well_above_its_series_threshold(theta):
    """Far above 0.5 rad, where the closed forms take over from the series: exp of
    the 4 x 4 hat matrix, by torch.linalg.matrix_exp in float64, for random axes and
    translations (a series kept past its threshold is off by ~1e-3 at 3 rad)."""
    g = torch.Generator().manual_seed(int(10 * theta))
    axes = torch.nn.functional.normalize(torch.randn(5, 3, generator=g, dtype=torch.float64),
                                         dim=-1)
    rho = torch.randn(5, 3, generator=g, dtype=torch.float64)
    xi = torch.cat([rho, theta * axes], -1)  # (5, 6)
    twist = torch.zeros(5, 4, 4, dtype=torch.float64)
    for k in range(5):  # the hat matrix written out, not the code's hat
        x, y, z, a, b, c = xi[k].tolist()
        twist[k] = torch.tensor([[0, -c, b, x],
                                 [c, 0, -a, y],
                                 [-b, a, 0, z],
                                 [0, 0, 0, 0]], dtype=torch.float64)
    torch.testing.assert_close(lm_tracker.se3_exp(xi), torch.linalg.matrix_exp(twist),
                               atol=1e-12, rtol=0)


def pose_step(T, rng):
    """One frame's pose update as the loop makes it: T exp(xi) for a small random xi, in float32."""
    xi = torch.tensor(rng.normal(size=6) * 0.01, dtype=torch.float32)  # ~1 cm, ~0.6 degrees
    return T @ lm_tracker.se3_exp(xi)


def rotation_error_after_a_chain(tracked, project):
    """|R^T R - I| after 3000 float32 frames chained as the loop chains them: Eq. (12), then
    (if tracked) an increment; re-projected onto SO(3) if project."""
    rng = np.random.default_rng(0)
    poses = [torch.eye(4), pose_step(torch.eye(4), rng)]
    for _ in range(3000):
        if project:
            T = dfslam.const_velocity(poses[-1], poses[-2])
        else:
            T = poses[-1] @ torch.linalg.inv(poses[-2]) @ poses[-1]
        if tracked:
            T = pose_step(T, rng)
        if tracked and project:
            T = dfslam.orthonormalize(T)  # as track returns it
        poses.append(T)
    R = poses[-1][:3, :3].double()
    gap = R.T @ R - torch.eye(3, dtype=torch.float64)
    return gap.abs().max().item()


def test_a_3000_frame_chain_of_pose_updates_stays_orthonormal():
    """Tracked frames, and frames without depth (Eq. (12) alone). Without re-projection the
    rotation's error compounds: the same chains drift far past 1e-6."""
    for tracked in (True, False):
        assert rotation_error_after_a_chain(tracked, project=True) < 1e-6
        assert rotation_error_after_a_chain(tracked, project=False) > 1e-4


def test_pixel_rays_put_samples_at_sensor_depth():
    K = (60.0, 55.0, 31.5, 23.5)
    xi = torch.tensor([0.3, -0.2, 1.0, 0.2, 0.4, -0.3], dtype=torch.float64)
    c2w = rodrigues(xi).float()
    uv = torch.tensor([[0, 0], [63, 47], [20, 30]])
    D = torch.tensor([1.0, 2.0, 0.5])
    rays_o, rays_d = dfslam.pixel_rays(uv.float(), K, c2w.expand(3, 4, 4))
    pts = rays_o + D[:, None] * rays_d
    homogeneous = torch.cat([pts, torch.ones(3, 1)], 1)
    cam = (torch.linalg.inv(c2w) @ homogeneous.T).T[:, :3]
    torch.testing.assert_close(cam[:, 2], D)  # z_val is depth along the optical axis
    u = K[0] * cam[:, 0] / cam[:, 2] + K[2]
    v = K[1] * cam[:, 1] / cam[:, 2] + K[3]
    torch.testing.assert_close(u, uv[:, 0].float())
    torch.testing.assert_close(v, uv[:, 1].float())


def test_pixel_draws_are_uniform_over_valid_pixels_off_the_border():
    g = torch.Generator().manual_seed(3)
    valid = torch.zeros(2, 30, 40, dtype=torch.bool)
    valid[0, 5:9, 10:20] = True  # 40 valid pixels
    valid[1] = torch.rand(30, 40, generator=g) < 0.5
    frac = valid.float().mean((1, 2)).min().item()
    uv = dfslam.sample_pixels(valid, 4000, frac, g, edge=3)
    assert uv.shape == (2, 4000, 2)
    for b in range(2):
        u, v = uv[b].unbind(-1)
        assert valid[b, v, u].all()  # only valid pixels
        assert (u >= 3).all()
        assert (u < 37).all()
        assert (v >= 3).all()
        assert (v < 27).all()
    flat = uv[0, :, 1] * 40 + uv[0, :, 0]
    counts = torch.bincount(flat, minlength=1200)[valid[0].flatten()]
    assert counts.min() > 50
    assert counts.max() < 160  # 100 each expected: uniform


def test_sample_z_covers_the_ray_and_the_surface():
    g = torch.Generator().manual_seed(7)
    D = torch.tensor([0.8, 2.0, 3.5])
    z = dfslam.sample_z(
        D,
        n_strat=32,
        n_surf=8,
        far=1.2,
        halfwidth=1.5,
        tr=0.06,
        gen=g,
    )
    assert z.shape == (3, 40)
    assert (z.diff(dim=-1) >= 0).all()
    assert (z >= 0).all()
    assert (z <= 1.2 * D[:, None]).all()
    near = ((z - D[:, None]).abs() <= 1.5 * 0.06).sum(-1)
    assert (near >= 8).all()

def test_surface_samples_span_exactly_d_plus_minus_halfwidth_tr_and_jitter_keeps_the_order():
    """z_nodes: n_strat evenly over [0, far D], then n_surf evenly over D +- halfwidth tr; each
    sample of sample_z stays between its node's neighbours' midpoints, so the order holds."""
    D = torch.tensor([0.8, 2.0, 3.5])
    args = dict(n_strat=5, n_surf=4, far=1.2, halfwidth=1.5, tr=0.06)
    nodes = dfslam.z_nodes(D, **args)
    strat = 1.2 * D[:, None] * torch.tensor([0, 0.25, 0.5, 0.75, 1])
    surf = D[:, None] + 0.09 * torch.tensor([-1, -1 / 3, 1 / 3, 1])
    torch.testing.assert_close(nodes, torch.cat([strat, surf], -1))
    z = dfslam.sample_z(D, **args, gen=torch.Generator().manual_seed(0))
    s = nodes.sort(-1).values
    mids = (s[:, 1:] + s[:, :-1]) / 2
    assert (z[:, 1:] >= mids - 1e-6).all()
    assert (z[:, :-1] <= mids + 1e-6).all()


@pytest.mark.parametrize("far", [1.2, 2.0])
def test_stratified_samples_reach_strat_far_times_the_depth(far):
    """The last stratified sample is jittered in [its midpoint, far D]: over many rays the
    samples fill the ray up to far D, no further."""
    g = torch.Generator().manual_seed(0)
    D = torch.full((2000,), 2.0)
    z = dfslam.sample_z(
        D,
        n_strat=16,
        n_surf=4,
        far=far,
        halfwidth=1.5,
        tr=0.06,
        gen=g,
    )
    reach = z[:, -1] / D
    assert reach.max() <= far + 1e-6
    assert reach.max() > far - 0.005


def test_jitter_draws_each_sample_on_its_own_within_its_interval():
    """Each sample's place in its interval (between its neighbours' midpoints, the ends' half
    intervals) is its own draw: the fractions differ along a ray, are uncorrelated from one
    sample to the next over 4000 rays and uniform; not one shift for the whole ray."""
    z = torch.tensor([0.0, 0.3, 0.5, 1.0, 1.1, 2.0]).expand(4000, 6)  # uneven on purpose
    mids = (z[:, 1:] + z[:, :-1]) / 2
    lo = torch.cat([z[:, :1], mids], -1)
    hi = torch.cat([mids, z[:, -1:]], -1)
    jittered = dfslam.jitter(z, torch.Generator().manual_seed(0))
    assert (jittered >= lo).all() and (jittered <= hi).all()

    frac = (jittered - lo) / (hi - lo)  # (4000, 6), each in [0, 1]
    assert (frac.std(-1) > 1e-3).all()  # every ray's own, not one shift
    pairs = torch.stack([frac[:, :-1].flatten(), frac[:, 1:].flatten()])
    neighbours = torch.corrcoef(pairs)
    assert abs(neighbours[0, 1]) < 0.05
    assert abs(frac.mean() - 0.5) < 0.01
    assert abs(frac.var() - 1 / 12) < 0.005  # uniform's variance


# ---- Sec. 3.1: dictionary factor grids -------------------------------------------------------
@pytest.mark.parametrize("align_corners", [True, False])
def test_lookup_matches_the_hand_written_eight_corner_one(align_corners):
    g = torch.Generator().manual_seed(1)
    grid = torch.randn(1, 3, 4, 5, 6, generator=g, dtype=torch.float64)
    u = torch.rand(40, 3, generator=g, dtype=torch.float64) * 2.4 - 1.2  # some outside
    corners = [[-1.0, -1, -1], [1, 1, 1], [1, -1, 1]]
    u[:3] = torch.tensor(corners, dtype=torch.float64)
    if align_corners:  # how the basis is looked up: periodic coordinates, inside the grid
        u = u.clamp(-1, 1)
    slow = torch.stack([slow_trilinear(grid, p, align_corners, border=True) for p in u])
    torch.testing.assert_close(dfslam.trilinear(grid, (u + 1) / 2, align_corners), slow)


def test_trilinear_at_grid_nodes_returns_node_values():
    grid = torch.arange(2 * 3 * 4 * 5, dtype=torch.float32).view(1, 2, 3, 4, 5)
    u = torch.tensor([[1.0, 1 / 3, 1.0]])  # node (x=4, y=1, z=2) of a 5 x 4 x 3 grid
    torch.testing.assert_close(dfslam.trilinear(grid, u, True)[0], grid[0, :, 2, 1, 4])


def test_periodic_coords_tile_the_scene():
    origin = torch.zeros(3)
    period = torch.tensor(0.7)
    x = torch.rand(100, 3) * 3
    u = dfslam.periodic_coords(x, origin, period)
    shifted = dfslam.periodic_coords(x + period, origin, period)
    torch.testing.assert_close(u, shifted, atol=1e-5, rtol=0)
    assert u.min() >= 0
    assert u.max() < 1
    # a point a quarter period in sits a quarter of the way across its tile
    quarter = dfslam.periodic_coords(torch.full((1, 3), 0.175), origin, period)
    torch.testing.assert_close(quarter, torch.full((1, 3), 0.25))


def test_the_basis_features_jump_at_a_tile_border_and_are_smooth_within_a_tile():
    """The tiling's seams: at a border of the finest geometry level (along z, where the cosine
    atoms vary) b(x) jumps, already at initialisation, by far more than between two points as
    close together inside a tile."""
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config(scene.config)
    torch.manual_seed(0)  # the decoder's initial weights
    model = dfslam.SceneModel(cfg, scene.bound)
    lo = model.geo.bound[:, 0]
    period = model.geo.periods[-1].item()
    finest = slice(sum(cfg.basis_dims[:-1]), None)  # the finest level's channels
    eps = 1e-4
    border = lo[2].item() + period  # the first border along z
    z = torch.tensor([border - 2 * eps, border - eps, border + eps])
    x0 = torch.full((3,), 0.1)
    y0 = torch.full((3,), 0.2)
    x = torch.stack([x0, y0, z], -1)  # (3, 3)
    with torch.no_grad():
        b = model.geo.basis_features(x)[:, finest]
        f = model.geo(x)
        s = model.sdf(x)
    within = (b[1] - b[0]).abs().max()
    across = (b[2] - b[1]).abs().max()
    assert across > 1e-3
    assert across > 100 * within
    # and so do the feature f = b c and the TSDF s decoded from it
    jump = (f[2] - f[1]).abs().max()
    assert jump > 100 * (f[1] - f[0]).abs().max()
    jump = (s[2] - s[1]).abs()
    assert jump > 10 * (s[1] - s[0]).abs()


def test_eq_2s_opacity_at_s_in_units_of_tr_and_why_not_in_metres():
    """The numbers the decoders' cell gives: opacity 0.065 / 0.38 / 0.70 / 0.99 at s = 0.5 /
    0.3 / 0.2 / 0 (s in units of tr); with s in metres, sigma(-10 s) stays within 0.35-0.65
    over |s| < tr = 6 cm and the opacity above 0.97."""
    alpha = dfslam.opacity(torch.tensor([0.5, 0.3, 0.2, 0.0]), 10.0)
    torch.testing.assert_close(alpha, torch.tensor([0.065, 0.38, 0.70, 0.99]), atol=0.01, rtol=0)
    s = torch.linspace(-0.06, 0.06, 121)  # metres
    sig = torch.sigmoid(-10 * s)
    assert 0.35 <= sig.min() and sig.max() <= 0.65
    assert dfslam.opacity(s, 10.0).min() > 0.97


def test_dct_atoms_beyond_the_first_are_mean_free_unit_and_distinct():
    atoms = dfslam.dct_atoms(7, 10)[0]  # (7, 10, 10, 10); 10 nodes: cos(n pi / 2) is not mean-free
    assert atoms.shape == (7, 10, 10, 10)
    flat = atoms.flatten(1)
    torch.testing.assert_close(flat.norm(dim=1), torch.ones(7))
    assert (flat[0] > 0).all()
    assert torch.allclose(flat[0], flat[0, :1].expand(1000))  # constant
    torch.testing.assert_close(flat[1:].mean(1), torch.zeros(6), atol=1e-7, rtol=0)
    gram = flat @ flat.T
    assert (gram - torch.eye(7)).abs().max() < 1e-5  # orthonormal: distinct directions


def slow_cosine_atom(k, reso):
    """3-D atom k = a 4 + b 2 + c of the 8 at p = 2 cosines an axis, frequencies a, b, c along
    (D, H, W), node by node: the 1-D atoms are the constant and cos(n pi / 2), its mean
    removed; unit L2 norm."""
    wave = [math.cos(n * math.pi / 2) for n in range(reso)]
    mean = sum(wave) / reso
    atoms_1d = [[1.0] * reso, [w - mean for w in wave]]
    along_d = atoms_1d[k // 4]
    along_h = atoms_1d[k // 2 % 2]
    along_w = atoms_1d[k % 2]
    atom = torch.zeros(reso, reso, reso, dtype=torch.float64)
    for i in range(reso):
        for j in range(reso):
            for m in range(reso):
                atom[i, j, m] = along_d[i] * along_h[j] * along_w[m]
    return atom / math.sqrt((atom ** 2).sum())


@pytest.mark.parametrize("channels,picks", [(4, [0, 2, 4, 6]), (2, [0, 4])])
@pytest.mark.parametrize("reso", [8, 10])
def test_4_or_2_channel_atoms_are_cosine_atoms_0_2_4_6_or_0_4_none_varying_along_w(
        channels, picks, reso):
    atoms = dfslam.dct_atoms(channels, reso)[0]  # (C, D, H, W)
    assert atoms.shape == (channels, reso, reso, reso)
    for atom, k in zip(atoms, picks):
        torch.testing.assert_close(atom.double(), slow_cosine_atom(k, reso), atol=1e-6, rtol=0)
    assert (atoms == atoms[..., :1]).all()  # constant along W, grid_sample's x


def test_feature_is_basis_times_coefficient_and_sdf_is_eq1():
    bound = [[-1, 1], [-1, 1.5], [0, 2]]
    model = dfslam.SceneModel(small_cfg(), bound).double()
    g = torch.Generator().manual_seed(2)
    for p in model.parameters():
        p.data = torch.randn(p.shape, generator=g, dtype=torch.float64)
    field = model.geo
    x = torch.rand(40, 3, generator=g, dtype=torch.float64) * 2.2
    x = x + torch.tensor([-1.1, -1.1, -0.1])
    x[:2] = torch.tensor([[-1.2, 1.6, 2.1], [1.05, -1.02, -0.05]])  # outside: border padding
    lo = field.bound[:, 0]
    hi = field.bound[:, 1]
    for k, p in enumerate(x):
        levels = []
        for B, P in zip(field.basis, field.periods):
            tile = ((p - lo) % P / (P / 2) - 1).clamp(-1, 1)
            levels.append(slow_trilinear(B, tile, True, False))
        b = torch.cat(levels)
        c = slow_trilinear(field.coeff, 2 * (p - lo) / (hi - lo) - 1, False, True)
        torch.testing.assert_close(field(x)[k], b * c)  # Hadamard product, 18 channels
    torch.testing.assert_close(model.sdf(x), model.geo_decoder(field(x))[:, 0])  # Eq. (1)
    assert field(x).shape == (40, 18)


def test_tiling_periods_follow_the_largest_extent():
    """Level l repeats every M / (q_l scene_reso) with M the largest extent (here y), so the
    finest level has M / scene_reso metres a cell, for geometry and appearance alike."""
    cfg = small_cfg(scene_reso_g=64, scene_reso_a=128)
    bounds = [
        [[0, 1], [0, 3], [0, 2]],
        [[0, 2], [-3, 3], [0, 0.5]],
    ]
    for bound in bounds:
        model = dfslam.SceneModel(cfg, bound)
        M = max(hi - lo for lo, hi in bound)
        resos = [B.shape[-1] for B in model.geo.basis]
        freqs = torch.tensor(cfg.freq_bands)
        q = freqs / max(resos) / max(cfg.freq_bands)
        torch.testing.assert_close(model.geo.periods, M / (q * 64))
        torch.testing.assert_close(model.app.periods, M / (q * 128))
        finest_cell = model.geo.periods[-1] / max(resos)
        assert math.isclose(finest_cell.item(), M / 64, rel_tol=1e-6)


def test_parameter_count_matches_table5_and_does_not_grow_with_the_scene():
    """The paper's Fig. 7 claim: model size does not grow with the map. Table 5's "10.15 MB" is
    the parameter count / 2^20 at ESLAM's room0 bound; the authors' code has 10,627,846 at their
    room0 bound; cubes of 5 to 40 m (the README's table) all hold the same count."""
    cfg = dfslam.Config()  # the authors' linear geometry decoder

    def count(bound):
        return n_params(dfslam.SceneModel(cfg, bound))
    room0 = np.array(ROOM0)
    assert count(room0) == 10_627_846
    assert count(room0 * 2) == count(room0) == count(room0 * 4)
    eslam_room0 = [[-1.9, 7.9], [-2.2, 4.5], [-2.5, 2.3]]
    assert count(eslam_room0) == 10_646_962
    assert round(10_646_962 / 2 ** 20, 2) == 10.15
    cubes = [count([[0, m]] * 3) for m in (5, 10, 20, 40)]
    assert cubes == [10_645_242] * 4
    hidden = dfslam.SceneModel(dfslam.Config(geo_hidden=64), [[0, 5]] * 3)  # 1,263 more
    assert n_params(hidden) == 10_645_242 + 1_263


def test_basis_resolutions_rise_linearly_and_fill_the_budget():
    cfg = dfslam.Config()
    cells = dfslam.cells_by_aspect(32 ** 3, [11.8, 8.7, 6.8])
    assert cells == [43, 31, 25]  # the authors' room0 coefficient grid
    n_basis = cfg.param_budget - 18 * int(np.prod(cells))
    resos = dfslam.basis_resolutions(cfg.basis_dims, cfg.basis_resos, n_basis)
    assert resos == [25, 39, 54, 69, 84, 99]
    assert np.allclose(np.diff(resos), np.diff(resos).mean(), atol=1.5)


def test_shared_grids_let_the_colour_loss_reach_the_geometry():
    """The ablation of Table 6: one grid set for both fields, looked up once a sample."""
    g = torch.Generator().manual_seed(8)
    for shared in (False, True):
        model = dfslam.SceneModel(small_cfg(shared_grids=shared), [[-1, 1]] * 3)
        calls = []
        model.geo.register_forward_hook(lambda *args: calls.append(1))
        rgb, _, _ = dfslam.render_rays(model, *ray_batch(g), beta=10.0,
                                       detach_color_weights=True)
        ((rgb - 0.3) ** 2).mean().backward()
        grad = model.geo.coeff.grad
        assert (grad is not None and grad.abs().sum() > 0) == shared
        assert (model.app is model.geo) == shared
        assert len(calls) == 1  # the geometry grids once a sample, shared or not
    separate = n_params(dfslam.SceneModel(small_cfg(), [[-1, 1]] * 3))
    assert n_params(model) < 0.55 * separate  # one grid set instead of two


def test_single_level_basis_keeps_the_parameter_budget():
    """The ablation of Table 7: one basis level of all 18 channels, at the finest resolution."""
    full = dfslam.SceneModel(dfslam.Config(), ROOM0)
    single_cfg = dfslam.Config(basis_dims=(18,), basis_resos=(128,), freq_bands=(8.0,))
    single = dfslam.SceneModel(single_cfg, ROOM0)
    assert len(single.geo.basis) == 1
    assert single.geo.basis[0].shape[1] == 18
    assert abs(n_params(single) - n_params(full)) / n_params(full) < 0.05

    def cell(model):  # the finest level's cell: its period over its cells
        cells = model.geo.basis[-1].shape[-1] - 1
        return (model.geo.periods[-1] / cells).item()
    assert abs(cell(single) / cell(full) - 1) < 0.05


def test_the_colour_decoder_is_linear_gelu_linear_sigmoid_by_hand():
    """MLP_a of Eq. (6): 18 -> 128 with a bias, the exact GELU x Phi(x), 128 -> 3 without a
    bias, a sigmoid; written out from its own weights."""
    cfg = small_cfg()
    model = dfslam.SceneModel(cfg, [[0, 1]] * 3)
    first, _, last, _ = model.color_decoder
    assert (first.in_features, first.out_features, last.out_features) == (18, 128, 3)
    assert last.bias is None
    f = torch.randn(50, 18, generator=torch.Generator().manual_seed(0))
    hidden = f @ first.weight.T + first.bias
    gelu = hidden * 0.5 * (1 + torch.erf(hidden / math.sqrt(2)))  # exact, not tanh's
    expected = torch.sigmoid(gelu @ last.weight.T)
    with torch.no_grad():
        torch.testing.assert_close(model.color_decoder(f), expected, atol=1e-7, rtol=1e-6)


def test_the_geometry_decoder_is_the_authors_bias_free_linear_layer_or_a_hidden_one_of_64():
    """MLP_g of Eq. (1) by default: one linear layer 18 -> 1 without a bias, s = w . f;
    geo_hidden 64 reads the paper's words as a hidden layer: 18 -> 64, GELU, -> 1."""
    model = dfslam.SceneModel(small_cfg(), [[0, 1]] * 3)
    linear = model.geo_decoder
    assert isinstance(linear, torch.nn.Linear)
    assert (linear.in_features, linear.out_features) == (18, 1)
    assert linear.bias is None
    f = torch.randn(50, 18, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        torch.testing.assert_close(model.geo_decoder(f)[:, 0], f @ linear.weight[0])
    hidden = dfslam.SceneModel(small_cfg(geo_hidden=64), [[0, 1]] * 3).geo_decoder
    assert [type(m).__name__ for m in hidden] == ["Linear", "GELU", "Linear"]
    assert hidden[0].out_features == 64


# ---- Sec. 3.1: weights and depth, Eq. (2)-(4) ------------------------------------------------
def test_weights_match_per_sample_loop():
    g = torch.Generator().manual_seed(3)
    sdf = torch.randn(6, 15, generator=g, dtype=torch.float64)
    torch.testing.assert_close(dfslam.sdf_to_weights(sdf, 10.0), slow_weights(sdf, 10.0))


def plane_rays(D, n_samples=64, tr=0.06):
    """Samples z (R, S) around a plane at depth D (R,), and its exact SDF in units of tr."""
    z = torch.linspace(0, 1, n_samples)[None] * (D[:, None] + 3 * tr)
    return z, (D[:, None] - z) / tr


def test_weights_on_a_plane_are_nonnegative_sum_to_one_and_peak_at_the_surface():
    D = torch.tensor([0.5, 1.0, 2.5])
    z, sdf = plane_rays(D)
    w = dfslam.sdf_to_weights(sdf, 10.0)
    assert (w >= 0).all()
    assert (w.sum(-1) <= 1 + 1e-6).all()
    assert (w.sum(-1) > 0.99).all()  # an opaque plane: all the light ends on it
    step = z[:, 1] - z[:, 0]
    peak = z[torch.arange(3), w.argmax(-1)]
    assert ((peak - D).abs() <= 2 * step).all()  # the peak is at the surface's samples


def test_rendered_depth_matches_loop():
    g = torch.Generator().manual_seed(4)
    w = torch.rand(5, 9, generator=g)
    z = torch.rand(5, 9, generator=g).cumsum(-1)
    slow = torch.zeros(5)
    for r in range(5):
        for i in range(9):
            slow[r] += w[r, i] * z[r, i]
    torch.testing.assert_close(dfslam.render_depth(w, z), slow)


def plane_depth(uv, K, n):
    """z-depth of the plane n.x = -1.5 seen from the identity camera at pixels uv (R, 2)."""
    x = (uv[:, 0] - K[2]) / K[0]
    y = (uv[:, 1] - K[3]) / K[1]
    d = torch.stack([x, y, torch.ones(len(uv))], -1)
    return 1.5 / -(d @ n)


def test_fitted_plane_surface_within_1mm():
    """Fit the geometry to a tilted plane with the method's own losses: the SDF's zero crossing
    lands within 1 mm of the plane. Rendered depth, Eq. (4), sits a little in front of it: with
    beta = 10 and these samples, opacity builds up ahead of the zero crossing, and the authors'
    weights let the SDF terms (2000) outvote the depth term (0.1)."""
    torch.manual_seed(0)
    cfg = small_cfg()
    bound = [[-1.5, 1.5], [-1.5, 1.5], [-0.5, 2.5]]
    model = dfslam.SceneModel(cfg, bound, dfslam.cpu_lookup(2))  # a CPU test: the fast lookup
    g = torch.Generator().manual_seed(0)
    K = (50.0, 50.0, 31.5, 31.5)
    n = torch.tensor([0.3, -0.2, -1.0])
    n = n / n.norm()
    opt = torch.optim.Adam(model.parameters(), lr=0.02, betas=cfg.map_betas)
    for _ in range(150):
        uv = torch.randint(0, 64, (300, 2), generator=g)
        c2w = torch.eye(4).expand(300, 4, 4)
        rgb_m = torch.full((300, 3), 0.5)
        depth_m = plane_depth(uv.float(), K, n)
        loss, _ = dfslam.frame_loss(model, cfg, K, uv, c2w, rgb_m, depth_m, g,
                                    weights=cfg.map_weights, outlier=float("inf"))
        opt.zero_grad()
        loss.backward()
        opt.step()

    uv = torch.randint(8, 56, (500, 2), generator=g)
    D = plane_depth(uv.float(), K, n)
    with torch.no_grad():
        o, d = dfslam.pixel_rays(uv.float(), K, torch.eye(4).expand(500, 4, 4))
        zz = D[:, None] + torch.linspace(-0.06, 0.06, 1201)[None]  # 0.1 mm steps
        points = o[:, None] + zz[..., None] * d[:, None]
        s = model.sdf(points.reshape(-1, 3)).view(zz.shape)
        first_inside = (s > 0).sum(-1).clamp(max=1200)
        crossing = zz[torch.arange(500), first_inside]
        z = dfslam.sample_z(
            D,
            n_strat=12,
            n_surf=8,
            far=1.2,
            halfwidth=1.5,
            tr=cfg.tr,
            gen=g,
        )
        _, depth, _ = dfslam.render_rays(model, o, d, z, beta=cfg.beta,
                                         detach_color_weights=True)
    assert (crossing - D).abs().median() < 1e-3
    bias = (depth - D).median()
    assert -cfg.tr / 4 < bias < 0


# ---- Sec. 3.2: feature integration rendering -------------------------------------------------
def test_feature_integration_matches_loop_and_commutes_with_a_linear_decoder():
    g = torch.Generator().manual_seed(5)
    w = torch.rand(4, 7, generator=g)
    f = torch.randn(4, 7, 18, generator=g)
    slow = torch.zeros(4, 18)
    for r in range(4):
        for i in range(7):
            slow[r] += w[r, i] * f[r, i]
    torch.testing.assert_close(dfslam.integrate_features(w, f), slow)  # Eq. (5)
    A = torch.nn.Linear(18, 3, bias=False)
    decoded_ray = A(dfslam.integrate_features(w, f))  # decode the ray feature
    integrated_colour = dfslam.integrate_features(w, A(f))  # integrate decoded colours
    torch.testing.assert_close(decoded_ray, integrated_colour)


def spread_model(g):
    """A model whose SDF is 0.3 everywhere (weights spread along each ray), random appearance."""
    torch.manual_seed(9)  # the decoders' default initialisation
    model = dfslam.SceneModel(small_cfg(), [[-1, 1]] * 3)
    for p in model.parameters():
        p.data = torch.randn(p.shape, generator=g)
    model.geo_decoder = torch.nn.Linear(18, 1)
    torch.nn.init.zeros_(model.geo_decoder.weight)
    torch.nn.init.constant_(model.geo_decoder.bias, 0.3)
    return model


def test_feature_integration_and_volume_rendering_each_follow_their_formula():
    """Eq. (6) and the ablation of Table 8, each against its formula written out: feature
    integration decodes the integrated feature, volume rendering integrates decoded colours.
    The two agree for a linear colour decoder only."""
    g = torch.Generator().manual_seed(9)
    model = spread_model(g)
    rays_o, rays_d, z = ray_batch(g)
    x = (rays_o[:, None] + z[..., None] * rays_d[:, None]).reshape(-1, 3)
    w = dfslam.sdf_to_weights(model.sdf(x).view(z.shape), 10.0)  # (R, S)
    f_a = model.app(x).view(*z.shape, -1)
    decode = model.color_decoder
    integrated = []
    composited = []
    for r in range(len(z)):
        feature = sum(w[r, i] * f_a[r, i] for i in range(z.shape[1]))
        integrated.append(decode(feature[None])[0])
        colours = [w[r, i] * decode(f_a[r, i][None])[0] for i in range(z.shape[1])]
        composited.append(sum(colours))

    def render(volume):
        return dfslam.render_rays(model, rays_o, rays_d, z, beta=10.0,
                                  detach_color_weights=True, volume_rendering=volume)[0]
    torch.testing.assert_close(render(False), torch.stack(integrated), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(render(True), torch.stack(composited), atol=1e-5, rtol=1e-4)
    assert (render(True) - render(False)).abs().max() > 1e-3  # GELU and sigmoid: they differ
    model.color_decoder = torch.nn.Linear(18, 3, bias=False)
    torch.testing.assert_close(render(True), render(False))


# ---- Sec. 3.3: losses ------------------------------------------------------------------------
def test_sample_masks_partition_the_samples():
    tr = 0.06
    D = torch.tensor([1.0])
    z = [0.5, 0.93, 0.95, 0.97, 0.99, 1.0, 1.02, 1.03, 1.05, 1.07, 2.0]
    z = torch.tensor([z])
    front, centre, tail = dfslam.sample_masks(z, D, tr=tr, centre_band=0.4)
    back = z > D + tr
    assert front[0].nonzero().flatten().tolist() == [0, 1]
    assert centre[0].nonzero().flatten().tolist() == [4, 5, 6]
    assert tail[0].nonzero().flatten().tolist() == [2, 3, 7, 8]
    total = front.int() + centre.int() + tail.int() + back.int()
    assert (total == 1).all()  # every sample in exactly one band
    # on the edges (exact in binary): |z - D| = band tr is tail (strict, as the authors), = tr too
    edge = torch.tensor([[1 - 0.03125, 1 + 0.03125, 1 - 0.0625, 1 + 0.0625]])
    front, centre, tail = dfslam.sample_masks(edge, D, tr=0.0625, centre_band=0.5)
    assert tail.all()
    assert not centre.any()
    assert not front.any()


def slow_sdf_terms(z, D, sdf, valid, tr, w=None):
    """Eq. (9)-(10) one ray and one sample at a time: the mean of each ray's samples in a band,
    then the mean over the rays that have any; Eq. (10)'s ray means scaled by w (a ray's)."""
    per_ray = {"fs": [], "centre": [], "tail": []}
    for r in range(len(z)):
        if not valid[r]:
            continue
        bands = {"fs": [], "centre": [], "tail": []}
        for i in range(z.shape[1]):
            gap = z[r, i].item() - D[r].item()
            e = (sdf[r, i].item() * tr + gap) ** 2
            if gap < -tr:
                bands["fs"].append((sdf[r, i].item() - 1) ** 2)
            elif abs(gap) < 0.4 * tr:
                bands["centre"].append(e)
            elif abs(gap) <= tr:
                bands["tail"].append(e)
        for key, values in bands.items():
            if values:
                scale = 1.0 if key == "fs" or w is None else w[r]
                per_ray[key].append(scale * sum(values) / len(values))
    return [sum(v) / len(v) if v else 0.0 for v in per_ray.values()]


def test_loss_terms_match_per_ray_loops():
    g = torch.Generator().manual_seed(6)
    R, S, tr = 5, 30, 0.06
    D = 0.5 + torch.rand(R, generator=g)
    z = torch.sort(torch.rand(R, S, generator=g) * 1.2 * D[:, None], -1).values
    sdf = torch.randn(R, S, generator=g)
    rgb = torch.rand(R, 3, generator=g)
    C = torch.rand(R, 3, generator=g)
    depth = D + 0.01 * torch.randn(R, generator=g)
    valid = torch.tensor([True, True, False, True, True])
    seen = torch.tensor([True, True, True, False, True])  # the colour term's rays
    terms = dfslam.loss_terms(rgb, depth, sdf, z, C, D, seen, valid, tr=tr, centre_band=0.4)
    expect = [
        ((C - rgb)[seen] ** 2).mean().item(),
        ((D - depth)[valid] ** 2).mean().item(),
        *slow_sdf_terms(z, D, sdf, valid, tr),
    ]
    assert np.allclose([t.item() for t in terms], expect, rtol=1e-5, atol=1e-9)
    weights = dfslam.Losses(colour=5.0, depth=0.1, free_space=5.0, sdf_centre=2000.0,
                            sdf_tail=10.0)
    total = sum(w * e for w, e in zip(weights, expect))
    assert math.isclose(dfslam.total_loss(terms, weights).item(), total, rel_tol=1e-5)  # (11)
    assert terms._fields == ("colour", "depth", "free_space", "sdf_centre", "sdf_tail")


def terms_of(model, cfg, uv, depth, rgb, rays):
    """The loss terms of frame_loss on the rays `rays` of these pixels (identity camera)."""
    c2w = torch.eye(4).expand(len(rays), 4, 4)
    gen = torch.Generator().manual_seed(1)
    _, terms = dfslam.frame_loss(model, cfg, K_SMALL, uv[rays], c2w, rgb[rays], depth[rays],
                                 gen, weights=cfg.map_weights, outlier=float("inf"))
    return terms


@pytest.mark.parametrize("why", ["no depth", "surface outside the bound"])
def test_a_ray_without_depth_or_outside_the_bound_is_skipped_by_every_term(why):
    """A ray drawn without depth (a sampling shortfall: fewer valid pixels than the draw
    assumed), or whose measured surface lies outside the map's bound (the clamped border cells
    would learn it), trains nothing: every term is as if it had not been drawn."""
    torch.manual_seed(0)
    cfg = small_cfg()
    model = dfslam.SceneModel(cfg, [[-1, 1], [-1, 1], [0, 2]])
    g = torch.Generator().manual_seed(0)
    if why == "no depth":  # a frame with one valid pixel, drawn as if half were valid
        valid = torch.zeros(1, 48, 64, dtype=torch.bool)
        valid[0, 23, 31] = True
        uv = dfslam.sample_pixels(valid, 3, 0.5, g)[0]
        assert not valid[0, uv[:, 1], uv[:, 0]].all()  # a shortfall: invalid pixels come back
        uv = torch.tensor([[31, 23], [32, 24], [10, 10]])
        depth = torch.tensor([1.0, 1.5, 0.0])
    else:  # the corner pixel's point at 1.9 m lies outside the bound
        uv = torch.tensor([[31, 23], [20, 40], [0, 0]])
        depth = torch.tensor([1.0, 1.5, 1.9])
    rgb = torch.rand(3, 3, generator=g)
    inside = terms_of(model, cfg, uv, depth, rgb, [0, 1])
    everything = terms_of(model, cfg, uv, depth, rgb, [0, 1, 2])
    for name in dfslam.Losses._fields:
        torch.testing.assert_close(getattr(everything, name), getattr(inside, name))
    assert inside.free_space > 0
    assert inside.sdf_centre > 0


def fake_render(error):
    """render_pixels standing in for the model: depth off by error (R,), colour 0, sdf 0."""
    def render(model, cfg, rays_o, rays_d, depth_m, gen, holes=False):
        R = len(depth_m)
        z_vals = depth_m[:, None] + torch.linspace(-0.1, 0.1, 4)
        return torch.zeros(R, 3), depth_m - error[:R], torch.zeros(R, 4), z_vals
    return render


def test_tracking_skips_rays_whose_depth_error_is_an_outlier(spy):
    """The outlier mask: a ray whose depth error exceeds `outlier` x the median drops out of the
    depth term (and the SDF terms); the colour term keeps it. Rendering is replaced by one whose
    depth errors are set: 1 cm on every ray, 1 m on ray 0."""
    n = 40
    cfg = small_cfg()
    error = torch.full((n,), 0.01)
    error[0] = 1.0
    spy("render_pixels", fake_render(error))
    model = dfslam.SceneModel(cfg, [[-3, 3], [-3, 3], [-1, 5]])
    uv = torch.full((n, 2), 30)
    depth = torch.full((n,), 2.0)

    def terms(outlier):
        c2w = torch.eye(4).expand(n, 4, 4)
        rgb = torch.full((n, 3), 0.5)
        return dfslam.frame_loss(model, cfg, K_SMALL, uv, c2w, rgb, depth, None,
                                 weights=cfg.track_weights, outlier=outlier)[1]
    masked = terms(10.0)
    kept = terms(float("inf"))
    assert math.isclose(masked.depth.item(), 0.01 ** 2, rel_tol=1e-4)  # ray 0 left out
    assert math.isclose(kept.depth.item(), (39 * 0.01 ** 2 + 1) / 40, rel_tol=1e-4)
    assert math.isclose(masked.colour.item(), 0.25, rel_tol=1e-6)
    assert masked.colour == kept.colour


def test_the_outlier_median_is_over_the_rays_with_depth_inside_the_bound():
    """Four rays with depth inside the bound, errors 1, 1, 1 and 20 cm; four without depth and
    four whose measured point lies outside, rendered 50 cm off. Over the four, the median is
    1 cm and the 20 cm ray is an outlier (> 10 cm); over every drawn ray it would be 50 cm, and
    nothing would be."""
    bound = torch.tensor([[-1.0, 1.0], [-1.0, 1.0], [0.0, 3.0]])
    n = 12
    rays_o = torch.zeros(n, 3)
    rays_d = torch.tensor([[0.0, 0.0, 1.0]]).expand(n, 3)
    depth_m = torch.tensor([2.0] * 4 + [0.0] * 4 + [5.0] * 4)
    depth = depth_m - torch.tensor([0.01, 0.01, 0.01, 0.2] + [-0.5] * 8)  # rendered
    seen, geo = dfslam.rays_seen(bound, rays_o, rays_d, depth_m, depth, 10.0)
    assert geo.tolist() == [True, True, True, False] + [False] * 8
    assert seen.tolist() == [True] * 4 + [False] * 8
    seen_map, geo_map = dfslam.rays_seen(bound, rays_o, rays_d, depth_m, depth, 10.0, holes=True)
    assert seen_map.tolist() == [True] * 8 + [False] * 4  # mapping's colour: the holes too
    assert geo_map.tolist() == geo.tolist()


def test_an_outlier_is_more_than_10_medians_off_on_either_side_of_the_measured_depth(spy):
    """Errors of 1 cm on most rays: a ray rendered 1 m *beyond* its measured depth is an
    outlier as much as one 1 m in front; 9.9 cm off (9.9 medians) stays, 10.1 cm goes."""
    n = 40
    cfg = small_cfg()
    error = torch.full((n,), 0.01)  # measured - rendered
    error[0] = -1.0  # rendered 1 m beyond the measured surface
    error[1] = 0.099
    error[2] = 0.101
    spy("render_pixels", fake_render(error))
    model = dfslam.SceneModel(cfg, [[-3, 3], [-3, 3], [-1, 5]])
    uv = torch.full((n, 2), 30)
    depth = torch.full((n,), 2.0)
    c2w = torch.eye(4).expand(n, 4, 4)
    rgb = torch.full((n, 3), 0.5)
    _, terms = dfslam.frame_loss(model, cfg, K_SMALL, uv, c2w, rgb, depth, None,
                                 weights=cfg.track_weights, outlier=10.0)
    kept = (37 * 0.01 ** 2 + 0.099 ** 2) / 38  # rays 0 and 2 left out
    assert math.isclose(terms.depth.item(), kept, rel_tol=1e-4)


# ---- Sec. 3.3: tracking ----------------------------------------------------------------------
def test_constant_velocity_is_exact_on_uniform_motion():
    A = rodrigues(torch.tensor([0.02, -0.01, 0.015, 0.01, 0.02, -0.015], dtype=torch.float64))
    T0 = rodrigues(torch.tensor([1.0, 0.5, -0.3, 0.2, -0.4, 0.9], dtype=torch.float64))
    world = [T0]
    for _ in range(5):
        world.append(A @ world[-1])  # the same world-frame motion every frame
    for i in range(2, 6):
        guess = dfslam.const_velocity(world[i - 1], world[i - 2])  # Eq. (12)
        torch.testing.assert_close(guess, world[i])
    body = [T0 @ torch.linalg.matrix_power(A, k) for k in range(4)]  # the same, body frame
    torch.testing.assert_close(dfslam.const_velocity(body[2], body[1]), body[3])


def test_tracking_returns_the_lowest_loss_pose_seen_not_the_last(tiny_model, spy):
    """The loss is made lowest at the third of five iterations: track returns that iteration's
    pose (re-projected on SE(3)) and loss, as the authors do."""
    scene, cfg, model = tiny_model
    colour, depth, T = tiny_frame(scene, 3)
    real = dfslam.frame_loss
    factors = iter([1.0, 1.0, 0.01, 1.0, 1.0])
    losses = []

    def scaled(*args, **kwargs):
        loss, terms = real(*args, **kwargs)
        loss = loss * next(factors)
        losses.append(loss.item())
        return loss, terms
    calls = spy("frame_loss", scaled)
    cfg = dataclasses.replace(cfg, track_iters=5)
    g = torch.Generator().manual_seed(0)
    pose, loss, iters = dfslam.track(model, cfg, scene.K, colour, depth, T, g)
    poses = [c["c2w"][0].detach() for c in calls]
    assert iters == 5
    assert loss == pytest.approx(losses[2])
    torch.testing.assert_close(pose, dfslam.orthonormalize(poses[2]))
    assert (pose - dfslam.orthonormalize(poses[-1])).abs().max() > 1e-5  # not the last one


def test_tracking_recovers_a_displaced_pose_and_keeps_it_on_se3(tiny_model):
    """From 1.5 cm and 1.4 degrees off, 40 iterations on the frozen map come back closer; a
    start that is not a rotation (scaled by 1 %) comes back as one."""
    scene, cfg, model = tiny_model
    colour, depth, gt = tiny_frame(scene, 0)
    start = gt @ lm_tracker.se3_exp(torch.tensor([0.01, -0.008, 0.008, 0.015, -0.015, 0.01]))
    cfg = dataclasses.replace(cfg, track_iters=40)
    g = torch.Generator().manual_seed(0)
    T, _, _ = dfslam.track(model, cfg, scene.K, colour, depth, start, g)
    after = (T - gt)[:3, 3].norm()
    before = (start - gt)[:3, 3].norm()
    assert after < 0.5 * before

    bent = gt.clone()
    bent[:3, :3] *= 1.01
    two = dataclasses.replace(cfg, track_iters=2)
    T, _, _ = dfslam.track(model, two, scene.K, colour, depth, bent, g)
    assert is_rotation(T[:3, :3])


def assert_clear_of_the_border(calls, scene, edge):
    """Every pixel the calls (each with its uv (R, 2)) drew lies edge pixels clear of the
    border."""
    u, v = torch.cat([c["uv"] for c in calls]).unbind(-1)
    assert u.min() >= edge
    assert u.max() < scene.W - edge
    assert v.min() >= edge
    assert v.max() < scene.H - edge


def test_tracking_draws_pixels_clear_of_its_border_and_the_border_scales(tiny_model, spy):
    """The track_edge border (in input pixels, so halved with --downscale 2) is never drawn; a
    frame whose depth lies only in the border keeps its guess, untracked."""
    scene, cfg, model = tiny_model
    colour, depth, T = tiny_frame(scene, 2)
    g = torch.Generator().manual_seed(0)
    calls = spy("frame_loss")
    edge = dataclasses.replace(cfg, track_edge=12, track_iters=3)
    dfslam.track(model, edge, scene.K, colour, depth, T, g)
    assert_clear_of_the_border(calls, scene, 12)

    ring = torch.zeros_like(depth)
    ring[:10] = 1.5  # depth only within 10 px of the border
    ring[-10:] = 1.5
    ring[:, :10] = 1.5
    ring[:, -10:] = 1.5
    calls.clear()
    assert dfslam.track(model, edge, scene.K, colour, ring, T, g) == (T, None, 0)
    assert not calls
    halved = dataclasses.replace(edge, downscale=2)  # 12 input pixels are 6 of these
    pose, loss, _ = dfslam.track(model, halved, scene.K, colour, ring, T, g)
    u, v = torch.cat([c["uv"] for c in calls]).unbind(-1)
    assert isinstance(loss, float)
    assert min(u.min(), v.min()) == 6


def test_quaternions_make_scipys_rotations_and_come_back_with_their_largest_part_positive():
    """quaternion_to_rotation against scipy (real first here, last there), for unnormalised q
    too; rotation_to_quaternion inverts it, up to the sign, which makes the largest component
    positive (pytorch3d 0.7.1's rule, the authors')."""
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(200, 4, generator=gen, dtype=torch.float64)
    q[:50] *= 3.0  # not unit
    R = dfslam.quaternion_to_rotation(q)
    expected = Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix()
    np.testing.assert_allclose(R.numpy(), expected, atol=1e-12)
    back = dfslam.rotation_to_quaternion(R)
    unit = q / q.norm(dim=-1, keepdim=True)
    sign = torch.sign((back * unit).sum(-1, keepdim=True))
    torch.testing.assert_close(back, sign * unit)
    largest = back.abs().argmax(-1)
    assert (back.gather(-1, largest[:, None]) > 0).all()


def quaternion_step(T0, T1, step):
    """Whether T1's rotation is T0's quaternion with each component moved by +-step, then
    normalised (some choice of the 16 signs)."""
    q0 = dfslam.rotation_to_quaternion(T0[:3, :3].double())
    q1 = dfslam.rotation_to_quaternion(T1[:3, :3].double())
    for signs in itertools.product((-1.0, 1.0), repeat=4):
        q = q0 + step * torch.tensor(signs, dtype=torch.float64)
        if torch.allclose(q / q.norm(), q1, atol=2e-6):
            return True
    return False


def second_poses(tiny_model, spy):
    """The poses the second iteration renders at, with pose rates 0.003 / 0.007 (tracking) and
    0.004 / 0.009 (mapping): -> the start T, tracking's pose, and the mapping window's per-ray
    poses (the first frame held, the second free from ray map_pixels // 2 on)."""
    scene, cfg, model = tiny_model
    cfg = dataclasses.replace(
        cfg,
        track_iters=2,
        map_iters=2,
        track_lr_trans=0.003,
        track_lr_rot=0.007,
        map_lr_trans=0.004,
        map_lr_rot=0.009,
    )
    calls = spy("frame_loss")
    colour, depth, T = tiny_frame(scene, 2)
    g = torch.Generator().manual_seed(0)
    dfslam.track(model, cfg, scene.K, colour, depth, T, g)
    tracked = calls[1]["c2w"][0].detach()

    calls.clear()
    kf = dfslam.make_keyframe(colour, depth, T, scene.depth_scale)
    dfslam.map_window(model, cfg, scene.K, [kf, kf], g, iters=2, n_fixed=1)
    mapped = calls[1]["c2w"].detach()
    torch.testing.assert_close(mapped[0], T)  # the first frame is held
    return T, tracked, mapped[cfg.map_pixels // 2]


def test_each_pose_learning_rate_moves_its_own_variables_by_it(tiny_model, spy):
    """Adam's first step moves every parameter by its learning rate, so the second iteration's
    pose has the camera centre moved by lr_trans along each world axis and the quaternion's
    four components by lr_rot / 2 (the authors' variables): in tracking and in mapping, where
    the window's first frame is held."""
    T, tracked, free = second_poses(tiny_model, spy)
    assert np.allclose((tracked[:3, 3] - T[:3, 3]).abs(), 0.003, rtol=0.05)
    assert quaternion_step(T, tracked, 0.0035)
    assert not quaternion_step(T, tracked, 0.007)
    assert np.allclose((free[:3, 3] - T[:3, 3]).abs(), 0.004, rtol=0.05)
    assert quaternion_step(T, free, 0.0045)


def test_a_frame_that_sees_nothing_inside_the_bound_keeps_its_guess_and_says_so(tiny_model):
    """untracked names why a frame cannot be tracked; Adam there keeps the guess rather than
    raise; its line says so."""
    scene, cfg, model = tiny_model
    colour, depth, gt = tiny_frame(scene, 2)
    bound = model.geo.bound
    assert dfslam.untracked(bound, cfg, scene.K, depth, gt) == ""
    assert dfslam.untracked(bound, cfg, scene.K, torch.zeros_like(depth), gt) == "no depth"
    away = gt.clone()
    away[:3, 3] += torch.tensor([10.0, 0.0, 0.0])  # 10 m aside: every surface point outside
    assert dfslam.untracked(bound, cfg, scene.K, depth, away) == "out of bound"

    T, loss, _ = dfslam.track(model, cfg, scene.K, colour, depth, away, torch.Generator())
    assert loss == 0  # nothing is seen: every term is empty
    torch.testing.assert_close(T, away)

    step = dfslam.Step(away, None, None, 0.001, 0.0, None, "out of bound")
    assert "track out of bound" in dfslam.frame_line(2, 40, step, 10.0, 60)


def test_a_frame_with_some_surface_inside_the_bound_is_tracked(tiny_model):
    """Half of frame 0's measured surface inside the bound is enough: only a frame with none
    keeps its guess."""
    scene, cfg, model = tiny_model
    colour, depth, gt = tiny_frame(scene, 0)
    T = gt.clone()
    uv = torch.stack(torch.meshgrid(torch.arange(96), torch.arange(72), indexing="xy"), -1)
    uv = uv.reshape(-1, 2)
    rays_o, rays_d = dfslam.pixel_rays(uv.float(), scene.K, T.expand(len(uv), 4, 4))
    x = rays_o + depth[uv[:, 1], uv[:, 0], None] * rays_d  # (P, 3) measured surface points
    seen = depth[uv[:, 1], uv[:, 0]] > 0
    middle = x[seen, 0].median()
    bound = torch.tensor(scene.bound, dtype=torch.float32)
    bound[0, 1] = middle  # the bound ends halfway across the surface
    assert 0.3 < dfslam.inside_bound(x[seen], bound).float().mean() < 0.7
    assert dfslam.untracked(bound, cfg, scene.K, depth, T) == ""
    bound[0, 1] = x[seen, 0].min() - 0.01  # none of it
    assert dfslam.untracked(bound, cfg, scene.K, depth, T) == "out of bound"


def test_a_run_whose_frames_see_nothing_warns_once_naming_the_bound(tmp_path):
    """A bound beside frame 0's camera that holds no surface (data/tiny): the run ends, every
    tracked frame keeps its guess with 'out of bound' on its line, and one warning names the
    bound."""
    scene = dfslam.load_scene(TINY)
    small = np.array([[-1.0, -0.8], [-0.1, 0.1], [1.15, 1.35]])
    scene = scene._replace(bound=small)
    cfg = small_cfg(device="cpu", frames=4, map_iters_first=5, map_iters=2, track_edge=4,
                    track_pixels=100, map_pixels=200)
    scene = dfslam.prepare_scene(scene, cfg, log=quiet)
    lines = []
    est = dfslam.run(cfg, scene, str(tmp_path), log=lines.append).poses
    warnings = [line for line in lines if line.startswith("warning")]
    assert len(warnings) == 1
    assert "[[-1.0, -0.8], [-0.1, 0.1], [1.15, 1.35]]" in warnings[0]
    frames = [line for line in lines if line.startswith("frame")]
    assert all("track out of bound" in line for line in frames[1:])
    for n in range(2, 4):  # each keeps its constant-velocity guess: frame 0's pose
        np.testing.assert_allclose(est[n], est[0], atol=1e-6)


# ---- Sec. 3.3: mapping -----------------------------------------------------------------------
def test_keyframes_take_five_bytes_a_pixel_and_round_trip_exactly():
    scene = dfslam.load_scene(TINY)
    colour, depth = dfslam.read_frame(scene, 3)
    depth[0, :5] = 0  # some pixels without depth
    kf = dfslam.make_keyframe(colour, depth, torch.eye(4), scene.depth_scale)
    assert kf.colour.dtype == torch.uint8
    assert kf.depth.dtype == torch.int16
    assert kf.colour.nbytes + kf.depth.nbytes == 5 * scene.H * scene.W
    assert torch.equal(kf.depth_metres(), depth)
    assert torch.equal(kf.colour.float() / 255, colour)
    assert kf.valid_frac == (depth > 0).float().mean().item()

    far = torch.full((2, 2), 65535 / scene.depth_scale)  # the largest depth a png holds
    kf = dfslam.make_keyframe(torch.zeros(2, 2, 3), far, torch.eye(4), scene.depth_scale)
    assert ((kf.depth.int() & 0xFFFF) == 65535).all()
    torch.testing.assert_close(kf.depth_metres(), far)


def test_keyframe_colour_is_rounded_to_8_bits_not_truncated():
    levels = torch.tensor([10.4, 10.6, 200.49, 200.51, 254.7]) / 255
    colour = levels[:, None, None].expand(5, 1, 3)
    kf = dfslam.make_keyframe(colour, torch.ones(5, 1), torch.eye(4), 1000.0)
    assert kf.colour[:, 0, 0].tolist() == [10, 11, 200, 201, 255]


def test_covisibility_against_projecting_each_point_through_the_inverse_pose():
    H, W, margin = 48, 64, 2
    fx, fy, cx, cy = K_SMALL
    pts = torch.rand(300, 3, generator=torch.Generator().manual_seed(11)) * 4 - 2
    cameras = [  # (yaw in degrees, centre)
        (30, [0, 0, -3]),
        (-50, [1, 0.2, -2]),
        (75, [-2, 0, 0]),
        (10, [0.5, 0, -4]),
    ]
    poses = torch.stack([yawed(a, t) for a, t in cameras])
    slow = []
    for T in poses:
        inside = 0
        for p in pts:
            homogeneous = torch.cat([p, torch.ones(1)])
            x, y, z = (torch.linalg.inv(T) @ homogeneous)[:3].tolist()
            u = fx * x / z + cx
            v = fy * y / z + cy
            inside += z > 0 and margin < u < W - 1 - margin and margin < v < H - 1 - margin
        slow.append(inside / len(pts))
    fast = dfslam.covisibility(pts, poses, K_SMALL, H, W, margin)
    torch.testing.assert_close(fast, torch.tensor(slow))
    assert 0 < fast.min()
    assert fast.max() < 1
    assert len(set(fast.tolist())) == 4  # a real test


def test_window_takes_the_best_overlapping_keyframes_and_never_one_that_sees_nothing():
    overlap = torch.tensor([0.5, 0.0, 0.9, 0.0, 0.7])  # the last (index 4) is always taken
    assert dfslam.select_window(overlap, 4) == [0, 2, 4]  # the 2 best of 0-3, then the last
    assert dfslam.select_window(overlap, 5) == [0, 2, 4]  # a third would see nothing: left out
    assert dfslam.select_window(overlap, 2) == [4]
    ties = torch.tensor([0.3, 0.3, 0.3, 0.1])
    assert dfslam.select_window(ties, 4) == [0, 1, 3]  # ties: the oldest first


def test_window_ranks_keyframes_by_overlap():
    pts = torch.rand(200, 3, generator=torch.Generator().manual_seed(10))
    pts = pts * torch.tensor([1.0, 0.8, 0.2]) + torch.tensor([-0.5, -0.4, 2.0])
    poses = []
    for shift in (0.0, 3.0, 1.4, 1.0, 0.0):  # x offsets; the 2nd camera sees nothing
        T = torch.eye(4)
        T[0, 3] = shift
        poses.append(T)
    back = torch.eye(4)
    back[:3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))  # looking away
    poses.insert(1, back)
    overlap = dfslam.covisibility(pts, torch.stack(poses), K_SMALL, 48, 64, margin=2)
    assert overlap[0] == 1
    assert overlap[1] == 0
    assert overlap[2] == 0
    assert overlap[0] > overlap[4] > overlap[3] > 0
    assert dfslam.select_window(overlap, 4) == [0, 4, 5]  # 2 best (not last) + last keyframe


def test_covisibility_points_span_the_authors_depth_range(tiny_model, spy):
    """map_keyframe measures overlap with 8 points along each ray, from 0.8 D to D + 0.5 m."""
    scene, cfg, model = tiny_model
    calls = spy("covisibility")

    def no_mapping(model, cfg, K, frames, gen, *, iters, n_fixed, holes=True):
        return torch.stack([f.c2w for f in frames]), 0.0
    spy("map_window", no_mapping)
    colour, depth = dfslam.read_frame(scene, 3)
    c2w = yawed(20, [0.1, 0.2, 1.0])
    keyframes = [dfslam.make_keyframe(colour, depth, torch.eye(4), scene.depth_scale)]
    frame = dfslam.make_keyframe(colour, depth, c2w, scene.depth_scale)
    dfslam.map_keyframe(model, cfg, scene.K, keyframes, frame, torch.Generator().manual_seed(0))
    cam = (calls[0]["points"] - c2w[:3, 3]) @ c2w[:3, :3]
    z = cam[:, 2].view(cfg.covis_pixels, cfg.covis_points)
    D = z[:, 0] / 0.8  # each ray's measured depth
    measured = torch.isclose(D[:, None], depth.flatten()[None], atol=1e-4).any(1)
    assert measured.all()
    torch.testing.assert_close(z[:, -1], D + 0.5)
    step = ((D * 0.2 + 0.5) / 7)[:, None].expand(-1, 7)
    torch.testing.assert_close(z.diff(dim=1), step)
    assert (D > 0).all()
    assert len(keyframes) == 2


def test_joint_pose_refinement_starts_once_more_than_joint_after_keyframes_exist(tiny_model,
                                                                                    spy):
    """Up to joint_after keyframes every window pose is held (the map alone is refined); from
    joint_after + 1 on, all but the oldest window frame move with the map."""
    scene, cfg, model = tiny_model
    colour, depth, T = tiny_frame(scene, 1)

    def no_mapping(model, cfg, K, frames, gen, *, iters, n_fixed, holes=True):
        return torch.stack([f.c2w for f in frames]), 0.0
    calls = spy("map_window", no_mapping)
    cfg = dataclasses.replace(cfg, joint_after=3)
    keyframes = []
    g = torch.Generator().manual_seed(0)
    for _ in range(6):
        frame = dfslam.make_keyframe(colour, depth, T, scene.depth_scale)
        dfslam.map_keyframe(model, cfg, scene.K, keyframes, frame, g)
    held = [c["n_fixed"] for c in calls]
    sizes = [len(c["frames"]) for c in calls]
    assert held[:4] == sizes[:4]  # keyframes 0-3 existed: all held (frame 0: fixed by design)
    assert held[4:] == [1, 1]  # 4 and 5 keyframes exist: joint refinement
    assert [c["iters"] for c in calls] == [cfg.map_iters_first] + [cfg.map_iters] * 5

def test_refined_window_poses_are_written_back_and_the_next_window_starts_from_them(
        tiny_model, spy):
    """map_keyframe keeps map_window's refined poses in its keyframes, so the next call's
    window hands map_window those poses, not the ones the keyframes were made with."""
    scene, cfg, model = tiny_model
    colour, depth, T = tiny_frame(scene, 1)
    nudge = torch.eye(4)
    nudge[0, 3] = 0.01  # 1 cm

    given = []  # the poses each window starts from, as map_window receives them

    def refine(model, cfg, K, frames, gen, *, iters, n_fixed, holes=True):
        given.append([f.c2w[0, 3].item() for f in frames])
        return torch.stack([nudge @ f.c2w for f in frames]), 0.0  # 1 cm along world x
    spy("map_window", refine)
    keyframes = []
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        frame = dfslam.make_keyframe(colour, depth, T, scene.depth_scale)
        dfslam.map_keyframe(model, cfg, scene.K, keyframes, frame, g)
    assert [len(x) for x in given] == [1, 2, 3]
    given = given[2]  # the third window's
    moved = [x - T[0, 3].item() for x in given]
    assert moved == pytest.approx([0.02, 0.01, 0.0], abs=1e-6)  # refined twice, once, new
    kept = [kf.c2w[0, 3].item() - T[0, 3].item() for kf in keyframes]
    assert kept == pytest.approx([0.03, 0.02, 0.01], abs=1e-6)


def test_map_window_draws_each_frames_own_measurements(tiny_model, spy):
    """What map_window hands the loss for each ray is that frame's colour and depth at that
    pixel, decoded from the keyframe's 8- and 16-bit store (depth past 5 m included)."""
    scene, cfg, model = tiny_model
    calls = spy("frame_loss")
    frames = []
    for i in (1, 2):
        colour, depth = dfslam.read_frame(scene, i)
        depth[:, :20] *= 3  # some depths beyond 32767 units (5 m at tiny's depth scale)
        frames.append((colour, depth))
    keyframes = [dfslam.make_keyframe(c, d, torch.eye(4), scene.depth_scale) for c, d in frames]
    cfg = dataclasses.replace(cfg, map_pixels=400)
    g = torch.Generator().manual_seed(0)
    dfslam.map_window(model, cfg, scene.K, keyframes, g, iters=1, n_fixed=2)
    uv = calls[0]["uv"]
    rgb_m = calls[0]["rgb_m"]
    depth_m = calls[0]["depth_m"]
    assert (depth_m > 5).any()
    for k, (colour, depth) in enumerate(frames):  # 200 rays a frame, in window order
        rays = slice(200 * k, 200 * (k + 1))
        u, v = uv[rays].unbind(-1)
        torch.testing.assert_close(rgb_m[rays], colour[v, u])
        torch.testing.assert_close(depth_m[rays], depth[v, u])


def test_map_window_returns_poses_on_se3_and_frame_0_keeps_its_pose(tiny_model):
    scene, cfg, model = tiny_model
    colour, depth, T = tiny_frame(scene, 4)
    bent = T.clone()
    bent[:3, :3] *= 1.01  # scaled by 1 %: not a rotation
    g = torch.Generator().manual_seed(0)
    frames = [dfslam.make_keyframe(colour, depth, bent, scene.depth_scale) for _ in range(2)]
    poses, _ = dfslam.map_window(model, cfg, scene.K, frames, g, iters=2, n_fixed=1)
    for R in poses[:, :3, :3]:
        assert is_rotation(R)

    first = dfslam.make_keyframe(colour, depth, T, scene.depth_scale)  # the map's origin
    cfg = dataclasses.replace(cfg, map_iters_first=3)
    pose, _ = dfslam.map_keyframe(model, cfg, scene.K, [], first, g)
    torch.testing.assert_close(pose, T, atol=1e-6, rtol=0)  # mapped, never moved


class RecordedAdam(torch.optim.Adam):
    """torch's Adam, remembering the groups and betas each instance was made with."""
    made = []

    def __init__(self, groups, **kwargs):
        super().__init__(groups, **kwargs)
        RecordedAdam.made.append((self.param_groups, kwargs))


def test_mapping_adam_has_its_own_betas_and_a_rate_for_grids_decoders_and_each_pose_half(
        tiny_model, monkeypatch):
    scene, _, _ = tiny_model
    cfg = dataclasses.replace(small_cfg(), map_lr_grid=0.011, map_lr_mlp=0.0022,
                              map_lr_trans=0.0033, map_lr_rot=0.0044, map_pixels=64)
    model = dfslam.SceneModel(cfg, scene.bound)
    frames = []
    for i in (0, 4):
        colour, depth, T = tiny_frame(scene, i)
        frames.append(dfslam.make_keyframe(colour, depth, T, scene.depth_scale))
    RecordedAdam.made.clear()
    monkeypatch.setattr(torch.optim, "Adam", RecordedAdam)
    dfslam.map_window(model, cfg, scene.K, frames, torch.Generator().manual_seed(0), iters=1,
                      n_fixed=1)
    groups, kwargs = RecordedAdam.made[0]
    assert kwargs["betas"] == cfg.map_betas == (0.9, 0.99)
    grids = {id(p) for p in [*model.geo.parameters(), *model.app.parameters()]}
    decoders = {id(p) for p in [*model.geo_decoder.parameters(),
                                *model.color_decoder.parameters()]}
    rates = {}
    for group in groups:
        ids = {id(p) for p in group["params"]}
        if ids == grids:
            rates["grids"] = group["lr"]
        elif ids == decoders:
            rates["decoders"] = group["lr"]
        else:  # the window's translations (2, 3) and quaternions (2, 4), the latter at half
            assert len(group["params"]) == 1
            rates.setdefault("poses", []).append((tuple(group["params"][0].shape), group["lr"]))
    assert rates == {"grids": 0.011, "decoders": 0.0022,
                     "poses": [((2, 3), 0.0033), ((2, 4), 0.0022)]}


def test_mapping_rejects_no_ray_as_an_outlier(tiny_model, spy):
    scene, cfg, model = tiny_model
    colour, depth, T = tiny_frame(scene, 0)
    kf = dfslam.make_keyframe(colour, depth, T, scene.depth_scale)
    calls = spy("frame_loss")
    dfslam.map_window(model, dataclasses.replace(cfg, map_pixels=64), scene.K, [kf, kf],
                      torch.Generator().manual_seed(0), iters=2, n_fixed=2)
    assert [call["outlier"] for call in calls] == [float("inf")] * 2


def test_mapping_draws_over_the_whole_image_and_tracking_among_pixels_with_depth(
        tiny_model, spy):
    """Eq. (7) is over every ray: a window frame with depth on 2 % of its pixels gives about 98 %
    of its rays without depth to mapping, which calls the loss with holes; the tracker draws
    only pixels with depth from the same frame, and leaves holes off."""
    scene, cfg, model = tiny_model
    colour, depth, T = tiny_frame(scene, 0)
    sparse = torch.zeros_like(depth)
    sparse[30:33, 40:86] = depth[30:33, 40:86]  # 138 of 6912 pixels
    frames = [dfslam.make_keyframe(colour, d, T, scene.depth_scale) for d in (depth, sparse)]
    calls = spy("frame_loss")
    dfslam.map_window(model, dataclasses.replace(cfg, map_pixels=2000), scene.K, frames,
                      torch.Generator().manual_seed(0), iters=3, n_fixed=2)
    for call in calls:
        assert call["holes"] is True
        per_frame = call["depth_m"].view(2, 1000)
        assert (per_frame[0] > 0).all()
        assert 0.95 < (per_frame[1] == 0).float().mean() < 1.0

    calls.clear()
    dfslam.track(model, dataclasses.replace(cfg, track_edge=0), scene.K, colour, sparse, T,
                 torch.Generator().manual_seed(0))
    assert calls
    for call in calls:
        assert not call.get("holes", False)
        assert (call["depth_m"] > 0).all()


def test_a_ray_without_depth_reaches_the_colour_term_alone_and_only_with_holes(spy):
    """Ten rays, four without depth, rendering replaced (colour 0, depth 1 cm off): with holes
    (mapping) the colour term averages all ten rays, without (tracking) the six with depth; the
    depth term averages the six either way."""
    n = 10
    cfg = small_cfg()
    spy("render_pixels", fake_render(torch.full((n,), 0.01)))
    model = dfslam.SceneModel(cfg, [[-3, 3], [-3, 3], [-1, 5]])
    uv = torch.full((n, 2), 30)
    depth = torch.full((n,), 2.0)
    depth[:4] = 0
    rgb = torch.zeros(n, 3)
    rgb[:4] = 1.0  # the rays without depth: error 1 a channel; the others 0
    c2w = torch.eye(4).expand(n, 4, 4)

    def terms(holes):
        return dfslam.frame_loss(model, cfg, K_SMALL, uv, c2w, rgb, depth, None,
                                 weights=cfg.map_weights, outlier=float("inf"), holes=holes)[1]
    mapping = terms(True)
    tracking = terms(False)
    assert math.isclose(mapping.colour.item(), 4 / 10, rel_tol=1e-6)
    assert tracking.colour.item() == 0
    assert math.isclose(mapping.depth.item(), 0.01 ** 2, rel_tol=1e-4)
    assert mapping.depth == tracking.depth


def test_a_ray_without_depth_along_an_axis_leaves_the_window_poses_finite():
    """Pixels at the principal point's row and column of identity cameras cast rays with a
    direction component of 0, where ray_exit divides by 0. Their sample depths carry no
    gradient, as the authors' do not, so the window's poses stay finite (NaN while the exit
    depth carried one)."""
    cfg = small_cfg(map_pixels=400)
    K = (8.0, 8.0, 4.0, 4.0)
    model = dfslam.SceneModel(cfg, [[-2, 2], [-2, 2], [-1, 3]])
    colour = torch.rand(9, 9, 3, generator=torch.Generator().manual_seed(0))
    depth = torch.full((9, 9), 1.5)
    depth[4, :] = 0
    depth[:, 4] = 0
    frames = [dfslam.make_keyframe(colour, depth, torch.eye(4), 1000.0) for _ in range(2)]
    poses, loss = dfslam.map_window(model, cfg, K, frames, torch.Generator().manual_seed(0),
                                    iters=3, n_fixed=1)
    assert torch.isfinite(poses).all()
    assert math.isfinite(loss)


@pytest.mark.parametrize("detach", [True, False])
def test_a_ray_without_depth_sends_gradients_through_its_points_not_its_depths(detach):
    """Rays without depth in mapping: their sample depths are placed under no_grad, but the
    points o + z d move with the pose, so the colour term sends a gradient to the pose, the
    appearance grids and the colour decoder; to the geometry only where colour weights are
    attached (detach_color_weights False, the converters' TUM and ScanNet)."""
    cfg = small_cfg(detach_color_weights=detach)
    torch.manual_seed(0)
    model = dfslam.SceneModel(cfg, [[-3, 3], [-3, 3], [-1, 5]])
    with torch.no_grad():
        model.geo.coeff.normal_()  # a map with some surface, so that the weights are not 0
    gen = torch.Generator().manual_seed(0)
    uv = torch.randint(0, 48, (20, 2), generator=gen)
    xi = torch.zeros(6, requires_grad=True)
    c2w = (torch.eye(4) @ lm_tracker.se3_exp(xi)).expand(20, 4, 4)
    depth = torch.zeros(20)  # no ray has depth
    rgb = torch.rand(20, 3, generator=gen)
    rays_o, rays_d = dfslam.pixel_rays(uv.float(), K_SMALL, c2w)
    z = dfslam.sample_z_without_depth(model, rays_o, rays_d, n_strat=cfg.n_strat,
                                      n_surf=cfg.n_surf, beta=cfg.beta, gen=gen)
    assert not z.requires_grad  # the depths: none
    loss, terms = dfslam.frame_loss(model, cfg, K_SMALL, uv, c2w, rgb, depth, gen,
                                    weights=cfg.map_weights, outlier=float("inf"), holes=True)
    assert terms.depth == 0 and terms.free_space == 0  # the colour term alone
    loss.backward()
    assert xi.grad.abs().sum() > 0  # the pose
    assert model.app.coeff.grad.abs().sum() > 0  # the appearance grids
    assert all(p.grad.abs().sum() > 0 for p in model.color_decoder.parameters())
    geometry = model.geo.coeff.grad
    assert (geometry is None or geometry.abs().sum() == 0) == detach


def test_ray_exit_is_where_a_marched_ray_leaves_the_bound():
    """ray_exit against marching each ray in 0.1 mm steps until it leaves the box."""
    gen = torch.Generator().manual_seed(0)
    bound = torch.tensor([[-1.0, 2.0], [-0.5, 1.5], [0.0, 3.0]])
    extent = bound[:, 1] - bound[:, 0]
    rays_o = torch.rand(20, 3, generator=gen) * extent + bound[:, 0]
    rays_d = torch.randn(20, 3, generator=gen)
    rays_d[0] = torch.tensor([0.0, 0.0, 1.0])  # two components 0
    exit_depth = dfslam.ray_exit(rays_o, rays_d, bound)

    t = torch.arange(0, 10, 1e-4)
    for o, d, got in zip(rays_o, rays_d, exit_depth):
        inside = dfslam.inside_bound(o + t[:, None] * d, bound)
        marched = t[(~inside).nonzero()[0, 0]]
        assert abs(got - marched) < 2e-4


def test_sample_pdf_draws_depths_in_proportion_to_the_weights():
    """Four bins of weights 1, 0, 3, 0 (unnormalised): a quarter of 40,000 draws lands in the
    first, three quarters in the third, none in the empty ones, spread evenly within a bin."""
    bins = torch.tensor([[0.0, 1.0, 2.0, 4.0, 5.0]]).expand(40_000, 5)
    weights = torch.tensor([[1.0, 0.0, 3.0, 0.0]]).expand(40_000, 4)
    z = dfslam.sample_pdf(bins, weights, 1, torch.Generator().manual_seed(0))[:, 0]
    first = (z < 1).float().mean()
    third = ((z >= 2) & (z < 4)).float().mean()
    assert abs(first - 0.25) < 0.01
    assert abs(third - 0.75) < 0.01
    assert first + third > 0.999
    assert abs(z[z >= 2].mean() - 3.0) < 0.02  # uniform within [2, 4)


def test_a_ray_without_depth_is_sampled_to_the_bounds_exit_and_around_the_mapped_surface():
    """A map whose surface is the plane z = 2 (its TSDF (2 - z) / tr, in units of tr) in a box
    ending at z = 4: a ray along +z from the origin gets n_strat jittered depths over
    [0, 4.01] (13 cm apart) and n_surf more where its weights are: in the stratum's bin
    that first reaches the plane, within 20 cm of it (the strata alone put about 3 there)."""
    cfg = dfslam.Config()

    def plane_sdf(x):
        return ((2.0 - x[:, 2]) / cfg.tr).clamp(-1, 1)
    model = types.SimpleNamespace(geo=types.SimpleNamespace(bound=torch.tensor(
        [[-1.0, 1.0], [-1.0, 1.0], [-1.0, 4.0]])), sdf=plane_sdf)
    n = 200
    rays_o = torch.zeros(n, 3)
    rays_d = torch.tensor([[0.0, 0.0, 1.0]]).expand(n, 3)
    z = dfslam.sample_z_without_depth(model, rays_o, rays_d, n_strat=cfg.n_strat,
                                      n_surf=cfg.n_surf, beta=cfg.beta,
                                      gen=torch.Generator().manual_seed(0))
    assert z.shape == (n, cfg.n_strat + cfg.n_surf)
    assert (z[:, 1:] >= z[:, :-1]).all()  # sorted
    assert z.min() >= 0 and z.max() <= 4.01 + 1e-6
    assert z.max() > 4.01 - 4.01 / (cfg.n_strat - 1)  # the last jittered stratum reaches the exit
    near_plane = ((z - 2.0).abs() < 0.2).sum(-1)  # (n,)
    assert (near_plane >= cfg.n_surf + 1).all()


def test_a_ray_without_depths_even_depths_are_jittered_so_two_draws_differ():
    """The n_strat depths from the camera to the exit (n_surf = 0, so they are all there is):
    two draws of the same ray differ at every sample, none sits on the even grid, and each
    stays between its grid neighbours' midpoints."""
    def free_space(x):
        return torch.ones(len(x))
    model = types.SimpleNamespace(geo=types.SimpleNamespace(bound=torch.tensor(
        [[-1.0, 1.0], [-1.0, 1.0], [-1.0, 4.0]])), sdf=free_space)
    rays_o = torch.zeros(1, 3)
    rays_d = torch.tensor([[0.0, 0.0, 1.0]])
    gen = torch.Generator().manual_seed(0)

    def draw():
        return dfslam.sample_z_without_depth(model, rays_o, rays_d, n_strat=9, n_surf=0,
                                             beta=10.0, gen=gen)[0]
    first = draw()
    second = draw()
    even = torch.linspace(0, 4.01, 9)  # to 1 cm past the exit at z = 4
    assert (first != second).all()
    assert (first != even).all()
    mids = (even[1:] + even[:-1]) / 2
    for z in (first, second):
        assert (z[1:] >= mids - 1e-6).all() and (z[:-1] <= mids + 1e-6).all()


def test_in_mapping_a_ray_whose_depth_is_0_is_sampled_from_the_camera_to_the_bounds_exit(spy):
    """map_window's rays of pixels whose measured depth is 0 (half the image) reach from the
    camera to where each leaves the bound (+ 1 cm), spread over it: not sample_z's nodes
    around a depth of 0, within 9 cm of the camera."""
    cfg = small_cfg(map_pixels=200)
    K = (8.0, 8.0, 4.5, 4.5)
    bound = torch.tensor([[-2.0, 2.0], [-2.0, 2.0], [-1.0, 3.0]])
    model = dfslam.SceneModel(cfg, bound.tolist())
    depth = torch.full((10, 10), 1.5)
    depth[:, :5] = 0
    colour = torch.zeros(10, 10, 3)
    frame = dfslam.make_keyframe(colour, depth, torch.eye(4), 1000.0)
    pixels = spy("render_pixels")
    rendered = spy("render_rays")
    dfslam.map_window(model, cfg, K, [frame], torch.Generator().manual_seed(0), iters=2,
                      n_fixed=1)
    assert len(pixels) == len(rendered) == 2
    for call, render in zip(pixels, rendered):
        holes = call["depth_m"] == 0
        assert 50 < holes.sum() < 150
        z = render["z_vals"][holes]  # (R, S)
        exit_depth = dfslam.ray_exit(call["rays_o"][holes], call["rays_d"][holes], bound)
        assert (z.min(-1).values >= 0).all()
        assert (z.max(-1).values <= exit_depth + 0.01 + 1e-5).all()
        assert (z.max(-1).values > 0.8 * exit_depth).all()  # out to the exit, 3 m ahead
        spread = (z > 0.25 * exit_depth[:, None]).sum(-1)  # the strata past a quarter of it
        assert (spread >= cfg.n_strat // 2).all()  # not bunched at the camera


# ---- The SLAM loop (paper Sec. 3.3) ----------------------------------------------------------
def boundless_map():
    """What slam reads of a map whose tracking and mapping a test replaces: a bound that holds
    every frame."""
    everywhere = torch.tensor([[-1e3, 1e3]] * 3)
    return types.SimpleNamespace(geo=types.SimpleNamespace(bound=everywhere))


def fake_slam(spy, n, truth=None, tracker=None, **changes):
    """dfslam.slam over n blank frames, dfslam.track replaced by 'return the true pose' (or the
    guess) and mapping by 'keep the pose' -> the calls of each. tracker: what slam is given
    (None: dfslam.track, the fake)."""
    def track(model, cfg, K, colour, depth, T_init, gen, n=0):
        if truth is None:
            return T_init, 0.0, 1
        return truth[len(tracked)], 0.0, 1

    def map_keyframe(model, cfg, K, keyframes, frame, gen):
        return frame.c2w, 0.0
    tracked = spy("track", track)
    mapped = spy("map_keyframe", map_keyframe)
    frames = [(torch.zeros(8, 8, 3), torch.ones(8, 8))] * n
    T0 = torch.eye(4) if truth is None else truth[0]
    cfg = small_cfg(track_edge=0, **changes)
    steps = dfslam.slam(boundless_map(), cfg, (8.0, 8.0, 3.5, 3.5), frames, T0, None,
                        n_frames=n, depth_scale=1000.0, tracker=tracker or dfslam.track,
                        mapper=dfslam.map_keyframe)
    return list(steps), tracked, mapped


def test_the_loop_initialises_each_frame_by_constant_velocity(spy):
    """Eq. (12) at its call site: with tracking replaced by 'return the true pose', each frame
    starts exactly where uniform motion puts it (frame 1 from frame 0's pose)."""
    A = rodrigues(torch.tensor([0.02, -0.01, 0.015, 0.01, 0.02, -0.015], dtype=torch.float64))
    truth = [torch.eye(4, dtype=torch.float64)]
    for _ in range(5):
        truth.append(truth[-1] @ A)
    truth = [T.float() for T in truth]
    steps, tracked, _ = fake_slam(spy, 6, truth)
    starts = [c["T_init"] for c in tracked]
    torch.testing.assert_close(starts[0], truth[0])  # frame 1: no velocity yet
    for k in range(2, 6):
        torch.testing.assert_close(starts[k - 1], truth[k], atol=1e-5, rtol=0)
    assert [s.pose for s in steps][1:] == truth[1:]


def test_after_a_frame_it_could_not_track_the_loop_starts_without_a_velocity(spy):
    """Uniform motion, frame 3 without depth: it keeps Eq. (12)'s guess; frame 4 starts there,
    not a velocity further (that velocity rests on a pose not tracked); frame 5 has two
    poses again."""
    A = rodrigues(torch.tensor([0.02, -0.01, 0.015, 0.01, 0.02, -0.015], dtype=torch.float64))
    truth = [torch.eye(4, dtype=torch.float64)]
    for _ in range(5):
        truth.append(truth[-1] @ A)
    truth = [T.float() for T in truth]
    tracked_frames = iter([1, 2, 4, 5])

    def track(model, cfg, K, colour, depth, T_init, gen, n=0):
        return truth[next(tracked_frames)], 0.0, 1
    calls = spy("track", track)
    spy("map_keyframe", lambda model, cfg, K, keyframes, frame, gen: (frame.c2w, 0.0))
    full = (torch.zeros(8, 8, 3), torch.ones(8, 8))
    blank = (torch.zeros(8, 8, 3), torch.zeros(8, 8))
    frames = [full, full, full, blank, full, full]
    steps = list(dfslam.slam(boundless_map(), small_cfg(track_edge=0), (8.0, 8.0, 3.5, 3.5),
                             frames, truth[0], None, n_frames=6, depth_scale=1000.0,
                             tracker=dfslam.track, mapper=dfslam.map_keyframe))
    assert steps[3].untracked == "no depth"
    torch.testing.assert_close(steps[3].pose, truth[3], atol=1e-5, rtol=0)  # its guess
    starts = [c["T_init"] for c in calls]  # frames 1, 2, 4, 5
    torch.testing.assert_close(starts[2], steps[3].pose)  # frame 4: from frame 3, no velocity
    torch.testing.assert_close(starts[3], truth[5], atol=1e-5, rtol=0)  # frame 5: Eq. (12)


def test_a_frame_none_of_whose_drawn_rays_is_seen_is_out_of_bound_and_ends_the_velocity(spy):
    """track finds no drawn ray seen (its loss None) at frame 2: the frame says 'out of
    bound' and keeps its guess, and frame 3 starts from it, without a velocity."""
    A = rodrigues(torch.tensor([0.02, -0.01, 0.015, 0.01, 0.02, -0.015], dtype=torch.float64))
    truth = [torch.eye(4, dtype=torch.float64)]
    for _ in range(4):
        truth.append(truth[-1] @ A)
    truth = [T.float() for T in truth]

    def track(model, cfg, K, colour, depth, T_init, gen, n=0):
        if n == 2:
            return T_init, None, 0
        return truth[n], 0.0, 1
    calls = spy("track", track)
    spy("map_keyframe", lambda model, cfg, K, keyframes, frame, gen: (frame.c2w, 0.0))
    frames = [(torch.zeros(8, 8, 3), torch.ones(8, 8))] * 4
    steps = list(dfslam.slam(boundless_map(), small_cfg(track_edge=0), (8.0, 8.0, 3.5, 3.5),
                             frames, truth[0], None, n_frames=4, depth_scale=1000.0,
                             tracker=dfslam.track, mapper=dfslam.map_keyframe))
    assert [step.untracked for step in steps] == ["", "", "out of bound", ""]
    assert steps[2].track_loss is None
    torch.testing.assert_close(calls[2]["T_init"], steps[2].pose)  # frame 3: no velocity


def test_track_runs_track_iters_on_every_frame_alike_and_says_so(tiny_model, spy):
    """The paper's count: track_iters iterations whatever the frame (n), each a loss."""
    scene, cfg, model = tiny_model
    calls = spy("frame_loss")
    colour, depth, T = tiny_frame(scene, 1)
    g = torch.Generator().manual_seed(0)
    for iters, n in ((cfg.track_iters, 1), (3, 1), (3, 5)):
        calls.clear()
        c = dataclasses.replace(cfg, track_iters=iters)
        _, _, ran = dfslam.track(model, c, scene.K, colour, depth, T, g, n)
        assert len(calls) == ran == iters


@pytest.mark.parametrize("n,mapped", [
    (6, [0, 4, 5]),
    (5, [0, 4]),
    (9, [0, 4, 8]),
])
def test_every_map_every_th_frame_and_the_last_are_mapped(spy, n, mapped):
    steps, _, calls = fake_slam(spy, n, map_every=4)
    assert [k for k, s in enumerate(steps) if s.map_loss is not None] == mapped
    assert len(calls) == len(mapped)


def test_a_frame_without_depth_is_not_mapped_and_the_loop_goes_on(spy):
    def track(model, cfg, K, colour, depth, T_init, gen, n=0):
        return T_init, None, 0

    def map_keyframe(model, cfg, K, keyframes, frame, gen):
        return frame.c2w, 0.0
    spy("track", track)
    mapped = spy("map_keyframe", map_keyframe)
    blank = (torch.zeros(8, 8, 3), torch.zeros(8, 8))
    frames = [(torch.zeros(8, 8, 3), torch.ones(8, 8))] * 4 + [blank]
    cfg = small_cfg(map_every=4, track_edge=0)
    steps = list(dfslam.slam(boundless_map(), cfg, (8.0, 8.0, 3.5, 3.5), frames,
                             torch.eye(4), None, n_frames=5, depth_scale=1000.0,
                             tracker=dfslam.track, mapper=dfslam.map_keyframe))
    assert len(steps) == 5
    assert len(mapped) == 1  # frame 4 (the last) has no depth
    assert steps[4].track_loss is None
    assert steps[4].map_loss is None
    assert steps[4].untracked == "no depth"


def slam_at_T0(calls):
    """slam standing in for the loop: every frame at T0 (recorded in calls), nothing tracked
    or mapped."""
    def loop(model, cfg, K, frames, T0, gen, *, n_frames, depth_scale, tracker, mapper):
        calls.append(T0)
        for _ in frames:
            yield dfslam.Step(T0, None, None, 0.0, 0.0)
    return loop


def test_each_mapping_reports_every_keyframes_pose_as_the_windows_left_it(tiny_model):
    """On data/tiny's first 6 frames, joint refinement from the first window: the last Step
    holds frames 0, 4 and 5, frame 4 moved by frame 5's window, and no other Step a dict."""
    scene, cfg, model = tiny_model
    model = copy.deepcopy(model)
    cfg = dataclasses.replace(cfg, joint_after=0, map_iters=5, map_iters_first=10,
                              track_iters=1)
    frames = [dfslam.read_frame(scene, i) for i in range(6)]
    T0 = torch.tensor(scene.poses[0], dtype=torch.float32)
    steps = list(dfslam.slam(model, cfg, scene.K, frames, T0, torch.Generator().manual_seed(0),
                             n_frames=6, depth_scale=scene.depth_scale))
    assert [s.keyframes is not None for s in steps] == [True, False, False, False, True, True]
    assert list(steps[4].keyframes) == [0, 4]
    last = steps[5].keyframes
    assert list(last) == [0, 4, 5]
    torch.testing.assert_close(last[5], steps[5].pose)
    assert (last[4] - steps[4].pose).abs().max() > 1e-6  # refined since it was tracked


def three_tiny_frames():
    """data/tiny's first 3 frames: the scene, its Config, the true poses (3, 4, 4) and frame
    0's pose as a later window might leave it, 1 cm along each axis."""
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config({**scene.config, "frames": 3, "device": "cpu"})
    scene = dfslam.prepare_scene(scene, cfg, log=quiet)
    gt = torch.tensor(scene.poses[:3], dtype=torch.float32)
    moved = gt[0].clone()
    moved[:3, 3] += 0.01
    return scene, cfg, gt, moved


def test_the_run_writes_each_frame_as_tracked_and_returns_the_keyframes_as_refined(spy,
                                                                                  tmp_path):
    """traj_est.txt is the trajectory as tracked, a line a frame as it comes; the keyframes'
    poses as the last window left them go to Run.keyframes, not to the trajectory."""
    scene, cfg, gt, moved = three_tiny_frames()

    def loop(model, cfg, K, frames, T0, gen, *, n_frames, depth_scale, tracker, mapper):
        yield dfslam.Step(gt[0], None, 0.1, 0.0, 0.0, {0: gt[0]})
        written = (tmp_path / "traj_est.txt").read_text().splitlines()
        assert len(written) == 1  # flushed before the next frame
        yield dfslam.Step(gt[1], 0.1, None, 0.0, 0.0)
        yield dfslam.Step(gt[2], 0.1, 0.1, 0.0, 0.0, {0: moved, 2: gt[2]})
    spy("slam", loop)
    result = dfslam.run(cfg, scene, str(tmp_path), log=quiet)

    written = np.loadtxt(tmp_path / "traj_est.txt")[:, 1:4]
    np.testing.assert_allclose(written, scene.poses[:3, :3, 3], atol=1e-6)
    np.testing.assert_allclose(result.poses, scene.poses[:3], atol=1e-6)
    assert sorted(result.keyframes) == [0, 2]
    np.testing.assert_allclose(result.keyframes[0], moved.double().numpy())
    assert result.metrics["ate_rmse_cm"] == pytest.approx(0, abs=1e-4)
    assert not any(key.startswith("tracked_") for key in result.metrics)
    assert not (tmp_path / "traj_tracked.txt").exists()


@pytest.mark.parametrize("poses", [True, False])
def test_frame_0_takes_the_ground_truth_pose_where_there_is_one(spy, tmp_path, poses):
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config({**scene.config, "frames": 3, "device": "cpu"})
    scene = dfslam.prepare_scene(scene, cfg, log=quiet)
    if not poses:
        scene = scene._replace(poses=None)
    starts = []
    spy("slam", slam_at_T0(starts))
    dfslam.run(cfg, scene, str(tmp_path), log=quiet)
    expected = np.eye(4)
    if poses:
        expected = scene.poses[0]
        assert not np.allclose(expected, np.eye(4))  # data/tiny's first camera is not at 0
    np.testing.assert_allclose(starts[0].numpy(), expected, atol=1e-7)


# ---- Speed on a CPU: the stacked-slice lookup ------------------------------------------------
@pytest.mark.parametrize("align_corners", [True, False])
def test_stacked_lookup_matches_the_hand_written_eight_corner_one(align_corners):
    g = torch.Generator().manual_seed(1)
    grid = torch.randn(1, 3, 4, 5, 6, generator=g, dtype=torch.float64)
    u = torch.rand(40, 3, generator=g, dtype=torch.float64) * 2.4 - 1.2  # some outside
    if align_corners:  # the periodic basis: always inside its tile
        u = u.clamp(-1, 1)
    slow = torch.stack([slow_trilinear(grid, p, align_corners, border=True) for p in u])
    fast = dfslam.trilinear_stacked(grid, (u + 1) / 2, align_corners, 3)
    torch.testing.assert_close(fast, slow)
    nodes = torch.arange(2 * 3 * 4 * 5, dtype=torch.float32).view(1, 2, 3, 4, 5)
    u = torch.tensor([[1.0, 1 / 3, 1.0]])  # node (x=4, y=1, z=2) of a 5 x 4 x 3 grid
    torch.testing.assert_close(dfslam.trilinear_stacked(nodes, u, True, 2)[0],
                               nodes[0, :, 2, 1, 4])


def float32_stacked_lookup(split):
    """Values and both gradients of the stacked lookup in float32, with enough points that
    every batch holds thousands."""
    g = torch.Generator().manual_seed(6)
    G = torch.randn(1, 4, 20, 24, 28, generator=g).requires_grad_()
    p = torch.rand(20_003, 3, generator=g).requires_grad_()
    cotangent = torch.randn(20_003, 4, generator=g)
    out = dfslam.trilinear_stacked(G, p, True, split)
    out.backward(cotangent)
    return out.detach(), G.grad, p.grad


@pytest.mark.parametrize("threads", [2, 3])
def test_stacked_lookup_equals_trilinear_with_gradients_on_any_thread_count(threads):
    """The CPU fast path against the paper's lookup: values and both gradients; and, at the
    default split, the same bits (values and gradients) on 1 thread and on more, since the
    points' split is fixed."""
    g = torch.Generator().manual_seed(5)
    grid = torch.randn(1, 2, 7, 5, 6, generator=g, dtype=torch.float64)  # uneven sizes
    u = torch.rand(41, 3, generator=g, dtype=torch.float64)  # in [0, 1]; 41: uneven split
    cotangent = torch.randn(41, 2, generator=g, dtype=torch.float64)

    def lookup_and_grads(lookup):
        G = grid.clone().requires_grad_()
        p = u.clone().requires_grad_()
        out = lookup(G, p, True)
        out.backward(cotangent)
        return out.detach(), G.grad, p.grad
    split = dfslam.Config().lookup_split
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        stacked = lookup_and_grads(dfslam.cpu_lookup(4))
        plain = lookup_and_grads(dfslam.trilinear)
        many = float32_stacked_lookup(split)
        torch.set_num_threads(1)
        one = float32_stacked_lookup(split)
    finally:
        torch.set_num_threads(before)
    for fast, slow in zip(stacked, plain):
        torch.testing.assert_close(fast, slow)
    for a, b in zip(many, one):
        assert torch.equal(a, b)  # float32: the same bits


def test_the_benchmark_prints_each_hot_path_step_side_by_side(capsys):
    """data/benchmark.py on data/tiny, two copies of this file: a row for each step it times,
    each copy's median and fastest run in ms and their ratio, and the peak memory."""
    benchmark = data_script("benchmark")
    here = os.path.join(HERE, "dfslam.py")
    benchmark.main(["--scene", TINY, "--code", here, here, "--fit", "1", "--window", "2",
                    "--repeats", "1"])
    out = capsys.readouterr().out
    for row in ["LM start (draw + linearise)", "LM tracking frame", "Adam tracking frame",
                "mapping (", "mapping frame 0", "LM one step (the difference)"]:
        line = next(line for line in out.splitlines() if line.startswith(row))
        numbers = [float(n) for n in re.findall(r"-?\d+\.\d+", line.split(")", 1)[-1])]
        if row != "LM one step (the difference)":  # a difference of two: may be < 0
            assert all(n > 0 for n in numbers[:-1]), line
        assert re.search(r"x\d+\.\d\d$", line), line  # the ratio of the two medians
    assert re.search(r"peak memory .* \d+\.\d\d GiB", out)


@pytest.mark.parametrize("device", ["cuda", "cuda:1"])
def test_the_benchmark_on_cuda_without_cuda_exits_2_saying_so(capsys, device):
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    benchmark = data_script("benchmark")
    with pytest.raises(SystemExit) as e:
        benchmark.main(["--scene", TINY, "--device", device])
    assert e.value.code == 2
    assert "--device cuda: no CUDA here" in capsys.readouterr().err


def test_the_benchmark_reports_ms_a_step_and_the_ratio_of_copy_0_to_the_last(monkeypatch,
                                                                            capsys):
    """Two copies of known speed, each step a call of 2 that takes 20 and 40 ms of a fake
    clock (a real one, on a loaded machine, is no test of the arithmetic): 10 and 20 ms a
    step (not a call), over 3 rounds, and the ratio printed is copy 0's over the last, 0.5."""
    benchmark = data_script("benchmark")
    now = [0.0]  # the fake clock's time (s)

    def clock():
        return now[0]

    def taking(seconds):
        def step():
            now[0] += seconds
        return step

    def hot_path(df, args):
        call = 0.02 * (1 + df)  # copy 0: 20 ms a call, copy 1: 40 ms
        names = ["start", "start + one step", "tracking", "adam", "mapping", "frame 0"]
        steps = {name: (taking(call), 2) for name in names}
        steps["start + one step"] = (taking(2 * call), 2)  # the step: as long as the start
        return steps
    copies = iter([0, 1])
    monkeypatch.setattr(benchmark, "load_code", lambda path, name: next(copies))
    monkeypatch.setattr(benchmark, "hot_path", hot_path)
    benchmark.main(["--code", "a", "b", "--repeats", "3"], clock=clock)
    lines = capsys.readouterr().out.splitlines()
    for row in ("tracking", "LM one step (the difference)"):
        line = next(line for line in lines if line.startswith(row))
        numbers = [float(n) for n in re.findall(r"\d+\.\d+", line.removeprefix(row))]
        assert numbers[:4] == pytest.approx([10, 10, 20, 20])  # median (fastest), ms a step
        assert line.endswith("x0.50")


def test_a_cpu_run_uses_the_stacked_lookup_and_the_model_the_paper_lookup(spy, tmp_path):
    assert inspect.signature(dfslam.SceneModel).parameters["lookup"].default is dfslam.trilinear
    models = spy("SceneModel")
    scene = dfslam.load_scene(TINY)
    changes = {"frames": 1, "map_iters_first": 1, "device": "cpu", "lookup_split": 5}
    cfg = dfslam.as_config({**scene.config, **changes})
    scene = dfslam.prepare_scene(scene, cfg, log=quiet)
    dfslam.run(cfg, scene, str(tmp_path), log=quiet)
    lookup = models[0]["lookup"]
    assert lookup.func is dfslam.trilinear_stacked
    assert lookup.keywords == {"split": 5}


# ---- Data: the one scene layout --------------------------------------------------------------
def copy_tiny(dst, n, meta=None, traj=True):
    """The first n frames of data/tiny in its own layout, scene.json replaced by meta."""
    (dst / "results").mkdir(parents=True)
    for i in range(n):
        for kind in ("frame", "depth"):
            shutil.copy(os.path.join(TINY, "results", f"{kind}{i:06d}.png"), dst / "results")
    if traj:
        lines = open(os.path.join(TINY, "traj.txt")).read().splitlines()[:n]
        (dst / "traj.txt").write_text("\n".join(lines) + "\n")
    (dst / "scene.json").write_text(json.dumps(tiny_meta() if meta is None else meta))
    return dst


def tiny_meta(**changes):
    """data/tiny's scene.json with some keys changed (None: dropped)."""
    meta = {**json.load(open(os.path.join(TINY, "scene.json"))), **changes}
    return {k: v for k, v in meta.items() if v is not None}


def test_downscale_and_crop_shrink_images_and_intrinsics_together():
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config({**scene.config, "downscale": 2, "crop_edge": 2})
    small = dfslam.prepare_scene(scene, cfg, log=quiet)
    assert (small.H, small.W) == (34, 46)
    colour, depth = dfslam.read_frame(small, 5)
    big_colour, _ = dfslam.read_frame(scene, 5)
    assert colour.shape == (34, 46, 3)
    assert depth.shape == (34, 46)
    block = big_colour[8:10, 10:12]  # pixel (3, 4) after a crop of 2: rows 2 + 2 * 3 on
    torch.testing.assert_close(colour[3, 4], block.mean((0, 1)))
    fx, fy, cx, cy = small.K  # pixel centres map onto each other
    Fx, Fy, Cx, Cy = scene.K
    x = ((4 - cx) / fx, (3 - cy) / fy)
    u_big = 2 + 2 * 4 + 0.5  # the block's centre in the input image
    v_big = 2 + 2 * 3 + 0.5
    assert np.allclose(x, ((u_big - Cx) / Fx, (v_big - Cy) / Fy))


def test_a_downscaled_depth_pixel_is_its_blocks_middle_value(tmp_path):
    """Not a mean, which would blend a foreground and a background into a surface that is not
    there: the sorted block's middle value (the upper median); 0 if any pixel lacks depth."""
    depth_mm = np.array([
        [1000, 1100, 1000, 1000, 2000, 0],
        [1200, 1300, 5000, 5000, 2000, 2000],
    ], np.uint16)
    iio.imwrite(tmp_path / "d.png", depth_mm)
    iio.imwrite(tmp_path / "c.png", np.zeros((2, 6, 3), np.uint8))
    scene = dfslam.Scene(
        name="blocks",
        colour_paths=[str(tmp_path / "c.png")],
        depth_paths=[str(tmp_path / "d.png")],
        timestamps=[0],
        poses=None,
        H=1,
        W=3,
        K=(1.0, 1.0, 1.0, 0.0),
        depth_scale=1000.0,
        bound=None,
        config={},
        downscale=2,
    )
    _, depth = dfslam.read_frame(scene, 0)
    assert torch.equal(depth, torch.tensor([[1.2, 5.0, 0.0]]))


def test_unknown_poses_and_timestamps_files(tmp_path):
    d = copy_tiny(tmp_path / "s", 4)
    lines = (d / "traj.txt").read_text().splitlines()
    lines[2] = " ".join(["nan"] * 16)
    (d / "traj.txt").write_text("\n".join(lines) + "\n")
    (d / "timestamps.txt").write_text("".join(f"17.{k:06d}\n" for k in range(4)))
    scene = dfslam.load_scene(str(d))
    assert np.isnan(scene.poses[2]).all()
    assert np.isfinite(scene.poses[3]).all()
    assert scene.timestamps == [f"17.{k:06d}" for k in range(4)]


def break_scene(d, kind):
    """Break a copy of tiny in one way."""
    results = d / "results"
    if kind == "no frames":
        for p in results.iterdir():
            p.unlink()
    elif kind == "truncated image":
        data = (results / "frame000001.png").read_bytes()
        (results / "frame000001.png").write_bytes(data[:200])
    elif kind == "sizes differ":
        iio.imwrite(results / "depth000000.png", np.zeros((36, 48), np.uint16))
    elif kind == "first depth zero":
        iio.imwrite(results / "depth000000.png", np.zeros((72, 96), np.uint16))
    elif kind == "nan pose":
        lines = (d / "traj.txt").read_text().splitlines()
        lines[0] = " ".join(["nan"] * 16)
        (d / "traj.txt").write_text("\n".join(lines) + "\n")
    elif kind == "short traj":
        (d / "traj.txt").write_text((d / "traj.txt").read_text().splitlines()[0] + "\n")
    elif kind == "short timestamps":
        (d / "timestamps.txt").write_text("0.0\n")
    elif kind == "no results":
        shutil.rmtree(results)
    else:  # a scene.json with these changes
        (d / "scene.json").write_text(json.dumps(tiny_meta(**SCENE_JSON[kind])))


SCENE_JSON = {
    "bound misses camera": dict(bound=[[5, 6], [5, 6], [5, 6]]),
    "bad bound": dict(bound=[[0, 1], [0, 1]]),
    "unknown key": dict(focal=72),
    "unknown config key": dict(config={"track_iter": 3}),
    "bad loss weights": dict(config={"map_weights": [1, 2]}),
    "one basis level short": dict(config={"basis_dims": [18]}),
}


@pytest.mark.parametrize("kind,message", [
    ("no frames", "0 colour and 0 depth frames"),
    ("truncated image", "frame000001.png"),
    ("sizes differ", "do not match the camera"),
    ("first depth zero", "no valid depth"),
    ("nan pose", "pose is not finite"),
    ("short traj", "1 lines of 16 numbers for 3 frames"),
    ("short timestamps", "timestamps.txt: 1 lines for 3 frames"),
    ("no results", "no results/ folder"),
    ("bound misses camera", "does not contain the first camera"),
    ("bad bound", "'bound' is not [[xmin, xmax]"),
    ("unknown key", "'focal'"),
    ("unknown config key", "unknown key(s) ['track_iter'] (from another version"),
    ("bad loss weights", "sdf_centre"),
    ("one basis level short", "one value a level"),
    ("not json", "not JSON"),
    ("missing folder", "no such folder"),
])
def test_each_bad_input_exits_2_with_one_line_naming_it(tmp_path, capsys, kind, message):
    d = copy_tiny(tmp_path / "scene", 3)
    if kind == "missing folder":
        d = tmp_path / "missing"
    elif kind == "not json":
        (d / "scene.json").write_text("{'H': 72")
    else:
        break_scene(d, kind)
    args = ["--out", str(tmp_path / "o"), "--device", "cpu", "--map-iters-first", "2"]
    assert dfslam.main(["--scene", str(d), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("error: ")
    assert not (tmp_path / "o" / "metrics.json").exists()  # nothing passed off as a result


def test_a_tracking_border_wider_than_the_image_exits_2(capsys):
    assert dfslam.main(["--scene", TINY, "--track-edge", "36"]) == 2
    assert "leaves no pixels" in capsys.readouterr().err
    assert dfslam.main(["--scene", TINY, "--track-edge", "60", "--downscale", "2"]) == 2  # 30/36
    assert "leaves no pixels" in capsys.readouterr().err


def test_an_estimated_bound_prints_as_it_is_used_to_the_cm():
    """The estimate is rounded to the cm and printed so (float32 printed -2.180000066757202)."""
    scene = dfslam.load_scene(TINY)._replace(bound=None)
    cfg = dfslam.as_config(scene.config)
    lines = []
    scene = dfslam.prepare_scene(scene, cfg, log=lines.append)
    printed = lines[0].split("estimated ")[1].split(" from")[0]
    assert json.loads(printed) == scene.bound.tolist()
    values = np.ravel(json.loads(printed))
    digits = [len(str(v).split(".")[-1]) for v in values]
    assert max(digits) <= 2
    assert "never mapped" in lines[0]  # the warning says what a bound too small costs


def test_an_estimated_bound_holds_the_first_camera_and_the_camera_must_be_strictly_inside():
    """The estimate boxes frame 0's camera with its depth: a wall 2 m ahead and no margin still
    leaves the camera in the box. A given bound with the first camera on its face is refused."""
    depth = torch.full((48, 64), 2.0)
    T0 = np.eye(4)
    T0[:3, 3] = [0.3, -0.2, 0.1]
    bound = dfslam.estimate_bound(depth, K_SMALL, T0, margin=0.1)
    assert (bound[:, 0] < T0[:3, 3]).all()
    assert (T0[:3, 3] < bound[:, 1]).all()
    assert bound[2, 0] == pytest.approx(0.0)  # the camera's z 0.1, less the margin

    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config(scene.config)
    camera = scene.poses[0][:3, 3]
    on_face = np.array(scene.bound, dtype=float)
    on_face[0, 0] = camera[0]  # the camera exactly on the bound's lower x face
    with pytest.raises(dfslam.InputError, match="does not contain the first camera"):
        dfslam.prepare_scene(scene._replace(bound=on_face), cfg, log=quiet)


def test_tum_bound_is_rounded_outward_to_the_cm(monkeypatch):
    """surface_bound's box grows to the next cm on each side: never a reading left outside by
    rounding (2.3449 -> 2.35, not 2.34)."""
    prepare = data_script("prepare_tum")
    surface = np.array([[0.1231, -0.4561, 1.0011], [1.2341, 0.4999, 2.3449]])
    monkeypatch.setattr(prepare, "surface_points", lambda *args: surface)
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[:, :3, 3] = [0.5, 0.0, 1.5]  # the cameras inside the surface's box
    sequence = types.SimpleNamespace(poses=poses, depth_files=["a.png", "b.png"])
    bound = np.array(prepare.surface_bound(sequence, None, margin=0.0))
    np.testing.assert_allclose(bound, [[0.12, 1.24], [-0.46, 0.5], [1.0, 2.35]])


def test_slow_no_ground_truth_no_bound_and_a_frame_without_depth(tmp_path, capsys):
    scene = copy_tiny(tmp_path / "custom", 5, meta=tiny_meta(bound=None), traj=False)
    iio.imwrite(scene / "results" / "depth000002.png", np.zeros((72, 96), np.uint16))
    args = ["--out", str(tmp_path / "o"), "--device", "cpu", "--map-iters-first", "20"]
    assert dfslam.main(["--scene", str(scene), *args]) == 0
    out = capsys.readouterr().out
    assert "no bound given; estimated" in out
    assert "no depth" in out
    metrics = json.load(open(tmp_path / "o" / "metrics.json"))
    assert "ate_rmse_cm" not in metrics
    first = np.array((tmp_path / "o" / "traj_est.txt").read_text().split()[:8], float)
    assert np.allclose(first[1:], [0, 0, 0, 0, 0, 0, 1])  # the identity: the map's origin
    assert not (tmp_path / "o" / "traj_gt.txt").exists()

    # The evaluation of such a run: the mesh, the views and the figures, nothing scored against
    # a truth it does not have, and no trajectory picture (it shows the truth beside).
    assert evaluate.main([str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "accuracy and completion not scored" in out
    metrics = json.load(open(tmp_path / "o" / "metrics.json"))
    assert "psnr_db" in metrics
    assert "acc_cm" not in metrics
    assert (tmp_path / "o" / "mesh.ply").exists()
    assert (tmp_path / "o" / "figures" / "ray.png").exists()
    assert not (tmp_path / "o" / "trajectory.png").exists()


# ---- The trajectory: ATE and TUM files -------------------------------------------------------
def test_ate_is_zero_after_a_rigid_motion_and_measures_noise():
    rng = np.random.default_rng(0)
    gt = np.cumsum(rng.normal(size=(50, 3)) * 0.05, 0)
    R = Rotation.from_euler("xyz", [20, -40, 70], degrees=True).as_matrix()
    est = gt @ R.T + np.array([1.0, -2.0, 0.5])
    assert dfslam.ate(est, gt)["ate_rmse_cm"] < 1e-8
    offset = np.zeros_like(gt)
    offset[::2, 0] = 0.01  # +-1 cm that no rigid motion removes
    offset[1::2, 0] = -0.01
    assert abs(dfslam.ate(gt + offset, gt)["ate_rmse_cm"] - 1.0) < 0.01

def test_ate_median_is_the_median_of_the_per_frame_errors():
    """Seven cameras: one at the centre on the truth, the six on the axes pushed outward in
    pairs by 1, 2 and 10 cm (the fit stays the identity: symmetric). The per-frame errors are
    0, 1, 1, 2, 2, 10, 10: median 2 cm, unlike the mean (3.71) or the RMSE (5.76)."""
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    gt = np.concatenate([np.zeros((1, 3)), axes])
    push_cm = np.array([0, 1, 2, 10, 1, 2, 10])
    est = gt * (1 + push_cm[:, None] / 100)
    R, t = dfslam.align_rigid(est, gt)
    assert np.allclose(R, np.eye(3)) and np.allclose(t, 0)
    m = dfslam.ate(est, gt)
    assert m["ate_median_cm"] == pytest.approx(2.0)
    assert m["ate_mean_cm"] == pytest.approx(26 / 7)
    assert m["ate_max_cm"] == pytest.approx(10.0)


def test_ate_rmse_is_the_root_of_the_mean_square_not_the_mean():
    """Four cameras 1 cm off and four 3 cm off, out of the plane in a pattern the rigid fit
    cannot absorb: RMSE sqrt(5) = 2.236 cm, mean 2, median 2, max 3."""
    corners = np.array([
        [-1.0, -1, 0],
        [1, -1, 0],
        [-1, 1, 0],
        [1, 1, 0],
    ])
    gt = np.concatenate([0.5 * corners, corners])
    est = gt.copy()
    off_cm = np.array([1, -1, -1, 1, 3, -3, -3, 3])
    est[:, 2] = off_cm / 100
    R, t = dfslam.align_rigid(est, gt)
    assert np.allclose(R, np.eye(3))
    assert np.allclose(t, 0)  # nothing to align
    m = dfslam.ate(est, gt)
    assert m["ate_rmse_cm"] == pytest.approx(math.sqrt(5))
    assert m["ate_mean_cm"] == pytest.approx(2.0)
    assert m["ate_median_cm"] == pytest.approx(2.0)
    assert m["ate_max_cm"] == pytest.approx(3.0)


def test_the_alignment_of_a_planar_trajectory_is_a_rotation_not_a_reflection():
    """A ground robot's path lies in a plane: the fit's cross-covariance has rank 2, and the
    plain SVD answer U V^T is here a reflection, which the sign of det(U V^T) turns back."""
    t = np.linspace(0, 2 * np.pi, 40)
    figure_eight = [np.cos(t), 0.5 * np.sin(2 * t), np.zeros_like(t)]
    gt = np.stack(figure_eight, 1)  # the floor, z = 0
    R_est = Rotation.random(random_state=1).as_matrix()  # the estimate's own axes
    est = gt @ R_est.T + [0.3, -0.2, 0.0]
    mu_s = est.mean(0)
    mu_d = gt.mean(0)
    U, _, Vt = np.linalg.svd((gt - mu_d).T @ (est - mu_s))
    assert np.linalg.det(U @ Vt) < 0  # the case the sign turns
    R, offset = dfslam.align_rigid(est, gt)
    assert np.allclose(R.T @ R, np.eye(3))
    assert np.isclose(np.linalg.det(R), 1)
    assert np.allclose(est @ R.T + offset, gt)
    assert dfslam.ate(est, gt)["ate_rmse_cm"] < 1e-8


def test_tum_line_round_trips_with_a_scalar_last_quaternion():
    for seed in range(20):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
        T[:3, 3] = [seed, -0.5, 2.0]
        values = np.array(dfslam.tum_line(7, T).split(), float)
        assert values[0] == 7
        assert np.allclose(values[1:4], T[:3, 3])
        q = values[4:]
        assert q[3] >= 0
        assert abs(np.linalg.norm(q) - 1) < 1e-8
        assert np.allclose(Rotation.from_quat(q).as_matrix(), T[:3, :3], atol=1e-8)
    quarter = np.eye(4)
    quarter[:3, :3] = [  # 90 degrees about z
        [0, -1, 0],
        [1, 0, 0],
        [0, 0, 1],
    ]
    q = np.array(dfslam.tum_line(0, quarter).split()[4:], float)
    assert np.allclose(q, [0, 0, math.sqrt(0.5), math.sqrt(0.5)])  # qx qy qz qw


def test_the_steps_log_keeps_six_significant_digits():
    step = dfslam.Step(torch.eye(4), 0.123456789, 1.23456789e-5, 0.0123456789, 2.5)
    line = dfslam.step_line(7, step, 12.3456789)
    columns = np.array(line.split(), float)
    assert columns.tolist() == [7, 0.123457, 12.3457, 1.23457e-05, 2500, 12.3457]


# ---- Running a scene, and the command line ---------------------------------------------------
def test_traj_est_carries_each_frames_own_timestamp_with_a_stride(spy, tmp_path):
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config({**scene.config, "frames": 4, "stride": 3, "device": "cpu"})
    scene = dfslam.prepare_scene(scene, cfg, log=quiet)
    scene = scene._replace(timestamps=[f"1.{i:03d}" for i in range(len(scene.colour_paths))])
    spy("slam", slam_at_T0([]))
    dfslam.run(cfg, scene, str(tmp_path), log=quiet)
    stamps = [line.split()[0] for line in open(tmp_path / "traj_est.txt")]
    assert stamps == ["1.000", "1.003", "1.006", "1.009"]
    gt_stamps = [line.split()[0] for line in open(tmp_path / "traj_gt.txt")]
    assert gt_stamps == stamps


def test_mapping_ms_an_iteration_counts_frame_0s_first_iterations_and_tracking_the_trackers():
    """Tracking's iterations are those each Step says its tracker ran; mapping's, frame 0's
    map_iters_first and map_iters for each later mapping."""
    cfg = dataclasses.replace(small_cfg(), map_iters_first=100, map_iters=10, track_iters=5)
    eye = torch.eye(4)
    steps = [
        dfslam.Step(eye, None, 0.5, 0.0, 1.0),  # frame 0: 100 mapping iterations in 1 s
        dfslam.Step(eye, 0.1, None, 0.3, 0.0, None, "", 15),  # frame 1: 15 tracking iterations
        dfslam.Step(eye, 0.1, 0.2, 0.1, 0.5, None, "", 5),  # frame 2: 5 tracking, 10 mapping
    ]
    m = dfslam.speed_metrics(cfg, steps, wall=2.0)
    assert m["map_ms_per_iter"] == pytest.approx(1500 / 110)
    assert m["track_ms_per_iter"] == pytest.approx(400 / 20)
    assert m["fps"] == pytest.approx(1.5)


def test_the_command_tracks_by_the_papers_adam_each_frame_told_its_number(spy, tmp_path):
    """python dfslam.py is the paper's method: slam's tracker is dfslam.track, called for
    frames 1, 2 with their numbers and running the scene's track_iters each (no warm-up); the
    map it saves has the authors' linear geometry decoder."""
    assert inspect.signature(dfslam.slam).parameters["tracker"].default is dfslam.track
    real = inspect.unwrap(dfslam.slam)
    called = []

    def slam(*args, tracker, **kwargs):
        def recorded(*args):
            pose, loss, iters = tracker(*args)
            called.append((tracker, args[-1], iters))
            return pose, loss, iters
        return real(*args, tracker=recorded, **kwargs)
    spy("slam", slam)
    flags = ["--frames", "3", "--map-iters-first", "5", "--map-iters", "1", "--device", "cpu"]
    assert dfslam.main(["--scene", TINY, "--out", str(tmp_path), *flags]) == 0
    assert [n for _, n, _ in called] == [1, 2]
    assert all(t is dfslam.track for t, _, _ in called)
    assert [iters for _, _, iters in called] == [12, 12]  # data/tiny's track_iters
    config = json.load(open(tmp_path / "config.json"))
    assert config["geo_hidden"] == 0
    assert config["tools"] == {}  # none of ours
    model, _, _ = reconstruct.load_map(str(tmp_path / "map.pt"))
    assert isinstance(model.geo_decoder, torch.nn.Linear)
    assert model.geo_decoder.bias is None


def test_slow_command_line_is_deterministic_and_writes_outputs(tmp_path, capsys):
    args = ["--scene", TINY, "--frames", "5", "--map-iters-first", "20", "--device", "cpu"]
    assert dfslam.main(args + ["--out", str(tmp_path / "a")]) == 0
    assert dfslam.main(args + ["--out", str(tmp_path / "b")]) == 0
    a = (tmp_path / "a" / "traj_est.txt").read_bytes()
    b = (tmp_path / "b" / "traj_est.txt").read_bytes()
    assert a == b
    assert len(a.splitlines()) == 5
    printed = capsys.readouterr().out.splitlines()
    assert sum(line.startswith("frame ") for line in printed) == 10  # a line a frame, twice
    assert max(len(line) for line in printed if line.startswith("frame ")) <= 100
    assert any("ATE RMSE" in line and "as tracked" in line for line in printed)
    metrics = json.load(open(tmp_path / "a" / "metrics.json"))
    keys = ("ate_rmse_cm", "ate_max_cm", "track_ms_per_iter", "map_ms_per_iter", "fps",
            "n_params", "wall_s", "scene")
    assert all(key in metrics for key in keys)
    assert "psnr_db" not in metrics  # the reconstruction's: data/evaluate.py's
    cfg = json.load(open(tmp_path / "a" / "config.json"))
    assert cfg["map_iters_first"] == 20
    assert cfg["track_iters"] == 12  # flag, then scene.json

    # The evaluation of each: the same run draws the same figures, byte for byte.
    for run in ("a", "b"):
        assert evaluate.main([str(tmp_path / run)]) == 0
    printed = capsys.readouterr().out.splitlines()
    held_out = f"{tmp_path / 'a'}: the mesh at 0.02 m, held-out views re-rendered: 1"  # frame 1
    assert held_out in printed  # of 1, 2, 3 (0 and 4 mapped), every 4th
    for name in FIGURES:
        a = (tmp_path / "a" / "figures" / f"{name}.png").read_bytes()
        assert a == (tmp_path / "b" / "figures" / f"{name}.png").read_bytes()
    metrics = json.load(open(tmp_path / "a" / "metrics.json"))
    assert all(key in metrics for key in keys + ("depth_l1_cm", "psnr_db", "acc_cm"))


def test_slow_what_a_run_wrote_survives_a_failed_evaluation(tmp_path, monkeypatch):
    """The run's metrics.json and map.pt are written when the loop ends; the evaluation adds
    its numbers as each is known, so a crash in the figures keeps the views' scores."""
    def fail(*args):
        raise RuntimeError("disk full")

    args = ["--scene", TINY, "--frames", "3", "--map-iters-first", "10", "--device", "cpu"]
    assert dfslam.main(args + ["--out", str(tmp_path)]) == 0
    metrics = json.load(open(tmp_path / "metrics.json"))
    assert metrics["n_frames"] == 3
    assert "ate_rmse_cm" in metrics
    model, cfg, poses = reconstruct.load_map(str(tmp_path / "map.pt"))  # the map is kept too
    assert cfg.frames == 3
    assert cfg.map_iters_first == 10
    assert poses.shape == (3, 4, 4)

    monkeypatch.setattr(figures, "write_all", fail)
    with pytest.raises(RuntimeError, match="disk full"):
        evaluate.main([str(tmp_path)])
    kept = json.load(open(tmp_path / "metrics.json"))
    assert {**metrics, **kept} == kept  # the run's numbers, unchanged
    assert "psnr_db" in kept
    assert "acc_cm" in kept  # and those known before the crash


@pytest.mark.parametrize("args,message", [
    (["--no-such-flag", "1"], "unrecognized arguments: --no-such-flag"),
    (["--track-weights", "1", "2", "3", "4", "5", "6"], "unrecognized arguments: 6"),
    (["--track-weights", "1", "2"], "expected 5 arguments"),
    (["--shared-grids", "yes"], "invalid parse_bool value: 'yes'"),
    (["--map-iters", "1.5"], "invalid int value: '1.5'"),
])
def test_a_bad_flag_exits_2_and_says_which(capsys, args, message):
    with pytest.raises(SystemExit) as e:
        dfslam.main(["--scene", TINY, *args])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_an_unavailable_device_exits_2(capsys):
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    assert dfslam.main(["--scene", TINY, "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert "--device cuda: not available here (have ['cpu'" in err


def test_auto_picks_cuda_else_the_cpu_and_never_mps(monkeypatch):
    """--device auto on a Mac (MPS present, no CUDA) picks the CPU; with CUDA, CUDA."""
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert dfslam.pick_device("auto") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert dfslam.pick_device("auto") == torch.device("cuda")


def test_the_loop_operations_run_on_the_cpu_and_a_missing_one_is_named(monkeypatch):
    assert dfslam.loop_operations(torch.device("cpu")) == ""

    def missing(*args, **kwargs):
        raise NotImplementedError("The operator 'aten::linalg_svd' is not implemented")
    monkeypatch.setattr(torch.linalg, "svd", missing)
    assert dfslam.loop_operations(torch.device("cpu")) == "linalg.svd"


def test_mps_when_asked_lacking_an_operation_exits_2_with_one_line(monkeypatch, capsys):
    """MPS runs only when named, and only where every operation of the loop runs: else one
    line names the missing operation and this torch's version."""
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: True)
    monkeypatch.setattr(dfslam, "loop_operations", lambda device: "3-D grid_sample's backward")
    assert dfslam.main(["--scene", TINY, "--device", "mps"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"torch {torch.__version__} lacks 3-D grid_sample's backward on MPS" in err


def test_every_config_field_is_a_flag_with_its_comment_as_help():
    parser = dfslam.build_parser()
    text = parser.format_help()
    for f in dataclasses.fields(dfslam.Config):
        assert "--" + f.name.replace("_", "-") in text
    args = parser.parse_args(["--scene", "x", "--shared-grids", "TRUE", "--basis-dims", "9", "9",
                              "--map-weights", "1", "2", "3", "4", "5"])
    assert args.shared_grids is True
    assert args.basis_dims == [9, 9]
    assert args.map_weights == [1.0, 2.0, 3.0, 4.0, 5.0]
    source = open(dfslam.__file__).read()
    comment = re.search(r"\n    lookup_split: int = \d+  # (.*)\n", source).group(1)
    assert comment in " ".join(text.split())  # lookup_split's comment, as the file has it


def test_the_parser_builds_when_the_file_is_pasted_into_a_notebook():
    """exec of the file's source in a fresh namespace, as a notebook cell runs it: there is no
    source file for inspect to read, so the flags come without their comments."""
    with open(dfslam.__file__) as f:
        source = f.read()
    namespace = {}
    exec(compile(source, "<notebook cell>", "exec"), namespace)
    parser = namespace["build_parser"]()
    args = parser.parse_args(["--scene", "x", "--map-iters", "3"])
    assert args.map_iters == 3
    assert args.scene == "x"


def code_names(code):
    """The global names a function's code (and its nested code) reads: not its attributes
    (cfg.map_window is no call of map_window)."""
    import dis
    names = {op.argval for op in dis.get_instructions(code) if op.opname == "LOAD_GLOBAL"}
    for const in code.co_consts:
        if inspect.iscode(const):
            names |= code_names(const)
    return names


def file_cells():
    """dfslam.py's cells as Jupytext's percent format reads them: (kind, text) in order, kind
    "markdown" (the text without its comment marks) or "code"; the first cell is the header."""
    with open(dfslam.__file__) as f:
        lines = f.read().splitlines()
    cells = [["code", []]]
    for line in lines:
        if line.startswith("# %%"):
            kind = "markdown" if "[markdown]" in line else "code"
            cells.append([kind, []])
            continue
        if cells[-1][0] == "markdown":
            line = line[2:] if line.startswith("# ") else line.lstrip("#")
        cells[-1][1].append(line)
    return [(kind, "\n".join(text).strip("\n")) for kind, text in cells]


def test_each_cell_pasted_in_order_uses_only_what_the_cells_above_define():
    """Run dfslam.py's code cells one at a time, as a notebook does: every function a cell
    defines calls only what this cell and the cells above have defined."""
    cells = [text for kind, text in file_cells() if kind == "code"]
    assert len(cells) >= 30  # 36 since Levenberg-Marquardt moved to data/lm_tracker.py
    top_level = {name for name in vars(dfslam) if not name.startswith("__")}
    namespace = {"__name__": "notebook"}
    for k, cell in enumerate(cells):
        filename = f"<cell {k}>"
        exec(compile(cell, filename, "exec"), namespace)
        for obj in list(namespace.values()):
            functions = [obj]
            if inspect.isclass(obj):
                functions = list(vars(obj).values())
            for fn in functions:
                if inspect.isfunction(fn) and fn.__code__.co_filename == filename:
                    later = (code_names(fn.__code__) & top_level) - set(namespace)
                    assert not later, (fn.__name__, later)


def cited_equations(text):
    """The equation numbers a text cites as "Eq. (k)", "Eq. (j)-(k)" or "Eq. j-k"."""
    cited = set()
    for first, last in re.findall(r"Eq\. \(?(\d+)\)?(?:-\(?(\d+)\)?)?", text):
        cited |= set(range(int(first), int(last or first) + 1))
    return cited


def test_every_equation_is_stated_in_the_markdown_just_before_the_code_that_first_cites_it():
    """Eq. (1)-(12), each as LaTeX numbered \\tag{k} once, in the paper's order, in the last
    markdown cell before the first code cell whose code or comments cite it."""
    cells = file_cells()
    tags = []
    for kind, text in cells:
        if kind == "markdown":
            tags += [int(k) for k in re.findall(r"\\tag\{(\d+)\}", text)]
    assert tags == list(range(1, 13))

    for k in range(1, 13):
        citing = [n for n, (kind, text) in enumerate(cells)
                  if kind == "code" and k in cited_equations(text)]
        assert citing, f"no code cites Eq. ({k})"
        before = [text for kind, text in cells[:citing[0]] if kind == "markdown"]
        assert before and f"\\tag{{{k}}}" in before[-1], k


# The paper's Eq. (1)-(12) as DF-SLAM.tex writes them (its "sigmod" is a typo for sigmoid).
PAPER_EQUATIONS = {
    1: r"s(x_{i})=\mathbf{MLP}_g(f_g(x_i))",
    2: r"\sigma(x_{i})=1-\exp \left(-\beta \cdot \operatorname{sigmod}\left(-s(x_{i}) \cdot "
       r"\beta\right)\right)",
    3: r"w_{i}=\sigma(x_{i}) \prod_{j=1}^{i-1}\left(1-\sigma(x_{j})\right)",
    4: r"\hat{D}(r)=\sum_{i=1}^{N} w_{i} z_{i}",
    5: r"f_a(r)=\sum_{i=1}^{N} w_{i}f_a(x_{i})",
    6: r"\hat{C}(r)=\mathbf{MLP}_a(f_a(r))",
    7: r"\mathcal{L}_c = \frac{1}{\left | R \right |} \sum_{r \in R} (C(r) - \hat{C}(r)) ^2",
    8: r"\mathcal{L}_d = \frac{1}{\left | R_{vd} \right | }  \sum_{r \in R_{vd}} "
       r"(D(r) - \hat{D}(r)) ^2",
    9: r"\mathcal{L}_{fs} = \frac{1}{|R_{vd}|} \sum_{r \in R_{vd}} \frac{1}{|P^{fs}_r|} "
       r"\sum_{x_i \in P^{fs}_r}^{} (s(x_i)- tr)^2",
    10: r"\mathcal{L}_{sdf} = \frac{1}{|R_{vd}|} \sum_{r \in R_{vd}} \frac{1}{|P^{t}_r|} "
        r"\sum_{x_i \in P^{t}_r}^{} (s(x_i) + z_i- D(r))^2",
    11: r"\mathcal{L} = \lambda_{c}\mathcal{L}_c + \lambda_{d}\mathcal{L}_d + "
        r"\lambda_{fs}\mathcal{L}_{fs} + \lambda_{sdf}\mathcal{L}_{sdf}",
    12: r"\mathbf{T}_{i}=\mathbf{T}_{i-1} \mathbf{T}_{i-2}^{-1} \mathbf{T}_{i-1}",
}


def normalised_tex(tex):
    """LaTeX with what does not change an equation's content taken out: spacing, \\left and
    \\right, the font of \\mathrm / \\mathbf / \\operatorname, braces around a one-character
    index, an empty superscript; the paper's "sigmod" read as sigmoid."""
    tex = re.sub(r"\\(left|right)(?![a-zA-Z])", "", tex)
    tex = re.sub(r"\\(mathrm|mathbf|operatorname)\{([^{}]*)\}", r"\2", tex)
    tex = re.sub(r"\\[,;!]|\s+", "", tex)
    tex = re.sub(r"([_^])\{(\w)\}", r"\1\2", tex)
    return tex.replace("^{}", "").replace("sigmod", "sigmoid")


def test_the_notebooks_equations_are_the_papers():
    """Each \\tag{k} display equation of the markdown, normalised, is the paper's Eq. (k): an
    index, a sign or a term edited in the markdown fails here."""
    stated = {}
    for kind, text in file_cells():
        if kind != "markdown":
            continue
        for block in re.findall(r"\$\$(.*?)\$\$", text, re.S):
            tag = re.search(r"\\tag\{(\d+)\}", block)
            if tag:
                stated[int(tag.group(1))] = normalised_tex(block.replace(tag.group(0), ""))
    assert sorted(stated) == list(range(1, 13))
    for k, paper in PAPER_EQUATIONS.items():
        assert stated[k] == normalised_tex(paper), k


def test_every_cell_is_short_enough_to_see_whole_and_sections_open_with_markdown():
    cells = file_cells()
    for kind, text in cells:
        first = text.splitlines()[0] if text else ""
        # Config holds every number, a field a line, and a class cannot be split across cells
        limit = 90 if "class Config:" in text else 80
        assert len(text.splitlines()) <= limit, (kind, first)
    headings = [text for kind, text in cells if kind == "markdown" and text.startswith("#")]
    assert len(headings) >= 15  # 19 since Levenberg-Marquardt moved to data/lm_tracker.py
    for section in ("Sec. 3.1", "Sec. 3.2", "Sec. 3.3", "Data", "The command line"):
        assert any(section in text.splitlines()[0] for text in headings), section


def markdown_math(text):
    """The LaTeX of a markdown text: each $$ display $$ and each inline $...$."""
    display = re.findall(r"\$\$(.+?)\$\$", text, flags=re.S)
    rest = re.sub(r"\$\$(.+?)\$\$", "", text, flags=re.S)
    inline = re.findall(r"\$([^$]+)\$", rest)
    return display + inline


def test_the_markdown_math_is_latex_that_parses():
    """Each formula of the markdown cells through matplotlib's TeX parser (a strict subset of
    what Jupyter's MathJax renders; \\tag, MathJax's numbering, is taken off first)."""
    from matplotlib.mathtext import MathTextParser
    parser = MathTextParser("path")
    formulas = []
    for kind, text in file_cells():
        if kind == "markdown":
            formulas += markdown_math(text)
    assert len(formulas) > 60
    for tex in formulas:
        tex = re.sub(r"\\tag\{\d+\}", "", tex)
        tex = " ".join(tex.split())
        try:
            parser.parse(f"${tex}$")
        except ValueError as e:
            pytest.fail(f"{tex}: {e}")


def readme_python(heading):
    """The first python code block after a README heading."""
    text = open(os.path.join(HERE, "README.md")).read()
    after = text.split(f"\n## {heading}\n", 1)[1]
    return after.split("```python\n", 1)[1].split("```", 1)[0]


def test_slow_the_file_runs_all_cells_in_a_jupyter_kernel_then_the_readme_snippet(tmp_path):
    """jupytext opens dfslam.py as a notebook of its # %% cells; a real IPython kernel runs
    them all (the last one must not parse the kernel's command line), then the README's
    notebook snippet, which draws with data/figures.py, then a figure of its run, each shown
    inline."""
    jupytext = pytest.importorskip("jupytext")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    import nbformat

    for name in ("dfslam.py", "data"):  # a folder as the README's user has, writing to tmp
        os.symlink(os.path.join(HERE, name), tmp_path / name)
    notebook = jupytext.read(os.path.join(HERE, "dfslam.py"))
    n_cells = len(notebook.cells)
    assert [c.cell_type for c in notebook.cells] == [kind for kind, _ in file_cells()]
    notebook.cells.append(nbformat.v4.new_code_cell(readme_python("In a notebook")))
    glance = 'figures.draw_glance(figures.read_steps("out/nb/steps.txt"), None)'
    notebook.cells.append(nbformat.v4.new_code_cell(glance))
    client = nbclient.NotebookClient(notebook, kernel_name="python3", timeout=600,
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError, naming the cell, if any cell fails

    def images(cell):
        return [o for o in cell.outputs if "image/png" in o.get("data", {})]
    code = [cell for cell in notebook.cells[:n_cells] if cell.cell_type == "code"]
    assert all(not images(cell) for cell in code)  # the file draws nothing
    assert images(notebook.cells[-2])
    assert images(notebook.cells[-1])
    assert sorted(os.listdir(tmp_path / "out" / "nb" / "figures")) == [f"{n}.png" for n in FIGURES]

    # As HTML (nbconvert, as Jupyter shows it): the markdown becomes headings and text, and the
    # LaTeX reaches MathJax untouched, each equation with its number.
    nbconvert = pytest.importorskip("nbconvert")
    html, _ = nbconvert.HTMLExporter().from_notebook_node(notebook)
    assert html.count('class="jp-Cell jp-MarkdownCell') == n_cells - len(code)
    for k in range(1, 13):
        assert f"\\tag{{{k}}}" in html, k
    assert "<h2" in html
    assert "Sec. 3.1: dictionary factors" in html


def test_a_long_runs_line_says_the_time_left():
    assert dfslam.clock(65) == "1:05"
    assert dfslam.clock(3725) == "1:02:05"
    step = dfslam.Step(torch.eye(4), 0.1, None, 0.2, 0.0)
    line = dfslam.frame_line(4, 700, step, 1.5, 3725)
    assert line.endswith("1:02:05 left")
    assert line.startswith("frame    5/700")


def test_a_frame_without_depth_says_so_and_only_out_of_bound_frames_warn(spy, tmp_path):
    """The per-frame line names why a frame was not tracked; the warning about the bound is
    for frames with depth that see nothing inside it, once, and never for a frame without
    depth."""
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config({**scene.config, "frames": 4, "device": "cpu"})
    scene = dfslam.prepare_scene(scene, cfg, log=quiet)

    def loop(whys):
        def slam(model, cfg, K, frames, T0, gen, *, n_frames, depth_scale, tracker, mapper):
            for why, _ in zip(whys, frames):
                yield dfslam.Step(T0, None, None, 0.0, 0.0, None, why)
        return slam

    lines = []
    spy("slam", loop(["", "no depth", "no depth", ""]))
    dfslam.run(cfg, scene, str(tmp_path), log=lines.append)
    frames = [line for line in lines if line.startswith("frame")]
    assert "track no depth" in frames[1]
    assert not any(line.startswith("warning") for line in lines)

    lines = []
    spy("slam", loop(["", "no depth", "out of bound", "out of bound"]))
    dfslam.run(cfg, scene, str(tmp_path), log=lines.append)
    warnings = [k for k, line in enumerate(lines) if line.startswith("warning")]
    assert len(warnings) == 1
    assert "frame 3 sees no surface inside the bound" in lines[warnings[0]]


def test_the_time_left_is_the_pace_so_far_times_the_frames_still_to_come(spy, tmp_path,
                                                                          monkeypatch):
    """A clock that moves 10 s between readings: after frame n of 3, 10 s a frame so far, and
    3 - n frames to come, the one just done not among them."""
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config({**scene.config, "frames": 3, "device": "cpu"})
    scene = dfslam.prepare_scene(scene, cfg, log=quiet)
    spy("slam", slam_at_T0([]))
    ticks = iter(range(0, 10_000, 10))
    monkeypatch.setattr(dfslam.time, "perf_counter", lambda: float(next(ticks)))
    lines = []
    dfslam.run(cfg, scene, str(tmp_path), log=lines.append)
    left = [line.split()[-2] for line in lines if line.startswith("frame")]
    assert left == ["0:20", "0:10", "0:00"]


def test_help_shows_each_flags_default():
    parser = dfslam.build_parser()
    assert "[default 0.06]" in " ".join(parser.format_help().split())  # tr, as printed
    helps = {action.dest: action.help for action in parser._actions}
    for f in dataclasses.fields(dfslam.Config):
        assert helps[f.name].endswith(f"[default {f.default}]"), f.name


def test_help_lists_the_flags_in_configs_sections():
    parser = dfslam.build_parser()
    groups = {group.title: [a.dest for a in group._group_actions]
              for group in parser._action_groups}
    _, sections = dfslam.field_notes(dfslam.Config)
    for f in dataclasses.fields(dfslam.Config):
        assert f.name in groups[sections[f.name]]
    titles = [title.split(" (")[0] for title in groups]
    for name in ("representation", "rendering", "losses", "tracking", "mapping", "input and run"):
        assert name in titles
    assert "map_iters" in groups[sections["map_iters"]] and sections["map_iters"].startswith(
        "mapping")


def test_loss_weights_from_scene_json_as_a_list_or_by_name():
    cfg = dfslam.as_config({"track_weights": [1, 2, 3, 4, 5],
                            "map_weights": {"sdf_centre": 6000}})
    assert cfg.track_weights == dfslam.Losses(1, 2, 3, 4, 5)
    assert cfg.map_weights == dfslam.Config().map_weights._replace(sdf_centre=6000)
    levels = [2, 2, 2, 2, 2, 8]
    assert dfslam.as_config({"basis_dims": levels}).basis_dims == tuple(levels)


CUDA_SYNCS_TRACK = 0  # host syncs an Adam iteration of tracking, by reading (the note lists them)
CUDA_SYNCS_MAP = 6  # a mapping iteration whose rays include some without depth (its holes)


def host_syncs(fn):
    """How many times fn() makes the host wait for CUDA (sync_debug_mode 'warn' warns each)."""
    torch.cuda.synchronize()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sum("synchroniz" in str(w.message) for w in caught)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (none on this machine)")
def test_the_paper_loop_on_cuda_is_close_to_the_cpu_and_waits_for_the_host_as_stated(
        tmp_path, tiny_model):
    """data/tiny's first 8 frames on CUDA and on the CPU at the same seed: tracking, mapping
    with joint refinement, the outputs, load_map and the evaluation's renders all run on CUDA;
    ATE and each position agree within 0.5 cm, PSNR within 1.5 dB (the random streams differ,
    and CUDA sums grid_sample's gradients in any order). Then the host syncs an iteration,
    counted from the difference of 6 and 3 iterations, stay within CUDA_SYNCS_*."""
    runs = {}
    for device in ("cpu", "cuda"):
        out = str(tmp_path / device)
        args = ["--scene", TINY, "--frames", "8", "--joint-after", "1", "--device", device]
        assert dfslam.main([*args, "--out", out]) == 0
        assert evaluate.main([out, "--device", device]) == 0
        with open(os.path.join(out, "metrics.json")) as f:
            runs[device] = json.load(f), np.loadtxt(os.path.join(out, "traj_est.txt"))
        model, _, _ = reconstruct.load_map(os.path.join(out, "map.pt"), device)
        assert next(model.parameters()).device.type == device
    (m_cpu, t_cpu), (m_gpu, t_gpu) = runs["cpu"], runs["cuda"]
    for key in ("ate_rmse_cm", "depth_l1_cm", "psnr_db"):
        assert math.isfinite(m_gpu[key])
    assert abs(m_gpu["ate_rmse_cm"] - m_cpu["ate_rmse_cm"]) < 0.5
    assert np.abs(t_gpu[:, 1:4] - t_cpu[:, 1:4]).max() < 0.005
    assert abs(m_gpu["psnr_db"] - m_cpu["psnr_db"]) < 1.5

    scene, cfg, _ = tiny_model
    model = dfslam.SceneModel(cfg, scene.bound).cuda()
    colour, depth = (t.cuda() for t in dfslam.read_frame(scene, 2))
    T = torch.tensor(scene.poses[2], dtype=torch.float32).cuda()
    g = torch.Generator("cuda")
    holed = depth.clone()
    holed[:, :20] = 0  # rays without depth reach mapping's colour term
    kf = dfslam.make_keyframe(colour, holed, T, scene.depth_scale)

    def tracking(n):
        cfg_n = dataclasses.replace(cfg, track_iters=n)
        return host_syncs(functools.partial(dfslam.track, model, cfg_n, scene.K, colour, depth,
                                            T, g))

    def mapping(n):
        return host_syncs(functools.partial(dfslam.map_window, model, cfg, scene.K, [kf, kf], g,
                                            iters=n, n_fixed=1))
    tracking(2)  # kernels, caches
    per_track = (tracking(6) - tracking(3)) / 3
    per_map = (mapping(6) - mapping(3)) / 3
    print(f"host syncs an iteration on CUDA: tracking {per_track:.1f}, mapping {per_map:.1f}")
    assert per_track <= CUDA_SYNCS_TRACK
    assert per_map <= CUDA_SYNCS_MAP


def test_slow_same_seed_same_trajectory_on_1_and_3_threads(tmp_path):
    """Same seed: the lookup is bit-identical on any thread count (its split is fixed, a test
    above); the decoders' BLAS reductions are not, by 1 ulp, and 9 frames of optimisation
    amplify that ulp (Adam, the scene's settings: 1.8 micrometres, measured), not to 0."""
    before = torch.get_num_threads()
    traj = {}
    try:
        for threads in (1, 3):
            torch.set_num_threads(threads)
            out = tmp_path / str(threads)
            assert dfslam.main(["--scene", TINY, "--frames", "9", "--device", "cpu",
                                "--out", str(out)]) == 0
            traj[threads] = np.loadtxt(out / "traj_est.txt")[:, 1:4]
    finally:
        torch.set_num_threads(before)
    assert np.abs(traj[1] - traj[3]).max() < 5e-4  # metres


# ---- data/lm_tracker.py: Levenberg-Marquardt tracking, depth-noise weights, a warm-up --------
LM_DEFAULTS = [
    ("tracker", "lm", "ours"),  # measured against the authors' Adam: README
    ("lm_iters", 3, "ours"),
    ("lm_damping", 1e-3, "ours"),
    ("lm_tol", 1e-5, "ours"),
    ("lm_max_trans", 0.05, "ours"),
    ("lm_max_rot", 0.0873, "ours"),  # 5 degrees
    ("lm_keep_seen", 0.9, "ours"),
    ("depth_noise", (1.0, 0.0, 0.0), "ours"),  # b = 0: every ray alike, as the paper
    ("warmup_frames", 0, "ours"),  # none: the paper's count
    ("warmup_factor", 5, "ours"),
]
FLAT = lm_tracker.LMConfig.depth_noise  # the default depth noise: every ray weighs alike
KINECT = (0.0012, 0.0019, 0.4)  # the Kinect's sigma = a + b (D - c)^2 (Nguyen et al.)


@pytest.mark.parametrize("name,value,source", LM_DEFAULTS, ids=[row[0] for row in LM_DEFAULTS])
def test_our_trackers_defaults_each_say_they_are_ours(name, value, source):
    check_default(lm_tracker.LMConfig, name, value, source)


def test_slow_lms_warm_up_changes_no_byte_where_its_3_steps_have_converged(tmp_path):
    """lm_tracker's warm-up cell: on data/tiny (seed 0, frames 0-4) Levenberg-Marquardt has
    converged within its 3 steps, the warm-up's extra steps stop on lm_tol, refused, and the
    trajectory comes out the same bytes; Adam's warm-up, whose steps are capped near its rate,
    moves the poses."""
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config({**scene.config, "frames": 5})
    scene = dfslam.prepare_scene(scene, cfg, log=quiet)
    trajectories = {}
    for tracker in ("lm", "adam"):
        for warm in (0, 3):
            lm = lm_tracker.LMConfig(tracker=tracker, warmup_frames=warm)
            out = tmp_path / f"{tracker}{warm}"
            dfslam.run(cfg, scene, str(out), log=quiet, tracker=lm_tracker.make_tracker(lm))
            trajectories[tracker, warm] = (out / "traj_est.txt").read_bytes()
    assert trajectories["lm", 0] == trajectories["lm", 3]
    assert trajectories["adam", 0] != trajectories["adam", 3]


def test_the_tracker_is_adam_or_lm_and_the_warm_up_multiplies_either_ones_iterations():
    sgd = dfslam.as_settings(lm_tracker.LMConfig, {"tracker": "sgd"}, "here")
    with pytest.raises(dfslam.InputError, match="here: tracker is 'adam' or 'lm', not 'sgd'"):
        lm_tracker.check(sgd, "here")
    lm = lm_tracker.LMConfig(lm_iters=3, warmup_frames=3, warmup_factor=5)
    assert [lm_tracker.frame_iters(lm, 3, n) for n in (1, 3, 4)] == [15, 15, 3]
    assert [lm_tracker.frame_iters(lm, 12, n) for n in (0, 2, 9)] == [12, 60, 12]


def test_noise_weights_are_inverse_variances_of_mean_one_over_the_rays_kept():
    """A ray's weight is 1 / sigma(D)^2 for sigma = a + b (D - c)^2 (Kinect's model with
    Nguyen et al.'s numbers), divided by the mean over the depth terms' rays: a weighted mean
    whose weights average 1, so the lambdas of Eq. (11) keep their meaning. b = 0: all 1."""
    D = torch.tensor([0.8, 1.0, 2.0, 3.0, 0.0])
    geo = torch.tensor([True, True, True, True, False])
    sigma = [0.0012 + 0.0019 * (d - 0.4) ** 2 for d in D.tolist()]
    inverse = [1 / s ** 2 for s in sigma]
    mean = sum(inverse[:4]) / 4
    w = lm_tracker.noise_weights(D, geo, KINECT)
    assert np.allclose(w.tolist(), [i / mean for i in inverse], rtol=1e-5)
    assert w[geo].mean().item() == pytest.approx(1.0, rel=1e-6)
    assert w[2] / w[3] == pytest.approx((sigma[3] / sigma[2]) ** 2, rel=1e-5)  # far counts less
    assert lm_tracker.noise_weights(D, geo, FLAT).tolist() == [1.0] * 5
    nothing = torch.zeros(5, dtype=torch.bool)
    assert lm_tracker.noise_weights(D, nothing, KINECT).isfinite().all()


def test_depth_noise_weights_the_residuals_measured_against_the_depth_only():
    """Eq. (8) and (10) as residuals become weighted means with noise_weights' weights; the
    colour and free-space residuals, which do not hold D, are as they were."""
    g = torch.Generator().manual_seed(6)
    R, S, tr = 6, 30, 0.06
    D = 0.5 + 2.5 * torch.rand(R, generator=g)
    z = torch.sort(torch.rand(R, S, generator=g) * 1.2 * D[:, None], -1).values
    sdf = torch.randn(R, S, generator=g)
    rgb = torch.rand(R, 3, generator=g)
    C = torch.rand(R, 3, generator=g)
    depth = D + 0.01 * torch.randn(R, generator=g)
    valid = torch.tensor([True, True, False, True, True, True])
    seen = torch.ones(R, dtype=torch.bool)
    w = lm_tracker.noise_weights(D, valid, KINECT)

    def term(k, noise):  # Eq. (11) with term k's weight 1, the others 0: that term alone
        only = dfslam.Losses(*[float(j == k) for j in range(5)])
        parts = lm_tracker.residuals(rgb, depth, sdf, z, C, D, seen, valid, tr=tr,
                                     centre_band=0.4, weights=only, noise=noise)
        return sum(part.square().sum().item() for part in parts)
    expect = [
        ((C - rgb) ** 2).mean().item(),
        (w * (D - depth) ** 2)[valid].mean().item(),
        *slow_sdf_terms(z, D, sdf, valid, tr, w.tolist()),
    ]
    weighed = [term(k, KINECT) for k in range(5)]
    flat = [term(k, FLAT) for k in range(5)]
    assert np.allclose(weighed, expect, rtol=1e-5, atol=1e-12)
    assert weighed[0] == flat[0]  # colour
    assert weighed[2] == flat[2]  # free space
    assert weighed[1] != pytest.approx(flat[1], rel=1e-3)  # it does weigh


def lm_problem(tiny_model, dtype=torch.float32, **changes):
    """Frame 0 of data/tiny, 200 of its pixels with fixed samples, the map fitted to it, and a
    pose 1.5 cm and 1.4 degrees off its true one, all in dtype."""
    scene, cfg, model = tiny_model
    cfg = dataclasses.replace(cfg, **changes)
    colour, depth, gt = tiny_frame(scene, 0)
    g = torch.Generator().manual_seed(1)
    uv = dfslam.sample_pixels((depth > 0)[None], 200, 1.0, g, edge=4)[0]
    rgb_m = colour[uv[:, 1], uv[:, 0]].to(dtype)
    depth_m = depth[uv[:, 1], uv[:, 0]].to(dtype)
    z = dfslam.sample_z(depth_m, n_strat=cfg.n_strat, n_surf=cfg.n_surf, far=cfg.strat_far,
                        halfwidth=cfg.surf_halfwidth, tr=cfg.tr, gen=g)
    off = torch.tensor([0.01, -0.008, 0.008, 0.015, -0.015, 0.01], dtype=dtype)
    T = gt.to(dtype) @ lm_tracker.se3_exp(off)
    return cfg, scene.K, uv, T, z, rgb_m, depth_m


@pytest.mark.parametrize("noise", [FLAT, KINECT])
def test_the_residuals_squares_sum_to_eq_11_as_the_loss_terms_give_it(tiny_model, noise):
    """linearise's residuals at a pose: their squares sum to Eq. (11) of the rays rendered
    there, term by term; with depth noise, Eq. (8) and (10) weighed ray by ray."""
    scene, _, model = tiny_model
    cfg, K, uv, T, z, rgb_m, depth_m = lm_problem(tiny_model)
    lin = lm_tracker.linearise(model, cfg, K, uv, T, z, rgb_m, depth_m, noise)
    assert lin.per_ray().shape == (200, 4)
    assert lin.per_sample.shape == z.shape

    rays_o, rays_d = dfslam.pixel_rays(uv.float(), K, T.expand(200, 4, 4))
    rgb, depth, sdf = dfslam.render_rays(model, rays_o, rays_d, z, beta=cfg.beta,
                                         detach_color_weights=True)
    seen, geo = dfslam.rays_seen(model.geo.bound, rays_o, rays_d, depth_m, depth,
                                 cfg.track_outlier)
    terms = dfslam.loss_terms(rgb, depth, sdf, z, rgb_m, depth_m, seen, geo, tr=cfg.tr,
                              centre_band=cfg.centre_band)
    if noise != FLAT:  # Eq. (8) and (10) weighed, one ray and one sample at a time
        w = lm_tracker.noise_weights(depth_m, geo, noise)
        weighed = (w * (depth_m - depth) ** 2)[geo].mean()
        _, centre, tail = slow_sdf_terms(z, depth_m, sdf, geo, cfg.tr, w.tolist())
        terms = terms._replace(depth=weighed, sdf_centre=torch.tensor(centre),
                               sdf_tail=torch.tensor(tail))
    loss = dfslam.total_loss(terms, cfg.track_weights)
    assert lin.residuals().square().sum().item() == pytest.approx(loss.item(), rel=1e-5)

    # Term by term: one weight at a time.
    for k, name in enumerate(dfslam.Losses._fields):
        only = dfslam.Losses(*[float(j == k) for j in range(5)])
        just_k = dataclasses.replace(cfg, track_weights=only)
        one = lm_tracker.linearise(model, just_k, K, uv, T, z, rgb_m, depth_m, noise)
        alone = one.residuals().square().sum().item()
        assert alone == pytest.approx(terms[k].item(), rel=1e-5), name


def test_linearise_uses_the_rays_it_is_given_not_those_it_finds(tiny_model):
    """masks fix which rays each term sees: a ray left out has no residual, whatever the pose
    says, and the counts that scale the rest are the masks' (Levenberg-Marquardt holds the
    start pose's masks for every trial)."""
    scene, _, model = tiny_model
    cfg, K, uv, T, z, rgb_m, depth_m = lm_problem(tiny_model)
    found = lm_tracker.linearise(model, cfg, K, uv, T, z, rgb_m, depth_m, FLAT)
    assert found.seen.all()
    half = torch.arange(200) < 100
    masks = (half, half & found.geo)
    given = lm_tracker.linearise(model, cfg, K, uv, T, z, rgb_m, depth_m, FLAT, masks)
    assert torch.equal(given.seen, half)
    assert (given.per_ray()[~half] == 0).all()
    assert (given.per_sample[~half] == 0).all()
    colour_half = found.colour[half] * (200 / 100) ** 0.5  # a mean over half the rays
    torch.testing.assert_close(given.colour[half], colour_half)


def central_differences(model, cfg, K, uv, T, z, rgb_m, depth_m, h):
    """The residuals' Jacobian (M, 6) by central differences of T exp(+-h e_k)."""
    columns = []
    for k in range(6):
        e = torch.zeros(6, dtype=T.dtype)
        e[k] = h
        ends = []
        for T_end in (T @ lm_tracker.se3_exp(e), T @ lm_tracker.se3_exp(-e)):
            lin = lm_tracker.linearise(model, cfg, K, uv, T_end, z, rgb_m, depth_m, FLAT)
            ends.append(lin.residuals())
        columns.append((ends[0] - ends[1]) / (2 * h))
    return torch.stack(columns, 1)


def test_the_jacobian_is_the_residuals_derivative_along_each_twist_axis(tiny_model):
    """In float64, against central differences of T exp(+-h e_k): every row, where the colour
    weights are not detached; where they are (the authors'), the depth and SDF rows, and the
    colour rows are the derivative through the features alone, as Adam's gradient is."""
    scene, _, model = tiny_model
    model = copy.deepcopy(model).double()
    model.requires_grad_(False)
    cfg, K, uv, T, z, rgb_m, depth_m = lm_problem(tiny_model, torch.float64,
                                                  detach_color_weights=False)
    lin = lm_tracker.linearise(model, cfg, K, uv, T, z, rgb_m, depth_m, FLAT)
    J = lm_tracker.jacobian(lin)
    slow = central_differences(model, cfg, K, uv, T, z, rgb_m, depth_m, h=1e-7)
    assert J.shape == (200 * (4 + z.shape[1]), 6)
    assert (J - slow).norm() < 1e-4 * slow.norm()
    close = torch.isclose(J, slow, rtol=1e-5, atol=1e-6 * slow.abs().max().item())
    assert close.float().mean() > 0.999  # the rest: a sample within h of a lookup cell's face

    cfg = dataclasses.replace(cfg, detach_color_weights=True)
    lin = lm_tracker.linearise(model, cfg, K, uv, T, z, rgb_m, depth_m, FLAT)
    detached = lm_tracker.jacobian(lin)
    rows = torch.arange(len(J))
    colour = (rows < 800) & (rows % 4 != 3)  # per ray: colour's three, then depth's one
    torch.testing.assert_close(detached[~colour], J[~colour])
    assert (detached[colour] - J[colour]).norm() > 0.1 * J[colour].norm()


@pytest.mark.parametrize("detached", [True, False])
def test_the_jacobian_passes_once_through_geometry_and_once_a_colour_through_appearance(
        tiny_model, monkeypatch, detached):
    """Every geometric route from a residual to the twist runs through the samples' SDF, so one
    backward pass through the geometry grids serves the depth and SDF rows (and colour's way
    through the weights, when they are not detached); colour's three rows take a pass each
    through the appearance grids, and none through the other field."""
    scene, _, model = tiny_model
    cfg, K, uv, T, z, rgb_m, depth_m = lm_problem(tiny_model, detach_color_weights=detached)
    passes = {"geo": 0, "app": 0}
    for name in passes:
        field = getattr(model, name)

        def counted(x, forward=field.forward, name=name):
            features = forward(x)
            features.register_hook(lambda grad: passes.__setitem__(name, passes[name] + 1))
            return features
        monkeypatch.setattr(field, "forward", counted)
    lin = lm_tracker.linearise(model, cfg, K, uv, T, z, rgb_m, depth_m, FLAT)
    assert passes == {"geo": 0, "app": 0}
    lm_tracker.jacobian(lin)
    assert passes == {"geo": 1, "app": 3}


@pytest.fixture(scope="module")
def frame0_map(tiny_model):
    """tiny_model's map fitted 100 iterations more to frame 0 at its true pose (a few seconds):
    a field whose loss has its minimum within a millimetre of that pose."""
    scene, cfg, model = tiny_model
    model = copy.deepcopy(model)
    colour, depth, T0 = tiny_frame(scene, 0)
    kf = dfslam.make_keyframe(colour, depth, T0, scene.depth_scale)
    gen = torch.Generator().manual_seed(0)
    dfslam.map_window(model, cfg, scene.K, [kf], gen, iters=100, n_fixed=1)
    return scene, cfg, model


def displaced_start(gt):
    """frame 0's true pose moved 1.5 cm and 1.2 degrees: where the LM tests start."""
    xi = torch.tensor([0.01, -0.008, 0.008, 0.015, -0.015, 0.01])
    return gt @ lm_tracker.se3_exp(xi)


def test_levenberg_marquardt_returns_to_the_true_pose_from_1_5_cm_off(frame0_map, spy):
    """On a map fitted to frame 0 at its true pose: from 1.5 cm and 1.4 degrees off, within
    1 mm and 0.1 degrees in 5 steps, where Adam's 12 (the tiny scene's) stay 10 x further;
    the same pixels and samples every step, and the loss returned is Eq. (11) at the pose."""
    scene, cfg, model = frame0_map
    colour, depth, gt = tiny_frame(scene, 0)
    start = displaced_start(gt)
    lm = lm_tracker.LMConfig(lm_iters=5)
    calls = spy("linearise", module=lm_tracker)
    T, loss, steps = lm_tracker.track_lm(model, cfg, lm, scene.K, colour, depth, start,
                                         torch.Generator(), lm.lm_iters)
    calls = list(calls)  # the tracker's calls, not this test's below
    truth = gt.double().numpy()
    trans_cm, rot_deg = figures.pose_error(T.double().numpy(), truth)
    assert trans_cm < 0.1
    assert rot_deg < 0.1
    assert is_rotation(T[:3, :3])

    assert 2 <= len(calls) <= 6  # the start, then one a step
    assert steps == len(calls) - 1  # the steps it says it took
    first = calls[0]
    fixed = [first[name] for name in ("uv", "T", "z_vals", "rgb_m", "depth_m", "noise")]
    at_start = lm_tracker.linearise(model, cfg, scene.K, *fixed)
    masks = (at_start.seen, at_start.geo)  # the rays the start pose saw
    fixed[1] = T  # the pose returned
    again = lm_tracker.linearise(model, cfg, scene.K, *fixed, masks)
    assert again.residuals().square().sum().item() == pytest.approx(loss, rel=1e-4)
    for c in calls[1:]:  # the same pixels, samples and rays every step
        assert torch.equal(c["uv"], first["uv"])
        assert torch.equal(c["z_vals"], first["z_vals"])
        assert all(torch.equal(a, b) for a, b in zip(c["masks"], masks))

    adam = dataclasses.replace(cfg, track_iters=12)
    T_adam, _, _ = dfslam.track(model, adam, scene.K, colour, depth, start, torch.Generator())
    adam_cm, _ = figures.pose_error(T_adam.double().numpy(), truth)
    assert adam_cm > 10 * trans_cm


def test_levenberg_marquardt_refuses_a_step_that_raises_the_loss_and_stops_when_still(
        tiny_model, spy):
    """With no damping left to shrink a bad step, every refused one keeps the pose (and counts
    as a step); a step under lm_tol ends the frame."""
    scene, cfg, model = tiny_model
    colour, depth, gt = tiny_frame(scene, 0)
    start = displaced_start(gt)
    turn = torch.tensor([0.0, 0, 0, 0.3, 0, 0])  # 17 degrees
    spy("lm_step", lambda J, r, damping: turn, module=lm_tracker)
    lm = lm_tracker.LMConfig(lm_iters=3)
    T, loss, steps = lm_tracker.track_lm(model, cfg, lm, scene.K, colour, depth, start,
                                         torch.Generator(), 3)
    torch.testing.assert_close(T, start)
    assert steps == 3

    tiny_steps = spy("lm_step", lambda J, r, damping: torch.full((6,), 1e-6), module=lm_tracker)
    lm = lm_tracker.LMConfig(lm_iters=10, lm_tol=1e-5)
    _, _, steps = lm_tracker.track_lm(model, cfg, lm, scene.K, colour, depth, start,
                                      torch.Generator(), 10)
    assert len(tiny_steps) == steps == 1


def test_lm_step_solves_marquardts_damped_normal_equations():
    g = torch.Generator().manual_seed(0)
    J = torch.randn(50, 6, generator=g, dtype=torch.float64)
    r = torch.randn(50, generator=g, dtype=torch.float64)
    gauss_newton = torch.linalg.lstsq(J, -r[:, None]).solution[:, 0]
    torch.testing.assert_close(lm_tracker.lm_step(J, r, 0.0), gauss_newton)
    H = J.T @ J
    step = lm_tracker.lm_step(J, r, 2.0)
    torch.testing.assert_close((H + 2.0 * torch.diag(H.diagonal())) @ step, -J.T @ r)


def test_levenberg_marquardts_damping_starts_at_lm_damping_and_moves_tenfold(frame0_map, spy):
    """lm_damping first; then a tenth of it after a kept step, ten times it after a refused
    one (lm_tol 0: every step is taken, near the minimum some are refused)."""
    scene, cfg, model = frame0_map
    colour, depth, gt = tiny_frame(scene, 0)
    lm = lm_tracker.LMConfig(lm_tol=0.0)
    solves = spy("lm_step", module=lm_tracker)
    steps = lm_tracker.lm_steps(model, cfg, lm, scene.K, colour, depth, displaced_start(gt),
                                torch.Generator(), 10)
    poses = [T.clone() for T, _ in steps]
    dampings = [c["damping"] for c in solves]
    assert dampings[0] == lm.lm_damping
    kept = [not torch.equal(a, b) for a, b in zip(poses, poses[1:])]
    assert any(kept)
    assert not all(kept)
    for k in range(len(dampings) - 1):
        factor = 0.1 if kept[k] else 10.0
        assert dampings[k + 1] == pytest.approx(dampings[k] * factor, rel=1e-12), k


def test_levenberg_marquardt_draws_pixels_clear_of_the_border_too(tiny_model, spy):
    """track_edge holds for our tracker as for Adam; a frame without depth keeps its guess."""
    scene, cfg, model = tiny_model
    colour, depth, T = tiny_frame(scene, 2)
    g = torch.Generator().manual_seed(0)
    calls = spy("linearise", module=lm_tracker)
    edge = dataclasses.replace(cfg, track_edge=12)
    lm = lm_tracker.LMConfig()
    lm_tracker.track_lm(model, edge, lm, scene.K, colour, depth, T, g, 3)
    assert_clear_of_the_border(calls, scene, 12)
    calls.clear()
    blank = torch.zeros_like(depth)
    assert lm_tracker.track_lm(model, edge, lm, scene.K, colour, blank, T, g, 3) == (T, None, 0)
    assert not calls


@pytest.mark.parametrize("tracker", ["lm", "adam"])
def test_pixel_candidates_are_sized_by_the_valid_share_clear_of_the_border(tiny_model, spy,
                                                                           tracker):
    """The share of valid depth that sample_pixels sizes its candidates by is the share inside
    the tracked region, not over the whole image, border included (both trackers)."""
    scene, cfg, model = tiny_model
    colour, depth, gt = tiny_frame(scene, 3)
    H, W = depth.shape
    e = cfg.track_edge // cfg.downscale
    depth = depth.clone()
    depth[e:H // 2] = 0  # the inner region's upper half has no depth, the border keeps it
    inner = (depth[e:H - e, e:W - e] > 0).float().mean().item()
    whole = (depth > 0).float().mean().item()
    assert abs(inner - whole) > 0.05
    calls = spy("sample_pixels")
    track = lm_tracker.make_tracker(lm_tracker.LMConfig(tracker=tracker, lm_iters=1))
    one = dataclasses.replace(cfg, track_iters=1)
    track(model, one, scene.K, colour, depth, gt, torch.Generator(), 4)
    assert calls[0]["valid_frac"] == pytest.approx(inner)


def test_lm_step_refuses_what_it_cannot_solve_and_leaves_a_dead_component_still():
    """No residual moves with the twist (no ray seen): None, not an exception, at any damping.
    A column of zeros (a component nothing depends on): no step along it, the rest solved."""
    r = torch.ones(50, dtype=torch.float64)
    for damping in (0.0, 1e-3, 10.0):
        assert lm_tracker.lm_step(torch.zeros(50, 6, dtype=torch.float64), r, damping) is None

    g = torch.Generator().manual_seed(0)
    J = torch.randn(50, 6, generator=g, dtype=torch.float64)
    r = torch.randn(50, generator=g, dtype=torch.float64)
    J[:, 2] = 0
    step = lm_tracker.lm_step(J, r, 1e-3)
    assert step[2] == 0
    live = [0, 1, 3, 4, 5]
    H = J[:, live].T @ J[:, live]
    damped = H + 1e-3 * torch.diag(H.diagonal())
    expected = torch.linalg.solve(damped, -J[:, live].T @ r)
    torch.testing.assert_close(step[live], expected)


def test_a_step_past_the_trust_region_is_shortened_as_a_whole():
    short = torch.tensor([0.01, 0.0, 0.0, 0.0, 0.02, 0.0])
    assert torch.equal(lm_tracker.shortened(short, 0.05, 0.0873), short)  # inside: as it is
    long = torch.tensor([0.3, 0.0, -0.4, 0.0, 0.02, 0.0])  # 50 cm, 1.1 degrees
    step = lm_tracker.shortened(long, 0.05, 0.0873)
    assert step[:3].norm().item() == pytest.approx(0.05)
    torch.testing.assert_close(step / step.norm(), long / long.norm())  # the same direction
    turn = torch.tensor([0.0, 0.01, 0.0, 0.0, 0.0, 0.5])  # 29 degrees
    assert lm_tracker.shortened(turn, 0.05, 0.0873)[3:].norm().item() == pytest.approx(0.0873)


def test_a_trials_rays_in_bound_count_only_the_start_pose_seen_ones(frame0_map, spy):
    """The start sees half its rays; a trial that loses all of them from the bound but brings
    in the other half is refused, though as many rays are in bound as before (and the step
    lowers the loss: without the trial's loss of rays, the same step is kept)."""
    scene, cfg, model = frame0_map
    colour, depth, gt = tiny_frame(scene, 0)
    start = displaced_start(gt)
    lm = lm_tracker.LMConfig(lm_iters=1)
    real = inspect.unwrap(lm_tracker.linearise)
    swap = {"on": True}

    def half_seen(model, cfg, K, uv, T, z_vals, rgb_m, depth_m, noise, masks=None):
        first = torch.arange(len(uv)) < len(uv) // 2
        if masks is None:  # the start: only the first half is seen
            found = real(model, cfg, K, uv, T, z_vals, rgb_m, depth_m, noise)
            masks = (found.seen & first, found.geo & first)
            return real(model, cfg, K, uv, T, z_vals, rgb_m, depth_m, noise, masks)
        lin = real(model, cfg, K, uv, T, z_vals, rgb_m, depth_m, noise, masks)
        if swap["on"]:  # the trial: the seen half leaves the bound, the other comes in
            lin = lin._replace(inside=~first)
        return lin

    spy("linearise", half_seen, module=lm_tracker)
    T, _, _ = lm_tracker.track_lm(model, cfg, lm, scene.K, colour, depth, start,
                                  torch.Generator(), 1)
    torch.testing.assert_close(T, start)  # refused
    swap["on"] = False
    T, _, _ = lm_tracker.track_lm(model, cfg, lm, scene.K, colour, depth, start,
                                  torch.Generator(), 1)
    assert not torch.equal(T, start)  # the same step, its rays in bound: kept


def test_after_a_kept_step_the_next_is_solved_on_the_jacobian_at_the_new_pose(frame0_map,
                                                                              spy):
    """The Jacobian is made at the start, and again only after a kept step, from that step's
    own linearisation; a refused step's next solve reuses the one it had."""
    scene, cfg, model = frame0_map
    colour, depth, gt = tiny_frame(scene, 0)
    lm = lm_tracker.LMConfig(lm_tol=0.0)
    real = inspect.unwrap(lm_tracker.linearise)
    made = []

    def recording(*args, **kwargs):
        made.append(real(*args, **kwargs))
        return made[-1]
    spy("linearise", recording, module=lm_tracker)
    used = spy("jacobian", module=lm_tracker)
    steps = lm_tracker.lm_steps(model, cfg, lm, scene.K, colour, depth, displaced_start(gt),
                                torch.Generator(), 5)
    poses = [T.clone() for T, _ in steps]
    kept = [not torch.equal(a, b) for a, b in zip(poses, poses[1:])]  # step 1, 2, ...
    assert kept[0]
    expected = [made[0]]
    for k in range(len(kept) - 1):  # a next step follows step k + 1
        if kept[k]:
            expected.append(made[k + 1])
    given = [c["lin"] for c in used]
    assert len(given) == len(expected)
    assert all(a is b for a, b in zip(given, expected))  # the very linearisations


def test_a_step_without_a_solution_raises_the_damping_and_a_later_step_still_solves(
        frame0_map, spy):
    scene, cfg, model = frame0_map
    colour, depth, gt = tiny_frame(scene, 0)
    start = displaced_start(gt)
    lm = lm_tracker.LMConfig(lm_tol=0.0)
    real = inspect.unwrap(lm_tracker.lm_step)
    answers = iter([None])

    def first_unsolved(J, r, damping):
        return next(answers, real(J, r, damping))
    solves = spy("lm_step", first_unsolved, module=lm_tracker)
    steps = lm_tracker.lm_steps(model, cfg, lm, scene.K, colour, depth, start,
                                torch.Generator(), 3)
    poses = [T.clone() for T, _ in steps]
    assert len(poses) == 4  # the start and three steps: the frame went on
    torch.testing.assert_close(poses[1], start)  # the unsolved step moved nothing
    dampings = [c["damping"] for c in solves]
    assert dampings[1] == pytest.approx(10 * dampings[0], rel=1e-12)
    assert not torch.equal(poses[2], start)  # the next one solved, and was kept


def test_levenberg_marquardt_keeps_no_step_that_looks_away_from_the_map(tiny_model, spy):
    """A step kept must leave lm_keep_seen of the start's seen rays inside the bound: asking
    for more than all of them refuses every step, and a step past the trust region is taken
    shortened to it."""
    scene, cfg, model = tiny_model
    colour, depth, gt = tiny_frame(scene, 0)
    start = displaced_start(gt)
    lm = lm_tracker.LMConfig(lm_iters=3)

    def track(lm, iters=3):
        return lm_tracker.track_lm(model, cfg, lm, scene.K, colour, depth, start,
                                   torch.Generator(), iters)[0]
    assert not torch.equal(track(lm), start)
    torch.testing.assert_close(track(dataclasses.replace(lm, lm_keep_seen=1.01)), start)

    leap = torch.tensor([0.0, 0.0, 2.0, 0.0, 0.0, 0.0])  # 2 m forward
    spy("lm_step", lambda J, r, damping: leap, module=lm_tracker)
    trials = spy("linearise", module=lm_tracker)
    track(lm, iters=1)
    moved_by = (trials[1]["T"][:3, 3] - start[:3, 3]).norm().item()  # the trial pose's move
    assert moved_by == pytest.approx(lm.lm_max_trans, rel=1e-3)


def test_levenberg_marquardt_keeps_the_guess_without_a_loss_where_nothing_is_seen(tiny_model):
    """A frame 10 m aside sees nothing inside the bound: the guess, no loss, no step."""
    scene, cfg, model = tiny_model
    colour, depth, gt = tiny_frame(scene, 2)
    away = gt.clone()
    away[:3, 3] += torch.tensor([10.0, 0.0, 0.0])
    lm = lm_tracker.LMConfig()
    tracked = lm_tracker.track_lm(model, cfg, lm, scene.K, colour, depth, away,
                                  torch.Generator(), 3)
    assert tracked == (away, None, 0)


def test_depth_noise_weighs_levenberg_marquardts_rays_and_none_of_adams(tiny_model, spy):
    """lm's depth_noise reaches each weighting of LM's residuals; the Adam make_tracker runs
    is dfslam.track on the paper's loss, which weighs no ray."""
    scene, cfg, model = tiny_model
    calls = spy("noise_weights", module=lm_tracker)
    colour, depth, T = tiny_frame(scene, 2)
    g = torch.Generator().manual_seed(0)
    lm = lm_tracker.LMConfig(depth_noise=KINECT, lm_iters=1)
    lm_tracker.make_tracker(lm)(model, cfg, scene.K, colour, depth, T, g, 4)
    assert calls
    assert all(c["noise"] == KINECT for c in calls)

    calls.clear()
    losses = spy("frame_loss")
    adam = dataclasses.replace(lm, tracker="adam")
    one = dataclasses.replace(cfg, track_iters=1)
    lm_tracker.make_tracker(adam)(model, one, scene.K, colour, depth, T, g, 4)
    assert not calls
    assert len(losses) == 1  # the paper's loss, once an iteration


def test_frames_without_a_tracked_velocity_prior_can_be_tracked_longer(spy):
    """Frames 1..warmup_frames take warmup_factor x the iterations: Adam's track_iters (its
    frames through dfslam.track) or lm_iters; warmup_frames 0 (the default) is the paper's
    fixed count."""
    expected = {
        3: [50, 50, 50, 10, 10, 10],
        1: [50, 10, 10, 10, 10, 10],
        0: [10, 10, 10, 10, 10, 10],  # the paper
    }
    for warmup, expect in expected.items():
        lm = lm_tracker.LMConfig(tracker="adam", warmup_frames=warmup, warmup_factor=5)
        tracker = lm_tracker.make_tracker(lm)
        _, tracked, _ = fake_slam(spy, 7, tracker=tracker, track_iters=10)
        assert [c["cfg"].track_iters for c in tracked] == expect

    def fake(model, cfg, lm, K, colour, depth, T_init, gen, iters):
        return T_init, 0.0, iters
    steps = spy("track_lm", fake, module=lm_tracker)
    lm = lm_tracker.LMConfig(lm_iters=2, warmup_frames=3, warmup_factor=5)
    _, tracked, _ = fake_slam(spy, 7, tracker=lm_tracker.make_tracker(lm))
    assert [c["iters"] for c in steps] == [10, 10, 10, 2, 2, 2]
    assert not tracked  # no frame through dfslam.track


def test_our_settings_come_from_scene_jsons_tools_and_a_flag_overrides_them(tmp_path):
    tools = {"lm_tracker": {"lm_iters": 4, "depth_noise": list(KINECT)}}
    scene = dfslam.load_scene(str(copy_tiny(tmp_path / "s", 3, tiny_meta(tools=tools))))
    ours = lm_tracker.LMConfig(lm_iters=4, depth_noise=KINECT)
    assert lm_tracker.settings(scene, {}) == ours
    assert lm_tracker.settings(scene, {"lm_iters": 2}) == dataclasses.replace(ours, lm_iters=2)
    assert lm_tracker.settings(dfslam.load_scene(TINY), {}) == lm_tracker.LMConfig()
    wrong = scene._replace(tools={"lm_tracker": {"lm_iter": 4}})
    with pytest.raises(dfslam.InputError, match=r"settings: unknown key\(s\) \['lm_iter'\]"):
        lm_tracker.settings(wrong, {})


def test_the_lm_command_writes_what_dfslams_writes_and_its_settings_in_config_json(
        spy, tmp_path, capsys):
    """data/lm_tracker.py: dfslam.py's loop and outputs, frames 1 and 2 tracked by
    Levenberg-Marquardt at --lm-iters; config.json the same Config, with our settings under
    its "tools"."""
    flags = ["--scene", TINY, "--frames", "3", "--map-iters-first", "5", "--map-iters", "1",
             "--device", "cpu"]
    assert dfslam.main([*flags, "--out", str(tmp_path / "paper")]) == 0
    steps = spy("track_lm", module=lm_tracker)
    assert lm_tracker.main([*flags, "--out", str(tmp_path / "ours"), "--lm-iters", "2"]) == 0
    assert [c["iters"] for c in steps] == [2, 2]
    assert "ATE RMSE" in capsys.readouterr().out
    assert sorted(os.listdir(tmp_path / "ours")) == sorted(os.listdir(tmp_path / "paper"))

    def written(run, name):
        return json.load(open(tmp_path / run / name))
    assert written("ours", "metrics.json").keys() == written("paper", "metrics.json").keys()
    paper = written("paper", "config.json")
    ours = written("ours", "config.json")
    lm = dataclasses.asdict(lm_tracker.LMConfig(lm_iters=2))
    assert ours.pop("tools") == {"lm_tracker": json.loads(json.dumps(lm))}
    assert paper.pop("tools") == {}
    assert ours == paper


def help_of(main, capsys):
    """What a tool's --help prints (it exits 0)."""
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    return capsys.readouterr().out


def test_the_lm_commands_help_lists_every_flag_of_dfslams_and_ours(capsys):
    text = help_of(lm_tracker.main, capsys)
    for cls in (dfslam.Config, lm_tracker.LMConfig):
        for f in dataclasses.fields(cls):
            assert "--" + f.name.replace("_", "-") in text, f.name
    assert "ours: tracking (data/lm_tracker.py)" in text  # LMConfig's section, its group


# ---- ours, composed (data/ours.py) ----------------------------------------------------------
@pytest.mark.parametrize("holes", [True, False])
def test_every_mapping_call_takes_the_mappers_holes_and_tracking_never_sees_them(spy, holes):
    """dfslam.slam with ours's mapper: every mapping call's frame_loss (frame 0's, the windows)
    gets map_holes; tracking's always holes=False. The default mapper is the paper's (True)."""
    assert inspect.signature(dfslam.slam).parameters["mapper"].default is dfslam.map_keyframe
    assert inspect.signature(dfslam.map_keyframe).parameters["holes"].default is True
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config({**scene.config, "map_iters_first": 2, "map_iters": 1,
                            "track_iters": 1, "map_every": 2, "device": "cpu"})
    scene = dfslam.prepare_scene(scene, cfg)
    calls = spy("frame_loss")
    windows = spy("map_window")
    mapper = ours.mapper(ours.OursConfig(map_holes=holes))
    cpu = torch.device("cpu")
    model = dfslam.scene_model(cfg, scene.bound, cpu)
    frames = dfslam.device_frames(scene, list(range(5)), cpu)
    T0 = torch.tensor(scene.poses[0], dtype=torch.float32)
    steps = dfslam.slam(model, cfg, scene.K, frames, T0, torch.Generator().manual_seed(0),
                        n_frames=5, depth_scale=scene.depth_scale, mapper=mapper)
    assert len(list(steps)) == 5
    mapping = [c for c in calls if c["weights"] == cfg.map_weights]
    tracking = [c for c in calls if c["weights"] == cfg.track_weights]
    assert [len(w["frames"]) for w in windows] == [1, 2, 3]  # frames 0, 2, 4
    assert len(mapping) == 2 + 1 + 1
    assert len(tracking) == 4
    assert all(c["holes"] is holes for c in mapping)
    assert all(not c.get("holes", False) for c in tracking)


def test_mapping_without_holes_leaves_rays_without_depth_out_of_every_term(tiny_model):
    """frame_loss with holes=False: what a ray without depth measured (its colour) changes no
    term; with holes=True it changes the colour term, Eq. (7), and that one only."""
    scene, cfg, model = tiny_model
    colour, depth, T = tiny_frame(scene, 2)
    g = torch.Generator().manual_seed(3)
    uv = dfslam.sample_pixels(torch.ones_like(depth, dtype=torch.bool)[None], 400, 1.0, g)[0]
    u, v = uv.unbind(-1)
    depth_m = depth[v, u].clone()
    depth_m[::3] = 0  # a third of the rays without depth
    rgb_m = colour[v, u].float() / 255
    other = rgb_m.clone()
    other[::3] = 1 - other[::3]  # their colours changed

    def terms(measured, holes):
        c2w = T.expand(len(uv), 4, 4)
        _, parts = dfslam.frame_loss(model, cfg, scene.K, uv, c2w, measured, depth_m,
                                     torch.Generator().manual_seed(5), weights=cfg.map_weights,
                                     outlier=float("inf"), holes=holes)
        return parts

    assert terms(rgb_m, False) == terms(other, False)
    holed = terms(rgb_m, True)
    changed = terms(other, True)
    assert holed.colour != changed.colour
    assert holed._replace(colour=0) == changed._replace(colour=0)


def tiny_depths():
    """data/tiny's depth images, as stored (F, H, W)."""
    files = sorted(f for f in os.listdir(os.path.join(TINY, "results")) if f.startswith("depth"))
    return np.stack([iio.imread(os.path.join(TINY, "results", f)) for f in files])


def test_the_ours_command_is_lm_tracking_with_the_hidden_decoder_and_says_so_in_config_json(
        spy, tmp_path, capsys):
    """data/ours.py: data/lm_tracker.py's run with --geo-hidden 64, the same bytes; config.json
    holds that Config and both tools' settings; --map-holes false reaches every mapping call
    (on tiny, whose every pixel has a depth, the same bytes); scene.json's geo_hidden and the
    flag win over ours's default."""
    flags = ["--scene", TINY, "--frames", "5", "--map-iters-first", "5", "--map-iters", "1",
             "--device", "cpu", "--lm-iters", "2"]
    hidden = ["--out", str(tmp_path / "lm"), "--geo-hidden", "64"]
    assert lm_tracker.main([*flags, *hidden]) == 0
    steps = spy("track_lm", module=lm_tracker)
    assert ours.main([*flags, "--out", str(tmp_path / "ours")]) == 0
    assert [c["iters"] for c in steps] == [2] * 4
    assert "ATE RMSE" in capsys.readouterr().out

    def written(run, name):
        return open(tmp_path / run / name).read()
    assert written("ours", "traj_est.txt") == written("lm", "traj_est.txt")
    config = json.loads(written("ours", "config.json"))
    assert config["geo_hidden"] == 64
    assert config["tools"]["ours"] == {"map_holes": True}
    assert config["tools"]["lm_tracker"]["lm_iters"] == 2

    windows = spy("map_window")
    no_holes = ["--out", str(tmp_path / "no_holes"), "--map-holes", "false"]
    assert ours.main([*flags, *no_holes]) == 0
    assert windows and all(c["holes"] is False for c in windows)
    assert (tiny_depths() == 0).sum() == 0
    assert written("no_holes", "traj_est.txt") == written("lm", "traj_est.txt")

    assert ours.main([*flags, "--out", str(tmp_path / "linear"), "--geo-hidden", "0"]) == 0
    linear = json.loads(written("linear", "config.json"))
    assert linear["geo_hidden"] == 0
    linear_config = {**tiny_meta()["config"], "geo_hidden": 0}
    scene = copy_tiny(tmp_path / "s", 5, tiny_meta(config=linear_config))
    assert ours.main([*flags[2:], "--scene", str(scene), "--out", str(tmp_path / "sj")]) == 0
    assert written("sj", "traj_est.txt") == written("linear", "traj_est.txt")


def test_the_ours_command_takes_scene_json_tools_lists_every_flag_and_refuses_bad_input(
        tmp_path, capsys):
    """scene.json's tools "ours" sets map_holes (a flag overrides it); --help lists every flag
    of the three settings; an unknown key, or a map_holes that is not a bool, exits 2 with one
    line naming the file."""
    text = help_of(ours.main, capsys)
    for cls in (dfslam.Config, lm_tracker.LMConfig, ours.OursConfig):
        for f in dataclasses.fields(cls):
            assert "--" + f.name.replace("_", "-") in text, f.name
    scene = dfslam.load_scene(TINY)._replace(tools={"ours": {"map_holes": True}})
    assert ours.lm_tracker.tool_settings(ours.OursConfig, "ours", scene, {}).map_holes
    flag = ours.lm_tracker.tool_settings(ours.OursConfig, "ours", scene, {"map_holes": False})
    assert not flag.map_holes
    bad = str(copy_tiny(tmp_path / "s", 3, tiny_meta(tools={"ours": {"holes": 1}})))
    assert ours.main(["--scene", bad, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "ours's settings: unknown key(s) ['holes']" in err
    assert len(err.splitlines()) == 1
    text = str(copy_tiny(tmp_path / "t", 3, tiny_meta(tools={"ours": {"map_holes": "false"}})))
    assert ours.main(["--scene", text, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "ours's map_holes is true or false" in err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args,message", [
    (["--scene", TINY, "--tracker", "sgd"], "tracker is 'adam' or 'lm', not 'sgd'"),
    (["--scene", TINY, "--depth-noise", "0", "0.0019", "0.4"], "D - c)^2, a > 0"),
    (["--scene", TINY, "--depth-noise", "-0.001", "0.0019", "0.4"], "D - c)^2, a > 0"),
    (["--scene", os.path.join(TINY, "missing")], "no such folder"),
])
def test_the_lm_command_exits_2_with_one_line_naming_bad_input(tmp_path, capsys, args,
                                                                message):
    """An unknown tracker; a depth-noise floor a <= 0, which makes a weight 1 / sigma^2
    infinite (or negative); a scene not there: nothing run, nothing passed off as a run."""
    assert lm_tracker.main([*args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o" / "config.json").exists()


@pytest.mark.parametrize("flag,in_scene", [
    (["0.001", "0.002"], None),
    (["0.001", "0.002", "0.4", "1"], None),
    (None, [0.001, 0.002]),
    (None, 0.001),
    (None, "0.001 0.002 0.4"),
    (None, [0.001, "0.002", 0.4]),
])
def test_a_depth_noise_not_three_numbers_exits_2_with_one_line_and_writes_nothing(
        tmp_path, capsys, flag, in_scene):
    """From --depth-noise or from scene.json's tools: two numbers, four, one, a string, a list
    holding a string. One line naming it, and no output folder."""
    scene = TINY
    if in_scene is not None:
        tools = {"lm_tracker": {"depth_noise": in_scene}}
        scene = str(copy_tiny(tmp_path / "s", 3, tiny_meta(tools=tools)))
    args = ["--scene", scene, "--out", str(tmp_path / "o")]
    if flag is not None:
        args += ["--depth-noise", *flag]
    assert lm_tracker.main(args) == 2
    err = capsys.readouterr().err
    assert "depth_noise is three numbers a b c" in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


# ---- data/blend.py: a trajectory from the refined keyframes (ours) ---------------------------
def random_poses(rng, n):
    """n random rigid motions (n, 4, 4), numpy."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(n, 3))
    return poses


def test_the_blend_holds_the_refined_keyframes_and_carries_the_frames_between():
    rng = np.random.default_rng(0)
    tracked = random_poses(rng, 10)
    refined = dict(zip((2, 6, 8), random_poses(rng, 3)))
    final = blend.blended_trajectory(tracked, refined)
    for n in (2, 6, 8):
        np.testing.assert_array_equal(final[n], refined[n])
    np.testing.assert_array_equal(final[:2], tracked[:2])  # before any keyframe: as tracked
    before = np.linalg.inv(tracked[8]) @ tracked[9]
    after = np.linalg.inv(final[8]) @ final[9]
    np.testing.assert_allclose(after, before, atol=1e-12)  # after the last: moved with it
    unmoved = {n: tracked[n] for n in (2, 6, 8)}
    np.testing.assert_allclose(blend.blended_trajectory(tracked, unmoved), tracked, atol=1e-12)

    # All keyframes moved by one rigid motion: every frame moves by it.
    motion = random_poses(rng, 1)[0]
    moved = {n: motion @ tracked[n] for n in (2, 6, 8)}
    np.testing.assert_allclose(blend.blended_trajectory(tracked, moved)[2:],
                               motion @ tracked[2:], atol=1e-9)  # from the first keyframe on

    # Keyframe 2 kept, keyframe 6 shifted by d: frames 3, 4, 5 shift by 1/4, 2/4, 3/4 of d.
    d = np.array([0.4, -0.2, 0.1])
    shifted = {n: tracked[n].copy() for n in (2, 6, 8)}
    shifted[6][:3, 3] += d
    final = blend.blended_trajectory(tracked, shifted)
    for n in (3, 4, 5):
        np.testing.assert_allclose(final[n][:3, :3], tracked[n][:3, :3], atol=1e-12)
        carried = tracked[n][:3, 3] + (n - 2) / 4 * d
        np.testing.assert_allclose(final[n][:3, 3], carried, atol=1e-12)


def test_blending_two_poses_moves_along_the_line_and_turns_along_the_shortest_arc():
    rng = np.random.default_rng(1)
    A, B = random_poses(rng, 2)
    np.testing.assert_allclose(blend.blend_poses(A, B, 0.0), A, atol=1e-12)
    np.testing.assert_allclose(blend.blend_poses(A, B, 1.0), B, atol=1e-9)
    C = blend.blend_poses(A, B, 0.3)
    between = 0.7 * A[:3, 3] + 0.3 * B[:3, 3]
    np.testing.assert_allclose(C[:3, 3], between, atol=1e-12)
    angle = Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).magnitude()
    to_a = Rotation.from_matrix(A[:3, :3].T @ C[:3, :3]).magnitude()
    to_b = Rotation.from_matrix(C[:3, :3].T @ B[:3, :3]).magnitude()
    assert to_a == pytest.approx(0.3 * angle)
    assert to_b == pytest.approx(0.7 * angle)  # on the arc: the two parts sum to the whole
    np.testing.assert_allclose(C[3], [0, 0, 0, 1])


def test_blend_reads_the_keyframes_refined_poses_from_map_pt_and_writes_traj_blend(spy,
                                                                                  tmp_path,
                                                                                  capsys):
    """map.pt holds the keyframes' poses as the last window left them; blend_run's
    traj_blend.txt is blended_trajectory of those and the poses as tracked (frame 1 half-way
    between its keyframes' corrections), its ATE into metrics.json beside the run's."""
    scene, cfg, gt, moved = three_tiny_frames()

    def loop(model, cfg, K, frames, T0, gen, *, n_frames, depth_scale, tracker, mapper):
        yield dfslam.Step(gt[0], None, 0.1, 0.0, 0.0, {0: gt[0]})
        yield dfslam.Step(gt[1], 0.1, None, 0.0, 0.0)
        yield dfslam.Step(gt[2], 0.1, 0.1, 0.0, 0.0, {0: moved, 2: gt[2]})
    spy("slam", loop)
    run = dfslam.run_and_save(cfg, scene, str(tmp_path))
    tracked, keyframes = blend.read_keyframes(str(tmp_path))
    np.testing.assert_allclose(tracked, scene.poses[:3], atol=1e-6)
    assert sorted(keyframes) == [0, 2]
    np.testing.assert_allclose(keyframes[0], moved.double().numpy())

    metrics = blend.blend_run(str(tmp_path))
    written = np.loadtxt(tmp_path / "traj_blend.txt")[:, 1:4]
    expected = blend.blended_trajectory(tracked, keyframes)[:, :3, 3]
    np.testing.assert_allclose(written, expected, atol=1e-6)
    np.testing.assert_allclose(written[1], scene.poses[1, :3, 3] + 0.005, atol=1e-6)
    blend_ate = dfslam.ate(written, scene.poses[:3, :3, 3])["ate_rmse_cm"]
    assert metrics["blend_ate_rmse_cm"] == pytest.approx(blend_ate, abs=1e-4)
    assert metrics == json.load(open(tmp_path / "metrics.json"))
    assert {**run, **metrics} == metrics  # the run's numbers stay
    assert blend.main([str(tmp_path)]) == 0
    assert "cm blended" in capsys.readouterr().out


# ---- data/reconstruct.py: mesh, culling, PLY, re-rendered views ------------------------------
TRIANGLE = np.array([  # a 10 cm triangle at the origin, in z = 0
    [0, 0, 0],
    [0.1, 0, 0],
    [0, 0.1, 0],
])


class Sphere(torch.nn.Module):
    """An analytic SDF standing in for SceneModel: a sphere, coloured by position."""

    def __init__(self, centre, radius):
        super().__init__()
        self.centre = torch.nn.Parameter(torch.tensor(centre))
        self.radius = radius
        self.app = torch.nn.Identity()
        self.color_decoder = torch.nn.Sigmoid()

    def sdf(self, x):
        return (x - self.centre).norm(dim=-1) - self.radius


def test_surface_samples_are_drawn_by_area_not_a_triangle_at_random():
    """Two triangles of areas 1 and 9: a tenth of the samples land on the small one (a triangle
    drawn at random would give half), spread evenly over each (their mean: its centroid)."""
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0],
                      [5, 0, 0], [8, 0, 0], [5, 3, 0]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    points = evaluate.sample_surface(verts, faces, 40_000, 0)
    small = points[:, 0] < 2
    assert abs(small.mean() - 0.1) < 0.01
    assert np.allclose(points[small].mean(0), [1 / 3, 1 / 3, 0], atol=0.01)
    assert np.allclose(points[~small].mean(0), [6, 1, 0], atol=0.02)


def test_mesh_of_an_analytic_sphere_is_within_half_a_voxel():
    voxel = 0.05
    centre = np.array([0.1, -0.05, 0.2])
    radius = 0.4
    bound = np.array([[-0.6, 0.8], [-0.7, 0.6], [-0.5, 0.9]])
    sphere = Sphere(centre.tolist(), radius)
    verts, faces, rgb = reconstruct.extract_mesh(sphere, bound, voxel, 4096)
    on_mesh = evaluate.sample_surface(verts, faces, 50_000, 0)
    accuracy = np.abs(np.linalg.norm(on_mesh - centre, axis=1) - radius).mean()
    assert accuracy < voxel / 2
    d = np.random.default_rng(1).normal(size=(20_000, 3))
    on_sphere = centre + radius * d / np.linalg.norm(d, axis=1, keepdims=True)
    assert cKDTree(on_mesh).query(on_sphere)[0].mean() < voxel / 2  # completion
    a, b, c = (verts[faces[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    from_centre = (a + b + c) / 3 - centre
    outward = (normal * from_centre).sum(1) > -1e-12
    assert outward.all()  # faces wind so their normals point into free space
    assert rgb.dtype == np.uint8
    assert rgb.shape == verts.shape


def test_culling_keeps_what_a_camera_saw_and_drops_the_rest():
    depth = np.full((48, 64), 2.0)  # a wall 2 m in front of the identity camera
    tri = TRIANGLE
    verts = np.concatenate([
        tri + [0, 0, 1.5],  # in view, in front of the wall: kept
        tri + [0, 0, -1.0],  # behind the camera: dropped
        tri + [0, 0, 2.5],  # hidden behind the wall by more than tr: dropped
        tri + [0, 0, 2.03],  # on the wall within tr: kept
    ])
    faces = np.arange(12).reshape(4, 3)
    used, kept = reconstruct.cull_unseen(verts, faces, [(np.eye(4), depth)], K_SMALL, tr=0.06)
    depths = verts[used][kept][:, 0, 2]
    assert np.allclose(depths, [1.5, 2.03])


def test_culling_reads_the_depth_at_the_projections_nearest_pixel():
    """A vertex projecting to (2.6, 1.4) reads pixel (3, 1), the nearest: seen there, where
    pixel (2, 1), the one truncation would read, has no depth."""
    depth = np.zeros((4, 6))
    depth[:, 3] = 2.0
    K = (10.0, 10.0, 0.0, 0.0)
    vertex = [2.6 * 2.0 / 10, 1.4 * 2.0 / 10, 2.0]
    verts = np.array([vertex] * 3)
    face = np.array([[0, 1, 2]])
    views = [(np.eye(4), depth)]
    used, kept = reconstruct.cull_unseen(verts, face, views, K, 0.06)
    assert len(kept) == 1
    depth[:, 3] = 0
    depth[:, 2] = 2.0  # now only the truncated pixel has depth: unseen
    used, kept = reconstruct.cull_unseen(verts, face, views, K, 0.06)
    assert len(kept) == 0


def test_culling_through_a_turned_camera():
    """A camera yawed 40 degrees: a triangle it sees is kept, one the unturned camera would see
    is dropped (R and R^T differ, so the projection must use the right one)."""
    depth = np.full((48, 64), 9.0)
    c2w = yawed(40, [0, 0, 0]).double().numpy()
    tri = TRIANGLE
    ahead = c2w[:3, :3] @ [0, 0, 2.0]  # 2 m along the turned optical axis
    mirror = c2w[:3, :3].T @ [0, 0, 2.0]  # where R^T would put it: 80 degrees off, outside
    verts = np.concatenate([tri + ahead, tri + mirror])
    faces = np.arange(6).reshape(2, 3)
    used, kept = reconstruct.cull_unseen(verts, faces, [(c2w, depth)], K_SMALL, tr=0.06)
    assert np.allclose(verts[used][kept].reshape(-1, 3), tri + ahead)


def write_other_ply(path):
    """Another writer's layout: double positions, float normals, uchar rgba, uint indices."""
    names = [*"xyz", "nx", "ny", "nz", "red", "green", "blue", "alpha"]
    types = ["double"] * 3 + ["float"] * 3 + ["uchar"] * 4
    numpy_types = {"double": "<f8", "float": "<f4", "uchar": "u1"}
    v = np.zeros(3, [(n, numpy_types[t]) for n, t in zip(names, types)])
    v["x"] = [0, 1, 0]
    v["y"] = [0, 0, 2]
    v["red"] = [10, 20, 30]
    f = np.zeros(1, [("n", "u1"), ("i", "<u4", 3)])
    f["n"] = 3
    f["i"] = [0, 1, 2]
    props = "".join(f"property {t} {n}\n" for t, n in zip(types, names))
    header = (f"ply\nformat binary_little_endian 1.0\ncomment other\nelement vertex 3\n"
              f"{props}element face 1\nproperty list uchar uint vertex_indices\nend_header\n")
    path.write_bytes(header.encode() + v.tobytes() + f.tobytes())


def test_ply_write_read_round_trip_and_other_binary_layouts(tmp_path):
    read_ply = reconstruct.read_ply
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(50, 3)).astype(np.float32)
    faces = rng.integers(0, 50, size=(80, 3))
    colours = rng.integers(0, 256, size=(50, 3)).astype(np.uint8)
    reconstruct.write_ply(tmp_path / "m.ply", verts, faces, colours)
    v, f, c = read_ply(tmp_path / "m.ply")
    assert (v == verts).all()
    assert (f == faces).all()
    assert (c == colours).all()
    reconstruct.write_ply(tmp_path / "plain.ply", verts, faces)  # no colours (mesh_gt.ply)
    v, f, c = read_ply(tmp_path / "plain.ply")
    assert (v == verts).all()
    assert (f == faces).all()
    assert c is None

    write_other_ply(tmp_path / "o.ply")
    v, f, c = read_ply(tmp_path / "o.ply")
    assert np.allclose(v, [
        [0, 0, 0],
        [1, 0, 0],
        [0, 2, 0],
    ])
    assert f.tolist() == [[0, 1, 2]]
    assert c[:, 0].tolist() == [10, 20, 30]

    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(dfslam.InputError, match="not a binary little-endian PLY"):
        read_ply(tmp_path / "a.ply")


def test_a_face_is_culled_only_when_no_vertex_of_its_was_seen():
    depth = np.full((48, 64), 2.0)
    seen = np.array([0.0, 0.0, 1.5])  # in front of the identity camera
    behind = np.array([0.0, 0.0, -1.0])  # behind it
    verts = np.stack([
        seen, behind + [0.1, 0, 0], behind + [0, 0.1, 0],  # one vertex seen: kept whole
        behind, behind + [0.2, 0, 0], behind + [0, 0.2, 0],  # none: dropped
    ])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    used, kept = reconstruct.cull_unseen(verts, faces, [(np.eye(4), depth)], K_SMALL, tr=0.06)
    assert used.tolist() == [0, 1, 2]
    assert kept.tolist() == [[0, 1, 2]]


class Grey(torch.nn.Module):
    """The colour decoder's stand-in: 0.5 for every vertex, 127.5 on 8 bits."""

    def forward(self, f):
        return torch.full_like(f, 0.5)


def test_mesh_vertex_colours_are_rounded_to_8_bits_not_truncated():
    sphere = Sphere([0.0, 0.0, 0.0], 0.3)
    sphere.color_decoder = Grey()
    bound = np.array([[-0.5, 0.5]] * 3)
    _, _, rgb = reconstruct.extract_mesh(sphere, bound, 0.1, 4096)
    assert len(rgb)
    assert (rgb == 128).all()


def test_psnr_is_minus_10_log10_of_the_mse_of_colours_in_0_1_and_depth_l1_in_cm(
        tmp_path, spy):
    """rerender_views, its rendering faked: colour off by 0.1 everywhere (MSE 0.01 -> 20 dB),
    depth off by 2 cm; pixels without depth count in neither, in a whole image (the view shown)
    or in a sample of pixels (the others)."""
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config(scene.config)
    scene = dfslam.prepare_scene(scene, cfg, log=quiet)
    ev = reconstruct.EvalConfig(eval_every=1, n_pictures=1, eval_pixels=500, render_chunk=99)

    def off(model, cfg, K, c2w, depth, gen, chunk):
        measured = (depth > 0)[..., None]
        colour = torch.where(measured, 0.5, 1.0).expand(*depth.shape, 3)  # 0.6 off: no depth
        return colour, torch.where(depth > 0, depth + 0.02, 5.0)  # 5 m where nothing measured

    def off_at(model, cfg, K, c2w, depth, v, u, gen, chunk):
        colour, d_hat = off(model, cfg, K, c2w, depth, gen, chunk)
        return colour[v, u], d_hat[v, u]

    read_frame = dfslam.read_frame

    def grey(scene, i):
        colour, depth = read_frame(scene, i)
        depth[:10] = 0  # no depth: left out
        return torch.full_like(colour, 0.4), depth
    whole = spy("render_image", off, module=reconstruct)
    rendered = spy("render_at", off_at, module=reconstruct)
    spy("read_frame", grey)
    ids = [0, 1]
    est = scene.poses[ids]
    model = torch.nn.Linear(1, 1)  # only its device is read
    metrics, pictures = reconstruct.rerender_views(model, cfg, ev, scene, ids, est, [0, 1],
                                                   shown={1})
    assert metrics["psnr_db"] == pytest.approx(20.0, abs=1e-4)
    assert metrics["depth_l1_cm"] == pytest.approx(2.0, abs=1e-4)
    assert list(pictures) == [1]  # the images of the view shown: input, rendering
    colour, rgb, _, _ = pictures[1]
    assert np.allclose(colour, 0.4)
    assert np.allclose(rgb[10:], 0.5)
    assert [len(c["u"]) for c in rendered] == [500]  # view 0, not shown: 500 pixels
    assert [c["chunk"] for c in rendered + whole] == [99, 99]  # render_chunk rays a batch

    # The views asked for (positions in ids), each at its own estimated pose.
    rendered.clear()
    ids = [0, 2, 4, 6, 8]
    reconstruct.rerender_views(model, cfg, ev, scene, ids, scene.poses[ids], [0, 2, 4])
    poses = [c["c2w"].double().numpy() for c in rendered]
    np.testing.assert_allclose(poses, scene.poses[[0, 4, 8]], atol=1e-6)


def test_a_view_is_scored_on_eval_pixels_of_its_pixels_with_depth_drawn_without_repeats():
    depth = torch.zeros(30, 40)
    depth[5:25, 10:30] = 1.0  # 400 pixels with depth
    gen = torch.Generator().manual_seed(0)
    v, u = reconstruct.scored_pixels(depth, 100, gen)
    assert len(u) == 100
    assert (depth[v, u] > 0).all()
    assert len(set(zip(v.tolist(), u.tolist()))) == 100  # no pixel twice
    raster = v * 40 + u
    assert (raster.diff() > 0).all()  # in raster order

    v2, u2 = reconstruct.scored_pixels(depth, 100, gen)
    assert not torch.equal(v2 * 40 + u2, raster)  # a fresh draw a view

    for n in (0, 400, 1000):  # 0, or at least as many as there are: every pixel with depth
        state = gen.get_state()
        v, u = reconstruct.scored_pixels(depth, n, gen)
        assert len(u) == 400
        assert torch.equal(depth[v, u], torch.ones(400))
        assert torch.equal(gen.get_state(), state)  # nothing drawn: the rendering's samples as before


EVAL_DEFAULTS = [
    ("mesh_voxel", 0.01, "authors"),  # Replica's marching-cubes spacing
    ("mesh_samples", 200_000, "NICE-SLAM"),
    ("comp_threshold", 0.05, "NICE-SLAM"),
    ("eval_pixels", 8192, "ours"),
]


@pytest.mark.parametrize("name,value,source", EVAL_DEFAULTS, ids=[r[0] for r in EVAL_DEFAULTS])
def test_the_evaluations_defaults_are_the_authors_and_the_fields_protocol(name, value, source):
    check_default(reconstruct.EvalConfig, name, value, source)


def test_map_pt_keeps_the_runs_config_and_keyframes_so_load_map_rebuilds_a_non_default_run(
        tmp_path):
    """map.pt: the map, the poses as tracked, the keyframes' frame numbers in order and their
    refined poses, and the run's own Config, from which load_map rebuilds the same field."""
    cfg = dataclasses.replace(small_cfg(), geo_hidden=64, basis_dims=(6, 6, 6),
                              basis_resos=(16, 24, 32), freq_bands=(2.0, 4.0, 8.0),
                              coeff_reso=8, shared_grids=True)
    bound = [[-1.0, 1.0], [-0.5, 0.5], [0.0, 2.0]]
    torch.manual_seed(0)
    model = dfslam.SceneModel(cfg, bound)
    rng = np.random.default_rng(0)
    tracked = random_poses(rng, 3)
    refined = random_poses(rng, 2)
    path = str(tmp_path / "map.pt")
    result = dfslam.Run({}, model, tracked, {2: refined[1], 0: refined[0]})
    dfslam.save_map(path, cfg, result)
    loaded, cfg2, poses = reconstruct.load_map(path)
    assert cfg2 == cfg
    assert np.array_equal(poses, tracked)
    x = torch.rand(20, 3) * 0.5
    with torch.no_grad():
        torch.testing.assert_close(loaded.sdf(x), model.sdf(x))
    saved = torch.load(path, weights_only=True)
    assert saved["keyframe_ids"].tolist() == [0, 2]
    assert np.array_equal(saved["keyframe_poses"].numpy(), refined)


# ---- data/figures.py: each equation at work, a view, the trajectory --------------------------
def test_the_trajectory_picture_looks_down_the_cameras_up_axis():
    """A camera turning in place (fr1/rpy) moves more in height than along one floor axis: the
    top view still shows the floor's two axes, the ones other than the cameras' up."""
    t = np.linspace(0, 2 * np.pi, 30)
    x = 0.02 * np.cos(t)
    y = 0.2 * np.sin(t)
    z = 1.5 + 0.1 * np.sin(3 * t)  # z is up
    gt = np.stack([x, y, z], 1)
    upright = np.tile(np.eye(4), (30, 1, 1))
    upright[:, :3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # looks along +y, image down is -z
    upright[:, :3, 3] = gt
    up = figures.up_axis(upright)
    assert up == 2
    fig = figures.draw_trajectory(gt + 0.01, gt, up)
    ax = fig.axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x [m]", "y [m]")
    np.testing.assert_allclose(ax.lines[0].get_xydata(), gt[:, :2])


def test_a_view_figure_shows_input_rendering_and_their_errors():
    H, W = 6, 8
    colour = np.full((H, W, 3), 0.5)
    rgb = colour.copy()
    rgb[0, 0] = 0.0  # one pixel off by 0.5
    depth = np.full((H, W), 2.0)
    depth[5, 7] = 0  # no depth: blank in the depth panels
    d_hat = depth + 0.03
    fig = figures.draw_view(colour, rgb, depth, d_hat, 0.06, frame=4)
    panels = [ax for ax in fig.axes if ax.images and ax.get_title()]
    shown = {ax.get_title(): ax.images[0] for ax in panels}
    assert len(shown) == 6
    error = shown["|colour error| (mean of R, G, B)"].get_array()
    assert error[0, 0] == pytest.approx(0.5)
    assert error[1, 1] == 0
    depth_error = shown["|depth error| [cm]"]
    assert np.ma.getdata(depth_error.get_array())[0, 0] == pytest.approx(3.0)
    assert np.isnan(np.ma.getdata(depth_error.get_array())[5, 7])
    assert depth_error.get_clim() == (0, pytest.approx(12.0))  # 2 tr in cm
    assert len(fig.axes) == 6 + 4  # four colour bars: errors and depths


def test_the_ray_figure_is_eq_2_to_4_of_the_samples_training_draws(tiny_model):
    """ray_profile's samples are those render_pixels draws with the same generator; its
    weights are sdf_to_weights of its s, alpha * transmittance, and sum as Eq. (3) says
    (1 - prod (1 - alpha), up to the 1e-10 guard); its bands are sample_masks'."""
    scene, cfg, model = tiny_model
    colour, depth, T = tiny_frame(scene, 0)
    u, v = figures.central_pixel(depth)
    assert depth[v, u] > 0
    g = torch.Generator().manual_seed(3)
    r = figures.ray_profile(model, cfg, scene.K, depth, T, (u, v), g)
    uv = torch.tensor([[u, v]], dtype=torch.float32)
    rays_o, rays_d = dfslam.pixel_rays(uv, scene.K, T[None])
    with torch.no_grad():
        _, d_hat, sdf, z = dfslam.render_pixels(model, cfg, rays_o, rays_d, depth[v, u][None],
                                                torch.Generator().manual_seed(3))
    assert np.array_equal(r.z, z[0].numpy())
    assert np.array_equal(r.sdf, sdf[0].numpy())
    weights = dfslam.sdf_to_weights(torch.tensor(r.sdf)[None], cfg.beta)[0].numpy()
    assert np.array_equal(r.weights, weights)
    assert np.allclose(r.weights, r.alpha * r.trans)
    assert r.trans[0] == 1
    assert r.weights.sum() == pytest.approx(1 - np.prod(1 - r.alpha), abs=1e-6)  # Eq. (3)
    assert r.depth == pytest.approx((r.weights * r.z).sum(), rel=1e-6)  # Eq. (4)
    assert r.depth == pytest.approx(d_hat.item(), rel=1e-6)
    nodes = dfslam.z_nodes(depth[v, u][None], n_strat=cfg.n_strat, n_surf=cfg.n_surf,
                           far=cfg.strat_far, halfwidth=cfg.surf_halfwidth, tr=cfg.tr)[0]
    surface_nodes = nodes.sort().values.numpy()[r.surface]  # the samples jittered from them
    assert np.allclose(surface_nodes, nodes[cfg.n_strat:].numpy())
    bands = dfslam.sample_masks(z, depth[v, u][None], tr=cfg.tr, centre_band=cfg.centre_band)
    for mine, theirs in zip((r.free, r.centre, r.tail), bands):
        assert np.array_equal(mine, theirs[0].numpy())


def displaced_frame_2(tiny_model):
    """Frame 2 of data/tiny with its true pose, and a start 1.5 cm from it; the Config."""
    scene, cfg, model = tiny_model
    colour, depth, gt = tiny_frame(scene, 2)
    start = gt.clone()
    start[:3, 3] += torch.tensor([0.01, -0.01, 0.005])
    return cfg, colour, depth, gt, start


def test_the_tracking_figure_keeps_the_lowest_loss_iteration_and_its_pose_is_tracks(tiny_model):
    scene, _, model = tiny_model
    cfg, colour, depth, gt, start = displaced_frame_2(tiny_model)
    starts = {"a guess": start, "the truth": gt}
    trace = figures.tracking_trace(model, cfg, scene.K, (colour, depth), starts, gt.numpy(),
                                  iters=6, seed=5, steps_of=dfslam.track_steps)
    assert trace.loss.shape == trace.trans_cm.shape == (2, 6)
    assert (trace.kept == trace.loss.argmin(1)).all()
    six = dataclasses.replace(cfg, track_iters=6)
    for k, T_init in enumerate(starts.values()):
        T, loss, _ = dfslam.track(model, six, scene.K, colour, depth, T_init,
                                  torch.Generator().manual_seed(5))
        kept = trace.kept[k]
        assert loss == pytest.approx(trace.loss[k, kept])
        best = dfslam.orthonormalize(torch.tensor(trace.poses[k, kept]).float())
        torch.testing.assert_close(T, best)
    offset_cm = 100 * math.sqrt(0.01 ** 2 + 0.01 ** 2 + 0.005 ** 2)
    assert trace.trans_cm[0, 0] == pytest.approx(offset_cm, rel=1e-4)
    assert trace.rot_deg[1, 0] == pytest.approx(0, abs=0.05)  # from the truth: arccos(~1)


def test_the_window_figure_shows_the_window_map_keyframe_chooses(tiny_model, spy):
    scene, cfg, model = tiny_model
    keyframes = []
    for i in (0, 4, 8, 12, 16):
        colour, depth, T = tiny_frame(scene, i)
        keyframes.append(dfslam.make_keyframe(colour, depth, T, scene.depth_scale))
    cfg = dataclasses.replace(cfg, map_window=4)
    w = figures.window_choice(cfg, scene.K, keyframes, [0, 4, 8, 12, 16],
                             torch.Generator().manual_seed(1))
    assert w.window == dfslam.select_window(torch.tensor(w.overlap), 4)
    assert len(w.window) == 3
    assert w.window[-1] == 3  # 2 co-visible + the last keyframe

    def keep(model, cfg, K, frames, gen, *, iters, n_fixed, holes=True):
        return torch.stack([f.c2w for f in frames]), 0.0
    calls = spy("map_window", keep)
    dfslam.map_keyframe(model, cfg, scene.K, keyframes[:-1], keyframes[-1],
                        torch.Generator().manual_seed(1))
    chosen = calls[0]["frames"][:-1]
    assert [[kf is f for kf in keyframes].index(True) for f in chosen] == w.window
    assert np.allclose(w.centres[-1], keyframes[-1].c2w[:3, 3].numpy())


def test_the_slice_height_finds_the_objects_and_the_mesh_section_lies_on_the_mesh():
    rng = np.random.default_rng(0)
    walls = rng.uniform(0, 2.4, 5000)  # upright surface at every height
    objects = rng.uniform(0.42, 0.46, 400)  # and some more at 0.42-0.46 m
    assert figures.slice_height(np.concatenate([walls, objects])) == pytest.approx(0.44, abs=0.03)

    verts, faces, _ = reconstruct.read_ply(os.path.join(TINY, "mesh_gt.ply"))
    segments = figures.mesh_section(verts, faces, 2, 0.3)  # (M, 2, 3)
    assert len(segments) > 100
    assert np.allclose(segments[..., 2], 0.3)
    ends = segments.reshape(-1, 3)
    nearest = cKDTree(verts).query(ends)[0]
    assert nearest.max() < 0.03  # on the mesh's edges: within an edge of a vertex (2 cm voxels)


def test_upright_heights_keep_walls_and_drop_floors():
    """A camera 1.5 m up in a z-up world, 2 m from a wall ahead of it, then 2 m above a floor."""
    depth = torch.full((48, 64), 2.0)
    level = torch.tensor([  # columns: camera x right, y down (-z), z forward (+y)
        [1.0, 0, 0, 0],
        [0, 0, 1, 0],
        [0, -1, 0, 1.5],
        [0, 0, 0, 1],
    ])
    down = torch.tensor([  # looking straight down: camera z along -z
        [1.0, 0, 0, 0],
        [0, -1, 0, 0],
        [0, 0, -1, 2.0],
        [0, 0, 0, 1],
    ])
    assert figures.up_axis(level[None].numpy()) == 2
    wall = figures.upright_heights(depth, level, K_SMALL, 2)
    floor = figures.upright_heights(depth, down, K_SMALL, 2)
    assert len(wall) == 47 * 63  # every pixel but the last row and column
    assert len(floor) == 0
    half = 2.0 * 24 / 50  # the wall's half-height in view
    assert wall.min() > 1.5 - half - 1e-4
    assert wall.max() < 1.5 + half


def test_the_factor_grid_slice_is_b_times_c_and_s_of_the_model(tiny_model):
    scene, cfg, model = tiny_model
    verts, faces, _ = reconstruct.read_ply(os.path.join(TINY, "mesh_gt.ply"))
    g = figures.factor_slice(model, 2, 0.45, (verts, faces), pixels=40)
    assert g.axes == (0, 1)
    n_b, n_a = g.sdf.shape
    assert n_a == 40
    assert n_b == round(40 * 2.8 / 3.4)
    assert np.allclose(g.feature, g.basis_fine * g.coeff)
    assert g.channels == (3, 17)  # the last channel of level 0 and of level 5
    half = 3.4 / 80  # half a pixel
    x = torch.tensor([[g.extent[0] + half, g.extent[2] + half, 0.45]])
    with torch.no_grad():
        assert g.sdf[0, 0] == pytest.approx(model.sdf(x).item(), abs=1e-5)
        b = model.geo.basis_features(x)[0]
        assert g.basis_coarse[0, 0] == pytest.approx(b[3].item(), abs=1e-5)
    periods = model.geo.periods.tolist()
    assert g.periods == pytest.approx((periods[0], periods[-1]))
    assert g.section.shape[1:] == (2, 2)


def test_the_model_size_curve_is_scene_models_count_and_a_dense_grids_grows_cubically():
    """Fig. 7 like with like: ours the same at every size, its finest cell growing with the
    side; a dense grid at those cells the same size at every side, one at fixed cells growing
    with the volume."""
    cfg = small_cfg()
    m = figures.model_sizes(cfg, 0.05, sides=(1, 4, 16))
    for side, n, cell in zip(m.sides, m.ours, m.ours_cell):
        model = dfslam.SceneModel(cfg, [[0, side]] * 3)
        assert n == n_params(model)
        reso = model.geo.basis[-1].shape[-1]
        assert cell == pytest.approx(model.geo.periods[-1].item() / (reso - 1))
    assert len(set(m.ours)) == 1  # Fig. 7: the same at every size
    np.testing.assert_allclose(m.ours_cell / m.sides, m.ours_cell[0] / m.sides[0])
    assert m.ours_cell[0] == pytest.approx(1 / cfg.scene_reso_g, rel=0.1)  # about M / 64
    np.testing.assert_allclose(m.dense_same, 18 * (m.sides / m.ours_cell) ** 3)
    assert m.dense_same == pytest.approx([m.dense_same[0]] * 3)  # the same resolution a side
    assert m.dense_fixed == pytest.approx([18 * 20 ** 3, 18 * 80 ** 3, 18 * 320 ** 3])  # 5 cm


def test_the_steps_log_round_trips_and_a_step_not_run_is_nan(tmp_path):
    path = tmp_path / "steps.txt"
    steps = [dfslam.Step(torch.eye(4), None, 0.25, 0.0, 1.5),
             dfslam.Step(torch.eye(4), 0.125, None, 0.02, 0.0)]
    with open(path, "w") as f:
        f.write(dfslam.STEPS_HEADER)
        for n, step in enumerate(steps):
            f.write(dfslam.step_line(n, step, 0.5 * n) + "\n")
    columns = figures.read_steps(str(path))
    assert list(columns["frame"]) == [0, 1]
    assert np.isnan(columns["track_loss"][0])
    assert columns["track_loss"][1] == 0.125
    assert columns["map_loss"][0] == 0.25
    assert np.isnan(columns["map_loss"][1])
    assert list(columns["track_ms"]) == [0, 20]
    assert list(columns["map_ms"]) == [1500, 0]
    assert list(columns["dist_cm"]) == [0, 0.5]


def synthetic_ray():
    """A RayProfile of 12 samples with every loss band, rendered 3 cm in front of D."""
    z = np.array([1.0, 1.3, 1.6, 1.9, 1.95, 1.99, 2.0, 2.01, 2.05, 2.1, 2.2, 2.3])
    free = z < 2.0 - 0.06
    centre = np.abs(z - 2.0) < 0.4 * 0.06
    tail = (np.abs(z - 2.0) <= 0.06) & ~free & ~centre
    values = [np.linspace(0, 1, 12)] * 4  # sdf, alpha, trans, weights: not drawn by band
    return figures.RayProfile(z, np.arange(12) % 3 == 0, *values, free, centre, tail, 2.0, 1.97,
                             0.06, 0.4)


def test_the_ray_figure_draws_sum_w_z_at_the_rendered_depth_and_d_at_the_measured():
    r = synthetic_ray()
    fig = figures.draw_ray(r, "a ray")
    for ax in fig.axes:
        lines = {line.get_label(): line for line in ax.lines}
        rendered = [line for label, line in lines.items() if "Eq. (4)" in label]
        assert len(rendered) == 1
        assert np.allclose(rendered[0].get_xdata(), r.depth)
        assert np.allclose(lines["D, measured"].get_xdata(), r.depth_m)


def test_each_sample_of_the_ray_figure_is_coloured_by_the_term_that_sees_it():
    """The legend names each term's colour; the samples drawn in that colour are exactly the
    ones its mask holds, in both columns."""
    from matplotlib.colors import to_rgba
    r = synthetic_ray()
    fig = figures.draw_ray(r, "a ray")
    masks = {
        "free space, Eq. (9)": r.free,
        "SDF centre band, Eq. (10)": r.centre,
        "SDF tail, Eq. (10)": r.tail,
        "no SDF term": ~(r.free | r.centre | r.tail),
    }
    assert all(mask.any() for mask in masks.values())
    for ax in fig.axes[:2]:  # the top row: s at each sample
        legend = {line.get_label(): to_rgba(line.get_color()) for line in ax.lines}
        markers = [line for line in ax.lines if line.get_marker() in ("o", "D")]
        for label, mask in masks.items():
            drawn = [line.get_xdata() for line in markers
                     if to_rgba(line.get_color()) == legend[label] and len(line.get_xdata())]
            assert sorted(np.concatenate(drawn)) == sorted(r.z[mask]), label


def test_the_central_pixel_is_the_valid_one_nearest_the_image_centre():
    depth = torch.zeros(30, 50)  # H 30, W 50: centre (u, v) = (24.5, 14.5)
    for v, u in ((14, 10), (5, 24), (20, 30)):
        depth[v, u] = 1.0
    best = min(((u - 24.5) ** 2 + (v - 14.5) ** 2, (u, v))
               for v, u in torch.nonzero(depth > 0).tolist())[1]
    assert figures.central_pixel(depth) == best == (30, 20)


def test_the_tracking_figure_starts_where_the_run_would(tiny_model, spy):
    """Eq. (12) on the two previous estimates, in their order, and the previous estimate."""
    scene, cfg, model = tiny_model
    ids = list(range(10))
    est = scene.poses[ids].copy()
    est[4, :3, 3] += [0.02, -0.01, 0.03]  # motion that is not uniform
    calls = spy("tracking_trace", lambda *args, **kwargs: "trace", module=figures)
    spy("join_traces", lambda a, b: (a, b), module=figures)
    drawn = spy("draw_tracking", lambda *args: "drawn", module=figures)
    lm = lm_tracker.LMConfig(lm_iters=2, warmup_frames=6, warmup_factor=3)  # frame 5: 6 steps
    assert figures.figure_of_tracking(model, cfg, scene, ids, est, 5, lm) == "drawn"
    previous = torch.tensor(est[4], dtype=torch.float32)
    before = torch.tensor(est[3], dtype=torch.float32)
    for c in calls:  # both trackers, alike
        guess, last = c["starts"].values()
        torch.testing.assert_close(guess, dfslam.const_velocity(previous, before))
        torch.testing.assert_close(last, previous)
        assert np.array_equal(c["gt"], scene.poses[5])
    adam, ours = calls
    assert adam["steps_of"] is dfslam.track_steps
    assert adam["iters"] == cfg.track_iters * 3 // 2
    assert ours["iters"] == 6 + 6 // 2
    budgets = list(drawn[0]["budgets"].values())
    assert budgets == [cfg.track_iters - 1, 6]  # Adam never evaluates its last step

    # Levenberg-Marquardt's steps are lm_tracker's, by the settings given.
    lm_calls = spy("lm_steps", lambda *args: iter([]), module=lm_tracker)
    ours["steps_of"](model, cfg, scene.K, None, None, previous, None, 9)
    assert lm_calls[0]["lm"] is lm
    assert lm_calls[0]["iters"] == 9


def test_there_is_no_tracking_figure_of_a_frame_that_sees_nothing_inside_the_bound(tiny_model):
    scene, cfg, model = tiny_model
    away = scene.poses[:3].copy()
    away[:, 0, 3] += 10.0  # 10 m aside: every surface point outside the bound
    lm = lm_tracker.LMConfig()
    assert figures.figure_of_tracking(model, cfg, scene, [0, 1, 2], away, 2, lm) is None
    assert figures.figure_of_tracking(model, cfg, scene, [0, 1, 2], scene.poses[:3], 2,
                                      lm) is not None


def test_the_tracking_figure_draws_each_trackers_steps_with_nan_where_lm_stopped(tiny_model):
    scene, _, model = tiny_model
    cfg, colour, depth, gt, start = displaced_frame_2(tiny_model)
    lm = lm_tracker.LMConfig(lm_tol=1.0)  # stops after its first step

    def lm_steps(model, cfg, K, colour, depth, T_init, gen, iters):  # as track_steps is called
        return lm_tracker.lm_steps(model, cfg, lm, K, colour, depth, T_init, gen, iters)
    frame = (colour, depth)
    a_start = {"Adam, a": start}
    b_start = {"Levenberg-Marquardt, a": start}
    a = figures.tracking_trace(model, cfg, scene.K, frame, a_start, gt.numpy(), iters=4, seed=5,
                               steps_of=dfslam.track_steps)
    b = figures.tracking_trace(model, cfg, scene.K, frame, b_start, gt.numpy(), iters=4, seed=5,
                               steps_of=lm_steps)
    assert b.loss.shape == (1, 2)  # the start and one step
    t = figures.join_traces(a, b)
    assert t.starts == ("Adam, a", "Levenberg-Marquardt, a")
    assert t.loss.shape == (2, 4)
    assert np.isnan(t.loss[1, 2:]).all()
    np.testing.assert_array_equal(t.trans_cm[1, :2], b.trans_cm[0])
    fig = figures.draw_tracking(t, "t", {"Adam: 3": 3, "LM: 1": 1})
    lines = fig.axes[1].get_lines()
    drawn = [line for line in lines if line.get_label() in t.starts]
    np.testing.assert_array_equal(drawn[0].get_ydata(), t.trans_cm[0])
    np.testing.assert_array_equal(drawn[1].get_ydata(), t.trans_cm[1])
    assert drawn[1].get_linestyle() == "--"
    budgets = [line for line in lines if line.get_label().startswith(("Adam:", "LM:"))]
    assert [line.get_xdata()[0] for line in budgets] == [3, 1]


def test_the_rotation_error_is_the_angle_of_the_relative_rotation():
    rng = np.random.default_rng(4)
    for _ in range(5):
        a, b = Rotation.random(2, random_state=rng).as_matrix()
        T = np.eye(4)
        gt = np.eye(4)
        T[:3, :3] = a
        gt[:3, :3] = b
        gt[:3, 3] = [0.03, 0, -0.04]
        trans_cm, rot_deg = figures.pose_error(T, gt)
        assert trans_cm == pytest.approx(5.0)
        angle = np.degrees(Rotation.from_matrix(a.T @ b).magnitude())
        assert rot_deg == pytest.approx(angle, abs=1e-6)


def test_the_window_figure_reads_the_runs_mapped_frames(tiny_model, spy):
    scene, cfg, _ = tiny_model
    ids = list(range(0, 20, 2))  # frame numbers differ from positions
    est = scene.poses[ids]
    map_loss = np.full(len(ids), np.nan)
    map_loss[[0, 2, 4, 7]] = 0.1
    calls = spy("window_choice", module=figures)
    spy("draw_window", lambda *args: "drawn", module=figures)
    assert figures.figure_of_window(cfg, scene, ids, est, {"map_loss": map_loss}) == "drawn"
    assert calls[0]["frames"] == [0, 4, 8, 14]
    for kf, n in zip(calls[0]["keyframes"], (0, 2, 4, 7)):
        assert np.allclose(kf.c2w.numpy(), est[n], atol=1e-6)


def window_choice_of(chosen):
    """A WindowChoice of five keyframes (frames 0-16) and frame 20; `chosen` indexes keyframes."""
    rng = np.random.default_rng(0)
    forward = rng.normal(size=(6, 3))
    return figures.WindowChoice(
        frames=np.array([0, 4, 8, 12, 16, 20]),
        overlap=np.array([0.1, 0.5, 0.2, 0.6, 0.3]),
        window=chosen,
        centres=rng.normal(size=(6, 3)),
        forward=forward / np.linalg.norm(forward, axis=1, keepdims=True),
    )


def test_the_window_figure_marks_the_keyframes_select_window_returns():
    from matplotlib.colors import to_rgba
    w = window_choice_of([1, 3, 4])  # indices into the keyframes, not frame numbers
    bars = figures.draw_window(w, 2, 5).axes[0]
    faces = [to_rgba(patch.get_facecolor()) for patch in bars.patches[:5]]
    orange = to_rgba("tab:orange")
    assert [face == orange for face in faces] == [False, True, False, True, True]


def test_each_window_arrow_points_along_its_cameras_optical_axis(tiny_model):
    scene, cfg, _ = tiny_model
    keyframes = []
    for i in (0, 8, 16):
        colour, depth, T = tiny_frame(scene, i)
        keyframes.append(dfslam.make_keyframe(colour, depth, T, scene.depth_scale))
    w = figures.window_choice(cfg, scene.K, keyframes, [0, 8, 16],
                             torch.Generator().manual_seed(0))
    R = scene.poses[[0, 8, 16], :3, :3]
    assert np.allclose(w.forward, R[:, :, 2], atol=1e-6)  # a column of R: the camera's z
    assert not np.allclose(R[:, :, 2], R[:, 2, :], atol=0.1)  # which its row is not

    top = figures.draw_window(w, 2, 5).axes[1]
    drawn = []
    for quiver in top.collections:
        if hasattr(quiver, "U"):
            arrows = zip(quiver.get_offsets(), quiver.U, quiver.V)
            drawn += [[*xy, u, v] for xy, u, v in arrows]
    expected = np.concatenate([w.centres[:, :2], w.forward[:, :2]], 1)
    assert np.allclose(sorted(map(list, expected)), sorted(drawn), atol=1e-6)


def test_the_glance_figures_aligned_curve_is_each_frames_error_after_the_ates_alignment():
    scene = dfslam.load_scene(TINY)
    ids = list(range(20))
    gt = scene.poses[ids]
    turn = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    est = gt.copy()
    est[:, :3, 3] = gt[:, :3, 3] @ turn.T + [0.5, 0, 0]  # a rigid motion away
    est[:, :3, 3] += np.random.default_rng(0).normal(0, 0.01, (20, 3))  # and 1 cm of noise
    steps = {
        "frame": np.arange(20.0),
        "dist_cm": np.zeros(20),
        "track_loss": np.ones(20),
        "map_loss": np.ones(20),
    }
    fig = figures.figure_of_glance(scene, ids, est, steps)
    aligned = fig.axes[0].lines[1]
    expected = dfslam.aligned_errors(est[:, :3, 3], gt[:, :3, 3])
    assert np.allclose(aligned.get_ydata(), expected)
    ate = dfslam.ate(est[:, :3, 3], gt[:, :3, 3])["ate_rmse_cm"]
    assert 0.5 < ate < 3
    assert f"ATE RMSE {ate:.2f} cm" in aligned.get_label()


def test_the_model_size_figures_dense_grid_has_the_geometrys_finest_cells(spy):
    """The fixed dense grid takes this map's finest geometry cell; the figure draws each
    series of model_sizes' numbers."""
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config(scene.config)
    calls = spy("model_sizes", module=figures)
    fig = figures.figure_of_model_size(cfg, scene.bound)
    finest = dfslam.SceneModel(cfg, scene.bound).geo
    reso = finest.basis[-1].shape[-1]
    cell = finest.periods[-1].item() / (reso - 1)  # a tile spans reso - 1 cells (end nodes)
    assert calls[0]["cell"] == pytest.approx(cell)
    m = figures.model_sizes(cfg, cell)
    size, resolution = fig.axes
    drawn = [line.get_ydata() for line in size.lines]
    for want, got in zip((m.ours, m.dense_same, m.dense_fixed), drawn):
        np.testing.assert_allclose(got, want)
    np.testing.assert_allclose(resolution.lines[0].get_ydata(), 100 * m.ours_cell)
    np.testing.assert_allclose(resolution.lines[1].get_ydata(), 100 * cell)


def test_upright_surface_counts_only_where_its_neighbouring_pixels_have_depth():
    depth = torch.full((48, 64), 2.0)
    depth[10, 20] = 0  # one hole: it, the pixel left of it and the one above it drop out
    level = torch.tensor([
        [1.0, 0, 0, 0],
        [0, 0, 1, 0],
        [0, -1, 0, 1.5],
        [0, 0, 0, 1],
    ])
    assert len(figures.upright_heights(depth, level, K_SMALL, 2)) == 47 * 63 - 3


def test_the_slice_height_leaves_out_the_floors_clutter_below_the_height_quantile():
    rng = np.random.default_rng(1)
    walls = rng.uniform(0, 2.4, 5000)
    clutter = rng.uniform(0.0, 0.02, 700)  # more in one bin than anything else, at the floor
    objects = rng.uniform(1.0, 1.04, 300)
    assert figures.slice_height(np.concatenate([walls, clutter, objects])) == pytest.approx(
        1.02, abs=0.04)


def test_the_cameras_up_is_the_mean_of_a_column_of_r_not_a_row():
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [1, 0, 0], [0, 1, 0]]  # camera y along world z; R's row 1 is x
    assert figures.up_axis(np.stack([T, T])) == 2


def test_the_ground_truths_section_is_drawn_on_the_slices_own_two_axes(tiny_model):
    scene, cfg, model = tiny_model
    verts, faces, _ = reconstruct.read_ply(os.path.join(TINY, "mesh_gt.ply"))
    g = figures.factor_slice(model, 1, 0.2, (verts, faces), pixels=30)  # a slice y = 0.2 m
    assert g.axes == (0, 2)
    expected = figures.mesh_section(verts, faces, 1, 0.2)[..., [0, 2]]
    assert len(expected) > 50
    assert np.allclose(g.section, expected)
    fig = figures.draw_factor_slice(g)
    segments = [c.get_segments() for ax in fig.axes for c in ax.collections
                if c.get_label() == "ground-truth mesh"]
    assert len(segments) == 1
    assert np.allclose(np.array(segments[0]), expected)


def text_past_the_edges(fig):
    """What of fig, once drawn, reaches past its edges (by more than a pixel): each axes with
    its title, labels and tick labels, and each figure legend and the title."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    edge = fig.bbox
    parts = [(f"axes {k}", ax.get_tightbbox(renderer)) for k, ax in enumerate(fig.axes)]
    parts += [("legend", legend.get_window_extent(renderer)) for legend in fig.legends]
    if fig._suptitle is not None:
        parts.append(("title", fig._suptitle.get_window_extent(renderer)))
    past = []
    for name, box in parts:
        if box.x0 < edge.x0 - 1 or box.y0 < edge.y0 - 1 or box.x1 > edge.x1 + 1 or \
                box.y1 > edge.y1 + 1:
            past.append((name, box.bounds, edge.bounds))
    return past


def test_every_figure_lays_itself_out_with_no_label_past_its_edges(tiny_model):
    """Each figure, drawn from numbers like a real run's (fr1/rpy's tracking losses of 0.7-1.5,
    whose log ticks read 7 x 10^-1; a long title), keeps every label and tick label inside."""
    scene, cfg, model = tiny_model
    rng = np.random.default_rng(0)
    H, W = 60, 80
    colour = rng.random((H, W, 3))
    depth = rng.uniform(0.5, 3.0, (H, W))
    drawn = {"view": figures.draw_view(colour, colour, depth, depth + 0.01, 0.06, frame=36)}

    steps = np.arange(19)
    adam_cv = 1.5 * 0.7 ** (steps / 18)
    adam_prev = 1.4 - 0.7 * steps / 18
    loss = np.stack([adam_cv, adam_prev, *[np.nan * steps] * 2])
    loss[2:, :5] = [1.2, 0.9, 0.75, 0.72, 0.71]
    error = np.abs(rng.normal(3, 2, loss.shape)) * np.isfinite(loss)
    t = figures.TrackTrace(
        starts=("Adam, from constant velocity, Eq. (12)", "Adam, from the previous pose",
                "Levenberg-Marquardt, from constant velocity, Eq. (12)",
                "Levenberg-Marquardt, from the previous pose"),
        loss=loss, trans_cm=10 * error, rot_deg=error, kept=np.array([18, 18, 4, 4]),
        poses=np.tile(np.eye(4), (*loss.shape, 1, 1)))
    title = "Tracking (Eq. 11-12): frame 361 again on the final map"
    drawn["tracking"] = figures.draw_tracking(t, title, {"Adam: the budget's 14 steps": 14,
                                                         "Levenberg-Marquardt: 3 steps": 3})

    values = [np.linspace(0, 1, 40)] * 6
    bands = [np.ones(40, bool)] * 3
    drawn["ray"] = figures.draw_ray(figures.RayProfile(*values, *bands, 0.5, 0.5, 0.06, 0.4),
                                     "One ray of frame 361 through Eq. (2)-(4)")
    drawn["window"] = figures.draw_window(window_choice_of([1, 3, 4]), 2, 10)
    n = 723
    run_steps = {"frame": np.arange(n, dtype=float), "dist_cm": rng.random(n) * 10,
                 "track_loss": rng.uniform(0.5, 1.5, n), "map_loss": rng.uniform(0.01, 0.1, n)}
    drawn["glance"] = figures.draw_glance(run_steps, rng.random(n) * 10)
    drawn["model_size"] = figures.figure_of_model_size(cfg, scene.bound)
    verts, faces, _ = reconstruct.read_ply(os.path.join(TINY, "mesh_gt.ply"))
    g = figures.factor_slice(model, 2, 0.5, (verts, faces), pixels=30)
    drawn["factor_grids"] = figures.draw_factor_slice(g)
    path = rng.normal(0, 1, (50, 3)).cumsum(0)
    drawn["trajectory"] = figures.draw_trajectory(path, path + 0.01, 2)

    for name, fig in drawn.items():
        assert fig.get_layout_engine() is not None, name  # it lays itself out
        assert text_past_the_edges(fig) == [], name


def test_a_figure_drawn_twice_is_the_same_png(tmp_path):
    values = [np.linspace(0, 1, 5)] * 6  # z, surface, sdf, alpha, trans, weights
    bands = [np.ones(5, bool)] * 3
    r = figures.RayProfile(*values, *bands, 0.5, 0.5, 0.06, 0.4)
    for name in ("a", "b"):
        figures.save_figure(figures.draw_ray(r, "a ray"), str(tmp_path / f"{name}.png"), 50)
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()
    assert b"tIME" not in (tmp_path / "a.png").read_bytes()  # no timestamp chunk


# ---- data/evaluate.py: mesh accuracy and completion ------------------------------------------
def test_mesh_metrics_against_itself_and_a_shifted_copy():
    mesh_metrics = evaluate.mesh_metrics
    verts = np.array([
        [0, 0, 0],
        [1, 0, 0],
        [1, 1, 0],
        [0, 1, 0],
    ], float)  # a 1 m square
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    square = (verts, faces)
    same = mesh_metrics(square, square, 100_000, 0, 0.05)
    assert same == {"acc_cm": 0.0, "comp_cm": 0.0, "comp_ratio_pct": 100.0}
    shifted = mesh_metrics((verts + [0, 0, 0.01], faces), square, 100_000, 0, 0.05)
    assert abs(shifted["acc_cm"] - 1) < 0.1
    assert abs(shifted["comp_cm"] - 1) < 0.1
    assert shifted["comp_ratio_pct"] == 100.0
    strict = mesh_metrics((verts + [0, 0, 0.01], faces), square, 1000, 0, 0.005)
    assert strict["comp_ratio_pct"] == 0.0  # 1 cm is outside a 5 mm threshold
    far = mesh_metrics((verts + [0, 0, 0.1], faces), square, 10_000, 0, 0.05)
    assert far["comp_ratio_pct"] == 0.0
    assert abs(far["acc_cm"] - 10) < 0.1
    half = mesh_metrics((verts, faces[:1]), square, 20_000, 0, 0.05)  # one of two triangles
    assert half["acc_cm"] < 1
    assert half["comp_cm"] > 5  # accurate, half complete
    assert 50 < half["comp_ratio_pct"] < 60  # the other half, bar a 5 cm strip
    assert reconstruct.EvalConfig().comp_threshold == 0.05  # the field's protocol: 5 cm


def fake_run(tmp_path, scene_dir, mesh=True):
    """A run folder as dfslam.py leaves it, for a scene: config.json and metrics.json (no
    map.pt), and as mesh.ply the ground-truth mesh culled by the scene's views (a perfect
    reconstruction)."""
    run = tmp_path / "run"
    run.mkdir()
    scene = dfslam.load_scene(str(scene_dir))
    cfg = dfslam.as_config(scene.config)
    (run / "config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
    (run / "metrics.json").write_text(json.dumps({"scene": str(scene_dir), "psnr_db": 30.0}))
    if mesh:
        verts, faces, _ = reconstruct.read_ply(os.path.join(TINY, "mesh_gt.ply"))
        ids = range(len(scene.colour_paths))
        poses = dfslam.read_poses(os.path.join(TINY, "traj.txt"), len(ids))
        views = reconstruct.input_views(scene, ids, poses)
        used, faces = reconstruct.cull_unseen(verts, faces, views, scene.K, cfg.tr)
        reconstruct.write_ply(run / "mesh.ply", verts[used], faces)
    return run


def test_evaluate_scores_the_ground_truth_mesh_against_itself_and_adds_to_metrics(tmp_path):
    scene = copy_tiny(tmp_path / "scene", 3)
    shutil.copy(os.path.join(TINY, "mesh_gt.ply"), scene / "mesh_gt.ply")
    run_dir = fake_run(tmp_path, scene)
    run = reconstruct.open_scene(str(run_dir))
    gt, why = evaluate.ground_truth(run)
    assert why == ""
    scores = evaluate.mesh_scores(str(run_dir), run, gt)
    assert scores["acc_cm"] < 1
    assert scores["comp_cm"] < 1  # the protocol's sampling floor
    assert scores["comp_ratio_pct"] > 99.9
    metrics = reconstruct.add_metrics(str(run_dir), scores)
    assert metrics == json.load(open(run_dir / "metrics.json"))
    assert metrics["psnr_db"] == 30.0  # the run's own numbers stay
    assert metrics["acc_cm"] == scores["acc_cm"]
    row = evaluate.table_row("tiny", metrics)
    for key in ("scene", "acc_cm", "comp_ratio_pct", "psnr_db"):
        assert key in row


def slow_ray_depths(verts, faces, K, H, W):
    """Each pixel centre's ray (camera at the origin, looking along +z) against every triangle
    (Moller-Trumbore): the nearest hit's depth and face, 0 and -1 where none."""
    fx, fy, cx, cy = K
    depth = np.zeros((H, W))
    face = np.full((H, W), -1)
    for v in range(H):
        for u in range(W):
            d = np.array([(u - cx) / fx, (v - cy) / fy, 1.0])  # d_z = 1: t is the depth
            for k, (a, b, c) in enumerate(verts[faces]):
                e1 = b - a
                e2 = c - a
                p = np.cross(d, e2)
                det = e1 @ p
                if abs(det) < 1e-12:
                    continue
                s = -a  # from the corner a to the camera at the origin
                q = np.cross(s, e1)
                b1 = (s @ p) / det
                b2 = (d @ q) / det
                t = (e2 @ q) / det
                inside = b1 >= 0 and b2 >= 0 and b1 + b2 <= 1
                hit = inside and t > 0
                if hit and (face[v, u] < 0 or t < depth[v, u]):
                    depth[v, u], face[v, u] = t, k
    return depth, face


def test_the_meshes_z_buffer_matches_a_slow_ray_triangle_intersection():
    """evaluate.rasterize (Table 1's depth L1 renders both meshes with it) against rays cast one
    by one through each pixel centre: 30 random overlapping triangles, 26 x 20 pixels."""
    rng = np.random.default_rng(0)
    centres = rng.uniform([-1, -1, 2], [1, 1, 5], (30, 1, 3))
    verts = (centres + rng.normal(0, 0.4, (30, 3, 3))).reshape(-1, 3)
    faces = np.arange(90).reshape(30, 3)
    K = (20.0, 22.0, 12.3, 9.6)
    depth, face = evaluate.rasterize(verts, faces, np.eye(4), K, 20, 26)
    slow_depth, slow_face = slow_ray_depths(verts, faces, K, 20, 26)
    assert 0.1 < (slow_face >= 0).mean() < 0.9  # some pixels hit, some not
    np.testing.assert_allclose(depth, slow_depth, atol=1e-9)
    assert (face == slow_face).all()

    # The same mesh seen from a moved camera: the world points come back to the camera's.
    c2w = evaluate.look_along(np.array([0.3, -0.2, 0.5]), np.array([0.1, 0.2, 1.0]))
    moved = (verts - c2w[:3, 3]) @ c2w[:3, :3]  # the camera's coordinates
    np.testing.assert_allclose(evaluate.rasterize(verts, faces, c2w, K, 20, 26)[0],
                               slow_ray_depths(moved, faces, K, 20, 26)[0], atol=1e-9)


def test_table_1s_depth_l1_is_the_mean_over_observed_views_of_every_pixels_error(tmp_path):
    """mesh_depth_l1: a mesh against itself scores 0; against no mesh at all, the mean
    ground-truth depth of the same views (a pixel without surface counts as depth 0, the
    authors' open3d buffers); a view is kept only if its centre lies in observed free space
    and every pixel of it shows a face culling keeps."""
    scene = copy_tiny(tmp_path / "scene", 3)
    shutil.copy(os.path.join(TINY, "mesh_gt.ply"), scene / "mesh_gt.ply")
    run = reconstruct.open_scene(str(fake_run(tmp_path, scene)))
    gt, _ = evaluate.ground_truth(run)
    ev = reconstruct.EvalConfig(depth_views=4, depth_view_size=16, depth_view_focal=10,
                                depth_view_tries=400)
    same, kept, drawn = evaluate.mesh_depth_l1(gt.full, gt.full, gt.seen, gt.views,
                                               run.scene.K, ev, 0)
    assert same == 0 and kept == 4 and drawn > 4  # some drawn views were rejected
    empty = (np.zeros((0, 3)), np.zeros((0, 3), int))
    none, _, _ = evaluate.mesh_depth_l1(
        empty, gt.full, gt.seen, gt.views, run.scene.K, ev, 0
    )

    # The same 4 views again, by the same seed: their ground-truth depth, by hand.
    rng = np.random.default_rng(0)
    K = (10, 10, 7.5, 7.5)
    lo = gt.full[0].min(0)
    hi = gt.full[0].max(0)
    means = []
    while len(means) < 4:
        origin = rng.uniform(lo, hi)
        direction = rng.normal(size=3)
        if not evaluate.in_observed_space(origin, gt.views, run.scene.K):
            continue
        c2w = evaluate.look_along(origin, direction)
        d, shown = evaluate.rasterize(*gt.full, c2w, K, 16, 16)
        if (shown >= 0).all() and gt.seen[shown].all():
            means.append(d.mean())
    assert none == pytest.approx(100 * np.mean(means))
    assert none > 1  # cm: every kept view shows surface

    # A view from inside space no input frame saw empty is rejected; so is one showing an
    # unseen face.
    assert not evaluate.in_observed_space(np.array([0.0, 0.0, 1e3]), gt.views, run.scene.K)
    few = dataclasses.replace(ev, depth_view_tries=1)
    with pytest.raises(dfslam.InputError, match="observed by the input frames"):
        evaluate.mesh_depth_l1(gt.full, gt.full, np.zeros_like(gt.seen), gt.views,
                               run.scene.K, few, 0)


def test_evaluate_scores_another_systems_tum_trajectory_and_ply_as_it_scores_a_run(tmp_path):
    """data/evaluate.py --scene --traj --mesh: a trajectory and a mesh from another folder
    (the ground truth 1 cm off along x and the culled ground-truth mesh) get the ATE that
    dfslam.ate gives them and the mesh scores of a run with that mesh.ply."""
    scene = copy_tiny(tmp_path / "scene", 3)
    shutil.copy(os.path.join(TINY, "mesh_gt.ply"), scene / "mesh_gt.ply")
    run_dir = fake_run(tmp_path, scene)
    other = tmp_path / "another_system"
    other.mkdir()
    shutil.copy(run_dir / "mesh.ply", other / "final.ply")
    poses = dfslam.read_poses(os.path.join(TINY, "traj.txt"), 3)
    moved = poses.copy()
    moved[1, 0, 3] += 0.01
    lines = ["# t tx ty tz qx qy qz qw"] + [dfslam.tum_line(n, p) for n, p in enumerate(moved)]
    (other / "traj.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "scored"
    code = evaluate.main(["--scene", str(scene), "--traj", str(other / "traj.txt"),
                          "--mesh", str(other / "final.ply"), "--out", str(out),
                          "--depth-views", "2", "--depth-view-size", "12",
                          "--depth-view-focal", "8", "--depth-view-tries", "400"])
    assert code == 0
    metrics = json.load(open(out / "metrics.json"))
    assert metrics["ate_rmse_cm"] == pytest.approx(
        dfslam.ate(moved[:, :3, 3], poses[:, :3, 3])["ate_rmse_cm"], abs=1e-4)
    assert metrics["ate_rmse_cm"] > 0.2
    # Its mesh culled by the input views at its own poses, as a run's, then scored the same way.
    run = reconstruct.open_scene(str(run_dir))
    gt, _ = evaluate.ground_truth(run)
    verts, faces, _ = reconstruct.read_ply(other / "final.ply")
    views = reconstruct.input_views(run.scene, run.ids, moved)
    used, kept = reconstruct.cull_unseen(verts, faces, views, run.scene.K, run.cfg.tr)
    culled = reconstruct.read_ply(out / "mesh.ply")
    np.testing.assert_allclose(culled[0], verts[used], atol=1e-6)
    assert (culled[1] == kept).all()
    expected = evaluate.mesh_metrics((verts[used], kept), gt.mesh, run.ev.mesh_samples, 0, 0.05)
    assert {k: metrics[k] for k in expected} == pytest.approx(expected)
    assert metrics["acc_cm"] < 1
    assert metrics["mesh_depth_views"] == 2
    assert np.loadtxt(out / "traj_est.txt").shape == (3, 8)

    # A trajectory without a single frame of the scene's is bad input, named.
    (other / "far.txt").write_text("100 0 0 0 0 0 0 1\n")
    with pytest.raises(dfslam.InputError, match="far.txt: no pose at any"):
        evaluate.evaluate_files(str(scene), str(other / "far.txt"), None, str(out), {})


def test_the_views_re_rendered_are_those_the_run_did_not_map(tmp_path):
    """held_out_views: every eval_every-th of the frames that are not map.pt's keyframes."""
    scene = copy_tiny(tmp_path / "scene", 3)
    run_dir = fake_run(tmp_path, scene, mesh=False)
    torch.save({"keyframe_ids": torch.tensor([0, 4, 8])}, run_dir / "map.pt")
    run = reconstruct.open_scene(str(run_dir))._replace(ids=list(range(10)))
    every_2nd = dataclasses.replace(run.ev, eval_every=2)
    assert reconstruct.held_out_views(str(run_dir), run._replace(ev=every_2nd)) == [1, 3, 6, 9]
    assert reconstruct.held_out_views(str(run_dir), run._replace(
        ev=dataclasses.replace(run.ev, eval_every=1))) == [1, 2, 3, 5, 6, 7, 9]


def test_a_scene_without_a_ground_truth_mesh_or_poses_is_not_scored_and_says_why(tmp_path):
    """A real recording has no mesh_gt.ply: the mesh is not scored, and the reason is given;
    a mesh asked for with --gt-mesh where no pose can cull it is bad input."""
    scene = copy_tiny(tmp_path / "scene", 3)
    run = reconstruct.open_scene(str(fake_run(tmp_path, scene)))
    gt, why = evaluate.ground_truth(run)
    assert gt is None
    assert "no mesh_gt.ply (give one with --gt-mesh)" in why

    shutil.copy(os.path.join(TINY, "mesh_gt.ply"), scene / "mesh_gt.ply")
    (scene / "traj.txt").unlink()
    run = reconstruct.open_scene(str(tmp_path / "run"))
    gt, why = evaluate.ground_truth(run)
    assert gt is None
    assert "ground-truth pose" in why
    with pytest.raises(dfslam.InputError, match="no ground-truth pose for every frame"):
        evaluate.ground_truth(run, str(scene / "mesh_gt.ply"))


def test_the_mesh_of_a_map_without_surface_is_bad_input(tmp_path):
    scene = copy_tiny(tmp_path / "scene", 3)
    run_dir = fake_run(tmp_path, scene)
    no_verts = np.zeros((0, 3))
    no_faces = np.zeros((0, 3), int)
    reconstruct.write_ply(run_dir / "mesh.ply", no_verts, no_faces)
    run = reconstruct.open_scene(str(run_dir))
    with pytest.raises(dfslam.InputError, match="no faces"):
        evaluate.mesh_scores(str(run_dir), run, None)


@pytest.mark.parametrize("kind,message", [
    ("no run", "no such folder (run dfslam.py first)"),
    ("no metrics", "metrics.json: not there or not JSON"),
    ("unreadable mesh", "not a binary little-endian PLY"),
    ("no map", "map.pt: not there (the run did not finish its loop)"),
])
def test_evaluate_exits_2_with_one_line_on_bad_input(tmp_path, capsys, kind, message):
    """Each before any work is done: the ground-truth mesh is read before the map."""
    scene = copy_tiny(tmp_path / "scene", 3)
    shutil.copy(os.path.join(TINY, "mesh_gt.ply"), scene / "mesh_gt.ply")
    run = fake_run(tmp_path, scene, mesh=False)
    if kind == "no run":
        run = tmp_path / "elsewhere"
    if kind == "no metrics":
        (run / "metrics.json").unlink()
    if kind == "unreadable mesh":
        (scene / "mesh_gt.ply").write_text("ply\nformat ascii 1.0\nend_header\n")
    assert evaluate.main([str(run)]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and len(captured.err.strip().splitlines()) == 1, captured.err
    assert captured.out == ""  # nothing done, nothing said
    if kind == "no map":
        for script in (reconstruct, figures, blend):
            assert script.main([str(run)]) == 2
            assert message in capsys.readouterr().err


def test_the_scenes_tools_set_the_evaluation_and_a_flag_overrides_them(tmp_path):
    """scene.json's "tools" -> "evaluate" (data/tiny's: 2 cm voxels), then the tools' flags,
    which dfslam.py no longer takes."""
    scene = copy_tiny(tmp_path / "scene", 3)
    run_dir = str(fake_run(tmp_path, scene, mesh=False))
    EvalConfig = reconstruct.EvalConfig
    tiny_tools = dict(mesh_voxel=0.02, depth_views=100, depth_view_size=100, depth_view_focal=60)
    assert reconstruct.open_scene(run_dir).ev == EvalConfig(**tiny_tools)
    parser = reconstruct.run_parser("the evaluation")
    args = parser.parse_args([run_dir, "--mesh-voxel", "0.05", "--eval-every", "2"])
    flags = reconstruct.eval_flags(args)
    assert flags == {"mesh_voxel": 0.05, "eval_every": 2}
    overridden = EvalConfig(**{**tiny_tools, "mesh_voxel": 0.05, "eval_every": 2})
    assert reconstruct.open_scene(run_dir, flags).ev == overridden
    (scene / "scene.json").write_text(json.dumps(tiny_meta(tools=None)))
    assert reconstruct.open_scene(run_dir).ev == EvalConfig()
    (scene / "scene.json").write_text(json.dumps(tiny_meta(tools={"evaluate": {"voxel": 1}})))
    with pytest.raises(dfslam.InputError, match=r"settings: unknown key\(s\) \['voxel'\]"):
        reconstruct.open_scene(run_dir)
    with pytest.raises(SystemExit):
        dfslam.build_parser().parse_args(["--scene", TINY, "--mesh-voxel", "0.05"])


def test_reconstructs_own_flags_change_its_mesh_voxel_and_views_over_scene_jsons(spy, tmp_path):
    """data/reconstruct.py's command on a run of 3 frames whose scene.json says 2 cm voxels,
    every 3rd view: it meshes at 2 cm and re-renders frame 0; with --mesh-voxel 0.05
    --eval-every 2, at 5 cm and frames 0 and 2. (Its map, marching cubes and rendering
    replaced: no surface, a grey image 1 cm off; the map.pt a small model's, no keyframe.)"""
    tools = {"evaluate": {"mesh_voxel": 0.02, "eval_every": 3}}
    scene = copy_tiny(tmp_path / "scene", 3, tiny_meta(tools=tools))
    run_dir = str(fake_run(tmp_path, scene, mesh=False))
    poses = dfslam.read_poses(os.path.join(TINY, "traj.txt"), 3)
    cfg = dataclasses.replace(small_cfg(), device="cpu")
    model = dfslam.SceneModel(cfg, dfslam.load_scene(str(scene)).bound)
    dfslam.save_map(os.path.join(run_dir, "map.pt"), cfg, dfslam.Run({}, model, poses, {}))

    def no_surface(model, bound, voxel, chunk):
        verts = np.zeros((0, 3))
        faces = np.zeros((0, 3), np.int64)
        colours = np.zeros((0, 3), np.uint8)
        return verts, faces, colours

    def grey(model, cfg, K, c2w, depth, v, u, gen, chunk):
        return torch.full((len(u), 3), 0.5), depth[v, u] + 0.01
    meshes = spy("extract_mesh", no_surface, module=reconstruct)
    views = spy("render_at", grey, module=reconstruct)

    assert reconstruct.main([run_dir]) == 0
    assert [c["voxel"] for c in meshes] == [0.02]
    assert len(views) == 1
    assert reconstruct.main([run_dir, "--mesh-voxel", "0.05", "--eval-every", "2"]) == 0
    assert [c["voxel"] for c in meshes] == [0.02, 0.05]
    assert len(views) == 1 + 2
    for call, n in zip(views, [0, 0, 2]):
        torch.testing.assert_close(call["c2w"], torch.tensor(poses[n]).float())
    metrics = json.load(open(os.path.join(run_dir, "metrics.json")))
    assert metrics["depth_l1_cm"] == pytest.approx(1, rel=1e-4)


def test_each_tool_of_a_runs_folder_takes_a_flag_for_each_evaluation_setting(capsys):
    for tool in (evaluate, reconstruct, figures):
        text = help_of(tool.main, capsys)
        for f in dataclasses.fields(reconstruct.EvalConfig):
            assert "--" + f.name.replace("_", "-") in text, (tool.__name__, f.name)


def test_a_run_written_by_an_older_version_is_bad_input_naming_its_file(tmp_path, capsys):
    """A config.json or map.pt whose Config still has a key this version dropped (tracker), or
    a map.pt without the keyframes' poses: one line naming the file, not a traceback."""
    scene = copy_tiny(tmp_path / "scene", 3)
    run = fake_run(tmp_path, scene, mesh=False)
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, "tracker": "lm"}))
    assert evaluate.main([str(run)]) == 2
    err = capsys.readouterr().err
    assert f"{run}/config.json: unknown key(s) ['tracker']" in err, err
    assert len(err.strip().splitlines()) == 1

    model = dfslam.SceneModel(small_cfg(), [[-1.0, 1.0]] * 3)
    result = dfslam.Run({}, model, np.eye(4)[None], {})
    dfslam.save_map(str(run / "map.pt"), small_cfg(), result)
    saved = torch.load(run / "map.pt", weights_only=True)
    saved["config"] = json.dumps({**json.loads(saved["config"]), "tracker": "lm"})
    del saved["keyframe_ids"]
    torch.save(saved, run / "map.pt")
    with pytest.raises(dfslam.InputError, match=r"map.pt: its config: unknown key\(s\)"):
        reconstruct.load_map(str(run / "map.pt"))
    with pytest.raises(dfslam.InputError, match="map.pt: holds no keyframe poses"):
        blend.read_keyframes(str(run))


# ---- The quick start, end to end: dfslam.py, then data/evaluate.py ---------------------------
def test_slow_end_to_end_tiny_tracks_under_1cm_and_writes_its_outputs(tiny_run):
    scene, metrics, out = tiny_run
    assert metrics["n_frames"] == 40
    assert metrics["ate_rmse_cm"] < 1.0
    lines = open(os.path.join(out, "traj_est.txt")).read().splitlines()
    assert len(lines) == 40
    assert all(len(line.split()) == 8 for line in lines)
    first = np.array(lines[0].split(), dtype=float)
    assert np.allclose(first[1:4], scene.poses[0][:3, 3], atol=1e-6)  # frame 0 is the GT origin
    assert len(open(os.path.join(out, "traj_gt.txt")).read().splitlines()) == 40
    for name in ("mesh.ply", "trajectory.png", "map.pt", "view_000001.png", "config.json"):
        assert os.path.getsize(os.path.join(out, name)) > 0
    pngs = sorted(os.listdir(os.path.join(out, "figures")))
    assert pngs == [f"{name}.png" for name in FIGURES]
    steps = figures.read_steps(os.path.join(out, "steps.txt"))
    mapped = np.flatnonzero(~np.isnan(steps["map_loss"]))
    assert list(mapped) == list(range(0, 40, 4)) + [39]  # every 4th frame and the last
    tracked = np.loadtxt(os.path.join(out, "traj_est.txt"))[:, 1:4]
    gap = 100 * np.linalg.norm(tracked - scene.poses[:, :3, 3], axis=1)
    assert np.allclose(steps["dist_cm"], gap, atol=1e-4)  # the printed |t - t_gt|
    as_tracked = dfslam.ate(tracked, scene.poses[:, :3, 3])
    assert metrics["ate_rmse_cm"] == pytest.approx(as_tracked["ate_rmse_cm"], abs=1e-5)
    blended = np.loadtxt(os.path.join(out, "traj_blend.txt"))[:, 1:4]  # ours, by evaluate.py
    assert len(blended) == 40
    blend_ate = dfslam.ate(blended, scene.poses[:, :3, 3])["ate_rmse_cm"]
    assert metrics["blend_ate_rmse_cm"] == pytest.approx(blend_ate, abs=1e-5)
    assert metrics["depth_l1_cm"] < 2
    assert metrics["psnr_db"] > 25


def test_slow_end_to_end_tiny_reconstruction_and_its_evaluation(tiny_run):
    """data/evaluate.py added the mesh metrics to the run's metrics.json; they are those of the
    run's mesh.ply against mesh_gt.ply culled at the ground-truth poses."""
    scene, metrics, out = tiny_run
    assert metrics["acc_cm"] < 2
    assert metrics["comp_cm"] < 2
    assert metrics["comp_ratio_pct"] > 95
    v, f, c = reconstruct.read_ply(os.path.join(out, "mesh.ply"))
    assert len(f) > 1000
    assert c is not None
    run = reconstruct.open_scene(out)
    gt, _ = evaluate.ground_truth(run)
    again = evaluate.mesh_scores(out, run, gt)
    assert again == {k: metrics[k] for k in ("acc_cm", "comp_cm", "comp_ratio_pct")}

    model, cfg, poses = reconstruct.load_map(os.path.join(out, "map.pt"))
    config = json.load(open(os.path.join(out, "config.json")))
    assert config.pop("tools") == {}  # the paper's method: none of ours
    assert cfg == dfslam.as_config(config)
    assert poses.shape == (40, 4, 4)
    est = np.loadtxt(os.path.join(out, "traj_est.txt"))[:, 1:4]
    assert np.allclose(poses[:, :3, 3], est, atol=1e-6)
    x = torch.tensor(scene.poses[10][:3, 3], dtype=torch.float32)[None]
    with torch.no_grad():
        assert model.sdf(x).item() > 0  # a camera centre is in free space


def test_slow_tracking_recovers_a_perturbed_pose(tiny_run):
    scene, _, out = tiny_run
    model, cfg, _ = reconstruct.load_map(os.path.join(out, "map.pt"))
    colour, depth, gt = tiny_frame(scene, 20)
    xi = torch.tensor([0.015, -0.01, 0.01, 0.02, -0.025, 0.015])  # 2.06 cm, 2.07 degrees
    start = gt @ lm_tracker.se3_exp(xi)
    assert (start - gt)[:3, 3].norm() >= 0.02
    cfg = dataclasses.replace(cfg, track_iters=120)
    g = torch.Generator().manual_seed(0)
    T, loss, _ = dfslam.track(model, cfg, scene.K, colour, depth, start, g)
    assert isinstance(loss, float)
    assert (T - gt)[:3, 3].norm() < 3e-3
    relative = T[:3, :3].T @ gt[:3, :3]
    cos = (relative.trace().item() - 1) / 2
    assert math.degrees(math.acos(min(1.0, cos))) < 0.3


# ---- data/: the converters (TUM RGB-D and ScanNet into the scene layout) ---------------------
def tiny_frames(n):
    """The first n frames of data/tiny: colour uint8 (H, W, 3), depth in metres, c2w (4, 4)."""
    scene = dfslam.load_scene(TINY)
    for i in range(n):
        depth = iio.imread(scene.depth_paths[i]).astype(np.float64) / scene.depth_scale
        yield iio.imread(scene.colour_paths[i])[..., :3], depth, scene.poses[i]


def tum_pose_line(t, c2w):
    q = Rotation.from_matrix(c2w[:3, :3]).as_quat()  # scalar last
    return f"{t:.4f} " + " ".join(f"{v:.9f}" for v in [*c2w[:3, 3], *q])


def write_tum(dst, n, drop_depth=(), drop_pose=(), jitter=0.004, camera=True):
    """data/tiny as a TUM RGB-D recording: 30 Hz colour; depth stamps jittered by +-jitter s,
    frames in drop_depth without depth; ground truth 3 ms after the colour, scalar-last
    quaternions, frames in drop_pose without one; depth x 5000; the camera in scene.json."""
    for sub in ("rgb", "depth"):
        (dst / sub).mkdir(parents=True)
    rgb = ["# color images"]
    dep = ["# depth maps"]
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    for i, (colour, depth, c2w) in enumerate(tiny_frames(n)):
        t = 1305031452.0 + i / 30
        iio.imwrite(dst / "rgb" / f"{t:.6f}.png", colour)
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        if i not in drop_depth:
            td = t + jitter * (-1) ** i
            units = np.round(depth * 5000).astype(np.uint16)
            iio.imwrite(dst / "depth" / f"{td:.6f}.png", units)
            dep.append(f"{td:.6f} depth/{td:.6f}.png")
        if i not in drop_pose:
            gt.append(tum_pose_line(t + 0.003, c2w))
    for name, lines in (("rgb.txt", rgb), ("depth.txt", dep), ("groundtruth.txt", gt)):
        (dst / name).write_text("\n".join(lines) + "\n")
    if camera:
        keys = ("fx", "fy", "cx", "cy", "bound")
        own = {k: v for k, v in tiny_meta().items() if k in keys}
        (dst / "scene.json").write_text(json.dumps(own))


def write_scannet(dst, n, bad_pose=None, colour_scale=1):
    """data/tiny as SensReader's export under frames/: N.jpg colour (colour_scale x the depth's
    size), depth in mm, pose/N.txt with -inf in frame bad_pose, intrinsic_color.txt."""
    root = dst / "frames"
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    meta = tiny_meta()
    s = colour_scale
    for i, (colour, depth, c2w) in enumerate(tiny_frames(n)):
        big = Image.fromarray(colour).resize((96 * s, 72 * s))
        iio.imwrite(root / "color" / f"{i}.jpg", np.asarray(big), quality=95)
        iio.imwrite(root / "depth" / f"{i}.png", np.round(depth * 1000).astype(np.uint16))
        pose = np.full((4, 4), -np.inf) if i == bad_pose else c2w
        np.savetxt(root / "pose" / f"{i}.txt", pose)
    K = np.eye(4)  # colour intrinsics of the larger colour image
    K[0, 0] = meta["fx"] * s
    K[1, 1] = meta["fy"] * s
    K[0, 2] = (meta["cx"] + 0.5) * s - 0.5
    K[1, 2] = (meta["cy"] + 0.5) * s - 0.5
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", K)
    (dst / "scene.json").write_text(json.dumps({"bound": meta["bound"]}))


def test_tum_association_with_jittered_stamps_missing_depth_and_missing_poses(tmp_path, capsys):
    prepare = data_script("prepare_tum")
    poses_dropped = (0, 1, 2, 3, 14, 15, 16, 17, 18)
    write_tum(tmp_path / "rec", 20, drop_depth=(3, 7, 8, 9, 10, 11), drop_pose=poses_dropped)
    assert prepare.convert([str(tmp_path / "rec"), str(tmp_path / "out")]) is None
    scene = dfslam.load_scene(str(tmp_path / "out"))
    # depth: frame 3's is missing and frame 2's is 29 ms away, so frame 3 takes it; 7-11 are
    # missing together, so frame 9 has none within 0.08 s (6 and 12 are 96 and 104 ms away);
    # poses: frames 0 and 1 have none within 0.08 s (4 is 133 and 100 ms away) and frame 0 needs
    # one (the map's origin), so the sequence starts at frame 2, which takes frame 4's (67 ms);
    # frame 16 has none (13 and 19 are 100 ms away): a row of NaN
    kept = [2, 3, 4, 5, 6, 7, 8] + list(range(10, 20))
    assert scene.timestamps == [f"{1305031452.0 + i / 30:.6f}" for i in kept]
    truth = list(tiny_frames(20))
    posed = [j for j in range(20) if j not in poses_dropped]
    for k, i in enumerate(kept):
        if i == 16:
            assert np.isnan(scene.poses[k]).all()
        else:
            nearest = min(posed, key=lambda j: abs(j - i))
            assert np.allclose(scene.poses[k], truth[nearest][2], atol=1e-8)  # scalar-last read
    _, depth = dfslam.read_frame(scene, kept.index(3))
    assert torch.allclose(depth.double(), torch.tensor(truth[2][1]), atol=1e-4)  # frame 2's
    assert scene.depth_scale == 5000.0
    assert scene.K == (72.0, 72.0, 47.5, 35.5)
    assert f"wrote {len(kept)} frames" in capsys.readouterr().out


def test_a_tum_segment_is_the_whole_conversions_frames_from_start_on(tmp_path):
    """--start 5 --frames 6: frames 5-10 of the whole conversion (after its first frame with a
    pose), their stamps, poses and images."""
    prepare = data_script("prepare_tum")
    write_tum(tmp_path / "rec", 20, drop_pose=(0, 1))
    prepare.convert([str(tmp_path / "rec"), str(tmp_path / "whole")])
    prepare.convert([str(tmp_path / "rec"), str(tmp_path / "part"), "--start", "5",
                     "--frames", "6"])
    whole = dfslam.load_scene(str(tmp_path / "whole"))
    part = dfslam.load_scene(str(tmp_path / "part"))
    assert part.timestamps == whole.timestamps[5:11]
    assert np.array_equal(part.poses, whole.poses[5:11])
    for k in range(6):
        for name in (f"frame{k:06d}.png", f"depth{k:06d}.png"):
            theirs = name.replace(f"{k:06d}", f"{k + 5:06d}")
            assert np.array_equal(iio.imread(tmp_path / "part" / "results" / name),
                                  iio.imread(tmp_path / "whole" / "results" / theirs))


def test_tum_quaternion_is_scalar_last_as_scipy_reads_it(tmp_path):
    prepare = data_script("prepare_tum")
    write_tum(tmp_path / "rec", 2)
    rotation = Rotation.from_euler("xyz", [10, -20, 30], degrees=True)
    q = " ".join(map(str, rotation.as_quat()))  # (x, y, z, w)
    lines = [f"{1305031452.0 + i / 30:.4f} 1 2 3 {q}" for i in (0, 1)]
    (tmp_path / "rec" / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    prepare.convert([str(tmp_path / "rec"), str(tmp_path / "out")])
    T = np.loadtxt(tmp_path / "out" / "traj.txt")[0].reshape(4, 4)
    assert np.allclose(T[:3, :3], rotation.as_matrix())
    assert np.allclose(T[:3, 3], [1, 2, 3])


def opencv_distort(r, c, intrinsics, distortion):
    """Where OpenCV's lens model images the ray of pixel (r, c): (column, row)."""
    fx, fy, cx, cy = intrinsics
    k1, k2, p1, p2, k3 = distortion
    x = (c - cx) / fx
    y = (r - cy) / fy
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return fx * xd + cx, fy * yd + cy


def test_tum_freiburg_camera_by_name_and_undistortion_by_the_lens_model(tmp_path):
    prepare = data_script("prepare_tum")
    src = tmp_path / "rgbd_dataset_freiburg1_desk"
    write_tum(src, 2, camera=False)
    prepare.convert([str(src), str(tmp_path / "out"), "--frames", "1"])
    meta = json.load(open(tmp_path / "out" / "scene.json"))
    camera = [meta[k] for k in ("fx", "fy", "cx", "cy", "depth_scale")]
    assert camera == [517.3, 516.5, 318.6, 255.3, 5000.0]
    assert meta["config"]["track_weights"] == {"sdf_centre": 6000.0}  # the authors' fr1 weight
    assert meta["config"]["track_iters"] == 15
    assert meta["config"]["map_iters"] == 30  # paper
    kinect = {"depth_noise": list(KINECT)}  # the sensor's, for our tracker only
    assert meta["tools"] == {"evaluate": {"mesh_voxel": 0.01}, "lm_tracker": kinect}
    assert prepare.KINECT_NOISE == KINECT
    assert "depth_noise" not in meta["config"]  # ours, not the paper's: data/lm_tracker.py
    assert len(list((tmp_path / "out" / "results").glob("frame*.png"))) == 1  # --frames 1

    # an image that varies along both axes: undistorted, each pixel holds the value at the point
    # where the lens imaged its ray
    v, u = np.mgrid[:480, :640].astype(float)
    image = np.stack([u, v, u + 2 * v], -1)
    intrinsics, distortion = prepare.CAMERAS["freiburg1"]
    out = prepare.undistort(image, intrinsics, distortion)
    for r, c in [(100, 100), (240, 320), (400, 550), (30, 600)]:
        expect = opencv_distort(r, c, intrinsics, distortion)
        assert np.allclose(out[r, c, :2], expect, atol=1e-3)  # float32 sampling: 1/1000 px
    assert np.allclose(prepare.undistort(image, intrinsics, (0, 0, 0, 0, 0)), image)


def test_tum_bound_from_every_frame_at_the_ground_truth_poses(tmp_path, capsys):
    """Without a bound, the converter boxes the surface that every frame's depth shows at the
    ground-truth poses (0.1st to 99.9th percentile per axis, the cameras, + the margin); without
    ground truth it writes none, and dfslam.py estimates one from the first frame."""
    prepare = data_script("prepare_tum")
    n = 20
    write_tum(tmp_path / "rec", n)
    meta = json.loads((tmp_path / "rec" / "scene.json").read_text())
    given = np.array(meta.pop("bound"))  # data/tiny's room, as its scene.json gives it
    (tmp_path / "rec" / "scene.json").write_text(json.dumps(meta))
    first = sorted((tmp_path / "rec" / "depth").iterdir())[0]
    depth = iio.imread(first)
    depth[[0, 8], [0, 8]] = 45000  # two far readings (9 m, through a window) where it samples
    iio.imwrite(first, depth)
    prepare.convert([str(tmp_path / "rec"), str(tmp_path / "out"), "--bound-margin", "0.1"])
    assert "the measured surface at the ground-truth poses" in capsys.readouterr().out
    bound = np.array(dfslam.load_scene(str(tmp_path / "out")).bound)

    surface = []  # every pixel's surface point, by dfslam's own rays
    tiny = dfslam.load_scene(TINY)
    for colour, depth, c2w in tiny_frames(n):
        v, u = np.nonzero(depth > 0)
        uv = torch.tensor(np.stack([u, v], -1), dtype=torch.float32)
        c2w = torch.tensor(c2w, dtype=torch.float32).expand(len(u), 4, 4)
        rays_o, rays_d = dfslam.pixel_rays(uv, tiny.K, c2w)
        surface.append((rays_o + torch.tensor(depth[v, u])[:, None] * rays_d).numpy())
        assert (bound[:, 0] < rays_o[0].numpy()).all()
        assert (rays_o[0].numpy() < bound[:, 1]).all()
    surface = np.concatenate(surface)
    over_lo = surface > bound[:, 0] - 0.1
    under_hi = surface < bound[:, 1] + 0.1
    inside = (over_lo & under_hi).all(1)
    assert inside.mean() > 0.998  # every 8th pixel's percentiles stand for all pixels
    assert (bound[:, 0] >= given[:, 0] - 0.11).all()
    assert (bound[:, 1] <= given[:, 1] + 0.11).all()
    assert (np.round(bound * 100) == bound * 100).all()  # to the cm

    (tmp_path / "rec" / "groundtruth.txt").unlink()
    prepare.convert([str(tmp_path / "rec"), str(tmp_path / "no_gt")])
    assert "bound" not in json.loads((tmp_path / "no_gt" / "scene.json").read_text())

def test_tum_back_projection_for_the_bound_uses_fx_for_columns_and_fy_for_rows(tmp_path):
    """surface_points against a pixel-by-pixel back-projection, with fx far from fy (fr1's
    differ by 0.8 px; here by 300, so that a swap cannot hide)."""
    prepare = data_script("prepare_tum")
    depth = np.zeros((6, 8), np.uint16)
    depth[1, 2] = 5000  # 1 m at TUM's scale
    depth[4, 6] = 12500  # 2.5 m
    iio.imwrite(tmp_path / "d.png", depth)
    camera = prepare.Camera(None, (300.0, 600.0, 3.5, 2.5), None, 5000.0, None)
    c2w = np.eye(4)
    c2w[:3, 3] = [1, 2, 3]
    points = prepare.surface_points(str(tmp_path / "d.png"), c2w, camera, every=1)
    expected = []
    for v, u, z in ((1, 2, 1.0), (4, 6, 2.5)):
        x = (u - 3.5) / 300 * z  # columns: fx
        y = (v - 2.5) / 600 * z  # rows: fy
        expected.append([x + 1, y + 2, z + 3])
    assert np.allclose(points, expected)


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_into_a_log_is_a_line_each_tenth_and_on_a_terminal_one_line_rewritten():
    layout = data_script("scene_layout")
    log = io.StringIO()
    for k in range(25):
        layout.progress(k, 25, out=log)
    lines = log.getvalue().splitlines()
    assert len(lines) == 10
    assert lines[0] == "converted frame 3 of 25 (12 %)"
    assert lines[-1] == "converted frame 25 of 25 (100 %)"
    screen = Terminal()
    for k in range(25):
        layout.progress(k, 25, out=screen)
    text = screen.getvalue()
    assert text.count("\r") == 25
    assert text.count("\n") == 1
    assert text.endswith("25 of 25\n")


def test_tum_depth_scale_a_flag_over_scene_json_over_tums_and_the_bound_uses_it(tmp_path):
    prepare = data_script("prepare_tum")
    src = tmp_path / "recording"
    src.mkdir()
    own = {"fx": 500.0, "fy": 500.0, "cx": 319.5, "cy": 239.5}

    def scale(flag, meta):
        (src / "scene.json").write_text(json.dumps(meta))
        args = argparse.Namespace(camera=None, distortion=None, bound=None, depth_scale=flag)
        return prepare.camera_of(str(src), args).depth_scale
    assert scale(None, own) == 5000.0
    assert scale(None, {**own, "depth_scale": 1000.0}) == 1000.0
    assert scale(2000.0, {**own, "depth_scale": 1000.0}) == 2000.0

    depth = np.zeros((6, 8), np.uint16)
    depth[1, 2] = 1000  # 1 m at a scale of 1000
    iio.imwrite(tmp_path / "d.png", depth)
    camera = prepare.Camera(None, (300.0, 600.0, 3.5, 2.5), None, 1000.0, None)
    points = prepare.surface_points(str(tmp_path / "d.png"), np.eye(4), camera, every=1)
    assert points[:, 2].tolist() == [1.0]


def test_tum_sdf_centre_weight_goes_into_both_trackings_and_mappings_weights():
    prepare = data_script("prepare_tum")
    default = dfslam.Config()
    for freiburg, weight in prepare.SDF_CENTRE.items():
        cfg = dfslam.as_config(prepare.scene_config(freiburg))
        assert cfg.track_weights == default.track_weights._replace(sdf_centre=weight)
        assert cfg.map_weights == default.map_weights._replace(sdf_centre=weight)


def test_tum_undistorted_colour_is_rounded_to_8_bits(tmp_path):
    prepare = data_script("prepare_tum")
    write_tum(tmp_path / "rec", 1)
    lens = ["0.3", "-0.2", "0.01", "0.01", "0.1"]
    prepare.convert([str(tmp_path / "rec"), str(tmp_path / "out"), "--distortion", *lens])
    raw = next(tiny_frames(1))[0]
    meta = tiny_meta()
    intrinsics = tuple(meta[k] for k in ("fx", "fy", "cx", "cy"))
    exact = prepare.undistort(raw, intrinsics, [float(k) for k in lens])
    written = iio.imread(tmp_path / "out" / "results" / "frame000000.png").astype(float)
    assert np.abs(written - exact).max() <= 0.5 + 1e-3
    assert abs((written - exact).mean()) < 0.1  # truncation would be 0.5 low on average


def test_scannet_frames_count_from_the_first_frame_with_a_pose(tmp_path):
    prepare = data_script("prepare_scannet")
    write_scannet(tmp_path / "scene0000_00", 8)
    for i in (0, 1):
        np.savetxt(tmp_path / "scene0000_00" / "frames" / "pose" / f"{i}.txt",
                   np.full((4, 4), -np.inf))
    prepare.convert([str(tmp_path / "scene0000_00"), str(tmp_path / "out"), "--frames", "3"])
    assert dfslam.load_scene(str(tmp_path / "out")).timestamps == ["2", "3", "4"]


# ---- real frames: three of TUM RGB-D fr1/rpy (data/freiburg1_rpy, CC BY 4.0) -----------------
FR1_RPY = os.path.join(HERE, "data", "freiburg1_rpy")


@pytest.fixture(scope="module")
def fr1_rpy(tmp_path_factory):
    """data/freiburg1_rpy converted as a user would: the converted folder."""
    dst = tmp_path_factory.mktemp("fr1_rpy") / "scene"
    data_script("prepare_tum").convert([FR1_RPY, str(dst)])
    return dst


def test_real_fr1_rpy_association_takes_the_nearest_depth_and_pose(fr1_rpy):
    """The Kinect's colour and depth stamps drift against each other: colour 1305031240.893685
    is 14.3 ms from depth .879410 and 14.8 ms from .908450, so it takes .879410, the depth of
    the frame before it, as the peers' nearest-stamp rule does (depth .908450 goes unused)."""
    scene = dfslam.load_scene(str(fr1_rpy))
    assert scene.timestamps == ["1305031240.861634", "1305031240.893685", "1305031240.929673"]
    depth_files = ["1305031240.879410", "1305031240.879410", "1305031240.942319"]
    for k, name in enumerate(depth_files):
        copied = (fr1_rpy / "results" / f"depth{k:06d}.png").read_bytes()
        assert copied == open(os.path.join(FR1_RPY, "depth", f"{name}.png"), "rb").read()

    # the ground-truth lines nearest each colour stamp (1.4, 0.7 and 3.3 ms away)
    nearest = [
        "1.2990 0.6165 1.5810 0.5585 0.5403 -0.4402 -0.4499",
        "1.2979 0.6163 1.5784 0.5617 0.5471 -0.4326 -0.4450",
        "1.2961 0.6164 1.5738 0.5716 0.5599 -0.4166 -0.4316",
    ]
    for pose, line in zip(scene.poses, nearest):
        t = np.array(line.split()[:3], float)
        q = np.array(line.split()[3:], float)
        assert np.allclose(pose[:3, 3], t)
        assert np.allclose(pose[:3, :3], Rotation.from_quat(q).as_matrix())  # scalar last


def test_real_fr1_rpy_camera_depth_holes_and_settings(fr1_rpy):
    scene = dfslam.load_scene(str(fr1_rpy))
    assert (scene.H, scene.W) == (480, 640)
    assert scene.K == (517.3, 516.5, 318.6, 255.3)  # TUM's freiburg1, found by the name
    assert scene.depth_scale == 5000.0
    assert scene.config["crop_edge"] == 8
    assert scene.config["track_weights"] == {"sdf_centre": 6000.0}  # the authors' fr1 value
    _, depth = dfslam.read_frame(scene, 0)
    holes = (depth == 0).float().mean().item()
    assert 0.15 < holes < 0.25  # a real Kinect frame: a fifth of its pixels measure nothing
    assert 0.4 < depth[depth > 0].min()
    assert depth.max() < 5.3  # metres

    bound = np.array(scene.bound)  # from the three frames' depth at the ground-truth poses
    for pose in scene.poses:
        centre = pose[:3, 3]
        assert ((bound[:, 0] < centre) & (centre < bound[:, 1])).all()
    assert (bound[:, 1] - bound[:, 0] < 8).all()  # the far readings (5.2 m) left out or near


def test_real_fr1_rpy_undistortion_matches_scipys_bilinear_within_a_grey_level(fr1_rpy):
    """The sampler built once per sequence gives what scipy's map_coordinates gives at the lens
    model's points, within one grey level after rounding, on a real frame; and the lens moves
    the corners: k1 = 0.26 and k3 = 1.16 shift them by several pixels."""
    from scipy.ndimage import map_coordinates
    prepare = data_script("prepare_tum")
    raw = iio.imread(os.path.join(FR1_RPY, "rgb", "1305031240.861634.png"))[..., :3]
    rows, cols = prepare.lens_map(480, 640, *prepare.CAMERAS["freiburg1"])
    slow = np.stack([
        map_coordinates(raw[..., c].astype(float), [rows, cols], order=1, mode="nearest")
        for c in range(3)
    ], -1)
    written = iio.imread(fr1_rpy / "results" / "frame000000.png")
    assert np.abs(written.astype(int) - np.round(slow)).max() <= 1
    grid_rows, grid_cols = np.mgrid[:480, :640]
    shift = np.hypot(rows - grid_rows, cols - grid_cols)
    assert shift[0, 0] > 5
    assert shift[240, 320] < 0.5  # pixels: the corner moves, the middle not
    corner = np.abs(written[:60, :80].astype(int) - raw[:60, :80]).mean()
    assert corner > 5  # grey levels: the written corner is not the raw one


def test_scannet_integer_names_larger_colour_and_an_unknown_pose(tmp_path):
    prepare = data_script("prepare_scannet")
    write_scannet(tmp_path / "scene0181_00", 12, bad_pose=5, colour_scale=2)
    prepare.convert([str(tmp_path / "scene0181_00"), str(tmp_path / "out")])
    scene = dfslam.load_scene(str(tmp_path / "out"))
    assert scene.timestamps == [str(i) for i in range(12)]  # 10 and 11 after 9, not after 1
    assert scene.K == pytest.approx((72.0, 72.0, 47.5, 35.5))
    assert (scene.H, scene.W) == (72, 96)
    assert np.isnan(scene.poses[5]).all()
    assert np.isfinite(scene.poses[6]).all()
    truth = list(tiny_frames(12))
    colour, depth = dfslam.read_frame(scene, 11)  # 192 x 144 colour resized to 96 x 72
    assert torch.allclose(depth.double(), torch.tensor(truth[11][1]), atol=6e-4)
    assert (colour - torch.tensor(truth[11][0] / 255.0)).abs().mean() < 0.03
    assert np.allclose(scene.poses[10], truth[10][2], atol=1e-6)
    assert scene.config["track_weights"] == {"sdf_centre": 500.0}  # the authors' scene0181
    assert scene.tools == {"evaluate": {"mesh_voxel": 0.02}}  # the authors' ScanNet meshes


def test_tiny_through_both_converters_gives_back_its_frames_camera_and_poses(tmp_path):
    """data/tiny written as a TUM recording and as a ScanNet export, converted back: the same
    frames (TUM's 0.2 mm depth steps, ScanNet's mm and jpg aside), camera and poses."""
    n = 6
    tiny = dfslam.load_scene(TINY)
    write_tum(tmp_path / "tum", n)
    write_scannet(tmp_path / "scannet", n, bad_pose=3)
    data_script("prepare_tum").convert([str(tmp_path / "tum"), str(tmp_path / "from_tum")])
    data_script("prepare_scannet").convert([str(tmp_path / "scannet"), str(tmp_path / "from_sn")])
    for name, depth_step, colour_err in (("from_tum", 2e-4, 0), ("from_sn", 1e-3, 0.03)):
        scene = dfslam.load_scene(str(tmp_path / name))
        assert (scene.H, scene.W) == (tiny.H, tiny.W)
        assert np.allclose(scene.K, tiny.K)
        assert np.array_equal(scene.bound, tiny.bound)
        for i in range(n):
            colour, depth = dfslam.read_frame(scene, i)
            colour0, depth0 = dfslam.read_frame(tiny, i)
            assert (depth - depth0).abs().max() <= depth_step / 2 + 1e-6
            assert (colour - colour0).abs().mean() <= colour_err
            if name == "from_sn" and i == 3:
                assert np.isnan(scene.poses[i]).all()
            else:
                assert np.allclose(scene.poses[i], tiny.poses[i], atol=1e-8)


def break_converter_input(src, dst, script, setup):
    if script == "prepare_tum" and setup != "missing":
        write_tum(src, 2, camera=setup != "no camera")
    if setup == "no depth list":
        (src / "depth.txt").unlink()
    if setup == "missing depth image":
        next((src / "depth").iterdir()).unlink()
    if setup == "sizes differ":
        second = sorted((src / "rgb").iterdir())[1]
        iio.imwrite(second, np.zeros((36, 48, 3), np.uint8))
    if setup == "not empty":
        dst.mkdir()
        (dst / "old.txt").write_text("x")
    if setup == "count":
        write_scannet(src, 3)
        (src / "frames" / "depth" / "2.png").unlink()
    if setup == "no poses known":
        write_scannet(src, 2)
        for i in range(2):
            np.savetxt(src / "frames" / "pose" / f"{i}.txt", np.full((4, 4), -np.inf))


@pytest.mark.parametrize("script,setup,message", [
    ("prepare_tum", "missing", "no such folder"),
    ("prepare_tum", "no camera", "no camera"),
    ("prepare_tum", "no depth list", "depth.txt"),
    ("prepare_tum", "not empty", "not empty"),
    ("prepare_tum", "missing depth image", "No such file"),
    ("prepare_tum", "sizes differ", "48x36, but the first frame is 96x72"),
    ("prepare_scannet", "missing", "no such folder"),
    ("prepare_scannet", "count", "want as many of each"),
    ("prepare_scannet", "no poses known", "no frame has a finite pose"),
])
def test_converters_exit_2_with_one_line_on_bad_input(tmp_path, capsys, script, setup, message):
    src = tmp_path / "src"
    dst = tmp_path / "dst"
    break_converter_input(src, dst, script, setup)
    module = data_script(script)
    assert module.run_main(module.convert, [str(src), str(dst)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


# ---- data/make_tiny.py -----------------------------------------------------------------------
def test_make_tiny_regenerates_the_bundled_scene(tmp_path):
    make_tiny = data_script("make_tiny")
    make_tiny.main(["--out", str(tmp_path), "--frames", "2"])  # the same first two frames
    names = ("results/frame000001.png", "results/depth000001.png", "mesh_gt.ply", "scene.json")
    for name in names:
        made = (tmp_path / name).read_bytes()
        assert made == open(os.path.join(TINY, name), "rb").read(), name
    first = open(os.path.join(TINY, "traj.txt")).read().splitlines()[:2]
    assert (tmp_path / "traj.txt").read_text().splitlines() == first


def steps(poses):
    """Metres moved from each frame to the next."""
    return np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)


def test_make_tiny_makes_harder_rooms(tmp_path):
    """--speed scales the motion a frame, --path draws another walk at the same pace, --objects
    adds small objects the SDF sees, --photo textures the room with photographs."""
    make_tiny = data_script("make_tiny")
    fast = steps(make_tiny.trajectory(5, 2.0))
    slow_every_other = steps(make_tiny.trajectory(10)[::2])
    assert np.allclose(fast / slow_every_other, 1, atol=0.02)  # twice as fast
    walks = [make_tiny.trajectory(60, 1.2, path) for path in (0, 1, 2)]
    assert all(0.017 < steps(w).min() and steps(w).max() < 0.03 for w in walks)  # metres
    for a in range(3):
        for b in range(a):
            assert np.abs(walks[a][:, :3] - walks[b][:, :3]).max() > 0.1  # apart somewhere

    rng = np.random.default_rng(0)
    obj = {**make_tiny.make_objects(rng), "extra": make_tiny.extra_objects(rng, 3)}
    centres = np.array([c for _, c, _ in obj["extra"]])
    assert make_tiny.part_sdfs(centres, obj).argmin(-1).tolist() == [5, 6, 7]

    small = ["--frames", "1", "--width", "32", "--height", "24", "--gt-voxel", "0.1"]
    for flags, out in (([], "plain"), (["--photo", "--objects", "13"], "hard")):
        make_tiny.main(["--out", str(tmp_path / out), *small, *flags])
    plain = iio.imread(tmp_path / "plain" / "results" / "frame000000.png").astype(int)
    hard = iio.imread(tmp_path / "hard" / "results" / "frame000000.png").astype(int)
    assert plain.shape == hard.shape == (24, 32, 3)
    changed = np.abs(plain - hard).max(-1) > 10
    assert changed.mean() > 0.5  # most pixels differ: photographs, not the procedural textures
    plain_depth = iio.imread(tmp_path / "plain" / "results" / "depth000000.png")
    hard_depth = iio.imread(tmp_path / "hard" / "results" / "depth000000.png")
    assert (plain_depth != hard_depth).any()  # the objects stand in the view
