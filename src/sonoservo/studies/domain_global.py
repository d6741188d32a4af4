"""The global-to-local pipeline in a convergence-domain study (:mod:`.domain`).

With ``DomainSettings.global_stage`` = ``"prior"`` (a prior volume of the region, e.g. from
``sonoservo sweep``) or ``"search"`` (the bounded search, no prior), each run of the study first
runs the far-start front end :func:`~sonoservo.tasks.global_stage.global_start` (docs/GLOBAL.md
§3): registration of the start image, pose move, NCC check, hand-over; the intensity law then
starts from the pose reached. The run's row records the stage (:data:`STAGE_COLUMNS`): the
simulated motion time of the stage (added to the time to converge; a prior-volume move that
the check discards counts twice, there and back, as global_start reports it), its computing time
(registration or search images, wall clock), the hand-over error (‖t‖ mm, ‖θu‖ deg) and whether the move was kept.

>>> from sonoservo.tasks.positioning import PositioningConfig
>>> empty_stage_row()["stage_kept"]
''
>>> check_global_stage("prior", None)
Traceback (most recent call last):
    ...
ValueError: global_stage 'prior' needs a prior volume (--prior-volume FILE)
"""

from __future__ import annotations

import threading

import numpy as np

__all__ = ["GLOBAL_STAGES", "STAGE_COLUMNS", "check_global_stage", "empty_stage_row", "run_stage"]

#: the front ends a study can run before the intensity law
GLOBAL_STAGES = ("none", "search", "prior")

#: the row fields of the stage (empty for a study without one)
STAGE_COLUMNS = ("stage_time_s", "stage_compute_s", "handover_mm", "handover_deg", "stage_kept")

_local = threading.local()


def check_global_stage(stage: str, prior) -> None:
    """ValueError unless ``stage`` is one of :data:`GLOBAL_STAGES` and a prior is given exactly
    when the stage is ``"prior"``."""
    if stage not in GLOBAL_STAGES:
        raise ValueError(f"global_stage must be one of {', '.join(GLOBAL_STAGES)}, got {stage!r}")
    if stage == "prior" and prior is None:
        raise ValueError("global_stage 'prior' needs a prior volume (--prior-volume FILE)")
    if stage != "prior" and prior is not None:
        raise ValueError(f"a prior volume was given but global_stage is {stage!r} (use 'prior')")


def empty_stage_row() -> dict:
    """The stage fields of a run without a global stage (NaN times, empty flag)."""
    return {"stage_time_s": float("nan"), "stage_compute_s": float("nan"), "handover_mm": float("nan"),
            "handover_deg": float("nan"), "stage_kept": ""}


def _registration(prior, prior_id: str):
    """The worker thread's SliceRegistration of ``prior`` (its pyramid is built once, ~2 s)."""
    from sonoservo.servo.registration import SliceRegistration
    from sonoservo.tasks.global_stage import GlobalConfig

    cache = getattr(_local, "reg", None)
    if cache is None or cache[0] != prior_id:
        cache = _local.reg = (prior_id, SliceRegistration(prior, GlobalConfig().registration))
    return cache[1]


def run_stage(volume, cfg, stage: str, prior=None, prior_id: str = "", box=None):
    """The global stage of one run: (the PositioningConfig that starts the law at the pose
    reached, its row fields :data:`STAGE_COLUMNS`). ``stage`` "none" returns ``cfg`` unchanged.

    volume : the rendering Volume; cfg : the run's PositioningConfig (2-D probe, free carrier);
    prior : the prior Volume (stage "prior"); prior_id : a key of its content (the registration's
    pyramid is cached per worker thread under it); box : (m, rad) the safety box of the move
    (None: :class:`~sonoservo.tasks.global_stage.GlobalConfig`'s default).
    """
    import time

    from sonoservo.tasks.global_stage import GlobalConfig, global_start

    check_global_stage(stage, prior)
    if stage == "none":
        return cfg, empty_stage_row()
    reg = _registration(prior, prior_id) if stage == "prior" else None
    t0 = time.perf_counter()
    new, info = global_start(volume, cfg, prior=reg, search=stage == "search",
                             stage_config=GlobalConfig(box=box) if box is not None else None)
    wall = time.perf_counter() - t0
    h = np.asarray(info["handover_error_mm_deg"], float)
    t_move = float(info.get("motion_time_s", 0.0))   # every move made, discarded ones there and back
    row = {"stage_time_s": t_move, "stage_compute_s": wall,
           "handover_mm": float(np.linalg.norm(h[:3])), "handover_deg": float(np.linalg.norm(h[3:])),
           "stage_kept": "yes" if info["kept"] else "no"}
    return new, row
