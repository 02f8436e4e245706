"""Tests for dfslam.py and the converters in data/: each equation against a slow, obvious
computation, the properties the paper states, and end-to-end runs on data/tiny.

    python -m pytest -q                  # everything
    python -m pytest -q -k "not slow"    # without the tests that run SLAM (names with 'slow')
"""
import dataclasses
import importlib.util
import json
import math
import os
import shutil
import sys

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import dfslam

HERE = os.path.dirname(os.path.abspath(__file__))
TINY = os.path.join(HERE, "data", "tiny")
ROOM0 = [[-2.9, 8.9], [-3.2, 5.5], [-3.5, 3.3]]  # the authors' Replica room0 bound (m)


def data_script(name):
    """Import data/<name>.py (the converters and make_tiny are scripts, not a package)."""
    sys.path.insert(0, os.path.join(HERE, "data"))  # they import data/scene_layout.py
    spec = importlib.util.spec_from_file_location(name, os.path.join(HERE, "data", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---- the slow, obvious versions -----------------------------------------------------------
def slow_trilinear(grid, u, align_corners, border):
    """One point at a time, eight corners at a time: grid (1, C, D, H, W), u (3,) -> (C,)."""
    _, C, D, H, W = grid.shape
    pos = []
    for coord, size in zip(u.tolist(), (W, H, D)):
        p = (coord + 1) / 2 * (size - 1) if align_corners else ((coord + 1) * size - 1) / 2
        pos.append(min(max(p, 0.0), size - 1) if border else p)
    out = torch.zeros(C, dtype=grid.dtype)
    x0, y0, z0 = (math.floor(p) for p in pos)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                x, y, z = x0 + dx, y0 + dy, z0 + dz
                if 0 <= x < W and 0 <= y < H and 0 <= z < D:
                    w = ((pos[0] - x0) if dx else (1 - pos[0] + x0)) * \
                        ((pos[1] - y0) if dy else (1 - pos[1] + y0)) * \
                        ((pos[2] - z0) if dz else (1 - pos[2] + z0))
                    out += w * grid[0, :, z, y, x]
    return out


def slow_weights(sdf, beta):
    """Eq. (2)-(3), one ray and one sample at a time."""
    R, S = sdf.shape
    w = torch.zeros_like(sdf)
    for r in range(R):
        trans = 1.0
        for i in range(S):
            sigma = 1 - math.exp(-beta / (1 + math.exp(beta * sdf[r, i].item())))
            w[r, i] = sigma * trans
            trans *= 1 - sigma + 1e-10
    return w


def small_cfg(**kw):
    base = dict(param_budget=100_000, coeff_reso=16, scene_reso_g=64, scene_reso_a=64,
                n_strat=12, n_surf=8)
    return dfslam.Config(**{**base, **kw})


# ---- Sec. 3.1: factor grids -----------------------------------------------------------------
@pytest.mark.parametrize("align_corners", [True, False])
def test_both_lookups_match_the_hand_written_eight_corner_one(align_corners):
    g = torch.Generator().manual_seed(1)
    grid = torch.randn(1, 3, 4, 5, 6, generator=g, dtype=torch.float64)
    u = torch.rand(40, 3, generator=g, dtype=torch.float64) * 2.4 - 1.2  # some outside: border
    u[:3] = torch.tensor([[-1.0, -1, -1], [1, 1, 1], [1, -1, 1]], dtype=torch.float64)  # corners
    if align_corners:  # how the basis is looked up: periodic coordinates, inside the grid
        u = u.clamp(-1, 1)
    slow = torch.stack([slow_trilinear(grid, p, align_corners, border=True) for p in u])
    torch.testing.assert_close(dfslam.trilinear(grid, (u + 1) / 2, align_corners), slow)
    torch.testing.assert_close(dfslam.trilinear_stacked(grid, (u + 1) / 2, align_corners, 3), slow)


@pytest.mark.parametrize("threads", [1, 3])
def test_stacked_lookup_equals_3d_grid_sample_with_gradients_on_any_thread_count(threads):
    """The CPU fast path against the paper's lookup: values and both gradients; and the same
    bits whatever the thread count, since the points' split is fixed."""
    g = torch.Generator().manual_seed(5)
    grid = torch.randn(1, 2, 7, 5, 6, generator=g, dtype=torch.float64)  # uneven sizes
    u = torch.rand(41, 3, generator=g, dtype=torch.float64)  # in [0, 1]; 41: uneven split
    cotangent = torch.randn(41, 2, generator=g, dtype=torch.float64)
    results, before = [], torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for lookup in (lambda G, p: dfslam.trilinear_stacked(G, p, True, 4), lambda G, p:
                       dfslam.trilinear(G, p, True), lambda G, p: dfslam.trilinear_stacked(
                           G.float(), p.float(), True, 4).double()):
            G, p = grid.clone().requires_grad_(), u.clone().requires_grad_()
            lookup(G, p).backward(cotangent)
            results.append((lookup(G, p).detach(), G.grad, p.grad))
    finally:
        torch.set_num_threads(before)
    for fast, slow in zip(*results[:2]):
        torch.testing.assert_close(fast, slow)
    one_thread = dfslam.trilinear_stacked(grid.float(), u.float(), True, 4)
    assert torch.equal(results[2][0].float(), one_thread)  # float32: the same bits


def test_trilinear_at_grid_nodes_returns_node_values():
    grid = torch.arange(2 * 3 * 4 * 5, dtype=torch.float32).view(1, 2, 3, 4, 5)
    u = torch.tensor([[1.0, 1 / 3, 1.0]])  # node (x=4, y=1, z=2) of a 5 x 4 x 3 grid
    torch.testing.assert_close(dfslam.trilinear(grid, u, True)[0], grid[0, :, 2, 1, 4])
    torch.testing.assert_close(dfslam.trilinear_stacked(grid, u, True, 2)[0], grid[0, :, 2, 1, 4])


def test_periodic_coords_tile_the_scene():
    origin, period = torch.zeros(3), torch.tensor(0.7)
    x = torch.rand(100, 3) * 3
    u = dfslam.periodic_coords(x, origin, period)
    torch.testing.assert_close(u, dfslam.periodic_coords(x + period, origin, period), atol=1e-5,
                               rtol=0)
    assert u.min() >= 0 and u.max() < 1
    # a point a quarter period in sits a quarter of the way across its tile
    torch.testing.assert_close(dfslam.periodic_coords(torch.full((1, 3), 0.175), origin, period),
                               torch.full((1, 3), 0.25))


def test_feature_is_basis_times_coefficient_and_sdf_is_eq1():
    model = dfslam.SceneModel(small_cfg(), [[-1, 1], [-1, 1.5], [0, 2]]).double()
    g = torch.Generator().manual_seed(2)
    for p in model.parameters():
        p.data = torch.randn(p.shape, generator=g, dtype=torch.float64)
    field = model.geo
    x = torch.rand(40, 3, generator=g, dtype=torch.float64) * 2.2 + torch.tensor([-1.1, -1.1, -0.1])
    x[:2] = torch.tensor([[-1.2, 1.6, 2.1], [1.05, -1.02, -0.05]])  # outside: border padding
    lo, hi = field.bound[:, 0], field.bound[:, 1]
    for k, p in enumerate(x):
        b = torch.cat([slow_trilinear(B, ((p - lo) % P / (P / 2) - 1).clamp(-1, 1), True, False)
                       for B, P in zip(field.basis, field.periods)])
        c = slow_trilinear(field.coeff, 2 * (p - lo) / (hi - lo) - 1, False, True)
        torch.testing.assert_close(field(x)[k], b * c)  # Hadamard product, 18 channels
    torch.testing.assert_close(model.sdf(x), model.geo_decoder(field(x))[:, 0])  # Eq. (1)
    assert field(x).shape == (40, 18)


def test_parameter_count_is_independent_of_scene_size():
    """The paper's Fig. 7 claim: model size does not grow with the map."""
    room0 = np.array(ROOM0)
    cfg = dfslam.Config(geo_hidden=0)  # the authors' linear geometry decoder
    count = lambda b: sum(p.numel() for p in dfslam.SceneModel(cfg, b).parameters())
    assert count(room0) == 10_627_846  # the authors' code at their room0 bound
    assert count(room0 * 2) == count(room0) == count(room0 * 4)


def test_parameter_count_matches_the_papers_table5_and_fig7():
    """Table 5's "10.15 MB" is the parameter count / 2^20 at ESLAM's room0 bound; Fig. 7: the
    count does not grow with the scene (cubes of 5, 10, 20 and 40 m, the README's table), while
    a dense grid of the same channels at room0's finest cells would grow with its volume."""
    cfg = dfslam.Config(geo_hidden=0)
    count = lambda b: sum(p.numel() for p in dfslam.SceneModel(cfg, b).parameters())
    eslam_room0 = [[-1.9, 7.9], [-2.2, 4.5], [-2.5, 2.3]]
    assert count(eslam_room0) == 10_646_962 and round(10_646_962 / 2 ** 20, 2) == 10.15
    cubes = [count([[0, m]] * 3) for m in (5, 10, 20, 40)]
    assert cubes == [10_645_242] * 4
    paper = dfslam.Config()  # the paper's hidden-layer geometry decoder: 1,263 more
    assert sum(p.numel() for p in dfslam.SceneModel(paper, [[0, 5]] * 3).parameters()) == \
        10_645_242 + 1_263


# ---- the paper's ablations (Tables 6-8) as Config switches ----------------------------------
def ray_batch(g):
    o = torch.zeros(64, 3)
    d = torch.nn.functional.normalize(torch.randn(64, 3, generator=g), dim=-1)
    return o, d, torch.sort(torch.rand(64, 16, generator=g) * 0.9, -1).values


def test_shared_grids_let_the_colour_loss_reach_the_geometry():
    g = torch.Generator().manual_seed(8)
    for shared in (False, True):
        model = dfslam.SceneModel(small_cfg(shared_grids=shared), [[-1, 1]] * 3)
        rgb, _, _ = dfslam.render_rays(model, *ray_batch(g), beta=10.0, detach_color_weights=True)
        ((rgb - 0.3) ** 2).mean().backward()
        grad = model.geo.coeff.grad
        assert (grad is not None and grad.abs().sum() > 0) == shared
        assert (model.app is model.geo) == shared
    separate = sum(p.numel() for p in dfslam.SceneModel(small_cfg(), [[-1, 1]] * 3).parameters())
    shared = sum(p.numel() for p in model.parameters())
    assert shared < 0.55 * separate  # one grid set instead of two


def test_single_level_basis_keeps_the_parameter_budget():
    room0 = [[-2.9, 8.9], [-3.2, 5.5], [-3.5, 3.3]]
    full = dfslam.SceneModel(dfslam.Config(), room0)
    single = dfslam.SceneModel(dfslam.Config(basis_dims=(18,), basis_resos=(128,),
                                             freq_bands=(8.0,)), room0)
    assert len(single.geo.basis) == 1 and single.geo.basis[0].shape[1] == 18
    n_full, n_single = (sum(p.numel() for p in m.parameters()) for m in (full, single))
    assert abs(n_single - n_full) / n_full < 0.05
    # the single level keeps the finest resolution: period / cells the same as the finest level
    cell = lambda m: (m.geo.periods[-1] / (m.geo.basis[-1].shape[-1] - 1)).item()
    assert abs(cell(single) / cell(full) - 1) < 0.05


def test_volume_rendering_equals_feature_integration_only_for_a_linear_decoder():
    g = torch.Generator().manual_seed(9)
    torch.manual_seed(9)  # the decoders' default initialisation
    model = dfslam.SceneModel(small_cfg(), [[-1, 1]] * 3)
    for p in model.app.parameters():
        p.data = torch.randn(p.shape, generator=g)
    model.geo_decoder = torch.nn.Linear(18, 1)  # s = 0.3 everywhere: weights spread along rays
    torch.nn.init.zeros_(model.geo_decoder.weight)
    torch.nn.init.constant_(model.geo_decoder.bias, 0.3)
    rays = ray_batch(g)
    render = lambda vr: dfslam.render_rays(model, *rays, beta=10.0, detach_color_weights=True,
                                           volume_rendering=vr)[0]
    assert (render(True) - render(False)).abs().max() > 1e-3  # GELU and sigmoid: they differ
    model.color_decoder = torch.nn.Linear(18, 3, bias=False)
    torch.testing.assert_close(render(True), render(False))


def test_basis_resolutions_rise_linearly_and_fill_the_budget():
    cfg = dfslam.Config()
    cells = dfslam.cells_by_aspect(32 ** 3, [11.8, 8.7, 6.8])
    assert cells == [43, 31, 25]  # the authors' room0 coefficient grid
    resos = dfslam.basis_resolutions(cfg.basis_dims, cfg.basis_resos,
                                     cfg.param_budget - 18 * int(np.prod(cells)))
    assert resos == [25, 39, 54, 69, 84, 99]
    assert np.allclose(np.diff(resos), np.diff(resos).mean(), atol=1.5)


# ---- Eq. (2)-(4): weights and depth ---------------------------------------------------------
def test_weights_match_per_sample_loop():
    sdf = torch.randn(6, 15, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    torch.testing.assert_close(dfslam.sdf_to_weights(sdf, 10.0), slow_weights(sdf, 10.0))


def plane_rays(D, n_samples=64, tr=0.06):
    """Samples z (R, S) around a plane at depth D (R,), and its exact SDF in units of tr."""
    z = torch.linspace(0, 1, n_samples)[None] * (D[:, None] + 3 * tr)
    return z, (D[:, None] - z) / tr


def test_weights_on_a_plane_are_nonnegative_sum_to_one_and_peak_at_the_surface():
    D = torch.tensor([0.5, 1.0, 2.5])
    z, sdf = plane_rays(D)
    w = dfslam.sdf_to_weights(sdf, 10.0)
    assert (w >= 0).all() and (w.sum(-1) <= 1 + 1e-6).all()
    assert (w.sum(-1) > 0.99).all()  # an opaque plane: all the light ends on it
    step = z[:, 1] - z[:, 0]
    peak = z[torch.arange(3), w.argmax(-1)]
    assert ((peak - D).abs() <= 2 * step).all()  # the peak is at the surface's samples


def test_rendered_depth_matches_loop():
    g = torch.Generator().manual_seed(4)
    w, z = torch.rand(5, 9, generator=g), torch.rand(5, 9, generator=g).cumsum(-1)
    slow = torch.tensor([sum(w[r, i] * z[r, i] for i in range(9)) for r in range(5)])
    torch.testing.assert_close(dfslam.render_depth(w, z), slow)


def test_fitted_plane_surface_within_1mm():
    """Fit the geometry to a tilted plane with the method's own losses: the SDF's zero crossing
    lands within 1 mm of the plane. Rendered depth, Eq. (4), sits a little in front of it: with
    beta = 10 and these samples, opacity builds up ahead of the zero crossing, and the authors'
    weights let the SDF terms (2000) outvote the depth term (0.1)."""
    torch.manual_seed(0)
    cfg = small_cfg()
    model = dfslam.SceneModel(cfg, [[-1.5, 1.5], [-1.5, 1.5], [-0.5, 2.5]])
    g = torch.Generator().manual_seed(0)
    K = (50.0, 50.0, 31.5, 31.5)
    n = torch.tensor([0.3, -0.2, -1.0]) / torch.tensor([0.3, -0.2, -1.0]).norm()

    def depth_of(uv):  # z-depth of the plane n.x = -1.5 seen from the identity camera
        d = torch.stack([(uv[:, 0] - K[2]) / K[0], (uv[:, 1] - K[3]) / K[1],
                         torch.ones(len(uv))], -1)
        return 1.5 / -(d @ n)

    opt = torch.optim.Adam(model.parameters(), lr=0.02, betas=cfg.map_betas)
    for _ in range(150):
        uv = torch.randint(0, 64, (300, 2), generator=g)
        loss, _ = dfslam.frame_loss(model, cfg, K, uv, torch.eye(4).expand(300, 4, 4),
                                    torch.full((300, 3), 0.5), depth_of(uv.float()), g,
                                    weights=cfg.map_weights, outlier=float("inf"))
        opt.zero_grad()
        loss.backward()
        opt.step()
    uv = torch.randint(8, 56, (500, 2), generator=g)
    D = depth_of(uv.float())
    with torch.no_grad():
        o, d = dfslam.pixel_rays(uv.float(), K, torch.eye(4).expand(500, 4, 4))
        zz = D[:, None] + torch.linspace(-0.06, 0.06, 1201)[None]  # 0.1 mm steps
        s = model.sdf((o[:, None] + zz[..., None] * d[:, None]).reshape(-1, 3)).view(zz.shape)
        crossing = zz[torch.arange(500), (s > 0).sum(-1).clamp(max=1200)]
        z = dfslam.sample_z(D, n_strat=12, n_surf=8, far=1.2, halfwidth=1.5, tr=cfg.tr, gen=g)
        _, depth, _ = dfslam.render_rays(model, o, d, z, beta=cfg.beta, detach_color_weights=True)
    assert (crossing - D).abs().median() < 1e-3
    bias = (depth - D).median()
    assert -cfg.tr / 4 < bias < 0


# ---- Eq. (5)-(6): feature integration ------------------------------------------------------
def test_feature_integration_matches_loop_and_commutes_with_a_linear_decoder():
    g = torch.Generator().manual_seed(5)
    w, f = torch.rand(4, 7, generator=g), torch.randn(4, 7, 18, generator=g)
    slow = torch.stack([sum(w[r, i] * f[r, i] for i in range(7)) for r in range(4)])
    torch.testing.assert_close(dfslam.integrate_features(w, f), slow)  # Eq. (5)
    A = torch.nn.Linear(18, 3, bias=False)
    torch.testing.assert_close(A(dfslam.integrate_features(w, f)),  # decode the ray feature
                               dfslam.integrate_features(w, A(f)))  # = integrate decoded colour


# ---- Eq. (7)-(11): losses -------------------------------------------------------------------
def test_sample_masks_partition_the_samples():
    tr = 0.06
    D = torch.tensor([1.0])
    z = torch.tensor([[0.5, 0.93, 0.95, 0.97, 0.99, 1.0, 1.02, 1.03, 1.05, 1.07, 2.0]])
    front, center, tail = dfslam.sample_masks(z, D, tr=tr, centre_band=0.4)
    back = z > D + tr
    assert front.tolist()[0] == [True, True, False, False, False, False, False, False, False, False,
                                 False]
    assert center.tolist()[0] == [False, False, False, False, True, True, True, False, False,
                                  False, False]
    assert tail.tolist()[0] == [False, False, True, True, False, False, False, True, True, False,
                                False]
    total = front.int() + center.int() + tail.int() + back.int()
    assert (total == 1).all()  # every sample in exactly one band
    # on the edges (exact in binary): |z - D| = band tr is tail (strict, as the authors), = tr too
    edge = torch.tensor([[1 - 0.03125, 1 + 0.03125, 1 - 0.0625, 1 + 0.0625]])
    front, center, tail = dfslam.sample_masks(edge, D, tr=0.0625, centre_band=0.5)
    assert tail.all() and not center.any() and not front.any()


def test_loss_terms_match_per_ray_loops():
    g = torch.Generator().manual_seed(6)
    R, S, tr = 5, 30, 0.06
    D = 0.5 + torch.rand(R, generator=g)
    z = torch.sort(torch.rand(R, S, generator=g) * 1.2 * D[:, None] + 0.0, -1).values
    sdf = torch.randn(R, S, generator=g)
    rgb, C = torch.rand(R, 3, generator=g), torch.rand(R, 3, generator=g)
    depth = D + 0.01 * torch.randn(R, generator=g)
    valid = torch.tensor([True, True, False, True, True])
    seen = torch.tensor([True, True, True, False, True])  # the colour term's rays
    terms = dfslam.loss_terms(rgb, depth, sdf, z, C, D, seen, valid, tr=tr, centre_band=0.4)
    per_ray = {"fs": [], "center": [], "tail": []}
    for r in range(R):
        if not valid[r]:
            continue
        fs, ce, ta = [], [], []
        for i in range(S):
            gap = z[r, i].item() - D[r].item()
            e = (sdf[r, i].item() * tr + z[r, i].item() - D[r].item()) ** 2
            if gap < -tr:
                fs.append((sdf[r, i].item() - 1) ** 2)
            elif abs(gap) < 0.4 * tr:
                ce.append(e)
            elif abs(gap) <= tr:
                ta.append(e)
        for key, vals in zip(per_ray, (fs, ce, ta)):
            if vals:
                per_ray[key].append(sum(vals) / len(vals))
    expect = [((C - rgb)[seen] ** 2).mean().item(),
              ((D - depth)[valid] ** 2).mean().item(),
              *(sum(v) / len(v) if v else 0.0 for v in per_ray.values())]
    assert np.allclose([t.item() for t in terms], expect, rtol=1e-5, atol=1e-9)
    weights = dfslam.Losses(colour=5.0, depth=0.1, free_space=5.0, sdf_centre=2000.0, sdf_tail=10.0)
    assert math.isclose(dfslam.total_loss(terms, weights).item(),  # Eq. (11)
                        sum(w * e for w, e in zip(weights, expect)), rel_tol=1e-5)
    assert terms._fields == ("colour", "depth", "free_space", "sdf_centre", "sdf_tail")


def test_sample_z_covers_the_ray_and_the_surface():
    g = torch.Generator().manual_seed(7)
    D = torch.tensor([0.8, 2.0, 3.5])
    z = dfslam.sample_z(D, n_strat=32, n_surf=8, far=1.2, halfwidth=1.5, tr=0.06, gen=g)
    assert z.shape == (3, 40)
    assert (z.diff(dim=-1) >= 0).all() and (z >= 0).all() and (z <= 1.2 * D[:, None]).all()
    near = ((z - D[:, None]).abs() <= 1.5 * 0.06).sum(-1)
    assert (near >= 8).all()


# ---- poses: Eq. (12) and the parameterisation -----------------------------------------------
def rodrigues(xi):
    """The closed form of exp(xi) for se(3), with its own skew matrix (not the code's hat)."""
    rho, phi = xi[:3], xi[3:]
    th = phi.norm()
    a, b, c = (phi / th).tolist()
    Kx = torch.tensor([[0, -c, b], [c, 0, -a], [-b, a, 0]], dtype=xi.dtype)
    R = torch.eye(3, dtype=xi.dtype) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx
    V = (torch.eye(3, dtype=xi.dtype) + (1 - math.cos(th)) / th * Kx
         + (th - math.sin(th)) / th * Kx @ Kx)
    T = torch.eye(4, dtype=xi.dtype)
    T[:3, :3], T[:3, 3] = R, V @ rho
    return T


def test_se3_exp_matches_closed_form_and_passes_gradcheck():
    xi = torch.tensor([0.1, -0.2, 0.3, 0.4, -0.1, 0.25], dtype=torch.float64, requires_grad=True)
    torch.testing.assert_close(dfslam.se3_exp(xi), rodrigues(xi.detach()))
    assert torch.autograd.gradcheck(dfslam.se3_exp, (xi,))
    T0 = rodrigues(torch.tensor([1.0, 2, 3, 0.3, 0.2, 0.1], dtype=torch.float64))
    assert torch.autograd.gradcheck(lambda x: T0 @ dfslam.se3_exp(x), (xi,))


def test_constant_velocity_is_exact_on_uniform_motion():
    A = rodrigues(torch.tensor([0.02, -0.01, 0.015, 0.01, 0.02, -0.015], dtype=torch.float64))
    T0 = rodrigues(torch.tensor([1.0, 0.5, -0.3, 0.2, -0.4, 0.9], dtype=torch.float64))
    traj = [T0]
    for _ in range(5):
        traj.append(A @ traj[-1])  # the same world-frame motion every frame
    for i in range(2, 6):
        torch.testing.assert_close(dfslam.const_velocity(traj[i - 1], traj[i - 2]),
                                   traj[i])  # Eq. (12)
    body = [T0 @ torch.linalg.matrix_power(A, k) for k in range(4)]  # same motion, body frame
    torch.testing.assert_close(dfslam.const_velocity(body[2], body[1]), body[3])


def test_tum_line_round_trips_with_a_scalar_last_quaternion():
    for seed in range(20):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
        T[:3, 3] = [seed, -0.5, 2.0]
        values = np.array(dfslam.tum_line(7, T).split(), float)
        assert values[0] == 7 and np.allclose(values[1:4], T[:3, 3])
        q = values[4:]
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-8
        assert np.allclose(Rotation.from_quat(q).as_matrix(), T[:3, :3], atol=1e-8)
    quarter = np.eye(4)
    quarter[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    q = np.array(dfslam.tum_line(0, quarter).split()[4:], float)
    assert np.allclose(q, [0, 0, math.sqrt(0.5), math.sqrt(0.5)])  # qx qy qz qw


def test_pixel_rays_put_samples_at_sensor_depth():
    K = (60.0, 55.0, 31.5, 23.5)
    c2w = rodrigues(torch.tensor([0.3, -0.2, 1.0, 0.2, 0.4, -0.3], dtype=torch.float64)).float()
    uv = torch.tensor([[0, 0], [63, 47], [20, 30]])
    D = torch.tensor([1.0, 2.0, 0.5])
    rays_o, rays_d = dfslam.pixel_rays(uv.float(), K, c2w.expand(3, 4, 4))
    pts = rays_o + D[:, None] * rays_d
    cam = (torch.linalg.inv(c2w) @ torch.cat([pts, torch.ones(3, 1)], 1).T).T[:, :3]
    torch.testing.assert_close(cam[:, 2], D)  # z_val is depth along the optical axis
    torch.testing.assert_close(K[0] * cam[:, 0] / cam[:, 2] + K[2], uv[:, 0].float())
    torch.testing.assert_close(K[1] * cam[:, 1] / cam[:, 2] + K[3], uv[:, 1].float())


# ---- mapping window and evaluation ----------------------------------------------------------
def yawed(yaw_deg, t):
    """A camera-to-world pose turned by yaw_deg about the camera's y axis (its rotation is not
    symmetric, so R and R^T differ), centred at t."""
    T = torch.eye(4)
    T[:3, :3] = torch.tensor(Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()).float()
    T[:3, 3] = torch.tensor(t)
    return T


def test_covisibility_against_projecting_each_point_through_the_inverse_pose():
    K, H, W, margin = (50.0, 50.0, 31.5, 23.5), 48, 64, 2
    pts = torch.rand(300, 3, generator=torch.Generator().manual_seed(11)) * 4 - 2
    poses = torch.stack([yawed(a, t) for a, t in ((30, [0, 0, -3]), (-50, [1, 0.2, -2]),
                                                  (75, [-2, 0, 0]), (10, [0.5, 0, -4]))])
    slow = []
    for T in poses:
        inside = 0
        for p in pts:
            x, y, z = (torch.linalg.inv(T) @ torch.cat([p, torch.ones(1)]))[:3].tolist()
            u, v = K[0] * x / z + K[2], K[1] * y / z + K[3]
            inside += z > 0 and margin < u < W - 1 - margin and margin < v < H - 1 - margin
        slow.append(inside / len(pts))
    fast = dfslam.covisibility(pts, poses, K, H, W, margin)
    torch.testing.assert_close(fast, torch.tensor(slow))
    assert 0 < fast.min() and fast.max() < 1 and len(set(fast.tolist())) == 4  # a real test


def test_window_takes_the_best_overlapping_keyframes_and_never_one_that_sees_nothing():
    overlap = torch.tensor([0.5, 0.0, 0.9, 0.0, 0.7])  # the last (index 4) is always taken
    assert dfslam.select_window(overlap, 4) == [0, 2, 4]  # the 2 best of 0-3, then the last
    assert dfslam.select_window(overlap, 5) == [0, 2, 4]  # a third would see nothing: left out
    assert dfslam.select_window(overlap, 2) == [4]
    assert dfslam.select_window(torch.tensor([0.3, 0.3, 0.3, 0.1]), 4) == [0, 1, 3]  # ties: oldest


def test_window_ranks_keyframes_by_overlap():
    K, H, W = (50.0, 50.0, 31.5, 23.5), 48, 64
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
    overlap = dfslam.covisibility(pts, torch.stack(poses), K, H, W, margin=2)
    assert overlap[0] == 1 and overlap[1] == 0 and overlap[2] == 0
    assert overlap[0] > overlap[4] > overlap[3] > 0
    assert dfslam.select_window(overlap, 4) == [0, 4, 5]  # 2 best (not last) + last keyframe


def test_ate_is_zero_after_a_rigid_motion_and_measures_noise():
    rng = np.random.default_rng(0)
    gt = np.cumsum(rng.normal(size=(50, 3)) * 0.05, 0)
    R = Rotation.from_euler("xyz", [20, -40, 70], degrees=True).as_matrix()
    est = gt @ R.T + np.array([1.0, -2.0, 0.5])
    assert dfslam.ate(est, gt)["ate_rmse_cm"] < 1e-8
    offset = np.zeros_like(gt)
    offset[::2, 0], offset[1::2, 0] = 0.01, -0.01  # +-1 cm that no rigid motion removes
    assert abs(dfslam.ate(gt + offset, gt)["ate_rmse_cm"] - 1.0) < 0.01


# ---- end to end on data/tiny ----------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("tiny"))
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config({**scene.config, "device": "cpu"})
    metrics, model, est = dfslam.run(cfg, scene, out, log=lambda s: None)
    metrics.update(dfslam.reconstruct(cfg, scene, dfslam.frame_ids(cfg, scene), model, est, out))
    return scene, cfg, metrics, model, est, out


def test_slow_end_to_end_tiny_tracks_under_1cm(tiny_run):
    scene, cfg, metrics, model, est, out = tiny_run
    assert metrics["n_frames"] == 40 and est.shape == (40, 4, 4)
    assert metrics["ate_rmse_cm"] < 1.0
    lines = open(os.path.join(out, "traj_est.txt")).read().splitlines()
    assert len(lines) == 40 and all(len(ln.split()) == 8 for ln in lines)
    first = np.array(lines[0].split(), dtype=float)
    assert np.allclose(first[1:4], scene.poses[0][:3, 3], atol=1e-6)  # frame 0 is the GT origin
    assert len(open(os.path.join(out, "traj_gt.txt")).read().splitlines()) == 40


# ---- reconstruction and its evaluation -----------------------------------------------------
class Sphere(torch.nn.Module):
    """An analytic SDF standing in for SceneModel: a sphere, coloured by position."""

    def __init__(self, centre, radius):
        super().__init__()
        self.centre, self.radius = torch.nn.Parameter(torch.tensor(centre)), radius
        self.app, self.color_decoder = torch.nn.Identity(), torch.nn.Sigmoid()

    def sdf(self, x):
        return (x - self.centre).norm(dim=-1) - self.radius


def test_mesh_of_an_analytic_sphere_is_within_half_a_voxel():
    voxel, centre, radius = 0.05, np.array([0.1, -0.05, 0.2]), 0.4
    bound = np.array([[-0.6, 0.8], [-0.7, 0.6], [-0.5, 0.9]])
    verts, faces, rgb = dfslam.extract_mesh(Sphere(centre.tolist(), radius), bound, voxel, 4096)
    on_mesh = dfslam.sample_surface(verts, faces, 50_000, 0)
    assert np.abs(np.linalg.norm(on_mesh - centre, axis=1) - radius).mean() < voxel / 2  # acc
    d = np.random.default_rng(1).normal(size=(20_000, 3))
    on_sphere = centre + radius * d / np.linalg.norm(d, axis=1, keepdims=True)
    from scipy.spatial import cKDTree
    assert cKDTree(on_mesh).query(on_sphere)[0].mean() < voxel / 2  # completion
    a, b, c = (verts[faces[:, k]] for k in range(3))
    outward = (np.cross(b - a, c - a) * ((a + b + c) / 3 - centre)).sum(1) > -1e-12
    assert outward.all()  # faces wind so their normals point into free space
    assert rgb.dtype == np.uint8 and rgb.shape == verts.shape


def test_ply_write_read_round_trip_and_other_binary_layouts(tmp_path):
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(50, 3)).astype(np.float32)
    faces = rng.integers(0, 50, size=(80, 3))
    colours = rng.integers(0, 256, size=(50, 3)).astype(np.uint8)
    dfslam.write_ply(tmp_path / "m.ply", verts, faces, colours)
    v, f, c = dfslam.read_ply(tmp_path / "m.ply")
    assert (v == verts).all() and (f == faces).all() and (c == colours).all()
    # another writer's layout: double positions, float normals, uchar rgba, uint indices
    vd = np.zeros(3, [*((a, "<f8") for a in "xyz"), *((a, "<f4") for a in ("nx", "ny", "nz")),
                      *((a, "u1") for a in ("red", "green", "blue", "alpha"))])
    vd["x"], vd["y"], vd["red"] = [0, 1, 0], [0, 0, 2], [10, 20, 30]
    fd = np.zeros(1, [("n", "u1"), ("i", "<u4", 3)])
    fd["n"], fd["i"] = 3, [0, 1, 2]
    props = "".join(f"property {t} {n}\n" for t, n in [("double", "x"), ("double", "y"), (
        "double", "z"), *(("float", a) for a in ("nx", "ny", "nz")), *(("uchar", a) for a in (
            "red", "green", "blue", "alpha"))])
    (tmp_path / "o.ply").write_bytes((
        f"ply\nformat binary_little_endian 1.0\ncomment other\nelement vertex 3\n{props}"
        "element face 1\nproperty list uchar uint vertex_indices\nend_header\n").encode()
        + vd.tobytes() + fd.tobytes())
    v, f, c = dfslam.read_ply(tmp_path / "o.ply")
    assert np.allclose(v, [[0, 0, 0], [1, 0, 0], [0, 2, 0]]) and f.tolist() == [[0, 1, 2]]
    assert c[:, 0].tolist() == [10, 20, 30]
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(dfslam.InputError, match="not a binary little-endian PLY"):
        dfslam.read_ply(tmp_path / "a.ply")


def test_mesh_metrics_against_itself_and_a_shifted_copy():
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    same = dfslam.mesh_metrics((verts, faces), (verts, faces), 100_000, 0, 0.05)
    assert same == {"acc_cm": 0.0, "comp_cm": 0.0, "comp_ratio_pct": 100.0}
    shifted = dfslam.mesh_metrics((verts + [0, 0, 0.01], faces), (verts, faces), 100_000, 0, 0.05)
    assert abs(shifted["acc_cm"] - 1) < 0.1 and abs(shifted["comp_cm"] - 1) < 0.1
    assert shifted["comp_ratio_pct"] == 100.0
    strict = dfslam.mesh_metrics((verts + [0, 0, 0.01], faces), (verts, faces), 1000, 0, 0.005)
    assert strict["comp_ratio_pct"] == 0.0  # 1 cm is outside a 5 mm threshold
    far = dfslam.mesh_metrics((verts + [0, 0, 0.1], faces), (verts, faces), 10_000, 0, 0.05)
    assert far["comp_ratio_pct"] == 0.0 and abs(far["acc_cm"] - 10) < 0.1
    assert dfslam.Config().comp_threshold == 0.05  # the field's protocol: 5 cm


def test_culling_through_a_turned_camera():
    """A camera yawed 40 degrees: a triangle it sees is kept, one the unturned camera would see
    is dropped (R and R^T differ, so the projection must use the right one)."""
    K, depth = (50.0, 50.0, 31.5, 23.5), np.full((48, 64), 9.0)
    c2w = yawed(40, [0, 0, 0]).double().numpy()
    tri = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]])
    ahead = c2w[:3, :3] @ [0, 0, 2.0]  # 2 m along the turned optical axis
    mirror = c2w[:3, :3].T @ [0, 0, 2.0]  # where R^T would put it: 80 degrees off, outside
    verts = np.concatenate([tri + ahead, tri + mirror])
    used, kept = dfslam.cull_unseen(verts, np.arange(6).reshape(2, 3), [(c2w, depth)], K, tr=0.06)
    assert np.allclose(verts[used][kept].reshape(-1, 3), tri + ahead)


