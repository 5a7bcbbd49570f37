import os
import subprocess
import sys

import numpy as np
import pytest

from app.config import ConfigError, arm_transforms, load_config
from hardware.link import ControllerLink
from hardware.motion import MoveState
from hardware.sim import DEFAULT_T_CAM_BASE


def test_defaults_give_the_simulated_station():
    config = load_config(None)
    assert config.simulated and config.camera.source == "sim"
    assert config.limits.max_step_deg == 5.0 and config.limits.max_step_mm == 20.0
    for label, T in arm_transforms(config).items():
        assert np.allclose(T.R, DEFAULT_T_CAM_BASE[label].R) and np.allclose(T.t, DEFAULT_T_CAM_BASE[label].t)


def test_a_file_overrides_what_it_names(tmp_path):
    path = tmp_path / "station.toml"
    path.write_text('[camera]\nsource = "0"\nrate_hz = 30\n[serial]\nurl = "/dev/ttyUSB0"\n'
                    '[arms.L]\nrotvec_deg = [0, 0, 0]\ntranslation_mm = [1, 2, 3]\n')
    config = load_config(path)
    assert config.camera.rate_hz == 30 and not config.simulated
    assert arm_transforms(config)["L"].t.tolist() == [1, 2, 3]
    assert config.sim.seed == 0


@pytest.mark.parametrize("text, key", [
    ("[camera]\nrate_hz = -1\n", "camera.rate_hz"),
    ("[camera]\nratehz = 10\n", "camera.ratehz"),
    ("[limits]\nmax_step_mm = \"far\"\n", "limits.max_step_mm"),
    ("[arms.L]\nrotvec_deg = [0, 0]\ntranslation_mm = [0, 0, 0]\n", "arms.L.rotvec_deg"),
    ("[serial]\nretries = 100\n", "serial.retries"),
    ("[serial]\nheartbeat_ms = -1\n", "serial.heartbeat_ms"),
    ("[arms.L]\nrotvec_deg = [0, 0, 0]\n", "arms.L: rotvec_deg and translation_mm go together"),
    ('[serial]\nurl = "sim://"\n[arms.L]\ncontroller = "/dev/ttyACM0"\n',
     "arms.L.controller, serial.url: all controllers simulated"),
    ('[sim]\narm_kind = "scara"\n', "sim.arm_kind"),
    ("[camera]\nexposure_us = 0\n", "camera.exposure_us"),
    ("[camera]\nexposure_us = nan\n", "camera.exposure_us"),
    ('[camera]\nsource = "pylon://"\npixel_format = "RGB8"\n', "camera.pixel_format"),
    ('[camera]\nsource = "pylon://"\nfeatures = { "Exposure Time" = "1" }\n', "camera.features"),
    ('[camera]\nsource = "0"\npixel_format = "Mono12"\n', "camera: pixel_format: only a GenICam camera"),
    ('[camera]\nsource = "0"\ntrigger = "hardware"\n', "camera: trigger = 'hardware': only a GenICam camera"),
    ('[camera]\nsource = "genicam://1"\n', "camera: producer: genicam:// needs"),
    ("[camera]\nqueue = 0\n", "camera.queue"),
    ("[sim]\ncamera_queue = 0\n", "sim.camera_queue"),
    ("[projectors]\nlatency_ms = -1\n", "projectors.latency_ms"),
    ("[alignment]\nreference = [0, 0, 0]\n", "alignment: reference: a direction"),
    ("[limits]\nworkspace_min_mm = [0, 0, 0]\nworkspace_max_mm = [100, -5, 100]\n",
     "limits: workspace_min_mm, workspace_max_mm: the minimum must be below the maximum on every axis, got y"),
    ("[loop]\nmax_frame_age_s = 1e-9\n", "loop.max_frame_age_s"),
    ("[camera]\nrate_hz = 2\n[loop]\nmax_frame_age_s = 1.0\n", "loop.max_frame_age_s = 1: at least three"),
    ("[serial]\nreply_timeout_s = 1e-6\n", "serial.reply_timeout_s"),
    ("[alignment]\nangle_tol_deg = 90\n", "alignment.angle_tol_deg"),
])
def test_bad_values_name_the_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=f"bad.toml: {key}"):
        load_config(path)


def test_unreadable_config(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "none.toml")
    bad = tmp_path / "x.toml"
    bad.write_text("[camera\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_sim_command_serves_a_pty_with_faults_from_the_command_line():
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "sim", "--lose-next-done"],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("simulated controller on /dev/pts/")
        link = ControllerLink(line.split()[3], reply_timeout_s=0.3)
        link.connect()
        move = link.move("L", [0, 0, 0], [2.0, 0, 0])
        assert link.wait(move) == MoveState.DONE  # its done was dropped; QUERY found it
        link.close()
    finally:
        proc.terminate()
        assert proc.wait(timeout=5) == 0


@pytest.mark.slow
def test_serve_refuses_a_station_it_cannot_start(tmp_path):
    cfg = tmp_path / "station.toml"
    cfg.write_text(f'data_dir = "{tmp_path / "data"}"\n[serial]\nurl = "{tmp_path / "ttyNONE"}"\n'
                   f'[calibration]\nfile = "{tmp_path / "missing.json"}"\n')
    out = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--config", str(cfg), "--port", "8197"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "missing.json: cannot read calibration file" in out.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\nrate_hz = 0\n")
    out = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--config", str(bad)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "camera.rate_hz" in out.stderr
    # Exposed beyond loopback: no generated token printed to a shared screen; short tokens refused.
    env = {k: v for k, v in os.environ.items() if not k.startswith("TRUSSALIGN_")}
    out = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--host", "0.0.0.0", "--port", "8198"],
                         capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 2 and "exposes the station" in out.stderr and "token=" not in out.stdout
    out = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", "8198"], capture_output=True, text=True,
                         timeout=60, env={**env, "TRUSSALIGN_OPERATOR_TOKEN": "short"})
    assert out.returncode == 2 and "TRUSSALIGN_OPERATOR_TOKEN: a token needs 16" in out.stderr
    out = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--tls-cert", "c.pem"], capture_output=True,
                         text=True, timeout=60, env=env)
    assert out.returncode == 2 and "--tls-key" in out.stderr
