"""A real headless Chromium for the tests, offline: the DOM of a page after its scripts ran, with every
host but the loopback unresolvable (an air-gapped machine). ``make test`` installs Debian's
chromium-headless-shell; without one the tests fail under CI=true and skip elsewhere."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

BROWSERS = ("chromium-headless-shell", "chromium")


def _browser() -> str:
    found = next((shutil.which(b) for b in BROWSERS if shutil.which(b)), None)
    if found is None:
        message = f"no headless Chromium ({' or '.join(BROWSERS)}): make test installs Debian's"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    return found


def rendered_offline(url: str) -> str:
    """The DOM of ``url`` after its scripts ran, in headless Chromium with every host but 127.0.0.1
    unresolvable (an air-gapped machine)."""
    out = subprocess.run([_browser(), "--no-sandbox", "--disable-gpu", "--no-first-run",
                          "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
                          "--virtual-time-budget=15000", "--dump-dom", url],
                         capture_output=True, text=True, timeout=120, check=True)
    return out.stdout
