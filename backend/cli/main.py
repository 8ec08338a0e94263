"""``flame-tomography`` command line: the parser, built from one module per verb (each with
``add_parser(sub)`` and its command), and ``main``: errors as one line, the exit statuses.

    flame-tomography simulate SCENE ...                 (simulate.py)
    flame-tomography check SCENE ...                    (check.py)
    flame-tomography study angular|reconstruction|design|quality ...            (study.py)
    flame-tomography bench [products|build|reconstruction|sequence|scaling|assembled] ...  (bench.py)
    flame-tomography reconstruct SCENE ...              (reconstruct.py)
    flame-tomography reconstruct-sequence SCENE ...     (reconstruct_sequence.py)
    flame-tomography demo ...                           (demo.py)
    flame-tomography calibrate-cameras SCENE ...        (calibrate_cameras.py)
    flame-tomography calibrate WHITE ...                (calibrate.py)
    flame-tomography design SCENE [SCENE ...] | design compare|optimize ...     (design.py)
    flame-tomography devices ...                        (devices.py)

``demo``, ``study`` and ``bench`` run ``flame_tomography.experiments``, imported only when
they run.
"""
from __future__ import annotations

import argparse
import os
import sys
import traceback

from ..files.io import FileFormatError
from ..measurements.images import MeasurementError
from ..model.backends.opencl import OpenCLUnavailable, working_device
from ..scene.scene import SceneError
from . import (
    bench,
    calibrate,
    calibrate_cameras,
    check,
    demo,
    design,
    devices,
    reconstruct,
    reconstruct_sequence,
    simulate,
    study,
)

#: the verbs' modules, in the order ``--help`` lists them; a module with ``route`` gives its
#: group a default sub-command
VERBS = (simulate, check, study, bench, reconstruct, reconstruct_sequence, demo, calibrate_cameras, calibrate,
         design, devices)


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one line (exit status 2), like every other input error."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="flame-tomography", description="``flame-tomography`` command line: "
                                                                     "a thin layer over the backend API.")
    sub = p.add_subparsers(dest="command", required=True)
    for verb in VERBS:
        verb.add_parser(sub)
    return p


def route(argv: list[str], parser) -> list[str]:
    """The command line with the default sub-command of a group written out (``design A.toml``
    is ``design compare A.toml``, ``bench --problem small`` is ``bench products --problem small``)."""
    for verb in VERBS:
        if hasattr(verb, "route"):
            argv = verb.route(argv, parser)
    return argv


#: where an internal error should be reported (printed with it)
REPORT_TO = "the Flame Tomography issue tracker"
#: set to 1 to see the traceback of an internal error
DEBUG_ENV = "FLAME_TOMO_DEBUG"
#: exit status of an internal error (a bug), beside 0 (done), 2 (bad input) and 130 (Ctrl-C)
EXIT_INTERNAL = 3


def _error(text) -> int:
    print(f"error: {text}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    """Exit status: 0 done; 2 bad input (one line ``error: ...`` naming the key or file),
    also from argparse; 130 Ctrl-C (``cancelled``); 3 an internal error (a bug: one line
    asking to report it; the traceback with ``FLAME_TOMO_DEBUG=1``)."""
    parser = build_parser()
    args = parser.parse_args(route(list(sys.argv[1:] if argv is None else argv), parser))
    try:
        if getattr(args, "device", None) is not None:    # a named device that does not work: said first
            working_device(args.device)
        return args.func(args)
    except (SceneError, FileFormatError, OpenCLUnavailable, MeasurementError) as e:
        return _error(e)
    except KeyboardInterrupt:
        print("cancelled", file=sys.stderr)
        return 130
    except MemoryError:
        return _error("not enough memory for this problem; use fewer voxels, fewer angular cells "
                      "(model.angular_samples) or a smaller detector")
    except OSError as e:                        # a path the user gave: unwritable, full, missing
        where = f"{e.filename}: " if e.filename else ""
        return _error(f"{where}{e.strerror or e}")
    except Exception as e:
        if _opencl_out_of_memory(e):
            return _error(f"the OpenCL device ran out of memory ({e}); use fewer angular cells, a "
                          f"coarser model.array_pitch, a smaller detector or volume")
        if os.environ.get(DEBUG_ENV) == "1":
            traceback.print_exc()
        message = " ".join(str(e).split())
        print(f"internal error: {type(e).__name__}: {message}; please report it at {REPORT_TO} with the "
              f"command you ran{'' if os.environ.get(DEBUG_ENV) == '1' else f' ({DEBUG_ENV}=1 shows the traceback)'}",
              file=sys.stderr)
        return EXIT_INTERNAL


def _opencl_out_of_memory(e: Exception) -> bool:
    """An OpenCL allocation failure (resource limits, not a bug)."""
    if type(e).__module__.split(".")[0] != "pyopencl":
        return False
    text = str(e).upper()
    return any(k in text for k in ("MEM_OBJECT_ALLOCATION_FAILURE", "OUT_OF_RESOURCES", "OUT_OF_HOST_MEMORY",
                                   "INVALID_BUFFER_SIZE"))


if __name__ == "__main__":
    raise SystemExit(main())
