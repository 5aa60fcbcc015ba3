"""The save format (sb3_causaldyna.mbpo.saved_files): the version every file holds, the one migration of the
files of older formats (the fixtures under tests/fixtures are such files), the refusal of a newer format, and the
world model's own member of format 2, which lets SB3's SAC.load read a package file."""

from __future__ import annotations

import copy
import io
import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pinned_behaviour as pinned
import pytest
import torch as th
from conftest import MODEL_BASED, learned, tiny
from stable_baselines3 import SAC

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.common.non_finite import NonFiniteError
from sb3_causaldyna.mbpo.rollout_schedule import RolloutLengthSchedule
from sb3_causaldyna.mbpo.saved_files import (
    FORMAT_VERSION_KEY,
    SAVE_FORMAT_VERSION,
    WORLD_MODEL_MEMBER,
    migrate_saved_attributes,
)

#: A CausalDyna checkpoint written by the runner of commit 6ca8905 (format 0, before current_rollout_length,
#: observation_maps, clocks and the first-fit settings existed).
OLD_CHECKPOINT = (
    Path(__file__).parent / "fixtures/old_runner_experiment/experiment/causaldyna/seed_0/checkpoint/step_200/model.zip"
)


def saved_data(path: Path) -> dict:
    """The ``data`` part of a saved file (JSON)."""
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


def rewritten(source: Path, target: Path, edit: Callable[[dict[str, bytes]], Any]) -> Path:
    """A copy of a saved file whose parts (name -> content) ``edit`` changes in place (valid CRCs)."""
    with zipfile.ZipFile(source) as archive:
        parts = {name: archive.read(name) for name in archive.namelist()}
    edit(parts)
    with zipfile.ZipFile(target, "w") as archive:
        for name, content in parts.items():
            archive.writestr(name, content)
    return target


def with_data(source: Path, target: Path, **changes) -> Path:
    """A copy of a saved file with entries of its ``data`` changed (``None``: removed)."""

    def edit(parts: dict[str, bytes]) -> None:
        data = json.loads(parts["data"])
        for key, value in changes.items():
            if value is None:
                data.pop(key, None)
            else:
                data[key] = value
        parts["data"] = json.dumps(data).encode()

    return rewritten(source, target, edit)


def tensor_file(obj: Any) -> bytes:
    """What ``torch.save(obj)`` writes."""
    buffer = io.BytesIO()
    th.save(obj, buffer)
    return buffer.getvalue()


def with_member(source: Path, target: Path, content: bytes) -> Path:
    """A copy of a saved file with ``world_model.pt`` replaced by ``content``."""
    return rewritten(source, target, lambda parts: parts.update({WORLD_MODEL_MEMBER: content}))


def in_format(source: Path, target: Path, version: int) -> Path:
    """A copy of a file saved in the current format, in the layout of format ``version`` (0 or 1), as their
    ``save()`` wrote it: the world model in SB3's ``.pth`` parts ``dynamics_model.pth`` and ``model_optimizer.pth``
    (not in ``world_model.pt``), and ``save_format_version`` in the data for 1 only."""
    assert version in (0, 1)

    def to_pth_parts(parts: dict[str, bytes]) -> None:
        world_model = th.load(io.BytesIO(parts.pop(WORLD_MODEL_MEMBER)), weights_only=True)
        parts.update({f"{name}.pth": tensor_file(state) for name, state in world_model.items()})

    rewritten(source, target, to_pth_parts)
    return with_data(target, target, **{FORMAT_VERSION_KEY: version or None})


@pytest.mark.parametrize("cls", MODEL_BASED)
def test_every_save_writes_the_format_version(cls, tmp_path):
    model = learned(tiny(cls, seed=0), 320)
    assert model.save_format_version == SAVE_FORMAT_VERSION == 2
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
    old = in_format(tmp_path / "cd.zip", tmp_path / "old.zip", 0)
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


# ------------------------------------------------------------ format 2: the world model in its own member (issue 37)
def probe() -> np.ndarray:
    """Fixed PuckMass-v0 observations."""
    return np.random.default_rng(7).uniform(-1.0, 1.0, size=(16, 8)).astype(np.float32)


