"""PLUS sequence files (read/write round trips, units, orientation, transform chains) and
freehand reconstruction (synthetic sweep with a known answer; PLUS's own spine-phantom data
and reconstruction when the shared data folder is present)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.bridges.plus import (
    Sequence,
    SequenceError,
    SequenceRecorder,
    image_to_probe_centered,
    matrix_from_plus,
    matrix_to_plus,
    read_sequence,
    reconstruct_volume,
    write_sequence,
)


def _shared_dir() -> Path | None:
    cands = []
    if os.environ.get("SONOSERVO_SHARED"):
        cands.append(Path(os.environ["SONOSERVO_SHARED"]))
    cands += [Path(__file__).resolve().parents[2] / "shared", Path("/work/shared")]
    for c in cands:
        if (c / "data" / "plus_spine_phantom").is_dir():
            return c / "data" / "plus_spine_phantom"
    return None


SPINE = _shared_dir()
needs_spine = pytest.mark.skipif(SPINE is None, reason="shared/data/plus_spine_phantom not present")

# ImageToProbe (pixel → mm) of PLUS's PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_NN_MAXI.xml
PLUS_SPINE_IMAGE_TO_PROBE_MM = np.array([
    [-0.00157821, 0.0785919, -0.00803285, 15.3978],
    [-0.0839128, 0.00372697, 0.0153803, 49.5705],
    [0.0159024, 0.00714276, 0.0803604, -8.63446],
    [0.0, 0.0, 0.0, 1.0],
])


def _random_pose(rng, t_mm=100.0):
    return se3.pose_from_mm_deg(np.concatenate([rng.uniform(-t_mm, t_mm, 3), rng.uniform(-60, 60, 3)]))


def _synthetic_sequence(rng, n=4, H=5, W=7, dtype=np.uint8):
    frames = rng.integers(0, 255, size=(n, H, W)).astype(dtype)
    P = np.stack([_random_pose(rng) for _ in range(n)])
    R = np.stack([_random_pose(rng) for _ in range(n)])
    st = np.array(["OK", "INVALID", "OK", "OK"][:n], dtype=object)
    return Sequence(frames, {"ProbeToTracker": P, "ReferenceToTracker": R},
                    {"ProbeToTracker": st}, timestamps=100.0 + 0.04 * np.arange(n) + 1e-7,
                    pixel_spacing=(0.2e-3, 0.3e-3), header={"UltrasoundImageType": "BRIGHTNESS", "Operator": "test"},
                    frame_fields=[{"FrameNumber": str(i)} for i in range(n)])


@pytest.mark.parametrize("suffix", [".igs.mha", ".seq.nrrd"])
def test_round_trip_keeps_frames_transforms_and_units(tmp_path, suffix):
    rng = np.random.default_rng(1)
    seq = _synthetic_sequence(rng)
    path = write_sequence(tmp_path / f"log{suffix}", seq)
    back = read_sequence(path)
    assert back.frames.dtype == np.uint8 and back.frames.shape == (4, 5, 7)
    np.testing.assert_array_equal(back.frames, seq.frames)
    assert back.frames[2, 1, 5] == seq.frames[2, 1, 5]  # [n, v, u] kept, no transpose
    for name in ("ProbeToTracker", "ReferenceToTracker"):
        np.testing.assert_allclose(back.transforms[name], seq.transforms[name], rtol=0, atol=1e-15)
    assert list(back.transform_status["ProbeToTracker"]) == ["OK", "INVALID", "OK", "OK"]
    np.testing.assert_array_equal(back.timestamps, seq.timestamps)
    np.testing.assert_allclose(back.pixel_spacing, [0.2e-3, 0.3e-3], rtol=1e-12)
    assert back.header["Operator"] == "test"
    assert back.header["UltrasoundImageOrientation"] == "MF"
    assert [d["FrameNumber"] for d in back.frame_fields] == ["0", "1", "2", "3"]
    # mm at the file boundary: the translation written is 1000 × the one in metres
    text = path.read_bytes().split(b"\n\n")[0] if suffix.endswith("nrrd") else path.read_bytes()[:20000]
    sep = b":=" if suffix.endswith("nrrd") else b" = "
    line = [ln for ln in text.split(b"\n") if ln.startswith(b"Seq_Frame0002_ProbeToTrackerTransform" + sep)][0]
    vals = np.array(line.split(sep)[1].split(), dtype=float).reshape(4, 4)
    np.testing.assert_allclose(vals[:3, 3], seq.transforms["ProbeToTracker"][2, :3, 3] * 1e3, rtol=1e-12)
    np.testing.assert_allclose(vals[:3, :3], seq.transforms["ProbeToTracker"][2, :3, :3], rtol=1e-12)
    assert (b"kinds: domain domain list" if suffix.endswith("nrrd") else b"Kinds = domain domain list") in text


def test_written_metaimage_reads_in_simpleitk_with_fields(tmp_path):
    import SimpleITK as sitk

    seq = _synthetic_sequence(np.random.default_rng(2))
    path = write_sequence(tmp_path / "a.igs.mha", seq)
    img = sitk.ReadImage(str(path))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(img), seq.frames)
    assert img.GetSize() == (7, 5, 4)
    np.testing.assert_allclose(img.GetSpacing()[:2], (0.2, 0.3))
    assert img.GetMetaData("Seq_Frame0001_ProbeToTrackerTransformStatus") == "INVALID"
    assert float(img.GetMetaData("Seq_Frame0003_Timestamp")) == seq.timestamps[3]


def test_orientation_is_converted_to_mf(tmp_path):
    rng = np.random.default_rng(3)
    seq = _synthetic_sequence(rng)
    seq.header["UltrasoundImageOrientation"] = "UN"  # stored mirrored in both axes
    path = write_sequence(tmp_path / "un.seq.mha", seq)
    raw = read_sequence(path, orientation=None)
    np.testing.assert_array_equal(raw.frames, seq.frames)
    mf = read_sequence(path)
    np.testing.assert_array_equal(mf.frames, seq.frames[:, ::-1, ::-1])
    assert mf.header["UltrasoundImageOrientation"] == "MF"


def test_transform_chain_inverse_and_validity():
    rng = np.random.default_rng(4)
    seq = _synthetic_sequence(rng)
    P, R = seq.transforms["ProbeToTracker"], seq.transforms["ReferenceToTracker"]
    T, ok = seq.transform("ProbeToReference")
    np.testing.assert_allclose(T, np.linalg.inv(R) @ P, atol=1e-12)
    assert ok.tolist() == [True, False, True, True]  # frame 1: ProbeToTracker INVALID
    Ti, oki = seq.transform("TrackerToProbe")
    np.testing.assert_allclose(Ti @ P, np.broadcast_to(np.eye(4), Ti.shape), atol=1e-12)
    with pytest.raises(KeyError, match="StylusToReference"):
        seq.transform("StylusToReference")


def test_pixel_frame_transforms_scale_whole_rows():
    M_mm = PLUS_SPINE_IMAGE_TO_PROBE_MM
    M = matrix_from_plus(M_mm, "ImageToProbe")
    px = np.array([400.0, 300.0, 0.0, 1.0])
    np.testing.assert_allclose(M @ px, np.r_[(M_mm @ px)[:3] * 1e-3, 1.0])
    np.testing.assert_allclose(matrix_to_plus(M, "ImageToProbe"), M_mm)
    T = se3.pose_from_mm_deg([10, 20, 30, 1, 2, 3])
    T_mm = matrix_to_plus(T, "ProbeToTracker")
    np.testing.assert_allclose(T_mm[:3, :3], T[:3, :3])
    np.testing.assert_allclose(T_mm[:3, 3], [10, 20, 30])


def test_recorder_writes_a_log(tmp_path):
    rec = SequenceRecorder(pixel_spacing=(0.6e-3, 0.6e-3))
    rng = np.random.default_rng(5)
    poses = [_random_pose(rng) for _ in range(3)]
    for i, T in enumerate(poses):
        rec.append(np.full((4, 6), i, np.float32), {"ProbeToReference": T}, timestamp=0.04 * i)
    back = read_sequence(rec.write(tmp_path / "exp.igs.mha"))
    assert back.frames.dtype == np.float32 and back.frames.shape == (3, 4, 6)
    np.testing.assert_allclose(back.transforms["ProbeToReference"], np.stack(poses), atol=1e-15)
    np.testing.assert_allclose(back.timestamps, [0.0, 0.04, 0.08])
    with pytest.raises(SequenceError, match="differs"):
        rec.append(np.zeros((5, 6), np.float32))


def test_bad_input_gives_clear_errors(tmp_path):
    with pytest.raises(SequenceError, match="no such file"):
        read_sequence(tmp_path / "missing.igs.mha")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(SequenceError, match="unsupported sequence file type"):
        read_sequence(tmp_path / "x.txt")
    with pytest.raises(SequenceError, match="ProbeToReference.*\\(n=2, 4, 4\\)"):
        Sequence(np.zeros((2, 3, 3), np.uint8), {"ProbeToReference": np.zeros((3, 4, 4))})
    with pytest.raises(SequenceError, match="cannot write"):
        write_sequence(tmp_path / "a.png", Sequence(np.zeros((1, 3, 3), np.uint8)))
    (tmp_path / "bad.mha").write_text("ObjectType = Image\nNDims = 3\nDimSize = 4 4\nElementDataFile = LOCAL\n")
    with pytest.raises(SequenceError, match="bad.mha"):
        read_sequence(tmp_path / "bad.mha")


# ---------------------------------------------------------------------------------------
# reconstruction
# ---------------------------------------------------------------------------------------
def _ramp(p):
    """A known intensity field (reference frame, m): different slope on each axis."""
    return 50.0 + 4000.0 * p[..., 0] - 2500.0 * p[..., 1] + 1500.0 * p[..., 2]


def _sweep(step_mm, n=9, W=60, H=40, sp=0.5e-3):
    """Frames imaging the ramp from probe poses translating along the elevation axis."""
    M = image_to_probe_centered(W, H, (sp, sp))
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    pix = np.stack([u, v, np.zeros_like(u), np.ones_like(u)], -1).astype(float)
    frames, poses = [], []
    for i in range(n):
        T = se3.pose_from_mm_deg([1.0, -2.0, (i - n // 2) * step_mm, 0.0, 3.0, 2.0])
        p = (pix @ (T @ M).T)[..., :3]
        frames.append(_ramp(p).astype(np.float32))
        poses.append(T)
    return Sequence(np.stack(frames), {"ProbeToReference": np.stack(poses)}, pixel_spacing=(sp, sp)), M


def test_reconstruction_of_a_known_field():
    seq, M = _sweep(step_mm=0.5)
    vol, mask = reconstruct_volume(seq, M, 0.5e-3, "ProbeToReference", fill_holes=0, return_mask=True)
    # grid bounding box from the frames' corners
    W, H = seq.image_size
    corners = np.array([[0, 0, 0, 1], [W - 1, 0, 0, 1], [0, H - 1, 0, 1], [W - 1, H - 1, 0, 1]], float)
    pts = np.concatenate([(corners @ (T @ M).T)[:, :3] for T in seq.transforms["ProbeToReference"]])
    np.testing.assert_allclose(vol.origin, pts.min(0), atol=1e-12)
    assert np.all(vol.origin + vol.extent <= pts.max(0) + 1e-9)
    assert np.all(vol.origin + vol.extent >= pts.max(0) - 0.5e-3)
    # values where data landed equal the field at the voxel centres (linear splat of a ramp)
    k, j, i = np.nonzero(mask)
    centres = vol.origin + np.stack([i, j, k], -1) * vol.spacing
    err = np.abs(vol.data[mask] - _ramp(centres))  # grey levels; the ramp spans ~300
    assert mask.mean() > 0.5
    assert np.median(err) < 0.05  # inside the sweep the linear splat of a ramp is exact
    # at the sweep's faces samples lie on one side: off by ≤ |∇f| · half a voxel diagonal
    assert err.max() < 4.95 * 0.5 * np.sqrt(3) * 1.05
    near, mn = reconstruct_volume(seq, M, 0.5e-3, interpolation="nearest", fill_holes=0, return_mask=True)
    k, j, i = np.nonzero(mn)
    e_near = np.abs(near.data[mn] - _ramp(near.origin + np.stack([i, j, k], -1) * near.spacing))
    assert near.data.shape == vol.data.shape and np.median(e_near) < 1.0 and e_near.max() < 2.2


def test_hole_filling_closes_gaps_between_slices():
    seq, M = _sweep(step_mm=1.5, n=7)  # slices 3 voxels apart
    _, m0 = reconstruct_volume(seq, M, 0.5e-3, interpolation="nearest", fill_holes=0, return_mask=True)
    vol, m2 = reconstruct_volume(seq, M, 0.5e-3, interpolation="nearest", fill_holes=2, return_mask=True)
    core = (slice(3, -3), slice(3, -3), slice(3, -3))
    assert m0[core].mean() < 0.5
    assert m2[core].mean() > 0.97
    filled = m2 & ~m0
    k, j, i = np.nonzero(filled)
    centres = vol.origin + np.stack([i, j, k], -1) * vol.spacing
    assert np.median(np.abs(vol.data[filled] - _ramp(centres))) < 3.0


def test_reconstruction_input_errors():
    seq, M = _sweep(step_mm=0.5, n=3)
    with pytest.raises(SequenceError, match="metres per pixel"):
        reconstruct_volume(seq, M * 1e3, 0.5e-3)
    with pytest.raises(SequenceError, match="spacing must be > 0"):
        reconstruct_volume(seq, M, -1.0)
    with pytest.raises(SequenceError, match="max_voxels"):
        reconstruct_volume(seq, M, 1e-6)
    with pytest.raises(SequenceError, match="at least 2 voxels on every axis; use a spacing ≤"):
        reconstruct_volume(seq, M, 0.5)        # 500 mm voxels: one voxel per axis
    with pytest.raises(KeyError, match="ProbeToTracker"):
        reconstruct_volume(seq, M, 0.5e-3, "ProbeToTracker")


# ---------------------------------------------------------------------------------------
# PLUS's own data
# ---------------------------------------------------------------------------------------
@needs_spine
def test_reads_plus_spine_phantom_sequence():
    seq = read_sequence(SPINE / "SpinePhantomFreehand.igs.mha")
    assert seq.frames.shape == (21, 616, 820) and seq.frames.dtype == np.uint8
    assert sorted(seq.transforms) == ["ProbeToTracker", "ReferenceToTracker", "StylusToTracker"]
    assert all(seq.valid(n).all() for n in seq.transforms)
    assert np.all(np.diff(seq.timestamps) > 0) and seq.timestamps[0] == pytest.approx(215.102186)
    # first ProbeToTrackerTransform of the file, translation 172.641 mm
    np.testing.assert_allclose(seq.transforms["ProbeToTracker"][0, :3, 3], [0.172641, -0.0980022, -0.0220262])
    assert seq.header["UltrasoundImageOrientation"] == "MFA"


@needs_spine
def test_reconstruction_matches_plus(tmp_path):
    import SimpleITK as sitk

    seq = read_sequence(SPINE / "SpinePhantomFreehand.igs.mha")
    I2P = matrix_from_plus(PLUS_SPINE_IMAGE_TO_PROBE_MM, "ImageToProbe")
    vol = reconstruct_volume(seq, I2P, 0.5e-3, "ProbeToTracker", reference="Reference")
    ref = sitk.ReadImage(str(SPINE / "SpinePhantomFreehandReconstructed.mha"))
    plus = sitk.GetArrayFromImage(ref).astype(np.float64)
    assert vol.data.shape == plus.shape  # (104, 106, 147)
    np.testing.assert_allclose(vol.origin * 1e3, ref.GetOrigin(), atol=0.01)
    np.testing.assert_allclose(vol.spacing * 1e3, ref.GetSpacing())
    ours = vol.data.astype(np.float64)
    both = (ours > 0) & (plus > 0)
    assert abs((ours > 0).mean() - (plus > 0).mean()) < 0.06  # PLUS: 0.29 of the grid
    assert both.sum() / ((ours > 0) | (plus > 0)).sum() > 0.8
    assert np.corrcoef(ours[both], plus[both])[0, 1] > 0.95
    # the real file survives our writers
    for suffix in (".igs.mha", ".seq.nrrd"):
        back = read_sequence(write_sequence(tmp_path / f"spine{suffix}", seq))
        np.testing.assert_array_equal(back.frames, seq.frames)
        for name in seq.transforms:
            np.testing.assert_allclose(back.transforms[name], seq.transforms[name], atol=1e-15)
        np.testing.assert_array_equal(back.timestamps, seq.timestamps)


# ---------------------------------------------------------------------------------------
# what PLUS's readers do (issue 14, item 5): synthetic files in PLUS's layouts, then PLUS's
# own test recordings when the shared data folder is present
# ---------------------------------------------------------------------------------------
def _plus_nrrd(path, frames, orientation="UN", fields=None):
    """A NRRD in PLUS's flavour (lower-case spaced keys, per-frame 'Status')."""
    import nrrd

    hdr = {"kinds": ["domain", "domain", "list"], "space dimension": 2,
           "space directions": np.array([[0.2, 0.0], [0.0, 0.3], [np.nan, np.nan]]),
           "encoding": "raw", "ultrasound image orientation": orientation,
           "ultrasound image type": "BRIGHTNESS", **(fields or {})}
    nrrd.write(str(path), frames, hdr, index_order="C")
    return path


