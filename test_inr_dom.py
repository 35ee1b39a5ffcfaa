"""Tests of the INR-DOM reference, by section of inr_dom.py: each asserts a property against independent truth.

Habits (wiring bugs survive tests that feed one constant input): where a function takes a network, encoder,
buffer or generator, a test passes distinguishable ones and checks the right one was used; every term of a
success predicate has a state differing from a success only in that term; composing rules are tested where
the order matters.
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
    tube_sdf,
)

m.configure_runtime(m.Config(threads=1))  # before any torch math: MKL reads its mode at its first call
CFG = m.Config(workers=1)  # serial unless a test asks for workers
CAM = Config()  # the default camera: 160 x 160, 32 deg vertical field of view


# ==================================================================================================
# Reference operators the fast paths are compared against, and the session's shared fixtures
# ==================================================================================================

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
    return (ranges * (cam.rays @ cam.forward)).reshape(cam.height, cam.width)  # range -> z-depth

def gradient(y, x):
    """grad_x y for y (B, Q, 1) of x (B, Q, 3): (B, Q, 3), graph kept."""
    return torch.autograd.grad(y, x, torch.ones_like(y), create_graph=True)[0]

def laplacian(y, x):
    """Delta_x y = div grad y by nested autograd (SIREN's convention): (B, Q, 1)."""
    g, lap = gradient(y, x), torch.zeros_like(y)
    if not g.requires_grad:  # y affine in x: the gradient is constant
        return lap
    for i in range(x.shape[-1]):
        d2 = torch.autograd.grad(g[..., i], x, torch.ones_like(g[..., i]), create_graph=True, allow_unused=True)[0]
        lap = lap if d2 is None else lap + d2[..., i:i + 1]  # d^2 y / dx_i^2
    return lap

def loss_sdf(f_surface, grad_surface, normals, f_off, grad_off, cfg):
    """L_SDF, Eq. (3): the sum of the file's sdf_loss_terms."""
    return sum(m.sdf_loss_terms(f_surface, grad_surface, normals, f_off, grad_off, cfg).values())

def dtw(a, b):
    """(sqrt of the minimal accumulated cost, path) of sequences a (T_a, D), b (T_b, D), tslearn's convention."""
    acc = m.dtw_accumulated_cost(a, b)
    return math.sqrt(max(float(acc[-1, -1]), 0.0)), m.dtw_path(acc)

def quiet(message):
    """A log callback that drops the progress lines."""

_SMOKE_DATA: dict = {}  # one data and demonstration cache for every smoke run of the session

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
    """The smoke config with 20-step episodes and one test episode: too short for the expert (quick_demos)."""
    return smoke_cfg(**{"max_episode_steps": 20, "ft_eval_episodes": 1, **kw})

@pytest.fixture
def quick_demos(monkeypatch):
    """fine_tune's demonstrations: the smoke config's (80-step) expert successes, collected once a session."""
    real = m.load_or_collect_demos

    def load(task, cfg, log=print):
        return real(task, smoke_cfg(ft_demos=2), log)[: cfg.ft_demos] if cfg.ft_demos else []
    monkeypatch.setattr(m, "load_or_collect_demos", load)
    return load


# ==================================================================================================
# 1. Config, and the runtime: threads, workers, progress lines, Ctrl-C
# ==================================================================================================

def test_the_paper_config_keeps_its_overrides_through_replace_and_the_device_resolves():
    paper = m.Config.paper(n_z=64)
    assert (paper.siren_width, paper.encoder_widths[-1], paper.n_points) == (128, 1024, 1024)
    assert paper.data_pairs_per_type == 10_000
    assert dataclasses.replace(paper, lambda_skel=0.0).lambda_skel == 0.0  # the "no L_skel" ablation
    assert paper.replace(lambda_skel=0.0).siren_width == 128
    assert m.resolve_device(CFG.replace(device="cpu")) == torch.device("cpu")
    assert m.resolve_device(CFG.replace(device="auto")).type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            m.resolve_device(CFG.replace(device="cuda"))
def test_cache_keys_of_the_default_paper_and_smoke_configs_stay_put():
    """Refactoring Config must not rename cached Stage I checkpoints and data sets (a new DATA_FORMAT_VERSION does)."""
    configs = {"default": m.Config(), "paper": m.Config.paper(), "smoke": m.Config().replace(**m.SMOKE)}
    expected = {"default": ("d9f71b0aa6", "8bc5053e9937fb8f", "81ac5500a8882054"),
                "paper": ("5097f445d5", "d89b90d3e11fcab2", "0e2c34a209dcd42c"),
                "smoke": ("93c7b0e137", "edb902b031840cca", "7f807f364ccb6f5e")}
    for name, cfg in configs.items():
        stage1, id6, id10 = expected[name]
        assert m.stage1_dir(cfg).endswith(f"stage1-{stage1}")
        assert m.dataset_path(m.BAND_TYPES[0], cfg).name == f"ID6-CSD1-{id6}.npz"
        assert m.dataset_path(m.BAND_TYPES[4], cfg).name == f"ID10-CSD2-{id10}.npz"

def test_sac_and_stage1_steps_give_the_same_bits_on_one_and_two_torch_threads():
    """configure_runtime's strict MKL mode: equal bits on any thread count, at sizes where MKL splits sums."""
    def after_updates(threads):
        torch.set_num_threads(threads)
        rng = np.random.default_rng(0)
        agent = m.SACAgent(m.PROPRIO_DIM, 4, CFG, lambda: m.FramedEncoder(CFG).eval(), seed=0)
        buf, empty = (m.EpisodeReplay.from_config(CFG, m.PROPRIO_DIM, 4, CFG.n_points) for _ in range(2))
        for _ in range(4):
            buf.add_episode(proprio=rng.normal(size=(21, m.PROPRIO_DIM)).astype(np.float32),
                            points=rng.uniform(-0.1, 0.1, size=(21, CFG.n_points, 3)).astype(np.float32),
                            actions=rng.uniform(-1, 1, size=(20, 4)).astype(np.float32),
                            rewards=rng.normal(size=20).astype(np.float32), terminated=np.zeros(20, dtype=bool))
        for _ in range(2):
            agent.update(buf.sample_transitions(CFG.sac_batch_size, rng),
                         m.assign_keys(buf, empty, agent.key_embeddings, rng, CFG.replace(cl_pool=4)))
        g = torch.Generator().manual_seed(0)
        model = m.INR(CFG, seed=0)
        m.pretrain_step(model, m.make_stage1_optimiser(model, CFG), m.random_stage1_batch(CFG, g), CFG, g)
        return [p.detach().clone() for net in (agent.encoder, agent.critic, agent.actor, model) for p in net.parameters()]
    try:
        one, two = after_updates(1), after_updates(2)
    finally:
        torch.set_num_threads(1)
    assert len(one) == len(two) and all(torch.equal(a, b) for a, b in zip(one, two))

def _slow_or_interrupted_job(job):  # for the test below: module level, so workers can import it
    path, kind = job
    if kind == "interrupt":  # once the slow job runs (workers import this module at their own pace)
        started, deadline = Path(path).parent / "1.started", time.monotonic() + 60.0
        while not started.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        raise KeyboardInterrupt  # as a training does after saving its checkpoint on Ctrl-C
    if kind == "slow":
        Path(path + ".started").write_text("")
        time.sleep(0.5)
    Path(path).write_text("ran")
    return path

def test_parallel_map_ctrl_c_lets_running_jobs_finish_and_starts_no_other(tmp_path):
    # job 0 is interrupted while job 1 runs: the parent hears of it first (results come in order)
    jobs = [(str(tmp_path / str(k)), kind) for k, kind in enumerate(("interrupt", "slow", "quick", "quick"))]
    with pytest.raises(KeyboardInterrupt):  # not a hang: the job's interrupt reaches the parent
        list(m.parallel_map(_slow_or_interrupted_job, jobs, workers=2))
    assert (tmp_path / "1").exists()  # the running job was not killed: it finished
    assert not (tmp_path / "2").exists() and not (tmp_path / "3").exists()  # no job started after

def test_progress_lines_rate_eta_and_final_average(monkeypatch):
    clock = iter([0.0, 5.0, 10.0, 20.0, 30.0, 30.0, 30.0])  # one reading per __init__ and per call
    monkeypatch.setattr(m.time, "perf_counter", lambda: next(clock))
    lines = []
    p = m.Progress(total=100, every=10.0, log=lines.append)
    p(10, loss=1.5)  # t = 5: too soon, nothing
    p(20, loss=1.25)  # t = 10: 20 steps in 10 s
    p(60, loss=1.0)  # t = 20: 40 steps in 10 s, 40 left
    p(100, force=True, loss=0.5)  # t = 30: the final line averages the whole run
    assert lines == ["step 20/100 | 2.0/s | ETA 0.7 min | loss 1.25", "step 60/100 | 4.0/s | ETA 0.2 min | loss 1",
                     "step 100/100 | 3.3/s | ETA 0.0 min | loss 0.5"]
    m.Progress(total=100, every=10.0, log=lines.append, start=100)(100, force=True)  # a finished run resumed: silent
    assert len(lines) == 3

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
        assert m.main(["--task", "sealing"]) == 130 and "interrupted" in capsys.readouterr().err
        assert signal.getsignal(signal.SIGTERM) is unmapped  # restored
    finally:
        signal.signal(signal.SIGTERM, before)
    with m._DeferredInterrupt() as interrupt:  # as in pretrain: the step ends, then it saves
        m._terminate_as_interrupt(signal.SIGTERM, None)
        assert interrupt.pending
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a background job's workers still stop on SIGINT
    try:
        m._pool_init(None)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)
        m._POOL_STOP = None
    monkeypatch.setattr(signal, "getsignal", lambda s: signal.SIG_IGN)  # a job started in the background
    with pytest.raises(KeyboardInterrupt):
        m._terminate_as_interrupt(signal.SIGTERM, None)


# ==================================================================================================
# 2. Geometry utilities: FPS, Chamfer, EMD, medial axis, SDF of a tube, crossings, winding numbers
# ==================================================================================================

def ring(n=55, centre=(0.0, 0.04), radius=0.055, r=0.005):
    """A round band resting on the table (centre z = r)."""
    phi = 2 * np.pi * np.arange(n) / n
    return np.stack([centre[0] + radius * np.cos(phi), centre[1] + radius * np.sin(phi), np.full(n, r)], axis=1)

def figure8(over, n=80, a=0.08, r=0.008):
    """Lemniscate: strand A (indices ~ 0) and B (~ n/2) cross at the origin; `over` is lifted 0.95 d_CSD there."""
    phi = 2 * np.pi * np.arange(n) / n
    wrapped = np.angle(np.exp(1j * (phi - (0.0 if over == "A" else np.pi))))
    z = r + 1.9 * r * np.exp(-((wrapped / 0.5) ** 2))
    return np.stack([a * np.sin(phi), a * np.sin(phi) * np.cos(phi), z], axis=1)

def strand_of(points, centres):
    """'A' or 'B' for each point: the strand of its nearest centre-line node (figure8 indexing)."""
    n = len(centres)
    k = np.argmin(np.linalg.norm(points[:, None] - centres[None], axis=-1), axis=1)
    return np.where(np.minimum(k, n - k) < n // 4, "A", "B")

def central_gradient(f, p, h=1e-7):
    """(N, 3) central differences of the scalar field f at points p."""
    return np.stack([(f(p + h * e) - f(p - h * e)) / (2 * h) for e in np.eye(3)], axis=1)

def test_segment_intersections_against_brute_force():
    xy = np.random.default_rng(0).uniform(-1, 1, (9, 2))
    a, b, ta, tb = m.segment_intersections(xy)
    found, n, t = set(zip(a.tolist(), b.tolist())), len(xy), np.linspace(0, 1, 20001)[:, None]
    for i, j in itertools.combinations(range(n), 2):
        if m.cyclic_distance(i, j, n) > 1:  # brute force: dense samples of each segment change side of the other
            p, q, r, s = xy[i], xy[(i + 1) % n], xy[j], xy[(j + 1) % n]
            side, side2 = m.cross2(s - r, p + t * (q - p) - r), m.cross2(q - p, r + t * (s - r) - p)
            crosses = np.sign(side[0]) != np.sign(side[-1]) and np.sign(side2[0]) != np.sign(side2[-1])
            assert ((i, j) in found) == crosses
    for i, j, s_, t_ in zip(a, b, ta, tb):  # the parameters give the same point on both segments
        point = xy[i] + s_ * (xy[(i + 1) % n] - xy[i])
        np.testing.assert_allclose(point, xy[j] + t_ * (xy[(j + 1) % n] - xy[j]), atol=1e-12)

def test_winding_number():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    assert (m.winding_number(square, (0.5, 0.5)), m.winding_number(square[::-1], (0.5, 0.5))) == (1, -1)
    assert m.winding_number(square, (1.5, 0.5)) == 0

def fps_brute(p, n, start=0):
    chosen = [start]
    while len(chosen) < n:
        chosen.append(int(np.argmax([min(np.linalg.norm(x - p[j]) for j in chosen) for x in p])))
    return np.array(chosen)

def test_fps_matches_brute_force_and_spreads_a_line_and_a_grid():
    p = np.random.default_rng(0).random((40, 3))
    for start in (0, 7):
        idx = farthest_point_sampling(p, 12, start=start)
        assert np.array_equal(idx, fps_brute(p, 12, start)) and len(set(idx.tolist())) == 12
    line = np.stack([np.arange(101.0), np.zeros(101), np.zeros(101)], axis=1)
    assert farthest_point_sampling(line, 5).tolist() == [0, 100, 50, 25, 75]  # ties: lowest index
    g = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3)
    min_pair = lambda q: min(np.linalg.norm(a - b) for a, b in itertools.combinations(q, 2))
    assert min_pair(g[farthest_point_sampling(g, 9)]) >= 4.0 > min_pair(g[:9])  # 9 picks on a 10x10 grid: spacing 4.5

def test_fps_with_fewer_points_repeats_deterministically():
    p = np.random.default_rng(1).random((5, 3))
    idx = farthest_point_sampling(p, 12)
    assert sorted(idx[:5].tolist()) == list(range(5)) and np.array_equal(idx, np.tile(idx[:5], 3)[:12])

def test_chamfer_and_emd_match_brute_force():
    rng = np.random.default_rng(3)
    a, b = rng.random((7, 3)), rng.random((9, 3))
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    assert chamfer_distance(a, b) == pytest.approx(0.5 * (d.min(1).mean() + d.min(0).mean()), abs=1e-12)
    a5, b5 = rng.random((5, 3)), rng.random((5, 3))
    brute = min(np.linalg.norm(a5 - b5[list(perm)], axis=1).mean() for perm in itertools.permutations(range(5)))
    assert earth_movers_distance(a5, b5) == pytest.approx(brute, abs=1e-12)
    assert chamfer_distance(a5, a5) == 0.0 and earth_movers_distance(a5, a5) == 0.0
    for x, y in (rng.random((2, 20, 3)) for _ in range(5)):
        assert earth_movers_distance(x, y) >= chamfer_distance(x, y)  # matched >= nearest

def test_resample_and_medial_axis():
    square = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    expect = [[0, 0, 0], [0.5, 0, 0], [1, 0, 0], [1, 0.5, 0], [1, 1, 0], [0.5, 1, 0], [0, 1, 0], [0, 0.5, 0]]
    assert np.allclose(m.resample_closed_polyline(square, 8), expect, atol=1e-12)
    nodes = m.medial_axis(ring(n=7), CAM.n_medial)
    assert nodes.shape == (CAM.n_medial, 3) == (128, 3) and np.allclose(nodes[0], ring(n=7)[0])
    assert np.abs(tube_sdf(nodes, ring(n=7), 1.0) + 1.0).max() < 1e-12  # on the polyline

def test_tube_sdf_matches_dense_sampling_and_a_torus():
    rng = np.random.default_rng(4)
    c, q = rng.random((12, 3)) * 0.1, rng.random((200, 3)) * 0.12 - 0.01
    s = np.linspace(0, 1, 5001)
    dense = (c[:, None] + s[None, :, None] * (np.roll(c, -1, 0) - c)[:, None]).reshape(-1, 3)
    brute = np.array([np.linalg.norm(dense - x, axis=1).min() for x in q]) - 0.01
    assert np.abs(tube_sdf(q, c, 0.01) - brute).max() < 1e-6 and (brute < 0).any() and (brute > 0).any()
    big, r, z0, n = 0.05, 0.01, 0.02, 400
    phi = 2 * np.pi * np.arange(n) / n
    c = np.stack([big * np.cos(phi), big * np.sin(phi), np.full(n, z0)], axis=1)
    q = np.random.default_rng(5).uniform(-0.08, 0.08, (500, 3)) + [0, 0, z0]
    torus = np.sqrt((np.hypot(q[:, 0], q[:, 1]) - big) ** 2 + (q[:, 2] - z0) ** 2) - r
    assert np.abs(tube_sdf(q, c, r) - torus).max() <= big * (1 - np.cos(np.pi / n)) + 1e-12  # the polygon's sagitta

def test_complete_cloud_is_on_the_outer_surface_with_gradient_normals():
    c, r = figure8("A"), 0.008  # strands interpenetrate by 5 % at the crossing
    p, nrm = complete_cloud(c, r, 3000, np.random.default_rng(6))
    assert p.shape == nrm.shape == (3000, 3) and np.abs(tube_sdf(p, c, r)).max() < 1e-9
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-12)
    err = np.linalg.norm(central_gradient(lambda x: tube_sdf(x, c, r), p) - nrm, axis=1)
    assert np.median(err) < 1e-6 and (err < 1e-4).mean() > 0.999  # bar crease points
    assert np.array_equal(p, complete_cloud(c, r, 3000, np.random.default_rng(6))[0])

def test_complete_cloud_is_uniform_by_area():
    # a torus-like ring: its outer half carries (pi R + 2 r) / (2 pi R) of the area, with the node spheres' share
    big, r, n = 0.05, 0.01, 64
    phi = 2 * np.pi * np.arange(n) / n
    p, _ = complete_cloud(np.stack([big * np.cos(phi), big * np.sin(phi), np.full(n, r)], axis=1), r, 20000,
                          np.random.default_rng(7))
    outer = (np.hypot(p[:, 0], p[:, 1]) > big).mean()
    assert outer == pytest.approx((np.pi * big + 2 * r) / (2 * np.pi * big), abs=0.012)


# ==================================================================================================
# 3. The 2.5D elastic-band simulator
# ==================================================================================================

def two_poles(half_gap=0.07, height=0.03):
    return [m.Obstacle("cylinder", (x, 0.0), radius=0.01, z_top=height) for x in (-half_gap, half_gap)]

def looped_sim(half_twists, band=None, half_gap=0.07):
    band = band or m.BandType(0.10, 0.01)
    return m.BandSim(band, two_poles(half_gap), CFG,
                     centres=m.looped_centres(m.particle_count(band, CFG), half_gap, 0.018, half_twists))

def goto(sim, target, close=None, steps=300, tol=1e-3):
    """Proportional servo of the tip to `target` through the velocity interface (the speed clamp limits it)."""
    close = sim.gripper.closed if close is None else close
    for _ in range(steps):
        d = np.asarray(target, float) - sim.gripper.position
        if np.linalg.norm(d) < tol:
            break
        sim.gripper.command(10 * d, np.zeros(3), close)
        assert sim.step() is None, sim.truncation
    sim.gripper.command(np.zeros(3), np.zeros(3), close)

def grasp(sim, i, lift=None):
    """Close the jaws on particle i from above it, then lift the tip to `lift`."""
    xy = sim.xy()
    goto(sim, [xy[i, 0], xy[i, 1], sim.r], close=False)
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    assert sim.held.any()
    if lift is not None:
        goto(sim, [xy[i, 0], xy[i, 1], lift])

def settle(sim, steps=10):
    for _ in range(steps):
        assert sim.step() is None, sim.truncation

def hooked_band():
    """The smallest band around a pole, grasped at its right tip."""
    pole = m.Obstacle("cylinder", (-0.015, 0.0), radius=0.01, z_top=0.05)
    sim = m.BandSim(m.BandType(0.06, 0.01), [pole], CFG)
    grasp(sim, int(np.argmax(sim.xy()[:, 0])))
    return sim.band, pole, sim

def place(sim, tip):
    """Put the tip at `tip` (3,) directly, as a test set-up."""
    sim.gripper.position[:] = tip
    sim.gripper.body.position = tuple(tip[:2])

def test_a_simulation_does_not_depend_on_what_else_the_process_simulates():
    """Two expert episodes stepped alternately in one process leave each band where it would be alone."""
    def run(tasks_and_seeds, steps=20):
        envs = [m.make_env(task, CFG) for task, _ in tasks_and_seeds]
        obs = [env.reset(seed=seed)[0] for env, (_, seed) in zip(envs, tasks_and_seeds)]
        experts, xy = [m.expert_policy(env) for env in envs], [[] for _ in envs]
        for _ in range(steps):
            for k, env in enumerate(envs):
                obs[k] = env.step(experts[k](obs[k]))[0]
                xy[k].append(env.unwrapped.sim.xy().copy())
        return xy
    both = run([("disentanglement", 3), ("sealing", 4)])
    assert np.array_equal(both[0], run([("disentanglement", 3)])[0]) and np.array_equal(both[1], run([("sealing", 4)])[0])
    assert np.abs(np.diff(both[1], axis=0)).max() > 0  # the bands did move

def test_band_types_and_particle_spacing():
    assert {(b.d_id, b.d_csd) for b in m.BAND_TYPES} == set(itertools.product((0.06, 0.10, 0.14), (0.01, 0.02, 0.03)))
    assert len(m.BAND_TYPES) == 9
    m.BandType(0.083, 0.017)  # any size inside the test range is constructible (outside: BAD_INPUT)
    for band in m.BAND_TYPES:
        assert 2 * band.rest_length / m.particle_count(band, CFG) <= min(2.5 * band.r, band.r + 0.01) + 1e-12

@pytest.mark.parametrize("band", m.BAND_TYPES, ids=str)
def test_rest_shape_is_kept(band):
    sim = m.BandSim(band, cfg=CFG)
    x0 = sim.xy()
    settle(sim)
    assert np.abs(sim.xy() - x0).max() < 1e-6
    np.testing.assert_allclose(sim.z, band.r)  # resting on the table
    assert sim.band_length() == pytest.approx(sim.n * (band.d_id + band.d_csd) * math.sin(math.pi / sim.n), rel=1e-6)

def test_stretch_to_twice_rest_length_and_recover():
    band, _, sim = hooked_band()
    for _ in range(400):  # pull away from the pole until the band is twice its rest length
        if sim.band_length() >= 2 * band.rest_length:
            break
        sim.gripper.command(np.array([CFG.v_max, 0, 0]), np.zeros(3), True)
        assert sim.step() is None, sim.truncation
    stretched = sim.band_length()
    assert stretched >= 2 * band.rest_length
    sim.gripper.command(np.zeros(3), np.zeros(3), False)
    settle(sim, 30)
    assert sim.band_length() < stretched - 0.5 * (stretched - band.rest_length)

@pytest.mark.parametrize("band", m.BAND_TYPES, ids=str)
def test_random_physics_steps_stay_finite(band):
    """600 physics steps, a new random gripper command (full speed, random grasp) at each."""
    rng, sim = np.random.default_rng(1), m.BandSim(band, two_poles(0.13), CFG)
    g = sim.gripper
    for _ in range(600):
        v = rng.uniform(-1, 1, 3) * CFG.v_max + (np.array([0, 0, 0.05]) - g.position) * 2  # stay near the band
        g.command(v, rng.uniform(-1, 1, 3) * CFG.w_max, rng.random() < 0.5)
        sim.physics_step()
        if sim.truncation:
            assert sim.truncation.split(":")[0] in ("overstretch", "topology")
            break
    assert np.isfinite(sim.xy()).all() and np.isfinite(sim.z).all() and np.isfinite(g.proprio()).all()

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
    """A thick band's particle on a box's edge (HIGH, centre past the edge), grasped beside the box and pressed
    down: it goes down with the jaws, LOW, and the box pushes it outward (not a top's height above the jaws)."""
    band = m.BandType(0.10, 0.03)
    r, xy = band.r, m.circle_centres(band, m.particle_count(band, CFG))
    box = m.Obstacle("box", (xy[0, 0] + 0.8 * r + 0.02, 0.0), half_size=(0.02, 0.004), z_top=0.015)
    on_edge = box.footprint_distance(xy) < r
    assert np.flatnonzero(on_edge).tolist() == [0]  # only particle 0 overlaps the box, centre outside
    sim = m.BandSim(band, [box], CFG, centres=np.column_stack([xy, np.where(on_edge, box.z_top + r, r)]))
    assert sim.high[0, 0] and sim.z[0] == pytest.approx(box.z_top + r)
    tip = np.array([xy[0, 0] - 0.0075, 0.0, box.z_top + r])  # the closed jaws' reach clears the box
    place(sim, tip)
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    assert np.flatnonzero(sim.held).tolist() == [0]
    goto(sim, [tip[0], 0.0, r], steps=5)
    settle(sim)
    assert sim.gripper.position[2] == pytest.approx(r)  # the jaws went down beside the box ...
    assert not sim.high[0, 0] and sim.z[0] == pytest.approx(r)  # ... and so did the particle they hold
    assert box.footprint_distance(sim.xy()[:1])[0] > 0.9 * r  # pushed outward, not through

