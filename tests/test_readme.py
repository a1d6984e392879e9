"""README.md's internal links: every ``](#anchor)`` names a heading (GitHub's slug), and the contents list every section."""

import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def github_slug(heading):
    """GitHub's anchor for a heading: lower case, punctuation dropped (letters, digits, ``_``, ``-`` kept), spaces to ``-``."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _headings(text):
    """(level, title) of every Markdown heading outside fenced code blocks."""
    found, fence = [], False
    for line in text.split("\n"):
        if line.startswith("```"):
            fence = not fence
            continue
        match = re.match(r"(#{1,6}) (.+)", line)
        if match and not fence:
            found.append((len(match.group(1)), match.group(2)))
    return found


def _anchors(headings):
    """The anchors GitHub gives the headings (a repeated slug gets ``-1``, ``-2``, ...)."""
    seen, anchors = {}, set()
    for _, title in headings:
        slug = github_slug(title)
        anchors.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
        seen[slug] = seen.get(slug, 0) + 1
    return anchors


def test_github_slug_examples():
    # written out by hand from GitHub's rendering rules
    assert github_slug("A worked example: a UR5 and a laser tracker") == "a-worked-example-a-ur5-and-a-laser-tracker"
    assert github_slug("Which design? (criteria × problems)") == "which-design-criteria--problems"
    assert github_slug("C code generation") == "c-code-generation"
    assert _anchors([(2, "Notes"), (3, "Notes")]) == {"notes", "notes-1"}


def test_every_internal_link_names_a_heading():
    text = README.read_text(encoding="utf-8")
    anchors = _anchors(_headings(text))
    links = re.findall(r"\]\(#([^)\s]+)\)", text)
    assert links, "README.md has no internal links (the contents are missing)"
    broken = sorted(set(link for link in links if link not in anchors))
    assert not broken, f"README.md links to missing headings: {broken}"


def test_contents_list_every_section():
    text = README.read_text(encoding="utf-8")
    contents = text.split("## Contents", 1)[1].split("\n## ", 1)[0]
    listed = set(re.findall(r"\]\(#([^)\s]+)\)", contents))
    sections = [title for level, title in _headings(text) if level == 2 and title != "Contents"]
    missing = [title for title in sections if github_slug(title) not in listed]
    assert not missing, f"sections missing from README.md's contents: {missing}"


def test_first_lines_are_the_two_commands():
    lines = README.read_text(encoding="utf-8").split("\n")
    assert lines[:6] == ["# optcal", "", "```bash", "pip install -e . && optcal design paper_4dof",
                         'pip install -e ".[test]" && python -m pytest -q', "```"]


def test_ci_runs_the_readme_test_command():
    command = README.read_text(encoding="utf-8").split("\n")[4]
    ci = (README.parent / ".ci" / "run").read_text(encoding="utf-8").strip().split("\n")
    assert ci[-1] == command
