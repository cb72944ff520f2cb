"""Multi-session: a saved map round-trips, a mismatched map is refused, a new session relocalises in a
map of the same world (true inter-session closures only) and does not in a map of another world."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from pgat_slam import Config, LoopCloser, open_sequence
from pgat_slam.multisession.map_file import MapMismatchError, load_map, save_closer_map
from pgat_slam.metrics import pose_difference
from pipelines.cli import app
from pipelines.multisession import MultiSessionBackEnd
from pipelines.slam import BackEnd

STEP = 7  # every 7th scan is a keynode


def _config() -> Config:
    cfg = Config()
    cfg.detector.name = "descriptor"
    cfg.detector.exclude_recent_m = 40.0
    return cfg


@pytest.fixture(scope="module")
def tiny_session1(tmp_path_factory):
    """Session 1 of the tiny world: the same route, parked cars moved, other sensor noise."""
    from pgat_slam.simulation import SimulationConfig, simulate

    return simulate(tmp_path_factory.mktemp("sim") / "tiny1", SimulationConfig.tiny(session=1), progress=False)


@pytest.fixture(scope="module")
def other_world(tmp_path_factory):
    from pgat_slam.simulation import SimulationConfig, simulate

    return simulate(tmp_path_factory.mktemp("sim") / "tiny_seed3", SimulationConfig.tiny(seed=3), progress=False)


def _map(sequence, path, cfg=None):
    """A map of keynodes at the reference poses (the map frame is the reference's world frame)."""
    seq = open_sequence(sequence)
    closer = LoopCloser(cfg or _config())
    scans = list(range(0, len(seq), STEP))
    for k, i in enumerate(scans):
        closer.add_keynode(k, seq.gt_poses[i], seq[i][0], float(i))
    save_closer_map(path, closer, reference=np.asarray(seq.gt_poses)[scans], T_world_map=np.eye(4))
    return closer


def _session(sequence, prior, cfg=None):
    """Feed a sequence's keynodes, in its own frame (its first keynode at the identity), to a multi-session
    back end; returns the back end and the keynodes' reference poses (world frame)."""
    seq = open_sequence(sequence)
    b = MultiSessionBackEnd.around(BackEnd.create("descriptor", cfg or _config()), prior)
    gt = np.asarray(seq.gt_poses)[::STEP]
    own = np.linalg.inv(gt[0]) @ gt  # what its odometry would report, drift-free
    for k, i in enumerate(range(0, len(seq), STEP)):
        b.add_keynode(k, own[k], seq[i][0], float(i))
    b.finish()
    return b, gt


def test_map_round_trip(tiny_sequence, tmp_path):
    closer = _map(tiny_sequence, tmp_path / "map.npz")
    prior = load_map(tmp_path / "map.npz", _config())
    assert prior.db.ids == closer.db.ids and prior.encoder == closer.encoder.name
    np.testing.assert_array_equal(np.asarray(prior.db.poses), np.asarray(closer.db.poses))
    np.testing.assert_array_equal(np.asarray(prior.db.descriptors), np.asarray(closer.db.descriptors))
    assert all(np.array_equal(a, b) for a, b in zip(prior.db.clouds, closer.db.clouds))
    assert prior.reference is not None and prior.reference.shape == (len(closer.db), 4, 4)
    assert prior.config == closer.config and np.array_equal(prior.T_world_map, np.eye(4))
    again = LoopCloser.load(tmp_path / "map.npz")  # a map is also a loop-closer file
    assert again.db.ids == closer.db.ids


def test_mismatched_map_is_refused_with_one_line(tiny_sequence, tmp_path):
    _map(tiny_sequence, tmp_path / "map.npz")
    other = _config()
    other.descriptor.num_rings = other.descriptor.num_rings + 4
    with pytest.raises(MapMismatchError, match="descriptor.num_rings") as refused:
        load_map(tmp_path / "map.npz", other)
    assert "\n" not in str(refused.value)
    (tmp_path / "bad.yaml").write_text(f"descriptor:\n  num_rings: {other.descriptor.num_rings}\n")
    result = CliRunner().invoke(app, ["run", str(tiny_sequence), "--out", str(tmp_path / "out"), "--map",
                                      str(tmp_path / "map.npz"), "--config", str(tmp_path / "bad.yaml")])
    assert result.exit_code == 2
    text = " ".join(result.output.split())  # rich wraps long lines at the runner's width
    assert text.startswith("error:") and text.count("error:") == 1 and "descriptor.num_rings" in text, text
    assert not (tmp_path / "out").exists()
    (tmp_path / "junk.npz").write_bytes(b"not a map")
    with pytest.raises(MapMismatchError, match="not a pgat-slam map"):
        load_map(tmp_path / "junk.npz", _config())


def test_session_relocalises_with_true_inter_session_closures(tiny_sequence, tiny_session1, tmp_path):
    _map(tiny_sequence, tmp_path / "map.npz")
    prior = load_map(tmp_path / "map.npz", _config())
    b, gt = _session(tiny_session1, prior)
    assert b.graph.localised and b.localiser.localised_at is not None
    assert len(b.graph.inter_closures) >= 2
    for c in b.graph.inter_closures:  # every kept inter-session closure agrees with both references
        T_gt = np.linalg.inv(prior.reference[c.match_id]) @ gt[c.query_id]
        err_m, err_deg = pose_difference(T_gt, c.T_match_query)
        assert err_m < 1.0 and err_deg < 3.0
    # the session now lives in the map frame: its keynodes where the reference puts them
    est = np.asarray([b.graph.pose(k) for k in b.graph.keynode_ids])
    assert np.sqrt(np.mean(np.sum((est[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))) < 1.0
    # before localisation the session stayed in its own frame: unconfirmed closures were not in the graph
    decided = {d.reason for d in b.localiser.decisions}
    assert not any(r.startswith("verified, awaiting") for r in decided)


def test_session_in_another_world_never_relocalises_and_outputs_are_complete(tiny_sequence, other_world, tmp_path):
    _map(other_world, tmp_path / "map.npz")
    prior = load_map(tmp_path / "map.npz", _config())
    b, _ = _session(tiny_sequence, prior)
    assert not b.graph.localised and not b.graph.inter_closures
    assert all(not d.accepted for d in b.localiser.decisions)

    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["run", str(tiny_sequence), "--out", str(out), "--map", str(tmp_path / "map.npz"),
                                      "--detector", "descriptor", "--max-scans", "80", "--no-progress",
                                      "--save-map", str(out / "merged.npz")])
    assert result.exit_code == 0, result.output
    assert "not yet localised" in result.output
    metrics = json.loads((out / "metrics.json").read_text())
    row = metrics["multisession"]["backends"]["descriptor"]
    assert row["status"] == "not yet localised" and row["relocalised_after_m"] is None
    assert row["inter_kept"] == 0 and row["ate_map_frame_m"] is None
    for name in ("tiny_descriptor_poses_kitti.txt", "tiny_descriptor_poses_tum.txt", "inter_session_candidates.json",
                 "loop_candidates.json", "config.yaml"):
        assert (out / name).is_file(), name
    assert len((out / "tiny_descriptor_poses_kitti.txt").read_text().splitlines()) == 80
    assert metrics["saved_map"]["merged"] is False
    assert load_map(out / "merged.npz", _config()).db.ids == prior.db.ids


def _line_db(n: int, offset=np.eye(4)) -> "KeynodeDatabase":
    from pgat_slam.place.detectors import KeynodeDatabase

    db = KeynodeDatabase()
    for k in range(n):
        T = np.eye(4)
        T[0, 3] = 10.0 * k
        db.add(k, offset @ T, float(k), np.ones(4, np.float32) / 2, np.zeros((2, 2)), np.zeros((1, 3)))
    return db


@pytest.mark.parametrize("prior_mode", ["fixed", "loose", "graph"])
def test_joint_graph_moves_the_session_into_the_map_frame(prior_mode):
    """Exact inter-session closures: the session lands on the map; fixed map poses do not move, loose ones
    stay close; before localisation the session keeps its own frame."""
    from pgat_slam.multisession.localiser import JointGraph
    from pgat_slam.multisession.map_file import PriorMap
    from pgat_slam.types import LoopClosure, Verification

    cfg = _config()
    cfg.multisession.prior = prior_mode
    db = _line_db(5)
    prior = PriorMap(db, cfg, "x", "", np.zeros((0, 2), np.int64), np.zeros((0, 4, 4)), np.zeros(5, np.int64), None, None)
    g = JointGraph(cfg.graph, cfg.multisession, prior)
    T_map_session = np.eye(4)
    T_map_session[:3, 3] = [20.0, 3.0, 0.0]
    session = _line_db(3)  # the session's own frame: starts at the identity
    for k in range(3):
        g.add_keynode(k, session.poses[k])
    assert np.allclose(g.pose(2), session.poses[2])
    closures = []
    for k in range(3):  # session keynode k is map keynode k + 2 (20 m ahead), 3 m to the side
        T = np.linalg.inv(db.poses[k + 2]) @ T_map_session @ session.poses[k]
        closures.append(LoopClosure(k, k + 2, T, np.eye(6), 1.0, "test", Verification(True, "accepted", T)))
    g.add_inter_closures(closures, T_map_session)
    assert g.localised
    for k in range(3):
        assert np.allclose(g.pose(k), T_map_session @ session.poses[k], atol=1e-3)
    for i, p in g.map_poses().items():
        assert np.allclose(p, db.poses[i], atol=1e-6 if prior_mode == "fixed" else 1e-2)
    g.finalize()
    assert len(g.inter_closures) == 3


def test_graph_prior_lets_a_better_session_straighten_the_map():
    """prior 'graph': a map whose odometry drifted (yaw 0.02 rad per 10 m step, its far end about 10 m off
    the line) and a session that drove the true straight line, with closures to every map keynode: the
    joint solution pulls the map's far end towards the line; with 'fixed' the map stays where it was."""
    from pgat_slam.place.detectors import KeynodeDatabase
    from pgat_slam.multisession.localiser import JointGraph
    from pgat_slam.multisession.map_file import PriorMap
    from pgat_slam.types import LoopClosure, Verification

    n = 10
    step = np.eye(4)
    step[0, 3] = 10.0
    turn = np.eye(4)
    turn[:2, :2] = [[np.cos(0.02), -np.sin(0.02)], [np.sin(0.02), np.cos(0.02)]]
    truth, bent = _line_db(n), KeynodeDatabase()
    P = np.eye(4)
    for k in range(n):
        bent.add(k, P.copy(), float(k), np.ones(4, np.float32) / 2, np.zeros((2, 2)), np.zeros((1, 3)))
        P = P @ turn @ step
    far = {}
    for mode in ("fixed", "graph"):
        cfg = _config()
        cfg.multisession.prior = mode
        prior = PriorMap(bent, cfg, "x", "", np.zeros((0, 2), np.int64), np.zeros((0, 4, 4)), np.zeros(n, np.int64),
                         None, None)
        g = JointGraph(cfg.graph, cfg.multisession, prior)
        for k in range(n):
            g.add_keynode(k, truth.poses[k])
        closures = [LoopClosure(k, k, np.eye(4), np.eye(6), 1.0, "test", Verification(True, "accepted", np.eye(4)))
                    for k in range(n)]
        g.add_inter_closures(closures, np.eye(4))
        far[mode] = abs(g.map_poses()[n - 1][1, 3])
    assert far["fixed"] == pytest.approx(abs(bent.poses[n - 1][1, 3]), abs=1e-3)
    assert far["fixed"] > 5.0 and far["graph"] < 0.75 * far["fixed"]


def test_rigid_fit_recovers_a_rotation_and_translation():
    from pipelines.multisession import rigid_fit

    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 3))
    c, s = np.cos(0.4), np.sin(0.4)
    R0 = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    R, t = rigid_fit(x, x @ R0.T + [1.0, 2.0, 3.0])
    assert np.allclose(R, R0) and np.allclose(t, [1.0, 2.0, 3.0])


