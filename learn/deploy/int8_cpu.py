"""Which int8 weights a CPU computes right, from the CPU's own flags.

ONNX Runtime's u8 x s8 kernels on x86 CPUs without VNNI multiply pairs of uint8 activations and int8
weights into int16 sums that saturate (``vpmaddubsw``: 255 x 128 x 2 > 32767), so a model with full
8-bit weights can give wrong depth there (microsoft/onnxruntime issues 5849, 6004). Its quantiser's
``reduce_range`` (7-bit weights: 255 x 64 x 2 < 32767) never saturates, on any CPU. CPUs with VNNI
(``avx512_vnni``, ``avx_vnni``) or AMX sum in int32 and take the full 8 bits.

Two targets: "vnni" (8-bit weights, for CPUs with VNNI or AMX) and "portable" (7-bit weights, right on
every CPU). ``auto`` picks "vnni" only where this CPU says it has VNNI.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

Target = Literal["vnni", "portable"]
TARGETS: tuple[Target, ...] = ("vnni", "portable")
# The flags (Linux /proc/cpuinfo names) of x86 CPUs whose int8 dot products sum in int32.
VNNI_FLAGS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})
X86_MACHINES = frozenset({"x86_64", "amd64", "i386", "i686"})
CPU_INFO = Path("/proc/cpuinfo")
MACHINE = platform.machine()


@dataclass(frozen=True)
class CpuInfo:
    """name: the CPU's model name; machine: its architecture (``platform.machine()``); flags: its
    feature flags (empty where they cannot be read)."""

    name: str
    machine: str
    flags: frozenset[str]

    @property
    def x86(self) -> bool:
        return self.machine.lower() in X86_MACHINES

    @property
    def vnni(self) -> bool:
        """True where the CPU says it has VNNI or AMX (int8 dot products summed in int32)."""
        return self.x86 and bool(self.flags & VNNI_FLAGS)

    def describe(self) -> str:
        """e.g. "AMD EPYC (x86_64, no VNNI)" or "Intel Xeon (x86_64, VNNI: amx_int8, avx512_vnni)"."""
        if not self.x86:
            return f"{self.name} ({self.machine})"
        found = sorted(self.flags & VNNI_FLAGS)
        return f"{self.name} ({self.machine}, {'VNNI: ' + ', '.join(found) if found else 'no VNNI'})"


def parse_cpuinfo(text: str, machine: str) -> CpuInfo:
    """The first processor of a ``/proc/cpuinfo`` text (its ``model name`` and ``flags`` lines)."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() not in fields:
            fields[key.strip()] = value.strip()
    name = fields.get("model name") or fields.get("Model") or platform.processor() or machine
    return CpuInfo(name, machine, frozenset(fields.get("flags", "").split()))


def this_cpu() -> CpuInfo:
    """The CPU this process runs on, from :data:`CPU_INFO` (no flags where it cannot be read, as off
    Linux: then "portable" is chosen)."""
    try:
        text = CPU_INFO.read_text(errors="replace")
    except OSError:
        text = ""
    return parse_cpuinfo(text, MACHINE)


def choose_target(asked: Target | Literal["auto"], cpu: CpuInfo) -> Target:
    """``asked``, or for "auto" the target ``cpu`` computes right at its best: "vnni" with VNNI, else
    "portable"."""
    if asked == "auto":
        return "vnni" if cpu.vnni else "portable"
    if asked not in TARGETS:
        raise ValueError(f"int8 target must be auto, {' or '.join(TARGETS)}, got {asked!r}")
    return asked


def reduce_range(target: Target) -> bool:
    """ONNX Runtime's ``reduce_range`` (7-bit weights) for ``target``."""
    return target == "portable"


def saturates(target: Target, cpu: CpuInfo) -> bool:
    """True where weights made for ``target`` can saturate the int8 sums of ``cpu``: 8-bit weights on an
    x86 CPU without VNNI."""
    return target == "vnni" and cpu.x86 and not cpu.vnni


def mismatch_warning(quantization: dict, cpu: CpuInfo, name: str) -> str | None:
    """One line to say that the int8 model ``name`` (its calibration summary ``quantization``) was made
    for CPUs with VNNI and runs on an x86 ``cpu`` without, where its depth can be wrong; None otherwise.
    A summary without a target was made before targets existed, with 8-bit weights: "vnni"."""
    if not saturates(quantization.get("target", "vnni"), cpu):
        return None
    made_on = quantization.get("made_on") or "a CPU with VNNI"
    return (f"warning: {name} is int8 made for CPUs with VNNI (8-bit weights, made on {made_on}); this CPU, "
            f"{cpu.describe()}, can saturate its int8 sums and give wrong depth: export it again with "
            "--int8-target portable (auto does so here), or run the fp32 export")
