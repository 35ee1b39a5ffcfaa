"""INR-DOM, a minimal single-script reference on a CPU.

Song, Ha, Park, Park: "Implicit Neural-Representation Learning for Elastic Deformable-Object
Manipulations" (INR-DOM). The paper has no public code; this file is a runnable reading of it.
Read it top to bottom like the paper:

  1. Config                        every default, once
  2. Geometry utilities            FPS, Chamfer, EMD, closed-tube SDF (Sec. IV-A)
  3. The 2.5D band simulator       pymunk particles + derived heights + crossings (Sec. IV-A)
  4. Panda velocity interface      simulated gripper and a real-robot adapter (Sec. III-C, IV-B)
  5. Depth camera                  partial point clouds by ray-cast z-buffer (Sec. III-A, IV-A)
  6. Tasks                         sealing, installation, disentanglement; Eq. (5) (Sec. IV-A)
  7. Scripted experts              privileged solvers that act through the action space
  8. Model and Stage I losses      PointNet-VAE, hypernetwork, SIREN; Eq. (1)-(4) (Sec. III-B)
  9. Stage I data                  the random-manipulation data set (Sec. IV-A)
 10. Stage I pre-training          batches, progress, checkpoints, resumption
 11. Reconstruction evaluation     CD / EMD, leave-one-out, -skel, copy-input floor (Sec. IV-A)
 12. Stage II                      SAC, episode replay, DTW key assignment, InfoNCE; Eq. (6)
 13. Stage II pipeline             fine-tuning, ablations, evaluation (Sec. III-C, IV-A)
 14. Benchmarks                    `--bench sim`
 15. Figures                       reward curves, occlusion recovery, latent map (Sec. IV-A)
 16. CLI                           `--task`, `--stage`, `--experiment`, `--expert`, `--smoke`

Run `python inr_dom.py --help` for the command line.  Units are metres, seconds, kilograms; the
table is the plane z = 0, x right, y away from the camera, z up.
"""

from __future__ import annotations

import argparse
import ast
import copy
import ctypes
import hashlib
import itertools
import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from functools import lru_cache, partial
from pathlib import Path
from typing import ClassVar

import numpy as np
import pymunk
import pymunk.batch
import torch
import torch.nn.functional as F
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation
from torch import nn

# MKL's strict reproducibility mode, read at its first call: no number depends on threads (README, Quick start).
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

# ==================================================================================================
# 1. Config: every default of the reference, declared once
# ==================================================================================================
# `Config()` is the CPU default; `Config.paper()` the paper's numbers where they differ. The sections
# are small dataclasses that `Config` inherits; the data-set cache and the checkpoints are keyed by
# the sections they depend on (the sets below `Config`), so a field's section decides what it keys.


@dataclass
class Simulator:  # 2.5D band simulator (section 3)
    dt: float = 0.005  # physics step [s]; short enough that particles do not tunnel through thin poles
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


@dataclass
class Gripper:  # simulated parallel-jaw gripper (section 4)
    grasp_radius: float = 0.012  # jaw capture radius around the tip, in x-y [m]
    grasp_height: float = 0.012  # ... and its vertical reach beyond the particle radius [m]
    grasp_max_force: float = 2.0  # force limit of the pins that hold grasped particles [N]
    jaw_margin: int = 2  # particles beside the held ones that count as inside the jaws (rule 4)
    lobe_particles: int = 6  # arc (in particles, each strand) of a lobe turned by a jaw event
    ramp_particles: int = 2  # particles per strand placed on the axis where the new crossing is
    twist_spacing: int = 5  # particles between a new crossing and an equal one it joins (a twist)
    v_max: float = 0.15  # end-effector speed limit [m/s]
    w_max: float = math.pi / 2  # end-effector angular speed limit [rad/s]
    workspace_lo: tuple = (-0.30, -0.30, 0.0)  # workspace box, lower corner [m]
    workspace_hi: tuple = (0.30, 0.30, 0.25)  # workspace box, upper corner [m]
    gripper_radius: float = 0.004  # footprint of the jaw tips, kept out of obstacles [m]


@dataclass
class RealRobot:  # real-robot adapter (Sec. IV-B: 10 Hz policy over a 1 kHz impedance controller)
    control_hz: float = 10.0  # policy rate [Hz]
    watchdog_s: float = 0.3  # no action for this long -> command zero velocity [s]


@dataclass
class Camera:  # depth camera (section 5)
    n_points: int = 128  # N_p, points per partial cloud after FPS (paper: 1024, Sec. IV-A)
    n_medial: int = 128  # medial-axis nodes tracked along the band (Sec. IV-A)
    n_complete: int = 1024  # points of the complete cloud p-bar
    cam_width: int = 160  # depth image width [pixels]
    cam_height: int = 160  # depth image height [pixels]
    cam_fov_y_deg: float = 32.0  # vertical field of view of the pinhole camera [degrees]
    cam_position: tuple = (0.0, -0.45, 0.55)  # camera centre [m]: above and in front of the table
    cam_target: tuple = (0.0, 0.0, 0.0)  # a point on the optical axis [m]


@dataclass
class Frame:  # the fixed workspace frame the encoder sees clouds in (section 8)
    frame_center: tuple[float, float, float] = (0.0, 0.0, 0.0)  # workspace frame origin c (m)
    frame_half_size: float = 0.3  # workspace half-size s (m): x_n = (x - c) / s, all bands inside


@dataclass
class Tasks:  # tasks (Sec. IV-A)
    max_episode_steps: int = 200  # the paper's episode length
    delta_sealing: float = 0.005  # delta [m] of the paper's check CD(p_t, p_des) <= delta, ...
    delta_installation: float = 0.006  # ... reported beside success (the cloud cannot see the ...
    delta_disentanglement: float = 0.006  # ... twist: README, Deviations); not in the reward
    reward_alpha: float = 100.0  # alpha of Eq. (5) [1/m]
    random_band_prob: float = 0.3  # share of random band sizes (30 of the paper's 100 test bands)
    task_rest_speed: float = 0.005  # success needs every particle slower than this [m/s] all step
    task_settle_steps: int = 50  # control steps that bring the goal configuration to rest (p_des)
    task_hold_steps: int = 20  # idle steps after a success in which evaluations check it holds
    seal_seat_tolerance: float = 0.5  # seated: centre >= this x r outside the block (contact slop)
    seal_stretch: float = 1.25  # groove centre line / band rest length (the band must stretch)
    seal_arc: float = 0.35  # share of the band starting taut across one corner of the block's top, the
    # rest seated; >= 1: the whole band on the top (Config.paper; README, Deviations)
    groove_height: float = 0.015  # height of the groove's inner block [m] (outer walls: twice)
    install_stretch: float = 1.2  # ring around the cylinder / ring at rest (cylinder is wider)
    cylinder_height: float = 0.03  # [m]
    install_hover: float = 0.03  # installation expert: hover height above the cylinder's top [m]
    install_clearance: float = 0.005  # ... its arch's height above the top at the rim [m]
    install_arch_gain: float = 1.2  # ... arch height above that / distance to the rim in y
    install_arch_points: int = 12  # ... way-points along the arch
    install_overshoot: float = 0.03  # ... how far beyond the far base it lowers the ring [m]
    pole_radius: float = 0.01  # disentanglement poles [m]
    pole_height: float = 0.03  # [m]
    loop_stretch: float = 1.15  # band length around the poles / rest length
    tear_height: float = 0.08  # the tear baseline drags the band at this height [m]


@dataclass
class Encoder:  # Stage I encoder Phi, the part Stage II fine-tunes (Sec. III-B)
    n_z: int = 64  # latent size N_z (Sec. III-B)
    encoder_widths: tuple[int, ...] = (64, 128, 256)  # PointNet per-point MLP (paper: 64-64-64-128-1024)
    encoder_logvar_bound: float = 10.0  # |log sigma^2| clamp of the encoder head (numerical safety)
    encoder_logvar_init: float = -12.0  # initial log sigma^2 (head bias): small, so z does not collapse


@dataclass
class Decoder:  # Stage I hypernetwork, SIREN and the five losses (Sec. III-B)
    hyper_hidden: int = 256  # hypernetwork Psi hidden width (Sec. III-B)
    hyper_layers: int = 3  # hypernetwork Psi hidden layers (Sec. III-B)
    hyper_out_weight_scale: float = 1e-2  # factor on Psi's Kaiming-init output weights (SIREN's hypernet)
    siren_width: int = 64  # SIREN hidden width (paper-scale 128, see Config.paper)
    siren_layers: int = 3  # SIREN hidden (sine) layers (Sec. III-B)
    siren_omega: float = 30.0  # SIREN frequency omega_0 of sin(omega_0 .)
    sdf_alpha: float = 100.0  # alpha of the off-surface term exp(-alpha |f|), Eq. (3)
    sdf_w_value: float = 3e3  # weight of |f| on surface queries, Eq. (3) (SIREN)
    sdf_w_normal: float = 1e2  # weight of 1 - cos(grad f, n) on surface queries, Eq. (3) (SIREN)
    sdf_w_eikonal: float = 5e1  # weight of | |grad f| - 1 | on all queries, Eq. (3) (SIREN)
    sdf_w_offsurface: float = 1e2  # weight of exp(-alpha |f|) off surface, Eq. (3) (SIREN)
    skel_eps: float = 1e-3  # epsilon of max(Laplacian f, eps), Eq. (4)
    lambda_skel: float = 1.0  # l1: L_skel weight (0: the -skel ablation)
    lambda_kl: float = 1e-3  # l2: L_KL weight (small: the KL term must not outweigh L_SDF)
    lambda_weight: float = 1e2  # l3: L_weight weight (SIREN's hypernet fw_weight, same normalisation)
    lambda_cns: float = 1e1  # l4: L_cns weight
    stage1_lr: float = 3e-4  # Adam learning rate of Stage I (README, Deviations)
    stage1_lr_schedule: str = "cosine"  # "cosine": stage1_lr decays to 0 over the run; or "constant"
    stage1_grad_clip: float = 1.0  # gradient-norm clip of a Stage I step (SIREN's hypernet clip_grad)


@dataclass
class Data:  # Stage I data set (Sec. IV-A "Occlusion recovery")
    data_pairs_per_type: int = 256  # (partial, complete) pairs per band type (paper: 10,000)
    data_seed: int = 0  # seed of the data set (fixed across training seeds)
    data_max_half_twists: int = 1  # |k| <= this many half twists (paper: one twist each way)
    data_max_stretch: float = 2.0  # stretch s ~ U[1, this]; final stretch above it is rejected
    data_free_fraction: float = 0.25  # share of samples without poles (stretch 1, free on the table)
    data_pole_radius: tuple = (0.01, 0.02)  # pole radius ~ U[lo, hi] [m]; lo sets particle_count
    data_pole_height: float = 0.03  # pole height [m] (the disentanglement task's poles)
    data_lobe_clearance: float = 0.003  # lobe radius = pole radius + r + this [m]
    data_translation: float = 0.05  # max translation of the band per table axis [m]
    data_max_pulls: int = 2  # random gripper pulls per sample: 0..this
    data_pull_steps: int = 5  # control steps per pull: 1..this (10 Hz, v_max)
    data_settle_steps: int = 2  # control steps of settling after opening the jaws
    data_max_attempts: int = 20  # draws per requested pair before giving up (ValueError)
    data_n_surface: int = 256  # on-surface queries per shape, bar-Q (paper: 1024)
    data_n_near: int = 256  # near-surface queries per shape (paper: 1024)
    data_n_uniform: int = 256  # uniform off-surface queries per shape (paper: 1024)
    data_near_sigma: float = 0.005  # std of the near-surface offsets, per axis [m]
    data_box_margin: float = 0.05  # uniform queries: bounding box of p-bar +- this [m] ...
    data_uniform_frame_fraction: float = 0.1  # ... except this share, uniform in the whole frame cube


@dataclass
class Pretrain:  # Stage I pre-training loop (section 10)
    pretrain_steps: int = 8_000  # optimiser steps of `pretrain` (paper scale: README, Deviations)
    pretrain_batch: int = 8  # shapes per batch (drawn without replacement within a batch)
    pretrain_resample_queries: bool = True  # fresh queries per batch from the stored p-bar


@dataclass
class Reporting:  # how Stage I reports and is scored: no trained weight depends on these (section 11)
    pretrain_log_every: int = 100  # progress line + metrics record every this many steps
    pretrain_ckpt_every: int = 250  # checkpoint every this many steps (and at the end / Ctrl-C)
    data_cache_dir: str = "runs/data"  # one .npz per band type, keyed by the config
    demo_cache_dir: str = "runs/demos"  # one .npz per task's demonstrations, keyed by the config
    extract_candidates: int = 32  # candidate points per requested surface point (extraction)
    extract_iters: int = 10  # Newton projections x <- x - f grad f / |grad f|^2
    extract_tol: float = 2e-3  # keep projected points with |f| below this (normalised units)
    extract_bound: float = 1.0  # Newton iterates are clamped to [-bound, bound]^3 (the frame cube)
    extract_box_margin: float = 0.02  # candidates uniform in the partial cloud's box +- this [m]; <0: cube
    extract_link_radius: float = 0.05  # level-set points closer than this are one component
    eval_points: int = 128  # every scored set has this many points for CD / EMD (<= N_p)
    eval_dense_factor: int = 4  # reconstruction extracted at this x eval_points, then FPS-reduced
    eval_samples: int = 32  # held-out shapes evaluated per band type (0: all)
    eval_extract_attempts: int = 3  # surface extraction tries, 4x extract_candidates each retry
    loo_dir: str = "runs/loo"  # leave-one-out folds go to <this>/stage1-<hash of the Stage I config>


@dataclass
class StageII:  # Stage II: SAC, DTW key assignment, InfoNCE (Sec. III-C, IV-A)
    sac_hidden: tuple[int, ...] = (256, 128, 64)  # actor and critic MLP widths, ReLU (Sec. IV-A)
    sac_critic_layer_norm: bool = True  # RLPD's LayerNorm after each hidden layer of the Q heads (README)
    sac_standardise: bool = True  # actor and Q heads see x standardised by the demos' mean and std (README)
    sac_bc_weight: float = 100.0  # BC on demo rows x mean |Q| (TD3+BC's 1 / alpha at alpha 0.01; README); 0 = off
    sac_anchor: bool = True  # online rows clone the cloned start, read by its own encoder (BRAC-like prior; README)
    sac_gamma: float = 0.99  # discount factor
    sac_tau: float = 0.005  # Polyak rate of the target Q heads
    sac_lr_critic: float = 3e-4  # Adam learning rate of the Q heads
    sac_lr_encoder: float = 3e-6  # Adam rate of the encoder in its critic and InfoNCE steps: fine-tuned slower (README)
    sac_lr_actor: float = 3e-5  # Adam rate of the actor online: at 3e-4 it left the clone (README; no clone: 3e-4)
    sac_lr_alpha: float = 3e-4  # Adam learning rate of log(alpha)
    sac_init_alpha: float = 1e-3  # initial entropy temperature alpha: small beside Eq. (5)'s 100 (README)
    sac_log_std_min: float = -5.0  # lower bound of the actor's log standard deviation
    sac_log_std_max: float = 2.0  # upper bound of the actor's log standard deviation
    sac_batch_size: int = 64  # transitions per SAC update (CPU budget; CURL: 512, SAC: 256)
    sac_utd_ratio: int = 1  # gradient updates per environment step (paper's real robot: 4)
    cl_tau: float = 0.1  # InfoNCE temperature tau (Eq. 6)
    cl_momentum: float = 0.95  # EMA momentum m of the key / target encoder (CURL: 1 - 0.05)
    cl_batch: int = 16  # contrastive queries per update
    cl_negatives: int = 8  # K negative keys per query (Eq. 6)
    cl_top_m: int = 5  # M episodes kept by d_sg before the DTW search (Sec. III-C)
    cl_episodes: int = 4  # |B'|: episodes the queries come from, drawn as the RL batch draws
    cl_pool: int = 12  # episodes of B searched for positives per update (B' included)
    cl_frames: int = 8  # observations per episode embedded for d_sg and DTW (first, last, random)
    replay_capacity_episodes: int = 200  # whole episodes kept; the oldest is dropped
    rlpd_demo_fraction: float = 0.5  # share of each batch drawn from demonstrations (RLPD)
    ft_warmup: int = 1_000  # random-action steps before the first update, without a cloned start
    ft_demos: int = 200  # successful expert demonstrations (RLPD; README, Deviations; 0 = pure SAC)
    ft_demo_seed: int = 50_000  # first seed of the demonstration episodes
    ft_bc_steps: int = 20_000  # behaviour-cloned start: steps on the demos before acting (0: warm-up)
    ft_bc_batch: int = 256  # demo transitions per clone step (fixed features: cheap)
    ft_bc_lr: float = 3e-4  # the actor's Adam rate in the cloned start (online: sac_lr_actor)
    ft_actor_delay: int = 1_000  # after a cloned start, online updates in which the actor only clones (README)
    privileged_nodes: int = 16  # the privileged row's state: centres resampled along the band


@dataclass
class StageIIBudget:  # Stage II's budget and reporting: a resumed run may change these
    ft_steps: int = 3_000  # environment steps of Stage II fine-tuning (CPU budget; longer erodes the clone: README)
    ft_eval_episodes: int = 100  # fresh seeded test episodes (paper: 100)
    checkpoint_every_episodes: int = 10  # Stage II checkpoint period
    log_every_s: float = 10.0  # seconds between progress lines


@dataclass
class Figures:  # figures (`--experiment figures`)
    fig_dir: str = "runs/figures"  # where figures.json and the PNGs go
    fig_episodes: int = 16  # held-out expert episodes of the latent map and probe (T = -2, -1, 1, 2 in turn)
    fig_probe_ridge: float = 100.0  # ridge penalty of the probe's read-outs (standardised z)
    probe_pairs: int = 100  # mirror pairs of disentanglement starts (+k, -k) for the twist-sign read-out
    fig_band: tuple = (0.08, 0.015)  # (d_ID, d_CSD) [m] of the reconstruction panel: no training type


@dataclass
class Runtime:  # where and how wide the work runs: threads and workers change no number
    threads: int = 0  # torch CPU threads; 0 = the cores this process may use
    workers: int = 0  # processes for independent work (test episodes, data set, table1 cells); 0 = cores
    device: str = "auto"  # the networks' device: "auto" = cuda if available, else cpu (GPU numbers differ)


@dataclass
class Seeds:  # seeds (eval_seed is part of the Stage I key: its cached checkpoints are named so)
    eval_seed: int = 90_000  # first seed of the test episodes (disjoint from training seeds)
    seed: int = 0  # master seed


@dataclass
class Config(Seeds, Runtime, Figures, StageIIBudget, StageII, Reporting, Pretrain, Data, Decoder, Encoder,
             Tasks, Frame, Camera, RealRobot, Gripper, Simulator):  # fields: the last base's first
    """Every default of the reference, one flat namespace (`cfg.dt`) built from the sections above."""

    @classmethod
    def paper(cls, **overrides) -> Config:
        """The paper's numbers (Sec. III, IV-A) where they differ from the CPU default: N_p = 1024
        (a 384 x 384 image shows that many band pixels), PointNet's own widths 64-64-64-128-1024 (the
        paper's is "modified"), SIREN width 128 (N_theta = 41,857), 10,000 pairs per band type, and
        sealing with the whole band on the top."""
        values = {"n_points": 1024, "cam_width": 384, "cam_height": 384, "seal_arc": 1.0, "siren_width": 128,
                  "encoder_widths": (64, 64, 64, 128, 1024), "data_pairs_per_type": 10_000,
                  **dict.fromkeys(("data_n_surface", "data_n_near", "data_n_uniform"), 1024)}
        return cls(**{**values, **overrides})

    def replace(self, **changes) -> Config:
        names = {f.name for f in fields(self)}
        if unknown := sorted(set(changes) - names):
            raise ValueError(f"unknown config field(s) {unknown}; valid: {sorted(names)}")
        return Config(**{**{n: getattr(self, n) for n in names}, **changes})


def section_fields(*sections) -> frozenset:
    return frozenset(f.name for section in sections for f in fields(section))


# What each cache and checkpoint depends on, by Config section: the keys follow the sections.
DATA_FIELDS = section_fields(Simulator, Gripper, Camera, Frame, Data)  # a band type's data set
STAGE1_FIELDS = DATA_FIELDS | section_fields(RealRobot, Encoder, Decoder, Pretrain, Seeds)  # a Stage I model
# What a resume may not change (nanoGPT's rule): the networks' shapes, the data, the task and the seed;
# a run fine-tuned from Stage I also keeps that Stage I. Hyperparameters and budgets may change.
ENCODER_SHAPE = section_fields(Encoder, Frame)
STAGE1_FIXED = DATA_FIELDS | ENCODER_SHAPE | {"hyper_hidden", "hyper_layers", "siren_width", "siren_layers",
                                              "siren_omega", "seed"}
STAGE2_FIXED = section_fields(Simulator, Gripper, Camera, Tasks) | ENCODER_SHAPE | {
    "sac_hidden", "sac_critic_layer_norm", "sac_standardise", "sac_anchor", "privileged_nodes", "ft_demos",
    "ft_demo_seed", "seed"}


def available_cores() -> int:
    """The CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


_POOL_STOP = None  # in a worker process: the pool's shared stop event


def resolve_workers(cfg: Config) -> int:
    """Processes for independent work: cfg.workers, 0 = one per core; 1 inside a worker (no nesting)."""
    return 1 if _POOL_STOP is not None else cfg.workers or available_cores()


def resolve_device(cfg: Config) -> torch.device:
    """cfg.device as a torch.device; "auto" is cuda when torch sees a GPU, else cpu."""
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if cfg.device not in ("cpu", "cuda") and not cfg.device.startswith("cuda:"):
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {cfg.device!r}")
    if cfg.device != "cpu" and not torch.cuda.is_available():
        raise ValueError(f"device {cfg.device!r} asked for, but torch sees no CUDA device")
    return torch.device(cfg.device)


def configure_runtime(cfg: Config) -> None:
    """Torch threads: cfg.threads, 0 = one per core (no number depends on it: MKL_CBWR above)."""
    torch.set_num_threads(cfg.threads or available_cores())
    keep_freed_memory_mapped()


def keep_freed_memory_mapped() -> None:
    """glibc's malloc returns a freed tensor buffer to the OS and page-faults it back on the next
    update; keeping it mapped (mallopt) changes no number. Elsewhere (no glibc) a no-op."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    libc.mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD: keep up to 1 GiB of freed heap
    libc.mallopt(-3, 1 << 25)  # M_MMAP_THRESHOLD: buffers up to 32 MiB (glibc's maximum) from the heap


# --------------------------------------------------------------------------------------------------
# Runtime: worker processes, progress lines, Ctrl-C and atomic checkpoints (every stage uses them)
# --------------------------------------------------------------------------------------------------
# Ctrl-C with workers: every process gets SIGINT and each worker saves its checkpoint. `_pool_call` turns
# its KeyboardInterrupt into an `_Interrupted` result (escaping, it would kill the worker and hang the
# parent) and sets the pool's stop flag; the parent lets running jobs finish saving, then re-raises.
class _Interrupted:
    """The result of a job that a Ctrl-C stopped (after it saved its checkpoint)."""


def _pool_init(stop) -> None:
    global _POOL_STOP
    _POOL_STOP = stop
    torch.set_num_threads(1)  # a worker's share of the cores
    keep_freed_memory_mapped()
    signal.signal(signal.SIGINT, signal.default_int_handler)  # `kill PID` reaches a background job's workers


def _pool_call(fn_and_job):
    fn, job = fn_and_job
    if _POOL_STOP.is_set():
        return _Interrupted()
    try:
        return fn(job)
    except KeyboardInterrupt:
        _POOL_STOP.set()
        return _Interrupted()


def parallel_map(fn: Callable, jobs: list, workers: int):
    """Yield fn(job) for each job, in order, on `workers` spawned processes (workers = 1: here).
    A Ctrl-C lets the running jobs save, starts no other, and raises KeyboardInterrupt here."""
    if workers <= 1:
        yield from map(fn, jobs)
        return
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    stop = context.Event()
    pool = context.Pool(workers, initializer=_pool_init, initargs=(stop,))
    try:
        for result in pool.imap(_pool_call, [(fn, job) for job in jobs]):
            if isinstance(result, _Interrupted):
                raise KeyboardInterrupt
            yield result
    except KeyboardInterrupt:
        stop.set()
        pool.close()
        try:
            pool.join()  # the running jobs finish saving; the queued ones return at once
        except KeyboardInterrupt:  # a second Ctrl-C: stop now
            pool.terminate()
        raise
    except BaseException:  # an error in a job, or the caller stopped iterating
        pool.terminate()
        raise
    pool.close()
    pool.join()


def run_logged(log_path: str, fn: Callable, *args):
    """fn(*args, log=...) on one torch thread, its log lines appended to log_path."""
    torch.set_num_threads(1)
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    with open(log_path, "a") as f:
        def log(line):
            f.write(line + "\n")
            f.flush()
        return fn(*args, log=log)


class Progress:
    """Progress lines (step, rate, ETA, metrics) at most every `every` s; a forced line: whole-run rate."""

    def __init__(self, total: int, every: float, log: Callable = print, start: int = 0, unit: str = "step"):
        self.total, self.every, self.log, self.unit = total, every, log, unit
        self.last_time, self.last_step = time.perf_counter(), start
        self.start_time, self.start_step = self.last_time, start

    def __call__(self, step: int, force: bool = False, **metrics):
        now = time.perf_counter()
        if (not force and now - self.last_time < self.every) or (force and step == self.start_step):
            return  # too soon, or a forced line with nothing done (a finished run resumed)
        since_time, since_step = (self.start_time, self.start_step) if force else (self.last_time, self.last_step)
        rate = (step - since_step) / max(now - since_time, 1e-9)
        self.last_time, self.last_step = now, step
        eta = (self.total - step) / rate if rate > 0 else float("inf")
        shown = " ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in metrics.items())
        self.log(f"{self.unit} {step}/{self.total} | {rate:.1f}/s | ETA {eta / 60:.1f} min | {shown}")


def save_checkpoint(path: str, state: dict) -> None:
    """Write atomically (a temporary file renamed over `path`), so a crash leaves no corrupt checkpoint."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(state, tmp)
    os.replace(tmp, path)


class _DeferredInterrupt:
    """Within the block, the first SIGINT only sets `pending` (main thread only)."""

    def __enter__(self):
        self.pending, self._old = False, None
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.pending:  # second Ctrl-C: stop now
            raise KeyboardInterrupt
        self.pending = True

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def _format_eta(seconds: float) -> str:
    seconds = round(seconds)
    return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def _truncate_metrics(path: Path, step: int) -> None:
    if not path.exists():
        return
    keep = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line)["step"] <= step]
    path.write_text("".join(line + "\n" for line in keep))


# ==================================================================================================
# 2. Geometry utilities: FPS, Chamfer, EMD, medial axis, SDF of a tube (Sec. III-B, IV-A)
# ==================================================================================================
# The band is a tube: the points within radius r of its closed centre-line polyline (particle
# centres in index order), i.e. a union of capsules, one per segment. tube_sdf, the complete cloud
# p-bar and the camera's partial cloud p (section 5) all use this one definition, so they agree to
# rounding. p-bar drops samples lying inside another capsule (inner side of a bend, a crossing), so
# it is the true outer surface and its normals equal the SDF gradient. Medial axis: the centre line
# at 128 equally spaced nodes (Sec. IV-A). CD is PCN's L1 form in metres; EMD is exact (linear
# assignment); FPS is the paper's iterative farthest point sampling (Sec. IV-A).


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


def _as_radius(r):
    r = float(r)
    if not (np.isfinite(r) and r > 0.0):
        raise ValueError(f"tube radius r must be a positive finite number, got {r}")
    return r


# ------------------------------------------------------------------------- sampling and metrics
def farthest_point_sampling(points, n, start=0):
    """Indices (n,) of iterative farthest point sampling of points (M, 3), from index `start`.

    Deterministic: ties go to the lowest index. If M < n, the FPS order of all M points is repeated
    cyclically to length n (every point appears, none is invented)."""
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
    tmp, q_m2 = np.empty_like(d), -2.0 * q  # scaling by -2 is exact: the same bits as -2 (q . q_i)
    for k in range(1, n):
        i = int(d.argmax())
        idx[k] = i
        np.dot(q_m2, q[i], out=tmp)
        tmp += sq
        tmp += sq[i]
        np.minimum(d, tmp, out=d)
    return idx


def chamfer_distance(a, b):
    """PCN's CD (L1 form): (mean_a min_b |a-b| + mean_b min_a |a-b|) / 2, in metres."""
    a, b = _as_points("a", a), _as_points("b", b)
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def earth_movers_distance(a, b):
    """Exact EMD of equal-size sets: mean Euclidean distance under the optimal 1-1 matching."""
    a, b = _as_points("a", a), _as_points("b", b)
    if len(a) != len(b):
        raise ValueError(f"EMD needs equal-size sets, got {len(a)} and {len(b)} points")
    # imported on use: scipy.optimize is slow to import and only EMD needs it
    from scipy.optimize import linear_sum_assignment

    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)  # (N, N)
    return cost[linear_sum_assignment(cost)].mean()


# ------------------------------------------------------------------------------ the tube itself
def resample_closed_polyline(centres, m):
    """m points equally spaced by arc length along the closed loop, starting at centres[0]."""
    c = _as_points("centres", centres, min_rows=3)
    closed = np.vstack([c, c[:1]])  # (n + 1, 3)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    s_new = np.arange(m) * (s[-1] / m)
    return np.stack([np.interp(s_new, s, closed[:, j]) for j in range(3)], axis=1)  # (m, 3)


def medial_axis(centres, n_nodes: int):
    """The band's medial axis: its centre line at n_nodes equally spaced nodes (Sec. IV-A)."""
    if int(n_nodes) < 1:
        raise ValueError(f"n_nodes must be >= 1, got {n_nodes}")
    return resample_closed_polyline(centres, n_nodes)


def _segments(c):
    """Start points A (S, 3), vectors AB (S, 3) and squared lengths (S,) of the closed loop."""
    ab = np.roll(c, -1, axis=0) - c
    return c, ab, np.einsum("ij,ij->i", ab, ab)


def tube_sdf(points, centerline, radius):
    """Exact SDF (Q,) of the tube: distance to the closed polyline minus radius (< 0 inside).

    The distance to the nearest segment is recomputed directly, so it is exact on the surface."""
    p, c = _as_points("points", points, min_rows=0), _as_points("centerline", centerline, min_rows=3)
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
    """p-bar: points (n_points, 3) uniform by area on the outer tube surface and their outward
    unit normals (n_points, 3), drawn on segment cylinders and node spheres; candidates inside
    another piece (tube_sdf < -1 nm) are dropped and redrawn."""
    c, r, n_points = _as_points("centres", centres, min_rows=3), _as_radius(r), int(n_points)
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
    """Index distance along a closed ring of n particles (ints or integer arrays)."""
    d = abs(i - j) % n
    return np.minimum(d, n - d) if isinstance(d, np.ndarray) else min(d, n - d)  # ints: the callbacks'


@lru_cache(maxsize=8)
def non_adjacent_segment_pairs(n: int) -> np.ndarray:
    """(n, n) bool: segments a < b of a closed polyline of n that share no end."""
    a, b = np.indices((n, n))
    return (a < b) & (cyclic_distance(a, b, n) > 1)


def segment_intersections(xy: np.ndarray, pairs=None):
    """All self-intersections (a, b, ta, tb) of the closed polyline xy (n, 2) in x-y: segment
    (a, a+1) meets (b, b+1) at parameters ta, tb in [0, 1), a < b, the segments not adjacent;
    only among the candidate segment pairs `pairs` (2, m) if given."""
    p, d = xy, np.concatenate([xy[1:], xy[:1]]) - xy  # segment starts (n, 2) and directions (n, 2)
    if pairs is None:  # candidates: the pairs whose bounding boxes meet
        lo, hi = (np.minimum(p, p + d) - 1e-12).T, (np.maximum(p, p + d) + 1e-12).T  # (2, n) each
        pairs = np.nonzero(non_adjacent_segment_pairs(len(xy)) & (lo[0][:, None] <= hi[0]) & (lo[0] <= hi[0][:, None])
                           & (lo[1][:, None] <= hi[1]) & (lo[1] <= hi[1][:, None]))  # in row order, as triu's
    else:
        pairs = np.sort(pairs, axis=0)  # (2, m), a <= b
        pairs = pairs[:, non_adjacent_segment_pairs(len(xy))[pairs[0], pairs[1]]]
    a, b = pairs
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
# 3. The 2.5D elastic-band simulator (Sec. IV-A)
# ==================================================================================================
# The paper uses IsaacSim; here a band is a closed ring of pymunk circles in the table plane, stiff
# springs to neighbours (stretch), weaker ones to second neighbours (bending); README, Deviations.
# pymunk moves x-y only; heights are derived each physics step, never integrated: a particle rests
# on its support (table, top of an obstacle it is HIGH over, the particle it crosses), follows the
# gripper if held, and hangs no lower than a "tent" falling off at `tent_slope` from raised ones.
# A particle whose bottom clears an obstacle's top is HIGH for it (its shape filter stops the
# collision) and turns LOW only once clear of it in x-y: re-enabled mid-overlap, a contact would pop
# it through walls. A rounded rim (the cylinder's lead-in) tips off a particle whose centre passed it.
# Jaws pressed below a top pull the particle they hold off it alike: a clamped band goes with them.
# Band pairs (chain neighbours excepted) are decided once, at first contact, in pymunk's `begin`:
#   rule 1: absent rules 2-4, a new crossing (lifted over) needs a height gap >= `crossing_gap` d_CSD;
#   rule 2: a pair next to an existing crossing entry inherits its over/under, unless its heights say
#           the opposite by rule 1's gap (a strand on the table would be put over a lifted one and
#           jump up onto it): then it collides;
#   rule 3: ... unless neighbouring entries disagree (a real twist): it collides, so no self-undoing;
#   rule 4: a pair inside the jaws and their tent never crosses: no crossing vanishes in the grasp; nor
#           does a pair < MIN_LOOP apart along the band: so short a loop has inner particles that are
#           chain neighbours of the crossing's, which never collide, so nothing holds it open and it
#           untwists by itself (an R-I move, T +- 1); a curl of segments < MIN_LOOP - 1 apart is a
#           sharp bend, not a crossing (no entry can hold one);
#   rule 5: else the pair collides until pymunk's `separate`, where its crossing entry is dropped,
#           unless an intersection's order still rests on it (stretched strands crossing between
#           their particles, the pairs beside them too short to hold one): it lingers until none does;
#   rule 6: T = the sum of crossing signs, over/under from the table; it changes only by a jaw event
#           (section 4): any other change, or an intersection with no entry, ends the episode.
# Opposite-sign crossings (R-II) need no code: they slide together and their entries merge.
# Sign: with tangents in particle-index order, sign((t_over x t_under) . z); +180 degrees yaw adds +1.

