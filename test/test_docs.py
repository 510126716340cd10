"""The documentation: README.md stays short, every relative link in README.md and docs/*.md resolves (files and
#anchors, by GitHub's heading slugs), and no page points outside the repository. Plain text checks: no ROS,
no torch."""
from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_MAX_BYTES = 12_000          # `wc -c README.md`; bytes, so at least as strict as a count of characters
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]

_FENCE = re.compile(r"^\s*(```|~~~)")
_INLINE_CODE = re.compile(r"(`+)(.+?)\1")
_LINK = re.compile(r"!?\[(?P<text>[^\]]*)\]\((?P<target><[^>]*>|[^)\s]*)(?:\s+\"[^\"]*\")?\)")
_REF_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*(?P<target>\S+)", re.M)
_HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(?P<text>.*?)\s*#*\s*$")
_HTML_ANCHOR = re.compile(r"<a\s+(?:name|id)=\"([^\"]+)\"", re.I)
_SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")
_UP_PATH = re.compile(r"(?<![\w./])((?:\.\./)+[\w.\-/]*)")
# An absolute path into a machine's own folders (a workspace, a home): no user has it.
_ABSOLUTE = re.compile(r"(?<![\w.~])/(?:work|home|root)/[\w.\-/]*")
# The design document is docs/design.md, spelt so; the same name in another case is some other file.
_DESIGN_NAME = re.compile(r"\bdesign\.md\b", re.I)


def _prose_lines(text: str) -> list[str]:
    """The lines outside fenced code blocks."""
    out, fenced = [], False
    for line in text.splitlines():
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append(line)
    return out


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: inline markup dropped, lowercase, punctuation other than '-' and '_'
    removed, each space a '-'."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)     # links and images: their text
    text = re.sub(r"<[^>]+>", "", text)                           # inline HTML
    text = text.replace("`", "").replace("*", "").lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every #anchor a page has: its headings' slugs (repeats get -1, -2, … as on GitHub) and HTML anchors."""
    seen: dict[str, int] = {}
    found: set[str] = set()
    for line in _prose_lines(path.read_text(encoding="utf-8")):
        m = _HEADING.match(line)
        if m:
            base = slug(m.group("text"))
            n = seen.get(base, 0)
            seen[base] = n + 1
            found.add(base if n == 0 else f"{base}-{n}")
        found.update(_HTML_ANCHOR.findall(line))
    return found


def links(path: Path) -> list[str]:
    """The targets of the page's markdown links and images (inline and reference-style), code excluded."""
    prose = "\n".join(_prose_lines(path.read_text(encoding="utf-8")))
    prose = _INLINE_CODE.sub(lambda m: "x" * len(m.group(2)), prose)
    targets = [m.group("target").strip("<>") for m in _LINK.finditer(prose)]
    targets += [m.group("target") for m in _REF_DEF.finditer(prose)]
    return targets


def link_problems(path: Path, root: Path = ROOT) -> list[str]:
    """Why each relative link of `path` does not resolve inside `root` (empty: all resolve)."""
    problems = []
    for target in links(path):
        if not target or _SCHEME.match(target):
            continue                                               # http(s), mailto: not checked here
        file_part, _, anchor = target.partition("#")
        dest = path if not file_part else (path.parent / unquote(file_part)).resolve()
        if not dest.is_relative_to(root.resolve()):
            problems.append(f"{target}: leaves the repository")
            continue
        if not dest.exists():
            problems.append(f"{target}: {dest.relative_to(root.resolve())} does not exist")
            continue
        if anchor:
            if dest.is_dir() or dest.suffix.lower() != ".md":
                problems.append(f"{target}: an anchor into a file that is not markdown")
            elif unquote(anchor) not in anchors(dest):
                problems.append(f"{target}: no heading with anchor #{anchor} in {dest.name}")
    return problems


