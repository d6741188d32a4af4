"""Imaging: the volume (:mod:`.volume`), probe geometries (:mod:`.probes`), the
renderer that slices a volume along a probe's frames (:mod:`.render`, its numba kernels
in :mod:`.render_kernels` and LLVM-IR intrinsics in :mod:`.render_ir`) and the B-mode
phantom generator (:mod:`.phantom`, with the tissues and label geometry in
:mod:`.anatomy` and the image formation in :mod:`.bmode`), and the acquisition effects of a
real scanner applied to the rendered images (:mod:`.effects`, with the occluders and the
``--imaging`` text form in :mod:`.effects_spec`). First stage of the data flow: volume →
probe → image.
"""

from . import volume
from . import probes
from . import render
from . import anatomy
from . import bmode
from . import phantom
from . import effects_spec
from . import effects
from .volume import *  # noqa: F401,F403
from .probes import *  # noqa: F401,F403
from .render import *  # noqa: F401,F403
from .anatomy import *  # noqa: F401,F403
from .bmode import *  # noqa: F401,F403
from .phantom import *  # noqa: F401,F403
from .effects_spec import *  # noqa: F401,F403
from .effects import *  # noqa: F401,F403

__all__ = [*volume.__all__, *probes.__all__, *render.__all__, *anatomy.__all__, *bmode.__all__, *phantom.__all__,
           *effects_spec.__all__, *effects.__all__]
