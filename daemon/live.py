"""The live Foxglove WebSocket server (127.0.0.1 only): a decimated view for a viewer.

Fed by the recorder thread with every cycle message; every ``every``-th one is published:

* ``/control/cycle``  the message itself (JSON, ``daemon.telemetry_schema``), for plots;
* ``/tip/measured`` and ``/tip/commanded``  ``foxglove.PoseInFrame`` in frame ``task``;
* ``/robot/backbone``  ``foxglove.SceneUpdate``: the nominal model's backbone at the measured
  motor positions (what the controllers believe the robot looks like) as a line strip.

Remote viewers reach it through an SSH tunnel; it never binds another interface.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import PoseInFrameChannel, SceneUpdateChannel
from foxglove.messages import (Color, LinePrimitive, LinePrimitiveLineType, Point3, Pose,
                               PoseInFrame, Quaternion, SceneEntity, SceneUpdate, Vector3)

from controllers.kinematics import RobotGeometry, backbone, counts_to_joints
from daemon.telemetry_schema import CYCLE_SCHEMA, CYCLE_TOPIC

FRAME = "task"
BACKBONE_POINTS = 8          # per segment: enough for a smooth arc on screen, cheap at 25 Hz
HOST = "127.0.0.1"


def _pose(pose: dict[str, Any]) -> Pose:
    (x, y, z), (w, qx, qy, qz) = pose["position"], pose["quaternion"]
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=w))


class LiveView:
    def __init__(self, port: int, every: int, geometry: RobotGeometry,
                 counts_per_unit: Sequence[float], kinematic_index: Sequence[int]) -> None:
        self._every = every
        self._seen = 0
        self._geometry = geometry
        self._cpu = list(counts_per_unit)
        self._kin = list(kinematic_index)       # where the 6 kinematic axes sit in ``position``
        self._last_counts: list[int] | None = None
        ctx = self._context = foxglove.Context()    # kept: channels die with their context
        self._server = foxglove.start_server(name="desectd", host=HOST, port=port, context=ctx)
        self.url = f"ws://{HOST}:{self._server.port}"
        self._cycle = foxglove.Channel(CYCLE_TOPIC, schema=CYCLE_SCHEMA, context=ctx)
        self._measured = PoseInFrameChannel("/tip/measured", context=ctx)
        self._commanded = PoseInFrameChannel("/tip/commanded", context=ctx)
        self._backbone = SceneUpdateChannel("/robot/backbone", context=ctx)

    def publish(self, msg: dict[str, Any]) -> None:
        """Recorder thread: every cycle message; the decimated ones go out."""
        self._seen += 1
        if self._seen % self._every:
            return
        self._cycle.log(msg)
        for channel, key in ((self._measured, "measured"), (self._commanded, "commanded")):
            if msg.get(key) is not None:
                channel.log(PoseInFrame(frame_id=FRAME, pose=_pose(msg[key])))
        counts = [msg["position"][i] for i in self._kin]
        if counts == self._last_counts:             # the robot is still: the shape too
            return
        self._last_counts = counts
        points = backbone(counts_to_joints(np.asarray(counts, float), self._geometry, self._cpu),
                          self._geometry, n=BACKBONE_POINTS)
        line = LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=1.5,
                             color=Color(r=0.2, g=0.6, b=1.0, a=1.0),
                             points=[Point3(x=float(x), y=float(y), z=float(z))
                                     for x, y, z in points])
        self._backbone.log(SceneUpdate(entities=[SceneEntity(frame_id=FRAME, id="backbone",
                                                             lines=[line])]))

    def close(self) -> None:
        self._server.stop()
