"""``flame-tomography design``: the comparison table, design.json, design.png and the volumes
for two small set-ups, and one-line errors."""
from __future__ import annotations

import json

import numpy as np
import pytest
from design_scenes import one_plenoptic, two_cameras

from flame_tomography.backend.cli.main import main
from flame_tomography.backend.scene.scene import Scene


@pytest.fixture(scope="module")
def two_setups(tmp_path_factory):
    root = tmp_path_factory.mktemp("design_cli")
    a, b = root / "stereo.toml", root / "plenoptic.toml"
    Scene.from_dict(two_cameras(shape=(8, 8, 8), voxel=4.0)).save(a)
    Scene.from_dict(one_plenoptic(shape=(8, 8, 8), voxel=4.0)).save(b)
    return root, a, b


def test_design_compares_two_setups(two_setups, capsys):
    root, a, b = two_setups
    out = root / "out"
    assert main(["design", str(a), str(b), "--out", str(out), "--points", "8", "--photons", "3000",
                 "--backend", "csr"]) == 0
    text = capsys.readouterr().out
    header = next(line for line in text.splitlines() if "stereo" in line)
    assert "plenoptic" in header
    rows = {line.split("  ")[0].strip(): line.split()[-2:] for line in text.splitlines() if "  " in line}
    assert rows["cameras"] == ["2", "1"]
    report = json.loads((out / "design.json").read_text())
    assert set(report["setups"]) == {"stereo", "plenoptic"} and report["settings"]["photons"] == 3000.0
    st, pl = report["setups"]["stereo"], report["setups"]["plenoptic"]
    assert len(st["points"]) == 8 and st["summary"]["cameras"] == 2
    for key in ("build_s", "coverage_s", "footprints_s", "responses_s", "noise_s"):
        assert st["summary"]["timings_s"][key] >= 0
    # one plenoptic camera alone resolves depth far worse than across
    assert pl["summary"]["fwhm_depth_median_mm"] > 2 * pl["summary"]["fwhm_x_median_mm"]
    assert (out / "design.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the resolution-noise trade-off: β/10 to 10β at the centre, the default among them
    assert (out / "design_tradeoff.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for setup in (st, pl):
        rows = setup["tradeoff"]["rows"]
        assert [r["factor"] for r in rows] == [0.1, 0.3, 1.0, 3.0, 10.0]
        assert setup["tradeoff"]["points"] == [[4, 4, 4]]
        default = rows[2]
        assert default["beta_absolute"] == pytest.approx(setup["summary"]["beta_absolute"])
        noise = [r["noise_relative"] for r in rows]
        assert all(a > b for a, b in zip(noise, noise[1:]))          # more β, less noise
        assert rows[0]["fwhm_x_mm"] <= rows[-1]["fwhm_x_mm"]          # ... and a wider response
    assert st["summary"]["timings_s"]["tradeoff_s"] > 0
    vols = np.load(out / "design_stereo.npz")
    assert set(vols.files) == {"coverage", "max_angle", "fwhm_x", "fwhm_y", "fwhm_z", "fwhm_depth", "noise"}
    assert vols["coverage"].shape == (8, 8, 8) and vols["coverage"].max() == 2
    # the explicit sub-command is the same command; --no-tradeoff leaves the trade-off out, and a
    # run into the same folder removes the older set's design_tradeoff.png
    assert main(["design", "compare", str(a), "--out", str(out), "--points", "1", "--no-tradeoff",
                 "--backend", "csr"]) == 0
    report = json.loads((out / "design.json").read_text())
    assert "tradeoff" not in report["setups"]["stereo"] and report["settings"]["tradeoff_factors"] is None
    assert not (out / "design_tradeoff.png").exists()


@pytest.mark.parametrize("args, message", [
    (["missing.toml"], "does not exist"),
    (["--points", "10"], "cube number"),
])
def test_design_errors_are_one_line(two_setups, capsys, args, message):
    root, a, _ = two_setups
    argv = ["design", *args] if args[0].endswith(".toml") else ["design", str(a), *args]
    with pytest.raises(SystemExit) if args[0].startswith("--") else _no_raise():
        assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_an_empty_scene_is_one_line(tmp_path, capsys):
    empty = tmp_path / "empty.toml"
    empty.write_text("[volume]\nshape = [4, 4, 4]\nvoxel_size = [1.0, 1.0, 1.0]\n")
    assert main(["design", str(empty), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "camera" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()
    no_volume = tmp_path / "no_volume.toml"
    no_volume.write_text(_toml_without(two_cameras(), "volume"))
    assert main(["design", str(no_volume), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "volume" in err and "missing" in err and len(err.splitlines()) == 1


def _toml_without(d: dict, key: str) -> str:
    from flame_tomography.backend.scene.scene import dumps_toml
    return dumps_toml({k: v for k, v in d.items() if k != key})


class _no_raise:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
