"""Live Link Face over UDP: the packets Epic's Live Link Face iPhone app sends to Unreal, so that a MetaHuman
(or any face on Unreal's Live Link Face source) moves with speechmesh's frames.

A packet, as the app writes it: the protocol version (uint32, little-endian, 6), the device id (``$`` and a
36-character UUID), the subject name (int32 length, big-endian, then UTF-8), the frame time (int32 frame number
and float32 sub-frame, big-endian), the frame rate (int32 numerator and denominator), the value count (uint8,
61) and 61 big-endian float32 values: the 52 ARKit shapes in the app's order, then head yaw, pitch, roll and
the left and right eyes' yaw, pitch, roll (0 here: speechmesh does not move the head or eyes yet). The frame
time is the wall clock's timecode at ``fps``, as the app stamps it. Standard library and numpy only.
"""

from __future__ import annotations

import datetime as _dt
import socket
import struct
import time
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

PROTOCOL_VERSION = 6
DEFAULT_PORT = 11111  # where Unreal's Live Link Face source listens by default
# The app's order: Apple's 52 ARKit shapes (capitalised), then head and eye rotations.
ARKIT_NAMES: tuple[str, ...] = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft", "EyeSquintLeft",
    "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight", "JawForward", "JawLeft", "JawRight", "JawOpen", "MouthClose", "MouthFunnel",
    "MouthPucker", "MouthLeft", "MouthRight", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft",
    "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft", "MouthPressRight",
    "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft", "MouthUpperUpRight", "BrowDownLeft",
    "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft",
    "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut",
)  # fmt: skip
HEAD_AND_EYES: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)  # fmt: skip
VALUE_COUNT = len(ARKIT_NAMES) + len(HEAD_AND_EYES)  # 61


def to_live_link_values(weights: Sequence[float], names: Sequence[str]) -> np.ndarray:
    """One frame's weights (named ``names``, ARKit camelCase or capitalised) → the 61 values in the app's order."""
    column = {n.lower(): i for i, n in enumerate(names)}
    values = np.zeros(VALUE_COUNT, dtype=np.float32)
    for k, name in enumerate(ARKIT_NAMES):
        i = column.get(name.lower())
        if i is not None:
            values[k] = weights[i]
    return values


def timecode_frame(moment: float, fps: float) -> tuple[int, float]:
    """(frame number, sub-frame) of the local wall-clock time ``moment`` (epoch seconds) at ``fps``, from midnight."""
    local = _dt.datetime.fromtimestamp(moment)
    seconds = local.hour * 3600 + local.minute * 60 + local.second + local.microsecond / 1e6
    frames = seconds * fps
    whole = int(frames)
    return whole, float(frames - whole)


def encode_packet(values: np.ndarray, subject: str, device_id: str, frame: int, sub_frame: float, fps: float) -> bytes:
    """One Live Link Face packet (see the module doc); ``values`` are the 61 values in the app's order."""
    if len(values) != VALUE_COUNT:
        raise ValueError(f"a Live Link Face packet carries {VALUE_COUNT} values, got {len(values)}")
    if not device_id.startswith("$") or len(device_id) != 37:
        raise ValueError("the device id is '$' followed by a 36-character UUID")
    name = subject.encode("utf-8")
    numerator, denominator = _rate(fps)
    return b"".join([
        struct.pack("<I", PROTOCOL_VERSION), device_id.encode("ascii"), struct.pack("!i", len(name)), name,
        struct.pack("!if", frame, sub_frame), struct.pack("!ii", numerator, denominator),
        struct.pack("!B", VALUE_COUNT), np.asarray(values, dtype=">f4").tobytes(),
    ])  # fmt: skip


def _rate(fps: float) -> tuple[int, int]:
    """A frame rate as Unreal's FFrameRate: 25 → 25/1, 29.97 → 30000/1001."""
    if abs(fps - round(fps)) < 1e-6:
        return int(round(fps)), 1
    ntsc = round(fps * 1.001)
    if abs(fps - ntsc / 1.001) < 1e-3:
        return ntsc * 1000, 1001
    return int(round(fps * 1000)), 1000


@dataclass
class LiveLinkSender:
    """Sends frames to a Live Link Face source over UDP, each at its own time relative to ``start``."""

    host: str
    port: int = DEFAULT_PORT
    subject: str = "speechmesh"
    fps: float = 25.0
    device_id: str = field(default_factory=lambda: "$" + str(uuid.uuid4()))
    sent_late_s: list[float] = field(default_factory=list)  # per frame: how far after its time it left

    def __post_init__(self) -> None:
        self._sock = socket.socket(socket.AF_INET6 if ":" in self.host else socket.AF_INET, socket.SOCK_DGRAM)

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> LiveLinkSender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, weights: Sequence[float], names: Sequence[str]) -> bytes:
        """Send one frame now, stamped with the wall clock's timecode; returns the packet."""
        frame, sub = timecode_frame(time.time(), self.fps)
        packet = encode_packet(to_live_link_values(weights, names), self.subject, self.device_id, frame, sub, self.fps)
        self._sock.sendto(packet, (self.host, self.port))
        return packet

    def send_at(self, start: float, frame_time: float, weights: Sequence[float], names: Sequence[str]) -> None:
        """Wait until ``start + frame_time`` (``time.perf_counter`` seconds), then send; a frame already late goes
        at once. Sleeps to about 2 ms before its time, then yields the CPU in short steps, so that frames leave
        within a millisecond of their time without spinning a core."""
        due = start + frame_time
        while (left := due - time.perf_counter()) > 0.002:
            time.sleep(left - 0.002)
        while time.perf_counter() < due:
            time.sleep(0.0002)
        self.send(weights, names)
        self.sent_late_s.append(time.perf_counter() - due)

    def play(self, frames: Iterable[tuple[float, Sequence[float]]], names: Sequence[str], delay: float = 0.0) -> None:
        """Send (time, weights) frames as they come, each at ``delay`` + its time after the first call."""
        start = time.perf_counter() + delay
        for frame_time, weights in frames:
            self.send_at(start, frame_time, weights, names)
