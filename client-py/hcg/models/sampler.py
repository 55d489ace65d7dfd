"""The plan sampler: a conditional VAE over plan latents, whose decoder proposes plans z for a
state from a low-dimensional c drawn from its prior."""

from __future__ import annotations

import torch
from torch import nn

from hcg.models.encoder import StateEncoder
from hcg.models.layers import broadcast_feature, mlp
from hcg.models.observation import Observation
from hcg.models.sizes import HCGConfig


class PlanSampler(nn.Module):
    """Conditional VAE over latent plans: posterior q(c | s, z) with a ``latent_dim``-d c, and
    decoder z = D(s, c). ``sample`` draws c from the prior to propose plans for a state: N(0, I),
    or with ``sampler_learned_prior`` a Gaussian p(c | s) of its own head."""

    def __init__(self, config: HCGConfig):
        super().__init__()
        self.config = config
        self.encoder = StateEncoder(config, use_time=config.policy_time)
        f = self.encoder.feature_dim
        self.posterior = mlp(f + config.z_dim, config.sampler_hidden, 2 * config.latent_dim)
        self.decoder = mlp(f + config.latent_dim, config.sampler_hidden, config.z_dim)
        self.prior = (
            mlp(f, config.sampler_hidden, 2 * config.latent_dim)
            if config.sampler_learned_prior
            else None
        )

    def encode_state(self, obs: Observation) -> torch.Tensor:
        return self.encoder(obs)

    def posterior_params(
        self, state: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, logvar) of q(c | s, z), each (B, latent_dim); logvar clamped to [-10, 10]."""
        mu, logvar = self.posterior(torch.cat([state, z], dim=-1)).chunk(2, dim=-1)
        return mu, logvar.clamp(-10.0, 10.0)

    def prior_params(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, logvar) of the prior p(c | s), each (B, latent_dim): zeros for N(0, I), else
        the prior head's, logvar clamped to [-10, 10]."""
        if self.prior is None:
            zero = state.new_zeros(state.shape[0], self.config.latent_dim)
            return zero, zero
        mean, logvar = self.prior(state).chunk(2, dim=-1)
        return mean, logvar.clamp(-10.0, 10.0)

    def decode(self, state: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """State features (B, F) and latents (B, ..., latent_dim) -> z (B, ..., z_dim)."""
        return self.decoder(torch.cat([broadcast_feature(state, c), c], dim=-1))

    def forward(
        self, obs: Observation, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reconstructs z through a reparameterised c: (recon_z, mu, logvar)."""
        return self.reconstruct(obs, z)[:3]

    def reconstruct(
        self, obs: Observation, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
        """``forward`` with the learned prior beside it, what ``vae_loss`` takes: (recon_z, mu,
        logvar, (prior_mean, prior_logvar)), the last None for N(0, I)."""
        s = self.encode_state(obs)
        mu, logvar = self.posterior_params(s, z)
        c = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        # By default the prior head reads the state features without moving them: it only
        # follows the posterior (``vae_loss``), and the encoder learns from the ELBO and L_traj
        # as before; ``sampler_prior_grad`` lets the fit train the encoder too.
        features = s if self.config.sampler_prior_grad else s.detach()
        prior = None if self.prior is None else self.prior_params(features)
        return self.decode(s, c), mu, logvar, prior

    def sample(
        self,
        obs: Observation,
        n: int,
        generator: torch.Generator | None = None,
        scale: float = 1.0,
    ) -> torch.Tensor:
        """``n`` plan latents per state from the prior: (B, n, z_dim)."""
        state = self.encode_state(obs)
        return self.sample_from_state(state, n, generator, scale)

    def sample_from_state(
        self,
        state: torch.Tensor,
        n: int,
        generator: torch.Generator | None = None,
        scale: float = 1.0,
    ) -> torch.Tensor:
        """``n`` plan latents per encoded state (B, F), c = m + scale * s * eps with the prior's
        mean m and deviation s (0 and 1 for N(0, I)): (B, n, z_dim). ``scale`` 1 is the prior
        the sampler was trained against; below 1 the draws stay nearer its mean, where the
        encoder put the expert's plans (``online.latent_scale``)."""
        shape = (state.shape[0], n, self.config.latent_dim)
        eps = torch.randn(shape, generator=generator, dtype=state.dtype, device=state.device)
        if self.prior is None:
            return self.decode(state, eps * scale)
        mean, logvar = self.prior_params(state)
        return self.decode(state, mean[:, None] + eps * (0.5 * logvar).exp()[:, None] * scale)

    def decode_prior_mean(self, state: torch.Tensor) -> torch.Tensor:
        """The plan at the prior's mean for each encoded state: (B, z_dim)."""
        return self.decode(state, self.prior_params(state)[0])
