"""Argument types shared by the commands: each refuses a bad value with a message naming it."""

from __future__ import annotations

import argparse
import math
from typing import Callable, TypeVar

_N = TypeVar("_N", int, float)


def _checked(convert: Callable[[str], _N], noun: str, unit: str, accept: Callable[[_N], bool], condition: str):
    """An argument type: ``convert(text)`` if ``accept`` takes it; a refusal names the value and the ``condition``."""

    def parse(text: str) -> _N:
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a {noun} of {unit}") from None
        if not accept(value):
            raise argparse.ArgumentTypeError(f"must be {condition}, got {text}")
        return value

    parse.__name__ = unit  # what argparse shows in its messages
    return parse


def positive(unit: str):
    """An argument type: a finite number of ``unit`` > 0, refused with a message naming the unit."""
    return _checked(float, "number", unit, lambda v: math.isfinite(v) and v > 0, f"a finite number of {unit} > 0")


#: A finite number of seconds > 0.
seconds = positive("seconds")

#: A finite number of seconds >= 0.
non_negative_seconds = _checked(
    float, "number", "seconds", lambda v: math.isfinite(v) and v >= 0, "a finite number of seconds >= 0"
)


def positive_int(what: str):
    """An argument type: a whole number of ``what`` >= 1, refused with a message naming it."""
    return _checked(int, "whole number", what, lambda v: v >= 1, f"a whole number of {what} >= 1")


def existing_file(text: str) -> str:
    """An argument type: the path of a file that exists."""
    from pathlib import Path

    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"{text!r}: no such file")
    return text
