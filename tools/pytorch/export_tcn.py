#!/usr/bin/env python3
"""Export a locuslab-style Temporal Convolutional Network to ONNX with real PyTorch.

The network is TemporalConvNet from Bai, Kolter & Koltun (2018),
https://github.com/locuslab/TCN (``TCN/tcn.py``), followed by a 1x1 Conv1d head,
so it maps [1, C, T] -> [1, O, T] (one output per time step).

Writes, into --out:
  NAME.ts.onnx                       TorchScript exporter (dynamo=False, opset 17)
  NAME.dynamo.onnx (+ .onnx.data)    dynamo exporter (torch's defaults, external data)
  NAME.reference.json                seeded N(0,1) input and PyTorch's output for it

Example:
  python export_tcn.py --inputs 28 --outputs 2 --filters 8 --kernel 4 --levels 3 \
      --seed 1 --length 120 --out fixtures --name stance --exporter both
"""

import argparse
import json
import math
import os
import warnings

import torch
import torch.nn as nn

try:  # torch >= 2.1: parametrization-based weight norm (the old hook is deprecated)
    from torch.nn.utils.parametrizations import weight_norm

    _PARAMETRIZED_WEIGHT_NORM = True
except ImportError:  # pragma: no cover - old torch
    from torch.nn.utils import weight_norm

    _PARAMETRIZED_WEIGHT_NORM = False


# --------------------------------------------------------------------------------------
# locuslab/TCN tcn.py
# --------------------------------------------------------------------------------------
class Chomp1d(nn.Module):
    def __init__(self, chomp_size):
        super().__init__()
        self.chomp_size = chomp_size

    def forward(self, x):
        return x[:, :, : -self.chomp_size].contiguous()


class TemporalBlock(nn.Module):
    def __init__(self, n_inputs, n_outputs, kernel_size, stride, dilation, padding, dropout=0.2):
        super().__init__()
        self.conv1 = weight_norm(
            nn.Conv1d(n_inputs, n_outputs, kernel_size, stride=stride, padding=padding, dilation=dilation)
        )
        self.chomp1 = Chomp1d(padding)
        self.relu1 = nn.ReLU()
        self.dropout1 = nn.Dropout(dropout)

        self.conv2 = weight_norm(
            nn.Conv1d(n_outputs, n_outputs, kernel_size, stride=stride, padding=padding, dilation=dilation)
        )
        self.chomp2 = Chomp1d(padding)
        self.relu2 = nn.ReLU()
        self.dropout2 = nn.Dropout(dropout)

        self.net = nn.Sequential(
            self.conv1, self.chomp1, self.relu1, self.dropout1,
            self.conv2, self.chomp2, self.relu2, self.dropout2,
        )
        self.downsample = nn.Conv1d(n_inputs, n_outputs, 1) if n_inputs != n_outputs else None
        self.relu = nn.ReLU()
        self.init_weights()

    def init_weights(self):
        # locuslab: self.convN.weight.data.normal_(0, 0.01). With weight_norm the
        # effective weight is g * v / ||v||, so initialise the direction v the same way
        # and set g = ||v|| (what weight_norm computes when it wraps a fresh layer).
        for conv in (self.conv1, self.conv2):
            _init_weight_norm_conv(conv, std=0.01)
        if self.downsample is not None:
            self.downsample.weight.data.normal_(0, 0.01)

    def forward(self, x):
        out = self.net(x)
        res = x if self.downsample is None else self.downsample(x)
        return self.relu(out + res)


class TemporalConvNet(nn.Module):
    def __init__(self, num_inputs, num_channels, kernel_size=2, dropout=0.2):
        super().__init__()
        layers = []
        num_levels = len(num_channels)
        for i in range(num_levels):
            dilation_size = 2**i
            in_channels = num_inputs if i == 0 else num_channels[i - 1]
            out_channels = num_channels[i]
            layers += [
                TemporalBlock(
                    in_channels, out_channels, kernel_size, stride=1, dilation=dilation_size,
                    padding=(kernel_size - 1) * dilation_size, dropout=dropout,
                )
            ]
        self.network = nn.Sequential(*layers)

    def forward(self, x):
        return self.network(x)


