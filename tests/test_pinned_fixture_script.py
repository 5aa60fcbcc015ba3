"""The fixture scripts: ``tests/make_pinned_fixture.py --add-platform`` never overwrites a fixture (not this
platform's, and not another platform's whose file name is the same: the name holds only part of the platform key);
``tests/compare_pinned_code.py`` refuses a folder that holds no package."""

from __future__ import annotations

import json

import compare_pinned_code
import make_pinned_fixture
import pinned_behaviour as pinned
import pytest


@pytest.fixture
def fixture_dir(tmp_path, monkeypatch):
    reference = {"pinned_on_commit": "abc", "platform": {"torch": "t", "numpy": "1", "cpu_capability": "c"}}
    (tmp_path / "behaviour.json").write_text(json.dumps(reference))
    monkeypatch.setattr(pinned, "FIXTURE_DIR", tmp_path)
    monkeypatch.setattr(pinned, "FIXTURE", tmp_path / "behaviour.json")

    def must_not_run(name):
        raise AssertionError("refused only after running the pinned runs")

    monkeypatch.setattr(pinned, "run", must_not_run)
    return tmp_path


def platform(numpy: str) -> dict[str, str]:
    return {"torch": "2.0", "numpy": numpy, "cpu_capability": "AVX2", "machine": "x86_64", "cpu_model": "Some CPU"}


def test_add_platform_refuses_a_platform_pinned_already(fixture_dir, monkeypatch):
    here = platform("2.0")
    path = pinned.platform_fixture_path(here)
    path.write_text(json.dumps({"platform": here}))
    monkeypatch.setattr(pinned, "platform_key", lambda: here)
    with pytest.raises(SystemExit, match="pinned already"):
        make_pinned_fixture.main(["--add-platform"])


def test_add_platform_refuses_to_overwrite_another_platforms_file_of_the_same_name(fixture_dir, monkeypatch):
    other, here = platform("1.26"), platform("2.0")
    path = pinned.platform_fixture_path(here)
    assert path == pinned.platform_fixture_path(other)  # the name leaves out numpy's version
    path.write_text(json.dumps({"platform": other}))
    monkeypatch.setattr(pinned, "platform_key", lambda: here)
    with pytest.raises(SystemExit, match="another platform's values"):
        make_pinned_fixture.main(["--add-platform"])
    assert json.loads(path.read_text()) == {"platform": other}


def test_compare_pinned_code_refuses_a_folder_without_the_package(tmp_path, capsys):
    with pytest.raises(SystemExit):
        compare_pinned_code.main([str(tmp_path)])
    assert f"checkout='{tmp_path}' holds no sb3_causaldyna package" in capsys.readouterr().err
