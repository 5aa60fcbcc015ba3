"""The model env (a fitted model as a batched env) and the branched-rollout engine, without an algorithm."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_causaldyna.common.dynamics.model import DynamicsModel
from sb3_causaldyna.common.model_env import ModelEnv
from sb3_causaldyna.common.rollouts import branched_rollouts

# observation: [clock (-1 per step, truncation at 0), x, mass (constant), poison (constant)]
CONSTANT = np.array([False, False, True, True])
ACTIONS = spaces.Box(-2.0, 2.0, (1,), np.float32)


def model_env(**kwargs):
    model = DynamicsModel(4, 1, CONSTANT, learn_reward=False, n_members=2, n_elites=2, net_arch=(8,), clock_steps={0: -1.0})

    def reward(obs, action, next_obs):  # NaN where "poison" is set: the model env drops those transitions
        return th.where(obs[:, 3] > 0.5, th.nan, next_obs[:, 1])

    def terminated(obs, action, next_obs):  # heavy objects end their episode at once
        return next_obs[:, 2] > 0.5

    args = dict(reward_fn=reward, termination_fn=terminated, clocks={0: (-1.0, 0.0)})
    return ModelEnv(model.predictor(), ACTIONS, **{**args, **kwargs})


def test_model_env_step_drops_invalid_rows_and_marks_ends():
    env = model_env()
    obs = th.tensor([[10, 0, 1, 0], [1, 0, 0, 0], [10, 0, 0, 1], [10, 0, 0, 0]], dtype=th.float32)
    out = env.step(obs, th.zeros(4, 1))
    assert out.kept.tolist() == [True, True, False, True], "the poisoned row's reward is NaN: dropped"
    assert out.obs.shape == (3, 4) and out.next_obs.shape == (3, 4) and out.rewards.shape == (3,)
    assert th.equal(out.next_obs[:, 0], out.obs[:, 0] - 1), "the clock steps exactly"
    assert th.equal(out.next_obs[:, 2:], out.obs[:, 2:]), "constants are copied"
    assert out.terminated.tolist() == [True, False, False] and out.truncated.tolist() == [False, True, False]
    assert th.equal(env.env_actions(th.tensor([[-1.0], [0.0], [1.0]])), th.tensor([[-2.0], [0.0], [2.0]]))
    assert env.step(obs[[0, 1, 3]], th.zeros(3, 1)).kept is None, "all kept: no mask"
    with pytest.raises(ValueError, match="termination_fn returned shape \\(1,\\) for a batch of 3"):
        model_env(termination_fn=lambda o, a, n: n[:1, 0] > 0).step(obs[[0, 1, 3]], th.zeros(3, 1))
    with pytest.raises(ValueError, match="reward_fn=None: the dynamics model predicts no reward"):
        model_env(reward_fn=None)


def test_branched_rollouts_end_branches_where_they_terminate_truncate_or_fail():
    th.manual_seed(0)
    # branch: 0 terminates, 1 is truncated after 2 steps, 2 and 4 run all 4 steps, 3 is dropped, 5 terminates
    start = th.tensor([[10, 0, 1, 0], [2, 0, 0, 0], [10, 0, 0, 0], [10, 0, 0, 1], [10, 0, 0, 0], [2, 0, 1, 0]], dtype=th.float32)
    steps = []
    counts = branched_rollouts(
        model_env(), lambda s: th.zeros(s.shape[0], 1), start, 4, steps.append, n_counterfactual=2, chunk_size=4
    )
    branch = th.cat([s.branch for s in steps])
    per_branch = th.bincount(branch, minlength=6).tolist()
    assert per_branch == [1, 2, 4, 0, 4, 1]
    assert counts.transitions == 12 and counts.terminated == 2 and counts.truncated == 1
    assert counts.ended_early == 3 + 2 + 3, "steps not run after a branch ended (the dropped one does not count)"
    flags = th.cat([s.counterfactual for s in steps])
    assert th.equal(flags, branch < 2) and counts.counterfactual == 3
    # a branch's transitions are stored in step order: its clock falls by one each time
    clock = th.cat([s.step.obs[:, 0] for s in steps])
    for b in (1, 2, 4):
        assert th.equal(clock[branch == b], start[b, 0] - th.arange(per_branch[b], dtype=th.float32))
    terminated = th.cat([s.step.terminated for s in steps])
    assert sorted(branch[terminated].tolist()) == [0, 5]
