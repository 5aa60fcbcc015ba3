"""The ensemble and its fit: it learns a known dynamics, members differ, constants are copied."""

import numpy as np
import pytest
import torch as th

from sb3_causaldyna.common.dynamics.ensemble import EnsembleLinear, ProbabilisticEnsemble
from sb3_causaldyna.common.dynamics.model import DynamicsModel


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


def test_holdout_mse_equals_the_full_forward_per_member():
    """mse() runs only the mean half of the output layer, in chunks: same per-member error as the
    mean of the full forward (chunk size not dividing the set, every member different)."""
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(5, 3, n_members=4, net_arch=(16, 16))
    x, y = th.randn(1000, 5), th.randn(1000, 3)
    with th.no_grad():
        mean, _ = ens(x.expand(4, -1, -1))
        expected = ((mean - y) ** 2).mean(-1).mean(-1)
    got = ens.mse(x, y, chunk=300)
    th.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    assert got.unique().numel() == 4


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
    pred, reward, valid = model.predictor().step(test_obs, test_act)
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


@pytest.mark.parametrize("learn_reward", [False, True])
def test_elite_predictor_equals_the_ensemble_with_normalisation(learn_reward):
    """The rollout predictor folds the normalisers into the weights: same means as forward() + de-normalisation."""
    rng = np.random.default_rng(0)
    obs, act, nxt, rew = known_system(1500, rng)
    model = DynamicsModel(4, 2, np.array([False, False, False, True]), learn_reward, n_members=4, n_elites=3, net_arch=(32, 32))
    model.fit(obs, act, nxt, rew, th.optim.Adam(model.parameters(), lr=1e-3), rng, max_epochs=3)
    assert model.ensemble.input_std.sub(1).abs().max() > 0.1, "non-trivial normalisers, or the folding is not exercised"
    n = 10  # not a multiple of 3 elites: rows 0-3 -> elite 0, 4-7 -> elite 1, 8-9 -> elite 2
    next_obs, reward, valid = model.predictor().step(obs[:n], act[:n], deterministic=True)
    ens = model.ensemble
    for rows, member in ((slice(0, 4), 0), (slice(4, 8), 1), (slice(8, 10), 2)):
        elite = ens.elites[member : member + 1]
        mean, _ = ens(ens.normalize_inputs(th.cat([obs[rows], act[rows]], 1))[None], elite)
        target = mean[0] * ens.target_std + ens.target_mean
        assert th.allclose(next_obs[rows, :3], obs[rows, :3] + target[:, :3], atol=1e-5)
        if learn_reward:
            assert th.allclose(reward[rows], target[:, 3], atol=1e-5)
    assert th.equal(next_obs[:, 3], obs[:n, 3])
    assert valid.all() and (reward is None) != learn_reward
    # Sampling: the draws scatter around the means with the predicted spread.
    th.manual_seed(0)
    draws = th.stack([model.predictor().step(obs[:1].expand(3000, -1), act[:1].expand(3000, -1))[0][:, 0] for _ in range(2)])
    assert draws.std() > 0 and th.isfinite(draws).all()


def test_elite_predictor_in_bfloat16_is_close_to_float32():
    rng = np.random.default_rng(0)
    obs, act, nxt, rew = known_system(1500, rng)
    model = DynamicsModel(4, 2, np.array([False, False, False, True]), False, n_members=3, n_elites=3, net_arch=(64, 64))
    model.fit(obs, act, nxt, rew, th.optim.Adam(model.parameters(), lr=1e-3), rng, max_epochs=5)
    full, _, _ = model.predictor().step(obs[:300], act[:300], deterministic=True)
    half, _, valid = model.predictor(th.bfloat16).step(obs[:300], act[:300], deterministic=True)
    assert half.dtype == th.float32 and valid.all()
    assert th.equal(half[:, 3], obs[:300, 3]), "constants are still copied exactly"
    err = (half[:, :3] - full[:, :3]).abs().max()
    assert 0 < err < 0.05 * (full[:, :3] - obs[:300, :3]).std(), err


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
    _, _, valid = model.predictor().step(far, act[:10])
    assert not valid.any()


