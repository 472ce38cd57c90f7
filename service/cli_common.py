"""What every ``gimbal-mc`` command module shares: the exit codes, ``InputError``, the
click parameter types, the one-line error format and the wrapper that runs a command body.

It lives apart from service/cli.py so that the command modules (cli_jobs, cli_paper,
cli_validity) and the root group in cli.py all import it, and cli.py imports them,
without an import circle.

Every bad input ends as one line on stderr, ``gimbal-mc: error: FIELD: message (allowed:
...)``, and exit code 2: the click types below fail with ``got VALUE`` and carry their
``allowed`` text, so a range click checks reads the same as one a command body checks.
"""

from __future__ import annotations

import contextlib
import math
import sys
from types import SimpleNamespace
from typing import Any, Callable, Sequence

import click

from gimbal_mc.jobs.jsonable import to_jsonable
# one implementation for the CLI and the service's 422s
from gimbal_mc.jobs.spec_errors import spec_error_lines

EXIT_USAGE = 2
#: 128 + SIGINT, the shell's convention for a command stopped by Ctrl-C
EXIT_INTERRUPTED = 130
PROG = "gimbal-mc"
#: ``obj`` of a parse-only invocation (cli.parse_command): run_body hands back the values
#: instead of running the command
PARSE_ONLY = "parse-only"


class InputError(ValueError):
    """Bad command-line input that neither click's types nor the engine validate."""

    def __init__(self, field: str, message: str, allowed: str = ""):
        self.field = field
        self.allowed = allowed
        super().__init__(f"{field}: {message}" + (f" (allowed: {allowed})" if allowed else ""))


#: plain JSON for --json output (the same conversion the REST routes use)
_jsonable = to_jsonable


# --------------------------------------------------------------------------- click types

def _bounds(kind: type, low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    if kind is int and low is not None and high is not None and not (low_open or high_open):
        return f"{low}..{high}"
    parts = []
    if low is not None:
        parts.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        parts.append(f"{'<' if high_open else '<='} {high:g}")
    return " and ".join(parts) or ("an integer" if kind is int else "a finite number")


class IntRange(click.IntRange):
    """click's IntRange, failing with ``got VALUE``; the error line adds ``allowed``."""

    def __init__(self, min: int | None = None, max: int | None = None, **kw: Any):
        super().__init__(min, max, **kw)
        self.allowed = _bounds(int, min, max, self.min_open, self.max_open)
        self.name = "integer"  # the metavar INTEGER; click's help shows the range beside it

    def convert(self, value: Any, param, ctx) -> int:
        number = click.INT.convert(value, param, ctx)
        try:
            return super().convert(number, param, ctx)
        except click.BadParameter:
            self.fail(f"got {number}", param, ctx)


class FloatRange(click.FloatRange):
    """click's FloatRange that also refuses NaN and infinity (click's own lets NaN through:
    every comparison with NaN is false, so NaN is never "out of range")."""

    def __init__(self, min: float | None = None, max: float | None = None, **kw: Any):
        super().__init__(min, max, **kw)
        self.allowed = _bounds(float, min, max, self.min_open, self.max_open)
        self.name = "float"

    def convert(self, value: Any, param, ctx) -> float:
        number = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"got {number}", param, ctx)
        try:
            return super().convert(number, param, ctx)
        except click.BadParameter:
            self.fail(f"got {number:g}", param, ctx)


class Finite(click.ParamType):
    """Any finite number: click's FLOAT refuses no NaN or infinity, and an unbounded
    FloatRange would print a range of None in the help."""

    name = "float"
    allowed = "a finite number"

    def convert(self, value: Any, param, ctx) -> float:
        number = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"got {number}", param, ctx)
        return number


FINITE = Finite()


class Choice(click.Choice):
    """click's Choice, failing with ``got 'VALUE'``; the error line lists the choices."""

    def __init__(self, choices: Sequence[str]):
        super().__init__(choices)
        self.allowed = ", ".join(choices)

    def convert(self, value: Any, param, ctx) -> str:
        try:
            return super().convert(value, param, ctx)
        except click.BadParameter:
            self.fail(f"got {value!r}", param, ctx)


class NumberList(click.ParamType):
    """Comma-separated numbers (``5,10,25``), each passing ``ok``; ``distinct`` refuses repeats."""

    name = "list"

    def __init__(self, allowed: str, ok: Callable[[float], bool] = math.isfinite, distinct: bool = False,
                 metavar: str = "X1,X2,..."):
        self.allowed, self.ok, self.distinct, self.metavar = allowed, ok, distinct, metavar

    def get_metavar(self, param, ctx=None) -> str:  # click 8.1 passes (param), 8.2 (param, ctx)
        return self.metavar

    def convert(self, value: Any, param, ctx) -> list[float]:
        if isinstance(value, (list, tuple)):  # a default already converted
            return list(value)
        try:
            values = [float(x) for x in str(value).split(",") if x.strip()]
        except ValueError:
            self.fail(f"not a comma-separated list of numbers: {value!r}", param, ctx)
        if not values:
            self.fail("empty", param, ctx)
        if self.distinct and len(set(values)) != len(values):
            self.fail(f"repeated values in {value!r}", param, ctx)
        for v in values:
            if not self.ok(v):
                self.fail(f"got {v:g}", param, ctx)
        return values


# --------------------------------------------------------------------------- errors

