"""``lidartouch serve``: the HTTP service (FastAPI on uvicorn), configured by LIDARTOUCH_* variables."""

from __future__ import annotations

import argparse
import logging

from api.cli.common import CommandError, print_json
from geoservice.errors import DataError


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Serve the HTTP API with uvicorn; OpenAPI at /docs. Settings come from environment variables: "
                     "LIDARTOUCH_CHECKPOINT (depth model), LIDARTOUCH_DEVICE (cpu, cuda), LIDARTOUCH_DATA_ROOT (drives "
                     "pose jobs may read), LIDARTOUCH_POSE_CACHE (SQLite pose cache), LIDARTOUCH_JOBS_DB, "
                     "LIDARTOUCH_MAX_UPLOAD_MB, LIDARTOUCH_MAX_IMAGE_PIXELS, LIDARTOUCH_API_KEYS (comma-separated), "
                     "LIDARTOUCH_COMPUTE_THREADS, LIDARTOUCH_JOB_WORKERS, LIDARTOUCH_JOB_CHUNK_SIZE, ... "
                     "A wrong setting stops the start with a one-line reason.")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0 for all)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    p.add_argument("--workers", type=int, default=1,
                   help="server processes (default 1); each loads the model and keeps its own metrics")
    p.add_argument("--log-level", choices=["critical", "error", "warning", "info", "debug"], default="info")
    p.add_argument("--check", action="store_true",
                   help="check the settings and load the model, print the settings and exit")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from api.service.app import create_app
    from api.service.settings import SettingsError, load_settings

    if not 0 < args.port < 65536:
        raise CommandError("--port must be between 1 and 65535")
    if args.workers < 1:
        raise CommandError("--workers must be at least 1")
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings = load_settings()
        app = create_app(settings)  # loads the model: a bad checkpoint fails here, in one line
    except SettingsError as exc:
        raise CommandError(str(exc)) from None
    except (DataError, ValueError, OSError) as exc:
        raise CommandError(f"LIDARTOUCH_CHECKPOINT: {exc}") from None
    if args.check:
        print_json(settings.public())
        return 0
    common = {"host": args.host, "port": args.port, "log_level": args.log_level, "timeout_graceful_shutdown": 30,
              "proxy_headers": True}
    if args.workers == 1:
        uvicorn.run(app, **common)
    else:
        del app  # every worker process builds its own from the same environment
        uvicorn.run("api.service.app:create_app_from_env", factory=True, workers=args.workers, **common)
    return 0
