#!/usr/bin/env bash
# The output envelope's tolerance and debounce against false alarms and detection: writes
# docs/results/envelope.md. For each setting, the clean closed loop of `osl-analyze compare`
# (300 simulated s per policy; cycles refused as outside_envelope are false alarms) and the
# in-process twin runs of `osl-fault matrix --twin-only` on the in-range content faults (runs
# whose first refusal was outside_envelope). Needs the release build (target/release or
# $CARGO_TARGET_DIR/release) and models/envelope.json (osl-ml envelope).
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${CARGO_TARGET_DIR:-target}/release"
runs="${RUNS:-5}"
faults="torque_bias,torque_bias_neg,gain,gain_high,sign_flip,output_drift"
n_faults=6
work="$(mktemp -d)"
# The trial config sits in rt-config/ so that its relative paths resolve as sim.toml's do.
cfg="rt-config/.envelope-sweep-$$.toml"
trap 'rm -rf "$work" "$cfg"' EXIT
out=docs/results/envelope.md
{
    echo "# Output envelope: false alarms and detection"
    echo
    echo "Made with \`RUNS=$runs tools/envelope-sweep.sh\` on models/envelope.json ($(python3 -c 'import json,sys; print(json.load(open("models/envelope.json"))["source"])'))."
    echo
    echo "*clean refusals*: cycles refused as \`outside_envelope\` in 300 simulated s of \`osl-analyze compare\` on rt-config/sim.toml's user and circuit (false alarms; falls of that run in parentheses). *detected first by the envelope*: twin runs ($faults; $runs per fault and phase, $((runs * n_faults * 2)) in all) whose first refusal was \`outside_envelope\`."
    echo
    echo "| tol_nm_per_kg | cycles | clean refusals, impedance | clean refusals, tcn | detected first by the envelope, impedance | same, tcn |"
    echo "|---|---|---|---|---|---|"
} > "$out"
for tol in 0.2 0.3 0.4 0.5; do
    for cycles in 5 10; do
        printf 'extends = "sim.toml"\n\n[envelope]\nfile = "../models/envelope.json"\ntol_nm_per_kg = %s\ncycles = %s\n' \
            "$tol" "$cycles" > "$cfg"
        echo "== tol $tol Nm/kg, $cycles cycles" >&2
        "$bin/osl-analyze" compare --config "$cfg" --seconds 300 --out "$work/compare" > /dev/null
        clean="$(python3 -c '
import json, sys
d = json.load(open(sys.argv[1]))
p = {q["policy"]: q for q in d["policies"]}
print(" | ".join("%d (%d falls)" % (p[k]["gate"]["outside_envelope"], p[k]["falls"]) for k in ("impedance", "tcn")))
' "$work/compare/compare.json")"
        det=()
        for policy in impedance tcn; do
            "$bin/osl-fault" matrix --twin-only --config "$cfg" --runs "$runs" --faults "$faults" \
                --twin-policy "$policy" --json "$work/m.json" --markdown "$work/m.md" > /dev/null 2>&1
            det+=("$(grep -o 'outside_envelope [0-9]*' "$work/m.md" | awk -v n=$((runs * n_faults * 2)) '{s += $2} END {printf "%d of %d", s, n}')")
        done
        echo "| $tol | $cycles | $clean | ${det[0]} | ${det[1]} |" >> "$out"
    done
done
echo "wrote $out" >&2
