"""``python -m hcg export``: a dataset folder (``hcg.data.dataset``) as one HDF5 file in
robomimic's layout, which robomimic, its descendants (MimicGen, LIBERO, robosuite's tools) and
the converters to other formats read, and any HDF5 reader opens (``h5py``: the ``export``
extra)::

    data                        attrs: total (steps), env_args (JSON: env_name, type, env_kwargs),
                                       hcg_meta (JSON: the folder's meta.json
                                       less its "chunks" checksums)
    data/demo_0                 attrs: num_samples, scene_seed, termination, failure, replans,
                                       planning_time_s
    data/demo_0/obs/points      float32 (N, P, 4)  x, y, z in the current ee frame, mask
    data/demo_0/obs/joints      float32 (N, 9)
    data/demo_0/obs/remaining   uint32  (N,)
    data/demo_0/actions         float32 (N, 6)     the expert's action: the label to imitate
    data/demo_0/rewards         float32 (N,)
    data/demo_0/dones           uint8   (N,)       1 on the last step
    data/demo_0/executed_action, perturbed, expert_goal, expert_grasp, ee_from_plan,
        plan_length             the other per-step arrays of the folder, as they are stored
                                (robomimic reads them when named in its ``dataset_keys``)

``demo_i`` is the folder's i-th stored episode (its index order). Every array keeps its dtype
and values; only ``done`` becomes robomimic's uint8 ``dones``. The file is written under a
temporary name and renamed when complete.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from hcg.data.dataset import ExpertDataset
from hcg.envs.registration import ENV_ID

OBS = ("points", "joints", "remaining")
# The folder's arrays under robomimic's names.
RENAMED = {"expert_action": "actions", "reward": "rewards"}
EXTRA = (
    "executed_action",
    "perturbed",
    "expert_goal",
    "expert_grasp",
    "ee_from_plan",
    "plan_length",
)
ROBOMIMIC_GYM_ENV = 2  # robomimic's EnvType.GYM_TYPE
COMPRESSIONS = ("none", "gzip", "lzf")


def export_hdf5(root: str | Path, out: str | Path, compression: str = "none") -> dict:
    """Writes the dataset folder ``root`` to the HDF5 file ``out``; returns
    ``{"demos", "steps", "bytes"}``."""
    import h5py

    if compression not in COMPRESSIONS:
        raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
    dataset = ExpertDataset(root)
    if len(dataset) == 0:
        raise ValueError(f"{root}: no stored episodes to export")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    opts = {} if compression == "none" else {"compression": compression}
    total = 0
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for i, (entry, ep) in enumerate(zip(dataset.index, dataset.episodes(), strict=True)):
            demo = data.create_group(f"demo_{i}")
            n = int(entry["steps"])
            demo.attrs["num_samples"] = n
            for key in ("scene_seed", "termination", "failure", "replans", "planning_time_s"):
                demo.attrs[key] = entry[key]
            obs = demo.create_group("obs")
            for name in OBS:
                obs.create_dataset(name, data=ep[name], **opts)
            for name, renamed in RENAMED.items():
                demo.create_dataset(renamed, data=ep[name], **opts)
            demo.create_dataset("dones", data=ep["done"].astype("uint8"), **opts)
            for name in EXTRA:
                demo.create_dataset(name, data=ep[name], **opts)
            total += n
        data.attrs["total"] = total
        env_args = {
            "env_name": ENV_ID,
            "type": ROBOMIMIC_GYM_ENV,
            "env_kwargs": dataset.meta.get("options", {}),
        }
        data.attrs["env_args"] = json.dumps(env_args)
        # Less the chunk records: they describe the folder's files, and grow past what an
        # HDF5 attribute holds (64 kB) on a large dataset.
        meta = {k: v for k, v in dataset.meta.items() if k != "chunks"}
        data.attrs["hcg_meta"] = json.dumps(meta, sort_keys=True)
    os.replace(tmp, out)
    return {"demos": len(dataset), "steps": total, "bytes": out.stat().st_size}
