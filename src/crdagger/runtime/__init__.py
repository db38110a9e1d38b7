"""The closed loop: policy references -> admittance controller (500 Hz) -> simulated robot."""

from crdagger.runtime.episode import EpisodeRecording, RuntimeConfig, run_episode

__all__ = ["EpisodeRecording", "RuntimeConfig", "run_episode"]