def test_culling_keeps_what_a_camera_saw_and_drops_the_rest():
    K = (50.0, 50.0, 31.5, 23.5)
    depth = np.full((48, 64), 2.0)  # a wall 2 m in front of the identity camera
    tri = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]])
    verts = np.concatenate([tri + [0, 0, 1.5],  # in view, in front of the wall: kept
                            tri + [0, 0, -1.0],  # behind the camera: dropped
                            tri + [0, 0, 2.5],  # hidden behind the wall by more than tr: dropped
                            tri + [0, 0, 2.03]])  # on the wall within tr: kept
    faces = np.arange(12).reshape(4, 3)
    used, kept = dfslam.cull_unseen(verts, faces, [(np.eye(4), depth)], K, tr=0.06)
    assert np.allclose(verts[used][kept].reshape(-1, 3)[:, 2].reshape(2, 3)[:, 0], [1.5, 2.03])


def test_slow_end_to_end_tiny_reconstruction(tiny_run):
    scene, cfg, metrics, model, est, out = tiny_run
    assert metrics["acc_cm"] < 2 and metrics["comp_cm"] < 2 and metrics["comp_ratio_pct"] > 95
    assert metrics["depth_l1_cm"] < 2 and metrics["psnr_db"] > 25
    for name in ("mesh.ply", "trajectory.png", "map.pt", "view_000000.png"):
        assert os.path.getsize(os.path.join(out, name)) > 0
    v, f, c = dfslam.read_ply(os.path.join(out, "mesh.ply"))
    assert len(f) > 1000 and c is not None
    loaded, cfg2, poses = dfslam.load_map(os.path.join(out, "map.pt"))
    assert cfg2 == cfg and np.allclose(poses, est)
    x = torch.rand(100, 3) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(loaded.sdf(x), model.cpu().sdf(x))


