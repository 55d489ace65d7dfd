"""The evaluation protocol: scene sets and their seeds (``sets``), statistics (``stats``), the
latent plans' spread (``spread``), the policy protocol every row acts through (``policy``), the
episode runner (``runner``), the units a run is cut into (``units``), the typed summaries
(``summary``), the Markdown report and files (``report``) and the plots (``plots``).

This package imports no CLI; the agent reaches it as a ``Policy``."""
