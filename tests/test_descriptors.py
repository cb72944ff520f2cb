"""Scan Context, its yaw-invariant global vector, the encoder registry and TorchEncoder.

The scans are raycast on the fly (open3d RaycastingScene) in a synthetic street of boxes;
``street_scene`` and ``raycast`` are also used by test_verification.py.
"""

from __future__ import annotations


import numpy as np
import open3d as o3d
import pytest
import torch

from pgat_slam.place.descriptors import (
    DescriptorConfig,
    Encoder,
    ScanContextEncoder,
    TorchEncoder,
    available_encoders,
    make_encoder,
    register_encoder,
    scan_context,
    shift_distances,
    shift_distances_many,
    yaw_search,
    yaw_search_many,
    yaw_search_views,
)


def street_scene(seed: int, length: float = 120.0) -> o3d.t.geometry.RaycastingScene:
    """A street along x: a ground slab at z=0, buildings of random size on both sides, poles and cars."""
    rng = np.random.default_rng(seed)
    boxes = [((length + 100, 60, 0.2), (-(length + 100) / 2, -30, -0.2))]  # (size, min corner)
    for side in (-1, 1):
        x = -length / 2
        while x < length / 2:
            w, d, h = rng.uniform(6, 20), rng.uniform(6, 12), rng.uniform(4, 20)
            y0 = side * rng.uniform(7, 11)
            boxes.append(((w, d, h), (x, y0 if side > 0 else y0 - d, 0)))
            x += w + rng.uniform(1, 6)
    for _ in range(int(length / 6)):
        x, y = rng.uniform(-length / 2, length / 2), rng.choice([-1, 1]) * rng.uniform(3.5, 6)
        if rng.random() < 0.5:
            boxes.append(((0.3, 0.3, rng.uniform(3, 8)), (x, y, 0)))  # pole
        else:
            boxes.append(((rng.uniform(3.5, 5), 1.8, 1.5), (x, y - 0.9, 0)))  # car
    scene = o3d.t.geometry.RaycastingScene()
    for size, corner in boxes:
        box = o3d.geometry.TriangleMesh.create_box(*size).translate(corner)
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
    return scene


def sensor_pose(x: float, y: float, yaw: float, height: float = 2.0) -> np.ndarray:
    """(4, 4) T_world_sensor of a level sensor at (x, y, height) heading yaw."""
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, height]
    return T


def raycast(scene: o3d.t.geometry.RaycastingScene, x: float, y: float, yaw: float, beams: int = 32,
            columns: int = 1024, max_range: float = 80.0) -> np.ndarray:
    """A spinning-LiDAR scan (32 beams, -25..15 deg) from sensor_pose(x, y, yaw): (N, 3) float64, sensor frame."""
    el = np.radians(np.linspace(-25, 15, beams))[:, None]
    az = np.linspace(-np.pi, np.pi, columns, endpoint=False)[None, :]
    dirs = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1)
    dirs = dirs.reshape(-1, 3)  # (beams * columns, 3) sensor frame
    T = sensor_pose(x, y, yaw)
    rays = np.hstack([np.broadcast_to(T[:3, 3], dirs.shape), dirs @ T[:3, :3].T]).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    hit = np.isfinite(t) & (t < max_range)
    return dirs[hit] * t[hit, None].astype(np.float64)


@pytest.fixture(scope="module")
def street() -> o3d.t.geometry.RaycastingScene:
    return street_scene(0)


def test_scan_context_bins_hand_placed_points():
    # sensor_height 2: a point at z=-1 is 1 m high; ring = floor(r / 4), sector = floor((azimuth + pi) / 6 deg)
    pts = np.array([[10.0, 0.0, -1.0], [10.5, 0.0, 3.0], [0.0, -30.0, 0.5], [90.0, 0.0, 5.0], [5.0, 0.0, -3.0]])
    sc = scan_context(pts)
    assert sc.shape == (20, 60) and sc.dtype == np.float32
    assert sc[2, 30] == pytest.approx(5.0)  # max of 1 and 5 (two points in one bin)
    assert sc[7, 15] == pytest.approx(2.5)  # azimuth -90 deg
    assert np.count_nonzero(sc) == 2  # 90 m is out of range; z=-3 is below the ground offset -> 0
    relative = scan_context(pts, sensor_height=None)  # heights above the lowest in-range point (z=-3)
    assert relative[1, 30] == 0.0 and relative[2, 30] == pytest.approx(6.0)


