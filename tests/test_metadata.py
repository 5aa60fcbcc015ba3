"""One version source, typed packages, and citation / changelog metadata that agree with it."""

from __future__ import annotations

import importlib.metadata
import re
import sys
from pathlib import Path

import pytest
import yaml

import sb3_causaldyna
import sb3_causaldyna_envs

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
VERSION_FILE = Path(sb3_causaldyna.__file__).parent / "version.txt"


def pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_version_has_one_source() -> None:
    version = VERSION_FILE.read_text().strip()
    assert re.fullmatch(r"\d+\.\d+\.\d+([.-]?(a|b|rc|dev|post)\d*)?", version), version
    assert sb3_causaldyna.__version__ == version
    project = pyproject()
    # pyproject.toml states no version of its own: setuptools reads the same file
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"file": "sb3_causaldyna/version.txt"}
    installed = importlib.metadata.version("sb3-causaldyna")
    assert installed == version, f"installed metadata says {installed}, version.txt {version}: reinstall (pip install -e .)"


@pytest.mark.parametrize("package", [sb3_causaldyna, sb3_causaldyna_envs])
def test_packages_are_marked_typed_and_ship_the_marker(package) -> None:
    assert (Path(package.__file__).parent / "py.typed").is_file()
    assert "py.typed" in pyproject()["tool"]["setuptools"]["package-data"][package.__name__]


def test_citation_and_changelog_name_the_current_version() -> None:
    citation = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert str(citation["version"]) == sb3_causaldyna.__version__
    assert citation["preferred-citation"]["title"].startswith("CausalDyna: Improving Generalization")
    assert "uy602F8cTrh" in citation["preferred-citation"]["url"]
    changelog = (ROOT / "CHANGELOG.md").read_text()
    assert "## [Unreleased]" in changelog
    assert re.search(rf"^## \[{re.escape(sb3_causaldyna.__version__)}\] - \d{{4}}-\d{{2}}-\d{{2}}$", changelog, re.M)


# ------------------------------------------------------------------------------------ docs that follow the code (issue 36, item 7)
def test_installation_guide_names_what_the_test_extra_installs() -> None:
    """installation.md said "pytest, ruff and the docs extra" of an extra that also brings postgresql, ray and mujoco."""
    guide = (ROOT / "docs" / "guide" / "installation.md").read_text()
    section = guide[guide.index('pip install -e ".[test]"') :]
    for requirement in pyproject()["project"]["optional-dependencies"]["test"]:
        nested = re.fullmatch(r"sb3-causaldyna\[(.*)\]", requirement)
        if nested:  # the package's own extras, each named as `extra`
            assert all(f"`{extra}`" in section for extra in nested[1].split(",")), (requirement, section[:400])
        else:
            assert re.search(rf"\b{re.split(r'[<>=[]', requirement)[0]}\b", section), (requirement, section[:400])
    assert "initdb" in section and ".ci/run" in section  # the server binaries the extra cannot install


def test_readme_test_command_is_the_one_ci_runs_and_says_what_ci_adds() -> None:
    readme = (ROOT / "README.md").read_text()
    intro, block = readme.split("Run the tests", 1)[1].split("```bash\n", 1)
    command = block.split("\n```", 1)[0].strip()
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()
    assert ci[-1] == command
    assert "PostgreSQL" in intro and "postgresql" in (ROOT / ".ci" / "run").read_text()


def test_docs_give_the_default_optuna_journal_path() -> None:
    from sb3_causaldyna.zoo.exp_manager import default_storage
    from sb3_causaldyna.zoo.tuning import default_study_name

    assert "<algo>_<env>_<n_timesteps>-steps_<digest" in default_study_name.__doc__
    path = default_storage("logs", "<algo>", "<algo>_<env>_<n_timesteps>-steps_<digest>")
    for doc in (ROOT / "README.md", ROOT / "docs" / "guide" / "zoo.md"):
        text = " ".join(doc.read_text().split())
        assert f"`{path}`" in text and "optuna/<algo>_<env>.log" not in text, doc


# ------------------------------------------------------------------------------------ one source of prose (issues 35.6, 36.4)
#: ``[text](target)`` and ``![alt](target)`` outside code blocks.
MARKDOWN_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _heading_anchors(path: Path) -> set[str]:
    """The anchors MyST (``myst_heading_anchors``) and GitHub give the headings of a Markdown file."""
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.M | re.S)
    headings = re.findall(r"^#{1,6} (.+)$", text, flags=re.M)
    return {re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-") for heading in headings}


def _relative_links(path: Path) -> list[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.M | re.S)
    return [target for target in MARKDOWN_LINK.findall(text) if not re.match(r"[a-z]+:", target)]


def test_readme_is_a_short_user_page_whose_links_and_figure_resolve() -> None:
    """The README is the user's first page (at most ~300 lines, issue 35.6); its details live in docs/."""
    readme = ROOT / "README.md"
    assert len(readme.read_text().splitlines()) <= 300
    links = _relative_links(readme)
    images = [target for target in MARKDOWN_LINK.findall(readme.read_text()) if target.endswith(".png")]
    assert images and all((ROOT / image).is_file() for image in images), images
    for page in ("installation", "quickstart", "tasks", "algorithms", "evaluation", "zoo", "performance", "examples"):
        assert f"docs/guide/{page}.md" in links, page
    assert "docs/development.md" in links


@pytest.mark.parametrize(
    "doc", ["README.md", "CHANGELOG.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").rglob("*.md"))]
)
def test_relative_links_resolve(doc: str) -> None:
    """Every relative link names a file that exists and, with ``#anchor``, a heading of it; links in docs/ stay
    inside docs/, where the Sphinx build can follow them."""
    path = ROOT / doc
    broken = []
    for target in _relative_links(path):
        file, _, anchor = target.partition("#")
        dest = (path.parent / file).resolve() if file else path
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _heading_anchors(dest):
            broken.append(f"{target}: no heading with that anchor")
        elif doc.startswith("docs/") and (ROOT / "docs") not in dest.parents:
            broken.append(f"{target}: outside docs/")
    assert not broken, broken
