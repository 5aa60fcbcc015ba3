"""The documentation builds without a warning, and its API reference follows the code.

``sphinx-build -W`` turns every warning (a broken docstring, a missing page, a bad cross-reference
target in a toctree) into a failure, so the docs cannot rot unnoticed. The build runs on a copy of
``docs/`` (and of what it includes) in a temporary folder: autosummary writes its generated pages into
the source tree, and a stale page from an earlier local build must neither leak into the repository
nor hide a module that moved.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import sb3_causaldyna
import sb3_causaldyna_envs

ROOT = Path(__file__).resolve().parents[1]
#: What the docs include from outside docs/ (literalinclude of the examples, the changelog).
INCLUDED = ("examples", "CHANGELOG.md")
#: Names of the packages' ``__all__`` that are not objects with a documentation entry of their own.
NOT_DOCUMENTED = {"__version__", "ENV_IDS"}


@pytest.fixture(scope="module")
def built_docs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess]:
    tmp = tmp_path_factory.mktemp("docs")
    shutil.copytree(ROOT / "docs", tmp / "docs", ignore=shutil.ignore_patterns("_build", "_generated", "__pycache__"))
    for name in INCLUDED:
        source = ROOT / name
        if source.is_dir():
            shutil.copytree(source, tmp / name, ignore=shutil.ignore_patterns("__pycache__", "logs"))
        else:
            shutil.copy2(source, tmp / name)
    out = tmp / "html"
    command = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", "-j", "1", "-q"]
    command += ["-d", str(tmp / "doctrees"), str(tmp / "docs"), str(out)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, env={**os.environ, "MPLBACKEND": "Agg"})
    return out, result


def test_docs_build_without_warnings(built_docs: tuple[Path, subprocess.CompletedProcess]) -> None:
    out, result = built_docs
    assert result.returncode == 0, f"sphinx-build -W failed:\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}"
    warnings = [line for line in result.stderr.splitlines() if "WARNING" in line or "ERROR" in line]
    assert not warnings, "\n".join(warnings)
    for page in ("index", "guide/installation", "guide/performance", "guide/examples", "api", "changelog"):
        assert (out / f"{page}.html").is_file(), page


def test_api_reference_documents_every_exported_name_where_it_is_defined(
    built_docs: tuple[Path, subprocess.CompletedProcess],
) -> None:
    """Every class and function the packages export has an entry under its defining module's name,
    whatever module that is: the reference is generated, not listed by hand."""
    out, result = built_docs
    assert result.returncode == 0, result.stderr[-4000:]
    anchors = set()
    for page in (out / "_generated").glob("*.html"):
        anchors.update(re.findall(r'id="([A-Za-z0-9_.]+)"', page.read_text(encoding="utf-8")))
    missing = []
    for package in (sb3_causaldyna, sb3_causaldyna_envs):
        for name in package.__all__:
            if name in NOT_DOCUMENTED:
                continue
            obj = getattr(package, name)
            target = f"{obj.__module__}.{obj.__qualname__}"
            if target not in anchors:
                missing.append(f"{package.__name__}.{name} ({target})")
    assert not missing, f"not in the API reference: {missing}"
    # the class page carries the constructor's documented parameters
    page = next((out / "_generated").glob(f"{sb3_causaldyna.CausalDyna.__module__}.html"))
    assert "counterfactual_ratio" in page.read_text(encoding="utf-8")


def test_guide_links_into_the_api_reference(built_docs: tuple[Path, subprocess.CompletedProcess]) -> None:
    """The user guide's cross-references (``{py:class}`~.CausalDyna```) resolve to the generated pages."""
    out, _ = built_docs
    html = (out / "guide" / "algorithms.html").read_text(encoding="utf-8")
    assert f"#{sb3_causaldyna.CausalDyna.__module__}.CausalDyna" in html
