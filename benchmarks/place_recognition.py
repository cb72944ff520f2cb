"""Place recognition: base descriptor vs P-GAT (AR@1, AR@1%) on held-out simulated worlds and KITTI BEV.

    python -m benchmarks.place_recognition [--quick] [--parts sim,kitti,cross,ablation,deviations,throughput]

Parts:
- ``sim``: the shipped checkpoint (or ``--checkpoint``) on world seeds it never saw (7, 8, and the demo
  world 0), multi-session and single-session protocols, Scan Context descriptors.
- ``kitti``: KITTI BEV 05 and 06 (keynodes every 5 m, single-session protocol: the two sequences are
  different places), P-GAT trained on one and tested on the other, per BEV base encoder.
- ``cross``: P-GAT trained on simulated BEV descriptors only, tested on KITTI 05 and 06.
- ``ablation``: short trainings on the simulated training worlds, tested on the held-out worlds:
  positional encoding off, intra only, inter only, both; subgraph travel 50 / 100 / 200 m.
- ``deviations``: short trainings on the simulated training worlds, tested on the held-out worlds: the
  ``pgat-slam train`` recipe, and the recipe with one of its departures from the paper's training settings
  reverted (positive rate, learning rate, batch size, negative distance, loss balancing).
- ``throughput``: training and inference pairs/s of the small model, peak RSS.
Every training here is short (``--epochs`` x ``--pairs`` pairs, sized for a CPU) and says so in
the results. Results: ``benchmarks/results/place_recognition.{json,md}``. KITTI parts are skipped with a
message when ``../shared/data`` is absent.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np
import torch

from pgat_slam.place.bev_encoders import BEV_CNN_CHECKPOINT
from pgat_slam.place.descriptors import DescriptorConfig, make_encoder
from pgat_slam.learning.bev import kitti_keynodes, simulated_bev_dataset
from pgat_slam.learning.evaluation import EvalConfig, evaluate_sequences, report_dict
from pgat_slam.learning.keynode_data import KeynodeSequence
from pgat_slam.learning.settings import DEFAULT_TRAIN_WORLDS, LearningConfig, set_options
from pgat_slam.learning.sim_keynodes import simulated_sessions
from pgat_slam.learning.subgraphs import PairSampler, SubgraphIndex, collate
from pgat_slam.place.model import PGAT, PGATConfig, load_checkpoint
from pgat_slam.place.pgat_detector import DEFAULT_CHECKPOINT
from pipelines.train import default_cache_dir, model_preset, train_command

ROOT = Path(__file__).resolve().parents[1]
KITTI = ROOT / "../shared/data/real/kitti_bev"
RESULTS = ROOT / "benchmarks" / "results"
HELD_OUT = (7, 8)


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def row(name: str, report: dict, **extra) -> dict:
    return {"setting": name, "base_ar1": report["base"]["ar1"], "base_ar1_percent": report["base"]["ar1_percent"],
            "pgat_ar1": report["pgat"]["ar1"], "pgat_ar1_percent": report["pgat"]["ar1_percent"],
            "queries": report["base"]["num_queries"], **extra}  # fmt: skip


def evaluate(model: PGAT, seqs: list[KeynodeSequence], protocol: str, window: float) -> dict:
    return report_dict(evaluate_sequences(model, seqs, protocol, EvalConfig(max_travel=window, device="cpu")))


def short_train(work: Path, name: str, seqs: list[KeynodeSequence], args, encoder: str, window: float = 100.0,
                model: PGATConfig | None = None, one_run: bool = False, **train: object) -> tuple[PGAT, dict]:
    """A short training with the `pgat-slam train` recipe; ``one_run``: a single run, no cross-run pairs and
    no validation split; ``train``: other TrainConfig fields to set."""
    out = work / f"{name}.pt"
    t0 = time.perf_counter()
    settings = LearningConfig()
    settings.data.encoder = encoder
    options = {"epochs": args.epochs, "pairs_per_epoch": args.pairs, "max_travel": window, "device": "cpu",
               "balanced_loss": args.balanced_loss, "threads": args.threads, "seed": args.seed}
    options |= {"cross_run": False, "val_fraction": 0.0, "selection": "last"} if one_run else {}
    set_options(settings.train, "train", **(options | train))
    history = train_command(out, settings, sequences=seqs, model=model, progress=False, overwrite=True)
    model, _ = load_checkpoint(out)
    info = {"train_s": round(time.perf_counter() - t0, 1), "train_pairs": args.epochs * args.pairs,
            "final_val_loss": history.val_loss[-1]}  # fmt: skip
    return model, info


def sim_sequences(seeds, sessions, variants, encoder: str = "scancontext") -> list[KeynodeSequence]:
    enc = make_encoder(DescriptorConfig(encoder=encoder))
    return simulated_sessions(list(seeds), list(sessions), list(variants), enc, cache_dir=default_cache_dir(), progress=False)


def part_sim(args, results: dict) -> None:
    ckpt = Path(args.checkpoint)
    model, meta = load_checkpoint(ckpt)
    window = meta["train_config"]["max_travel"]
    rows = []
    for label, seeds in (("held-out worlds 7, 8", HELD_OUT), ("demo world 0", (0,))):
        seqs = sim_sequences(seeds, range(3), range(2))  # 3 sessions x 2 route variants per world
        for protocol in ("multi-session", "single-session"):
            t0 = time.perf_counter()
            rows.append(row(f"{label}, {protocol}", evaluate(model, seqs, protocol, window), eval_s=round(time.perf_counter() - t0, 1)))
            log(f"sim {rows[-1]}")
    results["sim"] = {"checkpoint": str(ckpt.relative_to(ROOT) if ckpt.is_relative_to(ROOT) else ckpt), "window_m": window,
                      "data": "SimulationConfig() worlds, sessions 0-2 x route variants 0-1, keynodes every 10 m with drift",
                      "rows": rows}  # fmt: skip


BEV_CNN_WEIGHTS: Path | None = BEV_CNN_CHECKPOINT  # set by --bev-cnn


def bev_encoders() -> list[str]:
    return ["bev-polar"] + (["bev-cnn"] if BEV_CNN_WEIGHTS is not None and BEV_CNN_WEIGHTS.is_file() else [])


def bev_encoder(name: str):
    return make_encoder(DescriptorConfig(encoder=name, checkpoint=str(BEV_CNN_WEIGHTS) if name == "bev-cnn" else None))


def kitti_sequences(encoder: str) -> dict[str, KeynodeSequence]:
    enc = bev_encoder(encoder)
    return {s: kitti_keynodes(KITTI / s, enc, spacing_m=5.0) for s in ("05", "06")}


def part_kitti(args, results: dict, work: Path) -> None:
    rows = []
    for encoder in bev_encoders():
        seqs = kitti_sequences(encoder)
        for train_on, test_on in (("05", "06"), ("06", "05")):
            model, info = short_train(work, f"kitti{train_on}-{encoder}", [seqs[train_on]], args, encoder,
                                      one_run=True)  # fmt: skip
            rep = evaluate(model, [seqs[test_on]], "single-session", 100.0)
            rows.append(row(f"{encoder}: train {train_on}, test {test_on}", rep, **info))
            log(f"kitti {rows[-1]}")
    results["kitti"] = {"protocol": "single-session (revisits >= 100 m of travel behind), keynodes every 5 m, window 100 m",
                        "rows": rows}  # fmt: skip


def part_cross(args, results: dict, work: Path) -> None:
    sessions = simulated_bev_dataset([1, 2, 3], [0, 1], 4.0, cache_dir=default_cache_dir() / "bev")
    rows = []
    for encoder in bev_encoders():
        enc = bev_encoder(encoder)
        sim = [KeynodeSequence(name, pos, enc.encode_images(img), run_id=name) for name, img, pos in sessions]
        model, info = short_train(work, f"sim-{encoder}", sim, args, encoder)
        seqs = kitti_sequences(encoder)
        for test_on in ("05", "06"):
            rows.append(row(f"{encoder}: train sim, test {test_on}", evaluate(model, [seqs[test_on]], "single-session", 100.0), **info))
            log(f"cross {rows[-1]}")
    results["cross_domain"] = {"train": "simulated worlds 1-3 x sessions 0-1, BEV every 4 m, no drift", "rows": rows}


def part_ablation(args, results: dict, work: Path) -> None:
    train = sim_sequences(DEFAULT_TRAIN_WORLDS, range(3), range(2))
    dim = train[0].descriptor_dim
    test = sim_sequences(HELD_OUT, range(3), range(2))
    settings = [
        ("both attentions, 100 m", {}, 100.0),
        ("no positional encoding", {"use_positional_encoding": False}, 100.0),
        ("intra only", {"use_inter": False}, 100.0),
        ("inter only", {"use_intra": False}, 100.0),
        ("travel 50 m", {}, 50.0),
        ("travel 200 m", {}, 200.0),
    ]
    rows = []
    for name, overrides, window in settings:
        model, info = short_train(work, "ablation-" + name.replace(" ", "_").replace(",", ""), train, args, "scancontext",
                                  window, model=model_preset("small", dim).model_copy(update=overrides))  # fmt: skip
        for protocol in ("multi-session", "single-session"):
            rows.append(row(f"{name}, {protocol}", evaluate(model, test, protocol, window), **info))
            log(f"ablation {rows[-1]}")
    results["ablation"] = {"train": "worlds 1-6 x sessions 0-2 x variants 0-1 (scancontext)", "test": "worlds 7, 8", "rows": rows}


# The `pgat-slam train` recipe's departures from the paper's training settings (Section IV-C; the README's table of
# deviations), each measured by putting the paper's value (or, where the paper gives none, its reference code's) back
# into one otherwise unchanged short training.
DEVIATIONS: list[tuple[str, dict]] = [
    ("the recipe (positive rate 0.5, lr 5e-4, batch 128, negatives >= 25 m, balanced loss)", {}),
    ("paper: positive rate 0.3", {"positive_rate": 0.3}),
    ("paper: learning rate 1e-4", {"lr": 1e-4}),
    ("paper: batch size 256", {"batch_size": 256}),
    ("reference code: negatives >= 50 m", {"neg_radius": 50.0}),
    ("paper: plain BCE (no balancing)", {"balanced_loss": False}),
]


def part_deviations(args, results: dict, work: Path) -> None:
    """Each deviation from the paper's training settings reverted alone; the model of the last epoch (no selection:
    the residual head's AR@1 selection would hide a worse training behind the untrained model, which is the base)."""
    train = sim_sequences(DEFAULT_TRAIN_WORLDS, range(3), range(2))
    test = sim_sequences(HELD_OUT, range(3), range(2))
    rows = []
    for k, (name, overrides) in enumerate(DEVIATIONS):
        model, info = short_train(work, f"deviation-{k}", train, args, "scancontext", selection="last", **overrides)
        for protocol in ("multi-session", "single-session"):
            rows.append(row(f"{name}, {protocol}", evaluate(model, test, protocol, 100.0), **info))
            log(f"deviations {rows[-1]}")
    results["deviations"] = {"train": "worlds 1-6 x sessions 0-2 x variants 0-1 (scancontext), the last epoch",
                             "test": "worlds 7, 8", "seed": args.seed, "rows": rows}


