"""Debian packages a test needs, installed when missing: the README's test command must
work on a fresh machine (the browser tests' Chromium, the firmware tests' AVR toolchain)."""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess

import pytest


def apt_install(packages: tuple[str, ...], needed_for: str) -> None:
    """Install Debian packages a test needs (the README's test command must work on a fresh
    machine), one installer at a time: the suite's workers may both ask at once.

    Fails the test, naming the packages, where apt-get cannot run (not root, no apt)."""
    if shutil.which("apt-get") is None or os.geteuid() != 0:
        pytest.fail(f"{needed_for} needs {', '.join(packages)}, which cannot be installed here (apt-get as root)")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    with open("/tmp/trussalign-tests-apt.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        subprocess.run(["apt-get", "update", "-qq"], check=True, env=env)
        subprocess.run(["apt-get", "install", "-y", "-qq", *packages], check=True, env=env)
