"""Imaging: the volume (:mod:`.volume`), probe geometries (:mod:`.probes`), the
renderer that slices a volume along a probe's frames (:mod:`.render`) and the B-mode
phantom generator (:mod:`.phantom`). First stage of the data flow: volume → probe → image.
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
from .phantom import (  # noqa: F401
    FORMAT_VERSION,
    PhantomConfig,
    PhantomResult,
    Tissue,
    cache_dir,
    cache_path,
    cached_phantom,
    default_phantom,
    default_tissues,
    generate_phantom,
    label_points,
    log_compress,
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
