import math

import pytest

from snakeop.serpenoid.gait import SerpenoidParams
from snakeop.serpenoid.gait_file import load_gait, save_gait


def test_frequency_is_converted_to_omega(tmp_path):
    p = tmp_path / "g.toml"
    p.write_text("amplitude_rad = 0.6\nfrequency_hz = 0.75\nphase_lag_rad = -0.8\n")
    g = load_gait(p)
    assert g.omega_rad_s == pytest.approx(2 * math.pi * 0.75, rel=1e-15)
    assert (g.amplitude_rad, g.phase_lag_rad, g.offsets_rad) == (0.6, -0.8, None)


def test_save_then_load_is_exact(tmp_path):
    g = SerpenoidParams(amplitude_rad=0.1 + 0.2, omega_rad_s=math.pi / 3, phase_lag_rad=-1e-5,
                        offsets_rad=tuple(0.01 * k - 0.07 for k in range(15)))
    assert load_gait(save_gait(g, tmp_path / "g.toml")) == g


@pytest.mark.parametrize("text, needle", [
    ("amplitude_rad = 0.5\nphase_lag_rad = 0.1\n", "exactly one of omega_rad_s or frequency_hz"),
    ("amplitude_rad = 0.5\nomega_rad_s = 1.0\nfrequency_hz = 0.2\nphase_lag_rad = 0.1\n", "exactly one"),
    ("omega_rad_s = 1.0\nphase_lag_rad = 0.1\n", "missing amplitude_rad"),
    ("amplitude_rad = 0.5\nomega_rad_s = 1.0\nphase_lag_rad = 0.1\nspeed = 3\n", "unknown key(s) speed"),
    ("amplitude_rad = 9.0\nomega_rad_s = 1.0\nphase_lag_rad = 0.1\n", "amplitude_rad"),
    ("amplitude_rad = 'big'\nomega_rad_s = 1.0\nphase_lag_rad = 0.1\n", "must be a number"),
    ("amplitude_rad = = 1\n", "not valid TOML"),
])
def test_bad_gait_files_name_the_file_and_the_problem(tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ValueError) as ei:
        load_gait(p)
    assert str(p) in str(ei.value) and needle in str(ei.value)


def test_missing_gait_file(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_gait(tmp_path / "nope.toml")