def test_slow_tracking_recovers_a_perturbed_pose(tiny_run):
    scene, cfg, _, model, _, _ = tiny_run
    i = 20
    colour, depth = dfslam.read_frame(scene, i)
    gt = torch.tensor(scene.poses[i], dtype=torch.float32)
    xi = torch.tensor([0.015, -0.01, 0.01, 0.02, -0.025, 0.015])  # 2.06 cm, 2.07 degrees
    start = gt @ dfslam.se3_exp(xi)
    assert (start - gt)[:3, 3].norm() >= 0.02
    cfg = dataclasses.replace(cfg, track_iters=120)
    T, loss = dfslam.track(model, cfg, scene.K, colour, depth, start,
                           torch.Generator().manual_seed(0))
    assert isinstance(loss, float)
    assert (T - gt)[:3, 3].norm() < 3e-3
    angle = math.acos(min(1.0, ((T[:3, :3].T @ gt[:3, :3]).trace().item() - 1) / 2))
    assert math.degrees(angle) < 0.3


def test_slow_command_line_is_deterministic_and_writes_outputs(tmp_path):
    args = ["--scene", TINY, "--frames", "5", "--map-iters-first", "20", "--device", "cpu"]
    assert dfslam.main(args + ["--out", str(tmp_path / "a")]) == 0
    assert dfslam.main(args + ["--out", str(tmp_path / "b")]) == 0
    a, b = (open(tmp_path / d / "traj_est.txt", "rb").read() for d in "ab")
    assert a == b and len(a.splitlines()) == 5
    metrics = json.load(open(tmp_path / "a" / "metrics.json"))
    for key in ("ate_rmse_cm", "track_ms_per_iter", "map_ms_per_iter", "fps", "n_params",
                "acc_cm", "comp_cm", "comp_ratio_pct", "depth_l1_cm", "psnr_db", "wall_s"):
        assert key in metrics
    cfg = json.load(open(tmp_path / "a" / "config.json"))
    assert cfg["map_iters_first"] == 20 and cfg["track_iters"] == 12  # flag, then scene.json


