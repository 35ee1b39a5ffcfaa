"""INR-DOM, a minimal single-script reference on a CPU.

Song, Ha, Park, Park: "Implicit Neural-Representation Learning for Elastic Deformable-Object
Manipulations" (INR-DOM). The paper has no public code; this file is a runnable reading of it.
Read it top to bottom like the paper:

  1. Config                        every default, once
  2. Geometry utilities            FPS, Chamfer, EMD, closed-tube SDF (Sec. IV-A)
  3. The 2.5D band simulator       pymunk particles + derived heights + crossings (Sec. IV-A)
  4. Panda velocity interface      simulated gripper and a real-robot adapter (Sec. III-C, IV-B)
  5. Depth camera                  partial point clouds by z-buffer (Sec. III-A, IV-A)
  ...                              tasks, model, Stage I, Stage II, CLI follow in later sections

Run `python inr_dom.py --help` for the command line.  Units are metres, seconds, kilograms; the
table is the plane z = 0, x right, y away from the camera, z up.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np
import pymunk
import pymunk.batch
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

# ==================================================================================================
# 1. Config: every default of the reference, declared once
# ==================================================================================================
# `Config()` is the CPU default; `Config.paper()` the paper's numbers where they differ.


@dataclass
class Config:
    # --- 2.5D band simulator (DESIGN Sec. 1; numbers found stable by a prototype) -----------------
    dt: float = 0.005  # physics step [s]; 10 ms tunnels off thin poles at 2x stretch
    substeps: int = 20  # physics steps per control step: 20 x 5 ms = the paper's 10 Hz policy
    particle_mass: float = 1e-3  # mass of one band particle [kg]
    spring_omega: float = 150.0  # neighbour spring stiffness k = m omega^2 [rad/s]
    bend_ratio: float = 1.0 / 9.0  # second-neighbour (bending) stiffness as a fraction of k
    damping_ratio: float = 0.5  # spring damping ratio
    space_damping: float = math.exp(-10.0)  # velocity kept per second: table friction, quasi-static
    collision_slop: float = 1e-4  # pymunk's allowed overlap [m]; its default 0.1 is 10 cm here
    spacing_max_csd: float = 2.5  # spacing at 2x stretch <= this many particle radii ...
    spacing_pole_clear: float = 1.0  # ... and <= r + this x the thinnest obstacle radius
    tent_slope: float = 1.0  # height fall-off per metre of arc from a raised particle ("tent")
    height_iters: int = 3  # fixed-point passes of the height rules (stacks up to 3 deep)
    crossing_gap: float = 0.95  # a new crossing needs a height gap >= this x d_CSD (rule 1)
    max_stretch: float = 3.0  # a spring longer than this x its rest length ends the episode
    # --- simulated parallel-jaw gripper (DESIGN Sec. 2) -------------------------------------------
    grasp_radius: float = 0.012  # jaw capture radius around the tip, in x-y [m]
    grasp_height: float = 0.012  # ... and its vertical reach beyond the particle radius [m]
    grasp_max_force: float = 2.0  # force limit of the pins that hold grasped particles [N]
    jaw_margin: int = 2  # particles beside the held ones that count as inside the jaws (rule 4)
    lobe_particles: int = 6  # arc (in particles, each strand) of a lobe turned by a jaw event
    ramp_particles: int = 2  # particles per strand placed on the axis where the new crossing is
    v_max: float = 0.15  # end-effector speed limit [m/s]
    w_max: float = math.pi / 2  # end-effector angular speed limit [rad/s]
    workspace_lo: tuple = (-0.30, -0.30, 0.0)  # workspace box, lower corner [m]
    workspace_hi: tuple = (0.30, 0.30, 0.25)  # workspace box, upper corner [m]
    gripper_radius: float = 0.004  # footprint of the jaw tips, kept out of obstacles [m]
    # --- real-robot adapter (Sec. IV-B: 10 Hz policy over a 1 kHz impedance controller) ----------
    control_hz: float = 10.0  # policy rate [Hz]
    watchdog_s: float = 0.3  # no action for this long -> command zero velocity [s]
    # --- depth camera (DESIGN Sec. 3) --------------------------------------------------------------
    n_points: int = 128  # N_p, points per partial cloud after FPS (paper: 1024, Sec. IV-A)
    n_medial: int = 128  # medial-axis nodes tracked along the band (Sec. IV-A)
    n_complete: int = 1024  # points of the complete cloud p-bar
    cam_width: int = 160  # depth image width [pixels]
    cam_height: int = 160  # depth image height [pixels]
    cam_fov_y_deg: float = 32.0  # vertical field of view of the pinhole camera [degrees]
    cam_position: tuple = (0.0, -0.45, 0.55)  # camera centre [m]: above and in front of the table
    cam_target: tuple = (0.0, 0.0, 0.0)  # a point on the optical axis [m]
    cam_voxel: float = 0.0  # voxel edge [m] thinning FPS candidates first; 0 = no thinning
    cam_depth_noise: float = 0.0  # std [m] of Gaussian range noise (needs an rng)
    # --- tasks (Sec. IV-A; DESIGN Sec. 4) ----------------------------------------------------------
    max_episode_steps: int = 200  # the paper's episode length
    delta_sealing: float = 0.005  # delta of Eq. (5) per task: CD to the goal cloud that counts ...
    delta_installation: float = 0.005  # ... as success [m], set between the CD of solved states ...
    delta_disentanglement: float = 0.006  # ... and of unsolved ones (measured by --expert runs)
    reward_alpha: float = 100.0  # alpha of Eq. (5) [1/m]
    random_band_prob: float = 0.3  # share of random band sizes (30 of the paper's 100 test bands)
    seal_stretch: float = 1.25  # groove centre line / band rest length (the band must stretch)
    groove_height: float = 0.015  # height of the groove's inner block [m] (outer walls: twice)
    install_stretch: float = 1.2  # ring around the cylinder / ring at rest (cylinder is wider)
    cylinder_height: float = 0.03  # [m]
    pole_radius: float = 0.01  # disentanglement poles [m]
    pole_height: float = 0.03  # [m]
    loop_stretch: float = 1.15  # band length around the poles / rest length
    # ----------------------------------------------------------------------------------------------
    seed: int = 0  # master seed

    @classmethod
    def paper(cls) -> Config:
        """The paper's numbers (Sec. III, IV-A) where they differ from the CPU default."""
        return cls(n_points=1024, cam_width=384, cam_height=384)

    def replace(self, **changes) -> Config:
        names = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise ValueError(f"unknown config field(s) {unknown}; valid: {sorted(names)}")
        return Config(**{**{n: getattr(self, n) for n in names}, **changes})


# ==================================================================================================
# 2. Geometry utilities: FPS, Chamfer, EMD, medial axis, SDF of a tube (Sec. III-B, IV-A)
# ==================================================================================================
# The band is a tube: the set of points within radius r of its closed centre-line polyline
# (particle centres in index order, segment i -> i+1 and n-1 -> 0). Equivalently it is the union
# of capsules, one per segment, i.e. the union of spheres of radius r around the densely resampled
# polyline. Everything below uses that one definition, so the SDF, the complete cloud p-bar and the
# rendered partial cloud p agree to rounding error:
# - tube_sdf: exact signed distance (distance to the polyline minus r, negative inside).
# - complete_cloud: points uniform by area on the outer tube surface with outward unit normals.
#   Candidates are drawn on every segment's cylinder and every node's sphere (the capsule pieces);
#   candidates with tube_sdf < -1 nm lie inside another piece (the inner side of a bend, where one
#   strand rests on or crosses another) and are DROPPED, so p-bar is the true outer surface and its
#   normals equal the SDF gradient.
# - medial axis: the centre line resampled to 128 equally spaced nodes (Sec. IV-A).
# - Chamfer distance: PCN's L1 convention, the mean of the two directed mean nearest-neighbour
#   Euclidean distances, in metres. EMD: exact, by linear assignment on equal-size sets.
# - farthest_point_sampling: the iterative FPS of Sec. IV-B (one distance update per chosen point).


# -------------------------------------------------------------------------------- input checks
def _as_points(name, a, min_rows=1):
    """float64 (n, 3) array, or ValueError naming the problem."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got shape {a.shape}")
    if a.shape[0] < min_rows:
        raise ValueError(f"{name} needs at least {min_rows} rows, got {a.shape[0]}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return a


def _as_loop(name, centres):
    """A closed centre line: (n >= 3, 3), finite, with non-zero length."""
    c = _as_points(name, centres, min_rows=3)
    if not np.any(np.diff(np.vstack([c, c[:1]]), axis=0)):
        raise ValueError(f"{name} has zero length (all nodes coincide)")
    return c


def _as_radius(r):
    r = float(r)
    if not (np.isfinite(r) and r > 0.0):
        raise ValueError(f"tube radius r must be a positive finite number, got {r}")
    return r


# ------------------------------------------------------------------------- sampling and metrics
def farthest_point_sampling(points, n, start=0):
    """Indices (n,) of iterative farthest point sampling of points (M, 3), from index `start`.

    Deterministic: ties go to the lowest index (argmax). If M < n, all M points are ordered by FPS
    and that order is repeated cyclically to length n (so every point appears, none is invented).
    Distances use |p|^2 - 2 p.q + |q|^2 on centred coordinates: one mat-vec per chosen point."""
    p = _as_points("points", points, min_rows=1)
    n, m = int(n), len(p)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0 <= start < m:
        raise ValueError(f"start must index points (0 <= start < {m}), got {start}")
    if m < n:
        order = farthest_point_sampling(p, m, start)
        return order[np.arange(n) % m]
    q = p - p.mean(axis=0)
    sq = np.einsum("ij,ij->i", q, q)  # (M,) |q|^2
    idx = np.empty(n, dtype=np.intp)
    idx[0] = start
    d = sq - 2.0 * (q @ q[start]) + sq[start]  # squared distance to the chosen set, (M,)
    tmp = np.empty_like(d)
    for k in range(1, n):
        i = int(d.argmax())
        idx[k] = i
        np.dot(q, q[i], out=tmp)
        tmp *= -2.0
        tmp += sq
        tmp += sq[i]
        np.minimum(d, tmp, out=d)
    return idx


def voxel_thin(points, voxel):
    """Indices (ascending) of the first point in each occupied cubic voxel of edge `voxel`."""
    p = _as_points("points", points, min_rows=0)
    if not (np.isfinite(voxel) and voxel > 0.0):
        raise ValueError(f"voxel must be a positive finite length, got {voxel}")
    if len(p) == 0:
        return np.zeros(0, dtype=np.intp)
    key = np.floor((p - p.min(axis=0)) / voxel).astype(np.int64)  # (M, 3) >= 0
    span = key.max(axis=0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, first = np.unique(flat, return_index=True)
    return np.sort(first)


def chamfer_distance(a, b):
    """PCN's CD (L1 form): (mean_a min_b |a-b| + mean_b min_a |a-b|) / 2, in metres."""
    a, b = _as_points("a", a), _as_points("b", b)
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    return 0.5 * (d_ab.mean() + d_ba.mean())


def earth_movers_distance(a, b):
    """Exact EMD of equal-size sets: mean Euclidean distance under the optimal 1-1 matching."""
    a, b = _as_points("a", a), _as_points("b", b)
    if len(a) != len(b):
        raise ValueError(f"EMD needs equal-size sets, got {len(a)} and {len(b)} points")
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)  # (N, N)
    rows, cols = linear_sum_assignment(cost)
    return cost[rows, cols].mean()


# ------------------------------------------------------------------------------ the tube itself
def resample_closed_polyline(centres, m):
    """m points equally spaced by arc length along the closed loop, starting at centres[0]."""
    c = _as_loop("centres", centres)
    m = int(m)
    if m < 1:
        raise ValueError(f"m must be >= 1, got {m}")
    closed = np.vstack([c, c[:1]])  # (n + 1, 3)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    s_new = np.arange(m) * (s[-1] / m)
    return np.stack([np.interp(s_new, s, closed[:, j]) for j in range(3)], axis=1)  # (m, 3)


def medial_axis(centres, n_nodes: int):
    """The band's medial axis: its centre line at n_nodes equally spaced nodes (Sec. IV-A)."""
    return resample_closed_polyline(centres, n_nodes)


def _segments(c):
    """Start points A (S, 3), vectors AB (S, 3) and squared lengths (S,) of the closed loop."""
    ab = np.roll(c, -1, axis=0) - c
    return c, ab, np.einsum("ij,ij->i", ab, ab)


