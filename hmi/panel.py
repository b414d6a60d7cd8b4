"""The operator panel (PySide6): the operator camera with the zones and the hand's 2D skeleton, the
eight gesture indicators, the state machine's state, the live thresholds, the lever angle measured
and estimated, the goal entry, the success bulb, the safety filter's status, the simulated arm's
view and a stop key (Space, or the STOP button: the arm holds until the operator releases it).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from hmi.hand import FINGERS, Gesture, Hand, Thresholds
from hmi.loop import Tick
from hmi.zones import Zone, zone_outline

GREEN, GREY = "#3cb371", "#9e9e9e"
ZONE_COLOURS = {Zone.MISC: (60, 179, 113), Zone.TURN_LEFT: (240, 200, 40), Zone.TURN_RIGHT: (240, 200, 40),
                Zone.MOVE_FORWARD: (70, 130, 220), Zone.MOVE_BACKWARD: (70, 130, 220)}


def _image(rgb: np.ndarray) -> QtGui.QImage:
    rgb = np.ascontiguousarray(rgb)
    height, width = rgb.shape[:2]
    return QtGui.QImage(rgb.data, width, height, 3 * width, QtGui.QImage.Format.Format_RGB888).copy()


def draw_workspace(rgb: np.ndarray, hand: Hand | None) -> QtGui.QImage:
    """The operator camera image with the zones and the hand's skeleton drawn over it."""
    image = _image(rgb)
    width, height = image.width(), image.height()
    painter = QtGui.QPainter(image)
    try:  # a painter left open on an image that is freed crashes Qt (an interrupt mid-drawing)
        painter.setRenderHint(QtGui.QPainter.RenderHint.Antialiasing)
        for zone in (Zone.MOVE_FORWARD, Zone.TURN_LEFT, Zone.TURN_RIGHT, Zone.MISC, Zone.MOVE_BACKWARD):
            outline = QtGui.QPolygonF([QtCore.QPointF(x, y) for x, y in zone_outline(zone, width, height)])
            painter.setPen(QtGui.QPen(QtGui.QColor(*ZONE_COLOURS[zone]), 3))
            painter.drawPolyline(outline)
        if hand is not None:
            points = [QtCore.QPointF(x * width, y * height) for x, y in hand.landmarks[:, :2]]
            painter.setPen(QtGui.QPen(QtGui.QColor(255, 255, 255), 2))
            for joints in FINGERS.values():
                chain = (0, *joints)
                for a, b in zip(chain, chain[1:]):
                    painter.drawLine(points[a], points[b])
            painter.setBrush(QtGui.QColor(220, 40, 40))
            for point in points:
                painter.drawEllipse(point, 3, 3)
    finally:
        painter.end()
    return image