def test_bad_input_exits_2_with_one_line(tmp_path, capsys):
    for args, message in (([str(tmp_path / "missing")], "no such folder"),
                          ([str(tmp_path)], "no results/ folder"),
                          ([TINY, "--basis-dims", "18"], "one value a level"),  # resos, bands
                          ([TINY, "--track-weights", "1", "2", "3", "4", "5", "6"], "")):
        if message:
            assert dfslam.main(["--scene", *args]) == 2
            err = capsys.readouterr().err
            assert message in err and len(err.strip().splitlines()) == 1, err
        else:  # five loss weights or none: argparse says so and exits 2
            with pytest.raises(SystemExit) as e:
                dfslam.main(["--scene", *args])
            assert e.value.code == 2


def test_make_tiny_regenerates_the_bundled_scene(tmp_path):
    make_tiny = data_script("make_tiny")
    make_tiny.main(["--out", str(tmp_path), "--frames", "2"])  # the same first two frames
    for name in ("results/frame000001.png", "results/depth000001.png", "mesh_gt.ply", "scene.json"):
        assert (tmp_path / name).read_bytes() == open(os.path.join(TINY, name), "rb").read(), name
    first = open(os.path.join(TINY, "traj.txt")).read().splitlines()[:2]
    assert (tmp_path / "traj.txt").read_text().splitlines() == first


# ---- long sequences: poses stay on SE(3); compact keyframes; pixel draws ------------------------
def pose_step(T, rng):
    """One frame's pose update as the loop makes it: T exp(xi) for a small random xi, in float32."""
    xi = torch.tensor(rng.normal(size=6) * 0.01, dtype=torch.float32)  # ~1 cm, ~0.6 degrees
    return T @ dfslam.se3_exp(xi)


def test_a_3000_frame_chain_of_pose_updates_stays_orthonormal():
    """3000 frames in float32, as the loop chains them: Eq. (12), then tracking's increment and
    re-projection (as track returns it), or Eq. (12) alone (frames without depth). Without
    re-projection the rotation's error compounds: the same chains drift far past 1e-6."""
    def chain(tracked, project):
        rng = np.random.default_rng(0)
        poses = [torch.eye(4), pose_step(torch.eye(4), rng)]
        for _ in range(3000):
            T = dfslam.const_velocity(poses[-1], poses[-2]) if project else \
                poses[-1] @ torch.linalg.inv(poses[-2]) @ poses[-1]
            if tracked:
                T = pose_step(T, rng)
                T = dfslam.orthonormalize(T) if project else T
            poses.append(T)
        R = poses[-1][:3, :3].double()
        return (R.T @ R - torch.eye(3, dtype=torch.float64)).abs().max().item()
    for tracked in (True, False):
        assert chain(tracked, project=True) < 1e-6
        assert chain(tracked, project=False) > 1e-4