BAND, CATEGORY_BITS = 1, 15  # shape-filter bit of band particles; obstacle height classes < 15
MIN_LOOP = 5  # rule 4: band pairs fewer particles apart than this never cross
# The segment pairs (i + da, j + db), da, db in -2..1, whose `_segment_order` reads entry (i, j). (2, 16)
NEIGHBOUR_SEGMENTS = np.stack([np.repeat(np.arange(-2, 2), 4), np.tile(np.arange(-2, 2), 4)])


@dataclass(frozen=True)
class BandType:
    """A circular band: inside diameter d_ID and cross-section diameter d_CSD [m] (Sec. IV-A)."""

    d_id: float
    d_csd: float

    def __post_init__(self):
        if not (0.06 - 1e-9 <= self.d_id <= 0.14 + 1e-9 and 0.01 - 1e-9 <= self.d_csd <= 0.03 + 1e-9):
            raise ValueError(f"unknown band size d_ID={self.d_id} m, d_CSD={self.d_csd} m: the paper's test set "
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
    rounded_rim: bool = False  # a resting particle whose centre passes the top's edge rolls off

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
        return footprint_distances(xy, Footprints.of([self]))[:, 0]


@dataclass(frozen=True)
class Footprints:
    """The x-y footprints of k obstacles as arrays, for one vectorised distance per physics step."""

    center: np.ndarray  # (k, 2)
    radius: np.ndarray  # (k,) cylinders
    half_size: np.ndarray  # (k, 2) boxes
    is_cylinder: np.ndarray  # (k,) bool
    kinds: frozenset  # which formulas a distance needs

    @classmethod
    def of(cls, obstacles) -> Footprints:
        column = lambda field, dtype=float: np.array([getattr(o, field) for o in obstacles], dtype=dtype)
        return cls(column("center").reshape(-1, 2), column("radius"), column("half_size").reshape(-1, 2),
                   column("kind", str) == "cylinder", frozenset(o.kind for o in obstacles))


def footprint_distances(xy: np.ndarray, f: Footprints) -> np.ndarray:
    """Signed x-y distance (n, k) from points xy (n, 2) to each footprint (negative inside)."""
    d = xy[:, None, :] - f.center[None]  # (n, k, 2)
    if "box" not in f.kinds:  # poles only (or nothing)
        return np.sqrt((d * d).sum(axis=2)) - f.radius
    q = np.abs(d) - f.half_size
    box = np.sqrt((np.maximum(q, 0.0) ** 2).sum(axis=2)) + np.minimum(q.max(axis=2), 0.0)
    return np.where(f.is_cylinder, np.sqrt((d * d).sum(axis=2)) - f.radius, box) if "cylinder" in f.kinds else box


def particle_count(band: BandType, cfg: Config, r_min_obstacle: float = 0.01) -> int:
    """Particles on the ring so that at 2x stretch neither a thin pole nor a strand slips between
    two neighbours: 2 L0 / n <= min(2.5 r, r + R_min)."""
    spacing = min(cfg.spacing_max_csd * band.r, band.r + cfg.spacing_pole_clear * r_min_obstacle)
    return math.ceil(2 * band.rest_length / spacing)


def circle_centres(band: BandType, n: int, center=(0.0, 0.0)) -> np.ndarray:
    """The band's rest shape: n centres (n, 2) on the circle of diameter d_ID + d_CSD."""
    u = 2 * np.pi * np.arange(n) / n
    return np.asarray(center) + (band.d_id + band.d_csd) / 2 * np.stack([np.cos(u), np.sin(u)], 1)


def looped_centres(n: int, half_gap: float, lobe_radius: float, half_twists: int) -> np.ndarray:
    """Centres (n, 3) of a band looped around poles at (+-half_gap, 0), its strands between them
    twisted `half_twists` half turns about x; the heights only decide over/under, so
    `BandSim(..., centres=...)` starts with T = half_twists."""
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

    `centres` (n, 2) or (n, 3) places the band (default: its rest circle at the origin); a third
    column's heights decide over/under of pairs overlapping at the start (twisted starts).
    `step()` runs one control step (`substeps` physics steps). Raises ValueError for a start with a
    particle inside an obstacle or a crossing without over/under.
    """

    def __init__(self, band: BandType, obstacles=(), cfg: Config = None, centres=None, n=None):
        self.cfg = cfg = cfg or Config()
        self.band, self.obstacles = band, tuple(obstacles)
        r_min = min([o.radius for o in self.obstacles if o.kind == "cylinder"] + [0.01])
        self.n = n or (len(centres) if centres is not None else particle_count(band, cfg, r_min))
        self.r = band.r
        if centres is None:
            centres = circle_centres(band, self.n)
        centres = np.asarray(centres, dtype=float)
        if centres.shape not in ((self.n, 2), (self.n, 3)) or not np.isfinite(centres).all():
            raise ValueError(f"centres must be a finite ({self.n}, 2) or ({self.n}, 3) array, "
                             f"got shape {centres.shape}")
        self.space = space = pymunk.Space()
        space.collision_slop, space.damping = cfg.collision_slop, cfg.space_damping
        self._add_obstacles(space)
        self._add_band(space, centres)
        # Per-particle state of the half dimension.
        self.z = np.full(self.n, self.r)
        self.high = np.zeros((self.n, len(self.class_top)), dtype=bool)  # HIGH per obstacle height class
        self._filter_key, self._filter_high = np.full(self.n, -1), None  # HIGH/LOW the filters show
        self.crossings: dict = {}  # (lo, hi) particle pair -> index of the particle on top
        self._lingering: set = set()  # rule 5: entries kept past `separate` for the crossing they order
        space.on_collision(BAND, BAND, begin=self._band_contact, separate=self._band_separate)
        self.gripper = SimGripper(self)
        self.held = np.zeros(self.n, dtype=bool)
        self.events = 0  # jaw events so far (each changes T by exactly one)
        self.jaw_wait: str | None = None  # why the last jaw event was deferred
        self.peak_speed = math.inf  # the fastest particle during the last control step [m/s]
        self.truncation: str | None = None  # why the episode must end, once it must
        if centres.shape[1] == 3:
            self._record_initial_crossings(centres)
            if len(self.class_top):  # a particle placed on an obstacle's top starts HIGH for it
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

    def _add_obstacles(self, space: pymunk.Space):
        """Static obstacle shapes, one shape-filter bit pair per distinct height (LOW particles collide
        with it), and the per-obstacle arrays the height rules read."""
        heights = sorted({o.z_top for o in self.obstacles})
        if len(heights) > CATEGORY_BITS - 1:
            raise ValueError(f"at most {CATEGORY_BITS - 1} distinct obstacle heights")
        self.obstacle_class = np.array([heights.index(o.z_top) for o in self.obstacles], dtype=int)
        self.class_top = np.array(heights)
        self._class_onehot = (self.obstacle_class[:, None] == np.arange(len(heights))).astype(float)
        self._rounded = np.array([o.rounded_rim for o in self.obstacles], dtype=bool)
        self._any_rounded = bool(self._rounded.any())
        self.footprints = Footprints.of(self.obstacles)
        self._tops = np.array([o.z_top for o in self.obstacles])
        self._obstacle_bits = 0
        for o, c in zip(self.obstacles, self.obstacle_class):
            if o.kind == "cylinder":
                shape = pymunk.Circle(space.static_body, o.radius, tuple(o.center))
            else:
                (hx, hy), (cx, cy) = o.half_size, o.center
                shape = pymunk.Poly(space.static_body, [(cx - hx, cy - hy), (cx + hx, cy - hy),
                                                        (cx + hx, cy + hy), (cx - hx, cy + hy)])
            shape.friction = 0.0
            shape.filter = pymunk.ShapeFilter(categories=1 << (16 + c), mask=1 << (1 + c))
            self._obstacle_bits |= 1 << (16 + c)
            space.add(shape)

    def _add_band(self, space: pymunk.Space, centres: np.ndarray):
        """The band: n particles (massive, no rotation) and the stretch and bend springs."""
        m = self.cfg.particle_mass
        k = m * self.cfg.spring_omega ** 2
        damp = 2 * self.cfg.damping_ratio * math.sqrt(k * m)
        self.bodies, self.shapes = [], []
        self._next = np.r_[1 : self.n, 0]  # index of each particle's successor on the ring
        self._within_two = (cyclic_distance(*np.indices((self.n, self.n)), self.n) <= 2).tolist()  # rules 2-3
        self._buffer = pymunk.batch.Buffer()
        for i in range(self.n):
            body = pymunk.Body(m, float("inf"))
            body.position = tuple(centres[i, :2])
            shape = pymunk.Circle(body, self.r)
            shape.friction, shape.collision_type, shape.idx = 0.0, BAND, i
            self.bodies.append(body)
            self.shapes.append(shape)
            space.add(body, shape)
        rest_radius = self.band.rest_length / (2 * np.pi)
        for offset, stiffness in ((1, k), (2, k * self.cfg.bend_ratio)):
            rest = 2 * rest_radius * math.sin(math.pi * offset / self.n)
            for i in range(self.n):
                spring = pymunk.DampedSpring(self.bodies[i], self.bodies[(i + offset) % self.n],
                                             (0, 0), (0, 0), rest, stiffness, damp * stiffness / k)
                spring.collide_bodies = False  # chain neighbours never self-collide (in C, at no cost)
                space.add(spring)
        self.spring_rest = 2 * rest_radius * math.sin(math.pi / self.n)

    # --- state ------------------------------------------------------------------------------------
    def _read_bodies(self, fields, width: int = 2) -> np.ndarray:
        """The particles' vector `fields` (n, width), read from pymunk in one batch call."""
        self._buffer.clear()
        pymunk.batch.get_space_bodies(self.space, fields, self._buffer)
        return np.frombuffer(self._buffer.float_buf(), dtype=np.float64).reshape(-1, width)[: self.n].copy()

    def xy(self) -> np.ndarray:
        """Particle centres in the table plane (n, 2)."""
        return self._read_bodies(pymunk.batch.BodyFields.POSITION)

    def centres(self) -> np.ndarray:
        """Particle centres with their derived heights (n, 3)."""
        return np.column_stack([self.xy(), self.z])

    def velocities(self) -> np.ndarray:
        """Particle velocities in the table plane (n, 2)."""
        return self._read_bodies(pymunk.batch.BodyFields.VELOCITY)

    def max_speed(self) -> float:
        """The fastest particle's speed now [m/s]."""
        return float(np.sqrt((self.velocities() ** 2).sum(axis=1).max()))

    def at_rest(self, speed: float) -> bool:
        """No particle faster than `speed` [m/s], now or at any physics step of the last control step."""
        return max(self.peak_speed, self.max_speed()) <= speed

    def on_obstacle_top(self) -> np.ndarray:
        """(n,) bool: the particle is supported by an obstacle's top (it is HIGH over it)."""
        return self._floor > self.r + 1e-9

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

    def _in_grasp(self, i: int, j: int) -> bool:
        """Particle j hangs in the tent of the grasp (raised above its resting height) and particle i is
        held, or within `jaw_margin` particles of a held one."""
        held = np.flatnonzero(self.held)
        return bool(len(held) and self.z[j] > self._floor[j] + 1e-4
                    and cyclic_distance(held, i, self.n).min() <= self.cfg.jaw_margin)

    def _inherited_order(self, i: int, j: int):
        """Rules 2-3: the over particle (i, j) inherits from neighbouring entries, None, or "conflict"."""
        votes, near = set(), self._within_two
        for (a, b), over in self.crossings.items():
            under = b if over == a else a
            for p, q in ((i, j), (j, i)):
                if near[over][p] and near[under][q]:
                    votes.add(p)
        if not votes:
            return None
        return votes.pop() if len(votes) == 1 else "conflict"

    def _band_contact(self, arbiter, space, data):
        """pymunk `begin`: at first contact, whether a band pair crosses or collides (rules 1-4)."""
        a, b = arbiter.shapes
        i, j = sorted((a.idx, b.idx))
        if (i, j) in self.crossings:
            self._lingering.discard((i, j))  # in contact again: `separate` decides it afresh
            arbiter.process_collision = False
            return
        jaws = self._in_grasp(i, j) or self._in_grasp(j, i)
        if jaws or cyclic_distance(i, j, self.n) < MIN_LOOP:  # rule 4
            return
        order = self._inherited_order(i, j)
        if order == "conflict":  # rule 3: equal-sign crossings meet and collide
            return
        gap = self.cfg.crossing_gap * self.band.d_csd
        if order is not None and self.z[i + j - order] - self.z[order] >= gap:  # rule 2: refuted
            return
        if order is None and abs(self.z[i] - self.z[j]) >= gap:
            order = i if self.z[i] > self.z[j] else j  # rule 1: arrived above with a height gap
        if order is not None:
            self.crossings[(i, j)] = order
            arbiter.process_collision = False

    def _band_separate(self, arbiter, space, data):
        a, b = arbiter.shapes
        key = tuple(sorted((a.idx, b.idx)))
        if key not in self.crossings:
            return
        if self._needed(key, self.xy()):
            self._lingering.add(key)  # rule 5: its strands still cross between the particles
        else:
            del self.crossings[key]  # rule 5

    def _needed(self, key, xy) -> bool:
        """Entry `key` decides an intersection of the diagram: without it, that one's order changes.
        Only intersections of segments next to its particles consult it (`_segment_order`)."""
        rest = {k: v for k, v in self.crossings.items() if k != key}
        pairs = (np.array(key)[:, None] + NEIGHBOUR_SEGMENTS) % self.n  # (2, 16)
        return any(self._segment_order(sa, sb, rest) != self._segment_order(sa, sb, self.crossings)
                   for sa, sb in zip(*self._diagram_intersections(xy, pairs)))

    def _drop_lingering(self, xy):
        """Rule 5: a lingering entry goes once no intersection's order rests on it."""
        for key in list(self._lingering):
            if key not in self.crossings or not self._needed(key, xy):
                self.crossings.pop(key, None)
                self._lingering.discard(key)

    # --- heights ----------------------------------------------------------------------------------
    def _segment_lengths(self, xy: np.ndarray) -> np.ndarray:
        """Length of each spring i -> i+1 (n,)."""
        d = xy[self._next] - xy
        return np.sqrt((d * d).sum(axis=1))

    def _arc_from(self, s: np.ndarray, length: float, sources: np.ndarray) -> np.ndarray:
        """Arc-length distance along the ring from every particle to each source (n, n_sources), given
        the particles' arc positions s (n,) and the ring's length."""
        d = np.abs(s[:, None] - s[None, sources])
        d = np.minimum(d, length - d)
        d[sources, np.arange(len(sources))] = np.inf  # a particle does not tent itself
        return d

    def _obstacle_overlap(self, xy: np.ndarray) -> np.ndarray:
        """(n, n_obstacles): particle overlaps the obstacle's footprint in x-y."""
        return footprint_distances(xy, self.footprints) < self.r

    def _update_heights(self, xy: np.ndarray, seg: np.ndarray):
        """Derive z for every particle (support, held, tent) and update HIGH/LOW."""
        distance = footprint_distances(xy, self.footprints)  # (n, n_obstacles)
        overlap = distance < self.r
        if self._any_rounded:
            # A rounded rim holds no particle whose centre passed its edge: LOW with its centre
            # outside, the re-enabled contact pushes it outward, never through (README, Deviations).
            overlap &= ~(self._rounded[None, :] & (distance > 0.0))
        held, held_z = self.held, self.gripper.held_heights()
        if held.any() and self.obstacles:
            # Jaws pressed below a top pull the particle they hold off it once its centre has passed
            # the edge (a clamped band goes where the jaws go); LOW, the contact pushes it outward.
            pressed = (held_z - self.r)[:, None] < self._tops[None, :]
            overlap[held] &= ~(pressed & (distance[held] > 0.0))
        floor = np.full(self.n, self.r)  # resting on the table
        if self.obstacles:
            high_over = overlap & self.high[:, self.obstacle_class]  # HIGH over an obstacle
            floor = np.maximum(np.where(high_over, self._tops, 0.0).max(axis=1) + self.r, self.r)
        self._floor = floor
        pairs = np.array([(over, b if over == a else a) for (a, b), over in self.crossings.items()],
                         dtype=int).reshape(-1, 2)
        o, u = pairs[:, 0], pairs[:, 1]  # over and under particle of each entry
        gap = np.sqrt(np.maximum((2 * self.r) ** 2 - ((xy[o] - xy[u]) ** 2).sum(1), 0))
        s = np.zeros(self.n)  # arc position of each particle (n,)
        np.cumsum(seg[:-1], out=s[1:])
        length, lifted = seg.sum(), floor + 1e-9
        z = floor.copy()
        for _ in range(self.cfg.height_iters if len(pairs) else 1):  # stacks need a few passes
            support = floor.copy()
            if len(pairs):
                np.maximum.at(support, o, z[u] + gap)  # sphere resting on sphere
            held_at = np.maximum(held_z, support[held])  # held, but never below its support
            support[held] = held_at
            raised = np.flatnonzero(support > lifted)  # the tent hangs from raised ones
            if len(raised):
                tent = support[raised][None, :] - self.cfg.tent_slope * self._arc_from(s, length, raised)
                support = np.maximum(support, tent.max(axis=1))
                support[held] = held_at
            if (support == z).all():
                break
            settled = (support[u] == z[u]).all()  # the next pass would stack the same: a fixed point
            z = support
            if settled:
                break
        self.z = z
        # HIGH/LOW with hysteresis, per obstacle height class.
        if len(self.class_top):
            bottom_above = (z - self.r)[:, None] > self.class_top[None, :]
            over_class = (overlap.astype(float) @ self._class_onehot) > 0  # (n, classes)
            self.high = bottom_above | (self.high & over_class)

    def _update_filters(self):
        """Shape filters from HIGH/LOW: a LOW particle collides with that height class."""
        if self._filter_high is not None and (self.high == self._filter_high).all():
            return
        self._filter_high = self.high
        low_bits = (~self.high).astype(np.int64) @ (2 << np.arange(self.high.shape[1], dtype=np.int64))
        for i in np.flatnonzero(low_bits != self._filter_key):
            self.shapes[i].filter = pymunk.ShapeFilter(
                categories=BAND | int(low_bits[i]), mask=BAND | SimGripper.GRIPPER_BIT | self._obstacle_bits)
        self._filter_key = low_bits

    # --- topology: the signed twist count (rule 6) --------------------------------------------------
    def crossing_list(self, xy=None, table=None):
        """The knot diagram's crossings [(a, b, over_segment, sign)], over/under from the crossing
        table; sets `_leak` if an intersection has no entry. Defaults: the current state."""
        xy = self.xy() if xy is None else xy
        table = self.crossings if table is None else table
        a, b = self._diagram_intersections(xy)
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

    def _diagram_intersections(self, xy, pairs=None):
        """Segment pairs (a, b) of the knot diagram (among `pairs` if given): the x-y intersections,
        sharp bends left out."""
        a, b, _, _ = segment_intersections(xy, pairs)
        curl = cyclic_distance(a, b, self.n) < MIN_LOOP - 1  # rule 4: a sharp bend, not a crossing
        return a[~curl], b[~curl]

    def _segment_order(self, sa: int, sb: int, table: dict):
        """The segment on top at the intersection, voted by nearby table entries; None if none."""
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
        self.peak_speed = 0.0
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
        self.gripper.integrate()
        self.space.step(self.cfg.dt)
        state = self._read_bodies(pymunk.batch.BodyFields.POSITION | pymunk.batch.BodyFields.VELOCITY, 4)
        xy, velocity = state[:, :2], state[:, 2:]  # (n, 2) each
        if not np.isfinite(xy).all():
            self.truncation = "nan: the physics produced a non-finite particle position"
            return
        if self._lingering:
            self._drop_lingering(xy)
        self.peak_speed = max(self.peak_speed, float(np.sqrt((velocity * velocity).sum(axis=1).max())))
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
            self.truncation = f"topology: twist changed from {self.twist_count} to {t} without a jaw event"
        self.twist_count, self.gripper.pending_twist_change = t, 0

    # --- jaw events: yaw acts on the band as a discrete half twist (README, Deviations) ------------
    def _nearest_crossing(self, h0: int, h1: int):
        """X, the crossing nearest the jaws between their two strands: (ka, kb, sign, entries) or None."""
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
        """A half twist of sign `direction` at the jaws: T changes by exactly `direction`, or nothing moves.

        Cancel (the nearest crossing X has sign -direction): mirror the lobe from the jaws to X across
        the line from X through its centroid, and drop X. Create: turn the lobe (rooted at its
        narrowest neck, or `twist_spacing` beyond an equal-sign X) 180 degrees about that line, over
        and under swapped inside it, the strands crossing once in a ramp back to the band.
        Returns False, the reason in `jaw_wait`, while a lobe particle rests on the table or an
        obstacle, if the lobe would land inside an obstacle, or if T would not change by `direction`.
        """
        xy = self.xy()
        plan = self._plan_lobe(xy, direction)
        if isinstance(plan, str):
            return self._defer(plan)
        new, lobe, ramp, reason = self._turned_positions(xy, plan)
        if reason is None:
            reason = self._landing_problem(new, lobe)
        if reason is not None:
            return self._defer(reason)
        table = self._turned_table(new, plan, lobe, ramp, direction)
        # The contract (rule 6): an event changes T by exactly `direction`, or it waits.
        before = sum(c[3] for c in self.crossing_list())
        after = sum(c[3] for c in self.crossing_list(new, table))
        if self._leak or after != before + direction:
            self._leak = False
            return self._defer("the turn would not change T by exactly one half twist")
        for i in np.unique(lobe):
            self.bodies[i].position = tuple(new[i])
            self.bodies[i].velocity = (0.0, 0.0)
            # Re-adding the shape drops its contacts, so `begin` decides each afresh against the new table.
            self.space.remove(self.shapes[i])
            self.space.add(self.shapes[i])
        self.crossings = table
        self._lingering = {key for key in self._lingering if key in table}  # dropped with their entries
        self.gripper.repin()
        self.events += 1
        self.jaw_wait = None
        return True

    def _strands(self):
        """Particle k along strand A (leaving the jaws with the index) and strand B (against it), and the
        ends h0, h1 of the held run: A(k) = h1 + k, B(k) = h0 - k."""
        h0 = int(np.flatnonzero(self.held & ~np.roll(self.held, 1))[0])
        h1 = int((h0 + self.held.sum() - 1) % self.n)
        return (lambda k: (h1 + k) % self.n), (lambda k: (h0 - k) % self.n), h0, h1

    def _plan_lobe(self, xy: np.ndarray, direction: int):
        """Which lobe turns: dict(cancel, lobe_a, lobe_b, axis_end, group, lobe), or why none can."""
        A, B, h0, h1 = self._strands()
        x = self._nearest_crossing(h0, h1)
        cancel = x is not None and x[2] == -direction
        free = (self.n - int(self.held.sum())) // 2 - self.cfg.ramp_particles - 2
        group = ()
        if cancel:
            ka, kb, _, group = x
            lobe_a, lobe_b = range(1, ka + 1), range(1, kb + 1)
        elif x is not None:
            # X has this turn's sign: the new crossing goes `twist_spacing` beyond X, so rule 3 keeps both.
            k = max(x[0], x[1]) + self.cfg.twist_spacing
            if k > free:
                return "no room: the twist's second crossing would pass the band's middle"
            lobe_a = lobe_b = range(1, k + 1)
        else:
            sep = lambda k: np.linalg.norm(xy[A(k)] - xy[B(k)])
            first = self.cfg.jaw_margin + 1  # root at the lobe's narrowest neck past the jaws
            k = min(range(first, max(first, min(self.cfg.lobe_particles, free)) + 1), key=sep)
            if k > free:
                return "no room: the band is too short for a lobe beside the jaws"
            lobe_a = lobe_b = range(1, k + 1)
        axis_end = (xy[A(len(lobe_a))] + xy[B(len(lobe_b))]) / 2
        lobe = np.array([A(k) for k in lobe_a] + [B(k) for k in lobe_b] + list(np.flatnonzero(self.held)))
        return {"cancel": cancel, "lobe_a": lobe_a, "lobe_b": lobe_b, "axis_end": axis_end, "group": group,
                "lobe": lobe, "free": free}

    def _turned_positions(self, xy: np.ndarray, plan: dict):
        """The band after the turn (new (n, 2), moved lobe, ramp particles), or a reason it waits."""
        A, B, _, _ = self._strands()
        cancel, lobe_a, lobe_b, lobe = plan["cancel"], plan["lobe_a"], plan["lobe_b"], plan["lobe"]
        # Axis from X (or the root) through the centroid: around a pole, its centre; the lobe stays outside.
        g = xy[lobe].mean(axis=0)
        u = plan["axis_end"] - g
        if np.linalg.norm(u) < 1e-6:
            return None, lobe, [], "no turn axis: the lobe's centroid is at its root"
        u = u / np.linalg.norm(u)
        new = xy.copy()
        rel = xy[lobe] - g
        new[lobe] = g + 2 * (rel @ u)[:, None] * u - rel  # mirror across the axis (n_lobe, 2)
        w = np.array([-u[1], u[0]])  # unit normal of the axis
        k = len(lobe_a)
        # Ramp long enough that its springs stay below 1.5x rest across the lobe's width.
        width = np.linalg.norm(xy[A(k)] - xy[B(k)])
        R = max(self.cfg.ramp_particles, math.ceil(width / (1.5 * self.spring_rest)) - 1)
        if not cancel and k + R + 1 > plan["free"] + self.cfg.ramp_particles:
            return None, lobe, [], "no room: the ramp back to the band would pass the band's middle"
        ramp = ([A(k + m) for m in range(R + 2)], [B(k + m) for m in range(R + 2)])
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
            lobe = np.concatenate([lobe, *ramp])
        return new, lobe, ramp, None

    def _landing_problem(self, new: np.ndarray, lobe: np.ndarray) -> str | None:
        """Why the turned lobe may not land (resting particles, an obstacle in the way), or None."""
        moved = np.unique(lobe)
        resting = moved[~self.held[moved] & (self.z[moved] <= self._floor[moved] + 1e-4)]
        if len(resting):  # the rest of the band never jumps: only a lifted lobe turns
            return f"{len(resting)} particle(s) of the lobe still rest on the table or an obstacle: lift it higher"
        # A moved LOW particle may not land inside an obstacle (deeper than r/2: resting contact is fine).
        for o, c in zip(self.obstacles, self.obstacle_class):
            inside = o.footprint_distance(new[lobe]) < 0.5 * self.r
            if (inside & ~self.high[lobe, c]).any():
                return "the turned lobe would land inside an obstacle"
        return None

    def _turned_table(self, new: np.ndarray, plan: dict, lobe: np.ndarray, ramp, direction: int) -> dict:
        """The crossing table after the turn: cancel drops X's entries; create swaps over/under inside
        the lobe, drops entries straddling its root and enters the ramp's crossing."""
        table = dict(self.crossings)
        if plan["cancel"]:
            for key in plan["group"]:
                table.pop(key, None)
            return table
        A, B, _, _ = self._strands()
        k, (ramp_a, ramp_b) = len(plan["lobe_a"]), ramp
        R = len(ramp_a) - 2
        turned = {int(i) for i in lobe[: len(plan["lobe_a"]) + len(plan["lobe_b"]) + int(self.held.sum())]}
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
        return table

    def _defer(self, reason: str) -> bool:
        self.jaw_wait = reason
        return False


# ==================================================================================================
# 4. The Panda velocity interface (Sec. III-C "Action", Sec. IV-B)
# ==================================================================================================
# The paper's policy sends a_t = (v in R^3, w in R^3, gripper in {0, 1}) at 10 Hz to a 1 kHz
# Cartesian impedance controller. One interface, two backends:
#   SimGripper        kinematic jaws in BandSim: the pose integrates the clamped twist (speed limits,
#                     workspace box, outside obstacles); closing pins the particles in the jaws with
#                     force-limited pivots. Pitch and roll change only held heights; yaw acts by jaw
#                     events, one per 180 degrees since the grasp (README, Deviations), each waiting
#                     until the lobe is lifted (`yaw_status` says why), dropped if the jaws open first.
#   RealRobotAdapter  the same clamps over user callables, a zero-velocity watchdog, 10 Hz rate control.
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


def half_turns(yaw: float, tol: float = math.radians(2.0)) -> int:
    """Signed count of completed 180-degree turns in `yaw` [rad]; `tol` short of one counts."""
    return int(math.copysign(math.floor((abs(yaw) + tol) / math.pi), yaw))


class SimGripper(VelocityInterface):
    """The simulated backend: a kinematic parallel-jaw gripper in a BandSim."""

    GRIPPER_BIT = 1 << 15

    def __init__(self, sim: BandSim, position=(0.0, 0.0, 0.1)):
        self.sim, self.cfg = sim, sim.cfg
        self.position, self.rotation, self.closed = np.array(position, dtype=float), Rotation.identity(), False
        self.v, self.w, self._spin = np.zeros(3), np.zeros(3), None
        self._velocity, self._mask = (0.0, 0.0), 0  # what pymunk holds, so as to set only changes
        self._workspace = np.array(self.cfg.workspace_lo), np.array(self.cfg.workspace_hi)
        self.body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.body.position = tuple(self.position[:2])
        self.shape = pymunk.Circle(self.body, self.cfg.gripper_radius)
        self.shape.filter = pymunk.ShapeFilter(categories=self.GRIPPER_BIT, mask=0)
        sim.space.add(self.body, self.shape)
        self.pins, self.pending_passages, self.pending_twist_change = [], [], 0
        self.offsets = np.zeros((0, 3))  # held particles' offsets from the tip at the grasp
        self.grasp_rotation, self.yaw_since_grasp, self._tilt = Rotation.identity(), 0.0, None
        self.yaw_status: str | None = None  # this control step's word on the yaw (info["yaw"])

    # --- VelocityInterface --------------------------------------------------------------------------
    def command(self, v, w, close: bool) -> None:
        self.v, self.w = clamp_twist(v, w, self.cfg)
        self._spin = Rotation.from_rotvec(self.w * self.cfg.dt) if self.w.any() else None  # a step's turn
        self.yaw_status = self.yaw_status if self.pending_passages else None
        if bool(close) != self.closed:
            self.grasp() if close else self.release()

    def proprio(self) -> np.ndarray:
        return np.concatenate([self.position, self.rotation.as_quat(), self.v, self.w,
                               [float(self.closed)]]).astype(np.float32)

    # --- kinematics ---------------------------------------------------------------------------------
    def integrate(self):
        """Advance the pose by the clamped twist for one physics step."""
        dt = self.cfg.dt
        target = self.stop_at_obstacles(np.clip(self.position + self.v * dt, *self._workspace))
        velocity = tuple((target[:2] - self.position[:2]) / dt)
        if velocity != self._velocity:  # pymunk's setter is the costly part
            self.body.velocity = self._velocity = velocity
        self.position = target
        if self._spin is not None:
            self.rotation = self._spin * self.rotation
            self._tilt = None  # pitch/roll since the grasp changed: recompute on demand
        if self.closed and self.w[2]:
            before = self.yaw_since_grasp
            self.yaw_since_grasp += self.w[2] * dt
            k0, k1 = half_turns(before), half_turns(self.yaw_since_grasp)
            for passage in [1] * max(k1 - k0, 0) + [-1] * max(k0 - k1, 0):
                if self.pending_passages and self.pending_passages[-1] == -passage:
                    self.pending_passages.pop()  # turned back before the event could run
                else:
                    self.pending_passages.append(passage)
        # Open jaws lowered below r/2 push the band like a finger; otherwise they straddle it or hold it.
        mask = BAND if (self.position[2] < 0.5 * self.sim.r and not self.closed) else 0
        if self._mask != mask:
            self.shape.filter = pymunk.ShapeFilter(categories=self.GRIPPER_BIT, mask=mask)
            self._mask = mask

    def obstacle_depths(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How deep the jaws at tip p (3,) are in each obstacle: (into its footprint, below its top),
        each (k,) and positive only inside; the closed jaws reach r beyond the tip."""
        reach = self.sim.r if self.closed else 0.0
        into = self.cfg.gripper_radius + reach - footprint_distances(p[None, :2], self.sim.footprints)[0]
        return into, self.below_tops(p)

    def below_tops(self, p: np.ndarray) -> np.ndarray:
        """How far the jaws at tip p (3,) reach below each obstacle's top (k,)."""
        return self.sim._tops - (p[2] - (self.sim.r if self.closed else 0.0))

    def stop_at_obstacles(self, target: np.ndarray) -> np.ndarray:
        """The jaws stop on an obstacle's top or at its side, never move into it below its top: the
        commanded move, else it stopped in z, else in x-y, else none (so never faster than v_max)."""
        here, eps = self.position, 1e-12
        if not (self.below_tops(target) > eps).any():
            return target  # above every top: no footprint to measure
        into, below = self.obstacle_depths(target)
        if not ((into > eps) & (below > eps)).any():
            return target
        into_now, below_now = self.obstacle_depths(here)
        z_top = np.max(self.sim._tops[into > eps]) + (self.sim.r if self.closed else 0.0)
        for p in (np.r_[target[:2], max(target[2], min(z_top, here[2]))], np.r_[here[:2], target[2]]):
            into, below = self.obstacle_depths(p)
            clear = (into <= eps) | (below <= eps)  # outside the footprint or above the top
            if (clear | ((into <= into_now + eps) & (below <= below_now + eps))).all():
                return p  # clear of every obstacle, or (stuck in one) no deeper in any
        return here.copy()

    def after_physics_step(self):
        """Run one pending jaw event, if the held particles clear every obstacle; else say why not."""
        if not self.pending_passages:
            return
        tops = [o.z_top for o in self.sim.obstacles] or [0.0]
        if not self.sim.held.any():
            self.yaw_status = "waiting: no particle between the jaws"
        elif (self.sim.z[self.sim.held] - self.sim.r).min() <= max(tops):
            self.yaw_status = "waiting: the held particles are not above every obstacle's top"
        elif self.sim.jaw_event(self.pending_passages[0]):
            self.pending_twist_change += self.pending_passages.pop(0)
            self.yaw_status = "turned" if not self.pending_passages else self.yaw_status
        else:
            self.yaw_status = f"waiting: {self.sim.jaw_wait}"

    def held_heights(self) -> np.ndarray:
        """Held particles' heights: the tip's plus offsets tilted by pitch and roll since the grasp."""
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
        self.grasp_rotation, self.yaw_since_grasp, self._tilt, self.pending_passages = self.rotation, 0.0, None, []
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
            pin.max_force, pin.collide_bodies = self.cfg.grasp_max_force, False
            sim.space.add(pin)
            self.pins.append(pin)

    def release(self):
        """Open the jaws: unpin everything; a half turn that has not run is dropped, and said so."""
        if self.pending_passages:
            self.yaw_status = (f"dropped: {len(self.pending_passages)} half turn(s) had not run when "
                               f"the jaws opened ({self.yaw_status or 'waiting'})")
        self.closed = False
        for pin in self.pins:
            self.sim.space.remove(pin)
        self.pins, self.pending_passages, self.offsets = [], [], np.zeros((0, 3))
        self.sim.held = np.zeros(self.sim.n, dtype=bool)


class RealRobotAdapter(VelocityInterface):
    """The real-robot backend over user-supplied callables; no robot library is imported.

    send_twist(v (3,), w (3,), close: bool) forwards a command to the robot's Cartesian controller;
    read_state() -> (x_ee (3), q_ee (4), xdot_ee (3), w_ee (3), s_gripper). Commands are clamped
    like the simulator's; `tick()` keeps the 10 Hz loop and commands zero velocity if no action
    arrived within `watchdog_s`.
    """

    def __init__(self, send_twist: Callable, read_state: Callable, cfg: Config = None,
                 clock: Callable = time.monotonic, sleep: Callable = time.sleep):
        self.cfg = cfg or Config()
        self.send_twist, self.read_state, self.clock, self.sleep = send_twist, read_state, clock, sleep
        self.last_command = self.clock()
        self.next_tick = self.last_command + 1.0 / self.cfg.control_hz
        self.closed, self.watchdog_fired = False, 0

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
# A pinhole depth camera above and in front of the table (the paper's table-mounted RGB-D camera),
# by default at (0, -0.45, 0.55) m looking at the origin with a 32 degree vertical field of view.
# It ray-casts (README, Deviations: Camera): each pixel ray meets the band's capsules (only pixels in
# a capsule's screen box are tested) and the solid obstacles exactly, and the nearest hit wins, so
# the image is hole-free and all occlusions follow. The table is not an occluder (no band lies below
# it outside the groove channel). Segmentation is given, as SAM2 gives it (Sec. IV-B): band pixels
# become points exactly on the tube surface. p = FPS to N_p (Sec. IV-A). Fewer band pixels than
# N_p: the FPS order repeats; none: p is all zeros. Nothing is taken from the privileged complete cloud.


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
        self.forward, self.right = fwd / np.linalg.norm(fwd), right / np.linalg.norm(right)
        self.down = np.cross(self.forward, self.right)
        self.focal = 0.5 * self.height / np.tan(np.radians(cfg.cam_fov_y_deg) / 2.0)  # pixels
        self.cx, self.cy = 0.5 * self.width, 0.5 * self.height
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        d = (self.forward + ((u.ravel() + 0.5 - self.cx) / self.focal)[:, None] * self.right
             + ((v.ravel() + 0.5 - self.cy) / self.focal)[:, None] * self.down)  # (H*W, 3) ray directions, raster order
        self.rays = d / np.linalg.norm(d, axis=1, keepdims=True)

    # ------------------------------------------------------------------------------- geometry
    def _band_hits(self, c, r):
        """Nearest ray hit of the tube per covered pixel: pixel ids (K,) ascending, ranges (K,)."""
        a, ab, l2 = _segments(c)
        s = len(c)
        # A capsule's screen box = the union of its end spheres' exact boxes (projection keeps hulls).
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
        # Ray-capsule entry: the cylinder clipped to the segment, or the start sphere (= previous end cap).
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
        """Visible band pixels back-projected to 3D (M, 3), in raster order, and their pixel ids (M,)."""
        pix, t = self._band_hits(_as_points("centres", centres, min_rows=3), _as_radius(r))
        seen = t < self._obstacle_ranges(pix, list(obstacles))
        pix, t = pix[seen], t[seen]
        return self.origin + t[:, None] * self.rays[pix], pix

    def observe(self, centres, r, obstacles=(), n_points=None, return_visible_count=False):
        """Partial cloud p (n_points, 3): visible band surface, FPS-downsampled (Sec. IV-A).
        With return_visible_count, also the number of visible band pixels (0: p is all zeros)."""
        n_points = self.cfg.n_points if n_points is None else int(n_points)
        if n_points < 1:
            raise ValueError(f"n_points must be >= 1, got {n_points}")
        pts, _ = self.visible_points(centres, r, obstacles)
        m = len(pts)
        out = self.downsample(pts, n_points) if m else np.zeros((n_points, 3))
        return (out, m) if return_visible_count else out

    def downsample(self, pts, n_points):
        """FPS of points (M >= 1, 3) to (n_points, 3)."""
        return pts[farthest_point_sampling(pts, n_points)]



# ==================================================================================================
# 6. Tasks: sealing, installation, disentanglement as gymnasium environments (Sec. IV-A)
# ==================================================================================================
# Small-scale versions of the paper's three simulated tasks (README, "The simulator and the tasks"). The policy sees
# s = (s^p, p): the 14-D proprioception and the partial cloud of N_p points. Actions are the paper's
# subspace of a_t = (v, w, gripper), scaled to [-1, 1]; grip > 0 closes the jaws:
#   sealing          (v_x, v_y, v_z, grip)            in R^4
#   installation     (v_x, v_z, w_y, grip)            in R^4 (the jaws close along y)
#   disentanglement  (v_x, v_y, v_z, w_z, grip)       in R^5
# Success is one predicate per task read from the simulator's state, not CD <= delta (a cloud cannot
# tell a +k from a -k twist: README, Deviations); it also needs the jaws open, nothing held and the
# band at rest, so that a success lasts. The reward is Eq. (5) with that indicator; success ends the
# episode; a guard (NaN, over-stretch, topology) ends it as a failure that charges its CD for every
# step left, so that breaking the band never pays (README, "The simulator and the tasks"). Sealing's start (`seal_arc`) and installation's rounded rim deviate: README, Deviations.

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
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode, self.camera = render_mode, DepthCamera(cfg)
        bound = np.float32(1.0)  # metres: every cloud point lies well inside +-1 m
        self.observation_space = spaces.Dict({
            "proprio": spaces.Box(-2.0, 2.0, (PROPRIO_DIM,), np.float32),  # m, unit quat, m/s, rad/s
            "points": spaces.Box(-bound, bound, (cfg.n_points, 3), np.float32)})
        self.action_space = spaces.Box(-1.0, 1.0, (len(self.action_names),), np.float32)
        self.sim: BandSim | None = None
        self.ended: str | None = None  # why the episode ended (success, a guard, the time limit)
        self.delta = getattr(cfg, f"delta_{self.task}")  # the paper's CD check (reported only)
        self._goal_cache: dict = {}  # (band, obstacles) -> settled goal centres

    # --- to be defined by each task ----------------------------------------------------------------
    def _scene(self, rng: np.random.Generator):
        """-> (band, obstacles, centres (n, 3), goal centres (n, 3), gripper start (3,))"""
        raise NotImplementedError

    def task_state(self) -> dict:
        """The privileged task state reported in `info` (seated fraction, twist count, ...)."""
        raise NotImplementedError

    def goal_reached(self, state: dict) -> bool:
        """The task's own goal, from the simulator's state (the jaws are checked by `success`)."""
        raise NotImplementedError

    def _to_command(self, a: np.ndarray):
        """Action in [-1, 1]^A -> (v (3,), w (3,)) in physical units."""
        raise NotImplementedError

    def _check_options(self, options: dict) -> None:
        if options:
            raise ValueError(f"{self.task} takes no reset options, got {sorted(options)}")

    # --- the one success predicate: reward, termination and every evaluation use it ----------------
    def success(self, state: dict) -> bool:
        """The goal reached, the jaws open with nothing held, the band at rest, no guard fired."""
        sim = self.sim
        return (sim.truncation is None and self.goal_reached(state) and not sim.gripper.closed
                and not sim.held.any() and sim.at_rest(self.cfg.task_rest_speed))

    def settle(self, band: BandType, obstacles: list, centres: np.ndarray) -> BandSim:
        """A simulator of the band at `centres`, left alone until it comes to rest."""
        sim = BandSim(band, obstacles, self.cfg, centres=centres)
        for _ in range(self.cfg.task_settle_steps):
            sim.step()
            if sim.at_rest(self.cfg.task_rest_speed / 10):
                break
        return sim

    def settled_goal(self, band: BandType, obstacles: list, goal: np.ndarray) -> np.ndarray:
        """The goal configuration at rest (n, 3): p_des is where a band comes to rest."""
        key = (band, tuple(obstacles))
        if key in self._goal_cache:
            return self._goal_cache[key]
        centres = self.settle(band, obstacles, goal).centres()
        if band in BAND_TYPES:  # random sizes never repeat: not worth keeping
            self._goal_cache[key] = centres
        return centres

    # --- gymnasium API -----------------------------------------------------------------------------
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.options = dict(options or {})
        self._check_options(self.options)
        band, obstacles, centres, goal, start = self._scene(self.np_random)
        self.sim = BandSim(band, obstacles, self.cfg, centres=centres)
        self.sim.gripper.position[:] = start
        self.sim.gripper.body.position = tuple(start[:2])
        self.goal_centres = self.settled_goal(band, obstacles, goal)
        self.p_des = self._cloud(self.goal_centres)
        self.t, self.ended = 0, None
        obs = self._observation()
        info = self._info(obs)
        self.cd_start = info["cd"]  # what a guard charges at least (reward_guard)
        return obs, info

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"{self.task} actions are {self.action_names} of shape "
                             f"{self.action_space.shape}, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"the action contains NaN or inf: {a}")
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        if self.ended:
            raise RuntimeError(f"the episode has ended ({self.ended}): call reset() before step()")
        a = np.clip(a, -1.0, 1.0)
        self.sim.gripper.command(*self._to_command(a), bool(a[-1] > 0))
        guard = self.sim.step()
        self.t += 1
        obs = self._observation()
        info = self._info(obs)
        reward = reward_eq5(info["success"], info["cd"], self.cfg.reward_alpha)
        if guard:  # an absorbing failure, stored as terminal: the critic does not bootstrap past it
            reward = reward_guard(info["cd"], self.cd_start, self.cfg.reward_alpha,
                                  self.cfg.max_episode_steps - self.t + 1)
        terminated = info["success"] or guard is not None
        truncated = not terminated and self.t >= self.cfg.max_episode_steps
        self.ended = ("success" if info["success"] else guard.split(":")[0] if guard
                      else "time limit" if truncated else None)
        return obs, reward, terminated, truncated, info

    def success_holds(self, steps: int) -> bool:
        """After a success: whether it still holds through `steps` control steps of the band left alone
        (jaws open and still); no reward, so the episode's return is untouched."""
        self.sim.gripper.command(np.zeros(3), np.zeros(3), False)
        for _ in range(steps):
            self.sim.step()
            if not self.success(self.task_state()):
                return False
        return True

    def _cloud(self, centres: np.ndarray) -> np.ndarray:
        return self.camera.observe(centres, self.sim.r, self.sim.obstacles, self.cfg.n_points).astype(np.float32)

    def _observation(self) -> dict:
        return {"proprio": self.sim.gripper.proprio(), "points": self._cloud(self.sim.centres())}

    def true_state(self) -> np.ndarray:
        """What no camera sees, for the `privileged` reference row: `privileged_nodes` centres resampled
        along the band from particle 0, the twist count T and whether a particle is held. (3 nodes + 2,)"""
        nodes = resample_closed_polyline(self.sim.centres(), self.cfg.privileged_nodes)  # (nodes, 3)
        return np.r_[nodes.ravel(), self.sim.twist_count, float(self.sim.held.any())].astype(np.float32)

    def _info(self, obs) -> dict:
        cd = float(chamfer_distance(obs["points"], self.p_des))
        state = self.task_state()
        return {"success": bool(self.success(state)), "cd": cd, "cd_check": cd <= self.delta,
                "truncation": self.sim.truncation, "yaw": self.sim.gripper.yaw_status,
                "band": str(self.sim.band), **state}

    # --- pictures ----------------------------------------------------------------------------------
    def render(self):
        if self.sim is None or self.render_mode is None:
            return None
        return render_top_down(self.sim, self.goal_centres, self.cfg)


def reward_eq5(success: bool, cd: float, alpha: float) -> float:
    """Eq. (5), R = 100 1[success] - alpha CD, with the task's success predicate as the indicator."""
    return 100.0 * float(success) - alpha * cd


def reward_guard(cd: float, cd_start: float, alpha: float, steps_left: int) -> float:
    """A guard's ending (NaN, over-stretch, topology): Eq. (5)'s indicator at -1 and, for this step and
    every one left, the worse of the broken band's CD and the start's, so that a break never returns
    more than leaving the band where it broke, nor than a band put back as it began (README)."""
    return -100.0 - alpha * max(cd, cd_start) * steps_left


VIEW_HALF = 0.2  # pictures show the table this many metres either side of the origin


def render_top_down(sim: BandSim, goal: np.ndarray, cfg: Config, size: int = 240) -> np.ndarray:
    """A top-down RGB picture (size, size, 3): obstacles grey (darker = taller), the goal's centre
    line green, the band blue (table) to red (lifted), the gripper black (ring: open, disc: closed)."""
    half = VIEW_HALF
    img = np.full((size, size, 3), 245, dtype=np.uint8)
    ys, xs = np.mgrid[0:size, 0:size]
    px = (xs + 0.5) / size * 2 * half - half  # (size, size) x of each pixel
    py = half - (ys + 0.5) / size * 2 * half  # y up in the picture

    def disc(cx, cy, radius, colour, ring=False):
        d = np.hypot(px - cx, py - cy)
        img[(d <= radius) & ((d >= radius - 0.0015) if ring else True)] = colour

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


SEAL_ARC_SPLIT = (0.3, 0.7)  # sealing start: the share of the arc before its corner ~ U[lo, hi]


class SealingEnv(BandTaskEnv):
    task, action_names = "sealing", ("v_x", "v_y", "v_z", "grip")

    def __init__(self, cfg: Config | None = None, render_mode: str | None = None):
        super().__init__(cfg, render_mode)
        arc, most = self.cfg.seal_arc, 0.25 / SEAL_ARC_SPLIT[1]  # each part of the arc fits on its side
        if not (0 < arc <= most or arc >= 1):
            raise ValueError(f"seal_arc must be in (0, {most:.3f}] (one corner out) or >= 1 (the whole "
                             f"band on the top), got {arc}")

    def _to_command(self, a):
        return a[:3] * self.cfg.v_max, np.zeros(3)

    def groove(self, band: BandType):
        """(block half size, channel width): pressed against the block, the band is `seal_stretch` x L0."""
        h_in = self.cfg.seal_stretch * band.rest_length / 8 - band.r
        width = band.d_csd + 2 * self.cfg.gripper_radius + 0.004
        return h_in, width

    def _scene(self, rng):
        band = sample_band(rng, self.cfg)
        h_in, width = self.groove(band)
        wall, top = 0.01, self.cfg.groove_height
        out = h_in + width + wall / 2  # centre of the outer walls
        block = Obstacle("box", (0.0, 0.0), half_size=(h_in, h_in), z_top=top)
        rim = 2 * top  # outer walls higher than the block: a band lifted off it is not draped over them
        walls = [Obstacle("box", (0.0, s * out), half_size=(out + wall / 2, wall / 2), z_top=rim) for s in (-1, 1)]
        walls += [Obstacle("box", (s * out, 0.0), half_size=(wall / 2, out - wall / 2), z_top=rim) for s in (-1, 1)]
        n = particle_count(band, self.cfg)
        side = h_in + band.r  # half side of the channel's centre line
        if self.cfg.seal_arc >= 1.0:  # the whole band on the block's top, randomly placed
            xy = rotate_xy(circle_centres(band, n), rng.uniform(0, 2 * np.pi))
            xy = xy + rng.uniform(-0.2, 0.2, 2) * band.d_csd  # a random offset on the block's top
        else:  # (0.1 mm off the block's wall: touching it, not overlapping it)
            xy = self._corner_out_start(rng, n, side + 1e-4)
        over_block = block.footprint_distance(xy) < band.r
        centres = np.column_stack([xy, np.where(over_block, top + band.r, band.r)])
        # goal: pressed against the block all round, at the channel floor
        goal_xy = square_loop(np.linspace(0, 1, n, endpoint=False), side + 1e-4)
        goal = np.column_stack([goal_xy, np.full(n, band.r)])
        return band, [block, *walls], centres, goal, np.array([0.0, -0.12, 0.08])

    def _corner_out_start(self, rng, n: int, side: float) -> np.ndarray:
        """(n, 2): seated in the channel except an arc of `seal_arc` of its length around a random
        corner, drawn taut across the block's top (chord A -> B; the arc split at random between sides)."""
        lo, hi = SEAL_ARC_SPLIT
        corners = side * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float)  # counter-clockwise
        k = int(rng.integers(4))
        arc = self.cfg.seal_arc * 8 * side
        before = arc * rng.uniform(lo, hi)  # of the arc, the part on the side before the corner
        a = corners[k] + (corners[k - 1] - corners[k]) / (2 * side) * before
        b = corners[k] + (corners[(k + 1) % 4] - corners[k]) / (2 * side) * (arc - before)
        path = np.array([a, b, *(corners[(k + j) % 4] for j in (1, 2, 3))])  # (5, 2), closed loop
        return resample_closed_polyline(np.column_stack([path, np.zeros(5)]), n)[:, :2]

    def task_state(self):
        sim, block = self.sim, self.sim.obstacles[0]
        xy = sim.xy()
        h_in, width = self.groove(sim.band)
        in_channel = ((block.footprint_distance(xy) >= self.cfg.seal_seat_tolerance * sim.r)
                      & (np.abs(xy).max(axis=1) <= h_in + width))  # between block and outer walls
        on_floor = (sim.z <= sim.r + 1e-3) & ~sim.high.any(axis=1)  # down in it, on nothing
        return {"seated": float((in_channel & on_floor).mean())}

    def goal_reached(self, state):  # every particle seated (no corner on the block), around it
        return state["seated"] == 1.0 and abs(winding_number(self.sim.xy(), (0.0, 0.0))) == 1


def square_loop(u: np.ndarray, half: float) -> np.ndarray:
    """Points at arc fractions u in [0, 1) along the square of half side `half` (m, 2)."""
    s = (u % 1.0) * 8 * half  # arc length from (half, -half), counter-clockwise
    side, t = np.floor_divide(s, 2 * half), np.mod(s, 2 * half) - half
    corners = {0: lambda t: (half, t), 1: lambda t: (-t, half), 2: lambda t: (-half, -t), 3: lambda t: (t, -half)}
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
        cylinder = Obstacle("cylinder", (0.0, 0.0), radius=radius, z_top=self.cfg.cylinder_height, rounded_rim=True)
        n = particle_count(band, self.cfg, radius)
        gap = rng.uniform(0.002, 0.01)  # the ring lies beside the cylinder on the +x axis
        centre = (radius + ring_radius + band.r + gap, float(rng.uniform(-0.005, 0.005)))
        xy = rotate_xy(circle_centres(band, n), rng.uniform(0, 2 * np.pi)) + centre
        centres = np.column_stack([xy, np.full(n, band.r)])
        u = 2 * np.pi * np.arange(n) / n
        rim = radius + band.r + 1e-4  # against the wall, 0.1 mm clear of it (no start overlap)
        goal = np.column_stack([rim * np.cos(u), rim * np.sin(u), np.full(n, band.r)])
        return band, [cylinder], centres, goal, np.array([centre[0], 0.0, 0.08])

    def task_state(self):
        cyl = self.sim.obstacles[0]
        xy = self.sim.xy()
        low = ~self.sim.high[:, 0]
        seated = low & (cyl.footprint_distance(xy) < self.sim.r + 0.006)
        return {"seated": float(seated.mean()),
                "encircles": abs(winding_number(xy, cyl.center)) == 1 and bool(low.all())}

    def goal_reached(self, state):
        return state["encircles"]  # around the cylinder, every particle below the rim (LOW)


START_TWISTS = (-2, -1, 1, 2)  # disentanglement starts: |T| in {1, 2} half twists either way


class DisentanglementEnv(BandTaskEnv):
    task, action_names = "disentanglement", ("v_x", "v_y", "v_z", "w_z", "grip")

    def _to_command(self, a):
        return a[:3] * self.cfg.v_max, np.array([0.0, 0.0, a[3]]) * self.cfg.w_max

    def _scene(self, rng):
        band = sample_band(rng, self.cfg)
        k = int(rng.choice(START_TWISTS))
        k = int(self.options.get("half_twists", k))  # reset(options={"half_twists": k}) fixes it
        lobe = self.cfg.pole_radius + band.r + 0.003
        # the strands between the poles as long as the band at `loop_stretch`
        half_gap = max((self.cfg.loop_stretch * band.rest_length - 2 * np.pi * lobe) / 4, lobe + band.d_csd)
        poles = [Obstacle("cylinder", (s * half_gap, 0.0), radius=self.cfg.pole_radius,
                          z_top=self.cfg.pole_height) for s in (-1, 1)]
        n = particle_count(band, self.cfg, self.cfg.pole_radius)
        centres, goal = looped_centres(n, half_gap, lobe, k), looped_centres(n, half_gap, lobe, 0)
        goal[:, 2] = band.r
        return band, poles, centres, goal, np.array([0.0, -0.1, 0.08])

    def _check_options(self, options):
        if unknown := sorted(set(options) - {"half_twists"}):
            raise ValueError(f"disentanglement's only reset option is 'half_twists', got {unknown}")
        k = options.get("half_twists", START_TWISTS[0])
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k not in START_TWISTS:
            raise ValueError(f"half_twists must be an integer in {START_TWISTS} (a twisted start), got {k!r}")

    def task_state(self):
        xy = self.sim.xy()
        windings = {winding_number(xy, p.center) for p in self.sim.obstacles}
        around = windings in ({1}, {-1})  # once around each pole, the same way (a figure-8 is not)
        return {"twist": int(self.sim.twist_count), "around_poles": bool(around)}

    def goal_reached(self, state):  # untwisted, around both poles, none of it on a pole's top
        return state["twist"] == 0 and state["around_poles"] and not self.sim.on_obstacle_top().any()


TASK_ENVS = {"sealing": SealingEnv, "installation": InstallationEnv, "disentanglement": DisentanglementEnv}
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
    """Grasp the middle of the longest unseated stretch, draw it out over the channel and press it in
    (its neighbours follow it off the block's edge); repeat until seated, then let go."""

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
    """One-sided contact: grasp the ring at its point nearest the cylinder, carry that point over the
    top along an arch, lower it `install_overshoot` beyond the far base and let go. The arch stays
    `install_arch_gain` x the distance to the rim above the top, so only the strand spanning the top
    rides over it; the rest stays LOW and slides round the wall, which holds the ring's far side."""

    def action(self, v, close, yaw):
        return np.clip(np.r_[v[0], v[2], 0.0, 1.0 if close else -1.0], -1, 1).astype(np.float32)

    def replan(self, sim):
        cfg, cyl, here = self.env.cfg, sim.obstacles[0], sim.gripper.position
        hover = cyl.z_top + sim.r + cfg.install_hover
        if sim.gripper.closed:  # let go where the jaws are, then clear the ring
            return [move(here, False), move([here[0], 0.0, hover], False)]
        if self.env.task_state()["encircles"]:  # installed: wait above for the ring to settle
            return [move([here[0], 0.0, hover], False)]
        xy = sim.xy()
        i = int(np.argmin(np.abs(xy[:, 1]) + cyl.footprint_distance(xy)))  # nearest, on the x axis
        x0, rim = float(xy[i, 0]), cyl.radius + sim.r
        # Over to the cylinder's other side, whichever side the ring is on (an arch can leave all of it
        # beyond); a ring already around it with a part on the top: that part down on its own side.
        around = abs(winding_number(xy, cyl.center)) == 1
        x1 = math.copysign(rim + cfg.install_overshoot, x0 if around else -x0)
        xs = np.linspace(x0, x1, cfg.install_arch_points)
        zs = cyl.z_top + sim.r + cfg.install_clearance \
            + cfg.install_arch_gain * np.sqrt(np.maximum(rim ** 2 - xs ** 2, 0.0))
        arch = [move([x, 0.0, z], True) for x, z in zip(xs, zs)]
        return [move([x0, 0.0, hover], False), move([x0, 0.0, sim.r], False), move([x0, 0.0, sim.r], True), *arch,
                move([x1, 0.0, sim.r], True), move([x1, 0.0, sim.r], False), move([x1, 0.0, hover], False)]


class DisentanglementExpert(ScriptedExpert):
    """Grasp the right lobe at its tip, lift it clear of the pole, turn it 180 degrees against the
    twist (lifting further while the turn waits for the lobe to leave the table) until T = 0, carry
    it out beyond the pole, lower it there, bring it back to the pole and let go."""

    def action(self, v, close, yaw):
        return np.clip(np.r_[v, yaw, 1.0 if close else -1.0], -1, 1).astype(np.float32)

    def replan(self, sim):
        cfg, here = self.env.cfg, sim.gripper.position
        clear = cfg.pole_height + sim.r + 0.007
        if sim.twist_count == 0:
            if sim.gripper.closed:  # out beyond the pole first, so the lobe comes down around it
                pole = max(sim.obstacles, key=lambda o: o.center[0])
                # nearer, the lobe misses the pole; farther, the band stretches past particle_count's design
                # (2x) and the far pole slips through
                x = pole.center[0] + pole.radius + 2 * sim.band.d_csd + 0.02
                # ... then back to the pole (the goal's lobe), so the band is let go slack: taut, it snaps back
                back = pole.center[0] + pole.radius + sim.r + cfg.gripper_radius + 0.003
                return [move([x, 0.0, here[2]], True), move([x, 0.0, sim.r], True), move([back, 0.0, sim.r], True),
                        move([back, 0.0, sim.r], False), move([back, 0.0, clear + 0.03], False)]
            return [move([here[0], here[1], clear + 0.03], False)]
        if sim.gripper.pending_passages:  # the turn waits for the lobe to leave the table: lift
            return [move([here[0], here[1], min(here[2] + 0.01, cfg.workspace_hi[2])], True)]
        if sim.held.any() and (sim.z[sim.held] - sim.r).min() > cfg.pole_height:
            return [move(here, True, [-float(np.sign(sim.twist_count)), math.pi])]
        xy = sim.xy()
        i = int(np.argmax(xy[:, 0]))
        return [move([here[0], here[1], clear + 0.03], False), move([xy[i, 0], xy[i, 1], clear + 0.03], False),
                move([xy[i, 0], xy[i, 1], sim.r], False), move([xy[i, 0], xy[i, 1], sim.r], True),
                move([xy[i, 0], xy[i, 1], clear], True)]


EXPERTS = {"sealing": SealingExpert, "installation": InstallationExpert, "disentanglement": DisentanglementExpert}


def expert_policy(env) -> Callable:
    """The scripted expert of env's task: a callable obs -> action."""
    return EXPERTS[env.unwrapped.task](env)


def do_nothing_policy(env) -> Callable:
    """The do-nothing baseline: jaws open, zero velocity (the grip is every task's last action)."""
    idle = np.zeros(env.action_space.shape, dtype=np.float32)
    idle[-1] = -1.0
    return lambda obs: idle


def run_episode(env, policy_factory: Callable, cfg: Config, seed: int, frames: int = 0):
    """One seeded episode -> (result, a picture every `frames`-th step, from the first). After a success the
    band is left alone `task_hold_steps` idle steps; `held` says whether success held throughout."""
    obs, info = env.reset(seed=seed)
    policy = policy_factory(env)
    ret, steps, pictures = 0.0, 0, []
    while True:
        obs, r, terminated, truncated, info = env.step(policy(obs))
        ret, steps = ret + r, steps + 1
        if frames and steps % frames == 1 % frames:
            pictures.append(env.render())
        if terminated or truncated:
            break
    held = info["success"] and env.unwrapped.success_holds(cfg.task_hold_steps)
    return {"steps": steps, "return": ret, **info, "held": bool(held)}, pictures


def _episode_job(job):
    task, policy_factory, cfg, seed, frames = job
    return run_episode(make_env(task, cfg, render_mode="rgb_array" if frames else None),
                       policy_factory, cfg, seed, frames)


def run_episodes(task: str, policy_factory: Callable, episodes: int, cfg: Config, seed: int = 0,
                 frames_of_first: bool = False, log: Callable | None = None):
    """Roll out episodes seed, seed + 1, ... (each in a fresh env) across `resolve_workers(cfg)`
    processes (a picklable policy_factory then); returns per-episode results (and frames of the
    first). Each episode depends on its seed only, so the results do not depend on the workers."""
    jobs = [(task, policy_factory, cfg, seed + e, 10 if frames_of_first and e == 0 else 0) for e in range(episodes)]
    results, frames = [], []
    progress = Progress(episodes, cfg.log_every_s, log, unit="episode") if log else None
    for result, pictures in parallel_map(_episode_job, jobs, min(resolve_workers(cfg), episodes)):
        results.append(result)
        frames += pictures
        if progress:
            progress(len(results), success=float(np.mean([r["success"] for r in results])))
    return results, frames


# Task-state keys of `info` averaged by `summarise_rollouts` (|T| for the twist count).
ROLLOUT_STATE_KEYS = ("seated", "encircles", "around_poles", "twist")


def summarise_rollouts(results: list) -> dict:
    """Means over episodes: success, held, the paper's CD check, return (and max), length, final CD
    [m] and the task's privileged end state (seated, encircles, |T|, ...): progress short of success."""
    mean = lambda key: float(np.mean([float(r[key]) for r in results]))
    out = {"success": mean("success"), "held": mean("held"), "cd_check": mean("cd_check"),
           "return": mean("return"), "max_return": float(max(r["return"] for r in results)),
           "length": mean("steps"), "final_cd": mean("cd")}
    for k in ROLLOUT_STATE_KEYS:
        if k in results[0]:
            out[f"final_{'abs_' if k == 'twist' else ''}{k}"] = float(np.mean([abs(float(r[k])) for r in results]))
    return out


def rollout_summary_line(summary: dict) -> str:
    """One line: success, whether it held, the paper's CD check beside it, then the end state."""
    state = " ".join(f"{k[6:]} {v:.2f}" for k, v in summary.items() if k.startswith("final_") and k != "final_cd")
    line = (f"success {summary['success']:.2f} (held {summary['held']:.2f}; paper's CD check "
            f"{summary['cd_check']:.2f}), mean return {summary['return']:.1f} (max "
            f"{summary['max_return']:.1f}), mean length {summary['length']:.1f} steps, final CD "
            f"{1e3 * summary['final_cd']:.1f} mm")
    return f"{line}, {state}" if state else line


def write_png(path, img, fps: int = 10) -> None:
    """Write an RGB uint8 image (H, W, 3) as a PNG, or a list of them as an animated PNG (APNG, `fps`
    frames a second, looping), with the standard library only."""
    import struct
    import zlib

    frames = img if isinstance(img, list) else [img]
    h, w, _ = frames[0].shape

    def chunk(kind, data):
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)

    def pixels(frame):  # filter byte 0 per row
        return zlib.compress(b"".join(b"\x00" + frame[y].tobytes() for y in range(h)), 6)

    out, seq = [b"\x89PNG\r\n\x1a\n", chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))], itertools.count()
    animated = len(frames) > 1
    if animated:
        out.append(chunk(b"acTL", struct.pack(">II", len(frames), 0)))  # 0 plays: loop forever
    for k, frame in enumerate(frames):
        if animated:  # frame control: the whole picture, shown 1 / fps s
            out.append(chunk(b"fcTL", struct.pack(">IIIIIHHBB", next(seq), w, h, 0, 0, 1, fps, 0, 0)))
        out.append(chunk(b"IDAT", pixels(frame)) if k == 0 else
                   chunk(b"fdAT", struct.pack(">I", next(seq)) + pixels(frame)))
    Path(path).write_bytes(b"".join(out) + chunk(b"IEND", b""))


