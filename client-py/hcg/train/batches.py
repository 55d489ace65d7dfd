"""Expert steps in memory for training: every step of a dataset folder as torch tensors, plans
resampled to a fixed number of poses, what the state encoders sample from each cloud (computed
once, ``with_groups``), and train/validation splits by episode (steps of one episode never land
on both sides; an episode's steps stay contiguous and in order)."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hcg.data import ExpertDataset
from hcg.models.losses import pose6_to_matrix
from hcg.models.plan_encoder import resample_episode_plans
from hcg.models.pointnet2 import pack_groups, sample_groups
from hcg.models.policies import target_only_points
from hcg.models.sizes import PointNet2Config

PLAN_FIELDS = ("ee_from_plan", "plan_length")  # gathered from a batch's plan steps
# The replanning step's state, for the sampler (it proposes latents where the agent replans).
PLAN_STATE = {
    "plan_points": "points",
    "plan_joints": "joints",
    "plan_remaining": "remaining",
    "plan_groups": "groups",
}


@dataclass
class ExpertSteps:
    """Stacked expert steps. ``ee_from_plan`` (N, K, 4, 4) holds up to K plan poses per step,
    identity-padded past ``plan_length``."""

    points: torch.Tensor  # (N, P, 4) float32
    joints: torch.Tensor  # (N, 9)
    remaining: torch.Tensor  # (N,) int64
    action: torch.Tensor  # (N, 6) the expert's action
    executed: torch.Tensor  # (N, 6) the action the hand was commanded on this step
    goal: torch.Tensor  # (N, 6) the expert's grasp pose from the current hand
    grasp: torch.Tensor  # (N,) float32, 1 where the expert grasps on this step
    steps_to_go: torch.Tensor  # (N,) float32, the expert's plan steps left before the grasp
    ee_from_plan: torch.Tensor  # (N, K, 4, 4)
    plan_length: torch.Tensor  # (N,) int64
    episode: torch.Tensor  # (N,) int64, index into the dataset's episodes
    step: torch.Tensor  # (N,) int64, the step's index within its episode
    # (N, G) int16, packed ``sample_groups`` of each cloud (see ``with_groups``), or None.
    groups: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.points.shape[0]

    def fields(self) -> list[str]:
        return [k for k in self.__dataclass_fields__ if getattr(self, k) is not None]

    def subset(self, idx: torch.Tensor) -> ExpertSteps:
        return ExpertSteps(**{k: getattr(self, k)[idx] for k in self.fields()})

    def batch(
        self, idx: torch.Tensor, device: torch.device, plan_idx: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """The steps ``idx``; ``ee_from_plan`` and ``plan_length`` (what the plan encoder reads)
        and ``plan_points``, ``plan_joints``, ``plan_remaining`` (the state there) come from the
        steps ``plan_idx`` (by default the same ones)."""
        src = idx if plan_idx is None else plan_idx
        out = {
            k: getattr(self, k)[src if k in PLAN_FIELDS else idx].to(device) for k in self.fields()
        }
        for key, name in PLAN_STATE.items():
            if name in out:
                out[key] = (
                    out[name] if plan_idx is None else getattr(self, name)[plan_idx].to(device)
                )
        out["latent_from_ee"] = self.hand_motion(src, idx).to(device)
        return out

    def hand_motion(self, start: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """The hand's pose at steps ``idx`` in the hand frame of the same episode's steps
        ``start`` (<= idx): the commanded actions of steps start .. idx - 1 composed, as the
        agent composes its own between replans -> (B, 4, 4)."""
        out = torch.eye(4).expand(len(idx), 4, 4).clone()
        lag = idx - start
        for j in range(int(lag.max()) if len(idx) else 0):
            moving = j < lag
            step = pose6_to_matrix(self.executed[torch.minimum(start + j, idx)])
            out = torch.where(moving[:, None, None], out @ step, out)
        return out

    def earlier(self, idx: torch.Tensor, max_lag: int, generator: torch.Generator) -> torch.Tensor:
        """For each step in ``idx`` the same episode's step 0..``max_lag`` steps before it
        (uniformly, never before the episode's start)."""
        lag = torch.randint(max_lag + 1, idx.shape, generator=generator)
        return idx - torch.minimum(lag, self.step[idx])


GRASP_LABELS = ("expert", "hindsight")


def load_expert_steps(
    roots: str | Path | list, plan_steps: int, grasp_labels: str = "expert"
) -> ExpertSteps:
    """Every stored step of the dataset(s) at ``roots`` (one folder or a list: expert data and
    DAgger rounds alike), episodes numbered across them, each folder's in scene-seed order.
    Raises ValueError on an empty one.
    ``grasp``: the expert grasps on the step, or with ``grasp_labels="hindsight"`` closing
    there succeeds (``closure_success``, where the data holds it)."""
    if grasp_labels not in GRASP_LABELS:
        raise ValueError(f"grasp_labels {grasp_labels!r}: choose from {GRASP_LABELS}")
    roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ExpertSteps.__dataclass_fields__ if k != "groups"
    }
    i = 0
    for root in roots:
        dataset = ExpertDataset(root)
        if len(dataset) == 0:
            raise ValueError(f"{root}: no stored expert episodes (collect some first)")
        # In scene-seed order: a resumed collection stores its episodes in another order than
        # an uninterrupted one (or a DAgger round's waves), and training must not see that.
        for ep in sorted(dataset.episodes(), key=lambda e: int(e["scene_seed"])):
            _append_episode(parts, ep, i, plan_steps, grasp_labels == "hindsight")
            i += 1
    return ExpertSteps(**{k: torch.from_numpy(np.concatenate(v)) for k, v in parts.items()})


