"""Unit strings and the SceneError message format."""

import pytest

from refnlos.scene import SceneError, loads_toml
from refnlos.scene.errors import did_you_mean
from refnlos.scene.units import (SPEED_OF_LIGHT_M_PER_S, parse_length, parse_light_paths,
                                 parse_opl, parse_resolution)


@pytest.mark.parametrize("text, metres", [
    ("6 cm", 0.06), ("1.4706 cm", 0.014706), ("0 m", 0.0), ("3.5 mm", 0.0035),
    ("40.0000 cm", 0.4), ("150.0000 cm", 1.5), ("2e-3 m", 0.002), ("-0.5 m", -0.5),
    ("  3 cm ", 0.03), ("3cm", 0.03), ("12 um", 12e-6), ("12 µm", 12e-6),
    ("0.30000000000000004 m", 0.30000000000000004),
])
def test_parse_length(text, metres):
    assert parse_length(text) == pytest.approx(metres, rel=1e-15, abs=1e-18)


@pytest.mark.parametrize("bad", ["6", "cm", "6 inches", "6 CM", "six cm", "6 cm cm", "", "nan m",
                                 "inf cm", "1e999 m", "6 c m", "٣ cm", None, 6, 6.0, ["6 cm"]])
def test_parse_length_rejects(bad):
    with pytest.raises(SceneError) as e:
        parse_length(bad, field="reconstruction.filter.wl", file="f.json")
    assert "reconstruction.filter.wl" in str(e.value)
    assert str(e.value).startswith("f.json: ")


def test_parse_opl_time_units():
    # 10 ps of flight = c * 1e-11 s metres of optical path (REFERENCE §1: 0.003 m = 10.007 ps)
    assert parse_opl("10 ps") == pytest.approx(SPEED_OF_LIGHT_M_PER_S * 1e-11, rel=1e-15)
    assert parse_opl("10.007 ps") == pytest.approx(0.003, rel=1e-4)
    assert parse_opl("3 mm") == pytest.approx(0.003, rel=1e-15)
    with pytest.raises(SceneError):
        parse_opl("3 kg")


def test_parse_light_paths_and_resolution():
    assert parse_light_paths("1000000 light paths") == 1_000_000
    assert parse_light_paths("5011872 light paths") == 5_011_872
    assert parse_resolution("910x512") == (910, 512)
    for bad in ["1e6 light paths", "-5 light paths", "1000000 paths", "many light paths", 1000]:
        with pytest.raises(SceneError, match="sample_count"):
            parse_light_paths(bad, field="capture.sample_count")
    for bad in ["910*512", "910x", "x512", "910.5x512", (910, 512)]:
        with pytest.raises(SceneError, match="resolution"):
            parse_resolution(bad, field="reconstruction.resolution")


def test_error_message_format(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("[capture]\ndelta_t_m = -0.003\n")
    from refnlos.scene import load_toml
    with pytest.raises(SceneError) as e:
        load_toml(p)
    err = e.value
    assert str(err) == (f"{p}: capture.delta_t_m = -0.003: must be a positive number of metres "
                        "(e.g. 0.003)")
    assert (err.file, err.field, err.value) == (str(p), "capture.delta_t_m", -0.003)
    assert isinstance(err, ValueError)


def test_unknown_key_did_you_mean():
    with pytest.raises(SceneError) as e:
        loads_toml("[capture]\ndelta_t = 0.003\n", source="s.toml")
    msg = str(e.value)
    assert msg.startswith("s.toml: capture.delta_t: unknown key")
    assert "did you mean 'delta_t_m'?" in msg
    assert did_you_mean("bounce_mx", ["bounce_min", "bounce_max"]) == "bounce_max"
    assert did_you_mean("zzzz", ["bounce_min"]) is None
