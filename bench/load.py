"""Load on the HTTP service: N concurrent clients on loopback against depth, pose and sparse depth.

Starts ``lidartouch serve`` in a subprocess on a free loopback port (or uses --url), uploads frame 10
(and 11 for the pose) of the real KITTI drive, and prints one table per run: requests/s, client
latency p50/p99, errors (must be 0; a 503 with Retry-After from a full queue is counted apart), the
server's own split of each answer from its Server-Timing
header (compute = the model or the geometry alone; API = the rest of the server's time: parsing the
upload, decoding, encoding; transport = client latency minus the server's time), and the server's
resident memory (from /metrics) before and after. For depth, "outside %" is the client latency
outside the model (everything but compute) over the model's time, at p50.

--upload raw sends what a client holding decoded frames would: the image as a .npy of its pixels,
the LiDAR as the 4-beam sparse-depth PNG (projected here), and asks for the depth
as .npy; the default (png) sends the KITTI files themselves (the image PNG, the scan, the calibration)
and takes the depth PNG.

With --onnx the checkpoint is also exported (`lidartouch export`) and a second server runs the .onnx
(ONNX Runtime); its rows follow the PyTorch ones, one server at a time. --model ARCH@HxW serves an
untrained network of that size (speed needs no training).

    python bench/load.py --checkpoint RUN/checkpoints/last.pt [--onnx] [--clients 1,4] [--requests 40]
    python bench/load.py --model monodepth2l@192x640 --onnx --only depth [--upload raw]
    python bench/load.py --url http://127.0.0.1:8000 [--api-key KEY]

--burst N: N clients send one depth request each at the same instant (then one more after the burst),
while a prober asks /healthz every 0.1 s: accepted requests' p50/p99, the refused ones (503 with
Retry-After) and how fast they were refused, any other error, /healthz's slowest answer, and whether
the server serves normally right after. --soak N: N requests, depth and pose alternating, from
--clients' first count of clients: the server's resident memory, read every second, as the median of
each tenth of the requests, the refused fraction, p50/p99 of the accepted, errors.

    python bench/load.py --model monodepth2l@96x320 --burst 64
    python bench/load.py --model monodepth2l@96x320 --soak 10000 --clients 4
    python bench/load.py --url http://127.0.0.1:8000 --burst 64      # e.g. the container (make image-run)
"""

from __future__ import annotations

import argparse
import io
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from common import REPO, real_drive_path, untrained_checkpoint

from api.cli.common import print_table
from api.client.in_process import image_upload, lidar_uploads
from api.service.io.render import NPY_MEDIA_TYPE
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.depth_png import encode_depth_png
from geoservice.kitti.drive import open_drive


@dataclass
class Sample:
    ok: bool
    latency_s: float
    refused: bool = False           # 503 with Retry-After: a full queue
    total_ms: float = float("nan")
    queue_ms: float = float("nan")
    compute_ms: float = float("nan")


@dataclass
class Endpoint:
    name: str
    method: str
    path: str
    files: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)


def inputs() -> dict:
    """Frames 10 and 11 of the real drive, frame 10's scan and calibration, and frame 10 as raw uploads
    (its pixels as .npy, its 4-beam sparse depth as a PNG)."""
    d = open_drive(real_drive_path())
    sparse = frame_sparse_depth(d, 10, SparsifyParams(beams=4))[0].depth
    pixels = io.BytesIO()
    np.save(pixels, d.image(10), allow_pickle=False)
    raw = {"image": ("10.npy", pixels.getvalue(), NPY_MEDIA_TYPE),
           "sparse_depth": ("10.png", encode_depth_png(sparse), "image/png")}
    return {"image_10": image_upload(d, 10), "image_11": image_upload(d, 11), "geo": lidar_uploads(d, 10),
            "raw_10": raw}


def endpoints(f: dict, with_depth: bool, upload: str = "png") -> list[Endpoint]:
    geo = f["geo"]
    out = []
    if with_depth and upload == "raw":
        out.append(Endpoint("depth", "POST", "/v1/depth", f["raw_10"], {"format": "npy"}))
    elif with_depth:
        out.append(Endpoint("depth", "POST", "/v1/depth", {"image": f["image_10"], **geo}))
    out.append(Endpoint("pose", "POST", "/v1/pose", {"image_target": f["image_10"], "image_source": f["image_11"],
                                                      **geo}))
    out.append(Endpoint("sparse-depth", "POST", "/v1/sparse-depth", geo))
    return out


def _timing(header: str | None) -> tuple[float, float, float]:
    """(total, queue, compute) milliseconds of a Server-Timing header (queue 0 when absent)."""
    parts = dict(p.strip().split(";dur=") for p in (header or "").split(",") if ";dur=" in p)
    return float(parts.get("total", "nan")), float(parts.get("queue", "0")), float(parts.get("compute", "nan"))


