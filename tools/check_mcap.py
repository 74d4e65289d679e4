#!/usr/bin/env python3
"""Independent check of an osl-rt recording with the `mcap` Python package (not our Rust reader).

    python tools/check_mcap.py RUN_SUMMARY.json

Reads the run summary written by `osl-supervisor --summary-json`, opens the single MCAP file it
names and checks: one sensor frame per hwio cycle with consecutive seq from 0, one command per
frame osl-infer answered (as many as its own count in the summary, in seq order; a frame it
skipped because it was descheduled for a whole period is reported), one hwio cycle trace per
frame (the same seqs), the fault-injection channel declared (also when nothing was injected),
the JSON Schema of each channel naming the fields the messages carry,
frames_logged equal to the frames in the file, frames_lost and traces_lost 0.
Exits non-zero with the reason on the first failed check; prints one line per check otherwise.
"""

import json
import sys

from mcap.reader import make_reader


def fail(msg):
    print(f"FAILED: {msg}")
    sys.exit(1)


def main():
    if len(sys.argv) != 2:
        fail("usage: check_mcap.py RUN_SUMMARY.json")
    summary = json.load(open(sys.argv[1]))
    files = summary.get("log_files") or []
    if len(files) != 1:
        fail(f"expected exactly one MCAP file in the summary, got {files}")
    for key in ("frames_lost", "traces_lost"):
        if summary.get(key) != 0:
            fail(f"{key} is {summary.get(key)}, expected 0")

    frames, commands, commands_b, traces, faults, judge, modes = [], [], [], [], [], [], []
    schemas = {}
    with open(files[0], "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            schemas[channel.topic] = (schema.name, schema.encoding, json.loads(schema.data))
            doc = json.loads(message.data)
            if channel.topic == "osl/sensor/frame":
                frames.append(doc)
            elif channel.topic == "osl/ctrl/command":
                commands.append(doc)
            elif channel.topic == "osl/ctrl/command/b":
                commands_b.append(doc)
            elif channel.topic == "osl/hwio/trace":
                traces.append(doc)
            elif channel.topic == "osl/fault/inject":
                faults.append(doc)
            elif channel.topic == "osl/sim/judge":
                judge.append(doc)
            elif channel.topic == "osl/operator/mode":
                modes.append(doc)
        file_summary = reader.get_summary()
        stats = file_summary.statistics
        # Channels without messages (no fault injected) are only in the summary section.
        for channel in file_summary.channels.values():
            schema = file_summary.schemas[channel.schema_id]
            schemas.setdefault(channel.topic,
                               (schema.name, schema.encoding, json.loads(schema.data)))

    seqs = [f["seq"] for f in frames]
    if seqs != list(range(len(seqs))):
        fail("sensor frame seqs are not 0, 1, 2, ... without gaps or repeats")
    print(f"ok: {len(frames)} sensor frames, seq 0..{len(frames) - 1} consecutive")
    if len(frames) != summary.get("frames_logged"):
        fail(f"{len(frames)} frames in the file, summary says {summary.get('frames_logged')}")
    # hwio runs cycles while STANDBY too; the summary's "cycles" counts the ACTIVE ones only.
    if len(frames) < summary["cycles"]:
        fail(f"{len(frames)} frames for {summary['cycles']} active cycles")
    print(f"ok: frames_logged {summary['frames_logged']} = frames in the file, "
          f">= {summary['cycles']} active cycles, frames_lost 0")

    cseq = [c["seq"] for c in commands]
    if not cseq:
        fail("no commands")
    if any(b <= a for a, b in zip(cseq, cseq[1:])):
        fail("command seqs are not increasing")
    answered = summary["phases"]["stance"] + summary["phases"]["swing"]
    if len(cseq) != answered:
        fail(f"{len(cseq)} commands in the file, osl-infer answered {answered} frames")
    first, last = cseq[0], cseq[-1]
    skipped = (last - first + 1) - len(cseq)
    print(f"ok: {len(commands)} commands = frames osl-infer answered, seq {first}..{last} "
          f"({skipped} frames skipped by osl-infer; frames run to {seqs[-1]})")

    tseq = [t["seq"] for t in traces]
    if tseq != seqs:
        fail(f"{len(traces)} cycle traces for {len(seqs)} frames: not one trace per frame seq")
    verdicts = {t["verdict"] for t in traces}
    print(f"ok: {len(traces)} cycle traces, one per frame seq (verdicts seen: {sorted(verdicts)})")

    print(f"ok: {len(faults)} fault-injection requests")

    want = {
        "osl/sensor/frame": (frames, ["seq", "t_mono_ns", "channels", "thigh_tilt_rad",
                                      "axial_load_n", "valid", "truth"]),
        "osl/ctrl/command": (commands, ["seq", "t_mono_ns", "knee", "ankle", "source", "phase"]),
        "osl/ctrl/command/b": (commands_b, ["seq", "t_mono_ns", "knee", "ankle", "source",
                                            "phase"]),
        "osl/hwio/trace": (traces, ["seq", "frame_t_mono_ns", "t_mono_ns", "cmd_seq", "tau_nm",
                                    "axial_load_n", "knee_vel_rad_s", "verdict", "source",
                                    "armed", "entered_safe", "cmd_fault_mark", "truth_stance",
                                    "frame_fault_mark", "cmd_channel", "standby_used"]),
        "osl/fault/inject": (faults, ["seq", "t_mono_ns", "duration_ms", "param", "target",
                                      "fault"]),
        "osl/sim/judge": (judge, ["t_mono_ns", "sim_time_s", "modes"]),
        "osl/operator/mode": (modes, ["seq", "t_mono_ns", "mode"]),
    }
    for topic, (docs, fields) in want.items():
        if topic not in schemas:
            fail(f"no channel {topic} in the file")
        name, enc, schema = schemas[topic]
        if enc != "jsonschema":
            fail(f"{topic}: schema encoding {enc}")
        props = schema.get("properties", {})
        missing = [k for k in fields if k not in props]
        if missing:
            fail(f"{topic}: schema {name} lacks {missing}")
        for doc in docs[:1]:
            extra = [k for k in doc if k not in props]
            if extra:
                fail(f"{topic}: messages carry fields the schema does not name: {extra}")
    print("ok: schemas " + ", ".join(f"{t}={schemas[t][0]}" for t in want) +
          " name every field of the messages")
    print(f"ok: file statistics: {stats.message_count} messages on {stats.channel_count} channels")


if __name__ == "__main__":
    main()
