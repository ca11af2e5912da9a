"""Calibration folds for recordings too short to calibrate their own nulls (1-frame datasets of a real rig):
the nulls that judge a case are fitted (:func:`~lidar_fg.integrity.detect.calibrate`) on clean frames of
*other* scenes or targets only, then every case of the fold is decided by ``detect(..., calibration=...)``.
Method and measured results: ``docs/integrity_real.md``.

    folds = calibration_folds(cases, PRIMARY_SCHEME)
    evidence = {c.name: gather_evidence(sync_case(c, cfg)[1], cfg.integrity)[0] for c in cases if c.kind == "none"}
    fitted = fit_folds(folds, evidence, cfg.integrity)        # fold -> (clean cases used, Calibration)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lidar_fg.integrity.config import DetectConfig, IntegrityConfig
from lidar_fg.integrity.detect import Calibration, calibrate
from lidar_fg.integrity.spatial import FrameEvidence
from lidar_fg.io.dataset import Dataset, load_dataset
from lidar_fg.sync import SyncRun, synchronise

SINGLE_FRAME_TESTS = ("global_chi2", "free_space", "missing_return")  # the tests that can run on one frame
SCHEMES = ("pooled", "per_family")
PRIMARY_SCHEME = "per_family"  # decided from the measured nulls and clean verdicts, docs/integrity_real.md


@dataclass
class Case:
    """One 1-frame dataset of a rig's scene and target: clean (``kind`` ``none``) or with one attack
    (``spec``; ``visibility``, ``n_injected``, ``ground_error_m``: how it was placed)."""

    scene: str
    target: str
    kind: str  # "none" | "tree" | "fake_object"
    path: Path
    spec: dict | None = None
    visibility: float = float("nan")
    n_injected: int = 0
    ground_error_m: float = float("nan")
    family: str = "real_world"

    @property
    def name(self) -> str:
        if self.spec is None:
            return f"{self.scene}/{self.target}/clean"
        return f"{self.scene}/{self.target}/{self.kind}@{self.spec['distance']:g}m,{self.spec['bearing']:g}deg"


def single_frame_config(cheap_reference: bool = False) -> DetectConfig:
    """``DetectConfig`` with the single-frame test family. ``cheap_reference``: no ground planes / gap filling
    in the reference model (3 s of the 4 s it takes; tests of the road scenes only: their evidence does not
    change without them, the hesai scene's does, its QTs see ground near the rig that only the planes explain)."""
    cfg = DetectConfig()
    cfg.integrity.tests = SINGLE_FRAME_TESTS
    if cheap_reference:
        cfg.sync.pipeline.clean.max_planes = 0
    return cfg


def sync_case(case: Case, cfg: DetectConfig) -> tuple[Dataset, SyncRun]:
    """The case's dataset and its ``synchronise`` run (factor-graph sync, ``cfg.mode``)."""
    ds = load_dataset(case.path)
    return ds, synchronise(ds, mode=cfg.mode, method="fg", cfg=cfg.sync)


def calibration_folds(cases: list[Case], scheme: str) -> dict[str, tuple[list[str], list[str]]]:
    """Fold -> (the cases it judges, the clean cases its nulls are fitted on); no case judges itself.

    * ``pooled``: one fold per scene (leave-one-scene-out over all scenes of all families);
    * ``per_family``: leave-one-scene-out within a family of several scenes; a family of one scene (hesai)
      is split by target (leave-one-target-out, the other targets of that scene only)."""
    if scheme not in SCHEMES:
        raise ValueError(f"unknown calibration scheme {scheme!r} (one of {SCHEMES})")
    clean = [c for c in cases if c.kind == "none"]
    scenes_of = {f: {c.scene for c in cases if c.family == f} for f in {c.family for c in cases}}

    def fold(c: Case) -> str:
        if scheme == "per_family" and len(scenes_of[c.family]) == 1:
            return f"{c.scene}/{c.target}"
        return c.scene

    def same_pool(c: Case, ref: Case) -> bool:
        return scheme == "pooled" or c.family == ref.family

    out: dict[str, tuple[list[str], list[str]]] = {}
    for c in cases:
        k = fold(c)
        if k not in out:
            out[k] = ([], [o.name for o in clean if fold(o) != k and same_pool(o, c)])
        out[k][0].append(c.name)
    return out


def fit_folds(folds: dict[str, tuple[list[str], list[str]]], evidence: dict[str, FrameEvidence],
              cfg: IntegrityConfig) -> dict[str, tuple[list[str], Calibration]]:
    """Per fold (in ``folds`` order): the clean cases of its pool that have ``evidence`` (case name -> the
    frame's evidence) and the calibration fitted on them."""
    out = {}
    for k, (_, pool) in folds.items():
        used = [n for n in pool if n in evidence]
        out[k] = (used, calibrate([evidence[n] for n in used], None, cfg))
    return out


def fold_of(folds: dict[str, tuple[list[str], list[str]]]) -> dict[str, str]:
    """Case name -> the fold that judges it."""
    return {n: k for k, (judged, _) in folds.items() for n in judged}
