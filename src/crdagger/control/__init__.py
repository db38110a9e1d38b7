"""Pure-numpy control: the admittance law, its limits and fault handling, command buffers and
the look-ahead delta of paper eq. 3. No MuJoCo here: the same code drives a real robot."""

from crdagger.control.admittance import AdmittanceConfig, AdmittanceController
from crdagger.control.buffer import TimedPoseBuffer, lookahead_delta

__all__ = ["AdmittanceConfig", "AdmittanceController", "TimedPoseBuffer", "lookahead_delta"]
