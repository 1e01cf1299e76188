"""What ``reflexnav view`` draws: each bus message as Rerun entities, on the time of its stamp.

Entities (a Rerun recording, one timeline ``time`` in wall-clock stamps):

* ``band``: the newest frame (downscaled to at most :data:`BAND_WIDTH_PX`
  wide, stored as a JPEG of :data:`JPEG_QUALITY`), the sector boundaries
  as vertical lines (``band/sectors``) and the detections' boxes with
  their labels (``band/detections``);
* ``sectors/a_clip``, ``sectors/a_detic``, ``sectors/e``: bar charts of each
  sector's a_i and of e_i = a_clip · a_detic (sector 0 first, behind-left);
* ``robot/heading``: the chosen heading θ as an arrow in the robot frame
  seen from above, forward up and left to the left (:func:`robot_xy`), and
  ``robot/sectors``: each sector's direction as an arrow as long as its
  e_i (or its a_i with one modality), the evidence the heading came from;
* ``plots/linear_mps``, ``plots/angular_radps``, ``plots/age_ms/clip``,
  ``plots/age_ms/detic``: the commanded velocity and how old each
  modality's scores were when fusion used them (staleness);
* ``log/reason`` (fusion's reason when it changes), ``log/instruction``;
* with the simulator (``sim/truth``, and the scene when given): ``world``
  seen from above, the room, the objects, the tasks' targets, the robot and
  its trajectory, with the world's y axis up (:func:`world_xy`: Rerun's 2D
  views draw y downwards, as images do, so y is negated on the way in).

:func:`blueprint` lays these out (the band on top, the three bar charts
under it, then the room, the heading, the plots and the log); ``reflexnav
view`` sends it with the recording, so a saved .rrd opens the same way.

Pure functions of messages, testable without a viewer: the caller hands a
``rerun.RecordingStream``. rerun is imported by the caller only.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common.messages import Detections, Frame, Instruction, Scores, SimTruth, Velocity, encode_jpeg
from common.sectors import sector_columns

#: The band is shown at most this wide: enough to read it, small enough to record for minutes.
BAND_WIDTH_PX = 1000
#: ... and kept as a JPEG of this quality: about 40 kB a frame at 1000 x 250 instead of 750 kB raw
#: (a 30 s demo: some 10 MB of .rrd instead of 130 MB), for about 1 ms of encoding.
JPEG_QUALITY = 85
_SECTOR_COLOR = (255, 255, 0)
_TRAJECTORY_COLOR = (255, 80, 80)
#: The trajectory gets a point where the robot is this far (m) from the last one.
TRAJECTORY_STEP_M = 0.02
#: Points in the stretch of the trajectory that is re-logged as it grows.
TRAJECTORY_STRETCH = 200


def world_xy(x: float, y: float) -> list[float]:
    """A world point (REP-103, y to the north) in a Rerun 2D view, whose y grows downwards."""
    return [float(x), -float(y)]


def robot_xy(x: float, y: float) -> list[float]:
    """A robot-frame vector (x forward, y left) in a 2D view: forward up the screen, left to the left."""
    return [-float(y), -float(x)]


def blueprint(collapse_panels: bool = False) -> Any:
    """The layout of every entity above (a ``rerun.blueprint.Blueprint``)."""
    import rerun.blueprint as rrb

    hidden = rrb.PlotLegend(visible=False)
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Spatial2DView(origin="band", name="band: sectors, detections"),
            rrb.Horizontal(
                rrb.BarChartView(origin="sectors/a_clip", name="a_clip per sector", plot_legend=hidden),
                rrb.BarChartView(origin="sectors/a_detic", name="a_detic per sector", plot_legend=hidden),
                rrb.BarChartView(origin="sectors/e", name="e = a_clip x a_detic", plot_legend=hidden),
            ),
            rrb.Horizontal(
                rrb.Spatial2DView(origin="world", name="room from above"),
                rrb.Spatial2DView(origin="robot", name="heading"),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="plots/linear_mps", name="linear m/s", plot_legend=hidden),
                    rrb.TimeSeriesView(origin="plots/angular_radps", name="angular rad/s", plot_legend=hidden),
                    rrb.TimeSeriesView(origin="plots/age_ms", name="score age ms (clip, detic)",
                                       plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop)),  # fmt: skip
                ),
                rrb.TextLogView(origin="log", name="log"),
                column_shares=[4, 2, 3, 2],
            ),
            row_shares=[3, 2, 4],
        ),
        collapse_panels=collapse_panels,
    )


class ViewLogger:
    """Turns messages into Rerun entities on one recording stream."""

    def __init__(self, rec: Any, scene: Any = None) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self.scale = 1.0
        self._band_size: tuple[int, int] | None = None
        self._clip: Scores | None = None
        self._detic: Scores | None = None
        self._reason: str | None = None
        #: The trajectory's newest stretch, re-logged whole as it grows; full stretches are logged once, each
        #: under its own child entity, so a long session logs each point a bounded number of times.
        self._trajectory: list[tuple[float, float]] = []
        self._stretches = 0
        if scene is not None:
            self.scene(scene)

    def _at(self, stamp_ns: int) -> None:
        self.rr.set_time("time", timestamp=stamp_ns / 1e9, recording=self.rec)

    def log(self, path: str, entity: Any, *, static: bool = False) -> None:
        self.rr.log(path, entity, static=static, recording=self.rec)

    # -- the band -----------------------------------------------------------------------
    def frame(self, frame: Frame) -> None:
        import cv2

        image = frame.image()
        width = frame.width
        if width > BAND_WIDTH_PX:
            self.scale = BAND_WIDTH_PX / width
            image = cv2.resize(image, (BAND_WIDTH_PX, max(1, round(frame.height * self.scale))), interpolation=cv2.INTER_AREA)
        else:
            self.scale = 1.0
        self._at(frame.stamp_ns)
        jpeg = encode_jpeg(np.ascontiguousarray(image), "rgb", JPEG_QUALITY)
        self.log("band", self.rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        self._band_size = (frame.width, frame.height)

    def _sector_lines(self, n: int) -> None:
        if self._band_size is None:
            return
        width, height = self._band_size
        starts = [int(cols[0]) for cols in sector_columns(width, n, 0.0)]
        strips = [[[u * self.scale, 0.0], [u * self.scale, height * self.scale]] for u in starts]
        self.log("band/sectors", self.rr.LineStrips2D(strips, colors=_SECTOR_COLOR))

    def detections(self, det: Detections) -> None:
        self._at(det.stamp_ns)
        boxes = np.asarray(det.boxes_xyxy, dtype=np.float64).reshape(-1, 4) * self.scale
        self.log(
            "band/detections",
            self.rr.Boxes2D(array=boxes, array_format=self.rr.Box2DFormat.XYXY, labels=list(det.labels)),
        )

    # -- scores and the decision ------------------------------------------------------------
    def scores(self, scores: Scores, model: str) -> None:
        self._at(scores.stamp_ns)
        if model == "clip":
            self._clip = scores
        else:
            self._detic = scores
        self.log(f"sectors/a_{model}", self.rr.BarChart(np.asarray(scores.normalized)))
        self._sector_lines(scores.n)
        clip, detic = self._clip, self._detic
        e = np.asarray(scores.normalized, dtype=np.float64)
        if clip is not None and detic is not None and clip.n == detic.n:
            e = np.asarray(clip.normalized) * np.asarray(detic.normalized)
            self.log("sectors/e", self.rr.BarChart(e))
        yaws = np.asarray(scores.sector_yaw_rad, dtype=np.float64)
        if e.size == yaws.size:
            vectors = [robot_xy(a * math.cos(y), a * math.sin(y)) for a, y in zip(e.tolist(), yaws.tolist())]
            self.log("robot/sectors", self.rr.Arrows2D(origins=[[0.0, 0.0]] * len(vectors), vectors=vectors,
                                                       colors=(150, 150, 150)))  # fmt: skip

    def velocity(self, v: Velocity) -> None:
        self._at(v.stamp_ns)
        self.log("plots/linear_mps", self.rr.Scalars(math.hypot(v.linear_x_mps, v.linear_y_mps)))
        self.log("plots/angular_radps", self.rr.Scalars(v.angular_z_radps))
        for model, got in (("clip", self._clip), ("detic", self._detic)):
            if got is not None:
                self.log(f"plots/age_ms/{model}", self.rr.Scalars(max(0.0, (v.stamp_ns - got.frame_stamp_ns) / 1e6)))
        if v.reason == "track" or v.reason == "blocked":
            vec = robot_xy(math.cos(v.heading_rad), math.sin(v.heading_rad))
            self.log("robot/heading", self.rr.Arrows2D(origins=[[0.0, 0.0]], vectors=[vec], colors=(255, 80, 80),
                                                       labels=[f"{math.degrees(v.heading_rad):.0f}° ({v.reason})"]))  # fmt: skip
        if v.reason != self._reason:
            self._reason = v.reason
            self.log("log/reason", self.rr.TextLog(f"{v.reason} ({v.mode or '-'})"))

    def instruction(self, ins: Instruction) -> None:
        self._at(ins.stamp_ns)
        self.log("log/instruction", self.rr.TextLog(f"#{ins.id}: {ins.text or '(stop)'}"))

    # -- the simulated world, from above ----------------------------------------------------------
    def scene(self, scene: Any) -> None:
        flip = np.array([1.0, -1.0])
        room = np.vstack([scene.room, scene.room[:1]]) * flip
        self.log("world/room", self.rr.LineStrips2D([room.tolist()], colors=(200, 200, 200)), static=True)
        footprints = [(np.vstack([o.footprint, o.footprint[:1]]) * flip).tolist() for o in scene.objects]
        if footprints:
            self.log(
                "world/objects",
                self.rr.LineStrips2D(footprints, colors=[tuple(o.color) for o in scene.objects],
                                     labels=[o.label for o in scene.objects]),  # fmt: skip
                static=True,
            )
        if scene.tasks:  # each target as its success circle, named by its instruction
            turn = np.linspace(0.0, 2 * math.pi, 33)
            circles = [[world_xy(t.target[0] + t.success_radius * math.cos(a), t.target[1] + t.success_radius * math.sin(a))
                        for a in turn] for t in scene.tasks]  # fmt: skip
            self.log(
                "world/targets",
                self.rr.LineStrips2D(circles, labels=[t.instruction for t in scene.tasks], colors=(0, 200, 0)),
                static=True,
            )

    def _extend_trajectory(self, here: tuple[float, float]) -> None:
        """Add a point where the robot has moved on; standing still logs nothing."""
        if self._trajectory and math.dist(here, self._trajectory[-1]) < TRAJECTORY_STEP_M:
            return
        self._trajectory.append(here)
        if len(self._trajectory) >= TRAJECTORY_STRETCH:
            self.log(f"world/trajectory/{self._stretches}", self.rr.LineStrips2D([self._trajectory], colors=_TRAJECTORY_COLOR))
            self._stretches += 1
            self._trajectory = [here]
        self.log("world/trajectory", self.rr.LineStrips2D([self._trajectory], colors=_TRAJECTORY_COLOR))

    def truth(self, truth: SimTruth) -> None:
        self._at(truth.frame_stamp_ns)
        here = world_xy(truth.x_m, truth.y_m)
        self.log("world/robot", self.rr.Points2D([here], radii=[0.3], colors=(255, 80, 80)))
        heading = world_xy(math.cos(truth.yaw_rad) * 0.5, math.sin(truth.yaw_rad) * 0.5)
        self.log("world/robot/heading", self.rr.Arrows2D(origins=[here], vectors=[heading]))
        self._extend_trajectory((here[0], here[1]))
        if truth.collided:
            self.log("log/collision", self.rr.TextLog(f"collision: {truth.collision}"))
