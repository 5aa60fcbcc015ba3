"""``benchmarks/reset_carryover.py`` reproduces the old reset's carried-over contacts, and the current reset has none."""

import json

from benchmark_scripts import load_benchmark


def test_the_old_reset_is_reproduced_and_only_it_depends_on_the_episode_before(tmp_path):
    bench = load_benchmark("reset_carryover")
    assert bench.main(["--hold", "--episodes", "1", "--out", str(tmp_path / "rc")]) == 0
    (row,) = json.loads((tmp_path / "rc.json").read_text())["policies"]
    # A constant action never touches the block: with the contacts carried over, every episode after the first
    # starts warm and differs; the first (a fresh env either way) does not.
    assert row["episodes"] == 3 and row["episodes_differing"] == 2 and row["first_differing_episodes"] == [1, 2]
    assert 0 < row["max_abs_return_difference"] < 0.05
    # the first episode runs in a fresh env in both modes (tests/test_trifinger_envs.py checks that the current
    # reset makes every later one a fresh env's too)
    assert row["rows"]["fresh"][0]["return"] == row["rows"]["carried_over"][0]["return"]
    assert "constant action 0" in (tmp_path / "rc.md").read_text()