def field_of(param: click.Parameter | None) -> str:
    """The name an error line gives a parameter: the long option without dashes
    (``t-end``), or an argument's name (``spec``)."""
    if param is None:
        return ""
    if isinstance(param, click.Option):
        longest = max(param.opts, key=len)
        return longest.lstrip("-")
    return param.name or ""


def error_line(exc: click.ClickException) -> str:
    """One line for a click error: ``gimbal-mc: error: FIELD: message (allowed: ...)``."""
    param = getattr(exc, "param", None)
    if isinstance(exc, click.MissingParameter) and param is not None:
        if isinstance(param, click.Option):
            how = f"{max(param.opts, key=len)} {param.metavar or param.type.name.upper()}"
        else:
            how = (param.metavar or param.name or "").upper()
        return f"{PROG}: error: {field_of(param)}: required ({how})"
    if isinstance(exc, click.BadParameter) and param is not None:
        allowed = getattr(param.type, "allowed", None) or {"integer": "an integer", "float": "a number"}.get(
            param.type.name, "")
        message = exc.message.rstrip(".")
        if allowed and "allowed:" not in message:
            message += f" (allowed: {allowed})"
        return f"{PROG}: error: {field_of(param)}: {message}"
    return f"{PROG}: error: {' '.join(exc.format_message().split())}"


def run_body(body: Callable[[SimpleNamespace], int], params: dict[str, Any]) -> int:
    """Run a command body on the parsed values (``args.NAME``, as the bodies were written
    for argparse), mapping what it raises to an exit code and one line on stderr."""
    from gimbal_mc.engine.params import ParameterError

    ctx = click.get_current_context()
    command = ctx.command_path.removeprefix(PROG).strip()
    if ctx.find_root().obj == PARSE_ONLY:
        return SimpleNamespace(command=command, **params)
    try:
        return body(SimpleNamespace(**params))
    except (ParameterError, InputError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:  # a command without resumable state of its own: one line, no traceback
        print(f"interrupted: {PROG} {command} stopped", file=sys.stderr)
        return EXIT_INTERRUPTED
    except ModuleNotFoundError as exc:  # an optional engine part (reference, closed_loop) not in this build
        if not (exc.name or "").startswith("gimbal_mc.engine."):
            raise
        print(f"{PROG}: error: {exc.name} is not available in this build", file=sys.stderr)
        return 1


def command(name: str, body: Callable[[SimpleNamespace], int], help: str, params: list[click.Parameter],
            **kw: Any) -> click.Command:
    """A click command that runs ``body(args)`` on the parsed values (see run_body)."""
    def callback(**values: Any) -> int:
        return run_body(body, values)

    return click.Command(name, callback=callback, params=params, help=help, **kw)


def option(*decls: str, **kw: Any) -> click.Option:
    return click.Option(list(decls), **kw)


def flag(decl: str, help: str = "") -> click.Option:
    return click.Option([decl], is_flag=True, default=False, help=help or None)


# --------------------------------------------------------------------------- shared bodies

def _fmt(value: Any, *, digits: int = 6, nonfinite: str | None = None, bool_words: bool = False) -> str:
    """A table cell: "-" for None/NA, integers as integers, floats to ``digits`` significant
    digits; ``nonfinite`` replaces nan/inf (default: Python's own spelling); with
    ``bool_words`` a bool is "yes"/"no"."""
    if value is None:
        return "-"
    try:
        import pandas as pd

        if value is pd.NA:
            return "-"
    except ImportError:  # pragma: no cover
        pass
    if isinstance(value, str):
        return value
    if bool_words and isinstance(value, bool):
        return "yes" if value else "no"
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    if not math.isfinite(v):
        return str(v) if nonfinite is None else nonfinite
    if v == int(v) and abs(v) < 1e15 and not isinstance(value, float):
        return str(int(v))
    return f"{v:.{digits}g}"


def _load_spec(path: str):
    from pydantic import ValidationError

    from gimbal_mc.jobs.spec import SpecFileError, load_spec

    try:
        return load_spec(path)
    except ValidationError as exc:
        raise InputError("spec", f"{path}: " + "; ".join(spec_error_lines(exc))) from None
    except UnicodeDecodeError as exc:
        raise InputError("spec", f"{path}: not UTF-8 text (byte {exc.start} is {exc.object[exc.start:exc.start + 1]!r})",
                         "a UTF-8 TOML, YAML or JSON file") from None
    except (SpecFileError, OSError) as exc:
        raise InputError("spec", str(exc)) from None


@contextlib.contextmanager
def sample_progress(description: str, quiet: bool = False):
    """A progress bar on stderr for a study: yields ``progress(done, total)`` (samples), or
    None when quiet. The bar is transient: the command's own output follows it."""
    if quiet:
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    bar: Progress | None = None  # started at the first report, so an input error prints alone
    task = None

    def progress(done: int, total: int) -> None:
        nonlocal bar, task
        if bar is None:
            bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("samples"),
                           TimeElapsedColumn(), console=Console(stderr=True), transient=True)
            bar.start()
            task = bar.add_task(description, total=total)
        bar.update(task, completed=done, total=total)

    try:
        yield progress
    finally:
        if bar is not None:
            bar.stop()


def preset_model_options(preset: str) -> dict:
    """The model options of a preset (a shipped name or a file): its [options] table."""
    from gimbal_mc.engine.params import preset_options

    return preset_options(preset)
