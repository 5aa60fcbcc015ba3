"""The files MBPO and CausalDyna save: their format version, the checks before SB3's ``load`` reads one, and the
one migration that brings a file of an older format to the attributes of this one.

Every file :meth:`~sb3_causaldyna.MBPO.save` writes holds ``save_format_version`` (:data:`SAVE_FORMAT_VERSION`) in
its ``data`` part, an attribute SB3 saves as it saves the others. ``load()`` reads the file's version before SB3
deserialises anything: a file of a newer version is refused, naming both versions; a file of an older version is
migrated by :func:`migrate_saved_attributes`, the only place that knows what older files hold. A file without the
entry is of version 0: every file saved before the version existed (version 0.1 of the package, where MBPO was
CausalDyna without counterfactual rollouts, and the formats after it).

From format 2 on, the world model's state (the ensemble and its optimiser) is one zip member,
:data:`WORLD_MODEL_MEMBER`, which SB3's ``load`` does not read: SB3's ``SAC.load`` loads such a file as a SAC (the
policy, its optimisers, the entropy coefficient), the world model left out. Formats 0 and 1 hold it in
``dynamics_model.pth`` and ``model_optimizer.pth``, parts SB3's ``load`` reads and SAC has no attribute for.

Attributes a file lacks keep the value the constructor gives them (SB3's ``load`` builds the model with its defaults
before it sets the saved attributes): a world-model setting that did not exist then takes today's default
(``model_kwargs``), an attribute of the model's state its initial value. The migration changes what that rule gets
wrong for an older file.
"""

from __future__ import annotations

import errno
import io
import json
import os
import pathlib
import zipfile
from collections.abc import Mapping
from typing import Any

import torch as th
from stable_baselines3.common.save_util import open_path
from stable_baselines3.common.utils import get_device

from sb3_causaldyna.mbpo.rollout_schedule import RolloutLengthSchedule

#: The format of the files this code saves; it reads this version and the older ones.
#: 1: ``save_format_version`` written; MBPO files hold no counterfactual settings.
#: 2: the world model's state (ensemble and its optimiser) in one zip member ``world_model.pt``, not a ``.pth`` part,
#: so SB3's ``SAC.load`` reads the file.
SAVE_FORMAT_VERSION = 2

#: The first format whose files hold the world model in :data:`WORLD_MODEL_MEMBER` (before: one ``.pth`` part each).
WORLD_MODEL_MEMBER_FORMAT = 2

#: The zip member holding the world model's state, ``{part: state dict}`` for :data:`WORLD_MODEL_PARTS`. Its name
#: does not end in ``.pth``: SB3's ``load`` reads every ``.pth`` member into the state dicts it sets, all of them
#: or it fails, and SAC has no world model.
WORLD_MODEL_MEMBER = "world_model.pt"

#: The world model's parts, as ``get_parameters()`` names them.
WORLD_MODEL_PARTS = ("dynamics_model", "model_optimizer")

#: The entry of a saved file's ``data`` (and the model's attribute) holding its format version.
FORMAT_VERSION_KEY = "save_format_version"

#: Attributes that files of version 0.1 (where MBPO was CausalDyna without counterfactual rollouts) hold for
#: MBPO too; the migration drops them from an MBPO.
_COUNTERFACTUAL_ATTRIBUTES = ("counterfactual_ratio", "counterfactual_space", "counterfactual_space_spec")


def saved_format_version(data: Mapping[str, Any], path: Any) -> int:
    """The format version of a saved file, from its ``data`` (JSON as saved): 0 for a file without the entry.

    :param data: the file's ``data``.
    :param path: the file, for the message.
    :raises ValueError: for a version newer than :data:`SAVE_FORMAT_VERSION` (naming both), or an entry that is
        not a version.
    """
    if FORMAT_VERSION_KEY not in data:
        return 0
    version = data[FORMAT_VERSION_KEY]
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(
            f"{path}: its {FORMAT_VERSION_KEY}={version!r} is not a format version (an integer >= 1): the file is "
            "damaged or was not written by save()"
        )
    if version > SAVE_FORMAT_VERSION:
        from sb3_causaldyna import __version__

        raise ValueError(
            f"{path}: saved in format version {version}, newer than this sb3-causaldyna ({__version__}) reads: "
            f"versions up to {SAVE_FORMAT_VERSION}. Load it with the newer sb3-causaldyna that saved it (upgrade "
            "the package)"
        )
    return version


