"""Panda forward kinematics against hand-derived values (environments.md §8.5) and sphere rigidity.

Derivation. The URDF chain of §8.2 equals the Craig (modified) DH chain

    T_{i-1,i} = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(q_i) Tz(d_i),   i = 1..7,

    i   a_{i-1}   d_i     alpha_{i-1}
    1   0         0.333   0
    2   0         0       -pi/2
    3   0         0.316   +pi/2
    4   0.0825    0       +pi/2
    5   -0.0825   0.384   -pi/2
    6   0         0       +pi/2
    7   0.088     0       +pi/2

followed by panda_link8 = Tz(0.107), panda_hand = Rz(-pi/4), ee_link = Tz(0.1) Rz(-1.57).
At q = 0: link1 = link2 = (0, 0, 0.333) (d_1; joint 2 only rotates). Rx(-pi/2) then Rx(+pi/2) cancel,
so z_3 is the world z axis and link3 = (0, 0, 0.333 + 0.316) = (0, 0, 0.649); link4 adds a_3 = 0.0825
along x_3 = world x: (0.0825, 0, 0.649). Frame 4 has z_4 = -y_world; alpha_4 = -pi/2 brings z_5 back to
world z, so link5 = link4 - 0.0825 x + 0.384 z = (0, 0, 1.033) = link6 (a_5 = d_6 = 0). link7 adds
a_6 = 0.088 along x_6 = world x: (0.088, 0, 1.033); alpha_5 = alpha_6 = +pi/2 give R_7 = Rx(pi), so
z_7 = -z_world and link8 = hand = link7 - 0.107 z = (0.088, 0, 0.926) and ee_link = (0.088, 0, 0.826).
The second test vector is the one tabulated in §8.5; `_dh_fk` below reproduces both vectors
independently of pytorch-kinematics and is also compared with it on random configurations.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fsdbench.geometry.robots import PANDA_ALL_FRAMES, PANDA_FRAMES, PANDA_SPHERES, Panda

DH = [  # (a_{i-1}, d_i, alpha_{i-1})
    (0.0, 0.333, 0.0), (0.0, 0.0, -math.pi / 2), (0.0, 0.316, math.pi / 2), (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2), (0.0, 0.0, math.pi / 2), (0.088, 0.0, math.pi / 2),
]

Q0 = np.zeros(7)
Q1 = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])

EXPECTED_Q0 = {
    "panda_link0": (0, 0, 0), "panda_link1": (0, 0, 0.333), "panda_link2": (0, 0, 0.333),
    "panda_link3": (0, 0, 0.649), "panda_link4": (0.0825, 0, 0.649), "panda_link5": (0, 0, 1.033),
    "panda_link6": (0, 0, 1.033), "panda_link7": (0.088, 0, 1.033), "panda_link8": (0.088, 0, 0.926),
    "panda_hand": (0.088, 0, 0.926), "ee_link": (0.088, 0, 0.826),
}
EXPECTED_Q1 = {  # §8.5, 6 decimals
    "panda_link3": (-0.223446, 0, 0.556446), "panda_link4": (-0.165109, 0, 0.614782),
    "panda_link5": (0.218891, 0, 0.697282), "panda_link6": (0.218891, 0, 0.697282),
    "panda_link7": (0.306891, 0, 0.697282), "panda_link8": (0.306891, 0, 0.590282),
    "panda_hand": (0.306891, 0, 0.590282), "ee_link": (0.306891, 0, 0.490282),
}


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _t(x=0.0, y=0.0, z=0.0):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def _dh_fk(q) -> dict[str, np.ndarray]:
    """Modified-DH frames {name: 4x4} for one configuration (numpy, float64)."""
    frames = {"panda_link0": np.eye(4)}
    t = np.eye(4)
    for i, ((a, d, alpha), qi) in enumerate(zip(DH, q, strict=True)):
        t = t @ _rx(alpha) @ _t(x=a) @ _rz(qi) @ _t(z=d)
        frames[f"panda_link{i + 1}"] = t
    frames["panda_link8"] = t @ _t(z=0.107)
    frames["panda_hand"] = frames["panda_link8"] @ _rz(-math.pi / 4)
    frames["ee_link"] = frames["panda_hand"] @ _t(z=0.1) @ _rz(-1.57)
    return frames


@pytest.fixture(scope="module")
def panda64():
    return Panda(dtype=torch.float64)


def test_dh_reference_reproduces_tables():
    for q, expected, tol in ((Q0, EXPECTED_Q0, 1e-12), (Q1, EXPECTED_Q1, 1e-6)):
        frames = _dh_fk(q)
        for name, pos in expected.items():
            np.testing.assert_allclose(frames[name][:3, 3], pos, atol=tol, err_msg=name)


# pytorch-kinematics parses the URDF into float32 tensors even for a float64 chain (0.333 is stored as
# 0.33300000429...), so float64 FK is accurate to ~1e-7 m, not to machine precision.
FK64_TOL = 2e-7


@pytest.mark.parametrize("q, expected, tol", [(Q0, EXPECTED_Q0, FK64_TOL), (Q1, EXPECTED_Q1, 1e-6)])
def test_link_origins(panda64, q, expected, tol):
    links = panda64.links(torch.tensor(q))
    assert set(links) == set(PANDA_ALL_FRAMES)
    assert set(expected) <= set(links)
    for name, pos in expected.items():
        assert links[name].shape == (3,)
        np.testing.assert_allclose(links[name].numpy(), pos, atol=tol, err_msg=name)


def test_link_origins_float32_default():
    links = Panda().links(torch.tensor(Q1, dtype=torch.float32))
    for name, pos in EXPECTED_Q1.items():
        assert links[name].dtype == torch.float32
        np.testing.assert_allclose(links[name].numpy(), pos, atol=2e-6, err_msg=name)


def test_fk_matches_dh_on_random_configs(panda64):
    rng = np.random.default_rng(0)
    q = panda64.sample_uniform(64, rng)
    mats = panda64.frame_matrices(torch.tensor(q)).numpy()  # [64, 7, 4, 4]
    links = panda64.links(torch.tensor(q))
    assert mats.shape == (64, len(PANDA_FRAMES), 4, 4)
    for b in range(len(q)):
        ref = _dh_fk(q[b])
        for f, name in enumerate(PANDA_FRAMES):
            np.testing.assert_allclose(mats[b, f], ref[name], atol=FK64_TOL, err_msg=name)
        for name in PANDA_ALL_FRAMES:
            np.testing.assert_allclose(links[name][b].numpy(), ref[name][:3, 3], atol=FK64_TOL, err_msg=name)


def test_batch_shapes(panda64):
    q = torch.zeros(2, 3, 7, dtype=torch.float64) - 0.5
    assert panda64.spheres(q).shape == (2, 3, len(PANDA_SPHERES), 3)
    assert panda64.frame_matrices(q).shape == (2, 3, len(PANDA_FRAMES), 4, 4)
    assert panda64.links(q)["ee_link"].shape == (2, 3, 3)
    single = panda64.spheres(q[1, 2])
    np.testing.assert_allclose(single.numpy(), panda64.spheres(q)[1, 2].numpy(), atol=1e-12)


def test_spheres_rigid_with_parent_link(panda64):
    rng = np.random.default_rng(1)
    q = torch.tensor(panda64.sample_uniform(200, rng))
    centers = panda64.spheres(q).numpy()  # [200, 44, 3]
    mats = panda64.frame_matrices(q).numpy()  # [200, 7, 4, 4]
    links = [link for link, _, _ in PANDA_SPHERES]
    for f, frame in enumerate(PANDA_FRAMES):
        idx = [i for i, link in enumerate(links) if link == frame]
        assert idx, frame
        # offsets in the parent frame equal the table values
        c = centers[:, idx]  # [B, k, 3]
        rot, pos = mats[:, f, :3, :3], mats[:, f, :3, 3]
        local = np.einsum("bji,bkj->bki", rot, c - pos[:, None, :])  # R^T (c - p)
        table = np.array([PANDA_SPHERES[i][1] for i in idx])
        np.testing.assert_allclose(local, np.broadcast_to(table, local.shape), atol=1e-10, err_msg=frame)
        # distances between spheres of one link do not depend on q
        d = np.linalg.norm(c[:, :, None] - c[:, None, :], axis=-1)
        np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=1e-10, err_msg=frame)
    # spheres on different links do move relative to each other
    d_between = np.linalg.norm(centers[:, 0] - centers[:, -1], axis=-1)
    assert d_between.std() > 0.05


def test_sphere_gradients_match_finite_differences(panda64):
    rng = np.random.default_rng(2)
    for q0 in panda64.sample_uniform(3, rng):
        q = torch.tensor(q0, requires_grad=True)
        assert torch.autograd.gradcheck(panda64.spheres, (q,), eps=1e-6, atol=1e-6, rtol=1e-5)
    # a batched backward pass gives a finite, non-zero gradient for every joint but none beyond
    q = torch.tensor(panda64.sample_uniform(8, rng), requires_grad=True)
    panda64.spheres(q).square().sum().backward()
    assert torch.isfinite(q.grad).all()
    assert (q.grad.abs().sum(dim=0) > 0).all()


def test_float32_gradient(panda64):
    q = torch.tensor(Q1, dtype=torch.float32, requires_grad=True)
    p32 = Panda()
    p32.spheres(q)[:, 2].sum().backward()  # sum of sphere heights
    q64 = torch.tensor(Q1, requires_grad=True)
    panda64.spheres(q64)[:, 2].sum().backward()
    np.testing.assert_allclose(q.grad.numpy(), q64.grad.numpy(), atol=1e-4)


def test_one_instance_serves_float32_and_float64():
    """A robot shared through the environment is used in float32 (ValidityChecker) and float64
    (e.g. costs); alternating dtypes on one instance must keep working."""
    p = Panda()
    q = torch.tensor(Q1)
    for dtype in (torch.float64, torch.float32, torch.float64, torch.float32):
        c = p.spheres(q.to(dtype))
        assert c.dtype == dtype
        np.testing.assert_allclose(p.links(q.to(dtype))["ee_link"].numpy(), EXPECTED_Q1["ee_link"], atol=2e-6)


def test_fused_kinematics_matches_chain_forward_kinematics():
    """The checker's fused FK (ChainKinematics) against pytorch-kinematics' Chain.forward_kinematics
    in float64 on random configurations: float64 to 1e-9 m, float32 to 1e-6 m."""
    p64 = Panda(torch.float64)
    q = torch.as_tensor(p64.sample_uniform(2000, np.random.default_rng(3)))
    reference = p64.spheres(q)  # Chain.forward_kinematics and the sphere offsets
    fused = Panda().kinematics
    assert (fused.spheres(q) - reference).abs().max() < 1e-9
    assert (fused.spheres(q.float()).double() - reference).abs().max() < 1e-6
    lo, hi = (torch.as_tensor(b) for b in Panda().reach_box())
    assert ((reference >= lo) & (reference <= hi)).all()  # the reach box holds every centre


def test_kinematics_cache_reproduces_the_parse_and_a_corrupt_file_is_rebuilt(workdir):
    """The checker's FK constants kept under <workdir>/cache equal a fresh parse by pytorch-kinematics;
    a truncated cache file is detected and rebuilt, not used."""
    q = torch.as_tensor(Panda().sample_uniform(500, np.random.default_rng(4)))
    fresh = Panda().kinematics  # parses and writes the cache
    files = list((workdir / "cache").glob("panda-kinematics-*.npz"))
    assert len(files) == 1
    loader = Panda()
    cached = loader.kinematics
    assert "chain" not in vars(loader)  # loaded: nothing parsed
    assert torch.equal(cached.spheres(q), fresh.spheres(q))
    assert np.array_equal(cached.reach_centre, fresh.reach_centre) and cached.reach_radius == fresh.reach_radius
    files[0].write_bytes(files[0].read_bytes()[:200])
    p = Panda()
    rebuilt = p.kinematics
    assert "chain" in vars(p)  # the corrupt file was not used: the chain was parsed again
    assert torch.equal(rebuilt.spheres(q), fresh.spheres(q))
    assert files[0].stat().st_size > 200  # and rewritten


TOY_URDF = """<robot name="toy">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="d"/>
  <link name="e"/><link name="f"/><link name="g"/>
  <joint name="fix0" type="fixed"><parent link="base"/><child link="a"/>
    <origin xyz="0.1 -0.2 0.3" rpy="0.3 -0.2 0.5"/></joint>
  <joint name="j1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="1 0 0"/>
    <origin xyz="0 0.2 0.1" rpy="0 0.4 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="b"/><child link="c"/><axis xyz="0 1 1"/>
    <origin xyz="0.3 0 0" rpy="0.1 0 -0.7"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="fix1" type="fixed"><parent link="c"/><child link="d"/><origin xyz="0 0 0.25" rpy="1.0 0 0"/></joint>
  <joint name="fix2" type="fixed"><parent link="d"/><child link="e"/><origin xyz="0.05 0 0" rpy="0 0 0.6"/></joint>
  <joint name="j3" type="revolute"><parent link="e"/><child link="f"/><axis xyz="0 0 -1"/>
    <origin xyz="0 0.1 0.2" rpy="0 0 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="fix3" type="fixed"><parent link="f"/><child link="g"/><origin xyz="0.2 0 0.1" rpy="0 0.9 0"/></joint>
