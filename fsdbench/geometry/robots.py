"""Robots: a 2D point mass and the 7-DoF Franka Panda (FK through pytorch-kinematics).

A robot exposes its joint limits and a batched, differentiable map from configurations to the
centres (and radii) of its collision spheres. torch and pytorch_kinematics are imported lazily.
"""

from __future__ import annotations

import contextlib
import hashlib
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

    def reach_box(self) -> tuple[np.ndarray, np.ndarray]:
        """An axis-aligned box holding every collision-sphere centre within the joint limits."""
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

    def reach_box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.q_lower.copy(), self.q_upper.copy()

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
        # parsed on the CPU, then moved to the current device (`fsdbench.device`)
        with open(os.devnull, "w") as devnull, contextlib.redirect_stderr(devnull), \
                contextlib.redirect_stdout(io.StringIO()), torch.device("cpu"):
            chain = pk.build_chain_from_urdf(self.urdf_bytes())
        return chain.to(dtype=self._dtype or torch.float32, device=torch.get_default_device())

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

    def reach_box(self) -> tuple[np.ndarray, np.ndarray]:
        """An axis-aligned box holding every collision-sphere centre at any configuration."""
        k = self.kinematics
        return k.reach_centre - k.reach_radius, k.reach_centre + k.reach_radius

    @cached_property
    def kinematics(self) -> ChainKinematics:
        """The same chain composed in fused batched operations: the validity checker's FK.

        Its constants come from pytorch-kinematics' parse of the URDF, kept under <workdir>/cache
        keyed by the URDF, the sphere table, the dtype, the device type, the file layout and the
        torch and pytorch-kinematics versions, so a command that only checks need not import
        pytorch-kinematics (0.6 s; docs/decisions.md: checker-speed). A cache file that fails to
        load or to match its key is rebuilt, not used."""
        from importlib.metadata import version

        from fsdbench.data.storage import cached_arrays
        from fsdbench.runtime import torch_setup, workdir

        torch = torch_setup()
        spheres = [(PANDA_FRAMES.index(link), off) for link, off, _ in PANDA_SPHERES]
        tag = (PANDA_FRAMES, spheres, str(self._dtype), torch.get_default_device().type, ChainKinematics.FORMAT,
               torch.__version__, version("pytorch-kinematics"))
        key = hashlib.sha256(self.urdf_bytes() + repr(tag).encode()).hexdigest()[:16]
        path = workdir() / "cache" / f"panda-kinematics-{key}.npz"
        arrays = cached_arrays(path, key, lambda: ChainKinematics(self.chain, PANDA_FRAMES, spheres).to_arrays())
        try:
            return ChainKinematics.from_arrays(arrays)
        except ValueError:  # an intact file of malformed constants: parse again
            return ChainKinematics(self.chain, PANDA_FRAMES, spheres)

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

    @cached_property
    def self_pair_radii(self):
        """Radius sums [P] of the self-collision sphere pairs, in `self_collision_distance`'s order."""
        import torch

        upper, link2, link4, _, base_r, radii = self._self_groups
        return torch.cat([(radii[upper][:, None] + radii[link2]).flatten(),
                          (radii[upper][:, None] + base_r).flatten(),
                          (radii[link4][:, None] + base_r).flatten()])

    @cached_property
    def _self_slices(self):
        """The self-collision groups as slices of PANDA_SPHERES (grouped by frame): upper arm = link5
        and link6, hand; lower = link2; elbow = link4; the base column is constant."""
        links = self.sphere_links

        def span(*names):
            ids = [i for i, link in enumerate(links) if link in names]
            assert ids == list(range(ids[0], ids[-1] + 1)), names
            return slice(ids[0], ids[-1] + 1)

        return (span("panda_link5", "panda_link6"), span("panda_hand")), span("panda_link2"), span("panda_link4")

    @cached_property
    def frame_bounds(self):
        """Per frame of PANDA_FRAMES: (first sphere, sphere count, bounding radius) with the bound's
        centre at the mean of the frame's sphere centres (a rigid, affine-invariant point)."""
        out, first = [], 0
        for frame in PANDA_FRAMES:
            mine = [(np.array(off), r) for link, off, r in PANDA_SPHERES if link == frame]
            centre = np.mean([o for o, _ in mine], axis=0)
            out.append((first, len(mine), max(float(np.linalg.norm(o - centre)) + r for o, r in mine)))
            first += len(mine)
        return out

    def self_far(self, c, band: float):
        """Bool [M]: every self-collision pair of centres c [M, 3, S] is certainly clear by more than
        `band`: each upper-arm sphere clears the bounding spheres of link2 and of the base column, and
        each elbow sphere the base column's, by more than `band` (58 squared distances, not 201)."""
        uppers, link2, link4 = self._self_slices
        key = ("_self_far_consts", c.dtype, band)
        if key not in self.__dict__:
            _, _, _, base_c, base_r, radii = self._self_groups
            bc = base_c.mean(dim=0)
            br = float(((base_c - bc).norm(dim=1) + base_r).max())
            r2 = self.frame_bounds[PANDA_FRAMES.index("panda_link2")][2]
            reach = {name: ((radii[sl] + rad + band) ** 2).to(c.dtype)
                     for name, sl, rad in [("elbow_base", link4, br)] +
                     [(f"upper{i}_{w}", sl, rad) for i, sl in enumerate(uppers)
                      for w, rad in (("base", br), ("link2", r2))]}
            self.__dict__[key] = (bc.to(c.dtype), reach)
        bc, reach = self.__dict__[key]
        b2 = c[:, :, link2].mean(dim=2)  # [M, 3]: link2's bounding centre

        def far(sl, centre, name):
            d = c[:, :, sl]
            sq = sum((d[:, i] - centre[..., i, None]) ** 2 for i in range(3))  # [M, a]
            return (sq > reach[name]).all(dim=1)

        ok = far(link4, bc, "elbow_base")
        for i, sl in enumerate(uppers):
            ok &= far(sl, bc, f"upper{i}_base") & far(sl, b2, f"upper{i}_link2")
        return ok

    def self_margin(self, c, dtype):
        """Per configuration, the smallest (d² − rs²) / (2 rs) over the self-collision sphere pairs, for
        centres c [M, 3, S] (coordinate-major): its sign is that of the smallest clearance d − rs, and
        it differs from d − rs by the factor (d + rs) / (2 rs) (≈ 1 near contact)."""
        import torch

        uppers, link2, link4 = self._self_slices
        key = ("_self_margin_consts", dtype)
        if key not in self.__dict__:
            _, _, _, base_c, base_r, radii = self._self_groups
            r = radii.to(dtype)
            bc = base_c.to(dtype).T.contiguous()  # [3, 3]

            def pair(ra, rb):
                rs = ra[:, None] + rb
                return rs * rs, 1 / (2 * rs)

            self.__dict__[key] = (bc, (bc * bc).sum(0),
                                  [(pair(r[u], r[link2]), pair(r[u], base_r.to(dtype))) for u in uppers],
                                  pair(r[link4], base_r.to(dtype)))
        bc, bc2, upper_consts, elbow_consts = self.__dict__[key]
        sq = c[:, 0] * c[:, 0] + c[:, 1] * c[:, 1] + c[:, 2] * c[:, 2]  # [M, S]

        def to_base(sl, consts):  # against the constant base column: one GEMM
            rs2, inv = consts
            cross = c[:, :, sl].transpose(1, 2) @ bc  # [M, a, 3]
            return ((sq[:, sl, None] + bc2 - 2 * cross - rs2) * inv).flatten(1).amin(dim=1)

        best = to_base(link4, elbow_consts)
        lower = c[:, :, link2]
        for sl, (c2, cb) in zip(uppers, upper_consts, strict=True):
            rs2, inv = c2
            cross = c[:, :, sl].transpose(1, 2) @ lower  # [M, a, 4]
            d2 = sq[:, sl, None] + sq[:, None, link2] - 2 * cross
            best = torch.minimum(best, ((d2 - rs2) * inv).flatten(1).amin(dim=1))
            best = torch.minimum(best, to_base(sl, cb))
        return best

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


