"""The hyperparameters of both front-ends, ``causaldyna-train`` (rl-zoo3) and ``causaldyna-experiment``.

The rl-zoo3 YAML files lie in this folder (``<algo>.yml``: env id -> entry; ``mujoco/`` for
``benchmarks/mbpo_mujoco.py``), and :mod:`~sb3_causaldyna.hyperparams.schema` holds the rules both
front-ends read them by; :mod:`~sb3_causaldyna.hyperparams.task_settings` gives the Python API the same
settings per registered task (``CausalDyna("PuckMass-v0")``).
"""
