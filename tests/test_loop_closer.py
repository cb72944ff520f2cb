"""The plugin API: keynodes in, verified closures and GTSAM factors out; save, reload, continue."""

import subprocess
import sys

import gtsam
import numpy as np
import pytest

from pgat_slam import Config, LoopCloser, open_sequence

STEP = 7  # every 7th scan is a keynode, at its reference pose


def _config() -> Config:
    cfg = Config()
    cfg.detector.name = "descriptor"
    cfg.detector.exclude_recent_m = 40.0
    return cfg


def _feed(closer, seq, keynodes):
    out = []
    for k in keynodes:
        i = k * STEP
        out += [(c.query_id, c.match_id) for c in closer.add_keynode(k, seq.gt_poses[i], seq[i][0], float(i))]
    return out


def test_closures_factors_and_decisions(tiny_sequence):
    seq = open_sequence(tiny_sequence)
    closer = LoopCloser(_config())
    n = len(range(0, len(seq), STEP))
    closures = []
    for k in range(n):
        closures += closer.add_keynode(k, seq.gt_poses[k * STEP], seq[k * STEP][0], float(k))
    assert closures, "the tiny world's revisit must be closed"
    for c in closures:
        assert c.match_id < c.query_id and c.verification.accepted
        T_gt = np.linalg.inv(seq.gt_poses[c.match_id * STEP]) @ seq.gt_poses[c.query_id * STEP]
        assert np.linalg.norm(T_gt[:3, 3]) < 10.0  # a revisit (keynodes up to ~7 m apart overlap)
        assert np.linalg.norm((np.linalg.inv(T_gt) @ c.T_match_query)[:3, 3]) < 0.5  # measured correctly (16-beam scans, keynodes up to ~7 m apart)
    factors = closer.factors(closures, key=lambda i: gtsam.symbol("y", i))
    assert len(factors) == len(closures)
    assert factors[0].keys() == [gtsam.symbol("y", closures[0].match_id), gtsam.symbol("y", closures[0].query_id)]
    assert {d.accepted for d in closer.decisions} >= {True}
    assert all(d.reason and d.fitness >= 0 for d in closer.decisions)
    assert all(d.query_time == float(d.query_id) and d.match_time == float(d.match_id) for d in closer.decisions)


def test_recent_keynodes_are_never_candidates(tiny_sequence):
    seq = open_sequence(tiny_sequence)
    closer = LoopCloser(_config())
    for k in range(len(range(0, len(seq), STEP))):
        closer.add_keynode(k, seq.gt_poses[k * STEP], seq[k * STEP][0])
    travel = np.asarray(closer.db.travel)
    for d in closer.decisions:
        assert travel[d.query_id] - travel[d.match_id] > closer.config.detector.exclude_recent_m