def test_track_and_map_window_return_poses_on_se3(tiny_model):
    scene, cfg, model = tiny_model
    colour, depth = dfslam.read_frame(scene, 4)
    bent = torch.tensor(scene.poses[4], dtype=torch.float32)
    bent[:3, :3] *= 1.01  # scaled by 1 %: not a rotation
    g = torch.Generator().manual_seed(0)
    cfg = dataclasses.replace(cfg, track_iters=2, map_iters=2)
    T, _ = dfslam.track(model, cfg, scene.K, colour, depth, bent, g)
    frames = [dfslam.make_keyframe(colour, depth, bent, scene.depth_scale) for _ in range(2)]
    poses, _ = dfslam.map_window(model, cfg, scene.K, frames, g, iters=2, n_fixed=1)
    for R in (T[:3, :3], *poses[:, :3, :3]):
        assert (R.T @ R - torch.eye(3)).abs().max() < 1e-6 and abs(torch.det(R) - 1) < 1e-6


def test_keyframes_take_five_bytes_a_pixel_and_round_trip_exactly():
    scene = dfslam.load_scene(TINY)
    colour, depth = dfslam.read_frame(scene, 3)
    depth[0, :5] = 0  # some pixels without depth
    kf = dfslam.make_keyframe(colour, depth, torch.eye(4), scene.depth_scale)
    assert kf.colour.dtype == torch.uint8 and kf.depth.dtype == torch.int16
    assert kf.colour.nbytes + kf.depth.nbytes == 5 * scene.H * scene.W
    back = (kf.depth.int() & 0xFFFF).float() / scene.depth_scale  # as map_window decodes it
    assert torch.equal(back, depth) and torch.equal(kf.colour.float() / 255, colour)
    assert kf.valid_frac == (depth > 0).float().mean().item()
    far = torch.full((2, 2), 65535 / scene.depth_scale)  # the largest depth a png holds
    assert ((dfslam.make_keyframe(torch.zeros(2, 2, 3), far, torch.eye(4), scene.depth_scale)
             .depth.int() & 0xFFFF) == 65535).all()


def test_pixel_draws_are_uniform_over_valid_pixels_off_the_border():
    g = torch.Generator().manual_seed(3)
    valid = torch.zeros(2, 30, 40, dtype=torch.bool)
    valid[0, 5:9, 10:20] = True  # 40 valid pixels
    valid[1] = torch.rand(30, 40, generator=g) < 0.5
    frac = min(valid[0].float().mean().item(), valid[1].float().mean().item())
    uv = dfslam.sample_pixels(valid, 4000, frac, g, edge=3)  # (2, 4000, 2)
    assert uv.shape == (2, 4000, 2)
    for b in range(2):
        u, v = uv[b].unbind(-1)
        assert valid[b, v, u].all()  # only valid pixels
        assert (u >= 3).all() and (u < 37).all() and (v >= 3).all() and (v < 27).all()
    counts = torch.bincount(uv[0, :, 1] * 40 + uv[0, :, 0], minlength=1200)[valid[0].flatten()]
    assert counts.min() > 50 and counts.max() < 160  # 100 each expected: uniform


def test_shared_grids_are_looked_up_once_a_sample(monkeypatch):
    model = dfslam.SceneModel(small_cfg(shared_grids=True), [[-1, 1]] * 3)
    calls = []
    model.geo.register_forward_hook(lambda *args: calls.append(1))
    dfslam.render_rays(model, *ray_batch(torch.Generator().manual_seed(1)), beta=10.0,
                       detach_color_weights=True)
    assert len(calls) == 1


def test_rays_whose_surface_lies_outside_the_bound_are_skipped():
    """As the authors: a ray whose measured surface point is outside the map's bound trains
    nothing (the clamped border cells would otherwise learn it)."""
    torch.manual_seed(0)
    cfg = small_cfg()
    model = dfslam.SceneModel(cfg, [[-1, 1], [-1, 1], [0, 2]])
    K, g = (50.0, 50.0, 31.5, 31.5), torch.Generator().manual_seed(0)
    uv = torch.tensor([[31, 31], [20, 40], [0, 0]])
    depth = torch.tensor([1.0, 1.5, 1.9])  # the corner pixel's point lies outside the bound
    rgb = torch.rand(3, 3, generator=g)
    loss = lambda rays: dfslam.frame_loss(
        model, cfg, K, uv[rays], torch.eye(4).expand(len(rays), 4, 4), rgb[rays], depth[rays],
        torch.Generator().manual_seed(1), weights=cfg.map_weights, outlier=float("inf"))[1]
    inside, everything = loss([0, 1]), loss([0, 1, 2])
    torch.testing.assert_close(everything.colour, inside.colour)
    torch.testing.assert_close(everything.depth, inside.depth)


def test_tracking_skips_rays_whose_depth_error_is_an_outlier(monkeypatch):
    """The outlier mask: a ray whose depth error exceeds `outlier` x the median drops out of the
    depth term (and the SDF terms); the colour term keeps it. Rendering is replaced by one whose
    depth errors are set: 1 cm on every ray, 1 m on ray 0."""
    n, cfg = 40, small_cfg()
    error = torch.full((n,), 0.01)
    error[0] = 1.0
    fake = lambda model, cfg, K, uv, c2w, depth_m, gen: (
        torch.zeros(len(uv), 3), depth_m - error[:len(uv)], torch.zeros(len(uv), 4),
        depth_m[:, None] + torch.linspace(-0.1, 0.1, 4))
    monkeypatch.setattr(dfslam, "render_pixels", fake)
    model = dfslam.SceneModel(cfg, [[-3, 3], [-3, 3], [-1, 5]])
    uv, depth = torch.full((n, 2), 30), torch.full((n,), 2.0)
    terms = lambda outlier: dfslam.frame_loss(
        model, cfg, (50.0, 50.0, 31.5, 31.5), uv, torch.eye(4).expand(n, 4, 4),
        torch.full((n, 3), 0.5), depth, None, weights=cfg.track_weights, outlier=outlier)[1]
    masked, kept = terms(10.0), terms(float("inf"))
    assert math.isclose(masked.depth.item(), 0.01 ** 2, rel_tol=1e-4)  # ray 0 left out
    assert math.isclose(kept.depth.item(), (39 * 0.01 ** 2 + 1) / 40, rel_tol=1e-4)
    assert math.isclose(masked.colour.item(), 0.25, rel_tol=1e-6) and masked.colour == kept.colour


def test_volume_rendering_switch_picks_each_branchs_own_formula():
    """Eq. (6) and the ablation, each against its formula written out: feature integration
    decodes the integrated feature, volume rendering integrates decoded colours."""
    g = torch.Generator().manual_seed(9)
    torch.manual_seed(9)
    model = dfslam.SceneModel(small_cfg(), [[-1, 1]] * 3)
    for p in model.parameters():
        p.data = torch.randn(p.shape, generator=g)
    model.geo_decoder = torch.nn.Linear(18, 1)  # s = 0.3 everywhere: weights spread along rays
    torch.nn.init.zeros_(model.geo_decoder.weight)
    torch.nn.init.constant_(model.geo_decoder.bias, 0.3)
    rays_o, rays_d, z = ray_batch(g)
    x = (rays_o[:, None] + z[..., None] * rays_d[:, None]).reshape(-1, 3)
    w = dfslam.sdf_to_weights(model.sdf(x).view(z.shape), 10.0)  # (R, S)
    f_a = model.app(x).view(*z.shape, -1)
    decode = model.color_decoder
    integrated = torch.stack([decode(sum(w[r, i] * f_a[r, i] for i in range(z.shape[1]))[None])[0]
                              for r in range(len(z))])
    composited = torch.stack([sum(w[r, i] * decode(f_a[r, i][None])[0] for i in range(z.shape[1]))
                              for r in range(len(z))])
    for volume, oracle in ((False, integrated), (True, composited)):
        rgb = dfslam.render_rays(model, rays_o, rays_d, z, beta=10.0, detach_color_weights=True,
                                 volume_rendering=volume)[0]
        torch.testing.assert_close(rgb, oracle, atol=1e-5, rtol=1e-4)
    assert (integrated - composited).abs().max() > 1e-3  # the two formulas do differ here


def test_loss_weights_are_the_authors_and_each_phase_uses_its_own(tiny_model, monkeypatch):
    """Config's weights pinned to their sources (the authors' tracker and mapper on Replica), and
    tracking passes track_weights to the loss while mapping passes map_weights."""
    assert dfslam.Config().track_weights == dfslam.Losses(
        colour=5.0, depth=0.1, free_space=10.0, sdf_centre=5000.0, sdf_tail=50.0)
    assert dfslam.Config().map_weights == dfslam.Losses(
        colour=5.0, depth=0.1, free_space=5.0, sdf_centre=2000.0, sdf_tail=10.0)
    scene, cfg, model = tiny_model
    cfg = dataclasses.replace(cfg, track_iters=1, map_iters=1, track_weights=dfslam.Losses(
        1, 2, 3, 4, 5), map_weights=dfslam.Losses(6, 7, 8, 9, 10))
    seen, frame_loss = [], dfslam.frame_loss
    monkeypatch.setattr(dfslam, "frame_loss", lambda *a, weights, **kw: seen.append(weights) or
                        frame_loss(*a, weights=weights, **kw))
    colour, depth = dfslam.read_frame(scene, 2)
    T, g = torch.tensor(scene.poses[2], dtype=torch.float32), torch.Generator().manual_seed(0)
    dfslam.track(model, cfg, scene.K, colour, depth, T, g)
    dfslam.map_window(model, cfg, scene.K, [dfslam.make_keyframe(colour, depth, T, 6553.5)], g,
                      iters=1, n_fixed=1)
    assert seen == [cfg.track_weights, cfg.map_weights]


def test_the_loop_initialises_each_frame_by_constant_velocity(monkeypatch):
    """Eq. (12) at its call site: with tracking replaced by 'return the true pose', each frame
    starts exactly where uniform motion puts it (frame 1 from frame 0's pose)."""
    A = rodrigues(torch.tensor([0.02, -0.01, 0.015, 0.01, 0.02, -0.015], dtype=torch.float64))
    truth = [torch.eye(4, dtype=torch.float64)]
    for _ in range(5):
        truth.append(truth[-1] @ A)
    truth = [T.float() for T in truth]
    starts = []
    def fake_track(model, cfg, K, colour, depth, T_init, gen, iters=None):
        starts.append(T_init)
        return truth[len(starts)], 0.0
    monkeypatch.setattr(dfslam, "track", fake_track)
    monkeypatch.setattr(dfslam, "map_keyframe",
                        lambda model, cfg, K, keyframes, frame, gen: (frame.c2w, 0.0))
    frames = [(torch.zeros(8, 8, 3), torch.ones(8, 8))] * 6
    steps = list(dfslam.slam(None, small_cfg(), (8.0, 8.0, 3.5, 3.5), frames, truth[0], None,
                             n_frames=6, depth_scale=1000.0))
    torch.testing.assert_close(starts[0], truth[0])  # frame 1: no velocity yet
    for k in range(2, 6):
        torch.testing.assert_close(starts[k - 1], truth[k], atol=1e-5, rtol=0)
    assert [s[0] for s in steps][1:] == truth[1:]


