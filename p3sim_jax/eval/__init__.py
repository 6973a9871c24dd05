"""Offline evaluation: metrics, benchmark loaders, predictors and baselines, the runner.

Model-independent: anything with `predict(PredictorInput) -> Prediction` can be scored
(docs/interfaces.md, "Evaluation"). Submodules are imported on use so that the metrics can
be used alone (e.g. inside a training loop) without the loaders' dependencies.
"""

from p3sim_jax.eval.items import EvalItem, ItemError, Prediction, PredictorInput  # noqa: F401
