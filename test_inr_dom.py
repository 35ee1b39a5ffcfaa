"""Tests of the INR-DOM reference: each asserts a real property against independent truth."""

import itertools
import math

import numpy as np
import pytest
import torch

import inr_dom as m
from inr_dom import (
    Config,
    DepthCamera,
    Obstacle,
    chamfer_distance,
    cKDTree,
    complete_cloud,
    earth_movers_distance,
    farthest_point_sampling,
    medial_axis,
    resample_closed_polyline,
    tube_sdf,
    voxel_thin,
)

torch.set_num_threads(1)
CFG = m.Config()


# --------------------------------------------------------------------------------------------------
# Helpers: drive the simulated gripper like a policy would, through the velocity interface.
# --------------------------------------------------------------------------------------------------

def two_poles(half_gap=0.07, height=0.03):
    return [m.Obstacle("cylinder", (-half_gap, 0.0), radius=0.01, z_top=height),
            m.Obstacle("cylinder", (half_gap, 0.0), radius=0.01, z_top=height)]


def looped_sim(half_twists, band=None, half_gap=0.07):
    band = band or m.BandType(0.10, 0.01)
    n = m.particle_count(band, CFG)
    return m.BandSim(band, two_poles(half_gap), CFG,
                     centres=m.looped_centres(n, half_gap, 0.018, half_twists))


def goto(sim, target, close=None, steps=300, tol=1e-3):
    """Proportional servo of the tip to `target` (the speed clamp limits it)."""
    close = sim.gripper.closed if close is None else close
    for _ in range(steps):
        d = np.asarray(target, float) - sim.gripper.position
        if np.linalg.norm(d) < tol:
            break
        sim.gripper.command(10 * d, np.zeros(3), close)
        assert sim.step() is None, sim.truncation
    sim.gripper.command(np.zeros(3), np.zeros(3), close)


def yaw(sim, angle):
    """Turn the closed gripper about z by `angle` at full angular speed, then settle."""
    steps = round(abs(angle) / (CFG.w_max * CFG.dt * CFG.substeps))
    for _ in range(steps):
        sim.gripper.command(np.zeros(3), np.array([0, 0, math.copysign(CFG.w_max, angle)]), True)
        assert sim.step() is None, sim.truncation
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    for _ in range(5):
        assert sim.step() is None, sim.truncation


def grasp_right_tip_and_lift(sim, lift=0.09, pull_to=0.11):
    """Grasp the right lobe at its tip, lift it above the pole and pull it taut."""
    xy = sim.xy()
    i = int(np.argmax(xy[:, 0]))
    goto(sim, [xy[i, 0], xy[i, 1], 0.05], close=False)
    goto(sim, [xy[i, 0], xy[i, 1], sim.r], close=False)
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    assert sim.held.any()
    goto(sim, [xy[i, 0], xy[i, 1], lift])
    goto(sim, [pull_to, 0.0, lift])


def put_back_and_release(sim, x=0.10):
    goto(sim, [x, 0.0, 0.09])
    goto(sim, [x, 0.0, 0.005])
    sim.gripper.command(np.zeros(3), np.zeros(3), False)
    for _ in range(10):
        assert sim.step() is None, sim.truncation


# --------------------------------------------------------------------------------------------------
# 2. Geometry utilities
# --------------------------------------------------------------------------------------------------

def test_segment_intersections_against_brute_force():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, (9, 2))
    a, b, ta, tb = m.segment_intersections(xy)
    found = set(zip(a.tolist(), b.tolist()))
    n = len(xy)
    for i, j in itertools.combinations(range(n), 2):
        if m.cyclic_distance(i, j, n) <= 1:
            continue
        p, q = xy[i], xy[(i + 1) % n]
        r, s = xy[j], xy[(j + 1) % n]
        # brute force: dense sampling of segment i, sign changes of the side of segment j
        t = np.linspace(0, 1, 20001)
        pts = p + t[:, None] * (q - p)
        side = m.cross2(s - r, pts - r)
        u = np.linspace(0, 1, 20001)
        pts2 = r + u[:, None] * (s - r)
        side2 = m.cross2(q - p, pts2 - p)
        crosses = (np.sign(side[0]) != np.sign(side[-1])) and (np.sign(side2[0]) != np.sign(side2[-1]))
        assert ((i, j) in found) == crosses
    for i, j, s_, t_ in zip(a, b, ta, tb):  # the parameters give the same point on both segments
        np.testing.assert_allclose(xy[i] + s_ * (xy[(i + 1) % n] - xy[i]),
                                   xy[j] + t_ * (xy[(j + 1) % n] - xy[j]), atol=1e-12)


# --------------------------------------------------------------------------------------------------
# 2. Geometry utilities and 5. depth camera (tests written against sphere tracing / brute force)
# --------------------------------------------------------------------------------------------------
CAM = Config()  # the default camera: 160 x 160, 32 deg vertical field of view


# ------------------------------------------------------------------------------------- scenes
def ring(n=55, centre=(0.0, 0.04), radius=0.055, r=0.005):
    """A round band resting on the table (centre z = r)."""
    phi = 2 * np.pi * np.arange(n) / n
    return np.stack(
        [centre[0] + radius * np.cos(phi), centre[1] + radius * np.sin(phi), np.full(n, r)], axis=1
    )


def figure8(over, n=80, a=0.08, r=0.008):
    """Lemniscate x = a sin(phi), y = a sin(phi) cos(phi): strand A (phi ~ 0, indices ~ 0) and
    strand B (phi ~ pi, indices ~ n/2) cross at the origin at right angles. The `over` strand is
    lifted by 0.95 d_CSD at the crossing (the simulator's crossing gap)."""
    phi = 2 * np.pi * np.arange(n) / n
    lift_at = 0.0 if over == "A" else np.pi
    wrapped = np.angle(np.exp(1j * (phi - lift_at)))
    z = r + 1.9 * r * np.exp(-((wrapped / 0.5) ** 2))
    return np.stack([a * np.sin(phi), a * np.sin(phi) * np.cos(phi), z], axis=1)


