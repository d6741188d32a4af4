"""Config files (issue 14 item 6): ``--config FILE.toml`` on every command (keys = option names,
command-line options override), clear errors for a bad file, key or value, and result.json's
"config" that repeats a run exactly (same trace.csv, timing columns aside)."""

from __future__ import annotations

import csv
import json

import pytest

from sonoservo.cli import build_parser, main

SMALL = ["--phantom-size", "small", "--image-size", "90x90", "--roi-size", "60x80", "--gradient", "filters",
         "--smoothing", "2", "--quiet"]
TIMING = {"iteration_ms"}


def _parse(argv):
    return build_parser().parse_args(argv)


def _usage_error(capsys, argv) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err.strip().splitlines()[-1]


def _trace(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    keep = [i for i, c in enumerate(rows[0]) if c not in TIMING]
    assert len(keep) < len(rows[0])          # the timing column is there, and left out
    return [[r[i] for i in keep] for r in rows]


def test_every_command_takes_config_and_documents_it(capsys):
    parser = build_parser()
    assert len(parser.subcommands) >= 10
    for name, p in parser.subcommands.items():
        assert "--config" in p._option_string_actions, name
        help_text = " ".join(p.format_help().split())
        assert "--config FILE" in help_text and "result.json" in help_text and "override" in help_text, name


def test_toml_keys_are_defaults_that_the_command_line_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('gain = 2.5\nmax_iter = 7\nsmoothing = [8, 4, 2]\n[positioning]\n'
                 'initial-error = [1, -2, 3, 4, -5, 6]\n[tracking]\nmotion = "none"\nkalman = true\ngain = 4\n',
                 encoding="utf-8")
    f2 = tmp_path / "p.toml"
    f2.write_text('initial_error = "1,2,3,4,5,6"\nmax-iter = 9\nquiet = true\nsmoothing = [8, 4, 2]\n')
    a = _parse(["positioning", "--config", str(f2)])
    assert (a.initial_error, a.max_iter, a.quiet, a.smoothing) == ("1,2,3,4,5,6", 9, True, "8,4,2")
    b = _parse(["positioning", "--config", str(f2), "--max-iter", "3", "--initial-error", "-1,0,0,0,0,0"])
    assert (b.max_iter, b.initial_error) == (3, "-1,0,0,0,0,0")
    c = _parse(["tracking", f"--config={f}", "--gain", "1.5"])        # the [tracking] table wins, the CLI more
    assert (c.motion, c.kalman, c.gain, c.max_iter, c.smoothing) == ("none", True, 1.5, 7, "8,4,2")
    d = _parse(["positioning", "--config", str(f)])                   # [tracking] is not for positioning
    assert (d.initial_error, d.gain, d.kalman if hasattr(d, "kalman") else None) == ("1,-2,3,4,-5,6", 2.5, None)
    assert _parse(["tracking", "--conf", str(f)]).gain == 4.0         # an abbreviation of --config too
    # a required option may come from the file
    v = tmp_path / "v.toml"
    v.write_text(f'out = "{tmp_path / "view.png"}"\npose = "1,0,0,0,0,0"\n')
    assert _parse(["view", "--config", str(v)]).out == str(tmp_path / "view.png")


def test_unknown_keys_name_the_file_the_key_and_close_matches(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text('gian = 1.5\n')
    last = _usage_error(capsys, ["positioning", "--config", str(f)])
    assert str(f) in last and "'gian'" in last and "gain" in last
    f.write_text('[trackin]\ngain = 2\n')
    last = _usage_error(capsys, ["positioning", "--config", str(f)])
    assert str(f) in last and "[trackin]" in last and "tracking" in last
    f.write_text('motion = "none"\n')                  # an option of another command
    last = _usage_error(capsys, ["positioning", "--config", str(f)])
    assert "'motion'" in last and "sonoservo positioning" in last


@pytest.mark.parametrize("text, words", [
    ('gain = "fast"', ["--gain", "invalid float value", "'fast'"]),
    ('max-iter = 2.5', ["--max-iter", "invalid int value"]),
    ('law = "newton"', ["--law", "invalid choice", "'newton'"]),
    ('quiet = "yes"', ["quiet", "expected true or false"]),
    ('gain = { a = 1 }', ["[gain]", "a table is named after a command"]),
    ('[positioning]\ngain = { a = 1 }', ["gain", "not a table"]),
])
def test_a_wrong_value_gets_the_options_own_error(tmp_path, capsys, text, words):
    f = tmp_path / "c.toml"
    f.write_text(text + "\n")
    last = _usage_error(capsys, ["positioning", "--config", str(f)])
    assert str(f) in last and all(w in last for w in words), last


def test_bad_config_files_are_clear_errors(tmp_path, capsys):
    (tmp_path / "broken.toml").write_text("gain = = 2\n")
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00gain")
    (tmp_path / "plain.json").write_text('{"gain": 2}')
    (tmp_path / "list.json").write_text("[1, 2]")
    cases = [(tmp_path / "missing.toml", "no such file"), (tmp_path, "is a folder"),
             (tmp_path / "broken.toml", "not valid TOML"), (tmp_path / "bin.toml", "not a text file"),
             (tmp_path / "plain.json", "result.json"), (tmp_path / "list.json", "expected a table")]
    for path, words in cases:
        last = _usage_error(capsys, ["tracking", "--config", str(path)])
        assert last.startswith("sonoservo tracking: error: --config") and str(path) in last and words in last, last


def test_positioning_repeats_exactly_from_its_result_json(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    rc = main(["positioning", *SMALL, "--initial-error", "-1,1,1,1,-1,1", "--max-iter", "6", "--intensity-noise", "3",
               "--pose-noise", "0.1,0.1", "--odometry", "pose", "--seed", "5", "--gain", "1.3", "--out", str(a),
               "--video", str(a / "run.gif")])
    r = json.loads((a / "result.json").read_text())
    cfg = r["config"]
    assert cfg["command"] == "positioning"
    opts = cfg["options"]
    assert opts["initial-error"] == "-1,1,1,1,-1,1" and opts["seed"] == 5 and opts["gain"] == 1.3
    assert opts["probe"] == "2d" and opts["law"] == "gn" and opts["out"] == str(a)   # defaults too: every option
    assert main(["positioning", "--config", str(a / "result.json"), "--out", str(b)]) == rc
    assert json.loads((b / "result.json").read_text())["config"]["options"] == {**opts, "out": str(b), "video": None}
    assert (a / "run.gif").exists() and not list(b.glob("*.gif"))   # its output files are not repeated
    assert _trace(a / "trace.csv") == _trace(b / "trace.csv")
    # the config of one command is not another's
    last = _usage_error(capsys, ["tracking", "--config", str(a / "result.json")])
    assert "sonoservo positioning" in last and "not of 'sonoservo tracking'" in last


def test_tracking_repeats_exactly_from_its_result_json(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    f = tmp_path / "t.toml"
    f.write_text('motion = "sin:ty=0.5mm,period=2s"\nduration = 0.4\ngain = 10\nmatrix = "desired"\n'
                 'kalman = true\nintensity-noise = 2\nseed = 3\n')
    rc = main(["tracking", *SMALL, "--config", str(f), "--out", str(a)])
    r = json.loads((a / "result.json").read_text())
    assert r["config"]["options"]["kalman"] is True and r["config"]["file"] == str(f)
    assert main(["tracking", "--config", str(a / "result.json"), "--out", str(b)]) == rc
    assert _trace(a / "trace.csv") == _trace(b / "trace.csv")
    assert len(_trace(a / "trace.csv")) > 5


def test_the_readme_example_parses_for_both_commands(tmp_path):
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    f = tmp_path / "small.toml"
    f.write_text(re.search(r"```toml\n(.*?)```", readme, re.S).group(1))
    p = _parse(["positioning", "--config", str(f)])
    t = _parse(["tracking", "--config", str(f)])
    assert (p.phantom_size, p.initial_error, t.phantom_size, t.duration) == ("small", "2,-2,2,2,-2,2", "small", 2.0)