# --------------------------------------------------------------------------------------
# weight-norm helpers (work with both weight_norm implementations)
# --------------------------------------------------------------------------------------
def _weight_norm_params(conv):
    """Return (g, v) parameters of a weight-normalised conv."""
    if _PARAMETRIZED_WEIGHT_NORM:
        p = conv.parametrizations.weight
        return p.original0, p.original1
    return conv.weight_g, conv.weight_v


@torch.no_grad()
def _init_weight_norm_conv(conv, std):
    g, v = _weight_norm_params(conv)
    v.normal_(0, std)
    g.copy_(v.flatten(1).norm(dim=1).view_as(g))


# --------------------------------------------------------------------------------------
# full model: TCN + per-time-step 1x1 head
# --------------------------------------------------------------------------------------
class TCNModel(nn.Module):
    def __init__(self, inputs, outputs, filters, kernel, levels, dropout=0.2):
        super().__init__()
        self.tcn = TemporalConvNet(inputs, [filters] * levels, kernel_size=kernel, dropout=dropout)
        self.head = nn.Conv1d(filters, outputs, 1)

    def forward(self, x):
        return self.head(self.tcn(x))


@torch.no_grad()
def randomise(model, calib_length, generator):
    """Make the network non-trivial: locuslab's N(0, 0.01) init gives outputs ~0.

    Every weight-normalised conv gets a per-channel gain g ~ sqrt(2) * U(0.5, 1.5)
    (He-like: ||w_o|| = g_o), the 1x1 downsample convs get N(0, 1/fan_in) weights and
    the head is rescaled so that the output std over a random N(0,1) input is 1.
    """
    for block in model.tcn.network:
        for conv in (block.conv1, block.conv2):
            g, _ = _weight_norm_params(conv)
            g.copy_(math.sqrt(2.0) * (0.5 + torch.rand(g.shape, generator=generator)))
            conv.bias.copy_(0.1 * torch.randn(conv.bias.shape, generator=generator))
        if block.downsample is not None:
            w = block.downsample.weight
            w.copy_(torch.randn(w.shape, generator=generator) / math.sqrt(w.shape[1]))
    x = torch.randn(1, model.tcn.network[0].conv1.in_channels, calib_length, generator=generator)
    y = model(x)
    scale = float(y.std())
    model.head.weight.div_(scale)
    model.head.bias.div_(scale)


@torch.no_grad()
def relu_activity(model, x):
    """Fraction of positive activations after every ReLU (0 would mean a dead layer)."""
    fractions = []
    hooks = [
        m.register_forward_hook(lambda _m, _i, out: fractions.append(float((out > 0).float().mean())))
        for m in model.modules()
        if isinstance(m, nn.ReLU)
    ]
    model(x)
    for h in hooks:
        h.remove()
    return fractions


def receptive_field(kernel, levels):
    return 1 + 2 * (kernel - 1) * (2**levels - 1)


def export_torchscript(model, x, path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model, x, path,
            dynamo=False,
            opset_version=17,
            input_names=["input"],
            output_names=["output"],
            dynamic_axes={"input": {2: "time"}, "output": {2: "time"}},
        )


def export_dynamo(model, x, path):
    time = torch.export.Dim("T", min=2, max=1 << 20)
    # Defaults otherwise: opset, optimize=True, external_data=True (weights in PATH.data).
    torch.onnx.export(
        model, (x,), path,
        dynamo=True,
        input_names=["input"],
        output_names=["output"],
        dynamic_shapes={"x": {2: time}},
    )