def strand_of(points, centres):
    """'A' or 'B' for each point: the strand of its nearest centre-line node (figure8 indexing)."""
    n = len(centres)
    k = np.argmin(np.linalg.norm(points[:, None] - centres[None], axis=-1), axis=1)
    return np.where(np.minimum(k, n - k) < n // 4, "A", "B")


def line_of_sight(cam, targets, n_samples):
    """(T, n_samples, 3) points from the camera centre to each target (endpoints excluded)."""
    s = np.linspace(0.0, 1.0, n_samples + 2)[1:-1]
    return cam.origin + s[None, :, None] * (targets[:, None, :] - cam.origin)


def cylinder_sdf(p, ob):
    d_rad = np.hypot(p[:, 0] - ob.center[0], p[:, 1] - ob.center[1]) - ob.radius
    zm, hz = 0.5 * (ob.z_top + ob.z_bottom), 0.5 * (ob.z_top - ob.z_bottom)
    d = np.stack([d_rad, np.abs(p[:, 2] - zm) - hz], axis=1)
    return np.minimum(d.max(axis=1), 0) + np.linalg.norm(np.maximum(d, 0), axis=1)


def box_sdf(p, ob):
    zm, hz = 0.5 * (ob.z_top + ob.z_bottom), 0.5 * (ob.z_top - ob.z_bottom)
    q = np.abs(p - [ob.center[0], ob.center[1], zm]) - [ob.half_size[0], ob.half_size[1], hz]
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


# ------------------------------------------------------------------------ sampling and metrics
def fps_brute(p, n, start=0):
    chosen = [start]
    while len(chosen) < n:
        best, arg = -1.0, None
        for i in range(len(p)):
            d = min(np.linalg.norm(p[i] - p[j]) for j in chosen)
            if d > best:
                best, arg = d, i
        chosen.append(arg)
    return np.array(chosen)


def test_fps_matches_brute_force_and_is_unique():
    p = np.random.default_rng(0).random((40, 3))
    for start in (0, 7):
        idx = farthest_point_sampling(p, 12, start=start)
        assert np.array_equal(idx, fps_brute(p, 12, start))
        assert len(set(idx.tolist())) == 12


def test_fps_on_a_line_and_a_grid_is_spread():
    line = np.stack([np.arange(101.0), np.zeros(101), np.zeros(101)], axis=1)
    assert farthest_point_sampling(line, 5).tolist() == [0, 100, 50, 25, 75]  # ties: lowest index
    g = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3)
    idx = farthest_point_sampling(g, 9)

    def min_pair(q):
        return min(np.linalg.norm(a - b) for a, b in itertools.combinations(q, 2))

    assert min_pair(g[idx]) >= 4.0 > min_pair(g[:9])  # 9 picks on a 10x10 grid: spacing 4.5


def test_fps_with_fewer_points_repeats_deterministically():
    p = np.random.default_rng(1).random((5, 3))
    idx = farthest_point_sampling(p, 12)
    assert sorted(idx[:5].tolist()) == list(range(5))
    assert np.array_equal(idx, np.tile(idx[:5], 3)[:12])
    with pytest.raises(ValueError, match="start"):
        farthest_point_sampling(p, 3, start=5)


def test_voxel_thin_keeps_the_first_point_of_each_voxel():
    p = np.random.default_rng(2).random((300, 3)) * 0.05
    voxel = 0.01
    keep = voxel_thin(p, voxel)
    key = [tuple(k) for k in np.floor((p - p.min(axis=0)) / voxel).astype(int)]
    first = {}
    for i, k in enumerate(key):
        first.setdefault(k, i)
    assert keep.tolist() == sorted(first.values())


def test_chamfer_and_emd_match_brute_force():
    rng = np.random.default_rng(3)
    a, b = rng.random((7, 3)), rng.random((9, 3))
    d = np.array([[np.linalg.norm(x - y) for y in b] for x in a])
    assert chamfer_distance(a, b) == pytest.approx(
        0.5 * (d.min(1).mean() + d.min(0).mean()), abs=1e-12
    )
    a5, b5 = rng.random((5, 3)), rng.random((5, 3))
    brute = min(
        np.mean([np.linalg.norm(a5[i] - b5[j]) for i, j in enumerate(perm)])
        for perm in itertools.permutations(range(5))
    )
    assert earth_movers_distance(a5, b5) == pytest.approx(brute, abs=1e-12)
    assert chamfer_distance(a5, a5) == 0.0 and earth_movers_distance(a5, a5) == 0.0
    for _ in range(5):
        x, y = rng.random((20, 3)), rng.random((20, 3))
        assert earth_movers_distance(x, y) >= chamfer_distance(x, y)  # matched >= nearest
    with pytest.raises(ValueError, match="equal-size"):
        earth_movers_distance(a, b)


# ----------------------------------------------------------------------------------- the tube
def test_resample_and_medial_axis():
    square = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    expect = [
        [0, 0, 0],
        [0.5, 0, 0],
        [1, 0, 0],
        [1, 0.5, 0],
        [1, 1, 0],
        [0.5, 1, 0],
        [0, 1, 0],
        [0, 0.5, 0],
    ]
    assert np.allclose(resample_closed_polyline(square, 8), expect, atol=1e-12)
    nodes = medial_axis(ring(n=7), CAM.n_medial)
    assert nodes.shape == (CAM.n_medial, 3) == (128, 3)
    assert np.allclose(nodes[0], ring(n=7)[0])
    assert np.abs(tube_sdf(nodes, ring(n=7), 1.0) + 1.0).max() < 1e-12  # on the polyline


