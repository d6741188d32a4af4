"""Grey levels (docs/MODEL.md §2.1): volumes stored on another scale than 0–255 are mapped
linearly (``to_grey_levels``, ``--intensity-range``), announced and recorded; nothing is clipped."""

import json

import numpy as np
import pytest

from sonoservo.cli import main
from sonoservo.imaging.intensity import parse_intensity_range, to_grey_levels
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.volume import Volume, save_volume

SMALL = ["--image-size", "90x90", "--roi-size", "60x80", "--gradient", "filters", "--smoothing", "2",
         "--initial-error", "1,-1,1,1,-1,1", "--quiet"]


def _vol(data):
    return Volume(np.asarray(data, np.float32).reshape(8, 8, 8), (1e-3, 1e-3, 1e-3), source="v")


def test_auto_maps_what_is_off_the_scale_and_keeps_what_is_on_it():
    ramp = np.linspace(0.0, 1.0, 512)
    for data, lo, hi in ((ramp, 0.0, 1.0), (ramp * 260 - 3, -3.0, 257.0), (ramp * 20000 - 5000, -5000.0, 15000.0), (ramp * 60 - 60, -60.0, 0.0),
                         (ramp * 10 + 100, 100.0, 110.0)):
        g = to_grey_levels(_vol(data))
        assert g.intensity_map["from"] == [pytest.approx(lo), pytest.approx(hi)] and g.intensity_map["mode"] == "auto"
        assert float(g.data.min()) == pytest.approx(0.0, abs=1e-3) and float(g.data.max()) == pytest.approx(255.0)
        # linear: the order and the relative spacing of the values are kept
        assert np.allclose(np.diff(g.data.ravel()), np.diff(g.data.ravel())[0], rtol=1e-3)
    # on the scale (a reconstruction's −5e-15 and 255.3 from rounding included), or constant: kept
    for data in (ramp * 200, ramp * 255, np.full(512, 7.0), ramp * 250.5 - 4.66e-15, ramp * 255.3):
        v = _vol(data)
        assert to_grey_levels(v) is v and v.intensity_map is None
    v = _vol(ramp)
    assert to_grey_levels(v, "none") is v


def test_an_explicit_range_maps_without_clipping_and_counts_what_lies_outside():
    v = _vol(np.arange(512) - 100.0)                                   # −100 … 411
    g = to_grey_levels(v, (0.0, 255.0))
    assert g.intensity_map["outside"] == 100 + 156
    assert float(g.data.min()) == -100.0 and float(g.data.max()) == 411.0   # not clipped
    g = to_grey_levels(v, (-100.0, 411.0))
    assert g.intensity_map["outside"] == 0 and float(g.data.max()) == pytest.approx(255.0)
    assert parse_intensity_range("AUTO") == "auto" and parse_intensity_range("-1,2.5") == (-1.0, 2.5)
    for bad in ("3", "2,1", "nan,1", "a,b", "1,2,3", ""):
        with pytest.raises(ValueError, match="--intensity-range"):
            parse_intensity_range(bad)


def test_a_float_volume_in_0_1_servos_as_its_8_bit_original(tmp_path, capsys):
    ph = default_phantom("small")
    u8 = tmp_path / "u8.nrrd"
    save_volume(ph, u8, dtype=np.uint8)
    unit = Volume(np.rint(ph.data) / 255.0, ph.spacing, source="unit")
    f01 = tmp_path / "f01.nii.gz"
    save_volume(unit, f01, dtype=np.float32)
    res = {}
    for name, path, extra in (("u8", u8, []), ("f01", f01, []), ("none", f01, ["--intensity-range", "none"])):
        rc = main(["positioning", "--volume", str(path), *SMALL, *extra, "--out", str(tmp_path / name)])
        res[name] = (rc, capsys.readouterr())
    assert res["u8"][0] == 0 and res["f01"][0] == 0
    a = json.loads((tmp_path / "u8" / "result.json").read_text())
    b = json.loads((tmp_path / "f01" / "result.json").read_text())
    assert a["volume_intensity_map"] is None
    assert b["volume_intensity_map"]["from"][0] == 0.0 and b["volume_intensity_map"]["to"] == [0.0, 255.0]
    assert "intensities mapped linearly to grey levels" in res["f01"][1].err
    assert b["iterations"] == pytest.approx(a["iterations"], abs=3)
    assert np.allclose(b["final_pose_error"], a["final_pose_error"], atol=0.01)
    # as stored, [0, 1] has no contrast on the grey-level scale: refused, and the message says why
    assert res["none"][0] == 2 and "--intensity-range" in res["none"][1].err
