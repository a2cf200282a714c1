"""argparse ``type=`` validators shared by the command-line registrations: a bad value is
rejected by argparse (exit 2, the option named) before any work starts."""

from __future__ import annotations

import argparse
import math


def names(text: str) -> list[str]:
    """Comma-separated names, blanks dropped."""
    return [x.strip() for x in text.split(",") if x.strip()]


def floats(text: str) -> list[float]:
    """Comma-separated numbers."""
    try:
        return [float(x) for x in names(text)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def positive_ints(text: str) -> tuple[int, ...]:
    """Comma-separated integers >= 1 (at least one)."""
    try:
        values = tuple(int(x) for x in names(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def positive_int(text: str) -> int:
    """One integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def _number(text: str, ok, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not ok(value):  # every test below fails on NaN
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """One finite number > 0."""
    return _number(text, lambda v: 0.0 < v < math.inf, "a finite number > 0")


def open_fraction(text: str) -> float:
    """One number strictly between 0 and 1."""
    return _number(text, lambda v: 0.0 < v < 1.0, "a number in (0, 1)")


def probabilities(text: str) -> list[float]:
    """Comma-separated numbers in [0, 1] (at least one), e.g. risk bounds."""
    values = floats(text)
    if not values or not all(0.0 <= v <= 1.0 for v in values):  # NaN fails too
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers in [0, 1], got {text!r}")
    return values


def ray_address(text: str) -> str:
    """A Ray cluster to join: ``auto``, ``ray://HOST:PORT`` (Ray Client) or ``HOST:PORT``."""
    value = text.strip()
    rest = value[len("ray://"):] if value.startswith("ray://") else value
    host, _, port = rest.rpartition(":")
    if value != "auto" and not (host and port.isdigit()):
        raise argparse.ArgumentTypeError(f"expected 'auto', ray://HOST:PORT or HOST:PORT, got {text!r}")
    return value


def split_spec(text: str) -> str:
    """A track split: a test fraction in (0, 1) (``0.3``) or ``FOLD/FOLDS`` (``2/5``, 1 <= FOLD
    <= FOLDS, FOLDS >= 2); returned as given (``jaxrisk.intent.windows.TrackSplit.parse``)."""
    t = text.strip()
    if "/" in t:
        a, _, b = t.partition("/")
        try:
            ok = int(b) >= 2 and 1 <= int(a) <= int(b)
        except ValueError:
            ok = False
    else:
        try:
            ok = 0.0 < float(t) < 1.0
        except ValueError:
            ok = False
    if not ok:
        raise argparse.ArgumentTypeError(f"expected a test fraction in (0, 1) such as 0.3, or FOLD/FOLDS "
                                         f"such as 2/5, got {text!r}")
    return t
