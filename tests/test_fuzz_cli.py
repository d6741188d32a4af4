"""The CLI over a corpus of bad inputs (issue 13): bad option values for every command's
parsers and bad files (empty, truncated, a directory, the wrong format, missing, a PLUS
sequence). Every case fails at parse / validation time, before any servo run or phantom
generation: exit status 2, a last line ``sonoservo CMD: error: …`` (argparse adds its usage
line before it) naming the option or file, and no Python traceback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sonoservo import cli


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    from sonoservo.bridges.plus import Sequence, write_sequence
    from sonoservo.imaging.volume import Volume, save_volume

    d = tmp_path_factory.mktemp("bad")
    rng = np.random.default_rng(0)
    vol = Volume((rng.random((6, 7, 8)) * 200).astype(np.float32), (1e-3,) * 3)
    f = {"dir": d / "a_folder.mha", "missing": d / "missing.nrrd", "empty": d / "empty.mha",
         "text_nrrd": d / "notes.nrrd", "png": d / "image.png", "empty_nii": d / "empty.nii"}
    f["dir"].mkdir()
    f["empty"].write_bytes(b"")
    f["empty_nii"].write_bytes(b"")
    f["text_nrrd"].write_text("these are my notes, not a volume\n")
    f["png"].write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    good = save_volume(vol, d / "good.mha")
    f["truncated"] = d / "truncated.mha"
    f["truncated"].write_bytes(good.read_bytes()[:-40])
    raw = save_volume(vol, d / "raw.nrrd")
    f["truncated_nrrd"] = d / "truncated.nrrd"
    f["truncated_nrrd"].write_bytes(raw.read_bytes()[: len(raw.read_bytes()) // 2])
    seq = Sequence(rng.integers(0, 255, size=(3, 5, 7)).astype(np.uint8), {"ProbeToTracker": np.repeat(
        np.eye(4)[None], 3, axis=0)}, {}, timestamps=0.1 * np.arange(3), pixel_spacing=(2e-4, 2e-4))
    f["sequence"] = write_sequence(d / "sweep.igs.mha", seq)
    f["empty_csv"] = d / "empty.csv"
    f["empty_csv"].write_text("")
    f["bad_csv"] = d / "bad.csv"
    f["bad_csv"].write_text("t,tx,ty,tz,rx,ry,rz\n0,0,0,0,0,0,0\n1,zero,0,0,0,0,0\n")
    f["spin_csv"] = d / "spin.csv"
    f["spin_csv"].write_text("t,tx,ty,tz,rx,ry,rz\n0,0,0,0,0,0,0\n1,0,0,0,360,0,0\n")
    f["out_mha"] = d / "out.mha"   # not made: a sweep's --out
    f["nan_npy"] = d / "nan.npy"
    a = rng.random((20, 20)).astype(np.float32)
    a[5, 5] = np.nan
    np.save(f["nan_npy"], a)
    f["str_npy"] = d / "str.npy"
    np.save(f["str_npy"], np.array([["a", "b"], ["c", "d"]]))
    f["csv_dir"] = d / "folder.csv"
    f["csv_dir"].mkdir()
    return f


# (argv, what the error line must name); FILE:<name> is replaced by that file's path
OPTION_CASES = [
    (["positioning", "--initial-error", "1,2"], "--initial-error"),
    (["positioning", "--initial-error", "a,b,c,d,e,f"], "--initial-error"),
    (["positioning", "--initial-error", "0,0,0,360,0,0"], "180"),
    (["positioning", "--initial-error", "0,0,0,nan,0,0"], "--initial-error"),
    (["positioning", "--desired-pose", "0,0,0,0,-181,0"], "--desired-pose"),
    (["positioning", "--smoothing", "4,8"], "--smoothing"),
    (["positioning", "--smoothing", "-1"], "--smoothing"),
    (["positioning", "--smoothing", ""], "--smoothing"),
    (["positioning", "--image-size", "0x0"], "--image-size"),
    (["positioning", "--image-size", "wide"], "--image-size"),
    (["positioning", "--pixel-size", "0"], "--pixel-size"),
    (["positioning", "--pixel-size", "-1,1"], "--pixel-size"),
    (["positioning", "--calibration-error", "1,2,3"], "--calibration-error"),
    (["positioning", "--calibration-error", "inf,1"], "--calibration-error"),
    (["positioning", "--pose-noise", "x"], "--pose-noise"),
    (["positioning", "--gain", "fast"], "--gain"),
    (["positioning", "--smoothing", "1e308"], "--smoothing"),
    (["positioning", "--escalate", "900"], "--escalate"),
    (["tracking", "--duration", "1e308"], "--duration"),
    (["tracking", "--duration", "100", "--max-iter", "10"], "--max-iter"),
    (["domain", "--workers", "100000"], "--workers"),
    (["domain", "--trials", "1000000000000000000000000000000"], "--trials"),
    (["positioning", "--period", "1e308"], "--period"),
    (["run", "--igtl", "127.0.0.1:9", "--beta", "nan"], "--beta"),
    (["run", "--igtl", "127.0.0.1:9", "--desired", "FILE:nan_npy"], "NaN or infinite"),
    (["run", "--igtl", "127.0.0.1:9", "--desired", "FILE:str_npy"], "grey levels"),
    (["run", "--igtl", "127.0.0.1:9", "--n-ls", "0"], "--n-ls"),
    (["run", "--igtl", "127.0.0.1:9", "--visual-tol", "nan"], "--visual-tol"),
    (["run", "--igtl", "127.0.0.1:9", "--image-name", ""], "--image-name"),
    (["run", "--igtl", "127.0.0.1:9", "--pose-name", "A" * 21], "--pose-name"),
    (["run", "--igtl", "127.0.0.1:9", "--gain", "1e308"], "--gain"),
    (["positioning", "--gain", "1e308"], "--gain"),
    (["tracking", "--gain", "100"], "--gain"),
    (["tracking", "--force", "1e308"], "--force"),
    (["tracking", "--force", "5", "--force-gain", "1000"], "--force-gain"),
    (["positioning", "--stiffness", "500"], "only with --force"),
    (["reproduce", "--workers", "100000"], "--workers"),
    (["positioning", "--probe", "4d"], "--probe"),
    (["positioning", "--gradient", "magic"], "--gradient"),
    (["tracking", "--motion", "sin:ty=5mm"], "period"),
    (["tracking", "--motion", "sin:ty=5,period=5s"], "unit"),
    (["tracking", "--motion", "wobble"], "motion"),
    (["tracking", "--motion", "sin:ty=1e400mm,period=5s"], "finite"),
    (["tracking", "--motion", "breath:ty=5mm,period=4s,n=0"], "n=0"),
    (["tracking", "--motion", "FILE:missing_csv"], "not found"),
    (["tracking", "--motion", "FILE:empty_csv"], "empty.csv"),
    (["tracking", "--motion", "FILE:bad_csv"], "line 3"),
    (["tracking", "--motion", "FILE:spin_csv"], "180"),
    (["tracking", "--motion", "csv:FILE:csv_dir"], "folder.csv"),
    (["tracking", "--duration", "-1"], "--duration"),
    (["tracking", "--kalman", "--kalman-r", "0,0"], "--kalman-r"),
    (["tracking", "--kalman-ahead", "5"], "only with --kalman"),
    (["tracking", "--search-range", "3,3", "--max-reacquisitions", "0"], "--search-range, --max-reacquisitions"),
    (["tracking", "--desired-pose", "0,0,0,200,0,0"], "--desired-pose"),
    (["domain", "--translations", "1,-2"], "--translations"),
    (["domain", "--rotations", "200"], "--rotations"),
    (["domain", "--trials", "0"], "--trials"),
    (["domain", "--converged-within", "1"], "--converged-within"),
    (["domain", "--desired-pose", "0,0,0,400,0,0"], "--desired-pose"),
    (["domain", "--scheduler-timeout", "0"], "--scheduler-timeout"),
    (["domain", "--scheduler-timeout", "nan"], "--scheduler-timeout"),
    (["domain", "--scheduler-timeout", "30"], "only with --scheduler"),
    (["domain", "--scheduler", "nonsense"], "--scheduler"),
    (["domain", "--workers", "-1"], "--workers"),
    (["view", "--pose", "1,2"], "--pose"),
    (["view", "--pose", "0,0,0,0,0,720"], "180"),
    (["view", "--image-size", "x"], "--image-size"),
    (["serve-sim", "--initial-error", "0,0,0,0,0,720"], "--initial-error"),
    (["serve-sim", "--desired-pose", "1,2,3"], "--desired-pose"),
    (["serve-sim", "--intensity-noise", "1e308"], "--intensity-noise"),
    (["serve-sim", "--seed", "-1"], "seed"),
    (["serve-sim", "--desired-frames", "1000000000"], "--desired-frames"),
    (["positioning", "--intensity-noise", "1e308"], "--intensity-noise"),
    (["sweep", "--tilt", "1e30", "--out", "FILE:out_mha"], "--tilt"),
    (["sweep", "--step", "20", "--length", "10", "--out", "FILE:out_mha"], "longer than the sweep"),
    (["reproduce", "--only", "fig99"], "fig99"),
    (["reproduce", "--workers", "-1"], "--workers"),
    (["bench", "--repeat", "often"], "--repeat"),
    (["bench", "--json", "nan"], "unsupported file type"),
    (["serve-sim", "--log-commands", "nan"], "unsupported file type"),
    (["phantom", "--size", "huge"], "--size"),
    (["nonsense-command"], "invalid choice"),
]

VOLUME_COMMANDS = [["positioning"], ["view"], ["reproduce", "--workers", "0"], ["domain", "--workers", "0"]]
FILE_CASES = [("dir", "not a regular file"), ("missing", "no such file"), ("empty", "empty.mha"),
              ("empty_nii", "empty.nii"), ("text_nrrd", "not a NRRD file"), ("png", "unsupported file type"),
              ("truncated", "truncated"), ("truncated_nrrd", "truncated"), ("sequence", "PLUS")]

CORPUS = ([pytest.param(argv, want, id=" ".join(argv)[:60]) for argv, want in OPTION_CASES]
          + [pytest.param(cmd + ["--volume", f"FILE:{name}"], want, id=f"{cmd[0]}-volume-{name}")
             for cmd in VOLUME_COMMANDS for name, want in FILE_CASES])


def _argv(argv, files, out: Path) -> list[str]:
    args = []
    for a in argv:
        if "FILE:" in a:
            pre, name = a.split("FILE:")
            a = pre + str(files.get(name, Path(str(files["missing"]).replace("missing.nrrd", "missing.csv"))))
        args.append(a)
    if args[0] in ("positioning", "tracking", "domain", "reproduce"):
        args += ["--out", str(out), "--quiet"]
    elif args[0] == "view":
        args += ["--out", str(out / "view.png")]
    elif args[0] == "phantom":
        args += ["--out", str(out / "phantom.nrrd")]
    return args


def test_corpus_size():
    assert len(CORPUS) >= 80


@pytest.mark.parametrize("argv,want", CORPUS)
def test_bad_input_is_one_clear_line_and_exit_2(files, tmp_path, capsys, argv, want):
    args = _argv(argv, files, tmp_path / "out")
    try:
        rc = cli.main(args)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    cap = capsys.readouterr()
    text = cap.out + cap.err
    assert "Traceback" not in text
    assert rc == 2, text
    last = cap.err.strip().splitlines()[-1]
    assert ": error: " in last and want in last, last
    if argv[0] in ("positioning", "tracking", "domain"):  # nothing written that blocks the next run
        assert not (tmp_path / "out" / "domain.json").exists()


@pytest.mark.parametrize("argv,want", [
    (["view", "--volume", "FILE:truncated"], "truncated"),
    (["positioning", "--initial-error", "0,0,0,360,0,0"], "--initial-error"),
])
def test_bad_input_in_a_subprocess(files, tmp_path, argv, want):
    """The real entry point: nothing else on stderr (not even the C++ readers' own lines)."""
    import subprocess
    import sys

    args = _argv(argv, files, tmp_path / "out")
    p = subprocess.run([sys.executable, "-m", "sonoservo", *args], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr + p.stdout
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and want in lines[0], p.stderr
