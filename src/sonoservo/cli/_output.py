"""The output paths of every command (docs/OUTCOMES.md): checked before any work
(:func:`out_dir`, :func:`check_output_file`), one run per output folder (:func:`run_dir`).
Re-exported by :mod:`sonoservo.cli._common`."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

__all__ = ["OutputPathError", "check_distinct_files", "check_output_path", "check_run_dir", "out_dir", "check_output_file", "add_output_options",
           "RUN_FILES", "run_dir"]


class OutputPathError(ValueError):
    """An output path that cannot be used (exit status 2, before any work)."""


def check_output_path(path, option: str = "--out", kind: str = "dir") -> Path:
    """``path`` as a Path, after the checks that need no writing: not empty, not an existing file
    (``kind='dir'``) or folder (``kind='file'``), not under a file, its nearest existing folder
    writable. Raises :class:`OutputPathError` naming ``option`` and the path."""
    if path is None or not str(path).strip():
        raise OutputPathError(f"{option}: expected a {'folder' if kind == 'dir' else 'file'} name, got {path!r}")
    p = Path(path).expanduser()
    if kind == "dir" and p.exists() and not p.is_dir():
        raise OutputPathError(f"{option} {path}: is an existing file, expected a folder")
    if kind == "file" and p.is_dir():
        raise OutputPathError(f"{option} {path}: is a folder, expected a file name")
    for a in p.absolute().parents:   # the nearest existing ancestor must be a writable folder
        if a.exists() or a.is_symlink():
            if not a.is_dir():
                raise OutputPathError(f"{option} {path}: lies under the file {a}, which is not a folder")
            if not os.access(a, os.W_OK | os.X_OK):
                raise OutputPathError(f"{option} {path}: cannot be created, the folder {a} is not writable")
            break
    return p


def _make_folder(d: Path, option: str, path) -> None:
    """Create ``d`` (and its parents) and prove it writable with a temporary file."""
    try:
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=d):
            pass
    except OSError as exc:
        raise OutputPathError(f"{option} {path}: cannot be created or written ({exc.strerror or exc})") from None


def out_dir(path, option: str = "--out") -> Path:
    """The output folder ``path``, checked (:func:`check_output_path`), created and proven writable
    before any work; its content is left as it is (a study's folder is resumed). Raises
    :class:`OutputPathError` (exit status 2) naming ``option``."""
    d = check_output_path(path, option, "dir")
    _make_folder(d, option, path)
    return d


def check_output_file(path, option: str, suffixes: tuple[str, ...] | None = None, overwrite: bool = True) -> Path:
    """An output file ``path`` checked before any work: not a folder, not under a file, a known
    suffix (``suffixes``, lower case, e.g. ``(".gif", ".mp4")``), its folder created and writable,
    and, unless ``overwrite``, not an existing file. Raises :class:`OutputPathError` naming ``option``."""
    p = check_output_path(path, option, "file")
    if suffixes is not None and not any(p.name.lower().endswith(x) for x in suffixes):
        raise OutputPathError(f"{option} {path}: unsupported file type; use {', '.join(suffixes)}")
    if not overwrite and p.exists():
        raise OutputPathError(f"{option} {path}: the file exists (an earlier run's?); pass --overwrite to "
                              f"replace it, or choose another name")
    _make_folder(p.parent, option, path)
    return p


def check_distinct_files(*named) -> None:
    """Each (option, path or None) of ``named`` names another file: an output written over an input
    or over another output would lose it. Raises :class:`OutputPathError` naming both options.

    >>> check_distinct_files(("--out", "a.mha"), ("--labels", "b.mha"), ("--volume", None))
    """
    seen = {}
    for option, path in named:
        if path is None:
            continue
        key = Path(path).expanduser().resolve()
        if key in seen:
            raise OutputPathError(f"{seen[key]} and {option} both name {path}: one file would overwrite the "
                                  f"other; choose another name")
        seen[key] = option


def add_output_options(g, default: str):
    """--out DIR (one run's folder, :func:`run_dir`) and --overwrite on an argument group."""
    g.add_argument("--out", default=default, metavar="DIR",
                   help="output folder of this run (default: %(default)s); a folder that holds the files "
                        "of an earlier run is refused unless --overwrite")
    g.add_argument("--overwrite", action="store_true",
                   help="replace the earlier run in --out: its files (result.json, trace.csv, the plots, its "
                        "video) are removed at the start; other files are left alone")


#: what a run writes in its folder (besides the files result.json lists under "outputs")
RUN_FILES = ("result.json", "trace.csv", "visual_error.png", "pose_error.png", "difference_initial.png",
             "difference_final.png", "target_motion.png", "gz_pixel.png", "target_velocity.png", "force.png",
             "run.mp4", "run.gif", "run.rrd")


def _earlier_run(d: Path, names) -> list[Path]:
    """The entries of ``d`` that an earlier run wrote: ``names``, the "outputs" its result.json
    lists (inside ``d``), and left-over temporary files of an atomic write."""
    ours = set(names)
    with contextlib.suppress(OSError, ValueError, AttributeError, TypeError):   # not ours, or not readable
        listed = json.loads((d / "result.json").read_text()).get("outputs") or []
        ours |= {Path(n).name for n in listed if Path(n).parent in (Path("."), Path(""))}
    temps = {f".{n}." for n in ours}
    return sorted(f for f in d.iterdir()
                  if f.name in ours or (f.name.endswith(".tmp") and any(f.name.startswith(t) for t in temps)))


def check_run_dir(path, overwrite: bool = False, names=RUN_FILES, option: str = "--out") -> Path:
    """The checks of :func:`run_dir` that change nothing on disk (the path, an earlier run without
    ``overwrite``): a command makes them before it reads its inputs, and calls :func:`run_dir`
    once they are read, so that a refused input leaves an earlier run's files as they were."""
    d = check_output_path(path, option, "dir")
    if not d.exists():   # prove it can be made, and leave nothing: made again by run_dir
        made = [a for a in (d, *d.absolute().parents) if not a.exists()]
        _make_folder(d, option, path)
        for a in made:
            with contextlib.suppress(OSError):
                a.rmdir()
    earlier = _earlier_run(d, names) if d.is_dir() else []
    if earlier and not overwrite:
        shown = ", ".join(f.name for f in earlier[:6]) + (", …" if len(earlier) > 6 else "")
        raise OutputPathError(f"{option} {path}: holds the files of an earlier run ({shown}); pass --overwrite "
                              f"to replace them, or choose another {option}")
    return d


def run_dir(path, overwrite: bool = False, names=RUN_FILES, option: str = "--out") -> Path:
    """The output folder of one run (docs/OUTCOMES.md): checked and created like :func:`out_dir`;
    when it holds the files of an earlier run (``names``, what result.json lists) the run is
    refused (:class:`OutputPathError`) unless ``overwrite``, which removes those files (and
    sub-folders named in ``names``) at the start. Files that are not ours are never touched."""
    check_run_dir(path, overwrite, names, option)
    d = out_dir(path, option)
    for f in _earlier_run(d, names) if overwrite else ():
        try:
            shutil.rmtree(f) if f.is_dir() and not f.is_symlink() else f.unlink()
        except OSError as exc:
            raise OutputPathError(f"{option} {path}: cannot remove the earlier run's {f.name} "
                                  f"({exc.strerror or exc})") from None
    return d
