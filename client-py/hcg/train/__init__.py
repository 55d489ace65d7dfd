"""Training and evaluating the HCG hierarchy against a server (needs the train extra: torch,
matplotlib, tensorboard): ``config`` (presets and files), ``data`` (expert steps in memory),
``networks`` (every network of a run in one file), ``offline`` and ``online`` training,
``agent`` (acting in each evaluated mode), ``evaluate`` (the test protocol), ``plots``
(pictures) and ``commands`` (the ``python -m hcg train|eval|story`` command lines)."""
