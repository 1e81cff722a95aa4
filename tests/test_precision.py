"""The precision convention: bf16 where the CPU has bf16 matrix units, from its flags; an override."""

import os
import subprocess
import sys

import pytest

from perfcap import config

FLAGS = "fpu sse sse2 avx2 avx512f avx512bw avx512vl"
XEON_AMX = f"model name\t: Intel(R) Xeon(R) Platinum\nflags\t\t: {FLAGS} avx512_bf16 amx_bf16 amx_tile\n"
EPYC = f"model name\t: AMD EPYC\nflags\t\t: {FLAGS} avx512_bf16 avx512_vnni\n"
XEON_AVX512 = f"model name\t: Intel(R) Xeon(R) Gold\nflags\t\t: {FLAGS} avx512_vnni\n"


def test_bf16_units_read_from_the_flags_line_only():
    assert config.bf16_units(XEON_AMX) == "AMX"
    assert config.bf16_units(EPYC) == "AVX-512 BF16"
    assert config.bf16_units(XEON_AVX512) == "no bf16 units"
    # A model name that mentions a flag is not a flag.
    assert config.bf16_units("model name\t: amx_bf16 avx512_bf16 lookalike\nflags\t\t: sse2\n") == "no bf16 units"
    assert config.bf16_units("") == "no bf16 units"


@pytest.mark.parametrize("info, fast", [(XEON_AMX, True), (EPYC, True), (XEON_AVX512, False)])
def test_precision_follows_the_units_and_the_override_wins(monkeypatch, info, fast):
    monkeypatch.setattr(config, "_cpu_info", lambda: info)
    monkeypatch.delenv("PERFCAP_PRECISION", raising=False)
    assert config.cpu_has_fast_bf16() is fast
    assert config.cpu_name().endswith(f"({config.bf16_units(info)})")
    monkeypatch.setenv("PERFCAP_PRECISION", "fp32")
    assert config.cpu_has_fast_bf16() is False
    monkeypatch.setenv("PERFCAP_PRECISION", "BF16")
    assert config.cpu_has_fast_bf16() is True
    monkeypatch.setenv("PERFCAP_PRECISION", "auto")
    assert config.cpu_has_fast_bf16() is fast


def test_a_precision_it_does_not_know_is_one_clear_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "perfcap", "body", "demo", "-o", str(tmp_path / "demo")],
                       capture_output=True, text=True, env={**os.environ, "PERFCAP_PRECISION": "fp16"})
    assert r.returncode == 2 and "PERFCAP_PRECISION must be bf16, fp32 or auto (got 'fp16')" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "demo").exists()
