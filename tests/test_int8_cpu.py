"""The int8 target chosen by the CPU's own flags (learn.deploy.int8_cpu): 8-bit weights only where x86 int8
sums are int32 (VNNI, AMX), 7-bit elsewhere; and the warning of an 8-bit file on a CPU without VNNI,
from predict and the service (the CPU's flags read from a cpuinfo file the test writes). The export's
choice on this CPU and the accuracy it reaches: tests/test_export.py."""

from __future__ import annotations

import pytest

from api.cli.main import main
from api.service.settings import Settings
from api.service.state import ServiceState
from learn.deploy import int8_cpu
from learn.deploy.inference import DepthPredictor
from learn.deploy.int8_cpu import choose_target, mismatch_warning, parse_cpuinfo, reduce_range
from learn.deploy.quantize import quantize_int8

# The first processor of /proc/cpuinfo of two 2-core machines this project runs on (flags shortened to the
# int8-relevant ones and their neighbours, as the kernel writes them).
EPYC_AVX2 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC
flags\t\t: fpu sse sse2 ssse3 fma sse4_1 sse4_2 avx f16c avx2 bmi1 bmi2 sha_ni vaes vpclmulqdq rdpid fsrm

processor\t: 1
model name\t: AMD EPYC
flags\t\t: fpu sse sse2 avx avx2 avx512_vnni
"""
XEON_AMX = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz
flags\t\t: fpu sse sse2 avx avx2 avx512f avx512bw avx512_vnni avx_vnni avx512_bf16 amx_bf16 amx_tile amx_int8
"""
# AVX-512 without VNNI (Skylake-SP): its int8 kernels saturate as AVX2's do.
XEON_SKYLAKE = """model name\t: Intel(R) Xeon(R) Gold 6148 CPU @ 2.40GHz
flags\t\t: fpu sse sse2 avx avx2 avx512f avx512dq avx512cd avx512bw avx512vl
"""


def test_the_target_follows_the_cpus_own_flags() -> None:
    epyc = parse_cpuinfo(EPYC_AVX2, "x86_64")
    # The first processor only: the second's (made-up) avx512_vnni is not read.
    assert epyc.name == "AMD EPYC" and "avx2" in epyc.flags and "avx512_vnni" not in epyc.flags
    assert not epyc.vnni and choose_target("auto", epyc) == "portable"
    assert epyc.describe() == "AMD EPYC (x86_64, no VNNI)"
    xeon = parse_cpuinfo(XEON_AMX, "x86_64")
    assert xeon.vnni and choose_target("auto", xeon) == "vnni"
    assert xeon.describe().endswith("(x86_64, VNNI: amx_int8, avx512_vnni, avx_vnni)")
    assert choose_target("auto", parse_cpuinfo(XEON_SKYLAKE, "x86_64")) == "portable"
    # Flags that cannot be read (off Linux) or another architecture: the setting right everywhere.
    assert choose_target("auto", parse_cpuinfo("", "x86_64")) == "portable"
    assert choose_target("auto", parse_cpuinfo(XEON_AMX, "aarch64")) == "portable"
    # Asked for explicitly: as asked, on either CPU.
    for cpu in (epyc, xeon):
        assert choose_target("portable", cpu) == "portable" and choose_target("vnni", cpu) == "vnni"
    with pytest.raises(ValueError, match="int8 target must be auto, vnni or portable, got 'int4'"):
        choose_target("int4", xeon)
    assert reduce_range("portable") and not reduce_range("vnni")


def test_this_cpu_is_read_from_its_cpuinfo(tmp_path, monkeypatch) -> None:
    path = tmp_path / "cpuinfo"
    path.write_text(XEON_AMX)
    monkeypatch.setattr(int8_cpu, "CPU_INFO", path)
    monkeypatch.setattr(int8_cpu, "MACHINE", "x86_64")
    assert int8_cpu.this_cpu().vnni
    path.write_text(EPYC_AVX2)
    assert int8_cpu.this_cpu() == parse_cpuinfo(EPYC_AVX2, "x86_64")
    monkeypatch.setattr(int8_cpu, "CPU_INFO", tmp_path / "missing")
    assert int8_cpu.this_cpu().flags == frozenset()


