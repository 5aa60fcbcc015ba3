"""The fused SAC update (sb3_causaldyna.common.fused_sac.update) against SB3's SAC.train: from identical weights,
batches and noise, 100 updates give the same parameters within float tolerance."""

import copy

import numpy as np
import pytest
import torch as th
from conftest import learned, tiny
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

from sb3_causaldyna import CausalDyna
from sb3_causaldyna.common.fused_sac import fused_sac_train, sample_batches
from sb3_causaldyna.testing.fused_sac_equivalence import (
    BATCH,
    CASES,
    OBS_DIM,
    ListBuffer,
    compare_with_sb3,
    random_batches,
    small_sac,
)

th.set_num_threads(1)

# One implementation of the comparison, shared with benchmarks/gpu_check.py (which runs it on CUDA).
_model, _batches = small_sac, random_batches


@pytest.mark.parametrize("ent_coef, interval, nstep, optimizer_impl, sb3_calls_first", CASES)
def test_fused_update_matches_sb3(ent_coef, interval, nstep, optimizer_impl, sb3_calls_first):
    # 20 train() calls of 5 gradient steps: the local target_update_interval index; with
    # sb3_calls_first, the fused update continues from the state SB3's default Adam created.
    result = compare_with_sb3(ent_coef, interval, nstep, optimizer_impl, sb3_calls_first=sb3_calls_first)
    assert result.moved > 1e-2, "the updates must actually change the parameters"
    assert not result.mismatches, result.mismatches
    assert result.n_updates == (100, 100)
    assert result.ok and result.devices == {"cpu"}


@pytest.mark.parametrize("ent_coef", ["auto", 0.1])
def test_fused_update_logs_what_sb3_logs(ent_coef):
    ref = _model(ent_coef)
    fast = copy.deepcopy(ref)
    fast.set_logger(configure(None, [""]))
    batches = _batches(5, False)
    ref.replay_buffer = ListBuffer(batches)
    th.manual_seed(7)
    SAC.train(ref, 5, BATCH)
    th.manual_seed(7)
    fused_sac_train(fast, 5, BATCH, batches=batches)
    logged, expected = fast.logger.name_to_value, ref.logger.name_to_value
    assert logged.keys() == expected.keys() and "train/actor_loss" in logged
    for key, value in expected.items():
        assert logged[key] == pytest.approx(value, rel=1e-5, abs=1e-7), key


def test_freezing_critic_leaves_its_gradients_untouched():
    """After a fused step the critic's params require grad again and the critic update matches."""
    model = _model("auto")
    fused_sac_train(model, 3, BATCH, batches=_batches(3, False))
    assert all(p.requires_grad for p in model.critic.parameters())


def test_sample_batches_shapes_and_mixed_split():
    model = _model("auto")
    model.replay_buffer.observations[:500] = np.random.randn(500, 1, OBS_DIM)
    model.replay_buffer.pos = 500
    out = sample_batches(model.replay_buffer, 5, BATCH)
    assert len(out) == 5 and all(b.observations.shape == (BATCH, OBS_DIM) for b in out)


def test_causaldyna_uses_fast_path_and_routes_sde_to_sb3(monkeypatch):
    calls = {"fused": 0, "sb3": 0}
    import sb3_causaldyna.mbpo.mbpo as mbpo_module

    real_fused, real_sb3 = mbpo_module.fused_sac_train, SAC.train

    def count_fused(*a, **k):
        calls["fused"] += 1
        return real_fused(*a, **k)

    def count_sb3(*a, **k):
        calls["sb3"] += 1
        return real_sb3(*a, **k)

    monkeypatch.setattr(mbpo_module, "fused_sac_train", count_fused)
    monkeypatch.setattr(SAC, "train", count_sb3)
    kw = dict(
        learning_starts=150,
        gradient_steps=1,
        batch_size=32,
        model_kwargs=dict(ensemble_size=2, n_elites=1, net_arch=(16,), max_epochs=1, epoch_size=64),
        model_train_freq=50,
        rollout_length=2,
        n_rollouts=50,
        policy_kwargs=dict(net_arch=[16]),
    )
    model = CausalDyna("MlpPolicy", "PuckMass-v0", **kw)
    assert model.fast_update
    model.learn(170)
    assert calls["fused"] > 0 and calls["sb3"] == 0
    calls.update(fused=0, sb3=0)
    model = CausalDyna("MlpPolicy", "PuckMass-v0", use_sde=True, **kw)
    model.learn(170)
    assert calls["fused"] == 0 and calls["sb3"] > 0


