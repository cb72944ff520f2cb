"""``pgat-slam train``: build keynode sequences (simulated by default, or from files), train P-GAT, write outputs.

Outputs next to ``out`` (the checkpoint, e.g. ``model.pt``): ``model.png`` (loss curves, written by
``training.train`` after every epoch) and ``model.json`` (the command, the data it was trained on, the
configurations, the final losses and the wall time). All three are checked before any work (an existing
one is replaced only with ``overwrite`` and when pgat-slam wrote it, see ``pgat_slam.io.output_files``) and
written under their partial names (``model.partial.pt``, ``.png``, ``.json``) while training runs; they take
the real names only when training is complete, so an interrupted run leaves the last complete epoch in
``model.partial.pt`` (continue with ``--resume``) and the old ``model.pt`` as it was.

Simulated data (``LearningConfig.data``): worlds ``train_worlds`` x sessions ``0..sessions-1`` x route
variants ``0..variants-1`` of ``SimulationConfig()`` (2 km drives), keynodes every 10 m with odometry-like
drift (``pgat_slam.learning.sim_keynodes``), descriptors of ``data.encoder``. Keep some world seeds out of
training to evaluate on them (``pgat-slam eval`` defaults to worlds 7 and 8; the demo world is seed 0).
"""

from __future__ import annotations

import json
import os
import shlex
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from pgat_slam.place.descriptors import encoder_config, encoder_views, make_encoder
from pgat_slam.learning.keynode_data import KeynodeSequence, load_keynode_files
from pgat_slam.learning.sim_keynodes import SimKeynodeConfig, simulated_sessions
from pgat_slam.learning.settings import KITTI_VAL_COPIES, LearningConfig
from pgat_slam.learning.training import TrainingHistory, train
from pgat_slam.place.model import PGATConfig
from pgat_slam.io.output_files import JSON_KEY, Input, Output, claim_outputs, partial_file
from pgat_slam.io.poses import write_text_atomic
from pgat_slam.simulation import SimulationConfig

def default_cache_dir() -> Path:
    from pipelines.demo import default_cache

    return default_cache() / "keynodes"


def simulated_data(
    worlds: Sequence[int],
    sessions: int,
    variants: int,
    encoder: str = "scancontext",
    keynodes: SimKeynodeConfig | None = None,
    cache_dir: Path | None = None,
    base: SimulationConfig | None = None,
    progress: bool = True,
) -> list[KeynodeSequence]:
    """Keynode sequences of worlds x sessions 0..sessions-1 x variants 0..variants-1 (cached)."""
    if sessions < 1 or variants < 1 or not worlds:
        raise ValueError(f"need at least one world, session and variant, got {list(worlds)}, {sessions}, {variants}")
    enc = make_encoder(encoder_config(encoder))
    return simulated_sessions(
        list(worlds), range(sessions), range(variants), enc, keynodes, cache_dir or default_cache_dir(), base, progress
    )


def model_preset(preset: str, descriptor_dim: int, identity_init: bool = False, **head) -> PGATConfig:
    """The preset's configuration; ``head``: score_head, frame, correction_init, context (``ModelChoice``)."""
    if preset == "small":
        return PGATConfig.small(descriptor_dim=descriptor_dim, identity_init=identity_init, **head)
    if preset == "paper":
        return PGATConfig.paper(descriptor_dim=descriptor_dim, identity_init=identity_init, **head)
    raise ValueError(f"unknown preset {preset!r}; choose 'small' or 'paper'")