def test_maps_of_another_encoder_checkpoint_or_version_are_refused(tmp_path):
    from pgat_slam.place.descriptors import make_encoder
    from pgat_slam.multisession.map_file import save_map

    cfg = _config()
    encoder = make_encoder(cfg.descriptor).name
    save_map(tmp_path / "enc.npz", _line_db(3), cfg, "some-other-encoder")
    with pytest.raises(MapMismatchError, match="encoder 'some-other-encoder'"):
        load_map(tmp_path / "enc.npz", cfg)
    save_map(tmp_path / "ckpt.npz", _line_db(3), cfg, encoder, checkpoint_sha256="0" * 64)
    assert load_map(tmp_path / "ckpt.npz", cfg).db.ids == [0, 1, 2]  # the descriptor detector needs no checkpoint
    with pytest.raises(MapMismatchError, match="checkpoint"):
        load_map(tmp_path / "ckpt.npz", cfg, detectors=["none", "descriptor", "pgat"])
    with np.load(tmp_path / "enc.npz") as f:
        arrays = {k: f[k] for k in f.files}
    arrays["multisession_version"] = np.array("pgat-slam-multisession/0")
    np.savez(tmp_path / "old.npz", **arrays)
    with pytest.raises(MapMismatchError, match="map version"):
        load_map(tmp_path / "old.npz", cfg)


