from glob import glob

from setuptools import find_packages, setup

PACKAGE = "gran_eval"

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
    description="Recording, replay and evaluation (RMSE, Chamfer, EMD, report) of granular-control runs, and the closed-loop demo.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "record = gran_eval.record:main",
            "play = gran_eval.play:main",
            "evaluate = gran_eval.evaluate_cli:main",
            "closed_loop = gran_eval.closed_loop:main",
            "suite = gran_eval.suite:main",
            "settle = gran_eval.settle:main",
            "target_baselines = gran_eval.target_baselines:main",
            "results = gran_eval.results:main",
            "compare_results = gran_eval.results_compare:main",
        ],
    },
)
