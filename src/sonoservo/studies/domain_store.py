"""The files of a convergence-domain study (:mod:`.domain`) in its folder DIR:
``domain.json`` (the settings, checked on a resume: :class:`SettingsMismatch`) and
``domain.csv`` (one row per run, :data:`CSV_COLUMNS`, appended and flushed one by one, read
back on a resume: :class:`DomainStore`), and the volume's content fingerprint."""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sonoservo.imaging.volume import Volume

if TYPE_CHECKING:
    from sonoservo.studies.domain import DomainSettings


_AX = ("tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg")

CSV_COLUMNS = (["key", "t_mm", "r_deg", "trial", "signs", "calib_signs"]
               + [f"e0_{a}" for a in _AX]
               + ["outcome", "reason", "iterations", "time_to_converge_s"]
               + [f"ef_{a}" for a in _AX]
               + ["wall_s", "cpu_s"]
               # the global stage (studies.domain_global; empty without one)
               + ["stage_time_s", "stage_compute_s", "handover_mm", "handover_deg", "stage_kept"])


#: the classes of a run (the classification is in :mod:`.domain`)
OUTCOMES = ("converged", "local_minimum", "diverged", "start_outside")


class SettingsMismatch(ValueError):
    """DIR already holds a study made with other settings."""


class RowError(ValueError):
    """A row of domain.csv holds a value this study cannot have written; names file, line, field."""


def volume_fingerprint(volume: Volume) -> str:
    """A content hash of a volume (grey levels, shape, spacing): 20 hex digits."""
    h = hashlib.blake2b(digest_size=10)
    h.update(np.asarray(volume.data.shape, np.int64).tobytes())
    h.update(np.round(np.asarray(volume.spacing, float), 12).tobytes())
    h.update(np.ascontiguousarray(volume.data).data)
    return h.hexdigest()


def _fmt(v) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return str(v)


class DomainStore:
    """DIR/domain.json (settings), DIR/domain.csv (rows, appended and flushed one by one)."""

    def __init__(self, out):
        self.dir = Path(out)
        self.csv = self.dir / "domain.csv"
        self.json = self.dir / "domain.json"

    def check_settings(self, settings: DomainSettings, volume_info: dict) -> None:
        """Write domain.json, or check the existing one; SettingsMismatch if it differs."""
        self.dir.mkdir(parents=True, exist_ok=True)
        new = {"study": settings.study_dict(), "volume": volume_info}
        if self.json.is_file():
            try:
                old = json.loads(self.json.read_text())
            except json.JSONDecodeError as exc:
                raise SettingsMismatch(f"{self.json}: unreadable ({exc}); remove it or use another --out") from None
            # a setting added after the study was made (absent from its file) counts as the value it
            # then had: its default, or its entry in _BEFORE when the default changed the behaviour
            diffs = _diff("study", old.get("study"), new["study"], type(settings)().study_dict())
            ov, nv = old.get("volume", {}), volume_info
            if ov.get("fingerprint") != nv.get("fingerprint"):
                diffs.append(f"volume: {ov.get('id')} ({ov.get('fingerprint')}) ≠ {nv.get('id')} "
                             f"({nv.get('fingerprint')})")
            if diffs:
                raise SettingsMismatch(
                    f"{self.dir} holds a study made with other settings; use another --out or remove "
                    f"{self.json.name} and {self.csv.name}. Differences (stored ≠ now): " + "; ".join(diffs[:8])
                    + (f" … ({len(diffs)} in all)" if len(diffs) > 8 else ""))
        elif self.csv.is_file() and self.csv.stat().st_size > 0:
            raise SettingsMismatch(f"{self.csv} exists without {self.json.name}: cannot tell its settings; "
                                   f"use another --out or remove it")
        new.update({"grid": {"translations_mm": list(settings.translations_mm),
                             "rotations_deg": list(settings.rotations_deg), "trials": settings.trials},
                    "csv_columns": CSV_COLUMNS})
        tmp = self.json.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(new, indent=2) + "\n")
        os.replace(tmp, self.json)

    def read(self) -> list[dict]:
        """The rows written so far (first row of each key; a truncated last line is dropped)."""
        if not self.csv.is_file():
            return []
        raw = self.csv.read_bytes()
        if raw and not raw.endswith(b"\n"):  # killed in the middle of a row: cut it off
            raw = raw[: raw.rfind(b"\n") + 1]
            self.csv.write_bytes(raw)
        lines = _decode_lines(self.csv, raw)
        if not lines:
            return []
        header = _csv_fields(self.csv, 1, lines[0])
        if header != CSV_COLUMNS:
            raise SettingsMismatch(f"{self.csv}: unexpected header (not written by this version of the "
                                   f"domain study)")
        rows, seen = [], {}
        for lineno, line in enumerate(lines[1:], start=2):
            rec = _csv_fields(self.csv, lineno, line)
            if len(rec) != len(CSV_COLUMNS):
                raise RowError(f"{self.csv}, line {lineno}: {len(rec)} fields, expected {len(CSV_COLUMNS)} "
                               f"(the header's); {_RECOVER}")
            if rec[0] in seen:
                raise RowError(f"{self.csv}, line {lineno}: run {rec[0]!r} again (first on line {seen[rec[0]]}); "
                               f"{_RECOVER}")
            seen[rec[0]] = lineno
            rows.append(_parse_row(dict(zip(CSV_COLUMNS, rec)), self.csv, lineno))
        return rows

    def open_append(self):
        """A writer ``write(row)`` that appends and flushes one row; call ``.close()``."""
        return _Appender(self.csv)


