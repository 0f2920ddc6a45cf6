from glob import glob

from setuptools import find_packages, setup

PACKAGE = "gran_ddp"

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
    description="DDP / iLQR on the learned subspace dynamics: solver, granular system, targets, offline planner and planner node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "plan = gran_ddp.plan_cli:main",
            "make_targets = gran_ddp.targets_cli:main",
            "ddp_node = gran_ddp.ddp_node:main",
            "onpolicy = gran_ddp.onpolicy_cli:main",
            "tune = gran_ddp.tune_cli:main",
            "tuning_report = gran_ddp.tuning_report_cli:main",
            "own_motion = gran_ddp.own_motion_cli:main",
        ],
    },
)
