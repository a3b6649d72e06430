"""Offline datasets: generation (``collect``), the HDF5 file (``storage``), and sampling (``TaskData``)."""

from tcmrl.data.collect import PROFILES, CollectConfig, collect, dataset_path, make_config, merge_shards
from tcmrl.data.sampler import TaskData
from tcmrl.data.storage import Dataset, load, save

__all__ = ["PROFILES", "CollectConfig", "Dataset", "TaskData", "collect", "dataset_path", "load",
           "make_config", "merge_shards", "save"]
