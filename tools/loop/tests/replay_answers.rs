//! A recording's answers replayed in-process (`ClosedLoop::replay_next`): each way hwio can see
//! an answer (on time, late, missing, another frame's) gives the gate verdict it gave on the leg,
//! and `Seen::from_trace` reads that back from the cycle's trace.

use std::path::{Path, PathBuf};

use osl_backends::SimBackend;
use osl_config::{Policy, RtConfig};
use osl_loop::{ClosedLoop, Seen};
use osl_msgs::{CommandSource, verdict};

fn config_file() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rt-config/sim.toml")
}

fn impedance_loop(cfg: &RtConfig) -> ClosedLoop {
    let policy = osl_policy::make_policy(cfg, &config_file(), Policy::Impedance).expect("policy");
    ClosedLoop::new(
        cfg,
        SimBackend::from_config(cfg).expect("[sim]"),
        policy,
        None,
    )
}

#[test]
fn each_recorded_answer_gives_the_verdict_it_had_and_reads_back_from_its_trace() {
    let cfg = RtConfig::load(&config_file()).expect("sim.toml");
    let (mut a, mut b) = (impedance_loop(&cfg), impedance_loop(&cfg));
    for _ in 0..300 {
        let (da, db) = (a.decide(), b.decide());
        assert_eq!(da.out.source, db.out.source);
    }
    assert_eq!(a.frame().channels, b.frame().channels, "one world so far");
    let cases = [
        (Seen::OnTime, verdict::APPLIED),
        (Seen::Late, verdict::LATE),
        (Seen::Missing, verdict::MISSING),
        (
            Seen::OtherFrame {
                seq: b.next_seq() - 1,
                late: false,
            },
            verdict::WRONG_SEQ,
        ),
    ];
    for (seen, want) in cases {
        let seq = b.next_seq();
        b.replay_next(seen);
        let d = b.decide();
        let t = d.trace(b.frame(), 0, 0, false);
        assert_eq!(t.verdict, want, "{seen:?}");
        assert_eq!(Seen::from_trace(seq, t.verdict, t.cmd_seq), seen, "{t:?}");
        if seen != Seen::OnTime {
            assert_ne!(d.out.source, CommandSource::Impedance, "{seen:?}");
        }
        a.decide();
    }
    // Negative control: the same cycle answered on time applied the policy.
    assert_eq!(
        a.decision().expect("decided").out.source,
        CommandSource::Impedance
    );
}
