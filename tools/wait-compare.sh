#!/usr/bin/env bash
# How hwio and infer wait for their input (`[[process]].wait`, docs/architecture.md §2), and
# where the cycle's time goes on this machine, measured on the README's run: writes
# docs/results/wait.md and one run summary per setting (docs/results/wait-<setting>-<seconds>s.json).
# Settings: event waits (the default of `wait`); polling in a window around the due time; polling with
# infer's warm ticks (one; three, also under SCHED_FIFO with the standby below the live
# infer); one infer (the standby left out); the three cycle processes pinned to CPUs;
# and SCHED_FIFO for them (root). Beside each run the host's steal time (/proc/stat) is read, so
# a slow run can be told from a machine that took the CPU.
# SECONDS_PER_RUN (default 60) per setting, SETTINGS (names, default all; the table keeps the
# other settings' earlier summaries of the same length); needs the release
# binaries (`cargo build --release --bins`, in target/release or $CARGO_TARGET_DIR/release).
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${CARGO_TARGET_DIR:-target}/release"
secs="${SECONDS_PER_RUN:-60}"
# The trial configs sit in rt-config/ so that their relative paths resolve as sim.toml's do.
cfg="rt-config/.wait-compare-$$.toml"
trap 'rm -f "$cfg"' EXIT
out=docs/results/wait.md

steal() { awk '/^cpu / { print $9 }' /proc/stat; }
hz="$(getconf CLK_TCK)"

# Writes sim.toml changed for osl-hwio ($1), osl-infer ($2) and osl-infer-b ($3) into $cfg. Each
# change is TOML lines separated by ";": an `rt = …` or `wait = …` line replaces the process's
# line of that key (or is added after its `rt` line), an empty change keeps the process as
# shipped, and "drop" leaves it out.
variant() {
    python3 - "$1" "$2" "$3" > "$cfg" <<'PY'
import sys
changes = dict(zip(["osl-hwio", "osl-infer", "osl-infer-b"], sys.argv[1:4]))
blocks, cur = [], []
for line in open("rt-config/sim.toml"):
    if line.strip() == "[[process]]" or line.startswith("# [[process]]"):
        blocks.append(cur)
        cur = []
    cur.append(line)
blocks.append(cur)
out = []
for b in blocks:
    name = next((l.split('"')[1] for l in b if l.startswith("name = ")), None)
    change = changes.get(name, "")
    if change == "drop":
        continue
    if change:
        for l in (l.strip() for l in change.split(";") if l.strip()):
            key = l.split("=")[0].strip()
            at = [i for i, x in enumerate(b) if x.split("=")[0].strip() == key and "=" in x]
            if at:
                b[at[0]] = l + "\n"
            else:
                b.insert(next(i for i, x in enumerate(b) if x.startswith("rt =")) + 1, l + "\n")
    out.extend(b)
print("".join(out), end="")
PY
}

poll='wait = { mode = "poll", lead_us = 150, window_us = 500 }'
warm='wait = { mode = "poll", lead_us = 600, window_us = 500, warm_ticks = 1 }'
warm3='wait = { mode = "poll", lead_us = 1200, window_us = 500, warm_ticks = 3 }'
warm5='wait = { mode = "poll", lead_us = 1600, window_us = 500, warm_ticks = 5 }'
fifo_hwio='rt = { fifo_priority = 80 }'
fifo_infer='rt = { fifo_priority = 70 }'
# The standby below the live infer, so that its tick never takes a CPU from the live one's.
fifo_standby='rt = { fifo_priority = 60 }'
# Each setting names both keys of each process, so that it means the same whatever sim.toml ships
# (sim.toml ships poll-warm3-fifo).
event='wait = { mode = "event" }'
normal='rt = {}'
settings=(
    "event|$normal;$event|$normal;$event|$normal;$event"
    "poll|$normal;$poll|$normal;$poll|$normal;$poll"
    "poll-warm|$normal;$poll|$normal;$warm|$normal;$warm"
    "poll-warm3|$normal;$poll|$normal;$warm3|$normal;$warm3"
    "poll-warm3-fifo|$fifo_hwio;$poll|$fifo_infer;$warm3|$fifo_standby;$warm3"
    "poll-warm5-fifo|$fifo_hwio;$poll|$fifo_infer;$warm5|$fifo_standby;$warm5"
    "one-infer|$normal;$event|$normal;$event|drop"
    "pinned|rt = { cpus = [1] };$event|rt = { cpus = [0] };$event|rt = { cpus = [0] };$event"
    "fifo|$fifo_hwio;$event|$fifo_infer;$event|$fifo_infer;$event"
)
for s in "${settings[@]}"; do
    IFS='|' read -r name hw inf infb <<< "$s"
    if [ -n "${SETTINGS:-}" ] && [[ " $SETTINGS " != *" $name "* ]]; then continue; fi
    variant "$hw" "$inf" "$infb"
    json="docs/results/wait-$name-${secs}s.json"
    echo "== $name: ${secs} s run" >&2
    s0="$(steal)"
    logs="$(mktemp -d)"
    "$bin/osl-supervisor" --config "$cfg" --prefix "waitcmp$$" --duration "${secs}s" \
        --log-dir "$logs" --summary-json "$json" >&2
    rm -rf "$logs"
    s1="$(steal)"
    # The recording went to a temporary directory: keep only its file name in the summary.
    python3 - "$json" "$(( (s1 - s0) * 1000 / hz ))" <<'PY'
