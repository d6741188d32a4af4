"""The ``sonoservo`` command line. Each subcommand lives in ``sonoservo.cli.<name>``
and exposes ``register(subparsers)``; this module only gathers them.

Units on the command line: mm and degrees (the API is SI). One vocabulary (``_common``): sizes
``WxH`` / ``NXxNYxNZ``, value lists ``a,b,…`` (also after their option when they start with a
minus sign: ``--initial-error -10,12,-14,10,20,-14``), ``--smoothing`` a coarse-to-fine list,
one set of ``--odometry`` names.

Every command takes ``--config FILE`` (:func:`read_config`): a TOML file whose keys are the
command's option names, or a result.json whose ``"config"`` (the resolved options of the run,
written by :func:`~sonoservo.cli._common.write_result`) repeats that run; the file sets the
parser's defaults, so options given on the command line override it.
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import importlib
import json
import os
import pkgutil
import re
import signal
import sys
import threading
import tomllib
from pathlib import Path

from sonoservo import __version__

# a value (list) that starts with a minus sign: -10,12,-14 / -0.5 / -.5 / -1e-3,2
_NEGATIVE_VALUES = re.compile(r"-\.?\d[\d.,eE+\- ]*")
_EXPECTED_ONE = re.compile(r"argument (--[\w-]+)(?:/\S+)?: expected one argument")


class Parser(argparse.ArgumentParser):
    """An ArgumentParser (its subcommands' too) that takes a value starting with '-' after its
    option: argparse alone reads ``--initial-error -10,12,…`` as two options and fails with
    "expected one argument"; here the value is attached (``--initial-error=-10,12,…``) first."""

    #: the command's name and its siblings' (set by :func:`build_parser` on each subcommand)
    command: str | None = None
    commands: tuple = ()

    def parse_known_args(self, args=None, namespace=None):
        args = self.attach_negative_values(sys.argv[1:] if args is None else list(args))
        path = self._config_path(args) if self.command else None
        if path is not None:
            self.apply_config(path)
        return super().parse_known_args(args, namespace)

    def _config_path(self, args: list[str]):
        """The value of --config (or its abbreviation) among ``args``, the last one given."""
        path = None
        for i, a in enumerate(args):
            if a == "--":
                break
            name, eq, value = a.partition("=")
            act = self._value_option(name) if name.startswith("--") else None
            if act is None or act.dest != "config":
                continue
            if eq:
                path = value
            elif i + 1 < len(args) and not args[i + 1].startswith("-"):
                path = args[i + 1]
        return path

    def apply_config(self, path) -> None:
        """The options of the config file ``path`` (:func:`read_config`) become this parser's
        defaults; a bad file, an unknown key or a bad value is a usage error (exit status 2)."""
        try:
            options = read_config(path, self.command, self.commands)
        except ConfigError as exc:
            self.error(str(exc))
        acts = option_actions(self)
        by_name = {}
        for a in acts:
            for s in a.option_strings:
                if s.startswith("--"):
                    by_name[s[2:]] = by_name[s[2:].replace("-", "_")] = a
        for key, value in options.items():
            act = by_name.get(str(key)) or by_name.get(str(key).lstrip("-"))
            if act is None:
                close = difflib.get_close_matches(str(key).replace("_", "-"), [n for n in by_name if "_" not in n],
                                                  n=3, cutoff=0.6)
                self.error(f"--config {path}: unknown option {key!r} for sonoservo {self.command}"
                           + (f"; close matches: {', '.join(close)}" if close else
                              f"; see sonoservo {self.command} --help"))
            act.default = self._config_value(act, key, value, path)
            act.required = False

    def _config_value(self, act, key, value, path):
        """``value`` of the config file for ``act``, checked as on the command line."""
        where = f"--config {path}: {key} = {value!r}"
        if value is None:
            return None
        if act.nargs == 0:   # store_true / store_false
            if not isinstance(value, bool):
                self.error(f"{where}: expected true or false ({act.option_strings[0]} takes no value)")
            return value if act.const is True else (not value if act.const is False else
                                                   (act.const if value else act.default))
        if isinstance(value, dict):
            self.error(f"{where}: expected a value of {act.option_strings[0]}, not a table")
        if isinstance(value, (list, tuple)):
            text = ",".join(_config_text(v) for v in value)
        else:
            text = _config_text(value)
        try:
            v = self._get_value(act, text)
            self._check_value(act, v)
        except argparse.ArgumentError as exc:
            self.error(f"--config {path}: {exc}")
        return v

    def _value_option(self, token: str):
        """The action of ``token`` when it names (or abbreviates) an option taking one value."""
        if not token.startswith("--") or "=" in token:
            return None
        acts = self._option_string_actions
        act = acts.get(token)
        if act is None and self.allow_abbrev:
            hits = {a for s, a in acts.items() if s.startswith(token)}
            act = hits.pop() if len(hits) == 1 else None
        if act is None or act.nargs is not None or not act.option_strings:
            return None
        return act

    def attach_negative_values(self, args: list[str]) -> list[str]:
        out, i = [], 0
        while i < len(args):
            a = args[i]
            if a == "--":
                out.extend(args[i:])
                break
            nxt = args[i + 1] if i + 1 < len(args) else None
            if (nxt is not None and self._value_option(a) is not None and _NEGATIVE_VALUES.fullmatch(nxt)
                    and nxt not in self._option_string_actions):
                out.append(f"{a}={nxt}")
                i += 2
                continue
            out.append(a)
            i += 1
        return out

    def error(self, message):
        m = _EXPECTED_ONE.match(message)
        act = self._option_string_actions.get(m.group(1)) if m else None
        if act is not None and (act.type in (int, float) or "," in str(act.metavar or act.default or "")):
            example = "-1" if act.type in (int, float) else "-10,..."
            message += f" (a value that starts with '-' can be attached with '=': {m.group(1)}={example})"
        super().error(message)


class CLIError(Exception):
    """A bad option or input: printed as 'sonoservo <cmd>: error: …', exit status 2."""


class ConfigError(CLIError):
    """A config file (--config) that cannot be used."""


CONFIG_HELP = ("read this command's options from FILE: a TOML file whose keys are the option names "
               "without '--' (initial-error = \"10,-8,10,-10,-10,6\", gain = 1.5, kalman = true; units as "
               "on the command line; a table [COMMAND] holds keys for that command only), or the "
               "result.json of a run (its \"config\" repeats the run); options given on the command "
               "line override the file")


def _config_text(v) -> str:
    """A config value as the command line writes it (booleans as true/false, floats exactly)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else str(v)


def option_actions(parser) -> list:
    """The options of a subcommand that a config holds: all but --help, --version and --config."""
    return [a for a in parser._actions if a.option_strings and a.dest not in ("help", "version", "config")
            and not isinstance(a, (argparse._HelpAction, argparse._VersionAction))]


#: options of a result.json's "config" that a repeated run does not take: its own output files
#: (written again only when named again) and --overwrite
NOT_REPEATED = ("overwrite", "video", "record")


def _load_config_file(path) -> tuple[dict, bool]:
    """The parsed content of ``path`` and whether it is JSON (a result.json)."""
    if not str(path).strip():
        raise ConfigError("--config: an empty value; expected a .toml file or a result.json")
    p = Path(path).expanduser()
    if not p.exists():
        raise ConfigError(f"--config {path}: no such file")
    if p.is_dir():
        raise ConfigError(f"--config {path}: is a folder, expected a .toml file or a result.json")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"--config {path}: cannot be read ({exc.strerror or exc})") from None
    is_json = p.suffix.lower() == ".json"
    try:
        text = raw.decode("utf-8")
        data = json.loads(text) if is_json else tomllib.loads(text)
    except UnicodeDecodeError:
        raise ConfigError(f"--config {path}: not a text file (expected UTF-8 TOML or JSON)") from None
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"--config {path}: not valid {'JSON' if is_json else 'TOML'} ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config {path}: expected a table of options, got {type(data).__name__}")
    return data, is_json