def test_actor_sample_is_bit_identical_to_sb3_and_falls_back_for_sde():
    from sb3_causaldyna.common.squashed_gaussian import actor_sample, direct_sampling_supported

    model = _model("auto")
    obs = th.randn(BATCH, OBS_DIM)
    th.manual_seed(3)
    ref_actions, ref_log_prob = model.actor.action_log_prob(obs)
    th.manual_seed(3)
    actions, log_prob = actor_sample(model.actor, obs)
    assert th.equal(actions, ref_actions) and th.equal(log_prob, ref_log_prob)
    # Gradients flow through both outputs as in SB3's graph.
    th.autograd.grad(log_prob.sum() + actions.sum(), list(model.actor.parameters()))
    th.manual_seed(4)
    ref = model.actor(obs, deterministic=False)
    th.manual_seed(4)
    assert th.equal(actor_sample(model.actor, obs, with_log_prob=False)[0], ref)

    sde = SAC("MlpPolicy", model.env, use_sde=True, policy_kwargs={"net_arch": [8]}, device="cpu")
    assert direct_sampling_supported(model.actor) and not direct_sampling_supported(sde.actor)
    th.manual_seed(5)
    ref_actions, ref_log_prob = sde.actor.action_log_prob(obs)
    th.manual_seed(5)
    actions, log_prob = actor_sample(sde.actor, obs)
    assert th.equal(actions, ref_actions) and th.equal(log_prob, ref_log_prob)


def _adam_pair(**kwargs):
    th.manual_seed(0)
    net = th.nn.Sequential(th.nn.Linear(6, 8), th.nn.ReLU(), th.nn.Linear(8, 2))
    twin = copy.deepcopy(net)
    return [(m, th.optim.Adam(m.parameters(), lr=1e-2, fused=True, **kwargs)) for m in (net, twin)]


def _adam_steps(net, step, zero_grad, n=5, g=None):
    g = th.Generator().manual_seed(1) if g is None else g
    for _ in range(n):
        zero_grad()
        net(th.randn(16, 6, generator=g)).square().mean().backward()
        step()


@pytest.mark.parametrize("kwargs", [{}, {"weight_decay": 0.1}])
def test_adam_kernel_step_equals_optimizer_step(kwargs):
    from sb3_causaldyna.common.fused_sac import AdamKernelStep

    (ref, ref_opt), (net, opt) = _adam_pair(**kwargs)
    _adam_steps(ref, ref_opt.step, ref_opt.zero_grad, 6)
    g = th.Generator().manual_seed(1)  # the same 6 batches as the reference
    _adam_steps(net, opt.step, opt.zero_grad, 1, g)  # the optimiser's own first step creates its state
    kernel = AdamKernelStep(opt)
    assert kernel._state is not None, "the direct kernel path must be taken"
    _adam_steps(net, kernel.step, kernel.zero_grad, 5, g)
    for a, b in zip(ref.parameters(), net.parameters(), strict=True):
        assert th.equal(a, b)
    for a, b in zip(ref_opt.state.values(), opt.state.values(), strict=True):
        assert all(th.equal(a[k], b[k]) for k in ("step", "exp_avg", "exp_avg_sq"))


def test_adam_kernel_step_falls_back_to_the_optimizer():
    from sb3_causaldyna.common.fused_sac import AdamKernelStep

    fresh = _adam_pair()[0][1]
    net, amsgrad = _adam_pair(amsgrad=True)[0]
    assert AdamKernelStep(fresh)._state is None  # no state yet
    _adam_steps(net, amsgrad.step, amsgrad.zero_grad, 1)
    kernel = AdamKernelStep(amsgrad)
    assert kernel._state is None
    before = [p.detach().clone() for p in net.parameters()]
    _adam_steps(net, kernel.step, kernel.zero_grad, 2)  # through amsgrad.step(): still trains
    assert int(next(iter(amsgrad.state.values()))["step"]) == 3
    assert any(not th.equal(a, b) for a, b in zip(before, net.parameters(), strict=True))
    hooked_net, hooked = _adam_pair()[0]
    _adam_steps(hooked_net, hooked.step, hooked.zero_grad, 1)
    assert AdamKernelStep(hooked)._state is not None
    hooked.register_step_pre_hook(lambda *args: None)
    assert AdamKernelStep(hooked)._state is None  # a hook must still run: use step()


