"""`ers predict`: the fitted sets and the intent model applied to logs, in world coordinates.

`Predictor` (load from SETS and INTENT, `predict(states, neighbours)` vectorised over agents)
is the planner's entry point; `predict_frames` streams the `predictions` table of every agent
and lattice step of frames, log by log; `write_mcap` draws them for Foxglove. See
docs/predict.md.
"""

from pipelines.predict.predictor import Predictor, Tubes, by_step, corners, latest_steps
from pipelines.predict.stream import Chunk, check_table, predict_frames

__all__ = ["Chunk", "Predictor", "Tubes", "by_step", "check_table", "corners", "latest_steps",
           "predict_frames"]
