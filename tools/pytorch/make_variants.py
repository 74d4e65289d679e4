#!/usr/bin/env python3
"""Write ONNX variants of one model that a PyTorch user could plausibly hand us.

  python make_variants.py MODEL.onnx OUTDIR [--time-name T]

MODEL.onnx: embedded weights, a symbolic time axis (dim_param, last axis of the
first input and of the first output) and opset 17, e.g. a TorchScript export
(`torch.onnx.export(..., dynamo=False, opset_version=17, dynamic_axes=...)`).
Uses only the `onnx` package.

Positive variants (same function, same outputs as MODEL.onnx):
  external.onnx (+ external.onnx.data)  every initializer in one external data file
  dimname.onnx                          time dim_param renamed (default "T") everywhere
  valueinfo.onnx                        onnx.shape_inference.infer_shapes output
  constant_slices.onnx                  Slice/Pad inputs that were initializers -> Constant nodes
  initializer_slices.onnx               Slice/Pad inputs that were Constant nodes -> initializers
  opset18.onnx, opset19.onnx, opset20.onnx   onnx.version_converter.convert_version
                                        (without the value_info it adds)
  all.onnx (+ all.onnx.data)            opset 18 + renamed dim + Constant slices + value_info
                                        + external data
Negative controls (valid ONNX, but a streaming runtime must refuse them):
  noncausal.onnx    one chomp Slice keeps [p:] instead of [:-p]: the conv sees the future
  fixed_time.onnx   the time axis fixed to 120 everywhere
  last_step.onnx    a final Slice keeps only the last time step: output [1, O, 1]
"""

import argparse
import copy
import os
import re
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

INT64_MAX = np.iinfo(np.int64).max
SLICE_ROLES = {"Slice": (1, 2, 3, 4), "Pad": (1, 2, 3)}  # non-data inputs


# ----------------------------------------------------------------------------- helpers
def time_symbol(model):
    """dim_param of the last axis of the first graph input."""
    dims = model.graph.input[0].type.tensor_type.shape.dim
    if not dims or not dims[-1].dim_param:
        raise SystemExit("the first input's last axis has no dim_param (symbolic time axis)")
    return dims[-1].dim_param


def all_value_infos(graph):
    return list(graph.input) + list(graph.output) + list(graph.value_info)


def rename_symbol(model, old, new):
    """Rename dim_param `old` to `new` in inputs, outputs and value_info
    (also inside expressions such as 'old + 3')."""
    pattern = re.compile(rf"(?<![A-Za-z0-9_]){re.escape(old)}(?![A-Za-z0-9_])")
    for vi in all_value_infos(model.graph):
        for d in vi.type.tensor_type.shape.dim:
            if d.dim_param:
                d.dim_param = pattern.sub(new, d.dim_param)


def constant_value(model, name):
    """numpy value of `name` if it is an initializer or a Constant node's output."""
    for t in model.graph.initializer:
        if t.name == name:
            return numpy_helper.to_array(t)
    for n in model.graph.node:
        if n.op_type == "Constant" and n.output[0] == name:
            for a in n.attribute:
                if a.name == "value":
                    return numpy_helper.to_array(a.t)
    return None


def unique_name(model, base):
    used = {t.name for t in model.graph.initializer}
    used |= {o for n in model.graph.node for o in n.output}
    used |= {n.name for n in model.graph.node}
    used |= {vi.name for vi in all_value_infos(model.graph)}
    name, i = base, 0
    while name in used:
        i += 1
        name = f"{base}_{i}"
    return name


def add_initializer(model, base, array):
    name = unique_name(model, base)
    model.graph.initializer.append(numpy_helper.from_array(np.asarray(array), name))
    return name


def prune_unused(model):
    """Remove Constant nodes and initializers that nothing uses any more."""
    g = model.graph
    while True:
        used = {i for n in g.node for i in n.input} | {o.name for o in g.output}
        dead = [n for n in g.node if n.op_type == "Constant" and n.output[0] not in used]
        for n in dead:
            g.node.remove(n)
        if not dead:
            break
    used = {i for n in g.node for i in n.input} | {o.name for o in g.output}
    for t in [t for t in g.initializer if t.name not in used]:
        g.initializer.remove(t)


