"""The depth networks side by side: size, inference speed, memory and training-step time.

For Monodepth2, Monodepth2-L and the depth-completion networks of the paper (LiDARTouch-S2D, -NLSPN,
-ACMNet, -SAN): parameters (beside the count of the original implementation, docs/training.md),
forward ms per frame (batch 1, eval mode, no gradient) at 96x320, 192x640 and 384x1280 in fp32 and in
the default fast path (channels-last + bf16 autocast where the CPU computes bf16 natively), the peak
resident memory of those forwards, and the ms of one training step (forward, a loss on every output,
backward, Adam) at 96x320, batch 4, both ways. Inputs are random images with a 4-beam-like sparse
depth (4 rows, every third column). Each network runs in its own process, one after the other, so
the peak memory is its own and no two runs share the CPUs. CUDA rows too when a GPU is present.

    python bench/architectures.py [--archs monodepth2l,acmnet] [--repeat 3] [--skip-large]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
from functools import partial
from pathlib import Path

import torch
from common import median_ms

from geoservice import jsonio
from learn.networks.depth_net import ARCHS, DISPLAY_NAMES, build_depth_net
from learn.precision import autocast, autocast_dtype, precision_name

SIZES = ((96, 320), (192, 640), (384, 1280))
# Each network is built with the body it has in the paper (S2D and NLSPN: ResNet-34, the registry's
# default). The original parameter counts, millions (docs/training.md; Monodepth2's from its
# ResNet-18 encoder and decoder).
ORIGINAL_M = {"monodepth2": 14.3, "monodepth2l": None, "s2d": 26.1, "nlspn": 26.2, "acmnet": 4.94, "san": None}


def inputs(batch: int, h: int, w: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random images, a 4-beam-like sparse depth and KITTI-like intrinsics at (h, w)."""
    g = torch.Generator().manual_seed(0)
    image = torch.rand(batch, 3, h, w, generator=g)
    sparse = torch.zeros(batch, 1, h, w)
    rows = torch.linspace(h * 0.45, h * 0.8, 4).long()
    sparse[:, :, rows, ::3] = 3.0 + 60.0 * torch.rand(batch, 1, 4, len(range(0, w, 3)), generator=g)
    K = torch.tensor([[0.58 * w, 0.0, 0.5 * w], [0.0, 1.92 * h, 0.5 * h], [0.0, 0.0, 1.0]]).expand(batch, 3, 3)
    return image.to(device), sparse.to(device), K.to(device)


def device_ms(fn, repeat: int, device: torch.device) -> float:
    """bench/common.median_ms, synchronised on a GPU."""
    return median_ms(fn, repeat, torch.cuda.synchronize if device.type == "cuda" else None)


def peak_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated() / 2 ** 20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(arch: str, device_name: str, repeat: int, sizes) -> dict:
    """Every figure of one network on one device (run in a child process)."""
    device = torch.device(device_name)
    torch.manual_seed(0)
    net = build_depth_net(arch).to(device)
    fast = autocast_dtype("auto", device)
    row = {"arch": arch, "params_m": sum(p.numel() for p in net.parameters()) / 1e6,
           "fast": precision_name(fast), "forward": {}, "train": {}}
    base_mb = peak_mb(device)

    def forward(model, x, s, K, dtype):
        with torch.inference_mode(), autocast(device, dtype):
            model(x, s, K)

    net.eval()
    for h, w in sizes:
        x, s, K = inputs(1, h, w, device)
        fp32 = device_ms(partial(forward, net, x, s, K, None), repeat, device)
        net = net.to(memory_format=torch.channels_last)
        fastest = device_ms(partial(forward, net, x, s, K, fast), repeat, device)
        net = net.to(memory_format=torch.contiguous_format)
        row["forward"][f"{h}x{w}"] = (fp32, fastest)
    row["peak_mb"] = peak_mb(device)
    row["base_mb"] = base_mb
    net.train()
    x, s, K = inputs(4, 96, 320, device)
    for label, dtype, fmt in (("fp32", None, torch.contiguous_format), ("fast", fast, torch.channels_last)):
        model = net.to(memory_format=fmt)
        opt = torch.optim.Adam(model.parameters(), lr=1e-5)

        def step(model=model, opt=opt, dtype=dtype):
            with autocast(device, dtype):
                disps = model(x, s, K)
            loss = sum(d.float().mean() for d in disps)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        row["train"][label] = device_ms(step, repeat, device)
    return row


def run_child(arch: str, device: str, args) -> dict:
    cmd = [sys.executable, __file__, "--child", arch, "--device", device, "--repeat", str(args.repeat)]
    if args.skip_large:
        cmd.append("--skip-large")
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=Path(__file__).parent)
    return json.loads(out.stdout.strip().splitlines()[-1])


def print_table(rows: list[dict], device: str, sizes) -> None:
    fast = rows[0]["fast"]
    fast_label = "fp32" if fast == "fp32" else f"cl+{fast}"
    print(f"\n{device}: forward ms per frame (batch 1) as fp32 / {fast_label}; peak resident memory of the forwards "
          f"(above the process after start-up); training step at 96x320, batch 4")
    head = f"{'network':16s} {'params M':>9s} {'original':>9s}"
    for h, w in sizes:
        head += f" {f'{h}x{w} ms':>17s}"
    head += f" {'peak MB':>8s} {'train ms fp32':>14s} {f'train ms {fast_label}':>16s}"
    print(head)
    for r in rows:
        orig = ORIGINAL_M[r["arch"]]
        line = f"{DISPLAY_NAMES[r['arch']]:16s} {r['params_m']:9.2f} {'-' if orig is None else f'{orig:.2f}':>9s}"
        for h, w in sizes:
            a, b = r["forward"][f"{h}x{w}"]
            line += f" {f'{a:.0f} / {b:.0f}':>17s}"
        line += f" {r['peak_mb'] - r['base_mb']:8.0f} {r['train']['fp32']:14.0f} {r['train']['fast']:16.0f}"
        print(line, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--archs", default=",".join(ARCHS), help="comma-separated (default: all)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per figure, after one warm-up (median)")
    ap.add_argument("--skip-large", action="store_true", help="leave out 384x1280")
    ap.add_argument("--device", default="cpu", help=argparse.SUPPRESS)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    sizes = SIZES[:2] if args.skip_large else SIZES
    if args.child:
        print(jsonio.dumps(measure(args.child, args.device, args.repeat, sizes)))
        return
    archs = [a for a in args.archs.split(",") if a]
    unknown = set(archs) - set(ARCHS)
    if unknown:
        sys.exit(f"unknown networks {sorted(unknown)}; allowed: {', '.join(ARCHS)}")
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads")
    for device in devices:
        rows = []
        for arch in archs:
            rows.append(run_child(arch, device, args))
        print_table(rows, device, sizes)


if __name__ == "__main__":
    main()