def test_an_8_bit_file_on_a_cpu_without_vnni_is_warned_of_in_one_line() -> None:
    epyc, xeon = parse_cpuinfo(EPYC_AVX2, "x86_64"), parse_cpuinfo(XEON_AMX, "x86_64")
    made = {"target": "vnni", "made_on": xeon.describe()}
    line = mismatch_warning(made, epyc, "model.int8.onnx")
    assert line is not None and "\n" not in line
    assert line.startswith("warning: model.int8.onnx is int8 made for CPUs with VNNI")
    assert xeon.describe() in line and epyc.describe() in line and "--int8-target portable" in line
    # A file written before targets existed has 8-bit weights: warned of too.
    assert mismatch_warning({"drive": "d"}, epyc, "old.onnx").startswith("warning: old.onnx is int8 made for")
    assert mismatch_warning(made, xeon, "model.int8.onnx") is None
    assert mismatch_warning({"target": "portable"}, epyc, "model.int8.onnx") is None
    assert mismatch_warning(made, parse_cpuinfo("", "aarch64"), "model.int8.onnx") is None


def test_an_int8_file_for_vnni_cpus_is_warned_of_once_on_a_cpu_without(exported, real_drive, tmp_path, monkeypatch,
                                                                       capsys, caplog) -> None:
    fp32_file = exported("monodepth2l").path
    made = tmp_path / "vnni.int8.onnx"
    # 8-bit weights asked for whatever this CPU is (the accuracy is not what is tested here).
    report = quantize_int8(fp32_file, made, DepthPredictor.load(fp32_file), real_drive, 2, tolerance=1.0, rounds=0,
                           target="vnni")
    assert report.target == "vnni" and report.weight_bits == 8
    # Refused on a CPU without VNNI, the refusal says what to ask for instead.
    with pytest.raises(ValueError, match=r"target vnni, on AMD EPYC \(x86_64, no VNNI\)\).*not written.*this CPU has "
                                         r"no VNNI, where 8-bit weights saturate: --int8-target portable"):
        quantize_int8(fp32_file, tmp_path / "refused.onnx", DepthPredictor.load(fp32_file), real_drive, 1,
                      tolerance=1e-9, rounds=0, target="vnni", cpu=parse_cpuinfo(EPYC_AVX2, "x86_64"))
    assert not (tmp_path / "refused.onnx").exists()
    cpuinfo = tmp_path / "cpuinfo"
    monkeypatch.setattr(int8_cpu, "CPU_INFO", cpuinfo)
    monkeypatch.setattr(int8_cpu, "MACHINE", "x86_64")
    image = real_drive.path / "image_02" / "data" / "0000000010.png"
    scan = real_drive.path / "velodyne_points" / "data" / "0000000010.bin"
    args = ["predict", "--checkpoint", str(made), "--image", str(image), "--scan", str(scan), "--calib",
            str(real_drive.path.parent), "--out", str(tmp_path / "depth.png")]
    for text, warned in ((EPYC_AVX2, True), (XEON_AMX, False)):
        cpuinfo.write_text(text)
        capsys.readouterr()
        assert main(args) == 0
        lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]
        if warned:
            assert len(lines) == 1 and lines[0] == DepthPredictor.load(made).warning
            assert f"{made.name} is int8 made for CPUs with VNNI" in lines[0] and "AMD EPYC" in lines[0]
        else:
            assert lines == [] and DepthPredictor.load(made).warning is None
    # The service logs it once as it loads the model.
    cpuinfo.write_text(EPYC_AVX2)
    caplog.clear()
    with caplog.at_level("WARNING", logger="lidartouch.service"):
        ServiceState.open(Settings(checkpoint=made, compute_threads=2))
    assert [r.getMessage() for r in caplog.records if "made for CPUs with VNNI" in r.getMessage()] == [
        DepthPredictor.load(made).warning]