def write_episode_animation(task: str, policy_factory: Callable, cfg: Config, out_dir: str) -> str:
    """One test episode (seed cfg.eval_seed), every other step seen from above, as an animated PNG."""
    env = make_env(task, cfg, render_mode="rgb_array")
    _, pictures = run_episode(env, policy_factory, cfg, cfg.eval_seed, frames=2)
    path = os.path.join(out_dir, "test_episode.png")
    write_png(path, pictures, fps=5)
    return path


def random_policy(env) -> Callable:
    """Uniform random actions from the env's own (seeded) action space."""
    env.action_space.seed(int(env.np_random.integers(2**31)))
    return lambda obs: env.action_space.sample()


class TearPolicy(ScriptedExpert):
    """A breaker, to show that a guard's ending never pays: grasp the particle nearest the band's
    centroid, lift it and drag it outward at full speed until the band overstretches."""

    def action(self, v, close, yaw):
        return EXPERTS[self.env.task].action(self, v, close, yaw)  # the task's own action layout

    def replan(self, sim):
        here, xy = sim.gripper.position, sim.xy()
        centroid, lift = xy.mean(axis=0), self.env.cfg.tear_height
        if sim.gripper.closed:  # to the workspace's edge, straight away from the centroid
            away = here[:2] - centroid
            far = centroid + 2 * self.env.cfg.workspace_hi[0] * away / max(np.linalg.norm(away), 1e-9)
            return [move([far[0], far[1], lift], True)]
        i = int(np.argmin(np.linalg.norm(xy - centroid, axis=1)))
        return [move([here[0], here[1], lift], False), move([xy[i, 0], xy[i, 1], lift], False),
                move([xy[i, 0], xy[i, 1], sim.z[i]], False), move([xy[i, 0], xy[i, 1], sim.z[i]], True)]


BASELINES = {"expert": expert_policy, "random": random_policy, "do-nothing": do_nothing_policy, "tear": TearPolicy}


def report_rollouts(task: str, policy: str, episodes: int, cfg: Config, out_dir: str = "runs",
                    render: bool = False) -> dict:
    """`--task T --expert N` / `--random N` / `--do-nothing N` / `--tear N`: the summary, printed."""
    t0 = time.perf_counter()
    results, frames = run_episodes(task, BASELINES[policy], episodes, cfg, seed=cfg.seed,
                                   frames_of_first=render, log=print)
    summary = summarise_rollouts(results)
    steps = sum(r["steps"] for r in results)
    print(f"{task}, {policy} policy, {episodes} seeded episodes (seeds {cfg.seed}..{cfg.seed + episodes - 1}): "
          f"{rollout_summary_line(summary)} ({steps / (time.perf_counter() - t0):.0f} env steps/s)")
    if truncations := [r["truncation"].split(":")[0] for r in results if r["truncation"]]:
        counts = {k: truncations.count(k) for k in sorted(set(truncations))}
        print(f"  guards (episodes ended early, as failures, by the simulator's guards): {counts}")
    if render and frames:
        os.makedirs(out_dir, exist_ok=True)
        path = os.path.join(out_dir, f"{task}_{policy}_episode.png")
        write_png(path, np.concatenate(frames, axis=1))
        print(f"  picture strip of episode 0 (every 10th step): {path}")
    return summary