def _mha_text(path, dims, etype="MET_UCHAR", kinds="domain domain list", data=b"", extra=(), datafile="LOCAL"):
    lines = ["ObjectType = Image", f"NDims = {len(dims)}", "BinaryData = True", "BinaryDataByteOrderMSB = False",
             "CompressedData = False", f"DimSize = {' '.join(map(str, dims))}"]
    lines += [f"Kinds = {kinds}"] if kinds else []
    lines += ["ElementSpacing = 0.2 0.3 1", f"ElementType = {etype}", *extra, f"ElementDataFile = {datafile}"]
    path.write_bytes(("\n".join(lines) + "\n").encode() + data)
    return path


def test_nrrd_orientation_key_status_and_absent_transform_status(tmp_path):
    frames = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4)
    T = "1 0 0 10 0 1 0 20 0 0 1 30 0 0 0 1"
    p = _plus_nrrd(tmp_path / "un.igs.nrrd", frames, "UN", {
        "Seq_Frame0000_ProbeToTrackerTransform": T, "Seq_Frame0000_ProbeToTrackerTransformStatus": "OK",
        "Seq_Frame0000_Status": "OK", "Seq_Frame0001_ProbeToTrackerTransform": T,   # no status: INVALID
        "Seq_Frame0001_Status": "INVALID"})
    seq = read_sequence(p)
    np.testing.assert_array_equal(seq.frames, frames[:, ::-1, ::-1])     # UN → MF, as PLUS flips it
    assert seq.header["UltrasoundImageOrientation"] == "MF"
    assert seq.header["UltrasoundImageType"] == "BRIGHTNESS"
    assert list(seq.image_status) == ["OK", "INVALID"] and seq.frame_fields == [{}, {}]
    assert list(seq.transform_status["ProbeToTracker"]) == ["OK", "INVALID"]
    assert seq.valid("ProbeToTracker").tolist() == [True, False]
    np.testing.assert_allclose(seq.transforms["ProbeToTracker"][1, :3, 3], [0.01, 0.02, 0.03])
    # written back in PLUS's flavour, and read again the same
    out = write_sequence(tmp_path / "back.seq.nrrd", seq)
    text = out.read_bytes().split(b"\n\n")[0].decode()
    assert "ultrasound image orientation:=MF" in text and "Seq_Frame0001_Status:=INVALID" in text
    back = read_sequence(out)
    np.testing.assert_array_equal(back.frames, seq.frames)
    assert list(back.image_status) == ["OK", "INVALID"]
    assert list(back.transform_status["ProbeToTracker"]) == ["OK", "INVALID"]
    raw = read_sequence(p, orientation=None)
    np.testing.assert_array_equal(raw.frames, frames)
    assert raw.header["UltrasoundImageOrientation"] == "UN"


