"""Short seeded runs of CausalDyna and MBPO whose every parameter and buffer is pinned.

Each run is small but goes through a code path of the model-based side: the first fit (to
convergence) and warm refits, counterfactual rollouts (PuckMass' clock, TriFinger's normalised
observations, a plain env with explicit property indices and a learned reward head), MBPO's
rollout-length schedule, its FIFO model buffer and the default ``N_f``, a termination function,
two envs, the fused SAC update and SB3's own (``fast_update=False``) on the real/model batch mix,
``precision="bfloat16"``, and save / load / continue.

:func:`fingerprint` reduces a trained model to hashes of every policy, optimiser and ensemble
tensor, the real and the model buffer's contents, the model statistics (exact, as ``float.hex``)
and the random generators' states. ``tests/make_pinned_fixture.py`` wrote them with the code the
runs were pinned on; ``tests/test_behaviour_pinned.py`` checks that the code gives them again, bit
for bit. Exact float results hold on one platform only (:func:`platform_key`): ``behaviour.json`` holds
those of the platform the code was pinned on, ``behaviour-<platform>.json`` those of another platform,
recorded there (``make_pinned_fixture.py --add-platform``) with a commit that gives ``behaviour.json``'s
values on its platform; ``compare_pinned_code.py`` checks such a file against the pinned commit's own code.
"""

from __future__ import annotations

import hashlib
import json
import platform
import re
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_causaldyna import MBPO, CausalDyna
from sb3_causaldyna.experiments.records import machine_description
from sb3_causaldyna_envs import Choice

FIXTURE_DIR = Path(__file__).parent / "fixtures" / "pinned"
FIXTURE = FIXTURE_DIR / "behaviour.json"

TINY = dict(
    learning_starts=300,
    gradient_steps=1,
    batch_size=64,
    # prefit_baseline: the fixture was recorded when the pre-fit baseline was the default (it is now False,
    # c96fb18): pinned explicitly, so the recorded values stay the reference.
    model_kwargs=dict(
        ensemble_size=3,
        n_elites=2,
        net_arch=(32, 32),
        max_epochs=3,
        epoch_size=512,
        first_fit_max_epochs=20,
        prefit_baseline=True,
    ),
    model_train_freq=100,
    rollout_length=4,
    n_rollouts=200,
    policy_kwargs=dict(net_arch=[32, 32]),
)


def platform_key() -> dict[str, str]:
    """What an exact comparison needs to be meaningful: float results depend on the libraries and the CPU's kernels.

    The CPU model is part of it: with the same torch, numpy and ``AVX512`` kernels, an AMD EPYC and an Intel Xeon
    give different float results from the first SAC update (MKL and oneDNN choose their kernels by CPU, and
    ``MKL_CBWR`` does not make them agree).
    """
    machine = machine_description()
    return {
        "torch": th.__version__,
        "numpy": np.__version__,
        "cpu_capability": machine["cpu_capability"],
        "machine": platform.machine(),
        "cpu_model": machine["cpu_model"],
    }


def fixtures() -> dict[Path, dict[str, Any]]:
    """Every fixture file (:data:`FIXTURE` and the other platforms' ``behaviour-*.json``) with its content."""
    paths = [FIXTURE, *sorted(FIXTURE_DIR.glob("behaviour-*.json"))]
    return {path: json.loads(path.read_text()) for path in paths if path.is_file()}


def fixture_for(key: dict[str, str]) -> tuple[Path, dict[str, Any]] | None:
    """The fixture file recorded on platform ``key`` and its content, or ``None`` if that platform is not pinned."""
    return next(((path, fixture) for path, fixture in fixtures().items() if fixture["platform"] == key), None)


def platform_fixture_path(key: dict[str, str]) -> Path:
    """Where :func:`fixtures` looks for the values of platform ``key`` other than :data:`FIXTURE`'s."""
    slug = re.sub(r"[^a-z0-9]+", "-", f"{key['cpu_model']} {key['cpu_capability']} torch {key['torch']}".lower()).strip("-")
    return FIXTURE_DIR / f"behaviour-{slug}.json"


