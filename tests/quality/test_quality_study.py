"""``study quality``'s variants (experiments/quality_study.py): the words a variant is made of
and the settings they give; the study itself runs from the command line (minutes at 40³)."""
import pytest

from flame_tomography.backend.scene import ReconstructionSettings, SceneError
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
    for name in VARIANTS:                  # every named variant gives valid settings
        variant_settings(base, parse_variant(name)[0])


@pytest.mark.parametrize("bad", ["beta*3", "potential", "colour=red", "iterations=many", "images=cycles",
                                 "cameras=6"])
def test_a_bad_variant_is_named(bad):
    with pytest.raises(SceneError, match="quality study"):
        parse_variant(bad)


def test_a_bad_value_fails_before_tracing(tmp_path):
    with pytest.raises(SceneError, match="potential"):
        quality_study(tmp_path / "out", variants=["potential=cubic"], cache_dir=tmp_path / "cache")
    assert not (tmp_path / "cache").exists()