def test_tracker_buffer_without_pixels_reads_and_writes_back(tmp_path):
    T = "0 -1 0 5 1 0 0 -7 0 0 1 2.5 0 0 0 1"
    extra = ["UltrasoundImageOrientation = XX", "UltrasoundImageType = XX"]
    for i in range(3):
        extra += [f"Seq_Frame{i:04d}_ProbeToTrackerTransform = {T}", f"Seq_Frame{i:04d}_Timestamp = {i * 0.5}",
                  f"Seq_Frame{i:04d}_ImageStatus = INVALID"]
        if i != 1:
            extra.append(f"Seq_Frame{i:04d}_ProbeToTrackerTransformStatus = OK")
    p = _mha_text(tmp_path / "tracker.igs.mha", (0, 0, 3), "MET_OTHER", extra=extra)
    seq = read_sequence(p)
    assert seq.frames.shape == (3, 0, 0) and seq.n_frames == 3
    assert seq.header["UltrasoundImageOrientation"] == "XX"
    assert list(seq.transform_status["ProbeToTracker"]) == ["OK", "INVALID", "OK"]
    np.testing.assert_allclose(seq.transforms["ProbeToTracker"][0, :3, 3], [0.005, -0.007, 0.0025])
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.5, 1.0])
    for suffix in (".igs.mha", ".seq.nrrd"):
        back = read_sequence(write_sequence(tmp_path / f"b{suffix}", seq))
        assert back.frames.shape == (3, 0, 0)
        np.testing.assert_allclose(back.transforms["ProbeToTracker"], seq.transforms["ProbeToTracker"], atol=1e-15)
        assert list(back.transform_status["ProbeToTracker"]) == ["OK", "INVALID", "OK"]
        assert list(back.image_status) == ["INVALID"] * 3