def test_save_reload_in_a_new_process_continues_identically(tiny_sequence, tmp_path):
    seq = open_sequence(tiny_sequence)
    n = len(range(0, len(seq), STEP))
    whole = _feed(LoopCloser(_config()), seq, range(n))

    first = LoopCloser(_config())
    before = _feed(first, seq, range(n // 2))
    first.save(tmp_path / "map.npz")
    script = (
        "import json, sys; from pgat_slam import LoopCloser, open_sequence\n"
        f"seq = open_sequence({str(tiny_sequence)!r}); closer = LoopCloser.load({str(tmp_path / 'map.npz')!r})\n"
        f"out = []\nfor k in range({n // 2}, {n}):\n"
        f"    i = k * {STEP}\n"
        "    out += [[c.query_id, c.match_id] for c in closer.add_keynode(k, seq.gt_poses[i], seq[i][0], float(i))]\n"
        "print(json.dumps(out))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    after = [tuple(p) for p in __import__("json").loads(result.stdout.strip().splitlines()[-1])]
    assert before + after == whole


def test_bad_keynodes_and_maps(tmp_path):
    closer = LoopCloser(_config())
    with pytest.raises(ValueError, match="finite 4x4"):
        closer.add_keynode(0, np.eye(3), np.zeros((10, 3)))
    with pytest.raises(ValueError, match="descriptor has 3 dims"):
        closer.add_keynode(0, np.eye(4), np.random.rand(500, 3), descriptor=np.ones(3))
    closer.add_keynode(0, np.eye(4), np.random.rand(500, 3))
    with pytest.raises(ValueError, match="already added"):
        closer.add_keynode(0, np.eye(4), np.random.rand(500, 3))
    (tmp_path / "x.npz").write_bytes(b"not a map")
    with pytest.raises(ValueError):
        LoopCloser.load(tmp_path / "x.npz")
    with pytest.raises(ValueError, match="does not exist"):
        LoopCloser.load(tmp_path / "missing.npz")


def test_icp_loop_information_reaches_the_factor(tiny_sequence):
    """``graph.loop_information: icp`` gives each closure the registration's information, and its factor uses it."""
    seq = open_sequence(tiny_sequence)
    n = len(range(0, len(seq), STEP))
    fixed_cfg, icp_cfg = _config(), _config()
    icp_cfg.graph.loop_information = "icp"
    fixed, icp = LoopCloser(fixed_cfg), LoopCloser(icp_cfg)
    got_fixed, got_icp = [], []
    for k in range(n):
        i = k * STEP
        got_fixed += fixed.add_keynode(k, seq.gt_poses[i], seq[i][0], float(i))
        got_icp += icp.add_keynode(k, seq.gt_poses[i], seq[i][0], float(i))
    assert got_icp and [(c.query_id, c.match_id) for c in got_icp] == [(c.query_id, c.match_id) for c in got_fixed]
    for a, b in zip(got_fixed, got_icp):
        assert np.allclose(a.information, np.diag([fixed_cfg.graph.loop_rot_sigma**-2] * 3 + [fixed_cfg.graph.loop_trans_sigma**-2] * 3))
        assert not np.allclose(b.information, a.information) and np.all(np.linalg.eigvalsh(b.information) > 0)
        noise_fixed = fixed.factors([a])[0].noiseModel().noise()  # the Gaussian inside the robust kernel
        noise_icp = icp.factors([b])[0].noiseModel().noise()
        assert np.allclose(noise_icp.information(), b.information) and not np.allclose(noise_fixed.information(), b.information)


def test_closures_measure_the_place_not_the_drifted_odometry(tiny_sequence):
    """Keynode poses with 2 % drift: a closure's pose comes from the two keynodes' own scans, so it agrees
    with the truth and differs from the drifted odometry's relative pose by metres."""
    seq = open_sequence(tiny_sequence)
    closer = LoopCloser(_config())
    gt = [seq.gt_poses[k * STEP] for k in range(len(range(0, len(seq), STEP)))]
    travel = np.concatenate([[0.0], np.cumsum([np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(gt[:-1], gt[1:])])])
    closures = []
    for k, (T, d) in enumerate(zip(gt, travel)):
        drift = np.eye(4)
        drift[:3, 3] = [0.02 * d, 0.01 * d, 0.0]  # world-frame position drift growing with travel
        closures += closer.add_keynode(k, drift @ T, seq[k * STEP][0], float(k))
    assert closures
    for c in closures:
        T_gt = np.linalg.inv(gt[c.match_id]) @ gt[c.query_id]
        assert np.linalg.norm((np.linalg.inv(T_gt) @ c.T_match_query)[:3, 3]) < 0.5  # the sparse tiny world: true closures measured to ~0.3 m
    for d in closer.decisions:
        if d.accepted:
            assert d.odometry_difference_m > 1.0, d  # not the odometry's relative pose
    # most closures after the first started from an estimate carried over from a committed closure: those too
    # measure the place (they chain a registration, not the drifted poses, and pass the same tests)
    assert sum(d.tracked_from is not None for d in closer.decisions if d.accepted) > len(closures) / 2


def test_submap_closures_are_checked_on_the_keynode_scans(tiny_sequence, monkeypatch):
    """With ``scan=`` (the keynode's own scan, its cloud being a submap) every accepted closure is re-registered on
    the scans: scans of another place turn a closure the clouds support into a rejection that names the scans. A
    candidate with a carried-over estimate is tried on the scans first: one the scans reject costs no registration
    of the clouds (``verification.scans_first``; off, every carried-over candidate registers the clouds)."""
    from pgat_slam import loop_closer as lc

    carried_registrations = []
    original = lc.verify

    def counting(*args, initial=None, **kwargs):
        if initial is not None:
            carried_registrations.append(1)
        return original(*args, initial=initial, **kwargs)

    monkeypatch.setattr(lc, "verify", counting)
    seq = open_sequence(tiny_sequence)

    def feed(closer: LoopCloser, scans: bool) -> int:
        """Feed every keynode (odd ones with their own scan, even ones with a scan far away that overlaps no other
        scan); the number of registrations of the clouds from a carried-over estimate it took."""
        carried_registrations.clear()
        for k in range(len(range(0, len(seq), STEP))):
            i = k * STEP
            far = seq[i][0] + np.array([1000.0 * (k + 1), 0.0, 0.0])
            closer.add_keynode(k, seq.gt_poses[i], seq[i][0], float(i), scan=(seq[i][0] if k % 2 else far) if scans else None)
        return len(carried_registrations)

    plain, checked = LoopCloser(_config()), LoopCloser(_config())
    feed(plain, scans=False)
    checked_registrations = feed(checked, scans=True)
    accepted = {(d.query_id, d.match_id) for d in plain.decisions if d.accepted}
    assert accepted, "the tiny world's revisit must be closed"
    for d in checked.decisions:
        mixed = (d.query_id % 2 == 0) or (d.match_id % 2 == 0)
        if mixed and (d.query_id, d.match_id) in accepted:
            assert not d.accepted and "keynode scans:" in d.reason, d.reason
        if not mixed and d.accepted:
            T_gt = np.linalg.inv(seq.gt_poses[d.match_id * STEP]) @ seq.gt_poses[d.query_id * STEP]
            assert np.linalg.norm((np.linalg.inv(T_gt) @ d.T_match_query)[:3, 3]) < 0.5
    tracked = [d for d in checked.decisions if d.tracked_from is not None]
    stopped = [d for d in tracked if d.reason.startswith(f"from the estimate of closure {d.tracked_from}: keynode scans:")]
    assert stopped, "some carried-over candidates must meet scans of another place"
    assert checked_registrations == len(tracked) - len(stopped)
    cfg = _config()
    cfg.verification.scans_first = False
    clouds_first = LoopCloser(cfg)
    assert feed(clouds_first, scans=True) == sum(d.tracked_from is not None for d in clouds_first.decisions) > 0


def test_each_keynode_cloud_is_prepared_once(tiny_sequence, monkeypatch):
    """Verification prepares (downsamples, normals, features) a keynode's cloud once, however many candidates it
    is part of, as long as it stays in the cache."""
    from pgat_slam import feature_cache
    from pgat_slam.verification import verify as verification

    made = []
    original = verification.PreparedCloud.__init__

    def counting(self, points, config, name="points"):
        made.append(len(points))
        original(self, points, config, name)

    monkeypatch.setattr(verification.PreparedCloud, "__init__", counting)
    monkeypatch.setattr(feature_cache, "PREPARED_CLOUDS", 10_000)
    seq = open_sequence(tiny_sequence)
    closer = LoopCloser(_config())
    for k in range(len(range(0, len(seq), STEP))):
        closer.add_keynode(k, seq.gt_poses[k * STEP], seq[k * STEP][0], float(k))
    involved = {d.query_id for d in closer.decisions} | {d.match_id for d in closer.decisions}
    assert len(closer.decisions) > len(involved) / 2  # keynodes take part in several candidates
    assert len(made) == len(involved)


def test_closers_sharing_a_feature_cache_register_each_pair_once_and_decide_as_alone(tiny_sequence, monkeypatch):
    """Two closers fed the same keynode clouds (the back ends of one --compare run) with one FeatureCache: the
    second reuses every registration and every prepared cloud of the first, and both decide exactly as a closer
    with a cache of its own. A cloud that changes (set_cloud) is prepared and registered anew."""
    from pgat_slam import loop_closer as lc
    from pgat_slam.feature_cache import FeatureCache

    calls = []
    original = lc.verify

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(lc, "verify", counting)
    seq = open_sequence(tiny_sequence)
    n = len(range(0, len(seq), STEP))

    def decisions(closer):
        return [(d.query_id, d.match_id, d.accepted, d.reason, d.T_match_query.tobytes()) for d in closer.decisions]

    alone = LoopCloser(_config())
    _feed(alone, seq, range(n))
    made_alone = len(calls)
    assert made_alone > 0
    shared = FeatureCache()
    first, second = LoopCloser(_config(), features=shared), LoopCloser(_config(), features=shared)
    calls.clear()
    for k in range(n):  # interleaved, as the pipeline feeds its back ends
        for closer in (first, second):
            closer.add_keynode(k, seq.gt_poses[k * STEP], seq[k * STEP][0], float(k * STEP))  # as _feed
    assert decisions(first) == decisions(second) == decisions(alone)
    assert len(calls) == made_alone  # the second closer registered nothing itself
    registered = [d for d in alone.decisions if not d.reason.startswith("inconsistent with odometry before")]
    assert shared.stats["registrations_reused"] == shared.stats["registrations_made"] == len(registered)
    involved = {d.query_id for d in alone.decisions} | {d.match_id for d in alone.decisions}
    assert shared.stats["clouds_prepared"] == len(involved)  # each keynode's cloud once for both closers
    # each keynode's descriptor, Scan Context views and downsampled cloud made once, the second closer holding them
    assert shared.stats["derived_made"] == shared.stats["derived_reused"] == 3 * n
    assert all(a is b for a, b in zip(first.db.clouds, second.db.clouds))
    assert all(np.array_equal(a, b) for a, b in zip(first.db.clouds, alone.db.clouds))
    # a new cloud for a keynode: its features and registrations are its own
    made = shared.stats["clouds_prepared"]
    q, m = first.db.index_of(first.decisions[0].query_id), first.db.index_of(first.decisions[0].match_id)
    moved = seq[first.decisions[0].query_id * STEP][0][::2]
    first.set_cloud(first.decisions[0].query_id, moved)
    calls.clear()
    first.register(q, m)
    assert len(calls) == 1 and shared.stats["clouds_prepared"] == made + 1
    first.register(q, m)  # the same clouds from the same start again: reused
    assert len(calls) == 1
    second.register(q, m)  # the second closer holds the old cloud: another registration
    assert len(calls) == 2


def test_closures_per_keynode_count_per_query_keynode(monkeypatch):
    """max_closures_per_keynode limits each query keynode of a detector's list, not the whole list: a detector
    that proposes for several keynodes (P-GAT's query window) gets each of them verified."""
    from pgat_slam import loop_closer as lc
    from pgat_slam.place.detectors import LoopDetector
    from pgat_slam.types import LoopCandidate, Verification

    class Proposer(LoopDetector):
        name = "proposer"

        def detect(self, db, query):
            if query != 5:
                return []
            return [LoopCandidate(query_id=5, match_id=m, score=1.0, detector=self.name) for m in (0, 1)] + \
                   [LoopCandidate(query_id=4, match_id=m, score=1.0, detector=self.name) for m in (2, 1)]

    monkeypatch.setattr(lc, "verify", lambda *a, **k: Verification(True, "accepted", np.eye(4), 1.0, 0.0, 1.0))
    cfg = Config()
    cfg.detector.exclude_recent_m, cfg.detector.exclude_recent_s, cfg.detector.exclude_recent_keynodes = 0.0, 0.0, 1
    closer = LoopCloser(cfg, detector=Proposer())
    points = np.random.default_rng(0).normal(size=(500, 3)) * 10
    for k in range(6):
        closer.add_keynode(k, np.eye(4), points, float(k))
    assert [(d.query_id, d.match_id) for d in closer.decisions] == [(5, 0), (4, 2)]


def test_pairs_out_of_the_odometrys_reach_are_rejected_before_registration(monkeypatch):
    """A candidate whose keynodes lie so far apart in the odometry that any acceptable registration (at most
    max_translation) would fail the consistency check's unary test is rejected without registering; one within
    reach is registered. The bound is the unary test's (PCM's covariance), the only gate against the odometry."""
    from pgat_slam import loop_closer as lc
    from pgat_slam.verification.consistency import Closure
    from pgat_slam.place.detectors import LoopDetector
    from pgat_slam.types import LoopCandidate, Verification

    class Proposer(LoopDetector):
        name = "proposer"

        def detect(self, db, query):
            return [LoopCandidate(query_id=query, match_id=0, score=1.0, detector=self.name)] if query >= 4 else []

    registered = []

    def fake_verify(query, match, *a, **k):
        registered.append(len(registered))
        return Verification(False, "fitness 0.1 < 0.5", np.eye(4), 0.1, 1.0, 0.0)

    monkeypatch.setattr(lc, "verify", fake_verify)
    cfg = Config()
    cfg.detector.exclude_recent_m, cfg.detector.exclude_recent_s, cfg.detector.exclude_recent_keynodes = 0.0, 0.0, 1
    closer = LoopCloser(cfg, detector=Proposer())
    points = np.random.default_rng(0).normal(size=(500, 3)) * 10
    # keynode 4 lies 32 m from keynode 0 (a registration of at most 30 m leaves 2 m), keynode 5 45 m (15 m)
    xs = [0.0, 10.0, 20.0, 30.0, 32.0, 45.0]
    for k, x in enumerate(xs):
        pose = np.eye(4)
        pose[0, 3] = x
        closer.add_keynode(k, pose, points, float(k))
    reasons = {d.query_id: d.reason for d in closer.decisions}
    assert len(registered) == 1 and reasons[4] == "fitness 0.1 < 0.5"
    assert reasons[5].startswith("inconsistent with odometry before registration: at least 15.0 m off")
    assert not any(d.accepted for d in closer.decisions)
    # the reach is the unary test's: a registration just inside passes it, one just outside fails it
    pcm = closer.consistency
    reach = pcm.unary_reach(5, 0)
    for extra, passes in ((-0.05, True), (0.05, False)):
        T = pcm.relative(0, 5)
        T[1, 3] += reach + extra
        assert (pcm.unary_distance(Closure(None, 5, 0, T)) <= pcm.bound) is passes


def test_no_gate_but_the_consistency_check_decides(monkeypatch):
    """The one mechanism: a recorded candidate list replayed through the loop closer gets exactly the decisions the
    consistency check alone makes on the same registrations. The graph estimate of the older keynodes is moved
    12 m (as a correction would move it), which the removed graph gate (a correction over max(10 m, 10 % of the
    travel)) rejected true closures for; the check judges against the odometry and keeps them, and rejects the
    false registrations."""
    from pgat_slam import loop_closer as lc
    from pgat_slam.verification.consistency import Closure, ConsistencyChecker
    from pgat_slam.place.detectors import LoopDetector
    from pgat_slam.types import LoopCandidate, Verification

    n = 30
    odometry = []
    for k in range(n):  # a line out and back, 2 m to the side: keynodes k and n - 1 - k share a place
        T = np.eye(4)
        T[0, 3] = 5.0 * min(k, n - 1 - k)
        T[1, 3] = 0.0 if k < n / 2 else 2.0
        odometry.append(T)
    recorded = {}  # query -> (match, registered T_match_query, true or not)
    for q in range(n // 2 + 3, n):
        m = n - 1 - q
        T = np.linalg.inv(odometry[m]) @ odometry[q]
        false = q % 3 == 0
        if false:  # metres off
            T[:2, 3] += [12.0, -9.0]
        recorded[q] = (m, T, not false)

    class Replay(LoopDetector):
        name = "replay"

        def detect(self, db, query):
            return [LoopCandidate(query, recorded[query][0], 1.0, self.name)] if query in recorded else []

    monkeypatch.setattr(lc, "verify", lambda q, m, cfg, yaw_guess=None, initial=None: Verification(
        True, "accepted", recorded[len(closer.db) - 1][1], 0.9, 0.1, 0.9))
    cfg = Config()
    cfg.detector.exclude_recent_m, cfg.detector.exclude_recent_s, cfg.detector.exclude_recent_keynodes = 0.0, 0.0, 1
    cfg.verification.track_travel_m = 0.0
    closer = LoopCloser(cfg, detector=Replay())
    points = np.random.default_rng(3).normal(size=(200, 3))
    moved = np.eye(4)
    moved[1, 3] = 12.0
    for k, T in enumerate(odometry):
        closer.add_keynode(k, T, points + 0.01 * k, float(k))  # clouds of their own: registrations are by content
        if k == n // 2 + 1:  # the graph moves the keynodes the closures will match, not the newer ones
            closer.update_poses({i: moved @ odometry[i] for i in range(n // 2 - 4)})
    alone = ConsistencyChecker(cfg.consistency)
    for k, T in enumerate(odometry):
        alone.add_keynode(np.linalg.inv(odometry[k - 1]) @ T if k else np.eye(4))
    for q, (m, T, _) in recorded.items():
        alone.add(Closure((q, m), q, m, T))
    kept = {(d.query_id, d.match_id) for d in closer.decisions if d.accepted}
    assert kept == {c.key for c in alone.committed}
    assert kept == {(q, m) for q, (m, _, true) in recorded.items() if true}
    def old_gate_rejects(q: int, m: int) -> bool:
        correction = np.linalg.inv(np.linalg.inv(closer.db.poses[m]) @ closer.db.poses[q]) @ recorded[q][1]
        travel = closer.db.travel[q] - closer.db.travel[m]
        return np.linalg.norm(correction[:3, 3]) > max(10.0, 0.1 * travel)

    assert sum(old_gate_rejects(q, m) for q, m in kept) >= 2


def test_closures_after_a_committed_one_start_from_its_estimate(tiny_sequence):
    """A candidate near a committed closure (query within track_travel_m after its query, match within that of its
    match) is registered from the estimate that closure carries over; the decision names the closure. The pairs
    accepted that way are accepted by the global search too, to the same poses."""
    seq = open_sequence(tiny_sequence)
    keynodes = range(len(range(0, len(seq), STEP)))
    tracking, searching = LoopCloser(_config()), LoopCloser(_config())
    searching.config.verification.track_travel_m = 0.0
    _feed(tracking, seq, keynodes), _feed(searching, seq, keynodes)
    assert not any(d.tracked_from is not None for d in searching.decisions)
    tracked = [d for d in tracking.decisions if d.tracked_from is not None]
    assert sum(d.accepted for d in tracked) > len(tracking.decisions) / 2
    assert all(d.accepted or d.reason.startswith(f"from the estimate of closure {d.tracked_from}:") for d in tracked)
    travel = tracking.db.travel
    committed_queries = set()
    for d in tracking.decisions:  # in order: a decision may only name a query closed before it
        if d.tracked_from is not None:
            assert d.tracked_from in committed_queries
            assert 0 <= travel[d.query_id] - travel[d.tracked_from] <= tracking.config.verification.track_travel_m
        if d.consistency == "committed":
            committed_queries.add(d.query_id)
    searched = {(d.query_id, d.match_id): d.T_match_query for d in searching.decisions if d.accepted}
    both = [d for d in tracked if d.accepted and (d.query_id, d.match_id) in searched]
    assert len(both) >= 0.9 * sum(d.accepted for d in tracked)
    for d in both:
        E = np.linalg.inv(searched[(d.query_id, d.match_id)]) @ d.T_match_query
        assert np.linalg.norm(E[:3, 3]) < 0.1
    from pgat_slam.types import LoopDecision

    assert all(LoopDecision.from_dict(d.to_dict()).tracked_from == d.tracked_from for d in tracked)  # in the JSON record
