from glob import glob

from setuptools import find_packages, setup

PACKAGE = "gran_sim"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="Granular Control Maintainers",
    maintainer_email="maintainers@granular-control.org",
    description="2D MLS-MPM simulator of sand in a rigid open box (NGF and Drucker-Prager), dataset generator and simulator node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "sim_node = gran_sim.sim_node:main",
            "generate_dataset = gran_sim.generate_dataset:main",
        ],
    },
)
