"""Tests of the INR-DOM reference: each asserts a real property against independent truth.

Habits (wiring bugs survive tests that feed one constant input):
- wherever a function takes a network, encoder, buffer or generator, a test passes distinguishable ones
  (perturbed weights, different contents) and checks the right one was used;
- every term of a success predicate has a state that differs from a success state only in that term;
- a rule that composes (rotations, EMA, mixing) is tested where the order matters.
"""

import copy
import dataclasses
import functools
import itertools
import json
import math
import os
import re
import signal
import time
from dataclasses import replace
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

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
)

m.configure_runtime(m.Config(threads=1))  # before any torch math: MKL reads its mode at its first call
CFG = m.Config(workers=1)  # serial unless a test asks for workers


# --------------------------------------------------------------------------------------------------
# Reference operators the tests compare the file's fast paths against.
# --------------------------------------------------------------------------------------------------

def project(cam, points):
    """Continuous pixel coordinates (u, v) and z-depth of points (N, 3) in camera `cam`."""
    q = points - cam.origin
    z = q @ cam.forward
    return cam.cx + cam.focal * (q @ cam.right) / z, cam.cy + cam.focal * (q @ cam.down) / z, z


def depth_image(cam, centres, r, obstacles=()):
    """Depth image (H, W) of `cam`: z-depth of the nearest surface (band or obstacle), inf for background."""
    ranges = cam._obstacle_ranges(np.arange(cam.width * cam.height), list(obstacles))
    pix, t = cam._band_hits(m._as_points("centres", centres, min_rows=3), m._as_radius(r))
    ranges[pix] = np.minimum(ranges[pix], t)
    return (ranges * cam.cos_axis).reshape(cam.height, cam.width)  # range -> z-depth


def gradient(y, x):
    """grad_x y for y (B, Q, 1) computed pointwise from x (B, Q, 3): (B, Q, 3), graph kept."""
    if y.shape[:-1] != x.shape[:-1] or y.shape[-1] != 1:
        raise ValueError(f"y must have shape {tuple(x.shape[:-1]) + (1,)}, got {tuple(y.shape)}")
    return torch.autograd.grad(y, x, torch.ones_like(y), create_graph=True)[0]


def laplacian(y, x):
    """Delta_x y = div grad y by nested autograd (SIREN's convention): (B, Q, 1)."""
    g = gradient(y, x)  # (B, Q, 3)
    lap = torch.zeros_like(y)
    if not g.requires_grad:  # y affine in x: the gradient is constant
        return lap
    for i in range(x.shape[-1]):
        d2 = torch.autograd.grad(g[..., i], x, torch.ones_like(g[..., i]), create_graph=True, allow_unused=True)[0]
        if d2 is not None:
            lap = lap + d2[..., i:i + 1]  # d^2 y / dx_i^2
    return lap


def loss_sdf(f_surface, grad_surface, normals, f_off, grad_off, cfg):
    """L_SDF, Eq. (3): the sum of the file's sdf_loss_terms."""
    return sum(m.sdf_loss_terms(f_surface, grad_surface, normals, f_off, grad_off, cfg).values())


def dtw(a, b):
    """(sqrt of the minimal accumulated cost, path) of sequences a (T_a, D), b (T_b, D), tslearn's convention."""
    acc = m.dtw_accumulated_cost(a, b)
    return math.sqrt(max(float(acc[-1, -1]), 0.0)), m.dtw_path(acc)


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
# 2. Geometry utilities and 5. depth camera, against sphere tracing and brute force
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
    u, v, z = project(cam, np.array([CAM.cam_target]))
    assert (u[0], v[0]) == pytest.approx((CAM.cam_width / 2, CAM.cam_height / 2), abs=1e-9)
    assert z[0] == pytest.approx(np.linalg.norm(np.subtract(CAM.cam_target, CAM.cam_position)))
    pix = np.array([0, 17, CAM.cam_width * 40 + 99, CAM.cam_width * CAM.cam_height - 1])
    u, v, _ = project(cam, cam.origin + 0.3 * cam.rays[pix])
    assert np.allclose(u, pix % CAM.cam_width + 0.5) and np.allclose(v, pix // CAM.cam_width + 0.5)
    top, bottom = cam.rays[CAM.cam_width // 2], cam.rays[-CAM.cam_width // 2]
    span = np.arccos(top @ bottom)
    half = np.tan(np.radians(CAM.cam_fov_y_deg) / 2) * (CAM.cam_height - 1) / CAM.cam_height
    assert span == pytest.approx(2 * np.arctan(half), abs=1e-3)
    # x right, z up: a point right of the target is right in the image, a higher one is higher up
    u0, v0, _ = project(cam, np.array([[0.05, 0, 0], [0, 0, 0.05]]))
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
    depth = depth_image(cam, c, r, obstacles).ravel()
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
    depth = depth_image(cam, c, 0.008, []).ravel()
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
    p, visible = cam.observe(c, r, [lid], 128, return_visible_count=True)
    assert visible == 0 and p.shape == (128, 3) and not p.any()
    seen, _ = cam.visible_points(c, r, [])
    p, visible = cam.observe(c, r, [], len(seen) + 50, return_visible_count=True)
    assert visible == len(seen) and p.shape == (len(seen) + 50, 3)
    assert np.array_equal(np.unique(p, axis=0), np.unique(seen, axis=0))


# --------------------------------------------------------------------------------------------------
# 3. Band simulator
# --------------------------------------------------------------------------------------------------

def test_a_simulation_does_not_depend_on_what_else_the_process_simulates():
    """Two expert episodes stepped alternately in one process leave each band where it would be alone."""
    def run(tasks_and_seeds, steps=40):
        envs = [m.make_env(task, CFG) for task, _ in tasks_and_seeds]
        obs = [env.reset(seed=seed)[0] for env, (_, seed) in zip(envs, tasks_and_seeds)]
        experts = [m.expert_policy(env) for env in envs]
        xy = [[] for _ in envs]
        for _ in range(steps):
            for k, env in enumerate(envs):
                obs[k] = env.step(experts[k](obs[k]))[0]
                xy[k].append(env.unwrapped.sim.xy().copy())
        return xy
    both = run([("disentanglement", 3), ("sealing", 4)])
    assert np.array_equal(both[0], run([("disentanglement", 3)])[0])
    assert np.array_equal(both[1], run([("sealing", 4)])[0])


def test_band_types():
    assert len(m.BAND_TYPES) == 9
    assert {(b.d_id, b.d_csd) for b in m.BAND_TYPES} == set(itertools.product((0.06, 0.10, 0.14), (0.01, 0.02, 0.03)))
    m.BandType(0.083, 0.017)  # any size inside the test range is constructible (outside: BAD_INPUT)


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
def test_random_physics_steps_stay_finite(band):
    """1,000 physics steps, a new random gripper command (full speed, random grasp) at each."""
    rng = np.random.default_rng(1)
    sim = m.BandSim(band, two_poles(0.13), CFG)
    g = sim.gripper
    for _ in range(1_000):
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


def test_jaws_pressed_below_a_top_pull_the_held_particle_off_its_edge():
    """A thick band's particle on a box's square edge (HIGH, its centre past the edge), grasped beside
    the box and pressed down: it goes down with the jaws, LOW, and the box pushes it outward. Kept on
    the top by "held, never below its support", it stayed a top's height above the closed jaws."""
    band = m.BandType(0.10, 0.03)
    r, xy = band.r, m.circle_centres(band, m.particle_count(band, CFG))
    box = m.Obstacle("box", (xy[0, 0] + 0.8 * r + 0.02, 0.0), half_size=(0.02, 0.004), z_top=0.015)
    on_edge = box.footprint_distance(xy) < r
    assert np.flatnonzero(on_edge).tolist() == [0]  # only particle 0 overlaps the box, centre outside
    sim = m.BandSim(band, [box], CFG, centres=np.column_stack([xy, np.where(on_edge, box.z_top + r, r)]))
    assert sim.high[0, 0] and sim.z[0] == pytest.approx(box.z_top + r)
    tip = np.array([xy[0, 0] - 0.0075, 0.0, box.z_top + r])  # the closed jaws' reach clears the box
    sim.gripper.position[:] = tip
    sim.gripper.body.position = tuple(tip[:2])
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    assert np.flatnonzero(sim.held).tolist() == [0]
    goto(sim, [tip[0], 0.0, r], steps=5)
    for _ in range(10):
        assert sim.step() is None, sim.truncation
    assert sim.gripper.position[2] == pytest.approx(r)  # the jaws went down beside the box ...
    assert not sim.high[0, 0] and sim.z[0] == pytest.approx(r)  # ... and so did the particle they hold
    assert box.footprint_distance(sim.xy()[:1])[0] > 0.9 * r  # pushed outward, not through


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


def test_a_table_strand_next_to_a_crossing_is_not_put_over_a_held_one():
    """Rule 2 refuted by the heights. Beside the start's crossing, a particle of the over strand
    lying on the table meets a held particle of the under strand lifted 15 mm above it. Inheriting
    the neighbouring entry would record the table particle over the held one, and the heights would
    lift it onto it at once (5 -> 25 mm in one physics step): it must collide instead."""
    sim = looped_sim(1)
    over = max(sim.crossings.values())  # the last particle of the over strand in the entries
    under = min(b if o == a else a for (a, b), o in sim.crossings.items())  # the under strand's first
    q, p = under - 2, over + 2  # each two along its strand from the crossing: rule 2's neighbourhood
    xy, g = sim.xy(), sim.gripper
    g.position[:] = [*xy[q], sim.r]
    g.body.position = tuple(xy[q])
    g.grasp()
    g.position[2] = 0.02
    sim.physics_step()
    assert sim.held[q] and sim.z[q] == pytest.approx(0.02) and sim.z[p] == pytest.approx(sim.r)
    xy = sim.xy()
    away = (xy[p] - xy[q]) / np.linalg.norm(xy[p] - xy[q])
    sim.bodies[p].position = tuple(xy[q] + 1.9 * sim.r * away)  # the table particle against the held one
    sim.physics_step()
    assert sim.crossings.get((min(p, q), max(p, q))) != p
    assert sim.z[p] == pytest.approx(sim.r)  # still on the table
    assert sim.twist() == 1 and sim.truncation is None


def test_a_pair_three_apart_never_gets_a_crossing_entry():
    """Rule 4: a loop of three segments cannot hold a crossing (its inner pairs are chain neighbours,
    which never collide), so it would untwist by itself and T would change by one. A particle on a
    pole's top and the one three along the band, on the table beside the pole, meet with rule 1's
    height gap: they collide, no crossing entry."""
    band = m.BandType(0.06, 0.03)
    xy = m.circle_centres(band, m.particle_count(band, CFG))
    away = (xy[0] - xy[3]) / np.linalg.norm(xy[0] - xy[3])
    pole = m.Obstacle("cylinder", tuple(xy[0] + 0.005 * away), radius=0.01, z_top=0.03)
    on_top = pole.footprint_distance(xy) < band.r
    sim = m.BandSim(band, [pole], CFG, centres=np.column_stack([xy, np.where(on_top, 0.03 + band.r, band.r)]))
    assert on_top[0] and not on_top[3] and sim.z[0] - sim.z[3] >= CFG.crossing_gap * band.d_csd
    sim.bodies[3].position = tuple(xy[0] - 1.9 * band.r * away)  # in contact, on the table beside the pole
    sim.physics_step()
    assert sim.crossings == {} and sim.twist() == 0 and sim.truncation is None


def test_a_crossing_between_stretched_particles_keeps_its_entry_past_separate():
    """Rule 5. A curl of four particles: its stretched strands 0-1 and 4-5 cross between their
    particles, ordered only by the entry (0, 5) (the pairs beside it are < MIN_LOOP apart and never
    cross). Pulled a little apart, 0 and 5 separate while their strands still cross: dropping the
    entry would leave an intersection with no entry (a topology leak); it must linger, and go once
    the curl opens."""
    band = m.BandType(0.06, 0.01)
    n = m.particle_count(band, CFG)
    loop = np.array([[0, 0], [1.9, 2.3], [1.5, 3.5], [0.3, 3.4], [-0.2, 2.2], [1.8, 0]])  # [r]
    rho, c = 6.3, np.array([0.9, -np.sqrt(6.3 ** 2 - 0.9 ** 2)])  # the rest: a circle through 5 and 0
    a0, a5 = np.arctan2(-c[1], -c[0]), np.arctan2(-c[1], 1.8 - c[0])
    u = a5 - np.linspace(0, 2 * np.pi - (a0 - a5), n - 4)[1:-1]
    xy = np.vstack([loop, c + rho * np.column_stack([np.cos(u), np.sin(u)])]) * band.r
    z = np.full(n, band.r)
    z[5] = 3 * band.r  # 5 over 0
    sim = m.BandSim(band, [], CFG, centres=np.column_stack([xy, z]))
    assert sim.crossings == {(0, 5): 5} and sim.twist() == sim.twist_count != 0
    sim.physics_step()  # 0 and 5 in contact
    for i, dx in ((0, -0.15), (5, 0.15)):  # 2.1 r apart, at rest: `separate` in the next step
        sim.bodies[i].position = tuple(xy[i] + np.array([dx, -0.05]) * band.r)
    for b in sim.bodies:
        b.velocity = (0.0, 0.0)
    assert sim.step(substeps=1) is None
    assert np.linalg.norm(sim.xy()[0] - sim.xy()[5]) > 2 * band.r and len(sim.crossing_list()) == 1
    assert sim.crossings == {(0, 5): 5} and sim.twist() == sim.twist_count
    sim.bodies[4].position = tuple(np.array([2.9, 2.4]) * band.r)  # the curl opened: nothing crosses
    for b in sim.bodies:
        b.velocity = (0.0, 0.0)
    sim.physics_step()
    assert sim.crossing_list() == [] and sim.crossings == {}  # no intersection rests on it: dropped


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


def turn_lifting(sim, angle):
    """Turn the jaws by `angle`; while the turn waits for the lobe to leave the table, lift 1 cm
    at a time. Returns the waiting reasons seen."""
    yaw(sim, angle)
    waits = []
    while sim.gripper.pending_passages:
        waits.append(sim.gripper.yaw_status)
        goto(sim, sim.gripper.position + [0.0, 0.0, 0.01])
    return waits


@pytest.mark.parametrize("k", [-2, -1, 1, 2])
def test_yaw_the_right_way_removes_half_twists_around_the_pole(k):
    """Lift the lobe's tip clear of the pole and turn it: the turn waits, and says why, while part
    of the lobe still rests on the table, and runs once the lobe is lifted; carried out beyond the
    pole and lowered, the lobe goes back around it."""
    sim = looped_sim(k)
    xy = sim.xy()
    i = int(np.argmax(xy[:, 0]))
    goto(sim, [xy[i, 0], xy[i, 1], sim.r], close=False)
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    goto(sim, [xy[i, 0], xy[i, 1], 0.03 + sim.r + 0.007])
    waits = []
    for expected in range(abs(k) - 1, -1, -1):
        waits += turn_lifting(sim, -np.sign(k) * math.pi)
        assert sim.twist() == np.sign(k) * expected
    assert waits and all(w.startswith("waiting: ") and "lift it higher" in w for w in waits)
    x = sim.obstacles[1].center[0] + 0.01 + 3 * sim.band.d_csd + 0.02  # out beyond the pole
    goto(sim, [x, 0.0, sim.gripper.position[2]])
    goto(sim, [x, 0.0, sim.r])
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


def test_rotation_increments_compose_in_the_world_frame():
    """w is a world-frame angular velocity, so each increment multiplies from the left: a turn about
    x, then one about z, ends at Rz Rx (a body-frame increment would end at Rx Rz; about one constant
    axis the two agree)."""
    sim = m.BandSim(m.BAND_TYPES[0], cfg=CFG)
    g = sim.gripper
    for w in ([1.5, 0.0, 0.0], [0.0, 0.0, 1.5]):
        g.command(np.zeros(3), np.array(w), False)
        for _ in range(5):  # 0.5 s: 0.75 rad each
            sim.step()
    rx, rz = m.Rotation.from_rotvec([0.75, 0.0, 0.0]), m.Rotation.from_rotvec([0.0, 0.0, 0.75])
    assert ((rz * rx) * g.rotation.inv()).magnitude() < 1e-9
    assert ((rx * rz) * g.rotation.inv()).magnitude() > 0.1  # the orders are told apart here
    tool_z = g.rotation.apply([0.0, 0.0, 1.0])  # by hand: Rx tips z to (0, -sin, cos), Rz turns that
    s, c = math.sin(0.75), math.cos(0.75)
    np.testing.assert_allclose(tool_z, [s * s, -c * s, c], atol=1e-9)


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


def tip_path(sim, v, close, physics_steps):
    """The tip after each physics step (physics_steps, 3) under the constant command v, jaws `close`."""
    sim.gripper.command(np.asarray(v, dtype=float), np.zeros(3), close)
    path = []
    for _ in range(physics_steps):
        sim.physics_step()
        path.append(sim.gripper.position.copy())
    return np.array(path)


def assert_never_faster_than_v_max(start, path):
    jumps = np.linalg.norm(np.diff(np.vstack([start, path]), axis=0), axis=1)
    assert jumps.max() <= CFG.v_max * CFG.dt + 1e-12


def test_gripper_is_kept_out_of_obstacles():
    pole = m.Obstacle("cylinder", (0.1, 0.0), radius=0.02, z_top=0.05)
    sim = m.BandSim(m.BAND_TYPES[0], [pole], CFG)
    sim.gripper.position[:] = [0.0, 0.0, 0.01]
    sim.gripper.command(np.array([CFG.v_max, 0, 0]), np.zeros(3), False)
    for _ in range(20):
        sim.step()
        assert pole.footprint_distance(sim.gripper.position[None, :2])[0] >= CFG.gripper_radius - 1e-9


def test_jaws_lowered_onto_an_obstacle_top_stop_on_it_without_a_jump():
    """Closed jaws over a pole's edge, lowered at full speed, stop with their reach r on the top and
    never move sideways: pushing them out of the footprint moved the tip up to 82 mm in 5 ms."""
    pole = m.Obstacle("cylinder", (0.0, 0.0), radius=0.02, z_top=0.03)
    sim = m.BandSim(m.BAND_TYPES[0], [pole], CFG)
    start = np.array([0.015, 0.0, 0.05])  # over the top, 5 mm inside its edge
    sim.gripper.position[:] = start
    path = tip_path(sim, [0.0, 0.0, -CFG.v_max], True, 60)
    assert_never_faster_than_v_max(start, path)
    np.testing.assert_allclose(path[-1], [0.015, 0.0, pole.z_top + sim.r], atol=1e-12)


def test_jaws_driven_into_an_obstacle_side_stop_there_and_climb_over_it():
    """Open jaws driven diagonally into a box's side below its top: x-y stops within a step of the
    jaws' clearance while z goes on, and once above the top the tip crosses over it; never faster than v_max."""
    box = m.Obstacle("box", (0.1, 0.0), half_size=(0.02, 0.02), z_top=0.02)
    sim = m.BandSim(m.BAND_TYPES[0], [box], CFG)
    start = np.array([0.07, 0.0, 0.0])
    sim.gripper.position[:] = start
    v = CFG.v_max * np.array([1.0, 0.0, 1.0]) / math.sqrt(2)
    path = tip_path(sim, v, False, 60)
    assert_never_faster_than_v_max(start, path)
    gap = box.footprint_distance(path[:, :2])
    below = path[:, 2] < box.z_top
    assert (gap[below] >= CFG.gripper_radius - 1e-12).all()  # never inside while below the top
    assert (gap[below] < CFG.gripper_radius + CFG.v_max * CFG.dt).sum() > 10  # it stopped at the side
    assert gap[-1] < 0 and path[-1, 2] > box.z_top  # and then went over it


def test_jaws_closed_against_a_wall_back_out_but_never_press_deeper():
    """Closing next to a wall puts the jaws' reach inside it: the tip then moves only away from the
    wall or up (no deeper, no jump); toward the wall it stays where it is."""
    box = m.Obstacle("box", (0.1, 0.0), half_size=(0.02, 0.02), z_top=0.02)
    sim = m.BandSim(m.BAND_TYPES[0], [box], CFG)
    start = np.array([0.075, 0.0, 0.0])  # 5 mm from the side: clear open, inside by r - 1 mm closed
    sim.gripper.position[:] = start
    np.testing.assert_array_equal(tip_path(sim, [CFG.v_max, 0.0, 0.0], True, 5)[-1], start)
    path = tip_path(sim, [-CFG.v_max, 0.0, 0.0], True, 10)
    assert_never_faster_than_v_max(start, path)
    assert path[-1, 0] == pytest.approx(start[0] - 10 * CFG.v_max * CFG.dt)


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
    assert not info["success"] and info["cd_check"] == (cd <= CFG.delta_sealing)
    assert reward == pytest.approx(-CFG.reward_alpha * cd, rel=1e-6)
    assert m.reward_eq5(True, 0.003, 100.0) == pytest.approx(100 - 0.3)
    assert m.reward_eq5(False, 0.003, 100.0) == pytest.approx(-0.3)  # the indicator is success, not CD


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
    with pytest.raises(ValueError, match="render_mode"):
        m.make_env("sealing", render_mode="human")
    assert (img[..., 2] > img[..., 0] + 60).sum() > 100  # blue band pixels
    grey = (img[..., 0] == img[..., 1]) & (img[..., 1] == img[..., 2]) & (img[..., 0] < 200)
    assert grey.sum() > 20  # the poles


def png_chunks(path):
    """[(kind, data)] of a PNG file, every chunk's CRC checked."""
    import struct
    import zlib
    blob, out, at = Path(path).read_bytes(), [], 8
    assert blob[:8] == b"\x89PNG\r\n\x1a\n"
    while at < len(blob):
        (n,), kind = struct.unpack(">I", blob[at:at + 4]), blob[at + 4:at + 8]
        data = blob[at + 8:at + 8 + n]
        assert struct.unpack(">I", blob[at + 8 + n:at + 12 + n])[0] == zlib.crc32(kind + data) & 0xFFFFFFFF
        out.append((kind, data))
        at += 12 + n
    return out


def test_animated_png_holds_every_frame_losslessly(tmp_path):
    import struct
    import zlib
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (3, 5, 3), dtype=np.uint8) for _ in range(4)]
    m.write_png(tmp_path / "a.png", frames, fps=5)
    chunks = png_chunks(tmp_path / "a.png")
    kinds = [k for k, _ in chunks]
    assert kinds == [b"IHDR", b"acTL", b"fcTL", b"IDAT"] + [b"fcTL", b"fdAT"] * 3 + [b"IEND"]
    assert struct.unpack(">II", chunks[1][1]) == (4, 0)  # four frames, looping
    sequence = [struct.unpack(">I", d[:4])[0] for k, d in chunks if k in (b"fcTL", b"fdAT")]
    assert sequence == list(range(7))  # one sequence over frame controls and frame data
    assert struct.unpack(">IIIIIHHBB", chunks[2][1])[1:7] == (5, 3, 0, 0, 1, 5)  # whole frame, 1/5 s
    data = [d for k, d in chunks if k == b"IDAT"] + [d[4:] for k, d in chunks if k == b"fdAT"]
    for frame, blob in zip(frames, data):
        rows = zlib.decompress(blob)
        assert rows == b"".join(b"\x00" + frame[y].tobytes() for y in range(3))
    m.write_png(tmp_path / "b.png", frames[0])  # one image: a plain PNG
    assert [k for k, _ in png_chunks(tmp_path / "b.png")] == [b"IHDR", b"IDAT", b"IEND"]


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


EXPERT_CFG = CFG.replace(max_episode_steps=100)  # the experts succeed on seed 0 in 52-72 steps


