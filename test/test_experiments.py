import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from yaw_retuner.core import E1Spec, generate_e1, tune
from yaw_retuner.core.experiments import spec_from_dict

from reference import lfsr9, paper_matrices


@pytest.fixture(scope="module")
def e1():
    return generate_e1(600, seed=42)


def test_shapes_and_ranges(e1):
    assert e1["u"].shape == e1["y"].shape == (600, 250)
    for k in ("kp", "ti", "mu", "mass_delta", "prbs_offset"):
        assert e1[k].shape == (600,)
    assert 0.3 <= e1["mu"].min() and e1["mu"].max() <= 1.1
    assert 0 <= e1["mass_delta"].min() and e1["mass_delta"].max() <= 300
    assert set(np.unique(e1["u"])) == {-math.radians(1), math.radians(1)}
    assert np.all(e1["y_clean"][:, 0] == 0)                        # x0 = 0


def test_independent_generator_reproduces_the_windows(e1):
    """From its own u and Θ, a from-the-paper simulator gives y up to noise of the specified level."""
    seq = lfsr9(511)
    ratios = []
    for i in range(0, 600, 7):
        u = e1["u"][i]
        bits = seq[(e1["prbs_offset"][i] + np.arange(250)) % 511]
        assert_allclose(u, np.where(bits == 1, 1, -1) * 0.017453292519943295)
        a, b = paper_matrices(e1["mu"][i], e1["mass_delta"][i])
        x, y = np.zeros(2), np.empty(250)
        for k in range(250):
            y[k] = x[1]
            x = a @ x + b * u[k]
        assert_allclose(e1["y_clean"][i], y, rtol=1e-10, atol=1e-15)
        sigma = np.sqrt(np.mean(y ** 2)) * 10 ** (-30 / 20)
        ratios.append(np.std(e1["y"][i] - y) / sigma)
    # Each window's residual is white noise of σ = rms(y)/10^1.5 (std of the ratio ~ 1/sqrt(2*250)).
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.02)
    assert 0.8 < min(ratios) and max(ratios) < 1.2


def test_labels_are_the_rule_of_the_true_theta(e1):
    g = tune(e1["mu"], e1["mass_delta"])
    assert_allclose(e1["kp"], g.kp, rtol=0)
    assert_allclose(e1["ti"], g.ti, rtol=0)


def test_same_seed_same_data_other_seed_other_data(e1):
    again = generate_e1(600, seed=42, chunk=64)
    for k in e1:
        assert np.array_equal(e1[k], again[k]), k
    other = generate_e1(600, seed=43)
    assert not np.array_equal(other["mu"], e1["mu"]) and not np.array_equal(other["y"], e1["y"])


def test_offsets_cover_the_period():
    d = generate_e1(5000, seed=1)
    assert d["prbs_offset"].min() >= 0 and d["prbs_offset"].max() <= 510
    assert len(np.unique(d["prbs_offset"])) > 490


def test_progress_callback_counts_every_scenario():
    seen = []
    generate_e1(1000, seed=0, chunk=300, progress=seen.append)
    assert seen == [300, 300, 300, 100]


@pytest.mark.parametrize("m", [0, -3, 2.5])
def test_bad_sizes(m):
    with pytest.raises(ValueError, match="scenarios"):
        generate_e1(m, seed=0)


def test_spec_is_serialisable():
    import json
    d = E1Spec().to_dict()
    assert json.loads(json.dumps(d))["prbs_taps"] == [9, 5]
    assert d["vehicle"]["speed_mps"] == 20.0 and d["rule"]["phase_margin_deg"] == 80.0


def test_every_spec_round_trips_through_json_with_its_tuples_and_nested_specs():
    import json
    from yaw_retuner.core.driver import DriverProfile
    from yaw_retuner.core.e2 import E2Spec
    from yaw_retuner.core.e3 import E3Spec
    from yaw_retuner.core.rule import LoopShapingSpec
    from yaw_retuner.core.specs import dict_to_spec
    from yaw_retuner.core.vehicle import VehicleParams
    specs = (E1Spec(mu_range=(0.4, 0.9), rule=LoopShapingSpec(3.0, 70.0)), E2Spec(bandwidth_hz_range=(0.5, 1.0)),
             E3Spec(sensor_delays=(0, 2), vehicle=VehicleParams(speed_mps=25.0)))
    for spec in specs:
        d = json.loads(json.dumps(spec.to_dict()))
        back = spec_from_dict(d)
        assert back == spec and back.to_dict() == d
        assert all(isinstance(getattr(back, k), tuple) for k, v in d.items() if isinstance(v, list))
        assert isinstance(back.vehicle, VehicleParams) and isinstance(back.rule, LoopShapingSpec)
    assert E3Spec().to_dict()["tyres"] == {"linear": 0.5, "pacejka": 0.5}       # derived, ignored on reading
    profile = DriverProfile("sine", frequency_hz=0.8)
    assert dict_to_spec(DriverProfile, json.loads(json.dumps(profile.to_dict()))) == profile


def test_a_spec_with_unknown_keys_is_refused_naming_them_and_the_known_ones():
    from yaw_retuner.core.e3 import E3Spec
    d = E1Spec().to_dict()
    d["snr"] = 20.0
    with pytest.raises(ValueError, match=r"E1Spec: unknown key snr \(known: experiment, .*snr_db"):
        spec_from_dict(d)
    d = E3Spec().to_dict()
    d["vehicle"]["mass"] = 1500.0
    with pytest.raises(ValueError, match=r"E3Spec\.vehicle: unknown key mass \(known: mass_kg"):
        spec_from_dict(d)
    d = E3Spec().to_dict()
    d["rule"] = 80.0
    with pytest.raises(ValueError, match=r"E3Spec\.rule: expected a dict"):
        spec_from_dict(d)
