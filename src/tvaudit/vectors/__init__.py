"""Task vectors and edits: operators, streaming execution, in-place apply/revert, geometry."""

from tvaudit.vectors.apply import EditPlan, InPlaceEdit, VectorCache, apply_inplace, edit_to_file, plan_edit
from tvaudit.vectors.geometry import Geometry, component_norms, cosine_matrix
from tvaudit.vectors.registry import operator_names
from tvaudit.vectors.reversibility import reversibility
from tvaudit.vectors.spec import (
    AddSpec,
    ComposeSpec,
    DareSpec,
    EditSpec,
    NegateSpec,
    ProjectSpec,
    RandomSpec,
    ReplaceSpec,
    SequentialNegateSpec,
    Step,
    TiesSpec,
    load_spec,
    parse_spec,
)
from tvaudit.vectors.taskvector import write_task_vector
from tvaudit.vectors.writer import StreamingSafetensorsWriter, manifest_path

__all__ = [
    "AddSpec", "ComposeSpec", "DareSpec", "EditPlan", "EditSpec", "Geometry", "InPlaceEdit", "NegateSpec",
    "ProjectSpec", "RandomSpec", "ReplaceSpec", "SequentialNegateSpec", "Step", "StreamingSafetensorsWriter", "TiesSpec",
    "VectorCache", "apply_inplace", "component_norms", "cosine_matrix", "edit_to_file", "load_spec",
    "manifest_path", "operator_names", "parse_spec", "plan_edit", "reversibility",
    "write_task_vector",
]