@functools.cache
def expert_episode(task, seal_arc=CFG.seal_arc):
    """The scripted expert's episode on seed 0, run once a session: several tests read it."""
    cfg = EXPERT_CFG if seal_arc == CFG.seal_arc else CFG.replace(seal_arc=seal_arc)  # all on top: slower
    (result,), _ = m.run_episodes(task, m.expert_policy, 1, cfg, seed=0)
    return result


@pytest.mark.parametrize("seal_arc", [CFG.seal_arc, 1.0])  # one corner out (default), whole band on top
def test_sealing_expert_seats_the_band(seal_arc):
    r = expert_episode("sealing", seal_arc)
    assert r["success"] and r["seated"] > 0.8 and r["truncation"] is None


@pytest.mark.parametrize("seed", range(4))
def test_sealing_start_has_one_corner_out_of_the_groove(seed):
    """Default start: the band lies along the channel except one contiguous run, taut straight
    across one corner of the block's top (HIGH); with seal_arc >= 1 all of it lies on the top."""
    env = m.make_env("sealing")
    env.reset(seed=seed)
    sim = env.unwrapped.sim
    on_top = sim.high[:, sim.obstacle_class[0]]
    assert 0.1 * sim.n < on_top.sum() < CFG.seal_arc * sim.n
    assert np.count_nonzero(on_top != np.roll(on_top, 1)) == 2  # one contiguous run
    xy = sim.xy()
    run = np.roll(xy, -int(np.argmax(on_top & ~np.roll(on_top, 1))), axis=0)[:on_top.sum()]  # in order
    assert sim.obstacles[0].footprint_distance(run[len(run) // 2][None])[0] < 0  # its middle: on the top
    chord = xy[on_top] - xy[on_top].mean(0)  # straight: one principal direction
    assert np.linalg.svd(chord, compute_uv=False)[1] < 0.05 * np.linalg.norm(chord)
    h_in, width = env.unwrapped.groove(sim.band)
    low = xy[~on_top]
    assert np.abs(low).max() <= h_in + width  # the rest inside the outer walls, in the channel
    whole = m.make_env("sealing", CFG.replace(seal_arc=1.0)).unwrapped
    whole.reset(seed=seed)
    assert whole.sim.high[:, whole.sim.obstacle_class[0]].mean() > 0.5
    with pytest.raises(ValueError, match="seal_arc"):
        m.make_env("sealing", CFG.replace(seal_arc=0.5))


def test_random_policy_rarely_untangles():
    (r,), _ = m.run_episodes("disentanglement", m.random_policy, 1, CFG, seed=0)
    assert not r["success"] and r["steps"] == CFG.max_episode_steps


def test_true_state_is_the_resampled_band_its_twist_and_the_grasp():
    env = m.make_env("disentanglement", CFG)
    env.reset(seed=0, options={"half_twists": -2})
    state = env.true_state()
    assert state.shape == (3 * CFG.privileged_nodes + 2,) and state.dtype == np.float32
    nodes = m.resample_closed_polyline(env.sim.centres(), CFG.privileged_nodes)
    np.testing.assert_allclose(state[:-2], nodes.ravel(), atol=1e-7)
    assert state[-2] == -2 and state[-1] == 0.0
    env.sim.held[3] = True
    assert env.true_state()[-1] == 1.0
    view = m.privileged_view(env)({"proprio": np.arange(m.PROPRIO_DIM, dtype=np.float32), "points": None})
    assert list(view) == ["proprio"] and view["proprio"][m.PROPRIO_DIM:].tolist() == env.true_state().tolist()


def test_rollout_summary_means_by_hand():
    results = [{"success": True, "held": True, "cd_check": True, "return": 10.0, "steps": 50, "cd": 0.004,
                "twist": -2, "around_poles": True},
               {"success": False, "held": False, "cd_check": True, "return": -30.0, "steps": 200, "cd": 0.010,
                "twist": 1, "around_poles": False}]
    s = m.summarise_rollouts(results)
    assert s == pytest.approx({"success": 0.5, "held": 0.5, "cd_check": 1.0, "return": -10.0, "max_return": 10.0,
                               "length": 125.0, "final_cd": 0.007, "final_abs_twist": 1.5, "final_around_poles": 0.5})
    line = m.rollout_summary_line(s)
    assert "success 0.50 (held 0.50; paper's CD check 1.00)" in line and "(max 10.0)" in line
    assert "final CD 7.0 mm" in line and "abs_twist 1.50" in line
    bare = m.summarise_rollouts([{k: v for k, v in r.items() if k not in ("twist", "around_poles")} for r in results])
    assert m.rollout_summary_line(bare).endswith("final CD 7.0 mm")  # no task state: no dangling comma


# --- each success term has a state that differs from a goal state only in that term -------------------
def moved_onto_the_top(centres, i, obstacle, r, depth):
    """centres (n, 3) with particle i pulled in toward `obstacle`'s axis until `depth` m inside its
    rim, resting on its top (so HIGH for it at the start)."""
    out = centres.copy()
    c = np.asarray(obstacle.center)
    d = out[i, :2] - c
    out[i, :2] = c + d / np.linalg.norm(d) * (obstacle.radius - depth)
    out[i, 2] = obstacle.z_top + r
    return out


def test_installation_needs_every_particle_below_the_rim():
    """`encircles` needs all particles LOW: one particle on the cylinder's top, the rest seated
    around it, is no goal (a check on any particle below the rim passes it)."""
    env, band, obstacles, goal = goal_scene("installation")  # the geometric goal, clear of the obstacles
    cyl = obstacles[0]
    env.sim = m.BandSim(band, obstacles, CFG, centres=goal)
    state = env.task_state()
    assert state["encircles"] and env.goal_reached(state)  # the goal itself
    env.sim = m.BandSim(band, obstacles, CFG, centres=moved_onto_the_top(goal, 0, cyl, band.r, 0.004))
    high = env.sim.high[:, 0]
    assert high[0] and high.sum() == 1  # exactly one particle above the rim ...
    assert abs(m.winding_number(env.sim.xy(), cyl.center)) == 1  # ... and the ring still around it
    state = env.task_state()
    assert not state["encircles"] and not env.goal_reached(state)


def test_installation_expert_arches_over_to_the_cylinders_other_side():
    """The start's ring mirrored to the cylinder's far side, as a first arch can leave it: the replan
    arches from its nearest point over the top down to the near base (it arched out to the far base,
    never over, until the time limit). Around the cylinder with one particle on the top near the far
    base, the arch takes that particle down on its own side."""
    env = m.make_env("installation")
    env.reset(seed=0)
    band, cyl = env.sim.band, env.sim.obstacles[0]
    beside = env.sim.centres() * [-1, 1, 1]
    _, _, _, goal = goal_scene("installation")
    on_top = moved_onto_the_top(goal, len(goal) // 2, cyl, band.r, 0.004)  # the particle at (-rim, 0)
    base = cyl.radius + band.r + CFG.install_overshoot
    for centres, x1 in ((beside, base), (on_top, -base)):
        env.sim = m.BandSim(band, [cyl], CFG, centres=centres)
        plan = m.expert_policy(env).replan(env.sim)
        x0 = plan[0][0][0]
        assert x0 < 0  # grasped on the far side ...
        assert plan[-3][0][0] == pytest.approx(x1) and plan[-3][1]  # ... lowered at this base, still held
        arch = [p[0][0] for p in plan[2:-3]]
        assert arch == sorted(arch, reverse=x1 < 0)  # one way from the grasp to there


def test_disentanglement_needs_no_particle_on_a_pole_top():
    """Untwisted and once around each pole, with one particle resting on a pole's top: no goal."""
    env, band, obstacles, goal = goal_scene("disentanglement")  # the geometric goal, clear of the obstacles
    env.sim = m.BandSim(band, obstacles, CFG, centres=goal)
    assert env.goal_reached(env.task_state())  # the goal itself
    pole = max(obstacles, key=lambda o: o.center[0])
    i = int(np.argmax(goal[:, 0]))  # the right lobe's outermost particle, pulled onto that pole's top
    env.sim = m.BandSim(band, obstacles, CFG, centres=moved_onto_the_top(goal, i, pole, band.r, pole.radius / 2))
    state = env.task_state()
    assert state["twist"] == 0 and state["around_poles"]  # every other term holds
    assert np.flatnonzero(env.sim.on_obstacle_top()).tolist() == [i]
    assert not env.goal_reached(state)


def test_a_kick_that_dies_out_within_the_step_is_not_at_rest():
    """The rest term reads the step's peak speed: a particle kicked along the ring in the settled goal
    is slower than task_rest_speed by the step's end but was faster within it, so no success; the
    next step, quiet throughout, is a success again (nothing else changed)."""
    env = goal_state_env("installation")
    sim, rest = env.sim, CFG.task_rest_speed
    xy = sim.xy()
    radial = xy[0] - np.asarray(sim.obstacles[0].center)
    sim.bodies[0].velocity = tuple(10 * rest * np.array([-radial[1], radial[0]]) / np.linalg.norm(radial))
    assert sim.step() is None
    assert sim.max_speed() < rest / 2 and sim.peak_speed > 1.5 * rest  # died out within the step
    assert not info_now(env)["success"]
    assert sim.step() is None and sim.peak_speed < rest
    assert info_now(env)["success"]


def test_the_time_limit_truncates_and_a_guard_or_a_success_terminates():
    env = m.make_env("sealing", CFG.replace(max_episode_steps=2))
    env.reset(seed=0)
    idle = m.do_nothing_policy(env)(None)
    assert env.step(idle)[2:4] == (False, False)
    assert env.step(idle)[2:4] == (False, True)  # the time limit: truncated, not terminated
    env.reset(seed=0)
    env.sim.truncation = "overstretch: planted"
    assert env.step(idle)[2:4] == (True, False)  # a guard: an absorbing failure, terminated
    env = goal_state_env("sealing")
    env.t = 0
    assert env.step(idle)[2:4] == (True, False)  # success: terminated


def test_a_guard_charges_the_worse_of_its_cd_and_the_starts_for_every_step_left():
    """R = -100 - alpha max(CD, CD_0) (T - t + 1) at a guard, by hand, at the 4th step of 10."""
    cfg = CFG.replace(max_episode_steps=10)
    env = m.make_env("disentanglement", cfg)
    _, info0 = env.reset(seed=0)
    idle = m.do_nothing_policy(env)(None)
    for _ in range(3):
        env.step(idle)
    env.sim.truncation = "overstretch: planted"
    _, reward, terminated, truncated, info = env.step(idle)
    assert (terminated, truncated) and not info["success"]
    worse = max(info["cd"], info0["cd"])
    assert info["cd"] != info0["cd"]
    assert reward == pytest.approx(-100.0 - cfg.reward_alpha * worse * (10 - 4 + 1), rel=1e-12)
    assert m.reward_guard(0.002, 0.001, 100.0, 7) == pytest.approx(-100 - 100 * 0.002 * 7)
    assert m.reward_guard(0.001, 0.002, 100.0, 7) == pytest.approx(-100 - 100 * 0.002 * 7)


@pytest.mark.parametrize("task", m.TASKS)
def test_tearing_returns_less_than_doing_nothing_and_no_baseline_more_than_100(task):
    """The tear baseline overstretches the band: its return is below doing nothing's on the same seed (a
    guard that only stopped the per-step CD paid it to break the band); even the expert's success pays <= 100."""
    seed, cfg = {"sealing": 90_004, "installation": 90_004, "disentanglement": 90_001}[task], CFG.replace(max_episode_steps=60)
    (tear,), _ = m.run_episodes(task, m.TearPolicy, 1, cfg, seed=seed)
    assert tear["truncation"].startswith("overstretch") and tear["steps"] < 60
    (idle,), _ = m.run_episodes(task, m.do_nothing_policy, 1, cfg, seed=seed)
    assert tear["return"] < idle["return"] <= 0
    assert expert_episode(task)["success"] and expert_episode(task)["return"] <= 100


@pytest.mark.parametrize("ending", ["success", "guard", "time limit"])
def test_a_step_after_the_episode_ended_raises_until_reset(ending):
    env = goal_state_env("sealing") if ending == "success" else m.make_env("sealing", CFG)
    if ending != "success":
        env.reset(seed=0)
    env.t = CFG.max_episode_steps - 1 if ending == "time limit" else 0
    if ending == "guard":
        env.sim.truncation = "overstretch: planted"
    idle = m.do_nothing_policy(env)(None)
    env.step(idle)
    reason = "overstretch" if ending == "guard" else ending
    with pytest.raises(RuntimeError, match=f"ended \\({reason}\\).*reset"):
        env.step(idle)
    env.reset(seed=0)
    assert env.step(idle)[2:4] == (False, False)


# --------------------------------------------------------------------------------------------------
# 9. Model and Stage I losses
# --------------------------------------------------------------------------------------------------
TORUS_R, TORUS_r = 0.5, 0.1  # ring and tube radius in the normalised frame


def tiny_cfg(**kw) -> m.Config:
    """A small model for fast structural tests."""
    return m.Config(encoder_widths=(16, 32), hyper_hidden=32, siren_width=16, workers=1, **kw)


# ------------------------------------------------------------------------------ analytic torus
def torus_surface(n: int, rng: np.random.Generator):
    """Area-uniform points and outward normals on the torus (rejection on the area element)."""
    out = []
    while sum(len(o) for o in out) < n:
        u, v = rng.uniform(0, 2 * np.pi, (2, 2 * n))
        accept = rng.uniform(0, TORUS_R + TORUS_r, 2 * n) < TORUS_R + TORUS_r * np.cos(v)
        out.append(np.stack([u[accept], v[accept]], 1))
    u, v = np.concatenate(out)[:n].T
    ring = TORUS_R + TORUS_r * np.cos(v)
    p = np.stack([ring * np.cos(u), ring * np.sin(u), TORUS_r * np.sin(v)], 1)
    normal = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1)
    return p, normal


def torus_sdf(p: np.ndarray) -> np.ndarray:
    q = np.hypot(p[:, 0], p[:, 1]) - TORUS_R
    return np.hypot(q, p[:, 2]) - TORUS_r


def torus_batch(rng: np.random.Generator, n_surface=512, n_near=256, n_uniform=256) -> dict:
    surface, normals = torus_surface(n_surface, rng)
    near = torus_surface(n_near, rng)[0] + rng.normal(0.0, 0.05, (n_near, 3))
    uniform = rng.uniform(-1.0, 1.0, (n_uniform, 3))
    complete = torus_surface(512, rng)[0]
    partial = complete[complete[:, 2] > -0.03][:256]  # roughly the top, as a camera above sees it
    t = np.linspace(0.0, 2 * np.pi, 128, endpoint=False)
    medial = np.stack([TORUS_R * np.cos(t), TORUS_R * np.sin(t), 0 * t], 1)  # the centre circle

    def tensor(a):
        return torch.tensor(a, dtype=torch.float32)[None]

    return {"partial": tensor(partial), "complete": tensor(complete), "surface": tensor(surface),
            "normals": tensor(normals), "offsurface": tensor(np.concatenate([near, uniform])),
            "medial": tensor(medial)}


# ------------------------------------------------------------------------------ sizes and init
def test_paper_config_has_paper_parameter_count():
    assert m.INR(m.Config.paper()).n_theta == 41857  # Sec. III-B
    assert m.HyperNetwork(m.Config.paper()).out.out_features == 41857
    # 3 + 64 inputs, three hidden layers of w, scalar output
    cfg = m.Config()
    w = cfg.siren_width
    assert m.INR(cfg).n_theta == 67 * w + w + 2 * (w * w + w) + w + 1


def test_generated_siren_starts_at_siren_init():
    cfg = m.Config()
    hyper = m.HyperNetwork(cfg)
    w, n_in = cfg.siren_width, 3 + cfg.n_z
    theta0 = hyper.out.bias.detach()
    (W1, b1), (W2, b2), (W3, _), (W4, _) = m.split_theta(theta0[None], m.siren_layer_shapes(cfg))
    assert W1[0, :, :3].abs().max() <= 1 / 3 and W1[0, :, :3].abs().max() > 0.9 / 3
    assert W1[0, :, 3:].abs().max() <= 1 / n_in and W1[0, :, 3:].abs().max() > 0.9 / n_in
    bound = math.sqrt(6 / w) / cfg.siren_omega
    for W in (W2, W3, W4):
        assert W.abs().max() <= bound and W.abs().max() > 0.9 * bound
    assert b1.abs().max() <= 1 / math.sqrt(n_in) and b2.abs().max() <= 1 / math.sqrt(w)
    # theta = bias + 1e-2 * Kaiming(W) h: for the initial (Kaiming) encoder's z of band-sized
    # clouds (+-0.3 normalised, 9 cm at s = 0.3 m) the generated weights stay within the hidden
    # weights' own spread of SIREN's init (measured 1.2x; the nn.Linear-init encoder gave 0.1x but
    # collapsed z, see Sec. 8), and z separates differently placed clouds
    model = m.INR(cfg, seed=0)
    pts = 0.3 * (torch.rand(4, 200, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1)
    with torch.no_grad():
        z = model.encode(pts, torch.Generator().manual_seed(1))[0]
        delta = model.hyper(z) - model.hyper.out.bias
        mu_a = model.embed(pts)
        mu_b = model.embed(pts + torch.tensor([0.3, 0.0, 0.0]))
    assert 0 < delta.std() < 1.5 * W2.std()
    assert (mu_a - mu_b).norm(dim=-1).min() > 0.1 * mu_a.norm(dim=-1).max()


# ------------------------------------------------------------------------------ encoder
def test_encoder_samples_in_training_and_returns_mu_in_eval():
    cfg = tiny_cfg()
    model = m.INR(cfg, seed=0)
    pts = torch.rand(2, 50, 3, generator=torch.Generator().manual_seed(1))
    model.train()
    z, mu, logvar = model.encode(pts, torch.Generator().manual_seed(2))
    assert z.shape == mu.shape == logvar.shape == (2, cfg.n_z)
    eps = torch.randn(mu.shape, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(z, mu + torch.exp(0.5 * logvar) * eps)
    model.eval()
    z_eval, mu_eval, _ = model.encode(pts)
    assert torch.equal(z_eval, mu_eval) and torch.equal(mu_eval, mu)
    torch.testing.assert_close(model.embed(pts), mu)
    # max-pool: the embedding ignores point order
    torch.testing.assert_close(model.embed(pts[:, torch.randperm(50)]), mu)
    # each cloud alone: a per-point MLP, then the max over its points, then the mean head
    phi = model.encoder
    for b in range(2):
        h = [p for p in pts[b]]
        for layer in phi.shared:
            h = [torch.relu(layer.weight @ p + layer.bias) for p in h]
        torch.testing.assert_close(phi.mu_head(torch.stack(h).max(dim=0).values), mu[b])


# ------------------------------------------------------------------------------ SIREN
def test_batched_siren_equals_per_shape_loop():
    cfg = tiny_cfg()
    siren = m.ConditionedSiren(cfg)
    g = torch.Generator().manual_seed(0)
    B, Q = 3, 7
    x = torch.rand(B, Q, 3, generator=g, dtype=torch.float64) * 2 - 1
    z = torch.randn(B, cfg.n_z, generator=g, dtype=torch.float64)
    theta = torch.randn(B, siren.n_theta, generator=g, dtype=torch.float64) * 0.05
    out = siren(x, z, theta)
    assert out.shape == (B, Q, 1)
    for b in range(B):  # plain loop: unpack theta by hand, F.linear layer by layer
        h = torch.cat([x[b], z[b].expand(Q, cfg.n_z)], dim=1)  # (Q, 67)
        k = 0
        shapes = [(16, 3 + cfg.n_z), (16, 16), (16, 16), (1, 16)]
        for i, (o, n) in enumerate(shapes):
            W = theta[b, k:k + o * n].reshape(o, n)
            k += o * n
            bias = theta[b, k:k + o]
            k += o
            h = F.linear(h, W, bias)
            if i < len(shapes) - 1:
                h = torch.sin(30.0 * h)
        assert k == siren.n_theta
        torch.testing.assert_close(out[b], h, rtol=1e-10, atol=1e-12)


# ------------------------------------------------------------------------------ differential operators
def random_points(n, lo, hi, seed):
    """Points with radius (from the origin) in [lo, hi] in random directions, (1, n, 3)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * rng.uniform(lo, hi, (n, 1))
    return torch.tensor(p[None], dtype=torch.float64, requires_grad=True)


def test_gradient_and_laplacian_of_sphere_sdf():
    x = random_points(200, 0.1, 2.0, 0)
    f = x.norm(dim=-1, keepdim=True) - 0.3  # exact SDF of a sphere of radius 0.3
    g = gradient(f, x)
    lap = laplacian(f, x)
    r = x.detach().norm(dim=-1, keepdim=True)
    torch.testing.assert_close(g.norm(dim=-1), torch.ones(1, 200, dtype=torch.float64))
    torch.testing.assert_close(g, x.detach() / r)
    torch.testing.assert_close(lap, 2.0 / r)  # Delta |x| = 2 / |x| in 3-D


def test_gradient_and_laplacian_of_straight_tube_sdf():
    x = random_points(200, 0.1, 2.0, 1)
    rho = torch.sqrt(x[..., :1] ** 2 + x[..., 1:2] ** 2)  # distance to the z axis
    keep = rho.detach()[0, :, 0] > 0.05
    f = rho - 0.2  # exact SDF of an infinite tube of radius 0.2 around the z axis
    g = gradient(f, x)
    lap = laplacian(f, x)
    torch.testing.assert_close(g.norm(dim=-1)[0, keep], torch.ones(int(keep.sum()), dtype=torch.float64))
    assert torch.allclose(g[..., 2], torch.zeros_like(g[..., 2]))
    torch.testing.assert_close(lap[0, keep], 1.0 / rho.detach()[0, keep])  # Delta rho = 1 / rho


def test_gradient_of_linear_and_laplacian_of_quadratic():
    x = random_points(20, 0.0, 1.0, 2)
    a = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)
    f = (x * a).sum(-1, keepdim=True) + 0.7
    torch.testing.assert_close(gradient(f, x), a.expand(1, 20, 3))
    torch.testing.assert_close(laplacian(f, x), torch.zeros(1, 20, 1, dtype=torch.float64))
    q = (x ** 2).sum(-1, keepdim=True)  # Delta |x|^2 = 6
    torch.testing.assert_close(laplacian(q, x), torch.full((1, 20, 1), 6.0, dtype=torch.float64))


def test_siren_forward_mode_laplacian_equals_nested_autograd_and_a_finite_difference():
    """ConditionedSiren.laplacian (one forward pass) against autograd's div grad and against the
    central second difference of the SIREN itself, in float64 at generated weights."""
    cfg = m.Config(siren_omega=3.0)  # a smooth field, so the finite difference is accurate
    model = m.INR(cfg, seed=0).double()
    z = torch.randn(2, cfg.n_z, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    theta = model.hyper(z)
    x = torch.cat([random_points(30, 0.0, 0.5, 2), random_points(30, 0.0, 0.5, 3)]).requires_grad_(True)
    lap = model.siren.laplacian(x, z, theta)
    torch.testing.assert_close(lap, laplacian(model.siren(x, z, theta), x))
    h, f = 1e-4, lambda p: model.siren(p, z, theta).detach()
    eye = torch.eye(3, dtype=torch.float64)
    fd = sum(f(x.detach() + h * e) - 2 * f(x.detach()) + f(x.detach() - h * e) for e in eye) / h ** 2
    torch.testing.assert_close(lap.detach(), fd, rtol=1e-4, atol=1e-4)
    assert lap.abs().max() > 1.0  # not a vanishing field


def test_gradient_rejects_mismatched_shapes():
    x = torch.zeros(1, 4, 3, requires_grad=True)
    with pytest.raises(ValueError, match="shape"):
        gradient(x.sum(-1), x)  # (1, 4) instead of (1, 4, 1)


# ------------------------------------------------------------------------------ losses
def linear_field(points, a=(0.0, 0.0, 2.0), b=0.0):
    """f(x) = a . x + b on (1, Q, 3) points: values and autograd gradients (= a)."""
    x = torch.tensor([points], dtype=torch.float64, requires_grad=True)
    f = (x * torch.tensor(a, dtype=torch.float64)).sum(-1, keepdim=True) + b
    return f, gradient(f, x)


def test_loss_sdf_matches_hand_computation():
    cfg = m.Config()
    f_s, g_s = linear_field([[0, 0, 0.1], [0, 0, -0.05]])  # f = 0.2, -0.1, |grad f| = 2
    normals = torch.tensor([[[0, 0, 1.0], [1.0, 0, 0]]], dtype=torch.float64)  # cos = 1, 0
    f_o, g_o = linear_field([[0, 0, 0.005], [0, 0, 0.0]])  # f = 0.01, 0
    terms = m.sdf_loss_terms(f_s, g_s, normals, f_o, g_o, cfg)
    terms = {k: v.detach() for k, v in terms.items()}
    assert float(terms["sdf_eikonal"]) == pytest.approx(50.0 * 1.0)  # mean | 2 - 1 | over 4
    assert float(terms["sdf_value"]) == pytest.approx(3000.0 * 0.15)  # mean(0.2, 0.1)
    assert float(terms["sdf_normal"]) == pytest.approx(100.0 * 0.5)  # mean(1 - 1, 1 - 0)
    assert float(terms["sdf_offsurface"]) == pytest.approx(100.0 * (math.exp(-1.0) + 1.0) / 2)
    total = loss_sdf(f_s, g_s, normals, f_o, g_o, cfg).detach()
    assert float(total) == pytest.approx(50 + 450 + 50 + 50 * (1 + math.exp(-1.0)))


def test_loss_sdf_vanishes_for_exact_sdf_far_off_surface():
    cfg = m.Config()
    surf = np.array([[0.3, 0, 0], [0, -0.3, 0], [0, 0, 0.3]])
    off = np.array([[0.9, 0, 0], [0, 0, -1.0]])
    x_s = torch.tensor(surf[None], requires_grad=True)
    x_o = torch.tensor(off[None], requires_grad=True)
    f_s = x_s.norm(dim=-1, keepdim=True) - 0.3  # sphere SDF; normals = x / |x|
    f_o = x_o.norm(dim=-1, keepdim=True) - 0.3
    normals = torch.tensor(surf[None] / 0.3)
    loss = loss_sdf(f_s, gradient(f_s, x_s), normals, f_o, gradient(f_o, x_o), cfg)
    # only exp(-100 * 0.6) and exp(-100 * 0.7) remain
    assert float(loss.detach()) == pytest.approx(100 * (math.exp(-60) + math.exp(-70)) / 2, abs=1e-12)


def test_loss_skel_matches_hand_computation():
    cfg = m.Config(skel_eps=1e-3)
    lap = torch.tensor([[[2.0], [-1.0]]])
    assert float(m.loss_skel(lap, cfg)) == pytest.approx(-(math.log(2.0) + math.log(1e-3)) / 2)
    x = random_points(5, 0.2, 1.0, 3)
    q = (x ** 2).sum(-1, keepdim=True)  # Laplacian 6 everywhere
    assert float(m.loss_skel(laplacian(q, x), cfg).detach()) == pytest.approx(-math.log(6.0))


def test_loss_kl_matches_closed_form():
    zero = torch.zeros(3, 64)
    assert float(m.loss_kl(zero, zero)) == 0.0
    mu = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    logvar = torch.tensor([[0.0, math.log(2.0)], [0.0, 0.0]])
    # row 0: 0.5 * 1 + (-0.5) * (log 2 + 1 - 2); row 1: 0; averaged over the batch
    expected = (0.5 - 0.5 * (math.log(2.0) - 1.0)) / 2
    assert float(m.loss_kl(mu, logvar)) == pytest.approx(expected)


def test_loss_weight_cns_and_total_match_hand_computation():
    theta = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    assert float(m.loss_weight(theta)) == pytest.approx(((1 + 4) / 2 + (9 + 16) / 2) / 2)
    z = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    z_bar = torch.tensor([[0.0, 0.0, 0.0, 2.0]])
    assert float(m.loss_cns(z, z_bar)) == pytest.approx((1 + 1 + 4) / 4)
    cfg = m.Config(lambda_skel=2.0, lambda_kl=3.0, lambda_weight=5.0, lambda_cns=7.0)
    parts = [torch.tensor(v) for v in (1.0, 10.0, 100.0, 1000.0, 10000.0)]
    assert float(m.total_loss(*parts, cfg)) == pytest.approx(1 + 20 + 300 + 5000 + 70000)


def test_stage1_losses_assemble_eq2_and_detach_the_complete_embedding():
    cfg = tiny_cfg()
    model = m.INR(cfg, seed=0)
    batch = torus_batch(np.random.default_rng(0), 32, 16, 16)
    out = m.stage1_losses(model, batch, cfg, torch.Generator().manual_seed(0))
    expected = (out["sdf"] + cfg.lambda_skel * out["skel"] + cfg.lambda_kl * out["kl"]
                + cfg.lambda_weight * out["weight"] + cfg.lambda_cns * out["cns"])
    torch.testing.assert_close(out["total"], expected)
    torch.testing.assert_close(out["sdf"], sum(out[k] for k in ("sdf_eikonal", "sdf_value", "sdf_normal",
                                                                   "sdf_offsurface")))
    # L_cns with partial == complete is identically 0 when both are the same mu
    same = {**batch, "complete": batch["partial"]}
    assert float(m.stage1_losses(model, same, cfg)["cns"].detach()) == 0.0
    # z_bar is detached: d L_cns / d phi flows only through mu(partial) = (2 / N_z)(mu - z_bar) dmu/dphi
    model.zero_grad()
    out["cns"].backward()
    head = model.encoder.mu_head
    with torch.no_grad():
        mu_p = model.embed(batch["partial"])
        mu_c = model.embed(batch["complete"])
        h = batch["partial"]
        for layer in model.encoder.shared:
            h = torch.relu(layer(h))
        feat = h.max(dim=1).values  # (1, C)
    expected_grad = (2.0 / cfg.n_z) * (mu_p - mu_c).T @ feat  # (N_z, C)
    torch.testing.assert_close(head.weight.grad, expected_grad)


# ------------------------------------------------------------------------------ learning and extraction
def test_torus_fit_reduces_sdf_loss_and_recovers_the_surface():
    cfg = m.Config()
    model = m.INR(cfg, seed=0)
    opt = m.make_stage1_optimiser(model, cfg)
    rng = np.random.default_rng(0)
    gen = torch.Generator().manual_seed(0)
    history = [m.pretrain_step(model, opt, torus_batch(rng), cfg, gen)["sdf"] for _ in range(100)]
    assert np.mean(history[-10:]) < history[0] / 5
    partial = torus_batch(np.random.default_rng(123))["partial"][0].numpy()
    pts = m.extract_surface_points(model, partial, cfg, 600, np.random.default_rng(1))
    assert pts.shape == (600, 3) and np.isfinite(pts).all()
    truth = torus_surface(4000, np.random.default_rng(5))[0]
    accuracy = np.abs(torus_sdf(pts)).mean()  # extracted -> true surface (exact distance)
    completeness = cKDTree(pts).query(truth)[0].mean()  # true surface -> extracted
    chamfer = 0.5 * (accuracy + completeness)
    assert accuracy < 0.015  # < 15 % of the tube radius, 1.5 % of the frame half-size
    assert chamfer < 0.03  # 3 % of the frame half-size (9 mm at s = 0.3 m)


def test_pretrain_steps_are_bit_for_bit_reproducible():
    cfg = tiny_cfg()

    def run():
        model = m.INR(cfg, seed=3)
        opt = m.make_stage1_optimiser(model, cfg)
        rng, gen = np.random.default_rng(4), torch.Generator().manual_seed(5)
        losses = [m.pretrain_step(model, opt, torus_batch(rng, 32, 16, 16), cfg, gen) for _ in range(4)]
        return losses, [p.detach().clone() for p in model.parameters()]

    torch.manual_seed(0)
    losses_a, params_a = run()
    torch.manual_seed(1)  # the global RNG must not matter
    losses_b, params_b = run()
    assert losses_a == losses_b
    assert all(torch.equal(a, b) for a, b in zip(params_a, params_b, strict=True))
    assert losses_a[0] != losses_a[-1]  # the steps did change the model


def test_normalise_frame_round_trip_and_scaling():
    p = np.array([[0.4, 0.1, 0.05], [0.1, -0.2, 0.0]])
    n = m.normalise_frame(p, (0.1, 0.1, 0.0), 0.3)
    np.testing.assert_allclose(n, [[1.0, 0.0, 1 / 6], [0.0, -1.0, 0.0]])
    np.testing.assert_allclose(m.denormalise_frame(n, (0.1, 0.1, 0.0), 0.3), p)
    t = m.normalise_frame(torch.tensor(p), (0.1, 0.1, 0.0), 0.3)
    np.testing.assert_allclose(t.numpy(), n)
    with pytest.raises(ValueError, match="positive"):
        m.normalise_frame(p, (0, 0, 0), 0.0)


def test_config_dataclass_replace_keeps_paper_overrides():
    paper = m.Config.paper(n_z=64)
    assert paper.siren_width == 128 and paper.encoder_widths[-1] == 1024
    assert dataclasses.replace(paper, lambda_skel=0.0).lambda_skel == 0.0  # the "no L_skel" ablation


def test_eikonal_term_is_the_mean_over_all_queries():
    cfg = CFG.replace(sdf_w_eikonal=1.0)
    unit = torch.tensor([[[1.0, 0.0, 0.0]] * 2])  # (1, 2, 3): |grad f| = 1 on the surface
    triple = torch.tensor([[[0.0, 3.0, 0.0]] * 6])  # (1, 6, 3): |grad f| = 3 off it
    terms = m.sdf_loss_terms(torch.zeros(1, 2, 1), unit, unit, torch.ones(1, 6, 1), triple, cfg)
    assert terms["sdf_eikonal"].item() == pytest.approx((0 * 2 + 2 * 6) / 8)


# --------------------------------------------------------------------------------------------------
# 10. Stage II: SAC, DTW, InfoNCE
# --------------------------------------------------------------------------------------------------
# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------
class TinyPointNet(nn.Module):
    """Stand-in PointNet: shared per-point MLP + max-pool + linear head."""

    def __init__(self, n_z: int, vae: bool = False):
        super().__init__()
        self.point_mlp = nn.Sequential(nn.Linear(3, 32), nn.ReLU(), nn.Linear(32, 32))
        self.head = nn.Linear(32, n_z)
        self.vae = vae

    def forward(self, points):  # (B, N_p, 3)
        mu = self.head(self.point_mlp(points).max(dim=1).values)  # (B, N_z)
        if self.vae:
            return mu + 1.0, mu, torch.zeros_like(mu)  # (z, mu, logvar): z is not mu on purpose
        return mu


class PointMass:
    """Gymnasium-free 2-D point mass: obs = position, action = velocity in [-1, 1]^2, reward = -|x|."""

    def __init__(self, seed: int, horizon: int = 25, speed: float = 0.1):
        self.rng = np.random.default_rng(seed)
        self.horizon, self.speed = horizon, speed

    def reset(self):
        self.x = self.rng.uniform(-1, 1, 2).astype(np.float32)
        self.t = 0
        return {"proprio": self.x.copy()}

    def step(self, a):
        self.x = np.clip(self.x + self.speed * np.clip(a, -1, 1), -2, 2).astype(np.float32)
        self.t += 1
        return {"proprio": self.x.copy()}, -float(np.linalg.norm(self.x)), False, self.t >= self.horizon


def random_episode(rng, T, n_points=16, action_dim=2, proprio_dim=14):
    """A drifting random cloud: the embedding sequence changes smoothly over time."""
    base = rng.normal(size=(n_points, 3))
    drift = np.cumsum(rng.normal(scale=0.3, size=(T + 1, 1, 3)), axis=0)
    return {
        "proprio": rng.normal(size=(T + 1, proprio_dim)).astype(np.float32),
        "points": (base[None] + drift).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(T, action_dim)).astype(np.float32),
        "rewards": rng.normal(size=T).astype(np.float32),
        "terminated": np.zeros(T, dtype=bool),
    }


def filled_buffer(rng, n_episodes, capacity=50, n_points=16):
    buf = m.EpisodeReplay(capacity, 14, 2, n_points)
    episodes = [random_episode(rng, int(rng.integers(6, 11)), n_points) for _ in range(n_episodes)]
    for ep in episodes:
        buf.add_episode(**ep)
    return buf, episodes


def encoder_embed_fn(encoder):
    @torch.no_grad()
    def embed(points):
        return encoder(torch.as_tensor(points)).numpy()
    return embed


# ----------------------------------------------------------------------------
# DTW
# ----------------------------------------------------------------------------
def brute_force_dtw(a, b):
    """Minimum over all monotone paths, enumerated recursively; returns the squared cost."""
    c = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    best = [np.inf]

    def walk(i, j, acc):
        acc += c[i, j]
        if (i, j) == (len(a) - 1, len(b) - 1):
            best[0] = min(best[0], acc)
            return
        for di, dj in ((1, 0), (0, 1), (1, 1)):
            if i + di < len(a) and j + dj < len(b):
                walk(i + di, j + dj, acc)

    walk(0, 0, 0.0)
    return best[0]


def test_dtw_matches_brute_force_over_monotone_paths():
    rng = np.random.default_rng(0)
    for ta, tb, d in itertools.product(range(1, 6), range(1, 6), (1, 3)):
        a, b = rng.normal(size=(ta, d)), rng.normal(size=(tb, d))
        cost, path = dtw(a, b)
        assert cost == pytest.approx(np.sqrt(brute_force_dtw(a, b)), rel=1e-10, abs=1e-12)
        assert path[0] == (0, 0) and path[-1] == (ta - 1, tb - 1)
        steps = {(i2 - i1, j2 - j1) for (i1, j1), (i2, j2) in itertools.pairwise(path)}
        assert steps <= {(1, 0), (0, 1), (1, 1)}
        path_cost = sum(((a[i] - b[j]) ** 2).sum() for i, j in path)
        assert np.sqrt(path_cost) == pytest.approx(cost, rel=1e-10, abs=1e-12)


def test_dtw_zero_for_repeated_element():
    a, b, c = np.array([0.0, 1.0]), np.array([2.0, -1.0]), np.array([3.0, 3.0])
    cost, path = dtw(np.stack([a, b, b, c]), np.stack([a, b, c]))
    assert cost == 0.0
    assert path == [(0, 0), (1, 1), (2, 1), (3, 2)]
    assert m.dtw_time_map(path, 4).tolist() == [0, 1, 1, 2]


def test_dtw_time_map_takes_lower_median():
    path = [(0, 0), (0, 1), (0, 2), (1, 3), (2, 3), (2, 4)]
    assert m.dtw_time_map(path, 3).tolist() == [1, 3, 3]


def test_dtw_breaks_ties_toward_the_diagonal():
    _, path = dtw(np.zeros((3, 1)), np.zeros((2, 1)))
    assert path == [(0, 0), (1, 0), (2, 1)]  # tslearn's rule
    _, path = dtw(np.zeros((2, 1)), np.zeros((3, 1)))
    assert path == [(0, 0), (0, 1), (1, 2)]


# ----------------------------------------------------------------------------
# InfoNCE and EMA
# ----------------------------------------------------------------------------
def test_info_nce_matches_hand_computation():
    rng = np.random.default_rng(1)
    B, K, D, tau = 4, 5, 6, 0.1
    q, kp, kn = rng.normal(size=(B, D)), rng.normal(size=(B, D)), rng.normal(size=(B, K, D))
    expected = 0.0
    for b in range(B):
        qn = q[b] / np.sqrt((q[b] ** 2).sum())
        pos = np.exp(qn @ (kp[b] / np.sqrt((kp[b] ** 2).sum())) / tau)
        negs = sum(np.exp(qn @ (kn[b, k] / np.sqrt((kn[b, k] ** 2).sum())) / tau) for k in range(K))
        expected += -np.log(pos / (pos + negs)) / B
    got = m.info_nce(torch.tensor(q), torch.tensor(kp), torch.tensor(kn), tau)
    assert got.item() == pytest.approx(expected, rel=1e-12)


def test_info_nce_lower_for_true_positive():
    g = torch.Generator().manual_seed(2)
    q, kn = torch.randn(16, 8, generator=g), torch.randn(16, 10, 8, generator=g)
    random_pos = torch.randn(16, 8, generator=g)
    assert m.info_nce(q, q.clone(), kn, 0.1) < m.info_nce(q, random_pos, kn, 0.1)


def test_ema_moves_key_by_exactly_one_minus_m_of_gap():
    torch.manual_seed(3)
    net = nn.Sequential(nn.Linear(3, 5), nn.BatchNorm1d(5)).double()
    key = copy.deepcopy(net)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p))
    net[1].running_mean.fill_(0.7)
    net[1].num_batches_tracked.fill_(9)
    old = {n: p.detach().clone() for n, p in key.named_parameters()}
    momentum = 0.9
    m.ema_update(key, net, momentum)
    for name, p in net.named_parameters():
        moved = dict(key.named_parameters())[name] - old[name]
        torch.testing.assert_close(moved, (1 - momentum) * (p - old[name]), rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="momentum m must be in"):  # m > 1 extrapolates silently
        m.ema_update(key, net, 2.0)
    assert torch.equal(key[1].running_mean, net[1].running_mean)
    assert int(key[1].num_batches_tracked) == 9


# ----------------------------------------------------------------------------
# replay
# ----------------------------------------------------------------------------
def test_replay_drops_oldest_and_samples_consistent_transitions():
    rng = np.random.default_rng(4)
    buf, episodes = filled_buffer(rng, 5, capacity=3)
    assert len(buf) == 3 and buf.episode_ids == [2, 3, 4]
    kept = episodes[2:]
    batch = buf.sample_transitions(500, np.random.default_rng(5))
    assert batch["points"].dtype == np.float32 and batch["points"].shape == (500, 16, 3)
    # every sampled transition is (o_t, a_t, r_t, o_{t+1}) of a kept episode
    for b in range(500):
        hits = [(e, t) for e in kept for t in range(len(e["actions"]))
                if np.array_equal(e["actions"][t], batch["actions"][b])]
        assert len(hits) == 1
        e, t = hits[0]
        assert np.array_equal(batch["proprio"][b], e["proprio"][t])
        assert np.array_equal(batch["next_proprio"][b], e["proprio"][t + 1])
        assert np.array_equal(batch["next_points"][b], e["points"][t + 1])
        assert batch["rewards"][b] == e["rewards"][t]
    # uniform over transitions: all of them appear
    assert len({tuple(a) for a in batch["actions"]}) == sum(len(e["actions"]) for e in kept)


def test_replay_terminal_flag():
    rng = np.random.default_rng(6)
    buf = m.EpisodeReplay(2, 14, 2, 16)
    ep = random_episode(rng, 4)
    ep["terminated"][-1] = True
    buf.add_episode(**ep)
    batch = buf.sample_transitions(200, rng)
    assert batch["points"].dtype == np.float32
    last = np.isclose(batch["rewards"], ep["rewards"][-1])
    assert np.all(batch["terminated"][last] == 1.0) and np.all(batch["terminated"][~last] == 0.0)


def test_sample_mixed_takes_half_from_demonstrations():
    rng = np.random.default_rng(8)
    online, _ = filled_buffer(rng, 3)
    demo = m.EpisodeReplay(5, 14, 2, 16)
    ep = random_episode(rng, 5)
    ep["rewards"][:] = 1000.0  # marks demonstration transitions
    demo.add_episode(**ep)
    batch = m.sample_mixed(online, demo, 64, rng, 0.5)
    assert batch["actions"].shape == (64, 2)
    assert (batch["rewards"] == 1000.0).sum() == 32
    np.testing.assert_array_equal(batch["demo"], batch["rewards"] == 1000.0)  # rows marked


def test_bc_term_matches_hand_computation_on_demo_rows():
    """actor loss = SAC loss + w mean|Q| x mean over demo rows and action dims of (tanh(mean) - a_demo)^2
    (TD3+BC's F.mse_loss)."""
    cfg = CFG.replace(sac_bc_weight=0.7)
    agent = m.SACAgent(3, 2, cfg, seed=0)
    x = torch.randn(6, 3, generator=torch.Generator().manual_seed(1))
    a_demo = torch.rand(6, 2, generator=torch.Generator().manual_seed(2)) * 2 - 1
    demo = torch.tensor([1.0, 1.0, 0.0, 1.0, 0.0, 0.0])
    state = agent.generator.get_state()
    with_bc, _ = agent.actor_loss(x, None, a_demo, demo)
    agent.generator.set_state(state)  # the same policy noise
    a, logp = agent.actor.sample(x, agent.generator)
    q = torch.min(*agent.critic(x, a))
    err = ((torch.tanh(agent.actor(x)[0]) - a_demo) ** 2).mean(-1)
    expected = (agent.alpha * logp - q).mean() + 0.7 * q.abs().mean() * err[demo > 0].mean()
    assert with_bc.item() == pytest.approx(expected.item(), rel=1e-6)
    agent.generator.set_state(state)
    no_demo, _ = agent.actor_loss(x, None, a_demo, torch.zeros(6))
    assert no_demo.item() == pytest.approx((agent.alpha * logp - q).mean().item(), rel=1e-6)
    clone_only, _ = agent.actor_loss(x, None, a_demo, demo, clone_only=True)
    assert clone_only.item() == pytest.approx(err[demo > 0].mean().item(), rel=1e-6)  # no Q, no entropy


def test_the_actor_only_clones_in_its_first_updates(monkeypatch):
    """update() asks actor_loss for the clone-only loss while n_updates < clone_only_updates, then SAC's."""
    rng = np.random.default_rng(3)
    buf, _ = filled_buffer(rng, 2)
    agent, _ = encoder_agent()
    agent.clone_only_updates, asked, real = 2, [], agent.actor_loss
    monkeypatch.setattr(agent, "actor_loss", lambda *a, clone_only: asked.append(clone_only) or real(*a, clone_only=clone_only))
    batch = m.sample_mixed(buf, buf, 8, rng, 0.5)
    for _ in range(3):
        agent.update(batch)
    assert asked == [True, True, False]



# ----------------------------------------------------------------------------
# key assignment
# ----------------------------------------------------------------------------
def naive_match(z_seqs, i, top_m):
    """Independent re-implementation: cosine d_sg, top M, O(T^2) loop DTW, lower-median map."""
    zn = [z / np.linalg.norm(z, axis=1, keepdims=True) for z in z_seqs]
    sims = [(zn[i][0] @ zn[j][0] + zn[i][-1] @ zn[j][-1], j) for j in range(len(zn)) if j != i]
    cands = [j for _, j in sorted(sims, key=lambda s: -s[0])[:top_m]]
    best = None
    for j in cands:
        a, b = zn[i], zn[j]
        acc = np.full((len(a) + 1, len(b) + 1), np.inf)
        acc[0, 0] = 0.0
        for r in range(1, len(a) + 1):
            for c in range(1, len(b) + 1):
                acc[r, c] = ((a[r - 1] - b[c - 1]) ** 2).sum() + min(acc[r - 1, c - 1], acc[r - 1, c], acc[r, c - 1])
        if best is None or acc[-1, -1] < best[0]:
            best = (acc[-1, -1], j, acc)
    _, j, acc = best
    r, c, path = len(zn[i]), len(zn[j]), []
    while (r, c) != (0, 0):
        path.append((r - 1, c - 1))
        r, c = min(((r - 1, c - 1), (r - 1, c), (r, c - 1)), key=lambda rc: acc[rc])
    path = path[::-1]
    t_map = [sorted(jj for ii, jj in path if ii == t)[(len([1 for ii, _ in path if ii == t]) - 1) // 2]
             for t in range(len(zn[i]))]
    return j, t_map


def test_match_agrees_with_naive_search():
    rng = np.random.default_rng(9)
    buf, _ = filled_buffer(rng, 8)
    embed = encoder_embed_fn(TinyPointNet(8))
    z_seqs = [embed(buf.episodes[p]["points"]) for p in range(len(buf))]
    normed = [z / np.linalg.norm(z, axis=1, keepdims=True) for z in z_seqs]
    for i in range(len(buf)):
        j, t_map = naive_match(z_seqs, i, top_m=3)
        got_j, got_map = m.match_episode(normed, i, 3)
        assert got_j == j and got_map.tolist() == t_map


def key_setup(n_online=6, n_demos=0, seed=10, **cfg_changes):
    rng = np.random.default_rng(seed)
    online, _ = filled_buffer(rng, n_online)
    demos, _ = filled_buffer(rng, n_demos) if n_demos else (m.EpisodeReplay(50, 14, 2, 16), None)
    encoder = TinyPointNet(8)
    cfg = replace(m.Config(), **{"cl_batch": 32, "cl_negatives": 5, "cl_top_m": 3, **cfg_changes})
    return online, demos, encoder, cfg


def cloud_of(online, demos, episode_id, t):
    buf, eid = (demos, -1 - episode_id) if episode_id < 0 else (online, episode_id)
    return buf.episodes[buf.episode_ids.index(eid)]["points"][t]


def test_keys_are_the_current_key_encoders_embeddings_of_their_clouds():
    """Every key embedding assign_keys returns is the embedding, by the encoder
    it was given now, of the cloud its ids name; the query cloud too."""
    online, demos, encoder, cfg = key_setup(n_online=5, n_demos=4)
    keys = m.assign_keys(online, demos, encoder_embed_fn(encoder), np.random.default_rng(0), cfg)
    unit = encoder_embed_fn(encoder)
    for b in (0, 7, 31):
        np.testing.assert_array_equal(keys["query"][b], cloud_of(online, demos, keys["query_episode"][b],
                                                                 keys["query_t"][b]))
        for z, e, t in ((keys["positive_z"][b], keys["positive_episode"][b], keys["positive_t"][b]),
                        (keys["negative_z"][b, 2], keys["negative_episode"][b, 2], keys["negative_t"][b, 2])):
            ref = unit(cloud_of(online, demos, e, t)[None])[0]
            np.testing.assert_allclose(z, ref / np.linalg.norm(ref), rtol=1e-5, atol=1e-6)


def test_duplicate_episode_is_the_positive_at_the_same_time():
    online, demos, encoder, cfg = key_setup(cl_frames=20, cl_pool=20, cl_episodes=7)
    episodes = [{k: online.episodes[2][k] for k in ("proprio", "actions", "rewards", "terminated", "points")}]
    dup_id, orig_id = online.add_episode(**copy.deepcopy(episodes[0])), online.episode_ids[2]
    keys = m.assign_keys(online, demos, encoder_embed_fn(encoder), np.random.default_rng(11), cfg)
    hit = np.isin(keys["query_episode"], [orig_id, dup_id])
    assert hit.sum() > 0
    assert np.all(keys["positive_episode"][hit] + keys["query_episode"][hit] == orig_id + dup_id)
    assert np.array_equal(keys["positive_t"][hit], keys["query_t"][hit])
    assert keys["query"].shape == (32, 16, 3) and keys["negative_z"].shape == (32, 5, 8)


def test_negatives_come_from_b_prime_without_the_query_and_positive_episodes():
    """No negative from the positive's episode (it would be a near-copy of the positive)."""
    online, demos, encoder, cfg = key_setup(n_online=30, n_demos=6, cl_batch=12, cl_negatives=6,
                                            cl_episodes=4, cl_pool=10, cl_top_m=3)
    rng, embed = np.random.default_rng(3), encoder_embed_fn(encoder)
    seen_positive_in_batch = 0
    for _ in range(20):
        keys = m.assign_keys(online, demos, embed, rng, cfg)
        batch = set(keys["batch_episodes"].tolist())
        assert len(batch) == 4 and set(keys["query_episode"].tolist()) <= batch
        for b in range(cfg.cl_batch):
            negatives = set(keys["negative_episode"][b].tolist())
            assert keys["query_episode"][b] not in negatives
            assert keys["positive_episode"][b] not in negatives
            assert keys["positive_episode"][b] != keys["query_episode"][b]
            assert negatives <= batch  # B' has 4 episodes: there is always one left
            seen_positive_in_batch += keys["positive_episode"][b] in batch
    assert seen_positive_in_batch > 0  # the positive's exclusion was exercised


def test_key_buffer_holds_the_demonstrations_drawn_as_the_rl_batch_draws():
    """B' and the pool are half demonstrations (rlpd_demo_fraction), so
    queries and positives come from demonstrations too; with no demos, all online."""
    online, demos, encoder, cfg = key_setup(n_online=12, n_demos=12, cl_episodes=4, cl_pool=8)
    rng, embed = np.random.default_rng(4), encoder_embed_fn(encoder)
    queries, positives = [], []
    for _ in range(30):
        keys = m.assign_keys(online, demos, embed, rng, cfg)
        assert (keys["batch_episodes"] < 0).sum() == 2
        queries += keys["query_episode"].tolist()
        positives += keys["positive_episode"].tolist()
    assert 0.3 < np.mean(np.array(queries) < 0) < 0.7 and 0.2 < np.mean(np.array(positives) < 0) < 0.8
    none = m.EpisodeReplay(50, 14, 2, 16)
    keys = m.assign_keys(online, none, embed, rng, cfg)
    assert (keys["query_episode"] >= 0).all() and (keys["positive_episode"] >= 0).all()


def test_draw_episodes_is_length_weighted_distinct_and_tops_up():
    is_demo = np.array([True, True, False, False, False])
    lengths = np.array([1.0, 3.0, 5.0, 5.0, 90.0])
    rng = np.random.default_rng(0)
    draws = np.array([m.draw_episodes(is_demo, lengths, 2, 0.5, rng) for _ in range(2000)])
    assert all(len(set(d)) == 2 and is_demo[d[0]] and not is_demo[d[1]] for d in draws)
    assert np.mean(draws[:, 0] == 1) == pytest.approx(0.75, abs=0.04)
    assert np.mean(draws[:, 1] == 4) == pytest.approx(0.9, abs=0.03)
    top_up = m.draw_episodes(is_demo, lengths, 4, 0.5, rng, exclude=np.array([0, 1]))
    assert sorted(top_up.tolist()) == [2, 3, 4]  # no demos left: only three episodes exist


def test_key_frames_hold_the_first_and_last_observation():
    rng = np.random.default_rng(0)
    f = m.key_frames(50, 8, rng)
    assert len(f) == 8 and f[0] == 0 and f[-1] == 49 and np.all(np.diff(f) > 0)
    assert m.key_frames(5, 8, rng).tolist() == [0, 1, 2, 3, 4]


def test_assign_keys_is_deterministic_and_needs_three_episodes():
    online, demos, encoder, cfg = key_setup(n_online=4, cl_batch=8, cl_negatives=3, cl_top_m=2)
    embed = encoder_embed_fn(encoder)
    k1 = m.assign_keys(online, demos, embed, np.random.default_rng(0), cfg)
    k2 = m.assign_keys(online, demos, embed, np.random.default_rng(0), cfg)
    assert all(np.array_equal(k1[k], k2[k]) for k in k1)
    two = m.EpisodeReplay(3, 14, 2, 16)
    for _ in range(2):
        two.add_episode(**random_episode(np.random.default_rng(1), 4))
    with pytest.raises(ValueError, match="three episodes"):
        m.assign_keys(two, demos, embed, np.random.default_rng(0), cfg)


def test_replay_state_round_trip():
    """What a Stage II checkpoint stores of the replay: a copy later additions leave alone."""
    rng = np.random.default_rng(14)
    buf, _ = filled_buffer(rng, 3, capacity=4)
    saved = buf.state_dict()
    buf.add_episode(**random_episode(rng, 7))
    assert len(saved["episodes"]) == 3 and saved["episode_ids"] == [0, 1, 2]
    restored = m.EpisodeReplay(4, 14, 2, 16)
    restored.load_state_dict(saved)
    restored.add_episode(**random_episode(rng, 7))
    assert restored.episode_ids == [0, 1, 2, 3] and len(saved["episodes"]) == 3


# ----------------------------------------------------------------------------
# SAC
# ----------------------------------------------------------------------------
def rollout_final_distance(policy, seed, n_episodes=20):
    env, dists = PointMass(seed), []
    for _ in range(n_episodes):
        obs, done = env.reset(), False
        while not done:
            obs, _, _, done = env.step(policy(obs))
        dists.append(np.linalg.norm(obs["proprio"]))
    return float(np.mean(dists))


def test_sac_solves_point_mass():
    cfg = replace(m.Config(), sac_hidden=(64, 64), sac_batch_size=64, sac_init_alpha=0.1)  # SAC from scratch: CURL's alpha
    agent = m.SACAgent(2, 2, cfg, encoder_factory=None, seed=0)
    env, rng = PointMass(0), np.random.default_rng(0)
    buf = m.EpisodeReplay(1000, 2, 2, None)
    steps, warmup, first_logs, logs = 0, 200, None, None
    while steps < 1500:  # long enough for the default critic
        obs, done = env.reset(), False
        rec = m.EpisodeRecorder(obs)
        while not done:
            a = rng.uniform(-1, 1, 2).astype(np.float32) if steps < warmup else agent.act(obs, False)
            obs, r, term, trunc = env.step(a)
            rec.add(a, r, term, obs)
            steps, done = steps + 1, term or trunc
            if len(buf) and steps >= warmup:
                logs = agent.update(buf.sample_transitions(cfg.sac_batch_size, rng))
                first_logs = first_logs or logs
        buf.add_episode(**rec.arrays())
    assert set(logs) == {"critic_loss", "actor_loss", "alpha_loss", "alpha"}
    assert all(np.isfinite(v) for v in logs.values())
    assert logs["alpha"] < first_logs["alpha"]  # entropy temperature adapts
    eval_rng = np.random.default_rng(99)
    random_dist = rollout_final_distance(lambda o: eval_rng.uniform(-1, 1, 2), seed=1234)
    trained_dist = rollout_final_distance(lambda o: agent.act(o, True), seed=1234)
    assert random_dist > 0.5
    assert trained_dist < 0.1


def encoder_agent(seed=0, vae=False, **overrides):
    cfg = replace(m.Config(), n_z=8, sac_hidden=(32, 32), cl_batch=16, cl_negatives=4, cl_top_m=2, **overrides)
    return m.SACAgent(14, 2, cfg, encoder_factory=lambda: TinyPointNet(8, vae=vae), seed=seed), cfg


def test_the_encoder_steps_at_its_own_rate_in_both_of_its_losses():
    agent, cfg = encoder_agent(sac_lr_encoder=1e-5)
    heads, encoder = agent.critic_opt.param_groups
    assert heads["lr"] == cfg.sac_lr_critic and encoder["lr"] == agent.cl_opt.param_groups[0]["lr"] == 1e-5
    assert [id(p) for p in encoder["params"]] == [id(p) for p in agent.encoder.parameters()]
    assert [id(p) for p in heads["params"]] == [id(p) for p in agent.critic.parameters()]


def test_actor_loss_never_reaches_encoder_but_critic_loss_does():
    rng = np.random.default_rng(14)
    buf, _ = filled_buffer(rng, 3)
    agent, _ = encoder_agent()
    t = agent._tensors(buf.sample_transitions(32, rng))
    critic_loss, z = agent.critic_loss(t)
    actor_loss, _ = agent.actor_loss(t["proprio"], z)
    actor_loss.backward(retain_graph=True)
    assert all(p.grad is None for p in agent.encoder.parameters())
    critic_loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.encoder.parameters())


def test_update_trains_infonce_and_keeps_key_encoder_an_ema():
    rng = np.random.default_rng(15)
    buf, _ = filled_buffer(rng, 6)
    agent, cfg = encoder_agent(sac_lr_encoder=1e-3)
    keys = m.assign_keys(buf, m.EpisodeReplay(5, 14, 2, 16), agent.key_embeddings, rng, cfg)
    batch = buf.sample_transitions(32, rng)
    losses = []
    for _ in range(40):
        key_old = [p.clone() for p in agent.encoder_target.parameters()]
        logs = agent.update(batch, keys)
        losses.append(logs["infonce_loss"])
        assert logs["grad_ratio"] == pytest.approx(logs["grad_rl"] / logs["grad_nce"])
    for k_new, k_old, p in zip(agent.encoder_target.parameters(), key_old, agent.encoder.parameters()):
        torch.testing.assert_close(k_new, cfg.cl_momentum * k_old + (1 - cfg.cl_momentum) * p)
    assert losses[-1] < 0.7 * losses[0]
    assert agent.n_updates == 40


def test_agent_is_deterministic_and_uses_mu_of_a_vae():
    rng = np.random.default_rng(16)
    buf, _ = filled_buffer(rng, 3)
    batch = buf.sample_transitions(16, rng)
    obs = {"proprio": batch["proprio"][0], "points": batch["points"][0]}
    runs = []
    for _ in range(2):
        agent, _ = encoder_agent(seed=3, vae=True)
        runs.append((agent.act(obs, False), agent.update(batch), agent.act(obs, True)))
    assert np.array_equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1]
    assert np.array_equal(runs[0][2], runs[1][2])
    assert np.all(np.abs(runs[0][0]) <= 1.0)
    agent, _ = encoder_agent(seed=3, vae=True)
    with torch.no_grad():
        z = agent._z(agent.encoder, torch.as_tensor(batch["points"][:2]))
        torch.testing.assert_close(z, agent.encoder(torch.as_tensor(batch["points"][:2]))[1])


def perturbed(net, seed, scale=0.3):
    """`net` with every parameter moved by seeded noise: told apart from the net it was copied from."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))
    return net


def test_critic_target_reads_q_prime_on_the_target_encoder_and_a_prime_on_the_online_one():
    """CURL's target with distinguishable encoders: a' ~ pi(. | s'^p, Phi(p')) of the online encoder,
    min Q'(s'^p, Phi_target(p'), a') of the target encoder; the online encoder embeds p for Q."""
    rng = np.random.default_rng(18)
    buf, _ = filled_buffer(rng, 3)
    agent, cfg = encoder_agent()
    perturbed(agent.encoder_target, 1)
    perturbed(agent.critic_target, 2)
    t = agent._tensors(buf.sample_transitions(8, rng))
    state = agent.generator.get_state()
    loss, _ = agent.critic_loss(t)
    agent.generator.set_state(state)
    with torch.no_grad():
        z2, z2_target = agent.encoder(t["next_points"]), agent.encoder_target(t["next_points"])
        assert (z2 - z2_target).abs().max() > 0.1  # the two encoders disagree
        a2, logp2 = agent.actor.sample(torch.cat([t["next_proprio"], z2], -1), agent.generator)
        q2 = torch.min(*agent.critic_target(torch.cat([t["next_proprio"], z2_target], -1), a2))
        y = t["rewards"] + cfg.sac_gamma * (1 - t["terminated"]) * (q2 - agent.alpha * logp2)
        q1, q2_online = agent.critic(torch.cat([t["proprio"], agent.encoder(t["points"])], -1), t["actions"])
        expected = ((q1 - y) ** 2).mean() + ((q2_online - y) ** 2).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_target_critic_moves_by_tau_toward_the_critic_after_an_update():
    """Polyak: Q' <- (1 - tau) Q' + tau Q, checked by hand after one update, from a target critic
    perturbed away from the critic (the two start equal, where the order cannot show)."""
    cfg = CFG.replace(sac_hidden=(16,), sac_tau=0.1)
    agent = m.SACAgent(3, 2, cfg, encoder_factory=None, seed=0)
    perturbed(agent.critic_target, 3)
    rng = np.random.default_rng(1)
    batch = {"proprio": rng.normal(size=(6, 3)), "actions": rng.uniform(-1, 1, (6, 2)), "rewards": rng.normal(size=6),
             "terminated": np.zeros(6), "next_proprio": rng.normal(size=(6, 3))}
    old = [p.detach().clone() for p in agent.critic_target.parameters()]
    agent.update(batch)
    for new, before, p in zip(agent.critic_target.parameters(), old, agent.critic.parameters()):
        assert (before - p).abs().max() > 0.05  # far apart: the two orders give different targets
        torch.testing.assert_close(new, 0.9 * before + 0.1 * p.detach(), rtol=0, atol=1e-6)


def test_key_embeddings_are_the_ema_key_encoders_not_the_online_ones():
    rng = np.random.default_rng(19)
    agent, _ = encoder_agent()
    perturbed(agent.encoder_target, 4)  # as after training: the key encoder lags the online one
    points = rng.normal(size=(5, 16, 3)).astype(np.float32)
    with torch.no_grad():
        key, online = (net(torch.as_tensor(points)).numpy() for net in (agent.encoder_target, agent.encoder))
    assert np.abs(key - online).max() > 0.1
    np.testing.assert_allclose(agent.key_embeddings(points, chunk=2), key, rtol=1e-6, atol=1e-6)


def test_critic_target_is_the_soft_bellman_backup_by_hand():
    cfg = CFG.replace(sac_hidden=(16,))
    agent = m.SACAgent(3, 2, cfg, encoder_factory=None, seed=0)
    rng = np.random.default_rng(0)
    batch = {"proprio": rng.normal(size=(5, 3)), "actions": rng.uniform(-1, 1, (5, 2)),
             "rewards": rng.normal(size=5), "terminated": np.array([0, 1, 0, 0, 1.0]),
             "next_proprio": rng.normal(size=(5, 3))}
    t = agent._tensors(batch)
    state = agent.generator.get_state()
    loss, _ = agent.critic_loss(t)
    agent.generator.set_state(state)
    with torch.no_grad():
        a2, logp2 = agent.actor.sample(t["next_proprio"], agent.generator)  # the same noise
        q1t, q2t = agent.critic_target(t["next_proprio"], a2)
        soft = torch.min(q1t, q2t) - agent.alpha * logp2  # min Q'(s', a') - alpha log pi(a' | s')
        y = t["rewards"] + cfg.sac_gamma * (1 - t["terminated"]) * soft
        q1, q2 = agent.critic(t["proprio"], t["actions"])
        expected = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
    assert abs(agent.alpha * logp2).max() > 1e-3  # the entropy term matters here
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)


# --------------------------------------------------------------------------------------------------
# 9. Stage I data, pre-training, reconstruction evaluation
# --------------------------------------------------------------------------------------------------
BAND = m.BandType(0.10, 0.02)


def tiny_data_cfg(cache_dir, **kw) -> m.Config:
    """Small camera, clouds, queries and model: every test here runs in about a second."""
    values = {"n_points": 32, "n_complete": 64, "n_medial": 16, "cam_width": 64, "cam_height": 64,
              "data_pairs_per_type": 4, "data_n_surface": 32, "data_n_near": 32,
              "data_n_uniform": 32, "encoder_widths": (16, 32), "hyper_hidden": 32,
              "siren_width": 16, "n_z": 16, "pretrain_batch": 2, "pretrain_log_every": 1,
              "pretrain_ckpt_every": 2, "eval_points": 32, "eval_samples": 2,
              "data_cache_dir": str(cache_dir), "workers": 1}
    values.update(kw)
    return m.Config(**values)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="module")
def data(cache):
    return m.load_or_generate_dataset(BAND, tiny_data_cfg(cache), log=None)


def quiet(message):
    """A log callback that drops the progress lines."""


def params(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def assert_same_params(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


# ------------------------------------------------------------------------------ 9. data set
@pytest.mark.parametrize("k", [-1, 0, 1])
def test_stretched_loop_has_the_requested_length(k):
    n = m.particle_count(BAND, m.Config(), 0.01)
    for s in (1.0, 1.37, 2.0):
        c, h = m.stretched_loop(BAND, n, s, 0.028, k)
        closed = np.vstack([c, c[:1]])[:, :2]
        length = np.linalg.norm(np.diff(closed, axis=0), axis=1).sum()  # independent x-y length
        assert length == pytest.approx(s * BAND.rest_length, rel=1e-8)
        assert h > 0


def test_dataset_shapes_and_geometry(data):
    cfg = tiny_data_cfg("unused")
    n, r = 4, BAND.r
    n_particles = m.particle_count(BAND, cfg, cfg.data_pole_radius[0])
    shapes = {"partial": (n, 32, 3), "complete": (n, 64, 3), "normals": (n, 64, 3),
              "complete_np": (n, 32, 3), "medial": (n, 16, 3), "near": (n, 32, 3),
              "uniform": (n, 32, 3), "box_lo": (n, 3), "box_hi": (n, 3),
              "centres": (n, n_particles, 3), "poles": (n, 2, 3), "twist": (n,), "stretch": (n,)}
    for key, shape in shapes.items():
        assert data[key].shape == shape, key
        assert np.isfinite(data[key]).all(), key
    for i in range(n):
        c = data["centres"][i]
        assert np.abs(tube_sdf(data["partial"][i], c, r)).max() < 1e-9  # camera sees the tube
        assert np.abs(tube_sdf(data["complete"][i], c, r)).max() < 1e-9
        np.testing.assert_allclose(tube_sdf(data["medial"][i], c, r), -r, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(data["normals"][i], axis=1), 1.0, atol=1e-12)
        # normals = SDF gradient (central differences of the exact SDF)
        p, eps = data["complete"][i], 1e-6
        grad = np.stack([(tube_sdf(p + e, c, r) - tube_sdf(p - e, c, r)) / (2 * eps)
                         for e in np.eye(3) * eps], axis=1)
        np.testing.assert_allclose(grad, data["normals"][i], atol=1e-4)
        # the FPS subset is made of complete-cloud points
        d = np.linalg.norm(data["complete_np"][i][:, None] - data["complete"][i][None], axis=2)
        assert d.min(axis=1).max() == 0.0
        lo, hi = data["box_lo"][i], data["box_hi"][i]
        assert (data["complete"][i] >= lo).all() and (data["complete"][i] <= hi).all()
        u = data["uniform"][i]
        n_frame = round(cfg.data_uniform_frame_fraction * cfg.data_n_uniform)
        assert (u[n_frame:] >= lo).all() and (u[n_frame:] <= hi).all()
        assert (np.abs(u) <= cfg.frame_half_size).all()  # frame centred at the origin
        # the stored stretch is the x-y length over the rest length, at most 2
        xy = c[:, :2]
        length = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1).sum()
        assert data["stretch"][i] == pytest.approx(length / BAND.rest_length, rel=1e-9)
        assert data["stretch"][i] <= cfg.data_max_stretch + 1e-6
        assert data["twist"][i] in (-1, 0, 1)
        assert (c[:, 2] >= r - 1e-9).all()  # nothing below the table


def test_near_queries_are_near_the_surface(cache):
    """Offsets N(0, sigma^2 I) from a surface point: on a nearly flat surface (tube radius and
    loop radius >> sigma) the distance to the surface is |normal component| ~ |N(0, sigma^2)|."""
    cfg = tiny_data_cfg(cache, data_near_sigma=0.002, data_n_near=4000)
    rng = np.random.default_rng(0)
    t = 2 * np.pi * np.arange(200) / 200
    c = np.stack([0.15 * np.cos(t), 0.15 * np.sin(t), 0 * t], 1)  # loop radius 15 cm
    complete, normals = m.complete_cloud(c, 0.1, 400, rng)  # tube radius 10 cm
    lo, hi = m.query_box(complete, cfg)
    q = m.sample_queries(complete, normals, lo, hi, cfg, rng)
    d = tube_sdf(q["near"], c, 0.1)
    assert np.abs(d).mean() == pytest.approx(0.002 * np.sqrt(2 / np.pi), rel=0.05)
    assert abs(d.mean()) < 0.1 * 0.002  # as often outside as inside
    assert (np.abs(q["uniform"]) <= cfg.frame_half_size).all()


def test_same_seed_same_arrays_and_other_seed_differs(cache):
    cfg = tiny_data_cfg(cache)
    a = m.generate_pairs(BAND, cfg, 2, seed=5)
    b = m.generate_pairs(BAND, cfg, 2, seed=5)
    c = m.generate_pairs(BAND, cfg, 2, seed=6)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["partial"], c["partial"])


def test_cache_loads_and_a_changed_field_regenerates(tmp_path, monkeypatch):
    calls = []
    real = m.generate_pairs

    def counting(*args, **kw):
        calls.append(1)
        return real(*args, **kw)

    monkeypatch.setattr(m, "generate_pairs", counting)
    cfg = tiny_data_cfg(tmp_path, data_pairs_per_type=2)
    first = m.load_or_generate_dataset(BAND, cfg, log=None)
    second = m.load_or_generate_dataset(BAND, cfg, log=None)
    assert len(calls) == 1  # loaded, not regenerated
    for k in first:
        np.testing.assert_array_equal(first[k], second[k])
    m.load_or_generate_dataset(BAND, cfg.replace(stage1_lr=1e-2, siren_width=8), log=None)
    assert len(calls) == 1  # training-only fields do not touch the data set
    m.load_or_generate_dataset(BAND, cfg.replace(data_near_sigma=0.004), log=None)
    assert len(calls) == 2
    m.load_or_generate_dataset(BAND, cfg.replace(cam_width=48), log=None)
    assert len(calls) == 3
    assert len(list(tmp_path.glob("*.npz"))) == 3
    # a corrupt cache file is regenerated, not trusted
    path = next(p for p in tmp_path.glob("*.npz") if m.dataset_cache_key(BAND, cfg, 2, 0)[1] in p.name)
    path.write_bytes(b"not an npz")
    again = m.load_or_generate_dataset(BAND, cfg, log=None)
    assert len(calls) == 4
    np.testing.assert_array_equal(again["partial"], first["partial"])


# ------------------------------------------------------------------------------ 10. pre-training
def test_make_batch_is_in_the_model_frame(data):
    cfg = tiny_data_cfg("unused")
    batch = m.make_batch(data, [1, 3], cfg, np.random.default_rng(0))
    assert set(batch) == set(m.STAGE1_BATCH_KEYS)
    s = cfg.frame_half_size
    torch.testing.assert_close(batch["partial"][1], torch.tensor(data["partial"][3] / s, dtype=torch.float32))
    torch.testing.assert_close(batch["medial"][0], torch.tensor(data["medial"][1] / s, dtype=torch.float32))
    assert batch["offsurface"].shape == (2, 64, 3) and batch["surface"].shape == (2, 32, 3)
    torch.testing.assert_close(batch["normals"].norm(dim=-1), torch.ones(2, 32))


def test_pretraining_reduces_the_loss_and_is_reproducible(cache, data, tmp_path):
    cfg = tiny_data_cfg(cache, stage1_lr=1e-3, pretrain_ckpt_every=100)
    m1, rec1 = m.pretrain(cfg, [BAND], tmp_path / "a", steps=40, seed=3, log=quiet)
    m2, rec2 = m.pretrain(cfg, [BAND], tmp_path / "b", steps=40, seed=3, log=quiet)
    assert_same_params(params(m1), params(m2))
    total = [r["total"] for r in rec1]
    assert [r["total"] for r in rec2] == total
    assert [r["step"] for r in rec1] == list(range(1, 41))
    assert np.mean(total[-5:]) < 0.8 * np.mean(total[:5])


def test_stage1_learning_rate_follows_the_cosine_schedule(cache, data, tmp_path, monkeypatch):
    cfg = tiny_data_cfg(cache, stage1_lr=1e-3)
    assert m.stage1_learning_rate(cfg, 0, 8) == 1e-3
    assert m.stage1_learning_rate(cfg, 4, 8) == pytest.approx(5e-4)
    assert m.stage1_learning_rate(cfg, 8, 8) == pytest.approx(0.0, abs=1e-12)
    assert m.stage1_learning_rate(cfg.replace(stage1_lr_schedule="constant"), 7, 8) == 1e-3
    real, seen = m.pretrain_step, []

    def recording_step(model, optimiser, *args, **kw):
        seen.append(optimiser.param_groups[0]["lr"])
        return real(model, optimiser, *args, **kw)

    monkeypatch.setattr(m, "pretrain_step", recording_step)
    m.pretrain(cfg, [BAND], tmp_path / "cos", steps=6, seed=0, log=quiet)  # the rate Adam used
    assert seen == pytest.approx([1e-3 * (1 + math.cos(math.pi * k / 6)) / 2 for k in range(6)])
    with pytest.raises(ValueError, match="stage1_lr_schedule must be one of"):
        m.pretrain(cfg.replace(stage1_lr_schedule="linear"), [BAND], tmp_path / "bad", steps=1, log=quiet)


def test_resumed_and_interrupted_training_equal_uninterrupted(cache, data, tmp_path, monkeypatch):
    cfg = tiny_data_cfg(cache, pretrain_log_every=4)  # records at steps 4 and 6
    ref, ref_rec = m.pretrain(cfg, [BAND], tmp_path / "ref", steps=6, seed=1, log=quiet)
    assert [r["step"] for r in ref_rec] == [4, 6]
    # at a constant rate the budget may grow: stopped after 3 steps, then continued to 6
    const = cfg.replace(stage1_lr_schedule="constant")
    ref_const, _ = m.pretrain(const, [BAND], tmp_path / "ref_const", steps=6, seed=1, log=quiet)
    m.pretrain(const, [BAND], tmp_path / "split", steps=3, seed=1, log=quiet)
    assert torch.load(tmp_path / "split" / m.CHECKPOINT_NAME, weights_only=True)["step"] == 3
    resumed, _ = m.pretrain(const, [BAND], tmp_path / "split", steps=6, seed=1, log=quiet)
    assert_same_params(params(ref_const), params(resumed))
    # the cosine rate of a 3-step run has ended: continuing it to 6 is refused
    m.pretrain(cfg, [BAND], tmp_path / "split_cos", steps=3, seed=1, log=quiet)
    with pytest.raises(ValueError, match="planned for 3 steps"):
        m.pretrain(cfg, [BAND], tmp_path / "split_cos", steps=6, seed=1, log=quiet)
    # Ctrl-C (a real SIGINT) during step 3: the step finishes, is checkpointed, training stops
    real, calls = m.pretrain_step, []

    def step_with_sigint(*args, **kw):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kw)

    monkeypatch.setattr(m, "pretrain_step", step_with_sigint)
    before = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN in a background job
    with pytest.raises(KeyboardInterrupt):
        m.pretrain(cfg, [BAND], tmp_path / "int", steps=6, seed=1, log=quiet)
    assert len(calls) == 3
    assert torch.load(tmp_path / "int" / m.CHECKPOINT_NAME, weights_only=True)["step"] == 3
    assert signal.getsignal(signal.SIGINT) is before  # handler restored
    monkeypatch.setattr(m, "pretrain_step", real)
    resumed, rec = m.pretrain(cfg, [BAND], tmp_path / "int", steps=6, seed=1, log=quiet)
    assert_same_params(params(ref), params(resumed))
    # the same records: the step-4 record averages steps 1-4 across the interruption
    assert [{k: v for k, v in r.items() if k not in ("elapsed_s", "it_per_s")} for r in rec] == \
        [{k: v for k, v in r.items() if k not in ("elapsed_s", "it_per_s")} for r in ref_rec]


def test_checkpoint_of_another_config_or_corrupt_raises_value_error(cache, data, tmp_path):
    cfg = tiny_data_cfg(cache, stage1_lr_schedule="constant")  # a budget that may grow on resume
    m.pretrain(cfg, [BAND], tmp_path, steps=2, seed=0, log=quiet)
    with pytest.raises(ValueError, match=r"different run.*siren_width: checkpoint 16, now 8"):
        m.pretrain(cfg.replace(siren_width=8), [BAND], tmp_path, steps=4, seed=0, log=quiet)
    with pytest.raises(ValueError, match="seed: checkpoint 0, now 1"):
        m.pretrain(cfg, [BAND], tmp_path, steps=4, seed=1, log=quiet)
    # output cadence and the step budget may change: this resumes
    m.pretrain(cfg.replace(pretrain_log_every=2), [BAND], tmp_path, steps=3, seed=0, log=quiet)
    path = tmp_path / m.CHECKPOINT_NAME
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])  # truncated
    with pytest.raises(ValueError, match="unreadable"):
        m.pretrain(cfg, [BAND], tmp_path, steps=4, seed=0, log=quiet)
    path.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ValueError, match="unreadable"):
        m.pretrain(cfg, [BAND], tmp_path, steps=4, seed=0, log=quiet)
    torch.save({"something": 1}, path)
    with pytest.raises(ValueError, match="not an"):
        m.pretrain(cfg, [BAND], tmp_path, steps=4, seed=0, log=quiet)


# ------------------------------------------------------------------------------ 11. evaluation
def test_copy_input_baseline_equals_direct_computation(data):
    cfg = tiny_data_cfg("unused", eval_points=16, n_complete=64)
    ev = m.evaluate_reconstruction(None, data, cfg, n_samples=0, seed=4)
    assert ev["n"] == 4
    for i in range(4):  # target: a random subset; the scored sets: FPS-reduced to 16 points
        perm = np.random.default_rng([4, i]).permutation(64)
        target, rest = data["complete"][i][perm[:16]], data["complete"][i][perm[16:]]
        perfect = rest[farthest_point_sampling(rest, 16)]
        copy = data["partial"][i][farthest_point_sampling(data["partial"][i], 16)]
        assert ev["copy_cd_each"][i] == chamfer_distance(copy, target)
        assert ev["copy_emd_each"][i] == earth_movers_distance(copy, target)
        assert ev["perfect_cd_each"][i] == chamfer_distance(perfect, target)  # the metric's resolution
        assert ev["perfect_emd_each"][i] == earth_movers_distance(perfect, target)
    assert 0 < ev["perfect_cd"] < ev["copy_cd"]  # a second sample of the truth beats the half seen
    assert ev["copy_cd"] == pytest.approx(np.mean(ev["copy_cd_each"]))
    # equal sizes without subsampling: the direct formulas on the stored arrays
    cfg = tiny_data_cfg("unused", eval_points=32)
    small = {"partial": data["partial"], "complete": data["complete_np"]}  # 32 points each
    ev = m.evaluate_reconstruction(None, small, cfg, n_samples=0)
    assert np.isnan(ev["perfect_cd"])  # no second disjoint sample of 32 in 32 points
    direct_cd = np.mean([chamfer_distance(p, c) for p, c in zip(data["partial"], data["complete_np"])])
    direct_emd = np.mean([earth_movers_distance(p, c) for p, c in zip(data["partial"], data["complete_np"])])
    assert ev["copy_cd"] == pytest.approx(direct_cd, rel=1e-12)
    assert ev["copy_emd"] == pytest.approx(direct_emd, rel=1e-12)
    assert 0 < ev["copy_cd"] < ev["copy_emd"] + 1e-12  # CD <= EMD for equal-size sets


def test_perfect_reconstruction_scores_zero(data, monkeypatch):
    """With an extractor returning the true complete cloud (normalised), CD = EMD = 0: the frame
    round trip, subsets and metric plumbing are right."""
    cfg = tiny_data_cfg("unused", eval_points=32)
    small = {"partial": data["partial"], "complete": data["complete_np"]}
    lookup = {m.normalise_frame(p, cfg.frame_center, cfg.frame_half_size).tobytes(): c
              for p, c in zip(data["partial"], data["complete_np"])}

    def oracle(model, partial, cfg_, n, rng):
        return m.normalise_frame(lookup[np.asarray(partial).tobytes()], cfg_.frame_center,
                                  cfg_.frame_half_size)

    monkeypatch.setattr(m, "extract_surface_points", oracle)
    ev = m.evaluate_reconstruction(object(), small, cfg, n_samples=0)
    assert ev["failed"] == 0
    assert ev["cd"] < 1e-12 and ev["emd"] < 1e-12
    assert ev["copy_cd"] > 1e-3  # the floor is far from perfect


def test_extraction_retries_with_more_candidates(data, monkeypatch):
    cfg = tiny_data_cfg("unused", eval_points=32)
    small = {"partial": data["partial"], "complete": data["complete_np"]}
    tried = []

    def needs_16x(model, partial, cfg_, n, rng):
        tried.append(cfg_.extract_candidates)
        if cfg_.extract_candidates < 16 * cfg.extract_candidates:
            raise ValueError("only 3 of ... candidates reached the observed zero level set")
        return np.asarray(partial)[:n]

    monkeypatch.setattr(m, "extract_surface_points", needs_16x)
    ev = m.evaluate_reconstruction(object(), small, cfg, n_samples=2)
    assert ev["failed"] == 0 and tried == [32, 128, 512] * 2
    np.testing.assert_allclose(ev["cd_each"], ev["copy_cd_each"], rtol=1e-12)  # it returned p
    ev = m.evaluate_reconstruction(object(), small, cfg.replace(eval_extract_attempts=2), n_samples=2)
    assert ev["failed"] == 2 and np.isnan(ev["cd"]) and np.isfinite(ev["copy_cd"])


def test_leave_one_out_table(cache, tmp_path):
    cfg = tiny_data_cfg(cache, data_pairs_per_type=2, eval_extract_attempts=1)
    types = [BAND, m.BandType(0.06, 0.01)]
    res = m.leave_one_out(cfg, band_types=types, steps=2, seed=0, out_dir=tmp_path, log=quiet)
    assert [r["band"] for r in res["rows"]] == ["ID10-CSD2", "ID6-CSD1"]
    lines = res["table"].strip().splitlines()
    assert lines[0].startswith("| held-out type | INR-DOM CD") and len(lines) == 2 + 2 + 1
    assert lines[-1].startswith("| **mean** |")
    mean_copy = np.mean([r["copy_cd"] for r in res["rows"]])
    assert f"{1e3 * mean_copy:.2f}" in lines[-1]
    assert json.loads(json.dumps(res["rows"], default=float))  # plain numbers, CLI-printable
    for b in types:  # each fold trained both variants on the other type only
        for variant in ("full", "noskel"):
            ck = torch.load(tmp_path / str(b) / variant / m.CHECKPOINT_NAME, weights_only=True)
            assert ck["band_types"] == [[o.d_id, o.d_csd] for o in types if o != b]
            assert ck["config"]["lambda_skel"] == (0.0 if variant == "noskel" else cfg.lambda_skel)


def test_leave_one_out_folds_are_keyed_by_the_stage1_config(cache, tmp_path):
    cfg = tiny_data_cfg(cache, data_pairs_per_type=2, eval_extract_attempts=1, loo_dir=str(tmp_path))
    types = [BAND, m.BandType(0.06, 0.01)]
    m.leave_one_out(cfg, types, held_out=[BAND], steps=2, seed=0, log=quiet)
    other = cfg.replace(stage1_lr_schedule="constant")  # another Stage I: its own folds, not refused
    m.leave_one_out(other, types, held_out=[BAND], steps=2, seed=0, log=quiet)
    for c in (cfg, other):
        folds = tmp_path / os.path.basename(m.stage1_dir(c.replace(pretrain_steps=2)))
        ck = torch.load(folds / str(BAND) / "full" / m.CHECKPOINT_NAME, weights_only=True)
        assert ck["config"]["stage1_lr_schedule"] == c.stage1_lr_schedule
    assert len(list(tmp_path.glob("stage1-*"))) == 2


def test_leave_one_out_in_two_worker_processes_matches_one(cache, tmp_path):
    cfg = tiny_data_cfg(cache, data_pairs_per_type=2, eval_extract_attempts=1)
    types = [BAND, m.BandType(0.06, 0.01)]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in a worker: the same arithmetic, so the same numbers
    try:
        one = m.leave_one_out(cfg, types, steps=2, seed=0, out_dir=tmp_path / "one", log=quiet)
    finally:
        torch.set_num_threads(threads)
    two = m.leave_one_out(cfg, types, steps=2, seed=0, out_dir=tmp_path / "two", workers=2, log=quiet)
    for a, b in zip(one["rows"], two["rows"], strict=True):
        assert a.keys() == b.keys()
        for k in a:
            if k != "seconds":
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    for b in types:  # each worker logged its training to its own run directory
        assert "[stage1] step 2/2" in (tmp_path / "two" / str(b) / "noskel" / "log.txt").read_text()


def test_loo_table_means_by_hand():
    rows = [{"band": "A", "cd": 0.001, "emd": 0.002, "noskel_cd": 0.003, "noskel_emd": 0.004,
             "copy_cd": 0.005, "copy_emd": 0.006, "perfect_cd": 0.0005, "perfect_emd": 0.001,
             "failed": 0, "noskel_failed": 1},
            {"band": "B", "cd": 0.003, "emd": 0.004, "noskel_cd": float("nan"), "noskel_emd": float("nan"),
             "copy_cd": 0.007, "copy_emd": 0.008, "perfect_cd": 0.0015, "perfect_emd": 0.002,
             "failed": 0, "noskel_failed": 4}]
    table = m.loo_table_markdown(rows)
    assert "| A | 1.00 | 2.00 | 3.00 (1 failed) | 4.00 (1 failed) | 5.00 | 6.00 | 0.50 | 1.00 |" in table
    assert "| B | 3.00 | 4.00 | n/a (4 failed) | n/a (4 failed) | 7.00 | 8.00 | 1.50 | 2.00 |" in table
    assert "| **mean** | 2.00 | 3.00 | 3.00 | 4.00 | 6.00 | 7.00 | 1.00 | 1.50 |" in table


def test_config_replace_rejects_unknown_fields():
    with pytest.raises(ValueError, match="unknown config field"):
        m.Config().replace(no_such_field=1)
    assert m.Config.paper().data_pairs_per_type == 10_000
    assert m.Config.paper().siren_width == 128 and m.Config.paper().n_points == 1024


def _ring_on_rim(rounded: bool):
    """An ID6-CSD1 ring whose leftmost particle rests on a cylinder's top with its centre half a
    radius past the edge; returns the sim and that particle's index."""
    cfg = m.Config()
    band = m.BandType(0.06, 0.01)
    n = m.particle_count(band, cfg)
    cyl_r, top, r = 0.03, 0.03, band.r
    ring = m.circle_centres(band, n)
    i = int(np.argmin(ring[:, 0]))
    ring[:, 0] += cyl_r + 0.5 * r - ring[i, 0]  # centre 0.5 r outside the footprint
    cyl = m.Obstacle("cylinder", (0.0, 0.0), radius=cyl_r, z_top=top, rounded_rim=rounded)
    d = cyl.footprint_distance(ring)
    z = np.where(d < r, top + r, r)  # overlapping particles rest on the top
    return m.BandSim(band, [cyl], cfg, centres=np.column_stack([ring, z])), i, cyl


def test_rounded_rim_tips_off_a_particle_past_its_edge():
    for rounded in (False, True):
        sim, i, cyl = _ring_on_rim(rounded)
        for _ in range(40):
            sim.physics_step()
        d = cyl.footprint_distance(sim.xy()[i:i + 1])[0]
        if rounded:  # tipped off: LOW on the table and pushed out of the footprint
            assert not sim.high[i, 0] and abs(sim.z[i] - sim.r) < 1e-12
            assert d > sim.r - 2e-3
        else:  # a square edge keeps holding it (hysteresis)
            assert sim.high[i, 0] and abs(sim.z[i] - (cyl.z_top + sim.r)) < 1e-12
            assert d < sim.r


def test_installation_expert_seats_the_ring_and_random_actions_do_not():
    cfg, r = m.Config(), expert_episode("installation")
    assert r["success"] and r["encircles"] and r["seated"] == 1.0 and r["truncation"] is None
    assert r["cd"] <= cfg.delta_installation and r["steps"] < 100
    env = m.make_env("installation", cfg)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    cds = []
    for _ in range(100):
        _, _, term, trunc, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        cds.append(info["cd"])
        if term or trunc:
            break
    assert not info["encircles"] and min(cds) > 3 * cfg.delta_installation


# --------------------------------------------------------------------------------------------------
# 13. The end-to-end pipeline
# --------------------------------------------------------------------------------------------------

_SMOKE_DATA: dict = {}  # one data cache for every smoke run of the session (keyed by its config)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    yield
    torch.set_num_threads(1)  # m.main() sets one thread per core; the next test runs serial again


@pytest.fixture(scope="session", autouse=True)
def _smoke_data_dir(tmp_path_factory):
    _SMOKE_DATA["dir"] = tmp_path_factory.mktemp("smoke-data")


def smoke_cfg(**kw):
    return m.Config().replace(**{**m.SMOKE, "data_cache_dir": str(_SMOKE_DATA["dir"]),
                                 "demo_cache_dir": str(_SMOKE_DATA["dir"] / "demos"), **kw})


def short_cfg(**kw):
    """The smoke config with 20-step episodes and one test episode: its expert cannot succeed (quick_demos)."""
    return smoke_cfg(**{"max_episode_steps": 20, "ft_eval_episodes": 1, **kw})


@pytest.fixture
def shared_expert_states(monkeypatch, tmp_path_factory):
    """m.expert_states, each (task, config, episodes) rolled out once a session: figures and probe read the same."""
    real, cache = m.expert_states, _SMOKE_DATA.setdefault("states", {})

    def cached(task, cfg, episodes):
        key = (task, episodes, repr(cfg.replace(fig_dir="")))
        if key not in cache:
            cache[key] = real(task, cfg, episodes)
        return cache[key]
    monkeypatch.setattr(m, "expert_states", cached)
    return cached


@pytest.fixture
def quick_demos(monkeypatch):
    """For fine-tuning tests whose episodes are too short for an expert's success: the successful expert
    episodes of the smoke config (80 steps), collected once a session, as fine_tune's demonstrations."""
    real = m.load_or_collect_demos

    def load(task, cfg, log=print):
        return real(task, smoke_cfg(ft_demos=2), log)[: cfg.ft_demos]
    monkeypatch.setattr(m, "load_or_collect_demos", load)
    return load


@pytest.mark.parametrize("task", m.TASKS)
def test_smoke_pipeline_end_to_end(task, tmp_path, monkeypatch, quick_demos):
    monkeypatch.chdir(tmp_path)  # runs/ of the pipeline lands in the temporary directory
    cfg = short_cfg(max_episode_steps=30)
    result = m.run_pipeline(task, cfg, "none", str(tmp_path / "run"), resume=False, log=lambda s: None)
    assert set(result) >= {"success", "return", "length"} and 0.0 <= result["success"] <= 1.0
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert lines and all(np.isfinite(json.loads(line)["return"]) for line in lines)
    assert "infonce_loss" in json.loads(lines[-1])  # the contrastive term ran
    assert (tmp_path / "run" / "checkpoint.pt").exists()


def fake_demo_job(job):
    """An 'expert episode' whose arrays carry its seed, failing on every third seed."""
    seed = job[2]
    e = {k: np.full((4 if k in ("actions", "rewards", "terminated") else 5, 2), float(seed), np.float32)
         for k in m.DEMO_KEYS}
    e["terminated"] = np.zeros(4, dtype=bool)
    return e, seed % 3 != 0


def test_demonstrations_keep_the_successes_count_the_failures_and_are_cached(tmp_path, monkeypatch):
    cfg = CFG.replace(ft_demos=4, ft_demo_seed=9, demo_cache_dir=str(tmp_path))
    monkeypatch.setattr(m, "_demo_job", fake_demo_job)
    logs = []
    demos = m.load_or_collect_demos("sealing", cfg, logs.append)
    assert [d["actions"][0, 0] for d in demos] == [10, 11, 13, 14]  # seeds 9 and 12 failed
    assert "(seeds 9..14, 2 failed and skipped)" in logs[-1]
    more = m.load_or_collect_demos("sealing", cfg.replace(ft_demos=6), logs.append)  # the cache extended
    assert [d["actions"][0, 0] for d in more] == [10, 11, 13, 14, 16, 17] and "3 failed" in logs[-1]
    monkeypatch.setattr(m, "_demo_job", None)  # cached: nothing is collected again
    again = m.load_or_collect_demos("sealing", cfg, logs.append)
    assert len(again) == 4 and all(np.array_equal(a[k], b[k]) for a, b in zip(demos, again) for k in m.DEMO_KEYS)
    assert again[0]["terminated"].dtype == bool
    assert m.demo_path("sealing", cfg) != m.demo_path("sealing", cfg.replace(ft_demo_seed=10))
    assert m.demo_path("sealing", cfg) != m.demo_path("installation", cfg)
    assert m.demo_path("sealing", cfg) == m.demo_path("sealing", cfg.replace(ft_demos=9, sac_lr_actor=1.0, workers=3))


def test_real_demonstrations_are_expert_successes_alike_for_any_workers(tmp_path):
    cfg = smoke_cfg(ft_demos=2)  # one worker: the session's cache, which quick_demos also reads
    one = m.load_or_collect_demos("installation", cfg, lambda s: None)
    two = m.load_or_collect_demos("installation", cfg.replace(demo_cache_dir=str(tmp_path / "two"), workers=2),
                                  lambda s: None)
    for a, b in zip(one, two):
        assert all(np.array_equal(a[k], b[k]) for k in m.DEMO_KEYS)
    for d in one:  # a success: it ended terminated with Eq. (5)'s bonus
        assert d["terminated"][-1] and not d["terminated"][:-1].any() and d["rewards"][-1] > 0
        assert d["points"].shape == (len(d["actions"]) + 1, cfg.n_points, 3)
        assert d["state"].shape == (len(d["actions"]) + 1, 3 * cfg.privileged_nodes + 2)


def linear_demos(rng, n=8, length=20, proprio_dim=3):
    """A replay of 'demonstrations' whose actions are a fixed tanh-linear function of s^p, s^p's first
    entry the time fraction, and a reward of 1 at the last, terminal step."""
    buf = m.EpisodeReplay(n, proprio_dim, 2, None)
    w = np.array([[0.8, -0.4], [0.3, 0.6], [-0.5, 0.2]])
    for _ in range(n):
        s = rng.normal(size=(length + 1, proprio_dim)).astype(np.float32)
        s[:, 0] = np.arange(length + 1) / length
        buf.add_episode(proprio=s, actions=np.tanh(s[:-1] @ w), rewards=np.eye(length)[-1],
                        terminated=np.eye(length, dtype=bool)[-1])
    return buf


def clone_batches(agent, demos, rng, steps, batch=64):
    """`steps` clone steps on random batches of the demos' fixed features; the last step's logs."""
    f = agent.demo_features(demos)
    for _ in range(steps):
        idx = torch.as_tensor(rng.integers(len(f["actions"]), size=batch))
        logs = agent.clone_step({k: v[idx] for k, v in f.items()})
    return logs


def test_cloned_start_learns_the_demo_actions_and_its_critic_their_monte_carlo_returns():
    cfg = CFG.replace(sac_hidden=(32, 32), sac_gamma=0.9)
    agent = m.SACAgent(3, 2, cfg, None, seed=0)
    demos, rng = linear_demos(np.random.default_rng(0)), np.random.default_rng(1)
    f = agent.demo_features(demos)
    t = torch.arange(20, dtype=torch.float32)
    torch.testing.assert_close(f["returns"][:20], 0.9 ** (19 - t))  # G_t by hand: the reward at t = 19
    first = clone_batches(agent, demos, rng, 1)
    logs = clone_batches(agent, demos, rng, 600)
    assert logs["bc_loss"] < 0.05 * first["bc_loss"] and logs["critic_loss"] < 0.05 * first["critic_loss"]
    with torch.no_grad():
        q = torch.min(*agent.critic(f["x"], f["actions"]))
    assert (q - f["returns"]).abs().mean() < 0.05  # no bootstrap: Q(x, a_demo) is the demos' return


def test_demo_features_are_the_online_encoders_z_beside_s_p_and_cloning_leaves_the_encoder():
    """Online and key encoders made different: the features carry the online one's z of each observation
    (x' the next one's), and clone steps move actor and critic, never an encoder (Sec. III-C)."""
    rng = np.random.default_rng(20)
    buf, episodes = filled_buffer(rng, 3)
    agent, _ = encoder_agent()
    with torch.no_grad():
        for p in agent.encoder_target.parameters():
            p.add_(1.0)
    f = agent.demo_features(buf)
    e = episodes[1]
    row = len(episodes[0]["actions"]) + 2  # episode 1, step 2
    with torch.no_grad():
        z = agent.encoder(torch.as_tensor(e["points"][2:4], dtype=torch.float32))
    assert torch.allclose(f["x"][row], torch.cat([torch.as_tensor(e["proprio"][2]), z[0]]), atol=1e-6)
    assert torch.allclose(f["next_x"][row], torch.cat([torch.as_tensor(e["proprio"][3]), z[1]]), atol=1e-6)
    assert torch.equal(f["actions"][row], torch.as_tensor(e["actions"][2]))
    before = {name: [p.detach().clone() for p in net.parameters()] for name, net in
              (("encoder", agent.encoder), ("encoder_target", agent.encoder_target), ("actor", agent.actor),
               ("critic", agent.critic))}
    clone_batches(agent, buf, rng, 2, batch=8)
    changed = {name: any(not torch.equal(a, b) for a, b in zip(old, getattr(agent, name).parameters()))
               for name, old in before.items()}
    assert changed == {"encoder": False, "encoder_target": False, "actor": True, "critic": True}


def test_bc_and_privileged_rows_run_end_to_end(tmp_path, quick_demos):
    cfg = smoke_cfg(max_episode_steps=20, ft_steps=30, ft_demos=2, ft_eval_episodes=1)
    state = m.PointNetVAE(cfg).state_dict()
    bc = m.fine_tune("installation", cfg, "bc", str(tmp_path / "bc"), encoder_state=state, log=lambda s: None)
    assert bc["steps"] == 0 and bc["updates"] == 0 and not (tmp_path / "bc" / "metrics.jsonl").exists()
    ckpt = torch.load(tmp_path / "bc" / "checkpoint.pt", weights_only=False)
    kept = ckpt["agent"]["modules"]["encoder"]
    assert all(torch.equal(kept[f"phi.{k}"], v) for k, v in state.items())  # Stage I's: the critic's to train
    assert (tmp_path / "bc" / "test_episode.png").exists()
    logs = []
    run = m.fine_tune("installation", cfg, "privileged", str(tmp_path / "p"), log=logs.append)
    ckpt = torch.load(tmp_path / "p" / "checkpoint.pt", weights_only=False)
    assert "encoder" not in ckpt["agent"]["modules"] and run["steps"] == 30
    first = ckpt["agent"]["modules"]["actor"]["net.0.weight"]
    assert first.shape[1] == m.PROPRIO_DIM + 3 * cfg.privileged_nodes + 2  # s^p and the true state
    assert any("behaviour-cloned start: 4 steps on 2 demonstrations" in line for line in logs)


def test_the_bc_row_is_inr_doms_start_bit_for_bit(tmp_path, monkeypatch, quick_demos):
    """INR-DOM minus bc is what RL adds only if bc's networks are INR-DOM's at its first online step."""
    cfg = smoke_cfg(max_episode_steps=20, ft_steps=30, ft_demos=2, ft_eval_episodes=1)
    state = m.PointNetVAE(cfg).state_dict()
    m.fine_tune("installation", cfg, "bc", str(tmp_path / "bc"), encoder_state=state, log=lambda s: None)

    def interrupted(self, action):
        raise KeyboardInterrupt
    monkeypatch.setattr(m.BandTaskEnv, "step", interrupted)  # INR-DOM saves its start and stops
    with pytest.raises(KeyboardInterrupt):
        m.fine_tune("installation", cfg, "none", str(tmp_path / "none"), encoder_state=state, log=lambda s: None)
    bc, none = (torch.load(tmp_path / run / "checkpoint.pt", weights_only=False)["agent"]["modules"]
                for run in ("bc", "none"))
    assert none["actor"]["net.0.weight"].shape == bc["actor"]["net.0.weight"].shape
    for net in ("actor", "critic", "critic_target", "encoder"):
        assert all(torch.equal(bc[net][k], v) for k, v in none[net].items()), net


def test_training_episodes_log_whether_they_grasped_the_band(tmp_path, monkeypatch, quick_demos):
    """By an agent that acts as the expert does (it grasps within 20 steps) and one that closes its jaws
    on nothing: closed jaws are no grasp."""
    cfg = short_cfg(ft_steps=40, ft_demos=2, ft_bc_steps=0, ft_warmup=0)
    made, real = [], m.make_env
    monkeypatch.setattr(m, "make_env", lambda *a, **k: made.append(real(*a, **k)) or made[-1])
    for grasps in (True, False):
        experts = {}

        def act(agent, obs, deterministic, grasps=grasps, experts=experts):
            env = made[0]  # fine_tune's training env
            if not grasps:
                return np.array([0.0, 0.0, 0.0, 1.0], np.float32)
            if env.t == 0:  # a new episode: a fresh expert
                experts["now"] = m.expert_policy(env)
            return experts["now"](obs)
        monkeypatch.setattr(m.SACAgent, "act", act)
        made.clear()
        run = tmp_path / str(grasps)
        m.fine_tune("installation", cfg, "no-contrastive", str(run), encoder_state=m.PointNetVAE(cfg).state_dict(),
                    log=lambda s: None)
        lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        assert [x["grasped"] for x in lines] == [grasps, grasps]


class _FirstUpdate(Exception):
    """Raised by the recording update below: the batch is seen, the run need go no further."""


def test_fine_tuning_batches_take_their_demo_rows_from_the_demonstrations(tmp_path, monkeypatch, quick_demos):
    """fine_tune's RLPD batch with buffers of different contents: the rows marked demo (the BC term's)
    hold the scripted expert's actions, the others the warm-up's uniform draws (rng seeded by cfg.seed)."""
    cfg = smoke_cfg(max_episode_steps=4, ft_steps=5, ft_warmup=4, ft_demos=1, ft_bc_steps=0, sac_batch_size=16)
    seen = []

    def recording(agent, batch, keys=None):
        seen.append(batch)
        raise _FirstUpdate
    monkeypatch.setattr(m.SACAgent, "update", recording)
    with pytest.raises(_FirstUpdate):  # the first update: after the one warm-up episode
        m.fine_tune("installation", cfg, "no-contrastive", str(tmp_path), log=lambda s: None,
                    encoder_state=m.PointNetVAE(cfg).state_dict())
    rng = np.random.default_rng(cfg.seed)
    warm_up = {tuple(rng.uniform(-1, 1, 4).astype(np.float32)) for _ in range(4)}
    expert = {tuple(a) for a in quick_demos("installation", cfg)[0]["actions"]}
    batch = seen[0]
    demo = batch["demo"] == 1
    assert demo.sum() == round(cfg.rlpd_demo_fraction * 16) and 0 < demo.sum() < 16
    demo_rows, online_rows = ({tuple(a) for a in batch["actions"][rows]} for rows in (demo, ~demo))
    assert demo_rows <= expert and not demo_rows & warm_up  # the BC term clones the expert ...
    assert online_rows <= warm_up  # ... and the other rows are the online episode's


def test_progress_lines_rate_eta_and_final_average(monkeypatch):
    clock = iter([0.0, 5.0, 10.0, 20.0, 30.0, 30.0, 30.0])  # one reading per __init__ and per call
    monkeypatch.setattr(m.time, "perf_counter", lambda: next(clock))
    lines = []
    p = m.Progress(total=100, every=10.0, log=lines.append)
    p(10, loss=1.5)  # t = 5: too soon, nothing
    p(20, loss=1.25)  # t = 10: 20 steps in 10 s
    p(60, loss=1.0)  # t = 20: 40 steps in 10 s, 40 left
    p(100, force=True, loss=0.5)  # t = 30: the final line averages the whole run
    assert lines == ["step 20/100 | 2.0/s | ETA 0.7 min | loss 1.25",
                     "step 60/100 | 4.0/s | ETA 0.2 min | loss 1",
                     "step 100/100 | 3.3/s | ETA 0.0 min | loss 0.5"]
    done = m.Progress(total=100, every=10.0, log=lines.append, start=100)
    done(100, force=True)  # a finished run resumed: nothing to report
    assert len(lines) == 3


def test_fixed_seed_gives_identical_metrics_twice(tmp_path, monkeypatch, quick_demos):
    monkeypatch.chdir(tmp_path)
    cfg = short_cfg(ft_steps=40)
    runs = []
    for name in ("a", "b"):
        m.run_pipeline("installation", cfg, "none", str(tmp_path / name), resume=False,
                       log=lambda s: None)
        runs.append((tmp_path / name / "metrics.jsonl").read_text())
    assert runs[0] == runs[1]


def test_ablations_and_bad_budgets_give_clear_errors(tmp_path, capsys):
    cfg = smoke_cfg()
    with pytest.raises(ValueError, match="unknown ablation"):
        m.fine_tune("sealing", cfg, "no-skill", str(tmp_path / "x"))
    with pytest.raises(ValueError, match="ft_steps"):
        m.fine_tune("sealing", cfg.replace(ft_steps=0), "no-pretrain", str(tmp_path / "x"))
    assert m.main(["--task", "sealing", "--set", "ft_steps=-5"]) == 2  # before any stage starts
    assert "ft_steps must be >= 1, got -5" in capsys.readouterr().err
    assert m.main(["--stage", "pretrain", "--set", "data_pairs_per_type=0"]) == 2
    assert "data_pairs_per_type must be >= 1" in capsys.readouterr().err
    assert m.main(["--experiment", "recon", "--set", "workers=-1"]) == 2
    assert "workers must be >= 0" in capsys.readouterr().err
    assert m.main(["--task", "sealing", "--expert", "1", "--set", "seal_arc=0.5"]) == 2  # impossible start
    with pytest.raises(SystemExit):
        m.main(["--task", "sealing", "--ablation", "no-skill"])


def test_kill_stops_a_run_as_ctrl_c_does(monkeypatch, capsys):
    """SIGTERM in a run is the KeyboardInterrupt every stage saves its checkpoint on; Stage I defers it."""
    def killed_run(*args, **kw):
        signal.raise_signal(signal.SIGTERM)
        raise AssertionError("SIGTERM did not stop the run")

    def unmapped(signum, frame):  # stands in for the default, which would end the test process
        raise RuntimeError("main did not map SIGTERM")

    monkeypatch.setattr(m, "run_pipeline", killed_run)
    before = signal.signal(signal.SIGTERM, unmapped)
    try:
        assert m.main(["--task", "sealing"]) == 130
        assert "interrupted" in capsys.readouterr().err
        assert signal.getsignal(signal.SIGTERM) is unmapped  # restored
    finally:
        signal.signal(signal.SIGTERM, before)
    with m._DeferredInterrupt() as interrupt:  # as in pretrain: the step ends, then it saves
        m._terminate_as_interrupt(signal.SIGTERM, None)
        assert interrupt.pending
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a job started in the background: its workers
    try:  # still stop on the SIGINT the parent forwards
        m._pool_init(None)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)
        m._POOL_STOP = None
    monkeypatch.setattr(signal, "getsignal", lambda s: signal.SIG_IGN)  # a job started in the background
    with pytest.raises(KeyboardInterrupt):
        m._terminate_as_interrupt(signal.SIGTERM, None)


def test_fine_tune_checks_the_fields_its_helpers_take_as_given(tmp_path):
    """ema_update, info_nce, EpisodeReplay and sample_mixed do not check these: fine_tune does, before it starts."""
    for field, value in (("sac_tau", -0.1), ("cl_momentum", 1.5), ("rlpd_demo_fraction", 2.0), ("cl_tau", 0.0),
                         ("sac_batch_size", 0), ("replay_capacity_episodes", 0)):
        with pytest.raises(ValueError, match=field):
            m.fine_tune("sealing", smoke_cfg().replace(**{field: value}), "no-pretrain", str(tmp_path / "x"))
    assert not (tmp_path / "x").exists()


def test_checkpoint_from_another_config_or_corrupt_is_a_clear_error(tmp_path):
    cfg = short_cfg(ft_steps=20, ft_demos=0)
    m.fine_tune("sealing", cfg, "no-pretrain", str(tmp_path / "run"), log=lambda s: None)
    path = str(tmp_path / "run" / "checkpoint.pt")
    m.load_checkpoint(path, cfg.replace(sac_gamma=0.9, sac_lr_actor=1e-4), kind="stage2-sealing-no-pretrain")
    with pytest.raises(ValueError, match="sac_hidden"):  # hyperparameters may change, the networks' shapes not
        m.load_checkpoint(path, cfg.replace(sac_hidden=(8,)), kind="stage2-sealing-no-pretrain")
    # -p trains no Stage I: fields only Stage I reads do not refuse its checkpoint, but they do
    # refuse a run fine-tuned from a Stage I encoder (another Stage I, another encoder)
    stage1_change = cfg.replace(pretrain_steps=7, stage1_lr_schedule="constant", siren_width=8)
    m.load_checkpoint(path, stage1_change, kind="stage2-sealing-no-pretrain")
    with pytest.raises(ValueError, match="another config"):  # the encoder's own fields still count
        m.load_checkpoint(path, cfg.replace(n_z=8), kind="stage2-sealing-no-pretrain")
    state = torch.load(path, weights_only=False)
    torch.save({**state, "kind": "stage2-sealing-none"}, tmp_path / "full.pt")
    with pytest.raises(ValueError, match="pretrain_steps"):
        m.load_checkpoint(str(tmp_path / "full.pt"), stage1_change, kind="stage2-sealing-none")
    # a field the Config no longer has is read by no one: an older run's checkpoint still loads
    torch.save({**state, "config": {**state["config"], "retired_field": 1}}, tmp_path / "older.pt")
    m.load_checkpoint(str(tmp_path / "older.pt"), cfg, kind="stage2-sealing-no-pretrain")
    # how Stage I reports and is scored is not part of the encoder: such a checkpoint still loads
    m.load_checkpoint(path, cfg.replace(pretrain_log_every=3, eval_dense_factor=2),
                      kind="stage2-sealing-no-pretrain")
    assert m.stage1_dir(cfg) == m.stage1_dir(cfg.replace(pretrain_log_every=3, eval_points=8))
    assert m.stage1_dir(cfg) != m.stage1_dir(cfg.replace(pretrain_steps=7))
    with pytest.raises(ValueError, match="another config"):
        m.fine_tune("sealing", cfg.replace(ft_demo_seed=7), "no-pretrain", str(tmp_path / "run"),
                    resume=True, log=lambda s: None)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        m.load_checkpoint(str(tmp_path / "bad.pt"), cfg, kind="stage2-sealing-no-pretrain")
    with pytest.raises(ValueError, match=r"unreadable as an inr-dom-stage1-checkpoint-v1 checkpoint \(corrupt, or of another kind\): UnpicklingError: [^\n]*$"):
        m.load_checkpoint(path, cfg, m.STAGE1_KIND)  # a Stage II file: one line, not torch's weights_only essay


def test_resume_continues_from_the_checkpoint(tmp_path, quick_demos):
    cfg = short_cfg(checkpoint_every_episodes=1, ft_steps=60)
    logs = []
    m.fine_tune("sealing", cfg.replace(ft_steps=40), "no-pretrain", str(tmp_path / "run"),
                log=logs.append)
    resumed = m.fine_tune("sealing", cfg, "no-pretrain", str(tmp_path / "run"), resume=True,
                          log=logs.append)
    assert any("resumed from" in line and "step 40" in line for line in logs)
    assert resumed["steps"] == cfg.ft_steps


def _slow_or_interrupted_job(job):  # for the test below: module level, so workers can import it
    path, kind = job
    if kind == "interrupt":  # once the slow job runs (workers import this module at their own pace)
        started = Path(path).parent / "1.started"
        deadline = time.monotonic() + 60.0
        while not started.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        raise KeyboardInterrupt  # as a training does after saving its checkpoint on Ctrl-C
    if kind == "slow":
        Path(path + ".started").write_text("")
        time.sleep(1.0)
    Path(path).write_text("ran")
    return path


def test_parallel_map_ctrl_c_lets_running_jobs_finish_and_starts_no_other(tmp_path):
    # job 0 is interrupted while job 1 runs: the parent hears of it first (results come in order)
    jobs = [(str(tmp_path / "0"), "interrupt"), (str(tmp_path / "1"), "slow"),
            (str(tmp_path / "2"), "quick"), (str(tmp_path / "3"), "quick")]
    with pytest.raises(KeyboardInterrupt):  # not a hang: the job's interrupt reaches the parent
        list(m.parallel_map(_slow_or_interrupted_job, jobs, workers=2))
    assert (tmp_path / "1").exists()  # the running job was not killed: it finished
    assert not (tmp_path / "2").exists() and not (tmp_path / "3").exists()  # no job started after


def test_table1_experiment_runs_and_resumes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = smoke_cfg(ft_steps=30, ft_eval_episodes=1, max_episode_steps=15, ft_demos=0)  # short cells: RL only
    root, logs, variants = str(tmp_path / "table1"), [], ("none", "no-pretrain")  # a reference row runs as any cell

    def table1(log, workers=1, c=cfg):
        return m.experiment_table1(c, seeds=(0, 1), tasks=("installation",), variants=variants, workers=workers,
                                   root=root, log=log)
    first = table1(logs.append, workers=2)
    # Stage I of each training seed, seed 1's in a worker before any cell: the cells reuse it
    assert logs[0] == f"[table1] Stage I of seed 0, 1 ({cfg.pretrain_steps} steps each; reused when cached)"
    assert "[table1] Stage I of seed 1 ready" in logs
    assert "[stage1] step" in (tmp_path / m.stage1_dir(cfg.replace(seed=1)) / "log.txt").read_text()
    assert "[stage1] step" not in (tmp_path / "table1" / "installation-none-s1" / "log.txt").read_text()  # loaded
    cells = [line for line in logs if line.startswith(("[table1] 1/4", "[table1] 4/4"))]
    assert re.search(r"seed 0: success \d\.\d\d \| 3 cells to train, ETA \d+ min$", cells[0])
    assert cells[1].endswith("0 cells to train, ETA 0 min")
    assert first["table"].count("\n") == 3 and first["cd_table"].count("\n") == 3  # header, rule, two variants
    assert set(first["cells"]) == {f"{a}/installation" for a in variants}
    assert all(0 <= v[0] <= 100 for v in first["cells"].values()) and all(v[0] > 0 for v in first["final_cd_mm"].values())
    logs = []
    assert table1(logs.append) == first  # finished cells are kept: a rerun resumes, same numbers
    assert logs[0].startswith("[table1] Stage I of seed 0 (")  # no other seed's Stage I is needed
    assert any(line.startswith("[table1] 4 cells of 30 steps, 0 to train") for line in logs)  # no made-up ETA
    done = [line for line in logs if line.startswith("[table1]") and "/4 " in line]
    assert len(done) == 4 and all("(finished before) | 0 cells to train, ETA 0 min" in line for line in done)
    assert (tmp_path / "table1" / "table1-installation.md").exists()  # one column: its own file
    assert not (tmp_path / "table1" / "table1.md").exists()  # (a full table is never overwritten)
    with pytest.raises(ValueError, match="another config"):  # cells of another Stage I are not reused
        table1(quiet, c=cfg.replace(pretrain_steps=cfg.pretrain_steps + 1))


def test_cli_table1_of_one_task(tmp_path, monkeypatch, capsys):
    """`--experiment table1 --task T --seeds 1`: every variant of T's column at seed 0, in T's own table file."""
    monkeypatch.chdir(tmp_path)
    cells = []

    def cell(task, cfg, ablation, out, resume, log):  # the training is test_table1's: here the wiring
        cells.append((task, ablation, cfg.seed, cfg.ft_steps))
        return {"task": task, "ablation": ablation, "success": 0.5, "cd_check": 0.0, "final_cd": 0.01,
                "steps": m.cell_steps(ablation, cfg)}
    monkeypatch.setattr(m, "run_pipeline", cell)
    assert m.main(["--experiment", "table1", "--smoke", "--task", "installation", "--seeds", "1", "--set",
                   f"data_cache_dir={_SMOKE_DATA['dir']}", "--set", "ft_steps=30"]) == 0
    assert cells == [("installation", a, 0, 30) for a in m.VARIANTS]
    table = (tmp_path / "runs" / "smoke-table1" / "table1-installation.md").read_text()
    assert "| variant | installation |" in table and "sealing" not in table and "| INR-DOM -p | 50 +- 0 |" in table
    assert "INR-DOM -p" in capsys.readouterr().out


@pytest.mark.parametrize("k", [-1, 1])
def test_yaw_the_wrong_way_adds_a_half_twist(k):
    """From T = k, a turn in k's own direction makes T = 2k (a real twist), then undoing works."""
    sim = looped_sim(k)
    grasp_right_tip_and_lift(sim)
    turn_lifting(sim, np.sign(k) * math.pi)
    assert sim.twist() == 2 * k and sim.events == 1
    for expected in (k, 0):
        turn_lifting(sim, -np.sign(k) * math.pi)
        assert sim.twist() == expected


def test_cache_keys_of_the_default_paper_and_smoke_configs_stay_put():
    """Refactoring Config must not rename the cached Stage I checkpoints and data sets (a new
    DATA_FORMAT_VERSION or a removed field does)."""
    configs = {"default": m.Config(), "paper": m.Config.paper(), "smoke": m.Config().replace(**m.SMOKE)}
    expected = {"default": ("d9f71b0aa6", "8bc5053e9937fb8f", "81ac5500a8882054"),
                "paper": ("5097f445d5", "d89b90d3e11fcab2", "0e2c34a209dcd42c"),
                "smoke": ("93c7b0e137", "edb902b031840cca", "7f807f364ccb6f5e")}
    for name, cfg in configs.items():
        stage1, id6, id10 = expected[name]
        assert m.stage1_dir(cfg).endswith(f"stage1-{stage1}")
        assert m.dataset_path(m.BAND_TYPES[0], cfg).name == f"ID6-CSD1-{id6}.npz"
        assert m.dataset_path(m.BAND_TYPES[4], cfg).name == f"ID10-CSD2-{id10}.npz"


def test_smoke_config_writes_only_under_runs_smoke():
    """`--smoke` must never overwrite a real run's data, folds or figures."""
    default, smoke = dataclasses.asdict(m.Config()), dataclasses.asdict(m.Config().replace(**m.SMOKE))
    dirs = {k: smoke[k] for k, v in default.items() if isinstance(v, str) and v.startswith("runs/")}
    assert set(dirs) >= {"data_cache_dir", "loo_dir", "fig_dir"}
    assert all(d.startswith("runs/smoke/") for d in dirs.values()), dirs


def test_stage1_checkpoint_is_reused_when_only_stage2_fields_differ(tmp_path):
    cfg = smoke_cfg()
    out = str(tmp_path / "s1")
    m.pretrain(cfg, [m.BAND_TYPES[0]], out, steps=2, log=lambda s: None)
    logs = []
    m.pretrain(cfg.replace(sac_gamma=0.5, ft_steps=7), [m.BAND_TYPES[0]], out, steps=2, log=logs.append)
    with pytest.raises(ValueError, match="different run"):
        m.pretrain(cfg.replace(siren_width=8), [m.BAND_TYPES[0]], out, steps=2, log=lambda s: None)


def test_contrastive_and_no_contrastive_runs_see_the_same_rl_batches(tmp_path, monkeypatch, quick_demos):
    """Item 5 of issue 16: key sampling has its own generator, so for one seed INR-DOM and -cl see
    the same demonstrations and RL batches until their buffers differ (their first post-warm-up
    episode ends at step 24: the 9 updates up to it sample the same two warm-up episodes)."""
    seen = {}

    def recording(ablation):
        def sample(online, demos, batch, rng, fraction):
            out = original(online, demos, batch, rng, fraction)
            seen[ablation].append((len(online), out["actions"].copy(), out["points"].copy()))
            return out
        return sample

    original = m.sample_mixed
    for ablation in ("none", "no-contrastive"):
        seen[ablation] = []
        monkeypatch.setattr(m, "sample_mixed", recording(ablation))
        cfg = smoke_cfg(max_episode_steps=8, ft_steps=24, ft_warmup=16, ft_demos=2, ft_bc_steps=0)
        m.fine_tune("installation", cfg, ablation, str(tmp_path / ablation), log=lambda s: None,
                    encoder_state=m.PointNetVAE(cfg).state_dict())
    lines = [json.loads(x) for x in (tmp_path / "none" / "metrics.jsonl").read_text().splitlines()]
    assert "infonce_loss" in lines[-1]  # INR-DOM ran contrastive steps in between
    assert len(seen["none"]) == len(seen["no-contrastive"]) == 9
    for (n1, a1, p1), (n2, a2, p2) in zip(seen["none"], seen["no-contrastive"]):
        assert n1 == n2 and np.array_equal(a1, a2) and np.array_equal(p1, p2)


def test_fine_tuning_logs_key_drift_gradient_ratio_and_q_on_demos(tmp_path, quick_demos):
    """The fields metrics.jsonl carries per episode; the Monte-Carlo
    return of the demos is the discounted sum of their rewards."""
    cfg = smoke_cfg(max_episode_steps=8, ft_steps=32, ft_warmup=8, ft_demos=2, ft_bc_steps=0)
    m.fine_tune("installation", cfg, "none", str(tmp_path / "run"), log=lambda s: None,
                encoder_state=m.PointNetVAE(cfg).state_dict())
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert np.isnan(lines[0]["key_drift"]) and all(0 <= x["key_drift"] <= 2 for x in lines[1:])
    assert lines[1]["key_drift"] > 0  # the key encoder moved during an episode of updates
    last = lines[-1]
    assert last["grad_ratio"] > 0 and last["grad_rl"] > 0 and last["grad_nce"] > 0  # episode means
    assert np.isfinite(last["q_demo"]) and np.isfinite(last["mc_demo"]) and last["mc_demo"] <= 100
    np.testing.assert_allclose(m.discounted_returns(np.array([1.0, 0.0, 2.0]), 0.5), [1.5, 1.0, 2.0])


def test_fine_tuning_stores_time_outs_as_not_terminal(tmp_path):
    cfg = smoke_cfg(max_episode_steps=8, ft_steps=24, ft_warmup=24, ft_demos=0)
    m.fine_tune("sealing", cfg, "no-pretrain", str(tmp_path / "run"), log=lambda s: None)
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    episodes = state["online"]["episodes"]
    assert len(episodes) == 3 and all(len(e["terminated"]) == 8 for e in episodes)
    assert not any(np.asarray(e["terminated"]).any() for e in episodes)


# --------------------------------------------------------------------------------------------------
# 15. Figures
# --------------------------------------------------------------------------------------------------

def test_pca_2d_finds_the_plane_of_the_data():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(6, 2)))[0]  # (6, 2) orthonormal
    coords = rng.normal(size=(50, 2)) * [3.0, 1.0]
    x = coords @ basis.T + 5.0  # a 2-D cloud in 6-D, off the origin
    xy = m.pca_2d(x)
    assert xy.shape == (50, 2)
    np.testing.assert_allclose(m.cdist(xy, xy), m.cdist(x, x), atol=1e-9)  # distances kept exactly
    assert xy[:, 0].var() > xy[:, 1].var()


