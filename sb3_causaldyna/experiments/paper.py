"""The numbers the paper reports in its text (section 5), to print beside ours.

Only what the text states is here; figure-only values are "not reported". The text's second
"Picking Mass" in section 5.2 ("from 0.7 to 0.87") is read as Pushing Mass, the only other mass task.
"""

from __future__ import annotations

import re

NOT_REPORTED = "not reported"
NO_COUNTERPART = "no paper counterpart"

#: "CausalDyna requires about 100k fewer environment steps to converge compared to MBPO and increase
#: the sample efficiency by about 17%" -- said of all three tasks in the unbalanced setting.
_AUC_UNBALANCED = {"causaldyna": "about 17% above MBPO"}

#: protocol -> task -> metric -> method -> number or text.
PAPER_RESULTS: dict[str, dict[str, dict[str, dict[str, float | str]]]] = {
    "ood": {
        "PickingMass": {"unseen": {"mbpo": 0.37, "causaldyna": 0.47}},
        "PushingMass": {"unseen": {"mbpo": 0.70, "causaldyna": 0.87}},
        "PushingFriction": {"unseen": {"mbpo": "about equal to CausalDyna", "causaldyna": "about equal to MBPO"}},
    },
    "unbalanced": {
        "PickingMass": {"tail": {"mbpo": 0.56, "causaldyna": 0.73}, "auc_ratio": _AUC_UNBALANCED},
        "PushingMass": {"auc_ratio": _AUC_UNBALANCED},
        "PushingFriction": {"auc_ratio": _AUC_UNBALANCED},
    },
}

#: Tasks of the paper (the TriFinger ids of this package without the setting suffix).
PAPER_TASKS = ("PickingMass", "PushingMass", "PushingFriction")


def paper_task(env_id: str) -> str | None:
    """The paper task of an env id (``PickingMassUnbalanced-v0`` -> ``PickingMass``), ``None`` if the paper has none."""
    name = re.sub(r"-v\d+$", "", env_id.split(":")[-1])
    name = name.removesuffix("Unbalanced")
    return name if name in PAPER_TASKS else None


def paper_value(protocol: str, env_id: str, metric: str, method: str) -> str:
    """The paper's number for a table cell, as text: a value, a phrase, "not reported" or "no paper counterpart"."""
    task = paper_task(env_id)
    if task is None:
        return NO_COUNTERPART
    value = PAPER_RESULTS.get(protocol, {}).get(task, {}).get(metric, {}).get(method, NOT_REPORTED)
    return f"{value:.2f}" if isinstance(value, float) else str(value)