class ChainKinematics:
    """Collision-sphere centres of a serial revolute/fixed chain for large batches without autograd.

    The robot model is pytorch-kinematics' own: the chain it parsed from the URDF, read through its
    public frame tree (each frame's link offset, joint offset, joint axis and type). The composition is
    ours: per frame one GEMM of the running rotation with the constant block [Rs | ps | the parent
    frame's sphere offsets], then the joint's rotation: for an axis ±z (every Panda joint) two columns
    recombined with cos q and sin q, for another axis Rodrigues' formula R = A + sin q · AK +
    (1 − cos q) · AK² (block [Rs | Rs K | Rs K² | ps | …]); no 4×4 matrices, no Transform3d objects. A
    fixed frame's constants fold into the next block at run time (`_constants`), so only moving joints
    cost a GEMM. Checked against `Chain.forward_kinematics` in tests/test_fk.py."""

    def __init__(self, chain, frames, spheres):
        """`frames`: the frames that carry spheres, root to tip; `spheres`: (frame index, offset) each,
        grouped by frame in `frames` order."""
        import torch

        joints = chain.get_joint_parameter_names()
        path, frame = [], chain.find_frame(chain.get_frame_names(exclude_fixed=False)[0])
        while True:  # the serial path from the root to the last sphere frame
            path.append(frame)
            if frame.name == frames[-1]:
                break
            nxt = [c for c in frame.children if frames[-1] in self._subtree(c)]
            if not nxt:
                raise ValueError(f"frame '{frames[-1]}' is not below the chain's root")
            frame = nxt[0]
        offsets = {f: [off for g, off in spheres if g == f] for f in range(len(frames))}
        self.n_spheres = len(spheres)
        # per step: (joint index or -1, (rotation kind, sign), constant block [3, C] float64, sphere
        # columns of the previous frame at the block's end)
        self.steps = []
        statics = []  # each frame's link offset @ joint offset [4, 4]
        pending = None  # sphere offsets [3, k] of the frame just composed, emitted by the next GEMM
        for fr in path:
            static = torch.eye(4, dtype=torch.float64)
            for t in (fr.link.offset, fr.joint.offset):
                if t is not None:
                    static = static @ t.get_matrix()[0].to(torch.float64)
            statics.append(static)
            rs, ps = static[:3, :3], static[:3, 3:]
            if fr.joint.joint_type == "revolute":
                a = fr.joint.axis.to(torch.float64)
                a = a / a.norm()
                joint = joints.index(fr.joint.name)
                if abs(abs(float(a[2])) - 1) < 1e-12:  # about ±z: R = [c·A0 + s·A1, c·A1 − s·A0, A2]
                    cols, kind = [rs, ps], ("z", 1.0 if float(a[2]) > 0 else -1.0)
                else:  # Rodrigues: R = A + sin q · AK + (1 − cos q) · AK²
                    k = torch.tensor([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]],
                                     dtype=torch.float64)
                    cols, kind = [rs, rs @ k, rs @ k @ k, ps], ("axis", 1.0)
            elif fr.joint.joint_type == "fixed":
                cols, joint, kind = [rs, ps], -1, ("fixed", 1.0)
            else:
                raise ValueError(f"joint type '{fr.joint.joint_type}' of frame '{fr.name}' is not supported")
            if pending is not None:
                cols.append(pending)
            self.steps.append((joint, kind, torch.cat(cols, dim=1), 0 if pending is None else pending.shape[1]))
            pending = None
            if fr.name in frames:
                offs = offsets[frames.index(fr.name)]
                pending = torch.tensor(offs, dtype=torch.float64).T if offs else None
        self.last = pending  # the tip frame's spheres, emitted after the loop
        self._blocks: dict = {}
        # A ball holding every sphere centre at any q: up to the first moving joint the frames are
        # fixed; after it, each translation and sphere offset adds at most its length.
        first = next(i for i, (j, _, _, _) in enumerate(self.steps) if j >= 0)
        fixed = torch.linalg.multi_dot(statics[:first + 1]) if first else statics[0]
        reach = sum(float(m[:3, 3].norm()) for m in statics[first + 1:])
        longest = max(float(torch.tensor(off, dtype=torch.float64).norm()) for _, off in spheres)
        self.reach_centre, self.reach_radius = fixed[:3, 3].cpu().numpy(), reach + longest

    FORMAT = 2  # the layout of to_arrays(); a change invalidates the cache files

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The constants (float64) as named arrays, for the cache file."""
        arrays = {"n_spheres": np.array(self.n_spheres),
                  "reach_centre": np.asarray(self.reach_centre, dtype=np.float64),
                  "reach_radius": np.array(self.reach_radius, dtype=np.float64),
                  "joints": np.array([j for j, _, _, _ in self.steps], dtype=np.int64),
                  "kinds": np.array([k for _, (k, _), _, _ in self.steps]),
                  "signs": np.array([s for _, (_, s), _, _ in self.steps], dtype=np.float64),
                  "emits": np.array([e for _, _, _, e in self.steps], dtype=np.int64)}
        arrays.update({f"block{i}": b.cpu().numpy() for i, (_, _, b, _) in enumerate(self.steps)})
        if self.last is not None:
            arrays["last"] = self.last.cpu().numpy()
        return arrays

    @classmethod
    def from_arrays(cls, z: dict[str, np.ndarray]) -> ChainKinematics:
        """The chain to_arrays() wrote; ValueError unless the constants are consistent."""
        import torch

        device = torch.get_default_device()
        kin = cls.__new__(cls)
        joints, kinds, signs, emits = z["joints"], z["kinds"], z["signs"], z["emits"]
        kin.steps = []
        for i, (j, k, s, e) in enumerate(zip(joints, kinds, signs, emits, strict=True)):
            block = torch.from_numpy(z[f"block{i}"].astype(np.float64)).to(device)
            width = {"z": 4, "axis": 10, "fixed": 4}[str(k)] + int(e)
            if block.shape != (3, width):
                raise ValueError(f"block {i} has shape {tuple(block.shape)}, not (3, {width})")
            kin.steps.append((int(j), (str(k), float(s)), block, int(e)))
        kin.last = torch.from_numpy(z["last"].astype(np.float64)).to(device) if "last" in z else None
        if (kin.last is not None and kin.last.ndim != 2) or z["reach_centre"].shape != (3,):
            raise ValueError("malformed constants")
        kin.n_spheres = int(z["n_spheres"])
        kin.reach_centre, kin.reach_radius = z["reach_centre"].copy(), float(z["reach_radius"])
        if sum(e for *_, e in kin.steps) + (0 if kin.last is None else kin.last.shape[1]) != kin.n_spheres:
            raise ValueError("sphere count does not add up")
        kin._blocks = {}
        return kin

    @staticmethod
    def _subtree(frame) -> set:
        names, stack = set(), [frame]
        while stack:
            f = stack.pop()
            names.add(f.name)
            stack.extend(f.children)
        return names

    def _constants(self, dtype):
        """The run-time plan in `dtype`: the steps with every fixed frame folded into the next step
        (a fixed frame's rotation and offset are constants, so the next block absorbs them and one
        GEMM disappears), and the tip's spheres. The first step then starts from the identity and
        needs no GEMM at all."""
        if dtype not in self._blocks:
            import torch

            plan, carry = [], None  # carry: a fixed step's (rotation [3, 3], offset [3, 1], emits [3, k])
            for joint, (kind, sign), block, _ in self.steps:
                n_rot = {"z": 3, "axis": 9, "fixed": 3}[kind]
                rot_cols, trans, spheres = block[:, :n_rot], block[:, n_rot:n_rot + 1], block[:, n_rot + 1:]
                if carry is not None:  # x ↦ rs x + ps applied first: rotate every column, shift the points
                    rs, ps, early = carry
                    rot_cols, trans, spheres = rs @ rot_cols, ps + rs @ trans, ps + rs @ spheres
                    spheres = torch.cat([early, spheres], dim=1)
                    carry = None
                if kind == "fixed":
                    carry = (rot_cols, trans, spheres)
                    continue
                plan.append((joint, kind, sign, torch.cat([rot_cols, trans, spheres], dim=1).to(dtype),
                             spheres.shape[1]))
            last = self.last
            if carry is not None:  # a fixed tail: the tip's spheres in the last moving frame
                rs, ps, early = carry
                tip = ps + rs @ last if last is not None else last
                last = early if tip is None else torch.cat([early, tip], dim=1)
            self._blocks[dtype] = (plan, None if last is None or not last.shape[1] else last.to(dtype))
        return self._blocks[dtype]

    def spheres(self, q):
        """Sphere centres [M, S, 3] for configurations q [M, dof], in q's dtype."""
        return self.centres_by_axis(q).transpose(1, 2)

    def centres_by_axis(self, q):
        """Sphere centres [M, 3, S] (coordinate-major, contiguous) for q [M, dof], in q's dtype."""
        import torch

        plan, last = self._constants(q.dtype)
        M = q.shape[0]
        cos, sin = torch.cos(q)[:, :, None], torch.sin(q)[:, :, None]  # [M, dof, 1]
        out = torch.empty(M, 3, self.n_spheres, dtype=q.dtype)
        rot, pos = None, torch.zeros(M, 3, 1, dtype=q.dtype)  # rot None: the identity
        filled = 0
        for joint, kind, sign, block, emit in plan:
            if rot is None:  # the identity times the block: a broadcast view, no GEMM
                prod = block.expand(M, *block.shape)
            else:
                prod = (rot.reshape(M * 3, 3) @ block).reshape(M, 3, -1)  # [M, 3, C]; a 2D GEMM is 2x a batched one
            if emit:  # the previous frames' spheres: their position plus the rotation times their offsets
                out[:, :, filled:filled + emit] = pos + prod[:, :, -emit:]
                filled += emit
            if kind == "z":
                c, s = cos[:, joint], sin[:, joint] * sign  # [M, 1]
                a0, a1 = prod[:, :, 0], prod[:, :, 1]
                rot = torch.stack([a0 * c + a1 * s, a1 * c - a0 * s, prod[:, :, 2]], dim=2)
                pos = pos + prod[:, :, 3:4]
            else:  # Rodrigues
                c, s = cos[:, joint, :, None], sin[:, joint, :, None]
                rot = torch.addcmul(torch.addcmul(prod[:, :, 0:3], s, prod[:, :, 3:6]), 1 - c, prod[:, :, 6:9]).contiguous()
                pos = pos + prod[:, :, 9:10]
        if last is not None:
            tip = last.expand(M, *last.shape) if rot is None else (rot.reshape(M * 3, 3) @ last).reshape(M, 3, -1)
            out[:, :, filled:] = pos + tip
        return out


ROBOTS = {"pointmass": PointMass, "panda": Panda}


def make_robot(name: str) -> Robot:
    if name not in ROBOTS:
        raise UserError(f"unknown robot '{name}'; valid: {', '.join(ROBOTS)}")
    return ROBOTS[name]()