def read_config(path, command: str, commands=()) -> dict:
    """The options (key → value) that the config file ``path`` sets for ``command``.

    A TOML file: top-level keys apply to the command; a table named after a command (``[tracking]``)
    holds keys for that command only (and overrides the top level); tables of other commands are
    ignored. A .json file: a result.json, whose ``"config"`` (``{"command": …, "options": …}``) must be
    that of ``command``; the run's own output files and ``overwrite`` (:data:`NOT_REPEATED`) are not
    taken from it (name them again to write them). Raises :class:`ConfigError`."""
    data, is_json = _load_config_file(path)
    if is_json:
        cfg = data.get("config")
        if not isinstance(cfg, dict) or not isinstance(cfg.get("options"), dict):
            raise ConfigError(f"--config {path}: a .json config is a run's result.json with its \"config\" "
                              f"(written by this version); none found")
        if cfg.get("command") != command:
            raise ConfigError(f"--config {path}: holds the configuration of 'sonoservo {cfg.get('command')}', "
                              f"not of 'sonoservo {command}'")
        return {k: v for k, v in cfg["options"].items() if k not in NOT_REPEATED}
    out, table = {}, {}
    for k, v in data.items():
        if not isinstance(v, dict):
            out[k] = v
        elif k == command:
            table = v
        elif k not in commands:
            close = difflib.get_close_matches(k, list(commands), n=3)
            raise ConfigError(f"--config {path}: unknown table [{k}]: a table is named after a command"
                              + (f"; close matches: {', '.join(close)}" if close else
                                 f" ({', '.join(commands)})"))
    out, table = _one_spelling(path, out, ""), _one_spelling(path, table, f"[{command}] ")
    merged = {_spelling(k): (k, v) for k, v in out.items()}
    merged.update({_spelling(k): (k, v) for k, v in table.items()})   # the command's table wins
    return dict(merged.values())