def test_reward_curves_average_bins_then_seeds(tmp_path):
    for seed, offset, finished in ((0, 0.0, True), (1, 10.0, True), (2, 100.0, False)):
        run = tmp_path / f"sealing-none-s{seed}"
        run.mkdir()
        rows = [{"step": 10 * (k + 1), "return": float(k) + offset} for k in range(4 if finished else 2)]
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        if finished:  # (seed 2 is still training: left out)
            (run / "result.json").write_text("{}")
    curves = m.reward_curves(str(tmp_path), bins=2)
    steps, ret = curves["sealing"]["INR-DOM"]
    assert steps == [10.0, 30.0]
    assert ret == [0.5 + 5.0, 2.5 + 5.0]  # bins (0, 20], (20, 40], then the mean of the two seeds


def test_figures_experiment_writes_data_and_survives_without_matplotlib(tmp_path, monkeypatch, shared_expert_states):
    monkeypatch.chdir(tmp_path)
    import builtins
    real_import = builtins.__import__

    def no_matplotlib(name, *args, **kwargs):
        if name.startswith("matplotlib"):
            raise ImportError("no matplotlib here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_matplotlib)
    cfg = smoke_cfg(fig_episodes=8, max_episode_steps=20, probe_pairs=4, fig_dir=str(tmp_path / "fig"))
    logs = []
    tuned = tmp_path / "table1" / "disentanglement-none-s0"  # a run from another Stage I budget
    tuned.mkdir(parents=True)
    torch.save({"kind": "stage2-disentanglement-none", "config": dataclasses.asdict(cfg.replace(pretrain_steps=9))},
               tuned / "checkpoint.pt")
    result = m.experiment_figures(cfg, table1_root=str(tmp_path / "table1"), log=logs.append)
    assert any("matplotlib is not installed" in line for line in logs)
    assert any("no fine-tuned encoder map" in line and "pretrain_steps" in line for line in logs)
    assert result["written"] == [str(tmp_path / "fig" / "figures.json")]
    saved = json.loads((tmp_path / "fig" / "figures.json").read_text())
    stage1 = saved["latent_maps"]["Stage I encoder"]
    assert len(stage1["xy"]) == len(stage1["twist"]) > 2 and stage1["convergence"] > 0.0
    assert set(stage1["twist"]) >= {-2, -1, 1, 2}  # episodes start from T = -2, -1, 1, 2
    assert saved["reconstruction"]["twist"] != 0 and len(saved["reconstruction"]["partial"]) == cfg.n_points


def test_plot_figures_draws_three_pngs_when_matplotlib_is_installed(tmp_path):
    pytest.importorskip("matplotlib")  # optional: CI installs only requirements.txt
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(16, 3)).tolist()
    latent = {"xy": rng.normal(size=(8, 2)).tolist(), "twist": [-2, -1, 0, 1, 2, 1, -1, 0],
              "episode": [0] * 4 + [1] * 4, "t": [0, 1, 2, 3] * 2, "convergence": 0.5}
    result = {"reward_curves": {"sealing": {"INR-DOM": ([100.0, 200.0], [-3.0, -2.0])}},
              "reconstruction": {"band": "ID8-CSD1.5", "twist": 1, "cd": 0.01, "emd": 0.02, "copy_cd": 0.008,
                                 "copy_emd": 0.015, "partial": cloud, "reconstruction": None, "complete": cloud},
              "latent_maps": {"Stage I encoder": latent}}
    written = m.plot_figures(result, tmp_path, log=lambda s: None)
    assert len(written) == 3 and all(os.path.getsize(p) > 1000 for p in written)


