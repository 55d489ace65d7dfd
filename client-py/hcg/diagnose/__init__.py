"""Diagnostics of a trained run, behind ``python -m hcg diagnose <name>`` (the train extra):

- ``imitation_gap`` (``imitation-gap``): the policy given the expert's plan on validation
  scenes, its actions against the expert's labels from the states it reached, where its grasps
  closed, how often the expert's own grasp moves between states;
- ``label_fit`` (``label-fit``): the policy against the labels it was trained on, no server;
- ``sampler_gap`` (``sampler-gap``): the policy with its latent from each of several agent
  modes (``hcg.agent.modes``) on the same validation scenes, paired with a reference row;
- ``latent_ceiling`` (``latent-ceiling``): from branched env states, every latent the critic
  chooses among and the prior's mean played to the end: the oracle best of n, the critic's
  pick and its share of that ceiling.

Each reads a run folder (``trained``), never the test sets, and returns its numbers as a dict
(written as JSON) beside a printable table."""
