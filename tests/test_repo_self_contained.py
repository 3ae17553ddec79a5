"""The README stands alone (every link resolves inside the repository) and no code or
docstring names a path of the machine it was built on (shared data: benchmarks.shared_data)."""

import re
import subprocess

from conftest import REPO


def _tracked(*patterns: str) -> list[str]:
    r = subprocess.run(["git", "ls-files", *patterns], cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:  # not a git checkout (an sdist): walk the tree instead
        return [str(p.relative_to(REPO)) for pat in patterns for p in REPO.rglob(pat)
                if ".venv" not in p.parts]
    return r.stdout.split()


def test_readme_links_stay_inside_the_repository():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    assert "../" not in text, "README points outside the repository"
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        assert not re.match(r"[a-z]+:", target), target  # no external URL either
        path = target.split("#", 1)[0]
        if path:
            assert (REPO / path).resolve().is_relative_to(REPO), target
            assert (REPO / path).exists(), target


MACHINE_PATHS = tuple("/" + d + "/" for d in ("work", "home"))  # (not spelled out: this file is scanned too)


def test_no_absolute_build_machine_path_in_python():
    bad = []
    for rel in _tracked("*.py"):
        text = (REPO / rel).read_text(encoding="utf-8", errors="replace")
        for n, line in enumerate(text.splitlines(), 1):
            if any(m in line for m in MACHINE_PATHS):
                bad.append(f"{rel}:{n}: {line.strip()}")
    assert not bad, "\n".join(bad)
