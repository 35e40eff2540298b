"""The haptic master HAL: one interface (:class:`HapticMaster`, :class:`HapticSample`), four
backends - the Sigma.7 (``forcedimension-core``, imported lazily), a scripted simulated master,
replay of a recording, a master on another machine over UDP - and ``open_master(kind, ...)``.
See docs/haptic.md.
"""

from hal.haptic.base import (
    DEFAULT_MAX_FORCE_N, DEFAULT_MAX_GRIPPER_FORCE_N, ForceRecord, HapticMaster, HapticSample,
    HapticUnavailable,
)
from hal.haptic.factory import KINDS, make_master, open_master
from hal.haptic.replay import HapticRecorder, RecordingMaster, ReplayMaster, load_recording
from hal.haptic.scripted import (
    Buttons, Clutch, Gripper, Hold, OperatorInput, Presence, Reach, ScriptedMaster,
)
from hal.haptic.sigma7 import Sigma7Master
from hal.haptic.udp import UdpHapticMaster, UdpHapticSender

__all__ = [
    "DEFAULT_MAX_FORCE_N", "DEFAULT_MAX_GRIPPER_FORCE_N", "ForceRecord", "HapticMaster",
    "HapticSample", "HapticUnavailable", "KINDS", "make_master", "open_master",
    "HapticRecorder", "RecordingMaster", "ReplayMaster", "load_recording", "Buttons", "Clutch",
    "Gripper", "Hold", "OperatorInput", "Presence", "Reach", "ScriptedMaster", "Sigma7Master",
    "UdpHapticMaster", "UdpHapticSender",
]
