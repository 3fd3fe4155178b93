"""Lazy, per-tensor access to checkpoints in the layouts people have."""

from tvaudit.weights.components import (
    ComponentMap,
    Rule,
    builtin_component_map,
    component_map_for,
    parse_layers,
)
from tvaudit.weights.composite import PrefixedSource
from tvaudit.weights.layouts import LeRobotPolicy, as_source, detect_layout, open_checkpoint
from tvaudit.weights.lora import LoraAdapter, LoraModule
from tvaudit.weights.pt import PtFile, load_pt_state_dict
from tvaudit.weights.source import (
    DictSource,
    SafetensorsFile,
    ShardedSafetensors,
    TensorInfo,
    TensorSource,
    read_safetensors_header,
)
from tvaudit.weights.task_vector import ExpertWeights, TaskVectorSource, open_expert, open_task_vector

__all__ = [
    "ComponentMap",
    "DictSource",
    "ExpertWeights",
    "LeRobotPolicy",
    "LoraAdapter",
    "LoraModule",
    "PrefixedSource",
    "PtFile",
    "Rule",
    "SafetensorsFile",
    "ShardedSafetensors",
    "TaskVectorSource",
    "TensorInfo",
    "TensorSource",
    "builtin_component_map",
    "as_source",
    "component_map_for",
    "detect_layout",
    "load_pt_state_dict",
    "open_checkpoint",
    "open_expert",
    "open_task_vector",
    "parse_layers",
    "read_safetensors_header",
]