# ----------------------------------------------------------------------------- transforms
def to_constant_slices(model):
    """Every Slice/Pad input that is an initializer -> output of a Constant node."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    users = {}
    for n in g.node:
        for i in n.input:
            users.setdefault(i, []).append(n)
    wanted = {n.input[k] for n in g.node if n.op_type in SLICE_ROLES
              for k in SLICE_ROLES[n.op_type] if k < len(n.input) and n.input[k] in inits}
    new_nodes = []
    for name in sorted(wanted):
        t = inits[name]
        if all(u.op_type in SLICE_ROLES for u in users.get(name, [])):
            # only Slice/Pad use it: turn the initializer itself into a Constant
            g.initializer.remove(t)
            new_nodes.append(helper.make_node("Constant", [], [name], name=f"Constant_{name}",
                                              value=copy.deepcopy(t)))
        else:
            # shared with another op: give the Slice/Pad users their own Constant
            out = unique_name(model, f"{name}_const")
            new_nodes.append(helper.make_node("Constant", [], [out], name=f"Constant_{out}",
                                              value=copy.deepcopy(t)))
            for u in users[name]:
                if u.op_type in SLICE_ROLES:
                    for k in SLICE_ROLES[u.op_type]:
                        if k < len(u.input) and u.input[k] == name:
                            u.input[k] = out
    nodes = new_nodes + list(g.node)
    del g.node[:]
    g.node.extend(nodes)
    return len(new_nodes)


def to_initializer_slices(model):
    """Every Constant node feeding only Slice/Pad parameter inputs -> an initializer."""
    g = model.graph
    users = {}
    for n in g.node:
        for k, i in enumerate(n.input):
            users.setdefault(i, []).append((n, k))
    moved = 0
    for n in list(g.node):
        if n.op_type != "Constant" or len(n.attribute) != 1 or n.attribute[0].name != "value":
            continue
        us = users.get(n.output[0], [])
        if us and all(u.op_type in SLICE_ROLES and k in SLICE_ROLES[u.op_type] for u, k in us):
            t = copy.deepcopy(n.attribute[0].t)
            t.name = n.output[0]
            g.initializer.append(t)
            g.node.remove(n)
            moved += 1
    return moved


def with_value_info(model):
    return onnx.shape_inference.infer_shapes(model, strict_mode=True)


def make_noncausal(model):
    """Change the first chomp Slice ([:, :, :-p] on the time axis) into [:, :, p:]."""
    rank = len(model.graph.input[0].type.tensor_type.shape.dim)
    for n in model.graph.node:
        if n.op_type != "Slice" or len(n.input) < 3:
            continue
        starts, ends = constant_value(model, n.input[1]), constant_value(model, n.input[2])
        axes = constant_value(model, n.input[3]) if len(n.input) > 3 and n.input[3] else None
        if starts is None or ends is None or starts.size != 1:
            continue
        axis = int(axes.reshape(-1)[0]) if axes is not None else 0
        if axis not in (rank - 1, -1) or int(starts.reshape(-1)[0]) != 0 or int(ends.reshape(-1)[0]) >= 0:
            continue
        p = -int(ends.reshape(-1)[0])
        # new, unshared parameters: the exporter may share one initializer between Slices
        n.input[1] = add_initializer(model, "noncausal_starts", np.array([p], dtype=np.int64))
        n.input[2] = add_initializer(model, "noncausal_ends", np.array([INT64_MAX], dtype=np.int64))
        prune_unused(model)
        return n.name or n.output[0], p
    raise SystemExit("no chomp Slice (starts=0, ends=-p on the time axis) found")


def make_fixed_time(model, length):
    sym = time_symbol(model)
    g = model.graph
    for vi in list(g.input) + list(g.output):
        for d in vi.type.tensor_type.shape.dim:
            if d.dim_param == sym:
                d.ClearField("dim_param")
                d.dim_value = length
    # intermediate shapes are recomputed from the now static input
    del g.value_info[:]
    return onnx.shape_inference.infer_shapes(model, strict_mode=True)


def make_last_step(model):
    g = model.graph
    out = g.output[0]
    inner = unique_name(model, f"{out.name}_all_steps")
    for n in g.node:
        for k, o in enumerate(n.output):
            if o == out.name:
                n.output[k] = inner
        for k, i in enumerate(n.input):
            if i == out.name:
                n.input[k] = inner
    rank = len(out.type.tensor_type.shape.dim)
    starts = add_initializer(model, "last_step_starts", np.array([-1], dtype=np.int64))
    ends = add_initializer(model, "last_step_ends", np.array([INT64_MAX], dtype=np.int64))
    axes = add_initializer(model, "last_step_axes", np.array([rank - 1], dtype=np.int64))
    g.node.append(helper.make_node("Slice", [inner, starts, ends, axes], [out.name], name="last_step_slice"))
    d = out.type.tensor_type.shape.dim[rank - 1]
    d.ClearField("dim_param")
    d.dim_value = 1


# ----------------------------------------------------------------------------- output
class Writer:
    def __init__(self, outdir):
        self.outdir = outdir
        self.failures = []
        os.makedirs(outdir, exist_ok=True)

    def save(self, model, name, external=False, note=""):
        path = os.path.join(self.outdir, name)
        data_name = name + ".data"
        data_path = os.path.join(self.outdir, data_name)
        for p in (path, data_path):
            if os.path.exists(p):  # onnx appends to an existing data file
                os.remove(p)
        model = copy.deepcopy(model)
        if external:
            onnx.save_model(model, path, save_as_external_data=True, all_tensors_to_one_file=True,
                            location=data_name, size_threshold=0)
        else:
            onnx.save_model(model, path)
        try:
            onnx.checker.check_model(path, full_check=True)
            status = "check_model OK"
        except Exception as e:  # noqa: BLE001
            status = f"check_model FAILED: {e}"
            self.failures.append(name)
        files = [path] + ([data_path] if external and os.path.exists(data_path) else [])
        sizes = ", ".join(f"{os.path.basename(f)} {os.path.getsize(f)} B" for f in files)
        print(f"wrote {sizes}; {status}" + (f" [{note}]" if note else ""))


def opset_of(model):
    return next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", help="ONNX file with embedded weights, symbolic time axis, opset 17")
    ap.add_argument("outdir")
    ap.add_argument("--time-name", default="T", help="new name of the time dim_param (dimname.onnx)")
    ap.add_argument("--fixed-length", type=int, default=120, help="time length of fixed_time.onnx")
    args = ap.parse_args()

    base = onnx.load(args.model)
    if any(t.data_location == TensorProto.EXTERNAL for t in base.graph.initializer):
        print("note: input has external data; it was loaded into memory", file=sys.stderr)
    sym = time_symbol(base)
    print(f"input {args.model}: opset {opset_of(base)}, time dim_param {sym!r}, "
          f"{len(base.graph.initializer)} initializers, {len(base.graph.node)} nodes")
    w = Writer(args.outdir)

    # ---- positive variants
    w.save(base, "external.onnx", external=True)

    m = copy.deepcopy(base)
    rename_symbol(m, sym, args.time_name)
    w.save(m, "dimname.onnx", note=f"{sym!r} -> {args.time_name!r}")

    m = with_value_info(base)
    w.save(m, "valueinfo.onnx", note=f"{len(m.graph.value_info)} value_info entries")

    m = copy.deepcopy(base)
    k = to_constant_slices(m)
    w.save(m, "constant_slices.onnx",
           note=f"{k} initializers -> Constant" + ("; none found, same graph as input" if k == 0 else ""))

    m = copy.deepcopy(base)
    k = to_initializer_slices(m)
    w.save(m, "initializer_slices.onnx",
           note=f"{k} Constant nodes -> initializers" + ("; none found, same graph as input" if k == 0 else ""))

    converted = {}
    for opset in (18, 19, 20):
        try:
            converted[opset] = onnx.version_converter.convert_version(base, opset)
        except Exception as e:  # noqa: BLE001
            print(f"SKIPPED opset{opset}.onnx: convert_version failed: {e}")
            continue
        # convert_version runs shape inference and leaves value_info ('unk__N' dims)
        # behind; drop it so that this variant differs from the input only in opset
        # (valueinfo.onnx and all.onnx cover value_info).
        m = copy.deepcopy(converted[opset])
        n_vi = len(m.graph.value_info)
        del m.graph.value_info[:]
        w.save(m, f"opset{opset}.onnx", note=f"dropped {n_vi} value_info added by convert_version")

    if 18 in converted:
        m = copy.deepcopy(converted[18])
        rename_symbol(m, sym, args.time_name)
        to_constant_slices(m)
        m = with_value_info(m)
        w.save(m, "all.onnx", external=True,
               note=f"opset 18, {args.time_name!r}, {len(m.graph.value_info)} value_info, Constant slices, external")
    else:
        print("SKIPPED all.onnx: no opset 18 conversion")

    # ---- negative controls
    m = copy.deepcopy(base)
    node, p = make_noncausal(m)
    w.save(m, "noncausal.onnx", note=f"{node}: [:-{p}] -> [{p}:]")

    m = make_fixed_time(copy.deepcopy(base), args.fixed_length)
    w.save(m, "fixed_time.onnx", note=f"time = {args.fixed_length}")

    m = copy.deepcopy(base)
    make_last_step(m)
    w.save(m, "last_step.onnx", note="output [.., 1]")

    if w.failures:
        raise SystemExit(f"check_model failed for: {', '.join(w.failures)}")


if __name__ == "__main__":
    main()
