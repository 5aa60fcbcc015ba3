"""Reduced precision: autocast with float32 output layers, and nothing changed outside the block."""

import torch as th
from stable_baselines3 import SAC
from torch import nn

from sb3_causaldyna.common.dynamics.ensemble import ProbabilisticEnsemble
from sb3_causaldyna.common.precision import autocast, float32_forward, float32_layers, sac_output_layers

th.set_num_threads(1)


def test_float32_layers_compute_in_float32_under_autocast_and_are_restored():
    net = nn.Sequential(nn.Linear(8, 16), nn.ReLU(), nn.Linear(16, 1))
    x = th.randn(32, 8)
    with autocast("cpu", th.bfloat16):
        assert net(x).dtype == th.bfloat16
        with float32_layers([net[2]]):
            hidden = net[1](net[0](x))
            out = net(x)
        assert hidden.dtype == th.bfloat16, "the hidden layer still runs in bfloat16"
        assert out.dtype == th.float32
    expected = nn.functional.linear(hidden.float(), net[2].weight, net[2].bias)
    assert th.equal(out, expected), "the output layer ran in float32 on the bf16 hidden activations"
    assert "forward" not in vars(net[2]), "the override is removed after the block"
    with float32_layers([net[2]]):
        assert th.equal(net(x), nn.Sequential(*net)(x)), "outside autocast it is the plain layer"


def test_autocast_none_is_a_no_op():
    with autocast("cpu", None):
        assert nn.Linear(4, 4)(th.randn(2, 4)).dtype == th.float32
        assert float32_forward(th.randn(2, 4), lambda v: v * 2).dtype == th.float32


def test_sac_output_layers_are_the_actor_heads_and_every_q_head():
    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[16, 16]))
    layers = sac_output_layers(model.policy)
    assert layers[:2] == [model.actor.mu, model.actor.log_std]
    heads = [q[-1] for c in (model.critic, model.critic_target) for q in c.q_networks]
    assert layers[2:] == heads and len(heads) == 4
    assert all(layer.out_features == 1 for layer in heads)


def test_ensemble_head_stays_float32_under_autocast():
    ens = ProbabilisticEnsemble(5, 3, n_members=2, net_arch=(16,))
    with autocast("cpu", th.bfloat16):
        mean, logvar = ens(th.randn(2, 10, 5))
    assert mean.dtype == th.float32 and logvar.dtype == th.float32