def test_scan_context_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        scan_context(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        scan_context(np.array([[1.0, 2.0, np.nan]]))
    assert not scan_context(np.zeros((0, 3))).any()


def test_yaw_search_recovers_known_yaw(street):
    match = raycast(street, 0, 0, 0)
    sc_match = scan_context(match)
    for yaw in (np.radians(37), np.radians(-100), np.radians(170)):
        distance, found = yaw_search(scan_context(raycast(street, 0, 0, yaw)), sc_match)
        assert abs(np.angle(np.exp(1j * (found - yaw)))) <= np.radians(6.0)  # one sector
        assert distance < 0.2
    # The sign convention: Rz(yaw) maps query points into the match frame.
    pts = raycast(street, 0, 0, np.radians(50))
    _, found = yaw_search(scan_context(pts), sc_match)
    c, s = np.cos(found), np.sin(found)
    rotated = pts @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    assert yaw_search(scan_context(rotated), sc_match)[1] == pytest.approx(0.0, abs=np.radians(6.0))


def test_yaw_search_empty_context_is_distance_one():
    empty = np.zeros((20, 60), np.float32)
    assert yaw_search(empty, empty) == (1.0, 0.0)
    one = scan_context(np.array([[10.0, 0.0, 0.0]]))
    assert yaw_search(one, empty)[0] == 1.0
    assert np.isfinite(shift_distances(one, one)).all() and shift_distances(one, one).min() == 0.0
    with pytest.raises(ValueError, match="same"):
        shift_distances(one, one[:, :30])


def test_global_vector_is_yaw_invariant_and_discriminative(street):
    enc = make_encoder()
    ref = enc.encode(raycast(street, 0, 0, 0))
    assert ref.shape == (256,) and ref.dtype == np.float32
    assert np.linalg.norm(ref) == pytest.approx(1.0, abs=1e-5)
    # Points turned by a whole number of sectors = a circular column shift: the same vector.
    pts = raycast(street, 0, 0, 0)
    turn = 2 * np.pi / 60 * 7 + 1e-9  # off the bin edges
    c, s = np.cos(turn), np.sin(turn)
    assert enc.encode(pts @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T) @ ref > 0.9999
    same_place = [enc.encode(raycast(street, dx, dy, yaw)) @ ref
                  for dx, dy, yaw in [(0, 0, 1.0), (0, 0, 3.0), (1.0, 0.3, 2.0), (2.0, -0.5, -1.3)]]
    other_places = [enc.encode(raycast(street_scene(seed), 0, 0, 0.3)) @ ref for seed in (1, 2, 3)]
    other_places.append(enc.encode(raycast(street, 40, 0, 0.0)) @ ref)
    assert min(same_place) > 0.92
    assert max(other_places) < min(same_place) - 0.05, (same_place, other_places)


def test_global_vector_of_empty_cloud_is_zero():
    assert not make_encoder().encode(np.zeros((0, 3))).any()


def test_global_vector_layout_is_frequency_major():
    cfg = DescriptorConfig(num_rings=4, num_sectors=8, dim=10)
    pts = np.random.default_rng(0).uniform(-70, 70, (500, 3))
    sc = scan_context(pts, 4, 8).astype(np.float64)
    spectrum = np.abs(np.fft.rfft(sc, axis=1)) / 8
    spectrum[:, 1:4] *= np.sqrt(2)
    assert np.sum(spectrum**2) == pytest.approx(np.mean(sc**2, axis=1).sum())  # Parseval, per ring
    expected = spectrum.T.reshape(-1)[:10]  # 4 DC terms, 4 first harmonics, 2 second harmonics
    np.testing.assert_allclose(make_encoder(cfg).encode(pts), expected / np.linalg.norm(expected), rtol=1e-5)
    with pytest.raises(ValueError, match="Fourier magnitudes"):
        DescriptorConfig(num_rings=4, num_sectors=8, dim=21)


def test_encode_batch_matches_encode(street):
    enc = make_encoder()
    clouds = [raycast(street, 0, 0, 0), raycast(street, 5, 0, 1.0), np.zeros((0, 3))]
    batch = enc.encode_batch(clouds)
    assert batch.shape == (3, 256) and batch.dtype == np.float32
    np.testing.assert_allclose(batch[1], enc.encode(clouds[1]))


def test_registry_builds_and_checks_encoders():
    assert "scancontext" in available_encoders()
    assert isinstance(make_encoder(), ScanContextEncoder)
    with pytest.raises(ValueError, match="unknown encoder"):
        make_encoder(DescriptorConfig(encoder="nope"))
    with pytest.raises(ValueError, match="already registered"):
        register_encoder("scancontext", ScanContextEncoder)

    class Constant(Encoder):
        name = "constant-test"

        def __init__(self, cfg: DescriptorConfig) -> None:
            self.dim = 8

        def encode(self, points: np.ndarray) -> np.ndarray:
            return np.full(self.dim, 8**-0.5, dtype=np.float32)

    register_encoder("constant-test", Constant, overwrite=True)
    enc = make_encoder(DescriptorConfig(encoder="constant-test", dim=8))
    assert enc.encode_batch([np.zeros((1, 3))] * 2).shape == (2, 8)  # the default encode_batch
    with pytest.raises(ValueError, match="dim 8"):
        make_encoder(DescriptorConfig(encoder="constant-test", dim=16))


def test_config_forbids_unknown_fields():
    with pytest.raises(ValueError):
        DescriptorConfig(rings=20)


def test_torch_encoder_wraps_a_module(street):
    """Bring your own encoder: a BEV occupancy image through a tiny CNN."""

    def bev(points: np.ndarray) -> torch.Tensor:  # (N, 3) -> (1, 32, 32) occupancy, 2.5 m cells
        ij = np.floor((points[:, :2] + 40.0) / 2.5).astype(int)
        ij = ij[((ij >= 0) & (ij < 32)).all(axis=1)]
        img = torch.zeros(1, 32, 32)
        img[0, ij[:, 0], ij[:, 1]] = 1.0
        return img

    torch.manual_seed(0)
    module = torch.nn.Sequential(torch.nn.Conv2d(1, 4, 3, stride=2), torch.nn.ReLU(), torch.nn.Flatten(),
                                 torch.nn.LazyLinear(16))
    module(torch.zeros(1, 1, 32, 32))  # materialise the lazy layer
    enc = TorchEncoder(module, bev, dim=16, name="tiny-bev")
    clouds = [raycast(street, 0, 0, 0), raycast(street, 30, 0, 0)]
    out = enc.encode_batch(clouds)
    assert out.shape == (2, 16) and out.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(enc.encode(clouds[0]), out[0], rtol=1e-4, atol=1e-6)
    assert not module.training
    with pytest.raises(ValueError, match="expected dim 8"):
        TorchEncoder(module, bev, dim=8).encode(clouds[0])
    register_encoder("tiny-bev-test", lambda cfg: TorchEncoder(module, bev, dim=cfg.dim), overwrite=True)
    assert make_encoder(DescriptorConfig(encoder="tiny-bev-test", dim=16)).encode(clouds[1]).shape == (16,)


def _rolled_distances(sc_query: np.ndarray, sc_match: np.ndarray) -> np.ndarray:
    """The definition written out: for each shift, roll the query and average the cosines of the column pairs
    where both columns are non-empty. (S,)"""
    out = []
    for s in range(sc_query.shape[1]):
        q = np.roll(sc_query, s, axis=1).astype(np.float64)
        m = sc_match.astype(np.float64)
        nq, nm = np.linalg.norm(q, axis=0), np.linalg.norm(m, axis=0)
        both = (nq > 0) & (nm > 0)
        cos = (q[:, both] * m[:, both]).sum(0) / (nq[both] * nm[both])
        out.append(1.0 - cos.mean() if both.any() else 1.0)
    return np.clip(out, 0.0, 1.0)


def test_batched_shift_distances_equal_the_definition():
    """shift_distances_many (one FFT correlation for K matches) equals the rolled definition per match, empty
    columns and an all-empty match included; yaw_search_many equals yaw_search one by one."""
    rng = np.random.default_rng(3)
    query = rng.random((20, 60)).astype(np.float32)
    query[:, ::7] = 0.0  # empty sectors
    matches = rng.random((6, 20, 60)).astype(np.float32)
    matches[:, :, ::5] = 0.0
    matches[2] = np.roll(query, -13, axis=1)  # a rotated copy: distance 0 at the shift that undoes it
    matches[4] = 0.0  # empty: distance 1 everywhere
    many = shift_distances_many(query, matches)
    assert many.shape == (6, 60)
    for k in range(6):
        np.testing.assert_allclose(many[k], _rolled_distances(query, matches[k]), atol=1e-12, rtol=0)
        np.testing.assert_allclose(shift_distances(query, matches[k]), many[k], atol=1e-12, rtol=0)
    assert int(np.argmin(many[2])) == 60 - 13 and many[2].min() < 1e-12
    assert (many[4] == 1.0).all()
    assert yaw_search_many(query, matches) == pytest.approx([yaw_search(query, m) for m in matches], abs=1e-12)
    assert yaw_search_many(query, []) == []
    with pytest.raises(ValueError, match="same"):
        shift_distances_many(query, matches[:, :, :30])


def test_offset_views_find_a_place_seen_from_the_other_lane(street):
    """A scan taken 3.5 m to the side and turned 180 deg (the other lane, the other way): its own Scan Context is
    farther from the place's than the view from 3.5 m across (ScanContextEncoder.query_views), and the view's yaw
    is the true one. yaw_search_many over views is the smallest of yaw_search_many over each view."""
    enc = ScanContextEncoder(DescriptorConfig())
    place = enc.scan_context(raycast(street, 0, 0, 0))
    query = raycast(street, 0, 3.5, np.pi)  # 3.5 m to the place's left, facing back: the place is on its left too
    views = enc.query_views(query)
    assert views.shape == (1 + len(DescriptorConfig().query_offsets_m), 20, 60)
    own, _ = yaw_search(views[0], place)
    best, yaw = yaw_search_views(views, place)
    assert best < own - 0.05
    assert abs(np.angle(np.exp(1j * (yaw - np.pi)))) <= np.radians(6.0)
    others = [enc.scan_context(raycast(street, x, 0, 0)) for x in (30.0, -30.0)]
    assert yaw_search_many(views, [place, *others]) == pytest.approx(
        [min((yaw_search_many(v, [m])[0] for v in views), key=lambda r: r[0]) for m in [place, *others]], abs=1e-12)
    assert ScanContextEncoder(DescriptorConfig(query_offsets_m=[])).query_views(query).shape == (1, 20, 60)
