"""A suite's training data, made once: demos generated (or resumed) and their features built.

``t2s reproduce`` and ``t2s sweep`` both start here; every run on the suite then reads the
same directory, so runs that differ in algorithm or seed learn from the very same demos.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from t2s.data.features import Encoders, TaskFeatures, build_features, open_features
from t2s.data.generate import DatasetSpec, GenerateRequest, generate


@dataclass(frozen=True)
class DataRecipe:
    """How a suite's demos are made (``t2s demos generate``'s settings)."""

    demos_per_task: int = 50
    seed: int = 0
    image_size: int = 128
    action_noise: float = 0.1  # DART demos; 0: plain expert demos
    workers: int = 2

    def default_dir(self, suite: str) -> Path:
        """``data/demos/<suite>``, or ``data/demos_action_noise<STD>/<suite>`` for DART demos."""
        return Path("data/demos" + (f"_action_noise{self.action_noise:g}" if self.action_noise else "")) / suite


def make_demos(suite: str, task_ids: list[int], recipe: DataRecipe, data: Path) -> None:
    """Generate what ``data`` lacks of the tasks' demos (resuming, or extending, what is there)."""
    spec = DatasetSpec(image_size=recipe.image_size, seed=recipe.seed, action_noise=recipe.action_noise)
    generate(GenerateRequest(suite, task_ids, recipe.demos_per_task, data, spec, workers=recipe.workers))


def make_features(data: Path, views: int = 0) -> list[TaskFeatures]:
    """Build what the demos' feature cache lacks (with ``views`` augmented views of every
    frame: ``train.feature_views``); every demo file's features."""
    return [open_features(path) for path, _ in build_features(data, encoders=Encoders(views=views))]


def prepare_suite(suite: str, task_ids: list[int], recipe: DataRecipe, data: Path,
                  views: int = 0) -> list[TaskFeatures]:
    """Demos, then features: all a run on these tasks reads."""
    make_demos(suite, task_ids, recipe, data)
    return make_features(data, views)
