"""A property-based test.  Valid scene files mutated in their keys (rename, delete, add),
types (number <-> string <-> list <-> table), values (0, negative, huge, nan, inf) and bytes
(flip, truncate, insert) give exit status 0, or 2 with exactly one line on stderr; never a
traceback, an internal error (status 3) or a hang (each case under a time limit)."""
import contextlib
import copy
import io
import json
import math
import re
import signal
import threading

import pytest
import scenes
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flame_tomography.backend import Scene
from flame_tomography.backend.cli.main import main

CASE_SECONDS = 10             # the alarm: a case that runs longer is a hang

BASES = [
    scenes.scene(scenes.single_lens(pixels=16, pitch=0.2, k=2), shape=(4, 4, 4), voxel=5.0),
    scenes.scene(scenes.plenoptic(pixels=24, pitch=0.05, k=2), scenes.single_lens("side", pixels=8, pitch=0.4,
                                                                                   k=2, yaw=30),
                 shape=(4, 4, 4), voxel=5.0),
]
for _b in BASES:
    _b["reconstruction"] = {"iterations": 3, "beta": 1e-3}
    _b["camera"][0]["measurement"] = {"image": "images/a.exr"}

KEY = st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12)
SCALARS = st.one_of(
    st.sampled_from([0, -1, 1, 2, 3, 10**6, 10**18, 2**63 - 1, -(2**63), 0.0, -0.0, -1.5, 1e-300, 1e300,
                     1e38, math.nan, math.inf, -math.inf, True, False, "", "torch", "hex", "pillbox", "x"]),
    st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
    st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=8))
VALUES = st.recursive(SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                        st.dictionaries(KEY, inner, max_size=3)), max_leaves=6)


# -- a TOML writer for any mutated dict (nan, inf, mixed arrays, quoted keys) ------------------------

def _key(k) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(max(min(v, 2**63 - 1), -(2**63)))              # TOML integers are 64-bit
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(e) for e in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(e)}" for k, e in v.items()) + " }"
    raise TypeError(type(v))


def to_toml(d: dict) -> str:
    scalars = [f"{_key(k)} = {_value(v)}" for k, v in d.items()
               if not isinstance(v, dict) and not (isinstance(v, list) and v and all(isinstance(e, dict) for e in v))]
    tables = []
    for k, v in d.items():
        if isinstance(v, dict):
            tables += [f"[{_key(k)}]"] + [f"{_key(a)} = {_value(b)}" for a, b in v.items()] + [""]
        elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
            for item in v:
                tables += [f"[[{_key(k)}]]"] + [f"{_key(a)} = {_value(b)}" for a, b in item.items()] + [""]
    return "\n".join(scalars + [""] + tables)


# -- mutations --------------------------------------------------------------------------------------

def _containers(node, path=()):
    """Every (path, container) in a nested dict/list, the root included."""
    yield path, node
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        if isinstance(v, (dict, list)):
            yield from _containers(v, path + (k,))


def _retype(v, draw):
    options = [0.5, "text", [v], {"value": v}, 7]
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        options += [str(v), [v, v]]
    if isinstance(v, list):
        options += [v[:1], v + v, v[0] if v else 0, {"a": v}]
    if isinstance(v, dict):
        options += [list(v.values()), 3, "table"]
    return draw(st.sampled_from(options))


def _tweak(v, draw):
    if isinstance(v, bool) or isinstance(v, str):
        return draw(SCALARS)
    if isinstance(v, int):
        return draw(st.sampled_from([0, 1, 2, -1, 3, 64, 1000, 10**6, 10**9, 2**53 + 1]))
    if isinstance(v, float):
        return draw(st.sampled_from([0.0, -v, v * 1e-6, v * 1e6, v * 1e300, v + 1e-9, 1e-300, 1e300, math.nan,
                                     math.inf, -math.inf, v * 2, v / 3]))
    if isinstance(v, list) and v:
        i = draw(st.integers(0, len(v) - 1))
        return v[:i] + [_tweak(v[i], draw)] + v[i + 1:]
    return v


