"""``study quality --variants``: every variant and key=value word its help lists is
accepted with a valid value, and a bad value is named with what is wrong with it."""
import re

import pytest

from flame_tomography.backend.cli import main as cli
from flame_tomography.backend.scene.scene import ReconstructionSettings, SceneError
from flame_tomography.backend.scene.schema import fields
from flame_tomography.experiments.quality_study import VARIANTS, parse_variant, variant_settings

#: a valid value of each key=value word besides the [reconstruction] keys (a word the help
#: lists without an entry here fails the test: give it one)
VALID = {"beta": ["×3", "×0", "0.002"], "gains": ["true"], "weights": ["unit"],
         "images": ["model40", "model80"], "cameras": ["6"], "exact": ["left", "left,right"],
         "oversample": ["1", "4"], "read": ["0", "0.01"], "photons": ["400", "inf"]}
#: ... and of each [reconstruction] key ("any [reconstruction] key")
SETTINGS = {"iterations": "300", "beta": "0.5", "l1": "0", "potential": "huber", "delta": "0.03",
            "subsets": "4", "estimate_gains": "false", "reference_camera": "left", "support": "none"}


def variants_help() -> str:
    parser = cli.build_parser()
    study = next(a for a in parser._actions if a.dest == "command").choices["study"]
    quality = next(a for a in study._actions if a.dest == "study").choices["quality"]
    return " ".join(next(a for a in quality._actions if a.dest == "variants").help.split())


def test_every_word_the_help_lists_parses():
    text = variants_help()
    named, words = text.split("; or key=value words", 1)
    listed = [n.strip(" '") for n in named.split("VARIANTS:", 1)[1].split(",")]
    assert listed and set(listed) == set(VARIANTS), (listed, list(VARIANTS))
    keys = set(re.findall(r"\b([a-z_]+)=", words))
    assert {"oversample", "read", "photons", "exact", "images", "cameras"} <= keys       # the parse is right
    assert keys <= set(VALID), f"listed in --help without a valid value here: {keys - set(VALID)}"
    base = ReconstructionSettings()
    for name in listed:
        variant_settings(base, parse_variant(name)[0])
    for key in keys:
        for value in VALID[key]:
            word = f"{key}={value}" + (" images=model40" if key == "cameras" else "")
            changes, _ = parse_variant(word)
            variant_settings(base, changes)
    assert "[reconstruction] key" in words
    assert set(SETTINGS) == {f.key for f in fields("reconstruction")}
    for key, value in SETTINGS.items():
        s = variant_settings(base, parse_variant(f"{key}={value}")[0])
        assert str(getattr(s, key)).lower() == value or key == "beta"


@pytest.mark.parametrize("word,expected", [
    ("iterations=-5", "iterations=-5: expected a positive integer"),
    ("iterations=2.5", "iterations=2.5: expected a positive integer"),
    ("subsets=0", "subsets=0: expected a positive integer"),
    ("oversample=0", "oversample=0: expected a positive integer"),
    ("oversample=-3", "oversample=-3: expected a positive integer"),
    ("cameras=0 images=model40", "cameras=0: expected a positive integer"),
    ("beta=-1", "beta=-1: expected a number >= 0"),
    ("beta=×-2", "beta=×-2: expected a number >= 0"),
    ("beta=inf", "beta=inf: expected a number >= 0"),
    ("beta=grid×2", "beta=grid×2: expected beta=×K (K a number >= 0) or beta=VALUE"),
    ("beta=snr×0.5", "beta=snr×0.5: expected beta=×K (K a number >= 0) or beta=VALUE"),
    ("beta=×many", "beta=×many: expected a number >= 0 (beta=×K or beta=VALUE)"),
    ("delta=0", "delta=0: expected a number > 0"),
    ("l1=-0.1", "l1=-0.1: expected a number >= 0"),
    ("potential=cubic", "potential=cubic: expected one of quadratic, huber, fair"),
    ("estimate_gains=yes", "estimate_gains=yes: expected true or false"),
    ("support=mask.txt", "support=mask.txt: expected one of 'auto', 'none' or a volume file"),
    ("photons=0", "photons=0: expected a number > 0 or inf"),
    ("read=-0.01", "read=-0.01: expected a number >= 0"),
    ("colour=red", "colour=red: unknown key 'colour'"),
])
def test_a_bad_value_says_what_is_wrong(word, expected):
    with pytest.raises(SceneError) as e:
        parse_variant(word)
    assert expected in str(e.value)
    assert "unknown variant" not in str(e.value)