def assert_same_state(a: dict, b: dict) -> None:
    """Two state dicts (of a module or an optimiser) are equal bit for bit, nested entries included."""
    assert type(a) is type(b)
    if isinstance(a, dict):
        assert list(a) == list(b)
        for key in a:
            assert_same_state(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same_state(x, y)
    elif isinstance(a, th.Tensor):
        assert a.dtype == b.dtype and th.equal(a, b)
    else:
        assert a == b


def assert_same_world_model(loaded, model) -> None:
    """``loaded`` has ``model``'s world model: ensemble, normalisers, elites and optimiser state, and its predictions."""
    assert_same_state(loaded.dynamics_model.state_dict(), model.dynamics_model.state_dict())
    assert_same_state(loaded.model_optimizer.state_dict(), model.model_optimizer.state_dict())
    assert model.model_optimizer.state_dict()["state"], "precondition: the optimiser has a state (the model was fit)"
    obs, actions = th.as_tensor(probe()), th.full((16, 2), 0.3)
    assert th.equal(loaded.dynamics_model.elite_means(obs, actions), model.dynamics_model.elite_means(obs, actions))


def parts(path: Path) -> list[str]:
    with zipfile.ZipFile(path) as archive:
        return archive.namelist()


@pytest.fixture(scope="module", params=MODEL_BASED, ids=lambda cls: cls.__name__)
def saved(request, tmp_path_factory):
    """A fitted model of each class and the file it saved."""
    model = learned(tiny(request.param, seed=0), 320)
    assert model.n_model_fits >= 1, "precondition: the world model was fit"
    path = tmp_path_factory.mktemp("saved") / "model.zip"
    model.save(path)
    return model, path


def test_a_file_holds_the_world_model_in_one_member_that_sb3_does_not_read(saved):
    model, path = saved
    names = parts(path)
    assert WORLD_MODEL_MEMBER in names and not WORLD_MODEL_MEMBER.endswith(".pth")
    assert "dynamics_model.pth" not in names and "model_optimizer.pth" not in names
    assert {"policy.pth", "actor.optimizer.pth", "critic.optimizer.pth", "ent_coef_optimizer.pth"} <= set(names)
    with zipfile.ZipFile(path) as archive:
        member = th.load(io.BytesIO(archive.read(WORLD_MODEL_MEMBER)), weights_only=True)
    assert list(member) == ["dynamics_model", "model_optimizer"]
    assert_same_state(member["dynamics_model"], model.dynamics_model.state_dict())
    # get_parameters() still holds the world model's parts (a save does not change that), and set_parameters takes them
    params = model.get_parameters()
    assert {"dynamics_model", "model_optimizer"} <= set(params)
    model.set_parameters(params)


def test_sb3s_sac_load_reads_a_package_file_and_learns_on(saved):
    model, path = saved
    sac = SAC.load(path, env=gym.make("PuckMass-v0"))
    assert type(sac) is SAC and not hasattr(sac, "dynamics_model")
    assert np.array_equal(sac.predict(probe(), deterministic=True)[0], model.predict(probe(), deterministic=True)[0])
    assert_same_state(sac.policy.state_dict(), model.policy.state_dict())
    assert_same_state(sac.actor.optimizer.state_dict(), model.actor.optimizer.state_dict())
    assert_same_state(sac.critic.optimizer.state_dict(), model.critic.optimizer.state_dict())
    assert th.equal(sac.log_ent_coef, model.log_ent_coef)
    before = copy.deepcopy(sac.policy.state_dict())
    learned(sac, 20, reset=False)
    assert sac.num_timesteps == model.num_timesteps + 20
    assert any(not th.equal(before[k], v) for k, v in sac.policy.state_dict().items()), "SAC's updates ran"


def test_load_restores_the_world_model_bit_for_bit(saved, tmp_path):
    model, path = saved
    loaded = type(model).load(path)
    assert_same_world_model(loaded, model)
    assert np.array_equal(loaded.predict(probe(), deterministic=True)[0], model.predict(probe(), deterministic=True)[0])
    with open(path, "rb") as file:  # a file object too
        assert_same_world_model(type(model).load(file), model)
    # saved into a write-only file object, the file is the same
    with open(tmp_path / "by_file.zip", "wb") as file:
        model.save(file)
    assert parts(tmp_path / "by_file.zip") == parts(path)
    assert_same_world_model(type(model).load(tmp_path / "by_file.zip"), model)


@pytest.mark.parametrize("version", [0, 1])
def test_a_file_of_an_older_format_loads_with_its_world_model_and_is_saved_in_format_2(saved, tmp_path, version):
    model, path = saved
    old = in_format(path, tmp_path / "old.zip", version)
    assert "dynamics_model.pth" in parts(old) and WORLD_MODEL_MEMBER not in parts(old)
    loaded = type(model).load(old)
    assert loaded.save_format_version == SAVE_FORMAT_VERSION
    assert_same_world_model(loaded, model)
    loaded.save(tmp_path / "again.zip")
    assert saved_data(tmp_path / "again.zip")[FORMAT_VERSION_KEY] == 2
    assert WORLD_MODEL_MEMBER in parts(tmp_path / "again.zip") and "dynamics_model.pth" not in parts(tmp_path / "again.zip")


@pytest.mark.parametrize("version", [1, 2])
def test_set_parameters_of_a_file_restores_the_world_model(saved, tmp_path, version):
    model, path = saved
    source = path if version == 2 else in_format(path, tmp_path / "old.zip", version)
    other = learned(tiny(type(model), seed=1), 320)
    assert not th.equal(other.dynamics_model.ensemble.hidden[0].weight, model.dynamics_model.ensemble.hidden[0].weight)
    other.set_parameters(source)
    assert_same_world_model(other, model)
    assert_same_state(other.policy.state_dict(), model.policy.state_dict())
    with open(source, "rb") as file:
        learned(other, 320, reset=False)
        other.set_parameters(file)
    assert_same_world_model(other, model)


def test_a_file_without_the_world_model_of_its_format_is_refused_naming_the_part(saved, tmp_path):
    model, path = saved
    rewritten(path, tmp_path / "cut.zip", lambda parts: parts.pop(WORLD_MODEL_MEMBER))
    with pytest.raises(ValueError, match=r"cut\.zip: this file has no world_model\.pt \(the world model's ensemble"):
        type(model).load(tmp_path / "cut.zip")
    # format 1 needs its .pth parts: a world_model.pt is not read there
    with pytest.raises(ValueError, match=r"this file has no dynamics_model\.pth and no model_optimizer\.pth"):
        type(model).load(with_data(path, tmp_path / "v1.zip", **{FORMAT_VERSION_KEY: 1}))


def test_a_damaged_world_model_member_is_named(saved, tmp_path):
    model, path = saved
    cls = type(model)
    garbage = with_member(path, tmp_path / "garbage.zip", b"garbage" * 10)
    message = r"garbage\.zip'?>?: its part 'world_model\.pt' is not a tensor file saved by save\(\)"
    with pytest.raises(ValueError, match=message) as info:
        cls.load(garbage)
    assert "will likely succeed" not in str(info.value)  # torch's hint to load it unsafely
    with open(garbage, "rb") as file, pytest.raises(ValueError, match=message):
        cls.load(file)
    with pytest.raises(ValueError, match=message):
        model.set_parameters(garbage)
    # a byte flipped inside the member: its checksum
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        info_ = archive.getinfo(WORLD_MODEL_MEMBER)
    raw[info_.header_offset + 200] ^= 0xFF  # inside the member's data (past its local header)
    (tmp_path / "flipped.zip").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"flipped\.zip: damaged: its part 'world_model\.pt' does not match its checksum"):
        cls.load(tmp_path / "flipped.zip")
    # a tensor file that is not the world model's two parts
    state = {"dynamics_model": model.dynamics_model.state_dict()}
    partial = with_member(path, tmp_path / "partial.zip", tensor_file(state))
    with pytest.raises(ValueError, match=r"its part 'world_model\.pt' holds \['dynamics_model'\], not the world model's"):
        cls.load(partial)


def test_a_world_model_member_that_does_not_fit_is_refused_by_set_parameters_checks(saved, tmp_path):
    """Its parts go through set_parameters' checks, all or nothing: its error, not SB3's KeyError('policy.optimizer')."""
    model, path = saved
    cls = type(model)
    small = tiny(cls, seed=0, model_kwargs=dict(net_arch=(8,)))
    state = {"dynamics_model": model.dynamics_model.state_dict(), "model_optimizer": small.model_optimizer.state_dict()}
    misfit = with_member(path, tmp_path / "misfit.zip", tensor_file(state))
    with pytest.raises(ValueError, match=r"'model_optimizer' does not fit the model, nothing was changed"):
        cls.load(misfit)
    nan = copy.deepcopy(model.dynamics_model.state_dict())
    name = next(k for k, v in nan.items() if v.is_floating_point() and v.dim() >= 2)
    nan[name].view(-1)[0] = float("nan")
    state = {"dynamics_model": nan, "model_optimizer": model.model_optimizer.state_dict()}
    with pytest.raises(NonFiniteError, match=rf"hold non-finite values \(.*dynamics_model\.{name}"):
        cls.load(with_member(path, tmp_path / "nan.zip", tensor_file(state)))