class Panel(QtWidgets.QWidget):
    goal_changed = QtCore.Signal(float)  # rad
    stop_pressed = QtCore.Signal(bool)  # True: hold the arm

    def __init__(self, thresholds: Thresholds | None = None):
        super().__init__()
        self.setWindowTitle("Mimir operator panel")
        self.thresholds = thresholds or Thresholds()
        self.stopped = False
        layout = QtWidgets.QGridLayout(self)
        gestures = QtWidgets.QHBoxLayout()
        self.indicators = {}
        for gesture in Gesture:
            label = QtWidgets.QLabel(gesture.value.replace("_", " ").upper())
            label.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
            label.setMinimumWidth(80)
            self.indicators[gesture] = label
            gestures.addWidget(label)
        layout.addLayout(gestures, 0, 0, 1, 2)
        self.workspace = QtWidgets.QLabel()
        self.workspace.setMinimumSize(640, 480)
        layout.addWidget(self.workspace, 1, 0)
        side = QtWidgets.QFormLayout()
        self.state = QtWidgets.QLabel("-")
        self.lever_measured, self.lever_estimated = QtWidgets.QLabel("-"), QtWidgets.QLabel("-")
        self.safety = QtWidgets.QLabel("-")
        self.bulb = QtWidgets.QLabel()
        self.bulb.setFixedSize(36, 36)
        self.goal = QtWidgets.QDoubleSpinBox(minimum=-89.0, maximum=89.0, value=-45.0, suffix=" deg")
        set_goal = QtWidgets.QPushButton("Set goal")
        set_goal.clicked.connect(lambda: self.goal_changed.emit(math.radians(self.goal.value())))
        self.spins = {}
        for name in ("wrist_up", "wrist_down", "finger_bend", "thumb_out"):
            spin = QtWidgets.QDoubleSpinBox(minimum=-90.0, maximum=270.0, suffix=" deg")
            spin.setValue(math.degrees(getattr(self.thresholds, name)))
            spin.valueChanged.connect(self._thresholds_changed)
            self.spins[name] = spin
        self.stop_button = QtWidgets.QPushButton("STOP (Space)")
        self.stop_button.setCheckable(True)
        self.stop_button.toggled.connect(self._stop_toggled)
        QtGui.QShortcut(QtGui.QKeySequence(QtCore.Qt.Key.Key_Space), self, self.stop_button.toggle)
        side.addRow("state", self.state)
        for name, spin in self.spins.items():
            side.addRow(f"{name.replace('_', ' ')} threshold", spin)
        side.addRow("lever measured", self.lever_measured)
        side.addRow("lever estimated", self.lever_estimated)
        goal_row = QtWidgets.QHBoxLayout()
        goal_row.addWidget(self.goal)
        goal_row.addWidget(set_goal)
        side.addRow("goal", goal_row)
        side.addRow("success", self.bulb)
        side.addRow("safety filter", self.safety)
        side.addRow(self.stop_button)
        self.arm_view = QtWidgets.QLabel()
        self.arm_view.setFixedSize(320, 240)
        side.addRow("simulated arm", self.arm_view)
        layout.addLayout(side, 1, 1)
        self._show_bulb(False)

    def _thresholds_changed(self) -> None:
        self.thresholds = replace(self.thresholds, **{name: math.radians(spin.value()) for name, spin in self.spins.items()})

    def _stop_toggled(self, on: bool) -> None:
        self.stopped = on
        self.stop_pressed.emit(on)

    def _show_bulb(self, lit: bool) -> None:
        colour = "#ffd700" if lit else "#555555"
        self.bulb.setStyleSheet(f"background:{colour}; border-radius:18px; border:1px solid black")

    def show_tick(self, tick: Tick, camera_rgb: np.ndarray, hand: Hand | None, arm_rgb: np.ndarray | None = None,
                  estimated_angle: float | None = None) -> None:
        for gesture, label in self.indicators.items():
            label.setStyleSheet(f"background:{GREEN if gesture is tick.gesture else GREY}; padding:4px")
        phase = f" ({tick.ai_phase.value})" if tick.ai_phase else ""
        self.state.setText(tick.state.value.upper() + phase + ("  [STOP key]" if self.stopped else ""))
        self.workspace.setPixmap(QtGui.QPixmap.fromImage(draw_workspace(camera_rgb, hand)))
        if tick.lever is not None:
            self.lever_measured.setText(f"{math.degrees(tick.lever.angle):+.1f} deg")
        self.lever_estimated.setText("-" if estimated_angle is None else f"{math.degrees(estimated_angle):+.1f} deg")
        report = tick.report
        clearance = "none near" if math.isinf(report.min_clearance) else f"{report.min_clearance * 1e3:.0f} mm"
        self.safety.setText(report.outside_note or
                            f"{'INTERVENING' if report.intervened else 'passing'}; clearance {clearance}"
                            f"{'; BACKUP' if report.backup_used else ''}")
        self._show_bulb(tick.bulb)
        if arm_rgb is not None:
            self.arm_view.setPixmap(QtGui.QPixmap.fromImage(_image(arm_rgb)).scaled(320, 240))
