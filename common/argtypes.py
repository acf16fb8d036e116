"""Argument types shared by the commands: each refuses a bad value with a message naming it."""

from __future__ import annotations

import argparse
import math


def positive(unit: str):
    """An argument type: a finite number of ``unit`` > 0, refused with a message naming the unit."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number of {unit}") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"must be a finite number of {unit} > 0, got {text}")
        return value

    parse.__name__ = unit  # what argparse shows in its messages
    return parse


#: A finite number of seconds > 0.
seconds = positive("seconds")


def non_negative_seconds(text: str) -> float:
    """A finite number of seconds >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds >= 0, got {text}")
    return value