def test_line_major_data_is_read_with_its_orientation(tmp_path):
    # NM: 2 scan lines (rows) of 5 samples (columns), samples stored far → near
    data = np.arange(10, dtype="<i2").reshape(1, 2, 5)
    extra = ["UltrasoundImageOrientation = NM", "UltrasoundImageType = RF_REAL", "Seq_Frame0000_Timestamp = 1"]
    p = _mha_text(tmp_path / "rf.igs.mha", (5, 2, 1), "MET_SHORT", data=data.tobytes(), extra=extra)
    seq = read_sequence(p)
    assert seq.frames.shape == (1, 5, 2) and seq.frames.dtype == np.int16   # rows = depth
    np.testing.assert_array_equal(seq.frames[0], data[0, :, ::-1].T)     # NM → FM (flip), then transposed
    np.testing.assert_allclose(seq.pixel_spacing, [0.3e-3, 0.2e-3])      # the axes swapped too
    assert seq.header["UltrasoundImageOrientation"] == "MF"
    back = read_sequence(write_sequence(tmp_path / "b.igs.mha", seq))
    np.testing.assert_array_equal(back.frames, seq.frames)
    np.testing.assert_array_equal(read_sequence(p, orientation=None).frames, data)
    with pytest.raises(SequenceError, match="'QQ' not understood.*FM, NM"):
        read_sequence(_mha_text(tmp_path / "q.igs.mha", (5, 2, 1), "MET_SHORT", data=data.tobytes(),
                                extra=["UltrasoundImageOrientation = QQ", "Seq_Frame0000_Timestamp = 1"]))