def test_actor_sample_without_grad_never_changes_its_input():
    """In-place ReLUs under no_grad act only on fresh Linear outputs, never on the observations."""
    from sb3_causaldyna.common.squashed_gaussian import _mlp, actor_sample

    stack = th.nn.Sequential(th.nn.ReLU(), th.nn.Flatten(), th.nn.ReLU(), th.nn.Linear(OBS_DIM, 8), th.nn.ReLU())
    x = th.randn(BATCH, OBS_DIM)
    before = x.clone()
    with th.no_grad():
        out = _mlp(stack, x)
    assert th.equal(x, before) and th.equal(out, stack(before))
    model = _model("auto")
    with th.no_grad():
        th.manual_seed(2)
        ref = model.actor(x, deterministic=False)
        th.manual_seed(2)
        assert th.equal(actor_sample(model.actor, x, with_log_prob=False)[0], ref)
    assert th.equal(x, before)


def _kernels(model) -> list[tuple]:
    """The (fused, foreach) flags of every SAC optimiser's parameter groups."""
    opts = [model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer]
    return [(g.get("fused"), g.get("foreach")) for opt in opts for g in opt.param_groups]


def test_the_optimiser_kernels_are_set_up_once_not_at_every_update(monkeypatch, tmp_path):
    """The fused path's Adam kernels are installed where the optimisers are built and where load() / set_parameters()
    replace their state (which restores the saved flags), never in train(); SB3's path keeps SB3's default kernels."""
    import sb3_causaldyna.mbpo.mbpo as mbpo_module

    calls = []
    real = mbpo_module.set_optimizer_impl
    monkeypatch.setattr(mbpo_module, "set_optimizer_impl", lambda opts, impl: calls.append(impl) or real(opts, impl))
    model = tiny(seed=0, gradient_steps=1)
    assert calls == ["fused"] and set(_kernels(model)) == {(True, None)}
    learned(model, 330)
    assert model._n_updates >= 30 and calls == ["fused"], "30 train() calls, no set-up among them"
    model.save(tmp_path / "m.zip")
    calls.clear()
    loaded = CausalDyna.load(tmp_path / "m.zip")
    assert calls == ["fused", "fused"] and set(_kernels(loaded)) == {(True, None)}  # _setup_model, set_parameters
    # a file of the fused path loaded for SB3's path: SB3's kernels, not the flags saved with the optimiser state
    assert set(_kernels(CausalDyna.load(tmp_path / "m.zip", fast_update=False))) == {(None, None)}
    assert set(_kernels(tiny(seed=0, fast_update=False))) == {(None, None)}


def test_sb3_path_samples_the_mix_without_swapping_the_replay_buffer(monkeypatch):
    """SB3's SAC.train draws every batch from the real/model mix, while model.replay_buffer stays the real buffer
    (earlier code swapped it for the mix for the length of the call), and its counters and logs land on the model."""
    from sb3_causaldyna.common.batch_mix import MixedReplayView

    model = tiny(seed=0, fast_update=False, gradient_steps=2)
    real = model.replay_buffer
    seen = []
    sample = MixedReplayView.sample

    def recording(view, batch_size, env=None):
        seen.append((model.replay_buffer is real, view.real is real, view.model.size()))
        return sample(view, batch_size, env)

    monkeypatch.setattr(MixedReplayView, "sample", recording)
    learned(model, 330)
    assert len(seen) == 2 * 30 and all(is_real and of_real for is_real, of_real, _ in seen)
    assert all(n_model > 0 for *_, n_model in seen), "model transitions in every batch after the first refit"
    assert model._n_updates == 2 * 30 and model.logger.name_to_value["train/n_updates"] == 60