def test_tube_sdf_matches_dense_sampling():
    rng = np.random.default_rng(4)
    c = rng.random((12, 3)) * 0.1
    q = rng.random((200, 3)) * 0.12 - 0.01
    s = np.linspace(0, 1, 5001)
    dense = (c[:, None] + s[None, :, None] * (np.roll(c, -1, 0) - c)[:, None]).reshape(-1, 3)
    brute = np.array([np.linalg.norm(dense - x, axis=1).min() for x in q]) - 0.01
    assert np.abs(tube_sdf(q, c, 0.01) - brute).max() < 1e-6
    assert (brute < 0).any() and (brute > 0).any()


def test_tube_sdf_of_a_torus():
    big, r, z0 = 0.05, 0.01, 0.02
    n = 400
    phi = 2 * np.pi * np.arange(n) / n
    c = np.stack([big * np.cos(phi), big * np.sin(phi), np.full(n, z0)], axis=1)
    q = np.random.default_rng(5).uniform(-0.08, 0.08, (500, 3)) + [0, 0, z0]
    torus = np.sqrt((np.hypot(q[:, 0], q[:, 1]) - big) ** 2 + (q[:, 2] - z0) ** 2) - r
    sagitta = big * (1 - np.cos(np.pi / n))  # inscribed polygon vs circle
    assert np.abs(tube_sdf(q, c, r) - torus).max() <= sagitta + 1e-12


def test_complete_cloud_is_on_the_outer_surface_with_gradient_normals():
    c, r = figure8("A"), 0.008  # strands interpenetrate by 5 % at the crossing
    p, nrm = complete_cloud(c, r, 3000, np.random.default_rng(6))
    assert p.shape == nrm.shape == (3000, 3)
    assert np.abs(tube_sdf(p, c, r)).max() < 1e-9
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-12)
    h = 1e-7
    grad = np.stack(
        [(tube_sdf(p + h * e, c, r) - tube_sdf(p - h * e, c, r)) / (2 * h) for e in np.eye(3)],
        axis=1,
    )
    assert np.median(np.linalg.norm(grad - nrm, axis=1)) < 1e-6
    assert (np.linalg.norm(grad - nrm, axis=1) < 1e-4).mean() > 0.999  # bar crease points
    again, _ = complete_cloud(c, r, 3000, np.random.default_rng(6))
    assert np.array_equal(p, again)


def test_complete_cloud_is_uniform_by_area():
    # A torus-like ring: the outer half (away from the ring's axis) carries area
    # (pi R + 2 r) / (2 pi R) of the surface; it needs the node-sphere pieces to come out right.
    big, r, n = 0.05, 0.01, 64
    phi = 2 * np.pi * np.arange(n) / n
    c = np.stack([big * np.cos(phi), big * np.sin(phi), np.full(n, r)], axis=1)
    p, _ = complete_cloud(c, r, 20000, np.random.default_rng(7))
    outer = (np.hypot(p[:, 0], p[:, 1]) > big).mean()
    assert outer == pytest.approx((np.pi * big + 2 * r) / (2 * np.pi * big), abs=0.012)


