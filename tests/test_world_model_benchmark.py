"""``benchmarks/world_model.py`` end to end on a small puck budget: the models it fits actually fit, and its
report holds every section."""

import json

from benchmark_scripts import load_benchmark


def test_world_model_benchmark_fits_scores_and_reports(tmp_path):
    world_model = load_benchmark("world_model")
    out = tmp_path / "wm"
    world_model.main(
        ["--envs", "puck", "--options", "today", "fixed_200_linear", "--train-steps", "1500", "--refit-sizes", "--out", str(out)]
    )
    result = json.loads((tmp_path / "wm_puck.json").read_text())
    options = result["tasks"]["puck"]["options"]
    assert set(options) == {"today", "fixed_200_linear"}
    for name, r in options.items():
        assert r["fits"]["refits"] == 3 and r["fits"]["curve"][0]["first"]
        # fitted models: far below the variance of the true change (1.0), on fresh test data
        assert r["one_step"]["puck_position"] < 0.2 and r["one_step"]["puck_velocity"] < 0.5, (name, r["one_step"])
        # the reward on the mean prediction errs less than on a Gaussian draw around it
        assert (
            r["reward_terms"]["goal_approach/mean"]["mean_abs_error"]
            < r["reward_terms"]["goal_approach/sample"]["mean_abs_error"]
        )
        probe = r["out_of_range"]["m=1"]
        assert abs(probe["pred_mean"] - probe["truth"]) < 0.3 * probe["truth"], probe
    assert options["fixed_200_linear"]["fits"]["warm_refit_updates_mean"] == 200
    report = (tmp_path / "wm_puck.md").read_text()
    for heading in ("One-step error", "open-loop error", "Reward terms", "Out of the training range"):
        assert heading in report
