"""Tests for dfslam.py: each equation against a slow, obvious computation, the properties the
paper states, and one end-to-end run on data/tiny.   python -m pytest -q"""
import dataclasses
import json
import math
import os

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import dfslam

HERE = os.path.dirname(os.path.abspath(__file__))
TINY = os.path.join(HERE, "data", "tiny")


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
def test_trilinear_matches_hand_lookup():
    g = torch.Generator().manual_seed(1)
    grid = torch.randn(1, 3, 4, 5, 6, generator=g, dtype=torch.float64)
    size = torch.tensor([6, 5, 4], dtype=torch.float64)  # (W, H, D)
    pos = torch.rand(40, 3, generator=g, dtype=torch.float64) * (size - 1)
    pos[:3] = torch.tensor([[0.0, 0, 0], [5, 4, 3], [5, 0, 3]], dtype=torch.float64)  # corners
    fast = dfslam.trilinear(grid, pos)
    u = 2 * pos / (size - 1) - 1  # the same points in grid_sample's align_corners=True units
    slow = torch.stack([slow_trilinear(grid, p, True, border=False) for p in u])
    torch.testing.assert_close(fast, slow)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_trilinear_stacked_slices_equal_3d_grid_sample_with_gradients(threads):
    """The stacked-slice lookup against the readable one it replaces: values, both gradients."""
    g = torch.Generator().manual_seed(5)
    grid = torch.randn(1, 2, 7, 5, 6, generator=g, dtype=torch.float64)  # uneven sizes
    size = torch.tensor([6, 5, 7], dtype=torch.float64)
    pos = torch.rand(41, 3, generator=g, dtype=torch.float64) * (size - 1)  # 41: uneven split
    cotangent = torch.randn(41, 2, generator=g, dtype=torch.float64)
    results = []
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for lookup in (dfslam.trilinear, lambda G, p: torch.nn.functional.grid_sample(
                G, (2 * p / (size - 1) - 1).view(1, 1, 1, -1, 3), align_corners=True,
                padding_mode="border").view(2, -1).t()):
            G, p = grid.clone().requires_grad_(), pos.clone().requires_grad_()
            out = lookup(G, p)
            out.backward(cotangent)
            results.append((out, G.grad, p.grad))
    finally:
        torch.set_num_threads(before)
    for fast, slow in zip(*results):
        torch.testing.assert_close(fast, slow)


def test_trilinear_at_grid_nodes_returns_node_values():
    grid = torch.arange(2 * 3 * 4 * 5, dtype=torch.float32).view(1, 2, 3, 4, 5)
    pos = torch.tensor([[4.0, 1.0, 2.0]])  # node (x=4, y=1, z=2)
    torch.testing.assert_close(dfslam.trilinear(grid, pos)[0], grid[0, :, 2, 1, 4])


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
    room0 = np.array([[-2.9, 8.9], [-3.2, 5.5], [-3.5, 3.3]])
    cfg = dfslam.Config(geo_hidden=0)  # the authors' linear geometry decoder
    count = lambda b: sum(p.numel() for p in dfslam.SceneModel(cfg, b).parameters())
    assert count(room0) == 10_627_846  # the authors' code at their room0 bound
    assert count(room0 * 2) == count(room0) == count(room0 * 4)


def test_parameter_count_matches_the_papers_table5_and_fig7():
    """Table 5's "10.15 MB" is the parameter count / 2^20 at ESLAM's room0 bound; Fig. 7: the
    count does not grow with the scene (cubes of 5, 10, 20 and 40 m)."""
    cfg = dfslam.Config(geo_hidden=0)
    count = lambda b: sum(p.numel() for p in dfslam.SceneModel(cfg, b).parameters())
    eslam_room0 = [[-1.9, 7.9], [-2.2, 4.5], [-2.5, 2.3]]
    assert count(eslam_room0) == 10_646_962 and round(10_646_962 / 2 ** 20, 2) == 10.15
    cubes = [count([[0, m]] * 3) for m in (5, 10, 20, 40)]
    assert len(set(cubes)) == 1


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


