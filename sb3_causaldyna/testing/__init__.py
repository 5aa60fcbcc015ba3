"""Checks that tests and benchmarks run against the package, kept in it so that
``benchmarks/gpu_check.py`` runs them on a device machine from an installed copy.

- :mod:`~sb3_causaldyna.testing.devices`: what a model holds or produces off its device;
- :mod:`~sb3_causaldyna.testing.fused_sac_equivalence`: the fused SAC update against SB3's
  ``SAC.train`` from identical weights, batches and noise.

The algorithms never import this package.
"""
