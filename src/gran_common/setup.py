from glob import glob

from setuptools import find_packages, setup

PACKAGE = "gran_common"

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
    description="Pure helpers shared by the granular-control packages: PointCloud2 and numpy, rosbags typestore with gran_msgs, episode bags, topic names.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
        ],
    },
)