def _append_episode(parts: dict, ep: dict, i: int, plan_steps: int, hindsight: bool) -> None:
    n = ep["points"].shape[0]
    plans, lengths = resample_episode_plans(ep, plan_steps)
    parts["points"].append(ep["points"].astype(np.float32))
    parts["joints"].append(ep["joints"].astype(np.float32))
    parts["remaining"].append(ep["remaining"].astype(np.int64))
    parts["action"].append(ep["expert_action"].astype(np.float32))
    parts["executed"].append(ep["executed_action"].astype(np.float32))
    parts["goal"].append(ep["expert_goal"].astype(np.float32))
    grasp = ep["closure_success"] if hindsight and "closure_success" in ep else ep["expert_grasp"]
    parts["grasp"].append(grasp.astype(np.float32))
    parts["steps_to_go"].append(ep["plan_length"].astype(np.float32))
    parts["ee_from_plan"].append(plans)
    parts["plan_length"].append(lengths)
    parts["episode"].append(np.full(n, i, np.int64))
    parts["step"].append(np.arange(n, dtype=np.int64))


def with_groups(
    steps: ExpertSteps,
    encoder: PointNet2Config,
    target_only: bool = False,
    chunk: int = 256,
    cache: str | Path | None = None,
) -> ExpertSteps:
    """``steps`` with ``groups``: what a state encoder of ``encoder`` samples from each stored
    cloud (of its target points alone, for the single-object policy), so training reads it
    instead of sampling every batch anew. The same indices the forward pass would pick.

    ``cache``: a folder keeping each chunk's groups under a digest of its clouds and of what
    is sampled (``encoder``, ``target_only``), so a later load of the same steps (the next
    phase, each DAgger round's fine-tune over all data so far) reads them instead of sampling
    again: about 2 s per 1000 cpu-small clouds on one core."""
    packed = []
    for part in steps.points.split(chunk):
        path = None
        if cache is not None:
            key = hashlib.sha256(repr((encoder, target_only, tuple(part.shape))).encode())
            key.update(part.numpy().tobytes())
            path = Path(cache) / f"{key.hexdigest()[:32]}.pt"
            if path.exists():
                packed.append(torch.load(path, weights_only=True))
                continue
        cloud = target_only_points(part) if target_only else part
        packed.append(pack_groups(sample_groups(encoder, cloud[..., :3])))
        if path is not None:
            save_quietly(packed[-1], path)
    return ExpertSteps(
        **{**{k: getattr(steps, k) for k in steps.fields()}, "groups": torch.cat(packed)}
    )


def save_quietly(tensor: torch.Tensor, path: Path) -> None:
    """Writes a cache entry whole or not at all (a temporary file renamed into place)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    torch.save(tensor.clone(), tmp)
    os.replace(tmp, path)


def split_episodes(
    steps: ExpertSteps, val_fraction: float, seed: int
) -> tuple[ExpertSteps, ExpertSteps | None]:
    """(train, validation) by whole episodes; validation is None when it would be empty or
    would take every episode."""
    episodes = torch.unique(steps.episode)
    n_val = int(round(val_fraction * len(episodes)))
    if n_val == 0 or n_val >= len(episodes):
        return steps, None
    g = torch.Generator().manual_seed(seed)
    val_eps = episodes[torch.randperm(len(episodes), generator=g)[:n_val]]
    is_val = torch.isin(steps.episode, val_eps)
    return steps.subset(torch.nonzero(~is_val).squeeze(1)), steps.subset(
        torch.nonzero(is_val).squeeze(1)
    )
