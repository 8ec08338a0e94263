"""``study quality``'s variants (experiments/quality_study.py): the words a variant is made of
and the settings they give; the study itself runs from the command line (minutes at 40³)."""
import numpy as np
import pytest

from flame_tomography.backend.scene.scene import ReconstructionSettings, SceneError
from flame_tomography.experiments.quality_study import VARIANTS, parse_variant, quality_study, variant_settings


def test_variants_change_the_defaults_as_named():
    base = ReconstructionSettings()
    s = variant_settings(base, parse_variant("potential=huber beta=×10 delta=0.03 iterations=300")[0])
    assert (s.potential, s.beta, s.delta, s.iterations) == ("huber", pytest.approx(10 * base.beta), 0.03, 300)
    assert s.support == base.support and s.subsets == base.subsets
    assert variant_settings(base, parse_variant("beta=0.5")[0]).beta == 0.5          # absolute
    assert variant_settings(base, parse_variant("beta×0.3")[0]).beta == pytest.approx(0.3 * base.beta)
    assert parse_variant("known gains") == ({}, {"gains": "true"})
    assert parse_variant("weights=unit images=model40")[1] == {"noise_weights": False, "images": "model40"}
    assert parse_variant("images=model40 cameras=6")[1] == {"images": "model40", "cameras": 6}
    assert parse_variant("exact=left,right read=0.001 photons=inf oversample=4")[1] == \
        {"exact": ("left", "right"), "read": 0.001, "photons": float("inf"), "oversample": 4}
    for name in VARIANTS:                  # every named variant gives valid settings
        variant_settings(base, parse_variant(name)[0])


def test_beta_is_a_factor_on_the_default_or_a_value():
    """``beta=×k``: k times the default relative β; ``beta=VALUE``: that relative β; a word
    before the ``×`` (``beta=grid×2``) is refused."""
    base = ReconstructionSettings()
    assert parse_variant("beta=×3")[0] == {"beta": 3}
    assert variant_settings(base, parse_variant("beta=×3")[0]).beta == pytest.approx(3 * base.beta)
    assert parse_variant("beta=0.002")[0] == {"beta": ("absolute", 0.002)}
    assert variant_settings(base, parse_variant("beta=0.002")[0]).beta == 0.002
    assert variant_settings(base, parse_variant("beta=×0")[0]).beta == 0
    for word in ("beta=grid×2", "beta=snr×0.5"):
        with pytest.raises(SceneError, match=r"expected beta=×K \(K a number >= 0\) or beta=VALUE"):
            parse_variant(word)


@pytest.mark.parametrize("bad", ["beta*3", "potential", "colour=red", "iterations=many", "images=cycles",
                                 "cameras=6", "beta=size×2", "beta=grid×many", "read=-0.01", "photons=0",
                                 "photons=nan", "exact=", "oversample=0"])
def test_a_bad_variant_is_named(bad):
    with pytest.raises(SceneError, match="quality study"):
        parse_variant(bad)


@pytest.mark.parametrize("photons", [float("inf"), 400.0])
def test_rerecord_draws_the_noise_asked_for(photons):
    """``read=`` / ``photons=``: the clean images recorded afresh, with the gain, read noise of
    that fraction of the maximum and (finite ``photons``) shot noise of variance signal/ppu."""
    from flame_tomography.experiments.recorded import Recording, rerecord
    clean = np.tile(np.linspace(0.0, 10.0, 200), (200, 1))
    rec = Recording("test", {"camera": [{"name": "a"}]}, None, None, None, {"a": clean}, {}, {"a": clean},
                    {"a": 2.0}, {}, {})
    out = rerecord(rec, 0.01, photons, seed=3)
    signal = 2.0 * clean
    r = out.images["a"] - signal
    read = 0.01 * signal.max()
    assert out.read_noise["a"] == pytest.approx(read)
    shot = signal / out.photons_per_unit["a"]          # 0 without shot noise
    assert abs(r.mean()) < 0.01 * read + 5 * np.sqrt((read ** 2 + shot.mean()) / r.size)
    assert np.var(r) == pytest.approx(read ** 2 + shot.mean(), rel=0.05)
    dark, bright = r[:, :20], r[:, -20:]                  # shot noise grows with the signal
    assert (np.var(bright) > 2 * np.var(dark)) == np.isfinite(photons)
    assert (out.images["a"] < 0).any()                   # read noise: negative pixels


def test_a_bad_value_fails_before_tracing(tmp_path):
    with pytest.raises(SceneError, match="potential"):
        quality_study(tmp_path / "out", variants=["potential=cubic"], cache_dir=tmp_path / "cache")
    assert not (tmp_path / "cache").exists()
    with pytest.raises(SceneError, match="image source"):
        quality_study(tmp_path / "out", sources=["camera"], cache_dir=tmp_path / "cache")
    with pytest.raises(SceneError, match="tracer source only"):
        quality_study(tmp_path / "out", variants=["images=model40"], sources=["tracer", "cycles"],
                      cache_dir=tmp_path / "cache")
    with pytest.raises(SceneError, match="tracer source only"):
        quality_study(tmp_path / "out", variants=["exact=left"], sources=["cycles"], cache_dir=tmp_path / "cache")
    with pytest.raises(SceneError, match="exact=middle: no such camera; the set-up has plenoptic, left, right"):
        quality_study(tmp_path / "out", variants=["exact=left,middle"], cache_dir=tmp_path / "cache")
    assert not (tmp_path / "cache").exists()


def test_study_quality_through_the_cli(render_cache, tmp_path, capsys):
    """``study quality`` on the suite's 24³ tracer data (the session's cached images): the row
    of the defaults, the iterate's shape measures every 50 iterations (scale-free, so the last
    equals the result's), the χ² of the truth against the tracer's images (model mismatch: > 1)."""
    import json

    import recon_data as rd

    from flame_tomography.backend.cli.main import main
    ok, why = rd.opencl_available()
    if not ok:
        pytest.skip(why)
    out = tmp_path / "study"
    assert main(["study", "quality", "--setup", "small", "--phantoms", "torch", "--variants", "defaults",
                 "--cache", str(render_cache), "--out", str(out)]) == 0
    assert "| torch | defaults |" in capsys.readouterr().out
    report = json.loads((out / "quality_study.json").read_text())
    (row,) = report["rows"]
    assert [t["iteration"] for t in row["trace"]] == [50, 100]
    assert row["trace"][-1]["correlation"] == pytest.approx(row["correlation"], abs=1e-6)
    assert row["trace"][-1]["dice_40"] == pytest.approx(row["dice_40"], abs=1e-6)
    errors = {n: row["gains"][n] / rd.GAINS[n] - 1 for n in ("left", "right")}
    assert not rd.shortfalls({**row, "gain_errors": errors})          # the suite's floor
    assert all(v > 1.0 for v in report["truth_chi2_per_pixel"]["torch"].values())