def test_weights_on_a_plane_are_nonnegative_at_most_one_and_peak_at_the_surface():
    D = torch.tensor([0.5, 1.0, 2.5])
    z, sdf = plane_rays(D)
    w = dfslam.sdf_to_weights(sdf, 10.0)
    assert (w >= 0).all() and (w.sum(-1) <= 1 + 1e-6).all()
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
                                    torch.full((300, 3), 0.5), depth_of(uv.float()),
                                    cfg.map_weights, float("inf"), g)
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
    front, center, tail = dfslam.sample_masks(z, D, tr=tr, center_band=0.4)
    back = z > D + tr
    assert front.tolist()[0] == [True, True, False, False, False, False, False, False, False, False,
                                 False]
    assert center.tolist()[0] == [False, False, False, False, True, True, True, False, False,
                                  False, False]
    assert tail.tolist()[0] == [False, False, True, True, False, False, False, True, True, False,
                                False]
    total = front.int() + center.int() + tail.int() + back.int()
    assert (total == 1).all()  # every sample in exactly one band


def test_loss_terms_match_per_ray_loops():
    g = torch.Generator().manual_seed(6)
    R, S, tr = 5, 30, 0.06
    D = 0.5 + torch.rand(R, generator=g)
    z = torch.sort(torch.rand(R, S, generator=g) * 1.2 * D[:, None] + 0.0, -1).values
    sdf = torch.randn(R, S, generator=g)
    rgb, C = torch.rand(R, 3, generator=g), torch.rand(R, 3, generator=g)
    depth = D + 0.01 * torch.randn(R, generator=g)
    valid = torch.tensor([True, True, False, True, True])
    terms = dfslam.loss_terms(rgb, depth, sdf, z, C, D, valid, tr=tr, center_band=0.4)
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
    expect = [((C - rgb) ** 2).mean().item(),
              ((D - depth)[valid] ** 2).mean().item(),
              *(sum(v) / len(v) if v else 0.0 for v in per_ray.values())]
    assert np.allclose([t.item() for t in terms], expect, rtol=1e-5, atol=1e-9)
    weights = (5.0, 0.1, 5.0, 2000.0, 10.0)
    assert math.isclose(dfslam.total_loss(terms, weights).item(),  # Eq. (11)
                        sum(w * e for w, e in zip(weights, expect)), rel_tol=1e-5)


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
    rho, phi = xi[:3], xi[3:]
    th = phi.norm()
    Kx = dfslam.hat(torch.cat([torch.zeros(3, dtype=xi.dtype), phi / th]))[:3, :3]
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
    cfg = dfslam.resolve_config(scene, {"device": "cpu"})
    metrics, model, est = dfslam.run(cfg, scene, out, log=lambda s: None)
    metrics.update(dfslam.reconstruct(cfg, scene, dfslam.frame_ids(cfg, scene), model, est, out))
    return scene, cfg, metrics, model, est, out


def test_end_to_end_tiny_tracks_under_1cm(tiny_run):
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


def test_ply_write_read_round_trip_and_ascii(tmp_path):
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(50, 3)).astype(np.float32)
    faces = rng.integers(0, 50, size=(80, 3))
    colours = rng.integers(0, 256, size=(50, 3)).astype(np.uint8)
    dfslam.write_ply(tmp_path / "m.ply", verts, faces, colours)
    v, f, c = dfslam.read_ply(tmp_path / "m.ply")
    assert (v == verts).all() and (f == faces).all() and (c == colours).all()
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\ncomment by hand\nelement vertex 3\nproperty float x\n"
        "property float y\nproperty float z\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0.5\n0 2 0\n3 0 1 2\n")
    v, f, c = dfslam.read_ply(tmp_path / "a.ply")
    assert np.allclose(v, [[0, 0, 0], [1, 0, 0.5], [0, 2, 0]]) and f.tolist() == [[0, 1, 2]]
    assert c is None


def test_mesh_metrics_against_itself_and_a_shifted_copy():
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    same = dfslam.mesh_metrics((verts, faces), (verts, faces), 100_000, 0)
    assert same == {"acc_cm": 0.0, "comp_cm": 0.0, "comp_ratio_pct": 100.0}
    shifted = dfslam.mesh_metrics((verts + [0, 0, 0.01], faces), (verts, faces), 100_000, 0)
    assert abs(shifted["acc_cm"] - 1) < 0.1 and abs(shifted["comp_cm"] - 1) < 0.1
    assert shifted["comp_ratio_pct"] == 100.0
    far = dfslam.mesh_metrics((verts + [0, 0, 0.1], faces), (verts, faces), 10_000, 0)
    assert far["comp_ratio_pct"] == 0.0 and abs(far["acc_cm"] - 10) < 0.1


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


