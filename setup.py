"""ament_python package: installs under share/corr_transfer and lib/corr_transfer as ros2 run expects."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "corr_transfer"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/config/train", glob("config/train/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/models", glob("models/*.safetensors") + glob("models/*.yaml")),
    ],
    package_data={PACKAGE: ["datasets/*/*.npy", "datasets/*/*.md"]},
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="corr_transfer maintainers",
    maintainer_email="maintainers@corr-transfer.dev",
    description="Online cross-robot skill transfer by blended CNMP latents (ROS 2 Jazzy).",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "corr-transfer = corr_transfer.entry_points:corr_transfer",
            "recorder_node = corr_transfer.entry_points:recorder_node",
            "trainer_node = corr_transfer.entry_points:trainer_node",
            "transfer_node = corr_transfer.entry_points:transfer_node",
            "bridge_node = corr_transfer.entry_points:bridge_node",
        ],
        # `corr-transfer demo`: found by the CLI through this group (neither imports the other).
        "corr_transfer.commands": ["demo = corr_transfer.demo.command:add_to"],
    },
)