def part_throughput(args, results: dict) -> None:
    seqs = sim_sequences(HELD_OUT, range(3), range(1))
    index = SubgraphIndex.build(seqs, 100.0)
    rng = np.random.default_rng(0)
    wa, wb = PairSampler(index, 10.0, 0.3, 100.0).sample(256, rng)
    a, b = collate(index, wa), collate(index, wb)
    out = {}
    for preset in ("small", "paper"):
        model = PGAT(PGATConfig.small() if preset == "small" else PGATConfig.paper())
        opt = torch.optim.Adam(model.parameters(), 1e-4)
        t0 = time.perf_counter()
        for _ in range(2):
            prob = model(a.pos, a.desc, a.mask, b.pos, b.desc, b.mask)["prob"]
            opt.zero_grad()
            prob.mean().backward()
            opt.step()
        train_rate = 2 * 256 / (time.perf_counter() - t0)
        model.eval()
        with torch.inference_mode():
            t0 = time.perf_counter()
            for _ in range(3):
                model(a.pos, a.desc, a.mask, b.pos, b.desc, b.mask)
            infer_rate = 3 * 256 / (time.perf_counter() - t0)
        out[preset] = {"train_pairs_per_s": round(train_rate, 1), "inference_pairs_per_s": round(infer_rate, 1)}
        log(f"throughput {preset}: {out[preset]}")
    out["subgraph_nodes_mean"] = round(float(np.mean(index.ends - index.starts)), 1)
    out["torch_threads"] = torch.get_num_threads()
    results["throughput"] = out


