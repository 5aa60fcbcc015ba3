"""``benchmarks/readme_setup_time.py`` reads the README's set-up command as the README has it."""

from pathlib import Path

import pytest
from benchmark_scripts import load_benchmark

README = (Path(__file__).resolve().parent.parent / "README.md").read_text()


def test_the_setup_command_splits_into_the_install_and_the_training_run():
    bench = load_benchmark("readme_setup_time")
    install, train = bench.split_command(bench.setup_command(README))
    assert install.startswith("python3 -m venv .venv") and "pip install" in install
    assert train.startswith("causaldyna-train --algo causaldyna") and "--progress" in train


def test_a_readme_without_the_section_or_the_pair_is_refused():
    bench = load_benchmark("readme_setup_time")
    with pytest.raises(ValueError, match="no bash block"):
        bench.setup_command("# x\n## Set-up\nno block\n## Next\n")
    with pytest.raises(ValueError, match="expected 'install && train'"):
        bench.split_command("pip install .")