def test_kinds_a_volume_is_not_a_stack_of_frames(tmp_path):
    vol = np.zeros((4, 3, 2), np.uint8)
    p = _mha_text(tmp_path / "vol.mha", (2, 3, 4), kinds="domain domain domain", data=vol.tobytes())
    with pytest.raises(SequenceError, match="vol.mha.*Kinds domain domain domain: a 3-D volume.*load_volume"):
        read_sequence(p)
    p = _mha_text(tmp_path / "plain.mha", (2, 3, 4), kinds=None, data=vol.tobytes())
    with pytest.raises(SequenceError, match="plain.mha.*without per-frame fields.*a volume"):
        read_sequence(p)
    import nrrd

    nrrd.write(str(tmp_path / "vol.nrrd"), vol, {"kinds": ["domain"] * 3}, index_order="C")
    with pytest.raises(SequenceError, match="vol.nrrd.*kinds domain domain domain: a 3-D volume"):
        read_sequence(tmp_path / "vol.nrrd")


def test_a_missing_data_file_is_named(tmp_path):
    p = _mha_text(tmp_path / "seq.mhd", (2, 2, 1), datafile="seq_frames.raw",
                  extra=["Seq_Frame0000_Timestamp = 1"])
    with pytest.raises(SequenceError, match=r"seq.mhd: ElementDataFile = seq_frames.raw: the data file .*"
                                            r"seq_frames.raw does not exist"):
        read_sequence(p)
    (tmp_path / "seq_frames.raw").write_bytes(bytes([1, 2, 3, 4]))
    assert read_sequence(p).frames.tolist() == [[[1, 2], [3, 4]]]
    (tmp_path / "seq_frames.raw").write_bytes(bytes([1, 2]))
    with pytest.raises(SequenceError, match="2 bytes of pixel data, expected 4"):
        read_sequence(p)
    (tmp_path / "d.nhdr").write_text("NRRD0004\ntype: uint8\ndimension: 3\nsizes: 2 2 1\n"
                                     "kinds: domain domain list\nencoding: raw\ndata file: d_frames.raw\n")
    with pytest.raises(SequenceError, match=r"d.nhdr: data file: d_frames.raw: the data file .*d_frames.raw"):
        read_sequence(tmp_path / "d.nhdr")


