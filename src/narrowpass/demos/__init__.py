"""Expert demonstrations: the dataset format (:mod:`~narrowpass.demos.dataset`), their generation
(:mod:`~narrowpass.demos.generate`, parallel and resumable) and the Minari export. The expert and the
path-to-steps conversion are in :mod:`narrowpass.experts`."""

from narrowpass.demos.dataset import DatasetError, DemoDataset, Episode, load_collection, load_dataset, load_datasets
from narrowpass.demos.generate import GenerationSpec, generate

__all__ = ["DatasetError", "DemoDataset", "Episode", "GenerationSpec", "generate", "load_collection", "load_dataset",
           "load_datasets"]
