"""Start-up of the ``lidartouch`` command: ``--help`` of every sub-command as a user runs it (a new
interpreter each time), fastest of 5, and which heavy libraries it imported on the way.

    python bench/startup.py            # prints one table
"""

from __future__ import annotations

import subprocess
import sys
import time

from common import REPO

from api.cli.main import COMMANDS

PROBE = """
import sys
from api.cli.main import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print("IMPORTED", ",".join(m for m in ("torch", "cv2", "gtsam", "fastapi", "matplotlib") if m in sys.modules))
"""


def seconds(argv: list[str], repeat: int = 5) -> tuple[float, str]:
    best, imported = float("inf"), ""
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, cwd=REPO,
                           check=True)
        best = min(best, time.perf_counter() - t0)
        imported = r.stdout.strip().splitlines()[-1].removeprefix("IMPORTED").strip()
    return best, imported


def main() -> None:
    rows = [["--help"]] + [[c, "--help"] for c in COMMANDS if c != "poses"] + [["poses", "build", "--help"]]
    print(f"{'command':32s} {'seconds':>8s}  imported")
    for argv in rows:
        t, imported = seconds(argv)
        print(f"{'lidartouch ' + ' '.join(argv):32s} {t:8.2f}  {imported or '-'}", flush=True)


if __name__ == "__main__":
    main()
