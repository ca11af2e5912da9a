"""Options on the hand-built scenarios (issue 12): ``--set KEY=VALUE`` overrides, ``--config FILE``, and
``vary_sensors`` (the seed's scanners, clock and nav sigmas drawn as ``randomised`` draws them, the layout kept)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lidar_fg.cli import main
from lidar_fg.errors import ConfigError
from lidar_fg.sim import RandomisedConfig, default_config
from lidar_fg.sim.core import build_world


def test_overrides_reach_nested_configs_with_json_values():
    cfg = default_config("street").with_overrides(
        ["target.model=vlp16", "clock.drift_ppm=[-100, 100]", "write_intensity=false", "randomised.actors=[3,5]"])
    assert cfg.target.model == "vlp16" and cfg.clock.drift_ppm == (-100.0, 100.0) and cfg.write_intensity is False
    assert isinstance(cfg.randomised, RandomisedConfig) and cfg.randomised.actors == (3, 5)
    assert cfg.reference == default_config("street").reference  # untouched
    with pytest.raises(ConfigError, match="unknown key"):
        default_config("street").with_overrides(["target.modle=vlp16"])
    with pytest.raises(ConfigError, match="unknown option 'vlp99'"):
        default_config("street").with_overrides(["target.model=vlp99"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        default_config("street").with_overrides(["target.model"])


def test_vary_sensors_draws_sensors_and_keeps_the_layout():
    seeds = range(1001, 1006)
    plain = [build_world("street", 5, s) for s in seeds]
    varied = [build_world("street", 5, s, default_config("street").replace(vary_sensors=True)) for s in seeds]
    for p, v in zip(plain, varied, strict=True):
        assert v.scenario.static.n_triangles == p.scenario.static.n_triangles  # same layout draws
        assert [a.kind for a in v.scenario.actors] == [a.kind for a in p.scenario.actors]
        np.testing.assert_array_equal(v.scenario.T_local_reference, p.scenario.T_local_reference)
        assert v.cfg.clock.drift_ppm == RandomisedConfig().drift_ppm
    pairs = {(v.cfg.reference.model, v.cfg.target.model) for v in varied}
    assert len(pairs) > 1 and pairs != {("vlp32c", "avia")}  # drawn per seed, not the street's pair


def test_cli_simulate_set_and_config(tmp_path):
    out = tmp_path / "ds"
    assert main(["simulate", "playground", "--frames", "2", "--seed", "1001", "--out", str(out), "--quiet",
                 "--set", "target.model=vlp16", "--set", "target.rate_hz=20"]) == 0
    sim = json.loads((out / "dataset.json").read_text())["simulation"]
    assert sim["target"]["model"] == "vlp16" and sim["target"]["rate_hz"] == 20
    cfg_file = tmp_path / "sim.json"
    cfg_file.write_text(json.dumps({**default_config("playground").to_dict(), "reference": {"model": "os1_64"}}))
    assert main(["simulate", "playground", "--frames", "2", "--seed", "1001", "--out", str(tmp_path / "ds2"),
                 "--quiet", "--config", str(cfg_file)]) == 0
    assert json.loads((tmp_path / "ds2" / "dataset.json").read_text())["simulation"]["reference"]["model"] == "os1_64"
    assert main(["simulate", "playground", "--frames", "2", "--out", str(tmp_path / "ds3"), "--set", "nope=1"]) == 3


def test_set_of_a_field_drawn_per_seed_is_refused(tmp_path, capsys):
    assert main(["simulate", "randomised", "--frames", "2", "--out", str(tmp_path / "a"),
                 "--set", "target.model=vlp16"]) == 3
    assert "drawn per seed here" in capsys.readouterr().err
    assert main(["simulate", "street", "--vary-sensors", "--frames", "2", "--out", str(tmp_path / "b"),
                 "--set", "clock.drift_ppm=[0,1]"]) == 3
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
