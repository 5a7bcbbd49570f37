"""Framing of the controller protocol (see PROTOCOL.md): checksummed lines, both ways."""

from __future__ import annotations

import re
from dataclasses import dataclass

PROTOCOL_VERSION = 1
ESTOP_BYTE = b"!"

ERR_FORMAT = "E1"
ERR_UNKNOWN = "E2"
ERR_ARGS = "E3"
ERR_STEP = "E4"
ERR_WORKSPACE = "E5"
ERR_ALARM = "E6"
ERR_HALTED = "E7"


class FrameError(ValueError):
    """A line that fails its checksum or has no recognisable frame."""


def checksum(body: bytes) -> int:
    """XOR of the bytes (Marlin's line checksum)."""
    c = 0
    for b in body:
        c ^= b
    return c


def frame(body: str) -> bytes:
    """``body*checksum\\n`` as bytes."""
    raw = body.encode("ascii")
    return raw + b"*" + str(checksum(raw)).encode("ascii") + b"\n"


def unframe(line: bytes) -> str:
    """The body of a framed line (without the newline).

    Raises:
        FrameError: no ``*``, or the checksum does not match.
    """
    line = line.rstrip(b"\r\n")
    body, star, cs = line.rpartition(b"*")
    if not star or not cs.isdigit():
        raise FrameError(f"no checksum in {line!r}")
    if checksum(body) != int(cs):
        raise FrameError(f"bad checksum in {line!r}")
    try:
        return body.decode("ascii")
    except UnicodeDecodeError:
        raise FrameError(f"not ASCII: {line!r}") from None


_COMMAND = re.compile(r"^N(\d+) ([A-Z]+)(?: (.*))?$")
_REPLY = re.compile(r"^(ok|done|err|rs) N(\d+)(?: (.*))?$")


@dataclass(frozen=True)
class Command:
    seq: int
    name: str
    args: tuple[str, ...]

    def encode(self) -> bytes:
        return frame(" ".join([f"N{self.seq}", self.name, *self.args]))


def parse_command(body: str) -> Command:
    m = _COMMAND.match(body)
    if not m:
        raise FrameError(f"not a command: {body!r}")
    return Command(int(m.group(1)), m.group(2), tuple(m.group(3).split()) if m.group(3) else ())


@dataclass(frozen=True)
class Reply:
    """A controller line: ``kind`` is ok, done, err, rs or alarm."""

    kind: str
    seq: int | None
    text: str = ""

    @property
    def code(self) -> str | None:
        return self.text.split(" ", 1)[0] if self.kind == "err" and self.text else None

    @property
    def fields(self) -> dict[str, str]:
        """``key=value`` words of an ``ok`` payload."""
        return dict(w.split("=", 1) for w in self.text.split() if "=" in w)

    def encode(self) -> bytes:
        if self.kind == "alarm":
            return frame(f"alarm {self.text}")
        return frame(f"{self.kind} N{self.seq}" + (f" {self.text}" if self.text else ""))


def parse_reply(body: str) -> Reply:
    if body.startswith("alarm "):
        return Reply("alarm", None, body[6:])
    m = _REPLY.match(body)
    if not m:
        raise FrameError(f"not a reply: {body!r}")
    return Reply(m.group(1), int(m.group(2)), m.group(3) or "")


def format_pose(rotvec_deg, translation_mm) -> str:
    return ",".join(f"{v:.6f}" for v in (*rotvec_deg, *translation_mm))


def parse_pose(text: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    v = [float(x) for x in text.split(",")]
    if len(v) != 6:
        raise ValueError(f"pose needs 6 numbers, got {text!r}")
    return (v[0], v[1], v[2]), (v[3], v[4], v[5])
