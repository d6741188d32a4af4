"""``sonoservo view``: what the paper's simulator showed — the probe image with its ROI and an
external 3-D view of two orthogonal central slices of the volume with the probe plane."""

from __future__ import annotations

import numpy as np

from sonoservo.se3 import parse_pose, pose_from_mm_deg
from sonoservo.cli import _common as C


def register(sub):
    p = sub.add_parser(
        "view",
        help="render a probe view and an external 3-D view of the volume and the probe plane",
        description="Renders the image a 2-D probe sees at --pose (probe origin in the volume frame, "
                    "mm, and θu orientation, degrees) by cubic interpolation, and draws it beside an "
                    "external view of the two orthogonal central slices of the volume with the probe plane.")
    C.add_volume_options(p)
    p.add_argument("--pose", default="0,0,0,0,0,0", metavar="X,Y,Z,RX,RY,RZ",
                   help="probe pose in the volume frame: mm and θu degrees (default: %(default)s)")
    p.add_argument("--image-size", default="250x250", metavar="WxH",
                   help="probe image size in pixels, width (u, lateral) x height (v, depth) (default: %(default)s)")
    p.add_argument("--pixel-size", default="0.6", metavar="MM[,MM]",
                   help="pixel size sx[,sy] in mm (default: %(default)s)")
    p.add_argument("--roi-size", default="100x150", metavar="WxH",
                   help="centred ROI size in pixels, width x height (default: %(default)s)")
    p.add_argument("--out", required=True, metavar="PNG", help="output figure (PNG)")
    p.add_argument("--image", default=None, metavar="FILE.npy",
                   help="also save the rendered probe image as float32 [row v, column u]")
    p.add_argument("--imaging", default="none", metavar="SPEC",
                   help="the simulated scanner's acquisition effects (as on positioning: e.g. shadow:rib, "
                        "gain:step=6dB, contact:loss=0.2, compression:stiffness=1000N/m) (default: none)")
    p.add_argument("--time", type=float, default=0.0, metavar="S",
                   help="the time of the image for time-dependent effects (gain drift, steps), s (default: 0)")
    p.add_argument("--force", type=float, default=None, metavar="NEWTONS",
                   help="the contact force for force-dependent effects (compression), N (default: none)")
    p.set_defaults(func=run)


def run(args) -> int:
    import math

    from sonoservo.features.sensor import FeatureConfig, Sensor
    from sonoservo.imaging.effects_spec import parse_imaging
    from sonoservo.imaging.probes import Probe2D
    from sonoservo.imaging.render import render_frames

    w, h = C.parse_size(args.image_size, "--image-size", minimum=3, maximum=C.MAX_IMAGE_SIDE)
    rw, rh = C.parse_size(args.roi_size, "--roi-size", minimum=3, maximum=C.MAX_IMAGE_SIDE)
    ps = C.parse_spacing(args.pixel_size, "--pixel-size", 2)
    C.check_output_file(args.out, "--out", (".png",))
    if args.image:
        C.check_output_file(args.image, "--image", (".npy",))
    if rw > w or rh > h:
        raise ValueError(f"--roi-size {args.roi_size}: larger than --image-size {args.image_size}; the ROI is part "
                         f"of the image")
    probe = Probe2D(width=w, height=h, pixel_size=ps, roi_size=(rw, rh))
    T = pose_from_mm_deg(parse_pose(args.pose, "--pose"))
    fx = parse_imaging(args.imaging)
    C.check_numbers(args, [("--time", math.isfinite, "a time in s"),
                           ("--force", lambda v: math.isfinite(v) and 0 <= v <= C.MAX_FORCE,
                            f"a contact force in [0, {C.MAX_FORCE:g}] N")])
    volume = C.load_volume_arg(args)
    r = render_frames(volume, T, probe.frames(full=True))
    img = r.images[0]
    if fx:   # the same effects as a task's sensor applies to its renders
        sensor = Sensor(volume, probe, FeatureConfig(gradient="filters", smoothing=(0.0,)), effects=fx)
        sensor.set_acquisition(args.time, args.force, 0.0 if args.force is not None else None)
        img = sensor.full_image(T)
    if args.image:
        np.save(args.image, img.astype(np.float32))
    draw_view(volume, probe, T, img, args.out, outside=r.outside)
    print(f"wrote {args.out}" + (f" and {args.image} ({h}x{w} float32, [v, u])" if args.image else "")
          + f"; {r.outside:.1%} of the image is outside the volume")
    return 0


