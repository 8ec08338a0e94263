"""The docs site's generated references and its links: the scene-file reference names every
key of the schema table, the command-line reference every verb, sub-command and flag of the
parser, and every internal link of README.md and docs/ reaches a file (no mkdocs needed)."""
import argparse
import importlib.util
import re
from pathlib import Path

import pytest

from flame_tomography.backend.cli.main import build_parser
from flame_tomography.backend.scene import schema

REPO = Path(__file__).resolve().parents[2]
DOCS = REPO / "docs"


def _generator():
    spec = importlib.util.spec_from_file_location("gen_reference", REPO / "tools" / "gen_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    paths = _generator().write_reference(out)
    return {p.name: p.read_text(encoding="utf-8") for p in paths}


def _sections(text: str) -> dict[str, str]:
    """Each '## heading' of a page and the text under it."""
    parts = re.split(r"^(#{2,4} .*)$", text, flags=re.M)
    return {parts[i].lstrip("#").strip(): parts[i + 1] for i in range(1, len(parts) - 1, 2)}


def test_scene_reference_has_every_key_of_the_schema(reference):
    sections = _sections(reference["scene.md"])
    for f in schema.FIELDS:
        table = next(t for t in schema.TABLES if (t.section, t.key) == (f.section, f.table))
        name = f.section if f.table is None else f"{f.section}.{f.table}"
        heading = f"`[[{name}]]`" if table.array else f"`[{name}]`"
        assert heading in sections, f"no section {heading} for {f.path}"
        row = re.search(rf"^\| `{re.escape(f.key)}` \|.*$", sections[heading], flags=re.M)
        assert row, f"{f.path} missing from the scene reference"
        assert f.help.split(" (")[0] in row.group(0).replace("\\|", "|"), f"{f.path}: help text missing"
        assert f.type in row.group(0), f"{f.path}: type missing"
        if f.unit:
            assert f"| {f.unit} |" in row.group(0), f"{f.path}: unit missing"
        if f.required:
            assert "| required |" in row.group(0)


def _commands(parser, words=()):
    yield words, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, words + (name,))


def test_cli_reference_has_every_command_and_flag(reference):
    sections = _sections(reference["cli.md"])
    commands = list(_commands(build_parser()))
    assert len(commands) > 10
    for words, parser in commands:
        if not words:
            continue
        heading = f"`flame-tomography {' '.join(words)}`"
        assert heading in sections, f"command {' '.join(words)} missing from the CLI reference"
        text = sections[heading]
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            if isinstance(action, argparse._SubParsersAction):
                for name in action.choices:
                    assert f"`{name}`" in text, f"sub-command {name} of {heading} not listed"
                continue
            if action.option_strings:
                for option in action.option_strings:
                    assert re.search(rf"`{re.escape(option)}[ `]", text), f"{heading}: {option} missing"
            else:
                assert f"`{action.metavar or action.dest}`" in text, f"{heading}: {action.dest} missing"
            if action.help and action.help != argparse.SUPPRESS:
                first_words = action.help.replace("%%", "%").split(";")[0][:40]
                assert first_words in text.replace("\\|", "|"), f"{heading}: help of {action.dest} missing"


_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _pages():
    yield REPO / "README.md"
    yield from sorted(DOCS.rglob("*.md"))


@pytest.mark.parametrize("page", list(_pages()), ids=lambda p: str(p.relative_to(REPO)))
def test_internal_links_reach_files(page):
    generated = {DOCS / "reference" / name for name in _generator().PAGES}
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)   # code blocks hold no links
    for target in _LINK.findall(text):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue                                                       # a web address or an anchor
        path = (page.parent / target.split("#")[0]).resolve()
        assert path.exists() or path in generated, f"{page.relative_to(REPO)}: link to {target} reaches nothing"


def test_the_site_navigation_names_existing_pages():
    nav = re.findall(r":\s*([\w./-]+\.md)\s*$", (REPO / "mkdocs.yml").read_text(encoding="utf-8"), flags=re.M)
    assert nav
    generated = {f"reference/{name}" for name in _generator().PAGES}
    for page in nav:
        assert (DOCS / page).exists() or page in generated, f"mkdocs.yml names {page}, which does not exist"


def test_the_build_regenerates_the_references(tmp_path):
    """mkdocs.yml runs the generator as a hook, and the hook writes both pages into the docs folder."""
    config = (REPO / "mkdocs.yml").read_text(encoding="utf-8")
    assert re.search(r"^hooks:\s*\n\s*-\s*tools/gen_reference\.py\s*$", config, flags=re.M)
    generator = _generator()
    generator.on_pre_build({"docs_dir": str(tmp_path)})
    for name in generator.PAGES:
        assert (tmp_path / "reference" / name).read_text(encoding="utf-8").startswith("# ")


def test_the_readme_test_command_is_the_one_ci_runs():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert re.search(r"^\s+make test\s+#", readme, flags=re.M), "README: the test command is `make test`"
    assert re.search(r"^make test \|\|", (REPO / ".ci" / "run").read_text(encoding="utf-8"), flags=re.M)
    assert re.search(r"^make docs \|\|", (REPO / ".ci" / "run").read_text(encoding="utf-8"), flags=re.M)
