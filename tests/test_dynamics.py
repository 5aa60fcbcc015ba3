"""The ensemble and its fit: it learns a known dynamics, members differ, constants are copied."""

import numpy as np
import pytest
import torch as th

from sb3_causaldyna.dynamics.ensemble import EnsembleLinear, ProbabilisticEnsemble
from sb3_causaldyna.dynamics.model import DynamicsModel

th.set_num_threads(1)


def known_system(n: int, rng: np.random.Generator):
    """3 dynamic entries, 1 constant 'mass' entry, 2 actions; the push scales with 1/mass."""
    obs = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    obs[:, 3] = rng.uniform(0.5, 1.5, n)
    act = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    nxt = obs.copy()
    nxt[:, 0] += 0.3 * np.sin(2 * obs[:, 1]) + 0.5 * act[:, 0] / obs[:, 3]
    nxt[:, 1] += 0.2 * obs[:, 0] * obs[:, 2] - 0.4 * act[:, 1] / obs[:, 3]
    nxt[:, 2] += 0.1 * np.cos(3 * obs[:, 0])
    nxt[:, :3] += 0.01 * rng.standard_normal((n, 3))
    rew = (obs[:, 0] ** 2 - act[:, 1]).astype(np.float32)
    return [th.as_tensor(a) for a in (obs, act, nxt, rew)]


def test_ensemble_linear_runs_each_member_on_its_own_slice():
    layer = EnsembleLinear(3, 4, 2)
    x = th.randn(2, 5, 4)
    members = th.tensor([2, 0])
    out = layer(x, members)
    for k, m in enumerate(members):
        assert th.allclose(out[k], x[k] @ layer.weight[m] + layer.bias[m], atol=1e-6)


def test_logvar_is_bounded_softly():
    ens = ProbabilisticEnsemble(3, 2, n_members=2, net_arch=(8,))
    with th.no_grad():
        ens.head.bias.fill_(1e3)
    _, logvar = ens(th.zeros(2, 4, 3))
    assert th.isfinite(logvar).all()
    assert (logvar <= ens.max_logvar + 1e-4).all()
    with th.no_grad():
        ens.head.bias.fill_(-1e3)
    _, logvar = ens(th.zeros(2, 4, 3))
    assert (logvar >= ens.min_logvar - 1e-4).all()


@pytest.mark.parametrize("learn_reward", [False, True])
def test_model_fits_known_dynamics_and_copies_constants(learn_reward):
    rng = np.random.default_rng(0)
    obs, act, nxt, rew = known_system(4000, rng)
    mask = np.array([False, False, False, True])
    model = DynamicsModel(4, 2, mask, learn_reward=learn_reward, n_members=4, n_elites=3, net_arch=(64, 64))
    opt = th.optim.Adam(model.parameters(), lr=1e-3)
    th.manual_seed(0)
    before = model.ensemble.mse(
        model.ensemble.normalize_inputs(th.cat([obs, act], 1)), model.targets(obs, nxt, rew)
    )  # untrained, unnormalised scale: only a sanity bound
    fit = model.fit(obs, act, nxt, rew, opt, rng, max_epochs=60, epoch_size=4000, patience=5)
    # Targets are standardised, so 1.0 is the target variance: the fit must be far below it.
    assert fit.holdout_mse < 0.05, fit
    assert fit.n_holdout == 800 and fit.n_train == 3200
    assert len(fit.elites) == 3 and fit.elites == sorted(fit.elites)
    assert th.isfinite(before).all()

    test_obs, test_act, test_nxt, _ = known_system(500, np.random.default_rng(1))
    pred, reward, valid = model.sample(test_obs, test_act)
    assert valid.all()
    assert th.equal(pred[:, 3], test_obs[:, 3]), "the constant entry must be copied exactly"
    err = ((pred[:, :3] - test_nxt[:, :3]) ** 2).mean(0)
    assert (err < 0.25 * test_nxt[:, :3].sub(test_obs[:, :3]).var(0)).all(), err
    assert (reward is not None) == learn_reward

    # Members differ (different initialisations and bootstrap resamples).
    x = model.ensemble.normalize_inputs(th.cat([test_obs, test_act], 1)).expand(4, -1, -1)
    means, _ = model.ensemble(x)
    assert (means[0] - means[1]).abs().mean() > 1e-3
    assert model.disagreement(test_obs, test_act) > 0


def test_invalid_predictions_are_flagged():
    rng = np.random.default_rng(0)
    obs, act, nxt, rew = known_system(600, rng)
    model = DynamicsModel(
        4, 2, np.array([False, False, False, True]), learn_reward=False, n_members=2, n_elites=2, net_arch=(16,)
    )
    model.fit(obs, act, nxt, rew, th.optim.Adam(model.parameters(), lr=1e-3), rng, max_epochs=2)
    far = obs[:10].clone()
    far[:, 0] = 1e6  # far outside the data: the prediction leaves the plausible range
    far[:5, 1] = float("nan")
    _, _, valid = model.sample(far, act[:10])
    assert not valid.any()


def test_early_stopping_restores_best_members():
    rng = np.random.default_rng(0)
    obs, act, nxt, rew = known_system(1000, rng)
    model = DynamicsModel(
        4, 2, np.array([False, False, False, True]), learn_reward=False, n_members=3, n_elites=2, net_arch=(32,)
    )
    opt = th.optim.Adam(model.parameters(), lr=1e-3)
    fit = model.fit(obs, act, nxt, rew, opt, rng, max_epochs=200, epoch_size=256, patience=3)
    assert fit.epochs < 200, "early stopping never triggered"
    # The elites are the members with the lowest recorded holdout error.
    order = np.argsort(fit.holdout_mse_per_member)[:2]
    assert sorted(order.tolist()) == fit.elites
