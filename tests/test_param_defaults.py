"""Each node's YAML defaults (src/<pkg>/config/*.yaml) are the node's own ParamSpec
defaults: one value per parameter, so that `--params-file` and a bare `ros2 run` agree."""
from __future__ import annotations

import importlib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
NODES = [("gran_ddp.ddp_node", "src/gran_ddp/config/ddp_node.yaml", "ddp_node"),
         ("gran_model.model_node", "src/gran_model/config/model_node.yaml", "model_node"),
         ("gran_sim.sim_node", "src/gran_sim/config/sim.yaml", "sim_node")]


@pytest.mark.parametrize(("module", "yaml_file", "node"), NODES)
def test_yaml_defaults_equal_the_param_specs(module, yaml_file, node):
    specs = {s.name: s.default for s in importlib.import_module(module).SPECS}
    params = yaml.safe_load((ROOT / yaml_file).read_text())[node]["ros__parameters"]
    unknown = sorted(set(params) - set(specs))
    assert not unknown, f"{yaml_file}: parameters the node does not declare: {unknown}"
    differ = {k: (v, specs[k]) for k, v in params.items()
              if not (v == specs[k] and type(v) is type(specs[k]))}
    assert not differ, f"{yaml_file}: (yaml, ParamSpec) defaults differ: {differ}"