def differences(expected: dict, got: dict, prefix: str = "") -> list[str]:
    """Every leaf of two nested fingerprints that differs, as ``key.path: pinned A, now B``."""
    out = []
    for key in sorted(set(expected) | set(got)):
        a, b = expected.get(key, "<missing>"), got.get(key, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: pinned {a!r}, now {b!r}")
    return out


def _digest(t: Any) -> str:
    if isinstance(t, th.Tensor):
        t = t.detach().cpu().contiguous()
        if t.dtype == th.bfloat16:
            t = t.view(th.int16)
        data, shape, dtype = t.numpy().tobytes(), tuple(t.shape), str(t.dtype)
    else:
        a = np.ascontiguousarray(np.asarray(t))
        data, shape, dtype = a.tobytes(), a.shape, str(a.dtype)
    return hashlib.sha256(f"{dtype}{shape}".encode() + data).hexdigest()[:20]


def _state_digests(state: dict) -> dict[str, str]:
    return {k: _digest(v) for k, v in state.items()}


def _optimizer_digests(opt: th.optim.Optimizer | None) -> dict[str, str]:
    if opt is None:
        return {}
    out = {}
    for i, st in opt.state_dict()["state"].items():
        for k, v in st.items():
            out[f"{i}.{k}"] = _digest(v) if isinstance(v, th.Tensor) else repr(v)
    return out


def _exact(value: Any) -> Any:
    if isinstance(value, (float, np.floating)):
        return float(value).hex()
    if isinstance(value, (int, np.integer)):
        return int(value)
    return repr(value)


def fingerprint(model: Any) -> dict[str, Any]:
    """Hashes of everything a seeded run determines (see the module docstring)."""
    rb = model.replay_buffer
    n_real = rb.buffer_size if rb.full else rb.pos
    real = {
        name: _digest(getattr(rb, name)[:n_real])
        for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
    }
    mb = model.model_buffer
    n_model = mb.size()
    fields = ("observations", "next_observations", "actions", "rewards", "dones", "counterfactual")
    # the model buffer's rows in storage order, one transition per row
    model_rows = {name: _digest(getattr(mb, name)[:n_model].reshape(n_model, -1)) for name in fields}
    stats = {k: _exact(v) for k, v in sorted(model.model_stats.items()) if k != "fit_seconds"}
    return {
        "policy": _state_digests(model.policy.state_dict()),
        "actor_optimizer": _optimizer_digests(model.actor.optimizer),
        "critic_optimizer": _optimizer_digests(model.critic.optimizer),
        "ent_coef_optimizer": _optimizer_digests(model.ent_coef_optimizer),
        "log_ent_coef": _digest(model.log_ent_coef) if model.log_ent_coef is not None else None,
        "dynamics_model": _state_digests(model.dynamics_model.state_dict()),
        "model_optimizer": _optimizer_digests(model.model_optimizer),
        "replay_buffer": {"size": int(n_real), **real},
        "model_buffer": {"size": int(n_model), **model_rows},
        "model_stats": stats,
        "counters": {
            "num_timesteps": int(model.num_timesteps),
            "n_updates": int(model._n_updates),
            "n_model_fits": int(model.n_model_fits),
            "n_rollouts": int(model.n_rollouts),
            "rollout_length": int(model.current_rollout_length),
        },
        "torch_rng": _digest(th.random.get_rng_state()),
        "model_rng": repr(model._model_rng.bit_generator.state),
    }


class PlainEnv(gym.Env):
    """A 1-D point whose step size is scaled by an observed constant (index 1); no layout, no reward function."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.s = np.array([self.np_random.uniform(-1, 1), self.np_random.uniform(0.5, 1.0)], dtype=np.float32)
        return self.s.copy(), {}

    def step(self, action):
        self.t += 1
        self.s[0] += 0.1 * float(action[0]) * self.s[1]
        return self.s.copy(), -abs(float(self.s[0])), False, self.t >= 20, {}


def puck_near_wall(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """A termination function for PuckMass (which has none): the puck within 0.3 of a wall."""
    return (next_obs[:, 1:3].abs() > 0.7).any(1)


def _learn(model: Any, steps: int, reset: bool = True) -> Any:
    model.set_logger(configure(None, []))
    model.learn(steps, reset_num_timesteps=reset)
    return model


def causaldyna_puck() -> Any:
    """CausalDyna on PuckMass-v0: first fit, one warm refit, counterfactual branches, PuckMass' clock."""
    # An env object, not the id: the pinned runs hold the constructor's defaults, not the task's settings.
    return _learn(CausalDyna("MlpPolicy", gym.make("PuckMass-v0"), seed=1, counterfactual_ratio=0.25, **TINY), 450)


def causaldyna_puck_resumed() -> Any:
    """:func:`causaldyna_puck` saved, loaded with its replay buffer, reseeded and trained 150 more steps."""
    model = trained("causaldyna_puck")
    with tempfile.TemporaryDirectory() as tmp:
        model.save(Path(tmp) / "model.zip")
        model.save_replay_buffer(Path(tmp) / "buffer.pkl")
        loaded = CausalDyna.load(Path(tmp) / "model.zip", env=gym.make("PuckMass-v0"))
        loaded.load_replay_buffer(Path(tmp) / "buffer.pkl")
    loaded.set_random_seed(5)
    return _learn(loaded, 150, reset=False)


def mbpo_puck() -> Any:
    """MBPO on PuckMass-v0 with its own settings: rollout-length schedule, default N_f, a FIFO model
    buffer of two refits, MBPO's early-stopping rule and one-pass epochs."""
    kwargs = {**TINY, "rollout_length": [0, 1, 2, 3], "n_rollouts": None, "model_retain_refits": 2}
    kwargs["model_kwargs"] = {**TINY["model_kwargs"], "prefit_baseline": False, "epoch_size": None}
    return _learn(MBPO("MlpPolicy", gym.make("PuckMass-v0"), seed=2, **kwargs), 450)


def causaldyna_unbalanced_sb3_update() -> Any:
    """CausalDyna on two PuckMassUnbalanced-v0 envs, SB3's own SAC update on the batch mix, and a termination function."""
    env = make_vec_env("PuckMassUnbalanced-v0", n_envs=2, seed=0)
    model = CausalDyna(
        "MlpPolicy", env, seed=3, counterfactual_ratio=0.667, fast_update=False, termination_fn=puck_near_wall, **TINY
    )
    return _learn(model, 450)


def causaldyna_pushing() -> Any:
    """CausalDyna on PushingMass-v0 (normalised observations, TriFinger's clock and reward)."""
    env = make_vec_env("PushingMass-v0", n_envs=1, seed=0)
    kwargs = {**TINY, "rollout_length": 3, "n_rollouts": 100}
    return _learn(CausalDyna("MlpPolicy", env, seed=4, counterfactual_ratio=0.5, **kwargs), 420)


def causaldyna_plain_env_bf16() -> Any:
    """CausalDyna on an env without metadata: explicit property indices and M, the learned reward head, bfloat16."""
    model = CausalDyna(
        "MlpPolicy",
        PlainEnv(),
        seed=5,
        property_indices={"gain": 1},
        counterfactual_space={"gain": Choice((2.0, 3.0))},
        counterfactual_ratio=0.5,
        precision="bfloat16",
        **TINY,
    )
    return _learn(model, 420)


RUNS: dict[str, Callable[[], Any]] = {
    "causaldyna_puck": causaldyna_puck,
    "causaldyna_puck_resumed": causaldyna_puck_resumed,
    "mbpo_puck": mbpo_puck,
    "causaldyna_unbalanced_sb3_update": causaldyna_unbalanced_sb3_update,
    "causaldyna_pushing": causaldyna_pushing,
    "causaldyna_plain_env_bf16": causaldyna_plain_env_bf16,
}

#: Saved models of the pinned code: later code must load them into the right class.
SAVED_MODELS = {"causaldyna": FIXTURE_DIR / "causaldyna_puckmass.zip", "mbpo": FIXTURE_DIR / "mbpo_puckmass.zip"}

#: The class each saved model is loaded with, and the run it was saved from.
SAVED_CLASSES = {"causaldyna": CausalDyna, "mbpo": MBPO}
SAVED_FROM = {"causaldyna": "causaldyna_puck", "mbpo": "mbpo_puck"}


def probe_observations() -> np.ndarray:
    """Observations the saved models' deterministic actions are recorded on."""
    env = gym.make("PuckMass-v0")
    return np.stack([env.reset(seed=s)[0] for s in range(8)])


def loaded_fingerprint(kind: str) -> dict[str, Any]:
    """What loading saved model ``kind`` gives: its class, parameters and actions on fixed
    observations, and the fingerprint after 300 more (reseeded) steps."""
    model = SAVED_CLASSES[kind].load(SAVED_MODELS[kind], env=gym.make("PuckMass-v0"))
    actions, _ = model.predict(probe_observations(), deterministic=True)
    after_load = {
        "class": type(model).__name__,
        "policy": _state_digests(model.policy.state_dict()),
        "dynamics_model": _state_digests(model.dynamics_model.state_dict()),
        "actions": [float(a).hex() for a in np.asarray(actions, dtype=np.float64).ravel()],
    }
    model.set_random_seed(9)
    _learn(model, 300, reset=False)
    return {"after_load": after_load, "continued": fingerprint(model)}


_TRAINED: dict[str, tuple[Any, dict[str, Any]]] = {}


def _train(name: str) -> tuple[Any, dict[str, Any]]:
    if name not in _TRAINED:
        th.set_num_threads(1)
        model = RUNS[name]()
        # right after training: the global torch generator is part of the fingerprint
        _TRAINED[name] = model, fingerprint(model)
    return _TRAINED[name]


def trained(name: str) -> Any:
    """The model of run ``name`` (trained once per process)."""
    return _train(name)[0]


def run(name: str) -> dict[str, Any]:
    """The fingerprint of run ``name``, taken right after its training."""
    return _train(name)[1]