def strip_stack_traces(path):
    """Drop the dynamo exporter's per-node Python stack traces.

    They hold absolute paths of the exporting machine (the script, site-packages),
    which we do not want in committed fixtures. Nothing else is changed: external
    tensors stay references into the same .data file, which is not rewritten.
    """
    import onnx

    model = onnx.load(path, load_external_data=False)
    graphs = [model.graph] + [f for f in model.functions]
    removed = 0
    for g in graphs:
        for node in g.node:
            keep = [p for p in node.metadata_props if p.key != "pkg.torch.onnx.stack_trace"]
            removed += len(node.metadata_props) - len(keep)
            del node.metadata_props[:]
            node.metadata_props.extend(keep)
    onnx.save_model(model, path)
    return removed


def _f32_list(t):
    """Flat row-major list; 9 significant digits round-trip every float32 exactly."""
    return [float(f"{v:.9g}") for v in t.flatten().tolist()]


def _size(path):
    return f"{os.path.getsize(path)} B" if os.path.exists(path) else "missing"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--inputs", type=int, required=True, help="input channels C")
    ap.add_argument("--outputs", type=int, required=True, help="outputs per time step O")
    ap.add_argument("--filters", type=int, required=True, help="channels of every TCN level F")
    ap.add_argument("--kernel", type=int, required=True, help="kernel size K")
    ap.add_argument("--levels", type=int, required=True, help="number of temporal blocks L")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--name", required=True, help="base name of the written files")
    ap.add_argument("--exporter", choices=["torchscript", "dynamo", "both"], default="both")
    ap.add_argument("--length", type=int, default=120, help="length T of the reference input")
    ap.add_argument("--keep-stack-traces", action="store_true",
                    help="keep the dynamo exporter's node stack traces (they contain local paths)")
    args = ap.parse_args()

    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    model = TCNModel(args.inputs, args.outputs, args.filters, args.kernel, args.levels)
    randomise(model, calib_length=max(args.length, 4 * receptive_field(args.kernel, args.levels)), generator=gen)
    model.eval()

    x = torch.randn(1, args.inputs, args.length, generator=gen)
    with torch.no_grad():
        y = model(x)
    active = relu_activity(model, x)

    os.makedirs(args.out, exist_ok=True)
    written = []
    if args.exporter in ("torchscript", "both"):
        path = os.path.join(args.out, f"{args.name}.ts.onnx")
        export_torchscript(model, x, path)
        written.append(path)
    if args.exporter in ("dynamo", "both"):
        path = os.path.join(args.out, f"{args.name}.dynamo.onnx")
        data = path + ".data"
        if os.path.exists(data):  # the exporter appends to a stale data file otherwise
            os.remove(data)
        export_dynamo(model, x, path)
        if not args.keep_stack_traces:
            print(f"  removed {strip_stack_traces(path)} pkg.torch.onnx.stack_trace entries from {path}")
        written.append(path)
        if os.path.exists(data):
            written.append(data)

    ref = {
        "input_shape": list(x.shape),
        "input": _f32_list(x),
        "output_shape": list(y.shape),
        "output": _f32_list(y),
        "torch": torch.__version__,
        "receptive_field": receptive_field(args.kernel, args.levels),
    }
    ref_path = os.path.join(args.out, f"{args.name}.reference.json")
    with open(ref_path, "w") as f:
        json.dump(ref, f)
        f.write("\n")
    written.append(ref_path)

    print(f"{args.name}: C={args.inputs} O={args.outputs} F={args.filters} K={args.kernel} "
          f"L={args.levels} seed={args.seed} T={args.length} "
          f"receptive_field={ref['receptive_field']} torch={torch.__version__}")
    print(f"  output mean={float(y.mean()):+.4f} std={float(y.std()):.4f} "
          f"min={float(y.min()):+.4f} max={float(y.max()):+.4f}")
    print("  ReLU active fraction: " + " ".join(f"{a:.2f}" for a in active))
    for path in written:
        print(f"  wrote {path} ({_size(path)})")


if __name__ == "__main__":
    main()