def _spelling(key) -> str:
    return str(key).lstrip("-").replace("-", "_")


def _one_spelling(path, options: dict, where: str) -> dict:
    """``options`` unchanged, or a ConfigError when two of its keys name one option."""
    seen = {}
    for k in options:
        other = seen.setdefault(_spelling(k), k)
        if other != k:
            raise ConfigError(f"--config {path}: {where}{other!r} and {k!r} set the same option; keep one")
    return options


def resolved_config(parser, args) -> dict:
    """Every option's final value of the parsed ``args`` of a subcommand, by option name, with the
    command's name: what result.json stores under "config" (:func:`read_config` reads it back)."""
    options = {}
    for a in option_actions(parser):
        name = next((s[2:] for s in a.option_strings if s.startswith("--")), a.dest)
        v = getattr(args, a.dest, None)
        options[name] = v if v is None or isinstance(v, (bool, int, float, str, list)) else str(v)
    cfg = {"command": args.command, "options": options}
    if getattr(args, "config", None):
        cfg["file"] = str(args.config)
    return cfg


def add_record_option(g):
    """--record FILE.rrd (a Rerun recording of the run, :func:`sonoservo.tasks.record.record_run`)."""
    g.add_argument("--record", default=None, metavar="FILE.rrd",
                   help="write a Rerun recording of the run (open it with 'rerun FILE.rrd'): the current, desired "
                        "and difference images with the ROI, the probe and desired poses in 3-D in the volume's "
                        "bounds, the errors (and force) as time series, the stop reason; needs the extra "
                        "sonoservo[rerun] (checked before the run; an existing file needs --overwrite)")


def check_record(path, overwrite: bool = False):
    """--record checked before any work: a writable .rrd path and rerun-sdk importable; None stays None."""
    if path is None:
        return None
    from sonoservo.cli._common import check_output_file

    p = check_output_file(path, "--record", (".rrd",), overwrite=overwrite)
    from sonoservo.tasks.record import require_rerun

    require_rerun(f"--record {path}")
    return p