def test_reconstruction_clip_grid_is_plus_and_none_is_an_error():
    seq, M = _sweep(step_mm=0.5, n=5)
    clip = (5, 4, 30, 20)
    vol = reconstruct_volume(seq, M, 0.5e-3, clip=clip, fill_holes=0)
    # PLUS's AddImageToExtent: corners (u, v) and (u + w, v + h), not (u + w − 1, v + h − 1)
    c = np.array([[5, 4, 0, 1], [35, 4, 0, 1], [5, 24, 0, 1], [35, 24, 0, 1]], float)
    pts = np.concatenate([(c @ (T @ M).T)[:, :3] for T in seq.transforms["ProbeToReference"]])
    lo, hi = pts.min(0), pts.max(0)
    np.testing.assert_allclose(vol.origin, lo, atol=1e-12)
    assert vol.shape_xyz == tuple(int(x) for x in np.floor((hi - lo) / 0.5e-3 + 1e-9) + 1)
    with pytest.raises(SequenceError, match="image_to_probe is None.*no ImageToProbe transform.*matrix_from_plus"):
        reconstruct_volume(seq, None, 0.5e-3)
    with_cal = Sequence(seq.frames, {**seq.transforms, "ImageToProbe": M}, pixel_spacing=seq.pixel_spacing)
    a = reconstruct_volume(with_cal, None, 0.5e-3, fill_holes=0)
    b = reconstruct_volume(seq, M, 0.5e-3, fill_holes=0)
    np.testing.assert_array_equal(a.data, b.data)


