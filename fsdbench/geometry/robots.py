"""Robots: a 2D point mass and the 7-DoF Franka Panda (FK through pytorch-kinematics).

A robot exposes its joint limits and a batched, differentiable map from configurations to the
centres (and radii) of its collision spheres. torch and pytorch_kinematics are imported lazily.
"""

from __future__ import annotations

import contextlib
import io
import os
from functools import cached_property
from importlib import resources

import numpy as np

from fsdbench.errors import UserError


class Robot:
    """Interface shared by all robots."""

    name: str
    dof: int
    workspace_dim: int
    # Largest allowed C-space distance between consecutive checked configurations (validity checker).
    check_step: float
    # Start-goal distance threshold and cutoff margins used by data generation (mpd-reference §2.1).
    start_goal_threshold: float
    dataset_cutoff: float
    # Cutoff of the reference's inference queries: start and goal lie this far beyond the collision
    # radius (mpd-reference §5.1, environments.md §9.2: 0.05 for every environment).
    inference_cutoff: float = 0.05
    q_lower: np.ndarray
    q_upper: np.ndarray
    sphere_radii: np.ndarray

    def spheres(self, q):
        """Collision-sphere centres [..., S, workspace_dim] for configurations q [..., dof] (torch)."""
        raise NotImplementedError

    def self_collision_distance(self, q):
        """Signed self-clearance [..., P] (negative = self-collision), or None for robots without one."""
        return None

    def self_collision(self, q, centers=None):
        """Bool [...]: the configuration collides with itself (False for robots without links)."""
        import torch

        return torch.zeros(q.shape[:-1], dtype=torch.bool)

    def mpd_self_distance(self, q):
        """Distances [..., P] of the MPD reference self-collision model, or None."""
        return None

    def links(self, q) -> dict:
        """Link-frame origins {name: [..., 3]} (robots with kinematics)."""
        return {}

    def step_distance(self, dq):
        """C-space distance used for path discretisation (per segment)."""
        raise NotImplementedError

    def validate_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.shape[-1] != self.dof:
            raise UserError(f"{self.name} configurations have {self.dof} values, got {q.shape[-1]}")
        if not np.all(np.isfinite(q)):
            raise UserError("configuration contains NaN or infinite values")
        return q

    def sample_uniform(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.q_lower, self.q_upper, size=(n, self.dof))


class PointMass(Robot):
    """Point robot in [-1, 1]^2 with a single collision disc of radius 0.01 (no self-collision)."""

    name = "pointmass"
    dof = 2
    workspace_dim = 2
    check_step = 0.005  # Euclidean distance between checked points (<= the 0.01 radius)
    start_goal_threshold = 1.0
    dataset_cutoff = 0.02
    q_lower = np.array([-1.0, -1.0])
    q_upper = np.array([1.0, 1.0])
    sphere_radii = np.array([0.01])
    sphere_links = ("point",)

    def spheres(self, q):
        return q[..., None, :]

    def step_distance(self, dq):
        import torch

        return torch.linalg.vector_norm(dq, dim=-1)


# 44 collision spheres: (parent link, offset in link frame, radius); environments.md §8.6.
PANDA_SPHERES = [
    ("panda_link2", (0.0, 0.0, 0.03), 0.075), ("panda_link2", (0.0, 0.0, 0.08), 0.075),
    ("panda_link2", (0.0, -0.12, 0.0), 0.075), ("panda_link2", (0.0, -0.17, 0.0), 0.075),
    ("panda_link3", (0.0, 0.0, -0.06), 0.065), ("panda_link3", (0.0, 0.0, -0.1), 0.075),
    ("panda_link3", (0.08, 0.06, 0.0), 0.07), ("panda_link3", (0.08, 0.02, 0.0), 0.07),
    ("panda_link4", (0.0, 0.0, 0.02), 0.07), ("panda_link4", (0.0, 0.0, 0.06), 0.07),
    ("panda_link4", (-0.08, 0.095, 0.0), 0.075), ("panda_link4", (-0.08, 0.06, 0.0), 0.07),
    ("panda_link5", (0.0, 0.055, 0.0), 0.085), ("panda_link5", (0.0, 0.075, 0.0), 0.085),
    ("panda_link5", (0.0, 0.0, -0.22), 0.085), ("panda_link5", (0.0, 0.05, -0.18), 0.075),
    ("panda_link5", (0.01, 0.08, -0.14), 0.06), ("panda_link5", (0.01, 0.085, -0.11), 0.06),
    ("panda_link5", (0.01, 0.09, -0.08), 0.06), ("panda_link5", (0.01, 0.095, -0.05), 0.06),
    ("panda_link5", (-0.01, 0.08, -0.14), 0.06), ("panda_link5", (-0.01, 0.085, -0.11), 0.06),
    ("panda_link5", (-0.01, 0.09, -0.08), 0.06), ("panda_link5", (-0.01, 0.095, -0.05), 0.06),
    ("panda_link6", (0.0, 0.0, 0.0), 0.075), ("panda_link6", (0.08, 0.03, 0.0), 0.075),
    ("panda_link6", (0.08, -0.01, 0.0), 0.075),
    ("panda_link7", (0.0, 0.0, 0.07), 0.075), ("panda_link7", (0.02, 0.04, 0.08), 0.04),
    ("panda_link7", (0.04, 0.02, 0.08), 0.04), ("panda_link7", (0.04, 0.06, 0.085), 0.04),
    ("panda_link7", (0.06, 0.04, 0.085), 0.04),
    ("panda_hand", (0.0, -0.075, 0.01), 0.04), ("panda_hand", (0.0, -0.015, 0.01), 0.04),
    ("panda_hand", (0.0, 0.015, 0.01), 0.04), ("panda_hand", (0.0, 0.075, 0.01), 0.04),
    ("panda_hand", (0.0, -0.075, 0.03), 0.04), ("panda_hand", (0.0, -0.015, 0.03), 0.04),
    ("panda_hand", (0.0, 0.015, 0.03), 0.04), ("panda_hand", (0.0, 0.075, 0.03), 0.04),
    ("panda_hand", (0.0, -0.075, 0.05), 0.04), ("panda_hand", (0.0, -0.015, 0.05), 0.04),
    ("panda_hand", (0.0, 0.015, 0.05), 0.04), ("panda_hand", (0.0, 0.075, 0.05), 0.04),
]

