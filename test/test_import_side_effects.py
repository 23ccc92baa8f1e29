"""Importing the package does no work: every module is imported in a fresh interpreter, and no function
of the package runs while they load (module and class bodies only: constants, definitions), no plotting
backend is chosen, no simulator is connected, no ROS context is started and torch's threads are left
as they were. Work belongs in the functions that need it (drawn test tasks, built experiments, ...)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

IMPORT_ALL = r"""
import importlib, inspect, json, os, pkgutil, sys
import torch
threads = torch.get_num_threads()
package = os.path.join(sys.argv[1], "corr_transfer")
calls = set()

def profile(frame, event, arg):
    code = frame.f_code
    if event == "call" and code.co_filename.startswith(package) and code.co_name != "<module>":
        # A function's body (a class body is not optimised); a comprehension computes a constant.
        if code.co_flags & inspect.CO_OPTIMIZED and not code.co_name.startswith("<"):
            calls.add(f"{os.path.relpath(code.co_filename, sys.argv[1])} {code.co_qualname}")

import corr_transfer
names = [m.name for m in pkgutil.walk_packages(corr_transfer.__path__, "corr_transfer.")]
sys.setprofile(profile)
for name in names:
    importlib.import_module(name)
sys.setprofile(None)
import pybullet, rclpy
print(json.dumps({
    "modules": len(names),
    "calls": sorted(calls),
    "pyplot": "matplotlib.pyplot" in sys.modules,
    "pybullet_connected": any(pybullet.isConnected(i) for i in range(8)),
    "rclpy_ok": rclpy.ok(),
    "threads_changed": torch.get_num_threads() != threads,
}))
"""


# What may run at import, and why it is not work: constants looked up or put together.
CONSTANTS = {
    "corr_transfer/data/bags.py _t",  # the rosbags message classes of BAG_TYPES, looked up by name
    "corr_transfer/data/bags.py qos_profile",  # the QoS records SENSOR_QOS and LATCHED_QOS
    "corr_transfer/sim/experiment_base.py Experiment.__init__",  # EXPERIMENTS: three empty instances
    "corr_transfer/model/search_space.py Searched.text",  # SPACE: each searched setting's sentence
    "corr_transfer/model/search_space.py _number",  # (a number in that sentence)
    "corr_transfer/nodes/common.py diagnostics_period_field",  # a pydantic field in the parameter classes
}


def test_importing_every_module_runs_nothing_of_the_package():
    proc = subprocess.run(
        [sys.executable, "-c", IMPORT_ALL, str(REPO)], capture_output=True, text=True, timeout=300, cwd=REPO
    )
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout.splitlines()[-1])
    assert found["modules"] > 50
    ran = [call for call in found["calls"] if call not in CONSTANTS]
    assert ran == [], "functions of the package ran at import:\n" + "\n".join(ran)
    assert not found["pyplot"], "matplotlib.pyplot imported (it chooses a backend)"
    assert not found["pybullet_connected"] and not found["rclpy_ok"] and not found["threads_changed"]
