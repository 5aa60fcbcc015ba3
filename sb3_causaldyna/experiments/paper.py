"""What the paper reports in its text (section 5), to print and draw beside ours.

The paper gives no tables; only what its text states is here, figure-only values are "not
reported". Read off the text (section 5.2, out of distribution; 5.3, unbalanced):

- out of distribution, unseen-range FSR, MBPO -> CausalDyna: Picking Mass 0.37 -> 0.47, and
  0.70 -> 0.87 in a second mass setting. The text calls that one "Picking Mass" again; the only other
  mass task is Pushing Mass, so it is read as Pushing Mass here. The text's percentages for these two
  (24% and 27%) are swapped against its own numbers (0.47 / 0.37 = 1.27, 0.87 / 0.70 = 1.24), so the
  report computes percentages from the numbers. Pushing Friction: "similar performance as MBPO", no number.
  CausalDyna "converges as fast as MBPO" on the training range (Fig. 4), no number;
- unbalanced: Picking Mass tail FSR 0.56 -> 0.73 (MBPO -> CausalDyna), head-tail gap about 0.1
  (CausalDyna) against 0.2-0.3 (MBPO); CausalDyna has the smallest head-tail gap of the three methods
  and, in Pushing Mass and Pushing Friction, a much lower variance (no numbers); in all three settings
  CausalDyna needs about 100k fewer env steps to converge and has about 17% higher AUCRatio than MBPO;
- budgets: out of distribution 1.2M env steps (Picking Mass) and 600k (Pushing Mass, Pushing
  Friction), 5 seeds; unbalanced 600k env steps in all three settings, 6 seeds.
"""

from __future__ import annotations

import re

NOT_REPORTED = "not reported"
NO_COUNTERPART = "no paper counterpart"

#: Tasks of the paper (the TriFinger ids of this package without the setting suffix).
PAPER_TASKS = ("PickingMass", "PushingMass", "PushingFriction")

#: The headline FSR measure of each protocol, as the report names it.
HEADLINE = {"ood": "unseen", "unbalanced": "tail"}

#: Env steps per training run in the paper: protocol -> task.
PAPER_BUDGETS: dict[str, dict[str, int]] = {
    "ood": {"PickingMass": 1_200_000, "PushingMass": 600_000, "PushingFriction": 600_000},
    "unbalanced": {"PickingMass": 600_000, "PushingMass": 600_000, "PushingFriction": 600_000},
}

#: Training runs ("training cases") per method in the paper: protocol -> seeds.
PAPER_SEEDS: dict[str, int] = {"ood": 5, "unbalanced": 6}

#: "CausalDyna requires about 100k fewer environment steps to converge compared to MBPO and increase
#: the sample efficiency by about 17%" -- said of all three tasks in the unbalanced setting.
PAPER_AUC_GAIN_UNBALANCED = 0.17
PAPER_FEWER_STEPS_UNBALANCED = 100_000
_AUC_UNBALANCED = {"causaldyna": "about 17% above MBPO"}
#: "CausalDyna converges as fast as MBPO in the original training range" (Fig. 4), out of distribution.
_AUC_OOD = {"causaldyna": "converges as fast as MBPO (training range; no number)"}

#: protocol -> task -> metric -> method -> number, ``(low, high)`` range, or text.
PAPER_RESULTS: dict[str, dict[str, dict[str, dict[str, float | tuple[float, float] | str]]]] = {
    "ood": {
        "PickingMass": {"unseen": {"mbpo": 0.37, "causaldyna": 0.47}, "auc_ratio": _AUC_OOD},
        "PushingMass": {"unseen": {"mbpo": 0.70, "causaldyna": 0.87}, "auc_ratio": _AUC_OOD},
        "PushingFriction": {
            "unseen": {"mbpo": "similar to CausalDyna", "causaldyna": "similar to MBPO"},
            "auc_ratio": _AUC_OOD,
        },
    },
    "unbalanced": {
        "PickingMass": {
            "tail": {"mbpo": 0.56, "causaldyna": 0.73},
            "head_tail_gap": {"mbpo": (0.2, 0.3), "causaldyna": 0.1},
            "auc_ratio": _AUC_UNBALANCED,
        },
        "PushingMass": {"head_tail_gap": {"causaldyna": "smallest of the three methods"}, "auc_ratio": _AUC_UNBALANCED},
        "PushingFriction": {"head_tail_gap": {"causaldyna": "smallest of the three methods"}, "auc_ratio": _AUC_UNBALANCED},
    },
}