</robot>"""


def test_fused_kinematics_folds_fixed_frames_and_any_axis():
    """A chain with a fixed frame at the root, two fixed frames between joints, a fixed tip, joint
    axes x, (0, 1, 1) and −z, and spheres on fixed frames: the fused FK, which folds every fixed
    frame into the next step, against Chain.forward_kinematics to 1e-7 m (float64; pytorch-kinematics
    keeps the normalised axis in float32, |a| = 1 − 1.7e-8, which the fused FK renormalises)."""
    import pytorch_kinematics as pk

    from fsdbench.geometry.robots import ChainKinematics

    chain = pk.build_chain_from_urdf(TOY_URDF).to(dtype=torch.float64)
    frames = ["a", "b", "d", "e", "g"]
    offsets = {"a": [(0.0, 0.0, 0.0), (0.1, 0.0, 0.0)], "b": [(0.0, 0.2, 0.0)], "d": [(0.0, 0.0, 0.1)],
               "e": [(0.3, 0.1, 0.0)], "g": [(0.0, 0.0, 0.0), (0.05, 0.05, 0.05)]}
    spheres = [(i, off) for i, name in enumerate(frames) for off in offsets[name]]
    fused = ChainKinematics(chain, frames, spheres)
    q = torch.as_tensor(np.random.default_rng(5).uniform(-3, 3, (300, 3)))
    poses = chain.forward_kinematics(q)
    reference = torch.cat([poses[name].transform_points(torch.tensor(offsets[name], dtype=torch.float64))
                           for name in frames], dim=1)  # [M, S, 3]
    assert (fused.spheres(q) - reference).abs().max() < 1e-7
    assert fused._constants(torch.float64)[0][0][1] == "axis" and len(fused._constants(torch.float64)[0]) == 3