def test_frames_without_a_tracked_velocity_prior_are_tracked_longer(monkeypatch, tiny_model):
    """Frames 1..warmup_frames take warmup_factor x track_iters (frame 0 is not tracked);
    warmup_frames 0 is the paper's fixed count. track runs exactly the iterations it is given."""
    asked = []
    monkeypatch.setattr(dfslam, "track", lambda *a: asked.append(a[-1]) or (a[5], 0.0))
    monkeypatch.setattr(dfslam, "map_keyframe",
                        lambda model, cfg, K, keyframes, frame, gen: (frame.c2w, 0.0))
    frames = [(torch.zeros(8, 8, 3), torch.ones(8, 8))] * 7
    for warmup, expect in ((3, [50, 50, 50, 10, 10, 10]), (1, [50] + [10] * 5), (0, [10] * 6)):
        asked.clear()
        cfg = small_cfg(track_iters=10, warmup_frames=warmup, warmup_factor=5)
        list(dfslam.slam(None, cfg, (8.0, 8.0, 3.5, 3.5), frames, torch.eye(4), None,
                         n_frames=7, depth_scale=1000.0))
        assert asked == expect
    monkeypatch.undo()
    scene, cfg, model = tiny_model
    calls = []
    real = dfslam.frame_loss
    monkeypatch.setattr(dfslam, "frame_loss", lambda *a, **k: calls.append(1) or real(*a, **k))
    colour, depth = dfslam.read_frame(scene, 1)
    g = torch.Generator().manual_seed(0)
    for iters in (None, 3):
        calls.clear()
        dfslam.track(model, cfg, scene.K, colour, depth, torch.tensor(scene.poses[0]).float(), g,
                     iters)
        assert len(calls) == (cfg.track_iters if iters is None else iters)


