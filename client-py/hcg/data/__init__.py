"""Datasets of expert episodes on disk (see ``hcg.data.dataset`` for the format)."""

from hcg.data.dataset import ExpertDataset, ExpertDatasetWriter

__all__ = ["ExpertDataset", "ExpertDatasetWriter"]
