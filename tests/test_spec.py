import json
import math

import pytest

from snakeop.core.spec import SnakeSpec, SpecError


def test_defaults_are_the_documented_robot():
    sp = SnakeSpec()
    assert sp.n_links == 16 and sp.n_joints == 15
    assert 1.2 <= sp.link_length_m / sp.diameter_m <= 1.5
    assert sp.substeps * sp.physics_dt_s == pytest.approx(sp.control_period_s)
    assert sp.control_hz == 80.0
    assert sp.instrumented_links == tuple(range(0, 16, 2))
    assert len(sp.strip_names) == 16  # 8 instrumented links x left/right
    assert sp.joint_s[0] == pytest.approx(1 / 16) and sp.joint_s[-1] == pytest.approx(15 / 16)


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_round_trip(tmp_path, suffix):
    sp = SnakeSpec(link_mass_kg=0.35, friction_anisotropy=4.0)
    path = sp.save(tmp_path / f"spec{suffix}")
    assert SnakeSpec.load(path) == sp


def test_unknown_key_is_an_error(tmp_path):
    d = SnakeSpec().to_dict()
    d["actuator"]["turbo"] = 1
    p = tmp_path / "s.json"
    p.write_text(json.dumps(d))
    with pytest.raises(SpecError, match="turbo"):
        SnakeSpec.load(p)


def test_malformed_file_names_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("n_links = = 3")
    with pytest.raises(SpecError, match="bad.toml"):
        SnakeSpec.load(p)


@pytest.mark.parametrize(
    "kw, needle",
    [
        ({"diameter_m": -0.1}, "diameter_m"),
        ({"link_mass_kg": math.nan}, "link_mass_kg"),
        ({"link_length_m": 0.3}, "link_length_m/diameter_m"),
        ({"friction_anisotropy": 0.5}, "friction_anisotropy"),
        ({"physics_dt_s": 0.003}, "physics_dt_s"),
        ({"n_links": 2}, "n_links"),
        ({"joint_limit_rad": 90.0}, "joint_limit_rad"),
    ],
)
def test_bad_values_name_parameter_and_range(kw, needle):
    with pytest.raises(SpecError, match=needle) as ei:
        SnakeSpec(**kw)
    assert "range" in str(ei.value) or "must" in str(ei.value)


def test_current_limit_follows_actuator_model():
    a = SnakeSpec().actuator
    assert a.torque_per_amp_nm == pytest.approx(a.gear_ratio * a.efficiency * a.torque_constant_nm_per_a)
    assert a.peak_current_a == pytest.approx(a.peak_torque_nm / a.torque_per_amp_nm + a.no_load_current_a)