def test_a_frame_with_depth_only_in_the_tracking_border_keeps_its_guess_and_edge_scales(tiny_model):
    scene, cfg, model = tiny_model
    colour, depth = dfslam.read_frame(scene, 6)
    ring = torch.zeros_like(depth)
    ring[:10], ring[-10:], ring[:, :10], ring[:, -10:] = (1.5,) * 4  # depth only near the border
    T = torch.tensor(scene.poses[6], dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    edge = dataclasses.replace(cfg, track_edge=12, track_iters=1)
    assert dfslam.track(model, edge, scene.K, colour, ring, T, g) == (T, None)
    halved = dataclasses.replace(edge, downscale=2)  # 12 input pixels are 6 of these
    assert dfslam.track(model, halved, scene.K, colour, ring, T, g)[1] is not None


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_tracking_and_mapping_iterations_never_wait_for_the_host(tiny_model, monkeypatch):
    """Every step of an iteration (pose, pixel draw, loss, backward, Adam) under CUDA's sync
    check, which raises on any host synchronisation; the once-a-frame .item() stays outside."""
    scene, cfg, _ = tiny_model
    model = dfslam.SceneModel(cfg, scene.bound).cuda()
    colour, depth = (t.cuda() for t in dfslam.read_frame(scene, 2))
    T, g = torch.tensor(scene.poses[2], dtype=torch.float32).cuda(), torch.Generator("cuda")
    kf = dfslam.make_keyframe(colour, depth, T, scene.depth_scale)
    one = dataclasses.replace(cfg, track_iters=2, map_iters=2)
    dfslam.track(model, one, scene.K, colour, depth, T, g)  # warm-up: kernels, caches

    def strict(fn):
        def checked(*args, **kwargs):
            torch.cuda.set_sync_debug_mode("error")
            try:
                return fn(*args, **kwargs)
            finally:
                torch.cuda.set_sync_debug_mode("default")
        return checked
    for name in ("frame_loss", "sample_pixels", "se3_exp"):
        monkeypatch.setattr(dfslam, name, strict(getattr(dfslam, name)))
    monkeypatch.setattr(torch.Tensor, "backward", strict(torch.Tensor.backward))
    monkeypatch.setattr(torch.optim.Adam, "step", strict(torch.optim.Adam.step))
    dfslam.track(model, one, scene.K, colour, depth, T, g)
    dfslam.map_window(model, one, scene.K, [kf, kf], g, iters=2, n_fixed=1)


def test_slow_same_seed_same_trajectory_on_1_and_3_threads(tmp_path):
    """Same seed: the lookup is bit-identical on any thread count (its split is fixed); the
    decoders' BLAS reductions are not, by 1 ulp, so 9 frames agree to a micrometre, not a bit.
    At the paper's fixed iterations: the warm-up's longer tracking amplifies the ulp to 0.1 mm."""
    before, traj = torch.get_num_threads(), {}
    try:
        for threads in (1, 3):
            torch.set_num_threads(threads)
            assert dfslam.main(["--scene", TINY, "--frames", "9", "--map-iters-first", "20",
                                "--warmup-frames", "0", "--device", "cpu",
                                "--out", str(tmp_path / str(threads))]) == 0
            traj[threads] = np.loadtxt(tmp_path / str(threads) / "traj_est.txt")[:, 1:4]
    finally:
        torch.set_num_threads(before)
    assert np.abs(traj[1] - traj[3]).max() < 1e-5  # metres


@pytest.fixture(scope="module")
def tiny_model():
    """data/tiny's scene, settings and a map fitted to its first frame (a few seconds)."""
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.as_config({**scene.config, "device": "cpu"})
    scene = dfslam.prepare_scene(scene, cfg, log=lambda s: None)
    torch.manual_seed(0)
    model = dfslam.SceneModel(cfg, scene.bound)
    colour, depth = dfslam.read_frame(scene, 0)
    kf = dfslam.make_keyframe(colour, depth, torch.tensor(scene.poses[0], dtype=torch.float32),
                              scene.depth_scale)
    dfslam.map_window(model, cfg, scene.K, [kf], torch.Generator().manual_seed(0), iters=40,
                      n_fixed=1)
    return scene, cfg, model


# ---- the scene layout, custom data, bad input ---------------------------------------------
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
    small = dfslam.prepare_scene(scene, cfg, log=lambda s: None)
    assert (small.H, small.W) == (34, 46)
    colour, depth = dfslam.read_frame(small, 5)
    big_c, big_d = dfslam.read_frame(scene, 5)
    assert colour.shape == (34, 46, 3) and depth.shape == (34, 46)
    torch.testing.assert_close(colour[3, 4], big_c[8:10, 10:12].mean((0, 1)))  # 2 + 2 * (3, 4)
    assert depth[3, 4] in big_d[8:10, 10:12]  # a measured value, not a blend across an edge
    (fx, fy, cx, cy), (Fx, Fy, Cx, Cy) = small.K, scene.K  # pixel centres map onto each other
    x = ((4 - cx) / fx, (3 - cy) / fy)
    assert np.allclose(x, ((2 + 2 * 4 + 0.5 - Cx) / Fx, (2 + 2 * 3 + 0.5 - Cy) / Fy))


def test_unknown_poses_and_timestamps_files(tmp_path):
    d = copy_tiny(tmp_path / "s", 4)
    lines = (d / "traj.txt").read_text().splitlines()
    (d / "traj.txt").write_text("\n".join(lines[:2] + [" ".join(["nan"] * 16)] + lines[3:]) + "\n")
    (d / "timestamps.txt").write_text("".join(f"17.{k:06d}\n" for k in range(4)))
    scene = dfslam.load_scene(str(d))
    assert np.isnan(scene.poses[2]).all() and np.isfinite(scene.poses[3]).all()
    assert scene.timestamps == [f"17.{k:06d}" for k in range(4)]


def test_slow_no_ground_truth_no_bound_and_a_frame_without_depth(tmp_path, capsys):
    import imageio.v3 as iio
    scene = copy_tiny(tmp_path / "custom", 5, meta=tiny_meta(bound=None), traj=False)
    iio.imwrite(scene / "results" / "depth000002.png", np.zeros((72, 96), np.uint16))
    assert dfslam.main(["--scene", str(scene), "--out", str(tmp_path / "o"), "--device", "cpu",
                        "--map-iters-first", "20"]) == 0
    out = capsys.readouterr().out
    assert "no bound given; estimated" in out and "no depth" in out
    metrics = json.load(open(tmp_path / "o" / "metrics.json"))
    assert "ate_rmse_cm" not in metrics and "psnr_db" in metrics
    first = np.array((tmp_path / "o" / "traj_est.txt").read_text().split()[:8], float)
    assert np.allclose(first[1:], [0, 0, 0, 0, 0, 0, 1])  # the identity: the map's origin
    assert not (tmp_path / "o" / "traj_gt.txt").exists()


def bad_scene(tmp_path, kind):
    """A small tiny copy broken in one way."""
    import imageio.v3 as iio
    d = copy_tiny(tmp_path / kind, 3)
    if kind == "no frames":
        for p in (d / "results").iterdir():
            p.unlink()
    elif kind == "truncated image":
        data = (d / "results" / "frame000001.png").read_bytes()
        (d / "results" / "frame000001.png").write_bytes(data[:200])
    elif kind == "sizes differ":
        iio.imwrite(d / "results" / "depth000000.png", np.zeros((36, 48), np.uint16))
    elif kind == "first depth zero":
        iio.imwrite(d / "results" / "depth000000.png", np.zeros((72, 96), np.uint16))
    elif kind == "nan pose":
        lines = (d / "traj.txt").read_text().splitlines()
        (d / "traj.txt").write_text("\n".join([" ".join(["nan"] * 16)] + lines[1:]) + "\n")
    elif kind == "short traj":
        (d / "traj.txt").write_text((d / "traj.txt").read_text().splitlines()[0] + "\n")
    elif kind == "short timestamps":
        (d / "timestamps.txt").write_text("0.0\n")
    elif kind == "bound misses camera":
        (d / "scene.json").write_text(json.dumps(tiny_meta(bound=[[5, 6], [5, 6], [5, 6]])))
    elif kind == "bad bound":
        (d / "scene.json").write_text(json.dumps(tiny_meta(bound=[[0, 1], [0, 1]])))
    elif kind == "not json":
        (d / "scene.json").write_text("{'H': 72")
    elif kind == "unknown key":
        (d / "scene.json").write_text(json.dumps(tiny_meta(focal=72)))
    elif kind == "unknown config key":
        (d / "scene.json").write_text(json.dumps(tiny_meta(config={"track_iter": 3})))
    elif kind == "bad loss weights":
        (d / "scene.json").write_text(json.dumps(tiny_meta(config={"map_weights": [1, 2]})))
    return d


@pytest.mark.parametrize("kind,message", [
    ("no frames", "0 colour and 0 depth frames"), ("truncated image", "frame000001.png"),
    ("sizes differ", "do not match the camera"), ("first depth zero", "no valid depth"),
    ("nan pose", "pose is not finite"), ("short traj", "1 lines of 16 numbers for 3 frames"),
    ("short timestamps", "timestamps.txt: 1 lines for 3 frames"),
    ("bound misses camera", "does not contain the first camera"), ("unknown key", "'focal'"),
    ("bad bound", "'bound' is not [[xmin, xmax]"), ("not json", "not JSON"),
    ("unknown config key", "unknown config key(s) ['track_iter']"),
    ("bad loss weights", "sdf_centre")])
def test_each_bad_input_exits_2_with_one_line_naming_it(tmp_path, capsys, kind, message):
    d = bad_scene(tmp_path, kind)
    assert dfslam.main(["--scene", str(d), "--out", str(tmp_path / "o"), "--device", "cpu",
                        "--map-iters-first", "2", "--map-iters", "2", "--track-iters", "2"]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o" / "metrics.json").exists()  # nothing passed off as a result


def test_a_tracking_border_wider_than_the_image_exits_2(capsys):
    assert dfslam.main(["--scene", TINY, "--track-edge", "36"]) == 2
    assert "leaves no pixels" in capsys.readouterr().err
    assert dfslam.main(["--scene", TINY, "--track-edge", "60", "--downscale", "2"]) == 2  # 30 of 36
    assert "leaves no pixels" in capsys.readouterr().err


def test_unknown_flag_and_unavailable_device_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        dfslam.main(["--scene", TINY, "--no-such-flag", "1"])
    assert e.value.code == 2
    if not torch.cuda.is_available():
        assert dfslam.main(["--scene", TINY, "--device", "cuda"]) == 2
        assert "not available" in capsys.readouterr().err


def test_loss_weights_from_scene_json_as_a_list_or_by_name():
    cfg = dfslam.as_config({"track_weights": [1, 2, 3, 4, 5], "map_weights": {"sdf_centre": 6000}})
    assert cfg.track_weights == dfslam.Losses(1, 2, 3, 4, 5)
    assert cfg.map_weights == dfslam.Config().map_weights._replace(sdf_centre=6000)


# ---- the converters: TUM RGB-D and ScanNet into the scene layout ---------------------------
def tiny_frames(n):
    """The first n frames of data/tiny: colour uint8 (H, W, 3), depth in metres, c2w (4, 4)."""
    import imageio.v3 as iio
    scene = dfslam.load_scene(TINY)
    for i in range(n):
        depth = iio.imread(scene.depth_paths[i]).astype(np.float64) / scene.depth_scale
        yield iio.imread(scene.colour_paths[i])[..., :3], depth, scene.poses[i]


def write_tum(dst, n, drop_depth=(), drop_pose=(), jitter=0.004, camera=True):
    """data/tiny as a TUM RGB-D recording: 30 Hz colour; depth stamps jittered by +-jitter s,
    frames in drop_depth without depth; ground truth 3 ms after the colour, scalar-last
    quaternions, frames in drop_pose without one; depth x 5000; the camera in scene.json."""
    import imageio.v3 as iio
    for sub in ("rgb", "depth"):
        (dst / sub).mkdir(parents=True)
    rgb, dep, gt = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for i, (colour, depth, c2w) in enumerate(tiny_frames(n)):
        t = 1305031452.0 + i / 30
        iio.imwrite(dst / "rgb" / f"{t:.6f}.png", colour)
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        if i not in drop_depth:
            td = t + jitter * (-1) ** i
            iio.imwrite(dst / "depth" / f"{td:.6f}.png", np.round(depth * 5000).astype(np.uint16))
            dep.append(f"{td:.6f} depth/{td:.6f}.png")
        if i not in drop_pose:
            q = Rotation.from_matrix(c2w[:3, :3]).as_quat()  # scalar last
            gt.append(f"{t + 0.003:.4f} " + " ".join(f"{v:.9f}" for v in [*c2w[:3, 3], *q]))
    for name, lines in (("rgb.txt", rgb), ("depth.txt", dep), ("groundtruth.txt", gt)):
        (dst / name).write_text("\n".join(lines) + "\n")
    if camera:
        (dst / "scene.json").write_text(json.dumps({k: v for k, v in tiny_meta().items()
                                                    if k in ("fx", "fy", "cx", "cy", "bound")}))


def write_scannet(dst, n, bad_pose=None, colour_scale=1):
    """data/tiny as SensReader's export under frames/: N.jpg colour (colour_scale x the depth's
    size), depth in mm, pose/N.txt with -inf in frame bad_pose, intrinsic_color.txt."""
    import imageio.v3 as iio
    from PIL import Image
    root = dst / "frames"
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    meta = tiny_meta()
    for i, (colour, depth, c2w) in enumerate(tiny_frames(n)):
        big = Image.fromarray(colour).resize((96 * colour_scale, 72 * colour_scale))
        iio.imwrite(root / "color" / f"{i}.jpg", np.asarray(big), quality=95)
        iio.imwrite(root / "depth" / f"{i}.png", np.round(depth * 1000).astype(np.uint16))
        np.savetxt(root / "pose" / f"{i}.txt", np.full((4, 4), -np.inf) if i == bad_pose else c2w)
    s = colour_scale  # colour intrinsics of the larger colour image
    K = np.array([[meta["fx"] * s, 0, (meta["cx"] + 0.5) * s - 0.5, 0],
                  [0, meta["fy"] * s, (meta["cy"] + 0.5) * s - 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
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
    kept = [2, 3, 4, 5, 6, 7, 8, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
    assert scene.timestamps == [f"{1305031452.0 + i / 30:.6f}" for i in kept]
    truth = list(tiny_frames(20))
    for k, i in enumerate(kept):
        if i == 16:
            assert np.isnan(scene.poses[k]).all()
        else:
            posed = [j for j in range(20) if j not in poses_dropped]
            nearest = min(posed, key=lambda j: abs(j - i))
            assert np.allclose(scene.poses[k], truth[nearest][2], atol=1e-8)  # scalar-last read
    _, depth = dfslam.read_frame(scene, kept.index(3))
    assert torch.allclose(depth.double(), torch.tensor(truth[2][1]), atol=1e-4)  # frame 2's
    assert scene.depth_scale == 5000.0 and scene.K == (72.0, 72.0, 47.5, 35.5)
    assert f"wrote {len(kept)} frames" in capsys.readouterr().out


def test_tum_quaternion_is_scalar_last_as_scipy_reads_it(tmp_path):
    prepare = data_script("prepare_tum")
    write_tum(tmp_path / "rec", 2)
    q = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_quat()  # (x, y, z, w)
    gt = "\n".join(f"{1305031452.0 + i / 30:.4f} 1 2 3 " + " ".join(map(str, q)) for i in (0, 1))
    (tmp_path / "rec" / "groundtruth.txt").write_text(gt + "\n")
    prepare.convert([str(tmp_path / "rec"), str(tmp_path / "out")])
    T = np.loadtxt(tmp_path / "out" / "traj.txt")[0].reshape(4, 4)
    R = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    assert np.allclose(T[:3, :3], R) and np.allclose(T[:3, 3], [1, 2, 3])


def test_tum_freiburg_camera_by_name_and_undistortion_by_the_lens_model(tmp_path):
    prepare = data_script("prepare_tum")
    src = tmp_path / "rgbd_dataset_freiburg1_desk"
    write_tum(src, 2, camera=False)
    prepare.convert([str(src), str(tmp_path / "out"), "--frames", "1"])
    meta = json.load(open(tmp_path / "out" / "scene.json"))
    assert [meta[k] for k in ("fx", "fy", "cx", "cy", "depth_scale")] == [517.3, 516.5, 318.6,
                                                                          255.3, 5000.0]
    assert meta["config"]["track_weights"] == {"sdf_centre": 6000.0}  # the authors' fr1 weight
    assert (meta["config"]["track_iters"], meta["config"]["map_iters"]) == (15, 30)  # paper
    # an image that varies along both axes: undistorted, each pixel holds the value at the point
    # where the lens imaged its ray, OpenCV's model written out here
    H, W = 480, 640
    v, u = np.mgrid[:H, :W].astype(float)
    image = np.stack([u, v, u + 2 * v], -1)
    intr, dist = prepare.CAMERAS["freiburg1"]
    out = prepare.undistort(image, intr, dist)
    (fx, fy, cx, cy), (k1, k2, p1, p2, k3) = intr, dist
    for r, c in [(100, 100), (240, 320), (400, 550), (30, 600)]:
        x, y = (c - cx) / fx, (r - cy) / fy
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
        xd, yd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), \
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        assert np.allclose(out[r, c, :2], [fx * xd + cx, fy * yd + cy], atol=1e-6)
    assert np.allclose(prepare.undistort(image, intr, (0, 0, 0, 0, 0)), image)
    assert len(list((tmp_path / "out" / "results").glob("frame*.png"))) == 1  # --frames 1


def test_scannet_integer_names_larger_colour_and_an_unknown_pose(tmp_path):
    prepare = data_script("prepare_scannet")
    write_scannet(tmp_path / "scene0181_00", 12, bad_pose=5, colour_scale=2)
    prepare.convert([str(tmp_path / "scene0181_00"), str(tmp_path / "out")])
    scene = dfslam.load_scene(str(tmp_path / "out"))
    assert scene.timestamps == [str(i) for i in range(12)]  # 10 and 11 after 9, not after 1
    assert scene.K == pytest.approx((72.0, 72.0, 47.5, 35.5)) and (scene.H, scene.W) == (72, 96)
    assert np.isnan(scene.poses[5]).all() and np.isfinite(scene.poses[6]).all()
    truth = list(tiny_frames(12))
    colour, depth = dfslam.read_frame(scene, 11)  # 192 x 144 colour resized to 96 x 72
    assert torch.allclose(depth.double(), torch.tensor(truth[11][1]), atol=6e-4)
    assert (colour - torch.tensor(truth[11][0] / 255.0)).abs().mean() < 0.03
    assert np.allclose(scene.poses[10], truth[10][2], atol=1e-6)
    assert scene.config["track_weights"] == {"sdf_centre": 500.0}  # the authors' scene0181


def test_tiny_through_both_converters_gives_back_its_frames_camera_and_poses(tmp_path):
    """data/tiny written as a TUM recording and as a ScanNet export, converted back: the same
    frames (TUM's 0.2 mm depth steps, ScanNet's mm and jpg aside), camera and poses."""
    n, tiny = 6, dfslam.load_scene(TINY)
    write_tum(tmp_path / "tum", n)
    write_scannet(tmp_path / "scannet", n, bad_pose=3)
    data_script("prepare_tum").convert([str(tmp_path / "tum"), str(tmp_path / "from_tum")])
    data_script("prepare_scannet").convert([str(tmp_path / "scannet"), str(tmp_path / "from_sn")])
    for name, depth_step, colour_err in (("from_tum", 2e-4, 0), ("from_sn", 1e-3, 0.03)):
        scene = dfslam.load_scene(str(tmp_path / name))
        assert (scene.H, scene.W) == (tiny.H, tiny.W) and np.allclose(scene.K, tiny.K)
        assert np.array_equal(scene.bound, tiny.bound)
        for i in range(n):
            (c, d), (c0, d0) = dfslam.read_frame(scene, i), dfslam.read_frame(tiny, i)
            assert (d - d0).abs().max() <= depth_step / 2 + 1e-6
            assert (c - c0).abs().mean() <= colour_err
            if name == "from_sn" and i == 3:
                assert np.isnan(scene.poses[i]).all()
            else:
                assert np.allclose(scene.poses[i], tiny.poses[i], atol=1e-8)


@pytest.mark.parametrize("script,setup,message", [
    ("prepare_tum", "missing", "no such folder"), ("prepare_tum", "no camera", "no camera"),
    ("prepare_tum", "no depth list", "depth.txt"), ("prepare_tum", "not empty", "not empty"),
    ("prepare_tum", "missing depth image", "No such file"),
    ("prepare_scannet", "missing", "no such folder"),
    ("prepare_scannet", "count", "want as many of each")])
def test_converters_exit_2_with_one_line_on_bad_input(tmp_path, capsys, script, setup, message):
    src, dst = tmp_path / "src", tmp_path / "dst"
    if script == "prepare_tum" and setup != "missing":
        write_tum(src, 2, camera=setup != "no camera")
        if setup == "no depth list":
            (src / "depth.txt").unlink()
        if setup == "missing depth image":
            next((src / "depth").iterdir()).unlink()
        if setup == "not empty":
            dst.mkdir()
            (dst / "old.txt").write_text("x")
    if script == "prepare_scannet" and setup == "count":
        write_scannet(src, 3)
        (src / "frames" / "depth" / "2.png").unlink()
    module = data_script(script)
    assert module.run_main(module.convert, [str(src), str(dst)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_map_window_draws_each_frames_own_measurements(tiny_model, monkeypatch):
    """What map_window hands the loss for each ray is that frame's colour and depth at that
    pixel, decoded from the keyframe's 8- and 16-bit store (depth past 5 m included)."""
    scene, cfg, model = tiny_model
    seen, frame_loss = [], dfslam.frame_loss
    monkeypatch.setattr(dfslam, "frame_loss", lambda model, cfg, K, uv, c2w, rgb_m, depth_m, *a,
                        **kw: seen.append((uv, rgb_m, depth_m)) or frame_loss(
                            model, cfg, K, uv, c2w, rgb_m, depth_m, *a, **kw))
    frames = []
    for i in (1, 2):
        colour, depth = dfslam.read_frame(scene, i)
        depth[:, :20] *= 3  # some depths beyond 32767 units (5 m at tiny's depth scale)
        frames.append((colour, depth))
    keyframes = [dfslam.make_keyframe(c, d, torch.eye(4), scene.depth_scale) for c, d in frames]
    dfslam.map_window(model, dataclasses.replace(cfg, map_pixels=400), scene.K, keyframes,
                      torch.Generator().manual_seed(0), iters=1, n_fixed=2)
    uv, rgb_m, depth_m = seen[0]
    assert (depth_m > 5).any()
    for k, (colour, depth) in enumerate(frames):  # 200 rays a frame, in window order
        u, v = uv[200 * k:200 * (k + 1)].unbind(-1)
        torch.testing.assert_close(rgb_m[200 * k:200 * (k + 1)], colour[v, u])
        torch.testing.assert_close(depth_m[200 * k:200 * (k + 1)], depth[v, u])


def test_covisibility_points_span_the_authors_depth_range(tiny_model, monkeypatch):
    """map_keyframe measures overlap with 8 points along each ray, from 0.8 D to D + 0.5 m."""
    scene, cfg, model = tiny_model
    seen, covisibility = [], dfslam.covisibility
    monkeypatch.setattr(dfslam, "covisibility", lambda points, *a: seen.append(points) or
                        covisibility(points, *a))
    monkeypatch.setattr(dfslam, "map_window", lambda model, cfg, K, frames, *a, **kw: (
        torch.stack([f.c2w for f in frames]), 0.0))
    colour, depth = dfslam.read_frame(scene, 3)
    c2w = yawed(20, [0.1, 0.2, 1.0])
    keyframes = [dfslam.make_keyframe(colour, depth, torch.eye(4), scene.depth_scale)]
    dfslam.map_keyframe(model, cfg, scene.K, keyframes,
                        dfslam.make_keyframe(colour, depth, c2w, scene.depth_scale),
                        torch.Generator().manual_seed(0))
    z = ((seen[0] - c2w[:3, 3]) @ c2w[:3, :3])[:, 2].view(cfg.covis_pixels, cfg.covis_points)
    D = z[:, 0] / 0.8  # each ray's measured depth
    assert torch.isclose(D[:, None], depth.flatten()[None], atol=1e-4).any(1).all()  # measured
    torch.testing.assert_close(z[:, -1], D + 0.5)
    torch.testing.assert_close(z.diff(dim=1), ((D * 0.2 + 0.5) / 7)[:, None].expand(-1, 7))
    assert (D > 0).all() and len(keyframes) == 2


def test_each_pose_learning_rate_moves_its_own_half_of_the_pose(tiny_model, monkeypatch):
    """Adam's first step moves every parameter by its learning rate, so the second iteration's
    pose is T exp(xi) with |rho_k| = lr_trans and |phi_k| = lr_rot: in tracking and in mapping."""
    scene, cfg, model = tiny_model
    cfg = dataclasses.replace(cfg, track_iters=2, map_iters=2, track_lr_trans=0.003,
                              track_lr_rot=0.007, map_lr_trans=0.004, map_lr_rot=0.009)
    seen, frame_loss = [], dfslam.frame_loss
    monkeypatch.setattr(dfslam, "frame_loss", lambda model, cfg, K, uv, c2w, *a, **kw:
                        seen.append(c2w.detach()) or frame_loss(model, cfg, K, uv, c2w, *a, **kw))
    colour, depth = dfslam.read_frame(scene, 2)
    T, g = torch.tensor(scene.poses[2], dtype=torch.float32), torch.Generator().manual_seed(0)

    def increment(T1):  # xi = (rho, phi) of T^-1 T1, to first order in phi
        D = torch.linalg.inv(T).double() @ T1.double()
        R = D[:3, :3]
        phi = torch.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
        return D[:3, 3] - 0.5 * torch.linalg.cross(phi, D[:3, 3]), phi
    dfslam.track(model, cfg, scene.K, colour, depth, T, g)
    rho, phi = increment(seen[1][0])
    assert np.allclose(rho.abs(), 0.003, rtol=0.05) and np.allclose(phi.abs(), 0.007, rtol=0.05)
    seen.clear()
    kf = dfslam.make_keyframe(colour, depth, T, scene.depth_scale)
    dfslam.map_window(model, cfg, scene.K, [kf, kf], g, iters=2, n_fixed=1)
    rho, phi = increment(seen[1][cfg.map_pixels // 2])  # the second (free) frame's first ray
    assert np.allclose(rho.abs(), 0.004, rtol=0.05) and np.allclose(phi.abs(), 0.009, rtol=0.05)
    torch.testing.assert_close(seen[1][0], T)  # the first frame is held


def test_tracking_draws_pixels_clear_of_its_border_and_frame_0_keeps_its_pose(tiny_model,
                                                                              monkeypatch):
    scene, cfg, model = tiny_model
    seen, frame_loss = [], dfslam.frame_loss
    monkeypatch.setattr(dfslam, "frame_loss", lambda model, cfg, K, uv, *a, **kw:
                        seen.append(uv) or frame_loss(model, cfg, K, uv, *a, **kw))
    colour, depth = dfslam.read_frame(scene, 2)
    T, g = torch.tensor(scene.poses[2], dtype=torch.float32), torch.Generator().manual_seed(0)
    dfslam.track(model, dataclasses.replace(cfg, track_edge=12, track_iters=3), scene.K, colour,
                 depth, T, g)
    u, v = torch.cat(seen).unbind(-1)
    assert u.min() >= 12 and u.max() < scene.W - 12 and v.min() >= 12 and v.max() < scene.H - 12
    first = dfslam.make_keyframe(colour, depth, T, scene.depth_scale)  # the map's origin
    pose, _ = dfslam.map_keyframe(model, dataclasses.replace(cfg, map_iters_first=3), scene.K, [],
                                  first, g)
    torch.testing.assert_close(pose, T, atol=1e-6, rtol=0)  # mapped, never moved


def test_make_tiny_makes_harder_rooms(tmp_path):
    """--speed scales the motion a frame, --objects adds small objects the SDF sees, --photo
    textures the room with photographs (for rooms harder than data/tiny)."""
    import imageio.v3 as iio
    make_tiny = data_script("make_tiny")
    step = lambda poses: np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert np.allclose(step(make_tiny.trajectory(5, 2.0)) / step(make_tiny.trajectory(10)[::2]),
                       1, atol=0.02)  # twice as fast: every other frame of the slow walk
    walks = [make_tiny.trajectory(60, 1.2, path) for path in (0, 1, 2)]  # other walks, same pace
    assert all(0.017 < step(w).min() and step(w).max() < 0.03 for w in walks)  # metres
    assert min(np.abs(a[:, :3] - b[:, :3]).max() for a in walks for b in walks
               if a is not b) > 0.1  # rotation or position apart somewhere along the walk
    rng = np.random.default_rng(0)
    obj = {**make_tiny.make_objects(rng), "extra": make_tiny.extra_objects(rng, 3)}
    centres = np.array([c for _, c, _ in obj["extra"]])
    assert make_tiny.part_sdfs(centres, obj).argmin(-1).tolist() == [5, 6, 7]
    for flags, out in (([], "plain"), (["--photo", "--objects", "4"], "hard")):
        make_tiny.main(["--out", str(tmp_path / out), "--frames", "1", "--width", "32",
                        "--height", "24", "--gt-voxel", "0.1", *flags])
    plain, hard = (iio.imread(tmp_path / d / "results" / "frame000000.png")
                   for d in ("plain", "hard"))
    assert plain.shape == hard.shape == (24, 32, 3) and np.abs(plain - hard.astype(int)).mean() > 10
