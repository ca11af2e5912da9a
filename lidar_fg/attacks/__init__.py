"""Attack injectors: spoof the (first) target scanner of any dataset folder, simulated or a real recording.

>>> from lidar_fg.attacks import attack_dataset
>>> attack_dataset("data/rooftop", "data/rooftop_tree", ["tree:start=20,end=40"], seed=0)   # doctest: +SKIP

Modules: ``spec`` (syntax, parameters, validation), ``context`` (the dataset being edited and its truth),
``points`` (shared point helpers), one module per kind (``tree``, ``fake_object``, ``removal``, ``replay``
for replay/delay/freeze, ``drift``, ``relocate``), ``registry`` (kind -> parameters, planner, applier) and
``apply`` (plan_attacks, apply_attacks, attack_dataset); ``placement`` chooses positions on real scenes.
See ``docs/attacks.md``.
"""

from lidar_fg.attacks.apply import apply_attacks, attack_dataset, plan_attacks
from lidar_fg.attacks.context import ATTACK_LABEL
from lidar_fg.attacks.spec import (
    ATTACK_KINDS,
    OBJECT_SIZES,
    PARAMETERS,
    AttackSpec,
    Param,
    check_attacks,
    parse_attack_spec,
)
from lidar_fg.attacks.tree import tree_cloud

__all__ = ["ATTACK_KINDS", "ATTACK_LABEL", "OBJECT_SIZES", "PARAMETERS", "AttackSpec", "Param", "apply_attacks",
           "attack_dataset", "check_attacks", "parse_attack_spec", "plan_attacks", "tree_cloud"]