# ----------------------------------------------------------------------------------- camera
def test_camera_geometry():
    cam = DepthCamera(CAM)
    u, v, z = cam.project(np.array([CAM.cam_target]))
    assert (u[0], v[0]) == pytest.approx((CAM.cam_width / 2, CAM.cam_height / 2), abs=1e-9)
    assert z[0] == pytest.approx(np.linalg.norm(np.subtract(CAM.cam_target, CAM.cam_position)))
    pix = np.array([0, 17, CAM.cam_width * 40 + 99, CAM.cam_width * CAM.cam_height - 1])
    u, v, _ = cam.project(cam.origin + 0.3 * cam.rays[pix])
    assert np.allclose(u, pix % CAM.cam_width + 0.5) and np.allclose(v, pix // CAM.cam_width + 0.5)
    top, bottom = cam.rays[CAM.cam_width // 2], cam.rays[-CAM.cam_width // 2]
    span = np.arccos(top @ bottom)
    half = np.tan(np.radians(CAM.cam_fov_y_deg) / 2) * (CAM.cam_height - 1) / CAM.cam_height
    assert span == pytest.approx(2 * np.arctan(half), abs=1e-3)
    # x right, z up: a point right of the target is right in the image, a higher one is higher up
    u0, v0, _ = cam.project(np.array([[0.05, 0, 0], [0, 0, 0.05]]))
    assert u0[0] > CAM.cam_width / 2 and v0[1] < CAM.cam_height / 2


def sphere_trace(cam, c, r, obstacles, steps=400):
    """Ranges t (H*W,) and state (0 not converged, 1 hit, 2 escaped) by sphere tracing the exact
    scene SDF (tube and obstacle SDFs)."""

    def scene_sdf(p):
        d = [tube_sdf(p, c, r)] + [
            (cylinder_sdf if ob.kind == "cylinder" else box_sdf)(p, ob) for ob in obstacles
        ]
        return np.min(d, axis=0)

    t = np.zeros(len(cam.rays))
    state = np.zeros(len(cam.rays), dtype=int)  # 0 active, 1 hit, 2 escaped
    for _ in range(steps):
        act = np.flatnonzero(state == 0)
        if len(act) == 0:
            break
        d = scene_sdf(cam.origin + t[act, None] * cam.rays[act])
        state[act[d < 1e-9]] = 1
        t[act] += np.where(d < 1e-9, 0.0, d)
        state[act[(t[act] > 2.0) & (d >= 1e-9)]] = 2
    return t, state


def test_depth_image_matches_sphere_tracing():
    cam = DepthCamera(Config(cam_width=48, cam_height=48))
    c, r = figure8("A"), 0.008
    obstacles = [
        Obstacle("cylinder", (0.0, -0.06), z_bottom=0.0, z_top=0.08, radius=0.01),
        Obstacle("box", (0.0, 0.09), z_bottom=-0.01, z_top=0.03, half_size=(0.12, 0.01)),
        Obstacle("cylinder", (0.13, -0.05), z_bottom=0.0, z_top=0.05, radius=0.05),
    ]
    t, state = sphere_trace(cam, c, r, obstacles)
    depth = cam.depth_image(c, r, obstacles).ravel()
    hit, esc = state == 1, state == 2
    assert (state == 0).mean() < 0.01  # a few grazing rays may not converge
    assert hit.sum() > 200 and esc.sum() > 200
    assert np.abs(depth[hit] - t[hit] * cam.cos_axis[hit]).max() < 1e-6
    assert np.isinf(depth[esc]).all()
    # and the band's visible pixels are exactly the traced hits whose surface is the band
    _, pix = cam.visible_points(c, r, obstacles)
    p_hit = cam.origin + t[:, None] * cam.rays
    band = hit & (np.abs(tube_sdf(p_hit, c, r)) < 1e-8)
    assert set(pix.tolist()) <= set(np.flatnonzero(band | (state == 0)).tolist())
    assert set(np.flatnonzero(band).tolist()) <= set(pix.tolist())
    assert (hit & ~band).sum() > 100  # obstacle pixels, some of them in front of the band


def test_band_reaching_behind_the_camera_is_rendered_exactly():
    # four nodes: two segments run from 0.1 m behind the camera to 0.2 m ahead of it, passing
    # 1.5 cm above and below it
    cam = DepthCamera(Config(cam_width=32, cam_height=32))
    f, dn, rt = cam.forward, cam.down, cam.right
    rear, front = -0.1 * f, 0.2 * f - 0.02 * rt
    c = cam.origin + np.array(
        [rear + 0.015 * dn, front + 0.015 * dn, front - 0.015 * dn, rear - 0.015 * dn]
    )
    t, state = sphere_trace(cam, c, 0.008, [])
    depth = cam.depth_image(c, 0.008, []).ravel()
    hit = state == 1
    assert hit.sum() > 20 and (state == 0).mean() < 0.01
    assert np.abs(depth[hit] - t[hit] * cam.cos_axis[hit]).max() < 1e-6
    assert np.isinf(depth[state == 2]).all()


def test_observation_lies_on_the_surface_and_is_deterministic():
    cam = DepthCamera(CAM)
    c, r = ring(), 0.005
    p = cam.observe(c, r, [], 256)
    assert p.shape == (256, 3)
    assert np.abs(tube_sdf(p, c, r)).max() < 1e-9
    assert len(np.unique(p, axis=0)) == 256
    assert np.array_equal(p, cam.observe(c, r, [], 256))
    # only the camera-facing half is seen: points face the camera
    h = 1e-7
    outward = np.stack(
        [(tube_sdf(p + h * e, c, r) - tube_sdf(p - h * e, c, r)) / (2 * h) for e in np.eye(3)],
        axis=1,
    )
    assert (np.einsum("ij,ij->i", outward, cam.origin - p) > -1e-6).all()


def test_pole_in_front_hides_part_of_the_band():
    cam = DepthCamera(CAM)
    c, r = ring(), 0.005
    pole = Obstacle("cylinder", (0.0, -0.04), z_bottom=0.0, z_top=0.08, radius=0.01)
    surf, nrm = complete_cloud(c, r, 4000, np.random.default_rng(8))
    seen_free, _ = cam.visible_points(c, r, [])
    seen_pole, _ = cam.visible_points(c, r, [pole])
    # truth by ray marching: the line of sight crosses the pole's core (the pole shrunk by e), so
    # every point within e of the target is hidden too (rays diverge from the camera)
    e = 0.004
    ray = line_of_sight(cam, surf, 2000)
    core = (
        (np.hypot(ray[..., 0] - pole.center[0], ray[..., 1] - pole.center[1]) < pole.radius - e)
        & (ray[..., 2] < pole.z_top - e)
    ).any(axis=1)
    assert core.sum() >= 20
    d_pole, _ = cKDTree(seen_pole).query(surf[core])
    assert d_pole.min() > e
    # without the pole, the same points (those facing the camera) are seen: no holes
    facing = np.einsum("ij,ij->i", nrm, cam.origin - surf) > 0.3 * np.linalg.norm(
        cam.origin - surf, axis=1
    )
    d_free, _ = cKDTree(seen_free).query(surf[core & facing])
    assert (core & facing).sum() >= 10 and d_free.max() < 0.004
    # and the pole only removes pixels
    assert len(seen_pole) < len(seen_free)
    assert cKDTree(seen_free).query(seen_pole)[0].max() < 1e-12


def test_strand_over_strand_hides_the_under_strand():
    cam = DepthCamera(CAM)
    r = 0.008
    c = figure8("A")
    surf, _ = complete_cloud(c, r, 6000, np.random.default_rng(9))
    seen, _ = cam.visible_points(c, r, [])
    under = surf[(strand_of(surf, c) == "B") & (np.hypot(surf[:, 0], surf[:, 1]) < 4 * r)]
    # truth: the line of sight runs through the core (sdf < -e) of the tube above the under
    # strand's top (z > 2 r + e), i.e. through strand A
    e = 0.003
    ray = line_of_sight(cam, under, 1500)
    near = ray[..., 2] < 4 * r
    sdf = np.full(near.shape, np.inf)
    sdf[near] = tube_sdf(ray[near], c, r)
    hidden = ((sdf < -e) & (ray[..., 2] > 2 * r + e)).any(axis=1)
    assert hidden.sum() >= 10
    assert cKDTree(seen).query(under[hidden])[0].min() > e


def test_twist_direction_is_visible_in_the_cloud():
    cam = DepthCamera(CAM)
    r = 0.008
    ca, cb = figure8("A"), figure8("B")
    assert np.array_equal(ca[:, :2], cb[:, :2])  # same top-down silhouette
    pa, pb = cam.observe(ca, r, [], 256), cam.observe(cb, r, [], 256)
    assert chamfer_distance(pa, pb) > 0.001
    assert chamfer_distance(pa, cam.observe(ca, r, [], 256)) == 0.0
    for p, c, top in ((pa, ca, "A"), (pb, cb, "B")):
        near = p[np.hypot(p[:, 0], p[:, 1]) < 2 * r]
        highest = near[np.argmax(near[:, 2])]
        assert strand_of(highest[None], c)[0] == top
        assert highest[2] > 3.5 * r  # the top of the lifted strand (centre 2.9 r)


def test_hidden_band_and_too_few_pixels():
    cam = DepthCamera(CAM)
    c, r = ring(), 0.005
    lid = Obstacle("box", (0.0, 0.04), z_bottom=0.0, z_top=0.05, half_size=(0.1, 0.1))  # band inside a box
    p, m = cam.observe(c, r, [lid], 128, return_visible_count=True)
    assert m == 0 and p.shape == (128, 3) and not p.any()
    seen, _ = cam.visible_points(c, r, [])
    p, m = cam.observe(c, r, [], len(seen) + 50, return_visible_count=True)
    assert m == len(seen) and p.shape == (len(seen) + 50, 3)
    assert np.array_equal(np.unique(p, axis=0), np.unique(seen, axis=0))


def test_depth_noise_needs_an_rng_and_is_seeded():
    cam = DepthCamera(Config(cam_depth_noise=0.001))
    c, r = ring(), 0.005
    with pytest.raises(ValueError, match="rng"):
        cam.observe(c, r, [], 64)
    p1 = cam.observe(c, r, [], 64, rng=np.random.default_rng(0))
    p2 = cam.observe(c, r, [], 64, rng=np.random.default_rng(0))
    assert np.array_equal(p1, p2)
    assert 0.0003 < np.abs(tube_sdf(p1, c, r)).mean() < 0.003


def test_voxel_thinning_in_observe_keeps_the_surface():
    cam = DepthCamera(Config(cam_voxel=0.004))
    c, r = ring(), 0.005
    p = cam.observe(c, r, [], 128)
    assert p.shape == (128, 3) and np.abs(tube_sdf(p, c, r)).max() < 1e-9
    assert len(np.unique(p, axis=0)) == 128
    seen, _ = cam.visible_points(c, r, [])
    kept = len(voxel_thin(seen, 0.004))
    assert 128 < kept < len(seen)  # thinning did thin
    # thinning that would leave fewer than N_p candidates is skipped, not padded by repeats
    p = cam.observe(c, r, [], kept + 10)
    assert len(np.unique(p, axis=0)) == kept + 10


def test_bad_input_raises_value_error_naming_the_problem():
    cam = DepthCamera(CAM)
    c = ring()
    bad = c.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"centres.*shape"):
        cam.observe(c[:, :2], 0.005, [], 64)
    with pytest.raises(ValueError, match=r"centres.*NaN"):
        cam.observe(bad, 0.005, [], 64)
    with pytest.raises(ValueError, match=r"centres.*at least 3"):
        complete_cloud(c[:2], 0.005, 10, np.random.default_rng(0))
    with pytest.raises(ValueError, match="radius"):
        cam.depth_image(c, 0.0, [])
    with pytest.raises(ValueError, match=r"points.*NaN"):
        tube_sdf(bad, c, 0.005)
    with pytest.raises(ValueError, match=r"centres.*NaN"):
        medial_axis(bad, 128)
    with pytest.raises(ValueError, match="kind"):
        Obstacle("sphere", (0.0, 0.0), radius=0.01)
    with pytest.raises(ValueError, match="z_top"):
        Obstacle("box", (0.0, 0.0), z_bottom=0.1, z_top=0.0, half_size=(0.01, 0.01))


# --------------------------------------------------------------------------------------------------
# 3. Band simulator
# --------------------------------------------------------------------------------------------------

def test_band_types_and_bad_sizes():
    assert len(m.BAND_TYPES) == 9
    assert {(b.d_id, b.d_csd) for b in m.BAND_TYPES} == set(itertools.product((0.06, 0.10, 0.14), (0.01, 0.02, 0.03)))
    m.BandType(0.083, 0.017)  # any size inside the test range is constructible
    for bad in ((0.05, 0.01), (0.10, 0.04), (0.20, 0.02)):
        with pytest.raises(ValueError, match="unknown band size"):
            m.BandType(*bad)


def test_particle_spacing_rule():
    for band in m.BAND_TYPES:
        n = m.particle_count(band, CFG)
        assert 2 * band.rest_length / n <= min(2.5 * band.r, band.r + 0.01) + 1e-12


@pytest.mark.parametrize("band", m.BAND_TYPES, ids=str)
def test_rest_shape_is_kept(band):
    sim = m.BandSim(band, cfg=CFG)
    x0 = sim.xy()
    for _ in range(10):
        assert sim.step() is None
    assert np.abs(sim.xy() - x0).max() < 1e-6
    np.testing.assert_allclose(sim.z, band.r)  # resting on the table
    assert sim.band_length() == pytest.approx(2 * sim.n * (band.d_id + band.d_csd) / 2 * math.sin(math.pi / sim.n), rel=1e-6)


def hooked_band():
    """The smallest band around a pole, grasped at its right tip."""
    band = m.BandType(0.06, 0.01)
    pole = m.Obstacle("cylinder", (-0.015, 0.0), radius=0.01, z_top=0.05)
    sim = m.BandSim(band, [pole], CFG)
    xy = sim.xy()
    i = int(np.argmax(xy[:, 0]))
    goto(sim, [xy[i, 0], xy[i, 1], sim.r], close=False)
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    assert sim.held.any()
    return band, pole, sim


def test_stretch_to_twice_rest_length_and_recover():
    band, _, sim = hooked_band()
    for _ in range(400):  # pull away from the pole until the band is twice its rest length
        if sim.band_length() >= 2 * band.rest_length:
            break
        sim.gripper.command(np.array([CFG.v_max, 0, 0]), np.zeros(3), True)
        assert sim.step() is None, sim.truncation
    assert sim.band_length() >= 2 * band.rest_length
    sim.gripper.command(np.zeros(3), np.zeros(3), False)
    stretched = sim.band_length()
    for _ in range(30):
        assert sim.step() is None
    assert sim.band_length() < stretched - 0.5 * (stretched - band.rest_length)


@pytest.mark.parametrize("band", m.BAND_TYPES, ids=str)
def test_ten_thousand_random_physics_steps_stay_finite(band):
    """10,000 physics steps, a new random gripper command (full speed, random grasp) at each."""
    rng = np.random.default_rng(1)
    sim = m.BandSim(band, two_poles(0.13), CFG)
    g = sim.gripper
    for _ in range(10_000):
        v = rng.uniform(-1, 1, 3) * CFG.v_max
        v += (np.array([0, 0, 0.05]) - g.position) * 2  # stay near the band
        g.command(v, rng.uniform(-1, 1, 3) * CFG.w_max, rng.random() < 0.5)
        sim.physics_step()
        if sim.truncation:
            assert sim.truncation.split(":")[0] in ("overstretch", "topology")
            break
    assert np.isfinite(sim.xy()).all() and np.isfinite(sim.z).all()
    assert np.isfinite(g.proprio()).all()


def test_pole_blocks_at_table_height_and_lifted_particle_passes():
    _, pole, sim = hooked_band()
    goto(sim, [0.12, 0.0, sim.r], steps=40)  # pulled at table height: the pole holds the band
    assert pole.footprint_distance(sim.xy()).min() > -0.2 * sim.r  # no particle inside the pole
    assert sim.xy()[:, 0].min() < -0.015 - 0.01  # the far strand is still behind the pole
    _, pole, sim = hooked_band()
    goto(sim, [0.03, 0.0, 0.09])  # the grasped particles lifted above the pole ...
    held = np.flatnonzero(sim.held)
    goto(sim, [-0.06, 0.0, 0.09])  # ... pass over it
    assert sim.xy()[held, 0].max() < -0.04 and (sim.z[held] - sim.r > pole.z_top).all()
    assert sim.twist() == 0 and sim.truncation is None


def test_strand_cannot_pass_through_strand_at_table_height():
    sim = looped_sim(0, half_gap=0.05)
    xy = sim.xy()
    top = int(np.argmax(xy[:, 1] - np.abs(xy[:, 0])))  # middle of the upper strand
    goto(sim, [xy[top, 0], xy[top, 1] + 0.02, 0.001], close=False)
    goto(sim, [xy[top, 0], -0.04, 0.001], close=False)  # push the upper strand onto the lower
    assert sim.twist() == 0 and sim.truncation is None
    assert not sim.crossings  # the strands collided; no crossing formed
    assert len(m.segment_intersections(sim.xy())[0]) == 0


@pytest.mark.parametrize("k", [-2, -1, 0, 1, 2])
def test_looped_start_has_the_requested_twist(k):
    assert looped_sim(k).twist() == k


def test_twist_conserved_under_random_planar_pushes():
    rng = np.random.default_rng(3)
    for k in (1, -2):
        sim = looped_sim(k)
        for _ in range(60):
            target = np.r_[rng.uniform(-0.1, 0.1, 2), 0.001]  # tips on the table: pushes
            sim.gripper.command(10 * (target - sim.gripper.position), np.zeros(3), False)
            assert sim.step() is None, sim.truncation
            assert sim.twist() == k


@pytest.mark.parametrize("k", [-1, 0, 1])
def test_lobe_lifted_off_pole_and_put_back_keeps_twist(k):
    sim = looped_sim(k)
    grasp_right_tip_and_lift(sim)
    assert sim.twist() == k
    put_back_and_release(sim)
    assert sim.twist() == k and sim.events == 0


def test_strand_laid_over_another_crosses_by_height():
    sim = looped_sim(0, half_gap=0.05)
    xy = sim.xy()
    top = int(np.argmax(xy[:, 1] - np.abs(xy[:, 0])))
    goto(sim, [xy[top, 0], xy[top, 1], sim.r], close=False)
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    goto(sim, [xy[top, 0], xy[top, 1], 0.05])
    goto(sim, [xy[top, 0], -0.05, 0.05])  # carried over the lower strand
    goto(sim, [xy[top, 0], -0.05, sim.r])
    crossings = sim.crossing_list()
    assert len(crossings) == 2 and sim.twist() == 0  # an R-II pair: signs +1 and -1
    held = np.flatnonzero(sim.held)
    for sa, sb, over, _ in crossings:  # the carried strand (the held one's) is on top
        lifted = sa if m.cyclic_distance(held, sa, sim.n).min() < m.cyclic_distance(held, sb, sim.n).min() else sb
        assert over == lifted
    for (a, b), over in sim.crossings.items():
        under = b if over == a else a
        assert sim.z[over] > sim.z[under]


@pytest.mark.parametrize("direction", [1, -1])
def test_yaw_of_lifted_lobe_changes_twist_by_one_half_twist(direction):
    sim = looped_sim(0)
    grasp_right_tip_and_lift(sim)
    yaw(sim, direction * math.pi)
    assert sim.twist() == direction and sim.events == 1
    yaw(sim, -direction * math.pi)  # the other direction undoes it
    assert sim.twist() == 0 and sim.events == 2
    put_back_and_release(sim)
    assert sim.twist() == 0


@pytest.mark.parametrize("k", [-2, -1, 1, 2])
def test_yaw_the_right_way_removes_half_twists_around_the_pole(k):
    """Lift the lobe's tip just clear of the pole and turn it: the lobe stays around its pole."""
    sim = looped_sim(k)
    xy = sim.xy()
    i = int(np.argmax(xy[:, 0]))
    goto(sim, [xy[i, 0], xy[i, 1], sim.r], close=False)
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    goto(sim, [xy[i, 0], xy[i, 1], 0.03 + sim.r + 0.007])
    for expected in range(abs(k) - 1, -1, -1):
        yaw(sim, -np.sign(k) * math.pi)
        assert sim.twist() == np.sign(k) * expected
    goto(sim, [xy[i, 0], xy[i, 1], sim.r])  # lowered beside the pole, then let go
    sim.gripper.command(np.zeros(3), np.zeros(3), False)
    for _ in range(10):
        assert sim.step() is None
    assert sim.twist() == 0 and sim.events == abs(k)
    for pole in sim.obstacles:  # looped around both poles
        assert abs(m.winding_number(sim.xy(), pole.center)) == 1


def test_winding_number():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    assert m.winding_number(square, (0.5, 0.5)) == 1
    assert m.winding_number(square[::-1], (0.5, 0.5)) == -1
    assert m.winding_number(square, (1.5, 0.5)) == 0


def test_yaw_without_lift_does_nothing():
    sim = looped_sim(1)
    xy = sim.xy()
    i = int(np.argmax(xy[:, 0]))
    goto(sim, [xy[i, 0], xy[i, 1], sim.r], close=False)
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    for _ in range(2):
        for _ in range(20):
            sim.gripper.command(np.zeros(3), np.array([0, 0, CFG.w_max]), True)
            assert sim.step() is None
    assert sim.twist() == 1 and sim.events == 0  # the lobe is still around its pole


# --------------------------------------------------------------------------------------------------
# 4. Velocity interface
# --------------------------------------------------------------------------------------------------

def test_constant_twist_integrates_to_expected_pose():
    sim = m.BandSim(m.BAND_TYPES[0], cfg=CFG)
    g = sim.gripper
    g.position[:] = [0.0, 0.0, 0.1]
    v, w = np.array([0.02, -0.01, 0.005]), np.array([0.1, -0.2, 0.3])
    g.command(v, w, False)
    for _ in range(10):
        sim.step()
    np.testing.assert_allclose(g.position, [0.02, -0.01, 0.105], atol=1e-9)
    expected = m.Rotation.from_rotvec(w * 1.0)  # constant world-frame angular velocity, 1 s
    assert (g.rotation * expected.inv()).magnitude() < 1e-9
    p = g.proprio()
    assert p.shape == (m.PROPRIO_DIM,)
    np.testing.assert_allclose(p[7:10], v, atol=1e-7)
    np.testing.assert_allclose(p[10:13], w, atol=1e-7)


def test_speed_and_workspace_clamps():
    sim = m.BandSim(m.BAND_TYPES[0], cfg=CFG)
    g = sim.gripper
    g.command(np.array([10.0, 0, 0]), np.array([0, 0, 50.0]), False)
    assert np.linalg.norm(g.v) == pytest.approx(CFG.v_max)
    assert np.linalg.norm(g.w) == pytest.approx(CFG.w_max)
    for _ in range(100):
        sim.step()
    assert g.position[0] == pytest.approx(CFG.workspace_hi[0])
    g.command(np.array([0, 0, -1.0]), np.zeros(3), False)
    for _ in range(30):
        sim.step()
    assert g.position[2] == pytest.approx(CFG.workspace_lo[2])


def test_gripper_is_kept_out_of_obstacles():
    pole = m.Obstacle("cylinder", (0.1, 0.0), radius=0.02, z_top=0.05)
    sim = m.BandSim(m.BAND_TYPES[0], [pole], CFG)
    sim.gripper.position[:] = [0.0, 0.0, 0.01]
    sim.gripper.command(np.array([CFG.v_max, 0, 0]), np.zeros(3), False)
    for _ in range(20):
        sim.step()
        assert pole.footprint_distance(sim.gripper.position[None, :2])[0] >= CFG.gripper_radius - 1e-9


class FakeRobot:
    def __init__(self):
        self.t, self.sent = 0.0, []
        self.x = np.array([0.0, 0.0, 0.1])

    def clock(self):
        return self.t

    def sleep(self, s):
        self.t += s

    def send(self, v, w, close):
        self.sent.append((self.t, np.array(v), np.array(w), close))

    def state(self):
        return self.x, np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros(3), 0.0


def test_real_adapter_clamps_rate_and_watchdog():
    robot = FakeRobot()
    adapter = m.RealRobotAdapter(robot.send, robot.state, CFG, clock=robot.clock, sleep=robot.sleep)
    adapter.command([1.0, 0, 0], [0, 0, 9.0], True)
    assert np.linalg.norm(robot.sent[-1][1]) == pytest.approx(CFG.v_max)
    assert np.linalg.norm(robot.sent[-1][2]) == pytest.approx(CFG.w_max)
    adapter.tick()
    assert robot.t == pytest.approx(1 / CFG.control_hz)  # slept the rest of the period
    assert adapter.watchdog_fired == 0
    robot.t += 1.0  # the policy went quiet
    adapter.tick()
    assert adapter.watchdog_fired == 1
    assert np.all(robot.sent[-1][1] == 0) and np.all(robot.sent[-1][2] == 0)
    assert robot.sent[-1][3] is True  # the jaws keep their state
    robot.x = np.array(CFG.workspace_hi)  # at the workspace edge, outward motion is cut
    adapter.command([0.05, 0, -0.05], [0, 0, 0], True)
    np.testing.assert_allclose(robot.sent[-1][1], [0, 0, -0.05])
    assert adapter.proprio().shape == (m.PROPRIO_DIM,)


def test_bad_commands_raise_clear_errors():
    sim = m.BandSim(m.BAND_TYPES[0], cfg=CFG)
    with pytest.raises(ValueError, match="NaN"):
        sim.gripper.command([np.nan, 0, 0], [0, 0, 0], False)
    with pytest.raises(ValueError, match="twist is v"):
        sim.gripper.command([0, 0], [0, 0, 0], False)
    with pytest.raises(ValueError, match="centres must be"):
        m.BandSim(m.BAND_TYPES[0], cfg=CFG, centres=np.full((36, 2), np.nan))


# --------------------------------------------------------------------------------------------------
# 3 + 5. Observations of simulated bands
# --------------------------------------------------------------------------------------------------

def test_plus_and_minus_half_twist_same_silhouette_different_clouds():
    plus, minus = looped_sim(1), looped_sim(-1)
    assert plus.twist() == 1 and minus.twist() == -1
    np.testing.assert_allclose(plus.xy(), minus.xy(), atol=1e-12)  # same x-y silhouette
    assert not np.allclose(plus.z, minus.z)  # ... but the other strand is on top
    cam = DepthCamera(CFG)
    p_plus = cam.observe(plus.centres(), plus.r, plus.obstacles, CFG.n_points)
    p_minus = cam.observe(minus.centres(), minus.r, minus.obstacles, CFG.n_points)
    (sa, sb, over_plus, _), = plus.crossing_list()
    (_, _, over_minus, _), = minus.crossing_list()
    assert over_plus != over_minus and {sa, sb} == {over_plus, over_minus}
    at = plus.xy()[sa]  # the crossing

    def near(p):
        return p[np.linalg.norm(p[:, :2] - at, axis=1) < 0.02]

    assert chamfer_distance(near(p_plus), near(p_minus)) > 2e-3  # the clouds differ there


def test_partial_cloud_of_simulated_band_lies_on_its_surface_and_misses_occluded_parts():
    sim = looped_sim(1)
    c = sim.centres()
    cam = DepthCamera(CFG)
    partial = cam.observe(c, sim.r, sim.obstacles, CFG.n_points)
    assert np.abs(tube_sdf(partial, c, sim.r)).max() < 1e-6
    complete, _ = complete_cloud(c, sim.r, CFG.n_complete, np.random.default_rng(0))
    seen, _ = cam.visible_points(c, sim.r, sim.obstacles)
    d, _ = cKDTree(seen).query(complete)
    assert (d > 3e-3).mean() > 0.2  # undersides, the pole-hidden side and the crossing's under strand
    assert medial_axis(c, CFG.n_medial).shape == (CFG.n_medial, 3)


# --------------------------------------------------------------------------------------------------
# 6-7. Tasks and scripted experts
# --------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("task", m.TASKS)
def test_env_checker_and_seeded_resets(task):
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(f"inr_dom/{task.capitalize()}-v0")
    check_env(env.unwrapped, skip_render_check=True)
    a, _ = env.reset(seed=7)
    b, _ = env.reset(seed=7)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    c, _ = env.reset(seed=8)
    assert not np.array_equal(a["points"], c["points"])
    action = env.action_space.sample()
    env.reset(seed=7)
    step1 = env.step(action)
    env.reset(seed=7)
    step2 = env.step(action)
    np.testing.assert_array_equal(step1[0]["points"], step2[0]["points"])
    assert step1[1] == step2[1]


def test_reward_is_eq5_by_hand():
    env = m.make_env("sealing")
    obs, info = env.reset(seed=0)
    obs, reward, *_, info = env.step(np.zeros(4, dtype=np.float32))
    a, b = obs["points"].astype(np.float64), env.p_des.astype(np.float64)
    d_ab = np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min(1).mean()
    d_ba = np.sqrt(((b[:, None] - a[None]) ** 2).sum(-1)).min(1).mean()
    cd = (d_ab + d_ba) / 2
    assert info["cd"] == pytest.approx(cd, rel=1e-6)
    expected = 100.0 * (cd <= CFG.delta_sealing) - CFG.reward_alpha * cd
    assert reward == pytest.approx(expected, rel=1e-6)
    assert m.reward_eq5(0.003, 0.004, 100.0) == pytest.approx(100 - 0.3)
    assert m.reward_eq5(0.005, 0.004, 100.0) == pytest.approx(-0.5)


def test_bad_actions_and_tasks():
    env = m.make_env("disentanglement")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0, 0, np.nan, 0, 0]))
    with pytest.raises(ValueError, match="valid tasks"):
        m.make_env("folding")