class _Appender:
    def __init__(self, path: Path):
        new = not path.is_file() or path.stat().st_size == 0
        self.fh = open(path, "a", newline="")  # noqa: SIM115 (closed by close())
        self.w = csv.writer(self.fh)
        if new:
            self.w.writerow(CSV_COLUMNS)
            self.fh.flush()

    def write(self, row: dict) -> None:
        self.w.writerow([_fmt(row[c]) for c in CSV_COLUMNS])
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self):
        self.fh.close()


_TEXT_COLUMNS = ("key", "signs", "calib_signs", "outcome", "reason", "stage_kept")
_INT_COLUMNS = ("trial", "iterations")


def _decode_lines(path: Path, raw: bytes) -> list[str]:
    """The lines of domain.csv; a line that is not UTF-8 is a :class:`RowError` naming it."""
    lines = raw.splitlines()
    for lineno, line in enumerate(lines, start=1):
        try:
            line.decode("utf-8")
        except UnicodeDecodeError:
            raise RowError(f"{path}, line {lineno}: not UTF-8 text ({line[:40]!r}); {_RECOVER}") from None
    return [line.decode("utf-8") for line in lines]


_RECOVER = "fix or delete that line (its run is made again on the next resume)"


def _csv_fields(path: Path, lineno: int, line: str) -> list[str]:
    try:
        return next(csv.reader([line]), [])
    except csv.Error as exc:
        raise RowError(f"{path}, line {lineno}: not a CSV row ({exc}); {_RECOVER}") from None


def _parse_row(d: dict, path: Path | str = "domain.csv", lineno: int | None = None) -> dict:
    """A domain.csv row (strings) as values; a bad value is a :class:`RowError` naming the file,
    the line and the field, and how to recover."""
    from sonoservo.servo.stops import StopReason

    where = f"{path}, line {lineno}" if lineno is not None else str(path)
    out = dict(d)
    for c in CSV_COLUMNS:
        if c in _TEXT_COLUMNS:
            continue
        v = d[c]
        try:
            x = float(v) if v != "" else float("nan")
        except ValueError:
            raise RowError(f"{where}, field {c!r}: {v!r} is not a number; {_RECOVER}") from None
        if c in _INT_COLUMNS:
            if not (math.isfinite(x) and x == int(x) and x >= 0):
                raise RowError(f"{where}, field {c!r}: {v!r} is not a whole number ≥ 0; {_RECOVER}")
            x = int(x)
        elif c in ("t_mm", "r_deg") and not (math.isfinite(x) and x >= 0):
            raise RowError(f"{where}, field {c!r}: {v!r} is not a cell's size ≥ 0; {_RECOVER}")
        out[c] = x
    from sonoservo.studies.domain import run_key

    key = run_key(out["t_mm"], out["r_deg"], out["trial"])
    if key != d["key"]:   # a row edited by hand: its fields and its key tell two runs
        raise RowError(f"{where}: key {d['key']!r} is not the run of its fields t_mm {d['t_mm']}, r_deg "
                       f"{d['r_deg']}, trial {d['trial']} ({key}); {_RECOVER}")
    if d["outcome"] not in OUTCOMES:
        raise RowError(f"{where}, field 'outcome': {d['outcome']!r} is not one of {', '.join(OUTCOMES)}; "
                       f"{_RECOVER}")
    if d["stage_kept"] not in ("", "yes", "no"):
        raise RowError(f"{where}, field 'stage_kept': {d['stage_kept']!r} is not yes, no or empty; {_RECOVER}")
    try:
        StopReason(d["reason"])
    except ValueError:
        raise RowError(f"{where}, field 'reason': {d['reason']!r} is not a stop reason "
                       f"({', '.join(r.value for r in StopReason)}); {_RECOVER}") from None
    return out


_MISSING = "<missing>"
#: settings whose default now differs from the behaviour before they existed: a study whose file
#: lacks them was made with these values
_BEFORE = {"c2f_escalate": None}


def _diff(path, a, b, defaults=None) -> list[str]:
    """The differences "path: stored ≠ now" between two settings trees; a key missing from the
    stored tree ``a`` is no difference where ``b`` holds its value in ``defaults``."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        d = defaults if isinstance(defaults, dict) else {}
        for k in sorted(set(a) | set(b)):
            if k not in a and k in b and k in d and b[k] == _BEFORE.get(k, d[k]):
                continue   # a setting newer than the study, at the value it then had
            out += _diff(f"{path}.{k}", a.get(k, _MISSING), b.get(k, _MISSING), d.get(k))
        return out
    return [] if a == b else [f"{path}: {a!r} ≠ {b!r}"]
