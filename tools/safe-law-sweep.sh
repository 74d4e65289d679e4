#!/usr/bin/env bash
# The safe law's swing (knee flexion damping and ankle angle while the foot is unloaded) against
# what it costs the user: writes docs/results/safe-law-swing.md. For each setting, the in-process
# twin runs of `osl-fault matrix --twin-only` under the demonstrator (its clean twin does not fall,
# so every fall there is the fault's; in the runs a rule detected, the fault's cost is the safe
# law's swing and the re-arm), the safe law alone over the demo circuit (osl-loop's scorecard
# example: hip hiking, toe clearance, trips) and the clean closed loop of `osl-analyze compare`
# for the TCN (whose refusals also hand cycles to the safe law). About 10 min here. Needs the
# release build (target/release or $CARGO_TARGET_DIR/release) with the scorecard example
# (`cargo build --release -p osl-loop --examples`).
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${CARGO_TARGET_DIR:-target}/release"
runs="${RUNS:-20}"
work="$(mktemp -d)"
# The trial config sits in rt-config/ so that its relative paths resolve as sim.toml's do.
cfg="rt-config/.safe-law-sweep-$$.toml"
trap 'rm -rf "$work" "$cfg"' EXIT
out=docs/results/safe-law-swing.md
shipped="$(python3 -c '
import tomllib
s = tomllib.load(open("rt-config/sim.toml", "rb"))["safe_law"]
print(s.get("knee_swing_flexion_damping_per_kg", s["knee_flexion_damping_per_kg"]), s.get("ankle_swing_angle_rad", 0.0))
')"
{
    echo "# The safe law's swing"
    echo
    echo "Made with \`RUNS=$runs tools/safe-law-sweep.sh\`. The rest of \`[safe_law]\` is rt-config/sim.toml's; the shipped setting (knee swing damping, ankle angle) is **$shipped**."
    echo
    echo "*detected runs*: twin runs of \`osl-fault matrix --twin-only --twin-policy impedance --runs $runs\` whose fault a rule refused (so the safe law took over until the re-arm at a landing): falls (of them trips) and strides failing the gait judge, in the run's window; the clean twin does not fall. *safe law alone*: the scorecard example over 300 s of the demo circuit with the safe law only: the largest hip hike the user needed (m, over the mode's strides: level walking, ramp ascent; 0.05 is the most a user can add), level walking's lowest clearance of the sole without hiking (m), and stair-ascent trips of the mode's strides (no passive law climbs a stair step over step). *tcn*: falls of the TCN in 300 s of \`osl-analyze compare\`."
    echo
    echo "| knee swing damping Nm s/rad/kg | ankle swing angle rad | detected runs | falls (trips) | strides failing | hike LW / RA m | LW clearance m | SA trips | tcn falls |"
    echo "|---|---|---|---|---|---|---|---|---|"
} > "$out"
# 0.35 is the stance flexion damping: the law before the swing had its own.
for kd in 0.35 0.2 0.1 0.05 0.0; do
    for ankle in 0.0 0.1 0.15; do
        python3 - "$kd" "$ankle" > "$cfg" <<'PY'
import sys, tomllib
s = tomllib.load(open("rt-config/sim.toml", "rb"))["safe_law"]
s["knee_swing_flexion_damping_per_kg"] = float(sys.argv[1])
s["ankle_swing_angle_rad"] = float(sys.argv[2])
print('extends = "sim.toml"\n\n[safe_law]')
for k, v in s.items():
    print(f"{k} = {v}")
PY
        echo "== knee swing damping $kd, ankle $ankle" >&2
        "$bin/osl-fault" matrix --twin-only --config "$cfg" --runs "$runs" --twin-policy impedance \
            --json "$work/m.json" --markdown "$work/m.md" > /dev/null 2>&1
        "$bin/examples/scorecard" "$cfg" safe 300 2> /dev/null > "$work/safe.txt"
        "$bin/osl-analyze" compare --config "$cfg" --seconds 300 --out "$work/compare" > /dev/null
        python3 - "$kd" "$ankle" "$work" >> "$out" <<'PY'
import json, sys
kd, ankle, work = sys.argv[1:]
rows = [r for r in json.load(open(f"{work}/m.json"))["gait"] if r["detected_by"]]
assert all(r["twin_falls"] == 0 for r in rows), "the demonstrator's clean twin fell"
runs = sum(sum(r["detected_by"].values()) for r in rows)
falls, trips = sum(r["falls"] for r in rows), sum(r["trips"] for r in rows)
failing, strides = sum(r["strides_failing"] for r in rows), sum(r["strides"] for r in rows)
modes = {}
for line in open(f"{work}/safe.txt"):
    head, _, rest = line.partition(": ")
    if head in ("LW", "RA", "SA") and rest.startswith("strides"):
        w = rest.split()
        modes[head] = {w[i]: w[i + 1] for i in range(0, len(w) - 1, 2)}
assert set(modes) == {"LW", "RA", "SA"}, "scorecard output changed"
tcn = {p["policy"]: p for p in json.load(open(f"{work}/compare/compare.json"))["policies"]}["tcn"]
print(f"| {kd} | {ankle} | {runs} | {falls} ({trips}) | {failing} of {strides} | "
      f"{float(modes['LW']['hike']):.3f} / {float(modes['RA']['hike']):.3f} | "
      f"{float(modes['LW']['min_clear']):.3f} | {modes['SA']['trips']} of {modes['SA']['strides']} | {tcn['falls']} |")
PY
    done
done
python3 - "$out" >> "$out" <<'PY'
import sys
rows = []
for line in open(sys.argv[1]):
    c = [x.strip() for x in line.strip().strip("|").split("|")]
    if len(c) == 9 and c[0][0].isdigit():
        rows.append((int(c[3].split()[0]), int(c[4].split()[0]), c[0], c[1]))
falls, failing, kd, ankle = min(rows)
print(f"\n**Supported setting: knee swing damping {kd} Nm s/rad/kg, ankle swing angle {ankle} rad**: "
      f"the fewest falls in the detected runs ({falls}), then the fewest strides failing ({failing}).")
PY
echo "wrote $out" >&2
