"""Property-based tests (Hypothesis) of every input parser and of the volume readers (issue 13).

Each property is one of: a valid input returns a valid value that round-trips and respects
its range; any input returns such a value or raises ValueError (or the module's own
subclass) whose message names the option / file — never another exception type, never a
silent clip or wrap. Each test runs about 100–200 examples; the whole file in well under a
minute.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from sonoservo.cli import _parse as P
from sonoservo.imaging.volume import Volume, VolumeError, load_volume, save_volume
from sonoservo.se3 import parse_pose
from sonoservo.sim import motion_spec as MS
from sonoservo.sim.motion import AXES, Motion, SinusoidalMotion, TrajectoryMotion
from sonoservo.studies import domain_store as DS

_QUIET = {"deadline": None, "database": None, "suppress_health_check": [HealthCheck.function_scoped_fixture]}
FAST = settings(max_examples=150, **_QUIET)
FEW = settings(max_examples=100, **_QUIET)

#: text made of the characters the parsers care about, and some they do not
NUMBERISH = st.text(alphabet="0123456789.,-+eExX× naifINF_\t", max_size=30)
ANY_TEXT = st.one_of(NUMBERISH, st.text(max_size=30))
FINITE = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


def _csv(vals) -> str:
    return ",".join(repr(float(v)) for v in vals)


_REFUSED = object()


def _value_or_named_error(parse, text, prefix: str):
    """``parse(text)``, or _REFUSED after checking that its ValueError starts with ``prefix``
    (the option or file); any other exception fails the test."""
    try:
        return parse(text)
    except ValueError as exc:
        assert str(exc).startswith(prefix), str(exc)
        return _REFUSED


# ---------------------------------------------------------------------------------------
# poses
# ---------------------------------------------------------------------------------------
@FAST
@given(t=st.lists(FINITE, min_size=3, max_size=3),
       r=st.lists(st.floats(min_value=-103.9, max_value=103.9, allow_nan=False), min_size=3, max_size=3))
def test_pose_round_trips(t, r):
    assume(np.linalg.norm(r) <= 180.0)
    np.testing.assert_array_equal(parse_pose(_csv(t + r), "--initial-error"), t + r)


@FAST
@given(r=st.lists(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False), min_size=3, max_size=3))
@example(r=[360.0, 0.0, 0.0])
def test_pose_rotation_over_180_is_refused_never_wrapped(r):
    text = _csv([0, 0, 0] + r)
    if np.linalg.norm(r) > 180.0:
        with pytest.raises(ValueError, match=r"--desired-pose.*180"):
            parse_pose(text, "--desired-pose")
    else:
        np.testing.assert_array_equal(parse_pose(text, "--desired-pose")[3:], r)


@FAST
@given(text=ANY_TEXT)
@example(text="0,0,0,360,0,0")
@example(text="nan,0,0,0,0,0")
def test_pose_any_text_is_a_pose_or_names_the_option(text):
    v = _value_or_named_error(lambda t: parse_pose(t, "--initial-error"), text, "--initial-error")
    assert v is _REFUSED or (v.shape == (6,) and np.all(np.isfinite(v)) and np.linalg.norm(v[3:]) <= 180.0)


# ---------------------------------------------------------------------------------------
# sizes, spacing, smoothing, calibration, number lists (cli/_parse.py)
# ---------------------------------------------------------------------------------------
@FAST
@given(vals=st.lists(st.integers(1, 5000), min_size=2, max_size=3), sep=st.sampled_from(["x", "X", "×", " x "]))
def test_size_round_trips(vals, sep):
    dims = len(vals)
    assert P.parse_size(sep.join(map(str, vals)), "--image-size", dims=dims) == tuple(vals)


@FAST
@given(text=ANY_TEXT, dims=st.sampled_from([2, 3]), maximum=st.sampled_from([None, 4096]))
@example(text="0x0", dims=2, maximum=None)
@example(text="99999x5", dims=2, maximum=4096)
def test_size_any_text_in_range_or_names_the_option(text, dims, maximum):
    v = _value_or_named_error(lambda t: P.parse_size(t, "--image-size", dims=dims, minimum=1, maximum=maximum),
                              text, "--image-size")
    assert v is _REFUSED or (len(v) == dims and min(v) >= 1 and (maximum is None or max(v) <= maximum))


@FAST
@given(vals=st.lists(st.floats(min_value=1e-3, max_value=1e3), min_size=1, max_size=3))
def test_spacing_round_trips_in_metres(vals):
    assume(len(vals) in (1, 3))
    got = P.parse_spacing(_csv(vals), "--voxel-size", 3)
    want = vals * 3 if len(vals) == 1 else vals
    np.testing.assert_allclose(got, np.array(want) * 1e-3, rtol=1e-15)


@FAST
@given(text=ANY_TEXT, n=st.sampled_from([2, 3]))
@example(text="0", n=2)
@example(text="-1,1", n=2)
def test_spacing_any_text_positive_or_names_the_option(text, n):
    v = _value_or_named_error(lambda t: P.parse_spacing(t, "--pixel-size", n), text, "--pixel-size")
    assert v is _REFUSED or (len(v) == n and all(x > 0 and math.isfinite(x) for x in v))


@FAST
@given(vals=st.lists(st.floats(min_value=0, max_value=50), min_size=1, max_size=4))
def test_smoothing_round_trips_coarse_to_fine(vals):
    vals = sorted(vals, reverse=True)
    assert P.parse_smoothing(_csv(vals)) == tuple(vals)


@FAST
@given(text=ANY_TEXT)
@example(text="4,8")
@example(text="-1")
def test_smoothing_any_text_valid_or_names_the_option(text):
    v = _value_or_named_error(lambda t: P.parse_smoothing(t, "--smoothing"), text, "--smoothing")
    assert v is _REFUSED or (v and all(s >= 0 for s in v) and all(a >= b for a, b in zip(v, v[1:])))


@FAST
@given(text=ANY_TEXT)
@example(text="5,5")
@example(text="0")
def test_calibration_any_text_six_values_or_names_the_option(text):
    v = _value_or_named_error(P.parse_calibration, text, "--calibration-error")
    assert v is _REFUSED or (v.shape == (6,) and np.all(np.isfinite(v)))


@FAST
@given(vals=st.lists(FINITE, min_size=0, max_size=6), n=st.one_of(st.none(), st.integers(0, 6)))
def test_floats_round_trip_or_name_the_count(vals, n):
    text = _csv(vals)
    if n is not None and n != len(vals):
        with pytest.raises(ValueError, match=rf"--translations: expected {n}"):
            P.parse_floats(text, "--translations", n)
    else:
        assert P.parse_floats(text, "--translations", n) == vals


# ---------------------------------------------------------------------------------------
# motion strings
# ---------------------------------------------------------------------------------------
_LEN = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
_ANG = {"deg": math.pi / 180, "rad": 1.0}


@st.composite
def sin_specs(draw):
    axes = draw(st.lists(st.sampled_from(AXES), min_size=1, max_size=6, unique=True))
    amp, parts = np.zeros(6), []
    for a in axes:
        units = _LEN if a.startswith("t") else _ANG
        unit = draw(st.sampled_from(sorted(units)))
        top = {"deg": 180.0, "rad": 3.141}.get(unit, 100.0)    # a rotation beyond 180° is refused
        x = draw(st.floats(min_value=0.01, max_value=top).map(lambda v: round(v, 3)))
        amp[AXES.index(a)] = x * units[unit]
        parts.append(f"{a}={x:g}{unit}")
    period = draw(st.floats(min_value=0.01, max_value=100).map(lambda v: round(v, 3)))
    return "sin:" + ",".join(parts) + f",period={period:g}s", amp, period


@FAST
@given(case=sin_specs())
def test_sinusoid_spec_round_trips_in_si(case):
    spec, amp, period = case
    m = MS.parse_motion(spec)
    assert isinstance(m, SinusoidalMotion)
    np.testing.assert_allclose(m.amplitude, amp, rtol=1e-12)
    np.testing.assert_allclose(m.period[amp != 0], period, rtol=1e-12)


@FAST
@given(case=sin_specs(), dt=st.floats(min_value=1e-3, max_value=1.0))
def test_sinusoid_faster_than_half_the_control_rate_is_refused(case, dt):
    spec, _, period = case
    if period < 2 * dt:
        with pytest.raises(ValueError, match=r"--motion .*half the control rate.*--period"):
            MS.parse_motion(spec, period=dt, duration=10.0)
    else:
        assert isinstance(MS.parse_motion(spec, period=dt, duration=10.0), Motion)


@FAST
@given(text=st.one_of(
    st.text(alphabet="sinbreath:+=,.0123456789 mcdegrsxyzptohaeln_", max_size=40),
    st.builds(lambda k, b: f"{k}:{b}", st.sampled_from(["sin", "breath", "SIN"]),
              st.text(alphabet="txyzr=,.0123456789mcdegsphaneilto_+-", max_size=40))))
@example(text="sin:ty=5mm")
@example(text="breath:ty=5mm,period=4s,n=1.5")
@example(text="sin:ty=1e400mm,period=1s")
def test_motion_any_text_is_a_motion_or_names_the_motion(text):
    m = _value_or_named_error(MS.parse_motion, text, "motion")
    assert m is _REFUSED or (isinstance(m, Motion) and np.all(np.isfinite(m.pose(0.37))))


# ---------------------------------------------------------------------------------------
# trajectory CSVs
# ---------------------------------------------------------------------------------------
@st.composite
def trajectories(draw):
    n = draw(st.integers(1, 6))
    dts = draw(st.lists(st.floats(min_value=0.01, max_value=10), min_size=n, max_size=n))
    times = np.cumsum(dts) - dts[0]
    rows = []
    for _ in range(n):
        t = draw(st.lists(st.floats(min_value=-100, max_value=100), min_size=3, max_size=3))
        r = draw(st.lists(st.floats(min_value=-100, max_value=100), min_size=3, max_size=3))
        assume(np.linalg.norm(r) <= 179.0)
        rows.append(t + r)
    return times, np.array(rows)


@FEW
@given(case=trajectories(), bom=st.booleans(), crlf=st.booleans(),
       order=st.permutations(["t", "tx", "ty", "tz", "rx", "ry", "rz"]))
def test_trajectory_csv_round_trips(tmp_path, case, bom, crlf, order):
    times, rows = case
    cols = {"t": times, **{a: rows[:, i] for i, a in enumerate(AXES)}}
    nl = "\r\n" if crlf else "\n"
    text = ",".join(order) + nl + "".join(",".join(repr(float(cols[c][k])) for c in order) + nl
                                          for k in range(len(times)))
    p = tmp_path / "traj.csv"
    p.write_bytes(("\ufeff" if bom else "").encode() + text.encode())
    m = TrajectoryMotion.from_csv(p)
    np.testing.assert_allclose(m.times, times, rtol=0, atol=0)
    from sonoservo.se3 import pose_from_mm_deg

    for k in range(len(times)):
        np.testing.assert_allclose(m.pose(times[k]), pose_from_mm_deg(rows[k]), atol=1e-9)


@FAST
@given(body=st.one_of(st.binary(max_size=120),
                      st.text(alphabet="t,xyzr0123456789.-e#\n\r \ufeff\"", max_size=120).map(str.encode)))
@example(body=b"t,tx,ty,tz,rx,ry,rz\n0,0,0,0,400,0,0\n")
@example(body=b"t,tx,ty,tz,rx,ry,rz\n1,0,0,0,0,0,0\n0,0,0,0,0,0,0\n")
def test_trajectory_any_bytes_is_a_trajectory_or_names_the_file(tmp_path, body):
    p = tmp_path / "fuzz.csv"
    p.write_bytes(b"t,tx,ty,tz,rx,ry,rz\n" + body if body[:1] != b"t" else body)
    m = _value_or_named_error(TrajectoryMotion.from_csv, p, str(p))
    assert m is _REFUSED or (np.all(np.isfinite(m.pose(float(m.times[0])))))


# ---------------------------------------------------------------------------------------
# domain.csv rows
# ---------------------------------------------------------------------------------------
_NUMERIC = [c for c in DS.CSV_COLUMNS if c not in ("key", "signs", "calib_signs", "outcome", "reason", "stage_kept")]


@st.composite
def domain_rows(draw):
    row = {c: draw(st.floats(min_value=-1e3, max_value=1e3)) for c in _NUMERIC}
    row.update(trial=draw(st.integers(0, 99)), iterations=draw(st.integers(0, 10_000)),
               outcome=draw(st.sampled_from(DS.OUTCOMES)),
               reason=draw(st.sampled_from(["converged", "iteration_limit", "stalled", "diverged"])),
               signs=draw(st.text("+-", min_size=6, max_size=6)), calib_signs="+-+-+-",
               stage_kept=draw(st.sampled_from(["", "yes", "no"])))
    row.update(t_mm=1.0, r_deg=2.0, key=f"t1-r2-{row['trial']}")   # the key names its cell and trial
    if draw(st.booleans()):
        row["time_to_converge_s"] = float("nan")
    return row


@FAST
@given(row=domain_rows())
def test_domain_row_round_trips(tmp_path, row):
    import tempfile

    store = DS.DomainStore(tempfile.mkdtemp(dir=tmp_path))
    app = store.open_append()
    app.write(row)
    app.close()
    [back] = store.read()
    for c in DS.CSV_COLUMNS:
        a, b = row[c], back[c]
        if isinstance(a, float):
            assert (math.isnan(a) and math.isnan(b)) or b == pytest.approx(float(f"{a:.6g}"), rel=1e-12)
        else:
            assert a == b


@FAST
@given(field=st.sampled_from(list(DS.CSV_COLUMNS[1:])), value=st.text(alphabet="0123456789.eE-+naifxyz_ ,\"",
                                                                      max_size=12))
@example(field="iterations", value="ten")
@example(field="outcome", value="maybe")
def test_domain_row_bad_value_names_file_line_and_field(tmp_path, field, value):
    import csv
    import io

    good = {c: "0" for c in DS.CSV_COLUMNS}
    good.update(key="t1-r2-0", t_mm="1", r_deg="2", outcome="converged", reason="converged", signs="++++++",
                calib_signs="++++++", stage_kept="")
    bad = dict(good, **{field: value})
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(DS.CSV_COLUMNS)
    w.writerow([bad[c] for c in DS.CSV_COLUMNS])
    store = DS.DomainStore(tmp_path)
    store.csv.write_text(buf.getvalue())
    try:
        rows = store.read()
    except DS.RowError as exc:
        msg = str(exc)
        keyed = field in ("key", "t_mm", "r_deg", "trial") and "is not the run of its fields" in msg
        assert (keyed or msg.startswith(f"{store.csv}, line 2, field {field!r}")) and "delete" in msg
        return
    assert len(rows) == 1 and rows[0]["outcome"] in DS.OUTCOMES


# ---------------------------------------------------------------------------------------
# volume readers on mutated files
# ---------------------------------------------------------------------------------------
_FORMATS = [(".mha", True), (".mha", False), (".mhd", False), (".mhd", True), (".nrrd", True), (".nrrd", False),
            (".nii", False), (".nii.gz", True)]


def _write(tmp: Path, suffix: str, compress: bool) -> Path:
    import SimpleITK as sitk

    rng = np.random.default_rng(0)
    vol = Volume((rng.random((4, 5, 6)) * 200).astype(np.float32), (1e-3, 1.5e-3, 2e-3), source="fuzz")
    p = tmp / f"v{suffix}"
    if compress:
        save_volume(vol, p)
    else:
        img = sitk.GetImageFromArray(vol.data)
        img.SetSpacing((1.0, 1.5, 2.0))
        sitk.WriteImage(img, str(p), False)
    return p


def _header_length(data: bytes, suffix: str) -> int:
    if suffix in (".nii", ".nii.gz"):
        return 348
    end = data.find(b"ElementDataFile") if suffix in (".mha", ".mhd") else data.find(b"\n\n")
    return max(16, data.find(b"\n", end) + 1) if end >= 0 else len(data)


def _loads_or_names_file(p: Path) -> None:
    try:
        v = load_volume(p)
    except VolumeError as exc:
        assert str(p) in str(exc)
        assert "Traceback" not in str(exc)
        return
    assert v.data.ndim == 3 and np.all(np.isfinite(v.data)) and np.all(v.spacing > 0)


@pytest.fixture(scope="module")
def volume_files(tmp_path_factory):
    return {(s, c): _write(tmp_path_factory.mktemp("orig"), s, c) for s, c in _FORMATS}


def _mutated(volume_files, tmp_path, fmt, mutate) -> Path:
    src = volume_files[fmt]
    raw = src.read_bytes()
    dst = tmp_path / src.name
    for extra in src.parent.iterdir():  # the .mhd's data file
        if extra != src:
            (tmp_path / extra.name).write_bytes(extra.read_bytes())
    dst.write_bytes(mutate(raw, fmt[0]))
    return dst


@FAST
@given(fmt=st.sampled_from(_FORMATS), frac=st.floats(min_value=0, max_value=0.999))
def test_volume_truncated_anywhere(volume_files, tmp_path, fmt, frac):
    p = _mutated(volume_files, tmp_path, fmt, lambda raw, s: raw[: int(len(raw) * frac)])
    _loads_or_names_file(p)


@FAST
@given(fmt=st.sampled_from(_FORMATS), flips=st.lists(st.tuples(st.floats(0, 0.999), st.integers(1, 255)),
                                                      min_size=1, max_size=6))
@example(fmt=(".mha", True), flips=[(0.38671875, 128)])   # CompressedDataSize '4¹1': isdigit() but not int()
def test_volume_header_byte_flips(volume_files, tmp_path, fmt, flips):
    def mutate(raw, suffix):
        b = bytearray(raw)
        n = _header_length(raw, suffix) if suffix != ".nii.gz" else len(raw)
        for pos, x in flips:
            b[int(pos * n)] ^= x
        return bytes(b)

    _loads_or_names_file(_mutated(volume_files, tmp_path, fmt, mutate))


_FIELDS = {".mha": [b"DimSize", b"ElementSpacing", b"ElementType", b"NDims", b"ElementDataFile",
                    b"CompressedDataSize", b"Offset", b"TransformMatrix"],
           ".nrrd": [b"sizes", b"spacings", b"space directions", b"type", b"dimension", b"encoding",
                     b"space origin", b"endian"]}
_FIELDS[".mhd"] = _FIELDS[".mha"]
_VALUES = st.sampled_from([b"", b"0", b"-1", b"nan", b"inf", b"1e30", b"99999 99999 99999", b"4 5", b"6 5 4 3",
                           b"MET_NOPE", b"double", b"gzip", b"missing.raw", b"../nope", b"1 0 0 0 1 0 0 0 nan",
                           b"LIST", b"\xff\xfe", b"(1,0,0) (0,1,0)", b"(nan,0,0) (0,1,0) (0,0,1)", b"1"])


@FAST
@given(fmt=st.sampled_from([f for f in _FORMATS if f[0] in _FIELDS]), which=st.integers(0, 7), value=_VALUES)
@example(fmt=(".mha", True), which=3, value=b"-1")  # NDims = -1: SimpleITK itself crashed (segfault)
@example(fmt=(".mha", False), which=0, value=b"99999 99999 99999")
def test_volume_header_field_corrupted(volume_files, tmp_path, fmt, which, value):
    def mutate(raw, suffix):
        key = _FIELDS[suffix][which]
        sep = b" = " if suffix != ".nrrd" else b": "
        start = raw.find(key + sep)
        if start < 0:
            return raw
        end = raw.find(b"\n", start)
        return raw[:start] + key + sep + value + raw[end:]

    _loads_or_names_file(_mutated(volume_files, tmp_path, fmt, mutate))


@FEW
@given(which=st.sampled_from(["dim", "bitpix", "vox_offset", "datatype", "pixdim"]),
       value=st.integers(-(2**15), 2**15 - 1))
def test_nifti_header_numbers_corrupted(volume_files, tmp_path, which, value):
    import struct

    offset, fmt_ = {"dim": (42, "<h"), "bitpix": (72, "<h"), "vox_offset": (108, "<f"), "datatype": (70, "<h"),
                    "pixdim": (80, "<f")}[which]

    def mutate(raw, suffix):
        return raw[:offset] + struct.pack(fmt_, value) + raw[offset + struct.calcsize(fmt_):]

    _loads_or_names_file(_mutated(volume_files, tmp_path, (".nii", False), mutate))
