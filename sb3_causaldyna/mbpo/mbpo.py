"""MBPO (Janner et al.), as the paper's baseline: CausalDyna without counterfactual rollouts."""

from __future__ import annotations

from typing import Any

from sb3_causaldyna.causaldyna.causaldyna import CausalDyna


class MBPO(CausalDyna):
    """Model-based policy optimisation on SAC: the same ensemble, refits, branched rollouts and
    real/model batch mix as :class:`~sb3_causaldyna.CausalDyna`, with ``counterfactual_ratio``
    fixed at 0 (every rollout keeps the property values of its real start state).

    :param policy: policy or env id (see :class:`~sb3_causaldyna.CausalDyna`).
    :param env: the environment.
    :param kwargs: every :class:`~sb3_causaldyna.CausalDyna` parameter except
        ``counterfactual_ratio`` and ``counterfactual_space``.
    """

    def __init__(self, policy: Any = "MlpPolicy", env: Any = None, _init_setup_model: bool = True, **kwargs: Any):
        for name, neutral in (("counterfactual_ratio", 0.0), ("counterfactual_space", None)):
            if name in kwargs and kwargs[name] != neutral:
                raise ValueError(f"{name}={kwargs[name]!r}: MBPO has no counterfactual rollouts; use CausalDyna for that")
        kwargs.update(counterfactual_ratio=0.0, counterfactual_space=None)
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **kwargs)