def test_cli_unknown_task_lists_valid_ones(capsys):
    with pytest.raises(SystemExit) as exit_info:
        m.main(["--task", "folding", "--expert", "1"])
    assert exit_info.value.code != 0
    assert "disentanglement" in capsys.readouterr().err


def test_render_draws_the_scene():
    env = m.make_env("disentanglement", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (240, 240, 3) and img.dtype == np.uint8
    assert (img[..., 2] > img[..., 0] + 60).sum() > 100  # blue band pixels
    grey = (img[..., 0] == img[..., 1]) & (img[..., 1] == img[..., 2]) & (img[..., 0] < 200)
    assert grey.sum() > 20  # the poles


@pytest.mark.parametrize("k", [-2, -1, 1, 2])
def test_disentanglement_expert_untwists_each_start(k):
    env = m.make_env("disentanglement")
    obs, info = env.reset(seed=k + 10, options={"half_twists": k})
    assert info["twist"] == k
    policy = m.expert_policy(env)
    twists = [k]
    for _ in range(CFG.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        twists.append(info["twist"])
        if terminated or truncated:
            break
    assert terminated and info["success"] and info["twist"] == 0 and info["around_poles"]
    steps = np.diff(twists)
    assert set(steps) <= {0, -int(np.sign(k))}  # each change is one half twist toward 0


def test_random_policy_rarely_untangles():
    results, _ = m.run_episodes("disentanglement", m.random_policy, 2, CFG, seed=0)
    assert not any(r["success"] for r in results)
