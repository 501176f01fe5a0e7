"""HUGSIM closed-loop metrics (NC, DAC, TTC, COM, RC, HDScore), vectorized over frames."""

from mpa.metrics.episode import ScoringEpisode
from mpa.metrics.hugsim import METRICS, MetricResult, ScoreConfig, SubMetric, score_episode
from mpa.metrics.running import RunningScore

__all__ = ["METRICS", "MetricResult", "RunningScore", "ScoreConfig", "ScoringEpisode", "SubMetric", "score_episode"]
