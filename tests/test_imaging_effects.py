"""Acquisition effects (sonoservo.imaging.effects, docs/MODEL.md §10): each effect does what its
equation says, is absent when switched off, reaches every frame the sensor renders, and the
``--imaging`` text form round-trips and names the profile and key of a bad value."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig, Sensor, make_sensor
from sonoservo.imaging.effects import (TGC, Compression, ContactLoss, GainDrift, GainStep, ImagingEffects, Shadow,
                                       contact_state)
from sonoservo.imaging.effects_spec import Occluder, attenuation_volume, parse_imaging
from sonoservo.imaging.phantom import PhantomConfig, generate_phantom
from sonoservo.imaging.probes import MatrixProbe, Probe2D
from sonoservo.imaging.volume import Volume

SP = 0.5e-3
K = 255.0 / 60.0          # grey per dB at DR = 60 dB
RAW = FeatureConfig(smoothing=(0.0,), prefilter="image")


def _volume(value=100.0, n=(64, 64, 32)) -> Volume:
    return Volume(np.full(n[::-1], value, np.float32), (SP, SP, SP))


def _probe(**kw) -> Probe2D:
    return Probe2D(**{"width": 40, "height": 50, "pixel_size": (SP, SP), "roi_size": (20, 24), **kw})


def _full(vol, fx, T=None, probe=None, **state):
    s = make_sensor(vol, "2d", RAW, probe=probe or _probe(), effects=fx)
    if state:
        s.set_acquisition(**state)
    return s.full_image(np.eye(4) if T is None else T)


def _face_y(probe) -> float:
    return -probe.v0 * probe.pixel_size[1]


# ---------------------------------------------------------------------------------------
# gain and TGC
# ---------------------------------------------------------------------------------------
def test_gain_step_shifts_grey_by_g_255_over_dr_and_saturates():
    vol = _volume(100.0)
    fx = ImagingEffects([GainStep(step_db=6.0, at_s=1.0)])
    base = _full(vol, None)
    assert np.array_equal(_full(vol, fx, t=0.5), base)          # before the step: unchanged
    after = _full(vol, fx, t=1.0)
    assert np.allclose(after - base, 6.0 * K, atol=1e-4)           # 25.5 grey
    sat = _full(_volume(240.0), ImagingEffects([GainStep(10.0)]), t=0.0)
    assert sat.max() == 255.0                                       # the display saturates


def test_gain_drift_follows_its_sinusoid():
    fx = ImagingEffects([GainDrift(drift_db=6.0, period_s=10.0)])
    for t, g in ((0.0, 0.0), (2.5, 6.0), (7.5, -6.0)):
        fx.set_state(t=t)
        assert fx.gain_db() == pytest.approx(g, abs=1e-9)
    vol = _volume(100.0)
    assert np.allclose(_full(vol, fx, t=7.5) - _full(vol, None), -6.0 * K, atol=1e-4)


def test_tgc_grows_with_depth_linear_and_convex():
    vol = _volume(60.0)
    fx = ImagingEffects([TGC(slope_db_per_m=200.0)])                # 2 dB/cm
    d = _full(vol, fx) - _full(vol, None)
    depth = SP * np.arange(d.shape[0])
    assert np.allclose(d, (200.0 * depth * K)[:, None], atol=1e-3)
    p = _probe(convex_radius=20e-3)
    d = _full(vol, fx, probe=p) - _full(vol, None, probe=p)
    x, y = p.pixel_xy(np.arange(p.width)[None, :], np.arange(p.height)[:, None])
    r = np.hypot(x, y - _face_y(p) + 20e-3) - 20e-3                   # radial depth from the face
    m = p.fan_mask()
    assert np.allclose(d[m], 200.0 * r[m] * K, atol=1e-3)


# ---------------------------------------------------------------------------------------
# shadow
# ---------------------------------------------------------------------------------------
FACE = 3.5e-3     # depth of the probe face (identity pose) below the first voxel row of _volume()
RIB = Occluder(depth=FACE + 4e-3, width=6e-3, height=2e-3, attenuation_db_m=4000.0)   # 3–5 mm below the face


def _columns_darkened(img, base, row):
    return np.flatnonzero(base[row] - img[row] > 20.0)


def test_shadow_darkens_behind_the_occluder_only_and_moves_with_tilt():
    vol = _volume(150.0)
    fx = ImagingEffects([Shadow(occluders=(RIB,), bright=None)])
    base, img = _full(vol, None), _full(vol, fx)
    top = int(round((4e-3 - RIB.height / 2) / SP)) - 2               # rows before the occluder
    assert np.array_equal(img[:top], base[:top])
    cols = _columns_darkened(img, base, 40)
    centre = _probe().u0
    assert cols.size > 0 and abs(cols.mean() - centre) < 1.0 and cols.size <= 6e-3 / SP + 2
    assert np.array_equal(img[:, :int(centre) - 8], base[:, :int(centre) - 8])   # columns away: unchanged
    # the full two-way attenuation through the 2 mm section on the centre line
    assert base[45, int(centre)] - img[45, int(centre)] == pytest.approx(2 * 4000 * 2e-3 * K, rel=0.05)
    # tilted by 20° about z_p (about the image centre, 8 mm below the occluder) the occluder is
    # seen elsewhere and its shadow stays along the image's scan lines: it moves with the view
    T = se3.pose_from_vector(np.array([0, 0, 0, 0, 0, np.deg2rad(20)]))
    base2, img2 = _full(vol, None, T), _full(vol, fx, T)
    c_shallow, c_deep = _columns_darkened(img2, base2, 15), _columns_darkened(img2, base2, 45)
    assert c_deep.size > 0 and abs(c_deep.mean() - cols.mean()) > 3.0
    assert abs(c_deep.mean() - c_shallow.mean()) < 1.0               # along the beam, not along y_v


def test_shadow_lines_start_at_the_face_for_a_deep_window_and_the_occluder_is_bright():
    vol = _volume(150.0)
    fx = ImagingEffects([Shadow(occluders=(RIB,))])
    p = _probe(roi_offset=(0, 10))                                     # ROI far below the occluder
    s = make_sensor(vol, "2d", RAW, probe=p, effects=fx)
    assert s.frames.v_lo > 12                                         # the occluder: rows 6–10
    ob = s.observe(np.eye(4), gradient=False)
    full = s.full_image(np.eye(4))
    assert np.allclose(ob.image, full[p.roi.slices], atol=1e-3)
    assert ob.image.min() < 100.0                                      # the shadow reaches the ROI
    row = int(round((4e-3 - RIB.height / 2) / SP)) + 1
    assert full[row, int(p.u0)] > 200.0                                # the reflector itself is bright


def test_convex_shadow_follows_the_rays():
    vol = _volume(150.0)
    p = _probe(convex_radius=15e-3, convex_fov=np.deg2rad(80))
    fx = ImagingEffects([Shadow(occluders=(Occluder(depth=FACE + 3e-3, width=4e-3, height=2e-3, x=4e-3),),
                                bright=None)])
    base, img = _full(vol, None, probe=p), _full(vol, fx, probe=p)
    c1, c2 = _columns_darkened(img, base, 15), _columns_darkened(img, base, 45)
    assert c2.size > c1.size and c2.mean() > c1.mean() + 2          # widens and leans outward along the rays


def test_attenuation_volume_matches_the_primitive():
    vol = _volume()
    a = attenuation_volume((RIB,), vol)
    y0 = -(vol.shape_xyz[1] - 1) / 2 * SP
    j = int(round((y0 + RIB.depth - y0) / SP))
    i = (vol.shape_xyz[0] - 1) // 2
    assert a.data[:, j, i].min() == pytest.approx(4000.0) and a.data[:, 0, :].max() == 0.0


# ---------------------------------------------------------------------------------------
# contact loss
# ---------------------------------------------------------------------------------------
def test_contact_loss_replaces_the_fraction_of_columns_by_noise():
    vol = _volume(150.0)
    fx = ImagingEffects([ContactLoss(fraction=0.25, side="left", fade=0.0, noise=10.0)], seed=3)
    base, a = _full(vol, None), _full(vol, fx)
    W = base.shape[1]
    lost = np.flatnonzero(np.any(a != base, axis=0))
    assert lost.tolist() == list(range(W // 4))
    assert a[:, :W // 4].mean() == pytest.approx(10.0 * math.sqrt(2 / math.pi), rel=0.1)   # half-normal noise
    assert not np.array_equal(_full(vol, fx)[:, :W // 4], a[:, :W // 4])                 # fresh noise each image
    fx.reset()
    assert np.array_equal(_full(vol, fx), a)                                              # seeded
    right = _full(vol, ImagingEffects([ContactLoss(fraction=0.25, side="right", fade=0.0)]))
    assert np.array_equal(right[:, :3 * W // 4], base[:, :3 * W // 4])


def test_contact_loss_follows_tilt_and_force():
    vol = _volume(150.0)
    fx = ImagingEffects([ContactLoss(stiffness=1000.0, force_min=0.1, fade=0.0)])
    base = _full(vol, None)
    assert np.array_equal(_full(vol, fx, force=1.0, tilt=0.0), base)
    img = _full(vol, fx, force=1.0, tilt=0.2)         # +x side lifts: lost beyond ξ = δ/sin θ = 5.03 mm
    x, _ = _probe().pixel_xy(np.arange(40), 0)
    lost = np.any(img != base, axis=0)
    assert np.array_equal(lost, x > 1e-3 / math.sin(0.2))
    assert np.all(_full(vol, fx, force=0.05, tilt=0.0) != base)       # below force_min: all lost


def test_contact_state_gives_force_and_signed_tilt():
    from sonoservo.servo.force import ContactModel

    m = ContactModel(point=[0, 0, 0], normal=[0, -1, 0], stiffness=1000.0, tip_p=[0, 0, 0])
    T = se3.pose_from_vector(np.array([0, 2e-3, 0, 0, 0, 0.1]))
    f, th = contact_state(m, T)
    assert f == pytest.approx(2.0) and th == pytest.approx(-0.1)      # +θ about z_p sinks the +x_p end
    tip_x = T[:3, :3] @ [5e-3, 0, 0] + T[:3, 3]
    assert (m.normal @ (m.point - tip_x)) == pytest.approx(2e-3 - 5e-3 * math.sin(th))


# ---------------------------------------------------------------------------------------
# compression
# ---------------------------------------------------------------------------------------
def _line_volume(probe, depths):
    nx, ny, nz = 64, 90, 16
    ys = (np.arange(ny) - (ny - 1) / 2) * SP
    prof = np.zeros(ny)
    for d in depths:
        prof += 200.0 * np.exp(-0.5 * ((ys - (_face_y(probe) + d)) / 0.6e-3) ** 2)
    return Volume(np.broadcast_to(prof[None, :, None], (nz, ny, nx)).astype(np.float32).copy(), (SP, SP, SP))


def _peaks(img, depths):
    prof = img[:, 10:30].mean(1)
    out = []
    for d in depths:
        lo = max(1, int(d / SP) - 8)
        j = int(np.argmax(prof[lo:int(d / SP) + 9])) + lo
        a, b, c = prof[j - 1], prof[j], prof[j + 1]
        out.append((j + 0.5 * (a - c) / (a - 2 * b + c)) * SP)
    return np.array(out)


def test_compression_displaces_features_by_the_model_at_the_face_less_at_depth():
    p = _probe(height=90)
    depths = np.array([3e-3, 12e-3, 30e-3])
    vol = _line_volume(p, depths)
    comp = Compression(stiffness=1000.0, decay=10e-3)
    fx = ImagingEffects([comp])
    rigid = _peaks(_full(vol, None, probe=p), depths)
    shifts = {}
    for F in (2.0, 5.0):
        seen = _peaks(_full(vol, fx, probe=p, force=F), depths)
        delta = F / 1000.0
        predicted = delta * np.exp(-(rigid + delta) / 10e-3)
        assert np.allclose(seen - rigid, predicted, atol=0.08e-3), (F, seen - rigid, predicted)
        shifts[F] = seen - rigid
    assert np.all(np.diff(shifts[5.0]) < 0)                    # fades with depth
    assert np.all(shifts[5.0] > shifts[2.0])                    # grows with force
    assert np.array_equal(_full(vol, fx, probe=p, force=0.0), _full(vol, None, probe=p))


# ---------------------------------------------------------------------------------------
# sensor hook
# ---------------------------------------------------------------------------------------
def test_sensor_without_effects_is_unchanged_and_with_effects_differs(smooth_volume):
    cfg = FeatureConfig(smoothing=(1e-3,), gradient="filters")
    T = np.eye(4)
    ref = Sensor(smooth_volume, _probe(), cfg).observe(T)
    for fx in (None, parse_imaging("none")):
        s = make_sensor(smooth_volume, "2d", cfg, probe=_probe(), effects=fx)
        assert s.effects is None
        ob = s.observe(T)
        assert np.array_equal(ob.s, ref.s) and np.array_equal(ob.gz, ref.gz)
    s = make_sensor(smooth_volume, "2d", cfg, probe=_probe(), effects=parse_imaging("gain:step=3dB,at=1s"))
    rev = s.revision
    assert np.array_equal(s.observe(T).s, ref.s)
    s.set_acquisition(t=2.0)
    assert s.revision == rev
    assert not np.array_equal(s.observe(T).s, ref.s)


def test_effects_reach_the_parallel_stack_gradient_and_the_matrix_block():
    vol = _volume(80.0)
    cfg = FeatureConfig(smoothing=(0.0,), gradient="filters")
    fx = ImagingEffects([TGC(slope_db_per_m=100.0)])
    ob = make_sensor(vol, "2d", cfg, probe=_probe(), effects=fx).observe(np.eye(4))
    assert np.allclose(ob.gy, 100.0 * K, rtol=1e-3)             # d/dy of the depth ramp, grey/m
    assert np.allclose(ob.gx, 0.0, atol=1e-2) and np.allclose(ob.gz, 0.0, atol=1e-2)
    mp = MatrixProbe(width=12, height=10, depth=5, voxel_size=(SP, SP, SP))
    mcfg = FeatureConfig(smoothing=(0.0,), gradient="filters")
    a = make_sensor(vol, "matrix", mcfg, probe=mp).observe(np.eye(4)).s
    b = make_sensor(vol, "matrix", mcfg, probe=mp, effects=ImagingEffects([GainStep(-6.0)])).observe(np.eye(4)).s
    assert np.allclose(a - b, 6.0 * K, atol=1e-4)


def test_external_images_get_no_effects():
    s = Sensor.for_images((120, 100), (0.5e-3, 0.5e-3), FeatureConfig(smoothing=(1e-3,)), roi_size=(40, 60))
    assert s.effects is None
    s.set_acquisition(t=1.0, force=1.0)                       # harmless


# ---------------------------------------------------------------------------------------
# the phantom's occluder
# ---------------------------------------------------------------------------------------
def test_phantom_rib_option_is_off_by_default_and_paints_a_bright_rib():
    assert PhantomConfig.small().key() == PhantomConfig.small(occluder="none").key()
    assert "occluder" not in PhantomConfig.default().to_dict()
    assert all(t.name != "bone" for t in PhantomConfig.default().tissues)
    with pytest.raises(ValueError, match="occluder"):
        PhantomConfig.small(occluder="lung")
    cfg = PhantomConfig.small(shape=(64, 48, 12), occluder="rib")
    assert cfg.key() != PhantomConfig.small(shape=(64, 48, 12)).key()
    res = generate_phantom(cfg)
    (occ,) = cfg.occluders()
    att = attenuation_volume(cfg.occluders(), res.volume).data
    rib = att >= 0.5 * occ.attenuation_db_m
    bone = res.labels == cfg.tissue_index("bone")
    assert rib.sum() > 50 and (bone & rib).sum() > 0.8 * rib.sum()
    near = (att == 0) & (np.arange(48)[None, :, None] < 20) & (res.labels == cfg.tissue_index("soft_tissue"))
    assert res.volume.data[rib].mean() > res.volume.data[near].mean() + 20


# ---------------------------------------------------------------------------------------
# the text form
# ---------------------------------------------------------------------------------------
SPECS = ["gain:drift=6dB,period=10s", "gain:drift=-3dB,period=4s,phase=90deg", "gain:step=6dB,at=2s",
         "tgc:slope=0.5dB/cm", "tgc:slope=-1dB/cm,offset=2dB,at=1s", "shadow:rib", "shadow:rib,attenuation=20dB/cm",
         "shadow:depth=6mm,width=8mm,attenuation=30dB/cm", "shadow:needle,depth=10mm,width=1mm,angle=30deg,bright=none",
         "shadow:file=/tmp/att.nrrd", "contact:loss=0.2", "contact:loss=0.1,side=right,fade=2mm,force_min=0.2N",
         "contact:stiffness=1000N/m,slack=1mm", "compression:stiffness=1000N/m", "compression:stiffness=20kPa,decay=25mm",
         "gain:drift=6dB,period=10s+shadow:rib+contact:loss=0.2+compression:stiffness=2000N/m"]


def _same(a: ImagingEffects, b: ImagingEffects):
    assert [type(e) for e in a.effects] == [type(e) for e in b.effects]
    for x, y in zip(a.effects, b.effects):
        for k, v in x.params().items():
            w = y.params()[k]
            if isinstance(v, float):
                assert math.isclose(v, w, rel_tol=1e-9, abs_tol=1e-15), (k, v, w)
            elif isinstance(v, tuple):
                for o, q in zip(v, w):
                    assert all(math.isclose(getattr(o, f), getattr(q, f), rel_tol=1e-9, abs_tol=1e-15)
                               for f in ("depth", "width", "height", "x", "z", "angle", "attenuation_db_m"))
            else:
                assert v == w, (k, v, w)


@pytest.mark.parametrize("spec", SPECS)
def test_spec_round_trip(spec):
    fx = parse_imaging(spec)
    assert fx.effects
    _same(parse_imaging(fx.spec()), fx)


def test_none_is_no_effect():
    for s in ("none", "", None, "  NONE "):
        assert not parse_imaging(s).effects


@pytest.mark.parametrize("spec, words", [
    ("gain:step=60dB", ["gain", "step", "[-40, 40]"]),
    ("gain:step=6", ["gain", "step", "dB"]),
    ("gain:drift=3dB", ["gain", "period"]),
    ("gain:drift=3dB,period=0s", ["gain", "period", "(0"]),
    ("tgc:slope=1dB", ["tgc", "slope", "dB/cm"]),
    ("contact:loss=2", ["contact", "loss", "[0, 1]"]),
    ("contact:loss=0.2,side=top", ["contact", "side", "left or right"]),
    ("shadow:depth=6mm,colour=red", ["shadow", "colour"]),
    ("shadow:depth=6mm", ["shadow", "width"]),
    ("compression:decay=-1mm", ["compression", "decay"]),
    ("compression:stiffness=5", ["compression", "stiffness", "N/m"]),
    ("blur:sigma=1mm", ["blur"]),
    ("gain:step=1dB,step=2dB", ["gain", "step", "twice"]),
])
def test_bad_specs_name_the_profile_and_the_key(spec, words):
    with pytest.raises(ValueError) as e:
        parse_imaging(spec)
    for w in words:
        assert w in str(e.value), (w, str(e.value))


finite = dict(allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(st.floats(-40, 40, **finite), st.floats(0.01, 1e3, **finite), st.floats(-3, 3, **finite),
       st.floats(0, 1e3, **finite), st.floats(-2000, 2000, **finite), st.floats(0, 1, **finite),
       st.sampled_from(["left", "right"]), st.floats(10, 1e5, **finite), st.floats(1e-3, 0.5, **finite))
def test_spec_round_trip_property(g, period, phase, at, slope, frac, side, k, decay):
    fx = ImagingEffects([GainDrift(g, period, phase), GainStep(g, at), TGC(slope, at_s=at),
                         ContactLoss(fraction=frac, side=side), Compression(stiffness=k, decay=decay)])
    _same(parse_imaging(fx.spec()), fx)


def test_view_shows_the_imaging_effects(tmp_path):
    """`sonoservo view --imaging` renders the image a task's sensor sees: the rib's shadow
    darkens columns of the default phantom's image, a gain step after --time brightens it."""
    from sonoservo.cli import main

    def view(*extra):
        out = tmp_path / f"v{len(list(tmp_path.iterdir()))}.npy"
        assert main(["view", "--phantom-size", "small", "--image-size", "90x90", "--roi-size", "60x60",
                     "--out", str(out.with_suffix(".png")), "--image", str(out), *extra]) == 0
        return np.load(out)

    plain = view()
    shadow = view("--imaging", "shadow:rib")
    gain = view("--imaging", "gain:step=6dB,at=1s", "--time", "2")
    early = view("--imaging", "gain:step=6dB,at=1s", "--time", "0.5")
    cols = (plain - shadow).mean(axis=0)
    assert cols.max() > 20 and np.sort(cols)[len(cols) // 2] < 1.0   # some columns darkened, most not
    assert (gain - plain).mean() > 10 and np.allclose(early, np.clip(plain, 0, 255), atol=1e-3)


def test_compression_rows_above_the_window_do_not_count_as_outside():
    """Compression renders rows above the window (the tissue it pushes down); the fraction
    outside the volume is that of the window itself, as without the effect."""
    from sonoservo.features.sensor import FeatureConfig, make_sensor
    from sonoservo.imaging.effects_spec import parse_imaging
    from sonoservo.imaging.phantom import default_phantom
    from sonoservo.imaging.probes import Probe2D

    vol = default_phantom("small")
    fc = FeatureConfig(gradient="filters", smoothing=(0.0,))
    probe = Probe2D(width=90, height=90, roi_size=(60, 80))
    plain = make_sensor(vol, "2d", fc, probe=probe)
    comp = make_sensor(vol, "2d", fc, probe=probe, effects=parse_imaging("compression:stiffness=1000N/m"))
    comp.set_acquisition(0.0, 2.0, 0.0)
    T = np.eye(4)
    assert plain.observe(T, gradient=False).outside == 0.0
    assert comp.observe(T, gradient=False).outside == 0.0
