"""PD gain scales (falldata.sim.pd) and the generation config's hash (falldata.sim.config)."""

from __future__ import annotations

import numpy as np
import pytest

from falldata.sim import factors
from falldata.sim.config import GenerateConfig
from falldata.sim.factors.external_force import ExternalForce
from falldata.sim.pd import NO_GAIN_SCALE, GainScale, PdCommand

pytestmark = pytest.mark.unit


def test_gain_scales_of_several_mismatches_multiply():
    scale = GainScale.of_mismatches([{"stiffness_scale": 2.0, "damping_scale": 0.5},
                                     {"stiffness_scale": 1.5, "damping_scale": 4.0}])
    assert (scale.stiffness, scale.damping) == (3.0, 2.0)
    assert GainScale.of_mismatches([]) == NO_GAIN_SCALE
    command = PdCommand(np.array([0.1, 0.2]), np.array([100.0, 50.0]), np.array([2.0, 1.0]))
    scaled = scale.apply(command)
    np.testing.assert_array_equal(scaled.target_rad, command.target_rad)
    np.testing.assert_array_equal(scaled.kp_nm_per_rad, [300.0, 150.0])
    np.testing.assert_array_equal(scaled.kd_nms_per_rad, [4.0, 2.0])
    assert NO_GAIN_SCALE.apply(command) is command


def test_every_factor_range_is_in_the_config_hash(monkeypatch):
    base = GenerateConfig()
    resolved = base.factor_configs()
    assert set(resolved) == set(factors.FACTOR_NAMES)
    assert resolved["external_force"]["forward_m_s"] == (-2.0, 2.0)        # the paper's push range
    assert resolved["sensor_noise"]["training_noise"] == base.training_noise
    before = base.config_hash()
    assert GenerateConfig().config_hash() == before                        # deterministic
    # A changed default range (no override in the config) changes the hash: an older
    # dataset cannot resume with it.
    changed = type(ExternalForce().config)(forward_m_s=(-3.0, 3.0))
    monkeypatch.setattr(ExternalForce.__init__, "__defaults__", (changed,))
    assert GenerateConfig().factor_configs()["external_force"]["forward_m_s"] == (-3.0, 3.0)
    assert GenerateConfig().config_hash() != before


def test_the_factor_table_is_written_in_the_same_order_whatever_the_hash_seed():
    """meta/falldata.json holds the table: it must not depend on Python's hash randomisation."""
    import subprocess
    import sys

    code = ("import json; from falldata.sim.factors.cooccurrence import load_table; "
            "print(json.dumps(load_table().to_json()))")
    outputs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                              env={"PYTHONHASHSEED": seed, "PATH": ""}).stdout for seed in ("1", "2", "3")}
    assert len(outputs) == 1 and "pair_affinity" in outputs.pop()