PART_KEYS = {"sim": "sim", "kitti": "kitti", "cross": "cross_domain", "ablation": "ablation", "deviations": "deviations",
             "throughput": "throughput"}
PART_KEYS_INV = {v: k for k, v in PART_KEYS.items()}


def markdown(results: dict) -> str:
    lines = ["# Place recognition: base descriptor vs P-GAT", "", f"Run: {results['started']}, {results['mode']}, "
             f"{results['epochs']} epochs x {results['pairs']} pairs per short training"
             f"{' (balanced loss)' if results.get('balanced_loss') else ' (paper loss)'}, {results['threads']} torch thread(s).", ""]  # fmt: skip
    if "note" in results:  # parts merged from several runs: each part's "run" line says how it was made
        lines[2] = f"Merged results: {results['note']}."
    for key, title in (("sim", "Held-out simulated worlds (shipped checkpoint, Scan Context)"), ("kitti", "KITTI BEV"),
                       ("cross_domain", "Cross-domain: trained on simulation only, tested on KITTI"), ("ablation", "Ablations (short trainings)"),
                       ("deviations", "Deviations from the paper's training settings, each reverted alone (short trainings)")):  # fmt: skip
        if key not in results:
            continue
        part = results[key]
        lines += [f"## {title}", ""] + [f"{k}: {v}" for k, v in part.items() if k != "rows"] + [""]
        lines += ["| setting | base AR@1 | base AR@1% | P-GAT AR@1 | P-GAT AR@1% | queries |", "|---|---|---|---|---|---|"]
        for r in part["rows"]:
            lines.append(f"| {r['setting']} | {r['base_ar1']:.1f} | {r['base_ar1_percent']:.1f} | {r['pgat_ar1']:.1f} | "
                         f"{r['pgat_ar1_percent']:.1f} | {r['queries']} |")  # fmt: skip
        lines.append("")
    if "throughput" in results:
        lines += ["## Throughput (CPU)", "", "```", json.dumps(results["throughput"], indent=2), "```", ""]
    lines += [f"Peak RSS: {results['peak_rss_mb']} MB. Skipped: {results['skipped'] or 'nothing'}.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny trainings, sim + throughput only")
    p.add_argument("--parts", default="sim,kitti,cross,ablation,throughput", help="comma-separated parts to run")
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="P-GAT checkpoint for the 'sim' part")
    p.add_argument("--bev-cnn", default=str(BEV_CNN_CHECKPOINT), help="bev-cnn weights (skipped when absent)")
    p.add_argument("--epochs", type=int, default=8, help="epochs per short training")
    p.add_argument("--pairs", type=int, default=1024, help="subgraph pairs per epoch in short trainings")
    p.add_argument("--balanced-loss", action=argparse.BooleanOptionalAction, default=True,
                   help="short trainings weigh positive and negative pairs equally (the shipped recipe; paper: off)")
    p.add_argument("--seed", type=int, default=0, help="training seed of the short trainings")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (1 is fastest for small batches)")
    p.add_argument("--work", default=None, help="folder for the short trainings' checkpoints (default: a temp folder)")
    p.add_argument("--out", default=str(RESULTS), help="results folder")
    p.add_argument("--fresh", action="store_true", help="do not keep the parts of an earlier results file")
    args = p.parse_args(argv)
    parts = args.parts.split(",")
    global BEV_CNN_WEIGHTS
    BEV_CNN_WEIGHTS = Path(args.bev_cnn)
    if args.quick:
        args.epochs, args.pairs = 2, 256
        parts = [x for x in parts if x in ("sim", "throughput")]
    torch.set_num_threads(args.threads)
    import tempfile

    work = Path(args.work or tempfile.mkdtemp(prefix="pgat-bench-"))
    results = {"started": time.strftime("%Y-%m-%d %H:%M"), "mode": "quick" if args.quick else "full", "epochs": args.epochs,
               "bev_cnn_weights": args.bev_cnn if Path(args.bev_cnn).is_file() else None,
               "pairs": args.pairs, "threads": args.threads, "balanced_loss": args.balanced_loss,
               "skipped": []}  # fmt: skip
    runners = {"sim": lambda: part_sim(args, results), "kitti": lambda: part_kitti(args, results, work),
               "cross": lambda: part_cross(args, results, work), "ablation": lambda: part_ablation(args, results, work),
               "deviations": lambda: part_deviations(args, results, work),
               "throughput": lambda: part_throughput(args, results)}  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "place_recognition_quick" if args.quick else "place_recognition"
    previous = out / f"{name}.json"
    if previous.is_file() and not args.fresh:  # keep the parts not re-run now, each with its own run line
        kept = {k: v for k, v in json.loads(previous.read_text()).items()
                if k in PART_KEYS.values() and PART_KEYS_INV[k] not in parts}  # fmt: skip
        for v in kept.values():
            v.setdefault("run", "an earlier run (see git history)")
        results |= kept
        if kept:
            results["note"] = f"parts {', '.join(kept)} kept from {previous.name} as it was; the others run {results['started']}"
    for part in parts:
        if part not in runners:
            raise SystemExit(f"unknown part {part!r}; choose from {', '.join(runners)}")
        if part in ("kitti", "cross") and not KITTI.is_dir():
            log(f"skipping {part}: {KITTI} is absent")
            results["skipped"].append(part)
            continue
        if part == "sim" and not Path(args.checkpoint).is_file():
            log(f"skipping sim: no checkpoint at {args.checkpoint}")
            results["skipped"].append(part)
            continue
        t0 = time.perf_counter()
        runners[part]()
        results.setdefault("seconds", {})[part] = round(time.perf_counter() - t0, 1)
        results["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
        results[PART_KEYS[part]]["run"] = {"started": results["started"], "epochs": args.epochs, "pairs": args.pairs,
                                           "balanced_loss": args.balanced_loss, "seconds": results["seconds"][part]}
        (out / f"{name}.json").write_text(json.dumps(results, indent=2))  # after every part: partial runs keep results
        (out / f"{name}.md").write_text(markdown(results))
    results["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(markdown(results))
    return results


if __name__ == "__main__":
    main()
