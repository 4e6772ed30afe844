"""SUMO closed-loop simulator client: an ego on real city streets plans its speed against a
predictor's forecasts of the vehicles it sees (the paper's closed-loop experiment).

The sim speaks to predictors only through :class:`FramePredictor`; see ``README.md``.
"""

from pop.sim.episode import EpisodeResult, run_episode
from pop.sim.protocol import (
    ConstantVelocityPredictor,
    FramePredictor,
    PredictedMode,
    PredictorFactory,
    SeenAgent,
    select_top_k,
)
from pop.sim.runner import ExperimentResult, markdown_table, run_experiment, write_results
from pop.sim.scenario import Scenario, make_scenario

__all__ = [
    "ConstantVelocityPredictor",
    "EpisodeResult",
    "ExperimentResult",
    "FramePredictor",
    "PredictedMode",
    "PredictorFactory",
    "Scenario",
    "SeenAgent",
    "make_scenario",
    "markdown_table",
    "run_episode",
    "run_experiment",
    "select_top_k",
    "write_results",
]
