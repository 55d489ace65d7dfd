"""Sizes of the HCG networks, as plain frozen dataclasses (no torch, so that a run's config can
name them without loading it): ``PointNet2Config`` with its ``SetAbstractionConfig`` levels
(one PointNet++ state encoder) and ``HCGConfig`` (every network; presets ``paper`` and
``cpu_small``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SetAbstractionConfig:
    """One set-abstraction level: ``npoint`` centres, neighbours within ``radius_m`` (at most
    ``nsample``), and the widths of its shared MLP."""

    npoint: int
    radius_m: float
    nsample: int
    widths: tuple[int, ...]


@dataclass(frozen=True)
class PointNet2Config:
    """A PointNet++ encoder: the set-abstraction levels, the global level's MLP widths (over all
    remaining centres, then max-pooled), and the fully connected layer to ``feature_dim``."""

    levels: tuple[SetAbstractionConfig, ...]
    global_widths: tuple[int, ...]
    feature_dim: int
    norm_groups: int = 16

    @classmethod
    def paper(cls) -> PointNet2Config:
        """The method's sizes: 512/256/128 centres, radii 0.1/0.2/0.4 m, 64 neighbours, global
        layer to 512, then a 1024-d feature."""
        return cls(
            levels=(
                SetAbstractionConfig(512, 0.1, 64, (32, 32, 64)),
                SetAbstractionConfig(256, 0.2, 64, (64, 64, 128)),
                SetAbstractionConfig(128, 0.4, 64, (128, 128, 256)),
            ),
            global_widths=(256, 512),
            feature_dim=1024,
            norm_groups=16,
        )

    @classmethod
    def cpu_small(cls) -> PointNet2Config:
        """Two narrow levels (64 then 16 centres, 16 neighbours) for 512-point clouds: about a
        fifth of the three-level cost on a CPU, for tests and the 2-core pipeline."""
        return cls(
            levels=(
                SetAbstractionConfig(64, 0.1, 16, (16, 32)),
                SetAbstractionConfig(16, 0.25, 16, (32, 64)),
            ),
            global_widths=(128, 256),
            feature_dim=256,
            norm_groups=8,
        )


def grouping_levels(
    config: PointNet2Config, num_points: int | None = None
) -> tuple[tuple[int, float, int], ...]:
    """The pool option ``grouping`` that makes the server send, with every observation, the
    groups ``hcg.models.pointnet2.sample_groups(config, xyz)`` computes (``pack_groups``
    layout, uint16): one ``(npoint, radius_m, nsample)`` per level. With ``num_points``, each
    ``npoint`` is capped at the level's input size as ``sample_groups`` caps it (the server
    refuses an npoint past it), e.g.
    ``make_vec(address, 8, num_points=512, grouping=grouping_levels(config, 512))``."""
    levels, n = [], num_points
    for level in config.levels:
        npoint = level.npoint if n is None else min(level.npoint, n)
        levels.append((npoint, float(level.radius_m), level.nsample))
        n = npoint
    return tuple(levels)


@dataclass(frozen=True)
class HCGConfig:
    """Sizes of every HCG network. ``num_points`` is the cloud size the preset is meant for (the
    env's ``num_points``); the networks accept any P. Hidden sizes are per-layer widths."""

    encoder: PointNet2Config
    num_points: int
    horizon: int = 50
    num_joints: int = 9
    z_dim: int = 64
    latent_dim: int = 2
    # Points of the cloud the plan encoder moves along the plan (evenly spaced picks; None: all).
    # It sees one cloud per plan step, so this sets most of its cost.
    plan_points: int | None = None
    plan_local_widths: tuple[int, ...] = (64, 128, 256)
    plan_global_widths: tuple[int, ...] = (64, 128, 256)
    plan_hidden: tuple[int, ...] = (256, 256)
    policy_hidden: tuple[int, ...] = (512, 256)
    sampler_hidden: tuple[int, ...] = (256, 256)
    critic_hidden: tuple[int, ...] = (256, 256)
    classifier_hidden: tuple[int, ...] = (256, 256)
    # Do the acting networks (policies, sampler) see the remaining time? Off by default: expert
    # demonstrations end within ~15 of the 50 steps, so a learned episode still going at step 20
    # would feed them a time they never saw. The critic and option classifier always see it (the
    # value of a state depends on the time left).
    policy_time: bool = False
    # Does the plan encoder's head also read each plan pose itself (``plan_pose_features``)?
    # Without them the poses reach z only through the moved clouds, each max-pooled, and at
    # cpu_small's 64 plan points a trained policy's turn toward the grasp came out nearly
    # unrelated to its expert's (docs/reports/diagnostics.md#plan-latent).
    plan_poses: bool = False
    # Does the plan-conditioned policy read how the hand moved since its latent was chosen
    # (``hand_motion_features``)? The latent is held up to ``replan_every`` - 1 steps and
    # describes the plan in the hand frame of the step it was chosen at; without this the
    # policy has to infer from the cloud alone how far along that plan it already is.
    policy_odometry: bool = False
    # Does the sampler draw from a learned prior p(c | s) = N(m(s), diag s(s)^2) instead of
    # N(0, I) for every state? A head on the (detached) state features is fitted to where the
    # posterior puts the expert plans' encodings for that state; the ELBO is unchanged (a
    # departure from the paper's sampler, for drawing only).
    sampler_learned_prior: bool = False
    # With a learned prior, does its fit to the posterior also train the sampler's state
    # encoder? Off, the prior head reads detached features and learns only where the features
    # the ELBO and L_traj shaped put the plans; on, the features also learn to tell from the
    # state where the expert's plan lies (the encoder is shared as in a conditional VAE; the
    # posterior itself stays held fixed in the fit). Tried (docs/experiments/cpu-small.md#run-x):
    # it cost both the hierarchy and the plan-conditioned policy on validation, so it stays off.
    sampler_prior_grad: bool = False

    @classmethod
    def paper(cls) -> HCGConfig:
        """The method's sizes: 4096-point clouds, PointNet++ 512/256/128 centres to a 1024-d
        feature, z 64-d, a 2-d sampler latent, critic hidden 256; the plan encoder moves 1024 of
        the points along the plan (all 4096 at 25 plan steps and batch 64 would hold tens of GB of
        activations)."""
        return cls(encoder=PointNet2Config.paper(), num_points=4096, plan_points=1024)

    @classmethod
    def cpu_small(cls) -> HCGConfig:
        """Narrow networks for 512-point clouds, fast enough for CPU tests and smoke runs; the
        plan encoder reads its plan poses and the policy its hand motion
        (docs/experiments/cpu-small.md#run-k)."""
        return cls(
            encoder=PointNet2Config.cpu_small(),
            num_points=512,
            plan_points=64,
            plan_local_widths=(16, 32, 64),
            plan_global_widths=(16, 32, 64),
            plan_hidden=(64,),
            policy_hidden=(128,),
            sampler_hidden=(64,),
            critic_hidden=(64, 64),
            classifier_hidden=(64,),
            plan_poses=True,
            policy_odometry=True,
        )

    @classmethod
    def preset(cls, name: str) -> HCGConfig:
        """``"paper"`` or ``"cpu_small"``."""
        presets = {"paper": cls.paper, "cpu_small": cls.cpu_small}
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(presets)}")
        return presets[name]()
