"""sonoservo — intensity-based ultrasound visual servoing (Nadeau & Krupa, IEEE T-RO 2013).

Data flow, one module per concept:
volume → probes → render → features (pre-filter, gradients, on-line estimator) →
interaction → control → tasks / robot → world (motion, noise, calibration) → volume.
"""

__version__ = "0.1.0"

from sonoservo.imaging.volume import Volume, VolumeError, load_volume, save_volume  # noqa: E402,F401
