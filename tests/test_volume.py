import re

import numpy as np
import pytest

from sonoservo.imaging.volume import Volume, VolumeError, load_volume, save_volume


@pytest.fixture
def vol():
    rng = np.random.default_rng(3)
    data = (rng.random((7, 5, 6)) * 255).astype(np.float32)
    c, s = np.cos(0.3), np.sin(0.3)
    direction = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return Volume(data, (0.6e-3, 0.5e-3, 0.3e-3), origin=(0.01, -0.02, 0.03), direction=direction)


@pytest.mark.parametrize("suffix", [".nrrd", ".mha", ".mhd", ".nii", ".nii.gz"])
def test_round_trip_keeps_data_spacing_origin_direction(tmp_path, vol, suffix):
    p = save_volume(vol, tmp_path / f"v{suffix}")
    back = load_volume(p)
    assert back.data.shape == vol.data.shape
    assert np.allclose(back.data, vol.data, atol=1e-5)
    assert np.allclose(back.spacing, vol.spacing, rtol=1e-6)
    assert np.allclose(back.origin, vol.origin, atol=1e-9)
    assert np.allclose(back.direction, vol.direction, atol=1e-6)


def test_uint8_save_and_range_error(tmp_path, vol):
    p = save_volume(vol, tmp_path / "v.nrrd", dtype=np.uint8)
    import SimpleITK as sitk

    assert sitk.ReadImage(str(p)).GetPixelID() == sitk.sitkUInt8
    bad = Volume(vol.data * 10, vol.spacing)
    with pytest.raises(VolumeError, match="outside the range"):
        save_volume(bad, tmp_path / "b.nrrd", dtype=np.uint8)


def test_spacing_is_mm_on_disk(tmp_path, vol):
    import SimpleITK as sitk

    p = save_volume(vol, tmp_path / "v.mha")
    assert np.allclose(sitk.ReadImage(str(p)).GetSpacing(), (0.6, 0.5, 0.3))


def test_volume_frame_centre(vol):
    # voxel (i, j, k) sits at ((i - (n_i - 1)/2) s_i, ...)
    nx, ny, nz = vol.shape_xyz
    assert (nx, ny, nz) == (6, 5, 7)
    p = vol.point_from_index([0, 0, 0])
    assert np.allclose(p, -np.array([2.5 * 0.6e-3, 2 * 0.5e-3, 3 * 0.3e-3]))
    assert np.allclose(vol.index_from_point([0, 0, 0]), [2.5, 2, 3])
    assert vol.contains(np.zeros(3)) and not vol.contains(np.array([1.0, 0, 0]))


def test_bad_inputs_name_the_problem(tmp_path):
    with pytest.raises(VolumeError, match="no such file"):
        load_volume(tmp_path / "missing.nrrd")
    junk = tmp_path / "junk.mha"
    junk.write_text("not an image")
    with pytest.raises(VolumeError, match="junk.mha"):
        load_volume(junk)
    with pytest.raises(VolumeError, match="unsupported file type"):
        load_volume(junk.with_suffix(".png")) if junk.with_suffix(".png").write_text("x") else None
    with pytest.raises(VolumeError, match="3-D"):
        Volume(np.zeros((4, 4), np.float32), (1e-3, 1e-3, 1e-3))
    with pytest.raises(VolumeError, match="spacing"):
        Volume(np.zeros((4, 4, 4), np.float32), (1e-3, 0, 1e-3))
    d = np.zeros((4, 4, 4), np.float32)
    d[1, 1, 1] = np.nan
    with pytest.raises(VolumeError, match="non-finite"):
        Volume(d, (1e-3, 1e-3, 1e-3))
    with pytest.raises(VolumeError, match="pixel type"):
        Volume(np.zeros((4, 4, 4), np.complex64), (1e-3, 1e-3, 1e-3))
    # finite doubles beyond float32 (the volume's type) would turn into inf: refused, named
    with pytest.raises(VolumeError, match="exceed the float32 range"):
        Volume(np.full((4, 4, 4), 1e300), (1e-3, 1e-3, 1e-3))


_MHA = ("ObjectType = Image\nNDims = 3\nDimSize = 6 5 4\nElementType = MET_UCHAR\nElementSpacing = 0.5 0.5 0.5\n"
        "{extra}ElementDataFile = LOCAL\n")
_NRRD = "NRRD0004\ntype: uint8\ndimension: 3\nsizes: 6 5 4\nencoding: raw\n{extra}\n\n"


@pytest.mark.parametrize("suffix, extra, words", [
    (".mha", "Offset = nan 0 0\n", "Offset = 'nan 0 0', expected finite numbers"),   # ITK reads it as 0
    (".mha", "Offset = 1e308 0 0\n", "more than 100 m"),
    (".mha", "TransformMatrix = 1 0 0 0 0 0 0 0 1\n", "is singular"),
    (".mha", "TransformMatrix = 1 0 0 0.7 0.7 0 0 0 1\n", "not a rotation"),
    (".nrrd", "space: left-posterior-superior\nspace directions: (0.5,0,0) (0.35,0.35,0) (0,0,0.5)\n"
              "space origin: (0,0,0)", "not a rotation"),
    (".nrrd", "space: left-posterior-superior\nspace directions: (0.5,0,0) none (0,0,0.5)\nspace origin: (0,0,0)",
     "not spatial"),   # ITK gives the axis 1 mm
])
def test_a_header_that_itk_would_read_wrongly_is_refused(tmp_path, suffix, extra, words):
    head = (_MHA if suffix == ".mha" else _NRRD).format(extra=extra).encode()
    p = tmp_path / f"v{suffix}"
    p.write_bytes(head + bytes(range(120)))
    with pytest.raises(VolumeError, match=re.escape(words)) as e:
        load_volume(p)
    assert str(p) in str(e.value)
    p.write_bytes((_MHA if suffix == ".mha" else _NRRD).format(extra="").encode() + bytes(range(120)))
    assert load_volume(p).data.shape == (4, 5, 6)   # the same file with a plain header is read


def test_2d_file_and_vector_file_rejected(tmp_path):
    import SimpleITK as sitk

    p2 = tmp_path / "img2d.mha"
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((5, 5), np.uint8)), str(p2))
    with pytest.raises(VolumeError, match="3-D image is expected"):
        load_volume(p2)
    pv = tmp_path / "vec.mha"
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((3, 5, 5, 3), np.uint8), isVector=True), str(pv))
    with pytest.raises(VolumeError, match="components per pixel"):
        load_volume(pv)
    p0 = tmp_path / "zero.mha"
    img = sitk.GetImageFromArray(np.zeros((3, 5, 5), np.uint8))
    p0.write_bytes(b"")
    with pytest.raises(VolumeError, match="zero.mha"):
        load_volume(p0)