def tube_sdf(points, centerline, radius):
    """Exact SDF (Q,) of the tube: distance to the closed polyline minus radius (< 0 inside).

    The nearest segment is found for all points x segments with two mat-muls (centred
    coordinates); the distance to that segment is then recomputed directly, so the value is exact
    to rounding even on the surface."""
    p = _as_points("points", points, min_rows=0)
    c = _as_loop("centerline", centerline)
    radius = _as_radius(radius)
    origin = c.mean(axis=0)
    p, c = p - origin, c - origin
    a, ab, l2 = _segments(c)
    l2s = np.maximum(l2, 1e-300)
    pa = p @ a.T  # (Q, S) p.a
    pab = p @ ab.T  # (Q, S) p.ab
    aab = np.einsum("ij,ij->i", a, ab)  # (S,)
    aa = np.einsum("ij,ij->i", a, a)  # (S,)
    pp = np.einsum("ij,ij->i", p, p)  # (Q,)
    t = np.clip((pab - aab) / l2s, 0.0, 1.0)  # (Q, S) closest-point parameter
    d2 = pp[:, None] - 2.0 * pa + aa - 2.0 * t * (pab - aab) + t * t * l2  # |p - a - t ab|^2
    k = d2.argmin(axis=1)  # (Q,) nearest segment
    tk = t[np.arange(len(p)), k]
    diff = p - (a[k] + tk[:, None] * ab[k])  # (Q, 3) exact offset from the nearest point
    return np.sqrt(np.einsum("ij,ij->i", diff, diff)) - radius