import json, os, sys
j = json.load(open(sys.argv[1]))
j["log_files"] = [os.path.basename(f) for f in j.get("log_files") or []]
j["host_steal_ms"] = int(sys.argv[2])
open(sys.argv[1], "w").write(json.dumps(j, indent=2) + "\n")
PY
done
# The table has every setting whose summary exists (from this run or, with SETTINGS, an earlier
# one of the same length).
rows=()
for s in "${settings[@]}"; do
    IFS='|' read -r name hw inf infb <<< "$s"
    json="docs/results/wait-$name-${secs}s.json"
    # The setting sim.toml ships is the one whose config is sim.toml itself.
    variant "$hw" "$inf" "$infb"
    if cmp -s "$cfg" rt-config/sim.toml; then name="$name (as shipped)"; fi
    if [ -f "$json" ]; then rows+=("$name|$hw|$inf|$infb|$json"); fi
done

python3 - "$secs" "${rows[@]}" > "$out" <<'PY'
import json, sys
secs = sys.argv[1]
print("# How hwio and infer wait for their input, and where the cycle's time goes\n")
print(f"Made with `tools/wait-compare.sh` ({secs} s per setting, the README's run on rt-config/sim.toml "
      "with the `[[process]]` entries of hwio and the two infers changed as the setting says; "
      "`wait`: docs/architecture.md §2, `rt`: the process's real-time settings). "
      "*frame → command*: from hwio publishing the frame to accepting its command. *policy tick*: "
      "the policy's compute up to the command (`ControlPolicy::step_command`). *CPU*: CPU "
      "time over wall time per process (100 % = one core). *spin*: share of the process's time "
      "spent polling. *steal*: CPU time the host took from this VM during the run (all vCPUs).\n")
print("| setting | hwio | infer | infer-b | frame → command p50 / p99 / max µs | policy tick p50 / p99 µs | misses | hwio CPU (spin) | infer CPU (spin) | infer-b CPU | logger CPU | supervisor CPU | steal ms |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for row in sys.argv[2:]:
    name, hw, inf, infb, path = row.split("|")
    j = json.load(open(path))
    steal = j.get("host_steal_ms", "–")
    procs = {p["name"]: p for p in j["processes"]}
    def cpu(n):
        p = procs.get(n, {})
        share = p.get("cpu_share")
        spin = (p.get("wait") or {}).get("spin_share")
        s = "–" if share is None else f"{share * 100:.1f} %"
        if spin:
            s += f" ({spin * 100:.1f} %)"
        return s
    def change(c):
        return c.replace(";", "; ").replace("|", "\\|") if c else "as in sim.toml"
    lat, tick = j["latency_us"], j["infer_tick_us"]
    print(f"| {name} | `{change(hw)}` | `{change(inf)}` | `{change(infb)}` | {lat['p50']} / {lat['p99']} / {lat['max']} "
          f"| {tick['p50']} / {tick['p99']} | {j['deadline_misses']} | {cpu('osl-hwio')} | {cpu('osl-infer')} "
          f"| {cpu('osl-infer-b')} | {cpu('osl-logger')} | {cpu('osl-supervisor')} | {steal} |")
PY
echo "wrote $out" >&2
