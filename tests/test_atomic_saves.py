"""Saves that cannot destroy the last good file (issue 37.2).

Every save the package makes writes a temporary file beside its target and renames it onto the target
once complete: an interrupt (Ctrl-C) or a full disk mid-write leaves the previous file byte for byte,
loadable, and no temporary file behind. The failures are simulated inside SB3's zip writer, after part
of the file is written.
"""

from __future__ import annotations

import contextlib
import errno
import json
from pathlib import Path
from types import SimpleNamespace

import pandas as pd
import pytest
import torch as th
from conftest import MODEL_BASED, tiny
from stable_baselines3 import SAC

from sb3_causaldyna import MBPO
from sb3_causaldyna.common.atomic import save_atomically
from sb3_causaldyna.experiments.cell import CheckpointStore
from sb3_causaldyna.experiments.records import write_json
from sb3_causaldyna.zoo.exp_manager import CausalDynaExperimentManager

FAILURES = {
    "ctrl-c": KeyboardInterrupt,
    "disk full": lambda: OSError(errno.ENOSPC, "No space left on device"),
}


@pytest.fixture(params=sorted(FAILURES))
def fail_mid_write(request, monkeypatch):
    """``with fail_mid_write():`` every ``torch.save`` writes a few bytes of its part, then raises (Ctrl-C or ENOSPC)."""

    def failing(obj, f, *args, **kwargs):
        f.write(b"partial")
        raise FAILURES[request.param]()

    @contextlib.contextmanager
    def failing_saves():
        with monkeypatch.context() as patch, pytest.raises((KeyboardInterrupt, OSError)):
            patch.setattr(th, "save", failing)
            yield

    return failing_saves


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name)


@pytest.mark.parametrize("cls", MODEL_BASED)
@pytest.mark.parametrize("suffix", ["", ".zip"])
def test_an_interrupted_save_keeps_the_previous_file(cls, suffix, tmp_path, fail_mid_write):
    model = tiny(cls)
    model.save(tmp_path / f"model{suffix}")  # SB3 appends .zip to a path without a suffix
    target = tmp_path / "model.zip"
    before = target.read_bytes()
    with fail_mid_write():
        model.save(tmp_path / f"model{suffix}")
    assert target.read_bytes() == before
    assert _leftovers(tmp_path) == []
    assert cls.load(target).num_timesteps == model.num_timesteps


def test_a_save_replaces_the_file_and_writes_into_a_new_folder(tmp_path):
    model = tiny(MBPO)
    target = tmp_path / "new" / "folder" / "model.zip"
    model.save(target)
    model.num_timesteps = 7
    model.save(target)
    assert MBPO.load(target).num_timesteps == 7
    assert _leftovers(target.parent) == []


def test_zoo_saves_of_any_algorithm_keep_the_previous_files(tmp_path, fail_mid_write):
    """The zoo's best model (``save_atomically``) and final model and replay buffer (``save_trained_model``)."""
    model = tiny(SAC)
    save_atomically(model, tmp_path / "best_model")
    best = (tmp_path / "best_model.zip").read_bytes()
    manager = SimpleNamespace(
        save_path=str(tmp_path), env_name="PuckMass-v0", save_replay_buffer=True, normalize=False, final_eval_episodes=0
    )
    CausalDynaExperimentManager.save_trained_model(manager, model)
    final, buffer = (tmp_path / "PuckMass-v0.zip").read_bytes(), (tmp_path / "replay_buffer.pkl").read_bytes()

    with fail_mid_write():
        save_atomically(model, tmp_path / "best_model")
    with fail_mid_write():
        CausalDynaExperimentManager.save_trained_model(manager, model)
    assert (tmp_path / "best_model.zip").read_bytes() == best
    assert (tmp_path / "PuckMass-v0.zip").read_bytes() == final
    assert (tmp_path / "replay_buffer.pkl").read_bytes() == buffer
    assert _leftovers(tmp_path) == []


def test_zoo_replay_buffer_save_interrupted_keeps_the_previous_one(tmp_path, monkeypatch):
    model = tiny(SAC)
    manager = SimpleNamespace(
        save_path=str(tmp_path), env_name="PuckMass-v0", save_replay_buffer=True, normalize=False, final_eval_episodes=0
    )
    CausalDynaExperimentManager.save_trained_model(manager, model)
    buffer = (tmp_path / "replay_buffer.pkl").read_bytes()

    def failing(obj, file, *args, **kwargs):
        file.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr("pickle.dump", failing)
    with pytest.raises(KeyboardInterrupt):
        CausalDynaExperimentManager.save_trained_model(manager, model)
    assert (tmp_path / "replay_buffer.pkl").read_bytes() == buffer
    assert _leftovers(tmp_path) == []


def test_runner_records_and_checkpoints_survive_a_failed_write(tmp_path, fail_mid_write, monkeypatch):
    """``result.json`` and the other records (``write_json``), and a checkpoint of the cell store."""
    write_json(tmp_path / "result.json", {"status": "done"})

    def disk_full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr(json, "dump", lambda data, f, **kwargs: (f.write('{"stat'), disk_full()))
        with pytest.raises(OSError):
            write_json(tmp_path / "result.json", {"status": "running"})
    assert json.loads((tmp_path / "result.json").read_text()) == {"status": "done"}
    assert _leftovers(tmp_path) == []

    model = tiny(MODEL_BASED[0])
    store = CheckpointStore(tmp_path / "checkpoint")
    first = store.save(model, pd.DataFrame({"timesteps": [0]}), 1.0, None)
    with fail_mid_write():
        store.save(model, pd.DataFrame({"timesteps": [0]}), 2.0, first)
    # the partial checkpoint folder is removed; state.json still names the first one
    assert sorted(p.name for p in store.directory.iterdir()) == ["state.json", first.directory.name]
    assert store.read_state()["directory"] == first.directory.name
