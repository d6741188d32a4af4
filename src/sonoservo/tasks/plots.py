"""Plots and animations of servo runs (mm and degrees, as in the paper).

Matplotlib with the non-interactive Agg backend; every function writes a file and
returns its path. Nothing here runs inside a servo loop.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_visual_error", "plot_pose_error", "save_difference", "save_image", "write_video",
           "plot_series"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _marks(axes, marks):
    """Dashed vertical lines with a short label at the top: ``marks`` = [(t, text), …]."""
    for ax in axes:
        for tm, text in marks or ():
            ax.axvline(tm, color="0.5", ls="--", lw=0.8)
            ax.text(tm, 0.98, text + " ", transform=ax.get_xaxis_transform(), va="top", ha="right",
                    fontsize=7, color="0.35")


def plot_visual_error(t, C, path, title="Visual error", labels=None, marks=None):
    """C (grey levels) against time (s). ``C`` may be a list of curves with ``labels``;
    ``marks`` [(t, text), …] are annotated events (e.g. a pre-filter switch)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    _marks([ax], marks)
    curves = C if isinstance(C, (list, tuple)) else [C]
    ts = t if isinstance(t, (list, tuple)) else [t] * len(curves)
    for i, (tt, c) in enumerate(zip(ts, curves)):
        ax.plot(tt, c, label=None if labels is None else labels[i])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("visual error C (grey levels)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if labels:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_pose_error(t, err, path, title="Pose error", marks=None):
    """Pose error (n, 6): translations (mm) and θu rotations (deg) against time (s);
    ``marks`` as for :func:`plot_visual_error`."""
    plt = _plt()
    err = np.asarray(err)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5))
    _marks([a1, a2], marks)
    for i, n in enumerate("xyz"):
        a1.plot(t, err[:, i], label=f"t{n}")
        a2.plot(t, err[:, 3 + i], label=f"θu{n}")
    a1.set_ylabel("translation error (mm)")
    a2.set_ylabel("rotation error (deg)")
    for a in (a1, a2):
        a.set_xlabel("time (s)")
        a.grid(alpha=0.3)
        a.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_series(t, series: dict, path, ylabel, title=""):
    """Several named curves against time."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, y in series.items():
        ax.plot(t, y, label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def save_image(img, path, vmin=0, vmax=255):
    """Save a grey-level image (uint8 PNG, values clipped to [vmin, vmax] for display only)."""
    import imageio.v3 as iio

    a = np.asarray(img, dtype=np.float64)
    a = np.clip((a - vmin) / (vmax - vmin) * 255.0, 0, 255).astype(np.uint8)
    iio.imwrite(path, a)
    return Path(path)


def save_difference(diff, path, title=None):
    """The difference image I_diff = (I − I*)/2 + 127.5 (uniform grey at the goal)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4, 5))
    ax.imshow(diff, cmap="gray", vmin=0, vmax=255)
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def write_video(frames, path, fps=25):
    """Write an animation (mp4 through imageio-ffmpeg, or gif) from uint8 RGB/grey frames."""
    import imageio.v3 as iio

    path = Path(path)
    frames = [np.asarray(f) for f in frames]
    if not frames:
        raise ValueError("write_video: no frames")
    suffix = path.suffix.lower()
    if suffix == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
    elif suffix in (".mp4", ".m4v", ".mov"):
        # h264 wants even sizes
        h, w = frames[0].shape[:2]
        fr = [f[: h - h % 2, : w - w % 2] for f in frames]
        _ffmpeg_write(path, fr, fps)
    else:
        raise ValueError(f"--video: unsupported format {suffix!r}; use .mp4 or .gif")
    return path


def _ffmpeg_write(path, frames, fps):
    import imageio

    with imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7, macro_block_size=1) as w:
        for f in frames:
            if f.ndim == 2:
                f = np.repeat(f[:, :, None], 3, axis=2)
            w.append_data(f)
