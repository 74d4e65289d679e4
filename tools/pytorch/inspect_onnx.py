#!/usr/bin/env python3
"""Print what a streaming runtime cares about in ONNX files (uses only the `onnx` package).

  python inspect_onnx.py MODEL.onnx [MODEL.onnx ...]

For every file: ir_version, opset imports, producer, graph inputs/outputs with their
dims, value_info, op-type counts, Constant nodes, what feeds Slice/Pad, external data
locations, and the result of onnx.checker.check_model.
"""

import argparse
import collections
import os

import onnx
from onnx import TensorProto


def dims_of(value_info):
    t = value_info.type
    if not t.HasField("tensor_type"):
        return "(not a tensor)"
    tt = t.tensor_type
    if not tt.HasField("shape"):
        return f"{TensorProto.DataType.Name(tt.elem_type)} (no shape)"
    dims = []
    for d in tt.shape.dim:
        if d.HasField("dim_param"):
            dims.append(repr(d.dim_param))
        elif d.HasField("dim_value"):
            dims.append(str(d.dim_value))
        else:
            dims.append("?")
    return f"{TensorProto.DataType.Name(tt.elem_type)}[{', '.join(dims)}]"


def external_location(tensor):
    if tensor.data_location != TensorProto.EXTERNAL:
        return None
    info = {e.key: e.value for e in tensor.external_data}
    return info.get("location")


def describe_source(name, initializers, producers):
    """Say where a node input comes from."""
    if name == "":
        return "(omitted)"
    if name in initializers:
        t = initializers[name]
        loc = external_location(t)
        where = f"external:{loc}" if loc else "embedded"
        value = ""
        if loc is None and len(t.dims) <= 1:
            try:
                arr = onnx.numpy_helper.to_array(t)
                if arr.size <= 8:
                    value = f"={arr.tolist()}"
            except Exception:  # noqa: BLE001 - informational only
                pass
        return f"initializer {name}{value} ({where})"
    node = producers.get(name)
    if node is None:
        return f"graph input {name}"
    if node.op_type == "Constant":
        value = ""
        for a in node.attribute:
            if a.name == "value":
                try:
                    arr = onnx.numpy_helper.to_array(a.t)
                    if arr.size <= 8:
                        value = f"={arr.tolist()}"
                except Exception:  # noqa: BLE001
                    pass
            elif a.name.startswith("value_"):
                value = f" ({a.name})"
        return f"Constant{value}"
    return f"{node.op_type} output"


def inspect(path):
    print(f"=== {path} ({os.path.getsize(path)} B)")
    model = onnx.load(path, load_external_data=False)
    g = model.graph
    print(f"ir_version: {model.ir_version}")
    print("opset_import: " + ", ".join(f"{o.domain or 'ai.onnx'}={o.version}" for o in model.opset_import))
    print(f"producer: {model.producer_name} {model.producer_version}")
    if model.metadata_props:
        print("metadata_props: " + ", ".join(f"{p.key}" for p in model.metadata_props))
    init_names = {t.name for t in g.initializer}
    for vi in g.input:
        kind = " (initializer)" if vi.name in init_names else ""
        print(f"input:  {vi.name}: {dims_of(vi)}{kind}")
    for vi in g.output:
        print(f"output: {vi.name}: {dims_of(vi)}")

    print(f"value_info: {len(g.value_info)} entries")
    symbolic_vi = [vi for vi in g.value_info if any(d.dim_param for d in vi.type.tensor_type.shape.dim)]
    examples = list(g.value_info)[:2] + [vi for vi in symbolic_vi if vi not in list(g.value_info)[:2]][:4]
    for vi in examples:
        print(f"    {vi.name}: {dims_of(vi)}")
    if g.value_info:
        print(f"    ({len(symbolic_vi)} of them with a dim_param)")
    symbolic = sorted({d.dim_param for vi in g.value_info for d in vi.type.tensor_type.shape.dim if d.dim_param})
    if symbolic:
        print(f"    dim_params used in value_info: {symbolic}")

    counts = collections.Counter(n.op_type if not n.domain else f"{n.domain}::{n.op_type}" for n in g.node)
    print(f"nodes: {len(g.node)}; op types: " + ", ".join(f"{k}={v}" for k, v in sorted(counts.items())))
    if model.functions:
        print(f"local functions: {[f.name for f in model.functions]}")

    n_const = counts.get("Constant", 0)
    print(f"Constant nodes: {n_const}")
    initializers = {t.name: t for t in g.initializer}
    producers = {o: n for n in g.node for o in n.output}
    for n in g.node:
        if n.op_type in ("Slice", "Pad"):
            roles = ["data", "starts", "ends", "axes", "steps"] if n.op_type == "Slice" else ["data", "pads", "constant_value", "axes"]
            attrs = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in attrs.items()}
            fed = "; ".join(f"{role}: {describe_source(name, initializers, producers)}"
                            for role, name in zip(roles, n.input))
            print(f"  {n.op_type} {n.name or n.output[0]}" + (f" attrs={attrs}" if attrs else "") + f"\n      {fed}")
    convs = []
    for n in g.node:
        if n.op_type == "Conv":
            a = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
            convs.append(f"k={a.get('kernel_shape')} d={a.get('dilations')} pads={a.get('pads')}"
                         + (f" auto_pad={a['auto_pad'].decode()}" if "auto_pad" in a else ""))
    if convs:
        print("  Conv: " + ", ".join(f"[{c}]" for c in convs))

    ext = collections.Counter(external_location(t) for t in g.initializer if external_location(t))
    embedded = sum(1 for t in g.initializer if t.data_location != TensorProto.EXTERNAL)
    print(f"initializers: {len(g.initializer)} ({embedded} embedded); external data locations: "
          + (", ".join(f"{loc} ({k} tensors)" for loc, k in ext.items()) if ext else "none"))
    if ext:
        print("    external: " + ", ".join(f"{t.name}{list(t.dims)}" for t in g.initializer if external_location(t)))
    n_meta = sum(len(n.metadata_props) for n in g.node)
    if n_meta:
        keys = sorted({p.key for n in g.node for p in n.metadata_props})
        print(f"node metadata_props: {n_meta} entries, keys {keys}")

    try:
        onnx.checker.check_model(path, full_check=False)  # path form resolves external data
        print("check_model: OK")
    except Exception as e:  # noqa: BLE001
        print(f"check_model: FAILED: {e}")
    print()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+")
    args = ap.parse_args()
    for p in args.models:
        inspect(p)


if __name__ == "__main__":
    main()
