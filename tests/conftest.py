"""Shared fixtures: small smooth and speckle volumes, the location of ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from sonoservo.imaging.volume import Volume

ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path | None:
    """../shared/data beside the clone (CI layout), or $SONOSERVO_SHARED/data."""
    cands = []
    if os.environ.get("SONOSERVO_SHARED"):
        cands.append(Path(os.environ["SONOSERVO_SHARED"]) / "data")
    cands += [ROOT.parent / "shared" / "data", Path("/work/shared/data")]
    for c in cands:
        if c.is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def smooth_volume() -> Volume:
    """A smooth random volume (0–255), 0.6 × 0.6 × 0.3 mm voxels, 60 × 60 × 90 (x, y, z)."""
    rng = np.random.default_rng(42)
    d = ndimage.gaussian_filter(rng.standard_normal((90, 60, 60)), (6, 3, 3))
    d = (d - d.min()) / (d.max() - d.min()) * 255.0
    return Volume(d.astype(np.float32), (0.6e-3, 0.6e-3, 0.3e-3))