def test_early_stopping_restores_best_members():
    th.manual_seed(0)
    rng = np.random.default_rng(0)
    obs, act, nxt, rew = known_system(1000, rng)
    model = DynamicsModel(
        4, 2, np.array([False, False, False, True]), learn_reward=False, n_members=3, n_elites=2, net_arch=(32,)
    )
    opt = th.optim.Adam(model.parameters(), lr=1e-3)
    # 16 updates per epoch: the fit converges and stops after 70-100 epochs (seeds 0-5); with
    # one update per epoch it kept improving by >1% somewhere within 3 epochs until the cap.
    fit = model.fit(obs, act, nxt, rew, opt, rng, max_epochs=200, epoch_size=4000, patience=3)
    assert fit.epochs < 200, "early stopping never triggered"
    # The elites are the members with the lowest recorded holdout error.
    order = np.argsort(fit.holdout_mse_per_member)[:2]
    assert sorted(order.tolist()) == fit.elites


@pytest.mark.parametrize(("eval_size", "n_eval"), [(5000, 5000), (None, 6000), (100, 100)])
def test_holdout_honours_the_ratio_and_is_evaluated_on_a_subset(eval_size, n_eval):
    """30k samples at holdout_ratio 0.2: train on 24k, hold out 6k (no 5,000 cap on the split);
    the error is evaluated on holdout_eval_size of them."""
    rng = np.random.default_rng(0)
    obs, act, nxt, rew = known_system(30_000, rng)
    model = DynamicsModel(4, 2, np.array([False, False, False, True]), False, n_members=2, n_elites=2, net_arch=(8,))
    fit = model.fit(
        obs, act, nxt, rew, th.optim.Adam(model.parameters()), rng, max_epochs=1, epoch_size=256, holdout_eval_size=eval_size
    )
    assert (fit.n_train, fit.n_holdout, fit.n_holdout_eval) == (24_000, 6_000, n_eval)


def test_epoch_size_none_is_one_pass_over_the_training_split():
    rng = np.random.default_rng(0)
    obs, act, nxt, rew = known_system(1000, rng)
    model = DynamicsModel(4, 2, np.array([False, False, False, True]), False, n_members=2, n_elites=2, net_arch=(8,))
    fit = model.fit(obs, act, nxt, rew, th.optim.Adam(model.parameters()), rng, max_epochs=3, patience=10, epoch_size=None)
    assert fit.n_train == 800 and fit.epochs == 3 and fit.updates == 3 * 4  # ceil(800 / 256) minibatches per epoch


def test_clocks_are_carried_forward_and_not_predicted():
    rng = np.random.default_rng(0)
    obs, act, nxt, rew = known_system(600, rng)
    obs[:, 2] = th.as_tensor(rng.uniform(1, 5, 600), dtype=th.float32)
    nxt[:, 2] = obs[:, 2] - 0.25
    model = DynamicsModel(
        4, 2, np.array([False, False, False, True]), False, n_members=2, n_elites=2, net_arch=(16,), clock_steps={2: -0.25}
    )
    assert model.dynamic_idx.tolist() == [0, 1] and model.ensemble.output_dim == 2
    model.fit(obs, act, nxt, rew, th.optim.Adam(model.parameters(), lr=1e-3), rng, max_epochs=2)
    pred, _, valid = model.predictor().step(obs[:50], act[:50])
    assert th.equal(pred[:, 2], obs[:50, 2] + th.tensor(-0.25)) and th.equal(pred[:, 3], obs[:50, 3])
    with pytest.raises(ValueError, match="a clock cannot also be a constant entry"):
        DynamicsModel(4, 2, np.array([False, False, False, True]), False, clock_steps={3: 1.0})


def test_prefit_baseline_keeps_weights_a_refit_does_not_improve_and_mbpo_rule_trains():
    """A refit whose updates are tiny (learning rate 1e-9) cannot improve the model by 1%: against
    the pre-fit error (default) every member keeps its weights; MBPO's rule keeps the first epoch."""
    rng = np.random.default_rng(0)
    obs, act, nxt, rew = known_system(2000, rng)
    model = DynamicsModel(4, 2, np.array([False, False, False, True]), False, n_members=3, n_elites=2, net_arch=(32,))
    opt = th.optim.Adam(model.parameters(), lr=1e-3)
    model.fit(obs, act, nxt, rew, opt, rng, max_epochs=40, epoch_size=4000, patience=40)
    for prefit_baseline in (True, False):
        before = [p.detach().clone() for p in model.ensemble.hidden.parameters()]
        fit = model.fit(
            obs,
            act,
            nxt,
            rew,
            th.optim.Adam(model.parameters(), lr=1e-9),
            np.random.default_rng(1),
            max_epochs=2,
            epoch_size=1,
            patience=2,
            prefit_baseline=prefit_baseline,
        )
        changed = any(not th.equal(a, b) for a, b in zip(before, model.ensemble.hidden.parameters(), strict=True))
        assert fit.updates == 2 and changed == (not prefit_baseline), prefit_baseline
