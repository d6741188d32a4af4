"""``sonoservo phantom``: write the physics-based B-mode phantom (docs/MODEL.md §2) to a volume file.

CLI units: mm, MHz, dB; converted to SI once, here.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

DESCRIPTION = """\
Simulate the embedded B-mode phantom (a kidney in an abdominal phantom: skin, fat,
muscle, soft tissue, kidney cortex / medulla pyramids / renal sinus, two vessels) and
write it as an 8-bit volume. Axes: x lateral, y depth (row 0 at the transducer),
z elevation. The default volume is the paper's: 250 x 250 x 335 voxels of
0.6 x 0.6 x 0.3 mm. Results are cached ($SONOSERVO_CACHE or ~/.cache/sonoservo),
so writing the same phantom again is quick.
"""


#: the largest phantom --size, in voxels (512³: about 5 GB of work memory)
MAX_VOXELS = 512 ** 3


def _parse_size(text: str) -> tuple[str, tuple[int, int, int] | None]:
    from sonoservo.cli._common import parse_size

    t = str(text).strip().lower()
    if t in ("default", "small"):
        return t, None
    shape = parse_size(text, "--size", 3, minimum=4, maximum=4096, keywords=("default", "small"),
                       example="250x250x335")
    if int(np.prod(shape)) > MAX_VOXELS:
        raise ValueError(f"--size {text}: at most {MAX_VOXELS} voxels in all (e.g. 512x512x512; the default "
                         f"is 250x250x335), the simulation needs about 40 bytes per voxel")
    return "custom", shape


def _parse_mm3(text: str, option: str) -> tuple[float, float, float]:
    try:
        vals = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise ValueError(f"{option} {text!r}: expected three comma-separated numbers in mm") from None
    if len(vals) != 3 or not all(np.isfinite(vals)) or any(v <= 0 for v in vals):
        raise ValueError(f"{option} {text!r}: expected three positive numbers in mm, e.g. 0.6,0.6,0.3")
    return tuple(v * 1e-3 for v in vals)


def _suffix_ok(path: str) -> bool:
    from sonoservo.imaging.volume import SUPPORTED_SUFFIXES

    name = path.lower()
    return any(name.endswith(s) for s in SUPPORTED_SUFFIXES)


#: the number options that override a PhantomConfig field: (option, field, scale to SI, metavar, help)
_SCALARS = (
    ("--frequency", "center_frequency", 1e6, "MHZ", "centre frequency in MHz, sets the attenuation (default: 3.5)"),
    ("--dynamic-range", "dynamic_range_db", 1.0, "DB", "log-compression dynamic range in dB shown over 0-255 "
                                                       "(default: 60)"),
    ("--gain", "gain_db", 1.0, "DB", "display gain in dB: soft tissue's rms echo shows at 255*gain/DR (default: 30)"),
)


def build_config(args):
    """PhantomConfig from the parsed options (SI units)."""
    from sonoservo.imaging.phantom import PhantomConfig

    kind, shape = _parse_size(args.size)
    kw: dict = {"seed": int(args.seed)}
    if args.anatomy_seed is not None:
        kw["anatomy_seed"] = int(args.anatomy_seed)
    if shape is not None:
        kw["shape"] = shape
    if args.spacing is not None:
        kw["spacing"] = _parse_mm3(args.spacing, "--spacing")
    if args.psf is not None:
        ax, lat, el = _parse_mm3(args.psf, "--psf")
        kw.update(psf_axial=ax, psf_lateral=lat, psf_elevation=el)
    for option, field, scale, _, _ in _SCALARS:
        value = getattr(args, option[2:].replace("-", "_"))
        if value is not None:
            kw[field] = float(value) * scale
    if args.no_tgc:
        kw["tgc"] = False
    if args.no_attenuation:
        kw["attenuation"] = False
    if kind == "small":
        return PhantomConfig.small(**kw)
    return PhantomConfig.default(**kw)


def run(args) -> int:
    from sonoservo.imaging.phantom import cache_path, cached_phantom
    from sonoservo.imaging.volume import Volume, save_volume

    from sonoservo.cli._common import check_distinct_files, check_numbers, check_output_file, seed_rule

    check_numbers(args, [seed_rule("--seed"), seed_rule("--anatomy-seed")])
    if not _suffix_ok(args.out):
        raise ValueError(f"--out {args.out!r}: unsupported file type; use .nrrd, .nhdr, .mha, .mhd, .nii or .nii.gz")
    if args.labels is not None and not _suffix_ok(args.labels):
        raise ValueError(f"--labels {args.labels!r}: unsupported file type; use .nrrd, .mha, .nii(.gz)")
    cfg = build_config(args)
    check_distinct_files(("--out", args.out), ("--labels", args.labels))
    check_output_file(args.out, "--out")          # before the minute of generation
    if args.labels is not None:
        check_output_file(args.labels, "--labels")
    use_cache = not args.no_cache
    hit = use_cache and cache_path(cfg).is_file()
    t0 = time.perf_counter()
    vol, labels = cached_phantom(cfg, cache=use_cache, with_labels=True)
    dt = time.perf_counter() - t0
    out = save_volume(vol, args.out, dtype=np.uint8)
    nx, ny, nz = cfg.shape
    sp = np.array(cfg.spacing) * 1e3
    ext = vol.extent * 1e3
    how = f"from cache {cache_path(cfg)}" if hit else ("generated" + (", cached" if use_cache else ""))
    print(f"wrote {out}: {nx} x {ny} x {nz} voxels (x lateral, y depth, z elevation) of "
          f"{sp[0]:.3f} x {sp[1]:.3f} x {sp[2]:.3f} mm ({ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm), "
          f"uint8, seed {cfg.seed}; {dt:.1f} s ({how})")
    if args.labels is not None:
        lab = Volume(labels, vol.spacing, vol.origin, vol.direction, source="labels")
        lout = save_volume(lab, args.labels, dtype=np.uint8)
        names = ", ".join(f"{i}={t.name}" for i, t in enumerate(cfg.tissues))
        print(f"wrote {lout}: tissue labels ({names})")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "phantom", help="write the physics-based B-mode phantom volume (kidney in an abdominal phantom)",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, metavar="FILE",
                   help="output volume (.nrrd, .nhdr, .mha, .mhd, .nii, .nii.gz); 8-bit grey levels, "
                        "spacing written in mm")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the speckle and, unless --anatomy-seed is given, of the anatomical "
                        "jitter (default: %(default)s)")
    p.add_argument("--anatomy-seed", type=int, default=None,
                   help="seed of the anatomical jitter (default: same as --seed)")
    p.add_argument("--size", default="default", metavar="default|small|NXxNYxNZ",
                   help="'default' (250x250x335 voxels of 0.6x0.6x0.3 mm), 'small' (96x96x64 of 0.6 mm) "
                        "or NXxNYxNZ voxels: lateral x depth x elevation (anatomy scales with the extent; "
                        "default: %(default)s)")
    p.add_argument("--spacing", default=None, metavar="MM,MM,MM",
                   help="voxel size along x, y, z in mm (default: 0.6,0.6,0.3; small: 0.6,0.6,0.6)")
    p.add_argument("--psf", default=None, metavar="AX,LAT,ELEV",
                   help="PSF resolution, FWHM in mm along depth, lateral, elevation (default: 0.9,1.8,2.5)")
    for option, _, _, metavar, text in _SCALARS:
        p.add_argument(option, type=float, default=None, metavar=metavar, help=text)
    p.add_argument("--no-tgc", action="store_true", help="no time-gain compensation")
    p.add_argument("--no-attenuation", action="store_true", help="no depth attenuation")
    p.add_argument("--labels", default=None, metavar="FILE",
                   help="also write the tissue label map (uint8) to FILE")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the phantom cache")
    p.set_defaults(func=run)
