"""What the verbs' arguments share: argparse types that refuse a bad value with one line naming
it, and the ``--device`` help."""

from __future__ import annotations

import argparse
import math

DEVICE_HELP = ("OpenCL device: 'cpu', 'gpu', or an index/name fragment "
               "(default: $FLAME_TOMO_DEVICE, else a GPU if present, else the CPU)")


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1")
    return v


def positive_number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number > 0") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number > 0")
    return v


def with_default_subcommand(argv: list[str], parser, verb: str, default: str, bare: bool = False) -> list[str]:
    """``VERB ...`` as ``VERB DEFAULT ...`` when the word after ``VERB`` is none of its
    sub-commands nor a help flag (and, with ``bare``, when nothing follows ``VERB``)."""
    if argv[:1] != [verb] or (len(argv) == 1 and not bare):
        return argv
    group = parser._subparsers._group_actions[0].choices[verb]
    names = group._subparsers._group_actions[0].choices
    if len(argv) == 1 or (argv[1] not in names and argv[1] not in ("-h", "--help")):
        return [verb, default] + argv[1:]
    return argv
