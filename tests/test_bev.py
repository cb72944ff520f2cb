"""BEV images: the README's format and orientation, the polar and CNN encoders, the KITTI loader."""

from pathlib import Path

import numpy as np
import pytest
import torch

from pgat_slam.place.bev_encoders import (LATERAL_VIEWS_M, BEVCNNEncoder, BEVConfig, PolarBEVNet, column_counts, lateral_view,
                                    rasterise)
from pgat_slam.place.descriptors import DescriptorConfig, available_encoders, encoder_config, encoder_views, make_encoder
from pgat_slam.learning.bev import BEVTrainConfig, kitti_keynodes, load_kitti_bev, save_bev_cnn, train_bev_cnn

KITTI = Path(__file__).resolve().parents[1] / "../shared/data/real/kitti_bev"


def pole(x: float, y: float, height: float, step: float = 0.1) -> np.ndarray:
    z = np.arange(0.0, height, step)
    return np.stack([np.full_like(z, x), np.full_like(z, y), z], 1)


def scene(rng: np.random.Generator, n: int = 40) -> np.ndarray:
    """Random poles and a wall at a random distance, sensor at the origin."""
    parts = [pole(*rng.uniform(-25, 25, 2), rng.uniform(1, 6)) for _ in range(n)]
    x, y = np.arange(-20.0, 20.0, 0.2), rng.uniform(5, 25)
    parts += [np.stack([x, np.full_like(x, y), np.full_like(x, z)], 1) for z in np.arange(0, 3, 0.3)]
    return np.concatenate(parts)


