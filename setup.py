from glob import glob

from setuptools import find_packages, setup

package_name = "yaw_retuner"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/models",
         sorted(glob("models/*.pt") + glob("models/*.json") + glob("models/*.md"))),
        ("share/" + package_name + "/config", sorted(glob("config/*.yaml"))),
        ("share/" + package_name + "/config/vehicles", sorted(glob("config/vehicles/*.yaml"))),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="Giulia Ferrante",
    maintainer_email="giulia.ferrante@yawretuner.dev",
    description="Learned run-time re-tuning of a car's yaw-rate PI controller (ROS 2 Jazzy).",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "yaw-retuner = yaw_retuner.cli:main",
            "plant = yaw_retuner.nodes.plant:main",
            "reference = yaw_retuner.nodes.reference:main",
            "controller = yaw_retuner.nodes.controller:main",
            "tuner = yaw_retuner.nodes.tuner:main",
            "recorder = yaw_retuner.nodes.recorder:main",
        ],
    },
)