# -- inter-session consistency (PCM), the P-GAT map detector, replay, single-session twins ----------------------
def _pcm_case(min_support: int = 3):
    """A prior map on a line (10 m apart) and a session on the same line, 3 m to the side, in its own frame
    (starting at the identity), the map a chain of the session's consistency check; returns (checker, exact closure
    of session keynode k to map keynode k + 2, with ``error_m`` added across the line)."""
    from pgat_slam.verification.consistency import Closure, ConsistencyChecker
    from pgat_slam.multisession.localiser import MAP_CHAIN

    cfg = _config()
    cfg.consistency.min_support = min_support
    db = _line_db(12)
    T_map_session = np.eye(4)
    T_map_session[:3, 3] = [20.0, 3.0, 0.0]
    session = _line_db(10)
    pcm = ConsistencyChecker(cfg.consistency)
    pcm.add_chain(MAP_CHAIN, np.asarray(db.poses))
    for k in range(10):
        pcm.add_keynode(np.eye(4) if k == 0 else np.linalg.inv(session.poses[k - 1]) @ session.poses[k])

    def closure(k: int, error_m: float = 0.0, key=None) -> Closure:
        T = np.linalg.inv(db.poses[k + 2]) @ T_map_session @ session.poses[k]
        T[1, 3] += error_m
        return Closure(k if key is None else key, k, k + 2, T, chain=MAP_CHAIN)

    return pcm, closure


