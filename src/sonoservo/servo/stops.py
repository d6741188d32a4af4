"""Why a servo run (or a supervised robot) stopped. Every run ends with one of these."""

from __future__ import annotations

from enum import Enum

__all__ = ["StopReason", "SAFE_STOPS"]


class StopReason(str, Enum):
    """Reason a servo loop ended; the value is the string written to result.json."""

    CONVERGED = "converged"                  # visual error and velocity below thresholds
    ITERATION_LIMIT = "iteration_limit"      # max iterations / duration reached (not a failure per se)
    ROI_OUT_OF_VOLUME = "roi_out_of_volume"  # too much of the ROI left the volume
    DIVERGED = "diverged"                    # the visual error keeps growing
    SINGULAR = "singular_interaction_matrix" # L̂ᵀL̂ (near) singular
    STALLED = "stalled"                      # velocity ~0 but visual error high: a local minimum
    TARGET_LOST = "target_lost"              # tracking: error beyond the loss threshold
    VELOCITY_LIMIT = "velocity_limit"        # safety: commanded twist above its limit
    ACCELERATION_LIMIT = "acceleration_limit"
    WORKSPACE = "workspace_limit"            # safety: probe left the workspace box
    FORCE_LIMIT = "force_limit"              # safety: contact force above its limit
    CONTACT_LOST = "contact_lost"            # force control: the probe left the skin
    STALE_IMAGE = "stale_image"              # safety: no new frame for too many periods
    JOINT_LIMIT = "joint_limit"
    USER_STOP = "user_stop"
    ERROR = "error"


SAFE_STOPS = frozenset(r for r in StopReason if r not in (StopReason.CONVERGED, StopReason.ITERATION_LIMIT))
