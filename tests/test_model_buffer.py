"""The model buffer (an SB3 buffer of device tensors, a FIFO ring) and the real/model batch mix."""

import numpy as np
import pytest
import torch as th
from conftest import tiny
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer

from sb3_causaldyna.common.batch_mix import MixedReplayView
from sb3_causaldyna.common.model_buffer import ModelReplayBuffer


def box(n):
    return spaces.Box(-np.inf, np.inf, (n,), np.float32)


def test_model_replay_buffer_is_a_fifo_ring_and_resizes_keeping_the_newest():
    buf = ModelReplayBuffer(5, box(1), box(1), "cpu")

    def add(values):
        x = th.tensor(values, dtype=th.float32)[:, None]
        n = x.shape[0]
        return buf.extend(x, x, x, x[:, 0], th.zeros(n), th.zeros(n, dtype=th.bool))

    assert add([1, 2, 3]) == 3 and buf.size() == 3
    assert add([4, 5, 6, 7]) == 4 and buf.size() == 5
    assert buf.observations[:, 0].tolist() == [6, 7, 3, 4, 5]
    assert add(list(range(10, 17))) == 5 and sorted(buf.observations[:, 0].tolist()) == [12, 13, 14, 15, 16]
    buf.reset()
    add([1, 2, 3, 4, 5, 6, 7])
    buf.resize(3)
    assert buf.size() == 3 and buf.observations[:, 0].tolist() == [5, 6, 7]
    buf.resize(6)
    assert buf.size() == 3 and buf.observations[:3, 0].tolist() == [5, 6, 7] and not buf.full
    add([8, 9, 10])
    assert buf.size() == 6 and buf.full and buf.observations[:, 0].tolist() == [5, 6, 7, 8, 9, 10]
    assert set(buf.sample(64).observations[:, 0].tolist()) <= {5.0, 6.0, 7.0, 8.0, 9.0, 10.0}


def test_model_replay_buffer_answers_as_an_sb3_buffer():
    buf = ModelReplayBuffer(8, box(3), spaces.Box(-1, 1, (2,), np.float32), "cpu")
    assert isinstance(buf, BaseBuffer) and buf.buffer_size == 8 and buf.n_envs == 1 and buf.size() == 0
    obs = np.arange(12, dtype=np.float32).reshape(4, 3)
    # add(): SB3's signature (infos accepted), numpy rows welcome; extend(): whole slices, flags optional
    buf.add(obs, obs + 1, np.ones((4, 2), np.float32), np.arange(4, dtype=np.float32), np.array([0, 0, 1, 0]), [{}] * 4)
    buf.extend(th.as_tensor(obs), th.as_tensor(obs), th.zeros(4, 2), th.zeros(4), th.zeros(4), th.ones(4, dtype=th.bool))
    assert buf.size() == 8 and buf.full and buf.pos == 0
    assert buf.counterfactual.tolist() == [False] * 4 + [True] * 4
    assert buf.dones[:4, 0].tolist() == [0, 0, 1, 0] and buf.rewards[:4, 0].tolist() == [0, 1, 2, 3]
    batch = buf.sample(32)
    assert batch.observations.shape == (32, 3) and batch.actions.shape == (32, 2)
    assert batch.rewards.shape == (32, 1) and batch.dones.shape == (32, 1) and batch.discounts is None
    # the fields of a sample come from one row: rows 0-3 have next = obs + 1 and reward = obs[0] / 3, rows 4-7 next = obs, reward 0
    step = batch.next_observations - batch.observations
    first = step[:, 0] == 1
    assert th.equal(step, first[:, None].float().expand(-1, 3))
    assert th.equal(batch.rewards[:, 0], th.where(first, batch.observations[:, 0] / 3, 0.0))
    buf.reset()
    assert buf.size() == 0 and not buf.full
    with pytest.raises(ValueError, match="flat Box observation space"):
        ModelReplayBuffer(4, spaces.Box(0, 1, (2, 2)), box(1))


@pytest.mark.parametrize("real_ratio", [0.2, 0.5, 1.0])
def test_batches_mix_real_and_model_data_at_real_ratio(real_ratio):
    model = tiny()
    real = model.replay_buffer
    for _ in range(50):
        o = np.zeros((1, 8), dtype=np.float32)
        real.add(o, o, np.zeros((1, 2), np.float32), np.zeros(1), np.zeros(1), [{}])
    mbuf = ModelReplayBuffer(100, box(8), box(2), "cpu")
    ones = th.ones(100, 8)
    mbuf.extend(ones, ones, th.ones(100, 2), th.ones(100), th.zeros(100))
    view = MixedReplayView(real, mbuf, real_ratio, 0.99)
    batch = view.sample(200)
    from_model = (batch.observations[:, 0] == 1).sum().item()
    assert from_model == 200 - round(real_ratio * 200)
    assert batch.observations.shape == (200, 8) and batch.rewards.shape == (200, 1)
    # several batches at once: each keeps the split, real rows first
    batches = view.sample_batches(5, 40)
    assert len(batches) == 5
    for b in batches:
        is_model = b.observations[:, 0] == 1
        assert int(is_model.sum()) == 40 - round(real_ratio * 40) and not bool(is_model[: round(real_ratio * 40)].any())
    mbuf.reset()
    assert (view.sample(64).observations == 0).all(), "with an empty model buffer, batches are real data only"
    assert view.buffer_size == real.buffer_size, "everything else is the real buffer's"