def test_held_particle_never_goes_below_the_table_or_into_the_block():
    env = m.make_env("sealing")
    env.reset(seed=0)
    sim = env.sim
    i = int(np.flatnonzero(~sim.high[:, 0])[0])  # a particle in the channel, on the table
    tip = sim.centres()[i]
    axis = int(np.argmax(np.abs(tip[:2])))
    tip[axis] += np.sign(tip[axis]) * (CFG.gripper_radius + 5e-4)  # beside it: the closed jaws clear the block
    place(sim, tip)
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
    place(sim, sim.centres()[i])
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    sim.gripper.offsets[:, 2] -= 0.01  # held 1 cm lower than the tip, as a tilted grasp holds them
    assert sim.step() is None
    assert sim.held[i] and sim.z[i] >= CFG.groove_height + sim.r - 1e-12  # on the top, not in it

@pytest.mark.parametrize("rounded", [False, True])
def test_a_rounded_rim_tips_off_a_particle_past_its_edge_and_a_square_one_holds_it(rounded):
    """An ID6-CSD1 ring whose leftmost particle rests on a cylinder's top, its centre half a radius past the edge."""
    band = m.BandType(0.06, 0.01)
    ring_xy, r = m.circle_centres(band, m.particle_count(band, CFG)), band.r
    i = int(np.argmin(ring_xy[:, 0]))
    ring_xy[:, 0] += 0.03 + 0.5 * r - ring_xy[i, 0]
    cyl = m.Obstacle("cylinder", (0.0, 0.0), radius=0.03, z_top=0.03, rounded_rim=rounded)
    z = np.where(cyl.footprint_distance(ring_xy) < r, 0.03 + r, r)  # overlapping particles rest on the top
    sim = m.BandSim(band, [cyl], CFG, centres=np.column_stack([ring_xy, z]))
    for _ in range(40):
        sim.physics_step()
    d = cyl.footprint_distance(sim.xy()[i:i + 1])[0]
    if rounded:  # tipped off: LOW on the table and pushed out of the footprint
        assert not sim.high[i, 0] and abs(sim.z[i] - sim.r) < 1e-12 and d > sim.r - 2e-3
    else:  # a square edge keeps holding it (hysteresis)
        assert sim.high[i, 0] and abs(sim.z[i] - (cyl.z_top + sim.r)) < 1e-12 and d < sim.r

# --- crossings and the twist count (rules 1-6) ----------------------------------------------------
def test_strand_cannot_pass_through_strand_at_table_height():
    sim = looped_sim(0, half_gap=0.05)
    xy = sim.xy()
    top = int(np.argmax(xy[:, 1] - np.abs(xy[:, 0])))  # middle of the upper strand
    goto(sim, [xy[top, 0], xy[top, 1] + 0.02, 0.001], close=False)
    goto(sim, [xy[top, 0], -0.04, 0.001], close=False)  # push the upper strand onto the lower
    assert sim.twist() == 0 and sim.truncation is None and not sim.crossings  # they collided: no crossing
    assert len(m.segment_intersections(sim.xy())[0]) == 0

def test_looped_starts_have_the_requested_twist_and_keep_it_under_random_planar_pushes():
    assert [looped_sim(k).twist() for k in (-2, -1, 0, 1, 2)] == [-2, -1, 0, 1, 2]
    rng = np.random.default_rng(3)
    for k in (1, -2):
        sim = looped_sim(k)
        for _ in range(60):
            target = np.r_[rng.uniform(-0.1, 0.1, 2), 0.001]  # tips on the table: pushes
            sim.gripper.command(10 * (target - sim.gripper.position), np.zeros(3), False)
            assert sim.step() is None, sim.truncation
            assert sim.twist() == k
def test_strand_laid_over_another_crosses_by_height():
    sim = looped_sim(0, half_gap=0.05)
    xy = sim.xy()
    top = int(np.argmax(xy[:, 1] - np.abs(xy[:, 0])))
    grasp(sim, top, lift=0.05)
    goto(sim, [xy[top, 0], -0.05, 0.05])  # carried over the lower strand
    goto(sim, [xy[top, 0], -0.05, sim.r])
    crossings, held = sim.crossing_list(), np.flatnonzero(sim.held)
    assert len(crossings) == 2 and sim.twist() == 0  # an R-II pair: signs +1 and -1
    for sa, sb, over, _ in crossings:  # the carried strand (the held one's) is on top
        near_a = m.cyclic_distance(held, sa, sim.n).min() < m.cyclic_distance(held, sb, sim.n).min()
        assert over == (sa if near_a else sb)
    for (a, b), over in sim.crossings.items():
        assert sim.z[over] > sim.z[b if over == a else a]

def test_a_table_strand_next_to_a_crossing_is_not_put_over_a_held_one():
    """Rule 2 refuted by the heights: beside the start's crossing, an over-strand particle on the table meets a held
    under-strand particle 15 mm above it; inheriting the entry would lift it onto it at once: it must collide."""
    sim = looped_sim(1)
    over = max(sim.crossings.values())  # the last particle of the over strand in the entries
    under = min(b if o == a else a for (a, b), o in sim.crossings.items())  # the under strand's first
    q, p = under - 2, over + 2  # each two along its strand from the crossing: rule 2's neighbourhood
    xy, g = sim.xy(), sim.gripper
    place(sim, np.array([*xy[q], sim.r]))
    g.grasp()
    g.position[2] = 0.02
    sim.physics_step()
    assert sim.held[q] and sim.z[q] == pytest.approx(0.02) and sim.z[p] == pytest.approx(sim.r)
    xy = sim.xy()
    away = (xy[p] - xy[q]) / np.linalg.norm(xy[p] - xy[q])
    sim.bodies[p].position = tuple(xy[q] + 1.9 * sim.r * away)  # the table particle against the held one
    sim.physics_step()
    assert sim.crossings.get((min(p, q), max(p, q))) != p and sim.z[p] == pytest.approx(sim.r)  # still on the table
    assert sim.twist() == 1 and sim.truncation is None

def test_a_pair_three_apart_never_gets_a_crossing_entry():
    """Rule 4: a 3-segment loop cannot hold a crossing (it would untwist by itself): a particle on a pole's top and
    the one three along, on the table beside the pole, meet with rule 1's height gap and collide."""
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
    """Rule 5: a curl of four particles whose strands 0-1 and 4-5 cross between particles, ordered only by the entry
    (0, 5). Pulled apart, 0 and 5 separate while the strands still cross: the entry lingers until the curl opens."""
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


def test_rule_5_asks_only_the_segments_next_to_an_entry_as_the_whole_diagram_would():
    """`_needed` reads 16 segment pairs; brute force: every intersection of the whole diagram, with and without
    the entry, on random tangled rings and tables; candidate pairs give the full diagram's hits among them."""
    sim, rng, needed = m.BandSim(m.BAND_TYPES[0], cfg=CFG), np.random.default_rng(0), 0
    for _ in range(40):
        xy = np.cumsum(rng.normal(size=(sim.n, 2)), axis=0)
        xy -= np.linspace(0, 1, sim.n)[:, None] * (xy[-1] - xy[0])  # a closed, tangled ring
        full = m.segment_intersections(xy)
        keys = [(int(a), int(b)) for a, b in zip(*full[:2])] + [tuple(sorted(p)) for p in rng.integers(0, sim.n, (20, 2))]
        sim.crossings = {k: k[rng.integers(2)] for k in keys if m.cyclic_distance(*k, sim.n) > 2}
        for key in sim.crossings:
            rest = {k: v for k, v in sim.crossings.items() if k != key}
            brute = any(sim._segment_order(a, b, rest) != sim._segment_order(a, b, sim.crossings)
                        for a, b in zip(*sim._diagram_intersections(xy)))
            assert sim._needed(key, xy) == brute
            needed += brute
        pairs = rng.integers(0, sim.n, (2, 200))
        got = m.segment_intersections(xy, pairs[::-1])  # either order in, a < b out
        want = set(zip(*full[:2])) & {tuple(sorted(p)) for p in pairs.T.tolist()}
        assert set(zip(*got[:2])) == want
    assert needed > 100

# ==================================================================================================
# 4. The Panda velocity interface: clamps, obstacles, yaw events, the real-robot adapter
# ==================================================================================================

def test_constant_twist_integrates_to_expected_pose():
    sim = m.BandSim(m.BAND_TYPES[0], cfg=CFG)
    g = sim.gripper
    g.position[:] = [0.0, 0.0, 0.1]
    v, w = np.array([0.02, -0.01, 0.005]), np.array([0.1, -0.2, 0.3])
    g.command(v, w, False)
    for _ in range(10):
        sim.step()
    np.testing.assert_allclose(g.position, [0.02, -0.01, 0.105], atol=1e-9)
    assert (g.rotation * m.Rotation.from_rotvec(w * 1.0).inv()).magnitude() < 1e-9  # constant world-frame w, 1 s
    p = g.proprio()
    assert p.shape == (m.PROPRIO_DIM,)
    np.testing.assert_allclose(p[7:10], v, atol=1e-7)
    np.testing.assert_allclose(p[10:13], w, atol=1e-7)

def test_rotation_increments_compose_in_the_world_frame():
    """w is a world-frame angular velocity: a turn about x, then about z, ends at Rz Rx (a body-frame one at Rx Rz)."""
    sim = m.BandSim(m.BAND_TYPES[0], cfg=CFG)
    g = sim.gripper
    for w in ([1.5, 0.0, 0.0], [0.0, 0.0, 1.5]):
        g.command(np.zeros(3), np.array(w), False)
        for _ in range(5):  # 0.5 s: 0.75 rad each
            sim.step()
    rx, rz = m.Rotation.from_rotvec([0.75, 0.0, 0.0]), m.Rotation.from_rotvec([0.0, 0.0, 0.75])
    assert ((rz * rx) * g.rotation.inv()).magnitude() < 1e-9
    assert ((rx * rz) * g.rotation.inv()).magnitude() > 0.1  # the orders are told apart here
    s, c = math.sin(0.75), math.cos(0.75)  # by hand: Rx tips z to (0, -sin, cos), Rz turns that
    np.testing.assert_allclose(g.rotation.apply([0.0, 0.0, 1.0]), [s * s, -c * s, c], atol=1e-9)

def test_speed_and_workspace_clamps():
    sim = m.BandSim(m.BAND_TYPES[0], cfg=CFG)
    g = sim.gripper
    g.command(np.array([10.0, 0, 0]), np.array([0, 0, 50.0]), False)
    assert np.linalg.norm(g.v) == pytest.approx(CFG.v_max) and np.linalg.norm(g.w) == pytest.approx(CFG.w_max)
    for _ in range(100):
        sim.step()
    assert g.position[0] == pytest.approx(CFG.workspace_hi[0])
    g.command(np.array([0, 0, -1.0]), np.zeros(3), False)
    for _ in range(30):
        sim.step()
    assert g.position[2] == pytest.approx(CFG.workspace_lo[2])

def tip_path(sim, start, v, close, physics_steps):
    """The tip after each physics step under the constant command v from `start`; asserts it never beats v_max."""
    sim.gripper.position[:] = start
    sim.gripper.command(np.asarray(v, dtype=float), np.zeros(3), close)
    path = []
    for _ in range(physics_steps):
        sim.physics_step()
        path.append(sim.gripper.position.copy())
    assert np.linalg.norm(np.diff(np.vstack([start, path]), axis=0), axis=1).max() <= CFG.v_max * CFG.dt + 1e-12
    return np.array(path)

def test_gripper_is_kept_out_of_obstacles():
    pole = m.Obstacle("cylinder", (0.1, 0.0), radius=0.02, z_top=0.05)
    sim = m.BandSim(m.BAND_TYPES[0], [pole], CFG)
    sim.gripper.position[:] = [0.0, 0.0, 0.01]
    sim.gripper.command(np.array([CFG.v_max, 0, 0]), np.zeros(3), False)
    for _ in range(20):
        sim.step()
        assert pole.footprint_distance(sim.gripper.position[None, :2])[0] >= CFG.gripper_radius - 1e-9

def test_jaws_lowered_onto_an_obstacle_top_stop_on_it_without_a_jump():
    """Closed jaws over a pole's edge, lowered at full speed, stop with their reach r on the top, never sideways."""
    pole = m.Obstacle("cylinder", (0.0, 0.0), radius=0.02, z_top=0.03)
    sim = m.BandSim(m.BAND_TYPES[0], [pole], CFG)
    path = tip_path(sim, np.array([0.015, 0.0, 0.05]), [0.0, 0.0, -CFG.v_max], True, 60)  # 5 mm inside the edge
    np.testing.assert_allclose(path[-1], [0.015, 0.0, pole.z_top + sim.r], atol=1e-12)

def test_jaws_driven_into_an_obstacle_side_stop_there_and_climb_over_it():
    """Open jaws driven diagonally into a box's side: x-y stops at the clearance while z goes on, then over the top."""
    box = m.Obstacle("box", (0.1, 0.0), half_size=(0.02, 0.02), z_top=0.02)
    path = tip_path(m.BandSim(m.BAND_TYPES[0], [box], CFG), np.array([0.07, 0.0, 0.0]),
                    CFG.v_max * np.array([1.0, 0.0, 1.0]) / math.sqrt(2), False, 60)
    gap, below = box.footprint_distance(path[:, :2]), path[:, 2] < box.z_top
    assert (gap[below] >= CFG.gripper_radius - 1e-12).all()  # never inside while below the top
    assert (gap[below] < CFG.gripper_radius + CFG.v_max * CFG.dt).sum() > 10  # it stopped at the side
    assert gap[-1] < 0 and path[-1, 2] > box.z_top  # and then went over it

def test_jaws_closed_against_a_wall_back_out_but_never_press_deeper():
    """Closed 5 mm from a wall, the jaws' reach is inside it: toward the wall the tip stays, away it moves."""
    box = m.Obstacle("box", (0.1, 0.0), half_size=(0.02, 0.02), z_top=0.02)
    sim, start = m.BandSim(m.BAND_TYPES[0], [box], CFG), np.array([0.075, 0.0, 0.0])
    np.testing.assert_array_equal(tip_path(sim, start, [CFG.v_max, 0.0, 0.0], True, 5)[-1], start)
    path = tip_path(sim, start, [-CFG.v_max, 0.0, 0.0], True, 10)
    assert path[-1, 0] == pytest.approx(start[0] - 10 * CFG.v_max * CFG.dt)

class FakeRobot:
    """The callables RealRobotAdapter drives, on a simulated clock."""

    def __init__(self):
        self.t, self.sent, self.x = 0.0, [], np.array([0.0, 0.0, 0.1])
        self.clock, self.sleep = (lambda: self.t), (lambda s: setattr(self, "t", self.t + s))
        self.send = lambda v, w, close: self.sent.append((self.t, np.array(v), np.array(w), close))
        self.state = lambda: (self.x, np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros(3), 0.0)

def test_real_adapter_clamps_rate_and_watchdog():
    robot = FakeRobot()
    adapter = m.RealRobotAdapter(robot.send, robot.state, CFG, clock=robot.clock, sleep=robot.sleep)
    adapter.command([1.0, 0, 0], [0, 0, 9.0], True)
    assert np.linalg.norm(robot.sent[-1][1]) == pytest.approx(CFG.v_max)
    assert np.linalg.norm(robot.sent[-1][2]) == pytest.approx(CFG.w_max)
    adapter.tick()
    assert robot.t == pytest.approx(1 / CFG.control_hz) and adapter.watchdog_fired == 0  # slept the period's rest
    robot.t += 1.0  # the policy went quiet
    adapter.tick()
    assert adapter.watchdog_fired == 1 and np.all(robot.sent[-1][1] == 0) and np.all(robot.sent[-1][2] == 0)
    assert robot.sent[-1][3] is True  # the jaws keep their state
    robot.x = np.array(CFG.workspace_hi)  # at the workspace edge, outward motion is cut
    adapter.command([0.05, 0, -0.05], [0, 0, 0], True)
    np.testing.assert_allclose(robot.sent[-1][1], [0, 0, -0.05])
    assert adapter.proprio().shape == (m.PROPRIO_DIM,)

# --- yaw: one jaw event per half turn of a lifted lobe --------------------------------------------
def yaw(sim, angle):
    """Turn the closed gripper about z by `angle` at full angular speed, then settle."""
    for _ in range(round(abs(angle) / (CFG.w_max * CFG.dt * CFG.substeps))):
        sim.gripper.command(np.zeros(3), np.array([0, 0, math.copysign(CFG.w_max, angle)]), True)
        assert sim.step() is None, sim.truncation
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    settle(sim, 5)

def grasp_right_tip_and_lift(sim, lift=0.09, pull_to=0.11):
    """Grasp the right lobe at its tip, lift it above the pole and pull it taut."""
    grasp(sim, int(np.argmax(sim.xy()[:, 0])), lift=lift)
    goto(sim, [pull_to, 0.0, lift])

def put_back_and_release(sim, x=0.10):
    goto(sim, [x, 0.0, 0.09])
    goto(sim, [x, 0.0, 0.005])
    sim.gripper.command(np.zeros(3), np.zeros(3), False)
    settle(sim)

def turn_lifting(sim, angle):
    """Turn the jaws by `angle`, lifting 1 cm at a time while the turn waits; returns the waiting reasons seen."""
    yaw(sim, angle)
    waits = []
    while sim.gripper.pending_passages:
        waits.append(sim.gripper.yaw_status)
        goto(sim, sim.gripper.position + [0.0, 0.0, 0.01])
    return waits

def test_half_turns_count_the_same_either_way():
    deg = math.radians
    assert [m.half_turns(deg(a)) for a in (3, -3, 177, -177, 179, -179, 359, -359)] == [0, 0, 0, 0, 1, -1, 2, -2]
    sim = looped_sim(1)
    grasp_right_tip_and_lift(sim)
    sim.gripper.command(np.zeros(3), np.array([0, 0, -0.05]), True)  # a 5-degree wiggle
    sim.step()
    assert sim.gripper.pending_passages == [] and sim.events == 0

@pytest.mark.parametrize("k", [-1, 0, 1])
def test_lobe_lifted_off_pole_and_put_back_keeps_twist(k):
    sim = looped_sim(k)
    grasp_right_tip_and_lift(sim)
    assert sim.twist() == k
    put_back_and_release(sim)
    assert sim.twist() == k and sim.events == 0

@pytest.mark.parametrize("k, turn", [(0, 1), (0, -1), (1, 1), (-1, -1)])
def test_a_turn_of_the_lifted_lobe_adds_a_half_twist_and_turning_back_leaves_no_crossing(k, turn):
    """From T = k a turn adds one half twist (in k's own direction too: a real twist); turns back undo it, entries too."""
    sim = looped_sim(k)
    grasp_right_tip_and_lift(sim)
    turn_lifting(sim, turn * math.pi)
    assert sim.twist() == k + turn and sim.events == 1
    if k == 0:  # from an untwisted band: the one new crossing
        assert len(sim.crossing_list()) == 1
    for expected in range(k, -turn, -turn):  # back to 0, one half twist at a time
        turn_lifting(sim, -turn * math.pi)
        assert sim.twist() == expected
    assert sim.events == 1 + abs(k + turn) and sim.crossing_list() == []
    put_back_and_release(sim)
    assert sim.twist() == 0

@pytest.mark.parametrize("k", [-2, 1])  # both signs, one and two half twists (turning back above: the rest)
def test_yaw_the_right_way_removes_half_twists_around_the_pole_moving_the_lifted_lobe_only(k):
    """The turn waits, and says why, while part of the lobe rests on the table, and runs once it is lifted, moving
    no resting particle; carried out beyond the pole and lowered, the lobe goes back around it."""
    sim, moves = looped_sim(k), []
    event = sim.jaw_event

    def recording(direction):
        xy, resting = sim.xy(), ~sim.held & (sim.z <= sim._floor + 1e-4)
        fired = event(direction)
        if fired:
            moves.append(np.linalg.norm(sim.xy() - xy, axis=1)[resting].max())
        return fired
    sim.jaw_event = recording
    grasp(sim, int(np.argmax(sim.xy()[:, 0])), lift=0.03 + sim.r + 0.007)
    waits = []
    for expected in range(abs(k) - 1, -1, -1):
        waits += turn_lifting(sim, -np.sign(k) * math.pi)
        assert sim.twist() == np.sign(k) * expected
    assert waits and all(w.startswith("waiting: ") and "lift it higher" in w for w in waits)
    assert len(moves) == abs(k) and max(moves) < 1e-9
    x = sim.obstacles[1].center[0] + 0.01 + 3 * sim.band.d_csd + 0.02  # out beyond the pole
    goto(sim, [x, 0.0, sim.gripper.position[2]])
    goto(sim, [x, 0.0, sim.r])
    sim.gripper.command(np.zeros(3), np.zeros(3), False)
    settle(sim)
    assert sim.twist() == 0 and sim.events == abs(k)
    assert all(abs(m.winding_number(sim.xy(), pole.center)) == 1 for pole in sim.obstacles)  # around both poles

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
    assert sim.events == 0  # the lobe is still around its pole
    _, _, _, _, info = env.step(np.array([0, 0, 0, 0, -1], dtype=np.float32))
    assert info["yaw"].startswith("dropped: 1 half turn(s)") and info["twist"] == 1
    assert env.step(np.array([0, 0, 0, 0, -1], dtype=np.float32))[4]["yaw"] is None


# ==================================================================================================
# 5. Depth camera: partial observations, against sphere tracing and brute force
# ==================================================================================================

def line_of_sight(cam, targets, n_samples):
    """(T, n_samples, 3) points from the camera centre to each target (endpoints excluded)."""
    s = np.linspace(0.0, 1.0, n_samples + 2)[1:-1]
    return cam.origin + s[None, :, None] * (targets[:, None, :] - cam.origin)

def obstacle_sdf(p, ob):
    zm, hz = 0.5 * (ob.z_top + ob.z_bottom), 0.5 * (ob.z_top - ob.z_bottom)
    if ob.kind == "box":
        q = np.abs(p - [ob.center[0], ob.center[1], zm]) - [ob.half_size[0], ob.half_size[1], hz]
    else:
        q = np.stack([np.hypot(p[:, 0] - ob.center[0], p[:, 1] - ob.center[1]) - ob.radius, np.abs(p[:, 2] - zm) - hz], 1)
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)

def sphere_trace(cam, c, r, obstacles, steps=400):
    """Ranges t (H*W,) and state (0 not converged, 1 hit, 2 escaped) by sphere tracing the exact scene SDF."""
    t, state = np.zeros(len(cam.rays)), np.zeros(len(cam.rays), dtype=int)
    for _ in range(steps):
        act = np.flatnonzero(state == 0)
        if len(act) == 0:
            break
        p = cam.origin + t[act, None] * cam.rays[act]
        d = np.min([tube_sdf(p, c, r)] + [obstacle_sdf(p, ob) for ob in obstacles], axis=0)
        state[act[d < 1e-9]] = 1
        t[act] += np.where(d < 1e-9, 0.0, d)
        state[act[(t[act] > 2.0) & (d >= 1e-9)]] = 2
    return t, state

