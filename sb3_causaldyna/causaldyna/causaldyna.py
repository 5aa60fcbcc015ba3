"""CausalDyna (Zhu, Li and Elhoseiny): MBPO whose branches partly start from counterfactual states."""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping
from typing import Any, ClassVar

import torch as th

from sb3_causaldyna.causaldyna.auto_space import auto_distribution, describe, logged_values
from sb3_causaldyna.common.checks import check_int, check_range, is_number
from sb3_causaldyna.common.counterfactual import CounterfactualSpace
from sb3_causaldyna.common.observation_roles import AUTO, FROM_ENV
from sb3_causaldyna.common.real_buffer import real_episode_count, real_transitions
from sb3_causaldyna.hyperparams.task_settings import with_task_settings
from sb3_causaldyna.mbpo.mbpo import MBPO
from sb3_causaldyna_envs.properties import DistributionLike


class CausalDyna(MBPO):
    """CausalDyna (Zhu, Li and Elhoseiny): MBPO (:class:`~sb3_causaldyna.MBPO`) where a share
    ``counterfactual_ratio`` of each refit's branches start from real states whose object
    properties ``m`` were replaced by counterfactual values ``m_CF`` drawn from ``M`` (the paper's
    Alg. 1). Since the model copies the properties through, ``m_CF`` stays fixed over all K steps of
    a branch. Everything else (refits, rollouts, the real/model batch mix) is MBPO's; the
    intervention is the one hook :meth:`_branch_start_states` (and ``"auto"``'s rebuild of ``M`` an explicit step
    after each fit, :meth:`_prepare_rollouts`).

    ``M`` defaults to the env's test distributions (``env.unwrapped.test_distributions``: the unseen
    range, or the tail values, of its preset) and can differ from them. With
    ``counterfactual_space="auto"`` it is built from the data instead: at every refit, from the
    property values the real replay buffer holds (:mod:`sb3_causaldyna.causaldyna.auto_space`), logged under
    ``counterfactual/`` and saved with the model.

    :param policy: policy or env id (see :class:`~sb3_causaldyna.MBPO`): ``CausalDyna("PickingMass-v0")`` works.
    :param env: the environment.
    :param counterfactual_ratio: the paper's ``alpha``: share of branches whose properties are
        replaced by draws from ``M``, in [0, 1]. (Not named ``alpha``: in SAC that is the entropy
        coefficient, ``ent_coef`` in SB3.)
    :param counterfactual_space: ``M``, in physical units (kg, friction coefficient): ``"env"``
        (the env's test distributions), ``"auto"`` (every property's ``M`` rebuilt at every refit from
        the values in the real replay buffer, mapped to physical units where the env observes them
        normalised: a value-weighted ``Choice`` over recurring values, otherwise the range beyond the
        observed one; see :func:`~sb3_causaldyna.causaldyna.auto_space.auto_distribution`), ``None`` (no
        intervention) or a mapping property name -> distribution (``Uniform``, ``Choice``, ``Fixed``, a
        number, or the dict forms of :func:`~sb3_causaldyna_envs.as_distribution`).
    :param counterfactual_temperature: with ``"auto"`` only: a recurring value is drawn with
        probability proportional to ``frequency ** -counterfactual_temperature``, a number >= 0
        (default 1: inversely to its frequency in the buffer; 0: uniformly over the values seen).
    :param counterfactual_extension: with ``"auto"`` only: a continuous property is drawn beyond its
        observed range ``[low, high]`` by this factor, > 0 (default 1: ``[low / 2, low)`` and
        ``(high, 2 high]`` in log space for a positive property, ``high - low`` on each side otherwise).
    :param counterfactual_max_distinct: with ``"auto"`` only: a property with at most this many
        distinct values in the buffer, each recurring in two episodes or more on average, is taken
        as discrete (an integer >= 1, default 10).
    :param kwargs: every :class:`~sb3_causaldyna.MBPO` parameter (the model, the rollouts, SAC's).
    """

    has_counterfactual_rollouts: ClassVar[bool] = True
    argument_attributes: ClassVar[dict[str, str]] = {
        **MBPO.argument_attributes,
        "counterfactual_space": "counterfactual_space_spec",
    }

    @with_task_settings
    def __init__(
        self,
        policy: Any = "MlpPolicy",
        env: Any = None,
        *,
        counterfactual_ratio: float = 0.2,
        counterfactual_space: str | Mapping[str, DistributionLike] | None = FROM_ENV,
        counterfactual_temperature: float | None = None,
        counterfactual_extension: float | None = None,
        counterfactual_max_distinct: int | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ):
        check_range("counterfactual_ratio", counterfactual_ratio, 0.0, 1.0, "in [0, 1]")
        _check_auto_options(
            counterfactual_space, counterfactual_temperature, counterfactual_extension, counterfactual_max_distinct
        )
        self.counterfactual_ratio = float(counterfactual_ratio)
        self.counterfactual_space_spec = counterfactual_space
        # None: auto_space's default (saved as given, so that a loaded model keeps the same rule)
        self.counterfactual_temperature = counterfactual_temperature
        self.counterfactual_extension = counterfactual_extension
        self.counterfactual_max_distinct = counterfactual_max_distinct
        #: ``M`` as resolved against the env (``None``: no intervention).
        self.counterfactual_space: CounterfactualSpace | None = None
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **kwargs)

    def _check_settings(self) -> None:
        """MBPO's checks, and the counterfactual settings as ``__init__`` checks them (``load()`` sets them as attributes)."""
        super()._check_settings()
        check_range("counterfactual_ratio", self.counterfactual_ratio, 0.0, 1.0, "in [0, 1]")
        _check_auto_options(
            self.counterfactual_space_spec,
            self.counterfactual_temperature,
            self.counterfactual_extension,
            self.counterfactual_max_distinct,
        )

    def _resolve_env_metadata(self) -> None:
        roles = self._observation_roles(
            counterfactual_space=self.counterfactual_space_spec, test_distributions=self._env_attr("test_distributions")
        )
        self.counterfactual_space = roles.counterfactual_space
        if self.counterfactual_space is None and self.counterfactual_ratio > 0:
            why = (
                "counterfactual_space=None asks for no counterfactual space"
                if self.counterfactual_space_spec is None
                else "the env declares no properties / test distributions and none was given "
                "(counterfactual_space, property_indices)"
            )
            warnings.warn(
                f"{type(self).__name__}: {why}: training as MBPO, without counterfactual rollouts "
                f"(counterfactual_ratio={self.counterfactual_ratio} is not used)",
                stacklevel=4,
            )
        self._set_observation_roles(roles)

    @property
    def auto_counterfactual_space(self) -> bool:
        """Whether ``M`` is rebuilt from the real data at every refit (``counterfactual_space="auto"``)."""
        return isinstance(self.counterfactual_space_spec, str) and self.counterfactual_space_spec == AUTO

    def update_counterfactual_space(self) -> None:
        """``counterfactual_space="auto"``: rebuild every property's ``M`` from the values (in
        physical units) that the real replay buffer holds now, and log it under ``counterfactual/``:
        a ``Choice``'s weight per value (``counterfactual/mass=0.25``), a continuous property's observed
        range (``counterfactual/mass_low``, ``_high``), and the whole distribution as text
        (``counterfactual/mass``; not on the console)."""
        space = self.counterfactual_space
        obs = real_transitions(self.replay_buffer)[0]
        n_episodes = real_episode_count(self.replay_buffer)
        options = {
            "temperature": self.counterfactual_temperature,
            "extension": self.counterfactual_extension,
            "max_distinct": self.counterfactual_max_distinct,
        }
        options = {k: v for k, v in options.items() if v is not None}
        dists = {
            name: auto_distribution(space.to_physical(name, obs[:, idx]), n_episodes, **options)
            for name, idx in space.indices.items()
        }
        self.counterfactual_space = dataclasses.replace(space, distributions=dists)
        for name, dist in dists.items():
            for key, value in logged_values(name, dist).items():
                self.logger.record(f"counterfactual/{key}", value)
            self.logger.record(f"counterfactual/{name}", describe(dist), exclude=("stdout", "log"))

    def _adopt_env_metadata(self) -> None:
        """On ``load(path, env=...)``, also ``M``: with ``counterfactual_space="env"`` the given env's test
        distributions replace the saved ones (as for SB3 the given env replaces the saved one), with a warning
        when they differ; with ``"auto"`` the saved ``M`` is kept until the next refit rebuilds it.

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
        if self.auto_counterfactual_space:
            # "auto": the saved M (built from the saved run's buffer) stays until the next refit rebuilds it
            # from the buffer; the given env contributes where its properties sit and how they are observed.
            new = self.counterfactual_space
            if saved is not None and new is not None and set(saved.distributions) <= set(new.indices):
                self.counterfactual_space = dataclasses.replace(new, distributions=dict(saved.distributions))
        elif self.counterfactual_space != saved:
            warnings.warn(
                f"{type(self).__name__}.load(): M (counterfactual_space={self.counterfactual_space_spec!r}) is now "
                f"{self.counterfactual_space}, resolved against the given env; the saved model had {saved}",
                stacklevel=5,
            )

    def _prepare_rollouts(self) -> None:
        """MBPO's step before a refit's rollouts (``K``, ``N_f``); with ``counterfactual_space="auto"``, ``M`` is
        rebuilt there from the real replay buffer (:meth:`update_counterfactual_space`), for the rollouts to draw from."""
        super()._prepare_rollouts()
        if self.auto_counterfactual_space and self.counterfactual_space is not None:
            self.update_counterfactual_space()

    def _branch_start_states(self, states: th.Tensor) -> tuple[th.Tensor, int]:
        """The paper's Alg. 1: the first ``round(counterfactual_ratio * n)`` start states get their
        properties replaced by draws from ``M`` (in the env's observed units, from the model's random
        generator); nothing else changes (``M`` of ``"auto"`` is rebuilt before, by :meth:`_prepare_rollouts`)."""
        n_cf = int(round(self.counterfactual_ratio * states.shape[0])) if self.counterfactual_space else 0
        if n_cf:
            states[:n_cf] = self.counterfactual_space.intervene(states[:n_cf], self._model_rng)
        return states, n_cf


def _check_auto_options(space: Any, temperature: Any, extension: Any, max_distinct: Any) -> None:
    """The ``counterfactual_space="auto"`` options: valid values, and given only with ``"auto"``."""
    given = {
        "counterfactual_temperature": temperature,
        "counterfactual_extension": extension,
        "counterfactual_max_distinct": max_distinct,
    }
    for name, value in given.items():
        if value is not None and not (isinstance(space, str) and space == AUTO):
            raise ValueError(
                f"{name}={value!r} applies only to counterfactual_space={AUTO!r}, not to counterfactual_space={space!r}: "
                "remove it, or use counterfactual_space='auto'"
            )
    if temperature is not None and not _finite_number(temperature, minimum=0.0):
        raise ValueError(f"counterfactual_temperature={temperature!r} must be a finite number >= 0 (1: inverse frequency)")
    if extension is not None and not (_finite_number(extension, minimum=0.0) and extension > 0):
        raise ValueError(f"counterfactual_extension={extension!r} must be a finite number > 0")
    if max_distinct is not None:
        check_int("counterfactual_max_distinct", max_distinct, 1)


def _finite_number(value: Any, minimum: float) -> bool:
    return is_number(value) and math.isfinite(value) and value >= minimum