def check_saved_parts(owner: type, data: Mapping[str, Any], names: list[str], path: Any) -> None:
    """Refuse a file without the world model (:data:`WORLD_MODEL_MEMBER` from format 2 on, a ``.pth`` part of each of
    :data:`WORLD_MODEL_PARTS` before), or of the other algorithm: an MBPO file does not load as CausalDyna, nor a
    CausalDyna file as MBPO (except a file of version 0.1, where MBPO was CausalDyna with ``counterfactual_ratio=0``
    and no ``M``).

    :param owner: the class that loads (its ``has_counterfactual_rollouts`` says which files are its own).
    :param data: the file's ``data`` (JSON as saved).
    :param names: the names of the parts of the file.
    :param path: the file, for the message.
    """
    name = owner.__name__
    if "model_train_freq" not in data:
        policy = data.get("policy_class")
        module = policy.get("__module__", "?") if isinstance(policy, dict) else "?"
        raise ValueError(
            f"{path}: this file holds no MBPO / CausalDyna model (its data has no model_train_freq, its policy "
            f"comes from {module}): it was saved by another algorithm; {name}.load() cannot load it, load "
            "it with that algorithm's class (e.g. SAC.load())"
        )
    if saved_format_version(data, path) >= WORLD_MODEL_MEMBER_FORMAT:
        needed = [WORLD_MODEL_MEMBER]
    else:
        needed = [f"{part}.pth" for part in WORLD_MODEL_PARTS]
    missing = [part for part in needed if part not in names]
    if missing:
        raise ValueError(
            f"{path}: this file has no {' and no '.join(missing)} (the world model's ensemble and its optimiser "
            f"state), which {name}.load() needs; it holds {sorted(names)}"
        )
    if owner.has_counterfactual_rollouts and "counterfactual_ratio" not in data:
        raise ValueError(
            f"{path}: this file holds an MBPO model (it has no counterfactual_ratio); {name} cannot load it: load it "
            "with MBPO.load()"
        )
    version_0_1_mbpo = saved_format_version(data, path) == 0 and _no_counterfactuals(data)
    if not owner.has_counterfactual_rollouts and "counterfactual_ratio" in data and not version_0_1_mbpo:
        spec = data.get("counterfactual_space_spec")
        shown = "a mapping" if isinstance(spec, dict) else repr(spec)
        raise ValueError(
            f"{path}: this file holds a CausalDyna model (counterfactual_ratio={data['counterfactual_ratio']!r}, "
            f"counterfactual_space={shown}); {name} has no counterfactual rollouts: load it with CausalDyna.load()"
        )


def migrate_saved_attributes(model: Any) -> None:
    """Bring the attributes of a loaded model, as SB3's ``load`` set them from a file of an older format, to those
    of :data:`SAVE_FORMAT_VERSION` (nothing to do for a model of this version, e.g. a new one).

    From version 0:

    - an MBPO drops the counterfactual settings a file of version 0.1 holds (MBPO was CausalDyna there);
    - a ``counterfactual_space`` pickled before it had ``observation_maps`` observes every property as it is
      (physical value = observed value: the envs of that time observed them so);
    - ``current_rollout_length`` is ``K`` of the saved schedule at the last refit (a file saved before the attribute
      existed would keep ``K`` of the constructor's default ``rollout_length``).

    From version 1: nothing (format 2 moved the world model to its own zip member; the attributes are those of 1).

    :param model: the MBPO or CausalDyna, its saved attributes set and its ``save_format_version`` the file's
        (``load()`` sets it to 0 for a file without one), before ``_setup_model`` builds anything from them.
    :raises ValueError: for a version newer than this code's (``load()`` refuses such a file first).
    """
    version = model.__dict__.get(FORMAT_VERSION_KEY, 0)
    if version > SAVE_FORMAT_VERSION:
        raise ValueError(
            f"{type(model).__name__}: its {FORMAT_VERSION_KEY}={version} is newer than this code's {SAVE_FORMAT_VERSION}"
        )
    if version < 1:
        if not model.has_counterfactual_rollouts:
            for name in _COUNTERFACTUAL_ATTRIBUTES:
                model.__dict__.pop(name, None)
        space = model.__dict__.get("counterfactual_space")
        if space is not None and "observation_maps" not in vars(space):
            object.__setattr__(space, "observation_maps", {})  # (a frozen dataclass)
        model.current_rollout_length = RolloutLengthSchedule.from_value(model.rollout_length)(model._last_model_fit)
    model.__dict__[FORMAT_VERSION_KEY] = SAVE_FORMAT_VERSION