def rotate(points: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return points @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T


def test_rasterise_format_orientation_cap_and_ground_removal():
    cloud = np.concatenate([
        pole(10.0, 4.0, 12.0),  # 30 voxels tall: capped at 10 -> 255
        pole(-6.0, -2.0, 1.8),  # z 0..1.7: 5 voxels -> 5 / 10 * 255 = 127.5 -> 128
        np.array([[3.0, 3.0, 0.0]]),  # one voxel (flat ground): set to 0
        np.array([[100.0, 0.0, 0.0]]),  # outside the +-30 m image
    ])  # fmt: skip
    img = rasterise(cloud)
    assert img.shape == (151, 151) and img.dtype == np.uint8
    assert img[75 - 25, 75 - 10] == 255  # row grows with -x (forward is up), column with -y (left is left)
    assert img[75 + 15, 75 + 5] == 128
    assert img[75 - 8 + 1, 75 - 8 + 1] == 0 and img[75 - 8, 75 - 8] == 0
    assert np.count_nonzero(img) == 2
    assert not rasterise(np.zeros((0, 3))).any()
    assert rasterise(np.c_[cloud, np.ones(len(cloud))]).tolist() == img.tolist()  # x y z intensity works too
    with pytest.raises(ValueError, match="shape"):
        rasterise(np.zeros((4, 2)))


def test_column_counts_are_the_unscaled_image():
    """The counts behind a BEV image: capped, one-voxel columns zeroed, not scaled to the image maximum."""
    cloud = np.concatenate([pole(10.0, 4.0, 12.0), pole(-6.0, -2.0, 1.8), np.array([[3.0, 3.0, 0.0]])])
    counts = column_counts(cloud)
    assert counts.dtype == np.int64 and counts[75 - 25, 75 - 10] == 10 and counts[75 + 15, 75 + 5] == 5
    assert np.count_nonzero(counts) == 2
    low = column_counts(pole(-6.0, -2.0, 1.8))  # alone, this column is the image maximum: 255, but 5 voxels
    assert low.max() == 5 and rasterise(pole(-6.0, -2.0, 1.8)).max() == 255
    assert not column_counts(np.zeros((0, 3))).any()


@pytest.mark.parametrize("name", ["bev-polar", "bev-fourier"])
def test_encoders_are_registered_and_yaw_invariant(name):
    assert {"bev-polar", "bev-fourier", "bev-cnn"} <= set(available_encoders())
    enc = make_encoder(DescriptorConfig(encoder=name))
    rng = np.random.default_rng(0)
    a, b = scene(rng), scene(rng)
    da = enc.encode(a)
    assert da.shape == (256,) and da.dtype == np.float32 and np.isclose(np.linalg.norm(da), 1.0)
    other = float(da @ enc.encode(b))
    for yaw in (0.3, 1.7, -2.5):
        same = float(da @ enc.encode(rotate(a, yaw)))
        # bev-fourier's cosines lie close to 1 for any two scenes: its margin is measured relative to 1 - other
        margin = same > other + 0.3 if name == "bev-polar" else 1 - same < 0.5 * (1 - other)
        assert same > 0.8 and margin, (yaw, same, other)
    np.testing.assert_allclose(enc.encode_image(rasterise(a)), da)
    with pytest.raises(ValueError, match="151"):
        enc.encode_image(np.zeros((10, 10), np.uint8))


def test_bev_fourier_finds_a_place_seen_from_a_few_metres_aside_and_is_exact_under_quarter_turns():
    rng = np.random.default_rng(3)
    scenes = [scene(rng, n=60) for _ in range(10)]
    found = {}
    for name in ("bev-polar", "bev-fourier"):
        enc = make_encoder(DescriptorConfig(encoder=name))
        database = np.stack([enc.encode(a) for a in scenes])
        aside = np.stack([enc.encode(a + np.array([2.0, 4.0, 0.0])) for a in scenes])  # 4.5 m to the side
        found[name] = int(np.sum((aside @ database.T).argmax(1) == np.arange(len(scenes))))
    assert found["bev-fourier"] >= 9 and found["bev-polar"] <= 5, found
    fourier = make_encoder(DescriptorConfig(encoder="bev-fourier"))
    img = rasterise(scenes[0])
    np.testing.assert_allclose(fourier.encode_image(np.rot90(img)), fourier.encode_image(img), atol=1e-5)
    with pytest.raises(ValueError, match="dim"):
        make_encoder(DescriptorConfig(encoder="bev-fourier", dim=5000))


def test_lateral_view_moves_the_content_to_the_side_into_the_centre():
    bev = BEVConfig()
    img = np.zeros((bev.size, bev.size), np.uint8)
    img[bev.centre, bev.centre - 20] = 255  # 8 m to the sensor's left (columns grow with -y)
    left = lateral_view(img, 8.0, bev)
    assert left[bev.centre, bev.centre] == 255 and left.sum() == 255
    right = lateral_view(img, -8.0, bev)  # re-centred 8 m to the right: the point is now 16 m to the left
    assert right[bev.centre, bev.centre - 40] == 255 and right.sum() == 255
    assert lateral_view(img, 0.0, bev).tolist() == img.astype(np.float32).tolist()


def test_views_encoder_cosine_is_the_mean_of_its_views_and_one_view_meets_the_other_lane():
    """A place passed the other way 16 m across: the sensor-centred views differ, the view of each pass
    from the middle of the road (8 m to its left) sees the same window, rotated by 180 degrees."""
    views = make_encoder(encoder_config("bev-fourier-views"))
    assert views.dim == 256 * len(LATERAL_VIEWS_M) and encoder_views("bev-fourier-views") == len(LATERAL_VIEWS_M) == 3
    assert encoder_views("bev-fourier") == 1 and encoder_config("bev-fourier").dim == 256
    assert encoder_views("my-own-encoder") == 1  # descriptors of an unregistered encoder (keynode files): one view
    rng = np.random.default_rng(5)
    gains = []
    for _ in range(4):
        a = scene(rng, n=60)
        other_lane = rotate(a - np.array([0.0, 16.0, 0.0]), np.pi)  # the sensor 16 m to the left, facing back
        da, db = views.encode(a), views.encode(other_lane)
        assert np.isclose(np.linalg.norm(da), 1.0)
        per_view = (da.reshape(3, -1) * db.reshape(3, -1)).sum(1) * 3  # each view's cosine
        assert np.isclose(float(da @ db), per_view.mean(), atol=1e-5)
        gains.append(per_view.max() - per_view[LATERAL_VIEWS_M.index(0.0)])
        assert per_view.argmax() == LATERAL_VIEWS_M.index(8.0), per_view
    assert min(gains) > 0, gains
    with pytest.raises(ValueError, match="multiple of its 3 views"):
        make_encoder(DescriptorConfig(encoder="bev-fourier-views", dim=256))


def test_bev_cnn_forward_one_training_step_and_encoder(tmp_path):
    torch.manual_seed(0)
    net = PolarBEVNet(dim=256)
    rng = np.random.default_rng(0)
    images = np.stack([rasterise(rotate(scene(np.random.default_rng(i // 2)), rng.uniform(-3, 3))) for i in range(8)])
    out = net(torch.from_numpy(images))
    assert out.shape == (8, 256) and torch.allclose(out.norm(dim=1), torch.ones(8), atol=1e-5)
    positions = np.repeat(np.arange(4) * 50.0, 2)[:, None] * [1.0, 0.0, 0.0]  # pairs of images at one place
    before = [p.detach().clone() for p in net.parameters()]
    net, losses = train_bev_cnn(images, positions, BEVTrainConfig(steps=1, batch_size=2), net=net, log_every=0)
    assert len(losses) == 1 and np.isfinite(losses[0])
    assert any(not torch.equal(a, b) for a, b in zip(before, net.parameters()))
    enc = BEVCNNEncoder(DescriptorConfig(encoder="bev-cnn"), net=net)
    d = enc.encode(scene(rng))
    assert d.shape == (256,) and np.isclose(np.linalg.norm(d), 1.0, atol=1e-5)
    assert enc.encode_images(images).shape == (8, 256)
    save_bev_cnn(tmp_path / "bev.pt", net, {"steps": 1})  # the weights file the encoder loads by path
    loaded = BEVCNNEncoder(DescriptorConfig(encoder="bev-cnn", checkpoint=str(tmp_path / "bev.pt")))
    assert np.allclose(loaded.encode_images(images), enc.encode_images(images), atol=1e-6)


def kitti(seq: str) -> Path:
    path = KITTI / seq
    if not path.is_dir():
        pytest.skip(f"needs {path} (the shared real-data folder is absent)")
    return path


def test_kitti_loader_shapes_and_orientation_against_the_poses():
    images, poses = load_kitti_bev(kitti("06"))
    assert images.shape == (1101, 151, 151) and images.dtype == np.uint8 and poses.shape == (1101, 4, 4)
    assert set(np.unique(images[0])) <= {0, 26, 51, 76, 102, 128, 153, 178, 204, 230, 255}  # k/10 * 255

    def overlap(i: int, j: int, sx: int, sy: int) -> float:
        """Share of occupied pixels of image j that land on occupied pixels of image i under a convention."""
        r, c = np.nonzero(images[j])
        p = np.stack([sx * (75 - r) * 0.4, sy * (75 - c) * 0.4, np.zeros(len(r)), np.ones(len(r))])
        q = np.linalg.inv(poses[i]) @ poses[j] @ p
        ri, ci = np.rint(75 - q[0] / 0.4 / sx).astype(int), np.rint(75 - q[1] / 0.4 / sy).astype(int)
        ok = (ri >= 0) & (ri < 151) & (ci >= 0) & (ci < 151)
        return float((images[i][ri[ok], ci[ok]] > 0).mean())

    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    turn = int(np.argmax(np.abs(yaw[10:] - yaw[:-10]))) + 5  # a frame in the middle of a turn
    readme = overlap(100, 110, 1, 1)  # a straight: tells the x direction apart
    assert readme > overlap(100, 110, -1, 1) + 0.1 and readme > overlap(100, 110, -1, -1) + 0.1
    readme = overlap(turn - 5, turn + 5, 1, 1)  # a turn: tells the y direction apart too
    assert all(readme > overlap(turn - 5, turn + 5, sx, sy) + 0.1 for sx, sy in ((1, -1), (-1, 1), (-1, -1)))


def test_kitti_keynodes_every_five_metres():
    enc = make_encoder(DescriptorConfig(encoder="bev-polar"))
    seq = kitti_keynodes(kitti("06"), enc, spacing_m=5.0)
    steps = np.linalg.norm(np.diff(seq.positions, axis=0), axis=1)
    assert 200 < len(seq) < 300 and np.median(steps) == pytest.approx(5.0, abs=0.7)
    assert seq.descriptor_dim == 256 and seq.name == "kitti-06"