def outside_references(path: Path, root: Path = ROOT) -> list[str]:
    """Text of the page (code blocks included) that points outside the repository."""
    text = path.read_text(encoding="utf-8")
    found = [f"mentions the absolute path {m.group(0)!r}" for m in _ABSOLUTE.finditer(text)]
    found += [f"mentions {m.group(0)!r} (the design document is docs/design.md)"
              for m in _DESIGN_NAME.finditer(text) if m.group(0) != "design.md"]
    for m in _UP_PATH.finditer(text):
        if not (path.parent / m.group(1)).resolve().is_relative_to(root.resolve()):
            found.append(f"{m.group(1)!r} leaves the repository")
    return found


def _name(p: Path) -> str:
    return str(p.relative_to(ROOT))


def test_readme_is_at_most_12000_characters():
    size = len(README.read_bytes())
    assert size <= README_MAX_BYTES, f"README.md is {size} bytes; move reference material into docs/"


def test_the_pages_exist():
    names = {_name(p) for p in PAGES}
    for page in ("README.md", "docs/design.md", "docs/cli.md", "docs/learning.md", "docs/runtime.md",
                 "docs/bags.md", "docs/results.md"):
        assert page in names, f"{page} is missing"


@pytest.mark.parametrize("page", PAGES, ids=_name)
def test_every_relative_link_resolves(page):
    assert link_problems(page) == []


@pytest.mark.parametrize("page", PAGES, ids=_name)
def test_no_page_refers_to_paths_outside_the_repository(page):
    assert outside_references(page) == []


def test_the_readme_keeps_the_two_commands_verbatim():
    text = README.read_text(encoding="utf-8")
    assert "scripts/demo.sh     # 1. creates .venv" in text
    assert "scripts/test.sh     # 2. the whole test suite" in text


def test_the_recorder_has_a_section_with_its_parameters():
    runtime = ROOT / "docs" / "runtime.md"
    assert "recorder" in anchors(runtime)
    section = runtime.read_text(encoding="utf-8").split("### recorder", 1)[1].split("\n### ", 1)[0]
    for parameter in ("`path`", "`topics`", "`flush_s`"):
        assert parameter in section


# The checks themselves: each catches what it is for.

def test_slugs_follow_githubs_rules():
    assert slug("8. Bags") == "8-bags"
    assert slug("15. Experiment E3 — closed-loop windows of the whole family") == \
        "15-experiment-e3--closed-loop-windows-of-the-whole-family"
    assert slug("`ros2 run` via colcon") == "ros2-run-via-colcon"
    assert slug("The real car's drive") == "the-real-cars-drive"
    assert slug("max_speed_change, [the tuner](x.md)") == "max_speed_change-the-tuner"


def test_the_link_check_catches_a_missing_file_a_missing_anchor_and_a_link_out_of_the_repository(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "b.md").write_text("# Title\n\n## A section\n", encoding="utf-8")
    page = tmp_path / "docs" / "a.md"
    page.write_text("# Page\n[ok](b.md#a-section) [self](#page) [web](https://example.org/x)\n"
                    "[gone](c.md) [bad anchor](b.md#nowhere) [out](../../elsewhere.md)\n"
                    "`[code](not-a-link.md)`\n```\n[fenced](not-a-link-either.md)\n```\n", encoding="utf-8")
    problems = link_problems(page, root=tmp_path)
    assert len(problems) == 3, problems
    assert any(p.startswith("c.md:") for p in problems)
    assert any("#nowhere" in p for p in problems)
    assert any("leaves the repository" in p for p in problems)


def test_the_outside_check_catches_paths_out_of_the_repository(tmp_path):
    page = tmp_path / "README.md"
    page.write_text("See ../../elsewhere/Design.md and /home/someone/notes, or Design.MD; docs/design.md is fine.\n",
                    encoding="utf-8")
    found = outside_references(page, root=tmp_path)
    assert len(found) == 4, found          # the absolute path, two other spellings, the ../ path


def test_every_tuner_setting_has_its_row_in_the_tuner_table():
    """The settings table (retuner/settings.py) and runtime.md's tuner parameters list the same names."""
    from yaw_retuner.retuner import SETTINGS_TABLE
    runtime = (ROOT / "docs" / "runtime.md").read_text()
    missing = [name for name in SETTINGS_TABLE if f"| `{name}` |" not in runtime]
    assert missing == []