def _segment_normals(ab, l2):
    """Two unit normals (u, v), (S, 3) each, per segment; zero-length segments get any pair."""
    t = ab / np.sqrt(np.maximum(l2, 1e-300))[:, None]  # (S, 3) unit tangents
    ref = np.where(np.abs(t[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(t, ref)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(t, u)


def complete_cloud(centres, r, n_points, rng):
    """p-bar: n_points (n_points, 3) uniform by area on the outer tube surface, outward unit
    normals (n_points, 3).

    Candidates: on segment cylinders (area 2 pi r L_k: uniform arc parameter and angle, frame per
    segment) and on node spheres (area 4 pi r^2, uniform directions); a candidate keeps the
    radial direction of its own piece as normal. Candidates inside another piece (tube_sdf < -1 nm:
    inner sides of bends, the contact of crossing strands) are dropped and more are drawn, so the
    survivors are uniform on the true outer surface."""
    c = _as_loop("centres", centres)
    r = _as_radius(r)
    n_points = int(n_points)
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    a, ab, l2 = _segments(c)
    s = len(c)
    u, v = _segment_normals(ab, l2)
    area = np.concatenate([2.0 * np.pi * r * np.sqrt(l2), np.full(s, 4.0 * np.pi * r * r)])
    cum = np.cumsum(area) / area.sum()
    pts, nrm, have = [], [], 0
    while have < n_points:
        k = 2 * n_points
        piece = np.minimum(np.searchsorted(cum, rng.random(k), side="right"), 2 * s - 1)
        cyl = piece < s
        seg = np.where(cyl, piece, piece - s)
        theta = 2.0 * np.pi * rng.random(k)
        w_cyl = np.cos(theta)[:, None] * u[seg] + np.sin(theta)[:, None] * v[seg]  # (k, 3)
        w_sph = rng.standard_normal((k, 3))
        w_sph /= np.linalg.norm(w_sph, axis=1, keepdims=True)
        w = np.where(cyl[:, None], w_cyl, w_sph)
        along = np.where(cyl, rng.random(k), 0.0)
        p = a[seg] + along[:, None] * ab[seg] + r * w  # (k, 3)
        keep = tube_sdf(p, c, r) >= -1e-9
        pts.append(p[keep])
        nrm.append(w[keep])
        have += int(keep.sum())
    return np.concatenate(pts)[:n_points], np.concatenate(nrm)[:n_points]




def cyclic_distance(i, j, n: int):
    """Index distance along a closed ring of n particles."""
    d = np.abs(np.asarray(i) - np.asarray(j)) % n
    return np.minimum(d, n - d)


def segment_intersections(xy: np.ndarray):
    """All x-y intersections of the closed polyline xy (n, 2) with itself.

    Returns (a, b, ta, tb): segment a = (a, a+1) meets segment b = (b, b+1) at parameters ta, tb in
    [0, 1), with a < b and the two segments not adjacent.
    """
    n = len(xy)
    p, d = xy, np.roll(xy, -1, axis=0) - xy  # segment starts (n, 2) and directions (n, 2)
    a, b = np.triu_indices(n, k=2)
    keep = cyclic_distance(a, b, n) > 1
    a, b = a[keep], b[keep]
    r, s = d[a], d[b]
    denom = r[:, 0] * s[:, 1] - r[:, 1] * s[:, 0]  # cross(r, s)
    qp = p[b] - p[a]
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (qp[:, 0] * s[:, 1] - qp[:, 1] * s[:, 0]) / denom
        tb = (qp[:, 0] * r[:, 1] - qp[:, 1] * r[:, 0]) / denom
    hit = (np.abs(denom) > 1e-15) & (ta >= 0) & (ta < 1) & (tb >= 0) & (tb < 1)
    return a[hit], b[hit], ta[hit], tb[hit]


def winding_number(polygon: np.ndarray, point) -> int:
    """How many times the closed polygon (n, 2) winds around `point` (2,) (0: outside)."""
    d = polygon - np.asarray(point)
    angles = np.arctan2(d[:, 1], d[:, 0])
    turn = np.diff(np.concatenate([angles, angles[:1]]))
    return round(float(((turn + np.pi) % (2 * np.pi) - np.pi).sum()) / (2 * np.pi))


def cross2(u, v):
    """z component of the cross product of 2-D vectors (..., 2)."""
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


# ==================================================================================================
# 3. The 2.5D elastic-band simulator (Sec. IV-A; DESIGN Sec. 1)
# ==================================================================================================
# The paper simulates bands in IsaacSim. Here a band is a closed ring of pymunk circles on the
# table plane: neighbours joined by stiff springs (stretch), second neighbours by weaker ones
# (bending, with the circle as the rest shape). pymunk moves particles in x-y only; the third
# dimension is *derived* each physics step, never integrated:
#   * a resting particle sits on its support: the table, the top of an obstacle it is "HIGH" over,
#     or the band particle it crosses over (sphere resting on sphere);
#   * a held particle follows the gripper;
#   * every other particle is at least as high as a "tent" hanging from each raised particle,
#     falling off with arc length at `tent_slope`, so a lifted band looks like a lifted band.
# Obstacles (poles, groove walls, the cylinder) are static pymunk shapes with a height. A particle
# whose bottom rises above an obstacle's top becomes HIGH for that obstacle's height class (its
# shape filter stops colliding with it, in C) and becomes LOW again only once it overlaps no such
# obstacle in x-y (hysteresis: a contact re-enabled mid-overlap would pop particles through walls).
#
# Crossings make the projected knot diagram honest. Band particles collide with each other, except
# chain neighbours, through one `pre_solve` callback. On first contact of a pair (i, j) it decides:
#   rule 2: a pair next to an existing crossing entry inherits its over/under order;
#   rule 3: ... unless the neighbouring entries disagree (two equal-sign crossings of a real twist
#           meeting): then the pair collides, and the twist cannot undo itself;
#   rule 4: a pair inside the gripper's jaws and its tent never becomes a crossing, so a crossing
#           cannot slide into the grasp and vanish there;
#   rule 1: otherwise a new crossing needs a height gap >= `crossing_gap` d_CSD (lifted over);
#   else the pair collides. A rejected pair stays rejected until pymunk's `separate`, where its
#   entry is dropped (rule 5). Annihilation of a lifted-over-and-laid-back strand (an R-II pair of
#   opposite signs) needs no code: its two crossings slide together and the entries merge.
# The signed twist count T is computed from centre-line segment intersections, the over/under of
# each intersection read from the crossing table (rule 6). T may change only by a jaw event
# (Sec. 4 below); any other change, or an intersection with no table entry (a strand passed
# through another), ends the episode with that reason. Sign convention: with t_over and t_under
# the strand tangents in particle-index order, a crossing's sign is sign((t_over x t_under) . z).

BAND, CATEGORY_BITS = 1, 15  # shape-filter bit of band particles; obstacle height classes < 15


@dataclass(frozen=True)
class BandType:
    """A circular band: inside diameter d_ID and cross-section diameter d_CSD [m] (Sec. IV-A)."""

    d_id: float
    d_csd: float

    def __post_init__(self):
        if not (0.06 - 1e-9 <= self.d_id <= 0.14 + 1e-9 and 0.01 - 1e-9 <= self.d_csd <= 0.03 + 1e-9):
            raise ValueError(
                f"unknown band size d_ID={self.d_id} m, d_CSD={self.d_csd} m: the paper's test set "
                "spans d_ID in [0.06, 0.14] m and d_CSD in [0.01, 0.03] m")

    @property
    def r(self) -> float:  # particle radius = half the cross-section
        return self.d_csd / 2

    @property
    def rest_length(self) -> float:  # centre-line length L0 = pi (d_ID + d_CSD)
        return math.pi * (self.d_id + self.d_csd)

    def __str__(self):
        return f"ID{self.d_id * 100:.0f}-CSD{self.d_csd * 100:.0f}"


# The nine band types of the occlusion-recovery study (Sec. IV-A): ID x CSD in {6,10,14} x {1,2,3} cm.
BAND_TYPES = tuple(BandType(i, c) for i in (0.06, 0.10, 0.14) for c in (0.01, 0.02, 0.03))


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle with a height: an upright cylinder (pole, O-ring cylinder) or an
    axis-aligned box (groove wall). Lifted particles whose bottom clears `z_top` pass over it."""

    kind: str  # "cylinder" or "box"
    center: tuple  # (x, y) [m]
    radius: float = 0.0  # cylinder radius [m]
    half_size: tuple = (0.0, 0.0)  # box half extents (hx, hy) [m]
    z_bottom: float = 0.0
    z_top: float = 0.05

    def __post_init__(self):
        if self.kind not in ("cylinder", "box"):
            raise ValueError(f"unknown obstacle kind {self.kind!r}; valid: 'cylinder', 'box'")
        vals = [*self.center, self.z_bottom, self.z_top, self.radius, *self.half_size]
        if len(self.center) != 2 or len(self.half_size) != 2 or not np.isfinite(vals).all():
            raise ValueError(f"obstacle needs a finite 2-D center and half_size, got {self}")
        if self.z_top <= self.z_bottom:
            raise ValueError(f"obstacle z_top must exceed z_bottom, got {self}")
        if self.kind == "cylinder" and not self.radius > 0.0:
            raise ValueError(f"a cylinder obstacle needs radius > 0, got {self}")
        if self.kind == "box" and not min(self.half_size) > 0.0:
            raise ValueError(f"a box obstacle needs half_size > 0, got {self}")

    def footprint_distance(self, xy: np.ndarray) -> np.ndarray:
        """Signed x-y distance (n,) from points xy (n, 2) to the footprint (negative inside)."""
        d = xy - np.asarray(self.center)
        if self.kind == "cylinder":
            return np.linalg.norm(d, axis=1) - self.radius
        q = np.abs(d) - np.asarray(self.half_size)
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)

    def push_out(self, xy: np.ndarray, clearance: float) -> np.ndarray:
        """The point xy (2,) moved to the nearest place at least `clearance` outside the footprint."""
        d = self.footprint_distance(xy[None])[0]
        if d >= clearance:
            return xy
        eps = 1e-6
        grad = np.array([(self.footprint_distance((xy + e)[None])[0] - d) / eps
                         for e in (np.array([eps, 0.0]), np.array([0.0, eps]))])
        norm = np.linalg.norm(grad)
        grad = grad / norm if norm > 0 else np.array([1.0, 0.0])
        return xy + (clearance - d) * grad


def particle_count(band: BandType, cfg: Config, r_min_obstacle: float = 0.01) -> int:
    """Particles on the ring so that at 2x stretch neither a thin pole nor a strand slips between
    two neighbours: 2 L0 / n <= min(2.5 r, r + R_min) (DESIGN Sec. 1)."""
    spacing = min(cfg.spacing_max_csd * band.r, band.r + cfg.spacing_pole_clear * r_min_obstacle)
    return math.ceil(2 * band.rest_length / spacing)


def circle_centres(band: BandType, n: int, center=(0.0, 0.0)) -> np.ndarray:
    """The band's rest shape: n centres (n, 2) on the circle of diameter d_ID + d_CSD."""
    u = 2 * np.pi * np.arange(n) / n
    return np.asarray(center) + (band.d_id + band.d_csd) / 2 * np.stack([np.cos(u), np.sin(u)], 1)


def looped_centres(n: int, half_gap: float, lobe_radius: float, half_twists: int) -> np.ndarray:
    """A band looped around two poles at (-half_gap, 0) and (+half_gap, 0), its two strands
    between the poles twisted by `half_twists` half turns about the x axis (n, 3).

    The third column is only the geometric height of the twisted ribbon; where the strands
    overlap it decides which one is on top, so `BandSim(..., centres=...)` starts with exactly
    |half_twists| crossings of equal sign: T = half_twists (tested).
    """
    m = 4000
    s = np.linspace(0.0, 1.0, m, endpoint=False)
    x = -half_gap + 2 * half_gap * s
    phi = -half_twists * np.pi * (3 * s ** 2 - 2 * s ** 3)  # smooth from 0 to k pi
    top = np.stack([x, lobe_radius * np.cos(phi), lobe_radius * np.sin(phi)], 1)
    bottom = np.stack([x[::-1], -lobe_radius * np.cos(phi[::-1]), -lobe_radius * np.sin(phi[::-1])], 1)
    end_y = top[-1, 1]  # the top strand arrives on the right at +rho (k even) or -rho (k odd)
    u = np.linspace(0, np.pi, m // 4, endpoint=False)
    sweep = np.sign(end_y) * (np.pi / 2 - u)  # around the right pole to the bottom strand's start
    right = np.stack([half_gap + lobe_radius * np.cos(sweep), lobe_radius * np.sin(sweep), 0 * u], 1)
    left_angle = -np.pi / 2 - u  # around the left pole from the bottom strand back to the top
    left = np.stack([-half_gap + lobe_radius * np.cos(left_angle), lobe_radius * np.sin(left_angle), 0 * u], 1)
    curve = np.concatenate([top, right, bottom, left])  # (4 m + ..., 3) closed, dense
    seg = np.linalg.norm(np.diff(curve[:, :2], axis=0, append=curve[:1, :2]), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    target = np.linspace(0, seg.sum(), n, endpoint=False)
    return np.stack([np.interp(target, arc, curve[:, d]) for d in range(3)], 1)


class BandSim:
    """One band, its obstacles and the simulated gripper in a pymunk space.

    `centres` (n, 2) or (n, 3) places the band (default: its rest circle at the origin); with a
    third column the heights decide over/under of the pairs that overlap at the start, which is how
    twisted starting states are built geometrically. `step()` runs one control step (`substeps`
    physics steps) of the gripper's current command.
    """

    def __init__(self, band: BandType, obstacles=(), cfg: Config = None, centres=None, n=None):
        self.cfg = cfg = cfg or Config()
        self.band, self.obstacles = band, tuple(obstacles)
        r_min = min([o.radius for o in self.obstacles if o.kind == "cylinder"] + [0.01])
        self.n = n or (len(centres) if centres is not None else particle_count(band, cfg, r_min))
        self.r = band.r
        self.rest_spacing = band.rest_length / self.n
        if centres is None:
            centres = circle_centres(band, self.n)
        centres = np.asarray(centres, dtype=float)
        if centres.shape not in ((self.n, 2), (self.n, 3)) or not np.isfinite(centres).all():
            raise ValueError(f"centres must be a finite ({self.n}, 2) or ({self.n}, 3) array, "
                             f"got shape {centres.shape}")
        self.space = space = pymunk.Space()
        space.collision_slop = cfg.collision_slop
        space.damping = cfg.space_damping
        # Obstacles: one shape-filter bit pair per distinct height (LOW particles collide with it).
        heights = sorted({o.z_top for o in self.obstacles})
        if len(heights) > CATEGORY_BITS - 1:
            raise ValueError(f"at most {CATEGORY_BITS - 1} distinct obstacle heights")
        self.obstacle_class = np.array([heights.index(o.z_top) for o in self.obstacles], dtype=int)
        self.class_top = np.array(heights)
        self._class_onehot = (self.obstacle_class[:, None] == np.arange(len(heights))).astype(float)
        all_obstacle_bits = 0
        for o, c in zip(self.obstacles, self.obstacle_class):
            body = space.static_body
            if o.kind == "cylinder":
                shape = pymunk.Circle(body, o.radius, tuple(o.center))
            else:
                hx, hy = o.half_size
                cx, cy = o.center
                shape = pymunk.Poly(body, [(cx - hx, cy - hy), (cx + hx, cy - hy),
                                           (cx + hx, cy + hy), (cx - hx, cy + hy)])
            shape.friction = 0.0
            shape.filter = pymunk.ShapeFilter(categories=1 << (16 + c), mask=1 << (1 + c))
            all_obstacle_bits |= 1 << (16 + c)
            space.add(shape)
        self._obstacle_bits = all_obstacle_bits
        # Band particles and springs.
        m = cfg.particle_mass
        k = m * cfg.spring_omega ** 2
        damp = 2 * cfg.damping_ratio * math.sqrt(k * m)
        self.bodies, self.shapes = [], []
        self._next = np.r_[1 : self.n, 0]  # index of each particle's successor on the ring
        self._buffer = pymunk.batch.Buffer()
        for i in range(self.n):
            body = pymunk.Body(m, float("inf"))
            body.position = tuple(centres[i, :2])
            shape = pymunk.Circle(body, self.r)
            shape.friction, shape.collision_type, shape.idx = 0.0, BAND, i
            self.bodies.append(body)
            self.shapes.append(shape)
            space.add(body, shape)
        rest_radius = band.rest_length / (2 * np.pi)
        for offset, stiffness in ((1, k), (2, k * cfg.bend_ratio)):
            rest = 2 * rest_radius * math.sin(math.pi * offset / self.n)
            for i in range(self.n):
                s = pymunk.DampedSpring(self.bodies[i], self.bodies[(i + offset) % self.n],
                                        (0, 0), (0, 0), rest, stiffness, damp * stiffness / k)
                s.collide_bodies = False  # chain neighbours never self-collide (in C, at no cost)
                space.add(s)
        self.spring_rest = 2 * rest_radius * math.sin(math.pi / self.n)
        # Per-particle state of the half dimension.
        self.z = np.full(self.n, self.r)
        self.high = np.zeros((self.n, len(heights)), dtype=bool)  # HIGH per obstacle height class
        self._filter_key = np.full(self.n, -1)
        self.crossings: dict = {}  # (lo, hi) particle pair -> index of the particle on top
        space.on_collision(BAND, BAND, begin=self._band_contact, separate=self._band_separate)
        self.gripper = SimGripper(self)
        self.held = np.zeros(self.n, dtype=bool)
        self.events = 0  # jaw events so far (each changes T by exactly one)
        self.truncation: str | None = None  # why the episode must end, once it must
        if centres.shape[1] == 3:
            self._record_initial_crossings(centres)
            if len(heights):  # a particle placed on an obstacle's top starts HIGH for it
                self.high = (centres[:, 2] - self.r)[:, None] >= self.class_top[None, :] - 1e-9
        overlap = self._obstacle_overlap(centres[:, :2])
        if (overlap & ~self.high[:, self.obstacle_class]).any():
            raise ValueError("the starting state puts a band particle inside an obstacle")
        xy = self.xy()
        self._update_heights(xy, self._segment_lengths(xy))
        self._update_filters()
        self.twist_count = self.twist()
        if self.truncation is None and self._leak:
            raise ValueError("the starting state has a strand crossing another with no over/under")

    # --- state ------------------------------------------------------------------------------------
    def xy(self) -> np.ndarray:
        """Particle centres in the table plane (n, 2), read from pymunk in one batch call."""
        self._buffer.clear()
        pymunk.batch.get_space_bodies(self.space, pymunk.batch.BodyFields.POSITION, self._buffer)
        return np.frombuffer(self._buffer.float_buf(), dtype=np.float64).reshape(-1, 2)[: self.n].copy()

    def centres(self) -> np.ndarray:
        """Particle centres with their derived heights (n, 3)."""
        return np.column_stack([self.xy(), self.z])

    def velocities(self) -> np.ndarray:
        return np.array([b.velocity for b in self.bodies])

    def band_length(self) -> float:
        xy = self.xy()
        return float(np.linalg.norm(np.roll(xy, -1, 0) - xy, axis=1).sum())

    # --- crossings (rules 1-5) --------------------------------------------------------------------
    def _record_initial_crossings(self, centres: np.ndarray):
        """Pairs overlapping at the start take their over/under from the given heights."""
        xy = centres[:, :2]
        d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
        i, j = np.where(np.triu(d < 2 * self.r, k=1) & (cyclic_distance(*np.indices(d.shape), self.n) > 2))
        for a, b in zip(i, j):
            self.crossings[(a, b)] = a if centres[a, 2] >= centres[b, 2] else b

    def _in_jaws(self, i: int) -> bool:
        """Particle i is held, or within `jaw_margin` particles of a held one."""
        if not self.held.any():
            return False
        held = np.flatnonzero(self.held)
        return bool(cyclic_distance(held, i, self.n).min() <= self.cfg.jaw_margin)

    def _lifted_with_grasp(self, i: int) -> bool:
        """Particle i hangs in the tent of the grasp (raised above its resting height)."""
        return bool(self.held.any() and self.z[i] > self._floor[i] + 1e-4)

    def _inherited_order(self, i: int, j: int):
        """Rule 2/3: the over particle a new pair (i, j) inherits from neighbouring entries, None if
        there are none, or "conflict" if they disagree."""
        votes = set()
        for (a, b), over in self.crossings.items():
            under = b if over == a else a
            for p, q in ((i, j), (j, i)):
                if cyclic_distance(over, p, self.n) <= 2 and cyclic_distance(under, q, self.n) <= 2:
                    votes.add(p)
        if not votes:
            return None
        return votes.pop() if len(votes) == 1 else "conflict"

    def _band_contact(self, arbiter, space, data):
        """pymunk `begin`: decide once, at first contact, whether a band pair crosses or collides
        (a rejection lasts until `separate`, so no Python runs while a pair stays in contact)."""
        a, b = arbiter.shapes
        i, j = sorted((a.idx, b.idx))
        if (i, j) in self.crossings:
            arbiter.process_collision = False
            return
        jaws = (self._in_jaws(i) and self._lifted_with_grasp(j)) or \
               (self._in_jaws(j) and self._lifted_with_grasp(i))
        if jaws:  # rule 4
            return
        order = self._inherited_order(i, j)
        if order == "conflict":  # rule 3: equal-sign crossings meet and collide
            return
        if order is None and abs(self.z[i] - self.z[j]) >= self.cfg.crossing_gap * self.band.d_csd:
            order = i if self.z[i] > self.z[j] else j  # rule 1: arrived above with a height gap
        if order is not None:
            self.crossings[(i, j)] = order
            arbiter.process_collision = False

    def _band_separate(self, arbiter, space, data):
        a, b = arbiter.shapes
        self.crossings.pop(tuple(sorted((a.idx, b.idx))), None)  # rule 5

    # --- heights ----------------------------------------------------------------------------------
    def _segment_lengths(self, xy: np.ndarray) -> np.ndarray:
        """Length of each spring i -> i+1 (n,)."""
        d = xy[self._next] - xy
        return np.sqrt((d * d).sum(axis=1))

    def _arc_from(self, seg: np.ndarray, sources: np.ndarray) -> np.ndarray:
        """Arc-length distance along the ring from every particle to each source (n, n_sources),
        given the segment lengths seg (n,)."""
        s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
        d = np.abs(s[:, None] - s[None, sources])
        d = np.minimum(d, seg.sum() - d)
        d[sources, np.arange(len(sources))] = np.inf  # a particle does not tent itself
        return d

    def _obstacle_overlap(self, xy: np.ndarray) -> np.ndarray:
        """(n, n_obstacles): particle overlaps the obstacle's footprint in x-y."""
        if not self.obstacles:
            return np.zeros((len(xy), 0), dtype=bool)
        return np.stack([o.footprint_distance(xy) < self.r for o in self.obstacles], axis=1)

    def _update_heights(self, xy: np.ndarray, seg: np.ndarray):
        """Derive z for every particle: support, held, tent (DESIGN Sec. 1, 'Heights')."""
        overlap = self._obstacle_overlap(xy)
        floor = np.full(self.n, self.r)  # resting on the table
        if self.obstacles:
            high_over = overlap & self.high[:, self.obstacle_class]  # HIGH over an obstacle
            tops = np.where(high_over, np.array([o.z_top for o in self.obstacles]), 0.0)
            floor = np.maximum(floor, tops.max(axis=1) + self.r)
        self._floor = floor
        held, held_z = self.held, self.gripper.held_heights()
        pairs = np.array([(over, b if over == a else a) for (a, b), over in self.crossings.items()],
                         dtype=int).reshape(-1, 2)
        z = floor.copy()
        for _ in range(self.cfg.height_iters if len(pairs) else 1):  # stacks need a few passes
            support = floor.copy()
            if len(pairs):
                o, u = pairs[:, 0], pairs[:, 1]
                gap = np.sqrt(np.maximum((2 * self.r) ** 2 - ((xy[o] - xy[u]) ** 2).sum(1), 0))
                np.maximum.at(support, o, z[u] + gap)  # sphere resting on sphere
            support[held] = held_z
            raised = np.flatnonzero(support > floor + 1e-9)  # the tent hangs from raised ones
            if len(raised):
                tent = support[raised][None, :] - self.cfg.tent_slope * self._arc_from(seg, raised)
                support = np.maximum(support, tent.max(axis=1))
                support[held] = held_z
            if np.array_equal(support, z):
                break
            z = support
        self.z = z
        # HIGH/LOW with hysteresis, per obstacle height class.
        if len(self.class_top):
            bottom_above = (z - self.r)[:, None] > self.class_top[None, :]
            over_class = (overlap.astype(float) @ self._class_onehot) > 0  # (n, classes)
            self.high = bottom_above | (self.high & over_class)

    def _update_filters(self):
        """Shape filters from HIGH/LOW: a LOW particle collides with that height class."""
        low_bits = (~self.high).astype(np.int64) @ (2 << np.arange(self.high.shape[1], dtype=np.int64))
        for i in np.flatnonzero(low_bits != self._filter_key):
            self.shapes[i].filter = pymunk.ShapeFilter(
                categories=BAND | int(low_bits[i]), mask=BAND | SimGripper.GRIPPER_BIT | self._obstacle_bits)
        self._filter_key = low_bits

    # --- topology: the signed twist count (rule 6) --------------------------------------------------
    def crossing_list(self, xy=None, table=None):
        """The knot diagram's crossings: [(a, b, over_segment, sign)] for each intersection of
        centre-line segments a and b, over/under read from the crossing table. Sets `_leak` if an
        intersection has no entry. `xy` and `table` default to the current state."""
        xy = self.xy() if xy is None else xy
        table = self.crossings if table is None else table
        a, b, _, _ = segment_intersections(xy)
        out, self._leak = [], False
        t = np.roll(xy, -1, 0) - xy  # segment directions = tangents in index order (n, 2)
        for sa, sb in zip(a, b):
            over = self._segment_order(sa, sb, table)
            if over is None:
                self._leak = True
                continue
            under = sb if over == sa else sa
            out.append((sa, sb, over, int(np.sign(cross2(t[over], t[under])))))
        return out

    def _segment_order(self, sa: int, sb: int, table: dict):
        """Which segment is on top at their intersection, from the table entries of the particles
        at and beside the two segments; None if there is no entry (a strand passed through)."""
        n, votes = self.n, []
        for da in (0, 1, -1, 2):
            for db in (0, 1, -1, 2):
                i, j = (sa + da) % n, (sb + db) % n
                over = table.get((min(i, j), max(i, j)))
                if over is not None:
                    votes.append(sa if over == i else sb)
            if votes:
                break
        return max(set(votes), key=votes.count) if votes else None

    def twist(self) -> int:
        """Signed twist count T: the sum of crossing signs (in half twists)."""
        return int(sum(sign for *_, sign in self.crossing_list()))

    # --- stepping ---------------------------------------------------------------------------------
    def step(self, substeps: int | None = None) -> str | None:
        """Run one control step of the gripper's current command. Returns the truncation reason
        once the band has left the simulator's valid regime (NaN, over-stretch, topology leak)."""
        for _ in range(substeps or self.cfg.substeps):
            self.physics_step()
            if self.truncation:
                return self.truncation
        self._check_topology()
        return self.truncation

    def physics_step(self):
        """One physics step: gripper kinematics, pymunk, then the derived half dimension."""
        if self.truncation:
            return
        self.gripper.integrate(self.cfg.dt)
        self.space.step(self.cfg.dt)
        xy = self.xy()
        if not np.isfinite(xy).all():
            self.truncation = "nan: the physics produced a non-finite particle position"
            return
        seg = self._segment_lengths(xy)
        self._update_heights(xy, seg)
        self._update_filters()
        self.gripper.after_physics_step()
        if seg.max() > self.cfg.max_stretch * self.spring_rest:
            self.truncation = f"overstretch: a spring reached {seg.max() / self.spring_rest:.1f}x rest"

    def _check_topology(self):
        """Rule 6: T changes only by a jaw event; an unordered intersection is a leak."""
        t = self.twist()
        if self._leak:
            self.truncation = "topology: a strand passed through another (intersection, no entry)"
        elif t != self.twist_count + self.gripper.pending_twist_change:
            self.truncation = (f"topology: twist changed from {self.twist_count} to {t} "
                               "without a jaw event")
        self.twist_count = t
        self.gripper.pending_twist_change = 0

    # --- jaw events: yaw acts on the band as a discrete half twist (DESIGN Sec. 2) -------------------
    def _strand_offsets(self):
        """Held run h0..h1 (contiguous in index order) and the two strands leaving the jaws:
        A(k) = h1 + k and B(k) = h0 - k."""
        held, n = self.held, self.n
        starts = np.flatnonzero(held & ~np.roll(held, 1))
        h0 = int(starts[0])
        h1 = int((h0 + held.sum() - 1) % n)
        return h0, h1

    def _nearest_crossing(self, h0: int, h1: int):
        """X: the diagram crossing between the two strands leaving the jaws that is nearest to
        them (smallest enclosed lobe). Returns (ka, kb, sign, table entries at X) or None."""
        n, best = self.n, None
        for sa, sb, _, sign in self.crossing_list():
            for u, v in ((sa, sb), (sb, sa)):  # u on strand A's side, v on strand B's
                ka, kb = (u + 1 - h1) % n, (h0 - v) % n  # segment u = (u, u+1): its far particle
                nearer = best is None or ka + kb < best[0] + best[1]
                if ka >= 1 and kb >= 1 and ka + kb + self.held.sum() <= n and nearer:
                    best = (ka, kb, sign, u, v)
        if best is None:
            return None
        ka, kb, sign, u, v = best
        group = [key for key in self.crossings
                 if min(cyclic_distance(key[0], u, n) + cyclic_distance(key[1], v, n),
                        cyclic_distance(key[1], u, n) + cyclic_distance(key[0], v, n)) <= 5]
        return ka, kb, sign, group

    def jaw_event(self, direction: int) -> bool:
        """A half twist of sign `direction` applied at the jaws (T changes by exactly +direction).

        Cancel: if the nearest crossing X between the strands leaving the jaws has sign -direction,
        mirror the lobe (jaws to X) across the line from X through the lobe's centroid, move the
        particles next to X to their strand's new side, and drop X.
        Create: if there is no such crossing, turn the lobe (`lobe_particles` long, rooted at its
        narrowest neck) by 180 degrees about the line from its root through its centroid: in
        projection a mirror with over/under swapped inside the lobe; the strands re-join the band
        through a ramp where they cross once, on top the strand that gives the new crossing the
        sign `direction`.
        The event is deferred (returns False) if it would put a resting particle into an obstacle,
        if it would not change T by exactly `direction` (checked on the moved state before it is
        committed), or if X has the sign the turn would add (see the comment there).
        """
        n, xy = self.n, self.xy()
        h0, h1 = self._strand_offsets()
        A = lambda k: (h1 + k) % n
        B = lambda k: (h0 - k) % n
        x = self._nearest_crossing(h0, h1)
        cancel = x is not None and x[2] == -direction
        free = (n - int(self.held.sum())) // 2 - self.cfg.ramp_particles - 2
        if cancel:
            ka, kb, _, group = x
            lobe_a, lobe_b = range(1, ka + 1), range(1, kb + 1)
            axis_end = (xy[A(ka)] + xy[B(kb)]) / 2
        elif x is not None:
            # X has the sign this turn would add: the new crossing would sit beside an equal one
            # at the jaws, where the 2.5D table cannot keep two equal crossings of the same two
            # strands apart (prototype: they leak). The event waits; see README "Deviations".
            return False
        else:
            sep = lambda k: np.linalg.norm(xy[A(k)] - xy[B(k)])
            first = self.cfg.jaw_margin + 1  # root at the lobe's narrowest neck past the jaws
            k = min(range(first, max(first, min(self.cfg.lobe_particles, free)) + 1), key=sep)
            if k > free:
                return False
            lobe_a = lobe_b = range(1, k + 1)
            axis_end = (xy[A(k)] + xy[B(k)]) / 2
        lobe = np.array([A(k) for k in lobe_a] + [B(k) for k in lobe_b] + list(np.flatnonzero(self.held)))
        # The turn axis runs from X (or the root) through the lobe's centroid: for a lobe still
        # around its pole that is the pole's centre, so the mirrored lobe stays outside the pole.
        g = xy[lobe].mean(axis=0)
        u = axis_end - g
        if np.linalg.norm(u) < 1e-6:
            return False
        u = u / np.linalg.norm(u)
        new = xy.copy()
        rel = xy[lobe] - g
        new[lobe] = g + 2 * (rel @ u)[:, None] * u - rel  # mirror across the axis (n_lobe, 2)
        w = np.array([-u[1], u[0]])  # unit normal of the axis
        k = len(lobe_a)
        # Ramp long enough that its springs stay below 1.5x rest across the lobe's width.
        width = np.linalg.norm(xy[A(k)] - xy[B(k)])
        R = max(self.cfg.ramp_particles, math.ceil(width / (1.5 * self.spring_rest)) - 1)
        if not cancel and k + R + 1 > free + self.cfg.ramp_particles:
            return False
        ramp_a = [A(k + m) for m in range(R + 2)]
        ramp_b = [B(k + m) for m in range(R + 2)]
        if cancel:  # each strand's particles near X move at least r + 1 mm to their new side
            for strand, ks in ((A, lobe_a), (B, lobe_b)):
                side = np.sign(np.mean((new[[strand(k) for k in ks]] - g) @ w)) or 1.0
                for k in list(ks)[-3:]:
                    i = strand(k)
                    off = (new[i] - g) @ w
                    new[i] += (side * max(abs(off), self.r + 1e-3) - off) * w
        else:  # the ramp: straight from the turned lobe back to the band, the strands crossing
            for strand in (A, B):
                p0, p1 = new[strand(k)], new[strand(k + R + 1)]
                for m in range(1, R + 1):
                    new[strand(k + m)] = p0 + (p1 - p0) * m / (R + 1)
            lobe = np.concatenate([lobe, ramp_a, ramp_b])
        # Deferred if a moved particle resting at table height would land inside an obstacle
        # (deeper than half its radius: resting contact is allowed).
        for o, c in zip(self.obstacles, self.obstacle_class):
            inside = o.footprint_distance(new[lobe]) < 0.5 * self.r
            if (inside & ~self.high[lobe, c]).any():
                return False
        table = dict(self.crossings)
        if cancel:
            for key in group:
                table.pop(key, None)
        else:
            turned = {int(i) for i in lobe[: len(lobe_a) + len(lobe_b) + int(self.held.sum())]}
            for key in list(table):
                a, b = key
                if a in turned and b in turned:  # a 3-D half turn swaps over and under
                    table[key] = b if table[key] == a else a
                elif a in turned or b in turned or a in ramp_a + ramp_b or b in ramp_a + ramp_b:
                    del table[key]  # straddles the root
            ta = new[A(k + R + 1)] - new[A(k)]  # strand A runs with the particle index ...
            tb = new[B(k)] - new[B(k + R + 1)]  # ... strand B against it, so reverse
            a_on_top = np.sign(cross2(ta, tb)) == direction
            for i in ramp_a:
                for j in ramp_b:
                    if np.linalg.norm(new[i] - new[j]) < 2 * self.r + 1e-3:
                        table[(min(i, j), max(i, j))] = i if a_on_top else j
        # The contract (rule 6): an event changes T by exactly `direction`, or it waits.
        before = sum(c[3] for c in self.crossing_list())
        after = sum(c[3] for c in self.crossing_list(new, table))
        if self._leak or after != before + direction:
            self._leak = False
            return False
        for i in np.unique(lobe):
            self.bodies[i].position = tuple(new[i])
            self.bodies[i].velocity = (0.0, 0.0)
            # Drop the moved particle's contacts (their `separate` may pop entries), so that each
            # contact is decided afresh by `begin` against the new table.
            self.space.remove(self.shapes[i])
            self.space.add(self.shapes[i])
        self.crossings = table
        self.gripper.repin()
        self.events += 1
        return True


# ==================================================================================================
# 4. The Panda velocity interface (Sec. III-C "Action", Sec. IV-B; DESIGN Sec. 2)
# ==================================================================================================
# The paper's policy sends a_t = (v in R^3, w in R^3, gripper in {0, 1}) at 10 Hz to a 1 kHz
# Cartesian impedance controller. One interface, two backends:
#   SimGripper        a kinematic gripper in the band simulator: its 6-DoF pose integrates the
#                     twist each physics step, clamped to speed limits, the workspace box and the
#                     outside of obstacles; closing pins the particles inside the jaws (force-
#                     limited pivots), opening releases them. Held particles keep their x-y offsets
#                     and follow the translation; pitch and roll change only their heights; yaw
#                     acts through jaw events (each passage of k x 180 degrees of yaw since the
#                     grasp, while the held particles clear every obstacle: BandSim.jaw_event).
#   RealRobotAdapter  the same clamps over user-supplied callables (send a twist, read the state),
#                     a watchdog that commands zero velocity when no action arrives in time, and
#                     10 Hz rate control. No robot library is imported.
# Proprioception s^p = [x_ee (3), q_ee (4, x-y-z-w), xdot_ee (3), w_ee (3), s_gripper (1)].

PROPRIO_DIM = 14


def clamp_twist(v, w, cfg: Config):
    """Scale linear and angular velocity into the speed limits; reject NaN and wrong shapes."""
    v, w = np.asarray(v, dtype=float), np.asarray(w, dtype=float)
    if v.shape != (3,) or w.shape != (3,):
        raise ValueError(f"a twist is v (3,) and w (3,), got {v.shape} and {w.shape}")
    if not (np.isfinite(v).all() and np.isfinite(w).all()):
        raise ValueError(f"the twist contains NaN or inf: v={v}, w={w}")
    for vec, limit in ((v, cfg.v_max), (w, cfg.w_max)):
        norm = np.linalg.norm(vec)
        if norm > limit:
            vec *= limit / norm
    return v, w


class VelocityInterface:
    """What a policy talks to: a 10 Hz end-effector twist and a gripper command."""

    def command(self, v, w, close: bool) -> None:
        raise NotImplementedError

    def proprio(self) -> np.ndarray:
        raise NotImplementedError


class SimGripper(VelocityInterface):
    """The simulated backend: a kinematic parallel-jaw gripper in a BandSim."""

    GRIPPER_BIT = 1 << 15

    def __init__(self, sim: BandSim, position=(0.0, 0.0, 0.1)):
        self.sim, self.cfg = sim, sim.cfg
        self.position = np.array(position, dtype=float)
        self.rotation = Rotation.identity()
        self.v, self.w = np.zeros(3), np.zeros(3)
        self.closed = False
        self.body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.body.position = tuple(self.position[:2])
        self.shape = pymunk.Circle(self.body, self.cfg.gripper_radius)
        self.shape.filter = pymunk.ShapeFilter(categories=self.GRIPPER_BIT, mask=0)
        sim.space.add(self.body, self.shape)
        self.pins: list = []
        self.offsets = np.zeros((0, 3))  # held particles' offsets from the tip at the grasp
        self.grasp_rotation = Rotation.identity()
        self.yaw_since_grasp = 0.0
        self.pending_passages: list = []
        self.pending_twist_change = 0
        self._tilt = None

    # --- VelocityInterface --------------------------------------------------------------------------
    def command(self, v, w, close: bool) -> None:
        self.v, self.w = clamp_twist(v, w, self.cfg)
        if bool(close) != self.closed:
            self.grasp() if close else self.release()

    def proprio(self) -> np.ndarray:
        return np.concatenate([self.position, self.rotation.as_quat(), self.v, self.w,
                               [float(self.closed)]]).astype(np.float32)

    # --- kinematics ---------------------------------------------------------------------------------
    def integrate(self, dt: float):
        """Advance the pose by the clamped twist for one physics step."""
        lo, hi = np.array(self.cfg.workspace_lo), np.array(self.cfg.workspace_hi)
        target = np.clip(self.position + self.v * dt, lo, hi)
        clearance = self.cfg.gripper_radius + (self.sim.r if self.closed else 0.0)
        for o in self.sim.obstacles:  # the jaws never enter an obstacle below its top
            if target[2] - (self.sim.r if self.closed else 0.0) < o.z_top:
                target[:2] = o.push_out(target[:2], clearance)
        self.body.velocity = tuple((target[:2] - self.position[:2]) / dt)
        self.position = target
        if self.w.any():
            self.rotation = Rotation.from_rotvec(self.w * dt) * self.rotation
            self._tilt = None  # pitch/roll since the grasp changed: recompute on demand
        if self.closed:
            before = self.yaw_since_grasp
            self.yaw_since_grasp += self.w[2] * dt
            tol = math.radians(2.0)  # a commanded 180-degree turn counts even if it falls short
            k0 = math.floor((before + tol) / math.pi)
            k1 = math.floor((self.yaw_since_grasp + tol) / math.pi)
            for passage in [1] * max(k1 - k0, 0) + [-1] * max(k0 - k1, 0):
                if self.pending_passages and self.pending_passages[-1] == -passage:
                    self.pending_passages.pop()  # turned back before the event could run
                else:
                    self.pending_passages.append(passage)
        # Open jaws straddle the band; lowered to the table (below half a particle radius) the
        # open tips push it like a finger. Closed, they only move what they hold.
        low = self.position[2] < 0.5 * self.sim.r
        mask = BAND if (low and not self.closed) else 0
        if self.shape.filter.mask != mask:
            self.shape.filter = pymunk.ShapeFilter(categories=self.GRIPPER_BIT, mask=mask)

    def after_physics_step(self):
        """Run one pending jaw event, if the held particles clear every obstacle."""
        if not (self.pending_passages and self.closed and self.sim.held.any()):
            self.pending_passages = [] if not self.closed else self.pending_passages
            return
        tops = [o.z_top for o in self.sim.obstacles] or [0.0]
        clear = (self.sim.z[self.sim.held] - self.sim.r).min() > max(tops)
        if clear and self.sim.jaw_event(self.pending_passages[0]):
            self.pending_twist_change += self.pending_passages.pop(0)

    def held_heights(self) -> np.ndarray:
        """Heights of the held particles: the tip height plus their offsets turned by the pitch
        and roll since the grasp (yaw does not move them: it acts through jaw events)."""
        if not len(self.offsets):
            return np.zeros(0)
        if self._tilt is None:  # z row of the rotation since the grasp, applied to the offsets
            self._tilt = (self.rotation * self.grasp_rotation.inv()).as_matrix()[2]
        return self.position[2] + self.offsets @ self._tilt

    # --- grasping -----------------------------------------------------------------------------------
    def grasp(self):
        """Close the jaws: pin the contiguous run of particles inside the capture region."""
        self.closed = True
        sim = self.sim
        xy = sim.xy()
        d = np.linalg.norm(xy - self.position[:2], axis=1)
        inside = (d <= self.cfg.grasp_radius) & (np.abs(sim.z - self.position[2]) <= sim.r + self.cfg.grasp_height)
        if not inside.any():
            return
        # Keep the contiguous run around the nearest particle (one strand between the jaws).
        centre = int(np.argmin(np.where(inside, d, np.inf)))
        held = np.zeros(sim.n, dtype=bool)
        for step in (1, -1):
            i = centre
            while inside[i] and not held[i]:
                held[i] = True
                i = (i + step) % sim.n
        sim.held = held
        self.grasp_rotation = self.rotation
        self._tilt = None
        self.yaw_since_grasp = 0.0
        self.pending_passages = []
        idx = np.flatnonzero(held)
        self.offsets = np.column_stack([xy[idx] - self.position[:2], sim.z[idx] - self.position[2]])
        self.offsets[:, 2] = np.maximum(self.offsets[:, 2], -sim.r)  # held no lower than the tip
        self.repin()

    def repin(self):
        """(Re)create the force-limited pins from the gripper to the held particles."""
        sim = self.sim
        for pin in self.pins:
            sim.space.remove(pin)
        self.pins = []
        idx = np.flatnonzero(sim.held)
        xy = sim.xy()
        self.offsets[:, :2] = xy[idx] - self.position[:2]
        for i, off in zip(idx, self.offsets):
            pin = pymunk.PivotJoint(self.body, sim.bodies[i], tuple(off[:2]), (0.0, 0.0))
            pin.max_force = self.cfg.grasp_max_force
            pin.collide_bodies = False
            sim.space.add(pin)
            self.pins.append(pin)

    def release(self):
        """Open the jaws: unpin everything."""
        self.closed = False
        for pin in self.pins:
            self.sim.space.remove(pin)
        self.pins = []
        self.sim.held = np.zeros(self.sim.n, dtype=bool)
        self.offsets = np.zeros((0, 3))
        self.pending_passages = []


class RealRobotAdapter(VelocityInterface):
    """The real-robot backend over user-supplied callables.

    send_twist(v (3,), w (3,), close: bool) forwards a command to the robot's Cartesian controller;
    read_state() -> (x_ee (3), q_ee (4), xdot_ee (3), w_ee (3), s_gripper). Commands are clamped
    like the simulator's; `tick()` keeps the 10 Hz loop (sleeping the rest of the period) and fires
    the watchdog, which commands zero velocity if no action arrived within `watchdog_s`.
    """

    def __init__(self, send_twist: Callable, read_state: Callable, cfg: Config = None,
                 clock: Callable = time.monotonic, sleep: Callable = time.sleep):
        self.cfg = cfg or Config()
        self.send_twist, self.read_state, self.clock, self.sleep = send_twist, read_state, clock, sleep
        self.last_command = self.clock()
        self.next_tick = self.last_command + 1.0 / self.cfg.control_hz
        self.closed = False
        self.watchdog_fired = 0

    def command(self, v, w, close: bool) -> None:
        v, w = clamp_twist(v, w, self.cfg)
        x = self.read_state()[0]
        lo, hi = np.array(self.cfg.workspace_lo), np.array(self.cfg.workspace_hi)
        outward = ((x <= lo) & (v < 0)) | ((x >= hi) & (v > 0))  # no motion out of the workspace
        v[outward] = 0.0
        self.closed = bool(close)
        self.send_twist(v, w, self.closed)
        self.last_command = self.clock()

    def proprio(self) -> np.ndarray:
        x, q, xd, wd, grip = self.read_state()
        return np.concatenate([x, q, xd, wd, [float(grip)]]).astype(np.float32)

    def tick(self) -> None:
        """Wait for the next 10 Hz period; zero the velocity if the policy went quiet."""
        if self.clock() - self.last_command > self.cfg.watchdog_s:
            self.send_twist(np.zeros(3), np.zeros(3), self.closed)
            self.watchdog_fired += 1
        delay = self.next_tick - self.clock()
        if delay > 0:
            self.sleep(delay)
        self.next_tick = max(self.next_tick + 1.0 / self.cfg.control_hz, self.clock())


# ==================================================================================================
# 5. Depth camera: depth-like partial observations (Sec. IV-A, IV-B)
# ==================================================================================================
# A pinhole depth camera above and in front of the table looks down at the workspace (like the
# paper's table-mounted RGB-D camera): by default from (0, -0.45, 0.55) m at the origin, 32 deg
# vertical field of view, so the image covers the table from y = -0.21 m (x +-0.16 m) to
# y = +0.34 m (x +-0.26 m). It RAY-CASTS instead of splatting points: each pixel-centre ray is
# intersected analytically with the band's capsules (one per centre-line segment, tested only
# for the pixels in the capsule's exact screen box) and with the obstacles; the nearest hit wins
# (a z-buffer). This is exact and hole-free at any resolution, and cheaper than splatting enough
# surface samples to leave no holes. Back faces, self-occlusion, strand over strand and occlusion
# by poles, groove walls and the cylinder all follow from "nearest hit".
# - Obstacles are solids: upright cylinders and axis-aligned boxes between z_bottom and z_top
#   (slab test, entry distance). The table is not an occluder: no band surface lies below it
#   except inside an open groove channel, and it is never part of the segmented band cloud.
# - Visible band pixels are back-projected as camera + t * ray (t the exact hit range), so every
#   point of p lies on the tube surface (tube_sdf = 0 to rounding). Segmentation is given, as
#   SAM2 gives it in the paper: only band pixels become points (raster order).
# - p = FPS to N_p points (Sec. IV-B), after optional voxel thinning (cfg.cam_voxel; skipped when
#   it would leave fewer than N_p candidates). Measured, thinning gains little below N_p = 1024.
# - Fewer visible pixels than N_p: FPS orders all of them and repeats that order cyclically.
#   No band pixel at all (band entirely hidden): p is all zeros, and the visible count (0) is
#   returned on request, for the env's `info`. Nothing is borrowed from the privileged complete
#   cloud: the camera returns only what a camera could see.
# - Range noise (cfg.cam_depth_noise, default 0) moves points along their rays; it needs an rng.
# Cost (time_observation, median ms on a shared 2-core CPU; render + FPS): 160 x 160 and
# N_p = 128 (the CPU default): 0.4 + 0.5 for a 55-particle d_CSD 1 cm band (570 visible pixels),
# 1.0 + 0.8 for d_CSD 3 cm (1,550 pixels); the smallest band (d_ID 6, d_CSD 1 cm) shows only
# ~210 pixels, so N_p = 256 needs 192 x 192 (~310 pixels; 1.5-3 ms in all). Paper scale
# (N_p = 1024) needs ~384 x 384 (1,200-9,000 pixels): 1-4 ms render + 5-20 ms FPS.


class DepthCamera:
    """Pinhole depth camera; image u to the right, v down, pixel centres at (u + 0.5, v + 0.5)."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.width, self.height = int(cfg.cam_width), int(cfg.cam_height)
        if self.width < 1 or self.height < 1:
            raise ValueError(f"camera image size must be positive, got {self.width}x{self.height}")
        self.origin = np.asarray(cfg.cam_position, dtype=np.float64)  # (3,)
        fwd = np.asarray(cfg.cam_target, dtype=np.float64) - self.origin
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        if np.linalg.norm(fwd) == 0.0 or np.linalg.norm(right) < 1e-9 * np.linalg.norm(fwd):
            raise ValueError("camera must look at a target off its position and not straight down")
        self.forward = fwd / np.linalg.norm(fwd)
        self.right = right / np.linalg.norm(right)
        self.down = np.cross(self.forward, self.right)
        self.focal = 0.5 * self.height / np.tan(np.radians(cfg.cam_fov_y_deg) / 2.0)  # pixels
        self.cx, self.cy = 0.5 * self.width, 0.5 * self.height
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        d = (
            self.forward
            + ((u.ravel() + 0.5 - self.cx) / self.focal)[:, None] * self.right
            + ((v.ravel() + 0.5 - self.cy) / self.focal)[:, None] * self.down
        )  # (H*W, 3) ray directions, raster order
        self.rays = d / np.linalg.norm(d, axis=1, keepdims=True)
        self.cos_axis = self.rays @ self.forward  # (H*W,) range -> z-depth factor

    # ------------------------------------------------------------------------------- geometry
    def project(self, points):
        """Continuous pixel coordinates (u, v) and z-depth of points (N, 3)."""
        q = points - self.origin
        z = q @ self.forward
        return (
            self.cx + self.focal * (q @ self.right) / z,
            self.cy + self.focal * (q @ self.down) / z,
            z,
        )

    def _band_hits(self, c, r):
        """Nearest ray hit of the tube per covered pixel: pixel ids (K,) ascending, ranges (K,)."""
        a, ab, l2 = _segments(c)
        s = len(c)
        # Screen box of each capsule = union of the exact screen boxes of its two end spheres
        # (a capsule is their convex hull, and projection keeps convex hulls).
        q = a - self.origin
        cam_xyz = np.stack([q @ self.right, q @ self.down, q @ self.forward])  # (3, S) camera frame
        ang = np.arctan2(cam_xyz[:2], cam_xyz[2])  # (2, S) direction of each node
        with np.errstate(invalid="ignore"):
            half = np.arcsin(r / np.hypot(cam_xyz[:2], cam_xyz[2]))  # (2, S) angular radius
        centre = np.array([[self.cx], [self.cy]])  # (2, 1)
        lo_node = centre + self.focal * np.tan(np.maximum(ang - half, -1.5))  # (2, S)
        hi_node = centre + self.focal * np.tan(np.minimum(ang + half, 1.5))
        size = np.array([[self.width], [self.height]])  # (2, 1)
        first = np.ceil(np.minimum(lo_node, np.roll(lo_node, -1, axis=1)) - 0.5).clip(0, size)
        last = np.floor(np.maximum(hi_node, np.roll(hi_node, -1, axis=1)) - 0.5).clip(-1, size - 1)
        near = (cam_xyz[2] <= r * 1.000001) | np.isnan(half).any(axis=0)  # sphere not in front
        near |= np.roll(near, -1)  # its capsules get the whole image
        first[:, near] = 0
        last[:, near] = size - 1
        first = first.astype(np.intp)
        extent = np.maximum(last.astype(np.intp) - first + 1, 0)  # (2, S) box width, height
        count = extent[0] * extent[1]
        seg = np.repeat(np.arange(s), count)  # (P,) segment of each (pixel, segment) pair
        local = np.arange(len(seg)) - np.repeat(np.cumsum(count) - count, count)
        bw = extent[0][seg]
        pix = (first[1][seg] + local // bw) * self.width + first[0][seg] + local % bw  # (P,)
        # Ray-capsule entry (body: the infinite cylinder clipped to the segment; cap: the sphere
        # at each segment start, which is also the end cap of the previous segment).
        oa = self.origin - a  # (S, 3)
        baoa = np.einsum("ij,ij->i", ab, oa)[seg]
        oaoa = np.einsum("ij,ij->i", oa, oa)[seg]
        baba = l2[seg]
        d = self.rays[pix]  # (P, 3)
        bard = np.einsum("ij,ij->i", d, ab[seg])
        rdoa = np.einsum("ij,ij->i", d, oa[seg])
        qa = baba - bard * bard
        qb = baba * rdoa - baoa * bard
        h = qb * qb - qa * (baba * (oaoa - r * r) - baoa * baoa)
        hs = rdoa * rdoa - oaoa + r * r
        with np.errstate(divide="ignore", invalid="ignore"):
            t_body = (-qb - np.sqrt(h)) / qa
            y = baoa + t_body * bard  # axial coordinate of the hit, times |ab|
            body = (h >= 0) & (qa > 1e-12 * baba) & (y > 0) & (y < baba)
            t = np.fmin(np.where(body, t_body, np.inf), -rdoa - np.sqrt(hs))  # fmin: nan = no cap
        hit = (t > 0) & (t < np.inf)
        zbuf = np.full(self.width * self.height, np.inf)
        np.minimum.at(zbuf, pix[hit], t[hit])  # z-buffer: nearest hit per pixel
        pix = np.flatnonzero(zbuf < np.inf)
        return pix, zbuf[pix]

    def _obstacle_ranges(self, pix, obstacles):
        """Nearest obstacle entry range (K,) along the rays of pixels pix (inf: no obstacle)."""
        best = np.full(len(pix), np.inf)
        if not obstacles or len(pix) == 0:
            return best
        d = self.rays[pix]  # (K, 3)
        o = self.origin
        with np.errstate(divide="ignore", invalid="ignore"):
            for ob in obstacles:
                t_bottom, t_top = (ob.z_bottom - o[2]) / d[:, 2], (ob.z_top - o[2]) / d[:, 2]
                t_in, t_out = np.minimum(t_bottom, t_top), np.maximum(t_bottom, t_top)  # z slab
                cx, cy = ob.center
                if ob.kind == "cylinder":
                    ox, oy = o[0] - cx, o[1] - cy
                    qa = d[:, 0] ** 2 + d[:, 1] ** 2
                    qb = ox * d[:, 0] + oy * d[:, 1]
                    qc = ox * ox + oy * oy - ob.radius**2
                    h = qb * qb - qa * qc
                    sq = np.sqrt(np.maximum(h, 0.0))
                    vertical = qa < 1e-24  # ray parallel to the axis: inside footprint or not
                    t1 = np.where(vertical, np.where(qc <= 0, -np.inf, np.inf), (-qb - sq) / qa)
                    t2 = np.where(vertical, np.where(qc <= 0, np.inf, -np.inf), (-qb + sq) / qa)
                    miss = ~vertical & (h < 0)
                    t_in = np.maximum(t_in, np.where(miss, np.inf, t1))
                    t_out = np.minimum(t_out, np.where(miss, -np.inf, t2))
                else:
                    for j, (cj, hj) in enumerate(((cx, ob.half_size[0]), (cy, ob.half_size[1]))):
                        t1 = (cj - hj - o[j]) / d[:, j]
                        t2 = (cj + hj - o[j]) / d[:, j]
                        t_in = np.maximum(t_in, np.minimum(t1, t2))
                        t_out = np.minimum(t_out, np.maximum(t1, t2))
                hit = (t_in <= t_out) & (t_out > 0)
                best = np.where(hit, np.minimum(best, np.maximum(t_in, 0.0)), best)
        return best

    # ----------------------------------------------------------------------------- public API
    def visible_points(self, centres, r, obstacles=()):
        """All visible band pixels back-projected to 3D, (M, 3) in raster order, and their pixel
        ids (M,)."""
        c = _as_loop("centres", centres)
        r = _as_radius(r)
        pix, t = self._band_hits(c, r)
        seen = t < self._obstacle_ranges(pix, list(obstacles))
        pix, t = pix[seen], t[seen]
        return self.origin + t[:, None] * self.rays[pix], pix

    def observe(
        self, centres, r, obstacles=(), n_points=None, rng=None, return_visible_count=False
    ):
        """Partial cloud p (n_points, 3): visible band surface, FPS-downsampled (Sec. IV-B).
        With return_visible_count, also the number of visible band pixels (0: p is all zeros)."""
        n_points = self.cfg.n_points if n_points is None else int(n_points)
        if n_points < 1:
            raise ValueError(f"n_points must be >= 1, got {n_points}")
        pts, pix = self.visible_points(centres, r, obstacles)
        m = len(pts)
        if self.cfg.cam_depth_noise > 0.0:
            if rng is None:
                raise ValueError("cam_depth_noise > 0 needs an rng (np.random.Generator)")
            pts = pts + self.cfg.cam_depth_noise * rng.standard_normal(m)[:, None] * self.rays[pix]
        out = self.downsample(pts, n_points) if m else np.zeros((n_points, 3))
        return (out, m) if return_visible_count else out

    def downsample(self, pts, n_points):
        """FPS of visible points (M >= 1, 3) to (n_points, 3), after voxel thinning when
        cfg.cam_voxel > 0 and thinning leaves at least n_points candidates (Sec. IV-B)."""
        if self.cfg.cam_voxel > 0.0 and len(pts) > n_points:
            keep = voxel_thin(pts, self.cfg.cam_voxel)
            if len(keep) >= n_points:
                pts = pts[keep]
        return pts[farthest_point_sampling(pts, n_points)]

    def depth_image(self, centres, r, obstacles=()):
        """Depth image (H, W): z-depth along the optical axis of the nearest surface (band or
        obstacle), inf for background (the table is not rendered)."""
        c = _as_loop("centres", centres)
        r = _as_radius(r)
        ranges = self._obstacle_ranges(np.arange(self.width * self.height), list(obstacles))
        pix, t = self._band_hits(c, r)
        ranges[pix] = np.minimum(ranges[pix], t)
        return (ranges * self.cos_axis).reshape(self.height, self.width)  # range -> z-depth


# ==================================================================================================
# 6. Tasks: sealing, installation, disentanglement as gymnasium environments (Sec. IV-A)
# ==================================================================================================
# Small-scale versions of the paper's three simulated tasks. Each episode draws a band: one of the
# nine training types with probability 0.7, otherwise a random band with d_ID in [6, 14] cm and
# d_CSD in [1, 3] cm (the paper's 100 test environments include 30 random bands), and a random
# placement. The policy sees s = (s^p, p): the 14-D proprioception and the partial cloud of N_p
# points. Actions are the paper's subspace of a_t = (v, w, gripper), scaled to [-1, 1]:
#   sealing          (v_x, v_y, v_z, grip)            in R^4
#   installation     (v_x, v_z, w_y, grip)            in R^4 (the jaws close along y)
#   disentanglement  (v_x, v_y, v_z, w_z, grip)       in R^5
# grip > 0 closes the jaws. The reward is Eq. (5), R = 100 1[CD(p_t, p_des) <= delta] - alpha CD,
# with p_des the camera's cloud of the goal configuration (built geometrically at reset). Success
# is the paper's check, CD(p_t, p_des) <= delta, with the jaws open; it ends the episode, 200 steps
# truncate it, and so does the simulator leaving its valid regime (`info["truncation"]`). `info`
# also carries the privileged task state (seated fraction, encircling, signed twist count), which
# the evaluation reports beside success so the CD check can be audited.
#   sealing: a square block in a closed square groove whose centre line is longer than the band
#     (the band must stretch by `seal_stretch`). The band starts lying on the block's top at a
#     random offset and angle; a particle pulled off the edge over the channel drops in, and the
#     walls hold it there (LOW) until it is lifted.
#   installation: an O-ring beside a cylinder wider than the ring (by `install_stretch`) on the
#     x axis; it must be drawn over the cylinder and seat around its base.
#   disentanglement: a band looped around two poles with |T| in {1, 2} half twists either way;
#     the goal is T = 0 around both poles.

import gymnasium
from gymnasium import spaces

TASKS = ("sealing", "installation", "disentanglement")


def sample_band(rng: np.random.Generator, cfg: Config) -> BandType:
    """A training type with probability 1 - `random_band_prob`, else a random size (Sec. IV-A)."""
    if rng.random() < cfg.random_band_prob:
        return BandType(float(rng.uniform(0.06, 0.14)), float(rng.uniform(0.01, 0.03)))
    return BAND_TYPES[int(rng.integers(len(BAND_TYPES)))]


def rotate_xy(xy: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return xy @ np.array([[c, s], [-s, c]])


class BandTaskEnv(gymnasium.Env):
    """Shared machinery of the three tasks; subclasses define the scene, the goal and the state."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}
    task = ""
    action_names: tuple = ()

    def __init__(self, cfg: Config | None = None, render_mode: str | None = None):
        self.cfg = cfg = cfg or Config()
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.camera = DepthCamera(cfg)
        bound = np.float32(1.0)  # metres: every cloud point lies well inside +-1 m
        self.observation_space = spaces.Dict({
            "proprio": spaces.Box(-2.0, 2.0, (PROPRIO_DIM,), np.float32),  # m, unit quat, m/s, rad/s
            "points": spaces.Box(-bound, bound, (cfg.n_points, 3), np.float32)})
        self.action_space = spaces.Box(-1.0, 1.0, (len(self.action_names),), np.float32)
        self.sim: BandSim | None = None
        self.delta = getattr(cfg, f"delta_{self.task}")  # Eq. (5)'s success threshold

    # --- to be defined by each task ----------------------------------------------------------------
    def _scene(self, rng: np.random.Generator):
        """-> (band, obstacles, centres (n, 3), goal centres (n, 3), gripper start (3,))"""
        raise NotImplementedError

    def task_state(self) -> dict:
        raise NotImplementedError

    def _to_command(self, a: np.ndarray):
        """Action in [-1, 1]^A -> (v (3,), w (3,)) in physical units."""
        raise NotImplementedError

    # --- gymnasium API -----------------------------------------------------------------------------
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.options = dict(options or {})
        band, obstacles, centres, goal, start = self._scene(self.np_random)
        self.sim = BandSim(band, obstacles, self.cfg, centres=centres)
        self.sim.gripper.position[:] = start
        self.sim.gripper.body.position = tuple(start[:2])
        self.goal_centres = goal
        self.p_des = self._cloud(goal)
        self.t = 0
        obs = self._observation()
        return obs, self._info(obs)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"{self.task} actions are {self.action_names} of shape "
                             f"{self.action_space.shape}, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"the action contains NaN or inf: {a}")
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(a, -1.0, 1.0)
        v, w = self._to_command(a)
        self.sim.gripper.command(v, w, bool(a[-1] > 0))
        reason = self.sim.step()
        self.t += 1
        obs = self._observation()
        info = self._info(obs)
        reward = reward_eq5(info["cd"], self.delta, self.cfg.reward_alpha)
        terminated = bool(info["success"])
        truncated = self.t >= self.cfg.max_episode_steps or reason is not None
        return obs, reward, terminated, truncated, info

    def _cloud(self, centres: np.ndarray) -> np.ndarray:
        return self.camera.observe(centres, self.sim.r, self.sim.obstacles,
                                   self.cfg.n_points).astype(np.float32)

    def _observation(self) -> dict:
        return {"proprio": self.sim.gripper.proprio(), "points": self._cloud(self.sim.centres())}

    def _info(self, obs) -> dict:
        cd = float(chamfer_distance(obs["points"], self.p_des))
        state = self.task_state()
        return {"success": cd <= self.delta and not self.sim.gripper.closed, "cd": cd,
                "truncation": self.sim.truncation, "band": str(self.sim.band), **state}

    # --- pictures ----------------------------------------------------------------------------------
    def render(self):
        if self.render_mode != "rgb_array" or self.sim is None:
            return None
        return render_top_down(self.sim, self.goal_centres, self.cfg)


def reward_eq5(cd: float, delta: float, alpha: float) -> float:
    """Eq. (5): R = +100 1[CD(p_t, p_des) <= delta] - alpha CD(p_t, p_des)."""
    return 100.0 * float(cd <= delta) - alpha * cd


def render_top_down(sim: BandSim, goal: np.ndarray, cfg: Config, size: int = 240) -> np.ndarray:
    """A top-down RGB picture (size, size, 3) of the workspace drawn with numpy: obstacles grey
    (darker = taller), the goal's centre line green, band particles blue (table) to red (lifted),
    the gripper black (a ring when open, a disc when closed)."""
    half = 0.2  # metres shown either side of the origin
    img = np.full((size, size, 3), 245, dtype=np.uint8)
    ys, xs = np.mgrid[0:size, 0:size]
    px = (xs + 0.5) / size * 2 * half - half  # (size, size) x of each pixel
    py = half - (ys + 0.5) / size * 2 * half  # y up in the picture

    def disc(cx, cy, radius, colour, ring=False):
        d = np.hypot(px - cx, py - cy)
        mask = (d <= radius) & ((d >= radius - 0.0015) if ring else True)
        img[mask] = colour

    grid = np.stack([px.ravel(), py.ravel()], 1)
    for o in sorted(sim.obstacles, key=lambda o: o.z_top):
        shade = int(200 - 1500 * min(o.z_top, 0.09))
        img[(o.footprint_distance(grid) <= 0).reshape(size, size)] = (shade, shade, shade)
    for x, y in goal[:, :2]:
        disc(x, y, 0.0015, (40, 170, 60))
    lift = np.clip((sim.z - sim.r) / 0.06, 0, 1)
    for (x, y), h in zip(sim.xy(), lift):
        disc(x, y, sim.r, (int(40 + 200 * h), 60, int(220 - 180 * h)))
    g = sim.gripper.position
    disc(g[0], g[1], 0.006, (0, 0, 0), ring=not sim.gripper.closed)
    return img


# --- the three tasks -----------------------------------------------------------------------------


class SealingEnv(BandTaskEnv):
    task, action_names = "sealing", ("v_x", "v_y", "v_z", "grip")

    def _to_command(self, a):
        return a[:3] * self.cfg.v_max, np.zeros(3)

    def groove(self, band: BandType):
        """Inner block half size, channel width: the band pressed against the block has a centre
        line `seal_stretch` times its rest length."""
        h_in = self.cfg.seal_stretch * band.rest_length / 8 - band.r
        width = band.d_csd + 2 * self.cfg.gripper_radius + 0.004
        return h_in, width

    def _scene(self, rng):
        band = sample_band(rng, self.cfg)
        h_in, width = self.groove(band)
        wall, top = 0.01, self.cfg.groove_height
        out = h_in + width + wall / 2  # centre of the outer walls
        block = Obstacle("box", (0.0, 0.0), half_size=(h_in, h_in), z_top=top)
        rim = 2 * top  # the outer walls stand higher than the block: a band lifted off the block
        walls = [Obstacle("box", (0.0, s * out), half_size=(out + wall / 2, wall / 2), z_top=rim)
                 for s in (-1, 1)]  # ... cannot be draped over them by accident
        walls += [Obstacle("box", (s * out, 0.0), half_size=(wall / 2, out - wall / 2), z_top=rim)
                  for s in (-1, 1)]
        n = particle_count(band, self.cfg)
        xy = rotate_xy(circle_centres(band, n), rng.uniform(0, 2 * np.pi))
        xy = xy + rng.uniform(-0.2, 0.2, 2) * band.d_csd  # a random offset on the block's top
        over_block = block.footprint_distance(xy) < band.r
        centres = np.column_stack([xy, np.where(over_block, top + band.r, band.r)])
        # goal: pressed against the block all round, at the channel floor
        u = np.linspace(0, 1, n, endpoint=False)
        side = h_in + band.r
        goal_xy = square_loop(u, side)
        goal = np.column_stack([goal_xy, np.full(n, band.r)])
        return band, [block, *walls], centres, goal, np.array([0.0, -0.12, 0.08])

    def task_state(self):
        block = self.sim.obstacles[0]
        d = block.footprint_distance(self.sim.xy())
        seated = (d >= self.sim.r * 0.5) & ~self.sim.high[:, self.sim.obstacle_class[0]]
        return {"seated": float(seated.mean())}


def square_loop(u: np.ndarray, half: float) -> np.ndarray:
    """Points at arc fractions u in [0, 1) along the square of half side `half` (m, 2)."""
    s = (u % 1.0) * 8 * half  # arc length from (half, -half), counter-clockwise
    side, t = np.floor_divide(s, 2 * half), np.mod(s, 2 * half) - half
    corners = {0: lambda t: (half, t), 1: lambda t: (-t, half), 2: lambda t: (-half, -t),
               3: lambda t: (t, -half)}
    return np.array([corners[int(k) % 4](tt) for k, tt in zip(side, t)])


class InstallationEnv(BandTaskEnv):
    task, action_names = "installation", ("v_x", "v_z", "w_y", "grip")

    def _to_command(self, a):
        v = np.array([a[0], 0.0, a[1]]) * self.cfg.v_max
        return v, np.array([0.0, a[2], 0.0]) * self.cfg.w_max

    def _scene(self, rng):
        band = sample_band(rng, self.cfg)
        ring_radius = band.rest_length / (2 * np.pi)
        radius = self.cfg.install_stretch * ring_radius - band.r  # ring around it: stretched
        cylinder = Obstacle("cylinder", (0.0, 0.0), radius=radius, z_top=self.cfg.cylinder_height)
        n = particle_count(band, self.cfg, radius)
        gap = rng.uniform(0.002, 0.01)  # the ring lies beside the cylinder on the +x axis
        centre = (radius + ring_radius + band.r + gap, float(rng.uniform(-0.005, 0.005)))
        xy = rotate_xy(circle_centres(band, n), rng.uniform(0, 2 * np.pi)) + centre
        centres = np.column_stack([xy, np.full(n, band.r)])
        u = 2 * np.pi * np.arange(n) / n
        goal = np.column_stack([(radius + band.r) * np.cos(u), (radius + band.r) * np.sin(u),
                                np.full(n, band.r)])
        return band, [cylinder], centres, goal, np.array([centre[0], 0.0, 0.08])

    def task_state(self):
        cyl = self.sim.obstacles[0]
        xy = self.sim.xy()
        low = ~self.sim.high[:, 0]
        seated = low & (cyl.footprint_distance(xy) < self.sim.r + 0.006)
        return {"seated": float(seated.mean()),
                "encircles": abs(winding_number(xy, cyl.center)) == 1 and bool(low.all())}


class DisentanglementEnv(BandTaskEnv):
    task, action_names = "disentanglement", ("v_x", "v_y", "v_z", "w_z", "grip")

    def _to_command(self, a):
        return a[:3] * self.cfg.v_max, np.array([0.0, 0.0, a[3]]) * self.cfg.w_max

    def _scene(self, rng):
        band = sample_band(rng, self.cfg)
        k = int(rng.choice([-2, -1, 1, 2]))
        k = int(self.options.get("half_twists", k))  # reset(options={"half_twists": k}) fixes it
        if k not in (-2, -1, 0, 1, 2):
            raise ValueError(f"half_twists must be in -2..2, got {k}")
        lobe = self.cfg.pole_radius + band.r + 0.003
        # the strands between the poles as long as the band at `loop_stretch`
        half_gap = max((self.cfg.loop_stretch * band.rest_length - 2 * np.pi * lobe) / 4,
                       lobe + band.d_csd)
        poles = [Obstacle("cylinder", (s * half_gap, 0.0), radius=self.cfg.pole_radius,
                          z_top=self.cfg.pole_height) for s in (-1, 1)]
        n = particle_count(band, self.cfg, self.cfg.pole_radius)
        centres = looped_centres(n, half_gap, lobe, k)
        goal = looped_centres(n, half_gap, lobe, 0)
        goal[:, 2] = band.r
        return band, poles, centres, goal, np.array([0.0, -0.1, 0.08])

    def task_state(self):
        xy = self.sim.xy()
        around = all(abs(winding_number(xy, p.center)) == 1 for p in self.sim.obstacles)
        return {"twist": int(self.sim.twist_count), "around_poles": bool(around)}


TASK_ENVS = {"sealing": SealingEnv, "installation": InstallationEnv,
             "disentanglement": DisentanglementEnv}
for _name, _cls in TASK_ENVS.items():
    _id = f"inr_dom/{_name.capitalize()}-v0"
    if _id not in gymnasium.registry:
        gymnasium.register(id=_id, entry_point=_cls)


def make_env(task: str, cfg: Config | None = None, render_mode=None) -> BandTaskEnv:
    if task not in TASK_ENVS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
    return TASK_ENVS[task](cfg, render_mode=render_mode)


# ==================================================================================================
# 7. Scripted experts (privileged state; they act only through the task's action space)
# ==================================================================================================
# Each expert is a small state machine over way-points of the gripper tip. It reads the simulator
# (particle positions, heights, twist count), which a learner cannot, but its output is an action in
# the same [-1, 1] space as a learner's. They show the tasks are solvable here and supply the
# demonstrations of the RLPD option (Sec. IV-B).


class ScriptedExpert:
    """Base: servo the tip toward way-points; subclasses plan the way-points."""

    gain = 8.0  # proportional gain of the tip servo [1/s] (x 0.1 s per step < 1: no overshoot)

    def __init__(self, env: BandTaskEnv):
        self.env = env.unwrapped
        self.plan: list = []  # [(target (3,), close, None or [yaw rate in [-1, 1], angle left])]
        self.last = None  # tip position at the previous call: a stalled tip counts as arrived

    def __call__(self, obs) -> np.ndarray:
        sim, cfg = self.env.sim, self.env.cfg
        here = sim.gripper.position.copy()
        stalled = self.last is not None and np.linalg.norm(here - self.last) < 2e-4
        self.last = here
        while True:
            if not self.plan:
                self.plan = self.replan(sim)
            target, close, yaw = self.plan[0]
            err = np.asarray(target) - sim.gripper.position
            reached = (np.linalg.norm(err) < 1.5e-3 or stalled) and close == sim.gripper.closed
            stalled = False  # only the way-point the tip was heading for can have stalled
            if yaw is not None:  # a turn: held until the commanded angle is done
                if yaw[1] <= 0:
                    self.plan.pop(0)
                    continue
                yaw[1] -= cfg.w_max * cfg.dt * cfg.substeps
                return self.action(np.zeros(3), close, yaw[0])
            if reached:
                self.plan.pop(0)
                if self.plan:
                    continue
                self.plan = self.replan(sim)
                target, close, _ = self.plan[0]
                err = np.asarray(target) - sim.gripper.position
            return self.action(self.gain * err / cfg.v_max, close, 0.0)

    def replan(self, sim: BandSim) -> list:
        raise NotImplementedError

    def action(self, v: np.ndarray, close: bool, yaw: float) -> np.ndarray:
        raise NotImplementedError


def move(p, close, yaw=None):
    return (np.asarray(p, dtype=float), bool(close), yaw)


class SealingExpert(ScriptedExpert):
    """Take the middle particle of the longest unseated stretch of band, draw it out over the
    channel and press it in (its neighbours follow it off the block's edge); repeat until seated,
    then let go."""

    def action(self, v, close, yaw):
        return np.clip(np.r_[v, 1.0 if close else -1.0], -1, 1).astype(np.float32)

    def replan(self, sim):
        env, cfg = self.env, self.env.cfg
        block = sim.obstacles[0]
        h_in, width = env.groove(sim.band)
        xy = sim.xy()
        up = cfg.groove_height + sim.r + 0.005  # carry height: just clear of the block
        inside = np.abs(sim.gripper.position[:2]).max() < h_in + width  # within the outer walls
        travel = up if inside else 2 * cfg.groove_height + 0.01  # else clear the outer walls
        unseated = sim.high[:, 0] | (block.footprint_distance(xy) < 0.5 * sim.r)
        here = sim.gripper.position
        if not unseated.any():  # seated: open and wait above
            return [move(here, False), move([here[0], here[1], travel], False)]
        i = middle_of_longest_run(unseated)
        p = xy[i]
        dest = p * (h_in + width / 2) / np.abs(p).max()  # out along its ray to the channel
        return [move([here[0], here[1], max(here[2], travel)], False), move([p[0], p[1], travel], False),
                move([p[0], p[1], sim.z[i]], False), move([p[0], p[1], sim.z[i]], True),
                move([dest[0], dest[1], up], True), move([dest[0], dest[1], sim.r], True),
                move([dest[0], dest[1], sim.r], False)]


def middle_of_longest_run(mask: np.ndarray) -> int:
    """Index of the middle element of the longest cyclic run of True in mask (n,)."""
    n = len(mask)
    if mask.all():
        return 0
    start = int(np.argmin(mask))  # a False: runs do not wrap past it
    rolled = np.roll(mask, -start)
    best, best_len, run = 0, 0, 0
    for k, on in enumerate(rolled):
        run = run + 1 if on else 0
        if run > best_len:
            best, best_len = k, run
    return int((start + best - best_len // 2) % n)


class InstallationExpert(ScriptedExpert):
    """One-sided contact: grasp the ring at its far point and push it against the cylinder, so its
    two sides part round the cylinder's wall; then lift the grasped point over the cylinder's top
    to the other side, lower it to the base and let go: the ring closes round the base."""

    def action(self, v, close, yaw):
        return np.clip(np.r_[v[0], v[2], 0.0, 1.0 if close else -1.0], -1, 1).astype(np.float32)

    def replan(self, sim):
        cfg = self.env.cfg
        cyl = sim.obstacles[0]
        xy = sim.xy()
        here = sim.gripper.position
        if self.env.task_state()["encircles"] or sim.gripper.closed:
            return [move([here[0], 0.0, here[2]], False),
                    move([here[0], 0.0, cfg.cylinder_height + 0.03], False)]
        i = int(np.argmax(xy[:, 0]))
        over = cfg.cylinder_height + sim.r + 0.015
        near = cyl.radius + 3 * sim.d_csd if hasattr(sim, "d_csd") else cyl.radius + 3 * sim.band.d_csd
        far = -(cyl.radius + sim.r + 0.012)
        return [move([xy[i, 0], 0.0, over + 0.02], False), move([xy[i, 0], 0.0, sim.r], False),
                move([xy[i, 0], 0.0, sim.r], True), move([near, 0.0, sim.r], True),
                move([near, 0.0, over], True), move([far, 0.0, over], True),
                move([far, 0.0, sim.r], True), move([far, 0.0, sim.r], False)]


class DisentanglementExpert(ScriptedExpert):
    """Grasp the right lobe at its tip, lift it just clear of the pole, turn it 180 degrees against
    the twist until T = 0 (one half twist per turn), lower it beside the pole and let go."""

    def action(self, v, close, yaw):
        return np.clip(np.r_[v, yaw, 1.0 if close else -1.0], -1, 1).astype(np.float32)

    def replan(self, sim):
        cfg = self.env.cfg
        here = sim.gripper.position
        clear = cfg.pole_height + sim.r + 0.007
        if sim.twist_count == 0:
            if sim.gripper.closed:
                return [move([here[0], here[1], sim.r], True), move([here[0], here[1], sim.r], False),
                        move([here[0], here[1], clear + 0.03], False)]
            return [move([here[0], here[1], clear + 0.03], False)]
        if sim.held.any() and (sim.z[sim.held] - sim.r).min() > cfg.pole_height:
            return [move(here, True, [-float(np.sign(sim.twist_count)), math.pi])]
        xy = sim.xy()
        i = int(np.argmax(xy[:, 0]))
        return [move([here[0], here[1], clear + 0.03], False), move([xy[i, 0], xy[i, 1], clear + 0.03], False),
                move([xy[i, 0], xy[i, 1], sim.r], False), move([xy[i, 0], xy[i, 1], sim.r], True),
                move([xy[i, 0], xy[i, 1], clear], True)]


EXPERTS = {"sealing": SealingExpert, "installation": InstallationExpert,
           "disentanglement": DisentanglementExpert}


def expert_policy(env) -> Callable:
    """The scripted expert of env's task: a callable obs -> action."""
    return EXPERTS[env.unwrapped.task](env)


def run_episodes(task: str, policy_factory: Callable, episodes: int, cfg: Config, seed: int = 0,
                 frames_of_first: bool = False):
    """Roll out `episodes` seeded episodes; returns per-episode results (and frames of the first)."""
    env = make_env(task, cfg, render_mode="rgb_array" if frames_of_first else None)
    results, frames = [], []
    for e in range(episodes):
        obs, info = env.reset(seed=seed + e)
        policy = policy_factory(env)
        ret, steps = 0.0, 0
        while True:
            obs, r, terminated, truncated, info = env.step(policy(obs))
            ret, steps = ret + r, steps + 1
            if frames_of_first and e == 0 and steps % 10 == 1:
                frames.append(env.render())
            if terminated or truncated:
                break
        results.append({"success": bool(info["success"]), "steps": steps, "return": ret, **info})
    return results, frames


def write_png(path, img: np.ndarray) -> None:
    """Write an RGB uint8 image (H, W, 3) as a PNG with the standard library only."""
    import struct
    import zlib

    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))  # filter byte 0 per row

    def chunk(kind, data):
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)

    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def random_policy(env) -> Callable:
    """Uniform random actions from the env's own (seeded) action space."""
    env.action_space.seed(int(env.np_random.integers(2**31)))
    return lambda obs: env.action_space.sample()


def report_rollouts(task: str, policy: str, episodes: int, cfg: Config, out_dir: str = "runs",
                    render: bool = False) -> dict:
    """`--task T --expert N` / `--random N`: success rate and mean episode length, printed."""
    import os

    factory = expert_policy if policy == "expert" else random_policy
    t0 = time.perf_counter()
    results, frames = run_episodes(task, factory, episodes, cfg, seed=cfg.seed, frames_of_first=render)
    rate = float(np.mean([r["success"] for r in results]))
    length = float(np.mean([r["steps"] for r in results]))
    steps = sum(r["steps"] for r in results)
    print(f"{task}, {policy} policy, {episodes} seeded episodes (seeds {cfg.seed}..{cfg.seed + episodes - 1}): "
          f"success {rate:.2f}, mean length {length:.1f} steps "
          f"({steps / (time.perf_counter() - t0):.0f} env steps/s)")
    truncations = [r["truncation"].split(":")[0] for r in results if r["truncation"]]
    if truncations:
        print(f"  simulator truncations: {dict(zip(*np.unique(truncations, return_counts=True)))}")
    if render and frames:
        os.makedirs(out_dir, exist_ok=True)
        path = os.path.join(out_dir, f"{task}_{policy}_episode.png")
        write_png(path, np.concatenate(frames, axis=1))
        print(f"  picture strip of episode 0 (every 10th step): {path}")
    return {"success": rate, "mean_length": length}


# ==================================================================================================
# 8. Benchmarks (a CLI mode, not a test): `python inr_dom.py --bench sim`
# ==================================================================================================


def bench_sim(cfg: Config, control_steps: int = 200) -> dict:
    """Physics and control-step rates for a typical band (d_ID 10 cm, d_CSD 1 cm) looped around
    two poles, the gripper holding its lobe and moving, with the full observation each step."""
    band = BandType(0.10, 0.01)
    poles = [Obstacle("cylinder", (x, 0.0), radius=0.01, z_top=0.03) for x in (-0.07, 0.07)]
    sim = BandSim(band, poles, cfg, centres=looped_centres(particle_count(band, cfg), 0.07, 0.018, 1))
    camera = DepthCamera(cfg)
    xy = sim.xy()
    tip = xy[np.argmax(xy[:, 0])]
    sim.gripper.position[:] = [tip[0], tip[1], sim.r]
    sim.gripper.body.position = tuple(tip)
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    split = {"physics": 0.0, "rendering": 0.0, "sampling": 0.0}
    t_start = time.perf_counter()
    for k in range(control_steps):
        phase = 2 * np.pi * k / 50
        v = cfg.v_max * np.array([0.5 * np.cos(phase), 0.5 * np.sin(phase), 0.3 * np.sin(2 * phase)])
        sim.gripper.command(v, np.zeros(3), True)
        t0 = time.perf_counter()
        sim.step()
        t1 = time.perf_counter()
        pts, _ = camera.visible_points(sim.centres(), sim.r, sim.obstacles)
        t2 = time.perf_counter()
        camera.downsample(pts, cfg.n_points) if len(pts) else None
        t3 = time.perf_counter()
        split["physics"] += t1 - t0
        split["rendering"] += t2 - t1
        split["sampling"] += t3 - t2
    total = time.perf_counter() - t_start
    t0 = time.perf_counter()
    for _ in range(2000):
        sim.space.step(cfg.dt)
    bare = 2000 / (time.perf_counter() - t0)
    return {"band": str(band), "particles": sim.n, "n_points": cfg.n_points,
            "bare_pymunk_steps_per_s": bare,
            "physics_steps_per_s": control_steps * cfg.substeps / split["physics"],
            "control_steps_per_s": control_steps / total,
            "ms_per_control_step": {k: 1e3 * v / control_steps for k, v in split.items()},
            "truncation": sim.truncation}


def print_bench_sim(cfg: Config):
    r = bench_sim(cfg)
    print(f"band {r['band']} ({r['particles']} particles), N_p = {r['n_points']}")
    print(f"  bare pymunk space.step       {r['bare_pymunk_steps_per_s']:9.0f} steps/s")
    print(f"  physics step (2.5D rules)    {r['physics_steps_per_s']:9.0f} steps/s")
    print(f"  control step + observation   {r['control_steps_per_s']:9.1f} steps/s")
    split = ", ".join(f"{k} {v:.2f} ms" for k, v in r["ms_per_control_step"].items())
    print(f"  time per control step: {split}")
    return r


# ==================================================================================================
# CLI
# ==================================================================================================


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="inr_dom.py", description="INR-DOM reference: 2.5D elastic-band simulator, tasks, "
        "Stage I pre-training and Stage II fine-tuning at CPU scale.")
    p.add_argument("--task", choices=TASKS, help="the task to run")
    p.add_argument("--expert", type=int, metavar="N", help="run the scripted expert for N seeded "
                   "episodes of --task and print its success rate")
    p.add_argument("--random", type=int, metavar="N", help="the same for a uniform random policy")
    p.add_argument("--render", action="store_true", help="with --expert/--random: write a picture "
                   "strip of the first episode under runs/")
    p.add_argument("--bench", choices=["sim"], help="print a benchmark and exit")
    p.add_argument("--seed", type=int, default=Config.seed, help="master seed")
    p.add_argument("--n-points", type=int, default=Config.n_points, help="N_p, points per cloud")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cfg = Config(seed=args.seed, n_points=args.n_points)
    if args.n_points < 1:
        print(f"error: --n-points must be positive, got {args.n_points}", file=sys.stderr)
        return 2
    if args.bench == "sim":
        print_bench_sim(cfg)
        return 0
    for flag in ("expert", "random"):
        n = getattr(args, flag)
        if n is not None:
            if args.task is None or n < 1:
                print(f"error: --{flag} N needs --task and N >= 1", file=sys.stderr)
                return 2
            report_rollouts(args.task, flag, n, cfg, render=args.render)
            return 0
    build_parser().print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
