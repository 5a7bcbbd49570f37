"""Industrial GenICam cameras (GigE Vision, USB3 Vision) as camera sources.

- ``PylonCamera``: Basler's pylon through ``pypylon`` (``pip install -e '.[pylon]'``),
  ``pylon://SERIAL`` (``pylon://``: the first camera). With ``PYLON_CAMEMU=1`` pylon offers
  an emulated camera that serves image files through the real pylon stack.
- ``GenTLCamera``: any vendor's GenTL producer (a ``.cti`` file) through ``harvesters``
  (``pip install -e '.[genicam]'``), ``genicam://SERIAL``.

Both set the config's exposure, gain, pixel format, region of interest and trigger by
their standard feature names (SFNC: ``ExposureTime`` in us, ``Gain`` in dB, ``PixelFormat``,
``Width``/``Height``/``OffsetX``/``OffsetY``, ``TriggerSelector = FrameStart``,
``TriggerMode``, ``TriggerSource``), then any further ``features`` as given; a camera
without a feature the config asks for, or outside its range, is refused at start naming
the config's key. Each frame carries its exposure's bounds on the host's clock (software
trigger: from the trigger to its frame's arrival; otherwise the read times and the
buffers, ``ReadBound``), the camera's frame counter, and with a hardware trigger the
controller's pulse it was exposed on.

Mono12 (and Mono10, Mono16) are scaled to 8 bits, rounding (``to_8bit``): the pipeline
takes 8-bit images; docs/cameras.md says what that costs and when 12 bits would pay.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from hardware.camera import CameraError, Frame, ReadBound

BITS = {"Mono8": 8, "Mono10": 10, "Mono12": 12, "Mono16": 16}


@dataclass(frozen=True)
class Settings:
    """What the station asks of a GenICam camera (``[camera]``); None: left as it is."""

    trigger: str = "software"  # "software", "hardware" or "free"
    exposure_us: float | None = None
    gain_db: float | None = None
    pixel_format: str | None = None
    width: int | None = None
    height: int | None = None
    offset_x: int | None = None
    offset_y: int | None = None
    queue: int = 4
    trigger_line: str = "Line1"
    features: dict[str, str] = field(default_factory=dict)


def to_8bit(image: np.ndarray, bits: int) -> np.ndarray:
    """An image of ``bits`` bits per pixel as 8 bits: its top 8 bits, rounded to the
    nearest level (as the camera's own Mono8 is made from its ADC), saturating at 255."""
    if image.dtype == np.uint8 and bits == 8:
        return image
    return cv2.convertScaleAbs(image, alpha=1.0 / (1 << (bits - 8)))


class _Nodes:
    """A GenApi node map, as both libraries expose it: by name, with ranges."""

    def __init__(self, lookup, available, name: str):
        self._lookup = lookup
        self._available = available  # the library's own IsAvailable: the two do not mix
        self.name = name

    def node(self, feature: str):
        try:
            node = self._lookup(feature)
        except Exception:  # the libraries raise their own "not found" types
            return None
        try:
            return node if node is not None and self._available(node) else None
        except Exception:
            return None

    def has(self, feature: str) -> bool:
        return self.node(feature) is not None

    def get(self, feature: str):
        node = self.node(feature)
        return None if node is None else _value(node)

    def set(self, feature: str, value, key: str) -> None:
        """Set ``feature``; ``key`` is the config key that asked (named in the error)."""
        node = self.node(feature)
        if node is None:
            raise CameraError(f"{key}: {self.name} has no {feature} feature (the camera cannot do what the config asks)")
        try:
            if isinstance(value, str):
                (getattr(node, "FromString", None) or node.from_string)(value)
            else:
                _set_value(node, value)
        except Exception as exc:
            limits = ""
            lo, hi = getattr(node, "Min", None), getattr(node, "Max", None)
            if lo is not None and hi is not None:
                limits = f" (the camera takes {lo:g} to {hi:g})"
            raise CameraError(f"{key}: {self.name} refused {feature} = {value!r}{limits}: "
                              f"{str(exc).splitlines()[0][:160]}") from None


def _value(node):
    for attr in ("Value", "value"):
        if hasattr(node, attr):
            return getattr(node, attr)
    return node.ToString()


def _set_value(node, value) -> None:
    if hasattr(node, "Value"):
        node.Value = value
    else:
        node.value = value


def _named(nodes: _Nodes, standard: str, older: str) -> str:
    """The SFNC feature's name, or its older one where a camera has only that (GigE Vision 1)."""
    return older if nodes.has(older) and not nodes.has(standard) else standard


def configure(nodes: _Nodes, s: Settings) -> int:
    """Apply the settings in the order the features depend on each other; returns the
    pixel format's bits."""
    if s.pixel_format is not None:
        nodes.set("PixelFormat", s.pixel_format, "camera.pixel_format")
    if s.width or s.height:  # the region to the corner first: any size within the sensor fits
        for feature in ("OffsetX", "OffsetY"):
            if nodes.has(feature):
                nodes.set(feature, 0, "camera.width")
    for feature, value, key in (("Width", s.width, "camera.width"), ("Height", s.height, "camera.height"),
                                ("OffsetX", s.offset_x, "camera.offset_x"), ("OffsetY", s.offset_y, "camera.offset_y")):
        if value is not None:
            nodes.set(feature, int(value), key)
    if s.exposure_us is not None:
        nodes.set(_named(nodes, "ExposureTime", "ExposureTimeAbs"), float(s.exposure_us), "camera.exposure_us")
    if s.gain_db is not None:
        nodes.set(_named(nodes, "Gain", "GainDb"), float(s.gain_db), "camera.gain_db")
    if s.trigger in ("software", "hardware"):
        if nodes.has("TriggerSelector"):
            nodes.set("TriggerSelector", "FrameStart", "camera.trigger")
        nodes.set("TriggerMode", "On", "camera.trigger")
        nodes.set("TriggerSource", "Software" if s.trigger == "software" else s.trigger_line, "camera.trigger")
        if s.trigger == "hardware" and nodes.has("TriggerActivation"):
            nodes.set("TriggerActivation", "RisingEdge", "camera.trigger")
    elif nodes.has("TriggerMode"):
        nodes.set("TriggerMode", "Off", "camera.trigger")
    for feature, value in s.features.items():
        nodes.set(feature, value, f"camera.features.{feature}")
    fmt = str(nodes.get("PixelFormat") or "Mono8")
    if fmt not in BITS:
        raise CameraError(f"camera.pixel_format: {nodes.name} delivers {fmt}; the station takes Mono8, Mono10, "
                          f"Mono12 or Mono16 (a monochrome format)")
    return BITS[fmt]


class _GenICamSource:
    """What both libraries' sources share: the frame's evidence and the trigger's pulses."""

    def __init__(self, name: str, settings: Settings):
        self.name = name
        self.settings = settings
        self.trigger = settings.trigger
        self.pulse_base: int | None = None  # hardware trigger: the pulses before the camera's first frame
        self.connected = False
        self.error = ""
        self.counter_gaps = 0
        self._bits = 8
        self._next_id = 1
        self._first_counter: int | None = None
        self._last_counter: int | None = None
        self._bound = ReadBound(settings.queue)
        self._lock = threading.Lock()

    def _frame(self, image: np.ndarray, counter: int | None, asked: float | None) -> Frame:
        """A frame from the camera's image and counter; ``asked``: when its software
        trigger was sent (monotonic)."""
        now = time.monotonic()
        by_reads = self._bound.exposed()
        exposed = (asked, now) if asked is not None else by_reads
        if image.ndim != 2:
            raise CameraError(f"{self.name}: the camera delivered a {image.shape} image; set camera.pixel_format "
                              f"to Mono8 or Mono12")
        pulse = None
        if counter is not None:
            if self._first_counter is None:
                self._first_counter = counter
            elif self._last_counter is not None and counter > self._last_counter + 1:
                self.counter_gaps += counter - self._last_counter - 1
            self._last_counter = counter
            if self.trigger == "hardware" and self.pulse_base is not None:
                pulse = self.pulse_base + 1 + counter - self._first_counter
        frame = Frame(self._next_id, time.time(), frozenset(), to_8bit(image, self._bits), exposed=exposed,
                      trigger=pulse, counter=counter)
        self._next_id += 1
        return frame

    def making_s(self) -> float:
        return 0.0  # a device: its frames arrive or do not

    def status(self) -> dict:
        return {"source": self.name, "connected": self.connected, "error": self.error, "trigger": self.trigger,
                "bits": self._bits, "counter_gaps": self.counter_gaps}


class PylonCamera(_GenICamSource):
    """A Basler camera through pypylon (``pylon://SERIAL``; "" the first)."""

    def __init__(self, serial: str, settings: Settings):
        super().__init__(f"pylon://{serial}", settings)
        try:
            from pypylon import pylon
        except ImportError:
            raise CameraError(f"{self.name}: pypylon is not installed (pip install -e '.[pylon]')") from None
        self._pylon = pylon
        factory = pylon.TlFactory.GetInstance()
        devices = [d for d in factory.EnumerateDevices() if not serial or d.GetSerialNumber() == serial]
        if not devices:
            emu = " (PYLON_CAMEMU=1 gives emulated ones)" if not os.environ.get("PYLON_CAMEMU") else ""
            raise CameraError(f"camera.source: no pylon camera{' ' + serial if serial else ''} found{emu}")
        self._cam = pylon.InstantCamera(factory.CreateDevice(devices[0]))
        try:
            self._cam.Open()
            from pypylon.genicam import IsAvailable
            nodes = _Nodes(self._cam.GetNodeMap().GetNode, IsAvailable, self.name)
            self._bits = configure(nodes, settings)
            self._cam.MaxNumBuffer.Value = settings.queue
            self._cam.StartGrabbing(pylon.GrabStrategy_OneByOne)
        except CameraError:
            self._cam.Close()
            raise
        except Exception as exc:
            self._cam.Close()
            raise CameraError(f"{self.name}: {str(exc).splitlines()[0][:200]}") from None
        self.connected = True

    def read(self, timeout_s: float = 5.0) -> Frame:
        pylon = self._pylon
        ms = max(1, int(timeout_s * 1000))
        with self._lock:
            try:
                asked = None
                if self.trigger == "software":
                    self._cam.WaitForFrameTriggerReady(ms, pylon.TimeoutHandling_ThrowException)
                    asked = time.monotonic()
                    self._cam.ExecuteSoftwareTrigger()
                result = self._cam.RetrieveResult(ms, pylon.TimeoutHandling_ThrowException)
            except Exception as exc:
                self.error = str(exc).splitlines()[0][:200]
                raise CameraError(f"{self.name}: no frame: {self.error}") from None
            try:
                if not result.GrabSucceeded():
                    self.error = f"grab failed: {result.GetErrorDescription()}"
                    raise CameraError(f"{self.name}: {self.error}")
                return self._frame(np.array(result.Array), int(result.GetBlockID()), asked)
            finally:
                result.Release()

    def close(self) -> None:
        with self._lock:
            if self._cam.IsGrabbing():
                self._cam.StopGrabbing()
            self._cam.Close()
        self.connected = False


class GenTLCamera(_GenICamSource):
    """Any vendor's camera through its GenTL producer and harvesters (``genicam://SERIAL``)."""

    def __init__(self, serial: str, producer: str, settings: Settings):
        super().__init__(f"genicam://{serial}", settings)
        if not Path(producer).is_file():
            raise CameraError(f"camera.producer: {producer!r} is not a file (the GenTL producer's .cti)")
        try:
            from harvesters.core import Harvester
        except ImportError:
            raise CameraError(f"{self.name}: harvesters is not installed (pip install -e '.[genicam]')") from None
        self._h = Harvester()
        self._h.add_file(producer)
        self._h.update()
        found = [i for i, d in enumerate(self._h.device_info_list) if not serial or str(d.serial_number) == serial]
        if not found:
            self._h.reset()
            raise CameraError(f"camera.source: no camera {serial or ''} through {producer}")
        self._ia = self._h.create(found[0])
        try:
            self._ia.num_buffers = settings.queue
            from genicam.genapi import is_available
            nodes = _Nodes(self._ia.remote_device.node_map.get_node, is_available, self.name)
            self._bits = configure(nodes, settings)
            self._ia.start()
        except Exception as exc:
            self._ia.destroy()
            self._h.reset()
            if isinstance(exc, CameraError):
                raise
            raise CameraError(f"{self.name}: {str(exc).splitlines()[0][:200]}") from None
        self._software = nodes.node("TriggerSoftware")
        self.connected = True

    def read(self, timeout_s: float = 5.0) -> Frame:
        with self._lock:
            try:
                asked = None
                if self.trigger == "software":
                    asked = time.monotonic()
                    self._software.execute()
                with self._ia.fetch(timeout=timeout_s) as buf:
                    c = buf.payload.components[0]
                    image = np.array(c.data).reshape(c.height, c.width)
                    counter = int(buf.frame_id)
            except Exception as exc:
                self.error = str(exc).splitlines()[0][:200] or type(exc).__name__
                raise CameraError(f"{self.name}: no frame: {self.error}") from None
            return self._frame(image, counter, asked)

    def close(self) -> None:
        with self._lock:
            self._ia.stop()
            self._ia.destroy()
            self._h.reset()
        self.connected = False