def draw_view(volume, probe, T, img, path, outside=0.0):
    """The figure: probe image + ROI (left) and the 3-D external view (right)."""
    from sonoservo.tasks import plots

    plt = plots._plt()
    from matplotlib.patches import Rectangle

    fig = plt.figure(figsize=(12, 5.5))
    ax1 = fig.add_subplot(1, 2, 1)
    sx, sy = probe.pixel_size
    ext = [-(probe.u0 + 0.5) * sx * 1e3, (probe.u0 + 0.5) * sx * 1e3,
           (probe.v0 + 0.5) * sy * 1e3, -(probe.v0 + 0.5) * sy * 1e3]
    ax1.imshow(img, cmap="gray", vmin=0, vmax=255, extent=ext)
    roi = probe.roi
    x0, y0 = probe.pixel_xy(roi.u - 0.5, roi.v - 0.5)
    ax1.add_patch(Rectangle((x0 * 1e3, y0 * 1e3), roi.width * sx * 1e3, roi.height * sy * 1e3,
                            fill=False, ec="r", lw=1.5))
    ax1.set_xlabel("x_p (mm)")
    ax1.set_ylabel("y_p, depth (mm)")
    ax1.set_title(f"probe image ({outside:.0%} outside the volume)")

    ax = fig.add_subplot(1, 2, 2, projection="3d", computed_zorder=False)
    nx, ny, nz = volume.shape_xyz
    ci = volume.center_index
    step = max(1, max(nx, ny, nz) // 120)
    d = volume.data
    # slice k = centre (x–y plane) and slice i = centre (y–z plane)
    kc, ic = int(round(ci[2])), int(round(ci[0]))
    jj, ii = np.mgrid[0:ny:step, 0:nx:step]
    pts = volume.point_from_index(np.stack([ii, jj, np.full_like(ii, kc)], -1)) * 1e3
    cols = plt.cm.gray(np.clip(d[kc, ::step, ::step] / 255.0, 0, 1))
    ax.plot_surface(pts[..., 0], pts[..., 2], pts[..., 1], facecolors=cols, rstride=1, cstride=1,
                    shade=False, linewidth=0, antialiased=False)
    kk, jj2 = np.mgrid[0:nz:step, 0:ny:step]
    pts2 = volume.point_from_index(np.stack([np.full_like(kk, ic), jj2, kk], -1)) * 1e3
    cols2 = plt.cm.gray(np.clip(d[::step, ::step, ic] / 255.0, 0, 1))
    ax.plot_surface(pts2[..., 0], pts2[..., 2], pts2[..., 1], facecolors=cols2, rstride=1, cstride=1,
                    shade=False, linewidth=0, antialiased=False)
    # probe plane and ROI outline in the volume frame
    def corners(u_lo, v_lo, u_hi, v_hi):
        xs, ys = probe.pixel_xy(np.array([u_lo, u_hi, u_hi, u_lo, u_lo]),
                                np.array([v_lo, v_lo, v_hi, v_hi, v_lo]))
        P = np.stack([xs, ys, np.zeros(5), np.ones(5)])
        return (T @ P)[:3].T * 1e3

    for c, col, lw in ((corners(0, 0, probe.width - 1, probe.height - 1), "tab:blue", 2.0),
                       (corners(roi.u, roi.v, roi.u + roi.width - 1, roi.v + roi.height - 1), "r", 1.5)):
        ax.plot(c[:, 0], c[:, 2], c[:, 1], color=col, lw=lw, zorder=10)
    o = T[:3, 3] * 1e3
    ax.scatter([o[0]], [o[2]], [o[1]], color="tab:blue", s=15, zorder=11)
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    c = corners(0, 0, probe.width - 1, probe.height - 1)[:4]
    ax.add_collection3d(Poly3DCollection([c[:, [0, 2, 1]]], alpha=0.25, facecolor="tab:blue", zorder=9))
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z, elevation (mm)")
    ax.set_zlabel("y, depth (mm)")
    ax.invert_zaxis()
    ax.set_title("external view: central slices and the probe plane (blue), ROI (red)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
