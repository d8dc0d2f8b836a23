"""Expert demonstrations: known-cost experts, path-to-steps conversion, dataset format, generation."""

from narrowpass.demos.convert import DemonstrationError, path_to_steps, replay
from narrowpass.demos.dataset import DatasetError, DemoDataset, Episode, load_dataset, load_datasets
from narrowpass.demos.expert import ExpertConfig, boltzmann_probabilities, expert_path
from narrowpass.demos.generate import GenerationSpec, generate

__all__ = ["DatasetError", "DemoDataset", "DemonstrationError", "Episode", "ExpertConfig",
           "GenerationSpec", "boltzmann_probabilities", "expert_path", "generate", "load_dataset", "load_datasets",
           "path_to_steps", "replay"]
