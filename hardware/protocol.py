"""Framing of the controller protocol (see PROTOCOL.md): checksummed lines, both ways."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

PROTOCOL_VERSION = 3  # the newest version spoken; versions 2 and 1 are still spoken (old controllers)
ESTOP_BYTE = b"!"
HEARTBEAT_BYTE = b"&"  # version 3's dead-man heartbeat, outside any line
DEFAULT_HEARTBEAT_MS = 250

ERR_FORMAT = "E1"
ERR_UNKNOWN = "E2"
ERR_ARGS = "E3"
ERR_STEP = "E4"
ERR_WORKSPACE = "E5"
ERR_ALARM = "E6"
ERR_HALTED = "E7"
ERR_NOT_AT = "E8"  # MOVETO: the arm is not where the host believes
ERR_NOT_HOMED = "E9"
ERR_NO_SESSION = "E10"  # the controller started since the host's HELLO


class FrameError(ValueError):
    """A line that fails its checksum or has no recognisable frame."""


def checksum(body: bytes) -> int:
    """XOR of the bytes (Marlin's line checksum)."""
    c = 0
    for b in body:
        c ^= b
    return c


def crc16(body: bytes) -> int:
    """CRC-16/CCITT (polynomial 0x1021, initial 0xFFFF): every error of up to three bits in
    a line, and every burst of up to 16, is caught (the XOR misses two flipped bits of the
    same position in two bytes: a 1.0 mm move read as 3.2 mm)."""
    crc = 0xFFFF
    for b in body:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def frame(body: str, version: int = 1) -> bytes:
    """``body*check`` and a newline, as bytes: the check is the XOR in decimal (version 1),
    or the CRC-16 in four upper-case hexadecimal digits (version 2)."""
    raw = body.encode("ascii")
    check = f"{crc16(raw):04X}" if version >= 2 else str(checksum(raw))
    return raw + b"*" + check.encode("ascii") + b"\n"


SIGNATURE = " crc="  # HELLO's and its answer's last word in version 3: the CRC-16 of the rest


def sign(body: str) -> str:
    """``body`` with its own CRC-16 as a last word (``crc=XXXX``). HELLO and its answer
    travel in version 1's framing, whose XOR misses two flipped bits in one position: in
    version 3 they carry the CRC inside, as every other line does outside."""
    return f"{body}{SIGNATURE}{crc16(body.encode('ascii')):04X}"


def signed(body: str) -> tuple[str, bool | None]:
    """``body`` without its signature, and whether the signature matches (None: unsigned)."""
    head, sep, tail = body.rpartition(SIGNATURE)
    if not sep or " " in tail:
        return body, None
    return head, tail == f"{crc16(head.encode('ascii')):04X}"


def unframe(line: bytes, version: int = 1) -> str:
    """The body of a line framed in ``version`` (without the newline).

    Raises:
        FrameError: no ``*``, a check not of this version's form, or one that does not match.
    """
    line = line.rstrip(b"\r\n")
    body, star, cs = line.rpartition(b"*")
    if version >= 2:
        if not star or len(cs) != 4 or not all(c in b"0123456789ABCDEF" for c in cs):
            raise FrameError(f"no CRC-16 in {line!r}")
        if crc16(body) != int(cs, 16):
            raise FrameError(f"bad CRC-16 in {line!r}")
    else:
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

    @property
    def body(self) -> str:
        return " ".join([f"N{self.seq}", self.name, *self.args])

    def encode(self, version: int = 1) -> bytes:
        return frame(self.body, version)


def parse_command(body: str) -> Command:
    m = _COMMAND.match(body)
    if not m:
        raise FrameError(f"not a command: {body!r}")
    return Command(int(m.group(1)), m.group(2), tuple(m.group(3).split()) if m.group(3) else ())


@dataclass(frozen=True)
class Reply:
    """A controller line: ``kind`` is ok, done, err, rs, alarm or boot (a controller that
    has just started: ``text`` is its boot id and build)."""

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

    def encode(self, version: int = 1) -> bytes:
        if self.kind in ("alarm", "boot"):
            return frame(f"{self.kind} {self.text}", version)
        return frame(f"{self.kind} N{self.seq}" + (f" {self.text}" if self.text else ""), version)


def parse_reply(body: str) -> Reply:
    for kind in ("alarm", "boot"):
        if body.startswith(kind + " "):
            return Reply(kind, None, body[len(kind) + 1:])
    m = _REPLY.match(body)
    if not m:
        raise FrameError(f"not a reply: {body!r}")
    return Reply(m.group(1), int(m.group(2)), m.group(3) or "")


def format_pose(rotvec_deg, translation_mm) -> str:
    return ",".join(f"{v:.6f}" for v in (*rotvec_deg, *translation_mm))


def parse_pose(text: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    v = parse_numbers(text, 6)
    return (v[0], v[1], v[2]), (v[3], v[4], v[5])


def format_numbers(values) -> str:
    """A position (a pose or a joint arm's axis values) as the protocol writes it."""
    return ",".join(f"{float(v):.6f}" for v in values)


def parse_numbers(text: str, count: int | None = None) -> tuple[float, ...]:
    """Comma-separated finite numbers (a position, a CAPS list).

    Raises:
        ValueError: not numbers, not finite, or not ``count`` of them.
    """
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"expected comma-separated numbers, got {text!r}") from None
    if count is not None and len(v) != count:
        raise ValueError(f"expected {count} numbers, got {text!r}")
    if not all(math.isfinite(x) for x in v):
        raise ValueError(f"expected finite numbers, got {text!r}")
    return v


def parse_status(fields: dict[str, str], arms: list[str], kinds: dict[str, str]) -> dict:
    """A ``STATUS`` answer's fields: state, done, queue, exposures, alarm, each arm's position
    (and a cartesian arm's pose: ``kinds``, the arms' kinds where known), homed, projectors.

    Raises:
        ValueError: an arm's position that is not numbers (named).
    """
    f = fields
    out = {"state": f.get("state"), "done": int(f.get("done", 0)), "queue": int(f.get("queue", 0)),
           "exposures": int(f["exposures"]) if f.get("exposures", "").isdigit() else None,
           "alarm": None if f.get("alarm", "-") == "-" else f.get("alarm"), "poses": {}, "positions": {},
           "homed": {}, "projectors": {}}
    for arm in arms:
        if arm not in f:
            continue
        try:
            out["positions"][arm] = q = parse_numbers(f[arm])
        except ValueError as exc:
            raise ValueError(f"STATUS position of arm {arm}: {exc}") from None
        if len(q) == 6 and kinds.get(arm, "cartesian") == "cartesian":
            out["poses"][arm] = parse_pose(f[arm])
    for key, into in (("homed", "homed"), ("proj", "projectors")):
        for item in f.get(key, "").split(","):
            if ":" in item:
                name, on = item.split(":")
                out[into][name] = on == "1"
    return out
