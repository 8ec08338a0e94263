"""Typed, checked reads from the tables of a TOML file (a scene file, a calibration target
description): each read names the key, the value and what was expected, and a key nobody
read is an error with a "did you mean" hint."""
from __future__ import annotations

import difflib
import math

from ..model.errors import SceneError

MISSING = object()
#: integers beyond this are no count anyone means (and would not convert to floats exactly)
MAX_INTEGER = 2 ** 53
#: numbers beyond this (mm: a million km) or positive ones below MIN_POSITIVE overflow the geometry
MAX_NUMBER = 1e12
MIN_POSITIVE = 1e-12


class TableReader:
    """Typed reads from one TOML table; ``done()`` rejects keys nobody read; a missing required
    key that looks like a misspelt one of ``known`` is named as the typo."""

    known: frozenset = frozenset()

    seen: set[str]                      # the keys read

    def __init__(self, data, path: str):
        if not isinstance(data, dict):
            raise SceneError(f"{path}: expected a table, got {data!r}")
        self.data, self.path, self.seen = data, path, set()

    def _get(self, key, default):
        self.seen.add(key)
        if key in self.data:
            return self.data[key]
        if default is MISSING:
            # a misspelt required key is reported as the unknown key it is, not only as missing
            unknown = [k for k in self.data if isinstance(k, str) and k not in self.known]
            typos = difflib.get_close_matches(key, unknown, n=1)
            if typos:
                raise SceneError(f"{self.path}.{typos[0]}: unknown key (did you mean {key!r}?); "
                                 f"{self.path}.{key} is missing (required)")
            raise SceneError(f"{self.path}.{key}: missing (required)")
        return default

    def _fail(self, key, value, expected):
        raise SceneError(f"{self.path}.{key} = {value!r}: expected {expected}")

    def number(self, key, default=MISSING, *, positive=False, nonnegative=False):
        v = self._get(key, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self._fail(key, v, "a finite number")
        if abs(v) > MAX_NUMBER:
            self._fail(key, v, f"a number of magnitude at most {MAX_NUMBER:g}")
        if positive and v <= 0:
            self._fail(key, v, "a number > 0")
        if positive and v < MIN_POSITIVE:
            self._fail(key, v, f"a number >= {MIN_POSITIVE:g}")
        if nonnegative and v < 0:
            self._fail(key, v, "a number >= 0")
        return float(v)

    def integer(self, key, default=MISSING, *, minimum=None):
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            self._fail(key, v, "an integer")
        if minimum is not None and v < minimum:
            self._fail(key, v, f"an integer >= {minimum}")
        if abs(v) > MAX_INTEGER:
            self._fail(key, v, f"an integer of at most {MAX_INTEGER}")
        return int(v)

    def vector(self, key, n, default=MISSING, *, kind=float, positive=False):
        v = self._get(key, default)
        if v is None and default is None:           # an optional vector left out
            return None
        what = f"a list of {n} {'positive ' if positive else ''}{'integers' if kind is int else 'numbers'}"
        if not isinstance(v, (list, tuple)) or len(v) != n:
            self._fail(key, v, what)
        for e in v:
            if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e):
                self._fail(key, v, what)
            if kind is int and (not isinstance(e, int) or abs(e) > MAX_INTEGER):
                self._fail(key, v, what + f" (at most {MAX_INTEGER})")
            if positive and e <= 0:
                self._fail(key, v, what)
            if abs(e) > MAX_NUMBER or (positive and e < MIN_POSITIVE):
                self._fail(key, v, what + f" of magnitude {MIN_POSITIVE:g} to {MAX_NUMBER:g}")
        return tuple(kind(e) for e in v)

    def numbers(self, key, default=MISSING, *, positive=False):
        v = self._get(key, default)
        if not isinstance(v, (list, tuple)) or not v:
            self._fail(key, v, "a non-empty list of numbers")
        return self.vector(key, len(v), positive=positive)

    def choice(self, key, options, default=MISSING):
        v = self._get(key, default)
        if v not in options:
            self._fail(key, v, "one of " + ", ".join(repr(o) for o in options))
        return v

    def string(self, key, default=MISSING):
        v = self._get(key, default)
        if v is not None and not isinstance(v, str):
            self._fail(key, v, "a string")
        return v

    def boolean(self, key, default=MISSING):
        v = self._get(key, default)
        if not isinstance(v, bool):
            self._fail(key, v, "true or false")
        return v

    def table(self, key, default=MISSING):
        v = self._get(key, default)
        if v is None:
            return None
        return type(self)(v, f"{self.path}.{key}")

    def done(self):
        for key in self.data:
            if key not in self.seen:
                close = difflib.get_close_matches(key, sorted(self.seen), n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                known = ", ".join(sorted(self.seen))
                raise SceneError(f"{self.path}.{key}: unknown key{hint}; known keys: {known}")