def _no_counterfactuals(saved: Mapping[str, Any]) -> bool:
    """Whether saved counterfactual settings are MBPO's of version 0.1 (``counterfactual_ratio=0``, no ``M``)."""
    return saved.get("counterfactual_ratio") == 0 and saved.get("counterfactual_space_spec") is None


def _zip_candidates(path: str | os.PathLike) -> list[pathlib.Path]:
    """The files SB3's ``load(path)`` tries: ``path``, then ``path.zip``."""
    return [pathlib.Path(path), pathlib.Path(f"{os.fspath(path)}.zip")]


def check_saved_file(owner: str, path: str | os.PathLike) -> None:
    """Refuse a saved model that is missing, not a zip file (truncated, damaged) or holds a damaged part.

    :param owner: the class that loads, for the message.
    :param path: the path given to ``load()``.
    :raises FileNotFoundError: when neither ``path`` nor ``path.zip`` exists (SB3 names ``path.zip.zip``).
    :raises ValueError: naming the file and what is wrong with it.
    """
    found = next((p for p in _zip_candidates(path) if p.is_file()), None)
    if found is None:
        also = "" if os.fspath(path).endswith(".zip") else f" (nor {os.fspath(path)}.zip)"
        raise FileNotFoundError(errno.ENOENT, f"{owner}.load(): no such file: {os.fspath(path)!r}{also}")
    size = found.stat().st_size
    try:
        with zipfile.ZipFile(found) as archive:
            names = archive.namelist()
            # (A truncated file can show the directory of a torch part inside it, a zip itself: no 'data'.)
            if "data" not in names:
                raise ValueError(f"{found}: truncated or damaged ({size} bytes): its zip directory lists no 'data' part")
            bad = archive.testzip()
    except zipfile.BadZipFile as exc:
        raise ValueError(f"{found}: not a zip file ({size} bytes): truncated, damaged, or not saved by save() ({exc})") from None
    if bad is not None:
        raise ValueError(f"{found}: damaged: its part {bad!r} does not match its checksum (CRC); load an earlier copy")


def unreadable_part(path: str | os.PathLike) -> tuple[str, str] | None:
    """The first tensor part of a saved model (a ``.pth`` part, :data:`WORLD_MODEL_MEMBER`) that torch cannot load
    (weights only), and why; ``None`` if all load."""
    found = next((p for p in _zip_candidates(path) if p.is_file()), None)
    if found is None:
        return None
    try:
        with zipfile.ZipFile(found) as archive:
            for name in archive.namelist():
                if name.endswith(".pth") or name == WORLD_MODEL_MEMBER:
                    try:
                        th.load(io.BytesIO(archive.read(name)), map_location="cpu", weights_only=True)
                    except Exception as exc:
                        return name, _torch_load_error(exc)
    except (OSError, zipfile.BadZipFile):
        return None
    return None


def damaged_part_error(path: Any, part: str, why: str) -> ValueError:
    """The error for a part of a saved model that torch cannot load (:func:`unreadable_part`).

    :param path: the file, for the message.
    :param part: the part's name in the zip file.
    :param why: torch's error, its first sentence.
    """
    return ValueError(
        f"{path}: its part {part!r} is not a tensor file saved by save() ({why}): the file is damaged or was altered, "
        "and cannot be loaded as it is (loading it with torch.load(weights_only=False) is no fix: the part is not "
        "what save() wrote). Load an earlier copy, e.g. the previous checkpoint"
    )


