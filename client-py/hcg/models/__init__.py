"""Torch networks and losses of the HCG method (plain torch, CPU or GPU), one module per network:

- ``sizes``: their sizes (``HCGConfig``, ``PointNet2Config``; presets ``cpu_small`` and
  ``paper``), plain dataclasses without torch;
- ``networks``: every network of a run in one object (``Networks``), its ``models.pt`` and
  the training checkpoints;
- ``observation``: ``Observation``, the batch of points, joints, remaining time and PointNet++
  groups every network reads;
- ``pointnet2``: the PointNet++ building blocks; ``encoder``: the ``StateEncoder`` each
  network owns;
- ``plan_encoder`` (plan -> z), ``policies`` (the plan-conditioned and single-object policies,
  ``PolicyOutput``), ``sampler`` (the conditional VAE plan sampler), ``critic`` (twin Q(s, z)),
  ``option`` (the option classifier G(s));
- ``layers``: pieces they share; ``losses``: the losses and targets.

Poses (actions, goals) are (B, 6): translation (m) and rotation vector (rad) in the current
``ee`` frame. Import from the modules themselves; this package re-exports nothing, so that
``hcg.models.sizes`` loads without torch (``hcg.config`` names its presets). The rest of
``hcg`` outside ``models``, ``train``, ``agent``, ``eval`` and ``diagnose`` does not import
torch.
"""