def checkpoint_outputs(out: Path) -> list[Path]:
    """The files ``train`` writes for checkpoint ``out``: itself, its loss curve and its provenance."""
    return [out, out.with_suffix(".png"), out.with_suffix(".json")]


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM during training; ``note`` says what was kept and where."""

    def __init__(self, note: str, signal_name: str = "SIGINT"):
        super().__init__(note)
        self.note, self.signal_name = note, signal_name


@contextmanager
def publishing_checkpoint(out: Path, overwrite: bool, inputs: Sequence[Input] = ()) -> Iterator[Path]:
    """Claim ``out`` and its companions (checked and locked, ``pgat_slam.io.output_files``), yield the partial
    checkpoint path to train into; when the block completes, the partial files take the real names."""
    out = Path(out)
    if out.suffix != ".pt":
        raise ValueError(f"checkpoint path must end in .pt, got {out}")
    names = ("--out", "--out (its loss curve)", "--out (its provenance)")
    kinds = ("checkpoint", "figure", "report")
    outputs = [Output(p, n, kind=k) for p, n, k in zip(checkpoint_outputs(out), names, kinds)]
    with claim_outputs(outputs, list(inputs), overwrite):
        partial = partial_file(out)
        try:
            yield partial
        except KeyboardInterrupt as e:
            kept = (f"the last complete epoch is in {partial} (continue with --resume {partial})"
                    if partial.exists() else "no epoch was complete")
            signal_name = getattr(e, "signal_name", None) or ("SIGTERM" if type(e).__name__ == "Terminated" else "SIGINT")
            raise TrainingInterrupted(f"{kept}; {out} was not changed", signal_name) from None
        for final in checkpoint_outputs(out):  # the checkpoint last: a complete .pt means complete companions
            if final != out and partial_file(final).exists():
                os.replace(partial_file(final), final)
        os.replace(partial, out)


def train_command(
    out: Path,
    settings: LearningConfig | None = None,
    data: list[Path] | None = None,
    model: PGATConfig | None = None,
    sequences: list[KeynodeSequence] | None = None,
    keynodes: SimKeynodeConfig | None = None,
    sim_base: SimulationConfig | None = None,
    cache_dir: Path | None = None,
    progress: bool = True,
    command: str | None = None,
    source: dict | None = None,
    overwrite: bool = False,
    inputs: Sequence[Input] = (),
) -> TrainingHistory:
    """Train P-GAT and write ``out`` (checkpoint), ``out.png`` (loss curve), ``out.json`` (provenance).

    ``settings``: the data, model and training settings (default: ``LearningConfig()``, the shipped
    checkpoint's recipe; ``settings.train.checkpoint`` is replaced by ``out``). Data: ``sequences`` if
    given, else the keynode files ``data`` (their descriptors were made by ``settings.data.encoder``),
    else simulated ``data.train_worlds`` x ``data.sessions`` x ``data.variants``. ``model``: a full model
    configuration instead of ``settings.model``'s preset. ``command`` is recorded in the JSON (default:
    this process's argv), ``source`` describes given ``sequences`` there. ``overwrite``: an existing ``out``
    (pgat-slam's) may be replaced; ``inputs``: further files the command reads. Returns the history.
    """
    settings = settings or LearningConfig()
    with publishing_checkpoint(Path(out), overwrite, _reads(settings, data, inputs)) as partial:
        return _train(Path(out), partial, settings, data, model, sequences, keynodes, sim_base, cache_dir, progress,
                      command, source)


def _reads(settings: LearningConfig, data: Sequence[Path] | None, inputs: Sequence[Input]) -> list[Input]:
    """What ``train`` reads, besides ``inputs``: keynode files, the checkpoints it resumes or starts from."""
    t = settings.train
    return [*inputs, *(Input(p, "--data") for p in data or ()), Input(t.resume, "--resume", resumable=True),
            Input(t.init_from, "--init-from")]


def _train(out: Path, partial: Path, settings: LearningConfig, data, model, sequences, keynodes, sim_base, cache_dir,
           progress, command, source) -> TrainingHistory:
    train_cfg = settings.train.model_copy(update={"checkpoint": partial})
    encoder, d = settings.data.encoder, settings.data
    if train_cfg.threads is not None:
        import torch

        torch.set_num_threads(train_cfg.threads)
    t0 = time.perf_counter()
    if sequences is not None:
        source = source or {"kind": "sequences"}
    elif data:
        sequences = load_keynode_files(data)
        source = {"kind": "files", "files": [str(p) for p in data]}
    else:
        keynodes = keynodes or SimKeynodeConfig()
        sequences = simulated_data(d.train_worlds, d.sessions, d.variants, encoder, keynodes, cache_dir, sim_base, progress)
        source = {
            "kind": "simulation",
            "worlds": list(d.train_worlds),
            "sessions": list(range(d.sessions)),
            "variants": list(range(d.variants)),
            "keynodes": keynodes.model_dump(mode="json"),
            "base_config": (sim_base or SimulationConfig()).model_dump(mode="json"),
        }
    data_seconds = time.perf_counter() - t0
    dim = sequences[0].descriptor_dim
    m = settings.model
    model_cfg = model or model_preset(m.preset, dim, m.identity_init, score_head=m.score_head, frame=m.frame,
                                      correction_init=m.correction_init, context=m.context, yaw_invariant=m.yaw_invariant,
                                      views=encoder_views(encoder))
    t1 = time.perf_counter()
    history = train(sequences, model_cfg, train_cfg, progress=progress, encoder=encoder)
    train_seconds = time.perf_counter() - t1
    from pgat_slam.place.model import PGAT, count_parameters

    info = {
        JSON_KEY: "pgat-slam",
        "command": command or shlex.join(sys.argv),
        "checkpoint": out.name,
        "encoder": encoder,
        "descriptor_dim": dim,
        "preset": "custom" if model is not None else settings.model.preset,
        "parameters": count_parameters(PGAT(model_cfg)),
        "data": source,
        "sequences": [{"name": s.name, "keynodes": len(s), "travel_m": round(float(s.travel()[-1]), 1)} for s in sequences],
        "model_config": model_cfg.model_dump(mode="json"),
        "train_config": train_cfg.model_copy(update={"checkpoint": out}).model_dump(mode="json"),
        "final_train_loss": history.train_loss[-1],
        "final_val_loss": history.val_loss[-1],
        "selection": history.selection.as_dict() if history.selection is not None else None,
        "data_seconds": round(data_seconds, 1),
        "train_seconds": round(train_seconds, 1),
        "recommended_window_m": train_cfg.max_travel,
    }
    write_text_atomic(partial_file(out.with_suffix(".json")), json.dumps(info, indent=2))
    return history


def kitti_train_command(out: Path, settings: LearningConfig, dirs: list[Path], encoder: str, copies: int,
                        progress: bool = True, simulation: bool = False, cache_dir: Path | None = None,
                        overwrite: bool = False, inputs: Sequence[Input] = ()) -> TrainingHistory:
    """Train on KITTI BEV folders, each drawn into ``copies`` augmented runs (``kitti_training_runs``).

    ``simulation``: also train on the simulated drives of ``settings.data`` (worlds x sessions x variants,
    descriptors of the same ``encoder``), listed after the KITTI runs, so that with ``val_split="run"`` the
    held-out runs are the last simulated ones: the selection is then measured on simulated worlds that
    training never saw, not on another keynode draw of the training drive.

    The copies of one drive share their frames, so pairs across them would be the same scans: training
    uses revisits within a run only (``train.cross_run`` off), the single-session case it is evaluated on.
    Validation (and AR@1 selection) holds out whole copies (``val_split="run"``): a run's tail rarely holds
    a revisit; its AR@1 is single-session only (``select_protocols``): across copies, multi-session would
    retrieve the same scans. Without simulation the held-out copies are ``KITTI_VAL_COPIES`` further draws
    per folder with the evaluation's keynodes (every 5 m, no drops or drift), after the ``copies`` augmented
    ones that training uses. A held-out copy is another keynode draw of a training drive, so its AR@1
    measures the fit to that drive, not generalisation; test on another sequence.
    """
    from pgat_slam.learning.bev import KittiAugmentConfig, kitti_training_runs
    from pgat_slam.learning.settings import set_options

    reads = _reads(settings, None, [*inputs, *(Input(d, "--kitti-bev") for d in dirs)])
    with publishing_checkpoint(Path(out), overwrite, reads) as partial:
        aug = KittiAugmentConfig(copies=copies, val_copies=0 if simulation else KITTI_VAL_COPIES)
        enc = make_encoder(encoder_config(encoder))
        runs = kitti_training_runs(list(dirs), enc, aug)
        settings = settings.model_copy(deep=True)
        set_options(settings.data, "data", encoder=encoder)
        set_options(settings.train, "train", cross_run=False, val_split="run", select_protocols="single-session",
                    calibrate_head=True)
        if aug.val_copies:  # hold out exactly the evaluation-like copies
            set_options(settings.train, "train", val_fraction=aug.val_copies * len(dirs) / len(runs))
        source = {"kind": "kitti-bev", "dirs": [str(d) for d in dirs], "augment": aug.model_dump(mode="json")}
        if simulation:
            d = settings.data
            runs += simulated_data(d.train_worlds, d.sessions, d.variants, encoder, cache_dir=cache_dir,
                                   progress=progress)
            source["simulation"] = {"worlds": list(d.train_worlds), "sessions": list(range(d.sessions)),
                                    "variants": list(range(d.variants))}
        return _train(Path(out), partial, settings, None, None, runs, None, None, cache_dir, progress, None, source)
