"""``python -m hcg``: the command line. ``info ADDRESS`` describes a server; ``health ADDRESS``
asks its grpc.health.v1 status; ``render ADDRESS`` writes pictures of a few seeded scenes;
``collect ADDRESS --out DIR`` writes expert episodes to a dataset (resumable, and repairing);
``verify DIR`` checks its chunks against their checksums; ``export
DATASET --out FILE.hdf5`` writes one as HDF5 in robomimic's layout, ``--format lerobot --out
DIR`` as a LeRobot dataset (needs the export extra); ``train offline|online``, ``eval`` and
``story`` train and evaluate the HCG hierarchy (``hcg.train``, needs the train extra);
``eval-policy ADDRESS --policy module:factory`` scores any policy on the evaluation protocol
and ``protocol`` prints its version and digest; ``node start|stop`` makes a Ray cluster node
with its own server, and ``collect --ray``, ``train online --ray`` and ``eval --ray`` spread
the work over such a cluster (``hcg.distributed``, needs the ray extra)."""

# Only argument parsing lives in this package: one module per command group, each with an
# ``add_commands(sub)`` and command functions that parse and call into the domain packages.
# Those that need an optional extra (torch, h5py, ray) import their domain modules inside the
# command, so that `python -m hcg info` runs without the extras and `main` can name the extra
# a missing module belongs to; tests/test_import_cycles.py allows function-level ``hcg``
# imports here only.

from __future__ import annotations

import argparse
import sys

from hcg.cli import datasets, diagnose, evaluation, nodes, server, story, training
from hcg.client import HcgError

TRAIN_EXTRA = ("torch", "matplotlib", "tensorboard", "imageio", "imageio_ffmpeg", "PIL")
# A missing module -> the extra that installs it.
EXTRAS = {**{name: "train" for name in TRAIN_EXTRA}, "h5py": "export", "ray": "ray"}


def parser() -> argparse.ArgumentParser:
    """Every command and flag of ``python -m hcg`` (and the ``hcg`` console script)."""
    top = argparse.ArgumentParser(prog="python -m hcg", description=__doc__)
    sub = top.add_subparsers(dest="command", required=True)
    server.add_commands(sub)  # info, health, render
    datasets.add_commands(sub)  # collect, verify, export
    training.add_commands(sub)  # train offline|dagger|online|branch-critic|single-rl
    evaluation.add_commands(sub)  # eval, eval-policy, protocol
    diagnose.add_commands(sub)  # diagnose imitation-gap|label-fit|sampler-gap|latent-ceiling
    story.add_commands(sub)  # story
    nodes.add_commands(sub)  # node start|run|stop|status
    return top


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        args.func(args)
    except (HcgError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except ModuleNotFoundError as e:
        extra = EXTRAS.get(e.name or "")
        if extra is None:
            raise
        print(
            f"error: {e.name} is not installed; `{args.command}` needs the {extra} extra: "
            f"pip install -e 'client-py[{extra}]' (scripts/setup.sh installs it)",
            file=sys.stderr,
        )
        return 1
    return 0
