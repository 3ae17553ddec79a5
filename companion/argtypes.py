"""Command-line argument types: every numeric argument range-checked, errors in one line.

``OneLineParser`` is the ``argparse.ArgumentParser`` of ``companion`` and its
subcommands: a usage error is one line on stderr and exit status 2, e.g.
``companion: config error: --imu-rate: 5000 is outside [4, 1000] Hz``. The type
functions here raise ``argparse.ArgumentTypeError`` with the reason; argparse adds the
flag. ``join_negative_values`` lets a value that starts with '-' follow its option
(``--origin -33.86,151.21,20``), which argparse alone would read as an unknown option.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from typing import Callable, Iterable

EXIT_USAGE = 2
SEED_MAX = 2**32 - 1  # numpy's seed range
ORIGIN_ALT_RANGE_M = (-1000.0, 50_000.0)
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)")


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line errors (module doc); subparsers inherit the class."""

    def error(self, message: str):  # noqa: D102 - argparse's hook
        m = re.match(r"^argument ([^:]+): (.*)$", message, re.S)
        if m is not None:
            flag = m.group(1).split("/")[-1]  # "-o/--output" -> "--output"
            line = f"companion: config error: {flag}: {m.group(2)}"
        else:
            line = f"companion: error: {message} (see {self.prog} --help)"
        print(" ".join(line.split()), file=sys.stderr)
        sys.exit(EXIT_USAGE)


def join_negative_values(argv: Iterable[str], options: Iterable[str]) -> list[str]:
    """``OPT -1.5`` -> ``OPT=-1.5`` for the ``options`` that take a value, so that a
    negative number (or list starting with one) is taken as the option's value."""
    opts = set(options)
    out: list[str] = []
    it = iter(argv)
    for tok in it:
        if tok in opts:
            nxt = next(it, None)
            if nxt is not None and _NEGATIVE_VALUE.match(nxt):
                out.append(f"{tok}={nxt}")
                continue
            out.append(tok)
            if nxt is not None:
                out.append(nxt)
            continue
        out.append(tok)
    return out


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def number(lo: float, hi: float, *, unit: str = "", integer: bool = False,
           lo_open: bool = False, extra: Callable[[float], None] | None = None):
    """A type function: a finite number in [lo, hi] (``lo_open``: (lo, hi]);
    ``extra(value)`` may raise ``ArgumentTypeError`` for a further rule."""
    kind = "an integer" if integer else "a number"
    rng = f"{'(' if lo_open else '['}{_fmt(lo)}, {_fmt(hi)}]{' ' + unit if unit else ''}"

    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind} in {rng}, got {text!r}") from None
        if not math.isfinite(value) or value > hi or value < lo or (lo_open and value == lo):
            raise argparse.ArgumentTypeError(f"{text} is outside {rng}")
        if extra is not None:
            extra(value)
        return value

    parse.__name__ = "integer" if integer else "number"  # argparse names the type on errors
    return parse


def seconds(text: str) -> float:
    """A positive, finite duration in seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a duration in seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"{text}: a duration must be a finite number > 0 s")
    return value


def seed(text: str) -> int:
    return number(0, SEED_MAX, integer=True)(text)


def origin(text: str) -> list[float]:
    """``LAT,LON,ALT_M``: latitude (-90, 90), longitude [-180, 180], altitude in
    ``ORIGIN_ALT_RANGE_M`` metres above mean sea level."""
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT_M, got {text!r}") from None
    if len(parts) != 3 or not all(math.isfinite(p) for p in parts):
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT_M, got {text!r}")
    lat, lon, alt = parts
    if not -90.0 < lat < 90.0:
        raise argparse.ArgumentTypeError(f"latitude {lat:g} is outside (-90, 90) deg")
    if not -180.0 <= lon <= 180.0:
        raise argparse.ArgumentTypeError(f"longitude {lon:g} is outside [-180, 180] deg")
    lo, hi = ORIGIN_ALT_RANGE_M
    if not lo <= alt <= hi:
        raise argparse.ArgumentTypeError(f"altitude {alt:g} is outside [{lo:g}, {hi:g}] m")
    return parts