def test_inter_session_closures_commit_only_as_a_consistent_set():
    pcm, closure = _pcm_case()
    assert pcm.add(closure(0))[0] == "pending"
    assert pcm.add(closure(1, error_m=6.0))[0] == "pending"  # a false one: alone in its disagreement
    assert pcm.add(closure(2))[0] == "pending"  # two true closures: not yet min_support (3)
    status, committed = pcm.add(closure(3))
    assert status == "committed" and sorted(c.key for c in committed) == [0, 2, 3]
    assert pcm.add(closure(5))[0] == "committed"  # the frame committed: one consistent closure is enough


def test_inter_session_closure_inconsistent_with_the_committed_frame_is_rejected():
    """Once the frame is committed, a closure that implies another map-to-session transform (3 m across, next to a
    committed closure: 10 m of session travel and 10 m on the map, the cycle does not close) stays out of the
    graph, as does a second one agreeing with it: together they do not outweigh the committed set. The bound
    grows with the travel between the closures: far from the committed ones the same 3 m is within it."""
    pcm, closure = _pcm_case(min_support=2)
    pcm.add(closure(3))
    assert pcm.add(closure(4))[0] == "committed"
    for k in (5, 2):
        status, committed = pcm.add(closure(k, error_m=3.0))
        assert status == "inconsistent with committed closures" and committed == [] and pcm.retracted == []
    assert sorted(c.key for c in pcm.committed) == [3, 4]
    assert pcm.add(closure(8, error_m=3.0))[0] == "committed"  # 40 m of travel from the nearest committed one
    # within a session the same check holds closures against the odometry (the unary test), and the map's chain
    # never enters it: a closure of the session's own group is judged as before
    from pgat_slam.verification.consistency import Closure

    T = pcm.relative(0, 6)
    assert pcm.add(Closure("intra", 6, 0, T))[0] == "pending"
    T[1, 3] += 10.0
    assert pcm.add(Closure("intra, false", 7, 1, T))[0] == "inconsistent with odometry"


