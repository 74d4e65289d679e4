#!/usr/bin/env python3
"""Write a card for every variant `make_variants.py` made and check it with `osl-model`.

The variants are what a PyTorch user can hand the runtime, built by the `onnx` package (not by
our own ONNX writer). Each positive variant must get a card (`osl-model card`) and be accepted
(`osl-model check`, exit 0, "ACCEPTED"); each negative control must be refused with exit 1 and
the reason named. Then two cards that lie are refused by `check`: a wrong hash of the `.onnx`
and a data file changed after its card was written.

  python check_variants.py OSL_MODEL VARIANT_DIR CONFIG
"""

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

POSITIVE = [
    "external",
    "dimname",
    "valueinfo",
    "constant_slices",
    "initializer_slices",
    "opset18",
    "opset19",
    "opset20",
    "all",
]
# Valid ONNX that a streaming runtime must refuse, with the reason it must name.
NEGATIVE = {
    "noncausal": "streaming delay",
    "fixed_time": "graph.input.shape[2]",
    "last_step": "graph.output.shape (inferred)",
}
CHANNELS = 28  # the stance role's inputs


def run(cmd):
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    return p.returncode, p.stdout + p.stderr


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("osl_model")
    ap.add_argument("variants", type=Path)
    ap.add_argument("config")
    a = ap.parse_args()
    stats = a.variants / "stats.json"
    stats.write_text(json.dumps({"mean": [0.0] * CHANNELS, "std": [1.0] * CHANNELS}))
    failures = []

    def card(name):
        onnx = a.variants / f"{name}.onnx"
        out = a.variants / f"{name}.card.toml"
        code, text = run(
            [a.osl_model, "card", onnx, "--role", "stance", "--stats", stats, "--out", out, "--force"]
        )
        return onnx, out, code, text

    def check(onnx, out):
        return run([a.osl_model, "check", onnx, out, "--receptive-field", "43", "--ticks", "300",
                    "--config", a.config])

    for name in POSITIVE:
        onnx, out, code, text = card(name)
        if code != 0:
            failures.append(f"{name}: card exit {code}: {text.strip()}")
            continue
        code, text = check(onnx, out)
        if code != 0 or "ACCEPTED" not in text:
            failures.append(f"{name}: check exit {code}: {text.strip()}")
        else:
            print(f"ok  {name}: accepted")

    for name, reason in NEGATIVE.items():
        _, _, code, text = card(name)
        if code != 1 or "REFUSED" not in text or reason not in text:
            failures.append(f"{name}: expected a refusal naming {reason!r}, got exit {code}: {text.strip()}")
        else:
            print(f"ok  {name}: refused ({reason})")

    # A card whose hash of the .onnx is wrong.
    onnx, out, code, _ = card("dimname")
    lie = a.variants / "dimname.lie.card.toml"
    text = out.read_text()
    start = text.index('onnx_sha256 = "') + len('onnx_sha256 = "')
    lie.write_text(text[:start] + "0" * 64 + text[start + 64:])
    code, text = check(onnx, lie)
    if code != 1 or "onnx_sha256" not in text:
        failures.append(f"wrong onnx_sha256: expected exit 1 naming it, got {code}: {text.strip()}")
    else:
        print("ok  a wrong onnx_sha256 is refused")

    # A data file changed after the card was written.
    onnx, out, code, _ = card("external")
    data = a.variants / "external.onnx.data"
    saved = a.variants / "external.onnx.data.orig"
    shutil.copy(data, saved)
    raw = bytearray(data.read_bytes())
    raw[0] ^= 1
    data.write_bytes(bytes(raw))
    code, text = check(onnx, out)
    shutil.copy(saved, data)
    if code != 1 or "external_data" not in text or "external.onnx.data" not in text:
        failures.append(f"changed data file: expected exit 1 naming it, got {code}: {text.strip()}")
    else:
        print("ok  a data file changed after its card is refused, named")

    if failures:
        print("\n".join(["FAILED:"] + failures), file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
