"""Tests of the INR-DOM reference: each asserts a real property against independent truth."""

import itertools
import math

import numpy as np
import pytest
import torch

import inr_dom as m

torch.set_num_threads(1)
CFG = m.Config()


# --------------------------------------------------------------------------------------------------
# Helpers: drive the simulated gripper like a policy would, through the velocity interface.
# --------------------------------------------------------------------------------------------------

def two_poles(half_gap=0.07, height=0.03):
    return [m.Obstacle("cylinder", (-half_gap, 0.0), radius=0.01, z_top=height),
            m.Obstacle("cylinder", (half_gap, 0.0), radius=0.01, z_top=height)]


def looped_sim(half_twists, band=m.BandType(0.10, 0.01), half_gap=0.07):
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
    band, pole, sim = hooked_band()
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
    sim = m.BandSim(band, two_poles(0.09), CFG, n=None)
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
    band, pole, sim = hooked_band()
    goto(sim, [0.12, 0.0, sim.r], steps=40)  # pulled at table height: the pole holds the band
    assert pole.footprint_distance(sim.xy()).min() > -0.2 * sim.r  # no particle inside the pole
    assert sim.xy()[:, 0].min() < -0.015 - 0.01  # the far strand is still behind the pole
    band, pole, sim = hooked_band()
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
