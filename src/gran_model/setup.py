from glob import glob

from setuptools import find_packages, setup

PACKAGE = "gran_model"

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
    description="PCA subspace and GNS-style graph neural network of the reduced granular dynamics: training, evaluation, model node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "train = gran_model.train_cli:main",
            "evaluate = gran_model.evaluate_cli:main",
            "model_node = gran_model.model_node:main",
        ],
    },
)
