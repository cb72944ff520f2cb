"""Typed settings of the learning side, one source of truth for ``pgat-slam train`` / ``eval``, their
``--config`` files and the library functions: :class:`TrainConfig`, :class:`EvalConfig`, and
:class:`LearningConfig`, which groups them with the data and model choices. Plain pydantic: importing
this module loads no torch.

A ``--config`` YAML for ``train`` / ``eval`` holds any subset of the sections ``data``, ``model``,
``train`` and ``eval``; unknown keys are rejected by name, as for the pipeline's configuration.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

DEFAULT_TRAIN_WORLDS = (1, 2, 3, 4, 5, 6)
DEFAULT_EVAL_WORLDS = (7, 8)  # never seen by the shipped checkpoint; the demo world is seed 0

# The encoder of the KITTI BEV route (`pgat-slam train --kitti-bev` without --encoder): bev-fourier matches a
# place seen from another lane, which bev-polar does not (README, KITTI tables: base AR@1 76.0 / 54.4 on 05 / 06
# against 53.1 / 48.8); its lateral views (bev-fourier-views) let P-GAT meet a road driven the other way two
# lanes across (README, "Lateral views").
KITTI_ENCODER = "bev-fourier-views"
# Held-out copies per folder of the KITTI BEV route without simulation, drawn with the evaluation's keynodes
# (every 5 m, no drops or drift): the selection then scores models on the protocol they are tested with.
KITTI_VAL_COPIES = 2


class TrainConfig(BaseModel):
    """How to train P-GAT. The defaults are the ``pgat-slam train`` recipe; the shipped checkpoint was made in
    two stages (50 cosine-head epochs, then a residual-head warm start validated on a held-out world: README,
    "The shipped checkpoint"). The paper's values are given where they differ (where it gives none, its
    reference code's)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    seed: int = Field(0, description="seed of pair sampling, augmentation and initialisation")
    epochs: int = Field(30, ge=1, description="number of epochs")
    pairs_per_epoch: int = Field(2048, ge=1, description="subgraph pairs sampled per epoch (the paper gives none)")
    batch_size: int = Field(128, ge=1, description="subgraph pairs per step (paper: 256)")
    lr: float = Field(5e-4, gt=0, description="Adam learning rate, no decay (paper: 1e-4)")
    pos_radius: float = Field(10.0, gt=0, description="metres; keynode pairs closer are positives (the paper gives none; its reference code: 10)")
    neg_radius: float = Field(25.0, gt=0, description="metres; pairs at least this far are negatives (the evaluation radius; the paper gives none, its reference code: 50)")
    max_travel: float = Field(100.0, gt=0, description="metres of travel per subgraph (the live detector's window_m; paper: 200)")
    max_nodes: int | None = Field(None, ge=1, description="cap on keynodes per subgraph (dense keynodes)")
    positive_rate: float = Field(0.5, ge=0, le=1, description="share of pairs forced to hold a positive (paper: 0.3)")
    balanced_loss: bool = Field(True, description="weigh positives and negatives equally in the BCE (paper: no)")
    hard_negative_rate: float = Field(
        0.0, ge=0, le=1, description="share of pairs that are look-alike places >= neg_radius apart (paper: 0)"
    )
    same_run_gap_m: float = Field(100.0, ge=0, description="metres of travel between two subgraphs of one run")
    cross_run: bool = Field(True, description="pair subgraphs of different runs")
    same_run: bool = Field(True, description="pair subgraphs of one run (revisits)")
    yaw_augmentation: bool = Field(True, description="rotate each subgraph by a random yaw about z")
    val_fraction: float = Field(0.2, ge=0, lt=1, description="share held out for validation (0 = none)")
    val_split: Literal["auto", "time", "run"] = Field(
        "auto", description="hold out each run's tail (time), or whole runs (run: the last val_fraction of them); auto: "
        "run where there are at least 5 runs (several then remain to pair), else time. A run's tail rarely holds a "
        "revisit 100 m behind, so with time the AR@1 selection sees multi-session only (README, P-GAT section)")
    val_pairs: int = Field(512, ge=1, description="fixed validation pairs evaluated after each epoch")
    selection: Literal["ar1", "last"] = Field(
        "ar1", description="ar1: keep the model (untrained one included) with the best validation AR@1; last: the last epoch"
    )
    feature_loss: float = Field(
        1.0, ge=0, description="residual head: weight of the paper's loss on P-GAT's own score 0.5 s_ij + 0.5, added to "
        "the head's loss (0 = the head's loss only: its gradient into the network is scaled by the correction weight, "
        "which starts at 0, and the final features collapse to one direction)")
    select_every: int = Field(5, ge=1, description="epochs between validation AR@1 measurements (and the last epoch)")
    select_protocols: Literal["all", "single-session"] = Field(
        "all", description="validation AR@1 of the selection: single-session and (worlds with 2+ held-out runs) "
        "multi-session, averaged; or single-session only (augmented copies of one drive share their scans)")
    correction_grid: list[float] = Field(
        [], description="residual head, selection ar1: at every measurement also score the model with its correction "
        "weight g set to each of these values (the base cosine's weight is about 10) and keep the best (model, g) on "
        "validation; [] = the learned g only")
    view_grid: list[float] = Field(
        [], description="residual head with views (multi-view encoders), selection ar1: at every measurement also "
        "score the model with its views weight u set to each of these values (0: the views' mean, the base; 1: their "
        "max) and keep the best on validation; [] = the learned u only")
    context_grid: list[float] = Field(
        [], description="residual head with aligned context (model.context L > 0), selection ar1: at every measurement "
        "also score the model with every context weight set to t / (2L + 1) for each t listed (t = 1: each pair's "
        "cosine becomes the mean over its 2L + 1 aligned pairs, SeqSLAM's sequence score), alone and with each "
        "view_grid value, and keep the best on validation; [] = the learned weights only")
    head_lr_scale: float = Field(
        20.0, gt=0, description="learning-rate factor of the residual head's weights (a, g, b, the context's and the views'), so g leaves 0 in a "
        "short run"
    )
    calibrate_head: bool = Field(
        False, description="residual head: before training, fit the base term's weight a and bias b to the training "
        "pairs' labels (logistic regression on their base cosines; the ranking stays the base's): encoders differ in "
        "cosine spread (bev-fourier's cosines crowd just below 1: docs/results/kitti_aligned_context.md), and the "
        "default start (a = 10, b = -5) suits a spread over [0, 1]"
    )
    init_from: Path | None = Field(
        None, description="start the attention layers from this checkpoint's weights (its frame must match; the head is new)"
    )
    init_other_frame: bool = Field(
        False, description="init_from may name a checkpoint of the other position frame (its positional MLP then "
        "sees other features and must re-learn them; an experiment, off: a mismatch is refused)"
    )
    select_windows: int = Field(8, ge=1, description="database subgraphs per query subgraph in the validation AR@1")
    device: str = Field("auto", description="'auto' (CUDA if available), 'cpu', 'cuda', 'cuda:1', ...")
    checkpoint: Path = Field(Path("runs/pgat/pgat.pt"), description="checkpoint written after every epoch")
    resume: Path | None = Field(None, description="checkpoint to continue from (same model config)")
    threads: int | None = Field(1, ge=1, description="torch CPU threads (None: torch's default; one thread "
                                    "keeps a shared CPU free of oversubscription: docs/results/pgat_latency.md)")


