"""The save format (sb3_causaldyna.mbpo.saved_files): the version every file holds, the one migration of the
files of older formats (the fixtures under tests/fixtures are such files), and the refusal of a newer format."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pinned_behaviour as pinned
import pytest
import torch as th
from conftest import MODEL_BASED, learned, tiny

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.mbpo.rollout_schedule import RolloutLengthSchedule
from sb3_causaldyna.mbpo.saved_files import FORMAT_VERSION_KEY, SAVE_FORMAT_VERSION, migrate_saved_attributes

#: A CausalDyna checkpoint written by the runner of commit 6ca8905 (format 0, before current_rollout_length,
#: observation_maps, clocks and the first-fit settings existed).
OLD_CHECKPOINT = (
    Path(__file__).parent / "fixtures/old_runner_experiment/experiment/causaldyna/seed_0/checkpoint/step_200/model.zip"
)


def saved_data(path: Path) -> dict:
    """The ``data`` part of a saved file (JSON)."""
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


def with_data(source: Path, target: Path, **changes) -> Path:
    """A copy of a saved file with entries of its ``data`` changed (``None``: removed)."""
    with zipfile.ZipFile(source) as archive:
        parts = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(parts["data"])
    for key, value in changes.items():
        if value is None:
            data.pop(key, None)
        else:
            data[key] = value
    parts["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(target, "w") as archive:
        for name, content in parts.items():
            archive.writestr(name, content)
    return target


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_every_save_writes_the_format_version(cls, tmp_path):
    model = learned(tiny(cls, seed=0), 320)
    assert model.save_format_version == SAVE_FORMAT_VERSION == 1
    model.save(tmp_path / "m.zip")
    assert saved_data(tmp_path / "m.zip")[FORMAT_VERSION_KEY] == SAVE_FORMAT_VERSION
    loaded = cls.load(tmp_path / "m.zip")
    assert loaded.save_format_version == SAVE_FORMAT_VERSION
    loaded.save(tmp_path / "again.zip")
    assert saved_data(tmp_path / "again.zip")[FORMAT_VERSION_KEY] == SAVE_FORMAT_VERSION


def test_a_file_of_format_0_is_migrated_and_saved_in_the_current_format(tmp_path):
    data = saved_data(OLD_CHECKPOINT)
    assert FORMAT_VERSION_KEY not in data and "current_rollout_length" not in data, "precondition: a format-0 file"
    assert data["rollout_length"] == 2
    with pytest.warns(UserWarning, match="keeps its constant entries"):  # (its ensemble predates PuckMass' clock)
        model = CausalDyna.load(OLD_CHECKPOINT, env=gym.make("PuckMass-v0"))
    assert model.save_format_version == SAVE_FORMAT_VERSION
    # K of the saved schedule, not the constructor's default rollout_length=10 that SB3's load starts from
    assert model.current_rollout_length == 2 and model.rollout_schedule == RolloutLengthSchedule.from_value(2)
    assert model.model_buffer.buffer_size == model.n_rollouts * 2
    # its M was pickled before CounterfactualSpace had observation_maps: the mass is observed in kg
    assert model.counterfactual_space.observation_maps == {}
    drawn = model.counterfactual_space.intervene(th.zeros(64, 8), np.random.default_rng(0))[:, 7]
    assert bool(((drawn >= 1.5) & (drawn <= 4.0)).all()), "draws of M = U[1.5, 4] kg, written as they are"
    model.save(tmp_path / "migrated.zip")
    resaved = saved_data(tmp_path / "migrated.zip")
    assert resaved[FORMAT_VERSION_KEY] == SAVE_FORMAT_VERSION and resaved["current_rollout_length"] == 2
    again = CausalDyna.load(tmp_path / "migrated.zip")
    probe = np.zeros((3, 8), dtype=np.float32)
    assert np.array_equal(again.predict(probe, deterministic=True)[0], model.predict(probe, deterministic=True)[0])


def test_an_mbpo_file_of_version_0_1_drops_its_counterfactual_settings(tmp_path):
    assert "counterfactual_ratio" in saved_data(pinned.SAVED_MODELS["mbpo"]), "precondition: MBPO was CausalDyna in 0.1"
    model = MBPO.load(pinned.SAVED_MODELS["mbpo"])
    assert not hasattr(model, "counterfactual_ratio") and not hasattr(model, "counterfactual_space")
    # the schedule [0, 1, 2, 3] comes back from JSON as a list: the attribute is the constructor's form again
    assert model.rollout_length == (0, 1, 2, 3) and model.current_rollout_length == 2
    model.save(tmp_path / "mbpo.zip")
    data = saved_data(tmp_path / "mbpo.zip")
    assert data[FORMAT_VERSION_KEY] == SAVE_FORMAT_VERSION and "counterfactual_ratio" not in data
    assert data["rollout_length"] == [0, 1, 2, 3]


def test_the_version_0_1_rule_is_for_files_of_format_0_only(tmp_path):
    """A CausalDyna file with counterfactual_ratio=0 and no M is what 0.1's MBPO saved: MBPO loads it when it has no
    format version (it is then such a file), and refuses it in the current format (it is a CausalDyna file)."""
    learned(tiny(CausalDyna, counterfactual_ratio=0.0, counterfactual_space=None, seed=0), 320).save(tmp_path / "cd.zip")
    with pytest.raises(ValueError, match=r"holds a CausalDyna model \(counterfactual_ratio=0.0, counterfactual_space=None"):
        MBPO.load(tmp_path / "cd.zip")
    old = with_data(tmp_path / "cd.zip", tmp_path / "old.zip", **{FORMAT_VERSION_KEY: None})
    model = MBPO.load(old)
    assert type(model) is MBPO and not hasattr(model, "counterfactual_ratio")
    assert model.save_format_version == SAVE_FORMAT_VERSION


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_a_newer_format_is_refused_naming_both_versions(cls, tmp_path):
    tiny(cls, seed=0).save(tmp_path / "m.zip")
    newer = with_data(tmp_path / "m.zip", tmp_path / "newer.zip", **{FORMAT_VERSION_KEY: SAVE_FORMAT_VERSION + 1})
    message = rf"newer.zip'?>?: saved in format version {SAVE_FORMAT_VERSION + 1}, newer than .* reads: versions up to {SAVE_FORMAT_VERSION}"
    with pytest.raises(ValueError, match=message):
        cls.load(newer)
    with open(newer, "rb") as file, pytest.raises(ValueError, match=message):
        cls.load(file)
    for bad in ("1", 0, 1.5):
        damaged = with_data(tmp_path / "m.zip", tmp_path / "bad.zip", **{FORMAT_VERSION_KEY: bad})
        with pytest.raises(ValueError, match=rf"its save_format_version={bad!r} is not a format version"):
            cls.load(damaged)


def test_the_migration_leaves_a_current_model_as_it_is_and_refuses_a_newer_one():
    model = tiny(MBPO, seed=0, rollout_length=[0, 2, 1, 3])
    before = dict(vars(model))
    migrate_saved_attributes(model)
    assert vars(model).keys() == before.keys() and all(vars(model)[k] is v for k, v in before.items())
    model.save_format_version = SAVE_FORMAT_VERSION + 1
    with pytest.raises(ValueError, match=f"save_format_version={SAVE_FORMAT_VERSION + 1} is newer than this code's"):
        migrate_saved_attributes(model)
