"""Obstacle primitives (spheres/discs and axis-aligned sharp boxes) and their exact signed distance.

Box sizes are FULL edge lengths, as in the reference tables. Every obstacle of the four environments
has identity orientation, so boxes are axis-aligned; the SDF is the exact (sharp-corner) box distance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, ...]
    radius: float
    name: str = ""


@dataclass(frozen=True)
class Box:
    center: tuple[float, ...]
    size: tuple[float, ...]  # full edge lengths
    name: str = ""

    @property
    def half(self) -> tuple[float, ...]:
        return tuple(s / 2 for s in self.size)


@dataclass(frozen=True)
class ObstacleSet:
    """A set of spheres and boxes in a `dim`-dimensional workspace."""

    dim: int
    spheres: tuple[Sphere, ...] = ()
    boxes: tuple[Box, ...] = ()
    _cache: dict = field(default_factory=dict, compare=False, repr=False, hash=False)

    def __post_init__(self):
        for p in (*self.spheres, *self.boxes):
            if len(p.center) != self.dim:
                raise ValueError(f"obstacle {p} has a centre of dimension {len(p.center)}, expected {self.dim}")

    def __len__(self) -> int:
        return len(self.spheres) + len(self.boxes)

    def union(self, other: ObstacleSet) -> ObstacleSet:
        if other.dim != self.dim:
            raise ValueError("cannot merge obstacle sets of different dimension")
        return ObstacleSet(self.dim, self.spheres + other.spheres, self.boxes + other.boxes)

    def arrays(self) -> dict[str, np.ndarray]:
        """Obstacles as float64 arrays: sphere centres/radii, box centres/half-sizes."""
        return {
            "sphere_c": np.array([s.center for s in self.spheres], dtype=np.float64).reshape(-1, self.dim),
            "sphere_r": np.array([s.radius for s in self.spheres], dtype=np.float64),
            "box_c": np.array([b.center for b in self.boxes], dtype=np.float64).reshape(-1, self.dim),
            "box_h": np.array([b.half for b in self.boxes], dtype=np.float64).reshape(-1, self.dim),
        }

    def tensors(self, dtype=None, device=None):
        """The same arrays as torch tensors, cached per (dtype, device; default: the current device)."""
        import torch

        dtype = dtype or torch.float32
        device = torch.get_default_device() if device is None else torch.device(device)
        key = (dtype, str(device))
        if key not in self._cache:
            self._cache[key] = {k: torch.as_tensor(v, dtype=dtype, device=device) for k, v in self.arrays().items()}
        return self._cache[key]

    def sdf(self, points):
        """Exact signed distance from points [..., dim] to the union of obstacles (min over obstacles).

        Returns +inf where the set is empty. Differentiable almost everywhere.
        """
        return signed_distance(points, self.tensors(points.dtype, points.device))


def signed_distance(points, obst: dict):
    """Signed distance [...] from `points` [..., dim] to obstacles given as tensors (see ObstacleSet.tensors).

    Under autograd the nearest sphere and the nearest box of every point are found without a graph
    and only their distances are differentiated: the same value, the same gradient (that of the
    minimum), at a fraction of the memory and time of differentiating through every obstacle."""
    import torch

    if not (torch.is_grad_enabled() and points.requires_grad):
        return _all_obstacles_distance(points, obst)
    best = torch.full(points.shape[:-1], float("inf"), dtype=points.dtype, device=points.device)
    with torch.no_grad():
        p = points.detach()
        near_s = None
        if obst["sphere_r"].numel():  # explicit square roots: ~20x vector_norm's speed (see `clearance`)
            diff = p[..., None, :] - obst["sphere_c"]
            near_s = ((diff * diff).sum(dim=-1).sqrt() - obst["sphere_r"]).argmin(dim=-1)
        near_b = box_sdf(p[..., None, :], obst["box_c"], obst["box_h"]).argmin(dim=-1) if obst["box_h"].numel() else None
    if near_s is not None:
        d = torch.linalg.vector_norm(points - obst["sphere_c"][near_s], dim=-1) - obst["sphere_r"][near_s]
        best = torch.minimum(best, d)
    if near_b is not None:
        best = torch.minimum(best, box_sdf(points, obst["box_c"][near_b], obst["box_h"][near_b]))
    return best


def _sphere_distances(points, obst: dict):
    import torch

    return torch.linalg.vector_norm(points[..., None, :] - obst["sphere_c"], dim=-1) - obst["sphere_r"]


def _all_obstacles_distance(points, obst: dict):
    import torch

    best = torch.full(points.shape[:-1], float("inf"), dtype=points.dtype, device=points.device)
    if obst["sphere_r"].numel():
        best = torch.minimum(best, _sphere_distances(points, obst).amin(dim=-1))
    if obst["box_h"].numel():
        best = torch.minimum(best, box_sdf(points[..., None, :], obst["box_c"], obst["box_h"]).amin(dim=-1))
    return best


def clearance(points, obst: dict):
    """The signed distance of `_all_obstacles_distance` for the validity checker (no autograd): the
    same formulas with explicit square roots, ~20x faster than vector_norm on CPU over a size-3 axis
    (not differentiable at zero distance, hence not used where gradients or tangents flow)."""
    import torch

    best = torch.full(points.shape[:-1], float("inf"), dtype=points.dtype, device=points.device)
    if obst["sphere_r"].numel():
        d = points[..., None, :] - obst["sphere_c"]
        best = torch.minimum(best, ((d * d).sum(dim=-1).sqrt() - obst["sphere_r"]).amin(dim=-1))
    if obst["box_h"].numel():
        q = (points[..., None, :] - obst["box_c"]).abs_() - obst["box_h"]
        inside = q.amax(dim=-1).clamp_(max=0.0)
        q.clamp_(min=0.0)
        best = torch.minimum(best, ((q * q).sum(dim=-1).sqrt() + inside).amin(dim=-1))
    return best


def box_sdf(points, center, half):
    """Exact signed distance to axis-aligned sharp boxes: outside = Euclidean distance, inside = -depth."""
    import torch

    q = (points - center).abs() - half
    outside = torch.linalg.vector_norm(q.clamp(min=0.0), dim=-1)
    inside = q.amax(dim=-1).clamp(max=0.0)
    return outside + inside


class DistanceGrid:
    """Exact sphere-vs-obstacle collision test accelerated by a tabulated SDF.

    The SDF is 1-Lipschitz, so for a point p in a cell with centre c, |sdf(p) - sdf(c)| <= the cell's
    half-diagonal h. A sphere of radius r is certainly clear when sdf(c) - h >= r and certainly
    colliding when sdf(c) + h < r; only the thin band in between (and points outside the grid) is
    evaluated analytically. The verdict is therefore identical to the analytic test.
    """

    FORMAT = 1  # the layout of the cache file; a change invalidates the cache files

    def __init__(self, obstacles: ObstacleSet, lower, upper, cell: float, dtype=None, cache_dir=None):
        import torch

        self.obst64 = obstacles.tensors(torch.float64)
        self.dtype = dtype or torch.float32
        self.obst = obstacles.tensors(self.dtype)
        lo = torch.as_tensor(lower, dtype=torch.float64)
        hi = torch.as_tensor(upper, dtype=torch.float64)
        self.shape = torch.ceil((hi - lo) / cell).long()
        self.lo, self.cell = lo.to(self.dtype), float(cell)
        self.half_diag = 0.5 * cell * float(len(self.shape)) ** 0.5 + 1e-5  # + float32 slack
        self.values = self._cached_values(obstacles, lo, cache_dir) if cache_dir else self._tabulate(lo)
        strides = torch.ones(len(self.shape), dtype=torch.long)
        for d in range(len(self.shape) - 2, -1, -1):
            strides[d] = strides[d + 1] * self.shape[d + 1]
        self.strides = strides
        # the same constants shaped for coordinate-major centres [m, D, S] (float cell arithmetic is
        # exact here: cell coordinates and flat indices stay far below 2^24)
        self.lo_list = self.lo.tolist()
        self.lo_axis = self.lo
        self.hi_axis = (lo + self.shape * cell).to(self.dtype)
        self.inv_cell = 1.0 / self.cell
        self.shape_list = [float(n) for n in self.shape]
        self.stride_list = [float(n) for n in strides]

    def _tabulate(self, lo):
        """The SDF at every cell centre, in float64, stored in the grid's dtype."""
        import torch

        axes = [lo[d] + (torch.arange(int(self.shape[d]), dtype=torch.float64) + 0.5) * self.cell
                for d in range(len(self.shape))]
        pts = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(self.shape))
        vals = torch.cat([signed_distance(pts[i:i + 65536], self.obst64) for i in range(0, len(pts), 65536)])
        return vals.clamp(max=1e3).to(self.dtype)

    def _cached_values(self, obstacles: ObstacleSet, lo, cache_dir):
        """`_tabulate`, kept in cache_dir/sdf-grid-<key>.npz keyed by the obstacles, the grid and
        the dtype: tabulating a Panda workspace is most of a short check's cost (docs/decisions.md:
        checker-speed). A file that fails its checksum or its key is tabulated again, not used."""
        import hashlib
        from pathlib import Path

        import torch

        from fsdbench.data.storage import cached_arrays

        arrays = obstacles.arrays()
        tag = repr((self.FORMAT, str(self.dtype), lo.tolist(), self.shape.tolist(), self.cell)).encode()
        key = hashlib.sha256(tag + b"".join(arrays[k].tobytes() for k in sorted(arrays))).hexdigest()[:16]
        got = cached_arrays(Path(cache_dir) / f"sdf-grid-{key}.npz", key,
                            lambda: {"values": self._tabulate(lo).cpu().numpy()})
        return torch.from_numpy(got["values"]).to(self.lo.device)

    def covers(self, lowest, highest):
        """Bool [m]: every point of a set lies in the grid, from its per-axis extremes [m, D]."""
        return ((lowest >= self.lo_axis) & (highest < self.hi_axis)).all(dim=1)

    def bounds(self, c, covered):
        """(upper, lower) bounds [m, S] of the signed distance at centres c [m, D, S] (coordinate-major):
        the tabulated value ± the cell's half-diagonal; for the sets not `covered` [m] by the grid,
        upper = +inf and lower = −inf."""
        import torch

        flat = None
        for d in range(c.shape[1]):  # per axis: explicit ops beat reductions over the short axis
            cell = torch.floor((c[:, d] - self.lo_list[d]) * self.inv_cell)
            flat = cell * self.stride_list[d] if flat is None else flat.add_(cell * self.stride_list[d])
        g = self.values[flat.long().clamp_(0, len(self.values) - 1)]
        upper, lower = g + self.half_diag, g - self.half_diag
        if not bool(covered.all()):
            upper[~covered], lower[~covered] = float("inf"), float("-inf")
        return upper, lower

    def collides(self, points, radii):
        """Bool [..., S]: sphere (points [..., S, D], radii [S]) intersects an obstacle (sdf < r)."""
        import torch

        idx = torch.floor((points - self.lo) / self.cell).long()
        inside = ((idx >= 0) & (idx < self.shape)).all(dim=-1)
        flat = (idx.clamp(min=0) * self.strides).sum(dim=-1).clamp(max=len(self.values) - 1)
        g = self.values[flat]
        r = radii.to(points.dtype)
        hit = (g + self.half_diag < r) & inside
        unsure = ~inside | ((g - self.half_diag < r) & ~hit)
        if unsure.any():
            sel = unsure.nonzero(as_tuple=True)
            p = points[sel]
            rr = r.expand(unsure.shape)[sel]
            hit[sel] = signed_distance(p, self.obst) < rr
        return hit