def test_end_to_end_tiny_reconstruction(tiny_run):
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


def test_tracking_recovers_a_perturbed_pose(tiny_run):
    scene, cfg, _, model, _, _ = tiny_run
    i = 20
    colour, depth = dfslam.read_frame(scene, i)
    gt = torch.tensor(scene.poses[i], dtype=torch.float32)
    xi = torch.tensor([0.015, -0.01, 0.01, 0.02, -0.025, 0.015])  # 2.06 cm, 2.07 degrees
    start = gt @ dfslam.se3_exp(xi)
    assert (start - gt)[:3, 3].norm() >= 0.02
    cfg = dataclasses.replace(cfg, track_iters=120)
    T, _ = dfslam.track(model, cfg, scene.K, colour, depth, start, torch.Generator().manual_seed(0))
    assert (T - gt)[:3, 3].norm() < 3e-3
    angle = math.acos(min(1.0, ((T[:3, :3].T @ gt[:3, :3]).trace().item() - 1) / 2))
    assert math.degrees(angle) < 0.3


def test_command_line_is_deterministic_and_writes_outputs(tmp_path):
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
    assert dfslam.main(["--scene", str(tmp_path / "missing")]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert dfslam.main(["--scene", str(tmp_path)]) == 2
    assert "not a known layout" in capsys.readouterr().err
    assert dfslam.main(["--scene", TINY, "--basis-dims", "18"]) == 2  # resos, bands not given
    assert "one value a level" in capsys.readouterr().err


def test_make_tiny_regenerates_the_bundled_scene(tmp_path):
    import importlib.util
    path = os.path.join(HERE, "data", "make_tiny.py")
    spec = importlib.util.spec_from_file_location("make_tiny", path)
    make_tiny = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_tiny)
    make_tiny.main(["--out", str(tmp_path), "--frames", "2"])  # the same first two frames
    for name in ("results/frame000001.png", "results/depth000001.png", "mesh_gt.ply", "scene.json"):
        assert (tmp_path / name).read_bytes() == open(os.path.join(TINY, name), "rb").read(), name
    first = open(os.path.join(TINY, "traj.txt")).read().splitlines()[:2]
    assert (tmp_path / "traj.txt").read_text().splitlines() == first


# ---- data layouts: TUM RGB-D, ScanNet, custom data, bad input -----------------------------
def tiny_frames(n):
    """The first n frames of data/tiny: colour uint8 (H, W, 3), depth in metres, c2w (4, 4)."""
    import imageio.v3 as iio
    scene = dfslam.load_scene(TINY)
    for i in range(n):
        depth = iio.imread(scene.depth_paths[i]).astype(np.float64) / scene.depth_scale
        yield iio.imread(scene.colour_paths[i])[..., :3], depth, scene.poses[i]


def tiny_meta(**camera):
    """data/tiny's scene.json, with its camera keys replaced by `camera` (None: dropped)."""
    meta = json.load(open(os.path.join(TINY, "scene.json")))
    meta.update(camera)
    return {k: v for k, v in meta.items() if v is not None}


def write_tum(dst, n, drop=(), jitter=0.004):
    """data/tiny as a TUM RGB-D sequence: 30 Hz colour, depth stamps jittered by +-jitter s with
    the frames in `drop` missing, ground truth at the colour stamps + 3 ms, depth x 5000."""
    import imageio.v3 as iio
    for sub in ("rgb", "depth"):
        (dst / sub).mkdir(parents=True)
    rgb, dep, gt = (["# color images", "# file: 'tiny.bag'", "# timestamp filename"],
                    ["# depth maps", "# file: 'tiny.bag'", "# timestamp filename"],
                    ["# ground truth trajectory", "# file: 'tiny.bag'",
                     "# timestamp tx ty tz qx qy qz qw"])
    for i, (colour, depth, c2w) in enumerate(tiny_frames(n)):
        t = 1305031452.0 + i / 30
        iio.imwrite(dst / "rgb" / f"{t:.6f}.png", colour)
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        if i not in drop:
            td = t + jitter * (-1) ** i
            iio.imwrite(dst / "depth" / f"{td:.6f}.png", np.round(depth * 5000).astype(np.uint16))
            dep.append(f"{td:.6f} depth/{td:.6f}.png")
        q = Rotation.from_matrix(c2w[:3, :3]).as_quat()  # scalar last
        gt.append(f"{t + 0.003:.4f} " + " ".join(f"{v:.9f}" for v in [*c2w[:3, 3], *q]))
    for name, lines in (("rgb.txt", rgb), ("depth.txt", dep), ("groundtruth.txt", gt)):
        (dst / name).write_text("\n".join(lines) + "\n")
    (dst / "scene.json").write_text(json.dumps(tiny_meta(depth_scale=5000.0)))


