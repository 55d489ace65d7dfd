"""The option classifier G(s): when to hand over to the single-object policy."""

from __future__ import annotations

import torch
from torch import nn

from hcg.models.encoder import StateEncoder
from hcg.models.layers import mlp
from hcg.models.observation import Observation
from hcg.models.sizes import HCGConfig


class OptionClassifier(nn.Module):
    """G(s): the logit (B,) of switching to the single-object policy."""

    def __init__(self, config: HCGConfig):
        super().__init__()
        self.config = config
        self.encoder = StateEncoder(config)
        self.head = mlp(self.encoder.feature_dim, config.classifier_hidden, 1)

    def forward(self, obs: Observation) -> torch.Tensor:
        return self.head(self.encoder(obs)).squeeze(-1)
