"""docs/results.md and the README's headline table are generated (experiments/results_doc.py) and current:
the paper's and the arms' sections equal figures/summary.md and figures/robots/summary.md, every section names
a commit and a command, a section writer replaces only its own section, and the README is a front door."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _results_doc():
    spec = importlib.util.spec_from_file_location("results_doc", ROOT / "experiments" / "results_doc.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["results_doc"] = module
    spec.loader.exec_module(module)
    return module


rd = _results_doc()
DOC = (ROOT / "docs" / "results.md").read_text()
SECTIONS = rd.read_sections(DOC)


@pytest.mark.parametrize(
    ("name", "summary"), [("paper", "figures/summary.md"), ("robots", "figures/robots/summary.md")]
)
def test_figure_sections_are_current_against_the_summaries(name, summary):
    body = rd.file_body(ROOT / summary)
    assert name in SECTIONS, f"docs/results.md has no {name!r} section: run make reproduce-figures"
    assert SECTIONS[name].endswith("\n" + body), (
        f"docs/results.md's {name!r} section differs from {summary}: "
        f"python experiments/results_doc.py --section {name} --file {summary}"
    )


def test_every_registered_section_is_there_once_and_names_a_commit_and_a_command():
    assert list(SECTIONS) == [s.name for s in rd.SECTIONS]  # each once, in the registry's order
    for name, text in SECTIONS.items():
        assert re.search(r"commit `[0-9a-f]{7,}(\+uncommitted)?`|commit `none`", text), name
        assert re.search(r"(by|command) `[^`]+`", text), name
    generated = [n for n, t in SECTIONS.items() if "commit `none`" not in t]
    assert {"paper", "robots"} <= set(generated)


def test_nothing_outside_the_sections_but_the_header():
    outside = re.sub(r"<!-- results:(\w+) begin -->.*?<!-- results:\1 end -->", "", DOC, flags=re.S).strip()
    assert outside == rd._HEADER.format(archive=rd.ARCHIVE).strip()


def test_a_section_writer_replaces_only_its_own_section(tmp_path):
    doc = tmp_path / "results.md"
    rd.init_sections(doc)
    before = rd.read_sections(doc.read_text())
    rd.write_section("faults", "| a | b |\n|---|---|\n| 1 | 2 |", "abc1234", "python x.py", doc)
    after = rd.read_sections(doc.read_text())
    assert after.keys() == before.keys()
    assert [n for n in after if after[n] != before[n]] == ["faults"]
    assert "Generated at commit `abc1234` by `python x.py`" in after["faults"] and after["faults"].endswith("| 1 | 2 |")
    rd.write_section("faults", "new body", "def5678", "python y.py", doc)  # rewriting is idempotent in shape
    again = rd.read_sections(doc.read_text())
    assert again["faults"].endswith("new body") and "| 1 | 2 |" not in again["faults"]
    assert {n: t for n, t in again.items() if n != "faults"} == {n: t for n, t in before.items() if n != "faults"}


def test_unknown_section_and_missing_file_are_named_errors(tmp_path, capsys):
    with pytest.raises(rd.SectionError, match="unknown section 'nope'"):
        rd.write_section("nope", "x", "abc1234", "cmd", tmp_path / "r.md")
    assert rd.main(["--section", "paper", "--file", str(tmp_path / "missing.md"), "--doc", str(tmp_path / "r.md")]) == 2
    assert "--file" in capsys.readouterr().err and not (tmp_path / "r.md").exists()


def test_broken_markers_are_refused(tmp_path):
    doc = tmp_path / "r.md"
    doc.write_text(rd.begin_marker("faults") + "\nhalf a section\n")
    with pytest.raises(rd.SectionError, match="broken markers"):
        rd.write_section("faults", "x", "abc1234", "cmd", doc)


def test_readme_headline_table_is_generated_from_the_summary_and_current():
    readme = (ROOT / "README.md").read_text()
    i = readme.index(rd.HEADLINE_BEGIN) + len(rd.HEADLINE_BEGIN)
    block = readme[i : readme.index(rd.HEADLINE_END)].strip("\n")
    summary = json.loads((ROOT / "figures" / "summary.json").read_text())
    expected = rd.headline_table(summary, "COMMIT")
    assert re.sub(r"commit `[^`]+`", "commit `COMMIT`", block) == expected, (
        "README.md's headline table is stale: python experiments/results_doc.py --headline"
    )
    assert all(f"`{name}`" in block for _, names in rd.CLAIMS for name in names)


def test_readme_is_a_front_door():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    assert "make reproduce-figures" in readme and "make test" in readme
    for page in ("docs/results.md", "docs/DESIGN.md", "docs/config.md", "CHANGELOG.md", "docs/tutorial.md"):
        assert f"]({page})" in readme, page
        assert (ROOT / page).exists(), page
    # Every number outside the generated block, the code and the citation is no measurement: none has a unit
    # of a measured quantity (px, mm, deg, s, trials/s, us, ms).
    prose = re.sub(re.escape(rd.HEADLINE_BEGIN) + ".*?" + re.escape(rd.HEADLINE_END), "", readme, flags=re.S)
    prose = re.sub(r"```.*?```", "", prose, flags=re.S)
    measured = re.findall(r"\b\d+(?:\.\d+)?\s?(?:px|mm|deg|ms|us|s|%|trials/s)\b", prose)
    assert measured == [], measured


def test_source_commit_marks_uncommitted_code_but_not_generated_outputs(tmp_path, monkeypatch):
    import subprocess

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "summary.md").write_text("# t\nold\n")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "c")
    monkeypatch.setattr(rd, "ROOT", tmp_path)
    head = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=tmp_path, capture_output=True, text=True
    ).stdout.strip()
    assert rd.source_commit() == head and rd.source_commit(tmp_path / "figures" / "summary.md") == head
    (tmp_path / "figures" / "summary.md").write_text("# t\nnew\n")  # a regenerated output: still HEAD's code
    assert rd.source_commit() == head and rd.source_commit(tmp_path / "figures" / "summary.md") == head
    (tmp_path / "code.py").write_text("x = 2\n")  # the code changed: the numbers are not HEAD's
    assert rd.source_commit() == f"{head}+uncommitted"


def test_a_files_headings_go_under_the_section(tmp_path):
    f = tmp_path / "summary.md"
    f.write_text("# Title\n\nintro\n\n## Part\n\ntext #not a heading\n\n### Sub\n")
    assert rd.file_body(f) == "intro\n\n### Part\n\ntext #not a heading\n\n#### Sub"


def test_images_of_a_generated_file_are_relinked_or_left_out(tmp_path):
    body = "a\n\n![tracked](fig5_known_target.png)\n\n![untracked](nowhere.png)\n\nb"
    out = rd.rebase_images(body, ROOT / "figures" / "summary.md")
    assert out == "a\n\n![tracked](../figures/fig5_known_target.png)\n\nb"
    assert rd.rebase_images(body, tmp_path / "summary.md") == "a\n\nb"  # outside the tree: no image survives