def _shared_recordings():
    from conftest import shared_data_dir

    d = shared_data_dir()
    return None if d is None or not (d / "plus_testimages").is_dir() else d / "plus_testimages"


PLUS_TEST = _shared_recordings()
needs_plus_test = pytest.mark.skipif(PLUS_TEST is None, reason="../shared/data/plus_testimages not present")

#: what each of PLUS's test recordings holds: frames (n, rows, columns) after reading (MF),
#: dtype, the orientation in the file and after, transforms, image status counts
PLUS_RECORDINGS = {
    "NrrdSample.igs.nrrd": ((1, 256, 256), np.int16, "MFA", "MFA", [], {"OK": 1}),
    "NwirePhantomFreehand.igs.nrrd": ((97, 616, 820), np.uint8, "MFA", "MFA",
                                      ["ProbeToTracker", "ReferenceToTracker", "StylusToTracker"], {"OK": 97}),
    "ReferenceToRASCalibration.igs.mha": ((93, 0, 0), np.uint8, "XX", "XX",
                                          ["ReferenceToTracker", "StylusToTracker"], {"INVALID": 93}),
    "SyntheticTrackerBuffer20.igs.mha": ((20, 1, 1), np.uint8, "MFA", "MFA", ["ToolToTracker"], {"OK": 20}),
    "UltrasonixLinearRfData.igs.mha": ((1, 2080, 256), np.int16, "NM", "MF", [], {"OK": 1}),
    "WaterTankBottomTranslationTrackerBuffer-trimmed.igs.mha": (
        (801, 0, 0), np.uint8, "XX", "XX", ["ProbeToTracker", "ReferenceToTracker", "StylusToTracker"],
        {"INVALID": 801}),
}


def _same(a: Sequence, b: Sequence) -> None:
    assert a.frames.dtype == b.frames.dtype
    np.testing.assert_array_equal(a.frames, b.frames)
    assert sorted(a.transforms) == sorted(b.transforms)
    for k in a.transforms:
        np.testing.assert_allclose(a.transforms[k], b.transforms[k], rtol=0, atol=1e-15)
        assert list(a.transform_status[k]) == list(b.transform_status[k])
    assert list(a.image_status) == list(b.image_status)
    np.testing.assert_array_equal(a.timestamps, b.timestamps)
    np.testing.assert_allclose(a.pixel_spacing, b.pixel_spacing)
    assert a.header.get("UltrasoundImageOrientation") == b.header.get("UltrasoundImageOrientation")
    assert a.frame_fields == b.frame_fields


