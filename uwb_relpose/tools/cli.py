"""Command-line helpers shared by plan, evaluate and calibrate: one-line errors, exit codes."""

import argparse
import math
import sys
from typing import Optional, Sequence

EXIT_USAGE = 2


class UsageError(Exception):
    """Bad input found after parsing; the message names the argument and the fix."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line and exit code 2."""

    def error(self, message):
        """Print one line (no usage dump) and exit 2."""
        self.exit(EXIT_USAGE, f'{self.prog}: error: {message} (see --help)\n')


def _number(text: str, ok, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or not ok(value):
        raise argparse.ArgumentTypeError(f'must be {what}, got {text!r}')
    return value


def positive(text: str) -> float:
    """Parse a finite number > 0 (argparse type)."""
    return _number(text, lambda v: v > 0.0, 'a positive number')


def nonnegative(text: str) -> float:
    """Parse a finite number >= 0 (argparse type)."""
    return _number(text, lambda v: v >= 0.0, 'a number >= 0')


def finite(text: str) -> float:
    """Parse a finite number (argparse type)."""
    return _number(text, lambda v: True, 'a finite number')


def count(text: str) -> int:
    """Parse a whole number >= 1 (argparse type)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be a whole number >= 1, got {text!r}')
    return value


def have_matplotlib() -> bool:
    """Return True if the optional matplotlib can be imported."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def run_main(prog: str, build_parser, run, errors,
             argv: Optional[Sequence[str]] = None) -> int:
    """Parse argv and run; the given error types become one line on stderr and exit 2."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:           # --help (0) or a usage error (2, already printed)
        return exc.code if isinstance(exc.code, int) else 0
    try:
        return run(args)
    except tuple(errors) as exc:
        print(f'{prog}: error: {exc}', file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f'{prog}: interrupted', file=sys.stderr)
        return 130
