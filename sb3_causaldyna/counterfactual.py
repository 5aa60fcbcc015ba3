"""Where models saved by version 0.1 find :class:`~sb3_causaldyna.common.counterfactual.CounterfactualSpace`.

Their zip files pickled CausalDyna's resolved ``M`` under this module's name; it now lives in
:mod:`sb3_causaldyna.common.counterfactual`. Import it from there.
"""

from sb3_causaldyna.common.counterfactual import CounterfactualSpace

__all__ = ["CounterfactualSpace"]
