"""AR@N and AR@1% against hand-worked cases (the reference code's AR@1% was off by one)."""

import numpy as np
import pytest

from pgat_slam.learning.recall import one_percent_n, recall_from_ranking, true_matches


@pytest.mark.parametrize(
    "size, ceil_n, round_n",
    [(250, 3, 2), (101, 2, 1), (50, 1, 1), (1234, 13, 12), (350, 4, 4), (150, 2, 2), (100, 1, 1), (1, 1, 1)],
)
def test_one_percent_n_by_hand(size, ceil_n, round_n):
    # ceil: the smallest N covering >= 1% of the database; round: PointNetVLAD's round-half-to-even
    assert one_percent_n(size) == ceil_n
    assert one_percent_n(size, "round") == round_n


def test_one_percent_n_rejects_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        one_percent_n(0)
    with pytest.raises(ValueError, match="rounding"):
        one_percent_n(10, "floor")


def test_recall_by_hand_database_of_250():
    # 4 queries over a database of 250 (AR@1% = top 3 with ceil, top 2 with round):
    # q0: true match at rank 1; q1: first true match at rank 3; q2: at rank 4; q3: no true match in the
    # database at all (left out of the denominator, whatever it retrieves).
    ranked = np.array(
        [
            [7, 1, 2, 3, 4],
            [1, 2, 9, 3, 4],
            [1, 2, 3, 8, 4],
            [0, 1, 2, 3, 4],
        ]
    )
    matches = [np.array([7]), np.array([9, 100]), np.array([8]), np.array([], dtype=np.int64)]
    r = recall_from_ranking(ranked, matches, database_size=250, n_max=5)
    assert r.num_queries == 3
    np.testing.assert_allclose(r.recall_at_n, [1 / 3, 1 / 3, 2 / 3, 1.0, 1.0])
    assert r.ar1 == pytest.approx(1 / 3)
    assert r.one_percent_n == 3 and r.ar1_percent == pytest.approx(2 / 3)
    r = recall_from_ranking(ranked, matches, database_size=250, n_max=5, rounding="round")
    assert r.one_percent_n == 2 and r.ar1_percent == pytest.approx(1 / 3)


def test_recall_by_hand_small_database_and_missing_candidates():
    # database of 3 -> AR@1% = top 1 = AR@1; -1 entries (no candidate) never count as hits
    ranked = np.array([[-1, 5, -1], [3, -1, -1]])
    matches = [np.array([5]), np.array([4])]
    r = recall_from_ranking(ranked, matches, database_size=3, n_max=3)
    np.testing.assert_allclose(r.recall_at_n, [0.0, 0.5, 0.5])
    assert r.ar1_percent == 0.0 and r.one_percent_n == 1


def test_recall_with_per_query_database_sizes():
    # SLAM: the database grows; query 0 sees 100 keynodes (top 1), query 1 sees 300 (top 3)
    ranked = np.array([[1, 2, 3], [1, 2, 3]])
    matches = [np.array([2]), np.array([3])]
    r = recall_from_ranking(ranked, matches, database_size=np.array([100, 300]), n_max=3)
    assert r.ar1_percent == pytest.approx(0.5)  # query 0 needs rank 1 (has 2), query 1 rank <= 3 (has 3)


def test_recall_rejects_short_rankings():
    with pytest.raises(ValueError, match="candidates per query"):
        recall_from_ranking(np.zeros((1, 2), int), [np.array([0])], database_size=500, n_max=25)
    with pytest.raises(ValueError, match="queries"):
        recall_from_ranking(np.zeros((2, 30), int), [np.array([0])], database_size=500)


def test_true_matches_radius():
    db = np.array([[0.0, 0, 0], [24.0, 0, 0], [26.0, 0, 0]])
    got = true_matches(np.array([[0.0, 0, 0], [100.0, 0, 0]]), db, radius=25.0)
    assert got[0].tolist() == [0, 1] and got[1].tolist() == []
