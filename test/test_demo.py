"""`corr-transfer demo --quick`, the main job's short form, as a user runs it."""

import os
import shutil
import subprocess
import sys

EXE = shutil.which("corr-transfer", path=os.path.dirname(sys.executable)) or "corr-transfer"


def test_quick_demo_writes_a_report_with_table_i(tmp_path):
    out, cache = tmp_path / "report", tmp_path / "cache"
    proc = subprocess.run([EXE, "demo", "--quick", "--out", str(out), "--cache", str(cache), "--no-progress"],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = (out / "README.md").read_text()
    assert "## C: different complexity" in report and "| 1 | 30 |" in report and "| 4 | 60 |" in report
    assert "| promp | base |" in report and "## Run time" in report
    # The goals table says, per goal, what was achieved and by how much a missed one is missed.
    assert "## Goals" in report and "| C: mean direction error, target base | < 2 deg |" in report
    assert "| run time (--quick) | < 120 s |" in report
    for name in ("C_blend.safetensors", "C_blend.loss.png", "C_base_to_grasp_arm.png"):
        assert (out / name).is_file(), name
    # The bags it trained from are real rosbag2 MCAP bags, cached for the next run.
    bags = list(cache.glob("experiment_C_*/train/*/metadata.yaml"))
    assert len(bags) == 7
