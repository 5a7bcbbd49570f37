"""A served simulated station for the API's tests: its REST client with three tokens."""

import time
from contextlib import contextmanager

from fastapi.testclient import TestClient

from app.api.tokens import Role, Tokens
from app.api.main import create_app
from app.config import StationConfig
from app.station import Station

# Bearer headers of the three roles' tokens.
V, O, A = {"Authorization": "Bearer v"}, {"Authorization": "Bearer o"}, {"Authorization": "Bearer a"}


@contextmanager
def served_station(data_dir, *, seed: int):
    """A started simulated station (fast arms, 4 stable frames) and a client of its API;
    ``client.station`` is the station."""
    cfg = StationConfig.model_validate({"sim": {"seed": seed, "speed_mm_s": 100.0, "speed_deg_s": 25.0},
                                        "loop": {"stable_frames": 4}})
    station = Station(cfg, data_dir).start()
    try:
        app = create_app(station, Tokens.of({"v": Role.VIEWER, "o": Role.OPERATOR, "a": Role.ADMIN}))
        with TestClient(app) as client:
            client.station = station
            yield client
    finally:
        station.stop()


def wait_until(fn, timeout: float = 20.0, what: str = "the condition"):
    """``fn()``'s first truthy value, polled every 50 ms; AssertionError after ``timeout`` s."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = fn()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
