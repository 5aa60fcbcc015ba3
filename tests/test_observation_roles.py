"""The one resolver of the observation entries' roles and of M, against an env's layout and test distributions."""

import gymnasium as gym
import numpy as np
import pytest

from sb3_causaldyna.common.observation_roles import resolve_observation_roles
from sb3_causaldyna_envs import Choice, Uniform

PUCK = gym.make("PuckMass-v0").unwrapped
PUSHING = gym.make("PushingMass-v0").unwrapped


def test_roles_and_m_from_the_layout_and_the_test_distributions():
    roles = resolve_observation_roles(
        8, PUCK.observation_layout, counterfactual_space="env", test_distributions=PUCK.test_distributions
    )
    assert roles.property_indices == {"mass": 7}
    assert roles.constant_mask.tolist() == [False] * 5 + [True] * 3
    assert roles.clocks == {0: (-0.1, 0.0)}
    assert roles.counterfactual_space.distributions == {"mass": Uniform(1.5, 4.0)}
    assert roles.counterfactual_space.observation_maps == {}, "PuckMass observes the mass in kg"
    # MBPO asks for no M: the roles are the same
    mbpo = resolve_observation_roles(8, PUCK.observation_layout)
    assert (
        mbpo.counterfactual_space is None
        and np.array_equal(mbpo.constant_mask, roles.constant_mask)
        and mbpo.clocks == roles.clocks
    )


def test_m_given_explicitly_uses_the_layouts_observation_map():
    layout = PUSHING.observation_layout
    roles = resolve_observation_roles(layout.size, layout, counterfactual_space={"mass": Choice((0.05,))})
    (scale, offset) = roles.counterfactual_space.observation_maps["mass"]
    assert roles.counterfactual_space.to_observation("mass", np.array([0.05])) == pytest.approx(
        layout.property_to_observation("mass", 0.05)
    )
    assert (scale, offset) == (layout.scale[layout.index("mass")], layout.offset[layout.index("mass")])


def test_explicit_roles_override_the_env_and_are_checked():
    roles = resolve_observation_roles(4, None, property_indices={"gain": 3}, constant_indices=[2], clock_indices={0: (1.0, None)})
    assert roles.constant_mask.tolist() == [False, False, True, True] and roles.clocks == {0: (1.0, None)}
    assert (
        resolve_observation_roles(4, None, property_indices={"gain": 3}, counterfactual_space="env").counterfactual_space is None
    )
    for kwargs, match in (
        (dict(property_indices={"gain": 4}), "property_indices\\['gain'\\]=4: must be an integer index in \\[0, 3\\]"),
        (dict(property_indices=[3]), "property_indices=\\[3\\]: expected a mapping"),
        (dict(constant_indices=[9]), "constant_indices=\\[9\\]: index 9 must be an integer observation index in \\[0, 3\\]"),
        (dict(constant_indices=[1.5]), "constant_indices=\\[1.5\\]: index 1.5 must be an integer observation index"),
        (dict(constant_indices=[True]), "constant_indices=\\[True\\]: index True must be an integer observation index"),
        (dict(counterfactual_space={}), "counterfactual_space={}: an empty mapping names no property"),
        (dict(constant_indices=[0, 1, 2, 3]), "nothing is left for the model to predict"),
        (dict(property_indices={"gain": 3}, clock_indices={3: (1.0, None)}), "index 3 is also a constant or property entry"),
        (dict(counterfactual_space={"gain": Uniform(1, 2)}), "'gain', whose observation index is unknown"),
        (
            dict(counterfactual_space="everything"),
            "counterfactual_space='everything': allowed are 'env' \\(the env's test distributions\\)",
        ),
    ):
        with pytest.raises(ValueError, match=match):
            resolve_observation_roles(4, None, **kwargs)
