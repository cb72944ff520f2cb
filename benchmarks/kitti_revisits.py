"""Where the base descriptor fails on a KITTI BEV sequence: single-session revisits split by heading and
distance to the nearest true match, and how much a training-free sequence context would recover.

The protocol is ``pgat-slam eval --kitti-bev DIR --protocol single-session`` without P-GAT: keynodes every
``--spacing`` m (ground-truth positions), each query retrieves among keynodes at least ``--gap`` m of travel
behind it, a retrieval within ``--radius`` m is correct. For every query with a true match it reports the
base cosine rank of its nearest true match, whether that match was driven in the same or the opposite
direction (heading difference under / over 90 degrees) and its distance, and for the failed ones how far the
first retrieval lies and whether it was driven the way the match was; then AR@1 of a SeqSLAM-like
similarity, the mean cosine over +-L aligned neighbours (same direction, or the better of both), which
tells how much context alone (what P-GAT's subgraphs add) can change. For a multi-view encoder
(``bev-fourier-views``) also AR@1 of the views' best cosine (max over views, the base term of a P-GAT with
views weight u = 1) and of that with the aligned context: the training-free ceiling of those two terms.

    python -m benchmarks.kitti_revisits ../shared/data/real/kitti_bev/05 ../shared/data/real/kitti_bev/06
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks.common import one_line_errors


def aligned_means(sim: np.ndarray, L: int) -> tuple[np.ndarray, np.ndarray]:
    """(n,n) similarity -> the sum over +-L aligned neighbours, same direction and the other way (n,n) x 2."""
    n = len(sim)
    idx = np.arange(n)
    fw, bw = np.zeros_like(sim), np.zeros_like(sim)
    for k in range(-L, L + 1):
        q = np.clip(idx + k, 0, n - 1)
        fw += sim[q][:, np.clip(idx + k, 0, n - 1)]
        bw += sim[q][:, np.clip(idx - k, 0, n - 1)]
    return fw, bw


def revisit_table(positions: np.ndarray, yaw: np.ndarray, descriptors: np.ndarray, travel: np.ndarray,
                  radius: float = 25.0, gap_m: float = 100.0, context: tuple[int, ...] = (1, 2, 3, 5),
                  views: int = 1) -> dict:
    """positions (n,3), yaw (n,) rad, descriptors (n,E), travel (n,) metres -> the report (see module docstring);
    ``views``: the number of equal views the descriptors concatenate."""
    d = descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True)
    n = len(d)
    sim = d @ d.T  # (n,n) cosine
    ok = travel[None, :] <= travel[:, None] - gap_m  # (n,n) database of each query
    dist = np.linalg.norm(positions[:, None, :2] - positions[None, :, :2], axis=-1)
    has = (ok & (dist < radius)).any(1)
    queries = np.flatnonzero(has)

    def ar1(score: np.ndarray) -> float:
        best = np.where(ok, score, -np.inf).argmax(1)
        return round(100 * float(np.mean(dist[queries, best[queries]] < radius)), 1) if len(queries) else 0.0

    order = np.argsort(-np.where(ok, sim, -np.inf), axis=1)

    def turn(i, j) -> float:
        return abs((yaw[i] - yaw[j] + np.pi) % (2 * np.pi) - np.pi)

    rows = []
    for q in queries:
        true = np.flatnonzero(ok[q] & (dist[q] < radius))
        near = true[np.argmin(dist[q, true])]
        rank = int(np.flatnonzero(np.isin(order[q], true))[0])
        top = order[q, 0]  # the base's first retrieval; for a failed query, where it lies and which way it was driven
        rows.append((rank, float(dist[q, near]), turn(q, near) < np.pi / 2, float(dist[q, top]), turn(top, near) < np.pi / 2))
    rank = np.array([r[0] for r in rows])
    near_m = np.array([r[1] for r in rows])
    same = np.array([r[2] for r in rows], bool)
    top_m = np.array([r[3] for r in rows])
    top_as_match = np.array([r[4] for r in rows], bool)
    groups = {}
    for name, m in (("same direction", same), ("opposite direction", ~same)):
        failed = m & (rank > 0)
        groups[name] = {"queries": int(m.sum()), "base_ar1": round(100 * float(np.mean(rank[m] == 0)), 1) if m.any() else None,
                        "mean_nearest_m": round(float(near_m[m].mean()), 1) if m.any() else None,
                        # failed queries: how far the first retrieval is, and whether it was driven as the match was
                        "failed_top1_m_quartiles": [round(float(v), 1) for v in np.percentile(top_m[failed], [25, 50, 75])]
                        if failed.any() else None,
                        "failed_top1_driven_as_match": round(100 * float(top_as_match[failed].mean()), 1) if failed.any() else None}
    for lo, hi in ((0, 3), (3, 10), (10, radius)):
        m = (near_m >= lo) & (near_m < hi)
        groups[f"nearest {lo}-{hi:g} m"] = {"queries": int(m.sum()),
                                             "base_ar1": round(100 * float(np.mean(rank[m] == 0)), 1) if m.any() else None}
    seq = {}
    for L in context:
        fw, bw = aligned_means(sim, L)
        seq[f"L={L}"] = {"same direction": ar1(fw), "either direction": ar1(np.maximum(fw, bw))}
    extra = {}
    if views > 1:
        per_view = descriptors.reshape(n, views, -1)
        per_view = per_view / np.linalg.norm(per_view, axis=2, keepdims=True)
        best = np.einsum("ive,jve->ijv", per_view, per_view).max(-1)  # (n,n) the best-agreeing view
        extra = {"views_max_ar1": ar1(best),
                 "views_max_context_ar1": {f"L={L}": ar1(np.maximum(*aligned_means(best, L))) for L in context}}
    pairs = sim[np.triu_indices(n, 1)]
    return {"queries": int(len(queries)), "base_ar1": ar1(sim), **extra,
            # how the descriptor's cosines spread over all keynode pairs (a learned head on them must be scaled to it)
            "cosine_percentiles_5_50_95": [round(float(v), 4) for v in np.percentile(pairs, [5, 50, 95])] if len(pairs) else None,
            "base_recall_at": {str(k): round(100 * float(np.mean(rank < k)), 1) for k in (1, 5, 25)},
            "by_match": groups, "sequence_context_ar1": seq}


@one_line_errors
def main(argv: list[str] | None = None) -> None:
    from pgat_slam.place.descriptors import encoder_config, encoder_views, make_encoder
    from pgat_slam.learning.bev import load_kitti_bev
    from pgat_slam.learning.sim_keynodes import keynode_indices
    from pgat_slam.metrics import path_distances

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="KITTI BEV folders (imgs/, pose.txt)")
    ap.add_argument("--encoder", default="bev-polar")
    ap.add_argument("--spacing", type=float, default=5.0)
    ap.add_argument("--radius", type=float, default=25.0)
    ap.add_argument("--gap", type=float, default=100.0)
    ap.add_argument("--json", type=Path, default=None, help="also write the reports here")
    args = ap.parse_args(argv)
    enc = make_encoder(encoder_config(args.encoder))
    out = {}
    for folder in args.dirs:
        images, poses = load_kitti_bev(folder)
        idx = keynode_indices(poses, args.spacing)
        pos = poses[idx, :3, 3]
        yaw = np.arctan2(poses[idx, 1, 0], poses[idx, 0, 0])
        out[folder.name] = revisit_table(pos, yaw, enc.encode_images(images[idx]), path_distances(pos), args.radius, args.gap,
                                         views=encoder_views(args.encoder))
        print(folder.name, json.dumps(out[folder.name], indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
