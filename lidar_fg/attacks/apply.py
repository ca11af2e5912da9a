"""Attack injectors: spoof the (first) target scanner of any dataset folder, simulated or real.

>>> from lidar_fg.attacks import apply_attacks, attack_dataset
>>> attack_dataset("data/rooftop", "data/rooftop_tree", ["tree:start=20,end=40"], seed=0)   # doctest: +SKIP

Every attack touches target frames ``start <= k < end`` (0-based index in stamp order; defaults
``N//3`` and ``2N//3``) and never the reference. Attacks are applied in the order given, each to the
dataset as the previous ones left it, deterministically from ``seed``. Ground truth goes to
``truth/attack_frames.csv``, ``truth/attacks.json``, ``truth/attack_labels/<target>/<stamp_ns>.npz`` and
the ``attack`` column of ``truth/frames.csv``. See ``docs/attacks.md`` for the kinds and parameters.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from lidar_fg.attacks.context import AttackContext, AttackPlan
from lidar_fg.attacks.registry import KINDS
from lidar_fg.attacks.spec import AttackSpec, check_attacks
from lidar_fg.errors import InputError
from lidar_fg.io.paths import MARKER, prepare_output

log = logging.getLogger(__name__)


def plan_attacks(root: str | Path, attacks: Iterable[str | Mapping]) -> list[dict]:
    """Validate ``attacks`` against a dataset folder without writing: the resolved parameters known before
    the points are read (frame range, tree position, removal actor, replay sources, ...)."""
    ctx = AttackContext(Path(root))
    return [p.info | {"kind": p.spec.kind, "start": p.start, "end": p.end}
            for p in _plan_all(check_attacks(attacks), ctx)]


def _plan(spec: AttackSpec, ctx: AttackContext, stamps_ns: list[int], index: int) -> AttackPlan:
    """Check the attack against the dataset (as the earlier attacks will leave it: ``stamps_ns``) before
    anything is written; resolve what does not depend on the frames' points."""
    start, end = spec.frame_range(ctx.N)
    planner = KINDS[spec.kind].plan
    info = {} if planner is None else planner(spec, ctx, stamps_ns, start, end)
    return AttackPlan(spec, start, end, index, info)


def _plan_all(specs: list[AttackSpec], ctx: AttackContext) -> list[AttackPlan]:
    if specs and (ctx.truth_dir / ctx.name / "frames.csv").is_file():
        raise InputError(f"attacks need a single-target dataset: this one has truth per target (truth/{ctx.name}/, "
                         "a simulated city), which an attack on the first target would leave stale", ctx.root)
    stamps = list(ctx.stamps_ns)
    n0 = ctx.n_existing_attacks()
    return [_plan(s, ctx, stamps, n0 + i) for i, s in enumerate(specs)]


def apply_attacks(root: str | Path, attacks: Iterable[str | Mapping], seed: int = 0,
                  progress: bool = False) -> list[dict]:
    """Inject ``attacks`` (spec strings or dicts) in place into the first target of the dataset folder
    ``root``, in the order given; returns the resolved specs appended to ``truth/attacks.json``.

    Everything that can be checked is checked before the first file is written. With no attacks, only
    ``truth/attack_frames.csv`` is (re)written (one ``none`` row per target frame unless attacked before).
    """
    from tqdm import tqdm

    ctx = AttackContext(Path(root))
    specs = check_attacks(attacks)
    plans = _plan_all(specs, ctx)
    resolved = []
    for pl in plans:
        rng = np.random.default_rng([int(seed), pl.index])

        def each(it: Iterable[int], pl: AttackPlan = pl) -> Iterable[int]:
            it = list(it)
            return tqdm(it, desc=f"attack {pl.spec.kind}", unit="frame", disable=not progress, total=len(it))

        KINDS[pl.spec.kind].apply(pl, ctx, rng, each)
        resolved.append({"kind": pl.spec.kind, "spec": pl.spec.text, **{k: v for k, v in pl.spec.params.items()},
                         "start": pl.start, "end": pl.end, "target": ctx.name, "seed": int(seed),
                         "stream": pl.index, **pl.info})
    ctx.write_truth(resolved)
    for r in resolved:  # an attack that changed no point of its frames cannot be detected: say so
        changed = ctx.n_removed if r["kind"] == "removal" else ctx.n_injected
        if r["kind"] in ("tree", "fake_object", "removal") and not changed[r["start"] : r["end"]].any():
            log.warning("attack %s on %s: no point %s in frames %d-%d (outside the target's view?)", r["spec"],
                        ctx.name, "removed" if r["kind"] == "removal" else "injected", r["start"], r["end"] - 1)
    return resolved


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def attack_dataset(src: str | Path, dst: str | Path, attacks: Iterable[str | Mapping], seed: int = 0,
                   overwrite: bool = False, progress: bool = False) -> Path:
    """Copy the dataset folder ``src`` to ``dst`` and :func:`apply_attacks` there; returns ``dst``.

    Frame files and per-point labels are hard-linked when the file system allows (attacked files are
    replaced, never written into, so ``src`` stays intact); everything else is copied. ``src`` is checked
    (specs against the dataset) before anything is created; ``dst`` is removed again if injection fails.
    """
    src, dst = Path(src), Path(dst)
    attacks = list(attacks)
    plan_attacks(src, attacks)
    prepare_output(dst, "attack", sources=(src,), overwrite=overwrite)

    def copy_fn(a: str, b: str) -> None:
        parts = Path(a).relative_to(src).parts
        if (len(parts) >= 3 and parts[-2] == "frames") or (parts[:2] == ("truth", "labels")):
            _link_or_copy(a, b)
        else:
            shutil.copy2(a, b)

    shutil.copytree(src, dst, copy_function=copy_fn, dirs_exist_ok=True, ignore=shutil.ignore_patterns(MARKER))
    try:
        apply_attacks(dst, attacks, seed=seed, progress=progress)
    except BaseException:
        shutil.rmtree(dst, ignore_errors=True)
        raise
    return dst