def rss_mb(client: httpx.Client) -> float:
    for line in client.get("/metrics").text.splitlines():
        if line.startswith("process_resident_memory_bytes"):
            return float(line.split()[-1]) / 2 ** 20
    return float("nan")


def run_load(url: str, ep: Endpoint, clients: int, requests: int, headers: dict) -> list[Sample]:
    """``requests`` requests spread over ``clients`` threads, each with its own connection."""
    samples: list[Sample] = []
    lock = threading.Lock()
    counter = iter(range(requests))

    def client_loop() -> None:
        with httpx.Client(base_url=url, timeout=300, headers=headers) as c:
            while True:
                with lock:
                    if next(counter, None) is None:
                        return
                t0 = time.perf_counter()
                try:
                    r = c.request(ep.method, ep.path, files=ep.files or None, params=ep.params)
                    s = Sample(r.status_code == 200, time.perf_counter() - t0,
                               r.status_code == 503 and "retry-after" in r.headers,
                               *_timing(r.headers.get("server-timing")))
                except httpx.HTTPError:
                    s = Sample(False, time.perf_counter() - t0)
                with lock:
                    samples.append(s)

    threads = [threading.Thread(target=client_loop) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return samples


def _send(c: httpx.Client, ep: Endpoint) -> tuple[int, float, bool, float]:
    """(status, seconds, Retry-After present, the server's own milliseconds from its Server-Timing) of
    one request; status 0 for a transport error."""
    t0 = time.perf_counter()
    try:
        r = c.request(ep.method, ep.path, files=ep.files or None, params=ep.params)
    except httpx.HTTPError:
        return 0, time.perf_counter() - t0, False, float("nan")
    return (r.status_code, time.perf_counter() - t0, "retry-after" in r.headers,
            _timing(r.headers.get("server-timing"))[0])


def burst(url: str, ep: Endpoint, n: int, headers: dict) -> int:
    """``n`` clients, one request each, released together; /healthz probed meanwhile. Prints the table;
    returns 1 when an answer was neither 200 nor 503 with Retry-After."""
    clients = [httpx.Client(base_url=url, timeout=300, headers=headers) for _ in range(n)]
    for c in clients:  # connections open before the burst
        c.get("/healthz")
    results: list[tuple[int, float, bool, float]] = []
    go, done = threading.Barrier(n + 1), threading.Event()
    health: list[float] = []

    def one(c: httpx.Client) -> None:
        go.wait()
        results.append(_send(c, ep))

    late: list[tuple[int, float, bool, float]] = []

    def arrive_late(c: httpx.Client) -> None:
        time.sleep(0.3)
        late.append(_send(c, ep))   # a client arriving while the burst fills the queue

    def probe() -> None:
        with httpx.Client(base_url=url, timeout=30, headers=headers) as c:
            while not done.is_set():
                t0 = time.perf_counter()
                ok = c.get("/healthz").status_code == 200
                health.append(time.perf_counter() - t0 if ok else float("inf"))
                time.sleep(0.1)

    threads = [threading.Thread(target=one, args=(c,)) for c in clients]
    for t in threads:
        t.start()
    latecomer = httpx.Client(base_url=url, timeout=300, headers=headers)
    latecomer.get("/healthz")
    prober, later = threading.Thread(target=probe), threading.Thread(target=arrive_late, args=(latecomer,))
    go.wait()
    prober.start()
    later.start()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    later.join()
    latecomer.close()
    done.set()
    prober.join()
    after = _send(clients[0], ep)[0]
    for c in clients:
        c.close()
    accepted = [s for code, s, _, _ in results if code == 200]
    refused = [(s, server) for code, s, ra, server in results if code == 503 and ra]
    other = [code for code, _, ra, _ in results if code != 200 and not (code == 503 and ra)]
    slowest = max(refused, default=(float("nan"), float("nan")))
    print_table([[ep.name, n, len(accepted), f"{_p([s * 1000 for s in accepted], 50):.0f}",
                  f"{_p([s * 1000 for s in accepted], 99):.0f}", len(refused),
                  f"{max((s for _, s in refused), default=float('nan')):.2f}", f"{slowest[0] * 1000:.1f}", len(other),
                  f"{max(health) * 1000:.1f}", len(health), after, f"{wall:.2f}"]],
                ["endpoint", "clients", "accepted", "p50 ms", "p99 ms", "503 + Retry-After", "slowest 503 server ms",
                 "slowest 503 client ms", "other errors", "healthz max ms", "probes", "after the burst", "burst s"])
    code, s, ra, server = late[0]
    print(f"a client arriving 0.3 s into the burst: {code}{' + Retry-After' if ra else ''} in {s * 1000:.1f} ms "
          f"(server {server:.2f} ms)")
    print("server ms: from the request's arrival to its answer (Server-Timing total); client ms also holds "
          "sending the 1.3 MB upload from one of the bench's threads")
    return 1 if other or after != 200 else 0


def soak(url: str, eps: list[Endpoint], n: int, clients: int, headers: dict) -> int:
    """``n`` requests cycling through ``eps`` from ``clients`` threads. The server's RSS is read every
    second: one reading holds the buffers of the requests in flight (tens of MB each), so the table
    gives, for every tenth of the requests, the median of the readings taken while it was served."""
    lock, stop = threading.Lock(), threading.Event()
    counter = iter(range(n))
    codes: list[int] = []
    lat: list[float] = []
    readings: list[tuple[int, float]] = []          # (requests done, RSS MB)
    block = max(n // 10, 1)

    def monitor() -> None:
        with httpx.Client(base_url=url, timeout=60, headers=headers) as m:
            while True:     # a reading at the start, so that the first tenth always has one
                readings.append((len(codes), rss_mb(m)))
                if stop.wait(1.0):
                    return

    def loop() -> None:
        with httpx.Client(base_url=url, timeout=300, headers=headers) as c:
            while True:
                with lock:
                    i = next(counter, None)
                if i is None:
                    return
                code, s, _, _ = _send(c, eps[i % len(eps)])
                with lock:
                    codes.append(code)
                    if code == 200:
                        lat.append(s * 1000)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=loop) for _ in range(clients)]
    watcher = threading.Thread(target=monitor)
    for t in [watcher, *threads]:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    stop.set()
    watcher.join()
    refused = sum(c == 503 for c in codes)
    errors = sum(c not in (200, 503) for c in codes)
    blocks = [(k, [mb for done, mb in readings if k - block <= done < k]) for k in range(block, n + 1, block)]
    medians = [(k, float(np.median(v)), max(v)) for k, v in blocks if v]
    first = medians[0][1]
    half = next((mb for k, mb, _ in medians if k > n // 2), medians[-1][1])
    print(f"soak: {n} requests ({', '.join(e.name for e in eps)} alternating), {clients} clients, {wall:.0f} s, "
          f"{n / wall:.2f} req/s; server RSS read {len(readings)} times")
    print_table([[f"{k - block}-{k}", f"{mb:.0f}", f"{top:.0f}", f"{100 * (mb / first - 1):+.1f}"]
                 for k, mb, top in medians],
                ["requests", "server RSS MB (median)", "max", "vs the first tenth %"])
    print_table([[n, errors, f"{100 * refused / n:.2f}", f"{_p(lat, 50):.0f}", f"{_p(lat, 99):.0f}",
                  f"{100 * (medians[-1][1] / first - 1):+.1f}", f"{100 * (medians[-1][1] / half - 1):+.1f}"]],
                ["requests", "errors", "503 %", "p50 ms", "p99 ms", "RSS last tenth vs first %",
                 "last tenth vs middle %"])
    return 1 if errors else 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(checkpoint: str | None, threads: int | None) -> tuple[subprocess.Popen, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("LIDARTOUCH_") or k == "LIDARTOUCH_TEST_DATA"}
    if checkpoint:
        env["LIDARTOUCH_CHECKPOINT"] = str(checkpoint)
    if threads:
        env["LIDARTOUCH_COMPUTE_THREADS"] = str(threads)
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "api.cli.main", "serve", "--port", str(port), "--log-level",
                             "warning"], env=env, cwd=REPO, stdin=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            sys.exit(f"lidartouch serve exited with {proc.returncode}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    proc.kill()
    sys.exit("lidartouch serve did not become ready")


def _p(values: list[float], q: float) -> float:
    v = [x for x in values if np.isfinite(x)]
    return float(np.percentile(v, q)) if v else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", help="an already running server (default: start one)")
    ap.add_argument("--checkpoint", help="depth checkpoint for the server it starts (without one: no depth rows)")
    ap.add_argument("--model", help="ARCH@HxW: an untrained network of that size instead of --checkpoint")
    ap.add_argument("--onnx", action="store_true", help="also export the checkpoint and load a server on the .onnx")
    ap.add_argument("--api-key", help="X-API-Key to send")
    ap.add_argument("--clients", default="1,4", help="comma-separated numbers of concurrent clients (default 1,4)")
    ap.add_argument("--requests", type=int, default=40, help="requests per endpoint (default 40)")
    ap.add_argument("--compute-threads", type=int, help="LIDARTOUCH_COMPUTE_THREADS of the server it starts")
    ap.add_argument("--only", help="comma-separated endpoints to load (depth, pose, sparse-depth)")
    ap.add_argument("--upload", choices=["png", "raw"], default="png",
                    help="depth requests with the KITTI files (png, default) or raw pixels + sparse depth (raw)")
    ap.add_argument("--burst", type=int, help="N clients, one depth request each at the same instant")
    ap.add_argument("--soak", type=int, help="N requests, depth and pose alternating, from --clients' first count")
    args = ap.parse_args()
    headers = {"X-API-Key": args.api_key} if args.api_key else {}
    files = inputs()
    args.failed = 0
    if args.url:
        rows = load_server(args.url, args, headers, files)
        return report(rows, args.url) if rows else args.failed
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = args.checkpoint
        if args.model:
            arch, size = args.model.split("@")
            h, w = (int(v) for v in size.split("x"))
            checkpoint = str(untrained_checkpoint(arch, h, w, Path(tmp) / "model.pt"))
        servers = [("pytorch", checkpoint)]
        if args.onnx and checkpoint:
            onnx_path = Path(tmp) / "model.onnx"
            subprocess.run([sys.executable, "-m", "api.cli.main", "export", "--checkpoint", checkpoint, "--out",
                            str(onnx_path)], cwd=REPO, check=True)
            servers.append(("onnxruntime", str(onnx_path)))
        rows = []
        for backend, path in servers:
            proc, url = start_server(path, args.compute_threads)
            try:
                rows += [[backend, *r] for r in load_server(url, args, headers, files)]
            finally:
                proc.terminate()
                proc.wait(60)
        return report(rows, "started here", backend_column=True) if rows else args.failed


def load_server(url: str, args: argparse.Namespace, headers: dict, files: dict) -> list[list]:
    """The table rows of every endpoint and client count against the server at ``url`` (``files``: what
    :func:`inputs` returns); with --burst or --soak, their tables instead (and no rows)."""
    client_counts = [int(n) for n in args.clients.split(",")]
    with httpx.Client(base_url=url, timeout=60, headers=headers) as c:
        has_model = any(m["name"] == "default" for m in c.get("/v1/models").json()["models"])
        eps = endpoints(files, has_model, args.upload)
        if args.burst or args.soak:
            depth_pose = [e for e in eps if e.name in ("depth", "pose")]
            for ep in depth_pose:
                run_load(url, ep, 1, 2, headers)  # warm-up
            if args.burst:
                args.failed = burst(url, depth_pose[0], args.burst, headers)
            if args.soak:
                args.failed = soak(url, depth_pose, args.soak, client_counts[0], headers) or args.failed
            return []
        if args.only:
            eps = [e for e in eps if e.name in args.only.split(",")]
        rows = []
        for ep in eps:
            run_load(url, ep, 1, 2, headers)  # warm-up: first SIFT / first forward pass
            for clients in client_counts:
                rows.append(_row(url, ep, clients, args.requests, headers, c))
        return rows


HEADER = ["endpoint", "clients", "requests", "errors", "503", "req/s", "p50 ms", "p99 ms", "compute p50 ms",
          "queue p50 ms", "API p50 ms", "transport p50 ms", "outside %", "RSS before MB", "RSS after MB"]


def report(rows: list[list], where: str, backend_column: bool = False) -> int:
    print(f"server {where}  ({os.cpu_count()} CPUs here); compute = the model (depth) / SIFT + PnP (pose) / "
          "projection (sparse-depth); queue = waiting for a compute thread or the model; API = server time - queue - "
          "compute; transport = client - server; outside % = (p50 - compute p50) / compute p50")
    print_table(rows, (["backend"] if backend_column else []) + HEADER)
    errors = HEADER.index("errors") + (1 if backend_column else 0)
    return 1 if any(int(r[errors]) for r in rows) else 0


def _row(url: str, ep: Endpoint, clients: int, requests: int, headers: dict, c: httpx.Client) -> list:
    before = rss_mb(c)
    t0 = time.perf_counter()
    samples = run_load(url, ep, clients, requests, headers)
    wall = time.perf_counter() - t0
    after = rss_mb(c)
    ok = [s for s in samples if s.ok]
    lat = [s.latency_s * 1000 for s in ok]
    api = [s.total_ms - s.queue_ms - s.compute_ms for s in ok]
    transport = [s.latency_s * 1000 - s.total_ms for s in ok]
    compute = _p([s.compute_ms for s in ok], 50)
    outside = 100 * (_p(lat, 50) - compute) / compute
    refused = sum(s.refused for s in samples)
    return [ep.name, clients, len(samples), len(samples) - len(ok) - refused, refused, f"{len(ok) / wall:.2f}",
            f"{_p(lat, 50):.1f}", f"{_p(lat, 99):.1f}", f"{compute:.1f}", f"{_p([s.queue_ms for s in ok], 50):.1f}",
            f"{_p(api, 50):.1f}", f"{_p(transport, 50):.1f}", f"{outside:.0f}", f"{before:.0f}", f"{after:.0f}"]


if __name__ == "__main__":
    sys.exit(main())