def test_sac_benchmark_runs_real_updates(tmp_path):
    """The benchmark times genuine updates: the agent's update counter advances (no timing asserted)."""
    cfg = smoke_cfg()
    seen = []
    real_update = m.SACAgent.update

    def counting(self, batch, keys=None):
        seen.append(keys is not None)
        return real_update(self, batch, keys)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(m.SACAgent, "update", counting)
        result = m.bench_sac(cfg, updates=3)
    assert seen == [True, True, True] and result["updates_per_s"] > 0


def test_interrupted_and_resumed_fine_tuning_equals_uninterrupted(tmp_path, monkeypatch, quick_demos):
    """Ctrl-C in the middle of an episode, then --resume: the same policy and numbers as a run
    that was never interrupted (the checkpoint holds the replay and all generators)."""
    cfg = short_cfg(checkpoint_every_episodes=100, ft_steps=80)  # only Ctrl-C saves mid-run
    quiet = lambda s: None
    ref = m.fine_tune("sealing", cfg, "no-pretrain", str(tmp_path / "ref"), log=quiet)
    update, calls = m.SACAgent.update, []

    def interrupting_update(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 45:  # step 65: mid-episode 4, three episodes buffered, keys assigned throughout
            raise KeyboardInterrupt
        return update(self, *args, **kwargs)

    monkeypatch.setattr(m.SACAgent, "update", interrupting_update)
    logs = []
    with pytest.raises(KeyboardInterrupt):
        m.fine_tune("sealing", cfg, "no-pretrain", str(tmp_path / "cut"), log=logs.append)
    monkeypatch.setattr(m.SACAgent, "update", update)
    assert any("interrupted: checkpoint saved" in line for line in logs)
    resumed = m.fine_tune("sealing", cfg, "no-pretrain", str(tmp_path / "cut"), resume=True, log=quiet)
    assert resumed == ref
    a, b = (torch.load(tmp_path / d / "checkpoint.pt", weights_only=False)["agent"]["modules"]
            for d in ("ref", "cut"))
    for name in a:
        for k in a[name]:
            assert torch.equal(a[name][k], b[name][k]), (name, k)
    assert (tmp_path / "ref" / "metrics.jsonl").read_text() == (tmp_path / "cut" / "metrics.jsonl").read_text()


# --------------------------------------------------------------------------------------------------
# Gaming the tasks: policies and states that must not pass the success predicate or Eq. (5)
# --------------------------------------------------------------------------------------------------
def never_lets_go(env):
    """The scripted expert, except that once the jaws close they never open again."""
    expert = m.expert_policy(env)

    def policy(obs):
        a = expert(obs)
        if env.unwrapped.sim.gripper.closed:
            a[-1] = 1.0
        return a
    return policy


@pytest.mark.parametrize("task", m.TASKS)
def test_expert_that_never_lets_go_gets_no_success_and_no_return_above_100(task):
    assert expert_episode(task)["success"]  # within the same limit, on the same seed, letting go succeeds
    (r,), _ = m.run_episodes(task, never_lets_go, 1, EXPERT_CFG, seed=0)
    assert not r["success"] and r["steps"] == EXPERT_CFG.max_episode_steps and r["return"] < 100


@pytest.mark.parametrize("task", m.TASKS)
def test_reset_is_never_a_success_even_where_the_papers_cd_check_passes(task):
    """The CD check cannot see the twist's sign: disentanglement starts pass it, and are no success."""
    env, fooled = m.make_env(task), 0
    for seed in range(90_000, 90_012):
        _, info = env.reset(seed=seed)
        assert not info["success"]
        fooled += info["cd_check"]
    assert fooled > 0 if task == "disentanglement" else fooled == 0


def goal_scene(task, seed=0):
    """A reset env and its scene's geometric goal: (env, band, obstacles, goal centres (n, 3))."""
    env = m.make_env(task)
    env.reset(seed=seed)
    gymnasium.Env.reset(env, seed=seed)  # the same draws again
    band, obstacles, _, goal, _ = env._scene(env.np_random)
    return env, band, obstacles, goal


def goal_state_env(task, seed=0):
    """An env whose band is in the settled goal configuration, jaws open far above it."""
    env, band, obstacles, goal = goal_scene(task, seed)
    env.sim = env.settle(band, obstacles, goal)
    np.testing.assert_array_equal(env.sim.centres(), env.goal_centres)
    return env


def info_now(env):
    return env._info(env._observation())


@pytest.mark.parametrize("task", m.TASKS)
def test_the_settled_goal_is_a_success_and_closed_jaws_or_a_held_particle_are_not(task):
    env = goal_state_env(task)
    info = info_now(env)
    assert info["success"] and info["cd"] == 0.0 and info["cd_check"]
    env.sim.gripper.command(np.zeros(3), np.zeros(3), True)  # closed on nothing
    assert not env.sim.held.any() and not info_now(env)["success"]
    env.sim.gripper.command(np.zeros(3), np.zeros(3), False)
    assert info_now(env)["success"]
    sim = env.sim
    sim.gripper.position[:] = sim.centres()[0]  # the tip on a particle: closing grasps it
    sim.gripper.body.position = tuple(sim.centres()[0, :2])
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    assert sim.held.any() and not info_now(env)["success"]


def test_the_goal_is_the_band_at_rest():
    sim = goal_state_env("disentanglement").sim
    before = sim.centres()
    for _ in range(10):
        sim.step()
    assert np.abs(sim.centres() - before).max() < 1e-3 and sim.max_speed() <= CFG.task_rest_speed


def test_sealing_with_a_corner_on_the_block_is_not_a_success():
    env, band, obstacles, goal = goal_scene("sealing")
    corner = int(np.argmax(goal[:, 0] + goal[:, 1]))  # the (+x, +y) corner of the channel
    top = CFG.groove_height
    for i in (corner - 1, corner, corner + 1):  # three particles pulled in onto the block's top
        i %= len(goal)
        goal[i, :2] -= np.sign(goal[i, :2]) * (band.r + 0.004)
        goal[i, 2] = top + band.r
    env.sim = m.BandSim(band, obstacles, CFG, centres=goal)
    info = info_now(env)
    assert info["seated"] < 1 and not info["success"]
    assert info["cd_check"]  # the paper's check would have counted it


def test_success_needs_the_band_at_rest():
    env = goal_state_env("installation")
    env.sim.bodies[0].velocity = (0.05, 0.0)
    assert not info_now(env)["success"]


def test_reset_options_are_checked():
    env = m.make_env("disentanglement")
    for bad, match in (({"half_twist": 1}, "only reset option is 'half_twists'"),
                       ({"half_twists": 1.5}, "integer"), ({"half_twists": 3}, "integer in"),
                       ({"half_twists": 0}, "twisted start"), ({"half_twists": True}, "integer")):
        with pytest.raises(ValueError, match=match):
            env.reset(seed=0, options=bad)
    _, info = env.reset(seed=0, options={"half_twists": np.int64(-2)})
    assert info["twist"] == -2
    with pytest.raises(ValueError, match="sealing takes no reset options"):
        m.make_env("sealing").reset(seed=0, options={"half_twists": 1})


def test_do_nothing_baseline_keeps_the_jaws_open_and_still():
    env = m.make_env("disentanglement")
    env.reset(seed=0)
    policy = m.do_nothing_policy(env)
    start = env.sim.gripper.position.copy()
    for _ in range(3):
        _, reward, _, _, info = env.step(policy(None))
    assert not env.sim.gripper.closed and np.allclose(env.sim.gripper.position, start)
    assert not info["success"] and reward < 0


# --- physics a policy could exploit -----------------------------------------------------------------
def test_held_particle_never_goes_below_the_table_or_into_the_block():
    env = m.make_env("sealing")
    env.reset(seed=0)
    sim = env.sim
    i = int(np.flatnonzero(~sim.high[:, 0])[0])  # a particle in the channel, on the table
    tip = sim.centres()[i]
    axis = int(np.argmax(np.abs(tip[:2])))
    tip[axis] += np.sign(tip[axis]) * (CFG.gripper_radius + 5e-4)  # beside it, so the closed jaws clear the block
    sim.gripper.position[:] = tip
    sim.gripper.body.position = tuple(tip[:2])
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    for _ in range(3):  # pressed straight down, into the table
        sim.gripper.command(np.array([0.0, 0.0, -CFG.v_max]), np.zeros(3), True)
        assert sim.step() is None
    assert sim.held[i] and sim.gripper.position[2] == 0.0 and sim.z[sim.held].min() >= sim.r - 1e-12
    assert env._observation()["points"][:, 2].min() > -1e-6  # no cloud point below the table
    env.reset(seed=0)
    sim = env.sim
    on_top = np.flatnonzero(sim.high[:, 0])
    i = int(on_top[len(on_top) // 2])  # a particle on the block's top
    sim.gripper.position[:] = sim.centres()[i]
    sim.gripper.body.position = tuple(sim.centres()[i, :2])
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    sim.gripper.offsets[:, 2] -= 0.01  # held 1 cm lower than the tip, as a tilted grasp holds them
    assert sim.step() is None
    assert sim.held[i] and sim.z[i] >= CFG.groove_height + sim.r - 1e-12  # on the top, not in it


def test_jaw_event_moves_the_lifted_lobe_only():
    sim = looped_sim(1)
    moves = []
    event = sim.jaw_event

    def recording(direction):
        xy, resting = sim.xy(), ~sim.held & (sim.z <= sim._floor + 1e-4)
        fired = event(direction)
        if fired:
            moves.append(np.linalg.norm(sim.xy() - xy, axis=1)[resting])
        return fired
    sim.jaw_event = recording
    xy = sim.xy()
    i = int(np.argmax(xy[:, 0]))
    goto(sim, [xy[i, 0], xy[i, 1], sim.r], close=False)
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    goto(sim, [xy[i, 0], xy[i, 1], 0.03 + sim.r + 0.007])
    turn_lifting(sim, -math.pi)
    assert sim.twist() == 0 and len(moves) == 1 and moves[0].max() < 1e-9


def test_a_yaw_that_cannot_fire_says_so_and_is_dropped_at_release():
    env = m.make_env("disentanglement")
    env.reset(seed=0, options={"half_twists": 1})
    sim = env.sim
    xy = sim.xy()
    i = int(np.argmax(xy[:, 0]))
    goto(sim, [xy[i, 0], xy[i, 1], sim.r], close=False)
    for _ in range(21):  # grasped at table height and turned: below the pole's top, no event
        _, _, _, _, info = env.step(np.array([0, 0, 0, 1, 1], dtype=np.float32))
    assert info["yaw"].startswith("waiting: the held particles are not above") and info["twist"] == 1
    _, _, _, _, info = env.step(np.array([0, 0, 0, 0, -1], dtype=np.float32))
    assert info["yaw"].startswith("dropped: 1 half turn(s)") and info["twist"] == 1
    _, _, _, _, info = env.step(np.array([0, 0, 0, 0, -1], dtype=np.float32))
    assert info["yaw"] is None


def test_yaw_one_way_and_back_leaves_no_crossing():
    sim = looped_sim(0)
    grasp_right_tip_and_lift(sim)
    turn_lifting(sim, math.pi)
    assert len(sim.crossing_list()) == 1
    turn_lifting(sim, -math.pi)
    assert sim.twist() == 0 and sim.crossing_list() == [] and sim.events == 2


# --------------------------------------------------------------------------------------------------
# The latent-space probe (`--experiment probe`)
# --------------------------------------------------------------------------------------------------
def test_ridge_fit_is_least_squares_at_zero_penalty_and_shrinks_with_it():
    rng = np.random.default_rng(0)
    x, w_true = rng.normal(size=(50, 3)), np.array([1.0, -2.0, 0.5])
    y = x @ w_true + 3.0
    np.testing.assert_allclose(m.ridge_fit(x, y, 0.0), [*w_true, 3.0], atol=1e-10)
    noisy = y + rng.normal(size=50)
    lstsq = np.linalg.lstsq(np.column_stack([x, np.ones(50)]), noisy, rcond=None)[0]
    np.testing.assert_allclose(m.ridge_fit(x, noisy, 0.0), lstsq, atol=1e-10)
    assert np.linalg.norm(m.ridge_fit(x, y, 1e4)[:3]) < 0.1 * np.linalg.norm(w_true)


def test_ridge_fit_leaves_the_bias_unpenalised():
    """With a large offset in x and y, the penalised fit equals the closed form on centred data:
    w = (Xc'Xc + lambda I)^-1 Xc'yc, bias = mean(y) - mean(x) w (a penalised bias would shrink to 0)."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 3)) + [5.0, -3.0, 2.0]
    y = x @ np.array([1.0, -2.0, 0.5]) + 200.0 + rng.normal(size=40)
    penalty = 30.0
    xc, yc = x - x.mean(0), y - y.mean()
    w = np.linalg.solve(xc.T @ xc + penalty * np.eye(3), xc.T @ yc)
    np.testing.assert_allclose(m.ridge_fit(x, y, penalty), [*w, y.mean() - x.mean(0) @ w], rtol=1e-9)
    assert np.linalg.norm(w) < 0.9 * np.linalg.norm([1.0, -2.0, 0.5])  # the penalty does shrink w


def synthetic_states(episodes=8, length=10):
    ep = np.repeat(np.arange(episodes), length + 1)
    t = np.tile(np.arange(length + 1), episodes)
    twist = np.where(ep % 2 == 0, 1, -1) * np.where(t < length, 1, 0)
    return {"episode": ep, "t": t, "progress": t / length, "twist": twist, "band": ep.copy()}


def test_probe_scores_on_embeddings_that_hold_the_answer_or_nothing():
    states = synthetic_states()
    rng = np.random.default_rng(0)
    angle = states["progress"] * np.pi / 2  # z turns with progress: cosine nearest = same progress
    told = np.column_stack([np.cos(angle), np.sin(angle), np.sign(states["twist"]), rng.normal(size=(len(angle), 2)) * 1e-3])
    good = m.probe_scores(told, states, penalty=1e-3)
    assert good["progress_r2"] > 0.9
    assert good["alignment_error"] < 0.05 and good["key_same_sign"] == 1.0  # DTW pairs same progress, same sign
    assert good["key_same_sign_chance"] == pytest.approx(3 / 7)  # of the 7 other episodes, 3 share the sign
    pairs = np.column_stack([told[:, :2], np.eye(4)[states["episode"] // 2] * 5.0])  # 2k and 2k + 1 alike
    assert m.probe_scores(pairs, states, penalty=1e-3)["key_same_sign"] == 0.0  # they differ in sign
    noise = m.probe_scores(rng.normal(size=(len(angle), 5)), states, penalty=1e-3)
    assert noise["alignment_error"] > 0.5 * noise["alignment_chance"] and noise["progress_r2"] < 0.5
    assert good["alignment_chance"] == pytest.approx(noise["alignment_chance"])


def test_probe_alignment_ignores_the_same_bands_twin():
    """A mirror start (same band, other twist) matches its twin state for state; it must not count."""
    states = synthetic_states()
    twin_code = np.random.default_rng(0).normal(size=(4, 11, 5))[states["episode"] // 2, states["t"]]  # (S, 5)
    assert m.probe_scores(twin_code, states, penalty=1e-3)["alignment_error"] == 0.0  # bands all differ
    states["band"] = states["episode"] // 2  # 2k and 2k + 1: one band
    paired = m.probe_scores(twin_code, states, penalty=1e-3)
    assert paired["alignment_error"] > 0.5 * paired["alignment_chance"]


def test_untouched_episodes_count_other_actions_that_left_the_same_clouds():
    """Episode 0 acted alike (warm-up), 1 otherwise with the same clouds, 2 otherwise and moved the band."""
    def replay(actions, points):
        buffer = m.EpisodeReplay(10, 2, 1, 4)
        for a, p in zip(actions, points):
            buffer.add_episode(proprio=np.zeros((3, 2)), points=np.full((3, 4, 3), p), actions=np.full((2, 1), a),
                               rewards=np.zeros(2), terminated=np.zeros(2, dtype=bool))
        return buffer.state_dict()

    assert m.untouched_episodes(replay([0, 1, 2], [0, 0, 0]), replay([0, 5, 5], [0, 0, 7])) == (1, 2)


def test_cloud_statistics_are_centroid_box_and_spread():
    cloud = np.array([[[0.0, 0, 0], [2, 0, 0], [0, 4, 0], [2, 4, 2]]])  # (1, 4, 3)
    np.testing.assert_allclose(m.cloud_statistics(cloud)[0], [1, 2, 0.5, 0, 0, 0, 2, 4, 2, 1, 2, np.sqrt(0.75)])


def test_paired_sign_accuracy_reads_a_sign_that_is_there_and_not_one_that_is_not():
    pair, sign = np.repeat(np.arange(40), 2), np.tile([1.0, -1.0], 40)
    rng = np.random.default_rng(0)
    scene = rng.normal(size=(40, 6))[pair]  # what a start shares with its mirror
    told = m.paired_sign_accuracy(np.column_stack([scene, 0.3 * sign]), sign, pair, penalty=1.0)
    assert told == {"accuracy": 1.0, "low": 1.0, "high": 1.0}  # every pair right: no spread
    blind = m.paired_sign_accuracy(scene + 1e-3 * rng.normal(size=scene.shape), sign, pair, penalty=1.0)
    assert blind["low"] <= 0.5 <= blind["high"] and blind["high"] - blind["low"] < 0.3  # one of each pair
    half = m.paired_sign_accuracy(np.column_stack([scene, np.where(pair < 20, 0.3, 0.0) * sign]), sign, pair, 1.0)
    assert 0.7 < half["accuracy"] < 0.8 and half["low"] < 0.75 < half["high"]  # told in half the pairs


def test_paired_starts_are_mirror_twists_of_one_scene():
    starts = m.paired_starts(CFG.replace(n_points=32), 2)
    assert starts["points"].shape == (4, 32, 3) and starts["pair"].tolist() == [0, 0, 1, 1]
    assert starts["sign"].tolist() == [1, -1, 1, -1]
    env, scenes = m.make_env("disentanglement", CFG), []
    for k in (2, -2):  # pair 1 twists twice either way: the same band and poles
        env.reset(seed=CFG.eval_seed + 1, options={"half_twists": k})
        assert env.sim.twist_count == k
        scenes.append((env.sim.band, env.sim.obstacles))
    assert scenes[0] == scenes[1] and not np.array_equal(starts["points"][2], starts["points"][3])


def test_probe_experiment_lists_every_encoder_and_says_what_is_missing(tmp_path, monkeypatch, shared_expert_states):
    cfg = smoke_cfg(fig_episodes=8, max_episode_steps=20, probe_pairs=4)
    seen = []
    monkeypatch.setattr(m, "expert_states", lambda *a: seen.append(shared_expert_states(*a)) or seen[-1])
    result = m.experiment_probe("disentanglement", cfg, root=str(tmp_path), log=lambda s: None)
    rows = result["rows"]
    assert list(rows) == ["noise (reference)", "cloud statistics (reference)", "random init", "Stage I",
                          "INR-DOM", "INR-DOM -cl", "INR-DOM -p", "BC only (reference)"]
    assert 0.0 <= rows["random init"]["paired_sign_accuracy"] <= 1.0
    r = rows["random init"]
    assert r["paired_sign_low"] <= r["paired_sign_accuracy"] <= r["paired_sign_high"]
    assert "--stage pretrain" in rows["Stage I"]["missing"] and "--ablation none" in rows["INR-DOM"]["missing"]
    saved = json.loads((tmp_path / "probe-disentanglement.json").read_text())
    assert saved["rows"]["random init"] == pytest.approx(rows["random init"], nan_ok=True)
    states = seen[0]
    starts = [states["points"][states["episode"] == e][0].tobytes() for e in range(8)]
    assert len(set(starts)) == 8 and len(states["band"]) == len(states["t"])  # no episode repeats another


# --- found by a sceptical review of the predicates ------------------------------------------------
def test_half_turns_count_the_same_either_way():
    deg = math.radians
    assert [m.half_turns(deg(a)) for a in (3, -3, 177, -177, 179, -179, 359, -359)] == [0, 0, 0, 0, 1, -1, 2, -2]
    sim = looped_sim(1)
    grasp_right_tip_and_lift(sim)
    sim.gripper.command(np.zeros(3), np.array([0, 0, -0.05]), True)  # a 5-degree wiggle
    sim.step()
    assert sim.gripper.pending_passages == [] and sim.events == 0


def test_sealing_needs_the_band_around_the_block():
    env = goal_state_env("sealing")
    assert env.goal_reached({"seated": 1.0})
    xy = env.sim.xy()
    side = xy[xy[:, 1] < xy[:, 1].min() + 1e-3]  # one straight side of the channel, folded double
    folded = np.concatenate([side, side[::-1] - [0.0, 2 * env.sim.r]])
    env.sim.xy = lambda: folded
    assert m.winding_number(folded, (0.0, 0.0)) == 0 and not env.goal_reached({"seated": 1.0})


def test_a_figure_eight_is_not_around_both_poles():
    env = goal_state_env("disentanglement")
    assert env.task_state()["around_poles"]
    half_gap, lobe = env.sim.obstacles[1].center[0], CFG.pole_radius + env.sim.r + 0.003
    eight = m.looped_centres(env.sim.n, half_gap, lobe, 1)[:, :2]
    assert sorted(m.winding_number(eight, p.center) for p in env.sim.obstacles) == [-1, 1]
    env.sim.xy = lambda: eight
    assert not env.task_state()["around_poles"]


def test_no_success_once_a_guard_has_fired():
    env = goal_state_env("installation")
    assert info_now(env)["success"]
    env.sim.truncation = "topology: planted"
    assert not info_now(env)["success"]


def test_set_overrides_are_parsed_by_field_type_and_checked():
    got = m.parse_overrides(["pretrain_resample_queries=false", "sac_hidden=(64, 32)", "sac_lr_encoder=1e-3", "cl_pool=7"])
    assert got == {"pretrain_resample_queries": False, "sac_hidden": (64, 32), "sac_lr_encoder": 1e-3, "cl_pool": 7}
    for bad, match in (("nofield=1", "not FIELD=VALUE"), ("cl_pool", "not FIELD=VALUE"),
                       ("cl_pool=1.5", "takes a int"), ("pretrain_resample_queries=yes", "takes a bool"),
                       ("cam_position=(1, 2)", "tuple of 3 numbers"), ("encoder_widths=()", "non-empty tuple"),
                       ("data_pole_radius={1: 2}", "tuple of 2 numbers")):
        with pytest.raises(ValueError, match=match):
            m.parse_overrides([bad])
    assert m.main(["--set", "cl_pool=x", "--task", "sealing"]) == 2


def test_stage2_diagnostics_summarise_the_episodes_after_warm_up(tmp_path):
    rows = [{"step": 100, "key_drift": float("nan"), "q_demo": 0.0, "mc_demo": -1.0},
            {"step": 300, "key_drift": 0.5, "grad_ratio": 100.0, "q_demo": 1.0, "mc_demo": -1.0}]
    rows += [{"step": 300 + 10 * i, "key_drift": 0.01 * i, "grad_ratio": float(i), "q_demo": 2.0 + i,
              "mc_demo": -1.0} for i in range(1, 6)]
    path = tmp_path / "metrics.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    d = m.stage2_diagnostics(path, warmup=200)
    assert d["drift_median"] == pytest.approx(0.035) and d["drift_max"] == 0.5  # the NaN and step 100 left out
    assert d["ratio_median"] == pytest.approx(3.5) and d["q_demo"] == 7.0 and d["mc_demo"] == -1.0
    rows = [{k: v for k, v in r.items() if k != "grad_ratio"} for r in rows]
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    assert "ratio_median" not in m.stage2_diagnostics(path, warmup=200)


# --------------------------------------------------------------------------------------------------
# Runtime: threads, workers and the device change no number
# --------------------------------------------------------------------------------------------------

def test_sac_and_stage1_steps_give_the_same_bits_on_one_and_two_torch_threads():
    """configure_runtime's strict MKL mode keeps every parameter bit equal across thread counts,
    at the default sizes (where MKL would split the sums)."""
    cfg = CFG

    def after_updates(threads):
        torch.set_num_threads(threads)
        rng = np.random.default_rng(0)
        agent = m.SACAgent(m.PROPRIO_DIM, 4, cfg, lambda: m.FramedEncoder(cfg).eval(), seed=0)
        buf = m.EpisodeReplay.from_config(cfg, m.PROPRIO_DIM, 4, cfg.n_points)
        for _ in range(4):
            buf.add_episode(proprio=rng.normal(size=(21, m.PROPRIO_DIM)).astype(np.float32),
                            points=rng.uniform(-0.1, 0.1, size=(21, cfg.n_points, 3)).astype(np.float32),
                            actions=rng.uniform(-1, 1, size=(20, 4)).astype(np.float32),
                            rewards=rng.normal(size=20).astype(np.float32), terminated=np.zeros(20, dtype=bool))
        empty = m.EpisodeReplay.from_config(cfg, m.PROPRIO_DIM, 4, cfg.n_points)
        for _ in range(2):
            agent.update(buf.sample_transitions(cfg.sac_batch_size, rng),
                         m.assign_keys(buf, empty, agent.key_embeddings, rng, cfg.replace(cl_pool=4)))
        g = torch.Generator().manual_seed(0)
        batch = m.random_stage1_batch(cfg, g)
        model = m.INR(cfg, seed=0)
        opt = m.make_stage1_optimiser(model, cfg)
        m.pretrain_step(model, opt, batch, cfg, g)
        nets = [agent.encoder, agent.critic, agent.actor, model]
        return [p.detach().clone() for net in nets for p in net.parameters()]

    try:
        one, two = after_updates(1), after_updates(2)
    finally:
        torch.set_num_threads(1)
    assert len(one) == len(two)
    assert all(torch.equal(a, b) for a, b in zip(one, two))


def test_evaluation_gives_the_same_results_with_one_and_two_workers():
    """The trained agent's greedy policy pickles into worker processes; each episode depends on
    its seed only, so 1 and 2 workers return the same results, in order."""
    cfg = CFG.replace(n_points=32, encoder_widths=(16, 32), sac_hidden=(16,), max_episode_steps=6)
    agent = m.SACAgent(m.PROPRIO_DIM, 4, cfg, lambda: m.FramedEncoder(cfg).eval(), seed=3)
    policy = m.GreedyPolicy(agent)
    env = m.make_env("sealing", cfg)
    obs, _ = env.reset(seed=0)
    assert np.array_equal(policy(env)(obs), agent.act(obs, deterministic=True))
    one, _ = m.run_episodes("sealing", policy, 3, cfg.replace(workers=1), seed=7)
    two, _ = m.run_episodes("sealing", policy, 3, cfg.replace(workers=2), seed=7)
    assert json.dumps(one, default=str) == json.dumps(two, default=str)
    assert len({r["return"] for r in one}) == 3  # three different episodes, not one repeated
    state_only = m.SACAgent(2, 2, cfg, None, seed=0)  # any agent: its own sizes and encoder
    obs = {"proprio": np.array([0.3, -0.2], dtype=np.float32)}
    assert np.array_equal(m.GreedyPolicy(state_only)(None)(obs), state_only.act(obs, deterministic=True))


def test_cli_checks_every_range_before_any_stage_starts(tmp_path, monkeypatch, capsys):
    """A bad --set value is one line and exit code 2 before the data set or Stage I, not after."""
    monkeypatch.chdir(tmp_path)
    for item, message in (("checkpoint_every_episodes=0", "checkpoint_every_episodes"), ("seal_arc=0.5", "seal_arc"),
                          ("sac_batch_size=0", "sac_batch_size"), ("cl_pool=2", "cl_pool"), ("n_medial=0", "n_medial"),
                          ("n_z=0", "n_z"), ("eval_points=256", "exceeds n_points"), ("dt=0", "dt must be"),
                          ("fig_episodes=6", "fig_episodes"), ("seed=3", "--seed N")):
        run = ["--experiment", "probe"] if item.startswith("fig_") else []
        assert m.main([*run, "--task", "sealing", "--set", item]) == 2, item
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, (item, err)
    assert m.main(["--experiment", "figures", "--set", "fig_episodes=6"]) == 2  # before its Stage I
    assert "fig_episodes" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()  # nothing was generated or trained


def test_device_setting_resolves_or_says_why_not():
    assert m.resolve_device(CFG.replace(device="cpu")) == torch.device("cpu")
    assert m.resolve_device(CFG.replace(device="auto")).type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="device must be"):
        m.resolve_device(CFG.replace(device="tpu"))
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            m.resolve_device(CFG.replace(device="cuda"))
    assert m.main(["--task", "sealing", "--expert", "1", "--set", "device=tpu"]) == 2


# --------------------------------------------------------------------------------------------------
# Bad input at the user's boundary: a ValueError that names the problem, never a deep traceback
# --------------------------------------------------------------------------------------------------
def nan_ring():
    c = ring()
    c[3, 1] = np.nan
    return c


def stage1_step_on(change):
    """A Stage I step on a torus batch edited by `change` (batch -> batch)."""
    cfg = tiny_cfg()
    model = m.INR(cfg, seed=0)
    batch = change(torus_batch(np.random.default_rng(0), 16, 8, 8))
    m.pretrain_step(model, m.make_stage1_optimiser(model, cfg), batch, cfg)


def update_with_column_rewards():
    rng = np.random.default_rng(17)
    batch = filled_buffer(rng, 2)[0].sample_transitions(8, rng)
    encoder_agent()[0].update({**batch, "rewards": batch["rewards"][:, None]})  # (B, 1) would broadcast


def stepped(task, action):
    env = m.make_env(task)
    env.reset(seed=0)
    env.step(action)


Q4 = torch.zeros(4, 8)
BAD_INPUT = {  # case: (call, what its message must name)
    "camera: 2-D centres": (lambda: DepthCamera(CAM).observe(ring()[:, :2], 0.005, [], 64), r"centres.*shape"),
    "camera: NaN centres": (lambda: DepthCamera(CAM).observe(nan_ring(), 0.005, [], 64), r"centres.*NaN"),
    "camera: zero radius": (lambda: depth_image(DepthCamera(CAM), ring(), 0.0, []), "radius"),
    "complete cloud: 2 centres": (lambda: complete_cloud(ring()[:2], 0.005, 10, np.random.default_rng(0)),
                                  r"centres.*at least 3"),
    "tube SDF: NaN points": (lambda: tube_sdf(nan_ring(), ring(), 0.005), r"points.*NaN"),
    "medial axis: NaN centres": (lambda: medial_axis(nan_ring(), 128), r"centres.*NaN"),
    "medial axis: no nodes": (lambda: medial_axis(ring(), 0), "n_nodes must be >= 1"),
    "obstacle: unknown kind": (lambda: Obstacle("sphere", (0.0, 0.0), radius=0.01), "kind"),
    "obstacle: top below bottom": (lambda: Obstacle("box", (0.0, 0.0), z_bottom=0.1, z_top=0.0, half_size=(0.01, 0.01)),
                                   "z_top"),
    "band: too small": (lambda: m.BandType(0.05, 0.01), "unknown band size"),
    "band: too thick": (lambda: m.BandType(0.10, 0.04), "unknown band size"),
    "band: too large": (lambda: m.BandType(0.20, 0.02), "unknown band size"),
    "gripper: NaN velocity": (lambda: m.BandSim(m.BAND_TYPES[0], cfg=CFG).gripper.command([np.nan, 0, 0], [0, 0, 0], False),
                              "NaN"),
    "gripper: 2-D velocity": (lambda: m.BandSim(m.BAND_TYPES[0], cfg=CFG).gripper.command([0, 0], [0, 0, 0], False),
                              "twist is v"),
    "simulator: NaN centres": (lambda: m.BandSim(m.BAND_TYPES[0], cfg=CFG, centres=np.full((36, 2), np.nan)),
                               "centres must be"),
    "env: action of another task": (lambda: stepped("disentanglement", np.zeros(4)), "shape"),
    "env: NaN action": (lambda: stepped("disentanglement", np.array([0, 0, np.nan, 0, 0])), "NaN"),
    "env: unknown task": (lambda: m.make_env("folding"), "valid tasks"),
    "encoder: 2-D points": (lambda: m.INR(tiny_cfg(), seed=0).encode(torch.zeros(2, 10, 2)), "shape"),
    "encoder: one cloud unbatched": (lambda: m.INR(tiny_cfg(), seed=0).encode(torch.zeros(10, 3)), "shape"),
    "encoder: empty cloud": (lambda: m.INR(tiny_cfg(), seed=0).encode(torch.zeros(2, 0, 3)), "shape"),
    "encoder: NaN point": (lambda: m.INR(tiny_cfg(), seed=0).encode(torch.tensor([[[0.0, float("nan"), 0.0]]])), "NaN"),
    "encoder: inf point": (lambda: m.INR(tiny_cfg(), seed=0).encode(torch.tensor([[[0.0, float("inf"), 0.0]]])), "NaN"),
    "Stage I batch: no medial nodes": (lambda: stage1_step_on(lambda b: {k: v for k, v in b.items() if k != "medial"}),
                                       "missing"),
    "Stage I batch: NaN surface": (lambda: stage1_step_on(lambda b: {**b, "surface": b["surface"] * float("nan")}), "NaN"),
    "Stage I batch: normals cut": (lambda: stage1_step_on(lambda b: {**b, "normals": b["normals"][:, :3]}), "normals"),
    "DTW: other dimensions": (lambda: dtw(np.zeros((3, 2)), np.zeros((3, 3))), "same dimension"),
    "DTW: 3-D sequence": (lambda: dtw(np.zeros((3, 2, 1)), np.zeros((3, 2))), r"\(T, D\)"),
    "DTW: empty sequence": (lambda: dtw(np.zeros((0, 2)), np.zeros((3, 2))), r"\(T, D\)"),
    "DTW: NaN": (lambda: dtw(np.array([[np.nan, 0.0]]), np.zeros((3, 2))), "NaN"),
    "InfoNCE: positive of another size": (lambda: m.info_nce(Q4, torch.zeros(4, 7), torch.zeros(4, 3, 8), 0.1), "k_pos"),
    "InfoNCE: 2-D negatives": (lambda: m.info_nce(Q4, torch.zeros(4, 8), torch.zeros(4, 8), 0.1), "k_neg"),
    "InfoNCE: negatives of another batch": (lambda: m.info_nce(Q4, torch.zeros(4, 8), torch.zeros(3, 2, 8), 0.1), "k_neg"),
    "InfoNCE: unbatched query": (lambda: m.info_nce(torch.zeros(8), torch.zeros(8), torch.zeros(1, 2, 8), 0.1), "q must be"),
    "InfoNCE: no negatives": (lambda: m.info_nce(Q4, torch.zeros(4, 8), torch.zeros(4, 0, 8), 0.1), "K >= 1"),
    "InfoNCE: tau 0": (lambda: m.info_nce(Q4, torch.zeros(4, 8), torch.zeros(4, 3, 8), 0.0), "tau must be > 0"),
    "InfoNCE: tau < 0": (lambda: m.info_nce(Q4, torch.zeros(4, 8), torch.zeros(4, 3, 8), -1.0), "tau must be > 0"),
    "SAC: (B, 1) rewards": (update_with_column_rewards, "rewards"),
}


@pytest.mark.parametrize("call, match", BAD_INPUT.values(), ids=BAD_INPUT.keys())
def test_bad_input_gets_a_value_error_naming_the_problem(call, match):
    with pytest.raises(ValueError, match=match):
        call()