class EvalConfig(BaseModel):
    """How to evaluate place recognition."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    radius: float = Field(25.0, gt=0, description="metres; a retrieved keynode this close is correct (paper: 25)")
    max_travel: float = Field(200.0, gt=0, description="metres of travel per subgraph (as in training; `pgat-slam eval` uses "
                              "the checkpoint's unless this is set)")
    max_nodes: int | None = Field(None, ge=1, description="cap on keynodes per subgraph")
    candidates: Literal["shortlist", "all"] = Field("shortlist", description="database subgraphs compared")
    shortlist_nodes: int = Field(5, ge=1, description="base top-k database keynodes voting per query keynode")
    shortlist_windows: int = Field(16, ge=1, description="database subgraphs compared per query subgraph")
    batch_size: int = Field(128, ge=1, description="subgraph pairs per forward pass")
    n_max: int = Field(25, ge=1, description="recall curve AR@1..AR@n_max")
    revisit_gap_m: float = Field(100.0, ge=0, description="single-session: metres of travel a match lies behind")
    rounding: Literal["ceil", "round"] = Field("ceil", description="N of AR@1%: ceil(n/100) or round(n/100)")
    device: str = Field("auto", description="'auto' (CUDA if available), 'cpu', 'cuda', ...")


class DataConfig(BaseModel):
    """The simulated keynode data trained and evaluated on when no keynode files are given."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    train_worlds: list[int] = Field(list(DEFAULT_TRAIN_WORLDS), min_length=1, description="world seeds to train on")
    eval_worlds: list[int] = Field(list(DEFAULT_EVAL_WORLDS), min_length=1, description="world seeds to evaluate on")
    sessions: int = Field(3, ge=1, description="sessions per world (parked cars moved)")
    variants: int = Field(2, ge=1, description="route variants per world")
    encoder: str = Field("scancontext", description="registered encoder of the keynode descriptors")


class ModelChoice(BaseModel):
    """Which P-GAT to train (``pgat_slam.place.model.PGATConfig`` presets)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    preset: Literal["small", "paper"] = Field("small", description="small (CPU, 1.4 M parameters) or paper (~12 M)")
    identity_init: bool = Field(False, description="start the model at the base descriptor's scores")
    score_head: Literal["residual", "cosine"] = Field("residual", description="base cosine + learned correction, or the paper's")
    frame: Literal["relative", "principal_axis"] = Field("relative", description="yaw-invariant position features")
    yaw_invariant: bool = Field(True, description="false: the paper's position features, centred and scaled only "
                                "(a rotation of the odometry frame changes them; frame is then unused)")
    correction_init: float = Field(0.0, description="residual head: initial weight of P-GAT's correction (0 = the base)")
    context: int = Field(0, ge=0, le=16, description="residual head: aligned neighbours +-1..L the base term compares "
                         "along the subgraphs (pgat_slam.place.model.aligned_context; learned weights start at 0 = the base)")


class LearningConfig(BaseModel):
    """Everything ``pgat-slam train`` and ``pgat-slam eval`` read."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    data: DataConfig = Field(default_factory=DataConfig)
    model: ModelChoice = Field(default_factory=ModelChoice)
    train: TrainConfig = Field(default_factory=TrainConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)


def load_learning_config(path: Path | str | None = None) -> LearningConfig:
    """Defaults, updated by a YAML file of sections; errors name the key (``pgat_slam.config.ConfigError``)."""
    from pgat_slam.config import ConfigError, describe_error, read_sections

    data = read_sections(path)
    try:
        return LearningConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(describe_error(e)) from None


def set_options(section: BaseModel, where: str, **values) -> None:
    """Set the fields given (None: keep the current value) on the settings section named ``where``,
    checked by its types; a bad value raises ``ConfigError`` naming the key."""
    from pgat_slam.config import ConfigError, describe_error

    for name, value in values.items():
        if value is None:
            continue
        try:
            setattr(section, name, value)
        except ValidationError as e:
            raise ConfigError(describe_error(e).replace(f"'{name}'", f"'{where}.{name}'", 1)) from None
