"""CausalDyna (Zhu, Li and Elhoseiny): MBPO whose branches partly start from counterfactual states."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any, ClassVar

import torch as th

from sb3_causaldyna.common.checks import check_range
from sb3_causaldyna.common.counterfactual import CounterfactualSpace
from sb3_causaldyna.common.observation_roles import FROM_ENV
from sb3_causaldyna.mbpo.mbpo import MBPO
from sb3_causaldyna_envs.properties import DistributionLike


class CausalDyna(MBPO):
    """CausalDyna (Zhu, Li and Elhoseiny): MBPO (:class:`~sb3_causaldyna.MBPO`) where a share
    ``counterfactual_ratio`` of each refit's branches start from real states whose object
    properties ``m`` were replaced by counterfactual values ``m_CF`` drawn from ``M`` (the paper's
    Alg. 1). Since the model copies the properties through, ``m_CF`` stays fixed over all K steps of
    a branch. Everything else (refits, rollouts, the real/model batch mix) is MBPO's; the
    intervention is the one hook :meth:`_branch_start_states`.

    ``M`` defaults to the env's test distributions (``env.unwrapped.test_distributions``: the unseen
    range, or the tail values, of its preset) and can differ from them.

    :param policy: policy or env id (see :class:`~sb3_causaldyna.MBPO`): ``CausalDyna("PickingMass-v0")`` works.
    :param env: the environment.
    :param counterfactual_ratio: the paper's ``alpha``: share of branches whose properties are
        replaced by draws from ``M``, in [0, 1]. (Not named ``alpha``: in SAC that is the entropy
        coefficient, ``ent_coef`` in SB3.)
    :param counterfactual_space: ``M``, in physical units (kg, friction coefficient): ``"env"``
        (the env's test distributions), ``None`` (no intervention) or a mapping property name ->
        distribution (``Uniform``, ``Choice``, ``Fixed``, a number, or the dict forms of
        :func:`~sb3_causaldyna_envs.as_distribution`).
    :param kwargs: every :class:`~sb3_causaldyna.MBPO` parameter (the model, the rollouts, SAC's).
    """

    has_counterfactual_rollouts: ClassVar[bool] = True

    def __init__(
        self,
        policy: Any = "MlpPolicy",
        env: Any = None,
        *,
        counterfactual_ratio: float = 0.2,
        counterfactual_space: str | Mapping[str, DistributionLike] | None = FROM_ENV,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ):
        check_range("counterfactual_ratio", counterfactual_ratio, 0.0, 1.0, "in [0, 1]")
        self.counterfactual_ratio = float(counterfactual_ratio)
        self.counterfactual_space_spec = counterfactual_space
        #: ``M`` as resolved against the env (``None``: no intervention).
        self.counterfactual_space: CounterfactualSpace | None = None
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **kwargs)

    def _resolve_env_metadata(self) -> None:
        roles = self._observation_roles(
            counterfactual_space=self.counterfactual_space_spec, test_distributions=self._env_attr("test_distributions")
        )
        self.counterfactual_space = roles.counterfactual_space
        if self.counterfactual_space is None and self.counterfactual_ratio > 0:
            warnings.warn(
                f"{type(self).__name__}: the env declares no properties / test distributions and none was given "
                "(counterfactual_space, property_indices): training as MBPO, without counterfactual rollouts",
                stacklevel=4,
            )
        self._set_observation_roles(roles)

    def _adopt_env_metadata(self) -> None:
        """On ``load(path, env=...)``, also ``M``: with ``counterfactual_space="env"`` the given env's test
        distributions replace the saved ones (as for SB3 the given env replaces the saved one), with a warning
        when they differ.

        :raises ValueError: when a property of the new ``M`` is an entry the saved ensemble predicts (its
            counterfactual value would not stay fixed along a branch).
        """
        saved = self.counterfactual_space
        super()._adopt_env_metadata()
        indices = self.counterfactual_space.indices if self.counterfactual_space else {}
        predicted = {name: i for name, i in indices.items() if not self.constant_mask[i]}
        if predicted:
            raise ValueError(
                f"{type(self).__name__}.load(): the given env's properties {predicted} (name: observation index) are "
                "entries the saved ensemble predicts, not copies through: counterfactual values would not stay fixed. "
                "Load it with an env like the one it was trained on, or train a new model"
            )
        if self.counterfactual_space != saved:
            warnings.warn(
                f"{type(self).__name__}.load(): M (counterfactual_space={self.counterfactual_space_spec!r}) is now "
                f"{self.counterfactual_space}, read from the given env; the saved model had {saved}",
                stacklevel=5,
            )

    def _branch_start_states(self, states: th.Tensor) -> tuple[th.Tensor, int]:
        """The paper's Alg. 1: the first ``round(counterfactual_ratio * n)`` start states get their
        properties replaced by draws from ``M`` (in the env's observed units)."""
        n_cf = int(round(self.counterfactual_ratio * states.shape[0])) if self.counterfactual_space else 0
        if n_cf:
            states[:n_cf] = self.counterfactual_space.intervene(states[:n_cf], self._model_rng)
        return states, n_cf