# Self-collision link pairs of the reference (environments.md §8.7).
PANDA_SELF_PAIRS = [
    ("panda_hand", "panda_link0"), ("panda_hand", "panda_link1"), ("panda_hand", "panda_link2"),
    ("panda_link6", "panda_link0"), ("panda_link6", "panda_link1"), ("panda_link6", "panda_link2"),
    ("panda_link5", "panda_link0"), ("panda_link5", "panda_link1"), ("panda_link5", "panda_link2"),
    ("panda_link4", "panda_link1"),
]
# The exact checker tests these pairs on the collision spheres. link0 and link1 carry no spheres in
# the reference model, so the base column is represented by spheres on the base axis (radius 0.08,
# z = 0.05..0.30, below link 2's spheres), which is where the hand or forearm would hit it.
PANDA_BASE_SPHERES = [((0.0, 0.0, z), 0.08) for z in (0.05, 0.15, 0.25)]
PANDA_FRAMES = ("panda_link2", "panda_link3", "panda_link4", "panda_link5", "panda_link6",
                "panda_link7", "panda_hand")
PANDA_ALL_FRAMES = ("panda_link0", "panda_link1", *PANDA_FRAMES[:-1], "panda_link8", "panda_hand", "ee_link")


class Panda(Robot):
    """Franka Panda without gripper; base at the world origin."""

    name = "panda"
    dof = 7
    workspace_dim = 3
    check_step = 0.01  # max |Δq_i| (rad) between checked configurations
    start_goal_threshold = 1.83
    dataset_cutoff = 0.05
    q_lower = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
    q_upper = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
    velocity_limits = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
    sphere_radii = np.array([r for _, _, r in PANDA_SPHERES])
    sphere_links = tuple(link for link, _, _ in PANDA_SPHERES)

    def __init__(self, dtype=None):
        self._dtype = dtype

    @staticmethod
    def urdf_bytes() -> bytes:
        return resources.files("fsdbench.geometry").joinpath("assets/panda_kinematic.urdf").read_bytes()

    @cached_property
    def chain(self):
        import pytorch_kinematics as pk

        from fsdbench.runtime import torch_setup

        torch = torch_setup()
        # pytorch-kinematics prints harmless URDF-parser warnings; keep the user's terminal clean.
        with open(os.devnull, "w") as devnull, contextlib.redirect_stderr(devnull), \
                contextlib.redirect_stdout(io.StringIO()):
            chain = pk.build_chain_from_urdf(self.urdf_bytes())
        return chain.to(dtype=self._dtype or torch.float32)

    def _chain_for(self, dtype):
        if dtype == self.chain.dtype:
            return self.chain
        key = f"_chain_{dtype}"
        if not hasattr(self, key):
            import copy

            # Chain.to() converts in place and returns the same object: convert a copy
            setattr(self, key, copy.deepcopy(self.chain).to(dtype=dtype))
        return getattr(self, key)

    @cached_property
    def _sphere_tables(self):
        """Per frame: its index in PANDA_FRAMES and its spheres' homogeneous offsets [4, k]."""
        import torch

        tables = []
        for f, frame in enumerate(PANDA_FRAMES):
            offs = [(*off, 1.0) for link, off, _ in PANDA_SPHERES if link == frame]
            tables.append((f, torch.tensor(offs, dtype=torch.float64).T))
        return tables

    def frame_matrices(self, q, frames=PANDA_FRAMES):
        """Homogeneous transforms [..., F, 4, 4] of the named frames."""
        import torch

        chain = self._chain_for(q.dtype)
        flat = q.reshape(-1, self.dof)
        fk = chain.forward_kinematics(flat, frame_indices=chain.get_frame_indices(*frames))
        mats = torch.stack([fk[f].get_matrix() for f in frames], dim=1)
        return mats.reshape(*q.shape[:-1], len(frames), 4, 4)

    def spheres(self, q):
        import torch

        mats = self.frame_matrices(q).reshape(-1, len(PANDA_FRAMES), 4, 4)
        # PANDA_SPHERES is grouped by frame in PANDA_FRAMES order, so concatenation keeps its order.
        parts = [mats[:, f, :3, :] @ offs.to(q.dtype) for f, offs in self._sphere_tables]  # [m, 3, k]
        centers = torch.cat(parts, dim=-1).transpose(-1, -2).contiguous()
        return centers.reshape(*q.shape[:-1], len(PANDA_SPHERES), 3)

    def links(self, q) -> dict:
        mats = self.frame_matrices(q, PANDA_ALL_FRAMES)
        return {name: mats[..., i, :3, 3] for i, name in enumerate(PANDA_ALL_FRAMES)}

    @cached_property
    def _self_groups(self):
        """Sphere groups of the self-collision pairs: {hand, link6, link5} vs {link2, base column};
        link4 vs the base column (link1)."""
        import torch

        links = self.sphere_links

        def ids(*names):
            return torch.tensor([i for i, link in enumerate(links) if link in names])

        base_c = torch.tensor([c for c, _ in PANDA_BASE_SPHERES], dtype=torch.float64)
        base_r = torch.tensor([r for _, r in PANDA_BASE_SPHERES], dtype=torch.float64)
        radii = torch.as_tensor(self.sphere_radii, dtype=torch.float64)
        return (ids("panda_hand", "panda_link6", "panda_link5"), ids("panda_link2"), ids("panda_link4"),
                base_c, base_r, radii)

    def _self_pair_terms(self, centers, squared: bool):
        import torch

        upper, link2, link4, base_c, base_r, radii = self._self_groups
        dt = centers.dtype
        r = radii.to(dt)
        bc, br = base_c.to(dt), base_r.to(dt)
        cu = centers[..., upper, :]

        def clear(a, ra, b, rb):
            diff = a[..., :, None, :] - b[..., None, :, :]
            rs = ra[:, None] + rb
            if squared:  # (d^2 - (ra+rb)^2) has the sign of the clearance and needs no sqrt
                return ((diff * diff).sum(dim=-1) - rs * rs).flatten(-2)
            return (torch.linalg.vector_norm(diff, dim=-1) - rs).flatten(-2)

        return torch.cat([clear(cu, r[upper], centers[..., link2, :], r[link2]),
                          clear(cu, r[upper], bc, br),
                          clear(centers[..., link4, :], r[link4], bc, br)], dim=-1)

    def self_collision_distance(self, q, centers=None):
        """Sphere-sphere clearances [..., P] over the reference's self-collision link pairs."""
        return self._self_pair_terms(self.spheres(q) if centers is None else centers, squared=False)

    def self_collision(self, q, centers=None):
        """Bool [...]: some self-collision sphere pair intersects."""
        return (self._self_pair_terms(self.spheres(q) if centers is None else centers, squared=True) < 0).any(-1)

    def mpd_self_distance(self, q):
        """The MPD reference self-collision model (environments.md §8.7): 160 point distances."""
        import torch

        order = ["panda_hand", "panda_link0", "panda_link1", "panda_link2", "panda_link3",
                 "panda_link4", "panda_link5", "panda_link6"]
        lk = self.links(q)
        verts = torch.stack([lk[n] for n in order], dim=-2)  # [..., 8, 3]
        u = torch.linspace(0, len(order) - 1, 32, dtype=q.dtype)
        i0 = u.floor().long().clamp(max=len(order) - 2)
        w = (u - i0)[:, None]
        pts = verts[..., i0, :] * (1 - w) + verts[..., i0 + 1, :] * w  # [..., 32, 3]
        pts = pts.reshape(*pts.shape[:-2], len(order), 4, 3)
        pos = {n: i for i, n in enumerate(order)}
        d = []
        for la, lb in PANDA_SELF_PAIRS:
            pa, pb = pts[..., pos[la], :, :], pts[..., pos[lb], :, :]
            d.append(torch.linalg.vector_norm(pa[..., :, None, :] - pb[..., None, :, :], dim=-1).flatten(-2))
        return torch.cat(d, dim=-1)

    def step_distance(self, dq):
        return dq.abs().amax(dim=-1)


ROBOTS = {"pointmass": PointMass, "panda": Panda}


def make_robot(name: str) -> Robot:
    if name not in ROBOTS:
        raise UserError(f"unknown robot '{name}'; valid: {', '.join(ROBOTS)}")
    return ROBOTS[name]()