# =====================================================================================
# 8. Model and Stage I losses: PointNet-VAE encoder, hypernetwork, z-conditioned SIREN
#    (Sec. III-B, Eq. (1)-(4))
# =====================================================================================
# Stage I learns an occlusion-tolerant embedding z of a partial cloud p by decoding it into the
# signed distance function of the *complete* band. Three networks (Eq. (1)):
#   Phi : p -> z       PointNet without T-Net (it would normalise away the pose the policy needs) and
#                      without BatchNorm (a single observation embeds as in training); z = mu in eval.
#   Psi : z -> theta   ReLU MLP emitting every SIREN parameter.
#   Omega_theta(x, z)  SIREN (sin(omega_0 .)) on concat(x, z); linear output: the SDF, outside > 0.
# Deviations (README, Deviations): SIREN width 128 at paper scale (the paper's N_theta, not its
# text's 32); the initialisation choices commented where they are made; the normal term as
# 1 - cos(grad f, n); Newton projection onto the zero level set instead of marching cubes.
# Every function below takes coordinates in the fixed workspace frame of `normalise_frame` (fixed,
# not per cloud: the encoder must keep the pose). Each integral of Eq. (3)/(4) is a mean over its
# query set; the lambda values are explained in `Config`.

# ------------------------------------------------------------------------------ input checks
def check_points(points: torch.Tensor, name: str, dims: int = 3) -> None:
    """Raise ValueError unless `points` is a finite tensor of shape (B, N, dims), B, N >= 1."""
    shape = tuple(getattr(points, "shape", ()))
    if len(shape) != 3 or shape[-1] != dims or shape[0] < 1 or shape[1] < 1:
        raise ValueError(f"{name} must be a tensor of shape (B, N, {dims}) with B, N >= 1, got shape {shape}")
    if not torch.isfinite(torch.as_tensor(points)).all():
        raise ValueError(f"{name} contains NaN or infinite values")


def _frame_center(points, center, scale: float):
    if scale <= 0:
        raise ValueError(f"frame scale must be positive, got {scale}")
    if isinstance(points, torch.Tensor):
        return torch.as_tensor(center, dtype=points.dtype, device=points.device)
    return np.asarray(center, dtype=float)


def normalise_frame(points, center, scale: float):
    """Map metres into the normalised workspace frame: x_n = (x - center) / scale, (..., 3).

    SDF values and distances in this frame are in units of `scale` metres; normals are unchanged;
    Laplacians are multiplied by `scale`. Numpy arrays or torch tensors."""
    return (points - _frame_center(points, center, scale)) / scale


def denormalise_frame(points, center, scale: float):
    """Inverse of `normalise_frame`: x = x_n * scale + center (metres)."""
    return points * scale + _frame_center(points, center, scale)


# ------------------------------------------------------------------------------ encoder Phi
class PointNetVAE(nn.Module):
    """Phi: PointNet without T-Net -> (z, mu, logvar), each (B, N_z) (Sec. III-B)."""

    def __init__(self, cfg: Config):
        super().__init__()
        widths = (3, *cfg.encoder_widths)
        self.shared = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.mu_head = nn.Linear(widths[-1], cfg.n_z)
        self.logvar_head = nn.Linear(widths[-1], cfg.n_z)
        with torch.no_grad():  # Kaiming init: with nn.Linear's default z collapsed (README, Deviations)
            for layer in self.shared:
                nn.init.kaiming_normal_(layer.weight, nonlinearity="relu", mode="fan_in")
                nn.init.zeros_(layer.bias)
            nn.init.kaiming_normal_(self.mu_head.weight, nonlinearity="linear", mode="fan_in")
            nn.init.zeros_(self.mu_head.bias)
            # a small initial sigma: at sigma = 1 the sampled z makes the generated SDF new noise each step
            self.logvar_head.bias.fill_(cfg.encoder_logvar_init)
        self.logvar_bound = cfg.encoder_logvar_bound

    def moments(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and log-variance, (B, N_z) each, of a cloud (B, N, 3)."""
        check_points(points, "point cloud")
        h = points
        for layer in self.shared[:-1]:  # shared per-point MLP, (B, N, C)
            h = torch.relu(layer(h))  # out of place: in-place ReLU costs copies in the backward
        h = self.shared[-1](h)
        # symmetric max-pool, (B, C), then the last ReLU (max of ReLU = ReLU of max, on C values, not N C);
        # amax has the cheaper forward, max the cheaper backward (a scatter)
        g = torch.relu(h.max(dim=1).values if h.requires_grad else h.amax(dim=1))
        mu = self.mu_head(g)  # (B, N_z)
        logvar = self.logvar_head(g).clamp(-self.logvar_bound, self.logvar_bound)  # (B, N_z)
        return mu, logvar

    def forward(self, points: torch.Tensor, generator: torch.Generator | None = None):
        """(z, mu, logvar); z = mu + sigma * eps in training mode, z = mu in eval mode."""
        mu, logvar = self.moments(points)
        if not self.training:
            return mu, mu, logvar
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype).to(mu.device)  # a CPU generator
        return mu + torch.exp(0.5 * logvar) * eps, mu, logvar  # reparameterisation trick


# ------------------------------------------------------------------------------ SIREN Omega
def siren_layer_shapes(cfg: Config) -> list[tuple[int, int]]:
    """(out, in) of every SIREN layer: siren_layers sine layers, then the linear output layer."""
    w = cfg.siren_width
    return [(w, 3 + cfg.n_z)] + [(w, w)] * (cfg.siren_layers - 1) + [(1, w)]


def split_theta(theta: torch.Tensor, shapes: list[tuple[int, int]]):
    """theta (B, N_theta) -> [(W (B, out, in), b (B, out)), ...]; layout per layer: W row-major, b."""
    chunks = theta.split([n for out_f, in_f in shapes for n in (out_f * in_f, out_f)], dim=1)
    return [(W.reshape(-1, out_f, in_f), b) for (out_f, in_f), W, b in zip(shapes, chunks[::2], chunks[1::2])]


class ConditionedSiren(nn.Module):
    """Omega_theta(x, z): SIREN on concat(x, z) with per-shape generated weights (no own parameters).

    x (B, Q, 3), z (B, N_z), theta (B, N_theta) -> sdf (B, Q, 1). The first layer is split into
    its x and z columns, W1 [x; z] = W1x x + W1z z, so the z part is computed once per shape."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.shapes = siren_layer_shapes(cfg)
        self.n_theta = sum(o * i + o for o, i in self.shapes)
        self.omega = cfg.siren_omega

    def forward(self, x: torch.Tensor, z: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        params = split_theta(theta, self.shapes)
        W1, b1 = params[0]
        shape_term = torch.bmm(W1[:, :, 3:], z.unsqueeze(-1)).squeeze(-1) + b1  # (B, width)
        h = torch.baddbmm(shape_term.unsqueeze(1), x, W1[:, :, :3].transpose(1, 2))  # (B, Q, width)
        h = torch.sin(self.omega * h)
        for W, b in params[1:-1]:
            h = torch.sin(self.omega * torch.baddbmm(b.unsqueeze(1), h, W.transpose(1, 2)))  # (B, Q, width)
        W, b = params[-1]
        return torch.baddbmm(b.unsqueeze(1), h, W.transpose(1, 2))  # linear output, (B, Q, 1)

    def laplacian(self, x: torch.Tensor, z: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """Eq. (4)'s Delta_x Omega (B, Q, 1) in one forward pass that carries each unit's x-gradient J and
        Laplacian L (forward mode): a = W h + b gives J_a = W J_h, L_a = W L_h; h = sin(omega a)
        gives J_h = omega cos(omega a) J_a, L_h = omega cos(omega a) L_a - omega^2 sin(omega a) |J_a|^2.
        Equals `laplacian(self(x, z, theta), x)` without its nested autograd passes."""
        B, Q, _ = x.shape
        params = split_theta(theta, self.shapes)
        W1, b1 = params[0]
        shape_term = torch.bmm(W1[:, :, 3:], z.unsqueeze(-1)).squeeze(-1) + b1  # (B, width)
        a = torch.baddbmm(shape_term.unsqueeze(1), x, W1[:, :, :3].transpose(1, 2))  # (B, Q, width)
        J = W1[:, :, :3].transpose(1, 2).unsqueeze(1)  # da/dx, the same at every query, (B, 1, 3, width)
        L = torch.zeros_like(a)  # the first layer is affine in x
        for W, b in params[1:]:
            c, s = self.omega * torch.cos(self.omega * a), torch.sin(self.omega * a)
            L = c * L - self.omega ** 2 * s * J.pow(2).sum(2)  # (B, Q, width)
            J = c.unsqueeze(2) * J  # (B, Q, 3, width)
            a = torch.baddbmm(b.unsqueeze(1), s, W.transpose(1, 2))  # (B, Q, width')
            J = torch.bmm(J.reshape(B, Q * 3, -1), W.transpose(1, 2)).reshape(B, Q, 3, -1)  # (B, Q, 3, width')
            L = torch.bmm(L, W.transpose(1, 2))  # (B, Q, width')
        return L  # the output layer is linear: its L is Delta Omega, (B, Q, 1)


# ------------------------------------------------------------------------------ hypernetwork Psi
class HyperNetwork(nn.Module):
    """Psi: z (B, N_z) -> theta (B, N_theta), an MLP with `hyper_layers` ReLU layers of `hyper_hidden`."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.shapes = siren_layer_shapes(cfg)
        self.n_theta = sum(o * i + o for o, i in self.shapes)
        widths = [cfg.n_z] + [cfg.hyper_hidden] * cfg.hyper_layers
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.out = nn.Linear(widths[-1], self.n_theta)
        with torch.no_grad():
            for layer in self.hidden:  # SIREN's FCBlock init for ReLU layers
                nn.init.kaiming_normal_(layer.weight, a=0.0, nonlinearity="relu", mode="fan_in")
            nn.init.kaiming_normal_(self.out.weight, a=0.0, nonlinearity="relu", mode="fan_in")
            self.out.bias.copy_(self.siren_init_vector(cfg))
        # applied in forward (equalised lr): folded into W, Adam would move theta 1/scale x faster
        self.out_scale = cfg.hyper_out_weight_scale

    def siren_init_vector(self, cfg: Config) -> torch.Tensor:
        """A theta drawn from SIREN's own initialisation (the output bias, i.e. theta at init)."""
        chunks = []
        for layer, (out_f, in_f) in enumerate(self.shapes):
            W = torch.empty(out_f, in_f)
            if layer == 0:  # first_layer_sine_init per input group: fan-in 3 + N_z would damp x's frequencies
                W[:, :3].uniform_(-1.0 / 3.0, 1.0 / 3.0)  # coordinate columns: fan-in 3
                W[:, 3:].uniform_(-1.0 / in_f, 1.0 / in_f)  # latent columns: fan-in 3 + N_z
            else:
                bound_w = math.sqrt(6.0 / in_f) / cfg.siren_omega  # SIREN sine_init
                W.uniform_(-bound_w, bound_w)
            chunks.append(W.reshape(-1))
            bound_b = 1.0 / math.sqrt(in_f)  # nn.Linear default bias, kept by SIREN
            chunks.append(torch.empty(out_f).uniform_(-bound_b, bound_b))
        return torch.cat(chunks)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = z
        for layer in self.hidden:
            h = torch.relu(layer(h))
        return F.linear(h, self.out.weight * self.out_scale, self.out.bias)  # (B, N_theta)


# ------------------------------------------------------------------------------ the bundle
class INR(nn.Module):
    """Encoder Phi, hypernetwork Psi and SIREN Omega (Eq. (1)); `n_theta` = N_theta.

    `seed` makes the initialisation reproducible without touching the global torch RNG."""

    def __init__(self, cfg: Config, seed: int | None = None):
        super().__init__()
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            self.encoder, self.hyper, self.siren = PointNetVAE(cfg), HyperNetwork(cfg), ConditionedSiren(cfg)
        self.n_theta = self.siren.n_theta

    def encode(self, points: torch.Tensor, generator: torch.Generator | None = None):
        """(z, mu, logvar) of a cloud (B, N, 3); z is sampled in training mode, = mu in eval mode."""
        return self.encoder(points, generator)

    def embed(self, points: torch.Tensor) -> torch.Tensor:
        """The state embedding mu of a cloud (B, N, 3) -> (B, N_z), in either mode (no sampling)."""
        return self.encoder.moments(points)[0]

    def forward(self, points: torch.Tensor, x: torch.Tensor, generator: torch.Generator | None = None):
        z, mu, logvar = self.encode(points, generator)
        theta = self.hyper(z)
        return {"z": z, "mu": mu, "logvar": logvar, "theta": theta, "sdf": self.siren(x, z, theta)}


# ------------------------------------------------------------------------------ Stage I losses
def sdf_loss_terms(f_surface, grad_surface, normals, f_off, grad_off, cfg: Config) -> dict:
    """The four weighted terms of Eq. (3); each integral is a mean over its query set.

    f_surface (B, Q_s, 1), grad_surface / normals (B, Q_s, 3) on bar-Q; f_off (B, Q_o, 1), grad_off
    (B, Q_o, 3) on Q \\ bar-Q. The eikonal term covers all of Q, never the medial nodes (no gradient)."""
    grad_all = torch.cat([grad_surface.reshape(-1, 3), grad_off.reshape(-1, 3)])  # (|Q|, 3)
    eikonal = (grad_all.norm(dim=-1) - 1.0).abs().mean()  # Eq. (3), first integral
    value = f_surface.abs().mean()  # Eq. (3), second integral, |f|
    # SIREN's 1 - cos(grad f, n): the literal 1 - grad f . n is unbounded below (README, Deviations)
    normal = (1.0 - F.cosine_similarity(grad_surface, normals, dim=-1)).mean()  # Eq. (3)
    offsurface = torch.exp(-cfg.sdf_alpha * f_off.abs()).mean()  # Eq. (3), third integral
    return {"sdf_eikonal": cfg.sdf_w_eikonal * eikonal, "sdf_value": cfg.sdf_w_value * value,
            "sdf_normal": cfg.sdf_w_normal * normal, "sdf_offsurface": cfg.sdf_w_offsurface * offsurface}


def loss_skel(lap_medial: torch.Tensor, cfg: Config) -> torch.Tensor:
    """L_skel, Eq. (4): mean over medial nodes of log(1 / max(Delta f, eps)), lap_medial (B, N_m, 1)."""
    return -torch.log(lap_medial.clamp(min=cfg.skel_eps)).mean()  # Eq. (4)


def loss_kl(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """L_KL = -0.5 (log sigma^2 + 1 - mu^2 - sigma^2), summed over N_z, averaged over the batch."""
    return (-0.5 * (logvar + 1.0 - mu.pow(2) - logvar.exp())).sum(dim=-1).mean()


def loss_weight(theta: torch.Tensor) -> torch.Tensor:
    """L_weight = ||theta||^2 / N_theta (SIREN's hypo-weight loss), averaged over the batch."""
    return theta.pow(2).sum(dim=-1).mean() / theta.shape[-1]


def loss_cns(z: torch.Tensor, z_bar: torch.Tensor) -> torch.Tensor:
    """L_cns = ||z - z_bar||^2 / N_z, averaged over the batch (z, z_bar (B, N_z); z_bar detached)."""
    return (z - z_bar).pow(2).sum(dim=-1).mean() / z.shape[-1]


def total_loss(l_sdf, l_skel, l_kl, l_weight, l_cns, cfg: Config) -> torch.Tensor:
    """Eq. (2): L = L_SDF + l1 L_skel + l2 L_KL + l3 L_weight + l4 L_cns."""
    return (l_sdf + cfg.lambda_skel * l_skel + cfg.lambda_kl * l_kl
            + cfg.lambda_weight * l_weight + cfg.lambda_cns * l_cns)  # Eq. (2)


# p, bar-p, bar-Q of Eq. (3) with its normals, Q \ bar-Q, the medial nodes Q_* of Eq. (4)
STAGE1_BATCH_KEYS = ("partial", "complete", "surface", "normals", "offsurface", "medial")


def check_stage1_batch(batch: dict) -> None:
    """ValueError unless batch holds the six (B, ., 3) finite tensors with a common B."""
    if missing := [k for k in STAGE1_BATCH_KEYS if k not in batch]:
        raise ValueError(f"Stage I batch is missing {missing}")
    for k in STAGE1_BATCH_KEYS:
        check_points(batch[k], k)
    sizes = {k: batch[k].shape[0] for k in STAGE1_BATCH_KEYS}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"Stage I batch entries disagree on the batch size: {sizes}")
    if batch["normals"].shape != batch["surface"].shape:
        raise ValueError(f"normals {tuple(batch['normals'].shape)} must match surface {tuple(batch['surface'].shape)}")


def stage1_losses(model: INR, batch: dict, cfg: Config, generator: torch.Generator | None = None) -> dict:
    """Every Stage I loss (tensors with graph) for a batch; key 'total' is Eq. (2)."""
    check_stage1_batch(batch)
    z, mu, logvar = model.encode(batch["partial"], generator)  # (B, N_z) each
    with torch.no_grad():
        z_bar = model.embed(batch["complete"])  # the target: undetached, it would drift to the partial view
    theta = model.hyper(z)  # (B, N_theta)
    surface = batch["surface"].detach().requires_grad_(True)
    off = batch["offsurface"].detach().requires_grad_(True)
    Qs = surface.shape[1]
    f = model.siren(torch.cat([surface, off], dim=1), z, theta)  # (B, Q_s + Q_o, 1)
    f_surface, f_off = f[:, :Qs], f[:, Qs:]
    grads = torch.autograd.grad(f, (surface, off), torch.ones_like(f), create_graph=True)
    lap_medial = model.siren.laplacian(batch["medial"], z, theta)  # (B, N_m, 1)
    terms = sdf_loss_terms(f_surface, grads[0], batch["normals"], f_off, grads[1], cfg)
    out = {**terms, "sdf": sum(terms.values()), "skel": loss_skel(lap_medial, cfg),  # Eq. (3), (4)
           "kl": loss_kl(mu, logvar), "weight": loss_weight(theta),
           "cns": loss_cns(mu, z_bar)}  # posterior means: a sampled z would add a pull on sigma vs L_KL
    out["total"] = total_loss(out["sdf"], out["skel"], out["kl"], out["weight"], out["cns"], cfg)  # Eq. (2)
    return out


def make_stage1_optimiser(model: INR, cfg: Config) -> torch.optim.Optimizer:
    """Adam over all Stage I parameters (encoder and hypernetwork)."""
    return torch.optim.Adam(model.parameters(), lr=cfg.stage1_lr, fused=True)  # fused: faster on CPU


STAGE1_LR_SCHEDULES = ("cosine", "constant")


def stage1_learning_rate(cfg: Config, step: int, horizon: int) -> float:
    """Adam's rate for step `step` + 1 of a run planned for `horizon` steps: stage1_lr, or with the
    "cosine" schedule a decay from stage1_lr to 0 (SGDR without restarts; the paper gives none)."""
    if cfg.stage1_lr_schedule == "constant":
        return cfg.stage1_lr
    return cfg.stage1_lr * 0.5 * (1.0 + math.cos(math.pi * min(step, horizon) / max(horizon, 1)))


def pretrain_step(model: INR, optimiser: torch.optim.Optimizer, batch: dict, cfg: Config,
                  generator: torch.Generator | None = None) -> dict:
    """One Stage I optimiser step on `batch` (leaves the model in training mode).

    Returns every loss of `stage1_losses` as a float, evaluated before the step."""
    model.train()
    losses = stage1_losses(model, batch, cfg, generator)
    if not torch.isfinite(losses["total"]):
        raise ValueError(f"Stage I loss is not finite: { {k: float(v) for k, v in losses.items()} }")
    optimiser.zero_grad(set_to_none=True)
    losses["total"].backward()
    if cfg.stage1_grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.stage1_grad_clip)
    optimiser.step()
    return {k: float(v.detach()) for k, v in losses.items()}


# ------------------------------------------------------------------------------ surface extraction
def project_to_zero_level(model: INR, x: torch.Tensor, z: torch.Tensor, theta: torch.Tensor,
                          cfg: Config) -> tuple[torch.Tensor, torch.Tensor]:
    """Newton steps x <- x - f grad f / |grad f|^2 (= x - f grad f for a true SDF), x (1, C, 3).

    Returns the projected points and their SDF values (1, C, 1), both detached."""
    for _ in range(cfg.extract_iters):
        x = x.detach().requires_grad_(True)
        with torch.enable_grad():
            f = model.siren(x, z, theta)  # (1, C, 1)
            g = torch.autograd.grad(f, x, torch.ones_like(f))[0]  # (1, C, 3)
        step = f.detach() * g / g.pow(2).sum(dim=-1, keepdim=True).clamp(min=1e-6)
        x = (x.detach() - step).clamp(-cfg.extract_bound, cfg.extract_bound)
    with torch.no_grad():
        f = model.siren(x, z, theta)
    return x.detach(), f


def observed_components(level_points: np.ndarray, partial: np.ndarray, radius: float) -> np.ndarray:
    """Mask of the level-set points whose component (points linked within `radius`) passes within
    `radius` of the cloud: a short fit leaves spurious zero sets in SIREN's eikonal-only far field."""
    tree = cKDTree(level_points)
    pairs = tree.query_pairs(radius, output_type="ndarray")  # (P, 2)
    n = len(level_points)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    dist, nearest = tree.query(partial)  # nearest level-set point of every observed point
    supported = np.unique(labels[nearest[dist < radius]])
    return np.isin(labels, supported)


def extraction_box(partial: np.ndarray, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)), normalised frame: the box of the observed cloud (N, 3) +- extract_box_margin
    metres, clipped to [-extract_bound, extract_bound]^3; the whole cube if the margin is negative."""
    b = cfg.extract_bound
    if cfg.extract_box_margin < 0:
        return np.full(3, -b), np.full(3, b)
    m = cfg.extract_box_margin / cfg.frame_half_size  # metres -> normalised units
    return np.maximum(partial.min(axis=0) - m, -b), np.minimum(partial.max(axis=0) + m, b)


def extract_surface_points(model: INR, partial, cfg: Config, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """Points on the zero level set of Omega(., Phi(partial)) (normalised frame), (n_points, 3).

    Stands in for marching cubes (Sec. IV-A): n_points * extract_candidates points uniform in
    `extraction_box` (bounded, as a grid would be: the whole cube also yields far-field zero sets)
    are Newton-projected; those with |f| < extract_tol on a component touching the observed cloud
    (`observed_components`) are kept, n_points drawn without replacement. `partial` (N, 3) or
    (1, N, 3), normalised frame. Raises ValueError if fewer than n_points survive."""
    partial = torch.as_tensor(partial, dtype=torch.float32).reshape(1, -1, 3)
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            z = model.embed(partial)  # mu, (1, N_z)
            theta = model.hyper(z)  # (1, N_theta)
        n_cand = n_points * cfg.extract_candidates
        lo, hi = extraction_box(partial[0].numpy().astype(float), cfg)
        x = rng.uniform(lo, hi, size=(1, n_cand, 3))
        x, f = project_to_zero_level(model, torch.as_tensor(x, dtype=torch.float32), z, theta, cfg)
    finally:
        model.train(was_training)
    pts = x[0].numpy()[(f[0, :, 0].abs() < cfg.extract_tol).numpy()].astype(float)  # (K, 3)
    if len(pts) and cfg.extract_link_radius > 0:
        pts = pts[observed_components(pts, partial[0].numpy().astype(float), cfg.extract_link_radius)]
    if len(pts) < n_points:
        raise ValueError(f"only {len(pts)} of {n_cand} candidates reached the observed zero level set "
                         f"(|f| < {cfg.extract_tol}); {n_points} requested (raise extract_candidates)")
    return pts[rng.choice(len(pts), size=n_points, replace=False)]


# =====================================================================================
# 9. Stage I data: the random-manipulation data set (Sec. IV-A "Occlusion recovery")
# =====================================================================================
# The paper records 10,000 (partial, complete) pairs per band type of randomly twisted (at most one
# twist each way) and stretched (at most 2x) bands. One pair here (`random_band_state`):
#   1. Shape: looped around two poles, k in {-1, 0, +1} half twists, x-y length U[1, data_max_stretch] L0.
#   2. The poles hold the stretch (a free stretched band contracts at once); data_free_fraction: no poles.
#   3. Pose: a random rotation about z (it keeps T = k) and a shift keeping the band in the frame.
#   4. Physics: `BandSim` derives the heights; up to data_max_pulls random pulls, then held or released.
#   5. Rejected draws (invalid start, truncation, over-stretch, unseen, out of frame) are tallied.
#   6. Observation: p, bar-p with normals, bar-p's FPS subset of N_p points (L_cns compares the views
#      at equal N_p: PointNet's max-pool depends on the count), the medial nodes and a query set.
# Arrays are in metres; the model's frame is applied per batch. One Generator per (data_seed, band
# type): the same seed and config give the same arrays bit for bit. The cache key hashes the Config
# sections in DATA_FIELDS (section 1).

DATA_FORMAT_VERSION = 3  # bump when the generator below (or the physics it runs) changes what it produces


# ------------------------------------------------------------------------------ one random state
def loop_length_xy(centres: np.ndarray) -> float:
    """x-y length of the closed centre line (n, 3): the length the simulator's springs see."""
    xy = centres[:, :2]
    return float(np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1).sum())


def stretched_loop(band: BandType, n: int, stretch: float, lobe_radius: float, half_twists: int):
    """`looped_centres` of x-y length `stretch` x the rest length, by secant steps on the half gap h
    (the length grows ~4 per unit of h): (centres (n, 3), h), or (None, h) if h <= 0."""
    target = stretch * band.rest_length
    h = (target - 2.0 * np.pi * lobe_radius) / 4.0
    if h <= 0.0:
        return None, h
    h_prev, err_prev = None, None
    for _ in range(8):
        c = looped_centres(n, h, lobe_radius, half_twists)
        err = loop_length_xy(c) - target
        if abs(err) < 1e-9 * target:
            break
        slope = 4.0 if h_prev is None or h == h_prev else (err - err_prev) / (h - h_prev)
        h_prev, err_prev = h, err
        h = h - err / slope
        if h <= 0.0:
            return None, h
    return c, h


def _translation(xy: np.ndarray, r: float, cfg: Config, rng: np.random.Generator) -> np.ndarray:
    """A random x-y shift (2,), |t_i| <= data_translation, keeping the band's box + margin in the
    frame; a band too large for that is centred in the frame instead."""
    c = np.asarray(cfg.frame_center[:2], dtype=float)
    room = cfg.frame_half_size - cfg.data_box_margin
    lo = (c - room) - (xy.min(axis=0) - r)  # smallest shift keeping the box inside
    hi = (c + room) - (xy.max(axis=0) + r)
    a, b = np.maximum(lo, -cfg.data_translation), np.minimum(hi, cfg.data_translation)
    t = np.where(a <= b, rng.uniform(a, np.maximum(a, b)), np.clip(0.0, lo, hi))
    return np.where(lo > hi, 0.5 * (lo + hi), t)  # too large to move: centred in the frame


def _pull(sim: BandSim, cfg: Config, rng: np.random.Generator) -> str | None:
    """One random pull: the open tip placed on a random particle closes and moves at a random
    velocity for 1..data_pull_steps control steps. Returns a truncation reason or None."""
    i = int(rng.integers(sim.n))
    xy = sim.xy()
    sim.gripper.position[:] = [xy[i, 0], xy[i, 1], sim.z[i]]  # place the tip (as bench_sim does)
    sim.gripper.body.position = (float(xy[i, 0]), float(xy[i, 1]))
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    if not sim.held.any():
        return "grasp: no particle between the jaws"
    heading, speed = rng.uniform(0.0, 2.0 * np.pi), cfg.v_max * rng.uniform(0.3, 1.0)
    v = speed * np.array([math.cos(heading), math.sin(heading), rng.uniform(0.0, 1.0)])
    for _ in range(int(rng.integers(1, cfg.data_pull_steps + 1))):  # once truncated, a step does nothing
        sim.gripper.command(v, np.zeros(3), True)
        sim.step()
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    return sim.truncation


def _release(sim: BandSim, cfg: Config) -> str | None:
    sim.gripper.command(np.zeros(3), np.zeros(3), False)
    for _ in range(cfg.data_settle_steps):
        sim.step()
    return sim.truncation


def random_band_state(band: BandType, cfg: Config, rng: np.random.Generator):
    """One random manipulated state: (dict, None) or (None, rejection reason).

    dict: centres (n, 3), obstacles (list of Obstacle), poles (2, 3) rows (x, y, radius) (zeros
    when free), twist, stretch, free, pulls, held."""
    n = particle_count(band, cfg, cfg.data_pole_radius[0])
    free = bool(rng.random() < cfg.data_free_fraction)
    k = int(rng.integers(-cfg.data_max_half_twists, cfg.data_max_half_twists + 1))
    stretch = 1.0 if free else float(rng.uniform(1.0, cfg.data_max_stretch))
    pole_r = float(rng.uniform(*cfg.data_pole_radius))
    rho = pole_r + band.r + cfg.data_lobe_clearance
    centres, h = stretched_loop(band, n, stretch, rho, k)
    if centres is None:
        return None, "shape: lobes longer than the band"
    angle = rng.uniform(0.0, 2.0 * np.pi)
    xy = rotate_xy(centres[:, :2], angle)
    t = _translation(xy, band.r, cfg, rng)
    centres = np.column_stack([xy + t, centres[:, 2]])
    pole_xy = rotate_xy(np.array([[-h, 0.0], [h, 0.0]]), angle) + t  # (2, 2)
    obstacles = [] if free else [Obstacle("cylinder", (float(x), float(y)), radius=pole_r,
                                          z_top=cfg.data_pole_height) for x, y in pole_xy]
    try:
        sim = BandSim(band, obstacles, cfg, centres=centres)
    except ValueError as e:
        return None, f"start: {e}"
    if sim.truncation:
        return None, f"start: {sim.truncation}"
    if sim.twist() != k:
        return None, "start: twist count differs from the half twists drawn"
    pulls = int(rng.integers(0, cfg.data_max_pulls + 1))
    for p in range(pulls):
        reason = _pull(sim, cfg, rng)
        if reason is None and (p < pulls - 1 or rng.random() < 0.5):
            reason = _release(sim, cfg)
        if reason:
            return None, reason.split(":")[0]
    final_stretch = sim.band_length() / band.rest_length
    if final_stretch > cfg.data_max_stretch + 1e-6:
        return None, "stretch: pulled beyond data_max_stretch"
    if sim.twist() != k:
        return None, "twist: changed during the pulls"
    poles = np.zeros((2, 3))
    if not free:
        poles[:, :2], poles[:, 2] = pole_xy, pole_r
    return {"centres": sim.centres(), "obstacles": obstacles, "poles": poles, "twist": k, "stretch": final_stretch,
            "free": free, "pulls": pulls, "held": bool(sim.gripper.closed and sim.held.any())}, None


