"""The evaluation protocol: scene sets and their seeds (``sets``), its name, version and digest
(``protocol``), statistics (``stats``), the latent plans' spread (``spread``), the policy
protocol every row acts through (``policy``), the episode runner (``runner``), the units a run
is cut into (``units``), the typed summaries (``summary``), what produced a result
(``provenance``), the Markdown report and files (``report``), the plots (``plots``), scoring
any policy (``api``: ``evaluate_policy``) and baseline policies (``baselines``).

This package imports no CLI; the agent reaches it as a ``Policy``."""

from hcg.eval.api import evaluate_policy

__all__ = ["evaluate_policy"]