@needs_plus_test
@pytest.mark.parametrize("name", sorted(PLUS_RECORDINGS))
def test_every_plus_test_recording_reads_and_writes_back(name, tmp_path):
    shape, dtype, o_file, o_read, tnames, img_status = PLUS_RECORDINGS[name]
    seq = read_sequence(PLUS_TEST / name)
    assert seq.frames.shape == shape and seq.frames.dtype == dtype
    assert sorted(seq.transforms) == tnames
    assert seq.header["UltrasoundImageOrientation"] == o_read
    assert read_sequence(PLUS_TEST / name, orientation=None).header["UltrasoundImageOrientation"] == o_file
    got = dict(zip(*np.unique(seq.image_status.astype(str), return_counts=True)))
    assert {k: int(v) for k, v in got.items()} == img_status
    for tn in tnames:   # every transform of these files has its status, all finite
        assert np.all(np.isfinite(seq.transforms[tn]))
    if name == "NwirePhantomFreehand.igs.nrrd":
        assert not seq.valid("StylusToTracker").any() and seq.valid("ProbeToTracker").all()
        np.testing.assert_allclose(seq.transforms["ProbeToTracker"][0, :3, 3], [-0.190886, -0.0980911, -1.94907])
    if name == "SyntheticTrackerBuffer20.igs.mha":
        np.testing.assert_allclose(seq.transforms["ToolToTracker"][:3, 2, 3], [0.030, 0.031, 0.032])
        assert seq.frame_fields[0] == {"FrameNumber": "1", "UnfilteredTimestamp": "1.0"}
    if name == "UltrasonixLinearRfData.igs.mha":   # NM → MF: rows are the 2080 samples along depth
        raw = read_sequence(PLUS_TEST / name, orientation=None)
        np.testing.assert_array_equal(seq.frames[0], raw.frames[0][:, ::-1].T)
    for suffix in (".igs.mha", ".seq.nrrd"):
        _same(read_sequence(write_sequence(tmp_path / f"back{suffix}", seq)), seq)


@needs_plus_test
@pytest.mark.parametrize("name", ["SyntheticTrackerBuffer20.igs.mha", "ReferenceToRASCalibration.igs.mha",
                                  "WaterTankBottomTranslationTrackerBuffer-trimmed.igs.mha"])
def test_reconstruct_refuses_a_tracker_buffer_before_asking_for_a_calibration(name, tmp_path, capsys):
    """Frames of 1 × 1 or 0 × 0 pixels are no image sweep: `reconstruct` says so (exit 2) even
    with a --pixel-size, instead of asking for the ImageToProbe of a '0 × 0 pixels' image."""
    from sonoservo.cli import main

    for extra in ([], ["--pixel-size", "0.2"]):
        assert main(["reconstruct", str(PLUS_TEST / name), "--out", str(tmp_path / "v.mha"), *extra]) == 2
        err = capsys.readouterr().err
        assert "a tracker buffer, not an image sweep" in err and "Traceback" not in err
    assert not (tmp_path / "v.mha").exists()


def test_a_transform_that_is_not_rigid_is_refused_unless_its_frame_is_invalid():
    """A tracked pose with a scale (m00 = 5), or a pixel transform with a shear or a bad last row,
    would be reconstructed or replayed as if it were a pose; only frames with status OK count."""
    n = 3
    frames = np.zeros((n, 4, 4), np.uint8)
    P = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    P[1, 0, 0] = 5.0
    with pytest.raises(SequenceError, match=r"'ProbeToReference', frame 1: its rotation part is not a rotation"):
        Sequence(frames, {"ProbeToReference": P})
    Sequence(frames, {"ProbeToReference": P}, {"ProbeToReference": np.array(["OK", "INVALID", "OK"])})
    I2P = np.diag([0.2, -0.2, 0.2, 1.0])          # a pixel spacing and a flip: a pixel transform may have them
    Sequence(frames, {"ImageToProbe": I2P})
    sheared = I2P.copy()
    sheared[0, 1] = 0.1
    with pytest.raises(SequenceError, match=r"'ImageToProbe', frame 0: its columns are not orthogonal"):
        Sequence(frames, {"ImageToProbe": sheared})
    last = I2P.copy()
    last[3, 3] = 0.0
    with pytest.raises(SequenceError, match=r"last row is not \(0, 0, 0, 1\)"):
        Sequence(frames, {"ImageToProbe": last})
