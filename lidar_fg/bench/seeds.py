"""Which simulator seeds may be used for what: calibration discipline for every accuracy figure.

Seeds below :data:`FIRST_EVALUATION_SEED` are development seeds: the parameters were developed and fitted on
them (the constants below name theirs), and issue reports measured on seeds 101-108. Every accuracy figure
the project reports comes from evaluation seeds (:data:`FIRST_EVALUATION_SEED` and up), which no fit may use:
:func:`check_evaluation_seed` refuses the others, and ``scripts/calibrate_sync.py`` fits on
:data:`CALIBRATION_SEEDS` only.
"""

from __future__ import annotations

from lidar_fg.errors import ConfigError

#: the first seed of the evaluation range; every seed below it counts as seen during development
FIRST_EVALUATION_SEED = 1001

#: seeds the calibration scripts may fit on, by scenario
CALIBRATION_SEEDS: dict[str, tuple[int, ...]] = {
    "rooftop": (1, 2, 3),
    "playground": (1, 2, 3),
    "street": (1, 2, 3),
    "randomised": (1, 2, 3),
}

#: the calibrated constants of the code and the (scenario, seeds) they were fitted on; the comment beside each
#: constant in the code names the same seeds
FITTED: dict[str, dict[str, tuple[int, ...]]] = {
    "SyncConfig.map_inflation, SyncConfig.odom_inflation": {"rooftop": (1,)},
    "TimeSimilarityConfig.sigma_scale": {"rooftop": (1,)},
    "SmootherConfig.gnss_sigma_inflation": {"rooftop": (1, 3)},
    "OnlineConfig.seed_clock_sigma": {"street": (1,)},
    "IntegrityConfig.pose_time (off)": {"rooftop": (1,)},
    "the defaults of the three hand-built scenarios (benchmarks sync.*, similarity.*, integrity.*)": {
        "rooftop": (0, 1, 2), "playground": (1, 2), "street": (1, 2)},
}


def evaluation_seeds(n: int, first: int = FIRST_EVALUATION_SEED) -> tuple[int, ...]:
    """The first ``n`` evaluation seeds."""
    if n < 1:
        raise ConfigError(f"need at least one seed, got {n}")
    return tuple(range(first, first + n))


def fitted_on(scenario: str, seed: int) -> list[str]:
    """The calibrated constants that were fitted on ``seed`` of ``scenario``."""
    return [name for name, by in FITTED.items() if seed in by.get(scenario, ())]


def check_evaluation_seed(scenario: str, seed: int) -> None:
    """Raise :class:`ConfigError` for a seed an accuracy figure must not come from (fitted or development)."""
    used = fitted_on(scenario, seed)
    if used:
        raise ConfigError(f"{scenario} seed {seed} was used to fit {'; '.join(used)}: not an evaluation seed")
    if seed < FIRST_EVALUATION_SEED:
        raise ConfigError(f"{scenario} seed {seed} is a development seed (< {FIRST_EVALUATION_SEED}): "
                          "accuracy figures come from evaluation seeds only")


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"10"`` (a number below :data:`FIRST_EVALUATION_SEED`: the first 10 evaluation seeds), ``"1001"``,
    ``"1001,1005"`` or ``"1001-1010"``."""
    text = text.strip()
    try:
        if "," not in text and "-" not in text and int(text) < FIRST_EVALUATION_SEED:
            return evaluation_seeds(int(text))
        seeds: list[int] = []
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            seeds.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
    except ValueError:
        raise ConfigError(f"--seeds: expected N, 'A,B,...' or 'A-B', got {text!r}") from None
    if not seeds:
        raise ConfigError(f"--seeds {text!r} names no seed (a range A-B needs A <= B)")
    return tuple(dict.fromkeys(seeds))
