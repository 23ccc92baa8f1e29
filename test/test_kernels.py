"""The numeric libraries' CPU kernels are pinned to their AVX2 paths, so figures do not depend on the CPU."""

import os
import re
import subprocess
import sys
from pathlib import Path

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


@pytest.mark.parametrize("flags, machine", [("avx sse4_2", "x86_64"), ("avx2", "x86_64"), ("avx avx2 fma", "aarch64")])
def test_pins_nothing_where_the_avx2_path_does_not_exist(tmp_path, monkeypatch, flags, machine):
    # Forcing an AVX2 kernel on a CPU without it would stop the program on an illegal instruction.
    monkeypatch.setattr("platform.machine", lambda: machine)
    env: dict[str, str] = {}
    assert pin_cpu_kernels(env, _cpuinfo(tmp_path, flags)) == {} and env == {}
    assert not cpu_has_avx2(str(tmp_path / "missing"))


def _fresh_python(code: str, tmp_path: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k not in PINNED}
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), env.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_importing_corr_transfer_changes_nothing_in_the_process(tmp_path):
    code = (
        "import os, corr_transfer, corr_transfer.kernels, corr_transfer.model.training; "
        "print([k for k in corr_transfer.kernels.PINNED if k in os.environ])"
    )
    assert _fresh_python(code, tmp_path).strip() == "[]"


def test_the_console_scripts_pin_the_kernels_before_their_command_loads_torch(tmp_path):
    """A console script's entry point (setup.py -> corr_transfer.entry_points) pins first, then imports the
    command's module: a stand-in module here, which imports torch at its top as every command does."""
    (tmp_path / "stand_in_command.py").write_text(
        "import os\nimport torch\n\n\ndef main():\n"
        "    print(torch.backends.cpu.get_cpu_capability(), os.environ.get('MKL_CBWR'))\n"
    )
    out = _fresh_python("from corr_transfer import entry_points; entry_points._run('stand_in_command')", tmp_path)
    if cpu_has_avx2():
        assert out.split() == ["AVX2", "AVX2,STRICT"]
    else:
        assert out.split()[1] == "None"
    setup = (Path(__file__).resolve().parent.parent / "setup.py").read_text()
    console = setup.split('"console_scripts": [', 1)[1].split("]", 1)[0]  # not the other entry-point groups
    scripts = re.findall(r'"([\w-]+) = ([\w.]+):(\w+)"', console)
    assert scripts and all(module == "corr_transfer.entry_points" for _, module, _ in scripts), scripts
    from corr_transfer import entry_points

    assert all(callable(getattr(entry_points, function)) for _, _, function in scripts)