@st.composite
def mutated_scene(draw):
    d = copy.deepcopy(draw(st.sampled_from(BASES)))
    for _ in range(draw(st.integers(1, 2))):
        containers = [(p, c) for p, c in _containers(d) if c]
        _, node = draw(st.sampled_from(containers))
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        key = draw(st.sampled_from(keys))
        op = draw(st.sampled_from(["rename", "delete", "add", "retype", "value", "number", "number", "number"]))
        if op == "rename" and isinstance(node, dict):
            new = draw(st.one_of(KEY, st.just(key[:-1] + key[-1:] * 2), st.just(key[1:] or "x"),
                                 st.just(key[::-1])))
            node[new] = node.pop(key)
        elif op == "delete":
            del node[key]
        elif op == "add" and isinstance(node, dict):
            node[draw(KEY)] = draw(VALUES)
        elif op == "retype":
            node[key] = _retype(node[key], draw)
        elif op == "number":                 # a number for a number, of the same kind: mostly valid
            node[key] = _tweak(node[key], draw)
        else:
            node[key] = draw(VALUES) if not isinstance(node[key], list) or draw(st.booleans()) else \
                [draw(SCALARS) if draw(st.booleans()) else e for e in node[key]]
    return to_toml(d).encode()


@st.composite
def mutated_bytes(draw):
    data = bytearray(to_toml(draw(st.sampled_from(BASES))).encode())
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["flip", "truncate", "insert"]))
        i = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "flip" and data:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "truncate":
            del data[i:]
        else:
            data[i:i] = draw(st.binary(min_size=1, max_size=4))
    return bytes(data)


# -- the property -----------------------------------------------------------------------------------

class Hang(BaseException):         # not an Exception: main()'s last-resort handler must not take it
    pass


@contextlib.contextmanager
def alarm(seconds):
    """Raise ``Hang`` in the main thread after ``seconds`` (a guard beside hypothesis' deadline,
    which only measures a case once it has returned)."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGALRM"):
        yield
        return

    def fire(signum, frame):
        raise Hang(f"a case ran over {seconds} s")
    previous = signal.signal(signal.SIGALRM, fire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def run_cli(argv, seconds=CASE_SECONDS) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), alarm(seconds):
        try:
            status = main(argv)
        except SystemExit as e:              # argparse
            status = e.code
    return status, out.getvalue(), err.getvalue()


def assert_clean(content: bytes, argv_for, seconds=CASE_SECONDS) -> None:
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scene.toml"
        path.write_bytes(content)
        status, out, err = run_cli(argv_for(path, Path(tmp)), seconds)
    lines = err.strip().splitlines()
    assert "Traceback" not in err and "internal error" not in err, (content, err)
    assert status in (0, 2), (status, content, err)
    if status == 2:
        assert len(lines) == 1 and lines[0].startswith("error: "), (content, err)


def _check(path, tmp):
    return ["check", str(path), "--backend", "numpy"]


def _simulate(path, tmp):
    return ["simulate", str(path), "--backend", "numpy", "--quiet", "--out", str(tmp / "out")]


FAST = settings(max_examples=200, deadline=5000, suppress_health_check=[HealthCheck.too_slow], derandomize=True)


def test_the_bases_are_valid():
    for d in BASES:
        assert Scene.from_dict(d)
        assert_clean(to_toml(d).encode(), _check)


@FAST
@given(mutated_scene())
def test_mutated_scenes_give_one_line_or_success(content):
    assert_clean(content, _check)


@settings(max_examples=100, deadline=5000, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(mutated_bytes())
def test_mutated_bytes_give_one_line_or_success(content):
    assert_clean(content, _check)


@pytest.mark.slow
@settings(max_examples=2000, deadline=10000, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(mutated_scene(), mutated_bytes()))
def test_many_mutations_check(content):
    assert_clean(content, _check)


@pytest.mark.slow
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(mutated_scene(), mutated_bytes()))
def test_many_mutations_simulate(content):
    assert_clean(content, _simulate, seconds=120)        # a valid 16-megapixel camera takes a while
