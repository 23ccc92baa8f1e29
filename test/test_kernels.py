"""The numeric libraries' CPU kernels are pinned to their AVX2 paths, so figures do not depend on the CPU."""

import os
import subprocess
import sys

import pytest

from corr_transfer.kernels import PINNED, cpu_has_avx2, cpu_model, pin_cpu_kernels


def _cpuinfo(tmp_path, flags: str):
    path = tmp_path / "cpuinfo"
    path.write_text(f"processor\t: 0\nmodel name\t: Some CPU 9000\nflags\t\t: fpu sse2 {flags}\n\n")
    return str(path)


def test_pins_every_library_on_an_avx2_cpu_but_keeps_what_the_user_set(tmp_path, monkeypatch):
    monkeypatch.setattr("platform.machine", lambda: "x86_64")
    env = {"MKL_CBWR": "AUTO"}
    added = pin_cpu_kernels(env, _cpuinfo(tmp_path, "avx avx2 fma"))
    assert env["MKL_CBWR"] == "AUTO" and "MKL_CBWR" not in added
    assert {k: env[k] for k in PINNED if k != "MKL_CBWR"} == added
    assert added["ATEN_CPU_CAPABILITY"] == "avx2" and added["OPENBLAS_CORETYPE"] == "Haswell"
    assert cpu_model(_cpuinfo(tmp_path, "")) == "Some CPU 9000"


@pytest.mark.parametrize("flags, machine", [("avx sse4_2", "x86_64"), ("avx2", "x86_64"),
                                            ("avx avx2 fma", "aarch64")])
def test_pins_nothing_where_the_avx2_path_does_not_exist(tmp_path, monkeypatch, flags, machine):
    # Forcing an AVX2 kernel on a CPU without it would stop the program on an illegal instruction.
    monkeypatch.setattr("platform.machine", lambda: machine)
    env: dict[str, str] = {}
    assert pin_cpu_kernels(env, _cpuinfo(tmp_path, flags)) == {} and env == {}
    assert not cpu_has_avx2(str(tmp_path / "missing"))


def test_importing_corr_transfer_first_gives_torch_the_pinned_kernels():
    """In a fresh process, as the console scripts start: corr_transfer, then torch."""
    code = ("import os, corr_transfer, torch; "
            "print(torch.backends.cpu.get_cpu_capability(), os.environ.get('MKL_CBWR'))")
    env = {k: v for k, v in os.environ.items() if k not in PINNED}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    if cpu_has_avx2():
        assert out.stdout.split() == ["AVX2", "AVX2,STRICT"]
    else:
        assert out.stdout.split()[1] == "None"
