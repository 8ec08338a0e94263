"""The design prediction's validation (``study design --quick``): the widths of the response to a small blob
on a background flame, measured from two reconstructions of Monte Carlo tracer images (with
and without the blob, shot and read noise) by ``reconstruct`` with its defaults, within 25 % of
the predicted ones on every axis; and the one plenoptic camera's predicted depth width several
times its transaxial one."""
from __future__ import annotations

import dataclasses

import pytest

from flame_tomography.backend.scene.scene import ReconstructionSettings
from flame_tomography.experiments.design_study import DESIGN_TOLERANCE, design_study


@pytest.mark.slow
def test_predicted_resolution_matches_reconstructions_of_a_blob(tmp_path):
    report = design_study(tmp_path / "study", quick=True, cache_dir=tmp_path / "cache")
    # reconstruct's defaults (the schema's), only the iterations set
    defaults = dataclasses.asdict(ReconstructionSettings(iterations=report["iterations"]))
    assert report["settings"] == defaults
    # the prediction's problem is the reconstruction's: the same absolute β (β / level²) and support
    assert report["beta_absolute_prediction"] == pytest.approx(report["beta_absolute_reconstruction"], rel=0.02)
    assert report["level_prediction"] == pytest.approx(report["level_reconstruction"], rel=0.02)
    assert report["support_prediction"] == pytest.approx(report["support_reconstruction"], abs=0.02)
    for row in report["positions"]:
        assert row["peak_offset_voxels"] == [0, 0, 0] or max(abs(v) for v in row["peak_offset_voxels"]) <= 1
        for axis, ratio in zip("xyz", row["ratio_measured_over_predicted"]):
            assert abs(ratio - 1) <= DESIGN_TOLERANCE, (row["voxel"], axis, ratio, report["table"])
    assert report["plenoptic_alone"]["depth_over_transaxial"] > 3.0
