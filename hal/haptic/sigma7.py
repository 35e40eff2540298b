"""The Force Dimension Sigma.7 through ``forcedimension-core`` (imported only when opened).

Why lazily: the bindings load the proprietary SDK (``libdrd.so``) at import and raise
ImportError without it, and the cart PC, CI and the simulator must all import ``hal.haptic``
without the SDK. ``open()`` turns a missing package, a missing SDK or a missing device into a
:class:`~hal.haptic.base.HapticUnavailable` that says what to install.

How it drives the device (``shared/reference/ecosystem.md`` §1.2, the DRD "regulation" mode):
``drd.open()`` (or ``drd.openID(index)``), ``drd.autoInit()`` only when asked (it MOVES the
device), ``drd.start()`` - the SDK's own high-rate thread, which holds the last force between
our calls - then ``drd.regulatePos/Rot/Grip(False)`` so the handle moves freely, gravity
compensation on, the SDK's own force limits set to ours as a second layer. ``read()`` takes the
pose from the DRD buffer (``drd.getPositionAndOrientation``: returns immediately), the gripper
angle (``dhd.getGripperAngleDeg``) and the button mask (``dhd.getButtonMask``). ``set_force``
calls ``drd.setForceAndTorqueAndGripperForce`` (zero torque: the wrist stays free).
``close()`` zeroes the force, then ``drd.stop()`` and ``drd.close()``.

Units: the SDK speaks metres and N; positions become mm here. Rotation matrix -> quaternion
[w, x, y, z]. Gripper: ``|angle|`` in degrees mapped linearly from ``gripper_range_deg``
(closed, open) onto 0..1, clipped. ``operator_present`` and ``clutch`` are bits of the button
mask chosen by ``presence_button`` (the handle's user button, held while operating) and
``clutch_button`` (a foot pedal wired to the controller's input, or None for no clutch):
set them to the cart's wiring.
"""

from __future__ import annotations

import ctypes
import math
import time
from types import ModuleType
from typing import Any

import numpy as np
import structlog

from controllers.kinematics import matrix_to_quaternion
from hal.haptic.base import (
    DEFAULT_MAX_FORCE_N, DEFAULT_MAX_GRIPPER_FORCE_N, Clock, FloatArray, HapticMaster,
    HapticSample, HapticUnavailable,
)

__all__ = ["Sigma7Master", "INSTALL_HINT"]

log = structlog.get_logger("hal.haptic.sigma7")

INSTALL_HINT = (
    "pip install forcedimension-core==1.0.0 (Python < 3.13) and install the Force Dimension SDK "
    "(libdrd.so, >= 3.16) from forcedimension.com: set FDSDK to its folder or copy "
    "lib/release/lin-*/libdrd.so* to /usr/local/lib, and install the SDK's udev rule for USB "
    "access; see docs/haptic.md"
)
_ZERO3 = (0.0, 0.0, 0.0)


def _import_sdk() -> tuple[ModuleType, ModuleType]:
    try:
        from forcedimension_core import dhd, drd  # type: ignore[import-not-found]
    except (ImportError, OSError) as exc:      # no package, or the package found no libdrd
        raise HapticUnavailable(
            f"the Sigma.7 backend needs the Force Dimension SDK and its Python bindings, "
            f"which are not usable here ({type(exc).__name__}: {exc}). {INSTALL_HINT}. "
            f"Without a device use the 'scripted', 'replay' or 'udp' haptic master.") from exc
    return dhd, drd


def _sdk_fn(dhd: ModuleType, name: str) -> Any:
    """``dhd.name`` or, in the bindings' newer layout, ``dhd.expert.name`` (None if neither)."""
    fn = getattr(dhd, name, None)
    if fn is None:
        fn = getattr(getattr(dhd, "expert", None), name, None)
    return fn


