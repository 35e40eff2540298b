"""Argument types shared by the tools' command lines (torch-free, so any tool can use them)."""

from __future__ import annotations

import argparse
import math


def positive_int(text: str) -> int:
    """An integer >= 1 (argparse reports a non-integer as an invalid value)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def point_mm(text: str) -> tuple[float, float, float]:
    """``X,Y,Z`` in mm, three finite numbers."""
    parts = text.split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"need X,Y,Z (three numbers, mm), got {text!r}")
    return values  # type: ignore[return-value]
