"""Torch networks and losses of the HCG method (plain torch, CPU or GPU).

``hcg.models.pointnet2`` owns the PointNet++ building blocks, ``hcg.models.hcg`` the networks
and their ``HCGConfig`` (presets ``cpu_small`` and ``paper``), ``hcg.models.losses`` the losses.
This subpackage needs torch; the rest of ``hcg`` does not import it.
"""

from hcg.models.hcg import (
    HCGConfig,
    OptionClassifier,
    PlanConditionedPolicy,
    PlanCritic,
    PlanEncoder,
    PlanSampler,
    PolicyOutput,
    SingleObjectPolicy,
    StateEncoder,
    plan_pose_features,
    points_in_plan_frames,
    target_only_points,
)
from hcg.models.losses import (
    PANDA_GRIPPER_POINTS_M,
    critic_target,
    discounted_final_reward,
    option_loss,
    panda_gripper_points,
    pose6_to_matrix,
    pose_loss,
    rotation_loss,
    rotvec_to_matrix,
    vae_loss,
)
from hcg.models.pointnet2 import (
    PointNet2Config,
    PointNet2Encoder,
    SetAbstractionConfig,
    ball_query,
    farthest_point_sample,
    pack_groups,
    sample_groups,
    unpack_groups,
)

__all__ = [
    "PANDA_GRIPPER_POINTS_M",
    "HCGConfig",
    "OptionClassifier",
    "PlanConditionedPolicy",
    "PlanCritic",
    "PlanEncoder",
    "PlanSampler",
    "PointNet2Config",
    "PointNet2Encoder",
    "PolicyOutput",
    "SetAbstractionConfig",
    "SingleObjectPolicy",
    "StateEncoder",
    "ball_query",
    "critic_target",
    "discounted_final_reward",
    "farthest_point_sample",
    "option_loss",
    "pack_groups",
    "panda_gripper_points",
    "pose6_to_matrix",
    "plan_pose_features",
    "points_in_plan_frames",
    "pose_loss",
    "rotation_loss",
    "rotvec_to_matrix",
    "sample_groups",
    "target_only_points",
    "unpack_groups",
    "vae_loss",
]
