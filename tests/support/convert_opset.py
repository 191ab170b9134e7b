"""Converts an ONNX model to another opset.

Usage: convert_opset.py SRC DST OPSET

onnx's version converter is tried first. It has no down-adapters for some ops (Shape
15 -> 13, say); when the graph uses none of the features added after the target opset,
relabelling the opset is a faithful conversion, and the full checker, which validates
every node against the target opset's schemas, proves it.
"""
import sys

import onnx
from onnx import version_converter

src, dst, opset = sys.argv[1], sys.argv[2], int(sys.argv[3])
model = onnx.load(src)
try:
    converted = version_converter.convert_version(model, opset)
except RuntimeError as e:
    print(f"version converter: {e}; relabelling instead", file=sys.stderr)
    converted = onnx.ModelProto()
    converted.CopyFrom(model)
    for o in converted.opset_import:
        if o.domain in ("", "ai.onnx"):
            o.version = opset
    if opset < 14:
        # Reshape's allowzero (opset 14) at its default 0 is opset 13's behaviour.
        for node in converted.graph.node:
            if node.op_type == "Reshape":
                keep = [a for a in node.attribute if not (a.name == "allowzero" and a.i == 0)]
                del node.attribute[:]
                node.attribute.extend(keep)
onnx.checker.check_model(converted, full_check=True)
got = [o.version for o in converted.opset_import if o.domain in ("", "ai.onnx")]
assert got == [opset], f"opset after conversion: {got}"
onnx.save(converted, dst)