def test_camera_geometry():
    cam = DepthCamera(CAM)
    u, v, z = project(cam, np.array([CAM.cam_target]))
    assert (u[0], v[0]) == pytest.approx((CAM.cam_width / 2, CAM.cam_height / 2), abs=1e-9)
    assert z[0] == pytest.approx(np.linalg.norm(np.subtract(CAM.cam_target, CAM.cam_position)))
    pix = np.array([0, 17, CAM.cam_width * 40 + 99, CAM.cam_width * CAM.cam_height - 1])
    u, v, _ = project(cam, cam.origin + 0.3 * cam.rays[pix])
    assert np.allclose(u, pix % CAM.cam_width + 0.5) and np.allclose(v, pix // CAM.cam_width + 0.5)
    span = np.arccos(cam.rays[CAM.cam_width // 2] @ cam.rays[-CAM.cam_width // 2])
    half = np.tan(np.radians(CAM.cam_fov_y_deg) / 2) * (CAM.cam_height - 1) / CAM.cam_height
    assert span == pytest.approx(2 * np.arctan(half), abs=1e-3)
    u0, v0, _ = project(cam, np.array([[0.05, 0, 0], [0, 0, 0.05]]))  # x right, z up in the image
    assert u0[0] > CAM.cam_width / 2 and v0[1] < CAM.cam_height / 2

def test_depth_image_matches_sphere_tracing():
    cam, c, r = DepthCamera(Config(cam_width=48, cam_height=48)), figure8("A"), 0.008
    obstacles = [Obstacle("cylinder", (0.0, -0.06), z_bottom=0.0, z_top=0.08, radius=0.01),
                 Obstacle("box", (0.0, 0.09), z_bottom=-0.01, z_top=0.03, half_size=(0.12, 0.01)),
                 Obstacle("cylinder", (0.13, -0.05), z_bottom=0.0, z_top=0.05, radius=0.05)]
    t, state = sphere_trace(cam, c, r, obstacles)
    depth, hit, esc = depth_image(cam, c, r, obstacles).ravel(), state == 1, state == 2
    assert (state == 0).mean() < 0.01 and hit.sum() > 200 and esc.sum() > 200  # a few grazing rays may not converge
    assert np.abs(depth[hit] - t[hit] * (cam.rays @ cam.forward)[hit]).max() < 1e-6 and np.isinf(depth[esc]).all()
    _, pix = cam.visible_points(c, r, obstacles)  # the band's visible pixels: the traced hits on the band
    band = hit & (np.abs(tube_sdf(cam.origin + t[:, None] * cam.rays, c, r)) < 1e-8)
    assert set(np.flatnonzero(band).tolist()) <= set(pix.tolist()) <= set(np.flatnonzero(band | (state == 0)).tolist())
    assert (hit & ~band).sum() > 100  # obstacle pixels, some of them in front of the band

def test_band_reaching_behind_the_camera_is_rendered_exactly():
    # two segments run from 0.1 m behind the camera to 0.2 m ahead of it, passing 1.5 cm above and below it
    cam = DepthCamera(Config(cam_width=32, cam_height=32))
    rear, front, dn = -0.1 * cam.forward, 0.2 * cam.forward - 0.02 * cam.right, cam.down
    c = cam.origin + np.array([rear + 0.015 * dn, front + 0.015 * dn, front - 0.015 * dn, rear - 0.015 * dn])
    t, state = sphere_trace(cam, c, 0.008, [])
    depth, hit = depth_image(cam, c, 0.008, []).ravel(), state == 1
    assert hit.sum() > 20 and (state == 0).mean() < 0.01
    assert np.abs(depth[hit] - t[hit] * (cam.rays @ cam.forward)[hit]).max() < 1e-6 and np.isinf(depth[state == 2]).all()

def test_observation_lies_on_the_camera_facing_surface_is_deterministic_and_handles_too_few_pixels():
    cam, c, r = DepthCamera(CAM), ring(), 0.005
    p = cam.observe(c, r, [], 256)
    assert p.shape == (256, 3) and np.abs(tube_sdf(p, c, r)).max() < 1e-9 and len(np.unique(p, axis=0)) == 256
    assert np.array_equal(p, cam.observe(c, r, [], 256))
    outward = central_gradient(lambda x: tube_sdf(x, c, r), p)
    assert (np.einsum("ij,ij->i", outward, cam.origin - p) > -1e-6).all()  # only the camera-facing half is seen
    lid = Obstacle("box", (0.0, 0.04), z_bottom=0.0, z_top=0.05, half_size=(0.1, 0.1))  # band inside a box: zeros
    p, visible = cam.observe(c, r, [lid], 128, return_visible_count=True)
    assert visible == 0 and p.shape == (128, 3) and not p.any()
    seen, _ = cam.visible_points(c, r, [])  # fewer band pixels than points: all of them, repeated
    p, visible = cam.observe(c, r, [], len(seen) + 50, return_visible_count=True)
    assert visible == len(seen) and p.shape == (len(seen) + 50, 3)
    assert np.array_equal(np.unique(p, axis=0), np.unique(seen, axis=0))
def test_pole_in_front_hides_part_of_the_band():
    cam, c, r = DepthCamera(CAM), ring(), 0.005
    pole = Obstacle("cylinder", (0.0, -0.04), z_bottom=0.0, z_top=0.08, radius=0.01)
    surf, nrm = complete_cloud(c, r, 4000, np.random.default_rng(8))
    seen_free, seen_pole = cam.visible_points(c, r, [])[0], cam.visible_points(c, r, [pole])[0]
    # truth by ray marching: the line of sight crosses the pole shrunk by e, so all within e of the target is hidden
    e, ray = 0.004, line_of_sight(cam, surf, 2000)
    core = ((np.hypot(ray[..., 0] - pole.center[0], ray[..., 1] - pole.center[1]) < pole.radius - e)
            & (ray[..., 2] < pole.z_top - e)).any(axis=1)
    assert core.sum() >= 20 and cKDTree(seen_pole).query(surf[core])[0].min() > e
    # without the pole, the same points (those facing the camera) are seen: no holes
    facing = np.einsum("ij,ij->i", nrm, cam.origin - surf) > 0.3 * np.linalg.norm(cam.origin - surf, axis=1)
    assert (core & facing).sum() >= 10 and cKDTree(seen_free).query(surf[core & facing])[0].max() < 0.004
    assert len(seen_pole) < len(seen_free) and cKDTree(seen_free).query(seen_pole)[0].max() < 1e-12  # only removes

def test_strand_over_strand_hides_the_under_strand():
    cam, r, c = DepthCamera(CAM), 0.008, figure8("A")
    surf, _ = complete_cloud(c, r, 6000, np.random.default_rng(9))
    seen, _ = cam.visible_points(c, r, [])
    under = surf[(strand_of(surf, c) == "B") & (np.hypot(surf[:, 0], surf[:, 1]) < 4 * r)]
    # truth: the line of sight runs through the core (sdf < -e) of the tube above the under strand's top (strand A)
    e, ray = 0.003, line_of_sight(cam, under, 1500)
    near = ray[..., 2] < 4 * r
    sdf = np.full(near.shape, np.inf)
    sdf[near] = tube_sdf(ray[near], c, r)
    hidden = ((sdf < -e) & (ray[..., 2] > 2 * r + e)).any(axis=1)
    assert hidden.sum() >= 10 and cKDTree(seen).query(under[hidden])[0].min() > e

def test_twist_direction_is_visible_in_the_cloud():
    cam, r, ca, cb = DepthCamera(CAM), 0.008, figure8("A"), figure8("B")
    assert np.array_equal(ca[:, :2], cb[:, :2])  # same top-down silhouette
    pa, pb = cam.observe(ca, r, [], 256), cam.observe(cb, r, [], 256)
    assert chamfer_distance(pa, pb) > 0.001
    for p, c, top in ((pa, ca, "A"), (pb, cb, "B")):
        near = p[np.hypot(p[:, 0], p[:, 1]) < 2 * r]
        highest = near[np.argmax(near[:, 2])]
        assert strand_of(highest[None], c)[0] == top and highest[2] > 3.5 * r  # the lifted strand's top (centre 2.9 r)

def test_a_simulated_plus_and_minus_half_twist_share_a_silhouette_not_a_cloud_and_occlusion_hides_a_part():
    plus, minus = looped_sim(1), looped_sim(-1)
    assert plus.twist() == 1 and minus.twist() == -1
    np.testing.assert_allclose(plus.xy(), minus.xy(), atol=1e-12)  # same x-y silhouette
    assert not np.allclose(plus.z, minus.z)  # ... but the other strand is on top
    cam = DepthCamera(CFG)
    (sa, sb, over_plus, _), = plus.crossing_list()
    (_, _, over_minus, _), = minus.crossing_list()
    assert over_plus != over_minus and {sa, sb} == {over_plus, over_minus}
    clouds = [cam.observe(s.centres(), s.r, s.obstacles, CFG.n_points) for s in (plus, minus)]
    near = [p[np.linalg.norm(p[:, :2] - plus.xy()[sa], axis=1) < 0.02] for p in clouds]
    assert chamfer_distance(*near) > 2e-3  # the clouds near the crossing differ
    c = plus.centres()
    assert np.abs(tube_sdf(clouds[0], c, plus.r)).max() < 1e-6
    complete, _ = complete_cloud(c, plus.r, CFG.n_complete, np.random.default_rng(0))
    d, _ = cKDTree(cam.visible_points(c, plus.r, plus.obstacles)[0]).query(complete)
    assert (d > 3e-3).mean() > 0.2  # undersides, the pole-hidden side and the crossing's under strand
    assert m.medial_axis(c, CFG.n_medial).shape == (CFG.n_medial, 3)
# ==================================================================================================
# 6. Tasks: sealing, installation, disentanglement as gymnasium environments
# ==================================================================================================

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

def moved_onto_the_top(centres, i, obstacle, r, depth):
    """centres with particle i pulled toward `obstacle`'s axis until `depth` inside its rim, resting on its top."""
    out, c = centres.copy(), np.asarray(obstacle.center)
    d = out[i, :2] - c
    out[i, :2], out[i, 2] = c + d / np.linalg.norm(d) * (obstacle.radius - depth), obstacle.z_top + r
    return out

@pytest.mark.parametrize("task", m.TASKS)
def test_env_checker_and_seeded_resets(task):
    from gymnasium.utils.env_checker import check_env
    env = gymnasium.make(f"inr_dom/{task.capitalize()}-v0")
    check_env(env.unwrapped, skip_render_check=True)
    a, b = env.reset(seed=7)[0], env.reset(seed=7)[0]
    assert all(np.array_equal(a[key], b[key]) for key in a)
    assert not np.array_equal(a["points"], env.reset(seed=8)[0]["points"])
    action, steps = env.action_space.sample(), []
    for _ in range(2):
        env.reset(seed=7)
        steps.append(env.step(action))
    np.testing.assert_array_equal(steps[0][0]["points"], steps[1][0]["points"])
    assert steps[0][1] == steps[1][1]

@pytest.mark.parametrize("task", m.TASKS)
def test_reset_is_never_a_success_even_where_the_papers_cd_check_passes(task):
    """The CD check cannot see the twist's sign: disentanglement starts pass it, and are no success."""
    env, fooled = m.make_env(task), 0
    for seed in range(90_000, 90_012):
        _, info = env.reset(seed=seed)
        assert not info["success"]
        fooled += info["cd_check"]
    assert fooled > 0 if task == "disentanglement" else fooled == 0

@pytest.mark.parametrize("seed", range(4))
def test_sealing_start_has_one_corner_out_of_the_groove(seed):
    """Default start: the band lies along the channel but one contiguous run, taut straight across one corner of the
    block's top (HIGH); with seal_arc >= 1 all of it lies on the top."""
    env = m.make_env("sealing")
    env.reset(seed=seed)
    sim = env.unwrapped.sim
    on_top, xy = sim.high[:, sim.obstacle_class[0]], sim.xy()
    assert 0.1 * sim.n < on_top.sum() < CFG.seal_arc * sim.n
    assert np.count_nonzero(on_top != np.roll(on_top, 1)) == 2  # one contiguous run
    run = np.roll(xy, -int(np.argmax(on_top & ~np.roll(on_top, 1))), axis=0)[:on_top.sum()]  # in order
    assert sim.obstacles[0].footprint_distance(run[len(run) // 2][None])[0] < 0  # its middle: on the top
    chord = xy[on_top] - xy[on_top].mean(0)  # straight: one principal direction
    assert np.linalg.svd(chord, compute_uv=False)[1] < 0.05 * np.linalg.norm(chord)
    h_in, width = env.unwrapped.groove(sim.band)
    assert np.abs(xy[~on_top]).max() <= h_in + width  # the rest inside the outer walls, in the channel
    whole = m.make_env("sealing", CFG.replace(seal_arc=1.0)).unwrapped
    whole.reset(seed=seed)
    assert whole.sim.high[:, whole.sim.obstacle_class[0]].mean() > 0.5

def test_true_state_is_the_resampled_band_its_twist_and_the_grasp():
    env = m.make_env("disentanglement", CFG)
    assert env.reset(seed=0, options={"half_twists": np.int64(-2)})[1]["twist"] == -2  # any integer type
    state = env.true_state()
    assert state.shape == (3 * CFG.privileged_nodes + 2,) and state.dtype == np.float32
    nodes = m.resample_closed_polyline(env.sim.centres(), CFG.privileged_nodes)
    np.testing.assert_allclose(state[:-2], nodes.ravel(), atol=1e-7)
    assert state[-2] == -2 and state[-1] == 0.0
    env.sim.held[3] = True
    assert env.true_state()[-1] == 1.0
    view = m.privileged_view(env)({"proprio": np.arange(m.PROPRIO_DIM, dtype=np.float32), "points": None})
    assert list(view) == ["proprio"] and view["proprio"][m.PROPRIO_DIM:].tolist() == env.true_state().tolist()

def test_render_draws_the_scene():
    env = m.make_env("disentanglement", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (240, 240, 3) and img.dtype == np.uint8
    assert (img[..., 2] > img[..., 0] + 60).sum() > 100  # blue band pixels
    grey = (img[..., 0] == img[..., 1]) & (img[..., 1] == img[..., 2]) & (img[..., 0] < 200)
    assert grey.sum() > 20  # the poles

def test_reward_is_eq5_by_hand():
    env = m.make_env("sealing")
    env.reset(seed=0)
    obs, reward, *_, info = env.step(np.zeros(4, dtype=np.float32))
    d = np.linalg.norm(obs["points"].astype(np.float64)[:, None] - env.p_des.astype(np.float64)[None], axis=-1)
    cd = (d.min(1).mean() + d.min(0).mean()) / 2
    assert info["cd"] == pytest.approx(cd, rel=1e-6) and reward == pytest.approx(-CFG.reward_alpha * cd, rel=1e-6)
    assert not info["success"] and info["cd_check"] == (cd <= CFG.delta_sealing)
    assert m.reward_eq5(True, 0.003, 100.0) == pytest.approx(100 - 0.3)
    assert m.reward_eq5(False, 0.003, 100.0) == pytest.approx(-0.3)  # the indicator is success, not CD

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
    assert terminated and not truncated and not info["success"] and info["cd"] != info0["cd"]
    assert reward == pytest.approx(-100.0 - cfg.reward_alpha * max(info["cd"], info0["cd"]) * (10 - 4 + 1), rel=1e-12)
    for cd, cd_start in ((0.002, 0.001), (0.001, 0.002)):
        assert m.reward_guard(cd, cd_start, 100.0, 7) == pytest.approx(-100 - 100 * 0.002 * 7)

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
    with pytest.raises(RuntimeError, match=f"ended \\({'overstretch' if ending == 'guard' else ending}\\).*reset"):
        env.step(idle)
    env.reset(seed=0)
    assert env.step(idle)[2:4] == (False, False)

# --- each success term: a goal state that lacks only that term ------------------------------------
@pytest.mark.parametrize("task", m.TASKS)
def test_the_settled_goal_is_a_success_but_not_with_closed_jaws_a_held_particle_or_a_fired_guard(task):
    env = goal_state_env(task)
    info = info_now(env)
    assert info["success"] and info["cd"] == 0.0 and info["cd_check"]
    sim = env.sim
    sim.gripper.command(np.zeros(3), np.zeros(3), True)  # closed on nothing
    assert not sim.held.any() and not info_now(env)["success"]
    sim.gripper.command(np.zeros(3), np.zeros(3), False)
    assert info_now(env)["success"]
    sim.truncation = "topology: planted"
    assert not info_now(env)["success"]
    sim.truncation = None
    place(sim, sim.centres()[0])  # the tip on a particle: closing grasps it
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    assert sim.held.any() and not info_now(env)["success"]

def test_success_needs_the_band_at_rest_all_step():
    """The rest term reads the step's peak speed: a kick along the ring that dies out within the step is no success
    (slower than task_rest_speed at the step's end); the next step, quiet throughout, is a success again."""
    sim = goal_state_env("disentanglement").sim  # the goal is the band at rest
    before = sim.centres()
    for _ in range(10):
        sim.step()
    assert np.abs(sim.centres() - before).max() < 1e-3 and sim.max_speed() <= CFG.task_rest_speed
    env = goal_state_env("installation")
    sim, rest = env.sim, CFG.task_rest_speed
    sim.bodies[0].velocity = (0.05, 0.0)
    assert not info_now(env)["success"]  # moving now
    radial = sim.xy()[0] - np.asarray(sim.obstacles[0].center)
    sim.bodies[0].velocity = tuple(10 * rest * np.array([-radial[1], radial[0]]) / np.linalg.norm(radial))
    assert sim.step() is None
    assert sim.max_speed() < rest / 2 and sim.peak_speed > 1.5 * rest  # died out within the step
    assert not info_now(env)["success"]
    assert sim.step() is None and sim.peak_speed < rest and info_now(env)["success"]

def test_sealing_needs_every_corner_off_the_block_and_the_band_around_it():
    env, band, obstacles, goal = goal_scene("sealing")
    corner = int(np.argmax(goal[:, 0] + goal[:, 1]))  # the (+x, +y) corner of the channel
    for i in (corner - 1, corner, corner + 1):  # three particles pulled in onto the block's top
        i %= len(goal)
        goal[i, :2] -= np.sign(goal[i, :2]) * (band.r + 0.004)
        goal[i, 2] = CFG.groove_height + band.r
    env.sim = m.BandSim(band, obstacles, CFG, centres=goal)
    info = info_now(env)
    assert info["seated"] < 1 and not info["success"] and info["cd_check"]  # the paper's check would count it
    env = goal_state_env("sealing")
    assert env.goal_reached({"seated": 1.0})
    xy = env.sim.xy()
    side = xy[xy[:, 1] < xy[:, 1].min() + 1e-3]  # one straight side of the channel, folded double
    folded = np.concatenate([side, side[::-1] - [0.0, 2 * env.sim.r]])
    env.sim.xy = lambda: folded
    assert m.winding_number(folded, (0.0, 0.0)) == 0 and not env.goal_reached({"seated": 1.0})

def test_installation_needs_every_particle_below_the_rim():
    """`encircles` needs all particles LOW: one on the cylinder's top, the rest seated around it, is no goal."""
    env, band, obstacles, goal = goal_scene("installation")  # the geometric goal, clear of the obstacles
    env.sim = m.BandSim(band, obstacles, CFG, centres=goal)
    state = env.task_state()
    assert state["encircles"] and env.goal_reached(state)  # the goal itself
    env.sim = m.BandSim(band, obstacles, CFG, centres=moved_onto_the_top(goal, 0, obstacles[0], band.r, 0.004))
    assert env.sim.high[0, 0] and env.sim.high[:, 0].sum() == 1  # exactly one particle above the rim ...
    assert abs(m.winding_number(env.sim.xy(), obstacles[0].center)) == 1  # ... and the ring still around it
    state = env.task_state()
    assert not state["encircles"] and not env.goal_reached(state)

def test_disentanglement_needs_no_particle_on_a_pole_top_and_a_loop_around_each_pole():
    env, band, obstacles, goal = goal_scene("disentanglement")  # the geometric goal, clear of the obstacles
    env.sim = m.BandSim(band, obstacles, CFG, centres=goal)
    assert env.goal_reached(env.task_state())  # the goal itself
    pole, i = max(obstacles, key=lambda o: o.center[0]), int(np.argmax(goal[:, 0]))  # the right lobe's tip onto the pole
    env.sim = m.BandSim(band, obstacles, CFG, centres=moved_onto_the_top(goal, i, pole, band.r, pole.radius / 2))
    state = env.task_state()
    assert state["twist"] == 0 and state["around_poles"]  # every other term holds
    assert np.flatnonzero(env.sim.on_obstacle_top()).tolist() == [i] and not env.goal_reached(state)
    env = goal_state_env("disentanglement")  # a figure eight: once around each pole, in opposite senses
    assert env.task_state()["around_poles"]
    eight = m.looped_centres(env.sim.n, env.sim.obstacles[1].center[0], CFG.pole_radius + env.sim.r + 0.003, 1)[:, :2]
    assert sorted(m.winding_number(eight, p.center) for p in env.sim.obstacles) == [-1, 1]
    env.sim.xy = lambda: eight
    assert not env.task_state()["around_poles"]


# ==================================================================================================
# 7. Scripted experts, the baselines and rollouts: solvable tasks, and policies that must not score
# ==================================================================================================
EXPERT_CFG = CFG.replace(max_episode_steps=100)  # the experts succeed on seed 0 in 52-72 steps

@functools.cache
def expert_episode(task, seal_arc=CFG.seal_arc):
    """The scripted expert's episode on seed 0, run once a session: several tests read it."""
    cfg = EXPERT_CFG if seal_arc == CFG.seal_arc else CFG.replace(seal_arc=seal_arc)  # all on top: slower
    (result,), _ = m.run_episodes(task, m.expert_policy, 1, cfg, seed=0)
    return result

def never_lets_go(env):
    """The scripted expert, except that once the jaws close they never open again."""
    expert = m.expert_policy(env)

    def policy(obs):
        a = expert(obs)
        if env.unwrapped.sim.gripper.closed:
            a[-1] = 1.0
        return a
    return policy

@pytest.mark.parametrize("seal_arc", [CFG.seal_arc, 1.0])  # one corner out (default), whole band on top
def test_sealing_expert_seats_the_band(seal_arc):
    r = expert_episode("sealing", seal_arc)
    assert r["success"] and r["seated"] > 0.8 and r["truncation"] is None

def test_installation_expert_seats_the_ring_and_random_actions_do_not():
    r = expert_episode("installation")
    assert r["success"] and r["encircles"] and r["seated"] == 1.0 and r["truncation"] is None
    assert r["cd"] <= CFG.delta_installation and r["steps"] < 100
    env, rng, cds = m.make_env("installation", CFG), np.random.default_rng(0), []
    env.reset(seed=0)
    for _ in range(100):
        _, _, term, trunc, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        cds.append(info["cd"])
        if term or trunc:
            break
    assert not info["encircles"] and min(cds) > 3 * CFG.delta_installation

def test_installation_expert_arches_over_to_the_cylinders_other_side():
    """From the start's ring mirrored to the cylinder's far side (as a first arch can leave it), the replan arches
    over the top down to the near base; around the cylinder with a particle on the top near the far base, the arch
    takes that particle down on its own side."""
    env = m.make_env("installation")
    env.reset(seed=0)
    band, cyl = env.sim.band, env.sim.obstacles[0]
    _, _, _, goal = goal_scene("installation")
    base = cyl.radius + band.r + CFG.install_overshoot
    on_top = moved_onto_the_top(goal, len(goal) // 2, cyl, band.r, 0.004)  # the particle at (-rim, 0)
    for centres, x1 in ((env.sim.centres() * [-1, 1, 1], base), (on_top, -base)):
        env.sim = m.BandSim(band, [cyl], CFG, centres=centres)
        plan = m.expert_policy(env).replan(env.sim)
        assert plan[0][0][0] < 0  # grasped on the far side ...
        assert plan[-3][0][0] == pytest.approx(x1) and plan[-3][1]  # ... lowered at this base, still held
        arch = [p[0][0] for p in plan[2:-3]]
        assert arch == sorted(arch, reverse=x1 < 0)  # one way from the grasp to there

@pytest.mark.parametrize("k", [-2, 1, 2])  # the -1 start: seed 0's, below (and the -2 start passes -1)
def test_disentanglement_expert_untwists_each_start(k):
    env = m.make_env("disentanglement")
    obs, info = env.reset(seed=k + 10, options={"half_twists": k})
    policy, twists = m.expert_policy(env), [info["twist"]]
    for _ in range(CFG.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        twists.append(info["twist"])
        if terminated or truncated:
            break
    assert twists[0] == k and terminated and info["success"] and info["twist"] == 0 and info["around_poles"]
    assert set(np.diff(twists)) <= {0, -int(np.sign(k))}  # each change is one half twist toward 0

def test_disentanglement_expert_untwists_the_seed_0_start():
    assert m.make_env("disentanglement").reset(seed=0)[1]["twist"] == -1
    r = expert_episode("disentanglement")
    assert r["success"] and r["twist"] == 0 and r["around_poles"]

@pytest.mark.parametrize("task", m.TASKS)
def test_expert_that_never_lets_go_gets_no_success_and_no_return_above_100(task):
    expert = expert_episode(task)
    cfg = EXPERT_CFG.replace(max_episode_steps=expert["steps"] + 10)  # the same seed and limit: letting go succeeds
    (r,), _ = m.run_episodes(task, never_lets_go, 1, cfg, seed=0)
    assert expert["success"] and not r["success"] and r["steps"] == cfg.max_episode_steps and r["return"] < 100

def test_random_policy_rarely_untangles():
    (r,), _ = m.run_episodes("disentanglement", m.random_policy, 1, CFG, seed=0)
    assert not r["success"] and r["steps"] == CFG.max_episode_steps

def test_do_nothing_baseline_keeps_the_jaws_open_and_still():
    env = m.make_env("disentanglement")
    env.reset(seed=0)
    policy, start = m.do_nothing_policy(env), env.sim.gripper.position.copy()
    for _ in range(3):
        _, reward, _, _, info = env.step(policy(None))
    assert not env.sim.gripper.closed and np.allclose(env.sim.gripper.position, start)
    assert not info["success"] and reward < 0

@pytest.mark.parametrize("task", m.TASKS)
def test_tearing_returns_less_than_doing_nothing_and_no_baseline_more_than_100(task):
    """The tear baseline overstretches the band: its return is below doing nothing's on the same seed (a guard that
    only stopped the per-step CD paid it to break the band); even the expert's success pays <= 100."""
    seed = {"sealing": 90_004, "installation": 90_004, "disentanglement": 90_001}[task]
    cfg = CFG.replace(max_episode_steps=60)
    (tear,), _ = m.run_episodes(task, m.TearPolicy, 1, cfg, seed=seed)
    assert tear["truncation"].startswith("overstretch") and tear["steps"] < 60
    (idle,), _ = m.run_episodes(task, m.do_nothing_policy, 1, cfg, seed=seed)
    assert tear["return"] < idle["return"] <= 0
    assert expert_episode(task)["success"] and expert_episode(task)["return"] <= 100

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
    assert [k for k, _ in chunks] == [b"IHDR", b"acTL", b"fcTL", b"IDAT"] + [b"fcTL", b"fdAT"] * 3 + [b"IEND"]
    assert struct.unpack(">II", chunks[1][1]) == (4, 0)  # four frames, looping
    sequence = [struct.unpack(">I", d[:4])[0] for k, d in chunks if k in (b"fcTL", b"fdAT")]
    assert sequence == list(range(7))  # one sequence over frame controls and frame data
    assert struct.unpack(">IIIIIHHBB", chunks[2][1])[1:7] == (5, 3, 0, 0, 1, 5)  # whole frame, 1/5 s
    data = [d for k, d in chunks if k == b"IDAT"] + [d[4:] for k, d in chunks if k == b"fdAT"]
    for frame, blob in zip(frames, data, strict=True):
        assert zlib.decompress(blob) == b"".join(b"\x00" + frame[y].tobytes() for y in range(3))
    m.write_png(tmp_path / "b.png", frames[0])  # one image: a plain PNG
    assert [k for k, _ in png_chunks(tmp_path / "b.png")] == [b"IHDR", b"IDAT", b"IEND"]


# ==================================================================================================
# 8. Model and Stage I losses: PointNet-VAE encoder, hypernetwork, z-conditioned SIREN
# ==================================================================================================
TORUS_R, TORUS_r = 0.5, 0.1  # ring and tube radius in the normalised frame

def tiny_cfg(**kw) -> m.Config:
    return m.Config(encoder_widths=(16, 32), hyper_hidden=32, siren_width=16, workers=1, **kw)

def torus_surface(n: int, rng: np.random.Generator):
    """Area-uniform points and outward normals on the torus (rejection on the area element)."""
    out = []
    while sum(len(o) for o in out) < n:
        u, v = rng.uniform(0, 2 * np.pi, (2, 2 * n))
        out.append(np.stack([u, v], 1)[rng.uniform(0, TORUS_R + TORUS_r, 2 * n) < TORUS_R + TORUS_r * np.cos(v)])
    u, v = np.concatenate(out)[:n].T
    ring_r = TORUS_R + TORUS_r * np.cos(v)
    return (np.stack([ring_r * np.cos(u), ring_r * np.sin(u), TORUS_r * np.sin(v)], 1),
            np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1))

def torus_sdf(p: np.ndarray) -> np.ndarray:
    return np.hypot(np.hypot(p[:, 0], p[:, 1]) - TORUS_R, p[:, 2]) - TORUS_r

def torus_batch(rng: np.random.Generator, n_surface=512, n_near=256, n_uniform=256) -> dict:
    surface, normals = torus_surface(n_surface, rng)
    near = torus_surface(n_near, rng)[0] + rng.normal(0.0, 0.05, (n_near, 3))
    uniform, complete = rng.uniform(-1.0, 1.0, (n_uniform, 3)), torus_surface(512, rng)[0]
    t = np.linspace(0.0, 2 * np.pi, 128, endpoint=False)
    arrays = {"partial": complete[complete[:, 2] > -0.03][:256],  # roughly the top, as a camera above sees it
              "complete": complete, "surface": surface, "normals": normals, "offsurface": np.concatenate([near, uniform]),
              "medial": np.stack([TORUS_R * np.cos(t), TORUS_R * np.sin(t), 0 * t], 1)}  # the centre circle
    return {k: torch.tensor(a, dtype=torch.float32)[None] for k, a in arrays.items()}

def test_paper_config_has_paper_parameter_count():
    assert m.INR(m.Config.paper()).n_theta == m.HyperNetwork(m.Config.paper()).out.out_features == 41857  # Sec. III-B
    w = m.Config().siren_width  # 3 + 64 inputs, three hidden layers of w, scalar output
    assert m.INR(m.Config()).n_theta == 67 * w + w + 2 * (w * w + w) + w + 1

def test_generated_siren_starts_at_siren_init():
    cfg = m.Config()
    w, n_in, theta0 = cfg.siren_width, 3 + cfg.n_z, m.HyperNetwork(cfg).out.bias.detach()
    (W1, b1), (W2, b2), (W3, _), (W4, _) = m.split_theta(theta0[None], m.siren_layer_shapes(cfg))
    hidden = math.sqrt(6 / w) / cfg.siren_omega
    for W, bound in ((W1[0, :, :3], 1 / 3), (W1[0, :, 3:], 1 / n_in), (W2, hidden), (W3, hidden), (W4, hidden)):
        assert 0.9 * bound < W.abs().max() <= bound
    assert b1.abs().max() <= 1 / math.sqrt(n_in) and b2.abs().max() <= 1 / math.sqrt(w)
    # theta = bias + 1e-2 Kaiming(W) h: for band-sized clouds (+-0.3 normalised) the generated weights stay within
    # the hidden weights' spread of SIREN's init (measured 1.2x), and z separates differently placed clouds
    model = m.INR(cfg, seed=0)
    pts = 0.3 * (torch.rand(4, 200, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1)
    with torch.no_grad():
        delta = model.hyper(model.encode(pts, torch.Generator().manual_seed(1))[0]) - model.hyper.out.bias
        mu_a, mu_b = model.embed(pts), model.embed(pts + torch.tensor([0.3, 0.0, 0.0]))
    assert 0 < delta.std() < 1.5 * W2.std() and (mu_a - mu_b).norm(dim=-1).min() > 0.1 * mu_a.norm(dim=-1).max()

def test_encoder_samples_in_training_and_returns_mu_in_eval():
    cfg = tiny_cfg()
    model = m.INR(cfg, seed=0)
    pts = torch.rand(2, 50, 3, generator=torch.Generator().manual_seed(1))
    z, mu, logvar = model.train().encode(pts, torch.Generator().manual_seed(2))
    assert z.shape == mu.shape == logvar.shape == (2, cfg.n_z)
    eps = torch.randn(mu.shape, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(z, mu + torch.exp(0.5 * logvar) * eps)
    z_eval, mu_eval, _ = model.eval().encode(pts)
    assert torch.equal(z_eval, mu_eval) and torch.equal(mu_eval, mu)
    torch.testing.assert_close(model.embed(pts), mu)
    torch.testing.assert_close(model.embed(pts[:, torch.randperm(50)]), mu)  # max-pool: point order is ignored
    for b in range(2):  # each cloud alone: a per-point MLP, the max over its points, the mean head
        h = list(pts[b])
        for layer in model.encoder.shared:
            h = [torch.relu(layer.weight @ p + layer.bias) for p in h]
        torch.testing.assert_close(model.encoder.mu_head(torch.stack(h).max(dim=0).values), mu[b])

def test_batched_siren_equals_per_shape_loop():
    cfg, g, B, Q = tiny_cfg(), torch.Generator().manual_seed(0), 3, 7
    siren = m.ConditionedSiren(cfg)
    x = torch.rand(B, Q, 3, generator=g, dtype=torch.float64) * 2 - 1
    z = torch.randn(B, cfg.n_z, generator=g, dtype=torch.float64)
    theta = torch.randn(B, siren.n_theta, generator=g, dtype=torch.float64) * 0.05
    out = siren(x, z, theta)
    assert out.shape == (B, Q, 1)
    for b in range(B):  # plain loop: unpack theta by hand, F.linear layer by layer
        h, k, shapes = torch.cat([x[b], z[b].expand(Q, cfg.n_z)], dim=1), 0, [(16, 67), (16, 16), (16, 16), (1, 16)]
        for i, (o, n) in enumerate(shapes):
            h = F.linear(h, theta[b, k:k + o * n].reshape(o, n), theta[b, k + o * n:k + o * n + o])
            k += o * n + o
            h = torch.sin(30.0 * h) if i < len(shapes) - 1 else h
        assert k == siren.n_theta
        torch.testing.assert_close(out[b], h, rtol=1e-10, atol=1e-12)

def random_points(n, lo, hi, seed):
    """(1, n, 3) points at radius in [lo, hi] from the origin in random directions."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    p = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(lo, hi, (n, 1))
    return torch.tensor(p[None], dtype=torch.float64, requires_grad=True)

A3 = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)
FIELDS = {  # f(x), its gradient and Laplacian by hand, where it is smooth
    "sphere SDF": (lambda x: x.norm(dim=-1, keepdim=True) - 0.3, lambda x: x / x.norm(dim=-1, keepdim=True),
                   lambda x: 2.0 / x.norm(dim=-1, keepdim=True)),  # Delta |x| = 2 / |x| in 3-D
    "tube SDF": (lambda x: x[..., :2].norm(dim=-1, keepdim=True) - 0.2,
                 lambda x: torch.cat([x[..., :2] / x[..., :2].norm(dim=-1, keepdim=True), 0 * x[..., 2:]], -1),
                 lambda x: 1.0 / x[..., :2].norm(dim=-1, keepdim=True)),  # Delta rho = 1 / rho
    "linear": (lambda x: (x * A3).sum(-1, keepdim=True) + 0.7, lambda x: A3.expand(x.shape), lambda x: 0 * x[..., :1]),
    "quadratic": (lambda x: (x ** 2).sum(-1, keepdim=True), lambda x: 2 * x, lambda x: 6 + 0 * x[..., :1]),
}

@pytest.mark.parametrize("field", FIELDS)
def test_gradient_and_laplacian_of_analytic_fields(field):
    f, grad, lap = FIELDS[field]
    x = random_points(200, 0.1, 2.0, 0)
    keep = x.detach()[0, :, :2].norm(dim=-1) > 0.05  # off the tube's axis
    torch.testing.assert_close(gradient(f(x), x)[0, keep], grad(x.detach())[0, keep])
    torch.testing.assert_close(laplacian(f(x), x)[0, keep], lap(x.detach())[0, keep])

def test_siren_forward_mode_laplacian_equals_nested_autograd_and_a_finite_difference():
    """ConditionedSiren.laplacian (one forward pass) against autograd's div grad and the SIREN's central second
    difference, in float64 at generated weights (omega 3: smooth, so the difference is accurate)."""
    cfg = m.Config(siren_omega=3.0)
    model = m.INR(cfg, seed=0).double()
    z = torch.randn(2, cfg.n_z, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    theta = model.hyper(z)
    x = torch.cat([random_points(30, 0.0, 0.5, 2), random_points(30, 0.0, 0.5, 3)]).requires_grad_(True)
    lap = model.siren.laplacian(x, z, theta)
    torch.testing.assert_close(lap, laplacian(model.siren(x, z, theta), x))
    h, f, x0 = 1e-4, lambda p: model.siren(p, z, theta).detach(), x.detach()
    fd = sum(f(x0 + h * e) - 2 * f(x0) + f(x0 - h * e) for e in torch.eye(3, dtype=torch.float64)) / h ** 2
    torch.testing.assert_close(lap.detach(), fd, rtol=1e-4, atol=1e-4)
    assert lap.abs().max() > 1.0  # not a vanishing field

def linear_field(points, a=(0.0, 0.0, 2.0), b=0.0):
    """f(x) = a . x + b on (1, Q, 3) points: values and autograd gradients (= a)."""
    x = torch.tensor([points], dtype=torch.float64, requires_grad=True)
    f = (x * torch.tensor(a, dtype=torch.float64)).sum(-1, keepdim=True) + b
    return f, gradient(f, x)

def test_loss_sdf_matches_hand_computation():
    f_s, g_s = linear_field([[0, 0, 0.1], [0, 0, -0.05]])  # f = 0.2, -0.1, |grad f| = 2
    normals = torch.tensor([[[0, 0, 1.0], [1.0, 0, 0]]], dtype=torch.float64)  # cos = 1, 0
    f_o, g_o = linear_field([[0, 0, 0.005], [0, 0, 0.0]])  # f = 0.01, 0
    terms = {k: float(v.detach()) for k, v in m.sdf_loss_terms(f_s, g_s, normals, f_o, g_o, m.Config()).items()}
    assert terms == pytest.approx({"sdf_eikonal": 50.0 * 1.0,  # mean | 2 - 1 | over 4
                                   "sdf_value": 3000.0 * 0.15,  # mean(0.2, 0.1)
                                   "sdf_normal": 100.0 * 0.5,  # mean(1 - 1, 1 - 0)
                                   "sdf_offsurface": 100.0 * (math.exp(-1.0) + 1.0) / 2})
    total = float(loss_sdf(f_s, g_s, normals, f_o, g_o, m.Config()).detach())
    assert total == pytest.approx(50 + 450 + 50 + 50 * (1 + math.exp(-1.0)))
    unit, triple = torch.tensor([[[1.0, 0.0, 0.0]] * 2]), torch.tensor([[[0.0, 3.0, 0.0]] * 6])  # eikonal: all queries
    cfg = CFG.replace(sdf_w_eikonal=1.0)
    terms = m.sdf_loss_terms(torch.zeros(1, 2, 1), unit, unit, torch.ones(1, 6, 1), triple, cfg)
    assert terms["sdf_eikonal"].item() == pytest.approx((0 * 2 + 2 * 6) / 8)

def test_loss_sdf_vanishes_for_exact_sdf_far_off_surface():
    surf, off = np.array([[0.3, 0, 0], [0, -0.3, 0], [0, 0, 0.3]]), np.array([[0.9, 0, 0], [0, 0, -1.0]])
    x_s, x_o = torch.tensor(surf[None], requires_grad=True), torch.tensor(off[None], requires_grad=True)
    f_s, f_o = x_s.norm(dim=-1, keepdim=True) - 0.3, x_o.norm(dim=-1, keepdim=True) - 0.3  # sphere SDF
    loss = loss_sdf(f_s, gradient(f_s, x_s), torch.tensor(surf[None] / 0.3), f_o, gradient(f_o, x_o), m.Config())
    assert float(loss.detach()) == pytest.approx(100 * (math.exp(-60) + math.exp(-70)) / 2, abs=1e-12)  # exp(-100 d) left

def test_loss_skel_kl_weight_cns_and_total_match_hand_computation():
    cfg = m.Config(skel_eps=1e-3)
    skel = float(m.loss_skel(torch.tensor([[[2.0], [-1.0]]]), cfg))
    assert skel == pytest.approx(-(math.log(2.0) + math.log(1e-3)) / 2)
    x = random_points(5, 0.2, 1.0, 3)
    skel = float(m.loss_skel(laplacian((x ** 2).sum(-1, keepdim=True), x), cfg).detach())  # Laplacian 6
    assert skel == pytest.approx(-math.log(6.0))
    assert float(m.loss_kl(torch.zeros(3, 64), torch.zeros(3, 64))) == 0.0
    mu, logvar = torch.tensor([[1.0, 0.0], [0.0, 0.0]]), torch.tensor([[0.0, math.log(2.0)], [0.0, 0.0]])
    # row 0: 0.5 * 1 + (-0.5) * (log 2 + 1 - 2); row 1: 0; averaged over the batch
    assert float(m.loss_kl(mu, logvar)) == pytest.approx((0.5 - 0.5 * (math.log(2.0) - 1.0)) / 2)
    assert float(m.loss_weight(torch.tensor([[1.0, 2.0], [3.0, 4.0]]))) == pytest.approx((2.5 + 12.5) / 2)
    assert float(m.loss_cns(torch.tensor([[1.0, 1, 0, 0]]), torch.tensor([[0.0, 0, 0, 2]]))) == pytest.approx(6 / 4)
    cfg = m.Config(lambda_skel=2.0, lambda_kl=3.0, lambda_weight=5.0, lambda_cns=7.0)
    parts = [torch.tensor(v) for v in (1.0, 10.0, 100.0, 1000.0, 10000.0)]
    assert float(m.total_loss(*parts, cfg)) == pytest.approx(1 + 20 + 300 + 5000 + 70000)

def test_stage1_losses_assemble_eq2_and_detach_the_complete_embedding():
    cfg = tiny_cfg()
    model = m.INR(cfg, seed=0)
    batch = torus_batch(np.random.default_rng(0), 32, 16, 16)
    out = m.stage1_losses(model, batch, cfg, torch.Generator().manual_seed(0))
    torch.testing.assert_close(out["total"], out["sdf"] + cfg.lambda_skel * out["skel"] + cfg.lambda_kl * out["kl"]
                               + cfg.lambda_weight * out["weight"] + cfg.lambda_cns * out["cns"])
    torch.testing.assert_close(out["sdf"], sum(out[f"sdf_{k}"] for k in ("eikonal", "value", "normal", "offsurface")))
    assert float(m.stage1_losses(model, {**batch, "complete": batch["partial"]}, cfg)["cns"].detach()) == 0.0
    # z_bar is detached: d L_cns / d phi flows only through mu(partial) = (2 / N_z)(mu - z_bar) dmu/dphi
    model.zero_grad()
    out["cns"].backward()
    with torch.no_grad():
        h = batch["partial"]
        for layer in model.encoder.shared:
            h = torch.relu(layer(h))
        gap = model.embed(batch["partial"]) - model.embed(batch["complete"])
        expected = (2.0 / cfg.n_z) * gap.T @ h.max(dim=1).values
    torch.testing.assert_close(model.encoder.mu_head.weight.grad, expected)

def test_torus_fit_reduces_sdf_loss_and_recovers_the_surface():
    cfg = m.Config()
    model = m.INR(cfg, seed=0)
    opt, rng, gen = m.make_stage1_optimiser(model, cfg), np.random.default_rng(0), torch.Generator().manual_seed(0)
    history = [m.pretrain_step(model, opt, torus_batch(rng), cfg, gen)["sdf"] for _ in range(70)]
    assert np.mean(history[-10:]) < history[0] / 5
    partial = torus_batch(np.random.default_rng(123))["partial"][0].numpy()
    pts = m.extract_surface_points(model, partial, cfg, 600, np.random.default_rng(1))
    assert pts.shape == (600, 3) and np.isfinite(pts).all()
    accuracy = np.abs(torus_sdf(pts)).mean()  # extracted -> true surface (exact distance)
    completeness = cKDTree(pts).query(torus_surface(4000, np.random.default_rng(5))[0])[0].mean()  # true -> extracted
    assert accuracy < 0.015  # < 15 % of the tube radius, 1.5 % of the frame half-size
    assert 0.5 * (accuracy + completeness) < 0.03  # Chamfer: 3 % of the frame half-size (9 mm at s = 0.3 m)

def test_pretrain_steps_are_bit_for_bit_reproducible():
    cfg = tiny_cfg()

    def run(global_seed):
        torch.manual_seed(global_seed)  # the global RNG must not matter
        model = m.INR(cfg, seed=3)
        opt, rng, gen = m.make_stage1_optimiser(model, cfg), np.random.default_rng(4), torch.Generator().manual_seed(5)
        losses = [m.pretrain_step(model, opt, torus_batch(rng, 32, 16, 16), cfg, gen) for _ in range(4)]
        return losses, [p.detach().clone() for p in model.parameters()]
    (losses_a, params_a), (losses_b, params_b) = run(0), run(1)
    assert losses_a == losses_b and all(torch.equal(a, b) for a, b in zip(params_a, params_b, strict=True))
    assert losses_a[0] != losses_a[-1]  # the steps did change the model

def test_normalise_frame_round_trip_and_scaling():
    p = np.array([[0.4, 0.1, 0.05], [0.1, -0.2, 0.0]])
    n = m.normalise_frame(p, (0.1, 0.1, 0.0), 0.3)
    np.testing.assert_allclose(n, [[1.0, 0.0, 1 / 6], [0.0, -1.0, 0.0]])
    np.testing.assert_allclose(m.denormalise_frame(n, (0.1, 0.1, 0.0), 0.3), p)
    np.testing.assert_allclose(m.normalise_frame(torch.tensor(p), (0.1, 0.1, 0.0), 0.3).numpy(), n)


# ==================================================================================================
# 9. Stage I data: the random-manipulation data set
# ==================================================================================================
BAND = m.BandType(0.10, 0.02)

def tiny_data_cfg(cache_dir, **kw) -> m.Config:
    """Small camera, clouds, queries and model: every test here runs in about a second."""
    return m.Config(**{"n_points": 32, "n_complete": 64, "n_medial": 16, "cam_width": 64, "cam_height": 64,
                       "data_pairs_per_type": 4, "data_n_surface": 32, "data_n_near": 32, "data_n_uniform": 32,
                       "encoder_widths": (16, 32), "hyper_hidden": 32, "siren_width": 16, "n_z": 16,
                       "pretrain_batch": 2, "pretrain_log_every": 1, "pretrain_ckpt_every": 2, "eval_points": 32,
                       "eval_samples": 2, "data_cache_dir": str(cache_dir), "workers": 1, **kw})

@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("data")

@pytest.fixture(scope="module")
def data(cache):
    return m.load_or_generate_dataset(BAND, tiny_data_cfg(cache), log=None)

@pytest.mark.parametrize("k", [-1, 0, 1])
def test_stretched_loop_has_the_requested_length(k):
    n = m.particle_count(BAND, m.Config(), 0.01)
    for s in (1.0, 1.37, 2.0):
        c, h = m.stretched_loop(BAND, n, s, 0.028, k)
        length = np.linalg.norm(np.diff(np.vstack([c, c[:1]])[:, :2], axis=0), axis=1).sum()  # independent x-y length
        assert length == pytest.approx(s * BAND.rest_length, rel=1e-8) and h > 0

def test_dataset_shapes_and_geometry(data):
    cfg, n, r = tiny_data_cfg("unused"), 4, BAND.r
    n_particles = m.particle_count(BAND, cfg, cfg.data_pole_radius[0])
    shapes = {"partial": (n, 32, 3), "complete": (n, 64, 3), "normals": (n, 64, 3), "complete_np": (n, 32, 3),
              "medial": (n, 16, 3), "near": (n, 32, 3), "uniform": (n, 32, 3), "box_lo": (n, 3), "box_hi": (n, 3),
              "centres": (n, n_particles, 3), "poles": (n, 2, 3), "twist": (n,), "stretch": (n,)}
    for key, shape in shapes.items():
        assert data[key].shape == shape and np.isfinite(data[key]).all(), key
    for i in range(n):
        c, complete, lo, hi, u = (data[k][i] for k in ("centres", "complete", "box_lo", "box_hi", "uniform"))
        assert np.abs(tube_sdf(data["partial"][i], c, r)).max() < 1e-9  # camera sees the tube
        assert np.abs(tube_sdf(complete, c, r)).max() < 1e-9
        np.testing.assert_allclose(tube_sdf(data["medial"][i], c, r), -r, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(data["normals"][i], axis=1), 1.0, atol=1e-12)
        grad = central_gradient(lambda x, c=c: tube_sdf(x, c, r), complete, 1e-6)
        np.testing.assert_allclose(grad, data["normals"][i], atol=1e-4)  # normals = the SDF's gradient
        assert cKDTree(complete).query(data["complete_np"][i])[0].max() == 0.0  # the FPS subset: complete-cloud points
        assert (complete >= lo).all() and (complete <= hi).all()
        n_frame = round(cfg.data_uniform_frame_fraction * cfg.data_n_uniform)
        assert (u[n_frame:] >= lo).all() and (u[n_frame:] <= hi).all()
        assert (np.abs(u) <= cfg.frame_half_size).all()  # frame centred at the origin
        length = np.linalg.norm(np.roll(c[:, :2], -1, axis=0) - c[:, :2], axis=1).sum()  # stretch: x-y length / rest
        assert data["stretch"][i] == pytest.approx(length / BAND.rest_length, rel=1e-9)
        assert data["stretch"][i] <= cfg.data_max_stretch + 1e-6 and data["twist"][i] in (-1, 0, 1)
        assert (c[:, 2] >= r - 1e-9).all()  # nothing below the table

def test_near_queries_are_near_the_surface(cache):
    """Offsets N(0, sigma^2 I) from a nearly flat surface: the distance to it is |N(0, sigma^2)|."""
    cfg, rng = tiny_data_cfg(cache, data_near_sigma=0.002, data_n_near=4000), np.random.default_rng(0)
    t = 2 * np.pi * np.arange(200) / 200
    c = np.stack([0.15 * np.cos(t), 0.15 * np.sin(t), 0 * t], 1)  # loop radius 15 cm
    complete, normals = m.complete_cloud(c, 0.1, 400, rng)  # tube radius 10 cm
    q = m.sample_queries(complete, normals, *m.query_box(complete, cfg), cfg, rng)
    d = tube_sdf(q["near"], c, 0.1)
    assert np.abs(d).mean() == pytest.approx(0.002 * np.sqrt(2 / np.pi), rel=0.05)
    assert abs(d.mean()) < 0.1 * 0.002 and (np.abs(q["uniform"]) <= cfg.frame_half_size).all()  # in and out alike

def test_same_seed_same_arrays_and_other_seed_differs(cache):
    cfg = tiny_data_cfg(cache)
    a, b, c = (m.generate_pairs(BAND, cfg, 2, seed=s) for s in (5, 5, 6))
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["partial"], c["partial"])

def test_cache_loads_and_a_changed_field_regenerates(tmp_path, monkeypatch):
    calls, real = [], m.generate_pairs
    monkeypatch.setattr(m, "generate_pairs", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    cfg = tiny_data_cfg(tmp_path, data_pairs_per_type=2)
    first, second = (m.load_or_generate_dataset(BAND, cfg, log=None) for _ in range(2))
    assert len(calls) == 1 and all(np.array_equal(first[k], second[k]) for k in first)  # loaded, not regenerated
    m.load_or_generate_dataset(BAND, cfg.replace(stage1_lr=1e-2, siren_width=8), log=None)
    assert len(calls) == 1  # training-only fields do not touch the data set
    for k, change in enumerate(({"data_near_sigma": 0.004}, {"cam_width": 48})):
        m.load_or_generate_dataset(BAND, cfg.replace(**change), log=None)
        assert len(calls) == 2 + k
    assert len(list(tmp_path.glob("*.npz"))) == 3
    path = next(p for p in tmp_path.glob("*.npz") if m.dataset_cache_key(BAND, cfg, 2, 0)[1] in p.name)
    path.write_bytes(b"not an npz")  # a corrupt cache file is regenerated, not trusted
    again = m.load_or_generate_dataset(BAND, cfg, log=None)
    assert np.array_equal(again["partial"], first["partial"]) and len(calls) == 4


# ==================================================================================================
# 10. Stage I pre-training loop: batches, learning rate, checkpoints, resumption
# ==================================================================================================

def params(model):
    return {k: v.clone() for k, v in model.state_dict().items()}

def assert_same_params(a, b):
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

def test_make_batch_is_in_the_model_frame(data):
    cfg = tiny_data_cfg("unused")
    batch, s = m.make_batch(data, [1, 3], cfg, np.random.default_rng(0)), cfg.frame_half_size
    assert set(batch) == set(m.STAGE1_BATCH_KEYS)
    torch.testing.assert_close(batch["partial"][1], torch.tensor(data["partial"][3] / s, dtype=torch.float32))
    torch.testing.assert_close(batch["medial"][0], torch.tensor(data["medial"][1] / s, dtype=torch.float32))
    assert batch["offsurface"].shape == (2, 64, 3) and batch["surface"].shape == (2, 32, 3)
    torch.testing.assert_close(batch["normals"].norm(dim=-1), torch.ones(2, 32))

def test_pretraining_reduces_the_loss_and_is_reproducible(cache, data, tmp_path):
    cfg = tiny_data_cfg(cache, stage1_lr=1e-3, pretrain_ckpt_every=100)
    (m1, rec1), (m2, rec2) = (m.pretrain(cfg, [BAND], tmp_path / d, steps=40, seed=3, log=quiet) for d in "ab")
    assert_same_params(params(m1), params(m2))
    total = [r["total"] for r in rec1]
    assert [r["total"] for r in rec2] == total and [r["step"] for r in rec1] == list(range(1, 41))
    assert np.mean(total[-5:]) < 0.8 * np.mean(total[:5])

def test_stage1_learning_rate_follows_the_cosine_schedule(cache, data, tmp_path, monkeypatch):
    cfg = tiny_data_cfg(cache, stage1_lr=1e-3)
    assert [m.stage1_learning_rate(cfg, k, 8) for k in (0, 4, 8)] == pytest.approx([1e-3, 5e-4, 0.0], abs=1e-12)
    assert m.stage1_learning_rate(cfg.replace(stage1_lr_schedule="constant"), 7, 8) == 1e-3
    real, seen = m.pretrain_step, []
    record = lambda model, opt, *a, **kw: seen.append(opt.param_groups[0]["lr"]) or real(model, opt, *a, **kw)
    monkeypatch.setattr(m, "pretrain_step", record)
    m.pretrain(cfg, [BAND], tmp_path / "cos", steps=6, seed=0, log=quiet)  # the rate Adam used
    assert seen == pytest.approx([1e-3 * (1 + math.cos(math.pi * k / 6)) / 2 for k in range(6)])
    with pytest.raises(ValueError, match="stage1_lr_schedule must be one of"):
        m.pretrain(cfg.replace(stage1_lr_schedule="linear"), [BAND], tmp_path / "bad", steps=1, log=quiet)

def test_resumed_and_interrupted_training_equal_uninterrupted(cache, data, tmp_path, monkeypatch):
    cfg = tiny_data_cfg(cache, pretrain_log_every=4)  # records at steps 4 and 6

    def train(c, out, steps):
        return m.pretrain(c, [BAND], tmp_path / out, steps=steps, seed=1, log=quiet)
    ref, ref_rec = train(cfg, "ref", 6)
    assert [r["step"] for r in ref_rec] == [4, 6]
    const = cfg.replace(stage1_lr_schedule="constant")  # at a constant rate the budget may grow: 3 steps, then 6
    ref_const, _ = train(const, "ref_const", 6)
    train(const, "split", 3)
    assert torch.load(tmp_path / "split" / m.CHECKPOINT_NAME, weights_only=True)["step"] == 3
    assert_same_params(params(ref_const), params(train(const, "split", 6)[0]))
    train(cfg, "split_cos", 3)  # the cosine rate of a 3-step run has ended: continuing it is refused
    with pytest.raises(ValueError, match="planned for 3 steps"):
        train(cfg, "split_cos", 6)
    real, calls = m.pretrain_step, []  # Ctrl-C (a real SIGINT) in step 3: it finishes, is checkpointed, and stops

    def step_with_sigint(*args, **kw):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kw)
    monkeypatch.setattr(m, "pretrain_step", step_with_sigint)
    before = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN in a background job
    with pytest.raises(KeyboardInterrupt):
        train(cfg, "int", 6)
    assert len(calls) == 3 and torch.load(tmp_path / "int" / m.CHECKPOINT_NAME, weights_only=True)["step"] == 3
    assert signal.getsignal(signal.SIGINT) is before  # handler restored
    monkeypatch.setattr(m, "pretrain_step", real)
    resumed, rec = train(cfg, "int", 6)
    assert_same_params(params(ref), params(resumed))
    drop = lambda records: [{k: v for k, v in r.items() if k not in ("elapsed_s", "it_per_s")} for r in records]
    assert drop(rec) == drop(ref_rec)  # the same records: the step-4 record averages steps 1-4 across the interruption

def test_checkpoint_of_another_config_or_corrupt_raises_value_error(cache, data, tmp_path):
    cfg = tiny_data_cfg(cache, stage1_lr_schedule="constant")  # a budget that may grow on resume
    m.pretrain(cfg, [BAND], tmp_path, steps=2, seed=0, log=quiet)
    with pytest.raises(ValueError, match=r"different run.*siren_width: checkpoint 16, now 8"):
        m.pretrain(cfg.replace(siren_width=8), [BAND], tmp_path, steps=4, seed=0, log=quiet)
    with pytest.raises(ValueError, match="seed: checkpoint 0, now 1"):
        m.pretrain(cfg, [BAND], tmp_path, steps=4, seed=1, log=quiet)
    for change in ({"pretrain_log_every": 2}, {"sac_gamma": 0.5, "ft_steps": 7}):  # cadence, budget, Stage II: resume
        m.pretrain(cfg.replace(**change), [BAND], tmp_path, steps=3, seed=0, log=quiet)
    path = tmp_path / m.CHECKPOINT_NAME
    for content, match in ((path.read_bytes()[:100], "unreadable"), (b"\x00garbage" * 9, "unreadable"), (None, "not an")):
        if content is None:
            torch.save({"something": 1}, path)
        else:
            path.write_bytes(content)  # truncated, then garbage
        with pytest.raises(ValueError, match=match):
            m.pretrain(cfg, [BAND], tmp_path, steps=4, seed=0, log=quiet)


# ==================================================================================================
# 11. Reconstruction evaluation and the leave-one-out study
# ==================================================================================================

def test_copy_input_baseline_equals_direct_computation(data):
    ev = m.evaluate_reconstruction(None, data, tiny_data_cfg("unused", eval_points=16), n_samples=0, seed=4)
    assert ev["n"] == 4
    for i in range(4):  # target: a random subset; the scored sets: FPS-reduced to 16 points
        perm = np.random.default_rng([4, i]).permutation(64)
        target, rest = data["complete"][i][perm[:16]], data["complete"][i][perm[16:]]
        perfect, seen = rest[farthest_point_sampling(rest, 16)], data["partial"][i]
        seen = seen[farthest_point_sampling(seen, 16)]
        assert ev["copy_cd_each"][i] == chamfer_distance(seen, target)
        assert ev["copy_emd_each"][i] == earth_movers_distance(seen, target)
        assert ev["perfect_cd_each"][i] == chamfer_distance(perfect, target)  # the metric's resolution
        assert ev["perfect_emd_each"][i] == earth_movers_distance(perfect, target)
    assert 0 < ev["perfect_cd"] < ev["copy_cd"] == pytest.approx(np.mean(ev["copy_cd_each"]))  # a 2nd sample beats half
    small = {"partial": data["partial"], "complete": data["complete_np"]}  # equal sizes (32), no subsampling
    ev = m.evaluate_reconstruction(None, small, tiny_data_cfg("unused", eval_points=32), n_samples=0)
    assert np.isnan(ev["perfect_cd"])  # no second disjoint sample of 32 in 32 points
    pairs = list(zip(data["partial"], data["complete_np"]))
    assert ev["copy_cd"] == pytest.approx(np.mean([chamfer_distance(p, c) for p, c in pairs]), rel=1e-12)
    assert ev["copy_emd"] == pytest.approx(np.mean([earth_movers_distance(p, c) for p, c in pairs]), rel=1e-12)
    assert 0 < ev["copy_cd"] < ev["copy_emd"] + 1e-12  # CD <= EMD for equal-size sets

def test_perfect_reconstruction_scores_zero(data, monkeypatch):
    """An extractor returning the true complete cloud scores CD = EMD = 0: frame round trip, subsets, metric plumbing."""
    cfg = tiny_data_cfg("unused", eval_points=32)
    lookup = {m.normalise_frame(p, cfg.frame_center, cfg.frame_half_size).tobytes(): c
              for p, c in zip(data["partial"], data["complete_np"])}
    monkeypatch.setattr(m, "extract_surface_points", lambda model, partial, c, n, rng: m.normalise_frame(
        lookup[np.asarray(partial).tobytes()], c.frame_center, c.frame_half_size))
    small = {"partial": data["partial"], "complete": data["complete_np"]}
    ev = m.evaluate_reconstruction(object(), small, cfg, n_samples=0)
    assert ev["failed"] == 0 and ev["cd"] < 1e-12 and ev["emd"] < 1e-12 and ev["copy_cd"] > 1e-3  # the floor is far off

def test_extraction_retries_with_more_candidates(data, monkeypatch):
    cfg, tried = tiny_data_cfg("unused", eval_points=32), []
    small = {"partial": data["partial"], "complete": data["complete_np"]}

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

LOO_TYPES = [BAND, m.BandType(0.06, 0.01)]

def test_leave_one_out_table(cache, tmp_path):
    cfg = tiny_data_cfg(cache, data_pairs_per_type=2, eval_extract_attempts=1)
    res = m.leave_one_out(cfg, band_types=LOO_TYPES, steps=2, seed=0, out_dir=tmp_path, log=quiet)
    assert [r["band"] for r in res["rows"]] == ["ID10-CSD2", "ID6-CSD1"]
    lines = res["table"].strip().splitlines()
    assert lines[0].startswith("| held-out type | INR-DOM CD") and len(lines) == 2 + 2 + 1
    mean_copy = np.mean([r["copy_cd"] for r in res["rows"]])
    assert lines[-1].startswith("| **mean** |") and f"{1e3 * mean_copy:.2f}" in lines[-1]
    assert json.loads(json.dumps(res["rows"], default=float))  # plain numbers, CLI-printable
    for b in LOO_TYPES:  # each fold trained both variants on the other type only
        for variant in ("full", "noskel"):
            ck = torch.load(tmp_path / str(b) / variant / m.CHECKPOINT_NAME, weights_only=True)
            assert ck["band_types"] == [[o.d_id, o.d_csd] for o in LOO_TYPES if o != b]
            assert ck["config"]["lambda_skel"] == (0.0 if variant == "noskel" else cfg.lambda_skel)

def test_leave_one_out_folds_are_keyed_by_the_stage1_config(cache, tmp_path):
    cfg = tiny_data_cfg(cache, data_pairs_per_type=2, eval_extract_attempts=1, loo_dir=str(tmp_path))
    other = cfg.replace(stage1_lr_schedule="constant")  # another Stage I: its own folds, not refused
    for c in (cfg, other):
        m.leave_one_out(c, LOO_TYPES, held_out=[BAND], steps=2, seed=0, log=quiet)
    for c in (cfg, other):
        folds = tmp_path / os.path.basename(m.stage1_dir(c.replace(pretrain_steps=2)))
        ck = torch.load(folds / str(BAND) / "full" / m.CHECKPOINT_NAME, weights_only=True)
        assert ck["config"]["stage1_lr_schedule"] == c.stage1_lr_schedule
    assert len(list(tmp_path.glob("stage1-*"))) == 2

def test_leave_one_out_in_two_worker_processes_matches_one(cache, tmp_path):
    cfg = tiny_data_cfg(cache, data_pairs_per_type=2, eval_extract_attempts=1)
    one = m.leave_one_out(cfg, LOO_TYPES, steps=2, seed=0, out_dir=tmp_path / "one", log=quiet)  # one thread, as a worker
    two = m.leave_one_out(cfg, LOO_TYPES, steps=2, seed=0, out_dir=tmp_path / "two", workers=2, log=quiet)
    for a, b in zip(one["rows"], two["rows"], strict=True):
        assert a.keys() == b.keys()
        for k in set(a) - {"seconds"}:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    for b in LOO_TYPES:  # each worker logged its training to its own run directory
        assert "[stage1] step 2/2" in (tmp_path / "two" / str(b) / "noskel" / "log.txt").read_text()

def test_loo_table_means_by_hand():
    rows = [{"band": "A", "cd": 0.001, "emd": 0.002, "noskel_cd": 0.003, "noskel_emd": 0.004, "copy_cd": 0.005,
             "copy_emd": 0.006, "perfect_cd": 0.0005, "perfect_emd": 0.001, "failed": 0, "noskel_failed": 1},
            {"band": "B", "cd": 0.003, "emd": 0.004, "noskel_cd": float("nan"), "noskel_emd": float("nan"),
             "copy_cd": 0.007, "copy_emd": 0.008, "perfect_cd": 0.0015, "perfect_emd": 0.002, "failed": 0,
             "noskel_failed": 4}]
    table = m.loo_table_markdown(rows)
    assert "| A | 1.00 | 2.00 | 3.00 (1 failed) | 4.00 (1 failed) | 5.00 | 6.00 | 0.50 | 1.00 |" in table
    assert "| B | 3.00 | 4.00 | n/a (4 failed) | n/a (4 failed) | 7.00 | 8.00 | 1.50 | 2.00 |" in table
    assert "| **mean** | 2.00 | 3.00 | 3.00 | 4.00 | 6.00 | 7.00 | 1.00 | 1.50 |" in table


# ==================================================================================================
# 12. Stage II: SAC, contrastive key assignment and InfoNCE
# ==================================================================================================
class TinyPointNet(nn.Module):
    """Stand-in PointNet: shared per-point MLP + max-pool + linear head."""

    def __init__(self, n_z: int, vae: bool = False):
        super().__init__()
        self.point_mlp = nn.Sequential(nn.Linear(3, 32), nn.ReLU(), nn.Linear(32, 32))
        self.head, self.vae = nn.Linear(32, n_z), vae

    def forward(self, points):  # (B, N_p, 3)
        mu = self.head(self.point_mlp(points).max(dim=1).values)  # (B, N_z)
        return (mu + 1.0, mu, torch.zeros_like(mu)) if self.vae else mu  # (z, mu, logvar): z is not mu on purpose

class PointMass:
    """Gymnasium-free 2-D point mass: obs = position, action = velocity in [-1, 1]^2, reward = -|x|."""

    def __init__(self, seed: int, horizon: int = 25, speed: float = 0.1):
        self.rng, self.horizon, self.speed = np.random.default_rng(seed), horizon, speed

    def reset(self):
        self.x, self.t = self.rng.uniform(-1, 1, 2).astype(np.float32), 0
        return {"proprio": self.x.copy()}

    def step(self, a):
        self.x = np.clip(self.x + self.speed * np.clip(a, -1, 1), -2, 2).astype(np.float32)
        self.t += 1
        return {"proprio": self.x.copy()}, -float(np.linalg.norm(self.x)), False, self.t >= self.horizon

def random_episode(rng, T, n_points=16, action_dim=2, proprio_dim=14):
    """A drifting random cloud: the embedding sequence changes smoothly over time."""
    base, drift = rng.normal(size=(n_points, 3)), np.cumsum(rng.normal(scale=0.3, size=(T + 1, 1, 3)), axis=0)
    return {"proprio": rng.normal(size=(T + 1, proprio_dim)).astype(np.float32),
            "points": (base[None] + drift).astype(np.float32),
            "actions": rng.uniform(-1, 1, size=(T, action_dim)).astype(np.float32),
            "rewards": rng.normal(size=T).astype(np.float32), "terminated": np.zeros(T, dtype=bool)}

def filled_buffer(rng, n_episodes, capacity=50, n_points=16):
    buf = m.EpisodeReplay(capacity, 14, 2, n_points)
    episodes = [random_episode(rng, int(rng.integers(6, 11)), n_points) for _ in range(n_episodes)]
    for ep in episodes:
        buf.add_episode(**ep)
    return buf, episodes

def encoder_embed_fn(encoder):
    return lambda points: encoder(torch.as_tensor(points)).detach().numpy()

# --- DTW, InfoNCE, EMA ----------------------------------------------------------------------------
def brute_force_dtw(a, b):
    """Minimum squared cost over all monotone paths, enumerated recursively."""
    c = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)

    def walk(i, j):
        if (i, j) == (len(a) - 1, len(b) - 1):
            return c[i, j]
        moves = [(i + di, j + dj) for di, dj in ((1, 0), (0, 1), (1, 1)) if i + di < len(a) and j + dj < len(b)]
        return c[i, j] + min(walk(*move) for move in moves)
    return walk(0, 0)

def test_dtw_matches_brute_force_over_monotone_paths():
    rng = np.random.default_rng(0)
    for ta, tb, d in itertools.product(range(1, 6), range(1, 6), (1, 3)):
        a, b = rng.normal(size=(ta, d)), rng.normal(size=(tb, d))
        cost, path = dtw(a, b)
        assert cost == pytest.approx(np.sqrt(brute_force_dtw(a, b)), rel=1e-10, abs=1e-12)
        assert path[0] == (0, 0) and path[-1] == (ta - 1, tb - 1)
        assert {(i2 - i1, j2 - j1) for (i1, j1), (i2, j2) in itertools.pairwise(path)} <= {(1, 0), (0, 1), (1, 1)}
        assert np.sqrt(sum(((a[i] - b[j]) ** 2).sum() for i, j in path)) == pytest.approx(cost, rel=1e-10, abs=1e-12)

def test_dtw_paths_ties_and_time_map():
    a, b, c = np.array([0.0, 1.0]), np.array([2.0, -1.0]), np.array([3.0, 3.0])
    cost, path = dtw(np.stack([a, b, b, c]), np.stack([a, b, c]))
    assert cost == 0.0 and path == [(0, 0), (1, 1), (2, 1), (3, 2)] and m.dtw_time_map(path, 4).tolist() == [0, 1, 1, 2]
    assert m.dtw_time_map([(0, 0), (0, 1), (0, 2), (1, 3), (2, 3), (2, 4)], 3).tolist() == [1, 3, 3]  # lower median
    assert dtw(np.zeros((3, 1)), np.zeros((2, 1)))[1] == [(0, 0), (1, 0), (2, 1)]  # ties: tslearn's rule
    assert dtw(np.zeros((2, 1)), np.zeros((3, 1)))[1] == [(0, 0), (0, 1), (1, 2)]

def test_info_nce_matches_hand_computation_and_prefers_the_true_positive():
    rng, B, K, tau = np.random.default_rng(1), 4, 5, 0.1
    q, kp, kn = rng.normal(size=(B, 6)), rng.normal(size=(B, 6)), rng.normal(size=(B, K, 6))
    unit = lambda v: v / np.sqrt((v ** 2).sum())
    expected = 0.0
    for b in range(B):
        pos = np.exp(unit(q[b]) @ unit(kp[b]) / tau)
        expected += -np.log(pos / (pos + sum(np.exp(unit(q[b]) @ unit(kn[b, k]) / tau) for k in range(K)))) / B
    got = m.info_nce(torch.tensor(q), torch.tensor(kp), torch.tensor(kn), tau)
    assert got.item() == pytest.approx(expected, rel=1e-12)
    g = torch.Generator().manual_seed(2)
    q, kn, random_pos = (torch.randn(*shape, generator=g) for shape in ((16, 8), (16, 10, 8), (16, 8)))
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
    m.ema_update(key, net, 0.9)
    for name, p in net.named_parameters():
        moved = dict(key.named_parameters())[name] - old[name]
        torch.testing.assert_close(moved, 0.1 * (p - old[name]), rtol=0, atol=1e-14)
    assert torch.equal(key[1].running_mean, net[1].running_mean) and int(key[1].num_batches_tracked) == 9

# --- replay ---------------------------------------------------------------------------------------
def test_replay_drops_oldest_and_samples_consistent_transitions():
    rng = np.random.default_rng(4)
    buf, episodes = filled_buffer(rng, 5, capacity=3)
    assert len(buf) == 3 and buf.episode_ids == [2, 3, 4]
    kept, batch = episodes[2:], buf.sample_transitions(500, np.random.default_rng(5))
    assert batch["points"].dtype == np.float32 and batch["points"].shape == (500, 16, 3)
    for b in range(500):  # every sampled transition is (o_t, a_t, r_t, o_{t+1}) of a kept episode
        (e, t), = [(e, t) for e in kept for t, a in enumerate(e["actions"]) if np.array_equal(a, batch["actions"][b])]
        assert np.array_equal(batch["proprio"][b], e["proprio"][t])
        assert np.array_equal(batch["next_proprio"][b], e["proprio"][t + 1])
        assert np.array_equal(batch["next_points"][b], e["points"][t + 1]) and batch["rewards"][b] == e["rewards"][t]
    assert len({tuple(a) for a in batch["actions"]}) == sum(len(e["actions"]) for e in kept)  # uniform: all appear
    buf, ep = m.EpisodeReplay(2, 14, 2, 16), random_episode(rng, 4)
    ep["terminated"][-1] = True
    buf.add_episode(**ep)
    batch = buf.sample_transitions(200, rng)
    last = np.isclose(batch["rewards"], ep["rewards"][-1])
    assert np.all(batch["terminated"][last] == 1.0) and np.all(batch["terminated"][~last] == 0.0)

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

def test_sample_mixed_takes_half_from_demonstrations():
    rng = np.random.default_rng(8)
    online, _ = filled_buffer(rng, 3)
    demo, ep = m.EpisodeReplay(5, 14, 2, 16), random_episode(rng, 5)
    ep["rewards"][:] = 1000.0  # marks demonstration transitions
    demo.add_episode(**ep)
    batch = m.sample_mixed(online, demo, 64, rng, 0.5)
    assert batch["actions"].shape == (64, 2) and (batch["rewards"] == 1000.0).sum() == 32
    np.testing.assert_array_equal(batch["demo"], batch["rewards"] == 1000.0)  # rows marked

# --- key assignment -------------------------------------------------------------------------------
def naive_match(z_seqs, i, top_m):
    """Independent re-implementation: cosine d_sg, top M, O(T^2) loop DTW, lower-median map."""
    zn = [z / np.linalg.norm(z, axis=1, keepdims=True) for z in z_seqs]
    sims = sorted(((zn[i][0] @ zn[j][0] + zn[i][-1] @ zn[j][-1], j) for j in range(len(zn)) if j != i),
                  key=lambda sim_j: -sim_j[0])
    best = None
    for _, j in sims[:top_m]:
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
    matched = [[jj for ii, jj in path[::-1] if ii == t] for t in range(len(zn[i]))]
    return j, [sorted(js)[(len(js) - 1) // 2] for js in matched]

def test_match_agrees_with_naive_search():
    buf, _ = filled_buffer(np.random.default_rng(9), 8)
    z_seqs = [encoder_embed_fn(TinyPointNet(8))(buf.episodes[p]["points"]) for p in range(len(buf))]
    normed = [z / np.linalg.norm(z, axis=1, keepdims=True) for z in z_seqs]
    for i in range(len(buf)):
        j, t_map = naive_match(z_seqs, i, top_m=3)
        got_j, got_map = m.match_episode(normed, i, 3)
        assert got_j == j and got_map.tolist() == t_map

def key_setup(n_online=6, n_demos=0, seed=10, **cfg_changes):
    rng = np.random.default_rng(seed)
    online, _ = filled_buffer(rng, n_online)
    demos = filled_buffer(rng, n_demos)[0] if n_demos else m.EpisodeReplay(50, 14, 2, 16)
    cfg = m.Config().replace(**{"cl_batch": 32, "cl_negatives": 5, "cl_top_m": 3, **cfg_changes})
    return online, demos, TinyPointNet(8), cfg

def cloud_of(online, demos, episode_id, t):
    buf, eid = (demos, -1 - episode_id) if episode_id < 0 else (online, episode_id)
    return buf.episodes[buf.episode_ids.index(eid)]["points"][t]

def test_keys_are_the_current_key_encoders_embeddings_of_their_clouds():
    """Every key embedding is the given encoder's embedding of the cloud its ids name; the query cloud too."""
    online, demos, encoder, cfg = key_setup(n_online=5, n_demos=4)
    unit = encoder_embed_fn(encoder)
    keys = m.assign_keys(online, demos, unit, np.random.default_rng(0), cfg)
    for b in (0, 7, 31):
        query = cloud_of(online, demos, keys["query_episode"][b], keys["query_t"][b])
        np.testing.assert_array_equal(keys["query"][b], query)
        for z, e, t in ((keys["positive_z"][b], keys["positive_episode"][b], keys["positive_t"][b]),
                        (keys["negative_z"][b, 2], keys["negative_episode"][b, 2], keys["negative_t"][b, 2])):
            ref = unit(cloud_of(online, demos, e, t)[None])[0]
            np.testing.assert_allclose(z, ref / np.linalg.norm(ref), rtol=1e-5, atol=1e-6)

def test_duplicate_episode_is_the_positive_at_the_same_time():
    online, demos, encoder, cfg = key_setup(cl_frames=20, cl_pool=20, cl_episodes=7)
    orig_id = online.episode_ids[2]
    fields = ("proprio", "actions", "rewards", "terminated", "points")
    dup_id = online.add_episode(**copy.deepcopy({k: online.episodes[2][k] for k in fields}))
    keys = m.assign_keys(online, demos, encoder_embed_fn(encoder), np.random.default_rng(11), cfg)
    hit = np.isin(keys["query_episode"], [orig_id, dup_id])
    assert hit.sum() > 0 and np.all(keys["positive_episode"][hit] + keys["query_episode"][hit] == orig_id + dup_id)
    assert np.array_equal(keys["positive_t"][hit], keys["query_t"][hit])
    assert keys["query"].shape == (32, 16, 3) and keys["negative_z"].shape == (32, 5, 8)

def test_negatives_come_from_b_prime_without_the_query_and_positive_episodes():
    """No negative from the positive's episode (it would be a near-copy of the positive)."""
    online, demos, encoder, cfg = key_setup(30, 6, cl_batch=12, cl_negatives=6, cl_episodes=4, cl_pool=10)
    rng, embed, positive_in_batch = np.random.default_rng(3), encoder_embed_fn(encoder), 0
    for _ in range(20):
        keys = m.assign_keys(online, demos, embed, rng, cfg)
        batch = set(keys["batch_episodes"].tolist())
        assert len(batch) == 4 and set(keys["query_episode"].tolist()) <= batch
        for b in range(cfg.cl_batch):
            negatives, q = set(keys["negative_episode"][b].tolist()), keys["query_episode"][b]
            p = keys["positive_episode"][b]
            assert q not in negatives and p not in negatives and p != q
            assert negatives <= batch  # B' has 4 episodes: there is always one left
            positive_in_batch += p in batch
    assert positive_in_batch > 0  # the positive's exclusion was exercised

def test_key_buffer_holds_the_demonstrations_drawn_as_the_rl_batch_draws():
    """B' and the pool are half demonstrations (rlpd_demo_fraction): queries and positives from demos too."""
    online, demos, encoder, cfg = key_setup(n_online=12, n_demos=12, cl_episodes=4, cl_pool=8)
    rng, embed, queries, positives = np.random.default_rng(4), encoder_embed_fn(encoder), [], []
    for _ in range(30):
        keys = m.assign_keys(online, demos, embed, rng, cfg)
        assert (keys["batch_episodes"] < 0).sum() == 2
        queries += keys["query_episode"].tolist()
        positives += keys["positive_episode"].tolist()
    assert 0.3 < np.mean(np.array(queries) < 0) < 0.7 and 0.2 < np.mean(np.array(positives) < 0) < 0.8
    keys = m.assign_keys(online, m.EpisodeReplay(50, 14, 2, 16), embed, rng, cfg)  # no demos: all online
    assert (keys["query_episode"] >= 0).all() and (keys["positive_episode"] >= 0).all()

def test_draw_episodes_is_length_weighted_distinct_and_tops_up():
    is_demo, lengths = np.array([True, True, False, False, False]), np.array([1.0, 3.0, 5.0, 5.0, 90.0])
    rng = np.random.default_rng(0)
    draws = np.array([m.draw_episodes(is_demo, lengths, 2, 0.5, rng) for _ in range(2000)])
    assert all(len(set(d)) == 2 and is_demo[d[0]] and not is_demo[d[1]] for d in draws)
    assert np.mean(draws[:, 0] == 1) == pytest.approx(0.75, abs=0.04)  # by length: 3 / (1 + 3)
    assert np.mean(draws[:, 1] == 4) == pytest.approx(0.9, abs=0.03)
    top_up = m.draw_episodes(is_demo, lengths, 4, 0.5, rng, exclude=np.array([0, 1]))
    assert sorted(top_up.tolist()) == [2, 3, 4]  # no demos left: only three episodes exist
    f = m.key_frames(50, 8, rng)  # key frames hold the first and the last observation
    assert len(f) == 8 and f[0] == 0 and f[-1] == 49 and np.all(np.diff(f) > 0)
    assert m.key_frames(5, 8, rng).tolist() == [0, 1, 2, 3, 4]

def test_assign_keys_is_deterministic_and_needs_three_episodes():
    online, demos, encoder, cfg = key_setup(n_online=4, cl_batch=8, cl_negatives=3, cl_top_m=2)
    embed = encoder_embed_fn(encoder)
    k1, k2 = (m.assign_keys(online, demos, embed, np.random.default_rng(0), cfg) for _ in range(2))
    assert all(np.array_equal(k1[k], k2[k]) for k in k1)
    two = m.EpisodeReplay(3, 14, 2, 16)
    for _ in range(2):
        two.add_episode(**random_episode(np.random.default_rng(1), 4))
    with pytest.raises(ValueError, match="three episodes"):
        m.assign_keys(two, demos, embed, np.random.default_rng(0), cfg)

# --- SAC ------------------------------------------------------------------------------------------
def rollout_final_distance(policy, seed, n_episodes=20):
    env, dists = PointMass(seed), []
    for _ in range(n_episodes):
        obs, done = env.reset(), False
        while not done:
            obs, _, _, done = env.step(policy(obs))
        dists.append(np.linalg.norm(obs["proprio"]))
    return float(np.mean(dists))

def test_sac_solves_point_mass():
    cfg = m.Config().replace(sac_hidden=(64, 64), sac_batch_size=64, sac_init_alpha=0.1, sac_lr_actor=3e-4)  # from scratch
    agent, env, rng = m.SACAgent(2, 2, cfg, encoder_factory=None, seed=0), PointMass(0), np.random.default_rng(0)
    buf, steps, warmup, first_logs, logs = m.EpisodeReplay(1000, 2, 2, None), 0, 200, None, None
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
    assert rollout_final_distance(lambda o: eval_rng.uniform(-1, 1, 2), seed=1234) > 0.5
    assert rollout_final_distance(lambda o: agent.act(o, True), seed=1234) < 0.1

def test_layer_norm_q_heads_normalise_each_hidden_layer_before_its_relu():
    """RLPD's critic by hand: h <- relu(g * (Wh + b - mean) / sqrt(var + eps) + beta) per hidden layer."""
    cfg = CFG.replace(sac_hidden=(16, 8), sac_critic_layer_norm=True)
    q = perturbed(m.TwinQ(3, 2, cfg), 6).q1  # norm gains and biases away from 1 and 0
    x = torch.randn(5, 5, generator=torch.Generator().manual_seed(0))
    h = x
    for linear, norm in zip(q[:-1:3], q[1::3], strict=True):
        u = linear(h)
        mu, var = u.mean(-1, keepdim=True), u.var(-1, unbiased=False, keepdim=True)
        h = torch.relu((u - mu) / torch.sqrt(var + norm.eps) * norm.weight + norm.bias)
    torch.testing.assert_close(q(x), q[-1](h))
    assert sum(isinstance(layer, m.LayerNorm) for layer in q) == 2
    assert not any(isinstance(layer, nn.LayerNorm) for layer in m.TwinQ(3, 2, CFG.replace(sac_critic_layer_norm=False)).q1)

def test_actor_and_q_heads_see_x_standardised_by_the_statistics_they_were_fitted_to():
    """Fitted to features of mixed scales (one column constant), each net's first layer sees (x - mean) / std by hand,
    the constant column only centred (moved by 0.3 after the fit, it reads 0.3, not 30); unfitted, x itself."""
    agent, g = m.SACAgent(3, 2, CFG.replace(sac_hidden=(16,)), None, seed=0), torch.Generator().manual_seed(0)
    x = torch.randn(50, 3, generator=g) * torch.tensor([0.05, 1.0, 0.0]) + torch.tensor([0.1, -2.0, 0.5])  # (T, 3)
    a = torch.rand(50, 2, generator=g)
    torch.testing.assert_close(agent.actor(x)[0], agent.actor.net(x).chunk(2, -1)[0])
    agent.standardise_inputs(x)
    std = x.double().std(0, unbiased=False)
    h = ((x.double() - x.double().mean(0)) / torch.where(std < 1e-2, 1.0, std)).float()
    torch.testing.assert_close(agent.actor(x)[0], agent.actor.net(h).chunk(2, -1)[0])
    for heads in (agent.critic, agent.critic_target):
        torch.testing.assert_close(heads(x, a)[0], heads.q1(torch.cat([h, a], -1)).squeeze(-1))
    assert h[:, 2].abs().max() == 0 and h[:, :2].mean(0).abs().max() < 1e-5 and (h[:, :2].std(0, unbiased=False) - 1).abs().max() < 1e-5
    moved = x + torch.tensor([0.0, 0.0, 0.3])
    torch.testing.assert_close(agent.actor.inputs(moved)[:, 2], torch.full((50,), 0.3))

def encoder_agent(seed=0, vae=False, **overrides):
    cfg = m.Config().replace(n_z=8, sac_hidden=(32, 32), cl_batch=16, cl_negatives=4, cl_top_m=2, **overrides)
    return m.SACAgent(14, 2, cfg, encoder_factory=lambda: TinyPointNet(8, vae=vae), seed=seed), cfg

def perturbed(net, seed, scale=0.3):
    """`net` with every parameter moved by seeded noise: told apart from the net it was copied from."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))
    return net

def state_batch(rng, n, terminated=None):
    """A batch of a 3-D state and 2-D actions, no clouds."""
    return {"proprio": rng.normal(size=(n, 3)), "actions": rng.uniform(-1, 1, (n, 2)), "rewards": rng.normal(size=n),
            "terminated": np.zeros(n) if terminated is None else np.asarray(terminated, float),
            "next_proprio": rng.normal(size=(n, 3))}

def test_the_encoder_learns_from_the_critic_not_the_actor_at_its_own_rate_in_both_its_losses():
    agent, cfg = encoder_agent(sac_lr_encoder=1e-5)
    heads, encoder = agent.critic_opt.param_groups
    assert heads["lr"] == cfg.sac_lr_critic and encoder["lr"] == agent.cl_opt.param_groups[0]["lr"] == 1e-5
    assert [id(p) for p in encoder["params"]] == [id(p) for p in agent.encoder.parameters()]
    assert [id(p) for p in heads["params"]] == [id(p) for p in agent.critic.parameters()]
    rng = np.random.default_rng(14)
    t = agent._tensors(filled_buffer(rng, 3)[0].sample_transitions(32, rng))
    critic_loss, z = agent.critic_loss(t)
    agent.actor_loss(t["proprio"], z)[0].backward(retain_graph=True)
    assert all(p.grad is None for p in agent.encoder.parameters())
    critic_loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.encoder.parameters())
def test_update_trains_infonce_and_keeps_key_encoder_an_ema():
    rng = np.random.default_rng(15)
    buf, _ = filled_buffer(rng, 6)
    agent, cfg = encoder_agent(sac_lr_encoder=1e-3)
    keys = m.assign_keys(buf, m.EpisodeReplay(5, 14, 2, 16), agent.key_embeddings, rng, cfg)
    batch, losses = buf.sample_transitions(32, rng), []
    for _ in range(40):
        key_old = [p.clone() for p in agent.encoder_target.parameters()]
        logs = agent.update(batch, keys)
        losses.append(logs["infonce_loss"])
        assert logs["grad_ratio"] == pytest.approx(logs["grad_rl"] / logs["grad_nce"])
    for k_new, k_old, p in zip(agent.encoder_target.parameters(), key_old, agent.encoder.parameters()):
        torch.testing.assert_close(k_new, cfg.cl_momentum * k_old + (1 - cfg.cl_momentum) * p)
    assert losses[-1] < 0.7 * losses[0] and agent.n_updates == 40

def test_agent_is_deterministic_and_uses_mu_of_a_vae():
    rng = np.random.default_rng(16)
    batch = filled_buffer(rng, 3)[0].sample_transitions(16, rng)
    obs, runs = {"proprio": batch["proprio"][0], "points": batch["points"][0]}, []
    for _ in range(2):
        agent, _ = encoder_agent(seed=3, vae=True)
        runs.append((agent.act(obs, False), agent.update(batch), agent.act(obs, True)))
    assert np.array_equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1] and np.array_equal(runs[0][2], runs[1][2])
    assert np.all(np.abs(runs[0][0]) <= 1.0)
    agent, _ = encoder_agent(seed=3, vae=True)
    with torch.no_grad():
        points = torch.as_tensor(batch["points"][:2])
        torch.testing.assert_close(agent._z(agent.encoder, points), agent.encoder(points)[1])

def test_critic_target_is_the_soft_bellman_backup_by_hand():
    agent = m.SACAgent(3, 2, CFG.replace(sac_hidden=(16,)), encoder_factory=None, seed=0)
    t = agent._tensors(state_batch(np.random.default_rng(0), 5, terminated=[0, 1, 0, 0, 1]))
    state = agent.generator.get_state()
    loss, _ = agent.critic_loss(t)
    agent.generator.set_state(state)
    with torch.no_grad():
        a2, logp2 = agent.actor.sample(t["next_proprio"], agent.generator)  # the same noise
        soft = torch.min(*agent.critic_target(t["next_proprio"], a2)) - agent.alpha * logp2  # min Q' - alpha log pi
        y = t["rewards"] + CFG.sac_gamma * (1 - t["terminated"]) * soft
        q1, q2 = agent.critic(t["proprio"], t["actions"])
    assert abs(agent.alpha * logp2).max() > 1e-3  # the entropy term matters here
    assert loss.item() == pytest.approx((((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()).item(), rel=1e-6)

def test_critic_target_reads_q_prime_on_the_target_encoder_and_a_prime_on_the_online_one():
    """CURL's target with distinguishable encoders: a' ~ pi(. | s'^p, Phi(p')) of the online encoder, min Q'(s'^p,
    Phi_target(p'), a') of the target one; the online encoder embeds p for Q."""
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
    assert loss.item() == pytest.approx((((q1 - y) ** 2).mean() + ((q2_online - y) ** 2).mean()).item(), rel=1e-5)

def test_target_critic_moves_by_tau_toward_the_critic_after_an_update():
    """Polyak Q' <- (1 - tau) Q' + tau Q from a target perturbed away from the critic (equal, the order cannot show)."""
    agent = m.SACAgent(3, 2, CFG.replace(sac_hidden=(16,), sac_tau=0.1), encoder_factory=None, seed=0)
    perturbed(agent.critic_target, 3)
    old = [p.detach().clone() for p in agent.critic_target.parameters()]
    agent.update(state_batch(np.random.default_rng(1), 6))
    for new, before, p in zip(agent.critic_target.parameters(), old, agent.critic.parameters()):
        assert (before - p).abs().max() > 0.05  # far apart: the two orders give different targets
        torch.testing.assert_close(new, 0.9 * before + 0.1 * p.detach(), rtol=0, atol=1e-6)

def test_key_embeddings_are_the_ema_key_encoders_not_the_online_ones():
    agent, _ = encoder_agent()
    perturbed(agent.encoder_target, 4)  # as after training: the key encoder lags the online one
    points = np.random.default_rng(19).normal(size=(5, 16, 3)).astype(np.float32)
    with torch.no_grad():
        key, online = (net(torch.as_tensor(points)).numpy() for net in (agent.encoder_target, agent.encoder))
    assert np.abs(key - online).max() > 0.1
    np.testing.assert_allclose(agent.key_embeddings(points, chunk=2), key, rtol=1e-6, atol=1e-6)

def test_bc_term_matches_hand_computation_on_demo_rows():
    """actor loss = SAC loss + w mean|Q| x mean over demo rows and action dims of (tanh(mean) - a_demo)^2 (TD3+BC)."""
    agent = m.SACAgent(3, 2, CFG.replace(sac_bc_weight=0.7), seed=0)
    x = torch.randn(6, 3, generator=torch.Generator().manual_seed(1))
    a_demo = torch.rand(6, 2, generator=torch.Generator().manual_seed(2)) * 2 - 1
    demo, state = torch.tensor([1.0, 1.0, 0.0, 1.0, 0.0, 0.0]), agent.generator.get_state()
    with_bc, _ = agent.actor_loss(x, None, a_demo, demo)
    agent.generator.set_state(state)  # the same policy noise
    a, logp = agent.actor.sample(x, agent.generator)
    q = torch.min(*agent.critic(x, a))
    err, sac = ((torch.tanh(agent.actor(x)[0]) - a_demo) ** 2).mean(-1), (agent.alpha * logp - q).mean()
    assert with_bc.item() == pytest.approx((sac + 0.7 * q.abs().mean() * err[demo > 0].mean()).item(), rel=1e-6)
    agent.generator.set_state(state)
    assert agent.actor_loss(x, None, a_demo, torch.zeros(6))[0].item() == pytest.approx(sac.item(), rel=1e-6)
    clone_only, _ = agent.actor_loss(x, None, a_demo, demo, clone_only=True)
    assert clone_only.item() == pytest.approx(err[demo > 0].mean().item(), rel=1e-6)  # no Q, no entropy

def test_anchored_bc_targets_are_the_clones_action_by_its_own_encoder_on_online_rows():
    """With an anchor (actor and encoder other than the online ones), demo rows keep a_demo and online rows take
    tanh(mean) of the anchor actor on z of the anchor encoder, every row weighted 1; update() trains on them and the
    anchor takes no gradient."""
    rng = np.random.default_rng(21)
    buf, _ = filled_buffer(rng, 3)
    agent, _ = encoder_agent(sac_bc_weight=0.7)
    agent.anchor = perturbed(copy.deepcopy(agent.actor), 6).requires_grad_(False)
    agent.anchor_encoder = perturbed(copy.deepcopy(agent.encoder), 7, scale=1.0).requires_grad_(False)
    batch = m.sample_mixed(buf, buf, 8, rng, 0.5)
    t = agent._tensors(batch)
    targets, weight = agent.bc_targets(t)
    with torch.no_grad():
        by = {name: torch.tanh(agent.anchor(agent._features(t["proprio"], t["points"], enc))[0])
              for name, enc in (("anchor", agent.anchor_encoder), ("online", agent.encoder))}
    online = t["demo"] == 0
    assert online.any() and (~online).any() and torch.equal(weight, torch.ones(8))
    torch.testing.assert_close(targets[~online], t["actions"][~online])
    torch.testing.assert_close(targets[online], by["anchor"][online])
    assert (by["online"] - by["anchor"])[online].abs().max() > 0.05  # the online encoder's z would give another target
    agent.anchor, agent.anchor_encoder = None, None
    torch.testing.assert_close(agent.bc_targets(t)[0], t["actions"])  # no anchor: demo rows only, as before
    torch.testing.assert_close(agent.bc_targets(t)[1], t["demo"])

def test_an_update_leaves_the_anchor_untouched():
    rng = np.random.default_rng(22)
    buf, _ = filled_buffer(rng, 3)
    agent, _ = encoder_agent()
    agent.make_anchor()
    before = [copy.deepcopy(n.state_dict()) for n in (agent.anchor, agent.anchor_encoder)]
    agent.update(m.sample_mixed(buf, buf, 8, rng, 0.5))
    for net, sd in zip((agent.anchor, agent.anchor_encoder), before):
        assert all(torch.equal(v, net.state_dict()[k]) for k, v in sd.items())
    assert not all(torch.equal(v, agent.actor.state_dict()[k]) for k, v in before[0].items())  # the actor moved

def test_the_actor_only_clones_in_its_first_updates(monkeypatch):
    """update() asks actor_loss for the clone-only loss while n_updates < clone_only_updates, then SAC's."""
    rng = np.random.default_rng(3)
    buf, _ = filled_buffer(rng, 2)
    agent, _ = encoder_agent()
    agent.clone_only_updates, asked, real = 2, [], agent.actor_loss
    record = lambda *a, clone_only: asked.append(clone_only) or real(*a, clone_only=clone_only)
    monkeypatch.setattr(agent, "actor_loss", record)
    batch = m.sample_mixed(buf, buf, 8, rng, 0.5)
    for _ in range(3):
        agent.update(batch)
    assert asked == [True, True, False]

def linear_demos(rng, n=8, length=20, proprio_dim=3):
    """'Demonstrations' whose actions are tanh-linear in s^p (first entry: the time fraction), reward 1 at the end."""
    buf, w = m.EpisodeReplay(n, proprio_dim, 2, None), np.array([[0.8, -0.4], [0.3, 0.6], [-0.5, 0.2]])
    for _ in range(n):
        s = rng.normal(size=(length + 1, proprio_dim)).astype(np.float32)
        s[:, 0] = np.arange(length + 1) / length
        last = np.eye(length)[-1]
        buf.add_episode(proprio=s, actions=np.tanh(s[:-1] @ w), rewards=last, terminated=last.astype(bool))
    return buf

def clone_batches(agent, demos, rng, steps, batch=64):
    """`steps` clone steps on random batches of the demos' fixed features; the last step's logs."""
    f = agent.demo_features(demos)
    m.set_lr(agent.actor_opt, agent.cfg.ft_bc_lr)  # as clone_demos does
    for _ in range(steps):
        idx = torch.as_tensor(rng.integers(len(f["actions"]), size=batch))
        logs = agent.clone_step({k: v[idx] for k, v in f.items()})
    return logs

def test_cloned_start_learns_the_demo_actions_and_its_critic_their_monte_carlo_returns():
    agent = m.SACAgent(3, 2, CFG.replace(sac_hidden=(32, 32), sac_gamma=0.9), None, seed=0)
    demos, rng = linear_demos(np.random.default_rng(0)), np.random.default_rng(1)
    f = agent.demo_features(demos)
    torch.testing.assert_close(f["returns"][:20], 0.9 ** (19 - torch.arange(20, dtype=torch.float32)))  # G_t by hand
    first, logs = clone_batches(agent, demos, rng, 1), clone_batches(agent, demos, rng, 600)
    assert logs["bc_loss"] < 0.05 * first["bc_loss"] and logs["critic_loss"] < 0.05 * first["critic_loss"]
    with torch.no_grad():
        q = torch.min(*agent.critic(f["x"], f["actions"]))
    assert (q - f["returns"]).abs().mean() < 0.05  # no bootstrap: Q(x, a_demo) is the demos' return

def test_demo_features_are_the_online_encoders_z_beside_s_p_and_cloning_leaves_the_encoder():
    """With online and key encoders made different, the features carry the online z of each observation (x' of the
    next), and clone steps move actor and critic, never an encoder (Sec. III-C)."""
    rng = np.random.default_rng(20)
    buf, episodes = filled_buffer(rng, 3)
    agent, _ = encoder_agent()
    perturbed(agent.encoder_target, 5, scale=1.0)
    f, e, row = agent.demo_features(buf), episodes[1], len(episodes[0]["actions"]) + 2  # episode 1, step 2
    with torch.no_grad():
        z = agent.encoder(torch.as_tensor(e["points"][2:4], dtype=torch.float32))
    assert torch.allclose(f["x"][row], torch.cat([torch.as_tensor(e["proprio"][2]), z[0]]), atol=1e-6)
    assert torch.allclose(f["next_x"][row], torch.cat([torch.as_tensor(e["proprio"][3]), z[1]]), atol=1e-6)
    assert torch.equal(f["actions"][row], torch.as_tensor(e["actions"][2]))
    nets = ("encoder", "encoder_target", "actor", "critic")
    before = {name: [p.detach().clone() for p in getattr(agent, name).parameters()] for name in nets}
    clone_batches(agent, buf, rng, 2, batch=8)
    changed = {name: any(not torch.equal(a, b) for a, b in zip(old, getattr(agent, name).parameters()))
               for name, old in before.items()}
    assert changed == {"encoder": False, "encoder_target": False, "actor": True, "critic": True}


# ==================================================================================================
# 13. Stage II fine-tuning and evaluation: the end-to-end pipeline
# ==================================================================================================

def metrics(run):
    return [json.loads(x) for x in (Path(run) / "metrics.jsonl").read_text().splitlines()]

PIPELINE_DEMOS = {"sealing": 2, "installation": 2, "disentanglement": 0}  # 0: pure SAC, 10-step episodes

@functools.cache
def pipeline_run(task):
    """run_pipeline on `task` (Stage I, 40 Stage II steps, evaluation), once a session in its own directory."""
    out, cwd = _SMOKE_DATA["dir"] / f"pipeline-{task}", os.getcwd()
    cfg = short_cfg(ft_steps=40, ft_demos=PIPELINE_DEMOS[task], max_episode_steps=20 if PIPELINE_DEMOS[task] else 10)
    out.mkdir()
    os.chdir(out)  # its runs/ (Stage I) lands there
    try:
        return m.run_pipeline(task, cfg, "none", str(out / "run"), resume=False, log=quiet), out / "run"
    finally:
        os.chdir(cwd)

@pytest.mark.parametrize("task", m.TASKS)
def test_pipeline_runs_end_to_end_on_each_task(task, quick_demos):
    """With demonstrations (RLPD, the cloned start) or without (pure SAC): keys once three episodes are in."""
    result, run = pipeline_run(task)
    assert set(result) >= {"success", "return", "length"} and 0.0 <= result["success"] <= 1.0
    lines = metrics(run)
    assert lines and all(np.isfinite(x["return"]) for x in lines) and "infonce_loss" in lines[-1]  # contrastive ran
    assert (run / "checkpoint.pt").exists() and (run / "test_episode.png").exists()

def test_fixed_seed_gives_identical_metrics_twice(tmp_path, monkeypatch, quick_demos):
    monkeypatch.chdir(tmp_path)  # a fresh directory: Stage I trained again too
    result = m.run_pipeline("installation", short_cfg(ft_steps=40), "none", str(tmp_path / "b"), resume=False, log=quiet)
    first, run = pipeline_run("installation")
    assert result == first and (tmp_path / "b" / "metrics.jsonl").read_text() == (run / "metrics.jsonl").read_text()

def fake_demo_job(job):
    """An 'expert episode' whose arrays carry its seed, failing on every third seed."""
    seed = job[2]
    e = {k: np.full((4 if k in ("actions", "rewards") else 5, 2), float(seed), np.float32) for k in m.DEMO_KEYS}
    e["terminated"] = np.zeros(4, dtype=bool)
    return e, seed % 3 != 0

def test_demonstrations_keep_the_successes_count_the_failures_and_are_cached(tmp_path, monkeypatch):
    cfg, logs = CFG.replace(ft_demos=4, ft_demo_seed=9, demo_cache_dir=str(tmp_path)), []
    monkeypatch.setattr(m, "_demo_job", fake_demo_job)
    demos = m.load_or_collect_demos("sealing", cfg, logs.append)
    assert [d["actions"][0, 0] for d in demos] == [10, 11, 13, 14] and "(seeds 9..14, 2 failed and skipped)" in logs[-1]
    more = m.load_or_collect_demos("sealing", cfg.replace(ft_demos=6), logs.append)  # the cache extended
    assert [d["actions"][0, 0] for d in more] == [10, 11, 13, 14, 16, 17] and "3 failed" in logs[-1]
    monkeypatch.setattr(m, "_demo_job", None)  # cached: nothing is collected again
    again = m.load_or_collect_demos("sealing", cfg, logs.append)
    assert len(again) == 4 and all(np.array_equal(a[k], b[k]) for a, b in zip(demos, again) for k in m.DEMO_KEYS)
    assert again[0]["terminated"].dtype == bool
    path = m.demo_path("sealing", cfg)
    assert path != m.demo_path("sealing", cfg.replace(ft_demo_seed=10)) and path != m.demo_path("installation", cfg)
    assert path == m.demo_path("sealing", cfg.replace(ft_demos=9, sac_lr_actor=1.0, workers=3))

def test_real_demonstrations_are_expert_successes_alike_for_any_workers(tmp_path):
    cfg = smoke_cfg(ft_demos=2)  # one worker: the session's cache, which quick_demos also reads
    one = m.load_or_collect_demos("installation", cfg, quiet)
    two = m.load_or_collect_demos("installation", cfg.replace(demo_cache_dir=str(tmp_path), workers=2), quiet)
    for a, b in zip(one, two, strict=True):
        assert all(np.array_equal(a[k], b[k]) for k in m.DEMO_KEYS)
    for d in one:  # a success: it ended terminated with Eq. (5)'s bonus
        assert d["terminated"][-1] and not d["terminated"][:-1].any() and d["rewards"][-1] > 0
        assert d["points"].shape == (len(d["actions"]) + 1, cfg.n_points, 3)
        assert d["state"].shape == (len(d["actions"]) + 1, 3 * cfg.privileged_nodes + 2)

def test_evaluation_gives_the_same_results_with_one_and_two_workers():
    """The greedy policy pickles into workers; each episode depends on its seed only: 1 and 2 workers agree, in order."""
    cfg = CFG.replace(n_points=32, encoder_widths=(16, 32), sac_hidden=(16,), max_episode_steps=6)
    agent = m.SACAgent(m.PROPRIO_DIM, 4, cfg, lambda: m.FramedEncoder(cfg).eval(), seed=3)
    policy, env = m.GreedyPolicy(agent), m.make_env("sealing", cfg)
    obs, _ = env.reset(seed=0)
    assert np.array_equal(policy(env)(obs), agent.act(obs, deterministic=True))
    one, two = (m.run_episodes("sealing", policy, 3, cfg.replace(workers=w), seed=7)[0] for w in (1, 2))
    assert json.dumps(one, default=str) == json.dumps(two, default=str)
    assert len({r["return"] for r in one}) == 3  # three different episodes, not one repeated
    state_only = m.SACAgent(2, 2, cfg, None, seed=0)  # any agent: its own sizes and encoder
    obs = {"proprio": np.array([0.3, -0.2], dtype=np.float32)}
    assert np.array_equal(m.GreedyPolicy(state_only)(None)(obs), state_only.act(obs, deterministic=True))

def test_the_bc_row_is_inr_doms_start_bit_for_bit_and_the_privileged_row_sees_the_true_state(tmp_path, monkeypatch,
                                                                                               quick_demos):
    """INR-DOM minus bc is what RL adds only if bc's networks are INR-DOM's at its first online step."""
    cfg = short_cfg(ft_steps=30, ft_demos=2)
    state = m.PointNetVAE(cfg).state_dict()
    bc = m.fine_tune("installation", cfg, "bc", str(tmp_path / "installation-bc-s0"), encoder_state=state, log=quiet)
    assert bc["steps"] == 0 and bc["updates"] == 0 and not (tmp_path / "installation-bc-s0" / "metrics.jsonl").exists()
    assert (tmp_path / "installation-bc-s0" / "test_episode.png").exists()
    logs = []
    run = m.fine_tune("installation", cfg, "privileged", str(tmp_path / "installation-privileged-s0"), log=logs.append)
    modules = torch.load(tmp_path / "installation-privileged-s0" / "checkpoint.pt", weights_only=False)["agent"]["modules"]
    assert "encoder" not in modules and run["steps"] == 30
    assert modules["actor"]["net.0.weight"].shape[1] == m.PROPRIO_DIM + 3 * cfg.privileged_nodes + 2  # s^p, true state
    x = np.concatenate([np.c_[d["proprio"], d["state"]][:-1] for d in m.load_or_collect_demos("installation", cfg, quiet)])
    for net in ("actor", "critic", "critic_target"):  # each standardised by the demos' statistics, by hand
        torch.testing.assert_close(modules[net]["inputs.mean"], torch.as_tensor(x.astype(np.float64).mean(0)).float())
        torch.testing.assert_close(modules[net]["inputs.std"], torch.as_tensor(np.where(x.std(0) < 1e-2, 1, x.std(0))).float())
    assert any("behaviour-cloned start: 4 steps on 2 demonstrations" in line for line in logs)

    def interrupted(self, action):
        raise KeyboardInterrupt
    monkeypatch.setattr(m.BandTaskEnv, "step", interrupted)  # INR-DOM saves its start and stops
    with pytest.raises(KeyboardInterrupt):
        m.fine_tune("installation", cfg, "none", str(tmp_path / "installation-none-s0"), encoder_state=state, log=quiet)
    bc, none = (torch.load(tmp_path / f"installation-{d}-s0" / "checkpoint.pt", weights_only=False)["agent"]["modules"]
                for d in ("bc", "none"))
    assert all(torch.equal(bc["encoder"][f"phi.{k}"], v) for k, v in state.items())  # Stage I's: the critic's to train
    assert none["actor"]["net.0.weight"].shape == bc["actor"]["net.0.weight"].shape
    for net in ("actor", "critic", "critic_target", "encoder"):
        assert all(torch.equal(bc[net][k], v) for k, v in none[net].items()), net
    assert all(torch.equal(bc["actor"][k], v) for k, v in none["anchor"].items())  # the anchor: the clone, not an init
    assert all(torch.equal(none["anchor_encoder"][f"phi.{k}"], v) for k, v in state.items())  # and Stage I's encoder
    with pytest.raises(KeyboardInterrupt):
        m.fine_tune("installation", cfg.replace(sac_standardise=False), "none", str(tmp_path / "raw"), encoder_state=state,
                    log=quiet)
    raw = torch.load(tmp_path / "raw" / "checkpoint.pt", weights_only=False)["agent"]["modules"]["actor"]
    assert not bc["actor"]["inputs.mean"].eq(0).all() and raw["inputs.mean"].eq(0).all() and raw["inputs.std"].eq(1).all()
    runs = m.probe_runs("installation", cfg, str(tmp_path), quiet)  # the probe reads the clouds of encoder rows only
    assert "untouched" not in runs["SAC on the true state (reference)"]

def test_a_resume_keeps_the_anchor_its_checkpoint_had_whatever_ft_bc_steps_says_now(tmp_path, quick_demos):
    """A cloned run resumed with ft_bc_steps=0 continues with its saved anchor; a run without a clone resumed with
    ft_bc_steps > 0 gets none (not an anchor copied from a random actor)."""
    state = m.PointNetVAE(short_cfg()).state_dict()
    for steps, anchored in ((4, True), (0, False)):
        cfg, out = short_cfg(ft_steps=30, ft_demos=2, ft_bc_steps=steps), str(tmp_path / str(steps))
        m.fine_tune("installation", cfg, "no-contrastive", out, encoder_state=state, log=quiet)
        saved = torch.load(Path(out) / "checkpoint.pt", weights_only=False)["agent"]["modules"]
        assert ("anchor" in saved) == anchored
        m.fine_tune("installation", cfg.replace(ft_steps=40, ft_bc_steps=4 - steps), "no-contrastive", out,
                    encoder_state=state, resume=True, log=quiet)
        resumed = torch.load(Path(out) / "checkpoint.pt", weights_only=False)["agent"]["modules"]
        assert ("anchor" in resumed) == anchored
        if anchored:
            assert all(torch.equal(v, resumed["anchor"][k]) for k, v in saved["anchor"].items())

def test_the_actor_clones_at_ft_bc_lr_and_fine_tunes_at_sac_lr_actor(tmp_path, monkeypatch, quick_demos):
    """Two distinguishable rates: every clone step sees ft_bc_lr, every online update sac_lr_actor."""
    cfg, seen = short_cfg(ft_steps=30, ft_demos=2, ft_bc_lr=1e-3, sac_lr_actor=2e-5), {"clone_step": [], "update": []}
    def recording(real, lrs):
        def method(self, *a):
            lrs.append(self.actor_opt.param_groups[0]["lr"])
            return real(self, *a)
        return method
    for name, lrs in seen.items():
        monkeypatch.setattr(m.SACAgent, name, recording(getattr(m.SACAgent, name), lrs))
    m.fine_tune("installation", cfg, "no-contrastive", str(tmp_path), encoder_state=m.PointNetVAE(cfg).state_dict(),
                log=quiet)
    assert set(seen["clone_step"]) == {1e-3} and set(seen["update"]) == {2e-5} and len(seen["update"]) == 10  # after the first episode
    with pytest.raises(ValueError, match="ft_bc_lr"):
        m.fine_tune("installation", cfg.replace(ft_bc_lr=-1.0), "none", str(tmp_path / "bad"), log=quiet)

def test_training_episodes_log_whether_they_grasped_the_band(tmp_path, monkeypatch, quick_demos):
    """By an agent acting as the expert does (it grasps within 20 steps) and one closing its jaws on nothing."""
    cfg, made, real = short_cfg(ft_steps=20, ft_demos=2, ft_bc_steps=0, ft_warmup=0), [], m.make_env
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
        m.fine_tune("installation", cfg, "no-contrastive", str(tmp_path / str(grasps)),
                    encoder_state=m.PointNetVAE(cfg).state_dict(), log=quiet)
        assert [x["grasped"] for x in metrics(tmp_path / str(grasps))] == [grasps]

class _FirstUpdate(Exception):
    """Raised by the recording update below: the batch is seen, the run need go no further."""

def test_fine_tuning_batches_take_their_demo_rows_from_the_demonstrations(tmp_path, monkeypatch, quick_demos):
    """fine_tune's RLPD batch: the rows marked demo (the BC term's) hold the expert's actions, the others the warm-up's
    uniform draws (rng seeded by cfg.seed)."""
    cfg, seen = smoke_cfg(max_episode_steps=4, ft_steps=5, ft_warmup=4, ft_demos=1, ft_bc_steps=0, sac_batch_size=16), []

    def recording(agent, batch, keys=None):
        seen.append(batch)
        raise _FirstUpdate
    monkeypatch.setattr(m.SACAgent, "update", recording)
    with pytest.raises(_FirstUpdate):  # the first update: after the one warm-up episode
        m.fine_tune("installation", cfg, "no-contrastive", str(tmp_path), encoder_state=m.PointNetVAE(cfg).state_dict(),
                    log=quiet)
    rng = np.random.default_rng(cfg.seed)
    warm_up = {tuple(rng.uniform(-1, 1, 4).astype(np.float32)) for _ in range(4)}
    expert = {tuple(a) for a in quick_demos("installation", cfg)[0]["actions"]}
    demo = seen[0]["demo"] == 1
    assert demo.sum() == round(cfg.rlpd_demo_fraction * 16) and 0 < demo.sum() < 16
    demo_rows, online_rows = ({tuple(a) for a in seen[0]["actions"][rows]} for rows in (demo, ~demo))
    assert demo_rows <= expert and not demo_rows & warm_up and online_rows <= warm_up  # BC clones the expert

def test_contrastive_and_no_contrastive_runs_see_the_same_rl_batches_and_log_key_drift(tmp_path, monkeypatch,
                                                                                        quick_demos):
    """Key sampling has its own generator: for one seed INR-DOM and -cl see the same demonstrations and RL batches until
    their buffers differ (the first post-warm-up episode ends at step 24: 9 updates sample the two warm-up episodes)."""
    seen, original = {}, m.sample_mixed
    cfg = smoke_cfg(max_episode_steps=8, ft_steps=32, ft_warmup=16, ft_demos=2, ft_bc_steps=0)

    def recording(ablation):
        def sample(online, demos, batch, rng, fraction):
            out = original(online, demos, batch, rng, fraction)
            seen[ablation].append((len(online), out["actions"].copy(), out["points"].copy()))
            return out
        return sample
    for ablation in ("none", "no-contrastive"):
        seen[ablation] = []
        monkeypatch.setattr(m, "sample_mixed", recording(ablation))
        m.fine_tune("installation", cfg, ablation, str(tmp_path / ablation), encoder_state=m.PointNetVAE(cfg).state_dict(),
                    log=quiet)
    assert [n for n, *_ in seen["none"]][:10] == [1] + [2] * 8 + [3]  # the 10th update: a third episode in
    for (n1, a1, p1), (n2, a2, p2) in zip(seen["none"][:9], seen["no-contrastive"][:9], strict=True):
        assert n1 == n2 and np.array_equal(a1, a2) and np.array_equal(p1, p2)
    lines = metrics(tmp_path / "none")  # the fields metrics.jsonl carries per episode
    assert np.isnan(lines[0]["key_drift"]) and all(0 <= x["key_drift"] <= 2 for x in lines[1:])
    assert lines[2]["key_drift"] > 0  # the key encoder moved during an episode of updates
    last = lines[-1]
    assert last["grad_ratio"] > 0 and last["grad_rl"] > 0 and last["grad_nce"] > 0  # episode means: InfoNCE ran
    assert np.isfinite(last["q_demo"]) and np.isfinite(last["mc_demo"]) and last["mc_demo"] <= 100
    assert last["z_shift"] > 0 and last["z_spread"] > 0 and 0 < last["demo_action_error"] <= 2  # the encoder moved
    assert -1 <= last["z_cos"] <= 1
    np.testing.assert_allclose(m.discounted_returns(np.array([1.0, 0.0, 2.0]), 0.5), [1.5, 1.0, 2.0])  # MC return

def test_demo_watch_splits_the_encoders_move_into_a_shared_shift_and_a_spread_in_the_heads_units():
    """An encoder whose output moves by c in every row shifts by median |c / std| and spreads 0; perturbed weights
    spread; the action error is the actor's mean |tanh(mean) - a_demo| on the watched rows, by hand."""
    rng = np.random.default_rng(23)
    buf, _ = filled_buffer(rng, 3)
    agent, cfg = encoder_agent()
    watch = m.DemoWatch(buf, cfg, agent, n=16)
    std = torch.linspace(0.5, 2.0, 8)
    agent.actor.inputs.std[14:] = std
    first = watch(agent)
    assert first["z_shift"] == 0 and first["z_spread"] == 0
    c = torch.linspace(-0.4, 0.6, 8)
    with torch.no_grad():
        agent.encoder.head.bias.add_(c)
    moved = watch(agent)
    assert moved["z_shift"] == pytest.approx((c / std).abs().median().item(), rel=1e-5) and moved["z_spread"] < 1e-6
    perturbed(agent.encoder.point_mlp, 8)
    assert watch(agent)["z_spread"] > 0.01
    t = agent._tensors(watch.batch)
    with torch.no_grad():
        a = torch.tanh(agent.actor(agent._features(t["proprio"], t["points"], agent.encoder))[0])
    assert watch(agent)["demo_action_error"] == pytest.approx((a - t["actions"]).abs().mean().item(), rel=1e-6)
    u = F.normalize(agent._z(agent.encoder, t["points"]).double(), dim=-1)
    pairs = (u @ u.T)[~torch.eye(16, dtype=torch.bool)]  # by brute force: every ordered pair of distinct rows
    assert watch(agent)["z_cos"] == pytest.approx(pairs.mean().item(), rel=1e-9)

def test_fields_fine_tune_takes_as_given_are_checked_before_it_starts(tmp_path):
    """ema_update, info_nce, EpisodeReplay and sample_mixed do not check these: fine_tune does, before it starts."""
    for field, value in (("ft_steps", 0), ("sac_tau", -0.1), ("cl_momentum", 1.5), ("rlpd_demo_fraction", 2.0),
                         ("cl_tau", 0.0), ("sac_batch_size", 0), ("replay_capacity_episodes", 0)):
        with pytest.raises(ValueError, match=field):
            m.fine_tune("sealing", smoke_cfg().replace(**{field: value}), "no-pretrain", str(tmp_path / "x"))
    assert not (tmp_path / "x").exists()

def test_checkpoint_from_another_config_or_corrupt_is_a_clear_error(tmp_path):
    cfg, kind = short_cfg(ft_steps=20, ft_demos=0), "stage2-sealing-no-pretrain"
    m.fine_tune("sealing", cfg, "no-pretrain", str(tmp_path / "run"), log=quiet)
    path = str(tmp_path / "run" / "checkpoint.pt")
    (episode,) = torch.load(path, weights_only=False)["online"]["episodes"]  # a time-out is stored as not terminal
    assert len(episode["terminated"]) == 20 and not np.asarray(episode["terminated"]).any()
    m.load_checkpoint(path, cfg.replace(sac_gamma=0.9, sac_lr_actor=1e-4), kind=kind)
    with pytest.raises(ValueError, match="sac_hidden"):  # hyperparameters may change, the networks' shapes not
        m.load_checkpoint(path, cfg.replace(sac_hidden=(8,)), kind=kind)
    # -p trains no Stage I: fields only Stage I reads do not refuse its checkpoint, but do refuse a pre-trained run's
    stage1_change = cfg.replace(pretrain_steps=7, stage1_lr_schedule="constant", siren_width=8)
    m.load_checkpoint(path, stage1_change, kind=kind)
    with pytest.raises(ValueError, match="another config"):  # the encoder's own fields still count
        m.load_checkpoint(path, cfg.replace(n_z=8), kind=kind)
    state = torch.load(path, weights_only=False)
    torch.save({**state, "kind": "stage2-sealing-none"}, tmp_path / "full.pt")
    with pytest.raises(ValueError, match="pretrain_steps"):
        m.load_checkpoint(str(tmp_path / "full.pt"), stage1_change, kind="stage2-sealing-none")
    torch.save({**state, "config": {**state["config"], "retired_field": 1}}, tmp_path / "older.pt")  # read by no one
    m.load_checkpoint(str(tmp_path / "older.pt"), cfg, kind=kind)
    m.load_checkpoint(path, cfg.replace(pretrain_log_every=3, eval_dense_factor=2), kind=kind)  # Stage I reporting
    assert m.stage1_dir(cfg) == m.stage1_dir(cfg.replace(pretrain_log_every=3, eval_points=8))
    assert m.stage1_dir(cfg) != m.stage1_dir(cfg.replace(pretrain_steps=7))
    with pytest.raises(ValueError, match="another config"):
        m.fine_tune("sealing", cfg.replace(ft_demo_seed=7), "no-pretrain", str(tmp_path / "run"), resume=True, log=quiet)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        m.load_checkpoint(str(tmp_path / "bad.pt"), cfg, kind=kind)
    with pytest.raises(ValueError, match=r"unreadable as an inr-dom-stage1-checkpoint-v1 checkpoint \(corrupt, or of another kind\): UnpicklingError: [^\n]*$"):
        m.load_checkpoint(path, cfg, m.STAGE1_KIND)  # a Stage II file: one line, not torch's weights_only essay

def test_interrupted_and_resumed_fine_tuning_equals_uninterrupted_and_a_larger_budget_continues(tmp_path, monkeypatch,
                                                                                                 quick_demos):
    """Ctrl-C mid-episode, then --resume: the same policy and numbers as a run never interrupted (the checkpoint holds
    the replay and all generators); a finished run resumed with a larger ft_steps continues from its checkpoint."""
    cfg = short_cfg(checkpoint_every_episodes=100, ft_steps=60)  # only Ctrl-C saves mid-run
    ref = m.fine_tune("sealing", cfg, "no-pretrain", str(tmp_path / "ref"), log=quiet)
    update, calls, logs = m.SACAgent.update, [], []

    def interrupting_update(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 35:  # step 55: mid-episode 3, two episodes buffered, keys assigned throughout
            raise KeyboardInterrupt
        return update(self, *args, **kwargs)
    monkeypatch.setattr(m.SACAgent, "update", interrupting_update)
    with pytest.raises(KeyboardInterrupt):
        m.fine_tune("sealing", cfg, "no-pretrain", str(tmp_path / "cut"), log=logs.append)
    monkeypatch.setattr(m.SACAgent, "update", update)
    assert any("interrupted: checkpoint saved" in line for line in logs)
    assert m.fine_tune("sealing", cfg, "no-pretrain", str(tmp_path / "cut"), resume=True, log=quiet) == ref
    a, b = (torch.load(tmp_path / d / "checkpoint.pt", weights_only=False)["agent"]["modules"] for d in ("ref", "cut"))
    assert {"anchor", "anchor_encoder"} <= a.keys()  # the cloned start's anchor is part of what a resume restores
    assert all(torch.equal(a[name][k], b[name][k]) for name in a for k in a[name])
    assert (tmp_path / "ref" / "metrics.jsonl").read_text() == (tmp_path / "cut" / "metrics.jsonl").read_text()
    more = m.fine_tune("sealing", cfg.replace(ft_steps=80), "no-pretrain", str(tmp_path / "ref"), resume=True,
                       log=logs.append)
    assert any("resumed from" in line and "step 60" in line for line in logs) and more["steps"] == 80


# ==================================================================================================
# 14. Benchmarks
# ==================================================================================================

def test_sac_benchmark_runs_real_updates(monkeypatch):
    """The benchmark times genuine updates: the agent's update counter advances (no timing asserted)."""
    seen, real_update = [], m.SACAgent.update
    record = lambda self, batch, keys=None: seen.append(keys is not None) or real_update(self, batch, keys)
    monkeypatch.setattr(m.SACAgent, "update", record)
    assert m.bench_sac(smoke_cfg(), updates=3)["updates_per_s"] > 0 and seen == [True, True, True]


# ==================================================================================================
# 15. Figures and the latent-space probe
# ==================================================================================================

def test_pca_2d_finds_the_plane_of_the_data():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(6, 2)))[0]  # (6, 2) orthonormal
    x = (rng.normal(size=(50, 2)) * [3.0, 1.0]) @ basis.T + 5.0  # a 2-D cloud in 6-D, off the origin
    xy = m.pca_2d(x)
    assert xy.shape == (50, 2) and xy[:, 0].var() > xy[:, 1].var()
    np.testing.assert_allclose(m.cdist(xy, xy), m.cdist(x, x), atol=1e-9)  # distances kept exactly

def test_reward_curves_average_bins_then_seeds(tmp_path):
    for seed, offset, finished in ((0, 0.0, True), (1, 10.0, True), (2, 100.0, False)):
        run = tmp_path / f"sealing-none-s{seed}"
        run.mkdir()
        rows = [{"step": 10 * (k + 1), "return": float(k) + offset} for k in range(4 if finished else 2)]
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        if finished:  # (seed 2 is still training: left out)
            (run / "result.json").write_text("{}")
    steps, ret = m.reward_curves(str(tmp_path), bins=2)["sealing"]["INR-DOM"]
    assert steps == [10.0, 30.0] and ret == [0.5 + 5.0, 2.5 + 5.0]  # bins (0, 20], (20, 40], then the seeds' mean

@pytest.fixture
def shared_expert_states(monkeypatch):
    """m.expert_states, each (task, config, episodes) rolled out once a session: figures and probe read the same."""
    real, cache = m.expert_states, _SMOKE_DATA.setdefault("states", {})

    def cached(task, cfg, episodes):
        key = (task, episodes, repr(cfg.replace(fig_dir="")))
        if key not in cache:
            cache[key] = real(task, cfg, episodes)
        return cache[key]
    monkeypatch.setattr(m, "expert_states", cached)
    return cached

def test_figures_experiment_writes_data_and_survives_without_matplotlib(tmp_path, monkeypatch, shared_expert_states):
    monkeypatch.chdir(tmp_path)
    import builtins
    real_import = builtins.__import__

    def no_matplotlib(name, *args, **kwargs):
        if name.startswith("matplotlib"):
            raise ImportError("no matplotlib here")
        return real_import(name, *args, **kwargs)
    monkeypatch.setattr(builtins, "__import__", no_matplotlib)
    cfg, logs = smoke_cfg(fig_episodes=8, max_episode_steps=20, probe_pairs=4, fig_dir=str(tmp_path / "fig")), []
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
    latent = {"xy": rng.normal(size=(8, 2)).tolist(), "twist": [-2, -1, 0, 1, 2, 1, -1, 0], "episode": [0] * 4 + [1] * 4,
              "t": [0, 1, 2, 3] * 2, "convergence": 0.5}
    result = {"reward_curves": {"sealing": {"INR-DOM": ([100.0, 200.0], [-3.0, -2.0])}},
              "reconstruction": {"band": "ID8-CSD1.5", "twist": 1, "cd": 0.01, "emd": 0.02, "copy_cd": 0.008,
                                 "copy_emd": 0.015, "partial": cloud, "reconstruction": None, "complete": cloud},
              "latent_maps": {"Stage I encoder": latent}}
    written = m.plot_figures(result, tmp_path, log=quiet)
    assert len(written) == 3 and all(os.path.getsize(p) > 1000 for p in written)

def test_ridge_fit_is_least_squares_at_zero_penalty_shrinks_with_it_and_leaves_the_bias_alone():
    rng = np.random.default_rng(0)
    x, w_true = rng.normal(size=(50, 3)), np.array([1.0, -2.0, 0.5])
    y = x @ w_true + 3.0
    np.testing.assert_allclose(m.ridge_fit(x, y, 0.0), [*w_true, 3.0], atol=1e-10)
    noisy = y + rng.normal(size=50)
    lstsq = np.linalg.lstsq(np.column_stack([x, np.ones(50)]), noisy, rcond=None)[0]
    np.testing.assert_allclose(m.ridge_fit(x, noisy, 0.0), lstsq, atol=1e-10)
    assert np.linalg.norm(m.ridge_fit(x, y, 1e4)[:3]) < 0.1 * np.linalg.norm(w_true)
    # a large offset in x and y: the closed form on centred data, w = (Xc'Xc + lambda I)^-1 Xc'yc, b = mean(y) - mean(x) w
    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 3)) + [5.0, -3.0, 2.0]
    y = x @ w_true + 200.0 + rng.normal(size=40)
    xc, yc = x - x.mean(0), y - y.mean()
    w = np.linalg.solve(xc.T @ xc + 30.0 * np.eye(3), xc.T @ yc)
    np.testing.assert_allclose(m.ridge_fit(x, y, 30.0), [*w, y.mean() - x.mean(0) @ w], rtol=1e-9)
    assert np.linalg.norm(w) < 0.9 * np.linalg.norm(w_true)  # the penalty does shrink w

def synthetic_states(episodes=8, length=10):
    ep, t = np.repeat(np.arange(episodes), length + 1), np.tile(np.arange(length + 1), episodes)
    twist = np.where(ep % 2 == 0, 1, -1) * np.where(t < length, 1, 0)
    return {"episode": ep, "t": t, "progress": t / length, "twist": twist, "band": ep.copy()}

def test_probe_scores_on_embeddings_that_hold_the_answer_or_nothing():
    states, rng = synthetic_states(), np.random.default_rng(0)
    angle = states["progress"] * np.pi / 2  # z turns with progress: cosine nearest = same progress
    told = np.column_stack([np.cos(angle), np.sin(angle), np.sign(states["twist"]), 1e-3 * rng.normal(size=(len(angle), 2))])
    good = m.probe_scores(told, states, penalty=1e-3)
    assert good["progress_r2"] > 0.9 and good["alignment_error"] < 0.05 and good["key_same_sign"] == 1.0
    assert good["key_same_sign_chance"] == pytest.approx(3 / 7)  # of the 7 other episodes, 3 share the sign
    pairs = np.column_stack([told[:, :2], np.eye(4)[states["episode"] // 2] * 5.0])  # 2k and 2k + 1 alike
    assert m.probe_scores(pairs, states, penalty=1e-3)["key_same_sign"] == 0.0  # they differ in sign
    noise = m.probe_scores(rng.normal(size=(len(angle), 5)), states, penalty=1e-3)
    assert noise["alignment_error"] > 0.5 * noise["alignment_chance"] and noise["progress_r2"] < 0.5
    assert good["alignment_chance"] == pytest.approx(noise["alignment_chance"])
    twin_code = rng.normal(size=(4, 11, 5))[states["episode"] // 2, states["t"]]  # a mirror start matches its twin
    assert m.probe_scores(twin_code, states, penalty=1e-3)["alignment_error"] == 0.0  # bands all differ
    paired = m.probe_scores(twin_code, {**states, "band": states["episode"] // 2}, penalty=1e-3)  # one band: no count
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
    pair, sign, rng = np.repeat(np.arange(40), 2), np.tile([1.0, -1.0], 40), np.random.default_rng(0)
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
    cfg, seen = smoke_cfg(fig_episodes=8, max_episode_steps=20, probe_pairs=4), []
    monkeypatch.setattr(m, "expert_states", lambda *a: seen.append(shared_expert_states(*a)) or seen[-1])
    rows = m.experiment_probe("disentanglement", cfg, root=str(tmp_path), log=quiet)["rows"]
    assert list(rows) == ["noise (reference)", "cloud statistics (reference)", "random init", "Stage I", "INR-DOM",
                          "INR-DOM -cl", "INR-DOM -p", "BC only (reference)"]
    r = rows["random init"]
    assert 0.0 <= r["paired_sign_accuracy"] <= 1.0 and r["paired_sign_low"] <= r["paired_sign_accuracy"] <= r["paired_sign_high"]
    assert "--stage pretrain" in rows["Stage I"]["missing"] and "--ablation none" in rows["INR-DOM"]["missing"]
    saved = json.loads((tmp_path / "probe-disentanglement.json").read_text())
    assert saved["rows"]["random init"] == pytest.approx(rows["random init"], nan_ok=True)
    states = seen[0]
    starts = [states["points"][states["episode"] == e][0].tobytes() for e in range(8)]
    assert len(set(starts)) == 8 and len(states["band"]) == len(states["t"])  # no episode repeats another

def test_stage2_diagnostics_summarise_the_episodes_after_warm_up(tmp_path):
    rows = [{"step": 100, "key_drift": float("nan"), "q_demo": 0.0, "mc_demo": -1.0},
            {"step": 300, "key_drift": 0.5, "grad_ratio": 100.0, "q_demo": 1.0, "mc_demo": -1.0}]
    rows += [{"step": 300 + 10 * i, "key_drift": 0.01 * i, "grad_ratio": float(i), "q_demo": 2.0 + i, "mc_demo": -1.0}
             for i in range(1, 6)]
    path = tmp_path / "metrics.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    d = m.stage2_diagnostics(path, warmup=200)
    assert d["drift_median"] == pytest.approx(0.035) and d["drift_max"] == 0.5  # the NaN and step 100 left out
    assert d["ratio_median"] == pytest.approx(3.5) and d["q_demo"] == 7.0 and d["mc_demo"] == -1.0
    path.write_text("\n".join(json.dumps({k: v for k, v in r.items() if k != "grad_ratio"}) for r in rows) + "\n")
    assert "ratio_median" not in m.stage2_diagnostics(path, warmup=200)


# ==================================================================================================
# 16. CLI and Table I
# ==================================================================================================

def test_smoke_config_writes_only_under_runs_smoke():
    """`--smoke` must never overwrite a real run's data, folds or figures."""
    default, smoke = dataclasses.asdict(m.Config()), dataclasses.asdict(m.Config().replace(**m.SMOKE))
    dirs = {k: smoke[k] for k, v in default.items() if isinstance(v, str) and v.startswith("runs/")}
    assert set(dirs) >= {"data_cache_dir", "loo_dir", "fig_dir"}
    assert all(d.startswith("runs/smoke/") for d in dirs.values()), dirs

def test_set_overrides_are_parsed_by_field_type_and_checked():
    got = m.parse_overrides(["pretrain_resample_queries=false", "sac_hidden=(64, 32)", "sac_lr_encoder=1e-3", "cl_pool=7"])
    assert got == {"pretrain_resample_queries": False, "sac_hidden": (64, 32), "sac_lr_encoder": 1e-3, "cl_pool": 7}
    for bad, match in (("nofield=1", "not FIELD=VALUE"), ("cl_pool", "not FIELD=VALUE"), ("cl_pool=1.5", "takes a int"),
                       ("pretrain_resample_queries=yes", "takes a bool"), ("cam_position=(1, 2)", "tuple of 3 numbers"),
                       ("encoder_widths=()", "non-empty tuple"), ("data_pole_radius={1: 2}", "tuple of 2 numbers")):
        with pytest.raises(ValueError, match=match):
            m.parse_overrides([bad])

def test_cli_unknown_task_or_ablation_exits_with_the_valid_ones(capsys):
    for argv, valid in (("--task folding --expert 1", "disentanglement"), ("--task sealing --ablation no-skill", "no-pretrain")):
        with pytest.raises(SystemExit) as exit_info:
            m.main(argv.split())
        assert exit_info.value.code != 0 and valid in capsys.readouterr().err

CLI_ERRORS = [  # "argv | what its one-line error names"
    "--task sealing --set checkpoint_every_episodes=0 | checkpoint_every_episodes", "--task sealing --set seal_arc=0.5 | seal_arc",
    "--task sealing --expert 1 --set seal_arc=0.5 | seal_arc", "--task sealing --set sac_batch_size=0 | sac_batch_size",
    "--task sealing --set cl_pool=2 | cl_pool", "--task sealing --set n_medial=0 | n_medial", "--task sealing --set n_z=0 | n_z",
    "--task sealing --set eval_points=256 | exceeds n_points", "--task sealing --set dt=0 | dt must be",
    "--task sealing --set seed=3 | --seed N", "--task sealing --set ft_steps=-5 | ft_steps must be >= 1, got -5",
    "--task sealing --set cl_pool=x | cl_pool takes a int", "--task sealing --expert 1 --set device=tpu | device must be",
    "--stage pretrain --set data_pairs_per_type=0 | data_pairs_per_type must be >= 1",
    "--experiment recon --set workers=-1 | workers must be >= 0", "--experiment probe --set fig_episodes=6 | fig_episodes",
    "--experiment figures --set fig_episodes=6 | fig_episodes"]  # figures: before its Stage I

@pytest.mark.parametrize("case", CLI_ERRORS)
def test_cli_checks_every_range_before_any_stage_starts(case, tmp_path, monkeypatch, capsys):
    """A bad --set value is one line and exit code 2 before the data set or Stage I, not after."""
    monkeypatch.chdir(tmp_path)
    argv, message = case.split(" | ")
    assert m.main(argv.split()) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not (tmp_path / "runs").exists()  # nothing was generated or trained

def test_table1_experiment_runs_and_resumes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = smoke_cfg(ft_steps=24, ft_eval_episodes=1, max_episode_steps=12, ft_demos=0)  # short cells: RL only
    root, logs, variants = str(tmp_path / "table1"), [], ("none",)  # other variants: test_cli_table1

    def table1(log, workers=1, c=cfg):
        return m.experiment_table1(c, seeds=(0, 1), tasks=("installation",), variants=variants, workers=workers,
                                   root=root, log=log)
    first = table1(logs.append, workers=2)
    # Stage I of each training seed, seed 1's in a worker before any cell: the cells reuse it
    assert logs[0] == f"[table1] Stage I of seed 0, 1 ({cfg.pretrain_steps} steps each; reused when cached)"
    assert "[table1] Stage I of seed 1 ready" in logs
    assert "[stage1] step" in (tmp_path / m.stage1_dir(cfg.replace(seed=1)) / "log.txt").read_text()
    assert "[stage1] step" not in (tmp_path / "table1" / "installation-none-s1" / "log.txt").read_text()  # loaded
    cells = [line for line in logs if line.startswith(("[table1] 1/2", "[table1] 2/2"))]
    assert re.search(r"seed 0: success \d\.\d\d \| 1 cells to train, ETA \d+ min$", cells[0])
    assert cells[1].endswith("0 cells to train, ETA 0 min")
    assert first["table"].count("\n") == 2 and first["cd_table"].count("\n") == 2  # header, rule, the variant
    assert set(first["cells"]) == {f"{a}/installation" for a in variants}
    assert all(0 <= v[0] <= 100 for v in first["cells"].values()) and all(v[0] > 0 for v in first["final_cd_mm"].values())
    logs = []
    assert table1(logs.append) == first  # finished cells are kept: a rerun resumes, same numbers
    assert logs[0].startswith("[table1] Stage I of seed 0 (")  # no other seed's Stage I is needed
    assert any(line.startswith("[table1] 2 cells of 24 steps, 0 to train") for line in logs)  # no made-up ETA
    done = [line for line in logs if line.startswith("[table1]") and "/2 " in line]
    assert len(done) == 2 and all("(finished before) | 0 cells to train, ETA 0 min" in line for line in done)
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
                   f"data_cache_dir={_SMOKE_DATA['dir']}", "--set", "ft_steps=30", "--set", "threads=1"]) == 0
    assert cells == [("installation", a, 0, 30) for a in m.VARIANTS]
    table = (tmp_path / "runs" / "smoke-table1" / "table1-installation.md").read_text()
    assert "| variant | installation |" in table and "sealing" not in table and "| INR-DOM -p | 50 +- 0 |" in table
    assert "INR-DOM -p" in capsys.readouterr().out


# ==================================================================================================
# Bad input at the user's boundary: a ValueError that names the problem, never a deep traceback
# ==================================================================================================

def nan_ring():
    c = ring()
    c[3, 1] = np.nan
    return c

def stage1_step_on(change):
    """A Stage I step on a torus batch edited by `change` (batch -> batch)."""
    cfg = tiny_cfg()
    model = m.INR(cfg, seed=0)
    m.pretrain_step(model, m.make_stage1_optimiser(model, cfg), change(torus_batch(np.random.default_rng(0), 16, 8, 8)), cfg)

def update_with_column_rewards():
    rng = np.random.default_rng(17)
    batch = filled_buffer(rng, 2)[0].sample_transitions(8, rng)
    encoder_agent()[0].update({**batch, "rewards": batch["rewards"][:, None]})  # (B, 1) would broadcast

def reset_with(options, task="disentanglement"):
    m.make_env(task).reset(seed=0, options=options)

def stepped(task, action):
    env = m.make_env(task)
    env.reset(seed=0)
    env.step(action)

Q4 = torch.zeros(4, 8)
BAD_INPUT = {  # case: (call, what its message must name)
    "config: unknown field": (lambda: m.Config().replace(no_such_field=1), "unknown config field"),
    "config: device tpu": (lambda: m.resolve_device(CFG.replace(device="tpu")), "device must be"),
    "FPS: start out of range": (lambda: farthest_point_sampling(np.zeros((5, 3)), 3, start=5), "start"),
    "EMD: sets of two sizes": (lambda: earth_movers_distance(np.zeros((7, 3)), np.zeros((9, 3))), "equal-size"),
    "camera: 2-D centres": (lambda: DepthCamera(CAM).observe(ring()[:, :2], 0.005, [], 64), r"centres.*shape"),
    "camera: NaN centres": (lambda: DepthCamera(CAM).observe(nan_ring(), 0.005, [], 64), r"centres.*NaN"),
    "camera: zero radius": (lambda: depth_image(DepthCamera(CAM), ring(), 0.0, []), "radius"),
    "complete cloud: 2 centres": (lambda: complete_cloud(ring()[:2], 0.005, 10, np.random.default_rng(0)),
                                  r"centres.*at least 3"),
    "tube SDF: NaN points": (lambda: tube_sdf(nan_ring(), ring(), 0.005), r"points.*NaN"),
    "medial axis: NaN centres": (lambda: m.medial_axis(nan_ring(), 128), r"centres.*NaN"),
    "medial axis: no nodes": (lambda: m.medial_axis(ring(), 0), "n_nodes must be >= 1"),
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
    "env: human render mode": (lambda: m.make_env("sealing", render_mode="human"), "render_mode"),
    "env: seal_arc below the corner": (lambda: m.make_env("sealing", CFG.replace(seal_arc=0.5)), "seal_arc"),
    "reset: misspelt option": (lambda: reset_with({"half_twist": 1}), "only reset option is 'half_twists'"),
    "reset: fractional twist": (lambda: reset_with({"half_twists": 1.5}), "integer"),
    "reset: bool twist": (lambda: reset_with({"half_twists": True}), "integer"),
    "reset: three half twists": (lambda: reset_with({"half_twists": 3}), "integer in"),
    "reset: untwisted start": (lambda: reset_with({"half_twists": 0}), "twisted start"),
    "reset: sealing options": (lambda: reset_with({"half_twists": 1}, "sealing"), "sealing takes no reset options"),
    "frame: zero half size": (lambda: m.normalise_frame(np.zeros((2, 3)), (0, 0, 0), 0.0), "positive"),
    "encoder: 2-D points": (lambda: m.INR(tiny_cfg(), seed=0).encode(torch.zeros(2, 10, 2)), "shape"),
    "encoder: one cloud unbatched": (lambda: m.INR(tiny_cfg(), seed=0).encode(torch.zeros(10, 3)), "shape"),
    "encoder: empty cloud": (lambda: m.INR(tiny_cfg(), seed=0).encode(torch.zeros(2, 0, 3)), "shape"),
    "encoder: NaN point": (lambda: m.INR(tiny_cfg(), seed=0).encode(torch.tensor([[[0.0, float("nan"), 0.0]]])), "NaN"),
    "encoder: inf point": (lambda: m.INR(tiny_cfg(), seed=0).encode(torch.tensor([[[0.0, float("inf"), 0.0]]])), "NaN"),
    "Stage I batch: no medial nodes": (lambda: stage1_step_on(lambda b: {k: v for k, v in b.items() if k != "medial"}),
                                       "missing"),
    "Stage I batch: NaN surface": (lambda: stage1_step_on(lambda b: {**b, "surface": b["surface"] * float("nan")}), "NaN"),
    "Stage I batch: normals cut": (lambda: stage1_step_on(lambda b: {**b, "normals": b["normals"][:, :3]}), "normals"),
    "EMA: momentum above 1": (lambda: m.ema_update(nn.Linear(2, 2), nn.Linear(2, 2), 2.0), "momentum m must be in"),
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
    "fine-tuning: unknown ablation": (lambda: m.fine_tune("sealing", smoke_cfg(), "no-skill", "unused"), "unknown ablation"),
}

@pytest.mark.parametrize("call, match", BAD_INPUT.values(), ids=BAD_INPUT.keys())
def test_bad_input_gets_a_value_error_naming_the_problem(call, match):
    with pytest.raises(ValueError, match=match):
        call()