def output_name(out: Path, path) -> str:
    """An output file's name in result.json's "outputs": its name inside ``out``, else its full path."""
    v = Path(path)
    return v.name if v.absolute().parent == Path(out).absolute() else str(v)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="sonoservo",
        description="Intensity-based ultrasound visual servoing: simulator, servo tasks, studies.",
    )
    parser.add_argument("--version", action="version", version=f"sonoservo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{__name__}.{info.name}")
        if hasattr(mod, "register"):
            mod.register(sub)
    parser.subcommands = dict(sub.choices)
    for name, p in sub.choices.items():   # --config on every command, in one place
        p.command, p.commands = name, tuple(sub.choices)
        if "--config" not in p._option_string_actions:
            p.add_argument("--config", metavar="FILE", default=None, help=CONFIG_HELP)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where SIGINT raises KeyboardInterrupt: the run ends the same way."""


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) in the main thread for the block."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def terminated(signum, frame):
        raise Terminated

    old = signal.signal(signal.SIGTERM, terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _environment_message(exc: BaseException) -> str:
    """One line for an environment fault: the file and the system's reason, or the memory advice."""
    if isinstance(exc, MemoryError):
        return ("out of memory: reduce the sizes (--image-size, --roi-size, --block-size, the volume) or "
                "free memory")
    where = exc.filename if getattr(exc, "filename", None) is not None else None
    why = exc.strerror or str(exc) or type(exc).__name__
    if isinstance(exc, PermissionError):
        return f"permission denied: {where}" if where else f"permission denied ({why})"
    return f"{why}: {where}" if where else f"{type(exc).__name__}: {why}"


def _one_line(text) -> str:
    return " ".join(str(text).split())


#: a configuration field whose option has another name (the rest are the field with dashes)
_FIELD_OPTIONS = {"settle_time": "--settle", "min_ncc": "--reacquire-min-ncc", "tilt_sigma": "--tilt",
                  "jitter_sigma": "--jitter"}
#: the one-word fields whose checks name them (other one-word messages start with plain words)
_FIELD_WORDS = ("rate", "latency", "jitter", "drop", "duration", "period")


def _option_named(parser, msg: str) -> str:
    """``msg`` of a configuration's own check, which names its field ("loss_patience must be …"),
    with the field replaced by the command's option ("--loss-patience must be …")."""
    m = re.match(r"([a-z][a-z0-9]*(?:_[a-z0-9]+)+|[a-z]+)\b", msg)
    if not m or ("_" not in m.group(1) and m.group(1) not in _FIELD_WORDS):
        return msg
    options = {s for a in option_actions(parser) for s in a.option_strings}
    opt = _FIELD_OPTIONS.get(m.group(1), "--" + m.group(1).replace("_", "-"))
    return opt + msg[m.end():] if opt in options else msg


def _empty_options(parser, args) -> list[str]:
    """The options of ``args`` given as an empty (or blank) text: no option has "" as a value."""
    return [a.option_strings[-1] for a in option_actions(parser)
            if isinstance(getattr(args, a.dest, None), str) and not getattr(args, a.dest).strip()]


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (docs/OUTCOMES.md): 0 done, 1 a safe stop,
    2 bad input, 3 an environment fault or an internal error, 130 interrupted (SIGINT/SIGTERM).
    No traceback reaches the user unless SONOSERVO_DEBUG=1 (then unexpected errors re-raise)."""
    from sonoservo.servo.stops import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_USAGE

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    debug = os.environ.get("SONOSERVO_DEBUG", "").strip() not in ("", "0")
    name = f"sonoservo {args.command}"
    empty = _empty_options(parser.subcommands[args.command], args)
    if empty:   # e.g. --volume "" would otherwise mean "no volume": the embedded phantom
        print(f"{name}: error: {', '.join(empty)}: an empty value; give a value or leave the option out",
              file=sys.stderr)
        return EXIT_USAGE
    from sonoservo.cli import _common

    try:
        _common.set_run_config(resolved_config(parser.subcommands[args.command], args))
        with _sigterm_as_interrupt():
            rc = args.func(args)
    except (CLIError, ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError) as exc:
        if debug:
            raise
        print(f"{name}: error: {_option_named(parser.subcommands[args.command], str(exc))}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        how = "SIGTERM" if isinstance(exc, Terminated) else (str(exc) or "SIGINT")
        print(f"{name}: interrupted ({how})", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (OSError, MemoryError) as exc:
        if debug:
            raise
        print(f"{name}: error: {_one_line(_environment_message(exc))}", file=sys.stderr)
        return EXIT_FAILURE
    except Exception as exc:
        if debug:
            raise
        print(f"{name}: error: {_one_line(f'{type(exc).__name__}: {exc}')} (an internal error; "
              f"SONOSERVO_DEBUG=1 shows the traceback)", file=sys.stderr)
        return EXIT_FAILURE
    finally:
        _common.set_run_config(None)
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
