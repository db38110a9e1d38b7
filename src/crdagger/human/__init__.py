"""The simulated corrector and the correction modes (delta, take-over, whole-episode)."""

from crdagger.human.corrector import MODES, Cue, HumanConfig, Intent, SimulatedHuman

__all__ = ["MODES", "Cue", "HumanConfig", "Intent", "SimulatedHuman"]
