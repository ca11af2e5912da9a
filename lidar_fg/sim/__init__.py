"""Simulator: ray-cast multi-LiDAR scenes with moving actors, clocks, navigation sensors and ground truth.

>>> from lidar_fg.sim import simulate
>>> simulate("rooftop", out="data/rooftop", frames=300, seed=0)   # doctest: +SKIP

Scenarios: ``rooftop``, ``playground``, ``street`` (hand-built), ``randomised`` (everything drawn per
seed from the wide ranges of :class:`RandomisedConfig`) and ``city`` (a street grid with several references
and many targets, each with its own clock and ``truth/<target>/``). See ``docs/simulator.md`` (and ``docs/attacks.md``
for the attack injectors, :mod:`lidar_fg.attacks`). Frame stamps mark the START of each sweep (first ray);
per-point ``t`` is the time since that ray; truth ``t_true`` is the reference-clock time of the same instant.
"""

from lidar_fg.sim.core import simulate
from lidar_fg.sim.randomised import RandomisedConfig
from lidar_fg.sim.scenarios import SCENARIOS, LayoutConfig, ScenarioConfig, default_config

__all__ = ["SCENARIOS", "LayoutConfig", "RandomisedConfig", "ScenarioConfig", "default_config", "simulate"]