def write_scannet(dst, n, bad_pose=None, colour_scale=1):
    """data/tiny as exported ScanNet frames under frames/: N.jpg colour (colour_scale x the
    depth's size), depth in mm, pose/N.txt with -inf in frame bad_pose, intrinsic_color.txt."""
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
    (dst / "scene.json").write_text(json.dumps({"bound": meta["bound"], "config": meta["config"]}))


def copy_tiny(dst, n, meta=None, traj=True):
    """The first n frames of data/tiny in its own (Replica) layout, scene.json replaced by meta."""
    import shutil
    (dst / "results").mkdir(parents=True)
    for i in range(n):
        for kind in ("frame", "depth"):
            shutil.copy(os.path.join(TINY, "results", f"{kind}{i:06d}.png"), dst / "results")
    if traj:
        lines = open(os.path.join(TINY, "traj.txt")).read().splitlines()[:n]
        (dst / "traj.txt").write_text("\n".join(lines) + "\n")
    (dst / "scene.json").write_text(json.dumps(tiny_meta() if meta is None else meta))
    return dst


def test_tum_reader_associates_jittered_stamps_and_reads_scalar_last_quaternions(tmp_path):
    write_tum(tmp_path / "rgbd_dataset_freiburg3_tiny", 14, drop=(3, 7, 8, 9, 10, 11))
    scene = dfslam.load_scene(str(tmp_path / "rgbd_dataset_freiburg3_tiny"))
    # frame 3's depth is missing, frame 2's is 29 ms away: frame 3 is kept with it; 7-11 are
    # missing together, so frame 9 has no depth within 0.08 s (6 and 12 are 67 ms from 8 and 10)
    kept = [0, 1, 2, 3, 4, 5, 6, 7, 8, 10, 11, 12, 13]
    assert scene.layout == "tum" and len(scene.colour_paths) == len(kept)
    assert scene.timestamps == [f"{1305031452.0 + i / 30:.6f}" for i in kept]
    assert os.path.basename(scene.depth_paths[3]) == f"{1305031452.0 + 2 / 30 + 0.004:.6f}.png"
    src = [c2w for _, _, c2w in tiny_frames(14)]
    assert np.allclose(scene.poses, np.array(src)[kept], atol=1e-8)
    assert scene.K == (72.0, 72.0, 47.5, 35.5) and scene.depth_scale == 5000.0
    colour, depth = dfslam.read_frame(scene, 0)
    _, d0, _ = next(tiny_frames(1))
    assert torch.allclose(depth.double(), torch.tensor(d0), atol=1e-4)  # 0.2 mm steps


def test_tum_quaternion_is_scalar_last_as_scipy_reads_it(tmp_path):
    write_tum(tmp_path / "rgbd_dataset_freiburg3_q", 2)
    q = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_quat()  # (x, y, z, w)
    gt = "\n".join(f"{1305031452.0 + i / 30:.4f} 1 2 3 " + " ".join(map(str, q)) for i in (0, 1))
    (tmp_path / "rgbd_dataset_freiburg3_q" / "groundtruth.txt").write_text(gt + "\n")
    scene = dfslam.load_scene(str(tmp_path / "rgbd_dataset_freiburg3_q"))
    R = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    assert np.allclose(scene.poses[0][:3, :3], R) and np.allclose(scene.poses[0][:3, 3], [1, 2, 3])


