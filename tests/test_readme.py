"""The README and the docs/ pages: their Python examples run as written, their relative links
point at files that exist, and the README stays a short front door."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
# interfaces.md lists signatures with placeholder arguments (params, times, N, ...): a reference
# card, not a program, so its blocks are not run.
SIGNATURE_PAGES = {ROOT / "docs" / "interfaces.md"}
RUN_PAGES = [p for p in PAGES if p not in SIGNATURE_PAGES]
QUICK_START = (
    "bash scripts/install.sh && python3 -m erl.train",
    "bash scripts/install.sh && python3 -m pytest -q",
)
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _anchors(page: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)  # a '# comment' in code is no heading
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
            for h in re.findall(r"^#+ (.+)$", text, re.M)}


def _blocks(page: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", page.read_text(), re.S)


@pytest.mark.parametrize("page", RUN_PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_python_blocks_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # whatever an example writes lands here, not in the checkout
    for block in _blocks(page):
        exec(compile(block, str(page), "exec"), {})


def test_every_package_has_a_readme_example():
    code = "\n".join(_blocks(README))
    for package in ("mp", "tasks", "erl"):
        assert re.search(rf"^from {package}[. ]", code, re.M), f"README has no Python example that imports {package}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    missing = []
    for target in _LINK.findall(page.read_text()):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):
            continue  # a URL
        path, _, anchor = target.partition("#")
        linked = (page.parent / path) if path else page
        if not linked.exists() or (anchor and linked.suffix == ".md" and anchor not in _anchors(linked)):
            missing.append(target)
    assert not missing, f"{page.relative_to(ROOT)} links to files or headings that do not exist: {missing}"


def test_readme_is_a_front_door():
    lines = README.read_text().splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines; move detail into docs/ (at most 250)"
    text = "\n".join(lines)
    for command in QUICK_START:
        assert command in text, f"README.md lost the quick-start command {command!r}"
    ci = (ROOT / ".ci" / "run").read_text()
    assert QUICK_START[1] in ci, ".ci/run no longer runs the README's test command"