class Sigma7Master(HapticMaster):
    """A Sigma.7 on this machine's USB. ``device_index``: which device (SDK enumeration order;
    None = the first available). ``auto_init``: run ``drd.autoInit()`` when the device is not
    initialised - it moves the handle through its workspace, so only with the workspace clear
    and a person at the device; without it, an uninitialised device is refused.
    """

    kind = "sigma7"

    def __init__(self, *, device_index: int | None = None, auto_init: bool = False,
                 gravity_compensation: bool = True, presence_button: int = 0,
                 clutch_button: int | None = 1,
                 gripper_range_deg: tuple[float, float] = (0.0, 30.0),
                 name: str = "sigma7", max_force_n: float = DEFAULT_MAX_FORCE_N,
                 max_gripper_force_n: float = DEFAULT_MAX_GRIPPER_FORCE_N,
                 clock: Clock = time.monotonic) -> None:
        super().__init__(name=name, max_force_n=max_force_n,
                         max_gripper_force_n=max_gripper_force_n, clock=clock)
        for what, bit in (("presence_button", presence_button), ("clutch_button", clutch_button)):
            if bit is not None and not 0 <= int(bit) < 32:
                raise ValueError(f"{what} must be a button index 0..31, not {bit!r}")
        lo, hi = (float(v) for v in gripper_range_deg)
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            raise ValueError(f"gripper_range_deg must be (closed, open) with open > closed: "
                             f"{gripper_range_deg!r}")
        self.device_index = device_index
        self.auto_init = bool(auto_init)
        self.gravity_compensation = bool(gravity_compensation)
        self.presence_mask = 1 << int(presence_button)
        self.clutch_mask = 0 if clutch_button is None else 1 << int(clutch_button)
        self.gripper_range_deg = (lo, hi)
        self.device_info: dict[str, Any] = {}
        self._dhd: ModuleType | None = None
        self._drd: ModuleType | None = None
        self._id = -1
        self._p = [0.0, 0.0, 0.0]
        self._o = [0.0, 0.0, 0.0]
        self._r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        self._angle = ctypes.c_double()

    # -- open / close ----------------------------------------------------------------------

    def _error(self) -> str:
        try:
            assert self._dhd is not None
            return str(self._dhd.errorGetLastStr())
        except Exception:                       # the error text is a courtesy, never fatal
            return "no error text from the SDK"

    def _check(self, rc: int, what: str) -> None:
        if rc is not None and rc < 0:
            raise HapticUnavailable(f"Sigma.7: {what} failed: {self._error()}")

    def _open(self) -> None:
        dhd, drd = _import_sdk()
        self._dhd, self._drd = dhd, drd
        dev = drd.open() if self.device_index is None else drd.openID(int(self.device_index))
        if dev is None or dev < 0:
            raise HapticUnavailable(
                f"no Force Dimension device found ({self._error()}): check the USB cable, the "
                f"controller's power, the SDK's udev rule (permission on /dev/bus/usb), and that "
                f"no other program holds the device")
        self._id = int(dev)
        try:
            self._configure()
        except BaseException:
            drd.close(self._id)
            self._id = -1
            raise

    def _configure(self) -> None:
        dhd, drd, dev = self._dhd, self._drd, self._id
        assert dhd is not None and drd is not None
        for key, fn in (("system_name", "getSystemName"), ("serial", "getSerialNumber")):
            try:
                self.device_info[key] = getattr(dhd, fn)(dev)
            except Exception:
                self.device_info[key] = None
        if not drd.isInitialized(dev):
            if not self.auto_init:
                raise HapticUnavailable(
                    "Sigma.7 is not initialised; initialisation MOVES the handle through its "
                    "workspace: clear it, stand at the device, then open with auto_init=True "
                    "(tools/haptic-udp --auto-init, or [haptic] auto_init = true)")
            log.warning("haptic.sigma7.auto_init", device=self.device_info)
            self._check(drd.autoInit(dev), "drd.autoInit")
        self._check(drd.start(dev), "drd.start")
        for fn in ("regulatePos", "regulateRot", "regulateGrip"):
            self._check(getattr(drd, fn)(False, dev), f"drd.{fn}(False)")
        self._check(dhd.setGravityCompensation(self.gravity_compensation, dev),
                    "dhd.setGravityCompensation")
        for name, value in (("setMaxForce", self.max_force_n),
                            ("setMaxGripperForce", self.max_gripper_force_n)):
            fn = _sdk_fn(dhd, name)
            if fn is not None:
                self._check(fn(value, dev), f"dhd.{name}")
        self._check(drd.setForceAndTorqueAndGripperForce(_ZERO3, _ZERO3, 0.0, dev),
                    "drd.setForceAndTorqueAndGripperForce")
        log.info("haptic.sigma7.open", id=dev, device=self.device_info,
                 max_force_n=self.max_force_n)

    def _close(self) -> None:
        drd = self._drd
        if drd is None or self._id < 0:
            return
        try:
            drd.stop(self._id)
        finally:
            drd.close(self._id)
            self._id = -1

    # -- read / force ----------------------------------------------------------------------

    def _read(self) -> HapticSample:
        dhd, drd, dev = self._dhd, self._drd, self._id
        assert dhd is not None and drd is not None
        now = self.clock()
        try:
            rc = drd.getPositionAndOrientation(self._p, self._o, self._r, dev)
            rc_g = dhd.getGripperAngleDeg(self._angle, dev)
            mask = int(dhd.getButtonMask(dev))
        except Exception as exc:               # a binding error reads as a device error
            return self._device_error(now, f"{type(exc).__name__}: {exc}")
        if rc < 0 or rc_g < 0:
            return self._device_error(now, self._error())
        try:
            position = np.array(self._p, dtype=float) * 1000.0
            rotation = matrix_to_quaternion(np.array(self._r, dtype=float))
            lo, hi = self.gripper_range_deg
            gripper = min(1.0, max(0.0, (abs(float(self._angle.value)) - lo) / (hi - lo)))
            return HapticSample(now, position, rotation, gripper, mask,
                                bool(mask & self.presence_mask), bool(mask & self.clutch_mask),
                                True)
        except ValueError as exc:              # non-finite numbers from the device
            return self._device_error(now, str(exc))

    def _device_error(self, now: float, detail: str) -> HapticSample:
        self.counts["read_errors"] += 1
        if self.counts["read_errors"] in (1, 10, 100) or self.counts["read_errors"] % 1000 == 0:
            log.warning("haptic.sigma7.read_failed", error=detail,
                        count=self.counts["read_errors"])
        return HapticSample.invalid(now, "device_error")

    def _apply_force(self, force_n: FloatArray, gripper_force_n: float) -> None:
        drd = self._drd
        assert drd is not None
        rc = drd.setForceAndTorqueAndGripperForce(tuple(force_n.tolist()), _ZERO3,
                                                  float(gripper_force_n), self._id)
        if rc is not None and rc < 0:
            self.counts["force_errors"] += 1
            if self.counts["force_errors"] == 1:
                log.warning("haptic.sigma7.force_failed", error=self._error())

    def status(self) -> dict[str, Any]:
        st = super().status()
        st["device"] = dict(self.device_info)
        return st