def test_tum_camera_from_the_folder_name_and_undistortion(tmp_path):
    write_tum(tmp_path / "rgbd_dataset_freiburg1_desk", 1)
    (tmp_path / "rgbd_dataset_freiburg1_desk" / "scene.json").unlink()
    scene = dfslam.load_scene(str(tmp_path / "rgbd_dataset_freiburg1_desk"))
    assert scene.K == (517.3, 516.5, 318.6, 255.3) and scene.depth_scale == 5000.0
    assert scene.distortion == (517.3, 516.5, 318.6, 255.3, 0.2624, -0.9531, -0.0054, 0.0026,
                                1.1633)
    # a ramp image whose value is its own column: undistorted, each pixel holds the column the
    # lens imaged it at, the Brown-Conrady model written out here
    H, W = 480, 640
    ramp = np.broadcast_to(np.arange(W, dtype=np.float64)[None, :, None], (H, W, 3))
    out = dfslam.undistort(ramp, scene.distortion)
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = scene.distortion
    for v, u in [(100, 100), (240, 320), (400, 550)]:
        x, y = (u - cx) / fx, (v - cy) / fy
        r2 = x * x + y * y
        xd = x * (1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3) + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        assert abs(out[v, u, 0] - (fx * xd + cx)) < 1e-6
    assert np.allclose(dfslam.undistort(ramp, (fx, fy, cx, cy, 0, 0, 0, 0, 0)), ramp)


def test_scannet_reader_sorts_by_number_resizes_colour_and_keeps_unknown_poses(tmp_path):
    write_scannet(tmp_path / "scene0000_00", 12, bad_pose=5, colour_scale=2)
    scene = dfslam.load_scene(str(tmp_path / "scene0000_00"))
    assert scene.layout == "scannet" and scene.timestamps == list(range(12))  # 10, 11 after 9
    assert [os.path.basename(p) for p in scene.colour_paths[9:11]] == ["9.jpg", "10.jpg"]
    assert scene.K == pytest.approx((72.0, 72.0, 47.5, 35.5)) and (scene.H, scene.W) == (72, 96)
    assert not np.isfinite(scene.poses[5]).any() and np.isfinite(scene.poses[6]).all()
    colour, depth = dfslam.read_frame(scene, 11)  # 192 x 144 colour resized to 96 x 72
    c11, d11, _ = list(tiny_frames(12))[11]
    assert colour.shape == (72, 96, 3) and torch.allclose(depth.double(), torch.tensor(d11),
                                                          atol=6e-4)
    assert (colour - torch.tensor(c11 / 255.0)).abs().mean() < 0.03


def test_scannet_reader_without_a_frames_level(tmp_path):
    import shutil
    write_scannet(tmp_path / "s", 3)
    for sub in ("color", "depth", "pose", "intrinsic"):
        shutil.move(str(tmp_path / "s" / "frames" / sub), str(tmp_path / "s" / sub))
    (tmp_path / "s" / "frames").rmdir()
    scene = dfslam.load_scene(str(tmp_path / "s"))
    assert scene.layout == "scannet" and len(scene.colour_paths) == 3
    assert np.allclose(scene.poses[2], list(tiny_frames(3))[2][2], atol=1e-6)


def test_downscale_and_crop_shrink_images_and_intrinsics_together():
    scene = dfslam.load_scene(TINY)
    cfg = dfslam.resolve_config(scene, {"downscale": 2, "crop_edge": 2})
    small = dfslam.prepare_scene(scene, cfg, log=lambda s: None)
    assert (small.H, small.W) == (34, 46)
    colour, depth = dfslam.read_frame(small, 5)
    big_c, big_d = dfslam.read_frame(scene, 5)
    assert colour.shape == (34, 46, 3) and depth.shape == (34, 46)
    torch.testing.assert_close(colour[3, 4], big_c[8:10, 10:12].mean((0, 1)))  # 2 + 2 * (3, 4)
    assert depth[3, 4] in big_d[8:10, 10:12]  # a measured value, not a blend across an edge
    # the same world point through both cameras: pixel centres map onto each other
    (fx, fy, cx, cy), (Fx, Fy, Cx, Cy) = small.K, scene.K
    u, v = 4, 3
    x = ((u - cx) / fx, (v - cy) / fy)
    U, V = 2 + 2 * u + 0.5, 2 + 2 * v + 0.5  # the block's centre in the source image
    assert np.allclose(x, ((U - Cx) / Fx, (V - Cy) / Fy))