def test_a_contradicted_frame_is_re_decided():
    """Two false closures agreeing with each other commit a wrong frame (6 m across); three true ones contradict it:
    once their consistent set outweighs the committed one, it replaces it, the false pair is retracted and waits as
    a rival."""
    pcm, closure = _pcm_case(min_support=2)
    pcm.add(closure(0, error_m=6.0, key="false 0"))
    status, committed = pcm.add(closure(1, error_m=6.0, key="false 1"))
    assert status == "committed" and {c.key for c in committed} == {"false 0", "false 1"}
    assert pcm.add(closure(2))[0] == "inconsistent with committed closures"
    assert pcm.add(closure(3))[0] == "inconsistent with committed closures"  # 2 against 2: the frame holds
    status, committed = pcm.add(closure(4))
    assert status == "re-decided" and sorted(c.key for c in committed) == [2, 3, 4]
    assert {c.key for c in pcm.retracted} == {"false 0", "false 1"}
    assert sorted(str(c.key) for c in pcm.committed) == ["2", "3", "4"]
    assert pcm.add(closure(5))[0] == "committed"


def test_the_localiser_moves_the_session_when_its_frame_is_re_decided(monkeypatch):
    """End to end through ``SessionLocaliser`` and ``JointGraph``: a recorded candidate list whose first two
    verified closures are false (the map 6 m to the side) localises the session in the wrong frame; the true
    closures that follow re-decide it: the false ones leave the graph, the event is logged, and the session ends in
    the true frame."""
    from pgat_slam import loop_closer as lc
    from pgat_slam.multisession.localiser import JointGraph, SessionLocaliser
    from pgat_slam.multisession.map_file import PriorMap
    from pgat_slam.types import LoopCandidate, Verification

    cfg = _config()
    cfg.consistency.min_support = 2
    mdb = _line_db(12)
    prior = PriorMap(mdb, cfg, "x", "", np.zeros((0, 2), np.int64), np.zeros((0, 4, 4)), np.zeros(12, np.int64), None, None)
    T_map_session = np.eye(4)
    T_map_session[:3, 3] = [20.0, 3.0, 0.0]
    session_poses = list(_line_db(9).poses)
    wrong = {0: 6.0, 1: 6.0}  # session keynode -> metres across of its registration

    def registered(k: int) -> np.ndarray:
        T = np.linalg.inv(mdb.poses[k + 2]) @ T_map_session @ session_poses[k]
        T[1, 3] += wrong.get(k, 0.0)
        return T

    class Recorded:
        name = "descriptor"

        def detect(self, session, query):
            return [LoopCandidate(session.ids[query], query + 2, 1.0, "descriptor", 0.0, {"inter_session": 1.0})]

    closer = LoopCloser(cfg)
    monkeypatch.setattr(closer, "register", lambda q, j, yaw_guess=None, other=None: Verification(
        True, "accepted", registered(q), 0.9, 0.1, 0.9))
    graph = JointGraph(cfg.graph, cfg.multisession, prior)
    loc = SessionLocaliser(prior, cfg, graph, Recorded())
    points = np.random.default_rng(0).normal(size=(300, 3)) * 5
    for k, pose in enumerate(session_poses):
        graph.add_keynode(k, pose)
        closer.consistency.add_keynode(np.linalg.inv(closer.db.poses[-1]) @ pose if k else np.eye(4))
        closer.db.add(k, pose, float(k), np.zeros(closer.encoder.dim), np.zeros((1, 1)), points.astype(np.float32))
        inter, retracted, T = loc.step(closer, k)
        if inter or retracted:
            graph.add_inter_closures(inter, T, retracted)
    events = [e["event"] for e in loc.events]
    assert events[0] == "localised" and "re-decided" in events
    assert loc.localised_at == 1
    assert {c.query_id for c in graph.inter} == set(range(2, 9))
    assert all(d.reason.startswith("retracted") for d in loc.decisions if d.query_id in wrong)
    truth = np.asarray([T_map_session @ p for p in session_poses])
    est = np.asarray([graph.pose(k) for k in range(len(session_poses))])
    assert np.abs(est[:, :3, 3] - truth[:, :3, 3]).max() < 0.05