# ------------------------------------------------------------------------------ queries
def query_box(complete: np.ndarray, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The uniform-query box (lo (3,), hi (3,)): bounding box of p-bar +- margin, in the frame cube."""
    c = np.asarray(cfg.frame_center, dtype=float)
    lo = np.maximum(complete.min(axis=0) - cfg.data_box_margin, c - cfg.frame_half_size)
    hi = np.minimum(complete.max(axis=0) + cfg.data_box_margin, c + cfg.frame_half_size)
    return lo, hi


def sample_queries(complete, normals, box_lo, box_hi, cfg: Config, rng: np.random.Generator) -> dict:
    """Fresh query set of one shape (metres): surface (Q_s, 3) + normals (Q_s, 3), a subset of p-bar
    (bar-Q of Eq. (3)); near (Q_n, 3) = p-bar points + N(0, sigma^2); uniform (Q_u, 3): a share
    data_uniform_frame_fraction uniform in the whole frame cube (the far field), the rest in the box."""
    m = len(complete)
    centre, half = np.asarray(cfg.frame_center, dtype=float), cfg.frame_half_size
    n_frame = round(cfg.data_uniform_frame_fraction * cfg.data_n_uniform)
    n_box = cfg.data_n_uniform - n_frame
    s = rng.choice(m, size=cfg.data_n_surface, replace=False)
    near = rng.choice(m, size=cfg.data_n_near, replace=cfg.data_n_near > m)
    return {"surface": complete[s], "normals": normals[s],
            "near": complete[near] + cfg.data_near_sigma * rng.standard_normal((cfg.data_n_near, 3)),
            "uniform": np.concatenate([rng.uniform(centre - half, centre + half, size=(n_frame, 3)),  # far field
                                       rng.uniform(box_lo, box_hi, size=(n_box, 3))])}


# ------------------------------------------------------------------------------ the data set
def check_data_config(cfg: Config) -> None:
    """ValueError naming the first data-set field out of its range."""
    lo, hi = cfg.data_pole_radius
    checks = [
        (cfg.data_max_stretch >= 1.0, f"data_max_stretch must be >= 1, got {cfg.data_max_stretch}"),
        (0 < lo <= hi, f"data_pole_radius must be (lo, hi) with 0 < lo <= hi, got {cfg.data_pole_radius}"),
        (0.0 <= cfg.data_free_fraction <= 1.0, f"data_free_fraction must be in [0, 1], got {cfg.data_free_fraction}"),
        (0.0 <= cfg.data_uniform_frame_fraction <= 1.0,
         f"data_uniform_frame_fraction must be in [0, 1], got {cfg.data_uniform_frame_fraction}"),
        (min(cfg.data_n_surface, cfg.data_n_near, cfg.data_n_uniform) >= 1,
         "data_n_surface, data_n_near and data_n_uniform must be >= 1"),
        (cfg.data_n_surface <= cfg.n_complete,
         f"data_n_surface ({cfg.data_n_surface}) exceeds n_complete ({cfg.n_complete})"),
        (cfg.data_max_half_twists >= 0 and cfg.data_max_pulls >= 0 and cfg.data_pull_steps >= 1,
         "data_max_half_twists, data_max_pulls must be >= 0 and data_pull_steps >= 1"),
    ]
    for ok, message in checks:
        if not ok:
            raise ValueError(message)


def _band_rng(band: BandType, seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), round(band.d_id * 1e4), round(band.d_csd * 1e4)])


def generate_pairs(band: BandType, cfg: Config, n_pairs: int, seed: int, log=None) -> dict:
    """n_pairs (partial, complete) pairs of one band type with everything the losses need.

    Arrays (N = n_pairs, metres): partial (N, N_p, 3), visible (N,) band pixels seen,
    complete (N, n_complete, 3), normals (N, n_complete, 3), complete_np (N, N_p, 3) its FPS subset,
    medial (N, n_medial, 3), near (N, Q_n, 3), uniform (N, Q_u, 3), box_lo / box_hi (N, 3),
    centres (N, n, 3), poles (N, 2, 3), twist (N,), stretch (N,), free (N,), pulls (N,), held (N,);
    rejections: JSON of the rejected draws by reason."""
    n_pairs = int(n_pairs)
    if n_pairs < 1:
        raise ValueError(f"n_pairs must be >= 1, got {n_pairs}")
    check_data_config(cfg)
    rng, camera = _band_rng(band, seed), DepthCamera(cfg)
    rows, rejected, attempts = [], {}, 0
    t0 = time.perf_counter()
    while len(rows) < n_pairs:
        attempts += 1
        if attempts > cfg.data_max_attempts * n_pairs:
            raise ValueError(f"{band}: only {len(rows)} of {n_pairs} pairs after {attempts - 1} draws; "
                             f"rejections {rejected}")
        state, reason = random_band_state(band, cfg, rng)
        if reason is None:
            c = state["centres"]
            partial, visible = camera.observe(c, band.r, state["obstacles"], cfg.n_points, return_visible_count=True)
            reason = None if visible else "camera: band entirely hidden"
        if reason is None:
            complete, normals = complete_cloud(c, band.r, cfg.n_complete, rng)
            if np.abs(normalise_frame(complete, cfg.frame_center, cfg.frame_half_size)).max() > 1.0:
                reason = "frame: band leaves the workspace frame"
        if reason is not None:
            rejected[reason] = rejected.get(reason, 0) + 1
            continue
        lo, hi = query_box(complete, cfg)
        q = sample_queries(complete, normals, lo, hi, cfg, rng)
        rows.append({"partial": partial, "visible": visible, "complete": complete, "normals": normals,
                     "complete_np": complete[farthest_point_sampling(complete, cfg.n_points)],
                     "medial": medial_axis(c, cfg.n_medial), "near": q["near"], "uniform": q["uniform"],
                     "box_lo": lo, "box_hi": hi, "centres": c,
                     **{k: state[k] for k in ("poles", "twist", "stretch", "free", "pulls", "held")}})
    data = {k: np.stack([np.asarray(r[k]) for r in rows]) for k in rows[0]}
    data["rejections"] = np.array(json.dumps(rejected, sort_keys=True))
    if log:
        log(f"[data] {band}: {n_pairs} pairs in {time.perf_counter() - t0:.1f} s "
            f"({attempts - n_pairs} draws rejected: {rejected})")
    return data


def dataset_cache_key(band: BandType, cfg: Config, n_pairs: int, seed: int) -> tuple[str, str]:
    """(canonical JSON of everything the data depend on, its 16-hex-digit SHA-256 prefix)."""
    config = {k: v for k, v in asdict(cfg).items() if k in DATA_FIELDS}  # the fields that can change the data
    key = json.dumps({"version": DATA_FORMAT_VERSION, "band": [band.d_id, band.d_csd], "n_pairs": int(n_pairs),
                      "seed": int(seed), "config": config}, sort_keys=True, default=list)
    return key, hashlib.sha256(key.encode()).hexdigest()[:16]


def dataset_path(band: BandType, cfg: Config, n_pairs: int | None = None, seed: int | None = None,
                 cache_dir=None) -> Path:
    """Where the data set of one band type is cached."""
    n_pairs = cfg.data_pairs_per_type if n_pairs is None else int(n_pairs)
    seed = cfg.data_seed if seed is None else int(seed)
    digest = dataset_cache_key(band, cfg, n_pairs, seed)[1]
    return Path(cfg.data_cache_dir if cache_dir is None else cache_dir) / f"{band}-{digest}.npz"


def load_or_generate_dataset(band: BandType, cfg: Config, n_pairs: int | None = None,
                             seed: int | None = None, cache_dir=None, log=print) -> dict:
    """The data set of one band type: loaded from `cache_dir/<band>-<key>.npz` when present and
    matching, else generated (`generate_pairs`) and written there atomically."""
    n_pairs = cfg.data_pairs_per_type if n_pairs is None else int(n_pairs)
    seed = cfg.data_seed if seed is None else int(seed)
    key = dataset_cache_key(band, cfg, n_pairs, seed)[0]
    path = dataset_path(band, cfg, n_pairs, seed, cache_dir)
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as f:
                data = {k: f[k] for k in f.files}
            if str(data.pop("cache_key")) == key:
                return data
            reason = "its key differs"
        except (OSError, ValueError, KeyError, EOFError) as e:
            reason = f"it is unreadable ({e})"
        if log:
            log(f"[data] regenerating {path}: {reason}")
    data = generate_pairs(band, cfg, n_pairs, seed, log=log)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
    np.savez(tmp, cache_key=np.array(key), **data)
    os.replace(tmp, path)
    return data


# =====================================================================================
# 10. Stage I pre-training loop: batches, progress, checkpoints, resumption (Sec. III-B)
# =====================================================================================
# `pretrain` trains INR with `pretrain_step` (Eq. (2)) on the pairs of the given band types.
# - A batch: pretrain_batch pairs without replacement, fresh queries per shape, all sets in the model's
#   frame (`normalise_frame`); complete = FPS subset of p-bar, surface = bar-Q, offsurface = Q \ bar-Q.
# - Adam's rate is set before each step by `stage1_learning_rate` (cosine to 0 over the run's horizon,
#   README, Deviations); the horizon is kept in the checkpoint, so a cosine run cannot be extended.
# - Output: out_dir/stage1.pt (last checkpoint, written atomically) and stage1_metrics.jsonl.
# - Resumption replays the same batches and noise: a resumed run ends bit for bit as an uninterrupted
#   one (tested); a checkpoint of another config, band types or seed raises a ValueError.
# - Ctrl-C is deferred to the end of the step, which is then checkpointed: a half-applied step is never
#   saved; a second Ctrl-C stops at once.
STAGE1_KIND = "inr-dom-stage1-checkpoint-v1"
CHECKPOINT_NAME, METRICS_NAME = "stage1.pt", "stage1_metrics.jsonl"
_TRAIN_KEYS = ("partial", "complete", "normals", "complete_np", "medial", "near", "uniform", "box_lo", "box_hi")


def stage1_dir(cfg: Config, root: str = "runs") -> str:
    """Directory of this config's Stage I checkpoint, keyed by Stage I fields only (`--task` reuses it)."""
    keep = {k: v for k, v in asdict(cfg).items() if k in STAGE1_FIELDS}
    keep["data_version"] = DATA_FORMAT_VERSION  # a new data set trains a new Stage I
    digest = hashlib.sha1(json.dumps(keep, sort_keys=True, default=str).encode()).hexdigest()[:10]
    return os.path.join(root, f"stage1-{digest}")


def _dataset_job(job) -> None:
    band, cfg = job
    load_or_generate_dataset(band, cfg)  # writes the cache file the parent then reads


def make_batch(data: dict, idx, cfg: Config, rng: np.random.Generator, resample: bool = True) -> dict:
    """A Stage I batch (dict of float32 tensors (B, ., 3), normalised frame) of the pairs `idx`."""
    rows = []
    for i in idx:
        if resample:
            q = sample_queries(data["complete"][i], data["normals"][i], data["box_lo"][i], data["box_hi"][i], cfg, rng)
        else:
            q = {"surface": data["complete"][i][: cfg.data_n_surface],
                 "normals": data["normals"][i][: cfg.data_n_surface],
                 "near": data["near"][i], "uniform": data["uniform"][i]}
        rows.append({"partial": data["partial"][i], "complete": data["complete_np"][i], "surface": q["surface"],
                     "normals": q["normals"], "offsurface": np.concatenate([q["near"], q["uniform"]]),  # Q \ bar-Q
                     "medial": data["medial"][i]})
    batch = {}
    for k in STAGE1_BATCH_KEYS:
        a = np.stack([row[k] for row in rows])  # (B, ., 3)
        if k != "normals":  # normals are directions: the frame map (shift + scale) keeps them
            a = normalise_frame(a, cfg.frame_center, cfg.frame_half_size)
        batch[k] = torch.as_tensor(a, dtype=torch.float32)
    return batch


def _band_list(band_types) -> list:
    return [[float(b.d_id), float(b.d_csd)] for b in band_types]


def check_stage1_config(cfg: Config) -> None:
    """ValueError naming a Stage I training field out of its range."""
    if cfg.pretrain_batch < 1 or cfg.pretrain_log_every < 1 or cfg.pretrain_ckpt_every < 1:
        raise ValueError("pretrain_batch, pretrain_log_every and pretrain_ckpt_every must be >= 1")
    if cfg.stage1_lr_schedule not in STAGE1_LR_SCHEDULES:
        raise ValueError(f"stage1_lr_schedule must be one of {STAGE1_LR_SCHEDULES}, got {cfg.stage1_lr_schedule!r}")
    if min(cfg.n_z, cfg.n_medial, cfg.n_complete, *cfg.encoder_widths, cfg.siren_width, cfg.hyper_hidden) < 1 \
            or not cfg.encoder_widths:
        raise ValueError("n_z, n_medial, n_complete, encoder_widths (non-empty), siren_width and hyper_hidden must be >= 1")


def stage1_data(cfg: Config, band_types: list, out_dir, steps: int, log: Callable) -> tuple[dict, Path, Path]:
    """Stage I's training arrays of all `band_types`, concatenated along the pair axis (metres), and
    out_dir's checkpoint and metrics paths, after the checks: a ValueError for a negative step count, no
    band type, a field out of its range, or a batch larger than the data set."""
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    check_stage1_config(cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not band_types:
        raise ValueError("pretrain needs at least one band type")
    missing = [b for b in band_types if not dataset_path(b, cfg).exists()]
    workers = min(resolve_workers(cfg), len(missing))
    if workers > 1:  # each band type has its own generator (`_band_rng`): the sets do not depend on this
        log(f"[data] generating {len(missing)} band types' data sets, {workers} at a time")
        list(parallel_map(_dataset_job, [(b, cfg) for b in missing], workers))
    sets = [load_or_generate_dataset(b, cfg, log=log) for b in band_types]
    data = {k: np.concatenate([s[k] for s in sets]) for k in _TRAIN_KEYS}
    if cfg.pretrain_batch > len(data["partial"]):
        raise ValueError(f"pretrain_batch ({cfg.pretrain_batch}) exceeds the data set ({len(data['partial'])} pairs)")
    return data, out / CHECKPOINT_NAME, out / METRICS_NAME


def stage1_learner(cfg: Config, seed: int):
    """The INR on its device, its Adam, and the two generators a step draws from (Sec. III-B)."""
    device = resolve_device(cfg)
    model = INR(cfg, seed).to(device)
    return (model, make_stage1_optimiser(model, cfg), np.random.default_rng(seed),  # batches and their queries
            torch.Generator().manual_seed(seed), device)  # the generator on the CPU: a checkpoint loads on any device


def stage1_checkpoint(cfg: Config, band_types: list, seed: int, step: int, model: INR, optimiser, rng, generator,
                      window: dict, horizon: int) -> dict:
    """Everything a resume needs after `step` steps: the checkpoint, one dict."""
    return {"kind": STAGE1_KIND, "config": asdict(cfg), "band_types": _band_list(band_types), "seed": int(seed),
            "step": int(step), "model": model.state_dict(), "optimiser": optimiser.state_dict(),
            "numpy_rng": rng.bit_generator.state, "torch_rng": generator.get_state(),
            "window": dict(window), "lr_horizon": int(horizon)}  # the window: a resumed run averages the same steps


def resume_stage1(ckpt_path: Path, metrics_path: Path, cfg: Config, band_types: list, seed: int, steps: int,
                  model: INR, optimiser, rng, generator, log: Callable) -> tuple[int, dict, int]:
    """Load `stage1_checkpoint`'s dict into model, Adam and generators, and cut the metrics records after
    it; returns (step, window, horizon). A ValueError for another run's checkpoint, or a cosine
    schedule that would have to be extended."""
    ckpt = load_checkpoint(str(ckpt_path), cfg, STAGE1_KIND, run={"band_types": _band_list(band_types), "seed": seed})
    model.load_state_dict(ckpt["model"])
    optimiser.load_state_dict(ckpt["optimiser"])
    rng.bit_generator.state = ckpt["numpy_rng"]
    generator.set_state(ckpt["torch_rng"])
    step, window = ckpt["step"], {k: list(v) for k, v in ckpt.get("window", {}).items()}
    horizon = int(ckpt.get("lr_horizon", steps))
    if cfg.stage1_lr_schedule != "constant" and step < steps != horizon:
        raise ValueError(f"checkpoint {ckpt_path} was planned for {horizon} steps and its {cfg.stage1_lr_schedule} "
                         f"learning rate ends there; continuing it to {steps} would change the schedule: resume "
                         f"with {horizon} steps, or use another out_dir or resume=False")
    _truncate_metrics(metrics_path, step)
    log(f"[stage1] resumed from {ckpt_path} at step {step}")
    if step > steps:
        log(f"[stage1] checkpoint is at step {step} > requested {steps}: returning it as is")
    return step, window, horizon


def sample_stage1_batch(data: dict, cfg: Config, rng: np.random.Generator, device: torch.device) -> dict:
    """pretrain_batch pairs drawn without replacement, as a `make_batch` on the model's device."""
    idx = rng.choice(len(data["partial"]), size=cfg.pretrain_batch, replace=False)
    batch = make_batch(data, idx, cfg, rng, resample=cfg.pretrain_resample_queries)
    return {k: v.to(device) for k, v in batch.items()}


def write_stage1_record(metrics, step: int, steps: int, window: dict, t_start: float, step0: int,
                        log: Callable) -> None:
    """One stage1_metrics.jsonl record, the window's mean losses since the last one, and its progress line."""
    elapsed = time.perf_counter() - t_start
    rate = (step - step0) / max(elapsed, 1e-9)
    rec = {"step": step, "elapsed_s": round(elapsed, 3), "it_per_s": round(rate, 3),
           **{k: float(np.mean(v)) for k, v in window.items()}}
    metrics.write(json.dumps(rec) + "\n")
    metrics.flush()
    log(f"[stage1] step {step}/{steps}  {rate:.2f} it/s  ETA {_format_eta((steps - step) / max(rate, 1e-9))}  "
        f"loss {rec['total']:.2f} (sdf {rec['sdf']:.2f} skel {rec['skel']:.3f} kl {rec['kl']:.2f} "
        f"weight {rec['weight']:.4f} cns {rec['cns']:.4f})")


def pretrain(cfg: Config, band_types=BAND_TYPES, out_dir="runs/stage1", steps: int | None = None,
             seed: int | None = None, resume: bool = True, log=print):
    """Stage I pre-training (Sec. III-B) on the data sets of `band_types`.

    Returns (model, records): the INR after `steps` optimiser steps (eval mode, CPU) and the metrics
    records of the whole run (out_dir/stage1_metrics.jsonl). With resume, continues out_dir/stage1.pt;
    a checkpoint of another run, or an unreadable one, raises a ValueError. Deterministic given seed."""
    steps = cfg.pretrain_steps if steps is None else int(steps)
    seed, band_types = cfg.seed if seed is None else int(seed), list(band_types)
    data, ckpt_path, metrics_path = stage1_data(cfg, band_types, out_dir, steps, log)
    model, optimiser, rng, generator, device = stage1_learner(cfg, seed)
    step, window, horizon = 0, {}, steps  # horizon: the steps the learning-rate schedule spans
    if resume and ckpt_path.exists():
        step, window, horizon = resume_stage1(ckpt_path, metrics_path, cfg, band_types, seed, steps, model,
                                              optimiser, rng, generator, log)
    elif metrics_path.exists():
        metrics_path.unlink()
    def save():
        save_checkpoint(str(ckpt_path), stage1_checkpoint(cfg, band_types, seed, step, model, optimiser, rng,
                                                          generator, window, horizon))

    t_start, step0, in_step = time.perf_counter(), step, False
    try:  # Ctrl-C waits for the end of the step (section 10)
        with _DeferredInterrupt() as interrupt, open(metrics_path, "a") as metrics:
            while step < steps:
                in_step = True
                batch = sample_stage1_batch(data, cfg, rng, device)
                for group in optimiser.param_groups:
                    group["lr"] = stage1_learning_rate(cfg, step, horizon)
                losses = pretrain_step(model, optimiser, batch, cfg, generator)  # Eq. (2)
                step, in_step = step + 1, False
                for k, v in losses.items():
                    window.setdefault(k, []).append(v)
                if step % cfg.pretrain_log_every == 0 or step == steps:
                    write_stage1_record(metrics, step, steps, window, t_start, step0, log)
                    window = {}
                if step % cfg.pretrain_ckpt_every == 0 or step == steps:
                    save()
                if interrupt.pending:
                    raise KeyboardInterrupt
            if step == step0 and not ckpt_path.exists():
                save()
    except KeyboardInterrupt:
        if not in_step:  # a half-applied step is never saved
            save()
        log(f"[stage1] interrupted inside step {step + 1}; the last checkpoint is kept" if in_step
            else f"[stage1] interrupted: checkpoint at step {step} in {ckpt_path}; rerun to resume")
        raise
    model.cpu().eval()  # surface extraction and Stage II's loading run from CPU tensors
    return model, [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]


# =====================================================================================
# 11. Reconstruction evaluation and the leave-one-out study (Sec. IV-A, Fig. occlusion recovery)
# =====================================================================================
# The paper scores the reconstruction of a held-out band type against its complete cloud with CD and
# EMD, leave-one-out over the nine types, for INR-DOM and INR-DOM -skel (lambda_1 = 0).
# - Reconstruction: `extract_surface_points` (Newton projection, in place of marching cubes) of the SDF
#   decoded from z = mu(p), in metres. CD is PCN's L1 Chamfer distance, EMD the exact assignment.
# - The target is a uniform random eval_points subset of p-bar; every set scored against it is
#   FPS-reduced to eval_points, the camera's rule (README, Deviations "Scores").
# - Floors: "copy-input" scores p itself (it lies on the surface, so it measures only what is missing);
#   "perfect" scores the rest of p-bar, the metric's resolution.
# - An extraction short of zero-level points after eval_extract_attempts tries (4x the candidates each:
#   a short fit's spurious zero sets capture most of them) fails: out of the means, counted in the table.
# - Randomness: sample i uses np.random.default_rng([seed, i]).


def spread_subset(points: np.ndarray, n: int) -> np.ndarray:
    """The n points (n, 3) of `points` chosen by farthest point sampling (how every scored set is reduced)."""
    return points[farthest_point_sampling(points, n)]


def reconstruct(model: INR, partial: np.ndarray, cfg: Config, m: int, rng: np.random.Generator):
    """The INR's reconstruction (m, 3) of the cloud `partial` in metres, FPS-reduced to m points, or None
    if each of cfg.eval_extract_attempts extractions found too few zero-level points on the observed
    component (a failure)."""
    p_n = normalise_frame(partial, cfg.frame_center, cfg.frame_half_size)
    for attempt in range(cfg.eval_extract_attempts):  # 4x the candidates on each retry
        c = cfg.replace(extract_candidates=cfg.extract_candidates * 4 ** attempt)
        try:
            rec = extract_surface_points(model, p_n, c, m * cfg.eval_dense_factor, rng)
        except ValueError:
            continue
        return spread_subset(denormalise_frame(rec, cfg.frame_center, cfg.frame_half_size), m)
    return None


def cd_emd(points: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """CD and EMD (metres) of a scored set against the target."""
    return chamfer_distance(points, target), earth_movers_distance(points, target)


def evaluate_reconstruction(model: INR, data: dict, cfg: Config, n_samples: int | None = None,
                            seed: int | None = None, keep_points: bool = False) -> dict:
    """Mean CD / EMD (metres) of the INR reconstruction and of the copy-input floor on `data`.

    Returns {"cd", "emd", "copy_cd", "copy_emd", "perfect_cd", "perfect_emd"} (means; "perfect":
    the rest of p-bar FPS-reduced, NaN if p-bar has < 2 eval_points points; the INR means over successful
    extractions), "failed" (extractions that found too few points), "n" (shapes scored) and the
    per-shape arrays "cd_each", "emd_each" (NaN where failed), "copy_cd_each", "copy_emd_each";
    with keep_points, also "reconstructions" and "targets": per shape, the scored point sets (m, 3)
    in metres (None where the extraction failed)."""
    for k in ("partial", "complete"):
        if k not in data:
            raise ValueError(f"evaluation data are missing {k!r}")
    seed = cfg.seed if seed is None else int(seed)
    n_samples = cfg.eval_samples if n_samples is None else int(n_samples)
    total = len(data["partial"])
    n = total if n_samples <= 0 else min(n_samples, total)
    m = int(cfg.eval_points)
    if m < 1 or cfg.eval_dense_factor < 1:
        raise ValueError(f"eval_points and eval_dense_factor must be >= 1, got {m}, {cfg.eval_dense_factor}")
    out = {f"{k}_each": np.full(n, np.nan) for k in ("cd", "emd", "copy_cd", "copy_emd", "perfect_cd", "perfect_emd")}
    kept: dict[str, list] = {"reconstructions": [], "targets": []}
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        partial = np.asarray(data["partial"][i], dtype=float)
        complete = np.asarray(data["complete"][i], dtype=float)
        if min(len(partial), len(complete)) < m:
            raise ValueError(f"cannot subsample {len(partial)} and {len(complete)} points to {m} "
                             "(eval_points too large)")
        perm = rng.permutation(len(complete))
        target = complete[perm[:m]]  # (m, 3), uniform by area
        copy = spread_subset(partial, m)
        if 2 * m <= len(complete):  # the rest of the true surface: a perfect reconstruction's
            perfect = spread_subset(complete[perm[m:]], m)  # score, the metric's resolution
            out["perfect_cd_each"][i], out["perfect_emd_each"][i] = cd_emd(perfect, target)
        out["copy_cd_each"][i], out["copy_emd_each"][i] = cd_emd(copy, target)
        rec = None if model is None else reconstruct(model, partial, cfg, m, rng)
        kept["targets"].append(target)
        kept["reconstructions"].append(rec)
        if rec is not None:
            out["cd_each"][i], out["emd_each"][i] = cd_emd(rec, target)
    ok = np.isfinite(out["cd_each"])
    out.update(n=n, failed=int(n - ok.sum()) if model is not None else 0,
               cd=finite_mean(out["cd_each"][ok]), emd=finite_mean(out["emd_each"][ok]),
               copy_cd=float(out["copy_cd_each"].mean()), copy_emd=float(out["copy_emd_each"].mean()),
               perfect_cd=float(np.mean(out["perfect_cd_each"])), perfect_emd=float(np.mean(out["perfect_emd_each"])))
    if keep_points:
        out.update(kept)
    return out


def finite_mean(values) -> float:
    """The mean of the finite values, NaN if there is none."""
    v = np.asarray(values, dtype=float)
    return float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else float("nan")


def _mm(x: float, failed: int = 0) -> str:
    s = "n/a" if not np.isfinite(x) else f"{1e3 * x:.2f}"
    return s + (f" ({failed} failed)" if failed else "")


def loo_table_markdown(rows: list) -> str:
    """Markdown table of the leave-one-out rows (CD / EMD in mm) plus the column means."""
    head = ("| held-out type | INR-DOM CD | INR-DOM EMD | INR-DOM -skel CD | INR-DOM -skel EMD "
            "| copy-input CD | copy-input EMD | perfect CD | perfect EMD |\n"
            "|---|---|---|---|---|---|---|---|---|\n")
    cols = ("cd", "emd", "noskel_cd", "noskel_emd", "copy_cd", "copy_emd", "perfect_cd", "perfect_emd")
    fails = {"cd": "failed", "emd": "failed", "noskel_cd": "noskel_failed", "noskel_emd": "noskel_failed"}
    body = "".join(f"| {r['band']} | " + " | ".join(_mm(r[c], r.get(fails.get(c), 0)) for c in cols)
                   + " |\n" for r in rows)
    means = [finite_mean([r[c] for r in rows]) for c in cols]  # NaN: every extraction of that type failed
    return head + body + "| **mean** | " + " | ".join(_mm(v) for v in means) + " |\n"


LOO_VARIANTS = {"full": {}, "noskel": {"lambda_skel": 0.0}}  # INR-DOM and INR-DOM -skel (Sec. IV-A)


def loo_run(band: BandType, variant: str, cfg: Config, band_types: list, out_dir: Path, steps: int,
            seed: int, log: Callable = print) -> dict:
    """One resumable leave-one-out run: pre-train `variant` on every type but `band`, score it on `band`."""
    t0 = time.perf_counter()
    c = cfg.replace(**LOO_VARIANTS[variant])
    model, _ = pretrain(c, [b for b in band_types if b != band], Path(out_dir) / str(band) / variant,
                        steps, seed, resume=True, log=log)
    ev = evaluate_reconstruction(model, load_or_generate_dataset(band, c, log=log), c, seed=seed)
    return {**ev, "seconds": time.perf_counter() - t0}


def _loo_job(job) -> dict:
    """`loo_run` in a worker process; its log is out_dir/<type>/<variant>/log.txt."""
    band, variant, _, _, out_dir, *_ = job
    return run_logged(os.path.join(out_dir, str(band), variant, "log.txt"), loo_run, *job)


def leave_one_out(cfg: Config, band_types=BAND_TYPES, held_out=None, steps: int | None = None,
                  seed: int | None = None, out_dir=None, workers: int = 1, log=print) -> dict:
    """Leave-one-out over band types (Sec. IV-A): for each held-out type (default: every type),
    pre-train INR-DOM and INR-DOM -skel (lambda_skel = 0) on the others for `steps` steps and score
    both, and the floors, on its pairs; the trainings run `workers` processes at a time.

    Returns {"rows": [...], "table": Markdown}. Runs live in out_dir/<type>/{full, noskel} and resume
    (a finished one is loaded); the default out_dir is keyed by the Stage I config like `stage1_dir`."""
    band_types = list(band_types)
    held_out = band_types if held_out is None else list(held_out)
    steps = cfg.pretrain_steps if steps is None else int(steps)
    seed = cfg.seed if seed is None else int(seed)
    out_dir = Path(out_dir if out_dir is not None
                   else stage1_dir(cfg.replace(pretrain_steps=steps, seed=seed), cfg.loo_dir))
    if unknown := [band for band in held_out if band not in band_types]:
        raise ValueError(f"held-out type {unknown[0]} is not among the band types")
    for band in band_types:  # build the data caches here, so that no two workers write one
        load_or_generate_dataset(band, cfg, log=log)
    jobs = [(band, variant, cfg, band_types, out_dir, steps, seed) for band in held_out for variant in LOO_VARIANTS]
    if workers > 1:
        log(f"[loo] {len(jobs)} trainings of {steps} steps, {workers} at a time; each logs to "
            f"{out_dir}/<type>/<variant>/log.txt")
    runs = (parallel_map(_loo_job, jobs, workers) if workers > 1 else (loo_run(*job, log=log) for job in jobs))
    scores, t0 = {}, time.perf_counter()
    for k, ((band, variant, *_), ev) in enumerate(zip(jobs, runs), 1):
        scores[(band, variant)] = ev
        eta = (len(jobs) - k) * (time.perf_counter() - t0) / k / 60
        log(f"[loo] {k}/{len(jobs)} {band} {variant}: CD {_mm(ev['cd'], ev['failed'])} / EMD "
            f"{_mm(ev['emd'])} mm (copy input {_mm(ev['copy_cd'])} / {_mm(ev['copy_emd'])} mm), "
            f"{ev['seconds']:.0f} s | ETA {eta:.0f} min")
    rows = []
    for band in held_out:
        full, noskel = scores[(band, "full")], scores[(band, "noskel")]
        rows.append({"band": str(band), **{k: full[k] for k in ("cd", "emd", "failed")},
                     **{f"noskel_{k}": noskel[k] for k in ("cd", "emd", "failed")},
                     **{k: full[k] for k in ("copy_cd", "copy_emd", "perfect_cd", "perfect_emd", "n")},
                     "seconds": full["seconds"] + noskel["seconds"]})
    table = loo_table_markdown(rows)
    log(table)
    return {"rows": rows, "table": table}


# =============================================================================
# 12. Stage II: SAC, contrastive key assignment and InfoNCE (Sec. III-C, IV-A)
# =============================================================================
# Stage II fine-tunes the Stage I encoder Phi while learning the policy with SAC plus InfoNCE (Eq. (6)),
# following CURL (Laskin et al. 2020); actor and critics take x = concat(s^p, z), z = Phi(p).
# - The critic owns the encoder (the critic loss and InfoNCE update it; the actor sees a detached z);
#   one EMA copy is both MoCo's key encoder (Eq. (6)) and the target critic's encoder, as in CURL.
# - Critic target: a' from the actor on the online encoder's z', Q' on the target encoder's z' (CURL).
# - The paper gives no momentum m: cl_momentum is CURL's (MoCo's 0.999 would freeze the target critic's
#   encoder too long). Embeddings are L2-normalised, so d_sg is a cosine and the largest d_sg is the
#   paper's "minimal start-and-goal distance"; InfoNCE's tau is MoCo's.
# - Keys are searched in a sample of B embedded fresh by the key encoder (README, Deviations), drawn from
#   their own generator so the -cl ablation sees the same RL batches; InfoNCE steps after SAC (CURL).
# - Sec. IV-B's RLPD option: half of each batch from demonstrations (`sample_mixed`; `--set ft_demos=0` off).
#   Four additions: RLPD's LayerNorm Q heads, a TD3+BC term on the demo rows, the same term on online rows
#   toward the cloned start's action (`bc_targets`), and inputs standardised by the demos' statistics (README).

# ----------------------------------------------------------------------------
# Dynamic time warping and InfoNCE
# ----------------------------------------------------------------------------
def _check_sequence(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"{name} must be a (T, D) sequence with T, D >= 1, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf")
    return x


def dtw_accumulated_cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Accumulated DTW cost (T_a, T_b): D[i, j] = |a_i - b_j|^2 + min(D[i-1, j-1], D[i-1, j], D[i, j-1])."""
    a = _check_sequence(a, "a")
    b = _check_sequence(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"a and b must have the same dimension D, got {a.shape[1]} and {b.shape[1]}")
    cost = cdist(a, b, "sqeuclidean")  # (T_a, T_b)
    acc = np.empty_like(cost)
    acc[0] = np.cumsum(cost[0])
    for i in range(1, cost.shape[0]):
        prev = acc[i - 1]
        tmp = cost[i].copy()
        tmp[0] += prev[0]
        tmp[1:] += np.minimum(prev[:-1], prev[1:])  # tmp[j] = c[i, j] + min(D[i-1, j-1], D[i-1, j])
        prefix = np.cumsum(cost[i])  # S[j] = sum_{l <= j} c[i, l]
        acc[i] = prefix + np.minimum.accumulate(tmp - prefix)  # D[i, j] = S[j] + min_{k <= j}(tmp[k] - S[k])
    return acc


def dtw_path(acc: np.ndarray) -> list[tuple[int, int]]:
    """Back-track the optimal warping path from an accumulated cost matrix (tslearn's rule)."""
    i, j = acc.shape[0] - 1, acc.shape[1] - 1
    path = [(i, j)]
    while i > 0 or j > 0:
        if i == 0:
            j -= 1
        elif j == 0:
            i -= 1
        else:
            step = int(np.argmin((acc[i - 1, j - 1], acc[i - 1, j], acc[i, j - 1])))
            i, j = (i - 1, j - 1) if step == 0 else (i - 1, j) if step == 1 else (i, j - 1)
        path.append((i, j))
    return path[::-1]


def info_nce(q: torch.Tensor, k_pos: torch.Tensor, k_neg: torch.Tensor, tau: float) -> torch.Tensor:
    """InfoNCE loss (Eq. 6) on L2-normalised embeddings, averaged over the batch.

    q, k_pos: (B, D); k_neg: (B, K, D). Returns -mean_b log softmax of the positive logit.
    """
    if k_pos.shape != q.shape or k_neg.ndim != 3 or k_neg.shape[::2] != q.shape or k_neg.shape[1] < 1:
        raise ValueError(f"q must be (B, D), k_pos (B, D) and k_neg (B, K >= 1, D), got {tuple(q.shape)}, "
                         f"{tuple(k_pos.shape)}, {tuple(k_neg.shape)}")  # else the keys may broadcast
    if not tau > 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    q, k_pos, k_neg = (F.normalize(x, dim=-1) for x in (q, k_pos, k_neg))
    pos = (q * k_pos).sum(-1, keepdim=True)  # (B, 1)
    neg = torch.einsum("bd,bkd->bk", q, k_neg)  # (B, K)
    logits = torch.cat([pos, neg], dim=1) / tau  # (B, 1 + K)
    target = torch.zeros(q.shape[0], dtype=torch.long, device=q.device)
    return F.cross_entropy(logits, target)  # Eq. (6), negated and averaged


@torch.no_grad()
def ema_update(key_net: nn.Module, net: nn.Module, m: float) -> None:
    """phi_key <- m phi_key + (1 - m) phi for parameters; buffers are copied (MoCo)."""
    if not 0.0 <= m <= 1.0:
        raise ValueError(f"momentum m must be in [0, 1], got {m}")
    key_params, params = dict(key_net.named_parameters()), dict(net.named_parameters())
    key_bufs, bufs = dict(key_net.named_buffers()), dict(net.named_buffers())
    for name, p in params.items():
        key_params[name].mul_(m).add_(p.detach(), alpha=1.0 - m)
    for name, b in bufs.items():
        key_bufs[name].copy_(b)


# ----------------------------------------------------------------------------
# Episode replay
# ----------------------------------------------------------------------------
class EpisodeRecorder:
    """Collects one episode step by step; `arrays()` gives EpisodeReplay.add_episode's arguments."""

    def __init__(self, obs0: dict):
        self.observed = {k: [np.asarray(obs0[k], dtype=np.float32)] for k in ("proprio", "points", "state")
                         if k in obs0}  # "state": the privileged row's (BandTaskEnv.true_state)
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.terminated: list[bool] = []

    def add(self, action: np.ndarray, reward: float, terminated: bool, next_obs: dict) -> None:
        self.actions.append(np.asarray(action, dtype=np.float32))
        self.rewards.append(float(reward))
        self.terminated.append(bool(terminated))
        for k, seq in self.observed.items():
            seq.append(np.asarray(next_obs[k], dtype=np.float32))

    def __len__(self) -> int:
        return len(self.actions)

    def arrays(self, state: bool = False) -> dict:
        """EpisodeReplay.add_episode's arguments; with `state`, the privileged state too."""
        out = {"proprio": np.stack(self.observed["proprio"]),  # (T + 1, P)
               "points": np.stack(self.observed["points"]) if "points" in self.observed else None,  # (T + 1, N_p, 3)
               "actions": np.stack(self.actions),  # (T, A)
               "rewards": np.asarray(self.rewards, dtype=np.float32),  # (T,)
               "terminated": np.asarray(self.terminated, dtype=bool)}  # (T,)
        return {**out, "state": np.stack(self.observed["state"])} if state else out  # (T + 1, S)


class EpisodeReplay:
    """Replay buffer of whole episodes, at most `capacity_episodes` (the oldest is dropped).

    Episode e of T steps holds proprio (T + 1, P), points (T + 1, N_p, 3) or none (state-only),
    actions (T, A), rewards (T,), terminated (T,). Each episode gets a unique increasing id.
    """

    def __init__(self, capacity_episodes: int, proprio_dim: int, action_dim: int,
                 n_points: int | None):
        self.capacity = capacity_episodes
        self.proprio_dim, self.action_dim, self.n_points = proprio_dim, action_dim, n_points
        self.episodes: list[dict] = []
        self.episode_ids: list[int] = []
        self._next_id = 0
        self._starts = np.zeros(0, dtype=np.int64)  # first global transition index of each episode

    @classmethod
    def from_config(cls, cfg: Config, proprio_dim: int, action_dim: int, n_points: int | None):
        return cls(cfg.replay_capacity_episodes, proprio_dim, action_dim, n_points)

    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def n_transitions(self) -> int:
        return int(sum(len(e["actions"]) for e in self.episodes))

    def add_episode(self, proprio, actions, rewards, terminated, points=None) -> int:
        """Store one finished episode; returns its id."""
        actions = np.asarray(actions, dtype=np.float32)
        proprio = np.asarray(proprio, dtype=np.float32)
        rewards = np.asarray(rewards, dtype=np.float32)
        terminated = np.asarray(terminated, dtype=bool)
        ep = {"proprio": proprio, "actions": actions, "rewards": rewards, "terminated": terminated}
        if self.n_points is not None:
            ep["points"] = np.asarray(points, dtype=np.float32)
        self.episodes.append(ep)
        self.episode_ids.append(self._next_id)
        self._next_id += 1
        if len(self.episodes) > self.capacity:
            self.episodes.pop(0)
            self.episode_ids.pop(0)
        self._starts = np.cumsum([0] + [len(e["actions"]) for e in self.episodes[:-1]]).astype(np.int64)
        return self.episode_ids[-1]

    def state_dict(self) -> dict:
        """A copy that later add_episode calls leave alone (episode arrays are never mutated)."""
        return self._copied(self.__dict__)

    def load_state_dict(self, state: dict) -> None:
        self.__dict__.update(self._copied(state))

    @staticmethod
    def _copied(state: dict) -> dict:
        return {**state, "episodes": list(state["episodes"]), "episode_ids": list(state["episode_ids"])}

    def sample_transitions(self, batch: int, rng: np.random.Generator) -> dict:
        """Uniform sample of `batch` transitions (with replacement), float32 numpy arrays."""
        return self.transitions(rng.integers(self.n_transitions, size=batch))

    def transitions(self, idx: np.ndarray) -> dict:
        """The transitions at global indices idx (in buffer order), float32 numpy arrays."""
        pos = np.searchsorted(self._starts, idx, side="right") - 1
        t = idx - self._starts[pos]
        eps = [self.episodes[p] for p in pos]
        out = {
            "proprio": np.stack([e["proprio"][s] for e, s in zip(eps, t)]),  # (B, P)
            "actions": np.stack([e["actions"][s] for e, s in zip(eps, t)]),  # (B, A)
            "rewards": np.array([e["rewards"][s] for e, s in zip(eps, t)], dtype=np.float32),  # (B,)
            "terminated": np.array([e["terminated"][s] for e, s in zip(eps, t)], dtype=np.float32),
            "next_proprio": np.stack([e["proprio"][s + 1] for e, s in zip(eps, t)]),
        }
        if self.n_points is not None:
            out["points"] = np.stack([e["points"][s] for e, s in zip(eps, t)])  # (B, N_p, 3)
            out["next_points"] = np.stack([e["points"][s + 1] for e, s in zip(eps, t)])
        return out


def sample_mixed(online_buffer: EpisodeReplay, demo_buffer: EpisodeReplay, batch: int,
                 rng: np.random.Generator, demo_fraction: float) -> dict:
    """RLPD batch: round(demo_fraction * batch) transitions from demonstrations, the rest online;
    "demo" (B,) marks the demonstration rows with 1."""
    n_demo = round(demo_fraction * batch)
    parts = [{**buf.sample_transitions(n, rng), "demo": np.full(n, float(is_demo), np.float32)}
             for buf, n, is_demo in ((demo_buffer, n_demo, True), (online_buffer, batch - n_demo, False))
             if n > 0]
    if len(parts) == 1:
        return parts[0]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# ----------------------------------------------------------------------------
# Contrastive key assignment (Sec. III-C)
# ----------------------------------------------------------------------------
def start_goal_similarity(z_i: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """d_sg(E^i, E^j) = z_1^i . z_1^j + z_T^i . z_T^j for all j (Sec. III-C): (n_ep,)."""
    return first @ z_i[0] + last @ z_i[-1]


def dtw_time_map(path: list[tuple[int, int]], length: int) -> np.ndarray:
    """For each t < length, the lower median of the j matched to t on a DTW path. (length,)"""
    p = np.asarray(path, dtype=np.int64)  # (L, 2), p[:, 0] non-decreasing
    t = np.arange(length)
    lo = np.searchsorted(p[:, 0], t, side="left")
    hi = np.searchsorted(p[:, 0], t, side="right") - 1
    return p[(lo + hi) // 2, 1]


def match_episode(z_seqs: list[np.ndarray], i: int, top_m: int) -> tuple[int, np.ndarray]:
    """Positive episode j != i for episode i and its time map t -> t' (Sec. III-C): the top-M
    other episodes by d_sg, then the one with the smallest DTW distance. z_seqs: (T_j, N_z) each."""
    first = np.stack([z[0] for z in z_seqs])  # (n_ep, N_z)
    last = np.stack([z[-1] for z in z_seqs])
    sim = start_goal_similarity(z_seqs[i], first, last)  # (n_ep,)
    sim[i] = -np.inf
    candidates = np.argsort(-sim, kind="stable")[:min(top_m, len(z_seqs) - 1)]
    accs = {int(j): dtw_accumulated_cost(z_seqs[i], z_seqs[j]) for j in candidates}
    best = min(accs, key=lambda j: accs[j][-1, -1])  # ties: the first by d_sg
    return best, dtw_time_map(dtw_path(accs[best]), len(z_seqs[i]))


def key_frames(n_obs: int, n_frames: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted indices of the observations to embed: o_0, o_T (d_sg needs them), n_frames - 2 random."""
    if n_obs <= n_frames:
        return np.arange(n_obs)
    inner = rng.choice(np.arange(1, n_obs - 1), size=n_frames - 2, replace=False)
    return np.concatenate([[0], np.sort(inner), [n_obs - 1]])


def draw_episodes(is_demo: np.ndarray, lengths: np.ndarray, n: int, demo_fraction: float,
                  rng: np.random.Generator, exclude: tuple | np.ndarray = ()) -> np.ndarray:
    """n distinct episodes drawn as sample_mixed draws transitions (demo_fraction, length-weighted)."""
    free = np.ones(len(lengths), dtype=bool)
    free[np.asarray(exclude, dtype=np.int64)] = False
    n_demo_free, n_online_free = int((free & is_demo).sum()), int((free & ~is_demo).sum())
    n_demo = min(n_demo_free, max(round(demo_fraction * n), n - n_online_free))
    picks = [np.zeros(0, dtype=np.int64)]
    for mask, k in ((free & is_demo, n_demo), (free & ~is_demo, min(n_online_free, n - n_demo))):
        if k > 0:
            idx = np.flatnonzero(mask)
            picks.append(rng.choice(idx, size=k, replace=False, p=lengths[idx] / lengths[idx].sum()))
    return np.concatenate(picks)


def assign_keys(online: EpisodeReplay, demos: EpisodeReplay, embed_fn: Callable[[np.ndarray], np.ndarray],
                rng: np.random.Generator, cfg: Config) -> dict:
    """Queries and their positive and negative keys for one InfoNCE step (Sec. III-C, Eq. 6).

    B is the online episodes plus the demonstrations (which move the band, so DTW has something to
    align). B' (cfg.cl_episodes) and a search pool (cfg.cl_pool, B' included) are drawn from B as the
    RL batch is; cfg.cl_frames observations of each pool episode are embedded now by embed_fn (the
    current key encoder). A query is a B' observation at a uniform time t; its positive, the
    observation DTW matches to t's nearest embedded one in match_episode's episode; its negatives,
    embedded observations of B' episodes other than those two (of the pool if B' has none).
    Returns "query" (B, N_p, 3), "positive_z" (B, N_z), "negative_z" (B, K, N_z), the episode ids and
    observation indices of all three, and "batch_episodes" (B'; a demonstration's id is -1 - its id).
    """
    episodes = demos.episodes + online.episodes
    if len(episodes) < 3:
        raise ValueError("key assignment needs three episodes in B (query, positive, negative)")
    ids = np.array([-1 - e for e in demos.episode_ids] + list(online.episode_ids))
    is_demo = np.arange(len(episodes)) < len(demos)
    lengths = np.array([len(e["actions"]) for e in episodes], dtype=np.float64)
    batch = draw_episodes(is_demo, lengths, min(cfg.cl_episodes, len(episodes)), cfg.rlpd_demo_fraction, rng)
    rest = draw_episodes(is_demo, lengths, min(cfg.cl_pool, len(episodes)) - len(batch),
                         cfg.rlpd_demo_fraction, rng, exclude=batch)
    pool = np.concatenate([batch, rest])  # B' first
    frames = [key_frames(int(lengths[e]) + 1, cfg.cl_frames, rng) for e in pool]
    clouds = np.concatenate([episodes[e]["points"][f] for e, f in zip(pool, frames)]).astype(np.float32)
    z = np.asarray(embed_fn(clouds), dtype=np.float64)  # (sum of frames, N_z)
    z /= np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
    offsets = np.cumsum([0] + [len(f) for f in frames])
    z_seqs = [z[offsets[e]:offsets[e + 1]] for e in range(len(pool))]
    matches = [match_episode(z_seqs, a, cfg.cl_top_m) for a in range(len(batch))]

    B, K = cfg.cl_batch, cfg.cl_negatives
    q_ep = rng.integers(len(batch), size=B)  # pool index of each query's episode
    q_t = (rng.random(B) * (lengths[pool[q_ep]] + 1)).astype(np.int64)  # uniform over o_0..o_T
    q_f = np.array([np.abs(frames[a] - t).argmin() for a, t in zip(q_ep, q_t)])  # nearest embedded
    p_ep = np.array([matches[a][0] for a in q_ep])
    p_f = np.array([matches[a][1][f] for a, f in zip(q_ep, q_f)])
    owner = np.repeat(np.arange(len(pool)), np.diff(offsets))  # pool episode of each embedded row
    n_row = np.empty((B, K), dtype=np.int64)
    for b in range(B):
        allowed = (owner != q_ep[b]) & (owner != p_ep[b])
        in_batch = allowed & (owner < len(batch))
        n_row[b] = rng.choice(np.flatnonzero(in_batch if in_batch.any() else allowed), size=K)
    p_row = offsets[p_ep] + p_f
    row_episode = ids[pool[owner]]
    row_t = np.concatenate(frames)
    query = np.stack([episodes[pool[a]]["points"][t] for a, t in zip(q_ep, q_t)]).astype(np.float32)
    return {
        "query": query, "positive_z": z[p_row].astype(np.float32),  # (B, N_p, 3), (B, N_z)
        "negative_z": z[n_row].astype(np.float32),  # (B, K, N_z)
        "query_episode": ids[pool[q_ep]], "query_t": q_t,
        "positive_episode": row_episode[p_row], "positive_t": row_t[p_row],
        "negative_episode": row_episode[n_row], "negative_t": row_t[n_row], "batch_episodes": ids[batch],
    }


# ----------------------------------------------------------------------------
# Soft actor-critic with an encoder (Sec. III-C)
# ----------------------------------------------------------------------------
class LayerNorm(nn.LayerNorm):
    """nn.LayerNorm, its affine part as plain ops (the fused kernel's gradients depend on the thread count)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x, self.normalized_shape, eps=self.eps) * self.weight + self.bias


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int, layer_norm: bool = False) -> nn.Sequential:
    """Linear-ReLU stack; with layer_norm, Linear-LayerNorm-ReLU (RLPD's critic)."""
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(in_dim, h), *([LayerNorm(h)] if layer_norm else []), nn.ReLU()]
        in_dim = h
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


def embed_mean(encoder: nn.Module, points: torch.Tensor) -> torch.Tensor:
    """z for Stage II: the encoder's output if a tensor; mu if it returns (z, mu, logvar)."""
    out = encoder(points)
    if isinstance(out, torch.Tensor):
        return out
    return out[1]  # (z, mu, logvar)


class Standardise(nn.Module):
    """x -> (x - mean) / std with fixed statistics, buffers of the state dict: the identity until `fit`.
    A feature the demos hold constant is only centred: it tells the clone nothing, and scaled up, its
    online change (a turn the expert never made) would swamp x."""

    def __init__(self, dim: int, floor: float = 1e-2):
        super().__init__()
        self.floor = floor  # below it a feature counts as constant in the demos
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, x: np.ndarray) -> None:  # (T, in_dim), in float64: the same statistics at any thread count
        std = x.std(0)
        self.mean.copy_(torch.as_tensor(x.mean(0)))
        self.std.copy_(torch.as_tensor(np.where(std < self.floor, 1.0, std)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy on x = concat(s^p, z)."""

    def __init__(self, in_dim: int, action_dim: int, cfg: Config):
        super().__init__()
        self.inputs = Standardise(in_dim)
        self.net = mlp(in_dim, cfg.sac_hidden, 2 * action_dim)
        self.log_std_min, self.log_std_max = cfg.sac_log_std_min, cfg.sac_log_std_max

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw = self.net(self.inputs(x)).chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(raw) + 1)
        return mean, log_std

    def sample(self, x: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action a = tanh(u) and log pi(a | x) with the tanh correction. (B, A), (B,)"""
        mean, log_std = self(x)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype).to(mean.device)  # a CPU generator
        u = mean + log_std.exp() * eps
        log_gauss = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_det = (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)  # log(1 - tanh(u)^2)
        return torch.tanh(u), log_gauss - log_det


class TwinQ(nn.Module):
    """Two Q heads on concat(x, a)."""

    def __init__(self, in_dim: int, action_dim: int, cfg: Config):
        super().__init__()
        self.inputs = Standardise(in_dim)
        self.q1 = mlp(in_dim + action_dim, cfg.sac_hidden, 1, cfg.sac_critic_layer_norm)
        self.q2 = mlp(in_dim + action_dim, cfg.sac_hidden, 1, cfg.sac_critic_layer_norm)

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        xa = torch.cat([self.inputs(x), a], dim=-1)
        return self.q1(xa).squeeze(-1), self.q2(xa).squeeze(-1)


class SACAgent:
    """SAC on (s^p, z) with a critic-owned encoder, an EMA key/target encoder and InfoNCE.

    encoder_factory() builds the encoder module (e.g. the Stage I PointNet-VAE with its weights);
    embed(module, points (B, N_p, 3)) -> z (B, N_z). encoder_factory=None: state-only agent.
    `seed` fixes the network initialisation and the policy noise (a private torch.Generator).
    The encoders are used in whatever train/eval mode they are in (the agent never toggles it).
    optimisers=False builds an agent that only acts (GreedyPolicy's, in evaluation workers).
    """

    def __init__(self, proprio_dim: int, action_dim: int, cfg: Config,
                 encoder_factory: Callable[[], nn.Module] | None = None,
                 embed: Callable[[nn.Module, torch.Tensor], torch.Tensor] = embed_mean, *, seed: int,
                 optimisers: bool = True):
        self.cfg, self.proprio_dim, self.action_dim, self.embed = cfg, proprio_dim, action_dim, embed
        self.has_encoder = encoder_factory is not None
        in_dim = proprio_dim + (cfg.n_z if self.has_encoder else 0)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.encoder = encoder_factory() if self.has_encoder else None
            self.actor = Actor(in_dim, action_dim, cfg)
            self.critic = TwinQ(in_dim, action_dim, cfg)
        self.device = device = resolve_device(cfg)
        for net in (self.encoder, self.actor, self.critic):
            if net is not None:
                net.to(device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.encoder_target = copy.deepcopy(self.encoder).requires_grad_(False) if self.has_encoder else None
        self.log_alpha = torch.tensor(math.log(cfg.sac_init_alpha), requires_grad=True, device=device)
        if optimisers:  # an agent that only acts skips them (torch's first Adam imports its compiler)
            encoder = [{"params": list(self.encoder.parameters()), "lr": cfg.sac_lr_encoder}] if self.has_encoder else []
            self.critic_opt = torch.optim.Adam([{"params": list(self.critic.parameters())}, *encoder], lr=cfg.sac_lr_critic)
            self.cl_opt = torch.optim.Adam(self.encoder.parameters(), lr=cfg.sac_lr_encoder) if self.has_encoder else None
            self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.sac_lr_actor)
            self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.sac_lr_alpha)
        self.target_entropy = -float(action_dim)  # -|A|
        self.generator = torch.Generator().manual_seed(seed)  # on the CPU: a checkpoint loads on any device
        self.n_updates = 0
        self.clone_only_updates = 0  # the first updates in which the actor only clones (fine_tune sets it)
        self.anchor: Actor | None = None  # the cloned start's actor, frozen (make_anchor; sac_anchor)
        self.anchor_encoder: nn.Module | None = None  # and the encoder it was cloned on

    def tensor(self, a) -> torch.Tensor:
        """An array as a float32 tensor on the agent's device."""
        return torch.as_tensor(np.asarray(a, dtype=np.float32), device=self.device)

    @property
    def alpha(self) -> float:
        return self.log_alpha.detach().exp().item()

    def _z(self, encoder: nn.Module, points: torch.Tensor) -> torch.Tensor:
        return self.embed(encoder, points)

    def _features(self, proprio: torch.Tensor, points: torch.Tensor | None, encoder: nn.Module | None):
        if not self.has_encoder:
            return proprio
        return torch.cat([proprio, self._z(encoder, points)], dim=-1)  # (B, P + N_z)

    @torch.no_grad()
    def act(self, obs: dict, deterministic: bool) -> np.ndarray:
        """Action (A,) in [-1, 1] for one observation; tanh(mean) if deterministic."""
        proprio = self.tensor(obs["proprio"]).reshape(1, self.proprio_dim)
        points = None
        if self.has_encoder:
            pts = np.asarray(obs["points"], dtype=np.float32)
            points = self.tensor(pts)[None]  # (1, N_p, 3)
        x = self._features(proprio, points, self.encoder)
        if deterministic:
            a = torch.tanh(self.actor(x)[0])
        else:
            a = self.actor.sample(x, self.generator)[0]
        return a[0].cpu().numpy().astype(np.float32)

    @torch.no_grad()
    def key_embeddings(self, points: np.ndarray, chunk: int = 256) -> np.ndarray:
        """Key-encoder embeddings of clouds (T, N_p, 3) -> (T, N_z), for assign_keys."""
        pts = self.tensor(points)
        return torch.cat([self._z(self.encoder_target, pts[s:s + chunk])
                          for s in range(0, len(pts), chunk)]).cpu().numpy()

    def _tensors(self, batch: dict) -> dict:
        keys = ["proprio", "actions", "rewards", "terminated", "next_proprio"]
        keys += ["points", "next_points"] if self.has_encoder else []
        keys += ["demo"] if "demo" in batch else []  # optional: 1 on demonstration rows (sample_mixed)
        t = {k: self.tensor(batch[k]) for k in keys}
        B, rows = len(t["proprio"]), {k: tuple(t[k].shape) for k in ("rewards", "terminated", "demo") if k in t}
        if set(rows.values()) != {(B,)}:  # a (B, 1) column would broadcast the Bellman target to (B, B)
            raise ValueError(f"batch rewards, terminated and demo must be (B,) = ({B},), got {rows}")
        return t

    def critic_loss(self, t: dict) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Soft Bellman loss of both Q heads; also returns z (B, N_z) of the online encoder."""
        with torch.no_grad():
            x2 = self._features(t["next_proprio"], t.get("next_points"), self.encoder)
            x2_target = self._features(t["next_proprio"], t.get("next_points"), self.encoder_target)
        z = self._z(self.encoder, t["points"]) if self.has_encoder else None
        x = t["proprio"] if z is None else torch.cat([t["proprio"], z], dim=-1)
        return self.bellman_loss(x, t["actions"], t["rewards"], t["terminated"], x2, x2_target), z

    def bellman_loss(self, x: torch.Tensor, a: torch.Tensor, r: torch.Tensor, done: torch.Tensor,
                     x2: torch.Tensor, x2_target: torch.Tensor) -> torch.Tensor:
        """sum_i (Q_i(x, a) - y)^2 with y = r + gamma (1 - done) (min Q_target(x2', a2) - alpha log pi(a2 | x2))."""
        with torch.no_grad():
            a2, logp2 = self.actor.sample(x2, self.generator)
            q2_target = torch.min(*self.critic_target(x2_target, a2)) - self.alpha * logp2
            y = r + self.cfg.sac_gamma * (1.0 - done) * q2_target
        q1, q2 = self.critic(x, a)
        return F.mse_loss(q1, y) + F.mse_loss(q2, y)

    def actor_loss(self, proprio: torch.Tensor, z: torch.Tensor | None, targets: torch.Tensor | None = None,
                   weight: torch.Tensor | None = None, clone_only: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """E[alpha log pi - min Q] on a detached z, plus TD3+BC's sac_bc_weight x mean|Q| x the
        weighted mean over rows of mean_A (tanh(mean) - target)^2 (README, Deviations); targets and
        weight: the demo actions and the demo column, or `bc_targets`; clone_only: that error alone."""
        x = proprio if z is None else torch.cat([proprio, z.detach()], dim=-1)
        a, logp = self.actor.sample(x, self.generator)
        q = torch.min(*self.critic(x, a))
        loss = (self.alpha * logp - q).mean()
        if weight is not None and (self.cfg.sac_bc_weight > 0 or clone_only) and weight.sum() > 0:
            error = (torch.tanh(self.actor(x)[0]) - targets).pow(2).mean(-1)  # (B,) TD3+BC's mse
            bc = (error * weight).sum() / weight.sum()
            loss = bc if clone_only else loss + self.cfg.sac_bc_weight * q.abs().mean().detach() * bc
        return loss, logp

    @torch.no_grad()
    def demo_features(self, demos: EpisodeReplay, chunk: int = 256) -> dict:
        """Every demo transition's x = (s^p, z), z by the online encoder as it is now, and x' of the
        next observation, with a, r, done and the Monte-Carlo return G: the cloned start's fixed inputs."""
        xs, x2s = [], []
        for e in demos.episodes:
            proprio = self.tensor(e["proprio"])  # (T + 1, P)
            if self.has_encoder:
                pts = self.tensor(e["points"])  # (T + 1, N_p, 3)
                z = torch.cat([self._z(self.encoder, pts[s:s + chunk]) for s in range(0, len(pts), chunk)])
                proprio = torch.cat([proprio, z], dim=-1)
            xs.append(proprio[:-1])
            x2s.append(proprio[1:])
        rows = {k: self.tensor(np.concatenate([e[k] for e in demos.episodes])) for k in ("actions", "rewards", "terminated")}
        returns = self.tensor(np.concatenate([discounted_returns(e["rewards"], self.cfg.sac_gamma) for e in demos.episodes]))
        return {"x": torch.cat(xs), "next_x": torch.cat(x2s), **rows, "returns": returns}  # (T_all, .)

    def standardise_inputs(self, x: torch.Tensor) -> None:
        """Fit the actor's and the Q heads' (and target heads') input standardisation to features x (T, in_dim)."""
        x = x.double().cpu().numpy()
        for net in (self.actor, self.critic, self.critic_target):
            net.inputs.fit(x)

    def clone_step(self, f: dict) -> dict:
        """One step of the behaviour-cloned start on demo rows of fixed features (demo_features): each
        Q head regresses the demos' Monte-Carlo return G (no bootstrap, so no drift from actions the demos
        never took), and the actor's tanh(mean) regresses the demo actions, mean_A (tanh(mean) - a)^2."""
        c = {k: v[:self.cfg.sac_batch_size] for k, v in f.items()}  # the critic at the online batch size
        q1, q2 = self.critic(c["x"], c["actions"])
        critic_loss = F.mse_loss(q1, c["returns"]) + F.mse_loss(q2, c["returns"])
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        ema_update(self.critic_target, self.critic, 1.0 - self.cfg.sac_tau)
        bc = (torch.tanh(self.actor(f["x"])[0]) - f["actions"]).pow(2).mean()
        self.actor_opt.zero_grad()
        bc.backward()
        self.actor_opt.step()
        return {"critic_loss": critic_loss.item(), "bc_loss": bc.item()}

    def make_anchor(self) -> None:
        """Frozen copies of actor and encoder as they are now: `bc_targets`' anchor (sac_anchor)."""
        self.anchor = copy.deepcopy(self.actor).requires_grad_(False)
        self.anchor_encoder = copy.deepcopy(self.encoder).requires_grad_(False) if self.has_encoder else None

    @torch.no_grad()
    def bc_targets(self, t: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Each row's BC target and weight: the demo action on demo rows and, with an anchor, the cloned
        start's action on online rows, read by its own encoder so the online encoder's drift is undone
        (README, Deviations). (B, A), (B,)"""
        if self.anchor is None or "demo" not in t:
            return t["actions"], t.get("demo")
        x = self._features(t["proprio"], t.get("points"), self.anchor_encoder)
        anchor = torch.tanh(self.anchor(x)[0])
        return torch.where(t["demo"][:, None] > 0, t["actions"], anchor), torch.ones_like(t["demo"])

    def contrastive_loss(self, cb: dict) -> torch.Tensor:
        """InfoNCE (Eq. 6): queries by the online encoder; the keys came from the key encoder."""
        query, z_pos, z_neg = self.tensor(cb["query"]), self.tensor(cb["positive_z"]), self.tensor(cb["negative_z"])
        return info_nce(self._z(self.encoder, query), z_pos, z_neg, self.cfg.cl_tau)

    def _encoder_grad_norm(self) -> float:
        return torch.linalg.vector_norm(torch.stack(
            [p.grad.norm() for p in self.encoder.parameters() if p.grad is not None])).item()

    def update(self, batch: dict, contrastive_batch: dict | None = None) -> dict:
        """One SAC step, then (given keys) the encoder's own InfoNCE step, as CURL orders them.
        Returns losses as floats and, with keys, the encoder gradient norms of both losses."""
        cfg = self.cfg
        t = self._tensors(batch)
        critic_loss, z = self.critic_loss(t)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        logs = {"critic_loss": critic_loss.item()}
        if self.has_encoder:
            logs["grad_rl"] = self._encoder_grad_norm()
        self.critic_opt.step()

        actor_loss, logp = self.actor_loss(t["proprio"], z, *self.bc_targets(t),
                                           clone_only=self.n_updates < self.clone_only_updates)
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()

        alpha_loss = (-self.log_alpha.exp() * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()

        if contrastive_batch is not None:
            nce = self.contrastive_loss(contrastive_batch)
            self.cl_opt.zero_grad()
            nce.backward()
            logs.update(infonce_loss=nce.item(), grad_nce=self._encoder_grad_norm())
            logs["grad_ratio"] = logs["grad_rl"] / max(logs["grad_nce"], 1e-12)
            self.cl_opt.step()

        ema_update(self.critic_target, self.critic, 1.0 - cfg.sac_tau)
        if self.has_encoder:
            ema_update(self.encoder_target, self.encoder, cfg.cl_momentum)
        self.n_updates += 1
        logs.update(actor_loss=actor_loss.item(), alpha_loss=alpha_loss.item(), alpha=self.alpha)
        return logs

# ==================================================================================================
# 13. Stage II fine-tuning and evaluation: the end-to-end pipeline (Sec. III-C, IV-A)
# ==================================================================================================
# `python inr_dom.py --task sealing`: Stage I pre-training (or its cached checkpoint) -> SAC
# fine-tuning of the pre-trained encoder with InfoNCE on DTW-assigned keys -> evaluation of the
# deterministic policy on fresh seeded episodes. The encoder sees clouds in metres; `FramedEncoder`
# maps them into Stage I's normalised frame. Ablations (Table I): none = INR-DOM, no-pretrain =
# INR-DOM -p (the same encoder, randomly initialised), no-contrastive = INR-DOM -cl (no InfoNCE).
# Scripted-expert demonstrations fill half of each batch (RLPD, Sec. IV-B; README, Deviations), and
# the actor clones them before the first step (README, Deviations). Two reference rows locate the limit:
# bc = that cloned start with no RL; privileged = SAC on the simulator's true state, no camera.
# A checkpoint is the whole state at an episode boundary; Ctrl-C saves the last one, and `--resume`
# continues from it bit for bit (episodes are seeded by index).

ABLATIONS = ("none", "no-pretrain", "no-contrastive", "bc", "privileged")
PRETRAINED = ("none", "no-contrastive", "bc")  # the variants whose encoder starts from Stage I
VARIANTS = {"none": "INR-DOM", "no-contrastive": "INR-DOM -cl", "no-pretrain": "INR-DOM -p",
            "bc": "BC only (reference)", "privileged": "SAC on the true state (reference)"}


def cell_steps(ablation: str, cfg: Config) -> int:
    """The online steps of a Stage II run: none for the `bc` row."""
    return 0 if ablation == "bc" else cfg.ft_steps


class FramedEncoder(nn.Module):
    """Phi on clouds in metres: normalise into the Stage I frame, then the PointNet-VAE."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.phi = PointNetVAE(cfg)
        self.center, self.half_size = cfg.frame_center, cfg.frame_half_size

    def forward(self, points: torch.Tensor):
        return self.phi(normalise_frame(points, self.center, self.half_size))


def record_episode(env, policy: Callable, seed: int, state: bool = False):
    """Roll out one seeded episode; returns (EpisodeRecorder, final info, return). With `state`, the
    recorder also keeps the privileged state (the policy sees the observation only)."""
    see = (lambda o: {**o, "state": env.unwrapped.true_state()}) if state else (lambda o: o)
    obs, info = env.reset(seed=seed)
    rec, ret = EpisodeRecorder(see(obs)), 0.0
    while True:
        action = policy(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        rec.add(action, reward, terminated, see(obs))
        ret += reward
        if terminated or truncated:
            return rec, info, ret


# --- demonstrations: the scripted expert's successful episodes, collected in workers and cached ----
DEMO_FIELDS = section_fields(Simulator, Gripper, Camera, Tasks) | {"ft_demo_seed", "privileged_nodes"}
DEMO_FORMAT_VERSION = 2  # bump when an episode's recording or an expert changes
DEMO_KEYS = ("proprio", "points", "state", "actions", "rewards", "terminated")


def _demo_job(job) -> tuple[dict, bool]:
    task, cfg, seed = job
    env = make_env(task, cfg)
    rec, info, _ = record_episode(env, expert_policy(env), seed, state=True)
    return rec.arrays(state=True), bool(info["success"])


def demo_path(task: str, cfg: Config) -> Path:
    """The cache of `task`'s demonstrations, keyed by what they depend on (not their number: a larger
    ft_demos extends the cache, a smaller one takes its first)."""
    key = json.dumps({"version": DEMO_FORMAT_VERSION, "physics": DATA_FORMAT_VERSION, "task": task,
                      "config": {k: v for k, v in asdict(cfg).items() if k in DEMO_FIELDS}},
                     sort_keys=True, default=list)
    return Path(cfg.demo_cache_dir) / f"{task}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz"


def load_or_collect_demos(task: str, cfg: Config, log: Callable = print) -> list[dict]:
    """The first cfg.ft_demos successful expert episodes of `task`, seeds ft_demo_seed, +1, ... (a failed
    one is skipped and counted), collected in `resolve_workers(cfg)` processes and cached."""
    path, demos, failed, seed = demo_path(task, cfg), [], 0, cfg.ft_demo_seed
    if path.exists():
        with np.load(path) as f:
            lengths, failed, seed = f["lengths"], int(f["failed"]), int(f["next_seed"])
            cut = lambda k, extra: np.split(f[k], np.cumsum(lengths + extra)[:-1])
            parts = {k: cut(k, 0 if k in ("actions", "rewards", "terminated") else 1) for k in DEMO_KEYS}
        demos = [{k: parts[k][e] for k in DEMO_KEYS} for e in range(len(lengths))]
    if len(demos) >= cfg.ft_demos:
        return demos[: cfg.ft_demos]
    progress = Progress(cfg.ft_demos, cfg.log_every_s, log, start=len(demos), unit="demo")
    while len(demos) < cfg.ft_demos:
        if failed > len(demos) // 2 + 10:
            raise ValueError(f"the {task} expert failed {failed} of its first {seed - cfg.ft_demo_seed} episodes "
                             f"(max_episode_steps {cfg.max_episode_steps}): too few demonstrations")
        jobs = [(task, cfg, seed + k) for k in range(cfg.ft_demos - len(demos))]
        seed += len(jobs)
        for episode, success in parallel_map(_demo_job, jobs, min(resolve_workers(cfg), len(jobs))):
            demos += [episode] if success else []
            failed += not success
            progress(len(demos), failed=failed)
    log(f"[demos] {len(demos)} successful expert episodes of {task} (seeds {cfg.ft_demo_seed}..{seed - 1}, "
        f"{failed} failed and skipped) -> {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}.npz")
    np.savez_compressed(tmp, lengths=np.array([len(d["actions"]) for d in demos]), failed=failed, next_seed=seed,
                        **{k: np.concatenate([d[k] for d in demos]) for k in DEMO_KEYS})
    os.replace(tmp, path)
    return demos


class GreedyPolicy:
    """Policy factory of a trained agent's deterministic policy tanh(mean) (Sec. IV-A's tests).
    Holds CPU copies of actor and encoder, so it pickles into evaluation workers; it rebuilds an
    acting agent where it first runs."""

    def __init__(self, agent: SACAgent, privileged: bool = False):
        self.cfg, self.dims, self.embed = agent.cfg.replace(device="cpu"), (agent.proprio_dim, agent.action_dim), agent.embed
        self.actor = {k: v.detach().cpu().clone() for k, v in agent.actor.state_dict().items()}
        self.encoder = copy.deepcopy(agent.encoder).cpu() if agent.has_encoder else None
        self.privileged, self._agent = privileged, None

    def __getstate__(self):
        return {**self.__dict__, "_agent": None}

    def __call__(self, env) -> Callable:
        if self._agent is None:
            factory = None if self.encoder is None else (lambda: self.encoder)
            self._agent = SACAgent(*self.dims, self.cfg, factory, self.embed, seed=0, optimisers=False)
            self._agent.actor.load_state_dict(self.actor)
        view = privileged_view(env) if self.privileged else (lambda obs: obs)
        return lambda obs: self._agent.act(view(obs), deterministic=True)


def evaluate_policy(task: str, policy_factory: Callable, cfg: Config, episodes: int, seed: int,
                    log: Callable | None = None) -> dict:
    """Success rate, mean return and end state over `episodes` fresh seeded episodes (Sec. IV-A)."""
    results, _ = run_episodes(task, policy_factory, episodes, cfg, seed=seed, log=log)
    return summarise_rollouts(results)


def load_checkpoint(path: str, cfg: Config, kind: str, run: dict | None = None) -> dict:
    """The checkpoint dict of `kind` at path, if its config's fixed fields (STAGE1_FIXED, STAGE2_FIXED)
    and its `run` entries equal this run's; else a ValueError naming the differences.
    One scheme for both stages: {"kind", "config", ...state}."""
    try:  # Stage I holds tensors and plain data only; Stage II also numpy generator states
        state = torch.load(path, map_location="cpu", weights_only=kind == STAGE1_KIND)
    except Exception as error:  # noqa: BLE001  (any unreadable file is the same user error)
        first = str(error).strip().split("\n")[0][:120]
        raise ValueError(f"checkpoint {path} is unreadable as an {kind} checkpoint (corrupt, or of another "
                         f"kind): {type(error).__name__}: {first}") from None
    if not isinstance(state, dict) or state.get("kind", state.get("format")) != kind or "config" not in state:
        raise ValueError(f"checkpoint {path} is not an {kind} checkpoint")
    fixed = STAGE1_FIXED
    if kind != STAGE1_KIND:  # -p trains no Stage I: only a pre-trained run keeps its Stage I
        fixed = STAGE2_FIXED | (STAGE1_FIELDS - {"eval_seed"} if kind.split("-", 2)[2] in PRETRAINED else set())
    theirs, ours = state["config"], asdict(cfg)
    diffs = [f"{k}: checkpoint {theirs.get(k, '<absent>')!r}, now {ours[k]!r}"
             for k in sorted(fixed & set(ours)) if theirs.get(k, "<absent>") != ours[k]]  # a removed field is read by no one
    diffs += [f"{k}: checkpoint {state.get(k)!r}, now {v!r}" for k, v in (run or {}).items() if state.get(k) != v]
    if diffs:
        raise ValueError(f"checkpoint {path} belongs to a different run, another config ({'; '.join(diffs[:6])}); "
                         "use another out_dir or resume=False")
    return state


def agent_state(agent: SACAgent) -> dict:
    modules = {"actor": agent.actor, "critic": agent.critic, "critic_target": agent.critic_target}
    if agent.anchor is not None:
        modules["anchor"] = agent.anchor
    if agent.anchor_encoder is not None:
        modules["anchor_encoder"] = agent.anchor_encoder
    if agent.has_encoder:
        modules.update(encoder=agent.encoder, encoder_target=agent.encoder_target)
    return {"modules": {k: v.state_dict() for k, v in modules.items()},
            "optims": {k: getattr(agent, k).state_dict() for k in ("critic_opt", "actor_opt", "alpha_opt", "cl_opt")
                       if getattr(agent, k) is not None},
            "log_alpha": agent.log_alpha.detach().clone(), "generator": agent.generator.get_state(),
            "n_updates": agent.n_updates}


def load_agent_state(agent: SACAgent, state: dict) -> None:
    """The agent as `agent_state` left it; the checkpoint says whether its run had an anchor (a resume
    may change ft_bc_steps, not whether the run it continues was cloned)."""
    agent.anchor = agent.anchor_encoder = None
    if "anchor" in state["modules"]:
        agent.make_anchor()  # its weights follow from the checkpoint
    for k, sd in state["modules"].items():
        getattr(agent, k).load_state_dict(sd)
    for k, sd in state["optims"].items():
        getattr(agent, k).load_state_dict(sd)
    with torch.no_grad():
        agent.log_alpha.copy_(state["log_alpha"])
    agent.generator.set_state(state["generator"])
    agent.n_updates = state["n_updates"]


def mean_logs(logs: list[dict]) -> dict:
    """Each logged quantity averaged over an episode's updates (a key only some carry, over those)."""
    keys = dict.fromkeys(k for entry in logs for k in entry)
    return {k: float(np.mean([entry[k] for entry in logs if k in entry])) for k in keys}


class DemoWatch:
    """Per-episode diagnostics on fixed demo transitions: online Q beside the Monte-Carlo return; the
    actor's mean |tanh(mean) - a_demo|; the online z's move since Stage II's start in the heads'
    standardised units, as a shift shared by all rows and a spread across them (median over z's
    dimensions), and the mean cosine between two rows' z (InfoNCE's view; README, Results); and the
    key encoder's drift since the last call, 1 - cos."""

    @torch.no_grad()
    def __init__(self, demos: EpisodeReplay, cfg: Config, agent: SACAgent, n: int = 64):
        idx = np.random.default_rng([cfg.seed, 2]).integers(demos.n_transitions, size=n)
        mc = np.concatenate([discounted_returns(e["rewards"], cfg.sac_gamma) for e in demos.episodes])
        self.batch, self.mc = demos.transitions(idx), mc[idx]
        self.start_z = agent._z(agent.encoder, agent.tensor(self.batch["points"]))  # (n, N_z): before any update
        self.previous = None

    @torch.no_grad()
    def __call__(self, agent: SACAgent) -> dict:
        t = agent._tensors(self.batch)
        x = agent._features(t["proprio"], t["points"], agent.encoder)
        q = torch.min(*agent.critic(x, t["actions"])).cpu().numpy()
        error = (torch.tanh(agent.actor(x)[0]) - t["actions"]).abs().mean().item()
        move = (x[:, agent.proprio_dim:] - self.start_z) / agent.actor.inputs.std[agent.proprio_dim:]  # (n, N_z)
        unit = F.normalize(x[:, agent.proprio_dim:].double(), dim=-1)
        n = len(unit)
        cos = ((unit.sum(0).pow(2).sum() - n) / (n * (n - 1))).item()  # the off-diagonal mean of unit @ unit.T
        z = torch.as_tensor(agent.key_embeddings(self.batch["points"])).double()  # float64: 1 - cos of a slow drift
        z = F.normalize(z, dim=-1).numpy()
        drift = float("nan") if self.previous is None else float(1.0 - (z * self.previous).sum(1).mean())
        self.previous = z
        return {"q_demo": float(q.mean()), "mc_demo": float(self.mc.mean()), "demo_action_error": error,
                "z_shift": move.mean(0).abs().median().item(), "z_spread": move.std(0).median().item(), "z_cos": cos,
                "key_drift": drift}


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = sum_k gamma^k r_(t+k) to the episode's end: no bootstrap, no entropy bonus. (T,)"""
    g, out = 0.0, np.empty(len(rewards))
    for t in range(len(rewards) - 1, -1, -1):
        g = rewards[t] + gamma * g
        out[t] = g
    return out


def check_stage2_config(cfg: Config) -> None:
    """ValueError naming a Stage II field out of its range."""
    if min(cfg.ft_steps, cfg.ft_eval_episodes, cfg.sac_utd_ratio, cfg.ft_bc_batch) < 1 \
            or min(cfg.ft_demos, cfg.ft_bc_steps, cfg.ft_actor_delay, cfg.ft_bc_lr) < 0:
        raise ValueError("ft_steps, ft_eval_episodes, sac_utd_ratio and ft_bc_batch must be >= 1, ft_demos, "
                         "ft_bc_steps, ft_actor_delay and ft_bc_lr >= 0")
    if cfg.checkpoint_every_episodes < 1 or cfg.max_episode_steps < 1 or not cfg.sac_hidden or min(cfg.sac_hidden) < 1:
        raise ValueError("checkpoint_every_episodes and max_episode_steps must be >= 1, sac_hidden non-empty and >= 1")
    if min(cfg.cl_batch, cfg.cl_negatives, cfg.cl_top_m, cfg.cl_episodes) < 1 or cfg.cl_frames < 2 \
            or cfg.cl_pool < 3:
        raise ValueError("cl_batch, cl_negatives, cl_top_m and cl_episodes must be >= 1, cl_frames >= 2 "
                         "(o_0 and o_T), cl_pool >= 3 (query, positive and negative episodes)")
    if not (0 <= cfg.sac_tau <= 1 and 0 <= cfg.cl_momentum <= 1 and 0 <= cfg.rlpd_demo_fraction <= 1 and cfg.cl_tau > 0
            and min(cfg.sac_batch_size, cfg.replay_capacity_episodes) >= 1):
        raise ValueError("sac_tau, cl_momentum and rlpd_demo_fraction must be in [0, 1], cl_tau > 0, sac_batch_size "
                         "and replay_capacity_episodes >= 1")


def privileged_view(env) -> Callable:
    """The `privileged` row's observation: s^p and the simulator's true state, no camera."""
    return lambda obs: {"proprio": np.r_[obs["proprio"], env.unwrapped.true_state()].astype(np.float32)}


def demo_replay(demos: list[dict], cfg: Config, privileged: bool, action_dim: int) -> EpisodeReplay:
    """The demonstrations as a replay buffer of the agent's observations (all of them kept)."""
    proprio_dim = PROPRIO_DIM + (3 * cfg.privileged_nodes + 2 if privileged else 0)
    buf = EpisodeReplay(max(len(demos), 1), proprio_dim, action_dim, None if privileged else cfg.n_points)
    for d in demos:
        seen = ({"proprio": np.concatenate([d["proprio"], d["state"]], 1)} if privileged
                else {"proprio": d["proprio"], "points": d["points"]})
        buf.add_episode(**seen, actions=d["actions"], rewards=d["rewards"], terminated=d["terminated"])
    return buf


def clone_demos(agent: SACAgent, features: dict, cfg: Config, rng: np.random.Generator,
                log: Callable) -> dict:
    """The behaviour-cloned start (README, Deviations): cfg.ft_bc_steps clone steps on batches of
    cfg.ft_bc_batch demo rows of fixed features (`demo_features`: z by the encoder as Stage I left it;
    the encoder stays the critic's, Sec. III-C)."""
    n = len(features["actions"])
    progress, logs = Progress(cfg.ft_bc_steps, cfg.log_every_s, log, unit="clone step"), {}
    set_lr(agent.actor_opt, cfg.ft_bc_lr)
    for k in range(1, cfg.ft_bc_steps + 1):
        idx = torch.as_tensor(rng.integers(n, size=cfg.ft_bc_batch), device=agent.device)
        logs = agent.clone_step({key: v[idx] for key, v in features.items()})
        progress(k, **logs)
    progress(cfg.ft_bc_steps, force=True, **logs)
    set_lr(agent.actor_opt, cfg.sac_lr_actor)
    return logs


def set_lr(optimiser: torch.optim.Optimizer, lr: float) -> None:
    """Every parameter group's rate (Adam's moments carry over)."""
    for group in optimiser.param_groups:
        group["lr"] = lr


def stage2_learner(task: str, cfg: Config, ablation: str, encoder_state: dict | None, log: Callable):
    """Stage II's env, the agent's view of its observations, SAC agent, online replay and demonstration
    replay (Sec. III-C); a ValueError for a bad ablation or config, or a pre-trained variant without
    its Stage I encoder state."""
    if ablation not in ABLATIONS:
        raise ValueError(f"unknown ablation {ablation!r}; valid: {', '.join(ABLATIONS)}")
    check_stage2_config(cfg)
    if ablation in PRETRAINED and encoder_state is None:
        raise ValueError("fine-tuning with pre-training needs the Stage I encoder state")
    torch.manual_seed(cfg.seed)
    env = make_env(task, cfg)
    action_dim, privileged = env.action_space.shape[0], ablation == "privileged"

    def encoder_factory():
        encoder = FramedEncoder(cfg)
        if ablation in PRETRAINED:
            encoder.phi.load_state_dict(encoder_state)
        return encoder.eval()  # embeddings are the posterior means (Sec. III-B)

    demos = demo_replay(load_or_collect_demos(task, cfg, log), cfg, privileged, action_dim)
    agent = SACAgent(demos.proprio_dim, action_dim, cfg, None if privileged else encoder_factory, seed=cfg.seed)
    online = EpisodeReplay.from_config(cfg, demos.proprio_dim, action_dim, demos.n_points)
    return env, privileged_view(env) if privileged else (lambda obs: obs), agent, online, demos


def stage2_checkpoint(kind: str, cfg: Config, agent: SACAgent, online: EpisodeReplay, rngs: tuple,
                      step: int, episode: int, logs: dict, recent: list) -> dict:
    """Everything a resume needs, copied at an episode boundary: the checkpoint, one dict."""
    return {"kind": kind, "config": asdict(cfg), "agent": copy.deepcopy(agent_state(agent)),
            "online": online.state_dict(), "rng": rngs[0].bit_generator.state,
            "key_rng": rngs[1].bit_generator.state, "step": step, "episode": episode,
            "logs": dict(logs), "recent": list(recent)}


def resume_stage2(path: str, metrics_path: str, kind: str, cfg: Config, agent: SACAgent, online: EpisodeReplay,
                  rngs: tuple, watch, log: Callable) -> tuple[int, int, dict, list]:
    """Load `stage2_checkpoint`'s dict into agent, replay and generators, and cut the metrics lines of
    episodes after it; returns (step, episode, logs, recent)."""
    state = load_checkpoint(path, cfg, kind=kind)
    load_agent_state(agent, state["agent"])
    online.load_state_dict(state["online"])
    rngs[0].bit_generator.state, rngs[1].bit_generator.state = state["rng"], state["key_rng"]
    if watch and state["episode"] > 0:
        watch(agent)  # its reference: the key encoder at the checkpoint's boundary
    _truncate_metrics(Path(metrics_path), state["step"])
    log(f"resumed from {path} at step {state['step']}, episode {state['episode']}")
    return state["step"], state["episode"], dict(state.get("logs", {})), list(state.get("recent", []))


def sac_updates(agent: SACAgent, online: EpisodeReplay, demos: EpisodeReplay, rngs: tuple, cfg: Config,
                use_cl: bool) -> list[dict]:
    """cfg.sac_utd_ratio SAC updates on RLPD batches (Sec. IV-B), with InfoNCE keys (Sec. III-C) when
    use_cl and B holds three episodes; their logs."""
    logs = []
    for _ in range(cfg.sac_utd_ratio):
        batch = (sample_mixed(online, demos, cfg.sac_batch_size, rngs[0], cfg.rlpd_demo_fraction)
                 if len(demos) else online.sample_transitions(cfg.sac_batch_size, rngs[0]))
        keys = (assign_keys(online, demos, agent.key_embeddings, rngs[1], cfg)
                if use_cl and len(online) + len(demos) >= 3 else None)
        logs.append(agent.update(batch, keys))
    return logs


def recent_metrics(recent: list) -> dict:
    """The progress lines' success, return and grasp rate: the last 10 training episodes."""
    last = np.array(recent[-10:]).reshape(-1, 3)
    return {"success": float(last[:, 0].mean()) if len(last) else 0.0,
            "return": float(last[:, 1].mean()) if len(last) else float("nan"),
            "grasped": float(last[:, 2].mean()) if len(last) else 0.0}


def write_episode_metrics(path: str, step: int, episode: int, ret: float, info: dict, grasped: bool,
                          update_logs: list, watch, agent: SACAgent) -> None:
    """One metrics.jsonl line per finished training episode: its outcome, its updates' mean logs, the demo watch."""
    with open(path, "a") as f:
        f.write(json.dumps({"step": step, "episode": episode, "return": ret,
                            "success": bool(info["success"]), "cd_check": bool(info["cd_check"]),
                            "cd": info["cd"], "grasped": grasped, **mean_logs(update_logs),
                            **(watch(agent) if watch else {})}) + "\n")


def evaluate_stage2(task: str, cfg: Config, ablation: str, agent: SACAgent, step: int, recent: list,
                    out_dir: str, log: Callable) -> dict:
    """The deterministic policy on cfg.ft_eval_episodes fresh seeded episodes (Sec. IV-A): result.json
    and a test episode's animation under out_dir."""
    log(f"[evaluation] the deterministic policy on {cfg.ft_eval_episodes} fresh seeded episodes")
    policy = GreedyPolicy(agent, ablation == "privileged")
    result = evaluate_policy(task, policy, cfg, cfg.ft_eval_episodes, seed=cfg.eval_seed, log=log)
    result.update(task=task, ablation=ablation, steps=step, updates=agent.n_updates,
                  grasped=float(np.mean([r[2] for r in recent])) if recent else 0.0)
    with open(os.path.join(out_dir, "result.json"), "w") as f:
        json.dump(result, f, indent=1)
    log(f"{task} [{ablation}]: over {cfg.ft_eval_episodes} fresh seeded episodes (seeds "
        f"{cfg.eval_seed}..): {rollout_summary_line(result)}")
    log(f"a test episode (seed {cfg.eval_seed}), animated: {write_episode_animation(task, policy, cfg, out_dir)}")
    return result


def fine_tune(task: str, cfg: Config, ablation: str = "none", out_dir: str = "runs",
              encoder_state: dict | None = None, resume: bool = False, log: Callable = print) -> dict:
    """Stage II: the behaviour-cloned start, then SAC + InfoNCE fine-tuning on `task` for cfg.ft_steps
    environment steps (none for the `bc` row), then the evaluation. Returns the metrics; writes
    metrics.jsonl, checkpoint.pt, result.json and a test episode's animation under out_dir."""
    env, view, agent, online, demos = stage2_learner(task, cfg, ablation, encoder_state, log)
    rngs = (np.random.default_rng(cfg.seed),  # clone batches, warm-up actions and RL batches
            np.random.default_rng([cfg.seed, 1]))  # key assignment only: -cl sees the same RL batches
    watch = DemoWatch(demos, cfg, agent) if len(demos) and ablation != "privileged" else None
    cloned = bool(cfg.ft_bc_steps and len(demos))
    agent.clone_only_updates = cfg.ft_actor_delay if cloned else 0  # the critic first learns online data
    steps, warmup = cell_steps(ablation, cfg), 0 if cloned else cfg.ft_warmup  # a cloned actor acts at once
    use_cl = ablation in ("none", "no-pretrain")  # InfoNCE on DTW-assigned keys (Sec. III-C)
    step, episode, logs, recent = 0, 0, {}, []  # recent: (success, return, grasped) of each training episode
    kind = f"stage2-{task}-{ablation}"
    ckpt_path, metrics_path = os.path.join(out_dir, "checkpoint.pt"), os.path.join(out_dir, "metrics.jsonl")
    if resume and os.path.exists(ckpt_path):
        step, episode, logs, recent = resume_stage2(ckpt_path, metrics_path, kind, cfg, agent, online, rngs,
                                                    watch, log)
    else:
        Path(metrics_path).unlink(missing_ok=True)
        features = agent.demo_features(demos) if len(demos) and (cloned or cfg.sac_standardise) else None
        if features is not None and cfg.sac_standardise:  # the clone's inputs on one scale (README, Deviations)
            agent.standardise_inputs(features["x"])
        if cloned:  # the warm start (README, Deviations)
            log(f"[stage II] behaviour-cloned start: {cfg.ft_bc_steps} steps on {len(demos)} demonstrations "
                f"({demos.n_transitions} transitions){', then no RL' if ablation == 'bc' else ''}")
            logs = clone_demos(agent, features, cfg, rngs[0], log)
            if cfg.sac_anchor:
                agent.make_anchor()  # the clone, on the encoder it was cloned on
    progress = Progress(steps, cfg.log_every_s, log, start=step)
    boundary = stage2_checkpoint(kind, cfg, agent, online, rngs, step, episode, logs, recent)
    save_checkpoint(ckpt_path, boundary)  # the first file in out_dir: save_checkpoint makes the directory
    try:
        while step < steps:  # one seeded training episode (seeded by index: a resume replays it)
            obs = view(env.reset(seed=cfg.seed * 100_000 + episode)[0])
            rec, ret, grasped, update_logs = EpisodeRecorder(obs), 0.0, False, []
            while True:
                action = (rngs[0].uniform(-1, 1, agent.action_dim).astype(np.float32) if step < warmup
                          else agent.act(obs, deterministic=False))
                obs, reward, terminated, truncated, info = env.step(action)
                obs = view(obs)
                rec.add(action, reward, terminated, obs)
                ret, step, grasped = ret + reward, step + 1, grasped or bool(env.sim.held.any())
                if step >= warmup and len(online) >= 1:
                    update_logs += sac_updates(agent, online, demos, rngs, cfg, use_cl)
                    logs = update_logs[-1]
                progress(step, **recent_metrics(recent), **logs)
                if terminated or truncated or step >= steps:
                    break
            online.add_episode(**rec.arrays())
            recent.append((float(info["success"]), ret, float(grasped)))
            episode += 1
            write_episode_metrics(metrics_path, step, episode, ret, info, grasped, update_logs, watch, agent)
            boundary = stage2_checkpoint(kind, cfg, agent, online, rngs, step, episode, logs, recent)
            if episode % cfg.checkpoint_every_episodes == 0:
                save_checkpoint(ckpt_path, boundary)
    except KeyboardInterrupt:  # the unfinished episode is dropped: the run restarts it on --resume
        save_checkpoint(ckpt_path, boundary)
        log(f"interrupted: checkpoint saved at step {boundary['step']}, the end of episode "
            f"{boundary['episode']} ({ckpt_path}); rerun with --resume")
        raise
    save_checkpoint(ckpt_path, boundary)
    progress(step, force=True, **recent_metrics(recent), **logs)
    return evaluate_stage2(task, cfg, ablation, agent, step, recent, out_dir, log)


# ==================================================================================================
# 14. Benchmarks (a CLI mode, not a test): `python inr_dom.py --bench sim` (simulator, tasks, SAC)
# ==================================================================================================


def timed(split: dict, key: str, fn: Callable, *args):
    """fn(*args), its wall time added to split[key]."""
    t0 = time.perf_counter()
    out = fn(*args)
    split[key] += time.perf_counter() - t0
    return out


def bench_sim(cfg: Config, control_steps: int = 200) -> dict:
    """Physics and control-step rates of a band looped round two poles, gripper moving, observed each step."""
    band = BandType(0.10, 0.01)
    poles = [Obstacle("cylinder", (x, 0.0), radius=0.01, z_top=0.03) for x in (-0.07, 0.07)]
    sim = BandSim(band, poles, cfg, centres=looped_centres(particle_count(band, cfg), 0.07, 0.018, 1))
    camera = DepthCamera(cfg)
    xy = sim.xy()
    tip = xy[np.argmax(xy[:, 0])]
    sim.gripper.position[:] = [tip[0], tip[1], sim.r]
    sim.gripper.body.position = tuple(tip)
    sim.gripper.command(np.zeros(3), np.zeros(3), True)
    split = dict.fromkeys(("physics", "rendering", "sampling"), 0.0)
    t_start = time.perf_counter()
    for k in range(control_steps):
        phase = 2 * np.pi * k / 50
        v = cfg.v_max * np.array([0.5 * np.cos(phase), 0.5 * np.sin(phase), 0.3 * np.sin(2 * phase)])
        sim.gripper.command(v, np.zeros(3), True)
        timed(split, "physics", sim.step)
        pts, _ = timed(split, "rendering", lambda: camera.visible_points(sim.centres(), sim.r, sim.obstacles))
        if len(pts):
            timed(split, "sampling", camera.downsample, pts, cfg.n_points)
    total = time.perf_counter() - t_start
    t0 = time.perf_counter()
    for _ in range(2000):
        sim.space.step(cfg.dt)
    bare = 2000 / (time.perf_counter() - t0)
    return {"band": str(band), "particles": sim.n, "n_points": cfg.n_points, "bare_pymunk_steps_per_s": bare,
            "physics_steps_per_s": control_steps * cfg.substeps / split["physics"],
            "control_steps_per_s": control_steps / total, "truncation": sim.truncation,
            "ms_per_control_step": {k: 1e3 * v / control_steps for k, v in split.items()}}


def bench_tasks(cfg: Config, steps: int = 60) -> dict:
    """Control steps per second of each task env (physics + observation + reward), random actions."""
    rates = {}
    for task in TASKS:
        env = make_env(task, cfg)
        env.reset(seed=cfg.seed)
        env.action_space.seed(cfg.seed)
        t0 = time.perf_counter()
        for _ in range(steps):
            *_, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset(seed=cfg.seed)
        rates[task] = steps / (time.perf_counter() - t0)
    return rates


def sac_bench_buffers(cfg: Config, rng: np.random.Generator, action_dim: int = 4):
    """A replay of cl_pool random 200-step episodes and an empty demonstration replay."""
    buffer = EpisodeReplay.from_config(cfg, PROPRIO_DIM, action_dim, cfg.n_points)
    T = cfg.max_episode_steps
    for _ in range(max(cfg.cl_pool, 3)):
        buffer.add_episode(proprio=rng.normal(size=(T + 1, PROPRIO_DIM)).astype(np.float32),
                           points=rng.uniform(-0.1, 0.1, size=(T + 1, cfg.n_points, 3)).astype(np.float32),
                           actions=rng.uniform(-1, 1, size=(T, action_dim)).astype(np.float32),
                           rewards=rng.normal(size=T).astype(np.float32), terminated=np.zeros(T, dtype=bool))
    return buffer, EpisodeReplay.from_config(cfg, PROPRIO_DIM, action_dim, cfg.n_points)


def bench_sac(cfg: Config, updates: int = 30, action_dim: int = 4) -> dict:
    """SAC + InfoNCE updates per second at cfg's sizes on random episodes (Stage II without the simulator)."""
    rng = np.random.default_rng(cfg.seed)
    agent = SACAgent(PROPRIO_DIM, action_dim, cfg, lambda: FramedEncoder(cfg).eval(), seed=cfg.seed)
    buffer, no_demos = sac_bench_buffers(cfg, rng, action_dim)
    split = dict.fromkeys(("sampling and key assignment", "gradient steps"), 0.0)
    for _ in range(updates):
        keyed = "sampling and key assignment"
        batch = timed(split, keyed, buffer.sample_transitions, cfg.sac_batch_size, rng)
        keys = timed(split, keyed, assign_keys, buffer, no_demos, agent.key_embeddings, rng, cfg)
        timed(split, "gradient steps", agent.update, batch, keys)
    return {"updates_per_s": updates / sum(split.values()),
            "ms_per_update": {k: 1e3 * v / updates for k, v in split.items()}}


def random_stage1_batch(cfg: Config, generator: torch.Generator) -> dict:
    """A Stage I batch of cfg's sizes with random points in the frame cube (for timing)."""
    sizes = {"partial": cfg.n_points, "complete": cfg.n_points, "surface": cfg.data_n_surface,
             "normals": cfg.data_n_surface, "offsurface": cfg.data_n_near + cfg.data_n_uniform, "medial": cfg.n_medial}
    batch = {k: torch.rand(cfg.pretrain_batch, n, 3, generator=generator) - 0.5 for k, n in sizes.items()}
    batch["normals"] = F.normalize(batch["normals"], dim=-1)
    return batch


def bench_stage1(cfg: Config, steps: int = 20) -> float:
    """Stage I optimiser steps per second at cfg's sizes (the data set's loading excluded)."""
    generator = torch.Generator().manual_seed(cfg.seed)
    model, batch = INR(cfg, cfg.seed), random_stage1_batch(cfg, generator)
    optimiser = make_stage1_optimiser(model, cfg)
    pretrain_step(model, optimiser, batch, cfg, generator)  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        pretrain_step(model, optimiser, batch, cfg, generator)
    return steps / (time.perf_counter() - t0)


def print_bench_sim(cfg: Config):
    r = bench_sim(cfg)
    split = ", ".join(f"{k} {v:.2f} ms" for k, v in r["ms_per_control_step"].items())
    print(f"band {r['band']} ({r['particles']} particles), N_p = {r['n_points']}")
    print(f"  bare pymunk space.step       {r['bare_pymunk_steps_per_s']:9.0f} steps/s")
    print(f"  physics step (2.5D rules)    {r['physics_steps_per_s']:9.0f} steps/s")
    print(f"  control step + observation   {r['control_steps_per_s']:9.1f} steps/s")
    print(f"  time per control step: {split}")
    for task, rate in bench_tasks(cfg).items():
        print(f"  {task:16s} env step (random actions) {rate:7.1f} steps/s")
    sac = bench_sac(cfg)
    split = ", ".join(f"{k} {v:.1f} ms" for k, v in sac["ms_per_update"].items())
    print(f"  SAC + InfoNCE update (batch {cfg.sac_batch_size}, {cfg.cl_batch} queries x {cfg.cl_negatives} "
          f"negatives) {sac['updates_per_s']:.1f} updates/s ({split})")
    print(f"  Stage I step (batch {cfg.pretrain_batch}, {cfg.data_n_surface + cfg.data_n_near + cfg.data_n_uniform} "
          f"+ {cfg.n_medial} queries per shape) {bench_stage1(cfg):.1f} steps/s")
    print(f"  (torch threads {torch.get_num_threads()}, device {resolve_device(cfg)})")
    return r


# ==================================================================================================
# 15. Figures (Sec. IV-A): reward curves, the occlusion-recovery panel, the latent-space map
# ==================================================================================================
# `python inr_dom.py --experiment figures` writes the figures' data to runs/figures/figures.json, and
# PNGs if matplotlib is installed (imported lazily, here only: the reference needs only the card's packages).
#   reward curves   episode return vs environment step per variant and task, mean over table1's seeds
#   reconstruction  partial, reconstructed and complete cloud of a twisted band of an unseen size
#   latent map      z of scripted disentanglement states, PCA to 2-D (paper: t-SNE), coloured by T;
#                   `convergence` (last / first states' mean pairwise distance; < 1: trajectories
#                   converge) tests the paper's reading of its figure; the probe reads the twist sign.


def pca_2d(x: np.ndarray) -> np.ndarray:
    """Project rows of x (N, D) onto their first two principal axes. (N, 2)"""
    centred = x - x.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return centred @ vt[:2].T


def mean_pairwise_distance(x: np.ndarray) -> float:
    return float(cdist(x, x).sum() / max(len(x) * (len(x) - 1), 1))


def expert_states(task: str, cfg: Config, episodes: int) -> dict:
    """Every state of scripted-expert episodes on the test seeds: points (S, N_p, 3), twist, episode,
    band, t, progress (S,); disentanglement starts with T = -2, -1, 1, 2 in turn; no start repeats."""
    env = make_env(task, cfg)
    out, starts, seed = {"points": [], "twist": [], "episode": [], "band": [], "t": []}, set(), cfg.eval_seed
    for e in range(episodes):
        options = {"half_twists": START_TWISTS[e % 4]} if task == "disentanglement" else None
        while True:  # an exact repeat (same band and twist) would be its own twin across the probe's folds
            obs, info = env.reset(seed=seed, options=options)
            seed += 1
            if obs["points"].tobytes() not in starts:
                break
        starts.add(obs["points"].tobytes())
        policy, t, done = expert_policy(env), 0, False
        while True:
            for k, v in zip(out, (obs["points"], info.get("twist", 0), e, repr(env.sim.band), t)):
                out[k].append(v)
            if done:
                break
            obs, _, terminated, truncated, info = env.step(policy(obs))
            t, done = t + 1, terminated or truncated
    states = {k: np.asarray(v) for k, v in out.items()}
    length = np.array([states["t"][states["episode"] == e].max() for e in range(episodes)])
    states["progress"] = states["t"] / np.maximum(length[states["episode"]], 1)
    return states


def latent_map(encoder: nn.Module, states: dict) -> dict:
    """PCA map and the two statistics of the latent-map figure for one encoder."""
    z = embed_numpy(encoder, states["points"])  # (S, N_z)
    ep, t = states["episode"], states["t"]
    first = np.array([np.flatnonzero(ep == e)[0] for e in np.unique(ep)])
    last = np.array([np.flatnonzero(ep == e)[-1] for e in np.unique(ep)])
    return {"xy": pca_2d(z).tolist(), "twist": states["twist"].tolist(), "episode": ep.tolist(),
            "t": t.tolist(), "convergence": mean_pairwise_distance(z[last]) / max(mean_pairwise_distance(z[first]), 1e-12)}


def reward_curves(root: str, bins: int = 20) -> dict:
    """{task: {variant: (steps, mean return)}} from root/<task>-<ablation>-s<seed>/metrics.jsonl:
    returns averaged in `bins` step bins, then over seeds. Only finished runs (with a result.json)
    count: a run still training would bin its shorter span on the same axis."""
    curves: dict = {}
    for path in sorted(Path(root).glob("*-s*/metrics.jsonl")):
        if not (path.parent / "result.json").exists():
            continue
        task, ablation = path.parent.name.rsplit("-s", 1)[0].split("-", 1)
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        if not rows:
            continue
        steps, returns = np.array([r["step"] for r in rows]), np.array([r["return"] for r in rows])
        edges = np.linspace(0, steps.max(), bins + 1)
        which = np.clip(np.searchsorted(edges, steps, side="left") - 1, 0, bins - 1)
        binned = [returns[which == b].mean() if (which == b).any() else np.nan for b in range(bins)]
        curves.setdefault(task, {}).setdefault(VARIANTS.get(ablation, ablation), []).append(
            (0.5 * (edges[:-1] + edges[1:]), np.array(binned)))

    def seed_mean(rows):  # bins empty in every seed stay NaN (without numpy's empty-slice warning)
        a = np.array(rows)  # (seeds, bins)
        n = np.isfinite(a).sum(0)
        return np.where(n > 0, np.nansum(a, 0) / np.maximum(n, 1), np.nan).tolist()

    return {task: {v: (np.mean([s for s, _ in runs], 0).tolist(), seed_mean([r for _, r in runs]))
                   for v, runs in per.items()} for task, per in curves.items()}


def reconstruction_example(model: INR, cfg: Config, band: BandType) -> dict:
    """Partial, reconstructed and complete clouds (metres) of the first twisted pair of `band`
    (generated afresh: a band size outside the nine training types is unseen by construction)."""
    data = generate_pairs(band, cfg, n_pairs=8, seed=cfg.eval_seed, log=None)
    twisted = np.flatnonzero(data["twist"] != 0)
    i = int(twisted[0]) if len(twisted) else 0
    one = {k: data[k][i:i + 1] for k in ("partial", "complete")}
    ev = evaluate_reconstruction(model, one, cfg, n_samples=1, keep_points=True)
    rec = ev["reconstructions"][0]
    return {"band": str(band), "twist": int(data["twist"][i]), "cd": ev["cd"], "emd": ev["emd"],
            "copy_cd": ev["copy_cd"], "copy_emd": ev["copy_emd"], "partial": data["partial"][i].tolist(),
            "reconstruction": None if rec is None else rec.tolist(), "complete": ev["targets"][0].tolist()}


def check_fig_episodes(cfg: Config) -> None:
    """ValueError unless fig_episodes is a multiple of 4, >= 8: the probe holds out blocks of four, one per start twist."""
    if cfg.fig_episodes < 8 or cfg.fig_episodes % 4:
        raise ValueError(f"fig_episodes must be a multiple of 4, >= 8 (the probe holds out blocks of four "
                         f"episodes, one per start twist), got {cfg.fig_episodes}")


def experiment_figures(cfg: Config, table1_root: str = "runs/table1", log: Callable = print) -> dict:
    """`--experiment figures`: the data of the three figures to cfg.fig_dir/figures.json, and PNGs."""
    check_fig_episodes(cfg)  # before Stage I, which may train for minutes
    log("[figures] Stage I model (the cached checkpoint, or pre-trained now)")
    model, _ = pretrain(cfg, BAND_TYPES, stage1_dir(cfg), resume=True, log=log)
    result: dict = {"reward_curves": reward_curves(table1_root)}
    if not result["reward_curves"]:
        log(f"[figures] no runs under {table1_root}: reward curves need --experiment table1 first")
    log(f"[figures] reconstruction of an unseen band size {BandType(*cfg.fig_band)}")
    result["reconstruction"] = reconstruction_example(model, cfg, BandType(*cfg.fig_band))
    log(f"[figures] latent map of {cfg.fig_episodes} scripted disentanglement episodes")
    states = expert_states("disentanglement", cfg, cfg.fig_episodes)
    encoders = {"Stage I encoder": FramedEncoder(cfg)}
    encoders["Stage I encoder"].phi.load_state_dict(model.encoder.state_dict())
    tuned = Path(table1_root) / f"disentanglement-none-s{cfg.seed}" / "checkpoint.pt"
    try:  # the encoder table1 fine-tuned from this Stage I model, if that run exists
        if tuned.exists():
            state = load_checkpoint(str(tuned), cfg, kind="stage2-disentanglement-none")
            encoders["fine-tuned encoder"] = FramedEncoder(cfg)
            encoders["fine-tuned encoder"].load_state_dict(state["agent"]["modules"]["encoder"])
    except ValueError as error:  # e.g. table1 ran with another Stage I budget: say so, map the rest
        log(f"[figures] no fine-tuned encoder map: {error}")
    result["latent_maps"] = {name: latent_map(enc.eval(), states) for name, enc in encoders.items()}
    for name, mp in result["latent_maps"].items():
        log(f"[figures] {name}: convergence (last / first pairwise distance) {mp['convergence']:.2f}")
    out = Path(cfg.fig_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures.json").write_text(json.dumps(result))
    result["written"] = [str(out / "figures.json"), *plot_figures(result, out, log)]
    log("[figures] wrote " + ", ".join(result["written"]))
    return result


# --- the latent-space probe (`--experiment probe`): the t-SNE figure's claims as numbers ----------
# On held-out scripted episodes (alternate blocks of four fit and score): ridge read-outs of the
# twist sign (T = 0 left out) and of progress (time fraction) from z, and cross-episode alignment,
# the progress gap to a state's nearest (cosine) state in another episode (chance: any state).


def ridge_fit(x: np.ndarray, y: np.ndarray, penalty: float) -> np.ndarray:
    """w (D + 1,) minimising |[x, 1] w - y|^2 + penalty |w[:D]|^2, in closed form."""
    xb = np.column_stack([x, np.ones(len(x))])
    reg = penalty * np.eye(xb.shape[1])
    reg[-1, -1] = 0.0  # the bias is not penalised
    return np.linalg.solve(xb.T @ xb + reg, xb.T @ y)


def ridge_readout(z: np.ndarray, y: np.ndarray, fit: np.ndarray, score: np.ndarray, penalty: float) -> np.ndarray:
    """The `score` rows' predictions of a ridge fit of y on the `fit` rows of z, z standardised by those rows."""
    zs = (z - z[fit].mean(0)) / (z[fit].std(0) + 1e-8)
    return np.column_stack([zs[score], np.ones(score.sum())]) @ ridge_fit(zs[fit], y[fit], penalty)


def probe_scores(z: np.ndarray, states: dict, penalty: float, top_m: int = 5, n_frames: int = 8, seed: int = 0) -> dict:
    """What z (S, D) tells of the true state: a progress read-out fitted on all blocks of four
    episodes but one and scored on it (mean and sd over the blocks); the progress gap to the
    z-nearest state of another band's episode (a same-band mirror start would be a free match); and
    how often key assignment's DTW positive (n_frames per episode) starts with the query's twist sign."""
    ep, progress, twist, band = states["episode"], states["progress"], states["twist"], states["band"]
    block, r2 = ep // 4, []  # each block of four episodes starts with T = -2, -1, 1, 2
    for b in np.unique(block):
        fit, score = block != b, block == b
        residual = progress[score] - ridge_readout(z, progress, fit, score, penalty)
        r2.append(1 - (residual ** 2).sum() / ((progress[score] - progress[score].mean()) ** 2).sum())
    nan = float("nan")
    out = {"progress_r2": float(np.mean(r2)), "progress_r2_sd": float(np.std(r2))}
    zn = z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
    other = band[:, None] != band[None, :]  # (S, S): state pairs from episodes of different bands
    has = other.any(1)
    nearest = np.argmax(np.where(other, zn @ zn.T, -np.inf), axis=1)
    gaps = np.abs(progress[:, None] - progress[None, :])
    out["alignment_error"] = float(gaps[has, nearest[has]].mean()) if has.any() else nan
    out["alignment_chance"] = float((gaps * other).sum() / other.sum()) if has.any() else nan
    episodes, rng = np.unique(ep), np.random.default_rng(seed)
    start = np.array([np.sign(twist[ep == e][0]) for e in episodes])
    out["key_same_sign"] = out["key_same_sign_chance"] = nan
    if (start != 0).all():  # tasks with a twist
        index = [np.flatnonzero(ep == e) for e in episodes]
        seqs = [zn[i[key_frames(len(i), n_frames, rng)]] for i in index]
        positive = np.array([match_episode(seqs, i, top_m)[0] for i in range(len(episodes))])
        same = start[:, None] == start[None, :]
        out["key_same_sign"] = float(np.mean(start == start[positive]))
        out["key_same_sign_chance"] = float(((same.sum(1) - 1) / (len(episodes) - 1)).mean())
    return out


def paired_starts(cfg: Config, pairs: int) -> dict:
    """The start clouds of `pairs` disentanglement scenes (test seeds), each twisted +k and -k half
    twists (k = 1, 2 in turn): a start and its mirror differ in T's sign only (the same seed draws the
    same band and poles). points (2P, N_p, 3), sign (2P,) +-1, pair (2P,)."""
    env = make_env("disentanglement", cfg)
    points, sign = [], []
    for p in range(pairs):
        for k in (1 + p % 2, -1 - p % 2):
            obs, _ = env.reset(seed=cfg.eval_seed + p, options={"half_twists": k})
            points.append(obs["points"])
            sign.append(np.sign(k))
    return {"points": np.stack(points), "sign": np.array(sign, dtype=float), "pair": np.repeat(np.arange(pairs), 2)}


def paired_sign_accuracy(z: np.ndarray, sign: np.ndarray, pair: np.ndarray, penalty: float, folds: int = 10) -> dict:
    """The twist sign read out of z (2P, D) by a ridge fit on the other folds of pairs (a start and its
    mirror are never split), scored on the held-out fold; the accuracy with a 95 % interval from the
    spread of the pairs' scores (each pair 0, 1/2 or 1)."""
    fold, hit = pair % folds, np.zeros(len(sign))
    for f in range(folds):
        fit, score = fold != f, fold == f
        hit[score] = np.sign(ridge_readout(z, sign, fit, score, penalty)) == sign[score]
    per_pair = np.bincount(pair, weights=hit) / np.bincount(pair)  # (P,)
    half = 1.96 * per_pair.std(ddof=1) / math.sqrt(len(per_pair))
    return {"accuracy": float(per_pair.mean()), "low": float(per_pair.mean() - half),
            "high": float(per_pair.mean() + half)}


@torch.no_grad()
def embed_numpy(encoder: nn.Module, points: np.ndarray) -> np.ndarray:
    """z (S, N_z) of clouds (S, N_p, 3) as numpy."""
    return embed_mean(encoder, torch.as_tensor(points, dtype=torch.float32)).numpy()


def cloud_statistics(points: np.ndarray) -> np.ndarray:
    """A hand-made reference embedding (S, 12): each cloud's centroid, bounding box and spread."""
    return np.concatenate([points.mean(1), points.min(1), points.max(1), points.std(1)], axis=1)


def probe_encoders(task: str, cfg: Config, root: str = "runs") -> dict:
    """name -> FramedEncoder (random init, Stage I, `--task` runs of cfg.seed), or why it is missing."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        found: dict = {"random init": FramedEncoder(cfg)}
    path = Path(stage1_dir(cfg, root)) / CHECKPOINT_NAME
    if path.exists():
        model = INR(cfg)
        model.load_state_dict(load_checkpoint(str(path), cfg, STAGE1_KIND)["model"])
        found["Stage I"] = FramedEncoder(cfg)
        found["Stage I"].phi.load_state_dict(model.encoder.state_dict())
    else:
        found["Stage I"] = f"no Stage I checkpoint at {path} (python inr_dom.py --stage pretrain)"
    for ablation, name in VARIANTS.items():
        if ablation == "privileged":  # no encoder
            continue
        run = Path(root) / f"{task}-{ablation}-s{cfg.seed}" / "checkpoint.pt"
        if run.exists():
            state = load_checkpoint(str(run), cfg, kind=f"stage2-{task}-{ablation}")
            found[name] = FramedEncoder(cfg)
            found[name].load_state_dict(state["agent"]["modules"]["encoder"])
        else:
            found[name] = f"no run at {run} (python inr_dom.py --task {task} --ablation {ablation})"
    return found


def stage2_diagnostics(metrics_path: Path, warmup: int) -> dict:
    """Key drift and critic / InfoNCE gradient-norm ratio after the warm-up, and the last demo Q vs
    Monte-Carlo return, from a run's metrics.jsonl."""
    lines = [json.loads(x) for x in metrics_path.read_text().splitlines()]
    after = [x for x in lines if x["step"] > warmup]
    values = lambda k: np.array([x[k] for x in after if k in x and np.isfinite(x[k])])
    drift, ratio = values("key_drift"), values("grad_ratio")
    out = {"q_demo": lines[-1].get("q_demo", float("nan")), "mc_demo": lines[-1].get("mc_demo", float("nan"))}
    if len(drift):
        out.update(drift_median=float(np.median(drift)), drift_max=float(drift.max()))
    if len(ratio):
        out.update(ratio_median=float(np.median(ratio)), ratio_p10=float(np.percentile(ratio, 10)),
                   ratio_p90=float(np.percentile(ratio, 90)))
    return out


def untouched_episodes(reference: dict, run: dict) -> tuple[int, int]:
    """(K, N) for two runs' online buffers (EpisodeReplay.state_dict, one seed, so the same starts): of the
    N episodes in which the two policies acted differently, K left the same clouds step for step."""
    ref, other = (dict(zip(b["episode_ids"], b["episodes"])) for b in (reference, run))
    same = lambda i, k: ref[i][k].shape == other[i][k].shape and np.array_equal(ref[i][k], other[i][k])
    acted = [i for i in sorted(ref.keys() & other.keys()) if not same(i, "actions")]
    return sum(same(i, "points") for i in acted), len(acted)


def probe_rows(task: str, cfg: Config, root: str, states: dict, pairs: dict | None) -> dict:
    """probe_scores of the two references and of each encoder probe_encoders finds (a string: why it is
    missing), with the paired twist-sign read-out when `pairs` are given."""
    noise = np.random.default_rng(cfg.seed)
    references = {"noise (reference)": lambda pts: noise.normal(size=(len(pts), cfg.n_z)),
                  "cloud statistics (reference)": lambda pts: cloud_statistics(pts.astype(np.float64))}
    rows = {}
    for name, encoder in {**references, **probe_encoders(task, cfg, root)}.items():
        if isinstance(encoder, str):
            rows[name] = {"missing": encoder}
            continue
        if isinstance(encoder, nn.Module):
            encoder = partial(embed_numpy, encoder.eval())
        rows[name] = probe_scores(encoder(states["points"]), states, cfg.fig_probe_ridge, cfg.cl_top_m,
                                  cfg.cl_frames, cfg.seed)
        if pairs is not None:
            paired = paired_sign_accuracy(encoder(pairs["points"]), pairs["sign"], pairs["pair"], cfg.fig_probe_ridge)
            rows[name].update({f"paired_sign_{k}": v for k, v in paired.items()})
    return rows


def probe_table(rows: dict, cfg: Config, twisted: bool) -> str:
    """The probe's markdown table: one row per encoder, the chance levels in the header."""
    first = rows["noise (reference)"]

    def cell(x: float, sd: float | None = None, d: int = 2) -> str:
        return "n/a" if not np.isfinite(x) else f"{x:.{d}f}" + (f" +- {sd:.{d}f}" if sd is not None else "")

    def sign(r: dict) -> str:  # the paired read-out with its 95 % interval
        return (f"{r['paired_sign_accuracy']:.2f} ({r['paired_sign_low']:.2f}-{r['paired_sign_high']:.2f})"
                if twisted else "n/a")

    header = (f"| encoder | twist sign of {cfg.probe_pairs} mirror pairs (chance 0.50; 95 % interval) | progress "
              f"R^2 | alignment error, other bands (chance {cell(first['alignment_chance'], d=3)}) | DTW positive "
              f"starts with the query's twist sign (chance {cell(first['key_same_sign_chance'])}) |")
    lines = [header, "|---|---|---|---|---|"]
    lines += [f"| {name} | {r['missing']} | | | |" if "missing" in r else
              f"| {name} | {sign(r)} | {cell(r['progress_r2'], r['progress_r2_sd'])} | "
              f"{cell(r['alignment_error'], d=3)} | {cell(r['key_same_sign'])} |" for name, r in rows.items()]
    return "\n".join(lines)


def probe_runs(task: str, cfg: Config, root: str, log: Callable) -> dict:
    """stage2_diagnostics of each Stage II run of `task` found under root, logged, with the episodes each
    variant acted otherwise than INR-DOM in and left its clouds untouched."""
    diagnostics, online = {}, {}
    for ablation, name in VARIANTS.items():
        path = Path(root) / f"{task}-{ablation}-s{cfg.seed}"
        if (path / "checkpoint.pt").exists():
            state = load_checkpoint(str(path / "checkpoint.pt"), cfg, f"stage2-{task}-{ablation}")
            online[ablation] = state["online"]
        if (path / "metrics.jsonl").exists():
            d = diagnostics[name] = stage2_diagnostics(path / "metrics.jsonl", cfg.ft_warmup)
            ratio = (f"grad ratio {d['ratio_median']:.1f} ({d['ratio_p10']:.1f}-{d['ratio_p90']:.1f})"
                     if "ratio_median" in d else "no InfoNCE")
            untouched = ""
            if ablation in ("no-pretrain", "no-contrastive") and {"none", ablation} <= online.keys():  # the encoder's effect
                d["untouched"], d["acted_otherwise"] = untouched_episodes(online["none"], online[ablation])
                untouched = (f"; of {d['acted_otherwise']} training episodes it acted otherwise than INR-DOM in, "
                             f"{d['untouched']} left INR-DOM's clouds bit for bit (the band untouched)")
            log(f"[probe] {name} run: key drift per episode {d.get('drift_median', float('nan')):.3f} "
                f"(max {d.get('drift_max', float('nan')):.2f}), {ratio}, Q on demos {d['q_demo']:.1f} "
                f"vs MC return {d['mc_demo']:.1f}{untouched}")
    return diagnostics


def experiment_probe(task: str, cfg: Config, root: str = "runs", log: Callable = print) -> dict:
    """`--experiment probe`: probe_scores of each encoder on held-out expert episodes of `task`, beside
    two references (i.i.d. noise, cloud_statistics); prints one table, writes root/probe-<task>.json."""
    check_fig_episodes(cfg)
    log(f"[probe] {cfg.fig_episodes} scripted {task} episodes (test seeds {cfg.eval_seed}..)")
    states = expert_states(task, cfg, cfg.fig_episodes)
    twisted, pairs = task == "disentanglement", None
    if twisted:
        log(f"[probe] {cfg.probe_pairs} pairs of mirror starts (+k and -k half twists, test seeds {cfg.eval_seed}..)")
        pairs = paired_starts(cfg, cfg.probe_pairs)
    rows = probe_rows(task, cfg, root, states, pairs)
    table = probe_table(rows, cfg, twisted)
    log(table)
    diagnostics = probe_runs(task, cfg, root, log)
    Path(root).mkdir(parents=True, exist_ok=True)
    (Path(root) / f"probe-{task}.json").write_text(json.dumps({"task": task, "states": len(states["t"]),
                                                                "rows": rows, "runs": diagnostics}, indent=1))
    return {"table": table, "rows": rows, "runs": diagnostics}


def plot_figures(result: dict, out: Path, log: Callable = print) -> list[str]:
    """Draw the figures with matplotlib if it is installed; returns the PNG paths written."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("[figures] matplotlib is not installed: PNGs skipped (the data are in figures.json)")
        return []
    written = []

    def save(fig, name, tight=True):
        if tight:  # (not the latent map: its colour bar spans the panels)
            fig.tight_layout()
        fig.savefig(out / name, dpi=120)
        plt.close(fig)
        written.append(str(out / name))

    if curves := result["reward_curves"]:
        fig, axes = plt.subplots(1, len(curves), figsize=(4.2 * len(curves), 3.2), squeeze=False)
        for ax, task in zip(axes[0], [t for t in TASKS if t in curves]):
            for k, variant in enumerate(VARIANTS.values()):  # one colour per variant in every panel
                if variant in curves[task]:
                    ax.plot(*curves[task][variant], color=f"C{k}", label=variant)
            ax.set(title=task, xlabel="environment step", ylabel="episode return (mean over seeds)")
            ax.legend()
        save(fig, "reward_curves.png")
    rec = result["reconstruction"]
    fig = plt.figure(figsize=(10.5, 3.6))
    for k, key in enumerate(("partial", "reconstruction", "complete")):
        ax = fig.add_subplot(1, 3, k + 1, projection="3d")
        if rec[key] is not None:
            pts = np.asarray(rec[key])  # (n, 3), coloured by height
            ax.scatter(*pts.T, s=3, c=pts[:, 2], cmap="viridis")
        ax.view_init(elev=35, azim=-60)
        found = f"CD {1e3 * rec['cd']:.1f} mm" if rec["reconstruction"] is not None else "extraction failed"
        ax.set_title({"partial": "partial input p", "complete": "complete cloud",
                      "reconstruction": f"INR-DOM ({found})"}[key], fontsize=9)
    fig.suptitle(f"{rec['band']}, T = {rec['twist']} half twists (copy-input CD {1e3 * rec['copy_cd']:.1f} mm)",
                 fontsize=9)
    save(fig, "reconstruction.png")
    maps = result["latent_maps"]
    fig, axes = plt.subplots(1, len(maps), figsize=(4.8 * len(maps), 4.0), squeeze=False)
    for ax, (name, mp) in zip(axes[0], maps.items()):
        xy, ep = np.asarray(mp["xy"]), np.asarray(mp["episode"])
        for e in np.unique(ep):
            ax.plot(*xy[ep == e].T, color="0.8", lw=0.6, zorder=0)
        dots = ax.scatter(*xy.T, c=mp["twist"], cmap="coolwarm", vmin=-2, vmax=2, s=7)
        ax.set_title(f"{name}\nconvergence {mp['convergence']:.2f}", fontsize=9)  # two lines: panels side by side
        ax.set(xlabel="PC 1", ylabel="PC 2")
    fig.colorbar(dots, ax=axes[0].tolist(), label="twist count T (half twists)")
    save(fig, "latent_map.png", tight=False)
    return written


# ==================================================================================================
# 16. CLI: `--task`, `--stage`, `--experiment`, `--expert`, `--smoke` (see `--help`)
# ==================================================================================================


SMOKE = {  # `--smoke`: every stage at a tiny size, end to end
    "n_points": 32, "cam_width": 64, "cam_height": 64, "n_complete": 64, "n_medial": 16,
    "data_pairs_per_type": 2, "data_n_surface": 32, "data_n_near": 32, "data_n_uniform": 32,
    "encoder_widths": (16, 32), "hyper_hidden": 32, "siren_width": 16, "pretrain_steps": 4,
    "pretrain_batch": 2, "pretrain_log_every": 2, "pretrain_ckpt_every": 2, "eval_points": 32,
    "eval_samples": 2, "probe_pairs": 10, "ft_steps": 100, "ft_warmup": 20, "ft_demos": 2, "ft_bc_steps": 4,
    "ft_actor_delay": 20, "ft_eval_episodes": 2, "max_episode_steps": 80, "sac_batch_size": 16, "cl_batch": 4,
    "cl_negatives": 2, "cl_top_m": 2, "cl_pool": 4, "cl_frames": 4, "replay_capacity_episodes": 10, "log_every_s": 1.0,
    "data_cache_dir": "runs/smoke/data", "demo_cache_dir": "runs/smoke/demos", "loo_dir": "runs/smoke/loo",
    "fig_dir": "runs/smoke/figures",  # a smoke run leaves the real runs alone
    "workers": 1}  # two episodes do not pay for starting worker processes


def run_pipeline(task: str, cfg: Config, ablation: str, out_dir: str, resume: bool, log: Callable = print) -> dict:
    """`python inr_dom.py --task TASK`: Stage I (or its cached checkpoint), Stage II, evaluation."""
    encoder_state = None
    if ablation in PRETRAINED:
        log(f"[stage I] pre-training on the nine band types ({cfg.pretrain_steps} steps; reused when cached)")
        model, _ = pretrain(cfg, BAND_TYPES, stage1_dir(cfg), resume=True, log=log)
        encoder_state = model.encoder.state_dict()
    log(f"[stage II] fine-tuning on {task} ({cfg.ft_steps} env steps, ablation {ablation})")
    return fine_tune(task, cfg, ablation, out_dir, encoder_state, resume=resume, log=log)


def _finished_cell(out: str, steps: int) -> dict | None:
    """The result of a Table I cell that finished at this step budget, or None (to be trained)."""
    done = Path(out) / "result.json"
    result = json.loads(done.read_text()) if done.exists() else None
    return result if result is not None and result["steps"] == steps else None


def _table1_job(job) -> dict:
    """One Table I cell and seed, in a worker process (its own log file under its out dir)."""
    task, ablation, seed, cfg, out = job
    cfg = cfg.replace(seed=seed)
    if os.path.exists(os.path.join(out, "result.json")):  # finished before: kept if this config's run
        try:
            load_checkpoint(os.path.join(out, "checkpoint.pt"), cfg, f"stage2-{task}-{ablation}")
        except ValueError as error:
            raise ValueError(f"{error}: a Table I of another config is in {os.path.dirname(out)}; "
                             "move it away, or rerun with that config's flags") from None
    result = _finished_cell(out, cell_steps(ablation, cfg))
    if result is not None:
        return result
    return run_logged(os.path.join(out, "log.txt"), run_pipeline, task, cfg, ablation, out, True)


def _table1_stage1_job(cfg: Config) -> int:
    """Stage I of cfg's seed for Table I, in a worker (its log in the Stage I directory)."""
    out = stage1_dir(cfg)
    run_logged(os.path.join(out, "log.txt"), pretrain, cfg, BAND_TYPES, out)
    return cfg.seed


def experiment_table1(cfg: Config, seeds=(0, 1, 2), tasks=TASKS, variants=tuple(VARIANTS), workers: int = 2,
                      root: str = "runs/table1", log: Callable = print) -> dict:
    """Table I at CPU scale: the three variants and the two reference rows x tasks, the same budget and
    seeds for all, success over cfg.ft_eval_episodes fresh test episodes, mean and spread over `seeds`.
    Independent trainings run `workers` at a time; finished cells are kept, so a rerun resumes."""
    jobs = [(task, ablation, seed, cfg, os.path.join(root, f"{task}-{ablation}-s{seed}"))
            for task in tasks for ablation in variants for seed in seeds]
    to_train = [_finished_cell(out, cell_steps(a, cfg)) is None for _, a, _, _, out in jobs]  # the rest: loaded
    # Seed s's INR-DOM and -cl cells share seed s's Stage I: cfg's seed's trains here, the others'
    # in the workers up front, so no two cells ever train one Stage I at once.
    others = sorted({seed for (_, ablation, seed, *_), train in zip(jobs, to_train)
                     if train and ablation in PRETRAINED and seed != cfg.seed})
    log(f"[table1] Stage I of seed {cfg.seed}{''.join(f', {s}' for s in others)} "
        f"({cfg.pretrain_steps} steps each; reused when cached)")
    pretrain(cfg, BAND_TYPES, stage1_dir(cfg), resume=True, log=log)
    for seed in parallel_map(_table1_stage1_job, [cfg.replace(seed=s) for s in others], workers):
        log(f"[table1] Stage I of seed {seed} ready")
    log(f"[table1] {len(jobs)} cells of {cfg.ft_steps} steps, {sum(to_train)} to train, "
        f"{workers} at a time; each logs to {root}/<task>-<ablation>-s<seed>/log.txt")
    results, t0 = [], time.perf_counter()
    for k, result in enumerate(parallel_map(_table1_job, jobs, workers), 1):
        results.append(result)
        trained, left = sum(to_train[:k]), sum(to_train[k:])  # the ETA counts trained cells only
        per_cell = (time.perf_counter() - t0) / trained if trained else None  # wall time, all workers
        eta = "ETA 0 min" if not left else f"ETA {left * per_cell / 60:.0f} min" if per_cell else "ETA ?"
        log(f"[table1] {k}/{len(jobs)} {result['task']} {VARIANTS[result['ablation']]} seed "
            f"{jobs[k - 1][2]}: success {result['success']:.2f}"
            f"{'' if to_train[k - 1] else ' (finished before)'} | {left} cells to train, {eta}")
    cells, cd_check, final_cd = {}, {}, {}
    for (task, ablation, seed, *_), result in zip(jobs, results):
        cells.setdefault((ablation, task), []).append(100 * result["success"])
        cd_check.setdefault((ablation, task), []).append(100 * result["cd_check"])
        final_cd.setdefault((ablation, task), []).append(1e3 * result["final_cd"])

    def markdown(values: dict, digits: int) -> str:  # variants x tasks, mean +- std over seeds
        header = "| variant | " + " | ".join(tasks) + " |\n|---|" + "---|" * len(tasks)
        rows = ["| " + name + " | " + " | ".join(
            f"{np.mean(values[(a, t)]):.{digits}f} +- {np.std(values[(a, t)]):.{digits}f}" for t in tasks) + " |"
            for a, name in VARIANTS.items() if a in variants]
        return header + "\n" + "\n".join(rows)

    table, check_table, cd_table = markdown(cells, 0), markdown(cd_check, 0), markdown(final_cd, 1)
    os.makedirs(root, exist_ok=True)
    name = "table1" if tuple(tasks) == TASKS else "table1-" + "-".join(tasks)  # a column: its own file
    Path(root, f"{name}.md").write_text(
        f"Success rate [%] over {cfg.ft_eval_episodes} test episodes, mean +- std over seeds {list(seeds)}\n\n"
        f"{table}\n\nThe paper's check, CD <= delta at the end [%], the same episodes\n\n{check_table}\n\n"
        f"Final CD to the goal [mm], the same episodes (lower is closer; progress short of success)\n\n{cd_table}\n")
    Path(root, f"{name}.json").write_text(json.dumps(
        [{"task": j[0], "ablation": j[1], "seed": j[2], **r} for j, r in zip(jobs, results)], indent=1))
    log(table + "\n\nthe paper's CD check [%]\n" + check_table + "\n\nfinal CD [mm]\n" + cd_table)
    return {"table": table, "cd_table": cd_table, "cells": {f"{a}/{t}": v for (a, t), v in cells.items()},
            "final_cd_mm": {f"{a}/{t}": v for (a, t), v in final_cd.items()}}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="inr_dom.py", description="INR-DOM reference at CPU scale. `--task TASK` "
                                "alone runs the whole pipeline: Stage I pre-training (cached), Stage II fine-tuning, "
                                "evaluation.")
    p.add_argument("--task", choices=TASKS, help="the task to train, or to roll out with --expert")
    p.add_argument("--ablation", choices=ABLATIONS, default="none", help="none = INR-DOM, no-pretrain = INR-DOM -p, "
                   "no-contrastive = INR-DOM -cl; reference rows: bc = the demos cloned into encoder and actor, no RL; "
                   "privileged = the same SAC on the simulator's true state, no camera or encoder")
    p.add_argument("--stage", choices=["pretrain"], help="run only Stage I pre-training")
    p.add_argument("--experiment", choices=["recon", "table1", "figures", "probe"], help="recon: the leave-one-out "
                   "reconstruction table (INR-DOM, -skel, copy-the-input floor); table1: the three variants x three "
                   "tasks (or --task's column) x --seeds, to runs/table1/; figures: reward curves (of table1), a "
                   "reconstruction panel, the latent map, to runs/figures/; probe: linear read-outs of twist sign and "
                   "progress from z, and cross-episode alignment, for each encoder found (--task, default "
                   "disentanglement)")
    p.add_argument("--seeds", type=int, default=3, help="training seeds of --experiment table1")
    p.add_argument("--resume", action="store_true", help="continue from the run's checkpoint")
    p.add_argument("--smoke", action="store_true", help="every stage at a tiny size (< 1 min)")
    p.add_argument("--out", default=None, help="output directory (default runs/TASK-ABLATION-sSEED)")
    p.add_argument("--expert", type=int, metavar="N", help="run the scripted expert for N seeded episodes of --task "
                   "and print its success rate")
    p.add_argument("--random", type=int, metavar="N", help="the same for a uniform random policy")
    p.add_argument("--do-nothing", type=int, metavar="N", help="the same for a policy that keeps the jaws open and "
                   "does not move")
    p.add_argument("--tear", type=int, metavar="N", help="the same for a policy that drags the band until it "
                   "overstretches (a guard's ending never pays)")
    p.add_argument("--render", action="store_true", help="with a baseline flag: write a picture strip of the first "
                   "episode under runs/")
    p.add_argument("--bench", choices=["sim"], help="sim: simulator, observation, SAC-update and Stage I "
                   "rates (their top costs: python -m cProfile, README)")
    p.add_argument("--seed", type=int, default=Config.seed, help="master seed")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="set any Config field, parsed by its type (repeatable; after --smoke), e.g. "
                   "ft_steps=2000, ft_demos=0, n_points=256, seal_arc=1, workers=1, threads=1, device=cuda")
    return p


def parse_overrides(items: list[str]) -> dict:
    """`FIELD=VALUE` strings -> {field: value}, each value parsed as its Config field's type."""
    defaults, out = asdict(Config()), {}
    annotations = {f.name: str(f.type) for f in fields(Config)}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in defaults:
            raise ValueError(f"{item!r} is not FIELD=VALUE with a Config field; valid: {sorted(defaults)}")
        kind = type(defaults[name])
        try:
            if kind is bool:
                value = {"true": True, "false": False}[text.lower()]
            elif kind is tuple:  # numbers; as many as the default's unless annotated tuple[int, ...]
                value = tuple(ast.literal_eval(text))
                fixed = "..." not in annotations[name]
                if not value or (fixed and len(value) != len(defaults[name])) \
                        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                    raise ValueError
            else:
                value = kind(text)
        except (ValueError, TypeError, SyntaxError, KeyError):
            what = (f"tuple of {len(defaults[name])} numbers" if kind is tuple and "..." not in annotations[name]
                    else "non-empty tuple of numbers" if kind is tuple else kind.__name__)
            raise ValueError(f"{name} takes a {what}, got {text!r}") from None
        out[name] = value
    return out


CLI_LEAST = {"ft_steps": 1, "ft_eval_episodes": 1, "sac_utd_ratio": 1, "ft_demos": 0, "pretrain_steps": 1,
             "data_pairs_per_type": 1, "n_points": 1, "threads": 0, "workers": 0}


def check_config(cfg: Config, task: str | None) -> None:
    """Every range a run depends on, before any stage starts (the CLI's check; each stage checks its own too)."""
    for name, least in CLI_LEAST.items():
        if getattr(cfg, name) < least:
            raise ValueError(f"{name} must be >= {least}, got {getattr(cfg, name)}")
    if cfg.dt <= 0 or cfg.substeps < 1:
        raise ValueError(f"dt must be > 0 and substeps >= 1, got {cfg.dt}, {cfg.substeps}")
    if cfg.eval_points > cfg.n_points:
        raise ValueError(f"eval_points ({cfg.eval_points}) exceeds n_points ({cfg.n_points})")
    check_data_config(cfg)
    check_stage1_config(cfg)
    check_stage2_config(cfg)
    if task is not None:
        make_env(task, cfg).close()  # the task's own fields (e.g. seal_arc)


def _terminate_as_interrupt(signum, frame):
    """`kill PID` (SIGTERM) stops a run as Ctrl-C does: pool workers get SIGINT, and every stage saves."""
    import multiprocessing

    for child in multiprocessing.active_children():
        os.kill(child.pid, signal.SIGINT)
    on_interrupt = signal.getsignal(signal.SIGINT)  # Stage I defers it to the end of the step
    if callable(on_interrupt):
        on_interrupt(signal.SIGINT, frame)
    else:  # SIGINT ignored (a job started in the background) or default
        raise KeyboardInterrupt


def main(argv=None) -> int:
    previous = signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    try:
        return run_cli(argv)
    finally:
        signal.signal(signal.SIGTERM, previous)


def cli_config(args: argparse.Namespace) -> Config:
    """The run's Config: --seed, then --smoke, then each --set; every range checked before any stage
    starts, threads and device set up. A ValueError names a bad field or value."""
    cfg = Config(seed=args.seed).replace(**{**(SMOKE if args.smoke else {}), **parse_overrides(args.set)})
    if any(item.partition("=")[0] == "seed" for item in args.set):
        raise ValueError("set the seed with --seed N (it also names the run's directory)")
    check_config(cfg, args.task)
    configure_runtime(cfg)
    resolve_device(cfg)
    return cfg


def run_experiment(args: argparse.Namespace, cfg: Config) -> None:
    """`--experiment recon | probe | figures | table1`; a smoke run writes beside the real results."""
    if args.experiment == "recon":
        result = leave_one_out(cfg, BAND_TYPES, workers=resolve_workers(cfg))
        name = "runs/smoke-recon" if args.smoke else "runs/recon"
        os.makedirs("runs", exist_ok=True)
        Path(f"{name}.md").write_text(result["table"] + "\n")
        Path(f"{name}.json").write_text(json.dumps(result["rows"], indent=1))
        print(f"wrote {name}.md and {name}.json")
    elif args.experiment == "probe":
        experiment_probe(args.task or "disentanglement", cfg, "runs/smoke" if args.smoke else "runs")
    elif args.experiment == "figures":
        experiment_figures(cfg, "runs/smoke-table1" if args.smoke else "runs/table1")
    elif args.experiment == "table1":
        experiment_table1(cfg, tuple(range(args.seed, args.seed + args.seeds)),
                          tasks=TASKS if args.task is None else (args.task,), workers=resolve_workers(cfg),
                          root="runs/smoke-table1" if args.smoke else "runs/table1")


def run_cli(argv=None) -> int:
    """The command line (`--help`); returns the exit code: 0, 2 for bad input, 130 after Ctrl-C."""
    args = build_parser().parse_args(argv)
    baseline = next((flag for flag in BASELINES if getattr(args, flag.replace("-", "_")) is not None), None)
    try:
        if args.seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
        cfg = cli_config(args)
        if args.bench:
            print_bench_sim(cfg)
        elif baseline is not None:
            n = getattr(args, baseline.replace("-", "_"))
            if args.task is None or n < 1:
                raise ValueError(f"--{baseline} N needs --task and N >= 1")
            report_rollouts(args.task, baseline, n, cfg, render=args.render)
        elif args.stage == "pretrain":
            pretrain(cfg, BAND_TYPES, stage1_dir(cfg), resume=True)
        elif args.experiment is not None:
            run_experiment(args, cfg)
        elif args.task is not None:
            out = args.out or os.path.join("runs", ("smoke-" if args.smoke else "")
                                           + f"{args.task}-{args.ablation}-s{args.seed}")
            run_pipeline(args.task, cfg, args.ablation, out, args.resume)
        else:
            build_parser().print_help()
        return 0
    except KeyboardInterrupt:
        again = "rerun the same command (it resumes)" if args.experiment else "rerun with --resume"
        print(f"interrupted; the last checkpoints are kept ({again})", file=sys.stderr)
        return 130
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
