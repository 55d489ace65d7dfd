"""Datasets of expert episodes on disk (see ``hcg.data.dataset`` for the format, and
``hcg.data.integrity`` for the checksums that find a damaged chunk)."""

from hcg.data.dataset import ExpertDataset, ExpertDatasetWriter
from hcg.data.integrity import DatasetCorruptError

__all__ = ["DatasetCorruptError", "ExpertDataset", "ExpertDatasetWriter"]