def test_pgat_map_detector_proposes_map_keynodes_once_within_the_bounds():
    import torch

    from pgat_slam.place.model import PGAT, PGATConfig
    from pgat_slam.multisession.localiser import MapDetector
    from pgat_slam.multisession.map_file import PriorMap

    torch.manual_seed(0)
    model = PGAT(PGATConfig(descriptor_dim=4, hidden_dim=8, num_layers=1, num_heads=2, pos_mlp_hidden=[8])).eval()
    cfg = _config()
    cfg.detector.pgat.min_probability = 0.01
    cfg.detector.pgat.window_m = 30.0
    cfg.multisession.top_k, cfg.multisession.max_candidates = 3, 2
    cfg.detector.pgat.candidates = "pgat"  # P-GAT's own candidates (the union: the next test)
    rng = np.random.default_rng(0)

    def db_of(n, offset):
        db = _line_db(n)
        for k in range(n):
            d = rng.normal(size=4).astype(np.float32)
            db.descriptors[k] = d / np.linalg.norm(d)
            db.contexts[k] = rng.random((4, 8)).astype(np.float32)
            db.poses[k][1, 3] = offset
        return db

    mdb = db_of(12, 0.0)
    prior = PriorMap(mdb, cfg, "x", "", np.zeros((0, 2), np.int64), np.zeros((0, 4, 4)), np.zeros(12, np.int64), None, None)
    det = MapDetector(prior, cfg, model)
    session, seen = db_of(10, 3.0), set()
    for q in range(10):
        cands = det.detect(session, q)
        assert len(cands) <= 2
        for c in cands:
            assert c.match_id in mdb.ids and c.detector == "pgat"
            assert q - 3 <= c.query_id <= q  # within the 30 m query window
            assert (c.query_id, c.match_id) not in seen
            seen.add((c.query_id, c.match_id))
    assert seen  # with a threshold this low, something is proposed
    # detector.pgat.candidates: union (the default), as the live detector: the descriptor path's candidates first,
    # then P-GAT's own; no pair twice
    cfg.detector.pgat.candidates = "union"
    union, alone = MapDetector(prior, cfg, model), MapDetector(prior, cfg)
    seen = set()
    for q in range(10):
        cands, base = union.detect(session, q), alone.detect(session, q)
        assert [(c.query_id, c.match_id) for c in cands[: len(base)]] == [(c.query_id, c.match_id) for c in base]
        assert all(c.detector == "pgat" for c in cands) and all(c.extras.get("base_candidate") for c in cands[: len(base)])
        for c in cands:
            assert (c.query_id, c.match_id) not in seen
            seen.add((c.query_id, c.match_id))
    assert len(seen) > 10  # P-GAT added candidates of its own