#: What the text says about each setting, in words (printed in the report): protocol -> task -> sentences.
PAPER_NOTES: dict[str, dict[str, tuple[str, ...]]] = {
    "ood": {
        "PickingMass": (
            "Unseen-range FSR 0.37 (MBPO) -> 0.47 (CausalDyna), +27% (the text says 24%: its two percentages are swapped).",
            "CausalDyna converges as fast as MBPO on the training range (Fig. 4); no AUCRatio number in the text.",
        ),
        "PushingMass": (
            "Unseen-range FSR 0.70 (MBPO) -> 0.87 (CausalDyna), +24% (the text says 27%, and names this setting "
            "'Picking Mass' a second time; read here as Pushing Mass, the only other mass task).",
            "CausalDyna converges as fast as MBPO on the training range (Fig. 4); no AUCRatio number in the text.",
        ),
        "PushingFriction": (
            "CausalDyna performs similarly to MBPO on the unseen range ('the unseen range performance reduction "
            "here is not obvious'); no number.",
            "CausalDyna converges as fast as MBPO on the training range (Fig. 4); no AUCRatio number in the text.",
        ),
    },
    "unbalanced": {
        "PickingMass": (
            "Tail FSR 0.56 (MBPO) -> 0.73 (CausalDyna), +30%; head-tail gap about 0.1 (CausalDyna) vs 0.2-0.3 (MBPO).",
            "About 100k fewer env steps to converge and about 17% higher AUCRatio than MBPO (all three settings).",
        ),
        "PushingMass": (
            "CausalDyna has the smallest head-tail gap and a much lower variance than MBPO and SAC; no numbers.",
            "About 100k fewer env steps to converge and about 17% higher AUCRatio than MBPO (all three settings).",
        ),
        "PushingFriction": (
            "CausalDyna has the smallest head-tail gap and a much lower variance than MBPO and SAC; no numbers.",
            "About 100k fewer env steps to converge and about 17% higher AUCRatio than MBPO (all three settings).",
        ),
    },
}

#: The paper's names of its tasks.
PAPER_TASK_NAMES = {"PickingMass": "Picking Mass", "PushingMass": "Pushing Mass", "PushingFriction": "Pushing Friction"}


def paper_task(env_id: str) -> str | None:
    """The paper task of an env id (``PickingMassUnbalanced-v0`` -> ``PickingMass``), ``None`` if the paper has none."""
    name = re.sub(r"-v\d+$", "", env_id.split(":")[-1])
    name = name.removesuffix("Unbalanced")
    return name if name in PAPER_TASKS else None


def paper_entry(protocol: str, env_id: str, metric: str, method: str) -> float | tuple[float, float] | str | None:
    """The paper's raw entry for a cell: a number, a ``(low, high)`` range, a phrase, or ``None`` if the text has none."""
    task = paper_task(env_id)
    if task is None:
        return None
    return PAPER_RESULTS.get(protocol, {}).get(task, {}).get(metric, {}).get(method)


def paper_number(protocol: str, env_id: str, metric: str, method: str) -> float | tuple[float, float] | None:
    """The paper's number (or ``(low, high)`` range) for a cell, ``None`` where the text gives only words or nothing."""
    entry = paper_entry(protocol, env_id, metric, method)
    return None if entry is None or isinstance(entry, str) else entry


def paper_value(protocol: str, env_id: str, metric: str, method: str) -> str:
    """The paper's entry for a table cell, as text: a value, a range, a phrase, "not reported" or "no paper counterpart"."""
    if paper_task(env_id) is None:
        return NO_COUNTERPART
    entry = paper_entry(protocol, env_id, metric, method)
    if entry is None:
        return NOT_REPORTED
    if isinstance(entry, tuple):
        return f"{entry[0]:.2f}-{entry[1]:.2f}"
    return f"{entry:.2f}" if isinstance(entry, float) else str(entry)


def paper_budget(protocol: str, env_id: str) -> int | None:
    """Env steps per run in the paper for this setting, ``None`` if the paper has no such task."""
    task = paper_task(env_id)
    return None if task is None else PAPER_BUDGETS[protocol][task]


def paper_notes(protocol: str, env_id: str) -> tuple[str, ...]:
    """What the paper's text says about this setting, sentence by sentence (empty if the paper has no such task)."""
    task = paper_task(env_id)
    return () if task is None else PAPER_NOTES[protocol][task]