def _torch_load_error(exc: Exception) -> str:
    """The first sentence of torch's error: its message goes on to suggest loading unsafely."""
    return f"{type(exc).__name__}: {str(exc).split('. ')[0].splitlines()[0][:160]}"


def write_world_model(file: io.BytesIO, state: Mapping[str, Any]) -> None:
    """Add :data:`WORLD_MODEL_MEMBER`, holding ``state``, to the zip file in ``file`` (SB3's part of a file
    ``save()`` writes, without the world model).

    :param file: the zip file, in memory.
    :param state: the world model's state dicts, by the names of :data:`WORLD_MODEL_PARTS`.
    """
    # (force_zip64 as SB3 writes its parts: a member written as a stream may pass 2 GiB.)
    with zipfile.ZipFile(file, mode="a") as archive, archive.open(WORLD_MODEL_MEMBER, mode="w", force_zip64=True) as member:
        th.save(dict(state), member)


def saved_world_model(path: Any, device: th.device | str = "auto") -> dict[str, Any] | None:
    """The world model's state dicts that a saved file holds in :data:`WORLD_MODEL_MEMBER` (format 2 on), by the
    names of :data:`WORLD_MODEL_PARTS`; ``None`` for a file without the member (formats 0 and 1 hold one ``.pth``
    part each, which SB3's ``load`` reads).

    :param path: the file (a path, or a file object, left at the position it had).
    :param device: where the tensors are loaded, as SB3 loads the ``.pth`` parts.
    :raises ValueError: naming the file, when the member is not a tensor file saved by ``save()`` or does not hold
        the world model's parts.
    """
    file = open_path(path, "r", verbose=0, suffix="zip")
    position = file.tell()
    try:
        with zipfile.ZipFile(file) as archive:
            if WORLD_MODEL_MEMBER not in archive.namelist():
                return None
            raw = archive.read(WORLD_MODEL_MEMBER)
    finally:
        if isinstance(path, (str, pathlib.Path)):
            file.close()
        else:
            file.seek(position)
    try:
        state = th.load(io.BytesIO(raw), map_location=get_device(device), weights_only=True)
    except Exception as exc:
        raise damaged_part_error(path, WORLD_MODEL_MEMBER, _torch_load_error(exc)) from None
    if not isinstance(state, dict) or sorted(state) != sorted(WORLD_MODEL_PARTS):
        held = sorted(state) if isinstance(state, dict) else f"a {type(state).__name__}"
        raise ValueError(
            f"{path}: its part {WORLD_MODEL_MEMBER!r} holds {held}, not the world model's parts "
            f"{list(WORLD_MODEL_PARTS)}: the file is damaged or was not written by save()"
        )
    return state


def saved_archive(path: Any) -> tuple[dict[str, Any], list[str]] | None:
    """A saved model's ``data`` (JSON, nothing deserialised) and the names of the file's parts, or
    ``None`` when the file cannot be read that way (SB3's ``load`` then says why)."""
    try:
        file = open_path(path, "r", verbose=0, suffix="zip")
    except (OSError, ValueError):
        return None
    try:
        with zipfile.ZipFile(file) as archive:
            data, names = json.loads(archive.read("data")), archive.namelist()
    except (KeyError, ValueError, zipfile.BadZipFile):
        return None
    finally:
        if isinstance(path, (str, pathlib.Path)):
            file.close()
        else:
            file.seek(0)
    return (data, names) if isinstance(data, dict) else None


__all__ = [
    "FORMAT_VERSION_KEY",
    "SAVE_FORMAT_VERSION",
    "WORLD_MODEL_MEMBER",
    "WORLD_MODEL_MEMBER_FORMAT",
    "WORLD_MODEL_PARTS",
    "check_saved_file",
    "check_saved_parts",
    "damaged_part_error",
    "migrate_saved_attributes",
    "saved_archive",
    "saved_format_version",
    "saved_world_model",
    "unreadable_part",
    "write_world_model",
]