def test_replay_reproduces_the_live_localisation(tiny_sequence, tiny_session1, tmp_path):
    from pgat_slam.multisession.localiser import replay_localisation

    _map(tiny_sequence, tmp_path / "map.npz")
    prior = load_map(tmp_path / "map.npz", _config())
    b, gt = _session(tiny_session1, prior)
    assert b.localiser.localised_at is not None
    own = np.linalg.inv(gt[0]) @ gt
    odometry = np.repeat(own, STEP, axis=0)  # per scan; keynode k is scan k * STEP
    records = [d.to_dict() | {"query_scan": d.query_id * STEP} for d in b.localiser.decisions]
    got = replay_localisation(records, odometry, prior, _config())
    assert got["at_keynode"] == b.localiser.localised_at
    assert {(r["query_id"], r["match_id"]) for r in got["closures"]} <= {(d.query_id, d.match_id)
                                                                            for d in b.localiser.decisions if d.accepted}
    stricter = _config()
    stricter.consistency.min_support = 10**6
    assert replay_localisation(records, odometry, prior, stricter)["at_keynode"] is None


def test_single_session_twins_run_beside_the_multisession_back_ends(tiny_sequence, tmp_path):
    from types import SimpleNamespace

    from pipelines.multisession import attach_prior_map

    _map(tiny_sequence, tmp_path / "map.npz")
    prior = load_map(tmp_path / "map.npz", _config())
    cfg = _config()
    pipeline = SimpleNamespace(config=cfg, backends=[BackEnd.create(n, cfg) for n in ("none", "descriptor")])
    attach_prior_map(pipeline, prior, single_session_too=True)
    names = [b.name for b in pipeline.backends]
    assert names == ["none", "descriptor", "descriptor_alone"]
    assert isinstance(pipeline.backends[1], MultiSessionBackEnd)
    assert not isinstance(pipeline.backends[2], MultiSessionBackEnd)
    assert pipeline.backends[2].closer.config.detector.name == "descriptor"


def test_benchmark_checks_judge_each_done_when_line():
    from benchmarks.multisession import checks, markdown

    base = {"backend": "descriptor", "status": "localised", "relocalised_after_keynodes": 3, "relocalised_after_m": 25.0,
            "inter_verified": 60, "inter_kept": 40, "inter_true": 40, "inter_false": 0, "inter_false_before_gnc": 0,
            "ate_map_frame_m": 0.3, "map_ate_m": 0.3, "single_session_ate_m": 0.35, "odometry_ate_m": 0.35}
    rows = [base | {"case": "world 0 session 1"},
            base | {"case": "world 9 session 1", "relocalised_after_m": 140.0, "inter_false": 1, "ate_map_frame_m": 0.5},
            base | {"case": "world 9 session 2", "status": "not yet localised", "relocalised_after_m": None,
                    "relocalised_after_keynodes": None, "ate_map_frame_m": None, "inter_kept": 0},
            base | {"case": "hku1 second half", "backend": "pgat"}]
    lines = checks(rows)
    assert lines[0].startswith("simulated: relocalised within 100 m in 1 of 3")
    assert "in 1 of 3 runs (world 9 session 1 descriptor)" in lines[1]
    assert "in 1 of 3 runs (not:" in lines[2] and "0.500 > 0.350" in lines[2]
    assert lines[3].startswith("hku1 halves, pgat: localised after 25 m")
    text = markdown({"command": "python -m benchmarks.multisession", "wall_s": 60.0, "rows": rows, "checks": lines,
                     "replay": [], "machine": {"date": "d", "cpu": "c", "logical_cores": 2, "load_average_1_5_15": [1, 1, 1],
                                               "git_commit": "abc"}})
    assert "commit abc" in text and text.count("\n| world") == 3


