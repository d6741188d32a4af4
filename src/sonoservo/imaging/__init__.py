"""Imaging: the volume (:mod:`.volume`), probe geometries (:mod:`.probes`), the
renderer that slices a volume along a probe's frames (:mod:`.render`, its numba kernels
in :mod:`.render_kernels` and LLVM-IR intrinsics in :mod:`.render_ir`) and the B-mode
phantom generator (:mod:`.phantom`, with the tissues and label geometry in
:mod:`.anatomy` and the image formation in :mod:`.bmode`). First stage of the data
flow: volume → probe → image.
"""

from .volume import (  # noqa: F401
    Volume,
    VolumeError,
    load_volume,
    save_volume,
    SUPPORTED_SUFFIXES,
)
from .probes import (  # noqa: F401
    ROI,
    Probe2D,
    MotorizedProbe,
    MatrixProbe,
    Frames,
    ProbeError,
    geometry_mm,
)
from .render import (  # noqa: F401
    Rendered,
    render_frames,
    bspline_coefficients,
    frames_to_index,
    INTERPOLATIONS,
    EDGE_TOL,
)
from .anatomy import (  # noqa: F401
    Tissue,
    default_tissues,
    label_points,
)
from .bmode import log_compress  # noqa: F401
from .phantom import (  # noqa: F401
    FORMAT_VERSION,
    PhantomConfig,
    PhantomResult,
    cache_dir,
    cache_path,
    cached_phantom,
    default_phantom,
    generate_phantom,
)

__all__ = [
    "Volume",
    "VolumeError",
    "load_volume",
    "save_volume",
    "SUPPORTED_SUFFIXES",
    "ROI",
    "Probe2D",
    "MotorizedProbe",
    "MatrixProbe",
    "Frames",
    "ProbeError",
    "geometry_mm",
    "Rendered",
    "render_frames",
    "bspline_coefficients",
    "frames_to_index",
    "INTERPOLATIONS",
    "EDGE_TOL",
    "FORMAT_VERSION",
    "PhantomConfig",
    "PhantomResult",
    "Tissue",
    "cache_dir",
    "cache_path",
    "cached_phantom",
    "default_phantom",
    "default_tissues",
    "generate_phantom",
    "label_points",
    "log_compress",
]