def test_tiny_in_tum_and_scannet_layouts_gives_the_same_ate(tmp_path):
    """data/tiny converted to the two other layouts, run with the same settings (the Replica
    preset plus scene.json's config; the other presets change iterations and crop)."""
    n = 20
    write_tum(tmp_path / "rgbd_dataset_freiburg3_tiny", n)
    write_scannet(tmp_path / "scene_tiny", n, bad_pose=7)
    copy_tiny(tmp_path / "replica_tiny", n)
    ate = {}
    for name in ("replica_tiny", "rgbd_dataset_freiburg3_tiny", "scene_tiny"):
        out = tmp_path / "out" / name
        assert dfslam.main(["--scene", str(tmp_path / name), "--out", str(out), "--preset",
                            "replica", "--device", "cpu"]) == 0
        ate[name] = json.load(open(out / "metrics.json"))["ate_rmse_cm"]
    assert len((tmp_path / "out" / "scene_tiny" / "traj_gt.txt").read_text().splitlines()) == n - 1
    stamp = (tmp_path / "out" / "rgbd_dataset_freiburg3_tiny" / "traj_est.txt").read_text().split()[0]
    assert stamp == "1305031452.000000"  # TUM's own timestamps, so evo pairs with groundtruth.txt
    assert ate["replica_tiny"] < 1.0
    for name, value in ate.items():
        assert abs(value - ate["replica_tiny"]) < 0.2, ate


def test_no_ground_truth_no_bound_and_a_frame_without_depth(tmp_path, capsys):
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
    elif kind == "bound misses camera":
        (d / "scene.json").write_text(json.dumps(tiny_meta(bound=[[5, 6], [5, 6], [5, 6]])))
    elif kind == "bad bound":
        (d / "scene.json").write_text(json.dumps(tiny_meta(bound=[[0, 1], [0, 1]])))
    elif kind == "unknown key":
        (d / "scene.json").write_text(json.dumps(tiny_meta(focal=72)))
    elif kind == "unknown config key":
        (d / "scene.json").write_text(json.dumps(tiny_meta(config={"track_iter": 3})))
    return d


@pytest.mark.parametrize("kind,message", [
    ("no frames", "0 colour and 0 depth frames"), ("truncated image", "frame000001.png"),
    ("sizes differ", "do not match the camera"), ("first depth zero", "no valid depth"),
    ("nan pose", "pose is not finite"), ("short traj", "1 lines of 16 numbers for 3 frames"),
    ("bound misses camera", "does not contain the first camera"), ("unknown key", "'focal'"),
    ("bad bound", "'bound' is not [[xmin, xmax]"),
    ("unknown config key", "unknown config key(s) ['track_iter']")])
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


def test_unknown_flag_and_unavailable_device_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        dfslam.main(["--scene", TINY, "--no-such-flag", "1"])
    assert e.value.code == 2
    if not torch.cuda.is_available():
        assert dfslam.main(["--scene", TINY, "--device", "cuda"]) == 2
        assert "not available" in capsys.readouterr().err


# ---- benchmark and the paper's Fig. 7 -------------------------------------------------------
def test_bench_times_every_line_and_its_ratios():
    cfg = small_cfg(track_pixels=64, map_pixels=128, track_iters=2, map_iters=2, bench_reps=1,
                    track_edge=2, device="cpu")
    t = dfslam.bench(cfg, [[-1, 1], [-1, 1], [0, 2]], 24, 32)
    for key in ("track_iter", "track_floor", "map_iter", "map_floor", "lookup_stacked_2d",
                "lookup_grid_sample_3d", "render_feature_integration", "render_volume"):
        assert t[key] > 0, key
    assert t["map_ratio"] == t["map_iter"] / t["map_floor"] and t["samples"] == 20
    assert t["n_params"] == sum(p.numel() for p in dfslam.SceneModel(
        cfg, [[-1, 1], [-1, 1], [0, 2]]).parameters())


def test_fig7_factor_grids_constant_dense_cubic_planes_quadratic():
    rows = dfslam.size_curve(small_cfg(), (5, 10, 20, 40))
    assert len({r[1] for r in rows}) == 1  # the factor grids: the same count at every size
    for (L0, _, dense0, planes0), (L1, _, dense1, planes1) in zip(rows, rows[1:]):
        assert 7 < dense1 / dense0 < 9 and 3.5 < planes1 / planes0 < 4.5  # x2 side: x8, x4
    picture = dfslam.size_picture(rows)
    assert picture.shape == (480, 480, 3) and picture.dtype == np.uint8