def test_merged_map_round_trips_with_both_sessions(tmp_path):
    """merge() then save_map / load_map: the session's keynodes after the map's, their sessions, the closures,
    and a travel gap so that no subgraph window spans the two sessions."""
    from pgat_slam.multisession.map_file import SESSION_TRAVEL_GAP_M, PriorMap, merge, save_map

    cfg = _config()
    mdb, sdb = _line_db(4), _line_db(3)
    prior = PriorMap(mdb, cfg, "x", "", np.zeros((0, 2), np.int64), np.zeros((0, 4, 4)), np.zeros(4, np.int64), None, None)
    db, ids = merge(prior, sdb, dict(zip(sdb.ids, sdb.poses)), dict(zip(mdb.ids, mdb.poses)))
    assert ids == {0: 4, 1: 5, 2: 6} and db.ids == list(range(7))
    assert db.travel[4] - db.travel[3] >= SESSION_TRAVEL_GAP_M
    closures = [(ids[0], 2, np.eye(4))]
    from pgat_slam.place.descriptors import make_encoder

    save_map(tmp_path / "merged.npz", db, cfg, make_encoder(cfg.descriptor).name, closures=closures,
             sessions=np.array([0, 0, 0, 0, 1, 1, 1]), checkpoint_sha256="")
    back = load_map(tmp_path / "merged.npz", cfg)
    assert back.db.ids == db.ids and back.sessions.tolist() == [0, 0, 0, 0, 1, 1, 1]
    np.testing.assert_allclose(np.asarray(back.db.travel), np.asarray(db.travel))
    assert back.closures.tolist() == [[4, 2]] and back.reference is None


def test_the_descriptor_path_re_ranks_a_shortlist_longer_than_top_k():
    """A map keynode the base descriptor ranks below ``multisession.top_k`` but whose Scan Context fits the query
    best (a street passed a few metres to the side) is proposed when it is within ``multisession.rerank_k``."""
    from pgat_slam.multisession.localiser import MapDetector
    from pgat_slam.multisession.map_file import PriorMap

    rng = np.random.default_rng(0)
    n, target = 30, 17
    query_d = rng.normal(size=4).astype(np.float32)
    query_d /= np.linalg.norm(query_d)
    query_context = rng.random((4, 8)).astype(np.float32)
    mdb = _line_db(n)
    for k in range(n):
        d = query_d + (0.05 * rng.normal(size=4)).astype(np.float32)  # look-alikes by the base descriptor
        if k == target:
            d = query_d + 0.8 * rng.normal(size=4).astype(np.float32)  # the right place, ranked low
        mdb.descriptors[k] = d / np.linalg.norm(d)
        mdb.contexts[k] = query_context if k == target else rng.random((4, 8)).astype(np.float32)
    session = _line_db(1)
    session.descriptors[0], session.contexts[0] = query_d, query_context
    session.views[0] = np.stack([query_context, rng.random((4, 8)).astype(np.float32)])  # with an offset view
    ranks = np.argsort(-(np.stack(mdb.descriptors) @ query_d))
    assert list(ranks).index(target) >= 10  # outside top_k
    cfg = _config()
    cfg.multisession.top_k, cfg.multisession.max_candidates = 10, 2
    prior = PriorMap(mdb, cfg, "x", "", np.zeros((0, 2), np.int64), np.zeros((0, 4, 4)), np.zeros(n, np.int64), None, None)
    cfg.multisession.rerank_k = 10
    assert target not in [c.match_id for c in MapDetector(prior, cfg).detect(session, 0)]
    cfg.multisession.rerank_k = n
    first = MapDetector(prior, cfg).detect(session, 0)[0]
    assert first.match_id == target and first.extras["scan_context_distance"] == pytest.approx(0.0, abs=1e-6)
    # without offset views (the Livox class) the re-ranking list is top_k: a longer one adds only look-alikes
    del session.views[0]
    assert target not in [c.match_id for c in MapDetector(prior, cfg).detect(session, 0)]
